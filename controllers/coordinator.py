"""Algorithm 1 for a whole platoon, in road coordinates: decide, then run each truck's loops.

:class:`PlatoonController` is what a platoon's trucks run together at each inner step
(Algorithm 1, steps 2-7): it builds the decision layer's observation from the trucks' states in
road (Frenet) coordinates, steps the FSM (``controllers.decision``), turns each truck's
assignment into its error state (14), (11)-(13) and state set X_i(k), and steps its
:class:`~controllers.hierarchical.TruckController`. The world around it (SUMO or the plant
alone, through ``platoon_cosim.loop``) supplies the states and applies the commands. It knows no
simulator.

Road coordinates: ``s`` along the road's reference line, ``d`` to the left of it, ``psi`` the
heading relative to the road's tangent; lane ``j`` has its centreline at ``d = lane_offsets[j]``.
"""

from __future__ import annotations

import bisect
import itertools
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from controllers import decision as fsm
from controllers.dmpc import Dmpc, OuterStatus
from controllers.envelope import STOP_JERK_SHARE, EnvelopeParams, outer_params
from controllers.hierarchical import TruckCommand, TruckController, TruckMeasurement
from controllers.kinematics import OuterLoopParams, Spacing
from controllers.nmpc import InnerLoopParams, InnerStatus, Nmpc
from controllers.qp import DEFAULT_BACKEND
from controllers.speed_limits import SpeedLimits, TruckLimit, binding_limits, limit_text
from controllers.supervisor import FaultMonitor, FaultParams, TruckReading
from controllers.terminal import gamma_h, terminal_ingredients
from controllers.topology import TopologyParams, neighbour_trajectories, neighbours
from controllers.vehicle import VehicleParams, sideslip_delay, steady_sideslip

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RoadState:
    """A vehicle in road coordinates (centre of gravity)."""

    s: float  # along the reference line [m]
    d: float  # lateral offset, left positive [m]
    psi: float  # heading relative to the road's tangent [rad]
    v_x: float  # longitudinal speed [m/s]
    v_y: float = 0.0  # lateral speed [m/s]
    gamma: float = 0.0  # yaw rate [rad/s]
    curvature: float = 0.0  # 1/R of the road at s [1/m] (left turn positive)
    length: float = 12.0  # [m]
    width: float = 2.55  # [m]
    # what a controlled truck's ECUs report its actuators deliver [F_x [N], delta_f [rad]]
    actuators: tuple[float, float] | None = None


@dataclass(frozen=True)
class CoordinatorParams:
    """Parameters shared by the trucks of one platoon."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    outer: OuterLoopParams = field(default_factory=OuterLoopParams)
    inner: InnerLoopParams = field(default_factory=InnerLoopParams)
    spacing: Spacing = field(default_factory=Spacing)
    safety: fsm.SafetyParams = field(default_factory=fsm.SafetyParams)
    topology: TopologyParams = field(default_factory=TopologyParams)
    backend: str = DEFAULT_BACKEND
    # the physical envelope (controllers.envelope); None = the paper's sets alone
    envelope: EnvelopeParams | None = None
    # fault detection and the minimal-risk manoeuvre (controllers.supervisor); None = none
    supervisor: FaultParams | None = None
    # peak relative speed of a member forming its gap after its take-over (a rear join's
    # catch-up, [formation] catch_up_margin) [m/s]
    formation_speed: float = 2.0  # FORMATION_SPEED

    def __post_init__(self) -> None:
        self.topology.check(self.outer.Q)  # Remark 6: Q_i >= sum of F_i
        if self.envelope is not None:
            self.envelope.check_vehicle(self.vehicle)

    @property
    def outer_sets(self) -> OuterLoopParams:
        """The outer loop's parameters with the envelope's sets (26), (27), if any."""
        if self.envelope is None:
            return self.outer
        return outer_params(self.outer, self.envelope, self.vehicle.v_x_max)


@dataclass(frozen=True)
class StepOutput:
    """What one step of the platoon controller produced."""

    decision: fsm.Decision
    commands: dict[str, TruckCommand]  # by truck id
    errors: dict[str, FloatArray]  # error state x_i(k) each truck's outer loop saw
    # trucks handed back to the simulator's driver at this step (a fault they could not contain)
    released: tuple[str, ...] = ()
    # trucks that are not plain followers in the string at this step: outside it (candidates,
    # trucks that cut out, faults) or the sources of a disturbance (a gap opened or closed, a
    # formation, a new assignment not yet settled, a lane change, collision avoidance)
    manoeuvring: frozenset[str] = frozenset()


@dataclass(slots=True)
class _Formation:
    """A member forming its gap after its take-over (``PlatoonController._formation_offset``)."""

    predecessor: str
    offset: float  # its spacing error at take-over [m]
    duration: float  # of its ramp [s]
    start: float | None = None  # when its ramp began [s]; None while the member behind forms
    rate: float = 0.0  # d e_x / dt at take-over [m/s]: the ramp starts with it


@dataclass(frozen=True, slots=True)
class Fault:
    """A truck's fault, as the supervisor detected it."""

    t: float  # [s]
    reason: str
    lane: int  # the lane its minimal-risk manoeuvre keeps
    stop: tuple[float, float]  # its minimal-risk stop: (deceleration [m/s^2], jerk [m/s^3])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def nearest_lane(d: float, lane_offsets: Sequence[float]) -> int:
    """Index of the lane whose centreline is nearest to the lateral offset ``d``."""
    return int(np.argmin([abs(d - o) for o in lane_offsets]))


