"""Discrete vs continuous: the thesis controller as continuous, discrete float, fixed-point twin and firmware, swept.

For each scenario on one plant preset, ``run_compare`` runs the same design
(``design/default.toml`` or ``--design``) as

* ``continuous``: the continuous OISMC of eq. 4.37 (float, ``solve_ivp``, ``twmr.sim.continuous``);
* ``discrete``: the discrete OISMC in float64 at Ts on the raw sensor integers
  (``twmr.control.discrete`` on the sampled-data simulator ``twmr.sim.sampled``);
* ``twin``: the fixed-point OISMC, the bit-exact Python twin of the C core
  (``twmr.mirror.twin``, formats from ``twmr.fixedpoint.formats``), on the same simulator; its
  recorded inputs are also replayed through the compiled C core
  (``twmr.target.verify``'s harness) to count C-vs-twin mismatches;
* ``hil``: the C firmware over CAN (``twmr.hil.loop.run_hil``) when that module is
  importable and a vcan0 is up, else marked skipped with the reason;
* ``baseline`` / ``baseline-discrete``: the nominal law alone (LQR; the case 4
  pole placement), continuous and discrete, the thesis' comparison.

Sweeps: the sample time, the word length and the fraction bits of the
sliding variable, and a robustness map over the matched-disturbance amplitude
and eta. Every run is a ``twmr.report.sweep.Job`` (cached on disk, run on every
core); a run that falls over is a result with status ``unstable``, a design
that cannot be implemented one with status ``refused``.
"""

from __future__ import annotations

import importlib
import math
import os
import shlex
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from twmr import __version__
from twmr.control.designfile import REPO_ROOT, DesignFile, load_design
from twmr.errors import ParameterError, SimulationDiverged, UsageError
from twmr.report.recordings import holds_run
from twmr.report.sweep import Cache, Job, Outcome, SweepStats, run_jobs, source_fingerprint
from twmr.report.tables import COLUMNS, STEP_CONVERSION, THESIS_TABLES
from twmr.report.variants import (
    C_WORD_BITS,
    DISCRETE_TS_RANGE_S,
    DT_OUT_S,
    FIXED_TS_RANGE_S,
    OUTPUT_STATES,
    WORD_RANGE,
    build_scenario,
    classify,
    design_dict,
    discrete_design_for,
    for_scenario,
    prepare_c_harness,
    run_job,
    scenario_spec,
)
from twmr.sim.continuous import SimResult
from twmr.sim.metrics import evaluate, stepinfo
from twmr.sim.plant import plant as make_plant
from twmr.sim.scenarios import THESIS_SCENARIOS, Scenario, scenario

# ------------------------------------------------------------------------------------ constants ----
#: The scenario of thesis Tables 5.2-5.4 (section 5.6.1) and of the headline numbers.
HEADLINE = "case3-matched"
VARIANTS: dict[str, str] = {
    "continuous": "continuous OISMC, eq. 4.37 (float, solve_ivp)",
    "discrete": "discrete OISMC in float64 at Ts on the sensor integers",
    "twin": "fixed-point OISMC: the bit-exact Python twin of the C core at Ts",
    "hil": "the C firmware over CAN, lockstep hardware-in-the-loop",
    "baseline": "nominal law alone, continuous (LQR; case 4: pole placement)",
    "baseline-discrete": "nominal law alone, discrete float at Ts",
}
#: Table row order.
VARIANT_ORDER = ("continuous", "discrete", "twin", "hil", "baseline", "baseline-discrete")

DEFAULT_TS_GRID_MS = (0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 20.0)
DEFAULT_WORD_GRID = (12, 13, 14, 15, 16, 18, 20, 24, 28, 32)
DEFAULT_S_FRAC_GRID = (6, 7, 8, 9, 10, 12, 16, 20, 24, 28)
DEFAULT_MAP_ETA = (0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 2.4, 3.2)
DEFAULT_MAP_AMPLITUDE = (0.0, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8)
QUICK_TS_GRID_MS = (0.5, 5.0, 20.0)
QUICK_WORD_GRID = (12, 16, 32)
QUICK_S_FRAC_GRID = (8, 28)
QUICK_MAP_ETA = (0.05, 0.2, 3.2)
QUICK_MAP_AMPLITUDE = (0.0, 0.1, 0.3)

# ------------------------------------------------------------------------- the thesis' numbers ----
THESIS_CITATION = (
    "L. F. Namera, 'Integral Sliding Mode Control for Self-balancing of a Two-Wheeled Mobile Robot with "
    "Uncertainties', MSc thesis, Adama Science and Technology University, 2023: section 5.6.1, Tables 5.2 "
    "(tilt), 5.3 (position) and 5.4 (yaw), matched disturbance dL = 0.05 sin t, dR = -0.05 cos t "
    "(our scenario case3-matched). The text edition we have carries no page numbers, so tables are cited by "
    "number and section."
)
#: Tables 5.2-5.4 as printed (the thesis calls the OISMC 'ISMC'); keys are the StepInfo/StateMetrics fields.
THESIS_NUMBERS: dict[str, dict[str, dict[str, float]]] = {
    "tilt": {
        "ISMC": {
            "rise_time_s": 0.2267,
            "settling_time_s": 1.0780,
            "overshoot_pct": 26.6700,
            "transient_time_s": 1.0780,
            "peak_time_s": 0.5700,
            "peak": 0.3800,
            "undershoot_pct": 0.0,
            "iae": 0.0901,
        },
        "LQR": {
            "rise_time_s": 0.5741,
            "settling_time_s": 4.4969,
            "overshoot_pct": 29.6828,
            "transient_time_s": 4.4969,
            "peak_time_s": 1.5300,
            "peak": 0.3890,
            "undershoot_pct": 0.0,
            "iae": 0.3708,
        },
    },
    "position": {
        "ISMC": {
            "rise_time_s": 0.5870,
            "settling_time_s": 0.8294,
            "overshoot_pct": 0.0420,
            "transient_time_s": 0.8294,
            "peak_time_s": 10.7800,
            "peak": 1.0004,
            "undershoot_pct": 0.0,
            "iae": 0.4186,
        },
        "LQR": {
            "rise_time_s": 0.6523,
            "settling_time_s": 3.7646,
            "overshoot_pct": 47.4697,
            "transient_time_s": 3.7646,
            "peak_time_s": 1.9000,
            "peak": 1.4747,
            "undershoot_pct": 0.0,
            "iae": 2.2621,
        },
    },
    "yaw": {
        "ISMC": {
            "rise_time_s": 0.9783,
            "settling_time_s": 1.8172,
            "overshoot_pct": 0.3940,
            "transient_time_s": 1.3948,
            "peak_time_s": 0.0,
            "peak": 0.3000,
            "undershoot_pct": 150.0,
            "iae": 0.2757,
        },
        "LQR": {
            "rise_time_s": 1.8487,
            "settling_time_s": 9.7382,
            "overshoot_pct": 8.6300,
            "transient_time_s": 4.2711,
            "peak_time_s": 0.0,
            "peak": 0.3000,
            "undershoot_pct": 150.0,
            "iae": 1.3243,
        },
    },
}
#: Appendix A2's conversion constants (yr1, yr3, yr5): y1 = -x1 + 0.3, y3 = -x3 + 1, y5 = x5 + 0.2.
THESIS_A2_OFFSETS = {"tilt": (-1.0, 0.3), "position": (-1.0, 1.0), "yaw": (1.0, 0.2)}
#: The yaw start that makes Table 5.4's peak 0.3 at t = 0 and undershoot 150 % consistent with Appendix A2.
THESIS_YAW0_TABLE_5_4 = -0.5

