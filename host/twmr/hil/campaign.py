"""The fault campaign: a matrix of fault kind x rate x scenario (x Ts) over vcan, and the limits of balance.

Each cell is one lockstep HIL run (``twmr.hil.loop.run_hil`` with ``faults=``) with one fault spec,
on the sanitizer build of the firmware (a UBSan/ASan report is a finding),
and reports: frames injected, frames built to be rejected and how many were,
false accepts (0 is the requirement for corruption and masquerade), the
firmware's and the host's rejection counts, time to FAULT, whether balance
was held, max tilt, and any frame of the firmware that differs from the
model's prediction.

``search_limits`` searches, per sample time, the largest drop rate per frame
kind (``LIMIT_GROUPS``) and the largest constant delay at which the robot
still balances: a bisection over a grid of values (``DROP_GRID``,
``DELAY_LADDER_MS``), every drop rate run with several seeds (all must
balance), the seeds fanned out over ``jobs`` processes. Its cells run on the
in-process firmware core by default (``target="inproc"``,
``twmr.hil.inprocfw``: the same C core, injector, oracle and plant at host
speed; docs/faults.md says what it leaves out) or in the vcan guest
(``target="guest"``).

A design for another Ts gets its own firmware: its constants are generated
with ``twmr.fixedpoint.codegen`` into ``build/config-<hash>/`` and built with the
firmware Makefile (``twmr.hil.loop.firmware_for``), here with the ``-asan``
target too.
"""

from __future__ import annotations

import functools
import math
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twmr.control.designfile import DesignFile, load_design
from twmr.errors import HilError, UsageError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.loop import DEFAULT_FIRMWARE, REPO_ROOT, firmware_for, run_hil, scenario_design
from twmr.sim.plant import plant
from twmr.sim.scenarios import SCENARIOS, scenario

