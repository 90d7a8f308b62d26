"""Batch studies (``platoon_cosim.study``, ``platoon-cosim batch``) on real Dask clusters.

The study file's checks; the runs it derives and their ids; the variant applied to a scenario
copy; then tiny studies of 8 s runs on a local cluster of two worker processes (complete, rerun
does nothing, a deleted run is recomputed alone, a bad variant fails alone, an interrupted
study keeps its finished runs, baselines and relative changes), and on a real ``dask
scheduler`` with two ``dask worker`` processes over TCP on 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from platoon_cosim.cli import SCENARIOS_DIR, main
from platoon_cosim.errors import ScenarioError
from platoon_cosim.study import apply_variant, load_study, run_id, run_study

TINY = """[study]
base = "cut_in_constant_speed"
seeds = [1]
end = 6.0

[grid]
"spacing.d0" = [20.0, 24.0]
"sumo.demand_scale" = [0.5]
"""


def write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "key", "match"),
    [
        ('[study]\nbase = "cut_in_constant_speed"\ncolour = 1\n', "study.colour", "unknown key"),
        ('[study]\nbase = "nowhere"\n', "study.base", "no scenario 'nowhere'"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n', "grid", "empty"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n"spacing.gap" = [1.0]\n',
         "grid.spacing.gap", "platoon.toml's \\[spacing\\] has no key 'gap'"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n"weather.rain" = [1.0]\n',
         "grid.weather.rain", "platoon.toml has no table 'weather'"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n"sumo.demand_scale" = [-1.0]\n',
         "grid.sumo.demand_scale", "expected every background flow's rate"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n"spacing.d0" = []\n',
         "grid.spacing.d0", "non-empty list"),
        ('[study]\nbase = "cut_in_constant_speed"\nseeds = []\n', "study.seeds", "list of seeds"),
        ('[study]\nbase = "cut_in_constant_speed"\n[[variant]]\n"manoeuvre[0].when" = 1\n',
         "variant[0].manoeuvre[0].when", "manoeuvre\\[i\\]"),
        ("[grid]\n", "study", "missing"),
        ('[study]\nbase = "cut_in_constant_speed"\n[grid]\n"sumo.action_step_length" = [0.07]\n',
         "grid.sumo.action_step_length", "whole multiple of the step length 0.05 s"),
        ('[study]\nbase = "cut_in_constant_speed"\n[[variant]]\n"sumo.action_step_length" = 0\n',
         "variant[0].sumo.action_step_length", "positive whole multiple"),
    ],
)  # fmt: skip
def test_a_bad_study_file_names_the_file_and_the_key(tmp_path, capsys, text, key, match):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as e:
        load_study(path)
    assert e.value.path == path and e.value.key == key, e.value
    import re

    assert re.search(match, e.value.message), e.value.message
    out = tmp_path / "out"
    assert main(["batch", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"platoon-cosim: error: {path}: {key}: ") and "Traceback" not in err
    assert not out.exists()  # nothing written


def test_runs_and_their_ids_are_derived_deterministically(tmp_path):
    path = write(tmp_path, TINY + '\n[[variant]]\n"spacing.policy" = "constant-time-headway"\n')
    study = load_study(path)
    assert study.variants == (
        {"spacing.d0": 20.0, "sumo.demand_scale": 0.5},
        {"spacing.d0": 24.0, "sumo.demand_scale": 0.5},
        {"spacing.policy": "constant-time-headway"},
    )
    runs = study.runs()
    platoon = [r for r in runs if r.mode == "platoon"]
    baseline = [r for r in runs if r.mode == "baseline"]
    # one baseline per SUMO-side variant and seed: the two d0 share theirs
    assert len(platoon) == 3 and len(baseline) == 2
    assert {r.run_id for r in runs} == {r.run_id for r in load_study(path).runs()}  # stable
    r = platoon[0]
    assert r.run_id == run_id(study.digest, r.variant, 1, "platoon", 6.0)
    assert run_id(study.digest, r.variant, 2, "platoon", 6.0) != r.run_id
    assert run_id("other base", r.variant, 1, "platoon", 6.0) != r.run_id


def test_a_variant_is_applied_to_a_copy_of_the_scenario(tmp_path):
    folder = tmp_path / "s"
    shutil.copytree(SCENARIOS_DIR / "cut_in_constant_speed", folder)
    routes = folder / "routes.rou.xml"
    before = {f.attrib["id"]: float(f.attrib["vehsPerHour"])
              for f in ET.parse(routes).getroot().iter("flow")}  # fmt: skip
    apply_variant(folder, {"spacing.d0": 24.0, "manoeuvre[0].trigger": {"time": 12.0},
                           "leader.speed_profile.v": [22.0], "sumo.demand_scale": 0.5,
                           "sumo.sigma": 0.2})  # fmt: skip
    toml = tomllib.loads((folder / "platoon.toml").read_text())
    assert toml["spacing"]["d0"] == 24.0 and toml["manoeuvre"][0]["trigger"] == {"time": 12.0}
    assert toml["leader"]["speed_profile"]["v"] == [22.0]
    root = ET.parse(routes).getroot()
    after = {f.attrib["id"]: float(f.attrib["vehsPerHour"]) for f in root.iter("flow")}
    assert after == pytest.approx({k: 0.5 * v for k, v in before.items()}, rel=1e-5)
    sigma = {t.attrib["id"]: t.attrib.get("sigma") for t in root.iter("vType")}
    assert sigma["car"] == sigma["truck"] == "0.2"  # the background drivers
    assert sigma["platoon_truck"] == sigma["leader_truck"] == "0.0"  # not the platoon's


def test_truck_share_keeps_each_lanes_demand(tmp_path):
    folder = tmp_path / "s"
    shutil.copytree(SCENARIOS_DIR / "cut_in_constant_speed", folder)
    apply_variant(folder, {"sumo.truck_share": 0.4})
    flows = list(ET.parse(folder / "routes.rou.xml").getroot().iter("flow"))
    lane0 = {f.attrib["type"]: float(f.attrib["vehsPerHour"]) for f in flows
             if f.attrib["departLane"] == "0"}  # fmt: skip
    assert sum(lane0.values()) == pytest.approx(1200.0, rel=1e-3)
    assert lane0["truck"] == pytest.approx(0.4 * 1200.0, rel=1e-3)


def table(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "results.parquet")


def test_a_tiny_study_on_two_local_workers(tmp_path):
    """Complete; a rerun does nothing; a deleted run is recomputed, and only it; a variant with
    a bad value fails alone with its message; the baselines give the relative changes."""
    path = write(tmp_path, TINY + '\n[[variant]]\n"spacing.d0" = -1.0\n')
    out = tmp_path / "out"
    counts = run_study(load_study(path), out, workers=2, progress=False)
    runs = load_study(path).runs()
    # 3 platoon runs (the bad one fails) and 2 baselines (the bad variant's SUMO side is the base's)
    assert counts == {"done": 4, "failed": 1, "skipped": 0}
    t = table(out)
    assert len(t) == len(runs) == 5 and set(t["run_id"]) == {r.run_id for r in runs}
    bad = t[t["status"] == "failed"]
    assert len(bad) == 1 and bad["param.spacing.d0"].iloc[0] == -1.0
    assert "spacing.d0: expected a positive number" in bad["error"].iloc[0]
    ok = t[(t["status"] == "ok") & (t["mode"] == "platoon")]
    assert len(ok) == 2 and (ok["collisions_platoon"] == 0).all()
    assert ok["rel_background_speed_seen_mps"].notna().all()
    base = t[(t["mode"] == "baseline") & (t["param.sumo.demand_scale"] == 0.5)].iloc[0]
    for _, r in ok.iterrows():
        want = r["background_speed_seen_mps"] / base["background_speed_seen_mps"] - 1.0
        assert r["rel_background_speed_seen_mps"] == pytest.approx(want)
    for r in runs:  # each run's folder: its configuration, result and outputs
        folder = out / "runs" / r.run_id
        assert json.loads((folder / "config.json").read_text())["run_id"] == r.run_id
        if r.variant.get("spacing.d0") != -1.0:
            assert (folder / "summary.json").exists() and (folder / "tripinfo.xml").exists()
    stamp = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/result.json")}
    assert run_study(load_study(path), out, workers=2, progress=False) == {
        "done": 0, "failed": 0, "skipped": 5}  # fmt: skip
    gone = ok["run_id"].iloc[0]
    shutil.rmtree(out / "runs" / gone)
    assert run_study(load_study(path), out, workers=2, progress=False)["done"] == 1
    for p, ns in stamp.items():
        assert (p.stat().st_mtime_ns == ns) == (p.parent.name != gone), p
    assert len(table(out)) == 5
    # the report: mean and 95 % interval per variant and mode, a figure per swept parameter,
    # rebuilt from the runs on disk by `platoon-cosim report`
    for f in ("results.parquet", "summary.csv", "spacing_d0.png"):
        (out / f).unlink()
    assert main(["report", str(out)]) == 0
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == 5  # 3 platoon variants, 2 baselines; one seed each
    row = summary[(summary["mode"] == "platoon") & (summary["param.spacing.d0"] == 20.0)].iloc[0]
    assert row["n_runs"] == 1 and row["n_failed"] == 0
    assert row["background_speed_seen_mps_mean"] == pytest.approx(
        t[(t["mode"] == "platoon") & (t["param.spacing.d0"] == 20.0)]["background_speed_seen_mps"]
        .iloc[0])  # fmt: skip
    assert (out / "spacing_d0.png").stat().st_size > 0
    # --retry-failed runs the failed one again (it fails again, with the same message)
    again = run_study(load_study(path), out, workers=2, retry_failed=True, progress=False)
    assert again == {"done": 0, "failed": 1, "skipped": 4}


def test_an_interrupted_study_keeps_its_finished_runs(tmp_path):
    """Ctrl-C in the middle: exit 130, every run on disk complete, none half-written; a rerun
    does the rest."""
    path = write(tmp_path, TINY.replace("seeds = [1]", "seeds = [1, 2, 3]"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "platoon_cosim.cli", "batch", str(path), "--out", str(out),
           "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list((out / "runs").glob("*/result.json"))) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted; the " in err and "Traceback" not in err
    kept = list((out / "runs").glob("*/result.json"))
    assert 2 <= len(kept) < 9
    assert not list((out / "runs").glob(".*.partial-*"))
    for p in kept:
        assert json.loads(p.read_text())["status"] == "ok"
    counts = run_study(load_study(path), out, workers=2, progress=False)
    assert counts["skipped"] == len(kept) and counts["done"] == 9 - len(kept)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_scheduler_path_with_separate_scheduler_and_worker_processes(tmp_path):
    """``--scheduler tcp://127.0.0.1:PORT``: a ``dask scheduler`` and two ``dask worker``
    processes of their own, over TCP; the scenario travels with the tasks (the workers run in
    another folder) and the results come back to the client, which writes them."""
    dask = Path(sys.executable).parent / "dask"
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    elsewhere = tmp_path / "workers"
    elsewhere.mkdir()
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], cwd=elsewhere, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]  # fmt: skip
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(dask), "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard"], cwd=elsewhere, env=env, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL))  # fmt: skip
        from dask.distributed import Client

        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout="5s") as c:
                    if len(c.scheduler_info()["workers"]) == 2:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "the scheduler and its workers did not come up"
            time.sleep(0.5)
        path = write(tmp_path, TINY)
        out = tmp_path / "out"
        counts = run_study(load_study(path), out, scheduler=address, progress=False)
        assert counts == {"done": 3, "failed": 0, "skipped": 0}
        t = table(out)
        assert len(t) == 3 and (t["status"] == "ok").all()
        assert not list(elsewhere.rglob("summary.json"))  # written by the client, not there
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_run_beyond_its_time_limit_fails_alone(tmp_path):
    """A limit that no run keeps on any machine, whatever its speed: 1 ms, less than the run's
    interpreter takes to start (0.15 s for ``python -c pass`` here, 0.9 s with the study's
    imports), before 6 s of SUMO and controllers."""
    path = write(
        tmp_path, TINY.replace("end = 6.0", "end = 6.0\ntime_limit = 0.001\nbaseline = false")
    )
    out = tmp_path / "out"
    assert run_study(load_study(path), out, workers=2, progress=False) == {
        "done": 0, "failed": 2, "skipped": 0}  # fmt: skip
    t = table(out)
    assert (t["status"] == "failed").all() and (t["error"] == "time limit 0.001 s exceeded").all()
    assert set(t["mode"]) == {"platoon"}  # baseline = false


def test_the_summary_interval_is_students_t_over_the_seeds():
    import numpy as np
    from scipy import stats

    from platoon_cosim.study import summarise

    t = pd.DataFrame({"run_id": list("abcd"), "mode": "platoon", "seed": [1, 2, 3, 4],
                      "param.x": 1.0, "status": ["ok", "ok", "ok", "failed"],
                      "error": "", "m": [1.0, 2.0, 4.0, np.nan]})  # fmt: skip
    (row,) = summarise(t).to_dict("records")
    x = np.array([1.0, 2.0, 4.0])
    assert row["n_runs"] == 3 and row["n_failed"] == 1
    assert row["m_mean"] == pytest.approx(x.mean())
    assert row["m_ci95"] == pytest.approx(stats.t.ppf(0.975, 2) * x.std(ddof=1) / np.sqrt(3))


def test_the_bundled_demand_sweep_runs(tmp_path):
    """``sumo_scenarios/studies/demand_sweep.toml``: 12 platoon runs and 6 baselines, all
    finished, no collision involving a platoon truck, every relative change computed."""
    study = load_study(SCENARIOS_DIR / "studies" / "demand_sweep.toml")
    out = tmp_path / "sweep"
    assert run_study(study, out, workers=2, progress=False) == {
        "done": 18, "failed": 0, "skipped": 0}  # fmt: skip
    t = table(out)
    platoon = t[t["mode"] == "platoon"]
    assert len(platoon) == 12 and (platoon["collisions_platoon"] == 0).all()
    assert platoon["rel_background_speed_seen_mps"].notna().all()
    assert (platoon["manoeuvre_outcome"] == "completed").all()  # the cut-in at 15 s, in 40 s
    assert platoon["manoeuvre_duration_s"].between(5.0, 25.0).all()
    assert (t["road_density_veh_per_km"] > 0).all() and t["road_speed_mps"].between(15, 40).all()
    assert platoon["rel_road_density_veh_per_km"].notna().all()
    # the air drag saved by drafting (traffic.NUSZKOWSKI_2017: 16.3 % below 33 m), beside SUMO's
    # fuel figure: the two followers at 8 m (14 m under CTH at 20 m/s) save 16.3 %, V2 only
    # after its cut-in, the leader nothing (it is not one of the controlled trucks)
    assert platoon["platoon_drag_saved_share"].between(0.08, 0.163).all()
    assert platoon["platoon_fuel_g"].notna().all()
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == 6 and (summary["n_runs"] == 3).all()
    assert (out / "sumo_demand_scale.png").exists() and (out / "spacing_policy.png").exists()


def test_random_variants_are_drawn_reproducibly_within_their_ranges(tmp_path):
    study = load_study(SCENARIOS_DIR / "studies" / "envelope_soak.toml")
    assert len(study.variants) == 200 and len(study.runs()) == 200  # one seed, no baselines
    again = load_study(SCENARIOS_DIR / "studies" / "envelope_soak.toml")
    assert study.variants == again.variants
    v = pd.DataFrame(study.variants)
    assert v["sumo.demand_scale"].between(0.3, 1.3).all()
    speeds = v["leader.speed_profile.v"].map(lambda x: x[0])
    assert speeds.between(15.0, 30.0).all() and speeds.std() > 3.0
    assert set(v["spacing.policy"]) == {"constant-spacing", "constant-time-headway"}
    assert v["manoeuvre[0].trigger"].map(lambda x: 20.0 <= x["time"] < 60.0).all()


@pytest.mark.parametrize(
    ("random", "key", "match"),
    [
        ('n = 0\n"sumo.sigma" = { uniform = [0, 1] }', "random.n", "number of variants"),
        ("n = 3", "random", "no key to draw"),
        ('n = 3\n"sumo.sigma" = { uniform = [1, 0] }', "random.sumo.sigma", "uniform = \\[low"),
        ('n = 3\n"sumo.sigma" = { choice = [] }', "random.sumo.sigma", "choice = \\[values\\]"),
        ('n = 3\n"sumo.sigma" = { uniform = [0, 5] }', "random.sumo.sigma", "imperfection"),
        ('n = 3\n"spacing.gap" = { uniform = [0, 1] }', "random.spacing.gap", "has no key 'gap'"),
    ],
)  # fmt: skip
def test_a_bad_random_table_is_named(tmp_path, random, key, match):
    import re

    path = write(tmp_path, f'[study]\nbase = "cut_in_constant_speed"\n[random]\n{random}\n')
    with pytest.raises(ScenarioError) as e:
        load_study(path)
    assert e.value.key == key and re.search(match, e.value.message), e.value


def test_manoeuvre_figures_from_the_events(tmp_path):
    from platoon_cosim.study import manoeuvre_figures

    cols = "t,vehicle,from_phase,to_phase,reason\n"
    cases = {
        "completed": ("15.0,V2,vehicle-following,gap-generation,cut-in requested\n"
                      "16.0,V3,gap-generation,gap-generation,limit: x\n"
                      "21.5,V2,gap-generation,lane-changing,gap generated\n"
                      "27.0,V2,lane-changing,vehicle-following,in the lane\n", 12.0),
        "aborted": ("15.0,V2,vehicle-following,gap-generation,cut-in requested\n"
                    "75.0,V2,gap-generation,vehicle-following,abort: not done\n", 60.0),
        "unfinished": ("15.0,V2,vehicle-following,gap-generation,cut-in requested\n", None),
        "none": ("3.0,V2,vehicle-following,vehicle-following,limit: x\n", None),
    }  # fmt: skip
    for outcome, (rows, duration) in cases.items():
        (tmp_path / "events.csv").write_text(cols + rows)
        got = manoeuvre_figures(tmp_path)
        assert got["manoeuvre_outcome"] == outcome
        if duration is None:
            assert np.isnan(got["manoeuvre_duration_s"])
        else:
            assert got["manoeuvre_duration_s"] == pytest.approx(duration)


def test_a_variant_with_the_background_action_step_length_runs(tmp_path):
    """``sumo.action_step_length`` reaches SUMO: the background drives otherwise."""
    import shutil

    from platoon_cosim.cli import SCENARIOS_DIR
    from platoon_cosim.outputs import read_fcd
    from platoon_cosim.study import _one

    fcds = {}
    for name, variant in (("off", {}), ("on", {"sumo.action_step_length": 1.0})):
        folder = tmp_path / name / "scenario"
        shutil.copytree(SCENARIOS_DIR / "cut_in_constant_speed", folder)
        out = tmp_path / name / "out"
        spec = {"variant": variant, "seed": 1, "mode": "baseline", "end": 15.0}
        assert _one(folder, out, spec) == 0
        assert json.loads((out / "metrics.json").read_text())["background_vehicles"] > 0
        fcds[name] = read_fcd(out).set_index(["t", "id"]).sort_index()
    off, on = fcds["off"], fcds["on"]
    platoon = {"V0", "V1", "V2", "V3"}
    assert len(set(on.index.get_level_values("id")) - platoon) > 5  # every vehicle's fcd
    common = off.index.intersection(on.index)
    is_platoon = common.get_level_values("id").isin(platoon)
    dx = (off.loc[common, "x"] - on.loc[common, "x"]).abs()
    # background drivers deciding once a second (that the platoon's keep deciding every step is
    # tests/test_sumo_adapter.py's: here SUMO drives them too, among the changed traffic)
    assert dx[~is_platoon].max() > 0.1