#: Modules whose source a cached result depends on (their hash is part of every cache key).
_FINGERPRINT_MODULES = (
    "control.design",
    "control.designfile",
    "control.discrete",
    "sim.disturbances",
    "fixedpoint.formats",
    "sim.metrics",
    "sim.plant",
    "sim.sampled",
    "sim.scenarios",
    "sim.sensors",
    "sim.continuous",
    "mirror.twin",
    "report.variants",
    "target.verify",
)


def code_fingerprint() -> str:
    """SHA-256 of the simulation and controller sources plus the C core (cached results depend on them)."""
    here = Path(__file__).resolve().parents[1]  # host/twmr
    paths = [here / (m.replace(".", "/") + ".py") for m in _FINGERPRINT_MODULES]
    core = REPO_ROOT / "firmware" / "core"
    paths += [core / "oismc.c", core / "oismc.h"]
    return source_fingerprint(paths)


# ------------------------------------------------------------------------------- configuration ----
@dataclass(frozen=True)
class CompareConfig:
    """Everything a comparison run depends on (validated by ``make_config``)."""

    design: DesignFile
    design_file: DesignFile
    design_path: str | None
    scenarios: tuple[str, ...]
    sweep_scenarios: tuple[str, ...]
    ts_grid_s: tuple[float, ...]
    word_grid: tuple[int, ...]
    s_frac_grid: tuple[int, ...]
    map_eta: tuple[float, ...]
    map_amplitude: tuple[float, ...]
    map_scenario: str = HEADLINE
    quick: bool = False
    dt_out_s: float = DT_OUT_S
    hil: bool = True
    hil_channel: str = "vcan0"

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly summary."""
        return {
            "design_source": self.design.source,
            "design_sha256": self.design.sha256(),
            "plant": self.design.plant,
            "ts_ms": self.design.ts_s * 1e3,
            "word_bits": self.design.word_bits,
            "scenarios": list(self.scenarios),
            "sweep_scenarios": list(self.sweep_scenarios),
            "ts_grid_ms": [t * 1e3 for t in self.ts_grid_s],
            "word_grid": list(self.word_grid),
            "s_frac_grid": list(self.s_frac_grid),
            "map_eta": list(self.map_eta),
            "map_amplitude": list(self.map_amplitude),
            "map_scenario": self.map_scenario,
            "quick": self.quick,
            "continuous_dt_out_s": self.dt_out_s,
            "hil_channel": self.hil_channel,
        }


def _nonempty(option: str, values: Sequence[Any]) -> None:
    if len(values) == 0:
        raise UsageError(f"{option}: empty sweep (give at least one value)")


def make_config(
    *,
    scenarios: Sequence[str] | None = None,
    plant: str | None = None,
    design_path: str | Path | None = None,
    ts_ms: float | None = None,
    quick: bool = False,
    ts_grid_ms: Sequence[float] | None = None,
    word_grid: Sequence[int] | None = None,
    s_frac_grid: Sequence[int] | None = None,
    map_eta: Sequence[float] | None = None,
    map_amplitude: Sequence[float] | None = None,
    hil: bool = True,
) -> CompareConfig:
    """Validate the user's choices into a ``CompareConfig`` (UsageError / ParameterError, one line each).

    ``None`` means the default: every thesis scenario (``quick``: case3-matched only), the design file's
    plant and Ts, the default sweep grids (``quick``: three points each).
    """
    df_file = load_design(design_path)
    df = df_file
    if plant is not None:
        make_plant(plant)  # UsageError for an unknown preset
        df = df.with_(plant=plant)
    if ts_ms is not None:
        ts = float(ts_ms) * 1e-3
        lo, hi = FIXED_TS_RANGE_S
        if not (math.isfinite(ts) and lo - 1e-12 <= ts <= hi + 1e-12):
            raise ParameterError(
                f"--ts {ts_ms:g} ms is outside the 1-20 ms the fixed-point twin and the firmware support"
            )
        df = df.with_(ts_s=ts)
    names = tuple(dict.fromkeys(scenarios)) if scenarios is not None else ((HEADLINE,) if quick else THESIS_SCENARIOS)
    _nonempty("--scenarios", names)
    for n in names:
        scenario(n)  # UsageError listing the known ones
    ts_grid = tuple(ts_grid_ms) if ts_grid_ms is not None else (QUICK_TS_GRID_MS if quick else DEFAULT_TS_GRID_MS)
    _nonempty("--ts-grid", ts_grid)
    lo, hi = DISCRETE_TS_RANGE_S
    for t in ts_grid:
        if not (math.isfinite(t) and lo * 1e3 - 1e-9 <= t <= hi * 1e3 + 1e-9):
            raise ParameterError(
                f"--ts-grid: Ts = {t:g} ms is outside the supported {lo * 1e3:g}-{hi * 1e3:g} ms "
                f"(float discrete {lo * 1e3:g}-{hi * 1e3:g} ms; twin and firmware 1-20 ms)"
            )
    words = tuple(word_grid) if word_grid is not None else (QUICK_WORD_GRID if quick else DEFAULT_WORD_GRID)
    _nonempty("--word-grid", words)
    for w in words:
        if not WORD_RANGE[0] <= w <= WORD_RANGE[1]:
            raise ParameterError(f"--word-grid: {w} bits is outside the twin's {WORD_RANGE[0]}-{WORD_RANGE[1]} bits")
    fracs = tuple(s_frac_grid) if s_frac_grid is not None else (QUICK_S_FRAC_GRID if quick else DEFAULT_S_FRAC_GRID)
    _nonempty("--s-frac-grid", fracs)
    for f in fracs:
        if not -8 <= f <= 2 * df.word_bits:
            raise ParameterError(f"--s-frac-grid: {f} fraction bits is outside -8..{2 * df.word_bits}")
    etas = tuple(map_eta) if map_eta is not None else (QUICK_MAP_ETA if quick else DEFAULT_MAP_ETA)
    _nonempty("--map-eta", etas)
    for e in etas:
        if not (math.isfinite(e) and e > 0):
            raise ParameterError(f"--map-eta: eta must be positive, got {e:g}")
    amps = (
        tuple(map_amplitude) if map_amplitude is not None else (QUICK_MAP_AMPLITUDE if quick else DEFAULT_MAP_AMPLITUDE)
    )
    _nonempty("--map-amplitude", amps)
    for a in amps:
        if not (math.isfinite(a) and 0 <= a <= 10):
            raise ParameterError(f"--map-amplitude: amplitude must be in 0..10 N*m, got {a:g}")
    amps = tuple(sorted(set(amps) | {0.0}))  # the undisturbed row is the reference of every column
    return CompareConfig(
        design=df,
        design_file=df_file,
        design_path=None if design_path is None else str(design_path),
        scenarios=names,
        sweep_scenarios=names,
        ts_grid_s=tuple(sorted(set(round(t * 1e-3, 9) for t in ts_grid))),
        word_grid=tuple(sorted(set(words))),
        s_frac_grid=tuple(sorted(set(fracs))),
        map_eta=tuple(sorted(set(etas))),
        map_amplitude=amps,
        quick=quick,
        hil=hil,
    )


# ------------------------------------------------------------------------------------- the HIL ----
def hil_availability(channel: str = "vcan0") -> tuple[bool, str]:
    """(True, "") when ``twmr.hil.loop.run_hil`` is importable and ``channel`` is a usable SocketCAN interface."""
    try:
        mod = importlib.import_module("twmr.hil.loop")
    except ImportError as exc:
        return False, f"twmr.hil.loop is not importable ({exc})"
    if not callable(getattr(mod, "run_hil", None)):
        return False, "twmr.hil.loop has no run_hil()"
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return False, f"this kernel has no SocketCAN (AF_CAN: {exc.strerror})"
    if not Path(f"/sys/class/net/{channel}").exists():
        return False, f"no {channel} interface is up (ip link add dev {channel} type vcan; ip link set up {channel})"
    return True, ""


#: The folder of a report that holds the firmware-over-CAN runs' recordings.
RECORDINGS = "recordings"


def recording_link(scenario_name: str) -> str:
    """The recording of the firmware-over-CAN run of ``scenario_name``, relative to the report folder.

    The document names recordings this way (not by absolute path): the report folder is written inside the
    vcan guest and copied back, and may be moved or published as a whole, and its links keep working.
    """
    return f"{RECORDINGS}/hil-{scenario_name}.mcap"


def notable_reason(entry: dict[str, Any]) -> str | None:
    """Why a HIL run deserves a look in its recording: failed, unstable, not settled, or a first mismatch.

    None for a clean run (settled, every torque frame equal to the twin's) and for a skipped one.
    """
    status = entry.get("status")
    if status in (None, "skipped"):
        return None
    if status != "ok":
        return str(status)
    first = (entry.get("extra") or {}).get("first_mismatch_step")
    return None if first is None else f"first mismatch at step {first}"


def run_hil_variant(
    cfg: CompareConfig, scen: Scenario, record_path: Path | None = None
) -> tuple[dict[str, Any], SimResult | None]:
    """One firmware-over-CAN run of ``scen`` (``run_hil``): (JSON entry, trajectory or None). Never raises.

    The firmware is generated from the design file (``--design``); a comparison whose design differs from
    it (``--plant`` or ``--ts`` overrides) would compare two different controllers, so it is skipped.
    With ``record_path`` the run is recorded there (MCAP, ``twmr.hil.recording``), a run that fails or
    falls too (its recording ends with the error), and the entry names the file in ``recording`` when
    it holds at least one step (``twmr.report.recordings``).
    """
    entry, r = _run_hil_variant(cfg, scen, record_path)
    if record_path is not None and holds_run(record_path):  # a run that never stepped recorded nothing to see
        entry["recording"] = str(record_path)
    return entry, r


def _run_hil_variant(
    cfg: CompareConfig, scen: Scenario, record_path: Path | None
) -> tuple[dict[str, Any], SimResult | None]:
    if cfg.design.sha256() != cfg.design_file.sha256():
        return {
            "status": "skipped",
            "reason": f"the firmware is generated from {cfg.design_file.source} (plant {cfg.design_file.plant}, "
            f"Ts {cfg.design_file.ts_s * 1e3:g} ms); this comparison overrides it (plant {cfg.design.plant}, "
            f"Ts {cfg.design.ts_s * 1e3:g} ms)",
        }, None
    from twmr.hil import loop as hil

    t0 = time.perf_counter()
    try:
        if record_path is not None:
            record_path.parent.mkdir(parents=True, exist_ok=True)
            record_path.unlink(missing_ok=True)  # an earlier run's file must not pass for this one's
        res = hil.run_hil(
            scen.name,
            plant_preset=cfg.design.plant,
            design_path=cfg.design_path,
            channel=cfg.hil_channel,
            record_path=record_path,
        )
    except SimulationDiverged as exc:
        return {"status": "unstable", "reason": str(exc)}, None
    except Exception as exc:  # the rig is external: any failure is a reported result
        return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}".splitlines()[0]}, None
    sim = getattr(res, "sim", None)
    if isinstance(sim, SimResult):
        r = replace(sim, controller="hil")
    else:
        t = np.asarray(res.t, dtype=float)
        x_ref = np.array([scen.setpoints.x_ref(float(tt)) for tt in t])
        r = SimResult(
            scen.name, cfg.design.plant, "hil", t, np.asarray(res.x), np.asarray(res.u), np.zeros((len(t), 2)), x_ref
        )
    m = evaluate(r)
    status, reason = classify(m)
    entry = {
        "status": status,
        "reason": reason,
        "metrics": m.to_dict(),
        "extra": {
            "mismatches": int(res.mismatches),
            "first_mismatch_step": res.mismatch_examples[0].step if res.mismatch_examples else None,
            "steps": int(res.steps),
            "wall_s": time.perf_counter() - t0,
        },
    }
    return entry, r


# ---------------------------------------------------------------------------------- orchestration ----
@dataclass
class CompareResult:
    """Everything the report needs: the JSON document and the trajectories of the main variants."""

    doc: dict[str, Any]
    traces: dict[str, dict[str, SimResult]] = field(default_factory=dict)
    thesis_traces: dict[str, SimResult] = field(default_factory=dict)
    #: Per scenario: the float controller's torques on the twin's inputs (N x 2), for the rounding figure.
    shadow: dict[str, np.ndarray] = field(default_factory=dict)
    stats: SweepStats = field(default_factory=SweepStats)


def _cost(kind: str, df: DesignFile, scen: Scenario) -> float:
    steps = scen.duration_s / df.ts_s
    return {"continuous": scen.duration_s * 60.0, "discrete": steps, "twin": 2.5 * steps}.get(kind, 1.0)


def _job(kind: str, df: DesignFile, spec: dict[str, Any], *, label: str, **params: Any) -> Job:
    scen = build_scenario(spec)
    return Job(kind, {"design": design_dict(df), "scenario": spec, **params}, cost=_cost(kind, df, scen), label=label)


@dataclass
class _Plan:
    """The jobs of one comparison and where each result goes."""

    jobs: list[Job] = field(default_factory=list)
    slots: list[tuple[str, ...]] = field(default_factory=list)

    def add(self, slot: tuple[str, ...], job: Job) -> None:
        self.jobs.append(job)
        self.slots.append(slot)


def plan_jobs(cfg: CompareConfig) -> _Plan:
    """Every job of the comparison: main variants, thesis check, Ts / word / fraction-bit sweeps, maps."""
    plan = _Plan()
    df0 = cfg.design
    dt = cfg.dt_out_s
    for name in cfg.scenarios:
        scen = scenario(name)
        df = for_scenario(df0, scen)
        spec = scenario_spec(name)
        plan.add(
            ("main", name, "continuous"),
            _job("continuous", df, spec, label=f"{name} continuous", dt_out_s=dt, keep="all"),
        )
        plan.add(
            ("main", name, "baseline"),
            _job("continuous", df, spec, label=f"{name} baseline", sliding=False, dt_out_s=dt, keep="all"),
        )
        plan.add(("main", name, "discrete"), _job("discrete", df, spec, label=f"{name} discrete", keep="all"))
        plan.add(
            ("main", name, "baseline-discrete"),
            _job("discrete", df, spec, label=f"{name} baseline-d", sliding=False, keep="all"),
        )
        plan.add(
            ("main", name, "twin"), _job("twin", df, spec, label=f"{name} twin", keep="all", c_check=True, shadow=True)
        )
    # Thesis check: case3-matched on the printed plant, with the thesis' x(0) and with yaw(0) = -0.5.
    dth = df0.with_(plant="thesis-eq-5.1")
    for yaw0 in (None, THESIS_YAW0_TABLE_5_4):
        spec = scenario_spec(HEADLINE, yaw0=yaw0)
        tag = "x0" if yaw0 is None else "yaw0"
        for law, sliding in (("oismc", True), ("lqr", False)):
            plan.add(
                ("thesis", tag, law),
                _job("continuous", dth, spec, label=f"thesis {tag} {law}", sliding=sliding, dt_out_s=dt, keep="all"),
            )
    # Ts sweep.
    for name in cfg.sweep_scenarios:
        scen = scenario(name)
        df = for_scenario(df0, scen)
        spec = scenario_spec(name)
        for ts in cfg.ts_grid_s:
            dts = df.with_(ts_s=ts)
            key = f"{ts * 1e3:g}"
            plan.add(("ts", name, "discrete", key), _job("discrete", dts, spec, label=f"{name} Ts={key}ms"))
            plan.add(
                ("ts", name, "baseline-discrete", key),
                _job("discrete", dts, spec, label=f"{name} Ts={key}ms lqr", sliding=False),
            )
            if FIXED_TS_RANGE_S[0] - 1e-12 <= ts <= FIXED_TS_RANGE_S[1] + 1e-12:
                plan.add(("ts", name, "twin", key), _job("twin", dts, spec, label=f"{name} Ts={key}ms twin"))
        for w in cfg.word_grid:
            plan.add(("word", name, "twin", str(w)), _job("twin", df.with_(word_bits=w), spec, label=f"{name} W={w}"))
        for f in cfg.s_frac_grid:
            dfs = df.with_(formats={**df.formats, "s": f})
            plan.add(("sfrac", name, "twin", str(f)), _job("twin", dfs, spec, label=f"{name} f_s={f}"))
    # Robustness maps: matched amplitude x eta, continuous and discrete float, plus the baseline per amplitude.
    map_df = for_scenario(df0, scenario(cfg.map_scenario))
    for a in cfg.map_amplitude:
        spec = scenario_spec(cfg.map_scenario, matched_amplitude=a)
        for kind in ("continuous", "discrete"):
            plan.add(
                ("map", kind, "baseline", f"{a:g}"),
                _job(kind, map_df, spec, label=f"map {kind} lqr xi={a:g}", sliding=False, dt_out_s=0.01, keep="x"),
            )
            for eta in cfg.map_eta:
                plan.add(
                    ("map", kind, f"{eta:g}", f"{a:g}"),
                    _job(
                        kind,
                        map_df.with_(eta=eta),
                        spec,
                        label=f"map {kind} eta={eta:g} xi={a:g}",
                        dt_out_s=0.01,
                        keep="x",
                    ),
                )
    return plan


def _summary(out: Outcome) -> dict[str, Any]:
    """The JSON entry of one run (status, reason, metrics, extras)."""
    d = dict(out.data)
    d["cached"] = out.cached
    return d


def _sim(out: Outcome, scen_name: str, plant: str, controller: str) -> SimResult | None:
    a = out.arrays
    if not a or "u" not in a:
        return None
    return SimResult(scen_name, plant, controller, a["t"], a["x"], a["u"], a["s"], a["x_ref"])


def run_compare(
    cfg: CompareConfig,
    *,
    workers: int = 1,
    cache_dir: Path | None = None,
    progress: bool | None = None,
    argv: Sequence[str] | None = None,
    report_dir: Path | None = None,
) -> CompareResult:
    """Run every job of ``cfg`` (cached, on ``workers`` processes) and assemble the JSON document.

    ``report_dir``: record every firmware-over-CAN run into ``report_dir`` (``recording_link``, which the
    document names); the document's ``recordings`` lists them, the notable ones (``notable_reason``) first.
    """
    t_start = time.perf_counter()
    plan = plan_jobs(cfg)
    c_designs = [for_scenario(cfg.design, scenario(n)) for n in cfg.scenarios]
    harness_failed = prepare_c_harness(c_designs)
    cache = Cache(cache_dir) if cache_dir is not None else None
    outcomes, stats = run_jobs(
        run_job,
        plan.jobs,
        workers=workers,
        cache=cache,
        fingerprint=code_fingerprint(),
        progress=progress,
        desc="compare",
    )
    by_slot = dict(zip(plan.slots, outcomes, strict=True))
    res = CompareResult(doc={}, stats=stats)
    pl = make_plant(cfg.design.plant)

    # Main variants and the HIL.
    hil_ok, hil_reason = hil_availability(cfg.hil_channel) if cfg.hil else (False, "disabled (--no-hil)")
    scenarios_doc: dict[str, Any] = {}
    for name in cfg.scenarios:
        scen = scenario(name)
        entry: dict[str, Any] = {"scenario": scen.to_dict(), "nominal": scen.nominal, "variants": {}}
        traces: dict[str, SimResult] = {}
        for v in VARIANT_ORDER:
            if v == "hil":
                if hil_ok:
                    rp = None if report_dir is None else report_dir / recording_link(name)
                    hil_entry, hil_r = run_hil_variant(cfg, scen, rp)
                    if "recording" in hil_entry:
                        hil_entry["recording"] = recording_link(name)
                    entry["variants"]["hil"] = hil_entry
                    if hil_r is not None:
                        traces["hil"] = hil_r
                else:
                    entry["variants"]["hil"] = {"status": "skipped", "reason": hil_reason}
                continue
            out = by_slot[("main", name, v)]
            entry["variants"][v] = _summary(out)
            if "u_shadow" in out.arrays:
                res.shadow[name] = out.arrays["u_shadow"]
            sim = _sim(out, name, pl.name, v)
            if sim is not None:
                traces[v] = sim
        twin_extra = entry["variants"]["twin"].get("extra", {})
        sha = for_scenario(cfg.design, scen).sha256()
        if sha in harness_failed:
            twin_extra["c_core"] = {"skipped": harness_failed[sha]}
        entry["comparisons"] = _pairwise(traces)
        scenarios_doc[name] = entry
        res.traces[name] = traces

    # Thesis check.
    thesis = _thesis_section(by_slot, res)

    # Sweeps.
    sweeps: dict[str, Any] = {"ts": {}, "word": {}, "sfrac": {}}
    for slot, out in by_slot.items():
        if slot[0] in sweeps:
            _, name, variant, key = slot
            sweeps[slot[0]].setdefault(name, {}).setdefault(variant, {})[key] = _summary(out)
    robustness = _robustness(cfg, by_slot)
    doc: dict[str, Any] = {
        "twmr_version": __version__,
        "command": list(argv) if argv is not None else None,
        "config": cfg.to_dict(),
        "design": {**design_dict(cfg.design), "source": cfg.design.source, "sha256": cfg.design.sha256()},
        "plant": pl.to_dict(),
        "variants": VARIANTS,
        "supported_ts_ms": {
            "continuous": None,
            "discrete": [DISCRETE_TS_RANGE_S[0] * 1e3, DISCRETE_TS_RANGE_S[1] * 1e3],
            "twin": [FIXED_TS_RANGE_S[0] * 1e3, FIXED_TS_RANGE_S[1] * 1e3],
            "hil": [FIXED_TS_RANGE_S[0] * 1e3, FIXED_TS_RANGE_S[1] * 1e3],
        },
        "supported_word_bits": {"twin": list(WORD_RANGE), "c_core": list(C_WORD_BITS)},
        "metric_conventions": STEP_CONVERSION
        + "; sampled variants are evaluated at the sample instants; continuous ones every "
        f"{cfg.dt_out_s * 1e3:g} ms",
        "columns": [{"heading": h, "field": f} for h, f in COLUMNS],
        "scenarios": scenarios_doc,
        "hil": {"available": hil_ok, "reason": hil_reason or None},
        "recordings": hil_recordings(scenarios_doc),
        "thesis": thesis,
        "sweeps": sweeps,
        "robustness": robustness,
        "runs": {"total": stats.total, "cached": stats.cached, "computed": stats.computed, "workers": workers},
    }
    doc["analysis"] = analyse(doc)
    doc["runs"]["wall_s"] = time.perf_counter() - t_start
    res.doc = doc
    return res


def hil_recordings(scenarios_doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Every recorded HIL run: scenario, status, file, why it is notable (None: clean), the replay command
    (paths as the entries name them: relative to the report folder in a report's document).

    Notable runs come first, in scenario order; then the clean ones.
    """
    rows = []
    for name, e in scenarios_doc.items():
        h = e["variants"].get("hil") or {}
        if "recording" not in h:
            continue
        rows.append({
            "scenario": name,
            "status": h.get("status"),
            "notable": notable_reason(h),
            "mismatches": (h.get("extra") or {}).get("mismatches"),
            "recording": h["recording"],
            "replay": shlex.join(["twmr", "replay", h["recording"]]),
        })  # fmt: skip
    return sorted(rows, key=lambda r: r["notable"] is None)


def _pairwise(traces: dict[str, SimResult]) -> dict[str, Any]:
    """Per-step torque differences between variants on the same time grid (twin vs discrete, hil vs twin)."""
    out: dict[str, Any] = {}
    for a, b in (("twin", "discrete"), ("hil", "twin")):
        ra, rb = traces.get(a), traces.get(b)
        if ra is None or rb is None:
            continue
        n = min(len(ra.t), len(rb.t))
        if n == 0 or not np.allclose(ra.t[:n], rb.t[:n]):
            continue
        du = np.abs(ra.u[:n] - rb.u[:n])
        out[f"{a}-vs-{b}"] = {
            "max_abs_torque_diff_nm": float(du.max()),
            "rms_torque_diff_nm": float(np.sqrt(np.mean(du**2))),
            "max_abs_state_diff": [float(v) for v in np.abs(ra.x[:n] - rb.x[:n]).max(axis=0)],
            "steps": int(n),
        }
    return out


def thesis_a2_stepinfo(r: SimResult, state: str) -> dict[str, Any]:
    """MATLAB stepinfo of the Appendix A2 signal (y = sign * x + offset, yfinal = offset, yinit = 0)."""
    idx = {"tilt": 0, "position": 2, "yaw": 4}[state]
    sign, off = THESIS_A2_OFFSETS[state]
    y = sign * r.x[:, idx] + off
    si = stepinfo(r.t, y, off, 0.0)
    e = np.abs(off - y)
    d = si.to_dict()
    d["iae"] = float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(r.t)))
    return d


