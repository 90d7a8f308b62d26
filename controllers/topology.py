"""Communication topologies of Section II.A and the neighbour cost (38) of Remark 6.

The decision layer sets each member's desired predecessor (the communication matrix ``A`` of
(1)); the *topology* says whose predicted states a member also receives, the set ``Π_i`` of
Remark 6. With neighbours the stage cost (31) becomes (38):

    L(x_i, u_i) = ||x_i||_Q^2 + ||u_i||_R^2 + sum_{j in Π_i} ||x_i - x_j||_F^2          (38)

What ``x_j`` is here
--------------------
``x_j`` is the neighbour's **assumed** error-state trajectory: the prediction
``x_j(.|k-1)`` that V_j computed at the *previous* outer instant, shifted by one step, i.e.
``x_j(t|k) := x_j(t+1|k-1)`` for ``t = 1..h-1`` and ``x_j(h|k) := (A + B K) x_j(h|k-1)``
(see :func:`controllers.dmpc.shifted_prediction`). All members solve at the same outer instant, so
no member can know its neighbours' predictions of *this* instant: that is what "assumed" means in
DMPC [18]. The states are the error states ``[e_x, e_y, e_psi]`` of (14), (11), (12b), each
vehicle's relative to *its own* desired predecessor and centreline. The leader V_0 is the
reference of the platoon: its error state is zero by definition, so its assumed trajectory is the
zero trajectory (:func:`leader_trajectory`).

Consequence of these coordinates (worth knowing when choosing a topology): for the leader the
term is ``||x_i - 0||_F^2``, an extra state weight, so PLF in these coordinates brings no
information *from* the leader beyond what ``e_x`` to the predecessor already holds; for a member
neighbour ``j`` the term penalises the difference between two spacing (lateral, heading) errors,
which damps how errors propagate down the platoon.

Remark 6's condition ``Q_i >= sum_{j in Π_i} F_i`` (from [18]) is :func:`check_weights`. The number
of neighbours is fixed per topology (PF 0, PLF 1, TPF 2): the QP's Hessian depends on it, and a
member with fewer real neighbours (the first follower under TPF) counts the leader twice.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers import _checks
from controllers.errors import ParameterError

FloatArray = NDArray[np.float64]


class Topology(enum.Enum):
    """Communication topology of the platoon (Section II.A)."""

    PREDECESSOR_FOLLOWING = "predecessor-following"  # PF: Π_i = {} (the paper's choice)
    PREDECESSOR_LEADER_FOLLOWING = "predecessor-leader-following"  # PLF: Π_i = {V_0}
    TWO_PREDECESSOR_FOLLOWING = "two-predecessor-following"  # TPF: Π_i = {V_i-1, V_i-2}

    @property
    def n_neighbours(self) -> int:
        """``|Π_i|``: how many assumed trajectories enter (38) (PF 0, PLF 1, TPF 2)."""
        return _N_NEIGHBOURS[self]


_N_NEIGHBOURS = {
    Topology.PREDECESSOR_FOLLOWING: 0,
    Topology.PREDECESSOR_LEADER_FOLLOWING: 1,
    Topology.TWO_PREDECESSOR_FOLLOWING: 2,
}


def check_weights(Q: Sequence[float], F: Sequence[float], n_neighbours: int) -> None:
    """Refuse neighbour weights that break Remark 6's condition ``Q_i >= sum_{j in Π_i} F_i``.

    With diagonal weights the matrix inequality is, component by component,
    ``Q[j] >= n_neighbours * F[j]`` for ``j`` in ``(e_x, e_y, e_psi)``.

    Parameters
    ----------
    Q
        State weight diag of (31) [1/m^2, 1/m^2, 1/rad^2].
    F
        Neighbour weight diag of (38), same units as ``Q``; each entry finite and >= 0.
    n_neighbours
        ``|Π_i|``, a whole number >= 0.

    Raises
    ------
    ParameterError
        Field ``"F"`` (or ``"F[j]"`` / ``"n_neighbours"``) with what was expected.
    """
    _checks.vector("F", F, 3)
    for j, f in enumerate(F):
        _checks.nonnegative(f"F[{j}]", f)
    if isinstance(n_neighbours, bool) or not isinstance(n_neighbours, int) or n_neighbours < 0:
        raise ParameterError("n_neighbours", f"expected a whole number >= 0, got {n_neighbours!r}")
    names = ("e_x", "e_y", "e_psi")
    bad = [j for j in range(3) if Q[j] < n_neighbours * F[j]]
    if bad:
        detail = ", ".join(
            f"{names[j]}: Q = {Q[j]!r} < {n_neighbours} * F = {n_neighbours * F[j]!r}" for j in bad
        )
        raise ParameterError(
            "F",
            f"Remark 6 needs Q >= (number of neighbours) * F for every state component; with "
            f"{n_neighbours} neighbour(s) F must be <= Q / {n_neighbours} = "
            f"{[q / n_neighbours for q in Q]!r} componentwise, got F = {list(F)!r} ({detail})",
        )


@dataclass(frozen=True, slots=True)
class TopologyParams:
    """The topology of a platoon and the neighbour weight of (38)."""

    topology: Topology = Topology.PREDECESSOR_FOLLOWING  # Section II.A; the paper uses PF
    # Neighbour weight diag F_i of (38) [1/m^2, 1/m^2, 1/rad^2] (units of Q). Not given in the
    # paper: Q/4 of Table III, which meets Remark 6 for TPF (Q >= 2F) with a margin of 2.
    F: tuple[float, float, float] = (0.25, 3.75, 5.0)

    def __post_init__(self) -> None:
        if not isinstance(self.topology, Topology):
            raise ParameterError(
                "topology",
                f"expected one of {[t.value for t in Topology]}, got {self.topology!r}",
            )
        _checks.vector("F", self.F, 3)
        for j, f in enumerate(self.F):
            _checks.nonnegative(f"F[{j}]", f)

    @property
    def n_neighbours(self) -> int:
        """``|Π_i|`` of the topology."""
        return self.topology.n_neighbours

    def check(self, Q: Sequence[float]) -> None:
        """Remark 6 against the state weight ``Q``: see :func:`check_weights`."""
        check_weights(Q, self.F, self.n_neighbours)


def neighbours(
    topology: Topology, members: Sequence[str], leader: str, vid: str, predecessor: str
) -> tuple[str, ...]:
    """Ids of the vehicles whose assumed trajectories enter (38) for truck ``vid``: ``Π_i``.

    * PF: ``()``; the predecessor enters only through the spacing error (14).
    * PLF: ``(leader,)``.
    * TPF: ``(predecessor, second)`` where ``second`` is the member directly ahead of
      ``predecessor`` in ``members`` if ``predecessor`` is a member with a member ahead of it,
      else the leader (at the front of the platoon, behind an intruder or when the predecessor
      is the leader itself; the first follower thus gets ``(leader, leader)``: the count stays 2).

    Parameters
    ----------
    topology
        The platoon's topology.
    members
        Controlled members, front to back (the leader not included).
    leader
        Id of the leader V_0 (its assumed trajectory is zero: :func:`leader_trajectory`).
    vid
        The truck whose neighbours are wanted.
    predecessor
        Its desired predecessor from the decision layer (a member, the leader, or an intruder;
        the trajectory of a vehicle that sends none is simply not passed, see
        :func:`neighbour_trajectories`).

    Returns
    -------
    tuple of str
        Exactly ``topology.n_neighbours`` ids.
    """
    if vid == leader:
        raise ParameterError("vid", f"the leader {leader!r} has no neighbours: it is the reference")
    if topology is Topology.PREDECESSOR_FOLLOWING:
        return ()
    if topology is Topology.PREDECESSOR_LEADER_FOLLOWING:
        return (leader,)
    if topology is Topology.TWO_PREDECESSOR_FOLLOWING:
        order = list(members)
        second = leader
        if predecessor in order:
            m = order.index(predecessor)
            if m > 0:
                second = order[m - 1]
        return (predecessor, second)
    raise ParameterError("topology", f"expected a Topology, got {topology!r}")


def leader_trajectory(h: int) -> FloatArray:
    """Assumed error-state trajectory of the leader V_0: zero, shape ``(h, 3)``."""
    return np.zeros((h, 3))


def neighbour_trajectories(
    ids: Sequence[str],
    assumed: Mapping[str, ArrayLike | None],
    leader: str,
    h: int,
) -> tuple[FloatArray, ...]:
    """The assumed trajectories of ``ids``, ready for ``Dmpc.solve(..., neighbours=...)``.

    The leader's is the zero trajectory; an id without a trajectory (none known yet, or a vehicle
    that does not communicate, e.g. an intruder) is left out, and the DMPC puts its own assumed
    trajectory in its place (see :meth:`controllers.dmpc.Dmpc.solve`).

    Parameters
    ----------
    ids
        From :func:`neighbours`.
    assumed
        Assumed trajectories ``x_j(1..h|k)`` by id, each ``(h, 3)``, all taken from the previous
        outer instant (``TruckController.assumed_trajectory()`` before any truck solves at k).
    leader
        Id of the leader.
    h
        Outer horizon [steps].
    """
    out: list[FloatArray] = []
    for j in ids:
        if j == leader:
            out.append(leader_trajectory(h))
            continue
        traj = assumed.get(j)
        if traj is not None:
            out.append(np.asarray(traj, dtype=float))
    return tuple(out)
