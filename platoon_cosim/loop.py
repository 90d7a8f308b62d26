"""The step loop of Algorithm 1 in a world: observe, decide, control, integrate, push, record.

One loop, :func:`drive`, serves both worlds (:mod:`platoon_cosim.world`): SUMO
(:func:`run_loop`) and the plant alone (:func:`platoon_cosim.plant_world.simulate_platoon`).
Each step (tau2, index ``k``):

1. read the world once (:meth:`~platoon_cosim.world.World.step`): departures, arrivals,
   teleports, every vehicle's pose, collisions, each truck's leader in its lane, induction-loop
   passings, routes;
2. take over the controlled trucks that are on the platoon's road (the whole body on one of its
   edges) and not driven yet (their plant starts from the world's pose and speed); hand a
   removed truck's slot back to the platoon (it closes up) and report it; trucks the world moved
   at the last step follow it;
3. drive the leader V_0 by the world's driver, on ``leader.speed_profile`` if given;
4. build the step's one :class:`~platoon_cosim.world.Observation` in road coordinates
   (:func:`observe`): the trucks' plant states, the leader, the background vehicles near the
   platoon, the trucks' leaders, detector passings, edges and routes, and the trucks' speed
   limits (:func:`speed_limits`: the lane's where each truck is and the lower ones ahead, its
   vType's ``maxSpeed`` read once at its take-over, ``[platoon] truck_speed_limit``);
5. fire the manoeuvre triggers against it (:mod:`platoon_cosim.triggers`);
6. decide from it alone (:func:`decide`): intruders, the lane changer's target-lane neighbours,
   obstacles, then the decision layer, the supervisor, outer DMPC at the outer instants
   (``k % (tau1 / tau2) == 0``), inner NMPC every step
   (:class:`controllers.coordinator.PlatoonController`, given the road's curvature along it for
   the road ahead of the inner loops); a truck the supervisor hands back goes to the world's
   driver and becomes background traffic;
7. integrate each truck's plant over tau2 with its command and the injected faults
   (``[[fault]]``, :class:`controllers.plant.FaultInjector`); push the poses to the world;
8. record (:class:`~platoon_cosim.recorder.Recorder`, the same for both worlds).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from controllers import decision as fsm
from controllers.coordinator import (
    STANDSTILL_GAP,
    CoordinatorParams,
    PlatoonController,
    RoadState,
    StepOutput,
    find_intruders,
    lane_neighbours,
    nearest_lane,
)
from controllers.formation import (
    CatchUp,
    Head,
    Join,
    Lone,
    Merge,
    Tail,
    capable,
    plan_catch_ups,
    plan_joins,
    plan_merges,
)
from controllers.plant import FaultInjector, TruckPlant
from controllers.speed_limits import APPROACH_MARGIN_S, SpeedLimits
from platoon_cosim.errors import SimulationError
from platoon_cosim.outputs import platoon_rgba
from platoon_cosim.recorder import POSITION_SAMPLE_S, Recorder
from platoon_cosim.road import Road
from platoon_cosim.scenario import Formation, Manoeuvre, Platoon, PlatoonSpec, Scenario
from platoon_cosim.sumo_adapter import SumoAdapter, sumo_to_cog
from platoon_cosim.triggers import exit_trigger
from platoon_cosim.world import Observation, VehicleReading, World, WorldStep

FloatArray = NDArray[np.float64]

#: RK4 sub-steps of each truck's plant per step (stiff for the paper's 1800 kg).
PLANT_SUBSTEPS = 4
#: What the loop adds to SUMO's command line: SUMO's warnings about the pushed trucks (implied
#: speeds, "emergency braking" of a plant that brakes harder than a vType's decel) say nothing
#: SUMO could act on, so they are silenced.
SUMO_ARGS = ("--no-warnings", "true")
#: The share of a truck's power-limited acceleration that a formed platoon's SUMO-driven leader
#: may use (``_Former._lead``); the members keep the rest for their spacing errors.
LEADER_ACCEL_SHARE = 0.8
#: The least acceleration ability a formed platoon's leader keeps [m/s^2] (at the top speed,
#: and while a member catches up).
LEADER_ACCEL_MIN = 0.05
#: How fast a formed platoon's leader slows to approach a platoon ahead [m/s^2] (comfortable,
#: well inside ISO 15622's 3.5 m/s^2).
APPROACH_DECELERATION = 1.0
#: The gap [m] at which a formed leader approaching a platoon ahead is down to its speed plus
#: ``catch_up_margin`` (then its merge's ramp takes over, or SUMO's car following).
APPROACH_GAP_M = 30.0
#: A catch-up that the rules do not plan for a moment goes on this long [s]: its rear is not
#: seen as a lone truck while it changes lanes' sublanes or brakes behind a vehicle cutting in
#: (measured in the corridor: catch-ups ended and started again within 1 s, each time from a
#: lower speed).
CATCH_UP_GRACE_S = 5.0
#: A lone truck is taken over only with its front this close to its lane's centre [m] (not in
#: the middle of a lane change of SUMO's sublane model).
TAKE_OVER_LATERAL_M = 0.3
#: A lone truck closing in on the vehicle ahead is taken over only with more time to collision
#: than this [s]: never in the middle of SUMO's driver's braking (a candidate taken over 8 m
#: behind a car 6.7 m/s slower could not brake in time within the envelope, measured).
TAKE_OVER_TTC_S = 6.0
#: A joining truck has joined once its spacing error is within this [m] (``_Former.completed``).
JOINED_M = 1.0
#: How long a truck whose join was aborted waits before it may try again [s].
JOIN_RETRY_S = 30.0
#: What a platoon whose member is still catching up is busy with (``_Former``).
JOINING = "join in progress"
#: How far ahead of a truck the world looks for the vehicle ahead of it in its lane, and how far
#: beyond the platoon's ends background vehicles are observed [m].
LOOK_AHEAD_M = 150.0


@dataclass
class LoopState:
    """What the loop keeps between steps."""

    # [x, y, psi, v_x, v_y, gamma, F_x_applied, delta_f_applied] (controllers.plant)
    plants: dict[str, FloatArray] = field(default_factory=dict)
    lengths: dict[str, float] = field(default_factory=dict)
    widths: dict[str, float] = field(default_factory=dict)
    removed: set[str] = field(default_factory=set)
    driven: set[str] = field(default_factory=set)  # trucks whose poses this loop pushed last step
    s_hints: dict[str, float] = field(default_factory=dict)  # last s of each vehicle [m]
    # each controlled truck's speed limiter, its vType's maxSpeed, read at its take-over [m/s]
    max_speeds: dict[str, float] = field(default_factory=dict)


@dataclass
class LoopPlatoon:
    """One platoon in the loop: its configuration, controller and fired manoeuvres."""

    spec: PlatoonSpec
    params: CoordinatorParams
    controller: PlatoonController | None = None  # created once its leader and members are here
    fired: set[int] = field(default_factory=set)  # its manoeuvres already triggered
    held: bool = False  # its leader was told to keep its lane (World.hold_lane)
    merged_into: str = ""  # the platoon it merged into (its controller is gone), if any
    dissolved: bool = False  # its leader left without members to lead on (controller gone)
    # the cut-outs of its members that joined from traffic and leave the road by a ramp
    exits: list[Manoeuvre] = field(default_factory=list)
    # requests of the formation layer for its next step (a cut-in join)
    pending: list[fsm.Request] = field(default_factory=list)

    @property
    def ended(self) -> bool:
        """Whether the platoon is no more (merged into another, or dissolved)."""
        return bool(self.merged_into) or self.dissolved


def road_bounds(
    road: Road, width: float, s: float | None = None
) -> tuple[tuple[float, float], ...]:
    """``(e_y_min, e_y_max)`` per lane keeping a truck of ``width`` inside the road (23).

    With ``e_y = d_line - d`` and the road's edges at ``d_right < d_left`` (at ``s``: the lanes
    that exist there, :meth:`~platoon_cosim.road.Road.boundaries_at`; without: the widest), the
    truck's centre must stay within ``[d_right + w/2, d_left - w/2]``.
    """
    right, left = road.boundaries() if s is None else road.boundaries_at(s)
    return _lane_bounds(road, width, right, left)


@functools.lru_cache(maxsize=256)
def _lane_bounds(
    road: Road, width: float, right: float, left: float
) -> tuple[tuple[float, float], ...]:
    """:func:`road_bounds` for the carriageway ``[right, left]``.

    The carriageway is the same along most of a road: computed once per stretch, not per truck
    and step.
    """
    half = 0.5 * width
    return tuple((d - (left - half), d - (right + half)) for d in road.lane_offsets())


def cog_to_front(platoon: Platoon, length: float) -> float:
    """Distance from a truck's centre of gravity to its front bumper [m]."""
    return platoon.truck.cog_to_front if platoon.truck.cog_to_front is not None else 0.5 * length


def _road(scenario: Scenario) -> Road:
    """The road of ``scenario``'s platoons (its own, or its first leader's route's)."""
    return scenario.road or Road.from_net(scenario.net_file, scenario.routes[scenario.leader])


