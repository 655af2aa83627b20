"""Replay a recorded CAN log through the twin: does every torque frame match what the twin computes?

The log is any python-can format (candump ``.log``, ``.asc``, ``.blf``) as
written by ``twmr hil --log``, or an MCAP recording (``twmr hil --record``).
The replay follows the firmware's own rules:
a HostCommand ENABLE resets the controller (s(0) = 0 at the next step) and
sets the references; a sensor set is complete when the Imu, WheelLeft and
WheelRight frames of one alive counter have arrived; the TorqueCommand that
answers it (same sensor counter) must equal the twin's bytes, alive counter
included (the firmware's counter advances by one per torque frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can

from . import protocol as proto_mod
from .designfile import DesignFile, load_design
from .e2e import COUNTER_MODULUS as COUNTER_MOD
from .errors import ProtocolError, UsageError
from .fixedpoint import fixed_point_design
from .recording import read_frames as read_mcap_frames
from .sensors import RawInput
from .twin import TwinController


@dataclass
class ReplayResult:
    """Counts of a replay; ``examples`` holds the first mismatching steps."""

    frames: int = 0
    steps: int = 0
    compared: int = 0
    mismatches: int = 0
    invalid_frames: int = 0
    unanswered_sets: int = 0
    examples: list[dict[str, object]] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        return {
            "frames": self.frames,
            "steps": self.steps,
            "compared": self.compared,
            "mismatches": self.mismatches,
            "invalid_frames": self.invalid_frames,
            "unanswered_sets": self.unanswered_sets,
            "examples": self.examples,
        }


def replay(log_path: Path, design_path: Path | None = None, *, design: DesignFile | None = None) -> ReplayResult:
    """Re-run the twin over ``log_path`` with the design of ``design_path`` (or ``design``); rules: module docstring."""
    if not log_path.is_file():
        raise UsageError(f"no such log file: {log_path}")
    fx = fixed_point_design(design if design is not None else load_design(design_path))
    codec = proto_mod.protocol()
    twin = TwinController(fx)
    res = ReplayResult()
    pos_raw = head_raw = 0
    imu: proto_mod.ImuFrame | None = None
    wheels: dict[int, proto_mod.WheelFrame] = {}
    pending: tuple[int, int, int, int] | None = None  # (sensor counter, torque left, torque right, step)
    torque_counter: int | None = None
    step = 0
    try:
        reader = read_mcap_frames(log_path) if log_path.suffix == ".mcap" else can.LogReader(str(log_path))
    except (ValueError, OSError) as exc:
        raise UsageError(f"cannot read CAN log {log_path}: {exc}") from exc
    try:
        for msg in reader:
            res.frames += 1
            fid = msg.arbitration_id
            data = bytes(msg.data)
            try:
                if fid == proto_mod.HOST_COMMAND_ID:
                    cmd = codec.decode_command(data)
                    pos_raw, head_raw = cmd.position_ref_raw, cmd.heading_ref_raw
                    if cmd.mode_request == proto_mod.ModeRequest.ENABLE:
                        twin.reset()
                elif fid == proto_mod.IMU_ID:
                    imu = codec.decode_imu(data)
                elif fid in (proto_mod.WHEEL_LEFT_ID, proto_mod.WHEEL_RIGHT_ID):
                    wheels[fid] = codec.decode_wheel(fid, data)
                elif fid == proto_mod.TORQUE_COMMAND_ID:
                    tq = codec.decode_torque(data)
                    if pending is not None and tq.sensor_counter == pending[0]:
                        counter = torque_counter if torque_counter is not None else tq.counter
                        set_counter, tl, tr, k = pending
                        expected = codec.encode_torque(counter, set_counter, tl, tr, k)
                        res.compared += 1
                        if expected != data:
                            res.mismatches += 1
                            if len(res.examples) < 10:
                                res.examples.append({"step": k, "expected": expected.hex(), "received": data.hex()})
                        pending = None
                    torque_counter = (tq.counter + 1) % COUNTER_MOD
                    continue
                else:
                    continue
            except ProtocolError:
                res.invalid_frames += 1
                continue
            left, right = wheels.get(proto_mod.WHEEL_LEFT_ID), wheels.get(proto_mod.WHEEL_RIGHT_ID)
            if imu is None or left is None or right is None or not imu.counter == left.counter == right.counter:
                continue
            if pending is not None:
                res.unanswered_sets += 1
            raw = RawInput(imu.pitch_raw, imu.pitch_rate_raw, imu.yaw_rate_raw, left.enc_raw, right.enc_raw,
                           left.speed_raw, right.speed_raw, pos_raw, head_raw)  # fmt: skip
            twin(raw)
            out = twin.out.torque_raw
            pending = (imu.counter, out[0], out[1], step)
            step += 1
            res.steps += 1
            imu = None
            wheels.clear()
    finally:
        if hasattr(reader, "stop"):
            reader.stop()
    return res
