"""The attitude estimator: designed here from the design file, generated into C, and its bit-exact twin.

A two-state steady-state Kalman filter (pitch and gyro bias), i.e. a
complementary filter whose crossover and bias gain come from the noise
budget of the IMU (``twmr.sim.imu``) and the design's sample time:

    rate   = G (gyro_y - b)                                     gyro with the bias removed (rad/s)
    pitch- = pitch + Ts rate                                    predict
    s      = (A - f_x) / g,  A = R dV/Ts + (R + h) d(rate)/Ts   sin(pitch) from the accelerometer,
                                                                the wheel and pitch accelerations removed
    meas   = s + s^2 (s / 6 - (A / g) / 2)                      asin, and A's cos(pitch), to third order
    pitch  = pitch- + k1 (meas - pitch-)                        correct
    b      = b + k2 (meas - pitch-)

with V = (speed_left + speed_right) / 2 the wheel speed relative to the
chassis (so R (V + rate) is the robot's velocity: its change over one period
is the wheel acceleration the accelerometer also feels), h the IMU's height
above the axle, G the gyro LSB. The outputs are the controller's IMU inputs
in the wire units of docs/interfaces.md: ``pitch_raw`` (2^-13 rad),
``pitch_rate_raw`` (the bias-corrected gyro, 2^-10 rad/s), ``yaw_rate_raw``
(2^-10 rad/s, -gyro_z: eq. 3.39's yaw sign).

The accelerometer feels the acceleration along its x axis, A cos(pitch) and
not A (``twmr.sim.imu.specific_force``), so sin(pitch) = s - (A / g)(1 - cos(pitch)):
with 1 - cos = s^2 / 2 and A / g = s - fa (fa = -f_x / g), meas = s + s^2 (fa - 2 s / 3) / 2.
Without that term the estimate leaned by up to 0.01 rad while the robot caught
case 3's 0.3 rad start (A ~ -5 m/s^2), and the bias estimate took that in:
position IAE +11.5 % against the ideal pitch, +1.8 % with it (docs/stm32.md).

Fixed point (``firmware/core/estimator.c`` mirrors ``step`` line for line):
pitch in Q28 rad (int32), the bias in 2^-16 gyro LSB (int32), every
multiply a 64-bit product of an int32 coefficient, narrowed by a rounding
shift ``(v + 2^(n-1)) >> n`` (arithmetic); each map's shift is the largest
that keeps the worst-case accumulator below 2^62. Clamps (pitch to int32, s
to +-1, the bias to +-``BIAS_MAX_DPS``, the int16 outputs to +-32767) are
flagged and counted like the controller's.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import astuple, dataclass, fields

import numpy as np
import scipy.linalg

from twmr.control.designfile import DesignFile
from twmr.errors import CodegenError
from twmr.sim.imu import ICM42688P, ImuPart, ImuSample
from twmr.sim.plant import plant as make_plant
from twmr.sim.sensors import PITCH_FRAC, RATE_FRAC, SPEED_LSB_RADPS

#: Fraction bits of the pitch state (Q28: +-8 rad in an int32).
THETA_FRAC = 28
#: Fraction bits of the bias state and the corrected rate, in gyro LSBs.
BIAS_FRAC = 16
#: Accumulators stay below 2^ACC_BITS (int64 with headroom for the rounding add).
ACC_BITS = 62
#: 1/3 in Q32 for the tilt correction and the asin's cubic term (``EST_THIRD_Q32``).
THIRD_Q32 = round(2**32 / 3)
INT32_MAX = 2**31 - 1
INT16_MAX = 2**15 - 1

#: The estimator's noise budget and mounting (the design file has no [estimator] table yet: stated here).
MOUNT_HEIGHT_M = 0.1
#: Bias random walk the filter assumes (rad/s per sqrt(s)): 10x the IMU model's, for margin.
BIAS_WALK_RADPS_RTS = 1e-3
#: Accelerometer-angle noise the filter assumes (rad): the wheel-speed quantisation through dV/Ts
#: (2^-9 rad/s * R / Ts / g = 0.008 rad at R = 0.2 m, Ts = 5 ms) dominates the part's 0.7 mg; 0.01 rad puts the
#: crossover at 0.27 Hz (0.05 rad: 0.12 Hz, slower to shed a transient error; measured on case3-matched).
MEAS_SIGMA_RAD = 0.01
#: Time constant of the yaw gyro's bias estimate against the wheel encoders (s).
YAW_BIAS_TAU_S = 1.0
#: Largest |bias| the estimator may estimate (the part's offset is 0.5 dps typ.).
BIAS_MAX_DPS = 5.0

#: Saturation flag bits.
FLAG_THETA = 1 << 0
FLAG_S = 1 << 1
FLAG_BIAS = 1 << 2
FLAG_PITCH = 1 << 3
FLAG_RATE = 1 << 4
FLAG_YAW = 1 << 5
FLAG_BIAS_Z = 1 << 6


@dataclass(frozen=True)
class EstimatorDesign:
    """The real-valued filter: gains, geometry and the part."""

    ts_s: float
    r_m: float
    d_m: float
    g_mps2: float
    h_m: float
    part: ImuPart
    k1: float  # pitch gain (per step)
    k2: float  # bias gain (rad/s per rad of innovation)
    sigma_gyro_radps: float
    sigma_meas_rad: float
    crossover_hz: float


@dataclass(frozen=True)
class EstConfig:
    """``est_config`` of firmware/core/estimator.h: every integer the C step uses."""

    c_dt: int
    s_dt: int
    c_dv: int
    c_dr: int
    c_ax: int
    s_acc: int
    k1: int
    s_k1: int
    k2: int
    s_k2: int
    c_rate: int
    s_rate: int
    c_yaw: int
    s_yaw: int
    c_ye: int
    s_ye: int
    kz: int
    s_kz: int
    bias_max: int
    design_tag: int


#: ``est_config``'s fields in declaration order (the generated initialiser and the harness use it).
C_FIELDS = tuple(f.name for f in fields(EstConfig) if not f.name.startswith("s_"))
#: The maps' shifts: compile-time constants ``EST_S_*`` of the generated ``estimator_config.h``.
SHIFT_FIELDS = tuple(f.name for f in fields(EstConfig) if f.name.startswith("s_"))


def _map(reals: tuple[float, ...], bounds: tuple[int, ...]) -> tuple[tuple[int, ...], int]:
    """Coefficients round(real 2^n) and the largest n <= 62 keeping sum |c_j| bound_j < 2^62 and |c_j| < 2^31."""
    for n in range(ACC_BITS, -1, -1):
        c = tuple(math.floor(r * 2.0**n + 0.5) for r in reals)
        if (
            all(abs(x) <= INT32_MAX for x in c)
            and sum(abs(x) * b for x, b in zip(c, bounds, strict=True)) < 2**ACC_BITS
        ):
            return c, n
    raise CodegenError(f"estimator coefficients {reals} cannot be represented")


def design(df: DesignFile, *, part: ImuPart = ICM42688P, h_m: float = MOUNT_HEIGHT_M) -> EstimatorDesign:
    """The steady-state Kalman gains for the design's sample time, plant and IMU."""
    p = make_plant(df.plant).params
    ts = df.ts_s
    sigma_w = math.hypot(math.radians(part.gyro_noise_dps_rthz) * math.sqrt(1 / (2 * ts)),
                         part.gyro_lsb_radps / math.sqrt(12))  # fmt: skip
    a = np.array([[1.0, -ts], [0.0, 1.0]])
    c = np.array([[1.0, 0.0]])
    q = np.diag([(sigma_w * ts) ** 2, BIAS_WALK_RADPS_RTS**2 * ts])
    r = np.array([[MEAS_SIGMA_RAD**2]])
    pp = scipy.linalg.solve_discrete_are(a.T, c.T, q, r)
    k = pp @ c.T / (c @ pp @ c.T + r)[0, 0]
    k1, k2 = float(k[0, 0]), float(k[1, 0])
    # the pitch channel is a first-order low-pass of the accelerometer: crossover where k1 = 1 - exp(-w Ts)
    cross = -math.log(1.0 - k1) / ts / (2 * math.pi)
    return EstimatorDesign(ts, p.r_m, p.d_m, p.g_mps2, h_m, part, k1, k2, sigma_w, MEAS_SIGMA_RAD, cross)


