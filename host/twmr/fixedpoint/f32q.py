"""Bit-exact Python mirror of ``firmware/core/f32q.h``: IEEE-754 binary32 <-> Q-format integers, integer only.

ODrive's CANSimple carries float32 (turns, turns/s, N*m); the controller's
inputs and outputs are integers in the wire units of docs/interfaces.md.
A scale ``x -> x * K * 2^-k`` (``Scale``; K a uint32 with 32 significant bits,
computed by ``scale_for``) converts between them:

* ``decode(bits, scale, limit)``: ``round(|x| K 2^-k)`` with ties away from
  zero, then the sign of x. NaN, +-inf, denormals and results beyond
  ``+-limit`` are rejected with a ``Status`` (the firmware counts them per
  class); +-0 gives 0.
* ``encode(v, scale)``: the exact product ``v K 2^-k`` rounded once to the
  nearest binary32, ties to even (what ``numpy.float32`` of the exact value
  gives; the tests use numpy as the oracle).

``bus_scales(bus)`` gives the three scales of the ODrive profile from the
design file: encoder counts (4096 per wheel revolution) per motor turn,
speed LSBs (2^-9 rad/s at the wheel) per motor turn/s, and motor N*m per
torque LSB (2^-8 N*m at the wheel). Directions are applied as an exact sign
flip of the float (``negate``), not folded into the scales.
"""

from __future__ import annotations

import enum
import math
from fractions import Fraction
from typing import NamedTuple

from twmr.control.designfile import BusConfig
from twmr.errors import CodegenError
from twmr.sim.sensors import ENC_LSB_RAD, INT16_MAX, INT32_MAX, SPEED_FRAC, TORQUE_FRAC

SIGN_BIT = 0x80000000
EXP_MASK = 0x7F800000
FRAC_MASK = 0x007FFFFF
HIDDEN_BIT = 0x00800000
EXP_BIAS_MANT = 150
#: Largest shift ``encode`` accepts: keeps every nonzero result a normal float32.
K_SHIFT_MAX = 126


class Status(enum.IntEnum):
    """``f32q_status``."""

    OK = 0
    NAN = 1
    INF = 2
    DENORMAL = 3
    RANGE = 4


class Scale(NamedTuple):
    """``f32q_scale``: x -> x * k_mul * 2^-k_shift."""

    k_mul: int
    k_shift: int

    @property
    def value(self) -> Fraction:
        """The exact scale this pair represents."""
        return Fraction(self.k_mul, 1 << self.k_shift)


def scale_for(real: float | Fraction) -> Scale:
    """The Scale nearest ``real`` (> 0) with K in [2^31, 2^32): 32 significant bits, rounding half up."""
    r = Fraction(real)
    if r <= 0:
        raise CodegenError(f"an f32q scale must be positive, got {float(r):g}")
    k = 31 - _floor_log2(r)
    k_mul = math.floor(r * Fraction(2) ** k + Fraction(1, 2))
    if k_mul >= 1 << 32:  # rounded up to 2^32
        k_mul >>= 1
        k -= 1
    if not 0 <= k <= K_SHIFT_MAX:
        raise CodegenError(f"scale {float(r):g} cannot be represented as K * 2^-k with 0 <= k <= {K_SHIFT_MAX}")
    return Scale(k_mul, k)


def _floor_log2(r: Fraction) -> int:
    n = r.numerator.bit_length() - r.denominator.bit_length()
    return n if Fraction(2) ** n <= r else n - 1


def classify(bits: int) -> Status:
    """The rejection class of a float32 bit pattern before scaling (OK for normal numbers and +-0)."""
    e = (bits & EXP_MASK) >> 23
    f = bits & FRAC_MASK
    if e == 0xFF:
        return Status.NAN if f else Status.INF
    if e == 0 and f:
        return Status.DENORMAL
    return Status.OK


def decode(bits: int, scale: Scale, limit: int) -> tuple[Status, int]:
    """``f32q_decode``: (status, value); value is 0 when rejected (the C writes nothing)."""
    e = (bits & EXP_MASK) >> 23
    f = bits & FRAC_MASK
    if e == 0xFF:
        return (Status.NAN if f else Status.INF), 0
    if e == 0:
        return (Status.DENORMAL, 0) if f else (Status.OK, 0)
    p = (f | HIDDEN_BIT) * scale.k_mul
    s = EXP_BIAS_MANT + scale.k_shift - e
    if s <= 0:
        if s < -8 or p > (limit >> -s):
            return Status.RANGE, 0
        mag = p << -s
    elif s >= 58:
        mag = 0
    else:
        mag = (p + (1 << (s - 1))) >> s
    if mag > limit:
        return Status.RANGE, 0
    return Status.OK, (-mag if bits & SIGN_BIT else mag)


def encode(v: int, scale: Scale) -> int:
    """``f32q_encode``: the float32 bits of v * K * 2^-k, round to nearest, ties to even."""
    prod = v * scale.k_mul
    sign = SIGN_BIT if prod < 0 else 0
    a = -prod if prod < 0 else prod
    if a == 0:
        return 0
    n = a.bit_length()
    if n <= 24:
        m = a << (24 - n)
    else:
        sh = n - 24
        rem = a & ((1 << sh) - 1)
        half = 1 << (sh - 1)
        m = a >> sh
        if rem > half or (rem == half and m & 1):
            m += 1
            if m == 1 << 24:
                m >>= 1
                n += 1
    biased = n - 1 - scale.k_shift + 127
    return sign | (biased << 23) | (m & FRAC_MASK)


def negate(bits: int) -> int:
    """``f32q_negate``: flip the sign bit."""
    return bits ^ SIGN_BIT


class BusScales(NamedTuple):
    """The ODrive profile's conversions (``bus_config.h``: ``BUS_SCALE_POS`` etc.) and their limits."""

    pos: Scale  # motor turns -> enc_*_raw counts (4096 per wheel turn)
    vel: Scale  # motor turns/s -> speed_*_raw (2^-9 rad/s at the wheel)
    torque: Scale  # torque_raw (2^-8 N*m at the wheel) -> motor N*m
    pos_limit: int
    vel_limit: int


def bus_scales(bus: BusConfig) -> BusScales:
    """The three scales for ``bus`` (its gear ratio; directions are applied by ``negate``)."""
    g = Fraction(bus.gear_ratio)
    counts_per_wheel_turn = Fraction(2) * Fraction(math.pi) / Fraction(ENC_LSB_RAD)  # 4096 exactly
    if counts_per_wheel_turn != 4096:
        raise CodegenError("the encoder LSB is no longer 2*pi/4096 rad: f32q.bus_scales needs revising")
    return BusScales(
        pos=scale_for(Fraction(4096) / g),
        vel=scale_for(Fraction(2) * Fraction(math.pi) * 2**SPEED_FRAC / g),
        torque=scale_for(Fraction(1, 2**TORQUE_FRAC) / g),
        pos_limit=INT32_MAX,
        vel_limit=INT16_MAX,
    )
