"""The paper's Section V.B side by side with ours: Figs. 9-13, Table II, the envelope, a study.

What the notebooks ``notebooks/03_following_curved.ipynb``, ``04_cut_in.ipynb``,
``05_cut_out.ipynb`` and ``07_traffic_impact.ipynb`` show is computed here, so that they only
call the library:

* :func:`run_case` runs a bundled scenario of Section V.B (:data:`PAPER_CASES`) in SUMO, with
  a short setting for the tests (``seconds``: the run's end, and the manoeuvre requested early);
* :func:`following_figure` (Fig. 9) and :func:`manoeuvre_figure` (Figs. 10-13) draw a run in
  the paper's style, phases shaded (:data:`platoon_cosim.plots.PHASE_COLOURS`), plus the
  accelerations against the envelope (DESIGN.md section 8);
* :func:`phase_times`, :func:`envelope_table`, :func:`truck_table` and
  :func:`paper_vs_measured` are the tables;
* :func:`short_study`, :func:`traffic_table` and :func:`traffic_paper_vs_measured` serve the
  batch study (:mod:`platoon_cosim.study`).

Every paper number here is quoted from the paper's text (Section V.B, Tables II and III);
the figure or table it comes from is named next to it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from controllers.vehicle import VehicleParams
from platoon_cosim import metrics, plots
from platoon_cosim.config import ControllerConfig

__all__ = [
    "NOTEBOOK_SECONDS_ENV",
    "PAPER_CASES",
    "SHORT_TRIGGER_S",
    "TRAFFIC_COLUMNS",
    "CaseRun",
    "PaperCase",
    "envelope_table",
    "following_figure",
    "manoeuvre_figure",
    "measured_milestones",
    "notebook_seconds",
    "paper_vs_measured",
    "phase_spans",
    "phase_times",
    "run_case",
    "short_study",
    "traffic_paper_vs_measured",
    "traffic_table",
    "truck_table",
]

#: The environment variable that shortens the notebooks' runs [s] (the tests set 25).
NOTEBOOK_SECONDS_ENV = "PLATOON_NOTEBOOK_SECONDS"
#: In a shortened run, the manoeuvre is requested at this time [s] (instead of the scenario's).
SHORT_TRIGGER_S = 3.0
#: Standard gravity [m/s^2].
G = 9.81


@dataclass(frozen=True, slots=True)
class PaperCase:
    """One experiment of Section V.B and the bundled scenario that reproduces it.

    Parameters
    ----------
    scenario
        Name of the bundled scenario (a folder of ``sumo_scenarios/``).
    figure
        The paper's figure, e.g. ``"Fig. 10"``.
    kind
        ``"following"``, ``"cut-in"`` or ``"cut-out"``.
    description
        One line: leader, spacing policy (the paper's words).
    request_s
        Paper: time of the cut-in/cut-out request [s] (start of gap generation; for the
        cut-out, whose figures shade no gap-generation phase, the time V2 leaves).
    lane_change_s
        Paper: time the lane change starts [s] (V2 cuts in / leaves).
    formed_s
        Paper: time the new platoon is formed [s] (back to vehicle-following).
    """

    scenario: str
    figure: str
    kind: str
    description: str
    request_s: float | None = None
    lane_change_s: float | None = None
    formed_s: float | None = None


#: The experiments of Section V.B, by scenario. Phase times from the paper's text.
PAPER_CASES: dict[str, PaperCase] = {
    c.scenario: c
    for c in (
        PaperCase("following_curved", "Fig. 9", "following",
                  "curved road, leader on an acceleration profile, T_h = 0.8 s, d0 = 20 m, "
                  "predecessor-following (Section V.B.1)"),
        # "At 120 s, the vehicle platoon switches to the gap-generation phase. Vehicle V2 cuts
        # into the platoon at 130 s ... At 140 s, a new vehicle platoon ... is formulated."
        PaperCase("cut_in_constant_speed", "Fig. 10", "cut-in",
                  "straight road, leader at 20 m/s, constant spacing d0 = 20 m (Section V.B.2)",
                  120.0, 130.0, 140.0),
        # "At 150 s ... gap-generation phase. Vehicle V2 cuts into the platoon at 175 s ...
        # At 190 s, a new vehicle platoon ..."
        PaperCase("cut_in_varying_speed", "Fig. 11", "cut-in",
                  "straight road, time-varying leader speed, d0 = 10 m, T_h = 0.8 s "
                  "(Section V.B.2)", 150.0, 175.0, 190.0),
        # "vehicle V2 leaves the platoon at 120 s. At 130 s, a new vehicle platoon ..."
        PaperCase("cut_out_constant_speed", "Fig. 12", "cut-out",
                  "straight road, leader at 20 m/s, constant spacing d0 = 20 m (Section V.B.3)",
                  120.0, 120.0, 130.0),
        # "vehicle V2 leaves the platoon at 120 s. At 135 s, a new vehicle platoon ..."
        PaperCase("cut_out_varying_speed", "Fig. 13", "cut-out",
                  "straight road, time-varying leader speed, d0 = 10 m, T_h = 0.8 s "
                  "(Section V.B.3)", 120.0, 120.0, 135.0),
    )
}  # fmt: skip


def notebook_seconds(environ: Mapping[str, str]) -> float | None:
    """The short run length a notebook is asked for, from :data:`NOTEBOOK_SECONDS_ENV`.

    Parameters
    ----------
    environ
        The environment (``os.environ``).

    Returns
    -------
    float or None
        The run's end [s], ``None`` when unset or empty (the scenario's full length).

    Raises
    ------
    ValueError
        When the value is not a positive number of seconds.
    """
    raw = environ.get(NOTEBOOK_SECONDS_ENV, "").strip()
    if not raw:
        return None
    try:
        seconds = float(raw)
    except ValueError as e:
        raise ValueError(f"{NOTEBOOK_SECONDS_ENV}={raw!r}: expected seconds, e.g. 25") from e
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{NOTEBOOK_SECONDS_ENV}={raw!r}: expected a positive number of seconds")
    return seconds


# -- running ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseRun:
    """A finished run of a :class:`PaperCase`.

    Parameters
    ----------
    case
        The experiment.
    out
        The run's output folder (``timeseries.parquet``, ``events.csv``, ``summary.json``...).
    timeseries
        The trucks' time series (:data:`platoon_cosim.recorder.TIMESERIES_COLUMNS`).
    events
        ``events.csv``.
    summary
        ``summary.json``.
    leader
        The leader's ``t`` [s] and ``v_x`` [m/s] (SUMO's speed, from ``fcd.parquet``).
    end
        The run's end [s].
    trigger_s
        When the manoeuvre was requested in this run [s] (``None`` without one).
    """

    case: PaperCase
    out: Path
    timeseries: pd.DataFrame
    events: pd.DataFrame
    summary: dict[str, Any]
    leader: pd.DataFrame
    end: float
    trigger_s: float | None


def run_case(
    name: str, folder: Path, *, seconds: float | None = None, seed: int | None = None
) -> CaseRun:
    """Run the bundled scenario ``name`` of :data:`PAPER_CASES` in SUMO, into ``folder``.

    The scenario is copied to ``folder/scenario`` and run into ``folder/run``. With
    ``seconds`` the run ends there and a manoeuvre is requested at :data:`SHORT_TRIGGER_S`
    (by :func:`platoon_cosim.study.apply_variant`), so that a short run still shows it.

    Parameters
    ----------
    name
        A key of :data:`PAPER_CASES`.
    folder
        An empty or new folder (a temporary one in the notebooks).
    seconds
        End of the run [s]; ``None``: the scenario's own end and trigger.
    seed
        SUMO's seed (default: the scenario's).

    Returns
    -------
    CaseRun
    """
    from platoon_cosim import study
    from platoon_cosim.cli import SCENARIOS_DIR
    from platoon_cosim.outputs import read_fcd
    from platoon_cosim.run import run_scenario
    from platoon_cosim.scenario import load_scenario

    case = PAPER_CASES[name]
    folder = Path(folder)
    copy = folder / "scenario"
    shutil.copytree(SCENARIOS_DIR / name, copy, dirs_exist_ok=True)
    scenario = load_scenario(copy / "scenario.sumocfg")
    trigger: float | None = None
    if scenario.manoeuvres:
        trigger = getattr(scenario.manoeuvres[0].trigger, "time", None)  # a TimeTrigger's
        if seconds is not None and (trigger is None or trigger > SHORT_TRIGGER_S):
            study.apply_variant(copy, {"manoeuvre[0].trigger": {"time": SHORT_TRIGGER_S}})
            scenario = load_scenario(copy / "scenario.sumocfg")
            trigger = SHORT_TRIGGER_S
    out = folder / "run"
    summary = run_scenario(scenario, out, end=seconds, seed=seed, force=True)
    fcd = read_fcd(out, columns=("t", "id", "speed"))
    lead = fcd[fcd["id"] == scenario.leader]
    leader = pd.DataFrame({"t": lead["t"].to_numpy(float), "v_x": lead["speed"].to_numpy(float)})
    return CaseRun(
        case=case,
        out=out,
        timeseries=pd.read_parquet(out / "timeseries.parquet"),
        events=pd.read_csv(out / "events.csv"),
        summary=summary,
        leader=leader,
        end=float(summary["sim_time_s"]),
        trigger_s=trigger,
    )


# -- figures ------------------------------------------------------------------------------------
def phase_spans(ts: pd.DataFrame) -> list[tuple[float, float, str]]:
    """The platoon's phases as time spans, from the time series' ``phase`` column.

    Parameters
    ----------
    ts
        Time series with columns ``t`` [s] and ``phase`` (the first row of each time counts).

    Returns
    -------
    list of (float, float, str)
        ``(start [s], end [s], phase)`` in time order, consecutive equal phases merged.
    """
    return plots._phase_spans(ts) if not ts.empty else []


def _figure(n: int, title: str) -> tuple[Any, Any]:
    """A figure of ``n`` stacked panels sharing t (no pyplot: any backend shows it)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 2.5 * n + 0.8), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    fig.suptitle(title, x=0.01, ha="left", fontsize=10)
    return fig, axes


