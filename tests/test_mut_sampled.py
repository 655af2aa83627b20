"""What the mutation run of twmr.sim.sampled found unpinned: the result's labels, time axis and references, the
IAE's units, the substeps a caller asks for, the last sample (no step after it), and partial-sample steppers
of different lengths within one sample."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from scipy.linalg import expm

from twmr.control.discrete import discrete_design
from twmr.errors import ParameterError, SimulationDiverged
from twmr.sim.disturbances import Disturbance, Disturbances, MatchedSinusoid, Setpoints
from twmr.sim.plant import FloatArray, Params, Plant, plant, variation_ratio
from twmr.sim.sampled import MAX_SUBSTEP_S, FloatRawController, SampledLoop, SampledResult, iae, simulate_sampled
from twmr.sim.scenarios import Scenario
from twmr.sim.sensors import RawInput

LINEAR = plant("thesis-eq-5.1")
NONLINEAR = plant("table-5.1")
TS = 0.005
X0 = (0.02, -0.1, 0.03, 0.2, -0.01, 0.05)


def _scen(x0: tuple[float, ...] = X0, duration_s: float = 0.05, setpoints: Setpoints | None = None) -> Scenario:
    return Scenario("mut-sampled", "mutation test", "tests/test_mut_sampled.py", x0, duration_s,
                    setpoints=setpoints or Setpoints())  # fmt: skip


def _zero(raw: RawInput) -> tuple[float, float]:
    return 0.0, 0.0


def test_iae_is_the_rectangle_rule_in_seconds() -> None:
    t = np.arange(3, dtype=np.float64) * 0.01
    x = np.zeros((3, 6))
    x[:, 0] = [1.0, -2.0, 3.0]
    ref = np.zeros((3, 6))
    ref[:, 2] = [0.5, 0.5, 0.5]
    res = SampledResult("s", "p", "c", 0.01, t, x, np.zeros((3, 2)), ref, np.zeros((3, 9), dtype=np.int64))
    np.testing.assert_allclose(iae(res), [0.06, 0.0, 0.015, 0.0, 0.0, 0.0], rtol=1e-12)


def test_the_result_names_its_scenario_plant_and_controller_and_samples_at_k_ts() -> None:
    scen = _scen()
    res = simulate_sampled(LINEAR, scen, _zero, TS)
    assert (res.scenario, res.plant, res.controller) == ("mut-sampled", LINEAR.name, "controller")
    assert simulate_sampled(LINEAR, scen, _zero, TS, name="twin").controller == "twin"
    assert len(res.t) == 11
    np.testing.assert_allclose(res.t, np.arange(11) * TS, rtol=0, atol=1e-15)
    assert res.t.dtype == np.float64


def test_the_reference_columns_are_the_setpoints_in_force_at_each_sample() -> None:
    sp = Setpoints(((0.02, 0.4, -0.3),))  # from the fifth sample on
    res = simulate_sampled(LINEAR, _scen(setpoints=sp), _zero, TS)
    want = np.zeros((11, 6))
    want[4:, 2], want[4:, 4] = 0.4, -0.3
    np.testing.assert_array_equal(res.x_ref, want)


def test_the_substeps_asked_for_are_used_and_checked() -> None:
    with pytest.raises(ParameterError, match="substeps"):
        simulate_sampled(LINEAR, _scen(), _zero, TS, substeps=4)  # 1.25 ms each: over the 1 ms step
    fine = simulate_sampled(NONLINEAR, _scen(), _zero, TS, substeps=10)
    loop = SampledLoop(NONLINEAR, _scen(), TS, substeps=10)
    for _ in range(10):
        loop.apply(0.0, 0.0)
    np.testing.assert_array_equal(fine.x[-1], loop.x)
    default = simulate_sampled(NONLINEAR, _scen(), _zero, TS)
    assert not np.array_equal(default.x[-1], fine.x[-1])  # 5 and 10 substeps differ in the last bits


def test_no_step_is_taken_after_the_last_sample() -> None:
    # The robot falls between the last two samples of a long run: a run that ends one sample earlier
    # must not step the plant past its last sample (and so must not see the fall).
    tilted = (1.2, 0.5, 0.0, 0.0, 0.0, 0.0)
    loop = SampledLoop(NONLINEAR, _scen(tilted, 10.0), TS)
    with pytest.raises(SimulationDiverged):
        while True:
            loop.apply(0.0, 0.0)
    k_fall = loop.k  # the apply that reached sample k_fall saw |tilt| > pi/2
    res = simulate_sampled(NONLINEAR, _scen(tilted, (k_fall - 1) * TS), _zero, TS)
    assert len(res.t) == k_fall
    assert abs(res.x[-1, 0]) < np.pi / 2
    with pytest.raises(SimulationDiverged):
        simulate_sampled(NONLINEAR, _scen(tilted, k_fall * TS), _zero, TS)


def test_pieces_of_different_lengths_within_a_sample_each_get_their_own_step() -> None:
    # The same torque in a 2 ms and a 3 ms piece is the whole sample's step (five 1 ms RK4 steps either way).
    whole = SampledLoop(NONLINEAR, _scen(), TS)
    whole.apply(0.3, -0.2)
    parts = SampledLoop(NONLINEAR, _scen(), TS)
    parts.apply_segments([(0.0, 0.3, -0.2), (0.002, 0.3, -0.2)])
    np.testing.assert_allclose(parts.x, whole.x, rtol=1e-12, atol=1e-14)
    again = SampledLoop(NONLINEAR, _scen(), TS)
    again.apply_segments([(0.0, 0.3, -0.2), (0.003, 0.3, -0.2)])  # 3 ms then 2 ms: the cached steppers swap
    np.testing.assert_allclose(again.x, whole.x, rtol=1e-12, atol=1e-14)


@dataclass(frozen=True)
class _FixedLength(Disturbance):
    """Parameters varied to a fixed L (and the times asked recorded): a linear preset's A, B scale by the ratio."""

    l_m: float = 0.45
    asked: list[float] = field(default_factory=list)

    def params(self, t: float, base: Params) -> Params:
        self.asked.append(t)
        return replace(base, l_m=self.l_m)

    @property
    def varies_params(self) -> bool:
        return True

    def describe(self) -> str:
        return "fixed L (test)"


