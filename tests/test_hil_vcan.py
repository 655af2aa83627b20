"""The HIL loop over a real SocketCAN vcan0 with the C firmware: every thesis scenario end to end.

CI runs this suite inside the guest kernel (hil/vm/run-in-guest.sh), with
TWMR_REQUIRE_MARKERS=vcan so that a skip fails the run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import VCAN_CHANNEL
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.loop import DEFAULT_FIRMWARE, run_hil, scenario_design
from twmr.hil.replay import replay
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import THESIS_SCENARIOS, scenario

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("vcan_firmware")]
CHANNEL = VCAN_CHANNEL
TS20_DESIGN = Path(__file__).parent / "designs" / "ts20.toml"


@pytest.mark.parametrize("name", THESIS_SCENARIOS)
def test_firmware_over_vcan_matches_twin_and_balances(name: str, tmp_path: Path) -> None:
    log = tmp_path / "frames.log"
    res = run_hil(name, channel=CHANNEL, log_path=log)
    scen = scenario(name)
    fx = fixed_point_design(scenario_design(load_design(), scen))  # case 4 runs its pole-placement variant
    n = int(np.floor(scen.duration_s / fx.design.ts_s + 1e-9)) + 1
    assert res.steps == n
    assert res.mismatches == 0, res.mismatch_examples
    assert np.all(np.abs(res.x[:, 0]) < np.pi / 2), "the robot fell"
    assert abs(res.x[-1, 0]) < 0.05, f"tilt did not come back near upright: {res.x[-1, 0]:.3f} rad"
    # The same scenario with the twin in the loop instead of the firmware.
    ref = simulate_sampled(plant(fx.design.plant), scen, TwinController(fx), fx.design.ts_s)
    iae_hil = np.abs(res.x - res.sim.x_ref).sum(axis=0)
    iae_twin = np.abs(ref.error).sum(axis=0)
    for i, state in enumerate(("tilt", "tilt_rate", "position", "velocity", "yaw", "yaw_rate")):
        assert iae_hil[i] == pytest.approx(iae_twin[i], rel=0.02, abs=1e-9), state
    # The log holds every frame and replays clean.
    rep = replay(log, design=scenario_design(load_design(), scen))
    assert rep.steps == n and rep.compared == n + 1 and rep.mismatches == 0  # every step's, and DISABLE's zero torque
    assert res.rejects == {} or sum(v for k, v in res.rejects.items() if k != "counter") == 0


@pytest.mark.parametrize("fast", [True, False], ids=["raw-socketcan", "python-can"])
def test_both_transports_give_the_same_run(fast: bool, tmp_path: Path) -> None:
    """Back to back: the raw fast path and python-can's socketcan bus move the same frames."""
    res = run_hil("case1-tilt-position", channel=CHANNEL, duration_s=1.0, fast=fast, log_path=tmp_path / "f.log")
    ref = simulate_sampled(plant("table-5.1"), scenario("case1-tilt-position"),
                           TwinController(fixed_point_design(load_design())), 0.005, duration_s=1.0)  # fmt: skip
    assert res.mismatches == 0
    np.testing.assert_array_equal(res.x, ref.x)
    np.testing.assert_array_equal(res.u, ref.u)
    assert replay(tmp_path / "f.log").mismatches == 0


def test_realtime_mode_reports_latency_and_matches_twin() -> None:
    # At Ts = 20 ms (tests/designs/ts20.toml says why; its firmware is built on the host by make test-guest).
    res = run_hil("case1-rates", channel=CHANNEL, mode="realtime", duration_s=2.0, design_path=TS20_DESIGN)
    assert res.ts_s == 0.02 and res.steps == 101
    assert res.mismatches == 0
    lat = res.latency_summary()
    assert lat["median_ms"] is not None and lat["median_ms"] > 0
    assert res.deadline_misses <= res.steps


def test_missing_firmware_is_a_reported_timeout_not_a_hang() -> None:
    with pytest.raises(HilError, match="no FwIdentity from the firmware"):  # the start-up check comes first
        run_hil("case1-rates", channel=CHANNEL, firmware=None, timeout_s=0.2, duration_s=0.1)


