"""Traffic and energy figures of one finished run, from SUMO's own outputs (pure parsing).

Reads what :class:`~platoon_cosim.sumo_adapter.SumoAdapter` has SUMO write with
``study_outputs=True`` (``tripinfo.xml`` with the emissions device, ``statistics.xml``,
``edgedata.xml``, ``collisions.xml``, ``emission_classes.json``, and the fcd of every vehicle,
``fcd.parquet``, or ``fcd.xml`` in older study folders, read by
:func:`platoon_cosim.outputs.read_fcd`); nothing here runs SUMO. :func:`traffic_metrics` gives
one flat row of figures for a batch study, :func:`edge_metrics` SUMO's meandata per edge,
:func:`drag_energy` the air drag energy of the platoon's trucks with and without a drag
reduction behind (and ahead of) another truck.

Units: SUMO's emissions device writes ``fuel_abs`` and ``CO2_abs`` in **mg** (SUMO 1.28; the
ratio CO2 / fuel of the diesel classes, 3.1, confirms it); the figures here are in **g**
(``*_g``) and **g/km**.

Platoon drag is not in SUMO's figures
-------------------------------------
SUMO's emission models (HBEFA, PHEMlight) compute a vehicle's emissions from its own speed,
acceleration and slope only: a truck in another's slipstream emits exactly what it would emit
alone. SUMO's maintainers say so: "Platooning effects on drag and consumption/emissions are
not yet modelled (#11601)" (J. Erdmann, eclipse-sumo/sumo issue #15573, 2024-10-10; the open
feature requests are eclipse-sumo/sumo #10587, "model platooning effects on
consumption/emissions", and #11601, "model platooning effects on fuel consumption"). The fuel
and CO2 figures of :func:`traffic_metrics` are therefore SUMO's, without any platoon effect,
and :func:`drag_energy` computes the air-drag energy the project's trucks spend with and
without a gap-dependent drag reduction, reported beside SUMO's figures, never in their place.

No published gap-to-drag-reduction table could be retrieved for this module (searched: NREL /
McAuliffe et al. 2017-2018 track tests, Zabat et al. 1995 PATH, Hussein & Rakha 2021 fits,
Vegendla et al., Humphreys & Bevly; the stored sources gave abstracts only, with single points
and fuel savings, not a drag-reduction curve). :func:`drag_energy` therefore takes the curve as
a required argument (:class:`DragReductionCurve`, with its source) and has no default.
"""

from __future__ import annotations

import itertools
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from controllers.vehicle import VehicleParams
from platoon_cosim.errors import SimulationError
from platoon_cosim.outputs import read_fcd
from platoon_cosim.sumo_adapter import STUDY_OUTPUTS

__all__ = [
    "DragReductionCurve",
    "distances",
    "drag_energy",
    "edge_metrics",
    "read_tripinfo",
    "throughput",
    "traffic_metrics",
]

TRIPINFO = "tripinfo.xml"
MG_PER_G = 1000.0
M_PER_KM = 1000.0
S_PER_H = 3600.0
J_PER_KJ = 1000.0
#: A jump in ``t`` of more than this many nominal steps breaks the integration of a truck's
#: drag power (as in :mod:`platoon_cosim.metrics`).
_MAX_STEP_RATIO = 1.5

#: Columns of :func:`read_tripinfo`.
TRIPINFO_COLUMNS = (
    "id", "vtype", "depart_s", "arrival_s", "duration_s", "route_length_m", "time_loss_s",
    "arrived", "vaporized", "fuel_mg", "co2_mg",
)  # fmt: skip

#: Columns of :func:`edge_metrics`.
EDGE_COLUMNS = (
    "edge", "begin_s", "end_s", "sampled_s", "density_veh_per_km", "lane_density_veh_per_km",
    "speed_mps", "occupancy_pct", "flow_veh_per_h", "entered", "left", "departed", "arrived",
)  # fmt: skip


