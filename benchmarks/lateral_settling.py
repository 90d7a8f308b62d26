"""Settled lateral errors of the platoon at every speed, on the 600 m curve and straight.

Not a test: a measurement for the README and for changes to the lateral channel. It writes the
scenario variants of ``tests/variants.py`` (the networks of :func:`variants.build_networks`),
runs each with ``platoon-cosim run`` in its own process (two at a time) and prints, per road,
manoeuvre and speed:

* ``ey_max``: max |e_y| [m] once settled. Following on the curve: from 15 s after the last
  member entered the arc until 5 s before the first leaves it (``tests/test_variants.py::
  test_curve_bias``); following straight: from 25 s on; after a manoeuvre: from 10 s after the
  last lane change ended to the end of the run, all trucks;
* ``ey_mean``: the mean e_y of each truck in that window [m] (a limit cycle has means of both
  signs, a bias one sign);
* ``drift``: the largest |e_y| outside the lane changes (``variants.worst_lateral_error``) [m];
* the lane changes' duration [s], lateral excess (0.5 s mean) [m/s^2] and lateral jerk (0.5 s
  mean) [m/s^3], and the figures of ``tests/test_cosim.py::test_envelope_holds`` that fail.

Usage::

    python benchmarks/lateral_settling.py OUT_DIR [--speeds 15 20 ...] [--only curve-follow ...]

from the repository root, with the interpreter of the environment; ``--json`` writes the table.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pandas as pd

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

from variants import (  # noqa: E402
    build_networks,
    envelope_problems,
    make_scenario,
    manoeuvre_outcome,
    worst_lateral_error,
)

SPEEDS = (15.0, 20.0, 25.0, 28.0, 30.0, 33.0, 35.0)
#: kind -> (road, manoeuvre, spacing policy, members, end [s])
KINDS: dict[str, tuple[str, str | None, str, int, float]] = {
    "curve-follow": ("curve600", None, "constant-time-headway", 3, 52.0),
    "straight-follow": ("straight", None, "constant-time-headway", 3, 52.0),
    "straight-cut-out": ("straight", "cut-out", "constant-spacing", 3, 70.0),
    "straight-cut-in": ("straight", "cut-in", "constant-spacing", 2, 70.0),
    "curve-cut-out": ("curve600", "cut-out", "constant-spacing", 3, 70.0),
    "curve-cut-in": ("curve600", "cut-in", "constant-time-headway", 2, 70.0),
}
#: After a lane change, the time the lateral error is given to settle [s].
SETTLE_S = 10.0


def run(folder: Path, out: Path, end: float) -> dict[str, Any]:
    """``platoon-cosim run`` in its own process; the summary."""
    subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(folder), "--out", str(out),
         "--end", str(end), "--seed", "1", "--quiet"],
        check=True, capture_output=True, text=True, timeout=1200, cwd=REPO,
    )  # fmt: skip
    return json.loads((out / "summary.json").read_text())


def window(kind: str, ts: pd.DataFrame, lcs: list[dict[str, Any]]) -> tuple[float, float]:
    """The settled window ``(lo, hi)`` [s] of a run."""
    end = float(ts["t"].max())
    if kind == "curve-follow":
        on = ts[ts["kappa"] > 0.5 / 600.0].groupby("vehicle")["t"].agg(["min", "max"])
        return float(on["min"].max()) + 15.0, float(on["max"].min()) - 5.0
    lo = 25.0
    if lcs:
        lo = max((lc["t_end"] if lc["t_end"] is not None else end) for lc in lcs) + SETTLE_S
    if kind.startswith("curve"):  # and still on the arc
        on = ts[ts["kappa"] > 0.5 / 600.0].groupby("vehicle")["t"].agg(["max"])
        end = min(end, float(on["max"].min()) - 5.0)
    return lo, end


def measure(kind: str, speed: float, out: Path, summary: dict[str, Any], trigger: float | None
            ) -> dict[str, Any]:  # fmt: skip
    """The figures of one run."""
    ts = pd.read_parquet(out / "timeseries.parquet")
    env = summary["envelope"]
    lcs = env["lane_changes"]
    lo, hi = window(kind, ts, lcs)
    w = ts[ts["t"].between(lo, hi)]
    row: dict[str, Any] = {"kind": kind, "speed": speed, "window": [round(lo, 1), round(hi, 1)]}
    if hi - lo >= 5.0 and not w.empty:
        row["ey_max"] = float(w["e_y"].abs().max())
        row["ey_mean"] = {k: round(float(g.mean()), 4) for k, g in w.groupby("vehicle")["e_y"]}
        row["dy_rms"] = float((w["delta_f_applied"].groupby(w["vehicle"]).std()).max())
    else:
        row["ey_max"] = math.nan
        row["ey_mean"] = {}
    worst = worst_lateral_error(ts, lcs)
    row["drift"] = float(abs(worst["e_y"]))
    row["drift_at"] = f"{worst['vehicle']} {worst['t']:.1f}s"
    row["lane_changes"] = [
        {"vehicle": lc["vehicle"], "duration_s": lc["duration_s"],
         "excess": lc["lateral_excess_05s_max_mps2"], "jerk": lc["lateral_jerk_05s_max_mps3"]}
        for lc in lcs
    ]  # fmt: skip
    row["problems"] = envelope_problems(summary)
    row["collisions"] = summary["collisions_platoon"]
    if trigger is not None:
        events = pd.read_csv(out / "events.csv")
        row["outcome"] = manoeuvre_outcome(events, trigger)[0]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--speeds", type=float, nargs="*", default=list(SPEEDS))
    ap.add_argument("--only", nargs="*", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    root: Path = args.out
    nets = build_networks(root / "networks")
    jobs = []
    for kind in args.only:
        road, manoeuvre, policy, n, end = KINDS[kind]
        for v in args.speeds:
            name = f"{kind}-{v:g}"
            safety = {"manoeuvre_timeout": 30.0} if manoeuvre else None
            var = make_scenario(
                root / name, nets[road], speed=v, policy=policy, manoeuvre=manoeuvre,
                n_members=n, end=end, safety=safety,
            )  # fmt: skip
            jobs.append((kind, v, var, root / f"{name}-out"))
    with ThreadPoolExecutor(args.workers) as pool:
        futures = [(j, pool.submit(run, j[2].folder, j[3], j[2].end)) for j in jobs]
        rows = []
        for (kind, v, var, out), f in futures:
            try:
                rows.append(measure(kind, v, out, f.result(), var.trigger_time))
            except subprocess.CalledProcessError as e:
                rows.append({"kind": kind, "speed": v, "error": e.stderr[-500:]})
            r = rows[-1]
            if "error" in r:
                print(f"{kind:17s} {v:5.1f}  ERROR {r['error']}", flush=True)
                continue
            lc = "; ".join(f"{c['vehicle']} {c['duration_s'] or math.nan:.1f}s "
                           f"{c['excess'] or 0:.2f} {c['jerk'] or 0:.2f}"
                           for c in r["lane_changes"])  # fmt: skip
            print(f"{kind:17s} {v:5.1f}  ey_max {r['ey_max']:.3f}  drift {r['drift']:.3f} "
                  f"({r['drift_at']})  mean {r['ey_mean']}  {r.get('outcome', '')}  LC [{lc}]"
                  f"  {r['problems'] or ''}", flush=True)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
