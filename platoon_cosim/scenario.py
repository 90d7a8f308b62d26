"""Loading a scenario folder: SUMO's ``.sumocfg`` plus ``platoon.toml``, validated before any run.

Every key a user can write is checked on load: unknown keys, vehicle ids that the routes do not
define, values out of range, a SUMO step length that is not tau2 or a tau1 that is not a whole
multiple of it are errors that name the file, the key and what was expected (DESIGN.md §4).
So are speeds the trucks cannot drive (the leader's speed profile and the controlled trucks'
``departSpeed`` outside ``[v_x_min, v_x_max]`` of ``[vehicle]``) and a ``d0`` too short for the
trucks' lengths at standstill (the vTypes of the routes files, plus
``controllers.coordinator.STANDSTILL_GAP``). Nothing is run on a bad scenario.

``platoon.toml`` (documented key by key in the README):

.. code-block:: toml

    [platoon]
    leader = "V0"                        # SUMO-driven (human) leader
    members = ["V1", "V3"]               # controlled trucks, front to back
    topology = "predecessor-following"   # | "predecessor-leader-following"
                                         # | "two-predecessor-following"
    lane = 0                             # the platoon's lane index (0 = rightmost)
    truck_speed_limit = 22.2             # optional: the trucks' legal limit [m/s] (80 km/h)

    [spacing]
    policy = "constant-spacing"          # | "constant-time-headway"
    d0 = 20.0
    time_headway = 0.8

    [leader.speed_profile]               # optional
    t = [0, 60, 90, 150]
    v = [20, 20, 25, 25]

    [[manoeuvre]]
    kind = "cut-in"                      # | "cut-out"
    vehicle = "V2"
    behind = "V1"                        # cut-in: the member (or the leader) it cuts in behind
    target_lane = 1                      # cut-out: the lane it leaves to
    trigger = { time = 120.0 }

    [[fault]]                            # optional: faults injected into a truck's plant
    vehicle = "V3"
    t = 50.0
    kind = "actuator"                    # | "yaw-disturbance" (with yaw_rate = 0.3 [rad/s])
    actuator = "drive"                   # | "brakes" | "steering"
    mode = "lost"                        # | "stuck"

plus the optional parameter tables ``[vehicle]``, ``[outer_loop]``, ``[inner_loop]``,
``[envelope]``, ``[supervisor]`` (:mod:`platoon_cosim.config`), ``[safety]``
(``controllers.decision.SafetyParams``) and ``[truck]`` (geometry of the controlled trucks in
SUMO).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

from controllers import _checks
from controllers import decision as fsm
from controllers.coordinator import STANDSTILL_GAP, CoordinatorParams, RoadState
from controllers.errors import ParameterError
from controllers.formation import FormationParams
from controllers.kinematics import Spacing, SpacingPolicy
from controllers.plant import PlantFault
from controllers.qp import DEFAULT_BACKEND
from controllers.topology import Topology, TopologyParams
from platoon_cosim.config import (
    TABLES,
    ControllerConfig,
    check_keys,
    from_table,
    load_controller_config,
    read_toml,
    read_xml,
)
from platoon_cosim.errors import ScenarioError
from platoon_cosim.road import Road
from platoon_cosim.triggers import (
    DetectorTrigger,
    LoadContext,
    Trigger,
    load_trigger,
    read_detectors,
)

_T = TypeVar("_T")
TOPOLOGIES = tuple(t.value for t in Topology)
#: The keys of ``platoon.toml``'s own tables (the parameter tables :data:`TABLES` take their
#: dataclasses' fields), and of each ``[[manoeuvre]]`` and ``[[fault]]`` entry.
PLATOON_KEYS = frozenset({"leader", "members", "topology", "lane", "F", "truck_speed_limit"})
#: A ``[[platoon]]`` entry's keys: those of ``[platoon]``, its own ``spacing`` table (else
#: ``[spacing]``'s) and its leader's ``speed_profile`` (instead of ``[leader]``).
PLATOON_ENTRY_KEYS = PLATOON_KEYS | {"spacing", "speed_profile"}
SPACING_KEYS = frozenset({"policy", "d0", "time_headway"})
LEADER_KEYS = frozenset({"speed_profile"})
MANOEUVRE_KEYS = frozenset({"kind", "vehicle", "behind", "target_lane", "trigger", "platoon"})
FAULT_KEYS = frozenset({"vehicle", "t", "kind", "yaw_rate", "actuator", "mode"})
#: ``[formation]``'s own keys (the rest are :class:`~controllers.formation.FormationParams`').
FORMATION_KEYS = frozenset({"vtypes", "vtype_param", "penetration", "road"})
#: The values of a vType's ``<param key="..." value="..."/>`` that mark it platoon-capable.
CAPABLE_VALUES = frozenset({"true", "1", "yes"})
PLATOON_TOML = "platoon.toml"


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """A piecewise-linear speed profile ``v(t)``, held constant outside its breakpoints."""

    t: tuple[float, ...] = (0.0,)  # breakpoints [s], strictly increasing
    v: tuple[float, ...] = (20.0,)  # speeds at the breakpoints [m/s], >= 0

    def __post_init__(self) -> None:
        if len(self.t) != len(self.v) or not self.t:
            raise ParameterError(
                "t", f"expected as many breakpoints as speeds, got {len(self.t)} and {len(self.v)}"
            )
        for j, (tj, vj) in enumerate(zip(self.t, self.v, strict=True)):
            _checks.finite(f"t[{j}]", tj)
            _checks.nonnegative(f"v[{j}]", vj)
        for j in range(1, len(self.t)):
            if self.t[j] <= self.t[j - 1]:
                raise ParameterError(f"t[{j}]", f"breakpoints must increase, got {self.t!r}")

    def speed(self, t: float) -> float:
        """Speed at time ``t`` [m/s]."""
        return float(np.interp(t, self.t, self.v))

    def max_acceleration(self) -> float:
        """Largest |dv/dt| of the profile [m/s^2]."""
        if len(self.t) < 2:
            return 0.0
        return float(np.max(np.abs(np.diff(self.v) / np.diff(self.t))))


@dataclass(frozen=True, slots=True)
class Manoeuvre:
    """One ``[[manoeuvre]]`` entry."""

    request: fsm.Request
    trigger: Trigger


@dataclass(frozen=True, slots=True)
class TruckGeometry:
    """Where the plant's centre of gravity sits in SUMO's vehicle (``[truck]``)."""

    cog_to_front: float | None = None  # CoG to front bumper [m]; None = half the vehicle length

    def __post_init__(self) -> None:
        if self.cog_to_front is not None:
            if isinstance(self.cog_to_front, bool) or not isinstance(
                self.cog_to_front, int | float
            ):
                raise ParameterError(
                    "cog_to_front", f"expected a number, got {self.cog_to_front!r}"
                )
            if not math.isfinite(self.cog_to_front) or self.cog_to_front <= 0:
                raise ParameterError(
                    "cog_to_front", f"expected a positive number, got {self.cog_to_front!r}"
                )


@dataclass(frozen=True, slots=True)
class Formation:
    """``[formation]``: which vehicles are platoon-capable, and the rules of joining."""

    types: frozenset[str]  # vType ids whose vehicles may be platoon-capable
    penetration: float = 1.0  # the share of those vehicles that are, drawn with the run's seed
    rules: FormationParams = field(default_factory=FormationParams)


@dataclass(frozen=True, kw_only=True)
class PlatoonSpec:
    """One platoon of a run: its leader, members, topology, lane, spacing and manoeuvres.

    A run holds any number of them (:attr:`Platoon.platoons`), each with its own decision
    layer and controllers (:class:`~controllers.coordinator.PlatoonController`).
    """

    name: str  # "P0", "P1", ... in the order of platoon.toml
    leader: str
    members: tuple[str, ...]
    topology: TopologyParams = field(default_factory=TopologyParams)
    lane: int = 0  # the platoon's lane (a road lane, 0 = rightmost)
    spacing: Spacing = field(default_factory=Spacing)
    leader_profile: SpeedProfile | None = None
    manoeuvres: tuple[Manoeuvre, ...] = ()
    # the trucks' legal speed limit [m/s] below the lanes' (truck_speed_limit); None: the
    # lanes' limits, the vTypes' maxSpeed and v_x_max alone (controllers.speed_limits)
    truck_speed_limit: float | None = None

    @property
    def controlled(self) -> tuple[str, ...]:
        """The platoon's controlled trucks: members and cut-in candidates."""
        cands = [m.request.vehicle for m in self.manoeuvres if m.request.kind is fsm.Kind.CUT_IN]
        return tuple(dict.fromkeys([*self.members, *cands]))

    @property
    def candidates(self) -> tuple[tuple[str, str], ...]:
        """``(truck, behind)`` of the cut-in candidates."""
        slots = {
            m.request.vehicle: m.request.behind or self.leader
            for m in reversed(self.manoeuvres)
            if m.request.kind is fsm.Kind.CUT_IN
        }  # the first cut-in of each candidate gives its initial slot
        return tuple(slots.items())


