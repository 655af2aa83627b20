"""Performance metrics of a closed-loop run: MATLAB ``stepinfo`` characteristics, IAE/ISE/ITAE, effort, chattering.

Two layers:

* ``stepinfo(t, y, yfinal, yinit)`` is a re-implementation of MATLAB's
  ``stepinfo(y, t, yfinal, yinit)`` on sampled data (Control System Toolbox,
  R2021b+ definitions, default ``SettlingTimeThreshold`` 0.02 and
  ``RiseTimeLimits`` [0.1 0.9]). Each definition is documented next to its
  code below.
* ``evaluate(result)`` computes, per state of a ``SimResult``, the step
  characteristics of the *step view* of the regulation response (see
  ``step_view``) and the integral error indices, plus control energy and a
  chattering measure per wheel torque.

The step view (thesis Appendix A2)
----------------------------------
The thesis regulates from x(0) towards a reference (0 in cases 1-4), but
reports MATLAB step characteristics. Appendix A2 turns each regulation
response into a step that starts at 0: ``x1 = -x1 + yr1`` (tilt, x1(0) = yr1
= 0.3), ``x3 = -x3 + yr3`` (position, yr3 = 1) and ``x5 = x5 + yr5`` (yaw,
x5(0) = -yr5 = -0.2). We do the same for every state, generally:

    amplitude  A = |ref - x(t0)|,   direction  sigma = sign(ref - x(t0))
    y(t)         = sigma * (x(t) - x(t0))        for t >= t0
    yinit = 0,   yfinal = A                      (stepinfo(y, t, A, 0))

so ``y`` rises from 0 towards ``A`` and reproduces the Appendix A2 signals
exactly for the case 3 initial state. ``t0`` is the step instant: 0 for a
regulation, else the last time the state's reference changed (setpoint
scenarios); times are reported relative to ``t0``. ``ref`` is the reference
in force at the end of the run. ``yfinal`` is the reference, not the last
sample (MATLAB's default for data): a response that has not converged then
shows as "not settled" instead of as settled to the wrong value.

A state that starts at its reference (``A`` = 0, e.g. the rates in case 3)
has no step: its stepinfo is ``None`` with the reason, while its IAE, ISE
and ITAE are still computed.

Sliding-mode and chattering metrics (``sliding_metrics``, ``InputMetrics``)
make the thesis' three claims testable: the *reaching time* is the first
output sample with ``|s| <= delta`` (inside the boundary layer of the
smoothing; 0 when s(0) = 0, as the integral surface guarantees), the
*max |s| after reaching* shows whether the state stays on the surface, and
chattering is measured per torque as its total variation and as the number
of *reversals per second*: sign changes of the sample-to-sample torque
increment (local extrema of u), counting only increments above
``REVERSAL_TOL_NM`` so that solver noise on a flat torque is not counted.
Both are resolved at the output grid step, so they are lower bounds of the
true switching of a chattering law.

Integral indices use the trapezoidal rule on the output grid, as the
thesis' ``intg`` of Appendix A2 does, on the regulation error
``e(t) = x(t) - x_ref(t)`` (Appendix A2's ``e1 = |yr1 - x1|`` is exactly
``|x1|`` after its conversion).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from twmr.errors import ParameterError
from twmr.sim.continuous import SimResult
from twmr.sim.plant import INPUT_NAMES, STATE_NAMES, STATE_UNITS, FloatArray

#: MATLAB's default SettlingTimeThreshold (2 %).
SETTLING_THRESHOLD = 0.02
#: MATLAB's default RiseTimeLimits (10 % to 90 %).
RISE_LIMITS = (0.1, 0.9)
#: Torque increments below this (N m) do not count as a direction in the reversal count.
REVERSAL_TOL_NM = 1e-6
#: |ref - x(t0)| at or below this (times max(1, |ref|)) counts as "starts at its reference".
_NO_STEP_RTOL = 1e-9


@dataclass(frozen=True)
class StepInfo:
    """MATLAB ``stepinfo`` characteristics of one response; ``None`` where undefined (see ``notes``).

    Times are in seconds from the first sample; ``overshoot_pct`` and
    ``undershoot_pct`` are percentages of ``|yfinal - yinit|``; ``peak``,
    ``settling_min``, ``settling_max``, ``yinit``, ``yfinal`` are in the
    response's unit.
    """

    rise_time_s: float | None
    settling_time_s: float | None
    transient_time_s: float | None
    settling_min: float | None
    settling_max: float | None
    overshoot_pct: float
    undershoot_pct: float
    peak: float
    peak_time_s: float
    yinit: float
    yfinal: float
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict with stable keys (``notes`` as a list)."""
        d = asdict(self)
        d["notes"] = list(self.notes)
        return d


