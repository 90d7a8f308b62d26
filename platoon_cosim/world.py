"""The world a platoon drives in, as the step loop sees it: SUMO, or the plant alone.

One step loop (:func:`platoon_cosim.loop.drive`) serves two worlds:

* SUMO (:class:`platoon_cosim.sumo_adapter.SumoAdapter`): the network, the background traffic,
  the leader's human driver, induction loops;
* the plant alone (:class:`platoon_cosim.plant_world.PlantWorld`): a straight road, a leader on
  its speed profile, background vehicles at constant speeds.

Each step the loop calls :meth:`World.step` once and gets a :class:`WorldStep`: every vehicle's
reading in SUMO's conventions (front bumper, angle in degrees clockwise from north), who departed
and arrived, the collisions, the vehicle ahead of each watched vehicle in its lane, and the
vehicles that reached each induction loop. From it and the trucks' plants the loop builds the one
:class:`Observation` of the step, in road coordinates, from which the controller decides and the
manoeuvre triggers (:mod:`platoon_cosim.triggers`) fire. The loop then writes back through
:meth:`World.push_pose`, :meth:`World.set_speed`, :meth:`World.take_over` and
:meth:`World.release`. No other call reaches the world.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

if TYPE_CHECKING:
    from controllers.coordinator import RoadState
    from controllers.speed_limits import SpeedLimits

__all__ = ["Collision", "Observation", "VehicleReading", "World", "WorldStep"]


class VehicleReading(NamedTuple):
    """One vehicle as the world reports it after a step (plain numbers, SUMO's conventions).

    Off the road (:attr:`on_road` False) ``lane_id`` is ``""``, ``lane_index`` is -1 and
    ``lane_position``/``lateral_offset`` are NaN. A named tuple, not a dataclass: one is built for
    every vehicle in every step, and a tuple is built several times faster.
    """

    id: str
    type_id: str
    vclass: str
    x: float  # front bumper [m]
    y: float  # front bumper [m]
    angle: float  # [deg], 0 = north, clockwise
    speed: float  # [m/s]
    lateral_speed: float  # [m/s] (0 for a pushed vehicle)
    lane_id: str
    lane_index: int  # 0 = rightmost
    edge_id: str
    lane_position: float  # front bumper's distance from the lane's start [m]
    lateral_offset: float  # front bumper's offset from the lane's centreline, left positive [m]
    length: float  # [m]
    width: float  # [m]

    @property
    def on_road(self) -> bool:
        """Whether the vehicle is on a lane (others can see it)."""
        return self.lane_id != ""


@dataclass(frozen=True, slots=True)
class Collision:
    """A collision as the world reports it."""

    collider: str  # the vehicle behind (or the one that caused it)
    victim: str
    type: str  # SUMO's collision type: "collision", "frontal", "side", "junction", ...
    time: float  # simulation time of the step in which it was first reported [s]
    lane: str  # lane id
    pos: float = math.nan  # position on the lane [m]


@dataclass(frozen=True)
class WorldStep:
    """Everything read from the world after one step."""

    time: float  # time of this state [s] (SUMO: the label of its outputs, getTime() - step)
    vehicles: Mapping[str, VehicleReading]  # every vehicle in the world (read-only mapping)
    departed: tuple[str, ...]  # inserted in this step
    arrived: tuple[str, ...]  # left in this step (arrived, removed, vanished)
    teleport_starting: tuple[str, ...]
    teleport_ending: tuple[str, ...]
    collisions: tuple[Collision, ...]  # collisions that started in this step (each reported once)
    active_collisions: tuple[Collision, ...] = ()  # every collision the world reports now
    # the world is done: no vehicle runs or waits for insertion, or the end time is reached
    finished: bool = False
    # the vehicle ahead of each watched vehicle in its lane (sublane-aware), within the world's
    # look-ahead: (id, bumper-to-bumper gap [m]), None if there is none
    leaders: Mapping[str, tuple[str, float] | None] = field(default_factory=dict)
    # the vehicles that reached each induction loop in this step, by detector id
    detections: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    # the route (edge ids) of each watched vehicle, as the world drives it
    routes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


class World(Protocol):
    """What the step loop needs of a world (SUMO, or the plant alone)."""

    #: The step length [s] (the inner loop's tau2).
    step_length: float
    #: The random seed the world runs with (None: none, or drawn by the world).
    seed_used: int | None

    def step(self) -> WorldStep:
        """Advance one step (the first call: the initial state) and read everything."""
        ...

    def take_over(self, vid: str) -> None:
        """From now on the loop moves vehicle ``vid`` (:meth:`push_pose` every step)."""
        ...

    def release(self, vid: str) -> None:
        """Give vehicle ``vid`` back to the world's own driver."""
        ...

    def push_pose(
        self, vid: str, x: float, y: float, psi: float, speed: float, cog_to_front: float
    ) -> None:
        """Place taken-over vehicle ``vid`` at a plant's pose for the next step.

        ``x, y`` is the centre of gravity [m], ``psi`` the heading [rad from +x, CCW], ``speed``
        [m/s], ``cog_to_front`` the distance from the centre of gravity to the front bumper [m].
        """
        ...

    def set_speed(self, vid: str, speed: float) -> None:
        """Ask the world's driver of ``vid`` to drive at ``speed`` [m/s]."""
        ...

    def watch_vehicle(self, vid: str) -> None:
        """Report ``vid``'s leader and route in every step from the next on."""
        ...

    def set_accel(self, vid: str, accel: float) -> None:
        """Bound the acceleration of the world's driver of ``vid`` [m/s^2] (a platoon leader)."""
        ...

    def hold_lane(self, vid: str) -> None:
        """Have the world's driver of ``vid`` (a platoon's leader) keep its lane.

        It changes lanes only where its route needs another lane; never to overtake, to keep
        right or to make room; and it does not dawdle. Called once, when the leader is first
        seen.
        """
        ...

    def free_lane(self, vid: str) -> None:
        """Undo :meth:`hold_lane`: ``vid``'s driver changes lanes and dawdles as before."""
        ...

    def set_colour(self, vid: str, rgba: tuple[int, int, int, int] | None) -> None:
        """Colour vehicle ``vid`` (0-255 each) as its platoon's; None gives back its own colour.

        What ``--gui`` shows; a vehicle no longer in the world is left alone.
        """
        ...

    def max_speed(self, vid: str) -> float:
        """Vehicle ``vid``'s speed limiter [m/s] (SUMO: its vType's ``maxSpeed``); inf if none.

        Read once, when the loop takes the vehicle over.
        """
        ...


@dataclass(frozen=True, slots=True)
class Observation:
    """The world at one step in road coordinates: all that the controller and triggers see.

    Built once per step by the loop (:func:`platoon_cosim.loop.observe`) from the
    :class:`WorldStep` and the trucks' plants. Positions are those of the vehicles' centres of
    gravity (background vehicles: the middle of their body).
    """

    t: float  # time [s]
    k: int  # steps since the run began (t = begin + k dt); outer instants: k % (tau1 / tau2) == 0
    dt: float  # step length [s]
    leader: str  # the platoon's leader V_0
    members: tuple[str, ...]  # the platoon's members, front to back (as they know themselves)
    # the leader and every controlled truck the controller drives at this step
    states: Mapping[str, RoadState]
    # background vehicles (and released trucks) near the platoon, in any lane
    others: Mapping[str, RoadState]
    # the vehicle ahead of each controlled truck in its lane: (id, bumper-to-bumper gap [m])
    leaders: Mapping[str, tuple[str, float] | None]
    # the vehicles that reached each induction loop in this step, by detector id
    detections: Mapping[str, tuple[str, ...]]
    # each platoon vehicle's edge and its front bumper's distance along its lane [m]
    edges: Mapping[str, tuple[str, float]]
    routes: Mapping[str, tuple[str, ...]]  # each platoon vehicle's route (edge ids)
    # the speed limits of the driven trucks (controllers.speed_limits), arrays over them
    speed_limits: SpeedLimits | None = None
