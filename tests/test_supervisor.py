"""The supervisor (controllers.supervisor) and the injected faults (controllers.plant)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controllers.errors import ParameterError
from controllers.plant import FaultInjector, PlantFault, TruckPlant
from controllers.supervisor import FaultMonitor, FaultParams, TruckReading, braking_profile
from controllers.vehicle import VehicleParams, peak_slip_angle

TRUCK = VehicleParams.default_truck()
DT = 0.05
HEALTHY = TruckReading(v_x=20.0, v_y=0.0, gamma=0.0, heading_error=0.0, e_y=0.0,
                       e_y_bounds=(-3.0, 3.0), actuators=None)  # fmt: skip


@pytest.fixture(scope="module")
def plant() -> TruckPlant:
    return TruckPlant(TRUCK, DT)


def commands(n: int) -> list[tuple[float, float]]:
    """Forces from full braking to beyond the engine, steering steps at the rate limit."""
    out = []
    for i in range(n):
        F = 60e3 * math.sin(i / 15.0) - 30e3 * (i % 97 < 20)  # [N]: saturates drive and brakes
        delta = 0.05 * math.copysign(1.0, math.sin(i / 11.0)) * (i % 53 < 30)  # [rad]
        out.append((F, delta))
    return out


def drive(
    plant: TruckPlant,
    monitor: FaultMonitor,
    cmds: list[tuple[float, float]],
    injector: FaultInjector | None = None,
) -> tuple[str, float | None]:
    """Closed loop of plant and monitor; the first fault and its time [s]."""
    x = plant.initial_state(0.0, 0.0, 0.0, 20.0)
    for i, u in enumerate(cmds):
        t = i * DT
        r = replace(HEALTHY, v_x=float(x[3]), actuators=(float(x[6]), float(x[7])))
        why = monitor.check("T", r)
        if why:
            return why, t
        monitor.commanded("T", u, float(x[3]))
        if injector is not None:
            x, u, _ = injector.apply("T", t, x, u)
        x = plant.step(x, u)
        x[4] = x[5] = 0.0  # keep the body straight: only the actuators are under test
    return "", None


def test_healthy_actuators_are_never_a_fault(plant):
    """Over commands that saturate drive, brakes and the steering rate, the twin of the actuator
    law follows the plant's actuators: no fault, even with thresholds ten times tighter."""
    tight = FaultParams(force_deviation=0.1, steer_deviation=0.002, deviation_time=0.1)
    for params in (FaultParams(), tight):
        assert drive(plant, FaultMonitor(TRUCK, params, DT), commands(1200)) == ("", None)


@pytest.mark.parametrize(
    ("actuator", "mode", "expected"),
    [("drive", "lost", "drive/brake force"), ("brakes", "lost", "drive/brake force"),
     ("steering", "stuck", "steering angle")],
)  # fmt: skip
def test_a_failed_actuator_is_found_when_it_is_needed(plant, actuator, mode, expected):
    fault = PlantFault("T", 2.0, "actuator", actuator=actuator, mode=mode)
    why, t = drive(plant, FaultMonitor(TRUCK, FaultParams(), DT), commands(1200),
                   FaultInjector((fault,)))  # fmt: skip
    assert why.startswith(expected), why
    assert t is not None and 2.0 + 0.5 <= t < 12.0


