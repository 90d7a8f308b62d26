"""Several platoons in one SUMO run (issue #20, part 1): each with its own leader, members,
spacing, topology, decision layer and manoeuvres, all deciding from one observation per step.

The scenarios are written by :func:`variants.make_platoons` on the straight highway and on the
600 m curve drawn every 20 m (``tests/variants.py``), with background traffic of 600 veh/h per
lane. In each, the platoons' manoeuvres are requested at the same time and run at once.

* ``straight-25``: P0 (constant spacing) takes a cut-in behind its first member while P1, 250 m
  behind it in the same lane (constant time headway), lets a member cut out; P0's last member
  asks to cut out at the same time and waits for the cut-in (Remark 2).
* ``curve-30``: the same at 30 m/s, both platoons on the arc from the trigger on.
* ``catch-up``: P1's leader is 3 m/s faster than P0 and SUMO's driver brings it up behind P0's
  last truck, whose pose the loop pushes (P1's members follow, P0 cuts a truck in meanwhile).

Each run is ``platoon-cosim run`` in its own process, two at a time.
"""

from __future__ import annotations

from typing import Any

import pytest
from test_cosim import run_cli
from variants import (
    TRUCK_LENGTH,
    PlatoonLayout,
    Run,
    RunPool,
    build,
    bumper_gaps,
    envelope_problems,
    make_platoons,
    manoeuvre_outcome,
    worst_lateral_error,
)

from platoon_cosim.outputs import read_fcd

TRIGGER = 15.0  # [s]
END = 70.0  # [s]

P0 = PlatoonLayout("V0", ("V1", "V3"), head=900.0, manoeuvre="cut-in", vehicle="V2", behind="V1",
                   trigger_time=TRIGGER)  # fmt: skip
P1 = PlatoonLayout("W0", ("W1", "W2", "W3"), head=600.0, policy="constant-time-headway",
                   manoeuvre="cut-out", vehicle="W2", trigger_time=TRIGGER)  # fmt: skip

CASES: dict[str, dict[str, Any]] = {
    "straight-25": dict(road="straight", speed=25.0,
                        platoons=[PlatoonLayout(**{**P0.__dict__, "queued_cut_out": "V3"}), P1]),
    "curve-30": dict(road="curve600", speed=30.0, platoons=[P0, P1]),
    "catch-up": dict(road="straight", speed=22.0, platoons=[
        P0, PlatoonLayout("W0", ("W1", "W2"), head=700.0, policy="constant-time-headway")],
        faster={"W0": 3.0}),
}  # fmt: skip


class Runs(RunPool):
    """The cases' runs (:class:`variants.RunPool`)."""

    def submit(self, name: str) -> None:
        case = CASES[name]
        network = self.networks[case["road"]]
        platoons = case["platoons"]
        if network.arc is not None:  # the first platoon's head 10 m before the arc: every
            # vehicle departs on the approach edge, and all are on the arc from the trigger on
            shift = network.arc[0] - 10.0 - max(p.head for p in platoons)
            platoons = [PlatoonLayout(**{**p.__dict__, "head": p.head + shift}) for p in platoons]
        folder = make_platoons(self.root / name, network, platoons, speed=case["speed"], end=END)
        for leader, dv in case.get("faster", {}).items():
            toml = folder / "platoon.toml"
            old = f'leader = "{leader}"'
            text = toml.read_text()
            start = text.index(old)
            profile = text.index("speed_profile", start)
            line_end = text.index("\n", profile)
            v = case["speed"] + dv
            text = text[:profile] + f"speed_profile = {{ t = [0.0], v = [{v}] }}" + text[line_end:]
            toml.write_text(text)
        out = self.root / f"{name}-out"
        self.start(name, lambda: Run(dict(case, folder=folder), out, run_cli(folder, out, END)))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory):
    r = Runs(tmp_path_factory.mktemp("platoons"))
    for name in CASES:
        r.submit(name)
    yield r
    r.close()


cases = pytest.mark.parametrize("case", list(CASES))


@cases
def test_no_platoon_collision_and_bumpers_apart(runs, case):
    """No collision; every truck 2 m or more behind the vehicle ahead in its lane (SUMO's),
    and on the straight road behind every truck ahead whose body overlaps it (the plants')."""
    run = runs.get(case)
    assert run.summary["collisions_platoon"] == 0, run.summary["collisions"]
    assert run.summary["min_gap_m"] >= 2.0
    if run.variant["road"] == "straight":  # bumper_gaps measures along x
        gaps = bumper_gaps(run.ts)
        worst = gaps.loc[gaps["gap"].idxmin()]
        assert worst["gap"] >= 2.0, worst.to_dict()


