"""``platoon-cosim bench``: the JSON contract and agreement of the solvers (no timing assertions).

The benchmark runs once per session (its short version: about 10 s, plus compiling the casadi C
code into the session's temporary cache). Speed belongs in ``benchmarks/``; here only the keys,
the types and that the fast solvers give the same answers as their baselines are checked.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import runpy
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controllers.envelope import inner_limits
from controllers.kinematics import OuterLoopParams
from controllers.nmpc import InnerLoopParams, Nmpc
from controllers.plant import TruckPlant
from controllers.qp import DEFAULT_BACKEND
from controllers.terminal import gamma_h
from controllers.vehicle import VehicleParams, plant_step
from platoon_cosim import bench
from platoon_cosim.cli import build_parser, main
from platoon_cosim.config import ControllerConfig

LOOP_KEYS = {"solver", "median_s", "p99_s", "max_s", "baseline", "speedup"}
BASELINE_KEYS = {"solver", "median_s", "p99_s"}
REALTIME_KEYS = {"tau1_s", "tau2_s", "dmpc_p99_share", "nmpc_p99_share"}


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(["bench", "--json"])
    assert status == 0
    text = out.getvalue()
    assert text.count("\n") == 1  # one JSON object on one line, nothing else on stdout
    parsed: dict[str, Any] = json.loads(text)
    return parsed


def _positive_float(x: object) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0.0


def test_json_keys_and_types(doc: dict[str, Any]) -> None:
    assert {"dmpc", "nmpc", "realtime"} <= set(doc)
    assert doc["quick"] is True
    assert set(doc["dmpc"]) == LOOP_KEYS | {"max_diff"}
    assert set(doc["nmpc"]) == LOOP_KEYS | {"cost_gap", "truck"}
    assert doc["nmpc"]["truck"] == "default"  # what the scenarios run
    assert set(doc["realtime"]) == REALTIME_KEYS
    for loop in ("dmpc", "nmpc"):
        d = doc[loop]
        assert set(d["baseline"]) == BASELINE_KEYS
        for key in ("median_s", "p99_s", "max_s", "speedup"):
            assert _positive_float(d[key]), (loop, key, d[key])
        for key in ("median_s", "p99_s"):
            assert _positive_float(d["baseline"][key]), (loop, key)
        assert d["median_s"] <= d["p99_s"] <= d["max_s"]
        assert d["speedup"] == pytest.approx(d["baseline"]["median_s"] / d["median_s"])
    for key in REALTIME_KEYS:
        assert _positive_float(doc["realtime"][key]), key


def test_solver_names(doc: dict[str, Any]) -> None:
    assert doc["dmpc"]["solver"] == DEFAULT_BACKEND
    assert doc["dmpc"]["baseline"]["solver"] == "qpsolvers:quadprog"
    assert doc["nmpc"]["solver"] == "gauss-newton"
    assert doc["nmpc"]["baseline"]["solver"] == "ipopt"


def test_fast_solvers_agree_with_their_baselines(doc: dict[str, Any]) -> None:
    assert isinstance(doc["dmpc"]["max_diff"], float)
    assert doc["dmpc"]["max_diff"] < 1e-6  # the same QP solved: u(0|k) to solver accuracy
    assert isinstance(doc["nmpc"]["cost_gap"], float)
    assert abs(doc["nmpc"]["cost_gap"]) < 0.05  # real-time iteration vs IPOPT, closed loop


def test_realtime_shares_are_p99_over_the_periods(doc: dict[str, Any]) -> None:
    rt = doc["realtime"]
    assert rt["tau1_s"] == OuterLoopParams().tau1 == 0.5
    assert rt["tau2_s"] == InnerLoopParams().tau2 == 0.05
    assert rt["dmpc_p99_share"] == pytest.approx(doc["dmpc"]["p99_s"] / rt["tau1_s"])
    assert rt["nmpc_p99_share"] == pytest.approx(doc["nmpc"]["p99_s"] / rt["tau2_s"])


def test_human_summary(
    doc: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls: list[bool] = []

    def canned(quick: bool = True) -> dict[str, Any]:
        calls.append(quick)
        return doc

    monkeypatch.setattr(bench, "bench_summary", canned)
    assert main(["bench"]) == 0
    out = capsys.readouterr().out
    assert calls == [True]
    assert "DMPC" in out and "NMPC" in out and "real-time" in out
    assert DEFAULT_BACKEND in out and "ipopt" in out
    assert main(["bench", "--full"]) == 0 and calls[-1] is False
    assert main(["bench", "--quick"]) == 0 and calls[-1] is True


def test_quick_and_full_exclude_each_other() -> None:
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["bench", "--quick", "--full"])
    assert info.value.code == 2


def test_lateral_reference_is_the_steady_state_of_the_plant() -> None:
    # Constant small steer at constant speed: the plant settles on v_y / gamma = the lever of
    # the linearised single-track model, which the benchmark's v_y^r uses.
    p = VehicleParams()
    state = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    for _ in range(400):  # 20 s, F_x = 0 keeps v_x (nearly) constant
        state = plant_step(state, [0.0, 0.002], 0.05, p)
    v_x, v_y, gamma = state[3:]
    assert gamma > 0.0
    lever = bench._understeer_lever(np.array(v_x), p)
    assert v_y / gamma == pytest.approx(float(lever), rel=2e-2)


@pytest.mark.parametrize("quick", [True, False])
def test_reference_manoeuvres(quick: bool) -> None:
    p = VehicleParams()
    ref = bench.nmpc_reference(quick)
    assert ref.steps >= (200 if quick else 400)
    tau2 = InnerLoopParams().tau2
    t = tau2 * np.arange(ref.steps + 1)
    r = ref(t, p)
    assert r.shape == (ref.steps + 1, 3)
    np.testing.assert_allclose(r[0], [ref.v0, 0.0, 0.0])
    np.testing.assert_allclose(r[-1], [ref.v0, 0.0, 0.0], atol=1e-12)  # back to the start
    assert r[:, 0].max() == pytest.approx(ref.v0 + 3.0)
    assert np.abs(r[:, 2]).max() == pytest.approx(0.05, rel=1e-2)
    assert abs(np.sum(r[:, 2]) * tau2) < 1e-9  # each lane change turns back to the heading
    assert np.all(np.abs(np.diff(r, axis=0)) < [0.2, 0.01, 0.005])  # smooth on the inner grid


# --- benchmarks/bench_nmpc.py: the default truck's case (keys and agreement, never timings) ---

BENCH_NMPC = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_nmpc.py"
TIMING_KEYS = ("median_s", "p99_s", "max_s")


@pytest.fixture(scope="module")
def nmpc_doc() -> dict[str, Any]:
    """``benchmarks/bench_nmpc.py --quick --json --repeats 1``, run as a script."""
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setattr(sys, "argv", [str(BENCH_NMPC), "--quick", "--json", "--repeats", "1"])
        runpy.run_path(str(BENCH_NMPC), run_name="__main__")
    parsed: dict[str, Any] = json.loads(out.getvalue())
    return parsed


def test_nmpc_quick_json_holds_the_default_truck(nmpc_doc: dict[str, Any]) -> None:
    assert nmpc_doc["quick"] is True
    for v in bench.NMPC_VARIANTS:  # the paper's case is still there
        assert all(_positive_float(nmpc_doc[v][k]) for k in TIMING_KEYS), v
    case = nmpc_doc["default_truck"]
    assert case["quick"] is True and case["repeats"] == 1
    assert set(case["solvers"]) == {"gauss-newton", "ipopt"}
    assert case["fast"] == case["recorded_with"] == "gauss-newton"
    for name, r in case["solvers"].items():
        for key in (*TIMING_KEYS, "speedup", "cost"):
            assert _positive_float(r[key]), (name, key, r[key])
        assert r["median_s"] <= r["p99_s"] <= r["max_s"]
        assert r["fallbacks"] == r["loop_fallbacks"] == 0, name
    inner = ControllerConfig.truck().inner_loop
    assert case["solvers"]["gauss-newton"]["max_iterations"] == inner.max_iterations == 3
    assert case["truck"]["m_kg"] == 18000.0
    assert case["reference"]["steps"] == 200
    assert case["reference"]["plant"] == "controllers.plant.TruckPlant"
    for key in ("median_s", "p99_s"):
        assert _positive_float(case["envelope_s"][key]), key


def test_nmpc_default_truck_verdict_field(nmpc_doc: dict[str, Any]) -> None:
    case = nmpc_doc["default_truck"]
    assert case["target_p99_s"] == 0.5e-3
    assert isinstance(case["target_met"], bool)
    p99 = case["solvers"]["gauss-newton"]["p99_s"]
    assert case["target_met"] == (p99 <= case["target_p99_s"])  # consistent, whatever the speed
    assert case["verdict"] == bench.truck_verdict(p99)[1]
    assert case["verdict"].startswith("target p99 <= 0.5 ms: ")


def test_nmpc_default_truck_exercises_the_envelope(nmpc_doc: dict[str, Any]) -> None:
    case = nmpc_doc["default_truck"]
    bind = case["binding"]
    assert set(bind) == {*bench.BINDING_NAMES, "steps"} and bind["steps"] == 200
    # the reference asks for more than the engine and the envelope give: some steps are at the
    # force bound and at the jerk limit, not all
    assert 0 < bind["force-max"] < bind["steps"]
    assert 0 < bind["jerk"] < bind["steps"]
    # up to 3 Gauss-Newton iterations give IPOPT's closed loop
    assert abs(case["solvers"]["gauss-newton"]["cost_gap"]) < 1e-2


def test_nmpc_table_prints_both_cases_and_the_verdict(nmpc_doc: dict[str, Any]) -> None:
    text = bench.format_nmpc_table(nmpc_doc)
    lines = text.splitlines()
    assert "Default truck, ControllerConfig.truck()" in text
    assert any(line.startswith("per case") and "p50" in line for line in lines)
    assert any("paper: Table II truck" in line for line in lines)
    assert any("default truck: ControllerConfig.truck()" in line for line in lines)
    assert lines[-1].endswith(nmpc_doc["default_truck"]["verdict"])
    without = {k: v for k, v in nmpc_doc.items() if k != "default_truck"}
    assert "Default truck" not in bench.format_nmpc_table(without)  # older results still render


def test_truck_verdict_wording() -> None:
    assert bench.truck_verdict(0.4e-3) == (True, "target p99 <= 0.5 ms: met (measured 0.400 ms)")
    assert bench.truck_verdict(0.5e-3)[0] is True
    met, text = bench.truck_verdict(0.61e-3)
    assert not met and text == "target p99 <= 0.5 ms: NOT met (measured 0.610 ms)"


def test_truck_closed_loop_is_the_cosimulation_step() -> None:
    # closed_loop_nmpc calls the NMPC as TruckController.step does: limits with the previous
    # net command, the resistance fed forward on top of the net force.
    config = ControllerConfig.truck()
    vehicle, inner, env = config.vehicle, config.inner_loop, config.envelope
    assert env is not None
    nmpc = Nmpc(vehicle, inner, gamma_h(inner, vehicle))
    plant = TruckPlant(vehicle, inner.tau2, bench.PLANT_SUBSTEPS)
    ref = bench.truck_reference(quick=True)
    short = bench.InnerReference("short", 30, ref.v0, ref.speed_steps, ref.lane_changes)
    run = bench.closed_loop_nmpc(nmpc, plant, short, env)
    problems = run.problems
    assert np.isnan(problems.u_prev[0]).all() and np.isfinite(problems.u_prev[1:]).all()
    v_x = run.state[:-1, 3]
    net = run.inputs - np.stack([[vehicle.resistance(float(v)), 0.0] for v in v_x])
    np.testing.assert_allclose(problems.u_prev[1:], net[:-1], rtol=1e-12, atol=1e-6)
    for k in range(1, len(problems)):  # each command within the envelope's limits of its step
        limits = inner_limits(vehicle, env, float(v_x[k]), u_prev=tuple(problems.u_prev[k]))
        assert limits.F_min - 1e-6 <= net[k, 0] <= limits.F_max + 1e-6
        assert abs(net[k, 0] - problems.u_prev[k, 0]) <= limits.F_rate * inner.tau2 + 1e-6
    np.testing.assert_allclose(run.state[0, 3:], [ref.v0, 0.0, 0.0])


def test_truck_reference_keeps_the_lane_change_comfort_limit() -> None:
    vehicle, env = VehicleParams.default_truck(), ControllerConfig.truck().envelope
    assert env is not None
    tau2 = InnerLoopParams().tau2
    for quick in (True, False):
        ref = bench.truck_reference(quick)
        r = ref(np.asarray(tau2 * np.arange(ref.steps + 1), dtype=np.float64), vehicle)
        np.testing.assert_allclose(r[0], [ref.v0, 0.0, 0.0])
        assert np.max(np.abs(r[:, 0] * r[:, 2])) <= env.a_lat_max + 1e-9  # v_x gamma, UN R79
        assert np.abs(r[:, 2]).max() > 0.0 and np.ptp(r[:, 0]) >= 4.0 - 1e-9
