"""Section V.A of the paper: the outer loop alone, on the LPV model, against Controllers A and B.

Two followers' initial states are given (Case 1 and Case 2); the leader drives at 15 m/s; each
run lasts 60 s (120 outer steps). The proposed DMPC, Controller A (``pid``) and Controller B
(``dmpc-no-increment``) are run from the same start. The result is a table with one row per
controller per outer step, a summary of the paper's claims as measured, and a figure in the
style of Figs. 7/8.

Case 2 is infeasible as printed (DESIGN.md §6): it starts at e_x = 35 m with e_x^max = 20.1 m,
and the increment bounds cannot bring e_x inside in one step. The DMPC softens the state
constraints with exact-penalty slacks for those steps (inputs and increments stay hard) and the
summary counts them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from controllers.baselines import PidController, controller_b, proposed_dmpc
from controllers.dmpc import LpvRun, OuterController, OuterStatus, closed_loop_lpv
from controllers.kinematics import OuterLoopParams
from controllers.qp import DEFAULT_BACKEND
from platoon_cosim.config import ControllerConfig
from platoon_cosim.outputs import atomic_write_text, staged_output_dir


@dataclass(frozen=True)
class OuterLoopCase:
    """Initial conditions of one case of Section V.A."""

    number: int
    x0: tuple[float, float, float]  # x_1(0) = [e_x, e_y, e_psi] [m, m, rad]
    u_prev: tuple[float, float, float]  # u_1(0) of the paper, the input before the start
    v_leader: float = 15.0  # leader speed [m/s]
    duration: float = 60.0  # [s]


#: The paper's two cases (Section V.A): x_1(0) and u_1(0) as printed there.
CASES = {
    1: OuterLoopCase(1, (5.0, 0.8, -0.2), (3.0, -0.2, 0.01)),
    2: OuterLoopCase(2, (35.0, -0.7, -0.02), (-10.0, -0.8, -0.02)),
}

#: Column order of ``trajectories.csv``.
COLUMNS = ["controller", "t", "e_x", "e_y", "e_psi", "u1", "u2", "u3", "v_x"]

_TOL = 1e-6  # tolerance on constraint checks (solver accuracy)


def controllers_for(
    config: ControllerConfig, backend: str = DEFAULT_BACKEND
) -> list[OuterController]:
    """The three controllers compared in Section V.A, in the paper's order (A, B, proposed)."""
    p, v_range = config.outer_loop, config.v_range
    return [
        PidController(p),
        controller_b(p, v_range, backend=backend),
        proposed_dmpc(p, v_range, backend=backend),
    ]


def run_case(
    case: OuterLoopCase, config: ControllerConfig, backend: str = DEFAULT_BACKEND
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Run the three controllers on one case.

    Returns
    -------
    tuple
        The trajectories (columns :data:`COLUMNS`) and a summary per controller.
    """
    p = config.outer_loop
    steps = round(case.duration / p.tau1)
    frames, summary = [], {}
    for controller in controllers_for(config, backend):
        run = closed_loop_lpv(controller, case.x0, case.u_prev, case.v_leader, steps, p.tau1)
        frame = pd.DataFrame(
            {
                "controller": controller.name,
                "t": run.t,
                "e_x": run.x[:, 0],
                "e_y": run.x[:, 1],
                "e_psi": run.x[:, 2],
                "u1": run.u[:, 0],
                "u2": run.u[:, 1],
                "u3": run.u[:, 2],
                "v_x": run.v_x,
            }
        )
        frames.append(frame)
        summary[controller.name] = summarise(run, case, p)
    return pd.concat(frames, ignore_index=True)[COLUMNS], summary


def summarise(run: LpvRun, case: OuterLoopCase, p: OuterLoopParams) -> dict[str, Any]:
    """The figures behind the paper's claims for one controller's run."""
    x_min, x_max = p.state_bounds(0)
    u_min, u_max = p.input_bounds()
    excess = p.increment_excess(np.vstack([case.u_prev, run.u]))  # includes u(0) - u(-1)
    inc_excess = excess.max(axis=0)
    in_excess = np.maximum(run.u - u_max, u_min - run.u).max(axis=0)
    # State bounds apply to x(k+1), k >= 0 (29d): x(0) is given.
    st_excess = np.maximum(run.x[1:] - x_max, x_min - run.x[1:]).max(axis=0)
    within = (np.abs(run.x[:, 0]) <= p.e_x_s) & (np.abs(run.x[:, 1]) <= p.e_y_s)
    settle = next((float(run.t[i]) for i in range(len(within)) if within[i:].all()), None)
    return {
        "final_state": run.x[-1].tolist(),
        "final_abs_max": float(np.abs(run.x[-1]).max()),
        "settling_time_s": settle,  # first time after which x stays in C_i (20)
        "increment_excess": inc_excess.tolist(),  # max over time of the excess, per component
        "increment_violations": int(np.sum(np.any(excess > _TOL, axis=1))),
        "input_violations": int(
            np.sum(np.any((run.u > u_max + _TOL) | (run.u < u_min - _TOL), axis=1))
        ),
        "input_excess": in_excess.tolist(),
        "state_excess": st_excess.tolist(),
        "state_violations": int(
            np.sum(np.any((run.x[1:] > x_max + _TOL) | (run.x[1:] < x_min - _TOL), axis=1))
        ),
        "softened_steps": int(sum(s is OuterStatus.SOFTENED for s in run.status)),
        "fallback_steps": int(sum(s is OuterStatus.FALLBACK for s in run.status)),
        "solve_time_median_s": float(np.median(run.solve_time_s)),
        "solve_time_max_s": float(np.max(run.solve_time_s)),
    }


def reproduce_outer_loop(
    case_number: int,
    out: Path,
    config: ControllerConfig | None = None,
    *,
    backend: str = DEFAULT_BACKEND,
    force: bool = False,
) -> dict[str, Any]:
    """Run one case and write ``trajectories.csv``, ``summary.json`` and ``figure.png`` to ``out``.

    The folder appears complete or not at all (see :mod:`platoon_cosim.outputs`).
    """
    from platoon_cosim import plots

    config = config or ControllerConfig()
    case = CASES[case_number]
    with staged_output_dir(out, force=force) as tmp:
        df, summary = run_case(case, config, backend)
        df.to_csv(tmp / "trajectories.csv", index=False)
        plots.outer_loop_figure(df, case, config, tmp / "figure.png")
        document = {
            "case": case.number,
            "x0": list(case.x0),
            "u_prev": list(case.u_prev),
            "v_leader": case.v_leader,
            "duration_s": case.duration,
            "backend": backend,
            "controllers": summary,
        }
        atomic_write_text(tmp / "summary.json", json.dumps(document, indent=2) + "\n")
    return document
