"""Tests of the decision layer (``controllers.decision``): the FSM of Section III (Fig. 4).

Covered: every transition of Fig. 4 for cut-in and cut-out with the manoeuvring truck at the
front (right behind V0), in the middle and at the back of the platoon; the communication matrix
(predecessor, positions apart, lane, centreline set, membership) in each phase; the switching set
(20) at its boundary; gating of lane changes by the target lane's gaps (``safe_distance``);
intruders; request queueing and rejection (Remark 2); the supervisor (manoeuvre and lane-change
timeouts: abort with a reason back to the assignments of before, or completion once the lane
changer has crossed); and hypothesis properties over random observation sequences, with short
timeouts among them (one predecessor each, no cycles, predecessors ahead, the cut-in vehicle
nobody's predecessor before lane-changing, no VF -> LC for a cut-in, events match phase changes,
no manoeuvre outlives its timeouts, aborts restore the assignments of before).

Errors e_x, e_y in an observation are measured against the previous decision's assignment (the
caller computes them); here they are written directly into the observation.

Bumpless transfer is the control layer's job, not the FSM's: not tested here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controllers.decision import (
    Assignment,
    Decision,
    Event,
    FsmState,
    Kind,
    Neighbour,
    Observation,
    Phase,
    Request,
    SafetyParams,
    VehicleObs,
    _manoeuvre,
    assignments,
    initial_state,
    step,
)
from controllers.errors import ParameterError

VF = Phase.VEHICLE_FOLLOWING
GG = Phase.GAP_GENERATION
LC = Phase.LANE_CHANGING

LEADER = "V0"
PL = 1  # the platoon's lane
SIDE = 0  # the candidate's lane and the cut-out target lane
MEMBERS = ("V1", "V2", "V3")
SPEED = 20.0  # [m/s]

IN_20 = (0.0, 0.0)  # (e_x, e_y) inside (20)
EX_OUT = (3.0, 0.0)  # spacing error outside (20)
EY_OUT = (0.0, 1.5)  # lateral error outside (20)


# --- a tiny driver around step() ---------------------------------------------------------------


#: The lane-change gating these tests were written for (stricter than the defaults): braking at
#: 3 m/s^2, a 1 s time gap, 5 m margin; the formula is the same.
CLASSIC = SafetyParams(deceleration=3.0, time_gap=1.0, margin=5.0)


@dataclass
class Sim:
    """Holds the FSM state and the world's persistent lanes/errors/speeds; one step per call."""

    members: tuple[str, ...] = MEMBERS
    candidates: tuple[tuple[str, str], ...] = ()
    platoon_lane: int = PL
    params: SafetyParams | None = None  # None: CLASSIC
    state: FsmState = field(init=False)
    lanes: dict[str, int] = field(init=False)
    errors: dict[str, tuple[float, float]] = field(init=False)
    speeds: dict[str, float] = field(init=False)
    t: float = 0.0
    capped: set[str] = field(default_factory=set)  # trucks held at their speed cap
    e_x_max: float = math.inf  # the outer loop's (22), passed to step()

    def __post_init__(self) -> None:
        self.state = initial_state(self.members, self.candidates)
        trucks = [*self.members, *(c for c, _ in self.candidates)]
        self.lanes = {m: self.platoon_lane for m in self.members}
        self.lanes |= {c: SIDE for c, _ in self.candidates}
        self.errors = dict.fromkeys(trucks, IN_20)
        self.speeds = dict.fromkeys(trucks, SPEED)

    def obs(self, **kw: object) -> Observation:
        vehicles = tuple(
            VehicleObs(
                vid,
                500.0 - 25.0 * i,
                self.speeds[vid],
                self.lanes[vid],
                *self.errors[vid],
                at_cap=vid in self.capped,
            )
            for i, vid in enumerate(self.lanes)
        )
        return Observation(
            t=self.t, leader=LEADER, platoon_lane=self.platoon_lane, vehicles=vehicles, **kw
        )

    def step(
        self,
        *requests: Request,
        lanes: dict[str, int] | None = None,
        errors: dict[str, tuple[float, float]] | None = None,
        **kw: object,
    ) -> Decision:
        self.lanes |= lanes or {}
        self.errors |= errors or {}
        self.state, d = step(
            self.state, self.obs(requests=requests, **kw), (self.params or CLASSIC),
            e_x_max=self.e_x_max,
        )  # fmt: skip
        self.t += 0.05
        return d


def cut_in(vehicle: str = "C", behind: str = "V1") -> Request:
    return Request(Kind.CUT_IN, vehicle, behind=behind)


def cut_out(vehicle: str = "V2", target_lane: int | None = SIDE) -> Request:
    return Request(Kind.CUT_OUT, vehicle, target_lane=target_lane)


def chain(members: tuple[str, ...], lane: int = PL) -> dict[str, Assignment]:
    """Vehicle-following: a_{i,i-1} = 1, everyone on the platoon's centreline."""
    preds = (LEADER, *members)
    return {m: Assignment(preds[i], 1, lane, 0, True) for i, m in enumerate(members)}


def phase_events(d: Decision) -> list[tuple[str, str, str]]:
    return [(e.vehicle, e.from_phase, e.to_phase) for e in d.events if e.from_phase != e.to_phase]


# Positions of the manoeuvring truck: (name, V_{c-1}, V_{c+1}) in MEMBERS = V1, V2, V3.
CUT_IN_SLOTS = [
    pytest.param("V0", "V1", ("C", "V1", "V2", "V3"), id="front"),
    pytest.param("V1", "V2", ("V1", "C", "V2", "V3"), id="middle"),
    pytest.param("V3", None, ("V1", "V2", "V3", "C"), id="back"),
]
CUT_OUT_SLOTS = [
    pytest.param("V1", "V0", "V2", id="front"),
    pytest.param("V2", "V1", "V3", id="middle"),
    pytest.param("V3", "V2", None, id="back"),
]


def sim_in(phase: Phase, behind: str) -> Sim:
    """A cut-in of C behind ``behind`` driven to ``phase`` (GG or LC)."""
    sim = Sim(candidates=(("C", behind),))
    assert sim.step(cut_in("C", behind)).phase is GG
    if phase is LC:
        assert sim.step().phase is LC
    return sim


# --- initial state and vehicle-following -------------------------------------------------------


def test_initial_state_is_vehicle_following_with_the_chain_matrix() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    assert sim.state.phase is VF
    assert sim.state.members == MEMBERS
    d = sim.step()
    assert d.phase is VF
    assert d.events == () and d.rejected == ()
    assert d.reason == "vehicle-following"
    # the candidate tracks its future slot: it follows V1, in its own lane, not a member
    assert d.assignments == chain(MEMBERS) | {"C": Assignment("V1", 1, SIDE, 0, False)}
    assert d.predecessor_of("V3") == "V2"
    # assignments() of the state is what step() returned
    assert assignments(sim.state, sim.obs()) == d.assignments


def test_vehicle_following_stays_without_requests_whatever_the_errors() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    for errs in (IN_20, EX_OUT, EY_OUT, (-40.0, 3.0)):
        d = sim.step(errors=dict.fromkeys(MEMBERS, errs))
        assert d.phase is VF and d.events == ()


def test_initial_state_refuses_duplicate_members() -> None:
    with pytest.raises(ParameterError):
        initial_state(("V1", "V2", "V1"))


def test_initial_state_refuses_a_candidate_that_is_a_member() -> None:
    with pytest.raises(ParameterError):
        initial_state(("V1", "V2"), (("V2", "V1"),))


# --- cut-in: every transition and the matrix in each phase -------------------------------------


@pytest.mark.parametrize(("behind", "nxt", "final"), CUT_IN_SLOTS)
def test_cut_in_vf_to_gg_on_the_request(behind: str, nxt: str | None, final: tuple) -> None:
    sim = Sim(candidates=(("C", behind),))
    d = sim.step(cut_in("C", behind))
    assert d.phase is GG
    assert phase_events(d) == [("C", "vehicle-following", "gap-generation")]
    assert "C" in d.events[0].reason and behind in d.events[0].reason
    expected = chain(MEMBERS) | {"C": Assignment(behind, 1, SIDE, 0, False)}
    if nxt is not None:  # a_{c+1,c-1} = 1 at twice the spacing
        expected[nxt] = Assignment(behind, 2, PL, 0, True)
    assert d.assignments == expected
    assert sim.state.active == cut_in("C", behind)
    assert sim.state.members == MEMBERS


def test_cut_in_never_goes_vf_to_lc_even_if_everything_is_ready() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    d = sim.step(cut_in(), lanes={"C": PL})  # already in the lane, (20) everywhere, no traffic
    assert d.phase is GG


@pytest.mark.parametrize("who", ["C", "V2"])
@pytest.mark.parametrize("bad", [EX_OUT, EY_OUT, (-0.51, 0.0), (0.0, -0.051)])
def test_cut_in_gg_waits_for_20_of_vc_and_vc_plus_1(who: str, bad: tuple) -> None:
    sim = sim_in(GG, "V1")
    sim.errors[who] = bad
    for _ in range(3):
        d = sim.step()
        assert d.phase is GG and phase_events(d) == []
        assert d.reason == f"waiting for (20): {who}"
    sim.errors[who] = IN_20
    d = sim.step()
    assert d.phase is LC
    assert phase_events(d) == [("C", "gap-generation", "lane-changing")]


def test_cut_in_gg_reason_names_both_waiting_vehicles() -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(errors={"C": EX_OUT, "V2": EY_OUT})
    assert d.reason == "waiting for (20): C, V2"


def test_cut_in_gg_ignores_the_20_of_other_members() -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(errors={"V1": EX_OUT, "V3": EX_OUT})
    assert d.phase is LC


def test_cut_in_at_the_back_waits_only_for_vc() -> None:
    sim = sim_in(GG, "V3")
    assert sim.step(errors={"C": EX_OUT}).phase is GG
    assert sim.step(errors={"C": IN_20, "V1": EX_OUT, "V2": EX_OUT}).phase is LC


@pytest.mark.parametrize(("behind", "nxt", "final"), CUT_IN_SLOTS)
def test_cut_in_gg_to_lc_and_the_lc_matrix(behind: str, nxt: str | None, final: tuple) -> None:
    sim = sim_in(GG, behind)
    d = sim.step()
    assert d.phase is LC
    assert phase_events(d) == [("C", "gap-generation", "lane-changing")]
    # V_c: same predecessor, the platoon's centreline, one lane to change; a_{c+1,c} = 1
    expected = chain(MEMBERS) | {"C": Assignment(behind, 1, PL, 1, False)}
    if nxt is not None:
        expected[nxt] = Assignment("C", 1, PL, 0, True)
    assert d.assignments == expected