@dataclass(frozen=True, kw_only=True)
class Platoon:
    """A run in any world (SUMO or the plant alone): what the step loop needs.

    Its own platoon fields (``leader`` to ``truck_speed_limit``) are the first platoon's, "P0";
    ``more_platoons`` are the others of a ``platoon.toml`` with ``[[platoon]]`` entries.
    :attr:`platoons` gives them all alike.
    """

    step_length: float  # the world's step length [s] (== tau2)
    end: float | None  # end time [s], if set
    leader: str
    members: tuple[str, ...]
    topology: TopologyParams = field(default_factory=TopologyParams)
    lane: int = 0  # the platoon's lane (index on the leader's first edge, 0 = rightmost)
    spacing: Spacing = field(default_factory=Spacing)
    leader_profile: SpeedProfile | None = None
    manoeuvres: tuple[Manoeuvre, ...] = ()
    controller: ControllerConfig = field(default_factory=ControllerConfig.truck)
    safety: fsm.SafetyParams = field(default_factory=fsm.SafetyParams)
    truck: TruckGeometry = field(default_factory=TruckGeometry)
    faults: tuple[PlantFault, ...] = ()  # faults injected into the trucks' plants ([[fault]])
    backend: str = DEFAULT_BACKEND  # the outer loop's QP solver
    # the trucks' legal speed limit [m/s] below the lanes' ([platoon] truck_speed_limit); None:
    # the lanes' limits, the vTypes' maxSpeed and v_x_max alone (controllers.speed_limits)
    truck_speed_limit: float | None = None
    more_platoons: tuple[PlatoonSpec, ...] = ()  # the platoons after the first
    # platoons formed from traffic ([formation]); None: only the platoons of platoon.toml
    formation: Formation | None = None

    @property
    def name(self) -> str:
        """A short name of the run."""
        return "plant"

    @property
    def config_file(self) -> Path | None:
        """The file the run was configured from (SUMO's .sumocfg), if any."""
        return None

    @property
    def first(self) -> PlatoonSpec:
        """The first platoon, "P0" (this run's own platoon fields)."""
        return PlatoonSpec(
            name="P0", leader=self.leader, members=self.members, topology=self.topology,
            lane=self.lane, spacing=self.spacing, leader_profile=self.leader_profile,
            manoeuvres=self.manoeuvres, truck_speed_limit=self.truck_speed_limit,
        )  # fmt: skip

    @property
    def platoons(self) -> tuple[PlatoonSpec, ...]:
        """Every configured platoon of the run, the first first.

        None if ``leader`` is "": a run whose platoons all form from traffic.
        """
        return (self.first, *self.more_platoons) if self.leader else self.more_platoons

    @property
    def leaders(self) -> tuple[str, ...]:
        """The platoons' leaders."""
        return tuple(p.leader for p in self.platoons)

    @property
    def controlled(self) -> tuple[str, ...]:
        """Every controlled truck of every platoon: members and cut-in candidates."""
        return tuple(dict.fromkeys(v for p in self.platoons for v in p.controlled))

    @property
    def candidates(self) -> tuple[tuple[str, str], ...]:
        """``(truck, behind)`` of the first platoon's cut-in candidates."""
        return self.first.candidates

    def coordinator_params(self, platoon: PlatoonSpec | None = None) -> CoordinatorParams:
        """The parameters of ``platoon``'s controller (None: the first platoon's)."""
        c = self.controller
        p = self.first if platoon is None else platoon
        extra = {}
        if self.formation is not None:  # a rear join's catch-up
            extra["formation_speed"] = self.formation.rules.catch_up_margin
        return CoordinatorParams(
            vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop, spacing=p.spacing,
            safety=self.safety, topology=p.topology, envelope=c.envelope,
            supervisor=c.supervisor, backend=self.backend, **extra,
        )  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class Scenario(Platoon):
    """A validated SUMO scenario."""

    sumocfg: Path
    net_file: Path
    route_files: tuple[Path, ...]
    routes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # edges by vehicle id
    additional_files: tuple[Path, ...] = ()
    # the leader's route in road coordinates, its reference line along the platoon's lane
    road: Road | None = field(default=None, compare=False, repr=False)
    # the SUMO lane indices of an edge that connect to another: (from, to) -> indices (the
    # network read on the first call; for the exits of trucks that join from traffic)
    connections: Callable[[str, str], tuple[int, ...]] = field(
        default=lambda a, b: (), compare=False, repr=False
    )

    @property
    def detectors(self) -> tuple[str, ...]:
        """The induction loops the manoeuvre triggers listen to."""
        dets = (m.trigger.detector for m in self.manoeuvres
                if isinstance(m.trigger, DetectorTrigger))  # fmt: skip
        return tuple(dict.fromkeys(dets))

    @property
    def vehicle_ids(self) -> frozenset[str]:
        """Every vehicle id the routes define."""
        return frozenset(self.routes)

    @property
    def name(self) -> str:
        """The scenario folder's name."""
        return self.sumocfg.parent.name

    @property
    def config_file(self) -> Path | None:
        """SUMO's configuration file."""
        return self.sumocfg


