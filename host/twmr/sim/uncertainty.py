"""Monte Carlo uncertainty: what ``twmr montecarlo`` samples, read from a TOML file (design/uncertainty.toml).

Every quantity is a distribution::

    name = 1.0                                          # fixed
    name = { dist = "uniform", low = 0.9, high = 1.1 }
    name = { dist = "normal", mean = 0.0, std = 0.01 }  # optional low / high: clipped
    name = { dist = "choice", values = [0, 1, 2], weights = [0.5, 0.3, 0.2] }

Tables and keys (all optional; a missing key is its nominal value):

``[plant]`` ``mw``, ``mb``, ``r``, ``l``, ``d``: factors on the design plant's
nominal Mw, Mb, R, L, D (the robot is the design's, off by these factors).
``[disturbance]`` ``matched_amplitude_nm`` (both wheels' matched sinusoid
amplitude, replacing the scenario's; a scenario without one gets
``xi = a [sin t, sin(t - pi/2)]``), ``matched_phase_rad`` (added to both
wheels' phases). ``[sensors]`` constant biases ``tilt_bias_rad``,
``tilt_rate_bias_radps``, ``yaw_rate_bias_radps`` and white-noise standard
deviations per sample ``tilt_noise_rad``, ``tilt_rate_noise_radps``,
``yaw_rate_noise_radps`` (added before quantisation). ``[timing]``
``delay_periods``: whole control periods between the sensor sample and the
torque that acts on it (0 = the torque acts in the same period, as in the
HIL lockstep).

Reproducibility: run k of seed S draws its values from
``numpy.random.default_rng([S, k])`` in the fixed order of ``QUANTITIES``,
then its sensor noise from the same generator in chunks of ``NOISE_CHUNK``
samples. A run therefore does not depend on N, the batch size, the worker or
the order: ``--run-index K`` recomputes exactly run K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from twmr.errors import UsageError
from twmr.files import REPO_ROOT, read_toml, source_name

DEFAULT_UNCERTAINTY_PATH = REPO_ROOT / "design" / "uncertainty.toml"
#: (table, key, unit, lower bound of the support (inclusive unless noted), nominal value).
QUANTITIES: tuple[tuple[str, str, str, float, float], ...] = (
    ("plant", "mw", "x nominal", 0.0, 1.0),
    ("plant", "mb", "x nominal", 0.0, 1.0),
    ("plant", "r", "x nominal", 0.0, 1.0),
    ("plant", "l", "x nominal", 0.0, 1.0),
    ("plant", "d", "x nominal", 0.0, 1.0),
    ("disturbance", "matched_amplitude_nm", "N*m", 0.0, math.nan),
    ("disturbance", "matched_phase_rad", "rad", -math.inf, 0.0),
    ("sensors", "tilt_bias_rad", "rad", -math.inf, 0.0),
    ("sensors", "tilt_rate_bias_radps", "rad/s", -math.inf, 0.0),
    ("sensors", "yaw_rate_bias_radps", "rad/s", -math.inf, 0.0),
    ("sensors", "tilt_noise_rad", "rad", 0.0, 0.0),
    ("sensors", "tilt_rate_noise_radps", "rad/s", 0.0, 0.0),
    ("sensors", "yaw_rate_noise_radps", "rad/s", 0.0, 0.0),
    ("timing", "delay_periods", "periods", 0.0, 0.0),
)
NAMES = tuple(f"{t}.{k}" for t, k, *_ in QUANTITIES)
#: Column names of the samples (CSV headers): table_key.
COLUMNS = tuple(f"{k}_factor" if t == "plant" else k for t, k, *_ in QUANTITIES)
#: Longest control delay accepted, periods.
MAX_DELAY_PERIODS = 20
#: Sensor noise is drawn per run in chunks of this many samples.
NOISE_CHUNK = 256
_DISTS = ("uniform", "normal", "choice")


@dataclass(frozen=True)
class Dist:
    """One distribution (``kind`` fixed / uniform / normal / choice) with its numbers."""

    kind: str
    a: float = 0.0  # fixed value, uniform low, normal mean
    b: float = 0.0  # uniform high, normal std
    low: float = -math.inf  # normal clip
    high: float = math.inf
    values: tuple[float, ...] = ()
    weights: tuple[float, ...] = ()

    def draw(self, rng: np.random.Generator) -> float:
        """One value (every kind consumes the generator, a fixed one too, so keys stay aligned)."""
        u = float(rng.random())
        if self.kind == "fixed":
            return self.a
        if self.kind == "uniform":
            return self.a + (self.b - self.a) * u
        if self.kind == "normal":
            z = float(rng.standard_normal())
            return min(max(self.a + self.b * z, self.low), self.high)
        cum = np.cumsum(self.weights)
        return float(self.values[int(np.searchsorted(cum, u * cum[-1], side="right").clip(0, len(self.values) - 1))])

    def support(self) -> tuple[float, float]:
        """(min, max) of the values it can produce."""
        if self.kind == "fixed":
            return self.a, self.a
        if self.kind == "uniform":
            return self.a, self.b
        if self.kind == "normal":
            return (self.low, self.high) if self.b > 0 else (self.a, self.a)
        return min(self.values), max(self.values)

    def to_dict(self) -> dict[str, Any]:
        """The TOML form."""
        if self.kind == "fixed":
            return {"dist": "fixed", "value": self.a}
        if self.kind == "uniform":
            return {"dist": "uniform", "low": self.a, "high": self.b}
        if self.kind == "normal":
            d: dict[str, Any] = {"dist": "normal", "mean": self.a, "std": self.b}
            if math.isfinite(self.low):
                d["low"] = self.low
            if math.isfinite(self.high):
                d["high"] = self.high
            return d
        return {"dist": "choice", "values": list(self.values), "weights": list(self.weights)}


def _num(where: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise UsageError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def parse_dist(where: str, v: object) -> Dist:
    """A ``Dist`` from its TOML value; UsageError naming ``where`` otherwise."""
    if not isinstance(v, dict):
        return Dist("fixed", _num(where, v))
    kind = v.get("dist")
    allowed = {"uniform": {"low", "high"}, "normal": {"mean", "std", "low", "high"}, "choice": {"values", "weights"}}
    if kind not in allowed:
        raise UsageError(f"{where}: dist must be one of {', '.join(_DISTS)}, got {kind!r}")
    extra = set(v) - allowed[kind] - {"dist"}
    if extra:
        raise UsageError(f"{where}: unknown key(s) {', '.join(sorted(extra))} for dist = {kind!r}")
    if kind == "uniform":
        for key in ("low", "high"):
            if key not in v:
                raise UsageError(f"{where}: uniform needs low and high")
        lo, hi = _num(f"{where}.low", v["low"]), _num(f"{where}.high", v["high"])
        if not lo <= hi:
            raise UsageError(f"{where}: uniform needs low <= high, got {lo:g} > {hi:g}")
        return Dist("uniform", lo, hi)
    if kind == "normal":
        if "mean" not in v or "std" not in v:
            raise UsageError(f"{where}: normal needs mean and std")
        mean, std = _num(f"{where}.mean", v["mean"]), _num(f"{where}.std", v["std"])
        if std < 0:
            raise UsageError(f"{where}: std must be >= 0, got {std:g}")
        lo = _num(f"{where}.low", v["low"]) if "low" in v else -math.inf
        hi = _num(f"{where}.high", v["high"]) if "high" in v else math.inf
        if not lo <= hi:
            raise UsageError(f"{where}: low must be <= high")
        return Dist("normal", mean, std, lo, hi)
    values = v.get("values")
    if not isinstance(values, list) or not values:
        raise UsageError(f"{where}: choice needs a non-empty list of values")
    vals = tuple(_num(f"{where}.values", x) for x in values)
    weights = v.get("weights", [1.0] * len(vals))
    if not isinstance(weights, list) or len(weights) != len(vals):
        raise UsageError(f"{where}: choice needs as many weights as values ({len(vals)})")
    ws = tuple(_num(f"{where}.weights", x) for x in weights)
    if any(w < 0 for w in ws) or sum(ws) <= 0:
        raise UsageError(f"{where}: weights must be >= 0 with a positive sum")
    return Dist("choice", values=vals, weights=ws)


@dataclass(frozen=True)
class Uncertainty:
    """The distributions of every ``QUANTITIES`` entry (missing ones fixed at their nominal), and the source."""

    dists: dict[str, Dist]
    source: str

    def sample(self, seed: int, run: int, nominal_amplitude: float) -> dict[str, float]:
        """Run ``run``'s values (``COLUMNS`` keys); ``nominal_amplitude`` replaces an unspecified amplitude."""
        rng = generator(seed, run)
        return self.sample_from(rng, nominal_amplitude)

    def sample_from(self, rng: np.random.Generator, nominal_amplitude: float) -> dict[str, float]:
        """The values drawn from ``rng`` in ``QUANTITIES`` order."""
        out: dict[str, float] = {}
        for (table, key, *_), col in zip(QUANTITIES, COLUMNS, strict=True):
            d = self.dists[f"{table}.{key}"]
            v = d.draw(rng)
            if key == "matched_amplitude_nm" and d.kind == "fixed" and math.isnan(d.a):
                v = nominal_amplitude
            out[col] = v
        return out

    @property
    def noisy(self) -> bool:
        """Whether any sensor noise can be non-zero."""
        return any(self.dists[f"sensors.{k}"].support()[1] > 0 for k in NOISE_KEYS)

    @property
    def max_delay(self) -> int:
        """Largest delay (periods) any run can get."""
        return int(self.dists["timing.delay_periods"].support()[1])

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly: every distribution."""
        return {"source": self.source, "dists": {k: d.to_dict() for k, d in self.dists.items()}}


NOISE_KEYS = ("tilt_noise_rad", "tilt_rate_noise_radps", "yaw_rate_noise_radps")
BIAS_KEYS = ("tilt_bias_rad", "tilt_rate_bias_radps", "yaw_rate_bias_radps")


def generator(seed: int, run: int) -> np.random.Generator:
    """The generator of run ``run`` of seed ``seed``."""
    return np.random.default_rng([int(seed), int(run)])


def parse_uncertainty(data: dict[str, Any], source: str) -> Uncertainty:
    """Validate the TOML tables; UsageError naming the key for anything out of its domain."""
    known = {t for t, *_ in QUANTITIES}
    for table, body in data.items():
        if table not in known:
            raise UsageError(f"{source}: unknown table [{table}]; known: {', '.join(sorted(known))}")
        if not isinstance(body, dict):
            raise UsageError(f"{source}: [{table}] must be a table")
        keys = {k for t, k, *_ in QUANTITIES if t == table}
        for k in body:
            if k not in keys:
                raise UsageError(f"{source}: unknown key {table}.{k}; known: {', '.join(sorted(keys))}")
    dists: dict[str, Dist] = {}
    for table, key, unit, lower, nominal in QUANTITIES:
        where = f"{source}: {table}.{key}"
        raw = data.get(table, {}).get(key)
        d = Dist("fixed", nominal) if raw is None else parse_dist(where, raw)
        lo, hi = d.support()
        if raw is not None:
            if table == "plant" and not lo > 0:
                raise UsageError(f"{where}: factors must stay > 0 ({unit}); give a normal low > 0 or a uniform")
            if lower == 0.0 and table != "plant" and lo < 0:
                raise UsageError(f"{where}: must be >= 0 ({unit}); give low >= 0")
            if key == "delay_periods":
                vals = d.values if d.kind == "choice" else (d.a,) if d.kind == "fixed" else ()
                if d.kind not in ("choice", "fixed") or any(v != int(v) for v in vals):
                    raise UsageError(f"{where}: whole periods: a number or dist = 'choice' of integers")
                if hi > MAX_DELAY_PERIODS:
                    raise UsageError(f"{where}: at most {MAX_DELAY_PERIODS} periods, got {hi:g}")
            if table == "plant" and hi > 10:
                raise UsageError(f"{where}: factor {hi:g} is beyond 10x nominal")
        dists[f"{table}.{key}"] = d
    return Uncertainty(dists, source)


def load_uncertainty(path: Path | str | None = None) -> Uncertainty:
    """Read and validate an uncertainty TOML (default design/uncertainty.toml)."""
    p = DEFAULT_UNCERTAINTY_PATH if path is None else Path(path)
    return parse_uncertainty(read_toml(p, "uncertainty file"), source_name(p))