class PlatoonController:
    """The decision layer and the two loops of every controlled truck of one platoon.

    Parameters
    ----------
    params
        Shared parameters.
    leader
        Id of the human-driven leader V_0.
    members
        Controlled members, front to back.
    candidates
        ``(truck, behind)`` for controlled trucks outside the platoon that may cut in.
    """

    def __init__(
        self,
        params: CoordinatorParams,
        leader: str,
        members: Sequence[str],
        candidates: Sequence[tuple[str, str]] = (),
    ) -> None:
        self.params = params
        self.leader = leader
        self.state = fsm.initial_state(tuple(members), tuple(candidates))
        veh, inner = params.vehicle, params.inner
        self._outer = params.outer_sets
        self._terminal = terminal_ingredients(self._outer, (veh.v_x_min, veh.v_x_max))
        self._gamma_h = gamma_h(inner, veh)
        self.trucks: dict[str, TruckController] = {}
        for vid in [*members, *(c for c, _ in candidates)]:
            self.add_truck(vid)
        self._last: dict[str, fsm.Assignment] = {}
        # e_x^max raised by the gap a truck closes after its predecessor changed (ratchets down)
        self._closing: dict[str, float] = {}
        # e_x^min lowered by the gap a candidate opens after its slot moved back (ratchets up)
        self._opening: dict[str, float] = {}
        self._episodes: dict[tuple[str, str], float] = {}  # (truck, limit) -> last seen [s]
        # a vehicle ahead of a truck -> (t [s], speed [m/s], filtered deceleration [m/s^2])
        self._speeds: dict[str, tuple[float, float, float]] = {}
        self.faults: dict[str, Fault] = {}  # trucks in their minimal-risk manoeuvre
        self._monitor = (
            FaultMonitor(veh, params.supervisor, inner.tau2) if params.supervisor else None
        )
        self._failed: dict[str, bool] = {}  # the last solve of each truck fell back
        self._formed: set[str] = set()  # trucks driven at least once (a formation considered)
        self._forming: dict[str, _Formation] = {}  # members still forming after their take-over
        # trucks whose assignment changed -> since when within e_x^s [s] (None: not yet)
        self._settling: dict[str, float | None] = {}
        # each truck's last steady heading: (t [s], desired lane, heading [rad]), for its rate
        self._steady: dict[str, tuple[float, int, float]] = {}
        self._sideslips: dict[tuple[float, float], float] = {}  # (v_x, kappa) -> v_y, this step
        self._road_curvature: Callable[[float], float] | None = None  # step's curvature_at
        self._delays: dict[tuple[float, float], float] = {}  # (v_x, kappa) -> delay, this step

    def add_truck(self, vid: str) -> None:
        """Create the controllers of truck ``vid``."""
        p = self.params
        top = p.topology
        self.trucks[vid] = TruckController(
            Dmpc(
                self._outer,
                self._terminal,
                backend=p.backend,
                neighbour_weight=top.F if top.n_neighbours else None,
                n_neighbours=top.n_neighbours,
                jerk_step=None if p.envelope is None else p.envelope.jerk_max * p.outer.tau1**2,
                sideslip=p.envelope is not None,
            ),
            Nmpc(p.vehicle, p.inner, self._gamma_h),
            p.outer.tau1,
            p.inner.tau2,
            envelope=p.envelope,
            outer_limits=p.outer,
        )

    def remove_truck(self, vid: str) -> None:
        """Forget truck ``vid`` (it left the simulation, or was handed back).

        The platoon closes up behind it, a candidate whose slot was behind it takes the vehicle
        ahead of it, and the manoeuvres it is part of end.
        """
        self.trucks.pop(vid, None)
        self.faults.pop(vid, None)
        self._failed.pop(vid, None)
        self._forming.pop(vid, None)
        self._settling.pop(vid, None)
        self._steady.pop(vid, None)
        if self._monitor is not None:
            self._monitor.forget(vid)
        self._move_slots(vid)
        st = self.state
        members = tuple(m for m in st.members if m != vid)
        outsiders = tuple(o for o in st.outsiders if o[0] != vid)
        queue = tuple(r for r in st.queue if vid not in (r.vehicle, r.behind))
        self.state = replace(st, members=members, outsiders=outsiders, queue=queue)
        if st.active is not None and vid in (st.active.vehicle, st.active.behind):
            # the manoeuvre it was part of ends with it: vehicle-following, nothing in progress
            self.state = replace(self.state, phase=fsm.Phase.VEHICLE_FOLLOWING, active=None,
                                 left=False, started=None, lc_started=None, origin=None,
                                 slot=None)  # fmt: skip

    def hand_over(self) -> str:
        """The first member becomes the leader (the old one leaves); returns its id.

        The manoeuvres in progress or queued go on: a slot or request behind the old leader is
        behind the new one. The new leader's own controllers go (the world's driver drives it).
        Not while the first member has a manoeuvre of its own in progress (the caller waits).
        """
        st = self.state
        first = st.members[0]
        old = self.leader
        for table in (self.trucks, self.faults, self._failed, self._forming, self._settling,
                      self._steady):  # fmt: skip
            table.pop(first, None)
        if self._monitor is not None:
            self._monitor.forget(first)

        def behind(x: str | None) -> str | None:
            return first if x in (old, first) else x

        outsiders = tuple((o[0], behind(o[1]) or first, o[2]) for o in st.outsiders)
        queue = tuple(replace(r, behind=behind(r.behind)) if r.behind else r for r in st.queue)
        active = st.active
        if active is not None and active.behind:
            active = replace(active, behind=behind(active.behind))
        self.state = replace(st, members=st.members[1:], outsiders=outsiders, queue=queue,
                             active=active)  # fmt: skip
        self.leader = first
        return first

    def join_rear(self, vid: str, *, formed: bool = False) -> None:
        """Truck ``vid``, just taken over behind the last member, becomes the platoon's last.

        A rear join of the formation layer (``controllers.formation``). Its first drive starts
        its formation (:meth:`_start_formations`): it closes its gap along a smooth ramp, at
        most ``formation_speed`` faster than its predecessor. ``formed``: it is in its place
        already (a member of a platoon that merges, behind its own predecessor), no formation.
        """
        if vid not in self.trucks:
            self.add_truck(vid)
        if formed:
            self._formed.add(vid)
        st = self.state
        if vid not in st.members:
            self.state = replace(st, members=(*st.members, vid))

    def add_candidate(self, vid: str, behind: str) -> None:
        """Truck ``vid``, just taken over in a lane next to the platoon's, is a cut-in candidate.

        Its slot is behind ``behind`` (the leader or a member); a cut-in request follows. The
        formation layer's cut-in join (``controllers.formation``).
        """
        if vid not in self.trucks:
            self.add_truck(vid)
        st = self.state
        if vid not in st.members and all(o[0] != vid for o in st.outsiders):
            self.state = replace(st, outsiders=(*st.outsiders, (vid, behind, None)))

    def forming(self, vid: str) -> bool:
        """Whether member ``vid`` is still forming its gap after its take-over."""
        return vid in self._forming or vid not in self._formed

    def _move_slots(self, vid: str) -> None:
        """A candidate whose slot is behind member ``vid`` takes the vehicle ahead of ``vid``."""
        st = self.state
        if vid not in st.members:
            return
        ahead = (self.leader, *st.members)[st.members.index(vid)]
        outsiders = tuple((o[0], ahead, o[2]) if o[1] == vid else o for o in st.outsiders)
        self.state = replace(st, outsiders=outsiders)

    def next_lane_change(
        self, platoon_lane: int, due: Sequence[fsm.Request] = ()
    ) -> tuple[str, int] | None:
        """``(truck, target lane)`` of the manoeuvre in progress, else of the next to start.

        The world uses it to look up that truck's target-lane neighbours for the gating.
        """
        st = self.state
        upcoming = [*([st.active] if st.active else []), *st.queue, *due]
        if not upcoming:
            return None
        req = upcoming[0]
        target = platoon_lane if req.kind is fsm.Kind.CUT_IN else req.target_lane
        return (req.vehicle, platoon_lane if target is None else target)

    # ------------------------------------------------------------------------------------------
    def error_state(
        self,
        vid: str,
        a: fsm.Assignment,
        states: Mapping[str, RoadState],
        lane_offsets: Sequence[float],
    ) -> FloatArray:
        """``[e_x, e_y, e_psi]`` of truck ``vid`` under assignment ``a`` (14), (11), (12b)."""
        me, pred = states[vid], states[a.predecessor]
        d_des = self.params.spacing.desired_distance(me.v_x, a.positions_apart)
        kappa = self._slip_curvature(me, lane_offsets[a.lane])
        return np.array(
            [
                pred.s - me.s - d_des,  # (14), centres of gravity
                lane_offsets[a.lane] - me.d,  # e_y = centreline - vehicle (DESIGN.md §6)
                # psi relative to the road: psi_des = 0, or the heading of the steady turn
                _wrap(self._steady_heading(me, kappa) - me.psi),
            ]
        )

    def _curvature(self, me: RoadState, lane_offset: float) -> float:
        """Curvature [1/m] of the desired centreline at ``me``, the ``1 / R`` of (13b).

        With the envelope, the centreline's own: ``kappa / (1 - kappa d)`` for the centreline at
        the offset ``d`` [m] from the reference line (``me.curvature``'s, lane 0): on a 600 m
        left curve the lane to the left of lane 0 turns on 596 m, and with the reference line's
        curvature a truck there is asked for a yaw rate 0.6 % short of its lane's, which the
        outer loop (no integral action) holds with a lateral bias (3 cm at 33 m/s). Without
        the envelope the reference line's, the paper's road radius R.
        """
        return self._centreline(me.curvature, lane_offset)

    def _centreline(self, k: float, lane_offset: float) -> float:
        """The reference line's curvature ``k`` [1/m] as the centreline's at ``lane_offset``."""
        if self.params.envelope is None or k == 0.0:
            return k
        return k / (1.0 - k * lane_offset)

    def _slip_curvature(self, me: RoadState, lane_offset: float) -> float:
        """Curvature [1/m] of the desired centreline whose steady turn's sideslip ``me`` can have.

        With the envelope and the road's curvature along it (``step``'s ``curvature_at``), the
        centreline's curvature :func:`~controllers.vehicle.sideslip_delay` behind the truck:
        a truck that keeps to its path slips sideways as the steady turn of that curvature does,
        not yet as the steady turn where it is. The sideslip ``v_y_steady`` and the heading of
        the turn (:meth:`_steady_heading`, e_psi (12b)) are those of this curvature, the yaw
        rate (13b) that of the curvature where the truck is. Otherwise, and on a road of
        constant curvature, the curvature where the truck is (:meth:`_curvature`).
        """
        kappa = self._curvature(me, lane_offset)
        road = self._road_curvature
        if road is None or self.params.envelope is None:
            return kappa
        delay = self._sideslip_delay(me, kappa)
        if delay == 0.0:
            return kappa
        return self._centreline(road(me.s - _s_rate(me) * delay), lane_offset)

    def _sideslip_delay(self, me: RoadState, curvature: float) -> float:
        """The sideslip's delay [s] at ``me``'s speed in a turn of ``curvature`` [1/m].

        :func:`~controllers.vehicle.sideslip_delay`, once per speed and curvature and step.
        """
        key = (me.v_x, curvature)
        delay = self._delays.get(key)
        if delay is None:
            delay = self._delays[key] = sideslip_delay(
                self.params.vehicle, me.v_x, me.v_x * curvature
            )
        return delay

    def _preview(
        self, me: RoadState, lane_offset: float, heading: float
    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(gamma_des, v_y_steady)`` at the inner steps ``1..h~`` ahead, from the road ahead.

        Where the truck will be at ``t + j tau2`` (``s + j tau2 ds/dt``), the yaw rate (13b) of
        the centreline's curvature there plus the rate of the steady heading from the step
        before, and the sideslip of the curvature :func:`~controllers.vehicle.sideslip_delay`
        behind it (:meth:`_slip_curvature`); ``heading`` is the steady heading now. The speed is
        held over the horizon. Empty without the envelope or the road's curvature.
        """
        road = self._road_curvature
        if road is None or self.params.envelope is None:
            return (), ()
        tau2 = self.params.inner.tau2
        rate = _s_rate(me)
        delay = self._sideslip_delay(me, self._curvature(me, lane_offset))
        gamma, v_y = [], []
        for j in range(1, self.params.inner.h + 1):
            t = j * tau2
            slip = self._centreline(road(me.s + rate * (t - delay)), lane_offset)
            v_y.append(self._steady_sideslip(me, slip))
            turn = self._steady_heading(me, slip)
            kappa = self._centreline(road(me.s + rate * t), lane_offset)
            gamma.append(me.v_x * kappa + (turn - heading) / tau2)
            heading = turn
        return tuple(gamma), tuple(v_y)

    def _steady_sideslip(self, me: RoadState, curvature: float) -> float:
        """``v_y`` of the steady turn at ``curvature`` (with the envelope), else 0 [m/s].

        Solved once per speed and curvature and step (the error state, the heading and the
        reference of one truck all ask for it): :func:`steady_sideslip` inverts the Magic Formula.
        """
        if self.params.envelope is None or curvature == 0.0:
            return 0.0
        key = (me.v_x, curvature)
        v_y = self._sideslips.get(key)
        if v_y is None:
            v_y = self._sideslips[key] = steady_sideslip(self.params.vehicle, me.v_x, curvature)
        return v_y

    def _steady_heading(self, me: RoadState, curvature: float) -> float:
        """Heading relative to the road of the steady turn [rad]: ``-v_y / v_x``.

        In a steady turn the body slips sideways (``v_y``, :func:`steady_sideslip`) and points
        into the turn so that the centre of gravity follows the road: with
        ``d_dot = v_x psi + v_y = 0``. Taking e_psi (12b) and u2 (16) relative to that turn keeps
        (15b) exact on a curve, and removes the lateral bias of a truck whose sideslip the
        kinematic model (17) does not know.
        """
        v_y = self._steady_sideslip(me, curvature)
        return -v_y / me.v_x if v_y and me.v_x > 1.0 else 0.0

    def _steady_heading_rate(self, vid: str, t: float, lane: int, heading: float) -> float:
        """Rate [rad/s] of truck ``vid``'s steady heading (:meth:`_steady_heading`), last step on.

        Where the curvature changes (a curve's entry and exit) or the speed does, the steady
        turn's heading relative to the road changes (by -v_y / v_x, 0.03 rad at 35 m/s on a
        600 m curve), and ``e_psi`` (12b) with it: ``d e_psi / dt = gamma_des + rate - gamma``.
        Added to the desired yaw rate of (13b) it keeps (15c) exact, and the body turns into the
        curve as its sideslip builds up instead of after it, off its lane. Zero at the first step
        of a truck and when its desired lane changed (a new centreline, not a rate).
        """
        last = self._steady.get(vid)
        self._steady[vid] = (t, lane, heading)
        if last is None or last[1] != lane or not t > last[0]:
            return 0.0
        return (heading - last[2]) / (t - last[0])

    def step(
        self,
        t: float,
        states: Mapping[str, RoadState],
        lane_offsets: Sequence[float],
        platoon_lane: int,
        *,
        target_leader: fsm.Neighbour | None = None,
        target_follower: fsm.Neighbour | None = None,
        intruders: Mapping[str, tuple[str, RoadState]] | None = None,
        requests: Sequence[fsm.Request] = (),
        road_bounds: Mapping[str, Sequence[tuple[float, float]]] | None = None,
        obstacles: Mapping[str, RoadState] | None = None,
        k: int | None = None,
        speed_limits: SpeedLimits | None = None,
        curvature_at: Callable[[float], float] | None = None,
    ) -> StepOutput:
        """One inner step of Algorithm 1 for every controlled truck.

        Parameters
        ----------
        t
            Time [s].
        k
            The step index (steps since the run began; None: ``round(t / tau2)``). The
            outer loops solve at ``k % (tau1 / tau2) == 0``, all trucks together, so that the
            assumed trajectories (38) they exchange refer to the same instants; a truck that
            joins between two outer instants solves at once without its neighbours'
            trajectories (they refer to another instant), then at the common instants.
        states
            Road states of the leader, every controlled truck and every intruder, by id.
        lane_offsets
            Lateral offset of each lane's centreline [m].
        platoon_lane
            Lane index of the platoon.
        target_leader, target_follower
            Nearest vehicles ahead and behind the current lane changer in its target lane.
        intruders
            ``member -> (intruder id, its road state)`` for foreign vehicles between a member
            and its platoon predecessor in the platoon's lane.
        requests
            New manoeuvre requests.
        obstacles
            Other vehicles near controlled trucks outside the platoon's lane (the vehicle ahead
            of each in its lane): seen by collision avoidance only.
        road_bounds
            Per truck, ``(e_y_min, e_y_max)`` per lane that keep it inside the road where it is
            (23) when its desired centreline is that lane; intersected with the per-centreline
            bounds of (24). A truck without an entry has only (24).
        speed_limits
            The speed limits of the controlled trucks (``controllers.speed_limits``): with the
            envelope each truck keeps the lowest of them and ``v_x_max``, whoever it follows; a
            truck without a row keeps ``v_x_max`` alone. Each episode of a binding limit is a
            ``limit:`` event that names its source.
        curvature_at
            The road's reference-line curvature [1/m] at any ``s`` [m] (the road's geometry, as
            a map's electronic horizon gives it). With the envelope, each truck's inner loop then
            sees the curvature over its horizon (:meth:`_preview`) and the sideslip its tyres can
            build (:meth:`_slip_curvature`); None: the curvature where each truck is
            (``RoadState.curvature``), held over the horizon.
        """
        intruders = dict(intruders or {})
        self._road_curvature = curvature_at
        p = self.params
        k = round(t / p.inner.tau2) if k is None else k
        outer_instant = k % round(p.outer.tau1 / p.inner.tau2) == 0
        self._sideslips.clear()  # the steady turns of this step's states
        self._delays.clear()
        all_states = dict(states)
        for oid, ost in (obstacles or {}).items():
            all_states.setdefault(oid, ost)
        for iid, ist in intruders.values():
            all_states[iid] = ist
        if self.faults:  # a faulted truck outside the platoon, in its lane: the members follow it
            self._faulted_intruders(all_states, lane_offsets, platoon_lane, intruders)
        lanes = {vid: nearest_lane(all_states[vid].d, lane_offsets) for vid in self.trucks}
        binding: dict[str, TruckLimit] = {}
        if p.envelope is not None and speed_limits is not None:
            binding = binding_limits(speed_limits, p.vehicle.v_x_max, p.envelope.d_speed_limit)
        if not self._last:  # first step: the assignments of the initial FSM state
            bare = fsm.Observation(
                t=t,
                leader=self.leader,
                platoon_lane=platoon_lane,
                vehicles=tuple(
                    fsm.VehicleObs(vid, all_states[vid].s, all_states[vid].v_x, lanes[vid])
                    for vid in self.trucks
                ),
            )
            self._last = fsm.assignments(self.state, bare)
        # each truck's error state against its previous assignment (what the FSM observes),
        # reused below when the decision keeps that assignment
        before: dict[str, tuple[fsm.Assignment, FloatArray]] = {}
        for vid in self.trucks:
            if vid in self._last and self._last[vid].predecessor in all_states:
                e = self.error_state(vid, self._last[vid], all_states, lane_offsets)
                before[vid] = (self._last[vid], e)
        extra_events: list[fsm.Event] = []
        released: list[str] = []
        if self._monitor is not None:
            released = self._supervise(t, all_states, before, lane_offsets, road_bounds,
                                       extra_events)  # fmt: skip
            for vid in released:
                self.remove_truck(vid)
        observed = []
        for vid in self.trucks:
            me = all_states[vid]
            e = before[vid][1] if vid in before else np.zeros(3)
            observed.append(
                fsm.VehicleObs(
                    id=vid, s=me.s, v=me.v_x, lane=lanes[vid], e_x=float(e[0]), e_y=float(e[1]),
                    length=me.length,
                    at_cap=vid in binding and me.v_x >= binding[vid].speed - AT_CAP_TOLERANCE,
                )
            )  # fmt: skip
        obs = fsm.Observation(
            t=t,
            leader=self.leader,
            platoon_lane=platoon_lane,
            vehicles=tuple(observed),
            target_leader=target_leader,
            target_follower=target_follower,
            intruders=tuple(
                (m, fsm.Neighbour(iid, _gap(all_states[m], ist), ist.v_x))
                for m, (iid, ist) in intruders.items()
            ),
            requests=tuple(requests),
            faulted=tuple((vid, f.reason) for vid, f in self.faults.items()),
        )
        outside = {o[0] for o in self.state.outsiders}
        self.state, decision = fsm.step(
            self.state, obs, p.safety, e_x_s=p.outer.e_x_s, e_y_s=p.outer.e_y_s,
            e_x_max=p.outer.e_x_max,
        )  # fmt: skip
        # a candidate that merged behind its slot (a rear slot's, fsm.step's Notes) closes up
        # along a formation ramp, as a truck taken over at the rear does (_start_formations)
        self._formed.difference_update(outside.intersection(self.state.members))
        commands, errors = {}, {}
        if self.faults:  # a minimal-risk manoeuvre keeps the lane the truck was in at its fault
            decision = replace(decision, assignments={
                vid: self._minimal_risk_lane(vid, a, lanes) for vid, a in
                decision.assignments.items()})  # fmt: skip
        # (38): the neighbours' assumed trajectories, all from the previous outer instant
        top, h = p.topology, p.outer.h
        assumed = (
            {vid: tr.assumed_trajectory() for vid, tr in self.trucks.items()}
            if top.n_neighbours
            else {}
        )
        steady = decision.phase is fsm.Phase.VEHICLE_FOLLOWING
        drivable = {
            vid: a
            for vid, a in decision.assignments.items()
            if vid in self.trucks and a.predecessor in all_states
        }
        for vid, a in drivable.items():  # (14) against the spacing policy
            seen = before.get(vid)
            if seen is not None and seen[0] == a:
                errors[vid] = seen[1]
            else:
                errors[vid] = self.error_state(vid, a, all_states, lane_offsets)
        self._start_formations(drivable, errors, all_states)
        if outer_instant:  # the vehicles no longer seen ahead of a truck: forgotten
            self._speeds = {k: e for k, e in self._speeds.items() if e[0] >= t - 1.0}
        active = self.state.active.vehicle if self.state.active is not None else None
        manoeuvring: set[str] = set()
        for vid, a in drivable.items():
            me = all_states[vid]
            kappa = self._curvature(me, lane_offsets[a.lane])  # of its desired centreline
            slip = self._slip_curvature(me, lane_offsets[a.lane])  # of the sideslip it can have
            steady_rate = 0.0
            gamma_ahead: tuple[float, ...] = ()
            v_y_ahead: tuple[float, ...] = ()
            if p.envelope is not None:
                heading = self._steady_heading(me, slip)
                steady_rate = self._steady_heading_rate(vid, t, a.lane, heading)
                gamma_ahead, v_y_ahead = self._preview(me, lane_offsets[a.lane], heading)
            x = errors[vid]
            offset, ramp_rate, forming = self._formation_offset(vid, a, t)
            if offset:  # the outer loop sees the error against the formation's ramp
                x = x.copy()
                x[0] -= offset
            x_min, x_max = p.outer.state_bounds(min(a.centreline_set, p.outer.n_centrelines - 1))
            if road_bounds is not None and vid in road_bounds:  # (23): the road's edges here
                lo, hi = road_bounds[vid][a.lane]
                x_min, x_max = x_min.copy(), x_max.copy()
                x_min[1], x_max[1] = max(x_min[1], lo), min(x_max[1], hi)
            if a.positions_apart > 1:  # gap-generation: e_x starts a gap short (step 4)
                x_min = x_min.copy()
                x_min[0] -= p.spacing.desired_distance(me.v_x, a.positions_apart - 1)
            # a gap to close (a cut-out truck or an intruder gone): e_x starts a gap long, and
            # the upper bound follows as the lower one does in gap-generation, shrinking with it
            allowance = self._closing_allowance(vid, a, float(x[0]))
            if allowance > 0:
                x_max = x_max.copy()
                x_max[0] += allowance
            # a candidate whose slot moved back (an intruder took its gap): e_x starts a gap
            # short, and the lower bound follows it up as the candidate drops back
            opening = self._opening_allowance(vid, a, float(x[0]), float(x_min[0]))
            if opening > 0:
                x_min = x_min.copy()
                x_min[0] -= opening
            gap_manoeuvre = a.positions_apart > 1 or allowance > 0 or opening > 0 or forming
            # neighbours only while the platoon is steady: during a manoeuvre the members'
            # error states refer to different predecessors and centrelines
            nbrs: tuple[FloatArray, ...] = ()
            if top.n_neighbours and steady and a.member and outer_instant:
                ids = neighbours(top.topology, self.state.members, self.leader, vid, a.predecessor)
                nbrs = neighbour_trajectories(ids, assumed, self.leader, h)
            emergency = braking = None
            if p.envelope is not None:
                emergency, braking = self._collision_avoidance(vid, all_states, extra_events, t,
                                                               decision.phase.value)  # fmt: skip
            commands[vid] = cmd = self.trucks[vid].step(
                TruckMeasurement(
                    x=(float(x[0]), float(x[1]), float(x[2])),
                    xhat=(me.v_x, me.v_y, me.gamma),
                    # in a formation the outer loop follows the ramp: a virtual predecessor
                    # ``offset`` behind the real one, at its speed less the ramp's rate
                    v_x_pred=all_states[a.predecessor].v_x - ramp_rate,
                    gamma_des=me.v_x * kappa + steady_rate,  # (13b)
                    x_min=(float(x_min[0]), float(x_min[1]), float(x_min[2])),
                    x_max=(float(x_max[0]), float(x_max[1]), float(x_max[2])),
                    neighbours=nbrs,
                    emergency_deceleration=emergency,
                    braking_ahead=braking,
                    gap_manoeuvre=gap_manoeuvre,
                    v_y_steady=self._steady_sideslip(me, slip),
                    minimal_risk=self._minimal_risk(vid),
                    actuators=me.actuators,
                    v_x_limit=binding[vid].speed if vid in binding else math.inf,
                    gamma_des_ahead=gamma_ahead,
                    v_y_steady_ahead=v_y_ahead,
                ),
                k,
            )
            for name in cmd.limits:
                self._limit(vid, name, t, me.v_x, decision.phase.value, extra_events,
                            binding.get(vid))  # fmt: skip
            source = self._source(vid, a, float(errors[vid][0]), gap_manoeuvre, t)
            if source or vid == active or emergency is not None:
                manoeuvring.add(vid)
            self._failed[vid] = cmd.inner.status is InnerStatus.FALLBACK or (
                cmd.outer is not None and cmd.outer.status is OuterStatus.FALLBACK
            )
        if self._monitor is not None:
            for vid in self.trucks:  # the actuator twins follow the commands sent
                if vid in commands:
                    c = commands[vid]
                    self._monitor.commanded(vid, (c.F_x, c.delta_f), all_states[vid].v_x)
                else:  # not driven by us this step: its twin restarts from its next report
                    self._monitor.forget(vid)
        # a candidate not driven yet (not on the road) has no lane of its own to remember
        self._last = {vid: a for vid, a in decision.assignments.items() if vid in self.trucks}
        if extra_events:
            decision = replace(decision, events=(*decision.events, *extra_events))
        return StepOutput(decision=decision, commands=commands, errors=errors,
                          released=tuple(released), manoeuvring=frozenset(manoeuvring))  # fmt: skip

    def _source(
        self, vid: str, a: fsm.Assignment, e_x: float, gap_manoeuvre: bool, t: float
    ) -> bool:
        """Whether truck ``vid`` is outside the string or the source of a disturbance.

        Outside: not a member (a cut-in candidate, a truck that has cut out), or faulted. A
        source: a gap being opened or closed, a formation, or an assignment that changed (a new
        predecessor or spacing), until its spacing error has stayed within e_x^s (20) for
        :data:`SETTLE_DWELL_S` (the tail of its own transient is no disturbance passed on).
        """
        last = self._last.get(vid)
        if last is not None and (last.predecessor, last.positions_apart) != (
            a.predecessor, a.positions_apart
        ):  # fmt: skip
            self._settling[vid] = None
        elif vid in self._settling:
            since = self._settling[vid]
            if abs(e_x) > self._outer.e_x_s:
                self._settling[vid] = None
            elif since is None:
                self._settling[vid] = t
            elif t - since >= SETTLE_DWELL_S:
                del self._settling[vid]
        return (
            not a.member
            or vid in self.faults
            or gap_manoeuvre
            or vid in self._forming
            or vid in self._settling
        )

    # -- the formation after a take-over ---------------------------------------------------------
    def _start_formations(
        self,
        drivable: Mapping[str, fsm.Assignment],
        errors: Mapping[str, FloatArray],
        states: Mapping[str, RoadState],
    ) -> None:
        """A formation for each member first driven with a spacing error beyond e_x^s.

        Trucks taken over at other than their desired spacing form the platoon one gap at a time,
        from the back: each ramps its spacing error to zero along a smooth profile at a relative
        speed of at most ``formation_speed`` (:meth:`_formation_offset`) once the member
        behind it has formed. Opened (or closed) at once, the gaps would add up down the platoon:
        the last truck would brake (or accelerate) for all of them. One at a time, the trucks
        behind a forming one follow its speed change, which string stability then bounds.
        """
        for vid, a in drivable.items():
            if vid in self._formed:
                continue
            self._formed.add(vid)
            e = float(errors[vid][0])
            if a.member and a.positions_apart == 1 and abs(e) > self._outer.e_x_s:
                # the error's rate: the predecessor's speed over the truck's (a truck that joins
                # from SUMO's driver, or a platoon that merges, comes at its own speed)
                rate = states[a.predecessor].v_x - states[vid].v_x
                duration = math.pi * abs(e) / (2.0 * self.params.formation_speed)
                if rate * e < 0.0:  # closing already: no overshoot past the desired spacing
                    duration = min(duration, FORMATION_OVERSHOOT_FREE * abs(e / rate))
                self._forming[vid] = _Formation(a.predecessor, e, duration, rate=rate)

    def _formation_offset(self, vid: str, a: fsm.Assignment, t: float) -> tuple[float, float, bool]:
        """``(offset [m], a rate [m/s], ramping)`` of truck ``vid``'s formation ramp.

        The spacing error the outer loop sees is taken from the offset, and its predecessor's
        speed from the rate: that of the ramp's part that carries the error's rate at take-over,
        ``r_0 (1 - u) (1 - 3 u)``, so that the outer loop, which predicts the predecessor at a
        constant speed, does not brake a truck that joins at its own speed to its predecessor's
        at once. (The rest of the ramp, at most ``v_f``, the outer loop follows through the
        offset alone, as measured for the six trucks in the README.) The offset is the error at
        take-over while the member behind it forms (the truck holds its error: its rate is then
        0), then ``e_0 (1 + cos(pi u)) / 2 + T r_0 u (1 - u)^2``
        with ``u = tau / T``, then 0. It starts at the error ``e_0`` and its rate ``r_0`` at
        take-over (a truck that joins at its own speed is not braked to its predecessor's at
        once) and ends at rest. ``T = pi |e_0| / (2 v_f)``, the peak rate ``v_f``
        (``formation_speed``, default :data:`FORMATION_SPEED`) for ``r_0 = 0``; at most
        :data:`FORMATION_OVERSHOOT_FREE` ``|e_0 / r_0|`` when it starts closing. A new
        predecessor ends the formation.
        """
        f = self._forming.get(vid)
        if f is None:
            return 0.0, 0.0, False
        if a.predecessor != f.predecessor:
            del self._forming[vid]
            return 0.0, 0.0, False
        if f.start is None:
            members = self.state.members
            i = members.index(vid) if vid in members else -1
            behind = members[i + 1] if 0 <= i < len(members) - 1 else None
            if behind is not None and behind in self._forming:
                f.rate = 0.0  # held at its error until it starts
                return f.offset, 0.0, False
            f.start = t
        tau = t - f.start
        if tau >= f.duration:
            del self._forming[vid]
            return 0.0, 0.0, False
        u = tau / f.duration
        offset = f.offset * 0.5 * (1.0 + math.cos(math.pi * u))
        offset += f.duration * f.rate * u * (1.0 - u) ** 2
        return offset, f.rate * (1.0 - u) * (1.0 - 3.0 * u), True

    # -- the supervisor ------------------------------------------------------------------------
    def _supervise(
        self,
        t: float,
        states: Mapping[str, RoadState],
        before: Mapping[str, tuple[fsm.Assignment, FloatArray]],
        lane_offsets: Sequence[float],
        road_bounds: Mapping[str, Sequence[tuple[float, float]]] | None,
        events: list[fsm.Event],
    ) -> list[str]:
        """Check every truck (``controllers.supervisor``); the trucks to hand back.

        A new fault starts the truck's minimal-risk manoeuvre, with a ``"fault: "`` event. A truck
        whose state is not finite, or one already in it that spins (heading error beyond
        ``release_heading`` above ``check_speed``), is handed back, with a ``"fault: "`` event.
        """
        mon, p = self._monitor, self.params.supervisor
        assert mon is not None and p is not None
        phase = self.state.phase.value
        released = []
        for vid in self.trucks:
            me = states.get(vid)
            if me is None:
                continue
            a, e = before.get(vid, (None, None))
            if e is not None:
                heading = float(e[2])
            else:  # no assignment yet: relative to the steady turn of the reference line
                heading = _wrap(self._steady_heading(me, me.curvature) - me.psi)
            bounds = None
            if road_bounds is not None and a is not None and vid in road_bounds:
                bounds = road_bounds[vid][a.lane]
            state = None
            if a is not None and a.centreline_set == 0:  # keeping its lane: a lane changer's
                lo, hi = self.params.outer.state_bounds(0)  # e_y starts a lane width away
                state = (float(lo[1]), float(hi[1]))
            reading = TruckReading(
                v_x=me.v_x, v_y=me.v_y, gamma=me.gamma, heading_error=heading,
                e_y=float(e[1]) if e is not None else 0.0, e_y_bounds=bounds, e_y_state=state,
                actuators=me.actuators, solver_failed=self._failed.get(vid, False),
            )  # fmt: skip
            finite = all(math.isfinite(v) for v in (me.s, me.d, me.psi, me.v_x, me.v_y, me.gamma))
            if vid not in self.faults and finite:
                why = mon.check(vid, reading)
                if why:
                    lane = nearest_lane(me.d, lane_offsets)
                    stop = (p.mrm_deceleration, p.mrm_jerk)
                    if mon.lost_steering(vid):
                        stop = (p.mrm_steering_deceleration, p.mrm_steering_jerk)
                    self.faults[vid] = Fault(t, why, lane, stop)
                    self._move_slots(vid)  # a candidate does not stop beside it
                    events.append(fsm.Event(t, vid, phase, phase, (
                        f"fault: {vid} {why}; minimal-risk manoeuvre: braking to standstill in "
                        f"lane {lane} at {stop[0]:g} m/s^2")))  # fmt: skip
                continue
            spinning = me.v_x >= p.check_speed and abs(heading) > p.release_heading
            if not finite or spinning:  # nothing left to control: the driver model takes it
                why = "state not finite" if not finite else (
                    f"heading error {heading:+.2f} rad beyond release_heading "
                    f"{p.release_heading:g} rad in its minimal-risk manoeuvre")  # fmt: skip
                events.append(
                    fsm.Event(
                        t, vid, phase, phase, f"fault: {vid} {why}; handed back to the driver model"
                    )
                )
                released.append(vid)
        return released

    def _faulted_intruders(
        self,
        states: Mapping[str, RoadState],
        lane_offsets: Sequence[float],
        platoon_lane: int,
        intruders: dict[str, tuple[str, RoadState]],
    ) -> None:
        """Add the faulted trucks that are not members (a cut-in stopped halfway) to ``intruders``.

        A faulted truck may not steer (a stuck or lost steering): it counts as in the platoon's
        lane when it is there, or will be within :data:`FAULT_PREVIEW_S` at its lateral speed
        relative to the road, ``v_x sin(psi) + v_y cos(psi)``. A member keeps the nearest
        vehicle ahead of it in its gap.
        """
        members = set(self.state.members)
        outside = {v: states[v] for v in self.faults if v not in members and v in states}
        if not outside:
            return
        ahead = {}
        for v, o in outside.items():
            d_dot = o.v_x * math.sin(o.psi) + o.v_y * math.cos(o.psi)  # [m/s], left positive
            ahead[v] = replace(o, d=o.d + FAULT_PREVIEW_S * d_dot)
        chain = [self.leader, *self.state.members]
        for m, (iid, _) in find_intruders(chain, states, ahead, lane_offsets,
                                          platoon_lane).items():  # fmt: skip
            ist = outside[iid]
            if m not in intruders or ist.s < intruders[m][1].s:
                intruders[m] = (iid, ist)

    def _minimal_risk(self, vid: str) -> tuple[float, float] | None:
        """``(deceleration, jerk)`` of truck ``vid``'s minimal-risk stop, if it has a fault."""
        f = self.faults.get(vid)
        return f.stop if f is not None else None

    def _minimal_risk_lane(
        self, vid: str, a: fsm.Assignment, lanes: Mapping[str, int]
    ) -> fsm.Assignment:
        """``a`` with the lane of truck ``vid``'s minimal-risk manoeuvre, if it has a fault."""
        f = self.faults.get(vid)
        if f is None or a.lane == f.lane:
            return a
        return replace(a, lane=f.lane, centreline_set=0 if lanes.get(vid) == f.lane else 1)

    def _closing_allowance(self, vid: str, a: fsm.Assignment, e_x: float) -> float:
        """How far above e_x^max truck ``vid`` may start after its predecessor changed [m].

        Set when a new assignment starts above e_x^max (the gap of a truck that left), then only
        shrinks with the error, so the bound tightens as the gap closes (1 m above the error).
        """
        e_max = self._outer.e_x_max
        need = max(0.0, e_x + 1.0 - e_max)
        last = self._last.get(vid)
        if last is None or last.predecessor != a.predecessor:
            self._closing[vid] = need
        else:
            self._closing[vid] = min(self._closing.get(vid, 0.0), need)
        return self._closing[vid]

    def _opening_allowance(self, vid: str, a: fsm.Assignment, e_x: float, e_min: float) -> float:
        """How far below its e_x lower bound ``e_min`` candidate ``vid`` may start [m].

        A truck outside the platoon (a cut-in candidate) given another predecessor than at the
        previous step (its slot moved one member back: an intruder took the gap being opened)
        starts a gap short of its new slot, below e_x^min: without this the softened outer loop
        braked it out of the gap and beyond it (measured in ``tests/test_gap_intruder.py``:
        -3.4 m/s^2, 7 m/s below the platoon, then 38 m behind its slot). Set at that switch,
        then only shrinks with the error, 1 m below it, as :meth:`_closing_allowance` does above
        e_x^max; while it lasts the truck drops back as a gap manoeuvre (``gap_manoeuvre``).
        Members keep e_x^min: an intruder close ahead of a member is braked for.
        """
        need = max(0.0, e_min - (e_x - 1.0))
        last = self._last.get(vid)
        if last is None or a.member:
            self._opening[vid] = 0.0
        elif last.predecessor != a.predecessor:
            self._opening[vid] = need
        else:
            self._opening[vid] = min(self._opening.get(vid, 0.0), need)
        return self._opening[vid]

    def _collision_avoidance(
        self,
        vid: str,
        states: Mapping[str, RoadState],
        events: list[fsm.Event],
        t: float,
        phase: str,
    ) -> tuple[float | None, float | None]:
        """``(emergency, braking)``: the deceleration [m/s^2] ``vid`` needs behind the one ahead.

        ``emergency`` above the envelope's ``d_max`` (collision-avoidance braking), ``braking``
        within it (else None each).

        The nearest vehicle ahead whose body overlaps the truck's laterally (any platoon vehicle
        or intruder), at gap ``g``, speed ``v_f`` and closing speed ``dv = v_x - v_f``; ``g_0``
        = :data:`STANDSTILL_GAP`, ``r = g - g_0``:

        * **At its speed** (deceleration ``b`` below :data:`BRAKING_SEEN`; its speed's, low-pass
          filtered over :data:`BRAKING_FILTER_S`): stopping the closing within ``r`` needs
          ``dv^2 / (2 r)``.
        * **Braking** (``b`` from :data:`BRAKING_SEEN` up, its body wholly ahead): it keeps
          braking at ``b`` for ``T = min(`` :data:`BRAKING_AHEAD_S` ``, v_f / b)``, then holds
          its speed ``v_e = v_f - b T`` (re-read at every step: a braking that goes on is met
          as it goes on). The truck's own braking comes after its lag ``L`` (its
          brakes' time constant, a step, half the build-up of ``d_emergency`` at
          ``jerk_emergency``). At ``L``, with the vehicle ahead at ``v_L`` and braking ``T_L``
          longer, the room ``r_L`` and the closing speed ``dv_L = v_x - v_L``: it needs
          ``b + dv_L^2 / (2 r_L)`` if the two speeds so meet while it still brakes
          (``2 r_L / dv_L <= T_L``), else ``(v_x - v_e)^2 / (2 (r_L + b T_L^2 / 2))``: behind a
          vehicle at ``v_e``, ``b T_L^2 / 2`` further ahead than it is at ``L`` (exact once it
          holds its speed). The outer loop predicts the vehicle ahead at its speed, and the
          closing speed alone rises only once the gap has gone: in the corridor a platoon's
          SUMO-driven leader braked at about 5 m/s^2 from 11 m/s and its first member, which
          read the closing speed only, passed ``d_max`` 1 s later and hit it.

        Above ``d_max`` this is collision-avoidance braking, an ``emergency braking:`` event at
        the start of each episode; behind a vehicle that brakes at most at
        :data:`BRAKING_HARD` only the closing speed's need counts for it, the rest at most
        ``d_max``: such a braking, often a moment's, is followed within the normal envelope,
        the spacing's gap taking the truck's lag (see :data:`BRAKING_HARD`). Behind a braking
        vehicle, from :data:`BRAKING_AHEAD_MIN` up to ``d_max``, it is a floor on the truck's
        braking within the normal envelope (``TruckMeasurement.braking_ahead``), a
        ``braking ahead:`` event per episode.
        """
        me = states[vid]
        ahead: RoadState | None = None
        ahead_id = ""
        for oid, o in states.items():
            if oid == vid or o.s <= me.s or abs(o.d - me.d) > _OVERLAP:
                continue
            if ahead is None or o.s < ahead.s:
                ahead, ahead_id = o, oid
        if ahead is None:
            return None, None
        env = self.params.envelope
        assert env is not None
        b = self._deceleration(ahead_id, ahead.v_x, t)
        gap = ahead.s - me.s - 0.5 * (ahead.length + me.length)
        room = max(gap - STANDSTILL_GAP, 0.1)
        v, v_f = me.v_x, ahead.v_x
        dv = v - v_f
        braking = b >= BRAKING_SEEN and v > 0.0 and gap > 0.0
        closing = dv**2 / (2.0 * room) if dv > 0.0 else 0.0  # at its speed
        if not braking:
            if dv <= 0.0:
                return None, None
            need = closing
        else:
            lag = (self.params.vehicle.brake_time_constant + self.params.inner.tau2
                   + 0.5 * env.d_emergency / env.jerk_emergency)  # fmt: skip
            t_b = min(BRAKING_AHEAD_S, v_f / b)
            tau = min(lag, t_b)  # of its braking, within the truck's lag
            v_l = v_f - b * tau  # its speed at the end of the lag
            room_l = room + v_f * lag - 0.5 * b * tau**2 - b * tau * (lag - tau) - v * lag
            t_l = t_b - tau  # how much longer it brakes
            dv_l, v_e = v - v_l, v_l - b * t_l
            room_l = max(room_l, 0.1)
            if dv_l > 0.0 and 2.0 * room_l / dv_l <= t_l:  # they meet while it brakes
                need = b + dv_l**2 / (2.0 * room_l)
            elif v > v_e:  # behind it once it holds its speed (or stands)
                need = (v - v_e) ** 2 / (2.0 * (room_l + 0.5 * b * t_l**2))
            else:
                need = closing
            if b <= BRAKING_HARD:  # followed within the normal envelope, the gap taking the lag
                need = closing if closing > env.d_max else min(need, env.d_max)
        if need > env.d_max:
            needs = (f"{need:.1f} m/s^2" if need <= env.d_emergency else
                     f"more than its d_emergency {env.d_emergency:g} m/s^2")  # fmt: skip
            self._episode(vid, "emergency", t, phase, events, lambda: (
                f"emergency braking: {vid} needs {needs} (above {env.d_max:g}) behind "
                f"{ahead_id}: gap {gap:.1f} m, closing at {dv:.1f} m/s"
                + (f", it brakes at {b:.1f} m/s^2" if braking else "")))  # fmt: skip
            return need, None
        if braking and need >= BRAKING_AHEAD_MIN:  # a floor on its braking
            self._episode(vid, "braking ahead", t, phase, events, lambda: (
                f"braking ahead: {vid} brakes at {need:.1f} m/s^2 at least (within d_max "
                f"{env.d_max:g}) for {ahead_id}, which brakes at {b:.1f} m/s^2 {gap:.1f} m "
                f"ahead, closing at {dv:.1f} m/s"))  # fmt: skip
            return None, need
        return None, None

    def _deceleration(self, vid: str, v: float, t: float) -> float:
        """Vehicle ``vid``'s deceleration [m/s^2] (>= 0), its speed's low-pass filtered.

        A first-order filter of the speed's differences, time constant
        :data:`BRAKING_FILTER_S` (SUMO's drivers change speed by whole steps); a vehicle not
        seen at the previous step starts from 0.
        """
        last = self._speeds.get(vid)
        b = 0.0
        if last is not None:
            t0, v0, b0 = last
            dt = t - t0
            if dt <= 0.0:
                return max(b0, 0.0)
            if dt <= 2.0 * self.params.inner.tau2 + 1e-9:
                b = b0 + min(dt / BRAKING_FILTER_S, 1.0) * ((v0 - v) / dt - b0)
        self._speeds[vid] = (t, v, b)
        return max(b, 0.0)

    def _limit(
        self,
        vid: str,
        name: str,
        t: float,
        v_x: float,
        phase: str,
        events: list[fsm.Event],
        speed: TruckLimit | None = None,
    ) -> None:
        """Report a binding limit of the envelope (``TruckCommand.limits``) per episode.

        ``"speed-limit"`` (the truck's cap below ``v_x_max``) is named by its source, ``speed``
        (``controllers.speed_limits.SOURCES``): an episode per source and value (a lane limit
        ahead that binds after another starts its own, and goes on where the truck reaches it);
        a curve's, whose value varies along it, an episode per curve.
        """
        v_top = self.params.vehicle.v_x_max
        if name == "speed-limit" and speed is not None and speed.source != "top-speed":
            # a curve's speed, or the vehicle ahead's, varies: one episode each, not per value
            curve = speed.source in ("speed-curve", "speed-vehicle")
            key = speed.source if curve else f"{speed.source} {speed.limit:g}"
            self._episode(vid, key, t, phase, events, lambda: limit_text(vid, speed, v_top))
            return
        what = {
            "top-speed": f"held at its top speed {v_top:g} m/s",
            "drive-power": f"acceleration limited by the engine's power at {v_x:.1f} m/s",
            "stopping": f"eases its brakes off to stop at {v_x:.1f} m/s (at most "
            f"sqrt(2 j v) of deceleration, j = {STOP_JERK_SHARE:g} jerk_max)",
        }
        self._episode(vid, name, t, phase, events, lambda: f"limit: {vid} {what.get(name, name)}")

    def _episode(
        self,
        vid: str,
        name: str,
        t: float,
        phase: str,
        events: list[fsm.Event],
        reason: Callable[[], str],
    ) -> None:
        """An event at the start of each episode of ``name`` for ``vid``, not at every step.

        An episode goes on while it is seen again within :data:`_EPISODE_GAP_S`.
        """
        key = (vid, name)
        if t - self._episodes.get(key, -math.inf) > _EPISODE_GAP_S:
            events.append(fsm.Event(t, vid, phase, phase, reason()))
        self._episodes[key] = t


