"""The plant alone: a world without SUMO for the step loop, to exercise the controllers.

A straight multi-lane road along the x axis (lane ``j``'s centreline at ``y = j * lane_width``,
lane 0 on the right); a leader V_0 that follows a speed profile exactly (a kinematic point: the
human driver); background vehicles at constant speeds that may switch lanes at given times
(instantly: a test of the decision layer, not a driver model). The controlled trucks are driven by
the same step loop as in SUMO (:func:`platoon_cosim.loop.drive`): the same observation, controller,
plants, triggers and :class:`~platoon_cosim.recorder.Recorder`; only the world differs.

:func:`simulate_platoon` runs a :class:`PlatoonConfig` and returns the time series per vehicle
(:class:`PlatoonRun`), with the run's recorder (its time series, events and summary are those of
a SUMO run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers import decision as fsm
from controllers.coordinator import CoordinatorParams
from controllers.dmpc import OuterStatus
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams, kinematic_input
from controllers.nmpc import InnerStatus
from platoon_cosim.config import ControllerConfig
from platoon_cosim.loop import LOOK_AHEAD_M, drive
from platoon_cosim.recorder import Recorder
from platoon_cosim.road import Road
from platoon_cosim.scenario import Manoeuvre, Platoon, SpeedProfile
from platoon_cosim.sumo_adapter import cog_to_sumo
from platoon_cosim.triggers import TimeTrigger, Trigger
from platoon_cosim.world import Collision, VehicleReading, WorldStep

__all__ = [
    "ForeignVehicle",
    "PlantWorld",
    "PlatoonConfig",
    "PlatoonRun",
    "SpeedProfile",
    "TruckStart",
    "simulate_platoon",
]

FloatArray = NDArray[np.float64]

#: The plant world's one edge.
EDGE = "road"
#: Length and width of the leader and the controlled trucks [m] (RoadState's defaults).
TRUCK_LENGTH, TRUCK_WIDTH = 12.0, 2.55
#: How far the road reaches behind x = 0 (where the leader starts) [m].
_BEHIND = 2000.0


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
    s0: float  # initial x of its centre [m] (the leader's centre starts at x = 0)
    v: float  # speed [m/s]
    moves: tuple[tuple[float, int], ...] = ()  # (time [s], new lane): an instant lane switch
    length: float = 4.5  # [m]
    width: float = 1.8  # [m]

    def lane_at(self, t: float) -> int:
        """Its lane at time ``t``."""
        lane = self.lane
        for tm, new in self.moves:
            if t >= tm:
                lane = new
        return lane


@dataclass(frozen=True)
class PlatoonConfig:
    """Everything a plant-only platoon run needs."""

    n_followers: int = 3  # members V1..VN when ``members`` is empty
    controller: CoordinatorParams = field(default_factory=CoordinatorParams)
    leader: SpeedProfile = field(default_factory=SpeedProfile)
    members: tuple[TruckStart, ...] = ()  # front to back; default: V1..VN in lane 0
    # cut-in candidates: (start, the member or leader it will cut in behind)
    candidates: tuple[tuple[TruckStart, str], ...] = ()
    # (time [s] or a trigger, request)
    requests: tuple[tuple[float | Trigger, fsm.Request], ...] = ()
    foreign: tuple[ForeignVehicle, ...] = ()  # background traffic
    n_lanes: int = 3
    lane_width: float = 3.75  # [m]
    plant_substeps: int = 4  # RK4 sub-steps of the plant per tau2 (stiff for m = 1800 kg)
    # initial perturbation of the first follower from its equilibrium, and of every follower's
    # lateral position and speed: [ds [m], dd [m], dv [m/s]] (shorthand for ``members``)
    initial_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the trucks' legal speed limit [m/s] (Platoon.truck_speed_limit; the road has none)
    truck_speed_limit: float | None = None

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

    def platoon(self, duration: float) -> Platoon:
        """The run as the step loop takes it (a request at a time: a time trigger)."""
        p = self.controller
        manoeuvres = tuple(
            Manoeuvre(r, TimeTrigger(float(t)) if isinstance(t, int | float) else t)
            for t, r in self.requests
        )
        requested = {r.vehicle for _, r in self.requests if r.kind is fsm.Kind.CUT_IN}
        for c, _ in self.candidates:
            if c.id not in requested:
                raise ParameterError("candidates", f"candidate {c.id!r} has no cut-in request")
        return Platoon(
            step_length=p.inner.tau2, end=duration, leader="V0",
            members=tuple(m.id for m in self.member_starts()), topology=p.topology, lane=0,
            spacing=p.spacing, leader_profile=self.leader, manoeuvres=manoeuvres,
            controller=ControllerConfig(vehicle=p.vehicle, outer_loop=p.outer,
                                        inner_loop=p.inner, envelope=p.envelope,
                                        supervisor=p.supervisor),
            safety=p.safety, backend=p.backend, truck_speed_limit=self.truck_speed_limit,
        )  # fmt: skip


@dataclass
class _Body:
    """A vehicle of the plant world: centre of gravity, heading, speed, size."""

    x: float
    y: float
    psi: float
    v: float
    length: float
    width: float


class PlantWorld:
    """The plant world of a :class:`PlatoonConfig` (a :class:`~platoon_cosim.world.World`).

    Parameters
    ----------
    config
        The run.
    duration
        How long it will run [s] (the road is made long enough).
    """

    seed_used: int | None = None

    def __init__(self, config: PlatoonConfig, duration: float) -> None:
        self.config = config
        p = config.controller
        self.step_length = p.inner.tau2
        w = config.lane_width
        self._lanes = [j * w for j in range(config.n_lanes)]
        v_max = max([*config.leader.v, *(f.v for f in config.foreign), 1.0])
        ahead = v_max * duration + max([0.0, *(f.s0 for f in config.foreign)]) + 500.0
        self.road = Road([(-_BEHIND, 0.0), (ahead, 0.0)], [w] * config.n_lanes, edges=(EDGE,))
        self.road.edge_starts = MappingProxyType({EDGE: 0.0})
        v0 = config.leader.speed(0.0)
        self._bodies: dict[str, _Body] = {"V0": _Body(0.0, 0.0, 0.0, v0, TRUCK_LENGTH,
                                                      TRUCK_WIDTH)}  # fmt: skip
        members = config.member_starts()
        ids = [m.id for m in members]
        for i, start in enumerate(members):
            self._bodies[start.id] = self._start(self._bodies[(["V0", *ids])[i]], start, v0)
        for c, behind in config.candidates:
            self._bodies[c.id] = self._start(self._bodies[behind], c, v0)
        self._controlled: set[str] = set()
        self._released: set[str] = set()
        self._leader_speed = v0
        self._k = -1
        self._collisions: set[tuple[str, str]] = set()
        #: The world's own history: time [s] and, per vehicle, [x, y, psi, v] at each step.
        self.t: list[float] = []
        self.log: dict[str, list[tuple[float, float, float, float]]] = {}

    def _start(self, ahead: _Body, start: TruckStart, v0: float) -> _Body:
        v = v0 + start.dv
        gap = self.config.controller.spacing.desired_distance(v, 1)
        y = self._lanes[start.lane] + start.dd
        return _Body(ahead.x - gap + start.ds, y, 0.0, v, TRUCK_LENGTH, TRUCK_WIDTH)

    # -- World ---------------------------------------------------------------------------------
    def step(self) -> WorldStep:
        """Advance by one step (the first call: the initial state) and read everything."""
        self._k += 1
        dt = self.step_length
        t = self._k * dt
        lead = self._bodies["V0"]
        if self._k > 0:
            lead.x += 0.5 * (lead.v + self._leader_speed) * dt
            lead.v = self._leader_speed
            for vid in self._released:  # nobody drives it: it rolls on straight
                b = self._bodies[vid]
                b.x += b.v * math.cos(b.psi) * dt
                b.y += b.v * math.sin(b.psi) * dt
        for f in self.config.foreign:
            self._bodies[f.id] = _Body(f.s0 + f.v * t, self._lanes[f.lane_at(t)], 0.0, f.v,
                                       f.length, f.width)  # fmt: skip
        readings = {vid: self._reading(vid, b) for vid, b in self._bodies.items()}
        self.t.append(t)
        for vid, b in self._bodies.items():
            self.log.setdefault(vid, []).append((b.x, b.y, b.psi, b.v))
        active = self._overlaps(t)
        new = tuple(c for c in active if (c.collider, c.victim) not in self._collisions)
        self._collisions = {(c.collider, c.victim) for c in active}
        watched = [*self.config.member_starts(), *(c for c, _ in self.config.candidates)]
        return WorldStep(
            time=t, vehicles=MappingProxyType(readings),
            departed=tuple(readings) if self._k == 0 else (), arrived=(), teleport_starting=(),
            teleport_ending=(), collisions=new, active_collisions=active,
            leaders=MappingProxyType({s.id: self._leader_of(s.id) for s in watched}),
        )  # fmt: skip

    def take_over(self, vid: str) -> None:
        """The loop drives ``vid`` from now on."""
        self._controlled.add(vid)
        self._released.discard(vid)

    def release(self, vid: str) -> None:
        """Nobody drives ``vid`` any more: it rolls on at its speed and heading."""
        self._controlled.discard(vid)
        self._released.add(vid)

    def push_pose(
        self, vid: str, x: float, y: float, psi: float, speed: float, cog_to_front: float
    ) -> None:
        """Put ``vid`` at the plant's pose (centre of gravity [m], heading [rad]) and speed."""
        b = self._bodies[vid]
        b.x, b.y, b.psi, b.v = float(x), float(y), float(psi), max(0.0, float(speed))

    def max_speed(self, vid: str) -> float:
        """No speed limiter: the plant's own top speed (``[vehicle] v_x_max``) applies [m/s]."""
        return math.inf

    def hold_lane(self, vid: str) -> None:
        """Nothing to do: the leader keeps its lane."""

    def set_accel(self, vid: str, accel: float) -> None:
        """Nothing to do: the leader follows its speed profile."""

    def watch_vehicle(self, vid: str) -> None:
        """Nothing to do: the plant world reports every vehicle's leader it has."""

    def free_lane(self, vid: str) -> None:
        """Nothing to do: the leader keeps its lane."""

    def set_colour(self, vid: str, rgba: tuple[int, int, int, int] | None) -> None:
        """Nothing to do: the plant world has no window."""

    def set_speed(self, vid: str, speed: float) -> None:
        """The leader drives at ``speed`` [m/s] from the next step on (exactly)."""
        if vid != "V0":
            raise ValueError(f"the plant world drives only the leader V0, not {vid!r}")
        self._leader_speed = max(0.0, float(speed))

    # -- readings ------------------------------------------------------------------------------
    def _lane(self, y: float) -> int:
        return int(np.argmin([abs(y - o) for o in self._lanes]))

    def _reading(self, vid: str, b: _Body) -> VehicleReading:
        xf, yf, angle = cog_to_sumo(b.x, b.y, b.psi, 0.5 * b.length)
        j = self._lane(b.y)
        return VehicleReading(vid, "truck" if b.length >= 10 else "car", "", xf, yf, angle, b.v,
                              0.0, f"{EDGE}_{j}", j, EDGE, xf + _BEHIND, yf - self._lanes[j],
                              b.length, b.width)  # fmt: skip

    def _beside(self, a: _Body, b: _Body) -> bool:
        """Whether the bodies overlap across the road (sideways)."""
        return abs(a.y - b.y) < 0.5 * (a.width + b.width)

    def _leader_of(self, vid: str) -> tuple[str, float] | None:
        me = self._bodies[vid]
        best: tuple[str, float] | None = None
        for oid, o in self._bodies.items():
            if oid == vid or o.x <= me.x or not self._beside(me, o):
                continue
            gap = o.x - me.x - 0.5 * (o.length + me.length)
            if gap <= LOOK_AHEAD_M and (best is None or gap < best[1]):
                best = (oid, gap)
        return best

    def _overlaps(self, t: float) -> tuple[Collision, ...]:
        out = []
        items = sorted(self._bodies.items(), key=lambda kv: kv[1].x)
        for i, (rid, rear) in enumerate(items):
            for fid, front in items[i + 1 :]:
                if front.x - rear.x >= 0.5 * (front.length + rear.length):
                    break
                if self._beside(rear, front):
                    out.append(Collision(rid, fid, "collision", t, f"{EDGE}_{self._lane(rear.y)}"))
        return tuple(out)


