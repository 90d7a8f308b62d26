"""Inner loop: the nonlinear MPC of Problem 3 on the 3-DOF Magic Formula model.

Per truck and per inner step (every tau2), from the measured ``xhat = [v_x, v_y, gamma]``
and the outer loop's reference ``zeta(0..h) = [v_x^r, v_y^r, gamma^r]`` (33) on the inner grid:

    minimise   sum_{t=0}^{h-1} ||xhat(t+1) - zeta(t+1)||^2_{Gamma_x} + ||u_e(t)||^2_{Gamma_u}
               + ||xhat(h) - zeta(h)||^2_{Gamma_h}                                   (45)
    subject to xhat(0) = xhat(k)                                                     (44a)
               xhat(t+1) = f(xhat(t), uhat(t))   (RK4 of controllers.vehicle.dynamics) (44b)
               xhat(t) in X_hat (8)              (softened only if infeasible)       (44c)
               uhat(t) in U_hat (7)              (hard)                              (44d)

with the generalised input (47) ``u_e(t) = d xhat/dt (xhat(t), uhat(t)) - (zeta(t+1) - zeta(t))
/ tau2``: the mismatch between the truck's accelerations and the reference's, so that the
error ``xhat_e = xhat - zeta`` evolves as ``xhat_e(t+1) ~ xhat_e(t) + tau2 u_e(t)``, the PLDI
(48)-(51). The index of u_e in (45) is read as t = 0..h-1: ``u_e(h)`` would need an input beyond
the horizon. Table III's Gamma_u has three entries because it weights this three-component u_e.

The terminal set (44e) ``xhat_e(h)^T Gamma_h xhat_e(h) <= 1`` is evaluated and reported for every
solve (``InnerResult.terminal_value``) but not imposed: with two inputs (F_x, delta_f) the three
references cannot be tracked exactly (DESIGN.md §6), and with Gamma_h of the order of Gamma_x
(1e5..1e7) the set is a ball of about 1e-3 in the errors, so imposing it makes Problem 3
infeasible in most steps. Its penalty, the terminal cost of (45), is kept.

Two solvers behind one interface (:class:`Nmpc`, ``solver=``):

* ``"gauss-newton"`` (default): single shooting, Gauss-Newton Hessian ``2 J^T J`` of the
  residuals, one dense QP (DAQP) per iteration over the input increments, warm-started from the
  shifted previous solution. ``max_iterations=1`` is the real-time iteration; more iterations
  with a backtracking line search converge to full optimality. Each iteration is two casadi
  functions, the QP's data at the current inputs and the evaluation of the result, compiled to C
  when a compiler is found (else interpreted, logged once), around one DAQP solve.
* ``"ipopt"``: the reference, casadi's ``nlpsol`` with IPOPT, silent, warm-started.

A solver failure or a non-finite result falls back to the shifted previous input sequence,
counted, never raised.
"""

from __future__ import annotations

import enum
import logging
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers import _checks, codegen, gauss_newton
from controllers import vehicle as vehicle_module
from controllers.codegen import InterpretedFunction
from controllers.envelope import InnerLimits
from controllers.errors import ParameterError
from controllers.gauss_newton import STATUS, GaussNewtonKernel
from controllers.vehicle import VehicleParams, dynamics, peak_slip_angle, rk4_step, slip_angles

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

SOLVERS = ("gauss-newton", "ipopt")

#: Gauss-Newton functions by (model, weights, Gamma_h, compiled): see ``Nmpc.__init__``.
_FUNCTIONS: dict[tuple[Any, ...], tuple[Any, Any, GaussNewtonKernel | None]] = {}
#: A bound that does not bind (DAQP's infinity).
_UNBOUNDED = 1e30


def _changes(U: Any) -> Any:
    """``u(t) - u(t-1)``, t = 1..h-1, of the stacked inputs ``U = [u(0); ...; u(h-1)]``."""
    return U[2:] - U[:-2]


