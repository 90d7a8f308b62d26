"""The envelope soak: its runs, and the figures of the README's table of it, as JSON.

The study is ``sumo_scenarios/studies/envelope_soak.toml`` (200 random variants of the cut-in
scenario). Its variants are drawn one after the other from one generator, so the first ``N`` of
them are the same whatever ``n`` the file says: ``--n N`` runs those (a shortened soak) into the
same run folders as the whole study would (a later full run resumes them). The figures are read
from each run's ``summary.json``, ``events.csv`` and ``timeseries.parquet`` and written to
``benchmarks/results/envelope_soak.json``, which ``tests/test_readme_figures.py`` compares with
the README's table.

Usage: ``python benchmarks/envelope_soak.py [--n N] [--out DIR] [--workers W] [--json PATH]
[--summarise-only]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from platoon_cosim.study import Study, load_study, run_study

HERE = Path(__file__).resolve().parent
STUDY = HERE.parent / "sumo_scenarios" / "studies" / "envelope_soak.toml"
RESULT = HERE / "results" / "envelope_soak.json"


def soak(n: int | None = None) -> Study:
    """The study, cut to its first ``n`` variants (all with ``None``)."""
    study = load_study(STUDY)
    if n is not None:
        study = dataclasses.replace(study, variants=study.variants[:n])
    return study


def _gap_at(out: Path, min_gap: float) -> dict[str, Any]:
    """Where a run's smallest gap ahead of a truck (``lane_gap``) was: time, truck, speed."""
    ts = pd.read_parquet(out / "timeseries.parquet", columns=["t", "vehicle", "lane_gap", "v_x"])
    row = ts.iloc[int(np.nanargmin(ts["lane_gap"].to_numpy(float)))]
    assert math.isclose(float(row["lane_gap"]), min_gap, abs_tol=1e-9)
    return {"t_s": float(row["t"]), "vehicle": str(row["vehicle"]), "v_x_mps": float(row["v_x"])}


