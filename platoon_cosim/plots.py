"""Figures in the paper's style (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from platoon_cosim import metrics
from platoon_cosim.config import ControllerConfig
from platoon_cosim.outputs import platoon_colour

if TYPE_CHECKING:
    from platoon_cosim.reproduce import OuterLoopCase

#: Line styles of Figs. 7/8: Controller A dash-dot black, B dashed blue, proposed solid red.
CONTROLLER_STYLE = {
    "pid": {"color": "black", "linestyle": "-.", "label": "Controller A (PID)"},
    "dmpc-no-increment": {"color": "tab:blue", "linestyle": "--", "label": "Controller B"},
    "dmpc": {"color": "tab:red", "linestyle": "-", "label": "Proposed DMPC"},
}


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def outer_loop_figure(
    df: pd.DataFrame, case: OuterLoopCase, config: ControllerConfig, path: Path
) -> None:
    """Figs. 7/8: states, reference sequence (33) and its increments, bounds dash-dot.

    Rows: the state ``x_1`` (a-c); the reference ``v_x^r, v_y^r, gamma^r`` of (33) on a
    straight road (d-f); their increments per outer step (g-i).
    """
    plt = _pyplot()
    p, veh = config.outer_loop, config.vehicle
    x_min, x_max = p.state_bounds(0)
    u_min, u_max = p.input_bounds()
    du_min, du_max = p.increment_bounds()
    fig, axes = plt.subplots(3, 3, figsize=(13, 9), sharex=True)
    panels = [
        ("e_x", "$e_x$ [m]", (x_min[0], x_max[0])),
        ("e_y", "$e_y$ [m]", (x_min[1], x_max[1])),
        ("e_psi", r"$e_\varphi$ [rad]", (x_min[2], x_max[2])),
        ("v_x_r", "$v_x^r$ [m/s]", (veh.v_x_min, veh.v_x_max)),
        ("v_y_r", "$v_y^r$ [m/s]", (u_min[1], u_max[1])),
        ("gamma_r", r"$\gamma^r$ [rad/s]", (u_min[2], u_max[2])),
        ("dv_x_r", r"$\Delta v_x^r$ [m/s]", (-du_max[0], -du_min[0])),
        ("dv_y_r", r"$\Delta v_y^r$ [m/s]", (du_min[1], du_max[1])),
        ("dgamma_r", r"$\Delta\gamma^r$ [rad/s]", (-du_max[2], -du_min[2])),
    ]
    for name, group in df.groupby("controller", sort=False):
        style = CONTROLLER_STYLE.get(str(name), {"label": str(name)})
        u = group[["u1", "u2", "u3"]].to_numpy()
        u_all = np.vstack([case.u_prev, u])
        # (33) with gamma_des = 0 on the straight road: v_x^r = v_x,0 - u1, v_y^r = u2, g^r = -u3.
        ref = np.column_stack([case.v_leader - u_all[:, 0], u_all[:, 1], -u_all[:, 2]])
        series = {
            "e_x": group["e_x"].to_numpy(),
            "e_y": group["e_y"].to_numpy(),
            "e_psi": group["e_psi"].to_numpy(),
            "v_x_r": ref[1:, 0],
            "v_y_r": ref[1:, 1],
            "gamma_r": ref[1:, 2],
            "dv_x_r": np.diff(ref[:, 0]),
            "dv_y_r": np.diff(ref[:, 1]),
            "dgamma_r": np.diff(ref[:, 2]),
        }
        t = group["t"].to_numpy()
        for ax, (key, _label, _bounds) in zip(axes.flat, panels, strict=True):
            ax.plot(t, series[key], linewidth=1.4, **style)
    for ax, (_key, label, bounds) in zip(axes.flat, panels, strict=True):
        for b in bounds:
            ax.axhline(b, color="0.3", linestyle="-.", linewidth=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"Reference sequence profiles of vehicle V1, Case {case.number} (cf. Figs. 7/8)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Phase shading of Figs. 10-13.
PHASE_COLOURS = {
    "vehicle-following": "#ffffff",
    "gap-generation": "#fde7c8",
    "lane-changing": "#d6e9f8",
}


def _phase_spans(ts: pd.DataFrame) -> list[tuple[float, float, str]]:
    """(start, end, phase) spans from the time series' phase column."""
    per_t = ts.groupby("t", sort=True)["phase"].first()
    spans: list[tuple[float, float, str]] = []
    for t, ph in zip(per_t.index.to_numpy(float), per_t.to_numpy(str), strict=True):
        if spans and spans[-1][2] == ph:
            spans[-1] = (spans[-1][0], float(t), str(ph))
        else:
            spans.append((float(t), float(t), str(ph)))
    return spans


