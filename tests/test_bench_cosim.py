"""The benchmark scripts keep working: their output on short runs (no timing assertions)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_cosim.py"


def test_short_runs_report_every_figure() -> None:
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--json", "--end", "2"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    cases = json.loads(proc.stdout)
    options = cases.pop("sumo_options")
    assert 0 < cases.pop("startup_s") < 600
    assert set(cases) == {"default", "10 trucks", "20 trucks", "corridor 20", "corridor 50",
                          "corridor 100"}  # fmt: skip
    assert set(options) == {"default", "20 trucks"}
    for name, rows in options.items():
        assert [label[:3] for label in rows] == [f"({c})" for c in "abcdefgh"]
        assert all(r["wall_time_s"] > 0 for r in rows.values()), name
        assert rows["(a) co-simulation default"]["ratio_to_a"] == 1.0
        for r in rows.values():
            assert (
                r["ratio_to_a"]
                == r["wall_time_s"] / rows["(a) co-simulation default"]["wall_time_s"]
            )
    for name, c in cases.items():
        assert c["sim_time_s"] > 1.5, name
        shares = c["share_sumo"] + c["share_controllers"] + c["share_rest"]
        assert abs(shares - 1.0) < 1e-9 and min(c["share_sumo"], c["share_controllers"]) > 0
        assert c["controllers_per_truck_step_ms"] > 0 and c["sumo_alone_real_time_factor"] > 0
        assert c["ratio_to_sumo_alone"] == c["real_time_factor"] / c["sumo_alone_real_time_factor"]
        assert c["collisions_platoon"] == 0
        split = (c["nmpc_per_truck_step_ms"] + c["dmpc_per_truck_step_ms"]
                 + c["other_controllers_per_truck_step_ms"])  # fmt: skip
        assert abs(split - c["controllers_per_truck_step_ms"]) < 1e-9
        assert c["nmpc_per_truck_step_ms"] > 0 and c["truck_steps"] > 0
        # against the floor (issue #21): libsumo stepping plus the solves
        assert c["floor_s"] > c["libsumo_stepping_s"] > 0
        assert c["wall_over_floor"] == c["wall_time_s"] / c["floor_s"]
        per_step = c["solves_per_truck_step_ms"] + c["glue_per_truck_step_ms"]
        assert abs(per_step * c["truck_steps"] / 1e3 + c["libsumo_stepping_s"]
                   - c["wall_time_s"]) < 1e-9  # fmt: skip
    for n in (20, 50, 100):  # the corridor at scale: its platoons of five, all on the road
        c = cases[f"corridor {n}"]
        assert c["controlled_trucks"] >= n and c["platoons"] >= n // 4, c


BENCHMARKS = SCRIPT.parent


def test_the_nmpc_parts_benchmark_reports_its_comparisons() -> None:
    """With and without cse the C functions make the same operations (compiled without fused
    multiply-adds, ``controllers.codegen.CFLAGS``): bit-equal by construction. The C iterations
    against the Python ones are not by construction (numpy's dot product may sum in another
    order): the benchmark prints their largest difference, here 0, held below 1e-9 as
    tests/test_nmpc.py holds them."""
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "bench_nmpc_parts.py"), "--steps", "20"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    cse = [line for line in lines if line.strip().startswith(("nmpc_lin", "nmpc_evaluate"))]
    assert len(cse) == 2 and all(line.endswith("outputs bit-equal") for line in cse), cse
    (solve,) = [line for line in lines if line.startswith("Nmpc.solve")]
    m = re.search(r"results differ by ([\d.e+-]+) relative at most$", solve)
    assert m and float(m[1]) < 1e-9, solve  # the paths agree in units (tests/test_nmpc.py)
    assert "per solve of the Python iterations (20 problems)" in proc.stdout


def test_compare_runs_finds_a_tree_equal_to_itself(tmp_path: Path) -> None:
    root = BENCHMARKS.parent
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "compare_runs.py"), "--before", str(root), "--end", "3"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "events identical" in proc.stdout
    assert "largest relative difference: 0.00e+00 (within 1e-9)" in proc.stdout
