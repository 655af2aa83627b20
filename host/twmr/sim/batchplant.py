"""The sampled nonlinear plant and the sensor model on B runs at once (numpy), for Monte Carlo.

``BatchPlant`` integrates eq. 3.39 (``twmr.sim.sampled._nonlinear_rhs``) with
fixed-step RK4 on B independent robots, each with its own Mw, Mb, R, L, D and
its own matched sinusoid (amplitude, phase), while the torque is held over the
sample, exactly as ``twmr.sim.sampled._PlantStepper`` does for one: the same
substeps, the same stage times for the disturbances, parameter variation
evaluated once per sample at its midpoint, and every floating-point operation
in the same order, so a batch of nominal runs reproduces the scalar loop bit
for bit (tests/test_batchtwin.py checks the states and raw inputs of whole
scenarios). The state is kept as six (B,) rows (``x[i]`` is state i of every
run), the layout numpy steps fastest; ``advance`` also takes and returns (B, 6).

``BatchSensors`` is ``twmr.sim.sensors.SensorModel`` on arrays: the same
conversion and the same round-half-up ``floor(v + 1/2)`` with symmetric
saturation (including the int32 channels' handling of values beyond 2^31),
plus optional per-run IMU bias and noise added to the measured tilt, tilt
rate and yaw rate before quantisation.

Disturbances: each run's matched sinusoid comes from ``matched`` (arrays of
amplitude and phase per wheel, shared omega); every other piece of the
scenario is evaluated once per stage time (all runs share the clock).
Parameter variations supported: ``LengthVariation`` (L + a sin t, on each
run's L) and ``ParameterRamp`` (every run's parameters scaled); others are
refused (``UsageError``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from twmr.errors import UsageError
from twmr.sim.disturbances import Disturbance, Disturbances, LengthVariation, MatchedSinusoid, ParameterRamp
from twmr.sim.plant import Params
from twmr.sim.sampled import substeps_for
from twmr.sim.sensors import ENC_LSB_RAD, INT16_MAX, INT32_MAX, SPEED_LSB_RADPS

Rows = tuple[np.ndarray, ...]
PARAM_FIELDS = ("mw_kg", "mb_kg", "r_m", "l_m", "d_m")


@dataclass(frozen=True)
class BatchParams:
    """Per-run physical parameters: (B,) float64 arrays (g is shared)."""

    mw_kg: np.ndarray
    mb_kg: np.ndarray
    r_m: np.ndarray
    l_m: np.ndarray
    d_m: np.ndarray
    g_mps2: float = 9.81

    @classmethod
    def repeat(cls, p: Params, batch: int) -> BatchParams:
        """``batch`` copies of ``p``."""
        arrays = {f: np.full(batch, float(getattr(p, f))) for f in PARAM_FIELDS}
        return cls(**arrays, g_mps2=float(p.g_mps2))

    @property
    def batch(self) -> int:
        """Number of runs."""
        return int(self.mw_kg.shape[0])

    def run(self, k: int) -> Params:
        """The scalar ``Params`` of run k."""
        return Params(**{f: float(getattr(self, f)[k]) for f in PARAM_FIELDS}, g_mps2=self.g_mps2)

    def scaled(self, factor: float) -> BatchParams:
        """``Params.scaled`` on every run (g kept)."""
        return replace(self, **{f: getattr(self, f) * factor for f in PARAM_FIELDS})


@dataclass(frozen=True)
class BatchMatched:
    """Each run's matched sinusoid xi_i = amp_i sin(omega t + phase_i) (``MatchedSinusoid`` per run)."""

    amp_left: np.ndarray
    amp_right: np.ndarray
    phase_left: np.ndarray
    phase_right: np.ndarray
    omega_rps: float = 1.0


def split_disturbance(dist: Disturbance) -> tuple[MatchedSinusoid | None, Disturbance]:
    """(the scenario's matched sinusoid or None, everything else) of a scenario disturbance."""
    parts = dist.parts if isinstance(dist, Disturbances) else (dist,)
    sins = [p for p in parts if isinstance(p, MatchedSinusoid)]
    if len(sins) > 1:
        raise UsageError("a scenario with more than one matched sinusoid cannot be sampled")
    rest = tuple(p for p in parts if not isinstance(p, MatchedSinusoid))
    return (sins[0] if sins else None), Disturbances(rest)


