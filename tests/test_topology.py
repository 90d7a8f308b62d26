"""Communication topologies (Section II.A) and the neighbour cost (38) of Remark 6.

Known answers: with ``n_neighbours = 0`` the QP is bit-for-bit the paper's; with neighbours the
DMPC's solution equals Problem 1 + the cost (38) written directly in cvxpy (states as variables,
no condensing) and solved by Clarabel. Properties: Remark 6's weight condition is enforced; a
lockstep closed loop of three followers on the LPV model (17), exchanging assumed trajectories at
every outer step, converges under PF, PLF and TPF and keeps the hard constraints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np
import pytest

from controllers.dmpc import (
    Dmpc,
    OuterResult,
    OuterStatus,
    closed_loop_lpv,
    shifted_prediction,
    simulate_lpv,
)
from controllers.errors import ParameterError
from controllers.hierarchical import TruckController, TruckMeasurement
from controllers.kinematics import A_matrix, B_matrix, OuterLoopParams
from controllers.terminal import TerminalIngredients
from controllers.topology import (
    Topology,
    TopologyParams,
    check_weights,
    leader_trajectory,
    neighbour_trajectories,
    neighbours,
)

F = TopologyParams().F  # (0.25, 3.75, 5.0) = Q / 4
HARD_TOL = 1e-7
BACKENDS = ["daqp", "proxsuite", "qpsolvers:quadprog"]
LEADER, MEMBERS = "V0", ("V1", "V2", "V3")

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # qpsolvers' conversion notices


def _assert_hard_constraints(params: OuterLoopParams, u: np.ndarray, u_prev: np.ndarray) -> None:
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    assert np.all(u >= u_min - HARD_TOL) and np.all(u <= u_max + HARD_TOL), u
    du = np.diff(np.vstack([u_prev, u]), axis=0)
    assert np.all(du >= du_min - HARD_TOL) and np.all(du <= du_max + HARD_TOL), du


# --- (e) who the neighbours are -------------------------------------------------------------


@pytest.mark.parametrize(
    ("topology", "vid", "predecessor", "expected"),
    [
        (Topology.PREDECESSOR_FOLLOWING, "V1", "V0", ()),
        (Topology.PREDECESSOR_FOLLOWING, "V2", "V1", ()),
        (Topology.PREDECESSOR_FOLLOWING, "V3", "V2", ()),
        (Topology.PREDECESSOR_LEADER_FOLLOWING, "V1", "V0", ("V0",)),
        (Topology.PREDECESSOR_LEADER_FOLLOWING, "V2", "V1", ("V0",)),
        (Topology.PREDECESSOR_LEADER_FOLLOWING, "V3", "V2", ("V0",)),
        (Topology.TWO_PREDECESSOR_FOLLOWING, "V1", "V0", ("V0", "V0")),  # front
        (Topology.TWO_PREDECESSOR_FOLLOWING, "V2", "V1", ("V1", "V0")),  # middle
        (Topology.TWO_PREDECESSOR_FOLLOWING, "V3", "V2", ("V2", "V1")),  # back
        # gap generation: V3 already follows V1 (a truck cuts in between)
        (Topology.TWO_PREDECESSOR_FOLLOWING, "V3", "V1", ("V1", "V0")),
        # an intruder "X" ahead of V3: who is ahead of it is not known, the leader stands in
        (Topology.TWO_PREDECESSOR_FOLLOWING, "V3", "X", ("X", "V0")),
        (Topology.PREDECESSOR_LEADER_FOLLOWING, "V3", "X", ("V0",)),
    ],
)
def test_neighbours_front_middle_back(
    topology: Topology, vid: str, predecessor: str, expected: tuple[str, ...]
) -> None:
    got = neighbours(topology, MEMBERS, LEADER, vid, predecessor)
    assert got == expected
    assert len(got) == topology.n_neighbours


def test_topology_values_and_counts() -> None:
    assert Topology("predecessor-following") is Topology.PREDECESSOR_FOLLOWING
    assert Topology("predecessor-leader-following") is Topology.PREDECESSOR_LEADER_FOLLOWING
    assert Topology("two-predecessor-following") is Topology.TWO_PREDECESSOR_FOLLOWING
    assert [t.n_neighbours for t in Topology] == [0, 1, 2]
    assert TopologyParams().topology is Topology.PREDECESSOR_FOLLOWING
    with pytest.raises(ParameterError, match="leader"):
        neighbours(Topology.TWO_PREDECESSOR_FOLLOWING, MEMBERS, LEADER, LEADER, LEADER)


def test_neighbour_trajectories_leader_zero_missing_left_out() -> None:
    h = 4
    a = np.arange(12.0).reshape(h, 3)
    got = neighbour_trajectories(("V1", "V0"), {"V1": a, "V2": None}, LEADER, h)
    assert len(got) == 2
    np.testing.assert_array_equal(got[0], a)
    np.testing.assert_array_equal(got[1], np.zeros((h, 3)))
    np.testing.assert_array_equal(leader_trajectory(h), np.zeros((h, 3)))
    assert neighbour_trajectories(("V2", "X"), {"V2": None}, LEADER, h) == ()


# --- (c) Remark 6's weight condition --------------------------------------------------------


def test_check_weights_refuses_q_below_n_f(params: OuterLoopParams) -> None:
    Q = params.Q  # (1, 15, 20)
    check_weights(Q, (0.5, 7.5, 10.0), 2)  # Q = 2 F exactly: allowed
    check_weights(Q, (1.0, 15.0, 20.0), 1)
    check_weights(Q, (100.0, 100.0, 100.0), 0)  # no neighbours: nothing to check
    with pytest.raises(ParameterError, match=r"^F: Remark 6") as info:
        check_weights(Q, (0.6, 7.5, 10.0), 2)
    assert info.value.field == "F"
    assert "e_x" in info.value.message and "e_y" not in info.value.message
    with pytest.raises(ParameterError, match=r"e_psi") as info:
        check_weights(Q, (1.0, 1.0, 20.5), 1)
    assert info.value.field == "F"
    with pytest.raises(ParameterError) as info:
        check_weights(Q, (-0.1, 0.0, 0.0), 1)
    assert info.value.field == "F[0]"
    with pytest.raises(ParameterError) as info:
        check_weights(Q, (0.1, 0.0), 1)  # type: ignore[arg-type]
    assert info.value.field == "F"
    with pytest.raises(ParameterError) as info:
        check_weights(Q, F, -1)
    assert info.value.field == "n_neighbours"


def test_topology_params_validation(params: OuterLoopParams) -> None:
    for top in Topology:
        TopologyParams(top).check(params.Q)  # the default F fits every topology
    with pytest.raises(ParameterError) as info:
        TopologyParams("predecessor-following")  # type: ignore[arg-type]
    assert info.value.field == "topology"
    with pytest.raises(ParameterError) as info:
        TopologyParams(F=(0.0, float("nan"), 0.0))
    assert info.value.field == "F[1]"
    with pytest.raises(ParameterError) as info:
        TopologyParams(Topology.TWO_PREDECESSOR_FOLLOWING, F=(0.75, 1.0, 1.0)).check(params.Q)
    assert info.value.field == "F"


def test_dmpc_constructor_checks_the_weights(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    with pytest.raises(ParameterError) as info:
        Dmpc(params, terminal, neighbour_weight=(0.6, 1.0, 1.0), n_neighbours=2)
    assert info.value.field == "F"
    with pytest.raises(ParameterError) as info:
        Dmpc(params, terminal, n_neighbours=1)
    assert info.value.field == "neighbour_weight"
    with pytest.raises(ParameterError) as info:
        Dmpc(params, terminal, neighbour_weight=F, n_neighbours=-1)
    assert info.value.field == "n_neighbours"


# --- (a) no neighbours: the paper's problem, unchanged --------------------------------------


@pytest.fixture(scope="module")
def plain(params: OuterLoopParams, terminal: TerminalIngredients) -> Dmpc:
    return Dmpc(params, terminal)


@pytest.fixture(scope="module")
def pf_with_f(params: OuterLoopParams, terminal: TerminalIngredients) -> Dmpc:
    return Dmpc(params, terminal, neighbour_weight=F, n_neighbours=0)


STATES = [
    (np.array([5.0, 0.8, -0.2]), 12.0, np.array([3.0, -0.2, 0.01])),  # Case 1
    (np.array([35.0, -0.7, -0.02]), 25.0, np.array([-10.0, -0.8, -0.02])),  # Case 2 (softened)
    (np.array([-2.0, 0.3, 0.05]), 20.0, np.zeros(3)),
    (np.array([0.0, -1.2, 0.2]), 31.0, np.array([1.0, 0.5, -0.1])),
]


def test_no_neighbours_gives_the_same_qp_and_solution(plain: Dmpc, pf_with_f: Dmpc) -> None:
    plain.reset()
    pf_with_f.reset()
    for x0, v, u_prev in STATES:
        for soft in (False, True):
            a = plain.qp_data(x0, v, u_prev, soft=soft)
            b = pf_with_f.qp_data(x0, v, u_prev, soft=soft)
            for m_a, m_b in zip(a, b, strict=True):
                np.testing.assert_array_equal(m_a, m_b)
        ra, rb = plain.solve(x0, v, u_prev), pf_with_f.solve(x0, v, u_prev)
        assert ra.status is rb.status
        np.testing.assert_array_equal(ra.u, rb.u)
        np.testing.assert_array_equal(ra.x, rb.x)
        assert ra.cost == rb.cost
        np.testing.assert_array_equal(ra.slack, rb.slack)
    with pytest.raises(ParameterError, match="n_neighbours = 0"):
        pf_with_f.solve(*STATES[0], neighbours=(np.zeros((pf_with_f.params.h, 3)),))


def test_zero_weight_neighbours_give_the_same_solution(
    params: OuterLoopParams, terminal: TerminalIngredients, plain: Dmpc
) -> None:
    """With F = 0 the neighbour terms vanish whatever the trajectories."""
    d = Dmpc(params, terminal, neighbour_weight=(0.0, 0.0, 0.0), n_neighbours=2)
    rng = np.random.default_rng(3)
    for x0, v, u_prev in STATES:
        nb = [rng.normal(size=(params.h, 3)) for _ in range(2)]
        a = plain.qp_data(x0, v, u_prev)
        b = d.qp_data(x0, v, u_prev, neighbours=nb)
        for m_a, m_b in zip(a, b, strict=True):
            np.testing.assert_allclose(m_a, m_b, rtol=0, atol=1e-12)


# --- (b) independent check: Problem 1 + (38) in cvxpy ---------------------------------------


def problem1_with_neighbours_cvxpy(
    params: OuterLoopParams,
    T: TerminalIngredients,
    x0: np.ndarray,
    v: float,
    u_prev: np.ndarray,
    Fw: tuple[float, float, float],
    trajs: list[np.ndarray],
) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """(29)-(31) plus sum_j sum_{t=1}^{h} ||x(t) - x_j(t)||_F^2, states as variables."""
    h = params.h
    A, B = A_matrix(v, params.tau1), B_matrix(params.tau1)
    Q, R, Fm = np.diag(params.Q), np.diag(params.R), np.diag(Fw)
    P = 0.5 * (T.P + T.P.T)
    x_min, x_max = params.state_bounds(0)
    u_min, u_max = params.input_bounds()
    du_min, du_max = params.increment_bounds()
    X, U = cp.Variable((h + 1, 3)), cp.Variable((h, 3))
    cons = [X[0] == x0]
    cons += [X[t + 1] == A @ X[t] + B @ U[t] for t in range(h)]
    cons += [X[1:] >= np.tile(x_min, (h, 1)), X[1:] <= np.tile(x_max, (h, 1))]
    cons += [U >= np.tile(u_min, (h, 1)), U <= np.tile(u_max, (h, 1))]
    for t in range(h):
        du = U[t] - (u_prev if t == 0 else U[t - 1])
        cons += [du >= du_min, du <= du_max]
    cons += [T.K @ X[h] - U[h - 1] >= du_min, T.K @ X[h] - U[h - 1] <= du_max]
    cons += [T.omega.A @ X[h] <= T.omega.b]
    cost = cp.quad_form(X[h], P)
    for t in range(h):
        cost += cp.quad_form(X[t], Q) + cp.quad_form(U[t], R)
    for traj in trajs:  # (38) over t = 1..h: row t - 1 of x_j is x_j(t|k)
        for t in range(1, h + 1):
            cost += cp.quad_form(X[t] - traj[t - 1], Fm)
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    if problem.status != cp.OPTIMAL:
        return None, None, np.inf
    return np.asarray(U.value), np.asarray(X.value), float(problem.value)


@pytest.fixture(scope="module")
def neighbour_problems(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> dict[int, list[tuple[Any, ...]]]:
    """Per neighbour count (PLF 1, TPF 2): 10 random feasible problems with cvxpy's answer."""
    rng = np.random.default_rng(20240612)
    h, u_max = params.h, np.array(params.u_max)
    out: dict[int, list[tuple[Any, ...]]] = {1: [], 2: []}
    for n in out:
        for _ in range(100):
            x0 = rng.uniform([-3.0, -1.5, -0.2], [15.0, 1.5, 0.2])
            v = float(rng.uniform(10.0, 35.0))
            u_prev = rng.uniform(-0.5, 0.5, size=3) * u_max
            # assumed trajectories: a decaying random error trajectory per neighbour; the
            # first PLF problem uses the leader's (zero) trajectory
            decay = 0.85 ** np.arange(1, h + 1)[:, None]
            trajs = [decay * rng.uniform([-4.0, -1.0, -0.2], [8.0, 1.0, 0.2]) for _ in range(n)]
            if n == 1 and not out[1]:
                trajs = [leader_trajectory(h)]
            U, X, value = problem1_with_neighbours_cvxpy(params, terminal, x0, v, u_prev, F, trajs)
            if U is not None:
                out[n].append((x0, v, u_prev, trajs, U, X, value))
            if len(out[n]) == 10:
                break
        assert len(out[n]) == 10
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "topology", [Topology.PREDECESSOR_LEADER_FOLLOWING, Topology.TWO_PREDECESSOR_FOLLOWING]
)
def test_dmpc_with_neighbours_matches_cvxpy(
    backend: str,
    topology: Topology,
    params: OuterLoopParams,
    terminal: TerminalIngredients,
    neighbour_problems: dict[int, list[tuple[Any, ...]]],
) -> None:
    n = topology.n_neighbours
    d = Dmpc(params, terminal, backend=backend, neighbour_weight=F, n_neighbours=n)
    for x0, v, u_prev, trajs, U, X, value in neighbour_problems[n]:
        r = d.solve(x0, v, u_prev, neighbours=trajs)
        assert r.status is OuterStatus.OPTIMAL, r.message
        np.testing.assert_allclose(r.u0, U[0], atol=1e-5)
        np.testing.assert_allclose(r.u, U, atol=1e-4)
        np.testing.assert_allclose(r.x, X, atol=1e-4)
        assert r.cost == pytest.approx(value, rel=1e-6)
        assert d.cost(r.x, r.u, trajs) == r.cost