def test_injector_yaw_impulse_once_and_actuator_laws():
    x = np.array([0, 0, 0, 20.0, 0, 0.01, 5e3, 0.02])
    inj = FaultInjector((PlantFault("T", 1.0, "yaw-disturbance", yaw_rate=0.3),
                         PlantFault("T", 1.0, "actuator", actuator="drive", mode="stuck"),
                         PlantFault("T", 1.0, "actuator", actuator="steering", mode="lost")))  # fmt: skip
    x0, u, new = inj.apply("T", 0.95, x, (1e4, 0.1))
    assert new == [] and u == (1e4, 0.1) and x0 is x
    x1, u, new = inj.apply("T", 1.0, x, (1e4, 0.1))
    assert len(new) == 3 and x1[5] == pytest.approx(0.31) and x[5] == 0.01
    assert u == (5e3, 0.0)  # the drive holds 5 kN, the wheels go straight
    _, u, new = inj.apply("T", 1.05, x1, (-2e4, 0.1))
    assert new == [] and u == (5e3 - 2e4, 0.0)  # the brakes still add their part
    _, u, _ = FaultInjector((PlantFault("T", 0.0, "actuator", actuator="brakes",
                                        mode="lost"),)).apply("T", 0.0, x, (-2e4, 0.1))  # fmt: skip
    assert u == (0.0, 0.1)
    assert inj.apply("U", 2.0, x, (1.0, 2.0))[1] == (1.0, 2.0)  # another truck


@pytest.mark.parametrize(
    ("change", "expected"),
    [({"heading_error": 0.4}, "heading error +0.40 rad"),
     ({"heading_error": 0.4, "v_x": 2.0}, ""),  # too slow for heading and slip
     ({"e_y": 3.6}, "body 0.60 m beyond the road's edge"),
     ({"e_y": -3.4}, ""),
     ({"gamma": 2.0}, "front slip angle"),  # -l_f gamma / v_x = -0.25 rad, peak 0.21 rad
     ({"v_y": math.nan}, "state not finite")],
)  # fmt: skip
def test_envelope_checks(change, expected):
    why = FaultMonitor(TRUCK, FaultParams(), DT).check("T", replace(HEALTHY, **change))
    assert why.startswith(expected) if expected else why == ""


def test_slip_beyond_the_peak_is_the_threshold():
    peak = peak_slip_angle(TRUCK.B_r, TRUCK.C_r, TRUCK.D_r, TRUCK.E_r)
    mon = FaultMonitor(TRUCK, FaultParams(), DT)
    for v_y, fault in ((-0.98 * peak * 20.0, False), (-1.02 * peak * 20.0, True)):
        # a pure sideslip: alpha_r = -v_y / v_x (5b), alpha_f = -v_y / v_x too
        why = mon.check("T", replace(HEALTHY, v_y=v_y))
        assert bool(why) is fault, why


def test_repeated_solver_failures():
    mon = FaultMonitor(TRUCK, FaultParams(solver_failures=3), DT)
    failing = replace(HEALTHY, solver_failed=True)
    assert [mon.check("T", r) for r in (failing, failing, HEALTHY, failing, failing)] == [""] * 5
    assert mon.check("T", failing) == "3 consecutive solver failures"


def test_braking_profile_is_a_jerk_limited_stop():
    v0, d, j = 20.0, 2.0, 2.5
    t = np.arange(0.0, 15.0, 0.01)
    v = braking_profile(v0, d, j, t)
    a = np.diff(v) / 0.01
    assert v[0] == v0 and np.all(np.diff(v) <= 1e-12)
    assert a.min() >= -d - 1e-9
    assert np.diff(a).min() / 0.01 >= -j - 1e-6  # the deceleration rises at the jerk limit
    t_stop = v0 / d + d / (2 * j)  # the ramp loses d^2 / (2 j) less than a step would
    assert v[t < t_stop - 0.02].min() > 0 and np.all(v[t > t_stop + 0.02] == 0.0)


def test_params_are_checked():
    with pytest.raises(ParameterError, match="release_heading"):
        FaultParams(heading_max=0.5, release_heading=0.4)
    with pytest.raises(ParameterError, match="mrm_deceleration"):
        FaultParams(mrm_deceleration=0.0)
    with pytest.raises(ParameterError, match="mode"):
        PlantFault("T", 0.0, "actuator", actuator="drive", mode="broken")
    with pytest.raises(ParameterError, match="yaw_rate"):
        PlantFault("T", 0.0, "yaw-disturbance")
