"""The ``platoon-cosim`` command line (thin: it builds a configuration and calls the library).

A user mistake (bad parameter, missing file, existing output folder) prints one line
``platoon-cosim: error: ...`` naming the file and the key, and exits with status 2; nothing is
written. An interrupt (Ctrl-C, SIGINT) exits with 130, SIGTERM with 143 and SIGHUP with 129;
none of them leaves a partial output (:func:`main` turns the last two into :class:`Terminated`
while it runs).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from controllers.qp import DEFAULT_BACKEND
from platoon_cosim import __version__
from platoon_cosim.errors import PlatoonError, UsageError
from platoon_cosim.sumo_adapter import FCD_CHOICES  # loads no SUMO module

PROG = "platoon-cosim"

#: The signals that :func:`main` turns into :class:`Terminated`: what batch schedulers,
#: ``timeout``, ``kill`` and a closed terminal send (SIGINT is Python's KeyboardInterrupt).
TERMINATING_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class Terminated(BaseException):
    """A terminating signal arrived while :func:`main` ran (SIGTERM, SIGHUP).

    A ``BaseException`` like ``KeyboardInterrupt``, so that no ``except Exception`` on the way
    swallows it and every ``with`` block (SUMO, the staged output folder) is unwound.

    Parameters
    ----------
    signum
        The signal's number.
    """

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.name = signal.Signals(signum).name
        super().__init__(f"terminated by {self.name}")


@contextlib.contextmanager
def terminating_signals_raise() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :class:`Terminated` instead of killing.

    Only signals whose disposition is the default (death, leaving a staging folder behind) are
    taken over: one ignored (``nohup``) or handled by an embedding program stays as it is. The
    first signal raises; further ones are ignored while the stack unwinds, so the clean-up is not
    cut short (SIGKILL still kills). The previous handlers are restored at the end, and outside
    the main thread (where Python cannot set handlers) nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = False

    def handler(signum: int, frame: object) -> None:
        nonlocal fired
        if not fired:
            fired = True
            raise Terminated(signum)

    previous = {}
    for sig in TERMINATING_SIGNALS:
        if signal.getsignal(sig) is signal.SIG_DFL:
            previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _offline_document(config: Any, *, use_cache: bool) -> dict[str, Any]:
    import numpy as np

    from controllers.terminal import cache_key, gamma_h, terminal_ingredients

    p = config.outer_loop
    term = terminal_ingredients(p, config.v_range, use_cache=use_cache)
    x_min, x_max = p.state_bounds(0)
    u_min, u_max = p.input_bounds()
    du_min, du_max = p.increment_bounds()
    return {
        "tau1": p.tau1,
        "h": p.h,
        "v_min": config.v_range[0],
        "v_max": config.v_range[1],
        "Q": np.diag(p.Q).tolist(),
        "R": np.diag(p.R).tolist(),
        "P": term.P.tolist(),
        "K": term.K.tolist(),
        "omega": {"A": term.omega.A.tolist(), "b": term.omega.b.tolist()},
        "x_min": x_min.tolist(),
        "x_max": x_max.tolist(),
        "u_min": u_min.tolist(),
        "u_max": u_max.tolist(),
        "du_min": du_min.tolist(),
        "du_max": du_max.tolist(),
        "gamma_h": gamma_h(config.inner_loop, config.vehicle, use_cache=use_cache).tolist(),
        "omega_iterations": term.iterations,
        "cache_key": cache_key(p, config.v_range, True),
    }


def cmd_offline(args: argparse.Namespace) -> int:
    """``platoon-cosim offline``: terminal ingredients P, K and Omega (cached)."""
    from platoon_cosim.config import load_controller_config

    config = load_controller_config(args.params)
    doc = _offline_document(config, use_cache=not args.no_cache)
    if args.json:
        print(json.dumps(doc))
        return 0
    import numpy as np

    with np.printoptions(precision=4, suppress=True):
        print(
            f"Terminal ingredients for tau1 = {doc['tau1']} s, v in [{doc['v_min']}, "
            f"{doc['v_max']}] m/s (Problem 2, Omega (37))"
        )
        print("P =\n", np.array(doc["P"]))
        print("K =\n", np.array(doc["K"]))
        print("Gamma_h (inner loop, discrete Lemma 2) =\n", np.array(doc["gamma_h"]))
        b = doc["omega"]["b"]
        print(
            f"Omega = {{x : A x <= b}} with {len(b)} rows "
            f"({doc['omega_iterations']} invariant-set iterations)"
        )
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """``platoon-cosim reproduce outer-loop``: Section V.A, Case 1 or 2."""
    from platoon_cosim.config import load_controller_config
    from platoon_cosim.outputs import check_output_dir
    from platoon_cosim.reproduce import reproduce_outer_loop

    check_output_dir(args.out, force=args.force)  # before any work
    config = load_controller_config(args.params)
    doc = reproduce_outer_loop(args.case, args.out, config, backend=args.backend, force=args.force)
    if not args.quiet:
        print(
            f"Section V.A, Case {args.case}: wrote {args.out}/trajectories.csv, summary.json, "
            "figure.png"
        )
        for name, s in doc["controllers"].items():
            settle = s["settling_time_s"]
            print(
                f"  {name:18s} settles (20) at {settle if settle is not None else 'never':>5} s, "
                f"increment violations {s['increment_violations']:3d}, state violations "
                f"{s['state_violations']:3d}, softened steps {s['softened_steps']}, "
                f"fallbacks {s['fallback_steps']}"
            )
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """``platoon-cosim bench``: short versions of both loops' speed benchmarks."""
    from platoon_cosim.bench import bench_summary, format_summary

    doc = bench_summary(quick=not args.full)
    print(json.dumps(doc) if args.json else format_summary(doc))
    return 0


