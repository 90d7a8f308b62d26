"""Manoeuvre triggers: when a ``[[manoeuvre]]`` of ``platoon.toml`` is requested.

A trigger is written only against the step's :class:`~platoon_cosim.world.Observation`: each
step, until it fires, the loop asks :meth:`Trigger.fires`, which returns the request to make (the
manoeuvre's, with its ``cause`` naming the time, detector, edge or ramp, which the decision
layer's event quotes; a trigger may also fill in what only the moment decides, such as the slot
of a truck that merges from a ramp) or None. A trigger that has
not fired by the end of the run is an event (:func:`platoon_cosim.loop.drive`).

``trigger = { ... }`` in ``platoon.toml``; the table's first key names its type:

* ``{ time = t }``: at simulation time ``t`` [s] (:class:`TimeTrigger`);
* ``{ detector = "ID", vehicle = "V0" }``: when ``vehicle`` (default: the platoon's leader)
  reaches the induction loop (E1) ``ID`` of the scenario's additional files, read through SUMO's
  induction-loop domain (:class:`DetectorTrigger`);
* ``{ edge = "ID", pos = 0.0, vehicle = "V0" }``: when ``vehicle`` (default: the leader) is on
  edge ``ID`` with its front bumper at least ``pos`` [m] along its lane (:class:`EdgeTrigger`);
* ``{ route = true }``, for ramps: a member whose SUMO route leaves the platoon's road by an
  off-ramp cuts out to the lane that leads to the ramp, early enough to reach it
  (:class:`OffRampTrigger`); a truck whose route enters the road from an on-ramp cuts in once
  it is on the road, behind the platoon vehicle nearest ahead of it (:class:`OnRampTrigger`).

Adding a trigger type is one class with ``fires`` and ``describe``, and one loader entry in
:data:`LOADERS` that checks its table (a trigger that can never fire is an error on load).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from controllers import decision as fsm
from platoon_cosim.config import read_xml
from platoon_cosim.errors import ScenarioError

if TYPE_CHECKING:
    from platoon_cosim.road import Road
    from platoon_cosim.world import Observation

__all__ = [
    "LOADERS",
    "Detector",
    "DetectorTrigger",
    "EdgeTrigger",
    "LoadContext",
    "OffRampTrigger",
    "OnRampTrigger",
    "TimeTrigger",
    "Trigger",
    "load_trigger",
    "read_detectors",
]


class Trigger(Protocol):
    """When a manoeuvre is requested."""

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The request to make if ``request`` is due at this step, else None."""
        ...

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        ...


@dataclass(frozen=True, slots=True)
class Detector:
    """An induction loop (E1) of the scenario's additional files."""

    id: str
    lane: str  # SUMO lane id
    pos: float  # along the lane [m]
    file: Path  # where it is defined


@dataclass(frozen=True)
class LoadContext:
    """What a trigger's loader may check its table against."""

    path: Path  # the platoon.toml
    where: str  # "manoeuvre[i].trigger"
    request: fsm.Request  # the manoeuvre it triggers
    leader: str  # the platoon's leader
    routes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # edges by vehicle id
    # the network's edges: id -> length of its lanes [m] (the first lane's)
    edge_lengths: Callable[[], Mapping[str, float]] = dict
    detectors: Callable[[], Mapping[str, Detector]] = dict  # by id
    road: Road | None = None  # the platoon's road (the leader's route)
    # the SUMO lane indices of an edge with a connection to another: (from, to) -> indices
    connections: Callable[[str, str], tuple[int, ...]] = lambda a, b: ()
    lane_change_time: float = 10.0  # the longest a lane change may take [s]


@dataclass(frozen=True, slots=True)
class TimeTrigger:
    """Fires at simulation time ``time`` [s]: in the step whose interval ``(t - dt, t]`` has it."""

    time: float

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The request if ``time`` falls into this step."""
        if obs.t - obs.dt < self.time <= obs.t + 1e-9:
            return _because(request, f"at {self.time:g} s")
        return None

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        return f"{{ time = {self.time:g} }}"


@dataclass(frozen=True, slots=True)
class DetectorTrigger:
    """Fires when ``vehicle`` reaches the induction loop ``detector`` (E1)."""

    detector: str
    vehicle: str

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The request if ``vehicle`` is among this step's arrivals on the loop."""
        if self.vehicle in obs.detections.get(self.detector, ()):
            why = f"{self.vehicle} reached induction loop {self.detector} at {obs.t:g} s"
            return _because(request, why)
        return None

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        return f'{{ detector = "{self.detector}", vehicle = "{self.vehicle}" }}'


