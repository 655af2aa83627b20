"""Sampled-data closed loop: continuous plant, ZOH torque, a controller called once per sample on raw sensor ints.

The plant (``Plant.rhs`` physics: eq. 3.39 for the nonlinear preset, ``A x + B u``
for the linear one) plus the scenario's disturbances, as in
``twmr.sim.continuous``, is integrated with fixed-step RK4 (``substeps`` steps per
sample, each at most 1 ms) while the torque is held. The controller is any
callable ``RawInput -> (torque_left_nm, torque_right_nm)``: the float
reference (``FloatRawController``), the fixed-point twin
(``twmr.mirror.twin.TwinController``) or, in the HIL runner, CAN frames to the C
firmware. Deterministic: no adaptive steps, no wall clock.

Cost: the plant is hand-inlined scalar Python (no small numpy arrays), since
the HIL loop runs this inside a slow emulated guest. Parameter variation is
evaluated once per sample (at its midpoint): the thesis' variations are
slower than a second (L = 0.3 + 0.05 sin t moves 0.08 % of L in 5 ms).
Disturbances are evaluated at every RK4 stage time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from twmr.control.discrete import DiscreteDesign, FloatDiscreteController
from twmr.errors import ParameterError, SimulationDiverged
from twmr.sim.disturbances import Disturbance, Disturbances
from twmr.sim.plant import FloatArray, Params, Plant, variation_ratio
from twmr.sim.scenarios import Scenario
from twmr.sim.sensors import RawInput, SensorModel

#: The simulated robot has fallen when |tilt| exceeds this.
FALL_TILT_RAD = math.pi / 2
#: Longest RK4 substep.
MAX_SUBSTEP_S = 0.001

TorqueController = Callable[[RawInput], "Sequence[float] | FloatArray"]
State = tuple[float, float, float, float, float, float]
Rhs = Callable[[State, float, float, float, float, float], State]


@dataclass(frozen=True)
class SampledResult:
    """A sampled closed-loop run: per sample k at ``t[k] = k Ts``.

    ``x`` (N x 6) is the plant state the sensors saw, ``u`` (N x 2) the torque
    then held over ``[t_k, t_k + Ts)`` in N*m, ``x_ref`` (N x 6) the reference,
    ``raw`` (N x 9, int64) the raw controller input.
    """

    scenario: str
    plant: str
    controller: str
    ts_s: float
    t: FloatArray
    x: FloatArray
    u: FloatArray
    x_ref: FloatArray
    raw: np.ndarray

    @property
    def error(self) -> FloatArray:
        """x - x_ref per sample."""
        return self.x - self.x_ref


def iae(res: SampledResult) -> FloatArray:
    """Integral of |x_i - x_ref,i| over the run for each state (rectangle rule on the samples, ZOH-consistent)."""
    return np.abs(res.error).sum(axis=0) * res.ts_s


def _nonlinear_rhs(p: Params) -> Rhs:
    """Scalar eq. 3.39 (Appendix A1) with constants bound for parameters ``p``."""
    mw, mb, r, l, g = p.mw_kg, p.mb_kg, p.r_m, p.l_m, p.g_mps2  # noqa: E741 (L of Table 5.1)
    term1 = 2 * mw + mb
    mwr = mw * r
    mbl = mb * l
    g3 = 6.0 / ((mb + 9 * mw) * p.d_m * r)
    sin, cos = math.sin, math.cos

    def rhs(x: State, ul: float, ur: float, f1u: float, f2u: float, f3u: float) -> State:
        x1, x2 = x[0], x[1]
        s, c = sin(x1), cos(x1)
        a = mwr + mbl * c
        term2 = 0.75 * a * c - term1 * l
        inv = 1.0 / term2
        x2sq_s = x2 * x2 * s
        ss1 = 1.0 + s * s
        usum = ul + ur
        dx2 = (-0.75 * g * term1 * s + 0.75 * mbl * x2sq_s * c + (0.75 * term1 * ss1 / mbl + 0.75 * c / r) * usum) * inv
        dx4 = (0.75 * g * a * s - mbl * l * x2sq_s - (0.75 * a * ss1 / mbl - l / r) * usum) * inv
        return (x2, dx2 + f1u, x[3], dx4 + f2u, x[5], g3 * (ul - ur) + f3u)

    return rhs


def _linear_rhs(a: FloatArray, b: FloatArray) -> Rhs:
    """Scalar ``A x + B u`` over the non-zero entries only."""
    a_nz = [[(j, float(a[i, j])) for j in range(6) if a[i, j] != 0.0] for i in range(6)]
    b_nz = [(float(b[i, 0]), float(b[i, 1])) for i in range(6)]

    def rhs(x: State, ul: float, ur: float, f1u: float, f2u: float, f3u: float) -> State:
        out = [sum(v * x[j] for j, v in a_nz[i]) + b_nz[i][0] * ul + b_nz[i][1] * ur for i in range(6)]
        return (out[0], out[1] + f1u, out[2], out[3] + f2u, out[4], out[5] + f3u)

    return rhs


def _active(dist: Disturbance, method: str) -> bool:
    """Whether ``dist`` can contribute to ``method`` (``matched``/``unmatched``); False lets the loop skip it."""
    if isinstance(dist, Disturbances):
        return any(_active(p, method) for p in dist.parts)
    return getattr(type(dist), method) is not getattr(Disturbance, method)


class _PlantStepper:
    """Integrates the plant plus disturbances over one sample with held torque (fixed-step RK4)."""

    def __init__(self, plant: Plant, dist: Disturbance, ts_s: float, substeps: int) -> None:
        self.plant = plant
        self.dist = dist
        self.h = ts_s / substeps
        self.substeps = substeps
        self.varies = dist.varies_params
        self.has_m = _active(dist, "matched")
        self.has_u = _active(dist, "unmatched")
        self._rhs_nominal = self._rhs_for(plant.params)

    def _rhs_for(self, p: Params) -> Rhs:
        if self.plant.nonlinear:
            return _nonlinear_rhs(p)
        if p == self.plant.params:
            return _linear_rhs(self.plant.a, self.plant.b)
        ra, rb = variation_ratio(self.plant.params, p)
        return _linear_rhs(self.plant.a * ra, self.plant.b * rb)

    def _dist(self, t: float) -> tuple[float, float, float, float, float]:
        # Scalar fast path (Disturbance.matched2/unmatched3): the same values without numpy arrays.
        ml, mr = self.dist.matched2(t) if self.has_m else (0.0, 0.0)
        f1, f2, f3 = self.dist.unmatched3(t) if self.has_u else (0.0, 0.0, 0.0)
        return ml, mr, f1, f2, f3

    def advance(self, t0: float, x: State, ul: float, ur: float) -> State:
        """State after one sample from ``x`` at ``t0`` with torques (ul, ur) held."""
        h = self.h
        h2 = 0.5 * h
        h6 = h / 6.0
        has_d = self.has_m or self.has_u
        d0 = self._dist(t0) if has_d else (0.0, 0.0, 0.0, 0.0, 0.0)
        mid = t0 + 0.5 * self.substeps * h
        f = self._rhs_for(self.dist.params(mid, self.plant.params)) if self.varies else self._rhs_nominal
        for i in range(self.substeps):
            t = t0 + i * h
            dm = self._dist(t + h2) if has_d else d0
            d1 = self._dist(t + h) if has_d else d0
            k1 = f(x, ul + d0[0], ur + d0[1], d0[2], d0[3], d0[4])
            y = (
                x[0] + h2 * k1[0],
                x[1] + h2 * k1[1],
                x[2] + h2 * k1[2],
                x[3] + h2 * k1[3],
                x[4] + h2 * k1[4],
                x[5] + h2 * k1[5],
            )
            k2 = f(y, ul + dm[0], ur + dm[1], dm[2], dm[3], dm[4])
            y = (
                x[0] + h2 * k2[0],
                x[1] + h2 * k2[1],
                x[2] + h2 * k2[2],
                x[3] + h2 * k2[3],
                x[4] + h2 * k2[4],
                x[5] + h2 * k2[5],
            )
            k3 = f(y, ul + dm[0], ur + dm[1], dm[2], dm[3], dm[4])
            y = (
                x[0] + h * k3[0],
                x[1] + h * k3[1],
                x[2] + h * k3[2],
                x[3] + h * k3[3],
                x[4] + h * k3[4],
                x[5] + h * k3[5],
            )
            k4 = f(y, ul + d1[0], ur + d1[1], d1[2], d1[3], d1[4])
            x = (
                x[0] + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
                x[1] + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
                x[2] + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
                x[3] + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
                x[4] + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
                x[5] + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
            )
            d0 = d1
        return x


def substeps_for(ts_s: float) -> int:
    """The fewest RK4 substeps per sample keeping each at most ``MAX_SUBSTEP_S``."""
    return max(1, math.ceil(ts_s / MAX_SUBSTEP_S - 1e-9))


class SampledLoop:
    """A steppable sampled-data loop (the HIL runner drives ``sample``/``apply`` itself).

    ``sample()`` returns the raw input at the current time; ``apply(torque)``
    holds it over one sample and advances the plant.
    """

    def __init__(self, plant: Plant, scen: Scenario, ts_s: float, *, substeps: int | None = None) -> None:
        if not (math.isfinite(ts_s) and ts_s > 0):
            raise ParameterError(f"sample time must be positive, got {ts_s}")
        n_sub = substeps_for(ts_s) if substeps is None else int(substeps)
        if n_sub < 1 or ts_s / n_sub > MAX_SUBSTEP_S + 1e-12:
            raise ParameterError(
                f"{n_sub} substeps of Ts = {ts_s * 1e3:g} ms exceed the {MAX_SUBSTEP_S * 1e3:g} ms step"
            )
        self.plant = plant
        self.scen = scen
        self.ts_s = float(ts_s)
        self.sensors = SensorModel(plant.params.r_m, plant.params.d_m)
        self._stepper = _PlantStepper(plant, scen.disturbances, self.ts_s, n_sub)
        self._parts: dict[int, _PlantStepper] = {}  # steppers of partial samples (apply_segments)
        x0 = scen.x0_array
        self.x: State = (float(x0[0]), float(x0[1]), float(x0[2]), float(x0[3]), float(x0[4]), float(x0[5]))
        self.k = 0

    @property
    def t(self) -> float:
        """Current time, s."""
        return self.k * self.ts_s

    def sample(self) -> RawInput:
        """Raw sensor integers and setpoints at the current time."""
        pos, head = self.scen.setpoints.at(self.t)
        return self.sensors.measure(self.x, pos, head)

    def apply(self, torque_left_nm: float, torque_right_nm: float) -> None:
        """Hold the torques over one sample; raise SimulationDiverged if the robot falls."""
        self.x = self._stepper.advance(self.t, self.x, torque_left_nm, torque_right_nm)
        self._step_done()

    def apply_segments(self, segments: Sequence[tuple[float, float, float]]) -> None:
        """Advance one sample with a torque that changes within it.

        ``segments`` are (start offset s, torque left, right), the first at 0, offsets rising, each
        torque held until the next offset (the last until Ts). One segment is ``apply``.
        """
        if len(segments) == 1:
            self.apply(segments[0][1], segments[0][2])
            return
        t0, x = self.t, self.x
        for i, (off, ul, ur) in enumerate(segments):
            end = segments[i + 1][0] if i + 1 < len(segments) else self.ts_s
            if end - off > 1e-12:
                x = self._part_stepper(end - off).advance(t0 + off, x, ul, ur)
        self.x = x
        self._step_done()

    def _part_stepper(self, length_s: float) -> _PlantStepper:
        key = round(length_s * 1e9)
        st = self._parts.get(key)
        if st is None:
            st = self._parts[key] = _PlantStepper(self.plant, self.scen.disturbances, length_s, substeps_for(length_s))
        return st

    def _step_done(self) -> None:
        self.k += 1
        if not abs(self.x[0]) < FALL_TILT_RAD:
            raise SimulationDiverged(
                f"{self.scen.name} on {self.plant.name}: the robot fell (|tilt| > pi/2) at t = {self.t:.3f} s"
            )


def simulate_sampled(
    plant: Plant,
    scen: Scenario,
    controller: TorqueController,
    ts_s: float,
    *,
    substeps: int | None = None,
    duration_s: float | None = None,
    name: str = "controller",
) -> SampledResult:
    """Run ``scen`` with ``controller`` called once per sample on the sensor model's raw ints.

    Parameters
    ----------
    plant : the simulated plant (its nominal R and D also set the sensor geometry).
    scen : initial state, disturbances, setpoints, duration.
    controller : ``RawInput -> (torque_left_nm, torque_right_nm)``, called at t = 0, Ts, 2 Ts, ...
    ts_s : sample time.
    substeps : RK4 steps per sample (default: the fewest with each <= 1 ms).
    duration_s : override the scenario's duration.
    name : label stored in the result.

    Raises
    ------
    SimulationDiverged
        when the robot falls (|tilt| > pi/2).
    """
    loop = SampledLoop(plant, scen, ts_s, substeps=substeps)
    dur = scen.duration_s if duration_s is None else duration_s
    n = math.floor(dur / ts_s + 1e-9) + 1
    xs = np.empty((n, 6))
    us = np.empty((n, 2))
    refs = np.zeros((n, 6))
    raws: list[RawInput] = []
    for k in range(n):
        raw = loop.sample()
        u = controller(raw)
        ul, ur = float(u[0]), float(u[1])
        xs[k] = loop.x
        us[k, 0], us[k, 1] = ul, ur
        pos, head = scen.setpoints.at(loop.t)
        refs[k, 2], refs[k, 4] = pos, head
        raws.append(raw)
        if k + 1 < n:
            loop.apply(ul, ur)
    t = np.arange(n, dtype=np.float64) * float(ts_s)
    return SampledResult(scen.name, plant.name, name, float(ts_s), t, xs, us, refs, np.array(raws, dtype=np.int64))


class FloatRawController:
    """The float discrete OISMC (``FloatDiscreteController``) behind the raw-integer interface."""

    def __init__(self, dd: DiscreteDesign) -> None:
        self.ctrl = FloatDiscreteController(dd)
        p = dd.plant.params
        self.sensors = SensorModel(p.r_m, p.d_m)

    def reset(self) -> None:
        """Restart: the next call captures x(0)."""
        self.ctrl.reset()

    def __call__(self, raw: RawInput) -> FloatArray:
        return self.ctrl.step(self.sensors.decode_error_state(raw))
