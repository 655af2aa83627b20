"""The plant: Table 5.1 parameters, eq. 3.41 linearisation against a numerical Jacobian, the two presets."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import approx_fprime

from twmr.errors import ParameterError, UsageError
from twmr.sim.plant import PRESETS, Params, linearise, nonlinear_rhs, plant


def _jacobians(p: Params, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference Jacobians of eq. 3.39 in x and u."""
    h = 1e-6
    ja = np.column_stack(
        [(nonlinear_rhs(x + h * e, u, p) - nonlinear_rhs(x - h * e, u, p)) / (2 * h) for e in np.eye(6)]
    )
    jb = np.column_stack(
        [(nonlinear_rhs(x, u + h * e, p) - nonlinear_rhs(x, u - h * e, p)) / (2 * h) for e in np.eye(2)]
    )
    return ja, jb


def test_table_5_1_linearisation_matches_numerical_jacobian_at_upright() -> None:
    p = Params()
    a, b = linearise(p)
    ja, jb = _jacobians(p, np.zeros(6), np.zeros(2))
    np.testing.assert_allclose(a, ja, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b, jb, rtol=1e-6, atol=1e-8)


def test_linearisation_matches_scipy_jacobian_for_random_physical_parameters(rng: np.random.Generator) -> None:
    for _ in range(5):
        p = Params(
            mw_kg=float(rng.uniform(0.3, 20)),
            mb_kg=float(rng.uniform(2, 120)),
            r_m=float(rng.uniform(0.05, 0.4)),
            l_m=float(rng.uniform(0.1, 1.0)),
            d_m=float(rng.uniform(0.2, 1.0)),
        )
        a, b = linearise(p)
        for i in range(6):
            row = approx_fprime(np.zeros(6), lambda x, i=i, p=p: nonlinear_rhs(x, np.zeros(2), p)[i], 1e-7)
            np.testing.assert_allclose(a[i], row, rtol=1e-4, atol=1e-5)
        _, jb = _jacobians(p, np.zeros(6), np.zeros(2))
        np.testing.assert_allclose(b, jb, rtol=1e-6, atol=1e-9)


def test_table_5_1_linearisation_gives_the_design_brief_numbers() -> None:
    a, b = linearise(Params())
    assert a[1, 0] == pytest.approx(75.59, abs=0.005)
    assert a[3, 0] == pytest.approx(-20.42, abs=0.005)
    assert b[1, 0] == pytest.approx(-0.731, abs=0.0005)
    assert b[3, 0] == pytest.approx(-0.0772, abs=0.00005)
    assert b[5, 0] == pytest.approx(0.350, abs=0.0005)
    assert b[5, 1] == -b[5, 0]


def test_eq_5_1_follows_from_eq_3_41_with_small_robot_parameters() -> None:
    # Found by fitting eq. 3.41 to the printed eq. 5.1 (docs/thesis-check.md): it is exact to 4 digits.
    a, b = linearise(Params(mw_kg=0.5, mb_kg=7.0, r_m=0.07, l_m=0.3, d_m=0.41, g_mps2=9.81))
    printed = plant("thesis-eq-5.1")
    np.testing.assert_allclose(a, printed.a, atol=5e-4)
    np.testing.assert_allclose(b, printed.b, atol=5e-4)


def test_thesis_preset_has_the_printed_eq_5_1_matrices_and_is_linear() -> None:
    pl = plant("thesis-eq-5.1")
    assert not pl.nonlinear
    assert pl.a[1, 0] == 73.690 and pl.a[3, 0] == -19.666
    assert pl.b[1, 0] == pl.b[1, 1] == -16.991
    assert pl.b[3, 0] == -4.411
    assert pl.b[5, 0] == 18.179 and pl.b[5, 1] == -18.179
    x = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    u = np.array([0.7, -0.2])
    np.testing.assert_allclose(pl.rhs(x, u), pl.a @ x + pl.b @ u)


def test_table_preset_simulates_the_nonlinear_model() -> None:
    pl = plant("table-5.1")
    x = np.array([0.6, 0.5, 0.0, 0.0, 0.0, 0.0])
    u = np.zeros(2)
    np.testing.assert_allclose(pl.rhs(x, u), nonlinear_rhs(x, u, pl.params))
    # Far from upright the nonlinear model is not its linearisation.
    assert not np.allclose(pl.rhs(x, u), pl.a @ x)


def test_linear_preset_parameter_variation_scales_like_the_table_model() -> None:
    pl = plant("thesis-eq-5.1")
    varied = pl.params.scaled(1.5)
    a0, b0 = linearise(pl.params)
    a1, b1 = linearise(varied)
    x = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    got = pl.rhs(x, np.zeros(2), varied)
    assert got[1] == pytest.approx(pl.a[1, 0] * a1[1, 0] / a0[1, 0] * 0.1)
    u = np.array([1.0, 1.0])
    got_u = pl.rhs(np.zeros(6), u, varied)
    assert got_u[1] == pytest.approx(2 * pl.b[1, 0] * b1[1, 0] / b0[1, 0])


def test_nonlinear_model_is_odd_in_tilt_and_gravity_tips_the_body_over() -> None:
    p = Params()
    x = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    f_pos = nonlinear_rhs(x, np.zeros(2), p)
    f_neg = nonlinear_rhs(-x, np.zeros(2), p)
    np.testing.assert_allclose(f_pos, -f_neg)
    assert f_pos[1] > 0  # tilting forward accelerates the tilt: the upright is unstable


def test_yaw_follows_the_torque_difference() -> None:
    p = Params()
    f = nonlinear_rhs(np.zeros(6), np.array([1.0, -1.0]), p)
    assert f[5] == pytest.approx(2 * 6.0 / ((p.mb_kg + 9 * p.mw_kg) * p.d_m * p.r_m))
    assert f[1] == 0.0 and f[3] == 0.0


@pytest.mark.parametrize("name", ["mw_kg", "mb_kg", "r_m", "l_m", "d_m", "g_mps2"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan])
def test_non_physical_parameters_are_rejected(name: str, value: float) -> None:
    with pytest.raises(ParameterError, match=name):
        replace(Params(), **{name: value})


def test_parameters_with_a_singular_model_are_rejected() -> None:
    # A heavy wheel on a short, light body makes the eq. 3.39 denominator non-negative.
    with pytest.raises(ParameterError, match="denominator"):
        Params(mw_kg=100.0, mb_kg=1.0, r_m=1.0, l_m=0.01)


def test_unknown_preset_names_the_known_ones() -> None:
    with pytest.raises(UsageError, match=r"unknown plant preset 'nope'.*table-5.1.*thesis-eq-5.1"):
        plant("nope")


def test_every_preset_says_which_it_is() -> None:
    for name in PRESETS:
        d = plant(name).to_dict()
        assert d["preset"] == name
        assert set(d) == {"preset", "description", "nonlinear", "params", "A", "B"}
