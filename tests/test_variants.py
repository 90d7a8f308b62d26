"""Generated scenario variants co-simulated in SUMO (headless libsumo), beyond the bundled five.

The folders are written by ``tests/variants.py`` (from ``sumo_scenarios/generate.py``'s
templates) on the bundled straight highway and on a curve of 600 m radius built with the wheel's
netconvert, with background traffic of 600 veh/h per lane.

1. A sweep: leader speed 15 / 25 / 33 m/s x straight / 600 m curve x cut-in / cut-out x constant
   spacing (d0 = 20 m) / constant time headway (d0 = 15 m, T_h = 0.8 s), the curve drawn with a
   vertex every 20 m as OSM and netconvert draw arcs. No platoon collision; every manoeuvre
   completes inside the run; the envelope figures of ``tests/test_cosim.py::test_envelope_holds``;
   plain following within e_y^s of the lane centre, the curve's ends included; no truck leaves
   its lane other than by a lane change.
2. Stop-and-go: the leader stops for 10 s and drives off again; a cut-in is requested while the
   platoon stands.
3. A SUMO-driven leader faster than the trucks' top speed.
4. Six members under constant time headway taken over 20 m apart: the envelope and string
   stability.
5. Following on the 600 m curve at 30 m/s: the lateral errors once settled on the arc.
6. Two platoons in one run, swept as the first: P1 (W0, W1) 130 m behind P0 (V0, V1, V2) in
   its lane catches up with it under control and merges into its rear (``[formation]``,
   issue #20): one merge, the join completed, no collision, the envelope, the lane.

Each run is ``platoon-cosim run`` in its own process (``tests/test_cosim.py::run_cli``); the
runs a session needs are started together on a pool of two workers and each test waits for its
own, so that the file's wall time is about half the sum of the runs'.
"""

from __future__ import annotations

import itertools
import os
import xml.etree.ElementTree as ET
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_cosim import run_cli
from variants import (
    TRUCK_LENGTH,
    Network,
    PlatoonLayout,
    Run,
    build,
    build_networks,
    bumper_gaps,
    desired_spacing,
    envelope_problems,
    make_platoons,
    make_scenario,
    manoeuvre_outcome,
    worst_lateral_error,
)

from controllers.vehicle import VehicleParams
from platoon_cosim import metrics
from platoon_cosim.outputs import read_fcd
from platoon_cosim.scenario import load_scenario

# -- the variants ----------------------------------------------------------------------------------
TRIGGER = 15.0  # [s]
#: The sweep's supervisor: the default, a manoeuvre not done 60 s after its request is ended
#: (aborted, or completed if its lane changer has crossed), so that every manoeuvre must have
#: ended, with a reason, inside the run. SWEEP_END leaves a lane change that the end starts (an
#: abort sends the lane changer back) lane_change_timeout = 10 s to finish, plus 1 s. (A 30 s
#: timeout ended manoeuvres that were waiting for a safe gap in traffic or in the middle of
#: their lane change: 9 of the 24.)
SWEEP_SAFETY = {"manoeuvre_timeout": 60.0}
SWEEP_END = TRIGGER + 60.0 + 10.0 + 1.0
POLICIES = {"cs": "constant-spacing", "cth": "constant-time-headway"}

SWEEP: dict[str, dict[str, Any]] = {
    f"{v}mps-{road}-{m}-{p}": dict(
        road=road,
        speed=float(v),
        manoeuvre=m,
        policy=POLICIES[p],
        n_members=2 if m == "cut-in" else 3,  # a cut-out's V2 leaves V1 and V3 behind
        trigger_time=TRIGGER,
        end=SWEEP_END,
        safety=SWEEP_SAFETY,
    )
    for v, road, m, p in itertools.product(
        (15, 25, 33), ("straight", "curve600"), ("cut-in", "cut-out"), POLICIES
    )
}

#: Stop-and-go: 20 m/s, braking at 2 m/s^2 to a stop at 20 s, standing until 30 s, then 1 m/s^2
#: (the leader's vType accel) back to 20 m/s at 50 s; the cut-in is requested at 22 s, standing.
STOP_AND_GO_PROFILE = ([0.0, 10.0, 20.0, 30.0, 50.0], [20.0, 20.0, 0.0, 0.0, 20.0])
STOP_AND_GO_TRIGGER = 22.0

