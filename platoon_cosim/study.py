"""Batch traffic-impact studies: a study file, the runs it derives, their execution on Dask.

A study file (TOML) names a base scenario, the variants and the seeds:

.. code-block:: toml

    [study]
    base = "cut_in_constant_speed"   # a bundled scenario, or a folder (relative to this file)
    seeds = [1, 2, 3]
    end = 60.0                       # optional: end time of every run [s]
    time_limit = 600.0               # optional: wall time of one run [s]
    baseline = true                  # each variant also with SUMO's drivers for the trucks

    [grid]                           # every combination of these
    "spacing.policy" = ["constant-spacing", "constant-time-headway"]
    "sumo.demand_scale" = [0.5, 1.0]

    [[variant]]                      # and these, one run set each
    "spacing.d0" = 25.0

    [random]                         # and n variants drawn at random (reproducibly: seed)
    n = 200
    seed = 0
    "sumo.demand_scale" = { uniform = [0.3, 1.2] }
    "leader.speed_profile.v" = [{ uniform = [15.0, 30.0] }]   # any value; tables inside are
    "manoeuvre[0].trigger" = { time = { uniform = [20.0, 50.0] } }   # drawn: uniform, choice

Keys are ``platoon.toml``'s (``table.key``; ``leader.speed_profile.t``; ``manoeuvre[0].trigger``)
or SUMO-side knobs (:data:`SUMO_KNOBS`: ``sumo.demand_scale``, ``sumo.flow_per_lane``,
``sumo.truck_share``, and the background drivers' ``sumo.sigma``, ``sumo.tau``,
``sumo.lcAssertive``, ``sumo.speedFactor``, ``sumo.action_step_length``). The study file's
structure and keys are checked on load (:func:`load_study`); a bad *value* fails its runs alone,
with the loader's message.

Every run's full configuration (the base scenario's content digest, the variant, the seed, the
mode ``"platoon"`` or ``"baseline"``, the end time) is derived deterministically and hashed into
its id (:func:`run_id`). :func:`run_study` executes the runs not yet finished, each in its own
process, on a Dask cluster (local by default); the scenario's files travel with the task, the
outputs come back with its result, and the client writes each finished run atomically under
``DIR/runs/<run_id>/``, then ``DIR/results.parquet``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from platoon_cosim import config
from platoon_cosim.errors import ScenarioError

__all__ = [
    "SUMO_KNOBS",
    "RunSpec",
    "Study",
    "apply_variant",
    "load_study",
    "run_id",
    "run_study",
]

#: SUMO-side knobs of a study: name -> (what it does, the check of its value).
SUMO_KNOBS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "demand_scale": ("every background flow's rate times this", lambda v: _num(v) and v > 0),
    "flow_per_lane": (
        "background demand per lane [veh/h], split as in the base",
        lambda v: _num(v) and v > 0,
    ),
    "truck_share": ("share of trucks in the background demand", lambda v: _num(v) and 0 <= v <= 1),
    "sigma": ("background drivers' imperfection (Krauss sigma)", lambda v: _num(v) and 0 <= v <= 1),
    "tau": ("background drivers' desired headway [s]", lambda v: _num(v) and v > 0),
    "lcAssertive": ("background drivers' lane-change assertiveness", lambda v: _num(v) and v > 0),
    "speedFactor": (
        "background drivers' speed factor (a number or normc(...))",
        lambda v: (_num(v) and v > 0) or isinstance(v, str),
    ),
    # SUMO's --default.action-step-length (not a routes edit: run_scenario's action_step_length)
    "action_step_length": (
        "background drivers' action-step length [s], a positive whole multiple of the base's "
        "step length",
        lambda v: _num(v) and v > 0,
    ),
}
#: The knobs that are SUMO options of the run rather than edits of the routes files.
OPTION_KNOBS = frozenset({"action_step_length"})
#: The output files of a run that come back with its result.
RUN_FILES = (
    "summary.json", "events.csv", "timeseries.parquet", "tripinfo.xml", "statistics.xml",
    "edgedata.xml", "collisions.xml", "emission_classes.json",
)  # fmt: skip
#: ``[study]`` keys.
STUDY_KEYS = frozenset({"base", "seeds", "end", "time_limit", "baseline"})


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class RunSpec:
    """One run of a study, fully determined."""

    run_id: str
    variant: Mapping[str, Any]  # the swept keys and their values
    seed: int
    mode: str  # "platoon": the controllers drive the trucks; "baseline": SUMO's drivers do
    end: float | None  # [s]
    time_limit: float | None  # wall time [s]
    base: str  # the base scenario's name
    base_digest: str  # hash of its files' contents

    def config(self) -> dict[str, Any]:
        """The run's full configuration (``config.json``)."""
        return asdict(self) | {"variant": dict(self.variant)}


