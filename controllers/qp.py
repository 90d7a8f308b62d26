"""Dense QP backends behind one small interface, for the outer loop's Problem 4.

Every backend solves, for a problem whose dimensions are fixed at construction,

    minimise    1/2 z^T H z + g^T z
    subject to  lower <= [z; C z] <= upper

(the first ``n`` entries of ``lower``/``upper`` bound ``z`` itself, DAQP's layout), where
``±INF`` (1e30) means "no bound". Backends keep their workspace between calls and warm
start from the previous solution:

* ``daqp``: DAQP (dual active set), one-shot ``daqp.solve`` (``daqp-warm``: warm-started from
  the previous active set);
* ``proxsuite``: ProxQP dense with box constraints, ``WARM_START_WITH_PREVIOUS_RESULT`` after the
  first solve (proxsuite 0.8.0 crashed when the warm-start-from-previous option was combined with
  ``update()`` before any ``solve()``, DESIGN.md §7, so the first solve always follows ``init``);
  a warm-started solve that fails is retried once from a cold start;
* ``qpsolvers:<name>``: any solver of the ``qpsolvers`` package, one-shot, no warm start
  (``qpsolvers:quadprog`` is the benchmark's baseline).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from controllers.errors import ParameterError

FloatArray = NDArray[np.float64]

#: "No bound" (DAQP's own convention; the other backends convert it).
INF = 1e30
_PROX_INF = 1e20

#: The backend used when none is named: the fastest one measured by benchmarks/bench_dmpc.py.
DEFAULT_BACKEND = "daqp"


@dataclass(frozen=True, slots=True)
class QpSolution:
    """What a backend returns."""

    z: FloatArray  # primal solution (NaN if none)
    ok: bool  # the backend reports an optimal (or acceptably accurate) solution
    status: str  # backend's own status text
    iterations: int  # backend iterations (0 if unknown)
    solve_time_s: float  # wall time of the backend call [s]


class QpBackend(Protocol):
    """Interface of a warm-startable dense QP backend with fixed dimensions."""

    name: str

    def solve(
        self,
        H: FloatArray,
        g: FloatArray,
        C: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> QpSolution:
        """Solve the QP; never raise on infeasibility, report it in ``ok``."""
        ...

    def reset(self) -> None:
        """Forget the warm start."""
        ...


def _daqp_solution(z: Any, exitflag: int, info: dict[str, Any], elapsed: float) -> QpSolution:
    """A :class:`QpSolution` from what DAQP returns (exit flag >= 1 is success)."""
    z = np.asarray(z, dtype=float)
    return QpSolution(
        z=z,
        ok=exitflag >= 1 and bool(np.isfinite(z).all()),
        status=f"daqp exitflag {exitflag}",
        iterations=int(info.get("iterations", 0)),
        solve_time_s=elapsed,
    )


class DaqpBackend:
    """DAQP (dual active set), warm-started from the previous active set.

    The one-shot ``daqp.solve`` is used: with a new ``H`` and ``A`` every step (they depend on
    ``v_x``), ``daqp.Model.update`` refactorises the whole LDP and was slower than a one-shot
    solve here. ``warm_start=True`` passes the previous active set in ``sense``
    (backend ``daqp-warm``); on Problem 4 a cold start needs one or two iterations and was
    faster (benchmarks/bench_dmpc.py measures both).
    """

    name = "daqp"

    def __init__(
        self, n: int, m: int, *, primal_tol: float = 1e-9, warm_start: bool = False
    ) -> None:
        import daqp

        self._daqp = daqp
        self._n, self._m = n, m
        self._settings = {"primal_tol": primal_tol, "iter_limit": 2000}
        self._sense = np.zeros(n + m, dtype=np.int32)
        self._warm_start = warm_start
        if warm_start:
            self.name = "daqp-warm"

    def reset(self) -> None:  # noqa: D102 - Protocol
        self._sense[:] = 0

    def solve(  # noqa: D102 - Protocol
        self,
        H: FloatArray,
        g: FloatArray,
        C: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> QpSolution:
        t0 = time.perf_counter()
        z, _fval, exitflag, info = self._daqp.solve(
            H, g, C, upper, lower, self._sense, **self._settings
        )
        sol = _daqp_solution(z, exitflag, info, time.perf_counter() - t0)
        # Warm start: the constraints active now (non-zero multiplier) start active next time.
        lam = np.asarray(info.get("lam", ()), dtype=float)
        self._sense[:] = 0
        if self._warm_start and sol.ok and lam.shape == self._sense.shape:
            self._sense[lam > 0.0] = 1  # ACTIVE at the upper bound
            self._sense[lam < 0.0] = 3  # ACTIVE | LOWER
        return sol


class DaqpModelBackend:
    """DAQP through its workspace ``daqp.Model``, updated in place (``daqp-model``).

    Kept for comparison: with the new ``H`` and ``A`` that Problem 4 has every step, the update
    refactorises the whole problem and the benchmark measures it slower than a one-shot solve.
    """

    name = "daqp-model"

    def __init__(self, n: int, m: int, *, primal_tol: float = 1e-9) -> None:
        import daqp

        self._daqp = daqp
        self._settings = {"primal_tol": primal_tol, "iter_limit": 2000}
        self._sense = np.zeros(n + m, dtype=np.int32)
        self._model: Any = None

    def reset(self) -> None:  # noqa: D102 - Protocol
        self._model = None

    def solve(  # noqa: D102 - Protocol
        self,
        H: FloatArray,
        g: FloatArray,
        C: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> QpSolution:
        t0 = time.perf_counter()
        if self._model is None:
            self._model = self._daqp.Model()
            self._model.settings = self._settings
            self._model.setup(H, g, C, upper, lower, self._sense)
        else:
            self._model.update(H=H, f=g, A=C, bupper=upper, blower=lower)
        z, _fval, exitflag, info = self._model.solve()
        sol = _daqp_solution(z, exitflag, info, time.perf_counter() - t0)
        if not sol.ok:
            self._model = None
        return sol


class ProxsuiteBackend:
    """ProxQP (proxsuite) dense solver with box constraints, warm-started."""

    name = "proxsuite"

    def __init__(
        self, n: int, m: int, *, eps_abs: float = 1e-9, eps_primal_inf: float = 1e-4
    ) -> None:
        import proxsuite

        self._px = proxsuite.proxqp
        self._n, self._m = n, m
        self._eps_abs = eps_abs
        self._eps_primal_inf = eps_primal_inf
        self._qp: Any = None  # proxsuite ships no type hints

    def reset(self) -> None:  # noqa: D102 - Protocol
        self._qp = None

    def solve(  # noqa: D102 - Protocol
        self,
        H: FloatArray,
        g: FloatArray,
        C: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> QpSolution:
        px = self._px
        n = self._n
        lower_c = np.maximum(lower, -_PROX_INF)
        upper_c = np.minimum(upper, _PROX_INF)
        lb_c, lo_c = lower_c[:n], lower_c[n:]
        ub_c, hi_c = upper_c[:n], upper_c[n:]
        t0 = time.perf_counter()
        if self._qp is None:
            qp = px.dense.QP(
                self._n,
                0,
                self._m,
                True,
                px.dense.HessianType.Dense,
                px.dense.DenseBackend.PrimalDualLDLT,
            )
            qp.settings.eps_abs = self._eps_abs
            qp.settings.eps_rel = 0.0
            qp.settings.eps_primal_inf = self._eps_primal_inf
            qp.settings.max_iter = 1000
            qp.settings.initial_guess = px.InitialGuess.NO_INITIAL_GUESS
            qp.init(H, g, None, None, C, lo_c, hi_c, lb_c, ub_c)
            qp.solve()
            qp.settings.initial_guess = px.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp = qp
        else:
            qp = self._qp
            qp.update(H, g, None, None, C, lo_c, hi_c, lb_c, ub_c)
            qp.solve()
            if qp.results.info.status != px.PROXQP_SOLVED:  # a poor warm start: retry cold
                self._qp = None
                return self.solve(H, g, C, lower, upper)
        elapsed = time.perf_counter() - t0
        results = qp.results
        status = results.info.status
        z = np.array(results.x, dtype=float)
        ok = status == px.PROXQP_SOLVED and bool(np.all(np.isfinite(z)))
        if not ok:
            self._qp = None
        return QpSolution(
            z=z, ok=ok, status=str(status), iterations=int(results.info.iter), solve_time_s=elapsed
        )


class QpsolversBackend:
    """Any ``qpsolvers`` solver, one-shot (no warm start)."""

    def __init__(self, n: int, m: int, solver: str) -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ParameterError(
                "backend",
                f"qpsolvers has no solver {solver!r} installed; available: "
                f"{sorted(qpsolvers.available_solvers)}",
            )
        self._qpsolvers = qpsolvers
        self._solver = solver
        self.name = f"qpsolvers:{solver}"

    def reset(self) -> None:  # noqa: D102 - Protocol
        pass

    def solve(  # noqa: D102 - Protocol
        self,
        H: FloatArray,
        g: FloatArray,
        C: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> QpSolution:
        n = H.shape[0]
        lb, lo = lower[:n], lower[n:]
        ub, hi = upper[:n], upper[n:]
        up, dn = hi < INF, lo > -INF
        G = np.vstack([C[up], -C[dn]])
        h = np.concatenate([hi[up], -lo[dn]])
        t0 = time.perf_counter()
        z = self._qpsolvers.solve_qp(
            H,
            g,
            G,
            h,
            lb=np.where(lb > -INF, lb, -np.inf),
            ub=np.where(ub < INF, ub, np.inf),
            solver=self._solver,
        )
        elapsed = time.perf_counter() - t0
        ok = z is not None and bool(np.all(np.isfinite(z)))
        return QpSolution(
            z=np.asarray(z, dtype=float) if ok else np.full(H.shape[0], np.nan),
            ok=ok,
            status="solved" if ok else "failed",
            iterations=0,
            solve_time_s=elapsed,
        )


def backend_names() -> list[str]:
    """Names accepted by :func:`make_backend` on this installation."""
    import qpsolvers

    return [
        "daqp",
        "daqp-warm",
        "daqp-model",
        "proxsuite",
        *(f"qpsolvers:{s}" for s in sorted(qpsolvers.available_solvers)),
    ]


def make_backend(name: str, n: int, m: int, *, feasible: bool = False) -> QpBackend:
    """Create a backend by name: ``daqp``, ``daqp-warm``, ``proxsuite`` or ``qpsolvers:<solver>``.

    Parameters
    ----------
    name
        Backend name.
    n, m
        Number of variables and of rows of ``C``.
    feasible
        The problems are known to be feasible (the softened Problem 4). ProxQP's default
        infeasibility tolerance (1e-4) declared such problems, with a Hessian condition number
        of ~1e6, primal infeasible; with ``feasible`` it uses 1e-12. For the hard problem the
        default stays: a false alarm there only costs the softened solve, which gives the same
        answer, while a strict tolerance made a truly infeasible one run to the iteration limit.
    """
    if name == "proxsuite":
        return ProxsuiteBackend(n, m, eps_primal_inf=1e-12 if feasible else 1e-4)
    if name == "daqp":
        return DaqpBackend(n, m)
    if name == "daqp-warm":
        return DaqpBackend(n, m, warm_start=True)
    if name == "daqp-model":
        return DaqpModelBackend(n, m)
    if name.startswith("qpsolvers:"):
        return QpsolversBackend(n, m, name.split(":", 1)[1])
    raise ParameterError(
        "backend",
        f"expected one of {', '.join(backend_names())}, got {name!r}",
    )
