"""The fixed-point twin on B independent runs at once: numpy int64 arrays, bit-exact to ``twmr.mirror.twin.step``.

``BatchTwin`` keeps one ``oismc_state`` per run as (B,) int64 columns and
steps all of them with the arithmetic of docs/fixed-point.md sections 3-6:
the same linear maps (integer coefficients of ``OismcConfig``), the same
round-half-up narrowing with saturation flags and the uint32 saturation
counter, the same relay (normalised magnitudes, exact floor isqrt, truncating
division). The tests compare every state and output word with the scalar
twin on random batches, the verifier's edge table and saturating inputs.

Why int64 cannot overflow (the accumulator argument of the C, section 4):
every map's coefficients were chosen by ``twmr.fixedpoint.formats.build_map`` so that
``sum_j |c_j| XMAX_j + 2^(n-1) <= 2^(ACC_BITS-1) - 1`` for *every* input of
the inputs' C types (``LinearMap.worst_case``). ACC_BITS is 64 for W = 32
(and for the input stage), 32 for W = 16, so every partial sum, in any order,
fits int64: numpy's wrapping int64 arithmetic is exact here. The inputs meet
their type bounds because the raw sensor words come from the sensor model
(saturated to +-(2^15 - 1) / +-(2^31 - 1)) and every state word is produced by
a narrowing (|v| <= WMAX). ``check_inputs`` asserts the raw bounds; the relay
works on values below 2^32 (``b_i <= 2^14``, ``q <= 2^29``, ``b_i 2^14 <= 2^28``).
"""

from __future__ import annotations

import numpy as np

from twmr.fixedpoint.formats import FixedPointDesign, OismcConfig
from twmr.mirror.twin import (
    OISMC_NORM_BITS,
    OISMC_PHI_FRAC_BITS,
    OISMC_SMOOTHING_SATURATION,
    OISMC_SMOOTHING_SIGN,
)
from twmr.sim.sensors import RAW_FIELDS, TORQUE_LSB_NM

_U32 = 0xFFFFFFFF
#: XMAX of each raw input column (RawInput order): the C type holds [-XMAX, XMAX - 1].
RAW_BOUNDS = np.array([(1 << (bits - 1)) for _, bits in RAW_FIELDS], dtype=np.int64)


def _isqrt(q: np.ndarray) -> np.ndarray:
    """floor(sqrt(q)) for 0 <= q < 2^52, exactly (float estimate plus one correction each way)."""
    r = np.floor(np.sqrt(q.astype(np.float64))).astype(np.int64)
    r -= r * r > q
    r += (r + 1) * (r + 1) <= q
    return r


