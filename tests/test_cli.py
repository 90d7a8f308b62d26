"""The command line: exit codes, one-line errors, JSON contract, nothing written on a mistake."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from platoon_cosim.cli import main

OFFLINE_KEYS = {
    "tau1", "h", "v_min", "v_max", "Q", "R", "P", "K", "omega",
    "x_min", "x_max", "u_min", "u_max", "du_min", "du_max",
}  # fmt: skip


def test_offline_json_contract(capsys):
    assert main(["offline", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert OFFLINE_KEYS <= set(doc)
    assert set(doc["omega"]) == {"A", "b"}
    A, b = np.array(doc["omega"]["A"]), np.array(doc["omega"]["b"])
    assert A.shape == (len(b), 3) and np.all(b > 0)
    assert doc["x_min"] == [-5.0, -2.0, -0.5] and doc["x_max"] == [20.1, 2.0, 0.5]
    assert np.array(doc["P"]).shape == (3, 3) and np.array(doc["K"]).shape == (3, 3)
    assert doc["tau1"] == 0.5 and doc["h"] == 14 and doc["v_min"] == 10.0
    G = np.array(doc["gamma_h"])
    assert G.shape == (3, 3) and np.all(np.linalg.eigvalsh(G) > 0)


def test_offline_human(capsys):
    assert main(["offline"]) == 0
    assert "Omega" in capsys.readouterr().out


def test_console_script_runs_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nm = -1.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "offline", "--params", str(bad)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert (
        proc.stderr.strip()
        == f"platoon-cosim: error: {bad}: vehicle.m: expected a positive number, got -1.0"
    )


@pytest.mark.parametrize(
    ("toml", "match"),
    [
        ("[vehicle]\nm = -1.0\n", r"vehicle\.m: expected a positive number"),
        ("[vehicle]\nm = nan\n", r"vehicle\.m: expected a finite number"),
        ("[vehicle]\nv_x_min = 40.0\n", r"vehicle\.v_x_min: must be smaller than v_x_max"),
        ("[outer_loop]\nQ = [1, 15]\n", r"outer_loop\.Q: expected a list of 3 numbers"),
        ("[outer_loop]\nu_min = [1, -2, -0.5]\n", r"outer_loop\.u_min\[0\]:.*contain 0"),
        ("[outer_loop]\nbogus = 1\n", r"outer_loop\.bogus: unknown key"),
        ("[outer]\nh = 3\n", r"outer: unknown table"),
        ("[inner_loop]\nsolver = 'newton'\n", r"inner_loop\.solver: expected one of"),
        ("[outer_loop\n", r"is not valid TOML"),
        ("[outer_loop]\ne_x_s = 30.0\n", r"outer_loop\.e_x_s: \(25\)"),
    ],
)
def test_bad_parameters_refused(tmp_path, capsys, toml, match):
    params = tmp_path / "p.toml"
    params.write_text(toml)
    out = tmp_path / "out"
    assert (
        main(["reproduce", "outer-loop", "--case", "1", "--out", str(out), "--params", str(params)])
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith(f"platoon-cosim: error: {params}: ")
    assert len(err.strip().splitlines()) == 1
    import re

    assert re.search(match, err), err
    assert not out.exists()


def test_missing_params_file(tmp_path, capsys):
    assert main(["offline", "--params", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_unknown_backend_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(
            [
                "reproduce",
                "outer-loop",
                "--case",
                "1",
                "--out",
                str(tmp_path / "o"),
                "--backend",
                "nope",
            ]
        )
    assert e.value.code == 2
    assert "unknown QP backend" in capsys.readouterr().err


def test_reproduce_refuses_existing_output(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    assert main(["reproduce", "outer-loop", "--case", "1", "--out", str(out)]) == 2
    assert "output folder exists" in capsys.readouterr().err


def test_reproduce_with_overrides(tmp_path, capsys):
    params = tmp_path / "p.toml"
    params.write_text("[vehicle]\nm = 18000.0\n[outer_loop]\nh = 10\n")
    out = tmp_path / "out"
    assert (
        main(
            [
                "reproduce",
                "outer-loop",
                "--case",
                "1",
                "--out",
                str(out),
                "--params",
                str(params),
                "--quiet",
            ]
        )
        == 0
    )
    assert capsys.readouterr().out == ""
    doc = json.loads((out / "summary.json").read_text())
    assert doc["controllers"]["dmpc"]["increment_violations"] == 0


def test_run_refuses_a_bad_scenario_without_traceback(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.sumocfg"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("platoon-cosim: error: ") and "file not found" in err
    assert not (tmp_path / "o").exists()


def test_scenarios_lists_the_bundled_ones(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 10 and any("(default)" in line for line in lines)
    (corridor,) = [line for line in lines if line.startswith("corridor")]
    assert "platoons from traffic: hgv at penetration 0.5" in corridor
    assert any("detector_cut_in" in line and '{ detector = "det_cut_in"' in line for line in lines)


def test_an_interrupted_run_leaves_nothing(tmp_path):
    """Ctrl-C in the middle of a SUMO run: exit 130, no output folder, no temporary folder.

    SUMO runs for real (libsumo, headless); only the plant's step is wrapped, to raise the
    interrupt at its 101st call after calling nothing else in its place.
    """
    out = tmp_path / "out"
    code = f"""
