"""Bit-exact Python twin of the fixed-point OISMC core (firmware/core/oismc.c), on Python ints.

The specification is docs/fixed-point.md; in short: signals are W-bit words
(W = 32 or 16) with per-signal fraction bits proposed from declared ranges;
every multiply-accumulate is a linear map ``narrow(sum c_j x_j, n)`` whose
coefficients cannot overflow the 2W-bit accumulator for any input; narrowing
rounds half up (``(v + 2^(n-1)) >> n``, arithmetic shift) and saturates to
``+-(2^(W-1) - 1)``, every clamp is flagged and counted; the relay
``s / (|s| + delta)`` works on magnitudes normalised to 14 bits with an exact
floor ``isqrt`` and an unsigned (truncating) 32-bit division whose divisor is
>= 1 by construction.

``step`` mirrors ``oismc_step`` line for line (same names: ``cfg``, ``st``,
``inp``, ``out`` for ``cfg_p``, ``st_p``, ``in_p``, ``out_p``); ``OismcState``
and ``OismcOutput`` have the C structs' field names, so every state word can
be compared with the C. ``TwinController`` puts the twin behind the raw
interface of ``twmr.sim.sampled``. Python ints never overflow, so the twin also
asserts nothing about overflow: the C's freedom from overflow is proved by the
generator's bounds (``twmr.fixedpoint.formats``) and checked under UBSan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from twmr.fixedpoint.formats import FixedPointDesign, OismcConfig
from twmr.sim.sensors import TORQUE_LSB_NM, RawInput

OISMC_SMOOTHING_RELAY = 0
OISMC_SMOOTHING_SATURATION = 1
OISMC_SMOOTHING_SIGN = 2
OISMC_PHI_FRAC_BITS = 14
OISMC_NORM_BITS = 14


def OISMC_FLAG_E(j: int) -> int:
    """Bit of e[j] in saturation_flags."""
    return 1 << j


def OISMC_FLAG_UE(i: int) -> int:
    """Bit of u_e[i]."""
    return 1 << (6 + i)


def OISMC_FLAG_S(i: int) -> int:
    """Bit of s[i]."""
    return 1 << (8 + i)


def OISMC_FLAG_US(i: int) -> int:
    """Bit of u_s[i]."""
    return 1 << (10 + i)


def OISMC_FLAG_P(i: int) -> int:
    """Bit of p[i]."""
    return 1 << (12 + i)


def OISMC_FLAG_TORQUE_LIMIT(i: int) -> int:
    """Bit of the torque limit on wheel i."""
    return 1 << (14 + i)


_U32 = 0xFFFFFFFF


@dataclass
class OismcState:
    """``oismc_state``: the persistent words (s, p, primed, counters) and the last step's intermediates."""

    s: list[int] = field(default_factory=lambda: [0, 0])
    p: list[int] = field(default_factory=lambda: [0, 0])
    e: list[int] = field(default_factory=lambda: [0] * 6)
    u_e: list[int] = field(default_factory=lambda: [0, 0])
    u_s: list[int] = field(default_factory=lambda: [0, 0])
    phi: list[int] = field(default_factory=lambda: [0, 0])
    norm_shift: int = 0
    root: int = 0
    den: int = 0
    saturation_count: int = 0
    saturation_flags: int = 0
    primed: int = 0

    def words(self) -> list[int]:
        """Every state word in ``STATE_WORDS`` order (the harness prints the same)."""
        return [
            *self.s,
            *self.p,
            *self.e,
            *self.u_e,
            *self.u_s,
            *self.phi,
            self.norm_shift,
            self.root,
            self.den,
            self.saturation_count,
            self.saturation_flags,
            self.primed,
        ]


#: Names of ``OismcState.words()`` (C expressions).
STATE_WORDS = (
    "s[0]",
    "s[1]",
    "p[0]",
    "p[1]",
    *(f"e[{j}]" for j in range(6)),
    "u_e[0]",
    "u_e[1]",
    "u_s[0]",
    "u_s[1]",
    "phi[0]",
    "phi[1]",
    "norm_shift",
    "root",
    "den",
    "saturation_count",
    "saturation_flags",
    "primed",
)


