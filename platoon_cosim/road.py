"""Road coordinates of a SUMO route: arc length, lateral offset, relative heading, curvature.

The **reference line** is the centreline of the *spine*: one through lane followed along the
edges a platoon drives (by default SUMO's lane 0, the rightmost, of the first edge), joined
through the internal (junction) lanes between them. At each junction the spine goes on along the
connection of the current spine lane into the next edge whose target lane is laterally continuous
(:meth:`Road.from_net`, Notes); a spine lane that ends or merges is an error. A point is described
by ``(s, d)``: ``s`` the arc length along the reference line [m], ``d`` the offset to its left
[m] (left positive).

**Road lanes.** The edges of a route may differ in lane count (an acceleration lane added on the
right at an on-ramp, a deceleration lane before an off-ramp, lanes added or dropped on the left).
Every SUMO lane of every route edge gets a *road lane*: its lateral place, the offset of its
centreline from the spine lane's, summed from the half widths of the lanes in between as SUMO
lays them side by side. Lanes of different edges whose offsets differ by less than half a lane
width are at the same place and are one road lane; their widths must agree within 1 mm (else an
error, as before lane changes were supported). Road lanes are numbered 0, 1, ... from the
rightmost place that exists anywhere on the route, so road lane ``j`` lies at
``d = lane_offsets()[j]`` (negative right of the spine) and the spine is road lane
:attr:`Road.reference_lane`. On a route that keeps its lane count, with the spine on lane 0, road
lane ``j`` is SUMO's lane ``j`` of every edge and ``d ~ j * lane_width``. Edge ``e`` covers
``s`` from ``edge_starts[e]`` (its spine lane's start) to the next edge's start: a junction
counts to the edge before it.

**The reference line is a smooth curve fitted to SUMO's shapes** (:func:`fit_reference_line`).
SUMO draws a curve as a polyline: netconvert and OpenStreetMap imports put a vertex every 10-30 m,
with kinks of tenths of a degree on straights and jogs at junctions. A polyline's curvature is
zero along each segment and a spike at each vertex, so any curvature read off the vertices is the
drawing's, not the road's (a 25 m moving average of the polyline's heading, used before, read
0.0014/0.0025 1/m alternating every 21 m on an arc of 0.00167 1/m drawn every 21 m, and drove
trucks out of their lanes). The spine's joined shape is fitted with a **parametric cubic
smoothing spline** ``x(u), y(u)`` over its chord length ``u`` (``scipy.interpolate.
make_smoothing_spline``, one penalty ``lam`` on ``int |r''(u)|^2 du`` for both coordinates):

* a cubic smoothing spline is C2, so its curvature is continuous;
* of all C2 curves within a given distance of the vertices it is, with the penalty, the one that
  bends least, so a drawing's ripple is smoothed out while a real arc, whose vertices lie on a
  circle, keeps its radius (within 4 % for an arc drawn every 10-30 m, away from its ends);
* ``lam`` is the largest (found by bisection in ``log lam``) that keeps every vertex within
  :data:`FIT_TOLERANCE` (5 cm) of the curve. A step from straight to arc becomes a clothoid-like
  transition over about ``sqrt(24 R tol)`` (25 m for R = 500 m), a kink of 0.3 deg on a straight
  a bend of ~15 km radius;
* between the vertices the curve lies on the arc the chords cut, within the chord's sagitta
  ``L^2 / 8R`` of SUMO's lanes (0.16 m for 30 m chords on R = 700 m), so that the poses pushed to
  SUMO stay on the lanes SUMO assigns.

A clothoid fit would give piecewise-linear curvature too, but needs the segmentation of the
road into straights, arcs and transitions, which a user's network does not carry; the smoothing
spline needs none. Segments longer than 40 m (a straight drawn with two vertices) get collinear
points every 10 m first, so that the spline keeps to them instead of bending along them where a
long segment meets a short one. The curve is sampled every :data:`_SAMPLE_SPACING` (1 m; the
chord error is ``1 / 8R`` m, 0.25 mm at R = 500 m) into the polyline all coordinates are computed
on, and its exact curvature ``(x'y'' - y'x'') / |r'|^3`` at the samples, interpolated linearly on
a 0.5 m grid, is :meth:`Road.curvature`. A road built from a network is fitted once and cached on
disk (:func:`fit_reference_line`, ``$PLATOON_COSIM_CACHE/road``) by its shape and the tolerance.
Every lane is the same curve shifted along its normal by the lane's offset, so the fit is the
same for every lane and across lane-count changes; a lane at offset ``d`` has curvature
``kappa / (1 - kappa d)``.

The frame on the sampled polyline is a *smooth* one: each vertex carries the unit bisector of
the normals of its two segments, and inside a segment the normal is interpolated linearly between
the two vertex normals (then normalised). A point ``(s, d)`` is ``P(s) + d * N(s)``. This map is
continuous and, near the road, one-to-one, so :meth:`Road.to_road` and :meth:`Road.to_xy` are exact
inverses (no gaps or overlaps at the vertices, unlike the plain nearest-segment projection, which
leaves fans on the outside of every bend). The tangent heading at ``s`` is the normal rotated by
-90 deg.

Projection (:meth:`Road.to_road`) finds the nearest segment (numpy over all segments, or only over
those within 60 m of an ``s_hint``, found by bisection), then solves for the frame parameter on
it and its two neighbours and keeps the smallest ``|d|``. It makes no assumption on the road's
direction.

Only ``sumolib`` is used (to read the network): this module never talks to a running SUMO.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import math
import os
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from controllers.terminal import cache_root
from platoon_cosim.errors import ScenarioError

__all__ = ["FIT_TOLERANCE", "Road", "RoadPose", "fit_reference_line"]

#: Largest distance of a shape vertex from the fitted reference line [m] (module docstring).
FIT_TOLERANCE = 0.05
#: Spacing of the samples of the fitted curve: the polyline the frame is computed on [m].
_SAMPLE_SPACING = 1.0
#: Segments longer than this get collinear points every :data:`_DENSIFY_STEP` before the fit [m].
_DENSIFY_ABOVE = 40.0
#: Largest spacing of the collinear points added to a long segment [m].
_DENSIFY_STEP = 10.0
#: Bumped when the fit changes: cached fits of an earlier version are not reused.
_FIT_VERSION = 1
#: Spacing of the precomputed curvature table [m].
_KAPPA_GRID = 0.5
#: Shape points closer than this to their predecessor are dropped when shapes are joined [m].
_MIN_POINT_DIST = 1e-3
#: Half-width of the window of segments searched around ``s_hint`` [m].
_HINT_WINDOW = 60.0
#: Lanes of two edges whose widths differ by more than this are not the same road lane [m].
_WIDTH_TOLERANCE = 1e-3

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RoadPose:
    """A pose in road coordinates."""

    s: float  # arc length along the reference line (the spine's centreline) [m]
    d: float  # lateral offset from the reference line, left positive [m]
    psi_rel: float  # heading relative to the reference line's tangent at s, in [-pi, pi] [rad]
    curvature: float  # curvature of the reference line at s, left turn positive [1/m]


@dataclass(frozen=True, slots=True)
class _EdgeLanes:
    """The lanes of one route edge in road coordinates."""

    edge: str  # edge id
    start: float  # s of the spine lane's first point on this edge [m]
    end: float  # s of its last point [m]
    road_lanes: tuple[int, ...]  # road lane of each SUMO lane index (consecutive ints)
    speeds: tuple[float, ...] = ()  # SUMO's speed limit of each SUMO lane index [m/s]
    # length of each SUMO lane's shape over SUMO's length of it (SUMO gives every lane of an edge
    # the edge's length: on a curve the outer lanes are longer than SUMO counts them)
    scales: tuple[float, ...] = ()
    length: float = math.nan  # SUMO's length of the edge (of each of its lanes) [m]


class Road:
    """The geometry of a route: reference line, lanes, frame conversions and curvature.

    Parameters
    ----------
    points
        The reference line (the spine's centreline) as SUMO draws it, an ``(n, 2)`` polyline
        [m], ``n >= 2``, in driving order; the road is the smooth curve fitted to it
        (:func:`fit_reference_line`).
    lane_widths
        Width of each road lane, road lane 0 (rightmost) first [m].
    edges
        The route's edge ids (informative).
    fit_tolerance
        Largest distance of a vertex of ``points`` from the fitted curve [m].
    reference_lane
        The road lane whose centreline ``points`` is (``d = 0``); the other lanes lie beside it,
        side by side by their widths.

    Raises
    ------
    ValueError
        If the polyline has fewer than two distinct points, a lane width is not positive or
        ``reference_lane`` is not one of the lanes.

    Notes
    -----
    Use :meth:`from_net` for a SUMO network; the constructor serves synthetic roads (tests).
    A synthetic road has every lane along its whole length and no SUMO lanes:
    :meth:`road_lane`, :meth:`sumo_lane` and :meth:`edge_at` raise ValueError on it.
    """

    def __init__(
        self,
        points: npt.ArrayLike,
        lane_widths: Sequence[float],
        *,
        edges: Sequence[str] = (),
        fit_tolerance: float = FIT_TOLERANCE,
        reference_lane: int = 0,
        cache: bool = False,
    ) -> None:
        vertices = _dedupe(np.asarray(points, dtype=float).reshape(-1, 2))
        if len(vertices) < 2:
            raise ValueError("the reference line needs at least two distinct points")
        if not fit_tolerance > 0.0:
            raise ValueError(f"fit_tolerance must be positive, got {fit_tolerance}")
        widths = tuple(float(w) for w in lane_widths)
        if not widths or min(widths) <= 0.0:
            raise ValueError(f"lane widths must be positive, got {widths}")
        if not 0 <= reference_lane < len(widths):
            raise ValueError(
                f"reference_lane must be one of the lanes 0..{len(widths) - 1}, "
                f"got {reference_lane}"
            )
        self.edges: tuple[str, ...] = tuple(edges)
        #: ``s`` at which each route edge's spine lane begins [m] (set by :meth:`from_net`).
        self.edge_starts: Mapping[str, float] = MappingProxyType({})
        #: Width of each road lane, rightmost first [m].
        self.lane_widths: tuple[float, ...] = widths
        #: Number of road lanes (places that exist somewhere along the route).
        self.lane_count: int = len(widths)
        #: The road lane of the spine (``d = 0``).
        self.reference_lane: int = int(reference_lane)
        #: Mean lane width [m] (all lanes of the bundled networks are 3.75 m).
        self.lane_width: float = float(np.mean(widths))
        #: The vertices the reference line was fitted to (SUMO's joined shape) [m].
        self.vertices: FloatArray = vertices
        #: Largest distance of a vertex from the fitted curve allowed by the fit [m].
        self.fit_tolerance = float(fit_tolerance)
        pts, kappa = fit_reference_line(vertices, self.fit_tolerance, cache=cache)

        self._p = pts
        seg = pts[1:] - pts[:-1]
        self._seg = seg
        self._len = np.hypot(seg[:, 0], seg[:, 1])
        self._s = np.concatenate(([0.0], np.cumsum(self._len)))
        self.length: float = float(self._s[-1])
        left = np.column_stack((-seg[:, 1], seg[:, 0])) / self._len[:, None]
        normals = np.empty_like(pts)
        normals[0], normals[-1] = left[0], left[-1]
        bis = left[:-1] + left[1:]
        normals[1:-1] = bis / np.hypot(bis[:, 0], bis[:, 1])[:, None]
        self._n = normals
        self._dn = normals[1:] - normals[:-1]
        self._inv_len2 = 1.0 / self._len**2
        self._ax, self._ay = pts[:-1, 0].copy(), pts[:-1, 1].copy()
        self._dx, self._dy = seg[:, 0].copy(), seg[:, 1].copy()
        # plain-float copies for the scalar hot path of to_road
        self._nseg = len(self._len)
        self._sl: list[float] = self._s.tolist()
        self._ll: list[float] = self._len.tolist()
        self._pl: list[tuple[float, float, float, float]] = [
            (float(a[0]), float(a[1]), float(b[0]), float(b[1]))
            for a, b in zip(pts[:-1], seg, strict=True)
        ]
        self._nl: list[tuple[float, float, float, float]] = [
            (float(a[0]), float(a[1]), float(b[0]), float(b[1]))
            for a, b in zip(normals[:-1], self._dn, strict=True)
        ]
        # the fitted curve's own curvature at the samples, on a 0.5 m grid
        grid = np.linspace(0.0, self.length, max(2, math.ceil(self.length / _KAPPA_GRID) + 1))
        self._kappa_l: list[float] = np.interp(grid, self._s, kappa).tolist()
        self._kappa_n = len(grid)
        self._kappa_step = float(grid[1] - grid[0])
        # side by side from the reference lane: the same sums as SUMO's for lane 0 (the old road)
        offsets = [0.0] * self.lane_count
        for j in range(reference_lane + 1, self.lane_count):
            offsets[j] = offsets[j - 1] + 0.5 * (widths[j - 1] + widths[j])
        for j in range(reference_lane - 1, -1, -1):
            offsets[j] = offsets[j + 1] - 0.5 * (widths[j] + widths[j + 1])
        self._offsets = tuple(offsets)
        # the SUMO lanes along the route, in driving order (empty for a synthetic road)
        self._layout: tuple[_EdgeLanes, ...] = ()
        self._layout_starts: list[float] = []
        self._by_edge: dict[str, _EdgeLanes] = {}
        self._spans: tuple[tuple[float, float], ...] = ((0.0, self.length),) * self.lane_count

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_net(
        cls,
        net_file: Path,
        route_edges: Sequence[str],
        *,
        spine_lane: int = 0,
        fit_tolerance: float = FIT_TOLERANCE,
    ) -> Road:
        """Build the road of ``route_edges`` in the SUMO network ``net_file``.

        Parameters
        ----------
        net_file
            A SUMO ``.net.xml``.
        route_edges
            The edges the platoon drives along, in order (consecutive edges must be connected).
            They may differ in lane count (module docstring, "Road lanes").
        spine_lane
            SUMO index, on the first edge, of the lane the reference line starts on (0: the
            rightmost). It must be a through lane: it is followed across every junction.
        fit_tolerance
            See :class:`Road`.

        Returns
        -------
        Road
            The spine's centreline along the edges, joined through the junctions' internal lanes
            (the ``via`` lane of the connection followed; a straight join where there is none),
            with a road lane for every SUMO lane of the route's edges.

        Raises
        ------
        ScenarioError
            If the file cannot be read, an edge is unknown or internal, two consecutive edges
            are not connected, ``spine_lane`` is not a lane of the first edge, the spine lane
            ends or merges before the route does (no laterally continuous connection into the
            next edge), or two lanes at the same place differ in width by more than 1 mm.

        Notes
        -----
        At a junction, of the spine lane's connections into the next edge those whose target
        lane starts laterally continuous with the spine lane's end (less than half a lane width
        to its side, measured across the chord between the two lanes' directions) are kept and
        the one whose target lane starts nearest to the spine lane's end is followed. With a
        constant lane count and ``spine_lane=0`` this is the connection 0 -> 0, as before.
        """
        import sumolib  # only here: the rest of the module is plain geometry

        path = Path(net_file)
        edges = tuple(route_edges)
        if not edges:
            raise ScenarioError(path, "route_edges", "the route has no edges")
        if not path.is_file():
            raise ScenarioError(path, "", "the network file does not exist")
        try:
            net = sumolib.net.readNet(str(path), withInternal=True)
        except Exception as e:  # sumolib raises plain Exceptions / SAX errors
            raise ScenarioError(path, "", f"cannot read the SUMO network: {e}") from e
        sumo_edges = []
        for eid in edges:
            if not net.hasEdge(eid):
                raise ScenarioError(path, "route_edges", f"edge {eid!r} is not in the network")
            edge = net.getEdge(eid)
            if edge.getFunction() == "internal":
                raise ScenarioError(path, "route_edges", f"edge {eid!r} is an internal edge")
            sumo_edges.append(edge)
        first = sumo_edges[0]
        if not 0 <= spine_lane < first.getLaneNumber():
            raise ScenarioError(
                path,
                "spine_lane",
                f"{spine_lane} is not a lane of the first edge {first.getID()!r} "
                f"(lanes 0..{first.getLaneNumber() - 1})",
            )
        # the spine: one through lane per edge, and the pieces of its centreline
        spine = [first.getLane(spine_lane)]
        pieces: list[list[tuple[float, float]]] = [_shape(spine[0])]
        for prev, edge in itertools.pairwise(sumo_edges):
            if edge not in prev.getOutgoing():
                raise ScenarioError(
                    path,
                    "route_edges",
                    f"edge {edge.getID()!r} does not follow {prev.getID()!r} in the network",
                )
            conn = _through_connection(path, spine[-1], edge)
            spine.append(conn.getToLane())
            pieces.append(_via_shape(net, conn))
            pieces.append(_shape(spine[-1]))
        widths, reference, per_edge = _road_lanes(path, sumo_edges, spine)
        road = cls(
            [p for piece in pieces for p in piece],
            widths,
            edges=edges,
            fit_tolerance=fit_tolerance,
            reference_lane=reference,
            cache=True,
        )
        # s of each spine lane's ends: projected, with the raw polyline's length as a hint
        raw_s = 0.0
        last: tuple[float, float] | None = None
        ends: list[tuple[float, float]] = []
        for k, piece in enumerate(pieces):
            s_first = raw_s
            for i, p in enumerate(piece):
                if last is not None:
                    raw_s += math.hypot(p[0] - last[0], p[1] - last[1])
                last = p
                if i == 0:
                    s_first = raw_s
            if k % 2 == 0:  # an edge's spine lane (the odd pieces are junctions)
                (x0, y0), (x1, y1) = piece[0], piece[-1]
                ends.append(
                    (
                        road.to_road(x0, y0, 0.0, s_hint=s_first).s,
                        road.to_road(x1, y1, 0.0, s_hint=raw_s).s,
                    )
                )
        road._set_layout(
            tuple(
                _EdgeLanes(
                    eid,
                    start,
                    end,
                    lanes,
                    tuple(float(lane.getSpeed()) for lane in edge.getLanes()),
                    tuple(_length_scale(lane) for lane in edge.getLanes()),
                    float(edge.getLength()),
                )
                for eid, (start, end), lanes, edge in zip(
                    edges, ends, per_edge, sumo_edges, strict=True
                )
            )
        )
        return road

    def _set_layout(self, layout: tuple[_EdgeLanes, ...]) -> None:
        """Attach the SUMO lanes of the route's edges (``layout`` in driving order)."""
        self._layout = layout
        self._layout_starts = [e.start for e in layout]
        self._by_edge = {}
        for e in layout:
            self._by_edge.setdefault(e.edge, e)
        self.edge_starts = MappingProxyType({e.edge: e.start for e in self._by_edge.values()})
        spans = []
        for j in range(self.lane_count):
            on = [e for e in layout if j in e.road_lanes]
            spans.append((min(e.start for e in on), max(e.end for e in on)))
        self._spans = tuple(spans)

    # ------------------------------------------------------------------ lanes
    def lane_offsets(self) -> list[float]:
        """Offset ``d`` of each road lane's centreline from the reference line [m].

        Returns
        -------
        list of float
            Road lane 0 (the rightmost place anywhere on the route) first;
            ``offsets[reference_lane] == 0`` and ``offsets[j] = offsets[j-1] + (w[j-1] + w[j])
            / 2``. With the spine on the rightmost lane (a constant lane count and
            ``spine_lane=0``) ``offsets[0] == 0``; lanes right of the spine are negative.
        """
        return list(self._offsets)

    def boundaries(self) -> tuple[float, float]:
        """Offsets ``d`` of the right and the left edge of the carriageway [m] (for (23)).

        Returns
        -------
        tuple of float
            The widest extent over the whole road: the right edge of road lane 0 and the left
            edge of the last road lane, wherever along the route they are.
            :meth:`boundaries_at` gives the edges at one ``s``.
        """
        return (
            self._offsets[0] - 0.5 * self.lane_widths[0],
            self._offsets[-1] + 0.5 * self.lane_widths[-1],
        )

    def boundaries_at(self, s: float) -> tuple[float, float]:
        """Offsets ``d`` of the right and the left edge of the carriageway at ``s`` [m] (23).

        Parameters
        ----------
        s
            Arc length [m]; in a junction the lanes of the edge before it count, beyond the road
            those of the first/last edge.

        Returns
        -------
        tuple of float
            The right edge of the rightmost and the left edge of the leftmost road lane of
            :meth:`lanes_at` ``(s)``.
        """
        lanes = self.lanes_at(s)
        lo, hi = lanes[0], lanes[-1]
        return (
            self._offsets[lo] - 0.5 * self.lane_widths[lo],
            self._offsets[hi] + 0.5 * self.lane_widths[hi],
        )

    def lane_of(self, d: float, s: float | None = None) -> int:
        """Index of the road lane whose centreline is nearest to offset ``d``.

        Parameters
        ----------
        d
            Lateral offset, left positive [m].
        s
            If given, only the road lanes that exist at ``s`` (:meth:`lanes_at`) are candidates.

        Returns
        -------
        int
            The road lane (clamped to the road: beyond its edges, the outermost lane).
        """
        lanes = range(self.lane_count) if s is None else self.lanes_at(s)
        return min(lanes, key=lambda j: abs(d - self._offsets[j]))

    def lanes_at(self, s: float) -> tuple[int, ...]:
        """The road lanes that exist at ``s``.

        Parameters
        ----------
        s
            Arc length [m]; in a junction the lanes of the edge before it count, beyond the road
            those of the first/last edge.

        Returns
        -------
        tuple of int
            Consecutive road lanes, rightmost first (all of them on a synthetic road).
        """
        if not self._layout:
            return tuple(range(self.lane_count))
        return self._layout[self._edge_index(s)].road_lanes

    def lane_span(self, road_lane: int) -> tuple[float, float]:
        """The ``s`` interval where ``road_lane`` exists [m].

        Parameters
        ----------
        road_lane
            A road lane, ``0 <= road_lane < lane_count``.

        Returns
        -------
        tuple of float
            From the start of the first edge that has the lane to the end of the last one (the
            ends of the spine lane on those edges, as in :attr:`edge_starts`), e.g. the one edge
            of an acceleration lane. It assumes that a road lane exists on one contiguous
            stretch: a lane that ends and comes back at the same place (two on-ramps in a row)
            gets one span over both, gap included (:meth:`lanes_at` is exact). The junction
            after the last edge is outside the span although :meth:`lanes_at` counts it to that
            edge.

        Raises
        ------
        ValueError
            If ``road_lane`` is not a road lane.
        """
        self._check_road_lane(road_lane)
        return self._spans[road_lane]

    def edge_span(self, edge_id: str) -> tuple[float, float]:
        """The ``s`` interval of route edge ``edge_id`` (its spine lane's ends) [m].

        Raises
        ------
        ValueError
            If the edge is not on the route, or the road was not built from a network.
        """
        e = self._edge_lanes(edge_id)
        return e.start, e.end

    def sumo_lane_count(self, edge_id: str) -> int:
        """How many lanes SUMO's edge ``edge_id`` (of the route) has.

        Raises
        ------
        ValueError
            If the edge is not on the route, or the road was not built from a network.
        """
        return len(self._edge_lanes(edge_id).road_lanes)

    def road_lane(self, edge_id: str, sumo_index: int) -> int:
        """The road lane of SUMO's lane ``{edge_id}_{sumo_index}``.

        Parameters
        ----------
        edge_id
            An edge of the route.
        sumo_index
            SUMO's lane index on that edge (0: rightmost).

        Returns
        -------
        int
            The road lane (the same for the lanes of successive edges at the same place).

        Raises
        ------
        ValueError
            If the edge is not on the route, the index is not one of its lanes, or the road was
            not built from a network.
        """
        lanes = self._edge_lanes(edge_id).road_lanes
        if not 0 <= sumo_index < len(lanes):
            raise ValueError(
                f"edge {edge_id!r} has lanes 0..{len(lanes) - 1}, there is no lane {sumo_index}"
            )
        return lanes[sumo_index]

    def sumo_lane(self, s: float, road_lane: int) -> tuple[str, int] | None:
        """The route edge at ``s`` and SUMO's index of ``road_lane`` on it.

        Parameters
        ----------
        s
            Arc length [m]; in a junction the edge before it counts (:meth:`edge_at`).
        road_lane
            A road lane, ``0 <= road_lane < lane_count``.

        Returns
        -------
        tuple of (str, int) or None
            ``(edge_id, sumo_index)``, or None if that road lane does not exist at ``s``.

        Raises
        ------
        ValueError
            If ``road_lane`` is not a road lane or the road was not built from a network.
        """
        self._check_road_lane(road_lane)
        entry = self._layout[self._edge_index(s)]
        index = road_lane - entry.road_lanes[0]
        return (entry.edge, index) if 0 <= index < len(entry.road_lanes) else None

    def speed_limit(self, s: float, road_lane: int | None = None) -> float:
        """SUMO's speed limit at ``s`` (the network's lane ``speed``) [m/s].

        Parameters
        ----------
        s
            Arc length [m]; in a junction the edge before it counts (:meth:`edge_at`).
        road_lane
            A road lane: the limit of SUMO's lane at that place; None (or a road lane that does
            not exist at ``s``): the lowest limit of the lanes at ``s``.

        Returns
        -------
        float
            The limit over the ground [m/s]: SUMO's, which SUMO measures along its length of
            the lane, times :meth:`speed_scale` (on the outer lane of a curve a vehicle at SUMO's
            limit covers more ground than the limit says: 0.75 % on the bundled 500 m curve);
            ``inf`` on a synthetic road (no network, no limit).
        """
        if not self._layout:
            return math.inf
        entry = self._layout[self._edge_index(s)]
        if not entry.speeds:
            return math.inf
        ground = [v * k for v, k in zip(entry.speeds, entry.scales, strict=True)]
        if road_lane is not None:
            index = road_lane - entry.road_lanes[0]
            if 0 <= index < len(ground):
                return ground[index]
        return min(ground)

    def speed_scale(self, edge_id: str, sumo_index: int) -> float:
        """Geometric speed over SUMO's speed on lane ``{edge_id}_{sumo_index}``.

        SUMO gives every lane of an edge the edge's length and moves a vehicle along a lane by
        its speed in that length, so on a curve a vehicle on an outer lane covers more ground
        than its speed says: on lane 0 of the bundled 500 m curve (radius 503.75 m) 0.75 % more.
        The controllers measure along the road's geometry, so a SUMO-driven vehicle's speed is
        read as ``speed * speed_scale``.

        Parameters
        ----------
        edge_id
            The edge the vehicle is on (an internal or unknown edge: 1).
        sumo_index
            SUMO's lane index on it.

        Returns
        -------
        float
            The length of the lane's shape over SUMO's length of the lane (1 where unknown).
        """
        entry = self._by_edge.get(edge_id)
        if entry is None or not 0 <= sumo_index < len(entry.scales):
            return 1.0
        return entry.scales[sumo_index]

    def s_at(self, edge_id: str, lane_position: float) -> float | None:
        """``s`` [m] of SUMO's ``lane_position`` [m] on any lane of route edge ``edge_id``.

        SUMO measures every lane of an edge in the edge's length; the same share of the spine
        lane's length on that edge is ``s``, without a projection (cheap enough for every
        vehicle). None for an edge off the route (an internal one: inside a junction).
        """
        entry = self._by_edge.get(edge_id)
        if entry is None:  # a road without SUMO's lanes (the plant world's): its edges' starts
            start = self.edge_starts.get(edge_id)
            return None if start is None else start + lane_position
        return entry.start + (entry.end - entry.start) * lane_position / entry.length

    def edge_at(self, s: float) -> str:
        """The route edge at ``s``: the last one whose spine lane starts at or before ``s``.

        Parameters
        ----------
        s
            Arc length [m]; a junction counts to the edge before it, ``s < 0`` to the first.

        Returns
        -------
        str
            The edge id.

        Raises
        ------
        ValueError
            If the road was not built from a network.
        """
        return self._layout[self._edge_index(s)].edge

    # ------------------------------------------------------------------ frames
    def curvature(self, s: float) -> float:
        """Curvature of the reference line at ``s`` [1/m], left turn positive.

        The fitted curve's exact curvature (module docstring), linearly interpolated on a 0.5 m
        grid; ``s`` outside ``[0, length]`` is clamped.
        """
        u = min(max(s, 0.0), self.length) / self._kappa_step
        i = min(int(u), self._kappa_n - 2)
        f = u - i
        return (1.0 - f) * self._kappa_l[i] + f * self._kappa_l[i + 1]

    def to_xy(self, s: float, d: float) -> tuple[float, float, float]:
        """The point at ``(s, d)`` and the tangent heading there.

        Parameters
        ----------
        s
            Arc length [m]; beyond ``[0, length]`` the first/last segment is extended.
        d
            Lateral offset, left positive [m].

        Returns
        -------
        tuple of float
            ``x, y`` [m] and the reference line's heading at ``s`` [rad from +x, CCW].
        """
        k = min(max(bisect.bisect_right(self._sl, s) - 1, 0), self._nseg - 1)
        t = (s - self._sl[k]) / self._ll[k]
        px, py, dx, dy = self._pl[k]
        nx, ny = self._unit_normal(k, t)
        return px + t * dx + d * nx, py + t * dy + d * ny, math.atan2(-nx, ny)

    def to_road(self, x: float, y: float, psi: float, *, s_hint: float | None = None) -> RoadPose:
        """Road coordinates of the point ``(x, y)`` with heading ``psi``.

        Parameters
        ----------
        x, y
            The point (a vehicle's centre of gravity) [m].
        psi
            Its heading [rad from +x, CCW].
        s_hint
            An estimate of ``s`` (e.g. the last step's): only the segments within 60 m of it are
            searched (found by bisection). Without it, all segments are.

        Returns
        -------
        RoadPose
            ``s``, ``d`` (exact inverse of :meth:`to_xy`), ``psi_rel`` wrapped to [-pi, pi] and the
            curvature at ``s``.
        """
        nseg = self._nseg
        nearest = -1
        if s_hint is not None:
            lo = max(0, bisect.bisect_right(self._sl, s_hint - _HINT_WINDOW) - 1)
            hi = min(nseg, bisect.bisect_left(self._sl, s_hint + _HINT_WINDOW) + 1)
            if hi > lo:
                nearest = self._nearest_segment(x, y, lo, hi)
                # nearest at the window's edge (not the road's): the hint was off, search all
                if (nearest == lo and lo > 0) or (nearest == hi - 1 and hi < nseg):
                    nearest = -1
        if nearest < 0:
            nearest = self._nearest_segment(x, y, 0, nseg)
        # _frame_parameter, _unit_normal and _offset inlined (the same operations): this runs for
        # every vehicle near the platoon at every step
        best: tuple[float, int, float, float, float, float] | None = None  # |d|, k, t, d, n
        pl, nl = self._pl, self._nl
        for k in range(max(0, nearest - 1), min(nseg, nearest + 2)):
            px, py, dx, dy = pl[k]
            nx, ny, dnx, dny = nl[k]
            qx, qy = x - px, y - py
            qa = -(dx * dny - dy * dnx)
            qb = (qx * dny - qy * dnx) - (dx * ny - dy * nx)
            qc = qx * ny - qy * nx
            if abs(qa) < 1e-12 * max(1.0, abs(qb)):
                if qb == 0.0:
                    continue
                t = -qc / qb
            else:
                disc = qb * qb - 4.0 * qa * qc
                if disc < 0.0:
                    continue
                q = -0.5 * (qb + math.copysign(math.sqrt(disc), qb))  # stable pair of roots
                t = q / qa
                if q != 0.0:  # the root nearest to [0, 1] (the first on a tie)
                    t2 = qc / q
                    if max(0.0, -t2, t2 - 1.0) < max(0.0, -t, t - 1.0):
                        t = t2
            if (t < -1e-9 and k > 0) or (t > 1.0 + 1e-9 and k < nseg - 1):
                continue
            tc = min(max(t, 0.0), 1.0)
            nx, ny = nx + tc * dnx, ny + tc * dny
            norm = math.hypot(nx, ny)
            nx, ny = nx / norm, ny / norm
            d = (x - px - t * dx) * nx + (y - py - t * dy) * ny
            if best is None or abs(d) < best[0]:
                best = (abs(d), k, t, d, nx, ny)
        if best is None:  # degenerate geometry: plain projection on the nearest segment
            k = nearest
            px, py, dx, dy = self._pl[k]
            t = min(max(((x - px) * dx + (y - py) * dy) / self._ll[k] ** 2, 0.0), 1.0)
            nx, ny = self._unit_normal(k, t)
            best = (0.0, k, t, self._offset(k, t, x, y), nx, ny)
        _, k, t, d, nx, ny = best
        s = self._sl[k] + t * self._ll[k]
        heading = math.atan2(-nx, ny)
        return RoadPose(s, d, math.remainder(psi - heading, math.tau), self.curvature(s))

    # ------------------------------------------------------------------ internals
    def _edge_index(self, s: float) -> int:
        """Index in the layout of the edge at ``s`` (a junction counts to the edge before)."""
        if not self._layout:
            raise ValueError("the road was not built from a SUMO network: it has no SUMO lanes")
        return max(0, bisect.bisect_right(self._layout_starts, s) - 1)

    def _edge_lanes(self, edge_id: str) -> _EdgeLanes:
        """The layout entry of ``edge_id`` (its first visit)."""
        if not self._layout:
            raise ValueError("the road was not built from a SUMO network: it has no SUMO lanes")
        entry = self._by_edge.get(edge_id)
        if entry is None:
            raise ValueError(f"edge {edge_id!r} is not on the route {list(self.edges)}")
        return entry

    def _check_road_lane(self, road_lane: int) -> None:
        """Raise ValueError unless ``road_lane`` is one of the road lanes."""
        if not 0 <= road_lane < self.lane_count:
            raise ValueError(
                f"road lane {road_lane} does not exist: the road has lanes 0..{self.lane_count - 1}"
            )

    def _nearest_segment(self, x: float, y: float, lo: int, hi: int) -> int:
        """Index of the segment in ``[lo, hi)`` nearest to ``(x, y)``."""
        if hi - lo <= 24:  # few segments: plain Python beats numpy's call overhead
            best_k, best_r = lo, math.inf
            for k in range(lo, hi):
                px, py, dx, dy = self._pl[k]
                qx, qy = x - px, y - py
                t = min(max((qx * dx + qy * dy) / self._ll[k] ** 2, 0.0), 1.0)
                r = (qx - t * dx) ** 2 + (qy - t * dy) ** 2
                if r < best_r:
                    best_k, best_r = k, r
            return best_k
        sdx, sdy = self._dx[lo:hi], self._dy[lo:hi]
        vx, vy = x - self._ax[lo:hi], y - self._ay[lo:hi]
        tv = np.clip((vx * sdx + vy * sdy) * self._inv_len2[lo:hi], 0.0, 1.0)
        rx, ry = vx - tv * sdx, vy - tv * sdy
        return lo + int(np.argmin(rx * rx + ry * ry))

    def _unit_normal(self, k: int, t: float) -> tuple[float, float]:
        """Unit normal of the frame on segment ``k`` at parameter ``t`` (clamped to [0, 1])."""
        tc = min(max(t, 0.0), 1.0)
        nx, ny, dnx, dny = self._nl[k]
        nx, ny = nx + tc * dnx, ny + tc * dny
        norm = math.hypot(nx, ny)
        return nx / norm, ny / norm

    def _offset(self, k: int, t: float, x: float, y: float) -> float:
        """``d`` of ``(x, y)`` along the frame normal at parameter ``t`` of segment ``k``."""
        px, py, dx, dy = self._pl[k]
        nx, ny = self._unit_normal(k, t)
        return (x - px - t * dx) * nx + (y - py - t * dy) * ny

    def _frame_parameter(self, k: int, x: float, y: float) -> float | None:
        """Parameter ``t`` on segment ``k`` whose frame normal passes through ``(x, y)``.

        Solves ``cross(p - A - t D, n_a + t (n_b - n_a)) = 0``, a quadratic in ``t``, and returns
        the root nearest to [0, 1], or None if there is no real root.
        """
        px, py, dx, dy = self._pl[k]
        nx, ny, dnx, dny = self._nl[k]
        qx, qy = x - px, y - py
        qa = -(dx * dny - dy * dnx)
        qb = (qx * dny - qy * dnx) - (dx * ny - dy * nx)
        qc = qx * ny - qy * nx
        if abs(qa) < 1e-12 * max(1.0, abs(qb)):
            return None if qb == 0.0 else -qc / qb
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return None
        q = -0.5 * (qb + math.copysign(math.sqrt(disc), qb))  # stable pair of roots
        roots = [q / qa] + ([qc / q] if q != 0.0 else [])
        return min(roots, key=lambda r: max(0.0, -r, r - 1.0))


def fit_reference_line(
    vertices: npt.ArrayLike, tolerance: float = FIT_TOLERANCE, *, cache: bool = False
) -> tuple[FloatArray, FloatArray]:
    """The smooth curve fitted to a polyline's vertices, sampled, and its curvature (module docs).

    Parameters
    ----------
    vertices
        An ``(n, 2)`` polyline [m], ``n >= 2`` distinct points in order (SUMO's lane shape).
    tolerance
        Largest distance of a vertex from the curve [m].
    cache
        Read and write the fit in the disk cache (``$PLATOON_COSIM_CACHE/road`` or
        ``~/.cache/platoon-cosim/road``), keyed by the vertices, the tolerance and the fit's
        version; a damaged entry is fitted anew.

    Returns
    -------
    points : ndarray
        The curve sampled every :data:`_SAMPLE_SPACING` or less, ``(m, 2)`` [m]; the first and
        last samples are the curve's ends.
    kappa : ndarray
        Its curvature at the samples, left turn positive [1/m].
    """
    pts = np.ascontiguousarray(vertices, dtype=float).reshape(-1, 2)
    path = None
    if cache:
        digest = hashlib.sha256(pts.tobytes())
        digest.update(f"{tolerance!r}/{_FIT_VERSION}/{_SAMPLE_SPACING!r}".encode())
        path = cache_root() / "road" / f"{digest.hexdigest()[:32]}.npz"
        try:
            with np.load(path) as entry:
                points, kappa = entry["points"], entry["kappa"]
            if points.ndim == 2 and points.shape[1] == 2 and kappa.shape == (len(points),):
                return points, kappa
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass
    points, kappa = _fit(pts, tolerance)
    if path is not None:
        _write_npz(path, points=points, kappa=kappa)
    return points, kappa


def _fit(vertices: FloatArray, tolerance: float) -> tuple[FloatArray, FloatArray]:
    """:func:`fit_reference_line` without the cache."""
    from scipy.interpolate import make_smoothing_spline  # only on a cache miss (0.4 s import)

    chord = vertices[-1] - vertices[0]
    length = math.hypot(chord[0], chord[1])
    if length > 0.0:
        off = (vertices[:, 0] - vertices[0, 0]) * chord[1] - (
            vertices[:, 1] - vertices[0, 1]
        ) * chord[0]
        along = (vertices - vertices[0]) @ chord
        if np.max(np.abs(off)) <= 1e-9 * length and np.all(np.diff(along) > 0.0):
            # a straight line (to rounding) is its own fit, exactly
            n = max(2, math.ceil(length / _SAMPLE_SPACING) + 1)
            t = np.linspace(0.0, 1.0, n)[:, None]
            return vertices[0] + t * chord, np.zeros(n)
    data = _densify(vertices, _DENSIFY_ABOVE, _DENSIFY_STEP)
    while len(data) < 5:  # the spline needs five points: halve the longest segment
        k = int(np.argmax(np.hypot(*np.diff(data, axis=0).T)))
        data = np.insert(data, k + 1, 0.5 * (data[k] + data[k + 1]), axis=0)
    origin = data.mean(axis=0)  # centred coordinates: better conditioned
    xy = data - origin
    u = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))))

    def spline(log_lam: float) -> tuple[Any, Any, float]:
        lam = 10.0**log_lam
        fx = make_smoothing_spline(u, xy[:, 0], lam=lam)
        fy = make_smoothing_spline(u, xy[:, 1], lam=lam)
        worst = float(np.max(np.hypot(fx(u) - xy[:, 0], fy(u) - xy[:, 1])))
        return fx, fy, worst

    # the largest penalty that keeps every vertex within the tolerance; a polyline that is
    # straight within the tolerance everywhere gets the straightest curve tried
    lo, hi = -6.0, 6.0  # beyond 1e6 m^3 the fit loses digits (1e-9 m at 6 km)
    best = spline(lo)
    top = spline(hi)
    if top[2] <= tolerance:
        best = top
    else:
        while hi - lo > 0.02:
            mid = 0.5 * (lo + hi)
            trial = spline(mid)
            if trial[2] <= tolerance:
                lo, best = mid, trial
            else:
                hi = mid
    fx, fy, _ = best
    n = max(2, math.ceil(u[-1] / _SAMPLE_SPACING) + 1)
    uu = np.linspace(0.0, u[-1], n)
    dx, dy = fx(uu, 1), fy(uu, 1)
    ddx, ddy = fx(uu, 2), fy(uu, 2)
    kappa = (dx * ddy - dy * ddx) / np.hypot(dx, dy) ** 3
    points = np.column_stack((fx(uu), fy(uu))) + origin
    return points, kappa