#: (kind, label, spec) of the full matrix; the rates are per targeted frame unless a time is given.
FULL_MATRIX: tuple[tuple[str, str, str], ...] = (
    ("none", "-", "drop=0"),
    ("drop", "0.5 %", "drop=0.005"),
    ("drop", "1 %", "drop=0.01"),
    ("drop", "2 %", "drop=0.02"),
    ("drop", "5 %", "drop=0.05"),
    ("burst", "10 ms", "burst=10ms@1s"),
    ("burst", "15 ms", "burst=15ms@1s"),
    ("burst", "50 ms", "burst=50ms@1s"),
    ("burst+clock", "50 ms", "burst[all]=50ms@1s"),
    ("delay", "2 ms", "delay=2ms"),
    ("delay", "5 ms", "delay=5ms"),
    ("delay", "20 ms", "delay=20ms"),
    ("jitter", "2+-2 ms", "delay=2ms~2ms"),
    ("dup", "5 %", "dup=0.05"),
    ("reorder", "5 %", "reorder=0.05"),
    ("corrupt 1 bit", "1 %", "corrupt=0.01:1bits"),
    ("corrupt 2 bits", "5 %", "corrupt=0.05:2bits"),
    ("corrupt 4 bits", "5 %", "corrupt=0.05:4bits"),
    ("corrupt+crc", "1 %", "corrupt=0.01:1bits:crc"),
    ("masq", "1 %", "masq=0.01"),
    ("masq", "5 %", "masq=0.05"),
    ("masq torque", "5 %", "masq[torque]=0.05"),
    ("flood", "2000/s", "flood=2000/s@0.5s-1s"),
    ("flood starving", "8000/s 30 ms", "flood=8000/s@1s-1.03s:0x000"),
    ("restart", "at 1 s", "restart@1s"),
    ("restart", "down 20 ms", "restart@1s+20ms"),
    ("mixed", "1 % each", "drop=0.01,dup=0.01,corrupt=0.01:2bits,masq=0.01,delay=1ms~1ms"),
    # The actuator side: the firmware's TorqueCommand frames lost, delayed or corrupted on their way to the
    # host (hold the last torque, zero it after ACTUATOR_TIMEOUT_PERIODS); see TORQUE_DIRECTION_KINDS.
    ("drop torque", "2 %", "drop[torque]=0.02"),
    ("burst torque", "50 ms", "burst[torque]=50ms@1s"),
    ("delay torque", "2 ms", "delay[torque]=2ms"),
    ("corrupt torque", "5 %", "corrupt[torque]=0.05:2bits"),
)
#: The reduced matrix CI runs in the guest (one scenario): each kind once.
QUICK_MATRIX: tuple[tuple[str, str, str], ...] = (
    ("none", "-", "drop=0"),
    ("drop", "1 %", "drop=0.01"),
    ("burst", "10 ms", "burst=10ms@0.5s"),
    ("burst", "50 ms", "burst=50ms@0.5s"),
    ("burst+clock", "50 ms", "burst[all]=50ms@0.5s"),
    ("delay", "5 ms", "delay=5ms"),
    ("jitter", "2+-2 ms", "delay=2ms~2ms"),
    ("dup", "5 %", "dup=0.05"),
    ("reorder", "5 %", "reorder=0.05"),
    ("corrupt 1 bit", "2 %", "corrupt=0.02:1bits"),
    ("corrupt 2 bits", "2 %", "corrupt=0.02:2bits"),
    ("corrupt+crc", "2 %", "corrupt=0.02:1bits:crc"),
    ("masq", "5 %", "masq=0.05"),
    ("masq torque", "5 %", "masq[torque]=0.05"),
    ("flood", "2000/s", "flood=2000/s@0.3s-0.6s"),
    ("flood starving", "8000/s 30 ms", "flood=8000/s@0.5s-0.53s:0x000"),
    ("restart", "down 20 ms", "restart@0.5s+20ms"),
    ("drop torque", "2 %", "drop[torque]=0.02"),
    ("burst torque", "50 ms", "burst[torque]=50ms@0.5s"),
    ("corrupt torque", "5 %", "corrupt[torque]=0.05:2bits"),
)
#: The reduced matrix of the odrive bus profile (in-process): our IMU Sample (E2E), the ODrives' CANSimple
#: frames (no CRC, no counter: docs/faults.md), and the firmware's Set_Input_Torque on its way to the drives.
ODRIVE_QUICK_MATRIX: tuple[tuple[str, str, str], ...] = (
    ("none", "-", "drop=0"),
    ("drop imu", "2 %", "drop[imu]=0.02"),
    ("burst imu", "50 ms", "burst[imu]=50ms@0.5s"),
    ("delay imu", "2 ms", "delay[imu]=2ms"),
    ("corrupt imu", "5 %", "corrupt[imu]=0.05:2bits"),
    ("drop encoder", "2 %", "drop[encoder]=0.02"),
    ("burst encoder", "3 periods", "burst[encoder]=15ms@0.5s"),
    ("burst encoder", "30 ms", "burst[encoder]=30ms@0.5s"),
    ("delay encoder", "2 ms", "delay[encoder]=2ms"),
    ("corrupt encoder", "5 % 1 bit", "corrupt[encoder]=0.05:1bits"),
    ("corrupt encoder", "5 % 8 bits", "corrupt[encoder]=0.05:8bits"),
    ("burst heartbeat", "2 beats", "burst[heartbeat]=250ms@0.45s"),
    ("burst heartbeat", "3 beats", "burst[heartbeat]=350ms@0.45s"),
    ("delay heartbeat", "2 ms", "delay[heartbeat]=2ms"),
    ("corrupt heartbeat", "20 % 1 bit", "corrupt[heartbeat]=0.2:1bits"),
    ("drop torque", "2 %", "drop[set_input_torque]=0.02"),
    ("burst torque", "45 ms", "burst[set_input_torque]=45ms@0.5s"),
    ("burst torque", "60 ms", "burst[set_input_torque]=60ms@0.5s"),
    ("delay torque", "2 ms", "delay[set_input_torque]=2ms"),
    ("corrupt torque", "5 % 1 bit", "corrupt[set_input_torque]=0.05:1bits"),
)
QUICK_SCENARIOS = ("case3-matched",)
FULL_SCENARIOS = ("case3-matched", "case1-tilt-position")
#: The grids the limit search bisects (ascending): drop rates per targeted frame, constant delays.
DROP_GRID = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.15, 0.2, 0.3)
DELAY_LADDER_MS = (1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0)
#: The drop-rate limit loses frames of every kind: the host's (sensors, command, SimClock: ``all``) and
#: the firmware's TorqueCommand on its way back (``torque``).
DROP_LIMIT_TARGETS = ("all", "torque")
#: (what, targets) of the drop-rate searches: every frame kind at once (the issue's target), then each
#: kind alone. HostCommand frames go out only at ENABLE / CLEAR_FAULT, so they have no rate of their own.
LIMIT_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("drop: every frame kind", DROP_LIMIT_TARGETS),
    ("drop: sensors", ("sensors",)),
    ("drop: SimClock", ("clock",)),
    ("drop: torque", ("torque",)),
)
#: Seeds of every drop-rate rung (all must balance).
LIMIT_SEEDS = (1, 2, 3, 4, 5)
#: Where the cells of a campaign run: the vcan guest (the Linux firmware, the sanitizer build) or in-process.
TARGETS = ("guest", "inproc")
#: Kinds whose false accepts must be 0 (every frame of theirs is built to be rejected).
ZERO_FALSE_ACCEPT_KINDS = ("corrupt", "masq", "dup", "flood", "mixed")


