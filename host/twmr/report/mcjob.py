"""A Monte Carlo job on the Dask engine: batches of runs, resumable on disk, and its outputs.

``run_job(spec, n, ...)`` splits runs 0..N-1 into batches of B consecutive
indices (one Dask task each: scheduling overhead stays small), stores every
finished batch the moment it arrives as ``OUT/batches/runs-START-STOP.npz``
(atomically) next to ``OUT/job.json`` (the job's identity), and with
``resume`` skips the batches already there when the identity matches. The
results do not depend on the batch size, the worker count or a re-run (see
``twmr.report.montecarlo``), so a resumed or re-scheduled job gives the same table.

Outputs (``write_outputs``): ``results.csv`` (one row per run: the sampled
values and the metrics), ``summary.json`` (success probability and
intervals, quantiles, the worst runs each with the command that re-runs it
alone, the ``twmr hil`` command that replays it through the firmware and
records it to ``worst/run-K.mcap``, and that recording once it exists),
``worst/run-K.toml`` (the sample as a plant/disturbance/sensor override that
``twmr hil --sample`` reads) and ``figures/`` (metric histograms, each
sampled quantity against success).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twmr.errors import UsageError
from twmr.report.engine import dask_client, n_workers, run_tasks
from twmr.report.montecarlo import RESULT_COLUMNS, McSpec, concat, simulate_runs, summarise
from twmr.report.recordings import holds_run
from twmr.sim.plant import plant as make_plant
from twmr.sim.uncertainty import COLUMNS

JOB_FORMAT = 1


def batch_task(spec: McSpec, start: int, stop: int) -> dict[str, np.ndarray]:
    """The Dask task: runs start..stop-1."""
    return simulate_runs(spec, np.arange(start, stop))


@dataclass
class JobResult:
    """A finished job: the table (every run), its summary and how it ran."""

    table: dict[str, np.ndarray]
    summary: dict[str, Any]
    stats: dict[str, Any] = field(default_factory=dict)


def batches(n: int, b: int) -> list[tuple[int, int]]:
    """[start, stop) ranges of B consecutive runs covering 0..n-1."""
    return [(s, min(s + b, n)) for s in range(0, n, b)]


def _batch_path(out: Path, start: int, stop: int) -> Path:
    return out / "batches" / f"runs-{start:09d}-{stop:09d}.npz"


def _save_batch(path: Path, data: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **data)  # type: ignore[arg-type]
    os.replace(tmp, path)


def _load_batch(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None
    return data if set(RESULT_COLUMNS) <= set(data) else None


def _identity(spec: McSpec, batch: int) -> dict[str, Any]:
    return {"format": JOB_FORMAT, **spec.identity(), "batch": batch}


def prepare_out(out: Path, spec: McSpec, batch: int, resume: bool) -> dict[tuple[int, int], Path]:
    """Check/create the out folder; the finished batch files a resumed job may reuse."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    ident = _identity(spec, batch)
    job = out / "job.json"
    done: dict[tuple[int, int], Path] = {}
    if resume and job.exists():
        try:
            old = json.loads(job.read_text())
        except ValueError:
            old = None
        if old != json.loads(json.dumps(ident)):
            raise UsageError(
                f"--resume: {job} describes a different job (scenario, design, uncertainty, seed, controller, "
                "duration or batch size differ); use another --out or drop --resume"
            )
        for p in sorted((out / "batches").glob("runs-*-*.npz")):
            a, b = p.stem.split("-")[1:]
            done[(int(a), int(b))] = p
    else:
        for p in (out / "batches").glob("runs-*") if (out / "batches").is_dir() else []:
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    job.write_text(json.dumps(ident, indent=1))
    return done