def _densify(points: FloatArray, above: float, step: float) -> FloatArray:
    """Collinear points every ``step`` or less on every segment longer than ``above``."""
    out = [points[0]]
    for a, b in itertools.pairwise(points):
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        if length > above:
            k = math.ceil(length / step)
            out.extend(a + (b - a) * (i / k) for i in range(1, k))
        out.append(b)
    return np.array(out, dtype=float)


def _write_npz(path: Path, points: FloatArray, kappa: FloatArray) -> None:
    """Write a cache entry atomically; a read-only cache is silently skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, points=points, kappa=kappa)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home must not stop a run: the fit is simply not cached


def _dedupe(points: FloatArray) -> FloatArray:
    """Drop points closer than ``_MIN_POINT_DIST`` to the previous kept point."""
    if len(points) == 0:
        return points
    keep = [points[0]]
    for pt in points[1:]:
        if math.hypot(pt[0] - keep[-1][0], pt[1] - keep[-1][1]) >= _MIN_POINT_DIST:
            keep.append(pt)
    return np.array(keep, dtype=float)


def _shape(lane: Any) -> list[tuple[float, float]]:
    """A sumolib lane's shape as ``(x, y)`` points [m]."""
    return [(float(x), float(y)) for x, y, *_ in lane.getShape()]


