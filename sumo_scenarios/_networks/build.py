"""Rebuild the bundled SUMO networks (``*.net.xml``) from their plain-XML sources.

Run ``python sumo_scenarios/_networks/build.py`` (from anywhere). For every ``NAME.nod.xml`` /
``NAME.edg.xml`` pair in this folder (and ``NAME.con.xml`` if present) it runs the ``netconvert``
of the ``eclipse-sumo`` wheel and writes ``NAME.net.xml`` beside the sources. The output is
deterministic: the only varying line of netconvert's header (``generated on DATE``) is dropped, so
a rebuild from unchanged sources gives byte-identical files.

``python build.py --write-curved-sources`` first rewrites ``curved_highway.nod.xml`` and
``curved_highway.edg.xml`` from the geometry constants below (the arc's shape points), then builds;
``--write-ramp-sources`` likewise rewrites the three sources of ``ramp_highway``, and
``--write-corridor-sources`` those of ``corridor``.

Networks
--------
straight_highway
    3 lanes of 3.75 m, 36.1 m/s (130 km/h), 6 km along +x from x = 0; one edge ``highway``.
curved_highway
    The same cross-section: 1 km straight along +x (edge ``approach``), a left-hand arc of radius
    500 m and length 1.5 km (edge ``arc``, 3 rad = 171.9 deg, a shape point every 20 m of the
    centre line, as netconvert and OpenStreetMap imports draw arcs: 10-30 m), then
    2 km straight (edge ``exit``): the curved-road experiment of the paper (Fig. 9; the paper
    gives no radius, 500 m is our choice). The radius is that of the carriageway's centre
    (lane 1); lane 0 (outside of the left turn) runs at 503.75 m, lane 2 at 496.25 m.
ramp_highway
    The same cross-section, 5.5 km of motorway with an on-ramp, a left-hand arc and an off-ramp
    (``s`` is the distance along the carriageway's centre):

    ===========  ======  =====================  ==============================================
    edge         lanes   s [m]                  role
    ===========  ======  =====================  ==============================================
    main_in      3       0 - 800                straight along +x
    onramp       1       (x = 100 - 800)        1-lane ramp, 40 m right of the road, joining
                                                with an S-curve: its lane 0 -> merge_0
    merge        4       800 - 1100             lane 0 = acceleration lane, lanes 1..3 = the
                                                through lanes 0..2; merge_0 has no successor
    main_mid     3       1100 - 3700            the arc (R = 1500 m, s = 1650 - 3150, 57.3 deg
                                                to the left) between two straights
    diverge      4       3700 - 3950            lane 0 = deceleration lane (no predecessor:
                                                entered by a lane change), lanes 1..3 = through
    offramp      1       from s = 3950, 500 m   continues diverge_0, moving 40 m to the right
    main_out     3       3950 - 5500            continues diverge_1..3
    ===========  ======  =====================  ==============================================

    The connections are given explicitly (``ramp_highway.con.xml``). A 4-lane edge's shape lies
    half a lane (1.875 m) right of the centre line, so that its lanes 1..3 are the through lanes
    without a lateral step. SUMO's lane lengths are shorter by the junctions (1.5 m at the
    ramps' junctions, 4 m each side of merge_end and diverge_begin).

corridor
    The same cross-section, 11 km of motorway with two on-ramps and two off-ramps (the
    junctions as in ``ramp_highway``) and two arcs drawn with a shape point every 20 m, for
    platoons formed from traffic (issue #20): edges ``main_0`` (s = 0 - 1500), ``merge_1``
    (1500 - 1800, on-ramp ``onramp_1``), ``main_1`` (1800 - 4500, a left arc of R = 1500 m at
    s = 2500 - 3700), ``diverge_1`` (4500 - 4750, off-ramp ``offramp_1``), ``main_2``
    (4750 - 6000), ``merge_2`` (6000 - 6300, ``onramp_2``), ``main_3`` (6300 - 9300, a right arc
    of R = 1200 m at s = 7000 - 8200), ``diverge_2`` (9300 - 9550, ``offramp_2``), ``main_4``
    (9550 - 11000).

The 3-lane edges use ``spreadType="center"``: the node/shape line is the middle of the carriageway
(lane 1's centreline), lane 0 is the rightmost lane, 3.75 m to the right of it.

``straight_highway_detectors.add.xml`` (an additional file, not built) holds the E1 induction
loop ``det_cut_in`` across lane 0 of ``highway`` at 1200 m; its output goes to ``NUL``, SUMO's
null device on every platform (SUMO requires the ``file`` attribute).
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent

LANES = 3
LANE_WIDTH = 3.75  # [m]
SPEED = 36.1  # speed limit [m/s] (130 km/h)

# curved_highway geometry
CURVE_APPROACH = 1000.0  # straight before the arc [m]
CURVE_RADIUS = 500.0  # radius of the carriageway's centre line [m]
CURVE_ARC_LENGTH = 1500.0  # [m]
CURVE_EXIT = 2000.0  # straight after the arc [m]
CURVE_VERTEX_SPACING = 20.0  # arc length between two shape points of the arc [m] (10-30 m: OSM)

# ramp_highway geometry: s is the arc length along the main road's centre line (lane 1 of the
# 3-lane edges); the 4-lane edges' shapes are shifted half a lane to the right so that their
# lanes 1..3 continue the through lanes 0..2 without a lateral step
RAMP_MERGE = (800.0, 1100.0)  # s range of edge ``merge`` (acceleration lane) [m]
RAMP_DIVERGE = (3700.0, 3950.0)  # s range of edge ``diverge`` (deceleration lane) [m]
RAMP_END = 5500.0  # end of the main road [m]
RAMP_ARC = (1650.0, 3150.0)  # s range of the left-hand arc (inside main_mid) [m]
RAMP_RADIUS = 1500.0  # radius of the main road's centre line on the arc [m]
RAMP_STEP = 20.0  # spacing of the shape points on the arc and the ramps [m] (as OSM draws them)
ONRAMP_START = 100.0  # s at which the on-ramp edge begins (beside the main road) [m]
ONRAMP_CURVE = 350.0  # s at which it starts to close in on the main road [m]
RAMP_OFFSET = 40.0  # lateral distance of the ramps' far ends from the main road's centre [m]
OFFRAMP_CURVE = 350.0  # length along the main road over which the off-ramp moves away [m]
OFFRAMP_STRAIGHT = 150.0  # then it runs parallel for this long [m]

NETCONVERT_OPTIONS = (
    "--no-turnarounds",  # a motorway has no U-turns
    "--offset.disable-normalization",  # keep the coordinates of the sources (x = 0 at the start)
    "--precision",
    "3",  # mm: keeps the many short segments of the arc clean
    "--geometry.min-dist",
    "0.1",  # drop only coincident points, never the arc's shape points
)


def netconvert_binary() -> Path:
    """The ``netconvert`` executable of the ``eclipse-sumo`` wheel."""
    import sumo  # the eclipse-sumo wheel; no SUMO_HOME needed

    name = "netconvert.exe" if sys.platform == "win32" else "netconvert"
    exe = Path(sumo.SUMO_HOME) / "bin" / name
    if not exe.exists():
        raise FileNotFoundError(f"{exe} not found: is the eclipse-sumo wheel installed?")
    return exe


def _fmt(v: float) -> str:
    return f"{v:.3f}"


def write_curved_sources() -> None:
    """Write ``curved_highway.nod.xml`` and ``.edg.xml`` from the geometry constants."""
    theta = CURVE_ARC_LENGTH / CURVE_RADIUS  # swept angle [rad]
    cx, cy = CURVE_APPROACH, CURVE_RADIUS  # centre of the left-hand arc
    n = round(CURVE_ARC_LENGTH / CURVE_VERTEX_SPACING)
    arc = [
        (cx + CURVE_RADIUS * math.sin(theta * k / n), cy - CURVE_RADIUS * math.cos(theta * k / n))
        for k in range(n + 1)
    ]
    end_arc = arc[-1]
    end = (
        end_arc[0] + CURVE_EXIT * math.cos(theta),
        end_arc[1] + CURVE_EXIT * math.sin(theta),
    )
    nodes = {
        "start": (0.0, 0.0),
        "arc_begin": arc[0],
        "arc_end": end_arc,
        "end": end,
    }
    header = '<?xml version="1.0" encoding="UTF-8"?>\n'
    xsd = 'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation='
    lines = [
        header,
        "<!-- Generated by build.py (option write-curved-sources): straight "
        f"{CURVE_APPROACH:g} m, left arc R = {CURVE_RADIUS:g} m over {CURVE_ARC_LENGTH:g} m, "
        f"straight {CURVE_EXIT:g} m. -->\n",
        f'<nodes {xsd}"http://sumo.dlr.de/xsd/nodes_file.xsd">\n',
    ]
    for nid, (x, y) in nodes.items():
        lines.append(f'    <node id="{nid}" x="{_fmt(x)}" y="{_fmt(y)}" type="priority"/>\n')
    lines.append("</nodes>\n")
    (HERE / "curved_highway.nod.xml").write_text("".join(lines))

    common = (
        f'priority="10" numLanes="{LANES}" speed="{SPEED:.2f}" width="{LANE_WIDTH:.2f}" '
        'spreadType="center" disallow="pedestrian bicycle"'
    )
    shape = " ".join(f"{_fmt(x)},{_fmt(y)}" for x, y in arc)
    chord = 2 * CURVE_RADIUS * math.sin(0.5 * theta / n)
    lines = [
        header,
        "<!-- Generated by build.py (option write-curved-sources). The shapes are the\n"
        "     carriageway's centre (lane 1); the arc has a shape point every "
        f"{math.degrees(theta / n):.3g} deg (chord {chord:.2f} m). -->\n",
        f'<edges {xsd}"http://sumo.dlr.de/xsd/edges_file.xsd">\n',
        f'    <edge id="approach" from="start" to="arc_begin" {common}/>\n',
        f'    <edge id="arc" from="arc_begin" to="arc_end" {common}\n          shape="{shape}"/>\n',
        f'    <edge id="exit" from="arc_end" to="end" {common}/>\n',
        "</edges>\n",
    ]
    (HERE / "curved_highway.edg.xml").write_text("".join(lines))


def _ramp_frame(s: float) -> tuple[float, float, float]:
    """Point ``x, y`` of the ramp_highway's main centre line at arc length ``s``, and its heading.

    Straight along +x up to ``RAMP_ARC[0]``, a left-hand arc of radius ``RAMP_RADIUS`` up to
    ``RAMP_ARC[1]``, then straight again.
    """
    a0, a1 = RAMP_ARC
    if s <= a0:
        return s, 0.0, 0.0
    if s <= a1:
        phi = (s - a0) / RAMP_RADIUS
        return a0 + RAMP_RADIUS * math.sin(phi), RAMP_RADIUS * (1.0 - math.cos(phi)), phi
    x1, y1, h = _ramp_frame(a1)
    return x1 + (s - a1) * math.cos(h), y1 + (s - a1) * math.sin(h), h


def _ramp_point(s: float, d: float) -> tuple[float, float]:
    """The point ``d`` to the left (right if negative) of the main centre line at ``s``."""
    x, y, h = _ramp_frame(s)
    return x - d * math.sin(h), y + d * math.cos(h)


def _smoothstep(u: float) -> float:
    """``3u^2 - 2u^3``: 0 -> 1 with zero slope at both ends."""
    return u * u * (3.0 - 2.0 * u)


def _stations(s0: float, s1: float) -> list[float]:
    """``s0``, ``s1`` and every multiple of ``RAMP_STEP`` between them, plus the arc's ends."""
    inner = {
        k * RAMP_STEP
        for k in range(math.ceil(s0 / RAMP_STEP), math.floor(s1 / RAMP_STEP) + 1)
        if s0 < k * RAMP_STEP < s1
    }
    inner |= {a for a in RAMP_ARC if s0 < a < s1}
    return [s0, *sorted(inner), s1]


