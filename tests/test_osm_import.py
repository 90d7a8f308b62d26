"""A platoon with a cut-in on a motorway imported from OpenStreetMap (issue #19).

The OSM file is written by the test (``tests/osm.py``: a format, not data): a three-lane motorway
(``maxspeed=100``) with a left arc of R = 700 m over 60 degrees drawn with a node every 15-30 m,
straights before and after, and a one-lane on-ramp joining from the right 300 m before the arc.
netconvert imports it as a user would (``netconvert --osm-files map.osm --geometry.remove
--ramps.guess --junctions.join -o map.net.xml``, SUMO's recommended options for OSM without the
traffic-light ones); the route is read from the network (the way's edges ``ID#0``, the
acceleration lane that ``--ramps.guess`` adds, ``ID#1``). SUMO drives the leader V0; V1 and V3
follow it on lane 0, 20 m apart (constant spacing); V2 drives in lane 1 beside its slot behind
V1 and is asked to cut in there when the last truck is 50 m into the arc (25 s). Background
traffic: 600 veh/h per lane from the start, cars from the on-ramp.

Two runs (each ``platoon-cosim run`` in its own process):

``leader-at-limit``
    V0 at the lane's limit (speedFactor 1, no deviation: SUMO's driver as it keeps a limit).
``leader-95pc``
    V0 at 95 % of it (95 km/h).

What must hold (issue #19), judged from each run's outputs: exit status 0; no platoon collision
and no ``fault:`` event; the cut-in completes; |e_y| <= e_y^s = 0.05 m in plain following once
the taken-over trucks have settled (from 10 s; no manoeuvre of the truck's own, the cut-in truck
from its request until 5 s after its lane change), curve included; the
envelope; no truck above its lane's speed limit (SUMO's lane ``speed``) by more than 0.1 m/s;
the curvature the trucks read within 10 % of the arc's, 1 / (R - d) for lane 0 at ``d`` from the
way, at least 50 m from the arc's ends.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import sumolib
import variants
from osm import (
    CutInScenario,
    ImportedMotorway,
    MotorwayDrawing,
    along_road,
    import_osm,
    lane_limits,
    netconvert_command,
    read_import,
    to_xy,
    write_osm,
    write_scenario,
)
from variants import envelope_problems, manoeuvre_outcome

from platoon_cosim.outputs import read_fcd
from platoon_cosim.road import Road

# -- the case and its tolerances ----------------------------------------------------------------
DRAWING = MotorwayDrawing()
TRIGGER = 25.0  # the cut-in request [s]: the last truck 50 m into the arc
END = 55.0  # [s]: the cut-in completes at ~46 s with the slower leader
RUNS = {"leader-at-limit": 1.0, "leader-95pc": 0.95}  # name -> the leader's speedFactor
#: The trucks are taken over at departure (t = 0) and settled this long after [s].
SETTLED_FROM = 10.0
#: |e_y| once settled [m]: e_y^s of (20), Table III.
E_Y_MAX = 0.05
#: Relative error of the curvature read on the arc, and how far from its ends [m].
KAPPA_TOLERANCE, ARC_END_MARGIN = 0.10, 50.0
#: Speed above the lane's limit that counts as above it [m/s].
SPEED_TOLERANCE = 0.1


# -- the network ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> ImportedMotorway:
    folder = tmp_path_factory.mktemp("osm")
    write_osm(folder / "map.osm", DRAWING)
    import_osm(folder / "map.osm", folder / "map.net.xml")
    return read_import(folder / "map.net.xml", DRAWING)


def test_the_osm_file_is_drawn_as_mappers_draw(tmp_path: Path) -> None:
    """The tags of the issue, the ramp joining the motorway at one of its nodes, lat/lon in 7
    decimals, and the arc's nodes (read back from the file) on its circle, 15-30 m apart."""
    write_osm(tmp_path / "map.osm", DRAWING)
    osm = ET.parse(tmp_path / "map.osm").getroot()
    assert osm.tag == "osm" and osm.attrib["version"] == "0.6"
    nodes = {n.attrib["id"]: n.attrib for n in osm.iter("node")}
    decimals = {len(a[k].split(".")[1]) for a in nodes.values() for k in ("lat", "lon")}
    assert decimals == {7}
    ways = {w.attrib["id"]: w for w in osm.iter("way")}
    tags = {i: {t.attrib["k"]: t.attrib["v"] for t in w.iter("tag")} for i, w in ways.items()}
    motorway, ramp = (next(i for i, t in tags.items() if t["highway"] == h)
                      for h in ("motorway", "motorway_link"))  # fmt: skip
    assert {k: tags[motorway][k] for k in ("lanes", "oneway", "maxspeed")} == {
        "lanes": "3", "oneway": "yes", "maxspeed": "100"}  # fmt: skip
    assert {k: tags[ramp][k] for k in ("lanes", "oneway")} == {"lanes": "1", "oneway": "yes"}
    refs = {i: [nd.attrib["ref"] for nd in w.iter("nd")] for i, w in ways.items()}
    assert refs[ramp][-1] in refs[motorway][1:-1]  # the merge node
    pts = np.array([to_xy(DRAWING.origin, float(nodes[r]["lat"]), float(nodes[r]["lon"]))
                    for r in refs[motorway]])  # fmt: skip
    off_circle = np.hypot(pts[:, 0] - DRAWING.approach, pts[:, 1] - DRAWING.radius) - DRAWING.radius
    on_arc = (np.abs(off_circle) < 0.02) & (pts[:, 0] >= DRAWING.approach - 0.02)
    chords = np.hypot(*np.diff(pts[on_arc], axis=0).T)
    assert len(chords) >= 25 and np.all(np.diff(np.flatnonzero(on_arc)) == 1)
    assert chords.sum() == pytest.approx(DRAWING.arc_length, rel=1e-3)  # the whole arc
    assert 15.0 - 0.05 <= chords.min() and chords.max() <= 30.0 + 0.05, chords
    assert chords.std() > 2.0  # not evenly spaced


