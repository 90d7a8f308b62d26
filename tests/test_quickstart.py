"""The README's quick start, run as the README states it, and the figures the README quotes of it.

The quick start's main job is ``platoon-cosim run --force``: the default scenario
(``cut_in_constant_speed``) with the default seed (42), to its end (90 s). The other SUMO tests
use seed 1 and shortened runs; this one runs what a new user runs and holds the README's figures
of it ("Trucks inside the physical envelope": -2.0 / +0.6 m/s², 2.0 m/s³, a 5.0 s lane change
at 0.78 m/s² beyond the curve), each with a tolerance in its unit: what another CPU, libm or
BLAS may change (a few tenths of a percent, tests/test_reference_run.py) is well inside it,
what a change of the controllers would make (a tenth of a m/s² or a second) is not.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent


def quickstart_run_command() -> list[str]:
    """The ``platoon-cosim run`` part of the README's first quick-start command, as arguments."""
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- quickstart -->", 1)[1].split("```", 2)[1]
    first = next(line for line in block.splitlines() if line.strip())
    run = first.split("&&")[-1].split()
    assert run[0].endswith("platoon-cosim") and run[1] == "run", first
    return run[1:]


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("quickstart") / "out"
    args = quickstart_run_command()
    assert "--seed" not in args and "--end" not in args  # the defaults, as a new user runs it
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", *args, "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_the_quickstart_runs_the_default_scenario_with_seed_42(quickstart: Path) -> None:
    summary = json.loads((quickstart / "summary.json").read_text())
    assert summary["scenario"] == "cut_in_constant_speed"
    assert summary["seed"] == 42
    assert summary["sim_time_s"] == pytest.approx(90.0, abs=0.1)
    assert summary["collisions_platoon"] == 0
    assert summary["phases"] == ["vehicle-following", "gap-generation", "lane-changing",
                                 "vehicle-following"]  # fmt: skip
    events = pd.read_csv(quickstart / "events.csv")
    done = events[events["reason"].str.contains(r"in the platoon's lane, \(20\) holds")]
    assert list(done["vehicle"]) == ["V2"]  # the cut-in completed
    assert (quickstart / "run.png").stat().st_size > 10_000  # the figures the README shows


def test_the_readmes_figures_of_the_quickstart(quickstart: Path) -> None:
    """README, "Trucks inside the physical envelope": "-2.0 / +0.6 m/s², 2.0 m/s³, and a 5.0 s
    lane change at 0.78 m/s² (seed 42)"."""
    readme = (ROOT / "README.md").read_text()
    quoted = re.search(r"now\s+-2\.0 / \+0\.6 m/s², 2\.0 m/s³, and a 5\.0 s lane change at "
                       r"0\.78 m/s²\s+\(seed 42", readme)  # fmt: skip
    assert quoted, "the README's figures of the quick start changed: change them here too"
    env = json.loads((quickstart / "summary.json").read_text())["envelope"]
    overall = env["overall"]
    assert overall["a_x_min_mps2"] == pytest.approx(-2.0, abs=0.1)  # [m/s^2]
    assert overall["a_x_max_mps2"] == pytest.approx(0.6, abs=0.05)  # [m/s^2]
    assert overall["jerk_1s_max_mps3"] == pytest.approx(2.0, abs=0.1)  # [m/s^3]
    (change,) = env["lane_changes"]
    assert change["vehicle"] == "V2" and change["finished"]
    assert change["duration_s"] == pytest.approx(5.0, abs=0.2)  # [s]
    assert change["lateral_excess_05s_max_mps2"] == pytest.approx(0.78, abs=0.03)  # [m/s^2]
    assert not env["exceeded"]
