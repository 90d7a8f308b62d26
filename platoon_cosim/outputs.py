"""Output folders that are complete or absent, never half-written; reading SUMO's fcd.

Everything a command writes goes into a hidden temporary folder beside the target; only when
all of it is written is that folder renamed into place (an atomic rename on one file system).
An error or an interrupt removes the temporary folder and leaves the target untouched.

:func:`read_fcd` reads a run's fcd output, ``fcd.parquet`` (written since the fcd became
parquet) or ``fcd.xml`` (older run folders), into one table with plain column names.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from platoon_cosim.errors import ScenarioError, SimulationError

#: Columns of :func:`read_fcd`, in this order, and their units.
FCD_COLUMNS = ("t", "id", "x", "y", "angle", "speed", "lane", "pos", "type")
FCD_UNITS = {"t": "s", "x": "m", "y": "m", "angle": "deg, 0 = north, clockwise", "speed": "m/s",
             "pos": "m"}  # fmt: skip
_FLOAT_COLUMNS = ("t", "x", "y", "angle", "speed", "pos")
#: The platoons' colours, by the number in their names (``P3``: the fourth, cycling): in
#: ``--gui`` (:meth:`platoon_cosim.world.World.set_colour`) and in ``time-space.png`` alike
#: (matplotlib's ``tab10``, without its grey, kept for the traffic).
PLATOON_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                   "#bcbd22", "#17becf")  # fmt: skip


def platoon_colour(name: str) -> str:
    """The colour of platoon ``name`` (``P<n>``; another name: the first colour), as ``#rrggbb``."""
    digits = name[1:] if name[:1] == "P" else ""
    n = int(digits) if digits.isdigit() else 0
    return PLATOON_COLOURS[n % len(PLATOON_COLOURS)]


def platoon_rgba(name: str) -> tuple[int, int, int, int]:
    """:func:`platoon_colour` as SUMO's ``(r, g, b, a)``, 0-255 each."""
    c = platoon_colour(name)
    return int(c[1:3], 16), int(c[3:5], 16), int(c[5:7], 16), 255


def check_output_dir(out: Path, *, force: bool) -> None:
    """Refuse an existing output folder unless ``force`` (before any work is done)."""
    if out.exists() and not force:
        raise ScenarioError(out, "", "output folder exists; choose another --out or pass --force")
    if out.exists() and not out.is_dir():
        raise ScenarioError(out, "", "exists and is not a folder")


def _umask() -> int:
    """The process's umask (Python can only read it by setting it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def staged_output_dir(out: Path, *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``out`` when the block completes.

    Parameters
    ----------
    out
        The final output folder.
    force
        Replace an existing ``out``; otherwise an existing ``out`` is an error.

    Raises
    ------
    ScenarioError
        If ``out`` exists and ``force`` is false.
    SimulationError
        If the parent folder cannot be written.
    """
    out = Path(out)
    check_output_dir(out, force=force)
    parent = out.resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=parent))
        os.chmod(tmp, 0o777 & ~_umask())  # a folder as mkdir makes it (mkdtemp's is private)
    except OSError as e:
        raise SimulationError(f"cannot create the output folder {out}: {e.strerror}") from e
    try:
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            os.replace(out, old / "previous")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # a file as open() makes it (mkstemp's is private)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_fcd(folder: Path, columns: Sequence[str] = FCD_COLUMNS) -> Any:
    """SUMO's fcd output of a run, one row per vehicle and step.

    Reads ``folder/fcd.parquet`` (what :class:`~platoon_cosim.sumo_adapter.SumoAdapter`
    writes), else ``folder/fcd.xml`` (run folders written before the fcd was parquet).

    Parameters
    ----------
    folder
        The run's output folder.
    columns
        The columns to return (a subset of :data:`FCD_COLUMNS`; fewer read faster).

    Returns
    -------
    pandas.DataFrame
        ``t`` (SUMO's time of the state [s]), ``id``, ``x, y`` (front bumper [m]), ``angle``
        [deg, 0 = north, clockwise], ``speed`` [m/s], ``lane`` (SUMO lane id; "" off the
        road), ``pos`` (along the lane [m]), ``type`` (vType); floats as float64, sorted by
        ``t`` then as SUMO wrote them. The parquet holds x, y at full precision, angle, speed
        and pos as float32 (about 1e-4 m at 2 km); the XML as SUMO's ``--precision`` wrote them
        (2 decimals by default).

    Raises
    ------
    SimulationError
        If there is no fcd output in ``folder``, or it is not complete.
    """
    import pandas as pd

    folder = Path(folder)
    unknown = [c for c in columns if c not in FCD_COLUMNS]
    if unknown:
        raise ValueError(f"read_fcd: unknown columns {unknown}; expected some of {FCD_COLUMNS}")
    parquet, xml = folder / "fcd.parquet", folder / "fcd.xml"
    if parquet.is_file():
        want = {c: ("timestep_time" if c == "t" else f"vehicle_{c}") for c in columns}
        try:
            table = pd.read_parquet(parquet, columns=list(want.values()))
        except Exception as e:  # pyarrow's errors: a truncated or foreign file
            raise SimulationError(f"{parquet}: not a complete SUMO fcd output ({e})") from e
        df = table.rename(columns={v: k for k, v in want.items()})
    elif xml.is_file():
        df = _read_fcd_xml(xml, columns)
    else:
        raise SimulationError(
            f"{folder} has no fcd output (fcd.parquet or fcd.xml): run with fcd 'platoon' or "
            "'all' (platoon-cosim run --fcd)"
        )
    for c in _FLOAT_COLUMNS:
        if c in df:
            df[c] = df[c].astype("float64")
    for c in ("id", "lane", "type"):
        if c in df:
            df[c] = df[c].fillna("").astype(str)
    return df.reset_index(drop=True)


def _read_fcd_xml(path: Path, columns: Sequence[str]) -> Any:
    import pandas as pd

    data: dict[str, list[Any]] = {c: [] for c in columns}
    attrs = [c for c in columns if c != "t"]
    try:
        for _, el in ET.iterparse(path, events=("end",)):
            if el.tag != "timestep":
                continue
            t = float(el.get("time", "nan"))
            for veh in el.iter("vehicle"):
                if "t" in data:
                    data["t"].append(t)
                for c in attrs:
                    v = veh.get(c)
                    if c in _FLOAT_COLUMNS:
                        data[c].append(math.nan if v is None or v == "" else float(v))
                    else:
                        data[c].append(v or "")
            el.clear()
    except ET.ParseError as e:
        raise SimulationError(f"{path}: not a complete SUMO fcd output ({e})") from e
    return pd.DataFrame(data, columns=list(columns))
