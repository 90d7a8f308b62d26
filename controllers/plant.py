"""The truck plant: the model equations (2)-(5) plus what a real truck has and the NMPC lacks.

The paper's plant was TruckSim; the controllers then work against a vehicle that differs from
their model. This plant is :mod:`controllers.vehicle`'s equations (one source: the same
``_blended_rates`` the NMPC's model evaluates) with, on top:

* **actuators**: the commanded force ``F_x`` is clipped to the brakes ``F_x_min`` and to the
  drive's limit ``min(F_x_max, P / v_x)`` (engine power), then delivered through a first-order
  lag (``drive_time_constant`` or ``brake_time_constant``) whose rate is at most
  ``F_x_rate_max``; the steering angle follows its command through a lag
  ``steer_time_constant`` at most at ``delta_f_rate_max``, within ``[delta_f_min, delta_f_max]``;
* **resistances**: rolling resistance ``c_rr m g`` and air drag ``rho c_d A v_x^2 / 2``;
* **friction**: braking is split over the axles in proportion to their peaks ``D_f``, ``D_r``,
  the drive acts on the rear axle; each axle's longitudinal force is at most its peak, and its
  lateral force is scaled into the friction ellipse, ``F_y sqrt(1 - (F_x / D)^2)``;
* **standstill**: below ``2 v_blend`` the single-track model blends into the kinematic one
  (:func:`controllers.vehicle._blended_rates`), brakes and rolling resistance fade out below
  about 0.1 m/s and ``v_x`` never becomes negative (a truck that stops stays stopped).

The state is ``[x, y, psi, v_x, v_y, gamma, F_x_applied, delta_f_applied]`` (the last two: what
the actuators deliver [N, rad]), the command ``[F_x, delta_f]``. With the ``"paper-table-ii"``
preset (ideal actuators, no resistance, no ellipse) a step equals
:func:`controllers.vehicle.plant_step` to rounding (tested).

One step is a casadi function compiled to C (:func:`controllers.codegen.cached_function`), built
once per ``(parameters, dt, sub-steps)`` and process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers import codegen
from controllers import vehicle as vehicle_module
from controllers._checks import positive, positive_int
from controllers.errors import ParameterError
from controllers.vehicle import (
    _V_STICTION,
    VehicleParams,
    _blended_rates,
    _casadi_ops,
    _drive_limit,
    _Ops,
    _pose,
    _resistance,
)

FloatArray = NDArray[np.float64]

#: Names of the plant state's components, in order.
STATE_NAMES = ("x", "y", "psi", "v_x", "v_y", "gamma", "F_x_applied", "delta_f_applied")
#: Largest share of an axle's peak force its longitudinal force may take (keeps sqrt(.) > 0).
_MAX_LONGITUDINAL_SHARE = 0.995

_STEPS: dict[tuple[VehicleParams, float, int], Any] = {}


def _actuator_rate(target: Any, now: Any, tau: Any, rate: float, h: float, k: _Ops) -> Any:
    """Rate of a first-order actuator with a rate limit (a lag below ``h`` acts as ``h``)."""
    r = (target - now) / k.fmax(tau, h)
    return r if math.isinf(rate) else k.fmin(k.fmax(r, -rate), rate)


def actuator_rates(
    applied: tuple[Any, Any], command: tuple[Any, Any], v_x: Any, p: VehicleParams, h: float,
    k: _Ops, targets: tuple[Any, Any] | None = None,
) -> tuple[Any, Any]:  # fmt: skip
    """``(dF_x/dt [N/s], d delta_f/dt [rad/s])`` of the drive and steering actuators.

    The targets are the commands within what the brakes, the engine (at ``v_x``) and the steering
    stops deliver; each actuator follows its target through its lag (brakes or drive by the
    target's sign) at most at its rate limit. Ideal actuators (lag 0, no rate limit) have no rate
    here: the plant then applies the targets directly. One law for the plant and for the
    supervisor's actuator monitor (``controllers.supervisor``), on any backend ``k``.
    ``targets``: :func:`actuator_targets` of ``command`` and ``v_x``, if already computed (the
    monitor's sub-steps share them).
    """
    F_a, d_a = applied
    F_t, d_t = actuator_targets(command, v_x, p, k) if targets is None else targets
    F_dot, d_dot = 0.0 * F_a, 0.0 * d_a
    if not _ideal_drive(p):
        tau_F = k.if_else(F_t < 0, p.brake_time_constant, p.drive_time_constant)
        F_dot = _actuator_rate(F_t, F_a, tau_F, p.F_x_rate_max, h, k)
    if not _ideal_steering(p):
        d_dot = _actuator_rate(d_t, d_a, p.steer_time_constant, p.delta_f_rate_max, h, k)
    return F_dot, d_dot


def actuator_targets(
    command: tuple[Any, Any], v_x: Any, p: VehicleParams, k: _Ops
) -> tuple[Any, Any]:
    """The commands ``(F_x [N], delta_f [rad])`` within the brakes, the engine and the stops."""
    F_t = k.fmin(k.fmax(command[0], p.F_x_min), _drive_limit(v_x, p, k))
    d_t = k.fmin(k.fmax(command[1], p.delta_f_min), p.delta_f_max)
    return F_t, d_t


def _ideal_drive(p: VehicleParams) -> bool:
    """No lag and no rate limit on the longitudinal force: it is the command."""
    return p.drive_time_constant == 0 and p.brake_time_constant == 0 and math.isinf(p.F_x_rate_max)


def _ideal_steering(p: VehicleParams) -> bool:
    """No lag and no rate limit on the steering: the angle is the command."""
    return p.steer_time_constant == 0 and math.isinf(p.delta_f_rate_max)


def plant_rates(state: Any, command: Any, p: VehicleParams, h: float) -> Any:
    """Right-hand side of the 8-state plant, on casadi symbols.

    Parameters
    ----------
    state
        ``[x, y, psi, v_x, v_y, gamma, F_x_applied, delta_f_applied]`` (casadi column).
    command
        ``[F_x, delta_f]`` commanded [N, rad].
    p
        The truck.
    h
        The integration sub-step [s] (an actuator without lag follows within one sub-step).

    Returns
    -------
    casadi.SX
        The state's time derivative.
    """
    import casadi as ca

    k = _casadi_ops()
    _, _, psi, v_x, v_y, gamma, F_a, d_a = (state[j] for j in range(8))
    F_dot, d_dot = actuator_rates((F_a, d_a), (command[0], command[1]), v_x, p, h, k)
    F_t, d_t = actuator_targets((command[0], command[1]), v_x, p, k)
    if _ideal_drive(p):  # the paper's actuators: the command itself acts
        F_a = F_t
    if _ideal_steering(p):
        d_a = d_t
    # tyre forces: brakes over both axles by their peaks, drive on the rear axle
    fade = ca.tanh(v_x / _V_STICTION)  # brakes hold a standing truck, they do not reverse it
    F_b = ca.fmin(F_a, 0.0) * fade
    F_d = ca.fmax(F_a, 0.0)
    share_f = p.D_f / (p.D_f + p.D_r)
    F_xf = F_b * share_f
    F_xr = F_b * (1.0 - share_f) + F_d
    scale: tuple[Any, Any] = (1.0, 1.0)
    if p.friction_ellipse:
        lim_f, lim_r = _MAX_LONGITUDINAL_SHARE * p.D_f, _MAX_LONGITUDINAL_SHARE * p.D_r
        F_xf = ca.fmin(ca.fmax(F_xf, -lim_f), lim_f)
        F_xr = ca.fmin(ca.fmax(F_xr, -lim_r), lim_r)
        scale = (ca.sqrt(1.0 - (F_xf / p.D_f) ** 2), ca.sqrt(1.0 - (F_xr / p.D_r) ** 2))
    F_long = F_xf + F_xr - _resistance(v_x, p, k)
    body = _blended_rates(v_x, v_y, gamma, F_long, d_a, p, k, scale)
    pose = _pose(psi, v_x, v_y, gamma, k.sin, k.cos)
    return ca.vertcat(*pose, *body, F_dot, d_dot)


def _step_function(p: VehicleParams, dt: float, n_substeps: int) -> Any:
    """The compiled casadi function of one plant step (cached per process)."""
    key = (p, dt, n_substeps)
    fun = _STEPS.get(key)
    if fun is None:
        modules = (Path(__file__), Path(vehicle_module.__file__))
        fun = _STEPS[key] = codegen.cached_function(
            "truck_plant_step", key, lambda: _casadi_step(p, dt, n_substeps), modules=modules
        )
    return fun


def _casadi_step(p: VehicleParams, dt: float, n_substeps: int) -> Any:
    """The casadi function of one plant step: RK4 over :func:`plant_rates`, the command held."""
    import casadi as ca

    X = ca.SX.sym("state", 8)
    U = ca.SX.sym("command", 2)
    h = dt / n_substeps
    x = X
    for _ in range(n_substeps):  # classical RK4, the command held over dt
        k1 = plant_rates(x, U, p, h)
        k2 = plant_rates(x + 0.5 * h * k1, U, p, h)
        k3 = plant_rates(x + 0.5 * h * k2, U, p, h)
        k4 = plant_rates(x + h * k3, U, p, h)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        x = ca.vertcat(x[:3], ca.fmax(x[3], 0.0), x[4:])  # no reversing
    if _ideal_drive(p):  # report what acted: the command within the force bounds
        x[6] = ca.fmin(ca.fmax(U[0], p.F_x_min), p.F_x_max)
    if _ideal_steering(p):
        x[7] = ca.fmin(ca.fmax(U[1], p.delta_f_min), p.delta_f_max)
    return ca.Function("truck_plant_step", [X, U], [ca.densify(x)], ["state", "command"],
                       ["state_next"])  # fmt: skip


class TruckPlant:
    """The plant of one truck type: :meth:`step` advances a state by ``dt``.

    Parameters
    ----------
    params
        The truck.
    dt
        Step length [s] (the SUMO step, tau2).
    n_substeps
        RK4 sub-steps per step.
    """

    def __init__(self, params: VehicleParams, dt: float, n_substeps: int = 4) -> None:
        positive("dt", dt)
        positive_int("n_substeps", n_substeps)
        self.params, self.dt, self.n_substeps = params, dt, n_substeps
        self._fun = _step_function(params, dt, n_substeps)

    def initial_state(self, x: float, y: float, psi: float, v_x: float) -> FloatArray:
        """A truck driving straight at ``v_x``, its drive balancing the resistances."""
        return np.array([x, y, psi, v_x, 0.0, 0.0, self.params.resistance(v_x), 0.0])

    def step(self, state: ArrayLike, command: ArrayLike) -> FloatArray:
        """Advance ``state`` (8 numbers) by ``dt`` with ``command = [F_x, delta_f]`` held."""
        s = np.asarray(state, dtype=float)
        u = np.asarray(command, dtype=float)
        out: FloatArray = self._fun(s, u)[0][:, 0].copy()
        return out


# -- injected faults ---------------------------------------------------------------------------
#: The kinds of fault :class:`FaultInjector` can inject, and their actuators and modes.
FAULT_KINDS = ("yaw-disturbance", "actuator")
FAULT_ACTUATORS = ("drive", "brakes", "steering")
FAULT_MODES = ("lost", "stuck")


@dataclass(frozen=True, slots=True)
class PlantFault:
    """A fault injected into one truck's plant at time ``t`` (``[[fault]]`` of ``platoon.toml``).

    * ``"yaw-disturbance"``: an impulsive yaw moment (a gust, a tyre failure, a trailer that
      pushes): the yaw rate jumps by ``yaw_rate`` [rad/s] at ``t``, ``I_z yaw_rate`` [N m s].
    * ``"actuator"``: from ``t`` on, the ``actuator`` (``"drive"``: the engine's positive force;
      ``"brakes"``: the negative force; ``"steering"``) is ``"lost"`` (delivers nothing: no drive,
      no braking, the wheels return straight) or ``"stuck"`` (holds what it delivered at ``t``;
      the other longitudinal actuator still adds its part).
    """

    vehicle: str
    t: float  # [s]
    kind: str
    yaw_rate: float = 0.0  # [rad/s]
    actuator: str = ""
    mode: str = ""

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ParameterError("kind", f"expected one of {FAULT_KINDS}, got {self.kind!r}")
        if self.kind == "actuator":
            if self.actuator not in FAULT_ACTUATORS:
                raise ParameterError(
                    "actuator", f"expected one of {FAULT_ACTUATORS}, got {self.actuator!r}"
                )
            if self.mode not in FAULT_MODES:
                raise ParameterError("mode", f"expected one of {FAULT_MODES}, got {self.mode!r}")
        elif not math.isfinite(self.yaw_rate) or self.yaw_rate == 0.0:
            raise ParameterError("yaw_rate", f"expected a finite non-zero value, got "
                                             f"{self.yaw_rate!r}")  # fmt: skip

    def describe(self) -> str:
        """What the fault does, for the event that reports its injection."""
        if self.kind == "yaw-disturbance":
            return f"yaw disturbance of {self.yaw_rate:+g} rad/s"
        return f"{self.actuator} {self.mode}"


class FaultInjector:
    """Applies each :class:`PlantFault` to the plant's state and command, step by step.

    Call :meth:`apply` for each truck before its plant step: it returns the state and command the
    faulty truck really integrates, and the faults that started at this step (for their events).
    """

    def __init__(self, faults: tuple[PlantFault, ...] = ()) -> None:
        self.faults = faults
        self._started: dict[int, float] = {}  # fault index -> what it holds (a stuck value)

    def apply(
        self, vid: str, t: float, state: FloatArray, command: tuple[float, float]
    ) -> tuple[FloatArray, tuple[float, float], list[PlantFault]]:
        """The state and command of truck ``vid`` at ``t`` with its faults, and the new faults."""
        new: list[PlantFault] = []
        F, delta = command
        for i, f in enumerate(self.faults):
            if f.vehicle != vid or t < f.t - 1e-9:
                continue
            if i not in self._started:
                new.append(f)
                held = state[7] if f.actuator == "steering" else state[6]
                self._started[i] = float(held)
                if f.kind == "yaw-disturbance":  # an impulse: once
                    state = state.copy()
                    state[5] += f.yaw_rate
            if f.kind != "actuator":
                continue
            held = self._started[i]
            if f.actuator == "steering":
                delta = 0.0 if f.mode == "lost" else held
            elif f.actuator == "drive":  # the positive part: none, or held
                F = min(F, 0.0) + (max(held, 0.0) if f.mode == "stuck" else 0.0)
            else:  # brakes: the negative part
                F = max(F, 0.0) + (min(held, 0.0) if f.mode == "stuck" else 0.0)
        return state, (F, delta), new
