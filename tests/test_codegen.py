"""The disk cache of compiled casadi functions (``controllers.codegen.cached_library``)."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controllers import codegen

pytestmark = pytest.mark.skipif(codegen.c_compiler() is None, reason="no C compiler")


def _square(k: float | None = None) -> list[ca.Function]:
    x = ca.SX.sym("x", 2)
    square = x[0] * x[0] if k is None else k * x[0] * x[0]
    return [ca.Function("square_sum", [x], [ca.densify(ca.vertcat(square + x[1], x[1]))])]


def test_a_hit_builds_nothing_and_a_new_key_rebuilds(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    builds = []

    def build() -> list[ca.Function]:
        builds.append(1)
        return _square()

    lib, meta = codegen.cached_library("square", (1.0, "a"), build)
    f = codegen.CompiledFunction(meta[0], lib)
    np.testing.assert_array_equal(f(np.array([3.0, 2.0]))[0].ravel(), [11.0, 2.0])
    assert codegen.cached_library("square", (1.0, "a"), build) == (lib, meta)
    assert len(builds) == 1  # the hit built no casadi graph
    lib2, _ = codegen.cached_library("square", (2.0, "a"), build)
    assert lib2 != lib and len(builds) == 2
    meta_file = lib.with_suffix(".json")
    meta_file.write_text("{not json")  # a damaged entry is rebuilt, not trusted
    assert codegen.cached_library("square", (1.0, "a"), build)[1] == meta
    assert len(builds) == 3


def test_the_library_holds_what_the_interpreted_function_computes(tmp_path, monkeypatch):
    """The C and casadi's virtual machine: two builds, equal to rounding (1e-12 relative)."""
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    lib, meta = codegen.cached_library("square", (), _square)
    compiled = codegen.CompiledFunction(meta[0], lib)
    interpreted = codegen.InterpretedFunction(_square()[0])
    for x in np.random.default_rng(0).normal(size=(20, 2)):
        np.testing.assert_allclose(compiled(x)[0], interpreted(x)[0], rtol=1e-12, atol=0.0)
    wrong = codegen.InterpretedFunction(_square(1.0 + 1e-10)[0])  # a change the check sees
    with pytest.raises(AssertionError):
        x = np.array([3.0, 2.0])
        np.testing.assert_allclose(compiled(x)[0], wrong(x)[0], rtol=1e-12, atol=0.0)


def _multiply_add() -> list[ca.Function]:
    x = ca.SX.sym("x", 3)
    return [ca.Function("multiply_add", [x], [ca.densify(x[0] * x[1] + x[2])])]


def test_no_fused_multiply_add(tmp_path: Path, monkeypatch) -> None:
    """``a * b + c`` rounds twice, as written, on every machine (``-ffp-contract=off``).

    With a = 1 + 2^-30, b = 1 - 2^-30: a * b = 1 - 2^-60 rounds to 1, so a * b - 1 is 0; a fused
    multiply-add (GCC's default wherever the target has one, e.g. arm64) gives -2^-60.
    """
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    lib, meta = codegen.cached_library("multiply_add", (), _multiply_add)
    f = codegen.CompiledFunction(meta[0], lib)
    a, b = 1.0 + 2.0**-30, 1.0 - 2.0**-30
    assert a * b - 1.0 == 0.0  # Python: two roundings
    assert f(np.array([a, b, -1.0]))[0][0, 0] == 0.0
    command = codegen.compile_command("cc", "f.c", (), tmp_path / "f.so")
    assert "-ffp-contract=off" in command and "-fno-fast-math" in command
    assert not any(flag.startswith(("-march", "-Ofast", "-ffast-math")) for flag in command)


def test_other_flags_or_another_compiler_build_another_library(tmp_path, monkeypatch) -> None:
    """The cache key holds the compiler and its flags: a library built otherwise is not reused."""
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    lib, _ = codegen.cached_library("square", (), _square)
    monkeypatch.setattr(codegen, "CFLAGS", (*codegen.CFLAGS, "-g"))
    flagged, _ = codegen.cached_library("square", (), _square)
    assert flagged != lib and flagged.exists()
    renamed = tmp_path / "my-cc"  # the same compiler under another name
    renamed.write_text(f'#!/bin/sh\nexec "{codegen.c_compiler()}" "$@"\n')
    renamed.chmod(0o755)
    monkeypatch.setenv("CC", str(renamed))
    other, _ = codegen.cached_library("square", (), _square)
    assert other not in (lib, flagged)
    stem = codegen.compile_library(_square(), "square")
    monkeypatch.setattr(codegen, "CFLAGS", codegen.CFLAGS[:-1])
    assert codegen.compile_library(_square(), "square") != stem
