"""The two loops together on the plant (no SUMO): spacing, lateral errors, increments."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controllers.coordinator import CoordinatorParams
from controllers.dmpc import OuterStatus, interpolate_inputs
from controllers.kinematics import Spacing, SpacingPolicy
from controllers.nmpc import InnerLoopParams, InnerStatus
from controllers.topology import Topology, TopologyParams
from controllers.vehicle import VehicleParams
from platoon_cosim.plant_world import PlatoonConfig, SpeedProfile, simulate_platoon

#: The leader of the issue: 20 -> 25 -> 18 m/s, 1 m/s^2 at most.
PROFILE = SpeedProfile(
    t=(0.0, 10.0, 15.0, 40.0, 47.0, 80.0), v=(20.0, 20.0, 25.0, 25.0, 18.0, 18.0)
)


def test_profile_is_bounded_in_acceleration():
    assert PROFILE.max_acceleration() == pytest.approx(1.0)


@pytest.fixture(
    scope="module", params=[VehicleParams(), VehicleParams.heavy_truck()], ids=["1.8t", "18t"]
)
def run(request):
    cfg = PlatoonConfig(
        n_followers=3,
        controller=CoordinatorParams(vehicle=request.param),
        leader=PROFILE,
        initial_offset=(2.0, 0.3, 0.0),
    )
    return cfg, simulate_platoon(cfg, 80.0)


def errors(r):
    return np.stack([r.error[v] for v in sorted(r.error)], axis=1)  # (n, N, 3)


def test_spacing_errors_below_half_a_metre_after_settling(run):
    cfg, r = run
    e = errors(r)
    settled = (r.t > 20.0) & (r.t < 40.0) | (r.t > 60.0)
    assert np.abs(e[settled, :, 0]).max() < 0.5
    assert np.abs(e[r.t > 60.0, :, 0]).max() < 1e-2
    assert np.abs(e[r.t > 20.0, :, 1]).max() < cfg.controller.outer.e_y_s  # lateral, (20)
    for x in r.state.values():
        assert x[-1, 3] == pytest.approx(18.0, abs=1e-3)  # consensus in speed


def test_increment_bounds_never_violated(run):
    cfg, r = run
    assert r.increment_excess(cfg.controller.outer) <= 1e-7
    assert all(s is OuterStatus.OPTIMAL for row in r.outer_status.values() for s in row)
    assert all(s is InnerStatus.OPTIMAL for row in r.inner_status.values() for s in row)


def test_no_collision_and_order_kept(run):
    _, r = run
    x = np.stack([r.state[f"V{i}"][:, 0] for i in range(4)], axis=1)
    assert np.all(np.diff(x, axis=1) < -10.0)  # (19), with room to spare


def test_constant_time_headway():
    spacing = Spacing(SpacingPolicy.CONSTANT_TIME_HEADWAY, 10.0, 0.8)
    cfg = PlatoonConfig(
        n_followers=2, leader=PROFILE, controller=CoordinatorParams(spacing=spacing)
    )
    r = simulate_platoon(cfg, 80.0)
    assert np.abs(errors(r)[r.t > 60.0, :, 0]).max() < 0.05
    assert r.increment_excess(cfg.controller.outer) <= 1e-7


def test_table_iii_gamma_x_loses_the_heading():
    """Why the default Gamma_x differs from Table III (README): with (3e5, 5e7, 1.5e6) the inner
    loop tracks v_y and gives up the yaw rate, and the pair of loops loses the lateral motion."""
    inner = dataclasses.replace(InnerLoopParams(), Gamma_x=(3.0e5, 5.0e7, 1.5e6))
    cfg = PlatoonConfig(
        n_followers=1, controller=CoordinatorParams(inner=inner), initial_offset=(0.0, 0.3, 0.0)
    )
    r = simulate_platoon(cfg, 20.0)  # no exception: a configuration error would not pass
    e_y = np.abs(r.error["V1"][:, 1])
    assert e_y.max() > 1.0  # lost: 123 m off its line measured, from 1.75 s on
    assert e_y[r.t < 1.0].max() < 0.5  # it started on its line (0.3 m off)


def test_start_interpolation_would_shift_the_input():
    """The centred knots give each outer interval the average input that (17) assumed."""
    u = np.array([[1.0, 0.0, 0.2], [-1.0, 0.0, -0.2], [0.5, 0.0, 0.1]])
    fine = interpolate_inputs(u, 0.5, 0.05)
    means = fine.reshape(3, 10, 3).mean(axis=1)
    assert np.abs(means[0] - u[0]).max() < 0.35 * np.abs(u[1] - u[0]).max()


@pytest.mark.parametrize("topology", list(Topology), ids=[t.value for t in Topology])
def test_topologies_on_the_plant(topology):
    """PF, PLF and TPF with the neighbour cost (38): all settle, no increment violated."""
    cfg = PlatoonConfig(
        n_followers=3,
        leader=PROFILE,
        initial_offset=(3.0, 0.3, 0.0),
        controller=CoordinatorParams(topology=TopologyParams(topology)),
    )
    r = simulate_platoon(cfg, 80.0)
    e = errors(r)
    assert np.abs(e[r.t > 60.0, :, 0]).max() < 1e-2
    assert np.abs(e[r.t > 20.0, :, 1]).max() < cfg.controller.outer.e_y_s
    assert r.increment_excess(cfg.controller.outer) <= 1e-7


def test_remark_6_weights_are_checked():
    from controllers.errors import ParameterError

    with pytest.raises(ParameterError, match=r"^F"):
        CoordinatorParams(
            topology=TopologyParams(Topology.TWO_PREDECESSOR_FOLLOWING, F=(1.0, 1.0, 1.0))
        )


def test_speed_reference_within_the_trucks_reach():
    """hierarchical.within_reach: unchanged unless the force is at a bound; at the drive's bound
    the reference is at most the full-force ramp from the truck's speed, with the v_y gamma of
    (2a), at the brakes' bound at least the full-brake ramp."""
    from controllers.envelope import EnvelopeParams, inner_limits
    from controllers.hierarchical import within_reach

    truck = VehicleParams.default_truck()
    lim = inner_limits(truck, EnvelopeParams(), 33.0)
    m, tau2 = truck.m, 0.05
    xhat = (33.0, -0.9, 0.055)
    ahead = 33.5 + 0.5 * tau2 * np.arange(6)  # a plan 0.5 m/s ahead, accelerating at 0.5 m/s^2
    np.testing.assert_array_equal(within_reach(ahead, xhat, 0.5 * lim.F_max, lim, m, tau2), ahead)
    held = within_reach(ahead, xhat, lim.F_max, lim, m, tau2)
    ramp = 33.0 + tau2 * np.arange(6) * (lim.F_max / m - 0.9 * 0.055)
    np.testing.assert_allclose(held, ramp)
    below = ahead - 1.0  # inside the reach: unchanged even at the bound
    np.testing.assert_array_equal(within_reach(below, xhat, lim.F_max, lim, m, tau2), below)
    behind = 31.0 - 4.0 * tau2 * np.arange(6)  # braking at 4 m/s^2, beyond d_max
    held = within_reach(behind, xhat, lim.F_min, lim, m, tau2)
    np.testing.assert_allclose(held, 33.0 + tau2 * np.arange(6) * (lim.F_min / m - 0.9 * 0.055))


