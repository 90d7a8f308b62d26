"""A short default run against its time series stored in ``tests/data/reference/``.

Speed work on the hot path (issue #12) must not change what a run computes: the default
scenario (``cut_in_constant_speed``, seed 1) is run in SUMO to 55 s (the cut-in is requested at
40 s, so the run holds vehicle following, gap generation and the start of the lane change) and
compared with the stored run.

The comparison is portable (issue #19; STYLE.md #19): it is stated in the quantities' units,
not in bits. Another CPU's SIMD paths, another libm or BLAS change the last bits of a run's
numbers: the offline ingredients (the LMIs of ``controllers.terminal``, solved afresh in every
new cache) come out slightly different, the inner loop's Gauss-Newton then stops one iteration
earlier or later at a few steps (``inner_status`` flips between ``optimal`` and
``iteration-limit``), and the closed loop carries the difference on. What is compared:

* the rows (``t``, ``vehicle``): the same, ``t`` to 1 us;
* every float column within its :data:`TOLERANCES` entry, an absolute tolerance in the
  column's unit at every row (NaN, an empty value, only where the stored one is empty); a float
  column without an entry is a difference itself. The solvers' timings are not compared;
* the phase-like columns (:data:`SEGMENTS`: ``phase``, ``predecessor``, ``lane_target``,
  ``manoeuvring``): per truck the same sequence of values, each starting within
  :data:`EVENT_TOLERANCE_S` of the stored start;
* the per-step statuses (:data:`STATUSES`: ``outer_status``, ``inner_status``, ``fallback``): per
  truck and value, the number of rows within :data:`STATUS_ROWS` of the stored number (a flipped
  step is no difference, a status held for a second is);
* ``events.csv``: the same sequence of (vehicle, from, to, reason), each event within
  :data:`EVENT_TOLERANCE_S` of the stored time, the figures in a reason within one unit of
  their last printed digit.

What last-bit perturbations produce (measured on this project's x86-64 machine with AVX-512,
the largest difference over all rows from a run of the same tree; rows 2-4 with the offline
ingredients of the cache, row 5 computing them again; the tests below run rows 1 and 5):

=========================================  ==========  ==========  ==========  ============
run                                        x, e_x [m]  v_x [m/s]   F_x [N]     inner_status
=========================================  ==========  ==========  ==========  ============
departPos, departSpeed x (1 + 1e-12)       9.5e-10     1.0e-9      2.3e-4      8 rows
numpy and OpenBLAS on AVX2 (no AVX-512)    0           0           0           0
numpy baseline only, OpenBLAS Nehalem      9.4e-10     8.6e-10     1.9e-4      7 rows
libm without its AVX2/FMA variants         0           0           4.5e-13     0
all three, offline ingredients recomputed  6.2e-6      2.5e-6      9.1e-2      7 rows
the stored run (written elsewhere)         2.1e-5      8.0e-6      3.0e-1      12 rows
=========================================  ==========  ==========  ==========  ============

(y, v_y, e_y stay below 1.4e-7 m, m/s; the angles and delta_f below 2e-7 rad, rad/s; the
status counts differed by at most 6 rows per truck and value.) The tolerances lie at least 30
times above the largest of these (x: 47 times, F_x: 33 times) and still catch a change that
matters (tested here): a truck moved by 1 cm, or the outer loop's spacing weight Q[0] raised
by 1 % (x then differs by 4.5 mm and F_x by 110 N within 10 s; 7 mm and 130 N by 55 s).

A deliberate change of the numbers is stored anew with
``python tests/test_reference_run.py --write`` and named in the README.
"""

from __future__ import annotations

import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "sumo_scenarios" / "cut_in_constant_speed"
STORED = Path(__file__).resolve().parent / "data" / "reference"
END_S = 55.0

