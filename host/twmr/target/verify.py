"""Back-to-back verification: the generated C (compiled with gcc on the host) against the Python twin, bit for bit.

The harness ``firmware/harness/verify_main.c`` runs ``oismc_step`` on binary
records (input + state before) and prints every output and state word.
``verify`` feeds it random vectors (uniform over the full type ranges,
log-uniform magnitudes, and an edge table: zero, +-1, extremes,
INT_MIN-adjacent, s = 0, the relay's normalisation boundaries) and every
closed-loop step of the thesis scenarios (the twin in the loop on the sampled
simulator), and compares each word with the twin: the vectorised
``twin.step_batch`` on every vector and the line-for-line ``twin.step`` on
the edge table, the trajectories and a random subset. It also reports the
accuracy of the fixed-point controller against the float discrete one.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twmr.control.designfile import REPO_ROOT, DesignFile
from twmr.errors import SimulationDiverged, ToolMissing, TwmrError
from twmr.fixedpoint import codegen as codegen
from twmr.fixedpoint.formats import FixedPointDesign, OismcConfig, fixed_point_design
from twmr.mirror.twin import RESULT_WORDS, VECTOR_WORDS, TwinController, step_batch, step_vectors
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import FloatRawController, SampledResult, iae, simulate_sampled
from twmr.sim.scenarios import SCENARIOS, THESIS_SCENARIOS
from twmr.sim.sensors import RAW_FIELDS, TORQUE_LSB_NM, RawInput
from twmr.target import build as fwbuild
from twmr.target.build import config_dir

BUILD_DIR = REPO_ROOT / "build" / "verify"
CORE_DIR = REPO_ROOT / "firmware" / "core"
HARNESS_SOURCE = REPO_ROOT / "firmware" / "harness" / "verify_main.c"
#: The warning set every build of the core must pass (firmware/sources.mk, issue 3), at -O2.
CFLAGS = ("-O2", *fwbuild.warn_flags())
SANITIZE = (*fwbuild.sanitize_flags(), "-g")
#: Unsigned result columns (the harness writes their bit patterns as int32).
UNSIGNED_RESULTS = tuple(
    i for i, n in enumerate(RESULT_WORDS) if n in {"saturation_count", "norm_shift", "root", "den", "saturation_flags"}
)


class VerifyError(TwmrError):
    """The harness could not be built or run."""

    exit_code = 4


def build_harness(
    cfg_dir: Path, *, sanitize: bool = False, extra_flags: tuple[str, ...] = (), build_root: Path = BUILD_DIR
) -> Path:
    """Compile core + constants + harness with ``CFLAGS`` (and sanitizers); returns the executable.

    Builds are cached under ``build_root`` by a hash of the sources and flags.

    Raises
    ------
    ToolMissing
        when gcc is not installed.
    VerifyError
        when the build fails (the compiler's message is included).
    """
    gcc = shutil.which("gcc")
    if gcc is None:
        raise ToolMissing("gcc is not installed (apt-get install gcc)")
    flags = (*CFLAGS, *(SANITIZE if sanitize else ()), *extra_flags)
    sources = (*fwbuild.controller_sources(cfg_dir), HARNESS_SOURCE)
    key = hashlib.sha256(" ".join(flags).encode())
    for src in (*sources, CORE_DIR / "oismc.h", cfg_dir / codegen.CONFIG_HEADER):
        key.update(src.read_bytes())
    out_dir = build_root / f"harness-{key.hexdigest()[:16]}"
    exe = out_dir / "verify_main"
    if exe.exists():
        return exe
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "verify_main.tmp"
    cmd = [gcc, *flags, f"-I{CORE_DIR}", f"-I{cfg_dir}", *map(str, sources), "-o", str(tmp)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise VerifyError(f"harness build failed ({' '.join(cmd)}):\n{res.stderr.strip()}")
    tmp.replace(exe)
    return exe


def run_harness(exe: Path, vectors: np.ndarray) -> np.ndarray:
    """Run the harness on ``(n, 15)`` vectors; returns ``(n, 29)`` int64 results (unsigned words as such)."""
    v = np.asarray(vectors, dtype=np.int64)
    data = (v & 0xFFFFFFFF).astype(np.uint32).tobytes()
    res = subprocess.run([str(exe), "step"], input=data, capture_output=True, check=False)
    if res.returncode != 0:
        raise VerifyError(
            f"harness {exe} failed with exit code {res.returncode}: {res.stderr.decode(errors='replace')[-2000:]}"
        )
    out = np.frombuffer(res.stdout, dtype=np.int32)
    if out.size != v.shape[0] * len(RESULT_WORDS):
        raise VerifyError(f"harness answered {out.size} words for {v.shape[0]} vectors")
    r = out.reshape(v.shape[0], len(RESULT_WORDS)).astype(np.int64)
    for col in UNSIGNED_RESULTS:
        r[:, col] &= 0xFFFFFFFF
    return r


def run_isqrt(exe: Path, q: np.ndarray) -> np.ndarray:
    """``oismc_isqrt32`` of each uint32 in ``q`` via the harness."""
    data = np.asarray(q, dtype=np.uint32).tobytes()
    res = subprocess.run([str(exe), "isqrt"], input=data, capture_output=True, check=False)
    if res.returncode != 0:
        raise VerifyError(f"harness isqrt failed: {res.stderr.decode(errors='replace')[-2000:]}")
    return np.frombuffer(res.stdout, dtype=np.uint32).astype(np.int64)


# ------------------------------------------------------------------------------- vectors ----
def _type_bounds(word_bits: int) -> list[tuple[int, int]]:
    """(lo, hi) of each VECTOR_WORDS column's C type."""
    raw = [(-(1 << (b - 1)), (1 << (b - 1)) - 1) for _, b in RAW_FIELDS]
    w = (-(1 << (word_bits - 1)), (1 << (word_bits - 1)) - 1)
    return [*raw, (0, 1), w, w, w, w, (0, 0xFFFFFFFF)]


def random_vectors(rng: np.random.Generator, n: int, word_bits: int) -> np.ndarray:
    """Half uniform over each type's full range, half log-uniform magnitudes (every scale, both signs)."""
    bounds = _type_bounds(word_bits)
    out = np.empty((n, len(bounds)), dtype=np.int64)
    half = n // 2
    for j, (lo, hi) in enumerate(bounds):
        out[:half, j] = rng.integers(lo, hi, size=half, endpoint=True)
        bits = max(hi.bit_length(), 1)
        mag = np.floor(2.0 ** rng.uniform(0.0, bits, size=n - half)).astype(np.int64) - 1
        sign = rng.integers(0, 2, size=n - half) * 2 - 1 if lo < 0 else 1
        out[half:, j] = np.clip(mag * sign, lo, hi)
    return out


def edge_vectors(cfg: OismcConfig) -> np.ndarray:
    """The edge table: zero, +-1, extremes, most-negative, s at 0 / relay boundaries / delta, for both primed states."""
    wb = cfg.word_bits
    bounds = _type_bounds(wb)
    rows: list[list[int]] = []
    zero = [0] * len(bounds)
    # every raw field at each of its edges, the rest zero
    for j in range(9):
        lo, hi = bounds[j]
        for val in (0, 1, -1, hi, hi - 1, lo, lo + 1, hi // 2, lo // 2):
            for primed in (0, 1):
                r = list(zero)
                r[j] = val
                r[9] = primed
                rows.append(r)
    # all raw fields at the same extreme together (the accumulators' worst cases)
    for pick in (0, 1):
        r = [bounds[j][pick] for j in range(9)] + [1, 0, 0, 0, 0, 0]
        rows.append(r)
        r2 = [bounds[j][pick] if j % 2 else bounds[j][1 - pick] for j in range(9)] + [1, 0, 0, 0, 0, 0]
        rows.append(r2)
    # s edges with e = 0 and p = 0: the S map passes s through exactly, so the relay sees these values
    lo, hi = bounds[10]
    s_edges = {
        0,
        1,
        -1,
        2,
        -2,
        hi,
        -hi,
        lo,
        lo + 1,
        cfg.delta_raw,
        -cfg.delta_raw,
        cfg.delta_raw - 1,
        cfg.delta_raw + 1,
    }
    for k in range(13, wb):
        for dv in (-1, 0, 1):
            s_edges.update({(1 << k) + dv, -((1 << k) + dv)})
    s_list = sorted(v for v in s_edges if lo <= v <= hi)
    for a in s_list:
        for b in (0, 1, -1, a, -a, hi, lo):
            if lo <= b <= hi:
                rows.append([*zero[:9], 1, a, b, 0, 0, 0])
    # p extremes against s extremes (S map worst cases), counter wrap
    for sv in (lo, hi, 0):
        for pv in (lo, hi, 0, 1, -1):
            rows.append([*zero[:9], 1, sv, -sv if sv != lo else hi, pv, -pv if pv != lo else hi, 0xFFFFFFFF])
    for cnt in (0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFE, 0xFFFFFFFF):
        rows.append([bounds[j][1] for j in range(9)] + [1, hi, lo, hi, lo, cnt])
    out = np.array(rows, dtype=np.int64)
    lo_b = np.array([b[0] for b in bounds])
    hi_b = np.array([b[1] for b in bounds])
    if ((out < lo_b) | (out > hi_b)).any():
        raise AssertionError("edge table value outside its C type")
    return out


# ----------------------------------------------------------------------------- comparison ----
@dataclass(frozen=True)
class Mismatch:
    """One differing word."""

    source: str
    index: int
    word: str
    c: int
    twin: int


def compare(source: str, c_out: np.ndarray, twin_out: np.ndarray, limit: int = 20) -> tuple[int, list[Mismatch]]:
    """Number of differing records and the first ``limit`` differing words."""
    diff = c_out != twin_out
    bad_rows = np.nonzero(diff.any(axis=1))[0]
    examples = []
    for i in bad_rows[:limit]:
        for j in np.nonzero(diff[i])[0]:
            examples.append(Mismatch(source, int(i), RESULT_WORDS[j], int(c_out[i, j]), int(twin_out[i, j])))
    return int(bad_rows.size), examples


def trajectory_vectors(controller: TwinController) -> np.ndarray:
    """The recorded (input, state before) of a twin run as harness vectors."""
    rows = []
    for words, raw in controller.trace:
        # words: s0 s1 p0 p1 ... saturation_count saturation_flags primed (OismcState.words order)
        rows.append([*raw, words[-1], words[0], words[1], words[2], words[3], words[-3]])
    return np.array(rows, dtype=np.int64).reshape(-1, len(VECTOR_WORDS))


# ------------------------------------------------------------------------------- accuracy ----
def _iae_report(fx_res: SampledResult, fl_res: SampledResult) -> dict[str, object]:
    a, b = iae(fx_res), iae(fl_res)
    floor = 1e-3
    per_state = np.abs(a - b) / np.maximum(b, floor)
    total = float(abs(a.sum() - b.sum()) / max(b.sum(), floor))
    return {
        "iae_fixed": a.tolist(),
        "iae_float": b.tolist(),
        "iae_total_rel_diff": total,
        "iae_state_rel_diff_max": float(per_state.max()),
    }


def scenario_run(fx: FixedPointDesign, name: str) -> tuple[TwinController, dict[str, object]]:
    """Closed loop of scenario ``name`` with the twin (recording) and with the float controller; accuracy numbers."""
    sc = SCENARIOS[name]
    plant = make_plant(fx.design.plant)
    ts = fx.design.ts_s
    twin = TwinController(fx, record=True)
    row: dict[str, object] = {"scenario": name, "nominal": sc.nominal}
    try:
        res_fx = simulate_sampled(plant, sc, twin, ts, name="fixed-point twin")
    except SimulationDiverged as exc:
        row["error"] = str(exc)
        return twin, row
    # Shadow: the float controller on the twin's own inputs (same trajectory) for the per-step torque error.
    shadow = FloatRawController(fx.dd)
    raws = [raw for _, raw in twin.trace]
    t_fl = np.array([shadow(raw) for raw in raws])
    t_fx = np.array([[o[0], o[1]] for o in twin.outputs], dtype=float) * TORQUE_LSB_NM
    err = np.abs(t_fx - t_fl)
    row["steps"] = len(raws)
    row["max_torque_error_nm"] = float(err.max())
    row["max_torque_error_lsb"] = float(err.max() / TORQUE_LSB_NM)
    row["narrowing_saturations"] = int(sum(bin(o[5] & 0x3FFF).count("1") for o in twin.outputs))
    row["torque_limited_steps"] = int(sum(1 for o in twin.outputs if o[5] & 0xC000))
    try:
        res_fl = simulate_sampled(plant, sc, FloatRawController(fx.dd), ts, name="float discrete")
        row.update(_iae_report(res_fx, res_fl))
    except SimulationDiverged as exc:
        row["float_error"] = str(exc)
    return twin, row


# ---------------------------------------------------------------------------------- driver ----
def odrive_core_check(df: DesignFile, *, steps: int, seed: int) -> dict[str, object]:
    """ODrive bus profile: the whole core of this design (in-process C: estimator, f32q, CANSimple, modes,
    controller) against the one oracle (``FirmwareModel``), every output frame and every verdict, over
    ``twmr.target.inproc.odrive_traffic`` (special float32 values, axis errors, stale axes, junk)."""
    from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
    from twmr.target import inproc as inproc

    lib = inproc.library_for(df)
    fw = inproc.InProcessFirmware(lib)
    model = FirmwareModel(fixed_point_design(df))
    frames = bad = 0
    examples: list[dict[str, object]] = []
    if fw.start() != model.on_boot():
        bad += 1
    for fid, data in inproc.odrive_traffic(df.bus, steps, seed):
        frames += 1
        got, want = fw.send(fid, data), model.on_frame(fid, data)
        v = model.last
        verdict = REJECT_CLASSES[v.reject] if v.rejected and v.reject is not None else None
        if got != want or fw.last_reject != verdict:
            bad += 1
            if len(examples) < 10:
                examples.append({"frame": frames, "id": fid, "data": data.hex(), "c": [(f, d.hex()) for f, d in got],
                                 "model": [(f, d.hex()) for f, d in want]})  # fmt: skip
    summary = fw.summary()
    nodes = model.nodes
    f32 = fw.f32_rejects()
    if summary["rejects"] != model.reject_counts() or nodes is None or f32 != nodes.f32_rejects:
        bad += 1
    return {"steps": steps, "frames": frames, "mismatches": bad, "examples": examples,
            "controller_steps": model.controller_steps, "rejects": summary["rejects"], "f32_rejects": f32}  # fmt: skip


def verify(
    df: DesignFile,
    *,
    vectors: int = 1_000_000,
    seed: int = 1,
    scalar_vectors: int = 20_000,
    scenarios: tuple[str, ...] = THESIS_SCENARIOS,
    sanitize: bool = False,
) -> dict[str, object]:
    """Run the back-to-back comparison and the accuracy study; returns the JSON report.

    Parameters
    ----------
    df : the design (its committed constants are used when they match, else regenerated under build/).
    vectors : random vectors (plus the edge table) compared word by word.
    seed : seed of the random vectors.
    scalar_vectors : how many of the random vectors also go through the line-for-line scalar twin.
    scenarios : closed-loop scenarios (each with the design variant of its nominal law).
    sanitize : build the harness with UBSan + ASan (slower).
    """
    t0 = time.perf_counter()
    designs: dict[str, FixedPointDesign] = {}
    exes: dict[str, Path] = {}

    def variant(nominal: str) -> tuple[FixedPointDesign, Path]:
        if nominal not in designs:
            d = df if df.nominal == nominal else df.with_(nominal=nominal)
            designs[nominal] = fixed_point_design(d)
            exes[nominal] = build_harness(config_dir(d), sanitize=sanitize)
        return designs[nominal], exes[nominal]

    fx, exe = variant(df.nominal)
    cfg = fx.config
    rng = np.random.default_rng(seed)
    edges = edge_vectors(cfg)
    rand = random_vectors(rng, vectors, cfg.word_bits)
    all_vec = np.concatenate([edges, rand])
    t_gen = time.perf_counter()
    c_out = run_harness(exe, all_vec)
    t_c = time.perf_counter()
    tw_out = step_batch(cfg, all_vec)
    t_tw = time.perf_counter()
    n_bad, examples = compare("random+edges (batch twin)", c_out, tw_out)
    n_scalar = min(scalar_vectors, rand.shape[0])
    sub = np.concatenate([edges, rand[:n_scalar]])
    sc_bad, sc_ex = compare("random+edges (scalar twin)", c_out[: sub.shape[0]], step_vectors(cfg, sub))
    t_sc = time.perf_counter()
    mismatches = n_bad + sc_bad
    examples += sc_ex
    steps = 0
    rows = []
    for name in scenarios:
        vfx, vexe = variant(SCENARIOS[name].nominal)
        twin, row = scenario_run(vfx, name)
        if twin.trace:
            tv = trajectory_vectors(twin)
            c_tr = run_harness(vexe, tv)
            tw_tr = np.array([[*o, vfx.word_bits] for o in twin.outputs], dtype=np.int64)
            tw_tr[:, list(UNSIGNED_RESULTS)] &= 0xFFFFFFFF
            bad, ex = compare(name, c_tr, tw_tr)
            bad_b, ex_b = compare(f"{name} (batch twin)", c_tr, step_batch(vfx.config, tv))
            row["mismatches"] = bad + bad_b
            mismatches += bad + bad_b
            examples += ex + ex_b
            steps += len(twin.trace)
        rows.append(row)
    odrive_core = None
    if df.bus.profile == "odrive":
        odrive_core = odrive_core_check(df, steps=max(2000, min(vectors // 50, 50_000)), seed=seed)
        mismatches += int(odrive_core["mismatches"])  # type: ignore[call-overload]
    t_end = time.perf_counter()
    torque_lsb = [float(r["max_torque_error_lsb"]) for r in rows if "max_torque_error_lsb" in r]  # type: ignore[arg-type]
    iae_diffs = [float(r["iae_total_rel_diff"]) for r in rows if "iae_total_rel_diff" in r]  # type: ignore[arg-type]
    return {
        "design": df.source,
        "sha256": df.sha256(),
        "word_bits": cfg.word_bits,
        "sanitize": sanitize,
        "seed": seed,
        "vectors": int(all_vec.shape[0]),
        "random_vectors": int(rand.shape[0]),
        "edge_vectors": int(edges.shape[0]),
        "scalar_twin_vectors": int(sub.shape[0]),
        "steps": steps,
        "mismatches": mismatches,
        "mismatch_examples": [m.__dict__ for m in examples[:20]],
        "accuracy": {
            "scenarios": rows,
            "max_torque_error_lsb": max(torque_lsb, default=None),
            "max_iae_total_rel_diff": max(iae_diffs, default=None),
            "target_iae_rel_diff": 0.02,
        },
        **({"odrive_core": odrive_core} if odrive_core is not None else {}),
        "seconds": {
            "generate": t_gen - t0,
            "c_harness": t_c - t_gen,
            "batch_twin": t_tw - t_c,
            "scalar_twin": t_sc - t_tw,
            "scenarios": t_end - t_sc,
            "total": t_end - t0,
        },
    }


__all__ = [
    "CFLAGS",
    "SANITIZE",
    "RawInput",
    "build_harness",
    "compare",
    "config_dir",
    "edge_vectors",
    "random_vectors",
    "run_harness",
    "run_isqrt",
    "verify",
]
