"""Platoons formed from traffic in SUMO (issue #20, ``[formation]``): rear joins, new platoons
from lone trucks, merges, the maximum size and the penetration draw.

Scenarios written by :func:`variants.make_platoons`: a configured platoon P0 (leader V0 and one
member V1 at 22 m/s) and platoon-capable trucks that SUMO drives behind it in the same lane, on
the straight highway and on the 600 m curve drawn every 20 m, with background traffic of
600 veh/h per lane.

* ``join-merge``: T1 (68 m behind P0) joins P0's rear; T2 and T3 (248 m further back, beyond
  the look-ahead, 60 m apart) form P1, led by T2, and P1 merges into P0 once it has caught
  up.
* ``join-merge-curve``: the same on the curve, with everything on the arc from 20 s on.
* ``max-size``: the same with ``max_size = 3``: T1 fills P0, P1 may not merge.
* ``cut-in-join``: T1, beside P0 (V0, V1, V3) in the next lane between V1 and V3, 8 m behind
  V1, joins by the paper's cut-in at the slot nearest to it: behind V0, V1 dropping back.
* ``split``: P0 with four members and ``max_size = 3``: V3's successor V4 leads the rest as a
  platoon of its own.
* ``intruder-split``: a car between V1 and V3 keeps the platoon's speed; V3 follows it and,
  after ``intruder_split``, leads a platoon of its own.
* ``catch-up``: two lone trucks 270 m apart, beyond the look-ahead, at the same limiter, with
  ``catch_up_range = 500``: T1 slows by ``catch_up_margin`` until T2 is close enough to form a
  platoon with it.
* ``penetration``: six trucks behind P0, a share of 0.5 of the type platoon-capable: exactly
  those that :func:`controllers.formation.capable` draws with the run's seed join.

Each run is ``platoon-cosim run`` in its own process, two at a time.
"""

from __future__ import annotations

import re
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from test_cosim import run_cli
from variants import (
    PlatoonLayout,
    Run,
    RunPool,
    build,
    envelope_problems,
    make_platoons,
    worst_lateral_error,
)

from controllers.formation import capable
from controllers.vehicle import VehicleParams
from platoon_cosim.loop import LEADER_ACCEL_SHARE
from platoon_cosim.outputs import read_fcd

END = 120.0  # [s]
SEED = 1
SPEED = 22.0  # [m/s]
P0 = PlatoonLayout("V0", ("V1",), head=1000.0)
TRUCKS = (("T1", 900.0, 0), ("T2", 640.0, 0), ("T3", 580.0, 0))
SIX = tuple((f"T{i}", 820.0 - 60.0 * i, 0) for i in range(1, 7))
CASES: dict[str, dict[str, Any]] = {
    "join-merge": dict(road="straight", lone=TRUCKS, formation={"vtypes": '["platoon_truck"]'}),
    "join-merge-curve": dict(road="curve600", lone=TRUCKS,
                             formation={"vtypes": '["platoon_truck"]'}),
    "max-size": dict(road="straight", lone=TRUCKS,
                     formation={"vtypes": '["platoon_truck"]', "max_size": 3}),
    # T1 beside P0 in the next lane, between V1 and V3, 8 m behind V1 (12 m ahead of V3): the
    # slot nearest to it is V1's, behind V0
    "cut-in-join": dict(road="straight", lone=(("T1", 972.0, 1),), members=("V1", "V3"),
                        formation={"vtypes": '["platoon_truck"]'}),
    # a configured platoon of five vehicles, max_size 3: it splits at once
    "split": dict(road="straight", lone=(), members=("V1", "V3", "V4", "V5"),
                  formation={"vtypes": '["platoon_truck"]', "max_size": 3}),
    # a car between V1 and V3 at the platoon's speed, which stays: V3 follows it, and after
    # intruder_split (10 s here) the platoon splits in front of V3
    "intruder-split": dict(road="straight", lone=(), policy="constant-time-headway",
                           cars=(("C1", 950.0),), members=("V1", "V3"),
                           formation={"vtypes": '["platoon_truck"]', "intruder_split": 10.0}),
    "penetration": dict(road="straight", lone=SIX,
                        formation={"vtypes": '["platoon_truck"]', "penetration": 0.5}),
    # two lone trucks 270 m apart at the same 25 m/s limiter (the corridor's trucks'), P0 far
    # ahead: T1 slows for T2; T2's join from 200 m at about 2.5 m/s takes some 90 s
    "catch-up": dict(road="straight", lone=(("T1", 600.0, 0), ("T2", 330.0, 0)), head=3000.0,
                     limiter=25.0, end=150.0,
                     formation={"vtypes": '["platoon_truck", "limited_truck"]',
                                "catch_up_range": 500.0}),
}  # fmt: skip


