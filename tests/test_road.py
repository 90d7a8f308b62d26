"""``platoon_cosim.road``: road coordinates from the bundled SUMO networks (sumolib only)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from platoon_cosim.errors import ScenarioError
from platoon_cosim.road import CURVATURE_WINDOW, Road, RoadPose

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
    assert curved.edge_starts["approach"] == 0.0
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
                assert curved.to_road(x, y, 0.0).d == pytest.approx(offsets[j], abs=0.02)


def test_curvature_in_the_arc_and_on_the_straights(curved: Road) -> None:
    half = CURVATURE_WINDOW
    for s in np.linspace(ARC[0] + half, curved.edge_starts["exit"] - half, 200):
        # lane 0 is the outside of the left turn: 1 / 503.75, within 5 % of 1 / 500
        assert curved.curvature(s) == pytest.approx(1.0 / (RADIUS + WIDTH), rel=0.01)
        assert curved.curvature(s) == pytest.approx(1.0 / RADIUS, rel=0.05)
    for s in [*np.linspace(0.0, ARC[0] - half, 50), *np.linspace(2540.0, curved.length, 50)]:
        assert abs(curved.curvature(s)) < 1e-6
    # the transition is a ramp over the window's length, monotonic up to the polygon's ripple
    ramp = [curved.curvature(s) for s in np.linspace(ARC[0] - half, ARC[0] + half, 60)]
    ripple = 0.01 / RADIUS
    assert all(b >= a - ripple for a, b in itertools.pairwise(ramp))
    assert ramp[0] == 0.0 and ramp[-1] == pytest.approx(1.0 / (RADIUS + WIDTH), rel=0.01)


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
                    # the polyline's own heading differs from the smooth tangent by at most half
                    # of its 0.5 deg step
                    assert abs(curved.to_road(p[0], p[1], psi).psi_rel) < math.radians(0.3)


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
    narrow.write_text(
        CURVED.read_text().replace(
            'id="exit_0" index="0" disallow="pedestrian bicycle" '
            'speed="36.100" length="1999.850" width="3.750"',
            'id="exit_0" index="0" disallow="pedestrian bicycle" '
            'speed="36.100" length="1999.850" width="3.000"',
        )
    )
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
