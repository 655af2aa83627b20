"""Processor-in-the-loop: the controller core cross-compiled for Cortex-M4, run under QEMU mps2-an386, against the twin.

The image ``firmware/ports/qemu-mps2`` links ``firmware/core/oismc.c`` and the
design's generated constants with the STM32 image's compiler and flags
(``firmware/ports/stm32f4/arm-flags.mk``) and a semihosting runner
(``pil_main.c``) that reads the host verify harness's 15-word vectors from a
host file and writes its 29-word results. So the same vectors that
``twmr verify`` sends to the host build go to the target build, and the twin
(``twmr.mirror.twin.step_batch``, and the recorded closed-loop outputs) must agree
with both word for word:

* the verify edge table and N random (input, state) vectors;
* every step of the thesis scenarios' closed loops with the twin in the loop
  (the sensor streams the robot would see), each scenario with the design
  variant of its nominal law.

Instruction counts are deterministic: QEMU's ``-icount shift=0`` advances
virtual time 1 ns per executed instruction and the runner reads SysTick
(25 MHz, so 40 instructions per tick, calibrated on every run) around a
batch of steps and around the same batch with an empty step; the difference
over the batch is the mean cost of one ``oismc_step``. With ``repeat`` each
closed-loop step is also timed alone ``repeat`` times, which resolves the
per-step count to 40 / repeat instructions (for the maximum).
The host count beside it comes from valgrind's callgrind on the host
harness (instructions retired inside ``oismc_step``, x86-64, gcc -O2).
"""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twmr.control.designfile import REPO_ROOT, DesignFile
from twmr.errors import SimulationDiverged, ToolMissing, TwmrError
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.twin import RESULT_WORDS, TwinController, step_batch
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import SCENARIOS, THESIS_SCENARIOS
from twmr.target import verify as verify

PORT_DIR = REPO_ROOT / "firmware" / "ports" / "qemu-mps2"
IMAGE_NAME = "twmr-pil.elf"
IN_WORDS = 15
OUT_WORDS = len(RESULT_WORDS)
TARGET_INSTRUCTIONS = 800
QEMU_MACHINE = "mps2-an386"
#: Seconds of host time allowed per million records (QEMU runs ~1e8 guest instructions/s here).
_SECONDS_PER_MRECORD = 120.0


class PilError(TwmrError):
    """The PIL image could not be built or QEMU did not run it to the end."""

    exit_code = 4


def check_tools() -> None:
    """``ToolMissing`` naming the package when the cross compiler, make or QEMU is absent."""
    for tool, pkg in (
        ("arm-none-eabi-gcc", "gcc-arm-none-eabi"),
        ("make", "make"),
        ("qemu-system-arm", "qemu-system-arm"),
    ):
        if shutil.which(tool) is None:
            raise ToolMissing(f"{tool} not found: install package {pkg} (apt-get install {pkg}, or hil/arm/install.sh)")


