"""CPU time of every continuous-time scenario on every plant preset and controller, against a solve_ivp baseline.

Run from the repository root::

    .venv/bin/python bench/bench_scenarios.py            # text table
    .venv/bin/python bench/bench_scenarios.py --markdown # the table of docs/benchmarks.md

Each cell is ``time.process_time()`` around ``twmr.sim.continuous.simulate`` (the
design is timed apart), best of ``--repeat`` runs. The baseline, measured in
the same run, is a bare ``solve_ivp`` of the open-loop linear plant
``x' = A x`` (eq. 5.1 matrices) over 10 s with the simulator's own settings
(RK45, rtol 1e-6, atol 1e-8, max_step 0.02 s, output every 0.01 s): the
cost of the integrator alone, so ``ratio`` shows what the controller,
disturbances and nonlinear model add. Target: a 10 s scenario in under 1 s
of CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from twmr.control.design import EtaBelowBoundWarning
from twmr.report.tables import controller_design
from twmr.sim.continuous import simulate
from twmr.sim.plant import PRESETS, plant
from twmr.sim.scenarios import SCENARIOS

TARGET_S_PER_10S = 1.0


def _best_cpu(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def baseline_cpu_s(repeat: int) -> float:
    """CPU seconds of a bare solve_ivp of x' = A x (eq. 5.1) over 10 s with the simulator's settings."""
    a = plant("thesis-eq-5.1").a
    x0 = np.array([0.3, 0.0, 1.0, 0.0, -0.2, 0.0])
    t_eval = np.linspace(0.0, 10.0, 1001)

    def run() -> object:
        return solve_ivp(lambda t, x: a @ x, (0.0, 10.0), x0, t_eval=t_eval, rtol=1e-6, atol=1e-8, max_step=0.02)

    return _best_cpu(run, repeat)


def measure(repeat: int, names: list[str]) -> tuple[float, list[dict[str, object]]]:
    """(baseline CPU s, one row per scenario x preset x controller)."""
    base = baseline_cpu_s(repeat)
    rows: list[dict[str, object]] = []
    for name in names:
        scen = SCENARIOS[name]
        for preset in PRESETS:
            pl = plant(preset)
            for ctrl in ("oismc", scen.nominal):
                t0 = time.process_time()
                d = controller_design(pl, ctrl, scen.nominal)
                design_s = time.process_time() - t0
                sim_s = _best_cpu(partial(simulate, d, scen), repeat)
                per10 = sim_s * 10.0 / scen.duration_s
                rows.append(
                    {
                        "scenario": name,
                        "plant": preset,
                        "controller": ctrl,
                        "duration_s": scen.duration_s,
                        "design_cpu_s": design_s,
                        "sim_cpu_s": sim_s,
                        "cpu_per_10s": per10,
                        "ratio": per10 / base,
                    }
                )
    return base, rows


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def render(base: float, rows: list[dict[str, object]], markdown: bool) -> str:
    """The table as text or markdown, with the baseline and the verdict against the target."""
    head = ("scenario", "plant", "controller", "sim s", "CPU s", "CPU s / 10 s", "x baseline", "design CPU s")
    body = [
        (
            str(r["scenario"]),
            str(r["plant"]),
            str(r["controller"]),
            f"{r['duration_s']:g}",
            f"{r['sim_cpu_s']:.3f}",
            f"{r['cpu_per_10s']:.3f}",
            f"{r['ratio']:.1f}",
            f"{r['design_cpu_s']:.4f}",
        )
        for r in rows
    ]
    worst = max(float(r["cpu_per_10s"]) for r in rows)  # type: ignore[arg-type]
    lines = []
    if markdown:
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join("---" for _ in head) + "|")
        lines.extend("| " + " | ".join(row) + " |" for row in body)
    else:
        widths = [max(len(h), *(len(row[i]) for row in body)) for i, h in enumerate(head)]
        lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
        lines.extend("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in body)
    lines.append("")
    lines.append(f"baseline: bare solve_ivp of x' = A x (eq. 5.1), 10 s, same settings: {base:.4f} CPU s")
    verdict = "meets" if worst < TARGET_S_PER_10S else "MISSES"
    lines.append(f"worst: {worst:.3f} CPU s per 10 s simulated, {verdict} the < {TARGET_S_PER_10S:g} s target")
    lines.append(f"machine: {_cpu_name()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=3, help="runs per cell; the best is kept (default %(default)s)")
    p.add_argument("--scenario", nargs="+", default=list(SCENARIOS), help="scenarios to run (default: all)")
    p.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = p.parse_args(argv)
    unknown = [n for n in args.scenario if n not in SCENARIOS]
    if unknown:
        print(f"bench: unknown scenario(s) {', '.join(unknown)}", file=sys.stderr)
        return 2
    warnings.simplefilter("ignore", EtaBelowBoundWarning)
    base, rows = measure(max(1, args.repeat), args.scenario)
    print(render(base, rows, args.markdown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