class Runs(RunPool):
    """The cases' runs (:class:`variants.RunPool`)."""

    def submit(self, name: str) -> None:
        case = CASES[name]
        network = self.networks[case["road"]]
        shift = 0.0
        if network.arc is not None:  # the leader 10 m before the arc: all depart on the approach
            shift = network.arc[0] - 10.0 - P0.head
        p0 = PlatoonLayout(**{**P0.__dict__, "head": case.get("head", P0.head) + shift,
                              "members": case.get("members", P0.members),
                              "policy": case.get("policy", P0.policy)})  # fmt: skip
        lone = tuple((vid, pos + shift, lane) for vid, pos, lane in case["lone"])
        end = case.get("end", END)
        folder = make_platoons(self.root / name, network, [p0], speed=SPEED, end=end,
                               lone=lone, formation=case["formation"])  # fmt: skip
        if case.get("cars"):  # cars that keep the platoon's speed (no dawdling, no lane change)
            routes = folder / "routes.rou.xml"
            text = routes.read_text()
            cars = "".join(
                f'    <vehicle id="{vid}" type="steady_car" route="main" depart="0" '
                f'departPos="{pos + shift:.1f}" departLane="0" departSpeed="{SPEED}" '
                'insertionChecks="none"/>\n'
                for vid, pos in case["cars"]
            )
            vtype = (f'    <vType id="steady_car" vClass="passenger" length="4.5" '
                     f'maxSpeed="{SPEED}" speedFactor="1" sigma="0" lcSpeedGain="0" '
                     'lcKeepRight="0"/>\n')  # fmt: skip
            i = text.index("    <route id=")
            text = text[:i] + vtype + text[i:]
            j = text.index('    <vehicle id="V0"')
            routes.write_text(text[:j] + cars + text[j:])
        if case.get("limiter"):  # the lone trucks of a vType with a speed limiter
            routes = folder / "routes.rou.xml"
            text = routes.read_text()
            ids = [vid for vid, _, _ in case["lone"]]
            for vid in ids:
                text = text.replace(
                    f'id="{vid}" type="platoon_truck"', f'id="{vid}" type="limited_truck"'
                )
            own = re.search(r'<vType id="platoon_truck" [^>]*/>', text)
            assert own is not None
            limited = re.sub(r'maxSpeed="[\d.]+"', f'maxSpeed="{case["limiter"]}"',
                             own[0].replace("platoon_truck", "limited_truck"))  # fmt: skip
            routes.write_text(text.replace(own[0], own[0] + "\n    " + limited, 1))
        out = self.root / f"{name}-out"
        self.start(
            name, lambda: Run(dict(case, folder=folder), out, run_cli(folder, out, end, seed=SEED))
        )


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory):
    r = Runs(tmp_path_factory.mktemp("formation"))
    for name in CASES:
        r.submit(name)
    yield r
    r.close()


def reasons(run: Run, prefix: str) -> list[tuple[str, str]]:
    ev = run.events
    hits = ev[ev["reason"].str.startswith(prefix)]
    return list(zip(hits["vehicle"], hits["reason"], strict=True))


cases = pytest.mark.parametrize("case", list(CASES))