def _first_crossing(t: FloatArray, yn: FloatArray, level: float) -> tuple[float, int] | None:
    """First time the normalised response reaches ``level`` (linear interpolation), and the sample index."""
    above = np.nonzero(yn >= level)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0]), 0
    frac = (level - yn[i - 1]) / (yn[i] - yn[i - 1])
    return float(t[i - 1] + frac * (t[i] - t[i - 1])), i


def _settle_time(t: FloatArray, err: FloatArray, band: float) -> float | None:
    """First time T with err(t) <= band for all t >= T (linear interpolation); None if the last sample is out."""
    outside = np.nonzero(err > band)[0]
    if outside.size == 0:
        return float(t[0])
    j = int(outside[-1])
    if j == len(t) - 1:
        return None
    frac = (err[j] - band) / (err[j] - err[j + 1])
    return float(t[j] + frac * (t[j + 1] - t[j]))


def stepinfo(
    t: FloatArray | Sequence[float],
    y: FloatArray | Sequence[float],
    yfinal: float | None = None,
    yinit: float = 0.0,
    *,
    settling_threshold: float = SETTLING_THRESHOLD,
    rise_limits: tuple[float, float] = RISE_LIMITS,
) -> StepInfo:
    """Step-response characteristics of sampled data, as MATLAB's ``stepinfo(y, t, yfinal, yinit)``.

    Parameters
    ----------
    t : sample times, strictly increasing (s). Reported times are relative to ``t[0]``.
    y : response samples, same length as ``t``.
    yfinal : steady-state value; ``None`` uses the last sample (MATLAB's ``stepinfo(y, t)``).
    yinit : value before the step (MATLAB's default for data: 0).
    settling_threshold : ST, fraction defining the settling and transient bands (0.02).
    rise_limits : RT, the fractions of ``yfinal - yinit`` between which rise time is measured.

    Returns
    -------
    StepInfo

    Raises
    ------
    ParameterError
        on mismatched or too short arrays, non-increasing times, non-finite
        samples, thresholds out of (0, 1), or ``yfinal == yinit`` (no step).
    """
    ta = np.asarray(t, dtype=float)
    ya = np.asarray(y, dtype=float)
    if ta.ndim != 1 or ta.shape != ya.shape or ta.size < 2:
        raise ParameterError(f"stepinfo needs two 1-D arrays of equal length >= 2, got {ta.shape} and {ya.shape}")
    if not (np.all(np.isfinite(ta)) and np.all(np.isfinite(ya))):
        raise ParameterError("stepinfo needs finite samples")
    if np.any(np.diff(ta) <= 0):
        raise ParameterError("stepinfo needs strictly increasing times")
    if not 0 < settling_threshold < 1:
        raise ParameterError(f"settling threshold must be in (0, 1), got {settling_threshold}")
    lo, hi = rise_limits
    if not 0 <= lo < hi <= 1:
        raise ParameterError(f"rise limits must satisfy 0 <= low < high <= 1, got {rise_limits}")
    yf = float(ya[-1]) if yfinal is None else float(yfinal)
    yi = float(yinit)
    if not (math.isfinite(yf) and math.isfinite(yi)) or yf == yi:
        raise ParameterError(f"stepinfo needs yfinal != yinit (got yfinal = {yf}, yinit = {yi}): there is no step")
    tr = ta - ta[0]
    step = yf - yi
    # Normalised response ynorm(t) = (y(t) - yinit) / (yfinal - yinit): 0 before, 1 at the end of the step,
    # whatever the step's sign. Rise time, overshoot and undershoot are read on it.
    yn = (ya - yi) / step
    notes: list[str] = []

    # RiseTime: time for the response to go from RT(1) = 10 % to RT(2) = 90 % of the way from yinit to
    # yfinal; each instant is the first sample at or past the level, linearly interpolated with the sample
    # before. Undefined (None) if the response never reaches 90 %.
    low = _first_crossing(tr, yn, lo)
    high = _first_crossing(tr, yn, hi)
    rise: float | None = None
    smin: float | None = None
    smax: float | None = None
    if low is None or high is None:
        notes.append(f"never reaches {100 * hi:g} % of the step: rise time and settling min/max undefined")
    else:
        rise = high[0] - low[0]
        # SettlingMin / SettlingMax: the minimum and maximum of y(t) once the response has risen, i.e. from
        # the first sample at or past RT(2) on.
        after = ya[high[1] :]
        smin, smax = float(after.min()), float(after.max())

    # SettlingTime: the first time T such that |y(t) - yfinal| <= ST * |yfinal - yinit| for all t >= T
    # (2 % band around the final value, relative to the step size), interpolated where the error crosses
    # the band. Undefined if the last sample is still outside the band ("not settled").
    err = np.abs(ya - yf)
    settling = _settle_time(tr, err, settling_threshold * abs(step))
    # TransientTime: the same with the band relative to the largest error, ST * max_t |y(t) - yfinal|.
    # It equals SettlingTime when the largest error is the step size itself (a response from yinit).
    transient = _settle_time(tr, err, settling_threshold * float(err.max()))
    if settling is None:
        notes.append(f"not settled within the {100 * settling_threshold:g} % band by the last sample")

    # Overshoot: the larger of 0 and 100 * (max ynorm(t) - 1), in % of the step.
    overshoot = max(0.0, 100.0 * (float(yn.max()) - 1.0))
    # Undershoot: the larger of 0 and -100 * min ynorm(t): how far the response first goes the wrong way,
    # in % of the step.
    undershoot = max(0.0, -100.0 * float(yn.min()))
    # Peak: max |y(t) - yinit| (R2021b+ docs; older releases say max |y(t)|, the same for yinit = 0);
    # PeakTime: the first sample time where it occurs (no interpolation).
    dev = np.abs(ya - yi)
    ipk = int(np.argmax(dev))
    return StepInfo(
        rise_time_s=rise,
        settling_time_s=settling,
        transient_time_s=transient,
        settling_min=smin,
        settling_max=smax,
        overshoot_pct=overshoot,
        undershoot_pct=undershoot,
        peak=float(dev[ipk]),
        peak_time_s=float(tr[ipk]),
        yinit=yi,
        yfinal=yf,
        notes=tuple(notes),
    )