def ramp_sources() -> tuple[str, str, str]:
    """The plain-XML sources of ``ramp_highway``: node, edge and connection files (as text).

    Returns
    -------
    tuple of str
        The contents of ``ramp_highway.nod.xml``, ``.edg.xml`` and ``.con.xml``.
    """
    m0, m1 = RAMP_MERGE
    d0, d1 = RAMP_DIVERGE
    half = 0.5 * LANE_WIDTH  # shift of the 4-lane edges' centre line (to the right)
    lane0_4 = -2.0 * LANE_WIDTH  # centre of lane 0 of a 4-lane edge (where the ramps join)
    xs = {
        "main_start": _ramp_point(0.0, 0.0),
        "merge_begin": _ramp_point(m0, 0.0),
        "merge_end": _ramp_point(m1, 0.0),
        "diverge_begin": _ramp_point(d0, 0.0),
        "diverge_end": _ramp_point(d1, 0.0),
        "main_end": _ramp_point(RAMP_END, 0.0),
        "onramp_start": _ramp_point(ONRAMP_START, -RAMP_OFFSET),
        "offramp_end": _ramp_point(d1 + OFFRAMP_CURVE + OFFRAMP_STRAIGHT, -RAMP_OFFSET),
    }

    def main_shape(s0: float, s1: float, d: float) -> list[tuple[float, float]]:
        return [_ramp_point(s, d) for s in _stations(s0, s1)]

    def ramp_shape(
        s0: float, s1: float, d_of_s: Callable[[float], float]
    ) -> list[tuple[float, float]]:
        return [_ramp_point(s, d_of_s(s)) for s in _stations(s0, s1)]

    def on_d(s: float) -> float:
        if s <= ONRAMP_CURVE:
            return -RAMP_OFFSET
        u = (s - ONRAMP_CURVE) / (m0 - ONRAMP_CURVE)
        return -RAMP_OFFSET + (lane0_4 + RAMP_OFFSET) * _smoothstep(u)

    def off_d(s: float) -> float:
        u = min(1.0, (s - d1) / OFFRAMP_CURVE)
        return lane0_4 + (-RAMP_OFFSET - lane0_4) * _smoothstep(u)

    edges = [  # id, from, to, lanes, shape
        ("main_in", "main_start", "merge_begin", LANES, main_shape(0.0, m0, 0.0)),
        ("merge", "merge_begin", "merge_end", LANES + 1, main_shape(m0, m1, -half)),
        ("main_mid", "merge_end", "diverge_begin", LANES, main_shape(m1, d0, 0.0)),
        ("diverge", "diverge_begin", "diverge_end", LANES + 1, main_shape(d0, d1, -half)),
        ("main_out", "diverge_end", "main_end", LANES, main_shape(d1, RAMP_END, 0.0)),
        ("onramp", "onramp_start", "merge_begin", 1, ramp_shape(ONRAMP_START, m0, on_d)),
        (
            "offramp",
            "diverge_end",
            "offramp_end",
            1,
            ramp_shape(d1, d1 + OFFRAMP_CURVE + OFFRAMP_STRAIGHT, off_d),
        ),
    ]
    note = (
        "<!-- Generated by build.py (option write-ramp-sources): a 3-lane motorway of "
        f"{RAMP_END:g} m with an on-ramp\n     (merge s = {m0:g}..{m1:g} m), a left arc "
        f"R = {RAMP_RADIUS:g} m (s = {RAMP_ARC[0]:g}..{RAMP_ARC[1]:g} m) and an off-ramp "
        f"(diverge s = {d0:g}..{d1:g} m). -->\n"
    )
    edge_note = note.replace(
        " -->",
        "\n     The shapes of the 3-lane edges are the carriageway's centre (lane 1); those"
        f" of the 4-lane\n     edges are {half:g} m to its right, so that their lanes 1..3"
        " continue the through lanes.\n     The ramps' shapes are their lane's centre. -->",
    )
    con_note = (
        "<!-- Generated by build.py (option write-ramp-sources). Every lane-to-lane connection"
        " of the\n     junctions, given explicitly: the through lanes run straight; the"
        " acceleration lane (merge_0)\n     ends at merge_end, the deceleration lane"
        " (diverge_0) leads only to the off-ramp. -->\n"
    )
    through = [(i, i + 1) for i in range(LANES)]  # 3-lane lane i <-> 4-lane lane i + 1
    cons = [("main_in", "merge", a, b) for a, b in through]
    cons += [("onramp", "merge", 0, 0)]
    cons += [("merge", "main_mid", b, a) for a, b in through]  # merge_0 ends: the lane drop
    cons += [("main_mid", "diverge", a, b) for a, b in through]  # diverge_0 opens: no feeder
    cons += [("diverge", "offramp", 0, 0)]
    cons += [("diverge", "main_out", b, a) for a, b in through]
    return _xml_sources((note, edge_note, con_note), xs, edges, cons)