def run_loop(
    scenario: Scenario,
    out_dir: Path,
    *,
    end: float | None = None,
    seed: int | None = None,
    gui: bool = False,
    progress: Callable[[float], None] | None = None,
    study_outputs: bool = False,
    fcd: Literal["platoon", "all", "none"] | None = None,
    action_step_length: float | None = None,
) -> Recorder:
    """Run the co-simulation of ``scenario`` in SUMO and record it (the caller writes outputs).

    Parameters
    ----------
    scenario
        A validated scenario.
    out_dir
        Folder for SUMO's own outputs (``fcd.parquet``, ``tripinfo.xml``, ``summary.xml``).
    end
        End time [s] (overrides the scenario's).
    seed
        SUMO's random seed.
    gui
        Run ``sumo-gui`` through traci instead of headless libsumo.
    progress
        Called with the simulation time after every step.
    study_outputs
        Also have SUMO write the outputs of a traffic-impact study into ``out_dir``
        (:class:`~platoon_cosim.sumo_adapter.SumoAdapter`'s ``study_outputs``; read by
        :func:`platoon_cosim.traffic.traffic_metrics`). Off by default; it changes nothing of
        the run itself.
    fcd
        What SUMO's ``fcd.parquet`` holds: ``"platoon"`` (the leader, the controlled trucks and
        the cut-in candidates), ``"all"`` (every vehicle) or ``"none"`` (no fcd); None is
        ``"all"`` with ``study_outputs``, else ``"platoon"``
        (:class:`~platoon_cosim.sumo_adapter.SumoAdapter`'s ``fcd``).
    action_step_length
        The background drivers' action-step length [s], a whole multiple of the step length;
        None keeps SUMO's default (the step length). The platoon's vehicles decide every step.
    """
    road = _road(scenario)
    stop = end if end is not None else scenario.end
    look_ahead = LOOK_AHEAD_M
    if scenario.formation is not None:  # platoons from traffic: every vehicle may join one
        look_ahead = max(look_ahead, scenario.formation.rules.look_ahead)
        fcd = fcd or "all"
    with SumoAdapter(
        scenario.sumocfg, gui=gui, seed=seed, end=stop, output_dir=out_dir,
        study_outputs=study_outputs, fcd=fcd, action_step_length=action_step_length,
        extra_args=SUMO_ARGS,
        watch=(*scenario.leaders, *scenario.controlled), detectors=scenario.detectors,
        look_ahead=look_ahead,
    ) as sumo:  # fmt: skip
        if abs(sumo.step_length - scenario.step_length) > 1e-9:
            raise SimulationError(
                f"SUMO runs with step length {sumo.step_length} s, the scenario says "
                f"{scenario.step_length} s"
            )
        return drive(sumo, scenario, road, end=stop, progress=progress)


def run_baseline_loop(
    scenario: Scenario,
    out_dir: Path,
    *,
    end: float | None = None,
    seed: int | None = None,
    study_outputs: bool = False,
    fcd: Literal["platoon", "all", "none"] | None = None,
    action_step_length: float | None = None,
) -> Recorder:
    """The scenario's traffic with SUMO's own drivers for the trucks (a study's baseline).

    No truck is taken over; the leader follows ``leader.speed_profile`` as in the
    co-simulation. The recorder holds the background traffic and the collisions only.
    ``study_outputs``, ``fcd`` and ``action_step_length`` are :func:`run_loop`'s (the platoon's
    vehicles are the leader, the controlled trucks and the cut-in candidates).
    """
    stop = end if end is not None else scenario.end
    rec = Recorder(scenario, stop)
    road = _road(scenario)
    wall0 = time.perf_counter()
    with SumoAdapter(
        scenario.sumocfg, seed=seed, end=stop, output_dir=out_dir, extra_args=SUMO_ARGS,
        study_outputs=study_outputs, fcd=fcd, action_step_length=action_step_length,
        fcd_vehicles=(*scenario.leaders, *scenario.controlled),
    ) as sumo:  # fmt: skip
        rec.seed = sumo.seed_used
        sample = max(1, round(POSITION_SAMPLE_S / sumo.step_length))
        k = 0
        while True:
            step = sumo.step()
            rec.record_world(step.time, step)
            if k % sample == 0:  # the same time-space samples as the co-simulation's
                rec.record_positions(_positions(step.time, step, road, {}))
            k += 1
            for spec in scenario.platoons:
                if spec.leader in step.vehicles and spec.leader_profile is not None:
                    sumo.set_speed(
                        spec.leader, spec.leader_profile.speed(step.time + sumo.step_length)
                    )
            if (stop is not None and step.time >= stop - 1e-9) or step.finished:
                break
    rec.finish(time.perf_counter() - wall0)
    return rec


def drive(
    world: World,
    platoon: Platoon,
    road: Road,
    *,
    end: float | None,
    progress: Callable[[float], None] | None = None,
    plant_substeps: int = PLANT_SUBSTEPS,
) -> Recorder:
    """Run ``platoon``'s platoons in ``world`` until ``end`` (or the world is done); the one loop.

    Every platoon of the run (:attr:`~platoon_cosim.scenario.Platoon.platoons`) has its own
    :class:`~controllers.coordinator.PlatoonController`, created once its leader and members
    are on the road. At each step all of them decide from the same observation of the world
    (each sees the others' trucks as traffic), then every command is applied.

    Parameters
    ----------
    world
        SUMO (:class:`~platoon_cosim.sumo_adapter.SumoAdapter`, started) or the plant alone
        (:class:`~platoon_cosim.plant_world.PlantWorld`).
    platoon
        The run: its platoons, controllers and manoeuvres.
    road
        The road the platoons drive (road coordinates).
    end
        End time [s]; None runs until the world is done.
    progress
        Called with the simulation time after every step.
    plant_substeps
        RK4 sub-steps of each truck's plant per step.
    """
    rec = Recorder(platoon, end)
    st = LoopState()
    runs = [LoopPlatoon(spec, platoon.coordinator_params(spec)) for spec in platoon.platoons]
    owner = {vid: r for r in runs for vid in r.spec.controlled}  # truck -> its platoon
    wall0 = time.perf_counter()
    dt = world.step_length
    plant = TruckPlant(platoon.controller.vehicle, dt, plant_substeps)
    faults = FaultInjector(platoon.faults)
    rec.seed = world.seed_used
    road_edges = set(road.edges)
    former = None
    if platoon.formation is not None:
        former = _Former(platoon, platoon.formation, road, world, st, runs, owner, rec, plant)
    sample = max(1, round(POSITION_SAMPLE_S / dt))  # steps between the road's samples
    shown: dict[str, str] = {}  # vehicle -> the platoon whose colour it wears
    k = 0
    t = 0.0
    while True:
        t_world0 = time.perf_counter()
        step = world.step()
        rec.add_sumo_time(time.perf_counter() - t_world0)
        t = step.time
        rec.record_world(t, step)
        _handle_arrivals(step, st, owner, rec)
        # trucks not driven at the last step: the world moved them in this one, follow it
        for vid in [v for v in st.plants if v not in st.driven]:
            _sync_plant(st, road, plant, platoon, step, vid)
        for vid in sorted(owner.keys() - st.plants.keys() - st.removed):
            v = step.vehicles.get(vid)
            if v is not None and v.edge_id in road_edges and v.lane_position >= v.length:
                # on the platoons' road: from now on the plant drives it
                _take_over(world, st, road, plant, platoon, step, vid)
                ctrl = owner[vid].controller
                if ctrl is not None and vid not in ctrl.trucks:
                    ctrl.add_truck(vid)
        if former is not None:  # platoons from traffic: joins at the outer instants
            former.step(step, k)
        t_ctrl0 = time.perf_counter()
        outs: list[tuple[LoopPlatoon, StepOutput, Observation]] = []
        cache = StepCache(step)  # what more than one platoon's observation reads, once
        seen: set[str] = set()  # every vehicle some platoon observed at this step
        for r in runs:
            spec = r.spec
            if r.ended:
                continue
            here = spec.leader in step.vehicles
            if here and not r.held:  # a leader that overtakes leaves its platoon behind
                world.hold_lane(spec.leader)
                r.held = True
            if here and spec.leader_profile is not None:
                world.set_speed(spec.leader, spec.leader_profile.speed(t + dt))
            ready = here and all(m in st.plants or m in st.removed for m in spec.members)
            if r.controller is None and ready:
                members = [m for m in spec.members if m in st.plants]
                r.controller = PlatoonController(
                    r.params, spec.leader, members, list(spec.candidates)
                )
                for vid in [v for v in r.controller.trucks if v not in st.plants]:
                    r.controller.trucks.pop(vid)  # a candidate not on the road yet: added then
            if r.controller is None or not here:
                continue
            obs = observe(step, st, platoon, r, road, k, dt, cache)
            seen.update(obs.states, obs.others)
            requests, r.pending = r.pending, []
            for i, m in enumerate((*spec.manoeuvres, *r.exits)):
                if i not in r.fired and (req := m.trigger.fires(obs, m.request)) is not None:
                    r.fired.add(i)
                    requests.append(req)
            out = decide(r.controller, obs, road, spec.lane, requests)
            rec.record(t, out, obs.states, st.plants, step, platoon=spec.name)  # the states at t
            if former is not None:
                former.completed(t, r, out)
            outs.append((r, out, obs))
        if outs:  # forget the road position of the vehicles no platoon sees any more
            for vid in [v for v in st.s_hints if v not in seen]:
                del st.s_hints[vid]
        for r, out, obs in outs:  # hand-backs: the supervisor's, and trucks whose route goes on
            ctrl, name = r.controller, r.spec.name
            assert ctrl is not None
            phase = out.decision.phase.value
            for vid in out.released:  # the supervisor gives it up: the world's driver drives it
                world.release(vid)
                st.plants.pop(vid, None)
                st.removed.add(vid)
            for vid, ramp in _leaving(ctrl, obs, road, road_edges):  # its route goes on
                active = ctrl.state.active
                done = active is not None and active.vehicle == vid  # its cut-out ends here
                out.commands.pop(vid, None)
                ctrl.remove_truck(vid)
                world.release(vid)
                st.plants.pop(vid, None)
                st.removed.add(vid)
                to = fsm.Phase.VEHICLE_FOLLOWING.value if done else phase
                why = "cut-out complete: " if done else ""
                rec.event(fsm.Event(t, vid, phase, to, f"{why}{vid} in its lane for its route's "
                                    f"{ramp}: the world's driver takes it there"),
                          platoon=name)  # fmt: skip
        membership = _membership(runs)
        if membership != shown:  # --gui: every vehicle in its platoon's colour
            for vid in shown.keys() - membership.keys():
                world.set_colour(vid, None)
            for vid, name in membership.items():
                if shown.get(vid) != name:
                    world.set_colour(vid, platoon_rgba(name))
            shown = membership
        if k % sample == 0:
            rec.record_positions(_positions(t, step, road, membership))
        driven: set[str] = set()
        for r, out, _ in outs:
            phase = out.decision.phase.value
            for vid, cmd in out.commands.items():
                x0, u, new = faults.apply(vid, t, st.plants[vid], (cmd.F_x, cmd.delta_f))
                for f in new:
                    rec.event(fsm.Event(t, vid, phase, phase, f"injected: {vid} {f.describe()}"),
                              platoon=r.spec.name)  # fmt: skip
                st.plants[vid] = nx = plant.step(x0, u)
                if not np.all(np.isfinite(nx)):  # the supervisor hands it back next step
                    continue
                world.push_pose(
                    vid, nx[0], nx[1], nx[2], nx[3], cog_to_front(platoon, st.lengths[vid])
                )
                driven.add(vid)
        if outs:
            rec.add_control_time(time.perf_counter() - t_ctrl0)
        st.driven = driven
        if progress is not None:
            progress(t)
        k += 1
        if end is not None and t >= end - 1e-9:
            break
        if step.finished:
            break
    if former is not None:
        rec.formation = former.summary()
    for r in runs:  # never silent: a request that never came
        for i, m in enumerate(r.spec.manoeuvres):
            if i not in r.fired:
                req = m.request
                why = (f"trigger: manoeuvre[{i}] ({req.kind.value} of {req.vehicle}) "
                       f"{m.trigger.describe()} never fired; the run ended at {t:g} s")  # fmt: skip
                rec.event(fsm.Event(t, req.vehicle, "", "", why), platoon=r.spec.name)
    rec.finish(time.perf_counter() - wall0)
    return rec


