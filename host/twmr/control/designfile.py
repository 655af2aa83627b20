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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from twmr.errors import CodegenError
from twmr.files import REPO_ROOT, read_toml, source_name

if TYPE_CHECKING:
    from twmr.sim.scenarios import Scenario

#: Repository root (host/twmr/designfile.py -> ../../).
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


#: The largest declarable range (any unit): far beyond every signal of a robot, far below a double's overflow.
RANGE_MAX = 1e6


def _default_ranges() -> dict[str, float | None]:
    return {n: r for n, _, r in RANGE_SIGNALS}


#: The bus profiles: ``twmr`` (every node speaks firmware/can/twmr.dbc) or ``odrive`` (two ODrive axes on
#: CANSimple, firmware/can/odrive.dbc, plus a raw IMU).
BUS_PROFILES = ("twmr", "odrive")
#: Classic CAN bit rates the ports and ODrive's firmware support.
BUS_BITRATES = (125_000, 250_000, 500_000, 1_000_000)


@dataclass(frozen=True)
class BusConfig:
    """``[bus]`` and ``[odrive]``: which nodes the firmware meets on CAN, and the motor drivers' mechanics.

    Parameters
    ----------
    profile : ``"twmr"`` (the default; the ODrive keys are then unused) or ``"odrive"``.
    left_node_id, right_node_id : CANSimple node IDs of the left and right wheel's ODrive axis (0..63).
    bitrate_bps : CAN bit rate.
    encoder_rate_hz : rate of each axis' cyclic Get_Encoder_Estimates (``encoder_msg_rate_ms = 1000 / rate``).
    gear_ratio : motor turns per wheel turn (>= 1 for a reduction); torque at the motor = wheel torque / ratio.
    direction_left, direction_right : +1 or -1: the sign from the wheel's forward rotation to the motor's
        positive turns (mirror-mounted motors have opposite signs).
    motor_torque_limit_nm : the torque limit at the motor shaft (the ODrive's own ``controller.config``
        limit should be set to it too; docs/stm32.md).
    watchdog_timeout_s : the ODrive axis' CAN watchdog (``axis.config.watchdog_timeout``).
    """

    profile: str = "twmr"
    left_node_id: int = 0
    right_node_id: int = 1
    bitrate_bps: int = 1_000_000
    encoder_rate_hz: float = 200.0
    gear_ratio: float = 1.0
    direction_left: int = 1
    direction_right: int = -1
    motor_torque_limit_nm: float = 60.0
    watchdog_timeout_s: float = 0.05

    @property
    def encoder_period_ms(self) -> float:
        """``axis.config.can.encoder_msg_rate_ms``."""
        return 1000.0 / self.encoder_rate_hz