def _path(out_dir: Path, name: str) -> Path:
    path = Path(out_dir) / name
    if not path.is_file():
        raise SimulationError(
            f"{path} is missing: run SUMO with SumoAdapter(..., output_dir=..., "
            "study_outputs=True) (or run_loop(..., study_outputs=True))"
        )
    return path


def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SimulationError(f"{path}: not a complete SUMO output ({e})") from e


def _float(el: ET.Element, name: str, default: float = math.nan) -> float:
    value = el.get(name)
    return default if value is None or value == "" else float(value)


# -- tripinfo --------------------------------------------------------------------------------------
def read_tripinfo(out_dir: Path) -> pd.DataFrame:
    """SUMO's ``tripinfo.xml`` as a table, one row per vehicle.

    Parameters
    ----------
    out_dir
        The run's output folder.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`TRIPINFO_COLUMNS`: ``depart_s``, ``arrival_s`` (-1 for a vehicle still
        running at the end), ``duration_s`` (for those: up to the end), ``route_length_m`` (the
        distance driven, up to the end for those still running; not for a vehicle moved by
        ``moveToXY``, see :func:`distances`), ``time_loss_s``, ``arrived``
        (it reached its destination: ``arrival >= 0`` and not removed, ``vaporized`` empty),
        ``fuel_mg``, ``co2_mg`` (the emissions device; NaN without it).
    """
    root = _parse(_path(out_dir, TRIPINFO))
    rows = []
    for el in root.iter("tripinfo"):
        em = el.find("emissions")
        arrival = _float(el, "arrival")
        vaporized = el.get("vaporized", "") or ""
        rows.append({
            "id": el.get("id", ""),
            "vtype": el.get("vType", ""),
            "depart_s": _float(el, "depart"),
            "arrival_s": arrival,
            "duration_s": _float(el, "duration"),
            "route_length_m": _float(el, "routeLength"),
            "time_loss_s": _float(el, "timeLoss"),
            "arrived": arrival >= 0.0 and vaporized == "",
            "vaporized": vaporized,
            "fuel_mg": math.nan if em is None else _float(em, "fuel_abs"),
            "co2_mg": math.nan if em is None else _float(em, "CO2_abs"),
        })  # fmt: skip
    return pd.DataFrame(rows, columns=list(TRIPINFO_COLUMNS))


# -- statistics, collisions ------------------------------------------------------------------------
def _statistics(out_dir: Path) -> dict[str, float]:
    """The run-level counts of ``statistics.xml`` (all vehicles, platoon included)."""
    root = _parse(_path(out_dir, STUDY_OUTPUTS["statistics"]))
    perf, tele, safety = root.find("performance"), root.find("teleports"), root.find("safety")
    if perf is None or tele is None or safety is None:
        raise SimulationError(f"{out_dir}: statistics.xml lacks performance/teleports/safety")
    return {
        "sim_time_s": _float(perf, "end") - _float(perf, "begin"),
        "teleports_total": _float(tele, "total"),
        "teleports_jam": _float(tele, "jam"),
        "teleports_yield": _float(tele, "yield"),
        "teleports_wrong_lane": _float(tele, "wrongLane"),
        "collisions_total": _float(safety, "collisions"),
        "emergency_stops_total": _float(safety, "emergencyStops"),
        "emergency_braking_total": _float(safety, "emergencyBraking"),
    }


def _collision_pairs(out_dir: Path) -> set[tuple[str, str]]:
    """The distinct (collider, victim) pairs of ``collisions.xml``."""
    root = _parse(_path(out_dir, STUDY_OUTPUTS["collisions"]))
    return {(el.get("collider", ""), el.get("victim", "")) for el in root.iter("collision")}


