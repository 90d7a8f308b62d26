"""The formation layer: which platoon-capable truck joins which platoon, from the observation alone.

Above the platoons (DESIGN.md §9). At each of its instants the loop gives it the platoon-capable
trucks that SUMO's drivers still drive (:class:`Lone`) and the platoons' rear ends
(:class:`Tail`); it answers with the joins to start (:class:`Join`) and, once per truck and
reason, why a truck that could join does not (:class:`Refusal`). Taking the truck over and
handing it to its platoon's controllers is the loop's.

The rules (``[formation]`` in ``platoon.toml``, :class:`FormationParams`):

* **Rear join.** A lone truck whose vehicle directly ahead in its lane is the last vehicle of a
  platoon, at most ``look_ahead`` away (rear bumper to front bumper), joins that platoon's rear
  if the two share at least ``shared_route`` of road ahead, the platoon has fewer than
  ``max_size`` vehicles (its leader included) and no manoeuvre in progress or queued (Remark 2:
  one manoeuvre at a time; the join waits).
* **A new platoon.** A lone truck whose vehicle directly ahead is another lone capable truck,
  under the same conditions, forms a platoon with it: the truck ahead leads (SUMO's driver keeps
  driving it), the truck behind is its first member.
* **Cut-in join.** A lone truck in a lane next to a platoon's, beside it (behind its leader,
  at most :data:`CUT_IN_REACH_M` behind its last vehicle), within ``catch_up_margin`` of the
  platoon's speed and above :data:`CUT_IN_SPEED_MIN`, under the same rules, joins by the
  paper's cut-in (gap generation, then the lane change) at the slot nearest to it (:func:`_cut_in`),
  if its own lane is free up to that slot: the vehicle ahead of it in its lane, if any, at least
  :data:`CUT_IN_CLEAR_S` at its speed plus :data:`CUT_IN_CLEAR_M` beyond the slot (in the
  corridor candidates behind a car that kept them from their slots ended by timeout 18-32 m
  short of them; refused, a truck asks again once the lane ahead of it has cleared). A slot at
  the platoon's rear needs its lane free only up to ``rear_shortfall`` behind it: the candidate
  may change lanes that far behind it and close up in the platoon's lane
  (``controllers.decision.step``'s Notes).
* **Merge.** A platoon whose leader's vehicle directly ahead is the last vehicle of another
  platoon, under the same conditions (the two platoons' sizes together at most ``max_size``,
  neither busy, both above :data:`CUT_IN_SPEED_MIN`: in the corridor a merge taken at 12.8 m/s
  in congestion met a truck changing into the lane alongside, with an emergency braking,
  measured), joins that platoon's rear: its leader is taken over and its members follow it
  into the platoon ahead (:class:`Head`, :class:`Merge`).
* **Catch-up.** Trucks at the same speed limiter never close a gap by themselves: a lone truck
  (or a platoon's leader) whose nearest partner ahead in its lane, a lone capable truck or a
  formed platoon's last vehicle, is at most ``catch_up_range`` away and not catching up at
  ``catch_up_margin`` already asks it to slow to its own speed less ``catch_up_margin``, so that
  it comes within reach of a join or a merge (:func:`plan_catch_ups`, :class:`CatchUp`). Only
  where the two drive at about one speed (:data:`CATCH_UP_SPEED_TOLERANCE`), where the road
  they would still share after the catch-up is at least ``shared_route``, both
  are above :data:`CUT_IN_SPEED_MIN`, their sizes together are at most ``max_size`` and
  neither platoon is busy; a truck that catches up, or has a partner right ahead within the
  look-ahead, is not slowed for another.

Trucks are taken front to back, so that a truck that joins in this instant is the rear of its
platoon for the truck behind it. The catch-up itself is the member's formation ramp
(:meth:`controllers.coordinator.PlatoonController.join_rear`), at most ``catch_up_margin``
faster than its predecessor, within the envelope and the road's speed limit.
"""

from __future__ import annotations