def _active(dist: Disturbance, method: str) -> bool:
    if isinstance(dist, Disturbances):
        return any(_active(p, method) for p in dist.parts)
    return getattr(type(dist), method) is not getattr(Disturbance, method)


def _varied(dist: Disturbance, t: float, base: BatchParams) -> BatchParams:
    """``dist.params(t, .)`` on every run's parameters (the supported variations)."""
    parts = dist.parts if isinstance(dist, Disturbances) else (dist,)
    for p in parts:
        if not p.varies_params:
            continue
        if isinstance(p, LengthVariation):
            base = replace(base, l_m=base.l_m + p.amplitude_m * math.sin(t))
        elif isinstance(p, ParameterRamp):
            frac = min(max(t / p.ramp_s, 0.0), 1.0)
            base = base.scaled(1.0 + (p.factor - 1.0) * frac)
        else:
            raise UsageError(f"parameter variation {type(p).__name__} has no batch implementation")
    return base


class _Rhs:
    """eq. 3.39 on rows, constants bound for per-run parameters (same operation order as the scalar rhs)."""

    def __init__(self, p: BatchParams) -> None:
        mw, mb, r, l, g = p.mw_kg, p.mb_kg, p.r_m, p.l_m, p.g_mps2  # noqa: E741 (L of Table 5.1)
        self.term1 = 2 * mw + mb
        self.mwr = mw * r
        self.mbl = mb * l
        self.g3 = 6.0 / ((mb + 9 * mw) * p.d_m * r)
        self.l = l
        self.r = r
        # Left-associative prefixes of the scalar expressions (identical roundings):
        self.c_a = -0.75 * g * self.term1  # (-0.75 g) term1
        self.c_b = 0.75 * self.mbl  # 0.75 mbl
        self.c_c = 0.75 * self.term1
        self.c_d = 0.75 * g
        self.c_e = self.mbl * l
        self.c_f = l / r

    def __call__(self, x: Rows, ul: np.ndarray, ur: np.ndarray, f1u: float, f2u: float, f3u: float) -> Rows:
        x1, x2 = x[0], x[1]
        s, c = np.sin(x1), np.cos(x1)
        a = self.mwr + self.mbl * c
        term2 = 0.75 * a * c - self.term1 * self.l
        inv = 1.0 / term2
        x2sq_s = x2 * x2 * s
        ss1 = 1.0 + s * s
        usum = ul + ur
        dx2 = (self.c_a * s + self.c_b * x2sq_s * c + (self.c_c * ss1 / self.mbl + 0.75 * c / self.r) * usum) * inv
        dx4 = (self.c_d * a * s - self.c_e * x2sq_s - (0.75 * a * ss1 / self.mbl - self.c_f) * usum) * inv
        return (x2, dx2 + f1u, x[3], dx4 + f2u, x[5], self.g3 * (ul - ur) + f3u)


