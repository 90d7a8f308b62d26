"""``platoon_cosim.road``: road coordinates from the bundled SUMO networks (sumolib only)."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest

from platoon_cosim.errors import ScenarioError
from platoon_cosim.road import FIT_TOLERANCE, Road, RoadPose

NETS = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "_networks"
STRAIGHT = NETS / "straight_highway.net.xml"
CURVED = NETS / "curved_highway.net.xml"
CURVED_EDGES = ("approach", "arc", "exit")
WIDTH = 3.75
RADIUS = 500.0  # of the carriageway's centre (lane 1); lane 0 runs at 503.75 m
ARC = (1000.0, 2500.0)  # s range of the arc, roughly [m]


@pytest.fixture(scope="module")
def straight() -> Road:
    return Road.from_net(STRAIGHT, ["highway"])


@pytest.fixture(scope="module")
def curved() -> Road:
    return Road.from_net(CURVED, CURVED_EDGES)


# ---------------------------------------------------------------- straight road
def test_straight_road_is_the_x_axis_shifted_to_lane_0(straight: Road) -> None:
    assert straight.lane_count == 3
    assert straight.lane_width == pytest.approx(WIDTH)
    assert straight.length == pytest.approx(6000.0)
    assert straight.lane_offsets() == pytest.approx([0.0, WIDTH, 2 * WIDTH])
    assert straight.boundaries() == pytest.approx((-WIDTH / 2, 2.5 * WIDTH))
    y_lane0 = -WIDTH  # spreadType="center": lane 1 on y = 0
    rng = np.random.default_rng(0)
    for x, y, psi in zip(
        rng.uniform(0, 6000, 300),
        rng.uniform(-6, 10, 300),
        rng.uniform(-0.3, 0.3, 300),
        strict=True,
    ):
        pose = straight.to_road(x, y, psi)
        assert isinstance(pose, RoadPose)
        assert pose.s == pytest.approx(x, abs=1e-9)
        assert pose.d == pytest.approx(y - y_lane0, abs=1e-9)
        assert pose.psi_rel == pytest.approx(psi, abs=1e-12)
        assert pose.curvature == 0.0
    assert straight.to_xy(1234.5, WIDTH) == pytest.approx((1234.5, 0.0, 0.0), abs=1e-12)
    assert (
        straight.lane_of(4.0) == 1 and straight.lane_of(-3.0) == 0 and straight.lane_of(20.0) == 2
    )


def test_psi_rel_is_wrapped(straight: Road) -> None:
    assert straight.to_road(10.0, -3.75, 2 * math.pi + 0.1).psi_rel == pytest.approx(0.1)
    assert straight.to_road(10.0, -3.75, math.pi - 0.05 + 2 * math.pi).psi_rel == pytest.approx(
        math.pi - 0.05
    )


# ---------------------------------------------------------------- curved road
def test_curved_road_lanes_and_edges(curved: Road) -> None:
    assert curved.lane_count == 3
    assert curved.lane_offsets() == pytest.approx([0.0, WIDTH, 2 * WIDTH])
    # 1 km + the arc of lane 0 (radius 503.75 m over 3 rad) + 2 km, less the junction cut-backs
    assert curved.length == pytest.approx(1000 + 3 * (RADIUS + WIDTH) + 2000, abs=2.0)
    assert list(curved.edge_starts) == list(CURVED_EDGES)
    assert curved.edge_starts["approach"] == pytest.approx(0.0, abs=1e-9)
    assert curved.edge_starts["arc"] == pytest.approx(1000.0, abs=0.5)
    assert curved.edge_starts["exit"] == pytest.approx(1000 + 3 * (RADIUS + WIDTH), abs=2.0)


def test_lane_centrelines_lie_at_their_offsets(curved: Road) -> None:
    """Every shape point of every lane of the SUMO network maps to d = offset of its lane."""
    import sumolib

    net = sumolib.net.readNet(str(CURVED))
    offsets = curved.lane_offsets()
    for eid in CURVED_EDGES:
        for j, lane in enumerate(net.getEdge(eid).getLanes()):
            for x, y in lane.getShape():
                # the fitted line passes within FIT_TOLERANCE of the vertices (road.py)
                d = curved.to_road(x, y, 0.0).d
                assert d == pytest.approx(offsets[j], abs=FIT_TOLERANCE + 1e-3)


def test_curvature_in_the_arc_and_on_the_straights(curved: Road) -> None:
    # the transition from straight to arc spreads over about sqrt(24 R tol) = 25 m (road.py)
    half = math.sqrt(24.0 * RADIUS * FIT_TOLERANCE) + 10.0
    begin, end = curved.edge_starts["arc"], curved.edge_starts["exit"]
    for s in np.linspace(begin + half, end - half, 200):
        # lane 0 is the outside of the left turn: 1 / 503.75; the spline overshoots by 3 % just
        # after the transition and settles within 1 % of it 80 m into the arc
        inside = begin + 80.0 < s < end - 80.0
        rel = 0.01 if inside else 0.05
        assert curved.curvature(s) == pytest.approx(1.0 / (RADIUS + WIDTH), rel=rel)
    for s in [
        *np.linspace(0.0, begin - 4 * half, 50),
        *np.linspace(end + 4 * half, curved.length, 50),
    ]:
        assert abs(curved.curvature(s)) < 1e-4 / RADIUS  # a radius beyond 5000 km
    # continuous: no step between two samples of the 0.5 m grid larger than a smooth ramp's
    grid = np.arange(0.0, curved.length, 0.5)
    kappa = np.array([curved.curvature(s) for s in grid])
    assert np.max(np.abs(np.diff(kappa))) < 0.5 / RADIUS * 0.5 / 10.0  # a 0 -> 1/R ramp in 10 m


def test_round_trip_within_a_millimetre(curved: Road, straight: Road) -> None:
    rng = np.random.default_rng(42)
    for road in (curved, straight):
        right, left = road.boundaries()
        for _ in range(3000):
            s = rng.uniform(0.0, road.length)
            d = rng.uniform(right, left)
            x, y, heading = road.to_xy(s, d)
            pose = road.to_road(x, y, heading)
            assert (pose.s, pose.d) == pytest.approx((s, d), abs=1e-6)
            assert abs(pose.psi_rel) < 1e-9
            x2, y2, _ = road.to_xy(pose.s, pose.d)
            assert math.hypot(x2 - x, y2 - y) < 1e-3


def test_random_points_inside_the_road_round_trip(curved: Road) -> None:
    """Points drawn in x, y (not in s, d): to_xy(to_road(p)) == p."""
    rng = np.random.default_rng(3)
    right, left = curved.boundaries()
    hits = 0
    for _ in range(4000):
        x, y = rng.uniform(-950.0, 1550.0), rng.uniform(-10.0, 1300.0)
        pose = curved.to_road(x, y, 0.0)
        if not (right <= pose.d <= left and 0.0 <= pose.s <= curved.length):
            continue
        hits += 1
        x2, y2, _ = curved.to_xy(pose.s, pose.d)
        assert math.hypot(x2 - x, y2 - y) < 1e-3
    assert hits > 20


def test_hint_gives_the_same_answer(curved: Road) -> None:
    rng = np.random.default_rng(5)
    for _ in range(500):
        s, d = rng.uniform(0, curved.length), rng.uniform(-1.5, 9.0)
        x, y, h = curved.to_xy(s, d)
        free = curved.to_road(x, y, h)
        hinted = curved.to_road(x, y, h, s_hint=s + rng.uniform(-40.0, 40.0))
        assert (hinted.s, hinted.d) == pytest.approx((free.s, free.d), abs=1e-9)
    far = curved.to_road(x, y, h, s_hint=-1e6)  # a useless hint falls back to a full search
    assert (far.s, far.d) == pytest.approx((free.s, free.d), abs=1e-9)


def test_psi_rel_along_each_lane_tangent_is_zero(curved: Road) -> None:
    """A vehicle driving along a lane's polyline has psi_rel ~ 0 everywhere, also in the arc."""
    import sumolib

    net = sumolib.net.readNet(str(CURVED))
    for j in range(3):
        for eid in CURVED_EDGES:
            shape = np.array(net.getEdge(eid).getLane(j).getShape())
            for a, b in itertools.pairwise(shape):
                for f in (0.25, 0.5, 0.75):
                    p = a + f * (b - a)
                    psi = math.atan2(b[1] - a[1], b[0] - a[0])
                    # the chord's heading differs from the smooth tangent by |f - 1/2| L kappa
                    # (the 20 m chords turn by 2.3 deg), and by L kappa / 8 in the 25 m
                    # transition at the arc's ends
                    pose = curved.to_road(p[0], p[1], psi)
                    length = math.hypot(*(b - a))
                    bound = abs(f - 0.5) * length * abs(pose.curvature) * 1.1 + 0.004
                    assert abs(pose.psi_rel) < bound


