"""The physical envelope of automatic driving (DESIGN.md section 8), as bounds for the two loops.

What a truck platoon controller must keep to in normal driving, from the field's standards:

=====================================================  ===============  ======================
quantity                                               limit            source
=====================================================  ===============  ======================
automatic acceleration                                 2 m/s^2          ISO 15622 (ACC)
automatic deceleration, normal driving (2 s average)   3.5 m/s^2        ISO 15622
longitudinal jerk (1 s average)                        2.5 m/s^3        ISO 15622
lane change: lateral acceleration beyond the curve's   1 m/s^2          UN R79, ACSF cat. C
lane change: lateral jerk (0.5 s moving average)       5 m/s^3          UN R79, ACSF cat. C
=====================================================  ===============  ======================

Harder braking exists (heavy vehicles brake at >= 5 m/s^2, UN R13) and is used only for
collision avoidance, up to ``d_emergency``, below the tyres' friction limit.

The envelope enters the controllers as constraints, so that what they plan is drivable:

* outer loop (Problem 1): the increments of ``u1`` (a speed difference (16)) are bounded by the
  acceleration and deceleration over ``tau1``; the yaw-rate input ``u3`` by the lateral budget at
  the current speed, ``|v_x u3| <= a_lat``; ``u2`` (the lateral speed) and its increments by the
  rest of that budget in the terminal ingredients' sets, and per step by the sideslip that the
  planned yaw rate brings (``u2 = -lever u3``, :func:`controllers.vehicle.sideslip_lever`).
  :func:`outer_params` gives the speed-independent (most conservative, at the top speed) sets
  that the offline terminal ingredients are computed with; :func:`outer_bounds` the looser
  per-step sets at the current speed, which contain them, so Omega (A2, A3) stays valid;
* inner loop (Problem 3): :func:`inner_limits` gives the bounds of the model's net force from
  the comfort limits, the brakes, the engine's power and the top speed, and rate limits on
  ``F_x`` (the jerk) and on ``delta_f`` (the steering actuator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams
from controllers.vehicle import VehicleParams, sideslip_lever

FloatArray = NDArray[np.float64]

#: Share of the lateral budget given to the yaw-rate input u3 (the rest goes to u2's changes).
_YAW_SHARE = 0.8
#: Share of the lateral jerk budget a change of u3 within one tau1 may take.
_YAW_JERK_SHARE = 0.5
#: Bound of the lateral speed u2 [m/s] in the speed-independent sets that the terminal
#: ingredients are computed with (:func:`outer_params`). A truck cannot move sideways without
#: turning (two inputs, DESIGN.md section 6): per step u2 is the sideslip that its planned yaw
#: rate brings (``Dmpc(sideslip=True)``, :func:`outer_bounds`), and this is what the terminal
#: law (34), whose u2 is free as in (17), may use on top of it.
_V_Y_MAX = 0.1
#: Time a truck may need to recover the speed it gives up to open a gap [s].
GAP_RECOVERY_S = 4.0
#: Time constant of the top-speed governor of the inner loop [s].
_GOVERNOR_S = 1.0
#: Share of ``jerk_max`` at which a truck braking to a standstill in normal driving eases its
#: brakes off (:func:`inner_limits`): the bound itself changes at this jerk, and the rest is the
#: 1 s average's room for the brakes' own fade at the very end.
STOP_JERK_SHARE = 0.8
#: Deceleration a truck may always brake at in normal driving, down to the standstill that its
#: brakes hold [m/s^2]: below ``controllers.vehicle._V_STICTION`` (0.1 m/s) the brakes fade out,
#: a step this size at most.
STOP_HOLD = 0.5
#: Share of the jerk limit the inner loop's command may change at: the truck's own jerk is a
#: little above its command's, by the resistance fed forward, which falls with the speed, and
#: at the switch from drive to brakes, whose lag is shorter (0.25 s against 0.3 s for the
#: default truck): a command at 2.5 m/s^3 gave 2.509 m/s^3 over 1 s, and the applied force
#: changed at up to 2.53 m/s^3 for a step (measured in the corridor, 10 minutes).
COMMAND_JERK_SHARE = 0.97


@dataclass(frozen=True, slots=True)
class EnvelopeParams:
    """Comfort and safety limits of automatic driving (``[envelope]`` in ``platoon.toml``)."""

    a_max: float = 2.0  # automatic acceleration [m/s^2] (ISO 15622)
    d_max: float = 3.5  # automatic deceleration, normal driving [m/s^2] (ISO 15622)
    jerk_max: float = 2.5  # longitudinal jerk [m/s^3] (ISO 15622, 1 s average)
    a_lat_max: float = 1.0  # lane change: lateral acceleration beyond the curve [m/s^2] (UN R79)
    jerk_lat_max: float = 5.0  # lane change: lateral jerk [m/s^3] (UN R79, 0.5 s average)
    # collision-avoidance braking [m/s^2]: above d_max, below the brakes and the friction limit
    d_emergency: float = 6.0
    jerk_emergency: float = 10.0  # jerk of collision-avoidance braking [m/s^3]
    # deceleration planned for a lower speed limit [m/s^2], at most d_max: ahead, it is met by
    # its start; below the truck's speed, the truck slows to it at this (controllers.speed_limits)
    d_speed_limit: float = 1.0
    # steady lateral acceleration a curve may ask of the truck [m/s^2]: the speed reference
    # yields to sqrt(a_lat_curve / kappa) where the lane's curvature kappa asks for more
    # (controllers.speed_limits, "speed-curve"); comfort for a heavy vehicle, well below the
    # rollover threshold of a laden truck (about 3.5 m/s^2, 0.35 g)
    a_lat_curve: float = 2.0

    def __post_init__(self) -> None:
        for name in ("a_max", "d_max", "jerk_max", "a_lat_max", "jerk_lat_max", "d_emergency",
                     "jerk_emergency", "d_speed_limit", "a_lat_curve"):  # fmt: skip
            _checks.positive(name, getattr(self, name))
        if self.d_speed_limit > self.d_max:
            raise ParameterError(
                "d_speed_limit",
                f"expected at most d_max = {self.d_max!r} (slowing for a speed limit is normal "
                f"driving), got {self.d_speed_limit!r}",
            )
        if self.d_emergency < self.d_max:
            raise ParameterError(
                "d_emergency",
                f"expected at least d_max = {self.d_max!r} (emergency braking is the harder one), "
                f"got {self.d_emergency!r}",
            )
        if self.jerk_emergency < self.jerk_max:
            raise ParameterError(
                "jerk_emergency", f"expected at least jerk_max = {self.jerk_max!r}, got "
                f"{self.jerk_emergency!r}",
            )  # fmt: skip

    def check_vehicle(self, vehicle: VehicleParams) -> None:
        """Refuse limits that the truck cannot deliver (its brakes, its tyres).

        Raises
        ------
        ParameterError
            ``d_emergency`` above what the brakes or the tyres' peaks give.
        """
        brakes = -vehicle.F_x_min / vehicle.m
        friction = (vehicle.D_f + vehicle.D_r) / vehicle.m
        if self.d_emergency > min(brakes, 0.95 * friction):
            raise ParameterError(
                "d_emergency",
                f"expected at most {min(brakes, 0.95 * friction):.2f} m/s^2 (the truck's brakes "
                f"give {brakes:.2f}, 95% of its tyres' peaks {0.95 * friction:.2f}), got "
                f"{self.d_emergency!r}",
            )


def _yaw_bound(env: EnvelopeParams, v_x: float) -> float:
    return _YAW_SHARE * env.a_lat_max / max(v_x, 1e-3)


def _yaw_increment(env: EnvelopeParams, v_x: float, tau1: float) -> float:
    return _YAW_JERK_SHARE * env.jerk_lat_max * tau1 / max(v_x, 1e-3)


def outer_params(outer: OuterLoopParams, env: EnvelopeParams, v_x_max: float) -> OuterLoopParams:
    """The outer loop's sets (26), (27) inside the envelope at every speed up to ``v_x_max``.

    The speed-independent sets that the offline terminal ingredients are computed with: each
    bound is the tighter of ``outer``'s and the envelope's at the top speed.

    * ``du1`` in ``[-a_max tau1, d_max tau1]`` (``u1 = v_pred - v_x``: a deceleration raises it);
    * ``|u3| <= 0.8 a_lat / v_x_max``, ``|du3| <= 0.5 j_lat tau1 / v_x_max``;
    * ``|u2| <= 0.1 m/s`` (:data:`_V_Y_MAX`), ``|du2| <= 0.2 a_lat tau1``.
    """
    t1 = outer.tau1
    u3 = _yaw_bound(env, v_x_max)
    du3 = _yaw_increment(env, v_x_max, t1)
    du2 = (1.0 - _YAW_SHARE) * env.a_lat_max * t1
    u_min = (outer.u_min[0], max(outer.u_min[1], -_V_Y_MAX), max(outer.u_min[2], -u3))
    u_max = (outer.u_max[0], min(outer.u_max[1], _V_Y_MAX), min(outer.u_max[2], u3))
    du_min = (max(outer.du_min[0], -env.a_max * t1), max(outer.du_min[1], -du2),
              max(outer.du_min[2], -du3))  # fmt: skip
    du_max = (min(outer.du_max[0], env.d_max * t1), min(outer.du_max[1], du2),
              min(outer.du_max[2], du3))  # fmt: skip
    return replace(outer, u_min=u_min, u_max=u_max, du_min=du_min, du_max=du_max)


def outer_bounds(
    base: OuterLoopParams,
    env: EnvelopeParams,
    v_x: float,
    limits: OuterLoopParams,
    vehicle: VehicleParams | None = None,
    v_pred: float | None = None,
    *,
    gap_manoeuvre: bool = False,
    v_max: float | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(u_min, u_max, du_min, du_max)`` of the outer loop at speed ``v_x``.

    * The yaw-rate input's sets widen at lower speeds (the same lateral acceleration needs more
      yaw rate), up to ``limits``' (the scenario's own, e.g. Table III's 0.5 rad/s); they never
      shrink below ``base`` (:func:`outer_params`), so that they contain the sets of the terminal
      ingredients.
    * With ``vehicle``: the acceleration a plan may ask for, ``-du1 / tau1``, is at most what the
      engine gives at ``v_x`` (``(min(F_x_max, P / v) - R(v)) / m``, which falls below ``a_max``
      at speed: a loaded truck accelerates slowly on a highway), and with ``v_pred`` the speed
      difference ``u1 = v_pred - v_x`` keeps ``v_x`` within ``[0, v_max]`` (no reversing, no
      plan beyond the top speed (8), ``v_x_max``, or beyond the speed limit ``v_max`` below it,
      ``controllers.speed_limits``). These two tighten the sets of the terminal ingredients;
      the terminal increment (29g) keeps those.
    * While a gap is opened or closed (``gap_manoeuvre``), the truck falls behind its predecessor
      by no more speed than its engine recovers in :data:`GAP_RECOVERY_S` (at least 1 m/s): a
      20 m gap is then opened in several seconds without a dip in speed that a power-limited
      truck needs half a minute to make up.
    * With ``vehicle``: the lateral speed ``u2`` is the sideslip of the steady turn at the planned
      yaw rate, ``u2 = -lever(v_x) u3`` (:func:`controllers.vehicle.sideslip_lever`; the ties are
      ``Dmpc(sideslip=True)``'s rows), so its set and its increments' are the yaw-rate input's
      times ``|lever|``, on top of ``base``'s (which the terminal law's own ``u2`` uses, and
      which leave room for the lever's change with the speed between two steps).
    """
    u_min, u_max = base.input_bounds()
    du_min, du_max = base.increment_bounds()
    u3 = min(_yaw_bound(env, v_x), limits.u_max[2], -limits.u_min[2])
    du3 = min(_yaw_increment(env, v_x, base.tau1), limits.du_max[2], -limits.du_min[2])
    u_min[2], u_max[2] = min(u_min[2], -u3), max(u_max[2], u3)
    du_min[2], du_max[2] = min(du_min[2], -du3), max(du_max[2], du3)
    if vehicle is not None:
        lever = abs(sideslip_lever(vehicle, v_x))
        u_min[1], u_max[1] = u_min[1] + lever * u_min[2], u_max[1] + lever * u_max[2]
        du_min[1], du_max[1] = du_min[1] + lever * du_min[2], du_max[1] + lever * du_max[2]
        a_drive = vehicle.net_drive_force(v_x) / vehicle.m
        du_min[0] = max(du_min[0], -max(a_drive, 0.05) * base.tau1)
        if v_pred is not None:
            top = vehicle.v_x_max if v_max is None else min(v_max, vehicle.v_x_max)
            u_min[0] = min(max(u_min[0], v_pred - top), 0.0)  # v_x^r = v_pred - u1 <= top, (8)
            u_max[0] = max(min(u_max[0], v_pred), 0.0)
        if gap_manoeuvre:
            u_max[0] = min(u_max[0], max(1.0, a_drive * GAP_RECOVERY_S))
    return u_min, u_max, du_min, du_max


