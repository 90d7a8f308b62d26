"""``platoon-cosim run``: one scenario end to end, outputs complete or absent."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from platoon_cosim.errors import ScenarioError
from platoon_cosim.loop import run_baseline_loop, run_loop
from platoon_cosim.outputs import staged_output_dir
from platoon_cosim.scenario import Scenario
from platoon_cosim.sumo_adapter import FCD_CHOICES, check_action_step_length


def check_sumo_options(
    scenario: Scenario, fcd: str | None, action_step_length: float | None
) -> None:
    """Refuse a bad ``fcd`` or ``action_step_length`` before anything runs or is written.

    Raises
    ------
    ScenarioError
        Naming the scenario's ``.sumocfg`` (its step length) and what was expected.
    """
    if fcd is not None and fcd not in FCD_CHOICES:
        raise ScenarioError(scenario.sumocfg, "fcd", f"expected one of {', '.join(FCD_CHOICES)}, "
                            f"got {fcd!r}")  # fmt: skip
    if action_step_length is not None:
        why = check_action_step_length(action_step_length, scenario.step_length)
        if why is not None:
            raise ScenarioError(scenario.sumocfg, "action-step-length", why)


def run_scenario(
    scenario: Scenario,
    out: Path,
    *,
    end: float | None = None,
    seed: int | None = None,
    gui: bool = False,
    csv: bool = False,
    force: bool = False,
    progress: bool = False,
    study_outputs: bool = False,
    figures: bool = True,
    fcd: Literal["platoon", "all", "none"] | None = None,
    action_step_length: float | None = None,
) -> dict[str, Any]:
    """Co-simulate ``scenario`` and write its outputs into ``out`` (DESIGN.md §5).

    ``timeseries.parquet`` (and ``.csv`` with ``csv``), ``events.csv``, ``summary.json``, SUMO's
    ``fcd.parquet`` (``fcd``: the platoon's vehicles by default, ``"all"`` every vehicle,
    ``"none"`` none; :func:`platoon_cosim.outputs.read_fcd` reads it), ``tripinfo.xml`` and
    ``summary.xml``, and the figures ``run.png`` and ``timing.png`` (with ``study_outputs``,
    SUMO's outputs for a study too, :data:`platoon_cosim.sumo_adapter.STUDY_OUTPUTS`, and the
    fcd of every vehicle). ``action_step_length`` [s] is the background drivers' action-step
    length (:func:`platoon_cosim.loop.run_loop`). Everything is written into a temporary
    folder that replaces ``out`` at the end; an error or an interrupt leaves ``out`` as it was.

    Returns
    -------
    dict
        The summary.
    """
    from platoon_cosim import plots

    check_sumo_options(scenario, fcd, action_step_length)
    stop = end if end is not None else scenario.end
    with staged_output_dir(out, force=force) as tmp:
        bar = None
        callback = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=stop, unit="s", desc=scenario.name, leave=False)

            def callback(t: float) -> None:
                bar.n = min(t, bar.total or t)
                bar.refresh()

        try:
            rec = run_loop(scenario, tmp, end=end, seed=seed, gui=gui, progress=callback,
                           study_outputs=study_outputs, fcd=fcd,
                           action_step_length=action_step_length)  # fmt: skip
        finally:
            if bar is not None:
                bar.close()
        summary = rec.write(tmp, csv=csv)
        if figures:  # a study's runs go without (its report has its own)
            plots.run_figures(rec.timeseries(), tmp, f"{scenario.name} (seed {rec.seed})",
                              rec.positions_frame())  # fmt: skip
    return summary


def run_baseline(
    scenario: Scenario,
    out: Path,
    *,
    end: float | None = None,
    seed: int | None = None,
    study_outputs: bool = False,
    fcd: Literal["platoon", "all", "none"] | None = None,
    action_step_length: float | None = None,
) -> dict[str, Any]:
    """The scenario with SUMO's drivers for the trucks too (a study's baseline), into ``out``.

    Writes ``summary.json`` (the background traffic's figures), ``events.csv`` (empty) and
    SUMO's outputs, complete or not at all; ``study_outputs``, ``fcd`` and
    ``action_step_length`` as in :func:`run_scenario`.

    Returns
    -------
    dict
        The summary.
    """
    check_sumo_options(scenario, fcd, action_step_length)
    with staged_output_dir(out, force=False) as tmp:
        rec = run_baseline_loop(scenario, tmp, end=end, seed=seed, study_outputs=study_outputs,
                                fcd=fcd, action_step_length=action_step_length)  # fmt: skip
        summary = rec.write(tmp)
    return summary