def quick_matrix(df: DesignFile) -> tuple[tuple[str, str, str], ...]:
    """The reduced matrix of ``df``'s bus profile."""
    return ODRIVE_QUICK_MATRIX if df.bus.profile == "odrive" else QUICK_MATRIX


def spec_supported(spec: str, df: DesignFile | None = None) -> str | None:
    """None if the fault-spec parser takes ``spec``, else its one-line reason.

    The torque-direction items (``drop[torque]=...`` etc.) need the injector to act on the firmware's
    frames too; a parser that rejects ``torque`` for that kind makes the campaign skip the row with the
    reason printed, instead of failing the whole campaign.
    """
    from twmr.wire.faults import FaultSpec, targets_for

    try:
        FaultSpec.parse(spec, targets_for(df.bus if df is not None else None))
    except UsageError as exc:
        return str(exc)
    return None


def runnable(matrix: Sequence[tuple[str, str, str]], skipped: Callable[[str, str], None] | None = None,
             df: DesignFile | None = None) -> list[tuple[str, str, str]]:  # fmt: skip
    """The rows of ``matrix`` whose spec parses (for ``df``'s bus profile); ``skipped(spec, reason)`` hears of
    every other."""
    out = []
    for row in matrix:
        why = spec_supported(row[2], df)
        if why is None:
            out.append(row)
        elif skipped is not None:
            skipped(row[2], why)
    return out


def drop_limit_spec(rate: float, targets: Sequence[str] = DROP_LIMIT_TARGETS) -> str:
    """The spec of one drop-rate rung: ``drop[T]=rate@1ms-`` for every target T the parser takes.

    From 1 ms on: the ENABLE that starts the run (t = 0) is not part of the experiment (a run whose ENABLE
    was dropped never starts, which is not a loss of balance).
    """
    items = [f"drop[{t}]={rate:g}@1ms-" for t in targets]
    return ",".join(i for i in items if spec_supported(i) is None)


