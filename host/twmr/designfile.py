"""The controller design file (TOML): schema, defaults, validation, canonical hash.

``design/default.toml`` is the committed default; ``twmr codegen`` and
``twmr verify`` read it (or ``--design FILE``). Every key has a default, so
a design file only states what differs; unknown keys are refused (a typo must
not silently fall back to a default). ``DesignFile.canonical()`` is the fully
resolved design as sorted JSON: its SHA-256 goes into the generated headers.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from .errors import CodegenError, UsageError

#: Repository root (host/twmr/designfile.py -> ../../).
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DESIGN_PATH = REPO_ROOT / "design" / "default.toml"

#: The controller's signals with declarable ranges: (name, unit key suffix, default range or None = derived).
RANGE_SIGNALS: tuple[tuple[str, str, float | None], ...] = (
    ("tilt", "rad", 4.0),
    ("tilt_rate", "radps", 32.0),
    ("position_error", "m", 4.0),
    ("velocity", "mps", None),
    ("yaw_error", "rad", 4.0),
    ("yaw_rate", "radps", 32.0),
    ("u_e", "nm", None),
    ("s", "nms", 4.0),
    ("u_s", "nm", None),
    ("p", "nms", None),
)
SIGNAL_NAMES = tuple(n for n, _, _ in RANGE_SIGNALS)


def _default_ranges() -> dict[str, float | None]:
    return {n: r for n, _, r in RANGE_SIGNALS}


@dataclass(frozen=True)
class DesignFile:
    """A resolved design: plant, sampling, nominal law, sliding mode, actuator, fixed-point choices."""

    plant: str = "table-5.1"
    ts_s: float = 0.005
    nominal: str = "lqr"
    method: str = "discrete"
    lqr_weights: str = "sampled"
    q: tuple[float, ...] = (10.0, 1.0, 20.0, 1.0, 5.0, 1.0)
    r: tuple[float, ...] = (2.0, 2.0)
    poles: tuple[tuple[float, float], ...] = (
        (-6.0, 0.0),
        (-4.5, 0.0),
        (-1.5, 0.25),
        (-1.5, -0.25),
        (-3.0, 0.5),
        (-3.0, -0.5),
    )
    sliding: bool = True
    eta: float = 0.2
    k: float = 3.0
    delta: float = 0.005
    smoothing: str = "relay"
    disturbance_estimate: bool = False
    torque_limit_nm: float = 60.0
    word_bits: int = 32
    margin: float = 1.25
    ranges: dict[str, float | None] = field(default_factory=_default_ranges)
    formats: dict[str, int] = field(default_factory=dict)
    source: str = "<defaults>"

    def canonical(self) -> str:
        """Sorted, fully resolved JSON of the design values (``source`` excluded): the hashed text."""
        d = asdict(self)
        d.pop("source")
        d["spec"] = "twmr fixed-point OISMC spec 1 (docs/fixed-point.md)"
        return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)

    def sha256(self) -> str:
        """SHA-256 (hex) of ``canonical()``."""
        return hashlib.sha256(self.canonical().encode()).hexdigest()

    def with_(self, **changes: Any) -> DesignFile:
        """A copy with some fields replaced (e.g. ``nominal="place"`` for the case 4 variant)."""
        return replace(self, **changes)

    @property
    def poles_complex(self) -> tuple[complex, ...]:
        """The continuous closed-loop poles for ``nominal = "place"``."""
        return tuple(complex(re, im) for re, im in self.poles)


_SECTIONS: dict[str, dict[str, str]] = {
    "plant": {"preset": "plant"},
    "sampling": {"ts_s": "ts_s"},
    "nominal": {
        "law": "nominal",
        "method": "method",
        "lqr_weights": "lqr_weights",
        "q": "q",
        "r": "r",
        "poles": "poles",
    },
    "sliding": {
        "enabled": "sliding",
        "eta": "eta",
        "k": "k",
        "delta": "delta",
        "smoothing": "smoothing",
        "disturbance_estimate": "disturbance_estimate",
    },
    "actuator": {"torque_limit_nm": "torque_limit_nm"},
    "fixedpoint": {"word_bits": "word_bits", "margin": "margin"},
}


def _number(where: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise CodegenError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def parse_design(data: dict[str, Any], source: str = "<dict>") -> DesignFile:
    """Validate a parsed TOML table into a ``DesignFile`` (CodegenError naming the bad key)."""
    base = DesignFile()
    kw: dict[str, Any] = {"source": source}
    for section, table in data.items():
        if section in ("ranges", "formats"):
            continue
        if section not in _SECTIONS:
            raise CodegenError(
                f"{source}: unknown section [{section}]; known: {', '.join([*_SECTIONS, 'ranges', 'formats'])}"
            )
        if not isinstance(table, dict):
            raise CodegenError(f"{source}: [{section}] must be a table")
        for key, value in table.items():
            if key not in _SECTIONS[section]:
                raise CodegenError(f"{source}: unknown key {section}.{key}; known: {', '.join(_SECTIONS[section])}")
            kw[_SECTIONS[section][key]] = value
    ranges = _default_ranges()
    keys = {f"{n}_{u}": n for n, u, _ in RANGE_SIGNALS}
    for key, value in dict(data.get("ranges", {})).items():
        if key not in keys:
            raise CodegenError(f"{source}: unknown range ranges.{key}; known: {', '.join(keys)}")
        rv = _number(f"ranges.{key}", value)
        if rv <= 0:
            raise CodegenError(f"{source}: range ranges.{key} must be positive, got {rv:g}")
        ranges[keys[key]] = rv
    formats: dict[str, int] = {}
    for key, value in dict(data.get("formats", {})).items():
        if key not in SIGNAL_NAMES:
            raise CodegenError(f"{source}: unknown format formats.{key}; known: {', '.join(SIGNAL_NAMES)}")
        if isinstance(value, bool) or not isinstance(value, int):
            raise CodegenError(f"{source}: formats.{key} must be an integer number of fraction bits, got {value!r}")
        formats[key] = int(value)
    kw["ranges"] = ranges
    kw["formats"] = formats
    for name in ("ts_s", "eta", "k", "delta", "torque_limit_nm", "margin"):
        if name in kw:
            kw[name] = _number(name, kw[name])
    if "word_bits" in kw and kw["word_bits"] not in (16, 32):
        raise CodegenError(f"{source}: fixedpoint.word_bits must be 16 or 32, got {kw['word_bits']!r}")
    for name in ("plant", "nominal", "method", "lqr_weights", "smoothing"):
        if name in kw and not isinstance(kw[name], str):
            raise CodegenError(f"{source}: {name} must be a string, got {kw[name]!r}")
    for name in ("q", "r", "poles"):
        if name in kw and not isinstance(kw[name], list):
            raise CodegenError(f"{source}: nominal.{name} must be a list, got {kw[name]!r}")
    for name in ("q", "r"):
        if name in kw:
            kw[name] = tuple(_number(f"nominal.{name}", v) for v in kw[name])
    if "poles" in kw:
        poles = []
        for p in kw["poles"]:
            if isinstance(p, (list, tuple)) and len(p) == 2:
                poles.append((_number("nominal.poles", p[0]), _number("nominal.poles", p[1])))
            else:
                poles.append((_number("nominal.poles", p), 0.0))
        kw["poles"] = tuple(poles)
    for name in ("sliding", "disturbance_estimate"):
        if name in kw and not isinstance(kw[name], bool):
            raise CodegenError(f"{source}: {name} must be true or false, got {kw[name]!r}")
    d = replace(base, **kw)
    if not d.margin >= 1.0:
        raise CodegenError(
            f"{source}: fixedpoint.margin must be >= 1 (a safety factor on every range), got {d.margin:g}"
        )
    return d


def load_design(path: Path | str | None = None) -> DesignFile:
    """Read and validate a design TOML (default: design/default.toml)."""
    p = DEFAULT_DESIGN_PATH if path is None else Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise UsageError(f"cannot read design file {p}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CodegenError(f"{p}: not valid TOML: {exc}") from None
    try:
        src = str(p.resolve().relative_to(REPO_ROOT))
    except ValueError:
        src = str(p)
    return parse_design(data, src)
