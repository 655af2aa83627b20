"""A fault-injecting CAN bus: wraps any python-can bus, drops, delays, duplicates, reorders, corrupts, forges frames.

``FaultBus`` is a ``can.BusABC`` backend in the python-can manner: it
implements ``send`` and ``_recv_internal`` and delegates the rest (filters,
shutdown) to the bus it wraps, so any code written for a python-can bus runs
unchanged on top of it. Every decision comes from a seeded RNG per fault item
(``random.Random("<seed>:<item>:<kind>")``), so the same spec, seed and frame
sequence inject exactly the same faults.

Faults act on the frames this bus *sends* (the host's frames to the
firmware); forged frames (``masq``, ``flood``) go on the wire from a second,
"rogue" bus when one is given, so every other node — the firmware, and the
host itself for forged firmware IDs — receives them as from a real
masquerading or babbling node.

``FaultLayer`` is the injector as a layer of the HIL loop's transport
(``twmr.wire.transport``): it wraps the raw SocketCAN fast path as well as any
python-can bus, and acts in both directions. The host's frames go through a
``FaultBus`` on their way to the wire; the firmware's TorqueCommand frames
go through a second one on their way from the wire to the host's actuator
(``drop[torque]``, ``burst[torque]``, ``delay[torque]``, ``corrupt[torque]``,
``dup[torque]``, ``reorder[torque]``), so the wire, the log and the
firmware oracle see what the firmware sent, and the host what the faults
left of it.

Time comes from ``clock`` (default ``time.monotonic``): the wall clock in
real time, or the simulator's clock in lockstep, where ``advance(t)``
releases every delayed frame and every flood frame due before ``t`` in time
order (PX4-style: time belongs to the simulator).

Nothing is lost silently: every frame handed to ``send`` gets a sequence
number, every action of the injector is an event (``events``, and a JSON
line each in ``events_path``), and every frame put on the wire goes to the
``log`` callback (the run's frame log). ``stats`` counts both.

The fault spec
--------------
A comma-separated list of items ``KIND[TARGETS]=ARGS@WHEN`` (see docs/faults.md)::

    drop=0.05                 drop each sensor frame with probability 0.05
    burst=10@2s               drop the next 10 sensor frames from t = 2 s
    burst=50ms@2s             drop every sensor frame sent in [2 s, 2.05 s)
    delay=2ms~1ms             delay each frame by 2 ms +- 1 ms (uniform)
    dup=0.01                  send a copy right after the frame
    reorder=0.01              swap the frame with the next one sent
    corrupt=0.01:2bits        flip 2 random bits (the E2E CRC then fails)
    corrupt=0.01:1bits:crc    flip 1 bit of bytes 1..7 and recompute the CRC (upstream corruption)
    masq=0.01[:repeat|skip|dataid]  a forged frame with the same ID from another node
    flood=500/s@3s-4s[:0x100] a babbling node: junk at 500 frames/s in [3 s, 4 s); beyond the bus's
                              capacity with a higher-priority ID its targets wait until it stops
    restart@5s[+50ms]         kill the firmware at 5 s, restart it after 50 ms (the runner does it)

TARGETS is ``[name+name...]`` of imu, wheel_left, wheel_right, sensors
(default: the three), command, clock, torque (the firmware's TorqueCommand
frames on their way to the host: every kind but flood; ``masq[torque]``
forges them on the wire), all (sensors, command and clock). Probabilistic items take an
optional window ``@T0-T1``. Times need a unit (s, ms, us).
"""

from __future__ import annotations

import heapq
import json
import math
import random
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can

from twmr.errors import HilError, UsageError
from twmr.wire import e2e as e2e
from twmr.wire import protocol as proto_mod
from twmr.wire.transport import Frame, Transport

KINDS = ("drop", "burst", "delay", "dup", "reorder", "corrupt", "masq", "flood", "restart")
#: Kinds that act on the firmware's frames on their way to the host (``masq`` forges them on the wire instead).
INBOUND_KINDS = ("drop", "burst", "delay", "dup", "reorder", "corrupt")
TORQUE_KINDS = (*INBOUND_KINDS, "masq")
#: Target names of the spec and the arbitration IDs they stand for.
TARGETS: dict[str, tuple[int, ...]] = {
    "imu": (proto_mod.IMU_ID,),
    "wheel_left": (proto_mod.WHEEL_LEFT_ID,),
    "wheel_right": (proto_mod.WHEEL_RIGHT_ID,),
    "sensors": proto_mod.SENSOR_IDS,
    "command": (proto_mod.HOST_COMMAND_ID,),
    "clock": (proto_mod.SIM_CLOCK_ID,),
    "torque": (proto_mod.TORQUE_COMMAND_ID,),
    "all": (*proto_mod.SENSOR_IDS, proto_mod.HOST_COMMAND_ID, proto_mod.SIM_CLOCK_ID),
}
DEFAULT_TARGETS = proto_mod.SENSOR_IDS
#: Frames the firmware sends that a spec may target (inbound: on their way to the host), per profile.
FIRMWARE_SENT_TWMR = frozenset({proto_mod.TORQUE_COMMAND_ID})
MASQ_MODES = ("repeat", "skip", "dataid")
#: Bit time of a worst-case 8-byte standard frame (docs/protocol.md, "Bus load") at 1 Mbit/s.
FRAME_TIME_S = proto_mod.worst_case_frame_bits() / 1e6
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
_TIME_RE = re.compile(r"^(\d+(?:\.\d*)?|\.\d+)(s|ms|us)$")
_ITEM_RE = re.compile(r"^(?P<kind>[a-z]+)(?:\[(?P<targets>[^\]]*)\])?(?:=(?P<args>[^@]*))?(?:@(?P<when>.*))?$")