@dataclass(frozen=True, slots=True)
class EdgeTrigger:
    """Fires when ``vehicle`` is on ``edge`` with its front bumper at least ``pos`` along it."""

    edge: str
    vehicle: str
    pos: float = 0.0  # [m]

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The request if ``vehicle`` is on the edge, at or past ``pos``."""
        here = obs.edges.get(self.vehicle)
        if here is not None and here[0] == self.edge and here[1] >= self.pos:
            at = f" at {self.pos:g} m" if self.pos else ""
            return _because(request, f"{self.vehicle} reached edge {self.edge}{at} at {obs.t:g} s")
        return None

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        pos = f", pos = {self.pos:g}" if self.pos else ""
        return f'{{ edge = "{self.edge}"{pos}, vehicle = "{self.vehicle}" }}'


#: Time a cut-out to an off-ramp is requested before its lane ends, beyond the longest a lane
#: change may take (``SafetyParams.lane_change_timeout``) [s].
RAMP_MARGIN_S = 3.0


@dataclass(frozen=True, slots=True)
class OffRampTrigger:
    """A member whose route leaves by the off-ramp ``ramp``: a cut-out to ``lane``.

    ``lane`` (a road lane) exists over ``[start, end]`` of the road and leads to the ramp. The
    request comes once the truck is beside that lane and its end is within ``lead_time`` at
    the truck's speed (or at once, beside it, when the lane is shorter than that).
    """

    vehicle: str
    ramp: str  # the ramp's edge
    lane: int  # the road lane that leads to it
    start: float  # [m]
    end: float  # [m]
    lead_time: float  # [s]

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The cut-out to ``lane`` once the truck is beside it and near enough to its end."""
        me = obs.states.get(self.vehicle)
        if me is None or me.s - 0.5 * me.length < self.start:
            return None
        left = self.end - me.s
        if left > me.v_x * self.lead_time:
            return None
        why = (f"{self.vehicle}'s route leaves by {self.ramp}: {left:.0f} m to the end of its "
               f"lane ({left / max(me.v_x, 0.1):.1f} s at {me.v_x:.1f} m/s)")  # fmt: skip
        return replace(_because(request, why), target_lane=self.lane)

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        return "{ route = true }"


@dataclass(frozen=True, slots=True)
class OnRampTrigger:
    """A truck that enters from the on-ramp ``ramp``: a cut-in once it is on the road."""

    vehicle: str
    ramp: str

    def fires(self, obs: Observation, request: fsm.Request) -> fsm.Request | None:
        """The cut-in behind the platoon vehicle nearest ahead, once the truck is driven."""
        me = obs.states.get(self.vehicle)
        if me is None:  # still on the ramp (driven by the world until it reaches the road)
            return None
        chain = [v for v in (obs.leader, *obs.members) if v in obs.states]
        ahead = [(obs.states[v].s, v) for v in chain if obs.states[v].s > me.s]
        behind = min(ahead)[1] if ahead else obs.leader
        why = f"{self.vehicle} entered from {self.ramp}, behind {behind}"
        return replace(_because(request, why), behind=behind)

    def describe(self) -> str:
        """The trigger as ``platoon.toml`` writes it."""
        return "{ route = true }"


def _because(request: fsm.Request, cause: str) -> fsm.Request:
    """``request`` with its cause."""
    return replace(request, cause=f"trigger: {cause}")