@dataclass(frozen=True, slots=True)
class InnerLoopParams:
    """Parameters of the inner loop (Table III) and of its solver."""

    tau2: float = 0.05  # inner-loop sampling period [s] (Table III)
    h: int = 5  # inner-loop horizon h~ [steps] (Table III)
    # state error weight diag [(s/m)^2, (s/m)^2, (s/rad)^2] (42). Table III has
    # (3e5, 5e7, 1.5e6); with it v_y is tracked and the heading lost, and the pair of loops
    # diverges (tests/test_hierarchical.py). Yaw rate is weighted above v_y here (README).
    Gamma_x: tuple[float, float, float] = (3.0e5, 1.0e5, 1.0e7)
    # generalised-input (47) weight diag [(s^2/m)^2, (s^2/m)^2, (s^2/rad)^2] (42), Table III
    Gamma_u: tuple[float, float, float] = (1.0e-10, 1.0e-2, 1.1e-6)
    n_substeps: int = 2  # RK4 sub-steps per tau2 in the prediction (>= 2 for m = 1800 kg)
    solver: str = "gauss-newton"  # "gauss-newton" (fast path) or "ipopt" (reference)
    max_iterations: int = 1  # Gauss-Newton iterations per step: 1 = real-time iteration
    # bound on |alpha_f|, |alpha_r| (5) as a fraction of the Magic Formula's peak slip angle
    # (beyond the paper): keeps the tyres on the rising side of their curve, where a local
    # solver's linearisation holds; without it a lane change could steer into saturation.
    slip_limit: float = 1.0
    tolerance: float = 1e-8  # step size [scaled units] at which Gauss-Newton has converged

    def __post_init__(self) -> None:
        _checks.positive("tau2", self.tau2)
        _checks.positive_int("h", self.h)
        for name in ("Gamma_x", "Gamma_u"):
            _checks.vector(name, getattr(self, name), 3)
        for j in range(3):
            _checks.positive(f"Gamma_x[{j}]", self.Gamma_x[j])
            _checks.positive(f"Gamma_u[{j}]", self.Gamma_u[j])
        _checks.positive_int("n_substeps", self.n_substeps)
        if self.solver not in SOLVERS:
            raise ParameterError("solver", f"expected one of {SOLVERS}, got {self.solver!r}")
        _checks.positive_int("max_iterations", self.max_iterations)
        _checks.positive("slip_limit", self.slip_limit)
        _checks.positive("tolerance", self.tolerance)


class InnerStatus(enum.Enum):
    """How an inner-loop input was obtained."""

    OPTIMAL = "optimal"  # converged (or the real-time iteration's QP solved)
    ITERATION_LIMIT = "iteration-limit"  # Gauss-Newton stopped at max_iterations (> 1)
    STATE_SOFTENED = "state-softened"  # the state bounds (8) had to be dropped to solve
    FALLBACK = "fallback"  # solver failure or non-finite result: shifted previous sequence


@dataclass(frozen=True)
class InnerResult:
    """Result of one inner-loop solve."""

    u: FloatArray  # input sequence [F_x [N], delta_f [rad]], shape (h, 2)
    x: FloatArray  # predicted states xhat(0..h), shape (h + 1, 3)
    status: InnerStatus
    solve_time_s: float  # wall time [s]
    iterations: int
    cost: float  # value of (45) for the returned sequence
    state_violation: float  # largest excess of the predicted states over (8) [SI units]
    terminal_value: float  # xhat_e(h)^T Gamma_h xhat_e(h); (44e) holds if <= 1

    @property
    def u0(self) -> FloatArray:
        """The input applied now, ``uhat(0|k)``."""
        return self.u[0]

    @property
    def terminal_ok(self) -> bool:
        """Whether the terminal condition (44e) holds for the returned sequence."""
        return self.terminal_value <= 1.0


