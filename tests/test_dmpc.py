"""Tests of the outer-loop DMPC (Problem 1 as the condensed QP Problem 4).

Known answers: Problem 1 written directly in cvxpy (states as variables, no condensing) and solved
by Clarabel; properties: hard input and increment constraints always hold, recursive feasibility
and a non-increasing cost along the closed loop (Theorem 1); the infeasible Case 2 of Section V.A
is softened, never crashes, and converges.
"""

from __future__ import annotations

from collections.abc import Iterator

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controllers.dmpc import (
    Dmpc,
    OuterResult,
    OuterStatus,
    interpolate_inputs,
    simulate_lpv,
)
from controllers.errors import ParameterError
from controllers.kinematics import A_matrix, B_matrix, OuterLoopParams
from controllers.qp import QpSolution, make_backend
from controllers.terminal import TerminalIngredients

HARD_TOL = 1e-7  # hard input / increment constraints [m/s, m/s, rad/s]
V_LEADER = 15.0  # leader speed of Section V.A [m/s]
CASE_1 = (np.array([5.0, 0.8, -0.2]), np.array([3.0, -0.2, 0.01]))
CASE_2 = (np.array([35.0, -0.7, -0.02]), np.array([-10.0, -0.8, -0.02]))
BACKENDS = ["daqp", "proxsuite", "qpsolvers:quadprog"]

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # qpsolvers' conversion notices


@pytest.fixture(scope="module")
def dmpcs(params: OuterLoopParams, terminal: TerminalIngredients) -> dict[str, Dmpc]:
    """One controller per backend, shared by the tests of this module (the QP data is static)."""
    return {name: Dmpc(params, terminal, backend=name) for name in [*BACKENDS, "daqp-warm"]}


@pytest.fixture
def dmpc(dmpcs: dict[str, Dmpc]) -> Iterator[Dmpc]:
    d = dmpcs["daqp"]
    d.reset()
    yield d
    d.reset()


def _assert_hard_constraints(params: OuterLoopParams, u: np.ndarray, u_prev: np.ndarray) -> None:
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    assert np.all(u >= u_min - HARD_TOL), u
    assert np.all(u <= u_max + HARD_TOL), u
    du = np.diff(np.vstack([u_prev, u]), axis=0)  # u(0) - u(k-1), u(1) - u(0), ...
    assert np.all(du >= du_min - HARD_TOL), du
    assert np.all(du <= du_max + HARD_TOL), du


def _step(params: OuterLoopParams, x: np.ndarray, v: float, u: np.ndarray) -> np.ndarray:
    """The LPV plant (17) at the follower's current speed."""
    return A_matrix(v, params.tau1) @ x + B_matrix(params.tau1) @ u


def _closed_loop(
    d: Dmpc, x0: np.ndarray, u_prev: np.ndarray, steps: int
) -> tuple[list[OuterResult], list[np.ndarray]]:
    """Closed loop on (17) with the follower's speed v = v_leader - u1 of the last input."""
    x, u_prev = x0.copy(), u_prev.copy()
    results, states = [], [x]
    for _ in range(steps):
        v = V_LEADER - u_prev[0]
        r = d.solve(x, v, u_prev)
        _assert_hard_constraints(d.params, r.u, u_prev)
        results.append(r)
        x = _step(d.params, x, v, r.u0)
        states.append(x)
        u_prev = r.u0
    return results, states


# --- Independent check: Problem 1 directly in cvxpy ------------------------------------------