@dataclass
class Cell:
    """One run of the matrix."""

    kind: str
    rate: str
    spec: str
    scenario: str
    ts_ms: float
    seed: int
    report: dict[str, Any] = field(default_factory=dict)
    mismatches: int = 0
    steps: int = 0
    wall_s: float = 0.0
    error: str | None = None

    def row(self) -> dict[str, object]:
        r = self.report
        inj = r.get("injector") or {}
        fw = r.get("fw_rejects") or {}
        return {
            "kind": self.kind,
            "rate": self.rate,
            "spec": self.spec,
            "scenario": self.scenario,
            "ts_ms": self.ts_ms,
            "seed": self.seed,
            "injected": inj.get("injected", 0),
            "must_reject": r.get("must_reject", 0),
            "detected": r.get("detected", 0),
            "fw_rejected": sum(fw.values()),
            "false_accepts": r.get("false_accepts", 0),
            "undetectable": r.get("undetectable", 0),
            "detected_plausibility": r.get("detected_plausibility", 0),
            "mismatches": self.mismatches,
            "fault": r.get("fault_code"),
            "time_to_fault_ms": None if r.get("time_to_fault_s") is None else round(r["time_to_fault_s"] * 1e3, 3),
            "fault_t_s": r.get("fault_t_s"),
            "restart_detected": len(r.get("restarts_detected") or ()) >= len(r.get("restarts") or ()) > 0,
            "balance_held": r.get("balance_held", False),
            "max_tilt_rad": r.get("max_tilt_rad"),
            "max_tilt_after_fault_rad": r.get("max_tilt_after_fault_rad"),
            "torque_excursions": r.get("torque_excursions", 0),
            # the actuator side (torque frames on their way to the host): frames the faults kept from the
            # actuator, the host's rejections of them, and the times the actuator zeroed for want of a frame
            "torque_lost": r.get("torque_lost", 0),
            "torque_rejected_by_host": sum((r.get("host_rejects") or {}).values()),
            "actuator_timeouts": r.get("actuator_timeouts", 0),
            "crashes": r.get("firmware_crashes", 0),
            "sanitizer_reports": r.get("sanitizer_reports", 0),
            "steps": self.steps,
            "wall_s": round(self.wall_s, 2),
            "error": self.error,
        }


def design_for_ts(ts_ms: float, base: DesignFile | None = None) -> DesignFile:
    """The default design (or ``base``) at another sample time."""
    df = base or load_design()
    return df if math.isclose(df.ts_s, ts_ms * 1e-3) else df.with_(ts_s=ts_ms * 1e-3)


def asan_firmware_for(df: DesignFile) -> Path:
    """The UBSan + ASan Linux firmware of ``df``, built with the firmware Makefile if needed (host side)."""
    plain = firmware_for(df)  # generates the constants and builds the plain one
    asan = plain.with_name("twmr-fw-linux-asan")
    if plain == DEFAULT_FIRMWARE:
        args = [str(asan)]
    else:
        from twmr.target import verify as verify

        args = [f"BUILD={plain.parent}", f"CFG={verify.config_dir(df)}", str(asan)]
    if not asan.exists() or asan.stat().st_mtime < plain.stat().st_mtime:
        r = subprocess.run(["make", "-s", "-C", str(REPO_ROOT / "firmware"), *args], capture_output=True, text=True)
        if r.returncode != 0:
            raise HilError(f"building {asan} failed: {r.stderr.strip()[-400:]}")
    return asan


@functools.cache
def _cell_setup(ts_ms: float, scen_name: str) -> tuple[DesignFile, object, Path]:
    """(design, fixed-point design, sanitizer firmware) of a scenario at a Ts, once per process."""
    df = scenario_design(design_for_ts(ts_ms), scenario(scen_name))
    return df, fixed_point_design(df), asan_firmware_for(df)


def prepare(ts_list: Sequence[float], scenarios: Sequence[str]) -> dict[tuple[float, str], Path]:
    """Build (on the host: a compiler in the emulated guest is slow) every firmware a campaign needs."""
    out = {}
    for ts_ms in ts_list:
        for name in scenarios:
            df = scenario_design(design_for_ts(ts_ms), scenario(name))
            out[(ts_ms, name)] = asan_firmware_for(df)
    return out


@functools.cache
def _inproc_setup(ts_ms: float, scen_name: str, design: Path | None = None) -> tuple[DesignFile, Path]:
    """(design, in-process core library) of a scenario at a Ts (of ``design``, default the default design),
    once per process."""
    from twmr.target.inproc import library_for

    df = scenario_design(design_for_ts(ts_ms, load_design(design) if design is not None else None),
                         scenario(scen_name))  # fmt: skip
    return df, library_for(df)


