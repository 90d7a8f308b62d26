"""Speed limits (issue #19) co-simulated in SUMO for real (headless libsumo), part 2.

Scenario folders are generated here (``tests/variants.py``'s ``make_scenario``) on straight
three-lane roads built with the wheel's netconvert, drawn as netconvert and OSM imports draw
them (a shape point every 20 m, kinks of a few tenths of a degree; STYLE.md 20), with the
variants' background traffic:

(a) ``lane``: lanes limited to 25 m/s and a free SUMO leader whose speedFactor 1.2 takes it to
    30 m/s: the followers keep 25 m/s, a ``(speed-lane)`` event and its count in summary.json;
(b) ``vtype``: the trucks' vType ``maxSpeed`` 25 m/s on the 36.1 m/s highway, the leader's
    profile rising to 30 m/s: the trucks keep 25 m/s (``(speed-vtype)``);
(c) ``truck``: ``[platoon] truck_speed_limit = 22.2`` (80 km/h) behind a leader at 25 m/s,
    the trucks taken over at 25 m/s: they slow to 22.2 m/s inside the envelope and keep it;
(d) ``drop``: 30 m/s for 1500 m, then 22.22 m/s (edge ``slow``), a free leader at 1.2 times the
    limits: each truck is at the lower limit when its front bumper enters ``slow``, and slows
    for it at a_x >= -3.5 m/s^2 (a_x from the plant's columns, dv_x/dt - v_y gamma, never from
    SUMO's speeds; DESIGN.md section 8).

Each run is ``platoon-cosim run`` in its own process (``tests/test_cosim.py::run_cli``), the
four on a pool of two workers. Tolerances: ``SPEED_TOL`` of ``tests/test_speed_limits.py``
(0.1 m/s): a truck keeps its limit through its reference and the governor, not a hard bound on
the plant, whose drive lags its command.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import variants
from test_cosim import run_cli
from test_speed_limits import SPEED_TOL, a_x, moving_mean
from variants import Network, Variant, build, envelope_problems, make_scenario, netconvert

from platoon_cosim import metrics
from platoon_cosim.outputs import read_fcd
from platoon_cosim.scenario import load_scenario

pytest.importorskip("sumo")  # the eclipse-sumo wheel (netconvert, SUMO)

#: Shape points of the generated roads every this many metres [m], each off the straight line
#: by up to :data:`JITTER_M` (OSM-like drawing).
VERTEX_SPACING_M = 20.0
JITTER_M = 0.03
#: A 12 m truck's centre of gravity to its front bumper [m] (half its length, ``[truck]``).
COG_TO_FRONT = 6.0


def straight_sources(edges: list[tuple[str, float, float]]) -> tuple[str, str]:
    """Plain-XML nodes and edges of a straight road along +x, ``(id, length [m], speed [m/s])``
    per edge, with ``build.py``'s cross-section and a shape point every 20 m."""
    rng = np.random.default_rng(19)
    nodes, rows, x = [("n0", 0.0)], [], 0.0
    for i, (eid, length, speed) in enumerate(edges):
        n = round(length / VERTEX_SPACING_M)
        xs = x + length * np.arange(1, n) / n
        shape = [(x, 0.0), *((float(p), float(rng.uniform(-JITTER_M, JITTER_M))) for p in xs),
                 (x + length, 0.0)]  # fmt: skip
        x += length
        nodes.append((f"n{i + 1}", x))
        pts = " ".join(f"{px:.3f},{py:.3f}" for px, py in shape)
        rows.append(
            f'    <edge id="{eid}" from="n{i}" to="n{i + 1}" priority="10" numLanes="{build.LANES}" '
            f'speed="{speed:.2f}" width="{build.LANE_WIDTH:.2f}" spreadType="center" '
            f'disallow="pedestrian bicycle" shape="{pts}"/>'
        )
    nod = "\n".join(["<nodes>", *(f'    <node id="{k}" x="{v:.3f}" y="0.000" type="priority"/>'
                                  for k, v in nodes), "</nodes>\n"])  # fmt: skip
    return nod, "\n".join(["<edges>", *rows, "</edges>\n"])