def _membership(runs: Iterable[LoopPlatoon]) -> dict[str, str]:
    """Each vehicle of a running platoon (its leader, its controller's trucks) -> its name."""
    out: dict[str, str] = {}
    for r in runs:
        if r.ended or r.controller is None:
            continue
        out[r.spec.leader] = r.spec.name
        for vid in r.controller.trucks:
            out[vid] = r.spec.name
    return out


def _positions(
    t: float, step: WorldStep, road: Road, members: Mapping[str, str]
) -> list[tuple[float, str, float, int, float, str]]:
    """Every vehicle on the road's edges at ``t``: rows of ``time_space.parquet``.

    ``s`` is the centre along the road from SUMO's lane position (:meth:`Road.s_at`, no
    projection, so that sampling every vehicle costs little); vehicles inside junctions are
    left out.
    """
    rows = []
    for vid, v in step.vehicles.items():
        s = road.s_at(v.edge_id, v.lane_position)
        if s is None:
            continue
        try:
            lane = road.road_lane(v.edge_id, v.lane_index)
        except ValueError:  # a road without SUMO lanes (the plant world): SUMO's index
            lane = v.lane_index
        rows.append((t, vid, s - 0.5 * v.length, lane, v.speed, members.get(vid, "")))
    return rows


class _Former:
    """The formation layer in the loop: platoon-capable trucks joining platoons from traffic.

    Each departing vehicle is drawn platoon-capable or not once (``[formation]``: its vType,
    ``penetration`` with the run's seed, :func:`controllers.formation.capable`); a capable one
    is watched (its leader and route reported). At each outer instant the capable trucks that
    SUMO still drives on the road and the platoons' rear ends go to
    :func:`controllers.formation.plan_joins`; a truck that joins is taken over and handed to
    its platoon's controller (:meth:`~controllers.coordinator.PlatoonController.join_rear`),
    and two lone trucks form a new platoon, the front one its SUMO-driven leader. Events:
    ``formed:``, ``joined:``, ``join complete:`` (its gap closed to e_x^s) and ``refused:`` (once
    per truck, platoon and reason).
    """

    def __init__(
        self,
        run: Platoon,
        formation: Formation,
        road: Road,
        world: World,
        st: LoopState,
        runs: list[LoopPlatoon],
        owner: dict[str, LoopPlatoon],
        rec: Recorder,
        plant: TruckPlant,
    ) -> None:
        self.run, self.formation, self.road = run, formation, road
        # the loop's own objects, the same for the whole run
        self.world, self.st, self.runs, self.owner, self.rec, self.plant = (
            world, st, runs, owner, rec, plant
        )  # fmt: skip
        self.seed = world.seed_used or 0
        self.capable: dict[str, bool] = {}  # every vehicle seen -> platoon-capable
        self.running: set[str] = set()  # the capable ones in the world now (each step's cost)
        self.lone: set[str] = set()  # capable trucks SUMO's drivers drive
        self.route_end: dict[str, float] = {}  # where each capable truck's route leaves the road
        self.joining: dict[str, tuple[str, float]] = {}  # truck -> (platoon, join time [s])
        self.refused: set[tuple[str, str, str]] = set()  # (truck, target, reason) reported
        self.formed: set[str] = set()  # names of the platoons formed from traffic
        self.approaching: set[str] = set()  # formed leaders whose speed _lead sets
        self.slowed: dict[str, CatchUp] = {}  # a truck slowed for one behind it -> the catch-up
        self.held_rears: set[str] = set()  # lone trucks held in their lane while catching up
        self.planned_at: dict[str, float] = {}  # front -> when its catch-up was last planned [s]
        self.catch_ups = 0  # catch-ups started
        # the fleet's figures (summary.json "formation"): joins, and distances and sizes
        self.joins = 0
        self.joins_cut_in = 0
        self.cut_ins: set[str] = set()  # trucks that joined (or tried) by a cut-in
        self.retry: dict[str, float] = {}  # a truck whose join was aborted -> when it may retry
        self.merges = 0
        self.splits = 0  # platoons split (above max_size, at an intruder that stays)
        # (platoon, member, intruder) -> since when the member follows that intruder [s]
        self.intruded: dict[tuple[str, str, str], float] = {}
        self.aborted = 0  # joins whose truck was gone (or handed back) before it completed
        self.join_times: list[float] = []  # of the completed joins [s]
        self.km = [0.0, 0.0]  # capable trucks' distance on the road: all, in a platoon [m]
        self.size_time: dict[int, float] = {}  # platoon size -> platoon-seconds
        self.peak = 0  # most platoons (with at least one member) at once
        self.ratio = round(run.controller.outer_loop.tau1 / run.step_length)
        self.edges = frozenset(road.edges)
        # the network's lane connections (a Scenario's; none in the plant world)
        self.connections = getattr(run, "connections", lambda a, b: ())

    def step(self, step: WorldStep, k: int) -> None:
        """Draw the new vehicles, finish joins, and plan new ones at the outer instants."""
        f = self.formation
        for vid in step.departed:
            v = step.vehicles.get(vid)
            if v is None or vid in self.capable:
                continue
            ok = capable(vid, v.type_id, f.types, f.penetration, self.seed)
            self.capable[vid] = ok
            if ok:
                self.running.add(vid)
            if ok and vid not in self.owner and vid not in {r.spec.leader for r in self.runs}:
                self.lone.add(vid)
                self.world.watch_vehicle(vid)
        for vid in [v for v in self.running if v not in step.vehicles]:
            self.running.discard(vid)  # arrived or teleported
            self.lone.discard(vid)
        self._count(step)
        if k % self.ratio != 0:
            return
        self._abandoned(step)
        for each in self.runs:
            self._missed_exits(each, step)
        for each in self.runs:
            self._hand_over(each, step)
        for each in list(self.runs):
            self._split_oversize(each, step)
            self._split_at_intruders(each, step)
        tails = [t for r in self.runs if (t := self._tail(r, step)) is not None]
        heads = [h for r in self.runs if (h := self._head(r, step)) is not None]
        merges, refusals = plan_merges(heads, tails, f.rules)
        for m in merges:
            self._merge(m, step)
        if merges:
            tails = [t for r in self.runs if (t := self._tail(r, step)) is not None]
        lone = [x for vid in sorted(self.lone) if self.retry.get(vid, -math.inf) <= step.time
                and (x := self._lone(vid, step)) is not None]  # fmt: skip
        # a rear slot's candidate may close up behind it within (22)'s e_x^max
        joins, more = plan_joins(lone, tails, f.rules, self.run.controller.outer_loop.e_x_max)
        for r in [*refusals, *more]:
            key = (r.truck, r.target, r.kind)
            if key not in self.refused:
                self.refused.add(key)
                why = f"refused: {r.truck} does not join {r.target}: {r.reason}"
                self.rec.event(fsm.Event(step.time, r.truck, "", "", why))
        by_leader = {r.spec.leader: r for r in self.runs if not r.ended}
        paired = {vid for j in joins for vid in (j.truck, j.leader)}
        for j in joins:
            v = step.vehicles.get(j.truck)
            if v is None:
                continue
            run = by_leader.get(j.leader)
            if run is None:  # two lone trucks: a new platoon, the front one its leader
                run = self._new_platoon(j.leader, step)
                by_leader[j.leader] = run
            ctrl = run.controller
            assert ctrl is not None
            if j.behind is not None:  # a cut-in join: the paper's cut-in, from its lane
                self._cut_in(j, run, step)
                continue
            behind = ctrl.state.members[-1] if ctrl.state.members else run.spec.leader
            self._take(j.truck, run, step)
            self.lone.discard(j.truck)
            self.joins += 1
            why = (f"joined: {j.truck} joins {run.spec.name} at its rear behind {behind} "
                   f"({j.gap:.1f} m ahead)")  # fmt: skip
            self.rec.event(fsm.Event(step.time, j.truck, "", "", why), platoon=run.spec.name)
        # trucks at one limiter keep their gaps: the partner ahead slows for the one behind
        rest = [x for x in lone if x.id not in paired and x.id in self.lone]
        heads = [h for r in self.runs if (h := self._head(r, step)) is not None]
        tails = [t for r in self.runs if (t := self._tail(r, step)) is not None]
        steady = {r.spec.name for r in self.runs if r.spec.name not in self.formed}
        ongoing = {c.rear: c for c in self.slowed.values()}
        # not before every platoon on the road has its controller (and so its rear end)
        if all(r.controller is not None for r in self.runs if r.spec.leader in step.vehicles):
            ended: dict[str, str] = {}
            plan = plan_catch_ups(rest, heads, tails, f.rules, steady, ongoing, ended)
            self._catch_up(plan, step, ended)
        self._lead(step)  # the formed platoons' leaders, new ones included

    def _catch_up(self, plan: list[CatchUp], step: WorldStep, why: Mapping[str, str]) -> None:
        """Start, keep and end the catch-ups (:func:`controllers.formation.plan_catch_ups`).

        A lone front truck is slowed here, towards its catch-up speed at
        :data:`APPROACH_DECELERATION` at most; a formed platoon's leader by :meth:`_lead`. A
        lone rear truck keeps its lane meanwhile (:meth:`World.hold_lane`: SUMO's driver would
        overtake the slower truck it catches up with), and is freed if the catch-up ends
        without a join. One that the rules do not plan for a moment goes on for
        :data:`CATCH_UP_GRACE_S`. Events: ``catch-up:`` when one starts, ``catch-up ended:``
        with ``why`` (by rear) when one ends without the two in one platoon.
        """
        new = {c.front: c for c in plan}
        planned = {c.rear for c in plan} | set(new)
        driven = self.lone | {r.spec.leader for r in self.runs if not r.ended}  # by SUMO
        for front, old in self.slowed.items():  # one the rules miss for a moment goes on
            recent = step.time - self.planned_at.get(front, -math.inf) <= CATCH_UP_GRACE_S
            if front not in new and old.rear not in planned and recent:
                if {front, old.rear} <= driven:
                    new[front] = old
        for c in plan:
            self.planned_at[c.front] = step.time
        for front, old in list(self.slowed.items()):
            if front in new and new[front].rear == old.rear:
                continue
            del self.slowed[front]
            run = self.owner.get(old.rear)
            if run is None or run.spec.leader != front:  # not joined, nor merged into it
                text = (f"catch-up ended: {old.rear} no longer catches up with {old.target}: "
                        f"{why.get(old.rear, 'it left the road')}")  # fmt: skip
                self.rec.event(fsm.Event(step.time, old.rear, "", "", text))
            if old.rear in self.held_rears and old.rear in self.lone:
                self.world.free_lane(old.rear)
            self.held_rears.discard(old.rear)
            if front in self.lone and front in self.approaching:
                self.world.set_speed(front, -1.0)  # back to SUMO's own speed
                self.approaching.discard(front)
        period = self.ratio * self.run.step_length
        for front, c in new.items():
            if front not in self.slowed:
                if c.rear in self.lone:
                    self.world.hold_lane(c.rear)
                    self.held_rears.add(c.rear)
                self.catch_ups += 1
                text = (f"catch-up: {front} slows to {c.speed:.1f} m/s for {c.rear}, "
                        f"{c.gap:.0f} m behind {c.target}")  # fmt: skip
                self.rec.event(fsm.Event(step.time, c.rear, "", "", text))
            self.slowed[front] = c
            v = step.vehicles.get(front)
            if front in self.lone and v is not None:
                self.world.set_speed(front, max(c.speed, v.speed - APPROACH_DECELERATION * period))
                self.approaching.add(front)

    def _take(self, vid: str, run: LoopPlatoon, step: WorldStep) -> None:
        """Take SUMO-driven truck ``vid`` over into the rear of ``run``."""
        ctrl = run.controller
        assert ctrl is not None
        if vid in self.held_rears:  # its own modes, for when SUMO's driver takes it back
            self.world.free_lane(vid)
            self.held_rears.discard(vid)
        _take_over(self.world, self.st, self.road, self.plant, self.run, step, vid)
        ctrl.join_rear(vid)
        self.owner[vid] = run
        self.joining[vid] = (run.spec.name, step.time)
        self.rec.add_platoon_vehicle(vid)
        self._exit(vid, run, step)

    def _cut_in(self, j: Join, run: LoopPlatoon, step: WorldStep) -> None:
        """Take lone truck ``j.truck`` over as a cut-in candidate of ``run`` and request it."""
        assert j.behind is not None
        ctrl = run.controller
        assert ctrl is not None
        vid = j.truck
        _take_over(self.world, self.st, self.road, self.plant, self.run, step, vid)
        ctrl.add_candidate(vid, j.behind)
        self.owner[vid] = run
        self.lone.discard(vid)
        self.joining[vid] = (run.spec.name, step.time)
        self.cut_ins.add(vid)
        self.joins_cut_in += 1
        self.rec.add_platoon_vehicle(vid)
        why = (f"join requested: {vid} cuts into {run.spec.name} behind {j.behind} from the "
               f"next lane ({j.gap:.1f} m behind it)")  # fmt: skip
        run.pending.append(fsm.Request(fsm.Kind.CUT_IN, vid, j.behind, cause=f"formation: {why}"))
        self.rec.event(fsm.Event(step.time, vid, "", "", why), platoon=run.spec.name)
        self._exit(vid, run, step)

    def _abandoned(self, step: WorldStep) -> None:
        """Cut-in joins that ended without the truck in the platoon: it goes back to SUMO."""
        for vid in [v for v in self.cut_ins if v in self.joining]:
            run = self.owner.get(vid)
            ctrl = run.controller if run is not None else None
            if run is None or ctrl is None:
                continue
            state = ctrl.state
            if vid in state.members:
                continue
            busy = [*([state.active] if state.active else []), *state.queue, *run.pending]
            if any(r.vehicle == vid for r in busy):
                continue  # requested, queued or under way
            ctrl.remove_truck(vid)
            self.world.release(vid)
            self.st.plants.pop(vid, None)
            self.owner.pop(vid, None)
            del self.joining[vid]
            self.aborted += 1
            self.lone.add(vid)  # it may try again, later
            self.retry[vid] = step.time + JOIN_RETRY_S
            why = (f"join aborted: {vid} is not in {run.spec.name} (its cut-in ended without "
                   "it): SUMO's driver takes it back")  # fmt: skip
            self.rec.event(fsm.Event(step.time, vid, "", "", why), platoon=run.spec.name)

    def _missed_exits(self, run: LoopPlatoon, step: WorldStep) -> None:
        """A member whose exit cut-out ended without it leaving goes back to SUMO's driver.

        Its cut-out to its ramp's side (requested by its exit trigger) was aborted (no safe
        gap in the target lane within ``manoeuvre_timeout``, in dense traffic) or refused: it
        leaves the platoon where it is, and SUMO's driver, whose lane changes negotiate a gap,
        takes it to its exit. The platoon closes up behind it.
        """
        ctrl = run.controller
        if ctrl is None:
            return
        state = ctrl.state
        n = len(run.spec.manoeuvres)
        for i, m in enumerate(run.exits):
            vid = m.request.vehicle
            if n + i not in run.fired or vid not in state.members or vid not in self.st.plants:
                continue
            busy = [*([state.active] if state.active else []), *state.queue, *run.pending]
            if any(r.vehicle == vid for r in busy):
                continue
            ctrl.remove_truck(vid)
            self.world.release(vid)
            self.st.plants.pop(vid, None)
            self.st.removed.add(vid)
            self.owner.pop(vid, None)
            self.joining.pop(vid, None)
            why = (f"left: {vid} leaves {run.spec.name} where it is: its cut-out for "
                   f"{m.trigger.describe()} ended without it (SUMO's driver takes it to its "
                   "exit)")  # fmt: skip
            self.rec.event(fsm.Event(step.time, vid, "", "", why), platoon=run.spec.name)
            state = ctrl.state

    def _exit(self, vid: str, run: LoopPlatoon, step: WorldStep) -> None:
        """Member ``vid``'s cut-out where its route leaves the road by a ramp, if it does."""
        route = step.routes.get(vid)
        if not route:
            return
        lc = self.run.safety.lane_change_timeout
        trigger = exit_trigger(vid, route, self.road, self.connections, lc, run.spec.lane)
        if trigger is not None:
            run.exits.append(Manoeuvre(fsm.Request(fsm.Kind.CUT_OUT, vid), trigger))

    def _hand_over(self, run: LoopPlatoon, step: WorldStep) -> None:
        """A leader that leaves the road: its first member leads on, handed to SUMO's driver.

        The leader leaves when its body is wholly out of the platoon's lane (a lane change for
        its exit, which SUMO's driver makes), when it is on an edge off the road (its exit; a
        junction's internal edge still counts as the road) or gone from the world. Up to there
        its platoon follows it. The first member is then released to SUMO's driver (from its
        plant's speed), with the old leader no longer ahead of it in its lane (SUMO's driver
        would brake hard to open its own time gap behind it), and keeps its lane as a leader;
        the others follow it as before. A leader without members leaves its platoon dissolved.
        (Handed over only once it was off the road, a platoon followed its exiting leader down
        to its speed on a jammed ramp, standing on the motorway: 5 collisions in the corridor's
        10 minutes, measured.)
        """
        ctrl = run.controller
        if ctrl is None:
            return
        leader = run.spec.leader
        v = step.vehicles.get(leader)
        if v is not None:
            on_road = v.edge_id in self.edges or v.edge_id.startswith(":")
            d = _reading_state(self.road, v, {}).d if v.edge_id in self.edges else math.nan
            lane = self.road.lane_offsets()[run.spec.lane]
            out_of_lane = abs(d - lane) >= 0.5 * (_lane_width(self.road) + v.width)
            if on_road and not out_of_lane:
                return  # still ahead of its platoon, in its lane
            why = f"it took {v.edge_id}" if not on_road else "it left the platoon's lane"
        else:
            why = "it left the simulation"
        members = ctrl.state.members
        if not members:
            run.controller, run.dissolved = None, True
            why = f"dissolved: {run.spec.name}: {leader} leaves ({why})"
            self.rec.event(fsm.Event(step.time, leader, "", "", why), platoon=run.spec.name)
            return
        first = members[0]
        active = ctrl.state.active
        if v is not None and active is not None and active.vehicle == first:
            return  # its own manoeuvre first (the old leader is still on the road)
        speed = float(self.st.plants[first][3]) if first in self.st.plants else math.nan
        self.world.release(first)  # SUMO drives it on from the plant's pose and speed
        self.st.plants.pop(first, None)
        self.owner.pop(first, None)
        self.joining.pop(first, None)
        ctrl.hand_over()  # the manoeuvres in progress go on behind the new leader
        run.spec = replace(run.spec, leader=first, members=ctrl.state.members)
        self.world.hold_lane(first)
        run.held = True
        self.formed.add(run.spec.name)  # its leader drives as a formed platoon's
        why = (f"handed over: {leader} leaves {run.spec.name} ({why}); {first} leads it, "
               f"handed to SUMO's driver at {speed:.1f} m/s")  # fmt: skip
        self.rec.event(fsm.Event(step.time, leader, "", "", why), platoon=run.spec.name)

    def _split_oversize(self, run: LoopPlatoon, step: WorldStep) -> None:
        """A platoon above ``max_size`` splits: its trucks beyond form a platoon of their own.

        Merges and joins never go beyond ``max_size``; a platoon of ``platoon.toml`` may. Not
        while the platoon has a manoeuvre in progress or queued.
        """
        ctrl = run.controller
        limit = self.formation.rules.max_size
        if ctrl is None or 1 + len(ctrl.state.members) <= limit or self._busy(run):
            return
        self._split(run, limit - 1, step, f"above max_size {limit}")

    def _split_at_intruders(self, run: LoopPlatoon, step: WorldStep) -> None:
        """A platoon whose member follows an intruder longer than ``intruder_split`` splits.

        It splits in front of that member, which leads the trucks behind it as a platoon of
        their own.
        """
        ctrl = run.controller
        if ctrl is None:
            return
        now = {(run.spec.name, m, i) for m, i in ctrl.state.intruder_of}
        for key in [k for k in self.intruded if k[0] == run.spec.name and k not in now]:
            del self.intruded[key]
        for key in now:
            self.intruded.setdefault(key, step.time)
        wait = self.formation.rules.intruder_split
        members = ctrl.state.members
        mine = sorted((k, since) for k, since in self.intruded.items() if k[0] == run.spec.name)
        for key, since in mine:  # (a platoon merged into another keeps its own keys: not these)
            _, member, intruder = key
            if since > step.time - wait or member not in members or ctrl.state.active:
                continue
            del self.intruded[key]
            why = f"{intruder} in front of {member} for {step.time - since:.0f} s"
            self._split(run, members.index(member), step, why)
            return  # one split an instant

    def _split(self, run: LoopPlatoon, k: int, step: WorldStep, cause: str) -> None:
        """Split ``run`` in front of its member ``k``: that member leads the trucks behind it.

        It is handed to SUMO's driver (from its plant's speed) as the new platoon's leader,
        keeping its lane; the trucks behind it follow it as before.
        """
        ctrl = run.controller
        assert ctrl is not None
        members = ctrl.state.members
        head, rest = members[k], members[k + 1 :]
        for vid in reversed(rest):  # from the back: nobody closes up on the way
            ctrl.remove_truck(vid)
        ctrl.remove_truck(head)
        speed = float(self.st.plants[head][3]) if head in self.st.plants else math.nan
        self.world.release(head)
        self.st.plants.pop(head, None)
        self.owner.pop(head, None)
        new = self._new_platoon(head, step, why="split")
        assert new.controller is not None
        for vid in rest:
            new.controller.join_rear(vid, formed=True)
            self.owner[vid] = new
        new.spec = replace(new.spec, members=tuple(rest))
        run.spec = replace(run.spec, members=ctrl.state.members)
        trucks = ", ".join([head, *rest])
        why = (f"split: {run.spec.name} ({cause}): {head} leads {new.spec.name} ({trucks}), "
               f"handed to SUMO's driver at {speed:.1f} m/s")  # fmt: skip
        self.rec.event(fsm.Event(step.time, head, "", "", why), platoon=run.spec.name)
        self.splits += 1

    def _merge(self, m: Merge, step: WorldStep) -> None:
        """Platoon ``m.platoon`` joins the rear of ``m.into``: its leader is taken over."""
        by_name = {r.spec.name: r for r in self.runs}
        back, front = by_name[m.platoon], by_name[m.into]
        assert back.controller is not None and front.controller is not None
        members = back.controller.state.members
        ahead = front.controller.state.members
        behind = ahead[-1] if ahead else front.spec.leader
        leader = back.spec.leader
        self._take(leader, front, step)
        for vid in members:  # they keep their plants, places and predecessors
            front.controller.join_rear(vid, formed=vid not in self.joining)
            self._exit(vid, front, step)
            self.owner[vid] = front
            if vid in self.joining:
                self.joining[vid] = (front.spec.name, self.joining[vid][1])
        back.controller, back.merged_into = None, front.spec.name
        self.merges += 1
        size = 1 + len(front.controller.state.members)
        why = (f"merged: {back.spec.name} ({', '.join([leader, *members])}) joins "
               f"{front.spec.name} at its rear behind {behind} ({m.gap:.1f} m ahead); "
               f"{front.spec.name} has {size} vehicles")  # fmt: skip
        self.rec.event(fsm.Event(step.time, leader, "", "", why), platoon=front.spec.name)

    def _head(self, run: LoopPlatoon, step: WorldStep) -> Head | None:
        """A platoon's front; None before its controller runs or without its leader."""
        ctrl = run.controller
        leader = run.spec.leader
        v = step.vehicles.get(leader)
        if ctrl is None or v is None or leader not in step.leaders:
            return None
        busy = self._busy(run)
        if not busy and len(run.fired) < len(run.spec.manoeuvres):
            busy = "manoeuvres still to come"
        me = _reading_state(self.road, v, {})
        lane = nearest_lane(me.d, self.road.lane_offsets())
        return Head(run.spec.name, leader, lane, 1 + len(ctrl.state.members), busy,
                    step.leaders.get(leader), self._route_left(leader, me.s, step), me.s,
                    v.speed)  # fmt: skip

    def _busy(self, run: LoopPlatoon) -> str:
        """The platoon's manoeuvre in progress or queued, or a join in progress ("" if none)."""
        ctrl = run.controller
        assert ctrl is not None
        state = ctrl.state
        busy = [*([state.active] if state.active else []), *state.queue]
        if busy:
            return f"{busy[0].kind.value} of {busy[0].vehicle}"
        if ctrl.faults:
            return f"fault of {', '.join(sorted(ctrl.faults))}"
        joining = [v for v, (name, _) in self.joining.items() if name == run.spec.name]
        if joining:
            return JOINING
        return ""

    def _new_platoon(self, leader: str, step: WorldStep, why: str = "formed") -> LoopPlatoon:
        """A platoon led by lone truck ``leader`` (its members join it next)."""
        first = self.run.first
        me = _reading_state(self.road, step.vehicles[leader], {})
        lane = nearest_lane(me.d, self.road.lane_offsets())
        spec = PlatoonSpec(name=f"P{len(self.runs)}", leader=leader, members=(),
                           topology=first.topology, lane=lane, spacing=first.spacing,
                           truck_speed_limit=first.truck_speed_limit)  # fmt: skip
        params = self.run.coordinator_params(spec)
        run = LoopPlatoon(spec, params, PlatoonController(params, leader, []), held=True)
        self.formed.add(spec.name)
        self.world.hold_lane(leader)
        self.runs.append(run)
        self.lone.discard(leader)
        self.rec.add_platoon(spec)
        text = f"formed: {spec.name} led by {leader} in lane {lane}"
        if why != "formed":
            text += f" ({why})"
        self.rec.event(fsm.Event(step.time, leader, "", "", text), platoon=spec.name)
        return run

    def _lone(self, vid: str, step: WorldStep) -> Lone | None:
        """A lone capable truck as the formation layer sees it; None while off the road."""
        v = step.vehicles.get(vid)
        if v is None or v.edge_id not in self.edges or v.lane_position < v.length:
            return None
        if abs(v.lateral_offset) > TAKE_OVER_LATERAL_M or abs(v.lateral_speed) > 0.1:
            return None  # changing lanes (SUMO's sublane model): taken over once in its lane
        ahead = step.leaders.get(vid)
        front = step.vehicles.get(ahead[0]) if ahead is not None else None
        if ahead is not None and front is not None and v.speed - front.speed > 0.5:
            if ahead[1] < TAKE_OVER_TTC_S * (v.speed - front.speed):
                return None  # closing in on the vehicle ahead: SUMO's driver brakes first
        me = _reading_state(self.road, v, {})
        lane = nearest_lane(me.d, self.road.lane_offsets())
        left = self._route_left(vid, me.s, step)
        return Lone(vid, lane, v.speed, me.s, step.leaders.get(vid), left)

    def _tail(self, run: LoopPlatoon, step: WorldStep) -> Tail | None:
        """A platoon's rear end; None before its controller runs or without its leader."""
        ctrl = run.controller
        leader = run.spec.leader
        if ctrl is None or leader not in step.vehicles:
            return None
        state = ctrl.state
        last = state.members[-1] if state.members else leader
        what = self._busy(run)
        chain = tuple((vid, _reading_state(self.road, v, {}).s) for vid in (leader, *state.members)
                      if (v := step.vehicles.get(vid)) is not None)  # fmt: skip
        s_last = chain[-1][1] if chain and chain[-1][0] == last else math.nan
        left = self._route_left(leader, s_last, step)
        v_last = step.vehicles[last].speed if last in step.vehicles else math.nan
        return Tail(run.spec.name, leader, last, run.spec.lane, 1 + len(state.members), what, left,
                    chain, v_last)  # fmt: skip

    def _route_left(self, vid: str, s: float, step: WorldStep) -> float:
        """Road ``vid``'s route has ahead of ``s`` before it leaves the road [m]."""
        end = self.route_end.get(vid)
        if end is None:
            route = step.routes.get(vid)
            v = step.vehicles.get(vid)
            if not route or v is None or v.edge_id not in route:
                return math.inf if not route else 0.0
            i = route.index(v.edge_id)
            last = v.edge_id
            for e in route[i + 1 :]:
                if e not in self.edges:
                    break
                last = e
            end = self.route_end[vid] = self.road.edge_span(last)[1]
        return end - s

    def _count(self, step: WorldStep) -> None:
        """Each step: the capable trucks' distance (in a platoon or not) and platoon sizes."""
        dt = self.run.step_length
        grouped: set[str] = set()
        active = 0
        for r in self.runs:
            if r.controller is None or not r.controller.state.members:
                continue
            members = r.controller.state.members
            grouped.add(r.spec.leader)
            grouped.update(members)
            size = 1 + len(members)
            self.size_time[size] = self.size_time.get(size, 0.0) + dt
            active += 1
        self.peak = max(self.peak, active)
        for vid in self.running:
            v = step.vehicles.get(vid)
            if v is not None and v.edge_id in self.edges:
                self.km[0] += v.speed * dt
                if vid in grouped:
                    self.km[1] += v.speed * dt

    def summary(self) -> dict[str, Any]:
        """The fleet's formation figures for ``summary.json`` (README, "Outputs")."""
        times = np.asarray(self.join_times, dtype=float)
        waits = [w for p in self.rec.queue_waits().values() for w in p]
        return {
            "capable_trucks": sum(self.capable.values()),
            "platoons_formed": len(self.formed),
            "platoons_at_once_max": self.peak,
            "joins": self.joins,
            "joins_cut_in": self.joins_cut_in,
            "joins_completed": len(self.join_times),
            "joins_aborted": self.aborted,
            "join_time_s": {
                "p50": float(np.median(times)) if times.size else None,
                "max": float(times.max()) if times.size else None,
            },
            "merges": self.merges,
            "catch_ups": self.catch_ups,
            "splits": self.splits,
            "capable_km": self.km[0] / 1000.0,
            "capable_km_in_platoon": self.km[1] / 1000.0,
            "share_km_in_platoon": self.km[1] / self.km[0] if self.km[0] > 0 else None,
            # platoon-seconds by size (its leader included)
            "size_seconds": {str(k): v for k, v in sorted(self.size_time.items())},
            "requests_queued": sum(e.reason.startswith("queued:") for e in self.rec.events),
            "queue_wait_max_s": max(waits) if waits else None,
        }

    def completed(self, t: float, run: LoopPlatoon, out: StepOutput) -> None:
        """``join complete:`` for each of ``run``'s joining trucks whose gap has closed.

        It is a member, its formation ramp ended, it follows its platoon's own vehicle (not an
        intruder: a spacing error read against a car that squeezed in ahead says nothing about
        the join) and its spacing error is within :data:`JOINED_M` (behind a SUMO-driven leader
        in traffic the members' errors rarely stay within e_x^s, 0.5 m).
        """
        ctrl = run.controller
        assert ctrl is not None
        for vid, (name, t0) in list(self.joining.items()):
            if name != run.spec.name:
                continue
            if vid not in ctrl.trucks:
                del self.joining[vid]  # gone before it completed (its own event says why)
                self.aborted += 1
                continue
            e = out.errors.get(vid)
            placed = vid in ctrl.state.members and not ctrl.forming(vid)
            placed = placed and vid not in dict(ctrl.state.intruder_of)
            if placed and ctrl.state.active is None and e is not None and abs(e[0]) <= JOINED_M:
                del self.joining[vid]
                self.join_times.append(t - t0)
                self.rec.event(fsm.Event(t, vid, "", "", f"join complete: {vid} in {name} after "
                                    f"{t - t0:.1f} s"), platoon=name)  # fmt: skip

    def _lead(self, step: WorldStep) -> None:
        """Hold each formed platoon's leader to an acceleration its members can follow.

        SUMO's driver of a lone truck accelerates at its vType's ``accel`` at any speed; the
        trucks' engines (``[vehicle] engine_power``) deliver less at speed (0.36 m/s^2 at
        25 m/s for the default truck). As its platoon's leader, its acceleration is held to
        :data:`LEADER_ACCEL_SHARE` of what a truck delivers at its speed, so that the members
        keep the rest to close their spacing errors (simpla likewise gives a leader its own
        vType); while a truck joins (at the rear, or by a cut-in), to :data:`LEADER_ACCEL_MIN`,
        and its speed to the slowest speed limiter (a vType's ``maxSpeed``) of its members and
        the joining truck less ``catch_up_margin``, so that the joining truck can catch up at
        ``catch_up_margin``. Behind another platoon, within the
        look-ahead, its speed is held to that platoon's last vehicle's plus what braking at
        :data:`APPROACH_DECELERATION` takes away by :data:`APPROACH_GAP_M`, and at least plus
        ``catch_up_margin``; it slows at that deceleration at most. A leader slowed for a
        catch-up (:meth:`_catch_up`) drives at most at its catch-up speed, reached at that
        deceleration at most.
        """
        period = self.ratio * self.run.step_length
        veh = self.run.controller.vehicle
        for run in self.runs:
            if run.spec.name not in self.formed or run.controller is None:
                continue
            v = step.vehicles.get(run.spec.leader)
            if v is None:
                continue
            a = LEADER_ACCEL_SHARE * max(
                (veh.drive_force_limit(v.speed) - veh.resistance(v.speed)) / veh.m, 0.0
            )
            # a truck joins, at its rear or by a cut-in (whose candidate, behind the rear or
            # beside a member, must reach its slot too: at one limiter with the platoon it
            # never did, and the cut-ins in the corridor ended by timeout 6 to 24 m short)
            joiners = [v for v, (name, _) in self.joining.items() if name == run.spec.name]
            joining = bool(joiners)
            if joining:  # the joining truck catches up: the leader holds its speed
                a = 0.0
            self.world.set_accel(run.spec.leader, max(a, LEADER_ACCEL_MIN))
            # and stays catch_up_margin below the slowest member's speed limiter, so that the
            # member can catch up at all (at its limiter it could not)
            members = [*run.controller.state.members, *joiners]
            limiter = min((self.st.max_speeds.get(m, math.inf) for m in members), default=math.inf)
            hold = limiter - self.formation.rules.catch_up_margin
            slowed = self.slowed.get(run.spec.leader)
            cap = math.inf
            if slowed is not None:  # a catch-up: towards its speed, gently
                cap = max(slowed.speed, v.speed - APPROACH_DECELERATION * period)
            if joining and math.isfinite(hold):
                self.world.set_speed(run.spec.leader, min(v.speed, max(hold, 0.0), cap))
                self.approaching.add(run.spec.leader)
                continue
            # behind another platoon within the look-ahead: approach it at catch_up_margin, so
            # that a merge starts as gently as a join (SUMO's driver would close in at its own
            # speed and brake late)
            ahead = step.leaders.get(run.spec.leader)
            gap = ahead[1] if ahead is not None else math.inf
            other = step.vehicles.get(ahead[0]) if ahead is not None else None
            near = gap <= self.formation.rules.look_ahead
            if near and other is not None and other.id in self.platooned():
                # braking at APPROACH_DECELERATION brings it to catch_up_margin at APPROACH_GAP_M
                room = max(gap - APPROACH_GAP_M, 0.0)
                margin = max(self.formation.rules.catch_up_margin,
                             math.sqrt(2.0 * APPROACH_DECELERATION * room))  # fmt: skip
                target = other.speed + margin
                slower = v.speed - APPROACH_DECELERATION * period
                self.world.set_speed(run.spec.leader, min(max(target, slower), cap))
                self.approaching.add(run.spec.leader)
            elif math.isfinite(cap):
                self.world.set_speed(run.spec.leader, cap)
                self.approaching.add(run.spec.leader)
            elif run.spec.leader in self.approaching:
                self.world.set_speed(run.spec.leader, -1.0)  # back to SUMO's own speed
                self.approaching.discard(run.spec.leader)

    def platooned(self) -> set[str]:
        """Every vehicle of a running platoon, its leader included."""
        out: set[str] = set()
        for r in self.runs:
            if r.controller is not None:
                out.add(r.spec.leader)
                out.update(r.controller.state.members)
        return out


