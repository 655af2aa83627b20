"""How the HIL runner puts frames on a CAN bus: any python-can bus, or a lean raw-SocketCAN fast path.

Both transports do the same things (send, receive with a timeout, choose
which IDs to receive, close, and hand the loop the frames that went on the
wire since it last asked: ``drain_wire``) on ``Frame`` tuples, and both
record every frame they move into a ``FrameLog`` that is written with
python-can's writers when the run ends (candump ``.log``, ``.asc``,
``.blf``): writing inside the loop would slow the lockstep. Timestamps come
from ``Transport.clock`` (the wall clock by default; the lockstep loop sets
the simulator's clock, so a log carries simulated time).

The fault injector (``twmr.wire.faults.FaultLayer``) is one more ``Transport``
that wraps either of these.

Why a fast path: inside the emulated guest kernel python-can spends about
0.5 ms per frame building ``can.Message`` objects and parsing them, 20-30x a
raw socket (hil/vm/README.md), and a step moves four frames. The raw path
talks to the same kernel socket API python-can's ``socketcan`` interface
uses, so what reaches the bus is identical; every other interface goes through python-can.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import can

from twmr.errors import HilError


class Frame(NamedTuple):
    """One CAN frame as the loop sees it (the project's one frame type).

    ``arbitration_id`` is -1 for an extended, remote or error frame received
    (not one of ours). The provenance fields are the fault injector's: a frame
    it forged (``origin`` ``masq:<mode>``/``flood``), copied (``copy``) or
    corrupted, and whether it passes the E2E check of its ID (``valid``).
    """

    arbitration_id: int
    data: bytes
    timestamp: float
    origin: str = "own"
    valid: bool = True
    corrupted: bool = False
    extended: bool = False
    remote: bool = False


class FrameLog:
    """Every frame sent and received, kept in memory, written once at the end."""

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.records: list[tuple[float, int, bytes, bool]] = []

    def add(self, timestamp: float, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        self.records.append((timestamp, arbitration_id, data, is_rx))

    def write(self, path: Path) -> None:
        """Write the records with python-can's writer for ``path``'s suffix."""
        try:
            writer = can.Logger(str(path))
        except (ValueError, OSError) as exc:
            raise HilError(f"cannot write the frame log {path}: {exc}") from exc
        try:
            for ts, fid, data, is_rx in self.records:
                msg = can.Message(
                    timestamp=ts, arbitration_id=fid, data=data, is_extended_id=False, is_rx=is_rx, channel=self.channel
                )
                writer.on_message_received(msg)
        finally:
            writer.stop()


class Transport:
    """Base: the operations of the loop; subclasses implement them for one kind of bus.

    ``clock`` timestamps the log and the wire record (default: the wall clock).
    ``drain_wire`` returns the frames put on the wire since the last call: for a
    plain bus, what was sent; the fault layer adds what it delayed, forged, copied.
    """

    #: Whether receive filters act when a frame is read rather than when it arrives, with frames in flight
    #: (a bus across a network: socketcand): a filter change can then let through a frame sent before it.
    late_filters = False

    def __init__(self, log: FrameLog) -> None:
        self.log = log
        self.clock: Callable[[], float] = time.time
        self.wire: list[Frame] = []

    def send(self, arbitration_id: int, data: bytes) -> None:
        raise NotImplementedError

    def drain_wire(self) -> list[Frame]:
        """The frames that went on the wire since the last call, in wire order."""
        out, self.wire = self.wire, []
        return out

    def advance(self, t_s: float) -> None:
        """Simulated time moves on to ``t_s`` (a plain bus has nothing queued; the fault layer releases)."""

    def flush(self) -> None:
        """Put on the wire now what ``send`` held back (a batching transport; the others send at once)."""

    def inbound(self, frame: Frame) -> list[Frame]:
        """What the host receives of a frame the firmware put on the wire (a plain bus: the frame itself)."""
        return [frame]

    def inbound_due(self, t_s: float | None = None) -> list[Frame]:
        """Firmware frames the fault layer held back (delayed) and released before ``t_s``; a plain bus: none."""
        return []

    def recv(self, timeout_s: float) -> Frame | None:
        """The next frame that passes the receive filter within ``timeout_s``, or None."""
        raise NotImplementedError

    def receive_only(self, ids: Iterable[int]) -> None:
        """Let only frames with these standard IDs through (kernel filters where the bus has them)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class PythonCanTransport(Transport):
    """Any python-can bus (socketcan, slcan, pcan, virtual, a fault-injecting wrapper ...).

    Over socketcand the frames sent in one period leave in one write (``batch``): held by ``send`` until the
    loop moves time on (``advance``), receives, or drains the wire. Across QEMU's virtio-serial port to the
    vcan guest each write is an interrupt and a wake-up of canserver under TCG; one write a period made the
    split run 1.15-1.4x faster (docs/benchmarks.md). The frames keep their order and their log times.
    """

    def __init__(self, bus: can.BusABC, log: FrameLog, *, batch: bool = False) -> None:
        super().__init__(log)
        self.bus = bus
        self._held: list[can.Message] | None = [] if batch else None

    @classmethod
    def open(cls, interface: str, channel: str, log: FrameLog,
             options: Mapping[str, Any] | None = None) -> PythonCanTransport:  # fmt: skip
        """``can.Bus(interface, channel, **options)`` (the interface's own options: socketcand's host, port)."""
        try:
            socketcand = interface == "socketcand"
            t = cls(can.Bus(interface=interface, channel=channel, **(options or {})), log, batch=socketcand)
            t.late_filters = socketcand
            return t
        except (OSError, can.CanError, ValueError, ImportError) as exc:
            raise HilError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc

    def send(self, arbitration_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        if self._held is not None:
            self._held.append(msg)
        else:
            try:
                self.bus.send(msg)
            except (can.CanError, OSError) as exc:  # OSError: a socketcand connection that went away
                raise HilError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from exc
        now = self.clock()
        self.log.add(now, arbitration_id, data, False)
        self.wire.append(Frame(arbitration_id, data, now))

    def flush(self) -> None:
        held = self._held
        if not held:
            return
        # python-can's socketcand client writes each message with its own sendall (_tcp_send); the same text,
        # joined, in one (tests/test_transport_batch.py pins both to the installed python-can).
        text = "".join(socketcand_text(m) for m in held)
        sent, self._held = held, []
        try:
            self.bus._tcp_send(text)  # type: ignore[attr-defined]
        except (can.CanError, OSError) as exc:
            ids = ", ".join(f"0x{m.arbitration_id:03X}" for m in sent)
            raise HilError(f"CAN send of {ids} failed: {exc}") from exc

    def drain_wire(self) -> list[Frame]:
        self.flush()
        return super().drain_wire()

    def advance(self, t_s: float) -> None:
        self.flush()

    def recv(self, timeout_s: float) -> Frame | None:
        self.flush()
        try:
            msg = self.bus.recv(timeout=timeout_s)
        except can.CanError as exc:  # e.g. a bus across a network that went away (socketcand)
            raise HilError(f"CAN receive failed: {exc}") from exc
        if msg is None:
            return None
        data = bytes(msg.data)
        now = self.clock()
        self.log.add(now, msg.arbitration_id, data, True)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return Frame(-1, data, now)  # not ours; the caller skips it
        return Frame(msg.arbitration_id, data, now)

    def receive_only(self, ids: Iterable[int]) -> None:
        self.flush()
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.bus.shutdown()


def socketcand_text(msg: can.Message) -> str:
    """``msg`` as python-can's socketcand client sends it (``< send ID LEN B0 ... >``)."""
    from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

    return str(convert_can_message_to_ascii_message(msg))


_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id, len, pad, res0, res1, data[8]
_CAN_EFF_FLAG = 0x80000000
_CAN_RTR_FLAG = 0x40000000
_CAN_ERR_FLAG = 0x20000000
_CAN_SFF_MASK = 0x7FF


class RawSocketcanTransport(Transport):
    """A raw ``AF_CAN`` socket (the Linux SocketCAN API, as python-can's socketcan interface uses it)."""

    def __init__(self, channel: str, log: FrameLog) -> None:
        super().__init__(log)
        try:
            self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
            self.sock.bind((channel,))
        except OSError as exc:
            raise HilError(f"cannot open SocketCAN channel {channel}: {exc}") from exc
        self.sock.setblocking(False)

    def send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.sock.send(_CAN_FRAME.pack(arbitration_id, len(data), data))
        except OSError as exc:
            raise HilError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from exc
        now = self.clock()
        self.log.add(now, arbitration_id, data, False)
        self.wire.append(Frame(arbitration_id, data, now))

    def recv(self, timeout_s: float) -> Frame | None:
        try:
            raw = self.sock.recv(16)
        except BlockingIOError:
            ready, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
            if not ready:
                return None
            raw = self.sock.recv(16)
        can_id, dlc, payload = _CAN_FRAME.unpack(raw)
        now = self.clock()
        data = payload[:dlc]
        self.log.add(now, can_id & 0x1FFFFFFF, data, True)
        if can_id & (_CAN_EFF_FLAG | _CAN_RTR_FLAG | _CAN_ERR_FLAG):
            return Frame(-1, data, now)
        return Frame(can_id & _CAN_SFF_MASK, data, now)

    def receive_only(self, ids: Iterable[int]) -> None:
        flt = b"".join(struct.pack("=II", i, _CAN_SFF_MASK | _CAN_EFF_FLAG | _CAN_RTR_FLAG) for i in ids)
        self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, flt)

    def close(self) -> None:
        self.sock.close()


def open_transport(interface: str, channel: str, log: FrameLog, *, fast: bool = True,
                   options: Mapping[str, Any] | None = None) -> Transport:  # fmt: skip
    """The raw fast path for ``socketcan`` (unless ``fast=False``), python-can for everything else
    (``options``: the python-can interface's own keyword arguments)."""
    if interface == "socketcan" and fast and hasattr(socket, "AF_CAN") and not options:
        return RawSocketcanTransport(channel, log)
    return PythonCanTransport.open(interface, channel, log, options)
