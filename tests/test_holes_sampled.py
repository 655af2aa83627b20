"""The sampled plant's integrator and its zero-order hold, against exact answers.

* **Forced response:** on the linear preset ``x' = A x + B (u + xi(t)) + E f(t)``
  with sinusoidal xi and f the exact state is ``expm`` of the system
  augmented with the oscillators; RK4 (h = 1 ms) must agree to 1e-9.
* **Convergence order:** on the nonlinear preset with the thesis'
  time-varying disturbances (f_u has cos t^2), halving the RK4 step divides
  the error by about 2^4 = 16 (a wrong stage time or weight gives 2 or 4).
* **ZOH:** a torque pulse u[k0] acts exactly over [t_k0, t_k0 + Ts): zero
  state up to t_k0, then Gamma(Ts) u, then Phi^j Gamma u; one sample late, or
  half a sample, is off by the whole response. Within a period, a torque
  piece starting at Ts/2 (a delayed frame) acts from exactly Ts/2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.linalg import expm

from twmr.hil.host import Actuator
from twmr.sim.disturbances import Disturbance, Disturbances, MatchedSinusoid, ThesisUnmatched
from twmr.sim.plant import FloatArray, plant
from twmr.sim.sampled import SampledLoop, simulate_sampled
from twmr.sim.scenarios import Scenario
from twmr.sim.sensors import RawInput

LINEAR = plant("thesis-eq-5.1")
NONLINEAR = plant("table-5.1")
#: Rows of dx/dt that f_u = (f1, f2, f3) enters: tilt rate, velocity, yaw rate.
UNMATCHED_ROWS = (1, 3, 5)


@dataclass(frozen=True)
class SinusoidUnmatched(Disturbance):
    """f_u = (amp sin(w1 t), -amp cos(w2 t), amp sin(w3 t)): sinusoids, so the exact response is an expm."""

    amp: float = 0.05
    w: tuple[float, float, float] = (2.0, 5.0, 4.0)

    def unmatched(self, t: float) -> FloatArray:
        return np.array(self.unmatched3(t))

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        a, (w1, w2, w3) = self.amp, self.w
        return a * math.sin(w1 * t), -a * math.cos(w2 * t), a * math.sin(w3 * t)

    def describe(self) -> str:
        return "sinusoidal f_u (test)"


XI = MatchedSinusoid(amp_left=0.05, amp_right=0.08, omega_rps=3.0, phase_left=0.0, phase_right=-math.pi / 2)
FU = SinusoidUnmatched()


def _scen(x0: tuple[float, ...], *parts: Disturbance, duration_s: float = 1.0) -> Scenario:
    return Scenario("holes-test", "integrator test", "tests/test_holes_sampled.py", x0, duration_s,
                    Disturbances(parts=tuple(parts)))  # fmt: skip


def _exact_forced(x0: FloatArray, u: tuple[float, float], t_s: float, t0_s: float = 0.0) -> FloatArray:
    """x(t0 + t) from x(t0) = x0 of the linear preset under constant u, XI and FU (augmented system's expm).

    Augmented state: x (6), one (cos w t, sin w t) pair per frequency, and a constant 1 carrying u.
    """
    a, b = LINEAR.a, LINEAR.b
    freqs = [XI.omega_rps, *FU.w]
    n = 6 + 2 * len(freqs) + 1
    m = np.zeros((n, n))
    m[:6, :6] = a
    one = n - 1
    m[:6, one] = b @ np.asarray(u)

    def osc(i: int) -> tuple[int, int]:
        return 6 + 2 * i, 7 + 2 * i  # indices of cos, sin

    for i, w in enumerate(freqs):
        c, s = osc(i)
        m[c, s], m[s, c] = -w, w
    # xi_left = aL sin(wt + pL) = aL (sin wt cos pL + cos wt sin pL), the same for the right wheel.
    c, s = osc(0)
    for col, amp, ph in ((0, XI.amp_left, XI.phase_left), (1, XI.amp_right, XI.phase_right)):
        m[:6, s] += b[:, col] * amp * math.cos(ph)
        m[:6, c] += b[:, col] * amp * math.sin(ph)
    # f1 = amp sin(w1 t), f2 = -amp cos(w2 t), f3 = amp sin(w3 t).
    for j, (row, kind, sign) in enumerate(zip(UNMATCHED_ROWS, ("sin", "cos", "sin"), (1, -1, 1), strict=True)):
        c, s = osc(1 + j)
        m[row, s if kind == "sin" else c] += sign * FU.amp
    z0 = np.zeros(n)
    z0[:6] = x0
    for i, w in enumerate(freqs):
        z0[osc(i)[0]], z0[osc(i)[1]] = math.cos(w * t0_s), math.sin(w * t0_s)
    z0[one] = 1.0
    return (expm(m * t_s) @ z0)[:6]


def _run(loop: SampledLoop, n: int, u: tuple[float, float]) -> FloatArray:
    for _ in range(n):
        loop.apply(*u)
    return np.array(loop.x)


X0 = (0.02, -0.05, 0.1, 0.05, -0.03, 0.02)


def test_rk4_matches_the_exact_forced_response_of_the_linear_plant() -> None:
    ts, n, u = 0.005, 100, (0.3, -0.2)  # 0.5 s, 5 RK4 steps of 1 ms per sample
    got = _run(SampledLoop(LINEAR, _scen(X0, XI, FU), ts), n, u)
    want = _exact_forced(np.array(X0), u, n * ts)
    assert np.abs(want).max() > 0.1  # the forcing moved the state: the comparison is not of two zeros
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_the_forced_response_sees_the_disturbance_at_its_own_time() -> None:
    # The same run started at t = 0 vs. the disturbance's phase shifted by one sample: the exact answer
    # tells them apart by far more than the integrator's error (the test above would catch a time shift).
    ts, n, u = 0.005, 100, (0.3, -0.2)
    want = _exact_forced(np.array(X0), u, n * ts)
    shifted = Disturbances(parts=(MatchedSinusoid(0.05, 0.08, 3.0, 3.0 * ts, -math.pi / 2 + 3.0 * ts), FU))
    got = _run(SampledLoop(LINEAR, _scen(X0, *shifted.parts), ts), n, u)
    assert np.abs(got - want).max() > 1e-6


def _final_state(substeps: int, ts: float, n: int) -> FloatArray:
    scen = _scen((0.01, 0.0, 0.0, 0.0, 0.0, 0.0), MatchedSinusoid(), ThesisUnmatched(amplitude=0.5))
    return _run(SampledLoop(NONLINEAR, scen, ts, substeps=substeps), n, (0.2, 0.1))


def test_halving_the_rk4_step_divides_the_error_by_about_16() -> None:
    ts, n = 0.004, 100  # 0.4 s: the upright plant is unstable (8.7 1/s), the tilt stays well below the limit
    ref = _final_state(64, ts, n)  # h = 62.5 us
    e1 = np.abs(_final_state(4, ts, n) - ref).max()  # h = 1 ms
    e2 = np.abs(_final_state(8, ts, n) - ref).max()  # h = 0.5 ms
    e4 = np.abs(_final_state(16, ts, n) - ref).max()  # h = 0.25 ms
    assert e1 > 1e-13, "the errors must stand above rounding for the ratio to mean anything"
    assert 12.0 < e1 / e2 < 20.0, (e1, e2, e1 / e2)
    assert 12.0 < e2 / e4 < 20.0, (e2, e4, e2 / e4)


# ---------------------------------------------------------------- zero-order hold ----
def _phi_gamma(t_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact ZOH discretisation of the linear preset over ``t_s``: x+ = Phi x + Gamma u."""
    m = np.zeros((8, 8))
    m[:6, :6], m[:6, 6:] = LINEAR.a, LINEAR.b
    e = expm(m * t_s)
    return e[:6, :6], e[:6, 6:]


TS = 0.005
K0 = 10
PULSE = np.array([0.5, 0.2])


def _pulse_run(k_pulse: int) -> FloatArray:
    k = [0]

    def controller(raw: RawInput) -> tuple[float, float]:
        u = (float(PULSE[0]), float(PULSE[1])) if k[0] == k_pulse else (0.0, 0.0)
        k[0] += 1
        return u

    res = simulate_sampled(LINEAR, _scen((0.0,) * 6, duration_s=0.2), controller, TS)
    np.testing.assert_array_equal(res.u[k_pulse], PULSE)  # the result says the pulse was u[k_pulse]
    return res.x


def _pulse_response(n: int, k_pulse: int) -> FloatArray:
    phi, gamma = _phi_gamma(TS)
    x = np.zeros((n, 6))
    for k in range(k_pulse + 1, n):
        x[k] = gamma @ PULSE if k == k_pulse + 1 else phi @ x[k - 1]
    return x


def test_a_torque_pulse_acts_exactly_over_its_own_sample() -> None:
    x = _pulse_run(K0)
    want = _pulse_response(len(x), K0)
    assert not np.any(x[: K0 + 1])  # nothing before t_k0 + Ts: the pulse starts at t_k0, no earlier
    assert np.abs(want[K0 + 1]).max() > 1e-4
    np.testing.assert_allclose(x, want, rtol=1e-8, atol=1e-15)


def test_the_pulse_response_tells_one_sample_late_and_half_a_sample_apart() -> None:
    # What the test above would see from a hold one sample late, or half a sample late: far off its bound.
    x = _pulse_run(K0)
    late = _pulse_response(len(x), K0 + 1)
    assert np.abs(x - late).max() > 1e3 * 1e-8 * np.abs(x).max()
    _, gamma_h = _phi_gamma(TS / 2)
    half = gamma_h @ PULSE  # the state at t_k0 + Ts had the pulse acted over [t_k0 + Ts/2, t_k0 + Ts) only
    assert np.abs(x[K0 + 1] - half).max() > 0.1 * np.abs(x[K0 + 1]).max()


def test_a_torque_piece_from_half_a_period_acts_from_exactly_there() -> None:
    # A TorqueCommand that arrives at t_k + Ts/2 (a delayed frame): the actuator's pieces, integrated by the
    # plant, act from exactly Ts/2 (the torque held before it is zero), with the disturbance at its own time.
    act = Actuator(TS)
    act.begin()
    act.take(K0 * TS + TS / 2, 128, 51)  # raw 2^-8 N*m: 0.5 and 0.19921875 N*m
    segs = act.segments(K0 * TS)
    assert segs == [(0.0, 0.0, 0.0), (pytest.approx(TS / 2, abs=1e-15), 0.5, 51 / 256)]
    loop = SampledLoop(LINEAR, _scen(X0, XI, FU), TS)
    loop.k = K0
    loop.apply_segments(segs)
    t0 = K0 * TS
    mid = _exact_forced(np.array(X0), (0.0, 0.0), TS / 2, t0)
    want = _exact_forced(mid, (0.5, 51 / 256), TS / 2, t0 + TS / 2)
    np.testing.assert_allclose(loop.x, want, rtol=0, atol=1e-12)
    assert np.abs(want - _exact_forced(np.array(X0), (0.5, 51 / 256), TS, t0)).max() > 1e-7  # the piece matters