OTHERS: dict[str, dict[str, Any]] = {
    "stop-and-go": dict(
        road="straight", speed=20.0, manoeuvre="cut-in", policy="constant-time-headway",
        n_members=2, trigger_time=STOP_AND_GO_TRIGGER, end=95.0,
        leader_profile=STOP_AND_GO_PROFILE,
    ),
    # a free SUMO leader that wants 40 m/s (its vType's maxSpeed; 1.2 x the 36.1 m/s limit);
    # the trucks start at 34 m/s, just below their 35 m/s
    "fast-leader": dict(
        road="straight", speed=34.0, manoeuvre=None, policy="constant-spacing", n_members=2,
        end=40.0, leader_profile=None, leader_max_speed=40.0, leader_speed_factor=1.2,
    ),
    "six-members": dict(
        road="straight", speed=25.0, manoeuvre=None, policy="constant-time-headway",
        n_members=6, depart_spacing=20.0, end=100.0,
    ),
    "curve-bias": dict(
        road="curve600", speed=30.0, manoeuvre=None, policy="constant-time-headway",
        n_members=3, end=52.0,
    ),
}  # fmt: skip
#: Two platoons (section 6): P1's leader starts this far behind P0's last truck, bumper to bumper
#: (within the formation's look-ahead, 200 m) [m]; the run is long enough for its join at
#: 33 m/s, where the trucks' 35 m/s top speed leaves it 2 m/s to close (88 s measured).
MERGE_GAP = 130.0
MERGE_END = 120.0
MERGES: dict[str, dict[str, Any]] = {
    f"merge-{v}mps-{road}-{p}": dict(road=road, speed=float(v), policy=POLICIES[p], end=MERGE_END)
    for v, road, p in itertools.product((15, 25, 33), ("straight", "curve600"), POLICIES)
}
VARIANTS = {**OTHERS, **SWEEP, **MERGES}
#: The run each non-parametrized test needs.
RUN_OF_TEST = {
    "test_stop_and_go": "stop-and-go",
    "test_leader_faster_than_the_trucks": "fast-leader",
    "test_six_members_taken_over_close": "six-members",
    "test_six_members_string_stability": "six-members",
    "test_six_members_stay_in_their_lane": "six-members",
    "test_curve_bias": "curve-bias",
}


# -- running them ----------------------------------------------------------------------------------
class Runs:
    """Runs the variants on a pool of worker threads (each run is its own process)."""

    def __init__(self, networks: dict[str, Network], root: Path, workers: int) -> None:
        self.networks, self.root = networks, root
        self.pool = ThreadPoolExecutor(max_workers=workers)
        self.futures: dict[str, Future[Run]] = {}

    def submit(self, name: str) -> None:
        if name in self.futures:
            return
        spec = dict(VARIANTS[name])
        network = self.networks[spec.pop("road")]
        out = self.root / f"{name}-out"
        if name in MERGES:
            folder = two_platoons(self.root / name, network, **spec)
            self.futures[name] = self.pool.submit(
                lambda: Run(folder, out, run_cli(folder, out, spec["end"]))
            )
            return
        variant = make_scenario(self.root / name, network, **spec)
        self.futures[name] = self.pool.submit(
            lambda: Run(variant, out, run_cli(variant.folder, out, variant.end))
        )

    def get(self, name: str) -> Run:
        self.submit(name)
        return self.futures[name].result()


@pytest.fixture(scope="session")
def networks(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Network]:
    """The straight highway and the 600 m curve, built once."""
    return build_networks(tmp_path_factory.mktemp("networks"))


