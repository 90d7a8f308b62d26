"""The bundled ``corridor`` (issue #20), shortened: platoons form from traffic in SUMO.

An 11 km motorway with two on- and two off-ramps and two arcs drawn every 20 m
(``sumo_scenarios/_networks/build.py``), 1500 veh/h per lane, 15 % trucks of the vType
``hgv``, half of them platoon-capable (``[formation]``, no vehicle id in ``platoon.toml``). The
test runs its first 320 s (the whole run is 600 s) with the suite's seed 1 and checks what a
traffic engineer would look at first: platoons formed, joins at the rear and from the next
lane (one of them completed), a member leaving at its exit, manoeuvres of different platoons at the same time, and the
platoon trucks' safety and envelope.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from test_cosim import run_cli
from variants import Run, envelope_problems

from platoon_cosim.scenario import load_scenario

CORRIDOR = Path(__file__).resolve().parent.parent / "sumo_scenarios" / "corridor"
END = 320.0  # [s]: its first leader that takes its exit hands its platoon over at 308 s


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> Run:
    out = tmp_path_factory.mktemp("corridor") / "out"
    return Run(None, out, run_cli(CORRIDOR, out, END))


def reasons(run: Run, prefix: str) -> list[tuple[float, str, str, str]]:
    ev = run.events
    hits = ev[ev["reason"].str.startswith(prefix)]
    return list(zip(hits["t"], hits["vehicle"], hits["reason"], hits["platoon"], strict=True))


def test_the_corridor_is_platoons_from_traffic():
    s = load_scenario(CORRIDOR)
    assert s.platoons == () and s.formation is not None
    assert s.formation.types == {"hgv"} and s.formation.penetration == 0.5
    assert "leader" not in (CORRIDOR / "platoon.toml").read_text()  # no vehicle ids
    assert s.road is not None and s.road.length > 10_000.0
    net = (CORRIDOR / "highway.net.xml").read_text()
    for edge in ("onramp_1", "onramp_2", "offramp_1", "offramp_2"):
        assert f'<edge id="{edge}"' in net


def test_platoons_form_join_and_leave(corridor):
    f = corridor.summary["formation"]
    assert f["capable_trucks"] >= 30  # README: 39
    assert f["platoons_formed"] >= 3, f  # README: 4
    assert f["joins_completed"] >= 3, f  # README: 4 rear joins done in 5-10 s, 1 cut-in in 12.5 s
    # a rear join from within look_ahead (200 m) closes at up to catch_up_margin (3 m/s)
    assert f["join_time_s"]["max"] < 200.0 / 3.0, f  # README: 5-10 s
    # cut-in joins from the next lane are requested; each ends completed or handed back
    asked = reasons(corridor, "join requested:")
    assert len(asked) >= 1
    ended = {v for _, v, _, _ in reasons(corridor, "join aborted:")}
    ended |= {v for _, v, _, _ in reasons(corridor, "join complete:")}
    # (within manoeuvre_timeout, 60 s: one requested later may still run at the end)
    assert {v for t, v, _, _ in asked if t < END - 60.0} <= ended
    # a member whose exit comes leaves its platoon for it (by a cut-out, or handed to SUMO)
    left = reasons(corridor, "left:") + [
        r for r in reasons(corridor, "cut-out complete:") if "offramp" in r[2]
    ]
    assert left, corridor.events.to_string()
    assert reasons(corridor, "handed over:")  # a leader that took its exit
    assert f["share_km_in_platoon"] == pytest.approx(0.27, abs=0.05)  # README: 27 %
    assert f["catch_ups"] == 0  # off by default (README, "Catch-up")


def test_a_cut_in_join_completes(corridor):
    """A truck in the next lane joins a platoon by the paper's cut-in, to its end: gap
    generation, the lane change, vehicle-following, ``join complete:`` (README: the third of
    one truck's requests; held 2 s behind a car in its own lane, it changes lanes behind the
    platoon's rear slot and closes up there)."""
    asked = {v for _, v, _, _ in reasons(corridor, "join requested:")}
    done = {v for _, v, _, _ in reasons(corridor, "join complete:")} & asked
    assert done, reasons(corridor, "join")
    ev = corridor.events
    for vid in done:
        phases = ev[(ev["vehicle"] == vid) & (ev["from_phase"] != ev["to_phase"])]
        assert ["gap-generation", "lane-changing", "vehicle-following"] == list(phases["to_phase"])[
            -3:
        ], phases.to_string()
    assert corridor.summary["formation"]["joins_cut_in"] >= 1


def test_manoeuvres_of_different_platoons_at_the_same_time(corridor):
    """A platoon's manoeuvres: the paper's (its phases other than vehicle-following) and its
    joins (from ``joined:``, ``join requested:`` or ``merged:`` to ``join complete:`` or
    ``join aborted:``),
    each of which makes the platoon busy (Remark 2, one at a time). Two platoons' overlap."""
    ts = corridor.ts
    busy = ts[ts["phase"] != "vehicle-following"].groupby("platoon")["t"].agg(["min", "max"])
    spans = [(p, r["min"], r["max"]) for p, r in busy.iterrows()]
    started: dict[str, tuple[float, str]] = {}
    for t, vid, reason, platoon in reasons(corridor, ""):
        if reason.startswith(("joined:", "join requested:", "merged:")):
            started[vid] = (t, platoon)
        elif vid in started and reason.startswith(("join complete:", "join aborted:")):
            t0, p = started.pop(vid)
            spans.append((p, t0, t))
    spans += [(p, t0, END) for t0, p in started.values()]  # still joining at the end
    overlap = [(a, b) for i, a in enumerate(spans) for b in spans[i + 1:]
               if a[0] != b[0] and a[2] > b[1] and b[2] > a[1]]  # fmt: skip
    assert overlap, spans


def test_no_collision_and_the_envelope(corridor):
    s = corridor.summary
    assert s["collisions_platoon"] == 0, s["collisions"]
    assert s["min_gap_m"] >= 2.0  # README: 18.4 m
    # collision avoidance may brake beyond the normal envelope (cars squeeze into the gaps of
    # dense traffic): allowed, as events; the rest of the envelope holds
    assert not envelope_problems(s, emergency_braking=True), envelope_problems(s)
    assert s["envelope"]["events"]["emergency_braking"] <= 2  # README: none
    assert s["fallbacks"] == 0
