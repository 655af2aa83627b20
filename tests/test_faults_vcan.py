"""Injected CAN faults against the real firmware on vcan0: what must latch FAULT does, what must be rejected is.

CI runs this suite inside the guest kernel (hil/vm/run-in-guest.sh) with
TWMR_REQUIRE_MARKERS=vcan, so a skip fails the run. Each test is one lockstep
run of the HIL loop (twmr.hil.loop with the fault layer) on the sanitizer build of the firmware; the firmware
model predicts every frame the firmware sends (a single differing byte is a
mismatch), so "no mismatches" also means every rejection landed in the class
the protocol names and every FAULT came in the period the watchdog rule says.
"""

from __future__ import annotations

import select
import signal
import subprocess
import time
from pathlib import Path

import can
import numpy as np
import pytest

from conftest import VCAN_CHANNEL
from twmr.hil import campaign as faults
from twmr.hil.loop import DEFAULT_FIRMWARE, run_hil
from twmr.mirror.fwmodel import WATCHDOG_PERIODS
from twmr.wire import protocol as protocol

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("vcan_firmware")]
CHANNEL = VCAN_CHANNEL
ASAN = DEFAULT_FIRMWARE.with_name("twmr-fw-linux-asan")
TS = 0.005
SCEN = "case3-matched"


def _run(spec: str, duration_s: float = 1.0, **kw: object):  # type: ignore[no-untyped-def]
    res = run_hil(SCEN, channel=CHANNEL, firmware=ASAN, duration_s=duration_s, faults=spec, seed=5, **kw)  # type: ignore[arg-type]
    f = res.faults
    assert f is not None
    assert res.mismatches == 0, res.mismatch_examples
    assert f["firmware_crashes"] == 0 and f["sanitizer_reports"] == 0
    assert f["torque_excursions"] == 0
    return res, f


def _statuses(log: Path) -> list[tuple[float, protocol.StatusFrame]]:
    codec = protocol.protocol()
    out = []
    for msg in can.LogReader(str(log)):
        if msg.arbitration_id == protocol.FW_STATUS_ID and msg.is_rx:
            out.append((msg.timestamp, codec.decode_status(bytes(msg.data))))
    return out


def test_a_lost_burst_latches_watchdog_fault_in_exactly_n_periods_with_zero_torque(tmp_path: Path):
    log = tmp_path / "frames.log"
    res, f = _run("burst=50ms@0.5s", log_path=log)
    assert f["fault_code"] == "WATCHDOG"
    # The set of t = 0.5 s is the first lost; the Nth SimClock tick after the last complete set latches.
    assert f["time_to_fault_s"] == pytest.approx(WATCHDOG_PERIODS * TS)
    k_fault = round(f["fault_t_s"] / TS)
    assert np.all(res.u[k_fault:] == 0.0), "torque after FAULT must be zero"
    assert np.any(res.u[k_fault - 3 : k_fault] != 0.0), "the last torque is held over the missed periods"
    assert f["fw_rejects"]["skipped_counter"] == 3 and f["fw_rejects"] == f["expected_rejects"]
    zero = [m for m in can.LogReader(str(log)) if m.arbitration_id == protocol.TORQUE_COMMAND_ID and m.is_rx
            and protocol.protocol().decode_torque(bytes(m.data)).sensor_counter == protocol.UNSOLICITED]  # fmt: skip
    assert len(zero) == 1 and zero[0].timestamp == pytest.approx(f["fault_t_s"])


def test_an_isolated_loss_is_ridden_through_holding_the_torque():
    res, f = _run("burst=10ms@0.5s")  # 2 sets lost; the next set's counters jump by 3, inside the window
    assert f["fault_code"] is None and f["balance_held"]
    k = round(0.5 / TS)
    held = res.u[k - 1]
    assert np.all(res.u[k : k + 2] == held), "hold the last torque while no set arrives"
    assert not np.all(res.u[k + 2] == held), "the first set after the loss is taken: it costs no further set"
    assert f["fw_rejects"]["skipped_counter"] == 0