# -- edges -----------------------------------------------------------------------------------------
def edge_metrics(out_dir: Path) -> pd.DataFrame:
    """SUMO's meandata of every edge over the whole run (``edgedata.xml``), all vehicles.

    ``--edgedata-output`` writes one interval (the run's begin to its end) with every edge
    that had traffic; it has no vehicle filter, so the figures include the platoon's trucks.

    Parameters
    ----------
    out_dir
        The run's output folder.

    Returns
    -------
    pandas.DataFrame
        One row per edge and interval, columns :data:`EDGE_COLUMNS`: ``sampled_s`` (vehicle
        seconds on the edge), ``density_veh_per_km`` (vehicles per km of the edge, all lanes),
        ``lane_density_veh_per_km`` (per km of lane), ``speed_mps`` (space-mean speed:
        distance / vehicle time on the edge), ``occupancy_pct``, ``flow_veh_per_h``
        (density times speed, Edie's flow), and the counts ``entered``, ``left`` (crossing
        the edge's ends), ``departed``, ``arrived``. NaN where SUMO wrote no value (no traffic).
    """
    root = _parse(_path(out_dir, STUDY_OUTPUTS["edgedata"]))
    rows = []
    for interval in root.iter("interval"):
        begin, end = _float(interval, "begin"), _float(interval, "end")
        for el in interval.iter("edge"):
            rows.append({
                "edge": el.get("id", ""),
                "begin_s": begin,
                "end_s": end,
                "sampled_s": _float(el, "sampledSeconds", 0.0),
                "density_veh_per_km": _float(el, "density"),
                "lane_density_veh_per_km": _float(el, "laneDensity"),
                "speed_mps": _float(el, "speed"),
                "occupancy_pct": _float(el, "occupancy"),
                "flow_veh_per_h": _float(el, "flow"),
                "entered": _float(el, "entered", 0.0),
                "left": _float(el, "left", 0.0),
                "departed": _float(el, "departed", 0.0),
                "arrived": _float(el, "arrived", 0.0),
            })  # fmt: skip
    return pd.DataFrame(rows, columns=list(EDGE_COLUMNS))


# -- fcd: throughput and distances ----------------------------------------------------------------
@dataclass(frozen=True)
class _FcdScan:
    passed: tuple[str, ...]  # vehicles that passed the measurement point, in order
    distance_m: dict[str, float]  # distance driven by each vehicle [m]


def _scan_fcd(
    out_dir: Path, edge: str | None, pos: float, exclude: Collection[str] = ()
) -> _FcdScan:
    """One pass over the fcd: who passes (``edge``, ``pos``), and how far each drove."""
    try:
        fcd = read_fcd(out_dir, ("t", "id", "speed", "lane", "pos"))
    except SimulationError as e:
        raise SimulationError(
            f"{e}; traffic figures need the fcd of every vehicle: run SUMO with "
            "SumoAdapter(..., output_dir=..., study_outputs=True) (or run_loop(..., "
            "study_outputs=True))"
        ) from e
    times = np.unique(fcd["t"].to_numpy())
    step = float(np.median(np.diff(times))) if len(times) > 1 else 0.0  # SUMO's step [s]
    speed_sum = fcd["speed"].fillna(0.0).groupby(fcd["id"], sort=False).sum()
    distance = {str(v): float(d) * step for v, d in speed_sum.items()}
    if edge is None:
        return _FcdScan((), distance)
    prefix = edge + "_"
    lane = fcd["lane"]
    on_edge = lane.str.startswith(prefix) & lane.str[len(prefix) :].str.isdigit()
    before_pos = (on_edge & (fcd["pos"] < pos)).to_numpy()  # NaN pos: not before
    # the record's step number (steps without any vehicle have no rows in the parquet)
    k = np.rint((fcd["t"].to_numpy() - times[0]) / step) if step > 0.0 else np.zeros(len(fcd))
    rows = pd.DataFrame({"id": fcd["id"], "k": k, "before": before_pos})
    rows = rows[~rows["id"].isin(set(exclude))]
    rows = rows.reset_index().sort_values(["id", "k", "index"], kind="stable")
    same = rows["id"].eq(rows["id"].shift()) & rows["k"].eq(rows["k"].shift() + 1)
    # on the edge before pos at one step, at or beyond it (or off the edge) at the next
    crossing = rows[same & rows["before"].shift(fill_value=False) & ~rows["before"]]
    first = crossing.drop_duplicates("id").sort_values(["k", "index"], kind="stable")
    return _FcdScan(tuple(str(v) for v in first["id"]), distance)