class Nmpc:
    """Problem 3 for one truck.

    Parameters
    ----------
    vehicle
        The truck (the same :class:`~controllers.vehicle.VehicleParams` as its plant).
    params
        Inner-loop parameters.
    gamma_h
        Terminal penalty matrix Gamma_h (3x3), from :func:`controllers.terminal.gamma_h`.
    compiled
        Compile the Gauss-Newton functions to C (when a compiler exists).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        params: InnerLoopParams,
        gamma_h: ArrayLike,
        *,
        compiled: bool = True,
    ) -> None:
        self.vehicle, self.params = vehicle, params
        self.name = params.solver
        self.gamma_h = np.asarray(gamma_h, dtype=float)
        if self.gamma_h.shape != (3, 3) or not np.all(np.isfinite(self.gamma_h)):
            raise ParameterError("gamma_h", "expected a finite 3x3 matrix")
        self.fallbacks = 0
        h = params.h
        # Decision variables are scaled: [F_x / m (an acceleration), delta_f].
        self._scale = np.array([vehicle.m, 1.0])
        self._u_min = np.array([vehicle.F_x_min, vehicle.delta_f_min]) / self._scale
        self._u_max = np.array([vehicle.F_x_max, vehicle.delta_f_max]) / self._scale
        self._x_min = np.array([vehicle.v_x_min, vehicle.v_y_min, vehicle.gamma_min])
        self._x_max = np.array([vehicle.v_x_max, vehicle.v_y_max, vehicle.gamma_max])
        self._U_lo, self._U_hi = np.tile(self._u_min, h), np.tile(self._u_max, h)
        alpha = params.slip_limit * np.array(
            [
                peak_slip_angle(vehicle.B_f, vehicle.C_f, vehicle.D_f, vehicle.E_f),
                peak_slip_angle(vehicle.B_r, vehicle.C_r, vehicle.D_r, vehicle.E_r),
            ]
        )
        # Constrained outputs: the predicted states xhat(1..h) (8), the slip angles
        # [alpha_f, alpha_r](0..h-1) (5), then the input changes u(t) - u(t-1), t = 1..h-1, whose
        # bounds are the envelope's rate limits (unbounded without an envelope).
        self._n_rate = 2 * (h - 1)
        unbounded = np.full(self._n_rate, _UNBOUNDED)
        self._X_lo = np.concatenate([np.tile(self._x_min, h), -np.tile(alpha, h), -unbounded])
        self._X_hi = np.concatenate([np.tile(self._x_max, h), np.tile(alpha, h), unbounded])
        # alpha_r(0) depends on the measured state only: not a constraint on the inputs.
        self._X_lo[3 * h + 1], self._X_hi[3 * h + 1] = -_UNBOUNDED, _UNBOUNDED
        self._reg = 1e-9 * np.eye(2 * h)  # keeps the Gauss-Newton Hessian positive definite
        # The cost is divided by the largest weight: same minimiser, numbers of order 1.
        self._cost_scale = float(max(max(params.Gamma_x), np.max(np.abs(self.gamma_h))))
        # The functions depend only on the model, the weights and Gamma_h: built once per process
        # and shared by every truck with the same ones (calls are sequential; the buffers of a
        # compiled function are read before its next call).
        key = (vehicle, params.tau2, params.h, params.Gamma_x, params.Gamma_u,
               params.n_substeps, self.gamma_h.tobytes(),
               compiled and codegen.c_compiler() is not None)  # fmt: skip
        if key not in _FUNCTIONS:
            _FUNCTIONS[key] = self._build_functions(compiled, key)
        self._lin, self._eval, self._kernel = _FUNCTIONS[key]
        # bounds of the stacked constrained quantities [U; xhat(1..h); alpha(0..h-1); changes of
        # U], and of xhat(1..h) alone for the reported violation: inputs of the two functions
        self._bounds_lo = np.concatenate([self._U_lo, self._X_lo])
        self._bounds_hi = np.concatenate([self._U_hi, self._X_hi])
        self._xs_lo, self._xs_hi = np.tile(self._x_min, h), np.tile(self._x_max, h)
        # the C iterations read these four in place (they are only ever updated in place)
        self._bound_ptrs = (self._bounds_lo.ctypes.data, self._bounds_hi.ctypes.data,
                            self._xs_lo.ctypes.data, self._xs_hi.ctypes.data)  # fmt: skip
        self._xs = np.empty((h + 1, 3))
        # the C iterations' bounds from the envelope's limits (gauss_newton.c, gn_bounds)
        self._veh_consts = np.array(
            [
                vehicle.F_x_min,
                vehicle.F_x_max,
                vehicle.delta_f_min,
                vehicle.delta_f_max,
                vehicle.m,
                params.tau2,
                self._scale[1],
            ]
        )
        self._lim = np.zeros(7)
        self._U: FloatArray | None = None  # previous solution (scaled)
        self._U_lo0, self._U_hi0 = self._U_lo, self._U_hi  # (7) alone
        self._limited = False  # the last solve had the envelope's limits
        # step t + 1 of each entry of U: how many rate steps u(t) is from the previous command
        self._steps_ahead = np.repeat(np.arange(1.0, h + 1), 2)
        # work buffers of _limits (the bounds it sets are copied into _bounds_lo/_hi)
        self._U_lo_buf, self._U_hi_buf = np.empty(2 * h), np.empty(2 * h)
        self._p_buf, self._reach_buf, self._rate_full_buf = (np.empty(2 * h) for _ in range(3))
        self._rate_buf = np.empty(self._n_rate)
        # the last line-search evaluation: (U, outputs of ``_eval``), see ``_evaluate``
        self._last_eval: tuple[FloatArray, list[FloatArray]] | None = None
        self._ipopt: Any = None
        self._ipopt_lam: tuple[Any, Any] | None = None

    # -- model and cost ----------------------------------------------------------------------
    def _residuals(self, x0: Any, Us: Any, Z: Any) -> tuple[Any, Any, Any]:
        """Residuals r with ||r||^2 = (45) / cost_scale, predicted states and slip angles."""
        import casadi as ca

        p, veh, h = self.params, self.vehicle, self.params.h
        sx = np.sqrt(np.asarray(p.Gamma_x) / self._cost_scale)
        su = np.sqrt(np.asarray(p.Gamma_u) / self._cost_scale)
        Lh = np.linalg.cholesky(self.gamma_h / self._cost_scale + 1e-300 * np.eye(3)).T

        def f(x: Any, u: Any) -> Any:
            return dynamics(x, u, veh)

        x = x0
        xs: list[Any] = [x0]
        r: list[Any] = []
        slips: list[Any] = []
        for t in range(h):
            u = ca.vertcat(Us[2 * t] * self._scale[0], Us[2 * t + 1])
            slips.extend(slip_angles(x[0], x[1], x[2], u[1], veh))  # (5)
            z_now, z_next = Z[3 * t : 3 * t + 3], Z[3 * t + 3 : 3 * t + 6]
            u_e = f(x, u) - (z_next - z_now) / p.tau2  # (47)
            x = rk4_step(f, x, u, p.tau2, p.n_substeps)  # (44b)
            xs.append(x)
            r.append(sx * (x - z_next))  # ||xhat_e(t+1)||_{Gamma_x}
            r.append(su * u_e)  # ||u_e(t)||_{Gamma_u}
        r.append(ca.mtimes(Lh, x - Z[3 * h : 3 * h + 3]))  # ||xhat_e(h)||_{Gamma_h}
        return ca.vertcat(*r), ca.vertcat(*xs[1:]), ca.vertcat(*slips)

    def _build_functions(
        self, compiled: bool, key: tuple[Any, ...]
    ) -> tuple[Any, Any, GaussNewtonKernel | None]:
        """The two functions of a Gauss-Newton step and its C iterations, when compiled.

        Compiled (when asked, and a C compiler exists): one library holds ``nmpc_lin``,
        ``nmpc_evaluate`` and the iterations of :mod:`controllers.gauss_newton`, found in the
        disk cache by ``key`` (:func:`controllers.codegen.cached_library`: on a hit no casadi
        graph is built). Otherwise the interpreted casadi functions, and no C iterations.
        """
        if compiled and codegen.c_compiler() is not None:
            try:
                library, meta = codegen.cached_library(
                    "nmpc", key, self._casadi_functions,
                    modules=(Path(__file__), Path(vehicle_module.__file__)),
                    sources=(gauss_newton.SOURCE,),
                )  # fmt: skip
                lin, evaluate = (codegen.CompiledFunction(m, library) for m in meta)
                h = self.params.h
                dims = (2 * h, 3 * h + 2 * h + self._n_rate, self._n_rate, h)
                return lin, evaluate, GaussNewtonKernel.load(library, dims)
            except (OSError, subprocess.CalledProcessError, ValueError) as e:
                codegen.warn_once("compiling the NMPC failed (%s): interpreted casadi functions", e)
        elif compiled:
            codegen.warn_once("no C compiler found: the NMPC and the plant run uncompiled (slower)")
        lin, evaluate = self._casadi_functions()
        return InterpretedFunction(lin), InterpretedFunction(evaluate), None

    def _casadi_functions(self) -> list[Any]:
        """``nmpc_lin`` and ``nmpc_evaluate``, the casadi functions of a Gauss-Newton step.

        ``lin(x0, U, Z, lo, hi)``, the QP at the clipped guess ``Uc = clip(U, lo_U, hi_U)``:
        ``H = 2 J^T J + reg``, ``g = 2 J^T r``, the rows
        ``A = d[xhat(1..h); alpha; u(t) - u(t-1)] / dU``, the bounds ``lo - [Uc; G(Uc)]`` and
        ``hi - [Uc; G(Uc)]`` of the step, ``Uc`` and ``r^T r``.
        ``evaluate(x0, U, Z, xs_lo, xs_hi)``: ``r^T r``, the predicted states ``xhat(1..h)``,
        the terminal value of (44e) and the largest excess of ``xhat(1..h)`` over (8).
        Everything after the outer solve but the QP itself thus runs in two C calls.
        """
        import casadi as ca

        h = self.params.h
        n_u, n_g = 2 * h, 3 * h + 2 * h + self._n_rate
        x0 = ca.SX.sym("x0", 3)
        U = ca.SX.sym("U", n_u)
        Z = ca.SX.sym("Z", 3 * (h + 1))
        lo, hi = ca.SX.sym("lo", n_u + n_g), ca.SX.sym("hi", n_u + n_g)
        V = ca.SX.sym("V", n_u)  # the linearisation point (casadi differentiates by symbols)
        res, X, slips = self._residuals(x0, V, Z)
        G = ca.vertcat(X, slips, _changes(V))
        J = ca.jacobian(res, V)
        at = ca.Function(
            "at", [x0, V, Z],
            [2.0 * ca.mtimes(J.T, J) + ca.DM(self._reg), 2.0 * ca.mtimes(J.T, res),
             ca.jacobian(G, V), ca.vertcat(V, G), ca.dot(res, res)],
        )  # fmt: skip
        Uc = ca.fmin(ca.fmax(U, lo[:n_u]), hi[:n_u])
        H, g, A, stacked, cost = at(x0, Uc, Z)
        lin = ca.Function(
            "nmpc_lin",
            [x0, U, Z, lo, hi],
            [ca.densify(H), ca.densify(g), ca.densify(A), lo - stacked, hi - stacked, Uc, cost],
        )
        xs_lo, xs_hi = ca.SX.sym("xs_lo", 3 * h), ca.SX.sym("xs_hi", 3 * h)
        res, X, _ = self._residuals(x0, U, Z)
        e_h = X[3 * h - 3 :] - Z[3 * h :]
        evaluate = ca.Function(
            "nmpc_evaluate",
            [x0, U, Z, xs_lo, xs_hi],
            [ca.dot(res, res), X, ca.dot(e_h, ca.mtimes(ca.DM(self.gamma_h), e_h)),
             ca.mmax(ca.fmax(X - xs_hi, xs_lo - X))],
        )  # fmt: skip
        return [lin, evaluate]

    def _evaluate(self, x0: FloatArray, U: FloatArray, Z: FloatArray) -> float:
        """``r^T r`` (the cost (45) / cost_scale) for ``U``; keeps the evaluation of ``U``.

        :meth:`solve` reports the evaluation of the sequence it returns; when that is the last
        one evaluated here (the accepted line-search trial), it is not evaluated again.
        """
        out = self._eval(x0, U, Z, self._xs_lo, self._xs_hi)
        # the outputs are the compiled function's buffers, valid until its next call: solve()
        # reads them before any other evaluation (of this or another truck) can come
        self._last_eval = (U, out)
        return float(out[0][0, 0])

    def reset(self) -> None:
        """Forget the warm start."""
        self._U = None
        self._ipopt_lam = None

    def _initial_guess(self) -> FloatArray:
        h = self.params.h
        if self._U is None:
            return np.zeros(2 * h)
        return np.concatenate([self._U[2:], self._U[-2:]])  # shift by one step

    # -- solve -------------------------------------------------------------------------------
    def _limits(self, limits: InnerLimits) -> None:
        """Per-step input bounds and rate limits (scaled units) from the envelope's limits.

        In scalars per input and one array operation per bound: this runs every step of every
        truck (the same numbers as tiling the per-step vectors over the horizon).
        """
        veh, tau2 = self.vehicle, self.params.tau2
        m = veh.m
        lo_F, lo_d = max(limits.F_min, veh.F_x_min) / m, veh.delta_f_min
        hi_F, hi_d = max(min(limits.F_max, veh.F_x_max) / m, lo_F), max(veh.delta_f_max, lo_d)
        step_F, step_d = limits.F_rate / m * tau2, limits.delta_rate * tau2
        U_lo, U_hi, rate = self._U_lo_buf, self._U_hi_buf, self._rate_buf
        U_lo[0::2], U_lo[1::2], U_hi[0::2], U_hi[1::2] = lo_F, lo_d, hi_F, hi_d
        rate[0::2], rate[1::2] = step_F, step_d
        if limits.u_prev is not None:
            # u(t) within (t + 1) steps of the previous command; out of [lo, hi] (a bound that
            # moved) it heads back into it at the full rate.
            p = self._p_buf
            p[0::2], p[1::2] = limits.u_prev[0] / m, limits.u_prev[1] / self._scale[1]
            reach = self._reach_buf
            np.multiply(self._steps_ahead, self._rate_full(step_F, step_d), out=reach)
            np.maximum(U_lo, p - reach, out=U_lo)
            np.minimum(U_hi, p + reach, out=U_hi)
            stuck = U_lo > U_hi
            if stuck.any():
                U_lo[stuck] = U_hi[stuck] = np.where(p > U_hi, p - reach, p + reach)[stuck]
        self._set_bounds(U_lo, U_hi, rate)
        self._limited = True

    def _rate_full(self, step_F: float, step_d: float) -> FloatArray:
        """The per-step rate limits over all h steps (scaled units)."""
        full = self._rate_full_buf
        full[0::2], full[1::2] = step_F, step_d
        return full

    def _set_bounds(self, U_lo: FloatArray, U_hi: FloatArray, rate: FloatArray) -> None:
        """The simple bounds of U and the bounds ``+-rate`` of its changes, for both solvers."""
        h, n_r = self.params.h, self._n_rate
        self._U_lo, self._U_hi = U_lo, U_hi
        self._bounds_lo[: 2 * h], self._bounds_hi[: 2 * h] = U_lo, U_hi
        self._bounds_lo[-n_r:], self._bounds_hi[-n_r:] = -rate, rate
        self._X_lo[-n_r:], self._X_hi[-n_r:] = -rate, rate

    def solve(
        self, xhat0: ArrayLike, zeta: ArrayLike, limits: InnerLimits | None = None
    ) -> InnerResult:
        """Solve Problem 3 at one inner step; never raises on solver failure.

        Parameters
        ----------
        xhat0
            Measured ``[v_x, v_y, gamma]`` (44a).
        zeta
            Reference ``zeta(0..h)``, shape (h + 1, 3), on the inner grid (33).
        limits
            The envelope at this step (``controllers.envelope.inner_limits``): bounds of the
            force (within (7)) and rate limits on both inputs, the first step against the
            previous command. ``None``: the input set (7) alone, as in the paper.

        Returns
        -------
        InnerResult
        """
        t0 = time.perf_counter()
        h = self.params.h
        x0 = np.asarray(xhat0, dtype=float).ravel()
        Z = np.asarray(zeta, dtype=float).reshape(-1)
        if Z.size != 3 * (h + 1):
            raise ParameterError("zeta", f"expected shape ({h + 1}, 3), got {np.shape(zeta)}")
        if limits is None and self._limited:  # back to (7) alone
            self._set_bounds(self._U_lo0, self._U_hi0, np.full(self._n_rate, _UNBOUNDED))
            self._limited = False
        if self._kernel is not None and self.params.solver == "gauss-newton":
            lim = None  # the C iterations set the envelope's bounds themselves
            if limits is not None:
                lim, up = self._lim, limits.u_prev
                lim[:4] = limits.F_min, limits.F_max, limits.F_rate, limits.delta_rate
                lim[4:] = (0.0, 0.0, 0.0) if up is None else (1.0, up[0], up[1])
                self._limited = True
            return self._solve_compiled(t0, x0, self._initial_guess(), Z, lim)
        if limits is not None:
            self._limits(limits)
        guess = self._initial_guess()
        try:
            if self.params.solver == "ipopt":
                U, iterations, status = self._solve_ipopt(x0, guess, Z)
            else:
                U, iterations, status = self._solve_gauss_newton(x0, guess, Z)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:  # casadi raises these
            log.debug("inner solver failed: %s", e)
            U, iterations, status = None, 0, InnerStatus.FALLBACK
        if U is None or not np.isfinite(U).all():
            U = np.clip(guess, self._U_lo, self._U_hi)
            status = InnerStatus.FALLBACK
            self.fallbacks += 1
        last, self._last_eval = self._last_eval, None
        if last is not None and last[0] is U:
            c, X, tv, excess = last[1]
        else:
            c, X, tv, excess = self._eval(x0, U, Z, self._xs_lo, self._xs_hi)
        evaluation = (float(c[0, 0]), float(tv[0, 0]), float(excess[0, 0]))
        return self._result(t0, x0, U, X, status, iterations, evaluation)

    def _result(
        self,
        t0: float,
        x0: FloatArray,
        U: FloatArray,
        X: FloatArray,
        status: InnerStatus,
        iterations: int,
        evaluation: tuple[float, float, float],
    ) -> InnerResult:
        """The solve's result; ``U`` becomes the warm start (``evaluation``: r^T r, (44e), (8))."""
        h = self.params.h
        self._U = U
        xs = self._xs.copy()
        xs[0] = x0
        xs[1:] = X.reshape(h, 3)
        cost, terminal, excess = evaluation
        return InnerResult(
            u=U.reshape(h, 2) * self._scale,
            x=xs,
            status=status,
            solve_time_s=time.perf_counter() - t0,
            iterations=iterations,
            cost=cost * self._cost_scale,
            state_violation=max(excess, 0.0),
            terminal_value=terminal,
        )

    def _solve_compiled(
        self, t0: float, x0: FloatArray, guess: FloatArray, Z: FloatArray, lim: FloatArray | None
    ) -> InnerResult:
        """:meth:`solve`'s Gauss-Newton iterations in one C call (:mod:`controllers.gauss_newton`).

        The same numbers as :meth:`_limits` (when ``lim`` is given: the envelope's limits, which
        the C code turns into the bounds), :meth:`_solve_gauss_newton` and the evaluation of
        the solution (tested); a failed solve falls back in the same way.
        """
        kernel = self._kernel
        assert kernel is not None
        h = self.params.h
        U = kernel.solve(x0, guess, Z, self._bound_ptrs, self.params.max_iterations,
                         self.params.tolerance, self._veh_consts, lim)  # fmt: skip
        out = kernel.out
        status = InnerStatus(STATUS[int(out[4])]) if U is not None else InnerStatus.FALLBACK
        iterations = int(out[3]) if U is not None else 0
        if U is None or status is InnerStatus.FALLBACK:
            U = np.clip(guess, self._bounds_lo[: 2 * h], self._bounds_hi[: 2 * h])
            self.fallbacks += 1
            c, X, tv, excess = self._eval(x0, U, Z, self._xs_lo, self._xs_hi)
            evaluation = (float(c[0, 0]), float(tv[0, 0]), float(excess[0, 0]))
            return self._result(t0, x0, U, X, status, iterations, evaluation)
        evaluation = (float(out[0]), float(out[1]), float(out[2]))
        return self._result(t0, x0, U, kernel.X, status, iterations, evaluation)

    def _solve_gauss_newton(
        self, x0: FloatArray, U: FloatArray, Z: FloatArray
    ) -> tuple[FloatArray | None, int, InnerStatus]:
        import daqp

        n_u = U.size
        status = InnerStatus.OPTIMAL
        n_r = self._n_rate
        for iteration in range(1, self.params.max_iterations + 1):
            H, g, A, lower, upper, Uc, c = self._lin(x0, U, Z, self._bounds_lo, self._bounds_hi)
            U, cost = Uc.ravel().copy(), float(c[0, 0])
            g = g.ravel()
            d, _, flag, _ = daqp.solve(H, g, A, upper.ravel(), lower.ravel())
            if flag < 1:  # state bounds (8) infeasible from here: solve without them (the
                # slip-angle rows too), keeping the inputs' bounds and rate limits
                keep = np.r_[0:n_u, upper.shape[0] - n_r : upper.shape[0]]
                rows = np.ascontiguousarray(A[-n_r:])
                d, _, flag, _ = daqp.solve(H, g, rows, upper[keep, 0], lower[keep, 0])
                status = InnerStatus.STATE_SOFTENED
                if flag < 1:
                    return None, iteration, InnerStatus.FALLBACK
            d = np.asarray(d, dtype=float)
            if self.params.max_iterations == 1:
                return U + d, 1, status  # real-time iteration: one full step
            # Backtracking on the cost (Gauss-Newton is a descent direction).
            step, slope = 1.0, float(g @ d)
            while step > 1e-4:
                trial = U + step * d
                c_t = self._evaluate(x0, trial, Z)
                if c_t <= cost + 1e-4 * step * slope:
                    break
                step *= 0.5
            U = trial
            if step * float(np.max(np.abs(d))) < self.params.tolerance:
                return U, iteration, status
        if status is InnerStatus.OPTIMAL:
            status = InnerStatus.ITERATION_LIMIT
        return U, self.params.max_iterations, status

    def _solve_ipopt(
        self, x0: FloatArray, U: FloatArray, Z: FloatArray
    ) -> tuple[FloatArray | None, int, InnerStatus]:
        import casadi as ca

        h = self.params.h
        if self._ipopt is None:
            Us = ca.SX.sym("U", 2 * h)
            P = ca.SX.sym("P", 3 + 3 * (h + 1))
            res, X, slips = self._residuals(P[:3], Us, P[3:])
            nlp = {"x": Us, "p": P, "f": ca.dot(res, res), "g": ca.vertcat(X, slips, _changes(Us))}
            opts: dict[str, Any] = {
                "ipopt.print_level": 0,
                "print_time": False,
                "ipopt.sb": "yes",
                "ipopt.tol": 1e-10,
                "ipopt.acceptable_tol": 1e-8,
                "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": 1e-4,
            }
            self._ipopt = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        args: dict[str, Any] = {
            "x0": U,
            "p": np.concatenate([x0, Z]),
            "lbx": self._U_lo,
            "ubx": self._U_hi,
            "lbg": self._X_lo,
            "ubg": self._X_hi,
        }
        if self._ipopt_lam is not None:
            args["lam_x0"], args["lam_g0"] = self._ipopt_lam
        sol = self._ipopt(**args)
        stats = self._ipopt.stats()
        ok = bool(stats.get("success", False))
        iterations = int(stats.get("iter_count", 0))
        if not ok:
            return None, iterations, InnerStatus.FALLBACK
        self._ipopt_lam = (sol["lam_x"], sol["lam_g"])
        return np.asarray(sol["x"], dtype=float).ravel(), iterations, InnerStatus.OPTIMAL