#: Absolute tolerance of every float column, in the column's unit; None: not compared.
T_TOLERANCE = 1e-6  # s
TOLERANCES: dict[str, float | None] = {
    "t": T_TOLERANCE,
    "x": 1e-3,  # m
    "y": 1e-3,  # m
    "psi": 1e-4,  # rad
    "v_x": 1e-3,  # m/s
    "v_y": 1e-3,  # m/s
    "gamma": 1e-4,  # rad/s
    "F_x": 10.0,  # N (the run's forces reach 1.4e4 N)
    "delta_f": 1e-4,  # rad
    "e_x": 1e-3,  # m
    "e_y": 1e-3,  # m
    "e_psi": 1e-4,  # rad
    "v_x_ref": 1e-3,  # m/s
    "v_y_ref": 1e-3,  # m/s
    "gamma_ref": 1e-4,  # rad/s
    "gap": 1e-3,  # m
    "F_x_applied": 10.0,  # N
    "delta_f_applied": 1e-4,  # rad
    "kappa": 1e-6,  # 1/m (a radius of 1000 km)
    "lane_gap": 1e-3,  # m
    "outer_solve_s": None,  # wall-clock measurements: they differ from run to run
    "inner_solve_s": None,
}
#: Columns that hold a value for a stretch of steps: compared as per-truck sequences of values.
SEGMENTS = ("phase", "predecessor", "lane_target", "manoeuvring", "platoon")
#: Per-step statuses: compared as per-truck counts of each value.
STATUSES = ("outer_status", "inner_status", "fallback")
#: How far a phase switch or an event may move [s].
EVENT_TOLERANCE_S = 0.5
#: By how many rows the count of a status value of one truck may differ (0.75 s of steps).
STATUS_ROWS = 15


