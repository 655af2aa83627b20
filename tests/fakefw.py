"""A Python fake of the firmware for host-side tests of the HIL loop: ``FirmwareModel`` on a python-can bus.

``ModelFirmware`` is a ``twmr.hil.firmware.Firmware`` endpoint: a thread that
feeds every frame it receives on a python-can bus (``virtual`` by default:
no kernel CAN needed) to ``twmr.mirror.fwmodel.FirmwareModel`` and sends what the
model sends. ``tamper(step, frames) -> frames`` lets a test make it
misbehave (drop, alter, add, delay frames); ``die_at_step`` makes it exit.

``ScriptedFirmware`` is an endpoint with no bus at all, for tests that script the frames themselves: it is up
until the test kills or stops it, and counts its boots and ends.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from twmr.fixedpoint.formats import FixedPointDesign
from twmr.hil.firmware import ExitSummary
from twmr.mirror.fwmodel import FirmwareModel
from twmr.wire import protocol as proto_mod

Tamper = Callable[[int, list[tuple[int, bytes]]], list[tuple[int, bytes]]]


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