def test_errors_name_the_file_and_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="'nowhere' is not in the network"):
        Road.from_net(CURVED, ["approach", "nowhere"])
    with pytest.raises(ScenarioError, match="'approach' does not follow 'arc'"):
        Road.from_net(CURVED, ["arc", "approach"])
    with pytest.raises(ScenarioError, match="no edges"):
        Road.from_net(CURVED, [])
    with pytest.raises(ScenarioError, match="does not exist"):
        Road.from_net(tmp_path / "missing.net.xml", ["a"])
    with pytest.raises(ScenarioError, match=r"route_edges: edge ':arc_begin_0' is an internal"):
        Road.from_net(CURVED, [":arc_begin_0"])
    narrow = tmp_path / "narrow.net.xml"
    text, n = re.subn(
        r'(<lane id="exit_0"[^>]*?width=")3\.750"', r'\g<1>3.000"', CURVED.read_text()
    )
    assert n == 1
    narrow.write_text(text)
    with pytest.raises(ScenarioError, match="lane widths"):
        Road.from_net(narrow, CURVED_EDGES)


def test_synthetic_polyline_circle() -> None:
    """A fine circle of radius 200 m given directly: curvature and round trip."""
    theta = np.linspace(0.0, math.pi, 721)
    pts = np.column_stack((200.0 * np.sin(theta), 200.0 - 200.0 * np.cos(theta)))
    road = Road(pts, [3.5, 3.5])
    assert road.length == pytest.approx(200.0 * math.pi, rel=1e-5)
    assert road.curvature(road.length / 2) == pytest.approx(1 / 200.0, rel=1e-4)
    x, y, h = road.to_xy(100.0, 2.0)
    r = math.hypot(x, y - 200.0)
    assert r == pytest.approx(198.0, abs=1e-3)  # d = +2 is towards the centre (left)
    assert h == pytest.approx(100.0 / 200.0, abs=1e-3)
    with pytest.raises(ValueError, match="two distinct points"):
        Road([[0.0, 0.0], [0.0, 0.0]], [3.5])
    with pytest.raises(ValueError, match="positive"):
        Road(pts, [0.0])


