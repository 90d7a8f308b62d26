"""Road coordinates of a SUMO route: arc length, lateral offset, relative heading, curvature.

The **reference line** is the centreline of lane 0 (SUMO's rightmost lane) along the edges a
platoon drives, joined through the internal (junction) lanes between them. A point is described
by ``(s, d)``: ``s`` the arc length along the reference line [m], ``d`` the offset to its left
[m] (left positive, so lane ``j`` lies at ``d ~ j * lane_width``).

The frame is a *smooth* one on the reference polyline: each vertex carries the unit bisector of
the normals of its two segments, and inside a segment the normal is interpolated linearly between
the two vertex normals (then normalised). A point ``(s, d)`` is ``P(s) + d * N(s)``. This map is
continuous and, near the road, one-to-one, so :meth:`Road.to_road` and :meth:`Road.to_xy` are exact
inverses (no gaps or overlaps at the vertices, unlike the plain nearest-segment projection, which
leaves fans on the outside of every bend); on straight segments it is the usual perpendicular
projection. The tangent heading at ``s`` is the normal rotated by -90 deg, so it varies
continuously along a bend instead of jumping at every shape point. Segments longer than 10 m get
two extra (collinear) points 5 m from their ends, so that the normal turns within 5 m of a vertex
and not along a whole kilometre-long straight.

Projection (:meth:`Road.to_road`) finds the nearest segment (numpy over all segments, or only over
those within 60 m of an ``s_hint``, found by bisection), then solves for the frame parameter on
it and its two neighbours and keeps the smallest ``|d|``. It makes no assumption on the road's
direction. Cost: ~20 us with a hint, ~50 us without on the curved network (350 segments).

Curvature is a moving average of the polyline's heading over a window of
:data:`CURVATURE_WINDOW` metres (25 m): ``kappa(s) = (h(s + w/2) - h(s - w/2)) / w`` with ``h`` the
heading, interpolated linearly between segment midpoints. On a straight it is exactly 0, inside an
arc of radius R it is 1/R (to O(step angle^2)), and a step from straight to arc becomes a 25 m ramp
(a clothoid-like transition), smooth enough for gamma_des = v * kappa (13b). It is precomputed on
a 0.5 m grid. The curvature is the reference line's (lane 0); a lane at offset d has 1/(R - d).

Only ``sumolib`` is used (to read the network): this module never talks to a running SUMO.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from platoon_cosim.errors import ScenarioError

__all__ = ["CURVATURE_WINDOW", "Road", "RoadPose"]

#: Length of the moving window over which the curvature is averaged [m].
CURVATURE_WINDOW = 25.0
#: Spacing of the precomputed curvature table [m].
_KAPPA_GRID = 0.5
#: Shape points closer than this to their predecessor are dropped when shapes are joined [m].
_MIN_POINT_DIST = 1e-3
#: Half-width of the window of segments searched around ``s_hint`` [m].
_HINT_WINDOW = 60.0
#: Segments longer than twice this get extra (collinear) points this far from their ends, so that
#: the frame's normal turns from one segment's to the next within this distance of the vertex [m].
_NORMAL_BLEND = 5.0

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RoadPose:
    """A pose in road coordinates."""

    s: float  # arc length along the reference line (lane 0's centreline) [m]
    d: float  # lateral offset from the reference line, left positive [m]
    psi_rel: float  # heading relative to the reference line's tangent at s, in [-pi, pi] [rad]
    curvature: float  # curvature of the reference line at s, left turn positive [1/m]


class Road:
    """The geometry of a route: reference line, lanes, frame conversions and curvature.

    Parameters
    ----------
    points
        The reference line (lane 0's centreline) as an ``(n, 2)`` polyline [m], ``n >= 2``, in
        driving order.
    lane_widths
        Width of each lane, lane 0 (rightmost) first [m].
    edges
        The route's edge ids (informative).
    curvature_window
        Length of the moving average of the heading that defines the curvature [m].

    Raises
    ------
    ValueError
        If the polyline has fewer than two distinct points or a lane width is not positive.

    Notes
    -----
    Use :meth:`from_net` for a SUMO network; the constructor serves synthetic roads (tests).
    """

    def __init__(
        self,
        points: npt.ArrayLike,
        lane_widths: Sequence[float],
        *,
        edges: Sequence[str] = (),
        curvature_window: float = CURVATURE_WINDOW,
    ) -> None:
        pts = _dedupe(np.asarray(points, dtype=float).reshape(-1, 2))
        if len(pts) < 2:
            raise ValueError("the reference line needs at least two distinct points")
        pts = _pad_long_segments(pts, _NORMAL_BLEND)
        widths = tuple(float(w) for w in lane_widths)
        if not widths or min(widths) <= 0.0:
            raise ValueError(f"lane widths must be positive, got {widths}")
        if curvature_window <= 0.0:
            raise ValueError(f"curvature_window must be positive, got {curvature_window}")
        self.edges: tuple[str, ...] = tuple(edges)
        #: ``s`` at which each route edge's lane 0 begins [m] (set by :meth:`from_net`).
        self.edge_starts: Mapping[str, float] = MappingProxyType({})
        self.lane_widths: tuple[float, ...] = widths
        self.lane_count: int = len(widths)
        #: Mean lane width [m] (all lanes of the bundled networks are 3.75 m).
        self.lane_width: float = float(np.mean(widths))
        self.curvature_window = float(curvature_window)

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
        # heading per segment (unwrapped), sampled at the segment midpoints
        heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        mid = 0.5 * (self._s[:-1] + self._s[1:])
        grid = np.linspace(0.0, self.length, max(2, math.ceil(self.length / _KAPPA_GRID) + 1))
        half = 0.5 * self.curvature_window
        lo = np.clip(grid - half, 0.0, self.length)
        hi = np.clip(grid + half, 0.0, self.length)
        span = np.maximum(hi - lo, 1e-9)
        self._kappa_l: list[float] = (
            (np.interp(hi, mid, heading) - np.interp(lo, mid, heading)) / span
        ).tolist()
        self._kappa_n = len(grid)
        self._kappa_step = float(grid[1] - grid[0])
        offsets = [0.0]
        for j in range(1, self.lane_count):
            offsets.append(offsets[-1] + 0.5 * (widths[j - 1] + widths[j]))
        self._offsets = tuple(offsets)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_net(
        cls,
        net_file: Path,
        route_edges: Sequence[str],
        *,
        curvature_window: float = CURVATURE_WINDOW,
    ) -> Road:
        """Build the road of ``route_edges`` in the SUMO network ``net_file``.

        Parameters
        ----------
        net_file
            A SUMO ``.net.xml``.
        route_edges
            The edges the platoon drives along, in order (consecutive edges must be connected).
        curvature_window
            See :class:`Road`.

        Returns
        -------
        Road
            Lane 0's centreline along the edges, joined through the junctions' internal lanes
            (the ``via`` lane of the connection lane 0 -> lane 0; a straight join where there is
            none).

        Raises
        ------
        ScenarioError
            If the file cannot be read, an edge is unknown, two consecutive edges are not
            connected, or the edges differ in lane count or lane widths.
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
        lanes = sumo_edges[0].getLaneNumber()
        widths = [sumo_edges[0].getLane(j).getWidth() for j in range(lanes)]
        for edge in sumo_edges[1:]:
            if edge.getLaneNumber() != lanes:
                raise ScenarioError(
                    path,
                    "route_edges",
                    f"edge {edge.getID()!r} has {edge.getLaneNumber()} lanes, "
                    f"{sumo_edges[0].getID()!r} has {lanes}: the route must keep its lane count",
                )
            other = [edge.getLane(j).getWidth() for j in range(lanes)]
            if any(abs(a - b) > 1e-3 for a, b in zip(widths, other, strict=True)):
                raise ScenarioError(
                    path,
                    "route_edges",
                    f"edge {edge.getID()!r} has lane widths {other}, "
                    f"{sumo_edges[0].getID()!r} has {widths}: the route must keep its lane widths",
                )
        pieces: list[list[tuple[float, float]]] = []
        for i, edge in enumerate(sumo_edges):
            lane0 = edge.getLane(0)
            if i > 0:
                prev = sumo_edges[i - 1]
                if edge not in prev.getOutgoing():
                    raise ScenarioError(
                        path,
                        "route_edges",
                        f"edge {edge.getID()!r} does not follow {prev.getID()!r} in the network",
                    )
                pieces.append(_via_shape(net, prev.getLane(0), lane0))
            pieces.append([(float(x), float(y)) for x, y, *_ in lane0.getShape()])
        road = cls(
            [p for piece in pieces for p in piece],
            widths,
            edges=edges,
            curvature_window=curvature_window,
        )
        starts = {}
        for edge in sumo_edges:
            x0, y0, *_ = edge.getLane(0).getShape()[0]
            starts[edge.getID()] = road.to_road(float(x0), float(y0), 0.0).s
        road.edge_starts = MappingProxyType(starts)
        return road

    # ------------------------------------------------------------------ lanes
    def lane_offsets(self) -> list[float]:
        """Offset ``d`` of each lane's centreline from the reference line, lane 0 first [m].

        Returns
        -------
        list of float
            ``offsets[0] == 0``; ``offsets[j] = offsets[j-1] + (w[j-1] + w[j]) / 2``.
        """
        return list(self._offsets)

    def boundaries(self) -> tuple[float, float]:
        """Offsets ``d`` of the right and the left edge of the carriageway [m] (for (23))."""
        return -0.5 * self.lane_widths[0], self._offsets[-1] + 0.5 * self.lane_widths[-1]

    def lane_of(self, d: float) -> int:
        """Index of the lane whose centreline is nearest to offset ``d`` (clamped to the road)."""
        return int(np.argmin([abs(d - o) for o in self._offsets]))

    # ------------------------------------------------------------------ frames
    def curvature(self, s: float) -> float:
        """Curvature of the reference line at ``s`` [1/m], left turn positive.

        The heading's moving average over :attr:`curvature_window` (module docstring), linearly
        interpolated on a 0.5 m grid; ``s`` outside ``[0, length]`` is clamped.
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
        best: tuple[float, int, float, float] | None = None  # (|d|, k, t, d)
        for k in range(max(0, nearest - 1), min(nseg, nearest + 2)):
            t = self._frame_parameter(k, x, y)
            if t is None or (t < -1e-9 and k > 0) or (t > 1.0 + 1e-9 and k < nseg - 1):
                continue
            d = self._offset(k, t, x, y)
            if best is None or abs(d) < best[0]:
                best = (abs(d), k, t, d)
        if best is None:  # degenerate geometry: plain projection on the nearest segment
            k = nearest
            px, py, dx, dy = self._pl[k]
            t = min(max(((x - px) * dx + (y - py) * dy) / self._ll[k] ** 2, 0.0), 1.0)
            best = (0.0, k, t, self._offset(k, t, x, y))
        _, k, t, d = best
        nx, ny = self._unit_normal(k, t)
        s = self._sl[k] + t * self._ll[k]
        heading = math.atan2(-nx, ny)
        return RoadPose(s, d, math.remainder(psi - heading, math.tau), self.curvature(s))

    # ------------------------------------------------------------------ internals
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


def _pad_long_segments(points: FloatArray, blend: float) -> FloatArray:
    """Insert collinear points ``blend`` from both ends of every segment longer than ``2 blend``."""
    out = [points[0]]
    for a, b in itertools.pairwise(points):
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        if length > 2.0 * blend + _MIN_POINT_DIST:
            u = (b - a) / length
            out.extend((a + blend * u, b - blend * u))
        out.append(b)
    return np.array(out, dtype=float)


def _dedupe(points: FloatArray) -> FloatArray:
    """Drop points closer than ``_MIN_POINT_DIST`` to the previous kept point."""
    if len(points) == 0:
        return points
    keep = [points[0]]
    for pt in points[1:]:
        if math.hypot(pt[0] - keep[-1][0], pt[1] - keep[-1][1]) >= _MIN_POINT_DIST:
            keep.append(pt)
    return np.array(keep, dtype=float)


def _via_shape(net: object, from_lane: object, to_lane: object) -> list[tuple[float, float]]:
    """Shape of the internal lane(s) from ``from_lane`` to ``to_lane`` ([] if there are none)."""
    shape: list[tuple[float, float]] = []
    conns = [c for c in from_lane.getOutgoing() if c.getToLane() is to_lane]  # type: ignore[attr-defined]
    if not conns:
        return shape
    via_id = conns[0].getViaLaneID()
    seen = set()
    while via_id and via_id not in seen:
        seen.add(via_id)
        via = net.getLane(via_id)  # type: ignore[attr-defined]
        shape.extend((float(x), float(y)) for x, y, *_ in via.getShape())
        nxt = [c for c in via.getOutgoing() if c.getToLane() is not to_lane]
        internal = [c for c in nxt if c.getToLane().getEdge().getFunction() == "internal"]
        via_id = internal[0].getToLane().getID() if internal else ""
    return shape