@dataclass(frozen=True)
class PlatoonRun:
    """Time series of a plant-only run, per vehicle id (``"V0"`` is the leader)."""

    t: FloatArray  # (n,) [s]
    state: dict[str, FloatArray]  # (n, 6): [x, y, psi, v_x, v_y, gamma]
    inputs: dict[str, FloatArray]  # (n, 2): [F_x, delta_f] commanded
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
    foreign: dict[str, FloatArray]  # (n, 2): [x, y] of each background vehicle's centre
    recorder: Recorder  # the run as the SUMO co-simulation records it (time series, summary)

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
    future slot in its own lane. The steps are ``t = 0, tau2, ...`` below ``duration``.
    """
    _checks.positive("duration", duration)
    tau2 = config.controller.inner.tau2
    last = (round(duration / tau2) - 1) * tau2
    world = PlantWorld(config, duration)
    rec = drive(world, config.platoon(last), world.road, end=last,
                plant_substeps=config.plant_substeps)  # fmt: skip
    ts = rec.timeseries()
    trucks = [s.id for s in config.member_starts()] + [c.id for c, _ in config.candidates]
    by = {vid: ts[ts["vehicle"] == vid] for vid in trucks}
    state = {"V0": np.array([(x, y, psi, v, 0.0, 0.0) for x, y, psi, v in world.log["V0"]])}
    for vid, d in by.items():
        state[vid] = d[["x", "y", "psi", "v_x", "v_y", "gamma"]].to_numpy(float)
    outer_u = {vid: np.array([u for _, u in rows]) for vid, rows in rec.outer_u.items()}
    before = {}
    for vid, d in by.items():  # u(-1) of (29b): the input (16) the initial state realises
        pred = str(d["predecessor"].iloc[0])
        v_pred = state[pred][0, 3] if pred in state else float(d["v_x"].iloc[0])
        x = state[vid][0]
        before[vid] = kinematic_input(v_pred, x[3], x[4], 0.0, x[5])
    return PlatoonRun(
        t=np.array(world.t),
        state=state,
        inputs={vid: d[["F_x", "delta_f"]].to_numpy(float) for vid, d in by.items()},
        error={vid: d[["e_x", "e_y", "e_psi"]].to_numpy(float) for vid, d in by.items()},
        predecessor={vid: d["predecessor"].tolist() for vid, d in by.items()},
        lane_target={vid: d["lane_target"].to_numpy(float) for vid, d in by.items()},
        phase=list(rec.phases.get("P0", [])),
        events=list(rec.events),
        rejected=list(rec.rejected),
        outer_u=outer_u,
        outer_u_before=before,
        outer_status={
            vid: [OuterStatus(s) for s in d["outer_status"] if s] for vid, d in by.items()
        },
        inner_status={vid: [InnerStatus(s) for s in d["inner_status"]] for vid, d in by.items()},
        outer_solve_s={vid: d["outer_solve_s"].dropna().to_numpy(float) for vid, d in by.items()},
        inner_solve_s={vid: d["inner_solve_s"].to_numpy(float) for vid, d in by.items()},
        foreign={f.id: np.array(world.log[f.id])[:, :2] for f in config.foreign},
        recorder=rec,
    )
