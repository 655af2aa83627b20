"""Controller benchmark: instructions per oismc_step (callgrind), code and state size, Python loop cost per step.

Run from the repo root::

    .venv/bin/python bench/bench_controller.py [--design FILE.toml] [--json] [--markdown]

* instructions: ``valgrind --tool=callgrind --toggle-collect=oismc_step`` on
  the verify harness (gcc -O2, x86-64 host) replaying a closed-loop
  trajectory (case3-matched, the twin in the loop) and the edge/random
  vectors; inclusive instructions of oismc_step divided by the calls.
* size: ``size`` of the controller objects (core + generated constants) for
  the host and, when ``arm-none-eabi-gcc`` is installed, for a Cortex-M4
  (-mcpu=cortex-m4 -mthumb -O2); ``sizeof`` of the structs.
* Python: wall time per sample of the sampled-data loop (plant RK4 + sensor
  model + twin), and of each part alone, best of 3.
Targets (issue 3, Cortex-M4): < 800 instructions per step, < 4 KiB code,
< 256 B controller state.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.twin import OismcOutput, OismcState, TwinController, step
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import SampledLoop, simulate_sampled
from twmr.sim.scenarios import SCENARIOS
from twmr.target.verify import (
    CFLAGS,
    CORE_DIR,
    build_harness,
    config_dir,
    edge_vectors,
    random_vectors,
    trajectory_vectors,
)

SCENARIO = "case3-matched"
#: Scenarios timed in Python: a typical one and the slowest (parameters re-evaluated every RK4 substep).
PY_SCENARIOS = ("case3-matched", "case3-params")
#: The STM32 image's flags (firmware/ports/stm32f4/arm-flags.mk: -Os).
M4_FLAGS = (
    "-mcpu=cortex-m4",
    "-mthumb",
    "-mfloat-abi=soft",
    "-Os",
    "-std=c11",
    "-ffunction-sections",
    "-fdata-sections",
)


def callgrind_per_call(exe: Path, vectors: np.ndarray) -> float:
    """Inclusive instructions of oismc_step per call, replaying ``vectors`` through the harness."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        raise SystemExit("valgrind is not installed")
    data = (np.asarray(vectors, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32).tobytes()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        subprocess.run(
            [
                valgrind,
                "--tool=callgrind",
                "--toggle-collect=oismc_step",
                f"--callgrind-out-file={out}",
                str(exe),
                "step",
            ],
            input=data,
            capture_output=True,
            check=True,
        )
        text = out.read_text()
    m = re.search(r"^(?:summary|totals):\s+(\d+)", text, re.MULTILINE)
    if m is None:
        raise SystemExit("no totals in the callgrind output")
    return int(m.group(1)) / vectors.shape[0]


def object_sizes(cc: str, flags: tuple[str, ...], cfg_dir: Path, size_tool: str) -> dict[str, dict[str, int]]:
    """text/data/bss of oismc.o and oismc_config.o built with ``cc flags``."""
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for src in (CORE_DIR / "oismc.c", cfg_dir / "oismc_config.c"):
            obj = Path(tmp) / (src.stem + ".o")
            subprocess.run([cc, *flags, f"-I{CORE_DIR}", f"-I{cfg_dir}", "-c", str(src), "-o", str(obj)], check=True)
            line = subprocess.run(
                [size_tool, str(obj)], capture_output=True, text=True, check=True
            ).stdout.splitlines()[1]
            text, data, bss = (int(v) for v in line.split()[:3])
            res[src.name] = {"text": text, "data": data, "bss": bss}
    return res


def struct_sizes(cc: str, flags: tuple[str, ...], cfg_dir: Path, nm_tool: str) -> dict[str, int]:
    """sizeof the controller structs for the given compiler (read back from probe symbols with nm -S)."""
    probe = "\n".join(
        [
            '#include "oismc.h"',
            "char probe_state[sizeof(oismc_state)];",
            "char probe_config[sizeof(oismc_config)];",
            "char probe_output[sizeof(oismc_output)];",
            "char probe_input[sizeof(oismc_input)];",
            "",
        ]
    )
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text(probe)
        obj = Path(tmp) / "probe.o"
        subprocess.run(
            [cc, *flags, "-fno-common", f"-I{CORE_DIR}", f"-I{cfg_dir}", "-c", str(src), "-o", str(obj)], check=True
        )
        out = subprocess.run([nm_tool, "-S", str(obj)], capture_output=True, text=True, check=True).stdout
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3].startswith("probe_"):
            sizes["sizeof(oismc_" + parts[3][len("probe_") :] + ")"] = int(parts[1], 16)
    return sizes


