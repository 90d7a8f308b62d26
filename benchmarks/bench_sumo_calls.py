"""What each TraCI call of ``SumoAdapter.step`` costs, and ``moveToXY`` variants compared.

A co-simulation run is recorded once (every take-over, push, speed set, release and removal,
per step); it is then *replayed* without the controllers, through libsumo, once per
``moveToXY`` variant, each call timed. The replays get the same pushes, so a variant is exact
when its fcd (parquet: x, y at full precision) equals the baseline's to 1e-6 m for every
vehicle and step, and every background vehicle is on the same lane.

Variants of ``moveToXY(vid, edge, lane, x, y, angle, keepRoute)``:

* ``base``: ``("", -1, keepRoute=2)``, what the adapter does;
* ``hints``: the edge id and lane index of the truck's last reading as hints, keepRoute=2;
* ``keep1``: ``("", -1, keepRoute=1)`` (the position is matched along the route only; the
  vehicle cannot leave the road);
* ``keep3``: ``("", -1, keepRoute=3)``;
* ``hints_keep1``: the hints and keepRoute=1;
* ``sumo_drivers``: no truck taken over or pushed (SUMO's drivers drive them; the leader's
  speed is set as recorded): what ``simulationStep`` costs without remote control.

Each variant is replayed ``--rounds`` times (in turn); the figures are the smallest per round.

Usage: ``python benchmarks/bench_sumo_calls.py [--end T] [--json]`` (one SUMO at a time).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sumo_scenarios import generate

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("base", "hints", "keep1", "keep3", "hints_keep1", "sumo_drivers")
#: The adapter calls a ``sumo_drivers`` replay leaves out.
REMOTE = frozenset({"take_over", "push_pose", "release"})
DOMAINS = ("vehicle", "simulation", "inductionloop", "lane", "edge", "vehicletype")


class _Domain:
    """A libsumo domain (``vehicle``, ...) whose calls are timed into ``times``."""

    def __init__(self, target: Any, name: str, times: dict[str, list[float]]) -> None:
        self._target, self._name, self._times = target, name, times

    def __getattr__(self, attr: str) -> Any:
        fn = getattr(self._target, attr)
        key = f"{self._name}.{attr}"
        times = self._times

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                times[key].append(time.perf_counter() - t0)

        return timed


class TimedApi:
    """libsumo with every call timed, and ``vehicle.moveToXY`` rewritten to ``variant``."""

    def __init__(self, api: Any, adapter: Any, variant: str) -> None:
        self.times: dict[str, list[float]] = defaultdict(list)
        self._api, self._adapter, self._variant = api, adapter, variant
        for d in DOMAINS:
            setattr(self, d, _Domain(getattr(api, d), d, self.times))
        self.vehicle = _Vehicle(api.vehicle, self)

    def simulationStep(self, *args: Any) -> Any:  # TraCI's name
        """The ``simulationStep`` of libsumo, timed."""
        t0 = time.perf_counter()
        try:
            return self._api.simulationStep(*args)
        finally:
            self.times["simulationStep"].append(time.perf_counter() - t0)

    def close(self) -> None:
        """Close SUMO."""
        self._api.close()


class _Vehicle(_Domain):
    def __init__(self, target: Any, owner: TimedApi) -> None:
        super().__init__(target, "vehicle", owner.times)
        self._owner = owner

    def moveToXY(self, vid: str, edge: str, lane: int, x: float, y: float, angle: float,
                 keepRoute: int = 1) -> None:  # fmt: skip
        v = self._owner._variant
        last = self._owner._adapter._last
        r = last.vehicles.get(vid) if last is not None else None
        if v.startswith("hints") and r is not None and r.on_road:
            edge, lane = r.edge_id, r.lane_index
        keep = {"base": 2, "hints": 2, "keep1": 1, "keep3": 3, "hints_keep1": 1}[v]
        t0 = time.perf_counter()
        self._target.moveToXY(vid, edge, lane, x, y, angle, keepRoute=keep)
        self._owner.times["vehicle.moveToXY"].append(time.perf_counter() - t0)


def record(folder: Path, out: Path, end: float) -> list[list[tuple[str, tuple[Any, ...]]]]:
    """Run the co-simulation of ``folder``; the adapter calls made after each step."""
    from platoon_cosim import loop
    from platoon_cosim.scenario import load_scenario
    from platoon_cosim.sumo_adapter import SumoAdapter

    log: list[list[tuple[str, tuple[Any, ...]]]] = []
    originals: dict[str, Callable[..., Any]] = {}
    for name in ("take_over", "release", "set_speed", "push_pose", "remove", "step"):
        originals[name] = getattr(SumoAdapter, name)

    def wrap(name: str) -> Callable[..., Any]:
        def method(self: Any, *args: Any) -> Any:
            if name == "step":
                log.append([])
            else:
                log[-1].append((name, args))
            return originals[name](self, *args)

        return method

    try:
        for name in originals:
            setattr(SumoAdapter, name, wrap(name))
        loop.run_loop(load_scenario(folder), out, end=end, seed=1, fcd="all")
    finally:
        for name, fn in originals.items():
            setattr(SumoAdapter, name, fn)
    return log


def replay(
    folder: Path, out: Path, end: float, log: list[list[tuple[str, tuple[Any, ...]]]], variant: str
) -> dict[str, Any]:
    """The recorded run without controllers; per-call time per step [us] and the wall time."""
    from platoon_cosim.loop import LOOK_AHEAD_M, SUMO_ARGS
    from platoon_cosim.scenario import load_scenario
    from platoon_cosim.sumo_adapter import SumoAdapter

    sc = load_scenario(folder)
    with SumoAdapter(
        sc.sumocfg, seed=1, end=end, output_dir=out, fcd="all", extra_args=SUMO_ARGS,
        watch=(sc.leader, *sc.controlled), detectors=sc.detectors, look_ahead=LOOK_AHEAD_M,
    ) as sumo:  # fmt: skip
        api = TimedApi(sumo._api, sumo, variant)
        sumo._api = api
        step_wall = 0.0
        sync = leaders = 0.0
        orig_sync, orig_leaders = sumo._sync_shadow_lane, sumo._leaders

        def timed_sync(veh: Any) -> None:
            nonlocal sync
            t0 = time.perf_counter()
            orig_sync(veh)
            sync += time.perf_counter() - t0

        def timed_leaders(vehicles: Any) -> Any:
            nonlocal leaders
            t0 = time.perf_counter()
            try:
                return orig_leaders(vehicles)
            finally:
                leaders += time.perf_counter() - t0

        sumo._sync_shadow_lane = timed_sync  # type: ignore[method-assign]
        sumo._leaders = timed_leaders  # type: ignore[method-assign]
        for actions in log:
            t0 = time.perf_counter()
            sumo.step()
            step_wall += time.perf_counter() - t0
            for name, args in actions:
                if variant != "sumo_drivers" or name not in REMOTE:
                    getattr(sumo, name)(*args)
        sumo._api = api._api  # close the real one
    n = len(log)
    per_step = {k: 1e6 * sum(v) / n for k, v in api.times.items()}
    per_step["_sync_shadow_lane"] = 1e6 * sync / n
    per_step["_leaders"] = 1e6 * leaders / n
    return {"steps": n, "step_wall_us": 1e6 * step_wall / n, "per_step_us": per_step}


def compare(a: Path, b: Path, platoon: set[str]) -> dict[str, float]:
    """Largest position difference [m] and lane mismatches of background vehicles."""
    import numpy as np

    from platoon_cosim.outputs import read_fcd

    fa, fb = read_fcd(a), read_fcd(b)
    m = fa.merge(fb, on=["t", "id"], how="outer", indicator=True, suffixes=("_a", "_b"))
    both = m[m["_merge"] == "both"]
    bg = both[~both["id"].isin(platoon)]
    return {
        "rows_only_in_one": float((m["_merge"] != "both").sum()),
        "max_dxy_m": float(np.hypot(both["x_a"] - both["x_b"], both["y_a"] - both["y_b"]).max()),
        "background_lane_mismatches": float((bg["lane_a"] != bg["lane_b"]).sum()),
        "platoon_lane_mismatches": float(
            (
                both[both["id"].isin(platoon)]["lane_a"] != both[both["id"].isin(platoon)]["lane_b"]
            ).sum()
        ),
    }


def _best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The smallest figures of several replays of one variant."""
    keys = set().union(*(r["per_step_us"] for r in runs))
    return {
        "steps": runs[0]["steps"],
        "step_wall_us": min(r["step_wall_us"] for r in runs),
        "per_step_us": {k: min(r["per_step_us"].get(k, 0.0) for r in runs) for k in keys},
    }