def _time(table: Mapping[str, Any], ctx: LoadContext) -> TimeTrigger:
    _keys(table, {"time"}, ctx)
    t = table["time"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise ScenarioError(ctx.path, f"{ctx.where}.time", f"expected a time >= 0 [s], got {t!r}")
    return TimeTrigger(float(t))


def _vehicle(table: Mapping[str, Any], ctx: LoadContext) -> str:
    """The trigger's ``vehicle`` (default: the leader), which the routes must define."""
    vid = table.get("vehicle", ctx.leader)
    if not isinstance(vid, str) or vid not in ctx.routes:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.vehicle",
            f"expected a vehicle of the routes files, got {vid!r}",
        )  # fmt: skip
    return vid


def _detector(table: Mapping[str, Any], ctx: LoadContext) -> DetectorTrigger:
    _keys(table, {"detector", "vehicle"}, ctx)
    det, vid = table["detector"], _vehicle(table, ctx)
    known = ctx.detectors()
    if not isinstance(det, str) or det not in known:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.detector",
            f"no induction loop {det!r} in the scenario's additional files (they define "
            f"{', '.join(sorted(known)) or 'none'}): the trigger could never fire",
        )  # fmt: skip
    edge = known[det].lane.rsplit("_", 1)[0]
    if edge not in ctx.routes[vid]:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.detector",
            f"induction loop {det!r} lies on edge {edge!r}, which the route of {vid!r} does "
            "not pass: the trigger could never fire",
        )  # fmt: skip
    return DetectorTrigger(det, vid)


def _edge(table: Mapping[str, Any], ctx: LoadContext) -> EdgeTrigger:
    _keys(table, {"edge", "pos", "vehicle"}, ctx)
    edge, vid = table["edge"], _vehicle(table, ctx)
    lengths = ctx.edge_lengths()
    if not isinstance(edge, str) or edge not in lengths:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.edge",
            f"no edge {edge!r} in the network: the trigger could never fire",
        )  # fmt: skip
    if edge not in ctx.routes[vid]:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.edge",
            f"the route of {vid!r} does not pass edge {edge!r}: the trigger could never fire",
        )  # fmt: skip
    pos = table.get("pos", 0.0)
    if isinstance(pos, bool) or not isinstance(pos, int | float) or not 0 <= pos <= lengths[edge]:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.pos",
            f"expected a position along edge {edge!r} in [0, {lengths[edge]:g}] m, got {pos!r}",
        )  # fmt: skip
    return EdgeTrigger(edge, vid, float(pos))


def _route(table: Mapping[str, Any], ctx: LoadContext) -> OffRampTrigger | OnRampTrigger:
    _keys(table, {"route"}, ctx)
    if table["route"] is not True:
        raise ScenarioError(ctx.path, f"{ctx.where}.route", "expected route = true")
    road, req = ctx.road, ctx.request
    assert road is not None
    vid = req.vehicle
    route = ctx.routes.get(vid, ())
    on = [e in road.edges for e in route]
    if req.kind is fsm.Kind.CUT_OUT:
        exits = [i for i in range(len(route) - 1) if on[i] and not on[i + 1]]
        if not exits:
            raise ScenarioError(
                ctx.path, f"{ctx.where}.route",
                f"the route of {vid!r} does not leave the platoon's road (the route of "
                f"{ctx.leader!r}) by a ramp: the trigger could never fire",
            )  # fmt: skip
        last, ramp = route[exits[0]], route[exits[0] + 1]
        trigger = exit_trigger(vid, route, road, ctx.connections, ctx.lane_change_time)
        if trigger is None:
            raise ScenarioError(
                ctx.path, f"{ctx.where}.route",
                f"no lane of edge {last!r} leads to {ramp!r} in the network",
            )  # fmt: skip
        return trigger
    if not route or on[0] or not any(on):
        raise ScenarioError(
            ctx.path, f"{ctx.where}.route",
            f"the route of {vid!r} does not enter the platoon's road (the route of "
            f"{ctx.leader!r}) from a ramp: the trigger could never fire",
        )  # fmt: skip
    return OnRampTrigger(vid, route[0])


