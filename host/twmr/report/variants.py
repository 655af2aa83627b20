"""One variant of the thesis controller on one scenario: continuous, float discrete or fixed-point twin, as a job.

``run_job`` is the ``twmr.report.sweep`` runner of ``twmr compare``: a job names the
design (``design_dict``), the scenario (``scenario_spec``, possibly with a
scaled matched disturbance or another initial yaw) and the variant; the
outcome carries its status (``ok``, ``not-settled``, ``unstable`` when the
robot falls, ``refused`` when the design cannot be discretised or implemented
in fixed point), its ``twmr.sim.metrics`` and the trajectories asked for. The
hash of this module's source is part of every cache key.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from twmr.control.design import EtaBelowBoundWarning, OismcDesign, place_gain
from twmr.control.design import design as continuous_design_fn
from twmr.control.designfile import DesignFile
from twmr.control.discrete import TS_MAX_S, TS_MIN_S, DiscreteDesign, sampled_lqr_weights, zoh
from twmr.errors import DesignError, ParameterError, SimulationDiverged, TwmrError, UsageError
from twmr.fixedpoint.formats import FixedPointDesign, discrete_from_file, fixed_point_design
from twmr.mirror.twin import TwinController
from twmr.report.sweep import Job, Outcome
from twmr.sim.continuous import SimResult, simulate
from twmr.sim.disturbances import Disturbances, MatchedSinusoid
from twmr.sim.metrics import ControllerMetrics, evaluate
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import FloatRawController, SampledResult, simulate_sampled
from twmr.sim.scenarios import Scenario, scenario
from twmr.sim.sensors import TORQUE_LSB_NM, RawInput

#: Sample times the float discrete controller accepts here (the adapter below goes under 1 ms).
DISCRETE_TS_RANGE_S = (0.0005, TS_MAX_S)
#: Sample times the fixed-point twin, the generated C and the firmware support (issue 3: 1-20 ms).
FIXED_TS_RANGE_S = (TS_MIN_S, TS_MAX_S)
#: Word lengths the twin accepts in a sweep (the C core builds 16 and 32 only).
WORD_RANGE = (8, 32)
#: Word lengths the generated C supports.
C_WORD_BITS = (16, 32)
#: Output grid of the continuous runs (s): fine enough to resolve the relay's chattering.
DT_OUT_S = 0.001
OUTPUT_STATES = ("tilt", "position", "yaw")


# ----------------------------------------------------------------------- designs and scenarios ----
def design_dict(df: DesignFile) -> dict[str, Any]:
    """The design's values (no ``source``), the form jobs carry and hash."""
    d = asdict(df)
    d.pop("source")
    return d


def design_from(d: dict[str, Any]) -> DesignFile:
    """Inverse of ``design_dict``."""
    return DesignFile(**d, source="design")


def for_scenario(df: DesignFile, scen: Scenario) -> DesignFile:
    """The design with the scenario's nominal law (case 4 uses pole placement, as ``twmr verify`` does)."""
    return df if df.nominal == scen.nominal else df.with_(nominal=scen.nominal)