def build_straight(folder: Path, name: str, edges: list[tuple[str, float, float]]) -> Network:
    """Write and netconvert :func:`straight_sources` into ``folder`` (``build.py``'s options)."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / name
    nod, edg = straight_sources(edges)
    Path(f"{stem}.nod.xml").write_text(nod)
    Path(f"{stem}.edg.xml").write_text(edg)
    netconvert(stem)
    return Network(name, stem, " ".join(e[0] for e in edges))


#: The drop's two edges: (id, length [m], speed [m/s]).
DROP = [("fast", 1500.0, 30.0), ("slow", 3500.0, 22.22)]
#: The runs: the network's edges, make_scenario's arguments, an extra [platoon] line.
CASES: dict[str, dict[str, Any]] = {
    "lane": dict(
        edges=[("highway", 4000.0, 25.0)], extra="",
        kw=dict(speed=25.0, n_members=2, end=40.0, leader_profile=None, leader_max_speed=40.0,
                leader_speed_factor=1.2),
    ),
    "vtype": dict(
        edges=None, extra="",
        kw=dict(speed=25.0, n_members=2, end=35.0, truck_max_speed=25.0,
                leader_profile=([0.0, 5.0, 10.0], [25.0, 25.0, 30.0])),
    ),
    "truck": dict(
        edges=None, extra="truck_speed_limit = 22.2",
        kw=dict(speed=25.0, n_members=2, end=30.0),
    ),
    "drop": dict(
        edges=DROP, extra="",
        kw=dict(speed=28.0, n_members=2, end=60.0, leader_profile=None, leader_max_speed=40.0,
                leader_speed_factor=1.2),
    ),
}  # fmt: skip


class Run(variants.Run):
    """A finished run, with its events' reasons and the lane limit of its time series."""

    @cached_property
    def reasons(self) -> list[str]:
        return [str(r) for r in self.events["reason"]]

    def lane_limit(self) -> pd.DataFrame:
        """The time series with each row's front ``s`` and the lane's limit there [m, m/s]."""
        road = load_scenario(self.variant.folder).road
        assert road is not None
        ts = self.ts.copy()
        s = [road.to_road(x, y, p).s for x, y, p in zip(ts["x"], ts["y"], ts["psi"], strict=True)]
        ts["front"] = np.asarray(s) + COG_TO_FRONT
        lanes = road.lane_offsets()
        lane = [int(np.argmin([abs(y - o) for o in lanes])) for y in ts["y"]]  # straight: d ~ y
        ts["limit"] = [road.speed_limit(f, j) for f, j in zip(ts["front"], lane, strict=True)]
        ts.attrs["starts"] = dict(road.edge_starts)
        return ts


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Future[Run]]]:
    """The four runs, started at once on two workers (longest first)."""
    root = tmp_path_factory.mktemp("speed-limits")
    straight = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "_networks"
    pool = ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1)))
    futures: dict[str, Future[Run]] = {}
    for name in sorted(CASES, key=lambda n: -CASES[n]["kw"]["end"]):
        case = CASES[name]
        if case["edges"] is None:  # the bundled straight highway, 36.1 m/s
            network = Network("straight", straight / "straight_highway", "highway")
        else:
            network = build_straight(root / "networks", name, case["edges"])
        variant = make_scenario(root / name, network, **case["kw"])
        if case["extra"]:
            toml = variant.folder / "platoon.toml"
            text = toml.read_text()
            assert "lane = 0\n" in text
            toml.write_text(text.replace("lane = 0\n", f"lane = 0\n{case['extra']}\n", 1))
        out = root / f"{name}-out"

        def job(variant: Variant = variant, out: Path = out) -> Run:
            return Run(variant, out, run_cli(variant.folder, out, variant.end))

        futures[name] = pool.submit(job)
    yield futures
    pool.shutdown(cancel_futures=True)


# -- (a) the lane's limit, a leader faster than it ------------------------------------------------
def test_followers_keep_the_lanes_limit_behind_a_faster_leader(runs):
    run = runs["lane"].result()
    leader = read_fcd(run.out, ("id", "speed"))
    leader_top = float(leader.loc[leader["id"] == run.variant.leader, "speed"].max())
    assert leader_top > 25.0 + 2.0, f"the leader only reached {leader_top:.2f} m/s"
    ts = run.lane_limit()
    # the lane's limit over the ground (Road.speed_limit): SUMO's times its lane's shape length
    # over SUMO's length, within 1 mm/s of it on a straight drawn with kinks
    np.testing.assert_allclose(ts["limit"], 25.0, atol=1e-3)
    over = (ts["v_x"] - ts["limit"]).max()
    assert over <= SPEED_TOL, ts.loc[(ts["v_x"] - ts["limit"]).idxmax()].to_dict()
    assert run.summary["collisions_platoon"] == 0
    assert not envelope_problems(run.summary), envelope_problems(run.summary)
    lane = [r for r in run.reasons if r.endswith("(speed-lane)")]
    assert "limit: V1 held at the lane's speed limit 25.0 m/s (speed-lane)" in lane, run.reasons
    counts = run.summary["envelope"]["events"]
    assert counts["limit_speed_lane"] == len(lane) >= 1
    assert counts["limit_speed_vtype"] == counts["limit_speed_truck"] == 0
    assert run.summary["envelope"]["per_truck"]["V1"]["events"]["limit_speed_lane"] >= 1


