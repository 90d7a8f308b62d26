"""The supervisor's fault detection and minimal-risk manoeuvre (beyond the paper).

Each inner step, :class:`FaultMonitor` checks every controlled truck against its envelope; the
first check that fails is the truck's fault, reported once with its figures:

* a non-finite state or actuator reading;
* a heading error beyond ``heading_max`` (relative to the steady turn the road asks for, above
  ``check_speed``): the truck no longer points along its road;
* a slip angle beyond ``slip_max`` times the tyre's peak (5), on either axle (above
  ``check_speed``): the tyre has passed its peak, the truck is about to spin or slide;
* a lateral error beyond the state bounds (24) of a truck keeping its lane (Table III: 2 m,
  past the lane's marking: it has left its lane), or the body beyond the road's edge by more
  than ``road_margin`` (the bounds (23) of its lane);
* an actuator that does not do what it is told: the drive/brake force and the steering angle the
  truck's ECUs report are compared with what a healthy actuator would deliver for the commands
  (a twin of the actuator law :func:`controllers.plant.actuator_rates`, run from the commands
  alone); a deviation beyond ``force_deviation`` (as an acceleration) or ``steer_deviation``
  lasting ``deviation_time`` is a fault. A latent fault (lost brakes while the truck drives) is
  found when the truck first needs the actuator;
* ``solver_failures`` consecutive inner or outer solver failures (fallbacks).

A faulted truck performs the minimal-risk manoeuvre: it brakes to standstill in the lane it is
in, at ``mrm_deceleration`` reached with ``mrm_jerk`` (inside the envelope; a truck whose
steering failed at ``mrm_steering_deceleration`` and ``mrm_steering_jerk``), keeping its lane
with its own loops, and braking harder if the vehicle ahead needs it (collision avoidance). The
platoon's manoeuvres stop (``controllers.decision``). A faulted truck whose heading error
exceeds ``release_heading`` (it spins) or whose state is not finite is handed back to the
simulator's driver: a run never continues with a spinning truck under the platoon's control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers.errors import ParameterError
from controllers.plant import _ideal_drive, _ideal_steering, actuator_rates, actuator_targets
from controllers.vehicle import _MATH_OPS, VehicleParams, peak_slip_angle, slip_angles

FloatArray = NDArray[np.float64]

#: Euler sub-steps of the actuator twin per inner step.
_TWIN_SUBSTEPS = 4


@dataclass(frozen=True, slots=True)
class FaultParams:
    """Thresholds of the fault detection and the minimal-risk manoeuvre (``[supervisor]``)."""

    heading_max: float = 0.35  # heading error relative to the road's steady turn [rad] (20 deg)
    slip_max: float = 1.0  # slip angle as a fraction of the tyre's peak slip angle [-]
    road_margin: float = 0.5  # body beyond the road's edge [m]
    # actuator force deviation, as an acceleration [m/s^2] (the engine gives 0.7 at 20 m/s)
    force_deviation: float = 0.3
    steer_deviation: float = 0.02  # steering angle deviation [rad]
    deviation_time: float = 0.5  # an actuator deviation lasting this long is a fault [s]
    solver_failures: int = 10  # consecutive failed solves (0.5 s at tau2 = 0.05 s)
    check_speed: float = 3.0  # heading and slip are checked above this speed [m/s]
    mrm_deceleration: float = 2.0  # the minimal-risk manoeuvre's deceleration [m/s^2]
    mrm_jerk: float = 2.5  # its jerk [m/s^3] (ISO 15622's)
    # a truck that cannot steer stops as fast as the envelope lets it, to leave its lane by
    # as little as it can: on an arc of radius R it drifts s^2 / (2 R) over its stop's s [m]
    mrm_steering_deceleration: float = 3.5  # [m/s^2] (ISO 15622's d_max)
    mrm_steering_jerk: float = 5.0  # [m/s^3]
    release_heading: float = 0.8  # beyond this a faulted truck goes to the driver model [rad]

    def __post_init__(self) -> None:
        positive = ("heading_max", "slip_max", "road_margin", "force_deviation", "steer_deviation",
                    "deviation_time", "mrm_deceleration", "mrm_jerk", "mrm_steering_deceleration",
                    "mrm_steering_jerk")  # fmt: skip
        for name in positive:
            _checks.positive(name, getattr(self, name))
        _checks.nonnegative("check_speed", self.check_speed)
        _checks.positive_int("solver_failures", self.solver_failures)
        if not self.heading_max < self.release_heading <= math.pi:
            raise ParameterError(
                "release_heading",
                f"expected in (heading_max = {self.heading_max!r}, pi], got "
                f"{self.release_heading!r}",
            )


@dataclass(frozen=True, slots=True)
class TruckReading:
    """What the supervisor reads of one truck at an inner step (plain numbers)."""

    v_x: float  # [m/s]
    v_y: float  # [m/s]
    gamma: float  # yaw rate [rad/s]
    heading_error: float  # heading relative to the road's steady turn [rad]
    e_y: float  # lateral error to its desired centreline [m]
    e_y_bounds: tuple[float, float] | None  # (e_y_min, e_y_max) keeping it on the road (23) [m]
    actuators: tuple[float, float] | None  # reported [F_x [N], delta_f [rad]], None: unknown
    e_y_state: tuple[float, float] | None = None  # the state bounds (24) keeping its lane [m]
    solver_failed: bool = False  # the last inner or outer solve fell back


@dataclass
class _Track:
    """The monitor's memory of one truck."""

    twin: tuple[float, float] | None = None  # what healthy actuators would deliver now
    deviating: float = 0.0  # how long the actuators have deviated [s]
    failures: int = 0  # consecutive failed solves
    steering: bool = False  # the fault found is the steering's


