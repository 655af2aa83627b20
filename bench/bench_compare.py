"""Wall time of the full default ``twmr compare`` sweep (every thesis scenario, every grid) from a cold cache.

Run from the repository root::

    .venv/bin/python bench/bench_compare.py              # full default sweep, every core, cold cache
    .venv/bin/python bench/bench_compare.py --quick      # the CI-sized sweep
    .venv/bin/python bench/bench_compare.py --markdown   # the docs/benchmarks.md table row
    .venv/bin/python bench/bench_compare.py --out out/compare   # and keep the report

The sweep runs into a fresh temporary cache (so nothing is reused) and the
report is written into a temporary folder; the wall time includes both.
CPU time is this process plus its worker processes (``RUSAGE_CHILDREN``).
The machine's load average at the start and the end is printed because
other jobs on a shared 2-core machine stretch the wall time. Target: the
full default sweep in under 10 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

from twmr.report.compare import cpu_count, make_config, run_compare
from twmr.report.document import write_report

TARGET_S = 600.0


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the --quick sweep instead of the full default one")
    p.add_argument("--jobs", type=int, default=cpu_count(), help="worker processes (default: every core)")
    p.add_argument("--markdown", action="store_true", help="print a docs/benchmarks.md table row")
    p.add_argument("--out", default=None, help="keep the report in this folder (default: a temporary one)")
    args = p.parse_args(argv)
    load0 = os.getloadavg()
    cpu0 = _cpu_s()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="twmr-bench-compare-") as tmp:
        cfg = make_config(quick=args.quick)
        res = run_compare(cfg, workers=args.jobs, cache_dir=Path(tmp) / "cache", progress=False)
        t_runs = time.perf_counter() - t0
        write_report(res, Path(args.out) if args.out else Path(tmp) / "report")
    wall = time.perf_counter() - t0
    cpu = _cpu_s() - cpu0
    load1 = os.getloadavg()
    runs = res.doc["runs"]
    verdict = "meets" if wall < TARGET_S else "MISSES"
    sweep = "--quick" if args.quick else "full default"
    if args.markdown:
        print("| sweep | runs | jobs | wall s (runs + report) | CPU s | load avg start/end | verdict |")
        print("|---|---|---|---|---|---|---|")
        print(
            f"| {sweep} | {runs['total']} | {args.jobs} | {wall:.0f} ({t_runs:.0f} + {wall - t_runs:.0f}) | "
            f"{cpu:.0f} | "
            f"{load0[0]:.1f} / {load1[0]:.1f} | {verdict} < {TARGET_S:.0f} s |"
        )
    else:
        print(f"sweep: {sweep}, {runs['total']} runs ({runs['computed']} computed) on {args.jobs} worker(s)")
        print(f"wall: {wall:.1f} s (runs {t_runs:.1f} s, report {wall - t_runs:.1f} s), CPU {cpu:.1f} s")
        print(f"load average at start / end: {load0[0]:.2f} / {load1[0]:.2f}")
        print(f"{verdict} the < {TARGET_S:.0f} s target")
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    return 0 if wall < TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
