"""Closed-loop speed benchmarks of the two loops (DESIGN.md §7), and the ``bench`` summary.

These are the source of the README's solver figures; they are never timing assertions in the
tests. Three entry points:

* :func:`dmpc_benchmark` -- the outer loop's Problem 4 across QP backends
  (``benchmarks/bench_dmpc.py``);
* :func:`nmpc_benchmark` -- the inner loop's Problem 3, the Gauss-Newton real-time iteration
  against IPOPT (``benchmarks/bench_nmpc.py``);
* :func:`bench_summary` -- short versions of both in one JSON object
  (``platoon-cosim bench``).

Outer loop (:func:`dmpc_benchmark`)
-----------------------------------
1. Each scenario is run once in closed loop on the LPV model (17) with the baseline backend
   (``qpsolvers:quadprog``): the follower's speed is ``v(k) = v_leader(k) - u1(k-1)`` and
   ``x(k+1) = A(v(k)) x(k) + B u0(k) + w(k)``. The sequence of problems ``(x0, v, u_prev)`` it
   visits is recorded, so that every backend sees exactly the same problems.
2. The recorded sequence is replayed through a fresh :class:`controllers.dmpc.Dmpc` per scenario
   and backend, so warm starts happen along the sequence as they would in closed loop. The time
   of a call is ``OuterResult.solve_time_s`` (building the QP data + solving + assembling the
   result).
3. One untimed warm-up replay per backend comes first (imports, first-call costs). The timed
   replay is repeated ``repeats`` times per backend, interleaving the backends, and the
   **minimum over the repeats is kept per problem** (the machine is shared: 2 cores); the
   statistics below are over these per-problem minima, pooled over all scenarios.

Inner loop (:func:`nmpc_benchmark`)
-----------------------------------
One truck (:class:`controllers.vehicle.VehicleParams`, the paper's defaults) on the plant
(:func:`controllers.vehicle.plant_step`, 4 RK4 sub-steps per ``tau2 = 0.05 s``) tracks a
reference ``r(t) = [v_x^r, v_y^r, gamma^r]`` (:class:`InnerReference`) made of smooth speed
steps and lane changes: ``v_x^r`` moves between speeds along a quintic smoothstep, ``gamma^r`` of
a lane change is a positive then a negative ``sin^2`` bump (the heading turns and comes back; the
truck moves sideways by about ``v_x gamma_peak T^2 / 2`` for bumps of ``T`` seconds each), and
``v_y^r`` is the steady-state lateral speed of the linearised single-track model at ``v_x^r``
and ``gamma^r``, ``v_y = gamma (l_r - m v_x^2 l_f / ((l_f + l_r) k_r))`` with the rear axle's
cornering stiffness ``k_r = B_r C_r D_r``: a reference the truck can follow. At step ``k`` the
NMPC gets ``zeta(t) = r((k + t) tau2)``, ``t = 0..h``, a perfect preview as from (33).

1. The closed loop is run once per solver variant: the fast path (``"gauss-newton"``,
   ``max_iterations = 1``: the real-time iteration), Gauss-Newton to convergence
   (``max_iterations = 10``) and the reference (``"ipopt"``). The **closed-loop cost** of a run is
   ``sum_k ||xhat(k+1) - r((k+1) tau2)||^2_{Gamma_x}`` over the realised plant trajectory (the
   tracking part of (45)); the sum of the predicted costs ``InnerResult.cost`` is reported too.
   The cost gap is ``(J - J_ipopt) / J_ipopt``.
2. The problems ``(xhat0, zeta)`` of the IPOPT run are recorded and replayed through a fresh
   :class:`controllers.nmpc.Nmpc` per variant, warm-started along the sequence. Each fresh
   solver first solves the first problem untimed and is then ``reset()`` (IPOPT's ``nlpsol`` is
   built on the first solve). The time of a call is ``InnerResult.solve_time_s``.
3. The casadi C code is compiled when the first ``Nmpc`` is built (cached on disk); this and an
   untimed warm-up replay of the first :data:`NMPC_WARMUP_STEPS` problems per variant come
   before the timed replays, repeated ``repeats`` times with the variants interleaved, keeping
   the minimum per problem.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers.dmpc import Dmpc, OuterStatus, closed_loop_lpv
from controllers.kinematics import OuterLoopParams
from controllers.nmpc import InnerLoopParams, InnerStatus, Nmpc
from controllers.qp import DEFAULT_BACKEND, INF, backend_names
from controllers.terminal import TerminalIngredients, gamma_h, terminal_ingredients
from controllers.vehicle import VehicleParams, plant_step

FloatArray = NDArray[np.float64]

# ---------------------------------------------------------------------------------------------
# Outer loop: Problem 4 across QP backends.

#: The reference every backend is compared with: ``qpsolvers.solve_qp(..., solver="quadprog")``.
DMPC_BASELINE = "qpsolvers:quadprog"
#: Backends benchmarked by default (the baseline last).
DMPC_BACKENDS = ("daqp", "daqp-warm", "daqp-model", "proxsuite", DMPC_BASELINE)
#: LPV scheduling interval (18): v_x^min, v_x^max [m/s] (Table III).
V_RANGE = (10.0, 35.0)
#: Targets (DESIGN.md §7): p99 per solve [s], median speed-up over the baseline [-], and the
#: largest admissible difference to the baseline's u(0|k) [m/s, m/s, rad/s].
DMPC_TARGET_P99_S = 0.3e-3
DMPC_TARGET_SPEEDUP = 2.0
DMPC_TARGET_DIFF = 1e-6
#: Timed replays per solver; the minimum per problem is kept.
REPEATS = 3


@dataclass(frozen=True)
class DmpcScenario:
    """One closed-loop run of the outer loop on the LPV model (17)."""

    name: str
    x0: tuple[float, float, float]  # x(0) = [e_x, e_y, e_psi] [m, m, rad]
    u_prev: tuple[float, float, float]  # u(-1) [m/s, m/s, rad/s]
    steps: int  # outer steps (tau1 each)
    # Leader speed profile: (first step, speed [m/s]) pieces, in increasing order of step.
    leader: tuple[tuple[int, float], ...] = ((0, 15.0),)
    noise_std: tuple[float, float, float] | None = None  # std of the additive w(k) on x
    seed: int = 0  # seed of w(k)

    def leader_speed(self, k: int) -> float:
        """Leader speed ``v_leader(k)`` [m/s] at outer step ``k``."""
        speed = self.leader[0][1]
        for start, value in self.leader:
            if k >= start:
                speed = value
        return speed


@dataclass(frozen=True)
class ProblemSequence:
    """The problems ``(x0, v, u_prev)`` visited by a closed-loop run, in order."""

    scenario: str
    x0: FloatArray  # (n, 3)
    v: FloatArray  # (n,) scheduling speed v_leader(k) - u1(k-1) [m/s]
    u_prev: FloatArray  # (n, 3)
    v_out_of_range: int  # steps with v outside V_RANGE (the terminal ingredients' interval)

    def __len__(self) -> int:
        return int(self.v.shape[0])


@dataclass(frozen=True)
class Replay:
    """Solutions and times of one backend along one problem sequence."""

    times_s: FloatArray  # (n,) solve_time_s of each call [s]
    u: FloatArray  # (n, h, 3) input sequences
    status: tuple[str, ...]  # OuterStatus values


def dmpc_scenarios(quick: bool = False) -> list[DmpcScenario]:
    """The outer-loop benchmark's scenarios: Cases 1 and 2 of Section V.A and two disturbed runs.

    Parameters
    ----------
    quick
        Fewer steps (a smoke test): 20 instead of 120 for the Cases, 30 instead of 200 for the
        disturbed runs.

    Returns
    -------
    list of DmpcScenario
        Case 1 and Case 2 (leader at 15 m/s; Case 2 starts outside X, so its first steps are
        softened) and Case 1 with a seeded additive disturbance
        ``w ~ N(0, diag[0.3, 0.2, 0.05]^2)`` and leader steps 15 -> 20 -> 12 m/s, seeds 1, 2.
        (With the smaller ``[0.3, 0.05, 0.01]`` only the first two steps had an active
        constraint; with these, about a fifth of the steps have active increment
        constraints (29f), which is what exercises the warm starts. The leader's steps only
        change the LPV parameter: ``u1`` is the relative speed itself.)
    """
    n_case, n_dist = (20, 30) if quick else (120, 200)
    profile = ((0, 15.0), (round(0.3 * n_dist), 20.0), (round(0.65 * n_dist), 12.0))
    x0_1, u_prev_1 = (5.0, 0.8, -0.2), (3.0, -0.2, 0.01)  # Case 1 (Section V.A)
    return [
        DmpcScenario("case1", x0=x0_1, u_prev=u_prev_1, steps=n_case),
        DmpcScenario("case2", x0=(35.0, -0.7, -0.02), u_prev=(-10.0, -0.8, -0.02), steps=n_case),
        *(
            DmpcScenario(
                f"disturbed-s{seed}",
                x0=x0_1,
                u_prev=u_prev_1,
                steps=n_dist,
                leader=profile,
                noise_std=(0.3, 0.2, 0.05),
                seed=seed,
            )
            for seed in (1, 2)
        ),
    ]


def record_dmpc(
    scenario: DmpcScenario,
    params: OuterLoopParams,
    terminal: TerminalIngredients,
    backend: str = DMPC_BASELINE,
) -> ProblemSequence:
    """Run ``scenario`` in closed loop with ``backend`` and record the problems it visits.

    The loop is :func:`controllers.dmpc.closed_loop_lpv`; the problem of step ``k`` is
    ``(x(k), v_leader(k) - u1(k-1), u(k-1))``.

    Parameters
    ----------
    scenario
        The closed-loop run.
    params, terminal
        Outer-loop parameters and terminal ingredients of the controller.
    backend
        QP backend whose solutions drive the loop (the baseline).

    Returns
    -------
    ProblemSequence
        ``(x0, v, u_prev)`` of every step.
    """
    tau1 = params.tau1
    disturbance = None
    if scenario.noise_std is not None:
        rng = np.random.default_rng(scenario.seed)
        std = np.asarray(scenario.noise_std, dtype=float)

        def disturbance(_k: int) -> FloatArray:
            return rng.normal(0.0, std)

    u_init = np.asarray(scenario.u_prev, dtype=float)
    run = closed_loop_lpv(
        Dmpc(params, terminal, backend=backend),
        np.asarray(scenario.x0, dtype=float),
        u_init,
        lambda t: scenario.leader_speed(round(t / tau1)),
        scenario.steps,
        tau1,
        disturbance,
    )
    u_prev = np.vstack([u_init, run.u[:-1]])
    v = np.array([scenario.leader_speed(k) for k in range(scenario.steps)]) - u_prev[:, 0]
    out_of_range = int(np.sum((v < V_RANGE[0]) | (v > V_RANGE[1])))
    return ProblemSequence(scenario.name, run.x, v, u_prev, out_of_range)


def replay_dmpc(
    seq: ProblemSequence, params: OuterLoopParams, terminal: TerminalIngredients, backend: str
) -> Replay:
    """Solve the problems of ``seq`` in order with a fresh ``Dmpc`` on ``backend``.

    Parameters
    ----------
    seq
        Recorded problems.
    params, terminal
        Outer-loop parameters and terminal ingredients.
    backend
        QP backend name (``controllers.qp.make_backend``).

    Returns
    -------
    Replay
        ``solve_time_s``, the input sequence and the status of every call.
    """
    dmpc = Dmpc(params, terminal, backend=backend)
    n = len(seq)
    times = np.empty(n)
    u = np.empty((n, params.h, 3))
    status: list[str] = []
    gc.collect()
    for i in range(n):
        res = dmpc.solve(seq.x0[i], float(seq.v[i]), seq.u_prev[i])
        times[i] = res.solve_time_s
        u[i] = res.u
        status.append(res.status.value)
    return Replay(times, u, tuple(status))


def time_components(
    seq: ProblemSequence, params: OuterLoopParams, terminal: TerminalIngredients, backend: str
) -> tuple[FloatArray, FloatArray]:
    """Time building the QP data and the backend call separately, along ``seq``.

    Follows the path of ``Dmpc.solve``: the hard problem, and the softened one when the backend
    reports the hard one infeasible (both times then add up).

    Parameters
    ----------
    seq
        Recorded problems.
    params, terminal
        Outer-loop parameters and terminal ingredients.
    backend
        QP backend name.

    Returns
    -------
    build_s, solve_s : ndarray
        Per problem: time of ``Dmpc.qp_data`` and of ``backend.solve`` (wrapper included) [s].
    """
    dmpc = Dmpc(params, terminal, backend=backend)
    n = len(seq)
    build, solve = np.empty(n), np.empty(n)
    gc.collect()
    for i in range(n):
        x0, v, u_prev = seq.x0[i], float(seq.v[i]), seq.u_prev[i]
        t0 = time.perf_counter()
        data = dmpc.qp_data(x0, v, u_prev)
        t1 = time.perf_counter()
        sol = dmpc.backend.solve(*data)
        t2 = time.perf_counter()
        b, s = t1 - t0, t2 - t1
        if not sol.ok:
            t0 = time.perf_counter()
            data = dmpc.qp_data(x0, v, u_prev, soft=True)
            t1 = time.perf_counter()
            dmpc.soft_backend.solve(*data)
            t2 = time.perf_counter()
            b, s = b + t1 - t0, s + t2 - t1
        build[i], solve[i] = b, s
    return build, solve


def count_active(
    seq: ProblemSequence,
    rep: Replay,
    params: OuterLoopParams,
    terminal: TerminalIngredients,
    tol: float = 1e-7,
) -> int:
    """Number of problems of ``seq`` whose hard solution in ``rep`` has an active inequality.

    Parameters
    ----------
    seq
        Recorded problems.
    rep
        Their solutions (normally the baseline's).
    params, terminal
        Outer-loop parameters and terminal ingredients.
    tol
        Distance to a finite bound below which a row counts as active.

    Returns
    -------
    int
        Count over the problems solved without slack (``optimal``).
    """
    dmpc = Dmpc(params, terminal, backend=DMPC_BASELINE)
    count = 0
    for i in range(len(seq)):
        if rep.status[i] != OuterStatus.OPTIMAL.value:
            continue
        _H, _g, C, lower, upper = dmpc.qp_data(seq.x0[i], float(seq.v[i]), seq.u_prev[i])
        z = rep.u[i].ravel()
        y = np.concatenate([z, C @ z])
        at_lower = (lower > -INF) & (np.abs(y - lower) < tol)
        at_upper = (upper < INF) & (np.abs(y - upper) < tol)
        count += bool(np.any(at_lower | at_upper))
    return count


def _stats(t: FloatArray) -> dict[str, float]:
    return {
        "median_s": float(np.median(t)),
        "p99_s": float(np.percentile(t, 99)),
        "max_s": float(np.max(t)),
    }


def dmpc_benchmark(
    quick: bool = False,
    *,
    backends: Sequence[str] = DMPC_BACKENDS,
    repeats: int = REPEATS,
) -> dict[str, Any]:
    """Run the outer-loop benchmark and return its figures as a JSON-serialisable dict.

    Parameters
    ----------
    quick
        Fewer steps per scenario (a smoke test; the figures are then noisy).
    backends
        Backend names; the baseline (``qpsolvers:quadprog``) is always added.
    repeats
        Timed replays per backend; the minimum time per problem is kept.

    Returns
    -------
    dict
        One entry per backend name with ``median_s``, ``p99_s``, ``max_s`` (per solve [s]),
        ``max_at`` (``"scenario[step]"`` of the slowest problem),
        ``speedup`` (baseline median / median), ``speedup_p99``, ``max_diff`` (largest
        ``|u0 - u0_baseline|`` over all problems), ``max_diff_seq`` (the same over the whole
        input sequence), ``softened``, ``fallbacks`` (status counts); and ``baseline``,
        ``default`` (``DEFAULT_BACKEND``), ``fastest`` (by median), ``targets`` (the verdict
        for the default backend), ``split`` (build / backend / rest of ``Dmpc.solve`` for the
        default backend), ``problems`` (per scenario: count, problems with an active inequality
        and softened steps in the baseline's solutions, steps with the speed outside
        ``V_RANGE``), ``repeats``, ``quick``.

    Raises
    ------
    ValueError
        If a backend is not available on this installation.
    """
    names = list(dict.fromkeys([*backends, DMPC_BASELINE]))
    available = backend_names()
    missing = [b for b in names if b not in available]
    if missing:
        raise ValueError(f"backends not available here: {missing}; available: {available}")
    params = OuterLoopParams()
    terminal = terminal_ingredients(params, V_RANGE)
    seqs = [record_dmpc(sc, params, terminal) for sc in dmpc_scenarios(quick)]

    for b in names:  # warm-up: imports, first calls, caches; not timed
        replay_dmpc(seqs[0], params, terminal, b)

    replays: dict[str, list[list[Replay]]] = {b: [] for b in names}
    for _ in range(repeats):
        for b in names:  # interleaved, so that slow phases of the machine hit all backends
            replays[b].append([replay_dmpc(s, params, terminal, b) for s in seqs])

    def best_times(reps: list[list[Replay]]) -> FloatArray:
        per_seq = [np.min([r[j].times_s for r in reps], axis=0) for j in range(len(seqs))]
        return np.concatenate(per_seq)

    times = {b: best_times(replays[b]) for b in names}
    labels = [f"{s.scenario}[{k}]" for s in seqs for k in range(len(s))]
    u_all = {b: np.concatenate([r.u for r in replays[b][0]]) for b in names}
    status_all = {b: [s for r in replays[b][0] for s in r.status] for b in names}
    base_stats = _stats(times[DMPC_BASELINE])
    out: dict[str, Any] = {}
    for b in names:
        st = _stats(times[b])
        diff = np.abs(u_all[b] - u_all[DMPC_BASELINE])
        out[b] = {
            **st,
            "max_at": labels[int(np.argmax(times[b]))],
            "speedup": base_stats["median_s"] / st["median_s"],
            "speedup_p99": base_stats["p99_s"] / st["p99_s"],
            "max_diff": float(np.max(diff[:, 0, :])),
            "max_diff_seq": float(np.max(diff)),
            "softened": status_all[b].count(OuterStatus.SOFTENED.value),
            "fallbacks": status_all[b].count(OuterStatus.FALLBACK.value),
        }

    default = DEFAULT_BACKEND
    split: dict[str, Any] = {"backend": default}
    if default in names:
        comps = [
            [time_components(s, params, terminal, default) for s in seqs] for _ in range(repeats)
        ]
        build = np.concatenate([np.min([c[j][0] for c in comps], axis=0) for j in range(len(seqs))])
        solve = np.concatenate([np.min([c[j][1] for c in comps], axis=0) for j in range(len(seqs))])
        rest = times[default] - build - solve  # result assembly in Dmpc.solve (+ noise)
        for key, t in (("build", build), ("solve", solve), ("rest", rest)):
            split[key] = {"median_s": float(np.median(t)), "p99_s": float(np.percentile(t, 99))}
        total = times[default]
        slow = total >= np.percentile(total, 99)
        split["p99_tail"] = {  # the problems at or above the p99 of the total time
            "count": int(slow.sum()),
            "build_s": float(np.mean(build[slow])),
            "solve_s": float(np.mean(solve[slow])),
            "softened": int(
                sum(
                    s == OuterStatus.SOFTENED.value
                    for s, sl in zip(status_all[default], slow, strict=True)
                    if sl
                )
            ),
        }

    timed = [b for b in names if b != DMPC_BASELINE]
    fastest = min(timed, key=lambda b: out[b]["median_s"]) if timed else DMPC_BASELINE
    fastest_p99 = min(timed, key=lambda b: out[b]["p99_s"]) if timed else DMPC_BASELINE
    targets: dict[str, Any] = {"backend": default}
    if default in out:
        d = out[default]
        targets.update(
            p99_ok=d["p99_s"] <= DMPC_TARGET_P99_S,
            speedup_ok=d["speedup"] >= DMPC_TARGET_SPEEDUP,
            diff_ok=d["max_diff"] <= DMPC_TARGET_DIFF,
            default_is_fastest=default == fastest,
        )
        targets["all_ok"] = all(
            targets[k] for k in ("p99_ok", "speedup_ok", "diff_ok", "default_is_fastest")
        )
    out.update(
        baseline=DMPC_BASELINE,
        default=default,
        fastest=fastest,
        fastest_p99=fastest_p99,
        targets=targets,
        split=split,
        problems={
            s.scenario: {
                "count": len(s),
                "active": count_active(s, r, params, terminal),
                "softened": sum(st == OuterStatus.SOFTENED.value for st in r.status),
                "v_out_of_range": s.v_out_of_range,
            }
            for s, r in zip(seqs, replays[DMPC_BASELINE][0], strict=True)
        },
        repeats=repeats,
        quick=quick,
    )
    return out


def _us(t: float) -> str:
    return f"{t * 1e6:8.1f}"


def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


def format_dmpc_table(result: dict[str, Any]) -> str:
    """Render the dict of :func:`dmpc_benchmark` as the plain-text report.

    Parameters
    ----------
    result
        Output of :func:`dmpc_benchmark`.

    Returns
    -------
    str
        The table, the build/solve split of the default backend and the verdict line.
    """
    base, default = result["baseline"], result["default"]
    names = [k for k, v in result.items() if isinstance(v, dict) and "median_s" in v]
    probs = result["problems"]
    n = sum(p["count"] for p in probs.values())
    lines = [
        f"Problem 4 (condensed, h = {OuterLoopParams().h}), closed loop on the LPV model, "
        f"{n} problems: "
        + ", ".join(
            f"{k} {p['count']} ({p['active']} with active constraints, {p['softened']} softened)"
            for k, p in probs.items()
        ),
        f"time per call = Dmpc.solve().solve_time_s (build + solve + result); per problem the "
        f"minimum of {result['repeats']} replays; baseline {base}"
        + (" [QUICK: smoke test, noisy]" if result["quick"] else ""),
        "",
        f"{'backend':<20} {'median':>8} {'p99':>8} {'max':>8}  {'x med':>6} {'x p99':>6}"
        f"  {'max|du0|':>9} {'max|dU|':>9}  {'soft':>4} {'fall':>4}",
        f"{'':<20} {'[us]':>8} {'[us]':>8} {'[us]':>8}",
    ]
    for b in names:
        r = result[b]
        mark = " *" if b == default else ""
        lines.append(
            f"{b + mark:<20} {_us(r['median_s'])} {_us(r['p99_s'])} {_us(r['max_s'])}  "
            f"{r['speedup']:6.2f} {r['speedup_p99']:6.2f}  {r['max_diff']:9.1e} "
            f"{r['max_diff_seq']:9.1e}  {r['softened']:4d} {r['fallbacks']:4d}"
        )
    lines.append("(* DEFAULT_BACKEND; x med / x p99: speed-up vs the baseline; du0: vs baseline)")
    split = result["split"]
    if "build" in split:
        tail = split["p99_tail"]
        lines += [
            "",
            f"split for {split['backend']} (median / p99 [us]): "
            f"build qp_data {_us(split['build']['median_s']).strip()} / "
            f"{_us(split['build']['p99_s']).strip()}, "
            f"backend.solve {_us(split['solve']['median_s']).strip()} / "
            f"{_us(split['solve']['p99_s']).strip()}, "
            f"rest of Dmpc.solve {_us(split['rest']['median_s']).strip()} / "
            f"{_us(split['rest']['p99_s']).strip()}",
            f"  the {tail['count']} calls >= p99: mean build {_us(tail['build_s']).strip()} us, "
            f"mean backend {_us(tail['solve_s']).strip()} us, {tail['softened']} softened",
        ]
    tg = result["targets"]
    if "all_ok" in tg:
        d = result[default]
        lines += [
            "",
            ("[quick: indicative only] " if result["quick"] else "")
            + f"verdict ({default}): p99 {_us(d['p99_s']).strip()} us <= "
            f"{DMPC_TARGET_P99_S * 1e6:.0f} us {_ok(tg['p99_ok'])}; median speed-up "
            f"{d['speedup']:.2f}x >= {DMPC_TARGET_SPEEDUP:.0f}x {_ok(tg['speedup_ok'])}; "
            f"max|du0| {d['max_diff']:.1e} <= {DMPC_TARGET_DIFF:.0e} {_ok(tg['diff_ok'])}; "
            f"fastest (median) {result['fastest']}, (p99) {result['fastest_p99']}: "
            + ("DEFAULT_BACKEND is the fastest" if tg["default_is_fastest"] else "see warning"),
        ]
        if not tg["default_is_fastest"]:
            lines.append(
                f"WARNING: DEFAULT_BACKEND = {default!r} but {result['fastest']!r} was faster "
                "(median) in this run"
            )
    outside = {k: p["v_out_of_range"] for k, p in probs.items() if p["v_out_of_range"]}
    if outside:
        lines.append(f"WARNING: speed outside the LPV interval {V_RANGE} m/s: {outside} steps")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Inner loop: Problem 3, Gauss-Newton real-time iteration against IPOPT.

#: The reference solver of the inner loop and the fast path (InnerLoopParams.solver values).
NMPC_BASELINE = "ipopt"
NMPC_FAST = "gauss-newton"
#: Solver variants: name -> (InnerLoopParams.solver, max_iterations). The fast path first.
NMPC_VARIANTS: dict[str, tuple[str, int]] = {
    NMPC_FAST: ("gauss-newton", 1),  # real-time iteration (the default)
    "gauss-newton-converged": ("gauss-newton", 10),
    NMPC_BASELINE: ("ipopt", 1),  # max_iterations is not used by ipopt
}
#: Targets of the fast path: p99 per solve [s], median speed-up over IPOPT [-], largest relative
#: closed-loop cost gap to IPOPT [-].
NMPC_TARGET_P99_S = 0.5e-3
NMPC_TARGET_SPEEDUP = 5.0
NMPC_TARGET_COST_GAP = 0.01
#: RK4 sub-steps of the plant per tau2 (as in controllers.platoon.PlatoonConfig).
PLANT_SUBSTEPS = 4
#: Problems of the untimed warm-up replay per solver variant.
NMPC_WARMUP_STEPS = 50


def _smoothstep(s: FloatArray) -> FloatArray:
    """Quintic smoothstep: 0 for s <= 0, 1 for s >= 1, C2 in between."""
    s = np.clip(s, 0.0, 1.0)
    out: FloatArray = s * s * s * (s * (6.0 * s - 15.0) + 10.0)
    return out


def _bump(s: FloatArray) -> FloatArray:
    """``sin^2(pi s)`` on [0, 1], 0 outside: a C1 bump of height 1 and mean 1/2."""
    inside = (s > 0.0) & (s < 1.0)
    out: FloatArray = np.where(inside, np.sin(np.pi * np.clip(s, 0.0, 1.0)) ** 2, 0.0)
    return out


@dataclass(frozen=True)
class InnerReference:
    """A reference ``r(t) = [v_x^r, v_y^r, gamma^r]`` of smooth speed steps and lane changes."""

    name: str
    steps: int  # inner steps of the closed-loop run (tau2 each)
    v0: float = 20.0  # initial speed [m/s]
    # (start [s], duration [s], speed change [m/s]): quintic smoothstep in v_x^r
    speed_steps: tuple[tuple[float, float, float], ...] = ()
    # (start [s], duration [s], peak yaw rate [rad/s]): gamma^r is +peak sin^2 over the first
    # half of the duration and -peak sin^2 over the second (peak > 0: to the left)
    lane_changes: tuple[tuple[float, float, float], ...] = ()

    def __call__(self, t: FloatArray, vehicle: VehicleParams) -> FloatArray:
        """The reference at the times ``t`` [s].

        Parameters
        ----------
        t
            Times [s], any shape.
        vehicle
            The truck (``v_y^r`` is its steady-state lateral speed at ``v_x^r``, ``gamma^r``).

        Returns
        -------
        ndarray
            Shape ``t.shape + (3,)``: ``[v_x^r [m/s], v_y^r [m/s], gamma^r [rad/s]]``.
        """
        t = np.asarray(t, dtype=float)
        v_x = np.full(t.shape, self.v0)
        for start, duration, dv in self.speed_steps:
            v_x = v_x + dv * _smoothstep((t - start) / duration)
        gamma = np.zeros(t.shape)
        for start, duration, peak in self.lane_changes:
            half = 0.5 * duration
            gamma = gamma + peak * (_bump((t - start) / half) - _bump((t - start - half) / half))
        v_y = gamma * _understeer_lever(v_x, vehicle)
        return np.stack([v_x, v_y, gamma], axis=-1)

    def describe(self) -> str:
        """One line naming the manoeuvres."""
        parts = [
            f"v_x^r {dv:+.0f} m/s over t = {s:g}..{s + d:g} s" for s, d, dv in self.speed_steps
        ]
        parts += [
            f"lane change {'left' if g > 0 else 'right'} (gamma^r +-{abs(g):g} rad/s) over "
            f"t = {s:g}..{s + d:g} s"
            for s, d, g in self.lane_changes
        ]
        return f"{self.name}: from v_x = {self.v0:g} m/s, " + ", ".join(parts)


def _understeer_lever(v_x: FloatArray, p: VehicleParams) -> FloatArray:
    """``v_y / gamma`` in steady cornering of the linearised single-track model (2), (5) [m].

    From ``v_y_dot = gamma_dot = 0``: ``F_yr = m v_x gamma l_f / (l_f + l_r)`` and, with the rear
    cornering stiffness ``k_r = B_r C_r D_r`` (the Magic Formula's slope at 0),
    ``v_y = l_r gamma - v_x F_yr / k_r``.
    """
    stiffness = p.B_r * p.C_r * p.D_r
    out: FloatArray = p.l_r - p.m * v_x**2 * p.l_f / ((p.l_f + p.l_r) * stiffness)
    return out


def nmpc_reference(quick: bool = False) -> InnerReference:
    """The inner-loop benchmark's reference.

    Parameters
    ----------
    quick
        A 10 s smoke test (200 steps) instead of the 20 s run (400 steps).

    Returns
    -------
    InnerReference
        Full: speed step 20 -> 23 m/s (t = 1..3 s), a lane change to the left (5..10 s, gamma^r
        peaks of 0.05 rad/s, about 3.6 m sideways at 23 m/s), and the lane change back to the
        right (12..17 s) while braking 23 -> 20 m/s (12..16 s). Quick: the speed step
        (0.5..2.5 s), then the lane change to the left while braking (3..8 s).
    """
    if quick:
        return InnerReference(
            "quick",
            steps=200,
            speed_steps=((0.5, 2.0, 3.0), (4.0, 3.0, -3.0)),
            lane_changes=((3.0, 5.0, 0.05),),
        )
    return InnerReference(
        "full",
        steps=400,
        speed_steps=((1.0, 2.0, 3.0), (12.0, 4.0, -3.0)),
        lane_changes=((5.0, 5.0, 0.05), (12.0, 5.0, -0.05)),
    )


@dataclass(frozen=True)
class InnerProblems:
    """The problems ``(xhat0, zeta)`` visited by an inner closed-loop run, in order."""

    xhat0: FloatArray  # (n, 3) measured [v_x, v_y, gamma]
    zeta: FloatArray  # (n, h + 1, 3) reference over the horizon

    def __len__(self) -> int:
        return int(self.xhat0.shape[0])


@dataclass(frozen=True)
class InnerRun:
    """One closed-loop run of the NMPC on the plant."""

    t: FloatArray  # (n + 1,) [s]
    state: FloatArray  # (n + 1, 6) plant state [x, y, psi, v_x, v_y, gamma]
    inputs: FloatArray  # (n, 2) applied [F_x [N], delta_f [rad]]
    reference: FloatArray  # (n + 1, 3) r(t)
    problems: InnerProblems
    predicted_cost: FloatArray  # (n,) InnerResult.cost of every step
    status: tuple[str, ...]  # InnerStatus values
    iterations: FloatArray  # (n,)

    def tracking_cost(self, gamma_x: Sequence[float]) -> float:
        """``sum_k ||xhat(k+1) - r((k+1) tau2)||^2_{Gamma_x}`` over the realised trajectory."""
        e = self.state[1:, 3:] - self.reference[1:]
        return float(np.sum(e * e * np.asarray(gamma_x)))


@dataclass(frozen=True)
class InnerReplay:
    """Solutions and times of one solver variant along one problem sequence."""

    times_s: FloatArray  # (n,) solve_time_s of each call [s]
    u0: FloatArray  # (n, 2) first input [F_x [N], delta_f [rad]]
    status: tuple[str, ...]  # InnerStatus values
    iterations: FloatArray  # (n,)


def _inner_params(variant: str) -> InnerLoopParams:
    solver, iterations = NMPC_VARIANTS[variant]
    return InnerLoopParams(solver=solver, max_iterations=iterations)


def closed_loop_nmpc(
    nmpc: Nmpc,
    reference: InnerReference,
    vehicle: VehicleParams,
    plant_substeps: int = PLANT_SUBSTEPS,
) -> InnerRun:
    """Run ``nmpc`` in closed loop on the plant along ``reference``.

    The truck starts on the reference, driving straight at ``reference.v0`` (``y = psi = 0``);
    at step ``k`` the NMPC gets ``zeta(t) = r((k + t) tau2)``, ``t = 0..h``, and its ``u0`` is
    held over ``tau2`` by :func:`controllers.vehicle.plant_step`.

    Parameters
    ----------
    nmpc
        The inner-loop controller (its warm start is reset first).
    reference
        The reference and the number of steps.
    vehicle
        The plant (the same parameters as the NMPC's model).
    plant_substeps
        RK4 sub-steps of the plant per ``tau2``.

    Returns
    -------
    InnerRun
    """
    tau2, h, n = nmpc.params.tau2, nmpc.params.h, reference.steps
    nmpc.reset()
    t_all = np.asarray(tau2 * np.arange(n + h + 1), dtype=np.float64)
    r_all = reference(t_all, vehicle)
    state = np.empty((n + 1, 6))
    state[0] = [0.0, 0.0, 0.0, reference.v0, 0.0, 0.0]
    inputs = np.empty((n, 2))
    xhat0, zeta = np.empty((n, 3)), np.empty((n, h + 1, 3))
    cost, iterations = np.empty(n), np.empty(n)
    status: list[str] = []
    for k in range(n):
        xhat0[k], zeta[k] = state[k, 3:], r_all[k : k + h + 1]
        res = nmpc.solve(xhat0[k], zeta[k])
        inputs[k] = res.u0
        cost[k], iterations[k] = res.cost, res.iterations
        status.append(res.status.value)
        state[k + 1] = plant_step(state[k], inputs[k], tau2, vehicle, plant_substeps)
    return InnerRun(
        t=t_all[: n + 1],
        state=state,
        inputs=inputs,
        reference=r_all[: n + 1],
        problems=InnerProblems(xhat0, zeta),
        predicted_cost=cost,
        status=tuple(status),
        iterations=iterations,
    )


def replay_nmpc(
    problems: InnerProblems,
    vehicle: VehicleParams,
    params: InnerLoopParams,
    terminal: FloatArray,
    count: int | None = None,
) -> InnerReplay:
    """Solve the problems in order with a fresh ``Nmpc`` (warm-started along the sequence).

    The fresh solver first solves the first problem untimed and is then ``reset()``, so that
    one-time costs (IPOPT's ``nlpsol`` is built on the first solve) stay out of the times.

    Parameters
    ----------
    problems
        Recorded problems.
    vehicle, params, terminal
        The truck, the inner-loop parameters (solver, iterations) and Gamma_h.
    count
        Solve only the first ``count`` problems (default: all).

    Returns
    -------
    InnerReplay
        ``solve_time_s``, ``u0``, the status and the iterations of every call.
    """
    nmpc = Nmpc(vehicle, params, terminal)
    n = len(problems) if count is None else min(count, len(problems))
    nmpc.solve(problems.xhat0[0], problems.zeta[0])
    nmpc.reset()
    times, u0, iterations = np.empty(n), np.empty((n, 2)), np.empty(n)
    status: list[str] = []
    gc.collect()
    for i in range(n):
        res = nmpc.solve(problems.xhat0[i], problems.zeta[i])
        times[i] = res.solve_time_s
        u0[i] = res.u0
        iterations[i] = res.iterations
        status.append(res.status.value)
    return InnerReplay(times, u0, tuple(status), iterations)


def nmpc_benchmark(quick: bool = False, *, repeats: int = REPEATS) -> dict[str, Any]:
    """Run the inner-loop benchmark and return its figures as a JSON-serialisable dict.

    Parameters
    ----------
    quick
        The 10 s reference (200 steps) instead of the 20 s one (400 steps): a smoke test.
    repeats
        Timed replays per solver variant; the minimum time per problem is kept.

    Returns
    -------
    dict
        One entry per variant (``"gauss-newton"``: the real-time iteration,
        ``"gauss-newton-converged"``: up to 10 iterations, ``"ipopt"``) with ``solver``,
        ``max_iterations``, per solve of the replay ``median_s``, ``p99_s``, ``max_s``,
        ``max_at`` (step of the slowest problem), ``speedup`` (IPOPT median / median),
        ``speedup_p99``, ``iterations_mean``, ``iterations_max``, ``max_du0`` (largest
        ``|u0 - u0_ipopt|`` over the replay, ``[F_x [N], delta_f [rad]]``), ``iteration_limit``,
        ``softened``, ``fallbacks`` (status counts in the replay); and of the variant's own
        closed loop ``cost`` (tracking cost of the realised trajectory), ``cost_gap``
        (``(cost - cost_ipopt) / cost_ipopt``), ``predicted_cost`` (sum of
        ``InnerResult.cost``), ``predicted_cost_gap``, ``max_abs_error`` (largest
        ``|xhat - r|`` per component), ``lateral_peak_m`` (largest ``|y|``),
        ``lateral_offset_m`` (final ``y``), ``loop_softened``, ``loop_fallbacks``. Also
        ``baseline``, ``fast``, ``recorded_with`` (the variant whose closed loop gave the
        replayed problems), ``targets`` (verdict for the fast path), ``reference``
        (description, steps, tau2, plant sub-steps), ``setup_s`` (building the solvers incl.
        compiling the casadi C code,
        or loading it from the disk cache), ``repeats``, ``quick``.
    """
    vehicle = VehicleParams()
    names = list(NMPC_VARIANTS)
    params = {v: _inner_params(v) for v in names}
    gamma_x = params[NMPC_FAST].Gamma_x
    terminal = gamma_h(params[NMPC_FAST], vehicle)
    reference = nmpc_reference(quick)

    t0 = time.perf_counter()
    solvers = {v: Nmpc(vehicle, params[v], terminal) for v in names}  # compiles (or loads) C code
    setup_s = time.perf_counter() - t0
    runs = {v: closed_loop_nmpc(solvers[v], reference, vehicle) for v in names}
    problems = runs[NMPC_BASELINE].problems

    for v in names:  # warm-up: not timed
        replay_nmpc(problems, vehicle, params[v], terminal, NMPC_WARMUP_STEPS)
    replays: dict[str, list[InnerReplay]] = {v: [] for v in names}
    for _ in range(repeats):
        for v in names:  # interleaved, so that slow phases of the machine hit all variants
            replays[v].append(replay_nmpc(problems, vehicle, params[v], terminal))

    times = {v: np.min([r.times_s for r in replays[v]], axis=0) for v in names}
    base = _stats(times[NMPC_BASELINE])
    base_cost = runs[NMPC_BASELINE].tracking_cost(gamma_x)
    base_pred = float(np.sum(runs[NMPC_BASELINE].predicted_cost))
    base_u0 = replays[NMPC_BASELINE][0].u0
    out: dict[str, Any] = {}
    for v in names:
        st, rep, run = _stats(times[v]), replays[v][0], runs[v]
        cost, pred = run.tracking_cost(gamma_x), float(np.sum(run.predicted_cost))
        err = np.abs(run.state[1:, 3:] - run.reference[1:])
        out[v] = {
            "solver": params[v].solver,
            "max_iterations": params[v].max_iterations,
            **st,
            "max_at": int(np.argmax(times[v])),
            "speedup": base["median_s"] / st["median_s"],
            "speedup_p99": base["p99_s"] / st["p99_s"],
            "iterations_mean": float(np.mean(rep.iterations)),
            "iterations_max": int(np.max(rep.iterations)),
            "max_du0": np.max(np.abs(rep.u0 - base_u0), axis=0).tolist(),
            "iteration_limit": rep.status.count(InnerStatus.ITERATION_LIMIT.value),
            "softened": rep.status.count(InnerStatus.STATE_SOFTENED.value),
            "fallbacks": rep.status.count(InnerStatus.FALLBACK.value),
            "cost": cost,
            "cost_gap": (cost - base_cost) / base_cost,
            "predicted_cost": pred,
            "predicted_cost_gap": (pred - base_pred) / base_pred,
            "max_abs_error": np.max(err, axis=0).tolist(),
            "lateral_peak_m": float(np.max(np.abs(run.state[:, 1]))),
            "lateral_offset_m": float(run.state[-1, 1]),
            "loop_softened": run.status.count(InnerStatus.STATE_SOFTENED.value),
            "loop_fallbacks": run.status.count(InnerStatus.FALLBACK.value),
        }
    fast = out[NMPC_FAST]
    targets = {
        "solver": NMPC_FAST,
        "p99_ok": fast["p99_s"] <= NMPC_TARGET_P99_S,
        "speedup_ok": fast["speedup"] >= NMPC_TARGET_SPEEDUP,
        "cost_ok": abs(fast["cost_gap"]) <= NMPC_TARGET_COST_GAP,
    }
    targets["all_ok"] = all(targets[k] for k in ("p99_ok", "speedup_ok", "cost_ok"))
    out.update(
        baseline=NMPC_BASELINE,
        fast=NMPC_FAST,
        recorded_with=NMPC_BASELINE,
        targets=targets,
        reference={
            "description": reference.describe(),
            "steps": reference.steps,
            "tau2_s": params[NMPC_FAST].tau2,
            "h": params[NMPC_FAST].h,
            "plant_substeps": PLANT_SUBSTEPS,
        },
        setup_s=setup_s,
        repeats=repeats,
        quick=quick,
    )
    return out


def _ms(t: float) -> str:
    return f"{t * 1e3:7.3f}"


def format_nmpc_table(result: dict[str, Any]) -> str:
    """Render the dict of :func:`nmpc_benchmark` as the plain-text report.

    Parameters
    ----------
    result
        Output of :func:`nmpc_benchmark`.

    Returns
    -------
    str
        The table (replayed times, closed-loop costs) and the verdict line of the fast path.
    """
    ref, base, fast = result["reference"], result["baseline"], result["fast"]
    names = [k for k, v in result.items() if isinstance(v, dict) and "median_s" in v]
    labels = {
        v: (
            f"{v} ({result[v]['max_iterations']} it)"
            if result[v]["solver"] == "gauss-newton"
            else v
        )
        + (" *" if v == fast else "")
        for v in names
    }
    w = max(len(label) for label in labels.values()) + 1
    lines = [
        f"Problem 3 (h = {ref['h']}, tau2 = {ref['tau2_s']} s), one truck in closed loop on the "
        f"plant ({ref['plant_substeps']} RK4 sub-steps), {ref['steps']} steps: "
        f"{ref['description']}",
        "time per call = Nmpc.solve().solve_time_s on the problems of the "
        f"{result['recorded_with']} closed loop; per problem the minimum of "
        f"{result['repeats']} replays; baseline {base}; "
        f"solver setup (C code compiled or loaded) {result['setup_s']:.2f} s, not timed"
        + (" [QUICK: smoke test, noisy]" if result["quick"] else ""),
        "closed-loop cost = sum_k ||xhat(k+1) - r||^2_Gamma_x over the realised trajectory of "
        "each solver's own loop; pred = sum of InnerResult.cost; gaps relative to the baseline",
        "",
        f"{'solver':<{w}} {'median':>7} {'p99':>7} {'max':>7}  {'x med':>6} {'x p99':>6}"
        f"  {'iter':>4}  {'cost':>9} {'gap':>9}  {'pred gap':>9}  {'max|dF_x|':>9}"
        f" {'max|ddf|':>8}  {'lim':>4} {'soft':>4} {'fall':>4}",
        f"{'':<{w}} {'[ms]':>7} {'[ms]':>7} {'[ms]':>7}  {'':>6} {'':>6}  {'mean':>4}"
        f"  {'':>9} {'':>9}  {'':>9}  {'[N]':>9} {'[rad]':>8}",
    ]
    for v in names:
        r = result[v]
        lines.append(
            f"{labels[v]:<{w}} {_ms(r['median_s'])} {_ms(r['p99_s'])} {_ms(r['max_s'])}  "
            f"{r['speedup']:6.2f} {r['speedup_p99']:6.2f}  {r['iterations_mean']:4.1f}  "
            f"{r['cost']:9.4g} {r['cost_gap']:+9.2e}  {r['predicted_cost_gap']:+9.2e}  "
            f"{r['max_du0'][0]:9.2e} {r['max_du0'][1]:8.1e}  {r['iteration_limit']:4d} "
            f"{r['softened'] + r['loop_softened']:4d} {r['fallbacks'] + r['loop_fallbacks']:4d}"
        )
    b = result[base]
    lines += [
        f"(* fast path; x med / x p99: speed-up vs {base}; max|du0|: vs {base} on the replay; "
        "lim: replay steps at the iteration limit; soft/fall: counts in replay + own loop)",
        f"({base}'s own loop: largest |y| {b['lateral_peak_m']:.2f} m, final y "
        f"{b['lateral_offset_m']:.2f} m; max |xhat - r| = "
        + ", ".join(f"{e:.2g}" for e in b["max_abs_error"])
        + " [m/s, m/s, rad/s])",
    ]
    f, tg = result[fast], result["targets"]
    lines += [
        "",
        ("[quick: indicative only] " if result["quick"] else "")
        + f"verdict ({fast}, real-time iteration): p99 {_ms(f['p99_s']).strip()} ms <= "
        f"{NMPC_TARGET_P99_S * 1e3:.1f} ms {_ok(tg['p99_ok'])}; median speed-up "
        f"{f['speedup']:.1f}x >= {NMPC_TARGET_SPEEDUP:.0f}x {_ok(tg['speedup_ok'])}; "
        f"closed-loop cost gap {100 * f['cost_gap']:+.2g} % within "
        f"{100 * NMPC_TARGET_COST_GAP:.0f} % {_ok(tg['cost_ok'])}",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# ``platoon-cosim bench``: short versions of both, one JSON object.


def bench_summary(quick: bool = True) -> dict[str, Any]:
    """Both benchmarks, reduced to the figures a user needs to judge the machine.

    The outer loop is benchmarked with the default backend against ``qpsolvers:quadprog`` only,
    the inner loop with the three solver variants of :func:`nmpc_benchmark`.

    Parameters
    ----------
    quick
        The short versions (default; a few seconds each once the C code is compiled).

    Returns
    -------
    dict
        ``{"dmpc": {...}, "nmpc": {...}, "realtime": {...}, "quick": bool}``: per loop
        ``solver``, ``median_s``, ``p99_s``, ``max_s``, ``baseline`` (``solver``,
        ``median_s``, ``p99_s``) and ``speedup`` (baseline median / median); the DMPC also
        ``max_diff`` (largest ``|u0 - u0_baseline|``), the NMPC ``cost_gap`` (relative
        closed-loop cost difference to IPOPT). ``realtime``: ``tau1_s``, ``tau2_s`` and the
        p99 per solve as a share of its loop's period, ``dmpc_p99_share``,
        ``nmpc_p99_share``.
    """
    d = dmpc_benchmark(quick, backends=(DEFAULT_BACKEND,))
    n = nmpc_benchmark(quick)

    def entry(res: dict[str, Any], name: str, base: str) -> dict[str, Any]:
        r, b = res[name], res[base]
        return {
            "solver": name,
            "median_s": float(r["median_s"]),
            "p99_s": float(r["p99_s"]),
            "max_s": float(r["max_s"]),
            "baseline": {
                "solver": base,
                "median_s": float(b["median_s"]),
                "p99_s": float(b["p99_s"]),
            },
            "speedup": float(b["median_s"] / r["median_s"]),
        }

    tau1, tau2 = OuterLoopParams().tau1, InnerLoopParams().tau2
    dmpc_doc = entry(d, DEFAULT_BACKEND, DMPC_BASELINE)
    dmpc_doc["max_diff"] = float(d[DEFAULT_BACKEND]["max_diff"])
    nmpc_doc = entry(n, NMPC_FAST, NMPC_BASELINE)
    nmpc_doc["cost_gap"] = float(n[NMPC_FAST]["cost_gap"])
    return {
        "dmpc": dmpc_doc,
        "nmpc": nmpc_doc,
        "realtime": {
            "tau1_s": tau1,
            "tau2_s": tau2,
            "dmpc_p99_share": dmpc_doc["p99_s"] / tau1,
            "nmpc_p99_share": nmpc_doc["p99_s"] / tau2,
        },
        "quick": quick,
    }


def format_summary(doc: dict[str, Any]) -> str:
    """Render :func:`bench_summary` as a few readable lines.

    Parameters
    ----------
    doc
        Output of :func:`bench_summary`.

    Returns
    -------
    str
        One line per loop, then the real-time verdict.
    """
    d, n, rt = doc["dmpc"], doc["nmpc"], doc["realtime"]

    def line(title: str, r: dict[str, Any], extra: str) -> str:
        b = r["baseline"]
        return (
            f"{title}: {r['solver']} median {1e3 * r['median_s']:.3f} ms, p99 "
            f"{1e3 * r['p99_s']:.3f} ms, max {1e3 * r['max_s']:.3f} ms; {b['solver']} median "
            f"{1e3 * b['median_s']:.3f} ms: {r['speedup']:.1f}x faster; {extra}"
        )

    share = rt["dmpc_p99_share"] + rt["nmpc_p99_share"]
    verdict = (
        "real-time on this machine" if share < 1.0 else "NOT real-time on this machine"
    ) + f" (one truck per core: {100 * share:.1f} % of a core at p99)"
    kind = "short runs; --full for the full benchmarks" if doc["quick"] else "full runs"
    return "\n".join(
        [
            f"platoon-cosim bench: time per solve in closed loop ({kind})",
            line("  outer loop (DMPC, Problem 4)", d, f"max|du0| {d['max_diff']:.1e}"),
            line(
                "  inner loop (NMPC, Problem 3)",
                n,
                f"closed-loop cost {100 * n['cost_gap']:+.2g} % vs {n['baseline']['solver']}",
            ),
            f"  p99 / period: DMPC {100 * rt['dmpc_p99_share']:.2f} % of tau1 = "
            f"{rt['tau1_s']} s, NMPC {100 * rt['nmpc_p99_share']:.2f} % of tau2 = "
            f"{rt['tau2_s']} s: {verdict}",
        ]
    )


def script_main(
    doc: str | None,
    benchmark: Callable[..., dict[str, Any]],
    render: Callable[[dict[str, Any]], str],
    argv: Sequence[str] | None = None,
) -> None:
    """The command line of ``benchmarks/bench_dmpc.py`` and ``benchmarks/bench_nmpc.py``.

    Prints ``render(result)``, or one JSON object with ``--json``; ``--quick`` runs fewer steps,
    ``--repeats`` sets the timed replays per solver (the minimum is kept).

    Parameters
    ----------
    doc
        The script's docstring (its first line describes it in ``--help``).
    benchmark
        :func:`dmpc_benchmark` or :func:`nmpc_benchmark`.
    render
        The matching table formatter.
    argv
        Arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=doc.splitlines()[0] if doc else None)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer steps (smoke test)")
    parser.add_argument(
        "--repeats", type=int, default=REPEATS, help="timed replays per solver (min kept)"
    )
    args = parser.parse_args(argv)
    result = benchmark(args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=2) if args.json else render(result))
