"""Every rejection path of the firmware, crafted ON THE BUS: build/twmr-fw-linux on vcan0, python-can on the host side.

Each test starts a fresh firmware process (its counters at zero), sends one
kind of bad frame with python-can's socketcan interface, and reads the
firmware's FwRejects frame: exactly the expected class went up. Needs a
kernel with SocketCAN and vcan0 up (CI runs this suite inside the guest
kernel of hil/vm/run-in-guest.sh, where it must not skip).
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from twmr.hil import vm as vm
from twmr.wire import protocol as protocol
from twmr.wire.protocol import (
    FW_REJECTS_ID,
    FW_STATUS_ID,
    FW_TELEMETRY_ID,
    HOST_COMMAND_ID,
    IMU_ID,
    TORQUE_COMMAND_ID,
    WHEEL_LEFT_ID,
    WHEEL_RIGHT_ID,
    ModeRequest,
)

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
CHANNEL = os.environ.get("TWMR_VCAN_CHANNEL", "vcan0")
#: The sanitizer build when present: a memory error on a crafted frame then fails the test.
FIRMWARE = REPO / "build" / "twmr-fw-linux-asan"
FIRMWARE_PLAIN = REPO / "build" / "twmr-fw-linux"
#: Generous: Python inside the TCG guest is 10-20x slower than on the host.
WAIT_S = 5.0
CLASSES = ("wrong_id", "wrong_dlc", "bad_crc", "repeated_counter", "skipped_counter", "out_of_range")


def _skip_reason() -> str | None:
    if not vm.host_has_can():
        return "this kernel has no SocketCAN (socket(AF_CAN) fails): run it inside hil/vm/run-in-guest.sh"
    if not vm.vcan_up(CHANNEL):
        return f"{CHANNEL} is missing or down; create it with: " + "; ".join(vm.vcan_setup_commands(CHANNEL))
    return None


@pytest.fixture
def bus() -> Iterator[Any]:
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    import can

    fw_ids = (TORQUE_COMMAND_ID, FW_STATUS_ID, FW_TELEMETRY_ID, FW_REJECTS_ID)
    b = can.Bus(
        interface="socketcan",
        channel=CHANNEL,
        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in fw_ids],
    )
    try:
        yield b
    finally:
        b.shutdown()


#: A test that needs the host to keep pace with the firmware's watchdog runs the
#: firmware at this tick: 4 periods of silence are then 200 ms, not 20 ms. At the
#: design's 5 ms, Python in the one-vCPU TCG guest sometimes took longer than
#: 20 ms between FwStatus RUN and the first set, so the watchdog fired first
#: (CI stop 19: an UNSOLICITED torque frame where the first reply was expected).
SLOW_TICK_US = 50_000


@pytest.fixture
def firmware(bus: Any, request: pytest.FixtureRequest) -> Iterator[subprocess.Popen[str]]:
    exe = FIRMWARE if FIRMWARE.exists() else FIRMWARE_PLAIN
    if not exe.exists():
        pytest.fail(f"{FIRMWARE} is not built: run make -C firmware")
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=0:abort_on_error=0", UBSAN_OPTIONS="print_stacktrace=1")
    tick = ["--tick-us", str(SLOW_TICK_US)] if request.node.get_closest_marker("slow_tick") else []
    proc = subprocess.Popen(
        [str(exe), "--channel", CHANNEL, "--exit-after-idle-s", "60", *tick],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stdout is not None and proc.stderr is not None
    ready, _, _ = select.select([proc.stdout], [], [], 30.0)
    line = proc.stdout.readline() if ready else ""
    if line.strip() != "ready":
        proc.kill()
        _out, err = proc.communicate(timeout=10)
        pytest.fail(f"{exe.name} did not print 'ready' (got {line!r}); stderr:\n{err}")
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            _out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            _out, err = proc.communicate()
            pytest.fail(f"{exe.name} ignored SIGTERM; stderr:\n{err}")
        assert proc.returncode == 0, f"{exe.name} exited {proc.returncode}; stderr:\n{err}"
        assert "runtime error" not in err and "AddressSanitizer" not in err, err


class Host:
    """The host side of the bus: alive counters per message, valid and crafted frames, reading the firmware."""

    def __init__(self, bus: Any) -> None:
        import can

        self._can = can
        self.bus = bus
        self.proto = protocol.protocol()
        self.counter = {HOST_COMMAND_ID: 0, IMU_ID: 0, WHEEL_LEFT_ID: 0, WHEEL_RIGHT_ID: 0}

    def send(self, arbitration_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> None:
        msg = self._can.Message(
            arbitration_id=arbitration_id,
            data=b"" if remote else data,
            dlc=len(data),
            is_extended_id=extended,
            is_remote_frame=remote,
        )
        self.bus.send(msg)

    def take_counter(self, arbitration_id: int) -> int:
        c = self.counter[arbitration_id]
        self.counter[arbitration_id] = (c + 1) % 15
        return c

    def send_set(self, pitch: int = 10, speed: int = 5) -> int:
        """A valid sensor set; returns its alive counter (the three sequences stay aligned)."""
        c = self.counter[IMU_ID]
        assert self.counter[WHEEL_LEFT_ID] == c and self.counter[WHEEL_RIGHT_ID] == c
        frames = self.proto.encode_sensors(c, pitch, -3, 4, 1000, speed, -1000, speed)
        for frame_id, data in zip(protocol.SENSOR_IDS, frames, strict=True):
            self.take_counter(frame_id)
            self.send(frame_id, data)
        return c

    def send_command(self, request: int, position_ref_raw: int = 0, heading_ref_raw: int = 0) -> None:
        data = self.proto.encode_command(self.take_counter(HOST_COMMAND_ID), request, position_ref_raw, heading_ref_raw)
        self.send(HOST_COMMAND_ID, data)

    def wait_for(
        self, frame_id: int, accept: Callable[[Any], bool] = lambda _f: True, timeout_s: float = WAIT_S
    ) -> Any:
        """The first decoded firmware frame with this ID that ``accept`` takes, or fail after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is None or msg.arbitration_id != frame_id:
                continue
            frame = self.proto.decode(msg.arbitration_id, bytes(msg.data))  # E2E-checked
            if accept(frame):
                return frame
        pytest.fail(f"no matching {protocol.frame_name(frame_id)} frame within {timeout_s} s")

    def none_within(self, frame_id: int, window_s: float) -> None:
        deadline = time.monotonic() + window_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None and msg.arbitration_id == frame_id:
                pytest.fail(f"unexpected {protocol.frame_name(frame_id)}: {bytes(msg.data).hex()}")

    def expect_rejected(self, cls: str, count: int = 1) -> protocol.RejectsFrame:
        """Wait for FwRejects with ``cls`` at ``count``; every other class must still be 0."""
        rejects = self.wait_for(FW_REJECTS_ID, lambda r: getattr(r, cls) >= count)
        assert getattr(rejects, cls) == count, rejects
        others = {c: getattr(rejects, c) for c in CLASSES if c != cls}
        assert not any(others.values()), f"other classes moved: {others}"
        return rejects


