"""Constants shared by C and Python: read from the compiled headers, and pinned to the design facts they encode.

Two kinds of check:

* **C vs Python** (``requires_cc``): a program built against the firmware
  headers prints every macro that has a Python twin (the estimator's
  formats, the controller's phi/norm bits, smoothing codes and saturation
  flags, the float32 bit masks, the frame IDs and E2E constants, the most
  frames per call); each must equal the Python value. tests/test_fwconst.py
  does the same for the constants the host *reads* from the headers.
* **Design facts**: a constant read from a header has one source, so
  changing C (and with it Python) passes every C-vs-Python check. These pin
  the value to what it stands for, from a third place: the watchdog's
  N Ts = 20 ms and the N docs/protocol.md argues for, the tilt limit as
  the simulator's fall angle in pitch LSBs, the heartbeat's 100 ms, the
  telemetry word's LSB and width in the DBC, the counter values in the DBC,
  the clock's advance window in the docs, and the bus-load budget's use of
  the heartbeat.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from twmr.control import estimator as est
from twmr.control.designfile import load_design
from twmr.fixedpoint import f32q as f32q
from twmr.fixedpoint import formats as formats
from twmr.hil.loop import FW_IDS
from twmr.mirror import fwconst as fwconst
from twmr.mirror import twin as twin
from twmr.sim.sampled import FALL_TILT_RAD
from twmr.sim.sensors import PITCH_FRAC, PITCH_LSB_RAD
from twmr.wire import e2e as e2e
from twmr.wire import periods as periods
from twmr.wire import protocol as proto_mod

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "firmware" / "core"
GEN = REPO / "firmware" / "generated"
PROTOCOL_MD = (REPO / "docs" / "protocol.md").read_text()
TS_S = load_design().ts_s
PROTO = proto_mod.protocol()


def _flag_pairs() -> dict[str, int]:
    out: dict[str, int] = {}
    for j in range(6):
        out[f"OISMC_FLAG_E({j})"] = twin.OISMC_FLAG_E(j)
        assert twin.OISMC_FLAG_E(j) == 1 << formats.FLAG_BITS[f"e[{j}]"]
    for i in range(2):
        for c_name, py, key in (("UE", twin.OISMC_FLAG_UE, "u_e"), ("S", twin.OISMC_FLAG_S, "s"),
                                ("US", twin.OISMC_FLAG_US, "u_s"), ("P", twin.OISMC_FLAG_P, "p"),
                                ("TORQUE_LIMIT", twin.OISMC_FLAG_TORQUE_LIMIT, "torque_raw")):  # fmt: skip
            out[f"OISMC_FLAG_{c_name}({i})"] = py(i)
            assert py(i) == 1 << formats.FLAG_BITS[f"{key}[{i}]"], (c_name, i)
    return out


#: C expression -> the Python value it must equal.
PAIRS: dict[str, int] = {
    # estimator.h vs twmr.control.estimator
    "EST_THETA_FRAC": est.THETA_FRAC,
    "EST_BIAS_FRAC": est.BIAS_FRAC,
    "EST_PITCH_FRAC": PITCH_FRAC,
    "EST_THIRD_Q32": est.THIRD_Q32,
    **{f"EST_FLAG_{n}": getattr(est, f"FLAG_{n}") for n in ("THETA", "S", "BIAS", "PITCH", "RATE", "YAW", "BIAS_Z")},
    # oismc.h vs the twin and the format proposal
    "OISMC_PHI_FRAC_BITS": formats.PHI_FRAC,
    "OISMC_NORM_BITS": formats.NORM_BITS,
    "OISMC_WORD_MAX": formats.wmax(formats.fixed_point_design(load_design()).config.word_bits),  # committed design
    "OISMC_SMOOTHING_RELAY": formats.SMOOTHING_CODES["relay"],
    "OISMC_SMOOTHING_SATURATION": formats.SMOOTHING_CODES["saturation"],
    "OISMC_SMOOTHING_SIGN": formats.SMOOTHING_CODES["sign"],
    **_flag_pairs(),
    # f32q.h vs its mirror
    "F32Q_SIGN_BIT": f32q.SIGN_BIT,
    "F32Q_EXP_MASK": f32q.EXP_MASK,
    "F32Q_FRAC_MASK": f32q.FRAC_MASK,
    "F32Q_HIDDEN_BIT": f32q.HIDDEN_BIT,
    "F32Q_EXP_BIAS_MANT": f32q.EXP_BIAS_MANT,
    # proto.h / fw.h vs the host's protocol
    "CAN_FRAME_DATA_MAX": proto_mod.FRAME_LEN,
    "FW_MAX_OUT_FRAMES": len(FW_IDS),
    "FW_MAX_OUT_FRAMES_TWMR": len(FW_IDS),
    # the generated frame and E2E headers vs the host's protocol
    **{f"TWMR_{re.sub(r'(?<!^)(?=[A-Z])', '_', n).upper()}_FRAME_ID": m.frame_id for n, m in PROTO.messages.items()},
    "TWMR_E2E_COUNTER_MODULUS": e2e.COUNTER_MODULUS,
    "TWMR_E2E_MAX_DELTA_COUNTER": e2e.MAX_DELTA_COUNTER,
    "TWMR_E2E_CRC8_POLY": e2e.CRC8H2F_POLY,
    "TWMR_ID_BLOCK_BASE": proto_mod.ID_BLOCK_BASE,
    "TWMR_ID_BLOCK_MASK": proto_mod.ID_BLOCK_MASK,
    "TWMR_PROTOCOL_VERSION": PROTO.version,
}


@pytest.fixture(scope="module")
def compiled(tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc is not None  # requires_cc errors first without one
    body = "\n".join(f'    printf("%lld\\n", (long long)({n}));' for n in PAIRS)
    src = tmp_path_factory.mktemp("consts") / "print.c"
    headers = ("estimator.h", "oismc.h", "f32q.h", "proto.h", "fw.h", "twmr.h", "twmr_e2e.h")
    src.write_text("#include <stdio.h>\n" + "".join(f'#include "{h}"\n' for h in headers)
                   + f"int main(void) {{\n{body}\n    return 0;\n}}\n")  # fmt: skip
    exe = src.with_suffix("")
    subprocess.run([cc, "-std=c11", f"-I{CORE}", f"-I{GEN}", "-o", str(exe), str(src)], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    return dict(zip(PAIRS, map(int, out), strict=True))


@pytest.mark.requires_cc
@pytest.mark.parametrize("c_expr", list(PAIRS))
def test_the_c_constant_is_the_python_one(compiled: dict[str, int], c_expr: str) -> None:
    assert compiled[c_expr] == PAIRS[c_expr], f"{c_expr}: C {compiled[c_expr]}, Python {PAIRS[c_expr]}"


def test_every_macro_of_the_paired_headers_is_compared_or_read() -> None:
    # A new #define in these headers with a Python twin must join PAIRS (or fwconst.SOURCES): list the rest.
    names = set()
    for h in ("estimator.h", "f32q.h", "fw.h", "mode.h", "oismc.h", "proto.h"):
        text = (CORE / h).read_text()
        names |= set(re.findall(r"^#define[ \t]+([A-Z][A-Z0-9_]+)(?:\([a-z]\))?[ \t]+\S", text, re.MULTILINE))
    covered = {re.sub(r"\(\d+\)$", "", n) for n in PAIRS} | set(fwconst.SOURCES.values())
    # C-only (no Python twin): inline/flag helpers, the ODrive profile's output buffer size and axis count
    # (the model's lists grow as needed; test_odrive_core compares every frame the C core emits).
    not_shared = {"F32Q_INLINE", "CAN_FRAME_FLAG_EXT", "CAN_FRAME_FLAG_RTR", "FW_MAX_OUT_FRAMES_ODRIVE", "FW_AXES"}
    assert names - covered - not_shared == set()


# ---------------------------------------------------------------------------- design facts ----
def _doc_int(pattern: str) -> int:
    m = re.search(pattern, PROTOCOL_MD)
    assert m is not None, f"docs/protocol.md no longer says {pattern!r}"
    return int(m.group(1))


def test_the_watchdog_is_the_20_ms_the_protocol_argues_for() -> None:
    # docs/protocol.md ("Watchdog"): N = 4 consecutive missed periods, 20 ms at Ts = 5 ms; the counter window
    # (MaxDeltaCounter) is N so that a lost set costs itself only.
    n = fwconst.WATCHDOG_PERIODS
    assert n == _doc_int(r"\*\*N = (\d+)\*\* consecutive missed periods")
    assert n * TS_S == pytest.approx(0.020, abs=1e-12)
    window = e2e.MAX_DELTA_COUNTER
    assert window == n


def test_the_tilt_limit_is_the_simulators_fall_angle_in_pitch_lsbs() -> None:
    # mode.h: pi/2 in the 2^-13 rad LSB of Imu.Pitch; the simulator calls |tilt| > pi/2 fallen.
    fall_rad, limit_raw = FALL_TILT_RAD, fwconst.TILT_LIMIT_RAW
    assert fall_rad == math.pi / 2
    assert limit_raw == math.floor(fall_rad / PITCH_LSB_RAD + 0.5) == 12868


def test_the_heartbeat_is_100_ms_at_every_ts_and_the_firmware_is_built_with_it() -> None:
    # The period is fixed in time: its tick count is the design's (bus_config.h, generated from
    # twmr.wire.periods), 20 at the default 5 ms as docs/protocol.md says.
    ticks = periods.heartbeat_ticks(TS_S)
    assert ticks == _doc_int(r"every (\d+) ticks \(100 ms\)") == 20
    assert ticks * TS_S == pytest.approx(0.100, abs=1e-12)
    for ts in (0.001, 0.002, 0.004, 0.01, 0.02):
        assert periods.heartbeat_ticks(ts) * ts == pytest.approx(0.1, abs=ts / 2)
    header = (REPO / "firmware" / "generated" / "bus_config.h").read_text()
    assert f"#define FW_HEARTBEAT_TICKS {ticks}u" in header
    assert f"#define FW_ODRIVE_HEARTBEAT_STALE_TICKS {periods.odrive_heartbeat_stale_ticks(TS_S)}u" in header
    assert "#define FW_HEARTBEAT_TICKS" not in (REPO / "firmware" / "core" / "fw.h").read_text()  # no second copy


def test_an_odrive_axis_is_stale_after_three_lost_heartbeats_at_every_ts() -> None:
    # At 1 ms the old fixed 60 ticks were 60 ms: every ODrive run (heartbeats every 100 ms) would have
    # latched NODE_STALE. The age must exceed the count, so a gap of exactly three periods is ridden through.
    for ts in (0.001, 0.0015, 0.005, 0.02):
        n = periods.odrive_heartbeat_stale_ticks(ts)
        assert n * ts >= 0.3 - 1e-12 and (n - 1) * ts < 0.3 - 1e-12
    assert periods.odrive_heartbeat_stale_ticks(0.005) == 60


def test_the_telemetry_word_is_the_dbcs_s_signal() -> None:
    for name in ("S1", "S2"):
        sig = PROTO.messages["FwTelemetry"].get_signal_by_name(name)
        assert sig.is_signed and sig.scale == 2.0**-fwconst.S_WIRE_FRAC
        assert fwconst.S_WIRE_MAX == (1 << (sig.length - 1)) - 1 == sig.maximum / sig.scale
    host_clamp = proto_mod.INT24_MAX  # encode_telemetry's own saturation (the model's frames pass through it)
    assert host_clamp == fwconst.S_WIRE_MAX


def test_the_reserved_counter_values_are_the_dbcs() -> None:
    torque = PROTO.messages["TorqueCommand"]
    assert torque.get_signal_by_name("Counter").maximum == e2e.COUNTER_MODULUS - 1 == 14
    assert torque.get_signal_by_name("SensorCounter").maximum == fwconst.UNSOLICITED == e2e.COUNTER_INVALID == 15


def test_the_clock_window_and_the_set_mask_are_the_documented_ones() -> None:
    advance, mask = fwconst.CLOCK_MAX_ADVANCE, fwconst.SET_COMPLETE_MASK
    assert advance == _doc_int(r"advance by 1\.\.(\d+) periods")
    assert advance * TS_S == pytest.approx(5.0)  # proto.h: 5 s at Ts = 5 ms
    assert mask == (1 << len(proto_mod.SENSOR_IDS)) - 1