def run_cell(kind: str, rate: str, spec: str, scen_name: str, *, ts_ms: float = 5.0, seed: int = 1,
             duration_s: float = 2.0, channel: str = "vcan0", log_dir: Path | None = None,
             target: str = "guest", design: Path | None = None) -> Cell:  # fmt: skip
    """One cell: the faulted lockstep run of ``scen_name`` on the sanitizer firmware over vcan (``target="guest"``)
    or on the in-process core (``"inproc"``: its own in-memory wire, ``channel`` unused). ``design``: the design
    file (default design/default.toml; another one runs in-process only)."""
    cell = Cell(kind, rate, spec, scen_name, ts_ms, seed)
    scen = scenario(scen_name)
    stem = f"{scen_name}-ts{ts_ms:g}-{_slug(spec)}-s{seed}"
    t0 = time.monotonic()
    firmware: Any = None
    try:
        if target == "inproc":
            from twmr.hil.inprocfw import INTERFACE, InProcessEndpoint

            df, lib = _inproc_setup(ts_ms, scen_name, design)
            nodes = (df.bus.left_node_id, df.bus.right_node_id) if df.bus.profile == "odrive" else ()
            firmware = InProcessEndpoint(lib, nodes=nodes)
            # Every answer is on the wire before the host waits, so the wait only bounds a missing frame; it
            # must still outlast a preemption of this process (the loop checks its deadline before receiving).
            where = {"interface": INTERFACE, "channel": firmware.channel, "timeout_s": 1.0}
        else:
            if design is not None:
                raise UsageError("another design file runs its fault campaign in-process (--target inproc)")
            df, _, firmware = _cell_setup(ts_ms, scen_name)
            where = {"channel": channel, "timeout_s": 2.0}
        res = run_hil(
            scen.name, design=df, plant_preset=df.plant, faults=spec, seed=seed, firmware=firmware,
            duration_s=duration_s, **where,
            log_path=log_dir / f"{stem}.log" if log_dir is not None else None,
            events_path=log_dir / f"{stem}.faults.jsonl" if log_dir is not None else None,
        )  # fmt: skip
        cell.report = dict(res.faults or {})
        cell.mismatches = res.mismatches
        cell.steps = res.steps
    except HilError as exc:
        cell.error = str(exc)
    finally:
        if target == "inproc" and firmware is not None:
            firmware.close()
    cell.wall_s = time.monotonic() - t0
    return cell


def _slug(spec: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in spec)[:60]


def run_matrix(matrix: Sequence[tuple[str, str, str]], scenarios: Sequence[str], *, ts_list: Sequence[float] = (5.0,),
               seed: int = 1, duration_s: float = 2.0, channel: str = "vcan0", log_dir: Path | None = None,
               progress: Callable[[Cell], None] | None = None, target: str = "guest",
               design: Path | None = None) -> list[Cell]:  # fmt: skip
    """Every (matrix row, scenario, Ts) cell; a row whose spec the parser rejects is skipped, its reason printed."""
    import sys

    def skipped(spec: str, why: str) -> None:
        print(f"twmr: skipping {spec!r}: {why} (needs the injector on the firmware's frames)", file=sys.stderr)

    matrix = runnable(matrix, skipped, load_design(design) if design is not None else None)
    cells = []
    for ts_ms in ts_list:
        for name in scenarios:
            for kind, rate, spec in matrix:
                cell = run_cell(kind, rate, spec, name, ts_ms=ts_ms, seed=seed, duration_s=duration_s,
                                channel=channel, log_dir=log_dir, target=target, design=design)  # fmt: skip
                cells.append(cell)
                if progress is not None:
                    progress(cell)
    return cells


@dataclass
class Limit:
    """The largest value of a grid at which every run balanced (None: not even the first) and the first that failed."""

    what: str
    ts_ms: float
    scenario: str
    largest_ok: float | None
    first_failing: float | None
    runs: list[dict[str, object]] = field(default_factory=list)
    #: "seed S: FAULT at t = T s" (or "fell", an error) of the first failing value's first failing run
    first_failure: str | None = None


