"""Speed limits (issue #19): the lane's, the truck's speed limiter's, the trucks' legal one.

Part 1, without SUMO: the pure functions of ``controllers.speed_limits`` against their known
answers, the envelope's bounds with a limit, and the controllers in closed loop with the plant
(``controllers.plant.TruckPlant``): a lower lane limit ahead, a leader faster than the trucks'
limit. Part 2 (``tests/test_speed_limits_sumo.py``) co-simulates generated scenarios in SUMO.

Tolerances are in m/s and m/s^2 (STYLE.md 19). A truck keeps its limit through its reference and
the inner loop's governor, not through a hard bound on the plant: the plant's drive lags 0.3 s
behind its command, and the NMPC follows the reference within its tracking error, so a truck
may pass its cap by a few mm/s; ``SPEED_TOL`` (0.1 m/s, 0.36 km/h: a speedometer's resolution)
is far above that and far below any limit a driver could see broken.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controllers.coordinator import CoordinatorParams, PlatoonController, RoadState
from controllers.envelope import EnvelopeParams, inner_limits, outer_bounds, outer_params
from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams
from controllers.plant import TruckPlant
from controllers.speed_limits import (
    APPROACH_MARGIN_S,
    SpeedLimits,
    approach_speed,
    binding_limits,
    limit_text,
    speed_cap,
)
from platoon_cosim import metrics
from platoon_cosim.config import ControllerConfig
from platoon_cosim.plant_world import PlatoonConfig, SpeedProfile, simulate_platoon

#: How far a truck's v_x may be above its limit [m/s] (module docstring).
SPEED_TOL = 0.1
CONFIG = ControllerConfig.truck()
TRUCK = CONFIG.vehicle
ENV = EnvelopeParams()


def params() -> CoordinatorParams:
    """The scenarios' controllers (the default truck inside the envelope, supervised)."""
    c = CONFIG
    return CoordinatorParams(vehicle=c.vehicle, outer=c.outer_loop, inner=c.inner_loop,
                             envelope=c.envelope, supervisor=c.supervisor)  # fmt: skip


