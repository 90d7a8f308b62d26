"""The formation layer's rules (``controllers.formation``), without a simulator."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from controllers.errors import ParameterError
from controllers.formation import (
    CatchUp,
    FormationParams,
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

RULES = FormationParams()
FAR = math.inf  # a route to the road's end


CHAIN = (("V0", 500.0), ("V1", 475.0), ("V3", 450.0))


def tail(name="P0", last="V3", lane=0, size=3, busy="", route_left=FAR, leader="V0", chain=CHAIN):
    return Tail(name, leader, last, lane, size, busy, route_left, chain, 22.0)


def lone(vid, ahead=None, lane=0, route_left=FAR, s=300.0):
    return Lone(vid, lane, 22.0, s, ahead, route_left)


def test_a_truck_right_behind_a_platoon_joins_its_rear():
    joins, refusals = plan_joins([lone("T1", ("V3", 80.0))], [tail()], RULES)
    assert joins == [Join("T1", "V0", 80.0, platoon="P0")] and refusals == []


def test_beyond_the_look_ahead_nothing_happens():
    joins, refusals = plan_joins([lone("T1", ("V3", 200.5))], [tail()], RULES)
    assert joins == [] and refusals == []


@pytest.mark.parametrize(
    ("kw", "truck_kw", "reason"),
    [
        ({"size": 10}, {}, "the platoon would have 11 vehicles, above max_size 10"),
        ({"busy": "cut-in of V2 behind V1"}, {},
         "waits for the platoon's cut-in of V2 behind V1 (one manoeuvre at a time)"),
        ({"route_left": 800.0}, {}, "shares 800 m of road with it, less than shared_route 1000 m"),
        ({}, {"route_left": 900.0}, "shares 900 m of road with it, less than shared_route 1000 m"),
    ],
)  # fmt: skip
def test_a_join_is_refused_with_its_reason(kw, truck_kw, reason):
    joins, refusals = plan_joins([lone("T1", ("V3", 50.0), **truck_kw)], [tail(**kw)], RULES)
    assert joins == []
    assert [(r.truck, r.target, r.reason) for r in refusals] == [("T1", "P0", reason)]


def test_a_chain_of_lone_trucks_joins_front_to_back():
    # T2 behind T1 behind the platoon: both join, T2 behind T1, in one instant
    trucks = [lone("T2", ("T1", 60.0)), lone("T1", ("V3", 90.0))]
    joins, _ = plan_joins(trucks, [tail(size=9)], RULES)
    assert joins == [Join("T1", "V0", 90.0, platoon="P0")]  # T2 would make 11
    joins, _ = plan_joins(trucks, [tail()], RULES)
    assert joins == [Join("T1", "V0", 90.0, platoon="P0"), Join("T2", "V0", 60.0, platoon="P0")]


def test_two_lone_trucks_form_a_platoon_and_a_third_joins_it():
    trucks = [lone("T3", ("T2", 40.0)), lone("T1"), lone("T2", ("T1", 70.0))]
    joins, refusals = plan_joins(trucks, [], RULES)
    assert joins == [Join("T2", "T1", 70.0), Join("T3", "T1", 40.0)] and refusals == []


def test_a_platoon_in_another_lane_is_no_rear_join():
    joins, refusals = plan_joins([lone("T1", ("V3", 50.0), lane=1)], [tail()], RULES)
    assert joins == [] and refusals[0].reason == "in lane 1, the platoon in lane 0"


@pytest.mark.parametrize(("s", "behind", "dist"), [(460.0, "V1", 15.0), (410.0, "V3", 40.0),
                                                    (470.0, "V0", 30.0), (490.0, "V0", 10.0),
                                                    (440.0, "V1", 35.0)])  # fmt: skip
def test_a_truck_beside_a_platoon_cuts_in_at_the_slot_nearest_to_it(s, behind, dist):
    """The slots (25 m apart): behind V0 at V1's place (475 m), behind V1 at V3's (450 m),
    behind V3 one spacing further back (425 m). A truck beside V1 (470 m) takes V1's slot: V1
    drops back, rather than the truck a whole spacing."""
    joins, refusals = plan_joins([lone("T1", lane=1, s=s)], [tail()], RULES)
    assert joins == [Join("T1", "V0", dist, platoon="P0", behind=behind)] and refusals == []
    # one cut-in at a time: a second truck beside it waits (Remark 2)
    two = [lone("T1", lane=1, s=s), lone("T2", lane=1, s=s - 1.0)]
    joins, refusals = plan_joins(two, [tail()], RULES)
    assert [j.truck for j in joins] == ["T1"]
    assert [(r.truck, r.kind) for r in refusals] == [("T2", "busy")]


def test_a_cut_in_waits_while_its_own_lane_is_blocked_short_of_its_slot():
    """T1 at 440 m takes V1's slot at 450 m, 10 m ahead: a car 30 m ahead of it in its lane
    leaves 20 m there, less than 2 s at 22 m/s plus 2 m: refused (it could not reach the slot);
    at 60 m ahead it joins."""
    car = Lone("T1", 1, 22.0, 440.0, ("car7", 30.0), FAR)
    joins, refusals = plan_joins([car], [tail()], RULES)
    assert joins == [] and [(r.kind, r.target) for r in refusals] == [("blocked", "P0")]
    assert refusals[0].reason == ("car7, 30 m ahead of it in its lane, leaves 20 m at its slot "
                                  "10 m ahead: it could not reach it")  # fmt: skip
    joins, _ = plan_joins([replace(car, ahead=("car7", 60.0))], [tail()], RULES)
    assert [(j.truck, j.behind) for j in joins] == [("T1", "V1")]


def test_a_rear_slot_needs_its_own_lane_free_only_up_to_the_shortfall_it_may_close_up():
    """T1 at 420 m takes the rear slot behind V3 (at 425 m, 5 m ahead of it); it keeps 2 s at
    22 m/s plus 2 m (46 m) to a car ahead in its lane. A car 40 m ahead blocks that slot for a
    candidate that must reach it in its own lane (35 m left there), but not for one that may
    change lanes up to 20.1 m (e_x^max) behind a rear slot and close up in the platoon's lane
    (55 m left there); a car 10 m ahead blocks even that. A slot with a member behind it needs
    its lane free up to the slot itself whatever the shortfall allowed."""
    car = Lone("T1", 1, 22.0, 420.0, ("car7", 40.0), FAR)
    joins, refusals = plan_joins([car], [tail()], RULES)
    assert joins == [] and [r.kind for r in refusals] == ["blocked"]
    joins, refusals = plan_joins([car], [tail()], RULES, rear_shortfall=20.1)
    assert [(j.truck, j.behind) for j in joins] == [("T1", "V3")] and refusals == []
    joins, refusals = plan_joins([replace(car, ahead=("car7", 10.0))], [tail()], RULES, 20.1)
    assert joins == [] and [r.kind for r in refusals] == ["blocked"]
    # (10 - (5 - 20.1) = 25.1 m left 20.1 m behind the slot)
    assert refusals[0].reason == ("car7, 10 m ahead of it in its lane, leaves 25 m 20 m behind "
                                  "its slot 5 m ahead: it could not reach it")  # fmt: skip
    mid = Lone("T1", 1, 22.0, 440.0, ("car7", 50.0), FAR)  # V1's slot at 450 m, V3 behind it
    joins, refusals = plan_joins([mid], [tail()], RULES, rear_shortfall=20.1)
    assert joins == [] and [r.kind for r in refusals] == ["blocked"]


@pytest.mark.parametrize(("lane", "s"), [(1, 510.0), (1, 390.0), (2, 460.0)])
def test_no_cut_in_ahead_of_the_leader_far_behind_or_two_lanes_away(lane, s):
    assert plan_joins([lone("T1", lane=lane, s=s)], [tail()], RULES) == ([], [])


def test_a_cut_in_waits_for_a_busy_platoon():
    joins, refusals = plan_joins([lone("T1", lane=1, s=460.0)], [tail(busy="cut-out of V1")],
                                 RULES)  # fmt: skip
    assert joins == [] and [(r.target, r.kind) for r in refusals] == [("P0", "busy")]


def test_a_vehicle_between_is_no_join():
    # the vehicle directly ahead is a car: the platoon beyond it is not the truck's to join
    joins, refusals = plan_joins([lone("T1", ("car7", 30.0))], [tail()], RULES)
    assert joins == [] and refusals == []


@pytest.mark.parametrize(
    ("kw", "field", "match"),
    [
        ({"look_ahead": 0.0}, "look_ahead", "expected a positive number"),
        ({"max_size": 1}, "max_size", "expected a whole number >= 2"),
        ({"max_size": 2.5}, "max_size", "expected a whole number >= 2"),
        ({"catch_up_margin": -1.0}, "catch_up_margin", "expected a positive number"),
        ({"shared_route": -5.0}, "shared_route", "expected"),
    ],
)
def test_bad_rules_are_named(kw, field, match):
    with pytest.raises(ParameterError) as e:
        FormationParams(**kw)
    assert e.value.field == field and match in e.value.message


def test_penetration_draws_a_share_alike_in_every_run_with_the_seed():
    types = frozenset({"truck"})
    ids = [f"flow.{i}" for i in range(4000)]
    a = [capable(v, "truck", types, 0.25, seed=7) for v in ids]
    assert a == [capable(v, "truck", types, 0.25, seed=7) for v in reversed(ids)][::-1]
    assert abs(sum(a) / len(a) - 0.25) < 0.02  # 3 sigma of a binomial share is 0.021
    b = [capable(v, "truck", types, 0.25, seed=8) for v in ids]
    assert a != b
    assert not capable("car.1", "car", types, 1.0, seed=7)
    assert all(capable(v, "truck", types, 1.0, seed=7) for v in ids[:50])
    assert not any(capable(v, "truck", types, 0.0, seed=7) for v in ids[:50])


def head(name="P1", leader="W0", ahead=("V3", 60.0), size=3, busy="", lane=0, route_left=FAR,
         v=22.0):  # fmt: skip
    return Head(name, leader, lane, size, busy, ahead, route_left, 300.0, v)


def test_a_platoon_right_behind_another_merges_into_its_rear():
    merges, refusals = plan_merges([head()], [tail(), tail("P1", "W2", leader="W0")], RULES)
    assert merges == [Merge("P1", "P0", 60.0)] and refusals == []


@pytest.mark.parametrize(
    ("head_kw", "tail_kw", "reason"),
    [
        ({"size": 5}, {"size": 6}, "the platoon would have 11 vehicles, above max_size 10"),
        ({"busy": "cut-out of W2"}, {}, "waits for the platoon's cut-out of W2"),
        ({}, {"busy": "cut-in of V2"}, "waits for the platoon's cut-in of V2"),
        ({"lane": 1}, {}, "in lane 1, the platoon in lane 0"),
        ({"v": 12.8}, {}, "at 12.8 m/s, the platoon at 22.0 m/s: no merge below 15 m/s"),
        ({}, {"v": 9.0}, "at 22.0 m/s, the platoon at 9.0 m/s: no merge below 15 m/s"),
    ],
)
def test_a_merge_is_refused_with_its_reason(head_kw, tail_kw, reason):
    t = tail(**{k: v for k, v in tail_kw.items() if k != "v"})
    t = replace(t, v=tail_kw.get("v", t.v))
    merges, refusals = plan_merges([head(**head_kw)], [t], RULES)
    assert merges == [] and len(refusals) == 1
    assert refusals[0].target == "P0" and refusals[0].reason.startswith(reason)


def test_a_platoon_merged_into_does_not_merge_itself_in_the_same_instant():
    # P2 behind P1 behind P0: P1 merges into P0; P2 waits for the next instant (P1's rear
    # is P0's then)
    heads = [head("P1", "W0", ("V3", 50.0)), head("P2", "X0", ("W2", 40.0))]
    tails = [tail(), tail("P1", "W2", leader="W0"), tail("P2", "X2", leader="X0")]
    merges, _ = plan_merges(heads, tails, RULES)
    assert merges == [Merge("P1", "P0", 50.0)]


def test_a_platoon_does_not_merge_into_itself():
    """Regression: after a collision a member's pose can be ahead of its own leader, and the
    leader's leader in SUMO is then its own platoon's last vehicle; that is no merge (it crashed
    the loop, which emptied the platoon it merged into)."""
    own = tail(last="V2", chain=(("V0", 1220.8), ("V1", 1225.8), ("V2", 1221.0)))
    merges, refusals = plan_merges([head("P0", "V0", ("V2", -11.8))], [own], RULES)
    assert merges == [] and refusals == []


def test_no_cut_in_join_at_another_speed():
    """A truck much slower than the platoon (on an acceleration lane) does not cut in."""
    slow = Lone("T1", 1, 15.0, 460.0, None, FAR)
    joins, refusals = plan_joins([slow], [tail()], RULES)
    assert joins == [] and [r.kind for r in refusals] == ["speed"]
    assert refusals[0].reason.startswith("at 15.0 m/s, the platoon at 22.0 m/s")


def test_no_cut_in_join_in_congestion():
    joins, refusals = plan_joins([Lone("T1", 1, 8.0, 460.0, None, FAR)],
                                 [replace(tail(), v=8.0)], RULES)  # fmt: skip
    assert joins == [] and refusals[0].reason.endswith("no cut-in join below 15 m/s")


# ------------------------------------------------------------------------- catch-up
#: the rules with catch-ups on (off by default)
CATCH = replace(RULES, catch_up_range=500.0)


def at(vid, s, v=25.0, lane=0, route_left=FAR):
    """A lone truck at its limiter, far from any other vehicle."""
    return Lone(vid, lane, v, s, None, route_left)


def test_the_truck_ahead_slows_for_the_one_behind_within_catch_up_range():
    """Trucks at one limiter keep their gaps: the front one slows by catch_up_margin."""
    (c,) = plan_catch_ups([at("A", 1000.0), at("B", 600.0)], [], [], CATCH)
    assert c == CatchUp("B", "A", "A", 400.0, 25.0 - CATCH.catch_up_margin)
    assert plan_catch_ups([at("A", 1000.0), at("B", 450.0)], [], [], CATCH) == []  # 550 m
    assert plan_catch_ups([at("A", 1000.0), at("B", 600.0)], [], [], RULES) == []  # off: default


@pytest.mark.parametrize(
    ("a", "b", "why"),
    [
        (dict(lane=1), {}, "another lane"),
        ({}, dict(v=28.5), "catches up at its own speed already"),
        ({}, dict(v=22.0), "held up behind slower traffic: no slowing the front one by 6 m/s"),
        (dict(v=14.0), dict(v=14.0), "congestion"),
        # after 400 m at 3 m/s (about 2.9 km at 22 m/s) less than 1 km would be left
        (dict(route_left=3800.0), {}, "the front one leaves too soon"),
        ({}, dict(route_left=4300.0), "the rear one leaves too soon"),
    ],
)
def test_no_catch_up_where_a_rule_does_not_hold(a, b, why):
    assert plan_catch_ups([at("A", 1000.0, **a), at("B", 600.0, **b)], [], [], CATCH) == [], why


def test_a_chain_of_trucks_catches_up_pair_by_pair():
    """B catches up with A; C, behind B, waits (B is not slowed while it catches up)."""
    plan = plan_catch_ups([at("C", 300.0), at("A", 1000.0), at("B", 700.0)], [], [], CATCH)
    assert [(c.rear, c.front) for c in plan] == [("B", "A")]


def test_a_platoon_catches_up_with_a_formed_platoon_and_a_truck_with_a_platoon():
    front = tail("P1", last="W2", size=3, leader="W0",
                 chain=(("W0", 1070.0), ("W1", 1035.0), ("W2", 1000.0)))  # fmt: skip
    front = replace(front, v=25.0)
    head = Head("P2", "X0", 0, 2, "", None, FAR, 650.0, 25.0)
    (c,) = plan_catch_ups([], [head], [front], CATCH)
    assert (c.rear, c.front, c.target, c.gap) == ("X0", "W0", "P1", 350.0)
    (c,) = plan_catch_ups([at("T", 700.0)], [], [front], CATCH)  # a lone truck, too
    assert (c.rear, c.front, c.target) == ("T", "W0", "P1")
    # not into a busy platoon, nor beyond max_size, nor a platoon that keeps its own speed
    assert plan_catch_ups([at("T", 700.0)], [], [replace(front, busy="cut-in of V2")], CATCH) == []
    assert plan_catch_ups([at("T", 700.0)], [], [replace(front, size=10)], CATCH) == []
    assert plan_catch_ups([at("T", 700.0)], [], [front], CATCH, steady={"P1"}) == []
    # nor past a platoon that keeps its own speed to a truck beyond it
    plan = plan_catch_ups([at("A", 1500.0), at("T", 700.0)], [], [front], CATCH, steady={"P1"})
    assert plan == []


def test_a_catch_up_goes_on_once_the_front_truck_has_slowed():
    """Once slowed, the front truck is catch_up_margin slower: the catch-up goes on (no
    flip-flop between slowing and releasing it), and ends once a rule no longer holds."""
    slowed = [at("A", 1000.0, v=22.0), at("B", 700.0)]
    assert plan_catch_ups(slowed, [], [], CATCH) == []  # B catches up by itself
    before = {"B": CatchUp("B", "A", "A", 300.0, 22.0)}
    (c,) = plan_catch_ups(slowed, [], [], CATCH, ongoing=before)
    assert (c.rear, c.front, c.speed) == ("B", "A", 22.0)
    # its speed stays, though the rear has slowed behind a vehicle that follows the front one
    (c,) = plan_catch_ups([at("A", 1000.0, v=22.0), at("B", 800.0, v=20.0)], [], [], CATCH,
                          ongoing=before)  # fmt: skip
    assert c.speed == 22.0
    (c,) = plan_catch_ups([at("A", 1000.0, v=22.0), at("B", 800.0, v=26.0)], [], [], CATCH,
                          ongoing=before)  # fmt: skip
    assert c.speed == 23.0  # it rises with the rear's
    assert plan_catch_ups([at("A", 1000.0, v=22.0, lane=1), at("B", 700.0)], [], [], CATCH,
                          ongoing=before) == []  # fmt: skip


def test_a_truck_about_to_join_is_not_slowed_for_one_behind():
    a = Lone("A", 0, 25.0, 1000.0, ("V3", 60.0), FAR)  # right behind P0's last vehicle
    front = replace(tail(), v=25.0, chain=(("V0", 1130.0), ("V1", 1095.0), ("V3", 1060.0)))
    assert plan_catch_ups([a, at("B", 700.0)], [], [front], CATCH, steady={"P0"}) == []


def test_an_intruder_timer_of_a_platoon_merged_away_is_not_this_platoons():
    """Regression (the corridor's 10 minutes crashed with a KeyError): a member that followed an
    intruder in platoon P10, which then merged into P1, left P10's timer behind; P1's split
    check must neither take it for its own nor delete a key it does not have."""
    from types import SimpleNamespace

    from platoon_cosim.loop import _Former

    former = object.__new__(_Former)
    former.intruded = {("P10", "A", "X"): 0.0}  # P10's, stale: P10 merged into P1
    former.formation = SimpleNamespace(rules=replace(RULES, intruder_split=10.0))
    splits: list[tuple[int, str]] = []
    former._split = lambda run, k, step, why: splits.append((k, why))  # type: ignore[method-assign]
    state = SimpleNamespace(intruder_of=(), members=["A"], active=None)
    run = SimpleNamespace(spec=SimpleNamespace(name="P1"), controller=SimpleNamespace(state=state))
    former._split_at_intruders(run, SimpleNamespace(time=100.0))
    assert splits == [] and former.intruded == {("P10", "A", "X"): 0.0}
    state.intruder_of = (("A", "X"),)  # now A follows X in P1: P1's own timer, then its split
    former._split_at_intruders(run, SimpleNamespace(time=100.0))
    former._split_at_intruders(run, SimpleNamespace(time=111.0))
    assert splits == [(0, "X in front of A for 11 s")]


def test_a_join_is_not_complete_against_an_intruder():
    """A joining truck whose spacing error is read against a car that squeezed in ahead of it
    (seen in the corridor: a join from 199 m "complete" after 4.2 s) has not joined; once it
    follows its platoon's own vehicle again with a closed gap, it has."""
    from types import SimpleNamespace

    from platoon_cosim.loop import _Former

    former = object.__new__(_Former)
    former.joining = {"A": ("P1", 10.0)}
    former.join_times, former.aborted = [], 0
    events: list[str] = []
    former.rec = SimpleNamespace(event=lambda e, platoon="": events.append(e.reason))
    state = SimpleNamespace(intruder_of=(("A", "car7"),), members=["V0", "A"], active=None)
    ctrl = SimpleNamespace(state=state, trucks={"V0": None, "A": None}, forming=lambda v: False)
    run = SimpleNamespace(spec=SimpleNamespace(name="P1"), controller=ctrl)
    out = SimpleNamespace(errors={"A": (0.2, 0.0)})  # closed, but against car7
    former.completed(14.2, run, out)  # type: ignore[arg-type]
    assert events == [] and "A" in former.joining
    state.intruder_of = ()  # car7 has gone: A follows V0, its gap closed
    former.completed(30.0, run, out)  # type: ignore[arg-type]
    assert events == ["join complete: A in P1 after 20.0 s"] and former.join_times == [20.0]
