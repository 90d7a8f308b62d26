"""Scenario loading: the bundled scenarios load; every mistake names the file and the key."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from controllers import decision as fsm
from platoon_cosim.errors import ScenarioError
from platoon_cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent / "sumo_scenarios"
BUNDLED = sorted(p for p in ROOT.iterdir() if (p / "platoon.toml").exists())


def test_five_bundled_scenarios():
    assert [p.name for p in BUNDLED] == [
        "cut_in_constant_speed", "cut_in_varying_speed", "cut_out_constant_speed",
        "cut_out_varying_speed", "following_curved",
    ]  # fmt: skip


@pytest.mark.parametrize("folder", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_scenario_loads(folder):
    s = load_scenario(folder / "scenario.sumocfg")
    assert s.step_length == s.controller.inner_loop.tau2 == 0.05
    assert s.leader == "V0" and s.members
    assert set(s.controlled) <= s.vehicle_ids
    # network sources beside the network (DESIGN.md §4)
    assert all((folder / f"highway.{x}").exists() for x in ("net.xml", "nod.xml", "edg.xml"))


@pytest.fixture
def scenario_dir(tmp_path):
    dst = tmp_path / "cut_in"
    shutil.copytree(ROOT / "cut_in_constant_speed", dst)
    return dst


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


CASES = [
    ("platoon.toml", "lane = 0", "lane = 0\ncolour = 1", "platoon.colour: unknown key"),
    ("platoon.toml", '"V1", "V3"', '"V1", "V9"', r"platoon.members\[1\]: vehicle 'V9' is not defined"),
    ("platoon.toml", 'leader = "V0"', 'leader = "X"', "platoon.leader: vehicle 'X' is not defined"),
    ("platoon.toml", 'topology = "predecessor-following"', 'topology = "ring"', "platoon.topology: expected one of"),
    ("platoon.toml", 'policy = "constant-spacing"', 'policy = "loose"', "spacing.policy: expected one of"),
    ("platoon.toml", "d0 = 20.0", "d0 = -1.0", "spacing.d0: expected a positive number"),
    ("platoon.toml", 'behind = "V1"', 'behind = "V7"', r"manoeuvre\[0\].behind: expected the leader or a member"),
    ("platoon.toml", 'kind = "cut-in"', 'kind = "merge"', r"manoeuvre\[0\].kind: expected 'cut-in' or 'cut-out'"),
    ("platoon.toml", "trigger = { time = 40.0 }", 'trigger = { detector = "e1" }', r"manoeuvre\[0\].trigger.detector: only"),
    ("platoon.toml", "trigger = { time = 40.0 }", "trigger = { time = -1.0 }", r"manoeuvre\[0\].trigger.time: expected a time"),
    ("platoon.toml", "v = [20.0]", "v = [20.0, 21.0]", r"leader.speed_profile.t: expected as many breakpoints"),
    ("platoon.toml", "[spacing]", "[vehicle]\nm = 0.0\n\n[spacing]", "vehicle.m: expected a positive number"),
    ("platoon.toml", "[spacing]", "[outer_loop]\ntau1 = 0.52\n\n[spacing]", "outer_loop.tau1: tau1 = 0.52 s must be a whole multiple"),
    ("platoon.toml", "[spacing]", "[rubbish]\n\n[spacing]", "rubbish: unknown table"),
    ("scenario.sumocfg", '<step-length value="0.05"/>', '<step-length value="0.1"/>', "step-length: SUMO's step length 0.1 s must equal"),
    ("scenario.sumocfg", 'value="highway.net.xml"', 'value="nowhere.net.xml"', "net-file: .*nowhere.net.xml not found"),
]  # fmt: skip


@pytest.mark.parametrize(("file", "old", "new", "match"), CASES, ids=[c[3][:40] for c in CASES])
def test_mistakes_are_named(scenario_dir, file, old, new, match):
    edit(scenario_dir / file, old, new)
    with pytest.raises(ScenarioError) as e:
        load_scenario(scenario_dir / "scenario.sumocfg")
    msg = str(e.value)
    assert re.search(match, msg), msg
    assert msg.startswith(str(scenario_dir))  # names the file


def test_cut_in_and_cut_out_requests(scenario_dir):
    s = load_scenario(scenario_dir)
    (m,) = s.manoeuvres
    assert m.request == fsm.Request(fsm.Kind.CUT_IN, "V2", "V1", None)
    assert m.trigger.time == 40.0 and m.trigger.due(40.0, 0.05) and not m.trigger.due(40.05, 0.05)
    assert s.candidates == (("V2", "V1"),) and s.controlled == ("V1", "V3", "V2")
    s2 = load_scenario(ROOT / "cut_out_constant_speed")
    assert s2.manoeuvres[0].request == fsm.Request(fsm.Kind.CUT_OUT, "V2", None, 1)


def test_missing_platoon_toml(scenario_dir):
    (scenario_dir / "platoon.toml").unlink()
    with pytest.raises(ScenarioError, match=r"platoon\.toml: file not found"):
        load_scenario(scenario_dir)