def build_image(cfg_dir: Path) -> Path:
    """``make`` the PIL image against the constants in ``cfg_dir``; returns the ELF.

    The committed ``firmware/generated`` builds into ``firmware/ports/qemu-mps2/build``;
    any other constants folder (a design variant) into a folder of its own.
    """
    check_tools()
    gen = cfg_dir.resolve()
    if gen == (REPO_ROOT / "firmware" / "generated").resolve():
        build = PORT_DIR / "build"
    else:
        build = PORT_DIR / "build" / f"variant-{hashlib.sha256(str(gen).encode()).hexdigest()[:12]}"
    cmd = ["make", "-s", "-C", str(PORT_DIR), f"GEN_DIR={gen}", f"BUILD={build}"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise PilError(f"PIL image build failed ({' '.join(cmd)}):\n{(res.stderr or res.stdout).strip()[-3000:]}")
    return build / IMAGE_NAME


@dataclass(frozen=True)
class QemuRun:
    """What one QEMU run answered."""

    results: np.ndarray  # (n, 29) int64, unsigned words as such
    counts: np.ndarray | None  # (n,) per-record instructions (repeat mode), float
    instructions_per_step: float  # mean over the records (batch timing)
    instructions_per_tick: float
    seconds: float


def qemu_command(elf: Path, args: str) -> list[str]:
    return [
        "qemu-system-arm", "-M", QEMU_MACHINE, "-nographic", "-monitor", "none", "-serial", "none",
        "-semihosting-config", "enable=on,target=native", "-icount", "shift=0",
        "-kernel", str(elf), "-append", args,
    ]  # fmt: skip


def run_qemu(elf: Path, vectors: np.ndarray, *, repeat: int = 0) -> QemuRun:
    """Run the PIL image on ``(n, 15)`` verify vectors; ``repeat`` > 0 also times each record alone."""
    check_tools()
    v = np.asarray(vectors, dtype=np.int64).reshape(-1, IN_WORDS)
    n = v.shape[0]
    with tempfile.TemporaryDirectory(prefix="twmr-pil-") as tmp:
        d = Path(tmp)
        (d / "in.bin").write_bytes((v & 0xFFFFFFFF).astype("<u4").tobytes())
        args = f"{d / 'in.bin'} {d / 'out.bin'}"
        if repeat > 0:
            args += f" {d / 'counts.bin'} {repeat}"
        timeout = 30.0 + _SECONDS_PER_MRECORD * n * (1 + 2 * repeat) / 1e6
        t0 = time.perf_counter()
        try:
            res = subprocess.run(qemu_command(elf, args), capture_output=True, text=True, timeout=timeout, check=False)
        except subprocess.TimeoutExpired:
            raise PilError(f"QEMU did not finish {n} records in {timeout:.0f} s (hung firmware?)") from None
        seconds = time.perf_counter() - t0
        text = (res.stdout or "") + (res.stderr or "")
        if res.returncode != 0 or "TWMR-PIL " not in text:
            err = re.search(r"TWMR-PIL error: (.*)", text)
            why = err.group(1) if err else (text.strip().splitlines() or ["(no output)"])[-1]
            raise PilError(f"QEMU exited {res.returncode}: {why}")
        stats = {k: int(val) for k, val in re.findall(r"(\w+)=(\d+)", text.split("TWMR-PIL ", 1)[1].splitlines()[0])}
        if stats.get("records") != n:
            raise PilError(f"the PIL image answered {stats.get('records')} records for {n}")
        out = np.frombuffer((d / "out.bin").read_bytes(), dtype="<i4")
        if out.size != n * OUT_WORDS:
            raise PilError(f"the PIL image wrote {out.size} words for {n} records")
        r = out.reshape(n, OUT_WORDS).astype(np.int64)
        for col in verify.UNSIGNED_RESULTS:
            r[:, col] &= 0xFFFFFFFF
        ipt = stats["calib_instr"] / stats["calib_ticks"]
        counts = None
        if repeat > 0:
            raw = np.frombuffer((d / "counts.bin").read_bytes(), dtype="<u4").astype(np.float64)
            counts = raw * ipt / repeat
    per_step = (stats["ticks_step"] - stats["ticks_base"]) * ipt / n if n else 0.0
    return QemuRun(r, counts, per_step, ipt, seconds)


def host_instructions_per_step(cfg_dir: Path, vectors: np.ndarray) -> float | None:
    """x86-64 instructions retired in ``oismc_step`` per call (callgrind, -O2 host harness); None without valgrind."""
    if shutil.which("valgrind") is None or len(vectors) == 0:
        return None
    exe = verify.build_harness(cfg_dir)
    v = np.asarray(vectors, dtype=np.int64)
    with tempfile.TemporaryDirectory(prefix="twmr-callgrind-") as tmp:
        out = Path(tmp) / "callgrind.out"
        cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", "--toggle-collect=oismc_step",
               str(exe), "step"]  # fmt: skip
        data = (v & 0xFFFFFFFF).astype("<u4").tobytes()
        res = subprocess.run(cmd, input=data, capture_output=True, check=False)
        if res.returncode != 0 or not out.exists():
            return None
        m = re.search(r"^(?:summary|totals):\s+(\d+)", out.read_text(), re.MULTILINE)
    return int(m.group(1)) / v.shape[0] if m else None