def write_ramp_sources() -> None:
    """Write ``ramp_highway.nod.xml``, ``.edg.xml`` and ``.con.xml`` from the constants."""
    for kind, text in zip(("nod", "edg", "con"), ramp_sources(), strict=True):
        (HERE / f"ramp_highway.{kind}.xml").write_text(text)


def build(name: str) -> Path:
    """Run netconvert on ``NAME.nod.xml``/``.edg.xml`` (and ``.con.xml``) -> ``NAME.net.xml``."""
    nod, edg, con = (HERE / f"{name}.{kind}.xml" for kind in ("nod", "edg", "con"))
    out = HERE / f"{name}.net.xml"
    cmd = [str(netconvert_binary()), "--node-files", str(nod), "--edge-files", str(edg)]
    if con.exists():
        cmd += ["--connection-files", str(con)]
    cmd += [*NETCONVERT_OPTIONS, "--output-file", str(out)]
    subprocess.run(cmd, check=True, cwd=HERE)
    # netconvert's header names the date and the absolute input paths: keep the file reproducible
    text = out.read_text()
    kept = []
    replaced = {
        "<node-files": f'<node-files value="{name}.nod.xml"/>',
        "<edge-files": f'<edge-files value="{name}.edg.xml"/>',
        "<connection-files": f'<connection-files value="{name}.con.xml"/>',
        "<output-file": f'<output-file value="{name}.net.xml"/>',
    }
    for line in text.splitlines(keepends=True):
        stripped = line.strip()
        indent = line[: len(line) - len(line.lstrip())]
        if stripped.startswith("<!-- generated on"):
            # "<!-- generated on DATE by Eclipse SUMO netconvert VERSION": keep the version only
            version = stripped.split(" by ", 1)[1] if " by " in stripped else "netconvert"
            kept.append(f"<!-- generated by {version} (sumo_scenarios/_networks/build.py)\n")
            continue
        for start, value in replaced.items():
            if stripped.startswith(start):
                line = indent + value + "\n"
        kept.append(line)
    out.write_text("".join(kept))
    return out


