"""Time series, events and timings of a co-simulation run -> pandas; the run's summary.

The column names of ``timeseries.parquet`` and of ``events.csv`` and the keys of
``summary.json`` are a contract (README, "Outputs"): changing one is a deliberate act.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from controllers import decision as fsm
from controllers.dmpc import OuterStatus
from controllers.nmpc import InnerStatus
from platoon_cosim import metrics
from platoon_cosim.outputs import atomic_write_text

if TYPE_CHECKING:
    from controllers.coordinator import RoadState, StepOutput
    from platoon_cosim.scenario import Platoon, PlatoonSpec
    from platoon_cosim.world import WorldStep

#: Columns of ``timeseries.parquet``, one row per controlled vehicle per inner step.
TIMESERIES_COLUMNS = [
    "t", "vehicle", "phase", "predecessor", "lane_target", "x", "y", "psi", "v_x", "v_y",
    "gamma", "F_x", "delta_f", "e_x", "e_y", "e_psi", "v_x_ref", "v_y_ref", "gamma_ref", "gap",
    "outer_solve_s", "inner_solve_s", "fallback", "F_x_applied", "delta_f_applied", "kappa",
    "manoeuvring", "lane_gap", "outer_status", "inner_status", "platoon",
]  # fmt: skip
#: Columns of ``events.csv`` (``platoon``: the platoon the event belongs to, "" for none).
EVENT_COLUMNS = ["t", "vehicle", "from_phase", "to_phase", "reason", "platoon"]
#: The wait a manoeuvre's start event gives (controllers.decision: "after 3.25 s in the queue").
_QUEUE_WAIT = r"after (\d+(?:\.\d+)?) s in the queue"
_QUEUE_WAIT_RE = re.compile(_QUEUE_WAIT)
#: Columns of ``time_space.parquet``: every vehicle on the platoons' road, sampled every
#: :data:`POSITION_SAMPLE_S` (``s`` its centre along the road [m], ``lane`` its road lane,
#: ``v`` [m/s], ``platoon`` the one it belongs to, "" for traffic).
POSITION_COLUMNS = ["t", "vehicle", "s", "lane", "v", "platoon"]
#: How often ``time_space.parquet`` samples the road [s].
POSITION_SAMPLE_S = 1.0
#: How long after the last phase switch the errors count as settled [s].
SETTLE_S = 10.0


class Recorder:
    """Collects one run; :meth:`write` puts the outputs into a folder."""

    def __init__(self, scenario: Platoon, end: float | None) -> None:
        self.scenario = scenario
        self.end = end
        self.rows: list[tuple[Any, ...]] = []
        # per row: the command was collision-avoidance braking (TruckCommand.emergency)
        self.emergency: list[bool] = []
        self.events: list[fsm.Event] = []
        self.event_platoons: list[str] = []  # the platoon of each event ("" for none)
        self.rejected: list[tuple[float, fsm.Request, str]] = []  # (t, request, why)
        self.collisions: list[Any] = []
        # per background vehicle: [sum of its speeds [m/s], number of steps seen]
        self.background: dict[str, list[float]] = {}
        self._platoon = frozenset([*scenario.controlled, *scenario.leaders])
        self.formed: list[PlatoonSpec] = []  # the platoons formed during the run
        self.formation: dict[str, Any] | None = None  # the fleet's figures, with [formation]
        self.sumo_s = 0.0
        self.control_s = 0.0
        self.wall_s = 0.0
        self.sim_time = 0.0
        self.outer_u: dict[str, list[tuple[float, np.ndarray]]] = {}
        self.softened = 0
        self.phases: dict[str, list[str]] = {}  # each platoon's phase at each of its steps
        self.seed: int | None = None  # the seed SUMO ran with (None: drawn by SUMO)
        self.positions: list[tuple[float, str, float, int, float, str]] = []  # POSITION_COLUMNS

    # -- collecting ---------------------------------------------------------------------------
    def add_platoon(self, spec: PlatoonSpec) -> None:
        """A platoon formed during the run (``[formation]``): its figures in ``summary.json``."""
        self.formed.append(spec)
        self.add_platoon_vehicle(spec.leader)

    def add_platoon_vehicle(self, vid: str) -> None:
        """Vehicle ``vid`` is a platoon vehicle from now on (a truck that joined, a new leader)."""
        self._platoon = self._platoon | {vid}
        self.background.pop(vid, None)

    def add_sumo_time(self, s: float) -> None:
        """Account wall time spent in SUMO."""
        self.sumo_s += s

    def add_control_time(self, s: float) -> None:
        """Account wall time spent in the controllers."""
        self.control_s += s

    def event(self, e: fsm.Event, *, platoon: str = "") -> None:
        """Record an event (of ``platoon``, if it belongs to one)."""
        self.events.append(e)
        self.event_platoons.append(platoon)

    def record_world(self, t: float, step: WorldStep) -> None:
        """Record what the world reports at ``t`` (collisions, background traffic)."""
        self.sim_time = t
        self.collisions.extend(step.collisions)
        platoon, background = self._platoon, self.background
        for vid, v in step.vehicles.items():
            if vid not in platoon:
                acc = background.get(vid)
                if acc is None:
                    background[vid] = [v.speed, 1.0]
                else:
                    acc[0] += v.speed
                    acc[1] += 1.0

    def record_positions(self, rows: list[tuple[float, str, float, int, float, str]]) -> None:
        """Add one sample of the road (rows of :data:`POSITION_COLUMNS`)."""
        self.positions.extend(rows)

    def record(
        self,
        t: float,
        out: StepOutput,
        states: Mapping[str, RoadState],
        plants: dict[str, np.ndarray],
        step: WorldStep,
        *,
        platoon: str = "P0",
    ) -> None:
        """One row per controlled truck of ``platoon`` at ``t`` (plant state at ``t``).

        The plant states are those before integrating; the world's figures are
        :meth:`record_world`'s, once per step.
        """
        d = out.decision
        self.phases.setdefault(platoon, []).append(d.phase.value)
        for ev in d.events:
            self.event(ev, platoon=platoon)
        for req, why in d.rejected:
            self.rejected.append((t, req, why))
            self.event(fsm.Event(t, req.vehicle, d.phase.value, d.phase.value,
                                 f"request {req.kind.value} rejected: {why}"),
                       platoon=platoon)  # fmt: skip
        for vid, cmd in out.commands.items():
            a = d.assignments[vid]
            p = plants[vid]
            e = out.errors[vid]
            me, pred = states[vid], states.get(a.predecessor)
            gap = pred.s - me.s - 0.5 * (pred.length + me.length) if pred is not None else math.nan
            outer = cmd.outer
            fallback = cmd.inner.status is InnerStatus.FALLBACK or (
                outer is not None and outer.status is OuterStatus.FALLBACK
            )
            if outer is not None:
                self.outer_u.setdefault(vid, []).append((t, outer.u0.copy()))
                self.softened += outer.status is OuterStatus.SOFTENED
            z = cmd.zeta[0]
            ahead = step.leaders.get(vid)
            lane_gap = ahead[1] if ahead is not None else math.nan
            self.rows.append((
                t, vid, d.phase.value, a.predecessor, a.lane, p[0], p[1], p[2], p[3], p[4], p[5],
                cmd.F_x, cmd.delta_f, e[0], e[1], e[2], z[0], z[1], z[2], gap,
                outer.solve_time_s if outer is not None else math.nan,
                cmd.inner.solve_time_s, fallback, p[6], p[7], me.curvature,  # p[6:8]: the actuators
                vid in out.manoeuvring, lane_gap,
                outer.status.value if outer is not None else "", cmd.inner.status.value, platoon,
            ))  # fmt: skip
            self.emergency.append(cmd.emergency)

    def finish(self, wall_s: float) -> None:
        """Close the run with its wall time."""
        self.wall_s = wall_s

    # -- results -------------------------------------------------------------------------------
    def timeseries(self) -> pd.DataFrame:
        """The time series (columns :data:`TIMESERIES_COLUMNS`)."""
        return pd.DataFrame(self.rows, columns=TIMESERIES_COLUMNS)

    def positions_frame(self) -> pd.DataFrame:
        """The road's samples (columns :data:`POSITION_COLUMNS`)."""
        return pd.DataFrame(self.positions, columns=POSITION_COLUMNS)

    def events_frame(self) -> pd.DataFrame:
        """The events (columns :data:`EVENT_COLUMNS`)."""
        pairs = zip(self.events, self.event_platoons, strict=True)
        rows = [(e.t, e.vehicle, e.from_phase, e.to_phase, e.reason, p) for e, p in pairs]
        return pd.DataFrame(rows, columns=EVENT_COLUMNS)

    def _collision(self, c: Any) -> dict[str, Any]:
        """One collision involving a platoon vehicle, for ``summary.json``."""
        ours = self._platoon
        both = c.collider in ours and c.victim in ours
        return {"t": c.time, "collider": c.collider, "victim": c.victim, "type": c.type,
                "lane": c.lane, "both_platoon": both}  # fmt: skip

    def platoon_collisions(self) -> list[Any]:
        """Collisions that involve a platoon vehicle."""
        ours = self._platoon
        return [c for c in self.collisions if c.collider in ours or c.victim in ours]

    def summary(self) -> dict[str, Any]:
        """The figures of ``summary.json``."""
        ts = self.timeseries()
        outer = self.scenario.controller.outer_loop
        du_min, du_max = outer.increment_bounds()
        violations, worst = 0, 0.0
        for seq in self.outer_u.values():
            u = np.array([s[1] for s in seq])
            if len(u) > 1:
                du = np.diff(u, axis=0)
                violations += int(np.sum(np.any(outer.increment_excess(u) > 1e-7, axis=1)))
                bound = np.where(du >= 0, du_max, -du_min)
                worst = max(worst, float(np.max(np.abs(du) / bound)))
        switches = [e.t for e in self.events if e.from_phase != e.to_phase and e.to_phase]
        settled_from = (max(switches) if switches else 0.0) + SETTLE_S
        settled = ts[ts["t"] >= settled_from]

        def stats(col: str) -> dict[str, float | None]:
            if settled.empty:
                return {"rms": None, "max": None}
            x = settled[col].to_numpy(float)
            return {"rms": float(np.sqrt(np.mean(x**2))), "max": float(np.max(np.abs(x)))}

        def pct(col: str) -> dict[str, float | None]:
            x = ts[col].dropna().to_numpy(float)
            if x.size == 0:
                return {"p50": None, "p99": None, "max": None}
            return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
                    "max": float(np.max(x))}  # fmt: skip

        bg_speeds = [total / n for total, n in self.background.values()]
        outer_t, inner_t = pct("outer_solve_s"), pct("inner_solve_s")
        phases = {name: _runs(seq) for name, seq in self.phases.items()}
        return {
            "scenario": self.scenario.name,
            "sumocfg": None if (cfg := self.scenario.config_file) is None else str(cfg),
            "seed": self.seed,
            "sim_time_s": self.sim_time,
            "wall_time_s": self.wall_s,
            "real_time_factor": self.sim_time / self.wall_s if self.wall_s > 0 else None,
            "wall_time_sumo_s": self.sumo_s,
            "wall_time_controllers_s": self.control_s,
            "collisions_platoon": len(self.platoon_collisions()),
            "collisions_total": len(self.collisions),
            "collisions": [self._collision(c) for c in self.platoon_collisions()],
            # to the vehicle ahead in the same lane (a candidate beside its slot is no gap)
            "min_gap_m": _finite_min(ts["lane_gap"]) if not ts.empty else None,
            "min_ttc_s": min_time_to_collision(ts, self.scenario.step_length),
            # the first platoon's phases (the only one's, in a run of one platoon)
            "phases": next(iter(phases.values()), []),
            "platoons": self._platoons(ts, phases),
            "formation": self.formation,
            "settled_from_s": settled_from,
            "spacing_error_settled": stats("e_x"),
            "lateral_error_settled": stats("e_y"),
            "outer_solve_p50_s": outer_t["p50"],
            "outer_solve_p99_s": outer_t["p99"],
            "outer_solve_max_s": outer_t["max"],
            "inner_solve_p50_s": inner_t["p50"],
            "inner_solve_p99_s": inner_t["p99"],
            "inner_solve_max_s": inner_t["max"],
            "fallbacks": int(ts["fallback"].sum()) if not ts.empty else 0,
            "softened_outer_steps": self.softened,
            "increment_violations": violations,
            "max_increment_ratio": worst,
            "background_vehicles": len(self.background),
            "background_mean_speed_mps": float(np.mean(bg_speeds)) if bg_speeds else None,
            "envelope": metrics.envelope(
                ts,
                self.events_frame(),
                self.scenario.controller.vehicle,
                dt=self.scenario.step_length,
                emergency=self.emergency,
            ),
        }

    def queue_waits(self) -> dict[str, list[float]]:
        """Each platoon's waits of the requests that waited in its queue [s] (Remark 2)."""
        out: dict[str, list[float]] = {}
        for e, p in zip(self.events, self.event_platoons, strict=True):
            m = _QUEUE_WAIT_RE.search(e.reason)
            if m:
                out.setdefault(p, []).append(float(m[1]))
        return out

    def _platoons(self, ts: pd.DataFrame, phases: Mapping[str, list[str]]) -> dict[str, Any]:
        """Per platoon of the run: its leader, trucks, phases, events and errors."""
        events = self.events_frame()
        out: dict[str, Any] = {}
        for spec in [*self.scenario.platoons, *self.formed]:
            rows = ts[ts["platoon"] == spec.name] if not ts.empty else ts
            mine = events[events["platoon"] == spec.name]
            plain = rows[~rows["manoeuvring"].astype(bool)] if not rows.empty else rows
            switches = (mine["from_phase"] != mine["to_phase"]) & (mine["to_phase"] != "")
            reasons = mine["reason"].astype(str)
            waits = [float(w) for w in reasons.str.extract(_QUEUE_WAIT)[0].dropna()]
            out[spec.name] = {
                "leader": spec.leader,
                "trucks": sorted(set(rows["vehicle"])) if not rows.empty else [],
                "phases": phases.get(spec.name, []),
                "phase_switches": int(switches.sum()),
                "events": len(mine),
                "min_gap_m": _finite_min(rows["lane_gap"]) if not rows.empty else None,
                "max_abs_e_x_following_m": _abs_max(plain["e_x"]),
                "max_abs_e_y_following_m": _abs_max(plain["e_y"]),
                # Remark 2: requests that waited for the manoeuvre before them, and how long
                "requests_queued": int(reasons.str.startswith("queued:").sum()),
                "queue_waits_s": waits,
            }
        return out

    def write(self, folder: Path, *, csv: bool = False) -> dict[str, Any]:
        """Write the run's tables and ``summary.json`` into ``folder``.

        ``timeseries.parquet`` (and ``.csv``), ``time_space.parquet``, ``events.csv``.
        """
        ts = self.timeseries()
        ts.to_parquet(folder / "timeseries.parquet", index=False)
        self.positions_frame().to_parquet(folder / "time_space.parquet", index=False)
        if csv:
            ts.to_csv(folder / "timeseries.csv", index=False)
        self.events_frame().to_csv(folder / "events.csv", index=False)
        summary = self.summary()
        atomic_write_text(folder / "summary.json", json.dumps(summary, indent=2) + "\n")
        return summary