def closed_loop_vectors(fx: FixedPointDesign, name: str) -> tuple[np.ndarray, np.ndarray, str | None]:
    """The scenario's closed loop with the twin in it: (vectors, the twin's results, error or None)."""
    sc = SCENARIOS[name]
    twin = TwinController(fx, record=True)
    err = None
    try:
        simulate_sampled(make_plant(fx.design.plant), sc, twin, fx.design.ts_s, name="twin")
    except SimulationDiverged as exc:
        err = str(exc)
    if not twin.trace:
        return np.empty((0, IN_WORDS), np.int64), np.empty((0, OUT_WORDS), np.int64), err
    vec = verify.trajectory_vectors(twin)
    res = np.array([[*o, fx.word_bits] for o in twin.outputs], dtype=np.int64)
    res[:, list(verify.UNSIGNED_RESULTS)] &= 0xFFFFFFFF
    return vec, res, err


#: The attitude estimator's budget on the Cortex-M4 (issue 12).
ESTIMATOR_TARGET_INSTRUCTIONS = 300


def estimator_records(df: DesignFile, scenario_name: str = "case3-matched", seed: int = 0) -> list[list[int]]:
    """IMU samples along the twin's sampled closed loop of ``scenario_name`` (the ICM-42688-P model, seeded,
    torque held over each period, the scenario's disturbances) with the sensor model's wheel speeds:
    ``(gyro x/y/z, acc x/y/z, speed_left, speed_right)`` per record, what est_pil_main.c steps."""
    from twmr.control import estimator as est
    from twmr.sim.imu import CALIBRATED_ACCEL_OFFSET_MG, ImuModel

    scen = SCENARIOS[scenario_name]
    pl = make_plant(df.plant)
    res = simulate_sampled(pl, scen, TwinController(fixed_point_design(df)), df.ts_s)
    imu = ImuModel(pl.params, df.ts_s, seed, mount_height_m=est.design(df).h_m,
                   accel_offset_mg=CALIBRATED_ACCEL_OFFSET_MG)  # fmt: skip
    recs = []
    u_held = (0.0, 0.0)
    for k in range(res.x.shape[0]):
        s = imu.sample_in_loop(res.x[k], u_held, scen.disturbances, float(res.t[k]))
        recs.append([*s, int(res.raw[k][5]), int(res.raw[k][6])])
        u_held = (float(res.u[k][0]), float(res.u[k][1]))
    return recs


def arm_build() -> tuple[list[str], list[str], list[str], list[Path]]:
    """The STM32 image's compile and link flags and libraries (firmware/ports/stm32f4/arm-flags.mk), and the
    runtime sources every PIL image links (firmware/ports/qemu-mps2/runtime.mk), as make reads them."""
    mk = ("include firmware/ports/stm32f4/arm-flags.mk\ninclude firmware/ports/qemu-mps2/runtime.mk\np:\n"
          "\t@echo $(ARM_CFLAGS)\n\t@echo $(ARM_LDFLAGS)\n\t@echo $(ARM_LIBS)\n"
          "\t@echo $(PIL_RUNTIME_SRCS)\n")  # fmt: skip
    out = subprocess.run(["make", "-s", "-f", "-", "p"], input=mk, text=True, capture_output=True, check=True,
                         cwd=REPO_ROOT).stdout.splitlines()  # fmt: skip
    return out[0].split(), out[1].split(), out[2].split(), [PORT_DIR / f for f in out[3].split()]