def _shade(axes: Sequence[Any], spans: list[tuple[float, float, str]]) -> None:
    """Shade every non-following phase on every panel, as in Figs. 10-13."""
    for ax in axes:
        for start, end, ph in spans:
            if ph != "vehicle-following":
                ax.axvspan(start, end, color=plots.PHASE_COLOURS.get(ph, "#eeeeee"), zorder=0)


def _phase_handles() -> tuple[list[Any], list[str]]:
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=c, edgecolor="0.5") for c in plots.PHASE_COLOURS.values()]
    return handles, [f"{p} phase" for p in plots.PHASE_COLOURS]


def _panels(
    axes: Sequence[Any],
    ts: pd.DataFrame,
    leader: pd.DataFrame | None,
    panels: Sequence[tuple[str, str]],
) -> dict[str, str]:
    """Draw ``(column, label)`` panels, one line per truck; the colours by truck."""
    colours: dict[str, str] = {}
    for i, (vid, g) in enumerate(ts.groupby("vehicle", sort=True)):
        colours[str(vid)] = f"C{i + 1}"  # C0 is the leader's
        g = g.sort_values("t")
        for ax, (col, _label) in zip(axes, panels, strict=False):
            ax.plot(g["t"], g[col], color=colours[str(vid)], linewidth=1.2, label=str(vid))
    if leader is not None and not leader.empty:
        for ax, (col, _label) in zip(axes, panels, strict=False):
            if col == "v_x":
                ax.plot(leader["t"], leader["v_x"], color="k", linestyle="--", linewidth=1.2,
                        label="V0 (leader, SUMO)")  # fmt: skip
    for ax, (_col, label) in zip(axes, panels, strict=False):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    return colours


