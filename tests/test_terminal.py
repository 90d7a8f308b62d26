"""Tests of the offline terminal ingredients: (34) from Problem 2, A1-A4 for Omega, the cache.

A1-A4 are checked with scipy's own LPs, independently of ``controllers.terminal``'s helpers.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

import controllers.terminal as terminal_module
from controllers.kinematics import A_matrix, B_matrix, OuterLoopParams
from controllers.terminal import (
    TerminalIngredients,
    cache_dir,
    cache_key,
    decrease_matrix,
    terminal_ingredients,
)

V_RANGE = (10.0, 35.0)  # as in conftest.py
TOL = 1e-7  # LP tolerance of the set checks (HiGHS' own tolerance is ~1e-9)
SPEEDS = np.linspace(*V_RANGE, 50)


def _lp_max(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> float:
    """``max c^T x`` over ``{x : A x <= b}``, which must be bounded."""
    res = linprog(-c, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    assert res.status == 0, res.message
    return float(-res.fun)


def _range(c: np.ndarray, T: TerminalIngredients) -> tuple[float, float]:
    """``(min, max)`` of ``c^T x`` over Omega."""
    A, b = T.omega.A, T.omega.b
    return -_lp_max(-c, A, b), _lp_max(c, A, b)


# --- (34) ----------------------------------------------------------------------------------


@pytest.mark.parametrize("v", SPEEDS, ids=[f"v={v:.2f}" for v in SPEEDS])
def test_34_holds_on_the_speed_range(
    v: float, params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    A, B = A_matrix(v, params.tau1), B_matrix(params.tau1)
    Q, R = np.diag(params.Q), np.diag(params.R)
    M = decrease_matrix(terminal.P, terminal.K, Q, R, A, B)
    np.testing.assert_allclose(M, M.T, atol=1e-9)
    assert np.linalg.eigvalsh(0.5 * (M + M.T)).max() <= 1e-9
    assert np.abs(np.linalg.eigvals(A + B @ terminal.K)).max() < 1.0  # Schur stable


@pytest.mark.parametrize("v", [V_RANGE[0], 20.0, V_RANGE[1]])
def test_34_holds_for_controller_b(
    v: float, params: OuterLoopParams, terminal_b: TerminalIngredients
) -> None:
    A, B = A_matrix(v, params.tau1), B_matrix(params.tau1)
    M = decrease_matrix(terminal_b.P, terminal_b.K, np.diag(params.Q), np.diag(params.R), A, B)
    assert np.linalg.eigvalsh(0.5 * (M + M.T)).max() <= 1e-9


def test_P_is_positive_definite(terminal: TerminalIngredients) -> None:
    np.testing.assert_allclose(terminal.P, terminal.P.T, atol=1e-12)
    assert np.linalg.eigvalsh(terminal.P).min() > 0


# --- A1-A4 ------------------------------------------------------------------------------------


def _check_a1_a2_a4(params: OuterLoopParams, T: TerminalIngredients) -> None:
    A, b = T.omega.A, T.omega.b
    # 0 in the interior of Omega.
    assert np.all(b > 0)
    # (A1) Omega inside X (the intersection over the centrelines).
    x_min, x_max = params.state_bounds(None)
    for i in range(3):
        lo, hi = _range(np.eye(3)[i], T)
        assert hi <= x_max[i] + TOL
        assert lo >= x_min[i] - TOL
    # (A2) K x in U over Omega.
    u_min, u_max = params.input_bounds()
    for j in range(3):
        lo, hi = _range(T.K[j], T)
        assert hi <= u_max[j] + TOL
        assert lo >= u_min[j] - TOL
    # (A4) invariance under A(v) + B K for both vertices (enough: affine in v) and some speeds
    # between them.
    B = B_matrix(params.tau1)
    for v in (*T.v_range, 17.3, 28.0):
        Acl = A_matrix(v, params.tau1) + B @ T.K
        for r in range(len(b)):
            assert _lp_max(Acl.T @ A[r], A, b) <= b[r] + TOL, (v, r)


def test_omega_satisfies_a1_a2_a4(params: OuterLoopParams, terminal: TerminalIngredients) -> None:
    _check_a1_a2_a4(params, terminal)
    assert terminal.increments


def test_omega_satisfies_a3(params: OuterLoopParams, terminal: TerminalIngredients) -> None:
    """Width of Omega along each K_j within the symmetric increment bound: K(x1 - x2) in ΔU."""
    du_min, du_max = params.increment_bounds()
    for j in range(3):
        lo, hi = _range(terminal.K[j], terminal)
        assert hi - lo <= min(du_max[j], -du_min[j]) + TOL


def test_controller_b_omega_satisfies_a1_a2_a4(
    params: OuterLoopParams, terminal_b: TerminalIngredients
) -> None:
    _check_a1_a2_a4(params, terminal_b)
    assert not terminal_b.increments


def test_controller_b_omega_is_larger(
    terminal: TerminalIngredients, terminal_b: TerminalIngredients
) -> None:
    """Without A3 the terminal set cannot be smaller (here P, K are the same LMI solution)."""
    np.testing.assert_allclose(terminal.K, terminal_b.K)
    for r in range(len(terminal.omega.b)):
        assert terminal_b.omega.support(terminal.omega.A[r]) >= terminal.omega.b[r] - TOL


def test_polytope_helpers(terminal: TerminalIngredients) -> None:
    assert terminal.omega.contains(np.zeros(3))
    assert not terminal.omega.contains(np.array([100.0, 0.0, 0.0]))
    assert terminal.omega.support(np.array([1.0, 0.0, 0.0])) == pytest.approx(
        _lp_max(np.array([1.0, 0.0, 0.0]), terminal.omega.A, terminal.omega.b)
    )


# --- The disk cache ------------------------------------------------------------------------


@pytest.fixture
def fresh_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    return tmp_path / "terminal"


def _assert_same(a: TerminalIngredients, b: TerminalIngredients) -> None:
    np.testing.assert_array_equal(a.P, b.P)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.omega.A, b.omega.A)
    np.testing.assert_array_equal(a.omega.b, b.omega.b)
    assert (a.v_range, a.increments, a.iterations) == (b.v_range, b.increments, b.iterations)


def test_cache_dir_follows_the_environment(fresh_cache: Path) -> None:
    assert cache_dir() == fresh_cache


def test_cache_hit_does_not_recompute(
    fresh_cache: Path, params: OuterLoopParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = terminal_ingredients(params, V_RANGE)
    files = list(fresh_cache.glob("*.json"))
    assert [f.stem for f in files] == [cache_key(params, V_RANGE, True)]

    def boom(*args: object, **kwargs: object) -> TerminalIngredients:
        raise AssertionError("recomputed although cached")

    monkeypatch.setattr(terminal_module, "compute_terminal", boom)
    second = terminal_ingredients(params, V_RANGE)
    _assert_same(first, second)
    # Another h reads the same entry: the terminal ingredients do not depend on it.
    _assert_same(first, terminal_ingredients(dataclasses.replace(params, h=5), V_RANGE))


def test_corrupt_cache_entry_is_recomputed(
    fresh_cache: Path, params: OuterLoopParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = terminal_ingredients(params, V_RANGE)
    path = fresh_cache / f"{cache_key(params, V_RANGE, True)}.json"
    calls = []
    original = terminal_module.compute_terminal

    def counting(*args: object, **kwargs: object) -> TerminalIngredients:
        calls.append(1)
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(terminal_module, "compute_terminal", counting)
    for garbage in ("{not json", json.dumps({"P": [[1.0]]}), ""):
        path.write_text(garbage)
        again = terminal_ingredients(params, V_RANGE)
        np.testing.assert_allclose(again.P, first.P, rtol=1e-9)
        np.testing.assert_allclose(again.K, first.K, rtol=1e-9, atol=1e-12)
        # ... and the entry was rewritten as valid JSON.
        TerminalIngredients.from_json(json.loads(path.read_text()))
    assert len(calls) == 3


def test_cache_key_depends_on_what_the_ingredients_depend_on(params: OuterLoopParams) -> None:
    key = cache_key(params, V_RANGE, True)
    assert cache_key(dataclasses.replace(params, Q=(1.0, 15.0, 21.0)), V_RANGE, True) != key
    assert cache_key(dataclasses.replace(params, R=(2.0, 2.0, 4.0)), V_RANGE, True) != key
    assert cache_key(dataclasses.replace(params, du_max=(4.0, 1.0, 0.5)), V_RANGE, True) != key
    assert cache_key(params, (10.0, 30.0), True) != key
    assert cache_key(params, V_RANGE, False) != key
    # The horizon, switching tolerances and slack weights do not enter P, K, Omega.
    assert cache_key(dataclasses.replace(params, h=20), V_RANGE, True) == key
    assert cache_key(dataclasses.replace(params, e_x_s=0.4), V_RANGE, True) == key
    assert cache_key(dataclasses.replace(params, slack_weight=10.0), V_RANGE, True) == key


def test_json_round_trip(terminal: TerminalIngredients) -> None:
    _assert_same(
        terminal, TerminalIngredients.from_json(json.loads(json.dumps(terminal.to_json())))
    )


# --- The paper's printed P, K (Section V) ----------------------------------------------------

PAPER_P = np.array(
    [[16.847, -3.045, -25.530], [-3.045, 67.143, 192.074], [-25.530, 192.074, 1818.035]]
)
PAPER_K = np.array([[-2.089, 1.343, 15.790], [0.158, 1.827, 2.529], [-0.009, -0.756, -9.302]])


def test_papers_printed_terminal_matrices_violate_34(params: OuterLoopParams) -> None:
    """Why the printed P_i, K_i are not used (DESIGN.md §6): the closed loop is unstable."""
    A, B = A_matrix(10.0, params.tau1), B_matrix(params.tau1)
    rho = np.abs(np.linalg.eigvals(A + B @ PAPER_K)).max()
    assert 3.0 < rho < 3.4  # "about 3.2"
    M = decrease_matrix(PAPER_P, PAPER_K, np.diag(params.Q), np.diag(params.R), A, B)
    assert np.linalg.eigvalsh(0.5 * (M + M.T)).max() > 1.0  # far from <= 0