# corridor geometry (s along the carriageway's centre, as for ramp_highway)
CORRIDOR_END = 11000.0  # [m]
CORRIDOR_MERGES = ((1500.0, 1800.0), (6000.0, 6300.0))  # s ranges of the acceleration lanes
CORRIDOR_DIVERGES = ((4500.0, 4750.0), (9300.0, 9550.0))  # s ranges of the deceleration lanes
#: The arcs: (start, end, signed radius: + left, - right) [m]
CORRIDOR_ARCS = ((2500.0, 3700.0, 1500.0), (7000.0, 8200.0, -1200.0))
ONRAMP_LENGTH = 700.0  # the on-ramp's length beside the road before its merge [m]


def _corridor_frame(s: float) -> tuple[float, float, float]:
    """``(x, y, heading)`` of the corridor's centre line at ``s``: straights and arcs."""
    x = y = h = 0.0
    at = 0.0
    for a0, a1, radius in CORRIDOR_ARCS:
        if s <= a0:
            break
        x, y = x + (a0 - at) * math.cos(h), y + (a0 - at) * math.sin(h)  # the straight before
        end = min(s, a1)
        phi = (end - a0) / radius  # signed turn
        x += radius * (math.sin(h + phi) - math.sin(h))
        y += -radius * (math.cos(h + phi) - math.cos(h))
        h += phi
        at = end
        if s <= a1:
            return x, y, h
    return x + (s - at) * math.cos(h), y + (s - at) * math.sin(h), h


