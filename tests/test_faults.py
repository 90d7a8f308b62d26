"""Fault injection in SUMO for real: the supervisor's faults and minimal-risk manoeuvres.

Each case is ``cut_in_constant_speed`` (V1, V3 behind the leader at 20 m/s; V2 cuts in behind V1
at 40 s) with one ``[[fault]]`` injected into a truck's plant (``controllers.plant``). Asserted:
the injection and the fault are events, the faulted truck brakes to standstill inside the
envelope (its minimal-risk manoeuvre) or is handed back to SUMO's driver, the platoon's
manoeuvres stop, and no platoon truck collides with anything.
"""

from __future__ import annotations

import re
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_cosim import ROOT, run_cli

from controllers.coordinator import STANDSTILL_GAP
from controllers.supervisor import FaultParams
from platoon_cosim import metrics

MRM = FaultParams()

#: case -> (the [[fault]] table, end [s])
CASES = {
    "drive-lost": ('vehicle = "V1"\nt = 20.0\nkind = "actuator"\nactuator = "drive"\n'
                   'mode = "lost"', 50.0),
    "yaw-disturbance": ('vehicle = "V1"\nt = 20.0\nkind = "yaw-disturbance"\nyaw_rate = 1.0', 45.0),
    "steering-stuck-in-lane-change": ('vehicle = "V2"\nt = 50.0\nkind = "actuator"\n'
                                      'actuator = "steering"\nmode = "stuck"', 70.0),
    "spin": ('vehicle = "V1"\nt = 20.0\nkind = "yaw-disturbance"\nyaw_rate = 3.0', 45.0),
    "small-gust": ('vehicle = "V1"\nt = 20.0\nkind = "yaw-disturbance"\nyaw_rate = 0.05', 70.0),
}  # fmt: skip


def injected(name: str) -> float:
    """When case ``name``'s fault is injected: its table's ``t`` [s]."""
    return float(re.search(r"^t = ([\d.]+)$", CASES[name][0], re.M)[1])


class Run:
    """A finished run's outputs."""

    def __init__(self, out: Path, summary: dict) -> None:
        self.out, self.summary = out, summary
        self.events = pd.read_csv(out / "events.csv")
        self.ts = pd.read_parquet(out / "timeseries.parquet")

    def reasons(self, prefix: str) -> pd.DataFrame:
        return self.events[self.events["reason"].str.startswith(prefix)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Run]:
    root = tmp_path_factory.mktemp("faults")

    def one(name: str) -> Run:
        folder = root / name
        shutil.copytree(ROOT / "cut_in_constant_speed", folder)
        table, end = CASES[name]
        with (folder / "platoon.toml").open("a") as f:
            f.write(f"\n[[fault]]\n{table}\n")
        out = root / f"{name}-out"
        return Run(out, run_cli(folder, out, end))

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(CASES, pool.map(one, CASES), strict=True))


def fault_time(run: Run, vid: str) -> float:
    f = run.reasons(f"fault: {vid} ")
    assert len(f) >= 1, run.events.to_string()
    return float(f["t"].iloc[0])


def min_gap_behind(run: Run, vid: str) -> float:
    """Smallest bumper gap of the trucks that follow ``vid`` [m]."""
    g = run.ts[run.ts["predecessor"] == vid]["gap"]
    return float(g.min())


@pytest.mark.parametrize("name", list(CASES))
def test_no_platoon_collision_and_events_counted(runs, name):
    run = runs[name]
    assert run.summary["collisions_platoon"] == 0, run.summary["collisions"]
    counts = run.summary["envelope"]["events"]
    assert counts["injected_fault"] == 1
    assert counts["fault"] == len(run.reasons("fault: "))
    assert len(run.reasons("injected: ")) == 1


def test_lost_drive_is_found_and_the_truck_stops_in_its_lane(runs):
    run = runs["drive-lost"]
    t_f = fault_time(run, "V1")
    why = run.reasons("fault: V1 ")["reason"].iloc[0]
    assert why.startswith("fault: V1 drive/brake force 0.0 kN where the commands give")
    assert "minimal-risk manoeuvre: braking to standstill in lane 0" in why
    # README: "found 2 s after it fails, when the truck needs it" (measured 2.00 s): the twin's
    # deviation rises to force_deviation on a ramp of about 0.17 m/s^2 per s (the truck slows
    # and asks for more drive), so 0.2 s is 0.03 m/s^2 of it, a tenth of the threshold [s]
    assert t_f - injected("drive-lost") == pytest.approx(2.0, abs=0.2)
    v1 = run.ts[run.ts["vehicle"] == "V1"].set_index("t")
    # the stop: about the manoeuvre's deceleration (2 s averages; the actuators' lags add a
    # little when it tracks the ramp), then standing
    acc = metrics.accelerations(run.ts)
    a = acc[(acc["vehicle"] == "V1") & (acc["t"] > t_f)]
    assert a["a_x"].rolling(40).mean().min() >= -1.25 * MRM.mrm_deceleration
    t_stop = t_f + 20.0 / MRM.mrm_deceleration + MRM.mrm_deceleration / (2 * MRM.mrm_jerk) + 2.0
    assert v1.loc[t_stop:, "v_x"].max() < 0.1
    assert v1.loc[t_f:, "e_y"].abs().max() < 0.2  # in its lane
    # V3 stops behind it, the standstill gap kept; the cut-in is refused
    assert min_gap_behind(run, "V1") >= STANDSTILL_GAP
    v3 = run.ts[run.ts["vehicle"] == "V3"].set_index("t")
    assert v3.loc[t_stop + 3.0 :, "v_x"].max() < 0.1
    # the cut-in candidate beside it does not stop with it: its slot moves ahead of V1
    v2 = run.ts[run.ts["vehicle"] == "V2"].set_index("t")
    assert v2.loc[t_stop:, "v_x"].min() > 15.0
    refused = run.reasons("request cut-in rejected: fault of V1")
    assert len(refused) == 1 and float(refused["t"].iloc[0]) == pytest.approx(40.0)
    assert run.summary["envelope"]["overall"]["a_x_2s_min_mps2"] >= -3.5


