"""Bus load per bus profile, worst case with bit stuffing (twmr.wire.busload, bench/bench_bus_load.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from twmr.control.designfile import REPO_ROOT, load_design
from twmr.wire import busload, odrive

TWMR = load_design("design/default.toml")
ODRIVE = load_design("design/odrive.toml")


def test_the_twmr_profile_is_the_documented_worst_case() -> None:
    # 4 host frames, 4 firmware frames, the 100 ms heartbeat's FwStatus + FwRejects (20 ticks at 5 ms)
    frames = sum(s.per_step for s in busload.streams(TWMR))
    assert frames == pytest.approx(3 + 1 + 1 + 3 + 2 / 20)
    assert busload.bus_load(TWMR) == pytest.approx(frames * 135 / 5000) == pytest.approx(0.2187, abs=1e-4)


def test_the_heartbeats_share_follows_the_period_in_seconds_not_in_ticks() -> None:
    # At Ts = 20 ms the 100 ms heartbeat is every 5 ticks: 0.4 of its two frames per period, not 0.1.
    slow = {s.message: s.per_step for s in busload.streams(TWMR.with_(ts_s=0.02))}
    assert slow["FwStatus + FwRejects (heartbeat)"] == pytest.approx(2 / 5)


def test_the_odrive_profile_counts_cansimple_the_imu_sample_and_the_firmwares_own_frames() -> None:
    names = {s.message: s.per_step for s in busload.streams(ODRIVE)}
    assert names["Set_Input_Torque"] == 2.0 and names["Get_Encoder_Estimates"] == pytest.approx(2.0)
    assert names["Imu"] == 1.0 and names["HostCommand"] == 1.0
    assert "TorqueCommand" not in names and "Imu, WheelLeft, WheelRight" not in names
    # 9.2 stuffed 8-byte frames (135 bit times each) in 5 ms at 1 Mbit/s: 24.8 %, more than CANSimple alone
    assert busload.bus_load(ODRIVE) == pytest.approx(9.2 * 135 / 5000)
    cansimple_only = sum(odrive.frames_per_step(ODRIVE).values()) * 135 / 5000
    assert busload.bus_load(ODRIVE) > cansimple_only
    assert busload.bus_load(ODRIVE, 500_000) == pytest.approx(2 * busload.bus_load(ODRIVE))


def test_a_faster_encoder_stream_and_a_shorter_period_raise_the_load() -> None:
    fast = ODRIVE.with_(ts_s=0.0025)
    assert busload.bus_load(fast) > busload.bus_load(ODRIVE)
    with pytest.raises(ValueError, match="bit rate"):
        busload.bus_load(ODRIVE, 0)


def test_one_off_frames_are_reported_apart_with_their_own_length() -> None:
    rep = busload.report(ODRIVE)
    added = rep["one_off_added_load"]
    assert added["ENABLE: Set_Controller_Mode + Set_Axis_State per axis"]["1000000"] == pytest.approx(4 * 135 / 5000)
    # Clear_Errors carries 1 data byte: 34 + 8 + 13 + 41 // 4 = 65 bit times
    assert added["CLEAR_FAULT: Clear_Errors per axis"]["1000000"] == pytest.approx(2 * 65 / 5000)


def test_the_bench_prints_both_profiles_and_refuses_a_missing_design() -> None:
    bench = str(REPO_ROOT / "bench" / "bench_bus_load.py")
    out = subprocess.run([sys.executable, bench], capture_output=True, text=True, check=True, cwd=REPO_ROOT).stdout
    assert "profile twmr" in out and "profile odrive" in out and "24.8 % at 1000 kbit/s" in out
    bad = subprocess.run([sys.executable, bench, "--design", "nope.toml"], capture_output=True, text=True,
                         cwd=REPO_ROOT, check=False)  # fmt: skip
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "nope.toml" in bad.stderr