@pytest.fixture
def host(bus: Any, firmware: subprocess.Popen[str]) -> Host:
    return Host(bus)


def test_valid_sensor_set_gets_a_torque_reply(host: Host):
    for step in range(3):
        c = host.send_set()
        torque = host.wait_for(TORQUE_COMMAND_ID)
        assert (torque.sensor_counter, torque.step) == (c, step)
        assert (torque.torque_left_raw, torque.torque_right_raw) == (0, 0)  # IDLE
    rejects = host.wait_for(FW_REJECTS_ID)  # the heartbeat
    assert tuple(rejects)[1:] == (0,) * 6


def test_unknown_id_in_the_block_counts_as_wrong_id(host: Host):
    host.send(0x108, bytes(8))
    host.expect_rejected("wrong_id")
    host.send(TORQUE_COMMAND_ID, host.proto.encode_torque(0, 0, 100, 100, 0))  # a rogue node with our TX ID
    host.expect_rejected("wrong_id", 2)
    host.none_within(TORQUE_COMMAND_ID, 0.2)


def test_extended_and_remote_frames_never_reach_the_core(host: Host):
    # The kernel filter passes standard data frames of 0x100-0x10F only (docs/protocol.md).
    imu = host.proto.encode_sensors(0, 1, 2, 3, 4, 5, 6, 7)[0]
    host.send(IMU_ID, imu, extended=True)
    host.send(IMU_ID, imu, remote=True)
    host.send(0x200, imu)
    host.send(0x7FF, imu)
    rejects = host.wait_for(FW_REJECTS_ID)  # next heartbeat, >= 100 ms later
    assert tuple(rejects)[1:] == (0,) * 6
    assert host.send_set() == 0  # the IMU counter 0 was never consumed
    assert host.wait_for(TORQUE_COMMAND_ID).sensor_counter == 0