class StepCache:
    """What the observations of one step share (:func:`observe`, one per platoon).

    The road states of the trucks' plants and of the world's readings, each computed once, and
    the on-road vehicles' positions as arrays: a platoon finds the vehicles near it in one
    array operation, not a loop over every vehicle in Python.
    """

    def __init__(self, step: WorldStep) -> None:
        self.step = step
        self.trucks: dict[str, RoadState] = {}
        self.readings: dict[str, RoadState] = {}
        self._ids: list[str] | None = None
        self._xy: FloatArray | None = None

    def near(self, x: float, y: float, reach: float) -> list[str]:
        """The on-road vehicles whose front is within ``reach`` of ``(x, y)`` [m]."""
        if self._ids is None:
            on = [(vid, v.x, v.y) for vid, v in self.step.vehicles.items() if v.on_road]
            self._ids = [vid for vid, _, _ in on]
            self._xy = np.array([(vx, vy) for _, vx, vy in on], dtype=float).reshape(-1, 2)
        assert self._xy is not None
        d = np.hypot(self._xy[:, 0] - x, self._xy[:, 1] - y)
        return [self._ids[i] for i in np.flatnonzero(d < reach)]


def observe(
    step: WorldStep,
    st: LoopState,
    platoon: Platoon,
    run: LoopPlatoon,
    road: Road,
    k: int,
    dt: float,
    cache: StepCache | None = None,
) -> Observation:
    """The step's observation of platoon ``run`` in road coordinates (step 4 of the loop).

    ``states`` has the platoon's leader (from the world's reading) and every truck its
    controller drives (from its plant); ``others`` every other vehicle within
    :data:`LOOK_AHEAD_M` of the platoon's ends, in any lane, the other platoons' trucks among
    them (from their plants); ``speed_limits`` the driven trucks' (:func:`speed_limits`).
    ``cache`` holds what the step's observations share (:class:`StepCache`): each vehicle's
    road state is computed once, whichever platoon asks first.
    """
    cache = cache or StepCache(step)
    truck_states, readings = cache.trucks, cache.readings
    ctrl = run.controller
    assert ctrl is not None
    spec = run.spec
    hints = st.s_hints

    def truck_state(vid: str) -> RoadState:
        state = truck_states.get(vid)
        if state is None:
            p = st.plants[vid]
            pose = road.to_road(p[0], p[1], p[2], s_hint=hints.get(vid))
            hints[vid] = pose.s
            state = truck_states[vid] = RoadState(
                s=pose.s, d=pose.d, psi=pose.psi_rel, v_x=p[3], v_y=p[4], gamma=p[5],
                curvature=pose.curvature, length=st.lengths[vid], width=st.widths[vid],
                actuators=(float(p[6]), float(p[7])),
            )  # fmt: skip
        return state

    head = step.vehicles[spec.leader]
    states: dict[str, RoadState] = {spec.leader: _reading_state(road, head, hints)}
    for vid in st.plants:
        if vid in ctrl.trucks:
            states[vid] = truck_state(vid)
    # the platoon's extent as a circle around the leader: the vehicles outside are far
    reach = (
        LOOK_AHEAD_M
        + sum(st.lengths[v] for v in ctrl.trucks if v in st.lengths)
        + len(ctrl.trucks) * 2.0 * spec.spacing.desired_distance(40.0)
    )
    others: dict[str, RoadState] = {}
    for vid in cache.near(head.x, head.y, reach):  # in one array operation per platoon
        if vid in states:
            continue
        if vid in st.plants:
            others[vid] = truck_state(vid)
        elif (reading := readings.get(vid)) is not None:
            others[vid] = reading
        else:
            others[vid] = readings[vid] = _reading_state(road, step.vehicles[vid], hints)
    platoon_ids = (spec.leader, *ctrl.trucks)
    limits = speed_limits(road, platoon, states, ctrl.trucks, st, spec.truck_speed_limit)
    return Observation(
        t=step.time, k=k, dt=dt, leader=spec.leader, members=ctrl.state.members,
        states=states, others=others,
        leaders={vid: step.leaders.get(vid) for vid in ctrl.trucks if vid in states},
        detections=step.detections,
        edges={vid: (v.edge_id, v.lane_position) for vid in platoon_ids
               if (v := step.vehicles.get(vid)) is not None},
        routes=step.routes, speed_limits=limits,
    )  # fmt: skip


