"""Kinematic error model of a follower, its LPV discretisation and the outer loop's sets.

Equations (9)-(18), (20) and (22)-(27) of the paper.

Sign conventions (DESIGN.md §6, stated once here and tested):

* ``e_x = p_x,j - p_x,i - (i - j) d_des`` (14) with the per-gap distance ``d_des = d0`` (9) or
  ``d_des = T_h v_x,i + d0`` (10). (9)-(10) print the factor ``(i - j)`` inside ``d_des`` and
  (14) applies it again; it is applied once, to the whole per-gap distance as in (14): then a
  follower that keeps two gaps to the vehicle two places ahead during gap-generation leaves
  exactly the room the cut-in vehicle needs under either policy (with ``T_h v + 2 d0`` it would
  be short by ``T_h v``). ``e_x > 0``: the follower is too far behind.
* ``e_y = p_y(l_d) - p_y``: centreline minus vehicle, the convention of (12a), (13a) and of the
  initial values of Case 1 (Section V.A). (11) prints the opposite sign, which contradicts (12a).
  ``e_y > 0``: the centreline is to the vehicle's left.
* ``e_psi = psi_des - psi``, consistent with (12b).
* ``e_x_min`` defaults to **-5 m**: Table III prints +5 m, which cannot be a lower bound of an
  error that is driven to 0.

The state is ``x = [e_x, e_y, e_psi]`` and the input (16) ``u = [v_x,j - v_x,i, v_y,i,
gamma_des - gamma_i]``; the LPV model (17) is ``x(k+1) = A(v_x) x(k) + B u(k)``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers.errors import ParameterError

FloatArray = NDArray[np.float64]

#: Names of the outer-loop state components, in order.
STATE_NAMES = ("e_x", "e_y", "e_psi")
#: Names of the outer-loop input components (16), in order.
INPUT_NAMES = ("u1", "u2", "u3")


class SpacingPolicy(enum.Enum):
    """Inter-vehicle spacing policy of Section II.C."""

    CONSTANT_SPACING = "constant-spacing"  # (9)
    CONSTANT_TIME_HEADWAY = "constant-time-headway"  # (10)


@dataclass(frozen=True, slots=True)
class Spacing:
    """Spacing policy (9) or (10) with its constants."""

    policy: SpacingPolicy = SpacingPolicy.CONSTANT_SPACING
    d0: float = 20.0  # constant spacing per position in the platoon [m] (9), (10)
    time_headway: float = 0.8  # constant time headway T_h [s] (10); unused by (9)

    def __post_init__(self) -> None:
        if not isinstance(self.policy, SpacingPolicy):
            raise ParameterError(
                "policy",
                f"expected one of {[p.value for p in SpacingPolicy]}, got {self.policy!r}",
            )
        _checks.positive("d0", self.d0)
        _checks.nonnegative("time_headway", self.time_headway)

    def desired_distance(self, v_x: float, positions_apart: int = 1) -> float:
        """Desired distance ``d_des`` [m] to the vehicle ``positions_apart`` places ahead.

        Parameters
        ----------
        v_x
            Longitudinal speed of the follower [m/s] (used by (10) only).
        positions_apart
            ``i - j``: how many places ahead in the platoon the reference vehicle is.

        Returns
        -------
        float
            ``(i - j) d0`` by (9), or ``(i - j) (T_h v_x + d0)`` by (10) and (14).
        """
        per_gap = self.d0
        if self.policy is SpacingPolicy.CONSTANT_TIME_HEADWAY:
            per_gap += self.time_headway * v_x
        return positions_apart * per_gap


@dataclass(frozen=True, slots=True)
class OuterLoopParams:
    """Parameters of the outer loop (Table III), the sets (20), (24), (26), (27).

    Weights are diagonal; vectors are ordered as ``STATE_NAMES`` and ``INPUT_NAMES``.
    """

    tau1: float = 0.5  # outer-loop sampling period [s] (Table III)
    h: int = 14  # outer-loop horizon [steps] (Table III)
    Q: tuple[float, float, float] = (1.0, 15.0, 20.0)  # state weight diag [1/m^2, 1/m^2, 1/rad^2]
    R: tuple[float, float, float] = (
        1.0,
        2.0,
        4.0,
    )  # input weight diag [s^2/m^2, s^2/m^2, s^2/rad^2]
    e_x_s: float = 0.5  # switching tolerance on |e_x| [m] (20)
    e_y_s: float = 0.05  # switching tolerance on |e_y| [m] (20)
    e_x_min: float = -5.0  # [m] (22); Table III prints +5 m, a sign slip (DESIGN.md §6)
    e_x_max: float = 20.1  # [m] (22), d0 + 2 e_x^s with d0 = 20 m
    # e_y bounds per centreline l_1, l_2, l_3 (23), Table III [m]
    e_y_min: tuple[float, ...] = (-2.0, -4.0, -6.0)
    e_y_max: tuple[float, ...] = (2.0, 4.0, 6.0)
    e_psi_min: float = -0.5  # [rad] (24)
    e_psi_max: float = 0.5  # [rad] (24)
    u_min: tuple[float, float, float] = (-25.0, -2.0, -0.5)  # [m/s, m/s, rad/s] (26)
    u_max: tuple[float, float, float] = (25.0, 2.0, 0.5)  # [m/s, m/s, rad/s] (26)
    du_min: tuple[float, float, float] = (-2.5, -1.0, -0.5)  # per tau1 [m/s, m/s, rad/s] (27)
    du_max: tuple[float, float, float] = (5.0, 1.0, 0.5)  # per tau1 [m/s, m/s, rad/s] (27)
    # Exact-penalty weights of the state-constraint slacks (soft (29d), (29h), (29g)):
    # linear weight [1/unit] and a small quadratic one that keeps the QP strictly convex.
    slack_weight: float = 1.0e4
    slack_weight_quadratic: float = 1.0

    def __post_init__(self) -> None:
        _checks.positive("tau1", self.tau1)
        _checks.positive_int("h", self.h)
        for name in ("Q", "R", "u_min", "u_max", "du_min", "du_max"):
            _checks.vector(name, getattr(self, name), 3)
        for j, (q, r) in enumerate(zip(self.Q, self.R, strict=True)):
            _checks.positive(f"Q[{j}]", q)
            _checks.positive(f"R[{j}]", r)
        _checks.positive("e_x_s", self.e_x_s)
        _checks.positive("e_y_s", self.e_y_s)
        _checks.ordered("e_x_min", self.e_x_min, "e_x_max", self.e_x_max, contains_zero=True)
        _checks.ordered(
            "e_psi_min", self.e_psi_min, "e_psi_max", self.e_psi_max, contains_zero=True
        )
        if len(self.e_y_min) != len(self.e_y_max) or not self.e_y_min:
            raise ParameterError(
                "e_y_min",
                f"expected one bound per centreline, as many as e_y_max ({len(self.e_y_max)}), "
                f"got {len(self.e_y_min)}",
            )
        for d, (lo, hi) in enumerate(zip(self.e_y_min, self.e_y_max, strict=True)):
            _checks.ordered(f"e_y_min[{d}]", lo, f"e_y_max[{d}]", hi, contains_zero=True)
        for j in range(3):
            _checks.ordered(
                f"u_min[{j}]", self.u_min[j], f"u_max[{j}]", self.u_max[j], contains_zero=True
            )
            _checks.ordered(
                f"du_min[{j}]", self.du_min[j], f"du_max[{j}]", self.du_max[j], contains_zero=True
            )
        # (25): the switching set C_i must lie inside every X_i^{l_d}.
        if not (self.e_x_min < -self.e_x_s and self.e_x_s < self.e_x_max):
            raise ParameterError(
                "e_x_s",
                f"(25) needs e_x_min < -e_x_s and e_x_s < e_x_max, got e_x_s = {self.e_x_s!r} "
                f"with [e_x_min, e_x_max] = [{self.e_x_min!r}, {self.e_x_max!r}]",
            )
        for d, (lo, hi) in enumerate(zip(self.e_y_min, self.e_y_max, strict=True)):
            if not (lo < -self.e_y_s and self.e_y_s < hi):
                raise ParameterError(
                    "e_y_s",
                    f"(25) needs e_y_min < -e_y_s and e_y_s < e_y_max for every centreline, "
                    f"got e_y_s = {self.e_y_s!r} with centreline {d} bounds [{lo!r}, {hi!r}]",
                )
        _checks.positive("slack_weight", self.slack_weight)
        _checks.positive("slack_weight_quadratic", self.slack_weight_quadratic)

    @property
    def n_centrelines(self) -> int:
        """Number of centrelines with their own e_y bounds (23)."""
        return len(self.e_y_max)

    def state_bounds(self, centreline: int | None = None) -> tuple[FloatArray, FloatArray]:
        """Bounds ``x_min(l_d), x_max(l_d)`` of the state set (24).

        Parameters
        ----------
        centreline
            Index ``d`` (0-based) of the desired centreline. ``None`` gives the intersection
            over all centrelines, the set the terminal ingredients must respect (A1).

        Returns
        -------
        tuple of ndarray
            ``(x_min, x_max)``, each ``[e_x, e_y, e_psi]``.
        """
        if centreline is None:
            e_y_lo, e_y_hi = max(self.e_y_min), min(self.e_y_max)
        else:
            if not 0 <= centreline < self.n_centrelines:
                raise ParameterError(
                    "centreline",
                    f"expected an index in [0, {self.n_centrelines - 1}], got {centreline!r}",
                )
            e_y_lo, e_y_hi = self.e_y_min[centreline], self.e_y_max[centreline]
        x_min = np.array([self.e_x_min, e_y_lo, self.e_psi_min])
        x_max = np.array([self.e_x_max, e_y_hi, self.e_psi_max])
        return x_min, x_max

    def input_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Bounds of the input set (26) as arrays ``(u_min, u_max)``."""
        return np.array(self.u_min, dtype=float), np.array(self.u_max, dtype=float)

    def increment_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Bounds of the increment set (27) as arrays ``(du_min, du_max)``."""
        return np.array(self.du_min, dtype=float), np.array(self.du_max, dtype=float)

    def increment_excess(self, u_seq: FloatArray) -> FloatArray:
        """Excess of each increment of an applied input sequence over (27).

        Parameters
        ----------
        u_seq
            Inputs ``u(k-1), u(k), ...``, shape (n, 3).

        Returns
        -------
        ndarray
            Shape (n - 1, 3): ``max(du - du_max, du_min - du)`` per step and component; a value
            above 0 is a violation.
        """
        du_min, du_max = self.increment_bounds()
        du = np.diff(np.asarray(u_seq, dtype=float), axis=0)
        return np.maximum(du - du_max, du_min - du)

    def in_switching_set(self, x: FloatArray) -> bool:
        """Whether ``x`` lies in the switching set C_i of (20)."""
        return bool(abs(x[0]) <= self.e_x_s and abs(x[1]) <= self.e_y_s)


def lpv_coefficients(tau1: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Coefficients of the LPV model (17): ``A(v) = A0 + v A1`` and ``B``.

    ``A1`` is nilpotent (``A1 @ A1 = 0``), so every power ``A(v)^t = A0 + t v A1`` is affine in v;
    the condensed matrices of Problem 4 are evaluated from this (DESIGN.md §7).

    Parameters
    ----------
    tau1
        Outer-loop sampling period [s].

    Returns
    -------
    tuple of ndarray
        ``(A0, A1, B)``, each 3x3.
    """
    A0 = np.eye(3)
    A1 = np.zeros((3, 3))
    A1[1, 2] = tau1  # e_y(k+1) += tau1 v_x e_psi(k)  (17)
    B = np.diag([tau1, -tau1, tau1])  # (17)
    return A0, A1, B