def quantise(ed: EstimatorDesign) -> EstConfig:
    """The integer configuration (CodegenError if a coefficient cannot be represented)."""
    glsb = ed.part.gyro_lsb_radps
    alsb = ed.part.accel_lsb_mps2
    q_theta = 2.0**THETA_FRAC
    rate_unit = glsb * 2.0**-BIAS_FRAC  # rad/s per rate_q unit
    rate_bound = 2**32
    (c_dt,), s_dt = _map((ed.ts_s * rate_unit * q_theta,), (rate_bound,))
    # s = (R dV/Ts + (R + h) d(rate)/Ts - f_x) / g, V = (sl + sr) / 2 * LSB, inputs dsum = d(sl + sr), drate, acc_x
    c_dv_r = ed.r_m * 0.5 * SPEED_LSB_RADPS / ed.ts_s / ed.g_mps2 * q_theta
    c_dr_r = (ed.r_m + ed.h_m) * rate_unit / ed.ts_s / ed.g_mps2 * q_theta
    c_ax_r = -alsb / ed.g_mps2 * q_theta
    (c_dv, c_dr, c_ax), s_acc = _map((c_dv_r, c_dr_r, c_ax_r), (2**17, 2**33, 2**15))
    e_bound = 2**32
    (k1,), s_k1 = _map((ed.k1,), (e_bound,))
    (k2,), s_k2 = _map((ed.k2 / rate_unit / q_theta,), (e_bound,))
    (c_rate,), s_rate = _map((rate_unit * 2.0**RATE_FRAC,), (rate_bound,))
    (c_yaw,), s_yaw = _map((-rate_unit * 2.0**RATE_FRAC,), (rate_bound,))
    # the yaw gyro's bias against the encoders: gyro_z = -yaw rate = -R (sl - sr) LSB / D
    (c_ye,), s_ye = _map((-ed.r_m * SPEED_LSB_RADPS / ed.d_m / rate_unit,), (2**17,))
    (kz,), s_kz = _map((ed.ts_s / YAW_BIAS_TAU_S,), (2**33,))
    bias_max = math.floor(math.radians(BIAS_MAX_DPS) / rate_unit)
    if not 0 < bias_max <= INT32_MAX:
        raise CodegenError(f"estimator bias limit {BIAS_MAX_DPS} dps does not fit the bias format")
    if 2**15 * abs(c_ax) + 2 ** (s_acc - 1) >= 2 ** (30 + s_acc):  # est_step's |fa| < 2^30 (4 g full scale)
        raise CodegenError("the accelerometer's full scale exceeds the estimator's 4 g (fa) range")
    for n in (s_dt, s_acc, s_k1, s_k2, s_rate, s_yaw, s_ye, s_kz):
        if n < 1:
            raise CodegenError("an estimator map needs a shift of at least 1")
    values = (c_dt, s_dt, c_dv, c_dr, c_ax, s_acc, k1, s_k1, k2, s_k2, c_rate, s_rate, c_yaw, s_yaw, c_ye, s_ye, kz,
              s_kz, bias_max)  # fmt: skip
    tag = int.from_bytes(hashlib.sha256(repr(values).encode()).digest()[:4], "little")
    return EstConfig(*values, tag)


