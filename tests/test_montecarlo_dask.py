"""Monte Carlo on a real ``distributed`` cluster: a scheduler and two workers on loopback, one killed mid-job.

The result must equal the embedded LocalCluster's on the same seed, run for run. Marker ``dask``: CI sets
TWMR_REQUIRE_MARKERS to include it, so a missing ``dask`` command fails instead of skipping.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.report.mcjob import run_job
from twmr.report.montecarlo import RESULT_COLUMNS, McSpec
from twmr.sim.uncertainty import load_uncertainty

pytestmark = pytest.mark.dask

N_RUNS = 24
SPEC = McSpec("case3-matched", load_design(), load_uncertainty(), seed=11, duration_s=2.0)


def _dask_cli() -> str:
    exe = Path(sys.executable).with_name("dask")
    if exe.exists():
        return str(exe)
    found = shutil.which("dask")
    if found is None:
        pytest.skip("the 'dask' command (package distributed) is not installed")
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as f:
        return subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=30)


def _tables_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for c in RESULT_COLUMNS:
        assert np.array_equal(a[c], b[c], equal_nan=True), f"column {c} differs"


def test_killed_worker_loses_no_results_and_the_cluster_equals_the_local_cluster(tmp_path: Path) -> None:
    from distributed import Client

    dask = _dask_cli()
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(
            _start(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                tmp_path / "scheduler.log",
            )
        )
        for name in ("w1", "w2"):
            procs.append(
                _start(
                    [
                        dask,
                        "worker",
                        address,
                        "--nthreads",
                        "1",
                        "--no-nanny",
                        "--no-dashboard",
                        "--name",
                        name,
                        "--host",
                        "127.0.0.1",
                    ],
                    tmp_path / f"{name}.log",
                )
            )
        with Client(address, timeout="60s") as probe:
            probe.wait_for_workers(2, timeout=120)
            workers = {info["name"]: (addr, info) for addr, info in probe.scheduler_info()["workers"].items()}
            assert set(workers) == {"w1", "w2"}
            victim = procs[1]  # worker w1
            killed: list[float] = []

            def kill_after_first_batch(start: int, stop: int) -> None:
                if killed:
                    return
                # Kill w1 while it is working on a batch (wait until it has one), so its task must be re-run.
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    processing = probe.processing()
                    if processing.get(workers["w1"][0]):
                        break
                    time.sleep(0.05)
                os.killpg(victim.pid, signal.SIGKILL)
                victim.wait(timeout=30)
                killed.append(time.monotonic())

            out = tmp_path / "cluster"
            res = run_job(SPEC, N_RUNS, batch=3, client=probe, out=out, progress=False,
                          on_batch=kill_after_first_batch)  # fmt: skip
            assert killed, "the worker was never killed"
            assert victim.returncode == -signal.SIGKILL
            assert len(probe.scheduler_info()["workers"]) == 1
        assert res.stats["computed"] == N_RUNS
        assert res.table["run"].tolist() == list(range(N_RUNS))
        assert len(list((out / "batches").glob("runs-*.npz"))) == 8
    finally:
        for p in reversed(procs):
            _stop(p)

    local = run_job(SPEC, N_RUNS, batch=5, workers=2, progress=False)
    _tables_equal(res.table, local.table)
    assert local.summary == res.summary
    # The outcome varies between runs (the comparison is not vacuous).
    assert np.ptp(local.table["iae_sum"]) > 0


def test_resume_skips_the_stored_batches(tmp_path: Path) -> None:
    out = tmp_path / "mc"
    spec = McSpec("case3-matched", load_design(), load_uncertainty(), seed=2, duration_s=0.5)
    first = run_job(spec, 6, batch=2, workers=0, out=out, progress=False)
    (out / "batches" / "runs-000000002-000000004.npz").unlink()
    again = run_job(spec, 6, batch=2, workers=0, out=out, resume=True, progress=False)
    assert again.stats["computed"] == 2 and again.stats["resumed"] == 4
    _tables_equal(first.table, again.table)