import sys
from controllers.plant import TruckPlant
real = TruckPlant.step
calls = [0]
def interrupted(*args, **kwargs):
    calls[0] += 1
    if calls[0] > 100:
        raise KeyboardInterrupt
    return real(*args, **kwargs)
TruckPlant.step = interrupted
from platoon_cosim.cli import main
sys.exit(main(["run", "--out", {str(out)!r}, "--end", "20", "--quiet"]))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 130, proc.stderr[-2000:]
    assert "interrupted; nothing was written" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def _tree(folder):
    """Every file under ``folder`` with its bytes (to compare a folder before and after)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _terminated(patch, argv, tmp_path):
    """Run ``main(argv)`` in a subprocess where ``patch`` makes the process SIGTERM itself."""
    code = f"""
import os, signal, sys
{patch}
from platoon_cosim.cli import main
status = main({argv!r})
import libsumo
from platoon_cosim import sumo_adapter
print("SUMO loaded:", libsumo.simulation.isLoaded(), sumo_adapter._running)
sys.exit(status)
"""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )


#: Stops a SUMO run at its 100th plant step with a real signal (as `kill` or `timeout` would);
#: the real plant step still runs, and so does SUMO (libsumo, headless).
SIGNAL_AT_STEP_100 = """
from controllers.plant import TruckPlant
real = TruckPlant.step
calls = [0]
def signalled(*args, **kwargs):
    calls[0] += 1
    if calls[0] == 100:
        os.kill(os.getpid(), signal.SIGTERM)
    return real(*args, **kwargs)
TruckPlant.step = signalled
"""


@pytest.mark.parametrize("force", [False, True])
def test_a_terminated_run_leaves_nothing(tmp_path, force):
    """SIGTERM in the middle of a SUMO run: exit 143, one line, SUMO closed, nothing written.

    With ``--force`` onto an existing output folder, that folder stays as it was.
    """
    out = tmp_path / "out"
    argv = ["run", "--out", str(out), "--end", "20", "--quiet"]
    before = {}
    if force:
        (out / "sub").mkdir(parents=True)
        (out / "summary.json").write_text('{"old": true}\n')
        (out / "sub" / "data.bin").write_bytes(bytes(range(256)))
        before = _tree(out)
        argv.append("--force")
    proc = _terminated(SIGNAL_AT_STEP_100, argv, tmp_path)
    assert proc.returncode == 143, proc.stderr[-2000:]
    assert "platoon-cosim: terminated by SIGTERM; nothing was written\n" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert "SUMO loaded: False None" in proc.stdout
    assert [p.name for p in tmp_path.iterdir()] == (["out"] if force else [])
    if force:
        assert _tree(out) == before


@pytest.mark.parametrize(("name", "status"), [("SIGTERM", 143), ("SIGHUP", 129)])
def test_a_terminated_reproduce_leaves_nothing(tmp_path, name, status):
    """``reproduce outer-loop`` signalled after writing its table, before its figure."""
    import signal

    if name == "SIGHUP" and signal.getsignal(signal.SIGHUP) is signal.SIG_IGN:
        # under nohup the child inherits an ignored SIGHUP, which the CLI keeps ignored (the
        # next test): there is no hang-up to handle
        pytest.skip("SIGHUP is ignored in this process (nohup)")
    patch = f"""
from platoon_cosim import plots
def signalled(*args, **kwargs):
    os.kill(os.getpid(), signal.{name})
