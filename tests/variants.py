"""Scenario variants for the co-simulation tests: folders written on the fly, and their checks.

The bundled scenarios (``sumo_scenarios/generate.py``) fix one speed, one road and one spacing
each; :func:`make_scenario` writes a scenario folder for any combination of leader speed, road,
manoeuvre, spacing policy and platoon size, with the same SUMO configuration, vehicle types,
background flows and ``platoon.toml`` layout. It reuses ``generate.py``'s templates and writers
(loaded from its file, as ``benchmarks/bench_cosim.py`` does) and ``_networks/build.py``'s
netconvert and options; only the geometry of a curve of another radius is written here, because
``build.py`` keeps its curve's geometry in module constants and writes into its own folder.

Networks are built once (:func:`build_networks`) and copied into every folder that uses them.

Conventions (as in ``generate.py``): vehicle ``V0`` is the SUMO-driven leader on lane 0; the
trucks behind it are ``V1``, ``V2``, ... in road order. SUMO's depart position is the front
bumper; all trucks are 12 m long, so the front-to-front distance of two trucks equals the
distance of their centres of gravity, the spacing ``d`` of (9)/(10).

The check helpers at the end (:func:`envelope_problems`, :func:`manoeuvre_outcome`,
:func:`bumper_gaps`, :func:`worst_lateral_error`) take a run's ``summary.json``, ``events.csv`` and ``timeseries.parquet``.
"""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import subprocess
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd

from controllers.vehicle import VehicleParams
from platoon_cosim import metrics

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "sumo_scenarios"


