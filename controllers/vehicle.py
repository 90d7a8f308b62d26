"""Three-DOF single-track truck model: the one source of truth for the plant and the NMPC.

The body dynamics are the paper's (2a)-(2c) with Magic Formula tyres (3)-(4) and the slip
angles (5). The same Python code evaluates them on floats and numpy arrays (the plant, the
tests) and on casadi ``SX``/``MX`` symbols (the NMPC prediction model, :func:`casadi_dynamics`,
:func:`casadi_discrete`): a tiny dispatch picks ``casadi.sin``/``casadi.atan``/``casadi.vertcat``
when an argument is a casadi object and ``math``/``numpy`` otherwise. casadi is imported only
when a casadi object is met or a casadi function is built (:func:`plant_step` builds and
compiles one at its first single-state call).

Frames and states
-----------------
* Body frame: ``v_x`` longitudinal speed [m/s], ``v_y`` lateral speed [m/s] (positive to the
  left), yaw rate ``gamma`` [rad/s] (counter-clockwise positive).
* Global pose: ``x``, ``y`` of the centre of gravity [m], heading ``psi`` [rad] from the global
  x axis, counter-clockwise.
* ``xhat = [v_x, v_y, gamma]`` and ``uhat = [F_x, delta_f]`` as in (6); the plant state is
  ``[x, y, psi, v_x, v_y, gamma]``.

Magic Formula sign (DESIGN.md section 6)
----------------------------------------
The paper prints (3)-(4) as ``F = -D sin(C atan(B a - E (B a - atan(B a))))``. Together with the
slip angles (5), ``alpha_f = delta_f - (v_y + l_f gamma) / v_x`` and
``alpha_r = (l_r gamma - v_y) / v_x``, and the dynamics (2), that sign pushes the truck further
into the slip: straight driving is unstable (open-loop eigenvalues about +1.2 and +28 1/s at
20 m/s). Here the force opposes the slip,
``F = +D sin(C atan(B a - E (B a - atan(B a))))``, with (5) exactly as printed. Straight driving
is then stable and a constant steer gives a steady, understeering turn (see the tests).

Validity
--------
The slip angles divide by ``v_x``: the model needs ``v_x > 0`` (the state bounds (8) keep
``v_x >= v_x_min = 10 m/s``). As in the paper, the front lateral force is not rotated by the
steer angle and ``F_x`` acts along the body x axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._checks import finite, nonnegative, ordered, positive, positive_int
from controllers.errors import ParameterError

__all__ = [
    "GRAVITY",
    "PRESETS",
    "VehicleParams",
    "casadi_discrete",
    "casadi_dynamics",
    "dynamics",
    "lateral_forces",
    "linearise",
    "magic_formula",
    "peak_slip_angle",
    "plant_rhs",
    "plant_step",
    "pose_rates",
    "rk4_step",
    "sideslip_delay",
    "sideslip_lever",
    "slip_angles",
    "steady_sideslip",
]

Expr: TypeAlias = Any
"""A number, a numpy array or a casadi ``SX``/``MX`` expression (casadi ships no type hints)."""

FloatArray: TypeAlias = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Parameters of the single-track truck model, paper defaults (Tables II and III).

    Parameters
    ----------
    m
        Vehicle mass [kg] (Table II). See :meth:`heavy_truck` for why 18 t fits the rest better.
    l_f, l_r
        Distances from the centre of gravity to the front and the rear axle [m] (Table II).
    I_z
        Yaw moment of inertia [kg m^2] (Table II).
    B_f, C_f, D_f, E_f
        Front-axle Magic Formula stiffness, shape, peak [N] and curvature factors (Table II).
    B_r, C_r, D_r, E_r
        Rear-axle Magic Formula factors (Table II).
    F_x_min, F_x_max
        Bounds of the longitudinal force [N], input set (7), Table III.
    delta_f_min, delta_f_max
        Bounds of the front steer angle [rad], input set (7), Table III.
    v_x_min, v_x_max
        Bounds of the longitudinal speed [m/s], state set (8), Table III.
    v_y_min, v_y_max
        Bounds of the lateral speed [m/s], state set (8), Table III.
    gamma_min, gamma_max
        Bounds of the yaw rate [rad/s], state set (8), Table III.

    Raises
    ------
    ParameterError
        If a mass, length, inertia or a B, C, D factor is not a positive finite number, an E
        factor is not finite, a bound pair is not ordered, ``v_x_min <= 0``, or 0 is not inside
        the F_x, delta_f, v_y or gamma interval. ``.field`` is the dataclass field's name.
    """

    m: float = 1800.0  # vehicle mass [kg] (Table II)
    l_f: float = 2.5  # CoG to front axle [m] (Table II)
    l_r: float = 1.5  # CoG to rear axle [m] (Table II)
    I_z: float = 130421.8  # yaw moment of inertia [kg m^2] (Table II)
    B_f: float = 4.579  # front stiffness factor [1/rad] (Table II)
    C_f: float = 1.5237  # front shape factor [-] (Table II)
    D_f: float = 43226.0  # front peak lateral force [N] (Table II)
    E_f: float = -3.6477  # front curvature factor [-] (Table II)
    B_r: float = 4.579  # rear stiffness factor [1/rad] (Table II)
    C_r: float = 1.5237  # rear shape factor [-] (Table II)
    D_r: float = 100862.0  # rear peak lateral force [N] (Table II)
    E_r: float = -3.6477  # rear curvature factor [-] (Table II)
    F_x_min: float = -211200.0  # longitudinal force lower bound [N] (7), Table III
    F_x_max: float = 105600.0  # longitudinal force upper bound [N] (7), Table III
    delta_f_min: float = -0.7  # front steer lower bound [rad] (7), Table III
    delta_f_max: float = 0.7  # front steer upper bound [rad] (7), Table III
    v_x_min: float = 10.0  # longitudinal speed lower bound [m/s] (8), Table III
    v_x_max: float = 35.0  # longitudinal speed upper bound [m/s] (8), Table III
    v_y_min: float = -2.0  # lateral speed lower bound [m/s] (8), Table III
    v_y_max: float = 2.0  # lateral speed upper bound [m/s] (8), Table III
    gamma_min: float = -0.5  # yaw rate lower bound [rad/s] (8), Table III
    gamma_max: float = 0.5  # yaw rate upper bound [rad/s] (8), Table III
    # -- beyond the paper: what a real truck has (the plant applies them; the defaults are the
    # paper's ideal actuators, no resistance, no friction coupling: Table II as printed) --
    engine_power: float = math.inf  # peak drive power at the wheels [W]
    F_x_rate_max: float = math.inf  # rate limit of the delivered longitudinal force [N/s]
    drive_time_constant: float = 0.0  # first-order lag of the drive force [s]
    brake_time_constant: float = 0.0  # first-order lag of the brake force [s]
    delta_f_rate_max: float = math.inf  # steering rate limit [rad/s]
    steer_time_constant: float = 0.0  # first-order lag of the steering actuator [s]
    c_rr: float = 0.0  # rolling resistance coefficient [-]
    c_d_A: float = 0.0  # drag coefficient times frontal area [m^2]
    rho_air: float = 1.2  # air density [kg/m^3]
    # tyre forces inside the friction ellipse of each axle (radius: its peak D) [-]
    friction_ellipse: bool = False
    # below 2 v_blend the single-track model (2) is blended into the kinematic one, fully
    # kinematic below v_blend, so that the model holds down to standstill [m/s]; 0 = (2) as
    # printed, which needs v_x > 0
    v_blend: float = 0.0

    def __post_init__(self) -> None:
        for name in ("m", "l_f", "l_r", "I_z", "B_f", "C_f", "D_f", "B_r", "C_r", "D_r"):
            positive(name, getattr(self, name))
        finite("E_f", self.E_f)
        finite("E_r", self.E_r)
        # v_x: the slip angles (5) divide by v_x, so the whole interval must be > 0 unless the
        # kinematic blend (v_blend > 0) carries the model through low speeds.
        nonnegative("v_blend", self.v_blend)
        if self.v_blend > 0:
            nonnegative("v_x_min", self.v_x_min)
        else:
            positive("v_x_min", self.v_x_min)
        positive("v_x_max", self.v_x_max)
        ordered("v_x_min", self.v_x_min, "v_x_max", self.v_x_max, contains_zero=False)
        for name in ("engine_power", "F_x_rate_max", "delta_f_rate_max"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and not isinstance(value, bool) and value > 0):
                raise ParameterError(name, f"expected a positive number (or inf), got {value!r}")
        for name in ("drive_time_constant", "brake_time_constant", "steer_time_constant",
                     "c_rr", "c_d_A"):  # fmt: skip
            nonnegative(name, getattr(self, name))
        positive("rho_air", self.rho_air)
        if not isinstance(self.friction_ellipse, bool):
            raise ParameterError(
                "friction_ellipse", f"expected true or false, got {self.friction_ellipse!r}"
            )
        # The equilibrium (straight driving, no force) must be admissible: 0 strictly inside.
        for lo_name, hi_name in (
            ("F_x_min", "F_x_max"),
            ("delta_f_min", "delta_f_max"),
            ("v_y_min", "v_y_max"),
            ("gamma_min", "gamma_max"),
        ):
            _contains_zero(lo_name, getattr(self, lo_name), hi_name, getattr(self, hi_name))

    @classmethod
    def heavy_truck(cls) -> VehicleParams:
        """Return the paper's parameters with an 18 t mass instead of Table II's 1800 kg.

        Table II's ``m = 1800 kg`` does not fit the rest of the table (DESIGN.md section 6):
        ``I_z = 130,422 kg m^2``, tyre peaks ``D_f + D_r = 144 kN`` and the force bounds
        ``F_x in [-211, 106] kN`` all fit a truck of about 18 t (peaks of 0.8 g, accelerations of
        +6/-12 m/s^2). With 1800 kg the lateral dynamics are stiff (about 28 1/s at 20 m/s)
        and the tyre peaks would be 8 g. The default keeps the paper's value for reproduction.

        Returns
        -------
        VehicleParams
            Table II/III values with ``m = 18000.0`` kg.
        """
        return cls(m=18000.0)

    @classmethod
    def preset(cls, name: str) -> VehicleParams:
        """A named parameter set: one of :data:`PRESETS`.

        * ``"paper-table-ii"``: Tables II and III as printed (``m = 1800 kg``, ideal actuators,
          no resistance); kept for ``reproduce`` and for comparison.
        * ``"default"``: :meth:`default_truck`, a truck whose parameters fit each other.

        Raises
        ------
        ParameterError
            For an unknown name (``.field`` is ``"preset"``).
        """
        if name == "paper-table-ii":
            return cls()
        if name == "default":
            return cls.default_truck()
        raise ParameterError("preset", f"expected one of {', '.join(PRESETS)}, got {name!r}")

    @classmethod
    def default_truck(cls) -> VehicleParams:
        """An 18 t two-axle truck whose mass, tyres, drive, brakes and actuators fit together.

        * Mass 18 t: the mass Table II's inertia (130,422 kg m^2) and tyre peaks fit
          (D_f + D_r = 144 kN = 0.82 g; DESIGN.md section 6). Axles, inertia and Magic Formula
          factors are Table II's; each axle's peak D is its friction limit (friction ellipse).
        * Drive: 240 kW at the wheels (a 320 hp engine less driveline losses), at most 45 kN of
          tractive force (2.5 m/s^2), lag 0.3 s. Brakes: 115 kN (6.4 m/s^2, above UN R13's
          5 m/s^2 for heavy vehicles), lag 0.25 s; the delivered force changes by at most
          200 kN/s (pneumatic brakes reach full force in about 0.6 s).
        * Steering: road-wheel angle within +-0.6 rad (about 34 degrees), at most 0.35 rad/s
          (a steering wheel turned at 400 degrees/s through a 20:1 ratio), lag 0.05 s.
        * Resistances: rolling c_rr = 0.006, air drag c_d A = 5.4 m^2 (c_d 0.6 on 9 m^2).
        * Speed range: standstill to 35 m/s (Table III's v_max); below 3 m/s the single-track
          model blends into the kinematic one (fully kinematic below 1.5 m/s).

        Returns
        -------
        VehicleParams
        """
        return cls(
            m=18000.0,
            F_x_min=-115000.0,
            F_x_max=45000.0,
            delta_f_min=-0.6,
            delta_f_max=0.6,
            v_x_min=0.0,
            v_x_max=35.0,
            engine_power=240000.0,
            F_x_rate_max=200000.0,
            drive_time_constant=0.3,
            brake_time_constant=0.25,
            delta_f_rate_max=0.35,
            steer_time_constant=0.05,
            c_rr=0.006,
            c_d_A=5.4,
            friction_ellipse=True,
            v_blend=1.5,
        )

    def resistance(self, v_x: float) -> float:
        """Rolling resistance and air drag at ``v_x`` [N] (>= 0 for ``v_x >= 0``).

        ``c_rr m g tanh(v_x / 0.1) + rho c_d A v_x |v_x| / 2``: the rolling term fades out below
        about 0.1 m/s, so that a standing truck is not pushed backwards. The plant evaluates the
        same expression on casadi symbols.
        """
        return float(_resistance(v_x, self, _MATH_OPS))

    def drive_force_limit(self, v_x: float) -> float:
        """Largest drive force the engine delivers at ``v_x`` [N]: ``min(F_x_max, P / v_x)``."""
        return float(_drive_limit(v_x, self, _MATH_OPS))

    def net_drive_force(self, v_x: float) -> float:
        """Drive force left for accelerating at ``v_x`` [N]: the engine's less the resistance."""
        return self.drive_force_limit(v_x) - self.resistance(v_x)


