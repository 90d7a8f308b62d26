"""What one NMPC solve of the default truck is made of: its compiled parts, timed one by one.

For the scenarios' truck (``ControllerConfig.truck()``: up to 3 Gauss-Newton iterations, inside
its envelope) on a sequence of problems like a closed loop's (the speed and yaw-rate references
wandering, the envelope's limits against the previous command, now and then a state bound that
cannot hold), this prints:

* the linearisation ``nmpc_lin`` and the evaluation ``nmpc_evaluate``: casadi's instruction
  count and the time per C call, with and without casadi's common-subexpression elimination
  (``cse``, what :func:`controllers.codegen.compile_library` applies), and whether both give
  bit-equal outputs;
* per solve of the Python iterations: how many linearisations, DAQP solves and evaluations it
  makes, and the time of each DAQP solve;
* the solve as one C call (``controllers.gauss_newton``) against the Python iterations, the
  same problems, and the largest difference of their results (relative).

Usage: ``python benchmarks/bench_nmpc_parts.py [--steps N]``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from controllers import codegen
from controllers.envelope import InnerLimits
from controllers.nmpc import Nmpc
from controllers.terminal import gamma_h
from platoon_cosim.config import ControllerConfig


def problems(n: int, h: int, seed: int = 3) -> list[tuple[Any, Any, InnerLimits | None]]:
    """``(xhat0, zeta, limits)`` of ``n`` steps; each start is near the last prediction."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        zeta = np.tile([20.0 + 3.0 * np.sin(k / 20.0), 0.0, 0.05 * np.sin(k / 7.0)], (h + 1, 1))
        x0 = np.array([20.0 + 3.0 * np.sin(k / 20.0), 0.0, 0.05 * np.sin(k / 7.0)])
        x0 += rng.normal(0.0, [0.05, 0.005, 0.001])
        u_prev = (rng.uniform(-5e4, 5e4), rng.uniform(-0.01, 0.01)) if k % 3 else None
        limits = InnerLimits(-8e4, 4e4, 2.5e4, 0.3, u_prev) if k % 2 else None
        out.append((x0, zeta, limits))
    return out


def per_call(fun: Any, args: tuple[Any, ...], repeats: int = 20000) -> float:
    """Least time [s] of one call, over blocks of calls."""
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats // 5):
            fun(*args)
        best = min(best, (time.perf_counter() - t0) / (repeats // 5))
    return float(best)


def main() -> None:
    """Print the parts of a solve."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400, help="problems in the sequence")
    args = parser.parse_args()
    if codegen.c_compiler() is None:
        raise SystemExit("no C compiler: the NMPC runs interpreted, there are no C parts")
    config = ControllerConfig.truck()
    p, vehicle = config.inner_loop, config.vehicle
    fast, slow = (Nmpc(vehicle, p, gamma_h(p, vehicle)) for _ in range(2))
    slow._kernel = None  # the Python iterations
    h = p.h
    x0, U, Z = np.array([20.0, 0.01, 0.001]), np.full(2 * h, 0.1), np.tile([20.2, 0.0, 0.0], h + 1)

    print("compiled casadi functions, per C call (with / without cse)")
    lin, evaluate = fast._casadi_functions()
    inputs = {"nmpc_lin": (x0, U, Z, fast._bounds_lo, fast._bounds_hi),
              "nmpc_evaluate": (x0, U, Z, fast._xs_lo, fast._xs_hi)}  # fmt: skip
    for fun in (lin, evaluate):
        with_cse = codegen._with_cse(fun)
        cells = []
        outputs = []
        for f in (with_cse, fun):
            library = codegen.compile_library([f], f"bench_{f.name()}", cse=f is with_cse)
            compiled = codegen.CompiledFunction(f, library)
            raw = (compiled._arg, compiled._res, compiled._iw, compiled._w_p, 0)
            compiled(*inputs[fun.name()])
            outputs.append([o.copy() for o in compiled(*inputs[fun.name()])])
            cells.append(
                f"{f.n_instructions():6d} instructions {1e6 * per_call(compiled._f, raw):6.2f} us"
            )
        same = all(np.array_equal(a, b) for a, b in zip(*outputs, strict=True))
        verdict = "bit-equal" if same else "DIFFER"
        print(f"  {fun.name():14s} {cells[0]}  /  {cells[1]}  outputs {verdict}")

    counts = {"lin": 0, "daqp": 0, "eval": 0}
    daqp_time = [0.0]
    import daqp

    real_lin, real_eval, real_daqp = slow._lin, slow._eval, daqp.solve

    def counted(name: str, f: Any) -> Any:
        def call(*a: Any, **kw: Any) -> Any:
            counts[name] += 1
            return f(*a, **kw)

        return call

    def timed_daqp(*a: Any, **kw: Any) -> Any:
        counts["daqp"] += 1
        t0 = time.perf_counter()
        try:
            return real_daqp(*a, **kw)
        finally:
            daqp_time[0] += time.perf_counter() - t0

    seq = problems(args.steps, h)
    slow._lin, slow._eval = counted("lin", real_lin), counted("eval", real_eval)
    daqp.solve = timed_daqp
    try:
        for x, zeta, limits in seq:
            slow.solve(x, zeta, limits)
    finally:
        slow._lin, slow._eval, daqp.solve = real_lin, real_eval, real_daqp
    n = len(seq)
    print(f"\nper solve of the Python iterations ({n} problems): "
          f"{counts['lin'] / n:.2f} linearisations, {counts['daqp'] / n:.2f} DAQP solves "
          f"({1e6 * daqp_time[0] / counts['daqp']:.1f} us each, Python wrapper included), "
          f"{counts['eval'] / n:.2f} evaluations (line search and result)")  # fmt: skip

    worst = 0.0  # largest difference of the first input between the two paths, relative
    times: dict[str, float] = {}
    for name, nmpc in (("one C call", fast), ("Python iterations", slow)):
        nmpc.reset()
        results, best = [], np.inf
        for _ in range(3):
            nmpc.reset()
            t0 = time.perf_counter()
            results = [nmpc.solve(x, zeta, limits) for x, zeta, limits in seq]
            best = min(best, (time.perf_counter() - t0) / n)
        times[name] = best
        if name == "one C call":
            first = results
        else:
            worst = max(
                float(np.max(np.abs(a.u - b.u) / np.maximum(np.abs(b.u), 1e-12)))
                for a, b in zip(first, results, strict=True)
            )
    print(f"\nNmpc.solve, mean over the problems: one C call {1e6 * times['one C call']:.1f} us, "
          f"Python iterations {1e6 * times['Python iterations']:.1f} us "
          f"({times['Python iterations'] / times['one C call']:.2f}x); results differ by "
          f"{worst:.1e} relative at most")  # fmt: skip


if __name__ == "__main__":
    main()
