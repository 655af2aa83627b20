"""A raw IMU model: the TDK InvenSense ICM-42688-P in its own LSBs, seeded.

The part (datasheet DS-000347, "ICM-42688-P High Precision 6-Axis MEMS
MotionTracking Device", TDK InvenSense, tables 1 and 2):

* gyroscope: 16-bit output, full-scale ranges +-15.625 ... +-2000 dps; at
  +-2000 dps the sensitivity is 16.4 LSB/(deg/s); rate noise spectral density
  0.0028 dps/sqrt(Hz); zero-rate offset +-0.5 dps (typ., board level).
* accelerometer: 16-bit output, full-scale ranges +-2/4/8/16 g; at +-4 g the
  sensitivity is 8192 LSB/g; noise spectral density 70 ug/sqrt(Hz); zero-g
  offset +-20 mg (typ.).

This model uses +-2000 dps (the controller's gyro range is 32 rad/s = 1833
dps) and +-4 g. Each sample is: the true value, plus a constant bias drawn
once (Gaussian, the datasheet's typical offset as 1 sigma), plus a bias
random walk (``gyro_bias_walk_radps_rthz``, ``accel_bias_walk_mps2_rthz``),
plus white noise of the datasheet's density over the Nyquist band of the
sample rate; rounded to the nearest LSB and saturated to the int16 range
[-32768, 32767] as the part's registers are. Seeded: the same seed gives
the same samples.

Axes (mounting): the IMU is on the chassis at ``mount_height_m`` above the
wheel axle on the body's axis, x forward, y to the left (along the axle),
z up along the body. With tilt x1 (positive leaning forward, the direction
of positive position), the specific force at that point is computed from the
nonlinear plant's accelerations (``twmr.sim.plant.nonlinear_rhs``: wheel
acceleration a = dx4/dt, pitch acceleration dx2/dt), h = mount height:

    f_x = a cos(x1) + h dx2/dt - g sin(x1)
    f_y = -x4 x6                            (centripetal, turning)
    f_z = a sin(x1) - h x2^2 + g cos(x1)

and the angular rate in body axes is (x6 sin x1, x2, -x6 cos x1): the model's
yaw x6 is positive when the left wheel leads (eq. 3.39), a clockwise turn
seen from above, i.e. negative about z-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from twmr.sim.disturbances import Disturbance
from twmr.sim.plant import FloatArray, Params, nonlinear_rhs

INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
#: The estimator runs from boot: the robot is held still at the scenario's x(0) for this long before the
#: release at t = 0 (as on the bench, where it is enabled from a hand-held or propped-up start).
PRE_ROLL_S = 2.0
#: Accelerometer offset left after the bench's level calibration (docs/stm32.md checklist), 1 sigma.
CALIBRATED_ACCEL_OFFSET_MG = 1.0
G0_MPS2 = 9.80665  # the g of "LSB/g" (standard gravity)


@dataclass(frozen=True)
class ImuPart:
    """A named IMU's scale factors and error budget (SI units, per LSB / per sqrt(Hz))."""

    name: str
    gyro_lsb_per_dps: float
    accel_lsb_per_g: float
    gyro_noise_dps_rthz: float
    accel_noise_ug_rthz: float
    gyro_offset_dps: float
    accel_offset_mg: float

    @property
    def gyro_lsb_radps(self) -> float:
        """rad/s per gyro LSB."""
        return math.radians(1.0) / self.gyro_lsb_per_dps

    @property
    def accel_lsb_mps2(self) -> float:
        """m/s^2 per accelerometer LSB."""
        return G0_MPS2 / self.accel_lsb_per_g


#: ICM-42688-P at +-2000 dps / +-4 g (DS-000347 tables 1-2; see the module docstring).
ICM42688P = ImuPart(
    name="ICM-42688-P (+-2000 dps, +-4 g)",
    gyro_lsb_per_dps=16.4,
    accel_lsb_per_g=8192.0,
    gyro_noise_dps_rthz=0.0028,
    accel_noise_ug_rthz=70.0,
    gyro_offset_dps=0.5,
    accel_offset_mg=20.0,
)


class ImuSample(NamedTuple):
    """One raw sample: gyro x/y/z and accelerometer x/y/z in LSBs (int16 register values)."""

    gyro_x: int
    gyro_y: int
    gyro_z: int
    acc_x: int
    acc_y: int
    acc_z: int


def _q16(v: float) -> int:
    n = math.floor(v + 0.5)
    return INT16_MIN if n < INT16_MIN else INT16_MAX if n > INT16_MAX else n


def specific_force(x: FloatArray | tuple[float, ...], dx: FloatArray | tuple[float, ...], h_m: float,
                   g_mps2: float) -> tuple[float, float, float]:  # fmt: skip
    """Specific force (m/s^2, body axes) at height ``h_m`` on the body axis, from state and derivative."""
    x1, x2, x4, x6 = float(x[0]), float(x[1]), float(x[3]), float(x[5])
    a_w, th_dd = float(dx[3]), float(dx[1])
    s, c = math.sin(x1), math.cos(x1)
    return (a_w * c + h_m * th_dd - g_mps2 * s, -x4 * x6, a_w * s - h_m * x2 * x2 + g_mps2 * c)