#: Cases whose first second has a SUMO-driven vehicle braking hard right ahead of a truck
#: (its vType's decel is 6 m/s^2), and that vehicle: ``split``'s V4, handed to SUMO's driver
#: 8 m behind V3, which SUMO brakes at 4.7-6 m/s^2 to open its own gap (a defect of the split's
#: handover, README "Leave and split"), and ``intruder-split``'s C1, inserted 10 m ahead of V3
#: without insertion checks, braking at 4.5 m/s^2. Collision avoidance, which reads the braking
#: ahead, brakes the truck behind beyond d_max there (an emergency braking, held to the
#: emergency envelope); nowhere else.
HARD_BRAKING_AHEAD = {"split": ("V5", "V4"), "intruder-split": ("V3", "C1")}


def problems(run: Run, case: str) -> list[str]:
    """The envelope's problems of ``run``, an emergency braking of HARD_BRAKING_AHEAD allowed."""
    from controllers.coordinator import BRAKING_HARD

    if case not in HARD_BRAKING_AHEAD:
        return envelope_problems(run.summary)
    truck, ahead = HARD_BRAKING_AHEAD[case]
    ev = run.events
    emergencies = ev[ev["reason"].str.startswith("emergency braking:")]
    for t, vid, reason in zip(emergencies["t"], emergencies["vehicle"], emergencies["reason"],
                              strict=True):  # fmt: skip
        hit = re.search(rf"behind {ahead}: .*it brakes at ([\d.]+) m/s\^2$", reason)
        assert vid == truck and t < 2.0 and hit and float(hit[1]) >= BRAKING_HARD, (
            reason
        )  # (rounded)
    return envelope_problems(run.summary, emergency_braking=True)


@cases
def test_no_collision_and_the_envelope_held(runs, case):
    run = runs.get(case)
    assert run.summary["collisions_platoon"] == 0, run.summary["collisions"]
    assert run.summary["min_gap_m"] >= 2.0
    found = problems(run, case)
    assert not found, found
    worst = worst_lateral_error(run.ts, run.summary["envelope"]["lane_changes"])
    assert abs(worst["e_y"]) <= build.LANE_WIDTH / 2, worst.to_dict()


@pytest.mark.parametrize("case", ["join-merge", "join-merge-curve"])
def test_a_rear_join_a_new_platoon_and_a_merge(runs, case):
    run = runs.get(case)
    joined = reasons(run, "joined:")
    assert [v for v, _ in joined] == ["T1", "T3"], joined
    assert re.fullmatch(r"joined: T1 joins P0 at its rear behind V1 \((67\.9|68\.0) m ahead\)",
                        joined[0][1]), joined  # fmt: skip
    assert joined[1][1].startswith("joined: T3 joins P1 at its rear behind T2 ("), joined
    assert reasons(run, "formed:") == [("T2", "formed: P1 led by T2 in lane 0")]
    (merged,) = reasons(run, "merged:")
    assert merged[0] == "T2" and merged[1].startswith("merged: P1 (T2, T3) joins P0 at its rear "
                                                      "behind T1")  # fmt: skip
    assert merged[1].endswith("P0 has 5 vehicles")
    done = dict(reasons(run, "join complete:"))
    assert set(done) >= {"T1", "T3"}, done
    # each truck's rows name its platoon: T2 and T3 in P1 until the merge, in P0 after it
    ev, ts = run.events, run.ts
    t_merge = float(ev.loc[ev["reason"].str.startswith("merged:"), "t"].iloc[0])
    t3 = ts[ts["vehicle"] == "T3"]
    assert set(t3.loc[t3["t"] < t_merge, "platoon"]) == {"P1"}
    assert set(t3.loc[t3["t"] > t_merge, "platoon"]) == {"P0"}
    t2 = ts[ts["vehicle"] == "T2"]  # SUMO drove it as P1's leader: rows from the merge on
    assert t2["t"].min() >= t_merge - 1e-6 and set(t2["platoon"]) == {"P0"}
    f = run.summary["formation"]  # the fleet's figures
    # V1 (configured) and T1-T3 are of the capable type; V0 is not
    assert (f["capable_trucks"], f["platoons_formed"], f["joins"], f["merges"]) == (4, 1, 2, 1)
    assert f["joins_completed"] >= 2 and f["joins_aborted"] == 0
    assert 0.5 < f["share_km_in_platoon"] <= 1.0  # V1, T1-T3 from the start, T2 after it leads
    assert f["platoons_at_once_max"] == 2 and set(f["size_seconds"]) <= {"2", "3", "4", "5"}
    assert f["size_seconds"]["5"] > 0  # P0 at its five vehicles after the merge
    p0, p1 = run.summary["platoons"]["P0"], run.summary["platoons"]["P1"]
    assert p0["trucks"] == ["T1", "T2", "T3", "V1"] and p1["leader"] == "T2"
    # the members caught up and closed their gaps: all of P0 in place at the end
    last = ts[(ts["t"] >= END - 2.0) & (ts["platoon"] == "P0")]
    assert set(last["vehicle"]) == {"V1", "T1", "T2", "T3"}
    assert last["e_x"].abs().max() < 0.5, last.groupby("vehicle")["e_x"].describe()


