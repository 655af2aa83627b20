"""``twmr montecarlo``: N closed-loop runs under sampled uncertainty on Dask; success probability and worst cases."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.report.engine import check_scheduler
from twmr.report.montecarlo import CONTROLLERS, McSpec, simulate_runs, validate
from twmr.sim.scenarios import SCENARIOS
from twmr.sim.uncertainty import DEFAULT_UNCERTAINTY_PATH, load_uncertainty

_DESCRIPTION = """\
How likely is it that a real robot, whose mass, geometry, sensors and timing are only
roughly known, stays upright and settles with the fixed-point firmware?

Runs SCENARIO N times, each with values drawn from the uncertainty file: plant
parameters Mw, Mb, R, L, D (factors on the design's), the matched disturbance's
amplitude and phase, IMU biases and noise, and a control delay of whole periods.
The controller is the fixed-point twin (bit-exact to the firmware) unless
--controller says otherwise:

""" + "\n".join(f"  {k:<11} {v}" for k, v in CONTROLLERS.items())

_EPILOG = f"""\
each run reports: balanced (never |tilt| > pi/2), settled (tilt, position, yaw inside the
2 % band at the end), IAE per state, peak torque, saturation count, time of the fall.
A run succeeds when it is balanced and settled. The summary gives the success probability
with Wilson and Clopper-Pearson 95 % intervals, metric quantiles and the worst runs, each with
the command that re-runs it alone and a 'twmr hil --sample ... --record worst/run-K.mcap'
command that replays it through the firmware and records it (MCAP, for Foxglove / PlotJuggler);
once that recording exists, summary.json links it ('recording'; '--resume' on the finished job
rewrites the summary without recomputing).

engine: Dask. By default an embedded LocalCluster of --workers processes; --scheduler
tcp://HOST:PORT runs the same job on an existing cluster ('dask scheduler' and
'dask worker tcp://HOST:PORT' started where twmr is installed). Runs go in batches of --batch
per task; each finished batch is stored in --out at once, a killed worker's tasks are re-run,
and --resume skips the batches already stored (same job only).

output (in --out, default out/montecarlo/SCENARIO): results.csv, summary.json, worst/run-K.toml
(and worst/run-K.mcap from its HIL replay), figures/histograms.png, figures/parameters_vs_failure.png.

uncertainty file: default {DEFAULT_UNCERTAINTY_PATH.name} (design/uncertainty.toml documents the format).

examples:
  twmr montecarlo case3-matched -n 1000                       # ~4 s of CPU per 1000 runs of 15 s
  twmr montecarlo case3-matched -n 100000 --scheduler tcp://10.0.0.5:8786 --batch 2000
  twmr montecarlo case3-matched -n 1000 --run-index 17        # re-run one sample alone
  twmr hil case3-matched --sample out/montecarlo/case3-matched/worst/run-17.toml
      --record out/montecarlo/case3-matched/worst/run-17.mcap  # (one line) through the firmware, recorded
exit codes: 0 done (failing runs are results), 2 bad input, 4 cluster unreachable
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "montecarlo",
        help="Monte Carlo robustness: success probability under sampled uncertainty (Dask, batch twin)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name: " + ", ".join(SCENARIOS))
    p.add_argument("-n", "--runs", default="1000", metavar="N", help="number of runs (default %(default)s)")
    p.add_argument(
        "--uncertainty", default=None, metavar="F.toml", help="uncertainty file (default: design/uncertainty.toml)"
    )
    p.add_argument("--design", default=None, metavar="FILE.toml", help="design file (default: design/default.toml)")
    p.add_argument("--seed", default="0", metavar="S", help="seed: run k draws from (S, k) (default %(default)s)")
    p.add_argument("--controller", default="twin", metavar="NAME", help="twin (default), float or continuous")
    p.add_argument("--duration", default=None, metavar="S", help="override the scenario's duration, s")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    p.add_argument("--workers", default="2", metavar="W", help="LocalCluster worker processes (default %(default)s)")
    p.add_argument(
        "--batch",
        default="auto",
        metavar="B",
        help="runs per Dask task (default auto: N / (4 workers), between 50 and 2500)",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default out/montecarlo/SCENARIO)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the summary")
    p.add_argument("--resume", action="store_true", help="skip the batches already stored in --out (same job)")
    p.add_argument("--no-plots", action="store_true", help="do not draw the figures")
    p.add_argument("--run-index", default=None, metavar="K", help="compute run K alone (no cluster) and print its row")
    p.set_defaults(func=run)