def _steady_rear_slip(p: VehicleParams, v_x: Any, gamma: Any) -> tuple[Any, Any]:
    """Rear slip angle [rad] of the steady turn at ``(v_x, gamma)`` and the slope of (4) there.

    In a steady turn of (2) (``v_y_dot = gamma_dot = 0``) the axles carry the centripetal force
    ``m v_x gamma`` in the ratio (2c) gives, the rear ``F_yr = m v_x gamma l_f / (l_f + l_r)``;
    the Magic Formula (4) is inverted for it by Newton's method from the linear guess
    ``F_yr / (B_r C_r D_r)`` (it rises monotonically up to its peak; a force beyond the peak, a
    turn the tyres cannot hold, is given the peak's slip angle). Elementwise on arrays; plain
    numbers on the math backend (the hot path: the controllers solve it every step).
    """
    B, C, D, E = p.B_r, p.C_r, p.D_r, p.E_r
    kind = _backend(v_x, gamma)
    ops = _ops(kind)
    clip = _clip_number if kind == _MATH else np.clip
    force = p.m * v_x * gamma * p.l_f / (p.l_f + p.l_r)
    peak = _rear_peak_slip(B, C, D, E)
    held = 0.999 * float(magic_formula(peak, B, C, D, E))  # just below the peak force
    force = clip(force, -held, held)
    alpha = force / (B * C * D)
    for _ in range(_NEWTON_STEPS):
        value, slope = _mf_and_slope(alpha, B, C, D, E, ops)
        alpha = clip(alpha - (value - force) / slope, -peak, peak)
    return alpha, _mf_and_slope(alpha, B, C, D, E, ops)[1]