@pytest.mark.parametrize("case", ["join-merge", "join-merge-curve"])
def test_the_time_space_samples_name_each_vehicle_s_platoon(runs, case):
    """``time_space.parquet`` (and so ``time-space.png`` and ``--gui``'s colours): every vehicle
    on the road each second, labelled with its platoon from the moment it belongs to one."""
    run = runs.get(case)
    pos = pd.read_parquet(run.out / "time_space.parquet")
    assert list(pos.columns) == ["t", "vehicle", "s", "lane", "v", "platoon"]
    times = np.unique(pos["t"])
    assert np.allclose(np.diff(times), 1.0) and times[-1] >= END - 1.0
    ev = run.events
    when = {r.split(":")[0]: float(t) for t, r in zip(ev["t"], ev["reason"], strict=True)
            if r.startswith(("formed:", "merged:"))}  # fmt: skip
    t1_joined = float(ev.loc[ev["reason"].str.startswith("joined: T1"), "t"].iloc[0])

    def label(vid: str, lo: float, hi: float) -> set[str]:
        me = pos[(pos["vehicle"] == vid) & (pos["t"] > lo + 0.5) & (pos["t"] < hi - 0.5)]
        assert not me.empty, (vid, lo, hi)
        return set(me["platoon"])

    assert label("V0", 0.0, END) == {"P0"} and label("V1", 0.0, END) == {"P0"}
    assert label("T1", t1_joined, END) == {"P0"}  # T1-T3 join or form at the first instant
    assert label("T2", when["formed"], when["merged"]) == {"P1"}
    assert label("T2", when["merged"], END) == {"P0"}
    assert set(pos.loc[pos["vehicle"].str.startswith("cars"), "platoon"]) == {""}
    # s is the centre along the road: it grows with each vehicle's speed, 1 s apart
    v0 = pos[pos["vehicle"] == "V0"].sort_values("t")
    ds = np.diff(v0["s"].to_numpy())
    mean_v = 0.5 * (v0["v"].to_numpy()[1:] + v0["v"].to_numpy()[:-1])
    assert np.abs(ds - mean_v).max() < 0.5  # [m] over 1 s (junctions shift SUMO's lengths)


