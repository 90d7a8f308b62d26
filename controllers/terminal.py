"""Offline terminal ingredients of the outer loop: P, kappa (Problem 2) and Omega (37).

Nothing here runs per step: the results are cached on disk, keyed by a hash of their inputs.

* Problem 2 (35)-(36) is solved as the log-det maximisation of ``Y = P^{-1}`` with cvxpy, with
  both LPV vertices (18) in the standard Schur form of (34). Because (34) is affine in ``A`` and
  ``A(v)`` is affine in ``v``, the vertex LMIs give (34) on the whole interval
  ``[v_x_min, v_x_max]``. The paper's printed P_i, K_i do not satisfy (34) (DESIGN.md §6) and are
  not used.
* ``Omega`` is the maximal positively invariant polytope of ``x+ = (A(v) + B K) x`` for every
  ``v`` in the interval, inside the constraint polytope given by A1-A3:

  - (A1) ``x_min <= x <= x_max`` for every centreline (their intersection);
  - (A2) ``u_min <= K x <= u_max``;
  - (A3) ``K (x1 - x2)`` in the increment set for all ``x1, x2`` in ``Omega``. This holds when
    the width of ``Omega`` along each row ``K_j`` is at most ``w_j = min(du_max_j, -du_min_j)``;
    the symmetric slab ``|K_j x| <= w_j / 2`` is imposed, which implies it.

  (A4) is enforced by the backward-reachability iteration
  ``Omega_{n+1} = Omega_n ∩ {x : H A_cl,v x <= g, v in vertices}`` until no new row cuts the
  set (checked by LP). Redundant rows are removed with LPs (scipy/HiGHS).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers.errors import ParameterError, SolverError
from controllers.kinematics import OuterLoopParams, lpv_coefficients

FloatArray = NDArray[np.float64]

#: Bump when the algorithm changes, so that cached results are recomputed.
ALGORITHM_VERSION = 1
_LP_TOL = 1e-9


@dataclass(frozen=True)
class Polytope:
    """The polytope ``{x : A x <= b}``."""

    A: FloatArray
    b: FloatArray

    def contains(self, x: FloatArray, tol: float = 1e-9) -> bool:
        """Whether ``x`` satisfies every row to within ``tol``."""
        return bool(np.all(self.A @ np.asarray(x, dtype=float) <= self.b + tol))

    def support(self, c: FloatArray) -> float:
        """Support function ``max c^T x`` over the polytope (an LP)."""
        return -_lp_min(-np.asarray(c, dtype=float), self.A, self.b)


@dataclass(frozen=True)
class TerminalIngredients:
    """Terminal penalty ``P``, terminal law ``u = K x`` and terminal set ``Omega`` (37)."""

    P: FloatArray  # terminal penalty (30), P = Y^{-1}
    K: FloatArray  # terminal control gain kappa_i = S Y^{-1}
    omega: Polytope  # terminal set Omega_i (37) as {x : A x <= b}
    v_range: tuple[float, float]  # LPV scheduling interval (18) [m/s]
    increments: bool  # whether (A3) was imposed (False for Controller B)
    iterations: int  # invariant-set iterations until the set stopped shrinking

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (lists of floats)."""
        return {
            "P": self.P.tolist(),
            "K": self.K.tolist(),
            "omega": {"A": self.omega.A.tolist(), "b": self.omega.b.tolist()},
            "v_range": list(self.v_range),
            "increments": self.increments,
            "iterations": self.iterations,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TerminalIngredients:
        """Inverse of :meth:`to_json`."""
        return cls(
            P=np.array(data["P"], dtype=float),
            K=np.array(data["K"], dtype=float),
            omega=Polytope(
                np.array(data["omega"]["A"], dtype=float), np.array(data["omega"]["b"], dtype=float)
            ),
            v_range=(float(data["v_range"][0]), float(data["v_range"][1])),
            increments=bool(data["increments"]),
            iterations=int(data["iterations"]),
        )


def solve_problem2(
    Q: FloatArray, R: FloatArray, A_vertices: list[FloatArray], B: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Problem 2: maximise ``log det Y`` subject to the Schur form of (34) at every vertex.

    Parameters
    ----------
    Q, R
        Stage weights (31), positive definite.
    A_vertices
        The LPV vertices (18).
    B
        Input matrix of (17).

    Returns
    -------
    tuple of ndarray
        ``(P, K)`` with ``P = Y^{-1}`` and ``K = S Y^{-1}``.

    Raises
    ------
    SolverError
        If the LMI is infeasible or the conic solver fails.
    """
    import cvxpy as cp

    n, m = B.shape
    # (34) is homogeneous in (P; Q, R): solve with weights scaled to order 1 and scale P back.
    # Table III's inner-loop weights span 1e-10 .. 5e7, far beyond a conic solver's tolerance.
    scale = float(np.max(np.diag(Q)))
    Qh = np.linalg.cholesky(Q / scale).T  # Q / scale = Qh^T Qh
    # An R far below Q (Gamma_u of Table III is 1e-17 of Gamma_x) makes the conic problem
    # ill-conditioned; raising it to 1e-8 keeps (34) valid for the true R (K^T R K only grows)
    # and the result is checked against the true R by _enforce_34.
    Rh = np.linalg.cholesky(R / scale + 1e-8 * np.eye(m)).T
    Y = cp.Variable((n, n), symmetric=True)
    S = cp.Variable((m, n))
    constraints = []
    for A in A_vertices:
        AY = A @ Y + B @ S
        lmi = cp.bmat(
            [
                [Y, AY.T, (Qh @ Y).T, (Rh @ S).T],
                [AY, Y, np.zeros((n, n)), np.zeros((n, m))],
                [Qh @ Y, np.zeros((n, n)), np.eye(n), np.zeros((n, m))],
                [Rh @ S, np.zeros((m, n)), np.zeros((m, n)), np.eye(m)],
            ]
        )
        # Symmetrise explicitly: cvxpy checks symmetry of PSD arguments.
        constraints.append(0.5 * (lmi + lmi.T) >> 0)
    problem = cp.Problem(cp.Maximize(cp.log_det(Y)), constraints)
    try:
        with warnings.catch_warnings():
            # an inaccurate optimum is accepted below and checked against (34) exactly by
            # _enforce_34, so cvxpy's warning says nothing the user must act on
            warnings.filterwarnings("ignore", "Solution may be inaccurate", UserWarning)
            problem.solve(solver=cp.CLARABEL)
    except cp.SolverError as e:  # pragma: no cover - backend failure
        raise SolverError(f"Problem 2 (LMI): the conic solver failed: {e}") from e
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or Y.value is None:
        raise SolverError(
            f"Problem 2 (LMI) is {problem.status}: no terminal law satisfies (34) for these "
            "weights and the speed range; widen the weights or narrow the speed range"
        )
    Yv = 0.5 * (Y.value + Y.value.T)
    P = np.linalg.inv(Yv)
    P = 0.5 * (P + P.T)
    K = np.asarray(S.value) @ P
    return _enforce_34(P * scale, K, Q, R, A_vertices, B), K


def decrease_matrix(
    P: FloatArray, K: FloatArray, Q: FloatArray, R: FloatArray, A: FloatArray, B: FloatArray
) -> FloatArray:
    """Left side minus right side of (34): ``Acl^T P Acl - P + Q + K^T R K`` (must be <= 0)."""
    Acl = A + B @ K
    return Acl.T @ P @ Acl - P + Q + K.T @ R @ K


def _enforce_34(
    P: FloatArray,
    K: FloatArray,
    Q: FloatArray,
    R: FloatArray,
    A_vertices: list[FloatArray],
    B: FloatArray,
) -> FloatArray:
    """Scale ``P`` up by the least factor that makes (34) hold exactly at every vertex.

    The interior-point solution satisfies the LMI only to the solver's tolerance, and inverting
    ``Y`` amplifies that (a residual of a few 1e-3 on ``P ~ 1e3``). With ``P' = a P`` the left
    side of (34) becomes ``a M - (a - 1)(Q + K^T R K)``, which is negative semi-definite for
    ``a >= q / (q - e)``, ``e`` the largest eigenvalue of ``M`` and ``q`` the smallest of
    ``Q + K^T R K``.
    """
    q = float(np.linalg.eigvalsh(Q + K.T @ R @ K).min())
    e = max(float(np.linalg.eigvalsh(decrease_matrix(P, K, Q, R, A, B)).max()) for A in A_vertices)
    margin = 1e-8 * q
    if e + margin <= 0.0:
        return P
    if e >= q:
        raise SolverError(
            "Problem 2 (LMI): the solver's terminal law does not satisfy (34) even approximately"
        )
    return P * (q / (q - e - margin))


def _lp_min(c: FloatArray, A: FloatArray, b: FloatArray) -> float:
    """``min c^T x`` subject to ``A x <= b`` (HiGHS); raises on infeasible or unbounded."""
    from scipy.optimize import linprog  # only when the ingredients are computed (0.4 s import)

    res = linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    if res.status != 0:
        raise SolverError(f"LP in the terminal-set computation failed: {res.message}")
    return float(res.fun)


def _normalise(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    norms = np.linalg.norm(A, axis=1)
    keep = norms > 1e-12
    if np.any(~keep & (b < 0)):
        raise SolverError("the terminal-set constraints are infeasible (0 <= negative)")
    return A[keep] / norms[keep, None], b[keep] / norms[keep]


def remove_redundant(A: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Drop the rows of ``{x : A x <= b}`` that the others imply (one LP per row).

    Near-duplicate rows are merged first; the remaining rows are tested one by one against the
    rows kept so far plus those not yet tested.
    """
    A, b = _normalise(A, b)
    # Merge (near-)parallel duplicates, keeping the tightest.
    order = np.lexsort((b, *np.round(A, 9).T[::-1]))
    A, b = A[order], b[order]
    uniq_A: list[FloatArray] = []
    uniq_b: list[float] = []
    for a_row, b_row in zip(A, b, strict=True):
        if uniq_A and np.allclose(a_row, uniq_A[-1], atol=1e-9):
            uniq_b[-1] = min(uniq_b[-1], b_row)
            continue
        uniq_A.append(a_row)
        uniq_b.append(float(b_row))
    A, b = np.array(uniq_A), np.array(uniq_b)
    keep = np.ones(len(b), dtype=bool)
    for r in range(len(b)):
        keep[r] = False
        others_A, others_b = A[keep], b[keep]
        # Bound the LP with the row itself relaxed by 1, so that it is never unbounded.
        test_A = np.vstack([others_A, A[r]])
        test_b = np.append(others_b, b[r] + 1.0)
        value = -_lp_min(-A[r], test_A, test_b)
        keep[r] = value > b[r] + _LP_TOL
    return A[keep], b[keep]


def constraint_polytope(
    params: OuterLoopParams, K: FloatArray, *, increments: bool = True
) -> Polytope:
    """The polytope of A1-A3 for the terminal law ``u = K x`` (see the module docstring)."""
    x_min, x_max = params.state_bounds(None)
    u_min, u_max = params.input_bounds()
    rows = [np.eye(3), -np.eye(3), K, -K]
    rhs = [x_max, -x_min, u_max, -u_min]
    if increments:
        du_min, du_max = params.increment_bounds()
        half_width = 0.5 * np.minimum(du_max, -du_min)
        rows += [K, -K]
        rhs += [half_width, half_width]
    return Polytope(np.vstack(rows), np.concatenate(rhs))


def invariant_set(
    A_closed: list[FloatArray], constraints: Polytope, max_iterations: int = 200
) -> tuple[Polytope, int]:
    """Maximal positively invariant polytope of ``x+ = A_v x`` (all ``A_v`` in ``A_closed``).

    Parameters
    ----------
    A_closed
        Closed-loop vertex matrices ``A_v + B K``.
    constraints
        Constraint polytope the set must lie in.
    max_iterations
        Safety limit on the number of backward steps.

    Returns
    -------
    tuple
        The invariant polytope, without redundant rows, and the number of iterations.

    Raises
    ------
    SolverError
        If the iteration does not terminate (closed loop not contractive).
    """
    A, b = remove_redundant(constraints.A, constraints.b)
    for iteration in range(1, max_iterations + 1):
        new_A = np.vstack([A @ Acl for Acl in A_closed])
        new_b = np.concatenate([b for _ in A_closed])
        new_A, new_b = _normalise(new_A, new_b)
        cutting = [
            r
            for r in range(len(new_b))
            if -_lp_min(-new_A[r], A, b) > new_b[r] + _LP_TOL * max(1.0, abs(new_b[r]))
        ]
        if not cutting:
            return Polytope(A, b), iteration
        A, b = remove_redundant(np.vstack([A, new_A[cutting]]), np.concatenate([b, new_b[cutting]]))
    raise SolverError(
        f"the terminal set did not converge in {max_iterations} iterations: the terminal law "
        "is not contractive on the speed range"
    )


def compute_terminal(
    params: OuterLoopParams, v_range: tuple[float, float], *, increments: bool = True
) -> TerminalIngredients:
    """Compute P, K (Problem 2) and Omega (37) from scratch (no cache)."""
    v_min, v_max = v_range
    if not 0 <= v_min < v_max:  # A(0) = I: standstill is a vertex like any other (17)
        raise ParameterError("v_range", f"expected 0 <= v_x_min < v_x_max, got {v_range!r}")
    A0, A1, B = lpv_coefficients(params.tau1)
    vertices = [A0 + v_min * A1, A0 + v_max * A1]
    P, K = solve_problem2(np.diag(params.Q), np.diag(params.R), vertices, B)
    omega, iterations = invariant_set(
        [Av + B @ K for Av in vertices], constraint_polytope(params, K, increments=increments)
    )
    return TerminalIngredients(
        P=P, K=K, omega=omega, v_range=(v_min, v_max), increments=increments, iterations=iterations
    )


def cache_root() -> Path:
    """The project's on-disk cache: ``$PLATOON_COSIM_CACHE`` or ``~/.cache/platoon-cosim``."""
    env = os.environ.get("PLATOON_COSIM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "platoon-cosim"


def cache_dir() -> Path:
    """Folder of the terminal ingredients in the on-disk cache (:func:`cache_root`)."""
    return cache_root() / "terminal"


def cache_key(params: OuterLoopParams, v_range: tuple[float, float], increments: bool) -> str:
    """Hash of everything the terminal ingredients depend on."""
    relevant = {
        "version": ALGORITHM_VERSION,
        "params": {
            k: v
            for k, v in dataclasses.asdict(params).items()
            if k not in ("h", "e_x_s", "e_y_s", "slack_weight", "slack_weight_quadratic")
        },
        "v_range": [float(v) for v in v_range],
        "increments": increments,
    }
    blob = json.dumps(relevant, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


def terminal_ingredients(
    params: OuterLoopParams,
    v_range: tuple[float, float],
    *,
    increments: bool = True,
    use_cache: bool = True,
) -> TerminalIngredients:
    """P, K and Omega for ``params`` over ``v_range``, from the disk cache when possible.

    Parameters
    ----------
    params
        Outer-loop parameters (weights, sets).
    v_range
        LPV scheduling interval ``(v_x_min, v_x_max)`` [m/s], normally the bounds of (8).
    increments
        Impose (A3). ``False`` gives the ingredients of Controller B.
    use_cache
        Read and write the cache in :func:`cache_dir`. A corrupt entry is recomputed.

    Returns
    -------
    TerminalIngredients
    """
    if not use_cache:
        return compute_terminal(params, v_range, increments=increments)
    path = cache_dir() / f"{cache_key(params, v_range, increments)}.json"
    try:
        return TerminalIngredients.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    result = compute_terminal(params, v_range, increments=increments)
    _write_cache(path, result.to_json())
    return result


def _write_cache(path: Path, document: dict[str, Any]) -> None:
    """Write a cache entry atomically; a read-only cache is silently skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(document, f)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home must not stop a run: the result is simply not cached


def pldi_vertices(tau2: float, gamma_min: float, gamma_max: float) -> list[FloatArray]:
    """The PLDI vertices (50)-(51) of the inner-loop error system, ``A_hat(gamma)``."""

    def A_hat(g: float) -> FloatArray:
        return np.array([[1.0, tau2 * g, 0.0], [-tau2 * g, 1.0, 0.0], [0.0, 0.0, 1.0]])

    return [A_hat(gamma_min), A_hat(gamma_max)]


def compute_gamma_h(
    Gamma_x: FloatArray, Gamma_u: FloatArray, tau2: float, gamma_range: tuple[float, float]
) -> FloatArray:
    """Terminal penalty Gamma_h of the inner loop: Lemma 2 in its discrete-time form.

    Lemma 2 as printed is a continuous-time condition (``A Y + B Z + (A Y + B Z)^T <= ...``)
    applied to the discrete matrices (49)-(51), whose ``A_hat`` is close to the identity: it
    certifies a fictitious continuous system ``dx/dt = A_hat x + B_hat u``, not the sampled
    error system, so it is meaningless here. Its discrete counterpart is the Schur form of
    ``(A + B K)^T G (A + B K) - G <= -Gamma_x - K^T Gamma_u K`` at both PLDI vertices, which is
    Problem 2 with (Gamma_x, Gamma_u, A_hat, B_hat = tau2 I): the same solver is used.
    """
    vertices = pldi_vertices(tau2, *gamma_range)
    G, _ = solve_problem2(Gamma_x, Gamma_u, vertices, tau2 * np.eye(3))
    return G


def gamma_h(params: Any, vehicle: Any, *, use_cache: bool = True) -> FloatArray:
    """Gamma_h for ``params`` (InnerLoopParams) and ``vehicle`` (yaw-rate bounds (8)), cached."""
    gx, gu = np.diag(params.Gamma_x), np.diag(params.Gamma_u)
    g_range = (vehicle.gamma_min, vehicle.gamma_max)
    if not use_cache:
        return compute_gamma_h(gx, gu, params.tau2, g_range)
    relevant = {
        "version": ALGORITHM_VERSION,
        "kind": "gamma_h",
        "Gamma_x": list(params.Gamma_x),
        "Gamma_u": list(params.Gamma_u),
        "tau2": params.tau2,
        "gamma_range": list(g_range),
    }
    key = hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:24]
    path = cache_dir() / f"gamma_h-{key}.json"
    try:
        return np.array(json.loads(path.read_text())["gamma_h"], dtype=float).reshape(3, 3)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    G = compute_gamma_h(gx, gu, params.tau2, g_range)
    _write_cache(path, {"gamma_h": G.tolist()})
    return G
