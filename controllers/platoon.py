"""A small platoon simulator on the plant model alone (no SUMO), to exercise the controllers.

A leader follows a speed profile on a straight road along the x axis, its lane's centreline at
``y = 0``; N followers, each driven by a :class:`~controllers.hierarchical.TruckController`
(outer DMPC + inner NMPC), are integrated with the 3-DOF plant
(:func:`controllers.vehicle.plant_step`). Predecessor-following: follower ``i`` measures the
position and speed of follower ``i - 1`` (the leader for ``i = 1``). All trucks measure at the same
instant, then all plants move (one inner step ``tau2``).

This is the loop that the SUMO co-simulation drives; it knows nothing of SUMO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers.dmpc import Dmpc, OuterStatus
from controllers.errors import ParameterError
from controllers.hierarchical import TruckController, TruckMeasurement
from controllers.kinematics import OuterLoopParams, Spacing
from controllers.nmpc import InnerLoopParams, InnerStatus, Nmpc
from controllers.qp import DEFAULT_BACKEND
from controllers.terminal import gamma_h, terminal_ingredients
from controllers.vehicle import VehicleParams, plant_step

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """A piecewise-linear speed profile ``v(t)``, held constant outside its breakpoints."""

    t: tuple[float, ...] = (0.0,)  # breakpoints [s], strictly increasing
    v: tuple[float, ...] = (20.0,)  # speeds at the breakpoints [m/s], > 0

    def __post_init__(self) -> None:
        if len(self.t) != len(self.v) or not self.t:
            raise ParameterError(
                "t", f"expected as many breakpoints as speeds, got {len(self.t)} and {len(self.v)}"
            )
        for j, (tj, vj) in enumerate(zip(self.t, self.v, strict=True)):
            _checks.finite(f"t[{j}]", tj)
            _checks.positive(f"v[{j}]", vj)
        for j in range(1, len(self.t)):
            if self.t[j] <= self.t[j - 1]:
                raise ParameterError(f"t[{j}]", f"breakpoints must increase, got {self.t!r}")

    def speed(self, t: float) -> float:
        """Speed at time ``t`` [m/s]."""
        return float(np.interp(t, self.t, self.v))

    def max_acceleration(self) -> float:
        """Largest |dv/dt| of the profile [m/s^2]."""
        if len(self.t) < 2:
            return 0.0
        return float(np.max(np.abs(np.diff(self.v) / np.diff(self.t))))


@dataclass(frozen=True)
class PlatoonConfig:
    """Everything the plant-only platoon simulation needs."""

    n_followers: int = 3
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    outer: OuterLoopParams = field(default_factory=OuterLoopParams)
    inner: InnerLoopParams = field(default_factory=InnerLoopParams)
    spacing: Spacing = field(default_factory=Spacing)
    leader: SpeedProfile = field(default_factory=SpeedProfile)
    backend: str = DEFAULT_BACKEND
    plant_substeps: int = 4  # RK4 sub-steps of the plant per tau2 (stiff for m = 1800 kg)
    # initial perturbation of each follower from its equilibrium: [dx [m], dy [m], dv_x [m/s]]
    initial_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _checks.positive_int("n_followers", self.n_followers)
        _checks.positive_int("plant_substeps", self.plant_substeps)
        _checks.vector("initial_offset", self.initial_offset, 3)


@dataclass(frozen=True)
class PlatoonRun:
    """Time series of a plant-only platoon run (index 0 of the vehicle axis is the leader)."""

    t: FloatArray  # (n,) [s]
    state: FloatArray  # (n, N + 1, 6): [x, y, psi, v_x, v_y, gamma] per vehicle
    inputs: FloatArray  # (n, N, 2): [F_x, delta_f] applied to each follower
    error: FloatArray  # (n, N, 3): outer error state [e_x, e_y, e_psi] measured at t
    outer_t: FloatArray  # (k,) outer instants [s]
    outer_u: FloatArray  # (k, N, 3): applied outer input u(k) per follower
    outer_u_before: FloatArray  # (N, 3): u(-1), the input the initial state realises
    outer_status: tuple[tuple[OuterStatus, ...], ...]  # (k, N)
    inner_status: tuple[tuple[InnerStatus, ...], ...]  # (n, N)
    outer_solve_s: FloatArray  # (k, N)
    inner_solve_s: FloatArray  # (n, N)

    def increment_excess(self, params: OuterLoopParams) -> float:
        """Largest excess of an applied outer increment over its bounds (27) (<= 0 is fine)."""
        du_min, du_max = params.increment_bounds()
        u = np.concatenate([self.outer_u_before[None], self.outer_u], axis=0)
        du = np.diff(u, axis=0)
        return float(np.max(np.maximum(du - du_max, du_min - du)))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def build_controllers(config: PlatoonConfig) -> list[TruckController]:
    """One :class:`TruckController` per follower (terminal ingredients from the cache)."""
    veh, outer, inner = config.vehicle, config.outer, config.inner
    terminal = terminal_ingredients(outer, (veh.v_x_min, veh.v_x_max))
    G = gamma_h(inner, veh)
    return [
        TruckController(
            Dmpc(outer, terminal, backend=config.backend),
            Nmpc(veh, inner, G),
            outer.tau1,
            inner.tau2,
        )
        for _ in range(config.n_followers)
    ]


def simulate_platoon(config: PlatoonConfig, duration: float) -> PlatoonRun:
    """Run the leader and its followers for ``duration`` seconds.

    Followers start at their desired spacing behind each other at the leader's initial speed,
    each moved by ``config.initial_offset``.
    """
    _checks.positive("duration", duration)
    tau2 = config.inner.tau2
    n_steps = round(duration / tau2)
    N = config.n_followers
    controllers = build_controllers(config)
    v0 = config.leader.speed(0.0)
    states = np.zeros((N + 1, 6))
    states[0] = [0.0, 0.0, 0.0, v0, 0.0, 0.0]
    dx, dy, dv = config.initial_offset
    for i in range(1, N + 1):
        gap = config.spacing.desired_distance(v0 + dv, 1)
        states[i] = [states[i - 1, 0] - gap + (dx if i == 1 else 0.0), dy, 0.0, v0 + dv, 0.0, 0.0]
    T, S, U, E = [], [], [], []
    outer_t, outer_u, outer_status, outer_solve = [], [], [], []
    inner_status, inner_solve = [], []
    u_before = np.zeros((N, 3))
    for k in range(n_steps):
        t = k * tau2
        errors = np.zeros((N, 3))
        cmds = []
        for i, ctrl in enumerate(controllers, start=1):
            me, pred = states[i], states[i - 1]
            e = np.array(
                [
                    pred[0] - me[0] - config.spacing.desired_distance(me[3], 1),  # (14)
                    0.0 - me[1],  # e_y = centreline - p_y (DESIGN.md §6)
                    _wrap(0.0 - me[2]),  # e_psi = psi_des - psi
                ]
            )
            errors[i - 1] = e
            first = ctrl.u_prev is None
            cmd = ctrl.step(
                TruckMeasurement(
                    x=(e[0], e[1], e[2]),
                    xhat=(me[3], me[4], me[5]),
                    v_x_pred=float(pred[3]),
                )
            )
            if first and cmd.outer is not None:
                u_before[i - 1] = _kinematic_before(pred, me)
            cmds.append(cmd)
        if cmds[0].outer is not None:
            outer_t.append(t)
            outer_u.append([c.outer.u0 for c in cmds if c.outer is not None])
            outer_status.append(tuple(c.outer.status for c in cmds if c.outer is not None))
            outer_solve.append([c.outer.solve_time_s for c in cmds if c.outer is not None])
        inner_status.append(tuple(c.inner.status for c in cmds))
        inner_solve.append([c.inner.solve_time_s for c in cmds])
        T.append(t)
        S.append(states.copy())
        E.append(errors)
        U.append([[c.F_x, c.delta_f] for c in cmds])
        # move: followers on the plant, the leader along its profile (trapezoidal in v)
        for i, c in enumerate(cmds, start=1):
            states[i] = plant_step(
                states[i],
                np.array([c.F_x, c.delta_f]),
                tau2,
                config.vehicle,
                config.plant_substeps,
            )
        v_now, v_next = config.leader.speed(t), config.leader.speed(t + tau2)
        states[0, 0] += 0.5 * (v_now + v_next) * tau2
        states[0, 3] = v_next
    return PlatoonRun(
        t=np.array(T),
        state=np.array(S),
        inputs=np.array(U),
        error=np.array(E),
        outer_t=np.array(outer_t),
        outer_u=np.array(outer_u),
        outer_u_before=u_before,
        outer_status=tuple(outer_status),
        inner_status=tuple(inner_status),
        outer_solve_s=np.array(outer_solve),
        inner_solve_s=np.array(inner_solve),
    )


def _kinematic_before(pred: FloatArray, me: FloatArray) -> FloatArray:
    """u(-1) that the initial state realises by (16), as the controller starts from it."""
    return np.array([pred[3] - me[3], me[4], 0.0 - me[5]])