class FaultSpecError(UsageError):
    """A malformed fault specification (one line naming the item and what is wrong)."""


# ============================================================================ the spec ====
@dataclass(frozen=True)
class FaultItem:
    """One item of a fault spec, validated. Fields unused by its kind keep their defaults."""

    kind: str
    text: str
    targets: tuple[int, ...] = DEFAULT_TARGETS
    p: float = 0.0  #: probability per targeted frame (drop, dup, reorder, corrupt, masq)
    start_s: float = 0.0  #: active window (burst: its start; flood: its window)
    end_s: float = math.inf
    count: int | None = None  #: burst: frames to drop
    delay_s: float = 0.0
    jitter_s: float = 0.0
    bits: int = 1  #: corrupt: bits to flip
    recompute_crc: bool = False
    masq_mode: str | None = None  #: None: cycle through MASQ_MODES
    rate_hz: float = 0.0  #: flood
    flood_id: int = proto_mod.HOST_COMMAND_ID
    down_s: float = 0.0  #: restart: time the firmware stays dead

    def active(self, t_s: float) -> bool:
        """Whether the item's window contains ``t_s``."""
        return self.start_s <= t_s < self.end_s

    def __str__(self) -> str:
        return self.text


def _err(item: str, why: str) -> FaultSpecError:
    return FaultSpecError(f"fault spec item {item!r}: {why}")


def _duration(item: str, text: str, what: str) -> float:
    m = _TIME_RE.match(text.strip())
    if not m:
        raise _err(item, f"{what} {text!r} is not a time with a unit (e.g. 2ms, 1.5s, 200us)")
    return float(m.group(1)) * _UNITS[m.group(2)]