#: Largest change of a truck's gap ahead in one step that is still closing, not a new vehicle
#: ahead (a cut-in or a lane change changes it at once) [m].
TTC_JUMP_M = 1.0


def min_time_to_collision(ts: pd.DataFrame, dt: float) -> float | None:
    """The smallest time to collision of a truck with the vehicle ahead in its lane [s].

    ``gap / closing speed`` at each step where the gap ahead (``lane_gap``) shrinks, the closing
    speed from the gap's change over the step; a change above :data:`TTC_JUMP_M` in one step is
    another vehicle ahead, not closing. ``None`` if no truck ever closed on the one ahead.
    """
    best: float | None = None
    for _, g in ts.groupby("vehicle", sort=False):
        gap = g["lane_gap"].to_numpy(dtype=float)
        t = g["t"].to_numpy(dtype=float)
        if len(gap) < 2:
            continue
        dgap, dtt = np.diff(gap), np.diff(t)
        closing = -dgap / np.where(dtt > 0, dtt, np.nan)
        ok = (np.abs(dgap) <= TTC_JUMP_M) & (closing > 1e-3) & (np.abs(dtt - dt) < 1e-6)
        ok &= np.isfinite(gap[1:])
        if ok.any():
            ttc = float(np.min(gap[1:][ok] / closing[ok]))
            best = ttc if best is None else min(best, ttc)
    return best


def _runs(seq: list[str]) -> list[str]:
    """``seq`` with repeats in a row collapsed (a platoon's phases, in order)."""
    out: list[str] = []
    for x in seq:
        if not out or out[-1] != x:
            out.append(x)
    return out


def _abs_max(values: pd.Series) -> float | None:
    """The largest finite magnitude, or ``None`` when there is none."""
    v = np.abs(values.to_numpy(dtype=float))
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else None


def _finite_min(values: pd.Series) -> float | None:
    """The smallest finite value, or ``None`` when there is none."""
    v = values.to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else None
