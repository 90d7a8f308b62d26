"""The disk cache of compiled casadi functions (``controllers.codegen.cached_library``)."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controllers import codegen

pytestmark = pytest.mark.skipif(codegen.c_compiler() is None, reason="no C compiler")


def _square() -> list[ca.Function]:
    x = ca.SX.sym("x", 2)
    return [ca.Function("square_sum", [x], [ca.densify(ca.vertcat(x[0] * x[0] + x[1], x[1]))])]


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
    monkeypatch.setenv("PLATOON_COSIM_CACHE", str(tmp_path))
    lib, meta = codegen.cached_library("square", (), _square)
    compiled = codegen.CompiledFunction(meta[0], lib)
    interpreted = codegen.InterpretedFunction(_square()[0])
    for x in np.random.default_rng(0).normal(size=(20, 2)):
        np.testing.assert_array_equal(compiled(x)[0], interpreted(x)[0])
