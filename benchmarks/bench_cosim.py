"""Co-simulation speed: the default scenario, platoons of 10 and 20 trucks, the corridor at scale.

Each run is ``platoon-cosim run`` in its own process (libsumo runs one simulation per process);
the figures come from its ``summary.json`` and time series: the real-time factor (simulated /
wall time), the share of the wall time spent in SUMO (stepping and reading), in the controllers
(decision layer, DMPC, NMPC, plant integration and pushing the poses) and in the rest (start-up,
observation building, recording, writing); and the controllers' time per truck-step, split into
the NMPC's solves (``inner_solve_s``), the DMPC's (``outer_solve_s``) and the rest of the
controllers (the Python around them: decision layer, supervisor, references, plant).

The corridor cases (issue #20) are the bundled corridor (its traffic and ``[formation]``) with
about 20, 50 and 100 controlled trucks from the start, in platoons of five
(:func:`sumo_scenarios.generate.corridor_platoons`), for :data:`CORRIDOR_END` simulated seconds:
their real-time factor, the controllers' time per truck-step and how both grow with the trucks
and platoons. Target: the controllers' time per truck-step grows by at most
:data:`GROWTH_TARGET` from 20 to 100 trucks. Each case also gets its floor, libsumo stepping
(g) plus the NMPC's and DMPC's solves, and the wall time over it (issue #21's yardstick).

Targets (issue #12), all printed with a verdict: the default scenario at >= 0.6 of SUMO alone's
real-time factor, 20 trucks at >= 0.4 of it, and the 20 trucks' controllers at <= 0.06 ms per
truck-step, all Python included.

The baseline of each case is **SUMO alone**: the same scenario, with the exact command line the
co-simulation starts SUMO with (sublane model, outputs, seed, end), run by the ``sumo`` binary with
SUMO's own drivers for the trucks too, timed in this process (the least of :data:`REPEATS`
runs). Its real-time factor bounds what any controller implementation can reach; the
co-simulation's is printed as a ratio of it.

After that table, :func:`option_costs` prints what SUMO's options cost SUMO alone, on the default
scenario and the 20-truck case: (a) the co-simulation's default command line, (b) the sublane
model off, (c) no outputs, (d) the fcd of every vehicle, (e) the study outputs, (f) the
background drivers' action-step length 1.0 s (SUMO alone: every vehicle's), each as wall time
and ratio to (a), all measured in the same run (``--json``: under ``"sumo_options"``); then (g)
libsumo stepping alone and (h) libsumo through the adapter, reading every vehicle each step, both
with (a)'s command line and SUMO driving the trucks: SUMO's floor inside the co-simulation.

Usage: ``python benchmarks/bench_cosim.py [--json] [--end T]``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from sumo_scenarios import generate

ROOT = Path(__file__).resolve().parent.parent
#: case -> the least real-time factor as a fraction of SUMO alone's
RATIO_TARGETS = {"default": 0.6, "20 trucks": 0.4}
#: case -> the most controllers' time per truck-step [ms]
CONTROLLER_TARGETS = {"20 trucks": 0.06}
#: The corridor cases: name -> controlled trucks (platoons of five).
CORRIDOR_CASES = {"corridor 20": 20, "corridor 50": 50, "corridor 100": 100}
#: Simulated time of each corridor case [s] (``--end`` overrides it).
CORRIDOR_END = 60.0
#: The most the controllers' time per truck-step may grow from 20 to 100 trucks (issue #20).
GROWTH_TARGET = 1.3


def run_one(scenario: Path, out: Path, end: float | None) -> dict[str, Any]:
    """``platoon-cosim run`` in a subprocess; returns its summary."""
    cmd = [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--out", str(out),
           "--quiet", "--seed", "1"]  # fmt: skip
    if end is not None:
        cmd += ["--end", str(end)]
    subprocess.run(cmd, check=True)
    return json.loads((out / "summary.json").read_text())


def solver_times(out: Path) -> tuple[int, float, float, int]:
    """Truck-steps, the NMPC's and DMPC's solve time [s] in all and controlled trucks of a run.

    The truck-steps are the rows of its time series (one per controlled truck and step).
    """
    import pandas as pd

    ts = pd.read_parquet(out / "timeseries.parquet",
                         columns=["vehicle", "inner_solve_s", "outer_solve_s"])  # fmt: skip
    return (len(ts), float(ts["inner_solve_s"].sum()), float(ts["outer_solve_s"].sum()),
            int(ts["vehicle"].nunique()))  # fmt: skip


def cosim_command(scenario: Path, out: Path | None, end: float | None, **options: Any) -> list[str]:
    """The SUMO command line of the co-simulation of ``scenario`` (``options``: the adapter's)."""
    from platoon_cosim.loop import SUMO_ARGS
    from platoon_cosim.scenario import load_scenario
    from platoon_cosim.sumo_adapter import SumoAdapter

    sc = load_scenario(next(scenario.glob("*.sumocfg")))
    stop = end if end is not None else sc.end  # as the co-simulation's
    extra = (*SUMO_ARGS, *options.pop("extra_args", ()))
    return SumoAdapter(sc.sumocfg, seed=1, end=stop, output_dir=out, extra_args=extra,
                       watch=(sc.leader, *sc.controlled), **options).command()  # fmt: skip


#: SUMO alone (and each row of the option table) is timed this many times; the least counts
#: (a few seconds each, and the machine is shared: one timing varied by 30 %).
REPEATS = 3


def time_sumo(cmd: list[str], out: Path | None) -> float:
    """Least wall time [s] of :data:`REPEATS` runs of the ``sumo`` binary with ``cmd``."""
    if out is not None:
        out.mkdir(parents=True)
    best = math.inf
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        best = min(best, time.perf_counter() - t0)
    return best


def sumo_alone(scenario: Path, out: Path, end: float | None) -> float:
    """Wall time [s] of SUMO alone on ``scenario``, with the co-simulation's own command line."""
    return time_sumo(cosim_command(scenario, out, end), out)


#: :func:`option_costs`' variants: label -> (SumoAdapter options, with an output folder).
OPTIONS: dict[str, tuple[dict[str, Any], bool]] = {
    "(a) co-simulation default": ({}, True),
    "(b) sublane model off": ({"extra_args": ("--lateral-resolution", "-1")}, True),
    "(c) no outputs": ({}, False),
    "(d) fcd of all vehicles": ({"fcd": "all"}, True),
    "(e) study outputs": ({"study_outputs": True}, True),
    "(f) action step 1.0 s": ({"action_step_length": 1.0}, True),
}


#: SUMO's floor inside the co-simulation, (a)'s command line through libsumo in a fresh process,
#: SUMO driving the trucks: the script is timed from SUMO's start to its close.
LIBSUMO_FLOORS = {
    "(g) libsumo, stepping only": """
import libsumo
libsumo.start(cmd)
while libsumo.simulation.getMinExpectedNumber() > 0 and libsumo.simulation.getTime() < stop:
    libsumo.simulationStep()
libsumo.close()
""",
    "(h) libsumo through the adapter, reading every vehicle": """
with SumoAdapter(sc.sumocfg, seed=1, end=stop, output_dir=out, extra_args=SUMO_ARGS,
                 watch=(sc.leader, *sc.controlled), detectors=sc.detectors,
                 look_ahead=LOOK_AHEAD_M) as sumo:
    while not sumo.step().finished:
        pass
""",
}
_FLOOR_PRELUDE = """
import sys, time
from pathlib import Path
from platoon_cosim.loop import LOOK_AHEAD_M, SUMO_ARGS
from platoon_cosim.scenario import load_scenario
from platoon_cosim.sumo_adapter import SumoAdapter, _load_libsumo
sc = load_scenario(Path(sys.argv[1]))
out = Path(sys.argv[2])
stop = float(sys.argv[3]) if len(sys.argv) > 3 else sc.end
cmd = SumoAdapter(sc.sumocfg, seed=1, end=stop, output_dir=out, extra_args=SUMO_ARGS,
                  watch=(sc.leader, *sc.controlled)).command()
out.mkdir(parents=True)
_load_libsumo()
t0 = time.perf_counter()
"""


def libsumo_time(code: str, sumocfg: Path, out: Path, end: float | None) -> float:
    """Wall time [s] of ``code`` (one of :data:`LIBSUMO_FLOORS`) in a fresh process."""
    script = _FLOOR_PRELUDE + code + "print(time.perf_counter() - t0)\n"
    args = [sys.executable, "-c", script, str(sumocfg), str(out)]
    best = math.inf
    for i in range(REPEATS):
        run_args = [*args[:-1], f"{out}_{i}", *([str(end)] if end is not None else [])]
        proc = subprocess.run(run_args, check=True, capture_output=True, text=True,
                              cwd=out.parent)  # fmt: skip
        best = min(best, float(proc.stdout.split()[-1]))
    return best


def option_costs(end: float | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """SUMO alone under each of :data:`OPTIONS`: wall time [s] and its ratio to (a).

    On the default scenario and the 20-truck case, the variants of one case run one after the
    other in this process. (f) is SUMO's ``--default.action-step-length`` for every vehicle:
    SUMO alone has no adapter to keep the platoon's at the step length. (g) and (h)
    (:data:`LIBSUMO_FLOORS`) are (a) through libsumo: what the co-simulation's SUMO side costs
    before any controller runs.
    """
    costs: dict[str, dict[str, dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        twenty = Path(tmp) / "following_20"
        generate.write(twenty, generate.following(20))
        scenarios = {"default": ROOT / "sumo_scenarios" / "cut_in_constant_speed",
                     "20 trucks": twenty}  # fmt: skip
        for name, folder in scenarios.items():
            rows: dict[str, dict[str, float]] = {}
            for i, (label, (options, outputs)) in enumerate(OPTIONS.items()):
                out = Path(tmp) / f"{name.replace(' ', '_')}_{i}" if outputs else None
                wall = time_sumo(cosim_command(folder, out, end, **dict(options)), out)
                rows[label] = {"wall_time_s": wall}
            cfg = next(folder.glob("*.sumocfg"))
            for label, code in LIBSUMO_FLOORS.items():
                out = Path(tmp) / f"{name.replace(' ', '_')}_{label[1]}"
                rows[label] = {"wall_time_s": libsumo_time(code, cfg, out, end)}
            a = rows["(a) co-simulation default"]["wall_time_s"]
            for r in rows.values():
                r["ratio_to_a"] = r["wall_time_s"] / a
            costs[name] = rows
    return costs


def startup() -> float:
    """Least wall time [s] of :data:`REPEATS` runs of the default scenario to 0.05 s.

    ``platoon-cosim run --end 0.05 --no-figures`` in its own process (as a study runs it):
    imports, loading the scenario, SUMO's start, the controllers' set-up (compiled code from the
    disk cache) and writing the outputs; what a batch study pays per run besides the steps.
    """
    best = math.inf
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(REPEATS):
            cmd = [sys.executable, "-m", "platoon_cosim.cli", "run",
                   str(ROOT / "sumo_scenarios" / "cut_in_constant_speed"), "--out",
                   str(Path(tmp) / str(i)), "--end", "0.05", "--quiet", "--seed", "1",
                   "--no-figures"]  # fmt: skip
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            best = min(best, time.perf_counter() - t0)
    return best


def measure(end: float | None = None) -> dict[str, dict[str, float]]:
    """Run every case (:data:`CORRIDOR_CASES` included) and return their figures."""
    cases: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        scenarios: dict[str, tuple[Path, float | None]] = {
            "default": (ROOT / "sumo_scenarios" / "cut_in_constant_speed", end)
        }
        for n in (10, 20):
            folder = Path(tmp) / f"following_{n}"
            generate.write(folder, generate.following(n))
            scenarios[f"{n} trucks"] = (folder, end)
        for name, trucks in CORRIDOR_CASES.items():
            folder = Path(tmp) / name.replace(" ", "_")
            generate.corridor_platoons(folder, trucks, end=CORRIDOR_END)
            scenarios[name] = (folder, end)
        for name, (folder, stop) in scenarios.items():
            tag = name.replace(" ", "_")
            s = run_one(folder, Path(tmp) / f"out_{tag}", stop)
            corridor = name in CORRIDOR_CASES
            cfg = next(folder.glob("*.sumocfg"))
            stepping = libsumo_time(LIBSUMO_FLOORS["(g) libsumo, stepping only"], cfg,
                                    Path(tmp) / f"floor_{tag}", stop)  # fmt: skip
            # SUMO alone on the corridor: its (g) (the binary's three runs would add minutes)
            alone = stepping if corridor else sumo_alone(folder, Path(tmp) / f"alone_{tag}", stop)
            wall = s["wall_time_s"]
            rest = wall - s["wall_time_sumo_s"] - s["wall_time_controllers_s"]
            n, nmpc, dmpc, trucks = solver_times(Path(tmp) / f"out_{tag}")
            ctrl = s["wall_time_controllers_s"]
            floor = stepping + nmpc + dmpc
            cases[name] = {
                "sim_time_s": s["sim_time_s"],
                "wall_time_s": wall,
                "real_time_factor": s["real_time_factor"],
                "share_sumo": s["wall_time_sumo_s"] / wall,
                "share_controllers": s["wall_time_controllers_s"] / wall,
                "share_rest": rest / wall,
                "background_vehicles": s["background_vehicles"],
                "collisions_platoon": s["collisions_platoon"],
                "controlled_trucks": trucks,
                "platoons": len(s.get("platoons", {})) or 1,
                "truck_steps": n,
                "controllers_per_truck_step_ms": 1e3 * ctrl / n,
                "nmpc_per_truck_step_ms": 1e3 * nmpc / n,
                "dmpc_per_truck_step_ms": 1e3 * dmpc / n,
                "other_controllers_per_truck_step_ms": 1e3 * (ctrl - nmpc - dmpc) / n,
                "libsumo_stepping_s": stepping,
                "floor_s": floor,
                "wall_over_floor": wall / floor,
                "solves_per_truck_step_ms": 1e3 * (nmpc + dmpc) / n,
                "glue_per_truck_step_ms": 1e3 * (wall - floor) / n,
                "sumo_alone_real_time_factor": s["sim_time_s"] / alone,
                "ratio_to_sumo_alone": s["real_time_factor"] / (s["sim_time_s"] / alone),
            }
    return cases


def verdicts(cases: dict[str, Any]) -> list[str]:
    """One line per target of issue #12: the figure, the target and ``met`` or ``MISSED``."""
    lines = []
    for name, target in RATIO_TARGETS.items():
        ratio = cases[name]["ratio_to_sumo_alone"]
        lines.append(f"target {name}: >= {target:.1f} of SUMO alone's real-time factor: "
                     f"{ratio:.2f} {'met' if ratio >= target else 'MISSED'}")  # fmt: skip
    for name, target in CONTROLLER_TARGETS.items():
        ms = cases[name]["controllers_per_truck_step_ms"]
        lines.append(f"target {name}: controllers <= {target:.2f} ms per truck-step: "
                     f"{ms:.3f} ms {'met' if ms <= target else 'MISSED'}")  # fmt: skip
    first, last = (cases[n]["controllers_per_truck_step_ms"] for n in
                   (min(CORRIDOR_CASES, key=CORRIDOR_CASES.__getitem__),
                    max(CORRIDOR_CASES, key=CORRIDOR_CASES.__getitem__)))  # fmt: skip
    growth = last / first
    lines.append(f"target corridor: controllers per truck-step grow <= {GROWTH_TARGET:.1f}x from "
                 f"{min(CORRIDOR_CASES.values())} to {max(CORRIDOR_CASES.values())} trucks: "
                 f"{growth:.2f}x {'met' if growth <= GROWTH_TARGET else 'MISSED'}")  # fmt: skip
    return lines


def main() -> None:
    """Print the table (or JSON) and the verdict against the targets."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--end", type=float, help="end time [s] of every run")
    args = parser.parse_args()
    cases: dict[str, Any] = dict(measure(args.end))
    options = option_costs(args.end)
    start = startup()
    if args.json:
        print(json.dumps(cases | {"sumo_options": options, "startup_s": start}, indent=2))
        return
    print(f"{'case':12s} {'trucks':>6s} {'platoons':>8s} {'sim [s]':>8s} {'wall [s]':>9s} "
          f"{'x real time':>12s} {'SUMO':>6s} {'ctrl':>6s} {'rest':>6s} {'background':>11s} "
          f"{'ctrl/truck-step':>16s} {'SUMO alone':>11s} {'of SUMO alone':>14s}")  # fmt: skip
    for name, c in cases.items():
        print(f"{name:12s} {c['controlled_trucks']:6.0f} {c['platoons']:8.0f} "
              f"{c['sim_time_s']:8.1f} {c['wall_time_s']:9.1f} {c['real_time_factor']:12.1f} "
              f"{c['share_sumo']:6.0%} {c['share_controllers']:6.0%} "
              f"{c['share_rest']:6.0%} {c['background_vehicles']:11.0f} "
              f"{c['controllers_per_truck_step_ms']:13.3f} ms "
              f"{c['sumo_alone_real_time_factor']:10.1f}x "
              f"{c['ratio_to_sumo_alone']:14.2f}")  # fmt: skip
    print(f"\n{'controllers per truck-step':28s} {'all':>9s} {'NMPC':>9s} {'DMPC':>9s} "
          f"{'the rest':>9s}")  # fmt: skip
    for name, c in cases.items():
        print(f"{name:28s} {c['controllers_per_truck_step_ms']:6.3f} ms "
              f"{c['nmpc_per_truck_step_ms']:6.3f} ms {c['dmpc_per_truck_step_ms']:6.3f} ms "
              f"{c['other_controllers_per_truck_step_ms']:6.3f} ms")  # fmt: skip
    print(f"\n{'against the floor':28s} {'floor [s]':>10s} {'wall/floor':>11s} "
          f"{'solves/truck-step':>18s} {'glue/truck-step':>16s}")  # fmt: skip
    for name, c in cases.items():
        print(
            f"{name:28s} {c['floor_s']:10.2f} {c['wall_over_floor']:11.2f} "
            f"{c['solves_per_truck_step_ms']:15.3f} ms {c['glue_per_truck_step_ms']:13.3f} ms"
        )
    print()
    for line in verdicts(cases):
        print(line)
    print(f"\nstart-up: a run of the default scenario to 0.05 s, without figures, takes "
          f"{start:.2f} s (least of {REPEATS})")  # fmt: skip
    print("\nSUMO alone: what its options cost (wall time [s], ratio to (a))")
    labels = list(next(iter(options.values())))
    print(f"{'option':56s} " + " ".join(f"{n:>20s}" for n in options))
    for label in labels:
        cells = [options[n][label] for n in options]
        print(f"{label:56s} " + " ".join(f"{c['wall_time_s']:11.2f} s {c['ratio_to_a']:5.2f}x"
                                         for c in cells))  # fmt: skip


if __name__ == "__main__":
    main()