import bisect
import math
import random
from collections.abc import Iterable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, replace
from typing import Any

from controllers import _checks
from controllers.errors import ParameterError
from controllers.speed_limits import APPROACH_MARGIN_S


@dataclass(frozen=True, slots=True)
class FormationParams:
    """The rules of platoon formation (``[formation]``; the README gives each default's source)."""

    # how far ahead of its front bumper a lone truck looks for a platoon's rear [m] (Plexe's
    # platoon-formation example advertises platoons within 50-200 m)
    look_ahead: float = 200.0
    # the road ahead a truck must share with the platoon it joins [m]: a join takes 30-60 s at
    # the catch-up margin, about 1 km at 80 km/h; a truck that leaves sooner gains nothing
    shared_route: float = 1000.0
    # vehicles of a platoon at most, its leader included (simpla's maxVehicles, default 10)
    max_size: int = 10
    # how much faster than its new predecessor a joining truck catches up, at most [m/s] (simpla's
    # catch-up mode: a speedFactor of 1.2 in its examples, 4.4 m/s at 80 km/h; less here, as a
    # truck's engine gives 0.36 m/s^2 at 25 m/s)
    catch_up_margin: float = 3.0
    # how far ahead a lone truck or a platoon's leader seeks a partner to catch up with; the
    # partner slows by catch_up_margin [m]. Trucks at the same limiter keep their gaps, several
    # hundred metres on a motorway; platoon matching over V2V reaches ITS-G5's few hundred
    # metres (Liang, Martensson, Johansson, IEEE T-ITS 17(4) 2016, form platoons on the road by
    # slowing the truck ahead). Off (0) by default: in the corridor 500 m doubled the platoons
    # formed but let the envelope's jerk be exceeded in normal driving (README, "Catch-up")
    catch_up_range: float = 0.0
    # how long a member follows an intruder before the platoon splits in front of it [s]
    # (simpla splits after platoonSplitTime, 3 s in its examples, once a follower has fallen
    # out; a car that passes through a platoon's gap leaves within seconds)
    intruder_split: float = 30.0

    def __post_init__(self) -> None:
        _checks.positive("look_ahead", self.look_ahead)
        _checks.positive("intruder_split", self.intruder_split)
        _checks.nonnegative("shared_route", self.shared_route)
        _checks.nonnegative("catch_up_range", self.catch_up_range)
        _checks.positive("catch_up_margin", self.catch_up_margin)
        if isinstance(self.max_size, bool) or not isinstance(self.max_size, int):
            raise ParameterError("max_size", f"expected a whole number >= 2, got {self.max_size!r}")
        if self.max_size < 2:
            raise ParameterError(
                "max_size",
                f"expected a whole number >= 2 (a leader and one member), got {self.max_size}",
            )


@dataclass(frozen=True, slots=True)
class Lone:
    """A platoon-capable truck that SUMO's driver drives, on the road."""

    id: str
    lane: int  # road lane
    v: float  # speed [m/s]
    s: float  # centre along the road [m]
    # the vehicle directly ahead in its lane within the look-ahead: (id, bumper gap [m]), or None
    ahead: tuple[str, float] | None
    route_left: float  # road its route still has ahead of it [m] (inf: to the road's end)


@dataclass(frozen=True, slots=True)
class Tail:
    """A platoon's rear end."""

    platoon: str  # its name ("" for a platoon formed at this instant)
    leader: str  # its leader
    last: str  # its last vehicle (the leader of a platoon without members)
    lane: int  # its lane (road lane)
    size: int  # vehicles, its leader included
    busy: str  # its manoeuvre in progress or queued ("" if none): a join waits for it
    route_left: float  # road its leader's route still has ahead of the last vehicle [m]
    # its vehicles front to back, the leader first: (id, centre along the road [m])
    chain: tuple[tuple[str, float], ...] = ()
    v: float = math.nan  # its last vehicle's speed [m/s]


