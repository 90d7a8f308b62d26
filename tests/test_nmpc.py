"""Inner loop (Problem 3): convergence on the plant, agreement with ipopt, bounds, one model."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from controllers import codegen
from controllers.errors import ParameterError
from controllers.nmpc import InnerLoopParams, InnerStatus, Nmpc
from controllers.terminal import compute_gamma_h, decrease_matrix, gamma_h, pldi_vertices
from controllers.vehicle import VehicleParams, dynamics, plant_step, rk4_step

MASSES = [VehicleParams(), VehicleParams.heavy_truck()]


@pytest.fixture(scope="module")
def inner() -> InnerLoopParams:
    return InnerLoopParams()


def make(veh: VehicleParams, inner: InnerLoopParams, **changes: object) -> Nmpc:
    params = dataclasses.replace(inner, **changes)
    return Nmpc(veh, params, gamma_h(params, veh))


@pytest.mark.parametrize("veh", MASSES, ids=["1.8t", "18t"])
def test_tracks_a_constant_reference_from_a_perturbed_start(veh, inner):
    """Lemma 1(b): xhat -> zeta on the plant (a kinematically consistent steady turn)."""
    turn = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    for _ in range(600):  # the steady turn at delta = 0.02 rad, F_x holding v_x
        turn = plant_step(turn, np.array([-veh.m * turn[4] * turn[5], 0.02]), 0.05, veh, 4)
    zeta = np.tile(turn[3:], (inner.h + 1, 1))
    nmpc = make(veh, inner)
    state = np.array([0.0, 0.0, 0.0, 17.0, 0.2, -0.03])
    for _ in range(300):
        r = nmpc.solve(state[3:], zeta)
        assert r.status is InnerStatus.OPTIMAL
        state = plant_step(state, r.u0, inner.tau2, veh, 4)
    np.testing.assert_allclose(state[3:], turn[3:], atol=2e-4)
    assert r.terminal_ok  # (44e) holds once converged
    assert nmpc.fallbacks == 0


def test_gauss_newton_agrees_with_ipopt(inner):
    veh = VehicleParams()
    gn = make(veh, inner, max_iterations=30, tolerance=1e-11)
    ip = make(veh, inner, solver="ipopt")
    rng = np.random.default_rng(7)
    for _ in range(15):
        x0 = np.array([rng.uniform(12, 30), rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1)])
        ref = [x0[0] + rng.uniform(-2, 2), rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05)]
        zeta = np.tile(ref, (inner.h + 1, 1))
        gn.reset()
        ip.reset()
        a, b = gn.solve(x0, zeta), ip.solve(x0, zeta)
        assert a.status is InnerStatus.OPTIMAL and b.status is InnerStatus.OPTIMAL
        scale = np.array([veh.m, 1.0])  # F_x per unit mass, delta in rad
        np.testing.assert_allclose(a.u0 / scale, b.u0 / scale, atol=1e-5)
        assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-6)


def test_input_bounds_hold_and_state_violation_is_reported(inner):
    veh = VehicleParams()
    nmpc = make(veh, inner)  # real-time iteration: a violation is possible, and reported
    converged = make(veh, inner, max_iterations=50, tolerance=1e-10)
    rng = np.random.default_rng(3)
    for _ in range(60):
        x0 = np.array([rng.uniform(9, 36), rng.uniform(-2.5, 2.5), rng.uniform(-0.6, 0.6)])
        zeta = np.column_stack(
            [rng.uniform(5, 40, inner.h + 1), rng.uniform(-3, 3, inner.h + 1),
             rng.uniform(-1, 1, inner.h + 1)]
        )  # fmt: skip
        r = nmpc.solve(x0, zeta)
        assert np.all(r.u[:, 0] >= veh.F_x_min - 1e-6) and np.all(r.u[:, 0] <= veh.F_x_max + 1e-6)
        assert np.all(np.abs(r.u[:, 1]) <= veh.delta_f_max + 1e-9)
        x_lo = np.array([veh.v_x_min, veh.v_y_min, veh.gamma_min])
        x_hi = np.array([veh.v_x_max, veh.v_y_max, veh.gamma_max])
        excess = max(0.0, float(np.max(np.maximum(r.x[1:] - x_hi, x_lo - r.x[1:]))))
        assert r.state_violation == pytest.approx(excess, abs=1e-12)
        if r.status is InnerStatus.OPTIMAL:  # converged: the state bounds hold
            c = converged.solve(x0, zeta)
            if c.status is InnerStatus.OPTIMAL:
                assert c.state_violation < 1e-6
        e_h = r.x[-1] - zeta[-1]
        assert r.terminal_value == pytest.approx(float(e_h @ nmpc.gamma_h @ e_h))
        assert r.terminal_ok == (r.terminal_value <= 1.0)


def test_prediction_is_the_plant_model(inner):
    """One vehicle model: the NMPC's prediction equals RK4 of controllers.vehicle.dynamics."""
    veh = VehicleParams()
    nmpc = make(veh, inner)
    rng = np.random.default_rng(11)
    for _ in range(50):
        x0 = np.array([rng.uniform(10, 35), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5)])
        U = np.column_stack(
            [rng.uniform(veh.F_x_min, veh.F_x_max, inner.h),
             rng.uniform(veh.delta_f_min, veh.delta_f_max, inner.h)]
        )  # fmt: skip
        zeta = np.zeros((inner.h + 1, 3))
        _, X, _, _ = nmpc._eval(
            x0, (U / np.array([veh.m, 1.0])).ravel(), zeta.ravel(), nmpc._xs_lo, nmpc._xs_hi
        )
        X = X.ravel()
        x = x0
        for t in range(inner.h):
            x = rk4_step(lambda s, u: dynamics(s, u, veh), x, U[t], inner.tau2, inner.n_substeps)
            np.testing.assert_allclose(X[3 * t : 3 * t + 3], x, rtol=1e-10, atol=1e-10)