def _clip_number(x: float, lo: float, hi: float) -> float:
    """``x`` within ``[lo, hi]`` (``np.clip`` for plain numbers)."""
    return min(max(x, lo), hi)


def _mf_and_slope(
    alpha: Any, B: float, C: float, D: float, E: float,
    ops: tuple[Callable[[Any], Any], Callable[[Any], Any], Callable[[Any], Any]],
) -> tuple[Any, Any]:  # fmt: skip
    """The Magic Formula (3)-(4) (corrected sign) and its derivative in ``alpha`` [N, N/rad].

    ``ops``: ``(sin, cos, atan)`` of the backend (:func:`_ops`).
    """
    sin, cos, atan = ops
    Ba = B * alpha
    phi = Ba - E * (Ba - atan(Ba))
    dphi = B - E * (B - B / (1.0 + Ba * Ba))
    arg = C * atan(phi)
    return D * sin(arg), D * cos(arg) * C / (1.0 + phi * phi) * dphi


#: Newton steps of the inverted Magic Formula (from the linear guess: 1e-12 rad after four).
_NEWTON_STEPS = 5


@lru_cache(maxsize=8)
def _rear_peak_slip(B: float, C: float, D: float, E: float) -> float:
    """:func:`peak_slip_angle`, once per set of factors (it is found numerically)."""
    return peak_slip_angle(B, C, D, E)


def sideslip_lever(p: VehicleParams, v_x: Any, gamma: Any = 0.0) -> Any:
    """``d v_y / d gamma`` [m] of the steady turns of (2)-(5) at ``v_x`` [m/s], ``gamma`` [rad/s].

    The lever of the sideslip: in a steady turn (``v_y_dot = gamma_dot = 0``) the rear axle
    carries ``F_yr = m v_x gamma l_f / (l_f + l_r)`` at the slip angle
    ``alpha_r = (l_r gamma - v_y) / v_x`` (5b), so ``v_y = l_r gamma - v_x alpha_r(F_yr)`` and

        d v_y / d gamma = l_r - m v_x^2 l_f / ((l_f + l_r) C_r(alpha_r)),

    ``C_r(alpha_r)`` the slope of (4) there (``B_r C_r D_r`` at ``gamma = 0``). Slowly the rear
    axle rolls without slip (``v_y = l_r gamma``, the kinematic turn); above
    ``sqrt(l_r (l_f + l_r) C_r / (m l_f))`` (9.7 m/s for the default 18 t truck) the lever is
    negative: the rear slips outwards and the centre of gravity with it, -12.9 m at 30 m/s. A
    two-input truck has no lateral speed of its own: near a steady turn, a change of its yaw
    rate changes its ``v_y`` by this lever. ``v_x`` and ``gamma`` may be numbers or arrays.
    """
    _, slope = _steady_rear_slip(p, v_x, gamma)
    return p.l_r - p.m * v_x * v_x * p.l_f / ((p.l_f + p.l_r) * slope)


def sideslip_delay(p: VehicleParams, v_x: float, gamma: float = 0.0) -> float:
    """How long [s] the sideslip of a truck that keeps to its path lags the steady turn's.

    On its path (lateral offset 0, ``v_x`` constant) the centre of gravity has the lateral
    acceleration ``v_x^2 kappa`` of the path and the heading ``-v_y / v_x`` relative to it, so
    that ``gamma = v_x kappa - v_y_dot / v_x``. Then (2b) and (2c) leave the rear axle
    ``F_yr = (l_f m v_x^2 kappa - I_z gamma_dot) / (l_f + l_r)``, and with (5b) linearised at the
    steady turn (the slope ``C`` of (4) there, :func:`sideslip_lever`'s ``lever``) the path
    leaves the truck one way to slip sideways, the zero dynamics

        I_z / (C L) v_y'' + l_r / v_x v_y' + v_y = lever v_x kappa + I_z v_x^2 / (C L) kappa_dot,

    ``L = l_f + l_r``. Its right side is the steady sideslip ``lever v_x kappa``
    (:func:`steady_sideslip`) delayed by ``-I_z v_x / (C L lever)``, and its left side delays it
    by ``l_r / v_x`` more: at low frequency ``v_y(t) = v_y,steady(t - tau)`` with

        tau = l_r / v_x + I_z v_x / (C L (-lever)),

    0.14 s at 33 m/s, 0.20 s at 25 m/s and 0.43 s at 15 m/s for the default 18 t truck. (The
    oscillatory part, about 0.7 Hz and lightly damped at 33 m/s, is left out: it is the zero
    dynamics of following the path exactly, which no reference should ask for.) A turn whose
    sideslip is asked for without the delay is asked to slip sideways before the tyres can, and
    to turn its body into the curve before that: its centre of gravity then cuts into the curve
    at the entry and out of it at the exit. Where the rear rolls without slipping outwards
    (``lever >= 0``, below 9.7 m/s) the sideslip is the small kinematic one, and the delay is 0;
    just above, where the lever is near 0, the formula grows without bound while the sideslip
    it delays vanishes: it is capped at :data:`SIDESLIP_DELAY_MAX`.
    """
    if not v_x > 0.0:
        return 0.0
    _, slope = _steady_rear_slip(p, v_x, gamma)
    length = p.l_f + p.l_r
    lever = p.l_r - p.m * v_x * v_x * p.l_f / (length * slope)
    if not lever < 0.0:
        return 0.0
    tau = p.l_r / v_x + p.I_z * v_x / (slope * length * -lever)
    return float(min(tau, SIDESLIP_DELAY_MAX))