def following_figure(ts: pd.DataFrame, leader: pd.DataFrame | None = None, title: str = "") -> Any:
    """Fig. 9 (vehicle-following on the curved road) from a run's time series.

    Panels: (a) longitudinal speeds ``v_x`` [m/s], the leader's dashed; (b) longitudinal
    displacement ``x`` [m]; (c) lateral displacement ``y`` [m]; (d) spacing errors ``e_x``
    [m]; then, beyond the paper, (e) the lateral error to the lane's centreline ``e_y`` [m]
    (what (c) is read for) and (f) the accelerations against the envelope
    (:func:`platoon_cosim.metrics.accelerations`, limits dashed).

    Parameters
    ----------
    ts
        Time series (columns ``t, vehicle, phase, v_x, x, y, e_x, e_y`` and the plant's).
    leader
        The leader's ``t`` [s] and ``v_x`` [m/s], or ``None``.
    title
        The figure's title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    panels = [
        ("v_x", "(a) $v_x$ [m/s]"),
        ("x", "(b) x [m]"),
        ("y", "(c) y [m]"),
        ("e_x", "(d) $e_x$ [m]"),
        ("e_y", "(e) $e_y$ to the centreline [m]"),
    ]
    return _run_figure(ts, leader, panels, title or "Vehicle-following (cf. Fig. 9)", False)


def _run_figure(
    ts: pd.DataFrame,
    leader: pd.DataFrame | None,
    panels: list[tuple[str, str]],
    title: str,
    phase_legend: bool,
) -> Any:
    """``panels`` (column, y label) over time, then the accelerations' panel; phases shaded.

    With ``phase_legend`` the first panel's legend also names the shaded phases.
    """
    fig, axes = _figure(len(panels) + 1, title)
    _shade(axes, phase_spans(ts))
    colours = _panels(axes, ts, leader, panels)
    plots._acceleration_panel(axes[-1], ts, colours)
    axes[-1].set_ylabel(f"({chr(ord('a') + len(panels))}) " + axes[-1].get_ylabel())
    ph, ph_labels = _phase_handles() if phase_legend else ([], [])
    for i, ax in enumerate(axes[:-1]):
        h, lab = ax.get_legend_handles_labels()
        if i == 0:
            h, lab = [*h, *ph], [*lab, *ph_labels]
        ax.legend(h, lab, loc="best", fontsize=7, ncol=4 if phase_legend else 5)
    for ax in axes:
        ax.set_xlabel("t [s]")
    return fig


def manoeuvre_figure(ts: pd.DataFrame, leader: pd.DataFrame | None = None, title: str = "") -> Any:
    """Figs. 10-13 (cut-in, cut-out) from a run's time series, the phases shaded.

    Panels as the paper's: (a) longitudinal displacement ``x`` [m]; (b) spacing errors ``e_x``
    [m]; (c) lateral displacement ``y`` [m]; (d) longitudinal speeds ``v_x`` [m/s], the
    leader's dashed; then, beyond the paper, (e) the accelerations against the envelope
    (:func:`platoon_cosim.metrics.accelerations`, limits dashed). Gap-generation and
    lane-changing phases are shaded in :data:`platoon_cosim.plots.PHASE_COLOURS`.

    Parameters
    ----------
    ts
        Time series (columns ``t, vehicle, phase, x, e_x, y, v_x`` and the plant's).
    leader
        The leader's ``t`` [s] and ``v_x`` [m/s], or ``None``.
    title
        The figure's title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    panels = [
        ("x", "(a) x [m]"),
        ("e_x", "(b) $e_x$ [m]"),
        ("y", "(c) y [m]"),
        ("v_x", "(d) $v_x$ [m/s]"),
    ]
    return _run_figure(ts, leader, panels, title or "Manoeuvre (cf. Figs. 10-13)", True)


