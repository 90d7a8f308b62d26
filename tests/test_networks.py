"""The bundled networks of ``sumo_scenarios/_networks``: ramp_highway's layout, the detector file,
and a rebuild that gives the committed networks (sumolib and the wheel's netconvert; no SUMO
run)."""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

sumolib = pytest.importorskip("sumolib")

NETS = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "_networks"
RAMP = NETS / "ramp_highway.net.xml"
WIDTH = 3.75

#: Lanes per edge of ramp_highway.
RAMP_LANES = {
    "main_in": 3,
    "onramp": 1,
    "merge": 4,
    "main_mid": 3,
    "diverge": 4,
    "offramp": 1,
    "main_out": 3,
}
#: Every lane-to-lane connection of ramp_highway: (from edge, from lane, to edge, to lane).
RAMP_CONNECTIONS = {
    *(("main_in", i, "merge", i + 1) for i in range(3)),
    ("onramp", 0, "merge", 0),
    *(("merge", i + 1, "main_mid", i) for i in range(3)),  # merge_0 ends: no connection
    *(("main_mid", i, "diverge", i + 1) for i in range(3)),  # diverge_0 has no predecessor
    ("diverge", 0, "offramp", 0),
    *(("diverge", i + 1, "main_out", i) for i in range(3)),
}
#: The through lanes 0..2 along the main road: SUMO's lane index on each edge.
THROUGH = {"main_in": 0, "merge": 1, "main_mid": 0, "diverge": 1, "main_out": 0}