@pytest.fixture(scope="session")
def runs(request, networks, tmp_path_factory):
    """All runs the selected tests of this file need, started at once (longest first)."""
    wanted = []
    for item in request.session.items:
        if item.module is None or item.module.__name__ != __name__:
            continue
        callspec = getattr(item, "callspec", None)
        name = callspec.params.get("variant") if callspec else RUN_OF_TEST.get(item.originalname)
        if name and name not in wanted:
            wanted.append(name)
    r = Runs(networks, tmp_path_factory.mktemp("variants"), max(1, min(2, os.cpu_count() or 1)))
    for name in sorted(wanted, key=lambda n: -VARIANTS[n]["end"]):
        r.submit(name)
    yield r
    r.pool.shutdown(cancel_futures=True)


# -- 1. the sweep ----------------------------------------------------------------------------------
sweep = pytest.mark.parametrize("variant", list(SWEEP))


@sweep
def test_sweep_no_platoon_collision(runs, variant):
    s = runs.get(variant).summary
    assert s["collisions_platoon"] == 0, f"min_gap_m = {s['min_gap_m']}"


#: Sweep variants whose manoeuvre the physics rules out inside the run, and why (none: every
#: manoeuvre of the sweep must complete).
CANNOT_COMPLETE: dict[str, str] = {}


@sweep
def test_sweep_manoeuvre_completes(runs, variant):
    """Every manoeuvre of the sweep completes (lane-changing back to vehicle-following) inside
    the run, but those of :data:`CANNOT_COMPLETE`, which must end with the supervisor's reason."""
    run = runs.get(variant)
    outcome, reason = manoeuvre_outcome(run.events, run.variant.trigger_time)
    if variant in CANNOT_COMPLETE:
        assert outcome in ("timeout", "aborted") and reason, f"{outcome}: {reason}"
    else:
        assert outcome == "completed", f"{outcome}: {reason}"


@sweep
def test_sweep_envelope(runs, variant):
    problems = envelope_problems(runs.get(variant).summary)
    assert not problems, problems


#: A truck has left its lane when its centre is more than half a lane from its desired
#: centreline: it then stands in the next lane, or off the road [m]. (Beyond the brief of the
#: envelope: a drift that no acceleration or jerk figure shows.)
LANE_DEPARTURE_M = build.LANE_WIDTH / 2


def assert_stays_in_lane(run: Run) -> None:
    worst = worst_lateral_error(run.ts, run.summary["envelope"]["lane_changes"])
    assert abs(worst["e_y"]) <= LANE_DEPARTURE_M, (
        f"{worst['vehicle']} e_y = {worst['e_y']:.2f} m at {worst['t']:.2f} s "
        f"({worst['phase']}, v_x = {worst['v_x']:.2f} m/s)"
    )


#: Plain following (vehicle-following, no manoeuvre of the truck's own: ``manoeuvring`` False)
#: keeps |e_y| within e_y^s of Table III from this long after the start on (the trucks are
#: taken over at 0 s) [s], curves and their ends included (issue #19).
SETTLED_AFTER_S = 10.0


#: Sweep variants whose plain following leaves e_y^s, and why (none; issue #19). At 33 m/s on
#: the 600 m curve (1.8 m/s^2 of lateral acceleration) the arc's entry and exit, a step of the
#: curvature smoothed over 25 m (0.75 s), left 0.056-0.067 m while the controllers read the
#: curvature where each truck is and asked for the steady turn's sideslip at once, which the
#: tyres build only about 0.14 s later: the trucks cut into the curve at its entry and out of it
#: at its exit. With the road ahead over the inner horizon and the sideslip delayed as the
#: truck's dynamics delay it (``PlatoonController._preview``, ``vehicle.sideslip_delay``):
#: 0.030-0.036 m at the arc's ends (measured; the largest of the four, 0.047 m in
#: 33mps-curve600-cut-in-cth, is the cut-in truck ending its lane change on the straight).
#: Measured on the way (33mps-curve600-cut-in-cs, 0.067 m before): the preview alone 0.130 m, the
#: steady sideslip's rate left out 0.225 m, the sideslip delayed without the preview 0.099 m.
PLAIN_FOLLOWING_OPEN: dict[str, str] = {}