def test_wrong_dlc_is_counted(host: Host):
    imu = host.proto.encode_sensors(0, 1, 2, 3, 4, 5, 6, 7)[0]
    host.send(IMU_ID, imu[:7])
    host.expect_rejected("wrong_dlc")
    host.send(WHEEL_LEFT_ID, b"")
    host.expect_rejected("wrong_dlc", 2)


def test_bad_crc_is_counted(host: Host):
    frames = list(host.proto.encode_sensors(0, 100, 2, 3, 4, 5, 6, 7))
    frames[0] = bytes([frames[0][0], frames[0][1], frames[0][2] ^ 0x01, *frames[0][3:]])  # one payload bit
    for frame_id, data in zip(protocol.SENSOR_IDS, frames, strict=True):
        host.send(frame_id, data)
    host.expect_rejected("bad_crc")
    host.none_within(TORQUE_COMMAND_ID, 0.2)  # the set is incomplete: no control step
    host.send(WHEEL_LEFT_ID, frames[2])  # masquerade: WheelRight's bytes under WheelLeft's ID
    host.expect_rejected("bad_crc", 2)


def test_repeated_counter_is_counted(host: Host):
    c = host.send_set()
    assert host.wait_for(TORQUE_COMMAND_ID).sensor_counter == c
    imu = host.proto.encode_sensors(c, 10, -3, 4, 1000, 5, -1000, 5)[0]
    host.send(IMU_ID, imu)  # a replay of the frame just consumed
    host.expect_rejected("repeated_counter")
    host.none_within(TORQUE_COMMAND_ID, 0.2)


def test_skipped_counter_is_counted(host: Host):
    host.send_set()
    host.wait_for(TORQUE_COMMAND_ID)
    imu = host.proto.encode_sensors(5, 10, -3, 4, 1000, 5, -1000, 5)[0]  # 1 expected
    host.send(IMU_ID, imu)
    host.expect_rejected("skipped_counter")
    host.none_within(TORQUE_COMMAND_ID, 0.2)


def test_out_of_range_values_are_counted(host: Host):
    bad = host.proto.encode_raw("Imu", {"Pitch": -32768}, host.take_counter(IMU_ID), strict=False)
    host.send(IMU_ID, bad)
    host.expect_rejected("out_of_range")
    cmd = host.proto.encode_raw("HostCommand", {"ModeRequest": 7}, host.take_counter(HOST_COMMAND_ID), strict=False)
    host.send(HOST_COMMAND_ID, cmd)
    host.expect_rejected("out_of_range", 2)
    status = host.wait_for(FW_STATUS_ID)
    assert status.mode == protocol.Mode.IDLE


@pytest.mark.slow_tick
def test_watchdog_latches_fault_and_only_clear_leaves_it(host: Host):
    host.send_command(ModeRequest.ENABLE)
    assert host.wait_for(FW_STATUS_ID, lambda s: s.mode == protocol.Mode.RUN)
    for _ in range(10):
        c = host.send_set()
        assert host.wait_for(TORQUE_COMMAND_ID).sensor_counter == c
    # Silence: after 4 periods without a set (200 ms at SLOW_TICK_US) the firmware latches FAULT.
    zero = host.wait_for(TORQUE_COMMAND_ID, lambda t: t.sensor_counter == protocol.UNSOLICITED)
    assert (zero.torque_left_raw, zero.torque_right_raw) == (0, 0)
    status = host.wait_for(FW_STATUS_ID)
    assert (status.mode, status.fault) == (protocol.Mode.FAULT, protocol.Fault.WATCHDOG)
    host.send_command(ModeRequest.ENABLE)  # ignored in FAULT
    c = host.send_set(pitch=4000)
    torque = host.wait_for(TORQUE_COMMAND_ID, lambda t: t.sensor_counter == c)
    assert (torque.torque_left_raw, torque.torque_right_raw) == (0, 0)
    assert host.wait_for(FW_STATUS_ID).mode == protocol.Mode.FAULT
    host.send_command(ModeRequest.CLEAR_FAULT)
    status = host.wait_for(FW_STATUS_ID, lambda s: s.mode != protocol.Mode.FAULT)
    assert (status.mode, status.fault) == (protocol.Mode.IDLE, protocol.Fault.NONE)


def test_firmware_exits_by_itself_after_an_idle_bus(bus: Any):
    exe = FIRMWARE_PLAIN if FIRMWARE_PLAIN.exists() else FIRMWARE
    proc = subprocess.Popen(
        [str(exe), "--channel", CHANNEL, "--exit-after-idle-s", "0.5", "--tick-us", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert out.strip() == "ready"
    assert "no frame for 0.5 s" in err