def _direction(shape: list[tuple[float, float]], *, at_end: bool) -> tuple[float, float]:
    """Unit direction of ``shape`` at its end (``at_end``) or at its start."""
    pts = shape[::-1] if at_end else shape
    (ax, ay) = pts[0]
    for bx, by in pts[1:]:
        length = math.hypot(bx - ax, by - ay)
        if length >= _MIN_POINT_DIST:
            ux, uy = (bx - ax) / length, (by - ay) / length
            return (-ux, -uy) if at_end else (ux, uy)
    return 1.0, 0.0  # a degenerate lane: any direction


def _through_connection(path: Path, lane: Any, edge: Any) -> Any:
    """The connection along which the spine goes on from ``lane`` into ``edge``.

    Of the connections of ``lane`` into ``edge``, those whose target lane starts laterally
    continuous with ``lane``'s end are candidates: the offset of the target's start across the
    chord direction (the bisector of the two lanes' directions there, so that a bend through the
    junction does not count) is less than half the lanes' mean width. The candidate whose target
    starts nearest to ``lane``'s end wins.

    Raises
    ------
    ScenarioError
        If ``lane`` has no connection into ``edge`` (it ends) or none that is laterally
        continuous (it merges into a lane beside it).
    """
    conns = [c for c in lane.getOutgoing() if c.getToLane().getEdge() is edge]
    where = (
        f"the spine lane {lane.getID()!r} (edge {lane.getEdge().getID()!r}) "
        f"does not continue into edge {edge.getID()!r}"
    )
    fix = "the spine must be a through lane: choose another spine_lane or route"
    if not conns:
        raise ScenarioError(path, "spine_lane", f"{where}: it ends (no connection); {fix}")
    end = _shape(lane)
    ex, ey = end[-1]
    tx, ty = _direction(end, at_end=True)
    best: tuple[float, Any] | None = None  # (distance [m], connection)
    for conn in conns:
        to = conn.getToLane()
        start = _shape(to)
        sx, sy = start[0]
        ux, uy = _direction(start, at_end=False)
        cx, cy = tx + ux, ty + uy
        norm = math.hypot(cx, cy)
        if norm < 1e-9:  # the target runs backwards
            continue
        lateral = abs(cx * (sy - ey) - cy * (sx - ex)) / norm  # [m]
        if lateral >= 0.25 * (lane.getWidth() + to.getWidth()):
            continue
        gap = math.hypot(sx - ex, sy - ey)
        if best is None or gap < best[0]:
            best = (gap, conn)
    if best is None:
        targets = ", ".join(repr(c.getToLane().getID()) for c in conns)
        raise ScenarioError(
            path,
            "spine_lane",
            f"{where}: its connections lead to {targets}, beside it (it merges); {fix}",
        )
    return best[1]


