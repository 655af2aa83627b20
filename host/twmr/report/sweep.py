"""Sweep machinery: many independent simulation jobs on the Dask engine, a progress bar, an on-disk resumable cache.

A ``Job`` is a JSON-able description (``kind`` plus ``params``) of one run;
its cache key is the SHA-256 of that description together with a
fingerprint of the code that computes it, so a changed design, scenario,
sample time or simulator source never reuses a stale result. ``run_jobs``
looks every job up in the ``Cache`` first, runs the missing ones on the Dask
engine of ``twmr.report.engine`` (a LocalCluster, or an existing scheduler; inline
for one worker) and
stores each result the moment it arrives, atomically (temp file plus
``os.replace``): an interrupted sweep resumes where it stopped.

A job's result is a ``Outcome``: a JSON-able ``data`` dict (status, metrics,
...) and optional numpy ``arrays`` (trajectories), stored as
``<key>.json`` and ``<key>.npz``.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from twmr.errors import UsageError

#: Bumped when the cache layout changes.
CACHE_FORMAT = 1


def canonical_json(value: Any) -> str:
    """Sorted, compact JSON (the hashed text); floats keep their full ``repr`` precision."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True, default=_jsonable)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    if isinstance(value, complex):
        return [value.real, value.imag]
    raise TypeError(f"not JSON-able: {type(value).__name__}")


@dataclass(frozen=True)
class Job:
    """One run: ``kind`` names the runner, ``params`` (JSON-able) say everything that determines its result."""

    kind: str
    params: dict[str, Any]
    #: Rough relative cost (longest jobs are started first for a better load balance).
    cost: float = 1.0
    #: A short human label (progress bar, error messages).
    label: str = ""

    def key(self, fingerprint: str = "") -> str:
        """SHA-256 of the job description and the code fingerprint."""
        text = canonical_json({"format": CACHE_FORMAT, "kind": self.kind, "params": self.params, "code": fingerprint})
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Outcome:
    """A job's result: JSON-able ``data`` and named numpy ``arrays``; ``cached`` says where it came from."""

    data: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    cached: bool = False


def source_fingerprint(paths: Sequence[Path]) -> str:
    """SHA-256 over the bytes of the given source files (the code a cached result depends on)."""
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        h.update(b"\0")
        h.update(p.read_bytes() if p.exists() else b"<missing>")
        h.update(b"\0")
    return h.hexdigest()


class Cache:
    """Results on disk under ``root``: ``<key[:2]>/<key>.json`` (+ ``.npz``), written atomically."""

    def __init__(self, root: Path) -> None:
        if root.exists() and not root.is_dir():
            raise UsageError(f"cache folder {str(root)!r} exists and is not a folder")
        self.root = root

    def _paths(self, key: str) -> tuple[Path, Path]:
        d = self.root / key[:2]
        return d / f"{key}.json", d / f"{key}.npz"

    def get(self, key: str) -> Outcome | None:
        """The stored outcome, or None (also for a damaged entry, which is then recomputed)."""
        jp, npz = self._paths(key)
        try:
            data = json.loads(jp.read_text())
        except (OSError, ValueError):
            return None
        arrays: dict[str, np.ndarray] = {}
        if data.pop("_has_arrays", False):
            try:
                with np.load(npz, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except (OSError, ValueError, KeyError):
                return None
        return Outcome(data, arrays, cached=True)

    def put(self, key: str, outcome: Outcome) -> None:
        """Store ``outcome`` (arrays first, then the JSON that marks the entry complete)."""
        jp, npz = self._paths(key)
        jp.parent.mkdir(parents=True, exist_ok=True)
        if outcome.arrays:
            fd, tmp = tempfile.mkstemp(dir=jp.parent, suffix=".npz.tmp")
            with os.fdopen(fd, "wb") as f:  # (numpy's stub types the **arrays of savez as bool)
                np.savez_compressed(f, **outcome.arrays)  # type: ignore[arg-type]
            os.replace(tmp, npz)
        payload = dict(outcome.data)
        payload["_has_arrays"] = bool(outcome.arrays)
        fd, tmp = tempfile.mkstemp(dir=jp.parent, suffix=".json.tmp")
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(payload, allow_nan=True, default=_jsonable))
        os.replace(tmp, jp)


