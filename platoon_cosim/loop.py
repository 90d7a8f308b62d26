"""The step loop of Algorithm 1 inside SUMO: read, decide, control, integrate, push, record.

Each SUMO step (tau2):

1. read SUMO (one batch, :class:`~platoon_cosim.sumo_adapter.SumoAdapter.step`): departures,
   arrivals, teleports, every vehicle's pose, collisions;
2. take over controlled trucks that just departed (their plant starts from SUMO's pose and
   speed); hand a removed truck's slot back to the platoon (it closes up) and report it;
3. drive the leader V_0 by SUMO (a human driver), on ``leader.speed_profile`` if given;
4. build the observation in road coordinates (``platoon_cosim.road``): the trucks' plant states,
   the leader, background vehicles between members (intruders) and the lane changer's
   target-lane neighbours (SUMO's leaders and followers there); fire the manoeuvre triggers;
5. decision layer, the supervisor, outer DMPC every tau1, inner NMPC every tau2
   (:class:`controllers.coordinator.PlatoonController`); a truck the supervisor hands back
   (a fault it could not contain) goes back to SUMO's driver and becomes background traffic;
6. integrate each truck's plant over tau2 with its command and the scenario's injected faults
   (``[[fault]]``, :class:`controllers.plant.FaultInjector`); push the poses back into SUMO;
7. record.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers import decision as fsm
from controllers.coordinator import (
    CoordinatorParams,
    PlatoonController,
    RoadState,
    find_intruders,
    nearest_lane,
)
from controllers.plant import FaultInjector, TruckPlant
from platoon_cosim.errors import SimulationError
from platoon_cosim.recorder import Recorder
from platoon_cosim.road import Road
from platoon_cosim.scenario import Scenario
from platoon_cosim.sumo_adapter import SumoAdapter, SumoStep, SumoVehicle, sumo_to_cog

FloatArray = NDArray[np.float64]

#: RK4 sub-steps of each truck's plant per SUMO step (stiff for the paper's 1800 kg).
PLANT_SUBSTEPS = 4
#: What the loop adds to SUMO's command line: SUMO's warnings about the pushed trucks (implied
#: speeds, "emergency braking" of a plant that brakes harder than a vType's decel) say nothing
#: SUMO could act on, so they are silenced.
SUMO_ARGS = ("--no-warnings", "true")
#: How far ahead a controlled truck outside the platoon's lane looks for a vehicle in its lane [m].
OBSTACLE_RANGE_M = 150.0


@dataclass
class LoopState:
    """What the loop keeps between SUMO steps."""

    # [x, y, psi, v_x, v_y, gamma, F_x_applied, delta_f_applied] (controllers.plant)
    plants: dict[str, FloatArray] = field(default_factory=dict)
    lengths: dict[str, float] = field(default_factory=dict)
    widths: dict[str, float] = field(default_factory=dict)
    controller: PlatoonController | None = None
    fired: set[int] = field(default_factory=set)  # manoeuvres already triggered
    road_bounds: list[tuple[float, float]] | None = None  # (23) per lane, from the network
    removed: set[str] = field(default_factory=set)
    driven: set[str] = field(default_factory=set)  # trucks whose poses this loop pushed last step
    # SUMO's leader of each controlled truck in its lane at this step: (id, bumper gap [m])
    leaders: dict[str, tuple[str, float] | None] = field(default_factory=dict)


def road_bounds(road: Road, width: float) -> list[tuple[float, float]]:
    """``(e_y_min, e_y_max)`` per lane keeping a truck of ``width`` inside the road (23).

    With ``e_y = d_line - d`` and the road's edges at ``d_right < d_left``, the truck's centre
    must stay within ``[d_right + w/2, d_left - w/2]``.
    """
    right, left = road.boundaries()
    half = 0.5 * width
    return [(d - (left - half), d - (right + half)) for d in road.lane_offsets()]


def cog_to_front(scenario: Scenario, length: float) -> float:
    """Distance from a truck's centre of gravity to its front bumper [m]."""
    return scenario.truck.cog_to_front if scenario.truck.cog_to_front is not None else 0.5 * length


