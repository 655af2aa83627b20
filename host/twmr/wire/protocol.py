"""The CAN protocol on the host: the DBC contract (firmware/can/twmr.dbc), fast frame codecs, and its C generation.

The DBC is loaded once with cantools. Encoding and decoding in the lockstep
loop use precomputed ``struct`` layouts and per-message CRC seeds instead of
cantools' generic codec (about 15x faster); on loading, every layout is
checked against the DBC, and the tests check the fast path against cantools
on random values. All signal values are the raw integers of
docs/interfaces.md; the E2E protection is ``twmr.wire.e2e`` (profile 11).

Typical lockstep use::

    proto = protocol()
    imu, left, right = proto.encode_sensors(counter, pitch, pitch_rate, yaw_rate, enc_l, speed_l, enc_r, speed_r)
    # send (IMU_ID, imu), (WHEEL_LEFT_ID, left), (WHEEL_RIGHT_ID, right)
    torque = proto.decode_torque(data)  # raises ProtocolError on a bad frame
"""

from __future__ import annotations

import enum
import functools
import re
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import cantools
from cantools.database.can import Database, Message

from twmr.errors import ProtocolError
from twmr.files import REPO_ROOT
from twmr.wire import e2e as e2e

#: The single contract: firmware/can/twmr.dbc in the repository.
DBC_PATH = REPO_ROOT / "firmware" / "can" / "twmr.dbc"

# Frame identifiers (checked against the DBC on loading). Lower ID = higher
# arbitration priority; docs/protocol.md explains the order.
HOST_COMMAND_ID = 0x100
TORQUE_COMMAND_ID = 0x101
IMU_ID = 0x102
WHEEL_LEFT_ID = 0x103
WHEEL_RIGHT_ID = 0x104
FW_STATUS_ID = 0x105
FW_TELEMETRY_ID = 0x106
FW_REJECTS_ID = 0x107
#: The simulator's clock (lockstep HIL only): a firmware started with ``--clock can`` ticks on it.
SIM_CLOCK_ID = 0x108
#: The firmware's identity (protocol version, design hash): at boot and on ModeRequest IDENTIFY.
FW_IDENTITY_ID = 0x109
#: The 11-bit block reserved for the robot: ``id & ID_BLOCK_MASK == ID_BLOCK_BASE`` (the firmware's filter).
ID_BLOCK_BASE = 0x100
ID_BLOCK_MASK = 0x7F0
#: The three frames of one step's sensor set, in the order the host sends them.
SENSOR_IDS = (IMU_ID, WHEEL_LEFT_ID, WHEEL_RIGHT_ID)
#: SensorCounter value of a torque/telemetry frame that answers no sensor set (sent on a fault or a disable).
UNSOLICITED = 0xF
FRAME_LEN = e2e.FRAME_LEN

INT16_MAX = 0x7FFF
INT32_MAX = 0x7FFFFFFF
INT24_MAX = 0x7FFFFF
#: FwTelemetry.S1/S2 carry s in 2^-S_WIRE_FRAC N*m*s, whatever the controller's own format.
S_WIRE_FRAC = 16


class ModeRequest(enum.IntEnum):
    """HostCommand.ModeRequest."""

    NONE = 0
    ENABLE = 1
    DISABLE = 2
    CLEAR_FAULT = 3
    IDENTIFY = 4  #: the firmware answers with FwIdentity; no mode change


class Mode(enum.IntEnum):
    """FwStatus.Mode."""

    IDLE = 0
    RUN = 1
    FAULT = 2


class Fault(enum.IntEnum):
    """FwStatus.FaultCode: the firmware's one fault enum (firmware/core/mode.h, fixed numbers)."""

    NONE = 0
    WATCHDOG = 1
    TILT_LIMIT = 2
    TX_FAILED = 3
    CLOCK_LOST = 4
    AXIS_ERROR = 5  #: ODrive profile: an axis reported an error in its Heartbeat
    NODE_STALE = 6  #: ODrive profile: an axis' encoder estimates or heartbeat stopped


class CommandFrame(NamedTuple):
    """HostCommand, decoded (raw units)."""

    counter: int
    mode_request: int
    position_ref_raw: int
    heading_ref_raw: int


class TorqueFrame(NamedTuple):
    """TorqueCommand, decoded: torques in 2^-8 N*m, ``step`` and ``sensor_counter`` of the set it answers."""

    counter: int
    sensor_counter: int
    torque_left_raw: int
    torque_right_raw: int
    step: int


