"""``platoon_cosim.sumo_adapter`` against a real, headless SUMO (libsumo), on tiny scenarios.

The scenarios live in ``tests/data/sumo/``: the bundled straight 3-lane motorway, the vTypes of
``vtypes.add.xml`` (a 12 m truck, 4.5 m cars, deterministic drivers) and one routes file per test,
passed with ``--route-files``. The step length is 0.05 s.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import variants

from platoon_cosim import sumo_adapter as sa
from platoon_cosim.errors import ScenarioError, SimulationError
from platoon_cosim.outputs import read_fcd
from platoon_cosim.road import FIT_TOLERANCE, Road
from platoon_cosim.sumo_adapter import SumoAdapter, cog_to_sumo, sumo_to_cog
from platoon_cosim.world import Collision, VehicleReading, WorldStep

DATA = Path(__file__).resolve().parent / "data" / "sumo"
NETWORKS = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "_networks"
build = variants.build  # the bundled networks' geometry constants
CFG = DATA / "straight.sumocfg"
COG_TO_FRONT = 6.0  # the tests' trucks: CoG in the middle of a 12 m truck [m]
TRUCK_LENGTH, TRUCK_WIDTH = 12.0, 2.55
CAR_LENGTH, CAR_WIDTH = 4.5, 1.8
LANE_Y = {0: -3.75, 1: 0.0, 2: 3.75}  # lane centrelines of the straight network [m]


def adapter(routes: str, *, extra_args: tuple[str, ...] = (), **kw: Any) -> SumoAdapter:
    """An adapter on ``straight.sumocfg`` with the routes file ``routes`` of tests/data/sumo."""
    extra = ("--route-files", str(DATA / routes), *extra_args)
    return SumoAdapter(CFG, extra_args=extra, **kw)


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


# ---------------------------------------------------------------- (a) conversions (pure)
def test_angle_convention() -> None:
    assert cog_to_sumo(0.0, 0.0, 0.0, 1.0) == pytest.approx((1.0, 0.0, 90.0))  # east
    x, y, a = cog_to_sumo(0.0, 0.0, math.pi / 2, 1.0)  # north
    assert (x, y) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert a == pytest.approx(0.0, abs=1e-12)
    assert cog_to_sumo(0.0, 0.0, math.pi, 0.0)[2] == pytest.approx(270.0)  # west
    assert cog_to_sumo(0.0, 0.0, -math.pi / 2, 0.0)[2] == pytest.approx(180.0)  # south
    assert sumo_to_cog(10.0, 5.0, 90.0, 6.0) == pytest.approx((4.0, 5.0, 0.0))
    assert sumo_to_cog(0.0, 0.0, 0.0, 0.0)[2] == pytest.approx(math.pi / 2)


def test_round_trip_random_poses() -> None:
    rng = np.random.default_rng(1)
    for _ in range(2000):
        x, y = rng.uniform(-5e3, 5e3, 2)
        psi = rng.uniform(-math.pi, math.pi)
        lf = rng.uniform(0.0, 10.0)
        xf, yf, angle = cog_to_sumo(x, y, psi, lf)
        assert 0.0 <= angle < 360.0
        assert math.hypot(xf - x, yf - y) == pytest.approx(lf)
        x2, y2, psi2 = sumo_to_cog(xf, yf, angle, lf)
        assert (x2, y2) == pytest.approx((x, y), abs=1e-9)
        assert abs(math.remainder(psi2 - psi, math.tau)) < 1e-12
        assert -math.pi <= psi2 <= math.pi


def test_traci_ids_match_traci_constants() -> None:
    from traci import constants as tc

    for name in (
        "VAR_TYPE VAR_VEHICLECLASS VAR_LENGTH VAR_WIDTH VAR_MINGAP VAR_POSITION VAR_ANGLE "
        "VAR_SPEED VAR_SPEED_LAT VAR_LANE_ID VAR_LANE_INDEX VAR_ROAD_ID VAR_LANEPOSITION "
        "VAR_LANEPOSITION_LAT VAR_TIME VAR_DEPARTED_VEHICLES_IDS VAR_ARRIVED_VEHICLES_IDS "
        "VAR_TELEPORT_STARTING_VEHICLES_IDS VAR_TELEPORT_ENDING_VEHICLES_IDS"
    ).split():
        assert getattr(sa, "_" + name) == getattr(tc, name), name
    assert tc.INVALID_DOUBLE_VALUE == sa._INVALID == tc.INVALID_INT_VALUE


# ---------------------------------------------------------------- command line (pure)
def test_command_adds_the_defaults_and_the_outputs(tmp_path: Path) -> None:
    cmd = SumoAdapter(CFG, seed=7, end=12.5, output_dir=tmp_path).command()
    joined = " ".join(cmd)
    assert Path(cmd[0]).name == "sumo" and Path(cmd[0]).exists()
    for part in (
        "--collision.action warn",
        "--lateral-resolution 0.4",
        "--collision.mingap-factor 0",
        "--no-step-log",
        "--duration-log.disable true",
        "--seed 7",
        "--end 12.5",
        f"--fcd-output {tmp_path / 'fcd.parquet'}",
        "--fcd-output.geo false",
        f"--tripinfo-output {tmp_path / 'tripinfo.xml'}",
        f"--summary-output {tmp_path / 'summary.xml'}",
    ):
        assert part in joined, part


def test_command_fcd_choices_and_action_step_length(tmp_path: Path, monkeypatch) -> None:
    def cmd(**kw: Any) -> str:
        return " ".join(SumoAdapter(CFG, output_dir=tmp_path, **kw).command())

    # command() starts no SUMO; the process-wide record of libsumo's first fcd list is set as
    # in a process whose first simulation is still to come (what libsumo itself does with it is
    # run for real in a fresh process: test_a_second_platoon_in_one_process_loses_no_fcd)
    monkeypatch.setattr(sa, "_libsumo_fcd_explicit", None)
    fcd = f"--fcd-output {tmp_path / 'fcd.parquet'}"
    assert fcd in cmd(watch=("B", "A")) and "--device.fcd.explicit A,B" in cmd(watch=("B", "A"))
    assert "--device.fcd.explicit X" in cmd(watch=("A",), fcd_vehicles=("X",))
    assert fcd in cmd(fcd="all") and "--device.fcd.explicit" not in cmd(fcd="all")
    assert "--fcd-output" not in cmd(fcd="none")
    assert fcd in cmd(study_outputs=True) and "explicit" not in cmd(study_outputs=True)
    with pytest.raises(ValueError, match="study_outputs needs the fcd of every vehicle"):
        SumoAdapter(CFG, output_dir=tmp_path, study_outputs=True, fcd="platoon")
    with pytest.raises(ValueError, match="fcd must be one of platoon, all, none"):
        SumoAdapter(CFG, output_dir=tmp_path, fcd="some")  # type: ignore[arg-type]
    assert "action-step" not in cmd()  # off by default: SUMO's default
    assert "--default.action-step-length 1.0" in cmd(action_step_length=1.0)
    with pytest.raises(ValueError, match="positive number of seconds"):
        SumoAdapter(CFG, action_step_length=0.0)
    # after a first libsumo simulation with another platoon: every vehicle (libsumo keeps the
    # first list); with the same platoon, or over traci (its own process), the platoon's
    monkeypatch.setattr(sa, "_libsumo_fcd_explicit", ("X",))
    assert fcd in cmd(watch=("A",)) and "explicit" not in cmd(watch=("A",))
    assert "--device.fcd.explicit X" in cmd(watch=("X",))
    assert "--device.fcd.explicit A" in cmd(watch=("A",), backend="traci")
    assert sa.check_action_step_length(0.15, 0.05) is None
    assert "whole multiple of the step length 0.05 s" in str(
        sa.check_action_step_length(0.07, 0.05)
    )


def test_the_parquet_fcd_is_complete_when_libsumo_closes(tmp_path: Path) -> None:
    """fcd.parquet of a libsumo run holds what an XML fcd of the same run holds, every row."""
    cfg = Path(sa.__file__).parent.parent / "sumo_scenarios" / "cut_in_constant_speed"
    for name, kw in (
        ("parquet", {"fcd": "all"}),
        ("xml", {"fcd": "none", "extra_args": ("--fcd-output", str(tmp_path / "xml" / "fcd.xml"),
                                               "--precision", "6")}),
    ):  # fmt: skip
        with SumoAdapter(cfg / "scenario.sumocfg", seed=1, end=20.0,
                         output_dir=tmp_path / name, **kw) as sumo:  # fmt: skip
            while not sumo.step().finished:
                pass
    assert not (tmp_path / "parquet" / "fcd.xml").exists()
    pq = read_fcd(tmp_path / "parquet").set_index(["t", "id"])
    xml = read_fcd(tmp_path / "xml").set_index(["t", "id"])
    assert len(pq) == len(xml) > 1000 and pq.index.equals(xml.index)
    assert pq.index.get_level_values("t").max() == pytest.approx(19.95)  # the last step too
    assert (pq["x"] - xml["x"]).abs().max() < 1e-6 and (pq["y"] - xml["y"]).abs().max() < 1e-6
    assert (pq["lane"] == xml["lane"]).all() and (pq["speed"] - xml["speed"]).abs().max() < 1e-4


def test_action_step_length_for_the_background_only() -> None:
    with pytest.raises(SimulationError, match=r"whole multiple of the step length 0\.05 s"):
        with adapter("pose.rou.xml", action_step_length=0.07):
            pass  # refused at the start (the step length is known only then)
    with adapter("pose.rou.xml", watch=("T",), action_step_length=1.0) as sumo:
        step = sumo.step()
        others = [v for v in step.vehicles if v != "T"]
        assert "T" in step.vehicles and others
        api = sumo._api  # what SUMO holds (no adapter method reads it)
        assert api.vehicle.getActionStepLength("T") == pytest.approx(0.05)
        assert all(api.vehicle.getActionStepLength(v) == pytest.approx(1.0) for v in others)


def test_command_keeps_what_the_config_or_the_caller_sets(tmp_path: Path) -> None:
    cfg = tmp_path / "own.sumocfg"
    cfg.write_text(
        CFG.read_text().replace(
            "<time>", '<processing><lateral-resolution value="0.8"/></processing>\n    <time>'
        )
    )
    cmd = SumoAdapter(cfg, extra_args=("--collision.mingap-factor", "0.5")).command()
    assert "--lateral-resolution" not in cmd
    assert cmd.count("--collision.mingap-factor") == 1
    assert cmd[-2:] == ["--collision.mingap-factor", "0.5"]
    assert "--seed" not in cmd and "--end" not in cmd and "--fcd-output" not in cmd


STUDY_PARTS = (
    "--tripinfo-output.write-unfinished true",
    "--device.emissions.probability 1",
    "--statistic-output {out}/statistics.xml",
    "--edgedata-output {out}/edgedata.xml",
    "--collision-output {out}/collisions.xml",
)


def test_command_adds_the_study_outputs_only_when_asked(tmp_path: Path) -> None:
    # the study's fcd is of every vehicle (traffic.py counts the background's)
    plain = SumoAdapter(CFG, seed=7, output_dir=tmp_path, fcd="all").command()
    study = SumoAdapter(CFG, seed=7, output_dir=tmp_path, study_outputs=True).command()
    joined = " ".join(study)
    for part in STUDY_PARTS:
        assert part.format(out=tmp_path) in joined, part
    assert study[: len(plain)] == plain  # the study adds options, it changes none
    for part in STUDY_PARTS:  # and without it nothing of them is there
        assert part.split()[0] not in plain
    assert "--tripinfo-output.write-unfinished" not in SumoAdapter(CFG).command()
    with pytest.raises(ValueError, match="output_dir"):
        SumoAdapter(CFG, study_outputs=True)


def test_emission_classes_are_checked_at_the_start(tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match="no vehicle type 'nope'"):
        with adapter("pose.rou.xml", emission_classes={"nope": "HBEFA4/RT_gt14-20t_Euro-VI_A-C"}):
            pass
    with pytest.raises(SimulationError, match="emission class 'HBEFA4/none'"):
        with adapter("pose.rou.xml", emission_classes={"DEFAULT_VEHTYPE": "HBEFA4/none"}):
            pass


def test_missing_or_broken_config(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        SumoAdapter(tmp_path / "nope.sumocfg").command()
    bad = tmp_path / "bad.sumocfg"
    bad.write_text("<configuration><input>")
    with pytest.raises(ScenarioError, match="cannot read"):
        SumoAdapter(bad).command()


def test_sumo_failing_to_start_is_a_simulation_error(tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match=r"missing\.rou\.xml"):
        with SumoAdapter(CFG, extra_args=("--route-files", str(tmp_path / "missing.rou.xml"))):
            pass
    with adapter("pose.rou.xml") as sumo:  # and SUMO starts fine afterwards
        assert sumo.step().time == pytest.approx(0.0)  # vehicles departing at 0 are there


# ---------------------------------------------------------------- (b) pushed poses
def _straight_pose(k: int, x0: float, y0: float) -> tuple[float, float, float, float]:
    """The k-th pose of a straight line at constant speed, slightly slanted (CoG, psi, v)."""
    v, psi, dt = 20.0, 0.005, 0.05
    return x0 + v * dt * k * math.cos(psi), y0 + v * dt * k * math.sin(psi), psi, v


def test_pushed_poses_are_what_sumo_reports_and_writes(tmp_path: Path) -> None:
    """In a fresh process: its first libsumo simulation, whatever ran before in this one.

    libsumo keeps the fcd vehicle list of a process's first simulation
    (``test_a_second_platoon_in_one_process_loses_no_fcd``): here the fcd must hold the watched
    truck alone, which only a process's first simulation can be asked for.
    """
    import subprocess
    import sys

    here = str(Path(__file__).resolve().parent)
    code = (f"import sys; from pathlib import Path; sys.path.insert(0, {here!r}); "
            "from test_sumo_adapter import pushed_poses_and_their_fcd as check; "
            "check(Path(sys.argv[1]))")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "checked 200 poses"


def pushed_poses_and_their_fcd(tmp_path: Path) -> None:
    """The poses pushed into SUMO are what it reports at each step and writes into its fcd."""
    assert sa._libsumo_fcd_explicit is None, "not this process's first libsumo simulation"
    pushed: dict[float, tuple[float, float, float, float]] = {}
    with adapter("pose.rou.xml", output_dir=tmp_path, watch=("T",)) as sumo:
        assert sumo.step_length == pytest.approx(0.05)
        first = sumo.step()
        truck = first.vehicles["T"]
        assert (truck.length, truck.width, truck.vclass) == (TRUCK_LENGTH, TRUCK_WIDTH, "truck")
        x0, y0, _ = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        assert sumo.controlled == {"T"}
        for k in range(1, 201):
            x, y, psi, v = _straight_pose(k, x0, y0)
            sumo.push_pose("T", x, y, psi, v, COG_TO_FRONT)
            step = sumo.step()
            t = step.time
            got = step.vehicles["T"]
            gx, gy, gpsi = sumo_to_cog(got.x, got.y, got.angle, COG_TO_FRONT)
            assert math.hypot(gx - x, gy - y) < 0.01, k
            assert abs(math.degrees(math.remainder(gpsi - psi, math.tau))) < 0.01, k
            assert abs(got.speed - v) < 1e-6, k
            assert got.lane_id == "highway_1" and got.on_road
            pushed[round(t, 2)] = (*cog_to_sumo(x, y, psi, COG_TO_FRONT), v)
    fcd = read_fcd(tmp_path)
    assert sumo.fcd_written == "platoon" and set(fcd["id"]) == {"T"}  # the watched truck only
    seen = 0
    for r in fcd.itertuples():
        t = round(r.t, 2)
        if t not in pushed:
            continue
        xf, yf, angle, v = pushed[t]
        assert math.hypot(r.x - xf, r.y - yf) < 1e-6  # the parquet's x, y: full precision
        assert angle_diff(r.angle, angle) < 1e-4  # float32
        assert abs(r.speed - v) < 1e-5
        seen += 1
    assert seen == 200
    for name in ("tripinfo.xml", "summary.xml"):
        assert (tmp_path / name).stat().st_size > 0
    print(f"checked {seen} poses")


def test_speed_is_the_pushed_one_not_the_distance_moved() -> None:
    """SUMO reports the set speed, even if the pose moved by a different distance."""
    with adapter("pose.rou.xml") as sumo:
        truck = sumo.step().vehicles["T"]
        x, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k, v in enumerate((20.0, 22.0, 25.0, 5.0, 0.0, -1e-9), start=1):
            sumo.push_pose("T", x + k, y, psi, v, COG_TO_FRONT)
            got = sumo.step().vehicles["T"]
            assert got.speed == pytest.approx(max(v, 0.0), abs=1e-9)
            assert got.x == pytest.approx(x + k + COG_TO_FRONT, abs=1e-9)
        # not pushed any more: SUMO holds the last set speed (no jump, no own driving)
        before = sumo.step().vehicles["T"]
        assert before.speed == pytest.approx(0.0, abs=1e-9)


def test_pushed_off_the_road_and_back() -> None:
    with adapter("pose.rou.xml") as sumo:
        truck = sumo.step().vehicles["T"]
        x, _, _ = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        sumo.push_pose("T", x + 1.0, -30.0, 0.0, 20.0, COG_TO_FRONT)  # 24 m right of the road
        off = sumo.step().vehicles["T"]
        assert not off.on_road and off.lane_index == -1 and off.lane_id == ""
        assert math.isnan(off.lane_position) and math.isnan(off.lateral_offset)
        assert (off.x, off.y) == pytest.approx((x + 1.0 + COG_TO_FRONT, -30.0))
        sumo.push_pose("T", x + 2.0, -4.0, 0.0, 20.0, COG_TO_FRONT)
        back = sumo.step().vehicles["T"]
        assert back.on_road and back.lane_index == 0
        assert back.lateral_offset == pytest.approx(-0.25, abs=1e-9)


def test_release_hands_the_truck_back_to_sumo() -> None:
    with adapter("pose.rou.xml") as sumo:
        truck = sumo.step().vehicles["T"]
        x, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k in range(1, 5):
            sumo.push_pose("T", x + k, y, psi, 20.0, COG_TO_FRONT)
            sumo.step()
        sumo.release("T")
        assert sumo.controlled == frozenset()
        speeds = [sumo.step().vehicles["T"].speed for _ in range(40)]
        assert speeds[-1] > speeds[0] + 1.0  # SUMO's own driver accelerates towards maxSpeed


def test_a_platoon_colour_is_set_and_the_own_colour_given_back() -> None:
    """``--gui`` colours a platoon's vehicles; a vehicle that leaves its platoon gets its own."""
    with adapter("pose.rou.xml") as sumo:
        sumo.step()
        api = sumo._api  # what SUMO holds (no adapter method reads it)
        own = tuple(api.vehicle.getColor("T"))
        sumo.set_colour("T", (31, 119, 180, 255))
        sumo.step()
        assert tuple(api.vehicle.getColor("T")) == (31, 119, 180, 255)
        sumo.set_colour("T", (255, 127, 14, 255))  # another platoon: its own colour still kept
        sumo.set_colour("T", None)
        sumo.step()
        assert tuple(api.vehicle.getColor("T")) == own
        sumo.set_colour("gone", (1, 2, 3, 255))  # not (or no longer) in SUMO: left alone