def continuous_design(df: DesignFile, *, sliding: bool = True) -> OismcDesign:
    """The continuous design matching design file ``df`` (same weights, gains, torque limit)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EtaBelowBoundWarning)
        return continuous_design_fn(
            make_plant(df.plant),
            nominal=df.nominal,  # type: ignore[arg-type]
            q=df.q,
            r=df.r,
            poles=df.poles_complex,
            eta=df.eta,
            k_s=df.k,
            delta=df.delta,
            smoothing=df.smoothing,  # type: ignore[arg-type]
            sliding=sliding,
            torque_limit_nm=df.torque_limit_nm,
        )


def discrete_design_for(df: DesignFile, *, sliding: bool = True) -> DiscreteDesign:
    """The float discrete design of ``df`` at its Ts, also below the 1 ms floor of ``twmr.control.discrete``.

    From 1 ms up this is ``twmr.fixedpoint.formats.discrete_from_file`` (the firmware's own path). Below 1 ms
    ``twmr.control.discrete.discretise`` refuses, so this adapter repeats its few lines (ZOH, the sampled-data
    LQR cost or the mapped poles, the stability check) without the range check; a test checks that
    both agree at 1 ms and 5 ms.

    Raises
    ------
    CodegenError, DesignError
        when the design cannot be discretised (unstable nominal loop, bad parameters).
    """
    d = df if df.sliding == sliding else df.with_(sliding=sliding)
    if d.ts_s >= TS_MIN_S - 1e-12:
        return discrete_from_file(d)
    return _discretise_below_floor(d)


def _discretise_below_floor(d: DesignFile) -> DiscreteDesign:
    cont = continuous_design(d, sliding=d.sliding)
    a, b = cont.plant.a, cont.plant.b
    phi, gam = zoh(a, b, d.ts_s)
    if d.method == "emulated":
        k = cont.k.copy()
    elif d.nominal == "lqr":
        qc, rc = np.diag(d.q), np.diag(d.r)
        if d.lqr_weights == "sampled":
            qd, rd, nd = sampled_lqr_weights(a, b, qc, rc, d.ts_s)
        else:
            qd, rd, nd = qc * d.ts_s, rc * d.ts_s, np.zeros(b.shape)
        import control  # python-control imports matplotlib: only when a gain is computed

        kd, _, _ = control.dlqr(phi, gam, qd, rd, nd)
        k = np.asarray(kd, dtype=float)
    else:
        zp = tuple(complex(np.exp(p * d.ts_s)) for p in d.poles_complex)
        k = place_gain(phi, gam, zp)
    dd = DiscreteDesign(cont, float(d.ts_s), phi, gam, k, d.method, d.lqr_weights, d.disturbance_estimate)  # type: ignore[arg-type]
    if not dd.spectral_radius() < 1.0:
        raise DesignError(f"the discrete nominal loop is unstable at Ts = {d.ts_s * 1e3:g} ms")
    return dd


def scenario_spec(name: str, *, matched_amplitude: float | None = None, yaw0: float | None = None) -> dict[str, Any]:
    """A JSON-able description of a (possibly modified) scenario; ``build_scenario`` makes it."""
    spec: dict[str, Any] = {"name": name}
    if matched_amplitude is not None:
        spec["matched_amplitude"] = float(matched_amplitude)
    if yaw0 is not None:
        spec["yaw0"] = float(yaw0)
    spec["repr"] = repr(build_scenario(spec))
    return spec


def build_scenario(spec: dict[str, Any]) -> Scenario:
    """The scenario of ``spec``: a named one, its matched sinusoid scaled to ``matched_amplitude`` N*m on
    both wheels (added if it has none), its initial yaw replaced by ``yaw0``."""
    scen = scenario(spec["name"])
    if "matched_amplitude" in spec:
        a = float(spec["matched_amplitude"])
        dist = scen.disturbances
        parts = dist.parts if isinstance(dist, Disturbances) else (dist,)
        new = [replace(p, amp_left=a, amp_right=a) if isinstance(p, MatchedSinusoid) else p for p in parts]
        if not any(isinstance(p, MatchedSinusoid) for p in parts):
            new.append(MatchedSinusoid(a, a))
        scen = replace(scen, disturbances=Disturbances(tuple(new)), name=f"{scen.name}@xi={a:g}")
    if "yaw0" in spec:
        x0 = list(scen.x0)
        x0[4] = float(spec["yaw0"])
        scen = replace(scen, x0=tuple(x0), name=f"{scen.name}@yaw0={x0[4]:g}")
    return scen


# ------------------------------------------------------------------------------------ the runs ----
class _SlidingRecorder:
    """Wraps a raw controller and records its sliding variable after each call (SampledResult has none)."""

    def __init__(self, ctrl: Any, s_of: Any) -> None:
        self.ctrl = ctrl
        self.s_of = s_of
        self.s: list[tuple[float, float]] = []

    def __call__(self, raw: RawInput) -> Sequence[float]:
        u = self.ctrl(raw)
        self.s.append(self.s_of())
        return u


def as_sim_result(res: SampledResult, s: np.ndarray, controller: str) -> SimResult:
    """A sampled run as a ``SimResult`` (for ``twmr.sim.metrics.evaluate`` and ``twmr.report.figures``)."""
    return SimResult(res.scenario, res.plant, controller, res.t, res.x, res.u, np.asarray(s, dtype=float), res.x_ref)


def classify(m: ControllerMetrics) -> tuple[str, str | None]:
    """("ok", None), or ("not-settled", which outputs left the 2 % band) for a run that stayed upright."""
    bad = []
    for st in OUTPUT_STATES:
        info = m.states[st].step
        if info is not None and info.settling_time_s is None:
            bad.append(st)
    if bad:
        return "not-settled", f"{', '.join(bad)} not inside the 2 % band at the end of the run"
    return "ok", None


def run_float_sampled(df: DesignFile, scen: Scenario, *, sliding: bool = True) -> tuple[SimResult, DiscreteDesign]:
    """The float discrete controller of ``df`` on the sampled simulator, with its sliding variable."""
    dd = discrete_design_for(df, sliding=sliding)
    ctrl = FloatRawController(dd)
    rec = _SlidingRecorder(ctrl, lambda: (float(ctrl.ctrl.s[0]), float(ctrl.ctrl.s[1])))
    res = simulate_sampled(make_plant(df.plant), scen, rec, df.ts_s, name="discrete")
    return as_sim_result(res, np.array(rec.s), "discrete" if sliding else "baseline-discrete"), dd


class _Shadow:
    """The float discrete controller fed the twin's own inputs: the per-step cost of the fixed-point arithmetic."""

    def __init__(self, dd: DiscreteDesign) -> None:
        self.ctrl = FloatRawController(dd)
        self.u: list[tuple[float, float]] = []

    def __call__(self, raw: RawInput) -> None:
        u = self.ctrl(raw)
        self.u.append((float(u[0]), float(u[1])))


def run_twin_sampled(
    df: DesignFile, scen: Scenario, *, record: bool = False, shadow: bool = False
) -> tuple[SimResult, FixedPointDesign, TwinController, np.ndarray | None]:
    """The fixed-point twin of ``df`` on the sampled simulator, with its sliding variable (N*m*s).

    With ``shadow`` the float discrete controller also runs on the twin's inputs (same trajectory);
    its torques are returned as the fourth item (N x 2), else None.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fx = fixed_point_design(df)
    twin = TwinController(fx, record=record)
    lsb = 2.0**-fx.s_frac
    sh = _Shadow(fx.dd) if shadow else None

    def s_now() -> tuple[float, float]:
        return twin.st.s[0] * lsb, twin.st.s[1] * lsb

    def both(raw: RawInput) -> Sequence[float]:
        u = twin(raw)
        if sh is not None:
            sh(raw)
        return u

    rec = _SlidingRecorder(both, s_now)
    res = simulate_sampled(make_plant(df.plant), scen, rec, df.ts_s, name="twin")
    u_sh = np.array(sh.u) if sh is not None else None
    return as_sim_result(res, np.array(rec.s), "twin"), fx, twin, u_sh


def c_core_mismatches(df: DesignFile, twin: TwinController) -> dict[str, Any]:
    """Replay a recorded twin run through the compiled C core (``twmr.target.verify``'s harness); count mismatches.

    Every step's (input, state before) goes through ``oismc_step`` in C; a mismatch is a step where any
    output or state word differs from the twin's. The harness must have been built beforehand
    (``prepare_c_harness``): workers only reuse it.
    """
    from twmr.target import verify as verify

    exe = verify.build_harness(verify.config_dir(df))
    vectors = verify.trajectory_vectors(twin)
    c_out = verify.run_harness(exe, vectors)
    tw = np.array([[*o, df.word_bits] for o in twin.outputs], dtype=np.int64)
    tw[:, list(verify.UNSIGNED_RESULTS)] &= 0xFFFFFFFF
    bad, examples = verify.compare("closed loop", c_out, tw, limit=3)
    return {
        "steps": int(vectors.shape[0]),
        "mismatches": bad,
        "examples": [f"step {m.index}: {m.word} C {m.c} twin {m.twin}" for m in examples],
    }


def prepare_c_harness(designs: Sequence[DesignFile]) -> dict[str, str]:
    """Generate the constants and build the C harness of each design once (before workers need them).

    Returns ``{sha256: reason}`` for designs whose harness cannot be built (no gcc, build failure).
    """
    from twmr.target import verify as verify

    failed: dict[str, str] = {}
    for df in {d.sha256(): d for d in designs}.values():
        try:
            verify.build_harness(verify.config_dir(df))
        except TwmrError as exc:
            failed[df.sha256()] = str(exc).splitlines()[0]
    return failed


def _arrays(r: SimResult, keep: str) -> dict[str, np.ndarray]:
    if keep == "all":
        return {"t": r.t, "x": r.x, "u": r.u, "s": r.s, "x_ref": r.x_ref}
    if keep == "x":
        return {"t": r.t, "x": r.x}
    return {}


def _extra_common(r: SimResult) -> dict[str, Any]:
    return {"s_peak_norm": float(np.max(np.hypot(r.s[:, 0], r.s[:, 1]))) if len(r.s) else 0.0}


def run_job(job: Job) -> Outcome:
    """Run one comparison job (the ``twmr.report.sweep`` runner): never raises for an expected failure.

    Kinds: ``continuous`` (solve_ivp), ``discrete`` (float discrete), ``twin`` (fixed point). Params:
    ``design`` (``design_dict``), ``scenario`` (``scenario_spec``), ``sliding``, ``keep``
    (``all`` / ``x`` / ``none``: which arrays to return), ``dt_out_s`` (continuous), ``c_check`` (twin:
    replay through the C core).
    """
    p = job.params
    t0 = time.process_time()
    df = design_from(p["design"])
    scen = build_scenario(p["scenario"])
    sliding = bool(p.get("sliding", True))
    keep = str(p.get("keep", "none"))
    extra: dict[str, Any] = {}
    u_sh: np.ndarray | None = None
    try:
        if job.kind == "continuous":
            d = continuous_design(df, sliding=sliding)
            r = simulate(d, scen, dt_out_s=float(p.get("dt_out_s", DT_OUT_S)))
            r = replace(r, controller="continuous" if sliding else "baseline")
            extra["eta_bound_eq_4_45"] = d.eta_bound
        elif job.kind == "discrete":
            r, dd = run_float_sampled(df, scen, sliding=sliding)
            extra["spectral_radius"] = dd.spectral_radius()
            extra["reaching_gain"] = dd.reaching_gain()
        elif job.kind == "twin":
            r, fx, twin, u_sh = run_twin_sampled(df, scen, record=bool(p.get("c_check")), shadow=bool(p.get("shadow")))
            if u_sh is not None:
                err = np.abs(r.u - u_sh)
                extra["rounding"] = {
                    "max_abs_torque_err_nm": float(err.max()),
                    "rms_torque_err_nm": float(np.sqrt(np.mean(err**2))),
                    "max_abs_torque_err_lsb": float(err.max() / TORQUE_LSB_NM),
                    "steps": len(err),
                }
            extra["saturation_count"] = int(twin.st.saturation_count)
            extra["s_frac"] = fx.s_frac
            extra["formats"] = {k: v.frac for k, v in fx.signals.items()}
            extra["reaching_gain"] = fx.dd.reaching_gain()
            if p.get("c_check"):
                try:
                    extra["c_core"] = c_core_mismatches(df, twin)
                except TwmrError as exc:
                    extra["c_core"] = {"skipped": str(exc).splitlines()[0]}
        else:
            raise UsageError(f"unknown job kind {job.kind!r}")
    except SimulationDiverged as exc:
        return Outcome(
            {
                "status": "unstable",
                "reason": str(exc),
                "metrics": None,
                "extra": extra,
                "cpu_s": time.process_time() - t0,
            }
        )
    except (DesignError, ParameterError, TwmrError) as exc:
        # A design the discretisation or the fixed-point generator refuses (Ts, word length, formats).
        return Outcome(
            {
                "status": "refused",
                "reason": str(exc),
                "metrics": None,
                "extra": extra,
                "cpu_s": time.process_time() - t0,
            }
        )
    m = evaluate(r)
    status, reason = classify(m)
    extra.update(_extra_common(r))
    data = {
        "status": status,
        "reason": reason,
        "metrics": m.to_dict(),
        "extra": extra,
        "cpu_s": time.process_time() - t0,
    }
    arrays = _arrays(r, keep)
    if job.kind == "twin" and u_sh is not None and keep == "all":
        arrays["u_shadow"] = u_sh
    return Outcome(data, arrays)