class ImuFrame(NamedTuple):
    """Imu, decoded (raw units)."""

    counter: int
    pitch_raw: int
    pitch_rate_raw: int
    yaw_rate_raw: int


class WheelFrame(NamedTuple):
    """WheelLeft / WheelRight, decoded (raw units)."""

    counter: int
    enc_raw: int
    speed_raw: int


class StatusFrame(NamedTuple):
    """FwStatus, decoded."""

    counter: int
    mode: int
    fault: int
    step_count: int
    saturation_count: int
    incomplete_sets: int


class TelemetryFrame(NamedTuple):
    """FwTelemetry, decoded: the sliding variables s1, s2 in 2^-16 N*m*s (saturated to 24 bits)."""

    counter: int
    sensor_counter: int
    s1_raw: int
    s2_raw: int


class RejectsFrame(NamedTuple):
    """FwRejects, decoded: rejected-frame counters per class (mod 256)."""

    counter: int
    wrong_id: int
    wrong_dlc: int
    bad_crc: int
    repeated_counter: int
    skipped_counter: int
    out_of_range: int


class ClockFrame(NamedTuple):
    """SimClock, decoded: the simulator's control-period count."""

    counter: int
    tick: int


class IdentityFrame(NamedTuple):
    """FwIdentity, decoded: the firmware's protocol version and the first 32 bits of its design's SHA-256."""

    counter: int
    protocol_version: int
    design_hash: int


#: A decoded payload, one of the message tuples above (the raw frame type is ``twmr.wire.transport.Frame``).
Decoded = (
    IdentityFrame
    | CommandFrame
    | TorqueFrame
    | ImuFrame
    | WheelFrame
    | StatusFrame
    | TelemetryFrame
    | RejectsFrame
    | ClockFrame
)

# The layout the fast path assumes, per message: (signal, start bit, length, signed), little endian.
# Bytes 0 (Crc) and the low nibble of byte 1 (Counter) are common to every message.
_LAYOUTS: dict[str, tuple[tuple[str, int, int, bool], ...]] = {
    "HostCommand": (("ModeRequest", 12, 4, False), ("PositionRef", 16, 32, True), ("HeadingRef", 48, 16, True)),
    "TorqueCommand": (
        ("SensorCounter", 12, 4, False),
        ("TorqueLeft", 16, 16, True),
        ("TorqueRight", 32, 16, True),
        ("Step", 48, 16, False),
    ),
    "Imu": (("Pitch", 16, 16, True), ("PitchRate", 32, 16, True), ("YawRate", 48, 16, True)),
    "WheelLeft": (("EncAngle", 16, 32, True), ("Speed", 48, 16, True)),
    "WheelRight": (("EncAngle", 16, 32, True), ("Speed", 48, 16, True)),
    "FwStatus": (
        ("Mode", 12, 4, False),
        ("FaultCode", 16, 8, False),
        ("StepCount", 24, 16, False),
        ("SaturationCount", 40, 16, False),
        ("IncompleteSets", 56, 8, False),
    ),
    "FwTelemetry": (("SensorCounter", 12, 4, False), ("S1", 16, 24, True), ("S2", 40, 24, True)),
    "FwRejects": (
        ("WrongId", 16, 8, False),
        ("WrongDlc", 24, 8, False),
        ("BadCrc", 32, 8, False),
        ("RepeatedCounter", 40, 8, False),
        ("SkippedCounter", 48, 8, False),
        ("OutOfRange", 56, 8, False),
    ),
    "SimClock": (("Tick", 16, 32, False),),
    "FwIdentity": (("ProtocolVersion", 16, 8, False), ("DesignHash", 24, 32, False)),
}
_IDS = {
    "HostCommand": HOST_COMMAND_ID,
    "TorqueCommand": TORQUE_COMMAND_ID,
    "Imu": IMU_ID,
    "WheelLeft": WHEEL_LEFT_ID,
    "WheelRight": WHEEL_RIGHT_ID,
    "FwStatus": FW_STATUS_ID,
    "FwTelemetry": FW_TELEMETRY_ID,
    "FwRejects": FW_REJECTS_ID,
    "SimClock": SIM_CLOCK_ID,
    "FwIdentity": FW_IDENTITY_ID,
}
_NAMES = {v: k for k, v in _IDS.items()}