def problem1_cvxpy(
    params: OuterLoopParams,
    T: TerminalIngredients,
    x0: np.ndarray,
    v: float,
    u_prev: np.ndarray,
) -> tuple[str, np.ndarray | None, np.ndarray | None, float]:
    """Problem 1 (29)-(31) with the states as variables, default state set (centreline 0)."""
    h = params.h
    A, B = A_matrix(v, params.tau1), B_matrix(params.tau1)
    Q, R = np.diag(params.Q), np.diag(params.R)
    P = 0.5 * (T.P + T.P.T)
    x_min, x_max = params.state_bounds(0)
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    X = cp.Variable((h + 1, 3))
    U = cp.Variable((h, 3))
    cons = [X[0] == x0]  # (29a)
    cons += [X[t + 1] == A @ X[t] + B @ U[t] for t in range(h)]  # (29c)
    cons += [X[t] >= x_min for t in range(1, h + 1)]  # (29d)
    cons += [X[t] <= x_max for t in range(1, h + 1)]
    cons += [U[t] >= u_min for t in range(h)] + [U[t] <= u_max for t in range(h)]  # (29e)
    for t in range(h):  # (29f), t = 0 against u(k-1) (29b)
        du = U[t] - (u_prev if t == 0 else U[t - 1])
        cons += [du >= du_min, du <= du_max]
    terminal_increment = T.K @ X[h] - U[h - 1]  # (29g)
    cons += [terminal_increment >= du_min, terminal_increment <= du_max]
    cons += [T.omega.A @ X[h] <= T.omega.b]  # (29h)
    cost = cp.quad_form(X[h], P)  # (30), (31)
    for t in range(h):
        cost += cp.quad_form(X[t], Q) + cp.quad_form(U[t], R)
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    if problem.status != cp.OPTIMAL:
        return problem.status, None, None, np.inf
    return problem.status, np.asarray(U.value), np.asarray(X.value), float(problem.value)


@pytest.fixture(scope="module")
def reference_problems(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> list[tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray, float]]:
    """>= 20 random states for which Problem 1 is feasible, with cvxpy's solution."""
    rng = np.random.default_rng(20240611)
    u_max = np.array(params.u_max)
    out = []
    for _ in range(200):
        x0 = rng.uniform([-3.0, -1.5, -0.2], [15.0, 1.5, 0.2])
        v = float(rng.uniform(10.0, 35.0))
        u_prev = rng.uniform(-0.5, 0.5, size=3) * u_max
        status, U, X, value = problem1_cvxpy(params, terminal, x0, v, u_prev)
        if U is not None and X is not None:
            out.append((x0, v, u_prev, U, X, value))
        if len(out) == 24:
            break
    assert len(out) >= 20
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_dmpc_matches_problem1_in_cvxpy(
    backend: str,
    dmpcs: dict[str, Dmpc],
    reference_problems: list[tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray, float]],
) -> None:
    d = dmpcs[backend]
    d.reset()
    for x0, v, u_prev, U, X, value in reference_problems:
        r = d.solve(x0, v, u_prev)
        assert r.status is OuterStatus.OPTIMAL, (x0, v, u_prev, r.message)
        np.testing.assert_allclose(r.u0, U[0], atol=1e-5)
        np.testing.assert_allclose(r.u, U, atol=1e-4)
        np.testing.assert_allclose(r.x, X, atol=1e-4)
        assert r.cost == pytest.approx(value, rel=1e-6)
        np.testing.assert_array_equal(r.slack, np.zeros(4))