#: Cap of :func:`sideslip_delay` [s]: reached at 11.4 m/s for the default truck, where the
#: steady sideslip of a 600 m curve is 1.1 cm/s (of a 100 m one, 6.5 cm/s).
SIDESLIP_DELAY_MAX = 1.0


def steady_sideslip(p: VehicleParams, v_x: float, curvature: float) -> float:
    """Lateral speed ``v_y`` [m/s] of the steady turn of (2)-(5) of ``curvature`` [1/m] at ``v_x``.

    The yaw rate is ``gamma = v_x kappa`` and ``v_y = l_r gamma - v_x alpha_r`` with the rear
    slip angle that carries the rear axle's share of the centripetal force (the Magic Formula
    (4) inverted, :func:`sideslip_lever`): the steady state of the NMPC's model (2), so that the
    reference (33) built on it can be held exactly. An 18 t truck at 25 m/s on a 500 m curve
    slips sideways at about 0.4 m/s: its body points into the curve.
    """
    gamma = v_x * curvature
    alpha, _ = _steady_rear_slip(p, v_x, gamma)
    return float(p.l_r * gamma - v_x * alpha)


#: Names accepted by :meth:`VehicleParams.preset` (``[vehicle] preset`` in a scenario).
PRESETS = ("default", "paper-table-ii")
#: Standard gravity [m/s^2].
GRAVITY = 9.81
#: Speed scale below which rolling resistance and brakes fade out at standstill [m/s].
_V_STICTION = 0.1


def _contains_zero(lo_name: str, lo: float, hi_name: str, hi: float) -> None:
    """Refuse an interval that does not hold 0 in its interior, naming the side at fault."""
    finite(lo_name, lo)
    finite(hi_name, hi)
    if not lo < 0:
        raise ParameterError(
            lo_name,
            f"expected a negative number (0 must lie inside [{lo_name}, {hi_name}]), got {lo!r}",
        )
    if not hi > 0:
        raise ParameterError(
            hi_name,
            f"expected a positive number (0 must lie inside [{lo_name}, {hi_name}]), got {hi!r}",
        )


# --------------------------------------------------------------------------------------------
# Backend dispatch: math for plain numbers, numpy for arrays, casadi for symbols.
# --------------------------------------------------------------------------------------------


def _is_casadi(*values: object) -> bool:
    """Tell whether any value is a casadi object, without importing casadi."""
    return any(type(v).__module__.startswith("casadi") for v in values)


_MATH = "math"
_NUMPY = "numpy"
_CASADI = "casadi"


def _backend(*values: object) -> str:
    """Pick the backend for ``values``: casadi if any is casadi, math if all are numbers."""
    kind = _MATH
    for v in values:
        t = type(v)
        if t is float or t is int:  # the hot path: plain Python numbers
            continue
        if t.__module__.startswith("casadi"):
            return _CASADI
        if not isinstance(v, int | float):  # numpy float64 is a float: math handles it
            kind = _NUMPY
    return kind


def _ops(kind: str) -> tuple[Callable[[Any], Any], Callable[[Any], Any], Callable[[Any], Any]]:
    """Return ``(sin, cos, atan)`` of a backend."""
    if kind == _MATH:
        return math.sin, math.cos, math.atan
    if kind == _NUMPY:
        return np.sin, np.cos, np.arctan
    import casadi

    return casadi.sin, casadi.cos, casadi.atan


def _stack(kind: str, *rows: Expr) -> Expr:
    """Stack scalars/rows into a column: a numpy array (rows broadcast) or casadi ``vertcat``."""
    if kind == _MATH:
        return np.array(rows, dtype=float)
    if kind == _NUMPY:
        return np.stack(np.broadcast_arrays(*rows))
    import casadi

    return casadi.vertcat(*rows)


def _components(v: Expr, n: int) -> list[Any]:
    """Split ``v`` along its first axis into ``n`` entries (Python floats for a 1-D array)."""
    if type(v) is np.ndarray and v.ndim == 1:
        out: list[Any] = v.tolist()  # plain floats: the fast scalar path
    elif _is_casadi(v):
        out = [v[j] for j in range(n)]
    elif isinstance(v, np.ndarray):
        out = list(v)  # rows of a batch, shape (n, N)
    else:
        out = list(v)
    if len(out) != n:
        raise ValueError(f"expected {n} components along the first axis, got {len(out)}")
    return out


# --------------------------------------------------------------------------------------------
# The equations. Each is written once, generic over (sin, atan).
# --------------------------------------------------------------------------------------------


def _mf(alpha: Expr, B: float, C: float, D: float, E: float, sin: Any, atan: Any) -> Expr:
    # (3)-(4) with the corrected sign: the force opposes the slip.
    Ba = B * alpha
    return D * sin(C * atan(Ba - E * (Ba - atan(Ba))))


def _slip(v_x: Expr, v_y: Expr, gamma: Expr, delta_f: Expr, p: VehicleParams) -> tuple[Expr, Expr]:
    alpha_f = delta_f - (v_y + p.l_f * gamma) / v_x  # (5a)
    alpha_r = (p.l_r * gamma - v_y) / v_x  # (5b)
    return alpha_f, alpha_r


def _forces(
    v_x: Expr, v_y: Expr, gamma: Expr, delta_f: Expr, p: VehicleParams, sin: Any, atan: Any
) -> tuple[Expr, Expr]:
    alpha_f, alpha_r = _slip(v_x, v_y, gamma, delta_f, p)
    F_yf = _mf(alpha_f, p.B_f, p.C_f, p.D_f, p.E_f, sin, atan)  # (3)
    F_yr = _mf(alpha_r, p.B_r, p.C_r, p.D_r, p.E_r, sin, atan)  # (4)
    return F_yf, F_yr