_S_IMU = struct.Struct("<BBhhh")
_S_WHEEL = struct.Struct("<BBih")
_S_CMD = struct.Struct("<BBih")
_S_TORQUE = struct.Struct("<BBhhH")
_S_STATUS = struct.Struct("<BBBHHB")
_S_REJECTS = struct.Struct("<BB6B")
_S_CLOCK = struct.Struct("<BBIH")
_S_IDENTITY = struct.Struct("<BBBIB")
_VERSION_RE = re.compile(r"twmr-(\d+)")


def frame_name(arbitration_id: int) -> str:
    """The DBC message name of ``arbitration_id``, or a hex string for an unknown ID."""
    return _NAMES.get(arbitration_id, f"0x{arbitration_id:X}")


def _describe(arbitration_id: int) -> str:
    return f"{frame_name(arbitration_id)} (0x{arbitration_id:03X})"


_crc = e2e.crc8_frame


def _check_counter(counter: int) -> None:
    if not 0 <= counter < e2e.COUNTER_MODULUS:
        raise ProtocolError(f"alive counter must be 0..{e2e.COUNTER_MODULUS - 1}, got {counter!r}")


def _range_error(name: str, value: int, lo: int, hi: int) -> ProtocolError:
    return ProtocolError(f"{name} = {value!r} is outside its DBC range {lo}..{hi}")