def test_traci_backend_runs_the_same_code() -> None:
    """The GUI's code path (traci over a socket), with the plain ``sumo`` binary."""
    with adapter("pose.rou.xml", backend="traci", watch=("T",)) as sumo:
        truck = sumo.step().vehicles["T"]
        x, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k in range(1, 11):
            sumo.push_pose("T", x + k, y, psi, 20.0, COG_TO_FRONT)
            step = sumo.step()
            got = step.vehicles["T"]
            assert got.x == pytest.approx(x + k + COG_TO_FRONT, abs=1e-9)
        assert step.leaders == {"T": sumo.leader("T", sumo.look_ahead)} and step.routes["T"]


# ---------------------------------------------------------------- (c) sublane model
def _bodies_overlap(truck: VehicleReading, car: VehicleReading) -> bool:
    """Whether two vehicles driving along +x overlap (rectangles behind their front bumpers)."""
    along = car.x > truck.x - truck.length and car.x - car.length < truck.x
    across = abs(car.y - truck.y) < 0.5 * (truck.width + car.width)
    return along and across


@dataclass
class _BetweenLanes:
    """What happened while T drove on the line between lanes 0 and 1."""

    lanes_of_t: set[int] = field(default_factory=set)  # the lanes SUMO filed T on
    overlap: bool = False  # a car's body overlapped T's
    collisions: int = 0
    r_passed: bool = False  # R (behind T in lane 0) got ahead of it in lane 0
    r_led_by_t: int = 0  # steps in which R's leader was T
    l_alongside_y: list[float] = field(default_factory=list)  # L's y while beside T