def preview_distance(platoon: Platoon) -> float:
    """How far ahead of its front bumper a truck sees the lane's speed limits [m].

    Far enough to slow from the top speed ``v_x_max`` to standstill at ``d_speed_limit`` and
    :data:`~controllers.speed_limits.APPROACH_MARGIN_S` at ``v_x_max``: every lower limit that
    can bind (:func:`controllers.speed_limits.approach_speed`) is in view. A map's electronic
    horizon (ADASIS) gives a truck's controllers the limits ahead in the same way.
    """
    c = platoon.controller
    b = c.envelope.d_speed_limit if c.envelope is not None else 1.0
    top = c.vehicle.v_x_max
    return top * top / (2.0 * b) + top * APPROACH_MARGIN_S


@functools.lru_cache(maxsize=64)
def lane_limits(road: Road, road_lane: int) -> tuple[tuple[float, float], ...]:
    """``(s [m], limit [m/s])`` where road lane ``road_lane``'s speed limit changes, in order.

    The limit is the network's per lane and edge (:meth:`Road.speed_limit`): it changes at an
    edge's start (a junction counts to the edge before it). The first entry is the road's start.
    Computed once per road and lane.
    """
    starts = sorted({road.edge_starts[e] for e in road.edges if e in road.edge_starts})
    out: list[tuple[float, float]] = []
    for s0 in starts or [0.0]:
        v = road.speed_limit(s0, road_lane)
        if not out or v != out[-1][1]:
            out.append((s0, v))
    return tuple(out)


