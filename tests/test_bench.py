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
from typing import Any

import numpy as np
import pytest

from controllers.kinematics import OuterLoopParams
from controllers.nmpc import InnerLoopParams
from controllers.qp import DEFAULT_BACKEND
from controllers.vehicle import VehicleParams, plant_step
from platoon_cosim import bench
from platoon_cosim.cli import build_parser, main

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
    assert set(doc["nmpc"]) == LOOP_KEYS | {"cost_gap"}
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