def _single_track(
    v_x: Expr, v_y: Expr, gamma: Expr, F_x: Expr, F_yf: Expr, F_yr: Expr, p: VehicleParams
) -> tuple[Expr, Expr, Expr]:
    """(2a)-(2c) for given longitudinal and axle lateral forces."""
    v_x_dot = v_y * gamma + F_x / p.m  # (2a)
    v_y_dot = -v_x * gamma + (F_yf + F_yr) / p.m  # (2b)
    gamma_dot = (p.l_f * F_yf - p.l_r * F_yr) / p.I_z  # (2c)
    return v_x_dot, v_y_dot, gamma_dot


def _body_rates(
    v_x: Expr,
    v_y: Expr,
    gamma: Expr,
    F_x: Expr,
    delta_f: Expr,
    p: VehicleParams,
    sin: Any,
    atan: Any,
) -> tuple[Expr, Expr, Expr]:
    if p.v_blend > 0:  # the low-speed blend needs min/max/tan of the same backend
        return _blended_rates(v_x, v_y, gamma, F_x, delta_f, p, _ops_of(sin))
    F_yf, F_yr = _forces(v_x, v_y, gamma, delta_f, p, sin, atan)
    return _single_track(v_x, v_y, gamma, F_x, F_yf, F_yr, p)


@dataclass(frozen=True, slots=True)
class _Ops:
    """The elementary functions of one backend (math, numpy or casadi)."""

    sin: Any
    cos: Any
    atan: Any
    tan: Any
    tanh: Any
    fabs: Any
    fmin: Any
    fmax: Any
    sqrt: Any
    if_else: Any  # (condition, value if true, value if false)


def _math_if_else(c: Any, a: Any, b: Any) -> Any:
    return a if c else b


_MATH_OPS = _Ops(math.sin, math.cos, math.atan, math.tan, math.tanh, abs, min, max, math.sqrt,
                 _math_if_else)  # fmt: skip
_NUMPY_OPS = _Ops(np.sin, np.cos, np.arctan, np.tan, np.tanh, np.abs, np.minimum, np.maximum,
                  np.sqrt, np.where)  # fmt: skip


@lru_cache(maxsize=1)
def _casadi_ops() -> _Ops:
    import casadi as ca

    return _Ops(ca.sin, ca.cos, ca.atan, ca.tan, ca.tanh, ca.fabs, ca.fmin, ca.fmax, ca.sqrt,
                ca.if_else)  # fmt: skip


def _ops_of(sin: Any) -> _Ops:
    """The backend whose ``sin`` is ``sin``."""
    if sin is math.sin:
        return _MATH_OPS
    if sin is np.sin:
        return _NUMPY_OPS
    return _casadi_ops()


def _resistance(v_x: Expr, p: VehicleParams, k: _Ops) -> Expr:
    """Rolling resistance and air drag [N]: ``c_rr m g tanh(v_x / 0.1) + rho c_d A v_x |v_x| / 2``.

    The rolling term fades out below about 0.1 m/s, so that a standing truck is not pushed
    backwards.
    """
    rolling = p.c_rr * p.m * GRAVITY * k.tanh(v_x / _V_STICTION)
    return rolling + 0.5 * p.rho_air * p.c_d_A * v_x * k.fabs(v_x)


def _drive_limit(v_x: Expr, p: VehicleParams, k: _Ops) -> Expr:
    """Largest drive force the engine delivers at ``v_x`` [N]: ``min(F_x_max, P / v_x)``."""
    if math.isinf(p.engine_power):
        return p.F_x_max
    return k.fmin(p.F_x_max, p.engine_power / k.fmax(v_x, 1e-3))


#: Time constant with which v_y and gamma follow the kinematic model at low speed [s].
KINEMATIC_TIME_CONSTANT = 0.1


def _blended_rates(
    v_x: Expr,
    v_y: Expr,
    gamma: Expr,
    F_x: Expr,
    delta_f: Expr,
    p: VehicleParams,
    k: _Ops,
    lateral_scale: tuple[Expr, Expr] = (1.0, 1.0),
) -> tuple[Expr, Expr, Expr]:
    """(2) blended into the kinematic single-track model below ``2 v_blend`` (beyond the paper).

    Above ``2 v_blend`` (and always with ``v_blend = 0``) this is (2a)-(2c) exactly. Below
    ``v_blend`` the truck rolls without slip: ``gamma -> v_x tan(delta_f) / (l_f + l_r)`` and
    ``v_y -> l_r gamma`` with the time constant :data:`KINEMATIC_TIME_CONSTANT`, and
    ``v_x_dot = F_x / m``; in between the two right-hand sides are blended by a smoothstep in
    ``v_x``. The slip angles (5) divide by ``max(v_x, v_blend / 2)``, so the model is finite at
    standstill (as in the CommonRoad vehicle models, which switch to the kinematic model at low
    speed). ``lateral_scale`` multiplies the front and rear lateral forces (the plant's friction
    ellipse).
    """
    v_s = k.fmax(v_x, 0.5 * p.v_blend) if p.v_blend > 0 else v_x
    F_yf, F_yr = _forces(v_s, v_y, gamma, delta_f, p, k.sin, k.atan)  # (3)-(5), bounded speed
    dynamic = _single_track(
        v_x, v_y, gamma, F_x, lateral_scale[0] * F_yf, lateral_scale[1] * F_yr, p
    )
    if p.v_blend <= 0:
        return dynamic
    w = k.fmin(k.fmax((v_x - p.v_blend) / p.v_blend, 0.0), 1.0)
    w = w * w * (3.0 - 2.0 * w)  # smoothstep: 0 below v_blend, 1 above 2 v_blend
    gamma_kin = v_x * k.tan(delta_f) / (p.l_f + p.l_r)
    kinematic = (
        F_x / p.m,
        (p.l_r * gamma_kin - v_y) / KINEMATIC_TIME_CONSTANT,
        (gamma_kin - gamma) / KINEMATIC_TIME_CONSTANT,
    )
    v_x_dot, v_y_dot, gamma_dot = (
        w * d + (1.0 - w) * q for d, q in zip(dynamic, kinematic, strict=True)
    )
    return v_x_dot, v_y_dot, gamma_dot


def _pose(
    psi: Expr, v_x: Expr, v_y: Expr, gamma: Expr, sin: Any, cos: Any
) -> tuple[Expr, Expr, Expr]:
    # Body velocity rotated into the global frame; psi_dot = gamma (the paper's phi_dot = gamma).
    c = cos(psi)
    s = sin(psi)
    return v_x * c - v_y * s, v_x * s + v_y * c, gamma


# --------------------------------------------------------------------------------------------
# Public functions.
# --------------------------------------------------------------------------------------------