class TwmrProtocol:
    """Codecs for every message of the DBC; build it once with ``protocol()`` (it loads and checks the DBC)."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.messages: dict[str, Message] = {}
        self.data_ids: dict[str, int] = {}
        self._verify(db)
        seeds = {name: e2e.data_id_seed(did) for name, did in self.data_ids.items()}
        self._seed_cmd = seeds["HostCommand"]
        self._seed_torque = seeds["TorqueCommand"]
        self._seed_imu = seeds["Imu"]
        self._seed_left = seeds["WheelLeft"]
        self._seed_right = seeds["WheelRight"]
        self._seed_status = seeds["FwStatus"]
        self._seed_telem = seeds["FwTelemetry"]
        self._seed_rejects = seeds["FwRejects"]
        self._seed_clock = seeds["SimClock"]
        self._seed_identity = seeds["FwIdentity"]
        self._seed_by_id = {_IDS[name]: seed for name, seed in seeds.items()}

    # ------------------------------------------------------------------ loading ----
    def _verify(self, db: Database) -> None:
        """Check that the DBC still has the layout this module's fast path hard-codes."""
        for name, layout in _LAYOUTS.items():
            try:
                msg = db.get_message_by_name(name)
            except KeyError:
                raise ProtocolError(f"DBC has no message {name}") from None
            if msg.frame_id != _IDS[name] or msg.length != FRAME_LEN or msg.is_extended_frame:
                raise ProtocolError(
                    f"DBC message {name}: expected standard ID 0x{_IDS[name]:03X} with 8 bytes, "
                    f"got 0x{msg.frame_id:X} with {msg.length}"
                )
            expected = (("Crc", 0, 8, False), ("Counter", 8, 4, False), *layout)
            got = tuple((s.name, s.start, s.length, s.is_signed) for s in sorted(msg.signals, key=lambda s: s.start))
            if got != expected or any(s.byte_order != "little_endian" for s in msg.signals):
                raise ProtocolError(f"DBC message {name}: layout {got} differs from the fast path's {expected}")
            attrs = msg.dbc.attributes if msg.dbc is not None else {}
            if "E2EDataID" not in attrs:
                raise ProtocolError(f"DBC message {name} has no E2EDataID attribute")
            self.messages[name] = msg
            self.data_ids[name] = int(attrs["E2EDataID"].value)
        if len(set(self.data_ids.values())) != len(self.data_ids):
            raise ProtocolError("DBC E2EDataID values are not unique")
        for name, frame_id in _IDS.items():
            if frame_id & ID_BLOCK_MASK != ID_BLOCK_BASE:
                raise ProtocolError(f"{name} 0x{frame_id:03X} is outside the robot's ID block")
        m = _VERSION_RE.fullmatch(db.version or "")
        if m is None:
            raise ProtocolError(f"DBC VERSION {db.version!r} is not 'twmr-N' (the protocol version)")
        #: The protocol version (DBC ``VERSION "twmr-N"``): bumped on every change of the wire contract.
        self.version = int(m.group(1))

    # ------------------------------------------------------------- host -> fw ----
    def encode_sensors(
        self,
        counter: int,
        pitch_raw: int,
        pitch_rate_raw: int,
        yaw_rate_raw: int,
        enc_left_raw: int,
        speed_left_raw: int,
        enc_right_raw: int,
        speed_right_raw: int,
    ) -> tuple[bytes, bytes, bytes]:
        """The Imu, WheelLeft and WheelRight frames (payloads of SENSOR_IDS) of one step, all with ``counter``.

        Raises ``ProtocolError`` if a value is outside its DBC range (int16
        signals +-32767, int32 signals +-(2^31 - 1)) or the counter is not 0..14.
        """
        _check_counter(counter)
        for name, v in (
            ("pitch_raw", pitch_raw),
            ("pitch_rate_raw", pitch_rate_raw),
            ("yaw_rate_raw", yaw_rate_raw),
            ("speed_left_raw", speed_left_raw),
            ("speed_right_raw", speed_right_raw),
        ):
            if not -INT16_MAX <= v <= INT16_MAX:
                raise _range_error(name, v, -INT16_MAX, INT16_MAX)
        if not -INT32_MAX <= enc_left_raw <= INT32_MAX:
            raise _range_error("enc_left_raw", enc_left_raw, -INT32_MAX, INT32_MAX)
        if not -INT32_MAX <= enc_right_raw <= INT32_MAX:
            raise _range_error("enc_right_raw", enc_right_raw, -INT32_MAX, INT32_MAX)
        imu = bytearray(_S_IMU.pack(0, counter, pitch_raw, pitch_rate_raw, yaw_rate_raw))
        imu[0] = _crc(self._seed_imu, imu)
        left = bytearray(_S_WHEEL.pack(0, counter, enc_left_raw, speed_left_raw))
        left[0] = _crc(self._seed_left, left)
        right = bytearray(_S_WHEEL.pack(0, counter, enc_right_raw, speed_right_raw))
        right[0] = _crc(self._seed_right, right)
        return bytes(imu), bytes(left), bytes(right)

    def encode_clock(self, counter: int, tick: int) -> bytes:
        """The SimClock payload: the simulator's period count ``tick`` (taken mod 2^32), bytes 6..7 zero."""
        _check_counter(counter)
        data = bytearray(_S_CLOCK.pack(0, counter, tick & 0xFFFFFFFF, 0))
        data[0] = _crc(self._seed_clock, data)
        return bytes(data)

    def encode_input(self, counter: int, raw: Any) -> tuple[bytes, bytes, bytes]:
        """``encode_sensors`` from an ``oismc_input``-like object (``twmr.sim.sensors.RawInput``: same field names).

        Only the sensor fields are used; the setpoints travel in HostCommand.
        """
        return self.encode_sensors(
            counter,
            raw.pitch_raw,
            raw.pitch_rate_raw,
            raw.yaw_rate_raw,
            raw.enc_left_raw,
            raw.speed_left_raw,
            raw.enc_right_raw,
            raw.speed_right_raw,
        )

    def encode_command(
        self, counter: int, mode_request: int = ModeRequest.NONE, position_ref_raw: int = 0, heading_ref_raw: int = 0
    ) -> bytes:
        """The HostCommand payload: a mode request (ModeRequest) and the setpoints in raw units."""
        _check_counter(counter)
        if not 0 <= mode_request <= ModeRequest.IDENTIFY:
            raise _range_error("mode_request", mode_request, 0, int(ModeRequest.IDENTIFY))
        if not -INT32_MAX <= position_ref_raw <= INT32_MAX:
            raise _range_error("position_ref_raw", position_ref_raw, -INT32_MAX, INT32_MAX)
        if not -INT16_MAX <= heading_ref_raw <= INT16_MAX:
            raise _range_error("heading_ref_raw", heading_ref_raw, -INT16_MAX, INT16_MAX)
        data = bytearray(_S_CMD.pack(0, counter | (int(mode_request) << 4), position_ref_raw, heading_ref_raw))
        data[0] = _crc(self._seed_cmd, data)
        return bytes(data)

    # ------------------------------------------------------------- fw -> host ----
    def encode_torque(
        self, counter: int, sensor_counter: int, torque_left_raw: int, torque_right_raw: int, step: int
    ) -> bytes:
        """The TorqueCommand payload the firmware sends (the twin builds the bytes it expects with this)."""
        _check_counter(counter)
        if not 0 <= sensor_counter <= 15:
            raise _range_error("sensor_counter", sensor_counter, 0, 15)
        for name, v in (("torque_left_raw", torque_left_raw), ("torque_right_raw", torque_right_raw)):
            if not -INT16_MAX <= v <= INT16_MAX:
                raise _range_error(name, v, -INT16_MAX, INT16_MAX)
        data = bytearray(
            _S_TORQUE.pack(0, counter | (sensor_counter << 4), torque_left_raw, torque_right_raw, step & 0xFFFF)
        )
        data[0] = _crc(self._seed_torque, data)
        return bytes(data)

    def encode_status(
        self, counter: int, mode: int, fault: int, step_count: int, saturation_count: int, incomplete_sets: int
    ) -> bytes:
        """The FwStatus payload (counts are taken modulo their field width, as the firmware does)."""
        _check_counter(counter)
        if not 0 <= mode <= 2:
            raise _range_error("mode", mode, 0, 2)
        data = bytearray(
            _S_STATUS.pack(
                0, counter | (mode << 4), fault & 0xFF, step_count & 0xFFFF, saturation_count & 0xFFFF,
                incomplete_sets & 0xFF,
            )
        )  # fmt: skip
        data[0] = _crc(self._seed_status, data)
        return bytes(data)

    def encode_telemetry(self, counter: int, sensor_counter: int, s1_raw: int, s2_raw: int) -> bytes:
        """The FwTelemetry payload: s1, s2 in 2^-16 N*m*s, saturated to +-(2^23 - 1) like the firmware."""
        _check_counter(counter)
        s1 = max(-INT24_MAX, min(INT24_MAX, s1_raw))
        s2 = max(-INT24_MAX, min(INT24_MAX, s2_raw))
        data = bytearray(8)
        data[1] = counter | ((sensor_counter & 0xF) << 4)
        data[2:5] = s1.to_bytes(3, "little", signed=True)
        data[5:8] = s2.to_bytes(3, "little", signed=True)
        data[0] = _crc(self._seed_telem, data)
        return bytes(data)

    def encode_rejects(self, counter: int, counts: RejectsFrame | tuple[int, ...]) -> bytes:
        """The FwRejects payload from six counts (wrong_id, wrong_dlc, bad_crc, repeated, skipped, out_of_range)."""
        _check_counter(counter)
        values = tuple(counts)[-6:] if isinstance(counts, RejectsFrame) else tuple(counts)
        if len(values) != 6:
            raise ProtocolError(f"FwRejects needs 6 counts, got {len(values)}")
        data = bytearray(_S_REJECTS.pack(0, counter, *(v & 0xFF for v in values)))
        data[0] = _crc(self._seed_rejects, data)
        return bytes(data)

    def encode_identity(self, counter: int, protocol_version: int, design_hash: int) -> bytes:
        """The FwIdentity payload: protocol version (uint8) and the design hash prefix (uint32), byte 7 zero."""
        _check_counter(counter)
        data = bytearray(_S_IDENTITY.pack(0, counter, protocol_version & 0xFF, design_hash & 0xFFFFFFFF, 0))
        data[0] = _crc(self._seed_identity, data)
        return bytes(data)

    # ---------------------------------------------------------------- decoding ----
    def _checked(self, arbitration_id: int, seed: int, data: bytes | bytearray) -> None:
        if len(data) != FRAME_LEN:
            raise ProtocolError(f"{_describe(arbitration_id)}: DLC {len(data)}, expected {FRAME_LEN}")
        if data[1] & 0xF == e2e.COUNTER_INVALID:
            raise ProtocolError(f"{_describe(arbitration_id)}: alive counter 15 is invalid (E2E profile 11)")
        crc = _crc(seed, data)
        if data[0] != crc:
            raise ProtocolError(
                f"{_describe(arbitration_id)}: E2E CRC mismatch: byte 0 is 0x{data[0]:02X}, expected 0x{crc:02X} "
                f"for data ID 0x{self.data_ids[frame_name(arbitration_id)]:04X} (frame {bytes(data).hex()})"
            )

    def decode_torque(self, data: bytes | bytearray) -> TorqueFrame:
        """Check (DLC, counter, CRC) and decode a TorqueCommand payload; raises ``ProtocolError``."""
        if len(data) != 8 or _crc(self._seed_torque, data) != data[0] or data[1] & 0xF == 0xF:
            self._checked(TORQUE_COMMAND_ID, self._seed_torque, data)
        _, b1, tl, tr, step = _S_TORQUE.unpack(data)
        return TorqueFrame(b1 & 0xF, b1 >> 4, tl, tr, step)

    def decode_status(self, data: bytes | bytearray) -> StatusFrame:
        """Check and decode a FwStatus payload."""
        self._checked(FW_STATUS_ID, self._seed_status, data)
        _, b1, fault, steps, sat, incomplete = _S_STATUS.unpack(data)
        return StatusFrame(b1 & 0xF, b1 >> 4, fault, steps, sat, incomplete)

    def decode_telemetry(self, data: bytes | bytearray) -> TelemetryFrame:
        """Check and decode a FwTelemetry payload."""
        self._checked(FW_TELEMETRY_ID, self._seed_telem, data)
        b1 = data[1]
        return TelemetryFrame(
            b1 & 0xF,
            b1 >> 4,
            int.from_bytes(data[2:5], "little", signed=True),
            int.from_bytes(data[5:8], "little", signed=True),
        )

    def decode_rejects(self, data: bytes | bytearray) -> RejectsFrame:
        """Check and decode a FwRejects payload."""
        self._checked(FW_REJECTS_ID, self._seed_rejects, data)
        _, b1, *counts = _S_REJECTS.unpack(data)
        return RejectsFrame(b1 & 0xF, *counts)

    def decode_command(self, data: bytes | bytearray) -> CommandFrame:
        """Check and decode a HostCommand payload (range-checked like the firmware)."""
        self._checked(HOST_COMMAND_ID, self._seed_cmd, data)
        _, b1, pos, heading = _S_CMD.unpack(data)
        if b1 >> 4 > ModeRequest.IDENTIFY:
            raise _range_error("HostCommand.ModeRequest", b1 >> 4, 0, int(ModeRequest.IDENTIFY))
        if pos == -INT32_MAX - 1:
            raise _range_error("HostCommand.PositionRef", pos, -INT32_MAX, INT32_MAX)
        if heading == -INT16_MAX - 1:
            raise _range_error("HostCommand.HeadingRef", heading, -INT16_MAX, INT16_MAX)
        return CommandFrame(b1 & 0xF, b1 >> 4, pos, heading)

    def decode_imu(self, data: bytes | bytearray) -> ImuFrame:
        """Check and decode an Imu payload (range-checked like the firmware)."""
        self._checked(IMU_ID, self._seed_imu, data)
        _, b1, pitch, rate, yaw = _S_IMU.unpack(data)
        for name, v in (("Pitch", pitch), ("PitchRate", rate), ("YawRate", yaw)):
            if v == -INT16_MAX - 1:
                raise _range_error(f"Imu.{name}", v, -INT16_MAX, INT16_MAX)
        return ImuFrame(b1 & 0xF, pitch, rate, yaw)

    def decode_wheel(self, arbitration_id: int, data: bytes | bytearray) -> WheelFrame:
        """Check and decode a WheelLeft or WheelRight payload (range-checked like the firmware)."""
        if arbitration_id not in (WHEEL_LEFT_ID, WHEEL_RIGHT_ID):
            raise ProtocolError(f"{_describe(arbitration_id)} is not a wheel frame")
        self._checked(arbitration_id, self._seed_by_id[arbitration_id], data)
        _, b1, enc, speed = _S_WHEEL.unpack(data)
        if enc == -INT32_MAX - 1:
            raise _range_error(f"{frame_name(arbitration_id)}.EncAngle", enc, -INT32_MAX, INT32_MAX)
        if speed == -INT16_MAX - 1:
            raise _range_error(f"{frame_name(arbitration_id)}.Speed", speed, -INT16_MAX, INT16_MAX)
        return WheelFrame(b1 & 0xF, enc, speed)

    def decode_clock(self, data: bytes | bytearray) -> ClockFrame:
        """Check and decode a SimClock payload."""
        self._checked(SIM_CLOCK_ID, self._seed_clock, data)
        _, b1, tick, _ = _S_CLOCK.unpack(data)
        return ClockFrame(b1 & 0xF, tick)

    def decode_identity(self, data: bytes | bytearray) -> IdentityFrame:
        """Check and decode a FwIdentity payload."""
        self._checked(FW_IDENTITY_ID, self._seed_identity, data)
        _, b1, version, design_hash, _ = _S_IDENTITY.unpack(data)
        return IdentityFrame(b1 & 0xF, version, design_hash)

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> Decoded:
        """Check and decode any message of the DBC by its ID; an unknown ID raises ``ProtocolError``."""
        if arbitration_id == TORQUE_COMMAND_ID:
            return self.decode_torque(data)
        if arbitration_id == FW_STATUS_ID:
            return self.decode_status(data)
        if arbitration_id == FW_TELEMETRY_ID:
            return self.decode_telemetry(data)
        if arbitration_id == FW_REJECTS_ID:
            return self.decode_rejects(data)
        if arbitration_id == HOST_COMMAND_ID:
            return self.decode_command(data)
        if arbitration_id == IMU_ID:
            return self.decode_imu(data)
        if arbitration_id in (WHEEL_LEFT_ID, WHEEL_RIGHT_ID):
            return self.decode_wheel(arbitration_id, data)
        if arbitration_id == SIM_CLOCK_ID:
            return self.decode_clock(data)
        if arbitration_id == FW_IDENTITY_ID:
            return self.decode_identity(data)
        raise ProtocolError(f"frame ID 0x{arbitration_id:X} is not in the DBC ({DBC_PATH.name})")

    # ------------------------------------------------- cantools (reference) path ----
    def encode_raw(
        self, name: str, signals: Mapping[str, int], counter: int, *, strict: bool = True, crc: int | None = None
    ) -> bytes:
        """Encode message ``name`` from raw signal values with cantools, then E2E-protect it.

        The slow reference path: tests compare the fast codecs with it, and
        ``strict=False`` / an explicit ``crc`` craft invalid frames on purpose.
        Missing signals are 0; Crc and Counter are filled in here.
        """
        msg = self.messages.get(name)
        if msg is None:
            raise ProtocolError(f"no message {name!r} in the DBC; known: {', '.join(self.messages)}")
        values: dict[str, Any] = {s.name: 0 for s in msg.signals}
        unknown = set(signals) - set(values)
        if unknown:
            raise ProtocolError(f"{name} has no signal(s) {', '.join(sorted(unknown))}")
        values.update(signals)
        values["Counter"] = counter & 0xF
        values["Crc"] = 0
        try:
            data = bytearray(msg.encode(values, scaling=False, strict=strict))
        except Exception as exc:  # cantools raises EncodeError or ValueError subclasses
            raise ProtocolError(f"{name}: {exc}") from exc
        data[0] = e2e.e2e_crc(self.data_ids[name], data) if crc is None else crc
        return bytes(data)

    def decode_raw(self, arbitration_id: int, data: bytes | bytearray) -> dict[str, int]:
        """Decode with cantools to raw signal values (no E2E check): the reference for the fast decoders."""
        try:
            msg = self.db.get_message_by_frame_id(arbitration_id)
        except KeyError:
            raise ProtocolError(f"frame ID 0x{arbitration_id:X} is not in the DBC") from None
        try:
            decoded = msg.decode(bytes(data), scaling=False, decode_choices=False)
        except Exception as exc:
            raise ProtocolError(f"{_describe(arbitration_id)}: {exc}") from exc
        return {k: int(v) for k, v in decoded.items()}  # type: ignore[arg-type, union-attr]