def estimator_config(df: DesignFile) -> EstConfig:
    """``quantise(design(df))``."""
    return quantise(design(df))


# ------------------------------------------------------------------------------- the twin ----
@dataclass
class EstState:
    """``est_state``."""

    theta: int = 0
    bias: int = 0
    bias_z: int = 0
    sum_prev: int = 0
    rate_prev: int = 0
    primed: int = 0
    saturation_count: int = 0
    saturation_flags: int = 0

    def words(self) -> list[int]:
        """Every field, in ``STATE_WORDS`` order."""
        return [self.theta, self.bias, self.bias_z, self.sum_prev, self.rate_prev, self.primed, self.saturation_count,
                self.saturation_flags]  # fmt: skip


STATE_WORDS = ("theta", "bias", "bias_z", "sum_prev", "rate_prev", "primed", "saturation_count", "saturation_flags")


@dataclass
class EstOutput:
    """``est_output``: the controller's IMU inputs."""

    pitch_raw: int = 0
    pitch_rate_raw: int = 0
    yaw_rate_raw: int = 0

    def words(self) -> list[int]:
        """pitch_raw, pitch_rate_raw, yaw_rate_raw."""
        return [self.pitch_raw, self.pitch_rate_raw, self.yaw_rate_raw]


def round_shift(v: int, n: int) -> int:
    """(v + 2^(n-1)) >> n, arithmetic."""
    return (v + (1 << (n - 1))) >> n


def _sat(st: EstState, flag: int) -> None:
    st.saturation_flags |= flag
    st.saturation_count = (st.saturation_count + 1) & 0xFFFFFFFF


def _clamp(v: int, lim: int, st: EstState, flag: int) -> int:
    if v > lim:
        _sat(st, flag)
        return lim
    if v < -lim:
        _sat(st, flag)
        return -lim
    return v


def reset(st: EstState) -> None:
    """``est_reset``: the next step starts the filter from the accelerometer; the bias estimate is kept."""
    st.primed = 0


