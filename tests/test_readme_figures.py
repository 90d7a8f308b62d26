"""Figures the README quotes of runs that no other test holds, each held here in its unit.

The six-truck formation (README, "Trucks inside the physical envelope", the list of
``tests/test_variants.py``'s own scenarios): six trucks under constant time headway taken over
20 m apart at 25 m/s, the variant ``six-members`` of ``tests/test_variants.py`` written by
``tests/variants.py``. ``test_variants`` checks it against the envelope and string stability's
1.1; the README quotes its figures, which are checked here against the README's text as it
stands (the figures are read from its sentence).

The envelope soak (README, "Batch studies"): too long for the tests, its output is committed
(``benchmarks/results/envelope_soak.json``, written by ``benchmarks/envelope_soak.py``) and the
README's table is checked against it.
"""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_cosim import run_cli
from test_variants import VARIANTS
from variants import build_networks, make_scenario

from platoon_cosim.scenario import load_scenario
from platoon_cosim.study import load_study

ROOT = Path(__file__).resolve().parent.parent

#: The README's sentence on the six trucks; its figures are the groups.
SIX_TRUCKS = re.compile(
    r"six trucks under constant time headway taken over 20 m apart at 25 m/s[^:]*:\s+"
    r"they form one gap at a time in about (\d+) s at \|a_x\| <= ([\d.]+) m/s² and ([\d.]+) "
    r"m/s³, and every\s+string-stability ratio is at most ([\d.]+) \(\|a_x\|\) and ([\d.]+) "
    r"\(\|e_x\|\)"
)


