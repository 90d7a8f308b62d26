"""The bundled corridor's whole 10 minutes: the README's figures of it, as JSON.

Runs ``platoon-cosim run sumo_scenarios/corridor`` with the ``.sumocfg``'s seed (42), no
figures, into ``--out`` (a temporary folder by default), prints the figures the README quotes
and writes them to ``benchmarks/results/corridor.json`` (``--json``), which
``tests/test_readme_figures.py`` compares with the README. About 5 minutes on a 2-core machine.

``--catch-up-range M`` runs a copy of the corridor with ``[formation] catch_up_range = M``
(README, "The corridor": the figures with catch-ups, 500 m) and writes its figures to
``--json`` only if that is given.

Usage: ``python benchmarks/corridor_run.py [--out DIR] [--json PATH] [--summarise-only]
[--catch-up-range M]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
CORRIDOR = ROOT / "sumo_scenarios" / "corridor"
JSON = ROOT / "benchmarks" / "results" / "corridor.json"


def figures(out: Path) -> dict[str, Any]:
    """The README's figures of one corridor run folder."""
    s = json.loads((out / "summary.json").read_text())
    ev = pd.read_csv(out / "events.csv").fillna("")
    reasons = ev["reason"].astype(str)
    o = s["envelope"]["overall"]
    exits = reasons.str.startswith(("left:", "handed over:")) | reasons.str.contains(
        "for its route's"
    )
    return {
        "seed": s["seed"],
        "sim_time_s": s["sim_time_s"],
        "wall_time_s": s["wall_time_s"],
        "real_time_factor": s["real_time_factor"],
        "formation": s["formation"],
        "exits": int(exits.sum()),
        "collisions_platoon": s["collisions_platoon"],
        "min_gap_m": s["min_gap_m"],
        "emergency_braking": s["envelope"]["events"]["emergency_braking"],
        "a_x_abs_max_mps2": max(-o["a_x_min_mps2"], o["a_x_max_mps2"]),
        "jerk_1s_max_mps3": o["jerk_1s_max_mps3"],
        "exceeded": s["envelope"]["exceeded"],
    }


def main(argv: list[str] | None = None) -> int:
    """Run the corridor (unless ``--summarise-only``), print and write its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="the run folder (default: a temporary one)")
    ap.add_argument("--json", type=Path, help=f"where to write the figures (default: {JSON})")
    ap.add_argument("--summarise-only", action="store_true", help="read --out, do not run")
    ap.add_argument("--catch-up-range", type=float, help="[formation] catch_up_range [m]")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "corridor"
        scenario = CORRIDOR
        if args.catch_up_range is not None:  # a copy, with catch-ups
            scenario = Path(tmp) / "scenario"
            shutil.copytree(CORRIDOR, scenario)
            toml = scenario / "platoon.toml"
            toml.write_text(
                toml.read_text().replace(
                    "[formation]\n", f"[formation]\ncatch_up_range = {args.catch_up_range}\n", 1
                )
            )
        if not args.summarise_only:
            cmd = [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--out",
                   str(out), "--quiet", "--no-figures", "--force"]  # fmt: skip
            subprocess.run(cmd, check=True)
        result = figures(out)
    print(json.dumps(result, indent=2))
    path = args.json or (JSON if args.catch_up_range is None else None)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