def _thesis_section(by_slot: dict[tuple[str, ...], Outcome], res: CompareResult) -> dict[str, Any]:
    ours: dict[str, Any] = {}
    for tag in ("x0", "yaw0"):
        for law in ("oismc", "lqr"):
            out = by_slot[("thesis", tag, law)]
            entry = _summary(out)
            sim = _sim(out, HEADLINE, "thesis-eq-5.1", law)
            if sim is not None:
                res.thesis_traces[f"{tag}-{law}"] = sim
                if tag == "yaw0":
                    entry["a2_yaw_stepinfo"] = thesis_a2_stepinfo(sim, "yaw")
            ours[f"{tag}-{law}"] = entry
    return {
        "citation": THESIS_CITATION,
        "tables": {st: {"table": tab, "heading": head} for st, head, tab in THESIS_TABLES},
        "numbers": THESIS_NUMBERS,
        "ours_on_thesis_eq_5_1": ours,
        "yaw0_for_table_5_4": THESIS_YAW0_TABLE_5_4,
    }


def _robustness(cfg: CompareConfig, by_slot: dict[tuple[str, ...], Outcome]) -> dict[str, Any]:
    """Disturbance-rejection ratio per (eta, amplitude): deviation caused by xi with OISMC over that with LQR.

    deviation = max_t |x(t; xi) - x(t; xi = 0)| over (tilt, position, yaw), each run against its own
    undisturbed twin (same eta), so model and discretisation effects cancel and only the disturbance's
    effect remains. 0 = perfect rejection, 1 = no better than the nominal law alone.
    """
    out: dict[str, Any] = {}
    df = for_scenario(cfg.design, scenario(cfg.map_scenario))
    g = np.linalg.pinv(make_plant(df.plant).b)
    gb_norm = float(np.linalg.norm(g @ make_plant(df.plant).b, 2))
    rho = 0.1
    for kind in ("continuous", "discrete"):

        def dev(o: Outcome, ref: Outcome) -> float | None:
            if "x" not in o.arrays or "x" not in ref.arrays:
                return None
            n = min(len(o.arrays["x"]), len(ref.arrays["x"]))
            d = o.arrays["x"][:n][:, [0, 2, 4]] - ref.arrays["x"][:n][:, [0, 2, 4]]
            return float(np.max(np.linalg.norm(d, axis=1)))

        amps = [f"{a:g}" for a in cfg.map_amplitude]
        base_ref = by_slot[("map", kind, "baseline", "0")]
        base_dev = {a: dev(by_slot[("map", kind, "baseline", a)], base_ref) for a in amps}
        ratio: list[list[float | None]] = []
        status: list[list[str]] = []
        s_peak: list[list[float | None]] = []
        devs: list[list[float | None]] = []
        chatter: list[list[float | None]] = []
        for eta in cfg.map_eta:
            ek = f"{eta:g}"
            ref = by_slot[("map", kind, ek, "0")]
            row_r: list[float | None] = []
            row_s: list[str] = []
            row_p: list[float | None] = []
            row_d: list[float | None] = []
            row_c: list[float | None] = []
            for a in amps:
                o = by_slot[("map", kind, ek, a)]
                row_s.append(str(o.data["status"]))
                row_p.append(o.data.get("extra", {}).get("s_peak_norm"))
                row_c.append(o.data["metrics"]["chattering"] if o.data.get("metrics") else None)
                d = dev(o, ref) if o.data["status"] in ("ok", "not-settled") else None
                row_d.append(d)
                bd = base_dev[a]
                row_r.append(None if d is None or not bd else d / bd)
            ratio.append(row_r)
            status.append(row_s)
            s_peak.append(row_p)
            devs.append(row_d)
            chatter.append(row_c)
        out[kind] = {
            "eta": list(cfg.map_eta),
            "amplitude_nm": list(cfg.map_amplitude),
            "rejection_ratio": ratio,
            "deviation": devs,
            "baseline_deviation": [base_dev[a] for a in amps],
            "status": status,
            "s_peak_norm": s_peak,
            "chattering": chatter,
            "baseline_chattering": [
                by_slot[("map", kind, "baseline", a)].data["metrics"]["chattering"]
                if by_slot[("map", kind, "baseline", a)].data.get("metrics")
                else None
                for a in amps
            ],
            "ts_ms": None if kind == "continuous" else df.ts_s * 1e3,
        }
    out["eq_4_45"] = {
        "gb_norm": gb_norm,
        "rho": rho,
        "xi_norm": "|xi(t)| = a for xi = [a sin t, -a cos t] (the thesis' shape, both wheels)",
        "bound": "eta >= |GBD| a + rho = a + 0.1 (G = pinv(B), so GB = I)",
    }
    out["discrete_reaching_limit_eta"] = discrete_design_for(df).sampled_eta_limit()
    out["scenario"] = cfg.map_scenario
    return out


