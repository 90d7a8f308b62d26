"""Tests of platoon_cosim.paper_outer: the figures and tables of notebooks 01, 02 and 06."""

from __future__ import annotations

import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from controllers.terminal import compute_gamma_h
from platoon_cosim import paper_outer as po
from platoon_cosim.config import ControllerConfig
from platoon_cosim.reproduce import CASES

UNIT = re.compile(r"\[[^\]]+\]")


def _assert_labelled(fig) -> None:
    assert fig.axes
    for ax in fig.axes:
        assert UNIT.search(ax.get_xlabel()), ax.get_xlabel()
        assert UNIT.search(ax.get_ylabel()), ax.get_ylabel()
        legend = ax.get_legend()
        assert legend is not None and legend.get_texts()
    plt.close(fig)


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return ControllerConfig()


@pytest.fixture(scope="module")
def section_va(config):
    return po.run_section_va(config)


# --- Section V.A ------------------------------------------------------------------------------


def test_panel_bounds_are_those_of_table_iii(config):
    b = po.panel_bounds(config)
    assert b["e_x"] == (-5.0, 20.1)  # Table III, e_x^min read as -5 m (DESIGN.md §6)
    assert b["e_y"] == (-2.0, 2.0)
    assert b["e_psi"] == (-0.5, 0.5)
    assert b["v_x_r"] == (10.0, 35.0)
    assert b["v_y_r"] == (-2.0, 2.0)
    assert b["gamma_r"] == (-0.5, 0.5)
    assert b["dv_x_r"] == (-5.0, 2.5)  # Delta v_x^r = -Delta u_1, Delta u_1 in [-2.5, 5]
    assert b["dv_y_r"] == (-1.0, 1.0)
    assert b["dgamma_r"] == (-0.5, 0.5)


def test_reference_profiles_follow_33(section_va):
    df, _ = section_va[1]
    prof = po.reference_profiles(df, CASES[1])
    g = prof[prof["controller"] == "dmpc"]
    u = df[df["controller"] == "dmpc"][["u1", "u2", "u3"]].to_numpy()
    np.testing.assert_allclose(g["v_x_r"], 15.0 - u[:, 0])
    np.testing.assert_allclose(g["gamma_r"], -u[:, 2])
    # the first increment is against the paper's u_1(0) = [3, -0.2, 0.01]
    assert g["dv_x_r"].iloc[0] == pytest.approx((15.0 - u[0, 0]) - (15.0 - 3.0))
    assert g["dv_y_r"].iloc[0] == pytest.approx(u[0, 1] + 0.2)


@pytest.mark.parametrize("case", [1, 2])
def test_outer_loop_figure_has_nine_labelled_panels(section_va, config, case):
    fig = po.outer_loop_figure(section_va[case][0], CASES[case], config)
    assert len(fig.axes) == 9
    # Controller A is left out of the yaw-rate panels (f, i) as in the paper (Remark 11)
    labels_f = [t.get_text() for t in fig.axes[5].get_legend().get_texts()]
    assert not any("Controller A" in s for s in labels_f)
    assert any("Controller A" in t.get_text() for t in fig.axes[0].get_legend().get_texts())
    _assert_labelled(fig)


def test_violation_table_counts(section_va, config):
    vt = po.violation_table(section_va[2][0], CASES[2], config).set_index(
        ["controller", "quantity"]
    )
    # Case 2 starts at e_x = 35 m > 20.1 m: the proposed DMPC cannot be inside at k = 1, 2
    assert vt.loc[("dmpc", "e_x"), "steps outside"] >= 1
    # ... but it keeps every increment bound, which Controllers A and B break on v_x
    for q in ("dv_x_r", "dv_y_r", "dgamma_r"):
        assert vt.loc[("dmpc", q), "steps outside"] == 0
        assert vt.loc[("dmpc", q), "max excess"] <= po.TOL
    assert vt.loc[("pid", "dv_x_r"), "steps outside"] > 0
    assert vt.loc[("dmpc-no-increment", "dv_x_r"), "max excess"] > 1.0  # m/s beyond the bound


def test_violation_summary_and_claims(section_va, config):
    vs = po.violation_summary(section_va, config)
    assert vs.loc[(1, "Proposed DMPC"), "increments"] == 0
    assert vs.loc[(2, "Proposed DMPC"), "increments"] == 0
    assert vs.loc[(1, "Controller B"), "increments"] > 0
    assert vs.loc[(2, "Proposed DMPC"), "softened"] > 0
    claims = po.section_va_claims(section_va, config)
    assert set(claims.columns) == {"claim", "source", "paper", "measured", "agrees"}
    row = claims[claims["claim"].str.contains("proposed DMPC keeps every increment")]
    assert len(row) == 2 and row["agrees"].all()
    feasible = claims[claims["claim"].str.contains("feasible")]
    assert not feasible["agrees"].iloc[0]  # Case 2 as printed is infeasible (DESIGN.md §6)


