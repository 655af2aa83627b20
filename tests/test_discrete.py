"""Discrete OISMC: ZOH, dlqr weights, pole mapping, the discrete integral surface, sensors, sampled-data loop."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import control
import numpy as np
import pytest

from twmr.control.design import design
from twmr.control.discrete import (
    FloatDiscreteController,
    discrete_design,
    discretise,
    sampled_lqr_weights,
    zoh,
)
from twmr.errors import DesignError, ParameterError, SimulationDiverged
from twmr.sim.plant import plant
from twmr.sim.sampled import FloatRawController, SampledLoop, iae, simulate_sampled, substeps_for
from twmr.sim.scenarios import SCENARIOS
from twmr.sim.sensors import ENC_LSB_RAD, INT16_MAX, INT16_MIN, RawInput, SensorModel

TS = 0.005


@pytest.fixture(scope="module")
def dd():  # type: ignore[no-untyped-def]
    return discrete_design(plant("table-5.1"), TS, torque_limit_nm=60.0)


def test_zoh_matches_python_control_c2d() -> None:
    p = plant("table-5.1")
    phi, gam = zoh(p.a, p.b, TS)
    ref = control.c2d(control.ss(p.a, p.b, np.eye(6), np.zeros((6, 2))), TS, method="zoh")
    np.testing.assert_allclose(phi, ref.A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(gam, ref.B, rtol=1e-12, atol=1e-14)


def test_sampled_cost_weights_tend_to_q_ts_and_r_ts_for_short_holds() -> None:
    p = plant("table-5.1")
    q, r = np.diag([10.0, 1, 20, 1, 5, 1]), np.diag([2.0, 2.0])
    qd, rd, nd = sampled_lqr_weights(p.a, p.b, q, r, 1e-4)
    np.testing.assert_allclose(qd / 1e-4, q, rtol=1e-2, atol=1e-2)
    np.testing.assert_allclose(rd / 1e-4, r, rtol=1e-3, atol=1e-6)
    assert np.abs(nd).max() < 1e-3 * 1e-4


def test_discrete_lqr_approaches_the_continuous_gain_as_ts_shrinks() -> None:
    p = plant("table-5.1")
    kc = design(p, sliding=False).k
    err = {
        ts: np.abs(discrete_design(p, ts, sliding=False).k - kc).max() / np.abs(kc).max() for ts in (0.001, 0.01, 0.02)
    }
    assert err[0.001] < 0.01
    assert err[0.001] < err[0.01] < err[0.02]


def test_euler_weights_are_dlqr_of_the_unscaled_q_and_r() -> None:
    p = plant("table-5.1")
    d = discrete_design(p, TS, lqr_weights="euler", sliding=False)
    kd, _, _ = control.dlqr(d.phi, d.gam, np.diag([10.0, 1, 20, 1, 5, 1]), np.diag([2.0, 2.0]))
    np.testing.assert_allclose(d.k, kd, rtol=1e-8)


def test_discrete_placement_puts_exp_p_ts() -> None:
    p = plant("table-5.1")
    d = discrete_design(p, TS, nominal="place", sliding=False)
    cont_poles = (-6, -4.5, -1.5 + 0.25j, -1.5 - 0.25j, -3 + 0.5j, -3 - 0.5j)
    want = sorted((np.exp(complex(c) * TS) for c in cont_poles), key=lambda z: (z.real, z.imag))
    got = sorted(d.closed_loop_eigenvalues(), key=lambda z: (z.real, z.imag))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_g_gam_is_ts_times_identity_to_third_order(dd) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_allclose(dd.g_gam, TS * np.eye(2), atol=TS**3 * 100)
    np.testing.assert_allclose(dd.m, np.eye(2), atol=1e-3)


def test_sampled_eta_limit_is_where_the_reaching_gain_reaches_two(dd) -> None:  # type: ignore[no-untyped-def]
    """At eta = the limit the linearised contraction factor is exactly 2; it is delta (2/Ts - k)."""
    limit = dd.sampled_eta_limit()
    d = dd.cont
    assert limit == pytest.approx(d.delta * (2.0 / TS - d.k_s), rel=1e-3)
    at_limit = replace(dd, cont=replace(d, eta=limit))
    assert at_limit.reaching_gain() == pytest.approx(2.0, rel=1e-12)
    below = replace(dd, cont=replace(d, eta=0.9 * limit))
    assert below.reaching_gain() < 2.0


def test_position_and_yaw_columns_of_g_and_g_phi_are_exactly_zero(dd) -> None:  # type: ignore[no-untyped-def]
    for col in (2, 4):
        assert not dd.g[:, col].any()
        assert not dd.g_phi[:, col].any()


def test_sample_time_outside_1_to_20_ms_is_refused() -> None:
    for ts in (0.0005, 0.021, math.nan):
        with pytest.raises(ParameterError, match="1-20 ms"):
            discrete_design(plant("table-5.1"), ts)


def test_emulated_fast_poles_at_20_ms_are_refused_as_unstable() -> None:
    fast = (-120.0, -110.0, -100.0, -90.0, -80.0, -70.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cont = design(plant("table-5.1"), nominal="place", poles=fast)
    with pytest.raises(DesignError, match=r"unstable at Ts = 20 ms: max \|eig"):
        discretise(cont, 0.02, method="emulated", poles=fast)


def _linear_loop(dd, d_matched: np.ndarray, steps: int, x0: np.ndarray):  # type: ignore[no-untyped-def]
    """The discrete model x+ = Phi x + Gam (u + d) in closed loop with the float controller (no limit)."""
    c = FloatDiscreteController(dd)
    x = x0.copy()
    s_hist, us_hist = [], []
    for _ in range(steps):
        u = c.step(x)
        s_hist.append(c.s.copy())
        us_hist.append(c.u_s.copy())
        x = dd.phi @ x + dd.gam @ (u + d_matched)
    return np.array(s_hist), np.array(us_hist), x


def test_surface_starts_at_zero_and_moves_by_g_gam_times_switching_plus_matched_disturbance() -> None:
    dd = discrete_design(plant("thesis-eq-5.1"), TS)
    d = np.array([0.4, -0.3])
    s, us, _ = _linear_loop(dd, d, 200, np.array([0.2, 0, 0.5, 0, -0.1, 0]))
    assert np.all(s[0] == 0.0)
    # s_{k+1} - s_k = G Gam (u_s,k + d) exactly on the discrete model.
    np.testing.assert_allclose(s[1:] - s[:-1], (us[:-1] + d) @ dd.g_gam.T, atol=1e-12)


def test_switching_term_rejects_a_matched_disturbance() -> None:
    dd = discrete_design(plant("thesis-eq-5.1"), TS)
    d = np.array([0.4, -0.3])
    s, us, x = _linear_loop(dd, d, 4000, np.zeros(6))
    # u_s settles to -d: the state returns to the origin as without the disturbance...
    np.testing.assert_allclose(us[-1], -d, atol=1e-6)
    assert np.abs(x).max() < 1e-4
    # ...and s holds what eta phi + k s needs for that: |s| <= |d| / k.
    assert np.linalg.norm(s[-1]) <= np.linalg.norm(d) / 3.0


def test_disturbance_estimate_recovers_the_previous_disturbance() -> None:
    dd = discrete_design(plant("thesis-eq-5.1"), TS, disturbance_estimate=True)
    d = np.array([0.4, -0.3])
    c = FloatDiscreteController(dd)
    x = np.zeros(6)
    for _ in range(3):
        u = c.step(x)
        x = dd.phi @ x + dd.gam @ (u + d)
    s_prev, us_prev = c.s.copy(), c.u_s.copy()
    c.step(x)
    d_hat = np.linalg.inv(dd.g_gam) @ (c.s - s_prev) - us_prev
    np.testing.assert_allclose(d_hat, d, atol=1e-9)


def test_setpoint_change_moves_u_e_but_not_s(dd) -> None:  # type: ignore[no-untyped-def]
    a, b = FloatDiscreteController(dd), FloatDiscreteController(dd)
    e = np.array([0.1, 0.2, 0.3, 0.1, 0.2, 0.1])
    a.step(e)
    b.step(e)
    e2 = e * 0.9
    shifted = e2 + np.array([0, 0, 1.0, 0, 0.5, 0])  # same plant state, new position / heading reference
    a.step(e2)
    b.step(shifted)
    np.testing.assert_array_equal(a.s, b.s)
    assert not np.allclose(a.u_e, b.u_e)


# ---------------------------------------------------------------- sensors ----
def test_sensor_model_decodes_back_to_the_state_within_one_lsb() -> None:
    sm = SensorModel(0.2, 0.6)
    x = np.array([0.31, -1.7, 2.5, 0.8, -0.6, 1.3])
    raw = sm.measure(x, 1.0, 0.25)
    e = sm.decode_error_state(raw)
    want = x - np.array([0, 0, 1.0, 0, 0.25, 0])
    tol = np.array(
        [2**-13, 2**-10, 0.2 * ENC_LSB_RAD + 0.2 * 2**-13 + 2**-10, 0.2 * 2**-9 + 0.2 * 2**-10, 1e-3, 2**-10]
    )
    assert np.all(np.abs(e - want) <= tol), (e - want, tol)


def test_encoders_measure_wheel_angle_relative_to_the_chassis() -> None:
    raw = SensorModel(0.2, 0.6).measure((0.5, 0, 0, 0, 0, 0), 0.0, 0.0)
    assert raw.enc_left_raw == raw.enc_right_raw == round(-0.5 / ENC_LSB_RAD)
    assert raw.speed_left_raw == 0
    raw = SensorModel(0.2, 0.6).measure((0, 0, 0, 0, 0.3, 0), 0.0, 0.0)
    assert raw.enc_left_raw == -raw.enc_right_raw > 0  # positive yaw: left wheel ahead


def test_sensor_values_round_half_up_and_saturate() -> None:
    sm = SensorModel(0.2, 0.6)
    # Symmetric: -32768 / INT32_MIN are the DBC's "invalid" and never produced.
    assert sm.measure((100.0, -100.0, 0, 0, 0, -1e9), 0.0, 0.0)[:3] == (INT16_MAX, -INT16_MAX, -INT16_MAX)
    assert INT16_MIN not in sm.measure((-100.0, -1e3, -1e9, -1e9, -1e9, -1e9), -1e12, -100.0)
    assert -(2**31) not in sm.measure((0, 0, -1e12, 0, 0, 0), -1e12, 0.0)
    assert sm.measure((2.5 * 2**-13, 0, 0, 0, 0, 0), 0, 0).pitch_raw == 3
    assert sm.measure((-2.5 * 2**-13, 0, 0, 0, 0, 0), 0, 0).pitch_raw == -2
    raw = sm.measure((0, 0, 1e12, 0, 0, 0), 1e12, 0.0)
    assert raw.enc_left_raw == 2**31 - 1 and raw.position_ref_raw == 2**31 - 1


# ---------------------------------------------------------------- sampled loop ----
def test_substeps_keep_each_rk4_step_at_most_1_ms() -> None:
    assert substeps_for(0.005) == 5
    assert substeps_for(0.0015) == 2
    assert substeps_for(0.001) == 1


def test_sampled_loop_is_deterministic_and_balances_case_1(dd) -> None:  # type: ignore[no-untyped-def]
    sc = SCENARIOS["case1-tilt-position"]
    runs = [simulate_sampled(dd.plant, sc, FloatRawController(dd), TS, duration_s=6.0) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].x, runs[1].x)
    np.testing.assert_array_equal(runs[0].raw, runs[1].raw)
    assert np.abs(runs[0].x[-1]).max() < 0.05
    assert iae(runs[0]).shape == (6,)
    # Each stored raw row is the sensor model's reading of the state stored beside it (with the setpoints).
    sm = SensorModel(dd.plant.params.r_m, dd.plant.params.d_m)
    for k in (0, 1, len(runs[0].t) // 2, len(runs[0].t) - 1):
        want = sm.measure(runs[0].x[k], *sc.setpoints.at(float(runs[0].t[k])))
        assert RawInput(*runs[0].raw[k].tolist()) == want, k


def test_sampled_loop_matches_the_continuous_simulator_closely(dd) -> None:  # type: ignore[no-untyped-def]
    from twmr.sim.continuous import simulate

    sc = SCENARIOS["case1-rates"]
    cont = simulate(design(dd.plant, sliding=False, torque_limit_nm=60.0), sc, dt_out_s=TS)
    samp = simulate_sampled(dd.plant, sc, FloatRawController(discrete_design(dd.plant, TS, sliding=False)), TS)
    assert np.abs(samp.x - cont.x[: len(samp.t)]).max() < 0.02


def test_zero_torque_from_a_tilt_falls_and_is_reported() -> None:
    p = plant("table-5.1")
    loop = SampledLoop(p, SCENARIOS["case3-matched"], TS)
    with pytest.raises(SimulationDiverged, match="fell"):
        for _ in range(2000):
            loop.sample()
            loop.apply(0.0, 0.0)
