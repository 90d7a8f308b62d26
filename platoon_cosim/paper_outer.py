"""The paper's outer-loop results side by side with ours: figures and tables of the notebooks.

Three groups, one per notebook of ``notebooks/`` (issue #13):

* Section V.A, Figs. 7/8 (``01_outer_loop.ipynb``): :func:`run_section_va`,
  :func:`reference_profiles`, :func:`outer_loop_figure`, :func:`violation_table`,
  :func:`section_va_claims`.
* The terminal ingredients (``02_terminal_ingredients.ipynb``): P, kappa (Problem 2, (34)),
  Omega (37) with A1-A4 and the inner loop's Gamma_h (Lemma 2, (52)): :func:`check_34`,
  :func:`check_terminal_conditions`, :func:`omega_slice`, :func:`omega_projection`,
  :func:`omega_figure`, :func:`matrix_comparison`, :func:`check_gamma_h`,
  :func:`terminal_claims`.
* The computation time, Fig. 14 (``06_computation_time.ipynb``, the run from
  :func:`platoon_cosim.paper_figures.run_case`): :func:`step_times`,
  :func:`computation_time_figure`, :func:`computation_time_table`,
  :func:`dmpc_benchmark_table`, :func:`nmpc_benchmark_table`, :func:`computation_claims`.

Every figure function returns a :class:`matplotlib.figure.Figure` (nothing is written); every
table is a :class:`pandas.DataFrame` whose unit is in each column's name. The paper's numbers
are module constants, each with the place it is printed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.optimize import linprog

from controllers.kinematics import A_matrix, B_matrix, OuterLoopParams, reference_from_input
from controllers.terminal import Polytope, TerminalIngredients, decrease_matrix, pldi_vertices
from platoon_cosim.config import ControllerConfig
from platoon_cosim.plots import CONTROLLER_STYLE
from platoon_cosim.reproduce import CASES, OuterLoopCase, run_case

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FloatArray = NDArray[np.float64]

#: Tolerance of the constraint checks on closed-loop trajectories (solver accuracy).
TOL = 1e-6

# ---------------------------------------------------------------------------------------------
# The paper's numbers.

#: Terminal penalty P_i printed in Section V (before V.A).
PAPER_P = np.array(
    [[16.847, -3.045, -25.530], [-3.045, 67.143, 192.074], [-25.530, 192.074, 1818.035]]
)
#: Terminal control gain K_i (kappa_i) printed in Section V (before V.A).
PAPER_K = np.array([[-2.089, 1.343, 15.790], [0.158, 1.827, 2.529], [-0.009, -0.756, -9.302]])
#: Terminal penalty Gamma_h of the inner loop, (52) (lower triangle printed; symmetric).
PAPER_GAMMA_H = np.array(
    [
        [2.8292e7, 3.0803e5, -5.1186e5],
        [3.0803e5, 2.6477e8, 3.3141e8],
        [-5.1186e5, 3.3141e8, 7.5004e8],
    ]
)
#: Gamma_x of Table III [(s/m)^2, (s/m)^2, (s/rad)^2] (the package's default differs, README).
TABLE_III_GAMMA_X = (3.0e5, 5.0e7, 1.5e6)
#: The worst computation time of a step, Section V.C / Fig. 14 [s] (MATLAB, i7-10700).
PAPER_MAX_STEP_S = 0.0356

# ---------------------------------------------------------------------------------------------
# Section V.A: Figs. 7 and 8.

#: The nine panels of Figs. 7/8: (key, y label with unit, panel letter).
PANELS: tuple[tuple[str, str, str], ...] = (
    ("e_x", "$e_x$ [m]", "a"),
    ("e_y", "$e_y$ [m]", "b"),
    ("e_psi", r"$e_\varphi$ [rad]", "c"),
    ("v_x_r", "$v_x^r$ [m/s]", "d"),
    ("v_y_r", "$v_y^r$ [m/s]", "e"),
    ("gamma_r", r"$\gamma^r$ [rad/s]", "f"),
    ("dv_x_r", r"$\Delta v_x^r$ [m/s]", "g"),
    ("dv_y_r", r"$\Delta v_y^r$ [m/s]", "h"),
    ("dgamma_r", r"$\Delta\gamma^r$ [rad/s]", "i"),
)
#: Units of the panels' quantities, for the tables.
PANEL_UNITS = {
    "e_x": "m", "e_y": "m", "e_psi": "rad", "v_x_r": "m/s", "v_y_r": "m/s", "gamma_r": "rad/s",
    "dv_x_r": "m/s", "dv_y_r": "m/s", "dgamma_r": "rad/s",
}  # fmt: skip
#: Panels the paper leaves out for Controller A (Remark 11: its model has no yaw rate).
NOT_PLOTTED_FOR_A = ("gamma_r", "dgamma_r")


def run_section_va(
    config: ControllerConfig | None = None, duration: float | None = None
) -> dict[int, tuple[pd.DataFrame, dict[str, Any]]]:
    """Run Cases 1 and 2 of Section V.A with the three controllers.

    Parameters
    ----------
    config
        Controller parameters (default: the paper's, Tables II and III).
    duration
        Length of each run [s] (default: the paper's 60 s).

    Returns
    -------
    dict
        Case number -> (trajectories, summary) of :func:`platoon_cosim.reproduce.run_case`.
    """
    config = config or ControllerConfig()
    out = {}
    for number, case in CASES.items():
        c = case if duration is None else replace(case, duration=float(duration))
        out[number] = run_case(c, config)
    return out


def panel_bounds(config: ControllerConfig) -> dict[str, tuple[float, float]]:
    """The dash-dot bounds of each panel of Figs. 7/8 (Table III), keyed as :data:`PANELS`.

    States: the set (24) of the first centreline; ``v_x^r``: the speed bounds (8); ``v_y^r`` and
    ``gamma^r``: the input set (26) mapped by (33) on a straight road; increments: the increment
    set (27) mapped by (33) (``Delta v_x^r = -Delta u_1``, ``Delta gamma^r = -Delta u_3``).

    Parameters
    ----------
    config
        Controller parameters.

    Returns
    -------
    dict
        Panel key -> ``(lower, upper)`` in the panel's unit.
    """
    p, veh = config.outer_loop, config.vehicle
    x_min, x_max = p.state_bounds(0)
    u_min, u_max = p.input_bounds()
    du_min, du_max = p.increment_bounds()
    return {
        "e_x": (x_min[0], x_max[0]),
        "e_y": (x_min[1], x_max[1]),
        "e_psi": (x_min[2], x_max[2]),
        "v_x_r": (veh.v_x_min, veh.v_x_max),
        "v_y_r": (u_min[1], u_max[1]),
        "gamma_r": (-u_max[2], -u_min[2]),
        "dv_x_r": (-du_max[0], -du_min[0]),
        "dv_y_r": (du_min[1], du_max[1]),
        "dgamma_r": (-du_max[2], -du_min[2]),
    }


def reference_profiles(df: pd.DataFrame, case: OuterLoopCase) -> pd.DataFrame:
    """The nine series of Figs. 7/8 from the trajectories of :func:`run_case`.

    The reference is (33) on the straight road (``gamma_des = 0``) behind the leader at
    ``case.v_leader``; its increments include ``zeta(0) - zeta(-1)``, ``zeta(-1)`` from the
    paper's ``u_1(0)`` (the input before the start). The states are ``x(k)``, ``k = 0, 1, ...``.

    Parameters
    ----------
    df
        Trajectories (columns ``controller, t, e_x, e_y, e_psi, u1, u2, u3``).
    case
        The case the trajectories come from.

    Returns
    -------
    DataFrame
        Columns ``controller``, ``t`` [s] and the keys of :data:`PANELS`, one row per outer step.
    """
    frames = []
    for name, g in df.groupby("controller", sort=False):
        u = np.vstack([case.u_prev, g[["u1", "u2", "u3"]].to_numpy(float)])
        ref = reference_from_input(u, case.v_leader, 0.0)  # (33)
        d = np.diff(ref, axis=0)
        frames.append(
            pd.DataFrame(
                {
                    "controller": name,
                    "t": g["t"].to_numpy(float),
                    "e_x": g["e_x"].to_numpy(float),
                    "e_y": g["e_y"].to_numpy(float),
                    "e_psi": g["e_psi"].to_numpy(float),
                    "v_x_r": ref[1:, 0],
                    "v_y_r": ref[1:, 1],
                    "gamma_r": ref[1:, 2],
                    "dv_x_r": d[:, 0],
                    "dv_y_r": d[:, 1],
                    "dgamma_r": d[:, 2],
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def _pyplot() -> Any:
    import matplotlib

    if not matplotlib.get_backend().lower().startswith(("module://matplotlib_inline", "agg")):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def outer_loop_figure(
    df: pd.DataFrame, case: OuterLoopCase, config: ControllerConfig | None = None
) -> Figure:
    """Fig. 7 (Case 1) or Fig. 8 (Case 2): the nine panels, bounds dash-dot.

    Rows: the state ``x_1`` (a-c); the reference ``v_x^r, v_y^r, gamma^r`` of (33) (d-f); its
    increments per outer step (g-i). Line styles as in the paper: Controller A dash-dot black,
    Controller B dashed blue, the proposed DMPC solid red. As in the paper (Remark 11), the
    yaw-rate panels (f, i) leave Controller A out.

    Parameters
    ----------
    df
        Trajectories of :func:`platoon_cosim.reproduce.run_case`.
    case
        The case.
    config
        Controller parameters (the bounds; default: the paper's).

    Returns
    -------
    Figure
        3 x 3 axes, each with its unit, a legend and the bounds of :func:`panel_bounds`.
    """
    plt = _pyplot()
    config = config or ControllerConfig()
    prof = reference_profiles(df, case)
    bounds = panel_bounds(config)
    fig, axes = plt.subplots(3, 3, figsize=(14, 10), sharex=True)
    for ax, (key, label, letter) in zip(axes.flat, PANELS, strict=True):
        for name, g in prof.groupby("controller", sort=False):
            if name == "pid" and key in NOT_PLOTTED_FOR_A:
                continue
            style = CONTROLLER_STYLE.get(str(name), {"label": str(name)})
            drawn = "steps-post" if key.startswith("d") else "default"
            ax.plot(g["t"], g[key], linewidth=1.4, drawstyle=drawn, **style)
        for i, b in enumerate(bounds[key]):
            ax.axhline(b, color="0.3", linestyle="-.", linewidth=0.8,
                       label="bounds (Table III)" if i == 0 else None)  # fmt: skip
        ax.set_title(f"({letter})", fontsize=9, loc="left")
        ax.set_ylabel(label)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=6.5)
    fig.suptitle(
        f"Reference sequence profiles of vehicle V1, Case {case.number} "
        f"(cf. Fig. {6 + case.number})"
    )
    fig.tight_layout()
    return fig


def violation_table(
    df: pd.DataFrame, case: OuterLoopCase, config: ControllerConfig | None = None
) -> pd.DataFrame:
    """Measured constraint violations per controller and panel of Figs. 7/8.

    A state bound applies to ``x(k+1)``, ``k >= 0`` ((29d): ``x(0)`` is given); the reference
    and its increments to every step, the first increment ``zeta(0) - zeta(-1)`` included.

    Parameters
    ----------
    df
        Trajectories of :func:`platoon_cosim.reproduce.run_case`.
    case
        The case.
    config
        Controller parameters (the bounds of :func:`panel_bounds`).

    Returns
    -------
    DataFrame
        One row per controller and panel: ``controller``, ``panel`` (Fig. letter), ``quantity``,
        ``lower``, ``upper`` (the bounds), ``min``, ``max`` (measured), ``steps outside``,
        ``max excess`` (largest distance outside the bounds, 0 if none), all in ``unit``.
    """
    config = config or ControllerConfig()
    prof = reference_profiles(df, case)
    bounds = panel_bounds(config)
    rows = []
    for name, g in prof.groupby("controller", sort=False):
        for key, _label, letter in PANELS:
            values = g[key].to_numpy(float)
            if key in ("e_x", "e_y", "e_psi"):
                values = values[1:]
            lo, hi = bounds[key]
            excess = np.maximum(values - hi, lo - values)
            rows.append(
                {
                    "controller": str(name),
                    "panel": f"Fig. {6 + case.number}{letter}",
                    "quantity": key,
                    "unit": PANEL_UNITS[key],
                    "lower": lo,
                    "upper": hi,
                    "min": float(values.min()),
                    "max": float(values.max()),
                    "steps outside": int(np.sum(excess > TOL)),
                    "max excess": float(max(0.0, excess.max())),
                }
            )
    return pd.DataFrame(rows)


def violation_summary(
    results: Mapping[int, tuple[pd.DataFrame, dict[str, Any]]],
    config: ControllerConfig | None = None,
) -> pd.DataFrame:
    """Steps outside the bounds per case and controller, grouped as the paper discusses them.

    Parameters
    ----------
    results
        Output of :func:`run_section_va`.
    config
        Controller parameters.

    Returns
    -------
    DataFrame
        Index ``(case, controller)``; columns: steps with a state outside (24) (``states``),
        with ``v_x^r`` outside (8) (``v_x^r``), with ``v_y^r`` or ``gamma^r`` outside (26)
        (``v_y^r, gamma^r``), with an increment outside (27) (``increments``), the largest
        ``|Delta v_x^r|`` excess [m/s], the steps whose state constraints the DMPC softened
        (``softened``) and the settling time into (20) [s].
    """
    config = config or ControllerConfig()
    bounds = panel_bounds(config)
    groups = {"states": ("e_x", "e_y", "e_psi"), "v_x^r": ("v_x_r",),
              "v_y^r, gamma^r": ("v_y_r", "gamma_r"),
              "increments": ("dv_x_r", "dv_y_r", "dgamma_r")}  # fmt: skip
    rows = []
    for number, (df, summary) in results.items():
        prof = reference_profiles(df, CASES[number])
        for name, g in prof.groupby("controller", sort=False):
            row: dict[str, Any] = {
                "case": number,
                "controller": CONTROLLER_STYLE[str(name)]["label"],
            }
            for column, keys in groups.items():
                outside = np.zeros(len(g), dtype=bool)
                for key in keys:
                    lo, hi = bounds[key]
                    v = g[key].to_numpy(float)
                    outside |= (v > hi + TOL) | (v < lo - TOL)
                if column == "states":  # x(0) is given (29d)
                    outside[0] = False
                row[column] = int(outside.sum())
            dv = g["dv_x_r"].to_numpy(float)
            lo, hi = bounds["dv_x_r"]
            row["max Δv_x^r excess [m/s]"] = float(max(0.0, np.max(np.maximum(dv - hi, lo - dv))))
            row["softened"] = int(summary[str(name)]["softened_steps"])
            row["settling [s]"] = summary[str(name)]["settling_time_s"]
            rows.append(row)
    return pd.DataFrame(rows).set_index(["case", "controller"])


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def section_va_claims(
    results: Mapping[int, tuple[pd.DataFrame, dict[str, Any]]],
    config: ControllerConfig | None = None,
) -> pd.DataFrame:
    """Paper vs measured for the claims of Section V.A (the text under Figs. 7 and 8).

    Parameters
    ----------
    results
        Output of :func:`run_section_va` (both cases).
    config
        Controller parameters.

    Returns
    -------
    DataFrame
        Columns ``claim``, ``source`` (figure panels), ``paper``, ``measured`` and ``agrees``.
    """
    vs: dict[Any, dict[Any, Any]] = violation_summary(results, config).to_dict("index")
    a, b, d = (CONTROLLER_STYLE[k]["label"] for k in ("pid", "dmpc-no-increment", "dmpc"))
    rows: list[dict[str, Any]] = []

    def add(claim: str, source: str, paper: str, measured: str, agrees: bool) -> None:
        rows.append({"claim": claim, "source": source, "paper": paper, "measured": measured,
                     "agrees": agrees})  # fmt: skip

    for case, fig in ((1, 7), (2, 8)):
        s = results[case][1]
        final = {k: float(v["final_abs_max"]) for k, v in s.items()}
        add(f"Case {case}: x_1 converges to 0 for all controllers", f"Fig. {fig}a-c", "yes",
            "max |x_1| at the end = " + ", ".join(f"{k} {v:.1e}" for k, v in final.items()),
            all(v < 0.1 for v in final.values()))  # fmt: skip
        inc = {c: int(vs[(case, c)]["increments"]) for c in (a, b, d)}
        add(f"Case {case}: the proposed DMPC keeps every increment bound (27)",
            f"Fig. {fig}g-i", "yes", f"{inc[d]} steps outside", inc[d] == 0)  # fmt: skip
        add(f"Case {case}: Controllers A and B violate increment bounds", f"Fig. {fig}g-i", "yes",
            f"A: {inc[a]} steps, B: {inc[b]} steps", inc[a] > 0 and inc[b] > 0)  # fmt: skip
    settle = {c: vs[(1, c)]["settling [s]"] for c in (a, b, d)}
    never = math.inf  # not settled within the run
    add("Case 1: B converges fastest, A slowest", "Fig. 7a-c", "yes",
        ", ".join(f"{c}: {t} s" for c, t in settle.items()),
        (settle[b] or never) <= (settle[d] or never) <= (settle[a] or never))  # fmt: skip
    st_a, vx_a = int(vs[(1, a)]["states"]), int(vs[(1, a)]["v_x^r"])
    add("Case 1: Controller A violates the state bounds", "Fig. 7a", "yes",
        f"{st_a} steps outside (24)", st_a > 0)  # fmt: skip
    add("Case 1: Controller A violates the speed bounds", "Fig. 7d", "yes",
        f"{vx_a} steps with v_x^r outside [10, 35] m/s", vx_a > 0)  # fmt: skip
    vx = {c: int(vs[(2, c)]["v_x^r"]) for c in (a, b, d)}
    add("Case 2: B and the proposed DMPC keep v_x^r in its bounds", "Fig. 8d", "yes",
        f"B: {vx[b]}, proposed: {vx[d]} steps outside", vx[b] == 0 and vx[d] == 0)  # fmt: skip
    add("Case 2: Controller A violates the speed bounds", "Fig. 8d", "yes",
        f"{vx[a]} steps outside", vx[a] > 0)  # fmt: skip
    soft = int(vs[(2, d)]["softened"])
    add("Case 2: Problem 1 is feasible from x_1(0) = [35, -0.7, -0.02]", "Sec. V.A, Table III",
        "yes (implied)", f"no: e_x(0) = 35 m > e_x^max = 20.1 m; {soft} steps softened",
        soft == 0)  # fmt: skip
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------
# Terminal ingredients: (34), A1-A4, Omega, Gamma_h.


def check_34(
    P: FloatArray, K: FloatArray, params: OuterLoopParams, speeds: Sequence[float]
) -> pd.DataFrame:
    """(34) at each speed: the largest eigenvalue of its left side minus its right side.

    Parameters
    ----------
    P, K
        Terminal penalty and terminal gain ``kappa_i``.
    params
        Outer-loop parameters (``Q_i``, ``R_i``, ``tau1``).
    speeds
        Speeds ``v_x`` [m/s] at which ``A_i(v_x)`` of (17) is evaluated.

    Returns
    -------
    DataFrame
        Columns ``v_x [m/s]``; ``max eig (34) [-]``, the largest eigenvalue of
        ``Acl^T P Acl - P + Q + K^T R K`` (in the units of the stage cost per unit state, made
        dimensionless by the scaling of Q): (34) holds where it is <= 0; ``rho(A+BK) [-]``, the
        spectral radius of the closed loop (< 1: stable); ``(34) holds``.
    """
    Q, R = np.diag(params.Q), np.diag(params.R)
    B = B_matrix(params.tau1)
    rows = []
    for v in speeds:
        A = A_matrix(float(v), params.tau1)
        M = decrease_matrix(np.asarray(P, float), np.asarray(K, float), Q, R, A, B)
        lam = float(np.linalg.eigvalsh(0.5 * (M + M.T)).max())
        rho = float(np.abs(np.linalg.eigvals(A + B @ K)).max())
        rows.append({"v_x [m/s]": float(v), "max eig (34) [-]": lam, "rho(A+BK) [-]": rho,
                     "(34) holds": lam <= 1e-9 * max(1.0, float(np.abs(P).max()))})  # fmt: skip
    return pd.DataFrame(rows)


def _lp_max(c: FloatArray, poly: Polytope) -> tuple[float, FloatArray]:
    """``max c^T x`` over ``poly`` and its maximiser."""
    res = linprog(-np.asarray(c, float), A_ub=poly.A, b_ub=poly.b,
                  bounds=[(None, None)] * poly.A.shape[1], method="highs")  # fmt: skip
    if res.status != 0:
        raise ValueError(f"LP over the polytope failed: {res.message}")
    return float(-res.fun), np.asarray(res.x, float)


def check_terminal_conditions(
    terminal: TerminalIngredients, params: OuterLoopParams, speeds: Sequence[float] | None = None
) -> pd.DataFrame:
    """A1-A4 of (37) checked on Omega with one LP per row (independently of how it was built).

    Parameters
    ----------
    terminal
        P, K and Omega.
    params
        Outer-loop parameters (the sets (24), (26), (27)).
    speeds
        Speeds [m/s] at which (A4) is checked (default: both ends of ``terminal.v_range`` and
        three speeds between them).

    Returns
    -------
    DataFrame
        One row per condition and component: ``condition``, ``quantity``, ``unit``, the
        measured ``min`` and ``max`` over Omega, the ``lower`` and ``upper`` bound and
        ``holds``, and ``imposed`` (False for A3 on Controller B's set, built without it).
        (A1): each state over Omega inside (24) (every centreline); (A2): ``K_j x``
        inside (26); (A3): the width ``max - min`` of ``K_j x`` over Omega against
        ``min(du_max_j, -du_min_j)`` (then ``K (x1 - x2)`` lies in (27)); (A4): the largest
        ``max_{x in Omega} a_r^T (A(v) + B K) x - b_r`` over the rows ``a_r^T x <= b_r`` of
        Omega and the speeds, which must be <= 0.
    """
    om = terminal.omega
    x_min, x_max = params.state_bounds(None)
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    lo_v, hi_v = terminal.v_range
    speeds = list(speeds) if speeds is not None else list(np.linspace(lo_v, hi_v, 5))
    tol = 1e-7
    rows = []

    def rng(c: FloatArray) -> tuple[float, float]:
        return -_lp_max(-c, om)[0], _lp_max(c, om)[0]

    for i, (name, unit) in enumerate((("e_x", "m"), ("e_y", "m"), ("e_psi", "rad"))):
        lo, hi = rng(np.eye(3)[i])
        rows.append({"condition": "A1", "quantity": name, "unit": unit, "min": lo, "max": hi,
                     "lower": x_min[i], "upper": x_max[i],
                     "holds": lo >= x_min[i] - tol and hi <= x_max[i] + tol})  # fmt: skip
    units = ("m/s", "m/s", "rad/s")
    for j in range(3):
        lo, hi = rng(terminal.K[j])
        rows.append({"condition": "A2", "quantity": f"(K x)_{j + 1}", "unit": units[j],
                     "min": lo, "max": hi, "lower": u_min[j], "upper": u_max[j],
                     "holds": lo >= u_min[j] - tol and hi <= u_max[j] + tol})  # fmt: skip
    for j in range(3):
        lo, hi = rng(terminal.K[j])
        allowed = float(min(du_max[j], -du_min[j]))
        rows.append({"condition": "A3", "quantity": f"width of (K x)_{j + 1}", "unit": units[j],
                     "min": 0.0, "max": hi - lo, "lower": 0.0, "upper": allowed,
                     "holds": hi - lo <= allowed + tol})  # fmt: skip
    for row in rows:
        row["imposed"] = row["condition"] != "A3" or terminal.increments
    B = B_matrix(params.tau1)
    worst = -math.inf
    for v in speeds:
        Acl = A_matrix(float(v), params.tau1) + B @ terminal.K
        for a_r, b_r in zip(om.A, om.b, strict=True):
            worst = max(worst, _lp_max(Acl.T @ a_r, om)[0] - float(b_r))
    rows.append({"condition": "A4", "quantity": "max_r (support of a_r^T Acl x) - b_r",
                 "unit": "-", "min": worst, "max": worst, "lower": -math.inf, "upper": 0.0,
                 "holds": worst <= tol, "imposed": True})  # fmt: skip
    return pd.DataFrame(rows)


def _polygon_order(points: FloatArray) -> FloatArray:
    """The points of a convex polygon in counter-clockwise order."""
    c = points.mean(axis=0)
    return points[np.argsort(np.arctan2(points[:, 1] - c[1], points[:, 0] - c[0]))]


def omega_slice(poly: Polytope, dims: tuple[int, int], fixed: float = 0.0) -> FloatArray:
    """Vertices of the 2-D slice of ``{x : A x <= b}`` through ``x_k = fixed``.

    Parameters
    ----------
    poly
        A bounded polytope in R^3.
    dims
        The two coordinates kept (0: e_x [m], 1: e_y [m], 2: e_psi [rad]).
    fixed
        Value of the third coordinate on the slice, in its unit.

    Returns
    -------
    ndarray
        Shape (n, 2), counter-clockwise; empty (0, 2) if the slice is empty.
    """
    from scipy.spatial import HalfspaceIntersection

    (k,) = {0, 1, 2} - set(dims)
    A2, b2 = poly.A[:, list(dims)], poly.b - poly.A[:, k] * fixed
    # Chebyshev centre: an interior point of the slice.
    norms = np.linalg.norm(A2, axis=1)
    res = linprog([0.0, 0.0, -1.0], A_ub=np.column_stack([A2, norms]), b_ub=b2,
                  bounds=[(None, None), (None, None), (0.0, None)], method="highs")  # fmt: skip
    if res.status != 0 or res.x[2] <= 1e-12:
        return np.zeros((0, 2))
    hs = HalfspaceIntersection(np.column_stack([A2, -b2]), res.x[:2])
    return _polygon_order(np.unique(np.round(hs.intersections, 12), axis=0))


def omega_projection(poly: Polytope, dims: tuple[int, int], directions: int = 120) -> FloatArray:
    """Vertices of the projection of ``{x : A x <= b}`` onto two coordinates (support points).

    One LP per direction; the projection of a polytope is the polygon whose vertices are the
    maximisers of its support directions, exact once every vertex's normal cone holds one of
    the ``directions`` equally spaced directions (an inner approximation otherwise).

    Parameters
    ----------
    poly
        A bounded polytope in R^3.
    dims
        The two coordinates (0: e_x [m], 1: e_y [m], 2: e_psi [rad]).
    directions
        Number of support directions.

    Returns
    -------
    ndarray
        Shape (n, 2), counter-clockwise.
    """
    from scipy.spatial import ConvexHull

    # Scale the directions by the extent of each axis: the units differ (m vs rad).
    pts = []
    extent = []
    for d in dims:
        e = np.eye(3)[d]
        extent.append(_lp_max(e, poly)[0] + _lp_max(-e, poly)[0])
    for th in np.linspace(0.0, 2.0 * np.pi, directions, endpoint=False):
        c = np.zeros(3)
        c[dims[0]], c[dims[1]] = np.cos(th) / extent[0], np.sin(th) / extent[1]
        pts.append(_lp_max(c, poly)[1][list(dims)])
    p = np.unique(np.round(np.array(pts), 12), axis=0)
    return p[ConvexHull(p).vertices]


_STATE_LABELS = ("$e_x$ [m]", "$e_y$ [m]", r"$e_\varphi$ [rad]")


def omega_figure(
    terminal: TerminalIngredients,
    params: OuterLoopParams,
    terminal_b: TerminalIngredients | None = None,
) -> Figure:
    """Omega (37) in three planes of the error state: slices through 0 and projections.

    Each panel shows the slice of Omega with the third coordinate at 0 (filled), the projection
    of Omega onto the plane (solid outline), the same slice of Controller B's set (without A3,
    dashed) and the state set (24) of A1 (dash-dot; the intersection over the centrelines).

    Parameters
    ----------
    terminal
        The proposed DMPC's terminal ingredients.
    params
        Outer-loop parameters (the state set).
    terminal_b
        Controller B's terminal ingredients (optional).

    Returns
    -------
    Figure
        Three axes: (e_x, e_y), (e_x, e_psi), (e_y, e_psi), in the states' units.
    """
    plt = _pyplot()
    from matplotlib.patches import Polygon, Rectangle

    x_min, x_max = params.state_bounds(None)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    for ax, dims in zip(axes, ((0, 1), (0, 2), (1, 2)), strict=True):
        sl = omega_slice(terminal.omega, dims)
        pr = omega_projection(terminal.omega, dims)
        ax.add_patch(Polygon(sl, closed=True, color="tab:red", alpha=0.35,
                             label=r"$\Omega$ slice (third state = 0)"))  # fmt: skip
        ax.add_patch(Polygon(pr, closed=True, fill=False, color="tab:red", linewidth=1.5,
                             label=r"$\Omega$ projection"))  # fmt: skip
        pts = [sl, pr]
        if terminal_b is not None:
            sb = omega_slice(terminal_b.omega, dims)
            ax.add_patch(Polygon(sb, closed=True, fill=False, color="tab:blue", linestyle="--",
                                 linewidth=1.2,
                                 label=r"$\Omega$ of Controller B (slice)"))  # fmt: skip
            pts.append(sb)
        lo, hi = x_min[list(dims)], x_max[list(dims)]
        ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False,
                               color="0.3", linestyle="-.", linewidth=0.9,
                               label="state set (24), A1"))  # fmt: skip
        allp = np.vstack(pts)
        span = allp.max(axis=0) - allp.min(axis=0)
        ax.set_xlim(allp[:, 0].min() - 0.15 * span[0], allp[:, 0].max() + 0.15 * span[0])
        ax.set_ylim(allp[:, 1].min() - 0.15 * span[1], allp[:, 1].max() + 0.15 * span[1])
        ax.set_xlabel(_STATE_LABELS[dims[0]])
        ax.set_ylabel(_STATE_LABELS[dims[1]])
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(
        rf"Terminal set $\Omega$ (37) of the proposed DMPC, $v_x \in$ "
        rf"[{terminal.v_range[0]:g}, {terminal.v_range[1]:g}] m/s"
    )
    fig.tight_layout()
    return fig


def matrix_comparison(ours: FloatArray, paper: FloatArray, name: str) -> pd.DataFrame:
    """Entries of a matrix as printed in the paper and as computed here, side by side.

    Parameters
    ----------
    ours, paper
        Matrices of the same shape.
    name
        Symbol of the matrix (e.g. ``"P"``).

    Returns
    -------
    DataFrame
        Columns ``entry`` (1-based, ``"P[1,2]"``), ``paper``, ``ours`` and ``ratio`` (ours /
        paper; NaN where the paper prints 0).
    """
    ours, paper = np.asarray(ours, float), np.asarray(paper, float)
    rows = []
    for (i, j), p in np.ndenumerate(paper):
        o = float(ours[i, j])
        rows.append({"entry": f"{name}[{i + 1},{j + 1}]", "paper": float(p), "ours": o,
                     "ratio": o / float(p) if p != 0 else math.nan})  # fmt: skip
    return pd.DataFrame(rows)


def check_gamma_h(
    G: FloatArray,
    Gamma_x: Sequence[float],
    Gamma_u: Sequence[float],
    tau2: float,
    gamma_range: tuple[float, float],
    speeds: int = 5,
) -> pd.DataFrame:
    """The discrete form of Lemma 2 for a terminal penalty ``G``, at yaw rates of the PLDI.

    For the error system ``x+ = A_hat(gamma) x + tau2 u`` of (49)-(51), ``G`` is a terminal
    penalty if one gain ``K`` gives ``M(K, A) = (A + B K)^T G (A + B K) - G + Gamma_x +
    K^T Gamma_u K <= 0`` for every ``A`` of the PLDI (50). Two figures per yaw rate:

    * with the common gain ``K0 = -(Gamma_u + B^T G B)^{-1} B^T G A_hat(0)`` (sufficient: if
      ``M(K0, A) <= 0`` at both vertices, it holds on the whole PLDI, ``M`` being convex in A);
    * with the gain that minimises ``M`` at that ``A`` alone,
      ``K* = -(Gamma_u + B^T G B)^{-1} B^T G A`` (necessary: if positive, no gain works).

    Parameters
    ----------
    G
        Terminal penalty (3 x 3).
    Gamma_x, Gamma_u
        Diagonals of the stage weights (42).
    tau2
        Inner sampling period [s].
    gamma_range
        Yaw-rate bounds ``(gamma_min, gamma_max)`` [rad/s] of the PLDI (50).
    speeds
        Number of yaw rates in the range.

    Returns
    -------
    DataFrame
        Columns ``gamma [rad/s]``, ``max eig, common gain [-]``, ``max eig, best gain [-]``
        (both relative to ``max |G|``) and ``holds`` (the sufficient test).
    """
    G = np.asarray(G, float)
    Gx, Gu = np.diag(np.asarray(Gamma_x, float)), np.diag(np.asarray(Gamma_u, float))
    B = tau2 * np.eye(3)
    scale = float(np.abs(G).max())

    def gain(A: FloatArray) -> FloatArray:
        return np.asarray(-np.linalg.solve(Gu + B.T @ G @ B, B.T @ G @ A), float)

    def worst(K: FloatArray, A: FloatArray) -> float:
        M = decrease_matrix(G, K, Gx, Gu, A, B)
        return float(np.linalg.eigvalsh(0.5 * (M + M.T)).max()) / scale

    K0 = gain(pldi_vertices(tau2, 0.0, 0.0)[0])
    rows = []
    for g in np.linspace(*gamma_range, speeds):
        A = pldi_vertices(tau2, float(g), float(g))[0]
        common = worst(K0, A)
        rows.append({"gamma [rad/s]": float(g), "max eig, common gain [-]": common,
                     "max eig, best gain [-]": worst(gain(A), A),
                     "holds": common <= 1e-9})  # fmt: skip
    return pd.DataFrame(rows)


def terminal_claims(
    terminal: TerminalIngredients,
    params: OuterLoopParams,
    gamma_h_table3: FloatArray,
    tau2: float,
    gamma_range: tuple[float, float],
    Gamma_u: Sequence[float],
) -> pd.DataFrame:
    """Paper vs measured for the terminal ingredients of Section V and (52).

    Parameters
    ----------
    terminal
        The proposed DMPC's P, K and Omega.
    params
        Outer-loop parameters.
    gamma_h_table3
        Our Gamma_h computed with Table III's Gamma_x (:data:`TABLE_III_GAMMA_X`).
    tau2
        Inner sampling period [s].
    gamma_range
        Yaw-rate bounds of the PLDI [rad/s].
    Gamma_u
        Diagonal of the inner loop's input weight (Table III).

    Returns
    -------
    DataFrame
        Columns ``claim``, ``source``, ``paper``, ``measured``, ``agrees``.
    """
    speeds = [float(v) for v in np.linspace(*terminal.v_range, 26)]
    printed = check_34(PAPER_P, PAPER_K, params, speeds)
    ours = check_34(terminal.P, terminal.K, params, speeds)
    cond = check_terminal_conditions(terminal, params)
    gh_paper = check_gamma_h(PAPER_GAMMA_H, TABLE_III_GAMMA_X, Gamma_u, tau2, gamma_range)
    gh_ours = check_gamma_h(gamma_h_table3, TABLE_III_GAMMA_X, Gamma_u, tau2, gamma_range)
    v0 = terminal.v_range[0]
    p0 = printed.iloc[0]
    rows = [
        {"claim": "printed P_i, K_i satisfy (34)", "source": "Sec. V, (34)", "paper": "yes",
         "measured": f"no: max eig {p0['max eig (34) [-]']:.3g} > 0 at v_x = {v0:g} m/s; "
                     f"holds at {int(printed['(34) holds'].sum())} of {len(printed)} speeds",
         "agrees": bool(printed["(34) holds"].all())},
        {"claim": "printed K_i stabilises A_i(v) + B_i K_i", "source": "Sec. V, (34)",
         "paper": "yes (implied by (34))",
         "measured": f"spectral radius {printed['rho(A+BK) [-]'].min():.2f} .. "
                     f"{printed['rho(A+BK) [-]'].max():.2f}",
         "agrees": bool((printed["rho(A+BK) [-]"] < 1).all())},
        {"claim": "Problem 2 gives P_i, K_i satisfying (34) on [v_min, v_max]",
         "source": "Problem 2, (35)-(36)", "paper": "yes",
         "measured": f"ours: max eig <= {ours['max eig (34) [-]'].max():.2g}, spectral radius <= "
                     f"{ours['rho(A+BK) [-]'].max():.3f}",
         "agrees": bool(ours["(34) holds"].all())},
        {"claim": "Omega satisfies A1-A4", "source": "(37), A1-A4", "paper": "yes",
         "measured": f"ours: {int(cond['holds'].sum())} of {len(cond)} checks hold, "
                     f"{len(terminal.omega.b)} facets",
         "agrees": bool(cond["holds"].all())},
        {"claim": "Gamma_h (52) is a terminal penalty for Table III's weights",
         "source": "Lemma 2, (52)", "paper": "yes",
         "measured": "discrete Lemma 2, one gain: max eig / max|G| = "
                     f"{gh_paper['max eig, common gain [-]'].max():.2g} (<= 0: holds)",
         "agrees": bool(gh_paper["holds"].all())},
        {"claim": "our Gamma_h (Table III weights) is one", "source": "Lemma 2 (discrete form)",
         "paper": "-",
         "measured": f"max eig / max|G| = {gh_ours['max eig, common gain [-]'].max():.2g}; "
                     f"diag {np.array2string(np.diag(gamma_h_table3), precision=3)}",
         "agrees": bool(gh_ours["holds"].all())},
    ]  # fmt: skip
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------
# Computation time: Fig. 14 and the benchmarks.


def step_times(ts: pd.DataFrame, vehicle: str = "V1") -> pd.DataFrame:
    """Computation time of each inner step of one vehicle, split as in Fig. 14.

    At a tau1 instant both loops run (``outer_solve_s`` is recorded): the step's time is the
    outer plus the inner solve. At the other (tau2) instants only the inner loop runs.

    Parameters
    ----------
    ts
        Time series of a run (``t``, ``vehicle``, ``outer_solve_s``, ``inner_solve_s``).
    vehicle
        The vehicle (the paper shows V1).

    Returns
    -------
    DataFrame
        Columns ``t [s]``, ``tau1 instant`` (bool), ``outer [ms]``, ``inner [ms]``,
        ``step [ms]``.
    """
    g = ts[ts["vehicle"] == vehicle].sort_values("t")
    if g.empty:
        raise ValueError(f"no rows of vehicle {vehicle!r} in the time series")
    outer = g["outer_solve_s"].to_numpy(float)
    inner = g["inner_solve_s"].to_numpy(float)
    at_tau1 = np.isfinite(outer)
    return pd.DataFrame(
        {
            "t [s]": g["t"].to_numpy(float),
            "tau1 instant": at_tau1,
            "outer [ms]": 1e3 * outer,
            "inner [ms]": 1e3 * inner,
            "step [ms]": 1e3 * (np.where(at_tau1, outer, 0.0) + inner),
        }
    )


def computation_time_figure(ts: pd.DataFrame, vehicle: str = "V1", tau2: float = 0.05) -> Figure:
    """Fig. 14: computation time per step of one vehicle, red at tau1 instants, black at tau2.

    Log scale, so that the paper's worst step (35.6 ms, Section V.C) and the sampling time
    ``tau2`` fit beside our times.

    Parameters
    ----------
    ts
        Time series of a run.
    vehicle
        The vehicle.
    tau2
        Inner sampling period [s], drawn as a line.

    Returns
    -------
    Figure
        One axes: ``t [s]`` against ``computation time [ms]``.
    """
    plt = _pyplot()
    st = step_times(ts, vehicle)
    fig, ax = plt.subplots(figsize=(11, 4.2))
    o, i = st[st["tau1 instant"]], st[~st["tau1 instant"]]
    ax.plot(i["t [s]"], i["step [ms]"], "o", color="black", ms=2.5, mfc="none",
            label=r"$\tau_2$ instants (inner loop)")  # fmt: skip
    ax.plot(o["t [s]"], o["step [ms]"], "o", color="tab:red", ms=4, mfc="none",
            label=r"$\tau_1$ instants (outer + inner loop)")  # fmt: skip
    ax.axhline(1e3 * PAPER_MAX_STEP_S, color="tab:red", linestyle="--", linewidth=1.0,
               label=f"paper's worst step {1e3 * PAPER_MAX_STEP_S:g} ms (Sec. V.C)")  # fmt: skip
    ax.axhline(1e3 * tau2, color="0.3", linestyle="-.", linewidth=1.0,
               label=rf"$\tau_2$ = {1e3 * tau2:g} ms")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("computation time [ms]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="center right", fontsize=8)
    ax.set_title(f"Computation time of the proposed scheme for vehicle {vehicle} (cf. Fig. 14)")
    fig.tight_layout()
    return fig


def computation_time_table(ts: pd.DataFrame) -> pd.DataFrame:
    """Per vehicle: the step times of :func:`step_times` at tau1 and tau2 instants [ms].

    Parameters
    ----------
    ts
        Time series of a run.

    Returns
    -------
    DataFrame
        Index ``vehicle``; columns ``steps``, ``tau1 steps``, ``outer median [ms]``,
        ``outer max [ms]``, ``inner median [ms]``, ``inner p99 [ms]``, ``inner max [ms]``,
        ``worst step [ms]`` and ``worst step at [s]``.
    """
    rows = []
    for vid in sorted(ts["vehicle"].unique()):
        st = step_times(ts, str(vid))
        o = st.loc[st["tau1 instant"], "outer [ms]"]
        worst = int(np.argmax(st["step [ms]"].to_numpy()))
        rows.append(
            {
                "vehicle": str(vid),
                "steps": len(st),
                "tau1 steps": int(st["tau1 instant"].sum()),
                "outer median [ms]": float(o.median()),
                "outer max [ms]": float(o.max()),
                "inner median [ms]": float(st["inner [ms]"].median()),
                "inner p99 [ms]": float(np.percentile(st["inner [ms]"], 99)),
                "inner max [ms]": float(st["inner [ms]"].max()),
                "worst step [ms]": float(st["step [ms]"].iloc[worst]),
                "worst step at [s]": float(st["t [s]"].iloc[worst]),
            }
        )
    return pd.DataFrame(rows).set_index("vehicle")


def dmpc_benchmark_table(result: Mapping[str, Any]) -> pd.DataFrame:
    """The outer-loop benchmark (:func:`platoon_cosim.bench.dmpc_benchmark`) as a table.

    Parameters
    ----------
    result
        Output of ``dmpc_benchmark``.

    Returns
    -------
    DataFrame
        Index ``backend``; columns ``median [us]``, ``p99 [us]``, ``max [us]`` per solve,
        ``speed-up (median) [-]`` against the baseline (``qpsolvers:quadprog``, the solver the
        paper used in MATLAB), ``max |du0 - du0_baseline| [-]``, ``softened``, ``default``.
    """
    rows = []
    for name, r in result.items():
        if not (isinstance(r, Mapping) and "median_s" in r):
            continue
        rows.append(
            {
                "backend": name,
                "median [us]": 1e6 * r["median_s"],
                "p99 [us]": 1e6 * r["p99_s"],
                "max [us]": 1e6 * r["max_s"],
                "speed-up (median) [-]": r["speedup"],
                "max |u0 - u0_baseline| [-]": r["max_diff"],
                "softened": r["softened"],
                "default": name == result.get("default"),
            }
        )
    return pd.DataFrame(rows).set_index("backend")


def nmpc_benchmark_table(result: Mapping[str, Any]) -> pd.DataFrame:
    """The inner-loop benchmark (:func:`platoon_cosim.bench.nmpc_benchmark`) as a table.

    Parameters
    ----------
    result
        Output of ``nmpc_benchmark`` (its ``default_truck`` case included when present).

    Returns
    -------
    DataFrame
        Index ``(truck, solver)``; columns ``iterations (mean)``, ``median [ms]``, ``p99 [ms]``,
        ``max [ms]``, ``speed-up (median) [-]`` against IPOPT, ``cost gap [%]`` (closed-loop
        tracking cost against IPOPT's) and ``fast path`` (the solver the co-simulation runs).
    """
    cases: list[tuple[str, Mapping[str, Any], str]] = [
        ("paper (Table II)", result, str(result.get("fast")))
    ]
    truck = result.get("default_truck")
    if isinstance(truck, Mapping):
        cases.append(("default 18 t", truck["solvers"], str(truck.get("fast"))))
    rows = []
    for case, entries, fast in cases:
        for name, r in entries.items():
            if not (isinstance(r, Mapping) and "median_s" in r):
                continue
            rows.append(
                {
                    "truck": case,
                    "solver": name,
                    "iterations (mean)": r.get("iterations_mean"),
                    "median [ms]": 1e3 * r["median_s"],
                    "p99 [ms]": 1e3 * r["p99_s"],
                    "max [ms]": 1e3 * r["max_s"],
                    "speed-up (median) [-]": r["speedup"],
                    "cost gap [%]": 100.0 * r["cost_gap"],
                    "fast path": name == fast,
                }
            )
    return pd.DataFrame(rows).set_index(["truck", "solver"])


def computation_claims(
    ts: pd.DataFrame,
    dmpc: Mapping[str, Any],
    nmpc: Mapping[str, Any],
    vehicle: str = "V1",
    tau2: float = 0.05,
) -> pd.DataFrame:
    """Paper vs measured for Section V.C (Fig. 14).

    Parameters
    ----------
    ts
        Time series of a run.
    dmpc, nmpc
        Outputs of the two benchmarks of :mod:`platoon_cosim.bench`.
    vehicle
        The vehicle of Fig. 14.
    tau2
        Inner sampling period [s].

    Returns
    -------
    DataFrame
        Columns ``quantity``, ``source``, ``paper``, ``measured``, ``ratio`` (paper / measured,
        where both are times) and ``agrees`` (for the claim "shorter than the sampling time").
    """
    st = step_times(ts, vehicle)
    worst = float(st["step [ms]"].max())
    outer_max = float(st.loc[st["tau1 instant"], "outer [ms]"].max())
    inner_max = float(st["inner [ms]"].max())
    d_def = dmpc[str(dmpc["default"])]
    base = dmpc[str(dmpc["baseline"])]
    fast = nmpc[str(nmpc["fast"])]
    ms = 1e3 * PAPER_MAX_STEP_S
    rows = [
        {"quantity": f"worst step of {vehicle} (outer + inner) [ms]", "source": "Sec. V.C, Fig. 14",
         "paper": ms, "measured": worst, "ratio": ms / worst, "agrees": worst < 1e3 * tau2},
        {"quantity": "worst outer-loop solve in the run [ms]", "source": "Fig. 14 (red)",
         "paper": math.nan, "measured": outer_max, "ratio": math.nan, "agrees": None},
        {"quantity": "worst inner-loop solve in the run [ms]", "source": "Fig. 14 (black)",
         "paper": math.nan, "measured": inner_max, "ratio": math.nan, "agrees": None},
        {"quantity": f"outer QP p99, {dmpc['default']} [ms] (paper: quadprog)",
         "source": "Sec. V.C", "paper": math.nan, "measured": 1e3 * d_def["p99_s"],
         "ratio": math.nan, "agrees": None},
        {"quantity": f"outer QP p99, {dmpc['baseline']} [ms]", "source": "Sec. V.C",
         "paper": math.nan, "measured": 1e3 * base["p99_s"], "ratio": math.nan, "agrees": None},
        {"quantity": f"inner NMPC p99, {nmpc['fast']} [ms] (paper: look-up-table Newton)",
         "source": "Sec. V.C", "paper": math.nan, "measured": 1e3 * fast["p99_s"],
         "ratio": math.nan, "agrees": None},
    ]  # fmt: skip
    truck = nmpc.get("default_truck")
    if isinstance(truck, Mapping):
        tf = truck["solvers"][str(truck["fast"])]
        rows.append({"quantity": f"inner NMPC p99, {truck['fast']}, default 18 t truck [ms]",
                     "source": "Sec. V.C", "paper": math.nan, "measured": 1e3 * tf["p99_s"],
                     "ratio": math.nan, "agrees": None})  # fmt: skip
    return pd.DataFrame(rows)
