"""The estimator and the float32 <-> Q conversion on the emulated Cortex-M4: bit for bit, instructions, size.

Run from the repository root (needs gcc-arm-none-eabi and qemu-system-arm: hil/arm/install.sh)::

    .venv/bin/python bench/bench_estimator_pil.py [--seed N]

Builds ``firmware/ports/qemu-mps2/est_pil_main.c`` + ``firmware/core/estimator.c`` + the generated
``estimator_config.c`` with the STM32 image's flags (``firmware/ports/stm32f4/arm-flags.mk``), steps it
under QEMU mps2-an386 (``-icount shift=0``: deterministic instruction counts) over the estimator's inputs
of a closed-loop case3-matched run (IMU model + estimator twin + twin controller, 2 s held still first),
compares every output and state word with the twin, and prints the mean instructions per ``est_step``
(baseline: the same loop around an empty function, measured in the same run) and ``est_step``'s code size.
Then ``f32q_pil_main.c`` runs ``firmware/core/f32q.h`` on 20000 float32 bit patterns of every class and
5000 encodes through the ODrive profile's scales, against ``twmr.fixedpoint.f32q``.
Instruction counts do not depend on the machine's load; the load average is printed anyway.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from twmr.control.designfile import REPO_ROOT, DesignFile, load_design
from twmr.fixedpoint import f32q as f32q
from twmr.report import imuloop as imuloop
from twmr.target import pil as pil

PORT = REPO_ROOT / "firmware" / "ports" / "qemu-mps2"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        if shutil.which(tool) is None:
            print(f"bench_estimator_pil: {tool} not found (hil/arm/install.sh)", file=sys.stderr)
            return 1
    df = load_design("design/odrive.toml")
    trace: list = []
    imuloop.run_with_imu(df, "case3-matched", args.seed, trace=trace)
    r = pil.estimator_pil(df, [[*imu, sl, sr] for imu, sl, sr, _words in trace])
    opt = " ".join(f for f in pil.arm_build()[0] if f.startswith("-O"))
    print(f"load average {os.getloadavg()[0]:.2f} (instruction counts are load-independent)")
    print(f"records {r['records']}, C (Cortex-M4, {opt}) vs twin: {r['mismatches']} mismatches")
    print(f"est_step: {r['instructions_per_step']:.1f} instructions per step (mean, calibrated per run)")
    print(f"est_step code size: {r['code_bytes']} bytes")
    f32q_mismatches = f32q_pil(df)
    return 0 if r["mismatches"] == 0 and f32q_mismatches == 0 else 1


def f32q_pil(df: DesignFile) -> int:
    """Run the f32q conversions on the target against ``twmr.fixedpoint.f32q``; returns the number of mismatches."""
    rng = np.random.default_rng(1)
    sc = f32q.bus_scales(df.bus)
    sign = rng.integers(0, 2, 20000, dtype=np.uint64) << 31
    exp = np.where(rng.random(20000) < 0.5, rng.integers(0, 256, 20000, dtype=np.uint64),
                   rng.choice(np.array([0, 1, 120, 127, 140, 150, 158, 255], dtype=np.uint64), 20000))  # fmt: skip
    mant = np.where(rng.random(20000) < 0.2, 0, rng.integers(0, 1 << 23, 20000, dtype=np.uint64)).astype(np.uint64)
    bits = [int(b) for b in (sign | (exp << 23) | mant)]
    recs, want = [], []
    for i, b in enumerate(bits):
        scale, limit = (sc.pos, sc.pos_limit) if i % 2 else (sc.vel, sc.vel_limit)
        recs.append([0, b, scale.k_mul, scale.k_shift, limit])
        status, v = f32q.decode(b, scale, limit)
        want.append([int(status), v & 0xFFFFFFFF])
    for v in rng.integers(-32767, 32768, 5000):
        recs.append([1, int(v) & 0xFFFFFFFF, sc.torque.k_mul, sc.torque.k_shift, 0])
        want.append([f32q.encode(int(v), sc.torque), 0])
    rejects = [sum(1 for w, r in zip(want, recs, strict=True) if r[0] == 0 and w[0] == k) for k in (1, 2, 3, 4)]
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        elf = t / "f32q-pil.elf"
        cflags, ldflags, libs, runtime = pil.arm_build()
        srcs = (PORT / "f32q_pil_main.c", *runtime)
        inc = ["-I", str(REPO_ROOT / "firmware/core"), "-I", str(PORT)]
        subprocess.run(["arm-none-eabi-gcc", *cflags, *inc, *ldflags, "-T", str(PORT / "mps2_an386.ld"),
                        *map(str, srcs), *libs, "-o", str(elf)], check=True)  # fmt: skip
        (t / "in.bin").write_bytes(np.array(recs, dtype=np.uint64).astype(np.uint32).tobytes())
        res = subprocess.run(pil.qemu_command(elf, f"{t / 'in.bin'} {t / 'out.bin'}"), capture_output=True,
                             text=True, timeout=600, check=False)  # fmt: skip
        if res.returncode != 0:
            print(res.stdout, res.stderr, file=sys.stderr)
            return 1
        out = np.frombuffer((t / "out.bin").read_bytes(), dtype=np.uint32)
    got, counts = out[:-4].reshape(-1, 2), out[-4:]
    bad = int(np.count_nonzero(np.any(got != np.array(want, dtype=np.uint64).astype(np.uint32), axis=1)))
    bad += int(list(counts) != rejects)
    kv = dict(re.findall(r"(\w+)=(\d+)", res.stdout + res.stderr))
    per_tick = int(kv["calib_instr"]) / int(kv["calib_ticks"])
    per = (int(kv["ticks_step"]) - int(kv["ticks_base"])) * per_tick / int(kv["records"])
    print(f"f32q: {len(recs)} conversions ({len(bits)} decodes, rejects nan/inf/denormal/range {rejects}), "
          f"C (Cortex-M4) vs twmr.fixedpoint.f32q: {bad} mismatches; ~{per:.0f} instructions per conversion "
          f"(mean, both kinds, "
          "including the harness' dispatch)")  # fmt: skip
    return bad


if __name__ == "__main__":
    sys.exit(main())
