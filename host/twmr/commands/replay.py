"""``twmr replay LOG``: re-run the twin over a recorded CAN log and report torque-frame mismatches."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..comparison import COLUMNS, THESIS_TABLES
from ..designfile import load_design
from ..hil import scenario_design
from ..metrics import evaluate
from ..recording import METADATA_RUN, TOPIC_STATE, info, read_sim
from ..replay import replay
from ..scenarios import SCENARIOS, scenario


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="check a recorded CAN log against the twin",
        description=(
            "Replay a frame log written by 'twmr hil --log' (candump .log, .asc or .blf) or an MCAP "
            "recording of 'twmr hil --record' through the "
            "bit-exact Python twin: every TorqueCommand must equal the bytes the twin computes from the "
            "sensor frames before it. Exit status 1 when any frame differs. An MCAP recording also "
            "gives the thesis metric tables of its recorded plant trajectory (its scenario's design is "
            "taken from the recording unless --scenario says otherwise)."
        ),
    )
    p.add_argument("log", type=Path, metavar="LOG", help="the frame log (.log, .asc, .blf) or recording (.mcap)")
    p.add_argument("--design", type=Path, help="design TOML of the firmware (default design/default.toml)")
    p.add_argument("--scenario", choices=list(SCENARIOS), metavar="SCENARIO",
                   help="the scenario the log ran: selects its design variant (case 4: pole placement)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    df = load_design(args.design)
    rec = info(args.log) if args.log.suffix == ".mcap" else None
    scen = args.scenario or (rec.metadata.get(METADATA_RUN, {}).get("scenario") if rec else None)
    if scen in SCENARIOS:
        df = scenario_design(df, scenario(scen))
    res = replay(args.log, design=df)
    metrics = evaluate(read_sim(args.log)).to_dict() if rec and rec.counts.get(TOPIC_STATE) else None
    if args.json:
        print(json.dumps({**res.to_dict(), **({"metrics": metrics} if metrics else {})}, indent=2))
    else:
        print(
            f"{args.log}: {res.frames} frames, {res.steps} sensor sets, {res.compared} torque frames compared, "
            f"{res.mismatches} mismatches, {res.invalid_frames} invalid frames, {res.unanswered_sets} unanswered sets"
        )
        for ex in res.examples:
            print(f"  step {ex['step']}: expected {ex['expected']}, got {ex['received']}")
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