def test_road_bounds_23_of_the_bundled_highway():
    """The README's example: a 2.55 m truck on the rightmost lane may go 0.6 m right of it."""
    from platoon_cosim.loop import road_bounds

    root = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "cut_in_constant_speed"
    road = Road.from_net(root / "highway.net.xml", ["highway"])
    bounds = road_bounds(road, 2.55)
    assert bounds[0] == pytest.approx((-8.1, 0.6), abs=1e-6)
    assert bounds[1] == pytest.approx((-4.35, 4.35), abs=1e-6)
    assert bounds[2] == pytest.approx((-0.6, 8.1), abs=1e-6)


def test_constant_lane_count_road_lanes_are_sumo_lanes(curved: Road) -> None:
    for eid in CURVED_EDGES:
        assert [curved.road_lane(eid, j) for j in range(3)] == [0, 1, 2]
    for s in (10.0, 1500.0, 1000.05, curved.length - 1.0):  # 1000.05: in the first junction
        assert curved.lanes_at(s) == (0, 1, 2)
        assert curved.boundaries_at(s) == curved.boundaries()
        assert [curved.sumo_lane(s, j) for j in range(3)] == [
            (curved.edge_at(s), j) for j in range(3)
        ]
    assert curved.edge_at(500.0) == "approach" and curved.edge_at(1000.05) == "approach"
    assert curved.edge_at(1500.0) == "arc" and curved.edge_at(curved.length + 5.0) == "exit"
    assert curved.edge_at(-3.0) == "approach"
    assert all(curved.lane_span(j) == pytest.approx((0.0, curved.length)) for j in range(3))
    assert curved.lane_of(4.0, s=100.0) == 1


# ---------------------------------------------------------------- lane counts that change
def _netconvert(folder: Path, name: str, nodes: str, edges: str, connections: str = "") -> Path:
    """Write plain-XML sources into ``folder`` and build ``NAME.net.xml`` with the wheel's netconvert."""
    import importlib.util
    import subprocess

    spec = importlib.util.spec_from_file_location("_road_build", NETS / "build.py")
    assert spec is not None and spec.loader is not None
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    stem = folder / name
    Path(f"{stem}.nod.xml").write_text(f"<nodes>\n{nodes}\n</nodes>\n")
    Path(f"{stem}.edg.xml").write_text(f"<edges>\n{edges}\n</edges>\n")
    args = [str(build.netconvert_binary()), "-n", f"{stem}.nod.xml", "-e", f"{stem}.edg.xml"]
    if connections:
        Path(f"{stem}.con.xml").write_text(f"<connections>\n{connections}\n</connections>\n")
        args += ["-x", f"{stem}.con.xml"]
    args += ["--no-turnarounds", "--offset.disable-normalization", "--precision", "3"]
    subprocess.run([*args, "-o", f"{stem}.net.xml"], check=True, capture_output=True, text=True)
    return Path(f"{stem}.net.xml")


def _edge(eid: str, a: str, b: str, lanes: int, shape: str = "") -> str:
    """An edge of 3.75 m lanes (SUMO's default spreadType="right": its line is the left edge)."""
    attr = f' shape="{shape}"' if shape else ""
    return (
        f'<edge id="{eid}" from="{a}" to="{b}" numLanes="{lanes}" speed="36.1" width="{WIDTH}"'
        f"{attr}/>"
    )


def _node(nid: str, x: float, y: float) -> str:
    return f'<node id="{nid}" x="{x:.3f}" y="{y:.3f}"/>'


ARC_R = 600.0  # radius of the left edge of the curved on-ramp's M and B [m]
ARC_C = (600.0, ARC_R)  # its centre: M runs straight for 100 m, then turns left [m]
ARC_M, ARC_B = 0.4, 1.2  # angle at the end of M and of B [rad]


def _arc(theta0: float, theta1: float) -> str:
    """Shape points of the curve from angle ``theta0`` to ``theta1``, one a degree."""
    n = max(1, round(math.degrees(theta1 - theta0)))
    pts = []
    for k in range(n + 1):
        t = theta0 + (theta1 - theta0) * k / n
        pts.append(f"{ARC_C[0] + ARC_R * math.sin(t):.3f},{ARC_C[1] - ARC_R * math.cos(t):.3f}")
    return " ".join(pts)


