"""``twmr replay LOG``: re-run the twin over a recorded CAN log and report torque-frame mismatches."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..designfile import load_design
from ..errors import UsageError
from ..hil import scenario_design
from ..replay import replay
from ..scenarios import SCENARIOS, scenario
from ._common import check_input_file
from .hil import LOG_SUFFIXES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="check a recorded CAN log against the twin",
        description=(
            "Replay a frame log written by 'twmr hil --log' (candump .log, .asc or .blf) through the "
            "bit-exact Python twin: every TorqueCommand must equal the bytes the twin computes from the "
            "sensor frames before it. Exit status 1 when any frame differs."
        ),
        epilog="examples:\n  twmr hil case3-matched --log out/run.log\n  twmr replay --log out/run.log\n"
        "  twmr replay --log out/case4.log --scenario case4-place",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log_positional", nargs="?", type=Path, metavar="LOG", help=argparse.SUPPRESS)
    p.add_argument("--log", type=Path, metavar="LOG",
                   help="the frame log, as 'twmr hil --log' wrote it (.log, .asc or .blf)")  # fmt: skip
    p.add_argument("--design", type=Path, help="design TOML of the firmware (default design/default.toml)")
    p.add_argument("--scenario", choices=list(SCENARIOS), metavar="SCENARIO",
                   help="the scenario the log ran: selects its design variant (case 4: pole placement)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.log is not None and args.log_positional is not None:
        raise UsageError("give the log once: --log LOG")
    args.log = args.log or args.log_positional  # 'twmr replay LOG' still works
    if args.log is None:
        raise UsageError("which log? --log LOG (as 'twmr hil --log' wrote it)")
    check_input_file("--log", args.log, LOG_SUFFIXES)
    df = load_design(args.design)
    if args.scenario is not None:
        df = scenario_design(df, scenario(args.scenario))
    res = replay(args.log, design=df)
    if args.json:
        print(json.dumps(res.to_dict(), indent=2))
    else:
        print(
            f"{args.log}: {res.frames} frames, {res.steps} sensor sets, {res.compared} torque frames compared, "
            f"{res.mismatches} mismatches, {res.invalid_frames} invalid frames, {res.unanswered_sets} unanswered sets"
        )
        for ex in res.examples:
            print(f"  step {ex['step']}: expected {ex['expected']}, got {ex['received']}")
    return 1 if res.mismatches else 0