def _road_lanes(
    path: Path, edges: Sequence[Any], spine: Sequence[Any]
) -> tuple[list[float], int, list[tuple[int, ...]]]:
    """Group the lanes of ``edges`` by lateral place relative to the ``spine`` lane of each.

    Returns
    -------
    tuple
        The width of each road lane (rightmost first) [m], the road lane of the spine, and the
        road lane of each SUMO lane of each edge.

    Raises
    ------
    ScenarioError
        If two lanes at the same place differ in width by more than 1 mm, or the lanes of an
        edge do not fall on distinct neighbouring places.
    """
    # (offset from the spine [m], width [m], position on the route, SUMO index)
    items: list[tuple[float, float, int, int]] = []
    for pos, (edge, spine_lane) in enumerate(zip(edges, spine, strict=True)):
        n, k = edge.getLaneNumber(), spine_lane.getIndex()
        w = [float(edge.getLane(j).getWidth()) for j in range(n)]
        off = [0.0] * n  # side by side, as SUMO lays them
        for j in range(k + 1, n):
            off[j] = off[j - 1] + 0.5 * (w[j - 1] + w[j])
        for j in range(k - 1, -1, -1):
            off[j] = off[j + 1] - 0.5 * (w[j] + w[j + 1])
        items.extend((off[j], w[j], pos, j) for j in range(n))
    items.sort()
    places: list[list[tuple[float, float, int, int]]] = []
    for item in items:  # a new place where the offset leaves the place's first by half a width
        if places and item[0] - places[-1][0][0] < 0.5 * min(item[1], places[-1][0][1]):
            places[-1].append(item)
        else:
            places.append([item])
    widths: list[float] = []
    road_lane: dict[tuple[int, int], int] = {}
    for r, place in enumerate(places):
        first = min(place, key=lambda it: (it[2], it[3]))  # the first edge along the route
        widths.append(first[1])
        for _, width, pos, j in place:
            if abs(width - first[1]) > _WIDTH_TOLERANCE:
                raise ScenarioError(
                    path,
                    "route_edges",
                    f"lane {j} of edge {edges[pos].getID()!r} is {width:g} m wide, lane {first[3]} "
                    f"of edge {edges[first[2]].getID()!r} at the same place {first[1]:g} m: "
                    "the route must keep its lane widths",
                )
            road_lane[pos, j] = r
    per_edge = []
    for pos, edge in enumerate(edges):
        lanes = tuple(road_lane[pos, j] for j in range(edge.getLaneNumber()))
        if any(b != a + 1 for a, b in itertools.pairwise(lanes)):
            raise ScenarioError(
                path,
                "route_edges",
                f"the lanes of edge {edge.getID()!r} do not fall on distinct neighbouring places "
                f"(road lanes {lanes}): their widths are inconsistent with the other edges'",
            )
        per_edge.append(lanes)
    return widths, road_lane[0, spine[0].getIndex()], per_edge


def _length_scale(lane: Any) -> float:
    """A sumolib lane's shape length over SUMO's length of it (1 for a degenerate lane)."""
    shape = _shape(lane)
    drawn = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(shape))
    length = float(lane.getLength())
    return drawn / length if length > 0.0 and drawn > 0.0 else 1.0


def _via_shape(net: Any, conn: Any) -> list[tuple[float, float]]:
    """Shape of the internal lane(s) of the connection ``conn`` ([] if there are none)."""
    shape: list[tuple[float, float]] = []
    to_lane = conn.getToLane()
    via_id = conn.getViaLaneID()
    seen = set()
    while via_id and via_id not in seen:
        seen.add(via_id)
        via = net.getLane(via_id)
        shape.extend(_shape(via))
        nxt = [c for c in via.getOutgoing() if c.getToLane() is not to_lane]
        internal = [c for c in nxt if c.getToLane().getEdge().getFunction() == "internal"]
        via_id = internal[0].getToLane().getID() if internal else ""
    return shape