@dataclass
class OismcOutput:
    """``oismc_output``."""

    torque_raw: list[int] = field(default_factory=lambda: [0, 0])
    s_raw: list[int] = field(default_factory=lambda: [0, 0])
    saturation_count: int = 0
    saturation_flags: int = 0

    def words(self) -> list[int]:
        """Every output word in ``OUTPUT_WORDS`` order."""
        return [*self.torque_raw, *self.s_raw, self.saturation_count, self.saturation_flags]


OUTPUT_WORDS = ("torque_raw[0]", "torque_raw[1]", "s_raw[0]", "s_raw[1]", "saturation_count", "saturation_flags")


# ---------------------------------------------------------------- primitives (oismc.c statics) ----
def saturated(st: OismcState, flag: int) -> None:
    """A clamp happened: flag it and count it (uint32, wraps)."""
    st.saturation_flags |= flag
    st.saturation_count = (st.saturation_count + 1) & _U32


def round_shift(v: int, shift: int) -> int:
    """(v + 2^(shift-1)) >> shift (arithmetic shift: Python's >> floors, like gcc's on negative ints)."""
    if shift == 0:
        return v
    return (v + (1 << (shift - 1))) >> shift


def narrow(acc: int, shift: int, st: OismcState, flag: int, wmax: int) -> int:
    """clamp(round_shift(acc, shift), -wmax, wmax), counted."""
    v = round_shift(acc, shift)
    if v > wmax:
        v = wmax
        saturated(st, flag)
    elif v < -wmax:
        v = -wmax
        saturated(st, flag)
    return v


def magnitude(v: int) -> int:
    """|v| (the C computes it in uint32)."""
    return -v if v < 0 else v


def round_shift_u(v: int, shift: int) -> int:
    """Unsigned round-half-up shift."""
    if shift == 0:
        return v
    return (v + (1 << (shift - 1))) >> shift


def bitlen32(v: int) -> int:
    """Number of significant bits."""
    return v.bit_length()


def isqrt32(q: int) -> int:
    """floor(sqrt(q)) (the C's digit-by-digit method gives exactly this)."""
    return math.isqrt(q)


def dot6(c: tuple[int, ...], x: list[int]) -> int:
    """sum_j c_j x_j over six terms."""
    return c[0] * x[0] + c[1] * x[1] + c[2] * x[2] + c[3] * x[3] + c[4] * x[4] + c[5] * x[5]


# ---------------------------------------------------------------------------------- the step ----
def reset(st: OismcState) -> None:
    """``oismc_reset``: zero everything; the next step captures x(0)."""
    st.s = [0, 0]
    st.p = [0, 0]
    st.u_e = [0, 0]
    st.u_s = [0, 0]
    st.phi = [0, 0]
    st.e = [0] * 6
    st.norm_shift = 0
    st.root = 0
    st.den = 0
    st.saturation_count = 0
    st.saturation_flags = 0
    st.primed = 0


