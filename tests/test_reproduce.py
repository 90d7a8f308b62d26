"""Section V.A reproduced: the paper's claims, asserted on the measured summaries."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from platoon_cosim.reproduce import CASES, COLUMNS, reproduce_outer_loop


@pytest.fixture(scope="module", params=[1, 2])
def reproduced(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"case{request.param}") / "out"
    doc = reproduce_outer_loop(request.param, out)
    return request.param, out, doc


def test_outputs_written(reproduced):
    case, out, doc = reproduced
    assert sorted(p.name for p in out.iterdir()) == [
        "figure.png",
        "summary.json",
        "trajectories.csv",
    ]
    df = pd.read_csv(out / "trajectories.csv")
    assert list(df.columns) == COLUMNS
    assert sorted(df["controller"].unique()) == ["dmpc", "dmpc-no-increment", "pid"]
    assert (df.groupby("controller").size() == 120).all()  # 60 s at tau1 = 0.5 s
    first = df[df["controller"] == "dmpc"].iloc[0]
    np.testing.assert_allclose(first[["e_x", "e_y", "e_psi"]].to_numpy(float), CASES[case].x0)
    assert json.loads((out / "summary.json").read_text()) == doc
    assert (out / "figure.png").stat().st_size > 10_000
    # no temporary folder left behind
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_proposed_dmpc_converges_within_bounds(reproduced):
    case, _, doc = reproduced
    s = doc["controllers"]["dmpc"]
    assert s["final_abs_max"] < 1e-6
    assert s["increment_violations"] == 0
    assert s["input_violations"] == 0
    assert s["fallback_steps"] == 0
    if case == 1:
        assert s["state_violations"] == 0 and s["softened_steps"] == 0
    else:  # infeasible start: softened, reported, and only at the start
        assert s["softened_steps"] >= 1
        assert s["state_violations"] <= s["softened_steps"]


def test_controller_b_violates_increments(reproduced):
    _, _, doc = reproduced
    assert doc["controllers"]["dmpc-no-increment"]["increment_violations"] > 0


def test_controller_a_violates_or_is_slowest(reproduced):
    _, _, doc = reproduced
    c = doc["controllers"]
    settle = {k: v["settling_time_s"] for k, v in c.items()}
    slowest = settle["pid"] is None or all(
        settle["pid"] > settle[k] for k in ("dmpc", "dmpc-no-increment")
    )
    violates = c["pid"]["increment_violations"] > 0 or c["pid"]["state_violations"] > 0
    assert slowest or violates
    # as measured here, both hold
    assert slowest and violates


def test_existing_output_refused_and_force_replaces(tmp_path):
    from platoon_cosim.errors import ScenarioError

    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    with pytest.raises(ScenarioError, match="exists"):
        reproduce_outer_loop(1, out)
    assert (out / "keep.txt").read_text() == "user data"
    reproduce_outer_loop(1, out, force=True)
    assert not (out / "keep.txt").exists() and (out / "summary.json").exists()


def test_failure_leaves_nothing(tmp_path, monkeypatch):
    from platoon_cosim import plots

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots, "outer_loop_figure", boom)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        reproduce_outer_loop(1, out)
    assert list(tmp_path.iterdir()) == []