def run_loop(
    scenario: Scenario,
    out_dir: Path,
    *,
    end: float | None = None,
    seed: int | None = None,
    gui: bool = False,
    progress: Callable[[float], None] | None = None,
) -> Recorder:
    """Run the co-simulation of ``scenario`` and record it (the caller writes the outputs).

    Parameters
    ----------
    scenario
        A validated scenario.
    out_dir
        Folder for SUMO's own outputs (fcd, tripinfo, summary).
    end
        End time [s] (overrides the scenario's).
    seed
        SUMO's random seed.
    gui
        Run ``sumo-gui`` through traci instead of headless libsumo.
    progress
        Called with the simulation time after every step.
    """
    c = scenario.controller
    params = CoordinatorParams(
        vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop, spacing=scenario.spacing,
        safety=scenario.safety, topology=scenario.topology, envelope=c.envelope,
        supervisor=c.supervisor,
    )  # fmt: skip
    road = Road.from_net(scenario.net_file, scenario.routes[scenario.leader])
    lanes = road.lane_offsets()
    stop = end if end is not None else scenario.end
    rec = Recorder(scenario, stop)
    st = LoopState()
    controlled = set(scenario.controlled)
    wall0 = time.perf_counter()
    with SumoAdapter(
        scenario.sumocfg, gui=gui, seed=seed, end=stop, output_dir=out_dir,
        extra_args=SUMO_ARGS,
    ) as sumo:  # fmt: skip
        if abs(sumo.step_length - scenario.step_length) > 1e-9:
            raise SimulationError(
                f"SUMO runs with step length {sumo.step_length} s, the scenario says "
                f"{scenario.step_length} s"
            )
        dt = sumo.step_length
        plant = TruckPlant(c.vehicle, dt, PLANT_SUBSTEPS)
        faults = FaultInjector(scenario.faults)
        rec.seed = sumo.seed_used
        while True:
            t_sumo0 = time.perf_counter()
            step = sumo.step()
            rec.add_sumo_time(time.perf_counter() - t_sumo0)
            t = step.time
            _handle_arrivals(step, st, rec, scenario)
            # trucks not driven at the last step: SUMO moved them in this one, follow SUMO
            for vid in [v for v in st.plants if v not in st.driven]:
                _sync_plant(st, plant, scenario, step, vid)
            for vid in step.departed:
                if vid in controlled and vid in step.vehicles:
                    sumo.take_over(vid)
                    st.lengths[vid] = step.vehicles[vid].length
                    st.widths[vid] = step.vehicles[vid].width
                    st.road_bounds = road_bounds(road, max(st.widths.values()))
                    _sync_plant(st, plant, scenario, step, vid)
                    if st.controller is not None and vid not in st.controller.trucks:
                        st.controller.add_truck(vid)
            if scenario.leader in step.vehicles and scenario.leader_profile is not None:
                sumo.set_speed(scenario.leader, scenario.leader_profile.speed(t + dt))
            ready = scenario.leader in step.vehicles and all(
                m in st.plants or m in st.removed for m in scenario.members
            )
            if st.controller is None and ready:
                members = [m for m in scenario.members if m in st.plants]
                st.controller = PlatoonController(
                    params, scenario.leader, members, list(scenario.candidates)
                )
                for vid in list(st.controller.trucks):
                    if vid not in st.plants:
                        st.controller.trucks.pop(vid)
            if st.controller is not None and scenario.leader in step.vehicles:
                t_ctrl0 = time.perf_counter()
                out, states = _control_step(scenario, st, step, road, lanes, sumo, t)
                rec.record(t, out, states, st.plants, step, st.leaders)  # the plant states at t
                phase = out.decision.phase.value
                for vid in out.released:  # the supervisor gives it up: SUMO drives it
                    sumo.release(vid)
                    st.plants.pop(vid, None)
                    st.removed.add(vid)
                for vid, cmd in out.commands.items():
                    x0, u, new = faults.apply(vid, t, st.plants[vid], (cmd.F_x, cmd.delta_f))
                    for f in new:
                        rec.event(fsm.Event(t, vid, phase, phase,
                                            f"injected: {vid} {f.describe()}"))  # fmt: skip
                    st.plants[vid] = nx = plant.step(x0, u)
                    if not np.all(np.isfinite(nx)):  # the supervisor hands it back next step
                        continue
                    sumo.push_pose(
                        vid, nx[0], nx[1], nx[2], nx[3], cog_to_front(scenario, st.lengths[vid])
                    )
                rec.add_control_time(time.perf_counter() - t_ctrl0)
                st.driven = {v for v in out.commands if v in st.plants}
            else:
                rec.record_sumo(t, step)
                st.driven = set()
            if progress is not None:
                progress(t)
            if stop is not None and t >= stop - 1e-9:
                break
            if step.finished:
                break
    for i, m in enumerate(scenario.manoeuvres):  # never silent: a request that never came
        if i not in st.fired:
            req = m.request
            why = (f"trigger: manoeuvre[{i}] ({req.kind.value} of {req.vehicle}) "
                   f"{m.trigger.describe()} never fired; the run ended at {t:g} s")  # fmt: skip
            rec.event(fsm.Event(t, req.vehicle, "", "", why))
    rec.finish(time.perf_counter() - wall0)
    return rec


def _sync_plant(
    st: LoopState, plant: TruckPlant, scenario: Scenario, step: SumoStep, vid: str
) -> None:
    """Set truck ``vid``'s plant to SUMO's pose and speed (at departure, or while not driven)."""
    v = step.vehicles.get(vid)
    if v is None:
        return
    x, y, psi = sumo_to_cog(v.x, v.y, v.angle, cog_to_front(scenario, v.length))
    st.plants[vid] = plant.initial_state(x, y, psi, v.speed)