#: Spacing of the samples of a lane's curve speed [m].
CURVE_SAMPLE_M = 5.0


@functools.lru_cache(maxsize=64)
def curve_speeds(road: Road, road_lane: int, a_lat: float) -> tuple[FloatArray, FloatArray]:
    """The speed at which road lane ``road_lane``'s curvature asks for ``a_lat``, along the road.

    ``sqrt(a_lat / |kappa_lane|)`` with ``kappa_lane = kappa / (1 - kappa d)`` the curvature of
    the lane's centreline at offset ``d`` (:meth:`Road.curvature`, the fitted reference line's),
    every :data:`CURVE_SAMPLE_M` metres; ``inf`` on a straight. Computed once per road, lane and
    ``a_lat``.

    Returns
    -------
    tuple of ndarray
        ``s`` [m] and the speeds [m/s].
    """
    d = road.lane_offsets()[road_lane]
    s = np.arange(0.0, road.length + CURVE_SAMPLE_M, CURVE_SAMPLE_M)
    kappa = np.array([road.curvature(float(x)) for x in s])
    lane = np.abs(kappa / (1.0 - kappa * d))
    with np.errstate(divide="ignore"):
        v = np.where(lane > 1e-9, np.sqrt(a_lat / np.maximum(lane, 1e-300)), np.inf)
    return s, v