def measure(end: float, rounds: int = 2) -> dict[str, Any]:
    """Record each scenario, replay every variant, compare."""
    from platoon_cosim.scenario import load_scenario

    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folders = {"default": ROOT / "sumo_scenarios" / "cut_in_constant_speed"}
        twenty = Path(tmp) / "following_20"
        generate.write(twenty, generate.following(20))
        folders["20 trucks"] = twenty
        for name, folder in folders.items():
            sc = load_scenario(folder)
            platoon = {sc.leader, *sc.controlled}
            tag = name.replace(" ", "_")
            log = record(folder, Path(tmp) / f"rec_{tag}", end)
            runs: dict[str, list[dict[str, Any]]] = defaultdict(list)
            for i in range(rounds):
                for v in VARIANTS:
                    out = Path(tmp) / f"{tag}_{v}_{i}"
                    runs[v].append(replay(folder, out, end, log, v))
            case: dict[str, Any] = {}
            for v in VARIANTS:
                case[v] = _best(runs[v])
                case[v] |= compare(Path(tmp) / f"{tag}_base_0", Path(tmp) / f"{tag}_{v}_0", platoon)
                case[v]["vs_cosim_max_dxy_m"] = compare(
                    Path(tmp) / f"rec_{tag}", Path(tmp) / f"{tag}_{v}_0", platoon
                )["max_dxy_m"]
            results[name] = case
    return results


