"""Platoons on roads drawn as users draw them, co-simulated in SUMO (issue #19).

Networks imported from OpenStreetMap and most networks made by netconvert draw a curve with a
vertex every 10-30 m and kinks of tenths of a degree on straights. The networks here are built in
the test with the wheel's netconvert: an 800 m straight drawn with kinks of +-0.3 deg every 50 m, then
a 60 deg left arc of radius R drawn every h metres, then a straight. On them:

1. The case measured before the reference line was fitted (README, "Roads as users draw them"):
   R = 600 m drawn every 21 m, six trucks under constant time headway behind a free SUMO leader
   at about 34 m/s, and a cut-in. Before: the curvature read alternated 0.0014/0.0025 1/m, the
   lateral errors grew to 1-2 m, three trucks left their lanes (faults) and the cut-in was
   aborted. Now: no fault, no collision, no truck out of its lane, the cut-in completes, the
   envelope holds.
2. Plain following at 15, 25 and 33 m/s on arcs of 500-1500 m drawn every 10-30 m: every truck
   within e_y^s = 0.05 m of its lane's centre once taken over and settled (10 s), the arc's ends
   included, and the curvature it reads within 10 % of the arc's away from the arc's ends.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from test_cosim import run_cli
from variants import (
    Network,
    build,
    envelope_problems,
    make_scenario,
    manoeuvre_outcome,
    netconvert,
)

from controllers.envelope import EnvelopeParams

KINK_DEG = 0.3  # kinks of the straight before the arc [deg]
KINK_STEP = 50.0  # spacing of the kinks [m]
APPROACH = 800.0  # length of the kinked straight [m]
ARC_DEG = 60.0  # the arc's swept angle [deg]
EXIT = 3000.0  # straight after the arc [m]
E_Y_S = 0.05  # e_y^s of Table III [m]
SETTLED_AFTER_S = 10.0  # after the take-over at 0 s [s]
HEAD = 250.0  # the leader's front at the start of a following run: the trucks drive the kinks [m]


def build_road(folder: Path, radius: float, spacing: float) -> Network:
    """Write and netconvert the kinked straight, the arc drawn every ``spacing`` and the exit."""
    folder.mkdir(parents=True, exist_ok=True)
    pts, heading = [(0.0, 0.0)], 0.0
    for k in range(round(APPROACH / KINK_STEP)):
        heading += math.radians(KINK_DEG) * (1 if k % 2 else -1)  # a zig-zag: no net turn
        x, y = pts[-1]
        pts.append((x + KINK_STEP * math.cos(heading), y + KINK_STEP * math.sin(heading)))
    x0, y0 = pts[-1]
    theta = math.radians(ARC_DEG)
    n = max(1, round(theta * radius / spacing))
    arc = [(x0 + radius * math.sin(theta * k / n), y0 + radius * (1.0 - math.cos(theta * k / n)))
           for k in range(n + 1)]  # fmt: skip
    end = (arc[-1][0] + EXIT * math.cos(theta), arc[-1][1] + EXIT * math.sin(theta))
    f = build._fmt
    nodes = {"start": pts[0], "arc_begin": arc[0], "arc_end": arc[-1], "end": end}
    common = (f'priority="10" numLanes="{build.LANES}" speed="{build.SPEED:.2f}" '
              f'width="{build.LANE_WIDTH:.2f}" spreadType="center" disallow="pedestrian bicycle"')  # fmt: skip
    stem = folder / f"kinked{radius:g}_{spacing:g}"
    Path(f"{stem}.nod.xml").write_text(
        "<nodes>\n"
        + "".join(
            f'    <node id="{k}" x="{f(x)}" y="{f(y)}" type="priority"/>\n'
            for k, (x, y) in nodes.items()
        )
        + "</nodes>\n"
    )

    def shape(p: list[tuple[float, float]]) -> str:
        return " ".join(f"{f(x)},{f(y)}" for x, y in p)

    Path(f"{stem}.edg.xml").write_text(
        "<edges>\n"
        f'    <edge id="approach" from="start" to="arc_begin" {common} shape="{shape(pts)}"/>\n'
        f'    <edge id="arc" from="arc_begin" to="arc_end" {common} shape="{shape(arc)}"/>\n'
        f'    <edge id="exit" from="arc_end" to="end" {common}/>\n'
        "</edges>\n"
    )
    netconvert(stem)
    return Network(stem.name, stem, "approach arc exit", (APPROACH, APPROACH + theta * radius),
                   radius)  # fmt: skip


#: name -> (R [m], vertex spacing [m], make_scenario's arguments)
CASES: dict[str, tuple[float, float, dict[str, Any]]] = {
    "issue-600m-every-21m-six-trucks-34mps": (600.0, 21.0, dict(
        speed=34.0, policy="constant-time-headway", manoeuvre="cut-in", n_members=6,
        trigger_time=30.0, end=115.0, leader_profile=None,
    )),
    # an arc too tight for the speed: the trucks slow to sqrt(a_lat_curve / kappa) before it
    "curve-speed-33mps-R500-every-20m": (500.0, 20.0, dict(
        speed=33.0, policy="constant-time-headway", n_members=2, head=HEAD,
        end=(APPROACH - HEAD + math.radians(ARC_DEG) * 500.0 + 300.0) / 31.0,
    )),
    **{
        f"follow-{v}mps-R{r:g}-every-{h:g}m": (r, h, dict(
            speed=float(v), policy="constant-time-headway", n_members=3, head=HEAD,
            end=(APPROACH - HEAD + math.radians(ARC_DEG) * r + 300.0) / v,
        ))
        for v, r, h in ((15, 500.0, 30.0), (25, 500.0, 10.0), (25, 1000.0, 20.0),
                        (33, 1000.0, 30.0), (33, 1500.0, 20.0))
    },
}  # fmt: skip
FOLLOWING = [name for name in CASES if name.startswith("follow-")]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Future[tuple[Any, Path, dict]]]:
    """Every case, started at once on two workers (each run is its own process)."""
    root = tmp_path_factory.mktemp("coarse_roads")
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {}
    for name, (radius, spacing, spec) in CASES.items():
        variant = make_scenario(root / name, build_road(root / f"{name}-net", radius, spacing),
                                **spec)  # fmt: skip
        out = root / f"{name}-out"
        futures[name] = pool.submit(lambda v=variant, o=out: (v, o, run_cli(v.folder, o, v.end)))
    yield futures
    pool.shutdown(cancel_futures=True)


def _result(runs: dict, name: str) -> tuple[Any, pd.DataFrame, pd.DataFrame, dict]:
    variant, out, summary = runs[name].result()
    return (
        variant,
        pd.read_parquet(out / "timeseries.parquet"),
        pd.read_csv(out / "events.csv"),
        summary,
    )


def test_the_issues_case_keeps_every_truck_in_its_lane(runs):
    variant, ts, events, summary = _result(runs, "issue-600m-every-21m-six-trucks-34mps")
    assert summary["collisions_platoon"] == 0
    reasons = events["reason"].fillna("")
    assert not reasons.str.startswith("fault:").any(), reasons[reasons.str.startswith("fault:")]
    outcome, reason = manoeuvre_outcome(events, variant.trigger_time)
    assert outcome == "completed", f"{outcome}: {reason}"
    assert not envelope_problems(summary), envelope_problems(summary)
    # outside the cut-in truck's lane change, every truck within 0.1 m of its centre (0.044 m
    # measured at 35 m/s, the arc's ends included; 0.076 m before the road ahead of the inner
    # loop, PlatoonController._preview; before the fit: 2.01 m, a fault)
    rest = ts[(ts["t"] >= SETTLED_AFTER_S) & (ts["vehicle"] != variant.vehicle)]
    assert rest["e_y"].abs().max() < 0.1, rest.loc[rest["e_y"].abs().idxmax()].to_dict()


@pytest.mark.parametrize("name", FOLLOWING)
def test_plain_following_keeps_the_lane_centre(runs, name):
    _, ts, _, summary = _result(runs, name)
    assert summary["collisions_platoon"] == 0
    assert not envelope_problems(summary), envelope_problems(summary)
    settled = ts[ts["t"] >= SETTLED_AFTER_S]
    worst = settled.loc[settled["e_y"].abs().idxmax()]
    assert abs(worst["e_y"]) <= E_Y_S, (
        f"{worst['vehicle']} e_y = {worst['e_y']:.3f} m at {worst['t']:.2f} s "
        f"(v_x = {worst['v_x']:.2f} m/s, kappa = {worst['kappa']:.5f} 1/m)"
    )


@pytest.mark.parametrize("name", FOLLOWING)
def test_the_curvature_read_is_the_arcs(runs, name):
    """``kappa`` (the reference line's: lane 0, the spine, 3.75 m outside the centre line of the
    left arc) within 10 % of 1 / (R + 3.75 m) while the trucks are on the arc, 60 m from its
    ends (the spline's transition and overshoot at the ends), and no curve on the kinked
    straight."""
    _, ts, _, _ = _result(runs, name)
    radius = CASES[name][0]
    lane0 = 1.0 / (radius + build.LANE_WIDTH)
    on_arc = ts[ts["kappa"] > 0.5 * lane0]
    assert not on_arc.empty
    for _, g in on_arc.groupby("vehicle"):
        t0, t1 = g["t"].min(), g["t"].max()
        v = g["v_x"].mean()
        inner = g[g["t"].between(t0 + 60.0 / v, t1 - 60.0 / v)]
        assert len(inner) > 0
        err = np.abs(inner["kappa"].to_numpy() / lane0 - 1.0)
        assert err.max() < 0.10, (name, radius, err.max())
    # the kinked straight (along +x, from x = 0 to the arc's start near x = 800 m), 300 m from
    # the arc: a guard, not yet a result. One penalty serves the whole road, and the arc's ends
    # take the fit's tolerance, so the kinks keep the curvature a 25 m average of the polyline
    # reads, +-2.1e-4 1/m (4.8 km; without an arc, 7.9e-5: tests/test_road.py), open
    before = ts[ts["x"] < APPROACH - 300.0]
    assert len(before) > 0
    assert before["kappa"].abs().max() < 2.5e-4


def test_an_arc_too_tight_for_the_speed_slows_the_trucks_before_it(runs):
    """33 m/s on R = 500 m would ask 2.2 m/s^2 of steady lateral acceleration: the speed
    reference yields to sqrt(a_lat_curve / kappa) (2.0 m/s^2, ``[envelope]``; 31.7 m/s on lane 0)
    and is met before the arc at the planned 1 m/s^2, with a ``(speed-curve)`` event, and every
    truck keeps its lane. The SUMO leader does not slow: the gap to it grows."""
    variant, ts, events, summary = _result(runs, "curve-speed-33mps-R500-every-20m")
    a_lat = EnvelopeParams().a_lat_curve
    v_curve = math.sqrt(a_lat * (500.0 + build.LANE_WIDTH))  # [m/s], lane 0
    assert summary["collisions_platoon"] == 0
    assert not envelope_problems(summary), envelope_problems(summary)
    reasons = events["reason"].fillna("")
    curve = reasons[reasons.str.endswith("(speed-curve)")]
    # an episode per truck and curve (a curve's speed varies along it: not one per value)
    assert len(variant.members) <= len(curve) <= 2 * len(variant.members), reasons.tolist()
    assert summary["envelope"]["events"]["limit_speed_curve"] == len(curve)
    on_arc = ts[ts["kappa"] > 0.9 / (500.0 + build.LANE_WIDTH)]
    assert not on_arc.empty
    assert on_arc["v_x"].max() <= v_curve + 0.1, on_arc.loc[on_arc["v_x"].idxmax()].to_dict()
    assert (on_arc["v_x"] ** 2 * on_arc["kappa"]).max() <= a_lat + 0.1  # [m/s^2]
    # every truck keeps its lane: within 0.1 m of its centre (measured 0.048 m, at the arc's
    # exit, where the curvature falls and the truck speeds up again; 0.076 m before the road
    # ahead of the inner loop, PlatoonController._preview, and then with a_lat_curve = 1.5 m/s^2,
    # 27.5 m/s in the arc, 0.072 m)
    assert ts[ts["t"] >= SETTLED_AFTER_S]["e_y"].abs().max() <= 0.1
