"""The physical envelope of a run, measured from its time series (DESIGN.md section 8).

Pure functions over the run's time series (the columns of
:data:`platoon_cosim.recorder.TIMESERIES_COLUMNS`, one row per controlled truck per inner step
tau2) and its events (the columns of :data:`platoon_cosim.recorder.EVENT_COLUMNS`).

Accelerations come from the plant, never from SUMO: between two consecutive rows ``i`` and
``i + 1`` of one truck,

* ``a_x = (v_x[i+1] - v_x[i]) / dt - v_y gamma`` and ``a_y = (v_y[i+1] - v_y[i]) / dt + v_x gamma``
  (the body-frame accelerations of the centre of gravity, with ``v_y gamma`` and ``v_x gamma``
  the means of their values at both rows), dated at the middle of the step,
* ``a_y - v_x^2 kappa``, the lateral acceleration beyond what the road's curvature needs.

A step longer than :data:`BREAK_FACTOR` times the nominal one (a truck SUMO drove for a while,
one that left and came back) is a break: nothing is differenced or averaged across it. Moving
averages and averaged jerks use whole windows inside one unbroken stretch only, each dated at its
middle.

:func:`envelope` gathers everything into the ``envelope`` entry of ``summary.json``; the other
functions are its parts (and :func:`accelerations` feeds the acceleration panel of ``run.png``).

Collision-avoidance braking (the rows whose command the emergency envelope bounded, which the
recorder hands over beside the time series) is held to the emergency envelope, not to the normal
one: ``envelope``'s ``normal_driving`` block gives the acceleration figures with each truck's
emergency-braking intervals, widened by the longest averaging window, left out
(:func:`emergency_intervals`, :func:`normal_driving`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from controllers.vehicle import VehicleParams, peak_slip_angle, slip_angles

__all__ = [
    "ACCELERATION_MAX",
    "DECELERATION_MAX",
    "DECELERATION_WINDOW_S",
    "EVENT_PREFIXES",
    "JERK_MAX",
    "JERK_WINDOW_S",
    "LANE_CHANGE_DURATION_MAX",
    "LATERAL_EXCESS_MAX",
    "LATERAL_JERK_MAX",
    "LATERAL_JERK_WINDOW_S",
    "SLIP_FRACTION_MAX",
    "STRING_RATIO_MAX",
    "EnvelopeLimits",
    "accelerations",
    "emergency_intervals",
    "envelope",
    "event_counts",
    "lane_changes",
    "nominal_step",
    "normal_driving",
    "slip_fractions",
    "string_stability",
]

FloatArray = NDArray[np.float64]

# -- the limits (DESIGN.md section 8): the one place they are written down --------------------
#: Automatic acceleration [m/s^2]: ISO 15622 (ACC).
ACCELERATION_MAX = 2.0
#: Automatic deceleration in normal driving [m/s^2], averaged over 2 s: ISO 15622 (ACC).
DECELERATION_MAX = 3.5
DECELERATION_WINDOW_S = 2.0  # [s], ISO 15622
#: Longitudinal jerk [m/s^3], averaged over 1 s: ISO 15622 (ACC).
JERK_MAX = 2.5
JERK_WINDOW_S = 1.0  # [s], ISO 15622
#: Lane change: lateral acceleration beyond the curve's [m/s^2]: UN R79, ACSF category C.
LATERAL_EXCESS_MAX = 1.0
#: Lane change: lateral jerk [m/s^3], 0.5 s moving average: UN R79, ACSF category C.
LATERAL_JERK_MAX = 5.0
LATERAL_JERK_WINDOW_S = 0.5  # [s], UN R79
#: Lane change duration of heavy vehicles [s] (strictly below): UN R79.
LANE_CHANGE_DURATION_MAX = 10.0
#: Slip angle as a fraction of the Magic Formula's peak slip angle [-]: physics (beyond the peak
#: the tyre's lateral force falls, the friction ellipse is left).
SLIP_FRACTION_MAX = 1.0
#: String stability: the largest ratio truck / predecessor of the peaks (the project's goal, -).
STRING_RATIO_MAX = 1.1

# -- how the measures are taken (not limits) -----------------------------------------------------
#: A step longer than this many nominal steps is a break in a truck's time series.
BREAK_FACTOR = 1.5
#: A lane change ends at the first row with |e_y| at most this [m].
LANE_CHANGE_DONE_M = 0.2
#: String-stability windows shorter than this are ignored [s].
STRING_WINDOW_MIN_S = 5.0
#: A string-stability ratio whose denominator is below this (m/s^2 or m) is not reported.
STRING_DENOMINATOR_MIN = 0.05
#: Rows slower than this are left out of the slip angles [m/s] (they divide by v_x).
SLIP_SPEED_MIN = 1.0
#: The nominal step when a time series has no two consecutive rows [s] (tau2).
DEFAULT_STEP_S = 0.05
#: Event reason prefixes counted by :func:`event_counts` -> their key in the counts.
EVENT_PREFIXES = {
    "limit:": "limit",
    "abort:": "abort",
    "fault:": "fault",
    "emergency braking:": "emergency_braking",
    "braking ahead:": "braking_ahead",
    "injected:": "injected_fault",
    "trigger:": "trigger_not_fired",
    "replan:": "replan",
    "queued:": "queued",
}
#: Speed limits that name themselves at the end of a ``limit:`` event's reason, ``(speed-lane)``
#: (``controllers.speed_limits.SOURCES``) -> their key in the counts (besides ``limit``).
LIMIT_SOURCES = {
    "speed-lane": "limit_speed_lane",
    "speed-vtype": "limit_speed_vtype",
    "speed-truck": "limit_speed_truck",
    "speed-curve": "limit_speed_curve",
    "speed-vehicle": "limit_speed_vehicle",
}


@dataclass(frozen=True, slots=True)
class EnvelopeLimits:
    """The envelope a run is measured against; the defaults are the module's constants.

    Parameters
    ----------
    acceleration_max
        Largest automatic acceleration [m/s^2] (per step), ISO 15622.
    deceleration_max
        Largest automatic deceleration [m/s^2] (positive number), averaged over
        ``deceleration_window_s`` [s], ISO 15622.
    jerk_max
        Largest longitudinal jerk [m/s^3], averaged over ``jerk_window_s`` [s], ISO 15622.
    lateral_excess_max
        Largest lateral acceleration beyond the curve's during a lane change [m/s^2], UN R79.
    lateral_jerk_max
        Largest lateral jerk [m/s^3], averaged over ``lateral_jerk_window_s`` [s], UN R79.
    lane_change_duration_max
        A lane change must take less than this [s], UN R79 (heavy vehicles).
    slip_fraction_max
        Largest slip angle as a fraction of the tyre's peak slip angle [-].
    string_ratio_max
        Largest string-stability ratio (truck / predecessor) [-].
    """

    acceleration_max: float = ACCELERATION_MAX
    deceleration_max: float = DECELERATION_MAX
    deceleration_window_s: float = DECELERATION_WINDOW_S
    jerk_max: float = JERK_MAX
    jerk_window_s: float = JERK_WINDOW_S
    lateral_excess_max: float = LATERAL_EXCESS_MAX
    lateral_jerk_max: float = LATERAL_JERK_MAX
    lateral_jerk_window_s: float = LATERAL_JERK_WINDOW_S
    lane_change_duration_max: float = LANE_CHANGE_DURATION_MAX
    slip_fraction_max: float = SLIP_FRACTION_MAX
    string_ratio_max: float = STRING_RATIO_MAX


# -- small helpers ---------------------------------------------------------------------------------
def _num(x: Any) -> float | None:
    """A finite float, else ``None`` (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _plain(x: Any) -> Any:
    """A numpy scalar as the Python one (for JSON)."""
    return x.item() if isinstance(x, np.generic) else x


def _max(x: FloatArray) -> float | None:
    """Largest finite entry, ``None`` if there is none."""
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else None


def _min(x: FloatArray) -> float | None:
    """Smallest finite entry, ``None`` if there is none."""
    x = x[np.isfinite(x)]
    return float(np.min(x)) if x.size else None


def _peak(x: FloatArray) -> float | None:
    """Largest finite absolute value, ``None`` if there is none."""
    return _max(np.abs(x))


def _col(g: pd.DataFrame, name: str, fallback: str | None = None) -> FloatArray:
    """Column ``name`` as floats; ``fallback``'s (or zeros) where it is missing or empty."""
    if name in g.columns:
        x = g[name].to_numpy(float)
        if fallback is not None and fallback in g.columns:
            x = np.where(np.isfinite(x), x, g[fallback].to_numpy(float))
        return x
    if fallback is not None and fallback in g.columns:
        return g[fallback].to_numpy(float)
    return np.zeros(len(g))


def _mid(x: FloatArray) -> FloatArray:
    """Values at the middle of each step: the means of consecutive entries."""
    return 0.5 * (x[1:] + x[:-1])


def _by_vehicle(ts: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Each truck's rows in time order."""
    return {
        str(vid): g.sort_values("t", kind="stable") for vid, g in ts.groupby("vehicle", sort=True)
    }


def nominal_step(ts: pd.DataFrame) -> float:
    """The nominal step of a time series [s]: the median step between a truck's rows.

    Parameters
    ----------
    ts
        Time series with columns ``t`` [s] and ``vehicle``.

    Returns
    -------
    float
        The median of the positive steps, :data:`DEFAULT_STEP_S` if there are none.
    """
    steps = [np.diff(g["t"].to_numpy(float)) for g in _by_vehicle(ts).values()]
    d = np.concatenate(steps) if steps else np.empty(0)
    d = d[d > 0]
    return float(np.median(d)) if d.size else DEFAULT_STEP_S


def _samples(window_s: float, dt: float) -> int:
    """Number of steps of ``dt`` [s] in a window of ``window_s`` [s] (at least 1)."""
    return max(1, round(window_s / dt))


def _moving_average(acc: pd.DataFrame, col: str, window_s: float, dt: float) -> pd.DataFrame:
    """Means of ``col`` over whole windows of ``window_s`` inside one stretch.

    Returns a frame ``vehicle, t, value`` with ``t`` the window's middle [s].
    """
    n = _samples(window_s, dt)
    parts = []
    for (vid, _seg), g in acc.groupby(["vehicle", "segment"], sort=True):
        x, t = g[col].to_numpy(float), g["t"].to_numpy(float)
        if len(x) < n:
            continue
        c = np.concatenate([[0.0], np.cumsum(x)])
        mean = (c[n:] - c[:-n]) / n
        mid = 0.5 * (t[: len(t) - n + 1] + t[n - 1 :])
        parts.append(pd.DataFrame({"vehicle": vid, "t": mid, "value": mean}))
    if not parts:
        return pd.DataFrame({"vehicle": pd.Series(dtype=str), "t": [], "value": []})
    return pd.concat(parts, ignore_index=True)


def _averaged_rate(acc: pd.DataFrame, col: str, window_s: float, dt: float) -> pd.DataFrame:
    """The rate of change of ``col`` averaged over ``window_s``: ``(x(t + T) - x(t)) / T``.

    The mean of the step-to-step rates over a whole window inside one stretch; a frame
    ``vehicle, t, value`` with ``t`` the window's middle [s].
    """
    k = _samples(window_s, dt)
    parts = []
    for (vid, _seg), g in acc.groupby(["vehicle", "segment"], sort=True):
        x, t = g[col].to_numpy(float), g["t"].to_numpy(float)
        if len(x) <= k:
            continue
        rate = (x[k:] - x[:-k]) / (t[k:] - t[:-k])
        parts.append(pd.DataFrame({"vehicle": vid, "t": 0.5 * (t[k:] + t[:-k]), "value": rate}))
    if not parts:
        return pd.DataFrame({"vehicle": pd.Series(dtype=str), "t": [], "value": []})
    return pd.concat(parts, ignore_index=True)


# -- accelerations ---------------------------------------------------------------------------------
def accelerations(ts: pd.DataFrame, dt: float | None = None) -> pd.DataFrame:
    """Body-frame accelerations of each truck, from the plant columns.

    Parameters
    ----------
    ts
        Time series with columns ``t`` [s], ``vehicle``, ``v_x``, ``v_y`` [m/s], ``gamma``
        [rad/s] and ``kappa`` [1/m] (taken as 0, a straight road, when the column is missing).
    dt
        Nominal step [s]; by default :func:`nominal_step`.

    Returns
    -------
    pandas.DataFrame
        One row per step between two consecutive rows of one truck that are at most
        :data:`BREAK_FACTOR` ``dt`` apart: ``vehicle``, ``segment`` (number of the unbroken
        stretch of that truck), ``t`` (the middle of the step) [s], ``a_x``, ``a_y`` and
        ``a_y_excess`` (``a_y - v_x^2 kappa``) [m/s^2].
    """
    step = nominal_step(ts) if dt is None else dt
    parts = []
    for vid, g in _by_vehicle(ts).items():
        t = g["t"].to_numpy(float)
        if len(t) < 2:
            continue
        v_x, v_y, gamma = _col(g, "v_x"), _col(g, "v_y"), _col(g, "gamma")
        kappa = np.nan_to_num(_col(g, "kappa"))
        h = np.diff(t)  # [s]
        ok = (h > 0) & (h <= BREAK_FACTOR * step)
        segment = np.cumsum(~ok)  # a new stretch after each break
        with np.errstate(divide="ignore", invalid="ignore"):
            a_x = np.diff(v_x) / h - _mid(v_y * gamma)  # [m/s^2]
            a_y = np.diff(v_y) / h + _mid(v_x * gamma)  # [m/s^2]
        excess = a_y - _mid(v_x**2 * kappa)  # [m/s^2]
        parts.append(pd.DataFrame({
            "vehicle": vid, "segment": segment[ok], "t": _mid(t)[ok], "a_x": a_x[ok],
            "a_y": a_y[ok], "a_y_excess": excess[ok],
        }))  # fmt: skip
    if not parts:
        return pd.DataFrame({
            "vehicle": pd.Series(dtype=str), "segment": pd.Series(dtype=int), "t": [],
            "a_x": [], "a_y": [], "a_y_excess": [],
        })  # fmt: skip
    return pd.concat(parts, ignore_index=True)


def _acceleration_stats(
    acc: pd.DataFrame, dt: float, limits: EnvelopeLimits
) -> tuple[dict[str, float | None], dict[str, pd.DataFrame]]:
    """Figures of one truck's (or all trucks') accelerations, and the averaged series."""
    series = {
        "a_x_avg": _moving_average(acc, "a_x", limits.deceleration_window_s, dt),
        "jerk": _averaged_rate(acc, "a_x", limits.jerk_window_s, dt),
        "lateral_jerk": _averaged_rate(acc, "a_y", limits.lateral_jerk_window_s, dt),
        "excess_avg": _moving_average(acc, "a_y_excess", limits.lateral_jerk_window_s, dt),
    }
    a_x, a_y = acc["a_x"].to_numpy(float), acc["a_y"].to_numpy(float)
    avg = series["a_x_avg"]["value"].to_numpy(float)
    stats = {
        "a_x_min_mps2": _min(a_x),
        "a_x_max_mps2": _max(a_x),
        "a_x_2s_min_mps2": _min(avg),
        "a_x_2s_max_mps2": _max(avg),
        "jerk_1s_max_mps3": _peak(series["jerk"]["value"].to_numpy(float)),
        "a_y_min_mps2": _min(a_y),
        "a_y_max_mps2": _max(a_y),
        "lateral_jerk_05s_max_mps3": _peak(series["lateral_jerk"]["value"].to_numpy(float)),
        "lateral_excess_max_mps2": _peak(acc["a_y_excess"].to_numpy(float)),
        "lateral_excess_05s_max_mps2": _peak(series["excess_avg"]["value"].to_numpy(float)),
    }
    return stats, series


# -- normal driving: the emergency-braking intervals left out -----------------------------------
def emergency_intervals(ts: pd.DataFrame, emergency: ArrayLike | None) -> list[dict[str, Any]]:
    """Each truck's intervals of collision-avoidance braking.

    An interval is a run of consecutive rows of one truck flagged in ``emergency``.

    Parameters
    ----------
    ts
        Time series with columns ``t`` [s] and ``vehicle``.
    emergency
        Per row of ``ts``, in its order: the truck's command was bounded by the emergency
        envelope at that step (``controllers.hierarchical.TruckCommand.emergency``, which the
        recorder keeps); ``None``: no collision-avoidance braking.

    Returns
    -------
    list of dict
        In order of start: ``vehicle``, ``t_start``, ``t_end`` (the first and the last row of
        the run) [s].
    """
    if emergency is None or ts.empty:
        return []
    flags = np.asarray(emergency, dtype=bool)
    if flags.shape != (len(ts),):
        raise ValueError(f"emergency: expected one flag per row ({len(ts)}), got {flags.shape}")
    if not flags.any():
        return []
    ts = ts.assign(_emergency=flags)
    out: list[dict[str, Any]] = []
    for vid, g in _by_vehicle(ts).items():
        flag = g["_emergency"].to_numpy(bool)
        if not flag.any():
            continue
        t = g["t"].to_numpy(float)
        edges = np.diff(np.concatenate([[0], flag.astype(np.int8), [0]]))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        out.extend({"vehicle": vid, "t_start": float(t[i]), "t_end": float(t[j])}
                   for i, j in zip(starts, stops, strict=True))  # fmt: skip
    out.sort(key=lambda iv: (iv["t_start"], iv["vehicle"]))
    return out


def _left_out(acc: pd.DataFrame, intervals: list[dict[str, Any]], margin_s: float) -> pd.DataFrame:
    """``acc`` without the steps of each interval widened by ``margin_s`` [s] on both sides.

    What is left out is a break: the stretches on either side get segments of their own, so
    that no averaging window reaches across it.
    """
    cut = np.zeros(len(acc), dtype=bool)
    vehicle, t = acc["vehicle"].astype(str).to_numpy(), acc["t"].to_numpy(float)
    for iv in intervals:
        cut |= (
            (vehicle == iv["vehicle"])
            & (t >= iv["t_start"] - margin_s)
            & (t <= iv["t_end"] + margin_s)
        )
    segment = acc["segment"].to_numpy()
    new = np.ones(len(acc), dtype=bool)  # a new stretch starts here
    new[1:] = cut[1:] | cut[:-1] | (segment[1:] != segment[:-1]) | (vehicle[1:] != vehicle[:-1])
    return acc.assign(segment=np.cumsum(new))[~cut]


def normal_driving(
    acc: pd.DataFrame,
    intervals: list[dict[str, Any]],
    dt: float,
    limits: EnvelopeLimits | None = None,
) -> dict[str, Any]:
    """The acceleration figures of a run outside its trucks' collision-avoidance braking.

    The steps of each truck within each of its emergency-braking intervals, widened on both
    sides by the longest averaging window of ``limits`` (2 s by default: the 2 s mean of a_x,
    and the transition into and out of the emergency ramp), are left out, and what is left out
    is a break (no averaged figure reaches across it). The normal envelope (ISO 15622, UN R79)
    applies to what remains; the emergency-braking intervals are bounded by the emergency
    envelope (``controllers.envelope.EnvelopeParams``: ``d_emergency``, ``jerk_emergency``).

    Parameters
    ----------
    acc
        :func:`accelerations` of the run.
    intervals
        :func:`emergency_intervals` of the run.
    dt
        Nominal step [s].
    limits
        The envelope (its averaging windows).

    Returns
    -------
    dict
        ``overall``: the figures of :func:`envelope`'s ``overall`` over the steps left
        [m/s^2, m/s^3]; ``emergency_intervals``: ``intervals``; ``margin_s``: the widening [s].
    """
    lim = EnvelopeLimits() if limits is None else limits
    margin = max(lim.deceleration_window_s, lim.jerk_window_s, lim.lateral_jerk_window_s)
    stats, _ = _acceleration_stats(_left_out(acc, intervals, margin), dt, lim)
    return {"overall": stats, "emergency_intervals": intervals, "margin_s": margin}


# -- lane changes ----------------------------------------------------------------------------------
def lane_changes(
    ts: pd.DataFrame,
    acc: pd.DataFrame | None = None,
    limits: EnvelopeLimits | None = None,
    dt: float | None = None,
) -> list[dict[str, Any]]:
    """The lane changes of each truck and their lateral figures.

    A lane change starts at a row where the truck's ``lane_target`` changes and ends at the first
    later row with ``|e_y| <=`` :data:`LANE_CHANGE_DONE_M`, before the next change of
    ``lane_target``; one that does not end so is unfinished (``t_end`` and ``duration_s`` are
    ``None``, its figures run to the next change or the truck's last row).

    Parameters
    ----------
    ts
        Time series (columns ``t``, ``vehicle``, ``lane_target``, ``e_y`` and the plant's).
    acc
        :func:`accelerations` of ``ts`` (computed when not given).
    limits
        The envelope (its lateral-jerk window is the averaging window of both averaged figures).
    dt
        Nominal step [s]; by default :func:`nominal_step`.

    Returns
    -------
    list of dict
        In order of start: ``vehicle``, ``from_lane``, ``to_lane``, ``t_start``, ``t_end`` [s],
        ``duration_s`` [s], ``finished``, ``lateral_excess_max_mps2`` (peak
        ``|a_y - v_x^2 kappa|``) and ``lateral_excess_05s_max_mps2`` (its 0.5 s moving
        average), ``lateral_jerk_05s_max_mps3`` (peak 0.5 s averaged lateral jerk); a figure
        with no sample inside the lane change is ``None``.
    """
    lim = EnvelopeLimits() if limits is None else limits
    step = nominal_step(ts) if dt is None else dt
    acc = accelerations(ts, step) if acc is None else acc
    excess_avg = _moving_average(acc, "a_y_excess", lim.lateral_jerk_window_s, step)
    jerk = _averaged_rate(acc, "a_y", lim.lateral_jerk_window_s, step)
    result: list[dict[str, Any]] = []
    for vid, g in _by_vehicle(ts).items():
        if "lane_target" not in g.columns or len(g) < 2:
            continue
        t = g["t"].to_numpy(float)
        lane = g["lane_target"].to_numpy()
        e_y = np.abs(_col(g, "e_y"))
        missing = pd.isna(lane)
        starts = [
            i
            for i in range(1, len(lane))
            if lane[i] != lane[i - 1] and not (missing[i] and missing[i - 1])
        ]
        mine_acc = acc[acc["vehicle"] == vid]
        mine_avg = excess_avg[excess_avg["vehicle"] == vid]
        mine_jerk = jerk[jerk["vehicle"] == vid]
        for n, i in enumerate(starts):
            stop = starts[n + 1] if n + 1 < len(starts) else len(t)  # next change or the end
            done = [j for j in range(i + 1, stop) if e_y[j] <= LANE_CHANGE_DONE_M]
            t0 = float(t[i])
            t1 = float(t[done[0]]) if done else None
            upto = t1 if t1 is not None else float(t[stop - 1])

            def inside(f: pd.DataFrame, col: str, t0: float = t0, upto: float = upto) -> FloatArray:
                sel = (f["t"] >= t0) & (f["t"] <= upto)
                return f.loc[sel, col].to_numpy(float)

            result.append({
                "vehicle": vid,
                "from_lane": _plain(lane[i - 1]),
                "to_lane": _plain(lane[i]),
                "t_start": t0,
                "t_end": t1,
                "duration_s": t1 - t0 if t1 is not None else None,
                "finished": t1 is not None,
                "lateral_excess_max_mps2": _peak(inside(mine_acc, "a_y_excess")),
                "lateral_excess_05s_max_mps2": _peak(inside(mine_avg, "value")),
                "lateral_jerk_05s_max_mps3": _peak(inside(mine_jerk, "value")),
            })  # fmt: skip
    result.sort(key=lambda lc: (lc["t_start"], lc["vehicle"]))
    return result


# -- string stability ------------------------------------------------------------------------------
def _switch_times(events: pd.DataFrame | None) -> list[float]:
    """Times of the phase switches (``from_phase != to_phase``, ``to_phase`` not empty) [s]."""
    if events is None or events.empty:
        return []
    to = events["to_phase"].fillna("").astype(str)
    frm = events["from_phase"].fillna("").astype(str)
    sel = (to != "") & (to != frm)
    return sorted({float(t) for t in events.loc[sel, "t"]})


def _source_changes(ts: pd.DataFrame) -> list[float]:
    """Times at which the set of trucks with ``manoeuvring`` rows changes [s]."""
    if "manoeuvring" not in ts.columns or ts.empty:
        return []
    sets = ts[ts["manoeuvring"].astype(bool)].groupby("t")["vehicle"].agg(frozenset)
    per_t = pd.Series([frozenset()] * ts["t"].nunique(), index=np.sort(ts["t"].unique()))
    per_t.loc[sets.index] = sets.to_numpy()
    changed = per_t.ne(per_t.shift()) & (np.arange(len(per_t)) > 0)
    return [float(t) for t in per_t.index[changed]]


def _ratio(num: float | None, den: float | None) -> float | None:
    """``num / den``, ``None`` when either is missing or ``den`` is below the threshold."""
    if num is None or den is None or den < STRING_DENOMINATOR_MIN:
        return None
    return num / den


def string_stability(
    ts: pd.DataFrame,
    events: pd.DataFrame | None,
    acc: pd.DataFrame | None = None,
    dt: float | None = None,
) -> dict[str, Any]:
    """Peak ratios truck / predecessor of ``|a_x|`` and ``|e_x|`` between disturbances.

    The run is cut into windows at the phase switches and wherever the set of trucks whose
    spacing reference changes (column ``manoeuvring``: a gap opened or closed, a formation, a
    lane change, a fault, collision avoidance; the disturbances' sources) changes; windows
    shorter than :data:`STRING_WINDOW_MIN_S` are left out. In a window, a truck that is no source
    there and whose ``predecessor`` is one and the same controlled truck (one with rows in the
    window) on all its rows gets the ratios ``max|a_x|(truck) / max|a_x|(predecessor)`` and
    ``max|e_x|(truck) / max|e_x|(predecessor)``: how much of the disturbance it passes on. A
    ratio whose denominator is below :data:`STRING_DENOMINATOR_MIN` (m/s^2 or m) is ``None``.

    Parameters
    ----------
    ts
        Time series (columns ``t``, ``vehicle``, ``predecessor``, ``e_x``, the plant's and,
        if present, ``manoeuvring``).
    events
        The events (columns ``t, vehicle, from_phase, to_phase, reason``), or ``None``.
    acc
        :func:`accelerations` of ``ts`` (computed when not given).
    dt
        Nominal step [s]; by default :func:`nominal_step`.

    Returns
    -------
    dict
        ``windows``: per window ``t_start``, ``t_end`` [s] and ``pairs`` (``vehicle``,
        ``predecessor``, ``accel_ratio``, ``spacing_error_ratio``); ``max_accel_ratio`` and
        ``max_spacing_error_ratio`` over all windows (``None`` when there is no ratio).
    """
    windows: list[dict[str, Any]] = []
    if ts.empty:
        return {"windows": windows, "max_accel_ratio": None, "max_spacing_error_ratio": None}
    step = nominal_step(ts) if dt is None else dt
    acc = accelerations(ts, step) if acc is None else acc
    t_first, t_last = float(ts["t"].min()), float(ts["t"].max())
    switches = sorted({*_switch_times(events), *_source_changes(ts)})
    cuts = [t for t in switches if t_first < t < t_last]
    bounds = [t_first, *cuts, t_last]
    for n in range(len(bounds) - 1):
        lo, hi = bounds[n], bounds[n + 1]
        if hi - lo < STRING_WINDOW_MIN_S - 1e-9:
            continue
        last = n == len(bounds) - 2
        in_ts = (ts["t"] >= lo) & ((ts["t"] <= hi) if last else (ts["t"] < hi))
        in_acc = (acc["t"] >= lo) & ((acc["t"] <= hi) if last else (acc["t"] < hi))
        w, wa = ts[in_ts], acc[in_acc]
        present = {str(v) for v in w["vehicle"].unique()}
        peak_a = {str(v): _peak(g["a_x"].to_numpy(float)) for v, g in wa.groupby("vehicle")}
        peak_e = {str(v): _peak(_col(g, "e_x")) for v, g in w.groupby("vehicle")}
        pairs = []
        for vid, g in w.groupby("vehicle", sort=True):
            preds = {str(p) for p in g["predecessor"].unique()}
            if len(preds) != 1 or ("manoeuvring" in g and g["manoeuvring"].astype(bool).any()):
                continue
            pred = preds.pop()
            if pred == str(vid) or pred not in present:
                continue
            pairs.append({
                "vehicle": str(vid),
                "predecessor": pred,
                "accel_ratio": _ratio(peak_a.get(str(vid)), peak_a.get(pred)),
                "spacing_error_ratio": _ratio(peak_e.get(str(vid)), peak_e.get(pred)),
            })  # fmt: skip
        windows.append({"t_start": lo, "t_end": hi, "pairs": pairs})

    def worst(key: str) -> float | None:
        r = [p[key] for w in windows for p in w["pairs"] if p[key] is not None]
        return max(r) if r else None

    return {
        "windows": windows,
        "max_accel_ratio": worst("accel_ratio"),
        "max_spacing_error_ratio": worst("spacing_error_ratio"),
    }


# -- tyres -----------------------------------------------------------------------------------------
def slip_fractions(ts: pd.DataFrame, vehicle: VehicleParams) -> dict[str, dict[str, float | None]]:
    """Peak slip angle of each axle as a fraction of its tyre's peak slip angle, per truck.

    ``alpha_f = delta - (v_y + l_f gamma) / v_x`` and ``alpha_r = (l_r gamma - v_y) / v_x``
    (5), with ``delta`` the applied steer angle (column ``delta_f_applied``, else ``delta_f``),
    on rows with ``v_x >=`` :data:`SLIP_SPEED_MIN`, divided by
    :func:`controllers.vehicle.peak_slip_angle` of that axle.

    Parameters
    ----------
    ts
        Time series (columns ``vehicle``, ``v_x``, ``v_y`` [m/s], ``gamma`` [rad/s],
        ``delta_f_applied`` or ``delta_f`` [rad]).
    vehicle
        The trucks' parameters (``l_f``, ``l_r`` and the Magic Formula factors).

    Returns
    -------
    dict
        By truck id: ``{"front": fraction, "rear": fraction}`` (``None`` with no row fast
        enough).
    """
    p = vehicle
    peak_f = peak_slip_angle(p.B_f, p.C_f, p.D_f, p.E_f)  # [rad]
    peak_r = peak_slip_angle(p.B_r, p.C_r, p.D_r, p.E_r)  # [rad]
    out: dict[str, dict[str, float | None]] = {}
    for vid, g in _by_vehicle(ts).items():
        v_x, v_y, gamma = _col(g, "v_x"), _col(g, "v_y"), _col(g, "gamma")
        delta = _col(g, "delta_f_applied", "delta_f")  # [rad]
        ok = v_x >= SLIP_SPEED_MIN
        v_x, v_y, gamma, delta = v_x[ok], v_y[ok], gamma[ok], delta[ok]
        alpha_f, alpha_r = slip_angles(v_x, v_y, gamma, delta, p)  # (5) [rad]
        out[vid] = {"front": _num(_peak(alpha_f)), "rear": _num(_peak(alpha_r))}
        for axle, peak in (("front", peak_f), ("rear", peak_r)):
            v = out[vid][axle]
            out[vid][axle] = v / peak if v is not None else None
    return out


# -- events ----------------------------------------------------------------------------------------
def event_counts(events: pd.DataFrame | None, vehicles: list[str] | None = None) -> dict[str, Any]:
    """Counts of the events whose reason starts with one of :data:`EVENT_PREFIXES`.

    Parameters
    ----------
    events
        The events (columns ``vehicle`` and ``reason``), or ``None``.
    vehicles
        Truck ids that get a (possibly all-zero) entry even without events.

    Returns
    -------
    dict
        ``overall``: ``{"limit": n, "abort": n, "fault": n, "emergency_braking": n,
        "injected_fault": n, "trigger_not_fired": n, "replan": n, "queued": n,
        "limit_speed_lane": n, "limit_speed_vtype": n, "limit_speed_truck": n,
        "limit_speed_curve": n, "limit_speed_vehicle": n}`` (the last five:
        the ``limit:`` events of each speed limit, :data:`LIMIT_SOURCES`, also counted in
        ``limit``);
        ``per_truck``: the same by truck id (the given ``vehicles`` and every event's vehicle).
    """
    zero = dict.fromkeys([*EVENT_PREFIXES.values(), *LIMIT_SOURCES.values()], 0)
    overall = dict(zero)
    per: dict[str, dict[str, int]] = {str(v): dict(zero) for v in vehicles or []}
    if events is not None and not events.empty:
        for vid, reason in zip(events["vehicle"], events["reason"].fillna(""), strict=True):
            for prefix, key in EVENT_PREFIXES.items():
                if str(reason).startswith(prefix):
                    overall[key] += 1
                    per.setdefault(str(vid), dict(zero))[key] += 1
                    break
            if str(reason).startswith("limit:"):
                for source, key in LIMIT_SOURCES.items():
                    if str(reason).endswith(f"({source})"):
                        overall[key] += 1
                        per[str(vid)][key] += 1
    return {"overall": overall, "per_truck": per}


# -- all of it -------------------------------------------------------------------------------------
def _exceeded(
    overall: dict[str, float | None],
    changes: list[dict[str, Any]],
    strings: dict[str, Any],
    slip: dict[str, float | None],
    lim: EnvelopeLimits,
) -> list[str]:
    """Names of the limits the run went beyond."""

    def above(x: float | None, limit: float) -> bool:
        # a relative tolerance: a value held at its bound is not beyond it (rounding)
        return x is not None and x > limit + 1e-9 * max(1.0, abs(limit))

    def worst(key: str) -> float | None:
        v = [lc[key] for lc in changes if lc[key] is not None]
        return max(v) if v else None

    a_min, longest = overall["a_x_2s_min_mps2"], worst("duration_s")
    checks = [
        ("acceleration", above(overall["a_x_max_mps2"], lim.acceleration_max)),
        ("deceleration_2s", a_min is not None and above(-a_min, lim.deceleration_max)),
        ("jerk_1s", above(overall["jerk_1s_max_mps3"], lim.jerk_max)),
        ("lateral_jerk_05s", above(overall["lateral_jerk_05s_max_mps3"], lim.lateral_jerk_max)),
        ("lane_change_lateral_excess",
         above(worst("lateral_excess_05s_max_mps2"), lim.lateral_excess_max)),
        ("lane_change_lateral_excess_raw",
         above(worst("lateral_excess_max_mps2"), lim.lateral_excess_max)),
        ("lane_change_lateral_jerk",
         above(worst("lateral_jerk_05s_max_mps3"), lim.lateral_jerk_max)),
        ("lane_change_duration", longest is not None
         and longest >= lim.lane_change_duration_max - 1e-9),  # must be strictly below
        ("lane_change_unfinished", any(not lc["finished"] for lc in changes)),
        ("string_stability_accel", above(strings["max_accel_ratio"], lim.string_ratio_max)),
        ("string_stability_spacing_error",
         above(strings["max_spacing_error_ratio"], lim.string_ratio_max)),
        ("slip_front", above(slip["front"], lim.slip_fraction_max)),
        ("slip_rear", above(slip["rear"], lim.slip_fraction_max)),
    ]  # fmt: skip
    return [name for name, hit in checks if hit]


def envelope(
    ts: pd.DataFrame,
    events: pd.DataFrame | None,
    vehicle: VehicleParams,
    limits: EnvelopeLimits | None = None,
    dt: float | None = None,
    emergency: ArrayLike | None = None,
) -> dict[str, Any]:
    """The physical envelope of a run: the ``envelope`` entry of ``summary.json``.

    Parameters
    ----------
    ts
        The run's time series (columns of :data:`platoon_cosim.recorder.TIMESERIES_COLUMNS`).
    events
        The run's events (columns of :data:`platoon_cosim.recorder.EVENT_COLUMNS`), or ``None``.
    vehicle
        The trucks' parameters (for the tyres' peak slip angles).
    limits
        The envelope measured against (default :class:`EnvelopeLimits`).
    dt
        Nominal step [s]; by default :func:`nominal_step`.
    emergency
        Per row of ``ts``: collision-avoidance braking at that row
        (:func:`emergency_intervals`); ``None``: none.

    Returns
    -------
    dict
        JSON-ready (no NaN): ``overall`` (acceleration figures of all trucks: ``a_x_min_mps2,
        a_x_max_mps2, a_x_2s_min_mps2, a_x_2s_max_mps2, jerk_1s_max_mps3, a_y_min_mps2,
        a_y_max_mps2, lateral_jerk_05s_max_mps3, lateral_excess_max_mps2,
        lateral_excess_05s_max_mps2``), ``per_truck`` (by id: the same figures plus
        ``peak_slip_fraction`` and ``events``), ``lane_changes`` (:func:`lane_changes`),
        ``string_stability`` (:func:`string_stability`), ``peak_slip_fraction`` (``front``,
        ``rear``, over all trucks), ``events`` (counts by kind, :func:`event_counts`),
        ``normal_driving`` (the ``overall`` figures without the emergency-braking intervals,
        :func:`normal_driving`), ``exceeded`` (names of the limits gone beyond, judged on
        ``overall``) and ``limits`` (as used).
    """
    lim = EnvelopeLimits() if limits is None else limits
    step = nominal_step(ts) if dt is None else dt
    acc = accelerations(ts, step)
    overall, _ = _acceleration_stats(acc, step, lim)
    trucks = sorted({str(v) for v in ts["vehicle"].unique()}) if not ts.empty else []
    slip = slip_fractions(ts, vehicle)
    counts = event_counts(events, trucks)
    per_truck: dict[str, dict[str, Any]] = {}
    for vid in trucks:
        stats, _ = _acceleration_stats(acc[acc["vehicle"] == vid], step, lim)
        per_truck[vid] = {
            **stats,
            "peak_slip_fraction": slip.get(vid, {"front": None, "rear": None}),
            "events": counts["per_truck"][vid],
        }
    slip_all: dict[str, float | None] = {}
    for axle in ("front", "rear"):
        vals = [v for s in slip.values() if (v := s[axle]) is not None]
        slip_all[axle] = max(vals) if vals else None
    changes = lane_changes(ts, acc, lim, step)
    strings = string_stability(ts, events, acc, step)
    return {
        "overall": overall,
        "per_truck": per_truck,
        "lane_changes": changes,
        "string_stability": strings,
        "peak_slip_fraction": slip_all,
        "events": counts["overall"],
        "normal_driving": normal_driving(acc, emergency_intervals(ts, emergency), step, lim),
        "exceeded": _exceeded(overall, changes, strings, slip_all, lim),
        "limits": asdict(lim),
    }