def test_netconvert_imports_the_motorway(imported: ImportedMotorway) -> None:
    """Edge ids from the way ids, the lanes and limits from the tags, the acceleration lane
    guessed, and lane 0 on the arc a circle of the radius the checks below assume."""
    net = sumolib.net.readNet(str(imported.net))
    route = [net.getEdge(e) for e in imported.route]
    assert route[0].getID().endswith("#0") and route[-1].getID().endswith("#1"), imported.route
    way = route[0].getID().split("#")[0]
    assert all(e.getID().startswith(f"{way}#") for e in route), imported.route
    assert [e.getLaneNumber() for e in route] == [3, 4, 3]  # --ramps.guess: an acceleration lane
    speeds = [lane.getSpeed() for e in route for lane in e.getLanes()]  # maxspeed=100 [km/h]
    assert speeds == pytest.approx([100 / 3.6] * len(speeds), abs=0.01)
    assert imported.ramp_route[1:] == imported.route[1:]
    assert net.getEdge(imported.ramp_route[0]).getLaneNumber() == 1
    assert imported.scale == pytest.approx(0.99988, abs=2e-5)  # UTM zone 32 at 11 deg E
    assert imported.spine_offset == pytest.approx(-3.2, abs=0.02)  # 3.2 m lanes about the way
    # lane 0's shape points on the arc lie on a circle of spine_radius (Kasa's fit)
    road = Road.from_net(imported.net, list(imported.route))
    pts = np.array([p for e in route for p in e.getLane(e.getLaneNumber() - 3).getShape()])
    s = np.array([road.to_road(x, y, 0.0).s for x, y in pts])
    arc = pts[(s > imported.arc[0] + 10.0) & (s < imported.arc[1] - 10.0)]
    a = np.c_[2 * arc, np.ones(len(arc))]
    (cx, cy, c), *_ = np.linalg.lstsq(a, (arc**2).sum(axis=1), rcond=None)
    radius = math.sqrt(c + cx * cx + cy * cy)
    assert len(arc) >= 25
    assert radius == pytest.approx(imported.spine_radius, abs=0.5)
    assert netconvert_command(Path("map.osm"), Path("map.net.xml"))[1:] == [
        "--osm-files", "map.osm", "--geometry.remove", "--ramps.guess", "--junctions.join",
        "-o", "map.net.xml"]  # fmt: skip


# -- the runs ------------------------------------------------------------------------------------
class Run(variants.Run):
    """A finished run of a :class:`CutInScenario` (its ``variant``)."""

    @property
    def scenario(self) -> CutInScenario:
        return self.variant