def test_parameters_are_evaluated_once_per_sample_at_its_midpoint() -> None:
    dist = _FixedLength()
    loop = SampledLoop(NONLINEAR, dataclasses.replace(_scen(), disturbances=Disturbances(parts=(dist,))), TS)
    for _ in range(3):
        loop.apply(0.0, 0.0)
    np.testing.assert_allclose(dist.asked, [TS / 2, 1.5 * TS, 2.5 * TS], rtol=0, atol=1e-15)


def test_a_linear_preset_under_parameter_variation_integrates_the_scaled_a_and_b() -> None:
    dist = _FixedLength()
    scen = dataclasses.replace(_scen(), disturbances=Disturbances(parts=(dist,)))
    loop = SampledLoop(LINEAR, scen, TS)
    u = np.array([0.4, -0.1])
    loop.apply(float(u[0]), float(u[1]))
    ra, rb = variation_ratio(LINEAR.params, replace(LINEAR.params, l_m=dist.l_m))
    a, b = LINEAR.a * ra, LINEAR.b * rb
    m = np.zeros((8, 8))
    m[:6, :6], m[:6, 6:] = a, b
    want = (expm(m * TS) @ np.concatenate([X0, u]))[:6]
    np.testing.assert_allclose(loop.x, want, rtol=0, atol=1e-10)
    nominal = SampledLoop(LINEAR, _scen(), TS)
    nominal.apply(float(u[0]), float(u[1]))
    assert np.abs(np.array(nominal.x) - want).max() > 1e-6  # the variation matters at this size


@pytest.mark.parametrize("ts", [0.0, -0.005, math.nan, math.inf])
def test_a_sample_time_that_is_not_positive_and_finite_is_refused_by_name(ts: float) -> None:
    with pytest.raises(ParameterError, match=r"^sample time must be positive, got "):
        SampledLoop(LINEAR, _scen(), ts)


def test_substeps_longer_than_1_ms_are_refused_and_exactly_1_ms_is_not() -> None:
    with pytest.raises(ParameterError, match=r"^4 substeps of Ts = 5 ms exceed the 1 ms step$"):
        SampledLoop(LINEAR, _scen(), TS, substeps=4)
    with pytest.raises(ParameterError, match=r"^0 substeps"):
        SampledLoop(LINEAR, _scen(), TS, substeps=0)
    assert SampledLoop(LINEAR, _scen(), TS, substeps=5)._stepper.substeps == 5
    assert SampledLoop(LINEAR, _scen(), 0.002, substeps=2)._stepper.h == pytest.approx(0.001)
    assert SampledLoop(LINEAR, _scen(), 0.001, substeps=1)._stepper.substeps == 1
    assert SampledLoop(LINEAR, _scen(), 0.001)._stepper.substeps == 1  # the default at Ts = 1 ms
    # A rounding's worth over (1 ps) is still one substep of 1 ms.
    assert SampledLoop(LINEAR, _scen(), MAX_SUBSTEP_S + 1e-12, substeps=1)._stepper.substeps == 1


def test_the_float_controller_restarts_on_reset() -> None:
    dd = discrete_design(LINEAR, TS)
    raw = SampledLoop(LINEAR, _scen(), TS).sample()
    ctrl = FloatRawController(dd)
    first = np.array(ctrl(raw))
    ctrl(SampledLoop(LINEAR, _scen((0.1, 0.0, 0.0, 0.0, 0.0, 0.0)), TS).sample())
    ctrl.reset()
    np.testing.assert_array_equal(ctrl(raw), first)