def cell_failure(r: dict[str, Any]) -> str | None:
    """None if the run kept its balance, else what ended it, in a few words."""
    if r.get("balance_held") and not r.get("error") and not r.get("mismatches"):
        return None
    if r.get("error"):
        return f"seed {r['seed']}: {r['error']}"
    if r.get("mismatches"):
        return f"seed {r['seed']}: {r['mismatches']} frames differ from the model"
    if r.get("fault_t_s") is not None:
        at = f"t = {float(r['fault_t_s']):.3f} s"
    else:  # no FAULT: the run ended (a fall) after its last step
        at = f"t = {int(r['steps']) * float(r['ts_ms']) * 1e-3:.3f} s" if r.get("steps") else "the start"
    return f"seed {r['seed']}: {r['fault'] or 'lost balance'} at {at}"


def _run_cell_row(args: tuple[Any, ...]) -> dict[str, object]:
    """``run_cell(*args[:4], **args[4]).row()`` (a module-level function: a process pool pickles it)."""
    return run_cell(*args[:4], **args[4]).row()


def bisect_grid(grid: Sequence[float], passes: Callable[[float], bool]) -> tuple[float | None, float | None]:
    """(largest value of ``grid`` that passes, smallest that fails), assuming pass/fail is monotone along it.

    ceil(log2(len + 1)) probes instead of the whole ladder; None where no value passed / none failed.
    """
    lo, hi = -1, len(grid)  # grid[lo] passed, grid[hi] failed (virtual ends)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if passes(grid[mid]):
            lo = mid
        else:
            hi = mid
    return (grid[lo] if lo >= 0 else None), (grid[hi] if hi < len(grid) else None)


def search_limits(ts_list: Sequence[float], scen_name: str, *, seeds: Sequence[int] = LIMIT_SEEDS,
                  duration_s: float = 3.0, channel: str = "vcan0", target: str = "inproc", jobs: int = 1,
                  groups: Sequence[tuple[str, Sequence[str]]] = LIMIT_GROUPS, delay: bool = True,
                  progress: Callable[[Cell | dict[str, object]], None] | None = None) -> list[Limit]:  # fmt: skip
    """Per Ts: the largest drop rate per frame kind (``groups``; every seed must balance) and the largest
    constant delay (one run) that balance, each by bisection over its grid (``bisect_grid``).

    The seeds of a drop rate run in ``jobs`` processes at once (``target="inproc"``; the guest has one vcan).
    ``progress`` hears of every run (its ``Cell.row()``).
    """
    from concurrent.futures import ProcessPoolExecutor

    if target not in TARGETS:
        raise UsageError(f"unknown target {target!r}; known: {', '.join(TARGETS)}")
    pool = ProcessPoolExecutor(max_workers=jobs) if jobs > 1 and target == "inproc" else None
    limits = []

    def runs_of(what: str, value: float, spec: str, ts_ms: float, run_seeds: Sequence[int]) -> list[dict[str, object]]:
        kw = {"ts_ms": ts_ms, "duration_s": duration_s, "channel": channel, "target": target}
        args = [(what, f"{value:g}", spec, scen_name, {**kw, "seed": s}) for s in run_seeds]
        rows = []
        for row in (pool.map(_run_cell_row, args) if pool is not None else map(_run_cell_row, args)):
            rows.append(row)
            if progress is not None:
                progress(row)
        return rows

    try:
        for ts_ms in ts_list:
            searches: list[tuple[str, Sequence[float], Callable[[float], str], Sequence[int]]] = [
                (what, DROP_GRID, functools.partial(drop_limit_spec, targets=tuple(targets)), seeds)
                for what, targets in groups
            ]
            if delay:
                searches.append(("delay ms", DELAY_LADDER_MS, _delay_spec, seeds[:1]))
            for what, grid, make, run_seeds in searches:
                lim = Limit(what, ts_ms, scen_name, None, None)

                def passes(v: float, lim: Limit = lim, what: str = what, make: Callable[[float], str] = make,
                           run_seeds: Sequence[int] = run_seeds, ts_ms: float = ts_ms) -> bool:  # fmt: skip
                    rows = runs_of(what, v, make(v), ts_ms, run_seeds)
                    lim.runs += rows
                    bad = [f for f in map(cell_failure, rows) if f is not None]
                    if bad and (lim.first_failing is None or v < lim.first_failing):
                        lim.first_failing, lim.first_failure = v, bad[0]
                    return not bad

                lim.largest_ok, lim.first_failing = bisect_grid(grid, passes)
                if lim.first_failing is None:
                    lim.first_failure = None
                limits.append(lim)
    finally:
        if pool is not None:
            pool.shutdown()
    return limits


