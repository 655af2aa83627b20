"""Bus load of each bus profile, worst case with bit stuffing, at the design's bit rate and two lower ones.

Run from the repository root::

    .venv/bin/python bench/bench_bus_load.py [--design F.toml ...] [--json]

For each design (default: design/default.toml, the twmr profile, and design/odrive.toml, the ODrive
profile) it lists every message of one control period with its worst-case frames per period
(``twmr.wire.busload.streams``), the load at 1 Mbit/s, 500 kbit/s and 250 kbit/s, and what a one-off
event (ENABLE's axis commands, the lockstep SimClock) adds to its period. Each frame counts at its most
stuff bits (135 bit times for 8 data bytes, Davis et al. 2007). Computed, not timed: no load dependence.
"""

from __future__ import annotations

import argparse
import json
import sys

from twmr.control.designfile import load_design
from twmr.errors import TwmrError
from twmr.wire import busload as busload

DEFAULT_DESIGNS = ("design/default.toml", "design/odrive.toml")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--design", action="append", help="design file (repeatable; default: both profiles' examples)")
    ap.add_argument("--json", action="store_true", help="the reports as JSON")
    args = ap.parse_args()
    try:
        reports = [busload.report(load_design(d)) for d in args.design or DEFAULT_DESIGNS]
    except TwmrError as exc:
        print(f"bench_bus_load: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(reports, indent=2))
        return 0
    for rep in reports:
        print(f"{rep['design']}: profile {rep['profile']}, Ts = {1e3 * float(rep['ts_s']):g} ms, "
              f"design bit rate {int(rep['bitrate_bps']) // 1000} kbit/s, "
              f"{rep['worst_case_frame_bits_8_bytes']} bit times per stuffed 8-byte frame")  # fmt: skip
        for s in rep["streams"]:
            print(f"  {s['per_step']:6.3f} x {s['message']} ({s['sender']}, {s['data_bytes']} B)")
        load = rep["load"]
        print(f"  {rep['frames_per_step']:6.3f} frames per period: "
              + ", ".join(f"{100 * v:.1f} % at {int(r) // 1000} kbit/s" for r, v in load.items()))  # fmt: skip
        for event, added in rep["one_off_added_load"].items():
            print(f"  once: {event}: +{100 * added['1000000']:.1f} % of its period at 1 Mbit/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