def test_the_reference_takes_the_road_ahead_row_by_row():
    """(33) at each inner step with that step's gamma_des and v_y_steady
    (``TruckMeasurement.gamma_des_ahead``, ``v_y_steady_ahead``): row 0 is now's, rows 1..h~
    the road ahead's, a short tuple's last value held; without them, now's held."""
    from controllers.coordinator import PlatoonController
    from controllers.hierarchical import TruckMeasurement, _over_horizon

    np.testing.assert_array_equal(_over_horizon(1.0, (), 4), [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(_over_horizon(1.0, (2.0, 3.0), 5), [1.0, 2.0, 3.0, 3.0, 3.0])
    np.testing.assert_array_equal(_over_horizon(1.0, (2.0, 3.0, 4.0), 3), [1.0, 2.0, 3.0])
    truck = PlatoonController(CoordinatorParams(), "V0", ["V1"]).trucks["V1"]
    h = truck.inner.params.h
    gamma, v_y = 0.01 * np.arange(1, h + 1), -0.1 * np.arange(1, h + 1)
    base = dict(x=(0.0, 0.0, 0.0), xhat=(20.0, 0.0, 0.0), v_x_pred=20.0, gamma_des=0.005)
    held = truck.step(TruckMeasurement(**base, v_y_steady=-0.05)).zeta
    truck.reset()
    ahead = truck.step(TruckMeasurement(**base, v_y_steady=-0.05, gamma_des_ahead=tuple(gamma),
                                        v_y_steady_ahead=tuple(v_y))).zeta  # fmt: skip
    np.testing.assert_allclose(ahead[0], held[0])
    np.testing.assert_allclose(ahead[1:, 2] - held[1:, 2], gamma - 0.005)
    np.testing.assert_allclose(ahead[1:, 1] - held[1:, 1], v_y + 0.05)
    np.testing.assert_array_equal(ahead[:, 0], held[:, 0])