def body_rates(x: FloatArray | tuple[float, ...]) -> tuple[float, float, float]:
    """Angular rate (rad/s, body axes x, y, z)."""
    x1, x2, x6 = float(x[0]), float(x[1]), float(x[5])
    return (x6 * math.sin(x1), x2, -x6 * math.cos(x1))


class ImuModel:
    """Seeded raw IMU samples from the plant state.

    Parameters
    ----------
    params : the plant's physical parameters (g).
    ts_s : sample period (noise is white over the Nyquist band 1 / (2 ts)).
    seed : numpy seed.
    part : the IMU (default ICM-42688-P).
    mount_height_m : IMU height above the axle on the body axis.
    gyro_bias_walk_radps_rthz, accel_bias_walk_mps2_rthz : bias random-walk densities (drift).
    accel_offset_mg : 1-sigma accelerometer offset; default the datasheet's (uncalibrated part); a bench
        level calibration leaves ~1 mg (``CALIBRATED_ACCEL_OFFSET_MG``).
    ideal : no noise, no bias, no drift (quantisation and saturation only).
    """

    def __init__(
        self,
        params: Params,
        ts_s: float,
        seed: int = 0,
        *,
        part: ImuPart = ICM42688P,
        mount_height_m: float = 0.1,
        gyro_bias_walk_radps_rthz: float = 1e-4,
        accel_bias_walk_mps2_rthz: float = 1e-4,
        accel_offset_mg: float | None = None,
        ideal: bool = False,
    ) -> None:
        self.params = params
        self.part = part
        self.ts_s = float(ts_s)
        self.h_m = float(mount_height_m)
        self.rng = np.random.default_rng(seed)
        bw = 1.0 / (2.0 * self.ts_s)
        k = 0.0 if ideal else 1.0
        self.gyro_sigma = k * math.radians(part.gyro_noise_dps_rthz) * math.sqrt(bw)
        self.accel_sigma = k * part.accel_noise_ug_rthz * 1e-6 * G0_MPS2 * math.sqrt(bw)
        self.gyro_walk = k * gyro_bias_walk_radps_rthz * math.sqrt(self.ts_s)
        self.accel_walk = k * accel_bias_walk_mps2_rthz * math.sqrt(self.ts_s)
        self.gyro_bias = k * self.rng.normal(0.0, math.radians(part.gyro_offset_dps), 3)
        off_mg = part.accel_offset_mg if accel_offset_mg is None else accel_offset_mg
        self.accel_bias = k * self.rng.normal(0.0, off_mg * 1e-3 * G0_MPS2, 3)

    def derivative(self, x: FloatArray | tuple[float, ...], u: tuple[float, float]) -> FloatArray:
        """dx/dt of the nonlinear plant (eq. 3.39) at state ``x`` with wheel torques ``u`` (incl. disturbances)."""
        return nonlinear_rhs(np.asarray(x, dtype=float), np.asarray(u, dtype=float), self.params)

    def sample_in_loop(self, x: FloatArray | tuple[float, ...], u_held: tuple[float, float], dist: Disturbance,
                       t_s: float) -> ImuSample:  # fmt: skip
        """One sample at time ``t_s`` of a closed loop: the derivative with the torque held over the period
        and the scenario's matched (torques) and unmatched (tilt, velocity, yaw-rate equations) disturbances."""
        m = dist.matched(t_s)
        dx = self.derivative(x, (u_held[0] + float(m[0]), u_held[1] + float(m[1])))
        f = dist.unmatched(t_s)
        dx[1] += float(f[0])
        dx[3] += float(f[1])
        dx[5] += float(f[2])
        return self.sample(x, dx)

    def true_values(
        self, x: FloatArray | tuple[float, ...], dx: FloatArray | tuple[float, ...]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The exact body rates (rad/s) and specific force (m/s^2) the part senses."""
        return body_rates(x), specific_force(x, dx, self.h_m, self.params.g_mps2)

    def sample(self, x: FloatArray | tuple[float, ...], dx: FloatArray | tuple[float, ...]) -> ImuSample:
        """One raw sample at state ``x`` with derivative ``dx``; advances the noise and drift."""
        w, f = self.true_values(x, dx)
        if self.gyro_walk:
            self.gyro_bias = self.gyro_bias + self.rng.normal(0.0, self.gyro_walk, 3)
            self.accel_bias = self.accel_bias + self.rng.normal(0.0, self.accel_walk, 3)
        gn = self.rng.normal(0.0, self.gyro_sigma, 3) if self.gyro_sigma else np.zeros(3)
        an = self.rng.normal(0.0, self.accel_sigma, 3) if self.accel_sigma else np.zeros(3)
        gl = 1.0 / self.part.gyro_lsb_radps
        al = 1.0 / self.part.accel_lsb_mps2
        return ImuSample(
            *(_q16((w[i] + self.gyro_bias[i] + gn[i]) * gl) for i in range(3)),
            *(_q16((f[i] + self.accel_bias[i] + an[i]) * al) for i in range(3)),
        )