@pytest.fixture(scope="module")
def nets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The small networks of these tests, built once."""
    folder = tmp_path_factory.mktemp("lane_changes")
    out = {}
    straight = "\n".join(
        [_node("n0", 0, 0), _node("n1", 500, 0), _node("n2", 800, 0), _node("n3", 1300, 0)]
    )
    onramp = [_edge("A", "n0", "n1", 3), _edge("M", "n1", "n2", 4), _edge("B", "n2", "n3", 3)]
    ramp = _node("r0", 200, -80), _edge("R", "r0", "n1", 1)
    out["onramp"] = _netconvert(
        folder, "onramp", straight + "\n" + ramp[0], "\n".join([*onramp, ramp[1]])
    )
    # the same with M's acceleration lane merging into B's lane 0 (M_0 -> B_0)
    merge = "\n".join(
        f'<connection from="M" to="B" fromLane="{a}" toLane="{b}"/>'
        for a, b in ((0, 0), (1, 0), (2, 1), (3, 2))
    )
    out["merge"] = _netconvert(
        folder, "merge", straight + "\n" + ramp[0], "\n".join([*onramp, ramp[1]]), merge
    )
    # M and B in a left-hand curve
    cx, cy = ARC_C
    curve_nodes = "\n".join(
        [
            _node("n0", 0, 0), _node("n1", 500, 0), _node("r0", 200, -80),
            _node("n2", cx + ARC_R * math.sin(ARC_M), cy - ARC_R * math.cos(ARC_M)),
            _node("n3", cx + ARC_R * math.sin(ARC_B), cy - ARC_R * math.cos(ARC_B)),
        ]
    )  # fmt: skip
    out["onramp_curved"] = _netconvert(
        folder,
        "onramp_curved",
        curve_nodes,
        "\n".join(
            [
                _edge("A", "n0", "n1", 3), ramp[1],
                _edge("M", "n1", "n2", 4, "500,0 " + _arc(0.0, ARC_M)),
                _edge("B", "n2", "n3", 3, _arc(ARC_M, ARC_B)),
            ]
        ),
    )  # fmt: skip
    # an off-ramp: D's lane 0 is the deceleration lane, the exit X leaves from it
    out["offramp"] = _netconvert(
        folder,
        "offramp",
        straight + "\n" + _node("x1", 1100, -80),
        "\n".join(
            [
                _edge("A", "n0", "n1", 3), _edge("D", "n1", "n2", 4),
                _edge("B", "n2", "n3", 3), _edge("X", "n2", "x1", 1),
            ]
        ),
    )  # fmt: skip
    # lane 2 dropped on the left (3 -> 2): B's left edge 3.75 m right of A's
    two = "\n".join([_node("n0", 0, 0), _node("n1", 500, 0), _node("n2", 1000, 0)])
    out["left_drop"] = _netconvert(
        folder,
        "left_drop",
        two,
        _edge("A", "n0", "n1", 3) + "\n" + _edge("B", "n1", "n2", 2, "500,-3.75 1000,-3.75"),
        '<connection from="A" to="B" fromLane="0" toLane="0"/>\n'
        '<connection from="A" to="B" fromLane="1" toLane="1"/>',
    )
    # lane 0 dropped on the right (4 -> 3): A_0 ends, A_1 goes on as B_0
    out["right_drop"] = _netconvert(
        folder, "right_drop", two, _edge("A", "n0", "n1", 4) + "\n" + _edge("B", "n1", "n2", 3)
    )
    return out


#: network, route, spine_lane, expected offsets, road lane of each SUMO lane per edge
LAYOUTS = {
    "onramp": (
        ("A", "M", "B"),
        0,
        [-WIDTH, 0.0, WIDTH, 2 * WIDTH],
        {"A": (1, 2, 3), "M": (0, 1, 2, 3), "B": (1, 2, 3)},
    ),
    "onramp_curved": (
        ("A", "M", "B"),
        0,
        [-WIDTH, 0.0, WIDTH, 2 * WIDTH],
        {"A": (1, 2, 3), "M": (0, 1, 2, 3), "B": (1, 2, 3)},
    ),
    "offramp": (
        ("A", "D", "B"),
        0,
        [-WIDTH, 0.0, WIDTH, 2 * WIDTH],
        {"A": (1, 2, 3), "D": (0, 1, 2, 3), "B": (1, 2, 3)},
    ),
    "left_drop": (("A", "B"), 0, [0.0, WIDTH, 2 * WIDTH], {"A": (0, 1, 2), "B": (0, 1)}),
    "right_drop": (
        ("A", "B"),
        1,
        [-WIDTH, 0.0, WIDTH, 2 * WIDTH],
        {"A": (0, 1, 2, 3), "B": (1, 2, 3)},
    ),
}


def _road(nets: dict[str, Path], name: str) -> Road:
    route, spine, _, _ = LAYOUTS[name]
    return Road.from_net(nets[name], route, spine_lane=spine)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_road_lanes_by_lateral_place(nets: dict[str, Path], name: str) -> None:
    route, _, offsets, lanes = LAYOUTS[name]
    road = _road(nets, name)
    assert road.lane_offsets() == pytest.approx(offsets, abs=1e-9)
    assert road.lane_count == len(offsets)
    assert road.lane_widths == pytest.approx([WIDTH] * len(offsets))
    assert road.reference_lane == offsets.index(0.0)
    assert list(road.edge_starts) == list(route)
    assert road.edge_starts[route[0]] == pytest.approx(0.0, abs=1e-9)
    starts = [road.edge_starts[e] for e in route]
    assert starts == sorted(starts)
    for eid, expected in lanes.items():
        assert tuple(road.road_lane(eid, j) for j in range(len(expected))) == expected
    # the spine keeps its road lane across the edges (A_0, M_1, B_0 on the on-ramp)
    assert all(road.reference_lane in expected for expected in lanes.values())
    ends = [*starts[1:], road.length]
    for eid, start, end in zip(route, starts, ends, strict=True):
        for s in (start + 1.0, 0.5 * (start + end), end - 5.0):  # inside the edge
            assert road.edge_at(s) == eid
            assert road.lanes_at(s) == lanes[eid]
            lo, hi = lanes[eid][0], lanes[eid][-1]
            assert road.boundaries_at(s) == pytest.approx(
                (offsets[lo] - WIDTH / 2, offsets[hi] + WIDTH / 2), abs=1e-9
            )
            for r in range(road.lane_count):
                expected = (eid, lanes[eid].index(r)) if r in lanes[eid] else None
                assert road.sumo_lane(s, r) == expected
    assert road.boundaries() == pytest.approx((offsets[0] - WIDTH / 2, offsets[-1] + WIDTH / 2))


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_every_lane_centreline_lies_at_its_road_lanes_offset(
    nets: dict[str, Path], name: str
) -> None:
    """Every SUMO lane of every route edge, sampled every 2 m, projects to d = its lane's offset."""
    import sumolib

    route, _, _, _ = LAYOUTS[name]
    road = _road(nets, name)
    offsets = road.lane_offsets()
    net = sumolib.net.readNet(str(nets[name]))
    hint = 0.0
    for eid in route:
        for lane in net.getEdge(eid).getLanes():
            r = road.road_lane(eid, lane.getIndex())
            shape = np.array(lane.getShape())
            for a, b in itertools.pairwise(shape):
                n = max(1, math.ceil(math.hypot(*(b - a)) / 2.0))
                for f in np.linspace(0.0, 1.0, n + 1):
                    x, y = a + f * (b - a)
                    pose = road.to_road(x, y, 0.0, s_hint=hint)
                    # the fit's tolerance at the vertices, the chord's sagitta between them
                    sag = math.hypot(*(b - a)) ** 2 / 8.0 * abs(road.curvature(pose.s)) * 1.1
                    tol = FIT_TOLERANCE + sag + 1e-3
                    assert pose.d == pytest.approx(offsets[r], abs=tol), (lane.getID(), x, y)
                    # a point on the edge's first or last line may fall 1e-7 m beyond it
                    start, end = road.edge_span(eid)
                    assert road.lane_of(pose.d, s=min(max(pose.s, start + 1e-3), end)) == r
                    hint = pose.s
                    # and the round trip, in the curve too
                    x2, y2, _ = road.to_xy(pose.s, pose.d)
                    assert math.hypot(x2 - x, y2 - y) < 1e-3
            # away from the lane's ends, s is on its edge and the lane is found there
            mid = shape[len(shape) // 2 - 1] + 0.5 * (
                shape[len(shape) // 2] - shape[len(shape) // 2 - 1]
            )
            s = road.to_road(mid[0], mid[1], 0.0).s
            assert road.sumo_lane(s, r) == (eid, lane.getIndex())


def test_a_change_of_lane_count_is_no_longer_refused(nets: dict[str, Path]) -> None:
    """The old ``from_net`` refused these routes: "edge 'M' has 4 lanes, 'A' has 3: the route
    must keep its lane count"."""
    for name in ("onramp", "offramp", "left_drop"):
        route = LAYOUTS[name][0]
        road = Road.from_net(nets[name], route)  # no ScenarioError
        counts = {len(road.lanes_at(road.edge_starts[e] + 1.0)) for e in route}
        assert len(counts) == 2


def test_onramp_acceleration_lane(nets: dict[str, Path]) -> None:
    for name in ("onramp", "onramp_curved"):
        road = _road(nets, name)
        assert road.lane_count == 4
        m, b = road.edge_starts["M"], road.edge_starts["B"]
        start, end = road.lane_span(0)  # the acceleration lane: M only
        assert start == m
        assert b - 10.0 < end < b  # M's end, before the junction into B
        for j in (1, 2, 3):
            assert road.lane_span(j) == pytest.approx((0.0, road.length))
        # in the junction from M into B the lanes of M count
        assert road.lanes_at(0.5 * (end + b)) == (0, 1, 2, 3)
        assert road.sumo_lane(0.5 * (end + b), 0) == ("M", 0)
        assert road.sumo_lane(b + 1.0, 0) is None
        # lane_of: nearest lane, among those that exist at s if s is given
        assert road.lane_of(-3.0) == 0
        assert road.lane_of(-3.0, s=0.5 * (m + b)) == 0
        assert road.lane_of(-3.0, s=b + 50.0) == 1
        assert road.lane_of(-3.0, s=10.0) == 1
    # the spine (M_1, B_0) runs 1.5 lanes outside the curve's left edge; the 1 deg polygon makes
    # the 25 m moving average ripple, its mean over the arc does not
    curved = _road(nets, "onramp_curved")
    arc = np.linspace(curved.edge_starts["M"] + 170.0, curved.length - 20.0, 2000)
    kappa = np.mean([curved.curvature(s) for s in arc])
    assert kappa == pytest.approx(1.0 / (ARC_R + 1.5 * WIDTH), rel=0.01)


def test_offramp_spine_takes_the_continuous_connection(nets: dict[str, Path]) -> None:
    """A_0 connects to D_0 (deceleration lane, 3.75 m to the right) and to D_1: D_1 is followed."""
    import sumolib

    net = sumolib.net.readNet(str(nets["offramp"]))
    targets = {c.getToLane().getID() for c in net.getEdge("A").getLane(0).getOutgoing()}
    assert targets == {"D_0", "D_1"}  # two connections: the rule matters here
    road = _road(nets, "offramp")
    assert road.road_lane("A", 0) == road.road_lane("D", 1) == road.road_lane("B", 0) == 1
    assert road.road_lane("D", 0) == 0
    d, b = road.edge_starts["D"], road.edge_starts["B"]
    assert road.lane_span(0)[0] == d and road.lane_span(0)[1] < b
    assert road.boundaries_at(d + 100.0) == pytest.approx((-1.5 * WIDTH, 2.5 * WIDTH))
    assert road.boundaries_at(b + 100.0) == pytest.approx((-0.5 * WIDTH, 2.5 * WIDTH))
    assert road.to_xy(d + 100.0, 0.0)[1] == pytest.approx(-2.5 * WIDTH, abs=5e-3)  # on D_1


def test_lane_dropped_on_the_left(nets: dict[str, Path]) -> None:
    road = _road(nets, "left_drop")
    b = road.edge_starts["B"]
    assert road.lane_span(2) == pytest.approx((0.0, b - 8.0), abs=0.01)  # A's end: 8 m junction
    assert road.boundaries_at(b + 10.0) == pytest.approx((-WIDTH / 2, 1.5 * WIDTH))
    assert road.boundaries() == pytest.approx((-WIDTH / 2, 2.5 * WIDTH))
    assert road.sumo_lane(b + 10.0, 2) is None
    assert road.lane_of(8.0) == 2 and road.lane_of(8.0, s=b + 10.0) == 1


def test_lane_dropped_on_the_right_with_a_through_spine(nets: dict[str, Path]) -> None:
    """4 -> 3 with A_0 ending: spine_lane=1 follows A_1 -> B_0; spine_lane=0 is refused."""
    road = _road(nets, "right_drop")
    assert road.lane_span(0) == pytest.approx((0.0, road.edge_starts["B"] - 8.0), abs=0.01)
    assert road.sumo_lane(10.0, 0) == ("A", 0) and road.sumo_lane(600.0, 0) is None
    assert road.sumo_lane(600.0, 1) == ("B", 0)
    with pytest.raises(
        ScenarioError,
        match=r"spine lane 'A_0' \(edge 'A'\) does not continue into edge 'B': it ends",
    ):
        Road.from_net(nets["right_drop"], ["A", "B"])


def test_spine_errors(nets: dict[str, Path]) -> None:
    onramp = nets["onramp"]
    # the acceleration lane as the spine: it ends after M
    with pytest.raises(
        ScenarioError,
        match=r"onramp\.net\.xml: spine_lane: the spine lane 'M_0' \(edge 'M'\) does not continue into edge 'B': it ends",
    ) as e:
        Road.from_net(onramp, ["M", "B"])
    assert "through lane" in str(e.value)
    with pytest.raises(ScenarioError, match=r"'M_0'.*it ends"):
        Road.from_net(onramp, ["R", "M", "B"])  # the ramp leads onto the acceleration lane
    assert Road.from_net(onramp, ["R", "M"]).lane_offsets() == pytest.approx(
        [0.0, 3.75, 7.5, 11.25]
    )
    # a connection that is not laterally continuous: M_0 merges into B_0
    with pytest.raises(
        ScenarioError, match=r"'M_0'.*connections lead to 'B_0', beside it \(it merges\)"
    ):
        Road.from_net(nets["merge"], ["M", "B"])
    assert Road.from_net(nets["merge"], ["A", "M", "B"]).road_lane("B", 0) == 1
    with pytest.raises(
        ScenarioError, match=r"spine_lane: 3 is not a lane of the first edge 'A' \(lanes 0\.\.2\)"
    ):
        Road.from_net(onramp, ["A", "M", "B"], spine_lane=3)
    with pytest.raises(ScenarioError, match="spine_lane: -1 is not a lane"):
        Road.from_net(onramp, ["A", "M", "B"], spine_lane=-1)
    # another spine of the same road: the same places, numbered the same, shifted in d
    road = Road.from_net(onramp, ["A", "M", "B"], spine_lane=2)
    assert road.reference_lane == 3
    assert road.lane_offsets() == pytest.approx([-3 * WIDTH, -2 * WIDTH, -WIDTH, 0.0])
    assert road.road_lane("M", 0) == 0 and road.road_lane("B", 2) == 3


def test_lane_queries_reject_what_is_not_there(nets: dict[str, Path]) -> None:
    road = _road(nets, "onramp")
    with pytest.raises(ValueError, match=r"edge 'R' is not on the route \['A', 'M', 'B'\]"):
        road.road_lane("R", 0)
    with pytest.raises(ValueError, match=r"edge 'A' has lanes 0\.\.2, there is no lane 3"):
        road.road_lane("A", 3)
    with pytest.raises(ValueError, match="there is no lane -1"):
        road.road_lane("A", -1)
    with pytest.raises(ValueError, match=r"road lane 4 does not exist: the road has lanes 0\.\.3"):
        road.sumo_lane(100.0, 4)
    with pytest.raises(ValueError, match="road lane -1 does not exist"):
        road.lane_span(-1)
    synthetic = Road([[0.0, 0.0], [100.0, 0.0]], [3.5, 3.5, 3.5], reference_lane=1)
    assert synthetic.lane_offsets() == pytest.approx([-3.5, 0.0, 3.5])
    assert synthetic.lanes_at(50.0) == (0, 1, 2)
    assert synthetic.boundaries_at(50.0) == synthetic.boundaries() == pytest.approx((-5.25, 5.25))
    assert synthetic.lane_span(2) == (0.0, 100.0)
    for call in (
        lambda: synthetic.sumo_lane(1.0, 0),
        lambda: synthetic.edge_at(1.0),
        lambda: synthetic.road_lane("e", 0),
    ):
        with pytest.raises(ValueError, match="not built from a SUMO network"):
            call()
    with pytest.raises(ValueError, match="reference_lane"):
        Road([[0.0, 0.0], [100.0, 0.0]], [3.5], reference_lane=1)


def test_speed_limit_is_the_networks_lane_speed(curved: Road) -> None:
    """SUMO's lane speed, over the ground (SUMO's own length of an outer lane is short)."""
    assert curved.speed_limit(10.0) == pytest.approx(36.1)
    assert curved.speed_limit(10.0, 2) == pytest.approx(36.1)
    arc = curved.edge_starts["arc"] + 100.0
    assert curved.speed_limit(arc, 0) == pytest.approx(36.1 * curved.speed_scale("arc", 0))
    assert curved.speed_limit(arc, 2) == pytest.approx(36.1 * curved.speed_scale("arc", 2))
    assert curved.speed_limit(arc) == curved.speed_limit(arc, 2)  # the lowest over the ground
    assert Road([[0.0, 0.0], [100.0, 0.0]], [3.5]).speed_limit(50.0) == math.inf


# ---------------------------------------------------------------- roads as users draw them
#: Arcs drawn as netconvert and OpenStreetMap imports draw them: a vertex every 10-30 m.
COARSE = [(r, h) for r in (500.0, 1000.0, 1500.0) for h in (10.0, 20.0, 30.0)]


@pytest.fixture(scope="module")
def coarse_arcs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[float, float], Path]:
    """A 400 m straight, a 60 deg left arc of radius R drawn every h metres, a 400 m straight."""
    folder = tmp_path_factory.mktemp("coarse_arcs")
    out = {}
    for radius, spacing in COARSE:
        theta = math.radians(60.0)
        n = max(1, round(theta * radius / spacing))
        arc = [(400.0 + radius * math.sin(theta * k / n), radius * (1.0 - math.cos(theta * k / n)))
               for k in range(n + 1)]  # fmt: skip
        end = (arc[-1][0] + 400.0 * math.cos(theta), arc[-1][1] + 400.0 * math.sin(theta))
        nodes = "\n".join([_node("n0", 0, 0), _node("n1", *arc[0]), _node("n2", *arc[-1]),
                           _node("n3", *end)])  # fmt: skip
        shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in arc)
        edges = "\n".join([_edge("A", "n0", "n1", 3), _edge("C", "n1", "n2", 3, shape),
                           _edge("B", "n2", "n3", 3)])  # fmt: skip
        out[radius, spacing] = _netconvert(folder, f"arc{radius:g}_{spacing:g}", nodes, edges)
    return out