class FaultMonitor:
    """Detects the faults of the module docstring, truck by truck.

    Parameters
    ----------
    vehicle
        The trucks (the actuator law and the tyres' peaks).
    params
        The thresholds.
    dt
        The inner step [s].
    """

    def __init__(self, vehicle: VehicleParams, params: FaultParams, dt: float) -> None:
        self.vehicle, self.params, self.dt = vehicle, params, dt
        p = vehicle
        self._peaks = (peak_slip_angle(p.B_f, p.C_f, p.D_f, p.E_f),
                       peak_slip_angle(p.B_r, p.C_r, p.D_r, p.E_r))  # fmt: skip
        self._tracks: dict[str, _Track] = {}

    def forget(self, vid: str) -> None:
        """Drop truck ``vid`` (it left, or was handed back)."""
        self._tracks.pop(vid, None)

    def check(self, vid: str, r: TruckReading) -> str:
        """The fault of truck ``vid`` at this step, as a reason with figures (``''``: none)."""
        p, tr = self.params, self._tracks.setdefault(vid, _Track())
        values = (r.v_x, r.v_y, r.gamma, r.heading_error, r.e_y, *(r.actuators or ()))
        if not all(math.isfinite(v) for v in values):
            return "state not finite"
        tr.failures = tr.failures + 1 if r.solver_failed else 0
        if tr.failures >= p.solver_failures:
            return f"{tr.failures} consecutive solver failures"
        if r.v_x >= p.check_speed:
            if abs(r.heading_error) > p.heading_max:
                return (f"heading error {r.heading_error:+.2f} rad beyond heading_max "
                        f"{p.heading_max:g} rad at {r.v_x:.1f} m/s")  # fmt: skip
            delta = r.actuators[1] if r.actuators is not None else 0.0
            slips = slip_angles(r.v_x, r.v_y, r.gamma, delta, self.vehicle)  # (5) [rad]
            for axle, alpha, peak in zip(("front", "rear"), slips, self._peaks, strict=True):
                if abs(alpha) > p.slip_max * peak:
                    return (f"{axle} slip angle {alpha:+.3f} rad beyond {p.slip_max:g} x the "
                            f"tyre's peak {peak:.3f} rad")  # fmt: skip
        if r.e_y_state is not None and not r.e_y_state[0] <= r.e_y <= r.e_y_state[1]:
            return (f"lateral error {r.e_y:+.2f} m beyond its state bounds [{r.e_y_state[0]:g}, "
                    f"{r.e_y_state[1]:g}] m (24): off its lane")  # fmt: skip
        if r.e_y_bounds is not None:
            lo, hi = r.e_y_bounds
            beyond = max(lo - r.e_y, r.e_y - hi)
            if beyond > p.road_margin:
                return (f"body {beyond:.2f} m beyond the road's edge (road_margin "
                        f"{p.road_margin:g} m)")  # fmt: skip
        return self._actuator_fault(tr, r)

    def _actuator_fault(self, tr: _Track, r: TruckReading) -> str:
        """An actuator whose report has deviated from its twin for ``deviation_time``."""
        if r.actuators is None:
            return ""
        if tr.twin is None:
            tr.twin = r.actuators
            return ""
        p = self.params
        dF = r.actuators[0] - tr.twin[0]
        dd = r.actuators[1] - tr.twin[1]
        F_tol = p.force_deviation * self.vehicle.m
        if abs(dF) <= F_tol and abs(dd) <= p.steer_deviation:
            tr.deviating = 0.0
            return ""
        tr.deviating += self.dt
        if tr.deviating < p.deviation_time - 1e-9:
            return ""
        if abs(dF) > F_tol:
            return (f"drive/brake force {r.actuators[0] / 1e3:.1f} kN where the commands give "
                    f"{tr.twin[0] / 1e3:.1f} kN for {tr.deviating:.2f} s (force_deviation "
                    f"{p.force_deviation:g} m/s^2)")  # fmt: skip
        tr.steering = True
        return (f"steering angle {r.actuators[1]:+.3f} rad where the commands give "
                f"{tr.twin[1]:+.3f} rad for {tr.deviating:.2f} s (steer_deviation "
                f"{p.steer_deviation:g} rad)")  # fmt: skip

    def lost_steering(self, vid: str) -> bool:
        """Whether the fault found on truck ``vid`` is its steering's."""
        tr = self._tracks.get(vid)
        return tr is not None and tr.steering

    def commanded(self, vid: str, command: tuple[float, float], v_x: float) -> None:
        """Advance truck ``vid``'s actuator twin over one step with the command it was sent."""
        tr = self._tracks.get(vid)
        if tr is None or tr.twin is None:
            return
        veh, k = self.vehicle, _MATH_OPS
        h = self.dt / _TWIN_SUBSTEPS
        F, d = tr.twin
        targets = F_t, d_t = actuator_targets(command, v_x, veh, k)  # ideal ones deliver these
        for _ in range(_TWIN_SUBSTEPS):
            F_dot, d_dot = actuator_rates((F, d), command, v_x, veh, h, k, targets)
            F, d = F + h * F_dot, d + h * d_dot
        ideal = (_ideal_drive(veh), _ideal_steering(veh))
        tr.twin = (float(F_t if ideal[0] else F), float(d_t if ideal[1] else d))


def braking_profile(v0: float, deceleration: float, jerk: float, t: FloatArray) -> FloatArray:
    """Speed [m/s] of a jerk-limited stop from ``v0`` at times ``t`` [s] after its start.

    The deceleration rises at ``jerk`` to ``deceleration`` and stays there until standstill:
    ``v(t) = v0 - j t^2 / 2`` for ``t <= d / j``, then ``v0 - d^2 / (2 j) - d (t - d / j)``,
    never below 0.
    """
    t = np.maximum(np.asarray(t, dtype=float), 0.0)
    t_ramp = deceleration / jerk
    lost = np.where(
        t <= t_ramp,
        0.5 * jerk * t**2,
        0.5 * deceleration * t_ramp + deceleration * (t - t_ramp),
    )
    return np.maximum(v0 - lost, 0.0)
