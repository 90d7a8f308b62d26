"""Closed-loop benchmark of the outer loop's Problem 4 across QP backends (DESIGN.md §7).

A thin wrapper: the method and the code are in :mod:`platoon_cosim.bench`
(:func:`~platoon_cosim.bench.dmpc_benchmark`). Run ``python benchmarks/bench_dmpc.py`` for the
table, ``--json`` for one JSON object, ``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from platoon_cosim.bench import REPEATS, dmpc_benchmark, format_dmpc_table

#: The names this script had before the code moved to ``platoon_cosim.bench``.
run = dmpc_benchmark
format_table = format_dmpc_table


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point: print the table, or one JSON object with ``--json``.

    Parameters
    ----------
    argv
        Arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer steps (smoke test)")
    parser.add_argument(
        "--repeats", type=int, default=REPEATS, help="timed replays per backend (min kept)"
    )
    args = parser.parse_args(argv)
    result = dmpc_benchmark(args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=2) if args.json else format_dmpc_table(result))


if __name__ == "__main__":
    main()
