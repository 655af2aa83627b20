"""What the mutation run of twmr.control.design found unpinned: the messages of every refusal, the two texts of
the eq. 4.45 warning and where it points, the state surface, and every field a design carries."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from twmr.control import design as dmod
from twmr.control.design import DisturbanceBounds, EtaBelowBoundWarning, design, eta_lower_bound, smooth
from twmr.errors import DesignError, ParameterError, UsageError
from twmr.sim.plant import plant

PL = plant("thesis-eq-5.1")


def test_the_default_disturbance_bounds_are_the_thesis_values() -> None:
    b = DisturbanceBounds()
    assert (b.matched, b.unmatched, b.rho) == (0.05 * math.sqrt(2.0), 0.05 * math.sqrt(3.0), 0.1)
    assert design(PL).bounds == b


def test_the_unmatched_disturbance_enters_the_rate_rows_only() -> None:
    # E selects rows 1, 3, 5 (tilt rate, velocity, yaw rate): a G that sees only those rows feels f_u in full.
    g = np.zeros((2, 6))
    g[0, 1] = 1.0
    assert eta_lower_bound(g, PL.b, DisturbanceBounds(matched=0.0, unmatched=1.0, rho=0.0)) == pytest.approx(1.0)
    for row in (0, 2, 4):
        g = np.zeros((2, 6))
        g[0, row] = 1.0
        assert eta_lower_bound(g, PL.b, DisturbanceBounds(matched=0.0, unmatched=1.0, rho=0.0)) == 0.0


def test_uncontrollable_pair_names_the_rank() -> None:
    a = np.zeros((6, 6))
    b = np.zeros((6, 2))
    b[0, 0] = 1.0
    with pytest.raises(
        DesignError, match=r"^the pair \(A, B\) is not controllable: controllability matrix rank 1 < 6$"
    ):
        dmod.check_controllable(a, b)


def test_weights_are_checked_with_their_sizes_and_signs() -> None:
    # A zero state weight is allowed (Q >= 0), a zero input weight is not (R > 0).
    dmod.lqr_gain(PL.a, PL.b, q=(10.0, 0.0, 20.0, 1.0, 5.0, 1.0))
    with pytest.raises(ParameterError, match=r"^Q must have 6 non-negative diagonal entries, got \[1\.0, 2\.0\]$"):
        dmod.lqr_gain(PL.a, PL.b, q=(1.0, 2.0))
    with pytest.raises(ParameterError, match=r"^Q must have 6 non-negative diagonal entries, got \[-1\.0, 1"):
        dmod.lqr_gain(PL.a, PL.b, q=(-1.0, 1.0, 1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ParameterError, match=r"^R must have 2 positive diagonal entries, got \[-1\.0, 1\.0\]$"):
        dmod.lqr_gain(PL.a, PL.b, r=(-1.0, 1.0))
    with pytest.raises(ParameterError, match=r"^R must have 2 positive diagonal entries, got \[1\.0\]$"):
        dmod.lqr_gain(PL.a, PL.b, r=(1.0,))


def test_the_weights_reach_the_gain() -> None:
    k_default = dmod.lqr_gain(PL.a, PL.b)
    np.testing.assert_allclose(k_default, dmod.lqr_gain(PL.a, PL.b, dmod.THESIS_Q, dmod.THESIS_R))
    assert not np.allclose(k_default, dmod.lqr_gain(PL.a, PL.b, r=(4.0, 4.0)))
    np.testing.assert_allclose(design(PL, r=(4.0, 4.0)).k, dmod.lqr_gain(PL.a, PL.b, r=(4.0, 4.0)))
    np.testing.assert_allclose(design(PL, q=(1.0,) * 6).k, dmod.lqr_gain(PL.a, PL.b, q=(1.0,) * 6))


def test_pole_placement_needs_one_pole_per_state_and_takes_the_given_poles() -> None:
    with pytest.raises(ParameterError, match=r"^need 6 poles, got 2$"):
        dmod.place_gain(PL.a, PL.b, (-1.0, -2.0))
    poles = (-1.0, -2.0, -3.0, -4.0, -5.0, -6.0)
    d = design(PL, nominal="place", poles=poles)
    np.testing.assert_allclose(np.sort(d.closed_loop_eigenvalues().real), np.sort(poles), rtol=1e-6)
    assert d.nominal == "place"
    assert design(PL, nominal="place", sliding=False).law == "place"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"k_s": math.inf}, r"^k must be positive, got inf$"),
        ({"k_s": -1.0}, r"^k must be positive, got -1\.0$"),
        ({"delta": math.nan}, r"^delta must be positive, got nan$"),
        ({"delta": -0.5}, r"^delta must be positive, got -0\.5$"),
        ({"eta": math.inf}, r"^eta must be positive, got inf$"),
        ({"eta": -0.5}, r"^eta must be positive, got -0\.5$"),
        ({"torque_limit_nm": math.inf}, r"^torque limit must be positive, got inf$"),
        ({"torque_limit_nm": -2.0}, r"^torque limit must be positive, got -2\.0$"),
        ({"torque_limit_nm": math.nan}, r"^torque limit must be positive, got nan$"),
    ],
)
def test_design_refuses_a_non_finite_or_non_positive_setting_naming_it(kwargs, message: str) -> None:
    with pytest.raises(ParameterError, match=message):
        design(PL, **kwargs)


def test_design_names_the_known_choices_of_each_option() -> None:
    with pytest.raises(UsageError, match=r"^unknown smoothing 'bang'; known: sign, relay, saturation, tanh$"):
        design(PL, smoothing="bang")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"^unknown smoothing 'bang'; known: sign, relay, saturation, tanh$"):
        smooth(np.ones(2), 0.1, "bang")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"^unknown nominal controller 'pid'; known: lqr, place$"):
        design(PL, nominal="pid")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"^unknown sliding surface 'flat'; known: integral, state$"):
        design(PL, surface="flat")  # type: ignore[arg-type]


def test_a_design_carries_every_setting_it_was_given() -> None:
    bounds = DisturbanceBounds(matched=0.01, unmatched=0.02, rho=0.03)
    d = design(PL, eta=0.7, k_s=2.5, delta=0.02, smoothing="tanh", bounds=bounds, torque_limit_nm=1.5)
    assert (d.eta, d.k_s, d.delta, d.smoothing, d.torque_limit_nm, d.bounds) == (0.7, 2.5, 0.02, "tanh", 1.5, bounds)
    assert (d.plant, d.nominal, d.sliding, d.surface) == (PL, "lqr", True, "integral")
    assert d.eta_bound == pytest.approx(eta_lower_bound(d.g, PL.b, bounds))
    assert design(PL).torque_limit_nm is None
    assert (design(PL).eta, design(PL).k_s, design(PL).delta, design(PL).smoothing) == (0.2, 3.0, 0.005, "relay")
    assert design(PL, sliding=False).sliding is False
    assert d.to_dict() == {
        "law": "oismc",
        "nominal": "lqr",
        "K": d.k.tolist(),
        "G": d.g.tolist(),
        "eta": 0.7,
        "eta_bound_eq_4_45": d.eta_bound,
        "k": 2.5,
        "delta": 0.02,
        "smoothing": "tanh",
        "torque_limit_nm": 1.5,
    }


def test_the_state_surface_is_the_kernel_of_k_normalised_to_gb_identity() -> None:
    d = design(PL, surface="state")
    assert d.surface == "state"
    assert d.law == "smc"
    np.testing.assert_allclose(d.g @ PL.b, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(d.g, np.linalg.solve(d.k @ PL.b, d.k))
    np.testing.assert_allclose(d.gb_inv, np.eye(2), atol=1e-9)
    assert design(PL).law == "oismc"
    np.testing.assert_allclose(design(PL).g, np.linalg.pinv(PL.b))


def test_closed_loop_eigenvalues_are_those_of_a_minus_bk() -> None:
    d = design(PL)
    np.testing.assert_allclose(
        np.sort_complex(d.closed_loop_eigenvalues()), np.sort_complex(np.linalg.eigvals(PL.a - PL.b @ d.k))
    )
    assert np.all(d.closed_loop_eigenvalues().real < 0)


def test_gb_inv_is_the_inverse_of_g_b_for_any_g() -> None:
    d = design(PL)
    g = 2.0 * d.g
    np.testing.assert_allclose(replace(d, g=g).gb_inv, np.linalg.inv(g @ PL.b))


def _warning_of(eta: float, bounds: DisturbanceBounds | None = None) -> warnings.WarningMessage:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        design(PL, eta=eta, bounds=bounds)
    assert [w.category for w in caught] == [EtaBelowBoundWarning]
    return caught[0]


def test_the_eta_warning_says_which_part_of_the_bound_eta_covers_and_points_at_the_caller() -> None:
    # Thesis bounds on eq. 5.1: the bound is 0.1742, its matched part 0.1707.
    between = _warning_of(0.172)
    assert str(between.message) == (
        "eta = 0.172 is below the eq. 4.45 bound 0.1742 (it covers the matched part 0.1707 but not the declared "
        "unmatched |f_u| <= 0.0866); the bound is sufficient, not necessary: see the robustness map in "
        "docs/compare.md ('Eq. 4.45') for where rejection holds anyway"
    )
    # stacklevel=2: the warning names design()'s caller, not design.py (under mutmut the caller is its trampoline).
    assert between.filename != dmod.__file__
    below = _warning_of(0.1)
    assert "(matched-disturbance rejection is not guaranteed by it)" in str(below.message)
    # At the matched part itself, it is covered.
    matched_only = eta_lower_bound(np.linalg.pinv(PL.b), PL.b, replace(DisturbanceBounds(), unmatched=0.0))
    assert "it covers the matched part" in str(_warning_of(matched_only).message)


def test_eta_at_its_bound_does_not_warn() -> None:
    bound = design(PL, eta=None).eta_bound
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert design(PL, eta=bound).eta == bound


def test_smoothing_of_a_three_vector_uses_its_euclidean_norm() -> None:
    s = np.array([1.0, 2.0, 2.0])
    np.testing.assert_allclose(smooth(s, 0.5, "relay"), s / 3.5)
    np.testing.assert_allclose(smooth(s, 0.5, "sign"), s / 3.0)
    np.testing.assert_allclose(smooth(s, 5.0, "saturation"), s / 5.0)
    np.testing.assert_allclose(smooth(s, 6.0, "tanh"), s * math.tanh(0.5) / 3.0)
    np.testing.assert_array_equal(smooth(np.zeros(3), 0.5, "tanh"), np.zeros(3))


def test_the_sign_law_of_a_tiny_two_vector_is_still_a_unit_vector() -> None:
    # |s| by hypot: s1^2 + s2^2 would underflow to 0 here and the law would switch off.
    np.testing.assert_allclose(smooth(np.array([3e-200, 4e-200]), 0.005, "sign"), [0.6, 0.8])


@pytest.mark.parametrize("kind", ["sign", "saturation", "tanh", "relay"])
def test_the_smoothing_of_zero_is_a_float_zero_vector_of_the_same_shape(kind: str) -> None:
    for n in (2, 3):
        phi = smooth(np.zeros(n), 0.005, kind)  # type: ignore[arg-type]
        assert phi.shape == (n,) and phi.dtype == np.float64
        assert not phi.any()


def test_input_weights_below_one_are_valid() -> None:
    k = dmod.lqr_gain(PL.a, PL.b, r=(0.5, 1.0))
    assert k.shape == (2, 6)
    assert np.all(np.linalg.eigvals(PL.a - PL.b @ k).real < 0)
