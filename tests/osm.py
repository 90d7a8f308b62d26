"""An OpenStreetMap extract written on the fly, and its import with the wheel's netconvert.

OSM is a format here, not data: :func:`write_osm` draws a motorway the way mappers draw one and
writes it as OSM XML 0.6 (``<node id lat lon>``, ``<way>`` with ``<nd ref>`` and ``<tag k v>``),
and :func:`import_osm` converts it as a user would, with SUMO's recommended options for an OSM
import (:data:`NETCONVERT_OSM_OPTIONS`).

The drawing (:class:`MotorwayDrawing`, metres in a local east/north frame around the origin):

* the motorway (one way, ``highway=motorway``, ``lanes=3``, ``oneway=yes``, ``maxspeed``):
  a straight along +x (east), a left arc of ``radius`` over ``angle_deg``, a straight after it.
  The arc has a node every 15-30 m of its length (drawn, not even: mappers click), the straights
  a node every 60-200 m (a straight needs few);
* the on-ramp (one way, ``highway=motorway_link``, ``lanes=1``, ``oneway=yes``, ``maxspeed``):
  from the south-west, ``ramp_offset`` right of the motorway, running beside it and closing in
  along a smooth S (nodes every 15-30 m) to join at a few degrees at the merge node, which it
  shares with the motorway way. netconvert splits the motorway way there (``ID#0``, ``ID#1``)
  and, with ``--ramps.guess``, adds the acceleration lane that OSM does not map.

Coordinates are converted with a local equirectangular projection on the WGS84 ellipsoid's radii
of curvature at the origin (meridional M, prime vertical N: ``dlat = y / M``,
``dlon = x / (N cos lat0)``; east-west distances are then off by ``tan(lat0) y / M``, 6e-5 at
the arc's far side, 350 m north: 4 cm on its radius) and rounded to 7 decimals as OSM stores
them (1.1 cm of latitude, 0.7 cm of longitude). netconvert projects them to UTM (zone 32 here:
a scale factor of 0.99988 at 11 deg E, 48 deg N, which :func:`read_import` measures), so a
radius drawn as 700 m is 699.9 m in the network.
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from variants import build

from platoon_cosim.road import Road

#: WGS84 semi-major axis [m] and first eccentricity squared.
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3

#: What SUMO's documentation recommends for an OSM import ("Recommended netconvert Options",
#: ``docs/Networks/Import/OpenStreetMap``), less the traffic-light options (a motorway has no
#: signals): ``--geometry.remove`` (join edges at nodes that are geometry only),
#: ``--ramps.guess`` (add the acceleration lanes OSM leaves out), ``--junctions.join``.
NETCONVERT_OSM_OPTIONS = ("--geometry.remove", "--ramps.guess", "--junctions.join")


@dataclass(frozen=True)
class MotorwayDrawing:
    """The motorway and its on-ramp in metres (x east, y north) around ``origin``."""

    origin: tuple[float, float] = (48.0, 11.0)  # lat, lon [deg]
    approach: float = 1000.0  # straight before the arc [m]
    radius: float = 700.0  # radius of the way (the carriageway's centre) on the arc [m]
    angle_deg: float = 60.0  # the arc's swept angle, to the left [deg]
    exit: float = 1200.0  # straight after the arc [m]
    merge_x: float = 700.0  # where the on-ramp joins the motorway [m along x]
    ramp_start_x: float = 100.0  # the ramp's first node [m along x]
    ramp_close_x: float = 400.0  # where the ramp starts to close in on the motorway [m]
    ramp_offset: float = 40.0  # the ramp's distance right of the motorway before it closes in [m]
    ramp_join_deg: float = 5.0  # angle at which the ramp meets the motorway [deg]
    curve_spacing: tuple[float, float] = (15.0, 30.0)  # node spacing on curves [m]
    straight_spacing: tuple[float, float] = (60.0, 200.0)  # node spacing on straights [m]
    motorway_tags: dict[str, str] = field(
        default_factory=lambda: {
            "highway": "motorway", "lanes": "3", "oneway": "yes", "maxspeed": "100",
            "ref": "A 99", "surface": "asphalt",
        }
    )  # fmt: skip
    ramp_tags: dict[str, str] = field(
        default_factory=lambda: {
            "highway": "motorway_link", "lanes": "1", "oneway": "yes", "maxspeed": "80",
        }
    )  # fmt: skip
    seed: int = 19

    @property
    def arc_length(self) -> float:
        """Length of the arc along the way [m]."""
        return self.radius * math.radians(self.angle_deg)

    def motorway(self) -> list[tuple[float, float]]:
        """The motorway way's nodes [m], the merge node among them."""
        rng = np.random.default_rng(self.seed)
        pts = [(x, 0.0) for x in _stations(0.0, self.approach, self.straight_spacing, rng,
                                             keep=(self.merge_x,))]  # fmt: skip
        theta = math.radians(self.angle_deg)
        cx, cy = self.approach, self.radius
        for s in _stations(0.0, self.arc_length, self.curve_spacing, rng)[1:]:
            a = s / self.radius
            pts.append((cx + self.radius * math.sin(a), cy - self.radius * math.cos(a)))
        ex, ey = pts[-1]
        for s in _stations(0.0, self.exit, self.straight_spacing, rng)[1:]:
            pts.append((ex + s * math.cos(theta), ey + s * math.sin(theta)))
        return pts

    def ramp(self) -> list[tuple[float, float]]:
        """The on-ramp way's nodes [m], ending at the merge node."""
        rng = np.random.default_rng(self.seed + 1)
        pts = [(x, -self.ramp_offset) for x in _stations(self.ramp_start_x, self.ramp_close_x,
                                                         self.straight_spacing, rng)]  # fmt: skip
        # y(u) = -offset + a u^2 + b u^3 on u = (x - close) / L: level at u = 0, at the merge
        # (u = 1) on the motorway, rising at ramp_join_deg
        length = self.merge_x - self.ramp_close_x
        slope = math.tan(math.radians(self.ramp_join_deg)) * length
        b = slope - 2.0 * self.ramp_offset
        a = self.ramp_offset - b
        xs = _stations(self.ramp_close_x, self.merge_x, self.curve_spacing, rng)
        for x in xs[1:]:
            u = (x - self.ramp_close_x) / length
            pts.append((x, -self.ramp_offset + a * u * u + b * u**3))
        pts[-1] = (self.merge_x, 0.0)
        return pts


