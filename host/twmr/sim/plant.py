"""The TWMR plant: nonlinear dynamics (eq. 3.39 / Appendix A1), linearisation (eq. 3.41), presets.

State ``x = [tilt, tilt_rate, position, velocity, yaw, yaw_rate]`` (rad, rad/s,
m, m/s, rad, rad/s); input ``u = [C_L, C_R]`` wheel torques in N*m.

Two presets exist because the thesis' printed linear plant (eq. 5.1) does not
follow from its own parameters (Table 5.1); see docs/thesis-check.md:

* ``table-5.1``: the nonlinear physical plant with the Table 5.1 parameters
  (g = 9.81 as in Appendix A1); its linear design model is eq. 3.41 evaluated
  at those parameters, with the consistent ``b41`` of Appendix A1 (``g20``:
  no stray ``g`` as printed in eq. 3.41h).
* ``thesis-eq-5.1``: the linear plant ``A x + B u`` with A and B exactly as
  printed in eq. 5.1.
* ``eq-5.1-robot``: the nonlinear eq. 3.39 plant of the robot eq. 5.1 was
  evidently computed for: Mw 0.5 kg, Mb 7 kg, R 0.07 m, L 0.3 m, D 0.41 m,
  g 9.81 reproduce all five printed entries to 4 digits through eq. 3.41 with
  Appendix A1's b41 (found by a least-squares fit; docs/thesis-check.md).
  These are also the parameters (sensor geometry, variation) of
  ``thesis-eq-5.1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from twmr.errors import ParameterError, UsageError

FloatArray = NDArray[np.float64]

STATE_NAMES = ("tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate")
STATE_UNITS = ("rad", "rad/s", "m", "m/s", "rad", "rad/s")
INPUT_NAMES = ("torque_left", "torque_right")
#: Indices of the state equations the unmatched disturbance f_u enters (tilt rate, velocity, yaw rate).
UNMATCHED_ROWS = (1, 3, 5)


@dataclass(frozen=True)
class Params:
    """Physical parameters of the robot (Table 5.1), SI units, validated on creation.

    Parameters
    ----------
    mw_kg : mass of the wheels, M_w.
    mb_kg : mass of the body (rider + robot), M_B.
    r_m : wheel radius, R.
    l_m : distance from the wheel axle to the body's centre of gravity, L.
    d_m : distance between the wheel contact points, D.
    g_mps2 : gravitational acceleration (Appendix A1 uses 9.81; Table 5.1 prints 9.8).
    """

    mw_kg: float = 7.0
    mb_kg: float = 80.0
    r_m: float = 0.2
    l_m: float = 0.3
    d_m: float = 0.6
    g_mps2: float = 9.81

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"parameter {f.name} must be a positive finite number, got {value!r}")
        if _denominator(self, 0.0) >= 0:
            raise ParameterError(
                "parameters give a non-negative eq. 3.39 denominator "
                "0.75(MwR + MbL) - (2Mw + Mb)L at upright: the model is singular"
            )

    def scaled(self, factor: float) -> Params:
        """All parameters (except g) multiplied by ``factor`` (the thesis' +50 % case)."""
        return replace(
            self,
            mw_kg=self.mw_kg * factor,
            mb_kg=self.mb_kg * factor,
            r_m=self.r_m * factor,
            l_m=self.l_m * factor,
            d_m=self.d_m * factor,
        )


def _denominator(p: Params, tilt: float) -> float:
    """term2 of Appendix A1: 0.75 (Mw R + Mb L cos x1) cos x1 - (2 Mw + Mb) L."""
    c = math.cos(tilt)
    return 0.75 * (p.mw_kg * p.r_m + p.mb_kg * p.l_m * c) * c - (2 * p.mw_kg + p.mb_kg) * p.l_m


def nonlinear_rhs(x: FloatArray, u: FloatArray, p: Params) -> FloatArray:
    """dx/dt of eq. 3.39 (as coded in Appendix A1), without disturbances."""
    x1, x2 = float(x[0]), float(x[1])
    s, c = math.sin(x1), math.cos(x1)
    mw, mb, r, l, g = p.mw_kg, p.mb_kg, p.r_m, p.l_m, p.g_mps2  # noqa: E741 (L of Table 5.1)
    term1 = 2 * mw + mb
    term2 = 0.75 * (mw * r + mb * l * c) * c - term1 * l
    f1 = -0.75 * g * term1 * s / term2
    f2 = 0.75 * mb * l * x2 * x2 * s * c / term2
    f3 = 0.75 * g * (mw * r + mb * l * c) * s / term2
    f4 = -mb * l * l * x2 * x2 * s / term2
    g1 = (0.75 * term1 * (1 + s * s) / (mb * l) + 0.75 * c / r) / term2
    g2 = -(0.75 * (mw * r + mb * l * c) * (1 + s * s) / (mb * l) - l / r) / term2
    g3 = 6.0 / ((mb + 9 * mw) * p.d_m * r)
    usum = float(u[0]) + float(u[1])
    return np.array(
        [x2, f1 + f2 + g1 * usum, float(x[3]), f3 + f4 + g2 * usum, float(x[5]), g3 * (float(u[0]) - float(u[1]))]
    )


def linearise(p: Params) -> tuple[FloatArray, FloatArray]:
    """Analytic A, B of eq. 3.41 at x = 0, u = 0 (b41 as Appendix A1's g20)."""
    mw, mb, r, l, g = p.mw_kg, p.mb_kg, p.r_m, p.l_m, p.g_mps2  # noqa: E741 (L of Table 5.1)
    term1 = 2 * mw + mb
    term2 = 0.75 * (mw * r + mb * l) - term1 * l
    a = np.zeros((6, 6))
    a[0, 1] = a[2, 3] = a[4, 5] = 1.0
    a[1, 0] = -0.75 * g * term1 / term2
    a[3, 0] = 0.75 * g * (mw * r + mb * l) / term2
    b = np.zeros((6, 2))
    b[1, :] = (0.75 * term1 / (mb * l) + 0.75 / r) / term2
    b[3, :] = -(0.75 * (mw * r + mb * l) / (mb * l) - l / r) / term2
    g3 = 6.0 / ((mb + 9 * mw) * p.d_m * r)
    b[5, 0], b[5, 1] = g3, -g3
    return a, b


def _printed_eq_5_1() -> tuple[FloatArray, FloatArray]:
    a = np.zeros((6, 6))
    a[0, 1] = a[2, 3] = a[4, 5] = 1.0
    a[1, 0] = 73.690
    a[3, 0] = -19.666
    b = np.zeros((6, 2))
    b[1, :] = -16.991
    b[3, :] = -4.411
    b[5, 0], b[5, 1] = 18.179, -18.179
    return a, b


PresetName = Literal["table-5.1", "thesis-eq-5.1", "eq-5.1-robot"]

#: The parameters that reproduce the printed eq. 5.1 (see the module docstring).
EQ_5_1_PARAMS = Params(mw_kg=0.5, mb_kg=7.0, r_m=0.07, l_m=0.3, d_m=0.41, g_mps2=9.81)


@dataclass(frozen=True)
class Plant:
    """A named plant preset: its design model (A, B) and how it is simulated.

    ``nonlinear`` plants integrate eq. 3.39 with ``params``; linear ones
    integrate ``A x + B u``. Parameter variation on a linear preset scales A
    and B element-wise by the ratio the Table 5.1 model shows for the same
    variation (the printed matrices carry no parameters of their own).
    """

    name: str
    description: str
    nonlinear: bool
    params: Params
    a: FloatArray
    b: FloatArray

    def rhs(self, x: FloatArray, u: FloatArray, params: Params | None = None) -> FloatArray:
        """Undisturbed dx/dt at the given (possibly varied) parameters."""
        p = self.params if params is None else params
        if self.nonlinear:
            return nonlinear_rhs(x, u, p)
        if p is self.params or p == self.params:
            return self.a @ x + self.b @ u
        a_scale, b_scale = variation_ratio(self.params, p)
        return (self.a * a_scale) @ x + (self.b * b_scale) @ u

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly description (every result carries this)."""
        return {
            "preset": self.name,
            "description": self.description,
            "nonlinear": self.nonlinear,
            "params": {f.name: getattr(self.params, f.name) for f in fields(self.params)},
            "A": self.a.tolist(),
            "B": self.b.tolist(),
        }


def variation_ratio(base: Params, varied: Params) -> tuple[FloatArray, FloatArray]:
    a0, b0 = linearise(base)
    a1, b1 = linearise(varied)
    with np.errstate(divide="ignore", invalid="ignore"):
        ra = np.where(a0 != 0, a1 / np.where(a0 != 0, a0, 1.0), 1.0)
        rb = np.where(b0 != 0, b1 / np.where(b0 != 0, b0, 1.0), 1.0)
    return ra, rb


PRESETS: dict[str, str] = {
    "table-5.1": "nonlinear eq. 3.39 plant with the Table 5.1 parameters (g = 9.81)",
    "thesis-eq-5.1": "linear plant with A and B as printed in eq. 5.1",
    "eq-5.1-robot": "nonlinear eq. 3.39 plant with the parameters reproducing eq. 5.1 (Mw 0.5, Mb 7, R 0.07, D 0.41)",
}


def plant(name: str, params: Params | None = None) -> Plant:
    """The plant preset ``name`` (see ``PRESETS``); ``params`` overrides the preset's parameters."""
    if name == "table-5.1":
        p = Params() if params is None else params
        a, b = linearise(p)
        return Plant(name, PRESETS[name], True, p, a, b)
    if name == "eq-5.1-robot":
        p = EQ_5_1_PARAMS if params is None else params
        a, b = linearise(p)
        return Plant(name, PRESETS[name], True, p, a, b)
    if name == "thesis-eq-5.1":
        p = EQ_5_1_PARAMS if params is None else params
        a, b = _printed_eq_5_1()
        return Plant(name, PRESETS[name], False, p, a, b)
    raise UsageError(f"unknown plant preset {name!r}; known: {', '.join(PRESETS)}")
