"""The figures and tables of the Section V.B notebooks (platoon_cosim.paper_figures)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import nbformat
import numpy as np
import pandas as pd
import pytest

from controllers.vehicle import VehicleParams
from platoon_cosim import metrics, study
from platoon_cosim import paper_figures as pf

ROOT = Path(__file__).resolve().parent.parent
UNIT = re.compile(r"\[[^\]]+\]")
NOTEBOOKS = ["03_following_curved", "04_cut_in", "05_cut_out", "07_traffic_impact"]


def _series(phases: list[tuple[float, str]], t_end: float = 30.0, a_x: float = 0.0) -> pd.DataFrame:
    """Two trucks at 20 m/s (V3 accelerating at ``a_x`` [m/s^2]), the phases from their starts."""
    t = np.round(np.arange(0.0, t_end, 0.05), 10)
    rows = []
    for vid, acc in (("V1", 0.0), ("V3", a_x)):
        phase = [next(p for s, p in reversed(phases) if s <= ti) for ti in t]
        v = 20.0 + acc * t
        rows.append(pd.DataFrame({
            "t": t, "vehicle": vid, "phase": phase, "predecessor": "V0", "lane_target": 0,
            "x": 100.0 + 20.0 * t + 0.5 * acc * t**2, "y": -3.75, "psi": 0.0, "v_x": v,
            "v_y": 0.0, "gamma": 0.0, "e_x": 0.1, "e_y": 0.0, "kappa": 0.0,
            "delta_f": 0.0, "manoeuvring": False,
        }))  # fmt: skip
    return pd.concat(rows, ignore_index=True)


def _events(rows: list[tuple[float, str, str]]) -> pd.DataFrame:
    return pd.DataFrame(
        [(t, "V2", a, b, "r") for t, a, b in rows],
        columns=["t", "vehicle", "from_phase", "to_phase", "reason"],
    )


CUT_IN = [(0.0, "vehicle-following"), (10.0, "gap-generation"), (18.0, "lane-changing"),
          (24.0, "vehicle-following")]  # fmt: skip


def _check_axes(fig, shaded: bool) -> None:
    axes = fig.get_axes()
    assert axes
    for ax in axes:
        assert UNIT.search(ax.get_xlabel()), ax.get_xlabel()
        assert UNIT.search(ax.get_ylabel()), ax.get_ylabel()
        assert ax.get_legend() is not None, ax.get_ylabel()
        if shaded:  # axvspan: one patch per gap-generation / lane-changing span
            assert len(ax.patches) >= 2, ax.get_ylabel()


def test_manoeuvre_figure_labels_legends_and_shaded_phases():
    ts = _series(CUT_IN)
    leader = pd.DataFrame({"t": [0.0, 30.0], "v_x": [20.0, 20.0]})
    fig = pf.manoeuvre_figure(ts, leader, "test")
    _check_axes(fig, shaded=True)
    spans = [(a, b, p) for a, b, p in pf.phase_spans(ts) if p != "vehicle-following"]
    assert [p for *_, p in spans] == ["gap-generation", "lane-changing"]
    assert spans[0][0] == pytest.approx(10.0) and spans[1][0] == pytest.approx(18.0)
    ax = fig.get_axes()[0]
    x0 = [p.get_x() for p in ax.patches]
    assert sorted(x0) == pytest.approx([10.0, 18.0])
    labels = fig.get_axes()[3].get_legend_handles_labels()[1]
    assert "V0 (leader, SUMO)" in labels  # the leader's speed in (d)


def test_following_figure_labels_and_legends():
    fig = pf.following_figure(_series([(0.0, "vehicle-following")]), None, "test")
    _check_axes(fig, shaded=False)
    assert len(fig.get_axes()) == 6


def test_phase_spans_of_an_empty_series():
    assert pf.phase_spans(_series(CUT_IN).iloc[0:0]) == []


def test_phase_times_paper_and_measured():
    ev = _events([(3.0, "vehicle-following", "vehicle-following"),  # no switch
                  (40.0, "vehicle-following", "gap-generation"),
                  (49.5, "gap-generation", "lane-changing"),
                  (56.0, "lane-changing", "vehicle-following")])  # fmt: skip
    pt = pf.phase_times(pf.PAPER_CASES["cut_in_constant_speed"], ev)
    assert pt["paper t [s]"].tolist() == [120.0, 130.0, 140.0]  # Fig. 10's text
    assert pt["paper, after the request [s]"].tolist() == [0.0, 10.0, 20.0]
    assert pt["measured t [s]"].tolist() == [40.0, 49.5, 56.0]
    assert pt["measured, after the request [s]"].tolist() == [0.0, 9.5, 16.0]


def test_phase_times_of_an_unfinished_manoeuvre():
    ev = _events([(40.0, "vehicle-following", "lane-changing")])
    pt = pf.phase_times(pf.PAPER_CASES["cut_out_varying_speed"], ev)
    assert pt["paper t [s]"].tolist() == [120.0, 120.0, 135.0]  # Fig. 13's text
    assert pt["measured t [s]"].iloc[1] == 40.0
    assert math.isnan(pt["measured t [s]"].iloc[2])


def test_paper_cases_quote_the_text():
    assert {c.figure for c in pf.PAPER_CASES.values()} == {
        "Fig. 9", "Fig. 10", "Fig. 11", "Fig. 12", "Fig. 13"}  # fmt: skip
    c = pf.PAPER_CASES["cut_in_varying_speed"]
    assert (c.request_s, c.lane_change_s, c.formed_s) == (150.0, 175.0, 190.0)
    assert pf.PAPER_CASES["cut_out_constant_speed"].formed_s == 130.0


def test_envelope_table_flags_what_is_beyond_iso_15622():
    ts = _series([(0.0, "vehicle-following")], a_x=3.0)  # V3 at 3 m/s^2 > 2 m/s^2
    env = metrics.envelope(ts, None, VehicleParams.default_truck())
    table = pf.envelope_table(env).set_index("quantity")
    row = table.loc["longitudinal acceleration, peak"]
    assert row["measured"] == pytest.approx(3.0, abs=1e-6)
    assert row["limit"] == 2.0 and row["source"] == "ISO 15622"
    assert not row["within"]
    assert table.loc["longitudinal jerk, 1 s mean", "within"]
    assert table.loc["deceleration, 2 s mean", "limit"] == 3.5
    lc = table.loc["lane change duration"]
    assert math.isnan(lc["measured"]) and lc["within"]  # no lane change
    assert table.loc["lane change: lateral jerk, 0.5 s mean", "limit"] == 5.0  # UN R79


def test_truck_table_paper_vs_default():
    table = pf.truck_table()
    paper, ours = table["paper (Tables II/III)"], table["default truck"]
    assert paper["m: mass"] == 1800.0 and ours["m: mass"] == 18000.0  # Table II / DESIGN §6
    assert paper["I_z: yaw moment of inertia"] == ours["I_z: yaw moment of inertia"] == 130421.8
    acc = "F_x_max / m: largest drive acceleration"
    assert paper[acc] == pytest.approx(105600.0 / 1800.0) and ours[acc] == pytest.approx(2.5)
    mu = "(D_f + D_r) / (m g): tyre peaks as friction"
    assert paper[mu] == pytest.approx(8.16, abs=0.01) and ours[mu] == pytest.approx(0.816, abs=1e-3)
    env = "physical envelope imposed (DESIGN.md §8)"
    assert (paper[env], ours[env]) == (0.0, 1.0)
    assert (table["unit"] != "").all()


def test_notebook_seconds():
    assert pf.notebook_seconds({}) is None
    assert pf.notebook_seconds({pf.NOTEBOOK_SECONDS_ENV: " "}) is None
    assert pf.notebook_seconds({pf.NOTEBOOK_SECONDS_ENV: "25"}) == 25.0
    for bad in ("abc", "-1", "0", "nan"):
        with pytest.raises(ValueError, match=pf.NOTEBOOK_SECONDS_ENV):
            pf.notebook_seconds({pf.NOTEBOOK_SECONDS_ENV: bad})


def _demand_sweep() -> study.Study:
    return study.load_study(ROOT / "sumo_scenarios" / "studies" / "demand_sweep.toml")


def test_short_study():
    full = _demand_sweep()
    small = pf.short_study(full, 25.0, seeds=1, keep={"spacing.policy": "constant-spacing"})
    assert small.seeds == (full.seeds[0],) and small.end == 25.0
    assert [v["sumo.demand_scale"] for v in small.variants] == [0.5, 1.0]
    assert all(v["manoeuvre[0].trigger"] == {"time": pf.SHORT_TRIGGER_S} for v in small.variants)
    assert len(small.runs()) == 4  # two platoon runs, two baselines
    with pytest.raises(ValueError, match="no variant"):
        pf.short_study(full, 25.0, keep={"spacing.policy": "none such"})


def _fake_run(runs: Path, rid: str, mode: str, variant: dict, metrics_: dict) -> None:
    d = runs / rid
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"mode": mode, "seed": 1, "variant": variant}))
    (d / "result.json").write_text(json.dumps({"status": "ok", "error": "", "metrics": metrics_}))


def test_traffic_tables(tmp_path):
    runs = tmp_path / "runs"
    fig = {"background_throughput_veh_per_h": 3000.0, "collisions_total": 0.0,
           "background_co2_g_per_km": 200.0}  # fmt: skip
    _fake_run(runs, "a", "baseline", {"sumo.demand_scale": 1.0},
              fig | {"background_speed_seen_mps": 30.0})  # fmt: skip
    _fake_run(runs, "b", "platoon", {"sumo.demand_scale": 1.0},
              fig | {"background_speed_seen_mps": 27.0, "background_co2_g_per_km": 210.0,
                     "min_gap_m": 6.5, "platoon_drag_saved_share": 0.12})  # fmt: skip
    table = pf.traffic_table(tmp_path)
    assert table["mode"].tolist() == ["baseline", "platoon"]
    pl = table[table["mode"] == "platoon"].iloc[0]
    assert pl["background speed vs baseline [-]"] == pytest.approx(-0.1)
    assert pl["background CO2 vs baseline [-]"] == pytest.approx(0.05)
    assert pl["smallest gap ahead of a truck [m]"] == 6.5
    pvm = pf.traffic_paper_vs_measured(table).set_index("quantity")
    assert pvm.loc["background mean speed vs baseline", "measured"] == "-0.1"
    assert pvm.loc["background mean speed vs baseline", "paper"] == "not studied"
    assert pvm.loc["smallest gap ahead of a truck", "measured"] == 6.5
    assert pvm.loc["platoon air-drag energy saved by drafting", "measured"] == "0.12"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebooks_are_thin_and_clean(name):
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    assert nb.cells[0].cell_type == "markdown" and "claim" in nb.cells[0].source.lower()
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code)  # no outputs
    assert "paper_vs_measured" in code[-1].source  # ends with paper vs measured
    assert "Paper vs measured" in nb.cells[-2].source
    for c in code:  # no algorithm: no loops over data, no numpy
        assert "import numpy" not in c.source and "np." not in c.source


def test_cut_in_on_sumo_short():
    """A real, short SUMO run of Fig. 10's scenario: its figure and its tables."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        run = pf.run_case("cut_in_constant_speed", Path(tmp), seconds=25.0)
        assert run.trigger_s == pf.SHORT_TRIGGER_S and run.end == pytest.approx(25.0, abs=0.1)
        _check_axes(pf.manoeuvre_figure(run.timeseries, run.leader, "t"), shaded=True)
        pt = pf.phase_times(run.case, run.events)
        got = pt["measured t [s]"].tolist()
        assert got[0] == pytest.approx(pf.SHORT_TRIGGER_S)
        assert got[0] < got[1] < got[2] < 25.0
        table = pf.paper_vs_measured([run]).set_index("quantity")
        assert table.loc["collisions in the platoon", "measured"] == 0
        assert table.loc["manoeuvre completed", "measured"] == "yes"
        assert table.loc["within ISO 15622 / UN R79", "measured"] == "yes"
        assert 3.0 < table.loc["gap generation (request -> lane change)", "measured"] < 20.0
        env = pf.envelope_table(run.summary["envelope"])
        assert env["within"].all()
        assert (env["measured"].dropna() < 6.0).all()  # nothing absurd (no 10 g braking)