def _delay_spec(ms: float) -> str:
    return f"delay={ms:g}ms"


def controller_delay_limit(ts_ms: float, scen_name: str, *, duration_s: float = 5.0,
                           max_periods: int = 100) -> tuple[float | None, float | None]:  # fmt: skip
    """The controller's own tolerance of a constant delay: the twin in simulation, no CAN, no watchdog.

    The torque computed from the sample at t is applied at t + m Ts; the largest m Ts that still
    balances (no fall, |tilt| < pi/4, final |tilt| < 0.1 rad) and the first that does not, in ms.
    Host-side and quick; it says how far the watchdog's limit (N Ts) is from the loop's.
    """
    from collections import deque

    from twmr.errors import SimulationDiverged
    from twmr.mirror.twin import TwinController
    from twmr.sim.sampled import simulate_sampled

    df = scenario_design(design_for_ts(ts_ms), scenario(scen_name))
    fx = fixed_point_design(df)
    last_ok: float | None = None
    for m in range(max_periods + 1):
        twin = TwinController(fx)
        fifo: deque[tuple[float, float]] = deque([(0.0, 0.0)] * m)

        def delayed(raw, twin=twin, fifo=fifo):  # type: ignore[no-untyped-def]
            fifo.append(twin(raw))
            return fifo.popleft()

        try:
            res = simulate_sampled(plant(df.plant), scenario(scen_name), delayed, df.ts_s, duration_s=duration_s)
            ok = abs(res.x[-1, 0]) < 0.1 and float(abs(res.x[:, 0]).max()) < math.pi / 4
        except SimulationDiverged:
            ok = False
        if not ok:
            return last_ok, m * ts_ms
        last_ok = m * ts_ms
    return last_ok, None


def verdict(cells: Sequence[Cell]) -> list[str]:
    """What is wrong with a campaign (empty = the requirements hold): false accepts, crashes, excursions..."""
    bad = []
    for c in cells:
        r = c.row()
        where = f"{c.scenario} Ts {c.ts_ms:g} ms {c.spec}"
        if c.error:
            bad.append(f"{where}: {c.error}")
        if r["false_accepts"]:
            bad.append(f"{where}: {r['false_accepts']} false accepts")
        if r["mismatches"]:
            bad.append(f"{where}: {r['mismatches']} firmware frames differ from the model")
        if r["torque_excursions"]:
            bad.append(f"{where}: {r['torque_excursions']} torque frames beyond the limit")
        if r["crashes"] or r["sanitizer_reports"]:
            bad.append(f"{where}: firmware crashed or a sanitizer reported")
        if r["must_reject"] != r["detected"]:
            bad.append(f"{where}: {r['must_reject']} frames built to be rejected, {r['detected']} rejected")
        if "restart" in c.spec and not r["restart_detected"]:
            bad.append(f"{where}: the firmware restart went unnoticed")
    return bad


def _table(head: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(v) for v in vals) + " |" for vals in rows]
    return "\n".join(lines)


def _ttf(r: dict[str, Any]) -> str:
    return "-" if r["time_to_fault_ms"] is None else f"{r['time_to_fault_ms']:g}"


def _mismatches(c: Cell, r: dict[str, Any]) -> object:
    return r["mismatches"] if not c.error else f"error: {c.error}"


