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
    count_type,
    duration_type,
    print_written,
    seed_type,
)
from twmr.control.designfile import DesignFile, load_design
from twmr.errors import UsageError
from twmr.hil import campaign as faults
from twmr.hil import guest as guest
from twmr.wire.faults import FaultSpec, targets_for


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
            "--limits adds, per Ts, the largest drop rate per frame kind (every kind at once, then the\n"
            "sensors, the SimClock, the torque frames alone) and the largest constant delay at which the\n"
            "robot still balances: a bisection over a grid of rates, every rate run with --seeds seeds\n"
            "that must all balance. Another Ts builds its own firmware first.\n\n"
            "Where the runs go (--target): the matrix runs inside the vcan guest kernel (automatically\n"
            "where this kernel has no CAN, like twmr hil), the limits on the in-process firmware core:\n"
            "the same C core, fault injector, firmware model and plant at host speed, without the socket\n"
            "(docs/faults.md, 'Limits of balance'). --target guest puts everything in the guest,\n"
            "--target inproc everything in-process.\n"
            "Exit status 1 when a requirement fails: a false accept, a frame differing from the model,\n"
            "torque beyond its limit, a crash or sanitizer report, a restart the host missed."
        ),
        epilog=(
            "examples:\n"
            "  twmr faults --quick                       # the reduced matrix CI runs (~2 min in the guest)\n"
            "  twmr faults --quick --design design/odrive.toml --target inproc   # the ODrive bus (~10 s)\n"
            "  twmr faults --json --markdown out/faults.md\n"
            "  twmr faults --scenario case1-rates --specs 'drop=0.02' 'burst=20ms@1s'\n"
            "  twmr faults --limits --no-matrix --duration 10 --jobs 2   # the table of docs/faults.md\n"
            "  twmr faults --limits --no-matrix --ts-ms 5,10 --seeds 3\n"
        ),
    )
    p.add_argument("--quick", action="store_true", help="the reduced matrix (one scenario, each kind once, 1.5 s)")
    p.add_argument("--design", type=Path, metavar="TOML",
                   help="design file (default design/default.toml); an odrive bus profile's design runs the "
                   "ODrive matrix (targets imu, encoder, heartbeat, set_input_torque) in-process")  # fmt: skip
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
    p.add_argument("--target", choices=("auto", *faults.TARGETS), default="auto",
                   help="where the runs go: auto = the matrix in the vcan guest, the limits in-process (default)")
    p.add_argument("--seeds", type=count_type(len(faults.LIMIT_SEEDS)), default=len(faults.LIMIT_SEEDS),
                   metavar="N", help=f"with --limits: seeds 1..N per drop rate, all must balance "
                   f"(default {len(faults.LIMIT_SEEDS)})")
    p.add_argument("--jobs", type=count_type(64), default=1, metavar="N",
                   help="with --limits in-process: run the seeds of a rate in N processes (default 1)")
    p.add_argument("--channel", default="vcan0", help="vcan channel (default vcan0)")
    p.add_argument("--vm", choices=("auto", "always", "never"), default="auto",
                   help="run inside the vcan guest kernel: auto = when this kernel has no CAN")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object instead of the tables")
    p.add_argument("--markdown", type=Path, metavar="FILE", help="write the tables as Markdown")
    p.add_argument("--logs", type=Path, metavar="DIR", help=argparse.SUPPRESS)  # guest-side frame logs
    p.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _matrix(args: argparse.Namespace, df: DesignFile) -> list[tuple[str, str, str]]:
    if args.specs:
        for s in args.specs:
            FaultSpec.parse(s, targets_for(df.bus))  # a target the bus profile lacks: one line, before any run
        return [(s.split("=")[0].split("[")[0].split("@")[0], "-", s) for s in args.specs]
    if args.no_matrix:
        return []
    if df.bus.profile == "odrive":
        return list(faults.ODRIVE_QUICK_MATRIX)  # (one matrix: the full one is the twmr profile's)
    return list(faults.QUICK_MATRIX if args.quick else faults.FULL_MATRIX)