def _corridor_point(s: float, d: float) -> tuple[float, float]:
    """The point ``d`` to the left (right if negative) of the corridor's centre line at ``s``."""
    x, y, h = _corridor_frame(s)
    return x - d * math.sin(h), y + d * math.cos(h)


def _corridor_stations(s0: float, s1: float) -> list[float]:
    """``s0``, ``s1``, every multiple of ``RAMP_STEP`` between them and the arcs' ends."""
    inner = {
        k * RAMP_STEP
        for k in range(math.ceil(s0 / RAMP_STEP), math.floor(s1 / RAMP_STEP) + 1)
        if s0 < k * RAMP_STEP < s1
    }
    inner |= {a for a0, a1, _ in CORRIDOR_ARCS for a in (a0, a1) if s0 < a < s1}
    return [s0, *sorted(inner), s1]


def _xml_sources(
    notes: tuple[str, str, str],
    nodes: dict[str, tuple[float, float]],
    edges: list[tuple[str, str, str, int, list[tuple[float, float]]]],
    cons: list[tuple[str, str, int, int]],
) -> tuple[str, str, str]:
    """The node, edge and connection files' text, each after its note (an XML comment)."""
    header = '<?xml version="1.0" encoding="UTF-8"?>\n'
    xsd = 'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation='
    nod = [header, notes[0], f'<nodes {xsd}"http://sumo.dlr.de/xsd/nodes_file.xsd">\n']
    for nid, (x, y) in nodes.items():
        nod.append(f'    <node id="{nid}" x="{_fmt(x)}" y="{_fmt(y)}" type="priority"/>\n')
    nod.append("</nodes>\n")
    edg = [header, notes[1], f'<edges {xsd}"http://sumo.dlr.de/xsd/edges_file.xsd">\n']
    for eid, frm, to, lanes, shape in edges:
        pts = " ".join(f"{_fmt(x)},{_fmt(y)}" for x, y in shape)
        prio = 10 if lanes >= LANES else 5
        edg.append(
            f'    <edge id="{eid}" from="{frm}" to="{to}" priority="{prio}" numLanes="{lanes}" '
            f'speed="{SPEED:.2f}" width="{LANE_WIDTH:.2f}" spreadType="center" '
            f'disallow="pedestrian bicycle"\n          shape="{pts}"/>\n'
        )
    edg.append("</edges>\n")
    con = [header, notes[2], f'<connections {xsd}"http://sumo.dlr.de/xsd/connections_file.xsd">\n']
    for frm, to, a, b in cons:
        con.append(f'    <connection from="{frm}" to="{to}" fromLane="{a}" toLane="{b}"/>\n')
    con.append("</connections>\n")
    return "".join(nod), "".join(edg), "".join(con)