@functools.cache
def database(path: Path = DBC_PATH) -> Database:
    """The DBC loaded with cantools (once per path)."""
    if not path.is_file():
        raise ProtocolError(f"DBC not found: {path}")
    try:
        db = cantools.database.load_file(str(path), database_format="dbc")
    except Exception as exc:  # cantools raises its own ParseError/UnsupportedDatabaseFormatError family
        raise ProtocolError(f"cannot load {path}: {exc}") from exc
    if not isinstance(db, Database):
        raise ProtocolError(f"{path} is not a CAN database")
    return db


@functools.cache
def protocol(path: Path = DBC_PATH) -> TwmrProtocol:
    """The codecs built from (and checked against) the DBC; cached."""
    return TwmrProtocol(database(path))


# ---------------------------------------------------------------------- bus load ----
def worst_case_frame_bits(data_bytes: int = FRAME_LEN, *, extended: bool = False) -> int:
    """Bit times of one classic CAN data frame with the most stuff bits it can have.

    ``g + 8 n`` bits are subject to stuffing (g = 34 for an 11-bit ID: SOF,
    ID, RTR, IDE, r0, DLC and the 15-bit CRC; 54 for a 29-bit ID), at most
    one stuff bit per 4 of them after the first, plus 13 unstuffed bits (CRC
    and ACK delimiters, ACK slot, 7 EOF, 3 intermission): Davis, Burns,
    Bril, Lukkien (2007), "CAN schedulability analysis: refuted, revisited and revised", eq. 2.
    """
    if not 0 <= data_bytes <= 8:
        raise ProtocolError(f"classic CAN carries 0..8 data bytes, not {data_bytes}")
    g = 54 if extended else 34
    return g + 8 * data_bytes + 13 + (g + 8 * data_bytes - 1) // 4