def _probability(item: str, text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise _err(item, f"{text!r} is not a probability") from None
    if not 0.0 <= p <= 1.0:
        raise _err(item, f"probability {p:g} is outside [0, 1]")
    return p


def _window(item: str, text: str) -> tuple[float, float]:
    if "-" not in text:
        raise _err(item, f"window {text!r} must be T0-T1 (e.g. 3s-4s) or T0- (open end)")
    a, b = text.split("-", 1)
    t0 = _duration(item, a, "window start")
    t1 = math.inf if b.strip() == "" else _duration(item, b, "window end")
    if not t1 > t0:
        raise _err(item, f"window {text!r} is empty")
    return t0, t1


@dataclass(frozen=True)
class TargetTable:
    """The target names a bus profile has: the IDs each stands for, the default, the firmware's own frames
    (acted on inbound) and the IDs without E2E (CANSimple: nothing to forge a valid-looking frame against)."""

    profile: str
    names: dict[str, tuple[int, ...]]
    default: tuple[int, ...]
    firmware_sent: frozenset[int]
    unprotected: frozenset[int] = frozenset()


TWMR_TARGETS = TargetTable("twmr", TARGETS, DEFAULT_TARGETS, FIRMWARE_SENT_TWMR)


def odrive_targets(left_node_id: int, right_node_id: int) -> TargetTable:
    """The odrive profile's targets: our IMU Sample (E2E) and the two axes' CANSimple frames (no E2E).

    ``encoder`` and ``heartbeat`` are the axes' cyclic frames (the simulated ODrives send them: outbound);
    ``set_input_torque`` the firmware's torque commands to both axes, on their way to the ODrives (inbound).
    """
    from twmr.wire import imuframe, odrive  # (imuframe loads imu.dbc: only on this profile)

    def both(cmd: int) -> tuple[int, ...]:
        return tuple(odrive.frame_id(n, cmd) for n in (left_node_id, right_node_id))

    imu, enc, hb = (imuframe.IMU_SAMPLE_ID,), both(odrive.GET_ENCODER_ESTIMATES), both(odrive.HEARTBEAT)
    torque = both(odrive.SET_INPUT_TORQUE)
    sensors = (*imu, *enc, *hb)
    names = {
        "imu": imu, "encoder": enc, "heartbeat": hb, "sensors": sensors,
        "command": (proto_mod.HOST_COMMAND_ID,), "clock": (proto_mod.SIM_CLOCK_ID,),
        "set_input_torque": torque, "all": (*sensors, proto_mod.HOST_COMMAND_ID, proto_mod.SIM_CLOCK_ID),
    }  # fmt: skip
    return TargetTable("odrive", names, sensors, frozenset(torque), frozenset((*enc, *hb, *torque)))


def targets_for(bus: Any | None) -> TargetTable:
    """The target table of a design's ``[bus]`` (``BusConfig``; None: the twmr profile)."""
    if bus is None or bus.profile == "twmr":
        return TWMR_TARGETS
    return odrive_targets(bus.left_node_id, bus.right_node_id)


def _targets(item: str, text: str | None, kind: str, table: TargetTable) -> tuple[int, ...]:
    if text is None:
        ids = list(table.default)
    else:
        ids = []
        for name in text.split("+"):
            name = name.strip()
            if name not in table.names:
                raise _err(item, f"unknown target {name!r} on the {table.profile} bus profile; "
                                 f"known: {', '.join(table.names)}")  # fmt: skip
            ids += [i for i in table.names[name] if i not in ids]
    if kind not in TORQUE_KINDS and table.firmware_sent & set(ids):
        name = next(n for n, v in table.names.items() if set(v) <= table.firmware_sent)
        raise _err(item, f"target {name!r} (frames the firmware sends) takes {', '.join(TORQUE_KINDS)}")
    if kind in ("masq", "flood") and table.unprotected & set(ids):
        raise _err(item, f"{kind} forges E2E frames; CANSimple frames have no E2E (a forged one is "
                         "undetectable by design, docs/faults.md)")  # fmt: skip
    if kind == "masq" and table.profile != "twmr" and table.firmware_sent & set(ids):
        raise _err(item, "masq of the firmware's frames is not built on this bus profile")
    return tuple(ids)


def _parse_item(item: str, table: TargetTable = TWMR_TARGETS) -> FaultItem:
    m = _ITEM_RE.match(item)
    if not m:
        raise _err(item, "expected KIND[TARGETS]=ARGS@WHEN, e.g. drop=0.05 or burst=10@2s")
    kind, args, when = m.group("kind"), m.group("args"), m.group("when")
    if kind not in KINDS:
        raise _err(item, f"unknown fault {kind!r}; known: {', '.join(KINDS)}")
    targets = _targets(item, m.group("targets"), kind, table)
    base: dict[str, Any] = {"kind": kind, "text": item, "targets": targets}
    if kind == "restart":
        if args is not None or m.group("targets") is not None:
            raise _err(item, "restart takes only a time: restart@5s or restart@5s+50ms")
        if not when:
            raise _err(item, "restart needs a time: restart@5s")
        at, _, down = when.partition("+")
        base["start_s"] = _duration(item, at, "restart time")
        base["down_s"] = _duration(item, down, "down time") if down else 0.0
        return FaultItem(**base)
    if args is None or args == "":
        raise _err(item, f"{kind} needs a value, e.g. {kind}={_EXAMPLES[kind]}")
    if kind == "burst":
        if not when:
            raise _err(item, "burst needs a start time: burst=10@2s or burst=50ms@2s")
        start = _duration(item, when, "burst start")
        if args.isdigit():
            n = int(args)
            if n < 1:
                raise _err(item, "a burst drops at least 1 frame")
            return FaultItem(**base, start_s=start, end_s=math.inf, count=n)
        dur = _duration(item, args, "burst length")
        if dur <= 0:
            raise _err(item, "burst length must be positive")
        return FaultItem(**base, start_s=start, end_s=start + dur)
    if kind == "flood":
        rate_text, _, id_text = args.partition(":")
        if when and ":" in when:  # flood=500/s@3s-4s:0x000 as well as flood=500/s:0x000@3s-4s
            when, _, id2 = when.partition(":")
            id_text = id_text or id2
        rm = re.match(r"^(\d+(?:\.\d*)?)(?:/s|hz)$", rate_text.strip())
        if not rm or float(rm.group(1)) <= 0:
            raise _err(item, f"flood rate {rate_text!r} must be frames per second, e.g. 500/s")
        flood_id = proto_mod.HOST_COMMAND_ID
        if id_text:
            try:
                flood_id = int(id_text, 0)
            except ValueError:
                raise _err(item, f"flood ID {id_text!r} is not a number (e.g. 0x100)") from None
            if not 0 <= flood_id <= 0x7FF:
                raise _err(item, f"flood ID 0x{flood_id:X} is not an 11-bit identifier")
        if not when:
            raise _err(item, "flood needs a window: flood=500/s@3s-4s")
        t0, t1 = _window(item, when)
        if math.isinf(t1):
            raise _err(item, "a flood window needs an end")
        return FaultItem(**base, rate_hz=float(rm.group(1)), flood_id=flood_id, start_s=t0, end_s=t1)
    # probabilistic and delay items: an optional window
    if when:
        base["start_s"], base["end_s"] = _window(item, when)
    if kind == "delay":
        d, _, j = args.partition("~")
        base["delay_s"] = _duration(item, d, "delay")
        base["jitter_s"] = _duration(item, j, "jitter") if j else 0.0
        return FaultItem(**base)
    p_text, *opts = args.split(":")
    base["p"] = _probability(item, p_text)
    if kind == "corrupt":
        for o in opts:
            if o == "crc":
                base["recompute_crc"] = True
            elif (bm := re.match(r"^(\d+)bits?$", o)) is not None:
                base["bits"] = int(bm.group(1))
            else:
                raise _err(item, f"corrupt option {o!r}: use Nbits and/or crc, e.g. corrupt=0.01:2bits:crc")
        limit = 56 if base.get("recompute_crc") else 64
        if not 1 <= base.setdefault("bits", 1) <= limit:
            raise _err(item, f"bits to flip must be 1..{limit} ({'bytes 1..7' if limit == 56 else 'the 8 bytes'})")
        return FaultItem(**base)
    if kind == "masq":
        if len(opts) > 1 or (opts and opts[0] not in MASQ_MODES):
            raise _err(item, f"masq mode must be one of {', '.join(MASQ_MODES)}")
        base["masq_mode"] = opts[0] if opts else None
        return FaultItem(**base)
    if opts:
        raise _err(item, f"{kind} takes only a probability")
    return FaultItem(**base)


_EXAMPLES = {
    "drop": "0.05", "burst": "10@2s", "delay": "2ms~1ms", "dup": "0.01", "reorder": "0.01",
    "corrupt": "0.01:2bits", "masq": "0.01", "flood": "500/s@3s-4s",
}  # fmt: skip


@dataclass(frozen=True)
class FaultSpec:
    """A parsed, validated fault spec: ``FaultSpec.parse("drop=0.05,burst=10@2s")``."""

    items: tuple[FaultItem, ...]
    #: The bus profile's targets it was parsed against.
    table: TargetTable = TWMR_TARGETS

    @property
    def inbound_ids(self) -> frozenset[int]:
        """The firmware's frames its items may act on inbound (on their way to the host or the drives)."""
        return self.table.firmware_sent

    @classmethod
    def parse(cls, text: str, table: TargetTable = TWMR_TARGETS) -> FaultSpec:
        """Parse ``text`` against a profile's targets (``targets_for``); raise ``FaultSpecError`` (one line)
        naming the first bad item."""
        if not text or not text.strip():
            raise FaultSpecError("empty fault spec: give items like drop=0.05,burst=10@2s")
        items = []
        for raw in text.split(","):
            item = raw.strip()
            if not item:
                raise FaultSpecError(f"fault spec {text!r} has an empty item (two commas?)")
            items.append(_parse_item(item, table))
        return cls(tuple(items), table)

    def __str__(self) -> str:
        return ",".join(i.text for i in self.items)

    @property
    def restarts(self) -> list[tuple[float, float]]:
        """(time, down time) of every ``restart`` item, sorted."""
        return sorted((i.start_s, i.down_s) for i in self.items if i.kind == "restart")

    def of(self, kind: str) -> list[FaultItem]:
        """The items of one kind."""
        return [i for i in self.items if i.kind == kind]


# =========================================================================== the bus ====
@dataclass
class FaultStats:
    """Counts of everything the injector did; ``submitted`` = ``released_own + dropped + unreleased`` always."""

    submitted: int = 0  #: frames handed to send()
    released: int = 0  #: frames put on the wire (own, copies and forged)
    released_own: int = 0  #: submitted frames that reached the wire (first copy)
    dropped: int = 0  #: random drops and bursts
    burst_dropped: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0  #: frames with flipped bits (one or more corrupt items)
    corrupted_valid: int = 0  #: corrupted frames that still pass E2E (CRC8 collision or a recomputed CRC)
    masqueraded: int = 0
    flooded: int = 0
    starved: int = 0  #: frames held back by a flood that won every arbitration
    unreleased: int = 0  #: still queued when the bus shut down
    received: int = 0

    @property
    def injected(self) -> int:
        """Frames the injector dropped, altered or added."""
        return (self.dropped + self.delayed + self.duplicated + self.reordered + self.corrupted
                + self.masqueraded + self.flooded + self.starved)  # fmt: skip

    @property
    def invalid_on_wire(self) -> int:
        """Injected frames that carry an E2E error by construction (must all be rejected)."""
        return self.duplicated + self.corrupted - self.corrupted_valid + self.masqueraded + self.flooded

    def to_dict(self) -> dict[str, int]:
        d = dict(self.__dict__)
        d["injected"] = self.injected
        d["invalid_on_wire"] = self.invalid_on_wire
        return d


@dataclass
class FaultEvent:
    """One action of the injector: what it did to which frame, when (s, on the bus's clock)."""

    t_s: float
    kind: str
    arbitration_id: int
    seq: int | None  #: sequence number of the submitted frame (None for forged frames)
    data_in: str = ""
    data_out: str = ""
    detail: dict[str, object] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        return {"t": round(self.t_s, 9), "kind": self.kind, "id": f"0x{self.arbitration_id:03X}", "seq": self.seq,
                "in": self.data_in, "out": self.data_out, **self.detail}  # fmt: skip


@dataclass
class WireFrame:
    """A frame the injector put on the wire: when, what, and where it came from."""

    t_s: float
    msg: can.Message
    seq: int | None  #: the submitted frame it carries (None: forged)
    origin: str  #: "own", "copy" (duplicate), "masq:<mode>", "flood"
    valid: bool  #: passes the E2E check of its ID (and was sent as its successor where that is known)
    corrupted: bool = False  #: an own frame whose bits the injector flipped


@dataclass(order=True)
class _Queued:
    t_s: float
    order: int
    msg: can.Message = field(compare=False)
    seq: int | None = field(compare=False)
    origin: str = field(compare=False)
    forge: Callable[[], bytes] | None = field(compare=False, default=None)


def _copy(msg: can.Message, data: bytes | None = None) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data) if data is None else data,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        dlc=msg.dlc if data is None else len(data),
        is_rx=False,
        channel=msg.channel,
    )


