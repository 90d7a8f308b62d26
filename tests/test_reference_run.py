"""A short default run against its time series stored in ``tests/data/reference/``.

Speed work on the hot path (issue #12) must not change what a run computes: the default
scenario (``cut_in_constant_speed``, seed 1) is run in SUMO to 55 s (the cut-in is requested at
40 s, so the run holds vehicle following, gap generation and the start of the lane change), and
every numeric column of its ``timeseries.parquet`` must equal the stored one to 1e-9 (relative,
with an absolute floor of 1e-9 of the column's largest magnitude), every other column exactly,
and ``events.csv`` line for line. The solvers' timings are not compared.

A deliberate change of the numbers is stored anew with
``python tests/test_reference_run.py --write`` and named in the README.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "sumo_scenarios" / "cut_in_constant_speed"
STORED = Path(__file__).resolve().parent / "data" / "reference"
END_S = 55.0
RTOL = 1e-9
#: wall-clock measurements: they differ from run to run
TIMINGS = ("outer_solve_s", "inner_solve_s")


def run(out: Path) -> None:
    """The reference run, in its own process (libsumo runs one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(SCENARIO), "--out", str(out),
         "--end", str(END_S), "--seed", "1", "--quiet", "--no-figures"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]


def differences(new: pd.DataFrame, old: pd.DataFrame) -> list[str]:
    """What differs between two time series beyond the tolerance, a line per column."""
    if list(new.columns) != list(old.columns) or len(new) != len(old):
        return [f"columns {list(new.columns)} x {len(new)} rows, stored "
                f"{list(old.columns)} x {len(old)} rows"]  # fmt: skip
    out = []
    for col in new.columns:
        if col in TIMINGS:
            continue
        a, b = new[col].to_numpy(), old[col].to_numpy()
        if a.dtype.kind == "f":
            floor = RTOL * max(float(np.nanmax(np.abs(b), initial=0.0)), 1e-300)
            bad = ~(np.isclose(a, b, rtol=RTOL, atol=floor, equal_nan=True))
        else:
            bad = a != b
        if bad.any():
            i = int(np.argmax(bad))
            out.append(f"{col}: {int(bad.sum())} rows differ, first at t = {new['t'].iloc[i]} "
                       f"({new['vehicle'].iloc[i]}): {a[i]!r} vs stored {b[i]!r}")  # fmt: skip
    return out


def test_default_run_equals_the_stored_one(tmp_path: Path) -> None:
    run(tmp_path / "out")
    new = pd.read_parquet(tmp_path / "out" / "timeseries.parquet")
    old = pd.read_parquet(STORED / "timeseries.parquet")
    assert not differences(new, old), "\n".join(differences(new, old))
    events = (tmp_path / "out" / "events.csv").read_text().splitlines()
    assert events == (STORED / "events.csv").read_text().splitlines()


def test_the_comparison_sees_a_small_change() -> None:
    old = pd.read_parquet(STORED / "timeseries.parquet")
    new = old.copy()
    i = new["e_x"].abs().idxmax()
    new.loc[i, "e_x"] *= 1.0 + 1e-7
    assert any(line.startswith("e_x:") for line in differences(new, old))
    assert not differences(old.copy(), old)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    with tempfile.TemporaryDirectory() as tmp:
        run(Path(tmp) / "out")
        STORED.mkdir(parents=True, exist_ok=True)
        for name in ("timeseries.parquet", "events.csv"):
            shutil.copy(Path(tmp) / "out" / name, STORED / name)
    print(f"stored {STORED}")
