"""``twmr scenarios``: list the named thesis scenarios."""

from __future__ import annotations

import argparse
import json

from twmr.sim.scenarios import SCENARIOS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scenarios", help="list the named scenarios", description="List the named scenarios, one line each."
    )
    p.add_argument("--json", action="store_true", help="machine-readable list")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.json:
        print(json.dumps([s.to_dict() for s in SCENARIOS.values()], indent=2))
        return 0
    width = max(len(n) for n in SCENARIOS)
    for name, s in SCENARIOS.items():
        print(f"{name:<{width}}  {s.summary}  [{s.source}]")
    return 0