class FaultBus(can.BusABC):
    """Wrap ``bus`` and inject the faults of ``spec`` into what is sent through it (see the module docstring).

    Parameters
    ----------
    bus : any python-can bus; shut down with this one.
    spec : a ``FaultSpec`` or its text.
    seed : seeds every fault item's RNG.
    clock : the time source in seconds (default ``time.monotonic``; the simulator's clock in lockstep).
    rogue : a second bus on the same channel for forged frames (masq, flood); default: ``bus``.
    log : called with every frame put on the wire (e.g. a ``can.Logger``'s ``on_message_received``).
    events_path : JSON-lines file of every injector action.
    """

    def __init__(
        self,
        bus: can.BusABC,
        spec: FaultSpec | str,
        *,
        seed: int = 0,
        clock: Callable[[], float] | None = None,
        rogue: can.BusABC | None = None,
        log: Callable[[can.Message], None] | None = None,
        events_path: Path | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: object,
    ) -> None:
        self.inner = bus
        self.spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
        self.seed = seed
        self.clock = clock or time.monotonic
        self.rogue = rogue
        self._log = log
        self.stats = FaultStats()
        self.events: list[FaultEvent] = []
        self.wire: list[WireFrame] = []
        self._events_file: IO[str] | None = events_path.open("w") if events_path is not None else None
        self._rng = [random.Random(f"{seed}:{i}:{it.kind}") for i, it in enumerate(self.spec.items)]
        self._queue: list[_Queued] = []
        self._order = 0
        self._seq = 0
        self._held: list[_Queued] = []  # reorder: waiting for the next frame
        self._burst_left = {i: it.count for i, it in enumerate(self.spec.items) if it.kind == "burst"}
        self._masq_cycle = dict.fromkeys(range(len(self.spec.items)), 0)
        self._flood_next = {i: it.start_s for i, it in enumerate(self.spec.items) if it.kind == "flood"}
        self._ref: dict[int, int] = {}  # last E2E-valid counter on the wire, per ID: the receivers' reference
        self._corrupted_seqs: set[int] = set()
        #: IDs of masq items that this bus receives rather than sends (forged firmware frames).
        self._rx_masq = [i for i, it in enumerate(self.spec.items) if it.kind == "masq"]
        self._of_id: dict[int, tuple[tuple[int, FaultItem], ...]] = {}  # _items_of's cache
        self._seeds = {fid: e2e.data_id_seed(did) for fid, did in _data_ids().items()}
        self.channel_info = f"faults({self.spec}) on {bus.channel_info}"
        super().__init__(channel=getattr(bus, "channel", "") or "", can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------- BusABC backend ----
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Pass ``msg`` through the faults; what is due now goes on the wire before returning."""
        now = self.clock()
        self._pump(now, inclusive=True)
        self._submit(msg, now)
        self._pump(now, inclusive=True)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        now = self.clock()
        self._pump(now, inclusive=True)
        nxt = self._next_due()
        if nxt is not None and self.clock is time.monotonic:
            wait = max(0.0, nxt - now)
            timeout = wait if timeout is None else min(timeout, wait)
        msg = self.inner.recv(timeout=timeout)
        if msg is not None:
            self.stats.received += 1
            self._note_ref(msg)
            # A rogue node answers frames it hears with forgeries of the same ID (e.g. TorqueCommand).
            for i in self._rx_masq:
                it = self.spec.items[i]
                if self._targeted(it, msg, now) and self._rng[i].random() < it.p:
                    self._masquerade(i, it, msg.arbitration_id, now)
            self._pump(now, inclusive=True)
        return msg, True  # the inner bus applied the filters (kernel or software)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self.inner.set_filters(filters)

    def shutdown(self) -> None:
        """Log every frame still queued as unreleased, then shut the wrapped (and rogue) bus down."""
        if getattr(self, "_is_shutdown", True):
            return
        for q in sorted(self._queue) + self._held:
            if q.seq is not None and q.origin == "own":
                self.stats.unreleased += 1
            self._event("unreleased", q.msg, q.seq, data_in=bytes(q.msg.data), detail={"due": q.t_s})
        self._queue.clear()
        self._held.clear()
        if self._events_file is not None:
            self._events_file.close()
            self._events_file = None
        super().shutdown()
        self.inner.shutdown()
        if self.rogue is not None and self.rogue is not self.inner:
            self.rogue.shutdown()

    # ---------------------------------------------------------------- lockstep API ----
    def advance(self, t_s: float) -> list[WireFrame]:
        """Put on the wire everything due before ``t_s`` (flood frames included); return what went out."""
        start = len(self.wire)
        self._pump(t_s, inclusive=False)
        return self.wire[start:]

    def drain_wire(self) -> list[WireFrame]:
        """The wire frames since the last call (for a runner that checks each one)."""
        out, self.wire = self.wire, []
        return out

    def receiver_reset(self, ids: tuple[int, ...] = TARGETS["all"]) -> None:
        """The receiver restarted (its counter references are gone): forget ours for ``ids``."""
        for i in ids:
            self._ref.pop(i, None)

    @property
    def pending(self) -> int:
        """Frames queued for later (delayed, held for reordering)."""
        return len(self._queue) + len(self._held)

    # ------------------------------------------------------------------- internals ----
    def _event(self, kind: str, msg: can.Message, seq: int | None, *, data_in: bytes = b"", data_out: bytes = b"",
               detail: dict[str, object] | None = None, t_s: float | None = None) -> None:  # fmt: skip
        ev = FaultEvent(self.clock() if t_s is None else t_s, kind, msg.arbitration_id, seq, data_in.hex(),
                        data_out.hex(), detail or {})  # fmt: skip
        self.events.append(ev)
        if self._events_file is not None:
            self._events_file.write(json.dumps(ev.to_dict()) + "\n")

    def _push(self, t_s: float, msg: can.Message, seq: int | None, origin: str,
              forge: Callable[[], bytes] | None = None) -> _Queued:  # fmt: skip
        self._order += 1
        q = _Queued(t_s, self._order, msg, seq, origin, forge)
        heapq.heappush(self._queue, q)
        return q

    def _next_due(self) -> float | None:
        times = [q.t_s for q in self._queue]
        times += [t for i, t in self._flood_next.items() if t < self.spec.items[i].end_s]
        return min(times) if times else None

    def _items_of(self, arbitration_id: int) -> tuple[tuple[int, FaultItem], ...]:
        """(index, item) of the items whose targets hold ``arbitration_id``, in spec order: every rule of
        ``_submit`` looks at its item's targets first, so it need not see the others (a frame's cost)."""
        got = self._of_id.get(arbitration_id)
        if got is None:
            got = self._of_id[arbitration_id] = tuple(
                (i, it) for i, it in enumerate(self.spec.items) if arbitration_id in it.targets
            )
        return got

    def _targeted(self, it: FaultItem, msg: can.Message, now: float) -> bool:
        return msg.arbitration_id in it.targets and not msg.is_extended_id and it.active(now)

    def _submit(self, msg: can.Message, now: float) -> None:
        seq = self._seq
        self._seq += 1
        self.stats.submitted += 1
        data = bytes(msg.data)
        items = self._items_of(msg.arbitration_id)
        # 1. losses: bursts, then random drops
        for i, it in items:
            if it.kind == "burst" and msg.arbitration_id in it.targets and now >= it.start_s:
                if it.count is not None:
                    left = self._burst_left[i] or 0
                    if left > 0:
                        self._burst_left[i] = left - 1
                        return self._drop(msg, seq, data, "burst", {"left": left - 1})
                elif now < it.end_s:
                    return self._drop(msg, seq, data, "burst", {"until": it.end_s})
            elif it.kind == "drop" and self._targeted(it, msg, now) and self._rng[i].random() < it.p:
                return self._drop(msg, seq, data, "drop", {})
        # 2. corruption
        out = data
        for i, it in items:
            if it.kind == "corrupt" and self._targeted(it, msg, now) and out and self._rng[i].random() < it.p:
                out = self._corrupt(it, self._rng[i], msg, seq, out)
        sent = _copy(msg, out) if out != data else _copy(msg)
        # 3. timing: delay, starvation by a flood, reordering
        t_rel = now
        for i, it in items:
            if it.kind == "delay" and self._targeted(it, msg, now):
                d = it.delay_s + (self._rng[i].uniform(-it.jitter_s, it.jitter_s) if it.jitter_s > 0 else 0.0)
                d = max(0.0, d)
                if d > 0:
                    t_rel += d
                    self.stats.delayed += 1
                    self._event("delay", msg, seq, data_in=data, detail={"delay_s": d, "due": t_rel})
        for _, it in items:
            if (it.kind == "flood" and it.active(t_rel) and it.flood_id < msg.arbitration_id
                    and msg.arbitration_id in it.targets and it.rate_hz * FRAME_TIME_S >= 1.0):  # fmt: skip
                # The babbler wins every arbitration: nothing else gets on the bus until it stops. Only
                # the item's targets wait (default: the sensors; not the SimClock, which stands for the
                # firmware's own timer and keeps ticking unless the spec says flood[all]).
                self.stats.starved += 1
                self._event("starve", msg, seq, data_in=data, detail={"due": it.end_s})
                t_rel = it.end_s
        q = self._push(t_rel, sent, seq, "own")
        if out != data:
            self.stats.corrupted += 1  # frames, not flips: two corrupt items may hit one frame
            self._corrupted_seqs.add(seq)
        for i, it in items:
            if it.kind == "dup" and self._targeted(it, msg, now) and self._rng[i].random() < it.p:
                self.stats.duplicated += 1
                self._event("dup", msg, seq, data_in=out)
                self._push(t_rel, _copy(sent), seq, "copy")
            elif it.kind == "masq" and self._targeted(it, msg, now) and self._rng[i].random() < it.p:
                self._masquerade(i, it, msg.arbitration_id, t_rel)
        # Frames held back for reordering go out right after this one.
        for h in self._held:
            self._order += 1
            h.t_s, h.order = max(h.t_s, t_rel), self._order
            heapq.heappush(self._queue, h)
        self._held.clear()
        for i, it in items:
            if it.kind == "reorder" and self._targeted(it, msg, now) and self._rng[i].random() < it.p:
                self._queue.remove(q)
                heapq.heapify(self._queue)
                self._held.append(q)
                self.stats.reordered += 1
                self._event("reorder", msg, seq, data_in=out)
                break

    def _drop(self, msg: can.Message, seq: int, data: bytes, kind: str, detail: dict[str, object]) -> None:
        self.stats.dropped += 1
        if kind == "burst":
            self.stats.burst_dropped += 1
        self._event(kind, msg, seq, data_in=data, detail=detail)

    def _corrupt(self, it: FaultItem, rng: random.Random, msg: can.Message, seq: int, data: bytes) -> bytes:
        lo = 8 if it.recompute_crc else 0
        bits = sorted(rng.sample(range(lo, 8 * len(data)), min(it.bits, 8 * len(data) - lo)))
        b = bytearray(data)
        for bit in bits:
            b[bit // 8] ^= 1 << (bit % 8)
        seed = self._seeds.get(msg.arbitration_id)
        if it.recompute_crc and seed is not None:
            b[0] = e2e.crc8_update(seed, b[1:])
        out = bytes(b)
        self._event("corrupt", msg, seq, data_in=data, data_out=out, detail={"bits": bits, "crc": it.recompute_crc})
        return out

    def _masquerade(self, index: int, it: FaultItem, fid: int, t_s: float) -> None:
        rng = self._rng[index]
        mode = it.masq_mode
        if mode is None:
            mode = MASQ_MODES[self._masq_cycle[index] % len(MASQ_MODES)]
            self._masq_cycle[index] += 1
        payload = bytes(rng.getrandbits(8) for _ in range(7))
        skip = rng.randrange(e2e.MAX_DELTA_COUNTER + 1, e2e.COUNTER_MODULUS)  # beyond the receive window
        other = rng.choice([f for f in self._seeds if f != fid])

        def forge() -> bytes:
            # Built when it goes on the wire, against the receivers' reference at that moment, so that
            # it is invalid by construction: a replayed counter, a counter beyond the receive window,
            # or the successor's counter under another message's data ID.
            ref = self._ref.get(fid)
            m = mode if ref is not None else "dataid"
            b = bytearray(8)
            b[1:] = payload
            if m == "repeat":
                counter = ref
            elif m == "skip":
                counter = (ref + skip) % e2e.COUNTER_MODULUS  # type: ignore[operator]
            else:
                counter = 0 if ref is None else (ref + 1) % e2e.COUNTER_MODULUS
            b[1] = (b[1] & 0xF0) | int(counter)  # type: ignore[arg-type]
            b[0] = e2e.crc8_update(self._seeds[other if m == "dataid" else fid], b[1:])
            return bytes(b)

        forged = can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False, is_rx=False)
        self.stats.masqueraded += 1
        self._push(t_s, forged, None, f"masq:{mode}", forge)

    def _flood_until(self, t_s: float, inclusive: bool) -> None:
        for i, nxt in list(self._flood_next.items()):
            it = self.spec.items[i]
            rng = self._rng[i]
            period = 1.0 / it.rate_hz
            k = round((nxt - it.start_s) * it.rate_hz)
            while nxt < it.end_s and (nxt <= t_s if inclusive else nxt < t_s):
                b = bytearray(rng.getrandbits(8) for _ in range(8))
                seed = self._seeds.get(it.flood_id)
                if seed is not None and (b[1] & 0xF) != e2e.COUNTER_INVALID and b[0] == e2e.crc8_update(seed, b[1:]):
                    b[0] ^= 0x01  # junk by construction: never a valid frame of that ID
                msg = can.Message(arbitration_id=it.flood_id, data=bytes(b), is_extended_id=False, is_rx=False)
                self.stats.flooded += 1
                self._push(nxt, msg, None, "flood")
                k += 1
                nxt = it.start_s + k * period
            self._flood_next[i] = nxt

    def _pump(self, t_s: float, *, inclusive: bool) -> None:
        if self._flood_next:
            self._flood_until(t_s, inclusive)
        q = self._queue
        while q and (q[0].t_s <= t_s if inclusive else q[0].t_s < t_s):
            item = heapq.heappop(q)
            self._release(item)

    def _release(self, q: _Queued) -> None:
        msg = q.msg
        if q.forge is not None:
            msg.data = bytearray(q.forge())
            msg.dlc = 8
        msg.timestamp = q.t_s
        bus = self.rogue if (q.origin.startswith("masq") or q.origin == "flood") and self.rogue is not None else None
        valid = self._valid(msg)
        try:
            (bus or self.inner).send(msg)
        except can.CanError as exc:
            self._event("send_failed", msg, q.seq, data_in=bytes(msg.data), detail={"error": str(exc)}, t_s=q.t_s)
            raise
        self._note_ref(msg)
        self.stats.released += 1
        if q.origin == "own":
            self.stats.released_own += 1
        if q.origin != "own" or q.seq is None:
            self._event(q.origin.split(":")[0], msg, q.seq, data_out=bytes(msg.data), t_s=q.t_s,
                        detail={"mode": q.origin.split(":")[1]} if ":" in q.origin else {})  # fmt: skip
        corrupted = q.origin == "own" and q.seq in self._corrupted_seqs
        if corrupted:
            self._corrupted_seqs.discard(q.seq)
            if valid:  # a CRC8 collision, or a recomputed CRC: E2E cannot see it
                self.stats.corrupted_valid += 1
                self._event("corrupt_valid", msg, q.seq, data_out=bytes(msg.data), t_s=q.t_s)
        if self._log is not None:
            self._log(msg)
        self.wire.append(WireFrame(q.t_s, msg, q.seq, q.origin, valid, corrupted))

    def _valid(self, msg: can.Message) -> bool:
        """Whether a receiver with our reference would accept ``msg`` at the E2E layer (CRC and counter)."""
        seed = self._seeds.get(msg.arbitration_id)
        data = bytes(msg.data)
        if seed is None or msg.is_extended_id or len(data) != 8:
            return False
        c = data[1] & 0xF
        if c == e2e.COUNTER_INVALID or data[0] != e2e.crc8_frame(seed, data):
            return False
        return e2e.check_counter(self._ref.get(msg.arbitration_id), c).accepted

    def _note_ref(self, msg: can.Message) -> None:
        """Track the receivers' counter reference: the counter of the last CRC-valid frame of each ID."""
        seed = self._seeds.get(msg.arbitration_id)
        data = bytes(msg.data)
        if seed is None or msg.is_extended_id or len(data) != 8:
            return
        c = data[1] & 0xF
        if c != e2e.COUNTER_INVALID and data[0] == e2e.crc8_frame(seed, data):
            self._ref[msg.arbitration_id] = c


