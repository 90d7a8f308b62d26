"""The physical envelope as bounds of both loops (controllers.envelope), and its configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.envelope import (
    COMMAND_JERK_SHARE,
    EnvelopeParams,
    inner_limits,
    outer_bounds,
    outer_params,
)
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams
from controllers.vehicle import VehicleParams
from platoon_cosim.config import ControllerConfig, load_controller_config
from platoon_cosim.errors import ScenarioError

ENV = EnvelopeParams()
TRUCK = VehicleParams.default_truck()
TABLE_III = OuterLoopParams()


def test_outer_sets_follow_the_envelope():
    base = outer_params(TABLE_III, ENV, TRUCK.v_x_max)
    t1 = TABLE_III.tau1
    assert base.du_min[0] == pytest.approx(-ENV.a_max * t1)  # acceleration, u1 = v_pred - v_x
    assert base.du_max[0] == pytest.approx(ENV.d_max * t1)  # deceleration
    assert base.u_max[2] * TRUCK.v_x_max <= ENV.a_lat_max  # yaw-rate input within the budget
    for v in (0.5, 5.0, 20.0, 35.0):
        u_min, u_max, du_min, du_max = outer_bounds(base, ENV, v, TABLE_III)
        # they contain the sets of the terminal ingredients (A2, A3 stay valid)
        assert np.all(u_min <= np.array(base.u_min) + 1e-12)
        assert np.all(u_max >= np.array(base.u_max) - 1e-12)
        assert np.all(du_min <= np.array(base.du_min) + 1e-12)
        assert np.all(du_max >= np.array(base.du_max) - 1e-12)
        assert u_max[2] <= TABLE_III.u_max[2]
        assert u_max[2] * v <= ENV.a_lat_max + 1e-12 or u_max[2] == TABLE_III.u_max[2]


def test_outer_bounds_know_the_engine_and_the_speed_range():
    base = outer_params(TABLE_III, ENV, TRUCK.v_x_max)
    _, _, du_min, _ = outer_bounds(base, ENV, 25.0, TABLE_III, TRUCK, 25.0)
    a_drive = (TRUCK.engine_power / 25.0 - TRUCK.resistance(25.0)) / TRUCK.m
    assert -du_min[0] / TABLE_III.tau1 == pytest.approx(a_drive)
    u_min, u_max, _, _ = outer_bounds(base, ENV, 2.0, TABLE_III, TRUCK, 1.0)
    assert u_max[0] == pytest.approx(1.0)  # v_x = v_pred - u1 >= 0: no reversing
    u_min, _, _, _ = outer_bounds(base, ENV, 30.0, TABLE_III, TRUCK, 34.0)
    assert u_min[0] == pytest.approx(34.0 - TRUCK.v_x_max)  # no plan beyond the top speed
    _, u_max, _, _ = outer_bounds(base, ENV, 20.0, TABLE_III, TRUCK, 20.0, gap_manoeuvre=True)
    assert 1.0 <= u_max[0] < 5.0


def test_inner_limits():
    lim = inner_limits(TRUCK, ENV, 20.0)
    R = TRUCK.resistance(20.0)
    assert lim.F_min == pytest.approx(-ENV.d_max * TRUCK.m)
    assert lim.F_max == pytest.approx(TRUCK.engine_power / 20.0 - R)  # the engine binds
    assert "drive-power" in lim.active
    assert lim.F_rate == pytest.approx(COMMAND_JERK_SHARE * ENV.jerk_max * TRUCK.m)
    assert lim.delta_rate == TRUCK.delta_f_rate_max
    hard = inner_limits(TRUCK, ENV, 20.0, emergency_deceleration=9.0)
    assert hard.F_min == pytest.approx(-ENV.d_emergency * TRUCK.m)
    assert hard.F_rate == pytest.approx(
        min(COMMAND_JERK_SHARE * ENV.jerk_emergency * TRUCK.m, TRUCK.F_x_rate_max)
    )
    top = inner_limits(TRUCK, ENV, TRUCK.v_x_max + 0.5)
    assert top.F_max <= 0 and "top-speed" in top.active


def test_a_truck_eases_its_brakes_off_to_stop():
    """In normal driving the deceleration is at most sqrt(2 j v) (j = 0.8 jerk_max) at the
    speed v the truck has once its brakes follow, at least STOP_HOLD; collision avoidance is not
    eased."""
    from controllers.envelope import STOP_HOLD, STOP_JERK_SHARE

    j, lag = STOP_JERK_SHARE * ENV.jerk_max, TRUCK.brake_time_constant
    for v in (0.0, 0.01, 0.5, 1.0, 2.0, 3.0, 3.5):
        lim = inner_limits(TRUCK, ENV, v)
        ahead = max(v - lag * np.sqrt(2 * j * v), 0.0)
        d = max(np.sqrt(2 * j * ahead), STOP_HOLD)
        assert lim.F_min == pytest.approx(-d * TRUCK.m) and lim.braking == ("stopping",)
    assert inner_limits(TRUCK, ENV, 4.1).braking == ()
    assert inner_limits(TRUCK, ENV, 4.1).F_min == pytest.approx(-ENV.d_max * TRUCK.m)
    hard = inner_limits(TRUCK, ENV, 1.0, emergency_deceleration=5.0)
    assert hard.F_min == pytest.approx(-5.0 * TRUCK.m) and hard.braking == ()


def test_braking_to_a_standstill_within_the_jerk_limit():
    """The plant, braked at d_max from 15 m/s under the stopping bound (the step onto the brakes
    at 0 s left out), stops with a 1 s mean
    jerk within jerk_max (at d_max to the end: the wheels' stop is a jerk of several m/s^3),
    under a metre later."""
    from controllers.plant import TruckPlant

    def stop(eased: bool) -> tuple[float, float]:
        plant = TruckPlant(TRUCK, dt=0.01)
        x = plant.initial_state(0.0, 0.0, 0.0, 15.0)
        v = [x[3]]
        for _ in range(1000):
            vx = float(x[3])
            d = -inner_limits(TRUCK, ENV, vx).F_min / TRUCK.m if eased else ENV.d_max
            x = plant.step(x, [-d * TRUCK.m + TRUCK.resistance(vx), 0.0])
            v.append(float(x[3]))
        a = np.diff(v) / 0.01
        jerk = np.abs(a[200:] - a[100:-100])  # change of a_x over 1 s, the brakes applied
        return float(jerk.max()), float(x[0])

    jerk_hard, x_hard = stop(eased=False)
    jerk_eased, x_eased = stop(eased=True)
    assert jerk_hard == pytest.approx(3.5, abs=0.1)  # the wheels' stop (README: 3.5 m/s^3)
    assert jerk_eased == pytest.approx(1.95, abs=0.1) and jerk_eased <= ENV.jerk_max  # README
    assert x_eased - x_hard == pytest.approx(0.6, abs=0.1)  # README: about 0.6 m later


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"a_max": 0.0}, "a_max"),
        ({"d_emergency": 3.0}, "d_emergency"),
        ({"jerk_emergency": 1.0}, "jerk_emergency"),
        ({"jerk_lat_max": float("nan")}, "jerk_lat_max"),
    ],
)
def test_envelope_refuses(kwargs, field):
    with pytest.raises(ParameterError) as e:
        EnvelopeParams(**kwargs)
    assert e.value.field == field


def test_emergency_braking_within_the_truck():
    with pytest.raises(ParameterError, match="brakes"):
        EnvelopeParams(d_emergency=7.5).check_vehicle(TRUCK)
    EnvelopeParams().check_vehicle(TRUCK)


def test_presets_in_a_scenario(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[vehicle]\npreset = "paper-table-ii"\n')
    c = load_controller_config(toml, defaults=ControllerConfig.truck())
    assert c.vehicle == VehicleParams()
    toml.write_text('[vehicle]\npreset = "default"\nm = 20000.0\n')
    c = load_controller_config(toml, defaults=ControllerConfig())
    assert c.vehicle.m == 20000.0 and c.vehicle.engine_power == TRUCK.engine_power
    toml.write_text('[vehicle]\npreset = "sports-car"\n')
    with pytest.raises(ScenarioError, match=r"vehicle\.preset.*paper-table-ii"):
        load_controller_config(toml)
    toml.write_text("[envelope]\nd_emergency = 9.0\n")
    with pytest.raises(ScenarioError, match=r"envelope\.d_emergency"):
        load_controller_config(toml, defaults=ControllerConfig.truck())
    toml.write_text("[envelope]\nbrake = 1.0\n")
    with pytest.raises(ScenarioError, match=r"envelope\.brake: unknown key"):
        load_controller_config(toml, defaults=ControllerConfig.truck())


def test_default_truck_is_consistent():
    p = TRUCK
    friction = (p.D_f + p.D_r) / p.m
    assert 0.7 * 9.81 < friction < 0.9 * 9.81  # Table II's tyres on 18 t: 0.82 g
    assert -p.F_x_min / p.m <= friction  # the brakes do not exceed the tyres
    assert -p.F_x_min / p.m >= 5.0  # UN R13: heavy vehicles brake at >= 5 m/s^2
    assert p.F_x_max <= p.D_r  # the drive (rear) axle transmits the tractive force
    assert p.v_x_min == 0.0 and p.v_blend > 0


def _drive(leader: tuple[float, float], truck: tuple[float, float], steps: int):
    """A platoon controller with one default truck V1 behind V0, both at constant speeds.

    ``leader``, ``truck``: ``(s at t = 0 [m], v_x [m/s])``; the states move at those speeds for
    ``steps`` steps of tau2. Returns the events' reasons and V1's commanded forces.
    """
    from controllers.coordinator import CoordinatorParams, PlatoonController, RoadState

    c = ControllerConfig.truck()
    params = CoordinatorParams(
        vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop, envelope=c.envelope
    )
    pc = PlatoonController(params, "V0", ["V1"])
    reasons, forces = [], []
    for k in range(steps):
        t = c.inner_loop.tau2 * k
        states = {
            vid: RoadState(s=s0 + v * t, d=0.0, psi=0.0, v_x=v)
            for vid, (s0, v) in (("V0", leader), ("V1", truck))
        }
        out = pc.step(t, states, [0.0], 0)
        reasons += [e.reason for e in out.decision.events]
        forces.append(out.commands["V1"].F_x)
    return reasons, forces


def test_collision_avoidance_brakes_harder_and_says_so():
    """Closing at 10 m/s on a vehicle 8 m ahead needs 8 m/s^2: harder braking, one event."""
    reasons, forces = _drive((100.0, 10.0), (80.0, 20.0), 16)  # the brakes build up in 0.8 s
    emergency = [r for r in reasons if r.startswith("emergency braking: V1")]
    assert len(emergency) == 1, reasons  # one per episode, not one per step
    assert "behind V0" in emergency[0]
    assert min(forces) < -ENV.d_max * TRUCK.m  # harder than normal driving
    assert min(forces) >= -ENV.d_emergency * TRUCK.m + TRUCK.resistance(20.0) - 1.0


def _behind_a_braking_leader(v0: float, b: float, floor: float = 0.0, cs: bool = False):
    """V1 on the plant, at its spacing (the corridor's constant time headway, d0 = 15 m and
    0.8 s, or the constant spacing of 20 m) behind V0 at ``v0``, which from 2 s on brakes at
    ``b`` down to ``floor``. Returns V1's smallest bumper gap [m], its hardest deceleration
    [m/s^2] and the events' reasons."""
    from controllers.coordinator import CoordinatorParams, PlatoonController, RoadState
    from controllers.kinematics import Spacing, SpacingPolicy
    from controllers.plant import TruckPlant

    c = ControllerConfig.truck()
    spacing = Spacing() if cs else Spacing(SpacingPolicy.CONSTANT_TIME_HEADWAY, 15.0, 0.8)
    params = CoordinatorParams(vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop,
                               envelope=c.envelope, spacing=spacing)  # fmt: skip
    pc = PlatoonController(params, "V0", ["V1"])
    dt = c.inner_loop.tau2
    plant = TruckPlant(c.vehicle, dt)
    x = plant.initial_state(100.0 - spacing.desired_distance(v0, 1), 0.0, 0.0, v0)
    s0, v, gaps, speeds, reasons = 100.0, v0, [], [v0], []
    for k in range(240):
        t = k * dt
        states = {"V0": RoadState(s=s0, d=0.0, psi=0.0, v_x=v),
                  "V1": RoadState(s=float(x[0]), d=float(x[1]), psi=float(x[2]), v_x=float(x[3]),
                                  v_y=float(x[4]), gamma=float(x[5]),
                                  actuators=(float(x[6]), float(x[7])))}  # fmt: skip
        out = pc.step(t, states, [0.0], 0)
        reasons += [e.reason for e in out.decision.events]
        cmd = out.commands["V1"]
        x = plant.step(x, [cmd.F_x, cmd.delta_f])
        speeds.append(float(x[3]))
        gaps.append(s0 - float(x[0]) - 12.0)
        if t >= 2.0:
            v = max(floor, v - b * dt)
        s0 += v * dt
    return min(gaps), -float(np.min(np.diff(speeds))) / dt, reasons


@pytest.mark.parametrize(
    ("v0", "b", "floor"), [(11.0, 5.0, 0.0), (25.0, 5.0, 0.0), (15.0, 6.0, 0.0), (20.0, 4.0, 10.0)]
)
def test_a_truck_brakes_in_time_behind_a_leader_that_brakes_hard(v0, b, floor):
    """A SUMO-driven leader braking at 4-6 m/s^2 (the corridor's collision: 5 m/s^2 from
    11 m/s): collision avoidance reads its deceleration and brakes in time at the corridor's
    spacing, within the truck's brakes: beyond BRAKING_HARD with an ``emergency braking:``
    event, up to it within d_max. Read from the closing speed alone (as before), V1 hits the
    leader at 11 m/s."""
    from controllers.coordinator import BRAKING_HARD

    gap, decel, reasons = _behind_a_braking_leader(v0, b, floor)
    assert gap >= 1.0, (gap, reasons)
    emergency = [r for r in reasons if r.startswith("emergency braking: V1")]
    if b > BRAKING_HARD:
        assert [r for r in emergency if "it brakes at" in r], reasons
        assert decel <= ENV.d_emergency + 0.1
    else:
        assert not emergency and decel <= ENV.d_max + 0.1, (decel, reasons)


def test_without_the_leaders_deceleration_the_truck_hits_it(monkeypatch):
    import controllers.coordinator as co

    monkeypatch.setattr(co, "BRAKING_SEEN", math.inf)  # the closing speed alone
    gap, _, _ = _behind_a_braking_leader(11.0, 5.0)
    assert gap < 0.0


def test_a_leader_braking_within_d_max_floors_the_brakes_without_an_emergency():
    """At 2 m/s^2, 8 m ahead at 25 m/s (the paper's constant spacing): a ``braking ahead:``
    floor within d_max, no emergency braking, no collision."""
    gap, decel, reasons = _behind_a_braking_leader(25.0, 2.0, cs=True)
    assert gap >= 2.0 and decel <= ENV.d_max + 0.1
    assert [r for r in reasons if r.startswith("braking ahead: V1 brakes at")]
    assert not [r for r in reasons if r.startswith("emergency braking:")]


def test_a_leader_faster_than_the_top_speed_is_reported():
    reasons, forces = _drive((100.0, 40.0), (60.0, 35.5), 3)
    assert [r for r in reasons if r.startswith("limit: V1 held at its top speed")] != []
    # governed back to v_x_max, not accelerating after the leader
    assert max(forces) <= TRUCK.resistance(35.5)


def test_the_lateral_speed_follows_the_yaw_rate_with_the_truck():
    """With the truck, u2 = -lever u3 (Dmpc(sideslip=True)): its sets are the yaw-rate input's
    times |lever| on top of the terminal ingredients' own, and stay within Table III's."""
    from controllers.vehicle import sideslip_lever

    base = outer_params(TABLE_III, ENV, TRUCK.v_x_max)
    for v in (0.5, 9.7, 20.0, 30.0, 35.0):
        u_min, u_max, du_min, du_max = outer_bounds(base, ENV, v, TABLE_III, TRUCK, v)
        lever = abs(float(sideslip_lever(TRUCK, v)))
        assert u_max[1] == pytest.approx(base.u_max[1] + lever * u_max[2])
        assert u_min[1] == pytest.approx(base.u_min[1] + lever * u_min[2])
        assert du_max[1] == pytest.approx(base.du_max[1] + lever * du_max[2])
        assert du_min[1] == pytest.approx(base.du_min[1] + lever * du_min[2])
        assert TABLE_III.du_min[1] <= du_min[1] and du_max[1] <= TABLE_III.du_max[1]
        assert TABLE_III.u_min[1] <= u_min[1] and u_max[1] <= TABLE_III.u_max[1]
    u_min, u_max, du_min, du_max = outer_bounds(base, ENV, 30.0, TABLE_III)  # no truck: base's
    assert (u_min[1], u_max[1], du_min[1], du_max[1]) == (
        base.u_min[1], base.u_max[1], base.du_min[1], base.du_max[1])  # fmt: skip


def _spied_controller():
    """The default truck's platoon controller, V1 behind V0, with V1's measurements recorded."""
    from controllers.coordinator import CoordinatorParams, PlatoonController

    c = ControllerConfig.truck()
    params = CoordinatorParams(
        vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop, envelope=c.envelope
    )
    pc = PlatoonController(params, "V0", ["V1"])
    seen = []
    truck = pc.trucks["V1"]
    step = truck.step

    def spy(m, k=None):
        seen.append(m)
        return step(m, k)

    truck.step = spy
    return pc, seen


def test_the_inner_loop_sees_the_road_ahead_and_the_sideslip_behind():
    """With the road's curvature (``curvature_at``), V1's measurement holds the desired yaw
    rate (13b) and the steady sideslip at the inner steps ahead: ``v kappa`` where it will be
    then, plus the rate of the steady heading, and the sideslip of the curvature
    ``vehicle.sideslip_delay`` behind that point; the sideslip and e_psi now are those of the
    curvature that far behind the truck. Before a curve's entry, a straight road now."""
    from controllers.coordinator import RoadState
    from controllers.vehicle import sideslip_delay, steady_sideslip

    def road(s: float) -> float:  # a straight, then 25 m of ramp into a 600 m curve at 100 m
        return min(max((s - 100.0) / 25.0, 0.0), 1.0) / 600.0

    pc, seen = _spied_controller()
    v, tau2, h = 33.0, pc.params.inner.tau2, pc.params.inner.h
    for k in range(3):
        t = tau2 * k
        s = 95.0 + v * t  # V1 reaches the ramp within its inner horizon
        states = {
            "V0": RoadState(s=s + 20.0, d=0.0, psi=0.0, v_x=v, curvature=road(s + 20.0)),
            "V1": RoadState(s=s, d=0.0, psi=0.0, v_x=v, curvature=road(s)),
        }
        pc.step(t, states, [0.0], 0, curvature_at=road)
    m = seen[-1]
    assert m.gamma_des == pytest.approx(0.0, abs=1e-12)  # at 98.3 m: straight, none behind
    assert m.v_y_steady == 0.0 and m.x[2] == 0.0
    delay = sideslip_delay(TRUCK, v, 0.0)
    at = s + v * tau2 * np.arange(1, h + 1)
    slip = np.array([steady_sideslip(TRUCK, v, road(x - v * delay)) for x in at])
    np.testing.assert_allclose(m.v_y_steady_ahead, slip, rtol=1e-12, atol=1e-15)
    heading = -np.concatenate(([0.0], slip)) / v
    gamma = v * np.array([road(x) for x in at]) + np.diff(heading) / tau2
    np.testing.assert_allclose(m.gamma_des_ahead, gamma, rtol=1e-12, atol=1e-15)
    # the sideslip lags the curvature: less of it than the steady turn's where the truck will be
    assert 0.0 > m.v_y_steady_ahead[-1] > steady_sideslip(TRUCK, v, road(at[-1])) + 0.05
    # without the road's curvature: the curvature where the truck is, held
    pc, seen = _spied_controller()
    pc.step(0.0, states, [0.0], 0)
    assert seen[-1].gamma_des_ahead == () and seen[-1].v_y_steady_ahead == ()


def test_on_a_curve_of_constant_curvature_the_road_ahead_changes_nothing():
    """A 600 m curve everywhere: with or without ``curvature_at`` the same commands."""
    from controllers.coordinator import RoadState

    commands = []
    for curvature_at in (None, lambda s: 1.0 / 600.0):
        pc, seen = _spied_controller()
        out = []
        for k in range(12):
            t = pc.params.inner.tau2 * k
            states = {
                vid: RoadState(s=s0 + 30.0 * t, d=0.1, psi=0.01, v_x=30.0, v_y=-0.6,
                               gamma=0.05, curvature=1.0 / 600.0)
                for vid, s0 in (("V0", 120.0), ("V1", 100.0))
            }  # fmt: skip
            cmd = pc.step(t, states, [0.0], 0, curvature_at=curvature_at).commands["V1"]
            out.append((cmd.F_x, cmd.delta_f))
        commands.append(np.array(out))
        if curvature_at is not None:
            v_y = seen[-1].v_y_steady
            assert seen[-1].v_y_steady_ahead == pytest.approx((v_y,) * 5, rel=1e-12)
            assert seen[-1].gamma_des_ahead == pytest.approx((30.0 / 600.0,) * 5, rel=1e-9)
    np.testing.assert_allclose(commands[1], commands[0], rtol=1e-9, atol=1e-9)
