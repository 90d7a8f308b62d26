"""Closed-loop benchmark of the inner loop's Problem 3: Gauss-Newton RTI vs IPOPT (DESIGN.md §7).

A thin wrapper: the method and the code are in :mod:`platoon_cosim.bench`
(:func:`~platoon_cosim.bench.nmpc_benchmark`). Run ``python benchmarks/bench_nmpc.py`` for the
table, ``--json`` for one JSON object, ``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

from platoon_cosim.bench import format_nmpc_table, nmpc_benchmark, script_main

if __name__ == "__main__":
    script_main(__doc__, nmpc_benchmark, format_nmpc_table)
