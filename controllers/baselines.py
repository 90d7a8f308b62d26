"""The two comparison controllers of Section V.A, behind the outer-loop interface of the DMPC.

* **Controller A** [29]: a distributed PID on the spacing error and the lateral error, designed on
  a second-order kinematic model (position and velocity only, Remark 11). It knows no
  constraints: its commands are only saturated to the input set (26) (the actuators' range), so
  states and increments may leave their sets. Its model has no yaw-rate channel; so that the
  heading error of Case 1 still decays (the paper reports that all controllers converge), ``u3``
  is a plain proportional heading alignment ``-e_psi / T_psi``, which the paper does not plot.
* **Controller B** [18]: the same DMPC without the increment constraints (29f), (29g) and with
  terminal ingredients computed without (A3).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controllers import _checks
from controllers.dmpc import N_SLACKS, Dmpc, OuterResult, OuterStatus
from controllers.kinematics import A_matrix, B_matrix, OuterLoopParams
from controllers.qp import DEFAULT_BACKEND
from controllers.terminal import terminal_ingredients

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PidGains:
    """Gains of Controller A (discrete PID at tau1)."""

    kp_x: float = 0.6  # spacing: proportional [1/s]
    ki_x: float = 0.05  # spacing: integral [1/s^2]
    kd_x: float = 0.3  # spacing: derivative [-]
    kp_y: float = 0.8  # lateral: proportional [1/s]
    ki_y: float = 0.05  # lateral: integral [1/s^2]
    kd_y: float = 0.2  # lateral: derivative [-]
    T_psi: float = 1.0  # heading alignment time constant [s]

    def __post_init__(self) -> None:
        for name in ("kp_x", "ki_x", "kd_x", "kp_y", "ki_y", "kd_y"):
            _checks.nonnegative(name, getattr(self, name))
        _checks.positive("T_psi", self.T_psi)


class PidController:
    """Controller A: distributed PID (predecessor-following), saturated to the input set (26).

    Parameters
    ----------
    params
        Outer-loop parameters (sampling period and the input set).
    gains
        PID gains.
    """

    name = "pid"

    def __init__(self, params: OuterLoopParams, gains: PidGains | None = None) -> None:
        self.params = params
        self.gains = gains or PidGains()
        self.reset()

    def reset(self) -> None:
        """Clear the integrators and the derivative memory."""
        self._integral = np.zeros(2)
        self._previous: FloatArray | None = None

    def solve(
        self,
        x0: FloatArray,
        v_x: float,
        u_prev: FloatArray,
        x_bounds: tuple[FloatArray, FloatArray] | None = None,
        *,
        neighbours: Sequence[FloatArray] = (),
    ) -> OuterResult:
        """One PID step; it ignores ``u_prev``, ``x_bounds`` and ``neighbours``."""
        t0 = time.perf_counter()
        g, tau1 = self.gains, self.params.tau1
        x = np.asarray(x0, dtype=float)
        e = x[:2]  # [e_x, e_y]
        rate = np.zeros(2) if self._previous is None else (e - self._previous) / tau1
        self._integral += e * tau1
        self._previous = e.copy()
        # e_x > 0 (too far behind) needs v_x > v_x,pred, i.e. u1 < 0; e_y > 0 (line to the left)
        # needs v_y > 0, i.e. u2 > 0; see (15).
        u1 = -(g.kp_x * e[0] + g.ki_x * self._integral[0] + g.kd_x * rate[0])
        u2 = g.kp_y * e[1] + g.ki_y * self._integral[1] + g.kd_y * rate[1]
        u3 = -x[2] / g.T_psi
        u_min, u_max = self.params.input_bounds()
        u = np.clip(np.array([u1, u2, u3]), u_min, u_max)
        x1 = A_matrix(float(v_x), tau1) @ x + B_matrix(tau1) @ u
        Q, R = np.asarray(self.params.Q), np.asarray(self.params.R)
        return OuterResult(
            u=u[None, :],
            x=np.vstack([x, x1]),
            status=OuterStatus.OPTIMAL,
            solve_time_s=time.perf_counter() - t0,
            iterations=0,
            slack=np.zeros(N_SLACKS),
            cost=float(x @ (Q * x) + u @ (R * u)),
        )


def controller_b(
    params: OuterLoopParams, v_range: tuple[float, float], *, backend: str = DEFAULT_BACKEND
) -> Dmpc:
    """Controller B: the DMPC without increment constraints (29f), (29g), nor (A3) in Omega."""
    terminal = terminal_ingredients(params, v_range, increments=False)
    return Dmpc(params, terminal, backend=backend, increments=False)


def proposed_dmpc(
    params: OuterLoopParams, v_range: tuple[float, float], *, backend: str = DEFAULT_BACKEND
) -> Dmpc:
    """The proposed DMPC with its terminal ingredients (cached)."""
    return Dmpc(params, terminal_ingredients(params, v_range), backend=backend)