# -------------------------------------------------------------------------------------- analysis ----
def _metric(entry: dict[str, Any] | None, state: str, fld: str) -> float | None:
    """One table cell from a run entry's metrics dict (None when undefined or the run has none)."""
    if not entry or not entry.get("metrics"):
        return None
    sm = entry["metrics"]["states"][state]
    if fld == "iae":
        return float(sm["iae"])
    si = sm.get("stepinfo")
    if si is None or si.get(fld) is None:
        return None
    return float(si[fld])


metric = _metric


def iae_sum(entry: dict[str, Any] | None) -> float | None:
    """IAE of tilt + position + yaw of a run entry (None without metrics)."""
    vals = [_metric(entry, st, "iae") for st in OUTPUT_STATES]
    return None if any(v is None for v in vals) else float(sum(v for v in vals if v is not None))


def ratio(a: float | None, b: float | None) -> float | None:
    """a / b, None when undefined (or b == 0)."""
    if a is None or b is None or b == 0:
        return None
    return a / b


def _pct(r: float | None) -> str:
    if r is None:
        return "n/a"
    v = 100.0 * (r - 1.0)
    return f"{v:+.2f} %" if abs(v) < 1 else f"{v:+.1f} %"


def analyse(doc: dict[str, Any]) -> dict[str, Any]:
    """Headline numbers and sentences (Ts cost, Q-format cost, firmware vs twin) and sweep boundaries."""
    scen = doc["scenarios"]
    ts_ms = doc["config"]["ts_ms"]
    w = doc["config"]["word_bits"]
    out: dict[str, Any] = {}

    # Ts cost: discrete float vs continuous.
    rows: dict[str, dict[str, Any]] = {}
    for name, e in scen.items():
        v = e["variants"]
        rows[name] = {
            "iae_ratio_discrete": ratio(iae_sum(v["discrete"]), iae_sum(v["continuous"])),
            "iae_ratio_twin": ratio(iae_sum(v["twin"]), iae_sum(v["continuous"])),
            "iae_ratio_twin_vs_discrete": ratio(iae_sum(v["twin"]), iae_sum(v["discrete"])),
            "status": {k: v[k]["status"] for k in v},
        }
    out["per_scenario"] = rows
    disc: list[float] = [float(r["iae_ratio_discrete"]) for r in rows.values() if r["iae_ratio_discrete"] is not None]
    twin: list[float] = [
        float(r["iae_ratio_twin_vs_discrete"]) for r in rows.values() if r["iae_ratio_twin_vs_discrete"] is not None
    ]
    head = scen.get(HEADLINE)
    sentences: dict[str, str] = {}
    if head is not None:
        hv = head["variants"]
        per = {
            st: ratio(_metric(hv["discrete"], st, "iae"), _metric(hv["continuous"], st, "iae")) for st in OUTPUT_STATES
        }
        settle = {
            st: ratio(_metric(hv["discrete"], st, "settling_time_s"), _metric(hv["continuous"], st, "settling_time_s"))
            for st in OUTPUT_STATES
        }
        out["ts_cost_headline"] = {"iae_ratio": per, "settling_ratio": settle}
        sentences["ts"] = (
            f"Ts = {ts_ms:g} ms costs {_pct(per['tilt'])} / {_pct(per['position'])} / {_pct(per['yaw'])} IAE on "
            f"tilt / position / yaw in {HEADLINE} (settling times {_pct(settle['tilt'])} / "
            f"{_pct(settle['position'])} / {_pct(settle['yaw'])}) against the continuous design"
            + (
                f"; over all {len(disc)} scenarios the summed IAE changes by {_pct(float(np.median(disc)))} "
                f"(median, range {_pct(min(disc))} to {_pct(max(disc))})."
                if len(disc) > 1
                else "."
            )
        )
        tq = {st: ratio(_metric(hv["twin"], st, "iae"), _metric(hv["discrete"], st, "iae")) for st in OUTPUT_STATES}
        rnd = hv["twin"].get("extra", {}).get("rounding", {})
        du = rnd.get("max_abs_torque_err_nm")
        out["q_cost_headline"] = {"iae_ratio_twin_vs_discrete": tq, "rounding": rnd}
        w16 = _word_ratio(doc, 16)
        sentences["q"] = (
            f"Q-format rounding at {w} bits costs {_pct(tq['tilt'])} / {_pct(tq['position'])} / {_pct(tq['yaw'])} IAE "
            f"(twin against the float discrete controller at the same Ts, {HEADLINE})"
            + (
                ""
                if du is None
                else f"; on identical inputs the torques differ by at most {du:.3g} N*m "
                f"({rnd['max_abs_torque_err_lsb']:.2g} torque LSB, rms {rnd['rms_torque_err_nm']:.2g} N*m)"
            )
            + (f"; at 16 bits the summed IAE changes by {_pct(w16)}" if w16 is not None else "")
            + (
                f"; over all scenarios the summed IAE changes by {_pct(float(np.median(twin)))} (median)."
                if len(twin) > 1
                else "."
            )
        )
    # Firmware vs twin: HIL mismatches, and the C core replayed on the twin's closed-loop inputs.
    hil_mis = []
    c_mis = []
    for name, e in scen.items():
        h = e["variants"].get("hil", {})
        if h.get("status") not in (None, "skipped") and "extra" in h:
            hil_mis.append((name, h["extra"].get("mismatches"), h["extra"].get("steps"), h.get("recording")))
        c = e["variants"]["twin"].get("extra", {}).get("c_core")
        if c and "mismatches" in c:
            c_mis.append((name, c["mismatches"], c["steps"]))
    out["firmware_vs_twin"] = {
        "hil": [{"scenario": n, "mismatches": m, "steps": s, "recording": rec} for n, m, s, rec in hil_mis],
        "c_core_replay": [{"scenario": n, "mismatches": m, "steps": s} for n, m, s in c_mis],
        "hil_reason": doc["hil"]["reason"],
    }
    parts = []
    if hil_mis:
        tot_m = sum(int(m or 0) for _, m, _, _ in hil_mis)
        tot_s = sum(int(s or 0) for _, _, s, _ in hil_mis)
        parts.append(f"over CAN the firmware's torque frames differed from the twin's in {tot_m} of {tot_s} steps")
    else:
        parts.append(f"the firmware-over-CAN run was skipped ({doc['hil']['reason']})")
    if c_mis:
        tot_m = sum(m for _, m, _ in c_mis)
        tot_s = sum(s for _, _, s in c_mis)
        parts.append(
            f"the compiled C core replayed on the twin's closed-loop inputs differed in {tot_m} of {tot_s} steps "
            f"(every output and state word compared, {len(c_mis)} scenario{'s' if len(c_mis) != 1 else ''})"
        )
    sentences["firmware"] = "Firmware vs twin: " + "; ".join(parts) + "."
    out["sentences"] = sentences
    out["ts_threshold"] = {v: sweep_threshold(doc, "ts", v) for v in ("discrete", "twin")}
    out["word_threshold"] = sweep_threshold(doc, "word", "twin")
    out["sfrac_threshold"] = sweep_threshold(doc, "sfrac", "twin")
    _threshold_sentences(out, sentences)
    out["ts_boundaries"] = _boundaries(doc, "ts")
    out["word_boundaries"] = _boundaries(doc, "word")
    out["sfrac_boundaries"] = _boundaries(doc, "sfrac")
    out["robustness"] = _map_boundary(doc)
    return out


