"""``twmr verify``: the generated C against the Python twin, bit for bit, plus fixed- vs float-point accuracy."""

from __future__ import annotations

import argparse
import json
import sys

from twmr.commands._common import (
    DEFAULT_SEED,
    MAX_VECTORS,
    add_scenario_option,
    count_type,
    seed_type,
    selected_scenarios,
)
from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.target.verify import verify

_DESCRIPTION = """\
Compile the fixed-point OISMC core with the design's generated constants
(gcc, -std=c11 -Wall -Wextra -Wconversion -Werror -pedantic) into a host
harness and compare it word for word with the Python twin (twmr.mirror.twin):

  * N random (input, state) vectors: half uniform over every C type's full
    range, half log-uniform magnitudes, plus an edge table (0, +-1,
    extremes, INT_MIN-adjacent, s = 0, the relay's normalisation and delta
    boundaries, counter wrap);
  * every closed-loop step of the thesis scenarios, run with the twin in the
    loop on the sampled simulator (the case 4 scenario with the
    pole-placement variant of the design).

Every output word and every state word must agree (0 mismatches). The
accuracy block compares the fixed-point controller with the float discrete
controller on each scenario: max torque error along the same trajectory (LSB
and N*m) and the closed-loop IAE difference (target: within 2 %).
"""

_EPILOG = """\
examples:
  twmr verify                          # 10^6 vectors + all thesis scenarios
  twmr verify --vectors 20000 --no-scenarios --sanitize   # quick, under UBSan/ASan
  twmr verify --design design/word16.toml --json
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify",
        help="bit-exact check of the generated C against the Python twin, and fixed- vs float accuracy",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--design", metavar="FILE.toml", help="design file (default: design/default.toml)")
    p.add_argument("--vectors", type=count_type(MAX_VECTORS), default=1_000_000, metavar="N",
                   help=f"random vectors (default 1000000, at most {MAX_VECTORS})")  # fmt: skip
    p.add_argument("--seed", type=seed_type, default=DEFAULT_SEED, metavar="S",
                   help=f"seed of the random vectors (default {DEFAULT_SEED})")  # fmt: skip
    p.add_argument(
        "--scalar-vectors",
        type=count_type(MAX_VECTORS),
        default=20_000,
        metavar="N",
        help="random vectors also run through the line-for-line scalar twin (default 20000; all go through the "
        "vectorised twin)",
    )
    add_scenario_option(p, "only these scenarios", dest="scenario")
    p.add_argument("--no-scenarios", action="store_true", help="skip the closed-loop scenarios and the accuracy study")
    p.add_argument("--sanitize", action="store_true", help="build the harness with -fsanitize=undefined,address")
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.vectors < 0 or args.scalar_vectors < 0:
        raise UsageError("--vectors and --scalar-vectors must be >= 0")
    names = selected_scenarios(args.scenario, args.no_scenarios)
    df = load_design(args.design)
    rep = verify(
        df,
        vectors=args.vectors,
        seed=args.seed,
        scalar_vectors=args.scalar_vectors,
        scenarios=names,
        sanitize=args.sanitize,
    )
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        acc = rep["accuracy"]
        print(
            f"{rep['design']} ({rep['word_bits']}-bit, sha256 {str(rep['sha256'])[:16]}): "
            f"{rep['vectors']} vectors + {rep['steps']} closed-loop steps, {rep['mismatches']} mismatches "
            f"({rep['seconds']['total']:.1f} s)"  # type: ignore[index]
        )
        for row in acc["scenarios"]:  # type: ignore[index]
            if "iae_total_rel_diff" in row:
                print(
                    f"  {row['scenario']:<22} max |torque error| {row['max_torque_error_lsb']:6.2f} LSB "
                    f"({row['max_torque_error_nm']:.4f} N*m), IAE diff {100 * row['iae_total_rel_diff']:.3f} % "
                    f"(worst state {100 * row['iae_state_rel_diff_max']:.3f} %), mismatches {row.get('mismatches', 0)}"
                )
            else:
                print(f"  {row['scenario']:<22} {row.get('error') or row.get('float_error')}")
        core = rep.get("odrive_core")
        if isinstance(core, dict):  # the design's bus profile is odrive
            print(f"  odrive core (in-process C vs FirmwareModel): {core['frames']} frames over {core['steps']} "
                  f"periods, {core['controller_steps']} controller steps, {core['mismatches']} mismatches; "
                  f"float32 rejected {core['f32_rejects']}")  # fmt: skip
        for m in rep["mismatch_examples"]:  # type: ignore[attr-defined]
            print(f"  mismatch {m['source']} #{m['index']} {m['word']}: C {m['c']} twin {m['twin']}", file=sys.stderr)
    worst = rep["accuracy"]["max_iae_total_rel_diff"]  # type: ignore[index]
    if worst is not None and worst > 0.02:
        print(
            f"twmr: warning: closed-loop IAE differs from the float controller by {100 * worst:.2f} % (> 2 %)",
            file=sys.stderr,
        )
    return 1 if rep["mismatches"] else 0