# ------------------------------------------------------------------ C generation ----
_GENERATED_LINE = re.compile(r"generated by cantools version \S+ [^\n]*?\.$", re.MULTILINE)
C_HEADER_NAME = "twmr.h"
C_SOURCE_NAME = "twmr.c"
C_E2E_HEADER_NAME = "twmr_e2e.h"


def _e2e_header(proto: TwmrProtocol) -> str:
    lines = [
        "/* E2E data IDs and the ID block of firmware/can/twmr.dbc.",
        " * Generated by twmr.wire.protocol.generate_c_sources() (twmr codegen): do not edit. */",
        "#ifndef TWMR_E2E_H",
        "#define TWMR_E2E_H",
        "",
        f"/* The protocol version (DBC VERSION twmr-{proto.version}): FwIdentity.ProtocolVersion. */",
        f"#define TWMR_PROTOCOL_VERSION ({proto.version}u)",
        "",
        "/* The frame layout of AUTOSAR E2E profile 11, DataIDMode BOTH: the 16-bit data ID of each",
        " * message (DBC attribute E2EDataID) seeds its CRC and is never transmitted. */",
    ]
    for name, msg in proto.messages.items():
        macro = re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()
        lines.append(
            f"#define TWMR_{macro}_E2E_DATA_ID (0x{proto.data_ids[name]:04X}u) /* frame 0x{msg.frame_id:03X} */"
        )
    lines += [
        "",
        "/* The robot's 11-bit ID block: id & TWMR_ID_BLOCK_MASK == TWMR_ID_BLOCK_BASE. */",
        f"#define TWMR_ID_BLOCK_BASE (0x{ID_BLOCK_BASE:03X}u)",
        f"#define TWMR_ID_BLOCK_MASK (0x{ID_BLOCK_MASK:03X}u)",
        "",
        "/* Alive counters count 0..14 and wrap; 15 is invalid. */",
        f"#define TWMR_E2E_COUNTER_MODULUS ({e2e.COUNTER_MODULUS}u)",
        "/* The receive window (E2E MaxDeltaCounter): a counter 2..this ahead is accepted and",
        " * counted as loss (OKSOMELOST); further ahead or behind is rejected (WRONGSEQUENCE). */",
        f"#define TWMR_E2E_MAX_DELTA_COUNTER ({e2e.MAX_DELTA_COUNTER}u)",
        "",
        "/* CRC-8H2F (AUTOSAR E2E profile 2's polynomial), MSB first: the register after shifting",
        " * byte r through it is TWMR_E2E_CRC8_TABLE[r] (twmr.wire.e2e.CRC8_TABLE). */",
        f"#define TWMR_E2E_CRC8_POLY (0x{e2e.CRC8H2F_POLY:02X}u)",
        "#define TWMR_E2E_CRC8_TABLE_INIT \\",
        "    { \\",
        *(
            "        " + ", ".join(f"0x{v:02X}u" for v in e2e.CRC8_TABLE[i : i + 8]) + (", \\" if i < 248 else " \\")
            for i in range(0, 256, 8)
        ),
        "    }",
        "",
        "#endif /* TWMR_E2E_H */",
        "",
    ]
    return "\n".join(lines)


