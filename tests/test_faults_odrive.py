"""The fault campaign on the odrive bus profile, in-process (docs/faults.md, "The ODrive profile").

Our IMU Sample is E2E-protected: every corrupted frame is detected. The ODrives' CANSimple frames carry no
CRC and no counter: a corrupted float is caught only when the conversion refuses it, the rest is
undetectable by design; a lost stream is caught by the freshness watchdog (NODE_STALE), lost torque
commands by the ODrive's own watchdog (AXIS_ERROR). Every firmware frame is predicted by the oracle.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.wire.faults import FaultSpec, targets_for

REPO = Path(__file__).resolve().parents[1]
DESIGN = REPO / "design" / "odrive.toml"


@pytest.fixture(scope="module")
def quick() -> dict:
    """``twmr faults --quick --design design/odrive.toml --target inproc --json``: the command as CI runs it."""
    twmr = Path(sys.executable).with_name("twmr")
    r = subprocess.run([str(twmr), "faults", "--quick", "--design", str(DESIGN), "--target", "inproc", "--json"],
                       capture_output=True, text=True, cwd=REPO, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:] + r.stdout[-2000:]
    return {c["spec"]: c for c in json.loads(r.stdout)["cells"]}


def test_the_odrive_quick_matrix_meets_the_requirements(quick: dict) -> None:
    assert len(quick) == 20
    for spec, c in quick.items():
        assert c["error"] is None, spec
        assert c["false_accepts"] == 0 and c["mismatches"] == 0, (spec, c)
        assert c["must_reject"] == c["detected"], spec
        assert (c["steps"] > 0 and c["injected"] > 0) or spec == "drop=0", spec
    assert quick["drop=0"]["balance_held"] and quick["drop=0"]["injected"] == 0


def test_e2e_on_the_imu_sample_detects_every_corruption(quick: dict) -> None:
    c = quick["corrupt[imu]=0.05:2bits"]
    assert c["must_reject"] == c["detected"] == c["injected"] > 0 and c["undetectable"] == 0
    assert c["balance_held"]
    assert quick["burst[imu]=50ms@0.5s"]["fault"] == "WATCHDOG"


def test_cansimple_corruption_is_caught_only_as_a_refused_float(quick: dict) -> None:
    for spec in ("corrupt[encoder]=0.05:1bits", "corrupt[encoder]=0.05:8bits"):
        c = quick[spec]
        assert c["must_reject"] == 0  # nothing to check a CANSimple frame against
        assert c["detected_plausibility"] + c["undetectable"] == c["injected"] > 0, spec
        assert c["undetectable"] > 0, spec
    assert quick["corrupt[encoder]=0.05:8bits"]["detected_plausibility"] > 0  # exponent bits: NaN/inf/range
    c = quick["corrupt[set_input_torque]=0.05:1bits"]
    assert c["undetectable"] == c["injected"] > 0  # the ODrive takes any float it is sent


def test_lost_cansimple_streams_latch_the_watchdogs(quick: dict) -> None:
    assert quick["drop[encoder]=0.02"]["balance_held"]
    # 3 periods without an axis' estimates are ridden through, 4 latch (as the sensor watchdog, N = 4)
    assert quick["burst[encoder]=15ms@0.5s"]["balance_held"]
    c = quick["burst[encoder]=30ms@0.5s"]
    assert c["fault"] == "NODE_STALE" and c["time_to_fault_ms"] == 20.0
    # two heartbeats lost per axis (a 300 ms gap, FW_ODRIVE_HEARTBEAT_STALE_TICKS): ridden through; three latch
    assert quick["burst[heartbeat]=250ms@0.45s"]["balance_held"]
    assert quick["burst[heartbeat]=350ms@0.45s"]["fault"] == "NODE_STALE"
    # Set_Input_Torque lost longer than the ODrive's watchdog (50 ms): the axis goes idle with an error
    assert quick["burst[set_input_torque]=45ms@0.5s"]["balance_held"]
    assert quick["burst[set_input_torque]=60ms@0.5s"]["fault"] == "AXIS_ERROR"
    assert quick["drop[set_input_torque]=0.02"]["balance_held"]


def test_a_target_the_profile_lacks_is_one_line() -> None:
    odrive = targets_for(load_design(DESIGN).bus)
    with pytest.raises(UsageError, match="unknown target 'wheel_left' on the odrive bus profile"):
        FaultSpec.parse("drop[wheel_left]=0.1", odrive)
    with pytest.raises(UsageError, match="unknown target 'encoder' on the twmr bus profile"):
        FaultSpec.parse("drop[encoder]=0.1")
    with pytest.raises(UsageError, match="CANSimple"):
        FaultSpec.parse("masq[encoder]=0.1", odrive)
    with pytest.raises(UsageError, match="firmware sends"):
        FaultSpec.parse("flood[set_input_torque]=100/s@0s-1s", odrive)
    assert FaultSpec.parse("drop[set_input_torque]=0.1", odrive).inbound_ids == odrive.firmware_sent
