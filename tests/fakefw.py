"""A Python fake of the firmware for host-side tests of the HIL loop: ``FirmwareModel`` on a python-can bus.

``ModelFirmware`` is a ``twmr.hil.firmware.Firmware`` endpoint: a thread that
feeds every frame it receives on a python-can bus (``virtual`` by default:
no kernel CAN needed) to ``twmr.mirror.fwmodel.FirmwareModel`` and sends what the
model sends. ``tamper(step, frames) -> frames`` lets a test make it
misbehave (drop, alter, add, delay frames); ``die_at_step`` makes it exit.

``ScriptedFirmware`` is an endpoint with no bus at all, for tests that script the frames themselves: it is up
until the test kills or stops it, and counts its boots and ends. ``ScriptedBus`` is the bus of such tests: it
keeps what the host sends and hands out the frames a test queued or scripted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

import can

from twmr.fixedpoint.formats import FixedPointDesign
from twmr.hil.firmware import ExitSummary
from twmr.mirror.fwmodel import FirmwareModel
from twmr.wire import protocol as proto_mod
from twmr.wire.transport import Frame, FrameLog, Transport

Tamper = Callable[[int, list[tuple[int, bytes]]], list[tuple[int, bytes]]]


class ScriptedBus(Transport):
    """A bus that records what the host sends and hands out ``queue``'s frames; ``script`` (time, id, data) is
    released into the queue when simulated time reaches it. An empty receive waits its timeout, at most
    ``wait_cap_s`` (None: the whole timeout)."""

    def __init__(self, script: list[tuple[float, int, bytes]] | None = None, *, wait_cap_s: float | None = None,
                 late_filters: bool = False, name: str = "scripted") -> None:  # fmt: skip
        super().__init__(FrameLog(name))
        self.script = sorted(script or [], key=lambda s: s[0])
        self.wait_cap_s = wait_cap_s
        self.late_filters = late_filters
        self.queue: list[Frame] = []
        self.sent: list[tuple[int, bytes]] = []

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.sent.append((arbitration_id, data))

    def advance(self, t_s: float) -> None:
        while self.script and self.script[0][0] <= t_s:
            t, fid, data = self.script.pop(0)
            self.queue.append(Frame(fid, data, t))

    def recv(self, timeout_s: float) -> Frame | None:
        assert timeout_s is not None, "a receive without a timeout would wait forever"
        if self.queue:
            return self.queue.pop(0)
        wait = timeout_s if self.wait_cap_s is None else min(timeout_s, self.wait_cap_s)
        if wait > 0:
            time.sleep(wait)
        return None

    def receive_only(self, ids: Iterable[int]) -> None:
        pass

    def close(self) -> None:
        pass

    def requests(self) -> list[int]:
        """The mode requests of the HostCommands sent so far, in order."""
        codec = proto_mod.protocol()
        return [codec.decode_command(d).mode_request for f, d in self.sent if f == proto_mod.HOST_COMMAND_ID]


class ScriptedFirmware:
    """A firmware endpoint whose life the test decides: up until killed or stopped (boots and ends counted, each
    end returns ``stderr`` in its summary); ``exit_text`` is what it says of its exit."""

    name = "scripted firmware"

    def __init__(
        self, up: bool = True, *, stderr: str = "", exit_text: str = "firmware exited with status 3: (scripted)"
    ) -> None:
        self.up = up
        self.stderr = stderr
        self.exit_text = exit_text
        self.boots = 0
        self.ends: list[str] = []

    def start(self) -> None:
        self.up = True
        self.boots += 1

    def alive(self) -> bool:
        return self.up

    def _end(self, how: str, status: int) -> ExitSummary:
        self.up = False
        self.ends.append(how)
        return ExitSummary(status, {}, self.stderr)

    def kill(self) -> ExitSummary:
        return self._end("kill", -9)

    def stop(self) -> ExitSummary:
        return self._end("stop", 0)

    def describe_exit(self) -> str:
        return self.exit_text


class ModelFirmware:
    """The firmware model as a bus node (see the module docstring)."""

    def __init__(self, fx: FixedPointDesign, channel: str, *, interface: str = "virtual", tamper: Tamper | None = None,
                 die_at_step: int | None = None, reply_delay_s: float = 0.0,
                 die_after_step: int | None = None) -> None:  # fmt: skip
        self.fx = fx
        self.channel = channel
        self.interface = interface
        self.tamper = tamper
        self.die_at_step = die_at_step
        self.die_after_step = die_after_step  # exits right after answering this step (between two steps)
        self.reply_delay_s = reply_delay_s
        self.name = f"model firmware on {interface}:{channel}"
        self.model = FirmwareModel(fx, clock_can=True)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._status: int | None = None
        self.boots = 0

    def start(self) -> None:
        self.model.reset()
        self._stop.clear()
        self._status = None
        self._bus = can.Bus(interface=self.interface, channel=self.channel)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        self.boots += 1

    def _serve(self) -> None:
        model = self.model
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.02)
            if msg is None:
                continue
            fid = msg.arbitration_id
            if msg.is_extended_id or msg.is_remote_frame or fid & proto_mod.ID_BLOCK_MASK != proto_mod.ID_BLOCK_BASE:
                continue  # the port's receive filter
            outs = model.on_frame(fid, bytes(msg.data))
            step = model.steps_done - 1
            if self.die_at_step is not None and step >= self.die_at_step:
                self._status = 7
                break
            if self.tamper is not None:
                outs = self.tamper(step, outs)
            if outs and self.reply_delay_s:
                time.sleep(self.reply_delay_s)
            for f, d in outs:
                self._bus.send(can.Message(arbitration_id=f, data=d, is_extended_id=False))
            if self.die_after_step is not None and outs and step >= self.die_after_step:
                self._status = 7
                break
        self._bus.shutdown()

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _end(self, status: int) -> ExitSummary:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        return ExitSummary(self._status if self._status is not None else status, self.model.reject_counts(), "")

    def kill(self) -> ExitSummary:
        return self._end(-9)

    def stop(self) -> ExitSummary:
        return self._end(0)

    def describe_exit(self) -> str:
        return f"firmware exited with status {self._status}: (model firmware)"
