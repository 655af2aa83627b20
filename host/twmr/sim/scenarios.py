"""The named thesis scenarios of Chapter 5 (cases 1-4), each runnable on either plant preset."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twmr.errors import UsageError
from twmr.sim.disturbances import (
    Disturbance,
    Disturbances,
    LengthVariation,
    MatchedSinusoid,
    ParameterRamp,
    Setpoints,
    ThesisUnmatched,
)
from twmr.sim.plant import FloatArray

#: Initial state of case 3 and case 4 (section 5.7, Figure 5.14): (0.3, 0, 1, 0, -0.2, 0).
_X0_CASE3 = (0.3, 0.0, 1.0, 0.0, -0.2, 0.0)


@dataclass(frozen=True)
class Scenario:
    """One thesis experiment: initial state, duration, disturbances, references, nominal law."""

    name: str
    summary: str
    source: str
    x0: tuple[float, ...]
    duration_s: float = 10.0
    disturbances: Disturbance = field(default_factory=Disturbances)
    setpoints: Setpoints = field(default_factory=Setpoints)
    nominal: str = "lqr"

    @property
    def x0_array(self) -> FloatArray:
        """x(0) as a float array."""
        return np.array(self.x0, dtype=float)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly description."""
        return {
            "name": self.name,
            "summary": self.summary,
            "source": self.source,
            "x0": list(self.x0),
            "duration_s": self.duration_s,
            "disturbances": self.disturbances.describe(),
            "setpoints": self.setpoints.describe(),
            "nominal": self.nominal,
        }


_THESIS_XI = MatchedSinusoid()

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "case1-position-yaw",
            "case 1: x(0) = [0, 0, 0.3, 0.3, -0.5, -0.5], no uncertainty",
            "section 5.4.1, Figures 5.1-5.3",
            (0.0, 0.0, 0.3, 0.3, -0.5, -0.5),
        ),
        Scenario(
            "case1-tilt-position",
            "case 1: x(0) = (0.5, 0, 1, 0, -0.6, 0), no uncertainty",
            "section 5.4.1, Figures 5.4-5.6",
            (0.5, 0.0, 1.0, 0.0, -0.6, 0.0),
        ),
        Scenario(
            "case1-rates",
            "case 1: x(0) = [0, 0, 0, -0.3, 0, -0.3] (initial rates), no uncertainty",
            "section 5.4.2, Figures 5.7-5.9",
            (0.0, 0.0, 0.0, -0.3, 0.0, -0.3),
        ),
        Scenario(
            "case1-mixed",
            "case 1: x(0) = (0.3, 0, -1, 0, 0.4, 0), no uncertainty",
            "section 5.4.2, Figure 5.10",
            (0.3, 0.0, -1.0, 0.0, 0.4, 0.0),
        ),
        Scenario(
            "case1-tilt-large",
            "case 1: x(0) = (-0.7, 0, 0, 0, 0, 0), the largest initial tilt shown",
            "section 5.4.3, Figure 5.11",
            (-0.7, 0.0, 0.0, 0.0, 0.0, 0.0),
        ),
        Scenario(
            "case1-all-states",
            "case 1: x(0) = [0.3, 0.3, 1, 1, -0.2, -0.5], no uncertainty",
            "section 5.4.4, Figures 5.14-5.16",
            (0.3, 0.3, 1.0, 1.0, -0.2, -0.5),
        ),
        Scenario(
            "case2-matched",
            "case 2: matched xi = [0.05 sin t, -0.05 cos t] and L = 0.3 + 0.05 sin t",
            "section 5.5, Figures 5.17-5.22",
            (0.3, 0.0, 0.5, 0.0, -0.2, 0.0),
            disturbances=Disturbances((_THESIS_XI, LengthVariation())),
        ),
        Scenario(
            "case3-matched",
            "case 3: matched xi = [0.05 sin t, -0.05 cos t] (Tables 5.2-5.4)",
            "section 5.6.1, Figures 5.24-5.27, Tables 5.2-5.4",
            _X0_CASE3,
            duration_s=15.0,
            disturbances=Disturbances((_THESIS_XI,)),
        ),
        Scenario(
            "case3-unmatched",
            "case 3: matched xi plus unmatched f_u = [0.05 sin 3t, -0.05 cos t^2, 0.05 cos 2t]",
            "section 5.6.2, Figures 5.28-5.32",
            _X0_CASE3,
            duration_s=20.0,
            disturbances=Disturbances((_THESIS_XI, ThesisUnmatched())),
        ),
        Scenario(
            "case3-params",
            "case 3: all parameters ramp slowly to +50 % (over 10 s) with matched xi",
            "section 5.6.3, Figures 5.33-5.36",
            _X0_CASE3,
            duration_s=15.0,
            disturbances=Disturbances((_THESIS_XI, ParameterRamp(1.5, 10.0))),
        ),
        Scenario(
            "case4-place",
            "case 4: pole placement at (-6, -4.5, -1.5+-0.25i, -3+-0.5i), dL = 0.3 sin t, dR = 0.3 cos t",
            "section 5.7, Figures 5.37-5.39",
            _X0_CASE3,
            disturbances=Disturbances((MatchedSinusoid(0.3, 0.3, 1.0, 0.0, np.pi / 2),)),
            nominal="place",
        ),
        Scenario(
            "setpoint-step",
            "not in the thesis: from rest, drive to x = 1 m and turn to 0.5 rad at t = 1 s",
            "product scenario (setpoint tracking)",
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            setpoints=Setpoints(((1.0, 1.0, 0.5),)),
        ),
    )
}

#: The scenarios that reproduce the thesis (everything but product extras).
THESIS_SCENARIOS = tuple(n for n in SCENARIOS if n.startswith("case"))


def scenario(name: str) -> Scenario:
    """The scenario called ``name``; a UsageError listing the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise UsageError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
