"""A small platoon simulator on the plant model alone (no SUMO), to exercise the controllers.

A straight multi-lane road along the x axis (lane ``j``'s centreline at ``y = j * lane_width``,
lane 0 on the right); a leader V_0 that follows a speed profile exactly (a kinematic point: the
human driver); controlled trucks driven by one
:class:`~controllers.coordinator.PlatoonController` (decision layer + outer DMPC + inner NMPC
per truck) and integrated with the 3-DOF plant (:func:`controllers.vehicle.plant_step`).
Manoeuvre requests are issued at given times. All trucks measure at the same instant, then all
plants move by one inner step ``tau2``.

This is the loop that the SUMO co-simulation drives with SUMO's traffic around it; it knows
nothing of SUMO.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers import decision as fsm
from controllers.coordinator import (
    CoordinatorParams,
    PlatoonController,
    RoadState,
    find_intruders,
    nearest_lane,
)
from controllers.dmpc import OuterStatus
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams, kinematic_input
from controllers.nmpc import InnerStatus
from controllers.vehicle import plant_step

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """A piecewise-linear speed profile ``v(t)``, held constant outside its breakpoints."""

    t: tuple[float, ...] = (0.0,)  # breakpoints [s], strictly increasing
    v: tuple[float, ...] = (20.0,)  # speeds at the breakpoints [m/s], >= 0

    def __post_init__(self) -> None:
        if len(self.t) != len(self.v) or not self.t:
            raise ParameterError(
                "t", f"expected as many breakpoints as speeds, got {len(self.t)} and {len(self.v)}"
            )
        for j, (tj, vj) in enumerate(zip(self.t, self.v, strict=True)):
            _checks.finite(f"t[{j}]", tj)
            _checks.nonnegative(f"v[{j}]", vj)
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


@dataclass(frozen=True, slots=True)
class TruckStart:
    """Where a controlled truck starts: its lane and its offsets from its slot."""

    id: str
    lane: int = 0  # lane index
    ds: float = 0.0  # offset along the road from the desired spacing [m] (+ = ahead)
    dd: float = 0.0  # lateral offset from the lane's centreline [m]
    dv: float = 0.0  # speed offset from the leader's [m/s]


@dataclass(frozen=True, slots=True)
class ForeignVehicle:
    """A background vehicle at constant speed, which may switch lanes at given times."""

    id: str
    lane: int
    s0: float  # initial position of its centre along the road [m]
    v: float  # speed [m/s]
    moves: tuple[tuple[float, int], ...] = ()  # (time [s], new lane): an instant lane switch
    length: float = 4.5  # [m]

    def lane_at(self, t: float) -> int:
        """Its lane at time ``t``."""
        lane = self.lane
        for tm, new in self.moves:
            if t >= tm:
                lane = new
        return lane


@dataclass(frozen=True)
class PlatoonConfig:
    """Everything the plant-only platoon simulation needs."""

    n_followers: int = 3  # members V1..VN when ``members`` is empty
    controller: CoordinatorParams = field(default_factory=CoordinatorParams)
    leader: SpeedProfile = field(default_factory=SpeedProfile)
    members: tuple[TruckStart, ...] = ()  # front to back; default: V1..VN in lane 0
    # cut-in candidates: (start, the member or leader it will cut in behind)
    candidates: tuple[tuple[TruckStart, str], ...] = ()
    requests: tuple[tuple[float, fsm.Request], ...] = ()  # (time [s], request)
    foreign: tuple[ForeignVehicle, ...] = ()  # background traffic
    n_lanes: int = 3
    lane_width: float = 3.75  # [m]
    plant_substeps: int = 4  # RK4 sub-steps of the plant per tau2 (stiff for m = 1800 kg)
    # initial perturbation of the first follower from its equilibrium, and of every follower's
    # lateral position and speed: [ds [m], dd [m], dv [m/s]] (shorthand for ``members``)
    initial_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _checks.positive_int("n_followers", self.n_followers)
        _checks.positive_int("plant_substeps", self.plant_substeps)
        _checks.positive_int("n_lanes", self.n_lanes)
        _checks.positive("lane_width", self.lane_width)
        _checks.vector("initial_offset", self.initial_offset, 3)

    def member_starts(self) -> tuple[TruckStart, ...]:
        """The members' starts (``members``, or V1..VN with ``initial_offset``)."""
        if self.members:
            return self.members
        ds, dd, dv = self.initial_offset
        return tuple(
            TruckStart(f"V{i}", 0, ds if i == 1 else 0.0, dd, dv)
            for i in range(1, self.n_followers + 1)
        )


