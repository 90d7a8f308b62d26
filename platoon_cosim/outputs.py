"""Output folders that are complete or absent, never half-written.

Everything a command writes goes into a hidden temporary folder beside the target; only when
all of it is written is that folder renamed into place (an atomic rename on one file system).
An error or an interrupt removes the temporary folder and leaves the target untouched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from platoon_cosim.errors import ScenarioError, SimulationError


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