@pytest.mark.parametrize("variant", [
    pytest.param(v, marks=pytest.mark.xfail(strict=True, reason=PLAIN_FOLLOWING_OPEN[v]))
    if v in PLAIN_FOLLOWING_OPEN else v
    for v in SWEEP
])  # fmt: skip
def test_sweep_plain_following_keeps_the_lane_centre(runs, variant):
    run = runs.get(variant)
    ts = run.ts
    plain = ts[(ts["t"] >= SETTLED_AFTER_S) & (ts["phase"] == "vehicle-following")
               & ~ts["manoeuvring"].astype(bool)]  # fmt: skip
    e_y_s = load_scenario(run.variant.folder).controller.outer_loop.e_y_s
    worst = plain.loc[plain["e_y"].abs().idxmax()]
    assert abs(worst["e_y"]) <= e_y_s, (
        f"{worst['vehicle']} e_y = {worst['e_y']:.3f} m at {worst['t']:.2f} s "
        f"(v_x = {worst['v_x']:.2f} m/s, kappa = {worst['kappa']:.5f} 1/m)"
    )


@sweep
def test_sweep_trucks_stay_in_their_lane(runs, variant):
    """Outside its lane changes a truck stays within half a lane of its desired centreline."""
    assert_stays_in_lane(runs.get(variant))


# -- 2. stop-and-go --------------------------------------------------------------------------------
def test_stop_and_go(runs):
    run = runs.get("stop-and-go")
    ts, s = run.ts, run.summary
    assert s["collisions_platoon"] == 0
    members = ts[ts["vehicle"].isin([*run.variant.members, *run.variant.candidates])]
    # the platoon did stop, and the request came while it was slow
    at_request = members[np.isclose(members["t"], STOP_AND_GO_TRIGGER)]
    assert (at_request["v_x"] < 5.0).all(), at_request[["vehicle", "v_x"]]
    assert members.groupby("vehicle")["v_x"].min().max() < 0.5
    # bumper to bumper at least 2 m (12 m trucks), the leader included
    gaps = bumper_gaps(ts)
    worst = gaps.loc[gaps["gap"].idxmin()]
    assert worst["gap"] >= 2.0, worst.to_dict()
    # driven off again: every truck back near 20 m/s over the last 2 s
    last = members[members["t"] >= run.variant.end - 2.0]
    assert (last["v_x"] - 20.0).abs().max() <= 1.0, last.groupby("vehicle")["v_x"].agg(
        ["min", "max"]
    )
    outcome, reason = manoeuvre_outcome(run.events, STOP_AND_GO_TRIGGER)
    assert outcome == "completed", f"{outcome}: {reason}"


# -- 3. a leader faster than the trucks ------------------------------------------------------------
def _max_speed_in_fcd(out: Path, vid: str) -> float:
    fcd = read_fcd(out, ("id", "speed"))
    return float(fcd.loc[fcd["id"] == vid, "speed"].max())


def test_leader_faster_than_the_trucks(runs):
    run = runs.get("fast-leader")
    v_max = load_scenario(run.variant.folder).controller.vehicle.v_x_max
    assert v_max == VehicleParams.default_truck().v_x_max
    leader_top = _max_speed_in_fcd(run.out, run.variant.leader)
    assert leader_top > v_max + 2.0, f"the leader only reached {leader_top:.2f} m/s"
    assert run.summary["collisions_platoon"] == 0
    top = run.ts.groupby("vehicle")["v_x"].max()
    assert (top <= v_max + 0.1).all(), top.to_dict()
    reasons = run.events["reason"].fillna("")
    held = reasons[reasons.str.startswith("limit:") & reasons.str.contains("top speed")]
    assert len(held) > 0, reasons.tolist()


# -- 4. six members taken over close ---------------------------------------------------------------
def test_six_members_taken_over_close(runs):
    run = runs.get("six-members")
    assert run.summary["collisions_platoon"] == 0
    problems = envelope_problems(run.summary)
    assert not problems, problems


def test_six_members_stay_in_their_lane(runs):
    assert_stays_in_lane(runs.get("six-members"))