def estimator_pil(df: DesignFile, recs: list[list[int]]) -> dict[str, object]:
    """The ODrive profile's estimator on the emulated Cortex-M4 (firmware/ports/qemu-mps2/est_pil_main.c with
    the STM32 image's flags and this design's estimator_config.c) against the twin, bit for bit, and its
    mean instructions per step and code size."""
    from twmr.control import estimator as est
    from twmr.sim.imu import ImuSample

    check_tools()
    cfg_dir = verify.config_dir(df)
    cflags, ldflags, libs, runtime = arm_build()
    srcs = [PORT_DIR / "est_pil_main.c", REPO_ROOT / "firmware/core/estimator.c", cfg_dir / "estimator_config.c",
            *runtime]  # fmt: skip
    inc = ["-I", str(REPO_ROOT / "firmware/core"), "-I", str(cfg_dir), "-I", str(PORT_DIR)]
    cfg = est.estimator_config(df)
    st, out = est.EstState(), est.EstOutput()
    want = []
    for r in recs:
        est.step(cfg, st, ImuSample(*r[:6]), r[6], r[7], out)
        rp = st.rate_prev & 0xFFFFFFFFFFFFFFFF
        want.append([*out.words(), st.theta, st.bias, st.bias_z, st.sum_prev, rp & 0xFFFFFFFF, rp >> 32, st.primed,
                     st.saturation_count, st.saturation_flags])  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="twmr-est-pil-") as tmp:
        d = Path(tmp)
        elf = d / "est-pil.elf"
        cmd = ["arm-none-eabi-gcc", *cflags, *inc, *ldflags, "-T", str(PORT_DIR / "mps2_an386.ld"),
               *map(str, srcs), *libs, "-o", str(elf)]  # fmt: skip
        built = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if built.returncode != 0:
            raise PilError(f"building the estimator PIL image failed: {built.stderr.strip()[-400:]}")
        obj = d / "estimator.o"
        subprocess.run(["arm-none-eabi-gcc", *cflags, *inc, "-c", str(srcs[1]), "-o", str(obj)], check=True)
        nm = subprocess.run(["arm-none-eabi-nm", "-S", "--size-sort", str(obj)], capture_output=True, text=True,
                            check=True).stdout  # fmt: skip
        size = {ln.split()[3]: int(ln.split()[1], 16) for ln in nm.splitlines() if len(ln.split()) == 4}
        (d / "in.bin").write_bytes((np.array(recs, dtype=np.int64) & 0xFFFFFFFF).astype("<u4").tobytes())
        res = subprocess.run(qemu_command(elf, f"{d / 'in.bin'} {d / 'out.bin'}"), capture_output=True, text=True,
                             timeout=30.0 + _SECONDS_PER_MRECORD * len(recs) / 1e5, check=False)  # fmt: skip
        if res.returncode != 0:
            raise PilError(f"QEMU exited {res.returncode} on the estimator image: {res.stderr.strip()[-300:]}")
        got = np.frombuffer((d / "out.bin").read_bytes(), dtype="<i4").reshape(-1, 12).astype(np.int64)
    wantarr = np.array(want, dtype=np.int64)
    wantarr = np.where(wantarr >= 1 << 31, wantarr - (1 << 32), wantarr)
    mismatches = int(np.count_nonzero(np.any(got != wantarr, axis=1))) if got.shape == wantarr.shape else len(recs)
    kv = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", res.stdout + res.stderr)}
    per_tick = kv["calib_instr"] / kv["calib_ticks"]
    instr = (kv["ticks_step"] - kv["ticks_base"]) * per_tick / kv["records"]
    return {"records": len(recs), "mismatches": mismatches, "instructions_per_step": round(instr, 1),
            "target": ESTIMATOR_TARGET_INSTRUCTIONS, "met": bool(instr < ESTIMATOR_TARGET_INSTRUCTIONS),
            "code_bytes": size.get("est_step", 0)}  # fmt: skip