#: A truck this close below its binding speed limit is held at its cap (``VehicleObs.at_cap``):
#: it closes no gap faster [m/s].
AT_CAP_TOLERANCE = 0.1
#: Bumper-to-bumper gap collision avoidance keeps at standstill [m].
STANDSTILL_GAP = 2.0
#: How long collision avoidance takes a vehicle ahead that brakes to keep braking [s]: about
#: the length of a driver's braking in traffic (then it holds its speed).
BRAKING_AHEAD_S = 2.0
#: Behind a vehicle braking at most this hard [m/s^2] a truck brakes at most at d_max unless
#: the closing speed alone asks for more (measured: in aggressive_traffic a car that cut in
#: 11 m ahead of a truck, 3.9 m/s slower and braking at 2.4 m/s^2, counted for 2 s asked
#: 4.3 m/s^2 of it, where the closing speed asked 0.8 and the truck had followed it within
#: d_max; the corridor's collision was behind a leader braking at about 5, which needs more).
#: Too high still: with catch-ups on, a leader braking at about 4 m/s^2 at the corridor's first
#: diverge was hit (README, "The corridor"); d_max is the next value to measure.
BRAKING_HARD = 4.5
#: A vehicle ahead decelerating at this or more [m/s^2] is braking, for collision avoidance:
#: above the decelerations of SUMO's drivers' dawdling, filtered (``sigma`` 0.5 of an
#: ``accel`` of 1 m/s^2 for the corridor's trucks).
BRAKING_SEEN = 1.0
#: Time constant of the filter on the vehicle ahead's deceleration [s] (five steps of tau2).
BRAKING_FILTER_S = 0.25
#: Collision avoidance within d_max floors a truck's braking from this deceleration up [m/s^2]:
#: below it the outer loop's own braking behind a braking predecessor is enough (behind one
#: braking at 2 m/s^2, 8 m ahead at the same speed, it needs 0.8 m/s^2).
BRAKING_AHEAD_MIN = 1.0
#: Lateral offset below which two vehicles' bodies overlap [m] (a truck's width).
_OVERLAP = 2.5
#: How long a truck whose assignment changed keeps its spacing error within e_x^s before it
#: counts as a plain follower again (``StepOutput.manoeuvring``) [s].
SETTLE_DWELL_S = 5.0
#: Largest relative speed at which a member forms its gap after its take-over [m/s].
FORMATION_SPEED = 2.0
#: A formation that starts closing at rate ``r_0`` lasts at most this times ``|e_0 / r_0|``:
#: below pi^2 / 4 its ramp never passes the desired spacing (``_formation_offset``).
FORMATION_OVERSHOOT_FREE = 2.4
#: How far ahead the lateral motion of a faulted truck outside the platoon is previewed [s].
FAULT_PREVIEW_S = 2.0
#: Width of its body a vehicle must have inside the platoon's lane to be an intruder [m].
INTRUSION_DEPTH = 0.5
#: Lane width when the road has one lane (no second centreline to measure it from) [m].
_LANE_WIDTH = 3.75
#: A limit seen again within this time continues its episode (one event per episode) [s].
_EPISODE_GAP_S = 2.0


