"""32-bit sensor words saturate symmetrically and never emit the reserved INT32_MIN (docs/interfaces.md)."""

from __future__ import annotations

import math

import pytest

from twmr.sim.sensors import INT32_MAX, SensorModel

STILL = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _position_ref_raw(counts: float) -> int:
    # position_ref_raw = round-half-up(position_ref_m * 1024): pass the count directly, in metres.
    return SensorModel(0.1, 0.4).measure(STILL, counts / 1024.0, 0.0).position_ref_raw


@pytest.mark.parametrize(
    ("counts", "raw"),
    [
        (2.0**31 - 0.25, INT32_MAX),  # rounds to 2**31: one past the top, saturated
        (2.0**31 - 0.75, INT32_MAX),  # rounds to INT32_MAX itself
        (1e12, INT32_MAX),
        (math.inf, INT32_MAX),
        (-(2.0**31) + 0.25, -INT32_MAX),  # rounds to INT32_MIN, the DBC's invalid value: saturated instead
        (-(2.0**31) + 0.75, -INT32_MAX),  # rounds to -INT32_MAX itself
        (-(2.0**31), -INT32_MAX),
        (-1e12, -INT32_MAX),
        (-math.inf, -INT32_MAX),
    ],
)
def test_a_32_bit_word_saturates_to_plus_minus_int32_max_at_and_past_both_ends(counts: float, raw: int) -> None:
    assert _position_ref_raw(counts) == raw


def test_a_32_bit_word_just_inside_the_range_is_rounded_not_saturated() -> None:
    assert _position_ref_raw(2.0**31 - 2.0) == INT32_MAX - 1
    assert _position_ref_raw(-(2.0**31) + 1.5) == -INT32_MAX + 1


def test_the_setpoints_are_counted_in_their_documented_lsbs() -> None:
    # docs/interfaces.md: position reference 2^-10 m, heading reference 2^-12 rad per count.
    raw = SensorModel(0.1, 0.4).measure(STILL, 3.0, -2.0)
    assert (raw.position_ref_raw, raw.heading_ref_raw) == (3 * 1024, -2 * 4096)