def test_condensed_cost_equals_the_cost_with_neighbours(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """``1/2 U'HU + g'U`` is (30) + (38) up to a term free of U, for any U, v, neighbours."""
    d = Dmpc(params, terminal, neighbour_weight=F, n_neighbours=2)
    rng = np.random.default_rng(11)
    h = params.h
    for soft in (False, True):
        for _ in range(10):
            x0, v = rng.normal(size=3), float(rng.uniform(10.0, 35.0))
            nb = [rng.normal(size=(h, 3)) for _ in range(2)]
            H, g, *_ = d.qp_data(x0, v, np.zeros(3), soft=soft, neighbours=nb)
            zero = np.zeros((h, 3))
            j0 = d.cost(simulate_lpv(x0, v, zero, params.tau1), zero, nb)
            U = rng.normal(size=(h, 3))
            j = d.cost(simulate_lpv(x0, v, U, params.tau1), U, nb)
            z = np.zeros(H.shape[0])
            z[: 3 * h] = U.ravel()
            assert 0.5 * z @ H @ z + g @ z == pytest.approx(j - j0, rel=1e-10)


# --- missing neighbours and wrong shapes ----------------------------------------------------


def _assert_same_qp(
    d: Dmpc, problem: tuple[Any, ...], given: tuple[Any, ...], full: tuple[Any, ...]
) -> None:
    for soft in (False, True):
        a = d.qp_data(*problem, soft=soft, neighbours=given)
        b = d.qp_data(*problem, soft=soft, neighbours=full)
        for m_a, m_b in zip(a, b, strict=True):
            np.testing.assert_array_equal(m_a, m_b)


def test_missing_neighbours_are_the_own_assumed_trajectory_or_zero(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    d = Dmpc(params, terminal, neighbour_weight=F, n_neighbours=2)
    h = params.h
    x0, v, u_prev = np.array([3.0, 0.4, -0.05]), 20.0, np.array([0.5, 0.0, 0.0])
    other = 0.1 * np.ones((h, 3))
    # No previous solve: the missing trajectories are zero.
    assert d.assumed_trajectory() is None
    for given, full in [((), (np.zeros((h, 3)),) * 2), ((other,), (other, np.zeros((h, 3))))]:
        _assert_same_qp(d, (x0, v, u_prev), given, full)
    first = d.solve(x0, v, u_prev)
    np.testing.assert_allclose(
        first.cost,
        d.cost(first.x, first.u, (np.zeros((h, 3)),) * 2),
        rtol=1e-12,
    )
    own = d.assumed_trajectory()
    assert own is not None and own.shape == (h, 3)
    np.testing.assert_array_equal(own[:-1], first.x[2:])
    AK = A_matrix(v, params.tau1) + B_matrix(params.tau1) @ terminal.K
    np.testing.assert_allclose(own[-1], AK @ first.x[-1], atol=1e-14)
    # After a solve: the own assumed trajectory.
    x1 = A_matrix(v, params.tau1) @ x0 + B_matrix(params.tau1) @ first.u0
    _assert_same_qp(d, (x1, v, first.u0), (other,), (other, own))
    d.reset()
    assert d.assumed_trajectory() is None


def test_wrong_neighbour_shapes_are_refused(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    d = Dmpc(params, terminal, neighbour_weight=F, n_neighbours=2)
    h = params.h
    x0, v, u_prev = np.zeros(3), 20.0, np.zeros(3)
    good = np.zeros((h, 3))
    bad_cases: list[tuple[Any, str]] = [
        ((np.zeros((h - 1, 3)),), "neighbours[0]"),  # x_j(0..h-1) or x_j(1..h-1): too short
        ((good, np.zeros((h + 1, 3))), "neighbours[1]"),  # x_j(0..h): one row too many
        ((np.zeros((h, 2)),), "neighbours[0]"),
        ((np.zeros(3 * h),), "neighbours[0]"),  # flattened
        (good, "neighbours"),  # a single trajectory not wrapped in a sequence
        ((good, good, good), "neighbours"),  # more than n_neighbours
        ((np.full((h, 3), np.nan),), "neighbours[0]"),
    ]
    for nb, field in bad_cases:
        for call in (d.solve, d.qp_data):
            with pytest.raises(ParameterError) as info:
                call(x0, v, u_prev, neighbours=nb)
            assert info.value.field == field, (nb, call)
    with pytest.raises(ParameterError):
        d.cost(np.zeros((h + 1, 3)), np.zeros((h, 3)), (np.zeros((h - 1, 3)),))
    assert d.fallbacks == 0  # nothing was solved


# --- shifted_prediction and the truck's assumed trajectory ----------------------------------


def test_shifted_prediction(params: OuterLoopParams, terminal: TerminalIngredients) -> None:
    xs = np.arange(15.0).reshape(5, 3)  # x(0..4)
    out = shifted_prediction(xs, 20.0, params.tau1)
    np.testing.assert_array_equal(out, np.vstack([xs[2:], xs[-1]]))
    AK = A_matrix(20.0, params.tau1) + B_matrix(params.tau1) @ terminal.K
    out = shifted_prediction(xs, 20.0, params.tau1, terminal.K)
    np.testing.assert_allclose(out[-1], AK @ xs[-1])
    one_step = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])  # a baseline's x(0), x(1)
    np.testing.assert_array_equal(
        shifted_prediction(one_step, 20.0, params.tau1, h=4), np.tile(one_step[1], (4, 1))
    )
    with pytest.raises(ParameterError):
        shifted_prediction(np.zeros((1, 3)), 20.0, params.tau1)


@dataclass
class _InnerParams:
    h: int = 5


@dataclass
class _InnerResult:
    u0: np.ndarray


class _StubInner:
    """Stands in for the NMPC: the outer-loop wiring is what is tested here."""

    params = _InnerParams()

    def solve(self, xhat: object, zeta: object) -> _InnerResult:
        return _InnerResult(np.zeros(2))

    def reset(self) -> None:
        pass


class _RecordingOuter:
    """Wraps a Dmpc and records the neighbours each solve got."""

    def __init__(self, dmpc: Dmpc) -> None:
        self.inner, self.name, self.seen = dmpc, dmpc.name, []

    def solve(self, *args: Any, **kwargs: Any) -> OuterResult:
        self.seen.append(kwargs.get("neighbours"))
        return self.inner.solve(*args, **kwargs)

    def reset(self) -> None:
        self.inner.reset()


def test_truck_controller_passes_neighbours_and_shifts_its_prediction(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    h = params.h
    d = Dmpc(params, terminal, neighbour_weight=F, n_neighbours=1)
    truck = TruckController(d, _StubInner(), params.tau1, 0.05)  # type: ignore[arg-type]
    assert truck.assumed_trajectory() is None
    nb = (0.2 * np.ones((h, 3)),)
    m = TruckMeasurement(x=(2.0, 0.3, 0.0), xhat=(19.0, 0.0, 0.0), v_x_pred=20.0, neighbours=nb)
    cmd = truck.step(m)
    assert cmd.outer is not None
    own = truck.assumed_trajectory()
    assert own is not None and own.shape == (h, 3)
    np.testing.assert_array_equal(own[:-1], cmd.outer.x[2:])
    AK = A_matrix(19.0, params.tau1) + B_matrix(params.tau1) @ terminal.K
    np.testing.assert_allclose(own[-1], AK @ cmd.outer.x[-1], atol=1e-14)
    np.testing.assert_array_equal(own, d.assumed_trajectory())
    # between outer instants nothing changes; the wrapper sees the neighbours at outer instants
    rec = _RecordingOuter(Dmpc(params, terminal, neighbour_weight=F, n_neighbours=1))
    truck2 = TruckController(rec, _StubInner(), params.tau1, 0.05)  # type: ignore[arg-type]
    for _ in range(11):
        truck2.step(m)
    assert len(rec.seen) == 2 and all(s is nb for s in rec.seen)
    # without neighbours the call is the paper's (no keyword): baselines need nothing new
    truck2.step(TruckMeasurement(x=m.x, xhat=m.xhat, v_x_pred=20.0))
    truck2.reset()
    assert truck2.assumed_trajectory() is None


def test_truck_controller_direct_solve_agrees(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """The truck's outer solve is Dmpc.solve with u(k-1) from (16) and the given neighbours."""
    h = params.h
    nb = (np.linspace(0.0, 1.0, 3 * h).reshape(h, 3),)
    truck = TruckController(
        Dmpc(params, terminal, neighbour_weight=F, n_neighbours=1),
        _StubInner(),  # type: ignore[arg-type]
        params.tau1,
        0.05,
    )
    m = TruckMeasurement(x=(2.0, 0.3, 0.0), xhat=(19.0, 0.1, 0.0), v_x_pred=20.0, neighbours=nb)
    cmd = truck.step(m)
    ref = Dmpc(params, terminal, neighbour_weight=F, n_neighbours=1)
    r = ref.solve(np.array(m.x), 19.0, np.array([1.0, 0.1, 0.0]), neighbours=nb)
    assert cmd.outer is not None
    np.testing.assert_array_equal(cmd.outer.u, r.u)


# --- (d) a lockstep platoon of three followers on (17) --------------------------------------


def _platoon_lpv(
    topology: Topology,
    params: OuterLoopParams,
    terminal: TerminalIngredients,
    x0: np.ndarray,
    u0: np.ndarray,
    steps: int,
    v_leader: float = 20.0,
) -> tuple[np.ndarray, list[list[OuterResult]]]:
    """Lockstep: at each outer step all trucks read the others' assumed trajectories of the
    previous step, then all solve, then all move by (17) at their own speed.

    Follower i's speed is v_{i-1}(k) - u1_i(k-1) by (16) (as in ``closed_loop_lpv``).
    """
    h, n = params.h, topology.n_neighbours
    dmpcs = {vid: Dmpc(params, terminal, neighbour_weight=F, n_neighbours=n) for vid in MEMBERS}
    x = {vid: x0[i].copy() for i, vid in enumerate(MEMBERS)}
    u = {vid: u0[i].copy() for i, vid in enumerate(MEMBERS)}
    pred = dict(zip(MEMBERS, (LEADER, *MEMBERS[:-1]), strict=True))
    xs, results = [np.array([x[v] for v in MEMBERS])], []
    A0_B = B_matrix(params.tau1)
    for _ in range(steps):
        assumed = {vid: d.assumed_trajectory() for vid, d in dmpcs.items()}  # from k-1
        speeds, v_prev = {}, v_leader
        for vid in MEMBERS:
            speeds[vid] = v_prev - u[vid][0]
            v_prev = speeds[vid]
        step = []
        for vid in MEMBERS:
            ids = neighbours(topology, MEMBERS, LEADER, vid, pred[vid])
            trajs = neighbour_trajectories(ids, assumed, LEADER, h)
            r = dmpcs[vid].solve(x[vid], speeds[vid], u[vid], neighbours=trajs)
            _assert_hard_constraints(params, r.u, u[vid])
            step.append(r)
        for vid, r in zip(MEMBERS, step, strict=True):
            x[vid] = A_matrix(speeds[vid], params.tau1) @ x[vid] + A0_B @ r.u0
            u[vid] = r.u0.copy()
        results.append(step)
        xs.append(np.array([x[v] for v in MEMBERS]))
    return np.array(xs), results


PERTURBED = [
    (
        np.array([[4.0, 0.6, -0.1], [-2.0, -0.5, 0.05], [6.0, 0.3, 0.1]]),
        np.array([[1.0, 0.1, 0.0], [-0.5, -0.1, 0.02], [2.0, 0.0, -0.02]]),
    ),
    (
        np.array([[-3.0, -1.0, 0.15], [8.0, 1.2, -0.2], [2.0, -0.8, 0.0]]),
        np.zeros((3, 3)),
    ),
]


@pytest.mark.parametrize("start", range(len(PERTURBED)))
@pytest.mark.parametrize("topology", list(Topology))
def test_lockstep_platoon_converges_and_keeps_the_hard_constraints(
    topology: Topology, start: int, params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    x0, u0 = PERTURBED[start]
    xs, results = _platoon_lpv(topology, params, terminal, x0, u0, steps=120)  # 60 s
    # inputs and increments are checked at every solve (_platoon_lpv); from these feasible
    # starts no step needs softening, so the state set X holds along the whole run too
    assert {r.status for step in results for r in step} == {OuterStatus.OPTIMAL}
    x_min, x_max = params.state_bounds(0)
    assert np.all(xs >= x_min - 1e-9) and np.all(xs <= x_max + 1e-9)
    assert np.abs(xs[-1]).max() < 1e-3
    # the inputs realise the speeds of (16): u1 -> 0 means all speeds -> the leader's
    assert np.abs(np.array([r.u0 for r in results[-1]])).max() < 1e-3


def test_lockstep_pf_is_three_independent_loops(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """Under PF nothing is exchanged: follower 1 is ``closed_loop_lpv`` behind the leader."""
    x0, u0 = PERTURBED[0]
    xs, _ = _platoon_lpv(Topology.PREDECESSOR_FOLLOWING, params, terminal, x0, u0, steps=20)
    run = closed_loop_lpv(Dmpc(params, terminal), x0[0], u0[0], 20.0, 20, params.tau1)
    np.testing.assert_allclose(xs[:-1, 0], run.x, atol=1e-12)


def test_neighbour_cost_changes_the_platoon_response(
    params: OuterLoopParams, terminal: TerminalIngredients
) -> None:
    """TPF couples the followers: V2's response differs from PF's when V1 starts perturbed."""
    x0 = np.array([[6.0, 0.8, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    u0 = np.zeros((3, 3))
    pf, _ = _platoon_lpv(Topology.PREDECESSOR_FOLLOWING, params, terminal, x0, u0, steps=10)
    tpf, _ = _platoon_lpv(Topology.TWO_PREDECESSOR_FOLLOWING, params, terminal, x0, u0, steps=10)
    np.testing.assert_allclose(pf[:, 1], 0.0, atol=1e-9)  # PF: V2 knows nothing of V1's error
    # TPF in error coordinates: ||x_2 - x_1||_F pulls V2's spacing error towards V1's, so V2
    # falls back too (e_x,2 > 0) while V1 closes its gap; it does not close on V0's slot.
    assert tpf[:, 1, 0].max() > 0.1 and tpf[:, 1, 0].min() >= -1e-9