def magic_formula(alpha: Expr, B: float, C: float, D: float, E: float) -> Expr:
    """Lateral tyre force of one axle, Magic Formula (3)-(4) with the sign corrected.

    ``F = +D sin(C atan(B alpha - E (B alpha - atan(B alpha))))``: the paper prints ``-D``,
    which with the slip angles (5) makes straight driving unstable (module docstring). With
    this sign the force has the sign of the slip angle, i.e. it opposes the sliding.

    Parameters
    ----------
    alpha
        Slip angle [rad]: a number, a numpy array (elementwise) or a casadi expression.
    B, C, D, E
        Stiffness [1/rad], shape [-], peak [N] and curvature [-] factors.

    Returns
    -------
    float or numpy.ndarray or casadi expression
        Lateral force [N], same kind and shape as ``alpha``.
    """
    sin, _, atan = _ops(_backend(alpha))
    return _mf(alpha, B, C, D, E, sin, atan)


def slip_angles(
    v_x: Expr, v_y: Expr, gamma: Expr, delta_f: Expr, p: VehicleParams
) -> tuple[Expr, Expr]:
    """Front and rear slip angles (5), exactly as printed in the paper.

    Parameters
    ----------
    v_x, v_y, gamma
        Longitudinal speed [m/s] (> 0), lateral speed [m/s], yaw rate [rad/s].
    delta_f
        Front steer angle [rad].
    p
        Vehicle parameters (``l_f``, ``l_r``).

    Returns
    -------
    alpha_f, alpha_r
        ``delta_f - (v_y + l_f gamma) / v_x`` (5a) and ``(l_r gamma - v_y) / v_x`` (5b) [rad].
    """
    return _slip(v_x, v_y, gamma, delta_f, p)


def peak_slip_angle(B: float, C: float, D: float, E: float) -> float:
    """Slip angle [rad] at which the Magic Formula (3)-(4) reaches its peak ``D``.

    The force peaks where ``C atan(phi) = pi/2``, ``phi = (1 - E) B alpha + E atan(B alpha)``:
    for ``E <= 1`` ``phi`` rises monotonically, and ``phi(alpha) = tan(pi / (2 C))`` is solved by
    bisection on ``[0, pi/2]`` to the last bit (``pi/2`` when the peak lies beyond it, as for
    ``C <= 1``). For ``E > 1`` the curve is searched numerically (scipy). The exact root does not
    depend on ``D``; a numerical search to 1e-10 did (2e-10 rad apart with Table II's factors).
    """
    if E > 1.0:
        from scipy.optimize import minimize_scalar

        res = minimize_scalar(
            lambda a: -float(magic_formula(a, B, C, D, E)), bounds=(0.0, math.pi / 2),
            method="bounded", options={"xatol": 1e-10},
        )  # fmt: skip
        return float(res.x)
    lo, hi = 0.0, math.pi / 2
    if C <= 1.0:
        return hi
    target = math.tan(math.pi / (2.0 * C))

    def phi(a: float) -> float:
        return (1.0 - E) * B * a + E * math.atan(B * a)

    if phi(hi) <= target:
        return hi
    while True:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):  # adjacent floats: the root lies between them
            return lo if abs(phi(lo) - target) <= abs(phi(hi) - target) else hi
        if phi(mid) < target:
            lo = mid
        else:
            hi = mid


def lateral_forces(
    v_x: Expr, v_y: Expr, gamma: Expr, delta_f: Expr, p: VehicleParams
) -> tuple[Expr, Expr]:
    """Front and rear axle lateral forces, (3)-(4) with the corrected sign applied to (5).

    Parameters
    ----------
    v_x, v_y, gamma
        Longitudinal speed [m/s] (> 0), lateral speed [m/s], yaw rate [rad/s].
    delta_f
        Front steer angle [rad].
    p
        Vehicle parameters.

    Returns
    -------
    F_yf, F_yr
        Lateral forces of the front and the rear axle [N], positive to the left.
    """
    sin, _, atan = _ops(_backend(v_x, v_y, gamma, delta_f))
    return _forces(v_x, v_y, gamma, delta_f, p, sin, atan)


def dynamics(xhat: Expr, uhat: Expr, p: VehicleParams) -> Expr:
    """Body-frame dynamics (2a)-(2c): ``d/dt [v_x, v_y, gamma]``.

    Tyre forces from the Magic Formula with the sign corrected (``F = +D sin(...)``, see
    :func:`magic_formula`) and the slip angles (5) as printed.

    Parameters
    ----------
    xhat
        ``[v_x, v_y, gamma]`` in [m/s, m/s, rad/s], ``v_x > 0``: a sequence or 1-D array of
        length 3, an array of shape ``(3, N)`` (a batch, one column per state), or a casadi
        ``SX``/``MX`` column.
    uhat
        ``[F_x, delta_f]`` in [N, rad]: same kinds; a batch broadcasts against ``xhat``.
    p
        Vehicle parameters.

    Returns
    -------
    numpy.ndarray or casadi expression
        ``[v_x_dot, v_y_dot, gamma_dot]``: shape ``(3,)`` or ``(3, N)`` for numbers, a 3x1
        casadi column for symbols.
    """
    v_x, v_y, gamma = _components(xhat, 3)
    F_x, delta_f = _components(uhat, 2)
    kind = _backend(v_x, v_y, gamma, F_x, delta_f)
    sin, _, atan = _ops(kind)
    return _stack(kind, *_body_rates(v_x, v_y, gamma, F_x, delta_f, p, sin, atan))


def pose_rates(psi: Expr, v_x: Expr, v_y: Expr, gamma: Expr) -> Expr:
    """Global kinematics of the centre of gravity: ``[x_dot, y_dot, psi_dot]``.

    Parameters
    ----------
    psi
        Heading [rad] from the global x axis, counter-clockwise.
    v_x, v_y, gamma
        Body longitudinal and lateral (left-positive) speed [m/s], yaw rate [rad/s].

    Returns
    -------
    numpy.ndarray or casadi expression
        ``[v_x cos psi - v_y sin psi, v_x sin psi + v_y cos psi, gamma]``.
    """
    kind = _backend(psi, v_x, v_y, gamma)
    sin, cos, _ = _ops(kind)
    return _stack(kind, *_pose(psi, v_x, v_y, gamma, sin, cos))