# -- the SUMO configuration ------------------------------------------------------------------
def _sumocfg_values(path: Path) -> dict[str, str]:
    """``{option: value}`` of a ``.sumocfg`` (SUMO's XML configuration format)."""
    root = read_xml(path)
    values: dict[str, str] = {}
    for section in root:
        for option in section:
            if "value" in option.attrib:
                values[option.tag] = option.attrib["value"]
    return values


@dataclass(frozen=True, slots=True)
class _RouteVehicle:
    """A ``<vehicle>`` or ``<trip>`` of a routes file, as far as the loader reads it."""

    file: Path  # the routes file that defines it
    tag: str  # "vehicle" or "trip"
    edges: tuple[str, ...]
    vtype: str  # its ``type``; SUMO's DEFAULT_VEHTYPE when not given
    depart_speed: str | None  # its ``departSpeed`` as written; None: not given (SUMO: 0 m/s)


@dataclass
class _Routes:
    """What the loader reads of the routes files: vehicles, vTypes and their distributions."""

    vehicles: dict[str, _RouteVehicle] = field(default_factory=dict)
    vtypes: dict[str, tuple[Path, str | None]] = field(default_factory=dict)  # id -> file, length
    vtype_params: dict[str, dict[str, str]] = field(default_factory=dict)  # id -> <param>s
    named: dict[str, tuple[str, ...]] = field(default_factory=dict)  # <route id> -> edges
    distributions: dict[str, tuple[str, ...]] = field(default_factory=dict)  # id -> vType ids


def _routes(path: Path, into: _Routes) -> None:
    """Add the vehicles, trips, vTypes and vTypeDistributions of a routes file to ``into``.

    Flows are not read (they are never controlled trucks).
    """
    root = read_xml(path, "route file")
    named = {
        r.attrib["id"]: r.attrib.get("edges", "") for r in root.iter("route") if "id" in r.attrib
    }
    into.named.update({k: tuple(v.split()) for k, v in named.items()})
    for vt in root.iter("vType"):
        if "id" in vt.attrib:
            into.vtypes[vt.attrib["id"]] = (path, vt.attrib.get("length"))
            into.vtype_params[vt.attrib["id"]] = {
                q.attrib["key"]: q.attrib.get("value", "") for q in vt.iter("param")
                if "key" in q.attrib
            }  # fmt: skip
    for dist in root.iter("vTypeDistribution"):
        if "id" in dist.attrib:
            members = [vt.attrib["id"] for vt in dist.iter("vType") if "id" in vt.attrib]
            members += dist.attrib.get("vTypes", "").split()
            into.distributions[dist.attrib["id"]] = tuple(members)
    for el in root.iter():
        if el.tag not in ("vehicle", "trip") or "id" not in el.attrib:
            continue
        a = el.attrib
        inner = el.find("route")
        if "route" in a:
            edges = named.get(a["route"], "")
        elif inner is not None:
            edges = inner.attrib.get("edges", "")
        else:
            edges = " ".join([a.get("from", ""), a.get("via", ""), a.get("to", "")])
        into.vehicles[a["id"]] = _RouteVehicle(
            path, el.tag, tuple(edges.split()), a.get("type", _DEFAULT_VTYPE), a.get("departSpeed")
        )