@dataclass(frozen=True)
class Study:
    """A loaded, checked study file."""

    path: Path
    base: Path  # the base scenario's folder
    seeds: tuple[int, ...]
    variants: tuple[Mapping[str, Any], ...]  # the grid's combinations, then the listed ones
    end: float | None = None
    time_limit: float | None = None
    baseline: bool = True
    files: Mapping[str, bytes] = field(default_factory=dict, repr=False)  # the base's files

    @property
    def digest(self) -> str:
        """Hash of the base scenario's files (names and contents)."""
        h = hashlib.sha256()
        for name in sorted(self.files):
            h.update(name.encode() + b"\0" + hashlib.sha256(self.files[name]).digest())
        return h.hexdigest()

    def runs(self) -> list[RunSpec]:
        """Every run: each variant with each seed, and its baseline (deduplicated by id)."""
        out: dict[str, RunSpec] = {}
        digest = self.digest
        modes = ("platoon", "baseline") if self.baseline else ("platoon",)
        for variant in self.variants:
            for seed in self.seeds:
                for mode in modes:
                    # the baseline sees only the SUMO side: the platoon's keys do not change it
                    v = {k: x for k, x in variant.items() if mode == "platoon" or _is_sumo(k)}
                    rid = run_id(digest, v, seed, mode, self.end)
                    out.setdefault(
                        rid,
                        RunSpec(
                            rid, v, seed, mode, self.end, self.time_limit, self.base.name, digest
                        ),
                    )
        return list(out.values())


def run_id(digest: str, variant: Mapping[str, Any], seed: int, mode: str, end: float | None) -> str:
    """The stable id of a run: a hash of its full configuration (16 hex digits)."""
    blob = json.dumps(
        {"base": digest, "variant": dict(variant), "seed": seed, "mode": mode, "end": end},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _is_sumo(key: str) -> bool:
    return key.startswith("sumo.")


# -- loading -----------------------------------------------------------------------------------
def load_study(path: Path, scenarios_dir: Path | None = None) -> Study:
    """Load and check a study file.

    Raises
    ------
    ScenarioError
        For an unknown key (of the study or of ``platoon.toml``), an empty grid, no seeds, a
        missing base scenario; the message names the file and the key.
    """
    path = Path(path)
    data = config.read_toml(path)
    unknown = sorted(set(data) - {"study", "grid", "variant", "random"})
    if unknown:
        raise ScenarioError(
            path, unknown[0], "unknown table; expected study, grid, variant, random"
        )
    st = data.get("study")
    if not isinstance(st, Mapping):
        raise ScenarioError(path, "study", "missing: the study needs a [study] table with a base")
    config.check_keys(st, STUDY_KEYS, path, "study")
    base = _base(st.get("base"), path, scenarios_dir)
    seeds = st.get("seeds", [1])
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
    ):
        raise ScenarioError(path, "study.seeds", f"expected a list of seeds >= 0, got {seeds!r}")
    end, limit = st.get("end"), st.get("time_limit")
    for key, v in (("end", end), ("time_limit", limit)):
        if v is not None and not (_num(v) and v > 0):
            raise ScenarioError(path, f"study.{key}", f"expected a positive number [s], got {v!r}")
    baseline = st.get("baseline", True)
    if not isinstance(baseline, bool):
        raise ScenarioError(path, "study.baseline", f"expected true or false, got {baseline!r}")
    schema = _schema(base)
    step = _step_length(base)
    variants: list[dict[str, Any]] = []
    grid = data.get("grid")
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise ScenarioError(path, "grid", "empty: give each swept key a list of values")
        for key, values in grid.items():
            _check_key(key, path, f"grid.{key}", schema)
            if not isinstance(values, list) or not values:
                raise ScenarioError(
                    path, f"grid.{key}", f"expected a non-empty list of values, got {values!r}"
                )
            for v in values:
                _check_knob(key, v, path, f"grid.{key}", step)
        keys = list(grid)
        variants += [
            dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(grid[k] for k in keys))
        ]
    listed = data.get("variant", [])
    if not isinstance(listed, list) or not all(isinstance(v, Mapping) for v in listed):
        raise ScenarioError(path, "variant", "expected [[variant]] tables")
    for i, v in enumerate(listed):
        for key, value in v.items():
            _check_key(key, path, f"variant[{i}].{key}", schema)
            _check_knob(key, value, path, f"variant[{i}].{key}", step)
        variants.append(dict(v))
    variants += _random_variants(data.get("random"), path, schema, step)
    if not variants:
        variants = [{}]  # the base scenario itself
    return Study(
        path=path,
        base=base,
        seeds=tuple(seeds),
        variants=tuple(variants),
        end=None if end is None else float(end),
        time_limit=None if limit is None else float(limit),
        baseline=baseline,
        files=_read_files(base),
    )