def _sumo_lanes(path: Path, edges: tuple[str, ...]) -> list[tuple[str, np.ndarray]]:
    import sumolib

    net = sumolib.net.readNet(str(path))
    return [(lane.getID(), np.array(lane.getShape())[:, :2])
            for eid in edges for lane in net.getEdge(eid).getLanes()]  # fmt: skip


@pytest.mark.parametrize(("radius", "spacing"), COARSE)
def test_a_coarse_arc_reads_its_own_curvature(
    coarse_arcs: dict[tuple[float, float], Path], radius: float, spacing: float
) -> None:
    """The curvature read is the arc's (within 10 %, as issue #19 asks; 4 % measured), not the
    drawing's: the polyline's spikes at the vertices are gone, and it is continuous."""
    road = Road.from_net(coarse_arcs[radius, spacing], ["A", "C", "B"])
    # the edges' line is the carriageway's left edge (spreadType right): the spine, lane 0,
    # runs 2.5 lane widths right of it, on the outside of the left turn
    r0 = radius + 2.5 * WIDTH
    begin, end = road.edge_span("C")
    inside = np.arange(begin + 60.0, end - 60.0, 0.5)
    kappa = np.array([road.curvature(s) for s in inside])
    assert np.max(np.abs(kappa * r0 - 1.0)) < 0.05
    # the straights, 150 m away from the arc, are straight (a radius above 100 km)
    for s in (*np.arange(0.0, begin - 150.0, 5.0), *np.arange(end + 150.0, road.length, 5.0)):
        assert abs(road.curvature(s)) < 1e-5
    grid = np.arange(0.0, road.length, 0.5)
    steps = np.abs(np.diff([road.curvature(s) for s in grid]))
    assert steps.max() < 0.5 / r0 / 20.0  # no step: 0 -> 1/R over at least 20 m