def corridor_sources() -> tuple[str, str, str]:
    """The plain-XML sources of ``corridor``: node, edge and connection files (as text)."""
    half = 0.5 * LANE_WIDTH
    lane0_4 = -2.0 * LANE_WIDTH
    (m10, m11), (m20, m21) = CORRIDOR_MERGES
    (d10, d11), (d20, d21) = CORRIDOR_DIVERGES
    cuts = [0.0, m10, m11, d10, d11, m20, m21, d20, d21, CORRIDOR_END]
    names = ["main_0", "merge_1", "main_1", "diverge_1", "main_2", "merge_2", "main_3",
             "diverge_2", "main_4"]  # fmt: skip
    nodes = {f"n{i}": _corridor_point(c, 0.0) for i, c in enumerate(cuts)}

    def shape(s0: float, s1: float, d_of_s: Callable[[float], float]) -> list[tuple[float, float]]:
        return [_corridor_point(x, d_of_s(x)) for x in _corridor_stations(s0, s1)]

    edges = []
    for i, name in enumerate(names):
        four = name.startswith(("merge", "diverge"))
        lanes = LANES + 1 if four else LANES
        d = -half if four else 0.0
        edges.append((name, f"n{i}", f"n{i + 1}", lanes, shape(cuts[i], cuts[i + 1],
                                                                lambda _, d=d: d)))  # fmt: skip
    for k, (m0, _m1) in enumerate(CORRIDOR_MERGES, start=1):
        start = m0 - ONRAMP_LENGTH
        bend = m0 - (ONRAMP_CURVE - ONRAMP_START) * (ONRAMP_LENGTH / (RAMP_MERGE[0] - ONRAMP_START))

        def on_d(x: float, m0: float = m0, bend: float = bend) -> float:
            if x <= bend:
                return -RAMP_OFFSET
            return -RAMP_OFFSET + (lane0_4 + RAMP_OFFSET) * _smoothstep((x - bend) / (m0 - bend))

        nodes[f"onramp_{k}_start"] = _corridor_point(start, -RAMP_OFFSET)
        edges.append((f"onramp_{k}", f"onramp_{k}_start", f"n{cuts.index(m0)}", 1,
                      shape(start, m0, on_d)))  # fmt: skip
    for k, (_d0, d1) in enumerate(CORRIDOR_DIVERGES, start=1):
        stop = d1 + OFFRAMP_CURVE + OFFRAMP_STRAIGHT

        def off_d(x: float, d1: float = d1) -> float:
            u = min(1.0, (x - d1) / OFFRAMP_CURVE)
            return lane0_4 + (-RAMP_OFFSET - lane0_4) * _smoothstep(u)

        nodes[f"offramp_{k}_end"] = _corridor_point(stop, -RAMP_OFFSET)
        edges.append((f"offramp_{k}", f"n{cuts.index(d1)}", f"offramp_{k}_end", 1,
                      shape(d1, stop, off_d)))  # fmt: skip
    note = ("<!-- Generated by build.py (option write-corridor-sources): an 11 km 3-lane "
            "motorway with two on-ramps,\n     two off-ramps and two arcs; see build.py's "
            "docstring. -->\n")  # fmt: skip
    through = [(i, i + 1) for i in range(LANES)]
    cons: list[tuple[str, str, int, int]] = []
    for a, b in itertools.pairwise(names):
        if b.startswith(("merge", "diverge")):
            cons += [(a, b, x, y) for x, y in through]
        else:
            cons += [(a, b, y, x) for x, y in through]
    cons += [("onramp_1", "merge_1", 0, 0), ("onramp_2", "merge_2", 0, 0)]
    cons += [("diverge_1", "offramp_1", 0, 0), ("diverge_2", "offramp_2", 0, 0)]
    return _xml_sources((note, note, note), nodes, edges, cons)


def write_corridor_sources() -> None:
    """Write ``corridor.nod.xml``, ``.edg.xml`` and ``.con.xml`` from the constants."""
    for kind, text in zip(("nod", "edg", "con"), corridor_sources(), strict=True):
        (HERE / f"corridor.{kind}.xml").write_text(text)


def main(argv: list[str]) -> int:
    """Build every network of this folder; see the module docstring."""
    if "--write-curved-sources" in argv:
        write_curved_sources()
    if "--write-ramp-sources" in argv:
        write_ramp_sources()
    if "--write-corridor-sources" in argv:
        write_corridor_sources()
    names = sorted(p.name.removesuffix(".nod.xml") for p in HERE.glob("*.nod.xml"))
    for name in names:
        print(f"built {build(name).relative_to(HERE.parent.parent)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
