"""Loading a scenario folder: SUMO's ``.sumocfg`` plus ``platoon.toml``, validated before any run.

Every key a user can write is checked on load: unknown keys, vehicle ids that the routes do not
define, values out of range, a SUMO step length that is not tau2 or a tau1 that is not a whole
multiple of it are errors that name the file, the key and what was expected (DESIGN.md §4).
Nothing is run on a bad scenario.

``platoon.toml`` (documented key by key in the README):

.. code-block:: toml

    [platoon]
    leader = "V0"                        # SUMO-driven (human) leader
    members = ["V1", "V3"]               # controlled trucks, front to back
    topology = "predecessor-following"   # | "predecessor-leader-following"
                                         # | "two-predecessor-following"
    lane = 0                             # the platoon's lane index (0 = rightmost)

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

plus the optional parameter tables ``[vehicle]``, ``[outer_loop]``, ``[inner_loop]``
(:mod:`platoon_cosim.config`), ``[safety]`` (``controllers.decision.SafetyParams``) and
``[truck]`` (geometry of the controlled trucks in SUMO).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controllers import decision as fsm
from controllers.errors import ParameterError
from controllers.kinematics import Spacing, SpacingPolicy
from controllers.platoon import SpeedProfile
from controllers.topology import Topology, TopologyParams
from platoon_cosim.config import (
    TABLES,
    ControllerConfig,
    from_table,
    load_controller_config,
    read_toml,
)
from platoon_cosim.errors import ScenarioError

TOPOLOGIES = tuple(t.value for t in Topology)
PLATOON_TOML = "platoon.toml"


@dataclass(frozen=True, slots=True)
class TimeTrigger:
    """Fires at SUMO's simulation time ``time`` [s]."""

    time: float

    def due(self, t: float, step: float) -> bool:
        """Whether the trigger fires in the step that ends at ``t``."""
        return t - step < self.time <= t + 1e-9


#: Triggers a manoeuvre may have. SUMO-event triggers (induction loops, ramps) slot in here.
Trigger = TimeTrigger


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


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    sumocfg: Path
    net_file: Path
    route_files: tuple[Path, ...]
    step_length: float  # SUMO's step length [s] (== tau2)
    end: float | None  # SUMO's end time [s], if the config sets one
    leader: str
    members: tuple[str, ...]
    topology: TopologyParams
    lane: int
    spacing: Spacing
    leader_profile: SpeedProfile | None
    manoeuvres: tuple[Manoeuvre, ...]
    controller: ControllerConfig = field(default_factory=ControllerConfig.truck)
    safety: fsm.SafetyParams = field(default_factory=fsm.SafetyParams)
    truck: TruckGeometry = field(default_factory=TruckGeometry)
    routes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # edges by vehicle id

    @property
    def vehicle_ids(self) -> frozenset[str]:
        """Every vehicle id the routes define."""
        return frozenset(self.routes)

    @property
    def name(self) -> str:
        """The scenario folder's name."""
        return self.sumocfg.parent.name

    @property
    def controlled(self) -> tuple[str, ...]:
        """Every controlled truck: members and cut-in candidates."""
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


# -- the SUMO configuration ------------------------------------------------------------------
def _sumocfg_values(path: Path) -> dict[str, str]:
    """``{option: value}`` of a ``.sumocfg`` (SUMO's XML configuration format)."""
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError as e:
        raise ScenarioError(path, "", "file not found") from e
    except ET.ParseError as e:
        raise ScenarioError(path, "", f"is not valid XML: {e}") from e
    values: dict[str, str] = {}
    for section in root:
        for option in section:
            if "value" in option.attrib:
                values[option.tag] = option.attrib["value"]
    return values