def plant_rhs(state: Expr, uhat: Expr, p: VehicleParams) -> Expr:
    """Right-hand side of the 6-state plant ``[x, y, psi, v_x, v_y, gamma]``.

    Parameters
    ----------
    state
        ``[x, y, psi, v_x, v_y, gamma]`` [m, m, rad, m/s, m/s, rad/s]; length 6, shape
        ``(6, N)`` or a casadi column.
    uhat
        ``[F_x, delta_f]`` [N, rad].
    p
        Vehicle parameters.

    Returns
    -------
    numpy.ndarray or casadi expression
        ``[x_dot, y_dot, psi_dot, v_x_dot, v_y_dot, gamma_dot]``: :func:`pose_rates` on top of
        :func:`dynamics` (2a)-(2c).
    """
    _, _, psi, v_x, v_y, gamma = _components(state, 6)
    F_x, delta_f = _components(uhat, 2)
    kind = _backend(psi, v_x, v_y, gamma, F_x, delta_f)
    sin, cos, atan = _ops(kind)
    return _stack(
        kind,
        *_pose(psi, v_x, v_y, gamma, sin, cos),
        *_body_rates(v_x, v_y, gamma, F_x, delta_f, p, sin, atan),
    )


def rk4_step(
    f: Callable[[Expr, Expr], Expr], x: Expr, u: Expr, dt: float, n_substeps: int = 1
) -> Expr:
    """One fixed-step classical Runge-Kutta (RK4) step of ``x_dot = f(x, u)``.

    ``u`` is held constant over ``dt``; the step is split into ``n_substeps`` equal sub-steps.

    Parameters
    ----------
    f
        Right-hand side ``f(x, u) -> x_dot``, returning the same kind as ``x``.
    x
        State: a numpy array (or sequence, converted) or a casadi expression.
    u
        Input, passed through to ``f``.
    dt
        Step length [s], > 0.
    n_substeps
        Number of equal RK4 sub-steps in ``dt``, >= 1.

    Returns
    -------
    numpy.ndarray or casadi expression
        The state after ``dt``.

    Raises
    ------
    ParameterError
        If ``dt`` is not a positive finite number or ``n_substeps`` not a whole number >= 1.
    """
    positive("dt", dt)
    positive_int("n_substeps", n_substeps)
    if not _is_casadi(x):
        x = np.asarray(x, dtype=float)
    h = dt / n_substeps
    for _ in range(n_substeps):
        k1 = f(x, u)
        k2 = f(x + (0.5 * h) * k1, u)
        k3 = f(x + (0.5 * h) * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


#: Compiled single-state plant steps by ``(p, dt, n_substeps)``, built at first use and shared
#: by every truck of the process (calls are sequential; the output is copied at once).
_PLANT_STEPS: dict[tuple[VehicleParams, float, int], Any] = {}
#: ``(p, dt, n_substeps, function)`` of the last single-state call: the platoon steps every truck
#: with the same parameters object, and hashing its 22 fields for the dict costs about 1 us.
_last_step: tuple[Any, Any, Any, Any] = (None, None, None, None)


def _plant_step_function(p: VehicleParams, dt: float, n_substeps: int) -> Any:
    """The casadi function of one plant step, compiled to C if possible (cached per process).

    It is :func:`rk4_step` over :func:`plant_rhs` evaluated on ``SX`` symbols: the same
    equations as the Python-float path, compiled by :func:`controllers.codegen.cached_function`
    (found in the disk cache without building the graph). Returns a ``CompiledFunction``, or an
    ``InterpretedFunction`` (``.compiled`` is False) when no C compiler is found or compiling
    fails.
    """
    key = (p, dt, n_substeps)
    fun = _PLANT_STEPS.get(key)
    if fun is None:
        from controllers import codegen

        def build() -> Any:
            import casadi

            X = casadi.SX.sym("state", 6)
            U = casadi.SX.sym("uhat", 2)
            # float/int: a numpy scalar times an SX would build a numpy object array.
            x_next = rk4_step(lambda z, w: plant_rhs(z, w, p), X, U, float(dt), int(n_substeps))
            return casadi.Function(
                "plant_step", [X, U], [casadi.densify(x_next)], ["state", "uhat"], ["state_next"]
            )

        fun = _PLANT_STEPS[key] = codegen.cached_function(
            "plant_step", key, build, modules=(Path(__file__),)
        )
    return fun


def plant_step(
    state: ArrayLike, uhat: ArrayLike, dt: float, p: VehicleParams, n_substeps: int = 4
) -> FloatArray:
    """Advance the 6-state plant by ``dt`` with ``uhat`` held constant (RK4 sub-steps).

    With Table II's ``m = 1800 kg`` the lateral dynamics are stiff (about 28 1/s at 20 m/s),
    hence several RK4 sub-steps inside one inner-loop period ``tau2 = 0.05 s``.

    A single state (the plant's hot path) goes through compiled C when a C compiler is found:
    :func:`rk4_step` over :func:`plant_rhs` evaluated on casadi ``SX`` symbols, compiled by
    :func:`controllers.codegen.cached_function` once per ``(p, dt, n_substeps)`` and process
    (the first call builds it; the shared library is cached on disk). Without a compiler it
    runs :func:`rk4_step`'s scheme unrolled on Python floats over the same equations. A batch
    of shape ``(6, N)`` goes through :func:`rk4_step` and :func:`plant_rhs` on numpy arrays.
    All three evaluate the same equations and agree to rounding.

    Parameters
    ----------
    state
        ``[x, y, psi, v_x, v_y, gamma]`` [m, m, rad, m/s, m/s, rad/s], ``v_x > 0``; or ``(6, N)``.
    uhat
        ``[F_x, delta_f]`` [N, rad], held over ``dt`` (zero-order hold); or ``(2, N)``.
    dt
        Step length [s], > 0.
    p
        Vehicle parameters.
    n_substeps
        Number of equal RK4 sub-steps, >= 1.

    Returns
    -------
    numpy.ndarray
        The state after ``dt``, same shape as ``state`` (a new array).

    Raises
    ------
    ParameterError
        If ``dt`` or ``n_substeps`` is invalid, or ``v_x <= 0`` (``"state.v_x"``).
    ValueError
        If ``state`` is not of shape ``(6,)`` or ``(6, N)``, or a single state's ``uhat`` does
        not hold 2 numbers.
    """
    positive("dt", dt)
    positive_int("n_substeps", n_substeps)
    s = np.asarray(state, dtype=float)
    if s.shape != (6,):
        if s.ndim < 1 or s.shape[0] != 6:
            raise ValueError(f"expected a state of shape (6,) or (6, N), got {s.shape}")
        if not np.all(s[3] > 0):
            raise ParameterError("state.v_x", "the single-track model needs v_x > 0")
        out: FloatArray = rk4_step(lambda z, w: plant_rhs(z, w, p), s, uhat, dt, n_substeps)
        return out
    v_x = s.item(3)
    if not v_x > 0:
        raise ParameterError("state.v_x", f"the single-track model needs v_x > 0, got {v_x!r}")
    global _last_step
    last_p, last_dt, last_n, fun = _last_step
    if not (p is last_p and dt == last_dt and n_substeps == last_n):
        fun = _plant_step_function(p, dt, n_substeps)
        _last_step = (p, dt, n_substeps, fun)
    if not fun.compiled:  # interpreted casadi is slower than the Python floats
        return _plant_step_python(s, uhat, dt, p, n_substeps)
    u = np.asarray(uhat, dtype=float)
    if u.shape != (2,):
        raise ValueError(f"expected uhat of shape (2,) for a single state, got {u.shape}")
    # The output buffer is reused by the next call: copy it.
    next_state: FloatArray = fun(s, u)[0][:, 0].copy()
    return next_state


def _plant_step_python(
    state: ArrayLike, uhat: ArrayLike, dt: float, p: VehicleParams, n_substeps: int = 4
) -> FloatArray:
    """Advance a single plant state by ``dt`` on Python floats (no C compiler found).

    :func:`rk4_step`'s scheme unrolled over the same equations as :func:`plant_rhs`: the
    single-state path of :func:`plant_step` when its casadi function is not compiled (interpreted
    casadi is slower than this), and the reference of the tests. Same parameters and result as
    :func:`plant_step` for a state of shape ``(6,)``.

    No validation: ``state`` holds 6 numbers with ``v_x > 0``, ``dt > 0``, ``n_substeps >= 1``.
    """
    X, Y, psi, v_x, v_y, gamma = np.asarray(state, dtype=float).tolist()
    F_x, delta_f = np.asarray(uhat, dtype=float).tolist()
    sin, cos, atan = math.sin, math.cos, math.atan
    pose, body = _pose, _body_rates
    h = dt / n_substeps
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n_substeps):
        # RK4 stages on floats (x and y do not enter the right-hand side): plant_rhs, unrolled.
        a1, b1, c1 = pose(psi, v_x, v_y, gamma, sin, cos)
        d1, e1, f1 = body(v_x, v_y, gamma, F_x, delta_f, p, sin, atan)
        s2 = (psi + hh * c1, v_x + hh * d1, v_y + hh * e1, gamma + hh * f1)
        a2, b2, c2 = pose(*s2, sin, cos)
        d2, e2, f2 = body(*s2[1:], F_x, delta_f, p, sin, atan)
        s3 = (psi + hh * c2, v_x + hh * d2, v_y + hh * e2, gamma + hh * f2)
        a3, b3, c3 = pose(*s3, sin, cos)
        d3, e3, f3 = body(*s3[1:], F_x, delta_f, p, sin, atan)
        s4 = (psi + h * c3, v_x + h * d3, v_y + h * e3, gamma + h * f3)
        a4, b4, c4 = pose(*s4, sin, cos)
        d4, e4, f4 = body(*s4[1:], F_x, delta_f, p, sin, atan)
        X += h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        Y += h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        psi += h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        v_x += h6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        v_y += h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
        gamma += h6 * (f1 + 2.0 * f2 + 2.0 * f3 + f4)
    return np.array([X, Y, psi, v_x, v_y, gamma])


