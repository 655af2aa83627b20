"""Every quantiser at its tie, on both signs, and at both ends of its word.

The rule (docs/interfaces.md, twmr.sim.sensors): round half up,
``floor(v / lsb + 1/2)``: +2.5 LSB -> 3, -2.5 LSB -> -2; saturated
symmetrically to +-(2^(n-1) - 1) because the DBC reserves the most negative
word as invalid. Checked on each of the nine wire words through
``SensorModel.measure`` (16-bit: pitch, pitch rate, yaw rate, speeds,
heading reference; 32-bit: encoders, position reference), on the batch
sensor model (its own copy of the rule), on the HIL loop's reference
quantiser (``refs_raw``), on the IMU's register model (full int16: a chip
register has no reserved value), and on the twin's unsigned rounding shift.
Inputs are built so that the value before rounding is *exactly* the tie
(found by search where the scale is not a power of two).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from twmr.fixedpoint import f32q as f32q
from twmr.hil.loop import refs_raw
from twmr.mirror.twin import round_shift_u
from twmr.sim.batchplant import BatchSensors, quantise16, quantise32
from twmr.sim.disturbances import Setpoints
from twmr.sim.imu import ImuModel
from twmr.sim.plant import Params
from twmr.sim.scenarios import Scenario
from twmr.sim.sensors import (
    ENC_LSB_RAD,
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    SPEED_LSB_RADPS,
    RawInput,
    SensorModel,
)

R_M, D_M = 0.2, 0.6
SM = SensorModel(R_M, D_M)
BATCH = BatchSensors(np.array([R_M]), np.array([D_M]))


def preimage(f: Callable[[float], float], target: float, guess: float, span: int = 4000) -> float:
    """A float a near ``guess`` with f(a) == target exactly, searched over the floats around ``guess``.

    A target no float reaches (one just below a tie, or a saturating value) gets the nearest a whose f(a)
    lies within 1e-6 LSB of it on the same side of the tie: it rounds as the target does.
    """
    lo = hi = guess
    near: float | None = None
    want = math.floor(target + 0.5)
    for _ in range(span):
        for a in (lo, hi):
            v = f(a)
            if v == target:
                return a
            if near is None and math.floor(v + 0.5) == want and abs(v - target) <= 1e-6 * max(1.0, abs(target)):
                near = a
        lo, hi = math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)
    if near is not None and target != want - 0.5:  # a tie itself must be hit exactly
        return near
    raise AssertionError(f"no float maps exactly to {target!r} near {guess!r}")


# Each wire word: (field, bits, how a value v in LSBs before rounding is produced exactly) ->
# (state x, position ref, heading ref). The power-of-two LSBs scale exactly; the encoders and speeds
# (LSB 2 pi / 4096 rad, 2^-9 rad/s at a 0.2 m wheel) are searched for.
def _state(i: int, value: float) -> tuple[tuple[float, ...], float, float]:
    x = [0.0] * 6
    x[i] = value
    return tuple(x), 0.0, 0.0


ENC_SCALE = 1.0 / (R_M * ENC_LSB_RAD)
SPD_SCALE = 1.0 / (R_M * SPEED_LSB_RADPS)
WORDS: dict[str, tuple[int, Callable[[float], tuple[tuple[float, ...], float, float]]]] = {
    "pitch_raw": (16, lambda v: _state(0, v / 8192.0)),
    "pitch_rate_raw": (16, lambda v: _state(1, v / 1024.0)),
    "yaw_rate_raw": (16, lambda v: _state(5, v / 1024.0)),
    "enc_left_raw": (32, lambda v: _state(2, preimage(lambda a: a * ENC_SCALE - 0.0, v, v / ENC_SCALE))),
    "enc_right_raw": (32, lambda v: _state(2, preimage(lambda a: a * ENC_SCALE - 0.0, v, v / ENC_SCALE))),
    "speed_left_raw": (16, lambda v: _state(3, preimage(lambda a: a * SPD_SCALE - 0.0, v, v / SPD_SCALE))),
    "speed_right_raw": (16, lambda v: _state(3, preimage(lambda a: a * SPD_SCALE - 0.0, v, v / SPD_SCALE))),
    "position_ref_raw": (32, lambda v: ((0.0,) * 6, v / 1024.0, 0.0)),
    "heading_ref_raw": (16, lambda v: ((0.0,) * 6, 0.0, v / 4096.0)),
}


def _measure(field: str, v: float) -> int:
    x, pos, head = WORDS[field][1](v)
    raw = SM.measure(x, pos, head)
    batch = BATCH.measure(np.array([x]), pos, head)[0]
    assert list(batch) == list(raw), f"the batch sensor model disagrees with SensorModel at {field} = {v!r}"
    return int(getattr(raw, field))


def _ties(bits: int) -> list[tuple[float, int]]:
    """(value in LSBs before rounding, word): ties on both signs, their neighbours, and both ends."""
    top = (1 << (bits - 1)) - 1
    mid = 12345 if bits == 16 else 123456789
    return [
        (0.5, 1), (-0.5, 0), (2.5, 3), (-2.5, -2), (1.5, 2), (-1.5, -1),  # half up: towards +inf
        (mid + 0.5, mid + 1), (-(mid + 0.5), -mid),
        (math.nextafter(mid + 0.5, 0.0), mid), (math.nextafter(-(mid + 0.5), -math.inf), -mid - 1),
        (top - 0.5, top), (top + 0.25, top),  # the top word itself, and just above it
        (top + 0.5, top),  # the tie above the top rounds to top + 1: saturated
        (-(top + 0.5), -top),  # the tie below -top rounds up to -top exactly
        (-(top + 0.75), -top), (-(top + 1.5), -top),  # would round to the reserved minimum: saturated
        (8.0 * top, top), (-8.0 * top, -top),
    ]  # fmt: skip


@pytest.mark.parametrize("field", list(WORDS))
def test_every_sensor_word_rounds_half_up_and_saturates_symmetrically(field: str) -> None:
    bits = WORDS[field][0]
    for v, want in _ties(bits):
        assert _measure(field, v) == want, f"{field}: {v!r} LSB -> {want}"


@pytest.mark.parametrize(("pos_m", "want"), [(math.inf, INT32_MAX), (-math.inf, -INT32_MAX), (math.nan, INT32_MAX)])
def test_a_32_bit_word_saturates_infinities_and_nan_like_the_batch_model(pos_m: float, want: int) -> None:
    assert SM.measure((0.0,) * 6, pos_m, 0.0).position_ref_raw == want
    assert BATCH.measure(np.zeros((1, 6)), pos_m, 0.0)[0, 7] == want


def test_the_words_are_the_fields_of_the_raw_input() -> None:
    # Every field of the controller's input is a quantised word above (none left untested).
    assert set(WORDS) == set(RawInput._fields)


@pytest.mark.parametrize(("quantise", "bits"), [(quantise16, 16), (quantise32, 32)])
def test_the_batch_quantisers_round_half_up_and_saturate(quantise: Callable[[np.ndarray], np.ndarray],
                                                         bits: int) -> None:  # fmt: skip
    vals, want = zip(*_ties(bits), strict=True)
    np.testing.assert_array_equal(quantise(np.array(vals)), np.array(want))
    lo = INT16_MIN if bits == 16 else INT32_MIN
    assert lo not in quantise(np.array([-1e300, float(lo), lo - 0.5, -math.inf]))


def _refs(pos_m: float, head_rad: float) -> tuple[int, int]:
    scen = Scenario("refs", "", "", (0.0,) * 6, 1.0, setpoints=Setpoints(((0.0, pos_m, head_rad),)))
    return refs_raw(scen, 0.0)


@pytest.mark.parametrize(("lsbs", "want"), [(0.5, 1), (-0.5, 0), (2.5, 3), (-2.5, -2), (1000.5, 1001),
                                            (-1000.5, -1000), (math.nextafter(-0.5, -1.0), -1)])  # fmt: skip
def test_the_hil_loops_references_round_like_the_sensor_model(lsbs: float, want: int) -> None:
    # HostCommand carries the references the sensor model also quantises: both must give the same word.
    got = _refs(lsbs / 1024.0, lsbs / 4096.0)
    assert got == (want, want)
    assert got == (_measure("position_ref_raw", lsbs), _measure("heading_ref_raw", lsbs))


# ----------------------------------------------------------------------------------- IMU ----
IMU = ImuModel(Params(), 0.005, ideal=True)
GYRO_SCALE = 1.0 / IMU.part.gyro_lsb_radps


def _gyro(axis: str, v: float) -> int:
    """The gyro register for an exact pre-rounding value v (LSB): y senses x2, z senses -x6 at zero tilt."""
    x = [0.0] * 6
    if axis == "y":
        x[1] = preimage(lambda a: a * GYRO_SCALE, v, v / GYRO_SCALE)
        return IMU.sample(x, [0.0] * 6).gyro_y
    x[5] = preimage(lambda a: -a * GYRO_SCALE, v, -v / GYRO_SCALE)
    return IMU.sample(x, [0.0] * 6).gyro_z


@pytest.mark.parametrize("axis", ["y", "z"])
def test_the_imu_registers_round_half_up_and_saturate_to_the_full_int16(axis: str) -> None:
    # A chip register is plain two's complement: -32768 is a reading (the wire words above reserve it).
    for v, want in [(0.5, 1), (-0.5, 0), (2.5, 3), (-2.5, -2), (1000.5, 1001), (-1000.5, -1000),
                    (INT16_MAX + 0.5, INT16_MAX), (INT16_MIN - 0.5, INT16_MIN), (INT16_MIN + 0.5, INT16_MIN + 1),
                    (1e6, INT16_MAX), (-1e6, INT16_MIN)]:  # fmt: skip
        assert _gyro(axis, v) == want, f"gyro {axis}: {v!r} LSB -> {want}"


def test_the_imu_accelerometer_saturates_at_both_ends() -> None:
    up = IMU.sample([0.0] * 6, [0.0, 0.0, 0.0, 1e6, 0.0, 0.0])
    down = IMU.sample([0.0] * 6, [0.0, 0.0, 0.0, -1e6, 0.0, 0.0])
    assert {up.acc_x, down.acc_x} == {INT16_MAX, INT16_MIN}


# ------------------------------------------------------------------ twin (unsigned shift) ----
@pytest.mark.parametrize(
    ("v", "shift", "want"),
    [(0, 3, 0), (1, 1, 1), (3, 1, 2), (5, 1, 3), (3, 2, 1), (2, 2, 1), (1, 2, 0), (7, 3, 1), (11, 3, 1),
     (12, 3, 2), ((1 << 32) - 1, 1, 1 << 31), ((1 << 32) - 1, 32, 1), ((1 << 31) - 1, 32, 0), (9, 0, 9)],
)  # fmt: skip
def test_the_twins_unsigned_shift_rounds_half_up(v: int, shift: int, want: int) -> None:
    assert round_shift_u(v, shift) == want


# ---------------------------------------------------------------- float32 <-> Q (ODrive profile) ----
ONE = f32q.scale_for(1.0)


def _bits(x: float) -> int:
    return int(np.float32(x).view(np.uint32))


@pytest.mark.parametrize(
    ("v", "want"),
    [(2**24 + 1, 2.0**24), (2**24 + 3, 2.0**24 + 4), (-(2**24 + 1), -(2.0**24)), (-(2**24 + 3), -(2.0**24 + 4)),
     (2**25 + 2, 2.0**25), (2**25 + 6, 2.0**25 + 8), (2**24 + 2, 2.0**24 + 2), (2**31 - 1, 2.0**31)],
)  # fmt: skip
def test_f32q_encode_rounds_a_tie_to_the_even_float32(v: int, want: float) -> None:
    assert f32q.encode(v, ONE) == _bits(want)


@pytest.mark.parametrize(
    ("x", "want"),
    [(0.5, 1), (-0.5, -1), (1.5, 2), (-1.5, -2), (2.5, 3), (-2.5, -3), (1000.5, 1001), (-1000.5, -1001),
     (float(np.nextafter(np.float32(2.5), np.float32(0))), 2), (INT16_MAX + 0.25, INT16_MAX),
     (-(INT16_MAX + 0.25), -INT16_MAX)],
)  # fmt: skip
def test_f32q_decode_rounds_a_tie_away_from_zero(x: float, want: int) -> None:
    assert float(np.float32(x)) == x  # exact in float32: the value decoded is the one written here
    assert f32q.decode(_bits(x), ONE, INT16_MAX) == (f32q.Status.OK, want)


@pytest.mark.parametrize("x", [INT16_MAX + 0.5, -(INT16_MAX + 0.5), 1e6, -1e6])
def test_f32q_decode_refuses_what_rounds_beyond_the_limit(x: float) -> None:
    # Beyond +-limit is a rejection the firmware counts (RANGE), not a saturation.
    assert f32q.decode(_bits(x), ONE, INT16_MAX) == (f32q.Status.RANGE, 0)
