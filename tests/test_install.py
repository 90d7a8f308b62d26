"""The package installed as a user installs it (not editable), run from another folder.

A wheel of the project is built and installed into a fresh virtual environment; its
dependencies come from the environment that runs the tests (a ``.pth`` line adds that one's
``site-packages``, after the fresh one's own), so that the test takes seconds and checks what the
wheel carries: the code and the bundled scenarios as package data. The wheel is built without
pip's build isolation, with the setuptools and wheel of the environment that runs the tests (the
dev extra's): nothing is downloaded.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (cmd, proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``platoon-cosim`` script of a fresh environment with the project's wheel installed."""
    root = tmp_path_factory.mktemp("install")
    wheels = root / "wheels"
    run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "--no-index", "-w", str(wheels), str(ROOT)], cwd=root)  # fmt: skip
    (wheel,) = wheels.glob("platoon_cosim-*.whl")
    env_dir = root / "env"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        cwd=root)  # fmt: skip
    site = Path(run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                    cwd=root).stdout.strip())  # fmt: skip
    (site / "zz_test_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return env_dir / "bin" / "platoon-cosim"


def test_the_wheel_carries_the_scenarios_and_runs_them_from_anywhere(installed, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    listing = run([str(installed), "scenarios"], cwd=elsewhere).stdout
    bundled = sorted(p.parent.name for p in (ROOT / "sumo_scenarios").glob("*/platoon.toml"))
    assert [line.split()[0] for line in listing.splitlines()] == bundled
    assert str(ROOT) not in listing  # the installed copies, not this checkout's
    run([str(installed), "run", "--out", "out", "--end", "5", "--quiet"], cwd=elsewhere)
    assert (elsewhere / "out" / "summary.json").exists()
    # init: a copy to edit, which runs unchanged
    run([str(installed), "init", "mine", "--from", "following_curved"], cwd=elsewhere)
    run([str(installed), "run", "mine", "--out", "mine_out", "--end", "5", "--quiet"],
        cwd=elsewhere)  # fmt: skip
    assert (elsewhere / "mine_out" / "timeseries.parquet").exists()