@pytest.mark.parametrize(("behind", "nxt", "final"), CUT_IN_SLOTS)
def test_cut_in_lc_to_vf(behind: str, nxt: str | None, final: tuple) -> None:
    sim = sim_in(LC, behind)
    # still in its own lane, even with (20) against the platoon's centreline: stays
    d = sim.step()
    assert d.phase is LC and d.reason == "C changing lanes"
    # in the platoon's lane but not yet on its centreline: stays
    d = sim.step(lanes={"C": PL}, errors={"C": (0.0, 1.2)})
    assert d.phase is LC
    assert "C" not in sim.state.members
    # in the lane and (20) for V_c and V_{c+1}: vehicle-following with V_c a member, in order
    d = sim.step(errors={"C": IN_20})
    assert d.phase is VF
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]
    assert sim.state.members == final
    assert sim.state.active is None
    assert d.assignments == chain(final)
    assert sim.state.outsiders == ()


@pytest.mark.parametrize(("behind", "nxt"), [("V0", "V1"), ("V1", "V2")])
def test_cut_in_lc_waits_for_the_follower_after_merging(behind: str, nxt: str) -> None:
    sim = sim_in(LC, behind)
    d = sim.step(lanes={"C": PL}, errors={nxt: EX_OUT})
    assert d.phase is LC
    assert d.reason == f"waiting for (20): {nxt}"
    assert "C" in sim.state.members  # merged, the platoon waits for V_{c+1}
    assert d.assignments["C"].member and d.assignments[nxt].predecessor == "C"
    d = sim.step(errors={nxt: IN_20})
    assert d.phase is VF
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]


def test_cut_in_lane_changing_from_two_lanes_away() -> None:
    sim = Sim(candidates=(("C", "V1"),), platoon_lane=2)
    sim.lanes |= dict.fromkeys(MEMBERS, 2)
    sim.step(cut_in())
    d = sim.step()
    assert d.phase is LC
    assert d.assignments["C"] == Assignment("V1", 1, 2, 2, False)


def test_cut_in_behind_a_member_other_than_the_candidates_slot() -> None:
    sim = Sim(candidates=(("C", "V3"),))  # slot: behind V3
    d = sim.step(cut_in("C", "V1"))  # asked to cut in behind V1
    assert d.phase is GG
    assert d.assignments["V2"] == Assignment("V1", 2, PL, 0, True)
    assert d.assignments["C"].predecessor == "V1"


# --- cut-out: every transition and the matrix in each phase ------------------------------------


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_vf_to_lc_directly_when_the_target_lane_is_safe(
    vc: str, prev: str, nxt: str | None
) -> None:
    sim = Sim()
    d = sim.step(cut_out(vc))
    assert d.phase is LC
    assert phase_events(d) == [(vc, "vehicle-following", "lane-changing")]
    assert "target lane safe" in d.events[0].reason
    # matrix unchanged; V_c's centreline is the target lane (one lane away)
    assert d.assignments == chain(MEMBERS) | {vc: Assignment(prev, 1, SIDE, 1, True)}


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_lc_matrix_unchanged_until_vc_is_in_the_target_lane(
    vc: str, prev: str, nxt: str | None
) -> None:
    sim = Sim()
    sim.step(cut_out(vc))
    expected = chain(MEMBERS) | {vc: Assignment(prev, 1, SIDE, 1, True)}
    for lane, errs in [
        (PL, IN_20),  # still nearest to the platoon's centreline
        (PL, EX_OUT),
        (PL, (0.0, 3.5)),
        (SIDE, (0.0, 1.7)),  # nearest to the target centreline, not yet within leave_tolerance
        (SIDE, (0.0, -0.51)),
    ]:
        d = sim.step(lanes={vc: lane}, errors={vc: errs})
        assert d.phase is LC and d.events == ()
        assert d.reason == f"{vc} changing lanes"
        assert d.assignments == expected
    assert vc in sim.state.members


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_vc_leaves_then_lc_to_vf(vc: str, prev: str, nxt: str | None) -> None:
    sim = Sim()
    sim.step(cut_out(vc))
    # V_c reaches the target lane (near, not yet on, its centreline): V_{c+1} follows V_{c-1}
    d = sim.step(lanes={vc: SIDE}, errors={vc: (0.0, 0.3)})
    assert d.phase is LC
    assert [(e.vehicle, e.from_phase, e.to_phase) for e in d.events] == [
        (vc, "lane-changing", "lane-changing")
    ]
    assert "left" in d.events[0].reason
    rest = tuple(m for m in MEMBERS if m != vc)
    assert sim.state.members == rest
    assert d.assignments == chain(rest) | {vc: Assignment(prev, 1, SIDE, 0, False)}
    if nxt is not None:
        assert d.assignments[nxt].predecessor == prev
    # (20) for V_c (and for V_{c+1}): back to vehicle-following
    if nxt is not None:
        d = sim.step(errors={vc: IN_20, nxt: EX_OUT})
        assert d.phase is LC and d.reason == "waiting for (20)"
    d = sim.step(errors={vc: IN_20} | ({nxt: IN_20} if nxt else {}))
    assert d.phase is VF
    assert phase_events(d) == [(vc, "lane-changing", "vehicle-following")]
    assert sim.state.active is None and not sim.state.left
    # the truck that cut out keeps following its old predecessor in its lane, not a member
    assert d.assignments == chain(rest) | {vc: Assignment(prev, 1, SIDE, 0, False)}
    d = sim.step()
    assert d.phase is VF and d.events == ()


def test_cut_out_lc_waits_for_vc_20_in_the_target_lane() -> None:
    sim = Sim()
    sim.step(cut_out("V2"))
    sim.step(lanes={"V2": SIDE}, errors={"V2": (0.0, 0.3)})
    assert "V2" not in sim.state.members
    for bad in (EY_OUT, EX_OUT, (0.0, -0.06)):
        d = sim.step(errors={"V2": bad})
        assert d.phase is LC and d.reason == "waiting for (20)"
    assert sim.step(errors={"V2": IN_20}).phase is VF


@pytest.mark.parametrize(
    ("tol", "e_y", "leaves"),
    [(0.5, 0.5, True), (0.5, -0.5, True), (0.5, 0.6, False), (2.0, 1.9, True)],
)
def test_cut_out_leave_tolerance(tol: float, e_y: float, leaves: bool) -> None:
    sim = Sim(params=SafetyParams(leave_tolerance=tol))
    sim.step(cut_out("V2"))
    d = sim.step(lanes={"V2": SIDE}, errors={"V2": (0.0, e_y)})
    assert ("V2" not in sim.state.members) is leaves
    assert d.assignments["V3"].predecessor == ("V1" if leaves else "V2")


def test_cut_out_by_two_lanes() -> None:
    sim = Sim(platoon_lane=0)
    sim.lanes |= dict.fromkeys(MEMBERS, 0)
    d = sim.step(cut_out("V2", target_lane=2))
    assert d.phase is LC
    assert d.assignments["V2"] == Assignment("V1", 1, 2, 2, True)
    d = sim.step(lanes={"V2": 1}, errors={"V2": (0.0, 3.5)})  # the lane in between: not left
    assert d.phase is LC and "V2" in sim.state.members
    d = sim.step(lanes={"V2": 2}, errors={"V2": (0.0, -0.4)})
    assert "V2" not in sim.state.members
    assert d.assignments["V3"].predecessor == "V1"
    assert d.assignments["V2"] == Assignment("V1", 1, 2, 0, False)


def test_cut_out_does_not_finish_on_stale_errors_of_the_follower() -> None:
    sim = Sim()
    sim.step(cut_out("V2"))
    # V2 in the target lane on its centreline; V3 is in (20) w.r.t. V2 (the old assignment)
    d = sim.step(lanes={"V2": SIDE}, errors={"V2": IN_20, "V3": IN_20})
    assert d.assignments["V3"].predecessor == "V1"  # reassigned at this very step
    assert d.phase is LC  # its error w.r.t. V1 has not been measured yet


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_vf_to_gg_while_unsafe_then_lc(vc: str, prev: str, nxt: str | None) -> None:
    sim = Sim()
    d = sim.step(cut_out(vc), target_follower=Neighbour("car7", 10.0, SPEED))
    assert d.phase is GG
    assert phase_events(d) == [(vc, "vehicle-following", "gap-generation")]
    assert "gap 10.0 m to car7 behind < 25.0 m" in d.events[0].reason
    for _ in range(3):
        d = sim.step(target_follower=Neighbour("car7", 24.9, SPEED))
        assert d.phase is GG and d.events == ()
        assert d.reason == "target lane not safe: gap 24.9 m to car7 behind < 25.0 m"
        assert d.assignments == chain(MEMBERS)  # matrix and centrelines unchanged in GG
    d = sim.step(target_follower=Neighbour("car7", 25.0, SPEED))
    assert d.phase is LC
    assert phase_events(d) == [(vc, "gap-generation", "lane-changing")]
    assert d.assignments[vc] == Assignment(prev, 1, SIDE, 1, True)


def test_cut_out_unsafe_reason_is_in_the_decision_on_the_first_step() -> None:
    sim = Sim()
    d = sim.step(cut_out("V2"), target_leader=Neighbour("car7", 3.0, SPEED))
    assert d.phase is GG
    assert "car7" in d.reason and "gap" in d.reason


# --- (20) at its boundary ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("err", "inside"),
    [
        ((0.5, 0.05), True),
        ((-0.5, -0.05), True),
        ((math.nextafter(0.5, 1.0), 0.0), False),
        ((0.0, math.nextafter(0.05, 1.0)), False),
        ((math.nextafter(-0.5, -1.0), 0.0), False),
    ],
)
def test_switching_set_20_boundary(err: tuple[float, float], inside: bool) -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(errors={"C": err, "V2": err})
    assert (d.phase is LC) is inside


def test_switching_set_20_tolerances_are_parameters() -> None:
    sim = sim_in(GG, "V1")
    o = sim.obs()
    o = Observation(
        t=o.t,
        leader=o.leader,
        platoon_lane=o.platoon_lane,
        vehicles=tuple(
            VehicleObs(v.id, v.s, v.v, v.lane, 0.9, 0.09) if v.id in ("C", "V2") else v
            for v in o.vehicles
        ),
    )
    _, d = step(sim.state, o)
    assert d.phase is GG
    _, d = step(sim.state, o, e_x_s=1.0, e_y_s=0.1)
    assert d.phase is LC


# --- safe lane changes in traffic --------------------------------------------------------------