def _threshold_sentences(out: dict[str, Any], sentences: dict[str, str]) -> None:
    """Append the sweep findings to the headline sentences."""
    ts = out["ts_threshold"]["discrete"]
    bad_ts = [r for r in ts["points"] if r["lost_band"] or r["unstable"]]
    if "ts" in sentences and ts["points"]:
        lo, hi = ts["points"][0]["point"], ts["points"][-1]["point"]
        if not bad_ts:
            worst = max(r["worst_iae_change"] for r in ts["points"])
            sentences["ts"] += (
                f" Across {lo}-{hi} ms no sample time loses stability or the 2 % band where the continuous "
                "design keeps "
                f"it (worst summed-IAE change {100 * worst:.1f} %); what shrinking Ts buys is not accuracy but more "
                "torque reversals per second (chattering, see the sweep)."
            )
        else:
            first = bad_ts[0]
            sentences["ts"] += (
                f" From Ts = {first['point']} ms the loop "
                + ("falls" if first["unstable"] else "loses the 2 % band")
                + f" in {len(first['unstable']) + len(first['lost_band'])} scenario(s)."
            )
    w = out["word_threshold"]
    if "q" in sentences and w["points"]:
        refused = [r["point"] for r in w["points"] if r["refused"] and len(r["refused"]) == w["scenarios"]]
        lost = [r for r in w["points"] if (r["lost_band"] or r["unstable"]) and r["point"] not in refused]
        parts = []
        if refused:
            parts.append(f"codegen refuses W = {', '.join(refused)}")
        if lost:
            parts.append(
                f"at W = {' / '.join(r['point'] for r in lost)} the 2 % band is lost in "
                f"{' / '.join(str(len(r['lost_band']) + len(r['unstable'])) for r in lost)} of {w['scenarios']} "
                "scenarios"
            )
        if w["clean_from"] is not None:
            parts.append(
                f"from {w['clean_from']} bits on every scenario stays within {100 * w['tolerance']:g} % of the "
                "float IAE"
            )
        if parts:
            sentences["q"] += " Word length: " + "; ".join(parts) + "."


