"""Tests of the 3-DOF truck model against physics and known answers (controllers/vehicle.py)."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from controllers import codegen
from controllers import vehicle as vehicle_module
from controllers.errors import ParameterError
from controllers.vehicle import (
    VehicleParams,
    _plant_step_function,
    _plant_step_python,
    casadi_discrete,
    casadi_dynamics,
    dynamics,
    lateral_forces,
    linearise,
    magic_formula,
    plant_rhs,
    plant_step,
    pose_rates,
    rk4_step,
    slip_angles,
)

LIGHT = VehicleParams()
HEAVY = VehicleParams.heavy_truck()
BOTH = pytest.mark.parametrize("p", [LIGHT, HEAVY], ids=["m1800", "m18000"])
TAU2 = 0.05  # inner-loop period [s] (Table III)
FloatArray = NDArray[np.float64]


def _simulate(
    p: VehicleParams,
    state: Sequence[float] | FloatArray,
    control: Callable[[FloatArray], Sequence[float]],
    t_end: float,
    dt: float = TAU2,
) -> FloatArray:
    """Step the plant; ``control(state) -> uhat`` is held over each step."""
    s = np.asarray(state, dtype=float)
    for _ in range(round(t_end / dt)):
        s = plant_step(s, control(s), dt, p)
    return s


def _cornering_stiffness(p: VehicleParams) -> tuple[float, float]:
    # dF/dalpha at alpha = 0 of the Magic Formula is B C D.
    return p.B_f * p.C_f * p.D_f, p.B_r * p.C_r * p.D_r


# ------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------


def test_defaults_are_the_papers_tables() -> None:
    p = VehicleParams()
    assert (p.m, p.l_f, p.l_r, p.I_z) == (1800.0, 2.5, 1.5, 130421.8)
    assert (p.B_f, p.C_f, p.D_f, p.E_f) == (4.579, 1.5237, 43226.0, -3.6477)
    assert (p.B_r, p.C_r, p.D_r, p.E_r) == (4.579, 1.5237, 100862.0, -3.6477)
    assert (p.F_x_min, p.F_x_max, p.delta_f_min, p.delta_f_max) == (-211200.0, 105600.0, -0.7, 0.7)
    assert (p.v_x_min, p.v_x_max, p.v_y_min, p.v_y_max) == (10.0, 35.0, -2.0, 2.0)
    assert (p.gamma_min, p.gamma_max) == (-0.5, 0.5)


def test_heavy_truck_changes_only_the_mass() -> None:
    h = VehicleParams.heavy_truck()
    assert h.m == 18000.0
    assert h == VehicleParams(m=18000.0)
    with pytest.raises(AttributeError):
        h.m = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "field", "match"),
    [
        ({"m": -1}, "m", r"^m: expected a positive number, got -1$"),
        ({"m": -1.0}, "m", r"^m: expected a positive number, got -1\.0$"),
        ({"m": float("nan")}, "m", r"^m: expected a finite number, got nan$"),
        ({"m": "heavy"}, "m", r"^m: expected a number"),
        ({"I_z": 0.0}, "I_z", r"^I_z: expected a positive number"),
        ({"l_f": float("inf")}, "l_f", r"^l_f: expected a finite number"),
        ({"D_r": -5.0}, "D_r", r"^D_r: expected a positive number"),
        ({"E_f": float("nan")}, "E_f", r"^E_f: expected a finite number"),
        ({"v_x_min": 40.0}, "v_x_min", r"^v_x_min: must be smaller than v_x_max = 35\.0"),
        ({"v_x_min": 0.0}, "v_x_min", r"^v_x_min: expected a positive number, got 0\.0$"),
        ({"v_x_min": float("nan")}, "v_x_min", r"^v_x_min: expected a finite number"),
        ({"delta_f_max": -0.1}, "delta_f_max", r"^delta_f_max: expected a positive number"),
        ({"delta_f_min": 0.1}, "delta_f_min", r"^delta_f_min: expected a negative number"),
        ({"F_x_max": 0.0}, "F_x_max", r"^F_x_max: expected a positive number"),
        ({"v_y_min": float("nan")}, "v_y_min", r"^v_y_min: expected a finite number"),
        ({"gamma_max": -0.5}, "gamma_max", r"^gamma_max: expected a positive number"),
    ],
)
def test_invalid_parameters_name_the_field(kwargs: dict[str, Any], field: str, match: str) -> None:
    with pytest.raises(ParameterError, match=match) as info:
        VehicleParams(**kwargs)
    assert info.value.field == field
    assert isinstance(info.value, ValueError)


def test_step_arguments_are_checked() -> None:
    s = [0.0, 0.0, 0.0, 20.0, 0.0, 0.0]
    with pytest.raises(ParameterError, match=r"^dt:"):
        plant_step(s, [0.0, 0.0], 0.0, LIGHT)
    with pytest.raises(ParameterError, match=r"^n_substeps:"):
        plant_step(s, [0.0, 0.0], TAU2, LIGHT, n_substeps=0)
    with pytest.raises(ParameterError, match=r"^state\.v_x:"):
        plant_step([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0], TAU2, LIGHT)
    with pytest.raises(ParameterError, match=r"^n_substeps:"):
        casadi_discrete(LIGHT, TAU2, 0)


def test_importing_the_model_does_not_import_casadi() -> None:
    code = "import sys, controllers.vehicle; print('casadi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------------------------
# Known answers: straight driving
# ------------------------------------------------------------------------------------------


@BOTH
@pytest.mark.parametrize("psi0", [0.0, 0.7, -2.5])
def test_zero_steer_constant_speed_is_a_straight_line(p: VehicleParams, psi0: float) -> None:
    v, t = 20.0, 10.0
    s = _simulate(p, [0.0, 0.0, psi0, v, 0.0, 0.0], lambda s: [0.0, 0.0], t)
    assert s[0] == pytest.approx(v * t * math.cos(psi0), rel=1e-9, abs=1e-9)
    assert s[1] == pytest.approx(v * t * math.sin(psi0), rel=1e-9, abs=1e-9)
    assert s[2] == psi0
    assert s[3] == v
    assert s[4] == 0.0
    assert s[5] == 0.0


def test_pose_rates_rotate_body_velocity_into_the_global_frame() -> None:
    # Heading 90 deg: forward is +y, sliding left (v_y > 0) is -x.
    np.testing.assert_allclose(
        pose_rates(math.pi / 2, 20.0, 1.0, 0.1), [-1.0, 20.0, 0.1], atol=1e-12
    )
    np.testing.assert_allclose(pose_rates(0.0, 20.0, 1.0, -0.2), [20.0, 1.0, -0.2])


# ------------------------------------------------------------------------------------------
# Stability of straight driving
# ------------------------------------------------------------------------------------------


def _linear_single_track(p: VehicleParams, v: float) -> FloatArray:
    """Lateral (v_y, gamma) matrix of the linear single-track model, cornering stiffness BCD."""
    c_f, c_r = _cornering_stiffness(p)
    return np.array(
        [
            [-(c_f + c_r) / (p.m * v), -v - (p.l_f * c_f - p.l_r * c_r) / (p.m * v)],
            [
                -(p.l_f * c_f - p.l_r * c_r) / (p.I_z * v),
                -(p.l_f**2 * c_f + p.l_r**2 * c_r) / (p.I_z * v),
            ],
        ]
    )


@BOTH
@pytest.mark.parametrize("v", [10.0, 20.0, 35.0])
def test_straight_driving_is_stable(p: VehicleParams, v: float) -> None:
    A, B = linearise([v, 0.0, 0.0], [0.0, 0.0], p)
    assert A.shape == (3, 3) and B.shape == (3, 2)
    eig = np.linalg.eigvals(A[1:, 1:])
    assert np.all(eig.real < 0), eig
    # Known answer: at straight driving the Jacobian is the linear single-track model.
    np.testing.assert_allclose(A[1:, 1:], _linear_single_track(p, v), rtol=1e-12)
    np.testing.assert_allclose(A[0], 0.0, atol=1e-15)  # (2a) at gamma = v_y = 0
    np.testing.assert_allclose(A[1:, 0], 0.0, atol=1e-15)
    c_f, _ = _cornering_stiffness(p)
    np.testing.assert_allclose(
        B, [[1 / p.m, 0.0], [0.0, c_f / p.m], [0.0, p.l_f * c_f / p.I_z]], rtol=1e-12
    )


def test_linearise_matches_central_differences() -> None:
    x, u = np.array([17.0, 0.4, -0.1]), np.array([3000.0, 0.05])
    A, B = linearise(x, u, LIGHT)
    h = 1e-6
    A_fd = np.column_stack(
        [
            (dynamics(x + h * e, u, LIGHT) - dynamics(x - h * e, u, LIGHT)) / (2 * h)
            for e in np.eye(3)
        ]
    )
    steps = np.array([1.0, 1e-6])
    B_fd = np.column_stack(
        [
            (dynamics(x, u + s * e, LIGHT) - dynamics(x, u - s * e, LIGHT)) / (2 * s)
            for s, e in zip(steps, np.eye(2), strict=True)
        ]
    )
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-6)


@BOTH
def test_lateral_perturbation_decays_on_the_plant(p: VehicleParams) -> None:
    s = _simulate(p, [0.0, 0.0, 0.0, 20.0, 0.3, 0.05], lambda s: [0.0, 0.0], 6.0)
    assert abs(s[4]) < 1e-4
    assert abs(s[5]) < 1e-4
    assert s[3] == pytest.approx(20.0, abs=0.01)  # only v_y gamma feeds v_x (2a)


# ------------------------------------------------------------------------------------------
# Steady steer: a steady, understeering turn
# ------------------------------------------------------------------------------------------


def _understeer_gradient(p: VehicleParams) -> float:
    c_f, c_r = _cornering_stiffness(p)
    wheelbase = p.l_f + p.l_r
    return p.m / wheelbase * (p.l_r / c_f - p.l_f / c_r)


@BOTH
def test_understeer_gradient_is_positive(p: VehicleParams) -> None:
    assert _understeer_gradient(p) > 0


@BOTH
def test_steady_steer_gives_the_linear_single_track_turn(p: VehicleParams) -> None:
    delta = 0.01
    wheelbase = p.l_f + p.l_r
    K_us = _understeer_gradient(p)

    def hold_speed(s: FloatArray) -> list[float]:
        return [-p.m * s[4] * s[5], delta]  # F_x cancels v_y gamma in (2a)

    radii = []
    for v in (10.0, 20.0, 30.0):
        s = _simulate(p, [0.0, 0.0, 0.0, v, 0.0, 0.0], hold_speed, 29.0)
        s_end = _simulate(p, s, hold_speed, 1.0)
        # Converged: v_y and gamma constant, v_x held.
        assert s_end[4] == pytest.approx(s[4], rel=1e-9, abs=1e-12)
        assert s_end[5] == pytest.approx(s[5], rel=1e-9, abs=1e-12)
        assert s_end[3] == pytest.approx(v, rel=1e-4)
        assert s_end[5] > 0  # left steer, left turn
        # psi advances at gamma in the steady turn.
        assert s_end[2] - s[2] == pytest.approx(s_end[5] * 1.0, rel=1e-9)
        R = s_end[3] / s_end[5]
        R_linear = (wheelbase + K_us * s_end[3] ** 2) / delta
        assert R == pytest.approx(R_linear, rel=0.02)
        radii.append(R)
    assert radii[0] < radii[1] < radii[2]  # understeer: the radius grows with speed


# ------------------------------------------------------------------------------------------
# Tyre force
# ------------------------------------------------------------------------------------------

AXLES = [
    (LIGHT.B_f, LIGHT.C_f, LIGHT.D_f, LIGHT.E_f),
    (LIGHT.B_r, LIGHT.C_r, LIGHT.D_r, LIGHT.E_r),
]


@settings(max_examples=200, deadline=None)
@given(alpha=st.floats(-1.0, 1.0, allow_nan=False), axle=st.sampled_from(AXLES))
def test_tyre_force_is_odd_and_has_the_sign_of_the_slip(
    alpha: float, axle: tuple[float, float, float, float]
) -> None:
    F = magic_formula(alpha, *axle)
    assert magic_formula(-alpha, *axle) == -F
    assert abs(F) <= axle[2]
    if alpha > 0:
        assert F > 0
    elif alpha < 0:
        assert F < 0
    else:
        assert F == 0


@pytest.mark.parametrize("axle", AXLES, ids=["front", "rear"])
def test_tyre_force_peak_is_D(axle: tuple[float, float, float, float]) -> None:
    alpha = np.linspace(-1.0, 1.0, 400_001)
    F = magic_formula(alpha, *axle)
    D = axle[2]
    assert np.max(F) == pytest.approx(D, rel=1e-6)
    assert np.min(F) == pytest.approx(-D, rel=1e-6)
    # and the slope at 0 is the cornering stiffness B C D
    h = 1e-7
    slope = (magic_formula(h, *axle) - magic_formula(-h, *axle)) / (2 * h)
    assert slope == pytest.approx(axle[0] * axle[1] * D, rel=1e-6)


def test_tyre_forces_oppose_the_slip() -> None:
    p = LIGHT
    # Positive rear slip gives a positive rear force.
    assert magic_formula(0.05, p.B_r, p.C_r, p.D_r, p.E_r) > 0
    # Sliding left with no yaw: both slips negative, the total lateral force pushes right.
    alpha_f, alpha_r = slip_angles(20.0, 1.0, 0.0, 0.0, p)
    assert alpha_f == alpha_r == pytest.approx(-0.05)
    F_yf, F_yr = lateral_forces(20.0, 1.0, 0.0, 0.0, p)
    assert F_yf < 0 and F_yr < 0
    assert dynamics([20.0, 1.0, 0.0], [0.0, 0.0], p)[1] < 0
    # Steering left pushes the front to the left and yaws the truck counter-clockwise.
    F_yf, F_yr = lateral_forces(20.0, 0.0, 0.0, 0.02, p)
    assert F_yf > 0 and F_yr == 0
    assert dynamics([20.0, 0.0, 0.0], [0.0, 0.02], p)[2] > 0


def test_slip_angles_as_printed() -> None:
    p = LIGHT
    alpha_f, alpha_r = slip_angles(20.0, 0.4, 0.1, 0.05, p)
    assert alpha_f == pytest.approx(0.05 - (0.4 + 2.5 * 0.1) / 20.0)
    assert alpha_r == pytest.approx((1.5 * 0.1 - 0.4) / 20.0)


# ------------------------------------------------------------------------------------------
# Integrator
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("p", "dts"),
    [(LIGHT, (0.01, 0.005, 0.0025)), (HEAVY, (0.04, 0.02, 0.01))],
    ids=["m1800", "m18000"],
)
def test_rk4_converges_at_fourth_order(p: VehicleParams, dts: tuple[float, ...]) -> None:
    # Smooth autonomous manoeuvre: constant steer and traction from a perturbed state, 2 s.
    x0 = np.array([0.0, 0.0, 0.1, 15.0, 0.2, 0.05])
    u = np.array([p.m * 1.0, 0.02])
    t_end = 2.0
    ref = rk4_step(lambda z, w: plant_rhs(z, w, p), x0, u, t_end, n_substeps=20_000)
    errors = []
    for dt in dts:
        s = x0
        for _ in range(round(t_end / dt)):
            s = plant_step(s, u, dt, p, n_substeps=1)
        errors.append(np.max(np.abs(s - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), (errors, orders)


def _discrete_lateral_spectral_radius(p: VehicleParams, v: float, n_substeps: int) -> float:
    import casadi

    F = casadi_discrete(p, TAU2, n_substeps)
    x, u = casadi.SX.sym("x", 3), casadi.SX.sym("u", 2)
    J = casadi.Function("J", [x, u], [casadi.jacobian(F(x, u), x)])
    A_d = np.array(J([v, 0.0, 0.0], [0.0, 0.0]))
    return float(np.max(np.abs(np.linalg.eigvals(A_d[1:, 1:]))))


@BOTH
@pytest.mark.parametrize("v", [10.0, 20.0, 35.0])
def test_discrete_model_with_plant_substeps_is_stable(p: VehicleParams, v: float) -> None:
    assert _discrete_lateral_spectral_radius(p, v, n_substeps=4) < 1.0


def test_one_rk4_step_per_tau2_is_unstable_for_the_light_truck_at_low_speed() -> None:
    # Why the plant sub-steps: at 10 m/s and m = 1800 kg, h * lambda = 0.05 * -55.9 lies just
    # outside RK4's stability interval [-2.785, 0]; two sub-steps are enough.
    assert _discrete_lateral_spectral_radius(LIGHT, 10.0, n_substeps=1) > 1.0
    assert _discrete_lateral_spectral_radius(LIGHT, 10.0, n_substeps=2) < 1.0
    assert _discrete_lateral_spectral_radius(HEAVY, 10.0, n_substeps=1) < 1.0


def test_rk4_substeps_split_the_step() -> None:
    f = lambda x, u: -x + u  # noqa: E731
    x1 = rk4_step(f, np.array([1.0]), 0.5, 0.2, n_substeps=4)
    x = np.array([1.0])
    for _ in range(4):
        x = rk4_step(f, x, 0.5, 0.05)
    np.testing.assert_allclose(x1, x, rtol=1e-15)
    np.testing.assert_allclose(x1, 0.5 + 0.5 * np.exp(-0.2), rtol=1e-8)


@BOTH
def test_plant_step_fast_path_equals_generic_rk4(p: VehicleParams) -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        s = np.concatenate([rng.uniform(-100, 100, 2), rng.uniform(-3, 3, 1), _random_xhat(rng)])
        u = _random_uhat(rng, p)
        generic = rk4_step(lambda z, w: plant_rhs(z, w, p), s, u, TAU2, n_substeps=4)
        np.testing.assert_allclose(plant_step(s, u, TAU2, p), generic, rtol=1e-13, atol=1e-12)


def test_plant_step_batch_matches_single_states() -> None:
    rng = np.random.default_rng(4)
    S = np.vstack(
        [rng.uniform(-5, 5, (3, 7)), np.column_stack([_random_xhat(rng) for _ in range(7)])]
    )
    U = np.column_stack([_random_uhat(rng, LIGHT) for _ in range(7)])
    batch = plant_step(S, U, TAU2, LIGHT)
    assert batch.shape == (6, 7)
    for j in range(7):
        np.testing.assert_allclose(
            batch[:, j], plant_step(S[:, j], U[:, j], TAU2, LIGHT), rtol=1e-13
        )


def _random_plant_states(
    rng: np.random.Generator, p: VehicleParams, n: int
) -> list[tuple[FloatArray, FloatArray]]:
    """``n`` valid ``(state, uhat)`` pairs: any pose, speeds and inputs inside (7)-(8)."""
    return [
        (
            np.concatenate(
                [rng.uniform(-1000, 1000, 2), rng.uniform(-math.pi, math.pi, 1), _random_xhat(rng)]
            ),
            _random_uhat(rng, p),
        )
        for _ in range(n)
    ]


def _need_compiled(p: VehicleParams, dt: float, n_substeps: int) -> Any:
    if codegen.c_compiler() is None:
        pytest.skip("no C compiler: plant_step runs the Python-float path")
    fun = _plant_step_function(p, dt, n_substeps)
    assert fun.compiled  # a compiler was found: compiling must have worked
    return fun


@BOTH
@pytest.mark.parametrize("n_substeps", [1, 4])
@pytest.mark.parametrize("dt", [TAU2, 0.01])
def test_compiled_plant_step_equals_the_python_floats(
    p: VehicleParams, n_substeps: int, dt: float
) -> None:
    _need_compiled(p, dt, n_substeps)
    rng = np.random.default_rng(5)
    for s, u in _random_plant_states(rng, p, 200):
        got = plant_step(s, u, dt, p, n_substeps)
        expected = _plant_step_python(s, u, dt, p, n_substeps)
        assert got.shape == (6,) and got.dtype == np.float64
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_compiled_plant_step_returns_a_new_array() -> None:
    s = np.array([0.0, 0.0, 0.0, 20.0, 0.1, 0.02])
    first = plant_step(s, [1000.0, 0.01], TAU2, LIGHT)
    kept = first.copy()
    second = plant_step(first, [-5000.0, -0.02], TAU2, LIGHT)
    np.testing.assert_array_equal(first, kept)  # not overwritten by the next call
    assert second is not first and not np.shares_memory(first, second)
    np.testing.assert_array_equal(s, [0.0, 0.0, 0.0, 20.0, 0.1, 0.02])  # input untouched


def test_plant_step_function_is_cached_per_params_dt_and_substeps() -> None:
    fun = _plant_step_function(LIGHT, TAU2, 4)
    # Same key, an equal (not identical) parameters object: the same function.
    assert _plant_step_function(VehicleParams(), TAU2, 4) is fun
    assert vehicle_module._PLANT_STEPS[(LIGHT, TAU2, 4)] is fun
    plant_step([0.0, 0.0, 0.0, 20.0, 0.0, 0.0], [0.0, 0.0], TAU2, VehicleParams(), 4)
    assert vehicle_module._PLANT_STEPS[(LIGHT, TAU2, 4)] is fun  # not rebuilt
    # Any other key: another function.
    assert _plant_step_function(HEAVY, TAU2, 4) is not fun
    assert _plant_step_function(LIGHT, 0.01, 4) is not fun
    assert _plant_step_function(LIGHT, TAU2, 1) is not fun


def test_plant_step_single_state_checks_uhat() -> None:
    s = [0.0, 0.0, 0.0, 20.0, 0.0, 0.0]
    with pytest.raises(ValueError):
        plant_step(s, [0.0, 0.0, 0.0], TAU2, LIGHT)
    with pytest.raises(ValueError):
        plant_step(s, [0.0], TAU2, LIGHT)


def test_without_a_compiler_plant_step_runs_the_python_floats(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(codegen, "c_compiler", lambda: None)
    monkeypatch.setattr(codegen, "_warned", False)  # restored afterwards: logs once per session
    monkeypatch.setattr(vehicle_module, "_PLANT_STEPS", {})
    monkeypatch.setattr(vehicle_module, "_last_step", (None, None, None, None))
    rng = np.random.default_rng(6)
    for s, u in _random_plant_states(rng, HEAVY, 20):
        np.testing.assert_array_equal(
            plant_step(s, u, TAU2, HEAVY), _plant_step_python(s, u, TAU2, HEAVY, 4)
        )
    assert not vehicle_module._PLANT_STEPS[(HEAVY, TAU2, 4)].compiled  # interpreted casadi


# ------------------------------------------------------------------------------------------
# One source of truth: numpy, batched numpy and casadi agree
# ------------------------------------------------------------------------------------------


def _random_xhat(rng: np.random.Generator) -> FloatArray:
    return np.array([rng.uniform(10, 35), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5)])


def _random_uhat(rng: np.random.Generator, p: VehicleParams) -> FloatArray:
    return np.array([rng.uniform(p.F_x_min, p.F_x_max), rng.uniform(p.delta_f_min, p.delta_f_max)])


def _scale(v: FloatArray) -> float:
    return 1e-9 * max(1.0, float(np.max(np.abs(v))))


@BOTH
def test_casadi_dynamics_agrees_with_numpy(p: VehicleParams) -> None:
    f = casadi_dynamics(p)
    assert f.name() == "f"
    rng = np.random.default_rng(0)
    for _ in range(200):
        x, u = _random_xhat(rng), _random_uhat(rng, p)
        expected = dynamics(x, u, p)
        got = np.asarray(f(x, u)).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=_scale(expected))


@BOTH
@pytest.mark.parametrize("n_substeps", [1, 4])
def test_casadi_discrete_agrees_with_rk4(p: VehicleParams, n_substeps: int) -> None:
    F = casadi_discrete(p, TAU2, n_substeps)
    rng = np.random.default_rng(1)
    for _ in range(200):
        x, u = _random_xhat(rng), _random_uhat(rng, p)
        expected = rk4_step(lambda z, w: dynamics(z, w, p), x, u, TAU2, n_substeps)
        got = np.asarray(F(x, u)).ravel()
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=_scale(expected))


def test_casadi_symbols_flow_through_the_same_functions() -> None:
    import casadi

    assert isinstance(dynamics(casadi.SX.sym("x", 3), casadi.SX.sym("u", 2), LIGHT), casadi.SX)
    assert isinstance(magic_formula(casadi.MX.sym("a"), 1.0, 1.0, 1.0, 0.0), casadi.MX)
    # MX symbols through the 6-state plant: same numbers as numpy.
    s, w = casadi.MX.sym("s", 6), casadi.MX.sym("w", 2)
    rhs = casadi.Function("rhs", [s, w], [plant_rhs(s, w, LIGHT)])
    s0, u0 = np.array([1.0, 2.0, 0.3, 22.0, -0.4, 0.1]), np.array([-20000.0, 0.1])
    np.testing.assert_allclose(
        np.asarray(rhs(s0, u0)).ravel(), plant_rhs(s0, u0, LIGHT), rtol=1e-12
    )


@given(
    vx=st.floats(10, 35),
    vy=st.floats(-2, 2),
    g=st.floats(-0.5, 0.5),
    Fx=st.floats(LIGHT.F_x_min, LIGHT.F_x_max),
    d=st.floats(LIGHT.delta_f_min, LIGHT.delta_f_max),
)
@settings(max_examples=100, deadline=None)
def test_scalar_array_and_list_inputs_agree(
    vx: float, vy: float, g: float, Fx: float, d: float
) -> None:
    from_list = dynamics([vx, vy, g], [Fx, d], LIGHT)
    from_array = dynamics(np.array([vx, vy, g]), np.array([Fx, d]), LIGHT)
    from_np_scalars = dynamics([np.float64(vx), np.float64(vy), np.float64(g)], [Fx, d], LIGHT)
    batch = dynamics(
        np.array([[vx, 20.0], [vy, 0.0], [g, 0.0]]), np.array([[Fx, 0.0], [d, 0.0]]), LIGHT
    )
    assert from_list.shape == (3,)
    np.testing.assert_array_equal(from_list, from_array)
    np.testing.assert_array_equal(from_list, from_np_scalars)
    np.testing.assert_allclose(batch[:, 0], from_list, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(batch[:, 1], [0.0, 0.0, 0.0], atol=0.0)


def test_plant_rhs_stacks_pose_rates_on_dynamics() -> None:
    s = np.array([3.0, -2.0, 0.4, 18.0, 0.3, -0.05])
    u = np.array([5000.0, -0.03])
    np.testing.assert_allclose(
        plant_rhs(s, u, HEAVY),
        np.concatenate([pose_rates(0.4, 18.0, 0.3, -0.05), dynamics(s[3:], u, HEAVY)]),
        rtol=1e-15,
    )


def test_peak_slip_angle_is_the_argmax_of_the_magic_formula():
    from controllers.vehicle import peak_slip_angle

    p = VehicleParams()
    a = peak_slip_angle(p.B_f, p.C_f, p.D_f, p.E_f)
    assert a == pytest.approx(0.209, abs=1e-3)  # the README's figure
    grid = np.linspace(0.0, 1.5, 30001)
    assert abs(grid[np.argmax(magic_formula(grid, p.B_f, p.C_f, p.D_f, p.E_f))] - a) < 1e-4


@BOTH
@pytest.mark.parametrize("v", [2.0, 9.0, 20.0, 35.0])
@pytest.mark.parametrize("radius", [600.0, 250.0, -300.0])
def test_steady_sideslip_is_a_steady_turn_of_the_model(p: VehicleParams, v: float, radius: float
                                                       ) -> None:  # fmt: skip
    """vehicle.steady_sideslip: with gamma = v kappa there is a steer angle at which (2b) and
    (2c) both vanish (the Magic Formula inverted, not linearised), in both directions; and the
    lever is the slope of these turns in gamma, the linear single-track one at gamma = 0."""
    from scipy.optimize import brentq

    from controllers.vehicle import sideslip_lever, steady_sideslip

    kappa = 1.0 / radius
    gamma = v * kappa
    v_y = steady_sideslip(p, v, kappa)
    assert abs(p.m * v * gamma) < 0.9 * (p.D_f + p.D_r)  # a turn the tyres can hold
    delta = brentq(lambda d: float(dynamics([v, v_y, gamma], [0.0, d], p)[2]), -0.5, 0.5)
    rates = dynamics([v, v_y, gamma], [0.0, delta], p)
    assert abs(rates[1]) < 1e-9 and abs(rates[2]) < 1e-9
    h = 1e-6
    slope = (steady_sideslip(p, v, kappa + h / v) - steady_sideslip(p, v, kappa - h / v)) / (2 * h)
    assert float(sideslip_lever(p, v, gamma)) == pytest.approx(slope, rel=1e-5, abs=1e-8)
    stiffness = p.B_r * p.C_r * p.D_r
    linear = p.l_r - p.m * v * v * p.l_f / ((p.l_f + p.l_r) * stiffness)
    assert float(sideslip_lever(p, v)) == pytest.approx(linear, rel=1e-12)
    np.testing.assert_allclose(sideslip_lever(p, np.array([v, 2 * v])),
                               [linear, float(sideslip_lever(p, 2 * v))])  # fmt: skip


def test_sideslip_lever_changes_sign_where_the_rear_starts_to_slip() -> None:
    """The kinematic lever l_r at standstill, zero at sqrt(l_r L C_r / (m l_f)) (9.7 m/s for the
    default truck), -12.9 m at 30 m/s (the README's figure)."""
    from controllers.vehicle import sideslip_lever

    p = VehicleParams.default_truck()
    assert float(sideslip_lever(p, 0.0)) == pytest.approx(p.l_r)
    v0 = math.sqrt(p.l_r * (p.l_f + p.l_r) * p.B_r * p.C_r * p.D_r / (p.m * p.l_f))
    assert v0 == pytest.approx(9.7, abs=0.05)
    assert float(sideslip_lever(p, v0)) == pytest.approx(0.0, abs=1e-9)
    assert float(sideslip_lever(p, 30.0)) == pytest.approx(-12.9, abs=0.05)


@pytest.mark.parametrize(("v", "tau"), [(15.0, 0.43), (25.0, 0.20), (33.0, 0.14)])
def test_the_delayed_sideslip_is_a_path_the_model_can_follow(v: float, tau: float) -> None:
    """vehicle.sideslip_delay: into a 600 m curve whose curvature ramps up over 25 m, a truck
    whose centre of gravity keeps to the path (yaw rate ``v kappa - v_y_dot / v``) and slips
    sideways as the steady turn ``tau`` earlier needs, along the ramp, one steer angle for both
    (2b) and (2c): the yaw acceleration the angle that gives the needed ``v_y_dot`` leaves over
    is at most 2 % of what it is with the steady turn's sideslip of the moment. The README's
    delays."""
    from scipy.optimize import brentq

    from controllers.vehicle import sideslip_delay, steady_sideslip

    p = VehicleParams.default_truck()
    k_max, ramp = 1.0 / 600.0, 25.0 / v  # [1/m], [s]
    delay = sideslip_delay(p, v, 0.5 * v * k_max)
    assert delay == pytest.approx(tau, abs=0.005)
    h = 1e-3  # [s], central differences

    def kappa(t: float) -> float:
        return k_max * min(max(t / ramp, 0.0), 1.0)

    def yaw_left_over(lag: float) -> float:
        def v_y(t: float) -> float:
            return float(steady_sideslip(p, v, kappa(t - lag)))

        def gamma(t: float) -> float:
            return v * kappa(t) - (v_y(t + h) - v_y(t - h)) / (2 * h) / v

        worst = 0.0
        for t in np.linspace(lag + 0.1 * ramp, 0.9 * ramp, 7):  # inside the ramp, both ways
            x = [v, v_y(t), gamma(t)]
            need = ((v_y(t + h) - v_y(t - h)) / (2 * h), (gamma(t + h) - gamma(t - h)) / (2 * h))
            steer = brentq(lambda d, x=x, n=need[0]: float(dynamics(x, [0.0, d], p)[1]) - n,
                           -0.3, 0.3)  # fmt: skip
            worst = max(worst, abs(float(dynamics(x, [0.0, steer], p)[2]) - need[1]))
        return worst

    steady = yaw_left_over(0.0)
    assert steady > 0.01  # [rad/s^2]: the steady turn's sideslip is no path of the model
    assert yaw_left_over(delay) <= 0.02 * steady


def test_the_sideslip_delay_where_the_rear_does_not_slip_outwards() -> None:
    """0 at standstill and below 9.7 m/s (the lever >= 0), capped just above it."""
    from controllers.vehicle import SIDESLIP_DELAY_MAX, sideslip_delay

    p = VehicleParams.default_truck()
    assert sideslip_delay(p, 0.0) == 0.0 and sideslip_delay(p, 9.0) == 0.0
    assert sideslip_delay(p, 9.8) == SIDESLIP_DELAY_MAX == 1.0
    assert sideslip_delay(p, 12.0) == pytest.approx(0.82, abs=0.01)
    speeds = np.linspace(11.5, 35.0, 48)
    assert np.all(np.diff([sideslip_delay(p, v) for v in speeds]) < 0)  # falls with the speed


@pytest.mark.parametrize(
    ("B", "C", "E"),
    [
        (4.579, 1.5237, -3.6477),
        (10.0, 1.9, 0.97),
        (8.0, 1.3, 0.0),
        (6.0, 0.9, -1.0),
        (12.0, 1.6, 1.5),
    ],
)
def test_peak_slip_angle_solves_the_peak_condition(B: float, C: float, E: float) -> None:
    """C atan(phi(alpha)) = pi/2 at the peak (to the last bits); D does not move it."""
    from scipy.optimize import minimize_scalar

    from controllers.vehicle import peak_slip_angle

    a = peak_slip_angle(B, C, 1.0, E)
    assert peak_slip_angle(B, C, 1e5, E) == a
    numeric = minimize_scalar(lambda x: -float(magic_formula(x, B, C, 1.0, E)),
                              bounds=(0.0, math.pi / 2), method="bounded",
                              options={"xatol": 1e-12}).x  # fmt: skip
    assert abs(a - numeric) < 1e-7
    if C > 1.0 and E <= 1.0 and a < math.pi / 2:
        phi = (1.0 - E) * B * a + E * math.atan(B * a)
        assert C * math.atan(phi) == pytest.approx(math.pi / 2, rel=1e-14)
