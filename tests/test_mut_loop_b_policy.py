"""The HIL loop's fault policies and its firmware monitor, step by step, without CAN.

What the loop does around the control steps of a faulted run: restarts (kill, down time, boot), the
firmware's FAULT and what the policy does then (stop the run, or CLEAR_FAULT and ENABLE again), the
references sent when the scenario's setpoints change, the monitor that tells a firmware restart from its
status frames (step count going back, RUN lost without DISABLE), and a missing answer from a firmware that
died. Each test drives a ``HilLoop`` on a bus that only records what is sent and a scripted firmware
endpoint, calling the loop's per-step parts in the order ``run()`` does.
"""

from __future__ import annotations

import dataclasses
import functools

import pytest

from fakefw import ScriptedBus, ScriptedFirmware
from twmr.control.designfile import load_design, scenario_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.hil.host import FaultReport
from twmr.hil.loop import HEADING_REF_LSB_RAD, POSITION_REF_LSB_M, HilLoop, Policy
from twmr.sim.plant import plant
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto

SCEN = "case1-tilt-position"
TS = 0.005
CODEC = proto.protocol()
FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
RUN, IDLE, FAULT = proto.Mode.RUN, proto.Mode.IDLE, proto.Mode.FAULT


@functools.cache
def _fx_300hz() -> FixedPointDesign:
    """The same design sampled at 300 Hz: its step times have more than nine decimals."""
    return fixed_point_design(dataclasses.replace(scenario_design(load_design(), scenario(SCEN)), ts_s=1 / 300))


def _loop(*, fw: ScriptedFirmware | None = None, report: bool = True, policy: Policy | None = None, scen: str = SCEN,
          fx: FixedPointDesign = FX, duration_s: float = 0.5) -> tuple[HilLoop, ScriptedBus]:  # fmt: skip
    bus = ScriptedBus(wait_cap_s=0.01, name="sent")
    hl = HilLoop(bus=bus, firmware=fw, fx=fx, pl=plant("table-5.1"), scen=scenario(scen),
                 duration_s=duration_s, timeout_s=0.3, policy=policy or Policy(),
                 report=FaultReport("spec", 0) if report else None)  # fmt: skip
    return hl, bus


def _st(step_count: int, mode: int = RUN, fault: int = proto.Fault.NONE) -> proto.StatusFrame:
    return proto.StatusFrame(0, int(mode), int(fault), step_count, 0, 0)


def _rep(hl: HilLoop) -> FaultReport:
    assert hl.report is not None
    return hl.report


# ------------------------------------------------------------ the restart monitor --


def test_a_step_count_that_advances_or_repeats_is_no_restart() -> None:
    hl, _ = _loop()
    for i, n in enumerate((100, 101, 101, 102, 110)):  # a heartbeat between two steps repeats the count
        hl._status(0.5 + i * TS, _st(n))
    assert _rep(hl).restarts_detected == [] and hl.enable_due is False
    assert hl.status == _st(110) and hl.step_count_seen == 110 and hl.mode_seen == RUN


@pytest.mark.parametrize("back", [1, 3, 100, 0x7FFF])
def test_a_step_count_one_to_32767_behind_the_last_is_a_restart_and_enable_is_due(back: int) -> None:
    hl, _ = _loop()
    hl._status(0.5, _st(40000))
    hl._status(0.505, _st(40000 - back))
    assert _rep(hl).restarts_detected == [0.505] and hl.enable_due is True


@pytest.mark.parametrize(("prev", "now"), [(0xFFFF, 0), (0xFFFE, 3), (0x8005, 5), (0x9000, 0x1000)])
def test_the_16_bit_step_count_wrapping_or_half_its_range_behind_is_taken_as_ahead(prev: int, now: int) -> None:
    # Counts compare modulo 2^16: 65535 -> 0 is the next step; 32768 or more behind is the count run on, ahead.
    hl, _ = _loop()
    hl._status(0.5, _st(prev))
    hl._status(0.505, _st(now))
    assert _rep(hl).restarts_detected == [] and hl.enable_due is False