@dataclass(frozen=True)
class PlatoonRun:
    """Time series of a plant-only run, per vehicle id (``"V0"`` is the leader)."""

    t: FloatArray  # (n,) [s]
    state: dict[str, FloatArray]  # (n, 6): [x, y, psi, v_x, v_y, gamma]
    inputs: dict[str, FloatArray]  # (n, 2): [F_x, delta_f] applied
    error: dict[str, FloatArray]  # (n, 3): outer error state the truck's controller saw
    predecessor: dict[str, list[str]]  # (n,) desired predecessor
    lane_target: dict[str, FloatArray]  # (n,) desired centreline (lane index)
    phase: list[str]  # (n,)
    events: list[fsm.Event]
    rejected: list[tuple[float, fsm.Request, str]]
    outer_u: dict[str, FloatArray]  # (k, 3): applied outer input u(k), at the outer instants
    outer_u_before: dict[str, FloatArray]  # (3,): u(-1), the input the initial state realises
    outer_status: dict[str, list[OuterStatus]]
    inner_status: dict[str, list[InnerStatus]]
    outer_solve_s: dict[str, FloatArray]
    inner_solve_s: dict[str, FloatArray]
    foreign: dict[str, FloatArray]  # (n, 2): [s, d] of each background vehicle

    def increment_excess(self, params: OuterLoopParams) -> float:
        """Largest excess of an applied outer increment over its bounds (27) (<= 0 is fine)."""
        return max(
            float(params.increment_excess(np.vstack([self.outer_u_before[vid], u])).max())
            for vid, u in self.outer_u.items()
        )

    def phase_sequence(self) -> list[str]:
        """The phases in order of appearance (consecutive repeats merged)."""
        out: list[str] = []
        for p in self.phase:
            if not out or out[-1] != p:
                out.append(p)
        return out


def simulate_platoon(config: PlatoonConfig, duration: float) -> PlatoonRun:
    """Run the leader, the members and the candidates for ``duration`` seconds.

    Each truck starts at its slot behind the one ahead (the desired spacing, at the leader's
    initial speed), moved by its :class:`TruckStart` offsets; a candidate starts beside its
    future slot in its own lane.
    """
    _checks.positive("duration", duration)
    p = config.controller
    tau2 = p.inner.tau2
    n_steps = round(duration / tau2)
    lane_offsets = [j * config.lane_width for j in range(config.n_lanes)]
    members = config.member_starts()
    ids = [m.id for m in members]
    cands = [(c.id, behind) for c, behind in config.candidates]
    ctrl = PlatoonController(p, "V0", ids, cands)
    v0 = config.leader.speed(0.0)
    state: dict[str, FloatArray] = {"V0": np.array([0.0, lane_offsets[0], 0.0, v0, 0.0, 0.0])}
    for start in members:
        ahead = "V0" if start is members[0] else ids[ids.index(start.id) - 1]
        state[start.id] = _start(state[ahead], start, p, lane_offsets, v0)
    for c, behind in config.candidates:
        state[c.id] = _start(state[behind], c, p, lane_offsets, v0)
    trucks = [*ids, *(c for c, _ in cands)]
    rec: dict[str, dict[str, list]] = {
        k: {v: [] for v in ["V0", *trucks]}
        for k in ("state", "inputs", "error", "pred", "lane", "outer_u", "outer_status",
                  "inner_status", "outer_solve", "inner_solve")
    }  # fmt: skip
    rec["foreign"] = {}
    phases: list[str] = []
    events: list[fsm.Event] = []
    rejected: list[tuple[float, fsm.Request, str]] = []
    before: dict[str, FloatArray] = {}
    pending = sorted(config.requests, key=lambda r: r[0])
    times = []
    for k in range(n_steps):
        t = k * tau2
        due = [r for (tr, r) in pending if tr <= t + 1e-9]
        pending = [(tr, r) for (tr, r) in pending if tr > t + 1e-9]
        road = {vid: _road(s) for vid, s in state.items()}
        others = {
            f.id: RoadState(f.s0 + f.v * t, lane_offsets[f.lane_at(t)], 0.0, f.v, length=f.length)
            for f in config.foreign
        }
        lead, follow = _target_neighbours(ctrl, road, others, lane_offsets, due)
        out = ctrl.step(
            t, road, lane_offsets, 0, target_leader=lead, target_follower=follow,
            intruders=find_intruders([ctrl.leader, *ctrl.state.members], road, others,
                                     lane_offsets, 0),
            requests=due,
        )  # fmt: skip
        for fid, f in others.items():
            rec["foreign"].setdefault(fid, []).append((f.s, f.d))
        events.extend(out.decision.events)
        rejected.extend((t, r, why) for r, why in out.decision.rejected)
        phases.append(out.decision.phase.value)
        times.append(t)
        rec["state"]["V0"].append(state["V0"].copy())
        for vid in trucks:
            cmd = out.commands[vid]
            a = out.decision.assignments[vid]
            if vid not in before and cmd.outer is not None:
                pred = state[a.predecessor]
                before[vid] = kinematic_input(pred[3], state[vid][3], state[vid][4], 0.0,
                                              state[vid][5])  # fmt: skip
            rec["state"][vid].append(state[vid].copy())
            rec["inputs"][vid].append((cmd.F_x, cmd.delta_f))
            rec["error"][vid].append(out.errors[vid])
            rec["pred"][vid].append(a.predecessor)
            rec["lane"][vid].append(a.lane)
            rec["inner_status"][vid].append(cmd.inner.status)
            rec["inner_solve"][vid].append(cmd.inner.solve_time_s)
            if cmd.outer is not None:
                rec["outer_u"][vid].append(cmd.outer.u0)
                rec["outer_status"][vid].append(cmd.outer.status)
                rec["outer_solve"][vid].append(cmd.outer.solve_time_s)
        for vid in trucks:
            cmd = out.commands[vid]
            state[vid] = plant_step(
                state[vid], np.array([cmd.F_x, cmd.delta_f]), tau2, p.vehicle,
                config.plant_substeps,
            )  # fmt: skip
        v_now, v_next = config.leader.speed(t), config.leader.speed(t + tau2)
        state["V0"][0] += 0.5 * (v_now + v_next) * tau2
        state["V0"][3] = v_next
    return PlatoonRun(
        t=np.array(times),
        state={v: np.array(x) for v, x in rec["state"].items()},
        inputs={v: np.array(x) for v, x in rec["inputs"].items() if v != "V0"},
        error={v: np.array(x) for v, x in rec["error"].items() if v != "V0"},
        predecessor={v: x for v, x in rec["pred"].items() if v != "V0"},
        lane_target={v: np.array(x) for v, x in rec["lane"].items() if v != "V0"},
        phase=phases,
        events=events,
        rejected=rejected,
        outer_u={v: np.array(x) for v, x in rec["outer_u"].items() if v != "V0"},
        outer_u_before=before,
        outer_status={v: x for v, x in rec["outer_status"].items() if v != "V0"},
        inner_status={v: x for v, x in rec["inner_status"].items() if v != "V0"},
        outer_solve_s={v: np.array(x) for v, x in rec["outer_solve"].items() if v != "V0"},
        inner_solve_s={v: np.array(x) for v, x in rec["inner_solve"].items() if v != "V0"},
        foreign={v: np.array(x) for v, x in rec["foreign"].items()},
    )


