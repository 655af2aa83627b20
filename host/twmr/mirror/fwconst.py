"""The firmware's constants that the host side needs, read from the C headers (one source, no second copy).

``firmware/core/{mode,fw,proto}.h`` define the watchdog, tilt limit,
heartbeat, clock advance, telemetry wire format and the rejection classes;
this module parses their ``#define`` lines and ``typedef enum`` blocks at
import. tests/test_fwconst.py compiles a program against the same headers
and checks that the compiler sees the values read here.
"""

from __future__ import annotations

import re
from functools import cache

from twmr.files import REPO_ROOT

CORE_DIR = REPO_ROOT / "firmware" / "core"
HEADERS = ("mode.h", "fw.h", "proto.h")
_DEFINE_RE = re.compile(r"^#define\s+(\w+)\s+\(\s*(-?(?:0[xX][0-9A-Fa-f]+|\d+))[uU]?\s*\)", re.MULTILINE)
_ENUM_RE = re.compile(r"typedef\s+enum\s*\{(?P<body>[^}]*)\}\s*(?P<name>\w+)\s*;", re.DOTALL)
_ITEM_RE = re.compile(r"(\w+)\s*=\s*(\d+)")


@cache
def _text() -> str:
    return "\n".join((CORE_DIR / h).read_text() for h in HEADERS)


@cache
def defines() -> dict[str, int]:
    """Every ``#define NAME (integer)`` of the core headers."""
    return {m.group(1): int(m.group(2), 0) for m in _DEFINE_RE.finditer(_text())}


@cache
def enum(name: str) -> dict[str, int]:
    """The members of ``typedef enum {...} name;`` with their values."""
    for m in _ENUM_RE.finditer(re.sub(r"/\*.*?\*/", "", _text(), flags=re.DOTALL)):
        if m.group("name") == name:
            return {k: int(v) for k, v in _ITEM_RE.findall(m.group("body"))}
    raise KeyError(f"no typedef enum {name} in {', '.join(HEADERS)}")


def reload() -> None:
    """Forget what was read (the next ``defines``/``enum`` call reads the headers again)."""
    for f in (_text, defines, enum):
        f.cache_clear()


def _define(name: str) -> int:
    try:
        return defines()[name]
    except KeyError:
        raise KeyError(f"#define {name} not found in firmware/core/{{{','.join(HEADERS)}}}") from None


#: Names of the Python constants and the C macros they are read from.
SOURCES = {
    "WATCHDOG_PERIODS": "MODE_WATCHDOG_PERIODS",
    "TILT_LIMIT_RAW": "MODE_TILT_LIMIT_RAW",
    "UNSOLICITED": "FW_UNSOLICITED",
    "S_WIRE_FRAC": "FW_S_WIRE_FRAC",
    "S_WIRE_MAX": "FW_S_MAX",
    "CLOCK_MAX_ADVANCE": "PROTO_CLOCK_MAX_ADVANCE",
    "SET_COMPLETE_MASK": "PROTO_SET_COMPLETE",
    "ODRIVE_ENC_STALE_TICKS": "FW_ODRIVE_ENC_STALE_TICKS",
    "SIGNAL_MAX_AGE": "PROTO_SIGNAL_MAX_AGE",
}
WATCHDOG_PERIODS = _define("MODE_WATCHDOG_PERIODS")
TILT_LIMIT_RAW = _define("MODE_TILT_LIMIT_RAW")
UNSOLICITED = _define("FW_UNSOLICITED")
S_WIRE_FRAC = _define("FW_S_WIRE_FRAC")
S_WIRE_MAX = _define("FW_S_MAX")
CLOCK_MAX_ADVANCE = _define("PROTO_CLOCK_MAX_ADVANCE")
SET_COMPLETE_MASK = _define("PROTO_SET_COMPLETE")
ODRIVE_ENC_STALE_TICKS = _define("FW_ODRIVE_ENC_STALE_TICKS")
SIGNAL_MAX_AGE = _define("PROTO_SIGNAL_MAX_AGE")
#: Rejection classes in the order of ``proto_reject_t`` (and of the FwRejects frame): wrong_id, ...
REJECT_CLASSES = tuple(
    k.removeprefix("PROTO_REJ_").lower()
    for k, _ in sorted(enum("proto_reject_t").items(), key=lambda kv: kv[1])
    if k != "PROTO_REJ_CLASSES"
)
