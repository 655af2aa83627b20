"""ODrive CANSimple on the host: the DBC we wrote from ODrive's protocol documentation, fast codecs, its C.

The contract is ``firmware/can/odrive.dbc``: the six CANSimple messages the
firmware uses, at node 0. On the bus a frame of node ``n`` has the 11-bit ID
``n << 5 | cmd_id`` (``frame_id``); the firmware takes the node IDs from the
design file's ``[bus]`` table. Every signal is little endian; the position,
velocity and torque travel as IEEE-754 binary32 (``twmr.fixedpoint.f32q`` converts them
to and from the controller's Q formats with exact integer code).

CANSimple has no CRC and no alive counter: a corrupted payload that still
passes CAN's own CRC-15 cannot be told from a good one (docs/faults.md).

``tests/test_odrive.py`` checks this DBC, message by message and signal by
signal, against the DBC that ODrive's own ``odrive-can`` package ships
(``odrive_can/dbc/odrive-cansimple-0.6.10.dbc``), and the fast codecs here
against cantools on both.
"""

from __future__ import annotations

import enum
import functools
import re
import struct
from pathlib import Path
from typing import NamedTuple

import cantools
from cantools.database.can import Database

from twmr.control.designfile import BusConfig, DesignFile
from twmr.errors import ProtocolError
from twmr.files import REPO_ROOT
from twmr.fixedpoint import f32q as f32q
from twmr.wire import periods as periods
from twmr.wire import protocol as protocol

#: The contract: firmware/can/odrive.dbc in the repository.
DBC_PATH = REPO_ROOT / "firmware" / "can" / "odrive.dbc"

#: CANSimple command IDs (the low 5 bits of the frame ID).
HEARTBEAT = 0x01
SET_AXIS_STATE = 0x07
GET_ENCODER_ESTIMATES = 0x09
SET_CONTROLLER_MODE = 0x0B
SET_INPUT_TORQUE = 0x0E
CLEAR_ERRORS = 0x18
#: Node IDs are 6 bits (0..63); 0x3F is the broadcast address in firmware 0.6.
NODE_ID_MAX = 0x3F
CMD_ID_BITS = 5
CMD_ID_MASK = (1 << CMD_ID_BITS) - 1

#: (message name in the DBC, cmd ID, DLC, layout: (signal, start bit, length, kind)); kind: "u" unsigned, "f" float32.
LAYOUTS: dict[str, tuple[int, int, tuple[tuple[str, int, int, str], ...]]] = {
    "Heartbeat": (
        HEARTBEAT,
        8,
        (
            ("Axis_Error", 0, 32, "u"),
            ("Axis_State", 32, 8, "u"),
            ("Procedure_Result", 40, 8, "u"),
            ("Trajectory_Done_Flag", 48, 1, "u"),
        ),
    ),
    "Set_Axis_State": (SET_AXIS_STATE, 8, (("Axis_Requested_State", 0, 32, "u"),)),
    "Get_Encoder_Estimates": (GET_ENCODER_ESTIMATES, 8, (("Pos_Estimate", 0, 32, "f"), ("Vel_Estimate", 32, 32, "f"))),
    "Set_Controller_Mode": (SET_CONTROLLER_MODE, 8, (("Control_Mode", 0, 32, "u"), ("Input_Mode", 32, 32, "u"))),
    "Set_Input_Torque": (SET_INPUT_TORQUE, 8, (("Input_Torque", 0, 32, "f"),)),
    "Clear_Errors": (CLEAR_ERRORS, 1, (("Identify", 0, 8, "u"),)),
}