_BUS_KEYS: dict[str, dict[str, str]] = {
    "bus": {
        "profile": "profile",
        "left_node_id": "left_node_id",
        "right_node_id": "right_node_id",
        "bitrate_bps": "bitrate_bps",
        "encoder_rate_hz": "encoder_rate_hz",
    },
    "odrive": {
        "gear_ratio": "gear_ratio",
        "direction_left": "direction_left",
        "direction_right": "direction_right",
        "motor_torque_limit_nm": "motor_torque_limit_nm",
        "watchdog_timeout_s": "watchdog_timeout_s",
    },
}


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
    bus: BusConfig = field(default_factory=BusConfig)
    source: str = "<defaults>"

    def __post_init__(self) -> None:
        if isinstance(self.bus, dict):  # from asdict() (twmr.report.variants.design_from)
            object.__setattr__(self, "bus", BusConfig(**self.bus))

    def canonical(self) -> str:
        """Sorted, fully resolved JSON of the design values (``source`` excluded): the hashed text.

        The bus table enters only when it differs from the default ``BusConfig()``, so every design
        written before the table existed keeps its hash.
        """
        d = asdict(self)
        d.pop("source")
        if self.bus == BusConfig():
            d.pop("bus")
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
    bus_kw: dict[str, Any] = {}
    for section, table in data.items():
        if section in ("ranges", "formats"):
            continue
        if section in _BUS_KEYS:
            if not isinstance(table, dict):
                raise CodegenError(f"{source}: [{section}] must be a table")
            for key, value in table.items():
                if key not in _BUS_KEYS[section]:
                    raise CodegenError(f"{source}: unknown key {section}.{key}; known: {', '.join(_BUS_KEYS[section])}")
                bus_kw[_BUS_KEYS[section][key]] = value
            continue
        if section not in _SECTIONS:
            raise CodegenError(
                f"{source}: unknown section [{section}]; known: "
                f"{', '.join([*_SECTIONS, 'ranges', 'formats', *_BUS_KEYS])}"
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
        if rv > RANGE_MAX:  # ranges scale derived ranges: beyond this they overflow a double, not just a word
            raise CodegenError(f"{source}: range ranges.{key} = {rv:g} is beyond {RANGE_MAX:g}; no Q format holds it")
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
    kw["bus"] = _parse_bus(bus_kw, source)
    d = replace(base, **kw)
    _check_bus(d, source)
    if not d.margin >= 1.0:
        raise CodegenError(
            f"{source}: fixedpoint.margin must be >= 1 (a safety factor on every range), got {d.margin:g}"
        )
    return d


#: The CANSimple node whose 32-ID block (node << 5 | cmd) holds our own frames' IDs 0x100-0x10A
#: (tests/test_odrive.py checks this against the DBCs).
TWMR_ID_BLOCK_NODE = 8


def _parse_bus(kw: dict[str, Any], source: str) -> BusConfig:
    """Validate the ``[bus]`` / ``[odrive]`` keys (CodegenError naming the key)."""
    if "profile" in kw and kw["profile"] not in BUS_PROFILES:
        raise CodegenError(f"{source}: bus.profile must be one of {', '.join(BUS_PROFILES)}, got {kw['profile']!r}")
    for name in ("left_node_id", "right_node_id"):
        if name in kw:
            v = kw[name]
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 63:
                raise CodegenError(f"{source}: bus.{name} must be a CANSimple node ID 0..63, got {v!r}")
    if "bitrate_bps" in kw and (isinstance(kw["bitrate_bps"], bool) or kw["bitrate_bps"] not in BUS_BITRATES):
        raise CodegenError(
            f"{source}: bus.bitrate_bps must be one of {', '.join(map(str, BUS_BITRATES))}, got {kw['bitrate_bps']!r}"
        )
    for name in ("direction_left", "direction_right"):
        if name in kw and (isinstance(kw[name], bool) or kw[name] not in (1, -1)):
            raise CodegenError(f"{source}: odrive.{name} must be 1 or -1, got {kw[name]!r}")
    for name in ("encoder_rate_hz", "gear_ratio", "motor_torque_limit_nm", "watchdog_timeout_s"):
        if name in kw:
            v = _number(name, kw[name])
            if v <= 0:
                raise CodegenError(f"{source}: {name} must be positive, got {v:g}")
            kw[name] = v
    for name in ("left_node_id", "right_node_id"):
        if kw.get(name) == TWMR_ID_BLOCK_NODE:
            raise CodegenError(
                f"{source}: bus.{name} = {TWMR_ID_BLOCK_NODE} takes CAN IDs 0x100-0x11F, where our own frames "
                "live (twmr.dbc, imu.dbc): pick another node ID"
            )
    bus = BusConfig(**kw)
    if bus.left_node_id == bus.right_node_id:
        raise CodegenError(f"{source}: bus.left_node_id and bus.right_node_id are both {bus.left_node_id}")
    return bus


def _check_bus(d: DesignFile, source: str) -> None:
    """Cross-checks of the ODrive profile against the controller's sampling and torque limit."""
    b = d.bus
    if b.profile != "odrive":
        return
    if b.encoder_rate_hz * d.ts_s < 1.0 - 1e-9:
        raise CodegenError(
            f"{source}: bus.encoder_rate_hz = {b.encoder_rate_hz:g} gives fewer than one encoder estimate per "
            f"control period (Ts = {d.ts_s * 1e3:g} ms needs >= {1.0 / d.ts_s:g} Hz)"
        )
    if abs(b.encoder_period_ms - round(b.encoder_period_ms)) > 1e-9:
        raise CodegenError(
            f"{source}: bus.encoder_rate_hz = {b.encoder_rate_hz:g} is not a whole number of milliseconds per "
            f"message (ODrive's encoder_msg_rate_ms is an integer)"
        )
    need = d.torque_limit_nm / b.gear_ratio
    if need > b.motor_torque_limit_nm * (1 + 1e-12):
        raise CodegenError(
            f"{source}: actuator.torque_limit_nm = {d.torque_limit_nm:g} N*m at the wheel is {need:g} N*m at the motor "
            f"(gear ratio {b.gear_ratio:g}), above odrive.motor_torque_limit_nm = {b.motor_torque_limit_nm:g}"
        )
    if b.watchdog_timeout_s <= d.ts_s:
        raise CodegenError(
            f"{source}: odrive.watchdog_timeout_s = {b.watchdog_timeout_s:g} s must exceed one control period "
            f"({d.ts_s:g} s), or every jitter trips the ODrive's watchdog"
        )


def load_design(path: Path | str | None = None) -> DesignFile:
    """Read and validate a design TOML (default: design/default.toml)."""
    p = DEFAULT_DESIGN_PATH if path is None else Path(path)
    return parse_design(read_toml(p, "design file", invalid=CodegenError), source_name(p))


def scenario_design(df: DesignFile, scen: Scenario) -> DesignFile:
    """The design a scenario runs: ``df`` with the scenario's nominal law (case 4: pole placement)."""
    return df if scen.nominal == df.nominal else df.with_(nominal=scen.nominal)
