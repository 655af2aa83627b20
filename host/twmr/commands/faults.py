"""``twmr faults``: the fault campaign over vcan (fault kind x rate x scenario x Ts), and the limits of balance."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from twmr.commands._common import (
    DEFAULT_SEED,
    add_scenario_option,
    check_output_file,
    duration_type,
    print_written,
    seed_type,
)
from twmr.errors import UsageError
from twmr.hil import campaign as faults
from twmr.hil import guest as guest
from twmr.wire.faults import FaultSpec


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "faults",
        help="run the fault campaign: injected CAN faults against the firmware over vcan",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "The fault campaign (docs/faults.md). Every cell is a lockstep HIL run of the sanitizer\n"
            "build of the firmware over vcan with one fault spec injected between the host and the\n"
            "bus (twmr.wire.faults); the firmware model predicts every frame the firmware must send.\n"
            "Per cell: frames injected, frames built to be rejected and how many were, the firmware's\n"
            "rejection count, false accepts (must be 0), FAULT and the time to it, whether the robot\n"
            "kept its balance, max tilt, frames that differ from the model.\n\n"
            "--limits adds, per Ts, the largest drop rate and constant delay at which the robot still\n"
            "balances (a ladder, several seeds for drops). Another Ts builds its own firmware first.\n\n"
            "Runs inside the vcan guest kernel automatically where this kernel has no CAN (like twmr hil).\n"
            "Exit status 1 when a requirement fails: a false accept, a frame differing from the model,\n"
            "torque beyond its limit, a crash or sanitizer report, a restart the host missed."
        ),
        epilog=(
            "examples:\n"
            "  twmr faults --quick                       # the reduced matrix CI runs (~2 min in the guest)\n"
            "  twmr faults --json --markdown out/faults.md\n"
            "  twmr faults --scenario case1-rates --specs 'drop=0.02' 'burst=20ms@1s'\n"
            "  twmr faults --limits --ts-ms 5,10 --no-matrix\n"
        ),
    )
    p.add_argument("--quick", action="store_true", help="the reduced matrix (one scenario, each kind once, 1.5 s)")
    add_scenario_option(p, "scenarios (default: quick 1, full 2)")
    p.add_argument("--specs", nargs="+", metavar="SPEC", help="run these fault specs instead of the matrix")
    p.add_argument("--ts-ms", "--ts", dest="ts", default="5", metavar="MS,...",
                   help="sample times in ms (default 5, the design's)")  # fmt: skip
    p.add_argument("--duration", type=duration_type, metavar="S",
                   help="simulated seconds per run (default: quick 1.5, full 3)")  # fmt: skip
    p.add_argument("--seed", type=seed_type, default=DEFAULT_SEED,
                   help=f"seed of the fault RNGs (default {DEFAULT_SEED})")  # fmt: skip
    p.add_argument("--limits", action="store_true", help="also search the largest drop rate and delay per Ts")
    p.add_argument("--no-matrix", action="store_true", help="with --limits: only the limit search")
    p.add_argument("--channel", default="vcan0", help="vcan channel (default vcan0)")
    p.add_argument("--vm", choices=("auto", "always", "never"), default="auto",
                   help="run inside the vcan guest kernel: auto = when this kernel has no CAN")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object instead of the tables")
    p.add_argument("--markdown", type=Path, metavar="FILE", help="write the tables as Markdown")
    p.add_argument("--logs", type=Path, metavar="DIR", help=argparse.SUPPRESS)  # guest-side frame logs
    p.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _matrix(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    if args.specs:
        for s in args.specs:
            FaultSpec.parse(s)
        return [(s.split("=")[0].split("[")[0].split("@")[0], "-", s) for s in args.specs]
    if args.no_matrix:
        return []
    return list(faults.QUICK_MATRIX if args.quick else faults.FULL_MATRIX)


def _report_text(report: dict) -> str:
    lines = []
    if report["cells"]:
        lines.append(f"fault campaign ({len(report['cells'])} runs, {report['duration_s']:g} s each, "
                     f"seed {report['seed']}, sanitizer firmware):")  # fmt: skip
        lines.append(report["markdown"])
    if report.get("limits_markdown"):
        lines += ["", "limits of balance:", report["limits_markdown"]]
    problems = report["problems"]
    lines += ["", "requirements: " + ("all hold (0 false accepts, 0 crashes, 0 torque excursions, "
                                       "every firmware frame as predicted)" if not problems else "FAILED")]  # fmt: skip
    lines += [f"  {p}" for p in problems]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    ts_list = faults.parse_ts_list(args.ts)
    scenarios = faults.check_scenarios(args.scenarios or (faults.QUICK_SCENARIOS if args.quick else
                                                          faults.FULL_SCENARIOS))  # fmt: skip
    duration = args.duration if args.duration is not None else (1.5 if args.quick else 3.0)
    if not duration > 0:
        raise UsageError(f"--duration must be positive, got {duration}")
    if args.no_matrix and not args.limits:
        raise UsageError("--no-matrix without --limits leaves nothing to run")
    matrix = _matrix(args)
    if args.markdown is not None:
        check_output_file("--markdown", args.markdown, (".md", ".markdown"))
    controller: faults.DelayLimits = {}
    if args.limits and args.result_file is None:
        # The controller's own delay tolerance: simulation only, on this side (quick here, slow in the guest).
        controller = {ts: faults.controller_delay_limit(ts, scenarios[0]) for ts in ts_list}
    if guest.needs_vm(args.vm, "socketcan", args.channel):
        ts_text = ", ".join(f"{t:g}" for t in ts_list)
        print(f"twmr: faults: building (or reusing) the sanitizer firmware for Ts = {ts_text} ms", file=sys.stderr)
        faults.prepare(ts_list, scenarios)  # build on the host: a compiler in the emulated guest is slow
        argv = sys.argv[2:] if sys.argv[1:2] == ["faults"] else _rebuild_argv(args)
        report = guest.run_command_in_guest("faults", guest.strip_options(argv, ("--vm", "--result-file",
                                            "--markdown")), {"--markdown": args.markdown})  # fmt: skip
    else:
        report = _run_here(args, matrix, scenarios, ts_list, duration)
        if args.markdown is not None:
            args.markdown.write_text(report["markdown"] + "\n\n" + report.get("limits_markdown", "") + "\n")
        if args.result_file is not None:
            args.result_file.write_text(json.dumps(report))
    if args.limits and "limits" in report and not args.result_file:
        limits = [faults.Limit(**{k: v for k, v in d.items()}) for d in report["limits"]]
        report["controller_delay_limit_ms"] = {str(k): v for k, v in controller.items()}
        report["limits_markdown"] = faults.limits_table(limits, controller)
        if args.markdown is not None:
            args.markdown.write_text(report["markdown"] + "\n\n" + report["limits_markdown"] + "\n")
    if args.result_file is not None:
        return 1 if report["problems"] else 0  # inside the guest: the host prints the report
    if args.json:
        print(json.dumps({**report, "files": [str(args.markdown)] if args.markdown else []}, indent=2))
    else:
        print(_report_text(report))
        print_written([args.markdown])
    return 1 if report["problems"] else 0


def _run_here(args: argparse.Namespace, matrix: list[tuple[str, str, str]], scenarios: list[str],
              ts_list: list[float], duration: float) -> dict:  # fmt: skip
    def progress(cell: faults.Cell) -> None:
        r = cell.row()
        what = f"{cell.scenario} Ts {cell.ts_ms:g} ms {cell.spec}"
        print(f"twmr: {what}: fault {r['fault']}, held {r['balance_held']}, false accepts {r['false_accepts']} "
              f"({r['wall_s']} s)", file=sys.stderr)  # fmt: skip

    cells = faults.run_matrix(matrix, scenarios, ts_list=ts_list, seed=args.seed, duration_s=duration,
                              channel=args.channel, log_dir=args.logs, progress=progress)  # fmt: skip
    report: dict = {
        "duration_s": duration,
        "seed": args.seed,
        "ts_ms": ts_list,
        "cells": [c.row() for c in cells],
        "markdown": faults.markdown_table(cells) if cells else "",
        "problems": faults.verdict(cells),
    }
    if args.limits:
        limits = faults.search_limits(ts_list, scenarios[0], duration_s=duration, channel=args.channel,
                                      progress=progress)  # fmt: skip
        report["limits"] = [lim.__dict__ for lim in limits]
        report["limits_markdown"] = faults.limits_table(limits)
    return report


def _rebuild_argv(args: argparse.Namespace) -> list[str]:
    argv = ["--ts-ms", args.ts, "--seed", str(args.seed), "--channel", args.channel]
    if args.quick:
        argv.append("--quick")
    if args.scenarios:
        argv += ["--scenario", *args.scenarios]
    if args.specs:
        argv += ["--specs", *args.specs]
    if args.duration is not None:
        argv += ["--duration", str(args.duration)]
    if args.limits:
        argv.append("--limits")
    if args.no_matrix:
        argv.append("--no-matrix")
    if args.json:
        argv.append("--json")
    return argv