@dataclass(frozen=True)
class StepView:
    """A regulation response seen as a step from 0 to ``amplitude`` (see the module docstring).

    ``t_s`` is time since ``start_s``; ``y = direction * (x - x_start)``.
    """

    t_s: FloatArray
    y: FloatArray
    amplitude: float
    direction: float
    start_s: float
    x_start: float
    ref: float


def _step_index(ref: FloatArray) -> int:
    """Index of the step instant: just after the last change of the reference (0 if it never changes)."""
    changes = np.nonzero(np.diff(ref) != 0)[0]
    return int(changes[-1]) + 1 if changes.size else 0


def step_view(t: FloatArray, x: FloatArray, ref: FloatArray) -> StepView | str:
    """The step view of one state's response ``x`` with reference ``ref`` (arrays over ``t``).

    Returns the reason as a string when there is no step (the state starts
    at its reference, or the step instant leaves fewer than 2 samples).
    """
    i0 = _step_index(ref)
    r = float(ref[-1])
    x_start = float(x[i0])
    amp = abs(r - x_start)
    if amp <= _NO_STEP_RTOL * max(1.0, abs(r)):
        where = "x(0)" if i0 == 0 else f"x({t[i0]:g} s)"
        return f"starts at its reference ({where} = ref = {r:g}): no step to characterise"
    if len(t) - i0 < 2:
        return "the reference changes at the last sample: no step to characterise"
    direction = 1.0 if r > x_start else -1.0
    return StepView(
        t_s=t[i0:] - t[i0],
        y=direction * (x[i0:] - x_start),
        amplitude=amp,
        direction=direction,
        start_s=float(t[i0]),
        x_start=x_start,
        ref=r,
    )


