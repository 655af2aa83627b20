"""The simulated ODrive axis: state machine, torque mode and limit, cyclic frames, its CAN watchdog."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Database

from twmr.control.designfile import load_design
from twmr.fixedpoint import f32q as f32q
from twmr.hil.odrivesim import SimulatedAxis
from twmr.sim.sensors import ENC_LSB_RAD, SPEED_LSB_RADPS
from twmr.wire import odrive as odrive
from twmr.wire.odrive import AxisError, AxisState

BUS = load_design("design/odrive.toml").bus


def _odrive_dbc() -> Database:
    db = cantools.database.load_file(
        str(Path(str(resources.files("odrive_can") / "dbc" / "odrive-cansimple-0.6.10.dbc")))
    )
    assert isinstance(db, Database)
    return db


def _enable(ax: SimulatedAxis, t: float) -> None:
    nid = ax.node_id
    ax.on_frame(odrive.frame_id(nid, odrive.SET_CONTROLLER_MODE), odrive.encode_set_controller_mode(1, 1), t)
    ax.on_frame(odrive.frame_id(nid, odrive.SET_AXIS_STATE), odrive.encode_set_axis_state(8), t)


def _torque(ax: SimulatedAxis, nm: float, t: float) -> None:
    ax.on_frame(
        odrive.frame_id(ax.node_id, odrive.SET_INPUT_TORQUE), odrive.encode_set_input_torque(odrive.f32_bits(nm)), t
    )


def _heartbeat(frames: list[tuple[int, bytes]]) -> odrive.Heartbeat:
    (data,) = [d for i, d in frames if i & 0x1F == odrive.HEARTBEAT]
    return odrive.decode_heartbeat(data)


def test_boots_idle_and_sends_encoder_estimates_and_heartbeats_at_their_rates() -> None:
    ax = SimulatedAxis(BUS, "left")
    frames = [f for k in range(1001) for f in ax.poll(k * 1e-3)]  # 1 s in 1 ms steps
    ids = [i for i, _ in frames]
    assert ids.count(0x009) == 201 and ids.count(0x001) == 11  # 200 Hz and 10 Hz, both including t = 0
    assert _heartbeat(frames[:2]) == (0, AxisState.IDLE, 0, 0)
    assert ax.motor_torque_nm == 0.0


def test_closed_loop_torque_passthrough_is_limited_and_geared_per_side() -> None:
    left, right = SimulatedAxis(BUS, "left"), SimulatedAxis(BUS, "right")
    for ax in (left, right):
        _enable(ax, 0.0)
        assert _heartbeat(ax.poll(0.0)).axis_state == AxisState.CLOSED_LOOP_CONTROL
    _torque(left, 1.0, 0.001)
    _torque(right, 1.0, 0.001)
    assert left.wheel_torque_nm == pytest.approx(5.0) and right.wheel_torque_nm == pytest.approx(-5.0)
    _torque(left, 40.0, 0.002)
    assert left.motor_torque_nm == BUS.motor_torque_limit_nm  # 15 N*m at the motor
    _torque(left, -40.0, 0.002)
    assert left.motor_torque_nm == -BUS.motor_torque_limit_nm
    left.on_frame(odrive.frame_id(0, odrive.SET_AXIS_STATE), odrive.encode_set_axis_state(AxisState.IDLE), 0.003)
    assert left.motor_torque_nm == 0.0


def test_torque_needs_torque_control_and_passthrough() -> None:
    ax = SimulatedAxis(BUS, "left")
    ax.on_frame(odrive.frame_id(0, odrive.SET_AXIS_STATE), odrive.encode_set_axis_state(8), 0.0)
    _torque(ax, 2.0, 0.0)
    assert ax.motor_torque_nm == 0.0  # still in voltage control, input inactive
    ax.on_frame(odrive.frame_id(0, odrive.SET_CONTROLLER_MODE), odrive.encode_set_controller_mode(1, 2), 0.0)
    assert ax.motor_torque_nm == 0.0  # VEL_RAMP input, not passthrough
    ax.on_frame(odrive.frame_id(0, odrive.SET_CONTROLLER_MODE), odrive.encode_set_controller_mode(1, 1), 0.0)
    assert ax.motor_torque_nm == 2.0


def test_the_can_watchdog_idles_the_axis_with_an_error_until_cleared() -> None:
    ax = SimulatedAxis(BUS, "right")
    _enable(ax, 0.0)
    _torque(ax, 3.0, 0.01)
    ax.poll(0.01 + BUS.watchdog_timeout_s)  # exactly the timeout: still fed
    assert ax.axis_state == AxisState.CLOSED_LOOP_CONTROL
    hb = _heartbeat(ax.poll(0.1))  # 90 ms after the last frame; the heartbeat is due at 0.1 s
    assert ax.axis_state == AxisState.IDLE and ax.motor_torque_nm == 0.0
    assert hb.axis_error & AxisError.WATCHDOG_TIMER_EXPIRED and hb.axis_state == AxisState.IDLE
    _enable(ax, 0.3)  # refused while the error is active
    assert ax.axis_state == AxisState.IDLE
    ax.on_frame(odrive.frame_id(ax.node_id, odrive.CLEAR_ERRORS), odrive.encode_clear_errors(), 0.31)
    _enable(ax, 0.32)
    assert ax.axis_state == AxisState.CLOSED_LOOP_CONTROL and ax.axis_error == 0
    assert ax.counts["watchdog_trips"] == 1


def test_frames_for_another_node_are_not_taken_and_do_not_feed_the_watchdog() -> None:
    ax = SimulatedAxis(BUS, "left")
    _enable(ax, 0.0)
    assert not ax.on_frame(odrive.frame_id(5, odrive.SET_INPUT_TORQUE), odrive.encode_set_input_torque(0), 0.04)
    ax.poll(0.06)
    assert ax.axis_state == AxisState.IDLE


def test_its_frames_decode_with_odrives_own_dbc() -> None:
    db = _odrive_dbc()
    ax = SimulatedAxis(BUS, "right")
    ax.set_wheel(3.0, -2.0)
    frames = dict(ax.poll(0.0))
    enc = db.get_message_by_frame_id(odrive.frame_id(1, odrive.GET_ENCODER_ESTIMATES)).decode(frames[0x029])
    assert enc["Pos_Estimate"] == pytest.approx(-1 * 5 * 3.0 / (2 * math.pi), rel=1e-7)
    assert enc["Vel_Estimate"] == pytest.approx(-1 * 5 * -2.0 / (2 * math.pi), rel=1e-7)
    hb = db.get_message_by_frame_id(0x021).decode(frames[0x021], decode_choices=True)
    assert str(hb["Axis_State"]) == "IDLE"


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize(("angle", "speed"), [(0.0, 0.0), (1.0, 0.5), (-12.3, 7.7), (250.0, -40.0)])
def test_encoder_estimates_decode_through_f32q_to_the_sensor_models_counts(
    side: str, angle: float, speed: float
) -> None:
    ax = SimulatedAxis(BUS, side)
    ax.set_wheel(angle, speed)
    est = odrive.decode_encoder_estimates(dict(ax.poll(0.0))[odrive.frame_id(ax.node_id, odrive.GET_ENCODER_ESTIMATES)])
    sc = f32q.bus_scales(BUS)
    flip = f32q.negate if ax.direction < 0 else (lambda b: b)
    s_pos, counts = f32q.decode(flip(est.pos_bits), sc.pos, sc.pos_limit)
    s_vel, speed_raw = f32q.decode(flip(est.vel_bits), sc.vel, sc.vel_limit)
    assert s_pos == s_vel == f32q.Status.OK
    assert abs(counts - angle / ENC_LSB_RAD) <= 0.5 + 1e-3
    assert abs(speed_raw - speed / SPEED_LSB_RADPS) <= 0.5 + 1e-3


@pytest.mark.parametrize("raw", [0, 1, -1, 256, -1280, 15360, -15360, 32767, -32767])
def test_the_firmwares_torque_frames_drive_the_simulated_axes_with_the_wheel_torque(raw: int) -> None:
    left, right = SimulatedAxis(BUS, "left"), SimulatedAxis(BUS, "right")
    for ax in (left, right):
        _enable(ax, 0.0)
    frames = odrive.torque_frames(BUS, raw, raw)
    assert [i for i, _ in frames] == [0x00E, 0x02E]
    for i, d in frames:
        left.on_frame(i, d, 0.001)
        right.on_frame(i, d, 0.001)
    lim = BUS.motor_torque_limit_nm * BUS.gear_ratio  # 15 N*m at the motor x gear 5 = 75 N*m at the wheel
    want = max(-lim, min(lim, raw / 256))
    assert left.wheel_torque_nm == pytest.approx(want, rel=1e-7, abs=1e-9)
    assert right.wheel_torque_nm == pytest.approx(want, rel=1e-7, abs=1e-9)
    if raw == 0:
        assert all(d[:4] == bytes(4) for _, d in frames)  # +0.0 on both sides, not -0.0


def test_wheel_samples_reject_and_report_nan_inf_denormals_and_range() -> None:
    good = odrive.wheel_sample(BUS, "right", odrive.EncoderEstimates(odrive.f32_bits(1.0), odrive.f32_bits(-2.0)))
    assert good.ok and good.enc_raw == -819 and good.speed_raw == -round(-2.0 * 2 * math.pi / 5 / SPEED_LSB_RADPS)
    for bits, status in ((0x7FC00000, 1), (0xFF800000, 2), (0x00000001, 3), (odrive.f32_bits(1e9), 4)):
        s = odrive.wheel_sample(BUS, "left", odrive.EncoderEstimates(bits, bits))
        assert not s.ok and s.pos_status == status
    with pytest.raises(odrive.ProtocolError):
        odrive.wheel_sample(BUS, "middle", odrive.EncoderEstimates(0, 0))
