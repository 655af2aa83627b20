"""What the mutation run of twmr.mirror.fwmodel found without a test in its map: the port's own clock
(``on_tick``), the SimClock timeout (``on_clock_lost``), a failed transmission (``on_tx_failed``), and the
counters a host adopts from a firmware it did not boot (``adopt_counter``, ``repredict_torque``).

The first two are compared frame by frame with the compiled core in-process; the C has no in-process
entry for a failed transmission, so that one states fw.c's rule (latch TX_FAILED from any mode, once)."""

from __future__ import annotations

from pathlib import Path

import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.fwconst import UNSOLICITED, WATCHDOG_PERIODS
from twmr.mirror.fwmodel import FirmwareModel
from twmr.target import inproc as inproc
from twmr.wire import e2e as e2e
from twmr.wire import protocol as protocol

CODEC = protocol.protocol()




def _pair(library: Path, fx: FixedPointDesign) -> tuple[inproc.InProcessFirmware, FirmwareModel]:
    fw = inproc.InProcessFirmware(library, clock_can=False)
    model = FirmwareModel(fx, clock_can=False)
    assert fw.start() == model.on_boot()
    return fw, model


def _command(fw: inproc.InProcessFirmware, model: FirmwareModel, counter: int, request: int) -> None:
    data = CODEC.encode_command(counter, request)
    assert fw.send(protocol.HOST_COMMAND_ID, data) == model.on_frame(protocol.HOST_COMMAND_ID, data)


def test_the_ports_own_clock_runs_the_watchdog_like_the_core(library: Path, fx: FixedPointDesign) -> None:
    fw, model = _pair(library, fx)
    raws = inproc.trajectory(12)
    _command(fw, model, 0, int(protocol.ModeRequest.ENABLE))
    latched = False
    for k, raw in enumerate(raws[:6]):  # sets and ticks in lockstep: no watchdog
        for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_input(k % 15, raw), strict=True):
            assert fw.send(fid, data) == model.on_frame(fid, data), k
        assert fw.tick() == model.on_tick(), k
    assert model.mode == protocol.Mode.RUN
    for k in range(WATCHDOG_PERIODS + 2):  # then ticks alone: the watchdog latches after its periods
        sent = model.on_tick()
        assert fw.tick() == sent, k
        latched = latched or any(fid == protocol.TORQUE_COMMAND_ID for fid, _ in sent)
    assert model.mode == protocol.Mode.FAULT and model.fault == protocol.Fault.WATCHDOG
    assert latched  # the latch sent a zero torque
    assert fw.summary()["mode"] == int(model.mode)


def test_the_simclock_timeout_latches_in_run_only_like_the_core(library: Path, fx: FixedPointDesign) -> None:
    fw, model = _pair(library, fx)
    assert fw.clock_lost() == model.on_clock_lost() == []  # IDLE: nothing happens
    assert model.mode == protocol.Mode.IDLE
    _command(fw, model, 0, int(protocol.ModeRequest.ENABLE))
    sent = model.on_clock_lost()
    assert fw.clock_lost() == sent
    assert model.mode == protocol.Mode.FAULT and model.fault == protocol.Fault.CLOCK_LOST
    torque = [CODEC.decode_torque(d) for fid, d in sent if fid == protocol.TORQUE_COMMAND_ID]
    assert len(torque) == 1 and torque[0].torque_left_raw == torque[0].torque_right_raw == 0
    assert any(fid == protocol.FW_STATUS_ID for fid, _ in sent)
    assert fw.clock_lost() == model.on_clock_lost() == []  # latched once


@pytest.mark.parametrize("enable", [False, True])
def test_a_failed_transmission_latches_from_any_mode_once(fx: FixedPointDesign, enable: bool) -> None:
    model = FirmwareModel(fx)
    model.on_boot()
    if enable:
        model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE)))
    sent = model.on_tx_failed()
    assert model.mode == protocol.Mode.FAULT and model.fault == protocol.Fault.TX_FAILED
    ids = [fid for fid, _ in sent]
    assert ids == [protocol.TORQUE_COMMAND_ID, protocol.FW_STATUS_ID]
    t = CODEC.decode_torque(sent[0][1])
    assert (t.torque_left_raw, t.torque_right_raw, t.sensor_counter) == (0, 0, UNSOLICITED)
    assert model.on_tx_failed() == []