@pytest.fixture(scope="module")
def six_members(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """``(folder, out, summary)`` of the six-members variant, run once."""
    spec = dict(VARIANTS["six-members"])
    # what the README says of it
    assert spec == dict(road="straight", speed=25.0, manoeuvre=None,
                        policy="constant-time-headway", n_members=6, depart_spacing=20.0,
                        end=100.0)  # fmt: skip
    root = tmp_path_factory.mktemp("six")
    network = build_networks(root / "networks")[spec.pop("road")]
    variant = make_scenario(root / "six-members", network, **spec)
    out = root / "out"
    return variant.folder, out, run_cli(variant.folder, out, variant.end)


def test_the_readmes_six_truck_figures(six_members: tuple[Path, Path, dict]) -> None:
    """README: "they form one gap at a time in about 70 s at |a_x| <= 0.42 m/s² and 0.41 m/s³,
    and every string-stability ratio is at most 0.97 (|a_x|) and 0.97 (|e_x|)".

    Measured: every member within e_x^s (0.5 m) from 73.3 s on, each forming in 11.5 s after
    the one behind it (V6 2.9-14.3 s, ..., V1 62.1-73.3 s); |a_x| at most 0.423 m/s², the 1 s
    jerk 0.413 m/s³, the ratios 0.974 and 0.968. Held: the formation time within 10 s [s],
    |a_x| and the jerk within 0.05 [m/s², m/s³], each ratio at most the README's + 0.02.
    """
    folder, out, summary = six_members
    readme = (ROOT / "README.md").read_text()
    quoted = SIX_TRUCKS.search(readme)
    assert quoted, "the README's sentence on the six trucks changed: change it here too"
    formed_s, a_x, jerk, accel_ratio, spacing_ratio = (float(g) for g in quoted.groups())
    assert summary["collisions_platoon"] == 0
    env = summary["envelope"]
    overall = env["overall"]
    peak = max(-overall["a_x_min_mps2"], overall["a_x_max_mps2"])
    assert peak == pytest.approx(a_x, abs=0.05)  # [m/s^2]
    assert overall["jerk_1s_max_mps3"] == pytest.approx(jerk, abs=0.05)  # [m/s^3]
    strings = env["string_stability"]
    assert strings["max_accel_ratio"] <= accel_ratio + 0.02
    assert strings["max_spacing_error_ratio"] <= spacing_ratio + 0.02
    # one gap at a time, from the back: each member leaves its 15 m of spacing error after the
    # one behind it is within e_x^s, and the platoon is formed when the first member is
    e_x_s = load_scenario(folder).controller.outer_loop.e_x_s
    ts = pd.read_parquet(out / "timeseries.parquet")
    spans = {}
    for vid, g in ts.groupby("vehicle"):
        t, e = g["t"].to_numpy(), g["e_x"].abs().to_numpy()
        assert e[0] == pytest.approx(15.0, abs=0.1), vid  # taken over 15 m too close [m]
        spans[vid] = (t[np.argmax(e < e[0] - 0.5)], t[np.flatnonzero(e > e_x_s)[-1]])
    order = [spans[f"V{i}"] for i in range(6, 0, -1)]  # V6 first
    for (_, done), (start, _) in itertools.pairwise(order):
        assert start >= done - 0.5, spans  # within one outer step
    formed = max(end for _, end in spans.values())
    assert formed == pytest.approx(formed_s, abs=10.0), spans  # [s]


# -- the envelope soak ---------------------------------------------------------------------------
#: ``benchmarks/envelope_soak.py``'s committed output: the figures of the README's table.
SOAK = ROOT / "benchmarks" / "results" / "envelope_soak.json"
SOAK_ROWS = [
    "runs",
    "collisions involving a platoon truck",
    "faults, aborts, emergency brakings, solver fallbacks",
    "a_x",
    "jerk (1 s), lateral excess in lane changes (0.5 s)",
    "envelope figures beyond their limits",
    "manoeuvres not finished at 90 s",
    "smallest gap, smallest time to collision (runs without a collision)",
]


def soak_table(text: str) -> dict[str, str]:
    """The README's table of the envelope soak: row label -> cell."""
    section = text[text.index("**The envelope soak**") :]
    section = section[: section.index("\n\n", section.index("|---|---|"))]
    rows = {}
    for line in section.splitlines():
        if line.startswith("| ") and not line.startswith("| |"):
            label, cell = line[2:].removesuffix(" |").split(" | ", 1)
            rows[label] = cell
    return rows


def _match(pattern: str, cell: str) -> re.Match[str]:
    m = re.search(pattern, cell)
    assert m, f"{pattern!r} not in the README's cell {cell!r}"
    return m


def test_the_readmes_envelope_soak_table() -> None:
    """README, "Batch studies": the envelope soak's table is the committed output of
    ``benchmarks/envelope_soak.py`` (too long to run in the tests: 7.3 minutes for its first 50
    variants on two workers here, about 30 for all 200), figure for figure as the table prints
    it, and that output is of the study file as it stands (its first ``runs`` variants)."""
    soak = json.loads(SOAK.read_text())
    study = load_study(ROOT / soak["study"])
    n = soak["runs"]
    assert soak["variants"] == [dict(v) for v in study.variants[:n]]
    assert soak["end_s"] == study.end and soak["seeds"] == list(study.seeds)
    assert not study.baseline and len(study.seeds) == 1  # one run per variant
    readme = (ROOT / "README.md").read_text()
    assert f"`benchmarks/envelope_soak.py --n {n}`" in readme
    assert f"as run at {soak['commit'][:7]}" in readme
    rows = soak_table(readme)
    assert list(rows) == SOAK_ROWS
    f1, f2 = "{:.1f}".format, "{:.2f}".format
    cell = rows["runs"]
    assert cell == f"{n} (the first {n} of the {len(study.variants)}), {soak['failed']} failed"

    # no collision since 361d322 (a truck held at its cap counts for (20) only up to 2 m behind
    # its slot); the two of 8165981 named as history
    cell = rows["collisions involving a platoon truck"]
    m = _match(r"^(\d+) \(at 8165981: 2, in 2 runs", cell)
    assert int(m[1]) == soak["collisions_platoon"] == len(soak["collision_runs"]) == 0

    cell = rows["faults, aborts, emergency brakings, solver fallbacks"]
    counts = [soak[k] for k in ("faults", "aborts", "emergency_brakings", "fallbacks")]
    assert cell.startswith(", ".join(str(c) for c in counts) + " (the abort: ")
    assert soak["manoeuvres_aborted"] == soak["aborts"]
    cell = rows["a_x"]
    m = _match(r"^(-[\d.]+) to \+([\d.]+) m/s² per step, the 2 s mean at least (-[\d.]+) m/s²",
               cell)  # fmt: skip
    assert [m[1], m[2], m[3]] == [f2(soak["a_x_min_mps2"]), f2(soak["a_x_max_mps2"]),
                                  f2(soak["a_x_2s_min_mps2"])]  # fmt: skip
    assert soak["a_x_2s_min_mps2"] >= -3.5 and soak["a_x_max_mps2"] <= 2.0  # ISO 15622
    cell = rows["jerk (1 s), lateral excess in lane changes (0.5 s)"]
    m = _match(r"^at most ([\d.]+) m/s³, ([\d.]+) m/s²", cell)
    assert [m[1], m[2]] == [f2(soak["jerk_1s_max_mps3"]),
                            f2(soak["lane_change_lateral_excess_05s_max_mps2"])]  # fmt: skip

    cell = rows["envelope figures beyond their limits"]
    exceeded = soak["exceeded_runs"]
    assert set(exceeded) == {"string_stability_accel", "string_stability_spacing_error",
                             "lane_change_unfinished"}  # fmt: skip
    m = _match(r"string stability \((\d+) runs for \\\|a_x\\\|, (\d+) for \\\|e_x\\\|", cell)
    assert [int(m[1]), int(m[2])] == [exceeded["string_stability_accel"],
                                      exceeded["string_stability_spacing_error"]]  # fmt: skip
    m = _match(r"(\d+) lane changes? still under way at the end", cell)
    assert int(m[1]) == soak["lane_changes_unfinished"] == exceeded["lane_change_unfinished"]

    cell = rows["manoeuvres not finished at 90 s"]
    m = _match(r"^(\d+), requested at ([\d.]+) s or later: (\d+) in gap-generation .*, (\d+) "
               r"lane-changing at the end; (\d+) aborted$", cell)  # fmt: skip
    assert int(m[1]) == soak["manoeuvres_unfinished"]
    assert m[2] == f1(soak["manoeuvres_unfinished_requested_after_s"])
    assert soak["manoeuvres_unfinished_phase_at_end"] == {"gap-generation": int(m[3]),
                                                         "lane-changing": int(m[4])}  # fmt: skip
    assert int(m[5]) == soak["manoeuvres_aborted"]

    cell = rows["smallest gap, smallest time to collision (runs without a collision)"]
    m = _match(r"^([\d.]+) m and ([\d.]+) s, both in one run: (V\d+) ([\d.]+) s into a run whose "
               r"leader, set to ([\d.]+) m/s,", cell)  # fmt: skip
    gap = soak["min_gap_run"]
    assert [m[1], m[2]] == [f1(soak["min_gap_m"]), f1(soak["min_ttc_s"])]
    assert gap["run_id"] == soak["min_ttc_run"]["run_id"]
    assert [m[3], m[4], m[5]] == [gap["vehicle"], f2(gap["t_s"]),
                                  f1(gap["variant"]["leader.speed_profile.v"][0])]  # fmt: skip


def test_the_soak_has_no_platoon_collision() -> None:
    """The committed soak's runs are free of platoon collisions."""
    assert json.loads(SOAK.read_text())["collisions_platoon"] == 0


def test_the_readmes_corridor_figures() -> None:
    """README, "The corridor": its whole 10 minutes as ``benchmarks/corridor_run.py`` measured
    them (``benchmarks/results/corridor.json``, committed): the figures quoted, and the safety."""
    got = json.loads((ROOT / "benchmarks" / "results" / "corridor.json").read_text())
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("* **The whole 10 minutes, seed 42**") :]
    section = section[: section.index("* **Not met**")]
    f = got["formation"]
    quoted = {
        "capable trucks": f["capable_trucks"], "platoons formed": f["platoons_formed"],
        "at once at the peak": f["platoons_at_once_max"], "rear joins": f["joins"],
        "cut-in joins": f["joins_cut_in"], "completed": f["joins_completed"],
        "exits": got["exits"],
    }  # fmt: skip
    for words, value in quoted.items():
        assert re.search(rf"\b{value} [^;,]*{words}", section), (words, value, section)
    assert f"median {f['join_time_s']['p50']:.0f} s" in section
    assert f"{round(100 * f['share_km_in_platoon'])} %" in section
    assert f"min gap {got['min_gap_m']:.1f} m" in section
    assert got["seed"] == 42 and got["sim_time_s"] == pytest.approx(600.0, abs=0.1)
    assert got["collisions_platoon"] == 0 and got["emergency_braking"] == 0
    assert got["a_x_abs_max_mps2"] <= 3.5 and got["jerk_1s_max_mps3"] <= 2.5
