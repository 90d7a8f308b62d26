"""Scenario loading: the bundled scenarios load; every mistake names the file and the key."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from controllers import decision as fsm
from platoon_cosim.errors import ScenarioError
from platoon_cosim.scenario import load_scenario
from platoon_cosim.triggers import TimeTrigger

ROOT = Path(__file__).resolve().parent.parent / "sumo_scenarios"
BUNDLED = sorted(p for p in ROOT.iterdir() if (p / "platoon.toml").exists())


def test_ten_bundled_scenarios():
    """The nine of one platoon each, and the corridor (platoons from traffic)."""
    assert [p.name for p in BUNDLED] == [
        "aggressive_traffic", "corridor", "cut_in_constant_speed", "cut_in_varying_speed",
        "cut_out_constant_speed", "cut_out_varying_speed", "detector_cut_in", "following_curved",
        "off_ramp_cut_out", "on_ramp_cut_in",
    ]  # fmt: skip


@pytest.mark.parametrize("folder", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_scenario_loads(folder):
    s = load_scenario(folder / "scenario.sumocfg")
    assert s.step_length == s.controller.inner_loop.tau2 == 0.05
    if folder.name == "corridor":  # tests/test_corridor.py
        assert s.formation is not None and s.platoons == ()
        return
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
    ("platoon.toml", "lane = 0", "lane = 0\ntruck_speed_limit = -1.0", r"platoon.truck_speed_limit: expected a speed above v_x_min = 0.0 m/s \(v_x_min = 0.0 m/s, v_x_max = 35.0 m/s of \[vehicle\] preset 'default'\), got -1.0 m/s"),
    ("platoon.toml", "lane = 0", 'lane = 0\ntruck_speed_limit = "80 km/h"', r"platoon.truck_speed_limit: expected a speed \[m/s\] \(e.g. 22.2 for 80 km/h\), got '80 km/h'"),
    ("platoon.toml", "lane = 0", "lane = 0\ntruck_speed_limit = inf", r"platoon.truck_speed_limit: expected a speed \[m/s\] .*got inf"),
    ("platoon.toml", "lane = 0", "lane = 0\ntruck_speed_limit = true", r"platoon.truck_speed_limit: expected a speed \[m/s\] .*got True"),
    ("platoon.toml", '"V1", "V3"', '"V1", "V9"', r"platoon.members\[1\]: vehicle 'V9' is not defined"),
    ("platoon.toml", 'leader = "V0"', 'leader = "X"', "platoon.leader: vehicle 'X' is not defined"),
    ("platoon.toml", 'topology = "predecessor-following"', 'topology = "ring"', "platoon.topology: expected one of"),
    ("platoon.toml", 'policy = "constant-spacing"', 'policy = "loose"', "spacing.policy: expected one of"),
    ("platoon.toml", "d0 = 20.0", "d0 = -1.0", "spacing.d0: expected a positive number"),
    ("platoon.toml", 'behind = "V1"', 'behind = "V7"', r"manoeuvre\[0\].behind: expected the leader or a member"),
    ("platoon.toml", 'kind = "cut-in"', 'kind = "merge"', r"manoeuvre\[0\].kind: expected 'cut-in' or 'cut-out'"),
    ("platoon.toml", "trigger = { time = 40.0 }", "trigger = { sunrise = 6.0 }", r"manoeuvre\[0\].trigger: expected exactly one of time"),
    ("platoon.toml", "trigger = { time = 40.0 }", "trigger = { time = 4.0, pos = 1 }", r"manoeuvre\[0\].trigger.pos: unknown key"),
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
    assert m.trigger == TimeTrigger(40.0) and m.trigger.describe() == "{ time = 40 }"
    assert s.candidates == (("V2", "V1"),) and s.controlled == ("V1", "V3", "V2")
    s2 = load_scenario(ROOT / "cut_out_constant_speed")
    assert s2.manoeuvres[0].request == fsm.Request(fsm.Kind.CUT_OUT, "V2", None, 1)


def test_truck_speed_limit(scenario_dir):
    """``[platoon] truck_speed_limit``: optional, a speed above v_x_min (the paper's 10 m/s)."""
    assert load_scenario(scenario_dir).truck_speed_limit is None
    edit(scenario_dir / "platoon.toml", "lane = 0", "lane = 0\ntruck_speed_limit = 22.2")
    assert load_scenario(scenario_dir).truck_speed_limit == 22.2
    edit(scenario_dir / "platoon.toml", "truck_speed_limit = 22.2",
         'truck_speed_limit = 8.0\n\n[vehicle]\npreset = "paper-table-ii"')  # fmt: skip
    with pytest.raises(ScenarioError, match=r"platoon.truck_speed_limit: expected a speed above "
                       r"v_x_min = 10.0 m/s .*got 8.0 m/s"):  # fmt: skip
        load_scenario(scenario_dir)


def test_missing_platoon_toml(scenario_dir):
    (scenario_dir / "platoon.toml").unlink()
    with pytest.raises(ScenarioError, match=r"platoon\.toml: file not found"):
        load_scenario(scenario_dir)


# -- the trucks' speed range and their standstill spacing --------------------------------------
def load_error(folder: Path) -> ScenarioError:
    """The error ``load_scenario`` raises on ``folder``."""
    with pytest.raises(ScenarioError) as e:
        load_scenario(folder)
    return e.value


def set_profile(folder: Path, t: list[float], v: list[float]) -> None:
    """Replace the constant 20 m/s leader profile of ``cut_in_constant_speed``."""
    edit(folder / "platoon.toml", "t = [0.0]\nv = [20.0]", f"t = {t}\nv = {v}")


PAPER = '[vehicle]\npreset = "paper-table-ii"\n\n[spacing]'


@pytest.mark.parametrize(
    ("vehicle", "t", "v", "key", "value", "expected"),
    [
        # the default truck runs from standstill to v_x_max = 35 m/s
        ("", [0.0, 30.0, 60.0], [20.0, 36.0, 20.0], "v[1]", "36.0 m/s at t = 30.0 s", "0.0 <= v <= 35.0 m/s"),
        ("", [0.0, 30.0], [20.0, -1.0], "v[1]", "-1.0 m/s at t = 30.0 s", "0.0 <= v <= 35.0 m/s"),
        # the paper's truck stays in the LPV range v_x_min = 10 .. v_x_max = 35 m/s
        (PAPER, [0.0, 45.0], [20.0, 9.5], "v[1]", "9.5 m/s at t = 45.0 s", "10.0 <= v <= 35.0 m/s"),
        ("[vehicle]\nv_x_max = 25.0\n\n[spacing]", [0.0, 10.0], [20.0, 26.0], "v[1]",
         "26.0 m/s at t = 10.0 s", "0.0 <= v <= 25.0 m/s"),
    ],
)  # fmt: skip
def test_a_leader_speed_outside_the_trucks_range_is_refused(
    scenario_dir, vehicle, t, v, key, value, expected
):
    if vehicle:
        edit(scenario_dir / "platoon.toml", "[spacing]", vehicle)
    set_profile(scenario_dir, t, v)
    err = load_error(scenario_dir)
    assert err.path == scenario_dir / "platoon.toml"
    assert err.key == f"leader.speed_profile.{key}"
    msg = str(err)
    assert msg.startswith(f"{scenario_dir / 'platoon.toml'}: leader.speed_profile.{key}: "), msg
    assert f"leader speed {value}" in msg and f"expected {expected}" in msg, msg
    assert "v_x_min" in msg and "v_x_max" in msg and "[vehicle] preset" in msg, msg  # the source
    if "v_x_max = 25.0" in vehicle:
        assert "v_x_max set in [vehicle]" in msg, msg


def test_leader_speeds_at_the_bounds_load(scenario_dir):
    set_profile(scenario_dir, [0.0, 30.0, 60.0], [20.0, 35.0, 0.0])  # the leader may stop
    assert load_scenario(scenario_dir).leader_profile.v == (20.0, 35.0, 0.0)
    edit(scenario_dir / "platoon.toml", "[spacing]", PAPER)
    edit(scenario_dir / "platoon.toml", "v = [20.0, 35.0, 0.0]", "v = [20.0, 35.0, 10.0]")
    assert load_scenario(scenario_dir).leader_profile.v == (20.0, 35.0, 10.0)


@pytest.mark.parametrize(
    ("vehicle", "old", "new", "key", "expected"),
    [
        ("V1", 'departSpeed="20.0"', 'departSpeed="36.0"', "vehicle[V1].departSpeed",
         "truck 'V1' departs at 36.0 m/s, outside the trucks' speed range: "
         "expected 0.0 <= departSpeed <= 35.0 m/s"),
        ("V2", 'departSpeed="20.0"', 'departSpeed="-3"', "vehicle[V2].departSpeed",
         "truck 'V2' departs at -3.0 m/s"),  # a cut-in candidate is a controlled truck too
        ("V3", 'departSpeed="20.0"', 'departSpeed="fast"', "vehicle[V3].departSpeed",
         "expected a speed [m/s] or one of avg, desired"),
    ],
)  # fmt: skip
def test_a_departure_speed_outside_the_trucks_range_is_refused(
    scenario_dir, vehicle, old, new, key, expected
):
    routes = scenario_dir / "routes.rou.xml"
    text = routes.read_text()
    line = next(ln for ln in text.splitlines() if f'id="{vehicle}"' in ln)
    routes.write_text(text.replace(line, line.replace(old, new)))
    err = load_error(scenario_dir)
    assert err.path == routes and err.key == key
    assert str(err).startswith(f"{routes}: {key}: "), str(err)
    assert expected in str(err), str(err)


def test_a_missing_departure_speed_is_sumos_standstill(scenario_dir):
    """No departSpeed: SUMO inserts the truck at 0 m/s, fine for the default truck, not the paper's."""
    routes = scenario_dir / "routes.rou.xml"
    edit(routes, 'departPos="280.0" departLane="0" departSpeed="20.0"',
         'departPos="280.0" departLane="0"')  # fmt: skip
    load_scenario(scenario_dir)  # the default truck starts from standstill
    edit(scenario_dir / "platoon.toml", "[spacing]", PAPER)
    err = load_error(scenario_dir)
    assert err.path == routes and err.key == "vehicle[V1].departSpeed"
    assert "no departSpeed: SUMO inserts the truck at 0.0 m/s" in str(err)
    assert "expected 10.0 <= departSpeed <= 35.0 m/s" in str(err)
    assert "preset 'paper-table-ii'" in str(err)


def test_speeds_that_sumo_resolves_at_insertion_are_not_checked(scenario_dir):
    edit(scenario_dir / "routes.rou.xml", 'departSpeed="20.0"', 'departSpeed="desired"')
    load_scenario(scenario_dir)


def test_d0_below_a_truck_length_plus_the_standstill_gap_is_refused(tmp_path):
    """The issue's case: constant time headway, d0 = 10 m, 12 m trucks (d0 >= 12 + 2 m)."""
    folder = tmp_path / "cth"
    shutil.copytree(ROOT / "cut_in_varying_speed", folder)
    edit(folder / "platoon.toml", "d0 = 15.0", "d0 = 10.0")
    err = load_error(folder)
    assert err.path == folder / "platoon.toml" and err.key == "spacing.d0"
    msg = str(err)
    assert msg.startswith(f"{folder / 'platoon.toml'}: spacing.d0: d0 = 10.0 m is too short"), msg
    assert "centre-to-centre distance at standstill" in msg
    assert "12.0 m each, vType 'platoon_truck'" in msg
    assert "standstill gap of 2.0 m (controllers.coordinator.STANDSTILL_GAP)" in msg
    assert msg.endswith("expected d0 >= 14.0 m"), msg
    edit(folder / "platoon.toml", "d0 = 10.0", "d0 = 14.0")
    assert load_scenario(folder).spacing.d0 == 14.0


@pytest.mark.parametrize(
    ("vtype", "attrs", "need", "named"),
    [
        # a longer leader: half of its 18 m and half of a 12 m truck behind it
        ("leader_truck", 'length="18.0"', 17.0, "V0 and V1 (18.0 m, vType 'leader_truck'; 12.0 m"),
        # shorter trucks behind a 12 m leader: the leader's pair decides
        ("platoon_truck", 'length="8.0"', 12.0, "V0 and V1 (12.0 m, vType 'leader_truck'; 8.0 m"),
        # a length SUMO takes from the vClass: the controllers' 12 m is assumed
        ("platoon_truck", "", 14.0, "assumed: vType 'platoon_truck' gives no length"),
    ],
)  # fmt: skip
def test_the_minimum_d0_follows_the_vtype_lengths(scenario_dir, vtype, attrs, need, named):
    routes = scenario_dir / "routes.rou.xml"
    text = routes.read_text()
    line = next(ln for ln in text.splitlines() if f'<vType id="{vtype}"' in ln)
    routes.write_text(text.replace(line, line.replace('length="12.0"', attrs)))
    toml = scenario_dir / "platoon.toml"
    edit(toml, "d0 = 20.0", f"d0 = {need - 0.1:.1f}")
    msg = str(load_error(scenario_dir))
    assert named in msg and msg.endswith(f"expected d0 >= {need} m"), msg
    edit(toml, f"d0 = {need - 0.1:.1f}", f"d0 = {need}")
    load_scenario(scenario_dir)


def test_a_vtype_length_that_is_not_a_length_is_refused(scenario_dir):
    routes = scenario_dir / "routes.rou.xml"
    edit(routes, '<vType id="platoon_truck" vClass="truck" length="12.0"',
         '<vType id="platoon_truck" vClass="truck" length="long"')  # fmt: skip
    err = load_error(scenario_dir)
    assert err.path == routes and err.key == "vType[platoon_truck].length"
    assert "expected a length > 0 [m], got 'long'" in str(err)


def test_a_vtype_distribution_counts_its_longest_type(scenario_dir):
    routes = scenario_dir / "routes.rou.xml"
    edit(routes, '    <route id="main"',
         '    <vTypeDistribution id="mixed">\n'
         '        <vType id="short" vClass="truck" length="10.0" probability="0.5"/>\n'
         '        <vType id="long" vClass="truck" length="16.5" probability="0.5"/>\n'
         '    </vTypeDistribution>\n    <route id="main"')  # fmt: skip
    text = routes.read_text()
    routes.write_text(text.replace('id="V3" type="platoon_truck"', 'id="V3" type="mixed"'))
    edit(scenario_dir / "platoon.toml", "d0 = 20.0", "d0 = 16.0")
    msg = str(load_error(scenario_dir))
    assert "V1 and V3 (12.0 m, vType 'platoon_truck'; 16.5 m, vType 'long')" in msg, msg
    assert msg.endswith("expected d0 >= 16.25 m"), msg


def test_a_platoon_lane_that_ends_is_an_error_naming_the_lane(tmp_path):
    """The road's reference line follows the platoon's lane: an acceleration lane cannot be it."""
    folder = tmp_path / "ramp"
    shutil.copytree(ROOT / "on_ramp_cut_in", folder)
    routes = folder / "routes.rou.xml"
    routes.write_text(routes.read_text().replace(
        '<route id="main" edges="main_in merge', '<route id="main" edges="merge'))  # fmt: skip
    with pytest.raises(ScenarioError) as e:
        load_scenario(folder)
    assert e.value.path == folder / "platoon.toml" and e.value.key == "platoon.lane"
    assert "merge_0" in e.value.message and "through lane" in e.value.message


# -- several platoons ([[platoon]] entries) ---------------------------------------------------------
#: A second platoon behind the bundled one: its leader W0 and members W1, W2 in lane 0, and a
#: truck W3 beside them in lane 1.
SECOND_PLATOON = "\n".join(
    f'    <vehicle id="{vid}" type="{vtype}" route="main" depart="0" departPos="{pos}" '
    f'departLane="{lane}" departSpeed="20.0" insertionChecks="none"/>'
    for vid, vtype, pos, lane in [("W0", "leader_truck", 150.0, 0), ("W1", "platoon_truck", 130.0, 0),
                                  ("W2", "platoon_truck", 110.0, 0), ("W3", "platoon_truck", 104.0, 1)]
)  # fmt: skip

TWO_PLATOONS = """\
[[platoon]]
leader = "V0"
members = ["V1", "V3"]
speed_profile = { t = [0.0], v = [20.0] }

[[platoon]]
leader = "W0"
members = ["W1", "W2"]
topology = "predecessor-leader-following"
spacing = { policy = "constant-time-headway", d0 = 15.0, time_headway = 0.8 }

[spacing]
policy = "constant-spacing"
d0 = 20.0

[[manoeuvre]]
kind = "cut-in"
vehicle = "V2"
behind = "V1"
trigger = { time = 40.0 }

[[manoeuvre]]
kind = "cut-in"
vehicle = "W3"
behind = "W1"
trigger = { time = 40.0 }

[[manoeuvre]]
kind = "cut-out"
vehicle = "W2"
target_lane = 1
trigger = { time = 60.0 }
"""


@pytest.fixture
def two_platoons(scenario_dir):
    routes = scenario_dir / "routes.rou.xml"
    text = routes.read_text()
    anchor = text.index('    <vehicle id="V3"')
    anchor = text.index("\n", anchor) + 1
    routes.write_text(text[:anchor] + SECOND_PLATOON + "\n" + text[anchor:])
    (scenario_dir / "platoon.toml").write_text(TWO_PLATOONS)
    return scenario_dir


def test_a_one_platoon_toml_is_one_platoon_p0(scenario_dir):
    s = load_scenario(scenario_dir / "scenario.sumocfg")
    (p,) = s.platoons
    assert (p.name, p.leader, p.members) == ("P0", "V0", ("V1", "V3"))
    assert p.candidates == (("V2", "V1"),)
    assert p.manoeuvres == s.manoeuvres and p.spacing == s.spacing and s.more_platoons == ()
    assert s.coordinator_params() == s.coordinator_params(p)


def test_several_platoons_each_with_its_own_settings_and_manoeuvres(two_platoons):
    s = load_scenario(two_platoons / "scenario.sumocfg")
    p0, p1 = s.platoons
    assert (p0.name, p0.leader, p0.members) == ("P0", "V0", ("V1", "V3"))
    assert (p1.name, p1.leader, p1.members) == ("P1", "W0", ("W1", "W2"))
    # P0 takes [spacing]; P1 its own spacing, topology and no leader profile
    assert p0.spacing.d0 == 20.0 and p1.spacing.d0 == 15.0 and p1.spacing.time_headway == 0.8
    assert p0.topology.topology.value == "predecessor-following"
    assert p1.topology.topology.value == "predecessor-leader-following"
    assert p0.leader_profile is not None and p1.leader_profile is None
    # each manoeuvre goes to the platoon of its slot (cut-in) or of its truck (cut-out)
    assert [m.request.vehicle for m in p0.manoeuvres] == ["V2"]
    assert [(m.request.kind, m.request.vehicle) for m in p1.manoeuvres] == [
        (fsm.Kind.CUT_IN, "W3"), (fsm.Kind.CUT_OUT, "W2")]  # fmt: skip
    assert p1.candidates == (("W3", "W1"),)
    assert s.leaders == ("V0", "W0")
    assert set(s.controlled) == {"V1", "V2", "V3", "W1", "W2", "W3"}
    assert s.coordinator_params(p1).spacing == p1.spacing
    assert s.coordinator_params(p1).topology == p1.topology


MANY_CASES = [
    ('members = ["W1", "W2"]', 'members = ["W1", "V3"]', r"platoon\[1\].members\[1\]: 'V3' is already in platoon\[0\]: a vehicle is in one platoon"),
    ('leader = "W0"', 'leader = "V1"', r"platoon\[1\].leader: 'V1' is already in platoon\[0\]"),
    ('vehicle = "W3"\nbehind = "W1"', 'vehicle = "W3"\nbehind = "W9"', r"manoeuvre\[1\].platoon: with several platoons a manoeuvre names its platoon: by behind .* got behind = 'W9'"),
    ('vehicle = "W3"\nbehind = "W1"', 'vehicle = "W3"\nbehind = "W1"\nplatoon = "V9"', r"manoeuvre\[1\].platoon: expected the leader of a platoon \(V0, W0\), got 'V9'"),
    ('vehicle = "W3"\nbehind = "W1"', 'vehicle = "V1"\nbehind = "W1"', r"manoeuvre\[1\].vehicle: 'V1' is already in platoon P0 \(led by V0\); a cut-in vehicle comes from outside every platoon"),
    ('vehicle = "W3"\nbehind = "W1"', 'vehicle = "V2"\nbehind = "W1"', r"manoeuvre\[1\].vehicle: 'V2' already cuts into platoon P0: a truck is a candidate of one platoon"),
    ('topology = "predecessor-leader-following"', 'topology = "predecessor-leader-following"\ncolour = "red"', r"platoon\[1\].colour: unknown key"),
    ('topology = "predecessor-leader-following"', 'lane = 7', r"platoon\[1\].lane: expected a lane of W0's first edge 'highway' \(0..2\), got 7"),
    ("d0 = 15.0, time", "d0 = 10.0, time", r"platoon\[1\].spacing.d0: d0 = 10.0 m is too short"),
    ("d0 = 15.0, time", "d0 = 15.0, gap = 1.0, time", r"platoon\[1\].spacing.gap: unknown key"),
    ("v = [20.0] }", "v = [50.0] }", r"platoon\[0\].speed_profile.v\[0\]: leader speed 50.0 m/s .* outside the trucks' speed range"),
    ("[spacing]", "[leader.speed_profile]\nt = [0.0]\nv = [20.0]\n\n[spacing]", r"leader: \[leader\] goes with a \[platoon\] table: with \[\[platoon\]\] entries each platoon gives its leader's speed_profile in its own entry"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "match"), MANY_CASES, ids=[c[2][:40] for c in MANY_CASES])
def test_mistakes_in_several_platoons_are_named(two_platoons, old, new, match):
    edit(two_platoons / "platoon.toml", old, new)
    with pytest.raises(ScenarioError) as e:
        load_scenario(two_platoons / "scenario.sumocfg")
    assert e.value.path.name == "platoon.toml"
    assert re.search(match, str(e.value)), str(e.value)


def test_no_platoon_at_all_is_named(two_platoons):
    text = (two_platoons / "platoon.toml").read_text()
    (two_platoons / "platoon.toml").write_text(text.replace("[[platoon]]", "[[convoy]]"))
    with pytest.raises(ScenarioError, match=r"convoy: unknown table"):
        load_scenario(two_platoons / "scenario.sumocfg")
    (two_platoons / "platoon.toml").write_text("platoon = []\n")
    with pytest.raises(
        ScenarioError,
        match=r"platoon: expected a table \[platoon\] or \[\[platoon\]\] entries, got \[\]",
    ):
        load_scenario(two_platoons / "scenario.sumocfg")


def test_the_readmes_example_of_several_platoons_loads(two_platoons):
    readme = (ROOT.parent / "README.md").read_text()
    section = readme[readme.index("#### Several platoons") :]
    example = section[section.index("```toml\n") + 8 : section.index("```\n", 10)]
    (two_platoons / "platoon.toml").write_text(example)
    s = load_scenario(two_platoons / "scenario.sumocfg")
    p0, p1 = s.platoons
    assert (p0.members, p1.members) == (("V1", "V3"), ("W1", "W2", "W3"))
    assert p1.topology.topology.value == "predecessor-leader-following"
    assert p0.spacing.d0 == 20.0 and p1.spacing.d0 == 15.0
    assert [m.request.vehicle for m in p0.manoeuvres] == ["V2"]
    assert [m.request.vehicle for m in p1.manoeuvres] == ["W2"]


# -- formation from traffic ([formation]) ----------------------------------------------------------
def test_formation_by_vtype_and_by_vtype_param(scenario_dir):
    toml = scenario_dir / "platoon.toml"
    toml.write_text(toml.read_text() + '\n[formation]\nvtypes = ["truck"]\npenetration = 0.25\n'
                    "look_ahead = 150.0\nmax_size = 4\n")  # fmt: skip
    s = load_scenario(scenario_dir / "scenario.sumocfg")
    assert s.formation is not None
    assert s.formation.types == {"truck"} and s.formation.penetration == 0.25
    assert s.formation.rules.look_ahead == 150.0 and s.formation.rules.max_size == 4
    assert s.coordinator_params().formation_speed == s.formation.rules.catch_up_margin
    routes = scenario_dir / "routes.rou.xml"
    edit(routes, '<vType id="car"', '<vType id="hgv" vClass="truck"><param key="platooning" '
                                    'value="true"/></vType>\n    <vType id="car"')  # fmt: skip
    toml.write_text(toml.read_text().replace('vtypes = ["truck"]', 'vtype_param = "platooning"'))
    s = load_scenario(scenario_dir / "scenario.sumocfg")
    assert s.formation is not None and s.formation.types == {"hgv"}
    assert load_scenario(ROOT / "cut_in_constant_speed").formation is None


FORMATION_CASES = [
    ('vtypes = ["truck"]', 'vtypes = ["lorry"]', r"formation.vtypes\[0\]: vType 'lorry' is not defined in the routes \(routes.rou.xml\): expected one of .*truck"),
    ('vtypes = ["truck"]', "vtypes = []", r"formation: expected vtypes \(a list of vType ids\) or vtype_param"),
    ('vtypes = ["truck"]', 'vtypes = "truck"', r"formation.vtypes: expected a list of vType ids, got 'truck'"),
    ('vtypes = ["truck"]', 'vtype_param = "platooning"', r"formation.vtype_param: no vType of the routes \(routes.rou.xml\) has <param key='platooning' value=\"true\"/>"),
    ("penetration = 0.5", "penetration = 1.5", r"formation.penetration: expected a share of the vTypes' vehicles in \[0, 1\], got 1.5"),
    ("penetration = 0.5", "penetration = -0.1", r"formation.penetration: expected a share .* got -0.1"),
    ("penetration = 0.5", "max_size = 1", r"formation.max_size: expected a whole number >= 2 \(a leader and one member\), got 1"),
    ("penetration = 0.5", "look_ahead = 0.0", r"formation.look_ahead: expected a positive number"),
    ("penetration = 0.5", "intruder_split = 0.0", r"formation.intruder_split: expected a positive number"),
    ("penetration = 0.5", "catch_up = 3.0", r"formation.catch_up: unknown key; expected one of: catch_up_margin, catch_up_range, intruder_split"),
    ("penetration = 0.5", "catch_up_range = -1.0", r"formation.catch_up_range: expected a number >= 0"),
    ("penetration = 0.5", 'road = "ring"', r"formation.road: expected the id of a <route> of the routes \(routes.rou.xml\): one of main, got 'ring'"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "match"), FORMATION_CASES,
                         ids=[c[2][:40] for c in FORMATION_CASES])  # fmt: skip
def test_mistakes_in_formation_are_named(scenario_dir, old, new, match):
    toml = scenario_dir / "platoon.toml"
    toml.write_text(toml.read_text() + '\n[formation]\nvtypes = ["truck"]\npenetration = 0.5\n')
    edit(toml, old, new)
    with pytest.raises(ScenarioError) as e:
        load_scenario(scenario_dir / "scenario.sumocfg")
    assert e.value.path.name == "platoon.toml"
    assert re.search(match, str(e.value)), str(e.value)


def test_d0_too_short_for_the_longest_capable_truck_is_refused(scenario_dir):
    """Formed platoons take [spacing]: two 16 m trucks at d0 = 16 m would touch at standstill."""
    edit(scenario_dir / "routes.rou.xml", '<vType id="car"',
         '<vType id="long_hgv" vClass="truck" length="16.0"/>\n    <vType id="car"')  # fmt: skip
    toml = scenario_dir / "platoon.toml"
    toml.write_text(toml.read_text().replace("d0 = 20.0", "d0 = 16.0")
                    + '\n[formation]\nvtypes = ["truck", "long_hgv"]\n')  # fmt: skip
    with pytest.raises(ScenarioError, match=r"spacing.d0: d0 = 16.0 m is too short for the "
                       r"platoons formed from traffic: two trucks of vType 'long_hgv' \(16.0 m\) "
                       r"need .* expected d0 >= 18.0 m"):  # fmt: skip
        load_scenario(scenario_dir / "scenario.sumocfg")


def test_a_leader_table_without_a_platoon_is_named(scenario_dir):
    """[formation] alone: no platoon of its own, the road a named route; [leader] is a mistake."""
    toml = scenario_dir / "platoon.toml"
    assert '<route id="main"' in (scenario_dir / "routes.rou.xml").read_text()
    alone = '[formation]\nvtypes = ["truck"]\nroad = "main"\n'
    toml.write_text(alone)
    assert load_scenario(scenario_dir / "scenario.sumocfg").platoons == ()
    toml.write_text(alone + "\n[leader.speed_profile]\nt = [0.0]\nv = [20.0]\n")
    with pytest.raises(ScenarioError, match=r"leader: \[leader\] goes with a \[platoon\] table"):
        load_scenario(scenario_dir / "scenario.sumocfg")
    toml.write_text('[formation]\nvtypes = ["truck"]\n')
    with pytest.raises(ScenarioError, match=r"formation.road: required without a \[platoon\]"):
        load_scenario(scenario_dir / "scenario.sumocfg")