def python_costs(fx: FixedPointDesign, scenario: str) -> dict[str, float]:
    """Microseconds per sample: loop (plant + sensors + twin), plant alone, sensors alone, twin alone (best of 3)."""
    p = make_plant(fx.design.plant)
    sc = SCENARIOS[scenario]
    ts = fx.design.ts_s
    best: dict[str, float] = {}
    for _ in range(3):
        tw = TwinController(fx, record=True)
        t0 = time.perf_counter()
        res = simulate_sampled(p, sc, tw, ts)
        dt = time.perf_counter() - t0
        n = len(res.t)
        best["loop_us"] = min(best.get("loop_us", 1e9), dt / n * 1e6)
        raws = [raw for _, raw in tw.trace]
        cfg = tw.cfg
        st, out = OismcState(), OismcOutput()
        t0 = time.perf_counter()
        for raw in raws:
            step(cfg, st, raw, out)
        best["twin_us"] = min(best.get("twin_us", 1e9), (time.perf_counter() - t0) / n * 1e6)
        loop = SampledLoop(p, sc, ts)
        t0 = time.perf_counter()
        for k in range(n - 1):
            loop.sample()
            loop.apply(float(res.u[k, 0]), float(res.u[k, 1]))
        best["plant_and_sensors_us"] = min(
            best.get("plant_and_sensors_us", 1e9), (time.perf_counter() - t0) / (n - 1) * 1e6
        )
        t0 = time.perf_counter()
        for x in res.x:
            loop.sensors.measure(x, 0.0, 0.0)
        best["sensors_us"] = min(best.get("sensors_us", 1e9), (time.perf_counter() - t0) / n * 1e6)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--design", help="design file (default design/default.toml)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--markdown", action="store_true", help="print the docs/benchmarks.md table")
    args = ap.parse_args(argv)
    df = load_design(args.design)
    fx = fixed_point_design(df)
    cdir = config_dir(df)
    exe = build_harness(cdir)
    twin = TwinController(fx, record=True)
    simulate_sampled(make_plant(df.plant), SCENARIOS[SCENARIO], twin, df.ts_s)
    traj = trajectory_vectors(twin)
    rng = np.random.default_rng(1)
    mixed = np.concatenate([edge_vectors(fx.config), random_vectors(rng, 2000, fx.word_bits)])
    report: dict[str, object] = {
        "design": df.source,
        "word_bits": fx.word_bits,
        "host_cc": subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=True).stdout.splitlines()[
            0
        ],
        "host_flags": " ".join(CFLAGS),
        "instructions_per_step_trajectory": callgrind_per_call(exe, traj),
        "instructions_per_step_edges_random": callgrind_per_call(exe, mixed),
    }
    host_sizes = object_sizes("gcc", CFLAGS, cdir, "size")
    host_structs = struct_sizes("gcc", CFLAGS, cdir, "nm")
    report["host_sizes"], report["host_structs"] = host_sizes, host_structs
    m4_sizes: dict[str, dict[str, int]] = {}
    m4_structs: dict[str, int] = {}
    arm = shutil.which("arm-none-eabi-gcc")
    if arm:
        m4_sizes = object_sizes(arm, M4_FLAGS, cdir, "arm-none-eabi-size")
        m4_structs = struct_sizes(arm, M4_FLAGS, cdir, "arm-none-eabi-nm")
        report["m4_flags"] = " ".join(M4_FLAGS)
        report["m4_sizes"], report["m4_structs"] = m4_sizes, m4_structs
    py = {name: python_costs(fx, name) for name in PY_SCENARIOS}
    report["python_us_per_step"] = py
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rows = [
        (
            "instructions / oismc_step, host x86-64 -O2, case3-matched trajectory",
            f"{report['instructions_per_step_trajectory']:.1f}",
        ),
        (
            "instructions / oismc_step, host, edge + random vectors",
            f"{report['instructions_per_step_edges_random']:.1f}",
        ),
    ]
    for tag, sizes, structs in (
        ("host", host_sizes, host_structs),
        ("m4", m4_sizes, m4_structs),
    ):
        for name, s in sizes.items():
            rows.append((f"{tag} {name} text / data / bss (bytes)", f"{s['text']} / {s['data']} / {s['bss']}"))
        for name, nbytes in structs.items():
            rows.append((f"{tag} {name} (bytes)", str(nbytes)))
    for scen, costs in py.items():
        for name, us in costs.items():
            rows.append((f"Python {name.replace('_us', '')} per sample (us, {scen})", f"{us:.1f}"))
    if args.markdown:
        print("| quantity | value |\n|---|---|")
        for k, text in rows:
            print(f"| {k} | {text} |")
    else:
        width = max(len(k) for k, _ in rows)
        for k, text in rows:
            print(f"{k:<{width}}  {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