def load_scenario(sumocfg: Path) -> Scenario:
    """Load and validate ``sumocfg`` and the ``platoon.toml`` beside it.

    Raises
    ------
    ScenarioError
        For anything wrong, naming the file and the key.
    """
    sumocfg = Path(sumocfg)
    if sumocfg.is_dir():
        cfgs = sorted(sumocfg.glob("*.sumocfg"))
        if len(cfgs) != 1:
            raise ScenarioError(
                sumocfg, "", f"expected one .sumocfg in the folder, found {len(cfgs)}"
            )
        sumocfg = cfgs[0]
    values = _sumocfg_values(sumocfg)
    folder = sumocfg.parent
    if "net-file" not in values:
        raise ScenarioError(sumocfg, "net-file", "missing: the scenario needs a network")
    net_file = folder / values["net-file"]
    if not net_file.exists():
        raise ScenarioError(sumocfg, "net-file", f"{net_file} not found")
    route_files = tuple(
        folder / r.strip() for r in values.get("route-files", "").split(",") if r.strip()
    )
    additional_files = tuple(
        folder / r.strip() for r in values.get("additional-files", "").split(",") if r.strip()
    )
    parsed = _Routes()
    for rf in route_files:
        _routes(rf, parsed)
    routes = {vid: v.edges for vid, v in parsed.vehicles.items()}
    ids = set(routes)
    try:
        step_length = float(values.get("step-length", "1"))
    except ValueError as e:
        raise ScenarioError(
            sumocfg, "step-length", f"expected a number, got {values['step-length']!r}"
        ) from e
    end = float(values["end"]) if "end" in values else None

    toml_path = folder / PLATOON_TOML
    data = read_toml(toml_path)
    known = {"platoon", "spacing", "leader", "manoeuvre", "fault", "safety", "truck", "formation",
             *TABLES}  # fmt: skip
    unknown = sorted(set(data) - known)
    if unknown:
        raise ScenarioError(
            toml_path, unknown[0], f"unknown table; expected some of {', '.join(sorted(known))}"
        )
    controller = load_controller_config(
        toml_path, {k: data[k] for k in TABLES if k in data}, defaults=ControllerConfig.truck()
    )
    speeds = _SpeedRange.of(controller, data.get("vehicle", {}))
    tau1, tau2 = controller.outer_loop.tau1, controller.inner_loop.tau2
    if abs(step_length - tau2) > 1e-9:
        raise ScenarioError(
            sumocfg, "step-length",
            f"SUMO's step length {step_length} s must equal the inner loop's tau2 = {tau2} s "
            f"({toml_path.name}: inner_loop.tau2)",
        )  # fmt: skip
    ratio = tau1 / tau2
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(
            toml_path, "outer_loop.tau1",
            f"tau1 = {tau1} s must be a whole multiple of SUMO's step length {step_length} s",
        )  # fmt: skip

    entries = _platoon_entries(data, toml_path)
    road_route = _formation_road(data, toml_path, parsed, route_files)
    first_leader, spine, where = "", 0, "formation.road"
    if entries:
        where = f"{entries[0][0]}.lane"
        first_leader = _string(entries[0][1], "leader", toml_path, entries[0][0], required=True)
        _check_defined(toml_path, f"{entries[0][0]}.leader", first_leader, ids, route_files)
        if not routes[first_leader] and road_route is None:
            raise ScenarioError(
                toml_path, f"{entries[0][0]}.leader",
                f"vehicle {first_leader!r} has no route (the road follows it)",
            )  # fmt: skip
        spine = entries[0][1].get("lane", 0)
        if isinstance(spine, bool) or not isinstance(spine, int) or spine < 0:
            raise ScenarioError(toml_path, where, f"expected a lane index >= 0, got {spine!r}")
    elif road_route is None:
        raise ScenarioError(
            toml_path, "formation.road",
            "required without a [platoon] table: the id of the <route> whose edges are the road "
            "the platoons form on",
        )  # fmt: skip
    road_edges = parsed.named[road_route] if road_route is not None else routes[first_leader]
    try:  # the road: the formation's route, else the first leader's; its reference line along
        road = Road.from_net(net_file, road_edges, spine_lane=spine)  # the first platoon's lane
    except ScenarioError as e:
        if e.key != "spine_lane":
            raise
        raise ScenarioError(toml_path, where, f"{e.path.name}: {e.message}") from e

    spacing_t = _table(data, "spacing", toml_path)
    check_keys(spacing_t, SPACING_KEYS, toml_path, "spacing")
    default_spacing = _spacing(spacing_t, toml_path, "spacing")
    leader_t = _table(data, "leader", toml_path)
    check_keys(leader_t, LEADER_KEYS, toml_path, "leader")
    if leader_t and not isinstance(data.get("platoon"), Mapping):
        raise ScenarioError(
            toml_path, "leader",
            "[leader] goes with a [platoon] table: with [[platoon]] entries each platoon gives "
            "its leader's speed_profile in its own entry (speed_profile = { t = [...], v = "
            "[...] }), and without a platoon there is no leader: expected no [leader] table",
        )  # fmt: skip
    specs = [
        _platoon_spec(
            entry,
            where,
            i,
            toml_path,
            ids,
            route_files,
            routes,
            road,
            controller,
            speeds,
            default_spacing,
            leader_t,
        )
        for i, (where, entry) in enumerate(entries)
    ]
    _check_disjoint(specs, entries, toml_path)

    net = _Lazy(lambda: _read_net(net_file))  # read only if a trigger asks
    network = _Lazy(lambda: _edge_lengths(net()))
    detectors = _Lazy(lambda: read_detectors(additional_files))
    safety = from_table(fsm.SafetyParams, _table(data, "safety", toml_path), toml_path, "safety")
    ctx = LoadContext(toml_path, "", fsm.Request(fsm.Kind.CUT_IN, ""), first_leader, routes,
                      network, detectors, road, _Connections(net),
                      safety.lane_change_timeout)  # fmt: skip
    owned: dict[int, list[Manoeuvre]] = {i: [] for i in range(len(specs))}
    candidates: dict[str, str] = {}  # cut-in candidate -> the platoon it joins
    for i, m in enumerate(_array_of_tables(data, "manoeuvre", toml_path)):
        j = _manoeuvre_platoon(m, i, toml_path, specs)
        spec = specs[j]
        man = _manoeuvre(m, i, toml_path, ids, spec.leader, list(spec.members),
                         replace(ctx, leader=spec.leader), road)  # fmt: skip
        if man.request.kind is fsm.Kind.CUT_IN:
            vid = man.request.vehicle
            other = next((p for p in specs if vid == p.leader or vid in p.members), None)
            if other is not None:
                raise ScenarioError(
                    toml_path, f"manoeuvre[{i}].vehicle",
                    f"{vid!r} is already in platoon {other.name} (led by {other.leader}); a cut-in "
                    "vehicle comes from outside every platoon",
                )  # fmt: skip
            if candidates.setdefault(vid, spec.name) != spec.name:
                raise ScenarioError(
                    toml_path, f"manoeuvre[{i}].vehicle",
                    f"{vid!r} already cuts into platoon {candidates[vid]}: a truck is a "
                    "candidate of one platoon",
                )  # fmt: skip
        owned[j].append(man)
    specs = [replace(p, manoeuvres=tuple(owned[j])) for j, p in enumerate(specs)]
    # without a configured platoon, the run-level defaults (the formed platoons take them)
    first = specs[0] if specs else PlatoonSpec(name="", leader="", members=(),
                                               spacing=default_spacing)  # fmt: skip
    truck = from_table(TruckGeometry, _table(data, "truck", toml_path), toml_path, "truck")
    scenario = Scenario(
        sumocfg=sumocfg, net_file=net_file, route_files=route_files, step_length=step_length,
        end=end, leader=first.leader, members=first.members, topology=first.topology,
        lane=first.lane, spacing=first.spacing, leader_profile=first.leader_profile,
        manoeuvres=first.manoeuvres, controller=controller, safety=safety, truck=truck,
        routes=routes, additional_files=additional_files, road=road, connections=ctx.connections,
        truck_speed_limit=first.truck_speed_limit, more_platoons=tuple(specs[1:]),
        formation=_formation(data, toml_path, parsed, route_files),
    )  # fmt: skip
    faults = tuple(
        _fault(f, i, toml_path, scenario.controlled)
        for i, f in enumerate(_array_of_tables(data, "fault", toml_path))
    )
    scenario = replace(scenario, faults=faults)
    _check_depart_speeds(scenario.controlled, parsed, speeds)
    if scenario.formation is not None:
        _check_formation_spacing(scenario.first.spacing, toml_path, scenario.formation, parsed)
    for (where, entry), spec in zip(entries, scenario.platoons, strict=True):
        key = f"{where}.spacing.d0" if "spacing" in entry else "spacing.d0"
        _check_standstill_spacing(spec.spacing, toml_path, spec.leader, spec.controlled, parsed,
                                  key=key)  # fmt: skip
    return scenario


def _formation_road(
    data: Mapping[str, Any], path: Path, routes: _Routes, route_files: Sequence[Path]
) -> str | None:
    """``[formation] road``: the id of a ``<route>`` whose edges are the road (None if unset).

    Without it the road follows the first platoon's leader's route; with it a leader may leave
    the road by a ramp (its platoon goes on, led by its first member).
    """
    table = data.get("formation")
    if not isinstance(table, Mapping) or "road" not in table:
        return None
    rid = table["road"]
    if not isinstance(rid, str) or rid not in routes.named or not routes.named[rid]:
        files = ", ".join(str(r.name) for r in route_files)
        raise ScenarioError(
            path, "formation.road",
            f"expected the id of a <route> of the routes ({files}): one of "
            f"{', '.join(sorted(routes.named)) or 'none'}, got {rid!r}",
        )  # fmt: skip
    return rid