def _handle_arrivals(step: SumoStep, st: LoopState, rec: Recorder, scenario: Scenario) -> None:
    """Trucks that SUMO removed (arrived, teleported): the platoon re-forms, reported."""
    gone = set(step.arrived) | set(step.teleport_starting)
    for vid in gone:
        if vid in st.plants:
            st.plants.pop(vid)
            st.removed.add(vid)
            if st.controller is not None:
                st.controller.remove_truck(vid)
            why = "teleported by SUMO" if vid in step.teleport_starting else "left the simulation"
            rec.event(fsm.Event(step.time, vid, "", "", f"{vid} {why}; the platoon re-forms"))


def _road_state(
    road: Road,
    x: float,
    y: float,
    psi: float,
    v_x: float,
    v_y: float,
    gamma: float,
    length: float,
    width: float,
    actuators: tuple[float, float] | None = None,
) -> RoadState:
    """A vehicle's road state; ``actuators``: what a controlled truck's ECUs report [N, rad]."""
    pose = road.to_road(x, y, psi)
    return RoadState(s=pose.s, d=pose.d, psi=pose.psi_rel, v_x=v_x, v_y=v_y, gamma=gamma,
                     curvature=pose.curvature, length=length, width=width,
                     actuators=actuators)  # fmt: skip


def _sumo_road_state(road: Road, v: SumoVehicle, scenario: Scenario) -> RoadState:
    x, y, psi = sumo_to_cog(v.x, v.y, v.angle, 0.5 * v.length)
    return _road_state(road, x, y, psi, v.speed, 0.0, 0.0, v.length, v.width)


def _control_step(
    scenario: Scenario,
    st: LoopState,
    step: SumoStep,
    road: Road,
    lanes: list[float],
    sumo: SumoAdapter,
    t: float,
) -> tuple[Any, dict[str, RoadState]]:
    ctrl = st.controller
    assert ctrl is not None
    states: dict[str, RoadState] = {
        scenario.leader: _sumo_road_state(road, step.vehicles[scenario.leader], scenario)
    }
    for vid, p in st.plants.items():
        if vid in ctrl.trucks:
            states[vid] = _road_state(road, p[0], p[1], p[2], p[3], p[4], p[5], st.lengths[vid],
                                      st.widths[vid], (float(p[6]), float(p[7])))  # fmt: skip
    # background vehicles in the platoon's lane between members: intruders. Only those that SUMO
    # puts on the platoon's lane near the platoon are converted to road coordinates.
    head = step.vehicles[scenario.leader]
    reach = (
        50.0
        + sum(st.lengths.values())
        + len(st.plants) * 2.0 * scenario.spacing.desired_distance(40.0)
    )
    lane, hx, hy = scenario.lane, head.x, head.y
    others = {
        vid: _sumo_road_state(road, v, scenario)
        for vid, v in step.vehicles.items()
        if v.lane_index == lane  # the cheap test first: most vehicles fail it
        and math.hypot(v.x - hx, v.y - hy) < reach
        and vid not in states
        and vid not in st.plants
    }
    intruders = find_intruders(
        [ctrl.leader, *ctrl.state.members], states, others, lanes, scenario.lane
    )
    # manoeuvre triggers
    requests = []
    for i, m in enumerate(scenario.manoeuvres):
        if i not in st.fired and m.trigger.due(t, scenario.step_length):
            st.fired.add(i)
            requests.append(m.request)
    lead, follow = _target_neighbours(scenario, ctrl, states, lanes, sumo, requests)
    # SUMO's leader of each controlled truck in its own lane (sublane-aware), for the recorded
    # gaps; outside the platoon's lane it is an obstacle for collision avoidance
    st.leaders = {}
    obstacles = {}
    for vid in ctrl.trucks:
        if vid not in states:
            continue
        st.leaders[vid] = ahead = sumo.leader(vid, OBSTACLE_RANGE_M)
        if step.vehicles[vid].lane_index != lane:
            if ahead is not None and ahead[0] not in states and ahead[0] in step.vehicles:
                obstacles[ahead[0]] = _sumo_road_state(road, step.vehicles[ahead[0]], scenario)
    out = ctrl.step(
        t, states, lanes, scenario.lane, target_leader=lead, target_follower=follow,
        intruders=intruders, requests=requests, road_bounds=st.road_bounds, obstacles=obstacles,
    )  # fmt: skip
    return out, states


def _target_neighbours(
    scenario: Scenario,
    ctrl: PlatoonController,
    states: dict[str, RoadState],
    lanes: list[float],
    sumo: SumoAdapter,
    due: list[fsm.Request],
) -> tuple[fsm.Neighbour | None, fsm.Neighbour | None]:
    """SUMO's leader and follower in the lane changer's target lane (background traffic only)."""
    change = ctrl.next_lane_change(scenario.lane, due)
    if change is None or change[0] not in states:
        return None, None
    vid, target = change
    current = nearest_lane(states[vid].d, lanes)
    if target == current:
        return None, None
    lead, follow = sumo.lane_neighbours(vid, left=target > current)
    platoon = {ctrl.leader, *ctrl.trucks}
    lead = lead if lead is not None and lead.id not in platoon else None
    follow = follow if follow is not None and follow.id not in platoon else None
    return lead, follow