def _s_rate(me: RoadState) -> float:
    """``ds/dt`` [m/s] of a vehicle along the reference line: ``v_x / (1 - kappa d)``."""
    return me.v_x / (1.0 - me.curvature * me.d)


def _gap(rear: RoadState, front: RoadState) -> float:
    """Bumper-to-bumper gap between two vehicles in road coordinates [m]."""
    return max(0.0, front.s - rear.s - 0.5 * (front.length + rear.length))


def _in_lane(o: RoadState, centre: float, half: float) -> bool:
    """Whether at least :data:`INTRUSION_DEPTH` of ``o``'s width lies inside the lane."""
    return half + 0.5 * o.width - abs(o.d - centre) >= INTRUSION_DEPTH


def _half_lane(lane_offsets: Sequence[float]) -> float:
    """Half a lane's width: half the distance of two centrelines [m]."""
    return 0.5 * (abs(lane_offsets[1] - lane_offsets[0]) if len(lane_offsets) > 1 else _LANE_WIDTH)


def lane_neighbours(
    me: RoadState,
    others: Mapping[str, RoadState],
    lane_offsets: Sequence[float],
    lane: int,
) -> tuple[fsm.Neighbour | None, fsm.Neighbour | None]:
    """The nearest vehicles ahead of and behind ``me`` in ``lane`` (a lane changer's gap).

    A vehicle is in the lane when at least :data:`INTRUSION_DEPTH` of its width lies inside it
    (a vehicle straddling the marking is in both lanes). Gaps are bumper to bumper along the road
    [m], negative for a vehicle alongside.

    Returns
    -------
    tuple
        ``(leader, follower)`` as :class:`~controllers.decision.Neighbour`, or None each.
    """
    centre, half = lane_offsets[lane], _half_lane(lane_offsets)
    lead: tuple[float, str] | None = None
    follow: tuple[float, str] | None = None
    for oid, o in others.items():
        if not _in_lane(o, centre, half):
            continue
        gap = abs(o.s - me.s) - 0.5 * (o.length + me.length)
        if o.s > me.s:
            if lead is None or gap < lead[0]:
                lead = (gap, oid)
        elif follow is None or gap < follow[0]:
            follow = (gap, oid)
    return (
        None if lead is None else fsm.Neighbour(lead[1], lead[0], others[lead[1]].v_x),
        None if follow is None else fsm.Neighbour(follow[1], follow[0], others[follow[1]].v_x),
    )


