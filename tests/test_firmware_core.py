"""The firmware core (proto + mode + fw) under UBSan/ASan: firmware/tests/core_test.c fed frame by frame."""

from __future__ import annotations

import re
import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import pytest

import e2e_oracle
from twmr.target import build as fwbuild
from twmr.wire import protocol as protocol

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "firmware" / "core"
GENERATED = REPO / "firmware" / "generated"
DRIVER = REPO / "firmware" / "tests" / "core_test.c"
CFLAGS = [*fwbuild.warn_flags(), "-O1", "-g", *fwbuild.sanitize_flags()]  # firmware/sources.mk
# The names of the C tests, read from the driver's table so each is its own pytest case.
C_TESTS = re.findall(r'^\s*\{"(\w+)", test_\w+\},', DRIVER.read_text(), re.MULTILINE)


@pytest.fixture(scope="module")
def core_test(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """core_test.c + the core + the generated frame C, linked with the driver's spy controller."""
    gcc = shutil.which("gcc")
    assert gcc, "gcc is required to build the firmware core tests"
    includes = [f"-I{CORE}", f"-I{GENERATED}"]
    exe = tmp_path_factory.mktemp("core") / "core_test"
    sources = [DRIVER, *fwbuild.frame_sources()]  # the core without the controller: the driver spies on it
    result = subprocess.run(
        [gcc, *CFLAGS, *includes, *map(str, sources), "-o", str(exe)], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, f"core_test does not compile cleanly:\n{result.stderr}"
    return exe


def test_driver_lists_every_test(core_test: Path):
    listed = subprocess.run([core_test, "--list"], capture_output=True, text=True, check=True).stdout.split()
    assert listed == C_TESTS
    assert len(C_TESTS) >= 20


@pytest.mark.parametrize("name", C_TESTS)
def test_core(core_test: Path, name: str):
    result = subprocess.run([core_test, name], capture_output=True, text=True, timeout=60, check=False)
    report = result.stdout + result.stderr
    assert result.returncode == 0 and f"ok {name}" in result.stdout, report
    assert "runtime error" not in report and "AddressSanitizer" not in report, report


def test_emitted_frames_decode_and_pass_the_autosar_oracle(core_test: Path):
    """Every frame the C core emits in a scripted run checks with autosar-e2e and decodes per the DBC."""
    proto = protocol.protocol()
    lines = subprocess.run([core_test, "--dump"], capture_output=True, text=True, check=True).stdout.split("\n")
    frames = [(int(a, 16), bytes.fromhex(b)) for a, b in (ln.split() for ln in lines if ln)]
    assert len(frames) > 100
    last_counter: dict[int, int] = {}
    seen: defaultdict[int, int] = defaultdict(int)
    for frame_id, data in frames:
        data_id = proto.data_ids[protocol.frame_name(frame_id)]
        assert e2e_oracle.check(data, data_id), (hex(frame_id), data.hex())
        decoded = proto.decode(frame_id, data)
        if frame_id in last_counter:  # each message has its own alive counter, +1 per frame
            assert decoded.counter == (last_counter[frame_id] + 1) % 15
        last_counter[frame_id] = decoded.counter
        seen[frame_id] += 1
    assert set(seen) == {
        protocol.TORQUE_COMMAND_ID,
        protocol.FW_STATUS_ID,
        protocol.FW_TELEMETRY_ID,
        protocol.FW_REJECTS_ID,
    }
    assert seen[protocol.TORQUE_COMMAND_ID] >= 40  # wrapped its counter more than twice
    statuses = [proto.decode_status(d) for i, d in frames if i == protocol.FW_STATUS_ID]
    assert statuses[0].mode == protocol.Mode.RUN
    assert statuses[-1].mode == protocol.Mode.FAULT and statuses[-1].fault == protocol.Fault.WATCHDOG
    rejects = [proto.decode_rejects(d) for i, d in frames if i == protocol.FW_REJECTS_ID]
    assert rejects[-1].wrong_dlc == 1


def test_make_builds_both_linux_executables_from_scratch(tmp_path: Path):
    """``make -C firmware`` into an empty build folder, then the port's usage and a clear no-CAN/no-channel error."""
    build = tmp_path / "build"
    result = subprocess.run(
        ["make", "-C", str(REPO / "firmware"), "-j2", f"BUILD={build}"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    exe = build / "twmr-fw-linux"
    assert exe.is_file() and (build / "twmr-fw-linux-asan").is_file()
    usage = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=10, check=False)
    assert usage.returncode == 0 and "--channel IFACE" in usage.stdout
    bad = subprocess.run([exe, "--tick-us", "-5", "--channel", "vcan0"], capture_output=True, text=True, timeout=10)
    assert bad.returncode == 2 and "--tick-us wants" in bad.stderr
    missing = subprocess.run([exe, "--channel", "nosuchcan9"], capture_output=True, text=True, timeout=10)
    assert missing.returncode == 1
    assert "no SocketCAN" in missing.stderr or "no CAN interface 'nosuchcan9'" in missing.stderr, missing.stderr
    assert "ready" not in missing.stdout
