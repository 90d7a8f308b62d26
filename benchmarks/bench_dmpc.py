"""Closed-loop benchmark of the outer loop's Problem 4 across QP backends (DESIGN.md §7).

A thin wrapper: the method and the code are in :mod:`platoon_cosim.bench`
(:func:`~platoon_cosim.bench.dmpc_benchmark`). Run ``python benchmarks/bench_dmpc.py`` for the
table, ``--json`` for one JSON object, ``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

from platoon_cosim.bench import dmpc_benchmark, format_dmpc_table, script_main

if __name__ == "__main__":
    script_main(__doc__, dmpc_benchmark, format_dmpc_table)
