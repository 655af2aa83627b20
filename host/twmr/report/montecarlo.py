"""Monte Carlo robustness: N closed-loop runs with sampled uncertainty, batched on numpy, fanned out by Dask.

A ``McSpec`` names everything a run depends on (scenario, design, uncertainty,
seed, controller, duration); ``simulate_runs(spec, runs)`` computes a batch
of run indices at once: the plant (``twmr.sim.batchplant``, RK4 on per-run
parameters and disturbances), the sensor model with per-run IMU bias and
noise, a per-run control delay of whole periods, and the controller: the
fixed-point twin on int64 arrays (``twmr.mirror.batchtwin``, bit-exact to the
firmware's arithmetic), the float discrete OISMC, or the continuous law
re-evaluated every RK4 substep on the true state. Each run reports whether it
stayed upright, whether tilt, position and yaw settled inside the 2 % band
(sample-based: the last sample is inside and the settling time is the first
sample after which it stays inside), IAE per state (rectangle rule on the
samples, as ``twmr.sim.sampled.iae``, up to a fall), peak commanded torque, the
saturation count (the twin's ``saturation_count``; for the float and
continuous laws, clamps at the torque limit) and the time of the fall.

A run depends only on (seed, run index) (``twmr.sim.uncertainty``), so batching,
the number of workers and a re-run of a lost task cannot change a result.
``summarise`` turns the table into the success probability with Wilson and
Clopper-Pearson 95 % intervals, metric quantiles and the worst cases.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from twmr.control.designfile import DesignFile
from twmr.errors import UsageError
from twmr.mirror.batchtwin import BatchTwin
from twmr.sim.batchplant import BatchMatched, BatchParams, BatchPlant, BatchSensors, split_disturbance
from twmr.sim.plant import STATE_NAMES
from twmr.sim.plant import plant as make_plant
from twmr.sim.sampled import FALL_TILT_RAD, substeps_for
from twmr.sim.scenarios import Scenario, scenario
from twmr.sim.sensors import (
    ENC_LSB_RAD,
    HEADING_REF_LSB_RAD,
    PITCH_LSB_RAD,
    POSITION_REF_LSB_M,
    RATE_LSB_RADPS,
    SPEED_LSB_RADPS,
)
from twmr.sim.sensors import TORQUE_LSB_NM as _TORQUE_LSB
from twmr.sim.uncertainty import BIAS_KEYS, COLUMNS, NOISE_CHUNK, NOISE_KEYS, Uncertainty, generator

CONTROLLERS = {
    "twin": "the fixed-point twin (bit-exact to the firmware), on sampled raw sensor integers",
    "float": "the float64 discrete OISMC on the same raw sensor integers",
    "continuous": "the continuous OISMC on the true state, re-evaluated every RK4 substep (<= 1 ms)",
}
#: Outputs whose settling inside the 2 % band decides success.
SETTLE_STATES = (0, 2, 4)
SETTLING_THRESHOLD = 0.02
RESULT_COLUMNS = (
    "run",
    *COLUMNS,
    "balanced",
    "settled",
    "success",
    "t_fail_s",
    *(f"settle_{STATE_NAMES[j]}_s" for j in SETTLE_STATES),
    *(f"iae_{n}" for n in STATE_NAMES),
    "iae_sum",
    "peak_torque_nm",
    "saturation_count",
)


@dataclass(frozen=True)
class McSpec:
    """Everything a Monte Carlo run depends on (picklable: it travels to the Dask workers)."""

    scenario: str
    design: DesignFile
    uncertainty: Uncertainty
    seed: int = 0
    controller: str = "twin"
    duration_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def scen(self) -> Scenario:
        """The scenario."""
        return scenario(self.scenario)

    def run_design(self) -> DesignFile:
        """The design the scenario runs (case 4: pole placement), as ``twmr hil`` uses."""
        sc = self.scen()
        return self.design if sc.nominal == self.design.nominal else self.design.with_(nominal=sc.nominal)

    def steps(self) -> int:
        """Samples per run."""
        dur = self.scen().duration_s if self.duration_s is None else self.duration_s
        return math.floor(dur / self.run_design().ts_s + 1e-9) + 1

    def identity(self) -> dict[str, Any]:
        """JSON-able description (a resumed job must match it)."""
        return {
            "scenario": self.scenario,
            "design_sha256": self.design.sha256(),
            "design_source": self.design.source,
            "uncertainty": self.uncertainty.to_dict(),
            "seed": self.seed,
            "controller": self.controller,
            "duration_s": self.duration_s,
        }


def validate(spec: McSpec) -> None:
    """Refuse what ``simulate_runs`` cannot do, before any worker starts (UsageError / CodegenError)."""
    if spec.controller not in CONTROLLERS:
        raise UsageError(f"unknown controller {spec.controller!r}; known: {', '.join(CONTROLLERS)}")
    sc = spec.scen()
    df = spec.run_design()
    if not make_plant(df.plant).nonlinear:
        raise UsageError(f"plant {df.plant!r} is linear: Monte Carlo samples the nonlinear eq. 3.39 parameters")
    split_disturbance(sc.disturbances)
    if spec.duration_s is not None and not (math.isfinite(spec.duration_s) and spec.duration_s > 0):
        raise UsageError(f"--duration must be positive, got {spec.duration_s}")
    _designs(spec)  # fixed-point / discrete / continuous design refusals surface here
    # Every sampled parameter set must be a valid plant: check the support's corners.
    nom = make_plant(df.plant).params
    lo = {k: spec.uncertainty.dists[f"plant.{k}"].support()[0] for k in ("mw", "mb", "r", "l", "d")}
    hi = {k: spec.uncertainty.dists[f"plant.{k}"].support()[1] for k in ("mw", "mb", "r", "l", "d")}
    for corner in (lo, hi, {**lo, "l": hi["l"]}, {**hi, "l": lo["l"]}):
        _params_for(nom, corner)


def _params_for(nom: Any, f: dict[str, float]) -> Any:
    from twmr.sim.plant import Params

    try:
        return Params(nom.mw_kg * f["mw"], nom.mb_kg * f["mb"], nom.r_m * f["r"], nom.l_m * f["l"], nom.d_m * f["d"],
                      nom.g_mps2)  # fmt: skip
    except UsageError as exc:
        raise UsageError(f"uncertainty: a sampled plant is invalid: {exc}") from None


_DESIGN_CACHE: dict[tuple[str, str], Any] = {}


def _designs_cached(df: DesignFile, controller: str) -> Any:
    key = (df.sha256(), controller)
    if key not in _DESIGN_CACHE:
        _DESIGN_CACHE[key] = _make_design(df, controller)
    return _DESIGN_CACHE[key]


def _make_design(df: DesignFile, controller: str) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if controller == "twin":
            from twmr.fixedpoint.formats import fixed_point_design

            return fixed_point_design(df)
        if controller == "float":
            from twmr.fixedpoint.formats import discrete_from_file

            return discrete_from_file(df)
        from twmr.report.variants import continuous_design

        return continuous_design(df)


def _designs(spec: McSpec) -> Any:
    return _designs_cached(spec.run_design(), spec.controller)


# ------------------------------------------------------------------------------- controllers ----
class _TwinCtrl:
    def __init__(self, fx: Any, b: int) -> None:
        self.bt = BatchTwin(fx, b)

    def __call__(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tq = self.bt.step(raw)
        return tq[0] * _TORQUE_LSB, tq[1] * _TORQUE_LSB

    def saturations(self) -> np.ndarray:
        return self.bt.saturation_count


class _FloatCtrl:
    """``FloatRawController`` on B runs (decode with the design's nominal geometry, then the float OISMC)."""

    def __init__(self, dd: Any, b: int) -> None:
        p = dd.plant.params
        self.r, self.d = p.r_m, p.d_m
        c = dd.cont
        self.neg_k = -dd.k
        self.g, self.g_phi, self.g_gam, self.m = dd.g, dd.g_phi, dd.g_gam, dd.m
        self.eta, self.k_s, self.delta, self.smoothing, self.sliding = c.eta, c.k_s, c.delta, c.smoothing, c.sliding
        self.limit = c.torque_limit_nm
        if dd.disturbance_estimate:
            raise UsageError("--controller float: disturbance_estimate = true has no batch implementation")
        self.s = np.zeros((b, 2))
        self.p = np.zeros((b, 2))
        self.primed = False
        self.sat = np.zeros(b, dtype=np.int64)

    def _decode(self, raw: np.ndarray) -> np.ndarray:
        r = self.r
        pitch = raw[:, 0] * PITCH_LSB_RAD
        rate = raw[:, 1] * RATE_LSB_RADPS
        enc_mean = 0.5 * (raw[:, 3] + raw[:, 4]) * ENC_LSB_RAD
        spd_mean = 0.5 * (raw[:, 5] + raw[:, 6]) * SPEED_LSB_RADPS
        return np.stack(
            [
                pitch,
                rate,
                r * (enc_mean + pitch) - raw[:, 7] * POSITION_REF_LSB_M,
                r * (spd_mean + rate),
                r * (raw[:, 3] - raw[:, 4]) * ENC_LSB_RAD / self.d - raw[:, 8] * HEADING_REF_LSB_RAD,
                raw[:, 2] * RATE_LSB_RADPS,
            ],
            axis=1,
        )

    def __call__(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = self._decode(raw)
        u_e = e @ self.neg_k.T
        if self.sliding:
            s = self.s + e @ self.g.T - self.p if self.primed else np.zeros_like(self.s)
            u_s = -(self.eta * _smooth(s, self.delta, self.smoothing) + self.k_s * s) @ self.m.T
        else:
            s = np.zeros_like(self.s)
            u_s = np.zeros_like(self.s)
        u = u_e + u_s
        if self.limit is not None:
            self.sat += (np.abs(u) > self.limit).sum(axis=1)
            u = np.clip(u, -self.limit, self.limit)
        self.s = s
        self.p = e @ self.g_phi.T + u_e @ self.g_gam.T
        self.primed = True
        return u[:, 0], u[:, 1]

    def saturations(self) -> np.ndarray:
        return self.sat


def _smooth(s: np.ndarray, delta: float, kind: str) -> np.ndarray:
    """``twmr.control.design.smooth`` row by row."""
    norm = np.hypot(s[:, 0], s[:, 1])[:, None]
    if kind == "relay":
        return s / (norm + delta)
    safe = np.where(norm == 0.0, 1.0, norm)
    if kind == "sign":
        out = s / safe
    elif kind == "saturation":
        out = s / np.maximum(safe, delta)
    else:  # tanh
        out = s * (np.tanh(norm / delta) / safe)
    return np.where(norm == 0.0, 0.0, out)


# ----------------------------------------------------------------------------------- the runs ----
def _samples(spec: McSpec, runs: np.ndarray, nominal_amp: float) -> tuple[list[dict[str, float]], list[Any]]:
    values, rngs = [], []
    for k in runs:
        rng = generator(spec.seed, int(k))
        values.append(spec.uncertainty.sample_from(rng, nominal_amp))
        rngs.append(rng)
    return values, rngs


def simulate_runs(spec: McSpec, runs: np.ndarray | list[int]) -> dict[str, np.ndarray]:
    """Runs ``runs`` (indices) of ``spec`` at once; returns ``RESULT_COLUMNS`` -> (B,) arrays."""
    runs = np.asarray(runs, dtype=np.int64)
    b = int(runs.shape[0])
    sc = spec.scen()
    df = spec.run_design()
    pl = make_plant(df.plant)
    nom = pl.params
    ts = df.ts_s
    n = spec.steps()
    sin, _ = split_disturbance(sc.disturbances)
    nominal_amp = sin.amp_left if sin is not None else 0.0
    values, rngs = _samples(spec, runs, nominal_amp)
    col = {c: np.array([v[c] for v in values]) for c in COLUMNS}
    params = BatchParams(
        nom.mw_kg * col["mw_factor"],
        nom.mb_kg * col["mb_factor"],
        nom.r_m * col["r_factor"],
        nom.l_m * col["l_factor"],
        nom.d_m * col["d_factor"],
        g_mps2=nom.g_mps2,
    )
    amp_spec = spec.uncertainty.dists["disturbance.matched_amplitude_nm"]
    own_amp = amp_spec.kind == "fixed" and math.isnan(amp_spec.a)
    dphi = col["matched_phase_rad"]
    if sin is not None:
        matched = BatchMatched(
            np.full(b, sin.amp_left) if own_amp else col["matched_amplitude_nm"],
            np.full(b, sin.amp_right) if own_amp else col["matched_amplitude_nm"],
            sin.phase_left + dphi,
            sin.phase_right + dphi,
            sin.omega_rps,
        )
    else:
        a = col["matched_amplitude_nm"]
        matched = BatchMatched(a, a, 0.0 + dphi, -math.pi / 2 + dphi, 1.0)
    continuous = spec.controller == "continuous"
    n_sub = substeps_for(ts)
    # The continuous law acts every substep: the plant then steps one substep at a time.
    plant = BatchPlant(params, sc.disturbances, ts / n_sub if continuous else ts, matched=matched,
                       substeps=1 if continuous else n_sub)  # fmt: skip
    sensors = BatchSensors(params.r_m, params.d_m)
    bias = tuple(col[k] for k in BIAS_KEYS)
    std = tuple(col[k] for k in NOISE_KEYS)
    noisy = spec.uncertainty.noisy and not continuous
    delay = col["delay_periods"].astype(np.int64)
    dmax = int(delay.max()) if b and not continuous else 0
    design = _designs(spec)
    ctrl: Any
    if spec.controller == "twin":
        ctrl = _TwinCtrl(design, b)
    elif spec.controller == "float":
        ctrl = _FloatCtrl(design, b)
    else:
        ctrl = None

    x0 = sc.x0
    x = tuple(np.full(b, float(x0[j])) for j in range(6))
    sched = sc.setpoints.schedule
    t_step = max((t for t, _, _ in sched), default=0.0)
    ref_end = sc.setpoints.x_ref(n * ts)
    k_step = max(0, math.ceil(t_step / ts - 1e-9))
    amp = np.zeros((3, b))
    last_out = np.full((3, b), -1, dtype=np.int64)
    iae = np.zeros((6, b))
    peak = np.zeros(b)
    alive = np.ones(b, dtype=bool)
    t_fail = np.full(b, np.nan)
    hist = np.zeros((dmax + 1, 2, b))
    ar = np.arange(b)
    noise = np.zeros((b, 0, 3))
    sat_cont = np.zeros(b, dtype=np.int64)
    if continuous:
        cd = design
        zeta = np.zeros((2, b))
        gx0 = cd.g @ np.asarray(x0, dtype=float)
        gb_inv, ga, gbm = cd.gb_inv, cd.g @ cd.plant.a, cd.g @ cd.plant.b
    refs = [sc.setpoints.at(k * ts) for k in range(n)]
    for k in range(n):
        t = k * ts
        pos, head = refs[k]
        if k == k_step:
            for i, j in enumerate(SETTLE_STATES):
                amp[i] = np.abs(ref_end[j] - x[j])
        if continuous:
            ul, ur = _continuous_law(cd, x, zeta, gx0, gb_inv, pos, head)
            sat_cont += (np.abs(ul) > (cd.torque_limit_nm or np.inf)) + (np.abs(ur) > (cd.torque_limit_nm or np.inf))
            if cd.torque_limit_nm is not None:
                ul = np.clip(ul, -cd.torque_limit_nm, cd.torque_limit_nm)
                ur = np.clip(ur, -cd.torque_limit_nm, cd.torque_limit_nm)
        else:
            if noisy and k % NOISE_CHUNK == 0:
                m = min(NOISE_CHUNK, n - k)
                noise = np.stack([g.standard_normal((m, 3)) for g in rngs]) if b else np.zeros((0, m, 3))
            if noisy:
                kc = k % NOISE_CHUNK
                imu = tuple(bias[i] + std[i] * noise[:, kc, i] for i in range(3))
            else:
                imu = bias
            raw = sensors.measure_rows(x, pos, head, imu)
            ul, ur = ctrl(raw)
        # metrics at sample k (states the sensors saw, torque commanded)
        live = alive.astype(np.float64)
        ref = (0.0, 0.0, pos, 0.0, head, 0.0)
        for j in range(6):
            iae[j] += np.abs(x[j] - ref[j]) * live
        peak = np.maximum(peak, np.maximum(np.abs(ul), np.abs(ur)) * live)
        if k >= k_step:
            for i, j in enumerate(SETTLE_STATES):
                outside = np.abs(x[j] - ref_end[j]) > SETTLING_THRESHOLD * amp[i]
                last_out[i] = np.where(outside, k, last_out[i])
        if k + 1 >= n:
            break
        if continuous:
            xn = x
            for i in range(n_sub):
                t_i = t + i * plant.h
                if i > 0:
                    ul, ur = _continuous_law(cd, xn, zeta, gx0, gb_inv, pos, head)
                    if cd.torque_limit_nm is not None:
                        ul = np.clip(ul, -cd.torque_limit_nm, cd.torque_limit_nm)
                        ur = np.clip(ur, -cd.torque_limit_nm, cd.torque_limit_nm)
                ue = _nominal(cd, xn, pos, head)
                xs = np.stack(xn)
                zeta = zeta + plant.h * (ga @ xs + gbm @ ue)
                xn = plant.advance_rows(t_i, xn, ul, ur)
        else:
            if dmax == 0:
                al, arr = ul, ur
            else:
                hist[k % (dmax + 1), 0] = ul
                hist[k % (dmax + 1), 1] = ur
                slot = (k - delay) % (dmax + 1)
                started = k >= delay
                al = np.where(started, hist[slot, 0, ar], 0.0)
                arr = np.where(started, hist[slot, 1, ar], 0.0)
            xn = plant.advance_rows(t, x, al, arr)
        with np.errstate(invalid="ignore"):
            up = np.abs(xn[0]) < FALL_TILT_RAD
            for j in range(1, 6):
                up &= np.isfinite(xn[j])
        fell = alive & ~up
        if fell.any():
            t_fail[fell] = (k + 1) * ts
            alive &= ~fell
        x = xn if alive.all() else tuple(np.where(alive, xn[j], x[j]) for j in range(6))

    iae *= ts
    settle = np.full((3, b), np.nan)
    settled_all = alive.copy()
    for i in range(3):
        has_step = amp[i] > 0
        ok = last_out[i] < n - 1
        settle[i] = np.where(has_step & ok & alive, (last_out[i] + 1) * ts - k_step * ts, np.nan)
        settled_all &= ok | ~has_step
    sat = sat_cont if continuous else ctrl.saturations()
    out: dict[str, np.ndarray] = {"run": runs}
    out.update(col)
    out["balanced"] = alive
    out["settled"] = settled_all
    out["success"] = alive & settled_all
    out["t_fail_s"] = t_fail
    for i, j in enumerate(SETTLE_STATES):
        out[f"settle_{STATE_NAMES[j]}_s"] = settle[i]
    for j, name in enumerate(STATE_NAMES):
        out[f"iae_{name}"] = iae[j]
    out["iae_sum"] = iae.sum(axis=0)
    out["peak_torque_nm"] = peak
    out["saturation_count"] = np.asarray(sat, dtype=np.int64).copy()
    return out


def _nominal(cd: Any, x: Any, pos: float, head: float) -> np.ndarray:
    e = np.stack([x[0], x[1], x[2] - pos, x[3], x[4] - head, x[5]])
    return -cd.k @ e


def _continuous_law(
    cd: Any, x: Any, zeta: np.ndarray, gx0: np.ndarray, gb_inv: np.ndarray, pos: float, head: float
) -> tuple[np.ndarray, np.ndarray]:
    """``simulate.ContinuousController.control`` on rows (before the torque limit)."""
    u = _nominal(cd, x, pos, head)
    if cd.sliding:
        xs = np.stack(x)
        s = (cd.g @ xs - gx0[:, None] - zeta).T
        u = u - gb_inv @ (cd.eta * _smooth(s, cd.delta, cd.smoothing) + cd.k_s * s).T
    return u[0], u[1]


# ------------------------------------------------------------------------------------ summary ----
def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def clopper_pearson(successes: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval."""
    from scipy.stats import beta

    lo = 0.0 if successes == 0 else float(beta.ppf(alpha / 2, successes, n - successes + 1))
    hi = 1.0 if successes == n else float(beta.ppf(1 - alpha / 2, successes + 1, n - successes))
    return lo, hi


QUANTILES = (0.05, 0.5, 0.95, 0.99)
METRICS = ("iae_sum", *(f"iae_{n}" for n in STATE_NAMES), "peak_torque_nm", "saturation_count",
           *(f"settle_{STATE_NAMES[j]}_s" for j in SETTLE_STATES), "t_fail_s")  # fmt: skip


def concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One table from batch tables, sorted by run index."""
    if not parts:
        return {c: np.zeros(0) for c in RESULT_COLUMNS}
    table = {c: np.concatenate([p[c] for p in parts]) for c in RESULT_COLUMNS}
    order = np.argsort(table["run"], kind="stable")
    return {c: v[order] for c, v in table.items()}


def summarise(table: dict[str, np.ndarray], *, worst: int = 5) -> dict[str, Any]:
    """Success probability with 95 % intervals, metric quantiles, failure counts, the worst runs (indices)."""
    n = int(table["run"].shape[0])
    succ = int(table["success"].sum())
    out: dict[str, Any] = {
        "runs": n,
        "successes": succ,
        "balanced": int(table["balanced"].sum()),
        "settled": int(table["settled"].sum()),
        "success_probability": succ / n if n else math.nan,
        "wilson_95": list(wilson(succ, n)),
        "clopper_pearson_95": list(clopper_pearson(succ, n)) if n else [0.0, 1.0],
        "quantiles": {},
    }
    for m in METRICS:
        v = table[m].astype(np.float64)
        v = v[np.isfinite(v)]
        out["quantiles"][m] = (
            {
                "count": int(v.size),
                **{f"p{round(q * 100)}": float(np.quantile(v, q)) for q in QUANTILES},
                "max": float(v.max()),
            }
            if v.size
            else {"count": 0}
        )
    # Worst first: falls (earliest first), then runs that did not settle, then the largest IAE sum.
    fell = ~table["balanced"]
    key = np.where(fell, 0, np.where(~table["settled"], 1, 2))
    tf = np.where(fell, table["t_fail_s"], 0.0)
    order = np.lexsort((-table["iae_sum"], tf, key))
    out["worst"] = [int(table["run"][i]) for i in order[:worst]]
    return out