def _load(name: str, path: Path) -> ModuleType:
    """A private instance of a script module (the scenario folders are not packages)."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: ``sumo_scenarios/generate.py`` and ``sumo_scenarios/_networks/build.py``.
generate = _load("_variants_generate", SCENARIOS / "generate.py")
build = _load("_variants_build", SCENARIOS / "_networks" / "build.py")

# -- the platoon's geometry and spacing ----------------------------------------------------------
#: Length of every truck (``generate.VTYPES``) [m].
TRUCK_LENGTH = float(re.search(r'length="([\d.]+)"', dict(generate.VTYPES)["platoon_truck"])[1])
#: d0 of constant spacing (9) [m].
CS_D0 = 20.0
#: d0 of constant time headway (10) [m]: more than a truck and a 2 m standstill gap.
CTH_D0 = 15.0
#: T_h of constant time headway (10), as ``generate.platoon_toml`` writes it [s].
TIME_HEADWAY = 0.8
#: Spacing policies by name (``[spacing] policy``) -> d0 [m].
D0 = {"constant-spacing": CS_D0, "constant-time-headway": CTH_D0}
#: The default truck's top speed [m/s] (``[vehicle] v_x_max``): SUMO's ``maxSpeed`` of the trucks.
TRUCK_TOP_SPEED = VehicleParams.default_truck().v_x_max
#: Default background demand per lane [veh/h]: half of ``generate.FLOW_PER_LANE``, same mix.
FLOW_PER_LANE = 600.0

assert CTH_D0 > TRUCK_LENGTH + 2.0


def desired_spacing(policy: str, speed: float) -> float:
    """Spacing of one gap, front to front (= CoG to CoG) [m], at ``speed`` [m/s].

    Parameters
    ----------
    policy
        ``"constant-spacing"`` (d0 = :data:`CS_D0`) or ``"constant-time-headway"``
        (d0 = :data:`CTH_D0` plus :data:`TIME_HEADWAY` times the speed).
    speed
        The platoon's speed [m/s].

    Returns
    -------
    float
        The spacing [m].
    """
    if policy == "constant-spacing":
        return CS_D0
    if policy == "constant-time-headway":
        return CTH_D0 + TIME_HEADWAY * speed
    raise ValueError(f"unknown spacing policy {policy!r}")


# -- networks ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Network:
    """A road network the variants run on.

    Attributes
    ----------
    name
        ``"straight"`` or ``"curveR"`` (R the radius of the carriageway's centre [m]).
    files
        Stem of the network's files: ``{files}.net.xml``, ``.nod.xml``, ``.edg.xml``.
    edges
        The route along it (edge ids, space-separated).
    arc
        ``(start, end)`` of the arc along the route [m], ``None`` for a straight road.
    radius
        Radius of the carriageway's centre [m] (``math.inf`` for a straight road).
    """

    name: str
    files: Path
    edges: str
    arc: tuple[float, float] | None = None
    radius: float = math.inf


def curve_sources(
    radius: float,
    approach: float = build.CURVE_APPROACH,
    arc_length: float = build.CURVE_ARC_LENGTH,
    exit_length: float = build.CURVE_EXIT,
    vertex_spacing: float = build.CURVE_VERTEX_SPACING,
) -> tuple[str, str]:
    """Plain-XML nodes and edges of a left-hand curve, the layout of ``curved_highway``.

    A straight ``approach`` along +x (edge ``approach``), a left arc of ``radius`` and
    ``arc_length`` (edge ``arc``, a shape point every ``vertex_spacing`` of arc), a straight
    ``exit_length`` (edge ``exit``); the cross-section of ``build.py`` (lanes, width, speed,
    ``spreadType="center"``: the shapes are the carriageway's centre, lane 1).

    Parameters
    ----------
    radius, approach, arc_length, exit_length
        Geometry [m].
    vertex_spacing
        Arc length between two shape points of the arc [m] (``build.py``'s: 20 m, as OSM and
        netconvert draw arcs).

    Returns
    -------
    tuple of str
        The ``.nod.xml`` and ``.edg.xml`` texts.
    """
    theta = arc_length / radius  # swept angle [rad]
    n = max(1, round(arc_length / vertex_spacing))
    arc = [
        (approach + radius * math.sin(theta * k / n), radius - radius * math.cos(theta * k / n))
        for k in range(n + 1)
    ]
    end = (arc[-1][0] + exit_length * math.cos(theta), arc[-1][1] + exit_length * math.sin(theta))
    f = build._fmt
    nodes = {"start": (0.0, 0.0), "arc_begin": arc[0], "arc_end": arc[-1], "end": end}
    nod = ['<?xml version="1.0" encoding="UTF-8"?>', "<nodes>"]
    nod += [
        f'    <node id="{k}" x="{f(x)}" y="{f(y)}" type="priority"/>' for k, (x, y) in nodes.items()
    ]
    nod.append("</nodes>\n")
    common = (
        f'priority="10" numLanes="{build.LANES}" speed="{build.SPEED:.2f}" '
        f'width="{build.LANE_WIDTH:.2f}" spreadType="center" disallow="pedestrian bicycle"'
    )
    shape = " ".join(f"{f(x)},{f(y)}" for x, y in arc)
    edg = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f"<!-- left arc R = {radius:g} m over {arc_length:g} m, a vertex every "
        f"{arc_length / n:.3g} m (tests/variants.py) -->",
        "<edges>",
        f'    <edge id="approach" from="start" to="arc_begin" {common}/>',
        f'    <edge id="arc" from="arc_begin" to="arc_end" {common} shape="{shape}"/>',
        f'    <edge id="exit" from="arc_end" to="end" {common}/>',
        "</edges>\n",
    ]
    return "\n".join(nod), "\n".join(edg)


def netconvert(stem: Path) -> None:
    """Build ``STEM.net.xml`` from ``STEM.nod.xml`` and ``STEM.edg.xml`` (``build.py``'s options)."""
    subprocess.run(
        [str(build.netconvert_binary()), "--node-files", f"{stem}.nod.xml",
         "--edge-files", f"{stem}.edg.xml", *build.NETCONVERT_OPTIONS,
         "--output-file", f"{stem}.net.xml"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip


def build_curve(folder: Path, radius: float) -> Network:
    """Write and netconvert a curve of ``radius`` [m] into ``folder`` (``build.py``'s options).

    Parameters
    ----------
    folder
        Output folder (created).
    radius
        Radius of the carriageway's centre [m].

    Returns
    -------
    Network
        The curve, its arc from ``build.CURVE_APPROACH`` to the approach plus the arc's length.
    """
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"curve{radius:g}"
    nod, edg = curve_sources(radius)
    Path(f"{stem}.nod.xml").write_text(nod)
    Path(f"{stem}.edg.xml").write_text(edg)
    netconvert(stem)
    arc = (build.CURVE_APPROACH, build.CURVE_APPROACH + build.CURVE_ARC_LENGTH)
    return Network(f"curve{radius:g}", stem, "approach arc exit", arc, radius)


def build_networks(folder: Path) -> dict[str, Network]:
    """The networks of the variants: the bundled straight highway and a 600 m curve.

    Parameters
    ----------
    folder
        Where the networks are put (created).

    Returns
    -------
    dict
        ``{"straight": ..., "curve600": ...}``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for suffix in ("net.xml", "nod.xml", "edg.xml"):
        shutil.copyfile(
            generate.NETWORKS / f"straight_highway.{suffix}", folder / f"straight.{suffix}"
        )
    return {
        "straight": Network("straight", folder / "straight", "highway"),
        "curve600": build_curve(folder, 600.0),
    }


# -- a finished run ------------------------------------------------------------------------------
@dataclass
class Run:
    """A finished ``platoon-cosim run``: what was run (a :class:`Variant`, or a test's own
    scenario), its output folder and its ``summary.json``; the outputs read once, when asked."""

    variant: Any
    out: Path
    summary: dict[str, Any]

    @cached_property
    def events(self) -> pd.DataFrame:
        """``events.csv``, its text columns as text with empty cells as ``""`` (a column empty
        in every row, such as the phases of a run without a phase change, included)."""
        return pd.read_csv(self.out / "events.csv", dtype={"t": float}, keep_default_na=False)

    @cached_property
    def ts(self) -> pd.DataFrame:
        """``timeseries.parquet``."""
        return pd.read_parquet(self.out / "timeseries.parquet")


class RunPool:
    """Runs started on two worker threads (each run ``platoon-cosim run`` in its own process),
    each test waiting for its own; the networks of :func:`build_networks` built once."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.networks = build_networks(root / "networks")
        self.pool = ThreadPoolExecutor(max_workers=2)
        self.futures: dict[str, Future[Run]] = {}

    def start(self, name: str, job: Callable[[], Run]) -> None:
        """Start run ``name`` (once)."""
        if name not in self.futures:
            self.futures[name] = self.pool.submit(job)

    def get(self, name: str) -> Run:
        """Run ``name``, when done."""
        return self.futures[name].result()

    def close(self) -> None:
        """Cancel what has not started."""
        self.pool.shutdown(cancel_futures=True)


# -- scenario folders ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    """What :func:`make_scenario` wrote: the folder and the ids and times the checks need."""

    folder: Path
    leader: str
    members: tuple[str, ...]
    candidates: tuple[str, ...]
    manoeuvre: str | None
    vehicle: str | None  # the truck that cuts in or out
    trigger_time: float | None
    end: float
    spacing: float  # desired spacing at the initial speed [m]


def _vtypes(
    truck_max_speed: float, leader_max_speed: float, leader_speed_factor: float | None
) -> str:
    """``generate.VTYPES`` with the given top speeds of the trucks and of the leader."""
    rows = []
    top = {"platoon_truck": truck_max_speed, "leader_truck": leader_max_speed}
    for vid, attrs in generate.VTYPES:
        if vid in top:
            attrs, n = re.subn(r'maxSpeed="[\d.]+"', f'maxSpeed="{top[vid]:.1f}"', attrs)
            assert n == 1, attrs
        if vid == "leader_truck" and leader_speed_factor is not None:
            attrs += f' speedFactor="{leader_speed_factor:g}"'
        rows.append(f'    <vType id="{vid}" {attrs}/>')
    return "\n".join(rows)


def _flows(end: float, per_lane: float) -> str:
    """``generate.flows`` scaled from ``generate.FLOW_PER_LANE`` to ``per_lane`` veh/h/lane."""
    scale = per_lane / generate.FLOW_PER_LANE
    return re.sub(
        r'vehsPerHour="(\d+)"',
        lambda m: f'vehsPerHour="{round(int(m[1]) * scale)}"',
        generate.flows(end),
    )


def _toml(s: dict[str, Any], extra: str) -> str:
    """``generate.platoon_toml``; without ``[leader.speed_profile]`` when there is no profile."""
    text = generate.platoon_toml({**s, "profile": s["profile"] or ([0.0], [1.0])})
    if s["profile"] is None:  # a free SUMO leader: drop the table (and its blank line)
        text, n = re.subn(r"\[leader\.speed_profile\]\nt = .*\nv = .*\n\n?", "", text)
        assert n == 1, text
    return text + "\n" + extra


def _write_folder(
    dst: Path,
    network: Network,
    title: str,
    end: float,
    vtypes: str,
    rows: list[str],
    flow_per_lane: float,
    toml: str,
) -> None:
    """A scenario folder: the network's files, ``scenario.sumocfg``, the routes (the vehicles
    ``rows`` and background flows) and ``platoon.toml``."""
    dst.mkdir(parents=True, exist_ok=True)
    for suffix in ("net.xml", "nod.xml", "edg.xml"):
        shutil.copyfile(f"{network.files}.{suffix}", dst / f"highway.{suffix}")
    (dst / "scenario.sumocfg").write_text(
        generate.SUMOCFG.format(title=title, end=end, additional="")
    )
    (dst / "routes.rou.xml").write_text(
        generate.ROUTES.format(
            title=title, vtypes=vtypes, edges=network.edges, routes="",
            platoon="\n".join(rows), flows=_flows(end, flow_per_lane),
        )
    )  # fmt: skip
    (dst / "platoon.toml").write_text(toml)


def make_scenario(
    dst: Path,
    network: Network,
    *,
    speed: float,
    policy: str = "constant-spacing",
    manoeuvre: str | None = None,
    n_members: int = 2,
    trigger_time: float = 15.0,
    end: float = 50.0,
    depart_spacing: float | None = None,
    leader_profile: tuple[list[float], list[float]] | str | None = "constant",
    leader_max_speed: float = build.SPEED,
    leader_speed_factor: float | None = None,
    truck_max_speed: float = TRUCK_TOP_SPEED,
    flow_per_lane: float = FLOW_PER_LANE,
    head: float | None = None,
    candidate_offset: float = 0.0,
    safety: dict[str, float] | None = None,
) -> Variant:
    """Write a scenario folder (``scenario.sumocfg``, network, routes, ``platoon.toml``).

    Parameters
    ----------
    dst
        The folder (created).
    network
        The road (:func:`build_networks`).
    speed
        Initial speed of every vehicle of the platoon [m/s]; the leader's constant profile unless
        ``leader_profile`` says otherwise.
    policy
        ``"constant-spacing"`` or ``"constant-time-headway"`` (d0 and T_h: :data:`D0`,
        :data:`TIME_HEADWAY`).
    manoeuvre
        ``"cut-in"`` (truck ``V2`` in lane 1, beside its slot behind ``V1``, cuts in),
        ``"cut-out"`` (member ``V2`` leaves to lane 1) or ``None`` (following only).
    n_members
        Number of platoon members at the start (a cut-in candidate comes on top).
    trigger_time
        Time of the manoeuvre request [s].
    end
        SUMO's end time [s] (also the end of the background flows).
    depart_spacing
        Front-to-front distance of consecutive trucks at departure [m]; the desired spacing at
        ``speed`` by default.
    leader_profile
        ``(t, v)`` breakpoints [s], [m/s] of the leader's speed profile; ``"constant"``: at
        ``speed`` throughout; ``None``: no profile, SUMO drives the leader freely.
    leader_max_speed
        The leader's vType ``maxSpeed`` [m/s]; the lane speed limit by default.
    leader_speed_factor
        The leader's vType ``speedFactor`` (its desired speed over the lane limit), if given.
    truck_max_speed
        The trucks' vType ``maxSpeed`` [m/s] (SUMO's view of them; the plant's limit is
        ``[vehicle] v_x_max``): the default truck's, :data:`TRUCK_TOP_SPEED` (``generate.py``
        has 30 m/s, below the sweep's 33 m/s).
    flow_per_lane
        Background demand per lane [veh/h], the mix of ``generate.flows``.
    head
        Leader's front bumper at departure [m along the route]; by default as
        ``generate.platoon_vehicles`` (at least 300 m), and on a curve such that the whole
        platoon is 50 m into the arc at ``trigger_time`` (for a manoeuvre) or at 10 s.
    candidate_offset
        Offset of the cut-in candidate from its slot [m] (+ ahead); ``generate.py`` uses -6.
    safety
        Entries of a ``[safety]`` table, if any.

    Returns
    -------
    Variant
    """
    if manoeuvre not in (None, "cut-in", "cut-out"):
        raise ValueError(f"unknown manoeuvre {manoeuvre!r}")
    if n_members < (2 if manoeuvre == "cut-out" else 1):
        raise ValueError("a cut-out needs V2 to be a member: n_members >= 2")
    gap = desired_spacing(policy, speed)
    spacing = gap if depart_spacing is None else depart_spacing
    # road order: V1, V2, ...; a cut-in's V2 is the candidate beside its slot behind V1
    n_trucks = n_members + (manoeuvre == "cut-in")
    ids = [f"V{i}" for i in range(1, n_trucks + 1)]
    candidates = ["V2"] if manoeuvre == "cut-in" else []
    members = [v for v in ids if v not in candidates]
    extent = spacing * len(members) + TRUCK_LENGTH  # leader's front to the last truck's rear
    if head is None:
        head = max(300.0, 100.0 + spacing * n_trucks)
        if network.arc is not None:
            t_in = trigger_time if manoeuvre else 10.0
            head = max(head, network.arc[0] + extent + 50.0 - speed * t_in)
    if head - extent < 10.0:
        raise ValueError(f"the platoon does not fit behind head = {head} m")

    rows = [generate.vehicle("V0", "leader_truck", head, 0, speed)]
    pos = head
    for vid in ids:
        if vid in candidates:  # its slot is one gap behind V1, beside the next member
            rows.append(
                generate.vehicle(vid, "platoon_truck", pos - spacing + candidate_offset, 1, speed)
            )
        else:
            pos -= spacing
            rows.append(generate.vehicle(vid, "platoon_truck", pos, 0, speed))

    m: list[dict[str, str]] = []
    if manoeuvre == "cut-in":
        m = [{"kind": '"cut-in"', "vehicle": '"V2"', "behind": '"V1"'}]
    elif manoeuvre == "cut-out":
        m = [{"kind": '"cut-out"', "vehicle": '"V2"', "target_lane": "1"}]
    for entry in m:
        entry["trigger"] = f"{{ time = {float(trigger_time)} }}"
    if leader_profile == "constant":
        leader_profile = ([0.0], [float(speed)])
    elif isinstance(leader_profile, str):
        raise ValueError(f"unknown leader profile {leader_profile!r}")
    title = (
        f"Variant: {speed:g} m/s on {network.name}, {manoeuvre or 'following'}, {policy}, "
        f"{n_members} members"
    )
    s = dict(title=title, members=members, policy=policy, d0=D0[policy], manoeuvres=m,
             profile=None if leader_profile is None else
             ([float(x) for x in leader_profile[0]], [float(x) for x in leader_profile[1]]))  # fmt: skip
    extra = ""
    if safety:
        extra = "[safety]\n" + "".join(f"{k} = {v}\n" for k, v in safety.items())

    vtypes = _vtypes(truck_max_speed, leader_max_speed, leader_speed_factor)
    _write_folder(dst, network, title, end, vtypes, rows, flow_per_lane, _toml(s, extra))
    return Variant(
        folder=dst, leader="V0", members=tuple(members), candidates=tuple(candidates),
        manoeuvre=manoeuvre, vehicle="V2" if manoeuvre else None,
        trigger_time=float(trigger_time) if manoeuvre else None, end=float(end), spacing=gap,
    )  # fmt: skip


@dataclass(frozen=True)
class PlatoonLayout:
    """One platoon of :func:`make_platoons`: ids, where it starts, how it is spaced, its manoeuvre.

    The trucks start one desired spacing apart behind the leader's front bumper at ``head`` [m]
    in ``lane``; a cut-in candidate starts in ``lane + 1`` beside its slot behind ``behind``.
    """

    leader: str
    members: tuple[str, ...]
    head: float  # the leader's front bumper at departure [m along the route]
    lane: int = 0
    policy: str = "constant-spacing"
    manoeuvre: str | None = None  # "cut-in" | "cut-out" | None
    vehicle: str | None = None  # the truck that cuts in (a candidate) or out (a member)
    behind: str | None = None  # cut-in: its slot behind this vehicle
    trigger_time: float = 15.0
    # a member that asks to cut out at trigger_time too: it waits for the first (Remark 2)
    queued_cut_out: str | None = None

    def trucks(self) -> tuple[str, ...]:
        """The platoon's trucks, a cut-in candidate included."""
        extra = (self.vehicle,) if self.manoeuvre == "cut-in" and self.vehicle else ()
        return (*self.members, *extra)


def make_platoons(
    dst: Path,
    network: Network,
    platoons: list[PlatoonLayout],
    *,
    speed: float,
    end: float,
    flow_per_lane: float = FLOW_PER_LANE,
    safety: dict[str, float] | None = None,
    lone: tuple[tuple[str, float, int], ...] = (),
    formation: dict[str, Any] | None = None,
) -> Path:
    """Write a scenario folder with several platoons (``[[platoon]]`` entries) on ``network``.

    Every vehicle departs at ``speed`` [m/s]; each leader holds it (a constant speed profile).
    ``lone`` trucks ``(id, front bumper [m], lane)`` of the platoon trucks' vType depart too,
    driven by SUMO; ``formation`` is a ``[formation]`` table (values as TOML text). Background
    demand as :func:`make_scenario`'s. Returns the folder.
    """
    rows, toml = [], [f"# {len(platoons)} platoons at {speed:g} m/s on {network.name}.", ""]
    rows += [generate.vehicle(vid, "platoon_truck", pos, lane, speed) for vid, pos, lane in lone]
    for layout in platoons:
        gap = desired_spacing(layout.policy, speed)
        rows.append(generate.vehicle(layout.leader, "leader_truck", layout.head, layout.lane,
                                     speed))  # fmt: skip
        pos = {layout.leader: layout.head}
        for i, vid in enumerate(layout.members):
            pos[vid] = layout.head - gap * (i + 1)
            rows.append(generate.vehicle(vid, "platoon_truck", pos[vid], layout.lane, speed))
        if layout.manoeuvre == "cut-in":
            assert layout.vehicle and layout.behind in pos, layout
            rows.append(generate.vehicle(layout.vehicle, "platoon_truck",
                                         pos[layout.behind] - gap, layout.lane + 1, speed))  # fmt: skip
        members = ", ".join(f'"{m}"' for m in layout.members)
        toml += ["[[platoon]]", f'leader = "{layout.leader}"', f"members = [{members}]",
                 f"lane = {layout.lane}", f"speed_profile = {{ t = [0.0], v = [{speed}] }}",
                 f'spacing = {{ policy = "{layout.policy}", d0 = {D0[layout.policy]}, '
                 f"time_headway = {TIME_HEADWAY} }}", ""]  # fmt: skip
    for layout in platoons:
        if layout.manoeuvre is None:
            continue
        toml += ["[[manoeuvre]]", f'kind = "{layout.manoeuvre}"', f'vehicle = "{layout.vehicle}"']
        if layout.manoeuvre == "cut-in":
            toml.append(f'behind = "{layout.behind}"')
        else:
            toml.append(f"target_lane = {layout.lane + 1}")
        toml += [f"trigger = {{ time = {float(layout.trigger_time)} }}", ""]
        if layout.queued_cut_out:
            toml += ["[[manoeuvre]]", 'kind = "cut-out"', f'vehicle = "{layout.queued_cut_out}"',
                     f"target_lane = {layout.lane + 1}",
                     f"trigger = {{ time = {float(layout.trigger_time)} }}", ""]  # fmt: skip
    if safety:
        toml += ["[safety]", *(f"{k} = {v}" for k, v in safety.items()), ""]
    if formation is not None:
        toml += ["[formation]", *(f"{k} = {v}" for k, v in formation.items()), ""]
    title = f"{len(platoons)} platoons at {speed:g} m/s on {network.name}"
    vtypes = _vtypes(TRUCK_TOP_SPEED, build.SPEED, None)
    _write_folder(dst, network, title, end, vtypes, rows, flow_per_lane, "\n".join(toml))
    return dst


# -- checks --------------------------------------------------------------------------------------
def envelope_problems(summary: dict[str, Any], *, emergency_braking: bool = False) -> list[str]:
    """The figures of ``tests/test_cosim.py::test_envelope_holds`` a run is beyond, with values.

    a_x at most 2 m/s², the 2 s mean at least -3.5 m/s², the 1 s jerk at most 2.5 m/s³, the
    lateral jerk at most 5 m/s³; every lane change finished in under 10 s with at most 1 m/s²
    beyond the curve (0.5 s mean) and at most 5 m/s³ of lateral jerk; peak slip fractions below
    1; and no emergency braking unless ``emergency_braking`` allows it. The limits are
    :mod:`platoon_cosim.metrics`'.

    Parameters
    ----------
    summary
        The run's ``summary.json``.
    emergency_braking
        Whether collision-avoidance braking (an ``emergency braking:`` event) is acceptable;
        then the longitudinal figures are those of normal driving, its intervals left out.

    Returns
    -------
    list of str
        One entry per figure beyond its limit (empty: the run is inside the envelope).
    """
    env = summary["envelope"]
    o = env["overall"]
    if emergency_braking and env["events"]["emergency_braking"]:
        # its intervals are held to the emergency envelope (d_emergency, jerk_emergency, by the
        # controller's own bounds): the normal one applies to the rest (README, "normal_driving")
        o = env["normal_driving"]["overall"]
    out = []

    def check(name: str, value: float | None, ok: bool) -> None:
        if value is None or not ok:
            out.append(f"{name} = {value}")

    check("a_x_max_mps2", o["a_x_max_mps2"], (o["a_x_max_mps2"] or 0) <= metrics.ACCELERATION_MAX)
    check("a_x_2s_min_mps2", o["a_x_2s_min_mps2"],
          (o["a_x_2s_min_mps2"] or 0) >= -metrics.DECELERATION_MAX)  # fmt: skip
    check("jerk_1s_max_mps3", o["jerk_1s_max_mps3"],
          (o["jerk_1s_max_mps3"] or 0) <= metrics.JERK_MAX + 1e-6)  # fmt: skip
    check("lateral_jerk_05s_max_mps3", o["lateral_jerk_05s_max_mps3"],
          (o["lateral_jerk_05s_max_mps3"] or 0) <= metrics.LATERAL_JERK_MAX)  # fmt: skip
    for lc in env["lane_changes"]:
        tag = f"lane change {lc['vehicle']} {lc['from_lane']}->{lc['to_lane']} at {lc['t_start']:.2f} s"
        if not lc["finished"]:
            out.append(f"{tag}: unfinished")
        elif lc["duration_s"] >= metrics.LANE_CHANGE_DURATION_MAX:
            out.append(f"{tag}: duration_s = {lc['duration_s']:.2f}")
        x = lc["lateral_excess_05s_max_mps2"]
        if x is not None and x > metrics.LATERAL_EXCESS_MAX:
            out.append(f"{tag}: lateral_excess_05s_max_mps2 = {x:.3f}")
        j = lc["lateral_jerk_05s_max_mps3"]
        if j is not None and j > metrics.LATERAL_JERK_MAX:
            out.append(f"{tag}: lateral_jerk_05s_max_mps3 = {j:.3f}")
    for axle in ("front", "rear"):
        f = env["peak_slip_fraction"][axle]
        check(f"peak_slip_fraction.{axle}", f, f is not None and f < metrics.SLIP_FRACTION_MAX)
    if not emergency_braking and env["events"]["emergency_braking"]:
        out.append(f"emergency_braking events = {env['events']['emergency_braking']}")
    return out


VF, GG, LC = "vehicle-following", "gap-generation", "lane-changing"


def manoeuvre_outcome(events: pd.DataFrame, trigger_time: float) -> tuple[str, str]:
    """How the manoeuvre requested at ``trigger_time`` ended, from ``events.csv``.

    Parameters
    ----------
    events
        The run's events (``t, vehicle, from_phase, to_phase, reason``).
    trigger_time
        The request's time [s].

    Returns
    -------
    tuple of str
        ``(outcome, reason)``: ``outcome`` is ``"completed"`` (lane-changing back to
        vehicle-following, regular), ``"timeout"`` (completed by the supervisor, a ``timeout:``
        reason), ``"aborted"`` (an ``abort:`` reason), ``"rejected"`` (the request was refused),
        ``"not started"`` or ``"unfinished"`` (still in a manoeuvre phase at the end, the last
        phase reason given); ``reason`` is the deciding event's.
    """
    ev = events[events["t"] >= trigger_time - 1e-6].fillna("")
    for r in ev.itertuples():
        if str(r.reason).startswith("request ") and "rejected" in str(r.reason):
            return "rejected", str(r.reason)
    switches = ev[ev["from_phase"] != ev["to_phase"]]
    if switches.empty or switches.iloc[0]["from_phase"] != VF:
        return "not started", ""
    for r in switches.iloc[1:].itertuples():
        if r.to_phase == VF:
            reason = str(r.reason)
            if reason.startswith("abort:"):
                return "aborted", reason
            if reason.startswith("timeout:"):
                return "timeout", reason
            return ("completed" if r.from_phase == LC else "aborted"), reason
    return "unfinished", str(switches.iloc[-1]["reason"])


def bumper_gaps(
    ts: pd.DataFrame, width: float = 2.55, length: float = TRUCK_LENGTH
) -> pd.DataFrame:
    """Bumper-to-bumper gap of each truck to the nearest truck ahead whose body overlaps it.

    For a straight road along +x (the bundled straight highway): for each time and truck the
    nearest other controlled truck ahead (larger x) within ``width`` laterally gives
    ``x_ahead - x - length``; a truck that follows the leader (``predecessor`` ``V0``, which the
    time series does not hold) takes the ``gap`` column if it is smaller.

    Parameters
    ----------
    ts
        The run's time series.
    width, length
        Truck width and length [m].

    Returns
    -------
    pandas.DataFrame
        ``t, vehicle, ahead, gap`` (one row per truck and step that has a vehicle ahead).
    """
    rows = []
    for t, g in ts.groupby("t", sort=True):
        x, y = g["x"].to_numpy(float), g["y"].to_numpy(float)
        vids = g["vehicle"].to_numpy()
        col = g["gap"].to_numpy(float)
        pred = g["predecessor"].to_numpy()
        for i in range(len(g)):
            dx = x - x[i]
            ok = (dx > 0) & (np.abs(y - y[i]) < width)
            best, ahead = math.inf, ""
            if ok.any():
                j = int(np.flatnonzero(ok)[np.argmin(dx[ok])])
                best, ahead = float(dx[j] - length), str(vids[j])
            if pred[i] not in set(vids) and np.isfinite(col[i]) and col[i] < best:
                best, ahead = float(col[i]), str(pred[i])
            if np.isfinite(best):
                rows.append((float(t), str(vids[i]), ahead, best))
    return pd.DataFrame(rows, columns=["t", "vehicle", "ahead", "gap"])


def worst_lateral_error(ts: pd.DataFrame, lane_changes: list[dict[str, Any]]) -> pd.Series:
    """The row of the largest ``|e_y|`` outside the trucks' lane changes.

    A lane change counts from its start to its end as :func:`platoon_cosim.metrics.lane_changes`
    gives them (``summary["envelope"]["lane_changes"]``; an unfinished one to the end of the
    run); during it ``e_y`` starts a lane width from the new centreline by design.

    Parameters
    ----------
    ts
        The run's time series.
    lane_changes
        The run's lane changes.

    Returns
    -------
    pandas.Series
        The time series' row (``t``, ``vehicle``, ``phase``, ``e_y``, ...).
    """
    outside = np.ones(len(ts), dtype=bool)
    for lc in lane_changes:
        end = lc["t_end"] if lc["t_end"] is not None else math.inf
        during = (ts["vehicle"] == lc["vehicle"]) & ts["t"].between(lc["t_start"], end)
        outside &= ~during.to_numpy()
    rest = ts[outside]
    return rest.loc[rest["e_y"].abs().idxmax()]