def _acceleration_panel(ax: Any, ts: pd.DataFrame, colours: dict[str, str]) -> None:
    """a_x (solid) and a_y (dotted) of each truck (:func:`metrics.accelerations`), limits dashed.

    The lateral limit is drawn around what the curve needs (``v_x^2 kappa``, the median over
    the trucks at each step): on a straight road, +-1 m/s^2.
    """
    from matplotlib.ticker import FormatStrFormatter, NullLocator

    lim = metrics.EnvelopeLimits()
    acc = metrics.accelerations(ts)
    for vid, g in acc.groupby("vehicle", sort=True):
        c = colours.get(str(vid))
        for _seg, s in g.groupby("segment", sort=True):  # a break stays a gap in the curve
            t = s["t"].to_numpy()
            ax.plot(t, s["a_x"], color=c, linewidth=1.0)
            ax.plot(t, s["a_y"], color=c, linewidth=1.0, linestyle=":")
    kw = {"linestyle": "--", "linewidth": 1.0}
    ax.axhline(lim.acceleration_max, color="tab:red", **kw)
    ax.axhline(-lim.deceleration_max, color="darkred", **kw)
    if not acc.empty:
        need = (acc["a_y"] - acc["a_y_excess"]).groupby(acc["t"].round(6)).median()
        t = need.index.to_numpy(float)
        for sign in (1.0, -1.0):
            ax.plot(t, need.to_numpy() + sign * lim.lateral_excess_max, color="tab:purple", **kw)
    handles = [
        ax.plot([], [], color="0.2", linewidth=1.0)[0],
        ax.plot([], [], color="0.2", linewidth=1.0, linestyle=":")[0],
        ax.plot([], [], color="tab:red", **kw)[0],
        ax.plot([], [], color="darkred", **kw)[0],
        ax.plot([], [], color="tab:purple", **kw)[0],
    ]
    labels = [
        "$a_x$",
        "$a_y$",
        f"ISO 15622: $a_x$ <= {lim.acceleration_max:g}",
        f"ISO 15622: $a_x$ >= -{lim.deceleration_max:g} ({lim.deceleration_window_s:g} s mean)",
        rf"UN R79 lane change: $|a_y - v_x^2\kappa|$ <= {lim.lateral_excess_max:g}",
    ]
    # above the axes, never over a curve
    ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=7, ncol=5,
              frameon=False, borderaxespad=0.1)  # fmt: skip
    linear = 2.0 * max(lim.acceleration_max, lim.deceleration_max)  # [m/s^2]
    peak = float(np.nanmax(np.abs(acc[["a_x", "a_y"]].to_numpy()))) if not acc.empty else 0.0
    if peak > 2.0 * linear:  # far outside the envelope: linear near the limits, log beyond
        ax.set_yscale("symlog", linthresh=linear, linscale=3.0)
        decades = [10.0**k for k in range(1, 6) if linear < 10.0**k < 10.0 * peak]
        ticks = [0.0, lim.lateral_excess_max, -lim.lateral_excess_max, lim.acceleration_max,
                 -lim.deceleration_max]  # fmt: skip
        ax.set_yticks(sorted([*ticks, *decades, *(-d for d in decades)]))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_ylabel(f"$a_x$, $a_y$ [m/s$^2$] (log beyond $\\pm${linear:g})")
    else:
        ax.set_ylabel("$a_x$, $a_y$ [m/s$^2$]")


def _run_figure(plt: Any, ts: pd.DataFrame, path: Path, title: str) -> None:
    """One platoon's ``run.png`` (:func:`run_figures`)."""
    fig, axes = plt.subplots(5, 1, figsize=(11, 15), sharex=True)
    spans = _phase_spans(ts) if not ts.empty else []
    for ax in axes:
        for start, end, ph in spans:
            if ph != "vehicle-following":
                ax.axvspan(start, end, color=PHASE_COLOURS.get(ph, "#eeeeee"), zorder=0)
    colours: dict[str, str] = {}
    for vid, g in ts.groupby("vehicle", sort=True):
        t = g["t"].to_numpy()
        (line,) = axes[0].plot(t, g["v_x"], label=str(vid))
        colours[str(vid)] = line.get_color()
        axes[1].plot(t, g["x"], label=str(vid), color=line.get_color())
        axes[2].plot(t, g["y"], label=str(vid), color=line.get_color())
        axes[3].plot(t, g["e_x"], label=str(vid), color=line.get_color())
    _acceleration_panel(axes[4], ts, colours)
    for ax, label in zip(axes[:4], ["$v_x$ [m/s]", "x [m]", "y [m]", "$e_x$ [m]"], strict=True):
        ax.set_ylabel(label)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8, ncol=4)
    axes[-1].set_xlabel("t [s]")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c, ec="0.5") for p, c in PHASE_COLOURS.items()]
    # the title on the left, the phases on the right, both above the axes (never over a curve)
    fig.legend(handles, list(PHASE_COLOURS), loc="upper right", fontsize=8, ncol=len(handles),
               bbox_to_anchor=(0.99, 0.995))  # fmt: skip
    fig.suptitle(title, x=0.02, ha="left")
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.965))
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: Platoons named in ``time-space.png``'s legend, at most (the rest share the colours).
TIME_SPACE_LEGEND = 20