def markdown_table(cells: Sequence[Cell]) -> str:
    """The campaign as a Markdown table (docs/faults.md); the actuator-side columns are the last three."""
    head = (
        "scenario", "Ts ms", "fault", "rate", "injected", "built invalid", "rejected of those", "fw rejects",
        "false accepts", "FAULT", "time to FAULT ms", "balance held", "max tilt after t0 rad", "frame mismatches",
        "host rejects", "torque frames lost", "actuator timeouts",
    )  # fmt: skip

    def row(c: Cell) -> tuple[object, ...]:
        r = c.row()
        tilt = r["max_tilt_after_fault_rad"]
        return (
            c.scenario, f"{c.ts_ms:g}", f"`{c.spec}`" if c.kind != "none" else "none", c.rate, r["injected"],
            r["must_reject"], r["detected"], r["fw_rejected"], r["false_accepts"],
            r["fault"] or ("restart seen" if r["restart_detected"] else "-"),
            _ttf(r), "yes" if r["balance_held"] else "no",
            "-" if tilt is None else f"{tilt:.3f}", _mismatches(c, r),
            r["torque_rejected_by_host"], r["torque_lost"], r["actuator_timeouts"],
        )  # fmt: skip

    return _table(head, map(row, cells))


def odrive_markdown_table(cells: Sequence[Cell]) -> str:
    """The odrive profile's campaign as a Markdown table (docs/faults.md, the CANSimple section)."""
    head = ("scenario", "fault", "rate", "injected", "built invalid (E2E)", "detected of those",
            "CANSimple corrupted: float refused", "undetectable by design", "false accepts", "FAULT",
            "time to FAULT ms", "balance held", "frame mismatches")  # fmt: skip

    def row(c: Cell) -> tuple[object, ...]:
        r = c.row()
        return (c.scenario, f"`{c.spec}`" if c.kind != "none" else "none", c.rate, r["injected"], r["must_reject"],
                r["detected"], r["detected_plausibility"], r["undetectable"], r["false_accepts"], r["fault"] or "-",
                _ttf(r), "yes" if r["balance_held"] else "no", _mismatches(c, r))  # fmt: skip

    return _table(head, map(row, cells))


#: ``controller_delay_limit`` per Ts: (largest delay that balances, first that does not), ms.
DelayLimits = dict[float, tuple[float | None, float | None]]


def limits_table(limits: Sequence[Limit], controller: DelayLimits | None = None) -> str:
    """The limit search as a Markdown table, one row per (Ts, search); ``controller``: ``controller_delay_limit``."""
    head = ("Ts ms", "scenario", "search", "largest that balances", "first failing", "first failure",
            "runs")  # fmt: skip

    def fmt(v: float | None, what: str) -> str:
        if v is None:
            return "-"
        return f"{v:g} ms" if what.startswith("delay") else f"{v * 100:g} %"

    rows: list[tuple[object, ...]] = [
        (f"{lim.ts_ms:g}", lim.scenario, lim.what, fmt(lim.largest_ok, lim.what), fmt(lim.first_failing, lim.what),
         lim.first_failure or "-", len(lim.runs))
        for lim in limits
    ]  # fmt: skip
    for ts_ms, (ok, bad) in (controller or {}).items():
        scen = next((lim.scenario for lim in limits if lim.ts_ms == ts_ms), "-")
        rows.append((f"{ts_ms:g}", scen, "delay, the controller alone (no CAN, no watchdog)", fmt(ok, "delay"),
                     fmt(bad, "delay"), "-", "-"))  # fmt: skip
    return _table(head, rows)


def parse_ts_list(text: str) -> list[float]:
    """``"5,10"`` -> [5.0, 10.0] (ms), each within the designs' supported 1..20 ms."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--ts wants sample times in ms separated by commas, e.g. 5,10; got {text!r}") from None
    for v in vals:
        if not 1.0 <= v <= 20.0:
            raise UsageError(f"--ts {v:g} ms is outside the supported 1..20 ms")
    if not vals:
        raise UsageError("--ts is empty")
    return vals


def check_scenarios(names: Sequence[str]) -> list[str]:
    for n in names:
        if n not in SCENARIOS:
            raise UsageError(f"unknown scenario {n!r}; see 'twmr scenarios'")
    return list(names)
