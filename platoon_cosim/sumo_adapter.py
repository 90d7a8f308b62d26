"""The one module that talks to SUMO: start and close it, read each step, take over and push.

Headless runs use **libsumo** (SUMO inside this process); ``gui=True`` runs the wheel's
``sumo-gui`` through **traci** (a socket). Both expose the same API, so :class:`SumoAdapter` holds
one object ``self._api`` (the ``libsumo`` module or a ``traci`` connection) and has one code path.
Nothing here decides anything: the step loop reads a :class:`WorldStep`, decides, and writes back
with :meth:`SumoAdapter.push_pose` / :meth:`SumoAdapter.set_speed`.

Conventions
-----------
SUMO's vehicle position is the **middle of the front bumper**, its angle is in **degrees, 0 =
north, clockwise**. The plant's pose is the **centre of gravity** with a heading ``psi`` in
radians from the +x axis, counter-clockwise. :func:`cog_to_sumo` and :func:`sumo_to_cog` convert.

What SUMO does with a pushed vehicle (measured with SUMO 1.28, see ``tests/test_sumo_adapter.py``)
-----------------------------------------------------------------------------------------------
* ``moveToXY(..., keepRoute=2)`` places the front bumper exactly at the given x, y (to machine
  precision) and reports exactly the given angle at the next step. The angle is only drawn and
  written (fcd): lane occupancy, leaders and collisions use the lane, the lateral offset of the
  front bumper and the vehicle's width, as if the vehicle were parallel to its lane.
* With keepRoute=2 any x, y is accepted (even far off the road: there is no error beyond
  ``matchThreshold``). While the vehicle's body overlaps a lane it is mapped onto the nearest lane
  (``lane_id``, ``lateral_offset`` valid). Once it is fully off the road its ``lane_id`` is ``""``
  (:attr:`VehicleReading.on_road` is False): other drivers no longer see it. A pushed vehicle never
  *arrives*: pushed past the end of its route it stays in the simulation, off the road, until it is
  released (SUMO then drives it off) or removed (:meth:`SumoAdapter.remove`).
* Speed: after ``moveToXY`` SUMO reports the distance moved along the lane divided by the step
  length, unless ``setSpeed`` was called, in which case it reports exactly the set speed (also in
  the fcd output). ``setPreviousSpeed`` is *not* needed; used alone it is harmful (SUMO then
  reports the distance-based speed and logs "emergency braking"). SUMO's reported acceleration is
  the difference of consecutive set speeds over the step. If the plant decelerates harder than the
  vType's ``emergencyDecel``, SUMO logs an "emergency braking" warning (harmless): give the
  controlled trucks' vType the plant's bounds.
* SUMO's lateral speed of a pushed vehicle is 0 (it does not difference the pushed positions).
* ``setSpeed`` with a negative value *releases* the speed; :meth:`SumoAdapter.push_pose` therefore
  clamps the plant's speed at 0.
* With the sublane model (``--lateral-resolution``) a vehicle whose body overlaps two lanes is on
  both: its *lane* is the one under the front bumper's centre, the other is its *shadow lane*, and
  drivers in either lane see it (they follow it, or pass it with a lateral clearance; a car that
  fits beside it may still squeeze past, as in reality). Without the sublane model SUMO keeps the
  truck on one lane only, and drivers on the other drive through its body, no collision reported.
* But SUMO recomputes the shadow lane of a ``moveToXY``-driven vehicle **only when a move puts it
  on another lane**. A truck pushed sideways inside its lane is therefore invisible to the lane
  it enters until its front bumper's centre crosses the line (half-way through a lane change),
  and afterwards it leaves a phantom on the lane it left (followers there keep braking for it).
  With ``sync_shadow_lanes`` (default) the adapter corrects this before each step: when a
  controlled truck's body starts or stops overlapping a neighbour lane, it is filed on that lane
  for an instant (``moveTo`` plus ``setLateralLanePosition`` with its true lateral position, so it
  does not move) and the pending push files it back, which makes SUMO recompute the shadow lane.
  The correction lags by one step and costs two TraCI calls per lane-boundary event.
* :attr:`WorldStep.time` is the time SUMO labels the state with in its outputs (fcd, collisions):
  ``simulation.getTime()`` after the step is already the *next* step's time, one step length more.
* SUMO counts a collision when a gap falls below ``collisionMinGapFactor * minGap`` of the
  follower, i.e. by default when a vehicle is *closer than its minGap* (2.5 m) to the one ahead,
  not only on contact. The adapter passes ``--collision.mingap-factor 0`` (unless the scenario
  sets it) so that a collision means physical overlap.
* ``simulation.getCollisions()`` returns a collision in every step for as long as the two
  vehicles overlap, with the data of the first contact.
  :attr:`WorldStep.collisions` reports each collision once, in the step it starts;
  :attr:`WorldStep.active_collisions` lists all that SUMO currently reports.
* ``vehicle.remove`` does not put the vehicle into SUMO's arrived list, and a vehicle removed while
  subscribed makes the next step fail ("Vehicle ... is not known"): :meth:`SumoAdapter.remove`
  unsubscribes first, and :attr:`WorldStep.arrived` also lists every vehicle that vanished.
* libsumo runs one simulation per process, and a second ``libsumo.start`` silently replaces the
  running one: the adapter refuses a second concurrent adapter instead.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import sys
import xml.etree.ElementTree as ET
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any, Literal

from platoon_cosim.errors import ScenarioError, SimulationError
from platoon_cosim.world import Collision, VehicleReading, WorldStep

__all__ = [
    "FCD_CHOICES",
    "FCD_FILE",
    "LEADER_LANE_CHANGE_MODE",
    "STUDY_OUTPUTS",
    "SumoAdapter",
    "check_action_step_length",
    "cog_to_sumo",
    "sumo_binary",
    "sumo_to_cog",
]

_log = logging.getLogger(__name__)

#: SUMO lane-change mode of a platoon's leader (:meth:`SumoAdapter.hold_lane`), by bit pairs
#: from bit 0 (TraCI docs, "lane change mode 0xb6"): strategic changes if not overriding TraCI
#: (01), no cooperative (00), speed-gain (00) or keep-right (00) changes, others' speeds and
#: brake gaps respected (10), sublane alignment as SUMO's default (01). SUMO's default is 1621.
LEADER_LANE_CHANGE_MODE = 0b01_10_00_00_00_01

# TraCI variable ids (traci/constants.py). Spelled out here so that importing this module loads
# neither libsumo nor traci; tests/test_sumo_adapter.py checks them against traci.constants.
_VAR_TYPE = 0x4F
_VAR_VEHICLECLASS = 0x49
_VAR_LENGTH = 0x44
_VAR_WIDTH = 0x4D
_VAR_MINGAP = 0x4C
_VAR_POSITION = 0x42
_VAR_ANGLE = 0x43
_VAR_SPEED = 0x40
_VAR_SPEED_LAT = 0x32
_VAR_LANE_ID = 0x51
_VAR_LANE_INDEX = 0x52
_VAR_ROAD_ID = 0x50
_VAR_LANEPOSITION = 0x56
_VAR_LANEPOSITION_LAT = 0xB8
_VAR_LAST_STEP_VEHICLE_ID_LIST = 0x12  # of an induction loop
_VAR_TIME = 0x66
_VAR_DEPARTED_VEHICLES_IDS = 0x74
_VAR_ARRIVED_VEHICLES_IDS = 0x7A
_VAR_TELEPORT_STARTING_VEHICLES_IDS = 0x76
_VAR_TELEPORT_ENDING_VEHICLES_IDS = 0x78
_VAR_MIN_EXPECTED_VEHICLES = 0x7D
_MOVE_NORMAL = 0x02  # vehicle.moveTo reason: a normal move (no teleport)
_INVALID = -1073741824.0  # libsumo.INVALID_DOUBLE_VALUE and INVALID_INT_VALUE (-2**30)

_SIMULATION_VARS = (
    _VAR_TIME,
    _VAR_DEPARTED_VEHICLES_IDS,
    _VAR_ARRIVED_VEHICLES_IDS,
    _VAR_TELEPORT_STARTING_VEHICLES_IDS,
    _VAR_TELEPORT_ENDING_VEHICLES_IDS,
    _VAR_MIN_EXPECTED_VEHICLES,
)

#: Variables subscribed for every vehicle (read each step in one batch).
_DYNAMIC_VARS = (
    _VAR_POSITION,
    _VAR_ANGLE,
    _VAR_SPEED,
    _VAR_SPEED_LAT,
    _VAR_LANE_ID,
    _VAR_LANE_INDEX,
    _VAR_ROAD_ID,
    _VAR_LANEPOSITION,
    _VAR_LANEPOSITION_LAT,
)

#: What SUMO's fcd output holds: the platoon's vehicles (default), every vehicle, or no fcd.
FCD_CHOICES = ("platoon", "all", "none")
#: SUMO's fcd output in ``output_dir`` (parquet; :func:`platoon_cosim.outputs.read_fcd` reads it).
FCD_FILE = "fcd.parquet"

#: Files ``study_outputs=True`` adds to ``output_dir`` (beside ``fcd.parquet``, ``tripinfo.xml``).
STUDY_OUTPUTS: Mapping[str, str] = MappingProxyType({
    "statistics": "statistics.xml",
    "edgedata": "edgedata.xml",
    "collisions": "collisions.xml",
    "emission_classes": "emission_classes.json",
})  # fmt: skip

#: Options the adapter adds unless the .sumocfg or ``extra_args`` set them.
_DEFAULTS: tuple[tuple[str, str], ...] = (
    ("lateral-resolution", "0.4"),  # the sublane model (DESIGN.md §3)
    ("collision.mingap-factor", "0"),  # a collision is contact, not "closer than minGap"
)


def cog_to_sumo(x: float, y: float, psi: float, cog_to_front: float) -> tuple[float, float, float]:
    """Convert a centre-of-gravity pose to SUMO's front-bumper position and angle.

    Parameters
    ----------
    x, y
        Centre of gravity [m].
    psi
        Heading [rad], from the +x axis, counter-clockwise.
    cog_to_front
        Distance from the centre of gravity to the front bumper along the heading [m].

    Returns
    -------
    tuple of float
        ``x_front, y_front`` [m] and SUMO's angle [deg], 0 = north (+y), clockwise, in [0, 360).
    """
    c, s = math.cos(psi), math.sin(psi)
    return x + cog_to_front * c, y + cog_to_front * s, (90.0 - math.degrees(psi)) % 360.0


def sumo_to_cog(
    x_front: float, y_front: float, angle_deg: float, cog_to_front: float
) -> tuple[float, float, float]:
    """Convert SUMO's front-bumper position and angle to a centre-of-gravity pose.

    Parameters
    ----------
    x_front, y_front
        SUMO's vehicle position (middle of the front bumper) [m].
    angle_deg
        SUMO's angle [deg], 0 = north, clockwise.
    cog_to_front
        Distance from the centre of gravity to the front bumper [m].

    Returns
    -------
    tuple of float
        ``x, y`` [m] and ``psi`` [rad] from +x, counter-clockwise, in [-pi, pi].
    """
    psi = math.remainder(math.radians(90.0 - angle_deg), math.tau)
    return x_front - cog_to_front * math.cos(psi), y_front - cog_to_front * math.sin(psi), psi


@dataclass(frozen=True, slots=True)
class _Static:
    """A vehicle's attributes that do not change while it drives (read once at departure)."""

    type_id: str
    vclass: str
    length: float
    width: float
    min_gap: float