def step(cfg: OismcConfig, st: OismcState, inp: RawInput, out: OismcOutput) -> None:
    """``oismc_step``: one control step, mirroring firmware/core/oismc.c."""
    wmax = (1 << (cfg.word_bits - 1)) - 1
    st.saturation_flags = 0

    # 1. error state e = x - x_ref from the raw integers
    e = st.e
    e[0] = narrow(cfg.in_tilt_pitch * inp.pitch_raw, cfg.in_shift[0], st, OISMC_FLAG_E(0), wmax)
    e[1] = narrow(cfg.in_rate_pitch_rate * inp.pitch_rate_raw, cfg.in_shift[1], st, OISMC_FLAG_E(1), wmax)
    e[2] = narrow(
        cfg.in_pos_enc_left * inp.enc_left_raw
        + cfg.in_pos_enc_right * inp.enc_right_raw
        + cfg.in_pos_pitch * inp.pitch_raw
        + cfg.in_pos_ref * inp.position_ref_raw,
        cfg.in_shift[2],
        st,
        OISMC_FLAG_E(2),
        wmax,
    )
    e[3] = narrow(
        cfg.in_vel_speed_left * inp.speed_left_raw
        + cfg.in_vel_speed_right * inp.speed_right_raw
        + cfg.in_vel_pitch_rate * inp.pitch_rate_raw,
        cfg.in_shift[3],
        st,
        OISMC_FLAG_E(3),
        wmax,
    )
    e[4] = narrow(
        cfg.in_yaw_enc_left * inp.enc_left_raw
        + cfg.in_yaw_enc_right * inp.enc_right_raw
        + cfg.in_yaw_ref * inp.heading_ref_raw,
        cfg.in_shift[4],
        st,
        OISMC_FLAG_E(4),
        wmax,
    )
    e[5] = narrow(cfg.in_yaw_rate * inp.yaw_rate_raw, cfg.in_shift[5], st, OISMC_FLAG_E(5), wmax)

    # 2. nominal torque u_e = -K e
    for i in range(2):
        st.u_e[i] = narrow(dot6(cfg.ue_e[i], e), cfg.ue_shift, st, OISMC_FLAG_UE(i), wmax)

    # 3. sliding variable
    for i in range(2):
        if st.primed != 0:
            st.s[i] = narrow(
                dot6(cfg.s_e[i], e) + cfg.s_s[i] * st.s[i] + cfg.s_p[i] * st.p[i],
                cfg.s_shift,
                st,
                OISMC_FLAG_S(i),
                wmax,
            )
        else:
            st.s[i] = 0

    # 4. relay on normalised magnitudes
    a0 = magnitude(st.s[0])
    a1 = magnitude(st.s[1])
    m = a0 if a0 > a1 else a1
    n = 0 if m < (1 << OISMC_NORM_BITS) else bitlen32(m) - OISMC_NORM_BITS
    b0 = round_shift_u(a0, n)
    b1 = round_shift_u(a1, n)
    r = isqrt32(b0 * b0 + b1 * b1)
    d = round_shift_u(cfg.delta_raw, n)
    if cfg.smoothing == OISMC_SMOOTHING_SATURATION:
        den = r if r > d else d
    elif cfg.smoothing == OISMC_SMOOTHING_SIGN:
        den = r
    else:
        den = r + d
    st.norm_shift = n
    st.root = r
    st.den = den
    if den == 0:
        st.phi[0] = 0
        st.phi[1] = 0
    else:
        q0 = (b0 << OISMC_PHI_FRAC_BITS) // den  # non-negative: floor == C's truncation
        q1 = (b1 << OISMC_PHI_FRAC_BITS) // den
        st.phi[0] = -q0 if st.s[0] < 0 else q0
        st.phi[1] = -q1 if st.s[1] < 0 else q1

    # 5. switching torque
    for i in range(2):
        st.u_s[i] = narrow(
            cfg.us_phi[i][0] * st.phi[0]
            + cfg.us_phi[i][1] * st.phi[1]
            + cfg.us_s[i][0] * st.s[0]
            + cfg.us_s[i][1] * st.s[1],
            cfg.us_shift,
            st,
            OISMC_FLAG_US(i),
            wmax,
        )

    # 6. torque in wire units, clamped to the limit
    lim = cfg.torque_limit_raw
    for i in range(2):
        v = round_shift(cfg.t_ue[i] * st.u_e[i] + cfg.t_us[i] * st.u_s[i], cfg.t_shift)
        if v > lim:
            v = lim
            saturated(st, OISMC_FLAG_TORQUE_LIMIT(i))
        elif v < -lim:
            v = -lim
            saturated(st, OISMC_FLAG_TORQUE_LIMIT(i))
        out.torque_raw[i] = v

    # 7. prediction
    for i in range(2):
        st.p[i] = narrow(
            dot6(cfg.p_e[i], e) + cfg.p_ue[i][0] * st.u_e[0] + cfg.p_ue[i][1] * st.u_e[1],
            cfg.p_shift,
            st,
            OISMC_FLAG_P(i),
            wmax,
        )
    st.primed = 1

    out.s_raw[0] = st.s[0]
    out.s_raw[1] = st.s[1]
    out.saturation_count = st.saturation_count
    out.saturation_flags = st.saturation_flags & 0xFFFF


class TwinController:
    """The twin behind ``twmr.sim.sampled``'s raw interface: ``RawInput -> torque (N*m)``.

    ``record=True`` keeps ``(state words before, input)`` per step, the
    vectors that ``twmr verify`` replays through the C harness.
    """

    def __init__(self, fx: FixedPointDesign | OismcConfig, *, record: bool = False) -> None:
        self.cfg = fx.config if isinstance(fx, FixedPointDesign) else fx
        self.st = OismcState()
        self.out = OismcOutput()
        self.record = record
        self.trace: list[tuple[list[int], RawInput]] = []
        self.outputs: list[list[int]] = []

    def reset(self) -> None:
        """``oismc_reset``."""
        reset(self.st)

    def __call__(self, raw: RawInput) -> tuple[float, float]:
        if self.record:
            self.trace.append((self.st.words(), raw))
        step(self.cfg, self.st, raw, self.out)
        if self.record:
            self.outputs.append(self.out.words() + self.st.words())
        t = self.out.torque_raw
        return t[0] * TORQUE_LSB_NM, t[1] * TORQUE_LSB_NM