# -- tables -------------------------------------------------------------------------------------
def measured_milestones(events: pd.DataFrame) -> dict[str, float | None]:
    """The times of the first manoeuvre's phase switches, from ``events.csv``.

    Parameters
    ----------
    events
        Columns ``t`` [s], ``from_phase``, ``to_phase``.

    Returns
    -------
    dict
        ``request`` (the first switch out of vehicle-following), ``lane_change`` (the first
        switch into lane-changing after it) and ``formed`` (the first switch back into
        vehicle-following after that) [s]; ``None`` for a switch that did not happen.
    """
    ev = events.fillna("")
    sw = ev[(ev["from_phase"] != ev["to_phase"]) & (ev["to_phase"] != "")].sort_values("t")
    out: dict[str, float | None] = {"request": None, "lane_change": None, "formed": None}
    start = sw[sw["from_phase"] == "vehicle-following"]
    if start.empty:
        return out
    t0 = float(start["t"].iloc[0])
    out["request"] = t0
    lc = sw[(sw["t"] >= t0) & (sw["to_phase"] == "lane-changing")]
    if lc.empty:
        return out
    t1 = float(lc["t"].iloc[0])
    out["lane_change"] = t1
    back = sw[(sw["t"] > t1) & (sw["to_phase"] == "vehicle-following")]
    out["formed"] = float(back["t"].iloc[0]) if not back.empty else None
    return out


def _minus(a: float | None, b: float | None) -> float:
    return a - b if a is not None and b is not None else math.nan