def test_the_firmware_dropping_from_run_to_idle_unasked_is_a_restart() -> None:
    hl, _ = _loop()
    hl._status(0.100, _st(20, RUN))
    hl._status(0.105, _st(21, IDLE))  # the count goes on: only the lost RUN says the firmware restarted
    assert _rep(hl).restarts_detected == [0.105] and hl.enable_due is True


def test_idle_before_enable_and_idle_after_the_hosts_disable_are_no_restart() -> None:
    hl, bus = _loop()
    for i in range(3):  # booted, not enabled yet: IDLE after IDLE
        hl._status(i * TS, _st(i, IDLE))
    hl._status(0.02, _st(4, RUN))
    hl.command(proto.ModeRequest.DISABLE)
    hl._status(0.025, _st(5, IDLE))
    hl._status(0.030, _st(6, IDLE))
    assert bus.requests() == [proto.ModeRequest.DISABLE]
    assert _rep(hl).restarts_detected == [] and hl.enable_due is False


def test_without_a_fault_report_the_monitor_detects_no_restart() -> None:
    # A plain run has no recovery policy: a restart is for the oracle to notice, not for the monitor.
    hl, _ = _loop(report=False)
    hl._status(0.100, _st(20, RUN))
    hl._status(0.105, _st(3, IDLE))
    assert hl.enable_due is False and hl.step_count_seen == 3 and hl.mode_seen == IDLE


def test_restart_and_fault_instants_from_status_frames_are_kept_to_the_nanosecond() -> None:
    # A frame's timestamp (wall clock in realtime) has more digits than the report keeps.
    hl, _ = _loop()
    hl._status(0.0123456789012, _st(9, RUN))
    hl._status(0.0223456789012, _st(2, RUN))
    hl._status(0.0323456789012, _st(3, FAULT, proto.Fault.TILT_LIMIT))
    hl._status(0.0423456789012, _st(4, FAULT, proto.Fault.WATCHDOG))  # the first fault is the one kept
    rep = _rep(hl)
    assert rep.restarts_detected == [0.022345679]
    assert hl.fault_t_s == 0.032345679 and rep.fault_code == "TILT_LIMIT"


def test_after_a_detected_restart_the_next_step_enables_once_and_a_second_restart_is_seen_again() -> None:
    hl, bus = _loop()
    state: dict[str, object] = {}
    hl._status(0.100, _st(20, RUN))
    hl._status(0.103, _st(0, IDLE))  # rebooted
    hl._policy_before(21, 21 * TS, state)
    hl._policy_before(22, 22 * TS, state)
    assert bus.requests() == [proto.ModeRequest.ENABLE]  # once, at the step after the detection
    hl._status(0.113, _st(2, RUN))
    hl._status(0.118, _st(3, IDLE))  # RUN lost again, unasked: a second restart
    assert _rep(hl).restarts_detected == [0.103, 0.118] and hl.enable_due is True


# ------------------------------------------------------------- restarts (policy) --


def test_a_scheduled_restart_kills_at_its_time_and_boots_after_the_down_time_only_once() -> None:
    fw = ScriptedFirmware()
    hl, _ = _loop(fw=fw, policy=Policy(restarts=[(0.05, 0.02)]))
    state: dict[str, object] = {}
    for k in range(10):
        hl._policy_before(k, k * TS, state)
    assert fw.ends == [] and fw.boots == 0 and _rep(hl).restarts == []
    hl._policy_before(10, 10 * TS, state)
    assert fw.ends == ["kill"] and hl.fw_down and _rep(hl).restarts == [0.05]
    assert _rep(hl).firmware_crashes == 0  # the policy's own kill
    for k in range(11, 14):
        hl._policy_before(k, k * TS, state)
    assert fw.boots == 0 and not fw.up
    hl._policy_before(14, 14 * TS, state)  # 0.05 + 0.02 s: back
    assert fw.boots == 1 and fw.up and not hl.fw_down
    fw.up = False  # it crashes later on: no restart was scheduled, the policy does not boot it
    for k in range(15, 30):
        hl._policy_before(k, k * TS, state)
    assert fw.boots == 1 and fw.ends == ["kill"] and _rep(hl).restarts == [0.05]


