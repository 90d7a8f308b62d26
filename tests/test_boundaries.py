"""The import boundaries of DESIGN.md §2: ``controllers`` is pure numerics; one SUMO adapter."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONTROLLERS = ROOT / "controllers"
PLATOON_COSIM = ROOT / "platoon_cosim"
SUMO = {"libsumo", "traci", "sumolib"}
FORBIDDEN_IN_CONTROLLERS = SUMO | {"platoon_cosim"}
ADAPTER = PLATOON_COSIM / "sumo_adapter.py"


def _imported_top_level(path: Path) -> set[str]:
    """Top-level package names that ``path`` imports (anywhere, including inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (  # importlib.import_module("x") / __import__("x") with a literal name
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and (
                (isinstance(node.func, ast.Name) and node.func.id == "__import__")
                or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            )
        ):
            names.add(node.args[0].value.split(".")[0])
    return names


def _modules(package: Path) -> list[Path]:
    return sorted(p for p in package.rglob("*.py") if "__pycache__" not in p.parts)


def test_the_scan_sees_imports(tmp_path: Path) -> None:
    """The scanner itself: it finds plain, from-, nested and dynamic imports."""
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import os.path\nfrom numpy import linalg\nfrom . import sibling\n"
        "def f():\n    import traci\n    importlib.import_module('libsumo.x')\n"
    )
    assert _imported_top_level(probe) == {"os", "numpy", "traci", "libsumo"}


@pytest.mark.parametrize("path", _modules(CONTROLLERS), ids=lambda p: p.name)
def test_controllers_import_nothing_of_sumo_or_platoon_cosim(path: Path) -> None:
    bad = _imported_top_level(path) & FORBIDDEN_IN_CONTROLLERS
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_importing_every_controllers_module_loads_no_sumo_module() -> None:
    modules = [f"controllers.{p.stem}" for p in _modules(CONTROLLERS) if p.stem != "__init__"]
    assert modules
    code = (
        "import controllers, " + ", ".join(modules) + "; import sys; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'libsumo','traci','sumolib','platoon_cosim'}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_only_the_sumo_adapter_touches_sumo() -> None:
    """Only platoon_cosim/sumo_adapter.py may import libsumo or traci (sumolib: road.py too)."""
    offenders = {
        str(p.relative_to(ROOT)): sorted(_imported_top_level(p) & {"libsumo", "traci"})
        for p in _modules(PLATOON_COSIM)
        if p != ADAPTER
    }
    assert {k: v for k, v in offenders.items() if v} == {}