def find_intruders(
    chain: Sequence[str],
    states: Mapping[str, RoadState],
    others: Mapping[str, RoadState],
    lane_offsets: Sequence[float],
    platoon_lane: int,
) -> dict[str, tuple[str, RoadState]]:
    """Background vehicles between consecutive platoon vehicles in the platoon's lane.

    A vehicle is in the platoon's lane when at least :data:`INTRUSION_DEPTH` of its body's width
    lies inside the lane (a vehicle changing lanes straddles the marking before its centre
    crosses it); the lanes' width is the distance of their centrelines.

    Parameters
    ----------
    chain
        The leader and the members, front to back.
    states
        Road states of the platoon's vehicles.
    others
        Road states of the background vehicles.
    lane_offsets, platoon_lane
        The lanes' centrelines and the platoon's lane.

    Returns
    -------
    dict
        ``member -> (id, state)`` of the nearest background vehicle ahead of that member and
        behind the vehicle ahead of it in the chain.
    """
    found: dict[str, tuple[str, RoadState]] = {}
    centre, half = lane_offsets[platoon_lane], _half_lane(lane_offsets)
    # the candidates in the platoon's lane, sorted by s once: each gap is then a bisection
    in_lane = sorted((o.s, oid) for oid, o in others.items() if _in_lane(o, centre, half))
    if not in_lane:
        return found
    for ahead, member in itertools.pairwise(chain):
        if ahead not in states or member not in states:
            continue
        lo, hi = states[member].s, states[ahead].s
        k = bisect.bisect_right(in_lane, lo, key=operator.itemgetter(0))  # the first with s > lo
        if k < len(in_lane) and in_lane[k][0] < hi:
            oid = in_lane[k][1]
            found[member] = (oid, others[oid])
    return found
