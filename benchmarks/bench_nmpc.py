"""Closed-loop benchmark of the inner loop's Problem 3: Gauss-Newton RTI vs IPOPT (DESIGN.md §7).

A thin wrapper: the method and the code are in :mod:`platoon_cosim.bench`
(:func:`~platoon_cosim.bench.nmpc_benchmark`). Run ``python benchmarks/bench_nmpc.py`` for the
table, ``--json`` for one JSON object, ``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from platoon_cosim.bench import REPEATS, format_nmpc_table, nmpc_benchmark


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
        "--repeats", type=int, default=REPEATS, help="timed replays per solver (min kept)"
    )
    args = parser.parse_args(argv)
    result = nmpc_benchmark(args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=2) if args.json else format_nmpc_table(result))


if __name__ == "__main__":
    main()
