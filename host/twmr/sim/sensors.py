"""Sensor model: plant state -> the raw sensor integers of docs/interfaces.md, and their exact decoding.

Conventions (docs/interfaces.md, "Sensor to state mapping"): the wheel
encoders measure the wheel angle *relative to the chassis*, so with R the
wheel radius and D the track width the left/right encoder angles are
``(x3 +- D x5 / 2) / R - x1`` and the relative wheel speeds
``(x4 +- D x6 / 2) / R - x2``. Every value is quantised by rounding half up to
the nearest LSB (``floor(v / lsb + 1/2)``) and saturated symmetrically to +-(2^(n-1) - 1):
the DBC reserves the most negative value of each type as invalid.

The model converts with the *nominal* geometry the firmware also uses, so the
decoded state equals the plant state up to quantisation; the thesis'
parameter variations act on the dynamics only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from twmr.sim.plant import FloatArray

#: LSBs of the wire contract (docs/interfaces.md).
PITCH_LSB_RAD = 2.0**-13
RATE_LSB_RADPS = 2.0**-10
ENC_LSB_RAD = 2.0 * math.pi / 4096.0
SPEED_LSB_RADPS = 2.0**-9
POSITION_REF_LSB_M = 2.0**-10
HEADING_REF_LSB_RAD = 2.0**-12
TORQUE_LSB_NM = 2.0**-8

#: Fraction bits of the power-of-two LSBs (the encoder LSB is not a power of two).
PITCH_FRAC = 13
RATE_FRAC = 10
SPEED_FRAC = 9
POSITION_REF_FRAC = 10
HEADING_REF_FRAC = 12
TORQUE_FRAC = 8

INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class RawInput(NamedTuple):
    """``oismc_input`` of firmware/core/oismc.h: the raw sensor and setpoint integers, in struct order."""

    pitch_raw: int
    pitch_rate_raw: int
    yaw_rate_raw: int
    enc_left_raw: int
    enc_right_raw: int
    speed_left_raw: int
    speed_right_raw: int
    position_ref_raw: int
    heading_ref_raw: int


#: (field, bits) of RawInput: C type widths, used for saturation and for random test vectors.
RAW_FIELDS: tuple[tuple[str, int], ...] = (
    ("pitch_raw", 16),
    ("pitch_rate_raw", 16),
    ("yaw_rate_raw", 16),
    ("enc_left_raw", 32),
    ("enc_right_raw", 32),
    ("speed_left_raw", 16),
    ("speed_right_raw", 16),
    ("position_ref_raw", 32),
    ("heading_ref_raw", 16),
)


def _q16(v: float) -> int:
    """Round half up to an integer and saturate to +-INT16_MAX (the DBC reserves -32768 as invalid)."""
    n = math.floor(v + 0.5)
    return -INT16_MAX if n < -INT16_MAX else INT16_MAX if n > INT16_MAX else n


def _q32(v: float) -> int:
    """Round half up to an integer and saturate to +-INT32_MAX (the DBC reserves INT32_MIN as invalid)."""
    if not v < 2.0**31:
        return INT32_MAX
    if not v > -(2.0**31):
        return -INT32_MAX
    n = math.floor(v + 0.5)
    return -INT32_MAX if n < -INT32_MAX else INT32_MAX if n > INT32_MAX else n


class SensorModel:
    """Raw sensor integers from the plant state (IMU, wheel encoders and speeds) plus the setpoints.

    Parameters
    ----------
    r_m : wheel radius R used for the encoder geometry.
    d_m : track width D.
    """

    def __init__(self, r_m: float, d_m: float) -> None:
        self.r_m = float(r_m)
        self.d_m = float(d_m)
        self._enc_scale = 1.0 / (self.r_m * ENC_LSB_RAD)  # counts per metre of wheel travel
        self._enc_tilt = 1.0 / ENC_LSB_RAD  # counts per rad of tilt
        self._spd_scale = 1.0 / (self.r_m * SPEED_LSB_RADPS)
        self._spd_tilt = 1.0 / SPEED_LSB_RADPS
        self._half_d = 0.5 * self.d_m

    def measure(self, x: FloatArray | tuple[float, ...], position_ref_m: float, heading_ref_rad: float) -> RawInput:
        """The raw input the firmware receives for plant state ``x`` and the given setpoints."""
        x1, x2, x3, x4, x5, x6 = (float(v) for v in x)
        hd = self._half_d
        enc_l = (x3 + hd * x5) * self._enc_scale - x1 * self._enc_tilt
        enc_r = (x3 - hd * x5) * self._enc_scale - x1 * self._enc_tilt
        spd_l = (x4 + hd * x6) * self._spd_scale - x2 * self._spd_tilt
        spd_r = (x4 - hd * x6) * self._spd_scale - x2 * self._spd_tilt
        return RawInput(
            _q16(x1 * 8192.0),
            _q16(x2 * 1024.0),
            _q16(x6 * 1024.0),
            _q32(enc_l),
            _q32(enc_r),
            _q16(spd_l),
            _q16(spd_r),
            _q32(position_ref_m * 1024.0),
            _q16(heading_ref_rad * 4096.0),
        )

    def decode_error_state(self, raw: RawInput) -> FloatArray:
        """Exact (float64) error state ``e = x - x_ref`` from a raw input, by the interfaces.md mapping."""
        r = self.r_m
        pitch = raw.pitch_raw * PITCH_LSB_RAD
        rate = raw.pitch_rate_raw * RATE_LSB_RADPS
        enc_mean = 0.5 * (raw.enc_left_raw + raw.enc_right_raw) * ENC_LSB_RAD
        spd_mean = 0.5 * (raw.speed_left_raw + raw.speed_right_raw) * SPEED_LSB_RADPS
        return np.array(
            [
                pitch,
                rate,
                r * (enc_mean + pitch) - raw.position_ref_raw * POSITION_REF_LSB_M,
                r * (spd_mean + rate),
                r * (raw.enc_left_raw - raw.enc_right_raw) * ENC_LSB_RAD / self.d_m
                - raw.heading_ref_raw * HEADING_REF_LSB_RAD,
                raw.yaw_rate_raw * RATE_LSB_RADPS,
            ]
        )
