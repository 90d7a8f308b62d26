"""The bundled corridor's whole 10 minutes: the README's figures of it, as JSON.

Runs ``platoon-cosim run sumo_scenarios/corridor`` with the ``.sumocfg``'s seed (42), no
figures, into ``--out`` (a temporary folder by default), prints the figures the README quotes
and writes them to ``benchmarks/results/corridor.json`` (``--json``), which
``tests/test_readme_figures.py`` compares with the README. About 5 minutes on a 2-core machine.

Usage: ``python benchmarks/corridor_run.py [--out DIR] [--json PATH] [--summarise-only]``.
"""

from __future__ import annotations

import argparse
import json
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
    ap.add_argument("--json", type=Path, default=JSON)
    ap.add_argument("--summarise-only", action="store_true", help="read --out, do not run")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "corridor"
        if not args.summarise_only:
            cmd = [sys.executable, "-m", "platoon_cosim.cli", "run", str(CORRIDOR), "--out",
                   str(out), "--quiet", "--no-figures", "--force"]  # fmt: skip
            subprocess.run(cmd, check=True)
        result = figures(out)
    print(json.dumps(result, indent=2))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