def test_a_truck_ahead_slows_for_one_behind_at_the_same_limiter(runs):
    """Trucks at one speed limiter never close a gap: T1 slows by ``catch_up_margin`` (gently)
    until T2 is within the look-ahead, then the two form a platoon and T2 joins it."""
    run = runs.get("catch-up")
    (start,) = reasons(run, "catch-up:")
    assert start[0] == "T2" and re.fullmatch(
        r"catch-up: T1 slows to (\d+\.\d) m/s for T2, 270 m behind T1", start[1]
    ), start
    assert reasons(run, "formed:") == [("T1", "formed: P1 led by T1 in lane 0")]
    (joined,) = reasons(run, "joined:")
    assert joined[0] == "T2" and "joins P1 at its rear behind T1" in joined[1]
    assert not reasons(run, "catch-up ended:")  # it ended in the platoon, so no such event
    assert "T2" in dict(reasons(run, "join complete:"))
    f = run.summary["formation"]
    assert (f["catch_ups"], f["joins"], f["joins_completed"]) == (1, 1, 1)
    ev = run.events
    t0 = float(ev.loc[ev["reason"].str.startswith("catch-up:"), "t"].iloc[0])
    t1 = float(ev.loc[ev["reason"].str.startswith("formed:"), "t"].iloc[0])
    pos = pd.read_parquet(run.out / "time_space.parquet")
    t1_v = pos[pos["vehicle"] == "T1"].set_index("t")["v"]
    t2_v = pos[pos["vehicle"] == "T2"].set_index("t")["v"]
    target = float(start[1].split("slows to ")[1].split(" ")[0])
    # T2's speed less catch_up_margin (T2 departs at 22 m/s and accelerates to its limiter)
    assert target == pytest.approx(float(t2_v[t2_v.index <= t0 + 1.0].iloc[-1]) - 3.0, abs=0.6)
    during = t1_v[(t1_v.index > t0 + 5.0) & (t1_v.index <= t1)]
    assert during.to_numpy() == pytest.approx(25.0 - 3.0, abs=0.3)  # its limiter less 3 m/s
    assert np.diff(t1_v.to_numpy()).min() >= -1.0 - 0.05  # at 1 m/s^2 at most, each second


def test_the_maximum_size_is_kept(runs):
    run = runs.get("max-size")
    ts = run.ts
    last = ts[ts["t"] >= END - 1.0]
    sizes = last.groupby("platoon")["vehicle"].nunique() + 1  # the leader
    assert sizes.max() <= 3, sizes
    assert reasons(run, "merged:") == []
    refused = reasons(run, "refused:")
    assert any(v == "T2" and "above max_size 3" in r for v, r in refused), refused
    # a refusal is reported once, not at every instant
    assert len(refused) == len(set(refused))


def test_the_penetration_draw_decides_who_joins(runs):
    run = runs.get("penetration")
    drawn = {vid for vid, _, _ in SIX if capable(vid, "platoon_truck", frozenset({"platoon_truck"}),
                                                0.5, SEED)}  # fmt: skip
    assert 0 < len(drawn) < len(SIX)  # the seed draws some, not all (else the test says nothing)
    # only drawn trucks platoon (as members, or as the leaders of new platoons), and some do (a
    # drawn truck behind one that is not may never come right behind a platoon)
    platooned = set(run.ts["vehicle"]) - {"V1"}
    leaders = {r.split(" led by ")[1].split()[0] for _, r in reasons(run, "formed:")}
    assert platooned and platooned | leaders <= drawn, (platooned, leaders, drawn)


def test_a_formed_leader_accelerates_as_its_members_can(runs):
    """SUMO drives P1's leader T2 with at most LEADER_ACCEL_SHARE of a truck's engine
    acceleration at its speed (its vType's accel is 1 m/s^2 at any speed); the fcd of a run
    with [formation] holds every vehicle."""
    run = runs.get("join-merge")
    fcd = read_fcd(run.out, ("t", "id", "speed"))
    assert len(set(fcd["id"])) > 10  # the background traffic too
    ev = run.events
    t_merge = float(ev.loc[ev["reason"].str.startswith("merged:"), "t"].iloc[0])
    t_formed = float(ev.loc[ev["reason"].str.startswith("formed:"), "t"].iloc[0])
    leads = fcd["t"].between(t_formed + 0.1, t_merge)  # from the first step it leads P1
    t2 = fcd[(fcd["id"] == "T2") & leads].sort_values("t")
    v, t = t2["speed"].to_numpy(float), t2["t"].to_numpy(float)
    a = np.diff(v) / np.diff(t)
    truck = VehicleParams.default_truck()
    can = np.array([(truck.drive_force_limit(x) - truck.resistance(x)) / truck.m for x in v[:-1]])
    worst = float(np.max(a - LEADER_ACCEL_SHARE * can))
    assert worst <= 0.02, worst  # SUMO applies the new accel from the next step
    assert a.max() > 0.1  # it did accelerate (the limit bound, not the leader's own wish)