def _run_between_lanes(extra_args: tuple[str, ...] = ()) -> _BetweenLanes:
    """Push T along the line between lanes 0 and 1 at 20 m/s for 40 s; R and L come from behind."""
    y_line = 0.5 * (LANE_Y[0] + LANE_Y[1])
    out = _BetweenLanes()
    with adapter("sublane.rou.xml", extra_args=extra_args) as sumo:
        truck = sumo.step().vehicles["T"]
        x, _, _ = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k in range(1, 801):
            sumo.push_pose("T", x + k * 1.0, y_line, 0.0, 20.0, COG_TO_FRONT)
            step = sumo.step()
            t = step.vehicles["T"]
            out.lanes_of_t.add(t.lane_index)
            out.collisions += len(step.collisions)
            for cid in ("R", "L"):
                car = step.vehicles.get(cid)
                if car is None:
                    continue
                out.overlap = out.overlap or _bodies_overlap(t, car)
                if cid == "L" and car.x > t.x - t.length and car.x - car.length < t.x:
                    out.l_alongside_y.append(car.y)
            r = step.vehicles.get("R")
            if r is not None and r.lane_index == 0:
                out.r_passed = out.r_passed or r.x - CAR_LENGTH > t.x
                lead = sumo.leader("R", 200.0)
                out.r_led_by_t += lead is not None and lead[0] == "T"
    return out