def _word_ratio(doc: dict[str, Any], bits: int) -> float | None:
    sw = doc["sweeps"]["word"].get(HEADLINE, {}).get("twin", {})
    e16 = sw.get(str(bits))
    base = doc["scenarios"].get(HEADLINE, {}).get("variants", {}).get("discrete")
    return ratio(iae_sum(e16), iae_sum(base))


#: The reference each sweep's variant is judged against: (main variant whose status and IAE it is compared with).
SWEEP_REFERENCE = {
    ("ts", "discrete"): "continuous",
    ("ts", "twin"): "continuous",
    ("ts", "baseline-discrete"): "baseline",
    ("word", "twin"): "discrete",
    ("sfrac", "twin"): "discrete",
}


def relative_status(point: dict[str, Any], reference: dict[str, Any] | None) -> str:
    """A sweep point's status judged against its reference run.

    ``lost-band``: not settled although the reference settles (the sweep parameter cost the 2 % band);
    ``as-reference``: not settled, like the reference; else the point's own status (ok, unstable, refused).
    """
    st = str(point["status"])
    if st != "not-settled":
        return st
    return "as-reference" if reference is not None and reference.get("status") == "not-settled" else "lost-band"


def _boundaries(doc: dict[str, Any], sweep: str) -> dict[str, Any]:
    """Per scenario and variant: the sweep points whose relative status is not ok (see ``relative_status``)."""
    res: dict[str, Any] = {}
    for name, variants in doc["sweeps"][sweep].items():
        main = doc["scenarios"].get(name, {}).get("variants", {})
        for v, points in variants.items():
            ref = main.get(SWEEP_REFERENCE.get((sweep, v), "continuous"))
            bad = {k: relative_status(p, ref) for k, p in points.items()}
            res.setdefault(name, {})[v] = {k: st for k, st in bad.items() if st != "ok"}
    return res


