"""The physical envelope (platoon_cosim.metrics): known answers on synthetic time series."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.optimize import brentq

from controllers.vehicle import VehicleParams, peak_slip_angle
from platoon_cosim import metrics
from platoon_cosim.metrics import EnvelopeLimits
from platoon_cosim.recorder import EVENT_COLUMNS, TIMESERIES_COLUMNS

DT = 0.05  # tau2 [s]


def frame(t, vehicle="V1", **cols) -> pd.DataFrame:
    """A time series of one truck with every recorder column (zeros unless given)."""
    t = np.asarray(t, float)
    n = len(t)
    data = {c: np.zeros(n) for c in TIMESERIES_COLUMNS}
    data.update(t=t, vehicle=vehicle, phase="vehicle-following", predecessor="V0",
                lane_target=0, fallback=False, v_x=np.full(n, 20.0))  # fmt: skip
    for k, v in cols.items():
        data[k] = np.broadcast_to(v, (n,)) if np.ndim(v) == 0 else np.asarray(v)
    return pd.DataFrame(data, columns=TIMESERIES_COLUMNS)


def events(*rows) -> pd.DataFrame:
    """``events.csv`` rows ``(t, vehicle, from_phase, to_phase, reason)`` of platoon P0."""
    return pd.DataFrame([(*r, "P0") for r in rows], columns=EVENT_COLUMNS)


def grid(t0: float, t1: float) -> np.ndarray:
    return np.round(np.arange(round((t1 - t0) / DT) + 1) * DT + t0, 10)


def ramp(decel: float, t: np.ndarray, t1: float = 5.0, t2: float = 10.0) -> np.ndarray:
    """v_x [m/s]: 25 m/s, a constant deceleration from t1 to t2, then constant again."""
    return 25.0 - decel * np.clip(t - t1, 0.0, t2 - t1)


def test_constant_deceleration_ramp():
    t = grid(0.0, 15.0)
    ts = frame(t, v_x=ramp(2.0, t))
    acc = metrics.accelerations(ts)
    assert len(acc) == len(t) - 1 and np.allclose(acc["t"], t[:-1] + DT / 2)
    in_ramp = (acc["t"] > 5.0) & (acc["t"] < 10.0)
    assert np.allclose(acc.loc[in_ramp, "a_x"], -2.0, atol=1e-9)  # a_x exact
    assert np.allclose(acc.loc[~in_ramp, "a_x"], 0.0, atol=1e-9)
    assert np.allclose(acc["a_y"], 0.0)
    env = metrics.envelope(ts, None, VehicleParams())
    o = env["overall"]
    assert o["a_x_min_mps2"] == pytest.approx(-2.0) and o["a_x_max_mps2"] == pytest.approx(0.0)
    assert o["a_x_2s_min_mps2"] == pytest.approx(-2.0)  # 2 s windows inside the 5 s ramp
    assert o["a_x_2s_max_mps2"] == pytest.approx(0.0, abs=1e-9)
    # the 1 s averaged jerk: the full step 2 m/s^2 over 1 s at both ends, 0 elsewhere
    assert o["jerk_1s_max_mps3"] == pytest.approx(2.0)
    jerk = metrics._averaged_rate(acc, "a_x", 1.0, DT)
    ends = (np.abs(jerk["t"] - 5.0) < 0.5) | (np.abs(jerk["t"] - 10.0) < 0.5)
    assert np.allclose(jerk.loc[~ends, "value"], 0.0, atol=1e-9)
    assert np.all(np.abs(jerk.loc[ends, "value"]) > 0.0)
    assert env["exceeded"] == []
    # harder: beyond the ISO 15622 deceleration (2 s mean) and jerk (1 s mean)
    hard = metrics.envelope(frame(t, v_x=ramp(4.0, t)), None, VehicleParams())
    assert hard["overall"]["a_x_2s_min_mps2"] == pytest.approx(-4.0)
    assert hard["overall"]["jerk_1s_max_mps3"] == pytest.approx(4.0)
    assert {"deceleration_2s", "jerk_1s"} <= set(hard["exceeded"])
    assert "acceleration" not in hard["exceeded"]
    # other limits can be passed
    lax = metrics.envelope(frame(t, v_x=ramp(4.0, t)), None, VehicleParams(),
                           EnvelopeLimits(deceleration_max=5.0, jerk_max=5.0))  # fmt: skip
    assert lax["exceeded"] == [] and lax["limits"]["deceleration_max"] == 5.0


def test_2s_average_is_a_moving_mean_not_the_peak():
    """A 1 s pulse of -5 m/s^2 averages to -2.5 m/s^2 over 2 s."""
    t = grid(0.0, 10.0)
    ts = frame(t, v_x=ramp(5.0, t, 4.0, 5.0))
    o = metrics.envelope(ts, None, VehicleParams())["overall"]
    assert o["a_x_min_mps2"] == pytest.approx(-5.0)
    assert o["a_x_2s_min_mps2"] == pytest.approx(-2.5)


def test_acceleration_uses_the_body_frame_terms():
    """a_x = dv_x/dt - v_y gamma: a constant v_x with v_y gamma = 0.1 is a_x = -0.1."""
    t = grid(0.0, 5.0)
    acc = metrics.accelerations(frame(t, v_x=20.0, v_y=0.5, gamma=0.2))
    assert np.allclose(acc["a_x"], -0.1) and np.allclose(acc["a_y"], 20.0 * 0.2)


def test_steady_turn():
    t = grid(0.0, 10.0)
    vp = VehicleParams()
    ts = frame(t, v_x=20.0, gamma=0.02, kappa=0.001, delta_f=0.0, delta_f_applied=0.01)
    acc = metrics.accelerations(ts)
    assert np.allclose(acc["a_y"], 0.4)  # v_x gamma, exact
    assert np.allclose(acc["a_y_excess"], 0.0, atol=1e-12)  # v_x^2 kappa = 0.4: all the curve's
    env = metrics.envelope(ts, None, vp)
    o = env["overall"]
    assert o["a_y_min_mps2"] == pytest.approx(0.4) and o["a_y_max_mps2"] == pytest.approx(0.4)
    assert o["lateral_excess_max_mps2"] == pytest.approx(0.0, abs=1e-12)
    assert o["lateral_jerk_05s_max_mps3"] == pytest.approx(0.0, abs=1e-12)
    # without the curvature the whole 0.4 m/s^2 is excess
    bare = metrics.accelerations(ts.drop(columns="kappa"))
    assert np.allclose(bare["a_y_excess"], 0.4)
    # slip: alpha_f = delta - (v_y + l_f gamma)/v_x, alpha_r = (l_r gamma - v_y)/v_x, over the peak
    alpha_f = 0.01 - vp.l_f * 0.02 / 20.0
    alpha_r = vp.l_r * 0.02 / 20.0
    slip = env["per_truck"]["V1"]["peak_slip_fraction"]
    assert slip["front"] == pytest.approx(alpha_f / peak_slip_angle(vp.B_f, vp.C_f, vp.D_f, vp.E_f))
    assert slip["rear"] == pytest.approx(alpha_r / peak_slip_angle(vp.B_r, vp.C_r, vp.D_r, vp.E_r))
    assert env["peak_slip_fraction"] == slip
    # delta_f_applied is the one used: without it, the command delta_f = 0
    cmd = metrics.slip_fractions(ts.drop(columns="delta_f_applied"), vp)["V1"]["front"]
    assert cmd == pytest.approx(
        vp.l_f * 0.02 / 20.0 / peak_slip_angle(vp.B_f, vp.C_f, vp.D_f, vp.E_f)
    )


def test_slip_past_the_tyre_peak_is_flagged_and_slow_rows_are_skipped():
    vp = VehicleParams()
    peak = peak_slip_angle(vp.B_f, vp.C_f, vp.D_f, vp.E_f)
    t = grid(0.0, 2.0)
    v_x = np.full(len(t), 20.0)
    v_x[:5] = 0.5  # below 1 m/s: left out (a huge slip otherwise)
    ts = frame(t, v_x=v_x, v_y=np.where(v_x < 1.0, 1.0, 0.0), delta_f_applied=1.2 * peak)
    env = metrics.envelope(ts, None, vp)
    assert env["peak_slip_fraction"]["front"] == pytest.approx(1.2)
    assert "slip_front" in env["exceeded"] and "slip_rear" not in env["exceeded"]


# -- lane changes ----------------------------------------------------------------------------------
W, T_LC, T0 = 3.5, 6.0, 10.0  # lane width [m], lane-change time [s], its start [s]


def lane_change_frame() -> pd.DataFrame:
    """y = W (s/T - sin(2 pi s/T) / (2 pi)) from T0 to T0 + T: a_y = 2 pi W/T^2 sin(2 pi s/T)."""
    t = grid(0.0, 25.0)
    s = np.clip(t - T0, 0.0, T_LC)
    w = 2 * math.pi / T_LC
    y = W * (s / T_LC - np.sin(w * s) / (2 * math.pi))
    v_y = W / T_LC * (1 - np.cos(w * s))
    lane = np.where(t >= T0, 1, 0)
    e_y = np.where(lane == 1, y - W, y)
    return frame(t, y=y, v_y=v_y, lane_target=lane, e_y=e_y)


def test_lane_change_known_duration_and_lateral_acceleration():
    ts = lane_change_frame()
    (lc,) = metrics.lane_changes(ts)
    w = 2 * math.pi / T_LC
    # ends at the first row within 0.2 m of the target centreline
    s_done = brentq(lambda s: W * (s / T_LC - math.sin(w * s) / (2 * math.pi)) - (W - 0.2),
                    0.0, T_LC)  # fmt: skip
    assert lc["vehicle"] == "V1" and lc["from_lane"] == 0 and lc["to_lane"] == 1
    assert lc["t_start"] == pytest.approx(T0) and lc["finished"] is True
    assert s_done <= lc["duration_s"] < s_done + DT
    assert lc["t_end"] == pytest.approx(T0 + lc["duration_s"])
    peak_a = 2 * math.pi * W / T_LC**2  # [m/s^2], at s = T/4
    assert lc["lateral_excess_max_mps2"] == pytest.approx(peak_a, rel=1e-3)
    # 0.5 s mean of a_y = (v_y(t + 0.5) - v_y(t)) / 0.5, largest centred on s = T/4
    h = 0.25
    assert lc["lateral_excess_05s_max_mps2"] == pytest.approx(
        peak_a * math.sin(w * h) / (w * h), rel=1e-9
    )
    # 0.5 s averaged jerk: largest around s = T/2 (jerk = -peak_a w cos(w s) there):
    # (a_y(c + h) - a_y(c - h)) / 0.5 = 4 peak_a sin(w h) |cos(w (c - T/2))|; each a_y is a step's
    # difference quotient at mid-step (peak_a sin(w s) times sinc(w dt / 2)), so the window
    # centres c lie half a step off T/2
    sinc = math.sin(w * DT / 2) / (w * DT / 2)
    jerk = 4 * peak_a * math.sin(w * h) * sinc * math.cos(w * DT / 2)
    assert lc["lateral_jerk_05s_max_mps3"] == pytest.approx(jerk, rel=1e-9)
    env = metrics.envelope(ts, None, VehicleParams())
    assert env["lane_changes"] == [lc] and env["exceeded"] == []
    # a 2 s lane change is beyond UN R79's 1 m/s^2 excess
    fast = ts.copy()
    fast["v_y"] = fast["v_y"] * 9.0
    assert "lane_change_lateral_excess" in metrics.envelope(fast, None, VehicleParams())["exceeded"]


def test_lane_change_unfinished_and_too_long():
    ts = lane_change_frame()
    ts.loc[ts["t"] > T0, "e_y"] = -1.0  # never reaches the target centreline
    (lc,) = metrics.lane_changes(ts)
    assert lc["finished"] is False and lc["t_end"] is None and lc["duration_s"] is None
    env = metrics.envelope(ts, None, VehicleParams())
    assert "lane_change_unfinished" in env["exceeded"]
    ts.loc[ts["t"] >= T0 + 10.0, "e_y"] = 0.0  # done after exactly 10 s: not below 10 s
    (lc,) = metrics.lane_changes(ts)
    assert lc["duration_s"] == pytest.approx(10.0)
    assert "lane_change_duration" in metrics.envelope(ts, None, VehicleParams())["exceeded"]


def test_lane_change_interrupted_by_the_next_one():
    """An abort back to the old lane: the first is unfinished, the second is its own."""
    ts = lane_change_frame()
    back = ts["t"] >= T0 + 2.0
    ts.loc[back, "lane_target"] = 0
    ts.loc[back, "e_y"] = np.where(ts.loc[back, "t"] < T0 + 2.8 - 1e-9, 1.0, 0.1)
    first, second = metrics.lane_changes(ts)
    assert first["finished"] is False and (first["from_lane"], first["to_lane"]) == (0, 1)
    assert second["t_start"] == pytest.approx(T0 + 2.0) and second["finished"] is True
    assert second["duration_s"] == pytest.approx(0.8)


# -- string stability ------------------------------------------------------------------------------
def chain() -> pd.DataFrame:
    """V1 (behind the uncontrolled leader), V2 behind V1, V3 behind V2; 0-10 s and 10-20 s.

    0-10 s: a_x = 0.2, 0.3, 0.15 m/s^2 (then 0 m/s^2), e_x peaks 1.0, 0.5, 0.6 m; 10-20 s:
    V1 still, V2 and V3 0.1 and 0.3 m/s^2; 20-22 s: a window too short to count.
    """
    t = grid(0.0, 22.0)
    parts = []
    spec = {  # vehicle: (predecessor, a_x in 0-10 s, a_x in 10-20 s, peak e_x in 0-10 s)
        "V1": ("V0", 0.2, 0.0, 1.0),
        "V2": ("V1", 0.3, 0.1, 0.5),
        "V3": ("V2", 0.15, 0.3, 0.6),
    }
    for vid, (pred, a1, a2, e1) in spec.items():
        v_x = 20.0 + a1 * np.clip(t, 0.0, 5.0) + a2 * np.clip(t - 10.0, 0.0, 5.0)
        v_x = v_x - 5.0 * np.clip(t - 20.0, 0.0, 1.0)  # a hard brake in the short window
        e_x = np.where(t < 10.0, e1 * np.sin(math.pi * t / 10.0), 0.01)
        parts.append(frame(t, vid, v_x=v_x, e_x=e_x, predecessor=pred))
    return pd.concat(parts, ignore_index=True)


def chain_events() -> pd.DataFrame:
    return events(
        (10.0, "V3", "vehicle-following", "gap-generation", "cut-in requested"),
        (12.0, "V3", "vehicle-following", "vehicle-following", "predecessor switch"),  # no cut
        (20.0, "V3", "gap-generation", "vehicle-following", "done"),
    )


def test_string_stability_known_ratios():
    ss = metrics.string_stability(chain(), chain_events())
    assert [(w["t_start"], w["t_end"]) for w in ss["windows"]] == [(0.0, 10.0), (10.0, 20.0)]
    first, second = ({p["vehicle"]: p for p in w["pairs"]} for w in ss["windows"])
    assert set(first) == {"V2", "V3"}  # V1 follows the leader, not a controlled truck
    assert first["V2"]["predecessor"] == "V1" and first["V3"]["predecessor"] == "V2"
    assert first["V2"]["accel_ratio"] == pytest.approx(1.5)
    assert first["V3"]["accel_ratio"] == pytest.approx(0.5)
    assert first["V2"]["spacing_error_ratio"] == pytest.approx(0.5)
    assert first["V3"]["spacing_error_ratio"] == pytest.approx(1.2)
    # 10-20 s: V1's peak a_x is 0 and every e_x peak 0.01 m: below 0.05, no ratio
    assert second["V2"]["accel_ratio"] is None
    assert second["V3"]["accel_ratio"] == pytest.approx(3.0)
    assert second["V3"]["spacing_error_ratio"] is None
    assert ss["max_accel_ratio"] == pytest.approx(3.0)
    assert ss["max_spacing_error_ratio"] == pytest.approx(1.2)
    env = metrics.envelope(chain(), chain_events(), VehicleParams())
    assert {"string_stability_accel", "string_stability_spacing_error"} <= set(env["exceeded"])
    assert env["string_stability"] == ss


def test_string_stability_needs_one_controlled_predecessor_throughout():
    ts = chain()
    ts.loc[(ts["vehicle"] == "V3") & (ts["t"] > 3.0) & (ts["t"] < 4.0), "predecessor"] = "X9"
    ss = metrics.string_stability(ts, chain_events())
    assert [p["vehicle"] for p in ss["windows"][0]["pairs"]] == ["V2"]
    assert metrics.string_stability(ts, None)["windows"][0]["t_end"] == pytest.approx(22.0)


def test_string_stability_measures_what_the_sources_pass_on():
    """V2 opens a gap in 0-10 s (a source: not measured there); V3 behind it is. Once V2 stops
    manoeuvring at 10 s a new window starts, in which V2 is measured again."""
    ts = chain()
    ts["manoeuvring"] = (ts["vehicle"] == "V2") & (ts["t"] < 10.0)
    ss = metrics.string_stability(ts, None)
    assert [(w["t_start"], w["t_end"]) for w in ss["windows"]] == [(0.0, 10.0), (10.0, 22.0)]
    first, second = ({p["vehicle"]: p for p in w["pairs"]} for w in ss["windows"])
    assert set(first) == {"V3"} and first["V3"]["accel_ratio"] == pytest.approx(0.5)
    assert set(second) == {"V2", "V3"}
    # each start and end of a source's manoeuvre cuts; windows under 5 s are left out
    ts["manoeuvring"] = (ts["vehicle"] == "V3") & (
        ts["t"].between(2.0, 2.5) | ts["t"].between(12.0, 12.5)
    )
    windows = metrics.string_stability(ts, None)["windows"]
    assert [(w["t_start"], w["t_end"]) for w in windows] == [(2.55, 12.0), (12.55, 22.0)]
    assert all("V3" in {p["vehicle"] for p in w["pairs"]} for w in windows)


# -- breaks, events, JSON --------------------------------------------------------------------------
def test_a_break_in_t_is_not_differenced_across():
    """5 s, a 5 s hole in which SUMO drove the truck from 20 to 25 m/s, 5 s more."""
    t1, t2 = grid(0.0, 5.0), grid(10.0, 15.0)
    ts = pd.concat([frame(t1, v_x=20.0), frame(t2, v_x=25.0)], ignore_index=True)
    acc = metrics.accelerations(ts)
    assert len(acc) == len(t1) - 1 + len(t2) - 1
    assert np.allclose(acc["a_x"], 0.0) and sorted(acc["segment"].unique()) == [0, 1]
    assert not ((acc["t"] > 5.0) & (acc["t"] < 10.0)).any()
    env = metrics.envelope(ts, None, VehicleParams())
    assert env["overall"]["a_x_max_mps2"] == 0.0 and env["overall"]["jerk_1s_max_mps3"] == 0.0
    assert env["overall"]["a_x_2s_min_mps2"] == 0.0
    # a 2 s window needs 2 s of one stretch: stretches of 1 s have no 2 s figure
    short = pd.concat([frame(grid(0.0, 1.0)), frame(grid(5.0, 6.0))], ignore_index=True)
    o = metrics.envelope(short, None, VehicleParams())["overall"]
    assert o["a_x_2s_min_mps2"] is None and o["a_x_min_mps2"] == 0.0
    # rows out of order are sorted; an irregular but short step (1.4 dt) is no break
    t3 = np.concatenate([grid(0.0, 1.0), grid(1.07, 2.07)])
    assert metrics.accelerations(frame(t3[::-1], v_x=20.0))["segment"].nunique() == 1


def test_event_counts():
    ev = events(
        (1.0, "V1", "", "", "limit: F_x at F_x_max"),
        (2.0, "V1", "", "", "limit: delta_f rate"),
        (3.0, "V2", "lane-changing", "vehicle-following", "abort: gap closed"),
        (4.0, "V3", "", "", "fault: V2 link lost"),
        (5.0, "V3", "", "", "emergency braking: gap below 5 m"),
        (5.5, "V3", "", "", "braking ahead: V3 brakes at 1.2 m/s^2 at least"),
        (6.0, "V2", "vehicle-following", "gap-generation", "cut-in of V2 behind V1 requested"),
        (7.0, "X1", "", "", "limit: an intruder"),
        (8.0, "V1", "", "", "a limit: not a prefix"),
        (9.0, "V2", "", "", "limit: V2 held at the lane's speed limit 25.0 m/s (speed-lane)"),
        (9.5, "V4", "", "", "limit: V4 held at the trucks' speed limit 22.2 m/s (speed-truck)"),
        (9.6, "V4", "", "", "a truck that says (speed-vtype) without the prefix"),
        (9.7, "V4", "", "", "queued: cut-out of V4 to lane 1 waits for cut-in of V2 behind V1"),
    )
    c = metrics.event_counts(ev, ["V1", "V2", "V3", "V4"])
    speeds = {"limit_speed_lane": 0, "limit_speed_vtype": 0, "limit_speed_truck": 0,
              "limit_speed_curve": 0, "limit_speed_vehicle": 0}  # fmt: skip
    assert c["overall"] == {"limit": 5, "abort": 1, "fault": 1, "emergency_braking": 1,
                            "braking_ahead": 1, "injected_fault": 0, "trigger_not_fired": 0, "replan": 0,
                            "queued": 1, **speeds, "limit_speed_lane": 1,
                            "limit_speed_truck": 1}  # fmt: skip
    assert c["per_truck"]["V1"] == {"limit": 2, "abort": 0, "fault": 0, "emergency_braking": 0,
                                    "braking_ahead": 0, "injected_fault": 0, "trigger_not_fired": 0, "replan": 0,
                                    "queued": 0, **speeds}  # fmt: skip
    assert c["per_truck"]["V2"]["limit_speed_lane"] == 1 and c["per_truck"]["V2"]["limit"] == 1
    assert c["per_truck"]["V4"]["limit_speed_truck"] == 1 and c["per_truck"]["V4"]["limit"] == 1
    assert c["per_truck"]["V2"]["abort"] == 1 and c["per_truck"]["V3"]["fault"] == 1
    assert c["per_truck"]["V3"]["emergency_braking"] == 1
    assert c["per_truck"]["V3"]["limit"] == 0
    assert c["per_truck"]["X1"]["limit"] == 1
    none = metrics.event_counts(None, ["V1"])
    assert none["overall"] == dict.fromkeys(c["overall"], 0)
    env = metrics.envelope(frame(grid(0.0, 9.0)), ev, VehicleParams())
    assert env["events"] == c["overall"] and env["per_truck"]["V1"]["events"]["limit"] == 2


def braking_frame(vehicle: str, decel: float) -> pd.DataFrame:
    """25 m/s; from 5 to 6 s braking at ``decel``, from 6 to 7 s at 4 m/s^2 (the way back), from
    7 to 12 s at 1 m/s^2."""
    t = grid(0.0, 20.0)
    a = np.where(t < 5.0, 0.0, np.where(t < 6.0, decel, np.where(t < 7.0, 4.0,
                 np.where(t < 12.0, 1.0, 0.0))))  # fmt: skip
    v_x = 25.0 - np.concatenate([[0.0], np.cumsum(a[:-1] * DT)])  # [m/s]
    return frame(t, vehicle=vehicle, v_x=v_x)


def test_normal_driving_leaves_out_the_emergency_braking():
    """The emergency rows of one truck, widened by the 2 s window on both sides, are left out of
    ``normal_driving`` for that truck alone, as a break; everything else counts."""
    ts = pd.concat([braking_frame("V1", 5.5), braking_frame("V2", 3.0)], ignore_index=True)
    ts = ts.sample(frac=1.0, random_state=1).reset_index(drop=True)  # any row order
    flags = (ts["vehicle"] == "V1") & (ts["t"] >= 5.0) & (ts["t"] < 6.0 - 1e-9)  # V1's emergency
    env = metrics.envelope(ts, None, VehicleParams(), emergency=flags.to_numpy())
    nd = env["normal_driving"]
    assert nd["margin_s"] == 2.0
    assert nd["emergency_intervals"] == [{"vehicle": "V1", "t_start": 5.0, "t_end": 5.95}]
    assert metrics.emergency_intervals(ts, list(flags)) == nd["emergency_intervals"]
    with pytest.raises(ValueError, match="one flag per row"):
        metrics.emergency_intervals(ts, flags.to_numpy()[1:])
    o, n = env["overall"], nd["overall"]
    assert o["a_x_min_mps2"] == pytest.approx(-5.5) and o["a_x_2s_min_mps2"] < -3.5
    # V1's braking and its way back (5-8 s) are out; V2's 3 m/s^2 and 4 m/s^2 are normal driving
    assert n["a_x_min_mps2"] == pytest.approx(-4.0)
    assert n["a_x_2s_min_mps2"] == pytest.approx(-3.5)  # V2, 5-7 s: (3 + 4) / 2
    v1 = metrics.normal_driving(metrics.accelerations(ts[ts["vehicle"] == "V1"]),
                                nd["emergency_intervals"], DT)["overall"]  # fmt: skip
    assert v1["a_x_min_mps2"] == pytest.approx(-1.0)  # V1 left: its 1 m/s^2 from 8 s on
    assert v1["a_x_2s_min_mps2"] == pytest.approx(-1.0)
    assert v1["jerk_1s_max_mps3"] == pytest.approx(1.0)  # the end of it at 12 s, nothing across
    # the way back is within the widening: windows of 0.5 s would have let its 4 m/s^2 in
    narrow = metrics.EnvelopeLimits(deceleration_window_s=0.5, jerk_window_s=0.5,
                                    lateral_jerk_window_s=0.5)  # fmt: skip
    acc1 = metrics.accelerations(ts[ts["vehicle"] == "V1"])
    assert metrics.normal_driving(acc1, nd["emergency_intervals"], DT, narrow)["overall"][
        "a_x_min_mps2"] == pytest.approx(-4.0)  # fmt: skip
    # without emergency rows: as overall
    for none in (None, np.zeros(len(ts), dtype=bool)):
        plain = metrics.envelope(ts, None, VehicleParams(), emergency=none)
        assert plain["normal_driving"]["overall"] == plain["overall"] == o
        assert plain["normal_driving"]["emergency_intervals"] == []


def test_envelope_is_json_without_nan():
    ts = pd.concat([chain(), lane_change_frame().assign(vehicle="V4")], ignore_index=True)
    ts.loc[ts.index[:5], "e_x"] = np.nan  # NaN in the inputs becomes no NaN in the outputs
    ts.loc[ts["vehicle"] == "V4", "v_x"] = 0.5  # too slow for slip angles: None
    env = metrics.envelope(ts, chain_events(), VehicleParams())
    text = json.dumps(env, allow_nan=False)
    assert json.loads(text) == env
    assert set(env) == {"overall", "per_truck", "lane_changes", "string_stability",
                        "peak_slip_fraction", "events", "normal_driving", "exceeded",
                        "limits"}  # fmt: skip
    assert set(env["per_truck"]) == {"V1", "V2", "V3", "V4"}
    assert env["per_truck"]["V4"]["peak_slip_fraction"] == {"front": None, "rear": None}
    # an empty run: every figure None, nothing exceeded
    empty = metrics.envelope(frame([]), None, VehicleParams())
    json.dumps(empty, allow_nan=False)
    assert empty["exceeded"] == [] and empty["overall"]["a_x_min_mps2"] is None
    assert empty["lane_changes"] == [] and empty["string_stability"]["windows"] == []


def test_recorder_columns_are_appended():
    assert TIMESERIES_COLUMNS[-8:] == ["F_x_applied", "delta_f_applied", "kappa", "manoeuvring",
                                      "lane_gap", "outer_status", "inner_status", "platoon"]  # fmt: skip
    assert EVENT_COLUMNS == ["t", "vehicle", "from_phase", "to_phase", "reason", "platoon"]
    assert TIMESERIES_COLUMNS.index("fallback") == 22  # the existing columns keep their place


def test_run_figures_has_the_acceleration_panel(tmp_path):
    from platoon_cosim.plots import run_figures

    ts = pd.concat([chain(), lane_change_frame().assign(vehicle="V4")], ignore_index=True)
    ts["inner_solve_s"] = 1e-3
    ts["outer_solve_s"] = np.nan
    paths = run_figures(ts, tmp_path, "synthetic")
    assert [p.name for p in paths] == ["run.png", "timing.png"]
    assert all(p.stat().st_size > 0 for p in paths)


def test_min_time_to_collision_from_the_gap_ahead():
    """A truck closing at 2 m/s on the vehicle ahead from 30 m to 10 m: TTC 5 s at the end;
    a new vehicle ahead (the gap jumps) is not closing."""
    from platoon_cosim.recorder import min_time_to_collision

    t = np.arange(0.0, 10.0 + 1e-9, 0.05)
    gap = 30.0 - 2.0 * t
    gap[100] = 3.0  # a car cuts in for one step: a jump, not a closing speed
    ts = pd.DataFrame({"t": t, "vehicle": "V1", "lane_gap": gap})
    assert min_time_to_collision(ts, 0.05) == pytest.approx(10.0 / 2.0, rel=1e-6)
    opening = ts.assign(lane_gap=10.0 + 2.0 * t)
    assert min_time_to_collision(opening, 0.05) is None