@pytest.mark.parametrize(("radius", "spacing"), COARSE)
def test_a_coarse_arc_keeps_to_sumos_lanes(
    coarse_arcs: dict[tuple[float, float], Path], radius: float, spacing: float
) -> None:
    """Every lane passes within a few cm of SUMO's vertices and within the chord's sagitta
    ``L^2 / 8R`` between them, so that the poses pushed to SUMO stay on SUMO's lanes."""
    edges = ("A", "C", "B")
    road = Road.from_net(coarse_arcs[radius, spacing], edges)
    offsets = road.lane_offsets()
    hint = 0.0
    for lane_id, shape in _sumo_lanes(coarse_arcs[radius, spacing], edges):
        d_lane = offsets[int(lane_id.rsplit("_", 1)[1])]
        for a, b in itertools.pairwise(shape):
            length = math.hypot(*(b - a))
            pose = road.to_road(*a, 0.0, s_hint=hint)
            hint = pose.s
            assert abs(pose.d - d_lane) < FIT_TOLERANCE + 1e-3, (lane_id, a)
            sagitta = length**2 / (8.0 * (radius - 2.0 * WIDTH))  # the tightest lane's radius
            for f in (0.25, 0.5, 0.75):
                mid = road.to_road(*(a + f * (b - a)), 0.0, s_hint=hint)
                assert abs(mid.d - d_lane) < FIT_TOLERANCE + sagitta, (lane_id, a, f)