def _routes(path: Path) -> dict[str, tuple[str, ...]]:
    """The edges of every vehicle and trip a routes file defines, by id (flows are not read)."""
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError as e:
        raise ScenarioError(path, "", "route file not found") from e
    except ET.ParseError as e:
        raise ScenarioError(path, "", f"is not valid XML: {e}") from e
    named = {
        r.attrib["id"]: r.attrib.get("edges", "") for r in root.iter("route") if "id" in r.attrib
    }
    out: dict[str, tuple[str, ...]] = {}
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
        out[a["id"]] = tuple(edges.split())
    return out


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
    routes: dict[str, tuple[str, ...]] = {}
    for rf in route_files:
        routes.update(_routes(rf))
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
    known = {"platoon", "spacing", "leader", "manoeuvre", "safety", "truck", *TABLES}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ScenarioError(
            toml_path, unknown[0], f"unknown table; expected some of {', '.join(sorted(known))}"
        )
    controller = load_controller_config(
        toml_path, {k: data[k] for k in TABLES if k in data}, defaults=ControllerConfig.truck()
    )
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

    platoon = _table(data, "platoon", toml_path, required=True)
    _keys(platoon, {"leader", "members", "topology", "lane", "F"}, toml_path, "platoon")
    leader = _string(platoon, "leader", toml_path, "platoon", required=True)
    members = platoon.get("members")
    if not isinstance(members, list) or not members or not all(isinstance(m, str) for m in members):
        raise ScenarioError(
            toml_path,
            "platoon.members",
            f"expected a non-empty list of vehicle ids, got {members!r}",
        )
    if len(set(members)) != len(members) or leader in members:
        raise ScenarioError(toml_path, "platoon.members", "each vehicle once, and not the leader")
    topology = platoon.get("topology", TOPOLOGIES[0])
    if topology not in TOPOLOGIES:
        raise ScenarioError(
            toml_path,
            "platoon.topology",
            f"expected one of {', '.join(TOPOLOGIES)}, got {topology!r}",
        )
    topo_table: dict[str, Any] = {"topology": Topology(topology)}
    if "F" in platoon:
        topo_table["F"] = platoon["F"]
    topo = from_table(TopologyParams, topo_table, toml_path, "platoon")
    try:
        topo.check(controller.outer_loop.Q)
    except ParameterError as e:
        raise ScenarioError(toml_path, "platoon.F", e.message) from e
    lane = platoon.get("lane", 0)
    if isinstance(lane, bool) or not isinstance(lane, int) or lane < 0:
        raise ScenarioError(toml_path, "platoon.lane", f"expected a lane index >= 0, got {lane!r}")
    for key, vid in [
        ("platoon.leader", leader),
        *((f"platoon.members[{i}]", m) for i, m in enumerate(members)),
    ]:
        if vid not in ids:
            raise ScenarioError(
                toml_path,
                key,
                f"vehicle {vid!r} is not defined in the routes "
                f"({', '.join(str(r.name) for r in route_files)})",
            )
    if not routes[leader]:
        raise ScenarioError(
            toml_path, "platoon.leader", f"vehicle {leader!r} has no route (the road follows it)"
        )

    spacing_t = _table(data, "spacing", toml_path)
    _keys(spacing_t, {"policy", "d0", "time_headway"}, toml_path, "spacing")
    policy = spacing_t.get("policy", SpacingPolicy.CONSTANT_SPACING.value)
    try:
        pol = SpacingPolicy(policy)
    except ValueError as e:
        raise ScenarioError(
            toml_path,
            "spacing.policy",
            f"expected one of {[p.value for p in SpacingPolicy]}, got {policy!r}",
        ) from e
    spacing = from_table(Spacing, {**spacing_t, "policy": pol}, toml_path, "spacing")

    leader_t = _table(data, "leader", toml_path)
    _keys(leader_t, {"speed_profile"}, toml_path, "leader")
    profile = None
    if "speed_profile" in leader_t:
        prof = leader_t["speed_profile"]
        if not isinstance(prof, Mapping):
            raise ScenarioError(toml_path, "leader.speed_profile", "expected a table with t and v")
        profile = from_table(SpeedProfile, prof, toml_path, "leader.speed_profile")

    manoeuvres = tuple(
        _manoeuvre(m, i, toml_path, ids, leader, members)
        for i, m in enumerate(_array_of_tables(data, "manoeuvre", toml_path))
    )
    safety = from_table(fsm.SafetyParams, _table(data, "safety", toml_path), toml_path, "safety")
    truck = from_table(TruckGeometry, _table(data, "truck", toml_path), toml_path, "truck")
    return Scenario(
        sumocfg=sumocfg, net_file=net_file, route_files=route_files, step_length=step_length,
        end=end, leader=leader, members=tuple(members), topology=topo, lane=lane,
        spacing=spacing, leader_profile=profile, manoeuvres=manoeuvres, controller=controller,
        safety=safety, truck=truck, routes=routes,
    )  # fmt: skip


def _manoeuvre(
    m: Any, i: int, path: Path, ids: set[str], leader: str, members: list[str]
) -> Manoeuvre:
    where = f"manoeuvre[{i}]"
    if not isinstance(m, Mapping):
        raise ScenarioError(path, where, "expected a table")
    _keys(m, {"kind", "vehicle", "behind", "target_lane", "trigger"}, path, where)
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
    if kind is fsm.Kind.CUT_IN:
        if vehicle in members:
            raise ScenarioError(
                path,
                f"{where}.vehicle",
                f"{vehicle!r} is already a member; a cut-in vehicle comes from outside the platoon",
            )
        if behind is None or (behind not in members and behind != leader):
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
        if isinstance(target_lane, bool) or not isinstance(target_lane, int) or target_lane < 0:
            raise ScenarioError(
                path, f"{where}.target_lane", f"expected a lane index >= 0, got {target_lane!r}"
            )
        if behind is not None:
            raise ScenarioError(path, f"{where}.behind", "only for a cut-in")
    trig = m.get("trigger")
    if not isinstance(trig, Mapping) or not trig:
        raise ScenarioError(path, f"{where}.trigger", "expected a table such as { time = 120.0 }")
    if set(trig) != {"time"}:
        other = sorted(set(trig) - {"time"})
        raise ScenarioError(
            path, f"{where}.trigger.{other[0] if other else 'time'}",
            "only { time = t } triggers are supported in this version (induction loops and "
            "ramps come with the SUMO-event triggers)",
        )  # fmt: skip
    t = trig["time"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise ScenarioError(path, f"{where}.trigger.time", f"expected a time >= 0 [s], got {t!r}")
    return Manoeuvre(fsm.Request(kind, vehicle, behind, target_lane), TimeTrigger(float(t)))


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


def _keys(table: Mapping[str, Any], allowed: set[str], path: Path, where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(
            path,
            f"{where}.{unknown[0]}",
            f"unknown key; expected one of: {', '.join(sorted(allowed))}",
        )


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