@dataclass(frozen=True, slots=True)
class Head:
    """A platoon's front: its leader and the vehicle directly ahead of it."""

    platoon: str
    leader: str
    lane: int
    size: int  # vehicles, its leader included
    busy: str  # its manoeuvre in progress or queued, or one still to come ("" if none)
    ahead: tuple[str, float] | None  # (id, bumper gap [m]) in its lane within the look-ahead
    route_left: float  # road its leader's route still has ahead of it [m]
    s: float = math.nan  # its leader's centre along the road [m]
    v: float = math.nan  # its leader's speed [m/s]


@dataclass(frozen=True, slots=True)
class Merge:
    """Platoon ``platoon`` joins the rear of platoon ``into``: its leader is taken over."""

    platoon: str
    into: str
    gap: float  # from its leader to the last vehicle of ``into``, bumper to bumper [m]


@dataclass(frozen=True, slots=True)
class Join:
    """A truck to take over into the rear of the platoon led by ``leader``.

    ``platoon`` is that platoon's name; None for a platoon formed at this instant (``leader`` is
    then the lone truck ahead that leads it).
    """

    truck: str
    leader: str
    gap: float  # to its new predecessor, bumper to bumper [m]
    platoon: str | None = None
    # a cut-in join: the platoon vehicle it cuts in behind (None: a rear join)
    behind: str | None = None