@dataclass(frozen=True)
class StateMetrics:
    """Metrics of one state: its step characteristics (or why there are none) and integral error indices.

    ``iae`` = integral |e| dt, ``ise`` = integral e^2 dt, ``itae`` = integral t |e| dt over the whole run,
    ``e = x - x_ref`` (trapezoidal rule on the output grid); units: state unit x s (ISE: unit^2 s,
    ITAE: unit s^2).
    """

    state: str
    unit: str
    x0: float
    ref: float
    step_start_s: float
    step_amplitude: float
    step: StepInfo | None
    step_reason: str | None
    iae: float
    ise: float
    itae: float

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict with stable keys."""
        return {
            "state": self.state,
            "unit": self.unit,
            "x0": self.x0,
            "ref": self.ref,
            "step_start_s": self.step_start_s,
            "step_amplitude": self.step_amplitude,
            "stepinfo": None if self.step is None else self.step.to_dict(),
            "stepinfo_reason": self.step_reason,
            "iae": self.iae,
            "ise": self.ise,
            "itae": self.itae,
        }


@dataclass(frozen=True)
class InputMetrics:
    """Effort metrics of one wheel torque.

    ``energy`` = integral u^2 dt (N^2 m^2 s, trapezoidal); ``total_variation``
    = sum |u[k+1] - u[k]| over the output grid, or over every integrator step of a
    fixed-step run (N m), our chattering measure:
    a smooth torque varies little, a chattering one piles up variation (a
    lower bound of the true variation, resolved at the grid step);
    ``peak_abs`` = max |u| (N m); ``reversals_per_s`` = sign changes of the
    torque increment per second of run (see the module docstring).
    """

    input: str
    energy: float
    total_variation: float
    peak_abs: float
    reversals_per_s: float = 0.0

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict with stable keys."""
        return asdict(self)


def reversals_per_s(t: FloatArray, u: FloatArray, tol: float = REVERSAL_TOL_NM) -> float:
    """Sign changes of the increments of ``u`` (those with |du| > ``tol``) per second of ``t``."""
    du = np.diff(np.asarray(u, dtype=float))
    signs = np.sign(du[np.abs(du) > tol])
    flips = int(np.count_nonzero(signs[1:] != signs[:-1])) if signs.size > 1 else 0
    span = float(t[-1] - t[0])
    return flips / span if span > 0 else 0.0


@dataclass(frozen=True)
class SlidingMetrics:
    """Reaching phase of a sliding-mode run.

    ``boundary_layer`` = delta; ``initial_abs`` = |s(0)|; ``reaching_time_s`` = first
    sample time with |s| <= delta (``None``: never reached); ``max_abs_after_reaching``
    = max |s| from then on (``None`` if never reached); ``peak_abs`` = max |s| over the run.
    """

    boundary_layer: float
    initial_abs: float
    reaching_time_s: float | None
    max_abs_after_reaching: float | None
    peak_abs: float

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict with stable keys."""
        return asdict(self)


def sliding_metrics(t: FloatArray, s: FloatArray, boundary_layer: float) -> SlidingMetrics:
    """Reaching time and |s| after reaching of the sliding variables ``s`` (N x m) over ``t``."""
    norm = np.linalg.norm(np.asarray(s, dtype=float).reshape(len(t), -1), axis=1)
    inside = np.nonzero(norm <= boundary_layer)[0]
    if inside.size == 0:
        reach, after = None, None
    else:
        i = int(inside[0])
        reach, after = float(t[i] - t[0]), float(norm[i:].max())
    return SlidingMetrics(
        boundary_layer=float(boundary_layer),
        initial_abs=float(norm[0]),
        reaching_time_s=reach,
        max_abs_after_reaching=after,
        peak_abs=float(norm.max()),
    )


@dataclass(frozen=True)
class ControllerMetrics:
    """All metrics of one ``SimResult``: per state, per input, and totals over both wheels."""

    scenario: str
    plant: str
    controller: str
    duration_s: float
    dt_s: float
    states: dict[str, StateMetrics]
    inputs: dict[str, InputMetrics]
    control_energy: float
    chattering: float
    sliding_peak_abs: float
    sliding: SlidingMetrics | None = None
    reversals_per_s: float = 0.0

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict with stable keys (states and inputs keyed by name, in model order)."""
        return {
            "scenario": self.scenario,
            "plant": self.plant,
            "controller": self.controller,
            "duration_s": self.duration_s,
            "dt_s": self.dt_s,
            "states": {k: v.to_dict() for k, v in self.states.items()},
            "inputs": {k: v.to_dict() for k, v in self.inputs.items()},
            "control_energy": self.control_energy,
            "chattering": self.chattering,
            "sliding_peak_abs": self.sliding_peak_abs,
            "reversals_per_s": self.reversals_per_s,
            "sliding": None if self.sliding is None else self.sliding.to_dict(),
        }


