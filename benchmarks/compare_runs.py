"""Does this tree compute what an earlier one did? The default scenario run by both, compared.

Runs ``platoon-cosim run`` on a scenario (default: the bundled default, full length, seed 1) with
this source tree and with an earlier one (``--before DIR``, e.g. ``git worktree add ../before
1a0c297``), and prints, per numeric column of ``timeseries.parquet``, the largest difference
relative to the column's largest magnitude, and whether the events are the same. The solvers'
wall times are left out. Speed work must leave every column below 1e-9 (issue #12).

Usage: ``python benchmarks/compare_runs.py --before DIR [--scenario DIR] [--end T]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
TIMINGS = ("outer_solve_s", "inner_solve_s")


def run(scenario: Path, out: Path, end: float | None, source: Path | None) -> None:
    """``platoon-cosim run`` of ``scenario`` from ``source`` (None: this tree)."""
    env = dict(os.environ)
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(source), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--out", str(out),
           "--seed", "1", "--quiet"] + (["--end", str(end)] if end is not None else [])  # fmt: skip
    # cwd: not a source tree (python -m puts the working directory first on sys.path)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out.parent)
    if proc.returncode != 0:
        raise SystemExit(f"the run from {source or ROOT} failed:\n{proc.stderr[-3000:]}")


def main() -> None:
    """Run both trees and print the differences."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, metavar="DIR")
    parser.add_argument("--scenario", type=Path, default=ROOT / "sumo_scenarios" /
                        "cut_in_constant_speed")  # fmt: skip
    parser.add_argument("--end", type=float)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        a, b = Path(tmp) / "before", Path(tmp) / "after"
        run(args.scenario.resolve(), a, args.end, args.before.resolve())
        run(args.scenario.resolve(), b, args.end, None)
        old, new = (pd.read_parquet(d / "timeseries.parquet") for d in (a, b))
        same_events = (a / "events.csv").read_text() == (b / "events.csv").read_text()
    print(f"{args.scenario.name}: {len(new)} rows after, {len(old)} before; "
          f"events {'identical' if same_events else 'DIFFERENT'}")  # fmt: skip
    if list(new.columns) != list(old.columns) or len(new) != len(old):
        print(f"columns or rows differ: {list(old.columns)} -> {list(new.columns)}")
        return
    worst = 0.0
    for col in new.columns:
        if col in TIMINGS:
            continue
        x, y = new[col].to_numpy(), old[col].to_numpy()
        if x.dtype.kind != "f":
            print(f"{col:18s} {'identical' if (x == y).all() else 'DIFFERENT'}")
            continue
        scale = max(float(np.nanmax(np.abs(y), initial=0.0)), 1e-300)
        both_nan = np.isnan(x) & np.isnan(y)
        rel = float(np.max(np.where(both_nan, 0.0, np.abs(x - y)), initial=0.0)) / scale
        worst = max(worst, rel)
        print(f"{col:18s} {rel:.2e}")
    print(f"largest relative difference: {worst:.2e} ({'within' if worst <= 1e-9 else 'BEYOND'} "
          f"1e-9)")  # fmt: skip


if __name__ == "__main__":
    main()