def A_matrix(v_x: float, tau1: float) -> FloatArray:
    """``A_i(v_x)`` of (17) [-]."""
    A0, A1, _ = lpv_coefficients(tau1)
    return A0 + v_x * A1


def B_matrix(tau1: float) -> FloatArray:
    """``B_i`` of (17) [s]."""
    return lpv_coefficients(tau1)[2]


def lpv_vertices(tau1: float, v_x_min: float, v_x_max: float) -> tuple[FloatArray, FloatArray]:
    """The vertices ``A^min, A^max`` of the convex hull (18)."""
    return A_matrix(v_x_min, tau1), A_matrix(v_x_max, tau1)


def error_rates(x: FloatArray, v_x: float, u: FloatArray) -> FloatArray:
    """Continuous-time error dynamics (15) written with the inputs (16).

    Parameters
    ----------
    x
        ``[e_x, e_y, e_psi]``.
    v_x
        Follower's longitudinal speed [m/s].
    u
        ``[v_x,j - v_x,i, v_y,i, gamma_des - gamma_i]`` (16).

    Returns
    -------
    ndarray
        ``[de_x/dt, de_y/dt, de_psi/dt]`` = ``[u1, v_x e_psi - u2, u3]``.
    """
    return np.array([u[0], v_x * x[2] - u[1], u[2]])