def test_n_minus_one_lost_sets_are_ridden_through_and_n_latch():
    """MaxDeltaCounter = N: the counter never costs a set the watchdog would have tolerated."""
    _res, f = _run(f"burst={(WATCHDOG_PERIODS - 1) * TS * 1e3:g}ms@0.5s")
    assert f["fault_code"] is None and f["balance_held"] and f["fw_rejects"]["skipped_counter"] == 0
    _res, f = _run(f"burst={WATCHDOG_PERIODS * TS * 1e3:g}ms@0.5s")
    assert f["fault_code"] == "WATCHDOG" and f["time_to_fault_s"] == pytest.approx(WATCHDOG_PERIODS * TS)


def test_only_an_explicit_clear_leaves_fault(tmp_path: Path):
    log = tmp_path / "frames.log"
    res, f = _run("burst=50ms@0.4s", duration_s=1.2, on_fault="clear", log_path=log)
    assert f["fault_code"] == "WATCHDOG" and f["cleared_t_s"] is not None
    st = _statuses(log)
    fault_t, clear_t = f["fault_t_s"], f["cleared_t_s"]
    during = [s for t, s in st if fault_t <= t < clear_t]
    assert during and all(s.mode == protocol.Mode.FAULT for s in during)  # the burst ended long before
    end_t = res.steps * TS  # where the loop's closing DISABLE goes out
    after = [s.mode for t, s in st if clear_t <= t < end_t - 1e-9]
    assert after[0] == protocol.Mode.IDLE and protocol.Mode.RUN in after  # cleared, then enabled again
    assert after[-1] == protocol.Mode.RUN and res.steps == round(1.2 / TS) + 1
    assert [s.mode for t, s in st if t >= end_t - 1e-9] == [protocol.Mode.IDLE]  # the run's DISABLE


def test_corrupted_repeated_and_masquerading_frames_are_never_accepted():
    _res, f = _run("corrupt=0.02:1bits,corrupt=0.02:2bits,dup=0.02,masq=0.03,flood=1000/s@0.2s-0.4s",
                  duration_s=1.5, on_fault="clear")  # fmt: skip
    inj = f["injector"]
    assert inj["corrupted"] > 5 and inj["duplicated"] > 5 and inj["masqueraded"] > 5 and inj["flooded"] == 200
    assert f["false_accepts"] == 0
    assert f["must_reject"] == f["detected"] == inj["invalid_on_wire"]
    assert f["fw_rejects"] == f["expected_rejects"]
    assert f["fw_rejects"]["bad_crc"] >= 200 and f["fw_rejects"]["repeated_counter"] >= inj["duplicated"]


def test_forged_torque_frames_are_rejected_by_the_host():
    _res, f = _run("masq[torque]=0.2")
    assert f["injector"]["masqueraded"] > 20
    assert f["false_accepts"] == 0 and f["detected"] == f["must_reject"] > 20
    host = f["host_rejects"]
    assert host["bad_crc"] + host["repeated_counter"] + host["skipped_counter"] >= f["must_reject"]
    assert f["fw_rejects"]["wrong_id"] == f["injector"]["masqueraded"]  # the firmware saw its own ID: not consumed
    assert f["balance_held"]


def test_a_firmware_restart_mid_run_is_detected_and_recovered():
    _res, f = _run("restart@0.5s+20ms")
    assert f["restarts"] == [0.5]
    assert len(f["restarts_detected"]) == 1 and 0.52 <= f["restarts_detected"][0] <= 0.52 + 2 * TS
    assert f["balance_held"], "re-enabled after the restart, the robot keeps its balance"
    assert f["host_rejects"]["skipped_counter"] >= 1  # the new firmware's counters start again at 0