def test_restart_and_boot_times_have_a_picosecond_of_slack_edge_included() -> None:
    # Step times are k * Ts in floats: a restart due a picosecond after step 10's time is due at step 10, and a
    # firmware due back a picosecond after step 14's time boots at step 14.
    fw = ScriptedFirmware()
    t10, t14 = 10 * TS, 14 * TS
    hl, _ = _loop(fw=fw, policy=Policy(restarts=[(t10 + 1e-12, (t14 + 1e-12) - t10)]))
    state: dict[str, object] = {}
    hl._policy_before(9, 9 * TS, state)
    assert fw.ends == []
    hl._policy_before(10, t10, state)
    assert fw.ends == ["kill"]
    hl._policy_before(13, 13 * TS, state)
    assert fw.boots == 0
    hl._policy_before(14, t14, state)
    assert fw.boots == 1


def test_the_report_keeps_restart_clear_and_oracle_fault_instants_to_the_nanosecond() -> None:
    # At 300 Hz, k * Ts has more decimals than the report keeps.
    fx = _fx_300hz()
    ts = fx.design.ts_s
    fw = ScriptedFirmware()
    hl, _ = _loop(fw=fw, fx=fx, policy=Policy(restarts=[(1 * ts, 10.0)], on_fault="clear", clear_after_s=3 * ts))
    state: dict[str, object] = {}
    hl._policy_before(1, 1 * ts, state)
    hl.listen((proto.TORQUE_COMMAND_ID,))
    hl.model.mode, hl.model.fault = FAULT, proto.Fault.TILT_LIMIT
    assert hl._policy_after(7, state) is False
    for k in (8, 9, 10):
        hl._policy_before(k, k * ts, state)
    rep = _rep(hl)
    assert rep.restarts == [0.003333333] and hl.fault_t_s == 0.023333333 and rep.cleared_t_s == 0.033333333


# ------------------------------------------------------------ the oracle's fault --


def test_with_status_unwatched_the_oracles_fault_is_the_runs_fault_at_that_step() -> None:
    hl, _ = _loop()
    hl.listen((proto.TORQUE_COMMAND_ID,))  # FwStatus is not received: the oracle says when the fault came
    state: dict[str, object] = {}
    assert hl._policy_after(11, state) is False and hl.fault_t_s is None  # the oracle in IDLE or RUN: no fault
    hl.model.mode, hl.model.fault = FAULT, proto.Fault.WATCHDOG
    assert hl._policy_after(12, state) is False
    assert hl.fault_t_s == 0.06 and _rep(hl).fault_code == "WATCHDOG"
    hl.model.fault = proto.Fault.TILT_LIMIT
    hl._policy_after(13, state)  # the first fault is the one kept
    assert hl.fault_t_s == 0.06 and _rep(hl).fault_code == "WATCHDOG"


def test_with_status_watched_the_fault_comes_from_the_status_frames_not_the_oracle() -> None:
    hl, _ = _loop()
    hl.listen((proto.TORQUE_COMMAND_ID, proto.FW_STATUS_ID))
    hl.model.mode, hl.model.fault = FAULT, proto.Fault.WATCHDOG
    hl._policy_after(12, {})
    assert hl.fault_t_s is None and _rep(hl).fault_code is None


def test_without_a_report_the_oracles_fault_still_times_the_run() -> None:
    hl, _ = _loop(report=False)
    hl.listen((proto.TORQUE_COMMAND_ID,))
    hl.model.mode, hl.model.fault = FAULT, proto.Fault.WATCHDOG
    hl._policy_after(20, {})
    assert hl.fault_t_s == 0.1


# ------------------------------------------------------------- what ends a run --


def test_stop_on_mismatch_ends_the_run_after_the_step_of_the_first_difference() -> None:
    hl, _ = _loop(policy=Policy(stop_on_mismatch=True))
    assert hl._policy_after(3, {}) is False
    hl._mismatch(4, b"\x01", b"\x02", "differs from the model")
    assert hl._policy_after(4, {}) is True
    plain, _ = _loop()
    plain._mismatch(4, b"\x01", b"\x02", "differs from the model")
    assert plain._policy_after(4, {}) is False  # by default a difference is counted, the run goes on


def _fault_at(hl: HilLoop, k: int) -> None:
    hl._status(k * TS, _st(k, FAULT, proto.Fault.TILT_LIMIT))