def sweep_threshold(doc: dict[str, Any], sweep: str, variant: str, tol: float = 0.01) -> dict[str, Any]:
    """Per sweep point: scenarios that lost the band / fell / were refused, and the worst IAE change.

    Also the smallest point from which every larger one keeps every scenario as good as its reference
    (no lost band, no fall, no refusal) with the summed IAE within ``tol`` of the reference (``clean_from``).
    """
    data = doc["sweeps"][sweep]
    keys = sorted({k for variants in data.values() for k in variants.get(variant, {})}, key=float)
    rows = []
    for k in keys:
        lost, fell, refused, worst = [], [], [], 0.0
        for name, variants in data.items():
            p = variants.get(variant, {}).get(k)
            if p is None:
                continue
            ref = (
                doc["scenarios"]
                .get(name, {})
                .get("variants", {})
                .get(SWEEP_REFERENCE.get((sweep, variant), "continuous"))
            )
            st = relative_status(p, ref)
            if st == "lost-band":
                lost.append(name)
            elif st == "unstable":
                fell.append(name)
            elif st == "refused":
                refused.append(name)
            r = ratio(iae_sum(p), iae_sum(ref))
            if r is not None:
                worst = max(worst, abs(r - 1.0))
        rows.append({"point": k, "lost_band": lost, "unstable": fell, "refused": refused, "worst_iae_change": worst})
    clean_from = None
    for row in reversed(rows):
        if row["lost_band"] or row["unstable"] or row["refused"] or row["worst_iae_change"] > tol:
            break
        clean_from = row["point"]
    return {"points": rows, "clean_from": clean_from, "tolerance": tol, "scenarios": len(data)}