def _formation(
    data: Mapping[str, Any], path: Path, routes: _Routes, route_files: Sequence[Path]
) -> Formation | None:
    """``[formation]``, validated against the routes' vTypes (None without the table).

    ``vtypes`` lists vType ids (a vTypeDistribution stands for its vTypes) and ``vtype_param``
    names a vType ``<param>`` whose value ``true``, ``1`` or ``yes`` marks the vType; at least
    one of them. ``penetration`` in [0, 1] is the share of those vTypes' vehicles that are
    platoon-capable. The rest are :class:`~controllers.formation.FormationParams`.
    """
    if "formation" not in data:
        return None
    table = _table(data, "formation", path)
    rule_keys = {f.name for f in dataclasses.fields(FormationParams)}
    check_keys(table, FORMATION_KEYS | rule_keys, path, "formation")
    files = ", ".join(str(r.name) for r in route_files)
    types: set[str] = set()
    listed = table.get("vtypes", [])
    if not isinstance(listed, list) or not all(isinstance(v, str) for v in listed):
        raise ScenarioError(
            path, "formation.vtypes", f"expected a list of vType ids, got {listed!r}"
        )
    for i, vt in enumerate(listed):
        if vt in routes.distributions:
            types.update(routes.distributions[vt])
        elif vt in routes.vtypes:
            types.add(vt)
        else:
            raise ScenarioError(
                path, f"formation.vtypes[{i}]",
                f"vType {vt!r} is not defined in the routes ({files}): expected one of "
                f"{', '.join(sorted(routes.vtypes)) or 'none'}",
            )  # fmt: skip
    key = table.get("vtype_param")
    if key is not None:
        if not isinstance(key, str) or not key:
            raise ScenarioError(
                path, "formation.vtype_param", f"expected a vType <param> key, got {key!r}"
            )
        marked = {vt for vt, ps in routes.vtype_params.items()
                  if ps.get(key, "").strip().lower() in CAPABLE_VALUES}  # fmt: skip
        if not marked:
            raise ScenarioError(
                path, "formation.vtype_param",
                f"no vType of the routes ({files}) has <param key={key!r} value=\"true\"/>",
            )  # fmt: skip
        types |= marked
    if not types:
        raise ScenarioError(
            path, "formation",
            "expected vtypes (a list of vType ids) or vtype_param (a vType <param> key) to say "
            "which vehicles are platoon-capable",
        )  # fmt: skip
    share = table.get("penetration", 1.0)
    if not _is_number(share) or not 0.0 <= share <= 1.0:
        raise ScenarioError(
            path, "formation.penetration",
            f"expected a share of the vTypes' vehicles in [0, 1], got {share!r}",
        )  # fmt: skip
    rules = from_table(FormationParams, {k: v for k, v in table.items() if k in rule_keys}, path,
                       "formation")  # fmt: skip
    return Formation(frozenset(types), float(share), rules)


def _check_formation_spacing(
    spacing: Spacing, path: Path, formation: Formation, routes: _Routes
) -> None:
    """``d0`` leaves the standstill gap between two platoon-capable trucks of the longest vType.

    The platoons formed from traffic take the first platoon's spacing (``[spacing]``): two
    trucks of the longest capable vType must not touch at standstill
    (:func:`_check_standstill_spacing`'s rule).
    """
    lengths = []
    for vt in sorted(formation.types):
        raw = routes.vtypes.get(vt, (path, None))[1]
        try:
            lengths.append((float(raw) if raw is not None else ASSUMED_LENGTH, vt))
        except ValueError:
            continue  # refused with its file and key by _length where a vehicle uses it
    if not lengths:
        return
    length, vt = max(lengths)
    need = length + STANDSTILL_GAP
    if spacing.d0 < need - 1e-9:
        raise ScenarioError(
            path, "spacing.d0",
            f"d0 = {spacing.d0} m is too short for the platoons formed from traffic: two trucks "
            f"of vType {vt!r} ({length} m) need their length plus the standstill gap of "
            f"{STANDSTILL_GAP} m centre to centre: expected d0 >= {round(need, 3)} m",
        )  # fmt: skip


def _platoon_entries(data: Mapping[str, Any], path: Path) -> list[tuple[str, Mapping[str, Any]]]:
    """``[platoon]`` (one platoon) or ``[[platoon]]`` entries (several): ``(key, table)`` each."""
    raw = data.get("platoon")
    if raw is None:
        if "formation" in data:  # every platoon forms from traffic
            return []
        raise ScenarioError(path, "platoon", "missing table [platoon] (or [[platoon]] entries)")
    if isinstance(raw, Mapping):
        check_keys(raw, PLATOON_KEYS, path, "platoon")
        return [("platoon", raw)]
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(
            path, "platoon", f"expected a table [platoon] or [[platoon]] entries, got {raw!r}"
        )
    out: list[tuple[str, Mapping[str, Any]]] = []
    for i, entry in enumerate(raw):
        where = f"platoon[{i}]"
        if not isinstance(entry, Mapping):
            raise ScenarioError(path, where, f"expected a table, got {entry!r}")
        check_keys(entry, PLATOON_ENTRY_KEYS, path, where)
        out.append((where, entry))
    return out


def _check_defined(
    path: Path, key: str, vid: str, ids: AbstractSet[str], route_files: Sequence[Path]
) -> None:
    """``vid`` is a vehicle of the routes files, else an error naming ``key``."""
    if vid not in ids:
        raise ScenarioError(
            path, key,
            f"vehicle {vid!r} is not defined in the routes "
            f"({', '.join(str(r.name) for r in route_files)})",
        )  # fmt: skip


def _spacing(table: Mapping[str, Any], path: Path, where: str) -> Spacing:
    """A ``[spacing]`` table (or a ``[[platoon]]`` entry's ``spacing``)."""
    policy = table.get("policy", SpacingPolicy.CONSTANT_SPACING.value)
    try:
        pol = SpacingPolicy(policy)
    except ValueError as e:
        raise ScenarioError(
            path, f"{where}.policy",
            f"expected one of {[p.value for p in SpacingPolicy]}, got {policy!r}",
        ) from e  # fmt: skip
    return from_table(Spacing, {**table, "policy": pol}, path, where)