def _start(
    ahead: FloatArray,
    start: TruckStart,
    p: CoordinatorParams,
    lane_offsets: Sequence[float],
    v0: float,
) -> FloatArray:
    v = v0 + start.dv
    gap = p.spacing.desired_distance(v, 1)
    y = lane_offsets[start.lane] + start.dd
    return np.array([ahead[0] - gap + start.ds, y, 0.0, v, 0.0, 0.0])


def _road(state: FloatArray) -> RoadState:
    """The straight road along x: s = x, d = y, heading relative to the road = psi."""
    return RoadState(
        s=float(state[0]), d=float(state[1]), psi=float(state[2]), v_x=float(state[3]),
        v_y=float(state[4]), gamma=float(state[5]),
    )  # fmt: skip


def _target_neighbours(
    ctrl: PlatoonController,
    road: dict[str, RoadState],
    others: dict[str, RoadState],
    lane_offsets: Sequence[float],
    due: Sequence[fsm.Request] = (),
) -> tuple[fsm.Neighbour | None, fsm.Neighbour | None]:
    """Nearest vehicles ahead of and behind the lane changer in its target lane.

    The lane changer is that of the active manoeuvre, else of the next one to start (queued or
    arriving now). Only background vehicles count: the platoon's own gap is the FSM's (20).
    """
    change = ctrl.next_lane_change(0, due)
    if change is None or change[0] not in road:
        return None, None
    changer, target = change
    me = road[changer]
    everyone = {**road, **others}
    in_target = [
        (v.s, oid)
        for oid, v in everyone.items()
        if oid != changer and nearest_lane(v.d, lane_offsets) == target
    ]
    ahead = [x for x in in_target if x[0] > me.s]
    behind = [x for x in in_target if x[0] <= me.s]
    lead = follow = None
    if ahead and (oid := min(ahead)[1]) in others:
        o = others[oid]
        lead = fsm.Neighbour(oid, max(0.0, o.s - me.s - 0.5 * (o.length + me.length)), o.v_x)
    if behind and (oid := max(behind)[1]) in others:
        o = others[oid]
        follow = fsm.Neighbour(oid, max(0.0, me.s - o.s - 0.5 * (o.length + me.length)), o.v_x)
    return lead, follow