def throughput(
    out_dir: Path, edge: str, pos: float, *, exclude: Collection[str] = ()
) -> tuple[int, list[str]]:
    """Vehicles that pass the point ``pos`` of ``edge`` in the run, from the fcd.

    A vehicle passes when one fcd record (every SUMO step) has it on the edge before ``pos``
    and its next has it at or beyond ``pos`` on the edge, or off the edge (it went on to the
    next edge). Exact to the step; a vehicle that departs at or beyond ``pos`` does not pass,
    and one that arrives within one step beyond ``pos`` is not seen passing.

    Parameters
    ----------
    out_dir
        The run's output folder.
    edge
        The measurement edge (SUMO id).
    pos
        The measurement point along the edge [m], from its start.
    exclude
        Vehicle ids not counted (the platoon's).

    Returns
    -------
    tuple
        The number of vehicles that passed, and their ids in the order they passed.
    """
    scan = _scan_fcd(out_dir, edge, pos, exclude)
    return len(scan.passed), list(scan.passed)


def distances(out_dir: Path) -> dict[str, float]:
    """Distance each vehicle drove in the run [m]: the sum of its fcd speeds times the step.

    Used for the per-km energy figures instead of tripinfo's ``routeLength``, which for a
    vehicle moved by ``moveToXY``/``moveTo`` (the platoon's trucks) is not the distance driven:
    SUMO 1.28 adds the edge's length each time such a vehicle is filed on another lane of the
    same edge (a cut-in truck of the default scenario "drives" 31.8 km in 90 s at 20 m/s).
    """
    return _scan_fcd(out_dir, None, 0.0).distance_m


# -- emission classes ------------------------------------------------------------------------------
def _emission_classes(out_dir: Path, override: Mapping[str, str] | None) -> dict[str, str]:
    """Emission class by vType: ``emission_classes.json``, then ``override`` on top."""
    path = Path(out_dir) / STUDY_OUTPUTS["emission_classes"]
    table: dict[str, str] = {}
    if path.is_file():
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SimulationError(f"{path}: cannot read the emission classes ({e})") from e
        table = {str(t): str(v["emission_class"]) for t, v in raw.items()}
    table.update(override or {})
    return table


def _classes_of(vtypes: pd.Series, classes: Mapping[str, str]) -> str:
    """The distinct emission classes of a group's vTypes, sorted, comma separated."""
    found = sorted({classes.get(str(t), "unknown") for t in vtypes.unique()})
    return ",".join(found)


# -- all of it -------------------------------------------------------------------------------------
def _mean(x: pd.Series) -> float:
    return float(x.mean()) if len(x) else math.nan


def _energy(group: pd.DataFrame, driven: Mapping[str, float], prefix: str) -> dict[str, float]:
    """Fuel and CO2 of a group [g] and per km driven [g/km] (SUMO's emissions device)."""
    km = sum(driven.get(str(v), 0.0) for v in group["id"]) / M_PER_KM
    fuel = float(group["fuel_mg"].sum(min_count=1)) / MG_PER_G
    co2 = float(group["co2_mg"].sum(min_count=1)) / MG_PER_G
    return {
        f"{prefix}_distance_km": km,
        f"{prefix}_fuel_g": fuel,
        f"{prefix}_co2_g": co2,
        f"{prefix}_fuel_g_per_km": fuel / km if km > 0.0 else math.nan,
        f"{prefix}_co2_g_per_km": co2 / km if km > 0.0 else math.nan,
    }