class BatchPlant:
    """B nonlinear plants with their disturbances, advanced one sample at a time with held torques (RK4).

    Parameters
    ----------
    params : per-run parameters (the nonlinear eq. 3.39 plant).
    dist : the scenario's disturbance; its ``MatchedSinusoid`` (if any) is replaced by ``matched``.
    matched : per-run matched sinusoids, or None for the scenario's own (shared) one.
    ts_s : sample time; ``substeps`` RK4 steps per sample (default: ``twmr.sim.sampled.substeps_for``).
    """

    def __init__(
        self,
        params: BatchParams,
        dist: Disturbance,
        ts_s: float,
        *,
        matched: BatchMatched | None = None,
        substeps: int | None = None,
    ) -> None:
        sin, rest = split_disturbance(dist)
        self.params = params
        self.matched = matched
        if matched is None and sin is not None:
            rest = Disturbances((sin, *(rest.parts if isinstance(rest, Disturbances) else (rest,))))
        self.rest = rest
        self.substeps = substeps_for(ts_s) if substeps is None else int(substeps)
        self.h = ts_s / self.substeps
        self.varies = rest.varies_params
        self.rest_m = _active(rest, "matched")
        self.rest_u = _active(rest, "unmatched")
        self._rhs_nominal = _Rhs(params)
        self._shared_phase: tuple[float, float] | None = None
        if matched is not None:
            pl, pr = (
                np.broadcast_to(matched.phase_left, (params.batch,)),
                np.broadcast_to(matched.phase_right, (params.batch,)),
            )
            if params.batch and bool(np.all(pl == pl[0]) and np.all(pr == pr[0])):
                self._shared_phase = (float(pl[0]), float(pr[0]))
            self._cp_l, self._sp_l = np.cos(pl), np.sin(pl)
            self._cp_r, self._sp_r = np.cos(pr), np.sin(pr)

    def _dist(self, t: float) -> tuple[np.ndarray | float, np.ndarray | float, float, float, float]:
        """(matched left, right, f1, f2, f3) at time t: per-run arrays for the sampled sinusoid."""
        ml: np.ndarray | float = 0.0
        mr: np.ndarray | float = 0.0
        f1 = f2 = f3 = 0.0
        m = self.matched
        if m is not None:
            w = m.omega_rps * t
            if self._shared_phase is not None:
                # One phase for every run (the scenario's own): the scalar loop's exact sin(w + phase).
                pl, pr = self._shared_phase
                ml = m.amp_left * math.sin(w + pl)
                mr = m.amp_right * math.sin(w + pr)
            else:
                # Per-run phases: sin(w + p) = sin w cos p + cos w sin p (one scalar sin/cos per stage
                # instead of 2B; within an ulp or two of the direct form).
                sw, cw = math.sin(w), math.cos(w)
                ml = m.amp_left * (sw * self._cp_l + cw * self._sp_l)
                mr = m.amp_right * (sw * self._cp_r + cw * self._sp_r)
        if self.rest_m:
            v = self.rest.matched(t)
            ml = ml + float(v[0])
            mr = mr + float(v[1])
        if self.rest_u:
            f = self.rest.unmatched(t)
            f1, f2, f3 = float(f[0]), float(f[1]), float(f[2])
        return ml, mr, f1, f2, f3

    def advance_rows(self, t0: float, x: Rows, ul: np.ndarray, ur: np.ndarray) -> Rows:
        """State rows after one sample from ``x`` at ``t0`` with torques (ul, ur) (B,) held."""
        h = self.h
        h2 = 0.5 * h
        h6 = h / 6.0
        has_d = self.matched is not None or self.rest_m or self.rest_u
        zero = (0.0, 0.0, 0.0, 0.0, 0.0)
        d0 = self._dist(t0) if has_d else zero
        if self.varies:
            mid = t0 + 0.5 * self.substeps * h
            f = _Rhs(_varied(self.rest, mid, self.params))
        else:
            f = self._rhs_nominal
        for i in range(self.substeps):
            t = t0 + i * h
            dm = self._dist(t + h2) if has_d else d0
            d1 = self._dist(t + h) if has_d else d0
            k1 = f(x, ul + d0[0], ur + d0[1], d0[2], d0[3], d0[4])
            y = tuple(x[j] + h2 * k1[j] for j in range(6))
            k2 = f(y, ul + dm[0], ur + dm[1], dm[2], dm[3], dm[4])
            y = tuple(x[j] + h2 * k2[j] for j in range(6))
            k3 = f(y, ul + dm[0], ur + dm[1], dm[2], dm[3], dm[4])
            y = tuple(x[j] + h * k3[j] for j in range(6))
            k4 = f(y, ul + d1[0], ur + d1[1], d1[2], d1[3], d1[4])
            x = tuple(x[j] + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j]) for j in range(6))
            d0 = d1
        return x

    def advance(self, t0: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(B, 6) state after one sample with (B, 2) torques held."""
        rows = tuple(np.ascontiguousarray(x[:, j]) for j in range(6))
        out = self.advance_rows(t0, rows, np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]))
        return np.stack(out, axis=1)


# ------------------------------------------------------------------------------------ sensors ----
def quantise16(v: np.ndarray) -> np.ndarray:
    """``sensors._q16`` on an array: floor(v + 1/2) saturated to +-INT16_MAX (NaN gives +INT16_MAX)."""
    n = np.floor(v + 0.5)
    n = np.where(np.isnan(n), INT16_MAX, n)
    return np.clip(n, -INT16_MAX, INT16_MAX).astype(np.int64)


def quantise32(v: np.ndarray) -> np.ndarray:
    """``sensors._q32`` on an array: >= 2^31 (or NaN) gives INT32_MAX, <= -2^31 gives -INT32_MAX."""
    big = ~(v < 2.0**31)
    small = ~(v > -(2.0**31))
    n = np.floor(np.where(big | small, 0.0, v) + 0.5)
    n = np.clip(n, -INT32_MAX, INT32_MAX)
    n = np.where(big, INT32_MAX, np.where(small, -INT32_MAX, n))
    return n.astype(np.int64)


@dataclass(frozen=True)
class ImuErrors:
    """Per-run IMU errors: constant biases and white-noise standard deviations (B,) of tilt, tilt rate, yaw rate."""

    bias: tuple[np.ndarray, np.ndarray, np.ndarray]
    noise_std: tuple[np.ndarray, np.ndarray, np.ndarray]


class BatchSensors:
    """``SensorModel`` on B runs (per-run geometry R, D): state rows -> (B, 9) raw int64."""

    def __init__(self, r_m: np.ndarray, d_m: np.ndarray) -> None:
        self.r_m = np.asarray(r_m, dtype=np.float64)
        self.d_m = np.asarray(d_m, dtype=np.float64)
        self._enc_scale = 1.0 / (self.r_m * ENC_LSB_RAD)
        self._enc_tilt = 1.0 / ENC_LSB_RAD
        self._spd_scale = 1.0 / (self.r_m * SPEED_LSB_RADPS)
        self._spd_tilt = 1.0 / SPEED_LSB_RADPS
        self._half_d = 0.5 * self.d_m

    def measure_rows(
        self,
        x: Rows,
        position_ref_m: float,
        heading_ref_rad: float,
        imu: tuple[np.ndarray, ...] | None = None,
    ) -> np.ndarray:
        """Raw inputs (B, 9) for state rows ``x``; ``imu`` adds (tilt, tilt rate, yaw rate) errors first."""
        x1, x2, x3, x4, x5, x6 = x
        hd = self._half_d
        enc_l = (x3 + hd * x5) * self._enc_scale - x1 * self._enc_tilt
        enc_r = (x3 - hd * x5) * self._enc_scale - x1 * self._enc_tilt
        spd_l = (x4 + hd * x6) * self._spd_scale - x2 * self._spd_tilt
        spd_r = (x4 - hd * x6) * self._spd_scale - x2 * self._spd_tilt
        m1, m2, m6 = (x1, x2, x6) if imu is None else (x1 + imu[0], x2 + imu[1], x6 + imu[2])
        out = np.empty((x1.shape[0], 9), dtype=np.int64)
        out[:, 0] = quantise16(m1 * 8192.0)
        out[:, 1] = quantise16(m2 * 1024.0)
        out[:, 2] = quantise16(m6 * 1024.0)
        out[:, 3] = quantise32(enc_l)
        out[:, 4] = quantise32(enc_r)
        out[:, 5] = quantise16(spd_l)
        out[:, 6] = quantise16(spd_r)
        out[:, 7] = quantise32(np.asarray(position_ref_m * 1024.0))
        out[:, 8] = quantise16(np.asarray(heading_ref_rad * 4096.0))
        return out

    def measure(self, x: np.ndarray, position_ref_m: float, heading_ref_rad: float) -> np.ndarray:
        """Raw inputs (B, 9) for states (B, 6)."""
        rows = tuple(x[:, j] for j in range(6))
        return self.measure_rows(rows, position_ref_m, heading_ref_rad)


__all__ = [
    "PARAM_FIELDS",
    "BatchMatched",
    "BatchParams",
    "BatchPlant",
    "BatchSensors",
    "ImuErrors",
    "quantise16",
    "quantise32",
    "split_disturbance",
]