def test_six_members_string_stability(runs):
    """Formed one gap at a time from the back (``PlatoonController._start_formations``): each
    truck passes on at most 1.1 of its predecessor's peak |a_x| and |e_x| in every window."""
    strings = runs.get("six-members").summary["envelope"]["string_stability"]
    pairs = [
        (w["t_start"], w["t_end"], p["vehicle"], p["predecessor"], p["accel_ratio"],
         p["spacing_error_ratio"])
        for w in strings["windows"] for p in w["pairs"]
    ]  # fmt: skip
    assert strings["max_accel_ratio"] is not None, pairs
    assert strings["max_spacing_error_ratio"] is not None, pairs
    assert strings["max_accel_ratio"] <= metrics.STRING_RATIO_MAX, pairs
    assert strings["max_spacing_error_ratio"] <= metrics.STRING_RATIO_MAX, pairs


# -- 5. the curve's bias ---------------------------------------------------------------------------
def test_curve_bias(runs):
    """Once settled on the arc (15 s after the last member entered it, until 5 s before the
    first leaves it), every member within half of e_y^s of its centreline."""
    run = runs.get("curve-bias")
    e_y_s = load_scenario(run.variant.folder).controller.outer_loop.e_y_s
    assert e_y_s == pytest.approx(0.05)  # Table III
    ts = run.ts[run.ts["vehicle"].isin(run.variant.members)]
    on_arc = ts[ts["kappa"] > 0.5 / 600.0].groupby("vehicle")["t"].agg(["min", "max"])
    assert len(on_arc) == len(run.variant.members), on_arc
    lo, hi = on_arc["min"].max() + 15.0, on_arc["max"].min() - 5.0
    assert hi - lo >= 15.0, (lo, hi)
    window = ts[ts["t"].between(lo, hi)]
    worst = window.groupby("vehicle")["e_y"].agg(lambda e: e.abs().max())
    assert (worst <= e_y_s / 2).all(), f"max |e_y| in [{lo:.1f}, {hi:.1f}] s: {worst.to_dict()}"
    # and no steady spacing error behind the SUMO-driven leader (V1), whose speed SUMO reports in
    # its own length of lane 0, 0.63 % short of the ground it covers on this arc (road.py,
    # Road.speed_scale): read as reported, it held V1 0.4 m behind its spacing (notebook 03)
    spacing = window.groupby("vehicle")["e_x"].agg(lambda e: e.abs().max())
    assert (spacing <= 0.05).all(), f"max |e_x| in [{lo:.1f}, {hi:.1f}] s: {spacing.to_dict()}"


# -- 6. two platoons: one catches up with the other and merges -------------------------------------
def two_platoons(folder: Path, network: Network, *, speed: float, policy: str, end: float) -> Path:
    """P0 (V0, V1, V2) and, :data:`MERGE_GAP` behind its last truck, P1 (W0, W1), both at
    ``speed`` [m/s] under ``policy``; on the curve all depart on its approach, P0's leader 10 m
    before the arc. The trucks of both are platoon-capable (``[formation]``)."""
    head = 1200.0 if network.arc is None else network.arc[0] - 10.0
    gap = desired_spacing(policy, speed)
    p0 = PlatoonLayout("V0", ("V1", "V2"), head=head, policy=policy)
    p1 = PlatoonLayout("W0", ("W1",), head=head - 2 * gap - TRUCK_LENGTH - MERGE_GAP, policy=policy)
    return make_platoons(folder, network, [p0, p1], speed=speed, end=end,
                         formation={"vtypes": '["platoon_truck"]'})  # fmt: skip


merges = pytest.mark.parametrize("variant", list(MERGES))


@merges
def test_merge_no_collision_and_the_envelope(runs, variant):
    s = runs.get(variant).summary
    assert s["collisions_platoon"] == 0, f"min_gap_m = {s['min_gap_m']}"
    assert s["fallbacks"] == 0
    problems = envelope_problems(s)
    assert not problems, problems