def run_job(
    spec: McSpec,
    n: int,
    *,
    batch: int = 1000,
    workers: int = 2,
    scheduler: str | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: bool | None = None,
    on_batch: Callable[[int, int], None] | None = None,
    client: Any | None = None,
) -> JobResult:
    """N runs of ``spec`` in batches on Dask (LocalCluster of ``workers``, or ``scheduler``).

    ``workers=0`` computes the batches inline in this process (no cluster); ``client`` runs on an already
    connected ``distributed.Client`` (one client per process: a second one to the same scheduler from the
    same thread can confuse the event loops).
    ``on_batch(start, stop)`` is called after each computed batch is stored (progress hooks, tests).
    """
    if n < 1:
        raise UsageError(f"-n must be >= 1, got {n}")
    if batch < 1:
        raise UsageError(f"--batch must be >= 1, got {batch}")
    plan = batches(n, batch)
    done = prepare_out(out, spec, batch, resume) if out is not None else {}
    parts: dict[int, dict[str, np.ndarray]] = {}
    for i, rng in enumerate(plan):
        if rng in done:
            data = _load_batch(done[rng])
            if data is not None:
                parts[i] = data
    todo = [i for i in range(len(plan)) if i not in parts]
    t0 = time.perf_counter()
    used_workers = 0

    def store(j: int, data: dict[str, np.ndarray]) -> None:
        i = todo[j]
        parts[i] = data
        if out is not None:
            _save_batch(_batch_path(out, *plan[i]), data)
        if on_batch is not None:
            on_batch(*plan[i])

    items = [(spec, *plan[i]) for i in todo]
    weights = [plan[i][1] - plan[i][0] for i in todo]
    initial = n - sum(weights)
    if todo and client is None and scheduler is None and workers == 0:  # inline, no cluster (tests, debugging)
        for j, args in enumerate(items):
            store(j, batch_task(*args))
    elif todo and client is not None:
        used_workers = n_workers(client)
        run_tasks(client, batch_task, items, store, desc="montecarlo", unit="run", weights=weights,
                  progress=progress, total=n, initial=initial)  # fmt: skip
    elif todo:
        with dask_client(scheduler, workers) as c:
            used_workers = n_workers(c)
            run_tasks(
                c,
                batch_task,
                items,
                store,
                desc="montecarlo",
                unit="run",
                weights=weights,
                progress=progress,
                total=n,
                initial=initial,
            )
    wall = time.perf_counter() - t0
    table = concat([parts[i] for i in range(len(plan))])
    computed = sum(plan[i][1] - plan[i][0] for i in todo)
    stats = {
        "runs": n,
        "computed": computed,
        "resumed": n - computed,
        "batches": len(plan),
        "batch": batch,
        "workers": used_workers,
        "scheduler": scheduler or (str(client.scheduler.address) if client is not None else "LocalCluster"),
        "wall_s": wall,
        "runs_per_s": computed / wall if computed and wall > 0 else None,
    }
    return JobResult(table, summarise(table), stats)


# -------------------------------------------------------------------------------- re-running ----
def rerun_command(argv: dict[str, Any], run: int) -> str:
    """The ``twmr montecarlo`` command that recomputes run ``run`` alone."""
    parts = ["twmr", "montecarlo", argv["scenario"], "--seed", str(argv["seed"]), "--controller", argv["controller"]]
    if argv.get("uncertainty"):
        parts += ["--uncertainty", str(argv["uncertainty"])]
    if argv.get("design"):
        parts += ["--design", str(argv["design"])]
    if argv.get("duration") is not None:
        parts += ["--duration", f"{argv['duration']:g}"]
    parts += ["--run-index", str(run)]
    return shlex.join(parts)


def recording_of(sample_path: Path) -> Path:
    """Where the HIL replay of a sample records its run: ``run-K.mcap`` beside ``run-K.toml``."""
    return sample_path.with_suffix(".mcap")


def hil_command(argv: dict[str, Any], sample_path: Path) -> str:
    """The ``twmr hil`` command that replays a sample through the firmware and records it (``recording_of``)."""
    parts = ["twmr", "hil", argv["scenario"], "--sample", str(sample_path)]
    if argv.get("design"):
        parts += ["--design", str(argv["design"])]
    if argv.get("duration") is not None:
        parts += ["--duration", f"{argv['duration']:g}"]
    parts += ["--record", str(recording_of(sample_path))]
    return shlex.join(parts)


