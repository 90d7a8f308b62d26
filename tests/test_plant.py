"""The truck plant (controllers.plant): the model equations plus actuators, resistances, friction."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.plant import TruckPlant
from controllers.vehicle import VehicleParams, lateral_forces, plant_step, steady_sideslip

TAU2 = 0.05
TRUCK = VehicleParams.default_truck()


@pytest.fixture(scope="module")
def plant() -> TruckPlant:
    return TruckPlant(TRUCK, TAU2)


def run(plant: TruckPlant, state: np.ndarray, command, steps: int) -> np.ndarray:
    out = [state]
    for _ in range(steps):
        out.append(plant.step(out[-1], command))
    return np.array(out)


def test_paper_preset_is_the_model_itself():
    """Ideal actuators, no resistance, no ellipse: the 6-state plant step of vehicle.py exactly."""
    p = VehicleParams.preset("paper-table-ii")
    plant = TruckPlant(p, TAU2)
    s8 = np.array([0.0, 0.0, 0.0, 20.0, 0.1, 0.01, 0.0, 0.0])
    s6 = s8[:6].copy()
    for i in range(60):
        u = [3000.0 * np.sin(i / 5), 0.02 * np.cos(i / 7)]
        s8, s6 = plant.step(s8, u), plant_step(s6, u, TAU2, p, 4)
        np.testing.assert_allclose(s8[:6], s6, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s8[6:], u)


def test_holding_speed_needs_the_resistance(plant):
    s = run(plant, plant.initial_state(0, 0, 0, 20.0), [TRUCK.resistance(20.0), 0.0], 200)
    assert abs(s[-1, 3] - 20.0) < 1e-6
    coast = run(plant, plant.initial_state(0, 0, 0, 20.0), [0.0, 0.0], 200)
    # rolling resistance and drag: about 0.13 m/s^2 at 20 m/s for 18 t
    a = (coast[-1, 3] - 20.0) / 10.0
    assert -0.16 < a < -0.10


def test_full_braking_within_brakes_and_lag_and_stops_without_reversing(plant):
    s = run(plant, plant.initial_state(0, 0, 0, 20.0), [-1e6, 0.0], 300)
    a = np.diff(s[:, 3]) / TAU2
    assert a.min() >= -TRUCK.F_x_min / -TRUCK.m - 0.3  # about 6.4 m/s^2, never more
    assert a[0] > -1.0  # the brake builds up: lag and rate limit
    jerk = np.diff(a[:40]) / TAU2
    assert jerk.min() > -TRUCK.F_x_rate_max / TRUCK.m - 1e-6
    assert s[-1, 3] == pytest.approx(0.0, abs=1e-6)
    assert (s[:, 3] >= 0).all()
    assert np.all(np.diff(s[150:, 0]) >= -1e-12)  # stopped, and stays stopped


def test_drive_is_power_limited(plant):
    s = run(plant, plant.initial_state(0, 0, 0, 25.0), [1e6, 0.0], 200)
    a = np.diff(s[-50:, 3]).mean() / TAU2
    expected = (TRUCK.engine_power / s[-25, 3] - TRUCK.resistance(s[-25, 3])) / TRUCK.m
    assert a == pytest.approx(expected, rel=0.05)
    assert a < 0.4  # a loaded truck on a highway
    start = run(plant, plant.initial_state(0, 0, 0, 0.0), [1e6, 0.0], 100)
    assert start[-1, 3] > 5.0  # drives off from standstill


def test_steering_rate_limit(plant):
    s = run(plant, plant.initial_state(0, 0, 0, 20.0), [TRUCK.resistance(20.0), 0.3], 40)
    rate = np.diff(s[:, 7]) / TAU2
    assert rate.max() <= TRUCK.delta_f_rate_max + 1e-9
    assert s[-1, 7] == pytest.approx(0.3, abs=1e-3)


def test_friction_ellipse_takes_lateral_force_when_braking(plant):
    """The same steer gives less yaw rate while braking hard: tyres share their friction."""
    free = run(plant, plant.initial_state(0, 0, 0, 20.0), [TRUCK.resistance(20.0), 0.02], 20)
    braking = run(plant, plant.initial_state(0, 0, 0, 20.0), [-1e6, 0.02], 20)
    assert braking[-1, 5] < 0.85 * free[-1, 5]
    F_yf, _ = lateral_forces(20.0, 0.0, 0.0, 0.3, TRUCK)  # beyond the peak slip
    assert F_yf <= TRUCK.D_f + 1e-9


def test_low_speed_is_kinematic(plant):
    """Below v_blend the truck turns as a kinematic bicycle: gamma = v tan(delta) / L."""
    s = plant.initial_state(0, 0, 0, 1.0)
    s[7] = 0.2
    s = run(plant, s, [TRUCK.resistance(1.0), 0.2], 60)
    L = TRUCK.l_f + TRUCK.l_r
    assert s[-1, 5] == pytest.approx(s[-1, 3] * np.tan(0.2) / L, rel=1e-3)
    assert np.isfinite(s).all()


def test_steady_sideslip_matches_the_plants_steady_turn(plant):
    """vehicle.steady_sideslip against the plant settled in a turn (the README's 0.4 m/s)."""
    v = 25.0
    s = plant.initial_state(0, 0, 0, v)
    for _ in range(400):  # steer into a turn of about 500 m and let it settle
        s = plant.step(s, (TRUCK.resistance(v) + 300.0, 0.016))
    kappa = s[5] / s[3]
    assert 450.0 < 1.0 / kappa < 550.0
    expected = steady_sideslip(TRUCK, s[3], kappa)
    assert s[4] == pytest.approx(expected, rel=0.05)
    assert -0.5 < expected < -0.3


def test_default_truck_speed_figures():
    """The README's figures of the default truck: 0.5 m/s^2 left at 20 m/s, top speed 39 m/s."""
    from scipy.optimize import brentq

    assert 0.45 < TRUCK.net_drive_force(20.0) / TRUCK.m < 0.6
    top = brentq(TRUCK.net_drive_force, 20.0, 60.0)
    assert 38.5 < top < 40.0 and top > TRUCK.v_x_max
