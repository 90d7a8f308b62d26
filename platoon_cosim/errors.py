"""Errors of the co-simulation, on top of the family rooted in ``controllers.errors``."""

from __future__ import annotations

from pathlib import Path

from controllers.errors import ParameterError, PlatoonError, SolverError

__all__ = [
    "ParameterError", "PlatoonError", "ScenarioError", "SimulationError", "SolverError",
    "UsageError",
]  # fmt: skip


class ScenarioError(PlatoonError, ValueError):
    """A user-supplied file (scenario, ``platoon.toml``, parameters) is wrong.

    Parameters
    ----------
    path
        The offending file.
    key
        Dotted key inside the file (``"outer_loop.Q"``), or ``""`` for the file as a whole.
    message
        What was expected.
    """

    def __init__(self, path: Path | str, key: str, message: str) -> None:
        self.path = Path(path)
        self.key = key
        self.message = message
        where = f"{self.path}: {key}: " if key else f"{self.path}: "
        super().__init__(where + message)


class UsageError(PlatoonError, ValueError):
    """A command line asks for something that cannot be done (a folder that exists, a name)."""


class SimulationError(PlatoonError, RuntimeError):
    """The simulation could not go on (SUMO failed, an output could not be written)."""
