"""The compiled firmware core in-process as a HIL firmware endpoint, on a python-can bus that is a wire in memory.

``InProcessEndpoint`` puts the C core of ``firmware/core`` (``twmr.target.inproc.InProcessFirmware``: the
shared library through ctypes) on an in-memory CAN wire, and ``InProcessCanBus`` is a python-can
``BusABC`` on that wire (registered as python-can interface ``INTERFACE``). So the one loop runs against it
unchanged::

    fw = InProcessEndpoint()
    run_hil(scenario, interface=INTERFACE, channel=fw.channel, firmware=fw, faults=SPEC, ...)

The same core sources, the same fault layer (``twmr.wire.faults.FaultLayer``, both directions), the same
oracle (``twmr.mirror.fwmodel.FirmwareModel``) and the same plant as the vcan run; what it leaves out is
the Linux port around the core: the socket and the kernel (a frame is handed to the core at once, in wire
order, and the core's answers are on the wire before ``send`` returns), the process and its scheduling,
the port's wall-clock SimClock backstop (CLOCK_LOST is not raised here) and the sanitizers (the library is
``-O2``; ``make inproc`` replays its wire streams through the UBSan + ASan build). docs/faults.md says
why the limits of balance measured on it are the vcan run's.
"""

from __future__ import annotations

import itertools
from collections import deque
from pathlib import Path
from typing import Any

import can

from twmr.hil.firmware import ExitSummary
from twmr.target.inproc import InProcessFirmware, reaches_core

#: The python-can interface name of the in-memory wire (``can.Bus(interface=INTERFACE, channel=...)``), a
#: plugin of python-can's by the ``can.interface`` entry point in pyproject.toml.
INTERFACE = "twmr-inproc"

_channels = itertools.count()


class _Wire:
    """One in-memory CAN bus: every port hears every other port's frames; the core hears what its filter passes."""

    def __init__(self) -> None:
        self.ports: list[InProcessCanBus] = []
        self.endpoint: InProcessEndpoint | None = None

    def deliver(self, msg: can.Message, sender: InProcessCanBus | None) -> None:
        for p in self.ports:
            if p is not sender:
                p.rx.append(msg)
        ep = self.endpoint
        if sender is not None and ep is not None and ep.core.running and reaches_core(msg, ep.nodes):
            self.from_core(ep.core.send(msg.arbitration_id, bytes(msg.data)))

    def from_core(self, frames: list[tuple[int, bytes]]) -> None:
        for fid, data in frames:
            self.deliver(can.Message(arbitration_id=fid, data=data, is_extended_id=False), None)


_WIRES: dict[str, _Wire] = {}


def _wire(channel: str) -> _Wire:
    return _WIRES.setdefault(channel, _Wire())


class InProcessCanBus(can.BusABC):
    """A python-can bus on an in-memory wire (``channel`` names it); receiving never waits: all was sent already."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        self.wire = _wire(str(channel))
        self.rx: deque[can.Message] = deque()
        self.channel_info = f"in-process wire {channel}"
        super().__init__(channel=channel, **kwargs)
        self.wire.ports.append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        del timeout
        self.wire.deliver(msg, self)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        del timeout  # the core answered inside send: nothing more will come by waiting
        return (self.rx.popleft() if self.rx else None), False

    def shutdown(self) -> None:
        if self in self.wire.ports:
            self.wire.ports.remove(self)
        super().shutdown()


class InProcessEndpoint:
    """The C core as a ``twmr.hil.firmware.Firmware`` endpoint on its own in-memory wire (``channel``)."""

    def __init__(self, library: Path | None = None, *, channel: str | None = None, nodes: tuple[int, ...] = ()) -> None:
        self.core = InProcessFirmware(library, clock_can=True)
        #: the odrive profile's node IDs, whose CANSimple frames the port's filter passes too
        self.nodes = nodes
        self.channel = channel or f"twmr-inproc-{next(_channels)}"
        self.name = f"in-process core ({Path(library).name if library else 'libtwmr-fw.so'})"
        self.wire = _wire(self.channel)
        self.wire.endpoint = self

    def start(self) -> None:
        self.wire.from_core(self.core.start())

    def alive(self) -> bool:
        return self.core.running

    def kill(self) -> ExitSummary:
        self.core.kill()
        return ExitSummary(-9)

    def stop(self) -> ExitSummary:
        return ExitSummary(0, self.core.stop()["rejects"])

    def describe_exit(self) -> str:
        return "the in-process core was stopped"

    def close(self) -> None:
        """Forget the wire (its ports close with their buses)."""
        _WIRES.pop(self.channel, None)