def _trapz(y: FloatArray, t: FloatArray) -> float:
    """Trapezoidal integral (Appendix A2's ``intg``, for any grid)."""
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def state_metrics(t: FloatArray, x: FloatArray, ref: FloatArray, name: str = "", unit: str = "") -> StateMetrics:
    """Metrics of one state response ``x`` with reference ``ref`` over ``t`` (all 1-D, same length)."""
    e = np.abs(x - ref)
    view = step_view(t, x, ref)
    if isinstance(view, str):
        info, reason, start, amp = None, view, float(t[_step_index(ref)]), 0.0
    else:
        info = stepinfo(view.t_s, view.y, view.amplitude, 0.0)
        reason, start, amp = None, view.start_s, view.amplitude
    return StateMetrics(
        state=name,
        unit=unit,
        x0=float(x[0]),
        ref=float(ref[-1]),
        step_start_s=start,
        step_amplitude=amp,
        step=info,
        step_reason=reason,
        iae=_trapz(e, t),
        ise=_trapz(e * e, t),
        itae=_trapz(t * e, t),
    )


def evaluate(result: SimResult) -> ControllerMetrics:
    """Metrics of every state and input of ``result`` (see the module docstring for the conventions)."""
    t = result.t
    if len(t) < 2:
        raise ParameterError(f"{result.scenario}: need at least 2 samples to compute metrics, got {len(t)}")
    states = {
        name: state_metrics(t, result.x[:, i], result.x_ref[:, i], name, STATE_UNITS[i])
        for i, name in enumerate(STATE_NAMES)
    }
    inputs = {}
    fine = result.u_fine is not None and result.t_fine is not None and len(result.u_fine) > 1
    for j, name in enumerate(INPUT_NAMES):
        u = result.u[:, j]
        # Chattering at the integrator step when the run has it (fixed-step), else at the output grid.
        tc, uc = (result.t_fine, result.u_fine[:, j]) if fine else (t, u)  # type: ignore[index]
        inputs[name] = InputMetrics(
            input=name,
            energy=_trapz(uc * uc, tc),  # type: ignore[arg-type]
            total_variation=float(np.sum(np.abs(np.diff(uc)))),
            peak_abs=float(np.max(np.abs(uc))),
            reversals_per_s=reversals_per_s(tc, uc),  # type: ignore[arg-type]
        )
    return ControllerMetrics(
        scenario=result.scenario,
        plant=result.plant,
        controller=result.controller,
        duration_s=float(t[-1] - t[0]),
        dt_s=float(np.median(np.diff(t))),
        states=states,
        inputs=inputs,
        control_energy=sum(m.energy for m in inputs.values()),
        chattering=sum(m.total_variation for m in inputs.values()),
        sliding_peak_abs=float(np.max(np.abs(result.s))),
        sliding=None if result.boundary_layer is None else sliding_metrics(t, result.s, result.boundary_layer),
        reversals_per_s=max(m.reversals_per_s for m in inputs.values()),
    )