def _load_build() -> ModuleType:
    spec = importlib.util.spec_from_file_location("networks_build", NETS / "build.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def ramp() -> sumolib.net.Net:
    return sumolib.net.readNet(str(RAMP), withInternal=True)


def _connections(net: sumolib.net.Net) -> set[tuple[str, int, str, int]]:
    out = set()
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            for c in lane.getOutgoing():
                out.add(
                    (edge.getID(), lane.getIndex(), c.getTo().getID(), c.getToLane().getIndex())
                )
    return out


def test_ramp_lanes_widths_and_speeds(ramp: sumolib.net.Net) -> None:
    edges = {e.getID(): e for e in ramp.getEdges(withInternal=False)}
    assert {k: e.getLaneNumber() for k, e in edges.items()} == RAMP_LANES
    for edge in edges.values():
        for lane in edge.getLanes():
            assert lane.getWidth() == pytest.approx(WIDTH)
            assert lane.getSpeed() == pytest.approx(36.1)
            assert not lane.allows("pedestrian") and not lane.allows("bicycle")
            assert lane.allows("passenger") and lane.allows("truck")


def test_ramp_connections_are_a_motorways(ramp: sumolib.net.Net) -> None:
    assert _connections(ramp) == RAMP_CONNECTIONS
    # the acceleration lane ends at the merge, the deceleration lane only leads to the off-ramp
    assert ramp.getLane("merge_0").getOutgoing() == []
    assert all(
        c.getToLane().getID() != "diverge_0" for c in ramp.getLane("main_mid_0").getOutgoing()
    )


def test_through_lanes_run_straight_across_the_junctions(ramp: sumolib.net.Net) -> None:
    """Where a through lane (or a ramp) continues, its shape goes on without a lateral step."""
    for frm, a, to, b in RAMP_CONNECTIONS:
        lane = ramp.getLane(f"{frm}_{a}")
        (c,) = [c for c in lane.getOutgoing() if c.getToLane().getID() == f"{to}_{b}"]
        p0, p1 = lane.getShape()[-2:]
        q = ramp.getLane(f"{to}_{b}").getShape()[0]
        ux, uy = p1[0] - p0[0], p1[1] - p0[1]
        norm = math.hypot(ux, uy)
        lateral = ((q[0] - p1[0]) * uy - (q[1] - p1[1]) * ux) / norm
        assert abs(lateral) < 0.02, (frm, a, to, b, lateral)
        if c.getViaLaneID():
            via = ramp.getLane(c.getViaLaneID())
            chord = math.dist(via.getShape()[0], via.getShape()[-1])
            assert via.getLength() == pytest.approx(chord, abs=0.05)  # straight


def test_ramp_lengths_and_positions(ramp: sumolib.net.Net) -> None:
    length = {e: ramp.getEdge(e).getLength() for e in RAMP_LANES}
    internal = {
        frm: ramp.getLane(
            next(
                c.getViaLaneID()
                for c in ramp.getLane(f"{frm}_{THROUGH[frm]}").getOutgoing()
                if c.getTo().getID() == to
            )
        ).getLength()
        for frm, to in zip(list(THROUGH), list(THROUGH)[1:], strict=False)
    }
    s = 0.0
    starts = {}
    for edge in THROUGH:
        starts[edge] = s
        s += length[edge] + internal.get(edge, 0.0)
    assert s == pytest.approx(5500.0, abs=0.5)  # along the centre of the carriageway
    assert starts["merge"] == pytest.approx(800.0, abs=2.0)
    assert starts["diverge"] == pytest.approx(3700.0, abs=5.0)
    assert 280.0 < length["merge"] < 320.0  # acceleration lane ~300 m
    assert 230.0 < length["diverge"] < 270.0  # deceleration lane ~250 m
    assert starts["diverge"] - (starts["merge"] + length["merge"]) >= 1500.0
    assert length["offramp"] >= 300.0
    assert length["main_out"] >= 1000.0


def test_ramp_arc_is_gentle(ramp: sumolib.net.Net) -> None:
    """The main road's centre (lane 1 of main_mid) has an arc of radius 1500 m."""
    shape = ramp.getLane("main_mid_1").getShape()[::8]  # 20 m apart: mm rounding is noise
    radii = []
    for a, b, c in zip(shape, shape[1:], shape[2:], strict=False):
        cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(cross) > 1e-6:
            radii.append(math.dist(a, b) * math.dist(b, c) * math.dist(a, c) / (2 * abs(cross)))
    assert radii and min(radii) >= 1000.0
    assert sorted(radii)[len(radii) // 2] == pytest.approx(1500.0, rel=0.02)


_DECIMAL = re.compile(r"-?\d+\.\d+")


@pytest.mark.parametrize("name", ["ramp_highway", "corridor"])
def test_ramp_sources_match_the_generator(name: str) -> None:
    """The committed sources are the generator's text; its coordinates, printed to 1 mm from
    this machine's libm (sin, cos), within 2 mm (a rounding the other way)."""
    build = _load_build()
    sources = build.ramp_sources() if name == "ramp_highway" else build.corridor_sources()
    for kind, text in zip(("nod", "edg", "con"), sources, strict=True):
        committed = (NETS / f"{name}.{kind}.xml").read_text()
        assert _DECIMAL.sub("#", committed) == _DECIMAL.sub("#", text), kind
        ours = np.array([float(v) for v in _DECIMAL.findall(text)])
        theirs = np.array([float(v) for v in _DECIMAL.findall(committed)])
        np.testing.assert_allclose(ours, theirs, rtol=0.0, atol=GEOMETRY_TOLERANCE, err_msg=kind)


#: netconvert writes coordinates and lengths to 1 mm (``--precision 3``): a last-bit difference
#: in its geometry (another CPU, libm or netconvert build) moves a rounding by 1 mm.
GEOMETRY_TOLERANCE = 2e-3  # m
SPEED_TOLERANCE = 1e-3  # m/s


def _numbers(text: str) -> list[float]:
    """The coordinates of a shape (``"x,y x,y ..."``) or the numbers of a boundary, flat."""
    return [float(v) for point in text.split() for v in point.split(",")]


def network(path: Path) -> dict[str, dict[str, dict[str, str]]]:
    """What a SUMO network says about the road, keyed by kind and id; its header left out.

    Edges (internal ones too), lanes, junctions, their right-of-way requests and connections,
    with the attributes that place and govern them (not netconvert's version, its options
    comment or the file format's version).
    """
    root = ET.parse(path).getroot()  # XML comments (the header) are dropped
    kinds: dict[str, dict[str, dict[str, str]]] = {
        k: {} for k in ("location", "edge", "lane", "junction", "request", "connection")
    }
    location = root.find("location")
    assert location is not None, path
    kinds["location"][""] = {k: location.get(k, "") for k in ("netOffset", "convBoundary")}
    for edge in root.iter("edge"):
        keys = ("from", "to", "function", "priority")
        kinds["edge"][edge.get("id", "")] = {k: edge.get(k, "") for k in keys}
        for lane in edge.iter("lane"):
            keys = ("index", "speed", "length", "width", "shape", "acceleration", "endOffset",
                    "changeLeft", "changeRight")  # fmt: skip
            attrs = {k: lane.get(k, "") for k in keys}
            for k in ("allow", "disallow"):  # vehicle classes, in any order
                attrs[k] = " ".join(sorted(lane.get(k, "").split()))
            kinds["lane"][lane.get("id", "")] = attrs
    for junction in root.iter("junction"):
        keys = ("type", "x", "y", "incLanes", "intLanes", "shape")
        jid = junction.get("id", "")
        kinds["junction"][jid] = {k: junction.get(k, "") for k in keys}
        for request in junction.iter("request"):
            keys = ("response", "foes", "cont")
            kinds["request"][f"{jid}/{request.get('index')}"] = {
                k: request.get(k, "") for k in keys
            }
    for c in root.iter("connection"):
        key = "/".join(c.get(k, "") for k in ("from", "fromLane", "to", "toLane"))
        kinds["connection"][key] = {k: c.get(k, "") for k in ("via", "dir", "state")}
    return kinds


#: Attributes compared as numbers (coordinates, lengths, speeds), with their tolerance.
NUMERIC = {
    "x": GEOMETRY_TOLERANCE, "y": GEOMETRY_TOLERANCE, "shape": GEOMETRY_TOLERANCE,
    "length": GEOMETRY_TOLERANCE, "width": GEOMETRY_TOLERANCE,
    "netOffset": GEOMETRY_TOLERANCE, "convBoundary": GEOMETRY_TOLERANCE,
    "speed": SPEED_TOLERANCE,
}  # fmt: skip


def network_differences(new: Path, old: Path) -> list[str]:
    """What differs between two networks beyond the tolerances, a line per difference."""
    a, b = network(new), network(old)
    out = []
    for kind in b:
        if set(a[kind]) != set(b[kind]):
            gone, added = sorted(set(b[kind]) - set(a[kind])), sorted(set(a[kind]) - set(b[kind]))
            out.append(f"{kind}: missing {gone}, added {added}")
            continue
        for key, attrs in b[kind].items():
            for name, value in attrs.items():
                got = a[kind][key][name]
                if name in NUMERIC and got and value:
                    x, y = _numbers(got), _numbers(value)
                    if len(x) != len(y):
                        out.append(f"{kind} {key} {name}: {len(x)} numbers, stored {len(y)}")
                        continue
                    gap = max(abs(p - q) for p, q in zip(x, y, strict=True))
                    if gap > NUMERIC[name]:
                        out.append(f"{kind} {key} {name}: {gap:.4g} from the stored one")
                elif got != value:
                    out.append(f"{kind} {key} {name}: {got!r}, stored {value!r}")
    return out


def test_rebuild_gives_the_committed_networks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """build.py's output equals the committed network in what the road is, to 2 mm and 1 mm/s;
    netconvert's header (its version) and the file format's version are not compared."""
    pytest.importorskip("sumo")  # the eclipse-sumo wheel (netconvert)
    build = _load_build()
    monkeypatch.setattr(build, "HERE", tmp_path)
    for name in ("ramp_highway", "straight_highway", "curved_highway", "corridor"):
        for src in NETS.glob(f"{name}.???.xml"):
            if not src.name.endswith(".net.xml"):
                shutil.copyfile(src, tmp_path / src.name)
        built = build.build(name)
        problems = network_differences(built, NETS / f"{name}.net.xml")
        assert not problems, (name, problems[:20])


def test_the_network_comparison_sees_what_matters(tmp_path: Path) -> None:
    """Another version in the header is nothing, nor is a coordinate rounded the other way; a
    point moved by 1 cm, a lane 1 cm narrower, another speed limit, a lost acceleration lane or
    a lost connection is a difference."""
    text = RAMP.read_text()
    assert not network_differences(RAMP, RAMP)

    def variant(name: str, pattern: str, replacement: str) -> Path:
        changed = re.sub(pattern, replacement, text, count=1)
        assert changed != text, name
        path = tmp_path / f"{name}.net.xml"
        path.write_text(changed)
        return path

    header = variant("header", r"netconvert \S+ ", "netconvert 9.99.0 ")
    header.write_text(header.read_text().replace('<net version="', '<net version="9.', 1))
    assert not network_differences(header, RAMP)
    first_point = r'(id="main_in_0"[^>]* shape=")0\.000,-3\.750 '
    assert not network_differences(variant("rounded", first_point, r"\g<1>0.001,-3.751 "), RAMP)
    changes = {
        "moved": (first_point, r"\g<1>0.000,-3.740 "),
        "narrower": (r'(id="merge_0"[^>]* width=")3\.750"', r'\g<1>3.740"'),
        "speed": (r'(id="onramp_0"[^>]* speed=")36\.100"', r'\g<1>33.330"'),
        "no acceleration lane": (r'(id="merge_0"[^>]*) acceleration="1"', r"\g<1>"),
        "connection": (r'\s*<connection from="onramp" [^>]*/>', ""),
    }
    for name, (pattern, replacement) in changes.items():
        problems = network_differences(variant(name, pattern, replacement), RAMP)
        assert len(problems) == 1, (name, problems)


def test_detector_file_points_at_lane_0_and_writes_nothing() -> None:
    root = ET.parse(NETS / "straight_highway_detectors.add.xml").getroot()
    (loop,) = root.findall("inductionLoop")
    assert loop.get("id") == "det_cut_in"
    assert loop.get("lane") == "highway_0"
    assert float(loop.get("pos", "nan")) == 1200.0
    assert loop.get("file") == "NUL"  # SUMO's null device (the attribute is mandatory)
    net = sumolib.net.readNet(str(NETS / "straight_highway.net.xml"))
    assert net.getLane("highway_0").getLength() > 1200.0
