"""Every bundled scenario co-simulated in SUMO for real (headless libsumo), shortened with --end.

Asserted per scenario: no collision involving a platoon vehicle; the manoeuvre's phase sequence
in ``events.csv``; spacing errors below e_x^s and lateral errors below e_y^s once settled;
increment bounds never violated; background vehicles present and moving; and the trucks'
positions in SUMO's fcd output equal the plant poses (after the bumper conversion) to 0.05 m at
every step.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from controllers.kinematics import SpacingPolicy
from platoon_cosim.outputs import read_fcd
from platoon_cosim.scenario import load_scenario
from platoon_cosim.sumo_adapter import cog_to_sumo

ROOT = Path(__file__).resolve().parent.parent / "sumo_scenarios"


def run_cli(scenario: Path, out: Path, end: float, seed: int = 1) -> dict:
    """``platoon-cosim run`` in its own process (libsumo runs one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--out", str(out),
         "--end", str(end), "--seed", str(seed), "--quiet"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    return json.loads((out / "summary.json").read_text())


VF, GG, LC = "vehicle-following", "gap-generation", "lane-changing"
#: scenario -> (end [s], accepted phase sequences, window [s] in which errors must be settled,
#: what the event that starts the manoeuvre says of its trigger)
CASES = {
    "cut_in_constant_speed": (70.0, [[VF, GG, LC, VF]], (62.0, 70.0), r"\(trigger: at 40 s\)"),
    "cut_in_varying_speed": (100.0, [[VF, GG, LC, VF]], (90.0, 100.0), r"\(trigger: at 40 s\)"),
    "cut_out_constant_speed": (
        70.0, [[VF, LC, VF], [VF, GG, LC, VF]], (62.0, 70.0), r"\(trigger: at 40 s\)",
    ),
    "cut_out_varying_speed": (
        100.0, [[VF, LC, VF], [VF, GG, LC, VF]], (90.0, 100.0), r"\(trigger: at 40 s\)",
    ),
    "following_curved": (70.0, [[VF]], (55.0, 70.0), None),
    "detector_cut_in": (
        80.0, [[VF, GG, LC, VF]], (72.0, 80.0),
        r"\(trigger: V0 reached induction loop det_cut_in at 45 s\)",
    ),
    "aggressive_traffic": (
        180.0, [[VF, GG, LC, VF]], (170.0, 180.0),
        r"\(trigger: V0 reached edge highway at 700 m at 20 s\)",
    ),
    "on_ramp_cut_in": (
        60.0, [[VF, GG, LC, VF]], (45.0, 60.0),
        r"\(trigger: V2 entered from onramp, behind V3\)",
    ),
    "off_ramp_cut_out": (
        90.0, [[VF, LC, VF], [VF, GG, LC, VF]], (75.0, 90.0),
        r"\(trigger: V2's route leaves by offramp: \d+ m to the end of its lane",
    ),
}  # fmt: skip
#: Scenarios whose background drivers cut into the platoon between its trucks. A member's
#: predecessor then becomes a vehicle of another speed: its outer input (16) refers to the new
#: predecessor and restarts within reach of what the truck realises (increments beyond (27),
#: counted in ``increment_violations``); collision-avoidance braking, if needed, is an
#: ``emergency braking:`` event, and its rows (``emergency``) are held to the emergency envelope
#: (d_emergency, jerk_emergency of [envelope]), the rest of the run to the normal one; string
#: stability is only reported.
INTRUSIONS = {"aggressive_traffic"}
_RUNS: dict[str, tuple] = {}


def run_once(name: str, tmp_path_factory: pytest.TempPathFactory) -> tuple:
    """``(name, scenario, out, summary)`` of the bundled scenario ``name``, run once per session."""
    if name not in _RUNS:
        scenario = load_scenario(ROOT / name)
        out = tmp_path_factory.mktemp(name) / "out"
        _RUNS[name] = (name, scenario, out, run_cli(ROOT / name, out, CASES[name][0]))
    return _RUNS[name]


@pytest.fixture(scope="module", params=list(CASES))
def run(request, tmp_path_factory):
    return run_once(request.param, tmp_path_factory)


def test_every_bundled_scenario_is_a_case():
    from platoon_cosim.cli import bundled_scenarios

    # and the corridor, whose platoons form from traffic: tests/test_corridor.py
    assert sorted(p.name for p in bundled_scenarios()) == sorted([*CASES, "corridor"])


def test_outputs(run):
    _, _, out, summary = run
    for f in ("timeseries.parquet", "events.csv", "summary.json", "fcd.parquet", "tripinfo.xml",
              "summary.xml", "run.png", "timing.png", "time_space.parquet",
              "time-space.png"):  # fmt: skip
        assert (out / f).stat().st_size > 0, f
    assert json.loads((out / "summary.json").read_text()) == summary
    assert summary["seed"] == 1  # --seed 1 (tests/test_sumo_adapter.py: the .sumocfg's seed)
    for key in ("sim_time_s", "wall_time_s", "real_time_factor", "collisions_platoon",
                "collisions_total", "min_gap_m", "outer_solve_p99_s", "inner_solve_p99_s",
                "fallbacks", "increment_violations"):  # fmt: skip
        assert summary[key] is not None, key
    # permissions as mkdir and open() give them, not the private ones of a temporary folder
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~mask
    for f in out.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~mask, f.name


def test_no_platoon_collision_and_bounds(run):
    name, _, out, summary = run
    assert summary["collisions_platoon"] == 0
    if name in INTRUSIONS:
        events = pd.read_csv(out / "events.csv")
        assert events["reason"].str.match(r"intruder \S+ ahead: following it").any()
    else:
        assert summary["increment_violations"] == 0
    assert summary["fallbacks"] == 0


def test_the_trigger_is_named_by_the_event_that_starts_the_manoeuvre(run):
    name, _, out, _ = run
    events = pd.read_csv(out / "events.csv")
    starts = events[(events["from_phase"] == VF) & (events["to_phase"] != VF)]
    if CASES[name][3] is None:
        assert starts.empty
        return
    assert len(starts) == 1 and re.search(CASES[name][3], starts["reason"].iloc[0]), starts


def test_phase_sequence(run):
    name, _, out, _ = run
    events = pd.read_csv(out / "events.csv")
    switches = events[events["from_phase"] != events["to_phase"]]
    seq = [VF, *switches["to_phase"].tolist()]
    assert seq in CASES[name][1], seq


def test_errors_settled(run):
    name, scenario, out, _ = run
    ts = pd.read_parquet(out / "timeseries.parquet")
    lo, hi = CASES[name][2]
    late = ts[(ts["t"] >= lo) & (ts["t"] <= hi)]
    members = late[late["vehicle"].isin(scenario.controlled)]
    assert not members.empty
    outer = scenario.controller.outer_loop
    assert members["e_x"].abs().max() < outer.e_x_s
    assert members["e_y"].abs().max() < outer.e_y_s


def test_outer_instants_are_the_same_for_every_truck(run):
    """Outer solves at the step indices k % (tau1 / tau2) == 0 for every truck, also for one
    taken over mid-run (on_ramp_cut_in's V2: it solves once at its take-over, then with the
    others), so that the trajectories (38) they exchange refer to the same instants."""
    name, scenario, out, _ = run
    ts = pd.read_parquet(out / "timeseries.parquet")
    ratio = round(scenario.controller.outer_loop.tau1 / scenario.step_length)
    for vid, g in ts[ts["outer_solve_s"].notna()].groupby("vehicle"):
        k = np.round(g["t"].to_numpy() / scenario.step_length).astype(int)
        assert np.all(k[1:] % ratio == 0), (name, vid, k[1:][k[1:] % ratio != 0][:5])
        first = ts[ts["vehicle"] == vid]["t"].min()
        assert g["t"].iloc[0] == first  # the first step driven solves
        if name == "on_ramp_cut_in" and vid == "V2":
            assert k[0] % ratio != 0  # this one joined between two instants


def test_background_traffic_present_and_moving(run):
    _, _, _, summary = run
    assert summary["background_vehicles"] >= 10
    assert summary["background_mean_speed_mps"] > 10.0


def test_fcd_equals_the_plant_poses(run):
    _, scenario, out, _ = run
    assert_fcd_equals_the_plant(scenario, out)


def test_fcd_equals_the_plant_at_a_delayed_take_over(tmp_path):
    """Trucks that SUMO inserts with its insertion checks depart late, one by one, and are
    driven by SUMO until the last member is there; their plant follows SUMO until the step the
    controllers take them over, that step included (it lagged one step, 1 m at 20 m/s)."""
    folder = tmp_path / "checked"
    shutil.copytree(ROOT / "cut_in_constant_speed", folder)
    routes = folder / "routes.rou.xml"
    routes.write_text(routes.read_text().replace(' insertionChecks="none"', ""))
    out = tmp_path / "out"
    run_cli(folder, out, 10.0)
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert ts["t"].min() > 0.5  # the take-over was delayed
    assert_fcd_equals_the_plant(load_scenario(folder), out)


def assert_fcd_equals_the_plant(scenario, out: Path) -> None:
    """SUMO's fcd position of every controlled truck is its plant pose at every recorded row."""
    ts = pd.read_parquet(out / "timeseries.parquet")
    table = read_fcd(out, ("t", "id", "x", "y"))
    fcd = {(round(r.t, 2), r.id): (r.x, r.y) for r in table.itertuples()}
    assert set(table["id"]) <= {scenario.leader, *scenario.controlled}  # the platoon only
    worst, n = 0.0, 0
    for row in ts.itertuples():
        key = (round(row.t, 2), row.vehicle)
        if key not in fcd:
            continue
        xf, yf, _ = cog_to_sumo(row.x, row.y, row.psi, 6.0)  # 12 m trucks, CoG at the middle
        worst = max(worst, float(np.hypot(xf - fcd[key][0], yf - fcd[key][1])))
        n += 1
    assert n > 0.9 * len(ts)
    assert worst < 0.05


def _gating_scenario(tmp_path: Path, with_car: bool) -> Path:
    """cut_out_constant_speed without background flows, optionally with one car alongside V2
    in the target lane that is slowly overtaking it."""
    dst = tmp_path / ("with_car" if with_car else "free")
    shutil.copytree(ROOT / "cut_out_constant_speed", dst)
    routes = dst / "routes.rou.xml"
    text = re.sub(r"\s*<flow [^>]*/>", "", routes.read_text())
    car = ('    <vType id="slow_car" vClass="passenger" length="4.5" maxSpeed="21.5" sigma="0" '
           'lcStrategic="-1" lcKeepRight="0" lcSpeedGain="0"/>\n'
           '    <vehicle id="car1" type="slow_car" route="main" depart="0" departPos="250" '
           'departLane="1" departSpeed="21.5"/>\n')  # fmt: skip
    if with_car:
        text = text.replace("</routes>", car + "</routes>")
    routes.write_text(text)
    toml = dst / "platoon.toml"
    toml.write_text(toml.read_text().replace("time = 40.0", "time = 5.0"))
    return dst


def test_a_car_in_the_target_lane_delays_the_lane_change(tmp_path):
    runs = {}
    for with_car in (False, True):
        out = tmp_path / f"out_{with_car}"
        summary = run_cli(_gating_scenario(tmp_path, with_car), out, 40.0)
        events = pd.read_csv(out / "events.csv")
        runs[with_car] = (summary, events)
    switch = "to_phase == 'lane-changing' and from_phase != 'lane-changing'"
    free_lc = runs[False][1].query(switch)["t"].iloc[0]
    summary, events = runs[True]
    assert summary["collisions_total"] == 0
    first = events.iloc[0]
    assert first["to_phase"] == GG and "car1" in first["reason"]
    lc = events.query(switch)["t"]
    assert len(lc) == 1 and lc.iloc[0] > free_lc + 2.0


def test_a_member_removed_by_sumo_re_forms_the_platoon(tmp_path):
    """SUMO removes V2 in the middle of cut_out_constant_speed: reported, V3 closes up to V1."""
    out = tmp_path / "out"
    code = f"""
import sys
from platoon_cosim.sumo_adapter import SumoAdapter
real = SumoAdapter.step
state = {{"t": 0.0}}
def step(self):
    if abs(state["t"] - 20.0) < 1e-6:  # between two SUMO steps, as SUMO itself would
        self.remove("V2")
    s = real(self)
    state["t"] = s.time
    return s
SumoAdapter.step = step
from platoon_cosim.cli import main
sys.exit(main(["run", {str(ROOT / "cut_out_constant_speed")!r}, "--out", {str(out)!r},
               "--end", "45", "--seed", "1", "--quiet"]))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    events = pd.read_csv(out / "events.csv")
    assert any("V2 left the simulation" in r for r in events["reason"])
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert ts[ts["t"] > 20.1]["vehicle"].isin(["V2"]).sum() == 0
    v3 = ts[(ts["vehicle"] == "V3") & (ts["t"] > 20.1)]
    assert set(v3["predecessor"]) == {"V1"}
    assert v3[v3["t"] > 40.0]["e_x"].abs().max() < 0.5  # closed up to V1 at d0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["collisions_platoon"] == 0


@pytest.mark.skipif(
    shutil.which("xvfb-run") is None, reason="sumo-gui needs a display: install Xvfb (xvfb-run)"
)
def test_gui_runs_the_same_co_simulation(tmp_path):
    """``--gui`` (sumo-gui through traci, on a virtual display) gives the headless run's results.

    The window closes by itself at the end (``--quit-on-end``), so the run finishes and writes its
    outputs without anybody at the screen.
    """
    scenario = ROOT / "cut_in_constant_speed"
    cmd = [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--end", "42",
           "--seed", "1", "--quiet"]  # fmt: skip
    gui = subprocess.run(
        ["xvfb-run", "-a", *cmd, "--gui", "--out", str(tmp_path / "gui")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert gui.returncode == 0, gui.stderr[-3000:]
    assert "Traceback" not in gui.stderr
    run_cli(scenario, tmp_path / "headless", 42.0)
    timing = ["outer_solve_s", "inner_solve_s"]
    a, b = (pd.read_parquet(tmp_path / k / "timeseries.parquet") for k in ("gui", "headless"))
    assert len(a) > 0 and (a["phase"] == GG).any()  # the cut-in request at 40 s was taken up
    pd.testing.assert_frame_equal(a.drop(columns=timing), b.drop(columns=timing))
    events = [pd.read_csv(tmp_path / k / "events.csv") for k in ("gui", "headless")]
    pd.testing.assert_frame_equal(*events)
    summaries = [
        json.loads((tmp_path / k / "summary.json").read_text()) for k in ("gui", "headless")
    ]
    for key in ("sim_time_s", "collisions_platoon", "collisions_total", "min_gap_m",
                "background_vehicles", "increment_violations", "fallbacks"):  # fmt: skip
        assert summaries[0][key] == summaries[1][key], key


def test_envelope_holds(run):
    """ISO 15622 and UN R79 figures (DESIGN.md section 8) in every bundled scenario, from the plant.

    Normal driving (``envelope.normal_driving``: every truck's rows but those of its own
    collision-avoidance braking, the rows whose command the emergency envelope bounded, widened
    by the 2 s window) is held to
    the normal envelope in every scenario; the emergency envelope (``d_emergency``,
    ``jerk_emergency`` of [envelope]) applies inside the emergency intervals alone."""
    name, scenario, out, summary = run
    assert_envelope_holds(name, scenario, out, summary)
    env = summary["envelope"]
    for lc in env["lane_changes"]:
        assert lc["finished"] and lc["duration_s"] < 10.0, lc
        assert lc["lateral_excess_05s_max_mps2"] <= 1.0, lc
        assert lc["lateral_jerk_05s_max_mps3"] <= 5.0, lc
    if name not in INTRUSIONS:
        assert env["events"]["emergency_braking"] == 0, name  # normal driving needs none
    assert env["peak_slip_fraction"]["front"] < 1.0 and env["peak_slip_fraction"]["rear"] < 1.0


def assert_envelope_holds(name: str, scenario, out: Path, summary: dict) -> None:
    """The normal envelope on ``normal_driving``, the emergency one on the whole run."""
    env = summary["envelope"]
    overall, normal = env["overall"], env["normal_driving"]["overall"]
    for figures in (overall, normal):
        assert figures["a_x_max_mps2"] <= 2.0, name
        assert figures["lateral_jerk_05s_max_mps3"] <= 5.0, name
    assert normal["a_x_2s_min_mps2"] >= -3.5, name
    assert normal["jerk_1s_max_mps3"] <= 2.5 + 1e-6, name
    intervals = env["normal_driving"]["emergency_intervals"]
    # each "emergency braking:" event starts an interval of that truck's emergency rows
    events = pd.read_csv(out / "events.csv")
    braking = events[events["reason"].str.startswith("emergency braking:")]
    starts = {(iv["vehicle"], round(iv["t_start"], 2)) for iv in intervals}
    began = {(v, round(t, 2)) for v, t in zip(braking["vehicle"], braking["t"], strict=True)}
    assert began <= starts, (began, starts)
    assert len(intervals) >= len(braking) == env["events"]["emergency_braking"]
    if intervals:  # what is left: the emergency intervals, within the emergency envelope
        e = scenario.controller.envelope
        assert overall["a_x_2s_min_mps2"] >= -e.d_emergency, name
        assert overall["jerk_1s_max_mps3"] <= e.jerk_emergency + 1e-6, name
    else:
        assert normal == overall, name


def test_collision_avoidance_braking_within_the_emergency_envelope(tmp_path):
    """README, "The co-simulation, measured": aggressive_traffic with seed 2 needs
    collision-avoidance braking once (V4 at 39.35 s, for 0.25 s, a braking intruder 3.3 m
    ahead): that interval is held to the emergency envelope, the rest of the run to the normal
    one. Its 1 s jerk (measured 3.1 m/s^3) is beyond the normal 2.5 m/s^3: the normal limits on
    the whole run would fail here; without the interval, 2.3 m/s^3."""
    out = tmp_path / "out"
    summary = run_cli(ROOT / "aggressive_traffic", out, 45.0, seed=2)
    env = summary["envelope"]
    assert summary["collisions_platoon"] == 0
    assert env["events"]["emergency_braking"] >= 1
    assert env["normal_driving"]["emergency_intervals"]
    assert_envelope_holds("aggressive_traffic", load_scenario(ROOT / "aggressive_traffic"), out,
                          summary)  # fmt: skip
    assert env["overall"]["jerk_1s_max_mps3"] > 2.5  # the run needs the emergency envelope


def test_string_stable_under_constant_time_headway(run):
    """No amplification down the platoon under constant time headway (the leader's speed
    changes, the gaps opened and closed): each truck passes on at most 1.1 of its predecessor's
    peak |a_x| and |e_x| (metrics.string_stability). Constant spacing with predecessor-only
    information cannot be string stable (a known result): there the ratios are only reported."""
    name, scenario, _, summary = run
    strings = summary["envelope"]["string_stability"]
    if scenario.spacing.policy is not SpacingPolicy.CONSTANT_TIME_HEADWAY or name in INTRUSIONS:
        assert "max_accel_ratio" in strings
        return
    assert strings["max_accel_ratio"] is not None, name
    assert strings["max_accel_ratio"] <= 1.1, (name, strings)
    assert strings["max_spacing_error_ratio"] <= 1.1, (name, strings)


def test_acceleration_weight_removes_the_speed_undershoot(tmp_path):
    """The default Gamma_u[0] = 3e5 (README, "Trucks inside the physical envelope").

    V2 of the default scenario starts 6 m behind its slot and catches up at 20 m/s. With Table
    III's Gamma_u[0] = 1e-10 the jerk-limited inner loop undershoots 20 m/s by about 1.7 m/s when
    it arrives; weighting the acceleration part of (47) like the speed keeps it within 0.2 m/s.
    """
    table_iii = tmp_path / "table_iii"
    shutil.copytree(ROOT / "cut_in_constant_speed", table_iii)
    with (table_iii / "platoon.toml").open("a") as f:
        f.write("\n[inner_loop]\nGamma_u = [1e-10, 1e-2, 1.1e-6]\n")
    undershoot = {}
    for name, folder in (("default", ROOT / "cut_in_constant_speed"), ("table_iii", table_iii)):
        out = tmp_path / f"out_{name}"
        run_cli(folder, out, 20.0)
        ts = pd.read_parquet(out / "timeseries.parquet")
        undershoot[name] = 20.0 - ts.loc[ts["vehicle"] == "V2", "v_x"].min()
    assert undershoot["default"] < 0.2
    assert undershoot["table_iii"] > 1.0


def test_intruders_squeeze_into_the_gaps_of_aggressive_traffic(tmp_path_factory):
    """Assertive drivers cut into the platoon's lane between trucks: each intrusion is an event
    naming the intruder (a background vehicle), the member follows it, and no collision
    involves a platoon truck (``test_no_platoon_collision_and_bounds``)."""
    _, scenario, out, summary = run_once("aggressive_traffic", tmp_path_factory)
    events = pd.read_csv(out / "events.csv")
    found = events["reason"].str.extract(r"^intruder (\S+) ahead: following it$")[0].dropna()
    assert len(found) >= 1
    assert not set(found) & {scenario.leader, *scenario.controlled}
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert set(found) <= set(ts["predecessor"])  # the members followed them
    assert summary["collisions_platoon"] == 0


def test_the_readmes_intrusion_counts(tmp_path_factory):
    """README, "The co-simulation, measured": aggressive_traffic (seed 1, 180 s) has N
    ``intruder ... ahead`` events and M ``increment_violations``, each within 20 % of the
    README's figure. Traffic counts, not physics: SUMO's seeded drivers react to the trucks, so
    the same tree on one machine repeats them exactly (measured 32 and 41, twice; 33 and 45 since
    collision avoidance reads the braking ahead), the outer loop's Q[0] 1 % higher gave 32
    and 40, another seed 19 and 24 (seed 2). The band admits the
    few lane changes another machine's last bits may turn the other way; a change that makes the
    gaps twice as inviting or half as, or another seed, fails."""
    readme = (ROOT.parent / "README.md").read_text()
    quoted = re.search(r"between trucks\s+(\d+) times, each an `intruder \.\.\. ahead` event"
                       r"[^.]*?`increment_violations` \((\d+) in that run\)", readme, re.S)  # fmt: skip
    assert quoted, "the README's sentence on aggressive_traffic changed: change it here too"
    intrusions, violations = (int(g) for g in quoted.groups())
    _, _, out, summary = run_once("aggressive_traffic", tmp_path_factory)
    assert CASES["aggressive_traffic"][0] == 180.0 and summary["seed"] == 1
    events = pd.read_csv(out / "events.csv")
    found = events["reason"].str.match(r"^intruder \S+ ahead: following it$").sum()
    assert abs(found - intrusions) <= 0.2 * intrusions, (found, intrusions)  # [events]
    assert abs(summary["increment_violations"] - violations) <= 0.2 * violations, (
        summary["increment_violations"], violations)  # [outer steps]  # fmt: skip


def test_the_leaving_truck_reaches_its_off_ramp(tmp_path_factory):
    """V2 of off_ramp_cut_out cuts out into the deceleration lane, SUMO's driver takes it from
    there, and SUMO's tripinfo has it arrive at the end of its own route, not teleported."""
    _, scenario, out, _ = run_once("off_ramp_cut_out", tmp_path_factory)
    events = pd.read_csv(out / "events.csv")
    done = events[events["reason"].str.startswith("cut-out complete: V2 in its lane for its "
                                                  "route's offramp")]  # fmt: skip
    assert len(done) == 1 and done["from_phase"].iloc[0] == LC and done["to_phase"].iloc[0] == VF
    trip = next(t for t in ET.parse(out / "tripinfo.xml").getroot().iter("tripinfo")
                if t.attrib["id"] == "V2")  # fmt: skip
    assert trip.attrib["arrivalLane"] == "offramp_0"
    net = ET.parse(scenario.net_file).getroot()
    ramp = next(lane for lane in net.iter("lane") if lane.attrib["id"] == "offramp_0")
    assert float(trip.attrib["arrivalPos"]) == pytest.approx(float(ramp.attrib["length"]), abs=0.5)
    assert trip.attrib["vaporized"] == ""
    stats = ET.parse(out / "summary.xml").getroot()[-1]  # SUMO's last summary step
    assert stats.attrib.get("teleports", "0") == "0"
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert ts[ts["vehicle"] == "V2"]["t"].max() < float(done["t"].iloc[0]) + 0.05
    v3 = ts[(ts["vehicle"] == "V3") & (ts["t"] > float(done["t"].iloc[0]))]
    assert set(v3["predecessor"]) == {"V1"}  # the platoon closed the gap


def test_the_ramp_scenarios_cross_lane_count_changes_both_ways(tmp_path_factory):
    """The platoon's road gains a lane (an acceleration or deceleration lane) and loses it
    again; the trucks drive through both changes, V1 (in no manoeuvre) within e_y^s of its
    lane all along."""
    # the changes of the road's lane count where each truck drives (+1: a lane added)
    expected = {
        "on_ramp_cut_in": {"V1": [1, -1], "V3": [1, -1], "V2": [-1]},  # V2 joins on the merge
        "off_ramp_cut_out": {"V1": [1, -1], "V3": [1, -1], "V2": [1]},  # V2 leaves on diverge
    }
    for name, trucks in expected.items():
        _, scenario, out, _ = run_once(name, tmp_path_factory)
        road = scenario.road
        ts = pd.read_parquet(out / "timeseries.parquet")
        for vid, want in trucks.items():
            g = ts[ts["vehicle"] == vid].iloc[::10]
            counts = [len(road.lanes_at(road.to_road(x, y, 0.0).s))
                      for x, y in zip(g["x"], g["y"], strict=True)]  # fmt: skip
            changes = [b - a for a, b in itertools.pairwise(counts) if b != a]
            assert changes == want, (name, vid, changes)
        v1 = ts[ts["vehicle"] == "V1"]
        assert v1["e_y"].abs().max() < scenario.controller.outer_loop.e_y_s, name


def test_a_trigger_that_never_fires_is_an_event(tmp_path):
    """The default scenario's cut-in is due at 40 s; a run that ends at 10 s says so."""
    out = tmp_path / "out"
    summary = run_cli(ROOT / "cut_in_constant_speed", out, 10.0)
    events = pd.read_csv(out / "events.csv")
    unfired = events[events["reason"].str.startswith("trigger: ")]
    assert unfired["reason"].tolist() == [
        "trigger: manoeuvre[0] (cut-in of V2) { time = 40 } never fired; the run ended at 9.95 s"
    ]
    assert summary["envelope"]["events"]["trigger_not_fired"] == 1


def test_two_runs_in_one_process_are_identical(tmp_path):
    """libsumo keeps a pending moveToXY in process-wide state: a pose pushed after a run's last
    step was applied to the truck of that id in the next simulation of the same process, which
    started off the road (no controller, an empty time series). The adapter now sends poses
    just before stepping, so a second run in the process is the first one again."""
    from platoon_cosim.loop import run_loop

    scenario = load_scenario(ROOT / "cut_in_constant_speed")
    runs = [run_loop(scenario, tmp_path / f"out{i}", end=5.0) for i in range(2)]
    a, b = (r.timeseries().drop(columns=["outer_solve_s", "inner_solve_s"]) for r in runs)
    assert len(a) == 3 * 100  # V1, V2, V3 from the first step
    pd.testing.assert_frame_equal(a, b)
    assert runs[0].background == runs[1].background