#: The bundled scenarios (a folder each; package data, wherever the package is installed) and the
#: default one.
SCENARIOS_DIR = Path(str(resources.files("sumo_scenarios")))
DEFAULT_SCENARIO = "cut_in_constant_speed"


def bundled_scenarios() -> list[Path]:
    """The bundled scenario folders (those with a ``platoon.toml``)."""
    if not SCENARIOS_DIR.is_dir():
        return []
    return sorted(p for p in SCENARIOS_DIR.iterdir() if (p / "platoon.toml").exists())


def cmd_scenarios(args: argparse.Namespace) -> int:
    """``platoon-cosim scenarios``: one line per bundled scenario."""
    from platoon_cosim.scenario import load_scenario

    for folder in bundled_scenarios():
        s = load_scenario(folder)
        kinds = ", ".join(f"{m.request.kind.value} of {m.request.vehicle} {m.trigger.describe()}"
                          for m in s.manoeuvres) or "vehicle-following"  # fmt: skip
        default = "  (default)" if folder.name == DEFAULT_SCENARIO else ""
        what = f"{len(s.members)} trucks behind {s.leader}, {kinds}"
        if s.formation is not None:
            f = s.formation
            formed = (f"platoons from traffic: {', '.join(sorted(f.types))} at penetration "
                      f"{f.penetration:g}")  # fmt: skip
            what = f"{what}; {formed}" if s.leader else formed
        print(f"{folder.name:24s} {what}; {s.sumocfg}{default}")
    return 0