def _report_text(report: dict) -> str:
    lines = []
    if report["cells"]:
        lines.append(f"fault campaign ({len(report['cells'])} runs, {report['duration_s']:g} s each, "
                     f"seed {report['seed']}, " + ("the in-process core):" if report.get("target") == "inproc"
                                                   else "sanitizer firmware):"))  # fmt: skip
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
    if args.seeds < 1:
        raise UsageError("--seeds must be at least 1")
    if args.jobs < 1:
        raise UsageError("--jobs must be at least 1")
    df = load_design(args.design)  # a bad design file: one line, before anything runs
    if args.design is not None and df.bus.profile == "odrive":
        if args.target == "guest":
            raise UsageError("the odrive bus profile's campaign runs in-process (--target inproc): the guest is "
                             "too slow for its pre-roll")  # fmt: skip
        if args.limits:
            raise UsageError("--limits is not built for the odrive bus profile; run its matrix")
        args.target = "inproc"
    elif args.design is not None and args.target != "inproc":
        raise UsageError("--design runs in-process: add --target inproc")
    matrix = _matrix(args, df)
    if args.markdown is not None:
        check_output_file("--markdown", args.markdown, (".md", ".markdown"))
    # The limits in-process (auto, inproc) run here and now; what is left for the guest goes there.
    limits_here = args.limits and args.target != "guest" and args.result_file is None
    if limits_here and not matrix:
        return _limits_only(args, scenarios, ts_list, duration)
    controller: faults.DelayLimits = {}
    if args.limits and args.result_file is None:
        # The controller's own delay tolerance: simulation only, on this side (quick here, slow in the guest).
        controller = {ts: faults.controller_delay_limit(ts, scenarios[0]) for ts in ts_list}
    if args.target == "inproc" and args.result_file is None:
        report = _run_here(args, matrix, scenarios, ts_list, duration)
        report["controller_delay_limit_ms"] = {str(k): v for k, v in controller.items()}
        if "limits" in report:
            report["limits_markdown"] = faults.limits_table(_limits_of(report), controller)
        return _print(args, report)
    if guest.needs_vm(args.vm, "socketcan", args.channel):
        ts_text = ", ".join(f"{t:g}" for t in ts_list)
        print(f"twmr: faults: building (or reusing) the sanitizer firmware for Ts = {ts_text} ms", file=sys.stderr)
        faults.prepare(ts_list, scenarios)  # build on the host: a compiler in the emulated guest is slow
        argv = sys.argv[2:] if sys.argv[1:2] == ["faults"] else _rebuild_argv(args)
        strip = ("--vm", "--result-file", "--markdown", "--jobs") + (("--limits",) if limits_here else ())
        report = guest.run_command_in_guest("faults", guest.strip_options(argv, strip),
                                            {"--markdown": args.markdown})  # fmt: skip
    else:
        saved, args.limits = args.limits, args.limits and not limits_here
        report = _run_here(args, matrix, scenarios, ts_list, duration)
        args.limits = saved
        if args.markdown is not None:
            args.markdown.write_text(report["markdown"] + "\n\n" + report.get("limits_markdown", "") + "\n")
        if args.result_file is not None:
            args.result_file.write_text(json.dumps(report))
    if limits_here:
        lim_report = _search(args, scenarios, ts_list, duration)
        report.update({k: v for k, v in lim_report.items() if k != "problems"})
        report["problems"] = report["problems"] + lim_report["problems"]
    if args.limits and "limits" in report and not args.result_file:
        report["controller_delay_limit_ms"] = {str(k): v for k, v in controller.items()}
        report["limits_markdown"] = faults.limits_table(_limits_of(report), controller)
    if args.result_file is not None:
        return 1 if report["problems"] else 0  # inside the guest: the host prints the report
    return _print(args, report)


def _limits_of(report: dict) -> list[faults.Limit]:
    return [faults.Limit(**d) for d in report["limits"]]