def recording_link(sample_path: Path) -> str | None:
    """The recording of a sample's HIL replay when one has been made (it holds a step), else None."""
    rec = recording_of(sample_path)
    return str(rec) if holds_run(rec) else None


def sample_toml(spec: McSpec, row: dict[str, Any]) -> str:
    """Run ``row``'s sample as the override file ``twmr hil --sample`` reads (``twmr.sim.mcsample``)."""
    from twmr.sim.batchplant import split_disturbance

    df = spec.run_design()
    nom = make_plant(df.plant).params
    sc = spec.scen()
    sin, _ = split_disturbance(sc.disturbances)
    amp_d = spec.uncertainty.dists["disturbance.matched_amplitude_nm"]
    own = amp_d.kind == "fixed" and math.isnan(amp_d.a)
    dphi = float(row["matched_phase_rad"])
    if sin is not None:
        al = sin.amp_left if own else float(row["matched_amplitude_nm"])
        ar = sin.amp_right if own else float(row["matched_amplitude_nm"])
        pl, pr, om = sin.phase_left + dphi, sin.phase_right + dphi, sin.omega_rps
    else:
        al = ar = float(row["matched_amplitude_nm"])
        pl, pr, om = 0.0 + dphi, -math.pi / 2 + dphi, 1.0
    lines = [
        f"# twmr montecarlo sample: run {int(row['run'])} of seed {spec.seed}, scenario {spec.scenario},",
        f"# uncertainty {spec.uncertainty.source}, controller {spec.controller}.",
        f"# Replay through the firmware: twmr hil {spec.scenario} --sample THIS_FILE",
        "[sample]",
        f'scenario = "{spec.scenario}"',
        f"seed = {spec.seed}",
        f"run = {int(row['run'])}",
        "",
        "[plant]",
        f'preset = "{df.plant}"',
        *(
            f"{name} = {getattr(nom, name) * float(row[f'{k}_factor'])!r}"
            for name, k in (("mw_kg", "mw"), ("mb_kg", "mb"), ("r_m", "r"), ("l_m", "l"), ("d_m", "d"))
        ),
        f"g_mps2 = {nom.g_mps2!r}",
        "",
        "[disturbance]  # the scenario's matched sinusoid, replaced",
        f"amp_left_nm = {al!r}",
        f"amp_right_nm = {ar!r}",
        f"phase_left_rad = {pl!r}",
        f"phase_right_rad = {pr!r}",
        f"omega_rps = {om!r}",
        "",
        "[sensors]  # biases are replayed; noise is not (the HIL has no sensor noise)",
        *(f"{k} = {float(row[k])!r}" for k in COLUMNS if k.endswith(("_bias_rad", "_bias_radps"))),
        *(f"{k} = {float(row[k])!r}" for k in COLUMNS if k.endswith(("_noise_rad", "_noise_radps"))),
        "",
        "[timing]  # not replayed: in lockstep the firmware's torque acts in the same period",
        f"delay_periods = {int(row['delay_periods'])}",
        "",
    ]
    return "\n".join(lines)


def row_of(table: dict[str, np.ndarray], run: int) -> dict[str, Any]:
    """One run's row as plain Python values."""
    idx = int(np.nonzero(table["run"] == run)[0][0])
    out: dict[str, Any] = {}
    for c in RESULT_COLUMNS:
        v = table[c][idx]
        out[c] = bool(v) if v.dtype == bool else int(v) if np.issubdtype(v.dtype, np.integer) else float(v)
    return out


