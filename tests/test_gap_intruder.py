"""An intruder that takes the gap being opened for a cut-in leads to a new plan (issue #19).

Measured before on an OSM-imported motorway: a car from an on-ramp entered the gap being opened
for a cut-in truck and stayed; the member behind it followed it, and the cut-in waited for its
60 s ``manoeuvre_timeout`` and was aborted with the intruder still in the gap. Now the decision
layer waits ``[safety] gap_intruder_wait`` (2 s) for the gap to clear, then moves the slot one
member back (``controllers.decision``; the unit tests are ``tests/test_decision.py``'s).

Here:

* the coordinator's part without SUMO: the candidate whose slot moved back starts a gap short of
  it, below e_x^min, and drops back as a gap manoeuvre (its lower bound lowered to 1 m below its
  error, ratcheting up), while a member with an intruder close ahead keeps e_x^min;
* one run in SUMO for real (headless libsumo, ``platoon-cosim run`` in its own process) on the
  bundled straight three-lane highway, a variant of ``tests/variants.py``'s ``make_scenario``:
  a leader at 25 m/s, members V1, V3, V4 in lane 0 at d0 = 20 m (constant spacing), the
  candidate V2 in lane 1 beside its slot behind V1, the cut-in requested at 10 s. The intruder
  is built deterministically, not left to a seed: at the request a car (``car_gap``: 4.5 m,
  SUMO's sublane model, sigma 0, its top speed the platoon's, lcKeepRight 100, lcAssertive 5,
  no speed gain) is inserted in lane 1 5 m ahead of V2's front bumper, beside the gap V3 starts
  to open; it keeps right as soon as the gap lets it, and stays (no other traffic).

Measured (this machine, seed 1): the car entered the gap at 12.35 s, 6.9 m ahead of V3 (V3:
``intruder car_gap ahead: following it``); the ``replan:`` event at 14.35 s, 2.00 s later (slot
behind V3, V4 opens the gap); lane-changing from 31.40 s; completed at 37.70 s, 27.7 s after the
request, behind V3 and ahead of V4. The same run with ``gap_intruder_wait = 1000`` (the old
behaviour: wait for the gap to clear) aborted at 70.05 s, "not done after 60.05 s
(manoeuvre_timeout 60.0 s) in gap-generation: intruder car_gap in the gap (11.7 m ahead of V3)".
V2 dropped back to its new slot at 22.6 m/s at the least, never past it (e_x <= -0.3 m); the
envelope held (a_x 2 s mean >= -1.18 m/s^2, jerk 1.96 m/s^3, the lane change 5.0 s at
0.77 m/s^2 beyond the curve). Before the candidate's drop-back was a gap manoeuvre, the same
replan (the car 3 m ahead of V2) braked V2 at -3.4 m/s^2 to 18.1 m/s and 38 m past its new
slot, and the lane change began at 47.2 s instead of 31.5 s.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import variants
from test_cosim import run_cli
from variants import (
    Variant,
    build_networks,
    bumper_gaps,
    envelope_problems,
    make_scenario,
    manoeuvre_outcome,
)

from controllers import decision as fsm
from controllers.coordinator import CoordinatorParams, PlatoonController, RoadState
from controllers.hierarchical import TruckController, TruckMeasurement

# -- the coordinator: the candidate drops back to its new slot as a gap manoeuvre ---------------
LANES = [0.0, 3.75, 7.5]


def _measurements(monkeypatch: pytest.MonkeyPatch, ctrl: PlatoonController) -> dict:
    """``{truck: the TruckMeasurement of its last step}``, filled by a spy on the trucks.

    The spy wraps the real ``TruckController.step`` (it records, then calls it) in a test of the
    coordinator alone, without SUMO; the SUMO test below runs SUMO for real, headless.
    """
    seen: dict[str, TruckMeasurement] = {}
    real = TruckController.step
    ids = {id(tr): vid for vid, tr in ctrl.trucks.items()}

    def spy(self: TruckController, m: TruckMeasurement, k: int | None = None) -> Any:
        seen[ids[id(self)]] = m
        return real(self, m, k)

    monkeypatch.setattr(TruckController, "step", spy)
    return seen


def test_the_candidate_whose_slot_moved_back_drops_back_as_a_gap_manoeuvre(monkeypatch):
    """Cut-in of C behind V1; car9 enters the gap V2 opens; with ``gap_intruder_wait = 0`` the
    slot moves behind V2 at once. C, beside V2 (e_x = -20 m to its new slot), gets e_x^min 1 m
    below its error, which then only rises with it; V2, 10 m too close behind car9, keeps
    e_x^min = -5 m."""
    params = CoordinatorParams(safety=fsm.SafetyParams(gap_intruder_wait=0.0))
    ctrl = PlatoonController(params, "V0", ["V1", "V2", "V3"], candidates=[("C", "V1")])
    seen = _measurements(monkeypatch, ctrl)
    states = {
        "V0": RoadState(200.0, 0.0, 0.0, 20.0),
        "V1": RoadState(180.0, 0.0, 0.0, 20.0),
        "V2": RoadState(160.0, 0.0, 0.0, 20.0),
        "V3": RoadState(140.0, 0.0, 0.0, 20.0),
        "C": RoadState(160.0, 3.75, 0.0, 20.0),
    }
    request = fsm.Request(fsm.Kind.CUT_IN, "C", behind="V1")
    out = ctrl.step(0.0, states, LANES, 0, requests=[request])
    assert out.decision.phase is fsm.Phase.GAP_GENERATION
    assert seen["C"].x_min[0] == -5.0 and not seen["C"].gap_manoeuvre
    car = {"V2": ("car9", RoadState(170.0, 0.0, 0.0, 20.0, length=4.5, width=1.8))}
    out = ctrl.step(0.05, states, LANES, 0, intruders=car)
    assert out.decision.reason.startswith("replan: cut-in of C behind V1: intruder car9 stayed")
    assert out.decision.assignments["C"].predecessor == "V2"
    m = seen["C"]
    assert m.x[0] == pytest.approx(-20.0)
    assert m.x_min[0] == pytest.approx(-21.0) and m.gap_manoeuvre
    assert seen["V2"].x[0] == pytest.approx(-10.0) and seen["V2"].x_min[0] == -5.0
    # C drops back 5 m: the bound follows it up; back where it was: the bound stays
    for t, s, bound in ((0.1, 155.0, -16.0), (0.15, 160.0, -16.0), (0.2, 142.0, -5.0)):
        states["C"] = RoadState(s, 3.75, 0.0, 20.0)
        ctrl.step(t, states, LANES, 0, intruders=car)
        assert seen["C"].x_min[0] == pytest.approx(bound), s
    assert not seen["C"].gap_manoeuvre  # in its new slot: no allowance left


# -- the run in SUMO ------------------------------------------------------------------------------
SPEED = 25.0  # the platoon's speed [m/s]
TRIGGER = 10.0  # the cut-in's request [s]
END = 60.0  # [s]
TIMEOUT = fsm.SafetyParams().manoeuvre_timeout  # 60 s
WAIT = fsm.SafetyParams().gap_intruder_wait  # 2 s
CAR = "car_gap"
#: The car's rear ahead of the candidate's front bumper at the request [m].
CAR_AHEAD = 5.0
CAR_LENGTH = 4.5
CAR_VTYPE = (
    '    <vType id="gap_car" vClass="passenger" length="{length}" width="1.8" '
    'maxSpeed="{speed:.1f}" speedFactor="1" sigma="0" tau="0.5" minGap="1.0" minGapLat="0.3" '
    'lcAssertive="5" lcCooperative="0" lcKeepRight="100" lcSpeedGain="0" lcPushy="0.5"/>'
)
CAR_ROW = (
    '    <vehicle id="{id}" type="gap_car" route="main" depart="{t:g}" departPos="{pos:.1f}" '
    'departLane="1" departSpeed="{speed:.1f}" insertionChecks="none"/>'
)


def write_scenario(root: Path) -> Variant:
    """The variant (module docstring): no background flows, the car inserted beside the gap."""
    nets = build_networks(root / "networks")
    v = make_scenario(root / "scenario", nets["straight"], speed=SPEED, manoeuvre="cut-in",
                      n_members=3, trigger_time=TRIGGER, end=END)  # fmt: skip
    path = v.folder / "routes.rou.xml"
    routes, n = re.subn(r"\n\s*<flow [^>]*/>", "", path.read_text())
    assert n > 0, "make_scenario wrote no background flows to remove"
    head = float(re.search(r'<vehicle id="V0"[^>]*departPos="([\d.]+)"', routes)[1])
    # at the request the leader's front is at head + SPEED TRIGGER, V2's one gap behind V1's
    v2_front = head + SPEED * TRIGGER - 2.0 * v.spacing
    car = CAR_ROW.format(id=CAR, t=TRIGGER, pos=v2_front + CAR_AHEAD + CAR_LENGTH, speed=SPEED)
    routes = routes.replace('    <route id="main"', CAR_VTYPE.format(length=CAR_LENGTH,
                            speed=SPEED) + '\n    <route id="main"', 1)  # fmt: skip
    routes = routes.replace("</routes>", f"{car}\n</routes>", 1)
    path.write_text(routes)
    return v


class Run(variants.Run):
    """The finished run, with its events looked up by pattern."""

    def first(self, pattern: str, vehicle: str | None = None) -> pd.Series:
        """The first event whose reason matches ``pattern`` (a regex), of ``vehicle`` if given."""
        ev = self.events
        hit = ev[ev["reason"].str.contains(pattern, regex=True)]
        if vehicle is not None:
            hit = hit[hit["vehicle"] == vehicle]
        assert not hit.empty, f"no event matching {pattern!r}:\n{ev.to_string()}"
        return hit.iloc[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    pytest.importorskip("sumo")  # the eclipse-sumo wheel (netconvert, SUMO)
    root = tmp_path_factory.mktemp("gap-intruder")
    v = write_scenario(root)
    summary = run_cli(v.folder, root / "out", END)
    yield Run(v, root / "out", summary)


@pytest.fixture(scope="module")
def intrusion(run: Run) -> float:
    """When the car entered the gap V3 opens for V2 [s]; fails if it never did (then the run
    tests nothing)."""
    ev = run.events
    pattern = rf"^cut-in of V2 behind V1: intruder {CAR} in the gap \([\d.]+ m ahead of V3\)"
    hit = ev[(ev["vehicle"] == "V2") & ev["reason"].str.contains(pattern, regex=True)]
    if hit.empty:
        pytest.fail(
            f"{CAR} never entered the gap being opened for V2 behind V1: the scenario no longer "
            f"builds the situation this file tests; events:\n{ev.to_string()}"
        )
    t = float(hit.iloc[0]["t"])
    assert TRIGGER < t < TRIGGER + 10.0, t
    return t


def test_the_intruder_entered_the_gap_and_the_member_behind_followed_it(run, intrusion):
    follow = run.first(rf"^intruder {CAR} ahead: following it$", "V3")
    assert float(follow["t"]) == pytest.approx(intrusion)
    assert follow["from_phase"] == follow["to_phase"] == "gap-generation"
    v3 = run.ts[(run.ts["vehicle"] == "V3") & (run.ts["t"] > intrusion + 0.5)]
    assert (v3["predecessor"] == CAR).all(), v3["predecessor"].value_counts()  # it stayed


def test_a_new_plan_follows_the_intrusion_after_the_wait_not_the_timeout(run, intrusion):
    replan = run.first(r"^replan: ", "V2")
    assert replan["reason"] == (
        f"replan: cut-in of V2 behind V1: intruder {CAR} stayed in the gap {WAIT:.2f} s "
        f"(gap_intruder_wait {WAIT:g} s); slot moved behind V3, V4 opens the gap"
    )
    assert float(replan["t"]) - intrusion == pytest.approx(WAIT, abs=0.051)
    assert replan["from_phase"] == replan["to_phase"] == "gap-generation"


def test_the_cut_in_completes_behind_the_new_slot_long_before_the_timeout(run, intrusion):
    outcome, why = manoeuvre_outcome(run.events, TRIGGER)
    assert outcome == "completed", f"{outcome}: {why}"
    done = run.first(r"^V2 in the platoon's lane, \(20\) holds$", "V2")
    assert float(done["t"]) - TRIGGER < TIMEOUT / 2, done  # measured 27.7 s
    assert not run.events["reason"].str.startswith(("abort:", "timeout:")).any()
    end = run.ts[run.ts["t"] == run.ts["t"].max()].set_index("vehicle")["predecessor"]
    assert end.to_dict() == {"V1": "V0", "V3": CAR, "V2": "V3", "V4": "V2"}


def test_the_candidate_drops_back_to_its_new_slot_without_overshooting_it(run, intrusion):
    """The new slot is 27 m behind V2 (a gap and V3's length more): it drops back as a gap
    manoeuvre, at most a few m/s below the platoon and not past its slot."""
    replan = float(run.first(r"^replan: ", "V2")["t"])
    v2 = run.ts[(run.ts["vehicle"] == "V2") & (run.ts["t"] > replan)]
    gg = v2[v2["phase"] == "gap-generation"]
    assert gg["v_x"].min() > SPEED - 3.5, gg.loc[gg["v_x"].idxmin()]  # measured 22.6 m/s
    assert gg["e_x"].max() < 2.0, gg.loc[gg["e_x"].idxmax()]  # measured -0.3 m


def test_no_collision_and_the_envelope_holds(run, intrusion):
    assert run.summary["collisions_platoon"] == 0, run.summary["collisions"]
    problems = envelope_problems(run.summary)
    assert not problems, problems
    # between the trucks, and to the vehicle ahead in each truck's lane (the car included)
    gaps = bumper_gaps(run.ts)
    worst = gaps.loc[gaps["gap"].idxmin()]
    assert worst["gap"] >= 5.0, worst  # measured 7.0 m (V4 behind V3)
    ahead = run.ts.loc[run.ts["lane_gap"].idxmin()]
    assert ahead["lane_gap"] >= 4.0, ahead  # measured 5.0 m (V2 behind the car, inserted)
    assert run.summary["envelope"]["events"]["emergency_braking"] == 0


def test_the_new_plan_is_counted_in_the_summary(run, intrusion):
    assert run.summary["envelope"]["events"]["replan"] == 1
    assert run.summary["envelope"]["per_truck"]["V2"]["events"]["replan"] == 1
