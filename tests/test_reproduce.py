"""Section V.A reproduced: the paper's claims, asserted on the measured summaries."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from platoon_cosim.config import ControllerConfig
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


# --- the README's table (section "Section V.A reproduced") ----------------------------------
README = Path(__file__).resolve().parent.parent / "README.md"
#: README column -> controller name in summary.json
README_CONTROLLERS = {"proposed DMPC": "dmpc", "Controller B": "dmpc-no-increment",
                      "Controller A (PID)": "pid"}  # fmt: skip
#: README row (after "Case N: ") -> summary.json key
README_ROWS = {"settles into C_i (20) at": "settling_time_s",
               "steps violating increment bounds": "increment_violations",
               "steps violating state bounds": "state_violations"}  # fmt: skip


def readme_section_va(text: str) -> dict[tuple[int, str, str], float]:
    """The README's Section V.A table: ``(case, summary key, controller) -> figure``.

    A settling time is the number before ``s``, a count the leading integer of its cell
    (``2 (softened, the infeasible start)`` is 2).
    """
    section = text.split("## Section V.A reproduced", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")][1:]
    assert [README_CONTROLLERS.get(h) for h in header] == ["dmpc", "dmpc-no-increment", "pid"]
    table: dict[tuple[int, str, str], float] = {}
    for line in lines[2:]:
        label, *cells = (c.strip() for c in line.strip("|").split("|"))
        m = re.fullmatch(r"Case (\d): (.+)", label)
        assert m and m.group(2) in README_ROWS, label
        for head, cell in zip(header, cells, strict=True):
            figure = re.match(r"(\d+(?:\.\d+)?)( s)?\b", cell)
            assert figure, cell
            key = (int(m.group(1)), README_ROWS[m.group(2)], README_CONTROLLERS[head])
            table[key] = float(figure.group(1))
    return table


def test_the_readmes_section_va_table(reproduced):
    """Each figure of the README's table as measured: settling times [s] within one outer step
    (tau1 = 0.5 s: C_i (20) is entered at a sample, and a trajectory 2 % away can enter it one
    sample earlier or later: Controller A's last step outside is 1.8 % beyond e_x^s in Case 1,
    3.4 % in Case 2), the counts exactly (every counted step is at least 0.85 beyond its bound,
    every other at least 0.09 inside it or held at it to 1e-15, against the 1e-6 of the count:
    no count sits at its tolerance)."""
    case, _, doc = reproduced
    table = {k: v for k, v in readme_section_va(README.read_text()).items() if k[0] == case}
    assert len(table) == (6 if case == 1 else 9)  # Case 1 has no row of state violations
    tau1 = ControllerConfig().outer_loop.tau1
    for (_, key, controller), figure in table.items():
        measured = doc["controllers"][controller][key]
        if key == "settling_time_s":
            assert measured == pytest.approx(figure, abs=tau1), (case, controller)  # [s]
        else:
            assert measured == figure, (case, key, controller)
    if case == 1:  # no row: none violated
        assert all(s["state_violations"] == 0 for s in doc["controllers"].values())


def test_the_readmes_section_va_claims(reproduced):
    """README: "all three converge; Controller B converges fastest ...; Controller A converges
    slowest and violates constraints; the proposed DMPC never violates an input or increment
    bound", in both cases (the orders are strict: 1.0 s and 0.5 s between B and the DMPC, 18.5
    and 26.5 s between the DMPC and A)."""
    _, _, doc = reproduced
    c = doc["controllers"]
    assert all(s["final_abs_max"] < 0.1 for s in c.values())  # converged [m, m, rad]
    settle = {k: s["settling_time_s"] for k, s in c.items()}
    assert None not in settle.values()
    assert settle["dmpc-no-increment"] < settle["dmpc"] < settle["pid"]
    assert c["pid"]["increment_violations"] > 0
    assert c["dmpc"]["increment_violations"] == 0 and c["dmpc"]["input_violations"] == 0
