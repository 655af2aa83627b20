"""The sampled simulator's scalar fast path of the disturbances gives the values of the array path, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from twmr.sim.disturbances import Disturbances, MatchedSinusoid, Step, ThesisUnmatched
from twmr.sim.scenarios import SCENARIOS

T = np.linspace(0.0, 12.0, 2401)
CASES = {name: s.disturbances for name, s in SCENARIOS.items()}
CASES["steps"] = Disturbances((Step("matched", 1, 0.3, 1.0, 2.0), Step("unmatched", 2, -0.2, 0.5),
                               MatchedSinusoid(), ThesisUnmatched(0.1)))  # fmt: skip


@pytest.mark.parametrize("name", sorted(CASES))
def test_scalar_disturbances_equal_the_arrays(name: str) -> None:
    d = CASES[name]
    for t in T:
        assert d.matched2(float(t)) == tuple(d.matched(float(t))), (name, t)
        assert d.unmatched3(float(t)) == tuple(d.unmatched(float(t))), (name, t)
