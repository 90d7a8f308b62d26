"""The one exception family of the project (STYLE.md #8).

``platoon_cosim`` re-exports these and adds the scenario and simulation errors; they live here
because ``controllers`` may not import ``platoon_cosim``.
"""

from __future__ import annotations


class PlatoonError(Exception):
    """Root of every error this project raises on purpose."""


class ParameterError(PlatoonError, ValueError):
    """A parameter is out of range, not finite, or inconsistent with another one.

    Parameters
    ----------
    field
        Dotted name of the offending field, e.g. ``"vehicle.m"``.
    message
        What was expected, in words a user can act on.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")

    def prefixed(self, prefix: str) -> ParameterError:
        """Return the same error with ``prefix.`` in front of the field name."""
        return ParameterError(f"{prefix}.{self.field}" if prefix else self.field, self.message)


class SolverError(PlatoonError, RuntimeError):
    """An optimisation backend failed in a way the caller cannot recover from."""