def test_interpreted_fallback_without_a_compiler(inner, monkeypatch, caplog):
    veh = VehicleParams()
    compiled = make(veh, inner)
    assert compiled._lin.compiled == (codegen.c_compiler() is not None)
    monkeypatch.setattr(codegen, "c_compiler", lambda: None)
    monkeypatch.setattr(codegen, "_warned", False)
    with caplog.at_level(logging.WARNING, logger="controllers.codegen"):
        a = make(veh, inner)
        make(veh, inner)
    assert not a._lin.compiled
    assert sum("no C compiler" in rec.message for rec in caplog.records) == 1  # logged once
    x0, zeta = np.array([18.0, 0.1, 0.02]), np.tile([20.0, 0.0, 0.0], (inner.h + 1, 1))
    np.testing.assert_allclose(a.solve(x0, zeta).u0, compiled.solve(x0, zeta).u0, rtol=1e-9)


def test_non_finite_input_falls_back_and_is_counted(inner):
    veh = VehicleParams()
    nmpc = make(veh, inner)
    zeta = np.tile([20.0, 0.0, 0.0], (inner.h + 1, 1))
    good = nmpc.solve([20.0, 0.0, 0.0], zeta)
    bad = nmpc.solve([np.nan, 0.0, 0.0], zeta)
    assert bad.status is InnerStatus.FALLBACK and nmpc.fallbacks == 1
    np.testing.assert_allclose(bad.u[:-1], good.u[1:])  # the shifted previous sequence