class BatchTwin:
    """``oismc_state`` of B runs and ``oismc_step`` on all of them (docs/fixed-point.md).

    Attributes (all (B,) int64): ``s``, ``p`` (2 x B), ``primed``, ``saturation_count`` (uint32 values),
    ``saturation_flags`` of the last step, and the last step's intermediates ``e`` (6 x B), ``u_e``,
    ``u_s``, ``phi`` (2 x B), ``norm_shift``, ``root``, ``den``; ``torque_raw`` (2 x B) is the output.
    """

    def __init__(self, fx: FixedPointDesign | OismcConfig, batch: int) -> None:
        cfg = fx.config if isinstance(fx, FixedPointDesign) else fx
        self.cfg = cfg
        self.batch = int(batch)
        self.wmax = (1 << (cfg.word_bits - 1)) - 1
        i64 = np.int64
        # Coefficient tables of the maps as int64 (rows: outputs).
        self._ue = np.array(cfg.ue_e, dtype=i64).T  # (6, 2): E @ ue -> (B, 2)
        self._se = np.array(cfg.s_e, dtype=i64).T
        self._pe = np.array(cfg.p_e, dtype=i64).T
        self.reset()

    def reset(self) -> None:
        """``oismc_reset`` on every run."""
        b = self.batch
        z = np.zeros
        self.s = z((2, b), np.int64)
        self.p = z((2, b), np.int64)
        self.e = z((6, b), np.int64)
        self.u_e = z((2, b), np.int64)
        self.u_s = z((2, b), np.int64)
        self.phi = z((2, b), np.int64)
        self.norm_shift = z(b, np.int64)
        self.root = z(b, np.int64)
        self.den = z(b, np.int64)
        self.saturation_count = z(b, np.int64)
        self.saturation_flags = z(b, np.int64)
        self.primed = z(b, np.int64)
        self.torque_raw = z((2, b), np.int64)

    # ------------------------------------------------------------------------ state words ----
    def words(self) -> np.ndarray:
        """(B, 24) int64: every run's ``OismcState.words()`` (``twin.STATE_WORDS`` order)."""
        cols = [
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
        return np.stack(cols, axis=1)

    def output_words(self) -> np.ndarray:
        """(B, 6) int64: every run's ``OismcOutput.words()``."""
        return np.stack([*self.torque_raw, *self.s, self.saturation_count, self.saturation_flags & 0xFFFF], axis=1)

    @staticmethod
    def check_inputs(raw: np.ndarray) -> None:
        """Raise ValueError unless every raw word is within its C type (the overflow argument's premise)."""
        if raw.shape[-1] != 9 or np.any(raw < -RAW_BOUNDS) or np.any(raw > RAW_BOUNDS - 1):
            raise ValueError("raw inputs outside their C types (int16 / int32)")

    # ----------------------------------------------------------------------------- the step ----
    def step(self, raw: np.ndarray) -> np.ndarray:
        """One ``oismc_step`` per run: ``raw`` (B, 9) int64 in ``RawInput`` order; returns ``torque_raw`` (2, B).

        The caller guarantees the raw words are within their C types (``check_inputs``); the sensor model
        saturates them so.
        """
        cfg = self.cfg
        wmax = self.wmax
        flags = np.zeros(self.batch, dtype=np.int64)
        count = self.saturation_count

        def narrow(acc: np.ndarray, shift: int, bit: int, lim: int = wmax) -> np.ndarray:
            nonlocal flags, count
            v = (acc + (1 << (shift - 1))) >> shift if shift > 0 else acc
            hi = v > lim
            lo = v < -lim
            sat = hi | lo
            if sat.any():
                flags = flags | (sat.astype(np.int64) << bit)
                count = count + sat
                v = np.clip(v, -lim, lim)
            return v

        r = raw.T  # (9, B) views
        pitch, rate, yaw_rate, enc_l, enc_r, spd_l, spd_r, pos_ref, head_ref = r
        sh = cfg.in_shift
        e = np.empty((6, self.batch), dtype=np.int64)
        e[0] = narrow(cfg.in_tilt_pitch * pitch, sh[0], 0)
        e[1] = narrow(cfg.in_rate_pitch_rate * rate, sh[1], 1)
        e[2] = narrow(
            cfg.in_pos_enc_left * enc_l
            + cfg.in_pos_enc_right * enc_r
            + cfg.in_pos_pitch * pitch
            + cfg.in_pos_ref * pos_ref,
            sh[2],
            2,
        )
        e[3] = narrow(
            cfg.in_vel_speed_left * spd_l + cfg.in_vel_speed_right * spd_r + cfg.in_vel_pitch_rate * rate, sh[3], 3
        )
        e[4] = narrow(cfg.in_yaw_enc_left * enc_l + cfg.in_yaw_enc_right * enc_r + cfg.in_yaw_ref * head_ref, sh[4], 4)
        e[5] = narrow(cfg.in_yaw_rate * yaw_rate, sh[5], 5)
        et = e.T  # (B, 6)

        # 2. nominal torque u_e = -K e (integer matmul: exact, bounded by the map's worst case)
        ue_acc = (et @ self._ue).T
        u_e = np.empty((2, self.batch), dtype=np.int64)
        for i in range(2):
            u_e[i] = narrow(ue_acc[i], cfg.ue_shift, 6 + i)

        # 3. sliding variable (the C skips the map, flag and count when not primed)
        s_acc = (et @ self._se).T
        primed = self.primed != 0
        all_primed = bool(primed.all())
        s = np.empty((2, self.batch), dtype=np.int64)
        for i in range(2):
            acc = s_acc[i] + cfg.s_s[i] * self.s[i] + cfg.s_p[i] * self.p[i]
            if all_primed:
                s[i] = narrow(acc, cfg.s_shift, 8 + i)
            else:
                s[i] = np.where(primed, narrow(np.where(primed, acc, 0), cfg.s_shift, 8 + i), 0)

        # 4. relay on normalised magnitudes
        a0 = np.abs(s[0])
        a1 = np.abs(s[1])
        m = np.maximum(a0, a1)
        bitlen = np.frexp(m.astype(np.float64))[1].astype(np.int64)  # exact: m < 2^53
        n = np.where(m < (1 << OISMC_NORM_BITS), 0, bitlen - OISMC_NORM_BITS)
        half = np.where(n > 0, np.left_shift(1, np.maximum(n - 1, 0)), 0)
        b0 = (a0 + half) >> n
        b1 = (a1 + half) >> n
        root = _isqrt(b0 * b0 + b1 * b1)
        d = (cfg.delta_raw + half) >> n
        if cfg.smoothing == OISMC_SMOOTHING_SATURATION:
            den = np.maximum(root, d)
        elif cfg.smoothing == OISMC_SMOOTHING_SIGN:
            den = root
        else:
            den = root + d
        zero = den == 0
        safe = np.where(zero, 1, den)
        q0 = np.where(zero, 0, (b0 << OISMC_PHI_FRAC_BITS) // safe)
        q1 = np.where(zero, 0, (b1 << OISMC_PHI_FRAC_BITS) // safe)
        phi = np.empty((2, self.batch), dtype=np.int64)
        phi[0] = np.where(s[0] < 0, -q0, q0)
        phi[1] = np.where(s[1] < 0, -q1, q1)

        # 5. switching torque
        u_s = np.empty((2, self.batch), dtype=np.int64)
        for i in range(2):
            u_s[i] = narrow(
                cfg.us_phi[i][0] * phi[0] + cfg.us_phi[i][1] * phi[1] + cfg.us_s[i][0] * s[0] + cfg.us_s[i][1] * s[1],
                cfg.us_shift,
                10 + i,
            )

        # 6. torque in wire units, clamped to the limit
        torque = np.empty((2, self.batch), dtype=np.int64)
        for i in range(2):
            torque[i] = narrow(cfg.t_ue[i] * u_e[i] + cfg.t_us[i] * u_s[i], cfg.t_shift, 14 + i, cfg.torque_limit_raw)

        # 7. prediction
        p_acc = (et @ self._pe).T
        p = np.empty((2, self.batch), dtype=np.int64)
        for i in range(2):
            p[i] = narrow(p_acc[i] + cfg.p_ue[i][0] * u_e[0] + cfg.p_ue[i][1] * u_e[1], cfg.p_shift, 12 + i)

        self.e, self.u_e, self.s, self.u_s, self.phi, self.p = e, u_e, s, u_s, phi, p
        self.norm_shift, self.root, self.den = n, root, den
        self.saturation_count = count & _U32
        self.saturation_flags = flags
        self.primed = np.ones(self.batch, dtype=np.int64)
        self.torque_raw = torque
        return torque

    def torque_nm(self) -> np.ndarray:
        """The last step's torques (B, 2) in N*m (what ``TwinController`` returns)."""
        return self.torque_raw.T * TORQUE_LSB_NM


def step_records(cfg: OismcConfig, vec: np.ndarray) -> np.ndarray:
    """``BatchTwin.step`` on (input, state-before) records: ``twin.step_vectors``'s layout and meaning.

    ``vec`` is (n, 15) int64 in ``twin.VECTOR_WORDS`` order; the result (n, 29) in ``twin.RESULT_WORDS``
    order, so the batch twin is compared word for word with the scalar one on the verifier's tables.
    """
    v = np.asarray(vec, dtype=np.int64)
    bt = BatchTwin(cfg, v.shape[0])
    bt.primed = (v[:, 9] != 0).astype(np.int64)
    bt.s = np.ascontiguousarray(v[:, 10:12].T)
    bt.p = np.ascontiguousarray(v[:, 12:14].T)
    bt.saturation_count = v[:, 14].copy()
    bt.step(np.ascontiguousarray(v[:, :9]))
    wb = np.full((v.shape[0], 1), cfg.word_bits, dtype=np.int64)
    return np.concatenate([bt.output_words(), bt.words(), wb], axis=1)
