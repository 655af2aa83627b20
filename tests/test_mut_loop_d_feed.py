"""The HIL loop's construction and its accounting of the wire: what a loop starts with, which frames it listens
to per profile and fault report, the references it sends, how it books forged, copied, corrupted and filtered
frames fed to the oracle, what reaches the host (torque, status, the ODrive axes) and the torque report.

Most tests drive a ``HilLoop`` on a scripted bus (no CAN at all) and feed it hand-built wire frames; three
short runs on python-can's virtual bus with the model firmware of tests/fakefw.py check the run's hooks.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest

from fakefw import ModelFirmware, ScriptedBus
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.hil.firmware import ExitSummary
from twmr.hil.host import FaultReport
from twmr.hil.loop import FW_IDS, TIMING_PARTS, HilLoop, Policy, firmware_process, refs_raw, scenario_design
from twmr.sim.disturbances import Setpoints
from twmr.sim.imu import PRE_ROLL_S
from twmr.sim.plant import plant
from twmr.sim.scenarios import Scenario, scenario
from twmr.wire import odrive
from twmr.wire import protocol as proto
from twmr.wire.faults import FaultLayer, FaultSpec, targets_for
from twmr.wire.periods import ODRIVE_HEARTBEAT_PERIOD_S
from twmr.wire.transport import Frame, FrameLog, Transport, open_transport

SCEN = "case1-tilt-position"
TS = 0.005
CODEC = proto.protocol()
REPO = Path(__file__).resolve().parents[1]
_channels = itertools.count()

FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
ODRIVE_DF = load_design(REPO / "design" / "odrive.toml")
FX_ODRIVE = fixed_point_design(scenario_design(ODRIVE_DF, scenario(SCEN)))


class DeadFirmware:
    """A firmware endpoint that has exited."""

    name = "dead firmware"

    def start(self) -> None:
        pass

    def alive(self) -> bool:
        return False

    def kill(self) -> ExitSummary:
        return ExitSummary(-9, {}, "")

    def stop(self) -> ExitSummary:
        return ExitSummary(0, {}, "")

    def describe_exit(self) -> str:
        return "firmware exited with status 1"


class LiveFirmware(DeadFirmware):
    name = "live firmware"

    def alive(self) -> bool:
        return True


def _loop(bus: Transport | None = None, *, fw: object = None, fx: FixedPointDesign = FX, report: bool = True,
          scen: Scenario | None = None, **kw: object) -> HilLoop:  # fmt: skip
    kw.setdefault("duration_s", 0.1)
    return HilLoop(bus=bus or ScriptedBus(wait_cap_s=0.0), firmware=fw, fx=fx, pl=plant("table-5.1"),  # type: ignore[arg-type]
                   scen=scen or scenario(SCEN), report=FaultReport("spec", 0) if report else None,
                   **kw)  # type: ignore[arg-type]  # fmt: skip


def _rep(hl: HilLoop) -> FaultReport:
    assert hl.report is not None
    return hl.report


def _cmd(counter: int, request: int = proto.ModeRequest.NONE) -> bytes:
    return CODEC.encode_command(counter, request, 0, 0)


def _torque(counter: int, left: int = 0, right: int = 0) -> bytes:
    return CODEC.encode_torque(counter, counter, left, right, counter)


def _bad_crc(data: bytes) -> bytes:
    return bytes([data[0] ^ 0x5A]) + data[1:]


# ------------------------------------------------------------- small module rules --


def test_a_realtime_firmware_ticks_at_ts_in_whole_microseconds() -> None:
    exe = Path("/bin/true")
    assert firmware_process(exe, "vcan0", "realtime", 1.0).argv[4] == "1000000"
    assert firmware_process(exe, "vcan0", "realtime", 2.5).argv[4] == "2500000"


def _with_setpoints(*rows: tuple[float, float, float]) -> Scenario:
    return dataclasses.replace(scenario(SCEN), setpoints=Setpoints(rows))


def test_the_references_go_out_in_their_raw_units_rounded_to_nearest() -> None:
    # 2^-10 m and 2^-12 rad per count: 0.3 m is 307.2 counts, -0.2 rad is -819.2 counts.
    scen = _with_setpoints((1.0, 0.3, -0.2), (2.0, 1.0, 0.5))
    assert refs_raw(scen, 0.5) == (0, 0)  # before the first row: regulate to 0
    assert refs_raw(scen, 1.0) == (307, -819)
    assert refs_raw(scen, 2.5) == (1024, 2048)
    assert refs_raw(_with_setpoints((0.0, 0.0005, 0.00025)), 0.0) == (1, 1)  # 0.512 and 1.024 counts


def test_the_first_host_command_carries_the_references_in_force_at_t_0() -> None:
    bus = ScriptedBus(wait_cap_s=0.0)
    hl = _loop(bus, scen=_with_setpoints((0.0, 0.3, -0.2), (0.5, 1.0, 0.5)), report=False)
    hl.command(proto.ModeRequest.ENABLE)
    c = CODEC.decode_command(bus.sent[0][1])
    assert (c.position_ref_raw, c.heading_ref_raw) == (307, -819)


# ------------------------------------------------------------- a loop's defaults --


def test_a_loop_built_without_a_mode_is_a_lockstep_loop_on_the_simulators_clock() -> None:
    hl = _loop(fw=LiveFirmware(), report=False)
    assert hl.mode == "lockstep" and hl.sim_clock and hl.strict


def test_a_loop_built_without_a_timeout_waits_one_second_for_each_frame() -> None:
    hl = HilLoop(bus=ScriptedBus(wait_cap_s=0.0), firmware=None, fx=FX, pl=plant("table-5.1"), scen=scenario(SCEN),
                 duration_s=0.1)  # fmt: skip
    with pytest.raises(HilError) as exc:
        hl._missing(4, proto.TORQUE_COMMAND_ID, b"")
    assert str(exc.value) == "timeout: no TorqueCommand for step 4 (t = 0.020 s) within 1 s"


def test_a_loop_built_without_a_duration_runs_the_scenarios() -> None:
    scen = scenario(SCEN)
    hl = HilLoop(bus=ScriptedBus(wait_cap_s=0.0), firmware=None, fx=FX, pl=plant("table-5.1"), scen=scen)
    assert hl.n == round(scen.duration_s / TS) + 1 and hl.xs.shape == (hl.n, 6)
    assert _loop(duration_s=0.25).n == 51


def test_a_plain_loop_listens_to_torque_only_a_faulted_one_to_status_and_rejects_too() -> None:
    assert _loop(report=False).run_ids == (proto.TORQUE_COMMAND_ID,)  # telemetry is off unless asked
    assert _loop(report=True).run_ids == (proto.TORQUE_COMMAND_ID, proto.FW_STATUS_ID, proto.FW_REJECTS_ID)
    assert _loop(report=False, telemetry=True).run_ids == FW_IDS


def test_across_a_network_the_loop_listens_to_the_status_all_run_long_once() -> None:
    late = ScriptedBus(wait_cap_s=0.0, late_filters=True)
    assert _loop(late, report=False).run_ids == (proto.TORQUE_COMMAND_ID, proto.FW_STATUS_ID)
    watch = (proto.TORQUE_COMMAND_ID, proto.FW_STATUS_ID, proto.FW_REJECTS_ID)
    assert _loop(ScriptedBus(wait_cap_s=0.0, late_filters=True), report=True).run_ids == watch


def test_the_odrive_profile_listens_to_the_drives_commands_instead_of_torque_command() -> None:
    hl = _loop(fx=FX_ODRIVE, report=False)
    assert hl.rig is not None
    cmds = hl.rig.command_ids
    assert len(cmds) == 8 and hl.run_ids == cmds
    assert _loop(fx=FX_ODRIVE, report=True).run_ids == (proto.FW_STATUS_ID, proto.FW_REJECTS_ID, *cmds)
    assert _loop(fx=FX_ODRIVE, report=False, telemetry=True).run_ids == (
        proto.FW_STATUS_ID, proto.FW_TELEMETRY_ID, proto.FW_REJECTS_ID, *cmds)  # fmt: skip


def test_the_simulated_axes_clocks_start_with_the_pre_roll() -> None:
    # The pre-roll's first period is at -PRE_ROLL_S: each axis sends its heartbeat then, and the next one a
    # heartbeat period later (encoder estimates every period).
    hl = _loop(fx=FX_ODRIVE, report=False)
    rig = hl.rig
    assert rig is not None and hl.pre_roll_steps == round(PRE_ROLL_S / TS)
    raw0 = hl.loop.sample()
    hb = {odrive.frame_id(n, odrive.HEARTBEAT) for n in rig.nodes}
    enc = {odrive.frame_id(n, odrive.GET_ENCODER_ESTIMATES) for n in rig.nodes}
    beats, encoders = [], []
    for j in range(-hl.pre_roll_steps, -hl.pre_roll_steps + 25):
        ids = [fid for fid, _ in rig.frames(j * TS, hl.loop.x, raw0, (0.0, 0.0), None)]
        beats.append(sum(fid in hb for fid in ids))
        encoders.append(sum(fid in enc for fid in ids))
    every = round(ODRIVE_HEARTBEAT_PERIOD_S / TS)
    assert beats == [2 if j % every == 0 else 0 for j in range(25)]
    assert encoders == [2] * 25


def test_a_loop_told_the_firmware_keeps_its_own_clock_is_loose_and_its_oracle_refuses_sim_clock() -> None:
    clock = CODEC.encode_clock(0, 0)
    for hl in (_loop(fw=LiveFirmware(), sim_clock=False), _loop(fw=None)):
        assert not hl.sim_clock and not hl.strict
        hl._feed([Frame(proto.SIM_CLOCK_ID, clock, 0.0)], [])
        assert hl.model.reject_counts()["wrong_id"] == 1
    hl = _loop(fw=None, sim_clock=True)
    assert hl.sim_clock and hl.strict
    hl._feed([Frame(proto.SIM_CLOCK_ID, clock, 0.0)], [])
    assert hl.model.reject_counts()["wrong_id"] == 0


def test_the_first_host_command_and_sim_clock_carry_alive_counter_0() -> None:
    bus = ScriptedBus(wait_cap_s=0.0)
    hl = _loop(bus, report=False)
    hl.command(proto.ModeRequest.ENABLE)
    hl.clock(0)
    hl.command(proto.ModeRequest.NONE)
    hl.clock(1)
    cmd, clk = proto.HOST_COMMAND_ID, proto.SIM_CLOCK_ID
    assert [(fid, d[1] & 0xF) for fid, d in bus.sent] == [(cmd, 0), (clk, 0), (cmd, 1), (clk, 1)]


def test_a_loop_that_ran_no_step_reports_nothing_done() -> None:
    hl = _loop(report=True)
    res = hl.result(pl=plant("table-5.1"), interface="i", channel="c", log_path=None)
    assert res.steps == 0 and res.frames_sent == 0 and res.frames_received == 0 and res.wall_s == 0.0
    assert res.timing_s == dict.fromkeys(TIMING_PARTS, 0.0) and res.sim.x_ref.shape == (0, 6)
    assert res.faults is not None and res.faults["torque_lost"] == 0
    hl.steps = 3
    res = hl.result(pl=plant("table-5.1"), interface="i", channel="c", log_path=None)
    assert res.sim.x_ref.shape == (3, 6) and res.sim.x.shape == (3, 6)


def test_the_frames_read_off_the_bus_are_counted_from_zero() -> None:
    bus = ScriptedBus(wait_cap_s=0.0)
    hl = _loop(bus, report=False)
    bus.queue += [Frame(proto.FW_STATUS_ID, CODEC.encode_status(0, 0, 0, 0, 0, 0), 0.0)] * 2
    hl.listen((proto.FW_STATUS_ID,))
    assert hl.received == 2 and hl.status is not None


def test_before_it_listens_the_host_hears_nothing() -> None:
    hl = _loop(report=True)
    hl._feed([Frame(proto.TORQUE_COMMAND_ID, _torque(0), 0.0, "masq")], [])
    # not booked for the host; a forgery of an ID it does not hear is the firmware's to refuse
    assert not hl.forged and _rep(hl).must_reject == 1 and _rep(hl).detected == 1


# ---------------------------------------------------------------- status and restarts --


def _status(counter: int, mode: int, step: int) -> Frame:
    return Frame(proto.FW_STATUS_ID, CODEC.encode_status(counter, mode, 0, step, 0, 0), step * TS)


def test_the_firmwares_first_status_idle_is_no_restart() -> None:
    hl = _loop(report=True)
    hl._host_frame(_status(0, proto.Mode.IDLE, 0))
    assert _rep(hl).restarts_detected == [] and not hl.enable_due
    assert hl.status is not None and hl.mode_seen == proto.Mode.IDLE


def test_a_drop_from_run_to_idle_the_host_did_not_ask_for_is_a_restart_to_recover_from() -> None:
    hl = _loop(report=True)
    hl._host_frame(_status(0, proto.Mode.RUN, 10))
    hl._host_frame(_status(1, proto.Mode.IDLE, 11))
    assert _rep(hl).restarts_detected == [0.055] and hl.enable_due


# ---------------------------------------------------------------- the wire into the oracle --


def test_a_forged_frame_of_an_id_the_host_listens_to_is_booked_for_the_host_each_copy_once() -> None:
    hl = _loop(report=True)
    hl.listen((proto.TORQUE_COMMAND_ID,))
    t1, t2 = _torque(3), _torque(4)
    hl._feed([Frame(proto.TORQUE_COMMAND_ID, t1, 0.0, "masq"), Frame(proto.TORQUE_COMMAND_ID, t1, 0.0, "copy"),
              Frame(proto.TORQUE_COMMAND_ID, t2, 0.0, "masq"),
              Frame(proto.FW_STATUS_ID, _status(0, 0, 0).data, 0.0, "masq"),  # not listened to
              Frame(proto.TORQUE_COMMAND_ID, _torque(5), 0.0)], [])  # the host's own: not forged  # fmt: skip
    assert hl.forged == {(proto.TORQUE_COMMAND_ID, t1): 2, (proto.TORQUE_COMMAND_ID, t2): 1}


def test_forgeries_are_still_booked_for_the_host_when_the_firmware_is_dead() -> None:
    hl = _loop(fw=DeadFirmware(), report=True)
    hl.listen((proto.TORQUE_COMMAND_ID,))
    t1, t2 = _torque(3), _torque(4)
    hl._feed([Frame(proto.TORQUE_COMMAND_ID, t1, 0.0, "masq"), Frame(proto.TORQUE_COMMAND_ID, t2, 0.0, "masq"),
              Frame(proto.HOST_COMMAND_ID, _cmd(0), 0.0, "masq")], [])  # fmt: skip
    assert hl.forged == {(proto.TORQUE_COMMAND_ID, t1): 1, (proto.TORQUE_COMMAND_ID, t2): 1}
    assert _rep(hl).must_reject == 0  # a dead firmware judges nothing


def test_frames_the_port_filter_drops_are_counted_and_the_rest_still_reach_the_oracle() -> None:
    hl = _loop(report=True)
    hl.listen((proto.FW_IDENTITY_ID,))
    expected: list[tuple[float, int, bytes]] = []
    hl._feed([Frame(0x200, bytes(8), 0.0), Frame(proto.HOST_COMMAND_ID, bytes(8), 0.0, extended=True),
              Frame(proto.HOST_COMMAND_ID, _cmd(0, proto.ModeRequest.IDENTIFY), 0.001)], expected)  # fmt: skip
    assert _rep(hl).filtered == 2
    assert [(t, fid) for t, fid, _ in expected] == [(0.001, proto.FW_IDENTITY_ID)]
    plain = _loop(report=False)  # no report: nothing to count, the frame still dropped
    plain._feed([Frame(0x200, bytes(8), 0.0)], [])
    assert plain.model.reject_counts() == dict.fromkeys(plain.model.reject_counts(), 0)


def test_frames_built_to_be_rejected_are_must_rejects_the_oracle_refuses_or_falsely_accepts() -> None:
    hl = _loop(report=True)
    sensors = CODEC.encode_input(0, hl.loop.sample())
    hl._feed([Frame(proto.SENSOR_IDS[0], _bad_crc(sensors[0]), 0.0, corrupted=True, valid=False),  # detected
              Frame(proto.SENSOR_IDS[1], _bad_crc(sensors[1]), 0.0, "masq"),  # detected
              Frame(proto.HOST_COMMAND_ID, _cmd(0), 0.0, "masq"),  # accepted: false accept
              Frame(proto.HOST_COMMAND_ID, _cmd(1), 0.5, "copy"),  # accepted: false accept
              Frame(proto.SENSOR_IDS[2], sensors[2], 0.0, corrupted=True, valid=True),  # a CRC collision: invisible
              Frame(proto.SENSOR_IDS[0], _bad_crc(sensors[0]), 0.0, valid=False),  # not ours to judge: not corrupted
              Frame(proto.HOST_COMMAND_ID, _cmd(2), 0.0)], [])  # the host's own  # fmt: skip
    rep = _rep(hl)
    assert (rep.must_reject, rep.detected, rep.false_accepts) == (4, 2, 2)
    assert rep.undetectable == 0 and rep.detected_plausibility == 0 and rep.filtered == 0
    assert rep.examples == [
        {"t": 0.0, "false_accept": _cmd(0).hex(), "id": proto.HOST_COMMAND_ID, "origin": "masq"},
        {"t": 0.5, "false_accept": _cmd(1).hex(), "id": proto.HOST_COMMAND_ID, "origin": "copy"},
    ]


def test_false_accepts_are_all_counted_and_the_first_ten_kept_as_examples() -> None:
    hl = _loop(report=True)
    hl._feed([Frame(proto.HOST_COMMAND_ID, _cmd(c), c * TS, "masq") for c in range(12)], [])
    rep = _rep(hl)
    assert rep.must_reject == 12 and rep.false_accepts == 12 and rep.detected == 0
    assert [e["t"] for e in rep.examples] == [c * TS for c in range(10)]


# ------------------------------------------------------------- the odrive profile's CANSimple --


def _odrive_layer_loop(*, report: bool = True) -> HilLoop:
    spec = FaultSpec.parse("corrupt[encoder]=0.02", targets_for(ODRIVE_DF.bus))
    layer = FaultLayer(ScriptedBus(wait_cap_s=0.0), spec, clock=lambda: 0.0)
    return _loop(layer, fx=FX_ODRIVE, report=report)


def _encoder(node: int, pos: float) -> Frame:
    data = odrive.encode_encoder_estimates(odrive.f32_bits(pos), odrive.f32_bits(0.0))
    return Frame(odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES), data, 0.0, corrupted=True, valid=True)


def test_corrupted_cansimple_frames_are_caught_only_by_plausibility_the_rest_are_undetectable() -> None:
    # No CRC behind CAN's: a corrupted encoder estimate is caught only if the conversion refuses it (NaN);
    # a corrupted value the firmware takes is undetectable by design. Uncorrupted frames are neither.
    hl = _odrive_layer_loop()
    rig = hl.rig
    assert rig is not None
    left, right = rig.nodes
    nan = math.nan
    hl._feed([_encoder(left, nan), _encoder(right, nan), _encoder(left, 0.25), _encoder(right, 0.5),
              _encoder(left, 0.75), _encoder(left, 1.0)._replace(corrupted=False),
              _encoder(right, nan)._replace(corrupted=False)], [])  # fmt: skip
    rep = _rep(hl)
    assert (rep.detected_plausibility, rep.undetectable) == (2, 3)
    assert rep.must_reject == 0 and rep.detected == 0 and rep.false_accepts == 0
    plain = _odrive_layer_loop(report=False)  # no report: the frames still reach the oracle
    plain._feed([_encoder(left, 0.25)._replace(corrupted=False)], [])


def _axis_command(rig_ids: tuple[int, ...], torque_nm: float, *, corrupted: bool) -> Frame:
    fid = next(i for i in rig_ids if i & odrive.CMD_ID_MASK == odrive.SET_INPUT_TORQUE)
    return Frame(fid, odrive.encode_set_input_torque(odrive.f32_bits(torque_nm)), 0.0, corrupted=corrupted)


def test_a_corrupted_command_to_an_odrive_axis_is_taken_as_sent_and_undetectable() -> None:
    hl = _loop(fx=FX_ODRIVE, report=True)
    rig = hl.rig
    assert rig is not None
    hl._host_frame(_axis_command(rig.command_ids, 0.5, corrupted=True))
    hl._host_frame(_axis_command(rig.command_ids, 0.25, corrupted=True))
    hl._host_frame(_axis_command(rig.command_ids, 0.125, corrupted=False))
    rep = _rep(hl)
    assert rep.undetectable == 2 and rep.must_reject == 0
    assert rig.axes[0].input_torque_nm == 0.125
    plain = _loop(fx=FX_ODRIVE, report=False)
    assert plain.rig is not None
    plain._host_frame(_axis_command(plain.rig.command_ids, 0.5, corrupted=True))  # no report: nothing to count
    assert plain.rig.axes[0].input_torque_nm == 0.5


# ------------------------------------------------------------- what reaches the host --


def test_torque_frames_the_host_accepts_reach_the_actuator_and_are_counted() -> None:
    hl = _loop(report=True)
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(0, 256, -256), 0.001))
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(1, 512, 0), 0.002))
    # a corruption that leaves a valid frame (a CRC collision) is the firmware's own frame to the host
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(2, 768, 0), 0.003, corrupted=True, valid=True))
    assert hl.torque_accepted == 3 and _rep(hl).must_reject == 0
    assert hl.actuator.torque == (3.0, 0.0)


def test_invalid_or_forged_torque_frames_at_the_host_are_must_rejects() -> None:
    hl = _loop(report=True)
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _bad_crc(_torque(0, 256)), 0.0, corrupted=True, valid=False))
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(0, 512), 0.001, "masq"))  # accepted: false accept
    hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(1, 512), 0.002, "masq"))  # accepted: false accept
    rep = _rep(hl)
    assert (rep.must_reject, rep.detected, rep.false_accepts) == (3, 1, 2)
    assert hl.torque_accepted == 0 and hl.actuator.torque == (0.0, 0.0)
    assert rep.examples == [
        {"t": 0.001, "false_accept": _torque(0, 512).hex(), "id": proto.TORQUE_COMMAND_ID, "origin": "masq"},
        {"t": 0.002, "false_accept": _torque(1, 512).hex(), "id": proto.TORQUE_COMMAND_ID, "origin": "masq"},
    ]


def test_at_the_host_the_first_ten_false_accepts_are_kept_as_examples() -> None:
    hl = _loop(report=True)
    for c in range(12):
        hl._host_frame(Frame(proto.TORQUE_COMMAND_ID, _torque(c), c * TS, "masq"))
    rep = _rep(hl)
    assert rep.false_accepts == 12 and [e["t"] for e in rep.examples] == [c * TS for c in range(10)]


def test_the_report_counts_each_firmware_torque_frame_once_and_those_beyond_the_limit() -> None:
    hl = _loop(report=True)
    lim = hl.limit_raw
    assert lim == FX.config.torque_limit_raw
    for c, (left, right) in enumerate([(lim, -lim), (lim + 1, 0), (0, -lim - 1), (0, 0)]):
        hl._from_firmware(Frame(proto.TORQUE_COMMAND_ID, _torque(c, left, right), c * TS), c)
    hl._from_firmware(Frame(proto.TORQUE_COMMAND_ID, _bad_crc(_torque(4, lim + 1)), 0.02), 4)  # no torque read
    rep = _rep(hl)
    assert rep.torque_frames == 5 and rep.torque_excursions == 2
    assert hl.torque_accepted == 4


def test_torque_frames_the_host_did_not_take_are_lost() -> None:
    hl = _loop(report=True)
    for c in range(3):
        hl._from_firmware(Frame(proto.TORQUE_COMMAND_ID, _bad_crc(_torque(c)), c * TS), c)
    res = hl.result(pl=plant("table-5.1"), interface="i", channel="c", log_path=None)
    assert res.faults is not None and res.faults["torque_frames"] == 3 and res.faults["torque_lost"] == 3
    assert res.faults["torque_excursions"] == 0


# ------------------------------------------------------------- short runs: hooks and the bar --


def _model_run(capsys: pytest.CaptureFixture[str], **kw: object) -> tuple[HilLoop, str]:
    ch = f"mut-loop-d-{next(_channels)}"
    fw = ModelFirmware(FX, ch)
    hl = HilLoop(bus=open_transport("virtual", ch, FrameLog(ch)), firmware=fw, fx=FX, pl=plant("table-5.1"),
                 scen=scenario(SCEN), duration_s=0.02, timeout_s=0.5, **kw)  # type: ignore[arg-type]  # fmt: skip
    capsys.readouterr()
    hl.run()
    return hl, capsys.readouterr().err


def test_a_run_calls_its_step_hook_after_every_step_and_shows_a_bar_when_asked(
    capsys: pytest.CaptureFixture[str],
) -> None:
    calls: list[tuple[int, float]] = []
    hl, err = _model_run(capsys, progress=True, on_step=lambda loop, k, t: calls.append((k, t)))
    assert calls == [(k, k * TS) for k in range(5)] and hl.steps == 5 and hl.n_mismatch == 0
    assert "hil case1-tilt-position" in err


def test_a_run_shows_no_bar_unless_asked(capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.monotonic()
    hl, err = _model_run(capsys, policy=Policy())
    assert hl.steps == 5 and hl.n_mismatch == 0 and "hil " not in err
    assert time.monotonic() - t0 < 5.0
    assert np.all(hl.refs[:5] == 0.0)