def phase_times(case: PaperCase, events: pd.DataFrame) -> pd.DataFrame:
    """The paper's phase times (its text) next to ours (``events.csv``).

    Parameters
    ----------
    case
        The experiment (the paper's times).
    events
        The run's events.

    Returns
    -------
    pandas.DataFrame
        Index: ``request (leaves vehicle-following)``, ``lane change starts``, ``new platoon
        formed``; columns ``paper t [s]``, ``paper, after the request [s]``, ``measured t [s]``,
        ``measured, after the request [s]`` (NaN where a switch did not happen).
    """
    ours = measured_milestones(events)
    paper = {"request": case.request_s, "lane_change": case.lane_change_s,
             "formed": case.formed_s}  # fmt: skip
    names = {
        "request": "request (leaves vehicle-following)",
        "lane_change": "lane change starts",
        "formed": "new platoon formed",
    }
    rows = {
        names[k]: {
            "paper t [s]": paper[k] if paper[k] is not None else math.nan,
            "paper, after the request [s]": _minus(paper[k], paper["request"]),
            "measured t [s]": ours[k] if ours[k] is not None else math.nan,
            "measured, after the request [s]": _minus(ours[k], ours["request"]),
        }
        for k in names
    }
    return pd.DataFrame.from_dict(rows, orient="index")


def _worst(changes: Sequence[Mapping[str, Any]], key: str) -> float:
    vals = [lc[key] for lc in changes if lc.get(key) is not None]
    return max(vals) if vals else math.nan


def _f(x: Any) -> float:
    return float(x) if x is not None else math.nan


def envelope_table(envelope: Mapping[str, Any]) -> pd.DataFrame:
    """A run's physical envelope next to the limits of ISO 15622 and UN R79 (DESIGN.md §8).

    Parameters
    ----------
    envelope
        :func:`platoon_cosim.metrics.envelope` of the run (``summary.json``'s ``envelope``).

    Returns
    -------
    pandas.DataFrame
        One row per quantity: ``quantity``, ``unit``, ``measured``, ``limit``, ``source``,
        ``within`` (``measured``, rounded to 3 decimals, at most ``limit``; the lane-change
        duration strictly below; NaN measured, e.g. no lane change, counts as within). The
        peak per-step deceleration is shown against UN R13's 5 m/s^2 braking capability:
        beyond it is emergency braking.
    """
    lim = metrics.EnvelopeLimits(**dict(envelope.get("limits") or {}))
    o = envelope["overall"]
    lcs = envelope.get("lane_changes") or []
    a_y = max(abs(_f(o.get("a_y_min_mps2"))), abs(_f(o.get("a_y_max_mps2"))))
    rows = [
        ("longitudinal acceleration, peak", "m/s^2", _f(o["a_x_max_mps2"]),
         lim.acceleration_max, "ISO 15622"),
        (f"deceleration, {lim.deceleration_window_s:g} s mean", "m/s^2",
         -_f(o["a_x_2s_min_mps2"]), lim.deceleration_max, "ISO 15622"),
        ("deceleration, peak per step", "m/s^2", -_f(o["a_x_min_mps2"]), 5.0,
         "UN R13 service braking capability (beyond: emergency)"),
        (f"longitudinal jerk, {lim.jerk_window_s:g} s mean", "m/s^3",
         _f(o["jerk_1s_max_mps3"]), lim.jerk_max, "ISO 15622"),
        (f"lane change: |a_y - v_x^2 kappa|, {lim.lateral_jerk_window_s:g} s mean", "m/s^2",
         _worst(lcs, "lateral_excess_05s_max_mps2"), lim.lateral_excess_max, "UN R79 (ACSF C)"),
        ("lane change: |a_y - v_x^2 kappa|, peak per step", "m/s^2",
         _worst(lcs, "lateral_excess_max_mps2"), lim.lateral_excess_max, "UN R79 (ACSF C)"),
        (f"lane change: lateral jerk, {lim.lateral_jerk_window_s:g} s mean", "m/s^3",
         _worst(lcs, "lateral_jerk_05s_max_mps3"), lim.lateral_jerk_max, "UN R79 (ACSF C)"),
        ("lane change duration", "s", _worst(lcs, "duration_s"), lim.lane_change_duration_max,
         "UN R79 (heavy vehicles, strictly below)"),
        ("lateral acceleration |a_y|, whole run (curve included)", "m/s^2", a_y, math.nan,
         "information (the curve's share is no lane change)"),
    ]  # fmt: skip
    df = pd.DataFrame(rows, columns=["quantity", "unit", "measured", "limit", "source"])
    df["measured"] = df["measured"].round(3) + 0.0  # + 0.0: no "-0"
    strict = df["quantity"] == "lane change duration"
    meas, limit = df["measured"].to_numpy(float), df["limit"].to_numpy(float)
    with np.errstate(invalid="ignore"):
        within = np.where(strict, meas < limit, meas <= limit + 1e-9)
    df["within"] = np.isnan(meas) | np.isnan(limit) | within
    return df