def _platoon_spec(
    entry: Mapping[str, Any],
    where: str,
    index: int,
    path: Path,
    ids: AbstractSet[str],
    route_files: Sequence[Path],
    routes: Mapping[str, tuple[str, ...]],
    road: Road,
    controller: ControllerConfig,
    speeds: _SpeedRange,
    default_spacing: Spacing,
    leader_t: Mapping[str, Any],
) -> PlatoonSpec:
    """One platoon from its ``[platoon]`` table or ``[[platoon]]`` entry (manoeuvres later)."""
    leader = _string(entry, "leader", path, where, required=True)
    _check_defined(path, f"{where}.leader", leader, ids, route_files)
    members = entry.get("members")
    if not isinstance(members, list) or not members or not all(isinstance(m, str) for m in members):
        raise ScenarioError(
            path, f"{where}.members", f"expected a non-empty list of vehicle ids, got {members!r}"
        )
    if len(set(members)) != len(members) or leader in members:
        raise ScenarioError(path, f"{where}.members", "each vehicle once, and not the leader")
    for i, m in enumerate(members):
        _check_defined(path, f"{where}.members[{i}]", m, ids, route_files)
    topology = entry.get("topology", TOPOLOGIES[0])
    if topology not in TOPOLOGIES:
        raise ScenarioError(
            path, f"{where}.topology", f"expected one of {', '.join(TOPOLOGIES)}, got {topology!r}"
        )
    topo_table: dict[str, Any] = {"topology": Topology(topology)}
    if "F" in entry:
        topo_table["F"] = entry["F"]
    topo = from_table(TopologyParams, topo_table, path, where)
    try:
        topo.check(controller.outer_loop.Q)
    except ParameterError as e:
        raise ScenarioError(path, f"{where}.F", e.message) from e
    lane = entry.get("lane", 0)
    if isinstance(lane, bool) or not isinstance(lane, int) or lane < 0:
        raise ScenarioError(path, f"{where}.lane", f"expected a lane index >= 0, got {lane!r}")
    route = routes[leader]
    if not route or route[0] not in road.edges:
        raise ScenarioError(
            path, f"{where}.leader",
            f"{leader!r} must start on the road of the first platoon's leader (its route "
            f"{', '.join(road.edges[:3])}, ...): it starts on "
            f"{route[0] if route else 'no edge'!r}",
        )  # fmt: skip
    n = road.sumo_lane_count(route[0])
    if lane >= n:
        raise ScenarioError(
            path, f"{where}.lane",
            f"expected a lane of {leader}'s first edge {route[0]!r} (0..{n - 1}), got {lane}",
        )  # fmt: skip
    spacing = default_spacing
    if "spacing" in entry:
        sp = entry["spacing"]
        if not isinstance(sp, Mapping):
            raise ScenarioError(path, f"{where}.spacing", f"expected a table, got {sp!r}")
        check_keys(sp, SPACING_KEYS, path, f"{where}.spacing")
        spacing = _spacing(sp, path, f"{where}.spacing")
    profile = None
    prof, key = (entry["speed_profile"], f"{where}.speed_profile") if "speed_profile" in entry \
        else (leader_t.get("speed_profile"), "leader.speed_profile")  # fmt: skip
    if prof is not None:
        if not isinstance(prof, Mapping):
            raise ScenarioError(path, key, "expected a table with t and v")
        _check_profile_speeds(prof, path, speeds, key)
        profile = from_table(SpeedProfile, prof, path, key)
    return PlatoonSpec(
        name=f"P{index}", leader=leader, members=tuple(members), topology=topo,
        lane=road.road_lane(route[0], lane), spacing=spacing, leader_profile=profile,
        truck_speed_limit=_truck_speed_limit(entry, path, speeds, where),
    )  # fmt: skip


def _check_disjoint(
    specs: Sequence[PlatoonSpec], entries: Sequence[tuple[str, Mapping[str, Any]]], path: Path
) -> None:
    """No vehicle leads or is a member of two platoons."""
    seen: dict[str, str] = {}
    for spec, (where, _) in zip(specs, entries, strict=True):
        keyed = [(f"{where}.members[{i}]", m) for i, m in enumerate(spec.members)]
        for key, vid in [(f"{where}.leader", spec.leader), *keyed]:
            if vid in seen:
                raise ScenarioError(
                    path, key, f"{vid!r} is already in {seen[vid]}: a vehicle is in one platoon"
                )
            seen[vid] = where


def _manoeuvre_platoon(m: Any, i: int, path: Path, specs: Sequence[PlatoonSpec]) -> int:
    """Index of the platoon ``[[manoeuvre]]`` entry ``i`` belongs to.

    Its ``platoon`` (the leader of the platoon) if given; else the platoon of its ``behind``
    (cut-in) or ``vehicle`` (cut-out); else, with a single platoon, that one.
    """
    where = f"manoeuvre[{i}]"
    if not isinstance(m, Mapping):
        raise ScenarioError(path, where, "expected a table")
    leaders = [p.leader for p in specs]
    if "platoon" in m:
        if m["platoon"] not in leaders:
            raise ScenarioError(
                path, f"{where}.platoon",
                f"expected the leader of a platoon ({', '.join(leaders)}), got {m['platoon']!r}",
            )  # fmt: skip
        return leaders.index(m["platoon"])
    if len(specs) == 1:
        return 0
    key = "behind" if m.get("kind") == fsm.Kind.CUT_IN.value else "vehicle"
    vid = m.get(key)
    for j, p in enumerate(specs):
        if vid in p.members or (key == "behind" and vid == p.leader):
            return j
    raise ScenarioError(
        path, f"{where}.platoon",
        f"with several platoons a manoeuvre names its platoon: by {key} (a "
        f"{'member or leader' if key == 'behind' else 'member'} of one), or by platoon = its "
        f"leader ({', '.join(leaders)}); got {key} = {vid!r}",
    )  # fmt: skip


class _Lazy(Generic[_T]):
    """A value computed on its first call (the network is read only if a trigger asks)."""

    def __init__(self, make: Callable[[], _T]) -> None:
        self._make = make
        self._value: _T | None = None

    def __call__(self) -> _T:
        if self._value is None:
            self._value = self._make()
        return self._value


class _Connections:
    """The lanes of an edge that connect to another edge (the network read on the first call)."""

    def __init__(self, net: Callable[[], Any]) -> None:
        self._net = net

    def __call__(self, from_edge: str, to_edge: str) -> tuple[int, ...]:
        net = self._net()
        if not (net.hasEdge(from_edge) and net.hasEdge(to_edge)):
            return ()
        conns = net.getEdge(from_edge).getOutgoing().get(net.getEdge(to_edge), [])
        return tuple(sorted({c.getFromLane().getIndex() for c in conns}))


def _read_net(net_file: Path) -> Any:
    import sumolib

    try:
        return sumolib.net.readNet(str(net_file))
    except Exception as e:  # sumolib raises plain Exceptions / SAX errors
        raise ScenarioError(net_file, "", f"cannot read the SUMO network: {e}") from e


def _edge_lengths(net: Any) -> dict[str, float]:
    """``{edge id: length [m]}`` of the network's normal edges."""
    return {e.getID(): float(e.getLength()) for e in net.getEdges()}


# -- the trucks' speeds and lengths ----------------------------------------------------------
#: SUMO's vType of a vehicle without ``type``.
_DEFAULT_VTYPE = "DEFAULT_VEHTYPE"
#: Length assumed for a vehicle whose vType the routes files do not give a length [m]: the
#: controllers' own default (``controllers.coordinator.RoadState.length``).
ASSUMED_LENGTH: float = RoadState(s=0.0, d=0.0, psi=0.0, v_x=0.0).length
#: ``departSpeed`` values SUMO resolves at insertion; they are not checked on load.
_SUMO_DEPART_SPEEDS = frozenset({"random", "max", "desired", "speedLimit", "last", "avg"})


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


@dataclass(frozen=True, slots=True)
class _SpeedRange:
    """The controlled trucks' longitudinal speed range (8) ``[v_x_min, v_x_max]`` [m/s]."""

    lo: float  # v_x_min [m/s]
    hi: float  # v_x_max [m/s]
    origin: str  # where the bounds come from, for the messages

    @classmethod
    def of(cls, controller: ControllerConfig, vehicle_table: Any) -> _SpeedRange:
        """The range of ``controller``'s vehicle and a description of ``[vehicle]``'s part in it."""
        table = vehicle_table if isinstance(vehicle_table, Mapping) else {}
        origin = f"[vehicle] preset {table.get('preset', 'default')!r}"
        overridden = [k for k in ("v_x_min", "v_x_max") if k in table]
        if overridden:
            origin += f", {' and '.join(overridden)} set in [vehicle]"
        v = controller.vehicle
        return cls(v.v_x_min, v.v_x_max, origin)

    def bounds(self) -> str:
        """``v_x_min = .., v_x_max = .. m/s (origin)``."""
        return f"v_x_min = {self.lo} m/s, v_x_max = {self.hi} m/s of {self.origin}"


