"""``twmr thesis``: regenerate every chapter 5 figure and table into one folder with an index page."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twmr.sim.plant import PRESETS

_DESCRIPTION = """\
Regenerate thesis chapter 5 (cases 1-4, Figures 5.1-5.39, Tables 5.1-5.4)
on one plant preset into --out DIR: one PNG per figure, the thesis' printed
numbers beside ours where it prints any, and the reason for each item we
cannot produce, indexed in DIR/index.html and DIR/index.md (the same
content) with every item's number, caption and status (produced / assumed /
not produced); DIR/thesis.json holds the same as data.

It then tests what the thesis claims but never simulates: OISMC against the
conventional SMC of eq. 4.6-4.8 and the nominal law on every thesis
scenario (reaching phase, robustness, chattering: the three-claim verdict
table of docs/thesis-check.md), and the ideal sign function's chattering,
continuous and sampled.
"""

_EPILOG = """\
examples:
  twmr thesis --out out/thesis                  # everything (a few minutes)
  twmr thesis --out artifacts/thesis --quick    # CI: sign-function runs shortened to 2 s (under a minute)
  twmr thesis --out out/thesis-eq51 --plant eq-5.1-robot
exit codes: 0 ok (an item a simulation cannot produce is listed as 'not produced'), 2 bad input
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "thesis",
        help="regenerate every chapter 5 figure and table into one folder with an index page",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument(
        "--plant",
        default="thesis-eq-5.1",
        choices=list(PRESETS),
        metavar="PRESET",
        help="plant preset: " + ", ".join(PRESETS) + " (default: %(default)s)",
    )
    p.add_argument("--quick", action="store_true", help="shorter sign-function runs (CI, tests)")
    p.add_argument("--json", action="store_true", help="print the item statuses and files as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from twmr.report.document import check_out_dir
    from twmr.report.thesis import STATUSES, build  # matplotlib loads only for this command

    check_out_dir(Path(args.out))  # before any figure is computed
    res = build(Path(args.out), plant_preset=args.plant, quick=args.quick)
    if args.json:
        print(json.dumps({"files": res.files, "statuses": res.statuses}, indent=2))
        return 0
    counts = {s: sum(1 for v in res.statuses.values() if v == s) for s in STATUSES}
    print(f"chapter 5: {len(res.statuses)} items: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    for v in res.verdict:
        print(
            f"- {v.scenario}: reaching {v.reaching.split(':')[0]}, robust {v.robust.split(':')[0]}, "
            f"chattering avoided {v.chattering.split(':')[0]}"
        )
    print(f"index: {res.files['html']} (and {res.files['markdown']}); data: {res.files['json']}")
    return 0
