"""IAE per state with the raw IMU and the attitude estimator, against the ideal-pitch run (Tables 5.2-5.4 rows).

Run from the repository root::

    .venv/bin/python bench/bench_estimator_iae.py [--design design/odrive.toml] [--seeds 6] [--markdown] [--json]

The loop is ``twmr.report.imuloop`` (Python only): the ICM-42688-P model (``twmr.sim.imu``, seeded
noise, bias and drift, accelerometer offset after a level calibration, 1 mg 1-sigma), the estimator twin
(``twmr.control.estimator``, bit-exact with ``firmware/core/estimator.c``) and the fixed-point twin
controller on the sampled nonlinear table-5.1 plant, case3-matched, held still for 2 s before the release.
The baseline, computed in the same run, is the same loop fed the sensor model's exact pitch, pitch rate and
yaw rate. Columns: both IAEs on seed 0, their change, the range of the change over seeds 0..N-1, the change
with an ideal IMU (quantisation only: what the estimator's own dynamics cost) and its range over the seeds
without accelerometer offset (an offset is unobservable: 1 mg leans the balanced robot by 1 mrad).
Target: every state within 10 % (issue 12). IAE does not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from twmr.control.designfile import load_design
from twmr.report import imuloop as imuloop
from twmr.sim.plant import STATE_NAMES
from twmr.sim.sampled import iae

SCENARIO = "case3-matched"
TARGET = 0.10
#: |tilt| below this at the end of the run counts as balance held (rad).
BALANCED_TILT_RAD = 0.05


def measure(design: str, seeds: int) -> dict[str, Any]:
    """Every column of the table, JSON-friendly."""
    df = load_design(design)
    ideal = iae(imuloop.run_ideal(df, SCENARIO))
    runs = [imuloop.run_with_imu(df, SCENARIO, seed) for seed in range(seeds)]
    rel = np.array([(iae(r.result) - ideal) / ideal for r in runs])
    ideal_imu = imuloop.run_with_imu(df, SCENARIO, 0, ideal_imu=True)
    no_offset = [imuloop.run_with_imu(df, SCENARIO, seed, accel_offset_mg=0.0) for seed in range(seeds)]
    rel0 = np.array([(iae(r.result) - ideal) / ideal for r in no_offset])
    return {
        "design": design,
        "scenario": SCENARIO,
        "states": list(STATE_NAMES),
        "iae_ideal_pitch": ideal.tolist(),
        "iae_estimator_seed0": iae(runs[0].result).tolist(),
        "change_seed0": rel[0].tolist(),
        "change_min": rel.min(axis=0).tolist(),
        "change_max": rel.max(axis=0).tolist(),
        "change_ideal_imu": ((iae(ideal_imu.result) - ideal) / ideal).tolist(),
        "change_no_accel_offset_min": rel0.min(axis=0).tolist(),
        "change_no_accel_offset_max": rel0.max(axis=0).tolist(),
        "seeds": seeds,
        "balanced_every_seed": all(abs(float(r.result.x[-1, 0])) < BALANCED_TILT_RAD for r in runs + no_offset),
        "max_abs_pitch_error_rad_seed0": float(np.abs(runs[0].pitch_error_rad).max()),
        "estimator_saturations": sum(r.estimator_saturations for r in runs + no_offset),
    }


def _pct(v: float) -> str:
    return f"{100 * v:+.1f} %"


def table(rep: dict[str, Any], markdown: bool) -> str:
    """The Tables 5.2-5.4 layout: one row per state."""
    seeds = f"seeds 0-{int(rep['seeds']) - 1}"
    head = ("state", "IAE ideal pitch", "IAE IMU + estimator (seed 0)", "change", f"change, {seeds}",
            "change, ideal IMU", f"change, {seeds}, no accel offset")  # fmt: skip
    rows = [
        (
            name,
            f"{rep['iae_ideal_pitch'][i]:.4f}",
            f"{rep['iae_estimator_seed0'][i]:.4f}",
            _pct(rep["change_seed0"][i]),
            f"{_pct(rep['change_min'][i])[:-2]} .. {_pct(rep['change_max'][i])}",
            _pct(rep["change_ideal_imu"][i]),
            f"{_pct(rep['change_no_accel_offset_min'][i])[:-2]} .. {_pct(rep['change_no_accel_offset_max'][i])}",
        )
        for i, name in enumerate(rep["states"])
    ]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        widths = [max(len(c) for c in col) for col in zip(head, *rows, strict=True)]
        lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in (head, *rows)]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--design", default="design/odrive.toml", help="design file (default design/odrive.toml)")
    ap.add_argument("--seeds", type=int, default=6, help="IMU seeds 0..N-1 for the range column (default 6)")
    ap.add_argument("--markdown", action="store_true", help="the table as docs/stm32.md shows it")
    ap.add_argument("--json", action="store_true", help="every number as JSON")
    args = ap.parse_args()
    if args.seeds < 1:
        print("bench_estimator_iae: --seeds must be at least 1", file=sys.stderr)
        return 2
    rep = measure(args.design, args.seeds)
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(f"{SCENARIO} on {args.design}, IMU model + estimator twin vs the ideal pitch (target: within "
              f"{100 * TARGET:.0f} % on every state)")  # fmt: skip
        print(table(rep, args.markdown))
        worst = max(abs(float(v)) for v in rep["change_seed0"])
        print(f"seed 0: worst state {100 * worst:.1f} % ({'met' if worst < TARGET else 'NOT met'}); "
              f"balance held on every seed: {rep['balanced_every_seed']}; estimator saturations: "
              f"{rep['estimator_saturations']}; max |pitch error| seed 0: "
              f"{rep['max_abs_pitch_error_rad_seed0']:.4f} rad")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