# -- exits: a member that joined from traffic leaves by its ramp; a leader that exits ------------
OFF_RAMP = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "off_ramp_cut_out"
EXIT_END = 95.0  # [s] (the bundled scenario's end)


def _exit_scenario(dst: Path, leader_route: str) -> Path:
    """The bundled ``off_ramp_cut_out`` with V0 and V1 the only configured platoon, V2 (its
    route takes the off-ramp) and V3 platoon-capable trucks that SUMO drives, and V0 on
    ``leader_route``."""
    shutil.copytree(OFF_RAMP, dst)
    routes = dst / "routes.rou.xml"
    text = routes.read_text()
    text = text.replace('<vehicle id="V0" type="leader_truck" route="main"',
                        f'<vehicle id="V0" type="leader_truck" route="{leader_route}"')  # fmt: skip
    routes.write_text(text)
    toml = dst / "platoon.toml"
    text = toml.read_text()
    text = text.replace('members = ["V1", "V2", "V3"]', 'members = ["V1"]')
    text = text[: text.index("[[manoeuvre]]")] + (
        '[formation]\nvtypes = ["platoon_truck"]\nroad = "through"\n'
    )
    toml.write_text(text)
    return dst


@pytest.fixture(scope="module")
def exits(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    root = tmp_path_factory.mktemp("exits")
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {}
    for name, route in (("member-exits", "main"), ("leader-exits", "exit")):
        folder = _exit_scenario(root / name, route)
        out = root / f"{name}-out"
        futures[name] = pool.submit(
            lambda f=folder, o=out: Run({}, o, run_cli(f, o, EXIT_END, seed=SEED))
        )
    runs = {name: f.result() for name, f in futures.items()}
    pool.shutdown()
    return runs


def test_a_member_that_joined_from_traffic_leaves_by_its_ramp(exits):
    run = exits["member-exits"]
    assert run.summary["collisions_platoon"] == 0
    assert not envelope_problems(run.summary), envelope_problems(run.summary)
    assert [v for v, _ in reasons(run, "joined:")] == ["V2", "V3"]
    ev = run.events
    out = ev[(ev["vehicle"] == "V2") & ev["reason"].str.startswith("cut-out of V2 requested")]
    assert len(out) == 1 and "route leaves by offramp" in out["reason"].iloc[0], ev.to_string()
    gone = ev[ev["reason"].str.contains("V2 in its lane for its route's offramp")]
    assert len(gone) == 1, ev.to_string()
    # V3 closes the gap behind V1 and ends in place
    ts = run.ts
    v3 = ts[ts["vehicle"] == "V3"]
    assert v3["predecessor"].iloc[-1] == "V1"
    assert abs(v3["e_x"].iloc[-1]) < 0.5


def test_a_leader_that_exits_hands_its_platoon_to_its_first_member(exits):
    run = exits["leader-exits"]
    assert run.summary["collisions_platoon"] == 0
    assert not envelope_problems(run.summary), envelope_problems(run.summary)
    (handed,) = reasons(run, "handed over:")
    assert handed[0] == "V0" and "V1 leads it, handed to SUMO's driver at" in handed[1], handed
    ev = run.events
    t_hand = float(ev.loc[ev["reason"].str.startswith("handed over:"), "t"].iloc[0])
    ts = run.ts
    # V1 is SUMO's from then on (no rows); V2 follows it
    assert ts.loc[ts["vehicle"] == "V1", "t"].max() < t_hand + 0.06
    v2 = ts[(ts["vehicle"] == "V2") & (ts["t"] > t_hand + 1.0)]
    assert (v2["predecessor"] == "V1").all()
    # V1's speed and acceleration carry on across the hand-over (SUMO's speeds in the fcd)
    fcd = read_fcd(run.out, ("t", "id", "speed"))
    v1 = fcd[fcd["id"] == "V1"].sort_values("t")
    near = v1[v1["t"].between(t_hand - 1.0, t_hand + 1.0)]
    a = np.diff(near["speed"].to_numpy()) / np.diff(near["t"].to_numpy())
    assert np.abs(a).max() < 1.0, a
    # and V0 took its exit as SUMO drives it
    assert "offramp" in set(read_fcd(run.out, ("id", "lane")).query("id == 'V0'")["lane"].str[:7])


def test_a_truck_beside_a_platoon_joins_by_a_cut_in(runs):
    run = runs.get("cut-in-join")
    (asked,) = reasons(run, "join requested:")
    assert asked[0] == "T1" and asked[1].startswith("join requested: T1 cuts into P0 behind V0")
    ev = run.events
    phases = ev[(ev["vehicle"] == "T1") & (ev["from_phase"] != ev["to_phase"])]
    assert list(phases["to_phase"]) == ["gap-generation", "lane-changing", "vehicle-following"]
    assert "formation: join requested" in phases["reason"].iloc[0]
    (done,) = reasons(run, "join complete:")
    assert done[0] == "T1"
    ts = run.ts
    last = ts[ts["t"] >= END - 1.0]
    assert set(last.loc[last["vehicle"] == "V1", "predecessor"]) == {"T1"}
    assert set(last.loc[last["vehicle"] == "T1", "predecessor"]) == {"V0"}
    assert set(last.loc[last["vehicle"] == "V3", "predecessor"]) == {"V1"}
    f = run.summary["formation"]
    assert f["joins_cut_in"] == 1 and f["joins_aborted"] == 0


def test_a_platoon_above_its_maximum_size_splits(runs):
    run = runs.get("split")
    (split,) = reasons(run, "split:")
    assert split[0] == "V4" and split[1].startswith(
        "split: P0 (above max_size 3): V4 leads P1 (V4, V5), handed to SUMO's driver at"
    ), split
    assert reasons(run, "formed:") == [("V4", "formed: P1 led by V4 in lane 0 (split)")]
    ts = run.ts
    last = ts[ts["t"] >= END - 1.0]
    assert set(last.loc[last["platoon"] == "P0", "vehicle"]) == {"V1", "V3"}
    assert set(last.loc[last["platoon"] == "P1", "vehicle"]) == {"V5"}
    assert "V4" not in set(last["vehicle"])  # SUMO drives it, as P1's leader
    assert run.summary["collisions_platoon"] == 0
    assert not problems(run, "split"), problems(run, "split")
    assert run.summary["formation"]["splits"] == 1


def test_an_intruder_that_stays_splits_the_platoon(runs):
    run = runs.get("intruder-split")
    ev = run.events
    followed = ev[ev["reason"].str.startswith("intruder C1 ahead")]
    assert len(followed) >= 1 and set(followed["vehicle"]) == {"V3"}, ev.to_string()
    (split,) = reasons(run, "split:")
    assert split[0] == "V3" and split[1].startswith(
        "split: P0 (C1 in front of V3 for 10 s): V3 leads P1 (V3), handed to SUMO's driver"
    )
    t_split = float(ev.loc[ev["reason"].str.startswith("split:"), "t"].iloc[0])
    assert t_split - float(followed["t"].iloc[0]) == pytest.approx(10.0, abs=0.6)
    ts = run.ts
    assert ts.loc[ts["vehicle"] == "V3", "t"].max() <= t_split + 0.06  # SUMO's from then on
    assert run.summary["collisions_platoon"] == 0
    assert not problems(run, "intruder-split"), problems(run, "intruder-split")