@dataclass(frozen=True, slots=True)
class CatchUp:
    """Vehicle ``front`` slows to ``speed`` so that ``rear``, behind it in its lane, catches up.

    ``rear`` is a lone truck or a platoon's leader; ``front`` a lone truck or a formed platoon's
    leader, and ``target`` that lone truck or platoon's name.
    """

    rear: str
    front: str
    target: str
    gap: float  # from the rear's centre to the centre of the target's last vehicle [m]
    speed: float  # the front's speed while the rear catches up [m/s]


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a truck behind a platoon (or a lone truck) does not join it now."""

    truck: str
    target: str  # the platoon's name, or the truck ahead
    reason: str
    # "lane", "route", "size", "busy", "speed" or "blocked": a refusal is reported once per kind
    kind: str


def plan_merges(
    heads: Sequence[Head], tails: Iterable[Tail], params: FormationParams
) -> tuple[list[Merge], list[Refusal]]:
    """The merges of platoons to start at this instant, and the refusals.

    A platoon merges into the one whose last vehicle is directly ahead of its leader (rules in
    the module docstring); one that another merges into at this instant does not merge itself.

    Returns
    -------
    tuple of list
        The merges and the refusals (``truck`` is the merging platoon's leader).
    """
    by_last: dict[str, Tail] = {t.last: t for t in tails}
    merges: list[Merge] = []
    refusals: list[Refusal] = []
    taken: set[str] = set()  # platoons that merge, or are merged into, at this instant
    for h in heads:
        if h.ahead is None or h.platoon in taken:
            continue
        ahead, gap = h.ahead
        tail = by_last.get(ahead)
        if tail is None or gap > params.look_ahead or tail.platoon in taken:
            continue
        if tail.platoon == h.platoon:  # its own last vehicle ahead of its leader: not a merge
            continue
        shared = min(h.route_left, tail.route_left)
        busy = tail.busy or h.busy
        why = _refuse(h.lane, tail.lane, shared, tail.size + h.size - 1, busy, params)
        if why:
            refusals.append(Refusal(h.leader, tail.platoon, *why))
            continue
        if min(h.v, tail.v) < CUT_IN_SPEED_MIN:  # congestion: vehicles squeeze in alongside
            slow = (f"at {h.v:.1f} m/s, the platoon at {tail.v:.1f} m/s: no merge below "
                    f"{CUT_IN_SPEED_MIN:g} m/s")  # fmt: skip
            refusals.append(Refusal(h.leader, tail.platoon, slow, "speed"))
            continue
        merges.append(Merge(h.platoon, tail.platoon, gap))
        taken.update((h.platoon, tail.platoon))
    return merges, refusals


def plan_joins(
    lone: Sequence[Lone],
    tails: Iterable[Tail],
    params: FormationParams,
    rear_shortfall: float = 0.0,
) -> tuple[list[Join], list[Refusal]]:
    """The joins to start at this instant, and the refusals (rules in the module docstring).

    Parameters
    ----------
    lone
        The lone capable trucks, any order.
    tails
        Every platoon's rear end.
    params
        The rules.
    rear_shortfall
        How far behind a slot at a platoon's rear a cut-in candidate may change lanes and close
        up in the platoon's lane [m] (the outer loop's e_x^max of (22)); 0: it must reach the
        slot in its own lane.

    Returns
    -------
    tuple of list
        The joins, front to back, and the refusals.
    """
    by_last: dict[str, Tail] = {t.last: t for t in tails}
    loners: Mapping[str, Lone] = {x.id: x for x in lone}
    joins: list[Join] = []
    refusals: list[Refusal] = []
    # front to back along each chain of lone trucks
    order = sorted(lone, key=lambda x: _place(x, loners))
    taken: set[str] = set()
    for x in order:
        if x.id in taken:
            continue
        if x.ahead is None or (x.ahead[0] not in by_last and x.ahead[0] not in loners):
            # nothing to join at its rear ahead: a platoon beside it, in the next lane?
            cut = _cut_in(x, by_last.values(), params, refusals, rear_shortfall)
            if cut is not None:
                joins.append(cut)
                taken.add(x.id)
                for k, t in list(by_last.items()):  # one manoeuvre at a time (Remark 2)
                    if t.platoon == cut.platoon:
                        by_last[k] = replace(t, size=t.size + 1, busy=CUTTING_IN)
            continue
        ahead, gap = x.ahead
        if gap > params.look_ahead:
            continue
        tail = by_last.get(ahead)
        if tail is not None:  # the rear of a platoon
            shared = min(x.route_left, tail.route_left)
            why = _refuse(x.lane, tail.lane, shared, tail.size, tail.busy, params)
            if why:
                refusals.append(Refusal(x.id, tail.platoon, *why))
                continue
            joins.append(Join(x.id, tail.leader, gap, platoon=tail.platoon or None))
            taken.add(x.id)
            by_last[x.id] = Tail(tail.platoon, tail.leader, x.id, tail.lane, tail.size + 1,
                                 tail.busy, min(tail.route_left, x.route_left))  # fmt: skip
            del by_last[ahead]
            continue
        front = loners.get(ahead)
        if front is None or ahead in taken:
            continue
        shared = min(x.route_left, front.route_left)
        why = _refuse(x.lane, front.lane, shared, 1, "", params)
        if why:
            refusals.append(Refusal(x.id, front.id, *why))
            continue
        joins.append(Join(x.id, front.id, gap))
        taken.update((x.id, front.id))
        by_last[x.id] = Tail("", front.id, x.id, front.lane, 2, "", shared)
    return joins, refusals


#: How far behind a platoon's last vehicle a truck in the next lane may be to join it by a
#: cut-in [m]: beside the platoon, or about one spacing behind it (one further back joins at
#: the rear, once behind it in its lane).
CUT_IN_REACH_M = 50.0
#: No cut-in join below this speed [m/s] (54 km/h): in congestion the candidate, which tracks
#: its slot in its own lane, closed on stop-and-go traffic ahead of it faster than collision
#: avoidance could brake (a collision in the corridor at 2-8 m/s, measured).
CUT_IN_SPEED_MIN = 15.0
#: A cut-in candidate whose slot is ahead of it needs its own lane free up to the slot and this
#: time at its speed [s] plus :data:`CUT_IN_CLEAR_M` beyond it: the time margin it keeps to a
#: vehicle ahead outside its platoon's lane (``controllers.speed_limits.APPROACH_MARGIN_S``).
CUT_IN_CLEAR_S = APPROACH_MARGIN_S
#: The standstill part of that room [m] (``controllers.coordinator.STANDSTILL_GAP``).
CUT_IN_CLEAR_M = 2.0
#: A catch-up starts only with its rear at least this close to its front's speed [m/s]: at one
#: limiter both drive alike; a rear held up behind slower traffic would have the front slow
#: by far more than ``catch_up_margin`` (measured in the corridor: a front slowed from 25 to
#: 15.9 m/s for a rear at 18.9 m/s, and a cut-in candidate behind it had to brake hard).
CATCH_UP_SPEED_TOLERANCE = 0.5
#: What a platoon is busy with once a truck cuts into it at this instant.
CUTTING_IN = "cut-in join"


def plan_catch_ups(
    lone: Sequence[Lone],
    heads: Iterable[Head],
    tails: Iterable[Tail],
    params: FormationParams,
    steady: AbstractSet[str] = frozenset(),
    ongoing: Mapping[str, CatchUp] | None = None,
    why: dict[str, str] | None = None,
) -> list[CatchUp]:
    """The catch-ups for this instant (rules in the module docstring).

    Parameters
    ----------
    lone
        The lone capable trucks that neither join nor form a platoon at this instant.
    heads
        The platoons' fronts (their leaders may catch up with a platoon ahead).
    tails
        The platoons' rear ends.
    params
        The rules.
    steady
        The platoons whose leaders keep their own speed (a configured platoon's follows its
        ``speed_profile`` or SUMO's driver): a partner behind one waits.
    ongoing
        The catch-ups of the last instant by rear: one goes on while the rest of the rules
        hold, though its rear is now faster by ``catch_up_margin`` (the catch-up made it so).
        Its speed rises with the rear's but never falls: a rear behind a vehicle that follows
        the front one slows too, and a speed derived anew would slow both again and again.
    why
        If given, filled with the reason of each catch-up of ``ongoing`` that ends, by rear.

    Returns
    -------
    list of CatchUp
        One per rear that catches up, front to back.
    """
    if params.catch_up_range <= 0.0:
        return []
    margin = params.catch_up_margin
    before = ongoing or {}
    # per lane, front to back: (s of the last vehicle, vehicle that would slow, target, speed,
    # size, route left) of the lone trucks and the platoons' rear ends
    by_lane: dict[int, list[tuple[float, str, str, float, int, float]]] = {}
    for x in lone:
        by_lane.setdefault(x.lane, []).append((x.s, x.id, x.id, x.v, 1, x.route_left))
    for t in tails:
        if t.chain and t.platoon:
            by_lane.setdefault(t.lane, []).append(
                (t.chain[-1][1], t.leader, t.platoon, t.v, t.size, t.route_left)
            )
    places = {lane: sorted(rows) for lane, rows in by_lane.items()}
    keys = {lane: [r[0] for r in rows] for lane, rows in places.items()}
    # a truck with a partner right ahead of it is about to join: not slowed for another
    lasts = {t.last for t in tails} | {x.id for x in lone}
    fixed_ids = {x.id for x in lone if x.ahead is not None and x.ahead[0] in lasts
                 and x.ahead[1] <= params.look_ahead}  # fmt: skip
    fixed = set(steady) | {t.platoon for t in tails if t.busy}
    # (vehicle, own platoon, lane, s, speed, size, route left), front to back
    rears = [(x.id, "", x.lane, x.s, x.v, 1, x.route_left) for x in lone]
    rears += [(h.leader, h.platoon, h.lane, h.s, h.v, h.size, h.route_left) for h in heads
              if not h.busy and math.isfinite(h.s)]  # fmt: skip
    rears.sort(key=lambda r: -r[3])
    out: list[CatchUp] = []
    rearing: set[str] = set()  # vehicles that catch up (not slowed for another)
    slowed: set[str] = set()
    reasons: dict[str, str] = {}

    def nearest(vid: str, platoon: str, lane: int, s: float) -> tuple[Any, ...] | None:
        """The nearest lone truck or rear end ahead in ``lane``, not the rear's own."""
        rows = places.get(lane, [])
        for i in range(bisect.bisect_right(keys.get(lane, []), s), len(rows)):
            if rows[i][1] != vid and rows[i][2] != platoon:
                return rows[i]
        return None

    for vid, platoon, lane, s, v, size, left in rears:
        found = nearest(vid, platoon, lane, s)
        if found is None:
            reasons[vid] = "nothing to catch up with ahead of it in its lane"
            continue
        s_f, front, target, v_f, size_f, left_f = found
        gap = s_f - s
        was = before.get(vid)
        if was is not None and was.front != front:
            reasons[vid] = f"{was.target} is no longer the nearest ahead of it in its lane"
            continue
        if target in fixed or front in fixed_ids or front in rearing or front in slowed:
            reasons[vid] = f"{target} is busy (a manoeuvre, a join or a catch-up of its own)"
            continue
        if gap > params.catch_up_range:
            reasons[vid] = f"{gap:.0f} m behind {target}, beyond catch_up_range"
            continue
        if min(v, v_f) < CUT_IN_SPEED_MIN:
            reasons[vid] = f"below {CUT_IN_SPEED_MIN:g} m/s (congestion)"
            continue
        if was is not None:  # it rises with the rear's speed, never falls
            speed = max(was.speed, v - margin)
        elif v - v_f >= margin:
            continue  # it catches up at its own speed already
        elif v < v_f - CATCH_UP_SPEED_TOLERANCE:
            continue  # slower than the front one (held up): slowing that would not do
        else:
            speed = v - margin
        # the road both still share once caught up, each at its speed meanwhile
        shared = min(left - gap, left_f) - gap / margin * speed
        if shared < params.shared_route or size + size_f > params.max_size:
            reasons[vid] = "shared_route or max_size no longer allows it"
            continue
        out.append(CatchUp(vid, front, target, gap, speed))
        rearing.add(vid)
        slowed.add(front)
    if why is not None:  # the catch-ups that end: why
        for rear in before:
            if rear not in rearing:
                why[rear] = reasons.get(
                    rear, "it is no longer a lone truck or a platoon's leader in a lane "
                    "(it changes lanes, or was taken over)",
                )  # fmt: skip
    return out


def _cut_in(
    x: Lone,
    tails: Iterable[Tail],
    params: FormationParams,
    refusals: list[Refusal],
    rear_shortfall: float = 0.0,
) -> Join | None:
    """A cut-in join of lone truck ``x`` into a platoon in the next lane, beside it, or None.

    It cuts in at the slot nearest to it: behind the platoon vehicle ahead of it whose slot (the
    place of the vehicle behind that one now, which drops back by a spacing in gap generation;
    behind the last vehicle, one mean spacing of the chain behind it) is closest to the truck.
    A truck beside a member cuts in ahead of it, not a whole spacing behind it: in the corridor
    a truck 1.5 m behind a member's centre, sent behind it, braked from 25 to 16 m/s to drop
    back 33 m, and the platoon had pulled 35 m away by the end of its lane change.
    """
    best: tuple[float, Tail, str, float] | None = None
    for t in tails:
        if abs(x.lane - t.lane) != 1 or len(t.chain) < 1 or not t.platoon:
            continue
        front, rear = t.chain[0][1], t.chain[-1][1]
        if not rear - CUT_IN_REACH_M <= x.s < front:
            continue  # beyond its leader, or not beside the platoon
        # (a platoon of its leader alone has no spacing to read: its one slot is taken as the
        # leader's place, which overstates how far ahead the slot is, so the blocked-lane check
        # below errs on the safe side; the choice, of one, is the same)
        spacing = (front - rear) / (len(t.chain) - 1) if len(t.chain) > 1 else 0.0
        slots = [s_next for (_, s_next) in t.chain[1:]] + [rear - spacing]
        for (vid, s), slot in zip(t.chain, slots, strict=True):
            if s <= x.s:
                continue  # it cuts in behind a vehicle ahead of it
            off = slot - x.s
            if best is None or abs(off) < abs(best[0]):
                best = (off, t, vid, s - x.s)
    if best is None:
        return None
    off, t, behind, dist = best
    if min(x.v, t.v) < CUT_IN_SPEED_MIN:  # congestion: the lanes' gaps come and go
        slow = (f"at {x.v:.1f} m/s, the platoon at {t.v:.1f} m/s: no cut-in join below "
                f"{CUT_IN_SPEED_MIN:g} m/s")  # fmt: skip
        refusals.append(Refusal(x.id, t.platoon, slow, "speed"))
        return None
    if abs(x.v - t.v) > params.catch_up_margin:  # e.g. slow on an acceleration lane
        slow = (f"at {x.v:.1f} m/s, the platoon at {t.v:.1f} m/s: more than catch_up_margin "
                f"{params.catch_up_margin:g} m/s apart for a cut-in")  # fmt: skip
        refusals.append(Refusal(x.id, t.platoon, slow, "speed"))
        return None
    why = _refuse(t.lane, t.lane, min(x.route_left, t.route_left), t.size, t.busy, params)
    if why:
        refusals.append(Refusal(x.id, t.platoon, *why))
        return None
    # a rear slot: the candidate may change lanes up to rear_shortfall behind it
    short = rear_shortfall if behind == t.chain[-1][0] else 0.0
    if x.ahead is not None:  # is its own lane free up to where it must be?
        other, gap = x.ahead
        room = gap - (off - short)  # to that vehicle, once there [m]
        if room < CUT_IN_CLEAR_S * x.v + CUT_IN_CLEAR_M:
            side = "ahead" if off >= 0.0 else "behind"
            where = f"at its slot {abs(off):.0f} m {side}"
            if short:
                where = f"{short:.0f} m behind its slot {abs(off):.0f} m {side}"
            blocked = (f"{other}, {gap:.0f} m ahead of it in its lane, leaves {room:.0f} m "
                       f"{where}: it could not reach it")  # fmt: skip
            refusals.append(Refusal(x.id, t.platoon, blocked, "blocked"))
            return None
    return Join(x.id, t.leader, dist, platoon=t.platoon, behind=behind)


def _place(x: Lone, loners: Mapping[str, Lone]) -> float:
    """How many lone trucks are ahead of ``x`` in its chain of vehicles ahead (a sort key)."""
    n, seen, cur = 0.0, {x.id}, x
    while cur.ahead is not None and cur.ahead[0] in loners and cur.ahead[0] not in seen:
        cur = loners[cur.ahead[0]]
        seen.add(cur.id)
        n += 1.0
    return n


def _refuse(
    lane: int, target_lane: int, shared: float, size: int, busy: str, params: FormationParams
) -> tuple[str, str] | None:
    """``(why, kind)`` a truck in ``lane`` may not join the rear ahead of it now, else None."""
    if lane != target_lane:
        return f"in lane {lane}, the platoon in lane {target_lane}", "lane"
    if shared < params.shared_route:
        left = "the road's end" if math.isinf(shared) else f"{shared:.0f} m"
        why = f"shares {left} of road with it, less than shared_route {params.shared_route:g} m"
        return why, "route"
    if size >= params.max_size:
        why = f"the platoon would have {size + 1} vehicles, above max_size {params.max_size}"
        return why, "size"
    if busy:
        return f"waits for the platoon's {busy} (one manoeuvre at a time)", "busy"
    return None


def capable(vid: str, type_id: str, types: frozenset[str], penetration: float, seed: int) -> bool:
    """Whether vehicle ``vid`` of vType ``type_id`` is platoon-capable.

    Of the vehicles of ``types``, a share ``penetration`` is, each drawn from the run's
    ``seed`` and its own id (the same vehicle is drawn alike in every run with that seed,
    whatever the order in which vehicles appear).
    """
    if type_id not in types:
        return False
    if penetration >= 1.0:
        return True
    if penetration <= 0.0:
        return False
    return random.Random(f"{seed}:{vid}").random() < penetration