def test_losing_the_clock_too_faults_when_it_returns():
    _res, f = _run("burst[all]=50ms@0.5s")
    assert f["fault_code"] == "WATCHDOG"
    # No clock, no time: the first SimClock after the outage skips the alive counter (rejected, the
    # sequence resynchronises); the next one's catch-up ticks count every missed period and latch FAULT.
    assert f["fault_t_s"] == pytest.approx(0.55 + TS)


def test_upstream_corruption_with_a_valid_crc_is_caught_only_by_plausibility():
    _res, f = _run("corrupt[imu]=0.3:1bits:crc", duration_s=1.0, on_fault="continue")
    inj = f["injector"]
    assert inj["corrupted"] > 20 and inj["corrupted_valid"] > 0  # E2E cannot see these, by design
    assert f["false_accepts"] == 0  # counted as undetectable, not as false accepts


def test_the_clock_backstop_latches_clock_lost_when_the_simulator_stops():
    codec = protocol.protocol()
    bus = can.Bus(interface="socketcan", channel=CHANNEL, can_filters=[
        {"can_id": protocol.FW_STATUS_ID, "can_mask": 0x7FF, "extended": False}])  # fmt: skip
    proc = subprocess.Popen([str(ASAN), "--channel", CHANNEL, "--clock", "can", "--clock-timeout-ms", "300"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready and proc.stdout.readline().strip() == "ready"
        bus.send(can.Message(arbitration_id=protocol.HOST_COMMAND_ID, is_extended_id=False,
                             data=codec.encode_command(0, protocol.ModeRequest.ENABLE, 0, 0)))  # fmt: skip
        for k in range(3):
            bus.send(can.Message(arbitration_id=protocol.SIM_CLOCK_ID, data=codec.encode_clock(k, k),
                                 is_extended_id=False))  # fmt: skip
        t0 = time.monotonic()
        fault = None
        while time.monotonic() - t0 < 10 and fault is None:
            msg = bus.recv(timeout=1.0)
            if msg is not None:
                st = codec.decode_status(bytes(msg.data))
                if st.mode == protocol.Mode.FAULT:
                    fault = (st.fault, time.monotonic() - t0)
        assert fault is not None and fault[0] == protocol.Fault.CLOCK_LOST
        assert fault[1] >= 0.25
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=20)
        bus.shutdown()
    assert proc.returncode == 0 and "clock_lost 1" in err and "runtime error" not in err


def test_the_quick_campaign_meets_the_requirements(tmp_path: Path):
    """The reduced matrix CI runs: 0 false accepts, 0 crashes, 0 torque excursions, every frame as predicted."""
    cells = faults.run_matrix(faults.QUICK_MATRIX, faults.QUICK_SCENARIOS, duration_s=1.5, channel=CHANNEL)
    problems = faults.verdict(cells)
    (tmp_path / "quick.md").write_text(faults.markdown_table(cells))
    assert problems == [], "\n".join(problems)
    rows = {c.spec: c.row() for c in cells}
    assert rows["burst=50ms@0.5s"]["fault"] == "WATCHDOG" and rows["burst=10ms@0.5s"]["fault"] is None
    assert rows["drop=0"]["balance_held"] and rows["restart@0.5s+20ms"]["restart_detected"]
    # A babbler that wins every arbitration for 30 ms (6 periods) holds the sets back: WATCHDOG.
    assert rows["flood=8000/s@0.5s-0.53s:0x000"]["fault"] == "WATCHDOG"
    # The actuator side (torque frames lost or corrupted on their way to the host): the torque is held for up
    # to 2 N periods, never a FAULT, corrupted frames rejected by the host; a longer loss zeroes it.
    for spec in ("drop[torque]=0.02", "corrupt[torque]=0.05:2bits"):
        assert rows[spec]["balance_held"] and rows[spec]["fault"] is None, spec
        assert rows[spec]["torque_lost"] > 0, spec
    assert rows["corrupt[torque]=0.05:2bits"]["torque_rejected_by_host"] > 0
    assert rows["burst[torque]=50ms@0.5s"]["actuator_timeouts"] == 1  # 10 periods > 2 N: the driver zeroes
