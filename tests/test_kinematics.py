"""Tests of the kinematic error model (15)-(17) and the outer loop's parameters (Table III)."""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.errors import ParameterError
from controllers.kinematics import (
    A_matrix,
    B_matrix,
    OuterLoopParams,
    Spacing,
    SpacingPolicy,
    error_rates,
    error_state,
    kinematic_input,
    lpv_coefficients,
    lpv_vertices,
    reference_from_input,
)

TAU1 = 0.5  # outer-loop period [s] (Table III)

finite_floats = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
speeds = st.floats(min_value=0.0, max_value=40.0, allow_nan=False)
vec3 = st.tuples(finite_floats, finite_floats, finite_floats).map(np.array)


# --- OuterLoopParams: Table III and validation -------------------------------------------------


def test_defaults_are_table_iii_with_the_e_x_min_sign_fix() -> None:
    p = OuterLoopParams()
    assert p.tau1 == 0.5
    assert p.h == 14
    assert p.Q == (1.0, 15.0, 20.0)
    assert p.R == (1.0, 2.0, 4.0)
    assert p.e_x_s == 0.5
    assert p.e_y_s == 0.05
    assert p.e_x_min == -5.0  # Table III prints +5 m: a sign slip (DESIGN.md §6)
    assert p.e_x_max == 20.1
    assert p.e_y_min == (-2.0, -4.0, -6.0)
    assert p.e_y_max == (2.0, 4.0, 6.0)
    assert (p.e_psi_min, p.e_psi_max) == (-0.5, 0.5)
    assert p.u_min == (-25.0, -2.0, -0.5)
    assert p.u_max == (25.0, 2.0, 0.5)
    assert p.du_min == (-2.5, -1.0, -0.5)
    assert p.du_max == (5.0, 1.0, 0.5)
    assert p.n_centrelines == 3


def test_state_bounds_per_centreline_and_their_intersection() -> None:
    p = OuterLoopParams()
    lo, hi = p.state_bounds(2)
    np.testing.assert_array_equal(lo, [-5.0, -6.0, -0.5])
    np.testing.assert_array_equal(hi, [20.1, 6.0, 0.5])
    lo, hi = p.state_bounds(None)
    np.testing.assert_array_equal(lo, [-5.0, -2.0, -0.5])
    np.testing.assert_array_equal(hi, [20.1, 2.0, 0.5])
    with pytest.raises(ParameterError, match=r"^centreline") as info:
        p.state_bounds(3)
    assert info.value.field == "centreline"


def test_switching_set_20() -> None:
    p = OuterLoopParams()
    assert p.in_switching_set(np.array([0.5, -0.05, 0.4]))
    assert not p.in_switching_set(np.array([0.51, 0.0, 0.0]))
    assert not p.in_switching_set(np.array([0.0, 0.06, 0.0]))


INVALID: list[tuple[dict[str, Any], str]] = [
    ({"Q": (math.nan, 15.0, 20.0)}, "Q[0]"),
    ({"Q": (1.0, 15.0)}, "Q"),
    ({"R": (1.0, -2.0, 4.0)}, "R[1]"),
    ({"R": (1.0, 2.0, 0.0)}, "R[2]"),
    ({"h": 0}, "h"),
    ({"h": 2.5}, "h"),
    ({"tau1": 0.0}, "tau1"),
    ({"tau1": math.inf}, "tau1"),
    ({"e_x_min": 25.0}, "e_x_min"),  # e_x_min >= e_x_max
    ({"e_x_min": 20.1}, "e_x_min"),
    ({"e_x_min": 5.0}, "e_x_min"),  # Table III as printed: 0 not inside [5, 20.1]
    ({"u_min": (1.0, -2.0, -0.5)}, "u_min[0]"),  # u bounds not containing 0
    ({"u_max": (25.0, -0.1, 0.5)}, "u_max[1]"),
    ({"du_max": (-1.0, 1.0, 0.5)}, "du_max[0]"),  # du_max < 0
    ({"du_min": (-2.5, -1.0, 0.1)}, "du_min[2]"),
    ({"e_x_s": 25.0}, "e_x_s"),  # larger than e_x_max: violates (25)
    ({"e_x_s": 6.0}, "e_x_s"),  # -e_x_s below e_x_min: violates (25)
    ({"e_y_s": 2.5}, "e_y_s"),
    ({"e_y_min": (-2.0, -4.0)}, "e_y_min"),  # mismatched e_y_min / e_y_max lengths
    ({"e_y_min": (), "e_y_max": ()}, "e_y_min"),
    ({"e_y_min": (-2.0, 4.5, -6.0)}, "e_y_min[1]"),
    ({"e_psi_max": 0.0}, "e_psi_max"),
    ({"slack_weight": -1.0}, "slack_weight"),
]