def _ends_at(hl: HilLoop, state: dict[str, object], steps: range) -> list[int]:
    return [k for k in steps if hl._policy_after(k, state)]


def test_the_stop_policy_ends_the_run_after_fault_s_after_the_fault_and_not_before() -> None:
    hl, _ = _loop(policy=Policy(on_fault="stop", after_fault_s=0.05))
    state: dict[str, object] = {}
    assert _ends_at(hl, state, range(10)) == []  # no fault: nothing scheduled
    _fault_at(hl, 10)
    assert _ends_at(hl, state, range(10, 20)) == []
    assert hl._policy_after(20, state) is True  # 10 steps of 5 ms after the fault
    assert hl._policy_after(21, state) is True


def test_the_stop_policy_runs_at_least_one_step_past_the_fault() -> None:
    hl, _ = _loop(policy=Policy(on_fault="stop", after_fault_s=0.0))
    state: dict[str, object] = {}
    _fault_at(hl, 10)
    assert hl._policy_after(10, state) is False and hl._policy_after(11, state) is True


def test_the_continue_policy_neither_stops_nor_clears_on_a_fault() -> None:
    hl, bus = _loop(policy=Policy(on_fault="continue"))
    state: dict[str, object] = {}
    _fault_at(hl, 10)
    for k in range(10, 60):
        hl._policy_before(k, k * TS, state)
        assert hl._policy_after(k, state) is False
    assert bus.requests() == [] and _rep(hl).cleared_t_s is None


def _clear_run(hl: HilLoop, state: dict[str, object], steps: range,
               statuses: dict[int, list[proto.StatusFrame]]) -> None:  # fmt: skip
    """Steps in run()'s order: the policy before the step, the step's status frames, the policy after it."""
    for k in steps:
        hl._policy_before(k, k * TS, state)
        for i, st in enumerate(statuses.get(k, [])):
            hl._status(k * TS + (i + 1) * 0.001, st)
        assert hl._policy_after(k, state) is False  # clearing never ends the run


def test_the_clear_policy_clears_once_clear_after_s_after_the_fault_then_enables_the_step_after() -> None:
    hl, bus = _loop(policy=Policy(on_fault="clear", clear_after_s=0.02))
    state: dict[str, object] = {}
    requests = bus.requests
    _clear_run(hl, state, range(10), {})
    _fault_at(hl, 10)
    hl._policy_after(10, state)
    _clear_run(hl, state, range(11, 14), {k: [_st(k, FAULT, proto.Fault.TILT_LIMIT)] for k in range(11, 14)})
    assert requests() == []
    _clear_run(hl, state, range(14, 15), {})  # 4 steps of 5 ms after the fault
    assert requests() == [proto.ModeRequest.CLEAR_FAULT] and _rep(hl).cleared_t_s == 0.07
    _clear_run(hl, state, range(15, 16), {})
    assert requests() == [proto.ModeRequest.CLEAR_FAULT, proto.ModeRequest.ENABLE]
    # the fault stays the run's fault (its time is kept); it is not cleared a second time
    _clear_run(hl, state, range(16, 60), {k: [_st(k, RUN)] for k in range(16, 60)})
    assert requests() == [proto.ModeRequest.CLEAR_FAULT, proto.ModeRequest.ENABLE]
    assert hl.fault_t_s == 0.05 and _rep(hl).restarts_detected == []


def test_the_clear_policy_with_no_delay_clears_the_step_after_the_fault() -> None:
    hl, bus = _loop(policy=Policy(on_fault="clear", clear_after_s=0.0))
    state: dict[str, object] = {}
    _fault_at(hl, 10)
    hl._policy_after(10, state)
    _clear_run(hl, state, range(11, 12), {})
    assert bus.requests() == [proto.ModeRequest.CLEAR_FAULT]


def test_after_clear_fault_the_firmwares_idle_is_expected_and_no_restart() -> None:
    # A FAULT status still in flight after CLEAR_FAULT, then the firmware's IDLE: the host asked for that.
    hl, _ = _loop(policy=Policy(on_fault="clear", clear_after_s=0.02))
    state: dict[str, object] = {}
    _fault_at(hl, 10)
    hl._policy_after(10, state)
    _clear_run(hl, state, range(11, 14), {})
    _clear_run(hl, state, range(14, 20), {14: [_st(14, FAULT, proto.Fault.TILT_LIMIT), _st(14, IDLE)],
                                          16: [_st(16, RUN)]})  # fmt: skip
    assert _rep(hl).restarts_detected == []