@dataclass
class SweepStats:
    """How a ``run_jobs`` call went: jobs asked for, found in the cache, computed."""

    total: int = 0
    cached: int = 0
    computed: int = 0

    def add(self, other: SweepStats) -> None:
        """Accumulate another call's numbers."""
        self.total += other.total
        self.cached += other.cached
        self.computed += other.computed


Runner = Callable[[Job], Outcome]


def _call(runner: Runner, job: Job) -> Outcome:
    return runner(job)


def run_jobs(
    runner: Runner,
    jobs: Sequence[Job],
    *,
    workers: int = 1,
    cache: Cache | None = None,
    fingerprint: str = "",
    progress: bool | None = None,
    desc: str = "runs",
    scheduler: str | None = None,
) -> tuple[list[Outcome], SweepStats]:
    """Outcomes of ``jobs`` in order: cached ones read back, the rest computed on ``workers`` processes.

    Parameters
    ----------
    runner : a module-level (picklable) function ``Job -> Outcome``; it must turn expected failures
        into an outcome (status "unstable", ...) rather than raise.
    jobs : the jobs; duplicates (same key) are computed once.
    workers : Dask worker processes of the embedded LocalCluster (``twmr.report.engine``); 1 runs inline here.
    cache : where results are looked up and stored; None computes everything and stores nothing.
    fingerprint : the code fingerprint mixed into every key.
    progress : show a tqdm bar on stderr; None shows it when stderr is a terminal.
    desc : the bar's label.
    scheduler : an existing Dask scheduler (``tcp://HOST:PORT``) instead of the LocalCluster.
    """
    keys = [j.key(fingerprint) for j in jobs]
    results: dict[str, Outcome] = {}
    stats = SweepStats(total=len(jobs))
    todo: dict[str, Job] = {}
    for key, job in zip(keys, jobs, strict=True):
        if key in results or key in todo:
            continue
        hit = cache.get(key) if cache is not None else None
        if hit is not None:
            results[key] = hit
        else:
            todo[key] = job
    stats.cached = sum(1 for k in keys if k in results)
    stats.computed = len(todo)
    show = sys.stderr.isatty() if progress is None else progress
    order = sorted(todo, key=lambda k: -todo[k].cost)
    with tqdm(total=len(order), desc=desc, unit="run", disable=not show or not order, file=sys.stderr) as bar:

        def done(key: str, out: Outcome) -> None:
            results[key] = out
            if cache is not None:
                cache.put(key, out)
            bar.update(1)

        if scheduler is None and (workers <= 1 or len(order) <= 1):
            for key in order:
                done(key, runner(todo[key]))
        else:
            _run_pool(runner, todo, order, workers, done, scheduler)
    return [results[k] for k in keys], stats


def _run_pool(
    runner: Runner,
    todo: dict[str, Job],
    order: list[str],
    workers: int,
    done: Callable[[str, Outcome], None],
    scheduler: str | None = None,
) -> None:
    """Run ``order`` on the Dask engine (``twmr.report.engine``: a LocalCluster of ``workers`` or ``scheduler``).

    Each result is stored the moment it arrives; on Ctrl-C what has not finished is cancelled and the
    exception re-raised, so a rerun resumes from the cache.
    """
    from twmr.report.engine import dask_client, run_tasks

    with dask_client(scheduler, workers) as client:
        run_tasks(client, _call, [(runner, todo[k]) for k in order], lambda i, out: done(order[i], out),
                  desc="sweep", unit="run", progress=False)  # fmt: skip