def generate_c_sources(path: Path = DBC_PATH) -> dict[str, bytes]:
    """The firmware's frame C for the DBC: what ``cantools generate_c_source --no-floating-point-numbers`` writes.

    Returns ``{file name: content}`` for ``firmware/generated/``: ``twmr.h``
    and ``twmr.c`` from cantools (its "generated by cantools version X
    <date>" line replaced by a fixed one, so regeneration is byte-identical),
    plus ``twmr_e2e.h`` with the E2E data IDs, which cantools does not emit.
    """
    from cantools.database.can.c_source import generate

    proto = protocol(path)
    header, source, _fuzzer, _makefile = generate(
        proto.db,
        "twmr",
        C_HEADER_NAME,
        C_SOURCE_NAME,
        "twmr_fuzzer.c",
        floating_point_numbers=False,
    )
    fixed = f"generated by cantools from {path.name} (twmr codegen)."
    out: dict[str, bytes] = {}
    for name, text in ((C_HEADER_NAME, header), (C_SOURCE_NAME, source)):
        text, n = _GENERATED_LINE.subn(fixed, text)
        if n != 1:
            raise ProtocolError(f"cantools output for {name} lacks the expected 'generated by cantools' line")
        out[name] = text.encode()
    out[C_E2E_HEADER_NAME] = _e2e_header(proto).encode()
    return out