@pytest.mark.parametrize(("changes", "field"), INVALID, ids=[f for _, f in INVALID])
def test_invalid_parameters_raise_naming_the_field(changes: dict[str, Any], field: str) -> None:
    with pytest.raises(ParameterError, match="^" + re.escape(field)) as info:
        OuterLoopParams(**changes)
    assert info.value.field == field
    assert isinstance(info.value, ValueError)


def test_spacing_validation() -> None:
    with pytest.raises(ParameterError, match=r"^d0") as info:
        Spacing(d0=0.0)
    assert info.value.field == "d0"
    with pytest.raises(ParameterError, match=r"^time_headway"):
        Spacing(time_headway=-0.1)
    with pytest.raises(ParameterError, match=r"^policy"):
        Spacing(policy="constant-spacing")  # type: ignore[arg-type]


# --- LPV model (17) --------------------------------------------------------------------------


def test_lpv_coefficients_structure() -> None:
    A0, A1, B = lpv_coefficients(TAU1)
    np.testing.assert_array_equal(A0, np.eye(3))
    np.testing.assert_array_equal(A1 @ A1, np.zeros((3, 3)))  # nilpotent
    expected_A1 = np.zeros((3, 3))
    expected_A1[1, 2] = TAU1
    np.testing.assert_array_equal(A1, expected_A1)
    np.testing.assert_array_equal(B, np.diag([TAU1, -TAU1, TAU1]))
    np.testing.assert_array_equal(B_matrix(TAU1), B)
    a_min, a_max = lpv_vertices(TAU1, 10.0, 35.0)
    np.testing.assert_array_equal(a_min, A_matrix(10.0, TAU1))
    np.testing.assert_array_equal(a_max, A_matrix(35.0, TAU1))


@given(v=speeds, w=speeds, lam=st.floats(0.0, 1.0))
def test_A_is_affine_in_v(v: float, w: float, lam: float) -> None:
    mix = A_matrix(lam * v + (1 - lam) * w, TAU1)
    np.testing.assert_allclose(
        mix, lam * A_matrix(v, TAU1) + (1 - lam) * A_matrix(w, TAU1), atol=1e-12
    )


@pytest.mark.parametrize("v", [0.0, 10.0, 22.5, 35.0])
def test_powers_of_A_are_affine(v: float) -> None:
    A0, A1, _ = lpv_coefficients(TAU1)
    for t in range(16):
        np.testing.assert_allclose(
            np.linalg.matrix_power(A_matrix(v, TAU1), t), A0 + t * v * A1, rtol=0, atol=1e-12
        )


@settings(max_examples=200)
@given(x=vec3, u=vec3, v=speeds, tau=st.floats(0.01, 1.0))
def test_17_is_the_euler_discretisation_of_15(
    x: np.ndarray, u: np.ndarray, v: float, tau: float
) -> None:
    x_next = A_matrix(v, tau) @ x + B_matrix(tau) @ u
    np.testing.assert_allclose(x_next, x + tau * error_rates(x, v, u), rtol=1e-12, atol=1e-9)


# --- Sign conventions: the initial values of Section V.A ----------------------------------------


def _initial_values(
    leader: dict[str, float], follower: dict[str, float], d0: float = 20.0
) -> tuple[np.ndarray, np.ndarray]:
    d_des = Spacing(SpacingPolicy.CONSTANT_SPACING, d0=d0).desired_distance(follower["v"])
    x = error_state(
        leader["p_x"], follower["p_x"], d_des, leader["p_y"], follower["p_y"], 0.0, follower["psi"]
    )
    u = kinematic_input(leader["v"], follower["v"], follower["v_y"], 0.0, follower["gamma"])
    return x, u


LEADER = {"p_x": 95.0, "p_y": 0.0, "v": 15.0}  # V0 in both cases, on the line p_y = 0, psi 0


def test_case_1_initial_values() -> None:
    follower = {"p_x": 70.0, "p_y": -0.8, "psi": 0.2, "v": 12.0, "v_y": -0.2, "gamma": -0.01}
    x, u = _initial_values(LEADER, follower)
    np.testing.assert_allclose(x, [5.0, 0.8, -0.2], atol=1e-12)
    np.testing.assert_allclose(u, [3.0, -0.2, 0.01], atol=1e-12)