def test_truck_between_lanes_is_seen_in_both_lanes() -> None:
    run = _run_between_lanes()
    # SUMO files the truck on lane 0 (its front bumper is on the line, offset +1.875) ...
    assert run.lanes_of_t == {0}
    # ... the car behind it in lane 0 follows it and does not pass (no overtaking on the right) ...
    assert not run.r_passed
    assert run.r_led_by_t > 100
    # ... and the car in lane 1 sees it there too: it never drives through the truck's body but
    # passes it on the left, shifted away from its lane's centre to keep a lateral clearance
    assert not run.overlap
    assert run.l_alongside_y
    truck_left_side = 0.5 * (LANE_Y[0] + LANE_Y[1]) + 0.5 * TRUCK_WIDTH
    assert min(run.l_alongside_y) - 0.5 * CAR_WIDTH > truck_left_side
    assert min(run.l_alongside_y) > LANE_Y[1] + 0.3
    assert run.collisions == 0


def test_without_the_sublane_model_the_other_lane_drives_through_the_truck() -> None:
    """DESIGN.md §3: without ``--lateral-resolution`` SUMO keeps the truck on one lane only."""
    run = _run_between_lanes(extra_args=("--lateral-resolution", "-1"))
    assert run.overlap  # a car occupied the truck's footprint ...
    assert run.l_alongside_y
    assert max(abs(y - LANE_Y[1]) for y in run.l_alongside_y) < 1e-9  # L did not move aside
    assert run.collisions == 0  # ... and SUMO did not notice


