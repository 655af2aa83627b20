"""Controller design: eq. 5.4 from eq. 5.1 + eq. 5.3, pole placement, G = pinv(B), eq. 4.45, smoothing, errors."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from twmr.control.design import (
    SMOOTHINGS,
    THESIS_CASE4_POLES,
    DisturbanceBounds,
    EtaBelowBoundWarning,
    check_controllable,
    design,
    eta_lower_bound,
    lqr_gain,
    place_gain,
    smooth,
)
from twmr.errors import DesignError, ParameterError, UsageError
from twmr.sim.plant import plant

EQ_5_4_ROW_1 = (-12.803, -1.308, 2.236, 1.215, 1.118, 0.558)


def test_lqr_on_eq_5_1_with_eq_5_3_weights_reproduces_eq_5_4_to_3_decimals() -> None:
    pl = plant("thesis-eq-5.1")
    k = lqr_gain(pl.a, pl.b)
    np.testing.assert_array_equal(np.round(k[0], 3), EQ_5_4_ROW_1)
    # Row 2: the same with the yaw gains negated (the wheels' torque difference steers).
    expected_row_2 = np.array(EQ_5_4_ROW_1) * np.array([1, 1, 1, 1, -1, -1])
    np.testing.assert_array_equal(np.round(k[1], 3), expected_row_2)


def test_the_printed_1_125_is_a_transposition_not_our_result() -> None:
    k = lqr_gain(plant("thesis-eq-5.1").a, plant("thesis-eq-5.1").b)
    assert round(float(k[0, 3]), 3) == 1.215 != 1.125


def test_lqr_closed_loop_is_stable_on_both_presets() -> None:
    for name in ("thesis-eq-5.1", "table-5.1"):
        d = design(plant(name), sliding=False)
        assert np.all(d.closed_loop_eigenvalues().real < 0)


def test_pole_placement_puts_the_case_4_poles() -> None:
    pl = plant("thesis-eq-5.1")
    k = place_gain(pl.a, pl.b)
    eig = np.sort_complex(np.linalg.eigvals(pl.a - pl.b @ k))
    np.testing.assert_allclose(eig, np.sort_complex(np.array(THESIS_CASE4_POLES)), atol=1e-8)


def test_g_is_the_pseudo_inverse_of_b_so_gb_is_identity() -> None:
    for name in ("thesis-eq-5.1", "table-5.1"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", EtaBelowBoundWarning)
            d = design(plant(name))
        np.testing.assert_allclose(d.g @ d.plant.b, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(d.gb_inv, np.eye(2), atol=1e-12)


def test_check_controllable_accepts_both_presets() -> None:
    for name in ("thesis-eq-5.1", "table-5.1"):
        check_controllable(plant(name).a, plant(name).b)


def test_uncontrollable_pair_is_a_design_error() -> None:
    pl = plant("thesis-eq-5.1")
    b = pl.b.copy()
    b[5, :] = 0.0  # no torque difference reaches the yaw: rank 4
    with pytest.raises(DesignError, match=r"not controllable.*rank 4 < 6"):
        check_controllable(pl.a, b)
    with pytest.raises(DesignError):
        lqr_gain(pl.a, b)
    with pytest.raises(DesignError):
        place_gain(pl.a, b)


def test_eta_bound_of_eq_4_45_from_declared_bounds() -> None:
    pl = plant("thesis-eq-5.1")
    g = np.linalg.pinv(pl.b)
    bounds = DisturbanceBounds(matched=0.05, unmatched=0.1, rho=0.1)
    e = np.zeros((6, 3))
    e[1, 0] = e[3, 1] = e[5, 2] = 1.0
    expected = 1.0 * 0.05 + np.linalg.norm(g @ e, 2) * 0.1 + 0.1
    assert eta_lower_bound(g, pl.b, bounds) == pytest.approx(expected)
    # With G = pinv(B), |G B D| = 1 (section 5.2.3): zero unmatched bound leaves |xi| + rho.
    assert eta_lower_bound(g, pl.b, DisturbanceBounds(0.05, 0.0, 0.1)) == pytest.approx(0.15)


def test_eta_auto_is_computed_from_the_bounds() -> None:
    pl = plant("thesis-eq-5.1")
    bounds = DisturbanceBounds(matched=0.3, unmatched=0.0, rho=0.05)
    d = design(pl, eta=None, bounds=bounds)
    assert d.eta == pytest.approx(0.35)
    assert d.eta == d.eta_bound


def test_thesis_eta_satisfies_eq_4_45_on_the_printed_plant_without_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = design(plant("thesis-eq-5.1"))
    assert d.eta == 0.2 > d.eta_bound


def test_eta_below_the_bound_warns() -> None:
    with pytest.warns(EtaBelowBoundWarning, match=r"eta = 0.1 is below the eq. 4.45 bound"):
        design(plant("thesis-eq-5.1"), eta=0.1)


def test_nominal_only_design_does_not_warn_about_eta() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        design(plant("thesis-eq-5.1"), eta=0.01, sliding=False)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"eta": 0.0}, "eta"),
        ({"eta": -0.2}, "eta"),
        ({"eta": math.nan}, "eta"),
        ({"k_s": 0.0}, "k"),
        ({"k_s": -3.0}, "k"),
        ({"delta": 0.0}, "delta"),
        ({"delta": -0.005}, "delta"),
        ({"torque_limit_nm": 0.0}, "torque limit"),
    ],
)
def test_non_positive_gains_are_rejected(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ParameterError, match=f"{name} must be positive"):
        design(plant("thesis-eq-5.1"), **kwargs)  # type: ignore[arg-type]


def test_bad_weights_and_names_are_rejected() -> None:
    pl = plant("thesis-eq-5.1")
    with pytest.raises(ParameterError, match="Q must have 6"):
        design(pl, q=(1.0, 2.0))
    with pytest.raises(ParameterError, match="R must have 2 positive"):
        design(pl, r=(0.0, 1.0))
    with pytest.raises(UsageError, match="unknown smoothing"):
        design(pl, smoothing="bang")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="unknown nominal"):
        design(pl, nominal="pid")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", list(SMOOTHINGS))
def test_every_smoothing_is_zero_at_zero_odd_and_bounded(kind: str, rng: np.random.Generator) -> None:
    delta = 0.005
    np.testing.assert_array_equal(smooth(np.zeros(2), delta, kind), np.zeros(2))  # type: ignore[arg-type]
    for _ in range(50):
        s = rng.normal(size=2) * 10 ** rng.uniform(-5, 1)
        phi = smooth(s, delta, kind)  # type: ignore[arg-type]
        np.testing.assert_allclose(smooth(-s, delta, kind), -phi)  # type: ignore[arg-type]
        assert np.linalg.norm(phi) <= 1 + 1e-12
        # phi points along s.
        assert float(phi @ s) >= 0


def test_smoothing_shapes_inside_and_outside_the_boundary_layer() -> None:
    delta = 0.01
    small = np.array([0.001, 0.0])
    large = np.array([3.0, 4.0])
    np.testing.assert_allclose(smooth(small, delta, "sign"), [1.0, 0.0])
    np.testing.assert_allclose(smooth(small, delta, "relay"), small / (0.001 + delta))
    np.testing.assert_allclose(smooth(small, delta, "saturation"), small / delta)
    np.testing.assert_allclose(smooth(small, delta, "tanh"), [math.tanh(0.1), 0.0])
    for kind in ("sign", "saturation", "tanh"):
        np.testing.assert_allclose(smooth(large, delta, kind), large / 5.0, rtol=1e-9)  # type: ignore[arg-type]


def test_design_settings_serialise_with_stable_keys() -> None:
    d = design(plant("thesis-eq-5.1"))
    assert set(d.to_dict()) == {
        "law",
        "nominal",
        "K",
        "G",
        "eta",
        "eta_bound_eq_4_45",
        "k",
        "delta",
        "smoothing",
        "torque_limit_nm",
    }
    assert d.to_dict()["law"] == "oismc"
    assert design(plant("thesis-eq-5.1"), sliding=False).to_dict()["law"] == "lqr"