def summarise(study: Study, folder: Path) -> dict[str, Any]:
    """The soak's figures from the study's run folders (``folder/runs/<run_id>/``).

    Parameters
    ----------
    study
        The (possibly shortened) study that ran into ``folder``.
    folder
        The study's output folder.

    Returns
    -------
    dict
        JSON-ready: the study (file, variants, end, seeds), the counts, the extremes of the
        envelope figures, the runs with a platoon collision, and the smallest gap and time to
        collision of the others (and where they were).
    """
    specs = study.runs()
    failed, summaries = [], []
    for spec in specs:
        run = folder / "runs" / spec.run_id
        result = json.loads((run / "result.json").read_text())
        if result["status"] != "ok":
            failed.append({"run_id": spec.run_id, "error": result["error"]})
            continue
        summary = json.loads((run / "summary.json").read_text())
        events = pd.read_csv(run / "events.csv").fillna("")
        summaries.append((spec, run, summary, events))

    def total(key: str) -> int:
        return int(sum(s["envelope"]["events"][key] for _, _, s, _ in summaries))

    def extreme(fn: Any, key: str) -> float:
        return float(fn(s["envelope"]["overall"][key] for _, _, s, _ in summaries))

    def where(fn: Any, key: str) -> str:
        """The run with the extreme of ``key``."""
        return fn(summaries, key=lambda r: r[2]["envelope"]["overall"][key])[0].run_id

    exceeded = Counter(name for _, _, s, _ in summaries for name in s["envelope"]["exceeded"])
    exceeded_by: dict[str, list[str]] = {}
    for spec, _, summary, _ in summaries:
        for name in summary["envelope"]["exceeded"]:
            exceeded_by.setdefault(name, []).append(spec.run_id)
    changes = [lc for _, _, s, _ in summaries for lc in s["envelope"]["lane_changes"]]
    excess = [e for lc in changes if (e := lc["lateral_excess_05s_max_mps2"]) is not None]
    unfinished_runs = []  # the manoeuvre still under way at the end
    for spec, _, summary, events in summaries:
        switches = events[(events["from_phase"] != events["to_phase"]) & (events["to_phase"] != "")]
        start = switches[switches["from_phase"] == "vehicle-following"]
        if start.empty:
            continue
        back = switches[(switches["t"] > start["t"].iloc[0])
                        & (switches["to_phase"] == "vehicle-following")]  # fmt: skip
        if back.empty:
            unfinished_runs.append({
                "run_id": spec.run_id,
                "requested_s": float(spec.variant["manoeuvre[0].trigger"]["time"]),
                "phase_at_end": summary["phases"][-1],
            })  # fmt: skip
    aborted = sum(
        bool(events["reason"].str.startswith("abort:").any()) for _, _, _, events in summaries
    )

    def lane_change_began(events: pd.DataFrame) -> list[str]:
        """Why each lane change began: the reasons of the switches to lane-changing."""
        switch = events["to_phase"].eq("lane-changing") & events["from_phase"].ne("lane-changing")
        return [str(r) for r in events.loc[switch, "reason"]]

    collisions = [
        {
            "run_id": spec.run_id,
            "variant": dict(spec.variant),
            "collisions": s["collisions"],
            "lane_change_began": lane_change_began(events),
        }
        for spec, _, s, events in summaries
        if s["collisions_platoon"]
    ]
    clean = [(spec, run, s) for spec, run, s, _ in summaries if not s["collisions_platoon"]]
    gaps = [(s["min_gap_m"], spec, run) for spec, run, s in clean if s["min_gap_m"] is not None]
    gap, gap_spec, gap_run = min(gaps, key=lambda g: g[0])
    ttcs = [(s["min_ttc_s"], spec) for spec, _, s in clean if s["min_ttc_s"] is not None]
    ttc, ttc_spec = min(ttcs, key=lambda g: g[0])
    return {
        "study": str(STUDY.relative_to(HERE.parent)),
        "variants": [dict(s.variant) for s in specs],
        "end_s": study.end,
        "seeds": list(study.seeds),
        "runs": len(specs),
        "failed": len(failed),
        "failures": failed,
        "collisions_platoon": int(sum(s["collisions_platoon"] for _, _, s, _ in summaries)),
        "collision_runs": collisions,
        "faults": total("fault"),
        "aborts": total("abort"),
        "emergency_brakings": total("emergency_braking"),
        "fallbacks": int(sum(s["fallbacks"] for _, _, s, _ in summaries)),
        "a_x_min_mps2": extreme(min, "a_x_min_mps2"),
        "a_x_max_mps2": extreme(max, "a_x_max_mps2"),
        "a_x_2s_min_mps2": extreme(min, "a_x_2s_min_mps2"),
        "jerk_1s_max_mps3": extreme(max, "jerk_1s_max_mps3"),
        "lane_change_lateral_excess_05s_max_mps2": max(excess, default=0.0),
        "extreme_runs": {
            "a_x_min_mps2": where(min, "a_x_min_mps2"),
            "a_x_max_mps2": where(max, "a_x_max_mps2"),
            "a_x_2s_min_mps2": where(min, "a_x_2s_min_mps2"),
            "jerk_1s_max_mps3": where(max, "jerk_1s_max_mps3"),
        },
        "exceeded_runs": dict(sorted(exceeded.items())),
        "exceeded_run_ids": dict(sorted(exceeded_by.items())),
        "lane_changes_unfinished": sum(not lc["finished"] for lc in changes),
        "manoeuvres_unfinished": len(unfinished_runs),
        "manoeuvres_unfinished_requested_after_s": min(
            (r["requested_s"] for r in unfinished_runs), default=None
        ),
        "manoeuvres_unfinished_phase_at_end": dict(
            sorted(Counter(r["phase_at_end"] for r in unfinished_runs).items())
        ),
        "manoeuvres_aborted": aborted,
        # of the runs without a platoon collision
        "min_gap_m": gap,
        "min_gap_run": {
            "run_id": gap_spec.run_id,
            "variant": dict(gap_spec.variant),
            **_gap_at(gap_run, gap),
        },
        "min_ttc_s": ttc,
        "min_ttc_run": {"run_id": ttc_spec.run_id, "variant": dict(ttc_spec.variant)},
    }


def main() -> None:
    """Run the (shortened) soak, or only summarise its folder, and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="the first N variants (default: all)")
    ap.add_argument("--out", type=Path, default=Path("out/envelope_soak"), help="study folder")
    ap.add_argument("--workers", type=int, default=None, help="local Dask workers")
    ap.add_argument("--json", type=Path, default=RESULT, help="where the figures go")
    ap.add_argument("--summarise-only", action="store_true", help="do not run, only summarise")
    ap.add_argument("--commit", default=None, help="the commit of the tree that ran (recorded)")
    args = ap.parse_args()
    study = soak(args.n)
    wall = None
    if not args.summarise_only:
        t0 = time.perf_counter()
        counts = run_study(study, args.out, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        print(f"{counts} in {wall:.0f} s")
    figures = summarise(study, args.out)
    figures["commit"] = args.commit
    if wall is not None:
        figures["wall_time_s"] = wall
        figures["workers"] = args.workers
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(figures, indent=1) + "\n")
    print(json.dumps({k: v for k, v in figures.items() if k not in ("variants",)}, indent=1))


if __name__ == "__main__":
    main()