@dataclass
class _LaneChange:
    """T pushed from lane 1 to lane 2 over 4 s: per step SUMO's lane, offset and shadow lane."""

    lanes: list[int] = field(default_factory=list)
    offsets: list[float] = field(default_factory=list)
    shadows: list[str] = field(default_factory=list)
    f_max_speed: float = 0.0  # the car coming from behind in lane 2
    fixes: int = 0


def _push_lane_change(sync: bool, extra_args: tuple[str, ...] = ()) -> _LaneChange:
    out = _LaneChange()
    with adapter("lane_change.rou.xml", sync_shadow_lanes=sync, extra_args=extra_args) as sumo:
        truck = sumo.step().vehicles["T"]
        x, _, _ = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k in range(1, 161):
            y = LANE_Y[1] + (LANE_Y[2] - LANE_Y[1]) * min(1.0, max(0, k - 20) / 80)
            sumo.push_pose("T", x + k * 1.0, y, 0.0, 20.0, COG_TO_FRONT)
            step = sumo.step()
            t = step.vehicles["T"]
            assert (t.x, t.y) == pytest.approx((x + k + COG_TO_FRONT, y), abs=1e-9)  # untouched
            out.lanes.append(t.lane_index)
            out.offsets.append(t.lateral_offset)
            out.shadows.append(sumo.shadow_lane("T"))
            out.f_max_speed = max(out.f_max_speed, step.vehicles["F"].speed)
        out.fixes = sumo.shadow_fixes
    return out