@cases
def test_every_truck_belongs_to_its_platoon(runs, case):
    run = runs.get(case)
    ts, ev = run.ts, run.events
    layouts = run.variant["platoons"]
    expected = {f"P{i}": set(p.trucks()) for i, p in enumerate(layouts)}
    seen = {name: set(g["vehicle"]) for name, g in ts.groupby("platoon")}
    assert seen == expected
    platoons = run.summary["platoons"]
    assert list(platoons) == list(expected)
    for i, (name, p) in enumerate(platoons.items()):
        assert p["leader"] == layouts[i].leader
        assert p["trucks"] == sorted(expected[name])
        assert p["phases"][0] == "vehicle-following"
    # an event belongs to the platoon of its truck
    owner = {vid: name for name, trucks in expected.items() for vid in trucks}
    mine = ev[ev["vehicle"].isin(owner)]
    assert (mine["platoon"] == mine["vehicle"].map(owner)).all(), mine
    assert run.summary["phases"] == platoons["P0"]["phases"]
    assert (run.out / "run.png").exists() and (run.out / "run-P1.png").exists()


@cases
def test_each_platoons_manoeuvre_completes(runs, case):
    run = runs.get(case)
    for i, layout in enumerate(run.variant["platoons"]):
        if layout.manoeuvre is None:
            continue
        events = run.events[run.events["platoon"] == f"P{i}"]
        outcome, reason = manoeuvre_outcome(events, layout.trigger_time)
        assert outcome == "completed", f"P{i}: {outcome}: {reason}"


def test_a_second_request_in_a_platoon_waits_for_the_first(runs):
    """Within a platoon one manoeuvre at a time: V3's cut-out waits for V2's cut-in, then runs;
    the wait is an event and in ``summary.json``."""
    run = runs.get("straight-25")
    p0 = run.summary["platoons"]["P0"]
    assert p0["requests_queued"] == 1 and len(p0["queue_waits_s"]) == 1
    ev = run.events[run.events["platoon"] == "P0"]
    (queued,) = ev[ev["reason"].str.startswith("queued:")].itertuples()
    assert queued.vehicle == "V3" and queued.t == pytest.approx(TRIGGER, abs=0.06)
    (start,) = ev[(ev["vehicle"] == "V3") & (ev["from_phase"] == "vehicle-following")
                  & (ev["to_phase"] != "vehicle-following")].itertuples()  # fmt: skip
    done = ev[(ev["vehicle"] == "V2") & (ev["to_phase"] == "vehicle-following")]["t"].min()
    assert start.t >= done  # after the cut-in, not during it
    assert p0["queue_waits_s"][0] == pytest.approx(start.t - queued.t, abs=0.01)
    assert f"after {p0['queue_waits_s'][0]:.2f} s in the queue" in start.reason
    assert run.summary["envelope"]["events"]["queued"] == 1


def test_manoeuvres_of_two_platoons_run_at_the_same_time(runs):
    """Remark 2 holds within a platoon, not across platoons: both run from the same request."""
    ts = runs.get("straight-25").ts
    busy = ts[ts["phase"] != "vehicle-following"].groupby("platoon")["t"].agg(["min", "max"])
    assert set(busy.index) == {"P0", "P1"}
    start, end = busy["min"].max(), busy["max"].min()
    assert start == pytest.approx(TRIGGER, abs=0.1) and end - start > 5.0, busy


@cases
def test_envelope(runs, case):
    problems = envelope_problems(runs.get(case).summary)
    assert not problems, problems


@cases
def test_trucks_stay_in_their_lane(runs, case):
    run = runs.get(case)
    worst = worst_lateral_error(run.ts, run.summary["envelope"]["lane_changes"])
    assert abs(worst["e_y"]) <= build.LANE_WIDTH / 2, worst.to_dict()


def test_a_platoon_catching_up_is_held_behind_the_other(runs):
    """SUMO's driver of P1's leader sees P0's last truck where the loop put it and stays behind.

    The leader wants 3 m/s more than P0; it closes the 140 m between the platoons and then
    follows P0's rear at P0's speed (SUMO's car following), its members with it.
    """
    run = runs.get("catch-up")
    fcd = read_fcd(run.out, ("t", "id", "x", "speed"))
    last = fcd[fcd["t"] >= END - 10.0]
    w0, v3 = (last[last["id"] == v].set_index("t") for v in ("W0", "V3"))
    assert (w0["speed"] - 22.0).abs().max() < 0.5, w0["speed"].describe()
    gap = (v3["x"] - TRUCK_LENGTH - w0["x"]).dropna()  # front bumpers: V3's rear to W0's front
    assert len(gap) > 100 and gap.between(5.0, 60.0).all(), gap.describe()
    members = run.ts[(run.ts["platoon"] == "P1") & (run.ts["t"] >= END - 10.0)]
    assert members["e_x"].abs().max() < 0.5, members.groupby("vehicle")["e_x"].describe()
