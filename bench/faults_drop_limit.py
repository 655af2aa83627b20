"""Drop-rate rungs of the limit search, one spec per rung, inside the vcan guest (docs/faults.md, "Limits of balance").

The rule of ``twmr.hil.campaign.search_limits``: a rung passes only if every seed (1-5) keeps its balance for the
whole run; a rung stops at its first failing seed. Each run is one ``twmr.hil.campaign.run_cell`` (case3-matched,
Ts 5 ms, the sanitizer firmware). Prints one JSON line per run, then a Markdown table.

    bash hil/vm/run-in-guest.sh --rwdir build/g --timeout 3600 -- \\
        .venv/bin/python bench/faults_drop_limit.py 'drop[all]=0.01@1ms-' 'drop[all]=0.02@1ms-'
"""

from __future__ import annotations

import argparse
import json

from twmr.hil import campaign as faults


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("specs", nargs="+", help="one fault spec per rung")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    args = p.parse_args()
    rows = []
    for spec in args.specs:
        runs = []
        for seed in faults.LIMIT_SEEDS:
            cell = faults.run_cell("drop rate", spec, spec, "case3-matched", ts_ms=5.0, seed=seed,
                                   duration_s=args.duration)  # fmt: skip
            r = cell.row()
            print(json.dumps(r), flush=True)
            runs.append(r)
            if not r["balance_held"] or cell.error or cell.mismatches:
                break
        ok = all(r["balance_held"] for r in runs) and len(runs) == len(faults.LIMIT_SEEDS)
        bad = next((r for r in runs if not r["balance_held"]), None)
        first = "-" if bad is None else f"seed {bad['seed']}: {bad['fault'] or bad['error']} at {bad['steps']} steps"
        verdict = "balances" if ok else "fails"
        rows.append(f"| `{spec}` | {len(runs)} of {len(faults.LIMIT_SEEDS)} run | {verdict} | {first} |")
    print("| drop spec | seeds | result | first failure |\n|---|---|---|---|\n" + "\n".join(rows))


if __name__ == "__main__":
    main()