def test_adopted_counters_continue_the_firmwares_sequence(fx: FixedPointDesign) -> None:
    model = FirmwareModel(fx)
    with pytest.raises(ValueError, match=r"^no TorqueCommand predicted yet$"):
        model.repredict_torque(3)
    model.adopt_counter(protocol.FW_STATUS_ID, 14)  # the firmware's last FwStatus had counter 14
    model.adopt_counter(protocol.TORQUE_COMMAND_ID, 6)
    sent = dict(model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE))))
    assert sent[protocol.FW_STATUS_ID][1] & 0xF == 0  # 14 + 1 wraps past 14 (15 is not an alive counter)
    sent = dict(model.on_tx_failed())
    first = sent[protocol.TORQUE_COMMAND_ID]
    assert first[1] & 0xF == 7
    again = model.repredict_torque(9)  # the same torque, as if the firmware had sent it with counter 9
    assert again[1] & 0xF == 9 and again[2:] == first[2:]
    assert CODEC.decode_torque(again).torque_left_raw == 0
    model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(1, int(protocol.ModeRequest.CLEAR_FAULT)))
    sent = dict(model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(2, int(protocol.ModeRequest.DISABLE))))
    sent = dict(model.on_tx_failed())
    assert sent[protocol.TORQUE_COMMAND_ID][1] & 0xF == 10  # after repredict_torque(9)


def test_on_the_odrive_profile_run_needs_a_heartbeat_first() -> None:
    # fw_init starts both axes' heartbeat ages stale: ENABLE without a heartbeat latches NODE_STALE at the
    # first period, even with fresh encoder estimates.
    from twmr.wire import odrive

    fx = fixed_point_design(load_design(Path(__file__).resolve().parents[1] / "design" / "odrive.toml"))
    model = FirmwareModel(fx)
    model.on_boot()
    bus = fx.design.bus
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 0))
    model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE)))
    assert model.mode == protocol.Mode.RUN
    for node in (bus.left_node_id, bus.right_node_id):
        est = odrive.encode_encoder_estimates(odrive.f32_bits(0.0), odrive.f32_bits(0.0))
        model.on_frame(odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES), est)
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(1, 1))
    assert model.mode == protocol.Mode.FAULT and model.fault == protocol.Fault.NODE_STALE


def test_a_set_is_not_completed_from_a_message_never_received_or_out_of_range(
    library: Path, fx: FixedPointDesign
) -> None:
    fw, model = _pair(library, fx)
    raws = inproc.trajectory(4)
    frames = [dict(zip(protocol.SENSOR_IDS, CODEC.encode_input(k, raw), strict=True)) for k, raw in enumerate(raws)]

    def send(fid: int, data: bytes) -> None:
        assert fw.send(fid, data) == model.on_frame(fid, data), hex(fid)

    _command(fw, model, 0, int(protocol.ModeRequest.ENABLE))
    send(protocol.WHEEL_LEFT_ID, frames[1][protocol.WHEEL_LEFT_ID])
    send(protocol.WHEEL_RIGHT_ID, frames[1][protocol.WHEEL_RIGHT_ID])  # no Imu since boot: nothing to reuse
    assert model.steps_done == 0
    for fid in protocol.SENSOR_IDS:
        send(fid, frames[2][fid])
    assert model.steps_done == 1
    imu = bytearray(frames[3][protocol.IMU_ID])
    imu[2:4] = (-0x8000).to_bytes(2, "little", signed=True)  # pitch at the reserved INT16_MIN: out of range
    imu[0] = e2e.crc8_frame(e2e.data_id_seed(CODEC.data_ids[protocol.frame_name(protocol.IMU_ID)]), bytes(imu))
    send(protocol.IMU_ID, bytes(imu))
    send(protocol.WHEEL_LEFT_ID, frames[3][protocol.WHEEL_LEFT_ID])
    send(protocol.WHEEL_RIGHT_ID, frames[3][protocol.WHEEL_RIGHT_ID])  # the set had a bad Imu: no step
    assert model.steps_done == 1 and model.rejects[5] == 1


def test_on_the_odrive_profile_a_host_that_listens_to_some_ids_gets_exactly_those_frames() -> None:
    from twmr.wire import imuframe, odrive

    fx = fixed_point_design(load_design(Path(__file__).resolve().parents[1] / "design" / "odrive.toml"))
    bus = fx.design.bus
    torque_ids = {odrive.frame_id(n, odrive.SET_INPUT_TORQUE) for n in (bus.left_node_id, bus.right_node_id)}
    want = frozenset({*torque_ids, odrive.frame_id(bus.left_node_id, odrive.SET_AXIS_STATE)})
    full, part = FirmwareModel(fx), FirmwareModel(fx)
    part.listening = want
    frames = [(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 0))]
    for node in (bus.left_node_id, bus.right_node_id):
        frames.append((odrive.frame_id(node, odrive.HEARTBEAT), odrive.encode_heartbeat(0, 8)))
        est = odrive.encode_encoder_estimates(odrive.f32_bits(0.1), odrive.f32_bits(0.0))
        frames.append((odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES), est))
    frames.append((protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE))))
    frames += [(imuframe.IMU_SAMPLE_ID, imuframe.encode(k, 40, -20, 8192)) for k in range(3)]
    seen = set()
    for fid, data in frames:
        everything = full.on_frame(fid, data)
        got = part.on_frame(fid, data)
        assert got == [f for f in everything if f[0] in want], hex(fid)
        seen |= {f[0] for f in got}
    assert torque_ids <= seen