@dataclass(frozen=True)
class _ConstantUnmatched(Disturbance):
    """A constant f_u alone (no matched part): the exact response is an expm."""

    f: tuple[float, float, float] = (0.1, -0.2, 0.05)

    def unmatched(self, t: float) -> FloatArray:
        return np.array(self.f)

    def unmatched3(self, t: float) -> tuple[float, float, float]:
        return self.f

    def describe(self) -> str:
        return "constant f_u (test)"


def _with(*parts: Disturbance) -> Scenario:
    return dataclasses.replace(_scen(), disturbances=Disturbances(parts=parts))


def test_a_matched_disturbance_alone_acts_as_the_same_torque() -> None:
    xi = MatchedSinusoid(amp_left=0.3, amp_right=-0.2, omega_rps=0.0, phase_left=math.pi / 2, phase_right=math.pi / 2)
    assert xi.matched2(0.37) == (0.3, -0.2)
    disturbed = SampledLoop(LINEAR, _with(xi), TS)
    torqued = SampledLoop(LINEAR, _scen(), TS)
    for _ in range(3):
        disturbed.apply(0.0, 0.0)
        torqued.apply(0.3, -0.2)
    assert disturbed.x == torqued.x


def test_an_unmatched_disturbance_alone_acts_on_its_rows_and_no_torque_is_added() -> None:
    dist = _ConstantUnmatched()
    loop = SampledLoop(LINEAR, _with(dist), TS)
    loop.apply(0.0, 0.0)
    m = np.zeros((7, 7))
    m[:6, :6] = LINEAR.a
    m[[1, 3, 5], 6] = dist.f
    want = (expm(m * TS) @ np.array([*X0, 1.0]))[:6]
    np.testing.assert_allclose(loop.x, want, rtol=0, atol=1e-11)


def test_three_pieces_within_a_sample_each_act_until_the_next() -> None:
    whole = SampledLoop(NONLINEAR, _scen(), TS)
    whole.apply(0.3, -0.2)
    parts = SampledLoop(NONLINEAR, _scen(), TS)
    parts.apply_segments([(0.0, 0.3, -0.2), (0.001, 0.3, -0.2), (0.003, 0.3, -0.2)])
    np.testing.assert_allclose(parts.x, whole.x, rtol=1e-12, atol=1e-14)


def test_a_piece_of_one_picosecond_is_dropped() -> None:
    # Offsets that differ by rounding only (1e-12 s) hold no torque of their own, however large.
    # At the start (a piece of exactly 1e-12 s) and mid-sample (5e-13 s).
    states = []
    for first, mid in ((1e6, 0.0), (0.0, 1e6), (0.0, 0.0)):
        loop = SampledLoop(LINEAR, _scen(), TS)
        loop.apply_segments([(0.0, first, -first), (1e-12, 0.3, -0.2), (0.002, mid, mid), (0.002 + 5e-13, 0.1, 0.1)])
        states.append(loop.x)
    assert states[0] == states[1] == states[2]


def test_the_raw_input_carries_the_setpoint_in_force_at_the_sample() -> None:
    sp = Setpoints(((0.02, 0.4, -0.3),))
    loop = SampledLoop(LINEAR, _scen(setpoints=sp), TS)
    before = loop.sample()
    for _ in range(4):
        loop.apply(0.0, 0.0)
    after = loop.sample()
    assert (before.position_ref_raw, before.heading_ref_raw) == (0, 0)
    assert after.position_ref_raw > 0 > after.heading_ref_raw


def test_every_rk4_stage_uses_every_state_of_a_full_linear_plant() -> None:
    # The presets' right-hand sides ignore position and yaw (no column of A for them), so a stage that
    # propagated those two wrongly would not show there; a linear plant with a full A shows every stage.
    rng = np.random.default_rng(5)
    a = rng.normal(0.0, 3.0, (6, 6))
    custom = Plant("full-a", "linear, every entry of A non-zero (test)", False, LINEAR.params, a, LINEAR.b)
    loop = SampledLoop(custom, _scen(), TS)
    u = np.array([0.4, -0.1])
    loop.apply(float(u[0]), float(u[1]))
    m = np.zeros((8, 8))
    m[:6, :6], m[:6, 6:] = a, LINEAR.b
    want = (expm(m * TS) @ np.concatenate([X0, u]))[:6]
    np.testing.assert_allclose(loop.x, want, rtol=0, atol=1e-11)


def test_a_tilt_of_exactly_pi_over_2_is_a_fall() -> None:
    frozen = Plant("still", "linear, A = B = 0: the state stays put (test)", False, LINEAR.params,
                   np.zeros((6, 6)), np.zeros((6, 2)))  # fmt: skip
    for tilt, falls in ((math.pi / 2, True), (-math.pi / 2, True), (math.nextafter(math.pi / 2, 0.0), False)):
        loop = SampledLoop(frozen, _scen((tilt, 0.0, 0.0, 0.0, 0.0, 0.0)), TS)
        if falls:
            with pytest.raises(SimulationDiverged, match=r"fell \(\|tilt\| > pi/2\) at t = 0\.005 s"):
                loop.apply(0.0, 0.0)
        else:
            loop.apply(0.0, 0.0)
            assert loop.x[0] == tilt
