"""The HIL loop's bookkeeping: firmware exits and crashes, missing and differing frames, DISABLE at the end,
the run's result and fault report, the stale-copy rule, the sidecar and the firmware's make command line.

Most tests drive a ``HilLoop`` on a scripted bus and a scripted firmware endpoint (no CAN at all); the end of
a run is checked on python-can's virtual bus with the model firmware of tests/fakefw.py.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import stat
import time
from pathlib import Path

import numpy as np
import pytest

from fakefw import ModelFirmware, ScriptedBus, ScriptedFirmware
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.firmware import ExitSummary
from twmr.hil.host import FaultReport
from twmr.hil.loop import (
    DEFAULT_FIRMWARE,
    REPO_ROOT,
    HilLoop,
    Policy,
    _behind,
    _crc_ok,
    firmware_for,
    scenario_design,
    sidecar_path,
    write_sidecar,
)
from twmr.mirror.fwmodel import REJECT_CLASSES
from twmr.sim.plant import plant
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto
from twmr.wire.transport import Frame, FrameLog, Transport, open_transport

SCEN = "case1-tilt-position"
TS = 0.005
_channels = itertools.count()
CODEC = proto.protocol()


def _fx():  # type: ignore[no-untyped-def]
    return fixed_point_design(scenario_design(load_design(), scenario(SCEN)))


FX = _fx()


def _loop(bus: Transport | None = None, fw: object = None, *, record: bool = False, report: bool = True,
          timeout_s: float = 0.3, duration_s: float = 0.1) -> HilLoop:  # fmt: skip
    return HilLoop(bus=bus or ScriptedBus(), firmware=fw, fx=FX, pl=plant("table-5.1"), scen=scenario(SCEN),  # type: ignore[arg-type]
                   duration_s=duration_s, timeout_s=timeout_s, policy=Policy(record_errors=record),
                   report=FaultReport("spec", 0) if report else None)  # fmt: skip


# ------------------------------------------------------------- exits and crashes --


def test_an_exit_the_policy_asked_for_is_no_crash_and_a_dead_firmware_is_not_killed_again() -> None:
    fw = ScriptedFirmware()
    hl = _loop(fw=fw)
    hl.kill_firmware()
    assert hl.fw_down and fw.ends == ["kill"] and [e.status for e in hl.exits] == [-9]
    assert hl.report is not None and hl.report.firmware_crashes == 0
    hl.kill_firmware()  # already down: nothing more to kill, nothing more recorded
    assert fw.ends == ["kill"] and len(hl.exits) == 1
    _loop(fw=None).kill_firmware()  # no firmware of ours (a board on the bus): nothing to do


def test_a_firmware_that_exits_on_its_own_is_a_crash_reported_once_at_the_next_step() -> None:
    fw = ScriptedFirmware()
    hl = _loop(fw=fw, record=True)
    assert hl._died(4) is False  # alive
    fw.up = False
    assert hl._died(5) is True
    rep = hl.report
    assert rep is not None and rep.firmware_crashes == 1 and rep.sanitizer_reports == 0
    assert hl.fw_down and [e.status for e in hl.exits] == [-9] and fw.ends == ["kill"]
    assert hl.n_mismatch == 1 and hl.diverged_at == 5
    m = hl.mismatches[0]
    assert (m.step, m.expected, m.received) == (5, "", "firmware exited with status 3: (scripted) at step 5")
    # reported once: the next steps see a firmware that is down, not a new death
    assert hl._died(6) is False and hl._died(7) is False
    assert rep.firmware_crashes == 1 and hl.n_mismatch == 1 and len(hl.exits) == 1


def test_every_crash_and_every_sanitizer_report_is_counted() -> None:
    # Two deaths (the firmware restarted in between), each with a sanitizer's report, and the policy's own kill.
    fw = ScriptedFirmware(stderr="==1==ERROR: AddressSanitizer: heap-buffer-overflow")
    hl = _loop(fw=fw, record=True)
    for step in (3, 9):
        fw.up = False
        assert hl._died(step)
        hl.start_firmware()
    hl.kill_firmware()
    rep = hl.report
    assert rep is not None and rep.firmware_crashes == 2 and rep.sanitizer_reports == 3
    assert all(isinstance(e, ExitSummary) for e in hl.exits) and len(hl.exits) == 3
    assert hl.diverged_at == 3 and hl.n_mismatch == 2


def test_a_plain_run_raises_a_death_as_the_firmwares_own_words_and_a_silence_as_a_timeout() -> None:
    fw = ScriptedFirmware()
    hl = _loop(fw=fw, report=False)
    fw.up = False
    with pytest.raises(HilError) as exc:
        hl._died(12)
    assert str(exc.value) == "firmware exited with status 3: (scripted) at step 12"
    hl = _loop(fw=ScriptedFirmware(), report=False)
    with pytest.raises(HilError) as exc:
        hl._missing(40, proto.TORQUE_COMMAND_ID, b"\x01\x02")
    assert str(exc.value) == "timeout: no TorqueCommand for step 40 (t = 0.200 s) within 0.3 s"


def test_a_recorded_missing_frame_names_the_step_the_expected_bytes_and_why() -> None:
    hl = _loop(fw=ScriptedFirmware(), record=True)
    hl._missing(40, proto.TORQUE_COMMAND_ID, b"\x01\x02")
    m = hl.mismatches[0]
    assert (m.step, m.expected, m.received) == (40, "0102", "no TorqueCommand for step 40 (t = 0.200 s) within 0.3 s")
    assert hl.report is not None and hl.report.firmware_crashes == 0 and hl.exits == []


def test_mismatches_are_all_counted_the_first_ten_kept_and_the_first_step_is_the_divergence() -> None:
    hl = _loop(fw=ScriptedFirmware(), record=True)
    for step in range(3, 15):
        hl._mismatch(step, b"\xaa", b"\xbb", "differs")
    assert hl.n_mismatch == 12 and len(hl.mismatches) == 10 and hl.diverged_at == 3
    assert [m.step for m in hl.mismatches] == list(range(3, 13))


# ----------------------------------------------------------------- the run's end --


def _status(mode: int) -> bytes:
    return CODEC.encode_status(0, mode, 0, 0, 0, 0)


def test_without_the_oracle_the_end_reads_status_frames_until_idle_and_no_longer() -> None:
    # A firmware the loop did not boot: after DISABLE it reads FwStatus frames until one says IDLE (a RUN one
    # still in flight is passed over, a later one is left unread); frames due after DISABLE's period wait.
    end = 20 * TS
    bus = ScriptedBus([(end + TS / 2, proto.FW_STATUS_ID, _status(proto.Mode.RUN)),
                       (end + TS, proto.FW_STATUS_ID, _status(proto.Mode.IDLE)),
                       (end + TS, proto.FW_STATUS_ID, _status(proto.Mode.RUN))])  # fmt: skip
    hl = _loop(bus, None, report=False, timeout_s=0.01)
    hl.steps = 20
    t0 = time.monotonic()
    hl._finish()
    assert time.monotonic() - t0 < 0.15
    assert hl.t_now == pytest.approx(end) and bus.sent[-1][0] == proto.HOST_COMMAND_ID
    assert hl.status is not None and hl.status.mode == proto.Mode.IDLE
    assert len(bus.queue) == 1  # the RUN frame after IDLE was not read


def test_without_the_oracle_a_silent_firmware_costs_at_most_a_fifth_of_a_second() -> None:
    hl = _loop(ScriptedBus([(1.0, proto.FW_STATUS_ID, _status(proto.Mode.IDLE))]), None, report=False,
               timeout_s=0.01)  # fmt: skip
    hl.steps = 20
    t0 = time.monotonic()
    hl._finish()
    took = time.monotonic() - t0
    assert 0.15 < took < 0.6 and hl.status is None


def _model_loop(*, report: bool, record: bool = False, drop_disable: bool = False, drop_step: int | None = None,
                duration_s: float = 0.05) -> tuple[HilLoop, ModelFirmware]:  # fmt: skip
    ch = f"mut-loop-report-{next(_channels)}"

    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        if drop_disable and step >= 0 and fw.model.mode != proto.Mode.RUN:
            return []
        if step == drop_step:
            return []
        return outs

    fw = ModelFirmware(FX, ch, tamper=tamper)
    hl = _loop(open_transport("virtual", ch, FrameLog(ch)), fw, record=record, report=report, timeout_s=0.2,
               duration_s=duration_s)  # fmt: skip
    return hl, fw


def test_a_plain_run_whose_firmware_does_not_answer_disable_says_so() -> None:
    hl, _ = _model_loop(report=False, drop_disable=True)
    with pytest.raises(HilError, match=r"^firmware did not answer DISABLE: no TorqueCommand for step 11 "):
        hl.run()


def test_a_faulted_run_records_a_missing_disable_answer_at_the_step_after_the_last() -> None:
    hl, _ = _model_loop(report=True, record=True, drop_disable=True)
    hl.run()
    assert hl.steps == 11 and hl.n_mismatch >= 1 and hl.mismatches[0].step == 11
    assert hl.mismatches[0].received.startswith("no ")
    assert hl.policy.record_errors is True  # the policy is left as it was


def test_an_earlier_recorded_timeout_is_not_a_disable_failure() -> None:
    # Errors recorded without a fault report: a torque frame missing mid-run is a finding; DISABLE answered.
    hl, _ = _model_loop(report=False, record=True, drop_step=4)
    hl.run()
    assert hl.n_mismatch >= 1 and hl.mismatches[0].received.startswith("no ") and hl.mismatches[0].step == 4


def test_the_firmware_stopped_at_the_end_is_no_crash_and_its_summary_is_the_runs() -> None:
    hl, fw = _model_loop(report=True, record=True)
    hl.run()
    assert hl.n_mismatch == 0 and hl.fw_exit is not None and hl.fw_exit.status == 0
    assert hl.exits == [hl.fw_exit]
    assert hl.report is not None and hl.report.firmware_crashes == 0
    res = hl.result(pl=plant("table-5.1"), interface="virtual", channel=fw.channel, log_path=None)
    assert res.log_path is None and res.wall_s == hl.wall_s > 0
    assert res.faults is not None and res.faults["firmware_crashes"] == 0 and res.rejects == hl.fw_exit.rejects


# ------------------------------------------------------------ result and report --


def _reported(steps: int, **state: object) -> tuple[HilLoop, dict[str, object]]:
    hl = _loop(report=True, duration_s=(steps - 1) * TS if steps else 0.1)
    hl.steps = steps
    for k, v in state.items():
        setattr(hl, k, v)
    res = hl.result(pl=plant("table-5.1"), interface="i", channel="c", log_path=Path("x.log"))
    assert res.faults is not None
    return hl, res.faults


def test_the_result_carries_the_trajectory_with_s_in_controller_units() -> None:
    hl = _loop(report=False, duration_s=9 * TS)
    hl.steps = 10
    hl.ss[:10] = np.arange(20).reshape(10, 2)
    hl.refs[:10, 2] = 0.25
    hl.wall_s = 0.125
    res = hl.result(pl=plant("table-5.1"), interface="i", channel="c", log_path=None)
    np.testing.assert_array_equal(res.sim.s, hl.ss[:10] * 2.0 ** -float(FX.s_frac))
    np.testing.assert_array_equal(res.sim.x_ref, hl.refs[:10])
    np.testing.assert_allclose(res.sim.t, np.arange(10) * TS)
    assert res.final_status == {} and res.log_path is None and res.wall_s == 0.125 and res.faults is None
    # The trajectory says which run it is, for the tables and plots that compare it with the simulations'.
    assert (res.sim.scenario, res.sim.plant, res.sim.controller) == (hl.scen.name, "table-5.1", "oismc-firmware")


def test_the_report_takes_the_runs_counts_and_instants() -> None:
    hl, f = _reported(10, n_mismatch=3, diverged_at=7, fell_t_s=0.04, torque_accepted=7)
    assert f["injector"] == {} and f["frame_mismatches"] == 3 and f["diverged_at_step"] == 7
    assert f["fell_t_s"] == 0.04 and f["balance_held"] is False
    assert hl.report is not None
    hl.report.torque_frames = 10
    hl.torque_accepted = 10
    hl._fill_report(hl.report, {}, 10, 1.0)
    assert hl.report.torque_lost == 0
    hl.torque_accepted = 6
    hl._fill_report(hl.report, {}, 10, 1.0)
    assert hl.report.torque_lost == 4


def test_firmware_counters_short_of_the_models_are_false_accepts_on_top_of_the_hosts() -> None:
    hl = _loop(report=True)
    hl.steps = 5
    rep = hl.report
    assert rep is not None
    expected = dict.fromkeys(REJECT_CLASSES, 0) | {REJECT_CLASSES[0]: 3, REJECT_CLASSES[1]: 2}
    hl.model.reject_counts = lambda: dict(expected)  # type: ignore[method-assign]
    rep.false_accepts = 2
    hl._fill_report(rep, {REJECT_CLASSES[0]: 1}, 5, 1.0)  # a class the firmware did not name counts as 0
    assert rep.false_accepts == 2 + 2 + 2


def test_time_to_fault_is_kept_to_the_nanosecond() -> None:
    hl = _loop(report=True)
    hl.steps = 5
    rep = hl.report
    assert rep is not None
    rep.first_fault_t_s = 0.1
    hl.fault_t_s = 0.5200000001
    hl._fill_report(rep, {}, 5, 1.0)
    assert rep.time_to_fault_s == 0.42


def test_the_largest_tilt_after_the_first_fault_starts_at_the_faults_step() -> None:
    # Ts = 5 ms, first fault at 0.1 s: step 20 on. The scenario's transient before it does not count.
    xs = np.zeros((40, 6))
    xs[5, 0], xs[19, 0], xs[20, 0], xs[21, 0] = -0.9, 0.5, -0.3, 0.1
    hl = _loop(report=True, duration_s=39 * TS)
    hl.steps, hl.xs = 40, xs
    rep = hl.report
    assert rep is not None
    rep.first_fault_t_s = 0.1
    hl._fill_report(rep, {}, 40, 1.0)
    assert rep.max_tilt_rad == 0.9 and rep.max_tilt_after_fault_rad == 0.3
    rep.first_fault_t_s = None  # no fault: from the start
    hl._fill_report(rep, {}, 40, 1.0)
    assert rep.max_tilt_after_fault_rad == 0.9
    rep.first_fault_t_s = 40 * TS  # the first fault after the last step: nothing after it
    hl._fill_report(rep, {}, 40, 1.0)
    assert rep.max_tilt_after_fault_rad is None


def test_a_run_of_no_step_has_zero_extremes() -> None:
    hl = _loop(report=True)
    rep = hl.report
    assert rep is not None
    hl._fill_report(rep, {}, 0, 1.0)
    assert rep.max_tilt_rad == 0.0 and rep.max_abs_s == 0.0 and rep.max_tilt_after_fault_rad is None


def test_the_largest_s_is_in_controller_units() -> None:
    hl = _loop(report=True, duration_s=9 * TS)
    hl.steps = 10
    hl.ss[:10, 1] = np.linspace(-400, 100, 10)
    rep = hl.report
    assert rep is not None
    hl._fill_report(rep, {}, 10, 0.25)
    assert rep.max_abs_s == 100.0


@pytest.mark.parametrize(("tilt", "held"), [(0.7, True), (math.pi / 4, False), (1.0, False)])
def test_balance_is_held_below_a_quarter_turn_of_tilt(tilt: float, held: bool) -> None:
    hl = _loop(report=True, duration_s=9 * TS)
    hl.steps = 10
    hl.xs[3, 0] = tilt
    rep = hl.report
    assert rep is not None
    hl._fill_report(rep, {}, 10, 1.0)
    assert rep.balance_held is held


@pytest.mark.parametrize("what", ["fell_t_s", "fault_t_s", "diverged_at", "short"])
def test_a_fall_a_fault_a_divergence_or_a_short_run_is_no_balance_held(what: str) -> None:
    hl = _loop(report=True, duration_s=9 * TS)
    hl.steps = 10
    if what == "short":
        hl.steps = 9
    else:
        setattr(hl, what, 7 if what == "diverged_at" else 0.02)
    rep = hl.report
    assert rep is not None
    hl._fill_report(rep, {}, hl.steps, 1.0)
    assert rep.balance_held is False
    hl2 = _loop(report=True, duration_s=9 * TS)
    hl2.steps = 10
    assert hl2.report is not None
    hl2._fill_report(hl2.report, {}, 10, 1.0)
    assert hl2.report.balance_held is True


# ------------------------------------------------------------- small rules --


def test_a_copy_is_behind_by_one_to_max_delta_counter_and_a_short_frame_is_never_one() -> None:
    def frame(counter: int, n: int = 8) -> bytes:
        return bytes([0, counter] + [0] * (n - 2))[:n]

    want = frame(9)
    assert _behind(frame(8), want) and _behind(frame(5), want)  # 1 and 4 (MaxDeltaCounter) behind
    assert not _behind(frame(4), want) and not _behind(frame(9), want) and not _behind(frame(10), want)
    assert _behind(frame(8, 2), want)  # two bytes hold the counter
    assert not _behind(frame(8, 1), want) and not _behind(b"", want)
    assert _behind(bytes([0, 0x18]), want) and _behind(bytes([0, 0x38]), want)  # the low nibble is the counter


def test_only_a_frame_that_decodes_passes_the_crc_check() -> None:
    good = CODEC.encode_status(3, proto.Mode.RUN, 0, 10, 0, 0)
    assert _crc_ok(CODEC, Frame(proto.FW_STATUS_ID, good, 0.0))
    assert not _crc_ok(CODEC, Frame(proto.FW_STATUS_ID, good[:-1] + bytes([good[-1] ^ 1]), 0.0))


def test_the_sidecar_is_indented_json_with_a_final_newline(tmp_path: Path) -> None:
    log = tmp_path / "f.log"
    meta = {"scenario": SCEN, "seed": {"a": 1}}
    path = write_sidecar(log, meta)
    assert path == sidecar_path(log)
    assert path.read_text() == '{\n  "scenario": "case1-tilt-position",\n  "seed": {\n    "a": 1\n  }\n}\n'
    assert json.loads(path.read_text()) == meta


# ------------------------------------------------------------- firmware_for --


def _fake_make(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rc: int, stderr: str = "") -> Path:
    args = tmp_path / "make.args"
    script = tmp_path / "bin" / "make"
    script.parent.mkdir()
    err = tmp_path / "make.err"
    err.write_text(stderr)
    script.write_text(f'#!/bin/sh\nfor a in "$@"; do echo "$a"; done > {args}\ncat {err} >&2\nexit {rc}\n')
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("PATH", f"{script.parent}{os.pathsep}{os.environ['PATH']}")
    return args


def test_the_committed_design_is_made_as_the_default_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    args = _fake_make(tmp_path, monkeypatch, 0)
    assert firmware_for(load_design()) == DEFAULT_FIRMWARE
    assert args.read_text().split("\n")[:-1] == ["-s", "-C", str(REPO_ROOT / "firmware"), str(DEFAULT_FIRMWARE)]


def test_another_design_is_made_into_its_own_build_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    args = _fake_make(tmp_path, monkeypatch, 0)
    df = scenario_design(load_design(), scenario("case4-place"))
    out = REPO_ROOT / "build" / f"fw-{df.sha256()[:16]}"
    assert firmware_for(df) == out / "twmr-fw-linux"
    got = args.read_text().split("\n")[:-1]
    assert got[:3] == ["-s", "-C", str(REPO_ROOT / "firmware")] and got[3] == f"BUILD={out}"
    assert got[4].startswith("CFG=") and got[5] == str(out / "twmr-fw-linux")


def test_a_failed_build_is_a_hil_error_ending_with_makes_last_words(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    words = "x" * 100 + "".join(chr(ord("a") + i % 26) for i in range(500))
    _fake_make(tmp_path, monkeypatch, 2, words + "\n")
    df = load_design()
    with pytest.raises(HilError) as exc:
        firmware_for(df)
    assert str(exc.value) == f"building the firmware for design {df.sha256()[:12]} failed: {words[-400:]}"
