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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from controllers import decision as fsm
from controllers.coordinator import (
    PlatoonController,
    RoadState,
    StepOutput,
    find_intruders,
    lane_neighbours,
    nearest_lane,
)
from controllers.plant import FaultInjector, TruckPlant
from controllers.speed_limits import APPROACH_MARGIN_S, SpeedLimits
from platoon_cosim.errors import SimulationError
from platoon_cosim.recorder import Recorder
from platoon_cosim.road import Road
from platoon_cosim.scenario import Platoon, Scenario
from platoon_cosim.sumo_adapter import SumoAdapter, sumo_to_cog
from platoon_cosim.world import Observation, VehicleReading, World, WorldStep

FloatArray = NDArray[np.float64]

#: RK4 sub-steps of each truck's plant per step (stiff for the paper's 1800 kg).
PLANT_SUBSTEPS = 4
#: What the loop adds to SUMO's command line: SUMO's warnings about the pushed trucks (implied
#: speeds, "emergency braking" of a plant that brakes harder than a vType's decel) say nothing
#: SUMO could act on, so they are silenced.
SUMO_ARGS = ("--no-warnings", "true")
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
    controller: PlatoonController | None = None
    fired: set[int] = field(default_factory=set)  # manoeuvres already triggered
    removed: set[str] = field(default_factory=set)
    driven: set[str] = field(default_factory=set)  # trucks whose poses this loop pushed last step
    s_hints: dict[str, float] = field(default_factory=dict)  # last s of each vehicle [m]
    # each controlled truck's speed limiter, its vType's maxSpeed, read at its take-over [m/s]
    max_speeds: dict[str, float] = field(default_factory=dict)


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
    road = scenario.road or Road.from_net(scenario.net_file, scenario.routes[scenario.leader])
    stop = end if end is not None else scenario.end
    with SumoAdapter(
        scenario.sumocfg, gui=gui, seed=seed, end=stop, output_dir=out_dir,
        study_outputs=study_outputs, fcd=fcd, action_step_length=action_step_length,
        extra_args=SUMO_ARGS,
        watch=(scenario.leader, *scenario.controlled), detectors=scenario.detectors,
        look_ahead=LOOK_AHEAD_M,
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
    wall0 = time.perf_counter()
    with SumoAdapter(
        scenario.sumocfg, seed=seed, end=stop, output_dir=out_dir, extra_args=SUMO_ARGS,
        study_outputs=study_outputs, fcd=fcd, action_step_length=action_step_length,
        fcd_vehicles=(scenario.leader, *scenario.controlled),
    ) as sumo:  # fmt: skip
        rec.seed = sumo.seed_used
        while True:
            step = sumo.step()
            rec.record_world(step.time, step)
            if scenario.leader in step.vehicles and scenario.leader_profile is not None:
                sumo.set_speed(
                    scenario.leader, scenario.leader_profile.speed(step.time + sumo.step_length)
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
    """Run ``platoon`` in ``world`` until ``end`` (or the world is done); the one step loop.

    Parameters
    ----------
    world
        SUMO (:class:`~platoon_cosim.sumo_adapter.SumoAdapter`, started) or the plant alone
        (:class:`~platoon_cosim.plant_world.PlantWorld`).
    platoon
        The run's platoon, controllers and manoeuvres.
    road
        The road the platoon drives (road coordinates).
    end
        End time [s]; None runs until the world is done.
    progress
        Called with the simulation time after every step.
    plant_substeps
        RK4 sub-steps of each truck's plant per step.
    """
    params = platoon.coordinator_params()
    rec = Recorder(platoon, end)
    st = LoopState()
    controlled = set(platoon.controlled)
    wall0 = time.perf_counter()
    dt = world.step_length
    plant = TruckPlant(platoon.controller.vehicle, dt, plant_substeps)
    faults = FaultInjector(platoon.faults)
    rec.seed = world.seed_used
    road_edges = set(road.edges)
    k = 0
    t = 0.0
    while True:
        t_world0 = time.perf_counter()
        step = world.step()
        rec.add_sumo_time(time.perf_counter() - t_world0)
        t = step.time
        _handle_arrivals(step, st, rec)
        # trucks not driven at the last step: the world moved them in this one, follow it
        for vid in [v for v in st.plants if v not in st.driven]:
            _sync_plant(st, road, plant, platoon, step, vid)
        for vid in sorted(controlled - st.plants.keys() - st.removed):
            v = step.vehicles.get(vid)
            if v is not None and v.edge_id in road_edges and v.lane_position >= v.length:
                world.take_over(vid)  # on the platoon's road: from now on the plant drives it
                st.lengths[vid], st.widths[vid] = v.length, v.width
                st.max_speeds[vid] = world.max_speed(vid)
                _sync_plant(st, road, plant, platoon, step, vid)
                if st.controller is not None and vid not in st.controller.trucks:
                    st.controller.add_truck(vid)
        here = platoon.leader in step.vehicles
        if here and platoon.leader_profile is not None:
            world.set_speed(platoon.leader, platoon.leader_profile.speed(t + dt))
        ready = here and all(m in st.plants or m in st.removed for m in platoon.members)
        if st.controller is None and ready:
            members = [m for m in platoon.members if m in st.plants]
            st.controller = PlatoonController(
                params, platoon.leader, members, list(platoon.candidates)
            )
            for vid in [v for v in st.controller.trucks if v not in st.plants]:
                st.controller.trucks.pop(vid)  # a candidate not on the road yet: added then
        if st.controller is not None and here:
            t_ctrl0 = time.perf_counter()
            obs = observe(step, st, platoon, road, k, dt)
            requests = []
            for i, m in enumerate(platoon.manoeuvres):
                if i not in st.fired and (req := m.trigger.fires(obs, m.request)) is not None:
                    st.fired.add(i)
                    requests.append(req)
            out = decide(st.controller, obs, road, platoon.lane, requests)
            rec.record(t, out, obs.states, st.plants, step)  # the plant states at t
            phase = out.decision.phase.value
            for vid in out.released:  # the supervisor gives it up: the world's driver drives it
                world.release(vid)
                st.plants.pop(vid, None)
                st.removed.add(vid)
            for vid, ramp in _leaving(st.controller, obs, road, road_edges):  # its route goes on
                active = st.controller.state.active
                done = active is not None and active.vehicle == vid  # its cut-out ends here
                out.commands.pop(vid, None)
                st.controller.remove_truck(vid)
                world.release(vid)
                st.plants.pop(vid, None)
                st.removed.add(vid)
                to = fsm.Phase.VEHICLE_FOLLOWING.value if done else phase
                why = "cut-out complete: " if done else ""
                rec.event(fsm.Event(t, vid, phase, to, f"{why}{vid} in its lane for its route's "
                                    f"{ramp}: the world's driver takes it there"))  # fmt: skip
            for vid, cmd in out.commands.items():
                x0, u, new = faults.apply(vid, t, st.plants[vid], (cmd.F_x, cmd.delta_f))
                for f in new:
                    rec.event(fsm.Event(t, vid, phase, phase,
                                        f"injected: {vid} {f.describe()}"))  # fmt: skip
                st.plants[vid] = nx = plant.step(x0, u)
                if not np.all(np.isfinite(nx)):  # the supervisor hands it back next step
                    continue
                world.push_pose(
                    vid, nx[0], nx[1], nx[2], nx[3], cog_to_front(platoon, st.lengths[vid])
                )
            rec.add_control_time(time.perf_counter() - t_ctrl0)
            st.driven = {v for v in out.commands if v in st.plants}
        else:
            rec.record_world(t, step)
            st.driven = set()
        if progress is not None:
            progress(t)
        k += 1
        if end is not None and t >= end - 1e-9:
            break
        if step.finished:
            break
    for i, m in enumerate(platoon.manoeuvres):  # never silent: a request that never came
        if i not in st.fired:
            req = m.request
            why = (f"trigger: manoeuvre[{i}] ({req.kind.value} of {req.vehicle}) "
                   f"{m.trigger.describe()} never fired; the run ended at {t:g} s")  # fmt: skip
            rec.event(fsm.Event(t, req.vehicle, "", "", why))
    rec.finish(time.perf_counter() - wall0)
    return rec


def observe(
    step: WorldStep, st: LoopState, platoon: Platoon, road: Road, k: int, dt: float
) -> Observation:
    """The step's observation in road coordinates (step 4 of the loop).

    ``states`` has the leader (from the world's reading) and every truck the controller drives
    (from its plant); ``others`` every other vehicle within :data:`LOOK_AHEAD_M` of the platoon's
    ends, in any lane; ``speed_limits`` the driven trucks' (:func:`speed_limits`).
    """
    ctrl = st.controller
    assert ctrl is not None
    hints = st.s_hints
    head = step.vehicles[platoon.leader]
    states: dict[str, RoadState] = {platoon.leader: _reading_state(road, head, hints)}
    for vid, p in st.plants.items():
        if vid in ctrl.trucks:
            pose = road.to_road(p[0], p[1], p[2], s_hint=hints.get(vid))
            hints[vid] = pose.s
            states[vid] = RoadState(
                s=pose.s, d=pose.d, psi=pose.psi_rel, v_x=p[3], v_y=p[4], gamma=p[5],
                curvature=pose.curvature, length=st.lengths[vid], width=st.widths[vid],
                actuators=(float(p[6]), float(p[7])),
            )  # fmt: skip
    # the platoon's extent as a circle around the leader: the vehicles outside are far
    reach = (
        LOOK_AHEAD_M
        + sum(st.lengths.values())
        + len(st.plants) * 2.0 * platoon.spacing.desired_distance(40.0)
    )
    hx, hy = head.x, head.y
    others = {
        vid: _reading_state(road, v, hints)
        for vid, v in step.vehicles.items()
        if vid not in states
        and vid not in st.plants
        and v.on_road
        and math.hypot(v.x - hx, v.y - hy) < reach
    }
    for vid in [v for v in hints if v not in states and v not in others]:
        del hints[vid]
    platoon_ids = (platoon.leader, *ctrl.trucks)
    limits = speed_limits(road, platoon, states, ctrl.trucks, st)
    return Observation(
        t=step.time, k=k, dt=dt, leader=platoon.leader, members=ctrl.state.members,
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
) -> SpeedLimits:
    """The speed limits of the controlled trucks in ``states`` at this step (arrays over them).

    Per truck: the lane's limit at its front bumper (its nearest road lane's,
    :meth:`Road.speed_limit`), the lower limits of that lane ahead within
    :func:`preview_distance` (each closer than any lower one), its vType's ``maxSpeed``
    (:attr:`LoopState.max_speeds`), and ``[platoon] truck_speed_limit``.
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
    truck = platoon.truck_speed_limit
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
    for vid, ahead in obs.leaders.items():
        if ahead is not None and ahead[0] in others:
            if nearest_lane(states[vid].d, lanes) != platoon_lane:
                obstacles[ahead[0]] = others[ahead[0]]
    return ctrl.step(
        obs.t, states, lanes, platoon_lane, target_leader=lead, target_follower=follow,
        intruders=intruders, requests=requests, road_bounds=bounds, obstacles=obstacles,
        k=obs.k, speed_limits=obs.speed_limits, curvature_at=road.curvature,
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


def _handle_arrivals(step: WorldStep, st: LoopState, rec: Recorder) -> None:
    """Trucks that the world removed (arrived, teleported): the platoon re-forms, reported."""
    gone = set(step.arrived) | set(step.teleport_starting)
    for vid in sorted(gone):
        if vid in st.plants:
            st.plants.pop(vid)
            st.removed.add(vid)
            if st.controller is not None:
                st.controller.remove_truck(vid)
            why = "teleported by SUMO" if vid in step.teleport_starting else "left the simulation"
            rec.event(fsm.Event(step.time, vid, "", "", f"{vid} {why}; the platoon re-forms"))
