"""``platoon_cosim.traffic``: the figures of a real, short SUMO run against hand computations.

The run: ``sumo_scenarios/cut_in_constant_speed`` copied into a temporary folder, its end
shortened to 30 s and its background flows given ``arrivalPos="400"`` (so that background
trips finish within the run; the bundled scenario is not touched), run headless through
``SumoAdapter(..., study_outputs=True)`` with SUMO driving every vehicle, the four trucks
held at 20 m/s in their lanes (``take_over`` and ``set_speed``: no push, SUMO moves them). The drag-reduction function is tested on synthetic time series
with a synthetic curve (its numbers are test values, not published ones).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from controllers.vehicle import VehicleParams
from platoon_cosim.errors import SimulationError
from platoon_cosim.outputs import read_fcd
from platoon_cosim.sumo_adapter import SumoAdapter
from platoon_cosim.traffic import (
    DragReductionCurve,
    drag_energy,
    edge_metrics,
    read_tripinfo,
    traffic_metrics,
)

ROOT = Path(__file__).resolve().parent.parent / "sumo_scenarios"
PLATOON = {"V0", "V1", "V2", "V3"}  # leader, members and the cut-in truck of the scenario
TRUCK_CLASS = "HBEFA4/RT_gt14-20t_Euro-VI_A-C"  # the class proposed for the 18 t trucks
SUMO_TRUCK_DEFAULT = "HBEFA4/RT_le7.5t_Euro-VI_A-C"  # SUMO 1.28's default for vClass truck
SUMO_CAR_DEFAULT = "HBEFA4/PC_petrol_Euro-4"  # and for vClass passenger
END = 30.0  # [s]
POINT = ("highway", 300.0)  # measurement point (edge, position [m])
STEP = 0.05  # SUMO step of the scenario [s]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("traffic") / "scenario"
    shutil.copytree(ROOT / "cut_in_constant_speed", folder)
    cfg = folder / "scenario.sumocfg"
    cfg.write_text(re.sub(r'<end value="[^"]*"/>', f'<end value="{END}"/>', cfg.read_text()))
    routes = folder / "routes.rou.xml"
    routes.write_text(routes.read_text().replace("<flow ", '<flow arrivalPos="400" '))
    out = folder.parent / "out"
    with SumoAdapter(
        cfg,
        output_dir=out,
        study_outputs=True,
        emission_classes={"leader_truck": SUMO_TRUCK_DEFAULT},  # the bundled: TRUCK_CLASS
    ) as sumo:
        held: set[str] = set()
        while True:
            step = sumo.step()
            for vid in (PLATOON & step.vehicles.keys()) - held:
                sumo.take_over(vid)  # speed mode 0: exactly the speed set, no safe-speed braking
                held.add(vid)
            for vid in held & step.vehicles.keys():
                sumo.set_speed(vid, 20.0)
            if step.finished:
                break
    return out


def _trips(out: Path) -> list[ET.Element]:
    return list(ET.parse(out / "tripinfo.xml").getroot().iter("tripinfo"))


# ---------------------------------------------------------------- SUMO's outputs, by hand
def test_study_outputs_are_written(run: Path) -> None:
    for name in ("tripinfo.xml", "fcd.parquet", "summary.xml", "statistics.xml", "edgedata.xml",
                 "collisions.xml", "emission_classes.json"):  # fmt: skip
        assert (run / name).is_file(), name
    trips = _trips(run)
    assert all(t.find("emissions") is not None for t in trips)  # the device on every vehicle
    assert {t.get("id") for t in trips} >= PLATOON  # the trucks, still running, are listed too


def test_background_trip_figures_against_the_tripinfo(run: Path) -> None:
    m = traffic_metrics(run, platoon_ids=PLATOON)
    bg = [t for t in _trips(run) if t.get("id") not in PLATOON]
    done = [t for t in bg if float(t.get("arrival", "-1")) >= 0.0]
    assert len(done) >= 10 and len(bg) > len(done)  # some arrived, some still running
    assert m["background_vehicles"] == len(bg)
    assert m["background_arrived"] == len(done)
    assert m["background_unfinished"] == len(bg) - len(done)
    assert m["platoon_vehicles"] == len(PLATOON)
    dur = [float(t.get("duration", "")) for t in done]
    loss = [float(t.get("timeLoss", "")) for t in done]
    speed = [float(t.get("routeLength", "")) / d for t, d in zip(done, dur, strict=True)]
    assert m["background_mean_travel_time_s"] == pytest.approx(np.mean(dur))
    assert m["background_mean_time_loss_s"] == pytest.approx(np.mean(loss))
    assert m["background_mean_speed_mps"] == pytest.approx(np.mean(speed))
    assert 20.0 < float(m["background_mean_speed_mps"]) < 40.0  # motorway cars and trucks
    # 400 m at 25-40 m/s
    assert 10.0 < float(m["background_mean_travel_time_s"]) < 25.0


def fcd_distances(out: Path) -> dict[str, float]:
    """Distance driven by each vehicle [m]: its fcd speeds times the step, by hand."""
    dist: dict[str, float] = {}
    for r in read_fcd(out, ("id", "speed")).itertuples():
        dist[r.id] = dist.get(r.id, 0.0) + r.speed * STEP
    return dist


def test_energy_by_group_in_grams(run: Path) -> None:
    m = traffic_metrics(run, platoon_ids=PLATOON)
    dist = fcd_distances(run)
    for group, pick in (
        ("background", lambda i: i not in PLATOON),
        ("platoon", PLATOON.__contains__),
    ):
        trips = [t for t in _trips(run) if pick(t.get("id"))]
        em = [t.find("emissions") for t in trips]
        fuel = sum(float(e.get("fuel_abs", "")) for e in em if e is not None) / 1000.0  # mg -> g
        co2 = sum(float(e.get("CO2_abs", "")) for e in em if e is not None) / 1000.0
        km = sum(dist[t.get("id", "")] for t in trips) / 1000.0
        route_km = sum(float(t.get("routeLength", "")) for t in trips) / 1000.0
        assert km == pytest.approx(route_km, rel=0.01)  # SUMO drives them all: the same
        assert m[f"{group}_fuel_g"] == pytest.approx(fuel)
        assert m[f"{group}_co2_g"] == pytest.approx(co2)
        assert m[f"{group}_distance_km"] == pytest.approx(km)
        assert m[f"{group}_co2_g_per_km"] == pytest.approx(co2 / km)
        assert co2 / fuel == pytest.approx(3.1, abs=0.1)  # CO2 per fuel of petrol and diesel


def test_a_20_mps_truck_emits_what_a_heavy_truck_does(run: Path) -> None:
    """CO2 per km of each truck at 20 m/s in 0.4-1.2 kg/km.

    The range: EU tractor-trailers (40 t) consume 29.9-32.6 l/100 km on the regulatory Long
    Haul cycle (TU Graz for the ICCT, "Comparison of fuel consumption and emissions for
    representative heavy-duty vehicles in Europe", ICCT fact sheet, 2018) and up to 44 l/100 km
    (China, chassis dynamometer; Sharpe & Muncrief, "Literature review: real-world fuel
    consumption of heavy-duty vehicles in the United States, China, and the European Union",
    ICCT white paper, 2015); at 2.64 kg CO2 per litre of diesel, 0.79-1.16 kg/km. An 18 t
    rigid truck needs less, so the lower bound is half the best tractor-trailer's (a judgement,
    not a published figure).
    """
    trucks = [t for t in read_tripinfo(run).itertuples() if t.id in PLATOON]
    dist = fcd_distances(run)
    assert len(trucks) == len(PLATOON)
    for t in trucks:
        assert dist[t.id] == pytest.approx(20.0 * END, rel=0.01)  # 20 m/s all the time
        g_per_km = t.co2_mg / 1000.0 / (dist[t.id] / 1000.0)
        assert 400.0 < g_per_km < 1200.0, (t.id, t.vtype, g_per_km)


def test_emission_classes_are_stated_and_can_be_overridden(run: Path) -> None:
    table = json.loads((run / "emission_classes.json").read_text())
    assert table["platoon_truck"] == {"vclass": "truck", "emission_class": TRUCK_CLASS}
    # the bundled trucks' vTypes give the heavy class; the cars' none: SUMO's default
    assert table["truck"]["emission_class"] == TRUCK_CLASS
    assert table["car"]["emission_class"] == SUMO_CAR_DEFAULT
    # the override at the start (emission_classes=) replaced the leader's by SUMO's default
    assert table["leader_truck"]["emission_class"] == SUMO_TRUCK_DEFAULT
    m = traffic_metrics(run, platoon_ids=PLATOON)
    assert m["platoon_emission_classes"] == f"{TRUCK_CLASS},{SUMO_TRUCK_DEFAULT}"
    assert m["background_emission_classes"] == f"{SUMO_CAR_DEFAULT},{TRUCK_CLASS}"
    stated = traffic_metrics(run, platoon_ids=PLATOON, emission_classes={"leader_truck": "X/y"})
    assert stated["platoon_emission_classes"] == f"{TRUCK_CLASS},X/y"
    # the override changed SUMO's figures: the 7.5 t default emits less than the 14-20 t class
    co2 = read_tripinfo(run).set_index("id")["co2_mg"]  # the same distance: 20 m/s for 30 s
    assert co2["V1"] > 1.2 * co2["V0"]


def test_statistics_and_collisions(run: Path) -> None:
    m = traffic_metrics(run, platoon_ids=PLATOON)
    root = ET.parse(run / "statistics.xml").getroot()
    safety, tele, perf = root.find("safety"), root.find("teleports"), root.find("performance")
    assert safety is not None and tele is not None and perf is not None
    assert m["sim_time_s"] == pytest.approx(END)
    assert m["collisions_total"] == float(safety.get("collisions", ""))
    assert m["emergency_braking_total"] == float(safety.get("emergencyBraking", ""))
    assert m["emergency_stops_total"] == float(safety.get("emergencyStops", ""))
    assert m["teleports_total"] == float(tele.get("total", ""))
    n = len(list(ET.parse(run / "collisions.xml").getroot().iter("collision")))
    assert m["collisions_background"] + m["collisions_platoon"] <= n


def test_throughput_past_the_measurement_point(run: Path) -> None:
    m = traffic_metrics(run, platoon_ids=PLATOON, measurement_edge=POINT[0],
                        measurement_pos=POINT[1])  # fmt: skip
    # by hand: a background vehicle passes if it was seen before the point and later beyond it
    # (or it arrived: its arrival position, 400 m, is beyond the point)
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    for r in read_fcd(run, ("id", "pos")).itertuples():
        if r.id not in PLATOON:
            first.setdefault(r.id, r.pos)
            last[r.id] = r.pos
    arrived = {t.get("id") for t in _trips(run) if float(t.get("arrival", "-1")) >= 0.0}
    passed = [v for v in first if first[v] < POINT[1] and (last[v] >= POINT[1] or v in arrived)]
    assert len(passed) > 10
    assert m["background_passed"] == len(passed)
    assert m["background_throughput_veh_per_h"] == pytest.approx(len(passed) / (END / 3600.0))
    with pytest.raises(ValueError, match="measurement_pos"):
        traffic_metrics(run, platoon_ids=PLATOON, measurement_edge="highway")
    assert math.isnan(float(traffic_metrics(run, platoon_ids=PLATOON)["background_passed"]))


def test_edge_metrics_against_the_edgedata_and_the_fcd(run: Path) -> None:
    edges = edge_metrics(run)
    assert list(edges["edge"]) == ["highway"]
    row = edges.iloc[0]
    assert (row["begin_s"], row["end_s"]) == (0.0, END)  # one interval: the whole run
    el = next(ET.parse(run / "edgedata.xml").getroot().iter("edge"))
    assert row["density_veh_per_km"] == float(el.get("density", ""))
    assert row["speed_mps"] == float(el.get("speed", ""))
    # vehicle seconds on the edge: one fcd record per vehicle and step (all vehicles)
    records = len(read_fcd(run, ("id",)))
    assert row["sampled_s"] == pytest.approx(records * STEP, rel=0.01)
    # density [veh/km] = vehicle seconds / (edge length [km] x period [s])
    assert row["density_veh_per_km"] == pytest.approx(records * STEP / (6.0 * END), rel=0.01)
    # Edie's flow = density x speed
    flow = row["density_veh_per_km"] * row["speed_mps"] * 3.6
    assert row["flow_veh_per_h"] == pytest.approx(flow, rel=0.01)


def test_missing_outputs_say_how_to_get_them(tmp_path: Path) -> None:
    with pytest.raises(SimulationError, match="study_outputs=True"):
        traffic_metrics(tmp_path, platoon_ids=PLATOON)


# ---------------------------------------------------------------- drag reduction, synthetic
#: Synthetic test curve (NOT published numbers): trailing, lead and middle positions.
CURVE = DragReductionCurve(
    following=((5.0, 0.40), (10.0, 0.30), (20.0, 0.20), (40.0, 0.05)),
    leading=((5.0, 0.10), (10.0, 0.05), (20.0, 0.02)),
    source="synthetic test values",
)
TRUCK = VehicleParams.default_truck()
V = 20.0  # [m/s]
T = 10.0  # [s]
E_ALONE = 0.5 * TRUCK.rho_air * TRUCK.c_d_A * V**3 * T / 1000.0  # [kJ] (259.2 kJ)


def series(gaps: dict[str, tuple[str, float]], n: int = int(T / STEP) + 1) -> pd.DataFrame:
    """Trucks at V for T: ``{vehicle: (predecessor, gap)}`` (gap NaN: none)."""
    t = np.arange(n) * STEP
    return pd.concat(
        [pd.DataFrame({"t": t, "vehicle": vid, "v_x": V, "gap": gap, "predecessor": pred})
         for vid, (pred, gap) in gaps.items()],
        ignore_index=True,
    )  # fmt: skip


def test_no_gap_no_saving() -> None:
    out = drag_energy(series({"A": ("", math.nan)}), TRUCK, CURVE)
    assert out["A"]["drag_energy_kj"] == pytest.approx(E_ALONE)
    assert out["A"]["drag_saved_kj"] == 0.0 and out["A"]["drag_saved_share"] == 0.0
    assert out["A"]["drafting_time_s"] == 0.0


def test_a_truck_at_10_m_gets_the_curves_value_and_its_leader_too() -> None:
    out = drag_energy(series({"A": ("V0", math.nan), "B": ("A", 10.0)}), TRUCK, CURVE)
    assert out["B"]["drag_saved_share"] == pytest.approx(0.30)  # following at 10 m
    assert out["A"]["drag_saved_share"] == pytest.approx(0.05)  # leading, follower at 10 m
    assert out["B"]["drag_energy_reduced_kj"] == pytest.approx(0.70 * E_ALONE)
    assert out["all"]["drag_energy_kj"] == pytest.approx(2 * E_ALONE)
    assert out["all"]["drag_saved_kj"] == pytest.approx(0.35 * E_ALONE)
    assert out["B"]["drafting_time_s"] == pytest.approx(T)


def test_middle_truck_interpolation_and_the_table_ends() -> None:
    ts = series({"A": ("", math.nan), "B": ("A", 7.5), "C": ("B", 30.0)})
    out = drag_energy(ts, TRUCK, CURVE)
    r_b_front = 0.35  # interpolated between 5 m (0.40) and 10 m (0.30)
    r_b_rear = 0.0  # the follower at 30 m is beyond the leading table (20 m)
    assert out["B"]["drag_saved_share"] == pytest.approx(1 - (1 - r_b_front) * (1 - r_b_rear))
    assert out["C"]["drag_saved_share"] == pytest.approx(0.125)  # between 20 m and 40 m
    assert out["A"]["drag_saved_share"] == pytest.approx(0.075)  # B 7.5 m behind it
    middle = DragReductionCurve(following=CURVE.following, leading=CURVE.leading,
                                middle=((0.0, 0.5), (50.0, 0.5)), source="synthetic")  # fmt: skip
    assert drag_energy(ts, TRUCK, middle)["B"]["drag_saved_share"] == pytest.approx(0.5)
    close = drag_energy(series({"A": ("", math.nan), "B": ("A", 2.0)}), TRUCK, CURVE)
    assert close["B"]["drag_saved_share"] == pytest.approx(0.40)  # below 5 m: the 5 m value
    far = drag_energy(series({"A": ("", math.nan), "B": ("A", 60.0)}), TRUCK, CURVE)
    assert far["B"]["drag_saved_share"] == 0.0  # beyond the table


def test_only_trucks_give_a_slipstream_and_time_jumps_are_not_integrated() -> None:
    ts = series({"B": ("car7", 10.0)})
    assert drag_energy(ts, TRUCK, CURVE, trucks={"A", "B"})["B"]["drag_saved_share"] == 0.0
    assert drag_energy(ts, TRUCK, CURVE)["B"]["drag_saved_share"] == pytest.approx(0.30)
    holed = series({"A": ("", math.nan)})
    holed = holed[(holed["t"] < 2.0) | (holed["t"] > 5.0)]  # 1.95 s, then 5.05 s
    e = drag_energy(holed, TRUCK, CURVE)["A"]["drag_energy_kj"]
    assert e == pytest.approx(E_ALONE * (T - 3.1) / T, rel=1e-9)


def test_drag_next_to_sumos_fuel(run: Path) -> None:
    ts = series({"V1": ("V0", 10.0), "V3": ("V1", 10.0)})
    m = traffic_metrics(run, platoon_ids=PLATOON, timeseries=ts, vehicle=TRUCK, drag_curve=CURVE)
    assert m["platoon_drag_energy_kj"] == pytest.approx(2 * E_ALONE)
    assert m["platoon_drag_saved_share"] == pytest.approx((0.30 + 1 - 0.70 * 0.95) / 2)
    assert m["platoon_fuel_g"] > 0.0  # SUMO's figure stays, unchanged
    assert math.isnan(float(traffic_metrics(run, platoon_ids=PLATOON)["platoon_drag_energy_kj"]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"following": ()}, "at least one"),
        ({"following": ((10.0, 0.3), (5.0, 0.4))}, "increasing"),
        ({"following": ((-1.0, 0.3),)}, "increasing"),
        ({"following": ((5.0, 1.0),)}, r"\[0, 1\)"),
        ({"following": ((5.0, 0.3),), "source": " "}, "where the numbers come from"),
        ({"following": ((5.0, 0.3),), "leading": ((5.0, -0.1),)}, "leading"),
    ],
)
def test_curve_validation(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"source": "synthetic", **kwargs}
    with pytest.raises(ValueError, match=match):
        DragReductionCurve(**args)  # type: ignore[arg-type]


def test_time_series_needs_its_columns() -> None:
    with pytest.raises(ValueError, match="gap"):
        drag_energy(pd.DataFrame({"t": [0.0], "vehicle": ["A"], "v_x": [1.0],
                                  "predecessor": [""]}), TRUCK, CURVE)  # fmt: skip


def test_run_loop_threads_the_study_outputs(tmp_path: Path) -> None:
    """The co-simulation itself (trucks pushed from their plants), 5 s, with study outputs."""
    from platoon_cosim.loop import run_loop
    from platoon_cosim.scenario import load_scenario

    scenario = load_scenario(ROOT / "cut_in_constant_speed" / "scenario.sumocfg")
    out = tmp_path / "out"
    rec = run_loop(scenario, out, end=5.0, seed=1, study_outputs=True)
    assert (out / "statistics.xml").is_file() and (out / "emission_classes.json").is_file()
    ts = rec.timeseries()
    m = traffic_metrics(out, platoon_ids=PLATOON, timeseries=ts,
                        vehicle=scenario.controller.vehicle, drag_curve=CURVE)  # fmt: skip
    assert m["platoon_vehicles"] == len(PLATOON)
    # the pushed trucks drive about 20 m/s: the fcd distance, not tripinfo's routeLength
    assert float(m["platoon_distance_km"]) == pytest.approx(4 * 20.0 * 5.0 / 1000.0, rel=0.05)
    assert 0.0 < float(m["platoon_drag_saved_share"]) < 0.4
    assert float(m["platoon_drag_energy_kj"]) > 0.0 and float(m["platoon_fuel_g"]) > 0.0


def test_the_published_curve_derived_from_nuszkowski_2017() -> None:
    """Air velocity ahead of the trailing truck 8.5/6.5/3.8 % lower at 3.1/4.7/6.3 lengths of a
    10.7 m truck: the drag, as its square, 16.3/12.6/7.5 % lower; a truck 10 m behind another
    gets the first value, one 80 m behind none."""
    from platoon_cosim.traffic import NUSZKOWSKI_2017

    c = NUSZKOWSKI_2017

    assert c.following == ((33.2, 0.1628), (50.3, 0.1258), (67.4, 0.0746))
    assert "doi:10.1177/0954407017703233" in c.source
    r = c.reduction(np.array([10.0, 40.0, 80.0]), np.full(3, np.nan))
    np.testing.assert_allclose(r, [0.1628, 0.1628 + (0.1258 - 0.1628) * (40 - 33.2) / 17.1, 0.0])