def test_kinks_on_a_straight_are_smoothed_out(tmp_path: Path) -> None:
    """A straight drawn with kinks of +-0.3 deg every 50 m (an OSM way): no curve is read
    into it. The polyline's own heading jumps by 0.005 rad at every vertex; a 25 m average of it
    (the curvature of before) read 2.1e-4 1/m."""
    pts, heading = [(0.0, 0.0)], 0.0
    for k in range(40):
        heading += math.radians(0.3) * (1 if k % 2 else -1)
        x, y = pts[-1]
        pts.append((x + 50.0 * math.cos(heading), y + 50.0 * math.sin(heading)))
    nodes = _node("n0", *pts[0]) + "\n" + _node("n1", *pts[-1])
    shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)
    road = Road.from_net(
        _netconvert(tmp_path, "kinks", nodes, _edge("A", "n0", "n1", 3, shape)), ["A"]
    )
    kappa = np.array([road.curvature(s) for s in np.arange(0.0, road.length, 1.0)])
    assert np.max(np.abs(kappa)) < 1e-4  # a radius above 10 km
    assert (
        max(abs(road.to_road(x, y, 0.0).d - 2.5 * WIDTH) for x, y in pts[1:-1])
        < FIT_TOLERANCE + 1e-3
    )


def test_the_curvature_is_continuous_across_a_lane_count_change(nets: dict[str, Path]) -> None:
    """The curved on-ramp: an acceleration lane ends in the middle of an arc drawn every 10.5 m;
    the spine goes on through the junction and its curvature does not jump there."""
    road = _road(nets, "onramp_curved")
    m_end = road.edge_span("M")[1]
    r_spine = ARC_R + 1.5 * WIDTH  # the spine, A_0 -> M_1 -> B_0, at 1.5 lane widths from the line
    around = np.arange(m_end - 40.0, m_end + 40.0, 0.5)
    kappa = np.array([road.curvature(s) for s in around])
    assert np.max(np.abs(kappa * r_spine - 1.0)) < 0.1


