"""Monte Carlo throughput: 10^4 runs of a 10 s scenario with the batch twin, 1 and 2 Dask workers, vs the scalar twin.

Prints, in one run on this machine (with its load average, since other jobs share the cores):

* the scalar path (``twmr.sim.sampled.simulate_sampled`` + ``twmr.mirror.twin.TwinController``, one run at a time):
  seconds per run, and the 10^4-run time that implies;
* the batch path inline (one process, one batch): runs/s and the speed-up over the scalar path;
* the controller alone: batch twin vs scalar twin per run-step;
* ``twmr.report.mcjob.run_job`` on an embedded LocalCluster with 1 worker and with 2 workers: runs/s
  (compute only, cluster start-up reported separately), and the wall time of 10^4 runs with 2.

Usage: .venv/bin/python bench/bench_montecarlo.py [--runs 10000] [--batch 2500] [--scenario case2-matched]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.batchtwin import BatchTwin
from twmr.mirror.twin import OismcOutput, OismcState, TwinController, step
from twmr.report.mcjob import run_job
from twmr.report.montecarlo import McSpec, simulate_runs
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.sensors import RawInput
from twmr.sim.uncertainty import load_uncertainty


def load() -> str:
    """The 1/5/15-minute load averages and the core count."""
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--batch", type=int, default=2500)
    ap.add_argument("--scenario", default="case2-matched")
    ap.add_argument("--scalar-runs", type=int, default=5)
    ap.add_argument("--no-cluster", action="store_true", help="skip the LocalCluster measurements")
    a = ap.parse_args()
    print(f"# bench_montecarlo: {a.runs} runs of {a.scenario}, batch {a.batch} ({load()})")
    df = load_design()
    spec = McSpec(a.scenario, df, load_uncertainty(), seed=0)
    sc = spec.scen()
    rd = spec.run_design()
    steps = spec.steps()
    print(f"scenario {a.scenario}: {sc.duration_s:g} s, Ts {rd.ts_s * 1e3:g} ms, {steps} samples per run")

    # 1. the scalar path (the baseline), nominal plant: one run at a time
    fx = fixed_point_design(rd)
    pl = make_plant(rd.plant)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(a.scalar_runs):
        simulate_sampled(pl, sc, TwinController(fx), rd.ts_s)
    scalar_s = (time.perf_counter() - t0) / a.scalar_runs
    scalar_cpu = (time.process_time() - c0) / a.scalar_runs
    print(
        f"scalar twin + scalar plant: {scalar_s:.3f} s/run wall, {scalar_cpu:.3f} s/run CPU "
        f"-> 10^4 runs would take {scalar_s * 1e4 / 60:.1f} min"
    )

    # 2. the batch path inline: one batch in this process
    t0, c0 = time.perf_counter(), time.process_time()
    simulate_runs(spec, np.arange(a.batch))
    batch_s = (time.perf_counter() - t0) / a.batch
    batch_cpu = (time.process_time() - c0) / a.batch
    print(
        f"batch twin + batch plant, inline, B = {a.batch}: {1 / batch_s:.0f} runs/s wall "
        f"({batch_s * 1e3:.2f} ms/run wall, {batch_cpu * 1e3:.2f} ms/run CPU), speed-up over scalar "
        f"{scalar_s / batch_s:.0f}x wall, {scalar_cpu / batch_cpu:.0f}x CPU"
    )
    print(
        f"projection from CPU time (an idle 2-core machine, 2 workers): 10^4 runs in "
        f"{1e4 * batch_cpu / 2:.0f} s + cluster start-up"
    )

    # 3. the controller alone
    rng = np.random.default_rng(1)
    raw = (rng.uniform(-1, 1, (a.batch, 9)) * np.array([3000, 3000, 300, 9e4, 9e4, 900, 900, 0, 0])).astype(np.int64)
    bt = BatchTwin(fx, a.batch)
    reps = 50
    t0 = time.perf_counter()
    for _ in range(reps):
        bt.step(raw)
    batch_step = (time.perf_counter() - t0) / (reps * a.batch)
    st, out = OismcState(), OismcOutput()
    rows = [RawInput(*r) for r in raw[:2000].tolist()]
    t0 = time.perf_counter()
    for r in rows:
        step(fx.config, st, r, out)
    scalar_step = (time.perf_counter() - t0) / len(rows)
    print(
        f"controller alone: scalar twin {scalar_step * 1e6:.1f} us/step, batch twin {batch_step * 1e9:.0f} ns/run-step "
        f"-> {scalar_step / batch_step:.0f}x"
    )

    # 4. Dask LocalCluster, 1 and 2 workers
    for workers, n in () if a.no_cluster else ((1, min(a.runs, 2 * a.batch)), (2, a.runs)):
        t_all = time.perf_counter()
        res = run_job(spec, n, batch=a.batch, workers=workers, progress=False)
        wall = time.perf_counter() - t_all
        st_ = res.stats
        print(
            f"LocalCluster {workers} worker(s): {n} runs in {wall:.1f} s wall "
            f"({st_['wall_s']:.1f} s from cluster start to the last batch), {n / wall:.0f} runs/s; "
            f"success {res.summary['successes']}/{n} ({load()})"
        )
    print(f"# done ({load()})")


if __name__ == "__main__":
    main()