def _random_variants(
    table: Any, path: Path, schema: Mapping[str, frozenset[str]], step: float
) -> list[dict[str, Any]]:
    """``[random]``: ``n`` variants drawn with the generator seeded by ``seed``.

    Each key's value is drawn: ``{ uniform = [a, b] }`` a float in ``[a, b)``, ``{ choice =
    [...] }`` one of the values; any other table or array is drawn element by element, a plain
    value is kept (``[{ uniform = [15, 30] }]`` is a one-element list).
    """
    if table is None:
        return []
    if not isinstance(table, Mapping):
        raise ScenarioError(path, "random", "expected a table [random] with n, seed and keys")
    n, seed = table.get("n"), table.get("seed", 0)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ScenarioError(path, "random.n", f"expected a number of variants >= 1, got {n!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ScenarioError(path, "random.seed", f"expected an integer seed, got {seed!r}")
    keys = {k: v for k, v in table.items() if k not in ("n", "seed")}
    if not keys:
        raise ScenarioError(path, "random", "no key to draw: give each key a distribution")
    for key, spec in keys.items():
        _check_key(key, path, f"random.{key}", schema)
        _check_spec(spec, path, f"random.{key}")
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        v = {key: _draw(spec, rng) for key, spec in keys.items()}
        for key, value in v.items():
            _check_knob(key, value, path, f"random.{key}", step)
        out.append(v)
    return out


def _check_spec(spec: Any, path: Path, where: str) -> None:
    if isinstance(spec, Mapping) and "uniform" in spec:
        lo_hi = spec["uniform"]
        if (set(spec) != {"uniform"} or not isinstance(lo_hi, list) or len(lo_hi) != 2
                or not all(_num(x) for x in lo_hi) or lo_hi[0] > lo_hi[1]):  # fmt: skip
            raise ScenarioError(path, where, f"expected {{ uniform = [low, high] }}, got {spec!r}")
    elif isinstance(spec, Mapping) and "choice" in spec:
        if set(spec) != {"choice"} or not isinstance(spec["choice"], list) or not spec["choice"]:
            raise ScenarioError(path, where, f"expected {{ choice = [values] }}, got {spec!r}")
    elif isinstance(spec, Mapping):
        for k, v in spec.items():
            _check_spec(v, path, f"{where}.{k}")
    elif isinstance(spec, list):
        for i, v in enumerate(spec):
            _check_spec(v, path, f"{where}[{i}]")


def _draw(spec: Any, rng: Any) -> Any:
    if isinstance(spec, Mapping) and "uniform" in spec:
        lo, hi = spec["uniform"]
        return round(float(rng.uniform(lo, hi)), 6)
    if isinstance(spec, Mapping) and "choice" in spec:
        return spec["choice"][int(rng.integers(len(spec["choice"])))]
    if isinstance(spec, Mapping):
        return {k: _draw(v, rng) for k, v in spec.items()}
    if isinstance(spec, list):
        return [_draw(v, rng) for v in spec]
    return spec


def _base(base: Any, path: Path, scenarios_dir: Path | None) -> Path:
    if not isinstance(base, str) or not base:
        raise ScenarioError(path, "study.base", f"expected a scenario name or folder, got {base!r}")
    if scenarios_dir is None:
        from platoon_cosim.cli import SCENARIOS_DIR

        scenarios_dir = SCENARIOS_DIR
    for candidate in (path.parent / base, scenarios_dir / base):
        if (candidate / "platoon.toml").is_file():
            return candidate.resolve()
    raise ScenarioError(
        path,
        "study.base",
        f"no scenario {base!r}: neither a folder with a platoon.toml (relative to "
        f"{path.parent}) nor a bundled scenario",
    )


def _read_files(folder: Path) -> dict[str, bytes]:
    """The scenario folder's files (what travels with each task)."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def _schema(base: Path) -> dict[str, frozenset[str]]:
    """The tables of ``platoon.toml`` and their keys; the base's manoeuvres by index."""
    import dataclasses

    from controllers import decision as fsm
    from controllers.envelope import EnvelopeParams
    from controllers.kinematics import OuterLoopParams
    from controllers.nmpc import InnerLoopParams
    from controllers.supervisor import FaultParams
    from controllers.vehicle import VehicleParams
    from platoon_cosim import scenario as sc

    def fields(cls: Any) -> frozenset[str]:
        return frozenset(f.name for f in dataclasses.fields(cls))

    return {
        "platoon": sc.PLATOON_KEYS,
        "spacing": sc.SPACING_KEYS,
        "leader.speed_profile": frozenset({"t", "v"}),
        "safety": fields(fsm.SafetyParams),
        "truck": fields(sc.TruckGeometry),
        "vehicle": fields(VehicleParams) | {"preset"},
        "outer_loop": fields(OuterLoopParams),
        "inner_loop": fields(InnerLoopParams),
        "envelope": fields(EnvelopeParams),
        "supervisor": fields(FaultParams),
        "manoeuvre": sc.MANOEUVRE_KEYS,
        "sumo": frozenset(SUMO_KNOBS),
    }


def _split(key: str) -> tuple[str, int | None, str]:
    """``"manoeuvre[0].trigger.time"`` -> ``("manoeuvre", 0, "trigger.time")``."""
    if key.startswith("manoeuvre["):
        idx, _, rest = key[len("manoeuvre[") :].partition("].")
        return "manoeuvre", int(idx) if idx.isdigit() else -1, rest
    table, _, name = key.rpartition(".")
    return table, None, name


def _check_key(key: str, path: Path, where: str, schema: Mapping[str, frozenset[str]]) -> None:
    table, idx, name = _split(key)
    if table == "manoeuvre":
        head = name.split(".")[0]
        if idx is None or idx < 0 or head not in schema["manoeuvre"]:
            raise ScenarioError(
                path,
                where,
                "expected manoeuvre[i].<key> with a key of "
                f"{', '.join(sorted(schema['manoeuvre']))}",
            )
        return
    if table not in schema:
        raise ScenarioError(
            path,
            where,
            f"platoon.toml has no table {table or key!r}: expected one of "
            f"{', '.join(sorted(schema))} (as table.key)",
        )
    if name not in schema[table]:
        raise ScenarioError(
            path,
            where,
            f"platoon.toml's [{table}] has no key {name!r}: expected one of "
            f"{', '.join(sorted(schema[table]))}",
        )


def _check_knob(key: str, value: Any, path: Path, where: str, step: float) -> None:
    """A SUMO knob's value (``step``: the base's step length [s])."""
    if _is_sumo(key):
        name = key[len("sumo.") :]
        what, ok = SUMO_KNOBS[name]
        if not ok(value):
            raise ScenarioError(path, where, f"expected {what}, got {value!r}")
        if name == "action_step_length":
            from platoon_cosim.sumo_adapter import check_action_step_length

            why = check_action_step_length(value, step)
            if why is not None:
                raise ScenarioError(path, where, f"{why} (the base's .sumocfg)")


def _step_length(base: Path) -> float:
    """The base scenario's SUMO step length [s] (SUMO's default 1 s if its .sumocfg has none)."""
    cfg = next(base.glob("*.sumocfg"), None)
    if cfg is None:
        return 1.0  # load_scenario refuses the base when a run starts
    try:
        for el in ET.parse(cfg).getroot().iter("step-length"):
            return float(el.attrib.get("value", "1"))
    except (ET.ParseError, OSError, ValueError):
        pass  # likewise
    return 1.0


# -- one run: the scenario's files with the variant applied -------------------------------------
def apply_variant(folder: Path, variant: Mapping[str, Any]) -> None:
    """Edit the scenario in ``folder`` (a copy) to the variant: ``platoon.toml`` and the routes.

    Values are written as given; the scenario loader checks them when the run starts.
    """
    toml_path = folder / "platoon.toml"
    data = tomllib.loads(toml_path.read_text())
    knobs = {}
    for key, value in variant.items():
        table, idx, name = _split(key)
        if table == "sumo":
            if name not in OPTION_KNOBS:
                knobs[name] = value
            continue
        if table == "manoeuvre":
            entries = data.setdefault("manoeuvre", [])
            if idx is None or idx >= len(entries):
                raise ScenarioError(toml_path, key, f"the base has {len(entries)} manoeuvres")
            target: dict[str, Any] = entries[idx]
            parts = name.split(".")
        else:
            target = data
            parts = [*table.split("."), name]
        for p in parts[:-1]:
            target = target.setdefault(p, {})
        target[parts[-1]] = value
    import tomli_w

    toml_path.write_text(tomli_w.dumps(data))
    if knobs:
        _apply_knobs(folder, knobs)


def _apply_knobs(folder: Path, knobs: Mapping[str, Any]) -> None:
    """The SUMO-side knobs, on the routes files of the scenario's ``.sumocfg``."""
    data = tomllib.loads((folder / "platoon.toml").read_text())
    raw = data.get("platoon", [])  # [platoon], [[platoon]] entries, or none ([formation])
    entries = [raw] if isinstance(raw, dict) else list(raw)
    ours = {v for e in entries for v in (e.get("leader"), *e.get("members", []))}
    ours |= {m.get("vehicle") for m in data.get("manoeuvre", [])}
    ours.discard(None)
    cfg = next(folder.glob("*.sumocfg"))
    files = []
    for el in ET.parse(cfg).getroot().iter("route-files"):
        files += [folder / f.strip() for f in el.attrib["value"].split(",") if f.strip()]
    for rf in files:
        tree = ET.parse(rf)
        root = tree.getroot()
        platoon_types = {
            v.attrib.get("type") for v in root.iter("vehicle") if v.attrib["id"] in ours
        }
        types = {t.attrib["id"]: t for t in root.iter("vType")}
        background = {tid: t for tid, t in types.items() if tid not in platoon_types}
        for name in ("sigma", "tau", "lcAssertive", "speedFactor"):
            if name in knobs:
                for t in background.values():
                    t.set(name, str(knobs[name]))
        flows = list(root.iter("flow"))
        is_truck = {tid: t.attrib.get("vClass") == "truck" for tid, t in types.items()}
        rate = {id(f): float(f.attrib.get("vehsPerHour", "nan")) for f in flows}
        if any(math.isnan(r) for r in rate.values()):
            raise ScenarioError(rf, "flow", "the study's demand knobs need flows with vehsPerHour")
        if "truck_share" in knobs:
            share = float(knobs["truck_share"])
            for lane in {f.attrib.get("departLane", "") for f in flows}:
                group = [f for f in flows if f.attrib.get("departLane", "") == lane]
                total = sum(rate[id(f)] for f in group)
                trucks = sum(rate[id(f)] for f in group if is_truck.get(f.attrib.get("type", "")))
                for f in group:
                    truck = is_truck.get(f.attrib.get("type", ""), False)
                    part = trucks if truck else total - trucks
                    want = share * total if truck else (1 - share) * total
                    rate[id(f)] = rate[id(f)] * want / part if part > 0 else 0.0
        if "flow_per_lane" in knobs:
            for lane in {f.attrib.get("departLane", "") for f in flows}:
                group = [f for f in flows if f.attrib.get("departLane", "") == lane]
                total = sum(rate[id(f)] for f in group)
                for f in group:
                    rate[id(f)] *= float(knobs["flow_per_lane"]) / total if total > 0 else 0.0
        if "demand_scale" in knobs:
            for f in flows:
                rate[id(f)] *= float(knobs["demand_scale"])
        for f in flows:
            f.set("vehsPerHour", f"{rate[id(f)]:.6g}")
        tree.write(rf, encoding="unicode", xml_declaration=True)


# -- executing ---------------------------------------------------------------------------------
def execute(spec: Mapping[str, Any], files: Mapping[str, bytes]) -> dict[str, Any]:
    """Run one run in a child process; its outputs and figures (a Dask task; never raises).

    Returns
    -------
    dict
        ``status`` (``"ok"`` or ``"failed"``), ``error`` (the last lines of a failure),
        ``metrics`` and ``files`` (name -> bytes of :data:`RUN_FILES` that exist).
    """
    with tempfile.TemporaryDirectory(prefix="platoon-study-") as tmp:
        folder = Path(tmp) / "scenario"
        for name, blob in files.items():
            p = folder / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(blob)
        out = Path(tmp) / "out"
        cmd = [
            sys.executable,
            "-m",
            "platoon_cosim.study",
            str(folder),
            str(out),
            json.dumps(dict(spec)),
        ]
        limit = spec.get("time_limit")
        try:
            proc = subprocess.Popen(
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                preexec_fn=_die_with_parent,
            )
            try:
                _, err = proc.communicate(timeout=limit)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                return {
                    "status": "failed",
                    "error": f"time limit {limit:g} s exceeded",
                    "metrics": {},
                    "files": {},
                }
        except OSError as e:
            return {
                "status": "failed",
                "error": f"cannot start the run: {e}",
                "metrics": {},
                "files": {},
            }
        if proc.returncode != 0:
            lines = [ln for ln in err.strip().splitlines() if ln.strip()]
            why = " | ".join(lines[-3:]) if lines else f"exit status {proc.returncode}"
            return {"status": "failed", "error": why, "metrics": {}, "files": {}}
        metrics = json.loads((out / "metrics.json").read_text())
        blobs = {n: (out / n).read_bytes() for n in RUN_FILES if (out / n).exists()}
        return {"status": "ok", "error": "", "metrics": metrics, "files": blobs}


def _die_with_parent() -> None:
    """In the run's child process (Linux): die when the worker that started it dies.

    A worker killed with its cluster (Ctrl-C, SIGTERM of the client) would otherwise leave its
    run going on alone until the end.
    """
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _one(folder: Path, out: Path, spec: Mapping[str, Any]) -> int:
    """The child process of :func:`execute`: apply the variant, run, write ``metrics.json``."""
    from platoon_cosim.errors import PlatoonError

    try:
        apply_variant(folder, spec["variant"])
        from platoon_cosim.scenario import load_scenario

        scenario = load_scenario(folder)
        end, seed = spec.get("end"), int(spec["seed"])
        # the traffic figures need the fcd of every vehicle
        options: dict[str, Any] = {"study_outputs": True, "fcd": "all"}
        asl = spec["variant"].get("sumo.action_step_length")
        if asl is not None:
            options["action_step_length"] = float(asl)
        if spec["mode"] == "platoon":
            from platoon_cosim.run import run_scenario

            summary = run_scenario(scenario, out, end=end, seed=seed, figures=False, **options)
        else:
            from platoon_cosim.run import run_baseline

            summary = run_baseline(scenario, out, end=end, seed=seed, **options)
    except PlatoonError as e:
        print(f"platoon-cosim: error: {e}", file=sys.stderr)
        return 2
    import pandas as pd

    from platoon_cosim.traffic import NUSZKOWSKI_2017, traffic_metrics

    edge, pos = measurement_point(scenario)
    ts_path = out / "timeseries.parquet"
    ts = pd.read_parquet(ts_path) if spec["mode"] == "platoon" and ts_path.exists() else None
    if ts is not None:  # drafting behind the vehicle physically ahead in the lane, whoever it is
        ts = ts.assign(gap=ts["lane_gap"])
    figures = run_metrics(summary) | traffic_metrics(
        out, platoon_ids={*scenario.leaders, *scenario.controlled}, measurement_edge=edge,
        measurement_pos=pos, timeseries=ts if ts is not None and not ts.empty else None,
        vehicle=scenario.controller.vehicle, drag_curve=NUSZKOWSKI_2017,
    )  # fmt: skip
    figures |= road_figures(out, scenario) | manoeuvre_figures(out)
    (out / "metrics.json").write_text(json.dumps(figures) + "\n")
    return 0


def road_figures(out: Path, scenario: Any) -> dict[str, float]:
    """Density and speed on the platoon's road (the leader's route), from SUMO's edgeData.

    ``road_density_veh_per_km``: vehicle-seconds on the route's edges over the run's time and
    their length (all vehicles); ``road_speed_mps``: the edges' space-mean speeds weighted by
    the vehicle-seconds on them.
    """
    from platoon_cosim.traffic import edge_metrics

    edges = scenario.routes.get(scenario.leader) or scenario.road.edges  # [formation]: the road
    e = edge_metrics(out)
    e = e[e["edge"].isin(list(edges))]
    if e.empty or e["sampled_s"].sum() <= 0:
        return {"road_density_veh_per_km": math.nan, "road_speed_mps": math.nan}
    spans = [scenario.road.edge_span(x) for x in edges]
    length_km = sum(hi - lo for lo, hi in spans) / 1000.0
    period = float((e["end_s"] - e["begin_s"]).max())
    density = float(e["sampled_s"].sum() / (period * length_km)) if period > 0 else math.nan
    speed = float((e["speed_mps"] * e["sampled_s"]).sum() / e["sampled_s"].sum())
    return {"road_density_veh_per_km": density, "road_speed_mps": speed}


def manoeuvre_figures(out: Path) -> dict[str, Any]:
    """The first manoeuvre of a run, from its ``events.csv``: how it ended and how long it took.

    ``manoeuvre_outcome``: ``"completed"``, ``"aborted"``, ``"unfinished"`` (still under way at
    the end) or ``"none"``; ``manoeuvre_duration_s`` from leaving vehicle-following to coming
    back [s] (NaN unless it ended).
    """
    import pandas as pd

    path = out / "events.csv"
    if not path.exists():
        return {"manoeuvre_outcome": "none", "manoeuvre_duration_s": math.nan}
    ev = pd.read_csv(path).fillna("")
    switches = ev[(ev["from_phase"] != ev["to_phase"]) & (ev["to_phase"] != "")]
    start = switches[switches["from_phase"] == "vehicle-following"]
    if start.empty:
        return {"manoeuvre_outcome": "none", "manoeuvre_duration_s": math.nan}
    t0 = float(start["t"].iloc[0])
    back = switches[(switches["t"] > t0) & (switches["to_phase"] == "vehicle-following")]
    if back.empty:
        return {"manoeuvre_outcome": "unfinished", "manoeuvre_duration_s": math.nan}
    end = back.iloc[0]
    outcome = "aborted" if str(end["reason"]).startswith("abort:") else "completed"
    return {"manoeuvre_outcome": outcome, "manoeuvre_duration_s": float(end["t"]) - t0}


#: How far along the leader's first route edge a run's throughput is counted (at most half the
#: edge) [m]: where background traffic from the road's start has passed the platoon's start.
MEASURE_AT = 1000.0


def measurement_point(scenario: Any) -> tuple[str, float]:
    """Where a run's throughput is counted: :data:`MEASURE_AT` along the leader's first edge."""
    edge = (scenario.routes.get(scenario.leader) or scenario.road.edges)[0]
    start, end = scenario.road.edge_span(edge)
    return edge, min(MEASURE_AT, 0.5 * (end - start))


def run_metrics(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The figures of one run for the study's table, from its ``summary.json``."""
    env = summary.get("envelope") or {}
    overall = env.get("overall") or {}
    events = env.get("events") or {}
    strings = env.get("string_stability") or {}
    lcs = env.get("lane_changes") or []
    e_x = summary.get("spacing_error_settled") or {}
    out = {
        "collisions_platoon": summary.get("collisions_platoon"),
        "collisions_total": summary.get("collisions_total"),
        "background_vehicles": summary.get("background_vehicles"),
        # the mean over the background vehicles of their speed over the steps they were seen
        "background_speed_seen_mps": summary.get("background_mean_speed_mps"),
        "min_gap_m": summary.get("min_gap_m"),
        "min_ttc_s": summary.get("min_ttc_s"),
        "spacing_error_rms_m": e_x.get("rms"),
        "spacing_error_max_m": e_x.get("max"),
        "outer_solve_p99_s": summary.get("outer_solve_p99_s"),
        "inner_solve_p99_s": summary.get("inner_solve_p99_s"),
        "fallbacks": summary.get("fallbacks"),
        "increment_violations": summary.get("increment_violations"),
        "string_accel_ratio_max": strings.get("max_accel_ratio"),
        "string_spacing_ratio_max": strings.get("max_spacing_error_ratio"),
        "lane_change_duration_max_s": max((lc["duration_s"] for lc in lcs), default=None),
        "envelope_exceeded": len(env.get("exceeded") or []),
        "real_time_factor": summary.get("real_time_factor"),
    }
    for k in ("a_x_min_mps2", "a_x_max_mps2", "jerk_1s_max_mps3", "lateral_excess_05s_max_mps2"):
        out[k] = overall.get(k)
    for k in ("abort", "fault", "emergency_braking", "braking_ahead", "limit", "limit_speed_lane",
              "limit_speed_vtype", "limit_speed_truck", "limit_speed_curve",
              "limit_speed_vehicle", "replan"):  # fmt: skip
        out[f"events_{k}"] = events.get(k)
    return out


def _write_run(runs: Path, spec: RunSpec, result: Mapping[str, Any]) -> None:
    """Write one finished run atomically: ``runs/<id>/`` appears complete or not at all."""
    final = runs / spec.run_id
    tmp = Path(tempfile.mkdtemp(prefix=f".{spec.run_id}.partial-", dir=runs))
    try:
        for name, blob in result.get("files", {}).items():
            (tmp / name).write_bytes(blob)
        (tmp / "config.json").write_text(json.dumps(spec.config(), indent=2) + "\n")
        record = {
            "status": result["status"],
            "error": result.get("error", ""),
            "metrics": result.get("metrics", {}),
        }
        (tmp / "result.json").write_text(json.dumps(record, indent=2) + "\n")
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def finished(runs: Path) -> dict[str, dict[str, Any]]:
    """``run_id -> result.json`` of the runs on disk."""
    out = {}
    for p in sorted(runs.glob("*/result.json")):
        out[p.parent.name] = json.loads(p.read_text())
    return out


def results_table(out: Path) -> Any:
    """The study's table from the runs on disk: one row per run, the variant as columns.

    Each platoon run's traffic figures get their relative change against the baseline run of
    the same SUMO-side variant and seed (``rel_<figure>``), when there is one.
    """
    import pandas as pd

    rows = []
    for rid, res in finished(out / "runs").items():
        cfg = json.loads((out / "runs" / rid / "config.json").read_text())
        rows.append(
            {
                "run_id": rid,
                "mode": cfg["mode"],
                "seed": cfg["seed"],
                **{f"param.{k}": _cell(v) for k, v in cfg["variant"].items()},
                "status": res["status"],
                "error": res["error"],
                **res["metrics"],
            }
        )
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    sumo_cols = [c for c in table.columns if c.startswith("param.sumo.")]
    base = table[(table["mode"] == "baseline") & (table["status"] == "ok")]
    for metric in TRAFFIC_METRICS:
        if metric not in table:
            continue
        ref = {_key(r, sumo_cols): r[metric] for _, r in base.iterrows()}
        table[f"rel_{metric}"] = [
            (r[metric] - ref[k]) / ref[k]
            if r["mode"] == "platoon"
            and (k := _key(r, sumo_cols)) in ref
            and ref[k] not in (None, 0)
            and r[metric] is not None
            else None
            for _, r in table.iterrows()
        ]
    return table


def _cell(value: Any) -> Any:
    """A parameter's value as a table cell: tables and arrays as their JSON text."""
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else value


#: The figures of the background traffic that are compared with the baseline.
TRAFFIC_METRICS = (
    "road_density_veh_per_km", "road_speed_mps",
    "background_speed_seen_mps", "background_throughput_veh_per_h",
    "background_mean_travel_time_s", "background_mean_time_loss_s", "background_mean_speed_mps",
    "collisions_total", "emergency_braking_total", "teleports_total",
    "background_fuel_g_per_km", "background_co2_g_per_km",
)  # fmt: skip


def _key(row: Any, cols: Sequence[str]) -> tuple[Any, ...]:
    return (row["seed"], *(json.dumps(row[c]) for c in cols))


def run_study(
    study: Study,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retry_failed: bool = False,
    progress: bool | None = None,
) -> dict[str, int]:
    """Execute the study's unfinished runs on Dask and write ``out``; counts of runs.

    Parameters
    ----------
    study
        The loaded study.
    out
        The study's folder (created; a rerun resumes it).
    workers
        Local worker processes (default: one single-threaded worker per core).
    scheduler
        ``tcp://host:port`` of a running Dask scheduler: submit there instead.
    retry_failed
        Run again the runs recorded as failed (otherwise they are kept as they are).
    progress
        Show a progress bar (default: when stderr is a terminal).

    Returns
    -------
    dict
        ``{"done": ..., "failed": ..., "skipped": ...}`` of this call.
    """
    loggers = [logging.getLogger(n) for n in ("distributed", "tornado")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:  # the client's own Dask logs too (restored at the end)
        lg.setLevel(logging.CRITICAL)
    try:
        return _run_study(study, out, workers, scheduler, retry_failed, progress)
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _run_study(
    study: Study,
    out: Path,
    workers: int | None,
    scheduler: str | None,
    retry_failed: bool,
    progress: bool | None,
) -> dict[str, int]:
    from dask.distributed import Client, LocalCluster, as_completed
    from tqdm import tqdm

    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    for stale in runs_dir.glob(".*.partial-*"):
        shutil.rmtree(stale, ignore_errors=True)
    have = finished(runs_dir)
    todo = [
        s
        for s in study.runs()
        if s.run_id not in have or (retry_failed and have[s.run_id]["status"] != "ok")
    ]
    counts = {"done": 0, "failed": 0, "skipped": len(study.runs()) - len(todo)}
    if todo:
        if scheduler is not None:
            client = Client(scheduler, timeout="30s")
            cluster = None
        else:
            n = workers or os.cpu_count() or 1
            # quiet: the workers' own logs (and their complaints when Ctrl-C reaches them
            # too) are not the user's business; a run's failure is recorded with the run
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.CRITICAL,
            )
            client = Client(cluster)
        bar = tqdm(
            total=len(todo),
            unit="run",
            disable=not (progress if progress is not None else sys.stderr.isatty()),
        )
        try:
            files = client.scatter(dict(study.files), broadcast=True)
            futures = {
                client.submit(execute, s.config(), files, key=f"run-{s.run_id}", pure=False): s
                for s in todo
            }
            for fut in as_completed(futures):
                spec = futures[fut]
                try:
                    result = fut.result()
                except Exception as e:  # a worker died with the run
                    result = {"status": "failed", "error": f"the run's worker failed: {e}"}
                _write_run(runs_dir, spec, result)
                counts["done" if result["status"] == "ok" else "failed"] += 1
                bar.update(1)
                bar.set_postfix(failed=counts["failed"])
        finally:
            bar.close()
            client.close()
            if cluster is not None:
                cluster.close()
    write_report(out)
    return counts


def write_results(out: Path) -> None:
    """``out/results.parquet`` from the runs on disk, written atomically."""
    table = results_table(out)
    tmp = out / ".results.parquet.partial"
    table.to_parquet(tmp, index=False)
    tmp.replace(out / "results.parquet")


#: The figures the report plots against each swept parameter.
REPORT_METRICS = (
    "background_speed_seen_mps", "rel_background_speed_seen_mps",
    "background_throughput_veh_per_h", "background_co2_g_per_km", "min_gap_m",
    "spacing_error_rms_m", "collisions_total", "events_emergency_braking",
)  # fmt: skip


#: Axis labels (with units) of the report's figures.
METRIC_LABELS = {
    "background_speed_seen_mps": "background mean speed [m/s]",
    "rel_background_speed_seen_mps": "change of the background\nmean speed vs baseline [-]",
    "background_throughput_veh_per_h": "background throughput [veh/h]",
    "background_co2_g_per_km": "background CO2 [g/km]\n(SUMO, HBEFA)",
    "min_gap_m": "smallest gap ahead of a truck [m]",
    "spacing_error_rms_m": "settled spacing error RMS [m]",
    "collisions_total": "collisions (all vehicles) [-]",
    "events_emergency_braking": "emergency brakings [-]",
}


def summarise(table: Any) -> Any:
    """Mean and 95 % interval over seeds of every figure, per variant and mode.

    The interval is Student's t over the seeds that finished: ``mean +- t(0.975, n-1) s /
    sqrt(n)`` (NaN for a single seed). Failed runs count in ``n_failed`` only.
    """
    import numpy as np
    import pandas as pd
    from scipy import stats

    params = [c for c in table.columns if c.startswith("param.")]
    numeric = [
        c for c in table.columns
        if c not in params and c != "seed" and pd.api.types.is_numeric_dtype(table[c])
    ]  # fmt: skip
    rows = []
    keyed = table.assign(_key=_labels(table, params, "|"))
    for (_, mode), g in keyed.groupby(["_key", "mode"], sort=True):
        ok = g[g["status"] == "ok"]
        row = {c: g[c].iloc[0] for c in params}
        row |= {"mode": mode, "n_runs": len(ok), "n_failed": int((g["status"] != "ok").sum())}
        for c in numeric:
            x = ok[c].dropna().to_numpy(float)
            n = len(x)
            row[f"{c}_mean"] = float(x.mean()) if n else np.nan
            half = stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n) if n > 1 else np.nan
            row[f"{c}_ci95"] = float(half)
        rows.append(row)
    return pd.DataFrame(rows)


def _labels(table: Any, cols: Sequence[str], sep: str) -> Any:
    """One string per row of ``table`` naming its values in ``cols`` (missing: ``null``)."""
    import pandas as pd

    if not cols:
        return pd.Series([""] * len(table), index=table.index)

    def name(v: Any) -> str:
        return "null" if v is None or (isinstance(v, float) and math.isnan(v)) else str(v)

    return table[list(cols)].apply(lambda r: sep.join(name(v) for v in r), axis=1)


def write_report(out: Path) -> list[Path]:
    """``results.parquet``, ``summary.csv`` and the plots of a study folder, from its runs.

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    write_results(out)
    table = results_table(out)
    summary = summarise(table)
    written = [out / "results.parquet", out / "summary.csv"]
    tmp = out / ".summary.csv.partial"
    summary.to_csv(tmp, index=False)
    tmp.replace(out / "summary.csv")
    params = [c for c in summary.columns if c.startswith("param.") and summary[c].nunique() > 1]
    for p in params:
        metrics = [m for m in REPORT_METRICS
                   if f"{m}_mean" in summary and summary[f"{m}_mean"].notna().any()]  # fmt: skip
        if not metrics:
            continue
        fig, axes = plt.subplots(len(metrics), 1, figsize=(7, 2.6 * len(metrics)), sharex=True,
                                 squeeze=False, layout="constrained")  # fmt: skip
        others = [q for q in params if q != p]
        runs = summary[summary["mode"] == "platoon"]
        base = summary[summary["mode"] == "baseline"]
        for ax, m in zip(axes[:, 0], metrics, strict=True):
            for i, (label, g) in enumerate(runs.groupby(_labels(runs, others, ", "))):
                g = g.sort_values(p)
                if g[f"{m}_mean"].isna().all():
                    continue
                ax.errorbar(g[p].astype(str), g[f"{m}_mean"], yerr=g[f"{m}_ci95"], capsize=3,
                            marker="o", color=f"C{i}",
                            label="platoon control" + (f" ({label})" if label else ""))  # fmt: skip
            what = "baseline: SUMO drives the trucks"
            if f"{m}_mean" in base and base[f"{m}_mean"].notna().any():
                if base[p].notna().all():  # a SUMO-side knob: the baseline varies with it
                    b = base.sort_values(p)
                    ax.errorbar(b[p].astype(str), b[f"{m}_mean"], yerr=b[f"{m}_ci95"],
                                capsize=3, marker="s", color="0.4", ls="--",
                                label=what)  # fmt: skip
                else:  # the baseline does not depend on it
                    for j, value in enumerate(base[f"{m}_mean"].dropna()):
                        ax.axhline(value, color="0.4", ls="--", lw=1,
                                   label=what if j == 0 else None)  # fmt: skip
            ax.set_ylabel(METRIC_LABELS.get(m, m), fontsize=8)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6)
        axes[-1, 0].set_xlabel(p.removeprefix("param."))
        fig.suptitle(f"{out.name}: mean and 95 % interval over seeds")
        path = out / f"{p.removeprefix('param.').replace('.', '_')}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def _main(argv: Iterable[str]) -> int:
    folder, out, spec = list(argv)
    return _one(Path(folder), Path(out), json.loads(spec))


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