def _map_boundary(doc: dict[str, Any]) -> dict[str, Any]:
    """Per map and amplitude: the smallest eta with rejection ratio <= 0.1 (90 % of xi's effect removed)."""
    rob = doc["robustness"]
    out: dict[str, Any] = {}
    for kind in ("continuous", "discrete"):
        m = rob[kind]
        rows = []
        for j, a in enumerate(m["amplitude_nm"]):
            if a == 0:
                continue
            eta_90 = None
            for i, eta in enumerate(m["eta"]):
                r = m["rejection_ratio"][i][j]
                if r is not None and r <= 0.1:
                    eta_90 = eta
                    break
            unstable = [m["eta"][i] for i in range(len(m["eta"])) if m["status"][i][j] == "unstable"]
            rows.append(
                {
                    "amplitude_nm": a,
                    "eq_4_45_eta": a + rob["eq_4_45"]["rho"],
                    "eta_90pct": eta_90,
                    "unstable_eta": unstable,
                }
            )
        out[kind] = rows
    return out


def default_cache_dir() -> Path:
    """``build/compare-cache`` under the current folder (git-ignored)."""
    return Path("build") / "compare-cache"


def cpu_count() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover (not Linux)
        return max(1, os.cpu_count() or 1)


__all__ = [
    "VARIANTS",
    "CompareConfig",
    "CompareResult",
    "make_config",
    "run_compare",
    "run_job",
]