# --- Terminal ingredients ---------------------------------------------------------------------


def test_check_34_refutes_the_printed_matrices(params):
    t = po.check_34(po.PAPER_P, po.PAPER_K, params, [10.0, 35.0])
    assert not t["(34) holds"].any()
    assert t["rho(A+BK) [-]"].iloc[0] == pytest.approx(3.19, abs=0.05)  # "about 3.2"
    assert (t["max eig (34) [-]"] > 1e3).all()


def test_check_34_accepts_ours(params, terminal):
    t = po.check_34(terminal.P, terminal.K, params, np.linspace(10.0, 35.0, 6))
    assert t["(34) holds"].all()
    assert (t["rho(A+BK) [-]"] < 1.0).all()


def test_check_terminal_conditions(params, terminal, terminal_b):
    t = po.check_terminal_conditions(terminal, params)
    assert list(t["condition"]) == ["A1"] * 3 + ["A2"] * 3 + ["A3"] * 3 + ["A4"]
    assert t["holds"].all() and t["imposed"].all()
    tb = po.check_terminal_conditions(terminal_b, params)
    a3 = tb[tb["condition"] == "A3"]
    assert not a3["imposed"].any() and not a3["holds"].all()  # B's set is wider than (27)
    assert tb[tb["condition"] != "A3"]["holds"].all()


def test_check_terminal_conditions_detects_a_violation(params, terminal):
    from controllers.terminal import Polytope, TerminalIngredients

    big = TerminalIngredients(P=terminal.P, K=terminal.K,
                              omega=Polytope(terminal.omega.A, 100.0 * terminal.omega.b),
                              v_range=terminal.v_range, increments=True, iterations=1)  # fmt: skip
    t = po.check_terminal_conditions(big, params)
    assert not t.set_index("quantity").loc["e_x", "holds"]


def test_omega_slice_and_projection():
    from controllers.terminal import Polytope

    cube = Polytope(np.vstack([np.eye(3), -np.eye(3)]), np.array([1.0, 2.0, 3.0, 1.0, 2.0, 3.0]))
    sl = po.omega_slice(cube, (0, 2))
    assert sl.shape == (4, 2)
    np.testing.assert_allclose(np.abs(sl), np.tile([1.0, 3.0], (4, 1)))
    assert po.omega_slice(cube, (0, 1), fixed=5.0).shape == (0, 2)  # outside
    # the octahedron |x| + |y| + |z| <= 1: its slice at z = 0.5 is a diamond of radius 0.5,
    # its projection one of radius 1
    signs = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], float)
    octa = Polytope(signs, np.ones(8))
    sl = po.omega_slice(octa, (0, 1), fixed=0.5)
    assert np.abs(sl).sum(axis=1).max() == pytest.approx(0.5)
    pr = po.omega_projection(octa, (0, 1), directions=64)
    assert len(pr) == 4 and np.abs(pr).sum(axis=1).max() == pytest.approx(1.0)


def test_omega_figure(params, terminal, terminal_b):
    fig = po.omega_figure(terminal, params, terminal_b)
    assert len(fig.axes) == 3
    assert "[m]" in fig.axes[0].get_xlabel() and "[rad]" in fig.axes[1].get_ylabel()
    _assert_labelled(fig)


def test_matrix_comparison():
    t = po.matrix_comparison(2.0 * po.PAPER_K, po.PAPER_K, "K")
    assert len(t) == 9 and t["entry"].iloc[1] == "K[1,2]"
    np.testing.assert_allclose(t["ratio"], 2.0)


def test_check_gamma_h():
    cfg = ControllerConfig()
    inner, veh = cfg.inner_loop, cfg.vehicle
    rng = (veh.gamma_min, veh.gamma_max)
    G = compute_gamma_h(np.diag(po.TABLE_III_GAMMA_X), np.diag(inner.Gamma_u), inner.tau2, rng)
    assert po.check_gamma_h(G, po.TABLE_III_GAMMA_X, inner.Gamma_u, inner.tau2, rng)["holds"].all()
    # a penalty below the stage weight cannot be one: G >= Gamma_x is necessary here
    small = po.check_gamma_h(0.5 * np.diag(po.TABLE_III_GAMMA_X), po.TABLE_III_GAMMA_X,
                             inner.Gamma_u, inner.tau2, rng)  # fmt: skip
    assert not small["holds"].any()
    assert (small["max eig, best gain [-]"] > 0).all()