def test_gamma_h_satisfies_the_discrete_lemma_2(inner):
    veh = VehicleParams()
    G = compute_gamma_h(np.diag(inner.Gamma_x), np.diag(inner.Gamma_u), inner.tau2,
                        (veh.gamma_min, veh.gamma_max))  # fmt: skip
    assert np.all(np.linalg.eigvalsh(G) > 0)
    # the terminal law of the discrete counterpart: K = -(B'GB + Gu)^-1 B'GA is not returned;
    # check the decrease with the deadbeat-like law that the LMI certifies (S Y^-1), via P.
    from controllers.terminal import solve_problem2

    B = inner.tau2 * np.eye(3)
    P, K = solve_problem2(np.diag(inner.Gamma_x), np.diag(inner.Gamma_u),
                          pldi_vertices(inner.tau2, veh.gamma_min, veh.gamma_max), B)  # fmt: skip
    np.testing.assert_allclose(P, G, rtol=1e-6)
    for g in np.linspace(veh.gamma_min, veh.gamma_max, 11):
        A = pldi_vertices(inner.tau2, g, g)[0]
        M = decrease_matrix(P, K, np.diag(inner.Gamma_x), np.diag(inner.Gamma_u), A, B)
        assert np.linalg.eigvalsh(M).max() <= 1e-9 * np.abs(P).max()


@pytest.mark.parametrize(
    ("changes", "field"),
    [({"tau2": 0.0}, "tau2"), ({"h": 0}, "h"), ({"Gamma_x": (1.0, -1.0, 1.0)}, "Gamma_x[1]"),
     ({"solver": "newton"}, "solver"), ({"Gamma_u": (1.0, float("nan"), 1.0)}, "Gamma_u[1]")],
)  # fmt: skip
def test_bad_inner_parameters(changes, field):
    with pytest.raises(ParameterError) as e:
        InnerLoopParams(**changes)
    assert e.value.field == field


#: How closely the C iterations reproduce the Python ones, per quantity in its unit: 1e-9
#: relative, and an absolute floor for values near zero. Both run the same operations, but not
#: bit for bit by construction: numpy's dot product (BLAS) sums in another order than the C
#: loop, and the two call DAQP through different wrappers.
RTOL = 1e-9
U_ATOL = np.array([1e-6, 1e-12])  # F_x [N], delta_f [rad]
X_ATOL = 1e-12  # v_x, v_y [m/s], gamma [rad/s]


def assert_same_solution(a, b) -> None:
    """Two inner solutions equal to rounding: inputs, predictions, cost and the checks on them."""
    np.testing.assert_allclose(a.u[:, 0], b.u[:, 0], rtol=RTOL, atol=U_ATOL[0])
    np.testing.assert_allclose(a.u[:, 1], b.u[:, 1], rtol=RTOL, atol=U_ATOL[1])
    np.testing.assert_allclose(a.x, b.x, rtol=RTOL, atol=X_ATOL)
    assert a.cost == pytest.approx(b.cost, rel=RTOL, abs=1e-12)
    assert a.state_violation == pytest.approx(b.state_violation, rel=RTOL, abs=1e-12)
    assert a.terminal_value == pytest.approx(b.terminal_value, rel=RTOL, abs=1e-12)