def test_condensed_cost_equals_the_cost_30(dmpc: Dmpc, params: OuterLoopParams) -> None:
    """``1/2 U'HU + g'U`` of Problem 4 is (30) up to a term of x0 alone, for any U and v."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        x0 = rng.normal(size=3)
        v = float(rng.uniform(10.0, 35.0))
        H, g, *_ = dmpc.qp_data(x0, v, np.zeros(3))
        zero = np.zeros((params.h, 3))
        j0 = dmpc.cost(simulate_lpv(x0, v, zero, params.tau1), zero)
        U = rng.normal(size=(params.h, 3))
        j = dmpc.cost(simulate_lpv(x0, v, U, params.tau1), U)
        z = U.ravel()
        assert 0.5 * z @ H @ z + g @ z == pytest.approx(j - j0, rel=1e-10)


def test_predicted_states_follow_17(dmpc: Dmpc, params: OuterLoopParams) -> None:
    x0, u_prev = CASE_1
    r = dmpc.solve(x0, 12.0, u_prev)
    np.testing.assert_allclose(r.x, simulate_lpv(x0, 12.0, r.u, params.tau1), atol=1e-12)
    assert r.u.shape == (params.h, 3)
    assert r.x.shape == (params.h + 1, 3)


# --- Properties ----------------------------------------------------------------------------

u_prev_strategy = st.tuples(
    st.floats(-25.0, 25.0), st.floats(-2.0, 2.0), st.floats(-0.5, 0.5)
).map(np.array)


@pytest.mark.parametrize("backend", ["daqp", "proxsuite"])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    x0=st.tuples(st.floats(-40.0, 80.0), st.floats(-10.0, 10.0), st.floats(-1.5, 1.5)).map(
        np.array
    ),
    v=st.floats(10.0, 35.0),
    u_prev=u_prev_strategy,
)
def test_hard_constraints_hold_whatever_the_status(
    backend: str,
    dmpcs: dict[str, Dmpc],
    x0: np.ndarray,
    v: float,
    u_prev: np.ndarray,
) -> None:
    d = dmpcs[backend]
    r = d.solve(x0, v, u_prev)
    _assert_hard_constraints(d.params, r.u, u_prev)
    # With u(k-1) in U the softened problem is always feasible (u = u(k-1) throughout is
    # admissible), so the fallback is never needed.
    assert r.status is not OuterStatus.FALLBACK, r.message
    if r.status is OuterStatus.OPTIMAL:
        assert np.all(r.slack <= 1e-6)
    else:
        assert r.slack.max() > 1e-6


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    x0=st.tuples(st.floats(-3.0, 8.0), st.floats(-1.5, 1.5), st.floats(-0.3, 0.3)).map(np.array),
    u_prev=st.tuples(st.floats(-5.0, 5.0), st.floats(-1.0, 1.0), st.floats(-0.3, 0.3)).map(
        np.array
    ),
)
def test_recursive_feasibility_and_decreasing_cost(
    dmpcs: dict[str, Dmpc], x0: np.ndarray, u_prev: np.ndarray
) -> None:
    """Theorem 1: from a feasible start the problem stays feasible and J* does not increase."""
    d = dmpcs["daqp"]
    first = d.solve(x0, V_LEADER - u_prev[0], u_prev)
    assume(first.status is OuterStatus.OPTIMAL)
    results, _ = _closed_loop(d, x0, u_prev, 60)
    assert all(r.status is OuterStatus.OPTIMAL for r in results)
    costs = np.array([r.cost for r in results])
    assert np.all(np.diff(costs) <= 1e-6 * np.maximum(1.0, costs[:-1]))


def test_case_1_closed_loop(dmpc: Dmpc) -> None:
    results, states = _closed_loop(dmpc, *CASE_1, steps=120)
    assert all(r.status is OuterStatus.OPTIMAL for r in results)
    costs = np.array([r.cost for r in results])
    assert np.all(np.diff(costs) <= 1e-6 * np.maximum(1.0, costs[:-1]))
    assert np.abs(states[-1]).max() < 1e-3
    assert dmpc.fallbacks == 0


@pytest.mark.parametrize("v", [10.0, 22.0, 35.0])
def test_cost_decrease_75_at_a_frozen_speed(dmpc: Dmpc, params: OuterLoopParams, v: float) -> None:
    """With v frozen (the setting of Theorem 1's proof): J*(k+1) <= J*(k) - l(x(k), u(k)).

    With the speed changing from step to step (as in the closed loop above) the shifted candidate
    is predicted with another A(v), and only the weaker "non-increasing" was observed.
    """
    Q, R = np.diag(params.Q), np.diag(params.R)
    x, u_prev = CASE_1
    r = dmpc.solve(x, v, u_prev)
    assert r.status is OuterStatus.OPTIMAL
    for _ in range(40):
        stage = x @ Q @ x + r.u0 @ R @ r.u0
        x = _step(params, x, v, r.u0)
        nxt = dmpc.solve(x, v, r.u0)
        assert nxt.status is OuterStatus.OPTIMAL
        assert nxt.cost <= r.cost - stage + 1e-6 * max(1.0, r.cost)
        r = nxt


# --- Case 2: infeasible as written, softened ----------------------------------------------


@pytest.mark.parametrize("backend", ["daqp", "proxsuite", "qpsolvers:quadprog", "daqp-warm"])
def test_case_2_is_softened_and_converges(
    backend: str, dmpcs: dict[str, Dmpc], params: OuterLoopParams
) -> None:
    d = dmpcs[backend]
    d.reset()
    fallbacks, softened = d.fallbacks, d.softened
    x0, u_prev = CASE_2
    first = d.solve(x0, 25.0, u_prev)
    assert first.status is OuterStatus.SOFTENED
    assert first.slack[0] > 0  # e_x cannot get below e_x_max = 20.1 m in one step
    # 35 + tau1 * u1 with u1 >= u_prev - 2.5 = -12.5: e_x(1) >= 28.75 m.
    assert first.slack[0] >= 28.75 - params.e_x_max - 1e-6
    _assert_hard_constraints(params, first.u, u_prev)
    assert "soft" in first.message
    d.reset()
    results, states = _closed_loop(d, x0, u_prev, steps=120)  # 60 s
    assert all(r.status is not OuterStatus.FALLBACK for r in results)
    assert results[0].status is OuterStatus.SOFTENED
    assert results[-1].status is OuterStatus.OPTIMAL
    assert np.abs(states[-1]).max() < 1e-3
    assert d.fallbacks == fallbacks
    assert d.softened > softened


# --- The fallback (69) ---------------------------------------------------------------------


def test_fallback_on_an_infeasible_hard_input_set(dmpc: Dmpc, params: OuterLoopParams) -> None:
    """u(k-1) = 40 m/s with u_max = 25 and du_min = -2.5: no admissible u(0) exists at all."""
    u_prev = np.array([40.0, 0.0, 0.0])
    before = dmpc.fallbacks
    r = dmpc.solve(np.zeros(3), 15.0, u_prev)
    assert r.status is OuterStatus.FALLBACK
    assert dmpc.fallbacks == before + 1
    assert np.all(np.isnan(r.slack))
    assert "(69)" in r.message
    # No previous solution: u(k-1) held, clipped to U and then to the increment bounds, which
    # take precedence, so u1 comes down at du_min per step until it is inside U.
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    expected, last = [], u_prev
    for _ in range(params.h):
        last = np.clip(np.clip(u_prev, u_min, u_max), last + du_min, last + du_max)
        expected.append(last)
    np.testing.assert_allclose(r.u, np.array(expected))
    np.testing.assert_allclose(r.u[:6, 0], [37.5, 35.0, 32.5, 30.0, 27.5, 25.0])
    assert np.all(np.diff(np.vstack([u_prev, r.u]), axis=0) >= du_min - HARD_TOL)
    np.testing.assert_allclose(r.x, simulate_lpv(np.zeros(3), 15.0, r.u, params.tau1))


def test_fallback_is_the_shifted_previous_sequence(
    dmpc: Dmpc, params: OuterLoopParams, terminal: TerminalIngredients, monkeypatch: pytest.MonkeyPatch
) -> None:
    """When the backend fails, (69): u(1..h-1|k-1) and K x(h|k-1), admissible as they are."""
    x0, u_prev = CASE_1
    prev = dmpc.solve(x0, 12.0, u_prev)
    assert prev.status is OuterStatus.OPTIMAL

    def failing(*args: object) -> QpSolution:
        return QpSolution(np.full(3, np.nan), False, "forced failure", 0, 0.0)

    monkeypatch.setattr(dmpc.backend, "solve", failing)
    monkeypatch.setattr(dmpc.soft_backend, "solve", failing)
    before = dmpc.fallbacks
    x1 = _step(params, x0, 12.0, prev.u0)
    r = dmpc.solve(x1, V_LEADER - prev.u0[0], prev.u0)
    assert r.status is OuterStatus.FALLBACK
    assert dmpc.fallbacks == before + 1
    expected = np.vstack([prev.u[1:], terminal.K @ prev.x[-1]])
    np.testing.assert_allclose(r.u, expected, atol=1e-9)  # admissible: no clipping needed
    _assert_hard_constraints(params, r.u, prev.u0)


# --- Warm starts ---------------------------------------------------------------------------


def test_warm_started_backends_agree_with_fresh_ones(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """30 closed-loop problems (softened first, then hard): warm == fresh to 1e-6.

    proxsuite: ``update()`` after the first ``solve()`` with WARM_START_WITH_PREVIOUS_RESULT
    (DESIGN.md §7); daqp-warm: the previous active set.
    """
    warm = {name: Dmpc(params, terminal, backend=name) for name in ("proxsuite", "daqp-warm")}
    ref = Dmpc(params, terminal, backend="daqp")
    x, u_prev = CASE_2
    statuses = set()
    for _ in range(30):
        v = V_LEADER - u_prev[0]
        r_ref = ref.solve(x, v, u_prev)
        statuses.add(r_ref.status)
        for name, d in warm.items():
            r = d.solve(x, v, u_prev)
            assert r.status is r_ref.status, name
            np.testing.assert_allclose(r.u, r_ref.u, atol=1e-6, err_msg=name)
            # The same QP solved by a brand-new backend of the same kind.
            soft = r.status is OuterStatus.SOFTENED
            data = d.qp_data(x, v, u_prev, soft=soft)
            n, m = data[0].shape[0], data[2].shape[0]
            fresh = make_backend(name, n, m, feasible=soft).solve(*data)
            assert fresh.ok
            np.testing.assert_allclose(r.u.ravel(), fresh.z[: 3 * params.h], atol=1e-6)
        x = _step(params, x, v, r_ref.u0)
        u_prev = r_ref.u0
    assert statuses == {OuterStatus.SOFTENED, OuterStatus.OPTIMAL}


def test_proxsuite_backend_repeated_updates_converge(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """The warm-start path itself: every update+solve is SOLVED, well below the iteration limit."""
    d = Dmpc(params, terminal, backend="daqp")
    x, u_prev = CASE_1
    H, g, C, lo, hi = d.qp_data(x, 12.0, u_prev)
    backend = make_backend("proxsuite", H.shape[0], C.shape[0])
    for _ in range(30):
        v = V_LEADER - u_prev[0]
        data = d.qp_data(x, v, u_prev)
        sol = backend.solve(*data)
        ref = make_backend("qpsolvers:quadprog", H.shape[0], C.shape[0]).solve(*data)
        assert sol.ok, sol.status
        assert sol.iterations < 1000
        np.testing.assert_allclose(sol.z, ref.z, atol=1e-6)
        u0 = sol.z[:3]
        x = _step(params, x, v, u0)
        u_prev = u0


# --- qp_data and the state set X(k) --------------------------------------------------------


def test_x_bounds_tighter_e_y_bound_becomes_active(dmpc: Dmpc, params: OuterLoopParams) -> None:
    x0, u_prev, v = np.array([0.0, 0.0, 0.05]), np.zeros(3), 20.0
    loose = dmpc.solve(x0, v, u_prev)
    assert loose.status is OuterStatus.OPTIMAL
    peak = loose.x[1:, 1].max()
    assert peak > 0.1
    x_min, x_max = params.state_bounds(0)
    x_max_tight = x_max.copy()
    x_max_tight[1] = 0.5 * peak
    tight = dmpc.solve(x0, v, u_prev, x_bounds=(x_min, x_max_tight))
    assert tight.status is OuterStatus.OPTIMAL
    assert tight.x[1:, 1].max() == pytest.approx(0.5 * peak, abs=1e-7)  # active
    assert tight.x[1:, 1].max() <= 0.5 * peak + 1e-8
    assert tight.cost > loose.cost
    # The default set is the first centreline's; passing it explicitly changes nothing.
    same = dmpc.solve(x0, v, u_prev, x_bounds=params.state_bounds(0))
    np.testing.assert_allclose(same.u, loose.u, atol=1e-12)
    # ... and the QP data reflect the bound on the e_y rows of x(1..h).
    _, _, _, _, hi_default = dmpc.qp_data(x0, v, u_prev)
    _, _, _, _, hi_tight = dmpc.qp_data(x0, v, u_prev, x_bounds=(x_min, x_max_tight))
    diff = hi_default - hi_tight
    changed = np.flatnonzero(np.abs(diff) > 1e-12)
    assert len(changed) == params.h
    np.testing.assert_allclose(diff[changed], x_max[1] - 0.5 * peak)


def test_x_bounds_of_a_wider_centreline_relax_the_problem(
    dmpc: Dmpc, params: OuterLoopParams
) -> None:
    """e_y = 3 m is outside X(l_1) (softened) but inside X(l_2) (optimal, hard)."""
    x0, u_prev = np.array([0.0, 3.0, 0.0]), np.zeros(3)
    assert dmpc.solve(x0, 20.0, u_prev).status is OuterStatus.SOFTENED
    r = dmpc.solve(x0, 20.0, u_prev, x_bounds=params.state_bounds(1))
    assert r.status is OuterStatus.OPTIMAL


@pytest.mark.xfail(
    strict=True,
    reason="BUG: _QpTemplate._with_state_bounds caches the tiled state bounds by id() of arrays "
    "it does not keep alive; after the arrays are freed a new pair can get the same ids and the "
    "softened template keeps stale X(k) bounds",
)
def test_softened_qp_data_always_use_the_current_state_bounds(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """Alternate X(k) between softened and hard solves; the soft QP must see the bounds given.

    Pattern: bounds A with a softened solve, k hard solves with other bounds, bounds C softened.
    With x0 = 0 the upper bounds of the e_x, e_y, e_psi rows of x(1..h) are the tiled x_max.
    """
    d = Dmpc(params, terminal)
    h, nu = params.h, 3 * params.h
    n_soft = nu + 4
    rows = slice(n_soft + nu, n_soft + 2 * nu)  # after the increment rows: state_upper
    stale = []
    e_y = 0.5
    for _ in range(3):
        for k in range(60):
            for j in range(k + 2):
                e_y = 0.5 + (7.31 * e_y) % 1.5
                x_max = np.array([params.e_x_max, e_y, params.e_psi_max])
                soft = j in (0, k + 1)
                data = d.qp_data(np.zeros(3), 15.0, np.zeros(3), (-x_max, x_max), soft=soft)
                if soft and not np.array_equal(data[4][rows], np.tile(x_max, h)):
                    stale.append((k, j))
    assert stale == []


# --- interpolate_inputs --------------------------------------------------------------------


@given(
    u=st.lists(
        st.tuples(*(st.floats(-10.0, 10.0) for _ in range(3))), min_size=1, max_size=15
    ).map(np.array),
    r=st.integers(1, 12),
)
def test_interpolate_inputs(u: np.ndarray, r: int) -> None:
    tau2 = 0.05
    tau1 = r * tau2
    fine = interpolate_inputs(u, tau1, tau2)
    n = u.shape[0]
    assert fine.shape == ((n - 1) * r + 1, 3)
    np.testing.assert_array_equal(fine[::r], u)  # knots exactly
    if r % 2 == 0 and n > 1:
        np.testing.assert_allclose(fine[r // 2 :: r], 0.5 * (u[:-1] + u[1:]), atol=1e-12)


def test_interpolate_inputs_table_iii_rates() -> None:
    u = np.array([[0.0, 1.0, -1.0], [10.0, -1.0, 1.0]])
    fine = interpolate_inputs(u, 0.5, 0.05)
    assert fine.shape == (11, 3)
    np.testing.assert_allclose(fine[:, 0], np.linspace(0.0, 10.0, 11), atol=1e-12)
    np.testing.assert_allclose(fine[5], [5.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(("tau1", "tau2"), [(0.5, 0.3), (0.5, 0.07), (0.05, 0.5)])
def test_interpolate_inputs_refuses_non_integer_ratio(tau1: float, tau2: float) -> None:
    with pytest.raises(ParameterError, match="^tau1") as info:
        interpolate_inputs(np.zeros((3, 3)), tau1, tau2)
    assert info.value.field == "tau1"


# --- Controller B (no increment constraints) -------------------------------------------------


def test_controller_b_violates_increment_bounds_on_case_2(
    params: OuterLoopParams, terminal_b: TerminalIngredients
) -> None:
    d = Dmpc(params, terminal_b, increments=False)
    assert d.name == "dmpc-no-increment"
    x0, u_prev = CASE_2
    r = d.solve(x0, 25.0, u_prev)
    assert r.status is not OuterStatus.FALLBACK
    du_min, du_max = params.increment_bounds()
    first_increment = r.u0 - u_prev
    assert first_increment[0] < du_min[0] - 1.0  # far beyond -2.5 m/s per step
    # Inputs stay in U.
    u_min, u_max = params.input_bounds()
    assert np.all(r.u >= u_min - HARD_TOL)
    assert np.all(r.u <= u_max + HARD_TOL)


def test_controller_b_first_increment_on_case_1(
    params: OuterLoopParams, terminal_b: TerminalIngredients, terminal: TerminalIngredients
) -> None:
    """Case 1: Controller B's first increment can leave ΔU; the proposed DMPC's never does."""
    x0, u_prev = CASE_1
    b = Dmpc(params, terminal_b, increments=False).solve(x0, 12.0, u_prev)
    a = Dmpc(params, terminal).solve(x0, 12.0, u_prev)
    du_min, du_max = params.increment_bounds()
    inc_b = np.diff(np.vstack([u_prev, b.u]), axis=0)
    assert np.any((inc_b < du_min - 1e-6) | (inc_b > du_max + 1e-6))
    _assert_hard_constraints(params, a.u, u_prev)
    assert b.cost < a.cost  # fewer constraints, lower optimal cost