def check_action_step_length(value: float, step_length: float) -> str | None:
    """Why ``value`` cannot be an action-step length for ``step_length``, or None if it can.

    SUMO's drivers decide every action step; it must be a positive whole multiple of the
    simulation's step length (both in seconds).
    """
    if not (isinstance(value, int | float) and not isinstance(value, bool)):
        return f"expected a number of seconds, got {value!r}"
    if not math.isfinite(value) or value <= 0.0:
        return f"expected a positive number of seconds, got {value!r}"
    n = value / step_length
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        return (
            f"expected a whole multiple of the step length {step_length:g} s, got {value:g} s "
            f"({n:.4g} steps)"
        )
    return None


def sumo_binary(gui: bool = False) -> Path:
    """The ``sumo`` (or ``sumo-gui``) executable of the ``eclipse-sumo`` wheel.

    Raises
    ------
    SimulationError
        If the wheel or the executable is missing.
    """
    try:
        import sumo  # type: ignore[import-untyped]  # the eclipse-sumo wheel
    except ImportError as e:
        raise SimulationError(
            "the eclipse-sumo wheel is not installed: pip install eclipse-sumo"
        ) from e
    name = "sumo-gui" if gui else "sumo"
    exe = Path(sumo.SUMO_HOME) / "bin" / (name + (".exe" if sys.platform == "win32" else ""))
    if not exe.exists():
        raise SimulationError(f"{name} not found at {exe}: reinstall the eclipse-sumo wheel")
    return exe


