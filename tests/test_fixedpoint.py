"""Fixed-point formats: proposal from ranges, offline rounding, map construction bounds, design refusals."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twmr.control.designfile import DesignFile, load_design, parse_design
from twmr.errors import CodegenError
from twmr.fixedpoint.formats import (
    FixedPointWarning,
    Term,
    build_map,
    fixed_point_design,
    propose_frac,
    quantise,
    wmax,
)


@pytest.fixture(scope="module")
def fx32():  # type: ignore[no-untyped-def]
    return fixed_point_design(load_design())


@given(
    st.floats(min_value=1e-6, max_value=1e6, allow_nan=False),
    st.floats(min_value=1.0, max_value=4.0),
    st.sampled_from([16, 32]),
)
def test_proposed_format_is_the_finest_that_holds_range_times_margin(r: float, m: float, bits: int) -> None:
    f = propose_frac(r, m, bits)
    need = Fraction(r) * Fraction(m)
    assert Fraction(wmax(bits)) * Fraction(2) ** -f >= need
    assert Fraction(wmax(bits)) * Fraction(2) ** -(f + 1) < need


def test_proposal_examples_from_the_default_design(fx32) -> None:  # type: ignore[no-untyped-def]
    # tilt 4 rad x 1.25 = 5 -> 3 integer bits -> 28 fraction bits in 32-bit words.
    assert fx32.signals["tilt"].frac == 28
    assert fx32.signals["tilt_rate"].frac == 25
    assert fx32.signals["velocity"].derived and fx32.signals["velocity"].range == pytest.approx(0.2 * (64 + 32))
    assert fx32.signals["u_e"].derived
    assert fx32.config.delta_raw == quantise(0.005, fx32.signals["s"].frac) >= 1


@pytest.mark.parametrize(
    ("value", "frac", "want"),
    [(0.5, 0, 1), (-0.5, 0, 0), (1.5, 0, 2), (-1.5, 0, -1), (2.5, 0, 3), (0.25, 1, 1), (-0.25, 1, 0), (0.0, 10, 0)],
)
def test_offline_rounding_is_round_half_up(value: float, frac: int, want: int) -> None:
    assert quantise(value, frac) == want


@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), st.integers(min_value=-20, max_value=40))
def test_quantise_is_within_half_an_lsb(value: float, frac: int) -> None:
    q = quantise(value, frac)
    err = Fraction(q) - Fraction(value) * Fraction(2) ** frac
    assert Fraction(-1, 2) < err <= Fraction(1, 2)


@settings(max_examples=200)
@given(
    st.lists(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False), min_size=1, max_size=8),
    st.integers(min_value=-10, max_value=40),
    st.sampled_from([(16, 32), (32, 64)]),
)
def test_every_map_bounds_its_accumulator_for_every_input(
    coefs: list[float], out_frac: int, wa: tuple[int, int]
) -> None:
    bits, acc = wa
    terms = tuple(Term(f"x{j}", c, 2.0**-20, 1 << (bits - 1), None) for j, c in enumerate(coefs))
    try:
        m = build_map("M", "y", out_frac, terms, coef_bits=bits, acc_bits=acc, check_error=False)
    except CodegenError as exc:
        assert "overflows its format" in str(exc)
        return
    assert all(abs(c) <= wmax(bits) for c in m.coefs)
    assert m.worst_case() <= wmax(acc)
    assert 0 <= m.shift <= acc - 2
    # F is the largest that fits: one more bit would break a constraint.
    bigger = [quantise(t.coef * t.lsb, m.product_frac + 1) for t in terms]
    rnd = 1 << m.shift
    assert (
        any(abs(c) > wmax(bits) for c in bigger)
        or m.shift + 1 > acc - 2
        or (sum(abs(c) * t.xmax for c, t in zip(bigger, terms, strict=True)) + rnd > wmax(acc))
    )


def test_unity_terms_are_exact_powers_of_two(fx32) -> None:  # type: ignore[no-untyped-def]
    cfg = fx32.config
    for i in range(2):
        assert cfg.s_s[i] == 1 << cfg.s_shift
        assert -cfg.s_p[i] & (-cfg.s_p[i] - 1) == 0
        assert cfg.t_ue[i] & (cfg.t_ue[i] - 1) == 0 and cfg.t_us[i] & (cfg.t_us[i] - 1) == 0


def test_setpoint_columns_quantise_to_zero(fx32) -> None:  # type: ignore[no-untyped-def]
    for row in (*fx32.config.s_e, *fx32.config.p_e):
        assert row[2] == 0 and row[4] == 0


# ------------------------------------------------------------------------- refusals ----
def _refused(match: str, **kw: object) -> None:
    with pytest.raises(CodegenError, match=match):
        fixed_point_design(DesignFile(**kw))  # type: ignore[arg-type]


def test_pinned_format_too_small_for_the_range_is_refused() -> None:
    _refused(r"range of s \(4 nms x margin 1.25 = 5\) is not representable in 32-bit format 2\^-30", formats={"s": 30})


def test_delta_below_one_lsb_of_s_is_refused() -> None:
    big_s = {**DesignFile().ranges, "s": 1000.0}
    _refused(r"delta = 0.005 is below one LSB of s \(2\^-4 = 0.0625 N\*m\*s at 16 bits", word_bits=16, ranges=big_s)


def test_torque_limit_beyond_the_wire_is_refused() -> None:
    _refused(r"torque limit 200 N\*m is outside the wire range", torque_limit_nm=200.0)


def test_sample_time_outside_the_supported_range_is_refused() -> None:
    _refused(r"Ts = 50 ms is outside the supported 1-20 ms", ts_s=0.05)


def test_unstable_discrete_loop_is_refused_with_its_spectral_radius() -> None:
    fast = ((-120.0, 0.0), (-110.0, 0.0), (-100.0, 0.0), (-90.0, 0.0), (-80.0, 0.0), (-70.0, 0.0))
    with pytest.warns(UserWarning):
        _refused(r"unstable at Ts = 20 ms: max \|eig\(Phi - Gam K\)\| = \d+\.\d+ >= 1", nominal="place",
                 method="emulated", poles=fast, ts_s=0.02)  # fmt: skip


def test_unstable_reaching_law_is_refused_with_the_numbers() -> None:
    _refused(
        r"reaching law is unstable: Ts \(k \+ eta/delta\) = 0.02 x \(3 \+ 0.2/0.002\) = 2.060", ts_s=0.02, delta=0.002
    )


def test_chattering_reaching_law_warns() -> None:
    with pytest.warns(FixedPointWarning, match="changes sign every sample"):
        fixed_point_design(DesignFile(ts_s=0.02, delta=0.004))


def test_gain_overflowing_its_format_is_refused_naming_the_gain() -> None:
    # u_e declared at 1e-9 N*m gets format 2^-60: -K e cannot be written with 32-bit coefficients there.
    tiny = {**DesignFile().ranges, "u_e": 1e-9}
    _refused(r"UE0: gain -K\[0\]\[\d\] \* e\[\d\] = -?\d+\.?\d* overflows its format", ranges=tiny)


def test_precision_loss_beyond_the_limit_is_refused() -> None:
    _refused(r"gain quantisation can move", word_bits=16, ranges={**DesignFile().ranges, "tilt_rate": 32000.0})


def test_smoothing_without_fixed_point_form_and_the_float_only_estimate_are_refused() -> None:
    _refused(r"smoothing 'tanh' has no fixed-point implementation", smoothing="tanh")
    _refused(r"disturbance_estimate = true exists in the float reference only", disturbance_estimate=True)


# ---------------------------------------------------------------------- design file ----
def test_design_file_rejects_unknown_keys_and_bad_values() -> None:
    with pytest.raises(CodegenError, match=r"unknown key sliding\.etaa"):
        parse_design({"sliding": {"etaa": 0.2}})
    with pytest.raises(CodegenError, match=r"unknown range ranges\.tilt"):
        parse_design({"ranges": {"tilt": 1.0}})
    with pytest.raises(CodegenError, match="word_bits must be 16 or 32"):
        parse_design({"fixedpoint": {"word_bits": 24}})
    with pytest.raises(CodegenError, match="must be positive"):
        parse_design({"ranges": {"s_nms": -1.0}})
    with pytest.raises(CodegenError, match="margin must be >= 1"):
        parse_design({"fixedpoint": {"margin": 0.5}})


def test_committed_default_design_is_the_default_values() -> None:
    d = load_design()
    assert d.canonical() == DesignFile().canonical()
    assert d.source == "design/default.toml"


def test_design_hash_covers_every_value_but_not_the_path() -> None:
    a = DesignFile()
    assert a.sha256() == DesignFile(source="elsewhere.toml").sha256()
    assert a.sha256() != DesignFile(eta=0.21).sha256()
    assert a.sha256() != DesignFile(ranges={**a.ranges, "s": 4.5}).sha256()
    assert len(a.sha256()) == 64 and math.isfinite(float(int(a.sha256(), 16)))
