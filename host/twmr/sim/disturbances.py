"""Composable disturbances and uncertainty: matched xi(t), unmatched f_u(t), parameter variation, steps.

Each piece answers three questions at time t: the matched disturbance added
to the wheel torques (2-vector, N*m), the unmatched disturbance added to the
tilt-rate, velocity and yaw-rate equations (3-vector), and the physical
parameters in force. ``Disturbances`` sums any number of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from twmr.errors import ParameterError
from twmr.sim.plant import FloatArray, Params

_ZERO2 = np.zeros(2)
_ZERO3 = np.zeros(3)


class Disturbance:
    """Base piece: contributes nothing unless a subclass overrides a method."""

    def matched(self, t: float) -> FloatArray:
        """Matched disturbance xi(t) added to u, N*m."""
        return _ZERO2

    def unmatched(self, t: float) -> FloatArray:
        """Unmatched disturbance f_u(t) on the tilt-rate, velocity, yaw-rate equations."""
        return _ZERO3

    def params(self, t: float, base: Params) -> Params:
        """Physical parameters at time t given the nominal ones."""
        return base

    @property
    def varies_params(self) -> bool:
        """True when ``params`` can differ from its input (lets the simulator skip the work)."""
        return False

    def matched2(self, t: float) -> tuple[float, float]:
        """``matched(t)`` as two floats (the sampled simulator's scalar fast path; same values)."""
        if type(self).matched is Disturbance.matched:
            return 0.0, 0.0
        m = self.matched(t)
        return float(m[0]), float(m[1])

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        """``unmatched(t)`` as three floats (the scalar fast path; same values)."""
        if type(self).unmatched is Disturbance.unmatched:
            return 0.0, 0.0, 0.0
        f = self.unmatched(t)
        return float(f[0]), float(f[1]), float(f[2])

    def describe(self) -> str:
        """One human line."""
        raise NotImplementedError


@dataclass(frozen=True)
class MatchedSinusoid(Disturbance):
    """xi_i(t) = amp_i sin(omega t + phase_i) on each wheel; the thesis' xi is amp 0.05, phases 0 and -pi/2."""

    amp_left: float = 0.05
    amp_right: float = 0.05
    omega_rps: float = 1.0
    phase_left: float = 0.0
    phase_right: float = -math.pi / 2

    def matched(self, t: float) -> FloatArray:
        return np.array(self.matched2(t))

    def matched2(self, t: float) -> tuple[float, float]:
        w = self.omega_rps * t
        return self.amp_left * math.sin(w + self.phase_left), self.amp_right * math.sin(w + self.phase_right)

    def describe(self) -> str:
        return (
            f"matched xi = [{self.amp_left:g} sin({self.omega_rps:g}t{self.phase_left:+.3g}), "
            f"{self.amp_right:g} sin({self.omega_rps:g}t{self.phase_right:+.3g})] N*m"
        )


@dataclass(frozen=True)
class ThesisUnmatched(Disturbance):
    """f_u = [a sin 3t, -a cos t^2, a cos 2t] (section 5.2.3, Appendix A1)."""

    amplitude: float = 0.05

    def unmatched(self, t: float) -> FloatArray:
        return np.array(self.unmatched3(t))

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        a = self.amplitude
        return a * math.sin(3 * t), -a * math.cos(t * t), a * math.cos(2 * t)

    def describe(self) -> str:
        return f"unmatched f_u = [{self.amplitude:g} sin 3t, -{self.amplitude:g} cos t^2, {self.amplitude:g} cos 2t]"


@dataclass(frozen=True)
class LengthVariation(Disturbance):
    """L(t) = L0 + amplitude sin t (case 2: L = 0.3 + 0.05 sin t)."""

    amplitude_m: float = 0.05

    def params(self, t: float, base: Params) -> Params:
        return replace(base, l_m=base.l_m + self.amplitude_m * math.sin(t))

    @property
    def varies_params(self) -> bool:
        return True

    def describe(self) -> str:
        return f"L(t) = L0 + {self.amplitude_m:g} sin t m"


@dataclass(frozen=True)
class ParameterRamp(Disturbance):
    """All parameters (not g) ramp linearly from nominal to ``factor`` x nominal over ``ramp_s``, then hold."""

    factor: float = 1.5
    ramp_s: float = 10.0

    def __post_init__(self) -> None:
        if self.factor <= 0 or self.ramp_s <= 0:
            raise ParameterError(f"parameter ramp needs factor > 0 and ramp_s > 0, got {self.factor}, {self.ramp_s}")

    def params(self, t: float, base: Params) -> Params:
        frac = min(max(t / self.ramp_s, 0.0), 1.0)
        return base.scaled(1.0 + (self.factor - 1.0) * frac)

    @property
    def varies_params(self) -> bool:
        return True

    def describe(self) -> str:
        return f"all parameters ramp to x{self.factor:g} over {self.ramp_s:g} s"


@dataclass(frozen=True)
class Step(Disturbance):
    """A step of ``amplitude`` on one matched (0..1) or unmatched (0..2) channel from t_on, until t_off if given."""

    channel: Literal["matched", "unmatched"]
    index: int
    amplitude: float
    t_on_s: float = 0.0
    t_off_s: float | None = None

    def __post_init__(self) -> None:
        size = 2 if self.channel == "matched" else 3
        if not 0 <= self.index < size:
            raise ParameterError(f"{self.channel} step index must be in 0..{size - 1}, got {self.index}")
        if self.t_off_s is not None and self.t_off_s <= self.t_on_s:
            raise ParameterError(f"step must end after it starts ({self.t_on_s} s .. {self.t_off_s} s)")

    def _active(self, t: float) -> bool:
        return t >= self.t_on_s and (self.t_off_s is None or t < self.t_off_s)

    def matched(self, t: float) -> FloatArray:
        if self.channel != "matched" or not self._active(t):
            return _ZERO2
        v = np.zeros(2)
        v[self.index] = self.amplitude
        return v

    def unmatched(self, t: float) -> FloatArray:
        if self.channel != "unmatched" or not self._active(t):
            return _ZERO3
        v = np.zeros(3)
        v[self.index] = self.amplitude
        return v

    def matched2(self, t: float) -> tuple[float, float]:
        if self.channel != "matched" or not self._active(t):
            return 0.0, 0.0
        return (self.amplitude, 0.0) if self.index == 0 else (0.0, self.amplitude)

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        if self.channel != "unmatched" or not self._active(t):
            return 0.0, 0.0, 0.0
        v = [0.0, 0.0, 0.0]
        v[self.index] = self.amplitude
        return v[0], v[1], v[2]

    def describe(self) -> str:
        until = "" if self.t_off_s is None else f" until {self.t_off_s:g} s"
        return f"{self.channel}[{self.index}] step {self.amplitude:g} from {self.t_on_s:g} s{until}"


@dataclass(frozen=True)
class Disturbances(Disturbance):
    """The sum of several pieces (parameters: applied in order)."""

    parts: tuple[Disturbance, ...] = ()

    def matched(self, t: float) -> FloatArray:
        total = _ZERO2
        for p in self.parts:
            total = total + p.matched(t)
        return total

    def matched2(self, t: float) -> tuple[float, float]:
        a = b = 0.0
        for p in self.parts:
            x, y = p.matched2(t)
            a, b = a + x, b + y
        return a, b

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        a = b = c = 0.0
        for p in self.parts:
            x, y, z = p.unmatched3(t)
            a, b, c = a + x, b + y, c + z
        return a, b, c

    def unmatched(self, t: float) -> FloatArray:
        total = _ZERO3
        for p in self.parts:
            total = total + p.unmatched(t)
        return total

    def params(self, t: float, base: Params) -> Params:
        for p in self.parts:
            base = p.params(t, base)
        return base

    @property
    def varies_params(self) -> bool:
        return any(p.varies_params for p in self.parts)

    def describe(self) -> str:
        return "; ".join(p.describe() for p in self.parts) or "none"


@dataclass(frozen=True)
class Setpoints:
    """Piecewise-constant position / heading references: ``(t_s, position_m, heading_rad)`` rows, sorted."""

    schedule: tuple[tuple[float, float, float], ...] = ()

    def at(self, t: float) -> tuple[float, float]:
        """(position_m, heading_rad) in force at time t (0, 0 before the first row)."""
        pos, head = 0.0, 0.0
        for t_s, p, h in self.schedule:
            if t >= t_s:
                pos, head = p, h
        return pos, head

    def x_ref(self, t: float) -> FloatArray:
        """Reference state vector (only position and heading are non-zero)."""
        pos, head = self.at(t)
        return np.array([0.0, 0.0, pos, 0.0, head, 0.0])

    def describe(self) -> str:
        if not self.schedule:
            return "regulate to 0"
        return ", ".join(f"t={t:g}s: x={p:g} m, yaw={h:g} rad" for t, p, h in self.schedule)