# -- (b) the truck's speed limiter ------------------------------------------------------------------
def test_trucks_keep_their_vtype_max_speed(runs):
    run = runs["vtype"].result()
    top = run.ts.groupby("vehicle")["v_x"].max()
    assert (top <= 25.0 + SPEED_TOL).all(), top.to_dict()
    last = run.ts[run.ts["t"] >= run.variant.end - 5.0]
    assert (last["v_x"] >= 25.0 - 0.5).all()  # at the limiter, not below it
    assert run.summary["collisions_platoon"] == 0
    assert not envelope_problems(run.summary), envelope_problems(run.summary)
    vtype = [r for r in run.reasons if r.endswith("(speed-vtype)")]
    assert "limit: V1 held at its speed limiter (vType maxSpeed) 25.0 m/s (speed-vtype)" in vtype
    assert run.summary["envelope"]["events"]["limit_speed_vtype"] == len(vtype)


# -- (c) the trucks' legal limit from platoon.toml ----------------------------------------------------
def test_trucks_keep_the_truck_limit_of_platoon_toml(runs):
    run = runs["truck"].result()
    assert load_scenario(run.variant.folder).truck_speed_limit == 22.2
    ts = run.ts
    assert ts["v_x"].max() <= 25.0 + SPEED_TOL  # taken over at 25 m/s, never faster
    late = ts[ts["t"] >= 10.0]  # 2.8 m/s at 1 m/s^2, and the loops' lag
    assert late["v_x"].max() <= 22.2 + SPEED_TOL, late.groupby("vehicle")["v_x"].max()
    assert (late["v_x"] >= 22.2 - 0.5).all()
    for vid, d in ts.groupby("vehicle"):
        t, acc = d["t"].to_numpy(), a_x(*(d[c].to_numpy() for c in ("t", "v_x", "v_y", "gamma")))
        dt = float(np.median(np.diff(t)))
        assert acc.min() >= -metrics.DECELERATION_MAX, vid  # not braking for the limit
        assert moving_mean(acc, round(2.0 / dt)).min() >= -2.0, vid  # 1 m/s^2 planned
    truck = [r for r in run.reasons if r.endswith("(speed-truck)")]
    assert "limit: V1 held at the trucks' speed limit 22.2 m/s (speed-truck)" in truck
    assert run.summary["envelope"]["events"]["limit_speed_truck"] == len(truck) >= 2
    assert not envelope_problems(run.summary), envelope_problems(run.summary)


# -- (d) a lower limit on the second edge -------------------------------------------------------------
def test_the_lower_limit_of_the_next_edge_is_met_before_it(runs):
    run = runs["drop"].result()
    ts = run.lane_limit()
    start = ts.attrs["starts"]["slow"]
    for vid, d in ts.groupby("vehicle"):
        inside = d[d["front"] >= start]
        assert not inside.empty, f"{vid} never reached the slow edge"
        entry = inside.iloc[0]
        assert entry["v_x"] <= 22.22 + SPEED_TOL, entry.to_dict()
        over = d["v_x"] - d["limit"]
        assert over.max() <= SPEED_TOL, d.loc[over.idxmax()].to_dict()
        # it slowed for it inside the envelope: a_x from the plant's columns
        t = d["t"].to_numpy()
        acc = a_x(*(d[c].to_numpy() for c in ("t", "v_x", "v_y", "gamma")))
        dt = float(np.median(np.diff(t)))
        assert acc.min() >= -metrics.DECELERATION_MAX, (vid, acc.min())
        assert moving_mean(acc, round(2.0 / dt)).min() >= -metrics.DECELERATION_MAX
        before = d[(d["front"] < start) & (d["front"] >= start - 300.0)]
        assert before["v_x"].max() > 22.22 + 2.0  # it was faster, and slowed before the edge
    # the first truck slows for the limit itself; the one behind it follows it down, below its
    # own approach to the limit (an event only if its cap cut its reference)
    ahead = [r for r in run.reasons if "slowing for the lane's speed limit 22.2 m/s" in r]
    assert "V1" in {r.split()[1] for r in ahead}, run.reasons
    assert all(r.endswith(" m ahead (speed-lane)") for r in ahead)
    assert not envelope_problems(run.summary), envelope_problems(run.summary)
    assert run.summary["collisions_platoon"] == 0