def _truck_speed_limit(
    platoon: Mapping[str, Any], path: Path, speeds: _SpeedRange, where: str = "platoon"
) -> float | None:
    """``[platoon] truck_speed_limit``: a speed [m/s] above ``v_x_min``, or None if not given.

    The trucks' legal limit below the lanes' (the EU's 80 km/h = 22.2 m/s): the trucks keep it
    wherever the lane's limit is higher. Above ``v_x_max`` it never binds (allowed); at or below
    ``v_x_min`` it would hold the trucks outside their speed range (8).

    Raises
    ------
    ScenarioError
        Naming ``platoon.truck_speed_limit``, the value and what was expected.
    """
    if "truck_speed_limit" not in platoon:
        return None
    v = platoon["truck_speed_limit"]
    lo = max(speeds.lo, 0.0)
    if not _is_number(v):
        raise ScenarioError(
            path, f"{where}.truck_speed_limit",
            f"expected a speed [m/s] (e.g. 22.2 for 80 km/h), got {v!r}",
        )  # fmt: skip
    if v <= lo:
        raise ScenarioError(
            path, f"{where}.truck_speed_limit",
            f"expected a speed above v_x_min = {lo} m/s ({speeds.bounds()}), got {v!r} m/s",
        )  # fmt: skip
    return float(v)


def _check_profile_speeds(
    prof: Mapping[str, Any], path: Path, speeds: _SpeedRange, key: str = "leader.speed_profile"
) -> None:
    """``[leader.speed_profile] v`` inside the trucks' speed range.

    The followers track the leader's speed, so it must lie in ``[v_x_min, v_x_max]`` (8): with
    the paper's preset (``v_x_min = 10 m/s``) a slower leader would take them out of the LPV
    range (18) that the outer loop's terminal ingredients are computed for; a truck that runs
    from standstill (``v_x_min = 0``, the default) follows a leader that stops. Entries that are
    not numbers are left to ``SpeedProfile``'s own checks.

    Raises
    ------
    ScenarioError
        Naming ``leader.speed_profile.v[j]``, the speed [m/s], its time ``t[j]`` [s] and the range.
    """
    v, t = prof.get("v"), prof.get("t")
    if not isinstance(v, list):
        return
    for j, vj in enumerate(v):
        if not _is_number(vj):
            continue
        if max(speeds.lo, 0.0) <= vj <= speeds.hi:
            continue
        tj = t[j] if isinstance(t, list) and j < len(t) and _is_number(t[j]) else None
        at = f" at t = {tj} s (t[{j}])" if tj is not None else ""
        lower = f"{max(speeds.lo, 0.0)} <= v"
        raise ScenarioError(
            path, f"{key}.v[{j}]",
            f"leader speed {vj} m/s{at} is outside the trucks' speed range: expected "
            f"{lower} <= {speeds.hi} m/s ({speeds.bounds()}; the followers track the leader)",
        )  # fmt: skip


def _check_depart_speeds(controlled: Sequence[str], routes: _Routes, speeds: _SpeedRange) -> None:
    """Each controlled truck's ``departSpeed`` inside ``[v_x_min, v_x_max]`` (8).

    The plant starts from SUMO's speed at departure. A missing ``departSpeed`` is SUMO's default,
    0 m/s; the values SUMO resolves at insertion (``"max"``, ``"desired"``, ...) are not checked.

    Raises
    ------
    ScenarioError
        Naming the routes file, ``vehicle[ID].departSpeed``, the speed [m/s] and the range.
    """
    for vid in controlled:
        veh = routes.vehicles[vid]
        key = f"{veh.tag}[{vid}].departSpeed"
        raw = veh.depart_speed
        if raw is None:
            speed, what = 0.0, "no departSpeed: SUMO inserts the truck at 0.0 m/s"
        elif raw.strip() in _SUMO_DEPART_SPEEDS:
            continue
        else:
            try:
                speed = float(raw)
            except ValueError:
                raise ScenarioError(
                    veh.file, key,
                    f"expected a speed [m/s] or one of {', '.join(sorted(_SUMO_DEPART_SPEEDS))}, "
                    f"got {raw!r}",
                ) from None  # fmt: skip
            what = f"truck {vid!r} departs at {speed} m/s"
        if not (math.isfinite(speed) and speeds.lo <= speed <= speeds.hi):
            raise ScenarioError(
                veh.file, key,
                f"{what}, outside the trucks' speed range: expected {speeds.lo} <= departSpeed "
                f"<= {speeds.hi} m/s ({speeds.bounds()}; the plant starts at this speed)",
            )  # fmt: skip


def _length(vid: str, routes: _Routes) -> tuple[float, str]:
    """Length of vehicle ``vid`` in SUMO [m], and where it comes from (for the messages).

    The vType's ``length``; the longest of a vTypeDistribution's; :data:`ASSUMED_LENGTH` for a
    vType the routes files do not define or that gives no length (SUMO then takes its vClass'
    default).
    """
    vtype = routes.vehicles[vid].vtype
    best: tuple[float, str] | None = None
    for tid in routes.distributions.get(vtype) or (vtype,):
        if tid not in routes.vtypes:
            found = (ASSUMED_LENGTH, f"assumed: vType {tid!r} is not in the routes files")
        else:
            file, raw = routes.vtypes[tid]
            if raw is None:
                found = (ASSUMED_LENGTH, f"assumed: vType {tid!r} gives no length")
            else:
                try:
                    length = float(raw)
                except ValueError:
                    length = math.nan
                if not math.isfinite(length) or length <= 0:
                    raise ScenarioError(
                        file, f"vType[{tid}].length", f"expected a length > 0 [m], got {raw!r}"
                    )
                found = (length, f"vType {tid!r}")
        if best is None or found[0] > best[0]:
            best = found
    assert best is not None
    return best