def cmd_init(args: argparse.Namespace) -> int:
    """``platoon-cosim init DIR [--from NAME]``: a bundled scenario copied into DIR to edit."""
    names = {p.name: p for p in bundled_scenarios()}
    source = names.get(args.source)
    if source is None:
        raise UsageError(f"--from {args.source!r}: no such bundled scenario; expected one of "
                         f"{', '.join(sorted(names))}")  # fmt: skip
    target: Path = args.dir
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise UsageError(f"{target}: exists and is not an empty folder; choose a new one")
    partial = target.with_name(f".{target.name}.partial-init")
    shutil.rmtree(partial, ignore_errors=True)
    try:  # copied aside, then moved into place: never half a scenario
        shutil.copytree(source, partial, ignore=shutil.ignore_patterns("__pycache__"))
        if target.exists():
            target.rmdir()
        partial.rename(target)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    print(f"{target}: a copy of {args.source}; run it with: {PROG} run {target}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """``platoon-cosim run``: co-simulate a scenario in SUMO and write its outputs."""
    import sys as _sys

    from platoon_cosim.outputs import check_output_dir
    from platoon_cosim.run import run_scenario
    from platoon_cosim.scenario import load_scenario
    from platoon_cosim.sumo_adapter import check_action_step_length

    target = args.scenario or SCENARIOS_DIR / DEFAULT_SCENARIO
    scenario = load_scenario(Path(target))
    if args.action_step_length is not None:
        why = check_action_step_length(args.action_step_length, scenario.step_length)
        if why is not None:
            raise UsageError(f"--action-step-length {args.action_step_length:g}: {why} "
                             f"(the step length of {scenario.sumocfg})")  # fmt: skip
    out = args.out or Path("out") / scenario.name
    check_output_dir(out, force=args.force)
    show = not args.quiet and _sys.stderr.isatty()
    summary = run_scenario(scenario, out, end=args.end, seed=args.seed, gui=args.gui,
                           csv=args.csv, force=args.force, progress=show,
                           figures=not args.no_figures, fcd=args.fcd,
                           action_step_length=args.action_step_length)  # fmt: skip
    if not args.quiet:
        print(f"{scenario.name}: {summary['sim_time_s']:.1f} s simulated in "
              f"{summary['wall_time_s']:.1f} s ({summary['real_time_factor']:.1f}x real time); "
              f"phases {' -> '.join(summary['phases'])}; collisions: platoon "
              f"{summary['collisions_platoon']}, total {summary['collisions_total']}; "
              f"increment violations {summary['increment_violations']}; "
              f"outputs in {out}")  # fmt: skip
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    """``platoon-cosim batch``: run a study's variants on Dask, resumably."""
    from platoon_cosim.study import finished, load_study, run_study, write_results

    study = load_study(args.study)
    out = args.out or Path("out") / args.study.stem
    n = len(study.runs())
    try:
        counts = run_study(study, out, workers=args.workers, scheduler=args.scheduler,
                           retry_failed=args.retry_failed)  # fmt: skip
    except (KeyboardInterrupt, Terminated) as e:  # every finished run is on disk already
        if (out / "runs").is_dir():
            write_results(out)
        kept = len(finished(out / "runs")) if (out / "runs").is_dir() else 0
        how = "interrupted" if isinstance(e, KeyboardInterrupt) else f"terminated by {e.name}"
        print(f"{PROG}: {how}; the {kept} finished runs are kept in {out} (rerun to go on)",
              file=sys.stderr)  # fmt: skip
        return 130 if isinstance(e, KeyboardInterrupt) else 128 + e.signum
    print(f"{args.study.name}: {n} runs: {counts['done']} done, {counts['failed']} failed, "
          f"{counts['skipped']} already there; table in {out / 'results.parquet'}")  # fmt: skip
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """``platoon-cosim report DIR``: rebuild a study's table, summary and plots from its runs."""
    from platoon_cosim.errors import UsageError
    from platoon_cosim.study import write_report

    if not (args.dir / "runs").is_dir():
        raise UsageError(f"{args.dir}: not a study folder (no runs/ in it)")
    for path in write_report(args.dir):
        print(path)
    return 0


def _backend(name: str) -> str:
    from controllers.qp import backend_names

    if name not in backend_names():
        raise argparse.ArgumentTypeError(
            f"unknown QP backend {name!r}; choose from {', '.join(backend_names())}"
        )
    return name


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by the tests and the README check)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Truck platoons with cut-in/cut-out under hierarchical DMPC/NMPC control, "
        "co-simulated in Eclipse SUMO.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    params_help = (
        "TOML file with [vehicle], [outer_loop], [inner_loop] overrides (README, Parameters)"
    )
    off = sub.add_parser("offline", help="compute the terminal ingredients P, K, Omega (cached)")
    off.add_argument("--json", action="store_true", help="print one JSON object")
    off.add_argument("--params", type=Path, metavar="FILE", help=params_help)
    off.add_argument("--no-cache", action="store_true", help="recompute, ignore the disk cache")
    off.set_defaults(func=cmd_offline)

    rep = sub.add_parser("reproduce", help="reproduce an experiment of the paper")
    rep_sub = rep.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    outer = rep_sub.add_parser(
        "outer-loop", help="Section V.A: DMPC vs Controllers A and B on the LPV model"
    )
    outer.add_argument("--case", type=int, choices=(1, 2), required=True)
    outer.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    outer.add_argument("--force", action="store_true", help="replace an existing output folder")
    outer.add_argument("--params", type=Path, metavar="FILE", help=params_help)
    outer.add_argument(
        "--backend", type=_backend, default=DEFAULT_BACKEND, help="QP backend of the DMPCs"
    )
    outer.add_argument("--quiet", action="store_true", help="print nothing on success")
    outer.set_defaults(func=cmd_reproduce)

    run = sub.add_parser("run", help="co-simulate a scenario in SUMO (default: the cut-in)")
    run.add_argument("scenario", nargs="?", type=Path, metavar="SCENARIO.sumocfg",
                     help=f"a .sumocfg (or its folder); default: {DEFAULT_SCENARIO}")  # fmt: skip
    run.add_argument("--out", type=Path, metavar="DIR", help="output folder (default out/NAME)")
    run.add_argument("--end", type=float, metavar="T", help="end time [s]")
    run.add_argument("--seed", type=int, metavar="S", help="SUMO's random seed")
    run.add_argument("--gui", action="store_true", help="watch it in sumo-gui (traci)")
    run.add_argument("--csv", action="store_true", help="also write timeseries.csv")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no summary line")
    run.add_argument("--force", action="store_true", help="replace an existing output folder")
    run.add_argument("--no-figures", action="store_true",
                     help="skip run.png, timing.png and time-space.png (seconds)")  # fmt: skip
    run.add_argument("--fcd", choices=FCD_CHOICES, default=None,
                     help="SUMO's fcd.parquet: the platoon's vehicles (default; all vehicles "
                          "with [formation]), all vehicles, or none")  # fmt: skip
    run.add_argument("--action-step-length", type=float, metavar="S",
                     help="background drivers' action-step length [s], a whole multiple of the "
                          "scenario's step length (default: SUMO's, the step length)")  # fmt: skip
    run.set_defaults(func=cmd_run)
    batch = sub.add_parser("batch", help="run a study's variants in parallel (Dask), resumably")
    batch.add_argument("study", type=Path, metavar="STUDY.toml", help="the study file")
    batch.add_argument("--out", type=Path, metavar="DIR", help="study folder (default out/NAME)")
    batch.add_argument("--workers", type=int, metavar="N",
                       help="local worker processes (default: one per core)")  # fmt: skip
    batch.add_argument("--scheduler", metavar="ADDRESS",
                       help="submit to a running Dask scheduler (tcp://host:port)")  # fmt: skip
    batch.add_argument("--retry-failed", action="store_true", help="rerun the failed runs")
    batch.set_defaults(func=cmd_batch)
    report = sub.add_parser("report", help="rebuild a study's table, summary and plots")
    report.add_argument("dir", type=Path, metavar="DIR", help="the study folder")
    report.set_defaults(func=cmd_report)
    scen = sub.add_parser("scenarios", help="list the bundled scenarios")
    scen.set_defaults(func=cmd_scenarios)
    init = sub.add_parser("init", help="copy a bundled scenario into a new folder to edit")
    init.add_argument("dir", type=Path, metavar="DIR", help="the new scenario folder")
    init.add_argument("--from", dest="source", default=DEFAULT_SCENARIO, metavar="NAME",
                      help=f"the bundled scenario (default: {DEFAULT_SCENARIO})")  # fmt: skip
    init.set_defaults(func=cmd_init)

    bench = sub.add_parser(
        "bench", help="time the DMPC and NMPC solvers on this machine (short runs, < 1 min)"
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    length = bench.add_mutually_exclusive_group()
    length.add_argument("--quick", action="store_true", help="short runs (the default)")
    length.add_argument("--full", action="store_true", help="the full benchmarks (slower)")
    bench.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status.

    While a command runs, SIGTERM and SIGHUP unwind it as Ctrl-C does (see
    :func:`terminating_signals_raise`): SUMO is closed, a staged output folder removed, and the
    status is 128 + the signal's number.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with terminating_signals_raise():
            return int(args.func(args))
    except PlatoonError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing was written", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"{PROG}: terminated by {e.name}; nothing was written", file=sys.stderr)
        return 128 + e.signum


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


def console() -> None:
    """Console-script wrapper: exit with :func:`main`'s status (quietly into a closed pipe)."""
    try:
        status = main()
        sys.stdout.flush()
    except BrokenPipeError:  # `platoon-cosim scenarios | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 0
    sys.exit(status)
