"""The twin's arithmetic against exact rational oracles (explicit LSB bounds), edge tables, and step invariants."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twmr.control.designfile import DesignFile, load_design
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.twin import (
    RESULT_WORDS,
    OismcOutput,
    OismcState,
    TwinController,
    isqrt32,
    narrow,
    reset,
    round_shift,
    step,
    step_batch,
    step_vectors,
)
from twmr.sim.sensors import RAW_FIELDS, RawInput

I64 = st.integers(min_value=-(2**62), max_value=2**62)
W32 = (1 << 31) - 1


@pytest.fixture(scope="module", params=[32, 16], ids=["w32", "w16"])
def fx(request: pytest.FixtureRequest) -> FixedPointDesign:
    df = load_design() if request.param == 32 else load_design("design/word16.toml")
    return fixed_point_design(df)


# ---------------------------------------------------------------- primitives vs oracles ----
@given(I64, st.integers(min_value=0, max_value=61))
def test_round_shift_is_round_half_up_of_the_exact_quotient(v: int, n: int) -> None:
    exact = Fraction(v, 1 << n)
    assert round_shift(v, n) == math.floor(exact + Fraction(1, 2))
    assert abs(Fraction(round_shift(v, n)) - exact) <= Fraction(1, 2)


@pytest.mark.parametrize(
    ("v", "n", "want"),
    [
        (0, 5, 0),
        (1, 1, 1),  # 0.5 -> 1 (half up)
        (-1, 1, 0),  # -0.5 -> 0 (half up, toward +inf)
        (3, 1, 2),  # 1.5 -> 2
        (-3, 1, -1),  # -1.5 -> -1
        (15, 4, 1),  # 0.9375 -> 1
        (7, 4, 0),  # 0.4375 -> 0
        (-8, 4, 0),  # -0.5 -> 0
        (-9, 4, -1),  # -0.5625 -> -1 (carry boundary)
        (2**62, 62, 1),
        (-(2**62), 62, -1),
        (5, 0, 5),
    ],
)
def test_round_shift_edge_table(v: int, n: int, want: int) -> None:
    assert round_shift(v, n) == want


@pytest.mark.parametrize(
    ("acc", "shift", "want", "saturates"),
    [
        (0, 0, 0, False),
        (W32, 0, W32, False),
        (-W32, 0, -W32, False),
        (-(2**31), 0, -W32, True),  # the most negative word is never produced
        (W32 + 1, 0, W32, True),
        ((-(2**31)) * (-(2**31)), 0, W32, True),  # most-negative x most-negative saturates
        ((-(2**31)) * (-(2**31)), 31, W32, True),  # 2^31 after the shift: still one past the top
        ((-(2**31)) * (2**31 - 1), 31, -W32, False),  # -(2^31 - 1) exactly
        ((2 * W32 + 1) << 3, 4, W32, True),  # rounds up into saturation
        (((2 * W32) << 3) + 7, 4, W32, False),  # just below the rounding carry
    ],
)
def test_narrow_edge_table_saturates_and_counts(acc: int, shift: int, want: int, saturates: bool) -> None:
    st_ = OismcState(saturation_count=0xFFFFFFFF)
    assert narrow(acc, shift, st_, 1 << 3, W32) == want
    assert st_.saturation_flags == (8 if saturates else 0)
    assert st_.saturation_count == (0 if saturates else 0xFFFFFFFF)  # the uint32 counter wraps


@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_isqrt_is_the_exact_floor_square_root(q: int) -> None:
    r = isqrt32(q)
    assert r * r <= q < (r + 1) * (r + 1)


def _relay_case(fx: FixedPointDesign, s0: int, s1: int) -> OismcState:
    """Run one primed step with e = 0 and p = 0, so the S map passes s through unchanged to the relay."""
    st_ = OismcState(primed=1, s=[s0, s1], p=[0, 0])
    step(fx.config, st_, RawInput(0, 0, 0, 0, 0, 0, 0, 0, 0), OismcOutput())
    return st_


def test_relay_matches_s_over_norm_plus_delta_within_its_lsb_bound(fx: FixedPointDesign) -> None:
    """|phi - 2^14 s_i / (|s| + delta)| <= 1 + 2.5 * 2^14 / den (truncation, isqrt floor, normalisation)."""
    wmax = (1 << (fx.word_bits - 1)) - 1
    delta = fx.config.delta_raw

    @settings(max_examples=150, deadline=None)
    @given(st.integers(min_value=-wmax, max_value=wmax), st.integers(min_value=-wmax, max_value=wmax))
    def check(s0: int, s1: int) -> None:
        st_ = _relay_case(fx, s0, s1)
        assert st_.s == [s0, s1]
        norm = math.hypot(s0, s1)
        bound = 1 + 2.5 * 2**14 / max(st_.den, 1)
        for i, s in enumerate((s0, s1)):
            exact = 2**14 * s / (norm + delta)
            assert abs(st_.phi[i] - exact) <= bound, (s0, s1, st_.phi, exact, st_.den)
            assert abs(st_.phi[i]) <= 2**14

    check()


def test_relay_edge_values_keep_the_divisor_positive(fx: FixedPointDesign) -> None:
    wmax = (1 << (fx.word_bits - 1)) - 1
    edges = [0, 1, -1, 2**14 - 1, 2**14, -(2**14), 2**14 + 1, 2**20, -(2**30), wmax, -wmax]
    for s in (v for v in edges if abs(v) <= wmax):  # the edges of this word length, no skip
        st_ = _relay_case(fx, s, 0)
        assert st_.den >= 1, s
        assert st_.phi[0] * s >= 0 and (s != 0 or st_.phi[0] == 0), s  # a tiny s may truncate to phi = 0
        assert st_.phi[1] == 0, s


def test_sign_smoothing_gives_zero_at_zero_and_unit_vectors_elsewhere() -> None:
    fx = fixed_point_design(DesignFile(smoothing="sign"))
    assert _relay_case(fx, 0, 0).phi == [0, 0] and _relay_case(fx, 0, 0).den == 0
    st_ = _relay_case(fx, 3 << 20, -(4 << 20))
    assert st_.phi == [pytest.approx(0.6 * 2**14, abs=3), pytest.approx(-0.8 * 2**14, abs=3)]


def test_saturation_smoothing_is_linear_inside_the_boundary_layer() -> None:
    fx = fixed_point_design(DesignFile(smoothing="saturation"))
    d = fx.config.delta_raw
    st_ = _relay_case(fx, d // 4, 0)
    assert st_.phi[0] == pytest.approx(2**14 / 4, abs=2)
    st_ = _relay_case(fx, 10 * d, 0)
    assert st_.phi[0] == pytest.approx(2**14, abs=2)


# ---------------------------------------------------------------- step invariants ----
def _raw_strategy() -> st.SearchStrategy[RawInput]:
    return st.builds(
        RawInput, *(st.integers(min_value=-(1 << (b - 1)), max_value=(1 << (b - 1)) - 1) for _, b in RAW_FIELDS)
    )


def test_step_invariants_over_arbitrary_inputs_and_states(fx: FixedPointDesign) -> None:
    cfg = fx.config
    w = 1 << (cfg.word_bits - 1)

    @settings(max_examples=150, deadline=None)
    @given(
        _raw_strategy(),
        st.integers(0, 1),
        st.lists(st.integers(min_value=-w, max_value=w - 1), min_size=4, max_size=4),
        st.integers(0, 2**32 - 1),
    )
    def check(raw: RawInput, primed: int, sp: list[int], count: int) -> None:
        st_ = OismcState(primed=primed, s=sp[:2], p=sp[2:], saturation_count=count)
        out = OismcOutput()
        step(cfg, st_, raw, out)
        assert all(abs(t) <= cfg.torque_limit_raw for t in out.torque_raw)
        produced = [*st_.s, *st_.p, *st_.e, *st_.u_e, *st_.u_s]
        assert all(-w < v < w for v in produced)  # symmetric: -2^(W-1) is never produced
        assert all(abs(v) <= 2**14 for v in st_.phi)
        assert st_.saturation_count == (count + bin(st_.saturation_flags).count("1")) % 2**32
        assert out.s_raw == st_.s and out.saturation_flags == st_.saturation_flags < 2**16
        assert st_.primed == 1
        if primed == 0:
            assert st_.s == [0, 0]

    check()


def test_first_step_after_reset_captures_x0(fx: FixedPointDesign) -> None:
    tw = TwinController(fx)
    raw = RawInput(2000, -300, 100, 5000, 4000, 50, -20, 0, 0)
    tw(raw)
    assert tw.st.s == [0, 0] and tw.st.primed == 1
    tw(raw)
    assert tw.st.s != [0, 0]
    tw.reset()
    assert tw.st == OismcState()


def test_setpoint_change_does_not_kick_the_sliding_variable(fx: FixedPointDesign) -> None:
    a, b = TwinController(fx), TwinController(fx)
    first = RawInput(800, -100, 50, 3000, 2500, 10, 12, 0, 0)
    a(first)
    b(first)
    nxt = RawInput(790, -90, 48, 3010, 2512, 11, 12, 0, 0)
    a(nxt)
    b(nxt._replace(position_ref_raw=512, heading_ref_raw=-700))
    assert a.st.s == b.st.s
    assert a.st.u_e != b.st.u_e


def test_batch_twin_equals_the_scalar_twin(fx: FixedPointDesign, rng: np.random.Generator) -> None:
    from twmr.target.verify import edge_vectors, random_vectors

    vec = np.concatenate([edge_vectors(fx.config), random_vectors(rng, 3000, fx.word_bits)])
    np.testing.assert_array_equal(step_batch(fx.config, vec), step_vectors(fx.config, vec))
    assert step_batch(fx.config, vec).shape == (vec.shape[0], len(RESULT_WORDS))


def test_reset_zeroes_every_word() -> None:
    st_ = OismcState(s=[1, 2], p=[3, 4], primed=1, saturation_count=9, root=5)
    reset(st_)
    assert st_.words() == [0] * len(st_.words())
