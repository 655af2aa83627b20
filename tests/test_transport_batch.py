"""A period's frames over socketcand leave in one write (``PythonCanTransport`` batches; twmr.wire.transport).

Against a socketcand server faked here (the handshake python-can's client expects, then every byte it
writes, write by write): nothing leaves while the loop sends, the held frames leave in one write when time
moves on, before a receive, on a drained wire, a filter change or close, in order, as python-can's own
client would have written them one by one. And in the fault layer, a forged frame (the rogue's connection)
never overtakes the frames the loop's connection still holds.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest

from twmr.errors import HilError
from twmr.wire.transport import FrameLog, PythonCanTransport, Transport, socketcand_text


class FakeSocketcand:
    """One client at a time: greets, acks open and rawmode, then records each chunk it reads."""

    def __init__(self) -> None:
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.chunks: list[bytes] = []
        self.conn: socket.socket | None = None
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        conn, _ = self.srv.accept()
        self.conn = conn
        conn.sendall(b"< hi >")
        for _ in range(2):  # < open vcan0 >, < rawmode >
            conn.recv(256)
            conn.sendall(b"< ok >")
        while data := conn.recv(65536):
            self.chunks.append(data)

    def wait(self, n: int, timeout_s: float = 5.0) -> list[bytes]:
        """The chunks once there are n (or after timeout_s: pass a short one where none may come)."""
        deadline = time.monotonic() + timeout_s
        while len(self.chunks) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)  # and nothing more
        return list(self.chunks)


@pytest.fixture
def server() -> Iterator[FakeSocketcand]:
    s = FakeSocketcand()
    yield s
    s.srv.close()


def _open(server: FakeSocketcand) -> PythonCanTransport:
    return PythonCanTransport.open("socketcand", "vcan0", FrameLog("vcan0"),
                                   {"host": "127.0.0.1", "port": server.port, "tcp_tune": True})  # fmt: skip


FRAMES = [(0x108, b"\x01\x02"), (0x102, bytes(8)), (0x7FF, b"")]


def _text(frames: list[tuple[int, bytes]]) -> bytes:
    msgs = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]
    return "".join(socketcand_text(m) for m in msgs).encode()


def test_a_periods_frames_leave_in_one_write_when_time_moves_on(server: FakeSocketcand) -> None:
    t = _open(server)
    try:
        for fid, data in FRAMES:
            t.send(fid, data)
        assert server.wait(1, 0.3) == []  # held
        assert [f.arbitration_id for f in t.wire] == [0x108, 0x102, 0x7FF]  # on the loop's record already
        t.advance(0.005)
        assert server.wait(1) == [_text(FRAMES)]
        assert _text(FRAMES) == b"< send 108 2 1 2 >< send 102 8 0 0 0 0 0 0 0 0 >< send 7FF 0  >"
        t.advance(0.010)  # nothing held: no write
        assert server.wait(2, 0.3) == [_text(FRAMES)]
    finally:
        t.close()


@pytest.mark.parametrize("then", [
    lambda t: t.recv(0.0),
    lambda t: t.drain_wire(),
    lambda t: t.receive_only([0x101]),
    lambda t: t.close(),
])  # fmt: skip
def test_every_other_step_of_the_loop_lets_the_held_frames_go_first(server: FakeSocketcand, then) -> None:
    t = _open(server)
    try:
        t.send(0x123, b"\xaa")
        then(t)
        assert server.wait(1) == [_text([(0x123, b"\xaa")])]
    finally:
        t.close()


def test_the_text_is_what_python_cans_own_client_writes(server: FakeSocketcand) -> None:
    # The installed python-can's send, frame by frame: the batch must be these bytes, joined.
    bus = can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=server.port, tcp_tune=True)
    try:
        for fid, data in FRAMES:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        assert b"".join(server.wait(len(FRAMES))) == _text(FRAMES)
    finally:
        bus.shutdown()


def test_a_write_that_fails_is_a_hil_error_naming_the_frames(server: FakeSocketcand) -> None:
    t = _open(server)
    t.send(0x108, b"\x01")
    t.bus._SocketCanDaemonBus__socket.close()  # type: ignore[attr-defined]  # the connection gone
    with pytest.raises(HilError, match=r"CAN send of 0x108 failed"):
        t.advance(0.005)


class Recording(Transport):
    """A transport that records its sends and flushes in one shared journal."""

    def __init__(self, name: str, journal: list[str]) -> None:
        super().__init__(FrameLog("vcan0"))
        self.name, self.journal = name, journal

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.journal.append(f"{self.name} send {arbitration_id:03X}")

    def flush(self) -> None:
        self.journal.append(f"{self.name} flush")

    def recv(self, timeout_s: float) -> None:
        return None

    def receive_only(self, ids: object) -> None:
        pass

    def close(self) -> None:
        pass


def test_a_forged_frame_goes_out_after_what_the_loops_connection_holds() -> None:
    from twmr.wire.faults import FaultLayer

    journal: list[str] = []
    inner, rogue = Recording("loop", journal), Recording("rogue", journal)
    layer = FaultLayer(inner, "flood=1000/s@0s-1s", clock=lambda: 0.0, rogue=rogue)
    layer.send(0x102, bytes(8))
    layer.send(0x103, bytes(8))
    layer.advance(0.005)  # the flood's frames of the period, forged on the rogue's connection
    forged = [i for i, e in enumerate(journal) if e.startswith("rogue send")]
    assert forged, journal
    for i in forged:  # each forged frame: the loop's connection flushed just before, the rogue's just after
        assert journal[i - 1] == "loop flush" and journal[i + 1] == "rogue flush", journal
