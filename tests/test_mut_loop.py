"""What the mutation run of twmr.hil.loop found no host test for: the run's JSON summary, its latency
statistics, and the firmware's command line in each mode (the guest suite exercised them, the host suite
did not)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from twmr.hil.loop import CLOCK_TIMEOUT_MS, HilResult, Mismatch, firmware_process
from twmr.sim.continuous import SimResult

FW = Path("/bin/true")  # an executable: FirmwareProcess checks it exists; nothing is started here


def _result(**kw: object) -> HilResult:
    steps = int(kw.pop("steps", 400))  # type: ignore[call-overload]
    t = np.arange(steps) * 0.005
    sim = SimResult("s", "p", "oismc-firmware", t, np.zeros((steps, 6)), np.zeros((steps, 2)), np.zeros((steps, 2)),
                    np.zeros((steps, 6)))  # fmt: skip
    base: dict[str, object] = dict(
        scenario="case3-matched", plant="table-5.1", mode="lockstep", channel="vcan0", interface="socketcan",
        ts_s=0.005, steps=steps, mismatches=1, mismatch_examples=[Mismatch(7, "aa", "bb")], sim=sim,
        latency_s=np.array([0.001, 0.002, 0.003, 0.010]), deadline_misses=2, wall_s=0.8, firmware="fw",
        design_sha256="d" * 64, final_status={"mode": 0}, rejects={"bad_crc": 3}, frames_sent=1600,
        frames_received=420, log_path="run.log", timing_s={"sensors": 0.04, "oracle": 0.2},
    )  # fmt: skip
    base.update(kw)
    return HilResult(**base)  # type: ignore[arg-type]


def test_the_latency_summary_is_median_p99_max_and_jitter_in_ms() -> None:
    lat = _result().latency_summary()
    assert lat["median_ms"] == pytest.approx(2.5)
    assert lat["p99_ms"] == pytest.approx(float(np.percentile([1.0, 2.0, 3.0, 10.0], 99)))
    assert lat["max_ms"] == pytest.approx(10.0)
    assert lat["jitter_ms"] == pytest.approx(float(np.std([1.0, 2.0, 3.0, 10.0])))
    assert _result(latency_s=np.array([])).latency_summary() == dict.fromkeys(
        ("median_ms", "p99_ms", "max_ms", "jitter_ms")
    )


def test_the_summary_names_every_field_and_derives_rates_per_step() -> None:
    d = _result().to_dict()
    assert d == {
        "scenario": "case3-matched", "plant": "table-5.1", "mode": "lockstep", "interface": "socketcan",
        "channel": "vcan0", "ts_s": 0.005, "steps": 400, "mismatches": 1,
        "mismatch_examples": [{"step": 7, "expected": "aa", "received": "bb"}], "deadline_misses": 2,
        "latency": _result().latency_summary(), "wall_s": 0.8, "steps_per_s": 500.0,
        "realtime_factor": pytest.approx(2.5), "frames_sent": 1600, "frames_received": 420, "firmware": "fw",
        "design_sha256": "d" * 64, "final_status": {"mode": 0}, "rejects": {"bad_crc": 3}, "log": "run.log",
        "fell_t_s": None, "per_step_us": {"sensors": pytest.approx(100.0), "oracle": pytest.approx(500.0)},
    }  # fmt: skip
    assert "faults" not in d
    assert _result(faults={"false_accepts": 0}).to_dict()["faults"] == {"false_accepts": 0}


def test_a_run_of_no_wall_time_or_no_step_has_no_rates() -> None:
    d = _result(wall_s=0.0).to_dict()
    assert d["steps_per_s"] is None and d["realtime_factor"] is None
    assert _result(steps=0, wall_s=0.5).to_dict()["per_step_us"] == {}


def test_lockstep_runs_the_firmware_on_the_simulators_clock_and_realtime_on_its_own_timer() -> None:
    lock = firmware_process(FW, "vcan1", "lockstep", 0.005)
    assert lock.argv == [str(FW), "--channel", "vcan1", "--tick-us", "0", "--clock", "can", "--clock-timeout-ms",
                         str(CLOCK_TIMEOUT_MS)]  # fmt: skip
    real = firmware_process(FW, "vcan0", "realtime", 0.002)
    assert real.argv == [str(FW), "--channel", "vcan0", "--tick-us", "2000"]
    assert firmware_process(FW, "vcan0", "realtime", 0.0049996).argv[4] == "5000"  # rounded, not truncated
    assert CLOCK_TIMEOUT_MS >= 1000 and math.isfinite(CLOCK_TIMEOUT_MS)


# ------------------------------------------------ a run's result, field by field --


def test_a_runs_result_holds_what_the_run_did(tmp_path: Path) -> None:
    from fakefw import ModelFirmware
    from twmr.control.designfile import load_design
    from twmr.fixedpoint.formats import fixed_point_design
    from twmr.hil.loop import TIMING_PARTS, run_hil, scenario_design
    from twmr.sim.scenarios import scenario
    from twmr.wire import protocol as proto

    name, duration = "case1-tilt-position", 0.25
    fx = fixed_point_design(scenario_design(load_design(), scenario(name)))
    fw = ModelFirmware(fx, "mut-loop-result")
    log = tmp_path / "r.log"
    res = run_hil(name, interface="virtual", channel="mut-loop-result", firmware=fw, duration_s=duration,
                  log_path=log)  # fmt: skip
    steps = 51
    assert (res.scenario, res.plant, res.mode, res.interface, res.channel) == (
        name, "table-5.1", "lockstep", "virtual", "mut-loop-result")  # fmt: skip
    assert res.ts_s == 0.005 and res.steps == steps and res.mismatches == 0 and res.mismatch_examples == []
    assert res.firmware == fw.name and res.design_sha256 == fx.design.sha256() and res.log_path == str(log)
    np.testing.assert_allclose(res.sim.t, np.arange(steps) * 0.005)
    assert res.sim.x.shape == (steps, 6) and res.sim.u.shape == (steps, 2) and res.sim.controller == "oismc-firmware"
    # s on the wire is scaled by 2^-s_frac back to the controller's units: it is small, not the raw integers
    assert 0 < np.abs(res.sim.s).max() < 100 and np.abs(res.sim.s).max() * 2.0**fx.s_frac > 100
    assert res.latency_s.shape == (steps,) and (res.latency_s > 0).all() and res.deadline_misses == 0
    assert res.final_status["mode"] == proto.Mode.IDLE and set(res.final_status) == set(proto.StatusFrame._fields)
    assert res.rejects == dict.fromkeys(res.rejects, 0) and len(res.rejects) == 6  # the model's exit counters
    # every step sends the clock and the three sensor frames; ENABLE and DISABLE one HostCommand each
    assert res.frames_sent == 4 * steps + 2 + 1 and res.frames_received >= steps + 2
    assert tuple(res.timing_s) == TIMING_PARTS and all(v > 0 for v in res.timing_s.values())
    assert res.fell_t_s is None and res.faults is None