# ------------------------------------------------------------------ vectorised twin (numpy) ----
#: Columns of a vector record (``twmr verify`` and the harness): the 9 raw inputs, then the state before.
VECTOR_WORDS = (*RawInput._fields, "primed", "s[0]", "s[1]", "p[0]", "p[1]", "saturation_count")
#: Columns of a result record: outputs, state after, and the harness' word length.
RESULT_WORDS = (*OUTPUT_WORDS, *STATE_WORDS, "word_bits")


def step_batch(cfg: OismcConfig, vec: np.ndarray) -> np.ndarray:
    """``step`` on many independent (input, state) records at once, exactly (numpy int64).

    ``vec`` is ``(n, 15)`` int64 in ``VECTOR_WORDS`` order; the result is
    ``(n, 29)`` int64 in ``RESULT_WORDS`` order (unsigned words as
    non-negative values). int64 is exact here because the generator bounded
    every accumulator, including the rounding constant, below 2^63 (and, for
    W = 16, below 2^31); the relay's values stay below 2^32. The scalar
    ``step`` is the line-for-line mirror; this is the same arithmetic, column
    by column, for the million-vector comparison.
    """
    v = np.asarray(vec, dtype=np.int64)
    n = v.shape[0]
    wmax = (1 << (cfg.word_bits - 1)) - 1
    flags = np.zeros(n, dtype=np.int64)
    count = v[:, 14].copy()

    def narrow_b(acc: np.ndarray, shift: int, bit: int, lim: int = wmax) -> np.ndarray:
        nonlocal flags, count
        r = acc if shift == 0 else (acc + (1 << (shift - 1))) >> shift
        sat = (r > lim) | (r < -lim)
        flags = flags | np.where(sat, bit, 0)
        count = count + sat
        return np.clip(r, -lim, lim)

    pitch, rate, yaw_rate, enc_l, enc_r, spd_l, spd_r, pos_ref, head_ref = (v[:, j] for j in range(9))
    primed = v[:, 9] != 0
    e = [
        narrow_b(cfg.in_tilt_pitch * pitch, cfg.in_shift[0], OISMC_FLAG_E(0)),
        narrow_b(cfg.in_rate_pitch_rate * rate, cfg.in_shift[1], OISMC_FLAG_E(1)),
        narrow_b(
            cfg.in_pos_enc_left * enc_l
            + cfg.in_pos_enc_right * enc_r
            + cfg.in_pos_pitch * pitch
            + cfg.in_pos_ref * pos_ref,
            cfg.in_shift[2],
            OISMC_FLAG_E(2),
        ),
        narrow_b(
            cfg.in_vel_speed_left * spd_l + cfg.in_vel_speed_right * spd_r + cfg.in_vel_pitch_rate * rate,
            cfg.in_shift[3],
            OISMC_FLAG_E(3),
        ),
        narrow_b(
            cfg.in_yaw_enc_left * enc_l + cfg.in_yaw_enc_right * enc_r + cfg.in_yaw_ref * head_ref,
            cfg.in_shift[4],
            OISMC_FLAG_E(4),
        ),
        narrow_b(cfg.in_yaw_rate * yaw_rate, cfg.in_shift[5], OISMC_FLAG_E(5)),
    ]

    def dot6_b(c: tuple[int, ...]) -> np.ndarray:
        return c[0] * e[0] + c[1] * e[1] + c[2] * e[2] + c[3] * e[3] + c[4] * e[4] + c[5] * e[5]

    u_e = [narrow_b(dot6_b(cfg.ue_e[i]), cfg.ue_shift, OISMC_FLAG_UE(i)) for i in range(2)]
    s_old = [v[:, 10], v[:, 11]]
    p_old = [v[:, 12], v[:, 13]]
    s = []
    for i in range(2):
        acc = dot6_b(cfg.s_e[i]) + cfg.s_s[i] * s_old[i] + cfg.s_p[i] * p_old[i]
        # The C skips the map when not primed (no flag, no count): mask the accumulator first.
        upd = narrow_b(np.where(primed, acc, 0), cfg.s_shift, OISMC_FLAG_S(i))
        s.append(np.where(primed, upd, 0))

    a0, a1 = np.abs(s[0]), np.abs(s[1])
    m = np.maximum(a0, a1)
    bitlen = np.frexp(m.astype(np.float64))[1].astype(np.int64)  # exact: m < 2^53
    nsh = np.where(m < (1 << OISMC_NORM_BITS), 0, bitlen - OISMC_NORM_BITS)
    half = np.where(nsh > 0, np.left_shift(1, np.maximum(nsh - 1, 0)), 0)
    b0 = (a0 + half) >> nsh
    b1 = (a1 + half) >> nsh
    q = b0 * b0 + b1 * b1
    r = np.floor(np.sqrt(q.astype(np.float64))).astype(np.int64)
    r = r - (r * r > q)
    r = r + ((r + 1) * (r + 1) <= q)
    d = (cfg.delta_raw + half) >> nsh
    if cfg.smoothing == OISMC_SMOOTHING_SATURATION:
        den = np.maximum(r, d)
    elif cfg.smoothing == OISMC_SMOOTHING_SIGN:
        den = r
    else:
        den = r + d
    safe = np.maximum(den, 1)
    q0 = np.where(den == 0, 0, (b0 << OISMC_PHI_FRAC_BITS) // safe)
    q1 = np.where(den == 0, 0, (b1 << OISMC_PHI_FRAC_BITS) // safe)
    phi = [np.where(s[0] < 0, -q0, q0), np.where(s[1] < 0, -q1, q1)]

    u_s = [
        narrow_b(
            cfg.us_phi[i][0] * phi[0] + cfg.us_phi[i][1] * phi[1] + cfg.us_s[i][0] * s[0] + cfg.us_s[i][1] * s[1],
            cfg.us_shift,
            OISMC_FLAG_US(i),
        )
        for i in range(2)
    ]
    torque = [
        narrow_b(
            cfg.t_ue[i] * u_e[i] + cfg.t_us[i] * u_s[i],
            cfg.t_shift,
            OISMC_FLAG_TORQUE_LIMIT(i),
            cfg.torque_limit_raw,
        )
        for i in range(2)
    ]
    p = [
        narrow_b(dot6_b(cfg.p_e[i]) + cfg.p_ue[i][0] * u_e[0] + cfg.p_ue[i][1] * u_e[1], cfg.p_shift, OISMC_FLAG_P(i))
        for i in range(2)
    ]
    count = count & _U32
    out = np.empty((n, len(RESULT_WORDS)), dtype=np.int64)
    cols = [
        *torque,
        *s,
        count,
        flags,
        *s,
        *p,
        *e,
        *u_e,
        *u_s,
        *phi,
        nsh,
        r,
        den,
        count,
        flags,
        np.ones(n, dtype=np.int64),
        np.full(n, cfg.word_bits, dtype=np.int64),
    ]
    for j, col in enumerate(cols):
        out[:, j] = col
    return out


def step_vectors(cfg: OismcConfig, vec: np.ndarray) -> np.ndarray:
    """The scalar ``step`` on each record of ``vec`` (same layout as ``step_batch``): the line-for-line reference."""
    v = np.asarray(vec, dtype=np.int64)
    out = np.empty((v.shape[0], len(RESULT_WORDS)), dtype=np.int64)
    st = OismcState()
    o = OismcOutput()
    for k, row in enumerate(v.tolist()):
        inp = RawInput(*row[:9])
        st.primed, st.s, st.p, st.saturation_count = int(row[9] != 0), [row[10], row[11]], [row[12], row[13]], row[14]
        # Intermediates start as the harness' garbage pattern: step must overwrite all of them.
        st.e, st.u_e, st.u_s, st.phi = [7] * 6, [7, 7], [7, 7], [7, 7]
        st.norm_shift = st.root = st.den = st.saturation_flags = 7
        step(cfg, st, inp, o)
        out[k, :-1] = o.words() + st.words()
        out[k, -1] = cfg.word_bits
    return out