def _data_ids() -> dict[int, int]:
    codec = proto_mod.protocol()
    return {codec.messages[name].frame_id: did for name, did in codec.data_ids.items()}


# ===================================================================== the layer ====
class _TransportBus(can.BusABC):
    """A ``twmr.wire.transport.Transport`` seen as a python-can bus (what a ``FaultBus`` wraps)."""

    def __init__(self, transport: Transport, stamp: Callable[[float], None], *, after: Transport | None = None) -> None:
        self.transport = transport
        self._stamp = stamp
        self._after = after  # a forger: its frame goes on the wire after what ``after`` (the loop's) holds, and at once
        self.channel_info = type(transport).__name__
        super().__init__(channel="")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._stamp(msg.timestamp)
        if self._after is not None:
            self._after.flush()
        self.transport.send(msg.arbitration_id, bytes(msg.data))
        if self._after is not None:
            self.transport.flush()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        f = self.transport.recv(0.0 if timeout is None else timeout)
        if f is None:
            return None, True
        ext = f.arbitration_id < 0
        return can.Message(arbitration_id=0 if ext else f.arbitration_id, data=f.data, is_extended_id=ext,
                           timestamp=f.timestamp, is_rx=True), True  # fmt: skip

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        if filters:
            self.transport.receive_only([int(f["can_id"]) for f in filters])

    def shutdown(self) -> None:
        super().shutdown()
        self.transport.close()