def run_cli(scenario: CutInScenario, out: Path) -> Run:
    """``platoon-cosim run`` in its own process (libsumo runs one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario.folder), "--out", str(out),
         "--end", str(scenario.end), "--seed", "1", "--quiet", "--no-figures"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    return Run(scenario, out, json.loads((out / "summary.json").read_text()))


@pytest.fixture(scope="module")
def runs(request, imported: ImportedMotorway, tmp_path_factory: pytest.TempPathFactory):
    """The runs the selected tests of this file need, one after the other in the background.

    Not side by side: in a fresh cache (``$PLATOON_COSIM_CACHE``, one per test session) each run
    would compile the NMPC's C code itself, and that compile is most of a cold run's time.
    """
    wanted = {
        item.callspec.params["name"]
        for item in request.session.items
        if item.module is not None and item.module.__name__ == __name__
        and hasattr(item, "callspec") and "name" in item.callspec.params
    }  # fmt: skip
    root = tmp_path_factory.mktemp("osm-runs")
    pool = ThreadPoolExecutor(max_workers=1)
    futures: dict[str, Future[Run]] = {}
    for name, factor in RUNS.items():
        if name in wanted:
            sc = write_scenario(root / name, imported, leader_speed_factor=factor,
                                trigger_time=TRIGGER, end=END)  # fmt: skip
            futures[name] = pool.submit(run_cli, sc, root / f"{name}-out")
    yield futures
    pool.shutdown(cancel_futures=True)


every_run = pytest.mark.parametrize("name", list(RUNS))


@every_run
def test_no_collision_and_no_fault(runs, name):
    run = runs[name].result()
    assert run.summary["collisions_platoon"] == 0, run.summary["collisions"]
    reasons = run.events["reason"].fillna("")
    faults = reasons[reasons.str.startswith("fault:")]
    assert faults.empty, faults.tolist()
    assert run.summary["background_vehicles"] > 0


@every_run
def test_cut_in_completes(runs, name):
    run = runs[name].result()
    outcome, reason = manoeuvre_outcome(run.events, run.scenario.trigger_time)
    assert outcome == "completed", f"{outcome}: {reason}"


@every_run
def test_lateral_error_when_following(runs, name):
    """|e_y| <= e_y^s in plain following once settled, curve included."""
    run = runs[name].result()
    ts = run.ts
    # plain following: no manoeuvre of the truck's own (``manoeuvring``: a truck whose
    # assignment changed, until its spacing error has stayed within e_x^s for 5 s)
    # and the cut-in truck from its request until 5 s after its lane change is confirmed (its
    # lateral motion settles then: 0.052 m 3.5 s after it, behind a leader at the limit)
    done = run.events[run.events["reason"].str.contains("in the platoon's lane", na=False)]
    settled = float(done["t"].iloc[0]) + 5.0 if len(done) else math.inf
    changing = (ts["vehicle"] == run.scenario.candidate) & (ts["t"] < settled)
    rest = ts[(ts["t"] >= SETTLED_FROM) & ~changing & ~ts["manoeuvring"].astype(bool)]
    worst = rest.loc[rest["e_y"].abs().idxmax()]
    per_truck = rest.groupby("vehicle")["e_y"].agg(lambda e: round(float(e.abs().max()), 4))
    assert abs(worst["e_y"]) <= E_Y_MAX, (
        f"{worst['vehicle']} e_y = {worst['e_y']:.4f} m at {worst['t']:.2f} s ({worst['phase']}, "
        f"v_x = {worst['v_x']:.2f} m/s, kappa = {worst['kappa']:.5f} 1/m); per truck "
        f"{per_truck.to_dict()}"
    )


@every_run
def test_envelope_holds(runs, name):
    problems = envelope_problems(runs[name].result().summary)
    assert not problems, problems


@every_run
def test_no_truck_above_the_lane_speed_limit(runs, name, imported):
    """v_x against SUMO's ``speed`` of the lane the truck is on (the fcd's lane, the network's
    limit), every step."""
    run = runs[name].result()
    rows = lane_limits(run.ts, read_fcd(run.out), imported.net)
    assert rows["limit"].notna().all(), rows[rows["limit"].isna()].head()
    over = rows["v_x"] - rows["limit"]
    worst = rows.loc[over.idxmax()]
    assert over.max() <= SPEED_TOLERANCE, (
        f"{worst['vehicle']} at {worst['v_x']:.3f} m/s on {worst['lane']} (limit "
        f"{worst['limit']:.2f} m/s) at {worst['t']:.2f} s"
    )


@every_run
def test_curvature_read_on_the_arc(runs, name, imported):
    """``kappa`` (the reference line's curvature at the truck's s; the reference line is lane 0,
    the spine) within 10 % of 1 / (R - d) wherever a truck is on the arc, away from its ends."""
    run = runs[name].result()
    road = Road.from_net(imported.net, list(imported.route))
    ts = run.ts.assign(s=along_road(run.ts, road))
    lo, hi = imported.arc[0] + ARC_END_MARGIN, imported.arc[1] - ARC_END_MARGIN
    on_arc = ts[ts["s"].between(lo, hi)]
    assert set(on_arc["vehicle"]) == {"V1", "V2", "V3"}
    assert on_arc.groupby("vehicle")["s"].agg(lambda s: s.max() - s.min()).min() > 0.9 * (hi - lo)
    true = 1.0 / imported.spine_radius
    error = (on_arc["kappa"] - true) / true
    worst = on_arc.loc[error.abs().idxmax()]
    assert error.abs().max() <= KAPPA_TOLERANCE, (
        f"{worst['vehicle']} read {worst['kappa']:.6f} 1/m at s = {worst['s']:.1f} m "
        f"({worst['s'] - imported.arc[0]:.1f} m into the arc), the arc's {true:.6f} 1/m"
    )