@dataclass(frozen=True, slots=True)
class InnerLimits:
    """Bounds of the inner loop at one step, on the model's net force (no resistance in (2a))."""

    F_min: float  # [N]
    F_max: float  # [N]
    F_rate: float  # |dF/dt| [N/s]
    delta_rate: float  # |d delta_f / dt| [rad/s]
    u_prev: tuple[float, float] | None  # the previous command [F [N], delta_f [rad]]
    active: tuple[str, ...] = ()  # limits that bind at F_max: "top-speed", "drive-power"
    braking: tuple[str, ...] = ()  # limits that bind at F_min: "stopping"


def inner_limits(
    vehicle: VehicleParams,
    env: EnvelopeParams,
    v_x: float,
    *,
    emergency_deceleration: float | None = None,
    u_prev: tuple[float, float] | None = None,
    v_max: float | None = None,
) -> InnerLimits:
    """The inner loop's force bounds and rate limits at speed ``v_x``.

    The NMPC's model (2a) has no resistance: the force it plans is the net force, and the
    truck's controller adds the resistance it expects (``VehicleParams.resistance``) to its
    command. So the net force lies in ``[max(F_x_min - R, -d m), min(F_drive(v) - R, a_max m)]``
    with ``d = d_max`` normally and the collision-avoidance deceleration when asked for; above the
    top speed (``v_x_max``, or the speed limit ``v_max`` below it) the drive is governed back to
    it. Rates: :data:`COMMAND_JERK_SHARE` of the jerk limit times ``m``
    (the emergency jerk while braking for a collision), and the steering actuator's rate.

    **Stopping.** A truck that brakes to a standstill at ``d`` stops with its deceleration
    falling from ``d`` to 0 as its wheels stop, a jerk of several m/s^3 however gently the
    command changes (3.2 m/s^3 over 1 s measured from 3.3 m/s^2 in the corridor; drivers and
    full-speed-range ACC ease off the brakes before a stop). In normal driving the deceleration
    is therefore at most ``sqrt(2 j v)`` with ``j = STOP_JERK_SHARE jerk_max``, and at least
    :data:`STOP_HOLD`: along that bound the deceleration falls at exactly ``j`` and reaches
    ``STOP_HOLD`` as the truck stops. ``v`` is the speed the truck will have once its brakes
    have followed (``v_x - brake_time_constant sqrt(2 j v_x)``): with the default truck's
    0.25 s lag, a bound at ``v_x`` itself left 3.1 m/s^3 (``tests/test_envelope.py``). It binds
    from about 4.1 m/s for 3.5 m/s^2 down, and costs about 0.6 m of stopping distance
    (``"stopping"`` in ``braking`` when it is below ``d``). Collision-avoidance braking is not
    eased.

    Parameters
    ----------
    vehicle, env
        The truck and the envelope.
    v_x
        Current speed [m/s].
    emergency_deceleration
        Deceleration [m/s^2] that collision avoidance needs now (above ``d_max``), if any.
    u_prev
        The previous command ``(F_net [N], delta_f [rad])``, for the rate limits.
    v_max
        The speed limit [m/s] the governor holds, if below ``v_x_max``
        (``controllers.speed_limits``).
    """
    m = vehicle.m
    R = vehicle.resistance(v_x)
    active: list[str] = []
    d = env.d_max
    jerk = env.jerk_max
    braking: tuple[str, ...] = ()
    if emergency_deceleration is not None and emergency_deceleration > env.d_max:
        d = min(emergency_deceleration, env.d_emergency)
        jerk = env.jerk_emergency
    else:
        j = STOP_JERK_SHARE * env.jerk_max
        # at the speed the truck has once its brakes follow (their lag): they act that late
        lag = vehicle.brake_time_constant * math.sqrt(2.0 * j * max(v_x, 0.0))
        stop = max(math.sqrt(2.0 * j * max(v_x - lag, 0.0)), STOP_HOLD)
        if stop < d:
            d, braking = stop, ("stopping",)
    F_min = max(vehicle.F_x_min - R, -d * m)
    drive = vehicle.drive_force_limit(v_x) - R
    F_max = min(drive, env.a_max * m)
    if drive < env.a_max * m and v_x > 0:
        active.append("drive-power")
    top = vehicle.v_x_max if v_max is None else min(v_max, vehicle.v_x_max)
    governor = m * (top - v_x) / _GOVERNOR_S
    if governor < F_max:  # the governor is the bound, not the engine
        F_max = governor
        active = ["top-speed"]
    F_max = max(F_max, F_min)
    rate = min(COMMAND_JERK_SHARE * jerk * m, vehicle.F_x_rate_max)
    delta_rate = vehicle.delta_f_rate_max
    if math.isinf(delta_rate):
        delta_rate = 1e3
    return InnerLimits(F_min, F_max, rate, delta_rate, u_prev, tuple(active), braking)