#: Rows of :func:`truck_table`: (field, unit, what it is).
_TRUCK_FIELDS = (
    ("m", "kg", "mass"),
    ("I_z", "kg m^2", "yaw moment of inertia"),
    ("l_f", "m", "CoG to front axle"),
    ("l_r", "m", "CoG to rear axle"),
    ("D_f", "N", "front tyre peak lateral force (Magic Formula D)"),
    ("D_r", "N", "rear tyre peak lateral force (Magic Formula D)"),
    ("B_f", "1/rad", "Magic Formula B (front and rear alike)"),
    ("C_f", "-", "Magic Formula C (front and rear alike)"),
    ("E_f", "-", "Magic Formula E (front and rear alike)"),
    ("F_x_max", "N", "largest drive force"),
    ("F_x_min", "N", "largest brake force (negative)"),
    ("engine_power", "W", "drive power at the wheels"),
    ("F_x_rate_max", "N/s", "rate limit of the delivered force"),
    ("drive_time_constant", "s", "drive lag"),
    ("brake_time_constant", "s", "brake lag"),
    ("delta_f_max", "rad", "largest road-wheel steer angle"),
    ("delta_f_rate_max", "rad/s", "steering rate limit"),
    ("v_x_min", "m/s", "lowest speed of the model (8)"),
    ("v_x_max", "m/s", "highest speed (8)"),
    ("c_rr", "-", "rolling resistance coefficient"),
    ("c_d_A", "m^2", "drag coefficient times frontal area"),
)


def truck_table(
    paper: VehicleParams | None = None,
    default: VehicleParams | None = None,
    paper_config: ControllerConfig | None = None,
    default_config: ControllerConfig | None = None,
) -> pd.DataFrame:
    """The paper's truck (Tables II and III) next to the scenarios' default truck.

    Parameters
    ----------
    paper
        Default ``VehicleParams()`` (Table II, Table III's bounds).
    default
        Default :meth:`VehicleParams.default_truck` (DESIGN.md sections 6 and 8).
    paper_config
        Default ``ControllerConfig()`` (the paper's controllers).
    default_config
        Default :meth:`ControllerConfig.truck` (a scenario's).

    Returns
    -------
    pandas.DataFrame
        Index: the quantity (``field: what``); columns ``unit``, ``paper (Tables II/III)``,
        ``default truck``. After the parameters, what they imply: the drive and brake forces
        as accelerations ``F_x / m`` [m/s^2], the tyre peaks as a friction coefficient
        ``(D_f + D_r) / (m g)`` [-], the inner loop's Gauss-Newton iterations and the weight
        ``Gamma_u[0]`` of (47), and whether the physical envelope is imposed.
    """
    p = VehicleParams() if paper is None else paper
    d = VehicleParams.default_truck() if default is None else default
    pc = ControllerConfig() if paper_config is None else paper_config
    dc = ControllerConfig.truck() if default_config is None else default_config
    rows: dict[str, dict[str, Any]] = {}
    for name, unit, what in _TRUCK_FIELDS:
        rows[f"{name}: {what}"] = {
            "unit": unit,
            "paper (Tables II/III)": float(getattr(p, name)),
            "default truck": float(getattr(d, name)),
        }

    def both(label: str, unit: str, f: Any) -> None:
        rows[label] = {"unit": unit, "paper (Tables II/III)": f(p, pc),
                       "default truck": f(d, dc)}  # fmt: skip

    both("F_x_max / m: largest drive acceleration", "m/s^2", lambda v, _c: v.F_x_max / v.m)
    both("-F_x_min / m: largest braking", "m/s^2", lambda v, _c: -v.F_x_min / v.m)
    both("(D_f + D_r) / (m g): tyre peaks as friction", "-",
         lambda v, _c: (v.D_f + v.D_r) / (v.m * G))  # fmt: skip
    both("inner loop: Gauss-Newton iterations per step", "-",
         lambda _v, c: float(c.inner_loop.max_iterations))  # fmt: skip
    both("inner loop: Gamma_u[0] of (47)", "-", lambda _v, c: float(c.inner_loop.Gamma_u[0]))
    both("physical envelope imposed (DESIGN.md §8)", "-",
         lambda _v, c: float(c.envelope is not None))  # fmt: skip
    return pd.DataFrame.from_dict(rows, orient="index")


def _yes(x: bool) -> str:
    return "yes" if x else "no"