def _overlaps_neighbour(offset: float) -> bool:
    return abs(offset) + 0.5 * TRUCK_WIDTH > 0.5 * 3.75 + 1e-9


def test_truck_moving_sideways_is_seen_by_the_lane_it_enters() -> None:
    """With ``sync_shadow_lanes`` SUMO's shadow lane follows the truck's body, one step late."""
    run = _push_lane_change(sync=True)
    assert run.fixes == 2  # entering lane 2 while on lane 1, and leaving lane 1 while on lane 2
    for k in range(1, len(run.lanes)):
        lane, offset = run.lanes[k - 1], run.offsets[k - 1]  # the state the correction saw
        if run.lanes[k] != lane:
            continue  # SUMO filed it on the other lane: it sets the shadow itself
        expected = (
            f"highway_{lane + (1 if offset > 0 else -1)}" if _overlaps_neighbour(offset) else ""
        )
        assert run.shadows[k] == expected, k
    assert run.lanes[0] == 1 and run.lanes[-1] == 2 and run.shadows[-1] == ""


def test_without_the_correction_sumo_misses_the_first_half_of_a_pushed_lane_change() -> None:
    """SUMO alone: no shadow lane while the front is still on lane 1, a stale one afterwards."""
    run = _push_lane_change(sync=False)
    assert run.fixes == 0
    first_half = [i for i, (lane, off) in enumerate(zip(run.lanes, run.offsets, strict=True))
                  if lane == 1 and _overlaps_neighbour(off)]  # fmt: skip
    assert first_half and all(run.shadows[i] == "" for i in first_half)
    assert run.lanes[-1] == 2 and run.offsets[-1] == pytest.approx(0.0, abs=1e-9)
    assert run.shadows[-1] == "highway_1"  # a phantom on the lane the truck left
    synced = _push_lane_change(sync=True)
    assert synced.f_max_speed < run.f_max_speed - 0.5  # F saw the truck coming and slowed earlier


def test_the_continuous_lane_change_model_is_no_substitute_for_the_sublane_model() -> None:
    """``--lanechange.duration`` without the sublane model (SUMO is much faster so) keeps the
    pushed position, but files the truck on the lane it enters only once its front is there, and
    keeps a phantom on the lane it left to the end: F in the target lane sees it late."""
    run = _push_lane_change(
        sync=True, extra_args=("--lateral-resolution", "-1", "--lanechange.duration", "3")
    )  # (the pushed x, y are checked in every step)
    assert run.fixes == 0  # the correction needs the sublane model
    on_1 = [i for i, lane in enumerate(run.lanes) if lane == 1]
    assert on_1 and all(run.shadows[i] == "" for i in on_1)  # invisible to lane 2 till then
    assert run.lanes[-1] == 2 and run.shadows[-1] == "highway_1"  # the phantom
    synced = _push_lane_change(sync=True)
    assert synced.f_max_speed < run.f_max_speed - 0.5


# ---------------------------------------------------------------- the curved road
def test_push_along_the_curved_road() -> None:
    """Poses from ``Road.to_xy`` on lane 1: SUMO keeps the truck on lane 1 through the arc, and
    a SUMO-driven car maps back to its lane's offset with psi_rel ~ 0."""
    road = Road.from_net(NETWORKS / "curved_highway.net.xml", ["approach", "arc", "exit"])
    offsets = road.lane_offsets()
    edges: list[str] = []
    worst_lat = worst_car_d = worst_car_psi = 0.0
    with SumoAdapter(DATA / "curved.sumocfg") as sumo:
        truck = sumo.step().vehicles["T"]
        x, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        s = road.to_road(x, y, psi).s
        sumo.take_over("T")
        v = 30.0
        while s < road.length - 30.0:
            s += v * 0.05
            xc, yc, heading = road.to_xy(s, offsets[1])
            sumo.push_pose("T", xc, yc, heading, v, COG_TO_FRONT)
            step = sumo.step()
            t = step.vehicles["T"]
            assert t.lane_index == 1
            if not edges or edges[-1] != t.edge_id:
                edges.append(t.edge_id)
            worst_lat = max(worst_lat, abs(t.lateral_offset))
            car = step.vehicles.get("C")
            on_centre = car is not None and abs(car.lateral_offset) < 1e-3  # not changing lanes
            if (
                car is not None
                and on_centre
                and car.lane_id.startswith(("approach", "arc_", "exit"))
            ):
                cx, cy, cpsi = sumo_to_cog(car.x, car.y, car.angle, 0.5 * CAR_LENGTH)
                pose = road.to_road(cx, cy, cpsi)
                worst_car_d = max(worst_car_d, abs(pose.d - offsets[car.lane_index]))
                worst_car_psi = max(worst_car_psi, abs(pose.psi_rel))
    assert [e for e in edges if not e.startswith(":")] == ["approach", "arc", "exit"]
    # SUMO's lane polyline vs the road's smooth curve: the fit's tolerance at the vertices, the
    # chord's sagitta L^2 / 8R between them (road.py); the arc is drawn every 20 m on R = 500 m
    chord, r_min = build.CURVE_VERTEX_SPACING, build.CURVE_RADIUS - build.LANE_WIDTH
    sagitta = chord**2 / (8.0 * r_min)  # 0.10 m
    assert worst_lat < FIT_TOLERANCE + sagitta
    assert worst_car_d < FIT_TOLERANCE + sagitta + 0.01  # SUMO's car drives the chords
    assert worst_car_psi < 0.5 * chord / r_min + 0.004  # a chord's heading: half its turn off