@pytest.mark.parametrize(
    ("params", "v_rear", "v_front", "expected"),
    [
        (CLASSIC, 20.0, 20.0, 25.0),  # time gap 1 s * 20 + 5 m
        (CLASSIC, 20.0, 15.0, (400 - 225) / 6 + 20 + 5),  # rear faster: braking term
        (CLASSIC, 15.0, 20.0, 20.0),  # rear slower: no braking term
        (CLASSIC, 0.0, 0.0, 5.0),  # standstill margin
        (SafetyParams(deceleration=5.0, time_gap=0.5, margin=2.0), 30.0, 10.0, 80 + 15 + 2),
        (SafetyParams(deceleration=3.0, time_gap=0.0, margin=0.0), 25.0, 20.0, 37.5),
    ],
)
def test_safe_distance_formula(
    params: SafetyParams, v_rear: float, v_front: float, expected: float
) -> None:
    assert params.safe_distance(v_rear, v_front) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "kw",
    [
        {"leave_tolerance": 0.0},
        {"leave_tolerance": -0.5},
        {"deceleration": 0.0},
        {"deceleration": -3.0},
        {"deceleration": math.nan},
        {"time_gap": -0.1},
        {"margin": -1.0},
        {"margin": math.inf},
        {"gap_intruder_wait": -0.1},
        {"gap_intruder_wait": math.inf},
    ],
)
def test_safety_params_are_validated(kw: dict) -> None:
    with pytest.raises(ParameterError):
        SafetyParams(**kw)


@pytest.mark.parametrize("side", ["target_leader", "target_follower"])
def test_cut_in_waits_in_gg_for_a_safe_gap(side: str) -> None:
    word = "ahead" if side == "target_leader" else "behind"
    sim = sim_in(GG, "V1")
    for gap in (0.0, 12.0, 24.99):
        d = sim.step(**{side: Neighbour("car7", gap, SPEED)})
        assert d.phase is GG and d.events == ()
        assert d.reason == f"target lane not safe: gap {gap:.1f} m to car7 {word} < 25.0 m"
    d = sim.step(**{side: Neighbour("car7", 25.0, SPEED)})  # exactly the safe distance
    assert d.phase is LC


def test_cut_in_gap_reason_names_both_sides() -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(
        target_leader=Neighbour("carA", 5.0, SPEED), target_follower=Neighbour("carB", 6.0, SPEED)
    )
    assert d.phase is GG
    assert "carA ahead" in d.reason and "carB behind" in d.reason


def test_cut_in_waits_for_20_before_looking_at_the_gap() -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(errors={"V2": EX_OUT}, target_leader=Neighbour("car7", 1.0, SPEED))
    assert d.reason == "waiting for (20): V2"


def test_safe_gap_uses_the_lane_changers_speed_on_each_side() -> None:
    sim = sim_in(GG, "V1")
    sim.speeds["C"] = 25.0
    need_ahead = CLASSIC.safe_distance(25.0, 20.0)  # C is the rear vehicle: 67.5 m
    assert need_ahead == pytest.approx(67.5)
    d = sim.step(target_leader=Neighbour("car7", 67.0, 20.0))
    assert d.phase is GG and "< 67.5 m" in d.reason
    # behind: the follower (rear) is slower than C: only the time gap and the margin
    need_behind = CLASSIC.safe_distance(20.0, 25.0)
    d = sim.step(target_follower=Neighbour("car8", need_behind - 0.01, 20.0))
    assert d.phase is GG and "car8 behind" in d.reason
    d = sim.step(
        target_leader=Neighbour("car7", 67.5, 20.0),
        target_follower=Neighbour("car8", need_behind, 20.0),
    )
    assert d.phase is LC


def test_custom_safety_params_are_used() -> None:
    sim = sim_in(GG, "V1")
    sim.params = SafetyParams(time_gap=0.0, margin=1.0)
    assert sim.step(target_leader=Neighbour("car7", 2.0, SPEED)).phase is LC


def test_lane_changing_is_not_aborted_by_traffic() -> None:
    """Fig. 4 has no LC -> GG edge: the gap is checked only at the switch (documented here)."""
    sim = sim_in(LC, "V1")
    d = sim.step(target_leader=Neighbour("car7", 0.0, SPEED))
    assert d.phase is LC


# --- intruders ---------------------------------------------------------------------------------


def test_intruder_becomes_the_predecessor_then_leaves() -> None:
    sim = Sim()
    d = sim.step(intruders=(("V2", Neighbour("car9", 8.0, 19.0)),))
    assert d.phase is VF
    assert d.assignments["V2"] == Assignment("car9", 1, PL, 0, True)
    assert d.assignments["V3"].predecessor == "V2"
    assert [(e.vehicle, e.from_phase, e.to_phase) for e in d.events] == [
        ("V2", "vehicle-following", "vehicle-following")
    ]
    assert "car9" in d.events[0].reason
    assert sim.state.intruder_of == (("V2", "car9"),)
    d = sim.step(intruders=(("V2", Neighbour("car9", 9.0, 19.0)),))  # still there: no event
    assert d.events == () and d.assignments["V2"].predecessor == "car9"
    d = sim.step(intruders=(("V2", Neighbour("car5", 9.0, 19.0)),))  # another one
    assert [e.vehicle for e in d.events] == ["V2"] and "car5" in d.events[0].reason
    d = sim.step()  # gone
    assert d.assignments == chain(MEMBERS)
    assert [e.vehicle for e in d.events] == ["V2"]
    assert "car5" in d.events[0].reason and "left" in d.events[0].reason
    assert sim.state.intruder_of == ()
    assert sim.step().events == ()


def test_intruder_ahead_of_the_first_member_and_several_at_once() -> None:
    sim = Sim()
    d = sim.step(
        intruders=(("V1", Neighbour("carA", 5.0, SPEED)), ("V3", Neighbour("carB", 5.0, SPEED)))
    )
    assert d.assignments["V1"].predecessor == "carA"
    assert d.assignments["V3"].predecessor == "carB"
    assert d.assignments["V2"].predecessor == "V1"
    assert sorted(e.vehicle for e in d.events) == ["V1", "V3"]
    d = sim.step(intruders=(("V3", Neighbour("carB", 5.0, SPEED)),))
    assert [e.vehicle for e in d.events] == ["V1"]
    assert d.assignments["V1"].predecessor == LEADER


def test_intruder_during_gap_generation_then_back_to_v_c_minus_1_at_twice_the_spacing() -> None:
    sim = sim_in(GG, "V1")
    d = sim.step(errors={"V2": EX_OUT}, intruders=(("V2", Neighbour("car9", 5.0, SPEED)),))
    assert d.phase is GG
    assert d.assignments["V2"] == Assignment("car9", 1, PL, 0, True)
    # the cut-in waits for the gap to clear (C's event), V2 follows the intruder (V2's)
    assert [e.vehicle for e in d.events] == ["C", "V2"]
    assert all(e.from_phase == e.to_phase == "gap-generation" for e in d.events)
    d = sim.step(errors={"V2": EX_OUT})
    assert d.assignments["V2"] == Assignment("V1", 2, PL, 0, True)
    assert [e.vehicle for e in d.events] == ["C", "V2"]
    assert d.events[0].reason == (
        "cut-in of C behind V1: intruder car9 left the gap after 0.05 s: gap-generation goes on"
    )
    assert sim.state.active == cut_in("C", "V1")  # the plan is unchanged


def test_intruder_keyed_to_a_non_member_is_ignored() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    d = sim.step(intruders=(("C", Neighbour("car9", 5.0, SPEED)), ("X", Neighbour("c", 1, 1))))
    assert d.events == ()
    assert d.assignments["C"].predecessor == "V1"


def test_cut_in_does_not_lane_change_into_a_gap_occupied_by_an_intruder() -> None:
    sim = sim_in(GG, "V1")
    intruder = (("V2", Neighbour("car9", 5.0, SPEED)),)
    sim.step(errors={"V2": EX_OUT}, intruders=intruder)  # V2 now follows car9
    d = sim.step(errors={"V2": IN_20}, intruders=intruder)  # in (20) w.r.t. car9
    assert d.phase is GG


# --- an intruder in the gap being opened for a cut-in: a new plan -----------------------------


def hold_intruder(
    sim: Sim,
    member: str,
    until: float,
    iid: str = "car9",
    also: tuple[tuple[str, Neighbour], ...] = (),
) -> Decision:
    """Step ``sim`` with ``iid`` in the gap ahead of ``member`` (and the intruders ``also``)
    until a step at ``until`` or later [s], or until a ``replan:``/``abort:`` decision; that
    step's decision."""
    intruders = (*also, (member, Neighbour(iid, 6.0, SPEED)))
    for _ in range(1000):
        d = sim.step(intruders=intruders)
        if d.reason.startswith(("replan: ", "abort: ")) or sim.t > until + 1e-9:
            return d
    raise AssertionError("no step at the time asked for")