def _tracks(samples: pd.DataFrame, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The vehicles' tracks ``(t, s [km])`` as one line, for one plot call.

    NaN between two vehicles, and where a vehicle was away from the lane for more than one
    sample ``step`` [s].
    """
    g = samples.sort_values(["vehicle", "t"], kind="stable")
    t = g["t"].to_numpy(dtype=float)
    s = g["s"].to_numpy(dtype=float) / 1e3
    vid = g["vehicle"].to_numpy()
    cut = np.flatnonzero((vid[1:] != vid[:-1]) | (np.diff(t) > 1.5 * step)) + 1
    return np.insert(t, cut, np.nan), np.insert(s, cut, np.nan)


def time_space_figure(pos: pd.DataFrame, path: Path, title: str) -> bool:
    """``time-space.png``: the road over time, lane by lane, the platoons' vehicles coloured.

    One panel per road lane that a platoon's vehicle used (the leftmost lane on top), each
    vehicle's track in it from the samples of ``time_space.parquet``: grey for traffic, in its
    platoon's colour (:func:`platoon_cosim.outputs.platoon_colour`, as in ``--gui``) for the
    platoons' vehicles. A platoon is a band of parallel lines; a join, a merge or a split shows
    where bands meet or part. Returns False (nothing written) if there is no sample.
    """
    if pos.empty:
        return False
    plt = _pyplot()
    times = np.unique(pos["t"].to_numpy(dtype=float))
    step = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    mine = pos[pos["platoon"] != ""]
    lanes = sorted(set(mine["lane"]) or {int(pos["lane"].mode().iloc[0])}, reverse=True)
    names = sorted(set(mine["platoon"]), key=lambda n: (len(n), n))
    height = 0.6 + 3.0 * len(lanes)
    fig, axes = plt.subplots(len(lanes), 1, figsize=(11, height), sharex=True, sharey=True,
                             squeeze=False)  # fmt: skip
    for ax, lane in zip(axes[:, 0], lanes, strict=True):
        here = pos[pos["lane"] == lane]
        ax.plot(*_tracks(here[here["platoon"] == ""], step), color="0.78", lw=0.5)
        for name, g in here[here["platoon"] != ""].groupby("platoon", sort=False):
            ax.plot(*_tracks(g, step), color=platoon_colour(str(name)), lw=1.2)
        ax.set_ylabel(f"lane {lane}: s [km]")
        ax.grid(alpha=0.3)
    labels = ["traffic", *names[:TIME_SPACE_LEGEND]]
    handles = [plt.Line2D([], [], color="0.78" if n == "traffic" else platoon_colour(n))
               for n in labels]  # fmt: skip
    fig.legend(handles, labels, loc="upper right", fontsize=8, ncol=min(11, len(handles)),
               bbox_to_anchor=(0.99, 0.998))  # fmt: skip
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{title}: time-space", x=0.02, ha="left")
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.45 / height))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def run_figures(
    ts: pd.DataFrame, folder: Path, title: str, positions: pd.DataFrame | None = None
) -> list[Path]:
    """Figs. 9-14 in the paper's style, and the time-space diagram.

    ``run.png``: speeds, positions, lateral positions, spacing errors and the accelerations
    (:func:`metrics.accelerations`, the envelope's limits dashed) with the phases shaded, of the
    first platoon; each further platoon of the run has its own, ``run-P1.png``, ...;
    ``timing.png``: the computation time per step, of every truck; ``time-space.png``
    (:func:`time_space_figure`) from ``positions`` (``time_space.parquet``), if given.
    """
    plt = _pyplot()
    paths = []
    names = list(dict.fromkeys(ts["platoon"])) if "platoon" in ts and not ts.empty else []
    for i, name in enumerate(names or [""]):
        mine = ts[ts["platoon"] == name] if name else ts
        path = folder / ("run.png" if i == 0 else f"run-{name}.png")
        label = f"{title}, platoon {name}" if len(names) > 1 else title
        _run_figure(plt, mine, path, label)
        paths.append(path)
    fig, ax = plt.subplots(figsize=(11, 4))
    outer = ts.dropna(subset=["outer_solve_s"])
    ax.plot(ts["t"], ts["inner_solve_s"] * 1e3, "k.", ms=2, label=r"inner loop ($\tau_2$)")
    ax.plot(outer["t"], outer["outer_solve_s"] * 1e3, "o", color="tab:red", ms=3, mfc="none",
            label=r"outer loop ($\tau_1$)")  # fmt: skip
    ax.set_xlabel("t [s]")
    ax.set_ylabel("computation time [ms]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Computation time per step (cf. Fig. 14)")
    fig.tight_layout()
    paths.append(folder / "timing.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    if positions is not None and time_space_figure(positions, folder / "time-space.png", title):
        paths.append(folder / "time-space.png")
    return paths
