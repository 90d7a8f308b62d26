"""Closed-loop benchmark of the outer loop's Problem 4 across QP backends (DESIGN.md §7).

The source of the README's solver figures; it is never a timing assertion in the tests.

Method
------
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

Run ``python benchmarks/bench_dmpc.py`` for the table, ``--json`` for one JSON object,
``--quick`` for a smoke test with fewer steps.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers.dmpc import Dmpc, OuterStatus, closed_loop_lpv
from controllers.kinematics import OuterLoopParams
from controllers.qp import DEFAULT_BACKEND, INF, backend_names
from controllers.terminal import TerminalIngredients, terminal_ingredients

FloatArray = NDArray[np.float64]

#: The reference every backend is compared with: ``qpsolvers.solve_qp(..., solver="quadprog")``.
BASELINE = "qpsolvers:quadprog"
#: Backends benchmarked by default (the baseline last).
BACKENDS = ("daqp", "daqp-warm", "proxsuite", BASELINE)
#: LPV scheduling interval (18): v_x^min, v_x^max [m/s] (Table III).
V_RANGE = (10.0, 35.0)
#: Targets (DESIGN.md §7): p99 per solve [s], median speed-up over the baseline [-], and the
#: largest admissible difference to the baseline's u(0|k) [m/s, m/s, rad/s].
TARGET_P99_S = 0.3e-3
TARGET_SPEEDUP = 2.0
TARGET_DIFF = 1e-6
#: Timed replays per backend; the minimum per problem is kept.
REPEATS = 3


@dataclass(frozen=True)
class Scenario:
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


def scenarios(quick: bool = False) -> list[Scenario]:
    """The benchmark's scenarios: Cases 1 and 2 of Section V.A and two disturbed runs.

    Parameters
    ----------
    quick
        Fewer steps (a smoke test): 20 instead of 120 for the Cases, 30 instead of 200 for the
        disturbed runs.

    Returns
    -------
    list of Scenario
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
        Scenario("case1", x0=x0_1, u_prev=u_prev_1, steps=n_case),
        Scenario("case2", x0=(35.0, -0.7, -0.02), u_prev=(-10.0, -0.8, -0.02), steps=n_case),
        *(
            Scenario(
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


def record(
    scenario: Scenario,
    params: OuterLoopParams,
    terminal: TerminalIngredients,
    backend: str = BASELINE,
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


def replay(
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
    dmpc = Dmpc(params, terminal, backend=BASELINE)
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


def run(
    quick: bool = False,
    *,
    backends: Sequence[str] = BACKENDS,
    repeats: int = REPEATS,
) -> dict[str, Any]:
    """Run the benchmark and return its figures as a JSON-serialisable dict.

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
    """
    names = list(dict.fromkeys([*backends, BASELINE]))
    available = backend_names()
    missing = [b for b in names if b not in available]
    if missing:
        raise ValueError(f"backends not available here: {missing}; available: {available}")
    params = OuterLoopParams()
    terminal = terminal_ingredients(params, V_RANGE)
    seqs = [record(sc, params, terminal) for sc in scenarios(quick)]

    for b in names:  # warm-up: imports, first calls, caches; not timed
        replay(seqs[0], params, terminal, b)

    replays: dict[str, list[list[Replay]]] = {b: [] for b in names}
    for _ in range(repeats):
        for b in names:  # interleaved, so that slow phases of the machine hit all backends
            replays[b].append([replay(s, params, terminal, b) for s in seqs])

    def best_times(reps: list[list[Replay]]) -> FloatArray:
        per_seq = [np.min([r[j].times_s for r in reps], axis=0) for j in range(len(seqs))]
        return np.concatenate(per_seq)

    times = {b: best_times(replays[b]) for b in names}
    labels = [f"{s.scenario}[{k}]" for s in seqs for k in range(len(s))]
    u_all = {b: np.concatenate([r.u for r in replays[b][0]]) for b in names}
    status_all = {b: [s for r in replays[b][0] for s in r.status] for b in names}
    base_stats = _stats(times[BASELINE])
    out: dict[str, Any] = {}
    for b in names:
        st = _stats(times[b])
        diff = np.abs(u_all[b] - u_all[BASELINE])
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

    timed = [b for b in names if b != BASELINE]
    fastest = min(timed, key=lambda b: out[b]["median_s"]) if timed else BASELINE
    fastest_p99 = min(timed, key=lambda b: out[b]["p99_s"]) if timed else BASELINE
    targets: dict[str, Any] = {"backend": default}
    if default in out:
        d = out[default]
        targets.update(
            p99_ok=d["p99_s"] <= TARGET_P99_S,
            speedup_ok=d["speedup"] >= TARGET_SPEEDUP,
            diff_ok=d["max_diff"] <= TARGET_DIFF,
            default_is_fastest=default == fastest,
        )
        targets["all_ok"] = all(
            targets[k] for k in ("p99_ok", "speedup_ok", "diff_ok", "default_is_fastest")
        )
    out.update(
        baseline=BASELINE,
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
            for s, r in zip(seqs, replays[BASELINE][0], strict=True)
        },
        repeats=repeats,
        quick=quick,
    )
    return out


def _us(t: float) -> str:
    return f"{t * 1e6:8.1f}"


def format_table(result: dict[str, Any]) -> str:
    """Render the dict of :func:`run` as the plain-text report.

    Parameters
    ----------
    result
        Output of :func:`run`.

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

        def ok(flag: bool) -> str:
            return "ok" if flag else "MISSED"

        lines += [
            "",
            ("[quick: indicative only] " if result["quick"] else "")
            + f"verdict ({default}): p99 {_us(d['p99_s']).strip()} us <= "
            f"{TARGET_P99_S * 1e6:.0f} us {ok(tg['p99_ok'])}; median speed-up "
            f"{d['speedup']:.2f}x >= {TARGET_SPEEDUP:.0f}x {ok(tg['speedup_ok'])}; max|du0| "
            f"{d['max_diff']:.1e} <= {TARGET_DIFF:.0e} {ok(tg['diff_ok'])}; fastest (median) "
            f"{result['fastest']}, (p99) {result['fastest_p99']}: "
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


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point: print the table, or one JSON object with ``--json``.

    Parameters
    ----------
    argv
        Arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer steps (smoke test)")
    parser.add_argument(
        "--repeats", type=int, default=REPEATS, help="timed replays per backend (min kept)"
    )
    args = parser.parse_args(argv)
    result = run(args.quick, repeats=args.repeats)
    print(json.dumps(result, indent=2) if args.json else format_table(result))


if __name__ == "__main__":
    main()