def _curve_limits(
    road: Road, fronts: list[tuple[float, int]], a_lat: float, preview: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Each truck's curve speed at its front, and the lower ones ahead (each below the nearer)."""
    n = len(fronts)
    here = np.empty(n)
    rows: list[list[tuple[float, float]]] = []
    for i, (front, lane) in enumerate(fronts):
        s, v = curve_speeds(road, lane, a_lat)
        j = min(max(int(front // CURVE_SAMPLE_M), 0), len(s) - 1)
        here[i] = low = float(v[j])
        row = []
        hi = min(len(s), j + 2 + int(preview // CURVE_SAMPLE_M))
        window = v[j + 1 : hi]
        if window.size and float(window.min()) < low:
            for k in np.flatnonzero(window < np.minimum.accumulate(np.r_[low, window])[:-1]):
                row.append((float(s[j + 1 + k]) - front, float(window[k])))
        rows.append(row)
    m = max((len(r) for r in rows), default=0)
    gap, lim = np.full((n, m), np.inf), np.full((n, m), np.inf)
    for i, row in enumerate(rows):
        for c, (g, speed) in enumerate(row):
            gap[i, c], lim[i, c] = max(g, 0.0), speed
    return here, gap, lim


def speed_limits(
    road: Road,
    platoon: Platoon,
    states: Mapping[str, RoadState],
    trucks: Iterable[str],
    st: LoopState,
    truck_limit: float | None = None,
) -> SpeedLimits:
    """The speed limits of the controlled trucks in ``states`` at this step (arrays over them).

    Per truck: the lane's limit at its front bumper (its nearest road lane's,
    :meth:`Road.speed_limit`), the lower limits of that lane ahead within
    :func:`preview_distance` (each closer than any lower one), its vType's ``maxSpeed``
    (:attr:`LoopState.max_speeds`), and ``truck_limit``, its platoon's ``truck_speed_limit``.
    """
    ids = tuple(vid for vid in trucks if vid in states)
    offsets = road.lane_offsets()
    preview = preview_distance(platoon)
    here = np.empty(len(ids))
    ahead: list[list[tuple[float, float]]] = []
    fronts: list[tuple[float, int]] = []  # each truck's front bumper's s [m] and its road lane
    for i, vid in enumerate(ids):
        me = states[vid]
        front = me.s + cog_to_front(platoon, me.length)
        lane = nearest_lane(me.d, offsets)
        fronts.append((front, lane))
        here[i] = low = road.speed_limit(front, lane)
        row = []
        for s0, v in lane_limits(road, lane):
            if front < s0 <= front + preview and v < low:
                row.append((s0 - front, v))
                low = v
        ahead.append(row)
    k = max((len(r) for r in ahead), default=0)
    gap, lim = np.full((len(ids), k), np.inf), np.full((len(ids), k), np.inf)
    for i, row in enumerate(ahead):
        for j, (g, v) in enumerate(row):
            gap[i, j], lim[i, j] = g, v
    vtype = np.array([st.max_speeds.get(vid, math.inf) for vid in ids], dtype=float)
    truck = truck_limit
    env = platoon.controller.envelope
    if env is None:  # the paper's loops: no curve speed either
        return SpeedLimits(ids, here, gap, lim, vtype, math.inf if truck is None else truck)
    curve, c_gap, c_lim = _curve_limits(road, fronts, env.a_lat_curve, preview)
    return SpeedLimits(ids, here, gap, lim, vtype, math.inf if truck is None else truck,
                       curve, c_gap, c_lim)  # fmt: skip


def decide(
    ctrl: PlatoonController,
    obs: Observation,
    road: Road,
    platoon_lane: int,
    requests: list[fsm.Request],
) -> StepOutput:
    """The controller's step from the observation alone (step 6 of the loop).

    Intruders are the background vehicles between members in the platoon's lane; the lane
    changer (of the manoeuvre in progress, else of the next to start) gets its target lane's
    nearest background vehicles ahead and behind; a truck outside the platoon's lane sees the
    vehicle ahead of it in its lane as an obstacle; each truck's lateral bounds (23) are the
    road's edges where it is; the road's curvature (:meth:`Road.curvature`) is the controller's
    view of the road ahead (``curvature_at``).
    """
    states, others = obs.states, obs.others
    lanes = road.lane_offsets()
    bounds = {
        vid: road_bounds(road, me.width, me.s) for vid, me in states.items() if vid in ctrl.trucks
    }
    intruders = find_intruders(
        [ctrl.leader, *ctrl.state.members], states, others, lanes, platoon_lane
    )
    lead = follow = None
    change = ctrl.next_lane_change(platoon_lane, requests)
    if change is not None and change[0] in states:
        vid, target = change
        if target != nearest_lane(states[vid].d, lanes):
            lead, follow = lane_neighbours(states[vid], others, lanes, target)
    obstacles: dict[str, RoadState] = {}
    behind: dict[str, tuple[float, float]] = {}  # truck -> (gap to meet it at [m], its speed)
    for vid, ahead in obs.leaders.items():
        if ahead is not None and ahead[0] in others:
            if nearest_lane(states[vid].d, lanes) != platoon_lane:
                obstacles[ahead[0]] = o = others[ahead[0]]
                behind[vid] = (ahead[1] - STANDSTILL_GAP, o.v_x)
    limits = obs.speed_limits
    if behind and limits is not None:  # outside the platoon's lane: follow it as ACC would
        gaps = np.array([behind.get(v, (np.inf, np.inf))[0] for v in limits.vehicles])
        speeds = np.array([behind.get(v, (np.inf, np.inf))[1] for v in limits.vehicles])
        limits = replace(limits, vehicle_gap=gaps, vehicle_limit=speeds)
    return ctrl.step(
        obs.t, states, lanes, platoon_lane, target_leader=lead, target_follower=follow,
        intruders=intruders, requests=requests, road_bounds=bounds, obstacles=obstacles,
        k=obs.k, speed_limits=limits, curvature_at=road.curvature,
    )  # fmt: skip


def _leaving(
    ctrl: PlatoonController, obs: Observation, road: Road, edges: AbstractSet[str]
) -> list[tuple[str, str]]:
    """Trucks that cut out, are in their new lane and whose route leaves the road there.

    Returns ``(id, the edge its route takes off the road)``: in its lane (within e_y^s of its
    centreline) the world's driver can follow its route, which the road (``edges``) does not.
    """
    out = []
    lanes, e_y_s = road.lane_offsets(), ctrl.params.outer.e_y_s
    for vid, _, lane in ctrl.state.outsiders:
        here, route, me = obs.edges.get(vid), obs.routes.get(vid, ()), obs.states.get(vid)
        if lane is None or me is None or here is None or here[0] not in route:
            continue  # a cut-in candidate, not driven, or in a junction
        if abs(me.d - lanes[lane]) > e_y_s:
            continue  # not in its lane yet
        off = next((e for e in route[route.index(here[0]) + 1 :] if e not in edges), None)
        if off is not None:
            out.append((vid, off))
    return out


def _reading_state(road: Road, v: VehicleReading, hints: dict[str, float]) -> RoadState:
    """A world reading's road state (the body's middle; no lateral speed or yaw rate read)."""
    x, y, psi = sumo_to_cog(v.x, v.y, v.angle, 0.5 * v.length)
    hint = hints.get(v.id)
    if hint is None and v.edge_id in road.edge_starts and math.isfinite(v.lane_position):
        hint = road.edge_starts[v.edge_id] + v.lane_position - 0.5 * v.length
    pose = road.to_road(x, y, psi, s_hint=hint)
    hints[v.id] = pose.s
    v_x = v.speed * road.speed_scale(v.edge_id, v.lane_index)  # along the road's geometry
    return RoadState(s=pose.s, d=pose.d, psi=pose.psi_rel, v_x=v_x, curvature=pose.curvature,
                     length=v.length, width=v.width)  # fmt: skip


def _lane_width(road: Road) -> float:
    """The road's lane width [m] (its first two lanes' distance; 3.75 m with one lane)."""
    offsets = road.lane_offsets()
    return abs(offsets[1] - offsets[0]) if len(offsets) > 1 else 3.75


def _take_over(
    world: World,
    st: LoopState,
    road: Road,
    plant: TruckPlant,
    platoon: Platoon,
    step: WorldStep,
    vid: str,
) -> None:
    """Take truck ``vid`` over from the world's driver: its plant starts from its pose and speed.

    Its length and width, and its speed limiter (its vType's ``maxSpeed``) are read once, here.
    """
    v = step.vehicles[vid]
    world.take_over(vid)
    st.lengths[vid], st.widths[vid] = v.length, v.width
    st.max_speeds[vid] = world.max_speed(vid)
    _sync_plant(st, road, plant, platoon, step, vid)


def _sync_plant(
    st: LoopState, road: Road, plant: TruckPlant, platoon: Platoon, step: WorldStep, vid: str
) -> None:
    """Set truck ``vid``'s plant to the world's pose and speed (at take-over, or not driven)."""
    v = step.vehicles.get(vid)
    if v is None:
        return
    x, y, psi = sumo_to_cog(v.x, v.y, v.angle, cog_to_front(platoon, v.length))
    speed = v.speed * road.speed_scale(v.edge_id, v.lane_index)  # the ground it covers
    st.plants[vid] = plant.initial_state(x, y, psi, speed)


def _handle_arrivals(
    step: WorldStep, st: LoopState, owner: Mapping[str, LoopPlatoon], rec: Recorder
) -> None:
    """Trucks that the world removed (arrived, teleported): their platoon re-forms, reported."""
    gone = set(step.arrived) | set(step.teleport_starting)
    for vid in sorted(gone):
        if vid in st.plants:
            st.plants.pop(vid)
            st.removed.add(vid)
            run = owner.get(vid)
            if run is not None and run.controller is not None:
                run.controller.remove_truck(vid)
            why = "teleported by SUMO" if vid in step.teleport_starting else "left the simulation"
            rec.event(fsm.Event(step.time, vid, "", "", f"{vid} {why}; the platoon re-forms"),
                      platoon=run.spec.name if run is not None else "")  # fmt: skip
