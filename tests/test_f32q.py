"""float32 <-> Q conversion: the C header (firmware/core/f32q.h) and its Python mirror, bit for bit, and oracles.

The C runs in firmware/harness/f32q_main.c, built with the project's warning
set, once under UBSan + ASan and once at -O2. Oracles: exact rationals
(``fractions.Fraction``) for the decode rounding and the scales, numpy's
float32 conversion for the encode rounding (IEEE round to nearest, ties to
even) and numpy's classification of NaN, inf and subnormals.
"""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twmr.control.designfile import REPO_ROOT, BusConfig, load_design
from twmr.errors import CodegenError
from twmr.fixedpoint import f32q as f32q
from twmr.fixedpoint.f32q import Scale, Status

CORE = REPO_ROOT / "firmware" / "core"
HARNESS = REPO_ROOT / "firmware" / "harness" / "f32q_main.c"
WARN = ("-std=c11", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-pedantic")
SAN = ("-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=undefined,address", "-fno-sanitize-recover=all")
I32_MAX = 2**31 - 1

#: The scales the ODrive profile uses (design/odrive.toml, gear 5) and a direct drive (gear 1, exact powers of two).
SCALES_ODRIVE = f32q.bus_scales(load_design("design/odrive.toml").bus)
SCALES_DIRECT = f32q.bus_scales(BusConfig(gear_ratio=1.0))


@pytest.fixture(scope="module", params=["asan-ubsan", "O2"])
def harness(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.fail("gcc is required for the f32q C tests (apt-get install gcc)")
    exe = tmp_path_factory.mktemp("f32q") / "f32q_main"
    flags = SAN if request.param == "asan-ubsan" else ("-O2",)
    subprocess.run([gcc, *WARN, *flags, f"-I{CORE}", str(HARNESS), "-o", str(exe)], check=True)
    return exe


def run_c(exe: Path, records: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run the harness on (n, 5) uint32 records; returns (n, 2) answers and the 4 reject counts."""
    data = np.ascontiguousarray(records, dtype=np.uint32).tobytes()
    res = subprocess.run([str(exe)], input=data, capture_output=True, check=False, timeout=300)
    assert res.returncode == 0, res.stderr.decode(errors="replace")[-2000:]
    out = np.frombuffer(res.stdout, dtype=np.uint32)
    assert out.size == 2 * len(records) + 4
    return out[:-4].reshape(-1, 2), out[-4:]


def records(op: int, xs: list[int], scale: Scale, limit: int = 0) -> np.ndarray:
    r = np.empty((len(xs), 5), dtype=np.uint32)
    r[:, 0] = op
    r[:, 1] = np.array([x & 0xFFFFFFFF for x in xs], dtype=np.uint64).astype(np.uint32)
    r[:, 2] = scale.k_mul
    r[:, 3] = scale.k_shift
    r[:, 4] = limit
    return r


def f32(bits: int) -> float:
    return float(struct.unpack("<f", struct.pack("<I", bits & 0xFFFFFFFF))[0])


def s32(u: int) -> int:
    return u - (1 << 32) if u & 0x80000000 else u


# ------------------------------------------------------------------------ bit pattern classes ----
#: Every class of float32 bit pattern: +-0, denormals (smallest, random, largest), normals at every exponent,
#: the mantissa extremes, +-inf, quiet and signalling NaNs.
SIGN = st.sampled_from([0, 0x80000000])
MANT = st.one_of(st.sampled_from([0, 1, 0x400000, 0x7FFFFF]), st.integers(0, 0x7FFFFF))
EXP = st.one_of(st.sampled_from([0, 1, 126, 127, 128, 254, 255]), st.integers(0, 255))
BITS = st.builds(lambda s, e, m: s | (e << 23) | m, SIGN, EXP, MANT) | st.integers(0, 2**32 - 1)
SCALE_REALS = st.one_of(
    st.sampled_from([SCALES_ODRIVE.pos, SCALES_ODRIVE.vel, SCALES_DIRECT.pos, SCALES_DIRECT.vel]).map(
        lambda s: s.value
    ),
    st.floats(min_value=2.0**-40, max_value=2.0**31 - 2.0**7).map(Fraction),
)
LIMITS = st.sampled_from([32767, I32_MAX, 1, 0, 4095])


def decode_oracle(bits: int, scale: Scale, limit: int) -> tuple[Status, int]:
    """Exact: classify with numpy, then round(|x| K 2^-k) half away from zero, range-checked."""
    x = np.uint32(bits).view(np.float32)
    if np.isnan(x):
        return Status.NAN, 0
    if np.isinf(x):
        return Status.INF, 0
    if x != 0 and abs(x) < np.finfo(np.float32).smallest_normal:
        return Status.DENORMAL, 0
    exact = Fraction(float(x)) * scale.value
    mag = math.floor(abs(exact) + Fraction(1, 2))
    if mag > limit:
        return Status.RANGE, 0
    return Status.OK, -mag if exact < 0 else mag


@settings(max_examples=3000, deadline=None)
@given(BITS, SCALE_REALS, LIMITS)
def test_python_decode_is_the_exact_rounding_and_classification(bits: int, real: Fraction, limit: int) -> None:
    scale = f32q.scale_for(real)
    assert f32q.decode(bits, scale, limit) == decode_oracle(bits, scale, limit)
    assert f32q.classify(bits) == decode_oracle(bits, Scale(1, 126), I32_MAX)[0]


def _nearest_f32_oracle(exact: Fraction) -> int:
    """Round-to-nearest-even of an exact rational to float32, by numpy on an exact float64 when possible."""
    return int(np.float32(float(exact)).view(np.uint32))


@settings(max_examples=3000, deadline=None)
@given(st.integers(-(2**31), I32_MAX), SCALE_REALS.filter(lambda r: 2.0**-60 <= r <= 2.0**20))
def test_python_encode_rounds_to_nearest_even_like_numpy(v: int, real: Fraction) -> None:
    scale = f32q.scale_for(real)
    got = f32q.encode(v, scale)
    exact = v * scale.value
    if abs(v * scale.k_mul) < 2**53:  # the product is exact in float64, so numpy rounds exactly once
        assert got == _nearest_f32_oracle(exact)
    # and in every case: no float32 is nearer, and on a tie the mantissa is even
    x = Fraction(f32(got))
    assert (x == 0) == (v == 0)
    for nb in (got - 1, got + 1):
        if (nb & 0x7F800000) != 0x7F800000 and (nb ^ got) >> 31 == 0 and nb & 0x7FFFFFFF:
            d_nb, d_got = abs(Fraction(f32(nb)) - exact), abs(x - exact)
            assert d_got <= d_nb
            if d_got == d_nb:
                assert got & 1 == 0


def test_encode_of_every_torque_raw_equals_numpy_float32_of_the_exact_value() -> None:
    """All 65535 wheel torques (+-32767 raw) through both ODrive scales, vectorised against numpy."""
    v = np.arange(-32767, 32768, dtype=np.int64)
    for sc in (SCALES_ODRIVE.torque, SCALES_DIRECT.torque):
        want = (np.float64(v * sc.k_mul) * 2.0**-sc.k_shift).astype(np.float32).view(np.uint32)
        got = np.array([f32q.encode(int(x), sc) for x in v], dtype=np.uint32)
        assert np.array_equal(got, want)


# -------------------------------------------------------------------------------- edge tables ----
POS1 = SCALES_DIRECT.pos  # exactly 4096 counts per turn
assert POS1.value == 4096


@pytest.mark.parametrize(
    ("bits", "limit", "want"),
    [
        (0x00000000, I32_MAX, (Status.OK, 0)),
        (0x80000000, I32_MAX, (Status.OK, 0)),  # -0
        (0x00000001, I32_MAX, (Status.DENORMAL, 0)),  # smallest denormal
        (0x807FFFFF, I32_MAX, (Status.DENORMAL, 0)),  # largest negative denormal
        (0x00800000, I32_MAX, (Status.OK, 0)),  # smallest normal
        (0x7F800000, I32_MAX, (Status.INF, 0)),
        (0xFF800000, I32_MAX, (Status.INF, 0)),
        (0x7FC00000, I32_MAX, (Status.NAN, 0)),  # quiet NaN
        (0x7F800001, I32_MAX, (Status.NAN, 0)),  # signalling NaN
        (0xFFFFFFFF, I32_MAX, (Status.NAN, 0)),
        (0x3F800000, I32_MAX, (Status.OK, 4096)),  # 1 turn
        (0xBF800000, I32_MAX, (Status.OK, -4096)),
        (0x39000000, I32_MAX, (Status.OK, 1)),  # 2^-13 turn = 0.5 count: ties away from zero
        (0xB9000000, I32_MAX, (Status.OK, -1)),
        (0x38FFFFFF, I32_MAX, (Status.OK, 0)),  # just below half a count
        (0x48FFFFFF, I32_MAX, (Status.OK, 2147483520)),  # 524287.96875 turns, the largest float below 2^19
        (0x49000000, I32_MAX, (Status.RANGE, 0)),  # 524288 turns = 2^31 counts: one past the int32
        (0xC9000000, I32_MAX, (Status.RANGE, 0)),  # -2^31 is reserved as invalid too
        (0x7F7FFFFF, I32_MAX, (Status.RANGE, 0)),  # largest finite
        (0x40FFFE00, 32767, (Status.OK, 32767)),  # 32767 / 4096 turns: the int16 top exactly
        (0x40FFFF00, 32767, (Status.RANGE, 0)),  # 32767.5 counts rounds away to 32768
        (0x41000000, 32767, (Status.RANGE, 0)),  # 8 turns = 32768 counts > int16 max
    ],
)
def test_decode_edge_table(bits: int, limit: int, want: tuple[Status, int]) -> None:
    assert f32q.decode(bits, POS1, limit) == want
    assert decode_oracle(bits, POS1, limit) == want


UNIT = Scale(1, 0)


@pytest.mark.parametrize(
    ("v", "scale", "want"),
    [
        (0, SCALES_DIRECT.torque, 0x00000000),
        (256, SCALES_DIRECT.torque, 0x3F800000),  # 1 N*m
        (-256, SCALES_DIRECT.torque, 0xBF800000),
        (1, SCALES_DIRECT.torque, 0x3B800000),  # 2^-8 N*m
        (32767, SCALES_DIRECT.torque, 0x42FFFE00),  # 127.99609375 N*m, exact
        (-32767, SCALES_DIRECT.torque, 0xC2FFFE00),
        (1280, SCALES_ODRIVE.torque, 0x3F800000),  # 5 N*m at the wheel, gear 5: 1 N*m at the motor
        (2**24 + 1, UNIT, 0x4B800000),  # tie: to even (down)
        (2**24 + 3, UNIT, 0x4B800002),  # tie: to even (up)
        (2**25 - 1, UNIT, 0x4C000000),  # rounds up into the next binade
        (I32_MAX, UNIT, 0x4F000000),  # 2^31
        (-(2**31), UNIT, 0xCF000000),
        (-1, UNIT, 0xBF800000),
    ],
)
def test_encode_edge_table(v: int, scale: Scale, want: int) -> None:
    assert f32q.encode(v, scale) == want


def test_scales_are_the_real_ones_to_32_significant_bits() -> None:
    g = Fraction(5)
    for got, real in (
        (SCALES_ODRIVE.pos, 4096 / g),
        (SCALES_ODRIVE.vel, 2 * Fraction(math.pi) * 512 / g),
        (SCALES_ODRIVE.torque, Fraction(1, 256) / g),
    ):
        assert 2**31 <= got.k_mul < 2**32
        assert abs(got.value / real - 1) <= Fraction(1, 2**32)
    assert SCALES_DIRECT.pos == Scale(2**31, 19) and SCALES_DIRECT.torque == Scale(2**31, 39)
    with pytest.raises(CodegenError, match="positive"):
        f32q.scale_for(0.0)
    with pytest.raises(CodegenError, match="cannot be represented"):
        f32q.scale_for(2.0**40)


# ------------------------------------------------------------------------------ C vs Python ----
def _class_patterns(rng: np.random.Generator, n: int) -> np.ndarray:
    """n bit patterns, a quarter uniform over all 2^32, the rest drawn class by class."""
    sign = rng.integers(0, 2, n, dtype=np.uint64) << 31
    exp = rng.choice(np.array([0, 1, 100, 120, 126, 127, 128, 140, 150, 157, 158, 180, 254, 255], dtype=np.uint64), n)
    exp = np.where(rng.random(n) < 0.5, rng.integers(0, 256, n, dtype=np.uint64), exp)
    mant = rng.choice(np.array([0, 1, 0x400000, 0x7FFFFF], dtype=np.uint64), n)
    mant = np.where(rng.random(n) < 0.6, rng.integers(0, 0x800000, n, dtype=np.uint64), mant)
    bits = sign | (exp << 23) | mant
    uniform = rng.integers(0, 2**32, n, dtype=np.uint64)
    return np.where(rng.random(n) < 0.25, uniform, bits).astype(np.uint32)


def test_c_decode_encode_negate_equal_python_on_random_and_class_vectors(harness: Path) -> None:
    rng = np.random.default_rng(12)
    scales = [
        *SCALES_ODRIVE[:3],
        *SCALES_DIRECT[:3],
        UNIT,
        *(f32q.scale_for(2.0 ** rng.uniform(-40, 30)) for _ in range(6)),
    ]
    recs, want = [], []
    counts = {Status.NAN: 0, Status.INF: 0, Status.DENORMAL: 0, Status.RANGE: 0}
    for sc in scales:
        for limit in (32767, I32_MAX):
            bits = [int(b) for b in _class_patterns(rng, 4000)]
            recs.append(records(0, bits, sc, limit))
            for b in bits:
                s, v = f32q.decode(b, sc, limit)
                want.append((int(s), v & 0xFFFFFFFF))
                if s != Status.OK:
                    counts[s] += 1
        if sc.k_shift >= 1 or sc == UNIT:
            vs = [int(x) for x in rng.integers(-(2**31), 2**31, 3000)]
            vs += [int(x) for x in rng.integers(-32768, 32768, 1000)] + [0, 1, -1, I32_MAX, -(2**31)]
            recs.append(records(1, vs, sc))
            want += [(f32q.encode(v, sc), 0) for v in vs]
    bits = [int(b) for b in _class_patterns(rng, 2000)]
    recs.append(records(2, bits, UNIT))
    want += [(f32q.negate(b), 0) for b in bits]
    got, rejects = run_c(harness, np.concatenate(recs))
    want_arr = np.array(want, dtype=np.uint64).astype(np.uint32)
    bad = np.nonzero(np.any(got != want_arr, axis=1))[0]
    assert bad.size == 0, f"{bad.size} mismatches, first record {np.concatenate(recs)[bad[0]]}: C {got[bad[0]]}"
    assert list(rejects) == [counts[Status.NAN], counts[Status.INF], counts[Status.DENORMAL], counts[Status.RANGE]]
    assert all(c > 100 for c in counts.values())  # every class was exercised


@settings(max_examples=25, deadline=None)
@given(st.lists(BITS, min_size=1, max_size=300), SCALE_REALS, LIMITS)
def test_c_equals_python_on_hypothesis_bit_pattern_classes(harness: Path, bits: list[int], real: Fraction,
                                                          limit: int) -> None:  # fmt: skip
    sc = f32q.scale_for(real)
    got, rejects = run_c(harness, records(0, bits, sc, limit))
    want = [f32q.decode(b, sc, limit) for b in bits]
    assert [(int(s), s32(int(v)) if s == 0 else 0) for s, v in got] == [(int(s), v) for s, v in want]
    assert int(sum(rejects)) == sum(s != Status.OK for s, _ in want)


def test_the_header_has_no_floating_point_type() -> None:
    text = (CORE / "f32q.h").read_text()
    code = "\n".join(line.split("//")[0] for line in text.splitlines() if not line.lstrip().startswith(("/*", "*")))
    for word in ("float ", "double", "float)", "float*"):
        assert word not in code
