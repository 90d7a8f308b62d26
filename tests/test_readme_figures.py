"""Figures the README quotes of runs that no other test holds, each held here in its unit.

The six-truck formation (README, "Trucks inside the physical envelope", the list of
``tests/test_variants.py``'s own scenarios): six trucks under constant time headway taken over
20 m apart at 25 m/s, the variant ``six-members`` of ``tests/test_variants.py`` written by
``tests/variants.py``. ``test_variants`` checks it against the envelope and string stability's
1.1; the README quotes its figures, which are checked here against the README's text as it
stands (the figures are read from its sentence).
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_cosim import run_cli
from test_variants import VARIANTS
from variants import build_networks, make_scenario

from platoon_cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent

#: The README's sentence on the six trucks; its figures are the groups.
SIX_TRUCKS = re.compile(
    r"six trucks under constant time headway taken over 20 m apart at 25 m/s[^:]*:\s+"
    r"they form one gap at a time in about (\d+) s at \|a_x\| <= ([\d.]+) m/s² and ([\d.]+) "
    r"m/s³, and every\s+string-stability ratio is at most ([\d.]+) \(\|a_x\|\) and ([\d.]+) "
    r"\(\|e_x\|\)"
)


@pytest.fixture(scope="module")
def six_members(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """``(folder, out, summary)`` of the six-members variant, run once."""
    spec = dict(VARIANTS["six-members"])
    # what the README says of it
    assert spec == dict(road="straight", speed=25.0, manoeuvre=None,
                        policy="constant-time-headway", n_members=6, depart_spacing=20.0,
                        end=100.0)  # fmt: skip
    root = tmp_path_factory.mktemp("six")
    network = build_networks(root / "networks")[spec.pop("road")]
    variant = make_scenario(root / "six-members", network, **spec)
    out = root / "out"
    return variant.folder, out, run_cli(variant.folder, out, variant.end)


def test_the_readmes_six_truck_figures(six_members: tuple[Path, Path, dict]) -> None:
    """README: "they form one gap at a time in about 70 s at |a_x| <= 0.42 m/s² and 0.41 m/s³,
    and every string-stability ratio is at most 0.97 (|a_x|) and 0.97 (|e_x|)".

    Measured: every member within e_x^s (0.5 m) from 73.3 s on, each forming in 11.5 s after
    the one behind it (V6 2.9-14.3 s, ..., V1 62.1-73.3 s); |a_x| at most 0.423 m/s², the 1 s
    jerk 0.413 m/s³, the ratios 0.974 and 0.968. Held: the formation time within 10 s [s],
    |a_x| and the jerk within 0.05 [m/s², m/s³], each ratio at most the README's + 0.02.
    """
    folder, out, summary = six_members
    readme = (ROOT / "README.md").read_text()
    quoted = SIX_TRUCKS.search(readme)
    assert quoted, "the README's sentence on the six trucks changed: change it here too"
    formed_s, a_x, jerk, accel_ratio, spacing_ratio = (float(g) for g in quoted.groups())
    assert summary["collisions_platoon"] == 0
    env = summary["envelope"]
    overall = env["overall"]
    peak = max(-overall["a_x_min_mps2"], overall["a_x_max_mps2"])
    assert peak == pytest.approx(a_x, abs=0.05)  # [m/s^2]
    assert overall["jerk_1s_max_mps3"] == pytest.approx(jerk, abs=0.05)  # [m/s^3]
    strings = env["string_stability"]
    assert strings["max_accel_ratio"] <= accel_ratio + 0.02
    assert strings["max_spacing_error_ratio"] <= spacing_ratio + 0.02
    # one gap at a time, from the back: each member leaves its 15 m of spacing error after the
    # one behind it is within e_x^s, and the platoon is formed when the first member is
    e_x_s = load_scenario(folder).controller.outer_loop.e_x_s
    ts = pd.read_parquet(out / "timeseries.parquet")
    spans = {}
    for vid, g in ts.groupby("vehicle"):
        t, e = g["t"].to_numpy(), g["e_x"].abs().to_numpy()
        assert e[0] == pytest.approx(15.0, abs=0.1), vid  # taken over 15 m too close [m]
        spans[vid] = (t[np.argmax(e < e[0] - 0.5)], t[np.flatnonzero(e > e_x_s)[-1]])
    order = [spans[f"V{i}"] for i in range(6, 0, -1)]  # V6 first
    for (_, done), (start, _) in itertools.pairwise(order):
        assert start >= done - 0.5, spans  # within one outer step
    formed = max(end for _, end in spans.values())
    assert formed == pytest.approx(formed_s, abs=10.0), spans  # [s]