def run(
    out: Path, scenario: Path = SCENARIO, end: float = END_S, env: dict[str, str] | None = None
) -> None:
    """The reference run, in its own process (libsumo runs one simulation per process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(scenario), "--out", str(out),
         "--end", str(end), "--seed", "1", "--quiet", "--no-figures"],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]


def until(frame: pd.DataFrame, end: float) -> pd.DataFrame:
    """The rows of ``frame`` before ``end`` [s] (the stored run's prefix for a shorter run)."""
    return frame[frame["t"] < end - 1e-6].reset_index(drop=True)


def _segments(times: np.ndarray, values: np.ndarray) -> tuple[list[object], np.ndarray]:
    """The values of one truck's column as a sequence of stretches, and their start times."""
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    return [values[i] for i in starts], times[starts]


def differences(new: pd.DataFrame, old: pd.DataFrame) -> list[str]:
    """What differs between two time series beyond the tolerances, a line per column."""
    if list(new.columns) != list(old.columns) or len(new) != len(old):
        return [f"columns {list(new.columns)} x {len(new)} rows, stored "
                f"{list(old.columns)} x {len(old)} rows"]  # fmt: skip
    same_rows = np.array_equal(new["vehicle"].to_numpy(), old["vehicle"].to_numpy()) and bool(
        np.all(np.abs(new["t"].to_numpy() - old["t"].to_numpy()) <= T_TOLERANCE)
    )
    if not same_rows:
        return ["rows: (t, vehicle) differ from the stored ones"]
    out = []
    vehicles = sorted(set(old["vehicle"]))
    for col in new.columns:
        a, b = new[col].to_numpy(), old[col].to_numpy()
        if col in ("t", "vehicle"):
            continue
        if col in TOLERANCES:
            tol = TOLERANCES[col]
            if tol is None:
                continue
            a, b = a.astype(float), b.astype(float)
            nan_a, nan_b = np.isnan(a), np.isnan(b)
            gap = np.where(nan_a | nan_b, 0.0, np.abs(a - b))
            bad = (nan_a != nan_b) | (gap > tol)
            if bad.any():
                i = int(np.argmax(bad))
                out.append(f"{col}: {int(bad.sum())} rows beyond {tol:g}, largest difference "
                           f"{gap.max():.3g}, first at t = {new['t'].iloc[i]} "
                           f"({new['vehicle'].iloc[i]}): {a[i]!r} vs stored {b[i]!r}")  # fmt: skip
        elif col in SEGMENTS:
            for v in vehicles:
                rows = (old["vehicle"] == v).to_numpy()
                t = old["t"].to_numpy()[rows]
                seq_a, start_a = _segments(t, a[rows])
                seq_b, start_b = _segments(t, b[rows])
                if seq_a != seq_b:
                    out.append(f"{col}: {v} goes through {seq_a}, stored {seq_b}")
                elif np.any(moved := np.abs(start_a - start_b) > EVENT_TOLERANCE_S):
                    i = int(np.argmax(moved))
                    out.append(f"{col}: {v} is {seq_a[i]!r} from t = {start_a[i]}, stored from "
                               f"{start_b[i]} (more than {EVENT_TOLERANCE_S} s apart)")  # fmt: skip
        elif col in STATUSES:
            counts_a = pd.Series(a).groupby(old["vehicle"].to_numpy()).value_counts()
            counts_b = pd.Series(b).groupby(old["vehicle"].to_numpy()).value_counts()
            diff = counts_a.sub(counts_b, fill_value=0)
            bad_counts = diff[diff.abs() > STATUS_ROWS]
            if len(bad_counts):
                (v, value), _ = next(iter(bad_counts.items()))
                out.append(f"{col}: {v} is {value!r} in {int(counts_a.get((v, value), 0))} rows, "
                           f"stored {int(counts_b.get((v, value), 0))} (more than "
                           f"{STATUS_ROWS} apart)")  # fmt: skip
        else:
            out.append(f"{col}: no tolerance stated (TOLERANCES, SEGMENTS or STATUSES)")
    return out


#: A figure printed with decimals (``17.5 m/s``); integers (``V2``, ``(20)``) are text.
_NUMBER = re.compile(r"(?<![\w.])-?\d+\.\d+(?:e[-+]?\d+)?")


def _same_reason(a: str, b: str) -> bool:
    """The same text, its figures within one unit of their last printed digit."""
    if _NUMBER.sub("#", a) != _NUMBER.sub("#", b):
        return False
    for x, y in zip(_NUMBER.findall(a), _NUMBER.findall(b), strict=True):
        mantissa, _, exponent = x.partition("e")
        unit = 10.0 ** (int(exponent or 0) - len(mantissa.split(".")[1]))
        if abs(float(x) - float(y)) > 1.01 * unit:
            return False
    return True


def event_differences(new: pd.DataFrame, old: pd.DataFrame) -> list[str]:
    """What differs between two ``events.csv``: their sequence, times and reasons."""
    if len(new) != len(old):
        return [f"events: {len(new)} events, stored {len(old)}"]
    out = []
    for i, (a, b) in enumerate(zip(new.itertuples(), old.itertuples(), strict=True)):
        if (a.vehicle, a.from_phase, a.to_phase) != (b.vehicle, b.from_phase, b.to_phase) or (
            not _same_reason(str(a.reason), str(b.reason))
        ):
            out.append(f"event {i}: {a.vehicle} {a.from_phase} -> {a.to_phase} ({a.reason}), "
                       f"stored {b.vehicle} {b.from_phase} -> {b.to_phase} ({b.reason})")  # fmt: skip
        elif abs(a.t - b.t) > EVENT_TOLERANCE_S:
            out.append(f"event {i} ({a.reason}): at t = {a.t}, stored {b.t}")
    return out


def compare_with_stored(out: Path, end: float = END_S) -> list[str]:
    """Everything that differs between the run in ``out`` and the stored one (to ``end``)."""
    new = pd.read_parquet(out / "timeseries.parquet")
    old = until(pd.read_parquet(STORED / "timeseries.parquet"), end)
    events = pd.read_csv(out / "events.csv")
    stored_events = pd.read_csv(STORED / "events.csv")
    return differences(new, old) + event_differences(
        events, stored_events[stored_events["t"] < end - 1e-6].reset_index(drop=True)
    )


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output folder of the reference run."""
    out = tmp_path_factory.mktemp("reference") / "out"
    run(out)
    return out


def test_default_run_matches_the_stored_one(reference: Path) -> None:
    problems = compare_with_stored(reference)
    assert not problems, "\n".join(problems)


def test_every_float_column_has_a_stated_tolerance() -> None:
    stored = pd.read_parquet(STORED / "timeseries.parquet")
    floats = {c for c in stored.columns if stored[c].dtype.kind == "f"}
    assert floats == set(TOLERANCES)
    others = set(stored.columns) - floats - {"vehicle"}
    assert others == set(SEGMENTS) | set(STATUSES)
    new = stored.copy()
    new["brake_temperature"] = 300.0  # a new column: a difference until its tolerance is stated
    problems = differences(new, stored.assign(brake_temperature=300.0))
    assert problems == ["brake_temperature: no tolerance stated (TOLERANCES, SEGMENTS or STATUSES)"]


def test_the_comparison_sees_a_truck_moved_by_1_cm() -> None:
    old = pd.read_parquet(STORED / "timeseries.parquet")
    assert not differences(old.copy(), old)
    stretch = (old["vehicle"] == "V3") & old["t"].between(20.0, 30.0)
    moved = old.copy()
    moved.loc[stretch, "x"] += 0.01
    problems = differences(moved, old)
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"x: {int(stretch.sum())} rows beyond 0.001"), problems
    # what another machine gives (2e-5 m, 0.3 N: the module's docstring) is no difference
    close = old.copy()
    for col, step in (("x", 2e-5), ("e_x", 2e-5), ("v_x", 8e-6), ("F_x", 0.3), ("y", 1.4e-7)):
        close.loc[stretch, col] += step
    assert not differences(close, old)


def test_statuses_survive_one_flipped_step_but_not_a_held_one() -> None:
    old = pd.read_parquet(STORED / "timeseries.parquet")
    v1 = (old["vehicle"] == "V1").to_numpy()
    flipped = old.copy()
    flipped.loc[np.flatnonzero(v1)[[100, 400, 700]], "inner_status"] = "iteration-limit"
    flipped.loc[np.flatnonzero(v1)[500], "fallback"] = True
    assert not differences(flipped, old)
    held = old.copy()
    held.loc[np.flatnonzero(v1)[400:440], "inner_status"] = "iteration-limit"  # 2 s
    (problem,) = differences(held, old)
    assert problem.startswith("inner_status: V1 is 'iteration-limit' in 40 rows, stored 0")
    # a phase switch a step later is none; a second later, or another phase, is one
    v2 = (old["vehicle"] == "V2").to_numpy()
    gap_generation = np.flatnonzero(v2 & (old["phase"] == "gap-generation").to_numpy())
    late = old.copy()
    late.loc[gap_generation[0], "phase"] = "vehicle-following"
    assert not differences(late, old)
    later = old.copy()
    later.loc[gap_generation[:20], "phase"] = "vehicle-following"
    (problem,) = differences(later, old)
    assert problem.startswith("phase: V2 is 'gap-generation' from t = 41.0, stored from 40.0")
    other = old.copy()
    other.loc[gap_generation[:5], "phase"] = "lane-changing"
    (problem,) = differences(other, old)
    assert problem.startswith("phase: V2 goes through")


def test_events_agree_in_sequence_and_within_half_a_second() -> None:
    old = pd.read_csv(STORED / "events.csv")
    assert not event_differences(old.copy(), old)
    shifted = old.assign(t=old["t"] + 0.3)
    assert not event_differences(shifted, old)
    late = old.copy()
    late.loc[3, "t"] += 1.0
    assert event_differences(late, old) == [f"event 3 ({old.loc[3, 'reason']}): at t = "
                                            f"{old.loc[3, 't'] + 1.0}, stored {old.loc[3, 't']}"]  # fmt: skip
    rounded = old.copy()  # a figure rounded the other way: 17.5 -> 17.6 m/s
    rounded.loc[2, "reason"] = old.loc[2, "reason"].replace("17.5", "17.6")
    assert rounded.loc[2, "reason"] != old.loc[2, "reason"]
    assert not event_differences(rounded, old)
    faster = old.copy()
    faster.loc[2, "reason"] = old.loc[2, "reason"].replace("17.5", "17.8")
    assert len(event_differences(faster, old)) == 1
    other = old.copy()
    other.loc[1, "to_phase"] = "lane-changing"
    assert len(event_differences(other, old)) == 1
    assert len(event_differences(old.iloc[:-1], old)) == 1


def test_a_one_percent_gain_change_is_flagged(tmp_path: Path) -> None:
    """The outer loop's spacing weight Q[0] 1 % higher: a real run, 10 s, against the stored."""
    from controllers.kinematics import OuterLoopParams

    scenario = tmp_path / "scenario"
    shutil.copytree(SCENARIO, scenario)
    q = list(OuterLoopParams().Q)
    q[0] *= 1.01
    with (scenario / "platoon.toml").open("a") as f:
        f.write(f"\n[outer_loop]\nQ = {q!r}\n")
    run(tmp_path / "out", scenario, end=10.0)
    problems = compare_with_stored(tmp_path / "out", end=10.0)
    flagged = {line.split(":")[0] for line in problems}
    assert {"x", "v_x", "e_x", "F_x", "gap"} <= flagged, problems


def _moved_initial_state(scenario: Path) -> None:
    """``departPos`` and ``departSpeed`` of the controlled trucks times (1 + 1e-12)."""
    routes = scenario / "routes.rou.xml"
    tree = ET.parse(routes)
    moved = 0
    for vehicle in tree.getroot().iter("vehicle"):
        if vehicle.get("type") == "platoon_truck":
            for key in ("departPos", "departSpeed"):
                vehicle.set(key, repr(float(vehicle.get(key, "nan")) * (1.0 + 1e-12)))
            moved += 1
    assert moved == 3
    tree.write(routes, encoding="UTF-8", xml_declaration=True)


def test_an_initial_state_moved_by_1e_12_still_matches(reference: Path, tmp_path: Path) -> None:
    scenario = tmp_path / "scenario"
    shutil.copytree(SCENARIO, scenario)
    _moved_initial_state(scenario)
    run(tmp_path / "out", scenario)
    new = pd.read_parquet(tmp_path / "out" / "timeseries.parquet")
    unmoved = pd.read_parquet(reference / "timeseries.parquet")
    assert not np.array_equal(new["x"].to_numpy(), unmoved["x"].to_numpy())  # it moved
    problems = compare_with_stored(tmp_path / "out")
    assert not problems, "\n".join(problems)


_SIMD_REPORT = """
import sys
sys.path.insert(0, sys.argv[1])
from test_reference_run import numpy_dispatch
print(" ".join(numpy_dispatch()) or "-")
"""


def numpy_dispatch() -> list[str]:
    """numpy's dispatched SIMD targets that this process uses (beyond its baseline)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def _restricted_environment(cache: Path) -> dict[str, str]:
    """This process's environment on other SIMD paths, BLAS kernels and libm variants.

    numpy's dispatched targets all off (``NPY_DISABLE_CPU_FEATURES``: only its baseline, as on
    the oldest CPU it supports), and on x86-64 OpenBLAS's kernels of a pre-AVX core
    (``OPENBLAS_CORETYPE``) and glibc's libm without its AVX2/FMA variants
    (``GLIBC_TUNABLES``); ``cache`` a new cache, so that the offline ingredients are computed
    again on these paths (the compiled casadi functions are copied: built without ``-march``,
    they are the same code on every x86-64).
    """
    env = dict(os.environ)
    enabled = numpy_dispatch()
    if enabled:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(enabled)
    if platform.machine().lower() in ("x86_64", "amd64"):
        env["OPENBLAS_CORETYPE"] = "Nehalem"
        if sys.platform.startswith("linux"):
            env["GLIBC_TUNABLES"] = "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F"
    session = os.environ.get("PLATOON_COSIM_CACHE")
    if session and (Path(session) / "casadi").is_dir():
        shutil.copytree(Path(session) / "casadi", cache / "casadi")
    env["PLATOON_COSIM_CACHE"] = str(cache)
    return env


def test_other_simd_paths_blas_and_libm_still_match(tmp_path: Path) -> None:
    env = _restricted_environment(tmp_path / "cache")
    here = str(Path(__file__).resolve().parent)
    probe = subprocess.run([sys.executable, "-c", _SIMD_REPORT, here], env=env,
                           capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    assert probe.stdout.split() == ["-"], probe.stdout  # numpy runs on its baseline alone
    run(tmp_path / "out", env=env)
    problems = compare_with_stored(tmp_path / "out")
    assert not problems, "\n".join(problems)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    with tempfile.TemporaryDirectory() as tmp:
        run(Path(tmp) / "out")
        STORED.mkdir(parents=True, exist_ok=True)
        for name in ("timeseries.parquet", "events.csv"):
            shutil.copy(Path(tmp) / "out" / name, STORED / name)
    print(f"stored {STORED}")
