"""Every QP backend against a reference solution (cvxpy + Clarabel at tight tolerances)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from controllers.errors import ParameterError
from controllers.qp import INF, backend_names, make_backend

#: qpsolvers solvers not held to 1e-6: ``QpsolversBackend`` passes no tolerance, so each runs
#: at its own default. OSQP and SCS (ADMM) ended 2.6e-5 and 2.4e-6 away from the solution here
#: (DESIGN.md §7 saw OSQP wrong by up to 3.8 in u on Problem 4); ProxQP through qpsolvers uses
#: proxsuite's default eps_abs = 1e-3 and ended 2.5e-2 away (the native ``proxsuite`` backend sets
#: 1e-9 and is tested). None of them is fit for the outer loop at these defaults.
INACCURATE = {"qpsolvers:osqp", "qpsolvers:scs", "qpsolvers:proxqp"}
ACCURATE = [name for name in backend_names() if name not in INACCURATE]

pytestmark = [
    # qpsolvers converts dense matrices for sparse solvers and says so; the infeasible problem
    # makes some solvers warn about their status; OSQP announces an API change.
    pytest.mark.filterwarnings("ignore::UserWarning"),
    pytest.mark.filterwarnings("ignore::PendingDeprecationWarning"),
]

N, M = 6, 4


def _random_qp(seed: int) -> tuple[np.ndarray, ...]:
    """A strictly convex QP with box and two-sided rows, some entries ±INF."""
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(N, N))
    H = F @ F.T + 0.5 * np.eye(N)
    g = 3.0 * rng.normal(size=N)
    C = rng.normal(size=(M, N))
    lower = np.concatenate([[-0.3, -INF, -1.0, -0.5, -INF, -2.0], [-1.0, -INF, -0.5, -3.0]])
    upper = np.concatenate([[0.4, 1.0, INF, 0.5, INF, 2.0], [0.2, 0.3, INF, 3.0]])
    return H, g, C, lower, upper


def _reference(H: np.ndarray, g: np.ndarray, C: np.ndarray, lower: np.ndarray, upper: np.ndarray):
    z = cp.Variable(N)
    rows = np.vstack([np.eye(N), C])
    cons = [rows[i] @ z >= lower[i] for i in range(N + M) if lower[i] > -INF]
    cons += [rows[i] @ z <= upper[i] for i in range(N + M) if upper[i] < INF]
    problem = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, H) + g @ z), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert problem.status == cp.OPTIMAL
    return np.asarray(z.value), rows


def test_backend_names_include_the_native_ones() -> None:
    names = backend_names()
    assert names[:4] == ["daqp", "daqp-warm", "daqp-model", "proxsuite"]
    assert "qpsolvers:quadprog" in names


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", ACCURATE)
def test_backend_matches_reference(name: str, seed: int) -> None:
    H, g, C, lower, upper = _random_qp(seed)
    z_ref, rows = _reference(H, g, C, lower, upper)
    # The test problem must exercise the constraints: some bound is active at the solution.
    act = rows @ z_ref
    assert np.any(np.isclose(act, lower, atol=1e-7) | np.isclose(act, upper, atol=1e-7))
    backend = make_backend(name, N, M)
    assert backend.name == name
    for _ in range(2):  # the second solve goes through the warm-start path where there is one
        sol = backend.solve(H, g, C, lower, upper)
        assert sol.ok, sol.status
        np.testing.assert_allclose(sol.z, z_ref, atol=1e-6)
    backend.reset()
    sol = backend.solve(H, g, C, lower, upper)
    np.testing.assert_allclose(sol.z, z_ref, atol=1e-6)


@pytest.mark.parametrize("name", backend_names())
def test_infeasible_qp_reports_not_ok(name: str) -> None:
    H, g, C, lower, upper = _random_qp(0)
    C = C.copy()
    C[0] = 0.0
    C[0, 0] = 1.0  # row 0 is z0 itself: asked in [1, 2] while the box says z0 <= 0.4
    lower, upper = lower.copy(), upper.copy()
    lower[N], upper[N] = 1.0, 2.0
    backend = make_backend(name, N, M)
    sol = backend.solve(H, g, C, lower, upper)
    assert not sol.ok
    assert isinstance(sol.status, str)
    # ... and the backend still works afterwards.
    H, g, C, lower, upper = _random_qp(1)
    z_ref, _ = _reference(H, g, C, lower, upper)
    sol = backend.solve(H, g, C, lower, upper)
    assert sol.ok
    if name not in INACCURATE:
        np.testing.assert_allclose(sol.z, z_ref, atol=1e-6)


def test_unknown_backend_is_refused() -> None:
    with pytest.raises(ParameterError, match=r"^backend") as info:
        make_backend("nope", N, M)
    assert info.value.field == "backend"
    with pytest.raises(ParameterError, match=r"^backend"):
        make_backend("qpsolvers:nope", N, M)


def _lower_bound_qp() -> tuple[np.ndarray, ...]:
    """min 1/2 |z|^2 + z1 + z2 with z >= -0.5: both lower bounds active, no rows."""
    return np.eye(2), np.array([1.0, 1.0]), np.zeros((0, 2)), np.full(2, -0.5), np.full(2, INF)


def test_daqp_warm_solves_lower_bound_active_problems() -> None:
    backend = make_backend("daqp-warm", 2, 0)
    for _ in range(3):
        sol = backend.solve(*_lower_bound_qp())
        assert sol.ok
        np.testing.assert_allclose(sol.z, [-0.5, -0.5], atol=1e-12)


def test_daqp_warm_start_from_the_same_problem_needs_fewer_iterations() -> None:
    """Warm-started from its own optimal active set, DAQP must not need more iterations than cold.

    A deterministic iteration count, not a timing: with the right flags DAQP stops after one.
    """
    backend = make_backend("daqp-warm", 2, 0)
    cold = backend.solve(*_lower_bound_qp())
    warm = backend.solve(*_lower_bound_qp())
    assert warm.ok
    assert warm.iterations < cold.iterations