def main() -> None:
    """Print the per-call table and the variants' figures (or JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--end", type=float, default=60.0, help="end time [s] (default 60)")
    parser.add_argument("--rounds", type=int, default=2, help="replays per variant (default 2)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    res = measure(args.end, args.rounds)
    if args.json:
        print(json.dumps(res, indent=1))
        return
    for name, case in res.items():
        base = case["base"]
        print(f"\n{name}: {base['steps']} steps; per step [us] (variant base)")
        for k, v in sorted(base["per_step_us"].items(), key=lambda kv: -kv[1]):
            print(f"  {k:34s} {v:9.1f}")
        print(f"  {'SumoAdapter.step total':34s} {base['step_wall_us']:9.1f}")
        print(f"{'variant':12s} {'step':>9s} {'simStep':>9s} {'moveToXY':>9s} {'max dxy':>9s} "
              f"{'bg lanes':>9s} {'pl lanes':>9s} {'rows':>5s} {'vs cosim':>9s}")  # fmt: skip
        for v, r in case.items():
            p = r["per_step_us"]
            print(f"{v:12s} {r['step_wall_us']:9.1f} {p['simulationStep']:9.1f} "
                  f"{p.get('vehicle.moveToXY', 0.0):9.1f} {r['max_dxy_m']:9.2e} "
                  f"{r['background_lane_mismatches']:9.0f} {r['platoon_lane_mismatches']:9.0f} "
                  f"{r['rows_only_in_one']:5.0f} {r['vs_cosim_max_dxy_m']:9.2e}")  # fmt: skip


if __name__ == "__main__":
    main()