def test_the_fit_is_cached_per_network(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path / "cache"))
    first = Road.from_net(CURVED, CURVED_EDGES)
    (entry,) = (tmp_path / "cache" / "road").glob("*.npz")
    again = Road.from_net(CURVED, CURVED_EDGES)  # from the cache: the same curve
    assert again.length == first.length
    assert again.curvature(1500.0) == first.curvature(1500.0)
    entry.write_bytes(b"damaged")  # a damaged entry is fitted anew and rewritten
    refit = Road.from_net(CURVED, CURVED_EDGES)
    assert refit.length == pytest.approx(first.length, abs=1e-9)
    assert entry.stat().st_size > 100
    Road.from_net(CURVED, CURVED_EDGES, fit_tolerance=0.02)  # another tolerance: another entry
    assert len(list((tmp_path / "cache" / "road").glob("*.npz"))) == 2


def test_speed_scale_is_the_lanes_drawn_over_sumos_length(curved: Road) -> None:
    """SUMO gives every lane of the arc the centre line's length: lane 0, outside of the left
    turn, covers 503.75 / 500 times the ground its speed says (the cause of a steady 0.4 m
    spacing error behind a SUMO-driven leader on the curve, README)."""
    assert curved.speed_scale("arc", 0) == pytest.approx((RADIUS + WIDTH) / RADIUS, rel=2e-4)
    assert curved.speed_scale("arc", 1) == pytest.approx(1.0, abs=2e-4)
    assert curved.speed_scale("arc", 2) == pytest.approx((RADIUS - WIDTH) / RADIUS, rel=2e-4)
    assert curved.speed_scale("approach", 0) == pytest.approx(1.0, abs=1e-6)
    assert curved.speed_scale(":arc_begin_0", 0) == 1.0  # not a route edge
    assert curved.speed_scale("arc", 7) == 1.0


def test_s_at_a_lane_position_is_the_projected_place(curved: Road) -> None:
    """:meth:`Road.s_at` (the time-space samples): SUMO's lane position on any lane of a route
    edge, the arc's outer and inner lanes included, lands where projecting the lane's point
    does, within 0.25 m (a pixel of a time-space diagram is metres; measured: 0.14 m, where
    the lanes' ends are cut at the junctions); a junction's internal lane is not on the road."""
    import sumolib

    net = sumolib.net.readNet(str(CURVED))
    worst = 0.0
    for eid in CURVED_EDGES:
        edge = net.getEdge(eid)
        for lane in edge.getLanes():
            scale = curved.speed_scale(eid, lane.getIndex())
            for share in (0.05, 0.5, 0.95):
                pos = share * lane.getLength()
                x, y = sumolib.geomhelper.positionAtShapeOffset(lane.getShape(), pos * scale)
                s = curved.s_at(eid, pos)
                assert s is not None
                worst = max(worst, abs(s - curved.to_road(x, y, 0.0).s))
    assert worst < 0.25, worst  # [m]
    assert curved.s_at(":arc_begin_0", 1.0) is None and curved.s_at("elsewhere", 1.0) is None