def step(cfg: EstConfig, st: EstState, imu: ImuSample, speed_left_raw: int, speed_right_raw: int,
         out: EstOutput) -> None:  # fmt: skip
    """``est_step``: one sample of the IMU and the wheel speeds in, the controller's IMU inputs out."""
    st.saturation_flags = 0
    rate = (imu.gyro_y << BIAS_FRAC) - st.bias
    speed_sum = speed_left_raw + speed_right_raw
    if st.primed:
        dsum = speed_sum - st.sum_prev
        drate = rate - st.rate_prev
    else:
        dsum = 0
        drate = 0
    fa = round_shift(imu.acc_x * cfg.c_ax, cfg.s_acc)
    s = _clamp(round_shift(dsum * cfg.c_dv + drate * cfg.c_dr, cfg.s_acc) + fa, 1 << THETA_FRAC, st, FLAG_S)
    s2 = round_shift(s * s, THETA_FRAC)
    meas = s + round_shift(s2 * (fa - 2 * round_shift(s * THIRD_Q32, 32)), THETA_FRAC + 1)
    if st.primed:
        pred = st.theta + round_shift(rate * cfg.c_dt, cfg.s_dt)
        e = meas - pred
        theta = pred + round_shift(e * cfg.k1, cfg.s_k1)
        bias = st.bias + round_shift(e * cfg.k2, cfg.s_k2)
        st.theta = _clamp(theta, INT32_MAX, st, FLAG_THETA)
        st.bias = _clamp(bias, cfg.bias_max, st, FLAG_BIAS)
    else:
        st.theta = meas
        st.primed = 1
    st.sum_prev = speed_sum
    st.rate_prev = rate
    out.pitch_raw = _clamp(round_shift(st.theta, THETA_FRAC - PITCH_FRAC), INT16_MAX, st, FLAG_PITCH)
    out.pitch_rate_raw = _clamp(round_shift(rate * cfg.c_rate, cfg.s_rate), INT16_MAX, st, FLAG_RATE)
    rate_z = (imu.gyro_z << BIAS_FRAC) - st.bias_z
    out.yaw_rate_raw = _clamp(round_shift(rate_z * cfg.c_yaw, cfg.s_yaw), INT16_MAX, st, FLAG_YAW)
    ez = rate_z - round_shift((speed_left_raw - speed_right_raw) * cfg.c_ye, cfg.s_ye)
    st.bias_z = _clamp(st.bias_z + round_shift(ez * cfg.kz, cfg.s_kz), cfg.bias_max, st, FLAG_BIAS_Z)


# --------------------------------------------------------------------------- code generation ----
CONFIG_SOURCE = "estimator_config.c"
CONFIG_HEADER = "estimator_config.h"


def config_header(cfg: EstConfig, source: str) -> str:
    """``estimator_config.h``: the shifts as compile-time constants and the design tag."""
    return "\n".join(
        [
            f"/* Generated by `twmr codegen` from {source}: do not edit. Shifts: twmr.control.estimator. */",
            "#ifndef ESTIMATOR_CONFIG_H",
            "#define ESTIMATOR_CONFIG_H",
            "",
            *(f"#define EST_{n.upper()} {getattr(cfg, n)}" for n in SHIFT_FIELDS),
            f"#define EST_DESIGN_TAG 0x{cfg.design_tag:08X}u /* est_config.design_tag of the matching table */",
            "",
            "#endif /* ESTIMATOR_CONFIG_H */",
            "",
        ]
    )


def generate_config(df: DesignFile) -> dict[str, bytes]:
    """``estimator_config.{c,h}``: ``const est_config EST_CONFIG`` and the shifts for design ``df`` (twmr codegen)."""
    ed = design(df)
    cfg = quantise(ed)
    values = dict(zip((f.name for f in fields(EstConfig)), astuple(cfg), strict=True))
    body = [f"    .{n} = {f'0x{values[n]:08X}u' if n == 'design_tag' else values[n]}," for n in C_FIELDS]
    text = "\n".join(
        [
            f"/* Generated by `twmr codegen` from {df.source} (sha256 {df.sha256()[:16]}...): do not edit.",
            f" * Attitude estimator for {ed.part.name}, IMU {ed.h_m:g} m above the axle, Ts = {ed.ts_s:g} s:",
            f" * steady-state Kalman gains k1 = {ed.k1:.6g} (crossover {ed.crossover_hz:.3g} Hz), "
            f"k2 = {ed.k2:.6g} rad/s per rad;",
            f" * gyro noise {ed.sigma_gyro_radps:.3g} rad/s per sample, accelerometer-angle noise "
            f"{ed.sigma_meas_rad:g} rad (twmr.control.estimator). */",
            '#include "estimator.h"',
            "",
            "const est_config EST_CONFIG = {",
            *body,
            "};",
            "",
        ]
    )
    return {CONFIG_SOURCE: text.encode(), CONFIG_HEADER: config_header(cfg, df.source).encode()}