plots.outer_loop_figure = signalled
"""
    argv = ["reproduce", "outer-loop", "--case", "1", "--out", str(tmp_path / "out")]
    proc = _terminated(patch, argv, tmp_path)
    assert proc.returncode == status, proc.stderr[-2000:]
    assert f"platoon-cosim: terminated by {name}; nothing was written\n" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_signal_handlers_are_restored_and_an_ignored_signal_stays_ignored(monkeypatch):
    """:func:`main` takes over a default SIGTERM only while it runs; an ignored SIGHUP is kept."""
    import signal

    from platoon_cosim import cli

    seen = {}

    def command(args):
        seen.update(term=signal.getsignal(signal.SIGTERM), hup=signal.getsignal(signal.SIGHUP))
        return 0

    monkeypatch.setattr(cli, "cmd_scenarios", command)  # no SUMO involved: signal handling only
    old_term = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    old_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        assert main(["scenarios"]) == 0
        after = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGHUP)
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGHUP, old_hup)
    assert callable(seen["term"]) and seen["hup"] is signal.SIG_IGN
    assert after == (signal.SIG_DFL, signal.SIG_IGN)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("d0 = 15.0", "d0 = 10.0", "spacing.d0: d0 = 10.0 m is too short: .* expected d0 >= 14.0 m"),
        ("v = [20.0, 20.0, 24.0", "v = [20.0, 20.0, 36.0",
         r"leader.speed_profile.v\[2\]: leader speed 36.0 m/s at t = 30.0 s .*"
         r"expected 0.0 <= v <= 35.0 m/s"),
        # issue #20: bad formation input is exit 2, nothing written
        ("[spacing]", '[formation]\nvtypes = ["truck"]\npenetration = 2.0\n\n[spacing]',
         r"formation.penetration: expected a share of the vTypes' vehicles in \[0, 1\], got 2.0"),
        ("[spacing]", '[formation]\nvtypes = ["lorry"]\n\n[spacing]',
         r"formation.vtypes\[0\]: vType 'lorry' is not defined in the routes"),
    ],
)  # fmt: skip
def test_run_refuses_a_scenario_the_trucks_cannot_drive(tmp_path, old, new, message):
    """d0 shorter than a truck and the standstill gap, a leader faster than v_x_max: exit 2."""
    import re
    import shutil

    from platoon_cosim.cli import SCENARIOS_DIR

    folder = tmp_path / "scenario"
    shutil.copytree(SCENARIOS_DIR / "cut_in_varying_speed", folder)
    toml = folder / "platoon.toml"
    toml.write_text(toml.read_text().replace(old, new, 1))
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "platoon_cosim.cli", "run", str(folder), "--out", str(out)],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"platoon-cosim: error: {toml}: "), line
    assert re.search(message, line), line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenario"]  # no out/, no out/NAME


def test_init_copies_a_bundled_scenario_that_loads(tmp_path, capsys):
    from platoon_cosim.scenario import load_scenario

    assert main(["init", str(tmp_path / "mine"), "--from", "cut_out_varying_speed"]) == 0
    assert f"run it with: platoon-cosim run {tmp_path / 'mine'}" in capsys.readouterr().out
    assert load_scenario(tmp_path / "mine").name == "mine"
    (tmp_path / "empty").mkdir()
    assert main(["init", str(tmp_path / "empty")]) == 0  # an empty folder is fine
    assert (tmp_path / "empty" / "platoon.toml").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--from", "nope"], "--from 'nope': no such bundled scenario; expected one of "),
     ([], "exists and is not an empty folder")],
)  # fmt: skip
def test_init_refuses_without_writing(tmp_path, capsys, args, message):
    target = tmp_path / "there"
    if not args:
        target.mkdir()
        (target / "keep.txt").write_text("mine")
    assert main(["init", str(target), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("platoon-cosim: error: ") and message in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == (["there"] if not args else [])
    if not args:
        assert [p.name for p in target.iterdir()] == ["keep.txt"]


def test_run_refuses_a_bad_fcd_choice(tmp_path, capsys):
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:
        main(["run", "--out", str(out), "--fcd", "some"])
    assert e.value.code == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "--fcd: invalid choice: 'some'" in err and "'platoon', 'all', 'none'" in err


@pytest.mark.parametrize(
    ("value", "match"),
    [("0.07", "whole multiple of the step length 0.05 s"), ("-1", "positive number of seconds")],
)
def test_run_refuses_a_bad_action_step_length(tmp_path, capsys, value, match):
    out = tmp_path / "o"
    assert main(["run", "--out", str(out), "--action-step-length", value]) == 2
    err = capsys.readouterr().err
    assert err.startswith("platoon-cosim: error: --action-step-length") and match in err
    assert "scenario.sumocfg" in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_the_fcd_choices_are_the_adapters():
    from platoon_cosim import cli, sumo_adapter

    assert cli.FCD_CHOICES is sumo_adapter.FCD_CHOICES


def test_init_from_the_corridor_gives_platoons_from_traffic(tmp_path, capsys):
    """``init --from corridor``: [formation] and plain SUMO routes, no vehicle id in
    platoon.toml; a user's own vType in their routes joins by listing it (issue #20)."""
    from platoon_cosim.scenario import load_scenario

    assert main(["init", str(tmp_path / "mine"), "--from", "corridor"]) == 0
    toml = tmp_path / "mine" / "platoon.toml"
    assert "[formation]" in toml.read_text() and "leader" not in toml.read_text()
    routes = tmp_path / "mine" / "routes.rou.xml"
    text = routes.read_text()
    routes.write_text(text.replace('<vType id="car"', '<vType id="my_truck" vClass="truck" '
                                   'length="12.5"/>\n    <vType id="car"', 1))  # fmt: skip
    toml.write_text(toml.read_text().replace('vtypes = ["hgv"]', 'vtypes = ["hgv", "my_truck"]'))
    s = load_scenario(tmp_path / "mine")
    assert s.formation is not None and s.formation.types == {"hgv", "my_truck"}
