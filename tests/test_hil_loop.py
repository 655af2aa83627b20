"""The one HIL loop on the host: python-can's virtual bus and a fake firmware built on FirmwareModel.

No kernel CAN needed: these check the loop's own rules (every firmware frame
predicted and matched, stale and unexpected frames, timeouts naming the
step, a dying firmware, a fall returned with its instant, faults in both
directions, the log and its sidecar) without the guest.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from fakefw import ModelFirmware
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.host import ACTUATOR_TIMEOUT_PERIODS
from twmr.hil.loop import run_hil, scenario_design, sidecar_path
from twmr.hil.replay import replay
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto_mod

SCEN = "case1-tilt-position"
TS = 0.005
_channels = itertools.count()


def _fx(name: str = SCEN):  # type: ignore[no-untyped-def]
    return fixed_point_design(scenario_design(load_design(), scenario(name)))


def _run(duration_s: float = 0.5, *, name: str = SCEN, tamper=None, die_at_step=None, **kw):  # type: ignore[no-untyped-def]
    ch = f"hil-loop-{next(_channels)}"
    fw = ModelFirmware(_fx(name), ch, tamper=tamper, die_at_step=die_at_step)
    return run_hil(name, interface="virtual", channel=ch, firmware=fw, duration_s=duration_s, **kw), fw


def test_a_plain_run_matches_every_frame_and_the_twin_in_the_loop(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    res, _ = _run(0.5, log_path=log, telemetry=True)
    assert res.mismatches == 0, res.mismatch_examples
    assert res.steps == 101 and res.fell_t_s is None
    ref = simulate_sampled(plant("table-5.1"), scenario(SCEN), TwinController(_fx()), TS, duration_s=0.5)
    np.testing.assert_array_equal(res.x, ref.x)
    np.testing.assert_array_equal(res.u, ref.u)
    assert res.final_status["mode"] == proto_mod.Mode.IDLE
    meta = json.loads(sidecar_path(log).read_text())
    assert meta["scenario"] == SCEN and meta["design_sha256"] == res.design_sha256 and meta["faults"] is None
    rep = replay(log)
    assert rep.mismatches == 0 and rep.compared == 101 + 1  # every step's torque, and DISABLE's zero torque


def test_a_frame_that_differs_is_counted_at_its_step() -> None:
    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        if step == 40:
            return [(f, d[:7] + bytes([d[7] ^ 1])) if f == proto_mod.TORQUE_COMMAND_ID else (f, d) for f, d in outs]
        return outs

    res, _ = _run(0.3, tamper=tamper)
    assert res.mismatches == 1 and res.mismatch_examples[0].step == 40


def test_a_missing_torque_frame_is_a_timeout_naming_the_step() -> None:
    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        return [] if step == 25 else outs

    with pytest.raises(HilError, match=r"timeout: no TorqueCommand for step 25 "):
        _run(0.3, tamper=tamper, timeout_s=0.3)


def test_a_stale_extra_frame_is_a_mismatch_not_a_silent_skip() -> None:
    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        return [*outs, *outs] if step == 10 else outs  # the torque frame of step 10 twice

    res, _ = _run(0.2, tamper=tamper)
    # One mismatch, at the step the copy arrived in: it takes no later frame's place (test_holes_lockstep.py).
    assert res.mismatches == 1 and res.mismatch_examples[0].step == 11


def test_a_firmware_that_dies_is_reported_with_its_status_and_step() -> None:
    with pytest.raises(HilError, match=r"firmware exited with status 7\b.*at step 30"):
        _run(0.3, die_at_step=30, timeout_s=0.3)


def test_a_firmware_that_dies_between_two_steps_is_reported_at_the_next_one() -> None:
    ch = f"hil-loop-{next(_channels)}"
    fw = ModelFirmware(_fx(SCEN), ch, die_after_step=30)
    with pytest.raises(HilError, match=r"firmware exited with status 7\b.*at step 31"):
        run_hil(SCEN, interface="virtual", channel=ch, firmware=fw, duration_s=0.3, timeout_s=0.3)


def test_a_fall_in_a_plain_run_returns_the_result_with_the_instant() -> None:
    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        # Answer every set with a valid, zero-torque frame: the robot falls.
        out = []
        for f, d in outs:
            if f == proto_mod.TORQUE_COMMAND_ID:
                tq = codec.decode_torque(d)
                d = codec.encode_torque(tq.counter, tq.sensor_counter, 0, 0, tq.step)
            out.append((f, d))
        return out

    codec = proto_mod.protocol()
    res, _ = _run(5.0, tamper=tamper)
    assert res.fell_t_s is not None and 0 < res.fell_t_s < 5.0
    assert res.steps == round(res.fell_t_s / TS)
    assert res.mismatches > 0


def test_a_faulted_run_counts_its_faults_and_predicts_every_frame(tmp_path: Path) -> None:
    log = tmp_path / "f.log"
    res, _ = _run(1.0, faults="drop=0.02,corrupt=0.02,dup=0.02", seed=3, log_path=log)
    f = res.faults
    assert f is not None and res.mismatches == 0, res.mismatch_examples
    assert f["must_reject"] > 0 and f["false_accepts"] == 0 and f["detected"] == f["must_reject"]
    assert f["fw_rejects"] == f["expected_rejects"]
    meta = json.loads(sidecar_path(log).read_text())
    assert meta["faults"] == "drop=0.02,corrupt=0.02,dup=0.02" and meta["seed"] == 3
    assert replay(log).mismatches == 0


def test_lost_torque_frames_are_held_then_zeroed_by_the_actuator() -> None:
    # Every TorqueCommand from t = 0.3 s is lost on its way to the host: the actuator holds the last one
    # for ACTUATOR_TIMEOUT_PERIODS periods, then zeroes it; the firmware itself sees nothing wrong.
    res, _ = _run(0.5, faults="burst[torque]=1s@0.3s", on_fault="continue")
    f = res.faults
    assert f is not None and res.mismatches == 0
    k = round(0.3 / TS)  # the first lost frame; the last one the host took is k - 1's
    assert np.all(res.u[k - 1 : k - 1 + ACTUATOR_TIMEOUT_PERIODS] == res.u[k - 1]) and np.any(res.u[k - 1] != 0)
    assert np.all(res.u[k - 1 + ACTUATOR_TIMEOUT_PERIODS :] == 0.0)
    assert f["actuator_timeouts"] == 1 and f["torque_lost"] >= res.steps - k
    assert f["injector"]["torque"]["dropped"] >= res.steps - k


def test_corrupted_and_copied_torque_frames_are_rejected_by_the_host() -> None:
    res, _ = _run(1.0, faults="corrupt[torque]=0.05,dup[torque]=0.05", seed=2, on_fault="continue")
    f = res.faults
    assert f is not None and res.mismatches == 0
    assert f["host_rejects"]["bad_crc"] > 0 and f["host_rejects"]["repeated_counter"] > 0
    assert f["false_accepts"] == 0 and f["detected"] == f["must_reject"] > 0
