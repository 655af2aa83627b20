"""What the mutation run of twmr.mirror.twin found unpinned: the vectorised twin (``step_batch``) at the shifts the
designs never use (0 and 1, which the generator may still propose), and on records of other integer dtypes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import OismcConfig, fixed_point_design
from twmr.mirror.twin import step_batch, step_vectors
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