@pytest.mark.parametrize("iterations", [1, 3])
def test_compiled_iterations_equal_the_python_ones(inner, iterations):
    """gauss_newton.c runs the Python iterations operation for operation: the same results.

    The same to rounding (:data:`RTOL`); the discrete outcomes (status, iterations) exactly: they
    could differ only where a number sat within its last bits of a threshold.
    """
    from controllers.envelope import InnerLimits

    if codegen.c_compiler() is None:
        pytest.skip("no C compiler")  # pragma: no cover - CI has gcc
    veh = VehicleParams.default_truck()
    params = dataclasses.replace(inner, max_iterations=iterations)
    fast, slow = (Nmpc(veh, params, gamma_h(params, veh)) for _ in range(2))
    assert fast._kernel is not None
    slow._kernel = None  # the Python iterations
    rng = np.random.default_rng(3)
    x0 = np.array([20.0, 0.0, 0.0])
    statuses = set()
    for k in range(300):
        zeta = np.tile([20.0 + 3.0 * np.sin(k / 20.0), 0.0, 0.05 * np.sin(k / 7.0)],
                       (params.h + 1, 1))  # fmt: skip
        if k % 50 == 25:  # a state bound (8) infeasible from here: v_y beyond its bound
            x = np.array([x0[0], 1.5 * veh.v_y_max, x0[2]])
        else:
            x = x0
        u_prev = (rng.uniform(-5e4, 5e4), rng.uniform(-0.01, 0.01)) if k % 3 else None
        if k % 7 == 0:  # far above the force bound: (t + 1) rate steps do not reach it
            u_prev = (1.5e5, 0.0)
        limits = InnerLimits(-8e4, 4e4, 2.5e4, 0.3, u_prev) if k % 2 else None
        a, b = fast.solve(x, zeta, limits), slow.solve(x, zeta, limits)
        assert_same_solution(a, b)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        statuses.add(a.status)
        x0 = a.x[1] + rng.normal(0.0, [0.05, 0.005, 0.001])
    assert InnerStatus.STATE_SOFTENED in statuses  # the second QP, without (8)
    if iterations > 1:
        assert InnerStatus.ITERATION_LIMIT in statuses
    for change in ({"u": a.u * (1.0 + 1e-7)}, {"x": a.x + 1e-9}, {"cost": a.cost * 1.000001}):
        with pytest.raises(AssertionError):  # what the comparison would see
            assert_same_solution(dataclasses.replace(a, **change), a)


def test_the_daqp_check_accepts_rounding_not_a_wrong_answer(inner, monkeypatch):
    """The load-time check solve against daqp.solve: to 1e-9 (``CHECK_RTOL``), not bit for bit."""
    import daqp

    from controllers import nmpc

    if codegen.c_compiler() is None:
        pytest.skip("no C compiler")  # pragma: no cover - CI has gcc
    monkeypatch.setattr(nmpc, "_FUNCTIONS", {})
    kernel = make(VehicleParams.default_truck(), inner)._kernel
    assert kernel is not None and kernel._reproduces_daqp()
    real = daqp.solve
    for factor, reproduces in ((1.0 + 1e-13, True), (1.0 + 1e-6, False)):

        def solve(*args, factor=factor):
            x, fval, flag, info = real(*args)
            return np.asarray(x) * factor, fval, flag, info

        monkeypatch.setattr(daqp, "solve", solve)
        assert kernel._reproduces_daqp() is reproduces, factor


def test_the_c_iterations_step_aside_for_an_unknown_daqp(inner, monkeypatch, caplog):
    """Another daqp release, or a check solve that differs: the Python iterations, same numbers."""
    from controllers import gauss_newton, nmpc

    if codegen.c_compiler() is None:
        pytest.skip("no C compiler")  # pragma: no cover - CI has gcc
    veh = VehicleParams.default_truck()
    x0, zeta = np.array([18.0, 0.1, 0.02]), np.tile([20.0, 0.0, 0.0], (inner.h + 1, 1))
    compiled = make(veh, inner)
    assert compiled._kernel is not None
    reference = compiled.solve(x0, zeta)
    monkeypatch.setattr(gauss_newton, "version", lambda name: "0.12.0")
    monkeypatch.setattr(nmpc, "_FUNCTIONS", {})
    other = make(veh, inner)
    assert other._kernel is None
    assert_same_solution(other.solve(x0, zeta), reference)
    monkeypatch.undo()
    monkeypatch.setattr(nmpc, "_FUNCTIONS", {})
    monkeypatch.setattr(gauss_newton.GaussNewtonKernel, "_reproduces_daqp", lambda self: False)
    with caplog.at_level(logging.WARNING, logger="controllers.gauss_newton"):
        checked = make(veh, inner)
    assert checked._kernel is None and "do not reproduce daqp.solve" in caplog.text
    assert_same_solution(checked.solve(x0, zeta), reference)