def test_yaw_disturbance_beyond_the_tyres_is_a_fault(runs):
    run = runs["yaw-disturbance"]
    t_f = fault_time(run, "V1")
    # README: "found in 0.3 s (slip beyond the tyre's peak)", measured 0.30 s: the rear slip
    # is 0.997 of the peak one step (0.05 s) before and 1.069 at it, 0.911 two steps before, so
    # the tolerance is two steps [s]
    assert t_f - injected("yaw-disturbance") == pytest.approx(0.3, abs=0.1)
    assert "slip angle" in run.reasons("fault: V1 ")["reason"].iloc[0]
    v1 = run.ts[run.ts["vehicle"] == "V1"].set_index("t")
    assert v1.loc[t_f + 14.0 :, "v_x"].max() < 0.1  # stopped
    assert v1["e_psi"].abs().max() < MRM.release_heading  # recovered, not spinning
    assert min_gap_behind(run, "V1") >= STANDSTILL_GAP


def test_a_stuck_steering_in_a_lane_change_aborts_it_and_the_follower_keeps_clear(runs):
    run = runs["steering-stuck-in-lane-change"]
    t_f = fault_time(run, "V2")
    # README: "found within 0.6 s" (measured 0.55 s): a deviation must last deviation_time
    # (0.5 s), and the commanded angle leaves the stuck one by steer_deviation within a step
    # (0.0202 rad at the injection, 0.035 rad a step later) [s]
    assert MRM.deviation_time <= t_f - injected("steering-stuck-in-lane-change") <= 0.6 + 1e-9
    why = run.reasons("fault: V2 ")["reason"].iloc[0]
    assert why.startswith("fault: V2 steering angle") and why.endswith(
        f"at {MRM.mrm_steering_deceleration:g} m/s^2"
    )  # it stops as fast as the envelope lets it
    abort = run.reasons("abort: cut-in of V2 behind V1 stopped by the fault of V2")
    assert len(abort) == 1
    # V3 behind V2's slot follows the faulted truck as soon as it may drift into its lane
    follows = run.reasons("intruder V2 ahead")
    assert len(follows) >= 1 and float(follows["t"].iloc[0]) <= t_f + 0.5
    v2 = run.ts[run.ts["vehicle"] == "V2"].set_index("t")
    assert v2["v_x"].iloc[-1] < 0.1


def test_a_spinning_truck_is_handed_back_to_sumo(runs):
    run = runs["spin"]
    released = run.reasons("fault: V1 heading error")
    assert len(released) == 1
    assert released["reason"].iloc[0].endswith("handed back to the driver model")
    t_r = float(released["t"].iloc[0])
    assert t_r - fault_time(run, "V1") < 1.0
    assert run.ts[(run.ts["vehicle"] == "V1") & (run.ts["t"] > t_r)].empty  # no longer ours
    # the run carries on with the others, which keep clear of it: SUMO puts the spun truck
    # 5.6 m ahead of V2 in its lane, closing at 6 m/s; V2's collision avoidance (an emergency
    # braking event) stops short of it, 0.6 m (README; measured 5.6 m and 0.61 m)
    after = run.ts[run.ts["t"] > t_r + 10.0]
    assert set(after["vehicle"]) == {"V2", "V3"}
    braking = run.reasons("emergency braking: V2")
    assert len(braking) >= 1
    gap = float(re.search(r"gap ([\d.]+) m", braking["reason"].iloc[0])[1])
    assert gap == pytest.approx(5.6, abs=0.3)  # [m]
    assert run.summary["min_gap_m"] == pytest.approx(0.6, abs=0.3)  # [m]


def test_a_small_gust_is_no_fault(runs):
    run = runs["small-gust"]
    assert run.reasons("fault: ").empty
    phases = run.events[run.events["from_phase"] != run.events["to_phase"]]["to_phase"].tolist()
    assert phases == ["gap-generation", "lane-changing", "vehicle-following"]
    v1 = run.ts[run.ts["vehicle"] == "V1"]
    assert np.abs(v1["e_y"]).max() < 0.1