def traffic_metrics(
    out_dir: Path,
    *,
    platoon_ids: Collection[str],
    measurement_edge: str | None = None,
    measurement_pos: float | None = None,
    emission_classes: Mapping[str, str] | None = None,
    timeseries: pd.DataFrame | None = None,
    vehicle: VehicleParams | None = None,
    drag_curve: DragReductionCurve | None = None,
) -> dict[str, float | str]:
    """One row of traffic and energy figures of a finished run.

    **Background traffic** is every vehicle of the tripinfo not in ``platoon_ids``. Its trip
    figures are means over the vehicles that **arrived** (reached their destination before the
    end); vehicles still running at the end (tripinfo ``arrival = -1``, written with
    ``study_outputs``) are left out of them, because their trips are cut short, and are
    counted in ``background_unfinished``. Energy counts every vehicle, arrived or not: what it
    emitted during the run.

    Parameters
    ----------
    out_dir
        The run's output folder (``SumoAdapter(..., study_outputs=True)``).
    platoon_ids
        The platoon's vehicles (leader, members, cut-in trucks): not background.
    measurement_edge, measurement_pos
        The throughput's measurement point: edge id and position along it [m]. Without them
        the throughput is NaN.
    emission_classes
        vType -> emission class, on top of those of ``emission_classes.json`` (what SUMO used),
        for outputs written without it; only the stated class changes, not SUMO's figures (to
        give SUMO another class, use ``SumoAdapter(emission_classes=...)``).
    timeseries, vehicle, drag_curve
        The run's ``timeseries.parquet``, the trucks' parameters and a drag reduction curve:
        with all three, the platoon's air-drag energy (:func:`drag_energy`) is added next to
        SUMO's fuel figures; otherwise those keys are NaN.

    Returns
    -------
    dict
        ``sim_time_s``; ``background_vehicles``, ``background_arrived``,
        ``background_unfinished`` (counts); ``background_throughput_veh_per_h`` (background
        vehicles that passed the measurement point, :func:`throughput`, per hour of simulated
        time) and ``background_passed`` (their number); ``background_mean_travel_time_s``
        (tripinfo ``duration``), ``background_mean_time_loss_s`` (``timeLoss``),
        ``background_mean_speed_mps`` (mean of ``routeLength / duration``), over the arrived
        (NaN if none); ``collisions_total``, ``emergency_stops_total``,
        ``emergency_braking_total``, ``teleports_total``, ``teleports_jam``,
        ``teleports_yield``, ``teleports_wrong_lane`` (``statistics.xml``, all vehicles: SUMO
        does not split them); ``collisions_background`` and ``collisions_platoon`` (distinct
        collider-victim pairs of ``collisions.xml`` without and with a platoon vehicle);
        for ``background`` and ``platoon``: ``*_vehicles`` (platoon), ``*_distance_km`` (the
        distance driven, :func:`distances`), ``*_fuel_g``, ``*_co2_g``, ``*_fuel_g_per_km``,
        ``*_co2_g_per_km`` (SUMO's emission model, no platoon drag effect) and
        ``*_emission_classes`` (a string: the classes of the group's vTypes, comma
        separated); ``platoon_drag_energy_kj``, ``platoon_drag_energy_reduced_kj``,
        ``platoon_drag_saved_share`` (:func:`drag_energy`, all trucks of ``timeseries``; NaN
        without a curve).
    """
    trips = read_tripinfo(out_dir)
    stats = _statistics(out_dir)
    platoon = {str(v) for v in platoon_ids}
    is_platoon = trips["id"].isin(platoon)
    bg, pl = trips[~is_platoon], trips[is_platoon]
    done = bg[bg["arrived"]]
    sim_time = stats["sim_time_s"]

    out: dict[str, float | str] = {"sim_time_s": sim_time}
    out["background_vehicles"] = float(len(bg))
    out["background_arrived"] = float(len(done))
    out["background_unfinished"] = float((bg["arrival_s"] < 0.0).sum())
    if measurement_edge is not None and measurement_pos is None:
        raise ValueError("measurement_edge needs measurement_pos (the point along it [m])")
    scan = _scan_fcd(out_dir, measurement_edge, measurement_pos or 0.0, platoon)
    if measurement_edge is not None:
        n = len(scan.passed)
        out["background_passed"] = float(n)
        out["background_throughput_veh_per_h"] = (
            n / (sim_time / S_PER_H) if sim_time > 0.0 else math.nan
        )
    else:
        out["background_passed"] = math.nan
        out["background_throughput_veh_per_h"] = math.nan
    out["background_mean_travel_time_s"] = _mean(done["duration_s"])
    out["background_mean_time_loss_s"] = _mean(done["time_loss_s"])
    speed = done["route_length_m"] / done["duration_s"].where(done["duration_s"] > 0.0)
    out["background_mean_speed_mps"] = _mean(speed.dropna())

    out.update({k: v for k, v in stats.items() if k != "sim_time_s"})
    pairs = _collision_pairs(out_dir)
    with_platoon = {p for p in pairs if p[0] in platoon or p[1] in platoon}
    out["collisions_background"] = float(len(pairs - with_platoon))
    out["collisions_platoon"] = float(len(with_platoon))

    classes = _emission_classes(out_dir, emission_classes)
    out["platoon_vehicles"] = float(len(pl))
    out.update(_energy(bg, scan.distance_m, "background"))
    out["background_emission_classes"] = _classes_of(bg["vtype"], classes)
    out.update(_energy(pl, scan.distance_m, "platoon"))
    out["platoon_emission_classes"] = _classes_of(pl["vtype"], classes)

    drag = {"drag_energy_kj": math.nan, "drag_energy_reduced_kj": math.nan,
            "drag_saved_share": math.nan}  # fmt: skip
    if timeseries is not None and vehicle is not None and drag_curve is not None:
        drag = drag_energy(timeseries, vehicle, drag_curve, trucks=platoon)["all"]
    out["platoon_drag_energy_kj"] = drag["drag_energy_kj"]
    out["platoon_drag_energy_reduced_kj"] = drag["drag_energy_reduced_kj"]
    out["platoon_drag_saved_share"] = drag["drag_saved_share"]
    return out