def exit_trigger(
    vid: str,
    route: Sequence[str],
    road: Road,
    connections: Callable[[str, str], tuple[int, ...]],
    lane_change_time: float,
    from_lane: int | None = None,
) -> OffRampTrigger | None:
    """The cut-out of truck ``vid`` whose route leaves ``road`` by a ramp, else None.

    The target lane is the lane of the road's last edge on the route that leads to the ramp
    (the one nearest the reference line, if several), from where that lane begins on the road;
    the request comes once its end is within ``lane_change_time`` + :data:`RAMP_MARGIN_S` at the
    truck's speed (:class:`OffRampTrigger`). Also the formation layer's, for a truck that joins
    a platoon from traffic: with its platoon's lane ``from_lane`` more than one lane from that
    lane, the cut-out goes to the lane next to the platoon's on the ramp's side, that much
    earlier for each lane more (SUMO's driver, which takes the truck there, changes on).
    """
    on = [e in road.edges for e in route]
    exits = [i for i in range(len(route) - 1) if on[i] and not on[i + 1]]
    if not exits:
        return None
    last, ramp = route[exits[0]], route[exits[0] + 1]
    lanes = connections(last, ramp)
    if not lanes:
        return None
    here = [road.road_lane(last, j) for j in lanes]
    lane = min(here, key=lambda j: abs(road.lane_offsets()[j]))  # nearest the platoon's
    # the stretch of that lane that ends at the ramp: the edges before it that have it
    first = road.edges.index(last)
    while first > 0 and lane in _road_lanes(road, road.edges[first - 1]):
        first -= 1
    start, end = road.edge_span(road.edges[first])[0], road.edge_span(last)[1]
    lead = lane_change_time + RAMP_MARGIN_S
    if from_lane is not None and abs(lane - from_lane) > 1:
        more = abs(lane - from_lane) - 1
        step = 1 if lane > from_lane else -1
        return OffRampTrigger(vid, ramp, from_lane + step, 0.0, end, lead * (1 + more))
    return OffRampTrigger(vid, ramp, lane, start, end, lead)


def _road_lanes(road: Road, edge: str) -> set[int]:
    """The road lanes of a route edge."""
    return {road.road_lane(edge, j) for j in range(road.sumo_lane_count(edge))}


#: Loaders by the key that names a trigger type.
LOADERS: dict[str, Callable[[Mapping[str, Any], LoadContext], Trigger]] = {
    "time": _time,
    "detector": _detector,
    "edge": _edge,
    "route": _route,
}


def read_detectors(files: Sequence[Path]) -> dict[str, Detector]:
    """The induction loops (``inductionLoop``/``e1Detector``) of SUMO additional files.

    Raises
    ------
    ScenarioError
        If a file is missing or not XML.
    """
    out: dict[str, Detector] = {}
    for f in files:
        for el in read_xml(f, "additional file").iter():
            if el.tag in ("inductionLoop", "e1Detector") and "id" in el.attrib:
                try:
                    pos = float(el.attrib.get("pos", "0"))
                except ValueError as e:
                    raise ScenarioError(f, f"{el.tag}.pos", f"expected a number: {e}") from e
                out[el.attrib["id"]] = Detector(el.attrib["id"], el.attrib.get("lane", ""),
                                                pos, Path(f))  # fmt: skip
    return out


def load_trigger(table: Any, ctx: LoadContext) -> Trigger:
    """The trigger of ``table`` (``platoon.toml``'s ``trigger = { ... }``), checked.

    Raises
    ------
    ScenarioError
        For a table that is not a trigger, an unknown type, a bad value, or a trigger that can
        never fire; the message names the file and the key.
    """
    if not isinstance(table, Mapping) or not table:
        raise ScenarioError(ctx.path, ctx.where, "expected a table such as { time = 120.0 }")
    kinds = [k for k in table if k in LOADERS]
    if len(kinds) != 1:
        raise ScenarioError(
            ctx.path, ctx.where,
            f"expected exactly one of {', '.join(LOADERS)} in the trigger, got "
            f"{', '.join(map(str, table)) or 'none'}",
        )  # fmt: skip
    return LOADERS[kinds[0]](table, ctx)


def _keys(table: Mapping[str, Any], allowed: set[str], ctx: LoadContext) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(
            ctx.path, f"{ctx.where}.{unknown[0]}",
            f"unknown key for this trigger; expected some of {', '.join(sorted(allowed))}",
        )  # fmt: skip