def _search(args: argparse.Namespace, scenarios: list[str], ts_list: list[float], duration: float) -> dict:
    """The limit search here (in-process), with a progress bar on stderr; its report part."""
    from tqdm import tqdm

    seeds = faults.LIMIT_SEEDS[: args.seeds]
    n_grid = len(faults.DROP_GRID).bit_length() * len(seeds) * len(faults.LIMIT_GROUPS)
    total = len(ts_list) * (n_grid + len(faults.DELAY_LADDER_MS).bit_length())
    bar = tqdm(total=total, unit="run", desc="twmr faults --limits", file=sys.stderr, leave=False,
               disable=args.json and not sys.stderr.isatty())  # fmt: skip

    def progress(row: faults.Cell | dict) -> None:
        r = row.row() if isinstance(row, faults.Cell) else row
        bar.set_postfix_str(f"{r['kind']} {r['rate']} seed {r['seed']}: {'held' if r['balance_held'] else r['fault']}")
        bar.update(1)

    try:
        limits = faults.search_limits(ts_list, scenarios[0], seeds=seeds, duration_s=duration, channel=args.channel,
                                      target="inproc" if args.target != "guest" else "guest", jobs=args.jobs,
                                      progress=progress)  # fmt: skip
    finally:
        bar.close()
    problems = [f"limits {lim.what} Ts {lim.ts_ms:g} ms: {r['spec']} seed {r['seed']}: {r['false_accepts']} false "
                f"accepts, {r['mismatches']} frames differ from the model" for lim in limits for r in lim.runs
                if r["false_accepts"] or r["mismatches"]]  # fmt: skip
    return {"limits": [lim.__dict__ for lim in limits], "limits_target": "inproc" if args.target != "guest" else
            "guest", "limits_seeds": list(seeds), "limits_duration_s": duration, "problems": problems}  # fmt: skip


def _limits_only(args: argparse.Namespace, scenarios: list[str], ts_list: list[float], duration: float) -> int:
    """``--limits --no-matrix`` in-process: no guest at all."""
    controller = {ts: faults.controller_delay_limit(ts, scenarios[0]) for ts in ts_list}
    report: dict = {"duration_s": duration, "seed": args.seed, "ts_ms": ts_list, "cells": [], "markdown": "",
                    **_search(args, scenarios, ts_list, duration)}  # fmt: skip
    report["controller_delay_limit_ms"] = {str(k): v for k, v in controller.items()}
    report["limits_markdown"] = faults.limits_table(_limits_of(report), controller)
    return _print(args, report)


def _print(args: argparse.Namespace, report: dict) -> int:
    if args.markdown is not None:
        parts = [report["markdown"], report.get("limits_markdown", "")]
        args.markdown.write_text("\n\n".join(p for p in parts if p) + "\n")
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
                              channel=args.channel, log_dir=args.logs, progress=progress,
                              target="inproc" if args.target == "inproc" else "guest",
                              design=args.design)  # fmt: skip
    odrive_bus = args.design is not None and load_design(args.design).bus.profile == "odrive"
    table = faults.odrive_markdown_table if odrive_bus else faults.markdown_table
    report: dict = {
        "duration_s": duration,
        "seed": args.seed,
        "ts_ms": ts_list,
        "design": str(args.design) if args.design is not None else None,
        "cells": [c.row() for c in cells],
        "markdown": table(cells) if cells else "",
        "problems": faults.verdict(cells),
        "target": "inproc" if args.target == "inproc" else "guest",
    }
    if args.limits:
        lim_report = _search(args, scenarios, ts_list, duration)
        report["problems"] += lim_report.pop("problems")
        report.update(lim_report)
        report["limits_markdown"] = faults.limits_table(_limits_of(report))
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
    argv += ["--seeds", str(args.seeds), "--target", args.target]
    if args.no_matrix:
        argv.append("--no-matrix")
    if args.json:
        argv.append("--json")
    return argv
