"""Metrics against hand-computed signals and MATLAB's documented stepinfo results."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from scipy.optimize import brentq

from twmr.errors import ParameterError
from twmr.sim.continuous import SimResult
from twmr.sim.metrics import evaluate, reversals_per_s, sliding_metrics, state_metrics, step_view, stepinfo


def _grid(t_end: float, n: int = 20001) -> np.ndarray:
    return np.linspace(0.0, t_end, n)


def test_first_order_step_has_the_textbook_rise_and_settling_times() -> None:
    tau = 0.5
    t = _grid(10.0)
    info = stepinfo(t, 1 - np.exp(-t / tau), 1.0)
    # 10 % at -tau ln 0.9, 90 % at -tau ln 0.1: rise = tau ln 9; 2 % band from -tau ln 0.02 on.
    assert info.rise_time_s == pytest.approx(tau * math.log(9.0), abs=1e-6)
    assert info.settling_time_s == pytest.approx(-tau * math.log(0.02), abs=1e-6)
    assert info.transient_time_s == pytest.approx(info.settling_time_s)
    assert info.overshoot_pct == 0.0
    assert info.undershoot_pct == 0.0
    assert info.peak == pytest.approx(1 - math.exp(-20.0))
    assert info.peak_time_s == pytest.approx(10.0)
    assert info.settling_min == pytest.approx(0.9, abs=1e-3)
    assert info.notes == ()


def test_second_order_underdamped_step_has_the_known_overshoot_and_peak() -> None:
    zeta, wn = 0.3, 4.0
    wd = wn * math.sqrt(1 - zeta**2)

    def y_of(t: np.ndarray | float) -> np.ndarray | float:
        return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))

    t = _grid(8.0, 80001)
    info = stepinfo(t, y_of(t), 1.0)
    overshoot = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert info.overshoot_pct == pytest.approx(overshoot, abs=1e-4)
    assert info.peak == pytest.approx(1 + overshoot / 100, abs=1e-6)
    assert info.peak_time_s == pytest.approx(math.pi / wd, abs=1e-4)
    assert info.undershoot_pct == 0.0
    # Settling: the last instant |y - 1| crosses 0.02, found by a root finder on the exact response.
    err = np.abs(y_of(t) - 1.0)
    j = int(np.nonzero(err > 0.02)[0][-1])
    exact = brentq(lambda s: abs(float(y_of(s)) - 1.0) - 0.02, t[j], t[j + 1])
    assert info.settling_time_s == pytest.approx(exact, abs=1e-6)
    # Rise: exact 10 % and 90 % crossings of the first rise.
    t10 = brentq(lambda s: float(y_of(s)) - 0.1, 0.0, math.pi / wd)
    t90 = brentq(lambda s: float(y_of(s)) - 0.9, 0.0, math.pi / wd)
    assert info.rise_time_s == pytest.approx(t90 - t10, abs=1e-6)
    # Once risen, the response swings between the first undershoot of the final value and the peak.
    assert info.settling_max == pytest.approx(info.peak)
    assert info.settling_min is not None and info.settling_min < 1.0


def test_ramp_with_the_last_sample_as_final_value() -> None:
    t = _grid(10.0, 1001)
    info = stepinfo(t, t.copy())  # MATLAB's stepinfo(y, t): yfinal = y(end) = 10, yinit = 0
    assert info.yfinal == 10.0
    assert info.rise_time_s == pytest.approx(8.0)  # from 1 to 9
    assert info.settling_time_s == pytest.approx(9.8)  # |t - 10| <= 0.2
    assert info.transient_time_s == pytest.approx(9.8)  # the largest error is the step itself
    assert info.overshoot_pct == 0.0
    assert (info.peak, info.peak_time_s) == (10.0, 10.0)


def test_a_constant_signal_that_never_moves_never_rises_nor_settles() -> None:
    t = _grid(5.0, 501)
    info = stepinfo(t, np.zeros_like(t), 1.0)
    assert info.rise_time_s is None and info.settling_time_s is None and info.transient_time_s is None
    assert info.settling_min is None and info.settling_max is None
    assert (info.overshoot_pct, info.undershoot_pct, info.peak, info.peak_time_s) == (0.0, 0.0, 0.0, 0.0)
    assert any("never reaches 90" in n for n in info.notes)
    assert any("not settled" in n for n in info.notes)


def test_a_constant_signal_already_at_its_final_value_is_settled_at_once() -> None:
    t = _grid(5.0, 501)
    info = stepinfo(t, np.full_like(t, 2.0), 2.0)
    assert info.rise_time_s == 0.0
    assert info.settling_time_s == 0.0
    assert info.overshoot_pct == 0.0
    assert info.peak == 2.0 and info.peak_time_s == 0.0


def test_no_step_is_an_error() -> None:
    t = _grid(1.0, 11)
    with pytest.raises(ParameterError, match="no step"):
        stepinfo(t, np.zeros_like(t), 0.0)
    with pytest.raises(ParameterError, match="no step"):
        stepinfo(t, np.zeros_like(t))  # last sample 0 = yinit


@pytest.mark.parametrize(
    ("t", "y", "match"),
    [
        ([0.0], [1.0], "length >= 2"),
        ([0.0, 1.0], [1.0], "equal length"),
        ([0.0, 0.0, 1.0], [0.0, 1.0, 1.0], "increasing"),
        ([0.0, 1.0], [0.0, math.nan], "finite"),
    ],
)
def test_malformed_samples_are_rejected(t: list[float], y: list[float], match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        stepinfo(t, y, 1.0)


def test_negative_step_is_measured_on_its_normalised_response() -> None:
    t = _grid(10.0)
    pos = stepinfo(t, 1 - np.exp(-t), 1.0)
    neg = stepinfo(t, -(1 - np.exp(-t)), -1.0)
    assert neg.rise_time_s == pytest.approx(pos.rise_time_s)
    assert neg.settling_time_s == pytest.approx(pos.settling_time_s)
    assert neg.overshoot_pct == 0.0 and neg.undershoot_pct == 0.0
    assert neg.peak == pytest.approx(pos.peak)  # |y - yinit|


def test_undershoot_of_a_response_that_first_goes_the_wrong_way() -> None:
    # y = 1 - e^-t (1 + 3t): y'(t) = e^-t (3t - 2), minimum at t = 2/3 of 1 - 3 e^(-2/3).
    t = _grid(20.0, 40001)
    info = stepinfo(t, 1 - np.exp(-t) * (1 + 3 * t), 1.0)
    assert info.undershoot_pct == pytest.approx(-100 * (1 - 3 * math.exp(-2 / 3)), abs=1e-4)
    assert info.overshoot_pct == 0.0


def test_times_are_relative_to_the_first_sample() -> None:
    t = _grid(10.0)
    a = stepinfo(t, 1 - np.exp(-t), 1.0)
    b = stepinfo(t + 5.0, 1 - np.exp(-t), 1.0)
    assert b.rise_time_s == pytest.approx(a.rise_time_s)
    assert b.settling_time_s == pytest.approx(a.settling_time_s)
    assert b.peak_time_s == pytest.approx(a.peak_time_s)


def test_transient_time_uses_the_largest_error_when_the_response_starts_away_from_yinit() -> None:
    # Starts at -0.3 below yinit = 0 and settles at 0.2 (the thesis' yaw numbers, Table 5.4, look like this).
    t = _grid(10.0)
    y = 0.2 - 0.5 * np.exp(-t)
    info = stepinfo(t, y, 0.2, 0.0)
    assert info.peak == pytest.approx(0.3) and info.peak_time_s == 0.0
    assert info.undershoot_pct == pytest.approx(150.0)
    assert info.settling_time_s == pytest.approx(math.log(0.5 / (0.02 * 0.2)), abs=1e-5)
    assert info.transient_time_s == pytest.approx(math.log(0.5 / (0.02 * 0.5)), abs=1e-5)
    assert info.transient_time_s < info.settling_time_s


@pytest.mark.parametrize(
    ("num", "den", "t_end", "matlab"),
    [
        # MATLAB documentation, "Numeric Values of Time-Domain System Characteristics": H = tf([8 18 32],[1 6 14 24]).
        (
            [8, 18, 32],
            [1, 6, 14, 24],
            10.0,
            {"rise": 0.2087, "settling": 3.4972, "min": 1.1956, "max": 1.6871, "os": 26.5302, "tp": 0.5987},
        ),
        # MATLAB stepinfo reference page: sys = tf([1 5 5],[1 1.65 5 6.5 2]).
        (
            [1, 5, 5],
            [1, 1.65, 5, 6.5, 2],
            80.0,
            {"rise": 3.8456, "settling": 27.9762, "min": 2.0689, "max": 2.6873, "os": 7.4915, "tp": 8.0530},
        ),
    ],
)
def test_agrees_with_matlab_documented_stepinfo(
    num: list[float], den: list[float], t_end: float, matlab: dict[str, float]
) -> None:
    t, y = signal.step((num, den), T=np.linspace(0.0, t_end, 200001))
    info = stepinfo(t, y, num[-1] / den[-1])
    # MATLAB samples its own (coarser) step response: times agree to a few ms, the flat peak's time less.
    assert info.rise_time_s == pytest.approx(matlab["rise"], abs=5e-3)
    assert info.settling_time_s == pytest.approx(matlab["settling"], abs=5e-3)
    assert info.transient_time_s == pytest.approx(matlab["settling"], abs=5e-3)
    assert info.settling_min == pytest.approx(matlab["min"], abs=1e-3)
    assert info.settling_max == pytest.approx(matlab["max"], abs=1e-3)
    assert info.overshoot_pct == pytest.approx(matlab["os"], abs=0.05)
    assert info.peak_time_s == pytest.approx(matlab["tp"], abs=0.05)
    assert info.undershoot_pct == 0.0


def test_step_view_reproduces_appendix_a2_for_the_case_3_initial_state() -> None:
    t = _grid(5.0, 501)
    x0 = {"tilt": 0.3, "position": 1.0, "yaw": -0.2}
    x = {k: v * np.exp(-t) for k, v in x0.items()}
    zero = np.zeros_like(t)
    appendix_a2 = {"tilt": -x["tilt"] + 0.3, "position": -x["position"] + 1.0, "yaw": x["yaw"] + 0.2}
    for k in x0:
        view = step_view(t, x[k], zero)
        assert not isinstance(view, str)
        np.testing.assert_allclose(view.y, appendix_a2[k], atol=1e-15)
        assert view.amplitude == pytest.approx(abs(x0[k]))
        assert view.start_s == 0.0


def test_a_state_starting_at_its_reference_has_no_stepinfo_but_has_iae() -> None:
    t = _grid(2.0, 2001)
    x = 0.1 * np.sin(math.pi * t)  # starts at 0 = ref, wanders and comes back
    sm = state_metrics(t, x, np.zeros_like(t), "tilt_rate", "rad/s")
    assert sm.step is None
    assert sm.step_reason is not None and "starts at its reference" in sm.step_reason
    assert sm.iae == pytest.approx(2 * 0.1 * 2 / math.pi, rel=1e-6)  # two arches of 0.1 sin(pi t)
    assert sm.to_dict()["stepinfo"] is None


def test_integral_indices_of_an_exponential_decay() -> None:
    t = _grid(5.0, 50001)
    x0, T = 0.4, 5.0
    sm = state_metrics(t, x0 * np.exp(-t), np.zeros_like(t))
    assert sm.iae == pytest.approx(x0 * (1 - math.exp(-T)), rel=1e-7)
    assert sm.ise == pytest.approx(x0**2 / 2 * (1 - math.exp(-2 * T)), rel=1e-7)
    assert sm.itae == pytest.approx(x0 * (1 - (1 + T) * math.exp(-T)), rel=1e-7)
    assert sm.step is not None and sm.step.yfinal == pytest.approx(x0)


def test_setpoint_step_is_measured_from_the_reference_change() -> None:
    t = _grid(10.0, 1001)
    ref = np.where(t >= 1.0, 1.0, 0.0)
    x = np.where(t >= 1.0, 1 - np.exp(-(t - 1.0)), 0.0)
    sm = state_metrics(t, x, ref, "position", "m")
    assert sm.step_start_s == pytest.approx(1.0)
    assert sm.step is not None
    assert sm.step.rise_time_s == pytest.approx(math.log(9.0), abs=1e-3)
    assert sm.step.settling_time_s == pytest.approx(-math.log(0.02), abs=1e-3)


def _result(t: np.ndarray, x: np.ndarray, u: np.ndarray) -> SimResult:
    n = len(t)
    return SimResult("hand", "none", "test", t, x, u, np.zeros((n, 2)), np.zeros((n, 6)))


def test_evaluate_computes_control_energy_and_total_variation() -> None:
    t = np.linspace(0.0, 2 * math.pi, 20001)
    x = np.zeros((len(t), 6))
    x[:, 0] = 0.3 * np.exp(-t)
    x[:, 2] = 1.0 * np.exp(-2 * t)
    square = np.ones_like(t)
    for k in (1, 2, 3, 4, 5):  # five switches of size 2 (a chattering torque)
        square[t >= k * math.pi / 3] *= -1.0
    u = np.column_stack([np.sin(t), square])
    m = evaluate(_result(t, x, u))
    left, right = m.inputs["torque_left"], m.inputs["torque_right"]
    assert left.energy == pytest.approx(math.pi, rel=1e-6)  # integral of sin^2 over one period
    assert left.total_variation == pytest.approx(4.0, rel=1e-6)
    assert right.energy == pytest.approx(2 * math.pi, rel=1e-6)
    assert right.total_variation == pytest.approx(2.0 * 5, abs=1e-9)
    assert m.control_energy == pytest.approx(left.energy + right.energy)
    assert m.chattering == pytest.approx(left.total_variation + right.total_variation)
    assert m.states["tilt"].step is not None and m.states["yaw"].step is None
    assert m.states["position"].iae == pytest.approx(0.5 * (1 - math.exp(-4 * math.pi)), rel=1e-6)


def test_metrics_serialise_with_stable_keys() -> None:
    t = np.linspace(0.0, 3.0, 301)
    x = np.zeros((len(t), 6))
    x[:, 0] = 0.3 * np.exp(-3 * t)
    d = evaluate(_result(t, x, np.zeros((len(t), 2)))).to_dict()
    assert set(d) == {
        "scenario",
        "plant",
        "controller",
        "duration_s",
        "dt_s",
        "states",
        "inputs",
        "control_energy",
        "chattering",
        "sliding_peak_abs",
        "reversals_per_s",
        "sliding",
    }
    assert list(d["states"]) == ["tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate"]  # type: ignore[call-overload]
    tilt = d["states"]["tilt"]  # type: ignore[index]
    assert set(tilt) == {
        "state",
        "unit",
        "x0",
        "ref",
        "step_start_s",
        "step_amplitude",
        "stepinfo",
        "stepinfo_reason",
        "iae",
        "ise",
        "itae",
    }
    assert set(tilt["stepinfo"]) == {
        "rise_time_s",
        "settling_time_s",
        "transient_time_s",
        "settling_min",
        "settling_max",
        "overshoot_pct",
        "undershoot_pct",
        "peak",
        "peak_time_s",
        "yinit",
        "yfinal",
        "notes",
    }


def test_reversals_per_second_counts_direction_changes_of_the_torque() -> None:
    t = np.linspace(0.0, 2.0, 201)
    # A square wave flipping every sample: 200 increments of alternating sign -> 199 reversals in 2 s.
    u = np.where(np.arange(201) % 2 == 0, 1.0, -1.0)
    assert reversals_per_s(t, u) == pytest.approx(199 / 2.0)
    # A monotone ramp never reverses; a flat torque with solver noise below the tolerance neither.
    assert reversals_per_s(t, t.copy()) == 0.0
    assert reversals_per_s(t, 1e-9 * np.sin(50 * t)) == 0.0
    # One sine period has two extrema.
    assert reversals_per_s(t, np.sin(np.pi * t)) == pytest.approx(2 / 2.0)


def test_sliding_metrics_reaching_time_is_the_first_entry_into_the_boundary_layer() -> None:
    t = np.linspace(0.0, 1.0, 101)
    s = np.column_stack((0.1 * np.exp(-10 * t), np.zeros_like(t)))
    m = sliding_metrics(t, s, 0.005)
    # 0.1 exp(-10 t) <= 0.005 first at t >= ln(20)/10 = 0.2996 -> sample 0.30.
    assert m.reaching_time_s == pytest.approx(0.30)
    assert m.initial_abs == pytest.approx(0.1)
    assert m.max_abs_after_reaching == pytest.approx(0.1 * np.exp(-3.0))
    never = sliding_metrics(t, np.ones((101, 2)), 0.005)
    assert never.reaching_time_s is None and never.max_abs_after_reaching is None
    assert sliding_metrics(t, np.zeros((101, 2)), 0.005).reaching_time_s == 0.0
