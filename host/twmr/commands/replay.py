"""``twmr replay LOG``: check a recorded CAN log with the firmware oracle and report every differing frame."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twmr.commands._common import check_input_file
from twmr.commands.hil import LOG_SUFFIXES
from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.hil.replay import replay
from twmr.report.tables import COLUMNS, THESIS_TABLES
from twmr.sim.metrics import evaluate
from twmr.sim.scenarios import SCENARIOS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="check a recorded CAN log against the firmware model",
        description=(
            "Replay a frame log written by 'twmr hil --log' (candump .log, .asc or .blf) or an MCAP recording "
            "of 'twmr hil --record' through the firmware model (twmr.mirror.fwmodel, the bit-exact twin inside): "
            "every frame the firmware sent must equal the "
            "model's prediction from the frames before it. The sidecar LOG.json written next to the log says "
            "which scenario, design and faults made it (a recording carries it inside; it also gives the thesis "
            "metric tables of its recorded plant trajectory).\n\n"
            "Exit status: 0 all frames match, 1 some differ, 2 the log cannot be checked (empty, a line that "
            "does not parse, a content that is not its suffix's format, another design or scenario)."
        ),
        epilog="examples:\n  twmr hil case3-matched --log out/run.log\n  twmr replay --log out/run.log\n"
        "  twmr replay --log out/case4.log --scenario case4-place",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log_positional", nargs="?", type=Path, metavar="LOG", help=argparse.SUPPRESS)
    p.add_argument("--log", type=Path, metavar="LOG",
                   help="the frame log, as 'twmr hil --log' wrote it (.log, .asc or .blf), "
                   "or a recording of 'twmr hil --record' (.mcap)")  # fmt: skip
    p.add_argument("--design", type=Path, help="design TOML of the firmware (default design/default.toml)")
    p.add_argument("--scenario", choices=list(SCENARIOS), metavar="SCENARIO",
                   help="the scenario the log ran (default: the sidecar's): selects its design variant")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.log is not None and args.log_positional is not None:
        raise UsageError("give the log once: --log LOG")
    args.log = args.log or args.log_positional  # 'twmr replay LOG' still works
    if args.log is None:
        raise UsageError("which log? --log LOG (as 'twmr hil --log' wrote it)")
    check_input_file("--log", args.log, (*LOG_SUFFIXES, ".mcap"))
    res = replay(args.log, design=load_design(args.design), scenario_name=args.scenario)
    metrics = None
    if args.log.suffix == ".mcap":
        from twmr.hil.recording import TOPIC_STATE, info, read_sim

        if info(args.log).counts.get(TOPIC_STATE):
            metrics = evaluate(read_sim(args.log)).to_dict()
    if args.json:
        print(json.dumps({**res.to_dict(), **({"metrics": metrics} if metrics else {})}, indent=2))
    else:
        print(
            f"{args.log}: {res.frames} frames, {res.steps} sensor sets, {res.compared} torque frames compared, "
            f"{res.mismatches} mismatches, {res.invalid_frames} invalid frames, {res.unanswered_sets} unanswered sets"
        )
        for inv in res.invalid:
            print(f"  {args.log}:{inv['line']}: t = {inv['t']:.6f} s: invalid {inv['id']} {inv['data']}: {inv['why']}")
        for ex in res.examples:
            print(f"  {args.log}:{ex['line']}: t = {ex['t']:.6f} s: step {ex['step']} {ex['id']}: "
                  f"expected {ex['expected'] or '-'}, got {ex['received']} ({ex['why']})")  # fmt: skip
        if metrics:
            print(_metrics_table(metrics))
    return 1 if res.mismatches else 0


def _metrics_table(metrics: dict) -> str:
    """The recorded trajectory's metrics in the thesis Tables 5.2-5.4 layout."""
    w = [max(len(h), 9) for h, _ in COLUMNS]
    lines = ["", "recorded plant trajectory, thesis Tables 5.2-5.4 layout (s, %, '-' = undefined):"]
    lines.append("  " + f"{'output':<34}" + "  ".join(f"{h:>{n}}" for (h, _), n in zip(COLUMNS, w, strict=True)))
    for state, heading, table in THESIS_TABLES:
        m = metrics["states"][state]
        si = m["stepinfo"] or {}
        cells = [m["iae"] if f == "iae" else si.get(f) for _, f in COLUMNS]
        row = "  ".join(f"{'-':>{n}}" if v is None else f"{v:>{n}.4f}" for v, n in zip(cells, w, strict=True))
        lines.append("  " + f"{heading + ' (' + table + ')':<34}" + row)
    return "\n".join(lines)
