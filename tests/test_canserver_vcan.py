"""hil/vm/canserver against python-can's own socketcand client, on vcan0 (the split run's bus).

Needs SocketCAN and vcan0 (CI runs this inside the guest kernel, where it must not skip). A raw
SocketCAN socket is the other node: what the client sends must reach the bus unchanged, what the bus
carries must reach the client in order with its ID, length and data, standard and extended; a second
client sees the first's frames but not its own; malformed commands are answered and skipped; a client
that stops reading never stalls the others.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import pytest

from twmr.hil import vm as vm
from twmr.hil.remote import CANSERVER, canserver

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
#: The sanitizer build (ASan + UBSan, no recovery): a memory error or UB on a hostile command fails the test.
ASAN = CANSERVER.with_name("canserver-asan")
_FRAME = struct.Struct("=IB3x8s")
_EFF = 0x80000000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server() -> Iterator[int]:
    if not vm.host_has_can() or not vm.vcan_up(CHANNEL):
        pytest.skip(f"needs SocketCAN with {CHANNEL} up: run it inside hil/vm/run-in-guest.sh")
    canserver()  # up to date (make)
    exe = ASAN if ASAN.is_file() else CANSERVER  # make firmware builds both
    port = _free_port()
    p = subprocess.Popen([str(exe), "--bind", "127.0.0.1", "--port", str(port)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    try:
        yield port
    finally:
        p.terminate()
        _, err = p.communicate(timeout=10)
        assert "runtime error" not in err and "AddressSanitizer" not in err, err


@pytest.fixture
def raw() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind((CHANNEL,))
    s.settimeout(5.0)
    yield s
    s.close()


def _client(port: int) -> Any:
    import can

    return can.Bus(interface="socketcand", channel=CHANNEL, host="127.0.0.1", port=port, tcp_tune=True)


def _raw_send(s: socket.socket, can_id: int, data: bytes) -> None:
    s.send(_FRAME.pack(can_id, len(data), data.ljust(8, b"\0")))


def _raw_recv(s: socket.socket) -> tuple[int, bytes]:
    can_id, n, data = _FRAME.unpack(s.recv(16))
    return can_id, data[:n]


def test_frames_cross_both_ways_unchanged_and_in_order(server: int, raw: socket.socket) -> None:
    import can

    bus = _client(server)
    try:
        bus.send(can.Message(arbitration_id=0x123, data=bytes(range(1, 9)), is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDEF, data=b"\xff\x00", is_extended_id=True))
        bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        assert _raw_recv(raw) == (0x123, bytes(range(1, 9)))
        assert _raw_recv(raw) == (0x1ABCDEF | _EFF, b"\xff\x00")
        assert _raw_recv(raw) == (0x7FF, b"")
        for k in range(20):
            _raw_send(raw, 0x100 + k, bytes([k] * (k % 9)))
        _raw_send(raw, 0x12345 | _EFF, b"\x0a\xb0")
        got = [bus.recv(5.0) for _ in range(21)]
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got[:20]] == [
            (0x100 + k, bytes([k] * (k % 9)), False) for k in range(20)
        ]
        assert (got[20].arbitration_id, bytes(got[20].data), got[20].is_extended_id) == (0x12345, b"\x0a\xb0", True)
        assert bus.recv(0.2) is None  # nothing of its own comes back
    finally:
        bus.shutdown()


def test_a_second_client_sees_the_first_ones_frames(server: int, raw: socket.socket) -> None:
    import can

    a, b = _client(server), _client(server)
    try:
        a.send(can.Message(arbitration_id=0x321, data=b"\x01\x02", is_extended_id=False))
        m = b.recv(5.0)
        assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x321, b"\x01\x02")
        assert _raw_recv(raw) == (0x321, b"\x01\x02")
        assert a.recv(0.2) is None
    finally:
        a.shutdown()
        b.shutdown()


def _handshake(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    assert s.recv(64) == b"< hi >"
    s.sendall(b"< open vcan0 >")
    assert s.recv(64) == b"< ok >"
    s.sendall(b"< rawmode >")
    assert s.recv(64) == b"< ok >"
    return s


@pytest.mark.parametrize("command, answer", [
    (b"< send 12 1 ff >", b"< error bad send >"),  # a 2-digit ID is neither standard nor extended
    (b"< send 800 1 ff >", b"< error bad send >"),  # beyond 11 bits
    (b"< send 123 9 1 2 3 4 5 6 7 8 9 >", b"< error bad send >"),  # longer than classic CAN
    (b"< send 123 2 1 >", b"< error bad send >"),  # fewer bytes than its length
    (b"< send 123 1 100 >", b"< error bad send >"),  # not a byte
    (b"< bogus >", b"< error unknown command >"),
    (b"< send 123 1 ff \0 junk >", b"< error bad send >"),  # a NUL byte inside a command
    (b"x" * 5000 + b"< bogus >", b"< error unknown command >"),  # garbage before a command is skipped
])  # fmt: skip
def test_a_malformed_command_is_answered_and_the_connection_goes_on(server: int, raw: socket.socket, command: bytes,
                                                                   answer: bytes) -> None:  # fmt: skip
    s = _handshake(server)
    try:
        s.sendall(command)
        assert s.recv(64) == answer
        s.sendall(b"< send 456 2 a b >")
        assert _raw_recv(raw) == (0x456, b"\x0a\x0b")
    finally:
        s.close()


def test_a_command_longer_than_any_valid_one_is_dropped_and_the_connection_goes_on(server: int,
                                                                                   raw: socket.socket) -> None:
    s = _handshake(server)
    try:
        s.sendall(b"< send 123 1 " + b"f" * 9000)  # never closed: dropped once it cannot be a command
        s.sendall(b" >< send 456 1 7 >")
        assert _raw_recv(raw) == (0x456, b"\x07")
    finally:
        s.close()


def test_a_client_that_stops_reading_never_stalls_the_others(server: int, raw: socket.socket) -> None:
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", server))
    stalled.sendall(b"< open vcan0 >< rawmode >")  # and never reads again
    time.sleep(0.2)
    bus = _client(server)
    try:
        n = 5000  # about 200 kB of frames: more than the stalled client's socket and queue hold
        for k in range(n):
            _raw_send(raw, 0x200, struct.pack("<I", k))
        last = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            m = bus.recv(5.0)
            assert m is not None, f"the reading client stopped receiving after frame {last}"
            last = struct.unpack("<I", bytes(m.data))[0]
            if last == n - 1:
                break
        assert last == n - 1
    finally:
        bus.shutdown()
        stalled.close()