def paper_vs_measured(runs: Sequence[CaseRun]) -> pd.DataFrame:
    """What the paper says of each experiment (Section V.B's text) and what we measured.

    Parameters
    ----------
    runs
        Finished runs (:func:`run_case`).

    Returns
    -------
    pandas.DataFrame
        Columns ``figure``, ``scenario``, ``quantity``, ``unit``, ``paper``, ``measured`` (the
        paper's figures as quoted, ours rounded; text where the paper gives no number):
        collisions in the platoon; the settled spacing error; for Fig. 9 the largest
        ``|e_y|`` and the leader-to-last speed difference at the end; for a manoeuvre the
        gap-generation and lane-change durations and whether it ended; and the envelope's
        verdict (:func:`envelope_table`).
    """
    rows: list[dict[str, Any]] = []
    for run in runs:
        c, s = run.case, run.summary
        env = s["envelope"]

        def add(quantity: str, unit: str, paper: Any, measured: Any, c: PaperCase = c) -> None:
            rows.append({"figure": c.figure, "scenario": c.scenario, "quantity": quantity,
                         "unit": unit, "paper": paper, "measured": measured})  # fmt: skip

        add("collisions in the platoon", "-", "none (text of " + c.figure + ")",
            int(s["collisions_platoon"]))  # fmt: skip
        settled = (s.get("spacing_error_settled") or {}).get("max")
        add("settled spacing error, max |e_x|", "m", "converges to zero",
            round(settled, 3) if settled is not None else "not settled by the end")  # fmt: skip
        if c.kind == "following":
            ts = run.timeseries
            add("lateral error, max |e_y|", "m", "tracks the centreline accurately",
                round(float(ts["e_y"].abs().max()), 3))  # fmt: skip
            last = ts[ts["t"] == ts["t"].max()]
            v_lead = float(np.interp(float(ts["t"].max()), run.leader["t"], run.leader["v_x"]))
            add(
                "speed difference leader - trucks at the end, max",
                "m/s",
                "the trucks track the leader",
                round(float((last["v_x"] - v_lead).abs().max()), 3),
            )
        else:
            pt = phase_times(c, run.events)
            gap = pt.iloc[1]["measured, after the request [s]"]
            lc = pt.iloc[2]["measured t [s]"] - pt.iloc[1]["measured t [s]"]
            add("gap generation (request -> lane change)", "s",
                _minus(c.lane_change_s, c.request_s), round(float(gap), 2))  # fmt: skip
            add(
                "lane change (-> new platoon)",
                "s",
                _minus(c.formed_s, c.lane_change_s),
                round(float(lc), 2),
            )
            add("manoeuvre completed", "-", "yes",
                _yes(not math.isnan(float(pt.iloc[2]["measured t [s]"]))))  # fmt: skip
        ex = env.get("exceeded") or []
        add("within ISO 15622 / UN R79", "-", "not reported",
            "yes" if not ex else "no: " + ", ".join(ex))  # fmt: skip
    return pd.DataFrame(rows)


# -- the batch study ----------------------------------------------------------------------------
def short_study(
    study: Any,
    end: float,
    *,
    seeds: int = 1,
    keep: Mapping[str, Any] | None = None,
    trigger_s: float | None = SHORT_TRIGGER_S,
) -> Any:
    """A small version of a study for a quick look (the notebooks' tests).

    Parameters
    ----------
    study
        A :class:`platoon_cosim.study.Study` (:func:`platoon_cosim.study.load_study`).
    end
        End of every run [s].
    seeds
        How many of its seeds to keep (the first ones).
    keep
        Keep only the variants with these values (e.g. ``{"spacing.policy":
        "constant-spacing"}``); ``None`` keeps all.
    trigger_s
        Request the first manoeuvre at this time [s] in every variant (``None``: as the study).

    Returns
    -------
    platoon_cosim.study.Study
        The same study with fewer seeds and variants and the shorter end (its run ids differ).

    Raises
    ------
    ValueError
        When ``keep`` leaves no variant or ``seeds`` is below 1.
    """
    if seeds < 1:
        raise ValueError(f"seeds: expected at least 1, got {seeds}")
    variants = [
        dict(v) for v in study.variants
        if all(v.get(k) == x for k, x in (keep or {}).items())
    ]  # fmt: skip
    if not variants:
        raise ValueError(f"keep={dict(keep or {})!r} leaves no variant of {study.path}")
    if trigger_s is not None:
        variants = [v | {"manoeuvre[0].trigger": {"time": float(trigger_s)}} for v in variants]
    return dataclasses.replace(
        study, seeds=tuple(study.seeds[:seeds]), variants=tuple(variants), end=float(end)
    )