class AxisState(enum.IntEnum):
    """ODrive ``AxisState`` values the firmware uses (Heartbeat.Axis_State, Set_Axis_State)."""

    UNDEFINED = 0
    IDLE = 1
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    """ODrive ``ControlMode``."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """ODrive ``InputMode`` (the ones that matter here)."""

    INACTIVE = 0
    PASSTHROUGH = 1


class AxisError(enum.IntFlag):
    """ODrive ``ODrive.Error`` bits (Heartbeat.Axis_Error) the simulated nodes raise."""

    NONE = 0
    MISSING_INPUT = 0x40
    CURRENT_LIMIT_VIOLATION = 0x1000
    WATCHDOG_TIMER_EXPIRED = 0x0100_0000


class Heartbeat(NamedTuple):
    """Heartbeat, decoded."""

    axis_error: int
    axis_state: int
    procedure_result: int
    trajectory_done: int


class EncoderEstimates(NamedTuple):
    """Get_Encoder_Estimates as the two float32 bit patterns (position in turns, velocity in turns/s)."""

    pos_bits: int
    vel_bits: int


def frame_id(node_id: int, cmd_id: int) -> int:
    """The 11-bit CAN ID ``node_id << 5 | cmd_id``."""
    if not 0 <= node_id <= NODE_ID_MAX:
        raise ProtocolError(f"ODrive node ID must be 0..{NODE_ID_MAX}, got {node_id!r}")
    if not 0 <= cmd_id <= CMD_ID_MASK:
        raise ProtocolError(f"CANSimple cmd ID must be 0..{CMD_ID_MASK}, got {cmd_id!r}")
    return node_id << CMD_ID_BITS | cmd_id


def port_receives(arbitration_id: int, *, extended: bool, remote: bool, nodes: tuple[int, ...] = ()) -> bool:
    """The firmware port's receive filter (docs/protocol.md, "Bus"): standard data frames of the robot's ID
    block and, on the odrive profile, those of the ODrive ``nodes`` (CANSimple ``node_id << 5 | cmd_id``)."""
    if extended or remote or arbitration_id < 0:
        return False
    return (arbitration_id & protocol.ID_BLOCK_MASK == protocol.ID_BLOCK_BASE
            or arbitration_id >> CMD_ID_BITS in nodes)  # fmt: skip


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(node_id, cmd_id)`` of an 11-bit CANSimple ID."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise ProtocolError(f"0x{arbitration_id:X} is not an 11-bit CAN ID")
    return arbitration_id >> CMD_ID_BITS, arbitration_id & CMD_ID_MASK


def f32_bits(value: float) -> int:
    """The binary32 bit pattern of ``value`` rounded to nearest even (struct's conversion; overflow -> +-inf)."""
    try:
        return int.from_bytes(struct.pack("<f", value), "little")
    except OverflowError:
        return 0x7F800000 if value > 0 else 0xFF800000


def bits_f32(bits: int) -> float:
    """The value of a binary32 bit pattern (as a Python float: exact)."""
    return float(struct.unpack("<f", (bits & 0xFFFFFFFF).to_bytes(4, "little"))[0])


_S_HEARTBEAT = struct.Struct("<IBBB")
_S_TWO_U32 = struct.Struct("<II")


def _u32(name: str, v: int) -> int:
    if not 0 <= v <= 0xFFFFFFFF:
        raise ProtocolError(f"{name} = {v!r} is not a uint32")
    return v


def encode_heartbeat(axis_error: int, axis_state: int, procedure_result: int = 0, trajectory_done: int = 0) -> bytes:
    """The Heartbeat payload an axis sends (8 bytes, byte 7 zero)."""
    if not 0 <= axis_state <= 0xFF or not 0 <= procedure_result <= 0xFF or trajectory_done not in (0, 1):
        raise ProtocolError(f"Heartbeat fields out of range: {axis_state!r}, {procedure_result!r}, {trajectory_done!r}")
    return _S_HEARTBEAT.pack(_u32("axis_error", axis_error), axis_state, procedure_result, trajectory_done) + b"\0"


def decode_heartbeat(data: bytes | bytearray) -> Heartbeat:
    """Decode a Heartbeat payload (DLC 8; the reserved bits are ignored, as ODrive's tools do)."""
    if len(data) != 8:
        raise ProtocolError(f"Heartbeat: DLC {len(data)}, expected 8")
    err, state, result, flags = _S_HEARTBEAT.unpack_from(data)
    return Heartbeat(err, state, result, flags & 1)


def encode_encoder_estimates(pos_bits: int, vel_bits: int) -> bytes:
    """The Get_Encoder_Estimates payload from two float32 bit patterns."""
    return _S_TWO_U32.pack(_u32("pos_bits", pos_bits), _u32("vel_bits", vel_bits))


def decode_encoder_estimates(data: bytes | bytearray) -> EncoderEstimates:
    """The two float32 bit patterns of a Get_Encoder_Estimates payload (DLC 8)."""
    if len(data) != 8:
        raise ProtocolError(f"Get_Encoder_Estimates: DLC {len(data)}, expected 8")
    pos, vel = _S_TWO_U32.unpack(data)
    return EncoderEstimates(pos, vel)


def encode_set_input_torque(torque_bits: int) -> bytes:
    """The Set_Input_Torque payload from a float32 bit pattern (bytes 4..7 zero)."""
    return _S_TWO_U32.pack(_u32("torque_bits", torque_bits), 0)


def decode_set_input_torque(data: bytes | bytearray) -> int:
    """The float32 bit pattern of a Set_Input_Torque payload (DLC 8)."""
    if len(data) != 8:
        raise ProtocolError(f"Set_Input_Torque: DLC {len(data)}, expected 8")
    return int(_S_TWO_U32.unpack(data)[0])


def encode_set_axis_state(state: int) -> bytes:
    """The Set_Axis_State payload (bytes 4..7 zero)."""
    return _S_TWO_U32.pack(_u32("state", state), 0)


def encode_set_controller_mode(control_mode: int, input_mode: int) -> bytes:
    """The Set_Controller_Mode payload."""
    return _S_TWO_U32.pack(_u32("control_mode", control_mode), _u32("input_mode", input_mode))


def encode_clear_errors(identify: int = 0) -> bytes:
    """The Clear_Errors payload (DLC 1, firmware 0.6)."""
    if not 0 <= identify <= 0xFF:
        raise ProtocolError(f"Identify = {identify!r} is not a uint8")
    return bytes([identify])


@functools.cache
def database(path: Path = DBC_PATH) -> Database:
    """The ODrive DBC loaded with cantools and checked against ``LAYOUTS`` (once per path)."""
    if not path.is_file():
        raise ProtocolError(f"DBC not found: {path}")
    try:
        db = cantools.database.load_file(str(path), database_format="dbc")
    except Exception as exc:  # cantools raises its own ParseError family
        raise ProtocolError(f"cannot load {path}: {exc}") from exc
    if not isinstance(db, Database):
        raise ProtocolError(f"{path} is not a CAN database")
    for name, (cmd, dlc, layout) in LAYOUTS.items():
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ProtocolError(f"{path.name} has no message {name}") from None
        if msg.frame_id != cmd or msg.length != dlc or msg.is_extended_frame:
            raise ProtocolError(f"{path.name} {name}: expected ID 0x{cmd:02X} DLC {dlc}, got 0x{msg.frame_id:X}")
        got = tuple(
            (s.name, s.start, s.length, "f" if s.is_float else "u")
            for s in sorted(msg.signals, key=lambda s: s.start)
            if s.byte_order == "little_endian" and not s.is_signed and s.scale == 1 and s.offset == 0
        )
        if got != layout:
            raise ProtocolError(f"{path.name} {name}: layout {got} differs from the codecs' {layout}")
    return db


# ------------------------------------------------------------------ C generation ----
_GENERATED_LINE = re.compile(r"generated by cantools version \S+ [^\n]*?\.$", re.MULTILINE)
C_HEADER_NAME = "odrive.h"
C_SOURCE_NAME = "odrive.c"


def generate_c_sources(path: Path = DBC_PATH) -> dict[str, bytes]:
    """``odrive.h`` / ``odrive.c``: cantools' C for the DBC (``floating_point_numbers=False``), date line fixed.

    The float32 signals are ``float`` members in cantools' structs; the
    firmware never computes with them: it copies their 4 bytes into a
    ``uint32_t`` and converts with ``firmware/core/f32q.h``.
    """
    from cantools.database.can.c_source import generate

    header, source, _fuzzer, _makefile = generate(
        database(path), "odrive", C_HEADER_NAME, C_SOURCE_NAME, "odrive_fuzzer.c", floating_point_numbers=False
    )
    fixed = f"generated by cantools from {path.name} (twmr codegen)."
    out: dict[str, bytes] = {}
    for name, text in ((C_HEADER_NAME, header), (C_SOURCE_NAME, source)):
        text, n = _GENERATED_LINE.subn(fixed, text)
        if n != 1:
            raise ProtocolError(f"cantools output for {name} lacks the expected 'generated by cantools' line")
        out[name] = text.encode()
    return out


BUS_CONFIG_HEADER = "bus_config.h"


def generate_config(df: DesignFile) -> dict[str, bytes]:
    """``bus_config.h``: the design's bus profile, ODrive node IDs and rates, and the f32q scales (twmr codegen)."""
    b = df.bus
    sc = f32q.bus_scales(b)
    lines = [
        f"/* Generated by `twmr codegen` from {df.source} (sha256 {df.sha256()[:16]}...): do not edit.",
        " * The design file's [bus] and [odrive] tables; the scales are twmr.fixedpoint.f32q.bus_scales() for",
        " * firmware/core/f32q.h: x -> x * MUL * 2^-SHIFT. */",
        "#ifndef BUS_CONFIG_H",
        "#define BUS_CONFIG_H",
        "",
        "#define BUS_PROFILE_TWMR 0",
        "#define BUS_PROFILE_ODRIVE 1",
        f"#define BUS_PROFILE BUS_PROFILE_{b.profile.upper()}",
        f"#define BUS_BITRATE_BPS {b.bitrate_bps}u",
        "",
        "/* CANSimple: frame ID = node_id << 5 | cmd_id (firmware/can/odrive.dbc). */",
        f"#define ODRIVE_LEFT_NODE_ID {b.left_node_id}u",
        f"#define ODRIVE_RIGHT_NODE_ID {b.right_node_id}u",
        f"#define ODRIVE_ENCODER_MSG_RATE_MS {round(b.encoder_period_ms)}u",
        f"#define ODRIVE_WATCHDOG_TIMEOUT_MS {round(b.watchdog_timeout_s * 1000)}u",
        "/* +1: forward wheel rotation is positive motor turns; -1: mirrored (a sign flip of the float). */",
        f"#define ODRIVE_DIRECTION_LEFT ({b.direction_left})",
        f"#define ODRIVE_DIRECTION_RIGHT ({b.direction_right})",
        f"/* gear ratio {b.gear_ratio:g} (motor turns per wheel turn), motor torque limit "
        f"{b.motor_torque_limit_nm:g} N*m */",
        "",
        f"/* The fixed periods in control ticks at Ts = {df.ts_s * 1e3:g} ms (twmr.wire.periods): the firmware's",
        " * FwStatus + FwRejects heartbeat every 100 ms; an ODrive axis is stale after three of its 100 ms",
        " * heartbeats missed in a row. */",
        f"#define FW_HEARTBEAT_TICKS {periods.heartbeat_ticks(df.ts_s)}u",
        f"#define FW_ODRIVE_HEARTBEAT_STALE_TICKS {periods.odrive_heartbeat_stale_ticks(df.ts_s)}u",
        "",
        f"/* motor turns -> enc_*_raw (4096 counts per wheel turn): x {float(sc.pos.value):.10g} */",
        f"#define ODRIVE_SCALE_POS_MUL {sc.pos.k_mul}u",
        f"#define ODRIVE_SCALE_POS_SHIFT {sc.pos.k_shift}",
        f"#define ODRIVE_POS_LIMIT {sc.pos_limit}u",
        f"/* motor turns/s -> speed_*_raw (2^-9 rad/s at the wheel): x {float(sc.vel.value):.10g} */",
        f"#define ODRIVE_SCALE_VEL_MUL {sc.vel.k_mul}u",
        f"#define ODRIVE_SCALE_VEL_SHIFT {sc.vel.k_shift}",
        f"#define ODRIVE_VEL_LIMIT {sc.vel_limit}u",
        f"/* torque_raw (2^-8 N*m at the wheel) -> motor N*m: x {float(sc.torque.value):.10g} */",
        f"#define ODRIVE_SCALE_TORQUE_MUL {sc.torque.k_mul}u",
        f"#define ODRIVE_SCALE_TORQUE_SHIFT {sc.torque.k_shift}",
        "",
        "#endif /* BUS_CONFIG_H */",
        "",
    ]
    return {BUS_CONFIG_HEADER: "\n".join(lines).encode()}


def frames_per_step(df: DesignFile, *, imu_frame: bool = True) -> dict[str, float]:
    """Worst-case CANSimple frames per control period Ts on the ODrive profile, by message (8-byte frames).

    Two Set_Input_Torque (one per axis, every step), two Get_Encoder_Estimates streams at the configured rate,
    two heartbeats at ODrive's default 100 ms, and (HIL or a CAN IMU node) one IMU frame per step.
    """
    ts = df.ts_s
    out = {
        "Set_Input_Torque": 2.0,
        "Get_Encoder_Estimates": 2.0 * df.bus.encoder_rate_hz * ts,
        "Heartbeat": 2.0 * ts / periods.ODRIVE_HEARTBEAT_PERIOD_S,
    }
    if imu_frame:
        out["Imu"] = 1.0
    return out


# ------------------------------------------------------ the firmware's conversions (twin side) ----
def torque_frames(bus: BusConfig, torque_left_raw: int, torque_right_raw: int) -> list[tuple[int, bytes]]:
    """The two Set_Input_Torque frames the firmware sends for the controller's ``torque_raw`` (left, right).

    Motor torque = direction x wheel torque / gear ratio, as ``f32q.encode(direction * torque_raw,
    scale)``: the direction is applied to the integer, so a zero torque is +0.0 on both sides.
    """
    sc = f32q.bus_scales(bus)
    return [
        (frame_id(bus.left_node_id, SET_INPUT_TORQUE),
         encode_set_input_torque(f32q.encode(bus.direction_left * torque_left_raw, sc.torque))),
        (frame_id(bus.right_node_id, SET_INPUT_TORQUE),
         encode_set_input_torque(f32q.encode(bus.direction_right * torque_right_raw, sc.torque))),
    ]  # fmt: skip


class WheelSample(NamedTuple):
    """One axis' encoder estimates converted to the controller's wheel inputs, with each conversion's status."""

    pos_status: f32q.Status
    enc_raw: int
    vel_status: f32q.Status
    speed_raw: int

    @property
    def ok(self) -> bool:
        """Both values valid (the firmware counts and drops the frame otherwise)."""
        return self.pos_status == f32q.Status.OK and self.vel_status == f32q.Status.OK


def wheel_sample(bus: BusConfig, side: str, est: EncoderEstimates) -> WheelSample:
    """``enc_*_raw`` (4096 counts per wheel turn) and ``speed_*_raw`` (2^-9 rad/s) from one axis' estimates.

    The direction is a sign flip of the float before decoding (exact; ``f32q.decode`` rounds ties away from
    zero, so it is symmetric).
    """
    if side not in ("left", "right"):
        raise ProtocolError(f"side must be left or right, got {side!r}")
    sc = f32q.bus_scales(bus)
    flip = (bus.direction_left if side == "left" else bus.direction_right) < 0
    pos = f32q.negate(est.pos_bits) if flip else est.pos_bits
    vel = f32q.negate(est.vel_bits) if flip else est.vel_bits
    ps, enc = f32q.decode(pos, sc.pos, sc.pos_limit)
    vs, speed = f32q.decode(vel, sc.vel, sc.vel_limit)
    return WheelSample(ps, enc, vs, speed)