# ----------------------------------------------------------------------------------- outputs ----
def write_csv(table: dict[str, np.ndarray], path: Path) -> None:
    """results.csv: one row per run, ``RESULT_COLUMNS``."""
    n = int(table["run"].shape[0])
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RESULT_COLUMNS)
        cols = [table[c] for c in RESULT_COLUMNS]
        for i in range(n):
            w.writerow([_fmt(c[i]) for c in cols])


def _fmt(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    f = float(v)
    return "" if math.isnan(f) else repr(f)


def write_plots(table: dict[str, np.ndarray], fig_dir: Path, title: str) -> list[Path]:
    """Metric histograms and each sampled quantity against success (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    files = []
    ok = table["success"].astype(bool)
    metrics = ("iae_sum", "peak_torque_nm", "saturation_count", "settle_position_s", "settle_yaw_s", "t_fail_s")
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, m in zip(axes.flat, metrics, strict=True):
        v = table[m].astype(float)
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=50, color="tab:blue")
        ax.set_title(f"{m} ({v.size} runs)")
        ax.set_ylabel("runs")
    fig.suptitle(title)
    fig.tight_layout()
    p = fig_dir / "histograms.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p)
    varying = [c for c in COLUMNS if np.ptp(table[c]) > 0]
    if varying:
        cols = 4
        rows = math.ceil(len(varying) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
        for ax, c in zip(axes.flat, varying, strict=False):
            x = table[c].astype(float)
            y = table["iae_sum"]
            ax.scatter(x[ok], y[ok], s=3, c="tab:green", label="success", alpha=0.5)
            ax.scatter(x[~ok], y[~ok], s=5, c="tab:red", label="failure", alpha=0.7)
            ax.set_xlabel(c)
            ax.set_ylabel("IAE sum")
            edges = np.quantile(x, np.linspace(0, 1, 11))
            bins = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 9)
            rate = [float((~ok[bins == i]).mean()) if np.any(bins == i) else np.nan for i in range(10)]
            ax2 = ax.twinx()
            ax2.plot(0.5 * (edges[:-1] + edges[1:]), rate, "k.-", lw=1)
            ax2.set_ylim(0, 1)
            ax2.set_ylabel("failure rate (deciles)", fontsize=7)
        for ax in list(axes.flat)[len(varying) :]:
            ax.set_visible(False)
        axes.flat[0].legend(fontsize=7, loc="upper left")
        fig.suptitle(f"{title}: sampled quantity vs IAE, failures in red")
        fig.tight_layout()
        p = fig_dir / "parameters_vs_failure.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
    return files


def write_outputs(
    res: JobResult, spec: McSpec, out: Path, argv: dict[str, Any], *, plots: bool = True
) -> dict[str, Any]:
    """results.csv, summary.json, worst/run-K.toml, figures/*.png in ``out``; returns the JSON document."""
    out.mkdir(parents=True, exist_ok=True)
    write_csv(res.table, out / "results.csv")
    worst_dir = out / "worst"
    worst_dir.mkdir(exist_ok=True)
    worst = []
    for k in res.summary["worst"]:
        row = row_of(res.table, k)
        sp = worst_dir / f"run-{k}.toml"
        sp.write_text(sample_toml(spec, row))
        worst.append({**row, "rerun": rerun_command(argv, k), "hil": hil_command(argv, sp), "sample_file": str(sp),
                      "recording": recording_link(sp)})  # fmt: skip
    doc: dict[str, Any] = {
        "job": spec.identity(),
        "stats": res.stats,
        "summary": {**res.summary, "worst": worst},
        "files": {"csv": str(out / "results.csv")},
        "recordings": [{"run": w["run"], "recording": w["recording"]} for w in worst if w["recording"]],
    }
    if plots:
        title = f"{spec.scenario}, {spec.controller}, {res.stats['runs']} runs"
        doc["files"]["figures"] = [str(p) for p in write_plots(res.table, out / "figures", title)]
    (out / "summary.json").write_text(json.dumps(_finite(doc), indent=1))
    return doc


def _finite(v: Any) -> Any:
    """NaN / inf as null (strict JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v
