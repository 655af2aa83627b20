"""What the mutation run of twmr.sim.metrics found unpinned: the serialised values (not only the keys), the
edges of the boundary layer and the bands, the refusals' messages, and which torque samples the effort uses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twmr.errors import ParameterError
from twmr.sim.continuous import SimResult
from twmr.sim.metrics import (
    StepInfo,
    evaluate,
    reversals_per_s,
    sliding_metrics,
    state_metrics,
    step_view,
    stepinfo,
)


def _result(t, x, u, *, s=None, x_ref=None, boundary_layer=None, t_fine=None, u_fine=None) -> SimResult:
    n = len(t)
    s = np.zeros((n, 2)) if s is None else s
    x_ref = np.zeros((n, 6)) if x_ref is None else x_ref
    return SimResult("hand", "none", "test", t, x, u, s, x_ref, boundary_layer, t_fine, u_fine)


def test_sliding_metrics_count_a_sample_on_the_boundary_as_inside_and_serialise_every_value() -> None:
    t = np.array([0.0, 0.5, 1.0, 1.5])
    s = np.array([[0.3, 0.4], [0.005, 0.0], [0.002, 0.0], [0.004, 0.0]])
    m = sliding_metrics(t + 2.0, s, 0.005)
    assert m.reaching_time_s == 0.5  # |s| = delta at t = 0.5 is inside the layer; times from t[0]
    assert m.max_abs_after_reaching == 0.005
    assert m.to_dict() == {
        "boundary_layer": 0.005,
        "initial_abs": pytest.approx(0.5),
        "reaching_time_s": 0.5,
        "max_abs_after_reaching": 0.005,
        "peak_abs": pytest.approx(0.5),
    }


def test_stepinfo_serialises_its_notes_as_a_list() -> None:
    t = np.linspace(0.0, 1.0, 11)
    info = stepinfo(t, 0.5 * t, 1.0)  # reaches only half the step
    assert info.notes == (
        "never reaches 90 % of the step: rise time and settling min/max undefined",
        "not settled within the 2 % band by the last sample",
    )
    assert info.to_dict()["notes"] == list(info.notes)
    assert (info.rise_time_s, info.settling_min, info.settling_max, info.settling_time_s) == (None, None, None, None)


def _run(n: int = 201, boundary_layer: float | None = 0.01) -> SimResult:
    t = np.linspace(0.0, 2.0, n)
    x = np.zeros((n, 6))
    x[:, 0] = 0.3 * np.exp(-3 * t)
    u = np.column_stack([np.sin(np.pi * t), 0.5 * np.ones(n)])
    s = np.column_stack([0.1 * np.exp(-5 * t), -0.2 * np.exp(-5 * t)])
    return _result(t, x, u, s=s, boundary_layer=boundary_layer)


def test_controller_metrics_serialise_their_values() -> None:
    m = evaluate(_run())
    d = m.to_dict()
    assert d["sliding"] == m.sliding.to_dict() and m.sliding is not None  # type: ignore[union-attr]
    assert d["sliding"]["boundary_layer"] == 0.01  # type: ignore[index]
    assert (d["scenario"], d["plant"], d["controller"]) == ("hand", "none", "test")
    assert d["duration_s"] == 2.0 and d["dt_s"] == pytest.approx(0.01)
    assert d["control_energy"] == m.control_energy == m.inputs["torque_left"].energy + m.inputs["torque_right"].energy
    assert d["chattering"] == m.chattering
    assert d["sliding_peak_abs"] == pytest.approx(0.2)
    assert d["reversals_per_s"] == m.reversals_per_s == max(v.reversals_per_s for v in m.inputs.values()) == 1.0
    assert d["inputs"]["torque_right"] == {  # type: ignore[index]
        "input": "torque_right",
        "energy": pytest.approx(0.5),
        "total_variation": 0.0,
        "peak_abs": 0.5,
        "reversals_per_s": 0.0,
    }
    tilt = d["states"]["tilt"]  # type: ignore[index]
    assert tilt["stepinfo"] == m.states["tilt"].step.to_dict()  # type: ignore[union-attr]
    assert (tilt["state"], tilt["unit"], tilt["x0"], tilt["ref"]) == ("tilt", "rad", 0.3, 0.0)
    assert (tilt["step_start_s"], tilt["step_amplitude"]) == (0.0, 0.3)
    assert (tilt["iae"], tilt["ise"], tilt["itae"]) == (
        m.states["tilt"].iae,
        m.states["tilt"].ise,
        m.states["tilt"].itae,
    )
    assert tilt["stepinfo_reason"] is None
    yaw = d["states"]["yaw"]  # type: ignore[index]
    assert yaw["stepinfo"] is None
    assert yaw["stepinfo_reason"] == "starts at its reference (x(0) = ref = 0): no step to characterise"
    assert evaluate(_run(boundary_layer=None)).to_dict()["sliding"] is None


def test_evaluate_needs_two_samples_and_names_the_scenario() -> None:
    with pytest.raises(ParameterError, match=r"^hand: need at least 2 samples to compute metrics, got 1$"):
        evaluate(_result(np.zeros(1), np.zeros((1, 6)), np.zeros((1, 2))))
    evaluate(_result(np.array([0.0, 1.0]), np.ones((2, 6)), np.zeros((2, 2))))


def test_the_effort_of_a_fixed_step_run_is_measured_at_the_integrator_step() -> None:
    # The output grid sees a flat torque; the integrator steps in between alternate: the fine samples count.
    t = np.linspace(0.0, 1.0, 3)
    t_fine = np.linspace(0.0, 1.0, 11)
    u_fine = np.column_stack([np.where(np.arange(11) % 2 == 0, 1.0, -1.0), np.zeros(11)])
    u = np.column_stack([np.ones(3), np.zeros(3)])
    r = _result(t, np.zeros((3, 6)), u, t_fine=t_fine, u_fine=u_fine)
    left = evaluate(r).inputs["torque_left"]
    assert left.total_variation == 20.0
    assert left.reversals_per_s == 9.0
    assert left.energy == pytest.approx(1.0)
    assert left.peak_abs == 1.0
    # Without the fine samples, or with only one, the output grid is used.
    coarse = evaluate(_result(t, np.zeros((3, 6)), u)).inputs["torque_left"]
    assert (coarse.total_variation, coarse.reversals_per_s) == (0.0, 0.0)
    one = evaluate(_result(t, np.zeros((3, 6)), u, t_fine=t_fine[:1], u_fine=u_fine[:1])).inputs["torque_left"]
    assert one.total_variation == 0.0
    assert one.energy == pytest.approx(1.0)  # a single fine sample is no grid: the output grid's 1 N m over 1 s
    assert evaluate(_result(t, np.zeros((3, 6)), u, u_fine=u_fine)).inputs["torque_left"].total_variation == 0.0
    two = evaluate(_result(t, np.zeros((3, 6)), u, t_fine=t_fine[:2], u_fine=u_fine[:2])).inputs["torque_left"]
    assert two.total_variation == 2.0  # two fine samples are a grid


def test_the_peak_torque_is_the_largest_magnitude_either_sign() -> None:
    t = np.linspace(0.0, 1.0, 5)
    u = np.column_stack([[0.0, -3.0, 1.0, 2.0, 0.0], np.zeros(5)])
    assert evaluate(_result(t, np.zeros((5, 6)), u)).inputs["torque_left"].peak_abs == 3.0


def test_dt_is_the_median_step_of_the_output_grid() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3, 1.0])
    assert evaluate(_result(t, np.zeros((5, 6)), np.zeros((5, 2)))).dt_s == pytest.approx(0.1)


def test_reversals_count_only_increments_above_the_tolerance_and_need_a_time_span() -> None:
    t = np.linspace(0.0, 1.0, 5)
    u = np.array([0.0, 1.0, 0.0, 1.0, 0.0])
    assert reversals_per_s(t, u) == 3.0
    assert reversals_per_s(t, u, tol=1.0) == 0.0  # |du| = 1 is not above 1
    assert reversals_per_s(t, u, tol=0.999) == 3.0
    assert reversals_per_s(np.zeros(5), u) == 0.0
    assert reversals_per_s(t, [0.0, 1.0, 1.0, 1.0, 0.0]) == 1.0  # one rise, one fall: one reversal
    assert reversals_per_s(t[:2], [0.0, 1.0]) == 0.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t": [[0.0, 1.0]], "y": [[0.0, 1.0]]}, r"^stepinfo needs two 1-D arrays of equal length >= 2, got \(1, 2\)"),
        ({"t": [0.0, 1.0], "y": [0.0, math.inf]}, r"^stepinfo needs finite samples$"),
        ({"t": [0.0, math.nan], "y": [0.0, 1.0]}, r"^stepinfo needs finite samples$"),
        ({"t": [0.0, 1.0, 0.5], "y": [0.0, 1.0, 1.0]}, r"^stepinfo needs strictly increasing times$"),
        ({"settling_threshold": 0.0}, r"^settling threshold must be in \(0, 1\), got 0\.0$"),
        ({"settling_threshold": 1.0}, r"^settling threshold must be in \(0, 1\), got 1\.0$"),
        ({"rise_limits": (0.5, 0.5)}, r"^rise limits must satisfy 0 <= low < high <= 1, got \(0\.5, 0\.5\)$"),
        ({"rise_limits": (-0.1, 0.9)}, r"^rise limits must satisfy 0 <= low < high <= 1, got \(-0\.1, 0\.9\)$"),
        ({"rise_limits": (0.1, 1.1)}, r"^rise limits must satisfy 0 <= low < high <= 1, got \(0\.1, 1\.1\)$"),
        (
            {"yfinal": math.inf},
            r"^stepinfo needs yfinal != yinit \(got yfinal = inf, yinit = 0\.0\): there is no step$",
        ),
        ({"yinit": math.nan}, r"^stepinfo needs yfinal != yinit \(got yfinal = 1\.0, yinit = nan\): there is no step$"),
        ({"yfinal": 0.0}, r"^stepinfo needs yfinal != yinit \(got yfinal = 0\.0, yinit = 0\.0\): there is no step$"),
    ],
)
def test_stepinfo_refuses_bad_input_saying_what_is_wrong(kwargs, message: str) -> None:
    args = {"t": [0.0, 0.5, 1.0], "y": [0.0, 1.0, 1.0], "yfinal": 1.0, **kwargs}
    with pytest.raises(ParameterError, match=message):
        stepinfo(**args)


def test_the_rise_limits_and_the_band_are_inclusive_edges() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 0.5, 1.0, 1.0])
    info = stepinfo(t, y, 1.0, rise_limits=(0.0, 1.0))
    assert info.rise_time_s == 2.0  # from the first sample (at 0 %) to the first at 100 %
    assert (info.settling_min, info.settling_max) == (1.0, 1.0)
    # Levels reached exactly on a sample are taken there (no interpolation past it).
    assert stepinfo(t, y, 1.0, rise_limits=(0.5, 1.0)).rise_time_s == 1.0
    # A response already inside the band at its first sample settles at once: settling time 0.
    inside = stepinfo(t, np.array([0.99, 1.0, 1.01, 1.0]), 1.0, yinit=0.0)
    assert inside.settling_time_s == 0.0 and inside.transient_time_s is not None
    # An error exactly on the band is inside it (a 25 % band: exact in binary).
    on_band = stepinfo(t, np.array([0.0, 1.0, 0.75, 1.0]), 1.0, settling_threshold=0.25)
    assert on_band.settling_time_s == pytest.approx(0.75)
    assert stepinfo(t, np.array([0.0, 1.0, 0.7, 1.0]), 1.0, settling_threshold=0.25).settling_time_s > 2.0


def test_settling_is_interpolated_where_the_error_crosses_the_band_and_options_reach_it() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 0.7, 0.94, 1.0])
    # err = 1, 0.3, 0.06, 0 against the 10 % band 0.1: crossing between t = 1 and 2 at 1 + 0.2/0.24.
    info = stepinfo(t, y, 1.0, settling_threshold=0.1)
    assert info.settling_time_s == pytest.approx(1.0 + 0.2 / 0.24)
    # The default 2 % band 0.02 is crossed between t = 2 and 3, at 2 + 0.04/0.06.
    assert stepinfo(t, y, 1.0).settling_time_s == pytest.approx(2.0 + 0.04 / 0.06)
    # Rise: 10 % at 1/7 s, 90 % at 1 + 0.2/0.24 s.
    assert stepinfo(t, y, 1.0).rise_time_s == pytest.approx(1.0 + 0.2 / 0.24 - 0.1 / 0.7)
    # Settling min/max are read from the first sample at or past 90 % on.
    assert (stepinfo(t, y, 1.0).settling_min, stepinfo(t, y, 1.0).settling_max) == (0.94, 1.0)


def test_stepinfo_takes_the_last_sample_as_the_final_value_by_default() -> None:
    t = np.array([0.0, 1.0, 2.0])
    assert stepinfo(t, [0.0, 3.0, 2.0]).yfinal == 2.0
    assert stepinfo(t, [0.0, 3.0, 2.0]).overshoot_pct == pytest.approx(50.0)


def test_peak_and_peak_time_are_measured_from_yinit_at_the_first_largest_sample() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    info = stepinfo(t + 5.0, [1.0, 3.0, 2.0, 3.0, 2.0], 2.0, 1.0)
    assert (info.peak, info.peak_time_s) == (2.0, 1.0)
    assert (info.yinit, info.yfinal) == (1.0, 2.0)
    assert info.overshoot_pct == pytest.approx(100.0)
    assert info.undershoot_pct == 0.0
    under = stepinfo(t, [0.0, -0.5, 1.0, 1.0, 1.0], 1.0)
    assert under.undershoot_pct == pytest.approx(50.0)
    assert under.overshoot_pct == 0.0


def test_the_step_view_names_when_the_reference_changes_too_late_or_not_at_all() -> None:
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([0.5, 0.5, 0.5])
    assert step_view(t, x, np.array([0.0, 0.0, 2.0])) == (
        "the reference changes at the last sample: no step to characterise"
    )
    assert step_view(t, x, np.array([0.0, 0.5, 0.5])) == (
        "starts at its reference (x(1 s) = ref = 0.5): no step to characterise"
    )
    # An amplitude within 1e-9 of a large reference counts as none; relative to max(1, |ref|).
    big = np.full(3, 1e6)
    assert isinstance(step_view(t, big + 1e-4, big), str)
    assert not isinstance(step_view(t, np.full(3, 1e-8), np.zeros(3)), str)


def test_the_step_view_of_a_fall_is_a_rise_from_the_reference_change() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    x = np.array([0.0, 2.0, 1.5, 1.1])
    ref = np.array([0.0, 1.0, 1.0, 1.0])
    v = step_view(t, x, ref)
    assert not isinstance(v, str)
    assert (v.direction, v.amplitude, v.start_s, v.x_start, v.ref) == (-1.0, 1.0, 1.0, 2.0, 1.0)
    np.testing.assert_allclose(v.t_s, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(v.y, [0.0, 0.5, 0.9])
    m = state_metrics(t, x, ref, "tilt", "rad")
    assert (m.step_start_s, m.step_amplitude, m.x0, m.ref) == (1.0, 1.0, 0.0, 1.0)
    assert m.step is not None and m.step.yfinal == 1.0 and m.step.yinit == 0.0
    none = state_metrics(t, np.zeros(4), np.zeros(4))
    assert (none.step, none.step_start_s, none.step_amplitude) == (None, 0.0, 0.0)
    assert (none.state, none.unit) == ("", "")


def test_integral_indices_weight_the_error_by_time() -> None:
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([1.0, -1.0, 1.0])
    m = state_metrics(t, x, np.zeros(3))
    assert (m.iae, m.ise) == (2.0, 2.0)
    assert m.itae == pytest.approx(0.5 * (0 + 1) + 0.5 * (1 + 2))


def test_a_step_info_dict_carries_every_field() -> None:
    info = StepInfo(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, ("a",))
    assert info.to_dict() == {
        "rise_time_s": 1.0,
        "settling_time_s": 2.0,
        "transient_time_s": 3.0,
        "settling_min": 4.0,
        "settling_max": 5.0,
        "overshoot_pct": 6.0,
        "undershoot_pct": 7.0,
        "peak": 8.0,
        "peak_time_s": 9.0,
        "yinit": 10.0,
        "yfinal": 11.0,
        "notes": ["a"],
    }


def test_the_step_view_reads_the_final_reference_and_its_no_step_edge() -> None:
    t = np.array([0.0, 1.0, 2.0])
    # The reference in force at the end is the last sample's, even where x met the one before it.
    assert step_view(t, np.full(3, 0.5), np.array([0.5, 0.5, 2.0])) == (
        "the reference changes at the last sample: no step to characterise"
    )
    # |ref - x| exactly 1e-9 (x max(1, |ref|)) is no step; 1.5e-9 is one.
    assert isinstance(step_view(t, np.zeros(3), np.full(3, 1e-9)), str)
    assert not isinstance(step_view(t, np.zeros(3), np.full(3, 1.5e-9)), str)


def test_reversals_take_the_torque_as_float_and_time_from_the_first_sample() -> None:
    t = np.linspace(0.0, 1.0, 3)
    # Unsigned samples must not wrap in the difference: 0 -> 1 -> 0 is one reversal.
    assert reversals_per_s(t, np.array([0, 1, 0], dtype=np.uint8)) == 1.0
    assert reversals_per_s(t + 10.0, np.array([0.0, 1.0, 0.0])) == 1.0


def test_the_error_is_measured_against_the_reference_and_the_final_reference_is_reported() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    x = np.array([2.0, 0.0, 2.0, 2.0])
    ref = np.array([1.0, 1.0, 1.0, 1.0])
    m = state_metrics(t, x, ref)
    assert m.iae == 3.0 and m.ise == 3.0
    moving = state_metrics(t, x, np.array([0.0, 0.5, 0.7, 1.0]))
    assert moving.ref == 1.0


def test_a_response_that_starts_past_90_percent_reads_its_settling_band_from_the_first_sample() -> None:
    t = np.array([0.0, 1.0, 2.0])
    info = stepinfo(t, [0.95, 1.0, 1.0], 1.0)
    assert info.rise_time_s == 0.0
    assert (info.settling_min, info.settling_max) == (0.95, 1.0)


def test_a_reference_change_two_samples_before_the_end_still_gives_a_step() -> None:
    v = step_view(np.array([0.0, 1.0, 2.0]), np.array([0.0, 0.0, 0.5]), np.array([0.0, 1.0, 1.0]))
    assert not isinstance(v, str)
    np.testing.assert_allclose(v.y, [0.0, 0.5])


def test_the_duration_is_measured_from_the_first_sample() -> None:
    t = np.array([1.0, 2.0, 3.5])
    assert evaluate(_result(t, np.ones((3, 6)), np.zeros((3, 2)))).duration_s == 2.5
