"""Drop-rate cells on both targets of the limit search: the Linux firmware over vcan and the in-process core.

The limits of ``twmr faults --limits`` run on the in-process core (``twmr.hil.campaign.run_cell(target="inproc")``);
this runs the same cells (spec, seed, case3-matched, Ts 5 ms) on both targets inside the vcan guest, one after
the other, and prints per run the verdict of each (FAULT, its instant, balance, false accepts, mismatches)
and the wall time, then whether every verdict agrees and the wall-time ratio guest / in-process, both measured
in this run (docs/faults.md, "Limits of balance"). One JSON line per pair, then a Markdown table.

    bash hil/vm/run-in-guest.sh --rwdir build/g --timeout 1800 -- \\
        .venv/bin/python bench/faults_drop_limit.py --seeds 1,2,3 'drop[all]=0.02@1ms-'

``--targets inproc`` runs only the in-process cells (on the host too: no CAN needed).
"""

from __future__ import annotations

import argparse
import json
import time

from twmr.hil import campaign as campaign

VERDICT = ("fault", "time_to_fault_ms", "balance_held", "false_accepts", "mismatches", "steps", "fw_rejected")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("specs", nargs="+", help="one fault spec per rung")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    p.add_argument("--seeds", default="1,2,3,4,5", help="seeds, comma-separated (default 1,2,3,4,5)")
    p.add_argument("--targets", default="guest,inproc", help="targets, comma-separated (default guest,inproc)")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    targets = [t for t in args.targets.split(",") if t]
    lines = []
    wall = dict.fromkeys(targets, 0.0)
    agree = True
    for spec in args.specs:
        for seed in seeds:
            rows = {}
            for target in targets:
                t0 = time.monotonic()
                rows[target] = campaign.run_cell("drop rate", spec, spec, "case3-matched", ts_ms=5.0, seed=seed,
                                                 duration_s=args.duration, target=target).row()  # fmt: skip
                wall[target] += time.monotonic() - t0
            verdicts = {t: {k: r[k] for k in VERDICT} for t, r in rows.items()}
            same = len({json.dumps(v, sort_keys=True) for v in verdicts.values()}) == 1
            agree &= same
            print(json.dumps({"spec": spec, "seed": seed, "same": same, **verdicts,
                              "wall_s": {t: r["wall_s"] for t, r in rows.items()}}), flush=True)  # fmt: skip
            v = next(iter(verdicts.values()))
            what = "balances" if v["balance_held"] else f"{v['fault']} at {v['steps'] * 5e-3:.3f} s"
            lines.append(f"| `{spec}` | {seed} | {what} | {'yes' if same else 'NO'} | "
                         + " | ".join(f"{rows[t]['wall_s']:.1f}" for t in targets) + " |")  # fmt: skip
    print("| spec | seed | result | same verdict on " + " and ".join(targets) + " | "
          + " | ".join(f"wall s {t}" for t in targets) + " |")  # fmt: skip
    print("|" + "---|" * (4 + len(targets)))
    print("\n".join(lines))
    if len(targets) == 2 and wall[targets[1]] > 0:
        print(f"\nverdicts agree: {agree}; wall time {targets[0]} / {targets[1]}: "
              f"{wall[targets[0]]:.1f} s / {wall[targets[1]]:.1f} s = {wall[targets[0]] / wall[targets[1]]:.1f}x")


if __name__ == "__main__":
    main()