def test_terminal_claims(params, terminal):
    cfg = ControllerConfig()
    inner, veh = cfg.inner_loop, cfg.vehicle
    rng = (veh.gamma_min, veh.gamma_max)
    G = compute_gamma_h(np.diag(po.TABLE_III_GAMMA_X), np.diag(inner.Gamma_u), inner.tau2, rng)
    t = po.terminal_claims(terminal, params, G, inner.tau2, rng, inner.Gamma_u)
    by = t.set_index("claim")["agrees"]
    assert not by["printed P_i, K_i satisfy (34)"]
    assert not by["printed K_i stabilises A_i(v) + B_i K_i"]
    assert by["Problem 2 gives P_i, K_i satisfying (34) on [v_min, v_max]"]
    assert by["Omega satisfies A1-A4"]


# --- Computation time -------------------------------------------------------------------------


def _timeseries() -> pd.DataFrame:
    """Two vehicles, 20 inner steps, the outer loop every 10th: known times [s]."""
    rows = []
    for k in range(20):
        for vid, base in (("V1", 1e-4), ("V3", 2e-4)):
            rows.append({"t": 0.05 * k, "vehicle": vid,
                         "outer_solve_s": 5e-4 if k % 10 == 0 else np.nan,
                         "inner_solve_s": base * (3.0 if k == 7 else 1.0)})  # fmt: skip
    return pd.DataFrame(rows)


def test_step_times():
    st = po.step_times(_timeseries(), "V1")
    assert st["tau1 instant"].sum() == 2
    assert st.loc[0, "step [ms]"] == pytest.approx(0.6)  # 0.5 outer + 0.1 inner
    assert st.loc[7, "step [ms]"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="V9"):
        po.step_times(_timeseries(), "V9")


def test_computation_time_table():
    t = po.computation_time_table(_timeseries())
    assert list(t.index) == ["V1", "V3"]
    assert t.loc["V1", "worst step [ms]"] == pytest.approx(0.6)
    assert t.loc["V3", "worst step [ms]"] == pytest.approx(0.7)
    assert t.loc["V3", "inner max [ms]"] == pytest.approx(0.6)
    assert t.loc["V1", "tau1 steps"] == 2


def test_computation_time_figure():
    fig = po.computation_time_figure(_timeseries())
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("35.6 ms" in s for s in texts)
    red = [ln for ln in fig.axes[0].lines if ln.get_color() == "tab:red" and ln.get_marker() == "o"]
    assert len(red) == 1 and len(red[0].get_xdata()) == 2  # one red circle per tau1 instant
    _assert_labelled(fig)


def _bench_results():
    dmpc = {
        "daqp": {"median_s": 5e-5, "p99_s": 1e-4, "max_s": 2e-4, "speedup": 2.0,
                 "max_diff": 1e-13, "softened": 2},
        "qpsolvers:quadprog": {"median_s": 1e-4, "p99_s": 3e-4, "max_s": 4e-4, "speedup": 1.0,
                               "max_diff": 0.0, "softened": 2},
        "baseline": "qpsolvers:quadprog", "default": "daqp", "quick": True,
    }  # fmt: skip
    entry = {"median_s": 2e-5, "p99_s": 6e-5, "max_s": 3e-4, "speedup": 150.0,
             "cost_gap": 1e-6, "iterations_mean": 1.0}  # fmt: skip
    ipopt = {**entry, "median_s": 3e-3, "p99_s": 4e-3, "max_s": 7e-3, "speedup": 1.0,
             "cost_gap": 0.0}  # fmt: skip
    nmpc = {"gauss-newton": entry, "ipopt": ipopt, "fast": "gauss-newton", "baseline": "ipopt",
            "default_truck": {"solvers": {"gauss-newton": {**entry, "p99_s": 1.6e-4},
                                          "ipopt": ipopt}, "fast": "gauss-newton"}}  # fmt: skip
    return dmpc, nmpc


def test_benchmark_tables():
    dmpc, nmpc = _bench_results()
    d = po.dmpc_benchmark_table(dmpc)
    assert list(d.index) == ["daqp", "qpsolvers:quadprog"]
    assert d.loc["daqp", "median [us]"] == pytest.approx(50.0) and d.loc["daqp", "default"]
    n = po.nmpc_benchmark_table(nmpc)
    assert len(n) == 4
    assert n.loc[("default 18 t", "gauss-newton"), "p99 [ms]"] == pytest.approx(0.16)
    assert n.loc[("paper (Table II)", "ipopt"), "median [ms]"] == pytest.approx(3.0)
    assert n.loc[("paper (Table II)", "gauss-newton"), "fast path"]


def test_computation_claims():
    dmpc, nmpc = _bench_results()
    c = po.computation_claims(_timeseries(), dmpc, nmpc)
    worst = c.iloc[0]
    assert worst["paper"] == pytest.approx(35.6)
    assert worst["measured"] == pytest.approx(0.6)
    assert worst["ratio"] == pytest.approx(35.6 / 0.6)
    assert worst["agrees"]
    assert c["measured"].iloc[-1] == pytest.approx(0.16)  # the default truck's p99