class _Sink(can.BusABC):
    """Where the inbound injector releases the frames the host receives (they are read from its wire)."""

    def __init__(self) -> None:
        self.channel_info = "host"
        super().__init__(channel="")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, True


def _frame(w: WireFrame) -> Frame:
    m = w.msg
    return Frame(m.arbitration_id, bytes(m.data), w.t_s, w.origin, w.valid, w.corrupted, m.is_extended_id,
                 m.is_remote_frame)  # fmt: skip


class FaultLayer(Transport):
    """The fault injector as a layer on any transport (the raw SocketCAN path or python-can), both directions.

    Parameters
    ----------
    inner : the transport it wraps (closed with this one); its log records the wire.
    spec, seed : the faults and the seed of their RNGs (``FaultSpec``).
    clock : the time source (the simulator's clock in lockstep).
    rogue : a second transport on the same channel for forged frames (masq, flood): other nodes, the host
        included, receive them as from another node. Default: ``inner``.
    events_path : JSON lines of every injector action (both directions).

    ``bus`` is the outbound ``FaultBus`` (stats, events, ``advance``, ``drain_wire``), ``inbound_bus`` the
    one that acts on TorqueCommand frames on their way to the host (None when the spec has no such item).
    """

    def __init__(self, inner: Transport, spec: FaultSpec | str, *, seed: int = 0, clock: Callable[[], float],
                 rogue: Transport | None = None, events_path: Path | None = None) -> None:  # fmt: skip
        super().__init__(inner.log)
        self.inner = inner
        self.late_filters = inner.late_filters
        self.spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
        self.clock = clock
        self._t_stamp = 0.0
        self.rogue = rogue
        inner.clock = self._stamp_now
        if rogue is not None:
            rogue.clock = self._stamp_now
        self._events_file: IO[str] | None = events_path.open("w") if events_path is not None else None
        forger = _TransportBus(rogue, self._set_stamp, after=inner) if rogue is not None else None
        self.bus = FaultBus(_TransportBus(inner, self._set_stamp), self.spec, seed=seed, clock=clock, rogue=forger)
        tid = proto_mod.TORQUE_COMMAND_ID
        inbound_ids = self.spec.inbound_ids
        items = tuple(i for i in self.spec.items if i.kind in INBOUND_KINDS and inbound_ids & set(i.targets))
        self._rx_now = 0.0
        self.inbound_bus = (FaultBus(_Sink(), FaultSpec(items, self.spec.table), seed=seed,
                                     clock=lambda: self._rx_now)
                            if items else None)  # fmt: skip
        # The fast path: frames of IDs no outbound item can touch skip python-can entirely (and receiving
        # does too unless a rogue node answers firmware frames), with the same accounting.
        fw_ids = {tid, proto_mod.FW_STATUS_ID, proto_mod.FW_TELEMETRY_ID, proto_mod.FW_REJECTS_ID}
        self._touched = {i for it in self.spec.items if it.kind != "restart" for i in it.targets}
        self._rx_slow = any(it.kind == "masq" and fw_ids & set(it.targets) for it in self.spec.items)
        self._has_flood = any(it.kind == "flood" for it in self.spec.items)
        self._wire: list[Frame] = []

    def _set_stamp(self, t_s: float) -> None:
        self._t_stamp = t_s

    def _stamp_now(self) -> float:
        return self._t_stamp

    # ------------------------------------------------------------------ Transport ----
    def _collect(self) -> None:
        if self.bus.wire:
            self._wire += [_frame(w) for w in self.bus.drain_wire()]

    def send(self, arbitration_id: int, data: bytes) -> None:
        now = self.clock()
        self._t_stamp = now
        bus = self.bus
        if arbitration_id not in self._touched and not bus.pending and not self._has_flood:
            bus._seq += 1
            st = bus.stats
            st.submitted += 1
            st.released += 1
            st.released_own += 1
            self.inner.send(arbitration_id, data)
            self._wire.append(Frame(arbitration_id, data, now))
            return
        try:
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, timestamp=now))
        except can.CanError as exc:
            raise HilError(f"CAN send of 0x{arbitration_id:03X} failed: {exc}") from exc
        self._collect()

    def recv(self, timeout_s: float) -> Frame | None:
        self._t_stamp = self.clock()
        if not self._rx_slow:
            f = self.inner.recv(timeout_s)
            if f is not None:
                self.bus.stats.received += 1
            return f
        msg = self.bus.recv(timeout=timeout_s)
        self._collect()
        if msg is None:
            return None
        fid = -1 if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame else msg.arbitration_id
        return Frame(fid, bytes(msg.data), self.clock())

    def receive_only(self, ids: Iterable[int]) -> None:
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])

    def drain_wire(self) -> list[Frame]:
        self.inner.flush()
        self.inner.wire.clear()
        if self.rogue is not None:
            self.rogue.wire.clear()
        self._collect()
        out, self._wire = self._wire, []
        return out

    def advance(self, t_s: float) -> None:
        self.bus.advance(t_s)
        self._collect()
        self.inner.flush()

    def flush(self) -> None:
        self.inner.flush()

    def inbound(self, frame: Frame) -> list[Frame]:
        ib = self.inbound_bus
        if ib is None or frame.arbitration_id not in self.spec.inbound_ids:
            return [frame]
        self._rx_now = frame.timestamp
        ib.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False,
                            timestamp=frame.timestamp))  # fmt: skip
        return [_frame(w) for w in ib.drain_wire()]

    def inbound_due(self, t_s: float | None = None) -> list[Frame]:
        """Delayed or reordered firmware frames released before ``t_s`` (the end of the period)."""
        ib = self.inbound_bus
        if ib is None:
            return []
        if t_s is not None:
            ib.advance(t_s)
        return [_frame(w) for w in ib.drain_wire()]

    def receiver_reset(self) -> None:
        """The firmware restarted: its counter references are gone."""
        self.bus.receiver_reset()

    def stats(self) -> dict[str, object]:
        """The injector's counts: outbound (host frames), ``torque`` (inbound) when it acts there; ``injected``
        counts both directions."""
        d: dict[str, object] = dict(self.bus.stats.to_dict())
        if self.inbound_bus is not None:
            inbound = self.inbound_bus.stats
            d["torque"] = inbound.to_dict()
            d["injected"] = self.bus.stats.injected + inbound.injected  # both directions
        return d

    def events(self) -> list[FaultEvent]:
        return [*self.bus.events, *(self.inbound_bus.events if self.inbound_bus is not None else [])]

    def close(self) -> None:
        for b in (self.inbound_bus, self.bus):
            if b is not None:
                b.shutdown()
        if self._events_file is not None:
            for ev in sorted(self.events(), key=lambda e: e.t_s):
                self._events_file.write(json.dumps(ev.to_dict()) + "\n")
            self._events_file.close()
            self._events_file = None