def kinematic_input(
    v_x_pred: float, v_x: float, v_y: float, gamma_des: float, gamma: float
) -> FloatArray:
    """The input (16) that a vehicle state realises: ``[v_x,j - v_x, v_y, gamma_des - gamma]``."""
    return np.array([v_x_pred - v_x, v_y, gamma_des - gamma])


def reference_from_input(u: FloatArray, v_x_pred: float, gamma_des: float) -> FloatArray:
    """Reference (33) ``[v_x^r, v_y^r, gamma^r]`` from outer-loop inputs.

    Parameters
    ----------
    u
        One input ``(3,)`` or a sequence ``(n, 3)`` of inputs (16).
    v_x_pred
        Speed of the desired predecessor [m/s].
    gamma_des
        Desired yaw rate ``v_x / R`` of (13b) [rad/s].

    Returns
    -------
    ndarray
        Same shape as ``u``: ``[v_x_pred - u1, u2, gamma_des - u3]``.
    """
    u = np.asarray(u, dtype=float)
    return np.array([v_x_pred, 0.0, gamma_des]) + u * np.array([-1.0, 1.0, -1.0])


def error_state(
    p_x_pred: float,
    p_x: float,
    d_des: float,
    p_y_line: float,
    p_y: float,
    psi_des: float,
    psi: float,
) -> FloatArray:
    """Error state ``[e_x, e_y, e_psi]`` from positions along and across a straight road.

    Parameters
    ----------
    p_x_pred, p_x
        Longitudinal positions of the desired predecessor and of the follower [m].
    d_des
        Desired distance from (9) or (10) [m].
    p_y_line, p_y
        Lateral positions of the desired centreline and of the follower [m].
    psi_des, psi
        Desired heading and heading [rad].

    Returns
    -------
    ndarray
        ``[p_x_pred - p_x - d_des, p_y_line - p_y, psi_des - psi]``.
    """
    return np.array([p_x_pred - p_x - d_des, p_y_line - p_y, psi_des - psi])
