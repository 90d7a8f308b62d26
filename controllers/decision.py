"""Decision layer: the finite-state machine of Section III (Fig. 4), as a pure function.

``step(state, observation) -> (state, decision)``: no side effects, no SUMO, plain numbers in and
out (STYLE.md #10). The co-simulation (or the plant-only simulator) builds the
:class:`Observation` each inner step and applies the :class:`Decision`.

Phases (Fig. 4) and what they decide (the communication matrix A of (1) as each member's desired
predecessor, the desired centreline, and the state set X_i(k) of Algorithm 1, step 4):

* **vehicle-following**: every member follows the one ahead, ``a_{i,i-1} = 1``, all in the
  platoon's lane. A cut-in candidate (a controlled truck in an adjacent lane) already tracks its
  future slot: it follows the member it will cut in behind, in its own lane.
* **gap-generation** (cut-in of V_c between V_{c-1} and V_{c+1}): V_{c+1} follows V_{c-1} at twice
  the spacing, ``a_{c+1,c-1} = 1``; V_c keeps its lane and follows V_{c-1}. Switches to
  lane-changing when (20) holds for V_c and V_{c+1} **and** the target lane is safe (below).
  For a cut-out the matrix stays; the phase is only entered (and waited in) while the target
  lane is not safe.
* **lane-changing**: cut-in: ``a_{i,i-1} = 1`` for all (V_{c+1} follows V_c), V_c's centreline is
  the platoon's. Cut-out: the matrix stays, V_c's centreline is the target lane; once V_c has
  left the platoon's lane, V_{c+1} follows V_{c-1}. Back to vehicle-following when V_c is in its
  target lane and (20) holds for V_c and for the member behind it.

Beyond the paper:

* **Safe lane changes in traffic.** Lane-changing also requires that the gap to the target
  lane's nearest leader ahead of the lane changer and to its nearest follower behind are at least
  a safe distance (``SafetyParams.safe_distance``: the braking-distance difference, a time gap
  and a margin); otherwise the phase stays in gap-generation with the reason in the decision.
* **Intruders.** A foreign vehicle between V_{i-1} and V_i in the platoon's lane becomes V_i's
  predecessor until it leaves, with an event on each switch.
* **An intruder in the gap being opened** for a cut-in (between the slot's front member and the
  member V_{c+1} that drops back) holds gap-generation, with an event. If it is still there
  ``SafetyParams.gap_intruder_wait`` after it came in, the plan changes (a ``"replan: "``
  event): the slot moves one member back, behind V_{c+1} (which keeps following the intruder),
  and the member behind V_{c+1}, if any, opens the gap instead; the manoeuvre's clock restarts
  with the new plan (each slot move is one member back, so there are at most N of them). A car
  that has taken the gap chose that lane: waiting for it to leave is open-ended, while the slot
  behind V_{c+1} is always there (the candidate drops back one more gap); the short wait lets a
  vehicle that only crosses the lane pass. If V_{c+1} has a manoeuvre of its own queued, the
  slot cannot move and the cut-in is aborted at once (``"abort: "``, naming the intruder).
* **One manoeuvre at a time** (Remark 2): requests queue; a request naming a non-member, or one
  that conflicts with the manoeuvre in progress or a queued one, is rejected with a reason.
* **Supervisor: manoeuvres that cannot finish.** A manoeuvre not completed more than
  ``SafetyParams.manoeuvre_timeout`` after it left vehicle-following, or whose lane changer is
  still crossing more than ``SafetyParams.lane_change_timeout`` after lane-changing began (UN
  R79: an automatic lane change of a heavy vehicle within 10 s; a merged cut-in or a cut-out
  that has left waits for (20) under ``manoeuvre_timeout`` only), is aborted: back to
  vehicle-following with the assignments from before the request (a cut-in candidate follows its
  old slot in its own lane, a cut-out member returns to the platoon's lane), with an event whose
  reason starts with ``"abort: "`` and gives what the FSM was still waiting for, with figures.
  A lane changer that has already crossed into its target lane (its observed lane is the
  target) is not sent back: the manoeuvre is completed instead, with a reason starting with
  ``"timeout: "``. The next queued request starts at the next instant, as after a completion.
* **Supervisor: faults.** While a truck of the platoon (a member or a candidate) performs its
  minimal-risk manoeuvre after a fault (``Observation.faulted``, ``controllers.supervisor``), the
  manoeuvre in progress stops (aborted, or completed with a ``"fault: "`` reason if its lane
  changer has crossed) and every queued or new request is rejected with the fault's name.

The state bounds: ``centreline_set`` of a member is the index d of (23)-(24) into the per-centreline
e_y bounds of Table III ({±2, ±4, ±6} m): 0 while on its lane's centreline, 1 while changing by
one lane (its e_y starts at a lane width from the target), 2 for two lanes; a truck an abort
sends back keeps the index of the lanes it is away from its lane until it is observed there.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

from controllers import _checks
from controllers.errors import ParameterError


class Phase(enum.Enum):
    """The three phases of Fig. 4."""

    VEHICLE_FOLLOWING = "vehicle-following"
    GAP_GENERATION = "gap-generation"
    LANE_CHANGING = "lane-changing"


class Kind(enum.Enum):
    """Manoeuvre kinds."""

    CUT_IN = "cut-in"
    CUT_OUT = "cut-out"


@dataclass(frozen=True, slots=True)
class Request:
    """A manoeuvre request (from the scenario's triggers, via the co-simulation).

    ``behind`` is the member after which V_c cuts in (cut-in only); ``target_lane`` the lane a
    cut-out vehicle leaves to (cut-out only; for a cut-in it is the platoon's lane).
    """

    kind: Kind
    vehicle: str
    behind: str | None = None
    target_lane: int | None = None
    # why it was requested (the trigger that fired), quoted by the event that starts it
    cause: str = field(default="", compare=False)
    # when the decision layer accepted it into its queue [s] (set by step; None before)
    queued_at: float | None = field(default=None, compare=False)


@dataclass(frozen=True, slots=True)
class VehicleObs:
    """One controlled truck as the decision layer sees it (plain numbers)."""

    id: str
    s: float  # position along the road (centre of gravity) [m]
    v: float  # longitudinal speed [m/s]
    lane: int  # index of the lane whose centreline is nearest
    e_x: float = 0.0  # spacing error (14) to its current desired predecessor [m]
    e_y: float = 0.0  # lateral error to its current desired centreline [m]
    length: float = 12.0  # vehicle length [m]
    # held at its speed cap (its binding limit: top speed, limiter, legal limit, lane, curve): it
    # cannot close a gap to a predecessor at the same cap, so a shortfall behind its slot
    # (e_x^s < e_x <= CAPPED_SHORTFALL_MAX) does not hold up (20); it closes the gap when the
    # speed ahead falls below its cap
    at_cap: bool = False


@dataclass(frozen=True, slots=True)
class Neighbour:
    """A vehicle in a lane next to a truck: the nearest leader or follower there."""

    id: str
    gap: float  # bumper-to-bumper distance to the truck [m] (>= 0)
    v: float  # its speed [m/s]


@dataclass(frozen=True, slots=True)
class Observation:
    """Everything the decision layer needs at one instant."""

    t: float  # [s]
    leader: str  # the platoon's leader V_0 (human-driven)
    platoon_lane: int  # lane index of the platoon
    vehicles: tuple[VehicleObs, ...]  # every controlled truck (members and candidates)
    # target-lane traffic of the lane changer: nearest leader ahead and follower behind
    target_leader: Neighbour | None = None
    target_follower: Neighbour | None = None
    # foreign vehicles in the platoon's lane, keyed by the member right behind them
    intruders: tuple[tuple[str, Neighbour], ...] = ()
    requests: tuple[Request, ...] = ()  # new requests at this instant
    # trucks in a minimal-risk manoeuvre after a fault (controllers.supervisor), with the fault
    faulted: tuple[tuple[str, str], ...] = ()

    def vehicle(self, vid: str) -> VehicleObs | None:
        """The observation of truck ``vid``, if present."""
        for v in self.vehicles:
            if v.id == vid:
                return v
        return None


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Gating of lane changes in traffic and the supervisor's timeouts (beyond the paper)."""

    deceleration: float = 6.0  # emergency braking deceleration assumed for both vehicles [m/s^2]
    time_gap: float = 0.8  # reaction time gap kept on top of the braking distances [s]
    margin: float = 3.0  # standstill margin [m]
    # a cut-out vehicle has left the platoon's lane once it is within this distance of its
    # target centreline (|e_y|): only then does the member behind it close up [m]
    leave_tolerance: float = 0.5
    # a manoeuvre not completed this long after it left vehicle-following is aborted [s]
    manoeuvre_timeout: float = 60.0
    # a lane-changing phase lasting longer than this is aborted (UN R79: < 10 s) [s]
    lane_change_timeout: float = 10.0
    # an intruder this long in the gap being opened for a cut-in moves the slot one member
    # back (about the time a car takes to finish its lane change into the gap) [s]
    gap_intruder_wait: float = 2.0

    def __post_init__(self) -> None:
        _checks.positive("deceleration", self.deceleration)
        _checks.nonnegative("time_gap", self.time_gap)
        _checks.nonnegative("margin", self.margin)
        _checks.positive("leave_tolerance", self.leave_tolerance)
        _checks.positive("manoeuvre_timeout", self.manoeuvre_timeout)
        _checks.positive("lane_change_timeout", self.lane_change_timeout)
        _checks.nonnegative("gap_intruder_wait", self.gap_intruder_wait)

    def safe_distance(self, v_rear: float, v_front: float) -> float:
        """Gap [m] the rear vehicle needs behind the front one: braking distances, time gap, margin.

        ``max(0, (v_rear^2 - v_front^2) / (2 b)) + T v_rear + margin``.
        """
        braking = max(0.0, (v_rear**2 - v_front**2) / (2.0 * self.deceleration))
        return braking + self.time_gap * v_rear + self.margin


@dataclass(frozen=True, slots=True)
class Assignment:
    """What the decision layer asks of one truck."""

    predecessor: str  # desired predecessor (a member, the leader, or an intruder)
    positions_apart: int  # i - j of (9)/(10) for the spacing to the predecessor
    lane: int  # desired centreline (lane index)
    centreline_set: int  # index d of the e_y bounds of (23)-(24)
    member: bool  # part of the platoon (False: a candidate or a truck that has cut out)


@dataclass(frozen=True, slots=True)
class Event:
    """A phase switch, a predecessor switch or a new plan, for ``events.csv``."""

    t: float
    vehicle: str
    from_phase: str
    to_phase: str
    reason: str


@dataclass(frozen=True)
class Decision:
    """The decision layer's output at one instant."""

    phase: Phase
    assignments: dict[str, Assignment]  # by truck id
    reason: str  # why the phase is what it is (e.g. what gap-generation waits for)
    events: tuple[Event, ...] = ()
    rejected: tuple[tuple[Request, str], ...] = ()  # requests refused at this instant, why

    def predecessor_of(self, vid: str) -> str:
        """The desired predecessor of ``vid`` (row of the communication matrix (1))."""
        return self.assignments[vid].predecessor


@dataclass(frozen=True)
class FsmState:
    """The decision layer's memory between instants."""

    members: tuple[str, ...]  # platoon members V_1..V_N, front to back (V_0 excluded)
    phase: Phase = Phase.VEHICLE_FOLLOWING
    active: Request | None = None
    queue: tuple[Request, ...] = ()
    left: bool = False  # cut-out: V_c has left the platoon's lane
    # trucks outside the platoon: (id, the vehicle it follows, its lane or None = its own lane);
    # cut-in candidates track their slot, a truck that cut out keeps following its old predecessor
    outsiders: tuple[tuple[str, str, int | None], ...] = ()
    intruder_of: tuple[tuple[str, str], ...] = ()  # member -> intruder id it currently follows
    # the supervisor's memory of the active manoeuvre: when it left vehicle-following and when its
    # lane-changing phase began [s]; the lane changer's lane then (the lane an abort returns it
    # to); a cut-in candidate's predecessor before the request (restored on an abort)
    started: float | None = None
    lc_started: float | None = None
    origin: int | None = None
    slot: str | None = None
    # trucks an abort sends back to a lane they are not (observed) in yet: (id, lane)
    returning: tuple[tuple[str, int], ...] = ()
    # a cut-in's gap-generation: the intruder in the gap being opened, and since when the gap
    # has held one [s] (None: the gap is free)
    gap_intruder: tuple[str, float] | None = None


def initial_state(
    members: tuple[str, ...], candidates: tuple[tuple[str, str], ...] = ()
) -> FsmState:
    """The FSM at k = 0: vehicle-following (Section III.A.1).

    Parameters
    ----------
    members
        Controlled platoon members, front to back (the leader V_0 is not one).
    candidates
        ``(truck, behind)``: controlled trucks outside the platoon that will cut in behind the
        given member (or the leader); they track that slot in their own lane.
    """
    if len(set(members)) != len(members):
        raise ParameterError("members", f"a member is listed twice: {members!r}")
    seen: set[str] = set()
    for truck, _behind in candidates:
        if truck in members or truck in seen:
            raise ParameterError(
                "candidates", f"{truck!r} is a member or listed twice as a candidate"
            )
        seen.add(truck)
    return FsmState(
        members=tuple(members), outsiders=tuple((c, behind, None) for c, behind in candidates)
    )


def step(
    state: FsmState,
    obs: Observation,
    params: SafetyParams | None = None,
    *,
    e_x_s: float = 0.5,
    e_y_s: float = 0.05,
    e_x_max: float = math.inf,
) -> tuple[FsmState, Decision]:
    """One transition of the FSM (Fig. 4) from ``state`` given ``obs``.

    Parameters
    ----------
    state
        The FSM's memory.
    obs
        The instant's observation (errors relative to the previous decision's assignments).
    params
        Lane-change gating parameters and the supervisor's timeouts.
    e_x_s, e_y_s
        Tolerances of the switching set (20) [m].
    e_x_max
        The outer loop's upper bound on the spacing error (22) [m]: how far behind a slot at
        the platoon's rear a candidate held at its cap may begin its lane change (see Notes).

    Returns
    -------
    tuple
        The new state and the decision.

    Notes
    -----
    At most one phase switch per instant. The supervisor: in gap-generation an expired manoeuvre
    (``SafetyParams.manoeuvre_timeout`` exceeded) is aborted instead of switching to
    lane-changing; in lane-changing the regular transitions come first, and a manoeuvre still
    active after them that exceeds either timeout is aborted, or completed if its lane changer is
    already in its target lane. The abort's event and the decision's reason read
    ``"abort: <manoeuvre> not done after <t> s (<timeout parameter> <limit> s) in <phase>:
    <what was unmet, with figures>"``; a completion's ``"timeout: ...; <V_c> already in its
    target lane <lane>: completed, not aborted; <what was unmet>"``. ``<t>`` is the time since
    the manoeuvre started (``manoeuvre_timeout``) or since lane-changing began
    (``lane_change_timeout``).

    An intruder in the gap being opened for a cut-in (in ``obs.intruders``, keyed by the member
    that drops back) holds gap-generation; once the gap has held one for ``gap_intruder_wait``,
    the slot moves one member back: an event and the decision's reason ``"replan: <manoeuvre>:
    intruder <id> stayed in the gap <t> s (gap_intruder_wait <wait> s); slot moved behind
    <member>, <its follower> opens the gap"`` (or ``"..., at the back of the platoon"``), and the
    new plan has its own ``manoeuvre_timeout``. The instant of a new plan switches no phase
    (its errors were observed against the old plan). If the member that dropped back has a
    manoeuvre of its own queued, the cut-in is aborted instead: ``"abort: <manoeuvre>: intruder
    <id> stayed in the gap <t> s (gap_intruder_wait <wait> s): the slot cannot move behind
    <member>, which has a manoeuvre of its own queued"``.

    A cut-in at the platoon's rear (no member behind the slot, so no gap to open) whose
    candidate is held at its speed cap behind its slot (its own lane blocked ahead of it, or
    its limiter) by less than ``e_x_max`` does not wait for (20)'s spacing: it changes lanes
    behind its slot once the target lane is safe, and closes the rest in the platoon's lane as
    a rear join does (beyond the paper: in the corridor such candidates stayed 10-14 m behind
    a rear slot, 2 s behind a car in their own lane, until their manoeuvre timed out). It
    merges once in the platoon's lane within e_y^s, behind its slot by less than ``e_x_max``;
    the events say so (``"...; V3 10.52 m behind its slot at the platoon's rear, held at its
    speed cap: it closes up in the platoon's lane"``).
    """
    params = params or SafetyParams()
    events: list[Event] = []
    rejected: list[tuple[Request, str]] = []
    queue = list(state.queue)
    fault = _fault_of(state, obs)
    if fault:  # no manoeuvre while a platoon truck is in its minimal-risk manoeuvre
        rejected += [(req, f"fault of {fault}: no manoeuvre while it performs its minimal-risk "
                           "manoeuvre") for req in (*queue, *obs.requests)]  # fmt: skip
        queue = []
    for req in obs.requests if not fault else ():
        why = _refusal(state, queue, req, obs)
        if why:
            rejected.append((req, why))
            continue
        queue.append(replace(req, queued_at=obs.t))
        place = len(queue) - (state.active is None)  # the head of the queue starts now
        if place > 0:  # Remark 2: it waits for its turn
            ahead = state.active or queue[0]
            phase = state.phase.value
            events.append(Event(obs.t, req.vehicle, phase, phase,
                                f"queued: {_manoeuvre(req)} waits for {_manoeuvre(ahead)} "
                                f"(place {place} in the queue)"))  # fmt: skip
    st = replace(state, queue=tuple(queue))

    def in_c(vid: str) -> bool:  # (20), a truck held at its cap just behind its slot included
        v = obs.vehicle(vid)
        return v is not None and abs(v.e_y) <= e_y_s and (abs(v.e_x) <= e_x_s or _capped(v, e_x_s))

    def capped(*vids: str | None) -> str:
        """What (20) let pass for trucks held at their cap: ``""`` if nothing."""
        return _cap_note(obs, [v for v in vids if v], e_x_s)

    def behind_rear(req: Request, *, cap: bool) -> bool:
        """Whether a cut-in's candidate may close up behind a rear slot in the platoon's lane."""
        v = obs.vehicle(req.vehicle)
        return (
            v is not None
            and _member_after(st.members, req.behind) is None
            and abs(v.e_y) <= e_y_s
            and e_x_s < v.e_x < e_x_max
            and (v.at_cap or not cap)
        )

    def closes_up(req: Request) -> str:
        """The event's note on a candidate that closes up behind a rear slot."""
        v = obs.vehicle(req.vehicle)
        assert v is not None
        return (f"; {v.id} {v.e_x:.2f} m behind its slot at the platoon's rear, held at its "
                "speed cap: it closes up in the platoon's lane")  # fmt: skip

    reason = ""
    if fault and st.active is not None:  # the manoeuvre stops: aborted, or done if crossed
        req = st.active
        cause = f"{_manoeuvre(req)} stopped by the fault of {fault} in {st.phase.value}"
        veh = obs.vehicle(req.vehicle)
        if _crossed(st) or (st.phase is Phase.LANE_CHANGING and veh is not None
                            and veh.lane == _target_lane(req, obs)):  # fmt: skip
            st, events, reason = _complete(st, obs, cause, e_x_s, e_y_s, params, events,
                                           prefix="fault")  # fmt: skip
        else:
            st, events, reason = _abort(st, obs, cause, "", events)
    elif st.phase is Phase.VEHICLE_FOLLOWING and st.active is None and st.queue:
        req, rest = st.queue[0], st.queue[1:]
        veh = obs.vehicle(req.vehicle)
        st = replace(
            st,
            active=req,
            queue=rest,
            left=False,
            started=obs.t,
            lc_started=None,
            origin=(veh.lane if veh else None) if req.kind is Kind.CUT_IN else obs.platoon_lane,
            slot=next((o[1] for o in st.outsiders if o[0] == req.vehicle), None),
            returning=tuple(r for r in st.returning if r[0] != req.vehicle),
            gap_intruder=None,
        )
        if req.kind is Kind.CUT_IN:
            # the candidate tracks the slot it was asked for (behind req.behind)
            st = replace(
                st,
                outsiders=tuple(
                    (o[0], req.behind or obs.leader, o[2]) if o[0] == req.vehicle else o
                    for o in st.outsiders
                ),
            )
            st, events = _switch(
                st,
                Phase.GAP_GENERATION,
                obs.t,
                req.vehicle,
                f"cut-in of {req.vehicle} behind {req.behind} requested{_cause(req, obs.t)}",
                events,
            )
        else:
            safe, why = _target_safe(obs, req.vehicle, params)
            if safe:
                st, events = _switch(
                    st,
                    Phase.LANE_CHANGING,
                    obs.t,
                    req.vehicle,
                    f"cut-out of {req.vehicle} requested{_cause(req, obs.t)}; target lane safe",
                    events,
                )
            else:
                st, events = _switch(
                    st,
                    Phase.GAP_GENERATION,
                    obs.t,
                    req.vehicle,
                    f"cut-out of {req.vehicle} requested{_cause(req, obs.t)}; {why}",
                    events,
                )
                reason = why
    elif st.phase is Phase.GAP_GENERATION and st.active is not None:
        req = st.active
        # what the switch to lane-changing waits for: the decision's reason, and with figures
        hold = detail = ""
        plan = ""  # the reason of a new plan (or an abort) after an intruder took the gap
        safe, why = _target_safe(obs, req.vehicle, params)
        rear, behind_c = False, None  # a cut-in's: closing up behind a rear slot; V_{c+1}
        if req.kind is Kind.CUT_IN:
            behind_c = _member_after(st.members, req.behind)
            in_gap = dict(obs.intruders).get(behind_c or "")
            if behind_c is None:  # the rear slot: a foreign vehicle in it, ahead of the candidate
                in_gap = _in_rear_slot(obs, req, st.members)
            st, events, plan = _gap_intruder(st, obs, behind_c, in_gap, params, events)
            rear = behind_rear(req, cap=True)
            # (a rear slot's candidate at its cap does not wait for (20)'s spacing)
            waiting = [
                v
                for v in (req.vehicle, behind_c)
                if v is not None and not in_c(v) and not (rear and v == req.vehicle)
            ]
            followed = dict(st.intruder_of).get(behind_c or "")
            if in_gap is not None or followed is not None:
                # the gap holds a foreign vehicle (or just did: behind_c's errors are stale)
                hold = detail = f"intruder {in_gap.id if in_gap else followed} in the gap"
                if in_gap is not None:
                    detail += f" ({in_gap.gap:.1f} m ahead of {behind_c or req.vehicle})"
            elif waiting:
                hold = f"waiting for (20): {', '.join(waiting)}"
                detail = _outside_20(obs, waiting, e_x_s, e_y_s)
            elif not safe:
                hold = detail = why
        elif not safe:
            hold = detail = why
        expired = None if plan else _expired(st, obs.t, params)
        if plan:  # the errors observed are the old plan's: judged from the next instant on
            reason = plan
        elif expired:
            st, events, reason = _abort(st, obs, _overdue(st, expired), _unmet(detail), events)
        elif hold:
            reason = hold
        else:
            st, events = _switch(
                st,
                Phase.LANE_CHANGING,
                obs.t,
                req.vehicle,
                "gap generated, (20) holds, target lane safe"
                + (closes_up(req) if rear else capped(req.vehicle, behind_c))
                if req.kind is Kind.CUT_IN
                else "target lane safe",
                events,
            )
    elif st.phase is Phase.LANE_CHANGING and st.active is not None:
        req = st.active
        veh = obs.vehicle(req.vehicle)
        if req.kind is Kind.CUT_IN:
            rear = behind_rear(req, cap=False)
            if veh is not None and veh.lane == obs.platoon_lane and (in_c(req.vehicle) or rear):
                closing = not in_c(req.vehicle)  # (a rear slot's candidate, behind it)
                st = _merge(st, req)
                nxt = _member_after(st.members, req.vehicle)
                if nxt is None or in_c(nxt):
                    st, events = _switch(
                        st,
                        Phase.VEHICLE_FOLLOWING,
                        obs.t,
                        req.vehicle,
                        f"{req.vehicle} in the platoon's lane, (20) holds"
                        + capped(req.vehicle, nxt)
                        if not closing
                        else f"{req.vehicle} in the platoon's lane, {veh.e_x:.2f} m behind its "
                        "slot at the platoon's rear: it closes up as a rear join does",
                        events,
                    )
                    st = _done(st)
                else:
                    reason = f"waiting for (20): {nxt}"
            else:
                reason = f"{req.vehicle} changing lanes"
        else:
            target = _target_lane(req, obs)
            just_left = (
                not st.left
                and veh is not None
                and veh.lane == target
                and abs(veh.e_y) <= params.leave_tolerance
            )
            if just_left:
                st = replace(_leave(st, req, obs), left=True)
                events.append(
                    Event(
                        obs.t,
                        req.vehicle,
                        st.phase.value,
                        st.phase.value,
                        f"{req.vehicle} has left the platoon's lane",
                    )
                )
            if just_left:  # the follower's errors still refer to V_c: judge (20) next step
                reason = "waiting for (20)"
            elif st.left:
                pred = next(o[1] for o in st.outsiders if o[0] == req.vehicle)
                after = _member_after(st.members, pred)
                done = in_c(req.vehicle) and (after is None or in_c(after))
                if done:
                    st, events = _switch(
                        st,
                        Phase.VEHICLE_FOLLOWING,
                        obs.t,
                        req.vehicle,
                        f"{req.vehicle} in its target lane, (20) holds"
                        + capped(req.vehicle, after),
                        events,
                    )
                    st = _done(st)
                else:
                    reason = "waiting for (20)"
            else:
                reason = f"{req.vehicle} changing lanes"
        expired = _expired(st, obs.t, params) if st.active is not None else None
        if expired:
            lane_to = _target_lane(req, obs)
            # crossed: in the target lane (a merged cut-in, a cut-out that has left, or observed)
            crossed = _crossed(st) or (veh is not None and veh.lane == lane_to)
            if crossed:
                st, events, reason = _complete(st, obs, _overdue(st, expired), e_x_s, e_y_s,
                                               params, events)  # fmt: skip
            else:
                detail = _lane_detail(obs, req.vehicle, lane_to)
                st, events, reason = _abort(st, obs, _overdue(st, expired), _unmet(detail), events)
    # trucks sent back by an abort: forgotten once in their lane (or gone, or manoeuvring again)
    known = {*st.members, *(o[0] for o in st.outsiders)}
    st = replace(
        st,
        returning=tuple(
            (vid, home)
            for vid, home in st.returning
            if vid in known
            and not (st.active is not None and st.active.vehicle == vid)
            and (v := obs.vehicle(vid)) is not None
            and v.lane != home
        ),
    )
    # intruders: switch predecessors, with events
    intruders = dict(obs.intruders)
    old = dict(st.intruder_of)
    new: dict[str, str] = {}
    phase = st.phase.value
    for member in st.members:
        if member in intruders:
            new[member] = iid = intruders[member].id
            if old.get(member) != iid:
                why = f"intruder {iid} ahead: following it"
                events.append(Event(obs.t, member, phase, phase, why))
        elif member in old:
            why = f"intruder {old[member]} left: following the platoon again"
            events.append(Event(obs.t, member, phase, phase, why))
    st = replace(st, intruder_of=tuple(sorted(new.items())))
    if not reason:
        reason = _describe(st)
    return st, Decision(
        phase=st.phase,
        assignments=assignments(st, obs),
        reason=reason,
        events=tuple(events),
        rejected=tuple(rejected),
    )


def assignments(st: FsmState, obs: Observation) -> dict[str, Assignment]:
    """The communication matrix and centrelines of ``st`` (Section III.A)."""
    lane = obs.platoon_lane
    chain = [obs.leader, *st.members]
    out = {vid: Assignment(chain[i], 1, lane, 0, True) for i, vid in enumerate(st.members)}
    for vid, pred, own in st.outsiders:
        v = obs.vehicle(vid)
        out[vid] = Assignment(
            pred, 1, own if own is not None else (v.lane if v else lane), 0, False
        )
    req = st.active
    if req is not None and req.kind is Kind.CUT_IN and req.vehicle not in st.members:
        nxt = _member_after(st.members, req.behind)
        c = out[req.vehicle]
        if st.phase is Phase.GAP_GENERATION and nxt is not None:  # a_{c+1,c-1} = 1, 2 d0
            out[nxt] = replace(out[nxt], predecessor=c.predecessor, positions_apart=2)
        elif st.phase is Phase.LANE_CHANGING:  # a_{i,i-1} = 1: V_c moves to the platoon's lane
            out[req.vehicle] = replace(c, lane=lane, centreline_set=abs(c.lane - lane))
            if nxt is not None:
                out[nxt] = replace(out[nxt], predecessor=req.vehicle, positions_apart=1)
    if req is not None and req.kind is Kind.CUT_OUT and st.phase is Phase.LANE_CHANGING:
        if not st.left and req.target_lane is not None:  # matrix unchanged, new centreline
            out[req.vehicle] = replace(
                out[req.vehicle], lane=req.target_lane, centreline_set=abs(req.target_lane - lane)
            )
    for vid, home in st.returning:  # back to the lane of before an aborted manoeuvre
        v = obs.vehicle(vid)
        if vid in out and v is not None:
            out[vid] = replace(out[vid], lane=home, centreline_set=abs(v.lane - home))
    for member, intruder in st.intruder_of:
        if member in out:
            out[member] = replace(out[member], predecessor=intruder, positions_apart=1)
    return out


# -- helpers ---------------------------------------------------------------------------------
def _switch(
    st: FsmState, to: Phase, t: float, vehicle: str, reason: str, events: list[Event]
) -> tuple[FsmState, list[Event]]:
    events = [*events, Event(t, vehicle, st.phase.value, to.value, reason)]
    lc_started = t if to is Phase.LANE_CHANGING else st.lc_started
    return replace(st, phase=to, lc_started=lc_started), events


def _done(st: FsmState) -> FsmState:
    """``st`` with no manoeuvre in progress (after a completion or an abort)."""
    return replace(
        st,
        active=None,
        left=False,
        started=None,
        lc_started=None,
        origin=None,
        slot=None,
        gap_intruder=None,
    )


#: Tolerance of the supervisor's time comparisons [s].
_T_TOL = 1e-9


def _expired(st: FsmState, t: float, params: SafetyParams) -> tuple[str, float, float] | None:
    """The supervisor's timeout the active manoeuvre has exceeded at ``t``, if any.

    Returns ``(parameter name, elapsed [s], limit [s])``: the lane-changing phase's duration
    against ``lane_change_timeout`` while the lane changer is still crossing (the lateral
    motion UN R79 times: a merged cut-in or a cut-out that has left only waits for (20), which
    ``manoeuvre_timeout`` bounds), else the time since the manoeuvre left vehicle-following
    against ``manoeuvre_timeout``; ``None`` while both are within their limits (to
    :data:`_T_TOL`, so that a time summed from steps does not expire a limit it only meets).
    """
    if st.phase is Phase.LANE_CHANGING and st.lc_started is not None and not _crossed(st):
        elapsed = t - st.lc_started
        if elapsed > params.lane_change_timeout + _T_TOL:
            return "lane_change_timeout", elapsed, params.lane_change_timeout
    if st.started is not None:
        elapsed = t - st.started
        if elapsed > params.manoeuvre_timeout + _T_TOL:
            return "manoeuvre_timeout", elapsed, params.manoeuvre_timeout
    return None


def _unmet(detail: str) -> str:
    """What a timed-out manoeuvre was still waiting for."""
    return detail or "ready only at the deadline"


def _fault_of(st: FsmState, obs: Observation) -> str:
    """The faulted trucks among the members, outsiders and the lane changer (``''`` if none)."""
    ours = {*st.members, *(o[0] for o in st.outsiders)}
    return ", ".join(vid for vid, _ in obs.faulted if vid in ours)


def _crossed(st: FsmState) -> bool:
    """The lane changer's lateral motion is over: a cut-in merged, a cut-out has left."""
    req = st.active
    if req is None:
        return False
    return req.vehicle in st.members if req.kind is Kind.CUT_IN else st.left


def _cause(req: Request, t: float | None = None) -> str:
    """`` (<cause>)`` of a request that has one, else ``""``.

    At its start (``t`` [s]) a request that waited in the queue adds
    ``after <wait> s in the queue``.
    """
    wait = t - req.queued_at if t is not None and req.queued_at is not None else 0.0
    parts = [req.cause] if req.cause else []
    if wait > 1e-9:
        parts.append(f"after {wait:.2f} s in the queue")
    return f" ({', '.join(parts)})" if parts else ""


def _manoeuvre(req: Request) -> str:
    if req.kind is Kind.CUT_IN:
        return f"cut-in of {req.vehicle} behind {req.behind}"
    return f"cut-out of {req.vehicle} to lane {req.target_lane}"


def _overdue(st: FsmState, expired: tuple[str, float, float]) -> str:
    """``'<manoeuvre> not done after <elapsed> s (<parameter> <limit> s) in <phase>'``."""
    assert st.active is not None
    name, elapsed, limit = expired
    return (
        f"{_manoeuvre(st.active)} not done after {elapsed:.2f} s ({name} {limit} s) "
        f"in {st.phase.value}"
    )


def _abort(
    st: FsmState,
    obs: Observation,
    cause: str,
    detail: str,
    events: list[Event],
) -> tuple[FsmState, list[Event], str]:
    """Abort the active manoeuvre: vehicle-following with the assignments of before it.

    Only called before the lane changer has crossed, so the members are those of the start. A
    cut-in candidate follows its old slot again; the lane changer goes back to the lane it
    started from (``origin``; for a cut-out the platoon's lane, where every member is kept).
    The reason reads ``"abort: <cause>[: <detail>]"``.
    """
    req = st.active
    assert req is not None
    why = f"abort: {cause}: {detail}" if detail else f"abort: {cause}"
    outsiders = st.outsiders
    if req.kind is Kind.CUT_IN and st.slot is not None:
        outsiders = tuple((o[0], st.slot, o[2]) if o[0] == req.vehicle else o for o in outsiders)
    returning = st.returning
    veh = obs.vehicle(req.vehicle)
    if veh is not None and st.origin is not None and veh.lane != st.origin:
        returning = (*returning, (req.vehicle, st.origin))
    st = replace(st, outsiders=outsiders, returning=returning)
    st, events = _switch(st, Phase.VEHICLE_FOLLOWING, obs.t, req.vehicle, why, events)
    return _done(st), events, why


def _gap_intruder(
    st: FsmState,
    obs: Observation,
    behind_c: str | None,
    in_gap: Neighbour | None,
    params: SafetyParams,
    events: list[Event],
) -> tuple[FsmState, list[Event], str]:
    """An intruder in the gap being opened for the active cut-in: wait for it, then a new plan.

    ``in_gap`` is the foreign vehicle that V_{c+1} (``behind_c``, the member that drops back) has
    ahead of it in the platoon's lane, behind the slot's front member; at the platoon's rear
    (``behind_c`` None) the one the candidate has ahead of it in the platoon's lane, short of
    the slot's front member (a car that follows the platoon). An intruder's first
    instant there is an event (the cut-in waits up to ``gap_intruder_wait`` for the gap to
    clear), and so is a gap that clears. Once the gap has held an intruder (or one after another)
    for ``gap_intruder_wait``, the plan changes: the slot moves behind ``behind_c``
    (:func:`_move_slot`), with a ``"replan: "`` event, or, if ``behind_c`` has a manoeuvre of its
    own queued (it may not become the slot's front member), or at the platoon's rear (no member
    behind the slot can open a gap: the candidate would wait out ``manoeuvre_timeout`` and hold
    up the platoon's queue, measured in the corridor), the cut-in is aborted.

    Returns
    -------
    tuple
        The state, the events, and the reason of the new plan or the abort (``''`` if none).
    """
    req = st.active
    assert req is not None and req.kind is Kind.CUT_IN
    phase, what, wait = st.phase.value, _manoeuvre(req), params.gap_intruder_wait
    if in_gap is None:
        if st.gap_intruder is not None:
            iid, since = st.gap_intruder
            why = (f"{what}: intruder {iid} left the gap after {obs.t - since:.2f} s: "
                   "gap-generation goes on")  # fmt: skip
            events = [*events, Event(obs.t, req.vehicle, phase, phase, why)]
            st = replace(st, gap_intruder=None)
        return st, events, ""
    since = obs.t if st.gap_intruder is None else st.gap_intruder[1]
    held = obs.t - since
    where = (f"in the gap ({in_gap.gap:.1f} m ahead of {behind_c})" if behind_c is not None
             else f"in the rear slot ({in_gap.gap:.1f} m ahead of {req.vehicle})")  # fmt: skip
    if st.gap_intruder is None or st.gap_intruder[0] != in_gap.id:
        why = (
            f"{what}: intruder {in_gap.id} {where}: "
            f"waiting up to {max(wait - held, 0.0):.2f} s for it to leave (gap_intruder_wait "
            f"{wait:g} s)"
        )
        events = [*events, Event(obs.t, req.vehicle, phase, phase, why)]
    st = replace(st, gap_intruder=(in_gap.id, since))
    if held < wait - _T_TOL:
        return st, events, ""
    stayed = f"intruder {in_gap.id} stayed in the gap {held:.2f} s (gap_intruder_wait {wait:g} s)"
    if behind_c is None:
        stayed = stayed.replace("in the gap", "in the rear slot")
        cannot = "at the platoon's rear no member can open a gap"
        return _abort(st, obs, f"{what}: {stayed}", cannot, events)
    if behind_c in {r.vehicle for r in st.queue}:
        cannot = f"the slot cannot move behind {behind_c}, which has a manoeuvre of its own queued"
        return _abort(st, obs, f"{what}: {stayed}", cannot, events)
    st = _move_slot(st, behind_c, obs.t)
    after = _member_after(st.members, behind_c)
    opens = f"{after} opens the gap" if after is not None else "at the back of the platoon"
    why = f"replan: {what}: {stayed}; slot moved behind {behind_c}, {opens}"
    return st, [*events, Event(obs.t, req.vehicle, phase, phase, why)], why


def _in_rear_slot(obs: Observation, req: Request, members: tuple[str, ...]) -> Neighbour | None:
    """The foreign vehicle in a rear slot, or None.

    Ahead of the candidate in the target lane, short of the slot's front vehicle
    (``req.behind``, if observed).
    """
    lead, me = obs.target_leader, obs.vehicle(req.vehicle)
    front = obs.vehicle(req.behind or obs.leader)
    if lead is None or me is None or front is None or lead.id in {*members, obs.leader}:
        return None
    short = front.s - me.s - 0.5 * (front.length + me.length)  # the candidate to that vehicle
    return lead if lead.gap < short else None


def _move_slot(st: FsmState, behind: str, t: float) -> FsmState:
    """The active cut-in's slot moved behind member ``behind``: a new plan from ``t`` on.

    The candidate tracks the new slot in its own lane, the manoeuvre's clock restarts, and
    ``slot`` (the candidate's slot before the request, which an abort restores) is kept.
    """
    req = st.active
    assert req is not None and req.kind is Kind.CUT_IN
    outsiders = tuple((o[0], behind, o[2]) if o[0] == req.vehicle else o for o in st.outsiders)
    return replace(st, active=replace(req, behind=behind), outsiders=outsiders, started=t,
                   gap_intruder=None)  # fmt: skip


def _complete(
    st: FsmState,
    obs: Observation,
    cause: str,
    e_x_s: float,
    e_y_s: float,
    params: SafetyParams,
    events: list[Event],
    *,
    prefix: str = "timeout",
) -> tuple[FsmState, list[Event], str]:
    """Complete the active manoeuvre early: its lane changer is already in its target lane.

    On a timeout, or when a fault stops the manoeuvre (``prefix`` ``"fault"``). A cut-in
    candidate becomes a member behind ``behind``; a cut-out member leaves the platoon (its
    follower closes up). The reason says what was still unmet.
    """
    req = st.active
    assert req is not None
    veh = obs.vehicle(req.vehicle)
    target = _target_lane(req, obs)
    if req.kind is Kind.CUT_IN:
        if req.vehicle not in st.members:
            st = _merge(st, req)
        after = _member_after(st.members, req.vehicle)
        pending = _outside_20(obs, [v for v in (req.vehicle, after) if v], e_x_s, e_y_s)
    elif not st.left:  # crossed, not yet near the target centreline: it leaves now
        e_y = veh.e_y if veh is not None else math.nan
        pending = (
            f"lateral error of {req.vehicle} {e_y:.2f} m, |e_y| > leave_tolerance "
            f"{params.leave_tolerance} m"
        )
        st = _leave(st, req, obs)
    else:
        pred = next(o[1] for o in st.outsiders if o[0] == req.vehicle)
        after = _member_after(st.members, pred)
        pending = _outside_20(obs, [v for v in (req.vehicle, after) if v], e_x_s, e_y_s)
    why = (
        f"{prefix}: {cause}; {req.vehicle} already in its target lane {target}: "
        f"completed, not aborted; {pending or '(20) not confirmed yet'}"
    )
    st, events = _switch(st, Phase.VEHICLE_FOLLOWING, obs.t, req.vehicle, why, events)
    return _done(st), events, why


def _target_lane(req: Request, obs: Observation) -> int:
    """The lane the manoeuvre's truck changes to: the platoon's for a cut-in."""
    if req.kind is Kind.CUT_OUT and req.target_lane is not None:
        return req.target_lane
    return obs.platoon_lane


def _merge(st: FsmState, req: Request) -> FsmState:
    """A cut-in candidate becomes a member, behind ``req.behind``."""
    return replace(
        st,
        members=_insert_after(st.members, req.behind, req.vehicle),
        outsiders=tuple(o for o in st.outsiders if o[0] != req.vehicle),
    )


def _leave(st: FsmState, req: Request, obs: Observation) -> FsmState:
    """A cut-out member leaves: an outsider that keeps following its old predecessor."""
    pred = _member_before(st.members, req.vehicle, obs.leader)
    return replace(
        st,
        members=tuple(m for m in st.members if m != req.vehicle),
        outsiders=(*st.outsiders, (req.vehicle, pred, _target_lane(req, obs))),
    )


#: How far behind its slot a truck held at its speed cap may be for (20) to hold all the same
#: [m]: a shortfall it cannot close, not a gap still to drive (the soak of README's "Batch
#: studies" found cut-in trucks 41 and 51 m behind their slots, beside the member behind, that
#: began their lane change there and collided when this had no bound).
CAPPED_SHORTFALL_MAX = 2.0


def _capped(v: VehicleObs, e_x_s: float) -> bool:
    """Whether ``v`` is held at its cap behind its slot by more than e_x^s, but little (20)."""
    return v.at_cap and e_x_s < v.e_x <= CAPPED_SHORTFALL_MAX


def _cap_note(obs: Observation, vids: list[str], e_x_s: float) -> str:
    """``"; V3 0.75 m behind its spacing, held at its speed cap"`` for each such truck."""
    out = [
        f"; {v.id} {v.e_x:.2f} m behind its spacing, held at its speed cap"
        for vid in vids
        if (v := obs.vehicle(vid)) is not None and _capped(v, e_x_s)
    ]
    return "".join(out)


def _outside_20(obs: Observation, vids: list[str], e_x_s: float, e_y_s: float) -> str:
    """Which errors of ``vids`` are outside the switching set (20), with figures ('' if none)."""
    out = []
    for vid in vids:
        v = obs.vehicle(vid)
        if v is None:
            out.append(f"{vid} not observed")
            continue
        for name, what, e, tol in (
            ("e_x", "spacing", v.e_x, e_x_s),
            ("e_y", "lateral", v.e_y, e_y_s),
        ):
            if e > tol and not (name == "e_x" and _capped(v, e_x_s)):  # (20) holds all the same
                out.append(f"{what} error of {vid} {e:.2f} m > {name}^s {tol} m")
            elif e < -tol:
                out.append(f"{what} error of {vid} {e:.2f} m < -{name}^s -{tol} m")
    return "; ".join(out)


def _lane_detail(obs: Observation, vid: str, target: int) -> str:
    """Where a lane changer that has not crossed into lane ``target`` is."""
    v = obs.vehicle(vid)
    if v is None:
        return f"{vid} not observed"
    return f"{vid} still in lane {v.lane}, {abs(v.e_y):.2f} m from the centreline of lane {target}"


def _member_after(members: tuple[str, ...], vid: str | None) -> str | None:
    if vid is None:
        return None
    if vid not in members:
        return members[0] if members else None  # behind the leader: the first member
    i = members.index(vid)
    return members[i + 1] if i + 1 < len(members) else None


def _member_before(members: tuple[str, ...], vid: str, leader: str) -> str:
    i = members.index(vid)
    return members[i - 1] if i > 0 else leader


def _insert_after(members: tuple[str, ...], behind: str | None, vid: str) -> tuple[str, ...]:
    rest = [m for m in members if m != vid]
    if behind is None or behind not in rest:
        return (vid, *rest)  # behind the leader
    i = rest.index(behind)
    return (*rest[: i + 1], vid, *rest[i + 1 :])


def _refusal(st: FsmState, queue: list[Request], req: Request, obs: Observation) -> str:
    """Why ``req`` is refused ('' if accepted)."""
    busy = [r.vehicle for r in ([st.active] if st.active else []) + queue]
    candidates = {o[0] for o in st.outsiders if o[2] is None}
    if req.vehicle in busy:
        return f"{req.vehicle} already has a manoeuvre in progress or queued"
    if req.kind is Kind.CUT_IN:
        if req.vehicle in st.members:
            return f"{req.vehicle} is already a member of the platoon"
        if req.vehicle not in candidates:
            return f"{req.vehicle} is not a controlled truck that can cut in"
        if req.behind is None or (req.behind not in st.members and req.behind != obs.leader):
            return f"cut-in behind {req.behind!r}: not a member of the platoon"
        if req.behind in busy:
            return f"cut-in behind {req.behind}, which has a manoeuvre of its own"
    else:
        if req.vehicle not in st.members:
            return f"{req.vehicle} is not a member of the platoon"
        if req.target_lane is None or req.target_lane == obs.platoon_lane:
            return f"cut-out of {req.vehicle}: target lane must differ from the platoon's"
    return ""


def _target_safe(obs: Observation, vid: str, params: SafetyParams) -> tuple[bool, str]:
    """Whether the target lane's gaps ahead of and behind ``vid`` are safe (and why not)."""
    v = obs.vehicle(vid)
    if v is None:
        return False, f"{vid} not observed"
    problems = []
    lead, follow = obs.target_leader, obs.target_follower
    if lead is not None:
        need = params.safe_distance(v.v, lead.v)
        if lead.gap < need:
            problems.append(f"gap {lead.gap:.1f} m to {lead.id} ahead < {need:.1f} m")
    if follow is not None:
        need = params.safe_distance(follow.v, v.v)
        if follow.gap < need:
            problems.append(f"gap {follow.gap:.1f} m to {follow.id} behind < {need:.1f} m")
    if problems:
        return False, "target lane not safe: " + "; ".join(problems)
    return True, ""


def _describe(st: FsmState) -> str:
    if st.active is None:
        return "vehicle-following"
    return f"{st.phase.value}: {st.active.kind.value} of {st.active.vehicle}"


__all__ = [
    "Assignment",
    "Decision",
    "Event",
    "FsmState",
    "Kind",
    "Neighbour",
    "Observation",
    "Phase",
    "Request",
    "SafetyParams",
    "VehicleObs",
    "initial_state",
    "step",
]
