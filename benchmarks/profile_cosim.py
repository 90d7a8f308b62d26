"""Where a co-simulation step's time goes: a sampling profile of the 20-truck case.

Runs ``platoon-cosim run`` on the generated 20-truck platoon (``sumo_scenarios/generate.py``,
``following(20)``, 60 s, seed 1) under py-spy (a sampling profiler: the program
runs unmodified, at full speed) and prints the flame graph's widest frames inside the step loop
(``platoon_cosim.loop.drive``): per function, its *self* time (the samples in which it is the
innermost frame; a compiled function's time is its caller's line) and its *total* time (the
samples in which it is on the stack), in ms per simulation step.

Usage: ``python benchmarks/profile_cosim.py [--top N] [--rate HZ] [--raw FILE]
[--before DIR]``; with ``--raw`` the collapsed stacks are kept (``flamegraph.pl FILE > flame.svg``
draws them). ``--before DIR`` also profiles the source tree in ``DIR`` (e.g. an earlier commit:
``git worktree add ../before 1a0c297``), the two runs in turn, and prints the widest frames of
the *before* run with their time before and after (the README's table). py-spy comes with the
``dev`` extra.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from sumo_scenarios import generate

ROOT = Path(__file__).resolve().parent.parent
LOOP = "drive"  # the step loop's frame (platoon_cosim/loop.py)


def _frame(raw: str) -> str:
    """``function (file)`` of a py-spy frame ``function (path/file.py:line)``."""
    m = re.match(r"(.*) \((.*?)(?::\d+)?\)$", raw)
    if m is None:
        return raw
    return f"{m.group(1)} ({Path(m.group(2)).name})"


def aggregate(raw: Path) -> tuple[int, collections.Counter[str], collections.Counter[str]]:
    """Samples inside the loop, and the self and total samples per frame there."""
    self_n: collections.Counter[str] = collections.Counter()
    total_n: collections.Counter[str] = collections.Counter()
    in_loop = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = [_frame(f) for f in stack.split(";")]
        loop = next((i for i, f in enumerate(frames) if f.startswith(f"{LOOP} (loop.py)")), None)
        if loop is None:
            continue
        n = int(count)
        in_loop += n
        inner = frames[loop:]
        self_n[inner[-1]] += n
        for f in set(inner):
            total_n[f] += n
    return in_loop, self_n, total_n


def profile(rate: int, keep: Path | None, source: Path | None = None) -> dict[str, Any]:
    """Profile the 20-truck run; its summary and the loop's frames in ms per step.

    ``source``: run the package from this source tree instead (put first on ``PYTHONPATH``).
    """
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "following_20"
        generate.write(folder, generate.following(20))
        raw = keep or Path(tmp) / "stacks.txt"
        cmd = [spy, "record", "--rate", str(rate), "--format", "raw", "--output", str(raw),
               "--", sys.executable, "-m", "platoon_cosim.cli", "run", str(folder),
               "--out", str(Path(tmp) / "out"), "--quiet", "--seed", "1"]  # fmt: skip
        env = dict(os.environ)
        if source is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(source), env.get("PYTHONPATH", "")])
        # cwd: not this tree (python -m puts the working directory first on sys.path)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp)
        if not (Path(tmp) / "out" / "summary.json").is_file():
            raise SystemExit(f"the profiled run failed:\n{proc.stderr[-3000:]}")
        summary = json.loads((Path(tmp) / "out" / "summary.json").read_text())
        in_loop, self_n, total_n = aggregate(raw)
        from platoon_cosim.scenario import load_scenario

        dt = load_scenario(folder / "scenario.sumocfg").step_length
    steps = round(summary["sim_time_s"] / dt)
    # samples -> ms per step: the loop's samples span its wall time
    ms = 1e3 * summary["wall_time_s"] / steps / max(in_loop, 1)
    return {
        "wall_time_s": summary["wall_time_s"],
        "steps": steps,
        "loop_ms_per_step": 1e3 * summary["wall_time_s"] / steps,
        "self_ms_per_step": {f: n * ms for f, n in self_n.most_common()},
        "total_ms_per_step": {f: n * ms for f, n in total_n.most_common()},
    }


def main() -> None:
    """Print the widest frames of the step loop (before and after, with ``--before``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=5, help="frames to print (default 5)")
    parser.add_argument("--rate", type=int, default=250, help="samples per second")
    parser.add_argument("--raw", type=Path, help="keep the collapsed stacks in this file")
    parser.add_argument("--before", type=Path, metavar="DIR", help="an earlier source tree")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    before = profile(args.rate, None, args.before) if args.before is not None else None
    p = profile(args.rate, args.raw)
    if args.json:
        print(json.dumps({"after": p, "before": before}, indent=2))
        return
    if before is not None:
        print(f"20 trucks, {p['steps']} steps; ms per step, before -> after")
        print(f"{'step loop (drive)':44s} {before['loop_ms_per_step']:7.3f} -> "
              f"{p['loop_ms_per_step']:7.3f}")  # fmt: skip
        for kind in ("total", "self"):
            print(f"\nwidest frames of the run before, by {kind} time")
            top = [f for f in before[f"{kind}_ms_per_step"] if not f.startswith(f"{LOOP} (")]
            for f in top[: args.top]:
                after = p[f"{kind}_ms_per_step"].get(f, 0.0)
                print(f"{f:44s} {before[f'{kind}_ms_per_step'][f]:7.3f} -> {after:7.3f}")
        return
    print(f"20 trucks, {p['steps']} steps: the loop takes {p['loop_ms_per_step']:.2f} ms per step")
    for kind in ("self", "total"):
        print(f"\nwidest frames by {kind} time [ms per step]")
        top = list(p[f"{kind}_ms_per_step"].items())[: args.top + (kind == "total")]
        for f, v in top:
            print(f"{v:8.3f}  {f}")


if __name__ == "__main__":
    main()
