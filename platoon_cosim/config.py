"""Loading parameter dataclasses from TOML tables, strictly (STYLE.md #4).

Every key must be a field of the dataclass (unknown keys are errors, never ignored), every value
is checked by the dataclass' own ``__post_init__``, and each error names the file and the
dotted key. A parameters file has the tables ``[vehicle]`` (``controllers.vehicle.VehicleParams``),
``[outer_loop]`` (``controllers.kinematics.OuterLoopParams``) and ``[inner_loop]``
(``controllers.nmpc.InnerLoopParams``), each optional; the keys are the field names, with the
paper's defaults (see README, "Parameters").
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from controllers.errors import ParameterError
from controllers.kinematics import OuterLoopParams
from controllers.nmpc import InnerLoopParams
from controllers.vehicle import VehicleParams
from platoon_cosim.errors import ScenarioError

T = TypeVar("T")

#: The parameter tables of a parameters file (and of ``platoon.toml``).
TABLES = ("vehicle", "outer_loop", "inner_loop")


@dataclass(frozen=True)
class ControllerConfig:
    """Parameters of the controllers of one truck type."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    outer_loop: OuterLoopParams = field(default_factory=OuterLoopParams)
    inner_loop: InnerLoopParams = field(default_factory=InnerLoopParams)

    @property
    def v_range(self) -> tuple[float, float]:
        """LPV scheduling interval (18): the speed bounds of (8) [m/s]."""
        return (self.vehicle.v_x_min, self.vehicle.v_x_max)


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file; a missing file or a syntax error is a :class:`ScenarioError`."""
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as e:
        raise ScenarioError(path, "", "file not found") from e
    except OSError as e:
        raise ScenarioError(path, "", f"cannot be read ({e.strerror})") from e
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(path, "", f"is not valid TOML: {e}") from e


def _convert(value: Any) -> Any:
    """Turn TOML arrays into the tuples that the frozen dataclasses hold."""
    return tuple(value) if isinstance(value, list) else value


def from_table(cls: type[T], table: Any, path: Path, section: str) -> T:
    """Build the frozen dataclass ``cls`` from the TOML table ``[section]`` of ``path``.

    Raises
    ------
    ScenarioError
        For a non-table, an unknown key, or a value the dataclass refuses; the message names
        ``path`` and ``section.key``.
    """
    if not isinstance(table, Mapping):
        raise ScenarioError(path, section, f"expected a table [{section}], got {table!r}")
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise ScenarioError(
            path,
            f"{section}.{unknown[0]}",
            f"unknown key; expected one of: {', '.join(names)}",
        )
    kwargs = {k: _convert(v) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ParameterError as e:
        raise ScenarioError(path, f"{section}.{e.field}", e.message) from e
    except TypeError as e:  # e.g. a table where a number was expected
        raise ScenarioError(path, section, f"invalid value: {e}") from e


def load_controller_config(
    path: Path | None, data: Mapping[str, Any] | None = None
) -> ControllerConfig:
    """Load ``[vehicle]``, ``[outer_loop]``, ``[inner_loop]`` from a file (defaults if ``None``).

    Parameters
    ----------
    path
        The TOML file, or ``None`` for the paper's defaults.
    data
        Already parsed contents of ``path`` (the scenario loader passes its own), in which case
        only the known tables are read and the other top-level keys are left to the caller.
    """
    if path is None:
        return ControllerConfig()
    if data is None:
        data = read_toml(path)
        unknown = sorted(set(data) - set(TABLES))
        if unknown:
            raise ScenarioError(
                path, unknown[0], f"unknown table; expected some of {', '.join(TABLES)}"
            )
    vehicle = from_table(VehicleParams, data.get("vehicle", {}), path, "vehicle")
    outer = from_table(OuterLoopParams, data.get("outer_loop", {}), path, "outer_loop")
    inner = from_table(InnerLoopParams, data.get("inner_loop", {}), path, "inner_loop")
    return ControllerConfig(vehicle=vehicle, outer_loop=outer, inner_loop=inner)