# ---------------------------------------------------------------- (d) neighbours
def test_lane_neighbours_and_leader() -> None:
    """The watched vehicles' leaders as SUMO has them; the lane changer's neighbours that the
    loop finds in road coordinates are those of SUMO's ``getNeighbors``, at the same gaps."""
    from controllers.coordinator import RoadState, lane_neighbours

    with adapter("neighbours.rou.xml", watch=("T", "B")) as sumo:
        step = sumo.step()
        truck = step.vehicles["T"]
        x, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        for k in range(1, 21):
            sumo.push_pose("T", x + k * 1.0, y, psi, 20.0, COG_TO_FRONT)
            step = sumo.step()
        v = step.vehicles

        def road(r: VehicleReading) -> RoadState:  # the straight road: s = x, d = y
            return RoadState(s=r.x - 0.5 * r.length, d=r.y, psi=0.0, v_x=r.speed,
                             length=r.length, width=r.width)  # fmt: skip

        others = {vid: road(r) for vid, r in v.items() if vid != "T"}
        lanes = [LANE_Y[j] for j in range(3)]
        for left, lane in ((True, 2), (False, 0)):
            api = sumo._require()
            side = 0 if left else 1
            sumo_lead = min(api.vehicle.getNeighbors("T", side | 2), key=lambda p: p[1])
            ours = lane_neighbours(road(v["T"]), others, lanes, lane)[0]
            assert ours is not None and ours.id == sumo_lead[0]
            assert ours.gap == pytest.approx(sumo_lead[1] + 2.5, abs=1e-6)  # + T's minGap
        lead, follow = lane_neighbours(road(v["T"]), others, lanes, 2)
        assert lead is not None and follow is not None
        assert lead.id == "A" and follow.id == "B"
        assert lead.gap == pytest.approx(v["A"].x - CAR_LENGTH - v["T"].x, abs=1e-6)
        assert follow.gap == pytest.approx(v["T"].x - TRUCK_LENGTH - v["B"].x, abs=1e-6)
        assert lead.v == pytest.approx(v["A"].speed) and follow.v == pytest.approx(v["B"].speed)
        lead, follow = lane_neighbours(road(v["T"]), others, lanes, 0)
        assert lead is not None and lead.id == "R" and follow is None
        assert step.leaders["T"] is None and set(step.leaders) == {"T", "B"}
        assert step.routes["T"] and step.routes["B"]
        lead_b = step.leaders["B"]
        assert lead_b == sumo.leader("B", sumo.look_ahead)
        assert lead_b is not None and lead_b[0] == "A"
        assert lead_b[1] == pytest.approx(v["A"].x - CAR_LENGTH - v["B"].x, abs=1e-6)


# ---------------------------------------------------------------- (e) arrivals and removals
def test_arrived_and_removed_vehicles() -> None:
    arrived: list[tuple[float, str]] = []
    departed: list[str] = []
    with adapter("arrive.rou.xml") as sumo:
        removed_at = math.nan
        for k in range(80):
            step = sumo.step()
            departed += step.departed
            arrived += [(step.time, vid) for vid in step.arrived]
            for vid in step.arrived:
                assert vid not in step.vehicles
            assert set(step.vehicles) <= set(departed)
            if k == 10:
                sumo.remove("X")
                removed_at = step.time
        assert "K" in step.vehicles and "LATE" in step.vehicles
    ids = [vid for _, vid in arrived]
    assert sorted(ids) == ["E", "X"]  # each once
    assert dict((vid, t) for t, vid in arrived)["X"] == pytest.approx(removed_at + 0.05)
    assert sorted(departed) == ["E", "K", "LATE", "X"]


# ---------------------------------------------------------------- (f) collisions
def test_collision_with_a_stopped_car_is_reported_once() -> None:
    with adapter("collision.rou.xml") as sumo:
        step = sumo.step()
        truck = step.vehicles["T"]
        stop_back = step.vehicles["S"].x - CAR_LENGTH
        _, y, psi = sumo_to_cog(truck.x, truck.y, truck.angle, COG_TO_FRONT)
        sumo.take_over("T")
        # close to 0.5 m behind the car: that is no collision with --collision.mingap-factor 0
        front = truck.x
        while front < stop_back - 0.5 - 1e-9:
            front = min(front + 1.0, stop_back - 0.5)
            sumo.push_pose("T", front - COG_TO_FRONT, y, psi, 20.0, COG_TO_FRONT)
            step = sumo.step()
            assert step.collisions == () and step.active_collisions == ()
        # then into it
        new: list[Collision] = []
        active: list[int] = []
        for _ in range(10):
            front += 0.5
            sumo.push_pose("T", front - COG_TO_FRONT, y, psi, 10.0, COG_TO_FRONT)
            step = sumo.step()
            new += step.collisions
            active.append(len(step.active_collisions))
    assert len(new) == 1
    c = new[0]
    assert (c.collider, c.victim, c.lane) == ("T", "S", "highway_1")
    assert c.type == "collision" and c.time > 0.0
    assert active[0] == 0  # bumpers touching (gap 0) is not yet a collision
    assert active[1] == 1 and sum(active) > 1  # overlapping is; SUMO keeps reporting it


