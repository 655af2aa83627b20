"""Closed loop with a raw IMU: the IMU model and the estimator twin in front of the twin controller (Python only).

Per sample k: the plant state and its derivative (eq. 3.39 with the torque
held over the last period and the scenario's disturbances at t_k) give the
IMU model's raw sample (``twmr.sim.imu``); the estimator twin turns it, with the
wheel speeds, into the controller's IMU inputs; the fixed-point twin
controller computes the torques. The ideal-pitch run is the same loop with
the sensor model's exact pitch, pitch rate and yaw rate (``twmr.sim.sampled``).
``compare`` returns both IAE vectors (the Tables 5.2-5.4 layout: one row
per state). The HIL version of this loop waits for the one-loop rewrite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twmr.control import estimator as est
from twmr.control.designfile import DesignFile
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.twin import TwinController
from twmr.sim.imu import CALIBRATED_ACCEL_OFFSET_MG, PRE_ROLL_S, ImuModel, ImuSample
from twmr.sim.plant import STATE_NAMES, FloatArray
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import SampledLoop, SampledResult, iae, simulate_sampled
from twmr.sim.scenarios import SCENARIOS


@dataclass(frozen=True)
class ImuRun:
    """A closed-loop run with the estimator: the sampled result plus the estimate's error per sample."""

    result: SampledResult
    pitch_error_rad: FloatArray  # estimated - true pitch
    bias_est_radps: FloatArray
    bias_true_radps: FloatArray
    estimator_saturations: int




def run_with_imu(
    df: DesignFile,
    scenario: str,
    seed: int = 0,
    *,
    ideal_imu: bool = False,
    pre_roll_s: float = PRE_ROLL_S,
    accel_offset_mg: float | None = CALIBRATED_ACCEL_OFFSET_MG,
    trace: list[tuple[ImuSample, int, int, list[int]]] | None = None,
) -> ImuRun:
    """Run ``scenario`` with the IMU model + estimator twin + twin controller.

    ``trace`` (a list) receives ``(imu sample, speed_left_raw, speed_right_raw, state words before)`` of
    every estimator step, pre-roll included: the vectors the C harness replays.
    """

    def est_step(sample: ImuSample, sl: int, sr: int) -> None:
        if trace is not None:
            trace.append((sample, sl, sr, st.words()))
        est.step(cfg, st, sample, sl, sr, out)

    pl = make_plant(df.plant)
    scen = SCENARIOS[scenario]
    fx = fixed_point_design(df)
    ctrl = TwinController(fx)
    cfg = est.estimator_config(df)
    ed = est.design(df)
    imu = ImuModel(pl.params, df.ts_s, seed, mount_height_m=ed.h_m, accel_offset_mg=accel_offset_mg, ideal=ideal_imu)
    st, out = est.EstState(), est.EstOutput()
    loop = SampledLoop(pl, scen, df.ts_s)
    n = math.floor(scen.duration_s / df.ts_s + 1e-9) + 1
    xs, us, refs = np.empty((n, 6)), np.empty((n, 2)), np.zeros((n, 6))
    perr, best, btrue = np.empty(n), np.empty(n), np.empty(n)
    raws = []
    u_held = (0.0, 0.0)
    dist = scen.disturbances
    rate_unit = ed.part.gyro_lsb_radps * 2.0**-est.BIAS_FRAC
    raw0 = loop.sample()
    for _ in range(round(pre_roll_s / df.ts_s)):  # held still at x(0): no acceleration
        est_step(imu.sample(loop.x, np.zeros(6)), raw0.speed_left_raw, raw0.speed_right_raw)
    for k in range(n):
        t = loop.t
        sample = imu.sample_in_loop(loop.x, u_held, dist, t)
        raw = loop.sample()
        est_step(sample, raw.speed_left_raw, raw.speed_right_raw)
        raw = raw._replace(pitch_raw=out.pitch_raw, pitch_rate_raw=out.pitch_rate_raw, yaw_rate_raw=out.yaw_rate_raw)
        u = ctrl(raw)
        xs[k] = loop.x
        us[k] = u
        pos, head = scen.setpoints.at(t)
        refs[k, 2], refs[k, 4] = pos, head
        perr[k] = out.pitch_raw * 2.0**-13 - loop.x[0]
        best[k] = st.bias * rate_unit
        btrue[k] = float(imu.gyro_bias[1])
        raws.append(raw)
        u_held = (float(u[0]), float(u[1]))
        if k + 1 < n:
            loop.apply(*u_held)
    tt = np.arange(n, dtype=np.float64) * float(df.ts_s)
    res = SampledResult(scen.name, pl.name, "twin+estimator", df.ts_s, tt, xs, us, refs, np.array(raws, dtype=np.int64))
    return ImuRun(res, perr, best, btrue, st.saturation_count)


def run_ideal(df: DesignFile, scenario: str) -> SampledResult:
    """The same scenario with the sensor model's exact IMU values (the reference)."""
    return simulate_sampled(make_plant(df.plant), SCENARIOS[scenario], TwinController(fixed_point_design(df)), df.ts_s)


def compare(df: DesignFile, scenario: str = "case3-matched", seed: int = 0) -> dict[str, object]:
    """IAE per state with the estimator vs the ideal-pitch run, and the relative change (JSON-friendly)."""
    ideal = iae(run_ideal(df, scenario))
    run = run_with_imu(df, scenario, seed)
    with_est = iae(run.result)
    rel = (with_est - ideal) / ideal
    return {
        "scenario": scenario,
        "seed": seed,
        "states": list(STATE_NAMES),
        "iae_ideal": ideal.tolist(),
        "iae_estimator": with_est.tolist(),
        "relative_change": rel.tolist(),
        "max_abs_pitch_error_rad": float(np.abs(run.pitch_error_rad).max()),
        "rms_pitch_error_rad": float(np.sqrt(np.mean(run.pitch_error_rad**2))),
        "final_bias_error_radps": float(run.bias_est_radps[-1] - run.bias_true_radps[-1]),
        "estimator_saturations": run.estimator_saturations,
    }