def test_an_intruder_that_stays_in_the_gap_moves_the_slot_one_member_back() -> None:
    """Cut-in of C behind V1; car9 takes the gap V2 opens: after gap_intruder_wait (2 s) the
    slot is behind V2 and V3 opens the gap; C then cuts in between V2 and V3."""
    sim = sim_in(GG, "V1")  # requested at t = 0
    t_in = sim.t  # car9 comes in at 0.05 s
    d = sim.step(intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert [(e.vehicle, e.reason) for e in d.events] == [
        ("C", "cut-in of C behind V1: intruder car9 in the gap (6.0 m ahead of V2): waiting up "
              "to 2.00 s for it to leave (gap_intruder_wait 2 s)"),
        ("V2", "intruder car9 ahead: following it"),
    ]  # fmt: skip
    assert d.reason == "intruder car9 in the gap"
    # everyone else ready: it waits, and the plan holds until the wait is over
    d = hold_intruder(sim, "V2", until=t_in + 2.0 - 0.05)
    assert d.phase is GG and d.events == () and sim.state.active == cut_in("C", "V1")
    d = hold_intruder(sim, "V2", until=t_in + 2.0)
    assert sim.t - 0.05 == pytest.approx(t_in + 2.0)  # at the wait, not later
    why = (
        "replan: cut-in of C behind V1: intruder car9 stayed in the gap 2.00 s "
        "(gap_intruder_wait 2 s); slot moved behind V2, V3 opens the gap"
    )
    assert [(e.vehicle, e.from_phase, e.to_phase, e.reason) for e in d.events] == [
        ("C", "gap-generation", "gap-generation", why)
    ]
    assert d.phase is GG and d.reason == why
    assert sim.state.active == cut_in("C", "V2")
    assert sim.state.started == pytest.approx(t_in + 2.0)  # the new plan's clock
    assert sim.state.slot == "V1"  # what an abort would restore
    # the new plan: C tracks its slot behind V2 (its own lane), V3 keeps two gaps to V2, V2
    # keeps following car9
    assert d.assignments == chain(MEMBERS) | {
        "C": Assignment("V2", 1, SIDE, 0, False),
        "V2": Assignment("car9", 1, PL, 0, True),
        "V3": Assignment("V2", 2, PL, 0, True),
    }
    # car9 stays: it is no longer in the gap being opened; (20) of C and V3 starts the lane change
    d = sim.step(intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert phase_events(d) == [("C", "gap-generation", "lane-changing")]
    assert d.assignments["V3"] == Assignment("C", 1, PL, 0, True)
    d = sim.step(lanes={"C": PL}, intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]
    assert sim.state.members == ("V1", "V2", "C", "V3")


def test_the_new_plan_is_not_judged_on_the_old_plans_errors() -> None:
    """At the replan the observed errors refer to the old assignments (C in (20) behind V1): no
    lane change at that instant."""
    sim = sim_in(GG, "V1")
    d = hold_intruder(sim, "V2", until=10.0)
    assert d.reason.startswith("replan: ") and d.phase is GG
    sim.errors |= {"C": (-30.0, 0.0), "V3": (25.0, 0.0)}  # against the new slot: far from it
    d = sim.step(intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert d.phase is GG and d.reason == "waiting for (20): C, V3"


def test_an_intruder_that_leaves_within_the_wait_leaves_the_plan_as_it_was() -> None:
    sim = sim_in(GG, "V1")
    d = hold_intruder(sim, "V2", until=1.0)
    assert d.phase is GG and sim.state.gap_intruder == ("car9", pytest.approx(0.05))
    d = sim.step()
    assert d.events[0].reason == (
        "cut-in of C behind V1: intruder car9 left the gap after 1.00 s: gap-generation goes on"
    )
    assert sim.state.gap_intruder is None and sim.state.active == cut_in("C", "V1")
    assert d.phase is GG  # V2's errors still refer to car9: judged at the next instant
    d = sim.step()
    assert phase_events(d) == [("C", "gap-generation", "lane-changing")]
    # a later intruder has the whole wait again
    assert sim.state.active == cut_in("C", "V1")


def test_intruders_one_after_another_in_the_gap_count_as_one_wait() -> None:
    sim = sim_in(GG, "V1")
    hold_intruder(sim, "V2", until=1.0, iid="car9")
    d = sim.step(intruders=(("V2", Neighbour("car5", 6.0, SPEED)),))
    assert d.events[0].reason == (
        "cut-in of C behind V1: intruder car5 in the gap (6.0 m ahead of V2): waiting up to "
        "1.00 s for it to leave (gap_intruder_wait 2 s)"
    )
    d = hold_intruder(sim, "V2", until=10.0, iid="car5")
    assert d.reason.startswith(
        "replan: cut-in of C behind V1: intruder car5 stayed in the gap 2.00"
    )
    assert sim.t - 0.05 == pytest.approx(2.05)


def test_an_intruder_ahead_of_the_last_member_moves_the_slot_to_the_back() -> None:
    sim = sim_in(GG, "V2")  # C behind V2, V3 opens the gap
    d = hold_intruder(sim, "V3", until=10.0)
    assert d.reason == (
        "replan: cut-in of C behind V2: intruder car9 stayed in the gap 2.00 s "
        "(gap_intruder_wait 2 s); slot moved behind V3, at the back of the platoon"
    )
    assert d.assignments == chain(MEMBERS) | {
        "C": Assignment("V3", 1, SIDE, 0, False),
        "V3": Assignment("car9", 1, PL, 0, True),
    }
    d = sim.step(intruders=(("V3", Neighbour("car9", 6.0, SPEED)),))
    assert phase_events(d) == [("C", "gap-generation", "lane-changing")]
    sim.step(lanes={"C": PL}, intruders=(("V3", Neighbour("car9", 6.0, SPEED)),))
    assert sim.state.members == ("V1", "V2", "V3", "C")


def test_an_intruder_behind_the_leader_moves_the_slot_behind_the_first_member() -> None:
    sim = sim_in(GG, LEADER)  # C behind V0, V1 opens the gap
    d = hold_intruder(sim, "V1", until=10.0)
    assert d.reason.endswith("slot moved behind V1, V2 opens the gap")
    assert d.assignments["C"] == Assignment("V1", 1, SIDE, 0, False)
    assert d.assignments["V2"] == Assignment("V1", 2, PL, 0, True)
    assert d.assignments["V1"] == Assignment("car9", 1, PL, 0, True)


def test_a_second_intruder_in_the_new_gap_moves_the_slot_again() -> None:
    sim = sim_in(GG, "V1")
    hold_intruder(sim, "V2", until=10.0)
    d = hold_intruder(sim, "V3", until=10.0, iid="car5", also=(("V2", Neighbour("car9", 6, 20)),))
    assert d.reason == (
        "replan: cut-in of C behind V2: intruder car5 stayed in the gap 2.00 s "
        "(gap_intruder_wait 2 s); slot moved behind V3, at the back of the platoon"
    )
    assert sim.state.active == cut_in("C", "V3")


def test_the_new_plan_has_its_own_manoeuvre_timeout() -> None:
    """Each plan gets manoeuvre_timeout; never the timeout of the plan an intruder spoilt."""
    params = replace(CLASSIC, manoeuvre_timeout=3.0, gap_intruder_wait=2.0)
    sim = Sim(candidates=(("C", "V1"),), params=params)
    sim.step(cut_in("C", "V1"))  # t = 0
    sim.errors |= {"V3": EX_OUT}  # the new gap never opens
    hold_intruder(sim, "V2", until=10.0)  # the replan at 2.05 s
    d = run_until_phase_change(sim, intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert sim.t - 0.05 == pytest.approx(5.1)  # 3 s after the replan, not after the request
    assert d.reason == (
        "abort: cut-in of C behind V2 not done after 3.05 s (manoeuvre_timeout 3.0 s) in "
        "gap-generation: spacing error of V3 3.00 m > e_x^s 0.5 m"
    )
    assert d.assignments["C"] == Assignment("V1", 1, SIDE, 0, False)  # its slot of before


def test_the_slot_cannot_move_behind_a_member_with_a_queued_manoeuvre_abort_at_once() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    sim.step(cut_in("C", "V1"), cut_out("V2"))  # V2's cut-out queues
    d = hold_intruder(sim, "V2", until=10.0)
    why = (
        "abort: cut-in of C behind V1: intruder car9 stayed in the gap 2.00 s (gap_intruder_wait "
        "2 s): the slot cannot move behind V2, which has a manoeuvre of its own queued"
    )
    assert d.phase is VF and d.reason == why
    assert sim.t - 0.05 == pytest.approx(2.05)  # at once, not at the manoeuvre's timeout
    assert phase_events(d) == [("C", "gap-generation", "vehicle-following")]
    assert d.assignments["C"] == Assignment("V1", 1, SIDE, 0, False)
    assert sim.state.queue == (cut_out("V2"),) and sim.state.gap_intruder is None


def test_no_wait_moves_the_slot_at_the_intruders_first_instant() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=replace(CLASSIC, gap_intruder_wait=0.0))
    sim.step(cut_in("C", "V1"))
    d = sim.step(intruders=(("V2", Neighbour("car9", 6.0, SPEED)),))
    assert [e.vehicle for e in d.events] == ["C", "C", "V2"]
    assert d.reason.startswith("replan: cut-in of C behind V1: intruder car9 stayed in the gap 0")


def test_an_intruder_elsewhere_does_not_change_the_plan() -> None:
    sim = sim_in(GG, "V1")
    for member in ("V1", "V3"):  # ahead of the slot's front member, behind the gap
        d = hold_intruder(sim, member, until=sim.t + 3.0)
        assert sim.state.active == cut_in("C", "V1") and sim.state.gap_intruder is None
        assert not any(e.vehicle == "C" for e in d.events)


# --- requests (Remark 2) -----------------------------------------------------------------------


def test_requests_queue_and_run_one_at_a_time() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    first, second = cut_in("C", "V1"), cut_out("V3")
    d = sim.step(first, second)
    assert d.rejected == ()
    assert d.phase is GG and sim.state.active == first and sim.state.queue == (second,)
    third = cut_out("V1")
    d = sim.step(third)  # arrives during the manoeuvre: queued, the phase is unaffected
    assert d.rejected == () and d.phase is LC
    assert sim.state.active == first and sim.state.queue == (second, third)
    d = sim.step(lanes={"C": PL})
    assert d.phase is VF and sim.state.members == ("V1", "C", "V2", "V3")
    assert sim.state.queue == (second, third)
    # the queued cut-out starts at the next instant (target lane safe: straight to LC)
    d = sim.step()
    assert phase_events(d) == [("V3", "vehicle-following", "lane-changing")]
    assert sim.state.active == second and sim.state.queue == (third,)
    sim.step(lanes={"V3": SIDE}, errors={"V3": (0.0, 0.3)})
    d = sim.step(errors={"V3": IN_20})
    assert d.phase is VF and sim.state.members == ("V1", "C", "V2")
    d = sim.step()
    assert phase_events(d) == [("V1", "vehicle-following", "lane-changing")]
    assert sim.state.queue == ()


def test_a_queued_request_is_an_event_and_its_start_says_how_long_it_waited() -> None:
    """Remark 2's queue is never silent: ``queued:`` when a request must wait, and the event
    that starts it gives the wait (issue #20: the waits are measured)."""
    sim = Sim(candidates=(("C", "V1"),))
    t_queued = sim.t
    d = sim.step(cut_in("C", "V1"), cut_out("V3"))  # the first starts, the second waits
    queued = [(e.vehicle, e.reason) for e in d.events if e.reason.startswith("queued:")]
    assert queued == [("V3", f"queued: {_manoeuvre(cut_out('V3'))} waits for cut-in of C "
                             "behind V1 (place 1 in the queue)")]  # fmt: skip
    start = next(e for e in d.events if e.vehicle == "C")
    assert "in the queue" not in start.reason  # it did not wait
    events = [*sim.step(cut_out("V1")).events]  # during the manoeuvre: behind V3
    assert [e.reason for e in events if e.reason.startswith("queued:")] == [
        f"queued: {_manoeuvre(cut_out('V1'))} waits for cut-in of C behind V1 (place 2 in the "
        "queue)"]  # fmt: skip
    events += sim.step(lanes={"C": PL}).events
    events += sim.step().events  # the cut-out of V3 starts
    (begin,) = [e for e in events if e.vehicle == "V3" and e.to_phase == "lane-changing"]
    wait = begin.t - t_queued
    assert wait > 0.1
    assert begin.reason.startswith(f"cut-out of V3 requested (after {wait:.2f} s in the queue)")


def test_a_queued_cut_in_starts_with_gap_generation() -> None:
    sim = Sim(candidates=(("C", "V3"),))
    sim.step(cut_out("V1"), cut_in("C", "V3"))
    sim.step(lanes={"V1": SIDE}, errors={"V1": (0.0, 0.3)})
    d = sim.step(errors={"V1": IN_20})
    assert d.phase is VF
    d = sim.step()
    assert phase_events(d) == [("C", "vehicle-following", "gap-generation")]
    assert d.assignments["C"] == Assignment("V3", 1, SIDE, 0, False)


@pytest.mark.parametrize(
    ("request_", "why"),
    [
        (cut_out("C"), "C is not a member of the platoon"),
        (cut_out("X"), "X is not a member of the platoon"),
        (cut_in("V2", "V1"), "V2 is already a member of the platoon"),
        (cut_in("X", "V1"), "X is not a controlled truck that can cut in"),
        (cut_in("C", "D"), "cut-in behind 'D': not a member of the platoon"),
        (cut_in("C", "X"), "cut-in behind 'X': not a member of the platoon"),
        (Request(Kind.CUT_IN, "C"), "cut-in behind None: not a member of the platoon"),
        (cut_out("V2", None), "target lane must differ"),
        (cut_out("V2", PL), "target lane must differ"),
    ],
)
def test_invalid_requests_are_rejected_with_a_reason(request_: Request, why: str) -> None:
    sim = Sim(candidates=(("C", "V1"), ("D", "V2")))
    before = sim.state
    d = sim.step(request_)
    assert len(d.rejected) == 1
    req, reason = d.rejected[0]
    assert req == request_ and why in reason
    assert d.phase is VF and d.events == ()
    assert sim.state.queue == () and sim.state.active is None
    assert sim.state.members == before.members


@pytest.mark.parametrize(
    ("first", "second", "why"),
    [
        (cut_in("C", "V1"), cut_in("C", "V1"), "C already has a manoeuvre in progress or queued"),
        (cut_in("C", "V1"), cut_in("C", "V2"), "C already has a manoeuvre"),
        (cut_out("V2"), cut_out("V2"), "V2 already has a manoeuvre"),
        (cut_out("V2"), cut_in("C", "V2"), "cut-in behind V2, which has a manoeuvre of its own"),
    ],
)
def test_second_request_for_a_busy_vehicle_is_rejected(
    first: Request, second: Request, why: str
) -> None:
    for together in (True, False):
        sim = Sim(candidates=(("C", "V1"),))
        if together:
            d = sim.step(first, second)
        else:
            sim.step(first)
            d = sim.step(second)
        assert [r for r, _ in d.rejected] == [second]
        assert why in d.rejected[0][1]
        assert sim.state.active == first and sim.state.queue == ()


def test_request_for_a_queued_vehicle_is_rejected() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    sim.step(cut_out("V3"), cut_in("C", "V1"))
    d = sim.step(cut_in("C", "V1"))
    assert "already has a manoeuvre" in d.rejected[0][1]
    assert sim.state.queue == (cut_in("C", "V1"),)


def test_a_truck_that_cut_out_cannot_cut_in_again() -> None:
    sim = Sim()
    sim.step(cut_out("V2"))
    sim.step(lanes={"V2": SIDE}, errors={"V2": (0.0, 0.3)})
    assert sim.step(errors={"V2": IN_20}).phase is VF
    d = sim.step(cut_in("V2", "V1"))
    assert "not a controlled truck that can cut in" in d.rejected[0][1]


def test_cut_in_behind_the_truck_that_just_cut_in() -> None:
    sim = Sim(candidates=(("C", "V1"), ("D", "V1")))
    sim.step(cut_in("C", "V1"))
    assert sim.step(cut_in("D", "C")).rejected  # C is not a member yet
    sim.step(lanes={"C": PL})
    assert sim.state.members == ("V1", "C", "V2", "V3")
    d = sim.step(cut_in("D", "C"))
    assert d.rejected == () and d.phase is GG


# --- the supervisor: manoeuvres that cannot finish ---------------------------------------------

#: Short timeouts for the supervisor's tests (0.05 s per step).
QUICK = replace(CLASSIC, manoeuvre_timeout=1.0, lane_change_timeout=0.5)


def run_until_phase_change(sim: Sim, limit: int = 100, **kw: object) -> Decision:
    """Step ``sim`` with the same inputs until the phase changes; that step's decision."""
    for _ in range(limit):
        before = sim.state.phase
        d = sim.step(**kw)
        if d.phase is not before:
            return d
    raise AssertionError(f"no phase change in {limit} steps")


def test_safety_params_timeout_defaults() -> None:
    p = SafetyParams()
    assert p.manoeuvre_timeout == 60.0
    assert p.lane_change_timeout == 10.0  # UN R79


@pytest.mark.parametrize("name", ["manoeuvre_timeout", "lane_change_timeout"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_safety_params_refuse_a_non_positive_timeout(name: str, value: float) -> None:
    with pytest.raises(ParameterError) as err:
        SafetyParams(**{name: value})
    assert err.value.field == name


def test_cut_in_whose_gap_never_closes_aborts_after_the_default_timeout() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=SafetyParams(deceleration=3.0, time_gap=1.0))
    sim.errors["V2"] = EX_OUT  # V2 never reaches twice the spacing
    assert sim.step(cut_in("C", "V1")).phase is GG
    sim.t = 60.0  # exactly the timeout after the start: not yet
    d = sim.step()
    assert d.phase is GG and d.events == () and d.reason == "waiting for (20): V2"
    d = sim.step()  # t = 60.05
    assert d.phase is VF
    why = (
        "abort: cut-in of C behind V1 not done after 60.05 s (manoeuvre_timeout 60.0 s) in "
        "gap-generation: spacing error of V2 3.00 m > e_x^s 0.5 m"
    )
    assert [(e.vehicle, e.from_phase, e.to_phase, e.reason) for e in d.events] == [
        ("C", "gap-generation", "vehicle-following", why)
    ]
    assert d.reason == why
    # back to vehicle-following as before the request: C outside, following its slot, own lane
    assert d.assignments == chain(MEMBERS) | {"C": Assignment("V1", 1, SIDE, 0, False)}
    assert sim.state.members == MEMBERS and sim.state.active is None
    assert sim.state.outsiders == (("C", "V1", None),)
    d = sim.step()
    assert d.phase is VF and d.events == () and d.reason == "vehicle-following"


@pytest.mark.parametrize(
    ("errors", "kw", "detail"),
    [
        ({"C": (0.0, -0.3)}, {}, "lateral error of C -0.30 m < -e_y^s -0.05 m"),
        (
            {"C": (-1.25, 0.0), "V2": (0.0, 0.07)},
            {},
            "spacing error of C -1.25 m < -e_x^s -0.5 m; lateral error of V2 0.07 m > e_y^s 0.05 m",
        ),
        (
            {},
            {"target_follower": Neighbour("car7", 12.3, SPEED)},
            "target lane not safe: gap 12.3 m to car7 behind < 25.0 m",
        ),
        (
            {"V2": EX_OUT},
            {"intruders": (("V2", Neighbour("car9", 8.0, SPEED)),)},
            "intruder car9 in the gap (8.0 m ahead of V2)",
        ),
    ],
)
def test_cut_in_abort_reason_says_what_gap_generation_waited_for(
    errors: dict, kw: dict, detail: str
) -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    sim.errors |= errors
    sim.step(cut_in("C", "V1"), **kw)
    d = run_until_phase_change(sim, **kw)
    assert d.phase is VF
    assert d.reason.startswith("abort: cut-in of C behind V1 not done after 1.05 s")
    assert d.reason.endswith(f"(manoeuvre_timeout 1.0 s) in gap-generation: {detail}")
    assert sim.t == pytest.approx(1.1)  # the first step more than 1 s after the start


def test_aborted_cut_in_candidate_follows_its_old_slot_again() -> None:
    sim = Sim(candidates=(("C", "V3"),), params=QUICK)  # slot: behind V3
    d = sim.step(cut_in("C", "V1"), errors={"V2": EX_OUT})
    assert d.assignments["C"].predecessor == "V1"
    d = run_until_phase_change(sim)
    assert d.phase is VF and d.reason.startswith("abort: ")
    assert d.assignments == chain(MEMBERS) | {"C": Assignment("V3", 1, SIDE, 0, False)}


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_blocked_by_target_lane_traffic_aborts(vc: str, prev: str, nxt: str | None) -> None:
    sim = Sim(params=QUICK)
    blocked = {"target_follower": Neighbour("car7", 12.3, SPEED)}
    assert sim.step(cut_out(vc), **blocked).phase is GG
    d = run_until_phase_change(sim, **blocked)
    assert d.phase is VF
    assert phase_events(d) == [(vc, "gap-generation", "vehicle-following")]
    assert d.reason == (
        f"abort: cut-out of {vc} to lane {SIDE} not done after 1.05 s (manoeuvre_timeout 1.0 s) "
        "in gap-generation: target lane not safe: gap 12.3 m to car7 behind < 25.0 m"
    )
    assert d.assignments == chain(MEMBERS)  # still a member, on the platoon's lane
    assert sim.state.members == MEMBERS and sim.state.outsiders == ()


def test_cut_in_lane_change_exceeding_its_timeout_before_crossing_aborts() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    sim.step(cut_in("C", "V1"))
    assert sim.step().phase is LC  # t = 0.05
    # C stays nearest to its own lane's centreline, 1.6 m from the platoon's
    d = run_until_phase_change(sim, errors={"C": (0.0, 1.6)})
    assert d.phase is VF
    assert sim.t == pytest.approx(0.65)  # the first step more than 0.5 s into lane-changing
    assert d.reason == (
        "abort: cut-in of C behind V1 not done after 0.55 s (lane_change_timeout 0.5 s) in "
        "lane-changing: C still in lane 0, 1.60 m from the centreline of lane 1"
    )
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]
    # back to its lane, following V1 from there; V2 follows V1 again
    assert d.assignments == chain(MEMBERS) | {"C": Assignment("V1", 1, SIDE, 0, False)}
    assert "C" not in sim.state.members


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_lane_change_exceeding_its_timeout_before_crossing_aborts(
    vc: str, prev: str, nxt: str | None
) -> None:
    sim = Sim(params=QUICK)
    assert sim.step(cut_out(vc)).phase is LC  # t = 0
    d = run_until_phase_change(sim, errors={vc: (0.0, -2.0)})  # still nearest to the platoon's
    assert d.phase is VF
    assert d.reason == (
        f"abort: cut-out of {vc} to lane {SIDE} not done after 0.55 s (lane_change_timeout 0.5 s) "
        f"in lane-changing: {vc} still in lane {PL}, 2.00 m from the centreline of lane {SIDE}"
    )
    # a member again, back on the platoon's centreline
    assert d.assignments == chain(MEMBERS)
    assert sim.state.members == MEMBERS and sim.state.returning == ()


def test_two_lane_cut_out_aborted_in_between_returns_with_the_centreline_set() -> None:
    sim = Sim(platoon_lane=0, params=QUICK)
    sim.lanes |= dict.fromkeys(MEMBERS, 0)
    sim.step(cut_out("V2", target_lane=2))
    d = run_until_phase_change(sim, lanes={"V2": 1}, errors={"V2": (0.0, 3.5)})  # lane between
    assert d.phase is VF and d.reason.startswith("abort: ")
    assert "V2 still in lane 1, 3.50 m from the centreline of lane 2" in d.reason
    # back to lane 0, one lane away: the e_y bounds of one lane change
    assert d.assignments["V2"] == Assignment("V1", 1, 0, 1, True)
    assert sim.state.returning == (("V2", 0),)
    d = sim.step()
    assert d.assignments["V2"] == Assignment("V1", 1, 0, 1, True)
    d = sim.step(lanes={"V2": 0})  # back in its lane
    assert d.assignments == chain(MEMBERS, lane=0)
    assert sim.state.returning == ()


def test_two_lane_cut_in_aborted_in_between_returns_to_its_lane() -> None:
    sim = Sim(candidates=(("C", "V1"),), platoon_lane=2, params=QUICK)
    sim.lanes |= dict.fromkeys(MEMBERS, 2)  # C in lane 0
    sim.step(cut_in())
    assert sim.step().phase is LC
    d = run_until_phase_change(sim, lanes={"C": 1}, errors={"C": (0.0, 3.0)})
    assert d.phase is VF and d.reason.startswith("abort: ")
    assert d.assignments["C"] == Assignment("V1", 1, 0, 1, False)  # lane 0, one lane away
    d = sim.step(lanes={"C": 0})
    assert d.assignments["C"] == Assignment("V1", 1, 0, 0, False)
    assert sim.state.returning == ()
    assert sim.step(cut_in()).phase is GG  # it may try again


def test_cut_in_lane_change_exceeding_its_timeout_after_crossing_completes() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    sim.step(cut_in("C", "V1"))
    sim.step()
    # in the platoon's lane, but not yet on its centreline: (20) does not hold, no merge
    d = run_until_phase_change(sim, lanes={"C": PL}, errors={"C": (0.0, 0.8)})
    assert d.phase is VF
    assert d.reason == (
        "timeout: cut-in of C behind V1 not done after 0.55 s (lane_change_timeout 0.5 s) in "
        "lane-changing; C already in its target lane 1: completed, not aborted; "
        "lateral error of C 0.80 m > e_y^s 0.05 m"
    )
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]
    assert sim.state.members == ("V1", "C", "V2", "V3")
    assert d.assignments == chain(("V1", "C", "V2", "V3"))
    assert sim.state.outsiders == () and sim.state.active is None


def test_merged_cut_in_waiting_for_its_follower_completes_on_the_timeout() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    sim.step(cut_in("C", "V1"))
    sim.step()
    d = sim.step(lanes={"C": PL}, errors={"V2": EX_OUT})  # merged, V2 not in (20)
    assert "C" in sim.state.members and d.phase is LC
    d = run_until_phase_change(sim)
    # merged: its lateral motion is over, so only manoeuvre_timeout (1 s) ends the wait for (20)
    assert d.reason.startswith(
        "timeout: cut-in of C behind V1 not done after 1.05 s (manoeuvre_timeout 1.0 s)"
    ) and d.reason.endswith("spacing error of V2 3.00 m > e_x^s 0.5 m")
    assert d.assignments == chain(("V1", "C", "V2", "V3"))


@pytest.mark.parametrize(("vc", "prev", "nxt"), CUT_OUT_SLOTS)
def test_cut_out_lane_change_exceeding_its_timeout_after_crossing_completes(
    vc: str, prev: str, nxt: str | None
) -> None:
    sim = Sim(params=QUICK)
    sim.step(cut_out(vc))
    # nearest to the target centreline, but not within leave_tolerance: not left yet
    d = run_until_phase_change(sim, lanes={vc: SIDE}, errors={vc: (0.0, 0.9)})
    assert d.phase is VF
    assert d.reason == (
        f"timeout: cut-out of {vc} to lane {SIDE} not done after 0.55 s (lane_change_timeout "
        f"0.5 s) in lane-changing; {vc} already in its target lane {SIDE}: completed, not "
        f"aborted; lateral error of {vc} 0.90 m, |e_y| > leave_tolerance 0.5 m"
    )
    rest = tuple(m for m in MEMBERS if m != vc)
    assert sim.state.members == rest
    assert d.assignments == chain(rest) | {vc: Assignment(prev, 1, SIDE, 0, False)}


def test_lane_change_within_its_timeout_is_left_alone() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    sim.step(cut_in("C", "V1"))
    assert sim.step().phase is LC  # t = 0.05
    sim.t = 0.55  # exactly lane_change_timeout into lane-changing
    d = sim.step(errors={"C": (0.0, 1.6)})
    assert d.phase is LC and d.events == () and d.reason == "C changing lanes"
    d = sim.step(lanes={"C": PL}, errors={"C": IN_20})  # t = 0.6: done in time, as usual
    assert d.phase is VF and d.reason == "vehicle-following"
    assert phase_events(d) == [("C", "lane-changing", "vehicle-following")]
    assert d.events[0].reason == "C in the platoon's lane, (20) holds"


def test_manoeuvre_timeout_also_bounds_lane_changing() -> None:
    sim = Sim(
        candidates=(("C", "V1"),),
        params=replace(CLASSIC, manoeuvre_timeout=1.0, lane_change_timeout=10.0),
    )
    sim.step(cut_in("C", "V1"), errors={"V2": EX_OUT})  # t = 0
    sim.t = 0.9
    assert sim.step(errors={"V2": IN_20}).phase is LC  # t = 0.9: lane-changing begins
    d = run_until_phase_change(sim, errors={"C": (0.0, 1.6)})
    assert d.reason == (
        "abort: cut-in of C behind V1 not done after 1.05 s (manoeuvre_timeout 1.0 s) in "
        "lane-changing: C still in lane 0, 1.60 m from the centreline of lane 1"
    )
    assert d.assignments == chain(MEMBERS) | {"C": Assignment("V1", 1, SIDE, 0, False)}


def test_a_queued_request_starts_after_an_abort() -> None:
    sim = Sim(candidates=(("C", "V1"),), params=QUICK)
    d = sim.step(cut_in("C", "V1"), cut_out("V3"), errors={"V2": EX_OUT})
    assert sim.state.queue == (cut_out("V3"),)
    d = run_until_phase_change(sim)
    assert d.phase is VF and d.reason.startswith("abort: cut-in of C")
    assert sim.state.queue == (cut_out("V3"),)  # starts at the next instant
    d = sim.step()
    assert phase_events(d) == [("V3", "vehicle-following", "lane-changing")]
    assert sim.state.active == cut_out("V3") and sim.state.queue == ()
    assert sim.state.started == pytest.approx(sim.t - 0.05)  # its own clock
    # it completes as usual
    sim.step(lanes={"V3": SIDE}, errors={"V3": (0.0, 0.3)})
    d = sim.step(errors={"V3": IN_20, "V2": IN_20})
    assert d.phase is VF and sim.state.members == ("V1", "V2")
    # and the aborted candidate can ask again
    assert sim.step(cut_in("C", "V1")).phase is GG


# --- hypothesis: invariants over random observation sequences ----------------------------------

H_MEMBERS = ("V1", "V2", "V3", "V4")
H_CANDIDATES = (("C1", "V2"), ("C2", LEADER))
H_SLOT = dict(H_CANDIDATES)
H_TRUCKS = (*H_MEMBERS, *H_SLOT)
H_LANES = (0, 1, 2)
H_PL = 1
INTRUDER_IDS = ("car_p", "car_q")

# Cut-ins name the candidate's own slot or something that is not a member (rejected): a cut-in
# behind another member triggers the bug shown by
# test_cut_in_behind_a_member_other_than_the_candidates_slot.
_cut_ins = st.sampled_from((*H_TRUCKS, "X")).flatmap(
    lambda v: st.builds(
        Request,
        kind=st.just(Kind.CUT_IN),
        vehicle=st.just(v),
        behind=st.sampled_from((H_SLOT.get(v, "V1"), "C1", "C2", "X", None)),
    )
)
_cut_outs = st.builds(
    Request,
    kind=st.just(Kind.CUT_OUT),
    vehicle=st.sampled_from((*H_TRUCKS, "X")),
    target_lane=st.sampled_from((0, 2, 0, 2, H_PL, None)),
)
_valid = st.sampled_from(
    (
        Request(Kind.CUT_IN, "C1", behind="V2"),
        Request(Kind.CUT_IN, "C2", behind=LEADER),
        *(Request(Kind.CUT_OUT, v, target_lane=lane) for v in H_TRUCKS for lane in (0, 2)),
    )
)
_requests = st.one_of(
    st.just(()),
    st.just(()),
    st.just(()),
    st.lists(st.one_of(_valid, _valid, _cut_ins, _cut_outs), max_size=2),
)
_e_x = st.sampled_from((0.0, 0.0, 0.0, 0.3, -0.5, 0.5, 0.51, 4.0, -20.0))
_e_y = st.sampled_from((0.0, 0.0, 0.0, 0.04, -0.05, 0.06, 1.75, -3.5))
_neighbour = st.one_of(
    st.none(),
    st.none(),
    st.builds(
        Neighbour,
        id=st.sampled_from(("car_a", "car_b")),
        gap=st.sampled_from((0.0, 10.0, 24.0, 60.0, 300.0)),
        v=st.sampled_from((15.0, 20.0, 25.0)),
    ),
)
_intruders = st.one_of(
    st.just({}),
    st.just({}),
    st.dictionaries(
        st.sampled_from((*H_TRUCKS, "X")),
        st.builds(
            Neighbour,
            id=st.sampled_from(INTRUDER_IDS),
            gap=st.just(5.0),
            v=st.just(20.0),
        ),
        max_size=2,
    ),
)


@st.composite
def _observation_spec(draw: st.DrawFn) -> dict:
    calm = draw(st.booleans())  # calm: everyone in (20), which lets manoeuvres complete
    return {
        "requests": tuple(draw(_requests)),
        "errors": {v: (0.0, 0.0) if calm else (draw(_e_x), draw(_e_y)) for v in H_TRUCKS},
        "lanes": {v: draw(st.sampled_from(H_LANES)) for v in H_TRUCKS},
        "speeds": {v: draw(st.sampled_from((15.0, 20.0, 25.0))) for v in H_TRUCKS},
        "target_leader": draw(_neighbour),
        "target_follower": draw(_neighbour),
        "intruders": draw(_intruders),
    }


def _observation(t: float, spec: dict) -> Observation:
    return Observation(
        t=t,
        leader=LEADER,
        platoon_lane=H_PL,
        vehicles=tuple(
            VehicleObs(v, 300.0 - 20.0 * i, spec["speeds"][v], spec["lanes"][v], *spec["errors"][v])
            for i, v in enumerate(H_TRUCKS)
        ),
        target_leader=spec["target_leader"],
        target_follower=spec["target_follower"],
        intruders=tuple(spec["intruders"].items()),
        requests=spec["requests"],
    )


def _check_step(
    before: FsmState, obs: Observation, after: FsmState, d: Decision, params: SafetyParams = CLASSIC
) -> None:
    trucks = set(H_TRUCKS)
    outsiders = {o[0]: o for o in after.outsiders}
    intruder_ids = {n.id for _, n in obs.intruders}

    # the state stays coherent
    assert len(set(after.members)) == len(after.members)
    assert not set(after.members) & set(outsiders)
    assert set(after.members) | set(outsiders) == trucks  # no truck lost or duplicated
    assert (after.phase is VF) == (after.active is None)
    if after.active is None:
        assert after.started is None and after.lc_started is None
    busy = [r.vehicle for r in ((after.active,) if after.active else ()) + after.queue]
    assert len(busy) == len(set(busy))  # one manoeuvre per vehicle, active or queued
    assert d.phase is after.phase

    # every truck has exactly one predecessor, never itself; membership matches the state
    assert set(d.assignments) == trucks
    for vid, a in d.assignments.items():
        assert isinstance(a.predecessor, str) and a.predecessor != vid
        assert a.member == (vid in after.members)
        assert a.positions_apart in (1, 2)
        assert a.lane in H_LANES and a.centreline_set in (0, 1, 2)

    # following predecessors never cycles and ends at the leader or at an intruder
    for vid in trucks:
        seen, cur = set(), vid
        while cur in d.assignments:
            assert cur not in seen, f"cycle through {cur}: {d.assignments}"
            seen.add(cur)
            cur = d.assignments[cur].predecessor
        assert cur == LEADER or cur in intruder_ids, cur

    # each member's predecessor is ahead of it: the members' order plus the candidate's slot
    rank = {LEADER: 0.0} | {m: i + 1.0 for i, m in enumerate(after.members)}
    req = after.active
    if req is not None and req.kind is Kind.CUT_IN and req.vehicle not in after.members:
        rank[req.vehicle] = rank[req.behind] + 0.5
    for m in after.members:
        p = d.assignments[m].predecessor
        if p in intruder_ids:
            assert (m, p) in after.intruder_of and dict(obs.intruders)[m].id == p
        else:
            assert p in rank and rank[p] < rank[m], (m, p, after)
    for o, (_, pred, _) in outsiders.items():  # outsiders follow their slot or old predecessor
        assert d.assignments[o].predecessor == pred
        assert pred == LEADER or pred in trucks

    # a cut-in candidate is nobody's predecessor before lane-changing
    lane_changer = (
        req.vehicle if req is not None and req.kind is Kind.CUT_IN and after.phase is LC else None
    )
    for cand, (_, _, own) in outsiders.items():
        if own is None and cand != lane_changer:
            assert all(a.predecessor != cand for a in d.assignments.values()), cand

    # the communication matrix of each phase for an active manoeuvre
    if req is not None and req.kind is Kind.CUT_IN and req.vehicle not in after.members:
        nxt_idx = after.members.index(req.behind) + 1 if req.behind in after.members else 0
        nxt = after.members[nxt_idx] if nxt_idx < len(after.members) else None
        c = d.assignments[req.vehicle]
        assert c.predecessor == req.behind
        if after.phase is GG:
            assert c.lane == obs.vehicle(req.vehicle).lane
            if nxt is not None and nxt not in dict(after.intruder_of):
                assert d.assignments[nxt].predecessor == req.behind
                assert d.assignments[nxt].positions_apart == 2
        if after.phase is LC:
            assert c.lane == H_PL
            if nxt is not None and nxt not in dict(after.intruder_of):
                assert d.assignments[nxt].predecessor == req.vehicle
    if req is not None and req.kind is Kind.CUT_OUT and after.phase is LC and not after.left:
        assert d.assignments[req.vehicle].lane == req.target_lane
        assert d.assignments[req.vehicle].member
    if req is not None and req.kind is Kind.CUT_OUT and after.phase is GG:
        assert d.assignments[req.vehicle].lane == H_PL
    returning = dict(after.returning)
    for m in after.members:
        if m in returning:  # sent back to the platoon's lane by an abort, not there yet
            lanes_away = abs(obs.vehicle(m).lane - H_PL)
            assert returning[m] == H_PL and lanes_away > 0
            assert d.assignments[m].lane == H_PL and d.assignments[m].centreline_set == lanes_away
        elif not (req is not None and req.vehicle == m and after.phase is LC):
            assert d.assignments[m].lane == H_PL and d.assignments[m].centreline_set == 0

    # the supervisor: no manoeuvre outlives its timeouts; aborts and timeout completions only
    # once one has expired
    if after.active is not None:
        tol = 1e-9  # the FSM's tolerance on times summed from steps
        assert after.started is not None
        assert obs.t - after.started <= params.manoeuvre_timeout + tol
        if after.phase is LC:
            assert after.lc_started is not None
            crossed = (after.active.vehicle in after.members
                       if after.active.kind is Kind.CUT_IN else after.left)  # fmt: skip
            if not crossed:  # the lateral motion is timed, not the wait for (20) after it
                assert obs.t - after.lc_started <= params.lane_change_timeout + tol
    phase_change = [e for e in d.events if e.from_phase != e.to_phase]
    why = phase_change[0].reason if phase_change else ""
    aborted, timed_out = why.startswith("abort: "), why.startswith("timeout: ")
    if aborted or timed_out:
        assert before.active is not None and after.phase is VF and d.reason == why
        expired = obs.t - before.started > params.manoeuvre_timeout + 1e-9 or (
            before.phase is LC and obs.t - before.lc_started > params.lane_change_timeout + 1e-9
        )
        # or an intruder stayed in the gap being opened and the slot could not move back
        stuck = aborted and " stayed in the gap " in why and why.endswith("of its own queued")
        # or a foreign vehicle stayed in a rear slot, where no member can open a gap
        rear = aborted and " stayed in the rear slot " in why
        assert expired or stuck or rear, (why, obs.t, before)
        if stuck or rear:
            assert before.phase is GG and before.active.kind is Kind.CUT_IN
            assert before.gap_intruder is not None or params.gap_intruder_wait == 0.0
        if rear:
            assert why.endswith("at the platoon's rear no member can open a gap"), why
            assert not before.members or before.active.behind == before.members[-1], before

    # an intruder in the gap being opened: never held beyond gap_intruder_wait; a new plan moves
    # the slot one member back, on its own clock, while an intruder is in the gap
    if after.gap_intruder is not None:
        assert after.phase is GG and after.active is not None
        assert after.active.kind is Kind.CUT_IN
        assert obs.t - after.gap_intruder[1] < params.gap_intruder_wait
    replans = [e for e in d.events if e.reason.startswith("replan: ")]
    assert len(replans) <= 1
    if replans:
        old, new = before.active, after.active
        assert before.phase is GG and after.phase is GG and old is not None and new is not None
        assert old.kind is Kind.CUT_IN and (new.kind, new.vehicle) == (old.kind, old.vehicle)
        dropping = before.members[before.members.index(old.behind) + 1 if old.behind in
                                  before.members else 0]  # fmt: skip
        assert new.behind == dropping and after.started == obs.t
        assert replans[0].vehicle == old.vehicle
        assert f"intruder {dict(obs.intruders)[dropping].id} stayed" in replans[0].reason
        assert d.reason == replans[0].reason
    for e in d.events:  # only the phase change's reason can start with these
        assert e in phase_change or not e.reason.startswith(("abort: ", "timeout: "))

    # never VF -> LC for a cut-in (GG is never skipped); GG is left only for LC or by an abort
    if before.phase is VF and after.phase is LC:
        assert after.active is not None and after.active.kind is Kind.CUT_OUT
    if before.phase is GG:
        assert after.phase in (GG, LC) or (after.phase is VF and aborted)
    if before.phase is LC:
        assert after.phase in (LC, VF)

    # the switching conditions hold whenever the phase switches
    def in_20(vid: str | None) -> bool:
        v = obs.vehicle(vid) if vid is not None else None
        return vid is None or (v is not None and abs(v.e_x) <= 0.5 and abs(v.e_y) <= 0.05)

    def safe(vid: str) -> bool:
        v, p = obs.vehicle(vid), CLASSIC
        assert v is not None
        lead, follow = obs.target_leader, obs.target_follower
        return (lead is None or lead.gap >= p.safe_distance(v.v, lead.v)) and (
            follow is None or follow.gap >= p.safe_distance(follow.v, v.v)
        )

    act = before.active
    if act is not None and before.phase is GG and after.phase is LC:
        assert safe(act.vehicle)
        if act.kind is Kind.CUT_IN:
            behind = act.behind
            nxt = (
                before.members[before.members.index(behind) + 1 :][:1]
                if behind in before.members
                else before.members[:1]
            )
            assert in_20(act.vehicle) and all(in_20(m) for m in nxt)
    if before.phase is VF and after.phase is LC:
        assert safe(after.active.vehicle)
    if act is not None and aborted:  # back to the assignments of before the request
        assert after.members == before.members
        a = d.assignments[act.vehicle]
        if act.kind is Kind.CUT_IN:  # outside, following its slot, in its lane of the start
            assert not a.member and a.predecessor == H_SLOT[act.vehicle]
            assert before.origin is None or a.lane == before.origin
        else:  # a member on the platoon's lane
            assert a.member and a.lane == H_PL
        if before.phase is LC:  # it had not crossed into its target lane
            v = obs.vehicle(act.vehicle)
            target = H_PL if act.kind is Kind.CUT_IN else act.target_lane
            assert v is None or v.lane != target
            assert act.kind is Kind.CUT_OUT or act.vehicle not in before.members
    elif act is not None and before.phase is LC and after.phase is VF:
        v = obs.vehicle(act.vehicle)
        assert v is not None and (timed_out or in_20(act.vehicle))
        if act.kind is Kind.CUT_IN:  # a member, right behind the member it cut in behind
            assert v.lane == H_PL or (timed_out and act.vehicle in before.members)
            i = after.members.index(act.vehicle)
            assert (after.members[i - 1] if i else LEADER) == act.behind
            assert timed_out or in_20(after.members[i + 1] if i + 1 < len(after.members) else None)
        else:
            assert act.vehicle not in after.members
            if timed_out and not before.left:  # completed: it had crossed
                assert v.lane == act.target_lane
    for m in set(before.members) - set(after.members):  # a cut-out truck leaves the platoon...
        v = obs.vehicle(m)
        assert act is not None and act.kind is Kind.CUT_OUT and act.vehicle == m
        assert before.phase is LC and v is not None  # ...only in its target lane, near its line
        assert v.lane == act.target_lane
        assert abs(v.e_y) <= CLASSIC.leave_tolerance or timed_out  # (a timeout: not near it)

    # events are consistent with the phase changes
    changes = [e for e in d.events if e.from_phase != e.to_phase]
    if before.phase is after.phase:
        assert changes == []
    else:
        assert len(changes) == 1
        e = changes[0]
        assert (e.from_phase, e.to_phase) == (before.phase.value, after.phase.value)
        assert e.t == obs.t and e.reason
        started = after.active if before.phase is VF else before.active
        assert started is not None and e.vehicle == started.vehicle
    for e in d.events:
        assert isinstance(e, Event) and e.vehicle in trucks and e.reason

    # rejected requests are the instant's; accepted ones are active or queued
    for r, why in d.rejected:
        assert r in obs.requests and why
    accepted = [r for r in obs.requests if r not in [x for x, _ in d.rejected]]
    pending = ((after.active,) if after.active else ()) + after.queue
    done_now = before.active if after.active is None else None
    for r in accepted:
        assert r in pending or r == done_now
    assert d.reason


#: The supervisor's timeouts and the wait for an intruder in a cut-in's gap of the random
#: sequences (0.05 s per step, up to 50 steps): short ones that expire often, and the defaults,
#: which rarely or never do.
_timeouts = st.builds(
    lambda m, lc, w: replace(
        CLASSIC, manoeuvre_timeout=m, lane_change_timeout=lc, gap_intruder_wait=w
    ),
    st.sampled_from((0.3, 0.5, 1.0, 60.0)),
    st.sampled_from((0.1, 0.25, 10.0)),
    st.sampled_from((0.0, 0.1, 0.3, 2.0)),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_observation_spec(), min_size=10, max_size=50), _timeouts)
def test_fsm_invariants_over_random_observation_sequences(
    specs: list[dict], params: SafetyParams
) -> None:
    state = initial_state(H_MEMBERS, H_CANDIDATES)
    for k, spec in enumerate(specs):
        obs = _observation(0.05 * k, spec)
        new, d = step(state, obs, params)
        _check_step(state, obs, new, d, params)
        assert assignments(new, obs) == d.assignments
        assert step(state, obs, params) == (new, d)  # pure: same inputs, same outputs
        state = new


# --- the supervisor: faults ----------------------------------------------------------------
FAULT = (("V2", "heading error +0.40 rad"),)


def test_a_fault_aborts_the_manoeuvre_in_progress_and_refuses_requests() -> None:
    sim = Sim(candidates=(("C", "V1"),))
    assert sim.step(cut_in("C", "V1")).phase is GG
    d = sim.step(faulted=FAULT)
    assert d.phase is VF
    assert d.reason == "abort: cut-in of C behind V1 stopped by the fault of V2 in gap-generation"
    assert phase_events(d) == [("C", "gap-generation", "vehicle-following")]
    assert sim.state.active is None
    d = sim.step(cut_out("V3"), faulted=FAULT)
    assert d.phase is VF and [r.vehicle for r, _ in d.rejected] == ["V3"]
    assert d.rejected[0][1].startswith("fault of V2: no manoeuvre")


def test_a_fault_drops_the_queue_and_a_crossed_cut_out_completes() -> None:
    sim = Sim()
    assert sim.step(cut_out("V2"), cut_out("V3")).phase is LC  # V3's request queues
    d = sim.step(lanes={"V2": SIDE}, errors={"V2": (0.0, 0.9)}, faulted=(("V1", "x"),))
    assert d.phase is VF and d.reason.startswith(
        "fault: cut-out of V2 to lane 0 stopped by the fault of V1 in lane-changing; V2 already "
        "in its target lane 0: completed, not aborted"
    )
    assert [r.vehicle for r, _ in d.rejected] == ["V3"] and sim.state.queue == ()
    assert sim.state.members == ("V1", "V3")


def test_a_fault_outside_the_platoon_changes_nothing() -> None:
    sim = Sim()
    assert sim.step(cut_out("V2"), faulted=(("X", "x"),)).phase is LC


@pytest.mark.parametrize("who", ["C", "V2"])
def test_a_truck_held_at_its_cap_behind_its_slot_does_not_hold_up_20(who: str) -> None:
    """Behind a predecessor at the same speed cap (a leader at the lane's limit) a truck cannot
    close a gap: its spacing error behind its slot does not hold up (20), and the event says so;
    ahead of its slot, or not at its cap, it still does."""
    for errors, capped, switches in (
        ((0.75, 0.0), {who}, True),  # behind, at its cap
        ((0.75, 0.0), set(), False),  # behind, below its cap: it can close the gap
        ((-0.75, 0.0), {who}, False),  # ahead of its slot: it can always drop back
        ((2.5, 0.0), {who}, False),  # far behind: a gap still to drive, not a shortfall
    ):
        sim = Sim(candidates=(("C", "V1"),))
        assert sim.step(cut_in("C", "V1")).phase is GG
        sim.capped = capped
        d = sim.step(errors={who: errors})
        assert (d.phase is LC) is switches, (errors, capped, d.reason)
        if switches:
            assert f"{who} 0.75 m behind its spacing, held at its speed cap" in d.events[-1].reason


def test_a_car_that_stays_in_the_rear_slot_aborts_the_cut_in() -> None:
    """At the platoon's rear no member can open a gap: a car in the platoon's lane between the
    candidate and the last member (one that follows the platoon) holds the cut-in, and once it
    has stayed gap_intruder_wait (2 s) the cut-in is aborted, with the reason, instead of
    waiting out manoeuvre_timeout (the corridor's first cut-in join, measured: 60 s, with a
    member's exit cut-out queued behind it). A car that leaves sooner only holds it; the last
    member ahead in the target lane is no intruder."""
    car = Neighbour("car7", 3.0, SPEED)
    sim = Sim(candidates=(("C", "V3"),), params=SafetyParams())
    assert sim.step(cut_in("C", "V3")).phase is GG
    d = sim.step(errors={"C": (1.0, 0.0)}, target_leader=car)
    assert d.phase is GG and d.events[-1].reason == (
        "cut-in of C behind V3: intruder car7 in the rear slot (3.0 m ahead of C): waiting up to "
        "2.00 s for it to leave (gap_intruder_wait 2 s)"
    )
    for _ in range(39):  # 1.95 s more: still held
        d = sim.step(target_leader=car)
        assert d.phase is GG and d.reason == "intruder car7 in the gap", d.reason
    d = sim.step(target_leader=car)
    assert d.phase is VF and d.reason == (
        "abort: cut-in of C behind V3: intruder car7 stayed in the rear slot 2.00 s "
        "(gap_intruder_wait 2 s): at the platoon's rear no member can open a gap"
    )
    assert sim.state.members == MEMBERS and sim.state.active is None
    # the last member ahead of it in the target lane, or a car beyond it (C is 13 m behind V3,
    # bumper to bumper): no intruder, the cut-in goes on
    for lead, phase in ((Neighbour("V3", 13.0, SPEED), GG), (Neighbour("car7", 60.0, SPEED), LC)):
        sim = Sim(candidates=(("C", "V3"),), params=SafetyParams())
        sim.step(cut_in("C", "V3"))
        for _ in range(60):
            d = sim.step(target_leader=lead)
            assert not [e for e in d.events if "rear slot" in e.reason]
        assert d.phase is phase, (lead, d.reason)  # (13 m to V3 is short of a safe gap)


def test_a_candidate_held_at_its_cap_behind_a_rear_slot_closes_up_in_the_platoons_lane() -> None:
    """Its own lane blocked (a car 2 s ahead of it at the platoon's speed), a candidate cannot
    reach a slot at the platoon's rear: within (22)'s e_x_max behind it, it changes lanes behind
    the slot and closes up there, with no member behind to open a gap (fsm.step's Notes). A slot
    with a member behind, a candidate that is not at its cap, or one beyond e_x_max, still
    waits for (20)."""
    for behind, e_x, capped, switches in (
        ("V3", 10.0, {"C"}, True),  # the rear slot, held at its cap
        ("V3", 10.0, set(), False),  # not at its cap: it can drive to its slot
        ("V3", 25.0, {"C"}, False),  # beyond e_x_max 20.1: the outer loop's bound
        ("V3", -10.0, {"C"}, False),  # ahead of its slot: it can always drop back
        ("V1", 10.0, {"C"}, False),  # V2 behind the slot: the gap is opened by it, for C
    ):
        sim = Sim(candidates=(("C", behind),), e_x_max=20.1)
        assert sim.step(cut_in("C", behind)).phase is GG
        sim.capped = capped
        d = sim.step(errors={"C": (e_x, 0.0)})
        assert (d.phase is LC) is switches, (behind, e_x, capped, d.reason)
        if not switches:
            assert "waiting for (20): C" in d.reason
            continue
        assert d.events[-1].reason.endswith(
            "C 10.00 m behind its slot at the platoon's rear, held at its speed cap: it closes up "
            "in the platoon's lane"
        )
        sim.capped = set()  # in the platoon's lane no car holds it back
        d = sim.step(lanes={"C": PL}, errors={"C": (8.0, 0.5)})
        assert d.phase is LC  # still changing lanes: e_y beyond e_y^s
        d = sim.step(errors={"C": (7.9, 0.01)})
        assert d.phase is VF and sim.state.members == ("V1", "V2", "V3", "C")
        assert d.events[-1].reason == (
            "C in the platoon's lane, 7.90 m behind its slot at the platoon's rear: it closes up "
            "as a rear join does"
        )