# ---------------------------------------------------------------- (g) one simulation per process
def test_second_adapter_is_refused_and_exceptions_close_sumo() -> None:
    with adapter("pose.rou.xml") as sumo:
        sumo.step()
        with pytest.raises(SimulationError, match="already running"):
            with adapter("pose.rou.xml"):
                pass
        assert sumo.running and sumo.step().time == pytest.approx(0.05)  # the first one goes on
    assert not sumo.running
    with pytest.raises(RuntimeError, match="boom"):
        with adapter("pose.rou.xml") as sumo:
            sumo.step()
            raise RuntimeError("boom")
    assert not sumo.running
    with pytest.raises(SimulationError, match="not running"):
        sumo.step()
    with adapter("pose.rou.xml") as again:  # a new one starts from t = 0
        step: WorldStep = again.step()
        assert step.time == pytest.approx(0.0)
        assert step.departed == ("T", "C0", "C2")


def test_finished_at_the_end_time_and_gui_binary() -> None:
    with adapter("pose.rou.xml", end=0.5) as sumo:
        times, done = [], []
        for _ in range(12):
            step = sumo.step()
            times.append(step.time)
            done.append(step.finished)
            if step.finished:
                break
    assert times == pytest.approx([0.05 * k for k in range(10)])  # the states at 0, ..., 0.45
    assert done == [False] * 9 + [True]
    assert sa.sumo_binary(gui=True).exists()
    assert SumoAdapter(CFG, gui=True).command()[0].endswith("sumo-gui")
    with pytest.raises(ValueError, match="traci"):
        SumoAdapter(CFG, gui=True, backend="libsumo")


def test_step_after_a_sumo_error_is_a_simulation_error() -> None:
    with adapter("pose.rou.xml") as sumo:
        sumo.step()
        with pytest.raises(SimulationError, match="nobody"):
            sumo.take_over("nobody")
        with pytest.raises(SimulationError, match="nobody"):
            sumo.push_pose("nobody", 0.0, 0.0, 0.0, 1.0, 1.0)


def test_the_seed_sumo_runs_with_is_known(tmp_path: Path) -> None:
    """``seed_used``: the caller's seed, else the configuration's, else None if SUMO draws one."""
    with adapter("pose.rou.xml", seed=7) as sumo:
        assert sumo.seed_used == 7
    root = ET.parse(CFG).getroot()  # the same configuration with absolute paths and a seed
    for el in root.iter():
        if el.tag.endswith("-file") or el.tag.endswith("-files"):
            el.set("value", str((CFG.parent / el.get("value", "")).resolve()))
    ET.SubElement(ET.SubElement(root, "random_number"), "seed", value="31")
    seeded = tmp_path / "seeded.sumocfg"
    ET.ElementTree(root).write(seeded)
    with SumoAdapter(seeded) as sumo:
        assert sumo.seed_used == 31
    with SumoAdapter(seeded, seed=5) as sumo:
        assert sumo.seed_used == 5
    with adapter("pose.rou.xml", extra_args=("--random", "true")) as sumo:
        assert sumo.seed_used is None


_TWO_PLATOONS = """
import shutil, sys
from pathlib import Path
from platoon_cosim.outputs import read_fcd
from platoon_cosim.sumo_adapter import SumoAdapter
cfg, tmp = Path(sys.argv[1]), Path(sys.argv[2])
for i, watch in enumerate([("V0", "V1"), ("V2", "V3"), ("V1", "V0")]):
    with SumoAdapter(cfg, seed=1, end=2.0, output_dir=tmp / str(i), watch=watch) as sumo:
        while not sumo.step().finished:
            pass
    print(sumo.fcd_written, ",".join(sorted(set(read_fcd(tmp / str(i))["id"]))))
"""


def test_a_second_platoon_in_one_process_loses_no_fcd(tmp_path: Path) -> None:
    """libsumo keeps a process's first fcd vehicle list: a later platoon gets every vehicle."""
    import subprocess
    import sys

    cfg = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "cut_in_constant_speed"
    proc = subprocess.run(
        [sys.executable, "-c", _TWO_PLATOONS, str(cfg / "scenario.sumocfg"), str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    first, second, third = (line.split() for line in proc.stdout.splitlines()[-3:])
    assert first == ["platoon", "V0,V1"]
    assert second[0] == "all" and {"V2", "V3"} <= set(second[1].split(","))
    assert len(second[1].split(",")) > 4  # the background too
    assert third == ["platoon", "V0,V1"]  # the same platoon again: as asked
    assert "holds every vehicle" in proc.stderr
