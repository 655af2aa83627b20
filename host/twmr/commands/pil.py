"""``twmr pil``: the controller on an emulated Cortex-M4 (QEMU) against the twin, with instruction counts."""

from __future__ import annotations

import argparse
import json

from twmr.commands._common import (
    DEFAULT_SEED,
    MAX_VECTORS,
    add_scenario_option,
    count_type,
    positive_number_type,
    seed_type,
    selected_scenarios,
)
from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.target.pil import TARGET_INSTRUCTIONS, pil

#: The most single-step repetitions per closed-loop step (each one is a QEMU batch over ~26 000 steps).
MAX_REPEAT = 100

_DESCRIPTION = """\
Processor-in-the-loop. Build the controller core (firmware/core/oismc.c) and
the design's generated constants for Cortex-M4 with arm-none-eabi-gcc and the
STM32 image's flags, run it under QEMU (-M mps2-an386, -icount shift=0), and
compare every output and state word with the Python twin:

  * the verify edge table and N random (input, state) vectors;
  * every step of the thesis scenarios' closed loops with the twin in the
    loop (the sensor streams a robot would see).

0 mismatches are required. Instructions per control step are counted
deterministically (-icount shift=0: one nanosecond of virtual time per
instruction, read from SysTick), as the mean over each batch and per step
for the maximum, and printed beside the host (x86-64) count from callgrind
when valgrind is installed. Target: under 800 Cortex-M4 instructions per step.
"""

_EPILOG = """\
examples:
  twmr pil                          # 100000 vectors + all thesis scenarios
  twmr pil --vectors 10000 --scenario case1-rates --json
  twmr pil --max-instructions 800   # also fail (exit 1) above the target
needs: gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm (hil/arm/install.sh)
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pil",
        help="processor-in-the-loop: the controller on an emulated Cortex-M4 against the twin, instructions per step",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--design", metavar="FILE.toml", help="design file (default: design/default.toml)")
    p.add_argument("--vectors", type=count_type(MAX_VECTORS), default=100_000, metavar="N",
                   help=f"random vectors (default 100000, at most {MAX_VECTORS})")  # fmt: skip
    p.add_argument("--seed", type=seed_type, default=DEFAULT_SEED, metavar="S",
                   help=f"seed of the random vectors (default {DEFAULT_SEED})")  # fmt: skip
    add_scenario_option(p, "only these scenarios", dest="scenario")
    p.add_argument("--no-scenarios", action="store_true", help="skip the closed-loop scenarios")
    p.add_argument(
        "--repeat",
        type=count_type(MAX_REPEAT),
        default=8,
        metavar="R",
        help="time each closed-loop step alone R times for the per-step maximum (resolution 40/R instructions; "
        f"0: batch means only; default 8, at most {MAX_REPEAT})",
    )
    p.add_argument("--no-host-count", action="store_true", help="skip the callgrind count on the host")
    p.add_argument(
        "--max-instructions",
        type=positive_number_type,
        default=None,
        metavar="N",
        help=f"fail when the per-step maximum (or mean) is N or more (the target is {TARGET_INSTRUCTIONS})",
    )
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.vectors < 0 or args.repeat < 0:
        raise UsageError("--vectors and --repeat must be >= 0")
    names = selected_scenarios(args.scenario, args.no_scenarios)
    df = load_design(args.design)
    report = pil(
        df, vectors=args.vectors, seed=args.seed, scenarios=names, repeat=args.repeat, host_count=not args.no_host_count
    )
    ins = report["instructions"]
    assert isinstance(ins, dict)
    worst = ins["per_step_max"] if ins["per_step_max"] is not None else ins["per_step_mean"]
    over = args.max_instructions is not None and float(worst) >= args.max_instructions
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print(report)
    if report["mismatches"]:
        return 1
    return 1 if over else 0


def _print(report: dict[str, object]) -> None:
    ins = report["instructions"]
    assert isinstance(ins, dict)
    print(f"PIL on {report['target']}: {report['image']}")
    print(f"design {report['design']} ({report['word_bits']}-bit words)")
    print(f"{'source':<34} {'records':>8} {'mismatch':>8} {'instr/step':>10} {'max':>7}")
    for row in report["sources"]:  # type: ignore[attr-defined]
        mx = row.get("instructions_max")
        extra = f"  ({row['error']})" if "error" in row else ""
        print(
            f"{row['source']:<34} {row['records']:>8} {row.get('mismatches', '-'):>8} "
            f"{row.get('instructions_per_step', '-'):>10} {mx if mx is not None else '-':>7}{extra}"
        )
    print(
        f"mismatches: {report['mismatches']} over {report['vectors']} vectors and {report['steps']} closed-loop steps"
    )
    res = ins["per_step_resolution"]
    mx = ins["per_step_max"]
    host = ins["host_x86_64_callgrind"]
    print(
        f"Cortex-M4 instructions per control step: mean {ins['per_step_mean']:.1f} ({ins['per_step_mean_what']})"
        + (f", max {mx:.1f} (+-{res})" if mx is not None else "")
        + f"; target < {ins['target']}: {'met' if ins['met'] else 'NOT MET'}"
    )
    est = report.get("estimator")
    if isinstance(est, dict):  # the odrive bus profile: the estimator runs before the controller every step
        print(f"estimator (odrive profile), case3-matched IMU samples: {est['records']} records, "
              f"{est['mismatches']} mismatches, {est['instructions_per_step']} instructions per step, "
              f"{est['code_bytes']} bytes; target < {est['target']}: {'met' if est['met'] else 'NOT MET'}")  # fmt: skip
    host_text = f"{host:.1f} per step" if host is not None else f"n/a ({ins['host_note']})"
    print(f"host (x86-64, gcc -O2, callgrind): {host_text}")
    for ex in report["mismatch_examples"][:5]:  # type: ignore[index]
        print(f"  mismatch {ex['source']} #{ex['index']} {ex['word']}: target {ex['c']} twin {ex['twin']}")
