"""Discrete-design summaries and the float controller's reset, as the mutation run found them unpinned."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from twmr.control.design import EtaBelowBoundWarning, design
from twmr.control.discrete import FloatDiscreteController, discrete_design, discretise
from twmr.sim.plant import plant

TS = 0.005


@pytest.mark.parametrize("smoothing", ["relay", "saturation", "tanh"])
def test_reaching_gain_is_ts_times_k_plus_eta_over_delta_for_a_boundary_layer(smoothing: str) -> None:
    # G Gam M = Ts I, so the bound is Ts (k + eta/delta): the relay acts like the gain eta/delta near s = 0.
    dd = discrete_design(plant("table-5.1"), TS, eta=0.2, k_s=3.0, delta=0.005, smoothing=smoothing)  # type: ignore[arg-type]
    assert dd.reaching_gain() == pytest.approx(TS * (3.0 + 0.2 / 0.005), rel=1e-9)


def test_reaching_gain_of_the_sign_law_is_ts_times_k() -> None:
    dd = discrete_design(plant("table-5.1"), TS, eta=0.2, k_s=3.0, delta=0.005, smoothing="sign")
    assert dd.reaching_gain() == pytest.approx(TS * 3.0, rel=1e-9)


def test_to_dict_reports_the_sample_time_method_gain_and_spectral_radius() -> None:
    dd = discrete_design(plant("table-5.1"), TS, method="emulated", lqr_weights="euler", disturbance_estimate=True)
    d = dd.to_dict()
    assert d["ts_s"] == TS
    assert (d["method"], d["lqr_weights"], d["disturbance_estimate"]) == ("emulated", "euler", True)
    assert d["K_discrete"] == dd.k.tolist()
    assert d["spectral_radius"] == dd.spectral_radius() < 1.0
    assert d["eta"] == dd.cont.eta  # the continuous design's summary is included


def test_reset_forgets_the_past_and_the_next_step_is_a_first_step() -> None:
    dd = discrete_design(plant("table-5.1"), TS, torque_limit_nm=60.0, disturbance_estimate=True)
    e = np.array([0.05, -0.2, 0.1, 0.3, -0.05, 0.4])
    fresh = FloatDiscreteController(dd)
    first = fresh.step(e)
    used = FloatDiscreteController(dd)
    for k in range(20):
        used.step(e * (1.0 + 0.1 * k))
    used.reset()
    assert not used.primed
    for name in ("s", "p", "u_e", "u_s"):
        assert np.array_equal(getattr(used, name), np.zeros(2)), name
    assert np.array_equal(used.step(e), first)
    assert np.array_equal(used.s, np.zeros(2))  # s(0) = 0: the surface captures x(0)
    assert np.array_equal(used.step(e * 0.5), fresh.step(e * 0.5))


def _closed_loop_on_the_design_model(disturbance_estimate: bool, d: np.ndarray, steps: int = 600):  # type: ignore[no-untyped-def]
    dd = discrete_design(plant("table-5.1"), TS, disturbance_estimate=disturbance_estimate)
    ctrl = FloatDiscreteController(dd)
    x = np.zeros(6)
    for _ in range(steps):
        x = dd.phi @ x + dd.gam @ (ctrl.step(x) + d)
    return ctrl, x


def test_the_disturbance_estimate_cancels_a_constant_matched_disturbance_exactly() -> None:
    # On the design model s_{k+1} - s_k = G Gam (u_s,k + d): the one-step-delayed estimate is d itself,
    # so u_s settles at -d and s at 0; the switching law alone leaves s in its boundary layer.
    d = np.array([0.3, -0.2])
    with_estimate, x_est = _closed_loop_on_the_design_model(True, d)
    assert np.allclose(with_estimate.u_s, -d, atol=1e-9)
    assert np.abs(with_estimate.s).max() < 1e-12
    assert np.abs(x_est).max() < 1e-4
    without, _ = _closed_loop_on_the_design_model(False, d)
    assert np.abs(without.s).max() > 1e-2


def test_without_the_sliding_term_the_law_is_the_nominal_one_and_s_reads_zero() -> None:
    dd = discrete_design(plant("table-5.1"), TS, sliding=False)
    ctrl = FloatDiscreteController(dd)
    e = np.array([0.05, -0.2, 0.1, 0.3, -0.05, 0.4])
    for _ in range(3):
        assert np.array_equal(ctrl.step(e), -dd.k @ e)
        assert np.array_equal(ctrl.s, np.zeros(2)) and np.array_equal(ctrl.u_s, np.zeros(2))


def test_the_torque_is_saturated_to_the_design_limit() -> None:
    dd = discrete_design(plant("table-5.1"), TS, torque_limit_nm=2.0)
    e = np.array([0.5, 5.0, 1.0, 2.0, 0.5, 3.0])
    assert np.abs(-dd.k @ e).min() > 2.0  # the raw law is past the limit on both wheels
    for sign in (1.0, -1.0):
        u = FloatDiscreteController(dd).step(sign * e)
        assert np.array_equal(np.abs(u), [2.0, 2.0]) and np.array_equal(np.sign(u), np.sign(-dd.k @ (sign * e)))


def test_discrete_design_defaults_are_the_thesis_switching_parameters() -> None:
    dd = discrete_design(plant("table-5.1"), TS)
    c = dd.cont
    assert (c.eta, c.k_s, c.delta, c.torque_limit_nm, dd.disturbance_estimate) == (0.2, 3.0, 0.005, None, False)
    given = discrete_design(plant("table-5.1"), TS, eta=0.7, k_s=5.0, delta=0.01, smoothing="tanh").cont
    assert (given.eta, given.k_s, given.delta, given.smoothing) == (0.7, 5.0, 0.01, "tanh")


def test_discrete_design_passes_its_weights_and_poles_to_the_discretisation() -> None:
    q = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    r = (0.5, 0.5)
    dd = discrete_design(plant("table-5.1"), TS, q=q, r=r)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EtaBelowBoundWarning)  # the continuous design's own check
        ref = discretise(design(plant("table-5.1"), q=q, r=r), TS, q=q, r=r)
    assert np.allclose(dd.k, ref.k, rtol=1e-12, atol=0.0)
    assert not np.allclose(dd.k, discrete_design(plant("table-5.1"), TS).k)
    poles = (-3.0, -4.0, -5.0, -6.0, -7.0, -8.0)
    placed = discrete_design(plant("table-5.1"), TS, nominal="place", poles=poles)
    expected = np.sort_complex(np.exp(np.array(poles) * TS).astype(complex))
    assert np.allclose(np.sort_complex(placed.closed_loop_eigenvalues()), expected, atol=1e-9)


def test_sampled_lqr_weights_are_the_cost_integrals_over_one_hold_interval() -> None:
    # Qd = int_0^Ts Phi(t)' Q Phi(t) dt and Rd = int_0^Ts (Gam(t)' Q Gam(t) + R) dt (Van Loan 1978).
    from scipy.integrate import quad_vec

    from twmr.control.discrete import sampled_lqr_weights, zoh

    a = np.array([[0.0, 1.0], [-4.0, -0.5]])
    b = np.array([[0.0], [1.0]])
    q, r, ts = np.diag([3.0, 1.0]), np.array([[0.2]]), 0.3
    qd, rd, nd = sampled_lqr_weights(a, b, q, r, ts)

    def integrand(t: float) -> np.ndarray:
        phi, gam = zoh(a, b, t) if t > 0 else (np.eye(2), np.zeros((2, 1)))
        return np.concatenate([(phi.T @ q @ phi).ravel(), (gam.T @ q @ gam + r).ravel(), (phi.T @ q @ gam).ravel()])

    ref = quad_vec(integrand, 0.0, ts, epsabs=1e-13)[0]
    assert np.allclose(qd.ravel(), ref[:4], rtol=1e-9)
    assert np.allclose(rd.ravel(), ref[4:5], rtol=1e-9)
    assert np.allclose(nd.ravel(), ref[5:], rtol=1e-9)
