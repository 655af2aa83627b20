"""``twmr convert IN OUT.mcap``: turn a recorded CAN frame log into an MCAP recording for Foxglove/PlotJuggler."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twmr.commands._common import check_input_file, check_output_file
from twmr.commands.hil import LOG_SUFFIXES
from twmr.errors import UsageError
from twmr.hil.recording import convert, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert a CAN frame log (.log, .asc, .blf) into an MCAP recording",
        description=(
            "Read a frame log written by 'twmr hil --log' or any python-can tool (candump .log, .asc, .blf)\n"
            "and write an MCAP recording with the channels of 'twmr hil --record' that a log can fill:\n"
            "/can/frames (every frame, tx/rx, bus time), /can/<Message> (the DBC signals of each frame),\n"
            "/hil/mode and /hil/events (mode changes, faults, rejections derived from the firmware's\n"
            "frames). A log holds no plant state: /hil/state etc. stay empty. Times are bus times."
        ),
        epilog="example:\n  twmr convert out/hil-case3-matched.log out/hil-case3-matched-frames.mcap",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("src", type=Path, metavar="IN", help="the frame log: .log (candump), .asc or .blf")
    p.add_argument("dst", type=Path, metavar="OUT.mcap", help="the MCAP file to write")
    p.add_argument("--json", action="store_true", help="one JSON object (frame and per-topic message counts)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.src.suffix not in LOG_SUFFIXES:
        raise UsageError(f"{args.src}: expected a .log (candump), .asc or .blf frame log")
    if args.dst.suffix != ".mcap":
        raise UsageError(f"{args.dst}: the output must be an .mcap file name")
    check_input_file("IN", args.src, LOG_SUFFIXES)
    check_output_file("OUT", args.dst, (".mcap",))
    n = convert(args.src, args.dst)
    counts = {t: c for t, c in info(args.dst).counts.items() if c}
    if args.json:
        print(json.dumps({"src": str(args.src), "dst": str(args.dst), "frames": n, "messages": counts}, indent=2))
    else:
        print(f"{args.dst}: {n} frames from {args.src}; " + ", ".join(f"{t} {c}" for t, c in counts.items()))
    return 0