# -- platoon drag ----------------------------------------------------------------------------------
Table = tuple[tuple[float, float], ...]


def _check_table(name: str, table: Table) -> None:
    gaps = [float(g) for g, _ in table]
    if any(g < 0.0 for g in gaps) or any(b <= a for a, b in itertools.pairwise(gaps)):
        raise ValueError(f"DragReductionCurve.{name}: gaps must be >= 0 m and increasing")
    if any(not 0.0 <= float(r) < 1.0 for _, r in table):
        raise ValueError(f"DragReductionCurve.{name}: reductions must be in [0, 1)")


@dataclass(frozen=True)
class DragReductionCurve:
    """Drag reduction of a truck in a platoon against the bumper gap, by position.

    Each table is ``((gap [m], reduction [-]), ...)`` with increasing gaps; the truck's air
    drag is ``(1 - reduction) rho c_d A v^2 / 2``. Between two gaps the reduction is
    interpolated linearly; below the first gap it is the first gap's; beyond the last gap it
    is 0 (no interaction beyond the published range: end a table where the reduction is
    negligible).

    Parameters
    ----------
    following
        A truck behind another and with no truck behind it (trailing position): the
        reduction against its gap to the truck ahead.
    source
        Where the numbers come from (authors, title, venue, year, table or figure).
    leading
        A truck with a truck behind it and none ahead (lead position): the reduction against
        the gap of the truck behind; empty: none.
    middle
        A truck with a truck both ahead and behind: the reduction against its gap to the truck
        ahead. ``None``: ``1 - (1 - following(gap ahead)) (1 - leading(gap behind))``, both
        effects combined as independent factors (an assumption of this module, not data).
    """

    following: Table
    source: str
    leading: Table = ()
    middle: Table | None = None

    def __post_init__(self) -> None:
        if not self.following:
            raise ValueError("DragReductionCurve.following: needs at least one (gap, reduction)")
        if not self.source.strip():
            raise ValueError("DragReductionCurve.source: say where the numbers come from")
        _check_table("following", self.following)
        _check_table("leading", self.leading)
        if self.middle is not None:
            _check_table("middle", self.middle)

    @staticmethod
    def _at(table: Table | None, gap: np.ndarray) -> np.ndarray:
        """The table's reduction at ``gap`` [m] (0 where ``gap`` is NaN or beyond it)."""
        out = np.zeros_like(gap, dtype=float)
        if not table:
            return out
        g = np.array([p[0] for p in table], dtype=float)
        r = np.array([p[1] for p in table], dtype=float)
        ok = np.isfinite(gap) & (gap <= g[-1])
        out[ok] = np.interp(gap[ok], g, r)
        return out

    def reduction(self, gap_ahead: np.ndarray, gap_behind: np.ndarray) -> np.ndarray:
        """Drag reduction [-] of a truck with these gaps [m] (NaN: no truck there)."""
        ahead = np.isfinite(gap_ahead)
        behind = np.isfinite(gap_behind)
        f = self._at(self.following, gap_ahead)
        lead = self._at(self.leading, gap_behind)
        both = 1.0 - (1.0 - f) * (1.0 - lead)
        if self.middle is not None:
            both = self._at(self.middle, gap_ahead)
        return np.where(ahead & behind, both, np.where(ahead, f, np.where(behind, lead, 0.0)))