def casadi_dynamics(p: VehicleParams) -> Any:
    """Build ``casadi.Function('f', [xhat, uhat], [xhat_dot])`` from :func:`dynamics`.

    The expression is :func:`dynamics` itself evaluated on ``SX`` symbols: no second copy of
    the equations.

    Parameters
    ----------
    p
        Vehicle parameters (baked into the function as constants).

    Returns
    -------
    casadi.Function
        ``f(xhat[3], uhat[2]) -> xhat_dot[3]``, continuous time (2a)-(2c).
    """
    import casadi

    xhat = casadi.SX.sym("xhat", 3)
    uhat = casadi.SX.sym("uhat", 2)
    return casadi.Function(
        "f", [xhat, uhat], [dynamics(xhat, uhat, p)], ["xhat", "uhat"], ["xhat_dot"]
    )


def casadi_discrete(p: VehicleParams, dt: float, n_substeps: int) -> Any:
    """Build a casadi Function of one RK4 step of :func:`dynamics`: the discrete model (6).

    The expression is :func:`rk4_step` applied to :func:`dynamics` on ``SX`` symbols, so it is
    the same arithmetic as ``rk4_step(lambda x, u: dynamics(x, u, p), x, u, dt, n_substeps)``.

    With Table II's ``m = 1800 kg`` the fast lateral eigenvalue is about -56 1/s at
    ``v_x = 10`` m/s: one RK4 step of ``tau2 = 0.05`` s is then outside RK4's stability region
    (discrete spectral radius about 1.013). Use ``n_substeps >= 2`` there; the 18 t truck is
    fine with one.

    Parameters
    ----------
    p
        Vehicle parameters.
    dt
        Step length [s] (e.g. ``tau2 = 0.05`` s, Table III), > 0.
    n_substeps
        Number of RK4 sub-steps inside ``dt``, >= 1.

    Returns
    -------
    casadi.Function
        ``F(xhat[3], uhat[2]) -> xhat_next[3]``.

    Raises
    ------
    ParameterError
        If ``dt`` or ``n_substeps`` is invalid.
    """
    import casadi

    xhat = casadi.SX.sym("xhat", 3)
    uhat = casadi.SX.sym("uhat", 2)
    x_next = rk4_step(lambda x, u: dynamics(x, u, p), xhat, uhat, dt, n_substeps)
    return casadi.Function("F", [xhat, uhat], [x_next], ["xhat", "uhat"], ["xhat_next"])


@lru_cache(maxsize=16)
def _jacobians(p: VehicleParams) -> Any:
    import casadi

    xhat = casadi.SX.sym("xhat", 3)
    uhat = casadi.SX.sym("uhat", 2)
    f = dynamics(xhat, uhat, p)
    return casadi.Function(
        "jacobians", [xhat, uhat], [casadi.jacobian(f, xhat), casadi.jacobian(f, uhat)]
    )


def linearise(xhat: ArrayLike, uhat: ArrayLike, p: VehicleParams) -> tuple[FloatArray, FloatArray]:
    """Continuous-time Jacobians of :func:`dynamics` at ``(xhat, uhat)``.

    Exact derivatives of the same symbolic expression (casadi ``jacobian``).

    Parameters
    ----------
    xhat
        ``[v_x, v_y, gamma]``, ``v_x > 0``.
    uhat
        ``[F_x, delta_f]``.
    p
        Vehicle parameters.

    Returns
    -------
    A : numpy.ndarray
        ``d xhat_dot / d xhat``, shape (3, 3).
    B : numpy.ndarray
        ``d xhat_dot / d uhat``, shape (3, 2).
    """
    x = np.asarray(xhat, dtype=float).reshape(3)
    u = np.asarray(uhat, dtype=float).reshape(2)
    A, B = _jacobians(p)(x, u)
    return np.array(A, dtype=float), np.array(B, dtype=float)
