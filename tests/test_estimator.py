"""The attitude estimator: C (firmware/core/estimator.c) against its twin bit for bit, the IMU model, the loop."""

from __future__ import annotations

import dataclasses
import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from twmr.control import estimator as est
from twmr.control.designfile import REPO_ROOT, load_design
from twmr.report import imuloop as imuloop
from twmr.sim.imu import ICM42688P, ImuModel, ImuSample, body_rates, specific_force
from twmr.sim.plant import Params, nonlinear_rhs

CORE = REPO_ROOT / "firmware" / "core"
GEN = REPO_ROOT / "firmware" / "generated"
HARNESS = REPO_ROOT / "firmware" / "harness" / "estimator_main.c"
WARN = ("-std=c11", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-pedantic")
SAN = ("-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=undefined,address", "-fno-sanitize-recover=all")
DF = load_design("design/odrive.toml")
CFG = est.estimator_config(DF)
I32 = 2**31 - 1


def build(out: Path, gen: Path, flags: tuple[str, ...]) -> Path:
    """The harness with the shifts of ``gen/estimator_config.h`` (and its EST_CONFIG)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.fail("gcc is required for the estimator C tests")
    srcs = (HARNESS, CORE / "estimator.c", gen / "estimator_config.c")
    subprocess.run([gcc, *WARN, *flags, f"-I{CORE}", f"-I{gen}", *map(str, srcs), "-o", str(out)], check=True)
    return out


@pytest.fixture(scope="module", params=["asan-ubsan", "O2"])
def harness(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    flags = SAN if request.param == "asan-ubsan" else ("-O2",)
    return build(tmp_path_factory.mktemp("est") / "estimator_main", GEN, flags)


def _cfg_words(cfg: est.EstConfig) -> np.ndarray:
    return np.array([getattr(cfg, f) & 0xFFFFFFFF for f in est.C_FIELDS], dtype=np.uint64).astype(np.uint32)


def _record(imu: ImuSample, sl: int, sr: int, words: list[int]) -> list[int]:
    theta, bias, bias_z, sum_prev, rate_prev, primed, count, _flags = words
    rp = rate_prev & 0xFFFFFFFFFFFFFFFF
    return [*imu, sl, sr, theta, bias, bias_z, sum_prev, rp & 0xFFFFFFFF, rp >> 32, primed, count]


def run_c(exe: Path, cfg: est.EstConfig, recs: list[list[int]]) -> np.ndarray:
    data = _cfg_words(cfg).tobytes() + (np.array(recs, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32).tobytes()
    res = subprocess.run([str(exe)], input=data, capture_output=True, check=False, timeout=300)
    assert res.returncode == 0, res.stderr.decode(errors="replace")[-2000:]
    return np.frombuffer(res.stdout, dtype=np.int32).reshape(-1, 12).astype(np.int64)


def twin(cfg: est.EstConfig, rec: list[int]) -> list[int]:
    st = est.EstState(rec[8], rec[9], rec[10], rec[11], 0, rec[14], rec[15])
    rp = rec[12] | (rec[13] << 32)
    st.rate_prev = rp - (1 << 64) if rp >> 63 else rp
    out = est.EstOutput()
    est.step(cfg, st, ImuSample(*rec[:6]), rec[6], rec[7], out)
    rp = st.rate_prev & 0xFFFFFFFFFFFFFFFF
    words = [*out.words(), st.theta, st.bias, st.bias_z, st.sum_prev, rp & 0xFFFFFFFF, rp >> 32, st.primed,
             st.saturation_count, st.saturation_flags]  # fmt: skip
    return [w - (1 << 32) if w >= 1 << 31 else w for w in words]


def _compare(exe: Path, cfg: est.EstConfig, recs: list[list[int]]) -> None:
    got = run_c(exe, cfg, recs)
    for i, rec in enumerate(recs):
        want = twin(cfg, rec)
        assert list(got[i]) == want, f"record {i} {rec}: C {list(got[i])} twin {want}"


def test_generated_config_is_the_python_quantiser_of_the_default_design(tmp_path: Path) -> None:
    exe = build(tmp_path / "gen", GEN, ("-O2",))
    res = subprocess.run([str(exe), "generated"], input=b"", capture_output=True, check=True)
    cfg = est.estimator_config(load_design())
    words = np.frombuffer(res.stdout, dtype=np.uint32)
    assert np.array_equal(words[:12], _cfg_words(cfg))
    assert list(words[12:20]) == [getattr(cfg, f) for f in est.SHIFT_FIELDS]


def test_c_equals_twin_on_a_closed_loop_trajectory(harness: Path) -> None:
    trace: list[tuple[ImuSample, int, int, list[int]]] = []
    imuloop.run_with_imu(DF, "case3-matched", seed=3, trace=trace)
    recs = [_record(*t) for t in trace[::2]]  # pre-roll and run, every second step
    assert len(recs) > 1500
    _compare(harness, CFG, recs)


def _random_records(rng: np.random.Generator, n: int, cfg: est.EstConfig) -> list[list[int]]:
    i16 = rng.integers(-32768, 32768, (n, 8))
    recs = []
    for j in range(n):
        rate_lim = (32768 << 16) + cfg.bias_max
        recs.append([
            *map(int, i16[j]),
            int(rng.integers(-I32, I32 + 1)) if j % 2 else int(rng.integers(-(2**29), 2**29)),
            int(rng.integers(-cfg.bias_max, cfg.bias_max + 1)),
            int(rng.integers(-cfg.bias_max, cfg.bias_max + 1)),
            int(rng.integers(-65536, 65535)),
            0, 0,
            int(rng.integers(0, 2)),
            int(rng.integers(0, 2**32)),
        ])  # fmt: skip
        rp = int(rng.integers(-rate_lim, rate_lim + 1)) & 0xFFFFFFFFFFFFFFFF
        recs[-1][12], recs[-1][13] = rp & 0xFFFFFFFF, rp >> 32
    return recs


def test_c_equals_twin_on_random_vectors_over_the_full_ranges(harness: Path) -> None:
    rng = np.random.default_rng(4)
    _compare(harness, CFG, _random_records(rng, 6000, CFG))


def test_c_equals_twin_for_another_designs_constants(tmp_path: Path) -> None:
    """Ts = 10 ms: other coefficients and shifts, generated and compiled into their own harness."""
    df2 = DF.with_(ts_s=0.01)
    cfg2 = est.estimator_config(df2)
    assert cfg2 != CFG
    gen = tmp_path / "gen"
    gen.mkdir()
    for name, data in est.generate_config(df2).items():
        (gen / name).write_bytes(data)
    exe = build(tmp_path / "est2", gen, SAN)
    _compare(exe, cfg2, _random_records(np.random.default_rng(5), 2000, cfg2))


def _edge(gyro_y: int = 0, acc_x: int = 0, gyro_z: int = 0, sl: int = 0, sr: int = 0, theta: int = 0,
          bias: int = 0, bias_z: int = 0, sum_prev: int = 0, rate_prev: int = 0, primed: int = 1,
          count: int = 0) -> list[int]:  # fmt: skip
    return _record(ImuSample(0, gyro_y, gyro_z, acc_x, 0, 8192), sl, sr,
                   [theta, bias, bias_z, sum_prev, rate_prev, primed, count, 0])  # fmt: skip


EDGES = {
    "zero": (_edge(), 0),
    "first step from the accelerometer": (_edge(acc_x=-4096, primed=0), 0),
    "accelerometer beyond 1 g clamps sin": (_edge(acc_x=-32768, primed=0), est.FLAG_S),
    "positive full-scale accel": (_edge(acc_x=32767, primed=0), est.FLAG_S),
    "pitch at the int32 top keeps rising": (
        _edge(gyro_y=32767, theta=I32, acc_x=-32768),
        est.FLAG_THETA | est.FLAG_S | est.FLAG_PITCH | est.FLAG_RATE,
    ),
    "pitch at the int32 bottom": (
        _edge(gyro_y=-32768, theta=-I32, acc_x=32767),
        est.FLAG_THETA | est.FLAG_S | est.FLAG_PITCH | est.FLAG_RATE,
    ),
    "bias at its limit": (_edge(bias=CFG.bias_max, theta=2**28, acc_x=0), est.FLAG_BIAS),
    "a 131068-LSB speed jump clamps sin": (_edge(sl=-32768, sr=-32768, sum_prev=65534), est.FLAG_S),
    "yaw gyro full scale": (_edge(gyro_z=-32768), est.FLAG_YAW | est.FLAG_BIAS_Z),
    "yaw bias at its limit": (_edge(gyro_z=32767, bias_z=-CFG.bias_max), est.FLAG_YAW | est.FLAG_BIAS_Z),
    "counter wraps": (_edge(acc_x=-32768, primed=0, count=2**32 - 1), est.FLAG_S),
}


@pytest.mark.parametrize("name", list(EDGES))
def test_edge_table_c_equals_twin_and_flags_the_clamps(harness: Path, name: str) -> None:
    rec, flags = EDGES[name]
    want = twin(CFG, rec)
    assert list(run_c(harness, CFG, [rec])[0]) == want
    assert want[11] & 0xFFFFFFFF == flags
    if name == "counter wraps":
        assert want[10] == 0


# --------------------------------------------------------------------------------- behaviour ----
def test_the_specific_force_is_gravity_at_rest_and_adds_the_wheel_and_pitch_accelerations() -> None:
    g = 9.81
    assert specific_force((0.0,) * 6, (0.0,) * 6, 0.1, g) == pytest.approx((0.0, 0.0, g))
    f = specific_force((0.2, 0, 0, 0, 0, 0), (0.0,) * 6, 0.1, g)
    assert f == pytest.approx((-g * math.sin(0.2), 0.0, g * math.cos(0.2)))
    # finite-difference check of the IMU point's acceleration on the nonlinear plant
    p = Params()
    x = np.array([0.15, 0.8, 0.0, 0.4, 0.0, 0.3])
    u = np.array([5.0, 3.0])
    dx = nonlinear_rhs(x, u, p)
    h, dt = 0.1, 1e-6

    def imu_pos(xx: np.ndarray) -> np.ndarray:
        return np.array([xx[2] + h * math.sin(xx[0]), h * math.cos(xx[0])])

    def vel(xx: np.ndarray) -> np.ndarray:
        return np.array([xx[3] + h * math.cos(xx[0]) * xx[1], -h * math.sin(xx[0]) * xx[1]])

    acc = (vel(x + dt * dx) - vel(x - dt * dx)) / (2 * dt)
    fw = acc + np.array([0.0, p.g_mps2])
    bx = np.array([math.cos(x[0]), -math.sin(x[0])])
    bz = np.array([math.sin(x[0]), math.cos(x[0])])
    fx, _fy, fz = specific_force(x, dx, h, p.g_mps2)
    assert fx == pytest.approx(fw @ bx, abs=1e-5) and fz == pytest.approx(fw @ bz, abs=1e-5)
    assert body_rates(x) == pytest.approx((0.3 * math.sin(0.15), 0.8, -0.3 * math.cos(0.15)))


def test_the_imu_model_is_seeded_quantised_and_saturated() -> None:
    p = Params()
    a, b = ImuModel(p, 0.005, 7), ImuModel(p, 0.005, 7)
    x = (0.1, 0.5, 0.0, 0.0, 0.0, 0.0)
    assert [a.sample(x, (0.0,) * 6) for _ in range(5)] == [b.sample(x, (0.0,) * 6) for _ in range(5)]
    assert ImuModel(p, 0.005, 8).sample(x, (0.0,) * 6) != ImuModel(p, 0.005, 7).sample(x, (0.0,) * 6)
    ideal = ImuModel(p, 0.005, ideal=True)
    s = ideal.sample((0.0, 1.0, 0.0, 0.0, 0.0, 0.0), (0.0,) * 6)
    assert s.gyro_y == round(1.0 / ICM42688P.gyro_lsb_radps)
    assert s.acc_z == round((9.81 - 0.1 * 1.0**2) / ICM42688P.accel_lsb_mps2)  # gravity less the centripetal h w^2
    fast = ideal.sample((0.0, 50.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 60.0, 0.0, 0.0))
    assert fast.gyro_y == 32767 and fast.acc_x == 32767  # 2865 dps and 6 g are beyond +-2000 dps / +-4 g
    noisy = ImuModel(p, 0.005, 1)
    g = np.array([noisy.sample(x, (0.0,) * 6).gyro_y for _ in range(4000)])
    sigma_lsb = noisy.gyro_sigma / ICM42688P.gyro_lsb_radps
    assert abs(np.std(g) - math.hypot(sigma_lsb, 1 / math.sqrt(12))) < 0.15
    drift0 = noisy.gyro_bias.copy()
    for _ in range(2000):
        noisy.sample(x, (0.0,) * 6)
    assert not np.array_equal(drift0, noisy.gyro_bias)  # the bias drifts


def test_a_still_robot_converges_to_its_tilt_and_gyro_bias() -> None:
    p = Params()
    imu = ImuModel(p, DF.ts_s, 5, accel_offset_mg=0.0)
    st, out = est.EstState(), est.EstOutput()
    x = (0.12, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(6000):  # 30 s
        est.step(CFG, st, imu.sample(x, (0.0,) * 6), 0, 0, out)
    assert out.pitch_raw * 2.0**-13 == pytest.approx(0.12, abs=2e-3)
    unit = ICM42688P.gyro_lsb_radps * 2.0**-16
    assert st.bias * unit == pytest.approx(imu.gyro_bias[1], abs=2e-3)
    assert st.bias_z * unit == pytest.approx(imu.gyro_bias[2], abs=2e-3)
    assert abs(out.yaw_rate_raw) <= 3 and st.saturation_count == 0


def test_closed_loop_with_imu_and_estimator_balances_case3_matched() -> None:
    """IAE per state against the ideal-pitch run (Tables 5.2-5.4 layout); the numbers are in the report."""
    rep = imuloop.compare(DF, "case3-matched", seed=0)
    rel = dict(zip(rep["states"], rep["relative_change"], strict=True))  # type: ignore[call-overload]
    assert rep["estimator_saturations"] == 0 and rep["max_abs_pitch_error_rad"] < 0.02
    assert abs(float(imuloop.run_with_imu(DF, "case3-matched", seed=0).result.x[-1, 0])) < 0.01  # balanced
    for state in rep["states"]:  # type: ignore[attr-defined]
        assert abs(rel[state]) < 0.10, (state, rel)  # issue 12's target, every state (bench/bench_estimator_iae.py)


def test_the_accelerometer_angle_takes_out_the_acceleration_seen_through_cos_pitch() -> None:
    """At 0.3 rad while the wheels accelerate at -5 m/s^2 (case 3's catch), meas is the pitch to 5 mrad.

    Without the A (1 - cos) / g term it was 0.023 rad off here (and case 3's position IAE +11.5 %); what
    is left is the third-order series' s^2 standing for pitch^2 in that term."""
    ts, r_m = DF.ts_s, est.design(DF).r_m
    a_mps2, tilt = -5.0, 0.3
    dsum = round(2 * a_mps2 * ts / r_m / 2.0**-9)  # d(speed_left + speed_right) over one period, LSB
    assert dsum == -128
    dx = (0.0, 0.0, 0.0, dsum / 2 * 2.0**-9 * r_m / ts, 0.0, 0.0)  # the wheel acceleration, no pitch acceleration
    imu = ImuModel(Params(), ts, ideal=True, mount_height_m=est.design(DF).h_m)
    sample = imu.sample((tilt, 0.0, 0.0, 0.0, 0.0, 0.0), dx)
    take_all = dataclasses.replace(CFG, k1=1 << CFG.s_k1, k2=0)  # theta = meas: the measurement alone
    st = est.EstState(theta=round(tilt * 2**28), sum_prev=0, primed=1)
    est.step(take_all, st, sample, dsum // 2, dsum // 2, est.EstOutput())
    uncorrected = abs(a_mps2 / 9.81 * (1 - math.cos(tilt)))
    assert uncorrected > 0.02
    assert st.theta * 2.0**-28 == pytest.approx(tilt, abs=uncorrected / 4)


def test_the_twins_constants_are_the_c_headers() -> None:
    """estimator.h's formats, constants and flags against the twin's (one truth, read, not copied twice)."""
    text = (CORE / "estimator.h").read_text()
    defs = {m[0]: int(m[1]) for m in re.findall(r"^#define (EST_\w+) \(?(\d+)u?(?: << \d+)?\)?", text, re.M)}
    flags = {m[0]: 1 << int(m[1]) for m in re.findall(r"^#define (EST_FLAG_\w+) \(1u << (\d+)\)", text, re.M)}
    assert defs["EST_THETA_FRAC"] == est.THETA_FRAC and defs["EST_BIAS_FRAC"] == est.BIAS_FRAC
    assert defs["EST_PITCH_FRAC"] == est.PITCH_FRAC and defs["EST_THIRD_Q32"] == est.THIRD_Q32
    twin_flags = {f"EST_{n}": v for n, v in vars(est).items() if n.startswith("FLAG_")}
    assert flags == twin_flags and len(flags) == 7