#: A gap-to-drag-reduction curve derived from a published measurement, for the trailing truck
#: only. Nuszkowski, J., Smith, H., McKinney, M., McMahan, N., Wilder, B., Boehringer, E.,
#: Clarkson, B., Littleton, C. and Parker, K. (2017), "Increasing the on-road fuel economy by
#: trailing at a safe distance", Proc. IMechE Part D: J. Automobile Engineering,
#: doi:10.1177/0954407017703233 (abstract): a 10.7 m box truck trailing another at 28 m/s saw
#: the air velocity in front of it reduced by 8.5 %, 6.5 % and 3.8 % at trailing distances of
#: 3.1, 4.7 and 6.3 truck lengths (33.2, 50.3 and 67.4 m, taken as bumper gaps), and its fuel
#: economy rise by 7.4-8.0 %, 8.2-9.0 % and 6.5-7.7 %. With the drag proportional to the
#: square of the approaching air's velocity (this module's assumption), the drag reduction is
#: ``1 - (1 - r)^2``: 16.3 %, 12.6 % and 7.5 %. Below 33 m (the platoons' gaps) the curve holds
#: its first value, beyond 67 m none: conservative for close platoons, whose trailing trucks
#: save more (the measurements stop at 33 m); the leading truck's saving is not counted.
NUSZKOWSKI_2017 = DragReductionCurve(
    following=tuple(
        (round(k * 10.7, 1), round(1.0 - (1.0 - r) ** 2, 4))
        for k, r in ((3.1, 0.085), (4.7, 0.065), (6.3, 0.038))
    ),
    source="Nuszkowski et al. (2017), Proc. IMechE D, doi:10.1177/0954407017703233: the air "
    "velocity ahead of a trailing 10.7 m box truck at 28 m/s, 8.5/6.5/3.8 % lower at 3.1/4.7/"
    "6.3 truck lengths; drag taken as its square",
)


