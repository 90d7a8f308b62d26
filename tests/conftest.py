"""Shared fixtures of the outer-loop tests: parameters and terminal ingredients, computed once.

The terminal ingredients are offline results cached on disk (``controllers.terminal``). The tests
point the cache at a temporary folder for the whole session, so that they never write into
``~/.cache`` and never read a stale entry from an earlier run.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from controllers.kinematics import OuterLoopParams
from controllers.terminal import TerminalIngredients, terminal_ingredients

#: LPV scheduling interval of the tests [m/s] (the speeds of Section V lie in it).
V_RANGE = (10.0, 35.0)


@pytest.fixture(scope="session", autouse=True)
def _terminal_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Point ``$PLATOON_COSIM_CACHE`` at a session-wide temporary folder."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PLATOON_COSIM_CACHE", str(tmp_path_factory.mktemp("platoon-cosim-cache")))
        yield


@pytest.fixture(scope="session")
def params() -> OuterLoopParams:
    """Table III."""
    return OuterLoopParams()


@pytest.fixture(scope="session")
def terminal(params: OuterLoopParams) -> TerminalIngredients:
    """P, K, Omega of the proposed DMPC (A1-A4) over ``V_RANGE``."""
    return terminal_ingredients(params, V_RANGE)


@pytest.fixture(scope="session")
def terminal_b(params: OuterLoopParams) -> TerminalIngredients:
    """P, K, Omega of Controller B (no increment condition A3) over ``V_RANGE``."""
    return terminal_ingredients(params, V_RANGE, increments=False)
