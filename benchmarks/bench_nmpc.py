"""Closed-loop benchmark of the inner loop's Problem 3: Gauss-Newton vs IPOPT (DESIGN.md §7).

A thin wrapper: the method and the code are in :mod:`platoon_cosim.bench`
(:func:`~platoon_cosim.bench.nmpc_benchmark`). Two cases: the paper's Table II truck (the
real-time iteration against IPOPT), and the scenarios' default truck,
``ControllerConfig.truck()`` (the 18 t truck, up to 3 Gauss-Newton iterations, inside its
envelope, on ``controllers.plant.TruckPlant``:
:func:`~platoon_cosim.bench.truck_benchmark`), with the verdict for its target
``p99 <= 0.5 ms`` per solve. Run ``python benchmarks/bench_nmpc.py`` for the tables and the
p50 / p99 / max per case, ``--json`` for one JSON object (the default truck's case under
``"default_truck"``), ``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

from platoon_cosim.bench import format_nmpc_table, nmpc_benchmark, script_main

if __name__ == "__main__":
    script_main(__doc__, nmpc_benchmark, format_nmpc_table)