def test_after_clear_fault_an_idle_status_after_the_enable_is_no_restart() -> None:
    # No status between CLEAR_FAULT and ENABLE (a slow heartbeat); one sent before ENABLE took effect says IDLE.
    hl, bus = _loop(policy=Policy(on_fault="clear", clear_after_s=0.02))
    state: dict[str, object] = {}
    _fault_at(hl, 10)
    hl._policy_after(10, state)
    _clear_run(hl, state, range(11, 20), {15: [_st(15, IDLE)], 16: [_st(16, RUN)]})
    assert bus.requests() == [proto.ModeRequest.CLEAR_FAULT, proto.ModeRequest.ENABLE]
    assert _rep(hl).restarts_detected == []


# --------------------------------------------------------------- the references --


def test_a_setpoint_change_is_sent_at_its_step_as_a_host_command_with_no_mode_request() -> None:
    hl, bus = _loop(scen="setpoint-step", duration_s=1.1)
    state: dict[str, object] = {}
    for k in range(195, 200):
        hl._policy_before(k, k * TS, state)
    assert bus.sent == [] and (hl.pos_raw, hl.head_raw) == (0, 0)
    for k in range(200, 205):  # the scenario drives to 1 m and turns to 0.5 rad at t = 1 s
        hl._policy_before(k, k * TS, state)
    assert len(bus.sent) == 1
    cmd = CODEC.decode_command(bus.sent[0][1])
    assert cmd.mode_request == proto.ModeRequest.NONE
    assert (cmd.position_ref_raw, cmd.heading_ref_raw) == (hl.pos_raw, hl.head_raw)
    assert cmd.position_ref_raw == round(1.0 / POSITION_REF_LSB_M)
    assert cmd.heading_ref_raw == round(0.5 / HEADING_REF_LSB_RAD)


# ----------------------------------------------------------- a missing answer --


def test_a_firmware_found_dead_while_waiting_is_a_crash_recorded_once_in_its_own_words() -> None:
    fw = ScriptedFirmware()
    hl, _ = _loop(fw=fw, policy=Policy(record_errors=True))
    fw.up = False
    hl._missing(7, proto.TORQUE_COMMAND_ID, b"\x01\x02")
    rep = _rep(hl)
    assert hl.fw_down is True and fw.ends == ["kill"] and [e.status for e in hl.exits] == [-9]
    assert rep.firmware_crashes == 1
    m = hl.mismatches[0]
    assert (m.step, m.expected, m.received) == (7, "0102", "firmware exited with status 3: (scripted) at step 7")
    # the next missing answer is a plain timeout: the death was reported, the firmware is not killed again
    hl._missing(8, proto.TORQUE_COMMAND_ID, b"\x03")
    assert fw.ends == ["kill"] and rep.firmware_crashes == 1 and len(hl.exits) == 1
    m = hl.mismatches[1]
    assert (m.step, m.expected, m.received) == (8, "03", "no TorqueCommand for step 8 (t = 0.040 s) within 0.3 s")
    assert hl.n_mismatch == 2 and hl.diverged_at == 7


def test_a_plain_run_raises_a_dead_firmware_in_its_own_words_and_a_silence_as_a_timeout() -> None:
    fw = ScriptedFirmware()
    hl, _ = _loop(fw=fw, report=False)
    fw.up = False
    with pytest.raises(HilError) as exc:
        hl._missing(12, proto.TORQUE_COMMAND_ID, b"")
    assert str(exc.value) == "firmware exited with status 3: (scripted) at step 12"
    assert fw.ends == ["kill"]
    hl, _ = _loop(fw=ScriptedFirmware(), report=False)
    with pytest.raises(HilError) as exc:
        hl._missing(40, proto.FW_STATUS_ID, b"")
    assert str(exc.value) == "timeout: no FwStatus for step 40 (t = 0.200 s) within 0.3 s"