def _int(option: str, text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise UsageError(f"{option}: expected a whole number, got {text!r}") from None
    if v < lo:
        raise UsageError(f"{option} must be >= {lo}, got {v}")
    return v


def auto_batch(n: int, workers: int) -> int:
    """Runs per task: about four tasks per worker, 50..2500 runs each (numpy is efficient from ~1000)."""
    return max(1, min(n, max(50, min(2500, -(-n // (4 * workers))))))


def _argv(args: argparse.Namespace, duration: float | None) -> dict[str, object]:
    return {
        "scenario": args.scenario,
        "seed": int(args.seed),
        "controller": args.controller,
        "uncertainty": args.uncertainty,
        "design": args.design,
        "duration": duration,
    }


def run(args: argparse.Namespace) -> int:
    # Every input is validated here, before a cluster starts.
    if args.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}")
    if args.controller not in CONTROLLERS:
        raise UsageError(f"--controller: unknown {args.controller!r}; known: {', '.join(CONTROLLERS)}")
    n = _int("-n", args.runs, 1)
    seed = _int("--seed", args.seed, 0)
    workers = _int("--workers", args.workers, 1)
    batch = auto_batch(n, workers) if args.batch == "auto" else _int("--batch", args.batch, 1)
    duration = None
    if args.duration is not None:
        try:
            duration = float(args.duration)
        except ValueError:
            raise UsageError(f"--duration: expected seconds, got {args.duration!r}") from None
        if not duration > 0 or duration != duration or duration == float("inf"):
            raise UsageError(f"--duration must be positive and finite, got {args.duration}")
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    spec = McSpec(
        args.scenario,
        load_design(args.design),
        load_uncertainty(args.uncertainty),
        seed=seed,
        controller=args.controller,
        duration_s=duration,
    )
    validate(spec)
    out = Path(args.out) if args.out else Path("out") / "montecarlo" / args.scenario
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    argv = _argv(args, duration)

    if args.run_index is not None:
        from twmr.report.mcjob import rerun_command, row_of, sample_toml

        k = _int("--run-index", args.run_index, 0)
        table = simulate_runs(spec, [k])
        row = row_of(table, k)
        out.mkdir(parents=True, exist_ok=True)
        sp = out / f"run-{k}.toml"
        sp.write_text(sample_toml(spec, row))
        from twmr.report.mcjob import hil_command, recording_link

        doc: dict[str, Any] = {
            "run": row,
            "rerun": rerun_command(argv, k),
            "hil": hil_command(argv, sp),
            "sample_file": str(sp),
            "recording": recording_link(sp),
        }
        if args.json:
            print(json.dumps(doc, indent=1))
        else:
            print(_row_text(row))
            print(f"sample: {sp}\nfirmware: {doc['hil']}")
            if doc["recording"]:
                print(f"recording: {doc['recording']}")
        return 0

    from twmr.report.mcjob import run_job, write_outputs

    res = run_job(
        spec,
        n,
        batch=batch,
        workers=workers,
        scheduler=args.scheduler,
        out=out,
        resume=args.resume,
        progress=sys.stderr.isatty() and not args.json,
    )
    doc = write_outputs(res, spec, out, argv, plots=not args.no_plots)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    s = res.summary
    lo, hi = s["wilson_95"]
    st = res.stats
    print(
        f"{spec.scenario}, controller {spec.controller}, {s['runs']} runs (seed {seed}, "
        f"{spec.uncertainty.source}): success {s['successes']}/{s['runs']} = {100 * s['success_probability']:.2f} % "
        f"(95 % Wilson {100 * lo:.2f}-{100 * hi:.2f} %); balanced {s['balanced']}, settled {s['settled']}"
    )
    q = s["quantiles"]
    for m in ("iae_sum", "peak_torque_nm", "saturation_count"):
        if q[m].get("count"):
            print(f"  {m:<17} p5 {q[m]['p5']:.4g}  p50 {q[m]['p50']:.4g}  p95 {q[m]['p95']:.4g}  max {q[m]['max']:.4g}")
    rate = f", {st['runs_per_s']:.0f} runs/s" if st.get("runs_per_s") else ""
    print(
        f"engine: {st['scheduler']}, {st['workers']} worker(s), {st['batches']} batches of {st['batch']}, "
        f"{st['computed']} computed, {st['resumed']} resumed, {st['wall_s']:.1f} s{rate}"
    )
    print("worst runs:")
    worst: list[dict[str, Any]] = doc["summary"]["worst"]
    for w in worst:
        what = f"fell at {w['t_fail_s']:.3f} s" if not w["balanced"] else "not settled" if not w["settled"] else "ok"
        print(f"  run {w['run']}: {what}, IAE {w['iae_sum']:.4g}\n    {w['rerun']}\n    {w['hil']}")
        if w["recording"]:
            print(f"    recording: {w['recording']}")
    print(f"results: {out / 'results.csv'}, {out / 'summary.json'}")
    return 0


def _row_text(row: dict[str, object]) -> str:
    return "\n".join(f"{k:<24} {v}" for k, v in row.items())