@merges
def test_merge_catches_up_and_joins(runs, variant):
    """P1 merges into P0's rear at once (its leader 130 m behind V2, within the look-ahead), its
    leader W0 is taken over and closes the gap under control; its rows name P0 from then on,
    and at the end both of P1's trucks hold their spacing in P0."""
    run = runs.get(variant)
    ev, f = run.events, run.summary["formation"]
    merged = ev[ev["reason"].str.startswith("merged:")]
    assert merged["reason"].tolist() == [
        f"merged: P1 (W0, W1) joins P0 at its rear behind V2 ({MERGE_GAP:.1f} m ahead); "
        "P0 has 5 vehicles"
    ], ev.to_string()
    t_merge = float(merged["t"].iloc[0])
    (done,) = ev.loc[ev["reason"].str.startswith("join complete: W0 in P0"), "t"]
    assert (f["merges"], f["joins_completed"], f["joins_aborted"]) == (1, 1, 0), f
    # it closed 130 m at up to catch_up_margin (3 m/s), and at 33 m/s with the 2 m/s its top
    # speed leaves: not slower than 1 m/s on average
    assert done - t_merge <= MERGE_GAP / 1.0, done - t_merge
    ts = run.ts
    w = ts[ts["vehicle"].isin(["W0", "W1"]) & (ts["t"] > t_merge + 1e-6)]
    assert set(w["platoon"]) == {"P0"}
    assert set(w.loc[w["vehicle"] == "W0", "predecessor"]) == {"V2"}
    settled = w[w["t"] >= done + 10.0]
    assert len(settled) and settled["e_x"].abs().max() <= 1.0, settled["e_x"].abs().max()


@merges
def test_merge_trucks_stay_in_their_lane(runs, variant):
    assert_stays_in_lane(runs.get(variant))


@merges
def test_merge_plain_following_keeps_the_lane_centre(runs, variant):
    """Catching up is plain following too (vehicle-following, no lane change): within e_y^s."""
    run = runs.get(variant)
    ts = run.ts
    plain = ts[(ts["t"] >= SETTLED_AFTER_S) & ~ts["manoeuvring"].astype(bool)]
    e_y_s = load_scenario(run.variant).controller.outer_loop.e_y_s
    worst = plain.loc[plain["e_y"].abs().idxmax()]
    assert abs(worst["e_y"]) <= e_y_s, (
        f"{worst['vehicle']} e_y = {worst['e_y']:.3f} m at {worst['t']:.2f} s "
        f"(v_x = {worst['v_x']:.2f} m/s, kappa = {worst['kappa']:.5f} 1/m)"
    )


# -- the generator ---------------------------------------------------------------------------------
def test_make_scenario_writes_a_valid_folder(networks, tmp_path):
    """Without a run: the folder loads; the trucks depart at their desired spacing (front to
    front), a cut-in candidate beside its slot; no profile for a free leader."""
    v = make_scenario(tmp_path / "cth", networks["curve600"], speed=25.0, manoeuvre="cut-in",
                      policy="constant-time-headway", n_members=3)  # fmt: skip
    scenario = load_scenario(v.folder)
    assert scenario.members == v.members == ("V1", "V3", "V4")
    assert scenario.candidates == (("V2", "V1"),)
    assert scenario.spacing.d0 == 15.0 and scenario.spacing.time_headway == 0.8
    assert v.spacing == pytest.approx(15.0 + 0.8 * 25.0)
    routes = ET.parse(v.folder / "routes.rou.xml").getroot()
    depart = {e.attrib["id"]: e.attrib for e in routes.iter("vehicle")}
    pos = {k: float(a["departPos"]) for k, a in depart.items()}
    for front, back in (("V0", "V1"), ("V1", "V3"), ("V3", "V4")):
        assert pos[front] - pos[back] == pytest.approx(v.spacing, abs=0.05)
    assert pos["V2"] == pytest.approx(pos["V3"], abs=0.05) and depart["V2"]["departLane"] == "1"
    assert {a["departSpeed"] for a in depart.values()} == {"25.0"}
    assert [f.attrib["vehsPerHour"] for f in routes.iter("flow")].count("510") == 3
    free = make_scenario(tmp_path / "free", networks["straight"], speed=34.0, leader_profile=None,
                         leader_max_speed=40.0, leader_speed_factor=1.2)  # fmt: skip
    assert load_scenario(free.folder).leader_profile is None
    assert 'maxSpeed="40.0"' in (free.folder / "routes.rou.xml").read_text()