def _stations(
    start: float,
    end: float,
    spacing: tuple[float, float],
    rng: np.random.Generator,
    keep: tuple[float, ...] = (),
) -> list[float]:
    """Stations from ``start`` to ``end`` (both included), gaps drawn uniformly in ``spacing``.

    The gaps are drawn until they cover the length and scaled to fit it (drawn again if the
    scaling takes one out of ``spacing``). A station in ``keep`` (a node another way shares)
    replaces the nearest inner station.
    """
    length = end - start
    for _ in range(1000):
        gaps: list[float] = []
        while sum(gaps) < length:
            gaps.append(float(rng.uniform(*spacing)))
        if len(gaps) > 1 and sum(gaps) - length > gaps[-1] / 2:
            gaps.pop()
        gaps = [g * length / sum(gaps) for g in gaps]
        if all(spacing[0] <= g <= spacing[1] for g in gaps):
            break
    else:  # pragma: no cover - only for a spacing range the length cannot be cut into
        raise ValueError(f"cannot cut {length} m into gaps of {spacing} m")
    out = [start, *(start + float(c) for c in np.cumsum(gaps))]
    out[-1] = end
    for k in keep:
        if start < k < end:
            inner = range(1, len(out) - 1)
            out[min(inner, key=lambda i: abs(out[i] - k))] = k
    return sorted(out)


def _radii(lat0_deg: float) -> tuple[float, float]:
    """WGS84's meridional and prime-vertical radii of curvature at ``lat0_deg`` [m]."""
    w = 1.0 - WGS84_E2 * math.sin(math.radians(lat0_deg)) ** 2
    return WGS84_A * (1.0 - WGS84_E2) / w**1.5, WGS84_A / math.sqrt(w)


def to_latlon(origin: tuple[float, float], x: float, y: float) -> tuple[float, float]:
    """``(lat, lon)`` [deg] of the point ``(x, y)`` [m east, north of ``origin``]."""
    m, n = _radii(origin[0])
    return (
        origin[0] + math.degrees(y / m),
        origin[1] + math.degrees(x / (n * math.cos(math.radians(origin[0])))),
    )


def to_xy(origin: tuple[float, float], lat: float, lon: float) -> tuple[float, float]:
    """The inverse of :func:`to_latlon`: ``(x, y)`` [m] of ``(lat, lon)`` [deg]."""
    m, n = _radii(origin[0])
    return (
        math.radians(lon - origin[1]) * n * math.cos(math.radians(origin[0])),
        math.radians(lat - origin[0]) * m,
    )


#: The ids of the drawing's ways in the OSM file (an OSM-sized number, as real ids are).
MOTORWAY_WAY, RAMP_WAY = "23950311", "23950312"