#: Columns of :func:`traffic_table`: the study's figure -> (label, unit).
TRAFFIC_COLUMNS = {
    "background_speed_seen_mps": ("background mean speed", "m/s"),
    "rel_background_speed_seen_mps": ("background speed vs baseline", "-"),
    "background_throughput_veh_per_h": ("background throughput", "veh/h"),
    "background_mean_time_loss_s": ("background time loss per trip", "s"),
    "background_co2_g_per_km": ("background CO2", "g/km"),
    "rel_background_co2_g_per_km": ("background CO2 vs baseline", "-"),
    "platoon_drag_saved_share": ("platoon air-drag energy saved by drafting", "-"),
    "min_gap_m": ("smallest gap ahead of a truck", "m"),
    "collisions_total": ("collisions, all vehicles", "-"),
    "manoeuvre_duration_s": ("manoeuvre duration", "s"),
}


def traffic_table(out: Path) -> pd.DataFrame:
    """The study's means over seeds, per variant and mode, in words and units.

    Parameters
    ----------
    out
        The study's folder (after :func:`platoon_cosim.study.run_study`).

    Returns
    -------
    pandas.DataFrame
        One row per variant and mode (``platoon``: our controllers drive the trucks;
        ``baseline``: SUMO's drivers do): the swept parameters, ``mode``, ``runs``, and the
        means of :data:`TRAFFIC_COLUMNS` as ``"label [unit]"`` (NaN where a figure does not
        apply, e.g. the baseline's change against itself).
    """
    from platoon_cosim import study

    summary = study.summarise(study.results_table(Path(out)))
    params = [c for c in summary.columns if c.startswith("param.")]
    table = summary[params].rename(columns=lambda c: c.removeprefix("param."))
    table = table.assign(mode=summary["mode"], runs=summary["n_runs"])
    for key, (label, unit) in TRAFFIC_COLUMNS.items():
        col = summary.get(f"{key}_mean")
        table[f"{label} [{unit}]"] = col if col is not None else math.nan
    for c in table.columns:  # tables in a cell (a trigger) as their JSON text
        if table[c].map(lambda v: isinstance(v, dict | list)).any():
            table[c] = table[c].map(json.dumps)
    return table.sort_values([*table.columns[: len(params)], "mode"]).reset_index(drop=True)


def traffic_paper_vs_measured(table: pd.DataFrame) -> pd.DataFrame:
    """The paper's claims that a traffic study can check, next to the study's figures.

    The paper co-simulates the platoon alone (MATLAB and TruckSim, no background traffic):
    it claims no collisions and the desired spacing kept; the effect on other traffic and on
    energy is not in it.

    Parameters
    ----------
    table
        :func:`traffic_table` of the study.

    Returns
    -------
    pandas.DataFrame
        Columns ``quantity``, ``unit``, ``paper``, ``measured`` (over the platoon runs: the
        total of the collisions, the smallest gap, the range of the change of the background's
        mean speed and CO2 against the baseline, the range of the drafting's saving).
    """
    pl = table[table["mode"] == "platoon"]

    def col(label: str) -> pd.Series:
        match = [c for c in pl.columns if c.startswith(label + " [")]
        return pl[match[0]].astype(float) if match else pd.Series(dtype=float)

    def span(x: pd.Series, digits: int = 3) -> str:
        x = x.dropna()
        if x.empty:
            return "n/a"
        lo, hi = round(float(x.min()), digits), round(float(x.max()), digits)
        return f"{lo:g}" if lo == hi else f"{lo:g} .. {hi:g}"

    rows = [
        ("collisions, all vehicles (mean per run, summed over variants)", "-",
         "none (Figs. 10-13, platoon alone)",
         round(float(col("collisions, all vehicles").sum()), 3)),
        ("smallest gap ahead of a truck", "m", "no collision (gap > 0)",
         round(float(col("smallest gap ahead of a truck").min()), 2)),
        ("background mean speed vs baseline", "-", "not studied",
         span(col("background speed vs baseline"))),
        ("background CO2 vs baseline", "-", "not studied",
         span(col("background CO2 vs baseline"))),
        ("platoon air-drag energy saved by drafting", "-", "not studied",
         span(col("platoon air-drag energy saved by drafting"))),
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=["quantity", "unit", "paper", "measured"])
