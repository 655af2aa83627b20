"""The batch twin, plant and sensors (numpy, B runs at once) against their scalar originals, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.batchtwin import RAW_BOUNDS, BatchTwin, step_records
from twmr.mirror.twin import OismcOutput, OismcState, TwinController, step, step_vectors
from twmr.sim import sensors as sn
from twmr.sim.batchplant import BatchMatched, BatchParams, BatchPlant, BatchSensors, quantise16, quantise32
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import SampledLoop
from twmr.sim.scenarios import scenario
from twmr.sim.sensors import RAW_FIELDS, RawInput, SensorModel
from twmr.target import verify as verify


@pytest.fixture(scope="module", params=[32, 16], ids=["w32", "w16"])
def fx(request: pytest.FixtureRequest) -> FixedPointDesign:
    df = load_design() if request.param == 32 else load_design("design/word16.toml")
    return fixed_point_design(df)


def _scalar(fx: FixedPointDesign, vec: np.ndarray) -> np.ndarray:
    ref = step_vectors(fx.config, vec)
    ref[:, list(verify.UNSIGNED_RESULTS)] &= 0xFFFFFFFF
    return ref


# ------------------------------------------------------------------------------ the batch twin ----
def test_batch_twin_equals_scalar_twin_on_the_edge_table(fx: FixedPointDesign) -> None:
    vec = verify.edge_vectors(fx.config)
    got = step_records(fx.config, vec)
    ref = _scalar(fx, vec)
    bad = np.nonzero((got != ref).any(axis=1))[0]
    assert bad.size == 0, f"{bad.size} edge vectors differ, first {vec[bad[0]].tolist()}"


def test_batch_twin_equals_scalar_twin_on_random_batches(fx: FixedPointDesign, rng: np.random.Generator) -> None:
    # Half uniform over every C type (saturates most maps), half log-uniform magnitudes.
    vec = verify.random_vectors(rng, 20_000, fx.word_bits)
    got = step_records(fx.config, vec)
    ref = _scalar(fx, vec)
    assert np.array_equal(got, ref)
    flags = ref[:, 5]
    assert (flags != 0).mean() > 0.3, "the random batch must exercise saturation"


def test_batch_twin_steps_many_runs_like_as_many_scalar_twins(fx: FixedPointDesign, rng: np.random.Generator) -> None:
    """Stateful stepping over 60 steps: every state and output word of every run after every step."""
    b = 40
    bt = BatchTwin(fx, b)
    states = [OismcState() for _ in range(b)]
    out = OismcOutput()
    scale = np.array([2.0 ** (bits - 1) - 1 for _, bits in RAW_FIELDS])
    for k in range(60):
        # Small signals for most runs, saturating ones for a few, changing magnitude over time.
        mag = np.where(np.arange(b) % 7 == 0, 1.0, 10.0 ** rng.uniform(-5, -1, b))[:, None]
        raw = np.round(rng.uniform(-1, 1, (b, 9)) * mag * scale).astype(np.int64)
        bt.step(raw)
        words = bt.words()
        outs = bt.output_words()
        for i in range(b):
            step(fx.config, states[i], RawInput(*raw[i].tolist()), out)
            assert words[i].tolist() == [w & 0xFFFFFFFF if j == 21 else w for j, w in enumerate(states[i].words())], (
                f"run {i} step {k}"
            )
            assert outs[i].tolist() == out.words(), f"run {i} step {k}"
    assert int(bt.saturation_count.max()) > 0


def test_batch_twin_counts_saturation_like_the_scalar_twin_at_full_scale(fx: FixedPointDesign) -> None:
    b = 4
    bt = BatchTwin(fx, b)
    st = [OismcState() for _ in range(b)]
    out = OismcOutput()
    extreme = np.array([[s * (int(RAW_BOUNDS[j]) - 1) for j in range(9)] for s in (1, -1, 1, -1)], dtype=np.int64)
    for _ in range(5):
        bt.step(extreme)
        for i in range(b):
            step(fx.config, st[i], RawInput(*extreme[i].tolist()), out)
    assert bt.saturation_count.tolist() == [s.saturation_count for s in st]
    assert min(bt.saturation_count.tolist()) > 0


def test_int64_cannot_overflow_by_the_accumulator_argument(fx: FixedPointDesign) -> None:
    """Every map's worst case (all inputs at their type bound, signs matching the coefficients, plus the
    rounding constant) fits its accumulator, and int64 evaluates exactly that worst case without wrapping
    (so no input can wrap: |acc| is at most the worst case)."""
    int64_max = np.iinfo(np.int64).max
    for name, m in fx.maps.items():
        acc_max = (1 << (m.acc_bits - 1)) - 1
        worst = m.worst_case()
        assert worst <= acc_max <= int64_max, f"{name}: worst case {worst} exceeds 2^{m.acc_bits - 1} - 1"
        xs = [int(math.copysign(t.xmax, c)) for c, t in zip(m.coefs, m.terms, strict=True)]
        exact = sum(c * x for c, x in zip(m.coefs, xs, strict=True)) + ((1 << (m.shift - 1)) if m.shift else 0)
        c64 = np.array(m.coefs, dtype=np.int64)
        x64 = np.array(xs, dtype=np.int64)
        acc = np.int64(0)
        for c, x in zip(c64, x64, strict=True):  # partial sums in order, as the C accumulates
            acc = acc + c * x
        acc = acc + np.int64((1 << (m.shift - 1)) if m.shift else 0)
        assert int(acc) == exact, f"{name}: int64 wrapped at the worst case"
        assert abs(exact) <= worst
    with pytest.raises(ValueError):
        BatchTwin.check_inputs(np.array([[0, 0, 0, 0, 0, 1 << 15, 0, 0, 0]], dtype=np.int64))
    BatchTwin.check_inputs(np.array([[int(v) - 1 for v in RAW_BOUNDS], [-int(v) for v in RAW_BOUNDS]]))


# --------------------------------------------------------------------------------- the sensors ----
def test_quantisation_rounds_exactly_as_the_sensor_model() -> None:
    ties = np.arange(-40, 40) + 0.5
    near = np.concatenate([np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf)])
    edges16 = np.array([32766.5, 32767.0, 32767.5, 32768.0, -32766.5, -32767.5, -32768.5, 1e300, -1e300, 0.0, -0.0])
    edges32 = np.array([2.0**31, 2.0**31 - 1, 2.0**31 - 0.5, -(2.0**31), -(2.0**31) + 0.5, 2.0**31 - 1.5,
                        math.inf, -math.inf, math.nan, 1e300, -1e300])  # fmt: skip
    rnd = np.random.default_rng(5).normal(0, 1e4, 2000)
    for v in (ties, near, edges16, rnd):
        assert quantise16(v).tolist() == [sn._q16(float(x)) for x in v]
    for v in (ties, near, edges32, rnd * 1e5):
        assert quantise32(v).tolist() == [sn._q32(float(x)) for x in v]


def test_batch_sensors_equal_the_sensor_model_per_run_geometry(rng: np.random.Generator) -> None:
    b = 500
    r = rng.uniform(0.05, 0.3, b)
    d = rng.uniform(0.3, 0.8, b)
    x = rng.normal(0, 1, (b, 6)) * np.array([0.5, 3, 50, 5, 3, 3])
    bs = BatchSensors(r, d)
    got = bs.measure(x, 1.25, -0.5)
    for i in range(b):
        assert got[i].tolist() == list(SensorModel(r[i], d[i]).measure(x[i], 1.25, -0.5)), i


# ---------------------------------------------------------------------- the sampled plant loop ----
@pytest.mark.parametrize("name", ["case2-matched", "case3-params", "case3-unmatched"])
def test_batch_closed_loop_reproduces_the_scalar_loop_bit_for_bit(name: str) -> None:
    """Nominal runs through BatchPlant + BatchSensors + BatchTwin give the scalar loop's raw inputs and states
    exactly (length variation, parameter ramp, matched and unmatched disturbances)."""
    df = load_design()
    fx = fixed_point_design(df)
    pl = make_plant(df.plant)
    sc = scenario(name)
    ts = df.ts_s
    steps = 300
    loop = SampledLoop(pl, sc, ts)
    twin = TwinController(fx)
    b = 3
    params = BatchParams.repeat(pl.params, b)
    sin = next(p for p in sc.disturbances.parts if type(p).__name__ == "MatchedSinusoid")  # type: ignore[attr-defined]
    matched = BatchMatched(np.full(b, sin.amp_left), np.full(b, sin.amp_right), np.full(b, sin.phase_left),
                           np.full(b, sin.phase_right), sin.omega_rps)  # fmt: skip
    plant_b = BatchPlant(params, sc.disturbances, ts, matched=matched)
    sens = BatchSensors(params.r_m, params.d_m)
    bt = BatchTwin(fx, b)
    x = tuple(np.full(b, v) for v in sc.x0)
    for k in range(steps):
        raw = loop.sample()
        pos, head = sc.setpoints.at(loop.t)
        raw_b = sens.measure_rows(x, pos, head)  # type: ignore[arg-type]
        assert all(raw_b[i].tolist() == list(raw) for i in range(b)), f"raw differs at step {k}"
        u = twin(raw)
        tq = bt.step(raw_b) * sn.TORQUE_LSB_NM
        assert tq[0].tolist() == [u[0]] * b and tq[1].tolist() == [u[1]] * b
        loop.apply(*u)
        x = plant_b.advance_rows(k * ts, x, tq[0], tq[1])  # type: ignore[arg-type]
        assert all(x[j].tolist() == [loop.x[j]] * b for j in range(6)), f"state differs after step {k}"


def test_a_run_does_not_depend_on_its_batch() -> None:
    from twmr.report.montecarlo import RESULT_COLUMNS, McSpec, simulate_runs
    from twmr.sim.uncertainty import load_uncertainty

    spec = McSpec("case3-matched", load_design(), load_uncertainty(), seed=3, duration_s=1.0)
    together = simulate_runs(spec, [4, 9, 2])
    for i, k in enumerate((4, 9, 2)):
        alone = simulate_runs(spec, [k])
        for c in RESULT_COLUMNS:
            assert np.array_equal(alone[c], together[c][i : i + 1], equal_nan=True), (c, k)
