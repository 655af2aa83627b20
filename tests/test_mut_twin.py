"""What the mutation run of twmr.mirror.twin found unpinned: the vectorised twin (``step_batch``) at the shifts the
designs never use (0 and 1, which the generator may still propose), and on records of other integer dtypes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import OismcConfig, fixed_point_design
from twmr.mirror.twin import (
    OISMC_FLAG_TORQUE_LIMIT,
    OISMC_SMOOTHING_RELAY,
    OISMC_SMOOTHING_SATURATION,
    OISMC_SMOOTHING_SIGN,
    RESULT_WORDS,
    STATE_WORDS,
    TwinController,
    step_batch,
    step_vectors,
)
from twmr.sim.sensors import RawInput
from twmr.target import verify as verify


@pytest.fixture(scope="module")
def cfg() -> OismcConfig:
    return fixed_point_design(load_design()).config


def _vectors(cfg: OismcConfig) -> np.ndarray:
    rng = np.random.default_rng(17)
    return np.concatenate([verify.edge_vectors(cfg), verify.random_vectors(rng, 2000, cfg.word_bits)])


def _agree(cfg: OismcConfig, vec: np.ndarray) -> None:
    got = step_batch(cfg, vec)
    ref = step_vectors(cfg, vec)
    ref[:, list(verify.UNSIGNED_RESULTS)] &= 0xFFFFFFFF
    bad = np.nonzero((got != ref).any(axis=1))[0]
    assert bad.size == 0, f"{bad.size} records differ, first {vec[bad[0]].tolist()}"


@pytest.mark.parametrize("shift", [0, 1, 2])
def test_the_batch_twin_rounds_like_the_scalar_twin_at_every_small_shift(cfg: OismcConfig, shift: int) -> None:
    # Shift 0 is no rounding at all, shift 1 adds one half: the batch must not round at 0, and must at 1.
    small = dataclasses.replace(
        cfg, in_shift=(shift,) * 6, ue_shift=shift, s_shift=shift, us_shift=shift, t_shift=shift, p_shift=shift
    )
    _agree(small, _vectors(cfg))


def test_each_map_uses_its_own_shift(cfg: OismcConfig) -> None:
    # The designs give several maps the same shift; with every shift different, a map narrowed by another
    # map's shift shows (the scalar and the batch twin are written apart, so one of them would differ).
    assert len(set(cfg.in_shift)) < 6  # why this test exists: the design alone cannot tell them apart
    distinct = dataclasses.replace(
        cfg,
        in_shift=(15, 16, 12, 17, 13, 14),
        ue_shift=cfg.ue_shift + 1,
        s_shift=cfg.s_shift + 1,
        us_shift=cfg.us_shift + 1,
        t_shift=cfg.t_shift + 1,
        p_shift=cfg.p_shift + 1,
    )
    _agree(distinct, _vectors(cfg))


def test_the_batch_twin_computes_in_int64_whatever_integer_dtype_it_is_given(cfg: OismcConfig) -> None:
    vec = _vectors(cfg)
    want = step_batch(cfg, vec)
    narrow = np.clip(vec, -(2**31) + 1, 2**31 - 1).astype(np.int32)  # the records as 32-bit words
    np.testing.assert_array_equal(step_batch(cfg, narrow), step_batch(cfg, narrow.astype(np.int64)))
    np.testing.assert_array_equal(step_batch(cfg, vec.tolist()), want)
    assert step_batch(cfg, narrow).dtype == np.int64
    as_float = vec.astype(np.float64)  # integer-valued records read back as floats (np.loadtxt): exact below 2^53
    np.testing.assert_array_equal(step_batch(cfg, as_float), want)
    some = vec[::50]
    np.testing.assert_array_equal(step_vectors(cfg, some.astype(np.float64)), step_vectors(cfg, some))


def _identity_surface(cfg: OismcConfig, smoothing: int) -> OismcConfig:
    """s = s_old exactly (no e, no p, shift 0): the relay then sees any s the test picks."""
    return dataclasses.replace(cfg, smoothing=smoothing, s_e=((0,) * 6, (0,) * 6), s_s=(1, 1), s_p=(0, 0), s_shift=0)


@pytest.mark.parametrize(
    "smoothing", [OISMC_SMOOTHING_RELAY, OISMC_SMOOTHING_SATURATION, OISMC_SMOOTHING_SIGN], ids=["relay", "sat", "sign"]
)
def test_every_smoothing_agrees_with_the_scalar_twin_down_to_a_unit_divisor(cfg: OismcConfig, smoothing: int) -> None:
    # The design uses the relay; the saturation and sign laws and a divisor of 1 (sign law, |s| = 1) are
    # reached only with a surface the test controls.
    small = [-(2**20), -70000, -3, -2, -1, 0, 1, 2, 3, 5, 70000, 2**20]
    rows = [[0] * 9 + [1, s0, s1, 0, 0, 0] for s0 in small for s1 in small]
    vec = np.concatenate([np.array(rows, dtype=np.int64), _vectors(cfg)])
    ident = _identity_surface(cfg, smoothing)
    _agree(ident, vec)
    _agree(dataclasses.replace(cfg, smoothing=smoothing), _vectors(cfg))
    if smoothing == OISMC_SMOOTHING_SIGN:
        den_col = list(RESULT_WORDS).index("den")
        assert 1 in step_batch(ident, vec)[:, den_col]  # the unit divisor was reached


def test_the_controller_takes_a_design_or_its_config_and_records_only_when_asked() -> None:
    fx = fixed_point_design(load_design())
    raw = RawInput(900, -300, 40, 1200, 1100, -50, -60, 0, 0)
    by_design, by_config = TwinController(fx), TwinController(fx.config)
    for _ in range(3):
        assert by_design(raw) == by_config(raw)
    assert by_design.trace == [] and by_design.outputs == []  # record=False keeps nothing
    rec = TwinController(fx, record=True)
    rec(raw)
    assert rec.trace == [([0] * len(STATE_WORDS), raw)] and len(rec.outputs) == 1


def test_a_torque_exactly_at_the_limit_passes_unflagged_and_one_beyond_is_clamped(cfg: OismcConfig) -> None:
    # oismc.c clamps when |v| > limit: a torque of exactly the limit is no saturation (no flag, no count).
    vec = _vectors(cfg)
    tq = [RESULT_WORDS.index(f"torque_raw[{i}]") for i in range(2)]
    flags, count = RESULT_WORDS.index("saturation_flags"), RESULT_WORDS.index("saturation_count")
    free = dataclasses.replace(cfg, torque_limit_raw=(1 << 30))
    raw = step_vectors(free, vec)
    assert not (raw[:, flags] & (OISMC_FLAG_TORQUE_LIMIT(0) | OISMC_FLAG_TORQUE_LIMIT(1))).any()
    for wheel in range(2):
        for sign in (1, -1):
            k = int(np.argmax(sign * raw[:, tq[wheel]]))  # the largest torque of this sign on this wheel
            v = int(raw[k, tq[wheel]])
            assert sign * v > 1
            rec = vec[k : k + 1]
            at = step_vectors(dataclasses.replace(cfg, torque_limit_raw=abs(v)), rec)[0]
            assert at[tq[wheel]] == v and not at[flags] & OISMC_FLAG_TORQUE_LIMIT(wheel)
            assert at[count] == raw[k, count]
            below = step_vectors(dataclasses.replace(cfg, torque_limit_raw=abs(v) - 1), rec)[0]
            assert below[tq[wheel]] == v - sign and below[flags] & OISMC_FLAG_TORQUE_LIMIT(wheel)
            assert below[count] == raw[k, count] + 1
            for c in (abs(v), abs(v) - 1):
                _agree(dataclasses.replace(cfg, torque_limit_raw=c), rec)