def test_firmware_that_dies_mid_run_is_reported_with_its_step(tmp_path: Path) -> None:
    wrapper = tmp_path / "dying-fw"
    # Runs the real firmware, then kills it after 0.5 s.
    wrapper.write_text(
        "#!/bin/sh\n"
        f'"{DEFAULT_FIRMWARE}" "$@" & pid=$!\n'
        "(sleep 0.5; kill -9 $pid) &\n"
        "wait $pid\n"
        "exit 7\n"
    )
    wrapper.chmod(0o755)
    with pytest.raises(HilError, match=r"(exited with status|timeout: no TorqueCommand for step) "):
        run_hil("case3-matched", channel=CHANNEL, firmware=wrapper, timeout_s=0.5)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_every_log_format_of_a_firmware_run_replays_clean(suffix: str, tmp_path: Path) -> None:
    log = tmp_path / f"run{suffix}"
    res = run_hil("case3-matched", channel=CHANNEL, duration_s=0.5, log_path=log)
    assert res.mismatches == 0
    rep = replay(log)
    assert rep.mismatches == 0 and rep.invalid_frames == 0 and rep.compared == res.steps + 1
    assert rep.sidecar is not None and rep.sidecar["design_sha256"] == res.design_sha256


def test_a_faulted_firmware_log_replays_with_the_live_result(tmp_path: Path) -> None:
    log = tmp_path / "faults.log"
    res = run_hil("case3-matched", channel=CHANNEL, duration_s=1.0, log_path=log, seed=3, on_fault="continue",
                  faults="drop=0.01,corrupt=0.02,dup=0.02,masq=0.01,delay[torque]=1ms,dup[torque]=0.05")  # fmt: skip
    assert res.mismatches == 0, res.mismatch_examples
    f = res.faults
    assert f is not None and f["false_accepts"] == 0 and f["host_rejects"]["repeated_counter"] > 0
    rep = replay(log)
    assert rep.mismatches == 0, rep.examples
    assert rep.compared == f["torque_frames"] > 0  # every torque frame the firmware sent (lost sets have none)


def test_lost_torque_frames_zero_the_actuator_after_its_timeout() -> None:
    from twmr.hil.host import ACTUATOR_TIMEOUT_PERIODS

    res = run_hil("case3-matched", channel=CHANNEL, duration_s=0.6, faults="burst[torque]=1s@0.3s",
                  on_fault="continue")  # fmt: skip
    f = res.faults
    assert f is not None and res.mismatches == 0 and f["actuator_timeouts"] == 1
    k = round(0.3 / 0.005)
    assert np.all(res.u[k - 1 : k - 1 + ACTUATOR_TIMEOUT_PERIODS] == res.u[k - 1])
    assert np.all(res.u[k - 1 + ACTUATOR_TIMEOUT_PERIODS :] == 0.0)


def test_a_run_that_falls_returns_its_result_with_the_instant() -> None:
    # No torque reaches the actuator from t = 0.1 s: it zeroes after its timeout and the robot falls.
    res = run_hil("case1-tilt-position", channel=CHANNEL, duration_s=3.0, faults="burst[torque]=10s@0.1s",
                  on_fault="continue")  # fmt: skip
    assert res.fell_t_s is not None and res.steps == round(res.fell_t_s / 0.005)


def test_the_odrive_bus_over_vcan_predicts_every_frame_and_balances() -> None:
    """Issue 12: the real firmware built for design/odrive.toml drives two simulated ODrive axes from the raw
    IMU model over vcan0, in the one loop; every firmware frame predicted (CANSimple and ours), under UBSan +
    ASan."""
    import subprocess

    from twmr.hil.loop import REPO_ROOT, firmware_for

    df = load_design("design/odrive.toml")
    asan = firmware_for(df).with_name("twmr-fw-linux-asan")  # the UBSan + ASan build of the same sources
    if not asan.exists():
        cfg = next(p for p in (REPO_ROOT / "build" / "verify").glob(f"config-{df.sha256()[:16]}"))
        subprocess.run(["make", "-s", "-C", str(REPO_ROOT / "firmware"), f"BUILD={asan.parent}", f"CFG={cfg}",
                        str(asan)], check=True)  # fmt: skip
    res = run_hil("case3-matched", design=df, channel=CHANNEL, firmware=asan, duration_s=2.0, telemetry=True)
    assert res.mismatches == 0, res.mismatch_examples
    assert res.steps == 401 and res.fell_t_s is None
    assert np.abs(res.x[:, 0]).max() <= 0.3 + 1e-9 and abs(res.x[-1, 0]) < 0.05, "no balance on the odrive bus"
    assert res.final_status["mode"] == 0 and res.final_status["fault"] == 0