def pil(
    df: DesignFile,
    *,
    vectors: int = 100_000,
    seed: int = 1,
    scenarios: tuple[str, ...] = THESIS_SCENARIOS,
    repeat: int = 8,
    host_count: bool = True,
) -> dict[str, object]:
    """Run the PIL comparison and the instruction counts; returns the JSON report.

    Parameters
    ----------
    df : the design (committed constants when they match it, else regenerated under build/).
    vectors : random vectors besides the edge table.
    seed : seed of the random vectors.
    scenarios : closed-loop scenarios whose every step is compared and timed.
    repeat : times each closed-loop step is repeated for its own count (0: batch means only).
    host_count : also measure the host (x86-64) count with callgrind when valgrind is installed.
    """
    t0 = time.perf_counter()
    variants: dict[str, tuple[FixedPointDesign, Path, Path]] = {}

    def variant(nominal: str) -> tuple[FixedPointDesign, Path, Path]:
        if nominal not in variants:
            d = df if df.nominal == nominal else df.with_(nominal=nominal)
            cfg_dir = verify.config_dir(d)
            variants[nominal] = (fixed_point_design(d), cfg_dir, build_image(cfg_dir))
        return variants[nominal]

    fx, cfg_dir, elf = variant(df.nominal)
    cfg = fx.config
    rng = np.random.default_rng(seed)
    vec = np.concatenate([verify.edge_vectors(cfg), verify.random_vectors(rng, vectors, cfg.word_bits)])
    run = run_qemu(elf, vec)
    bad, examples = verify.compare("random+edges", run.results, step_batch(cfg, vec))
    mismatches = bad
    rows: list[dict[str, object]] = [
        {"source": "random+edges", "records": int(vec.shape[0]), "mismatches": bad,
         "instructions_per_step": round(run.instructions_per_step, 2), "qemu_seconds": round(run.seconds, 3)}
    ]  # fmt: skip
    loop_counts: list[np.ndarray] = []
    loop_total = 0.0
    loop_steps = 0
    host_vectors = []
    for name in scenarios:
        vfx, _vdir, velf = variant(SCENARIOS[name].nominal)
        tv, tw, err = closed_loop_vectors(vfx, name)
        row: dict[str, object] = {"source": name, "records": int(tv.shape[0])}
        if err:
            row["error"] = err
        if tv.shape[0]:
            r = run_qemu(velf, tv, repeat=repeat)
            b, ex = verify.compare(name, r.results, tw)
            b2, ex2 = verify.compare(f"{name} (batch twin)", r.results, step_batch(vfx.config, tv))
            mismatches += b + b2
            examples += ex + ex2
            row.update(mismatches=b + b2, instructions_per_step=round(r.instructions_per_step, 2),
                       qemu_seconds=round(r.seconds, 3))  # fmt: skip
            if r.counts is not None:
                row["instructions_max"] = round(float(r.counts.max()), 1)
                if SCENARIOS[name].nominal == df.nominal:
                    loop_counts.append(r.counts)
            if SCENARIOS[name].nominal == df.nominal:
                loop_total += r.instructions_per_step * tv.shape[0]
                loop_steps += tv.shape[0]
                host_vectors.append(tv)
        rows.append(row)
    estimator = None
    if df.bus.profile == "odrive":  # the profile's estimator runs before the controller every step
        estimator = estimator_pil(df, estimator_records(df))
        mismatches += int(estimator["mismatches"])  # type: ignore[call-overload]
    counts = np.concatenate(loop_counts) if loop_counts else None
    mean_loop = loop_total / loop_steps if loop_steps else run.instructions_per_step
    headline_max = float(counts.max()) if counts is not None else None
    host = None
    host_why = "skipped" if not host_count else ("valgrind not installed" if shutil.which("valgrind") is None else "")
    if host_count:
        hv = np.concatenate(host_vectors) if host_vectors else vec
        host = host_instructions_per_step(cfg_dir, hv)
    return {
        "design": df.source,
        "sha256": df.sha256(),
        "word_bits": cfg.word_bits,
        "target": f"qemu-system-arm -M {QEMU_MACHINE} (Cortex-M4), -icount shift=0",
        "image": str(elf),
        "vectors": int(vec.shape[0]),
        "steps": int(sum(int(r["records"]) for r in rows[1:])),  # type: ignore[call-overload]
        "mismatches": mismatches,
        "mismatch_examples": [m.__dict__ for m in examples[:20]],
        "sources": rows,
        "instructions": {
            "per_step_mean": round(mean_loop, 2),
            "per_step_mean_what": "closed-loop steps of the default design" if loop_steps else "random+edges",
            "per_step_max": None if headline_max is None else round(headline_max, 1),
            "per_step_resolution": round(run.instructions_per_tick / repeat, 2) if repeat else None,
            "random_vectors_mean": round(run.instructions_per_step, 2),
            "instructions_per_tick": run.instructions_per_tick,
            "target": TARGET_INSTRUCTIONS,
            "met": bool((headline_max if headline_max is not None else mean_loop) < TARGET_INSTRUCTIONS),
            "host_x86_64_callgrind": None if host is None else round(host, 1),
            "host_note": host_why or ("callgrind failed" if host is None else "valgrind --tool=callgrind, gcc -O2"),
        },
        **({"estimator": estimator} if estimator is not None else {}),
        "seconds": round(time.perf_counter() - t0, 2),
    }