def test_case_2_initial_values() -> None:
    follower = {"p_x": 40.0, "p_y": 0.7, "psi": 0.02, "v": 25.0, "v_y": -0.8, "gamma": 0.02}
    x, u = _initial_values(LEADER, follower)
    np.testing.assert_allclose(x, [35.0, -0.7, -0.02], atol=1e-12)
    np.testing.assert_allclose(u, [-10.0, -0.8, -0.02], atol=1e-12)


@pytest.mark.parametrize("v_y", [0.0, 0.3, -0.4])
def test_lateral_error_sign_and_rate_match_the_geometry(v_y: float) -> None:
    """A truck left of the line (y axis to the left) moving with heading psi > 0 on a straight road.

    ``e_y = line - p_y < 0``; its rate (15) ``v e_psi - v_y`` matches the finite difference of
    ``e_y`` along the truck's straight-line motion (to first order in psi).
    """
    line, p_y0, psi, v = 0.0, 0.6, 0.01, 20.0
    x0 = error_state(0.0, 0.0, 0.0, line, p_y0, 0.0, psi)
    assert x0[1] < 0  # left of the line
    assert x0[2] < 0  # heading to the left of the road's direction

    def p_y(t: float) -> float:  # body-frame velocity (v, v_y) rotated by psi
        return p_y0 + t * (v * math.sin(psi) + v_y * math.cos(psi))

    dt = 1e-3
    e_y = [error_state(0.0, 0.0, 0.0, line, p_y(t), 0.0, psi)[1] for t in (0.0, dt)]
    finite_difference = (e_y[1] - e_y[0]) / dt
    rate = error_rates(x0, v, np.array([0.0, v_y, 0.0]))[1]
    assert rate == pytest.approx(v * x0[2] - v_y)
    # (15) is linear in psi: the exact rate differs by v (psi - sin psi) + v_y (1 - cos psi).
    assert finite_difference == pytest.approx(rate, abs=0.1 * v * psi**2)
    if v_y >= 0:
        assert finite_difference < 0  # drifting further left: e_y more negative


# --- Spacing (9), (10) and the reference (33) -------------------------------------------------


def test_spacing_policies_9_and_10() -> None:
    cs = Spacing(SpacingPolicy.CONSTANT_SPACING, d0=20.0, time_headway=0.8)
    assert cs.desired_distance(25.0) == 20.0
    assert cs.desired_distance(25.0, positions_apart=2) == 40.0  # (9): (i - j) d0
    cth = Spacing(SpacingPolicy.CONSTANT_TIME_HEADWAY, d0=20.0, time_headway=0.8)
    assert cth.desired_distance(25.0) == pytest.approx(0.8 * 25.0 + 20.0)  # (10)
    # (14) applies (i - j) to the whole per-gap distance (kinematics module docstring)
    assert cth.desired_distance(25.0, positions_apart=2) == pytest.approx(2 * (20.0 + 20.0))
    assert cth.desired_distance(0.0) == 20.0


@given(
    v_pred=speeds,
    v=speeds,
    v_y=st.floats(-3.0, 3.0),
    gamma_des=st.floats(-0.5, 0.5),
    gamma=st.floats(-0.5, 0.5),
)
def test_reference_33_inverts_the_input_16(
    v_pred: float, v: float, v_y: float, gamma_des: float, gamma: float
) -> None:
    u = kinematic_input(v_pred, v, v_y, gamma_des, gamma)
    np.testing.assert_allclose(
        reference_from_input(u, v_pred, gamma_des), [v, v_y, gamma], atol=1e-12
    )


def test_reference_of_a_sequence_keeps_its_shape() -> None:
    u = np.array([[3.0, -0.2, 0.01], [2.0, 0.1, 0.0], [0.0, 0.0, -0.02]])
    ref = reference_from_input(u, 15.0, 0.05)
    assert ref.shape == (3, 3)
    np.testing.assert_allclose(ref[:, 0], 15.0 - u[:, 0])
    np.testing.assert_allclose(ref[:, 1], u[:, 1])
    np.testing.assert_allclose(ref[:, 2], 0.05 - u[:, 2])


def test_params_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        OuterLoopParams().h = 3  # type: ignore[misc]