def _config_options(sumocfg: Path) -> set[str]:
    """Names of the options a .sumocfg sets (its elements below the root)."""
    try:
        root = ET.parse(sumocfg).getroot()
    except (ET.ParseError, OSError) as e:
        raise ScenarioError(sumocfg, "", f"cannot read the SUMO configuration: {e}") from e
    return {el.tag for el in root.iter() if el is not root}


def _args_options(args: Sequence[str]) -> set[str]:
    """Names of the options given in a command line (``--name value`` / ``--name=value``)."""
    return {a[2:].split("=", 1)[0] for a in args if a.startswith("--")}


def _load_libsumo() -> Any:
    """Import libsumo, keeping its import-time prints (a pyarrow version note) out of stdout."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        import libsumo
    if buf.getvalue().strip():
        _log.debug("libsumo: %s", buf.getvalue().strip())
    return libsumo


#: The adapter that currently runs SUMO in this process (libsumo allows only one).
_running: SumoAdapter | None = None
#: The ``--device.fcd.explicit`` list of this process's first libsumo simulation. libsumo keeps
#: it for every later simulation of the process, whatever their command line says (tested): a
#: later one with another platoon writes the fcd of every vehicle instead (``fcd_written``).
_libsumo_fcd_explicit: tuple[str, ...] | None = None


class SumoAdapter:
    """A running SUMO simulation, read in one batch per step.

    Parameters
    ----------
    sumocfg
        SUMO's configuration file.
    gui
        Run ``sumo-gui`` (through traci) instead of headless libsumo.
    seed
        SUMO's random seed (``--seed``); None keeps the configuration's.
    end
        End time (``--end``) [s]; None keeps the configuration's.
    output_dir
        If given, SUMO writes its fcd output ``fcd.parquet`` (see ``fcd``), ``tripinfo.xml``
        and ``summary.xml`` there (:func:`platoon_cosim.outputs.read_fcd` reads the fcd).
    fcd
        What the fcd output holds: ``"platoon"``, the vehicles of ``fcd_vehicles`` only
        (SUMO's ``--device.fcd.explicit``: SUMO writes nothing for the others); ``"all"``,
        every vehicle; ``"none"``, no fcd output. None (default) is ``"all"`` with
        ``study_outputs`` (its throughput and distances need every vehicle; anything else is
        refused there) and ``"platoon"`` otherwise. The file is parquet with SUMO's columns
        ``timestep_time, vehicle_id, vehicle_x, vehicle_y`` (float64, full precision),
        ``vehicle_angle, vehicle_speed, vehicle_pos`` (float32), ``vehicle_lane``, ...; unlike
        the XML fcd it has no rows for steps without a vehicle.
    fcd_vehicles
        The vehicles of ``fcd="platoon"``; None means ``watch``.
    action_step_length
        The background drivers' action-step length [s] (SUMO's
        ``--default.action-step-length``: how often they decide; a positive whole multiple of
        the step length). The vehicles of ``watch`` and ``fcd_vehicles`` keep deciding every
        step (``vehicle.setActionStepLength`` when they depart). None (default) leaves SUMO's
        default, the step length, and the command line as it was.
    study_outputs
        Also write the outputs of a traffic-impact study into ``output_dir`` (which it needs):
        an emissions device on every vehicle with its totals in ``tripinfo.xml``, which then
        also lists the vehicles still running at the end (``arrival="-1"``);
        ``statistics.xml`` (``--statistic-output``: collisions, teleports, emergency stops and
        braking, trip averages); ``edgedata.xml`` (``--edgedata-output``: SUMO's meandata of
        every edge, one interval over the whole run, all vehicles); ``collisions.xml``
        (``--collision-output``: each collision with its collider and victim); and, at the
        end, ``emission_classes.json`` (each vehicle type's ``vClass`` and the emission class
        SUMO used). :func:`platoon_cosim.traffic.traffic_metrics` reads them. Off by default:
        without it the command line and the outputs are exactly those of before.
    emission_classes
        Emission classes to give vehicle types at the start (vType id -> class, e.g.
        ``{"platoon_truck": "HBEFA4/RT_gt14-20t_Euro-VI_A-C"}``), through
        ``vehicletype.setEmissionClass``: the scenario's files stay as they are.
    extra_args
        More SUMO options, appended last (they override the configuration and the defaults).
    sync_shadow_lanes
        Keep SUMO's *shadow lane* of every taken-over vehicle right (module docstring): SUMO only
        recomputes it when a pushed vehicle changes its lane, so without this a truck moving
        sideways inside its lane is invisible to the lane it enters, and keeps a phantom on the
        lane it left. Only has an effect with the sublane model.
    watch
        Vehicles whose leader in their lane (within ``look_ahead``) and route
        :attr:`WorldStep.leaders` and :attr:`WorldStep.routes` report while they run.
    detectors
        Induction loops (E1) of the scenario's additional files whose passings
        :attr:`WorldStep.detections` reports (subscribed, read in the step's batch).
    look_ahead
        How far ahead of a watched vehicle its leader is looked for [m].
    backend
        ``"libsumo"`` or ``"traci"``; None picks libsumo headless and traci with the GUI.
        ``backend="traci"`` with ``gui=False`` runs the plain ``sumo`` binary over a socket (the
        GUI's code path, without a display).

    Notes
    -----
    Use it as a context manager; SUMO starts on ``__enter__`` and is always closed on
    ``__exit__``, also after an exception. The adapter adds ``--collision.action warn``,
    ``--no-step-log``, ``--duration-log.disable true``, and, unless the configuration or
    ``extra_args`` set them, ``--lateral-resolution 0.4`` (the sublane model) and
    ``--collision.mingap-factor 0`` (module docstring); with the GUI ``--start`` and, unless set,
    ``--quit-on-end true``.
    """

    def __init__(
        self,
        sumocfg: Path,
        *,
        gui: bool = False,
        seed: int | None = None,
        end: float | None = None,
        output_dir: Path | None = None,
        study_outputs: bool = False,
        fcd: Literal["platoon", "all", "none"] | None = None,
        fcd_vehicles: Collection[str] | None = None,
        action_step_length: float | None = None,
        emission_classes: Mapping[str, str] | None = None,
        extra_args: Sequence[str] = (),
        sync_shadow_lanes: bool = True,
        watch: Collection[str] = (),
        detectors: Collection[str] = (),
        look_ahead: float = 150.0,
        backend: Literal["libsumo", "traci"] | None = None,
    ) -> None:
        self.sumocfg = Path(sumocfg).resolve()
        self.gui = gui
        self.seed = seed
        self.end = end
        self.output_dir = None if output_dir is None else Path(output_dir).resolve()
        if study_outputs and self.output_dir is None:
            raise ValueError("study_outputs needs an output_dir to write into")
        self.study_outputs = bool(study_outputs)
        if fcd is None:
            fcd = "all" if self.study_outputs else "platoon"
        if fcd not in FCD_CHOICES:
            raise ValueError(f"fcd must be one of {', '.join(FCD_CHOICES)}, got {fcd!r}")
        if self.study_outputs and fcd != "all":
            raise ValueError(
                f"study_outputs needs the fcd of every vehicle (fcd='all'), got fcd={fcd!r}"
            )
        self.fcd: Literal["platoon", "all", "none"] = fcd
        if action_step_length is not None:
            action_step_length = float(action_step_length)
            if not math.isfinite(action_step_length) or action_step_length <= 0.0:
                raise ValueError(
                    f"action_step_length must be a positive number of seconds, got "
                    f"{action_step_length!r}"
                )
        self.action_step_length = action_step_length
        self.emission_classes = MappingProxyType(dict(emission_classes or {}))
        self.extra_args = tuple(str(a) for a in extra_args)
        self.sync_shadow_lanes = sync_shadow_lanes
        self.watch = set(watch)  # watch_vehicle adds to it
        self.fcd_vehicles = tuple(
            dict.fromkeys(sorted(self.watch) if fcd_vehicles is None else fcd_vehicles)
        )
        self.detectors = tuple(dict.fromkeys(detectors))
        self.look_ahead = float(look_ahead)
        if backend is None:
            backend = "traci" if gui else "libsumo"
        if backend not in ("libsumo", "traci"):
            raise ValueError(f"backend must be 'libsumo' or 'traci', got {backend!r}")
        if gui and backend == "libsumo":
            raise ValueError("the GUI needs backend='traci' (libsumo runs headless)")
        self.backend: Literal["libsumo", "traci"] = backend
        #: SUMO's step length [s], known once SUMO runs.
        self.step_length = math.nan
        self._api: Any = None
        self._label = f"platoon-cosim-{os.getpid()}-{id(self)}"
        self._own_step = set(self.fcd_vehicles) | self.watch
        self._reset()

    def _reset(self) -> None:
        """Forget everything about a previous run (start() calls it)."""
        self._static: dict[str, _Static] = {}
        self._colours: dict[str, tuple[int, ...]] = {}  # own colours of the vehicles coloured
        self._held: dict[str, tuple[int, float]] = {}  # held in lane: (lane-change mode, sigma)
        self._controlled: dict[str, tuple[int, int]] = {}  # id -> (speed mode, lane-change mode)
        self._removed: list[str] = []
        # poses pushed for the next step: vid -> (x_front, y_front, angle [deg], speed [m/s])
        self._moves: dict[str, tuple[float, float, float, float]] = {}
        self._last: WorldStep | None = None
        self._collision_keys: set[tuple[str, str, str, str, float]] = set()
        self._end = -1.0
        self._lane_widths: dict[str, float] = {}
        self._lane_numbers: dict[str, int] = {}
        self._sublane = False
        self._routes: dict[str, tuple[str, ...]] = {}  # of the watched vehicles running
        self._on_detector: dict[str, frozenset[str]] = {d: frozenset() for d in self.detectors}
        #: Number of shadow-lane corrections made (see ``sync_shadow_lanes``).
        self.shadow_fixes = 0
        #: The random seed SUMO runs with (``seed``, else the configuration's; None if SUMO
        #: draws one, ``--random``), known once SUMO runs.
        self.seed_used: int | None = None

    # ------------------------------------------------------------------ life cycle
    def command(self) -> list[str]:
        """The SUMO command line this adapter runs (binary first)."""
        if not self.sumocfg.is_file():
            raise ScenarioError(self.sumocfg, "", "the SUMO configuration file does not exist")
        given = _config_options(self.sumocfg) | _args_options(self.extra_args)
        cmd = [str(sumo_binary(self.gui)), "-c", str(self.sumocfg)]
        cmd += ["--collision.action", "warn", "--no-step-log", "--duration-log.disable", "true"]
        for name, value in _DEFAULTS:
            if name not in given:
                cmd += [f"--{name}", value]
        if self.seed is not None:
            cmd += ["--seed", str(int(self.seed))]
        if self.end is not None:
            cmd += ["--end", repr(float(self.end))]
        if self.action_step_length is not None:
            cmd += ["--default.action-step-length", repr(self.action_step_length)]
        if self.output_dir is not None:
            out = self.output_dir
            fcd = self.fcd_written
            if fcd != "none":
                cmd += ["--fcd-output", str(out / FCD_FILE), "--fcd-output.geo", "false"]
            if fcd == "platoon":  # SUMO writes the vehicles with an fcd device only
                cmd += ["--device.fcd.explicit", ",".join(self.fcd_vehicles)]
            cmd += ["--tripinfo-output", str(out / "tripinfo.xml")]
            cmd += ["--summary-output", str(out / "summary.xml")]
        if self.study_outputs and self.output_dir is not None:
            out = self.output_dir
            cmd += ["--tripinfo-output.write-unfinished", "true"]
            cmd += ["--device.emissions.probability", "1"]  # emissions in tripinfo (mg)
            cmd += ["--statistic-output", str(out / STUDY_OUTPUTS["statistics"])]
            cmd += ["--edgedata-output", str(out / STUDY_OUTPUTS["edgedata"])]
            cmd += ["--collision-output", str(out / STUDY_OUTPUTS["collisions"])]
        if self.gui:
            # start at once, and close the window at the end: sumo-gui otherwise stays open
            # after the last step and closing the connection waits for a person to close it
            cmd += ["--start"] + ([] if "quit-on-end" in given else ["--quit-on-end", "true"])
        return cmd + list(self.extra_args)

    @property
    def fcd_written(self) -> Literal["platoon", "all", "none"]:
        """What the fcd output holds: ``fcd``, but ``"all"`` where libsumo cannot do ``platoon``.

        libsumo keeps the fcd vehicle list of the first simulation of a process for all later
        ones: a later libsumo simulation whose platoon differs writes every vehicle (nothing of
        the platoon is lost; logged when it starts).
        """
        first = _libsumo_fcd_explicit
        if (
            self.fcd == "platoon"
            and self.backend == "libsumo"
            and first is not None
            and set(first) != set(self.fcd_vehicles)
        ):
            return "all"
        return self.fcd

    @property
    def running(self) -> bool:
        """Whether this adapter's SUMO runs."""
        return self._api is not None

    def start(self) -> SumoAdapter:
        """Start SUMO (done by ``__enter__``).

        Raises
        ------
        SimulationError
            If another adapter runs in this process, or SUMO does not start.
        ScenarioError
            If the configuration file is missing or not XML.
        """
        global _running
        if self._api is not None:
            raise SimulationError("this SUMO adapter is already running")
        if _running is not None:
            raise SimulationError(
                f"a SUMO simulation ({_running.sumocfg}) is already running in this process; "
                "libsumo runs one at a time: close it first (leave its `with` block)"
            )
        cmd = self.command()
        self._reset()
        if self.output_dir is not None:
            self.output_dir.mkdir(parents=True, exist_ok=True)
        _log.debug("starting SUMO: %s", " ".join(cmd))
        try:
            if self.backend == "libsumo":
                api = _load_libsumo()
                api.start(cmd)
            else:
                import traci

                traci.start(cmd, label=self._label)
                api = traci.getConnection(self._label)
        except Exception as e:  # libsumo.TraCIException, traci.FatalTraCIError, OSError
            raise SimulationError(
                f"SUMO did not start with {self.sumocfg}: {e} (SUMO's own messages are above)"
            ) from e
        self._api = api
        _running = self
        if self.backend == "libsumo" and self.output_dir is not None:
            global _libsumo_fcd_explicit
            if self.fcd_written == "platoon" and _libsumo_fcd_explicit is None:
                _libsumo_fcd_explicit = self.fcd_vehicles
            elif self.fcd_written != self.fcd:
                _log.warning(
                    "%s: the fcd output holds every vehicle, not the platoon's: libsumo keeps the "
                    "fcd vehicles of this process's first simulation (%s)",
                    self.sumocfg, ", ".join(_libsumo_fcd_explicit or ()),
                )  # fmt: skip
        try:
            self.step_length = float(api.simulation.getDeltaT())
            self._end = float(api.simulation.getEndTime())  # -1: none
            self._sublane = float(api.simulation.getOption("lateral-resolution")) > 0.0
            if self.action_step_length is not None:
                why = check_action_step_length(self.action_step_length, self.step_length)
                if why is not None:
                    raise SimulationError(f"action_step_length: {why}")
            if str(api.simulation.getOption("random")).lower() not in ("true", "1"):
                self.seed_used = int(float(api.simulation.getOption("seed")))
            api.simulation.subscribe(_SIMULATION_VARS)
            self._set_emission_classes(api)
            known = set(api.inductionloop.getIDList())
            for det in self.detectors:
                if det not in known:
                    raise SimulationError(
                        f"SUMO has no induction loop {det!r} (its additional files define "
                        f"{', '.join(sorted(known)) or 'none'})"
                    )
                api.inductionloop.subscribe(det, (_VAR_LAST_STEP_VEHICLE_ID_LIST,))
            for vid in api.vehicle.getIDList():  # vehicles of a loaded state
                self._subscribe(vid)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Close SUMO (idempotent; done by ``__exit__``)."""
        global _running
        api, self._api = self._api, None
        if _running is self:
            _running = None
        if api is None:
            return
        if self.study_outputs:
            self._write_emission_classes(api)
        try:
            api.close()
        except Exception as e:  # closing a SUMO that already failed
            _log.debug("closing SUMO: %s", e)

    def _set_emission_classes(self, api: Any) -> None:
        """Give the vehicle types of ``emission_classes`` their class (at the start)."""
        known = set(api.vehicletype.getIDList()) if self.emission_classes else set()
        for type_id, cls in self.emission_classes.items():
            if type_id not in known:
                raise SimulationError(
                    f"emission_classes: SUMO has no vehicle type {type_id!r} at the start "
                    f"(it knows {', '.join(sorted(known))})"
                )
            try:
                api.vehicletype.setEmissionClass(type_id, cls)
            except Exception as e:
                raise SimulationError(
                    f"emission_classes: SUMO does not know the emission class {cls!r} for "
                    f"{type_id!r}: {e} (e.g. HBEFA4/RT_gt14-20t_Euro-VI_A-C, HBEFA3/HDV_D_EU6)"
                ) from e

    def _write_emission_classes(self, api: Any) -> None:
        """Write ``emission_classes.json``: each vehicle type's vClass and emission class."""
        if self.output_dir is None:
            return
        try:
            vt = api.vehicletype
            table = {
                t: {
                    "vclass": str(vt.getVehicleClass(t)),
                    "emission_class": str(vt.getEmissionClass(t)),
                }
                for t in sorted(vt.getIDList())
            }
            path = self.output_dir / STUDY_OUTPUTS["emission_classes"]
            path.write_text(json.dumps(table, indent=1) + "\n")
        except Exception as e:  # a SUMO that already failed: leave the file out
            _log.warning("emission classes not written: %s", e)

    def __enter__(self) -> SumoAdapter:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ reading
    def _require(self) -> Any:
        if self._api is None:
            raise SimulationError("SUMO is not running: use the adapter in a `with` block")
        return self._api

    def _subscribe(self, vid: str) -> None:
        v = self._api.vehicle
        v.subscribe(vid, _DYNAMIC_VARS)
        self._static[vid] = _Static(
            type_id=v.getTypeID(vid),
            vclass=v.getVehicleClass(vid),
            length=float(v.getLength(vid)),
            width=float(v.getWidth(vid)),
            min_gap=float(v.getMinGap(vid)),
        )
        if vid in self.watch:
            self._routes[vid] = tuple(v.getRoute(vid))
        if self.action_step_length is not None and vid in self._own_step:
            v.setActionStepLength(vid, self.step_length, True)  # the platoon decides every step

    def step(self) -> WorldStep:
        """Advance SUMO by one step and read everything.

        Returns
        -------
        WorldStep
            All vehicles (from the per-vehicle subscriptions, one batch), the departed, arrived
            and teleporting ids, and the collisions.

        Raises
        ------
        SimulationError
            If SUMO fails (the message says why).
        """
        api = self._require()
        last = self._last
        if self.sync_shadow_lanes and self._sublane and last is not None:
            # just before the step, so that queries between two steps see SUMO's plain state
            for vid in self._controlled:
                veh = last.vehicles.get(vid)
                if veh is not None and veh.on_road:
                    self._sync_shadow_lane(veh)
        moves, self._moves = self._moves, {}
        for vid, (xf, yf, angle, speed) in moves.items():
            try:
                api.vehicle.moveToXY(vid, "", -1, xf, yf, angle, keepRoute=2)
                api.vehicle.setSpeed(vid, speed)
            except Exception as e:
                raise SimulationError(f"cannot move {vid!r} to ({xf:.2f}, {yf:.2f}): {e}") from e
        try:
            api.simulationStep()
            sim = api.simulation.getSubscriptionResults()
            departed = tuple(sim[_VAR_DEPARTED_VEHICLES_IDS])
            for vid in departed:
                self._subscribe(vid)
            results = api.vehicle.getAllSubscriptionResults()
            raw_collisions = api.simulation.getCollisions()
            detections = self._detections(api)
        except SimulationError:
            raise
        except Exception as e:
            raise SimulationError(f"SUMO failed in its step: {e}") from e
        # the state just read is SUMO's state *at* getTime() - deltaT: the time its outputs (fcd,
        # collisions, tripinfo) label it with; getTime() is already the next step's time
        now = float(sim[_VAR_TIME])
        t = round(now - self.step_length, 9)
        finished = int(sim[_VAR_MIN_EXPECTED_VEHICLES]) <= 0 or (
            self._end >= 0.0 and now >= self._end - 1e-9
        )
        vehicles: dict[str, VehicleReading] = {}
        for vid, r in results.items():
            st = self._static.get(vid)
            if st is None:  # subscribed by someone else: skip rather than guess
                continue
            vehicles[vid] = _vehicle(vid, st, r)
        arrived = list(sim[_VAR_ARRIVED_VEHICLES_IDS]) + self._removed
        self._removed = []
        gone = [vid for vid in self._static if vid not in vehicles]
        arrived += [vid for vid in gone if vid not in arrived]
        for vid in gone:
            del self._static[vid]
            self._controlled.pop(vid, None)
            self._routes.pop(vid, None)
        active = tuple(
            Collision(c.collider, c.victim, c.type, t, c.lane, float(c.pos)) for c in raw_collisions
        )
        # SUMO repeats a collision with the data of its first contact while it lasts: new ones
        # are those not reported in the previous step
        keys = [(c.collider, c.victim, c.type, c.lane, c.pos) for c in active]
        new = tuple(
            c for c, key in zip(active, keys, strict=True) if key not in self._collision_keys
        )
        self._collision_keys = set(keys)
        step = WorldStep(
            time=t,
            vehicles=MappingProxyType(vehicles),
            departed=departed,
            arrived=tuple(arrived),
            teleport_starting=tuple(sim[_VAR_TELEPORT_STARTING_VEHICLES_IDS]),
            teleport_ending=tuple(sim[_VAR_TELEPORT_ENDING_VEHICLES_IDS]),
            collisions=new,
            active_collisions=active,
            finished=finished,
            leaders=MappingProxyType(self._leaders(vehicles)),
            detections=MappingProxyType(detections),
            routes=MappingProxyType(dict(self._routes)),
        )
        self._last = step
        return step

    def _leaders(self, vehicles: Mapping[str, VehicleReading]) -> dict[str, Any]:
        """The leader of each watched vehicle on the road (:meth:`leader`)."""
        return {
            vid: self.leader(vid, self.look_ahead) if vehicles[vid].on_road else None
            for vid in self.watch
            if vid in vehicles
        }

    def _detections(self, api: Any) -> dict[str, tuple[str, ...]]:
        """The vehicles that reached each induction loop in this step (first step on it)."""
        if not self.detectors:
            return {}
        results = api.inductionloop.getAllSubscriptionResults()
        out = {}
        for det in self.detectors:
            now = tuple(results.get(det, {}).get(_VAR_LAST_STEP_VEHICLE_ID_LIST, ()))
            before = self._on_detector[det]
            new = tuple(v for v in now if v not in before)
            if new:
                out[det] = new
            self._on_detector[det] = frozenset(now)
        return out

    def _lane_width(self, lane_id: str) -> float:
        w = self._lane_widths.get(lane_id)
        if w is None:
            w = self._lane_widths[lane_id] = float(self._api.lane.getWidth(lane_id))
        return w

    def _lane_number(self, edge_id: str) -> int:
        n = self._lane_numbers.get(edge_id)
        if n is None:
            n = self._lane_numbers[edge_id] = int(self._api.edge.getLaneNumber(edge_id))
        return n

    def shadow_lane(self, vid: str) -> str:
        """SUMO's shadow lane of ``vid``: the second lane its body occupies ("" if none)."""
        return str(self._require().vehicle.getShadowLaneID(vid))

    def _sync_shadow_lane(self, veh: VehicleReading) -> None:
        """Make SUMO's shadow lane of a pushed vehicle match the lanes its body overlaps.

        SUMO recomputes the shadow lane of a vehicle moved by ``moveToXY`` only when the move puts
        it on another lane. When the body starts or stops overlapping a neighbour lane while the
        front bumper stays on its lane, the vehicle is filed on that neighbour lane for a moment
        (``moveTo`` plus its true lateral position in that lane's coordinates, so it does not move)
        and the next push files it back: a lane switch, after which SUMO's shadow lane is right.
        """
        api = self._api
        half = 0.5 * self._lane_width(veh.lane_id)
        side = 1 if veh.lateral_offset > 0.0 else -1
        want = ""
        if abs(veh.lateral_offset) + 0.5 * veh.width > half + 1e-6:
            idx = veh.lane_index + side
            if 0 <= idx < self._lane_number(veh.edge_id):
                want = f"{veh.edge_id}_{idx}"
        try:
            have = str(api.vehicle.getShadowLaneID(veh.id))
            if have == want:
                return
            other = want or have
            if not other.startswith(veh.edge_id + "_"):
                return  # a shadow on another edge (junctions): leave it to SUMO
            other_side = 1 if int(other.rsplit("_", 1)[1]) > veh.lane_index else -1
            shift = half + 0.5 * self._lane_width(other)  # between the two centrelines
            api.vehicle.moveTo(veh.id, other, veh.lane_position, _MOVE_NORMAL)
            api.vehicle.setLateralLanePosition(veh.id, veh.lateral_offset - other_side * shift)
            self.shadow_fixes += 1
        except Exception as e:  # never let the correction stop a run
            _log.debug("shadow lane of %s not corrected: %s", veh.id, e)

    # ------------------------------------------------------------------ writing
    def take_over(self, vid: str) -> None:
        """Take vehicle ``vid`` from SUMO's driver models: from now on the caller moves it.

        Sets speed mode 0 (no safe-speed, acceleration or right-of-way checks) and lane-change
        mode 0 (no lane changes and no lateral alignment of its own), and holds its current speed
        (``setSpeed``) so that a step without a push keeps it at constant speed. Push it every step
        with :meth:`push_pose`.
        """
        api = self._require()
        v = api.vehicle
        try:
            if vid not in self._controlled:
                self._controlled[vid] = (int(v.getSpeedMode(vid)), int(v.getLaneChangeMode(vid)))
            v.setSpeedMode(vid, 0)
            v.setLaneChangeMode(vid, 0)
            v.setSpeed(vid, max(0.0, float(v.getSpeed(vid))))
        except Exception as e:
            raise SimulationError(f"cannot take over vehicle {vid!r}: {e}") from e

    def release(self, vid: str) -> None:
        """Give vehicle ``vid`` back to SUMO's driver models (its modes from before take-over)."""
        api = self._require()
        self._moves.pop(vid, None)
        speed_mode, lc_mode = self._controlled.pop(vid, (31, 1621))  # SUMO's defaults
        try:
            api.vehicle.setSpeed(vid, -1.0)  # back to car following
            api.vehicle.setSpeedMode(vid, speed_mode)
            api.vehicle.setLaneChangeMode(vid, lc_mode)
        except Exception as e:
            raise SimulationError(f"cannot release vehicle {vid!r}: {e}") from e

    def push_pose(
        self, vid: str, x: float, y: float, psi: float, speed: float, cog_to_front: float
    ) -> None:
        """Place vehicle ``vid`` at the plant's pose for the next step.

        Parameters
        ----------
        vid
            A vehicle taken over with :meth:`take_over`.
        x, y, psi
            The plant's centre of gravity [m] and heading [rad from +x, CCW].
        speed
            The plant's speed [m/s]; SUMO reports it at the next step (clamped at 0: a negative
            ``setSpeed`` would hand the speed back to SUMO).
        cog_to_front
            Centre of gravity to front bumper [m].

        Notes
        -----
        ``moveToXY(vid, "", -1, x_front, y_front, angle, keepRoute=2)`` then ``setSpeed``: SUMO maps
        the vehicle onto the nearest lane (any edge; off the road it stays where it is put, see the
        module docstring). Takes effect in the next :meth:`step`, which sends it to SUMO just
        before stepping: a pose pushed after the last step is dropped with the simulation.
        (libsumo keeps a pending ``moveToXY`` in process-wide state: sent after the last step,
        it was applied to the vehicle of that id in the *next* simulation of the process, which
        then started off the road.)
        """
        self._require()
        if vid not in self._static:
            raise SimulationError(f"cannot move {vid!r}: there is no such vehicle in SUMO")
        xf, yf, angle = cog_to_sumo(x, y, psi, cog_to_front)
        self._moves[vid] = (xf, yf, angle, max(0.0, float(speed)))

    def watch_vehicle(self, vid: str) -> None:
        """Watch running vehicle ``vid`` from the next step on, as those of ``watch`` are.

        Its leader and route are in every :class:`~platoon_cosim.world.WorldStep` from then on,
        and with an action-step length it decides every step (a platoon-capable truck the
        formation layer may take into a platoon).
        """
        if vid in self.watch:
            return
        api = self._require()
        self.watch.add(vid)
        self._own_step.add(vid)
        if vid not in self._static:  # not running (yet): subscribed at its departure
            return
        try:
            self._routes[vid] = tuple(api.vehicle.getRoute(vid))
            if self.action_step_length is not None:
                api.vehicle.setActionStepLength(vid, self.step_length, True)
        except Exception as e:
            raise SimulationError(f"cannot watch vehicle {vid!r}: {e}") from e

    def set_colour(self, vid: str, rgba: tuple[int, int, int, int] | None) -> None:
        """Colour vehicle ``vid`` as its platoon's (``setColor``); None gives back its own colour.

        Its own colour is read the first time it is coloured. A vehicle that has left SUMO is
        left alone.
        """
        api = self._require()
        if vid not in self._static:
            self._colours.pop(vid, None)
            return
        try:
            if rgba is None:
                own = self._colours.pop(vid, None)
                if own is not None:
                    api.vehicle.setColor(vid, own)
                return
            if vid not in self._colours:
                self._colours[vid] = tuple(api.vehicle.getColor(vid))
            api.vehicle.setColor(vid, rgba)
        except Exception as e:
            raise SimulationError(f"cannot colour vehicle {vid!r}: {e}") from e

    def set_accel(self, vid: str, accel: float) -> None:
        """Set the acceleration ability of SUMO-driven vehicle ``vid`` [m/s^2] (``setAccel``)."""
        api = self._require()
        try:
            api.vehicle.setAccel(vid, float(accel))
        except Exception as e:
            raise SimulationError(f"cannot set the acceleration of {vid!r}: {e}") from e

    def hold_lane(self, vid: str) -> None:
        """Keep SUMO-driven vehicle ``vid`` in its lane but for its route (a platoon's leader).

        Lane-change mode :data:`LEADER_LANE_CHANGE_MODE`: strategic changes only (its route's),
        no cooperative, speed-gain or keep-right changes. A leader that overtakes leaves its
        followers behind (Plexe's whole-platoon lane changes collided, plexe#32). Its driver's
        imperfection (``sigma``, dawdling) is set to 0: a leader drives as on cruise control,
        and its members' errors do not follow a random speed.
        """
        api = self._require()
        try:
            if vid not in self._held:
                self._held[vid] = (int(api.vehicle.getLaneChangeMode(vid)),
                                   float(api.vehicle.getImperfection(vid)))  # fmt: skip
            api.vehicle.setLaneChangeMode(vid, LEADER_LANE_CHANGE_MODE)
            api.vehicle.setImperfection(vid, 0.0)  # no dawdling: a leader on cruise control
        except Exception as e:
            raise SimulationError(f"cannot hold vehicle {vid!r} in its lane: {e}") from e

    def free_lane(self, vid: str) -> None:
        """Undo :meth:`hold_lane`: ``vid``'s lane-change mode and imperfection as before it.

        A vehicle no longer in SUMO, or never held, is left alone.
        """
        api = self._require()
        own = self._held.pop(vid, None)
        if own is None or vid not in self._static:
            return
        try:
            api.vehicle.setLaneChangeMode(vid, own[0])
            api.vehicle.setImperfection(vid, own[1])
        except Exception as e:
            raise SimulationError(f"cannot free vehicle {vid!r}'s lane: {e}") from e

    def set_speed(self, vid: str, speed: float) -> None:
        """Ask SUMO to drive vehicle ``vid`` at ``speed`` [m/s] (its own models still drive it).

        SUMO keeps this speed until told otherwise (its speed mode still applies: safe gaps,
        acceleration bounds). A negative ``speed`` hands the speed back to SUMO's car following.
        """
        api = self._require()
        try:
            api.vehicle.setSpeed(vid, float(speed) if speed >= 0.0 else -1.0)
        except Exception as e:
            raise SimulationError(f"cannot set the speed of vehicle {vid!r}: {e}") from e

    def max_speed(self, vid: str) -> float:
        """Vehicle ``vid``'s speed limiter, SUMO's ``maxSpeed`` of it (its vType's) [m/s].

        A query (``vehicle.getMaxSpeed``): the loop reads it once, at the truck's take-over.
        """
        api = self._require()
        try:
            return float(api.vehicle.getMaxSpeed(vid))
        except Exception as e:
            raise SimulationError(f"cannot read the maxSpeed of vehicle {vid!r}: {e}") from e

    def remove(self, vid: str) -> None:
        """Remove vehicle ``vid`` from the simulation (listed in the next step's ``arrived``)."""
        api = self._require()
        try:
            api.vehicle.unsubscribe(vid)  # else SUMO's next step fails on the dead subscription
            api.vehicle.remove(vid)
        except Exception as e:
            raise SimulationError(f"cannot remove vehicle {vid!r}: {e}") from e
        self._static.pop(vid, None)
        self._controlled.pop(vid, None)
        self._moves.pop(vid, None)
        self._removed.append(vid)

    @property
    def controlled(self) -> frozenset[str]:
        """Ids of the vehicles taken over (and not released)."""
        return frozenset(self._controlled)

    # ------------------------------------------------------------------ neighbourhood
    def _min_gap(self, vid: str) -> float:
        st = self._static.get(vid)
        return st.min_gap if st is not None else float(self._api.vehicle.getMinGap(vid))

    def leader(self, vid: str, distance: float) -> tuple[str, float] | None:
        """The vehicle ahead of ``vid`` in its lane within ``distance`` [m], or None.

        Returns
        -------
        tuple or None
            ``(id, gap)`` with the **bumper-to-bumper** gap [m] (SUMO's ``getLeader`` distance plus
            ``vid``'s minGap, which SUMO subtracts).
        """
        api = self._require()
        try:
            r = api.vehicle.getLeader(vid, float(distance))
        except Exception as e:
            raise SimulationError(f"cannot read the leader of {vid!r}: {e}") from e
        if not r or not r[0]:
            return None
        gap = float(r[1]) + self._min_gap(vid)
        return (str(r[0]), gap) if gap <= distance else None  # SUMO may look further


def _number(value: float) -> float:
    """SUMO's invalid marker (-2**30) as NaN."""
    return math.nan if value == _INVALID else float(value)


def _vehicle(vid: str, st: _Static, r: Mapping[int, Any]) -> VehicleReading:
    """A :class:`VehicleReading` from one subscription result (the hot path of every step).

    On a lane SUMO's values are all valid (libsumo and traci give Python floats and strs); off
    the road the lane's values are SUMO's invalid marker, and the position may be too.
    """
    lane_id = r[_VAR_LANE_ID]
    x, y = r[_VAR_POSITION][:2]
    if lane_id:
        return VehicleReading(vid, st.type_id, st.vclass, x, y, r[_VAR_ANGLE], r[_VAR_SPEED],
                           r[_VAR_SPEED_LAT], lane_id, r[_VAR_LANE_INDEX], r[_VAR_ROAD_ID],
                           r[_VAR_LANEPOSITION], r[_VAR_LANEPOSITION_LAT], st.length,
                           st.width)  # fmt: skip
    return VehicleReading(vid, st.type_id, st.vclass, _number(x), _number(y),
                       _number(r[_VAR_ANGLE]), _number(r[_VAR_SPEED]), _number(r[_VAR_SPEED_LAT]),
                       "", -1, str(r[_VAR_ROAD_ID]), math.nan, math.nan, st.length,
                       st.width)  # fmt: skip