def _check_standstill_spacing(
    spacing: Spacing,
    path: Path,
    leader: str,
    controlled: Sequence[str],
    routes: _Routes,
    *,
    key: str = "spacing.d0",
) -> None:
    """``[spacing] d0`` leaves the standstill gap between any two adjacent platoon vehicles.

    The desired distance (14) is centre to centre: ``d0 + T_h v_x`` (10) or ``d0`` (9)
    (``controllers.kinematics.Spacing.desired_distance``), so when the platoon stops it is
    ``d0``. The bumpers of a vehicle ``a`` and the one behind it, ``b``, are then
    ``d0 - (L_a + L_b) / 2`` apart (gaps measured as ``controllers.coordinator`` measures them),
    and collision avoidance keeps ``STANDSTILL_GAP`` (2 m): ``d0 >= (L_a + L_b) / 2 +
    STANDSTILL_GAP`` for every pair that can be adjacent, the leader and a controlled truck or
    two controlled trucks (members and cut-in candidates). With 12 m trucks: d0 >= 14 m.

    Raises
    ------
    ScenarioError
        Naming ``spacing.d0``, its value [m], the minimum [m] and the pair that needs it.
    """
    lengths = {vid: _length(vid, routes) for vid in (leader, *controlled)}
    pairs = [(a, b) for i, a in enumerate(controlled) for b in controlled[i + 1 :]]
    pairs += [(leader, b) for b in controlled]
    need, (a, b) = max(
        ((0.5 * (lengths[a][0] + lengths[b][0]) + STANDSTILL_GAP, (a, b)) for a, b in pairs),
        key=lambda x: x[0],
    )
    if spacing.d0 >= need - 1e-9:
        return
    (la, src_a), (lb, src_b) = lengths[a], lengths[b]
    trucks = (
        f"{la} m each, {src_a}" if (la, src_a) == (lb, src_b)
        else f"{la} m, {src_a}; {lb} m, {src_b}"
    )  # fmt: skip
    raise ScenarioError(
        path, key,
        f"d0 = {spacing.d0} m is too short: it is the centre-to-centre distance at standstill "
        f"(d = d0 + T_h v_x, or d0 under constant spacing), and {a} and {b} ({trucks}) need "
        f"half of each length plus the standstill gap of {STANDSTILL_GAP} m "
        f"(controllers.coordinator.STANDSTILL_GAP) not to overlap or touch when the platoon "
        f"stops: expected d0 >= {round(need, 3)} m",
    )  # fmt: skip


def _manoeuvre(
    m: Any,
    i: int,
    path: Path,
    ids: set[str],
    leader: str,
    members: list[str],
    ctx: LoadContext,
    road: Road,
) -> Manoeuvre:
    where = f"manoeuvre[{i}]"
    if not isinstance(m, Mapping):
        raise ScenarioError(path, where, "expected a table")
    check_keys(m, MANOEUVRE_KEYS, path, where)
    kind_s = m.get("kind")
    try:
        kind = fsm.Kind(kind_s)
    except ValueError as e:
        raise ScenarioError(
            path, f"{where}.kind", f"expected 'cut-in' or 'cut-out', got {kind_s!r}"
        ) from e
    vehicle = _string(m, "vehicle", path, where, required=True)
    if vehicle not in ids:
        raise ScenarioError(
            path, f"{where}.vehicle", f"vehicle {vehicle!r} is not defined in the routes"
        )
    behind = m.get("behind")
    target_lane = m.get("target_lane")
    trig = m.get("trigger")
    by_ramp = isinstance(trig, Mapping) and "route" in trig  # the ramp decides the slot or lane
    if by_ramp and (behind if kind is fsm.Kind.CUT_IN else target_lane) is not None:
        key = "behind" if kind is fsm.Kind.CUT_IN else "target_lane"
        raise ScenarioError(
            path, f"{where}.{key}",
            f"a {kind.value} by {{ route = true }} takes its "
            f"{'slot' if key == 'behind' else 'lane'} from the ramp: leave {key} out",
        )  # fmt: skip
    if kind is fsm.Kind.CUT_IN:
        if vehicle in members:
            raise ScenarioError(
                path,
                f"{where}.vehicle",
                f"{vehicle!r} is already a member; a cut-in vehicle comes from outside the platoon",
            )
        if not by_ramp and (behind is None or (behind not in members and behind != leader)):
            raise ScenarioError(
                path,
                f"{where}.behind",
                f"expected the leader or a member ({', '.join([leader, *members])}), "
                f"got {behind!r}",
            )
        if target_lane is not None:
            raise ScenarioError(
                path,
                f"{where}.target_lane",
                "only for a cut-out (a cut-in goes to the platoon's lane)",
            )
    else:
        if vehicle not in members:
            raise ScenarioError(
                path, f"{where}.vehicle", f"{vehicle!r} is not a member of the platoon"
            )
        first = road.edges[0]
        n = road.sumo_lane_count(first)
        if by_ramp:
            pass
        elif (
            isinstance(target_lane, bool)
            or not isinstance(target_lane, int)
            or not 0 <= target_lane < n
        ):
            raise ScenarioError(
                path, f"{where}.target_lane",
                f"expected a lane of the leader's first edge {first!r} (0..{n - 1}), "
                f"got {target_lane!r}",
            )  # fmt: skip
        else:
            target_lane = road.road_lane(first, target_lane)
        if behind is not None:
            raise ScenarioError(path, f"{where}.behind", "only for a cut-in")
    request = fsm.Request(kind, vehicle, behind, target_lane)
    ctx = replace(ctx, where=f"{where}.trigger", request=request)
    return Manoeuvre(request, load_trigger(trig, ctx))


def _fault(f: Any, i: int, path: Path, controlled: Sequence[str]) -> PlantFault:
    """One ``[[fault]]`` entry: a fault injected into a controlled truck's plant."""
    where = f"fault[{i}]"
    if not isinstance(f, Mapping):
        raise ScenarioError(path, where, "expected a table")
    check_keys(f, FAULT_KEYS, path, where)
    vehicle = _string(f, "vehicle", path, where, required=True)
    if vehicle not in controlled:
        raise ScenarioError(
            path, f"{where}.vehicle",
            f"expected a controlled truck ({', '.join(controlled)}), got {vehicle!r}",
        )  # fmt: skip
    t: Any = f.get("t")
    if not _is_number(t) or t < 0:
        raise ScenarioError(path, f"{where}.t", f"expected a time >= 0 [s], got {t!r}")
    yaw_rate = f.get("yaw_rate", 0.0)
    if not _is_number(yaw_rate):
        raise ScenarioError(path, f"{where}.yaw_rate", f"expected a number [rad/s], got "
                                                       f"{yaw_rate!r}")  # fmt: skip
    try:
        return PlantFault(vehicle, float(t), str(f.get("kind")), float(yaw_rate),
                          str(f.get("actuator", "")), str(f.get("mode", "")))  # fmt: skip
    except ParameterError as e:
        raise ScenarioError(path, f"{where}.{e.field}", e.message) from e


def _table(
    data: Mapping[str, Any], key: str, path: Path, *, required: bool = False
) -> dict[str, Any]:
    if key not in data:
        if required:
            raise ScenarioError(path, key, f"missing table [{key}]")
        return {}
    value = data[key]
    if not isinstance(value, Mapping):
        raise ScenarioError(path, key, f"expected a table [{key}], got {value!r}")
    return dict(value)


def _array_of_tables(data: Mapping[str, Any], key: str, path: Path) -> list[Any]:
    value = data.get(key, [])
    if not isinstance(value, list):
        raise ScenarioError(path, key, f"expected [[{key}]] entries, got {value!r}")
    return value


def _string(
    table: Mapping[str, Any], key: str, path: Path, where: str, *, required: bool = False
) -> str:
    value = table.get(key)
    if value is None and not required:
        return ""
    if not isinstance(value, str) or not value:
        raise ScenarioError(
            path, f"{where}.{key}", f"expected a vehicle id (a string), got {value!r}"
        )
    return value