def write_osm(path: Path, drawing: MotorwayDrawing) -> None:
    """Write ``drawing`` as an OSM XML file (version 0.6) at ``path``."""
    motorway, ramp = drawing.motorway(), drawing.ramp()
    ids: dict[tuple[float, float], int] = {}
    nodes: list[str] = []

    def node_id(p: tuple[float, float]) -> int:
        key = (round(p[0], 3), round(p[1], 3))
        if key not in ids:
            ids[key] = 2600000001 + len(ids)
            lat, lon = to_latlon(drawing.origin, *p)
            nodes.append(f'  <node id="{ids[key]}" version="1" lat="{lat:.7f}" lon="{lon:.7f}"/>')
        return ids[key]

    ways = []
    for wid, pts, tags in ((MOTORWAY_WAY, motorway, drawing.motorway_tags),
                           (RAMP_WAY, ramp, drawing.ramp_tags)):  # fmt: skip
        refs = [node_id(p) for p in pts]
        body = [f'    <nd ref="{r}"/>' for r in refs]
        body += [f'    <tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        ways.append("\n".join([f'  <way id="{wid}" version="1">', *body, "  </way>"]))
    lats, lons = zip(*(to_latlon(drawing.origin, *p) for p in motorway + ramp), strict=True)
    bounds = (
        f'  <bounds minlat="{min(lats):.7f}" minlon="{min(lons):.7f}" '
        f'maxlat="{max(lats):.7f}" maxlon="{max(lons):.7f}"/>'
    )
    text = "\n".join(
        ['<?xml version="1.0" encoding="UTF-8"?>',
         '<osm version="0.6" generator="platoon-cosim tests/osm.py">', bounds, *nodes, *ways,
         "</osm>", ""]
    )  # fmt: skip
    path.write_text(text)


def netconvert_command(osm: Path, net: Path) -> list[str]:
    """``netconvert --osm-files OSM <recommended options> -o NET`` with the wheel's binary."""
    return [str(build.netconvert_binary()), "--osm-files", str(osm), *NETCONVERT_OSM_OPTIONS,
            "-o", str(net)]  # fmt: skip


def import_osm(osm: Path, net: Path) -> subprocess.CompletedProcess[str]:
    """Run :func:`netconvert_command`; raise with netconvert's output if it fails."""
    proc = subprocess.run(netconvert_command(osm, net), capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"netconvert failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


# -- the imported network ------------------------------------------------------------------------
@dataclass(frozen=True)
class ImportedMotorway:
    """An imported drawing: the network and what the checks need to know of it.

    Attributes
    ----------
    net
        The ``.net.xml``.
    route
        The motorway's edges from its first to its last (sumolib's shortest path).
    ramp_route
        The on-ramp's edge, then the motorway's edges from the merge on.
    scale
        Metres of the network per metre drawn (netconvert's UTM projection).
    spine_offset
        Offset of lane 0's centreline from the way (the carriageway's centre), left positive [m].
    arc
        ``(start, end)`` of the arc along lane 0's centreline of the first edge and its
        continuation: ``s`` of ``platoon_cosim.road`` with the spine on lane 0 [m].
    spine_radius
        Radius of that centreline on the arc [m].
    speed_limit
        SUMO's speed of the motorway's lanes (its ``maxspeed``) [m/s].
    """

    net: Path
    route: tuple[str, ...]
    ramp_route: tuple[str, ...]
    scale: float
    spine_offset: float
    arc: tuple[float, float]
    spine_radius: float
    speed_limit: float


def read_import(net_file: Path, drawing: MotorwayDrawing) -> ImportedMotorway:
    """Read the route, the projection's scale and the arc's place from an imported network."""
    import sumolib

    net = sumolib.net.readNet(str(net_file))
    way = [e for e in net.getEdges() if e.getType() == "highway.motorway"]
    ramp = [e for e in net.getEdges() if e.getType() == "highway.motorway_link"]
    first = next(e for e in way if not e.getIncoming())
    last = next(e for e in way if not e.getOutgoing())
    path, _ = net.getShortestPath(first, last)
    if path is None:
        raise ValueError("the motorway's first and last edges are not connected")
    if len(ramp) != 1:
        raise ValueError(f"expected one on-ramp edge, got {[e.getID() for e in ramp]}")
    into, _ = net.getShortestPath(ramp[0], last)
    if into is None:
        raise ValueError("the on-ramp does not lead onto the motorway")
    # the first edge is the way from its first node to the merge node, a straight: the ends of
    # its shape (the way's, spreadType center) are the two nodes, merge_x apart as drawn
    shape = first.getRawShape()
    scale = math.dist(shape[0], shape[-1]) / drawing.merge_x
    mid = tuple(np.mean(first.getLane(0).getShape(), axis=0))
    (x0, y0), (x1, y1) = shape[0], shape[-1]
    side = (x1 - x0) * (mid[1] - y0) - (y1 - y0) * (mid[0] - x0)  # > 0: left of the way
    offset = math.copysign(sumolib.geomhelper.distancePointToPolygon(mid, shape), side)
    radius = scale * drawing.radius - offset  # a left arc: a lane right of the way runs outside
    start = scale * drawing.approach  # lane 0 begins beside the way's first node
    return ImportedMotorway(
        net=net_file, route=tuple(e.getID() for e in path),
        ramp_route=tuple(e.getID() for e in into), scale=scale, spine_offset=offset,
        arc=(start, start + radius * math.radians(drawing.angle_deg)), spine_radius=radius,
        speed_limit=first.getLane(0).getSpeed(),
    )  # fmt: skip


# -- the scenario folder -------------------------------------------------------------------------
#: Spacing d0 of constant spacing (9) [m], front to front = CoG to CoG (12 m trucks).
D0 = 20.0
#: The leader's additions to ``generate.py``'s SUMO-driven truck: its speedFactor with no
#: deviation (``speedDev`` 0: else SUMO draws one around it), and it keeps its lane (no lane
#: changes for speed, to the right, or to let the ramp traffic in).
LEADER_ATTRS = (
    'speedFactor="{factor:g}" speedDev="0" lcSpeedGain="0" lcKeepRight="0" lcCooperative="0"'
)

PLATOON_TOML = """# {title} (tests/osm.py)

[platoon]
leader = "V0"
members = ["V1", "V3"]
topology = "predecessor-following"
lane = 0

[spacing]
policy = "constant-spacing"
d0 = {d0}

[[manoeuvre]]
kind = "cut-in"
vehicle = "V2"
behind = "V1"
trigger = {{ time = {trigger} }}
"""


@dataclass(frozen=True)
class CutInScenario:
    """What :func:`write_scenario` wrote: the folder and the figures the checks need."""

    folder: Path
    members: tuple[str, ...]  # the platoon at the start, front to back
    candidate: str  # the truck that cuts in
    trigger_time: float  # [s]
    end: float  # [s]
    leader_speed: float  # SUMO's speed of the leader, and every truck's at departure [m/s]


def write_scenario(
    folder: Path,
    road: ImportedMotorway,
    *,
    leader_speed_factor: float,
    trigger_time: float,
    end: float,
    into_arc: float = 50.0,
    flow_per_lane: float = 600.0,
    ramp_flow: float = 400.0,
) -> CutInScenario:
    """A cut-in on the imported motorway: routes, ``scenario.sumocfg`` and ``platoon.toml``.

    The SUMO-driven leader ``V0`` (``leader_speed_factor`` times the lane's limit) and the members
    ``V1``, ``V3`` depart on lane 0 of the first edge ``D0`` apart, the cut-in truck ``V2`` in
    lane 1 beside its slot behind ``V1`` (beside ``V3``), all at the leader's speed, placed so
    that the last truck is ``into_arc`` metres into the arc at ``trigger_time``, when ``V2`` is
    asked to cut in behind ``V1``. Background traffic: the mix of ``tests/variants.py`` (cars on
    every lane, trucks on the two right ones, ``flow_per_lane`` veh/h per lane) from the first
    edge, and cars from the on-ramp (``ramp_flow`` veh/h; until 15 s some are inserted anywhere
    on the ramp too, as a road in steady state has them there when the platoon passes).
    """
    from variants import TRUCK_LENGTH, generate

    folder.mkdir(parents=True, exist_ok=True)
    net = folder / road.net.name
    net.write_bytes(road.net.read_bytes())
    speed = round(leader_speed_factor * road.speed_limit, 2)
    members = ("V1", "V3")
    extent = D0 * len(members) + TRUCK_LENGTH  # leader's front to the last truck's rear
    head = road.arc[0] + into_arc + extent - speed * trigger_time
    if head - extent < 10.0:
        raise ValueError(f"the platoon does not fit on the first edge: head at {head:.1f} m")
    title = (
        f"Cut-in on an OSM import: leader at {leader_speed_factor:g} x {road.speed_limit:g} m/s, "
        f"V2 cuts in behind V1 at {trigger_time:g} s on an arc of {road.spine_radius:.1f} m"
    )

    def vehicle(vid: str, vtype: str, pos: float, lane: int) -> str:
        return (
            f'    <vehicle id="{vid}" type="{vtype}" route="main" depart="0" '
            f'departPos="{pos:.2f}" departLane="{lane}" departSpeed="{speed:.2f}" '
            'insertionChecks="none"/>'
        )

    def flow(fid: str, vtype: str, route: str, rate: float, lane: int, **extra: str) -> str:
        attrs = {"begin": "0", "end": f"{end:g}", "departPos": "base", **extra}
        return (
            f'    <flow id="{fid}" type="{vtype}" route="{route}" begin="{attrs["begin"]}" '
            f'end="{attrs["end"]}" vehsPerHour="{rate:.0f}" departLane="{lane}" '
            f'departSpeed="desired" departPos="{attrs["departPos"]}"/>'
        )

    vtypes = [
        f'    <vType id="{vid}" {attrs}'
        + (" " + LEADER_ATTRS.format(factor=leader_speed_factor) if vid == "leader_truck" else "")
        + "/>"
        for vid, attrs in generate.VTYPES
    ]
    share = generate.TRUCK_SHARE
    flows = []
    for lane in range(3):
        flows.append(flow(f"cars_l{lane}", "car", "main", flow_per_lane * (1 - share), lane))
        if lane < 2:  # trucks keep right
            flows.append(flow(f"trucks_l{lane}", "truck", "main", flow_per_lane * share, lane))
    flows.append(flow("ramp_cars", "car", "ramp", ramp_flow, 0))
    flows.append(flow("ramp_cars_early", "car", "ramp", ramp_flow, 0, end="15", departPos="random"))
    routes = [
        '<?xml version="1.0" encoding="UTF-8"?>', f"<!-- {title} (tests/osm.py) -->", "<routes>",
        *vtypes,
        f'    <route id="main" edges="{" ".join(road.route)}"/>',
        f'    <route id="ramp" edges="{" ".join(road.ramp_route)}"/>',
        vehicle("V0", "leader_truck", head, 0),
        vehicle("V1", "platoon_truck", head - D0, 0),
        vehicle("V2", "platoon_truck", head - 2 * D0, 1),
        vehicle("V3", "platoon_truck", head - 2 * D0, 0),
        *flows, "</routes>", "",
    ]  # fmt: skip
    (folder / "routes.rou.xml").write_text("\n".join(routes))
    # the bundled scenarios' configuration (generate.SUMOCFG), with this network's name
    sumocfg = generate.SUMOCFG.replace('"highway.net.xml"', f'"{net.name}"')
    (folder / "scenario.sumocfg").write_text(sumocfg.format(title=title, end=end, additional=""))
    (folder / "platoon.toml").write_text(
        PLATOON_TOML.format(title=title, d0=D0, trigger=float(trigger_time))
    )
    return CutInScenario(folder, members, "V2", float(trigger_time), float(end), speed)


# -- reading a run against the network -----------------------------------------------------------
def along_road(ts: pd.DataFrame, road: Road) -> np.ndarray:
    """``s`` of each row's centre of gravity on ``road`` (the spine's arc length) [m]."""
    out = np.empty(len(ts))
    hints: dict[str, float] = {}
    for i, (vid, x, y, psi) in enumerate(ts[["vehicle", "x", "y", "psi"]].itertuples(index=False)):
        out[i] = hints[vid] = road.to_road(x, y, psi, s_hint=hints.get(vid)).s
    return out


def lane_limits(ts: pd.DataFrame, fcd: pd.DataFrame, net_file: Path) -> pd.DataFrame:
    """Each row of ``ts`` with SUMO's lane of the truck at that step and the lane's ``speed``.

    The lane is the fcd's (``platoon_cosim.outputs.read_fcd``; internal junction lanes
    included), its speed the network's (sumolib). Columns ``t, vehicle, v_x, lane, limit``.
    """
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    step = (ts["t"] / 0.05).round().astype(int)
    lanes = fcd.assign(step=(fcd["t"] / 0.05).round().astype(int))[["step", "id", "lane"]]
    rows = ts.assign(step=step)[["step", "t", "vehicle", "v_x"]].merge(
        lanes, left_on=["step", "vehicle"], right_on=["step", "id"], how="left"
    )
    speeds = {lane: net.getLane(lane).getSpeed() for lane in rows["lane"].dropna().unique()}
    rows["limit"] = rows["lane"].map(speeds)
    return rows[["t", "vehicle", "v_x", "lane", "limit"]]
