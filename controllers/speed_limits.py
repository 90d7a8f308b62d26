"""The speed limits a controlled truck keeps, and how it slows down for a lower one.

A truck keeps the lowest of these limits (DESIGN.md section 3):

=================  =========================================================  ==============
source             what                                                       event name
=================  =========================================================  ==============
``v_x_max``        the top of the speed range (8) of ``[vehicle]``            ``top-speed``
vType maxSpeed     the truck's speed limiter, as SUMO has it                  ``speed-vtype``
truck limit        the legal limit of trucks (``[platoon] truck_speed_limit``)  ``speed-truck``
lane limit         the network's lane speed where the truck is, and ahead     ``speed-lane``
curve speed        ``sqrt(a_lat_curve / kappa)`` of the lane's curvature,     ``speed-curve``
                   where the truck is and ahead (``[envelope] a_lat_curve``)
vehicle ahead      the speed of the vehicle ahead of a truck outside its       ``speed-vehicle``
                   platoon's lane (a cut-in candidate, a truck cutting out),
                   met :data:`APPROACH_MARGIN_S` behind it, as ACC would
=================  =========================================================  ==============

The world reads them (the co-simulation: ``platoon_cosim.loop``) and hands them over each step
as :class:`SpeedLimits`, arrays over the trucks (STYLE.md 18); nothing here knows where they come
from. Two rules make the limits drivable inside the envelope (``controllers.envelope``):

* **A lower lane limit or a curve ahead** is met by the time the truck's front reaches it: the
  speed allowed
  now is the highest from which the truck slows to the limit ``L`` at ``d_speed_limit`` (1 m/s^2,
  a comfortable deceleration, well below ``d_max``) by :data:`APPROACH_MARGIN_S` at ``L`` before
  it, :func:`approach_speed`, ``v = sqrt(L^2 + 2 b max(g - L T, 0))`` for a gap ``g`` [m] to it.
  A truck that follows this curve decelerates at ``b``; the margin takes up the lag of the two
  loops behind a falling reference.
* **A limit below the truck's speed** (a limit that starts where the truck already is: its
  take-over above it, a truck limit or a lane limit without a preview) is not a step of the
  reference: the truck's cap falls from its speed at ``d_speed_limit`` down to the limit
  (:func:`speed_cap`), so that it slows at 1 m/s^2, not at whatever the loops would make of a
  step.

Both only tighten the speed reference and the per-step bounds (``controllers.hierarchical``,
``controllers.envelope.outer_bounds``, ``inner_limits``); the offline terminal ingredients and the
LPV range (18) stay those of ``[v_x_min, v_x_max]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controllers.errors import ParameterError

FloatArray = NDArray[np.float64]

__all__ = [
    "APPROACH_MARGIN_S",
    "SOURCES",
    "SpeedLimits",
    "TruckLimit",
    "approach_speed",
    "binding_limits",
    "limit_text",
    "speed_cap",
]

#: The sources of a binding speed limit, as named in ``limit:`` events (``"top-speed"``: the
#: speed range (8), reported by ``controllers.coordinator`` as before these limits existed).
SOURCES = ("top-speed", "speed-vtype", "speed-truck", "speed-lane", "speed-curve",
           "speed-vehicle")  # fmt: skip
#: How long before a lower lane limit the truck is to be at it [s], at that limit's speed: the
#: two loops follow a falling reference about a second behind (measured on the plant at 1 m/s^2).
APPROACH_MARGIN_S = 2.0


@dataclass(frozen=True)
class SpeedLimits:
    """The speed limits of the controlled trucks at one step, arrays over the trucks.

    ``inf`` is no limit. Row ``i`` of every array is truck ``vehicles[i]``.

    Parameters
    ----------
    vehicles
        The trucks' ids.
    lane
        ``(n,)`` the lane's speed limit where each truck's front bumper is [m/s].
    ahead_gap
        ``(n, k)`` distance from each truck's front bumper to where a lower lane limit ahead
        starts [m]; ``inf`` pads a row with fewer than ``k``.
    ahead_limit
        ``(n, k)`` those limits [m/s] (``inf`` with the padding).
    vtype
        ``(n,)`` each truck's speed limiter, SUMO's vType ``maxSpeed`` [m/s].
    truck
        The legal limit of trucks [m/s] (``[platoon] truck_speed_limit``), the same for all.
    curve
        ``(n,)`` the speed at which the lane's curvature where each truck's front is gives
        ``a_lat_curve`` [m/s] (``None``: no curve anywhere).
    curve_gap, curve_limit
        ``(n, m)`` the same ahead: distances [m] and speeds [m/s], ``inf`` padded (``None``:
        none).
    vehicle_gap, vehicle_limit
        ``(n,)`` for a truck outside its platoon's lane, the bumper gap to the vehicle ahead in
        its lane less the standstill gap [m], and that vehicle's speed [m/s]; ``inf`` for the
        others (``None``: none). Followed like a lower limit ahead (:func:`approach_speed`): a
        truck at that vehicle's speed keeps :data:`APPROACH_MARGIN_S` behind it; collision
        avoidance is beyond, for a vehicle that brakes harder.
    """

    vehicles: tuple[str, ...]
    lane: FloatArray
    ahead_gap: FloatArray
    ahead_limit: FloatArray
    vtype: FloatArray
    truck: float = math.inf
    curve: FloatArray | None = None
    curve_gap: FloatArray | None = None
    curve_limit: FloatArray | None = None
    vehicle_gap: FloatArray | None = None
    vehicle_limit: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.vehicles)
        for name in ("lane", "vtype"):
            shape = np.shape(getattr(self, name))
            if shape != (n,):
                raise ParameterError(name, f"expected shape ({n},), got {shape}")
        shape = np.shape(self.ahead_gap)
        if len(shape) != 2 or shape[0] != n:
            raise ParameterError("ahead_gap", f"expected shape ({n}, k), got {shape}")
        if np.shape(self.ahead_limit) != np.shape(self.ahead_gap):
            raise ParameterError(
                "ahead_limit", f"expected the shape of ahead_gap {np.shape(self.ahead_gap)}, got "
                f"{np.shape(self.ahead_limit)}",
            )  # fmt: skip
        if not self.truck > 0:
            raise ParameterError(
                "truck", f"expected a positive speed [m/s] or inf, got {self.truck!r}"
            )
        for name in ("vehicle_gap", "vehicle_limit"):
            value = getattr(self, name)
            if value is not None and np.shape(value) != (n,):
                raise ParameterError(name, f"expected shape ({n},), got {np.shape(value)}")
        if self.curve is not None and np.shape(self.curve) != (n,):
            raise ParameterError("curve", f"expected shape ({n},), got {np.shape(self.curve)}")
        gap_shape = None if self.curve_gap is None else np.shape(self.curve_gap)
        lim_shape = None if self.curve_limit is None else np.shape(self.curve_limit)
        if gap_shape != lim_shape or (
            gap_shape is not None and (len(gap_shape) != 2 or gap_shape[0] != n)
        ):
            raise ParameterError(
                "curve_gap", f"expected curve_gap and curve_limit of one shape ({n}, m), got "
                f"{gap_shape} and {lim_shape}",
            )  # fmt: skip

    @classmethod
    def none(cls, vehicles: tuple[str, ...] = ()) -> SpeedLimits:
        """No limit for any of ``vehicles``."""
        n = len(vehicles)
        inf = np.full(n, math.inf)
        return cls(vehicles, inf, np.full((n, 0), math.inf), np.full((n, 0), math.inf), inf.copy())


@dataclass(frozen=True, slots=True)
class TruckLimit:
    """The limit that binds one truck at one step."""

    speed: float  # the speed allowed now [m/s]: the limit, or the approach to one ahead
    source: str  # one of SOURCES
    limit: float  # that limit's value [m/s]
    gap: float = 0.0  # distance to where it starts [m]; 0 where the truck is


def approach_speed(
    limit: FloatArray | float, gap: FloatArray | float, deceleration: float,
    margin_s: float = APPROACH_MARGIN_S,
) -> FloatArray:  # fmt: skip
    """Highest speed from which a truck slows to ``limit`` by ``gap`` at ``deceleration``.

    ``v = sqrt(L^2 + 2 b max(g - L T, 0))``: from ``v`` at ``b`` the truck reaches ``L`` after
    ``(v^2 - L^2) / (2 b)`` metres, ``T`` (``margin_s``) at ``L`` before the limit starts.

    Parameters
    ----------
    limit
        The limit ahead ``L`` [m/s].
    gap
        Distance to where it starts ``g`` [m] (``inf``: no limit, ``inf`` is returned).
    deceleration
        The planned deceleration ``b`` [m/s^2], positive.
    margin_s
        ``T`` [s].

    Returns
    -------
    ndarray
        The speeds [m/s].
    """
    L = np.asarray(limit, dtype=float)
    g = np.asarray(gap, dtype=float)
    with np.errstate(invalid="ignore"):  # inf - inf padding
        room = np.maximum(g - L * margin_s, 0.0)
        v: FloatArray = np.sqrt(L * L + 2.0 * deceleration * room)
    return np.where(np.isfinite(g) & np.isfinite(L), v, np.inf)


def binding_limits(
    limits: SpeedLimits, v_x_max: float, deceleration: float
) -> dict[str, TruckLimit]:
    """The limit that binds each truck: the lowest of its five (module docstring).

    Parameters
    ----------
    limits
        This step's limits.
    v_x_max
        The top of the speed range (8) [m/s].
    deceleration
        The deceleration planned for a lower lane limit or a curve ahead [m/s^2]
        (``d_speed_limit``).

    Returns
    -------
    dict
        ``truck id -> TruckLimit``. On a tie the first of :data:`SOURCES` names it.
    """
    n = len(limits.vehicles)
    if n == 0:
        return {}
    inf = np.full(n, np.inf)
    rows = np.arange(n)

    def lowest(here: FloatArray, gap: FloatArray | None, lim: FloatArray | None) -> tuple[
        FloatArray, FloatArray, FloatArray, FloatArray
    ]:  # fmt: skip
        """The speed allowed by a limit here and lower ones ahead, and which one binds."""
        if gap is None or lim is None or gap.shape[1] == 0:
            return here, np.zeros(n, dtype=bool), here, np.zeros(n)
        approach = approach_speed(lim, gap, deceleration)
        k = np.argmin(approach, axis=1)
        ahead = approach[rows, k]
        is_ahead = ahead < here
        value = np.where(is_ahead, lim[rows, k], here)
        return (
            np.where(is_ahead, ahead, here),
            is_ahead,
            value,
            np.where(is_ahead, gap[rows, k], 0.0),
        )

    lane = lowest(limits.lane, limits.ahead_gap, limits.ahead_limit)
    curve_here = inf if limits.curve is None else limits.curve
    curve = lowest(curve_here, limits.curve_gap, limits.curve_limit)
    vehicle = inf
    if limits.vehicle_gap is not None and limits.vehicle_limit is not None:
        finite = np.isfinite(limits.vehicle_gap)
        vehicle = np.where(finite, approach_speed(np.where(finite, limits.vehicle_limit, 0.0),
                                                  np.where(finite, limits.vehicle_gap, 0.0),
                                                  deceleration), np.inf)  # fmt: skip
    table = np.stack(
        [np.full(n, v_x_max), limits.vtype, np.full(n, limits.truck), lane[0], curve[0], vehicle],
        axis=1,
    )
    which = np.argmin(table, axis=1)  # the first minimum: SOURCES' order on a tie
    out = {}
    for i, vid in enumerate(limits.vehicles):
        j = int(which[i])
        speed = float(table[i, j])
        if j == 5:  # the vehicle ahead: its speed and its gap
            assert limits.vehicle_gap is not None and limits.vehicle_limit is not None
            out[vid] = TruckLimit(speed, SOURCES[j], float(limits.vehicle_limit[i]),
                                  float(limits.vehicle_gap[i]))  # fmt: skip
        elif j >= 3:  # a lane limit or a curve: its value and where it starts
            _, is_ahead, value, gap = lane if j == 3 else curve
            out[vid] = TruckLimit(speed, SOURCES[j], float(value[i]),
                                  float(gap[i]) if is_ahead[i] else 0.0)  # fmt: skip
        else:
            out[vid] = TruckLimit(speed, SOURCES[j], speed)
    return out


def speed_cap(
    cap: float | None, limit: float, v_x: float, deceleration: float, dt: float
) -> tuple[float, bool]:
    """The truck's speed cap this step: the limit, reached at ``deceleration`` from above.

    While the limit is at or above the truck's speed (or the last cap, whichever is lower) the
    cap is the limit. Below it the cap falls from there by ``deceleration * dt`` a step until it
    is the limit: a truck above a new lower limit slows at ``deceleration``, whatever the size
    of the step in the limit.

    Parameters
    ----------
    cap
        The last step's cap [m/s]; ``None`` at the first step (the truck's speed counts then).
    limit
        The limit now [m/s].
    v_x
        The truck's speed [m/s].
    deceleration
        [m/s^2], positive.
    dt
        Step [s].

    Returns
    -------
    tuple
        ``(cap [m/s], falling)``: ``falling`` while it is above the limit (the cap is then
        ``deceleration * dt`` a step lower over the inner horizon too).
    """
    start = v_x if cap is None else min(cap, v_x)
    if limit >= start:
        return limit, False
    new = max(limit, start - deceleration * dt)
    return new, new > limit


def limit_text(vid: str, lim: TruckLimit, v_x_max: float) -> str:
    """The reason of the ``limit:`` event that starts an episode of ``lim`` for truck ``vid``."""
    what = {
        "top-speed": f"held at its top speed {v_x_max:g} m/s",
        "speed-vtype": f"held at its speed limiter (vType maxSpeed) {lim.limit:.1f} m/s",
        "speed-truck": f"held at the trucks' speed limit {lim.limit:.1f} m/s",
        "speed-lane": f"held at the lane's speed limit {lim.limit:.1f} m/s",
        "speed-curve": f"held at the curve's speed {lim.limit:.1f} m/s",
        "speed-vehicle": f"slowing for the vehicle ahead in its lane, at {lim.limit:.1f} m/s "
        f"{lim.gap:.0f} m ahead",
    }[lim.source]
    if lim.source == "speed-lane" and lim.gap > 0:
        what = f"slowing for the lane's speed limit {lim.limit:.1f} m/s {lim.gap:.0f} m ahead"
    if lim.source == "speed-curve" and lim.gap > 0:
        what = f"slowing for a curve {lim.gap:.0f} m ahead, to {lim.limit:.1f} m/s"
    return f"limit: {vid} {what}" + ("" if lim.source == "top-speed" else f" ({lim.source})")