def drag_energy(
    ts: pd.DataFrame,
    vehicle: VehicleParams,
    curve: DragReductionCurve,
    *,
    trucks: Collection[str] | None = None,
    dt: float | None = None,
) -> dict[str, dict[str, float]]:
    """Each truck's air-drag energy with and without the platoon's drag reduction.

    The drag power is ``P = rho c_d A v^3 / 2`` (``VehicleParams.rho_air``, ``c_d_A``; ``v =
    max(v_x, 0)``), integrated by the trapezoidal rule between consecutive rows of a truck
    (never across a jump in ``t`` of more than 1.5 steps); with the reduction, ``P (1 -
    r(t))``, ``r`` from ``curve`` with the truck's ``gap`` to its ``predecessor`` (when the
    predecessor is one of ``trucks``) and the ``gap`` of the truck whose predecessor it is
    (when that one is a truck with rows at the same ``t``). ``gap`` is the bumper gap to the
    *desired* predecessor, which during a cut-in or a lane change is not always the vehicle
    physically ahead in the lane.

    Parameters
    ----------
    ts
        Time series with columns ``t`` [s], ``vehicle``, ``v_x`` [m/s], ``gap`` [m] (NaN or
        empty: none) and ``predecessor`` (the recorder's ``timeseries.parquet``).
    vehicle
        The trucks' parameters (``rho_air`` [kg/m^3], ``c_d_A`` [m^2]).
    curve
        The gap-to-drag-reduction curve (:data:`NUSZKOWSKI_2017` is one, derived from a
        published measurement).
    trucks
        Ids whose wake reduces a follower's drag; None: every ``predecessor`` (an intruding
        car then counts as a truck: pass the platoon's ids to exclude it).
    dt
        Nominal step [s]; by default the median step of ``t``.

    Returns
    -------
    dict
        By truck id and ``"all"`` (the sum over trucks): ``drag_energy_kj`` (without
        reduction), ``drag_energy_reduced_kj``, ``drag_saved_kj`` [kJ], ``drag_saved_share``
        (saved over without; NaN with no drag energy), ``drafting_time_s`` (time with a
        reduction > 0) [s].
    """
    need = {"t", "vehicle", "v_x", "gap", "predecessor"}
    if missing := need - set(ts.columns):
        raise ValueError(f"drag_energy: the time series lacks the columns {sorted(missing)}")
    if ts.empty:
        return {"all": _drag_row(0.0, 0.0, 0.0)}
    k = 0.5 * vehicle.rho_air * vehicle.c_d_A  # [kg/m] (drag force / v^2)
    f = ts[["t", "vehicle", "v_x", "gap", "predecessor"]].copy()
    f["vehicle"] = f["vehicle"].astype(str)
    f["predecessor"] = f["predecessor"].where(f["predecessor"].notna(), "").astype(str)
    f["gap"] = pd.to_numeric(f["gap"], errors="coerce").astype(float)
    f["key"] = np.round(f["t"].to_numpy(float), 6)
    wake = set(f["predecessor"]) - {""} if trucks is None else {str(v) for v in trucks}
    ahead = f["gap"].where(f["predecessor"].isin(wake) & (f["predecessor"] != f["vehicle"]))
    f["gap_ahead"] = ahead
    # the truck behind: a row whose predecessor is this truck, at the same time
    rows = f.loc[f["gap_ahead"].notna(), ["key", "predecessor", "gap_ahead"]]
    nearest = rows.groupby(["key", "predecessor"])["gap_ahead"].min().rename("gap_behind")
    behind = nearest.reset_index().rename(columns={"predecessor": "vehicle"})
    f = f.merge(behind, on=["key", "vehicle"], how="left")
    f["r"] = curve.reduction(f["gap_ahead"].to_numpy(float), f["gap_behind"].to_numpy(float))
    step = float(np.median(np.diff(np.unique(f["key"])))) if dt is None else dt
    out: dict[str, dict[str, float]] = {}
    tot = np.zeros(3)
    for vid, g in f.sort_values("t").groupby("vehicle", sort=True):
        t = g["t"].to_numpy(float)
        v = np.maximum(g["v_x"].to_numpy(float), 0.0)
        p = k * v**3  # [W]
        pr = p * (1.0 - g["r"].to_numpy(float))
        h = np.diff(t)
        ok = h <= _MAX_STEP_RATIO * step + 1e-9 if np.isfinite(step) else np.zeros_like(h, bool)
        e = float(np.sum((0.5 * (p[1:] + p[:-1]) * h)[ok])) / J_PER_KJ
        er = float(np.sum((0.5 * (pr[1:] + pr[:-1]) * h)[ok])) / J_PER_KJ
        drafting = float(np.sum((h * (g["r"].to_numpy(float)[:-1] > 0.0))[ok]))
        out[str(vid)] = _drag_row(e, er, drafting)
        tot += (e, er, drafting)
    out["all"] = _drag_row(*tot)
    return out


def _drag_row(e: float, er: float, drafting: float) -> dict[str, float]:
    return {
        "drag_energy_kj": float(e),
        "drag_energy_reduced_kj": float(er),
        "drag_saved_kj": float(e - er),
        "drag_saved_share": float((e - er) / e) if e > 0.0 else math.nan,
        "drafting_time_s": float(drafting),
    }