def a_x(t: np.ndarray, v_x: np.ndarray, v_y: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """a_x = dv_x/dt - v_y gamma between consecutive rows [m/s^2] (DESIGN.md section 8)."""
    return np.diff(v_x) / np.diff(t) - (v_y * gamma)[1:]


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    return np.convolve(x, np.ones(n) / n, mode="valid")


# -- the pure functions ---------------------------------------------------------------------------
def test_approach_speed_is_the_braking_curve():
    b, L = 1.0, 20.0
    # at L T before the limit the truck is at it; further away v^2 - L^2 = 2 b (g - L T)
    assert approach_speed(L, L * APPROACH_MARGIN_S, b) == pytest.approx(L)
    assert approach_speed(L, 0.0, b) == pytest.approx(L)  # closer: the limit itself
    g = 290.0
    v = float(approach_speed(L, g, b))
    assert v**2 - L**2 == pytest.approx(2.0 * b * (g - L * APPROACH_MARGIN_S))
    # followed at b it falls at b: d(v^2)/ds = -2 b
    assert float(approach_speed(L, g - 1.0, b)) ** 2 == pytest.approx(v**2 - 2.0 * b)
    np.testing.assert_array_equal(approach_speed(np.inf, np.inf, b), np.inf)  # padding


def test_binding_limits_names_the_lowest():
    inf = np.inf
    limits = SpeedLimits(
        vehicles=("V1", "V2", "V3", "V4", "V5", "V6"),
        lane=np.array([36.1, 25.0, 36.1, 36.1, 35.0, 36.1]),
        ahead_gap=np.array(
            [[inf, inf], [inf, inf], [300.0, inf], [100.0, 2000.0], [inf, inf], [inf, inf]]
        ),
        ahead_limit=np.array(
            [[inf, inf], [inf, inf], [20.0, inf], [30.0, 10.0], [inf, inf], [inf, inf]]
        ),
        vtype=np.array([30.0, 35.0, 35.0, 35.0, 35.0, 35.0]),
        truck=33.0,
    )
    got = binding_limits(limits, 35.0, 1.0)
    assert (got["V1"].source, got["V1"].speed) == ("speed-vtype", 30.0)
    assert (got["V2"].source, got["V2"].speed, got["V2"].gap) == ("speed-lane", 25.0, 0.0)
    v3 = got["V3"]  # 20 m/s 300 m ahead: sqrt(20^2 + 2 (300 - 20 T)) = 30.3 m/s now
    assert (v3.source, v3.limit, v3.gap) == ("speed-lane", 20.0, 300.0)
    assert v3.speed == pytest.approx(math.sqrt(20.0**2 + 2.0 * (300.0 - 20.0 * APPROACH_MARGIN_S)))
    v4 = got["V4"]  # the nearer one binds: 30 at 100 m -> 31.3 m/s, 10 at 2 km -> 63.7 m/s
    assert (v4.source, v4.limit, v4.gap) == ("speed-lane", 30.0, 100.0)
    assert v4.speed == pytest.approx(math.sqrt(30.0**2 + 2.0 * (100.0 - 30.0 * APPROACH_MARGIN_S)))
    assert (got["V5"].source, got["V6"].source, got["V6"].speed) == (
        "speed-truck", "speed-truck", 33.0)  # fmt: skip
    assert binding_limits(SpeedLimits.none(("V1",)), 35.0, 1.0)["V1"].source == "top-speed"
    tie = SpeedLimits(("V1",), np.array([35.0]), np.zeros((1, 0)), np.zeros((1, 0)),
                      np.array([35.0]), 35.0)  # fmt: skip
    assert binding_limits(tie, 35.0, 1.0)["V1"].source == "top-speed"  # (8) names a tie


def test_the_vehicle_ahead_of_a_truck_outside_its_platoons_lane_binds_as_acc_would():
    """``speed-vehicle``: a slower vehicle ahead in the truck's lane is met
    APPROACH_MARGIN_S behind it, at the comfortable deceleration (the corridor: a cut-in
    candidate closing at 9 m/s on a slowed truck in its lane braked only at 12 m, at the
    emergency envelope, before this limit)."""
    inf = np.inf
    limits = SpeedLimits(
        vehicles=("C1", "C2", "C3"), lane=np.full(3, 36.1), ahead_gap=np.full((3, 0), inf),
        ahead_limit=np.full((3, 0), inf), vtype=np.full(3, 25.0),
        vehicle_gap=np.array([100.0, inf, 500.0]), vehicle_limit=np.array([16.0, inf, 24.0]),
    )  # fmt: skip
    got = binding_limits(limits, 35.0, 1.0)
    c1 = got["C1"]  # sqrt(16^2 + 2 (100 - 16 T)) = 19.8 m/s now: it slows at 1 m/s^2
    assert (c1.source, c1.limit, c1.gap) == ("speed-vehicle", 16.0, 100.0)
    assert c1.speed == pytest.approx(math.sqrt(16.0**2 + 2.0 * (100.0 - 16.0 * APPROACH_MARGIN_S)))
    assert limit_text("C1", c1, 35.0) == (
        "limit: C1 slowing for the vehicle ahead in its lane, at 16.0 m/s 100 m ahead "
        "(speed-vehicle)"
    )
    # none ahead, or one far enough ahead: its limiter binds
    assert got["C2"].source == got["C3"].source == "speed-vtype"
    with pytest.raises(ParameterError, match="vehicle_gap"):
        SpeedLimits(("C1",), np.full(1, 30.0), np.full((1, 0), inf), np.full((1, 0), inf),
                    np.full(1, 30.0), vehicle_gap=np.full(2, 1.0))  # fmt: skip


def test_speed_limits_shapes_are_checked():
    with pytest.raises(ParameterError, match=r"^lane"):
        SpeedLimits(("V1",), np.zeros(2), np.zeros((1, 0)), np.zeros((1, 0)), np.zeros(1))
    with pytest.raises(ParameterError, match=r"^ahead_limit"):
        SpeedLimits(("V1",), np.ones(1), np.zeros((1, 1)), np.zeros((1, 2)), np.ones(1))
    with pytest.raises(ParameterError, match=r"^truck"):
        SpeedLimits(("V1",), np.ones(1), np.zeros((1, 0)), np.zeros((1, 0)), np.ones(1), 0.0)


def test_speed_cap_falls_at_the_planned_deceleration():
    b, dt = 1.0, 0.05
    cap, falling = speed_cap(None, 22.2, 25.0, b, dt)  # a new limit 2.8 m/s below the truck
    assert (cap, falling) == (pytest.approx(25.0 - b * dt), True)
    caps = [cap]
    for _ in range(100):  # the truck lags 0.2 m/s behind its cap: the cap goes on falling
        cap, falling = speed_cap(cap, 22.2, cap + 0.2, b, dt)
        caps.append(cap)
    np.testing.assert_allclose(np.diff(caps[:50]), -b * dt)
    assert cap == 22.2 and not falling
    assert speed_cap(22.2, 30.0, 22.2, b, dt) == (30.0, False)  # a higher limit: at once
    assert speed_cap(None, 30.0, 20.0, b, dt) == (30.0, False)  # above the truck: the limit
    # a truck slower than the cap (it brakes for its predecessor): from its own speed
    assert speed_cap(30.0, 22.2, 24.0, b, dt)[0] == pytest.approx(24.0 - b * dt)


def test_a_faster_predecessor_is_seen_at_the_cap_within_the_plans_reach():
    from controllers.hierarchical import WINDUP_LEAD, predecessor_speed

    assert predecessor_speed(20.0, 25.0, 20.0) == 20.0  # slower than the cap: its own speed
    assert predecessor_speed(30.0, 25.0, 25.0) == 25.0  # a truck at its cap: at the cap
    assert predecessor_speed(30.0, 25.0, 25.0 - WINDUP_LEAD) == 25.0
    assert predecessor_speed(30.0, 25.0, 21.0) == pytest.approx(27.0)  # continuous in v_x
    # far below its cap (the plan leads the truck by WINDUP_LEAD at most): as without one
    assert predecessor_speed(33.0, 30.0, 20.0) == 33.0


# -- the envelope with a limit ----------------------------------------------------------------------
def test_outer_bound_and_governor_at_the_limit():
    base = outer_params(OuterLoopParams(), ENV, TRUCK.v_x_max)
    u_min, *_ = outer_bounds(base, ENV, 22.0, OuterLoopParams(), TRUCK, 22.0, v_max=25.0)
    assert u_min[0] == pytest.approx(22.0 - 25.0)  # v_x^r = v_pred - u1 <= 25, (8)
    u_min, *_ = outer_bounds(base, ENV, 22.0, OuterLoopParams(), TRUCK, 22.0, v_max=40.0)
    assert u_min[0] == pytest.approx(22.0 - TRUCK.v_x_max)  # never above v_x_max
    lim = inner_limits(TRUCK, ENV, 25.5, v_max=25.0)
    assert lim.F_max == pytest.approx(-0.5 * TRUCK.m)  # governed back within 1 s
    assert lim.active == ("top-speed",)  # the governor binds, not the engine
    free = inner_limits(TRUCK, ENV, 20.0, v_max=30.0)
    assert free == inner_limits(TRUCK, ENV, 20.0)  # a limit far above: nothing changes


@pytest.mark.parametrize(("value", "match"), [(0.0, "positive"), (4.0, "at most d_max")])
def test_d_speed_limit_is_checked(value, match):
    with pytest.raises(ParameterError, match=rf"^d_speed_limit: .*{match}"):
        EnvelopeParams(d_speed_limit=value)


# -- closed loop on the plant -----------------------------------------------------------------------
def drive_to_a_lower_limit(
    v0: float = 30.0, zone: float = 800.0, low: float = 20.0, high: float = 36.1, t_end: float = 45
) -> tuple[dict[str, np.ndarray], list[str]]:
    """A leader at ``v0`` (faster than the limit ahead, as SUMO's speedFactor > 1 makes it) and
    one truck 20 m behind it on a straight road whose lane limit drops from ``high`` to ``low``
    at ``zone`` [m]: the controllers with the speed limits as the co-simulation's loop makes
    them, integrated on the plant. The time series of the truck, its front's s, and the events.
    """
    p = params()
    dt = p.inner.tau2
    plant = TruckPlant(p.vehicle, dt)
    x = plant.initial_state(zone - v0 * 25.0, 0.0, 0.0, v0)  # 25 s before the zone
    lead = x[0] + p.spacing.desired_distance(v0)
    pc = PlatoonController(p, "V0", ["V1"])
    rows, reasons = [], []
    for k in range(round(t_end / dt)):
        front = x[0] + 6.0  # a 12 m truck, its centre of gravity in the middle
        before = front < zone
        limits = SpeedLimits(
            ("V1",), np.array([high if before else low]),
            np.array([[zone - front]]) if before else np.zeros((1, 0)),
            np.array([[low]]) if before else np.zeros((1, 0)), np.array([math.inf]),
        )  # fmt: skip
        states = {
            "V0": RoadState(s=lead, d=0.0, psi=0.0, v_x=v0),
            "V1": RoadState(
                s=x[0], d=x[1], psi=x[2], v_x=x[3], v_y=x[4], gamma=x[5], actuators=(x[6], x[7])
            ),
        }
        out = pc.step(k * dt, states, [0.0], 0, speed_limits=limits)
        reasons += [e.reason for e in out.decision.events]
        rows.append((k * dt, front, *x[3:6]))
        cmd = out.commands["V1"]
        x = plant.step(x, (cmd.F_x, cmd.delta_f))
        lead += v0 * dt
    t, front, v_x, v_y, gamma = np.array(rows).T
    return {"t": t, "front": front, "v_x": v_x, "v_y": v_y, "gamma": gamma}, reasons


@pytest.fixture(scope="module")
def lower_limit_ahead() -> tuple[dict[str, np.ndarray], list[str]]:
    return drive_to_a_lower_limit()


def test_a_lower_limit_ahead_is_met_before_it(lower_limit_ahead):
    r, _ = lower_limit_ahead
    inside = r["front"] >= 800.0
    assert inside.any() and not inside[0]
    assert r["v_x"][inside].max() <= 20.0 + SPEED_TOL
    assert r["v_x"][~inside].max() <= 36.1 + SPEED_TOL
    # it slowed from 30 m/s gently, at about d_speed_limit (1 m/s^2), not at d_max
    dt = r["t"][1] - r["t"][0]
    acc = a_x(r["t"], r["v_x"], r["v_y"], r["gamma"])
    assert acc.min() >= -1.5 * ENV.d_speed_limit
    assert moving_mean(acc, round(2.0 / dt)).min() >= -1.2 * ENV.d_speed_limit
    jerk = np.abs(moving_mean(np.diff(acc) / dt, round(1.0 / dt)))
    assert jerk.max() <= metrics.JERK_MAX
    # ... and only as early as it needed: 20 m/s within 100 m before the limit, not 300
    reached = r["front"][np.argmax(r["v_x"] <= 20.0 + SPEED_TOL)]
    assert 800.0 - 100.0 <= reached <= 800.0


def test_a_lower_limit_ahead_is_reported_once(lower_limit_ahead):
    _, reasons = lower_limit_ahead
    lane = [r for r in reasons if r.endswith("(speed-lane)")]
    assert len(lane) == 1, reasons
    assert lane[0].startswith("limit: V1 slowing for the lane's speed limit 20.0 m/s")
    assert " m ahead" in lane[0]


def test_followers_keep_the_trucks_limit_behind_a_faster_leader():
    """A leader at 25 m/s, trucks limited to 22.2 m/s (80 km/h) that start at 25 m/s: they slow
    to it at about 1 m/s^2 (a limit below their speed, a falling cap) and keep it, the second
    behind the first; the leader drives away from them."""
    cfg = PlatoonConfig(n_followers=2, controller=params(), leader=SpeedProfile((0.0,), (25.0,)),
                        truck_speed_limit=22.2)  # fmt: skip
    r = simulate_platoon(cfg, 40.0)
    dt = r.t[1] - r.t[0]
    for vid in ("V1", "V2"):
        x = r.state[vid]
        assert x[r.t > 5.0, 3].max() <= 22.2 + SPEED_TOL, vid
        assert x[-1, 3] == pytest.approx(22.2, abs=SPEED_TOL)
        acc = a_x(r.t, x[:, 3], x[:, 4], x[:, 5])
        assert acc.min() >= -2.0  # 1 m/s^2 planned, the loops' catch-up on top
        assert moving_mean(acc, round(2.0 / dt)).min() >= -1.5 * ENV.d_speed_limit
    assert r.state["V0"][-1, 0] - r.state["V1"][-1, 0] > 100.0  # the leader drove away
    truck = [e.reason for e in r.events if e.reason.endswith("(speed-truck)")]
    assert sorted(truck) == [
        "limit: V1 held at the trucks' speed limit 22.2 m/s (speed-truck)",
        "limit: V2 held at the trucks' speed limit 22.2 m/s (speed-truck)",
    ]
    counts = r.recorder.summary()["envelope"]["events"]
    assert counts["limit_speed_truck"] == 2


def test_an_intruder_faster_than_the_limit_is_followed_at_the_limit():
    """A car at 26 m/s squeezes in between V1 and V2 (22 m/s, trucks' limit 22.2 m/s) and
    drives on through the platoon: each truck follows it as its predecessor in turn, at its
    limit, not at the car's speed."""
    from platoon_cosim.plant_world import ForeignVehicle

    car = ForeignVehicle("car", 1, -70.0, 26.0, moves=((10.0, 0),))  # 30 m behind V2, then in
    cfg = PlatoonConfig(n_followers=2, controller=params(), leader=SpeedProfile((0.0,), (22.0,)),
                        truck_speed_limit=22.2, foreign=(car,))  # fmt: skip
    r = simulate_platoon(cfg, 30.0)
    for vid in ("V1", "V2"):
        assert "car" in r.predecessor[vid], vid
        assert r.state[vid][:, 3].max() <= 22.2 + SPEED_TOL, vid
        reasons = [e.reason for e in r.events if e.vehicle == vid]
        assert "intruder car ahead: following it" in reasons, reasons
        assert f"limit: {vid} held at the trucks' speed limit 22.2 m/s (speed-truck)" in reasons


# -- the knobs ----------------------------------------------------------------------------------------
def test_the_truck_limit_is_a_study_knob(tmp_path):
    """``platoon.truck_speed_limit`` in a study's grid: checked on load, written into each run's
    ``platoon.toml``; a bad value fails its run alone with the loader's message."""
    import shutil

    from platoon_cosim.errors import ScenarioError
    from platoon_cosim.scenario import load_scenario
    from platoon_cosim.study import apply_variant, load_study

    path = tmp_path / "study.toml"
    path.write_text('[study]\nbase = "cut_in_constant_speed"\nseeds = [1]\n\n[grid]\n'
                    '"platoon.truck_speed_limit" = [22.2, 25.0]\n')  # fmt: skip
    study = load_study(path)
    assert study.variants == ({"platoon.truck_speed_limit": 22.2},
                              {"platoon.truck_speed_limit": 25.0})  # fmt: skip
    base = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "cut_in_constant_speed"
    for value, ok in ((22.2, True), (-3.0, False)):
        folder = tmp_path / f"run{value}"
        shutil.copytree(base, folder)
        apply_variant(folder, {"platoon.truck_speed_limit": value})
        if ok:
            assert load_scenario(folder).truck_speed_limit == value
        else:
            with pytest.raises(ScenarioError, match=r"platoon.truck_speed_limit: expected"):
                load_scenario(folder)
    path.write_text('[study]\nbase = "cut_in_constant_speed"\n\n[grid]\n'
                    '"platoon.speed_limit" = [22.2]\n')  # fmt: skip
    with pytest.raises(ScenarioError, match=r"no key 'speed_limit': expected one of .*"
                       r"truck_speed_limit"):  # fmt: skip
        load_study(path)


def test_the_keys_and_counts_are_documented():
    """STYLE.md 15: ``[platoon]``'s keys, ``[envelope]``'s and the summary's counts of the speed
    limits are in the README's tables, where users read them."""
    import dataclasses

    from platoon_cosim.scenario import PLATOON_KEYS

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    for key in PLATOON_KEYS:
        assert f"| `[platoon] {key}` |" in readme, key
    envelope = readme[readme.index("`[envelope]` (`controllers.envelope.EnvelopeParams`") :]
    envelope = envelope[: envelope.index("\n\n", envelope.index("| key |"))]
    for f in dataclasses.fields(EnvelopeParams):
        assert f"`{f.name}`" in envelope, f.name
    for key in metrics.LIMIT_SOURCES.values():
        assert key in readme, key
    for source in ("speed-lane", "speed-vtype", "speed-truck"):
        assert f"({source})" in readme, source


def test_a_curve_binds_as_a_limit_of_its_own():
    """``speed-curve``: the curve's speed where the truck is, or the approach to one ahead,
    named as such; the lowest of the five still wins."""
    inf = np.inf
    limits = SpeedLimits(
        vehicles=("V1", "V2", "V3"),
        lane=np.array([36.1, 36.1, 25.0]),
        ahead_gap=np.full((3, 0), inf),
        ahead_limit=np.full((3, 0), inf),
        vtype=np.array([35.0, 35.0, 35.0]),
        curve=np.array([31.7, inf, 31.7]),
        curve_gap=np.array([[inf], [400.0], [inf]]),
        curve_limit=np.array([[inf], [22.0], [inf]]),
    )
    got = binding_limits(limits, 35.0, 1.0)
    assert (got["V1"].source, got["V1"].speed, got["V1"].gap) == ("speed-curve", 31.7, 0.0)
    v2 = got["V2"]  # 22 m/s 400 m ahead: sqrt(22^2 + 2 (400 - 22 T)) = 34.2 m/s now
    assert (v2.source, v2.limit, v2.gap) == ("speed-curve", 22.0, 400.0)
    assert v2.speed == pytest.approx(math.sqrt(22.0**2 + 2.0 * (400.0 - 22.0 * APPROACH_MARGIN_S)))
    assert got["V3"].source == "speed-lane"  # 25 m/s below the curve's 31.7
    assert "slowing for a curve 400 m ahead, to 22.0 m/s (speed-curve)" in limit_text(
        "V2", v2, 35.0
    )
    with pytest.raises(ParameterError, match="curve"):
        SpeedLimits(("V1",), np.ones(1), np.zeros((1, 0)), np.zeros((1, 0)), np.ones(1),
                    curve=np.ones(2))  # fmt: skip
    with pytest.raises(ParameterError, match="curve_gap"):
        SpeedLimits(("V1",), np.ones(1), np.zeros((1, 0)), np.zeros((1, 0)), np.ones(1),
                    curve_gap=np.ones((1, 1)))  # fmt: skip
