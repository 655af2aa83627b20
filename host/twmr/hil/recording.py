"""MCAP recordings of HIL runs (the ``mcap`` library) that Foxglove and PlotJuggler open, and reading them back.

A ``Recorder`` is opened with the run's metadata and fed by a few hooks in
the HIL loop: ``frame`` for every CAN frame (both directions; usually
through ``frame_log``, a ``FrameLog`` that also tells the recorder),
``step`` once per control step, ``event`` for mismatches, deadline misses,
errors. It fans out to an MCAP file (written at ``close``: like the frame
log, nothing is encoded inside the loop, a record costs a list append) and,
optionally, to a live Foxglove WebSocket view (``twmr.hil.liveview``), which
drops data rather than delay the loop.

The file is written by foxglove-sdk's MCAP writer and read with the
``mcap`` library (``info``, ``iter_json``, ``read_frames``, ``read_sim``).

Channels (every one JSON-encoded with a ``jsonschema`` schema, which
Foxglove and PlotJuggler both read):

==================  =====================  ==========================================================
topic               schema                 content
==================  =====================  ==========================================================
/can/frames         twmr.CanFrame          every raw frame: id, name, dlc, data bytes, tx/rx, bus time
/can/<Message>      twmr.can.<Message>     the DBC signals of each decoded frame (physical units)
/hil/state          twmr.PlantState        the plant state x at each step
/hil/reference      twmr.PlantState        the reference of each state at each step
/hil/torque         twmr.Torque            the twin's and the firmware's torques (N*m)
/hil/sliding        twmr.Sliding           the twin's sliding variables s1, s2 (and the firmware's, from
                                           FwTelemetry, when the run receives telemetry)
/hil/mode           twmr.Mode              the firmware mode and fault from each FwStatus frame, and the
                                           host's mode requests
/hil/events         foxglove.Log           mismatches, mode changes, faults, rejections, misses, errors
==================  =====================  ==========================================================

Time: a message's MCAP ``log_time`` is on the run's simulated timeline,
anchored at the wall-clock start of the run (lockstep time belongs to the
simulator; in realtime the two agree). A frame is stamped with the time of
the step it belongs to; its bus timestamp (wall clock) is its ``bus_time``
field. A recording converted from a
frame log (``convert``) has no simulated time and uses bus time throughout.
The run's metadata is the MCAP metadata record ``twmr.run``; the run's
summary (steps, mismatches, frame counts) is ``twmr.result``.
"""

from __future__ import annotations

import heapq
import json
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from twmr import __version__
from twmr.errors import UsageError
from twmr.sim.continuous import SimResult
from twmr.sim.plant import STATE_NAMES
from twmr.wire import protocol as proto_mod
from twmr.wire.transport import FrameLog

#: Topic names (one truth: the layout, the live view and the readers use these).
TOPIC_FRAMES = "/can/frames"


def can_topic(message: str) -> str:
    """The topic of a DBC message's decoded signals, ``/can/<Message>``."""
    return f"/can/{message}"


TOPIC_STATE = "/hil/state"
TOPIC_REFERENCE = "/hil/reference"
TOPIC_TORQUE = "/hil/torque"
TOPIC_SLIDING = "/hil/sliding"
TOPIC_MODE = "/hil/mode"
TOPIC_EVENTS = "/hil/events"
METADATA_RUN = "twmr.run"
METADATA_RESULT = "twmr.result"
#: Units of the plant-state fields, in STATE_NAMES order.
STATE_FIELDS = ("tilt_rad", "tilt_rate_rad_s", "position_m", "velocity_m_s", "yaw_rad", "yaw_rate_rad_s")

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
#: foxglove.Log as Foxglove publishes it (foxglove-sdk schemas/jsonschema/Log.json; its required core fields).
FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": name, "const": i, "description": f"{name.capitalize()} log level"}
                for i, name in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
LOG_LEVEL = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
#: The level of each event kind the loop or the recorder emits (anything else is INFO).
EVENT_LEVEL = {
    "mismatch": "ERROR",
    "fault": "ERROR",
    "error": "FATAL",
    "rejection": "WARNING",
    "deadline_miss": "WARNING",
    "undecodable": "WARNING",
    "mode": "INFO",
    "request": "INFO",
}


def _num(desc: str) -> dict[str, str]:
    return {"type": "number", "description": desc}


def _obj(title: str, desc: str, props: Mapping[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": desc, "type": "object", "properties": dict(props), "required": list(props)}


_T_S = _num("simulated time of the step (s)")
CAN_FRAME_SCHEMA = _obj(
    "twmr.CanFrame",
    "One classic CAN data frame as the HIL host saw it (Foxglove has no CAN schema; this one is twmr's, "
    "documented in twmr.hil.recording)",
    {
        "bus_time": {**_TIME, "description": "bus timestamp of the frame (wall clock, Unix epoch)"},
        "id": {"type": "integer", "minimum": 0, "description": "arbitration ID (11-bit standard)"},
        "name": {"type": "string", "description": "DBC message name, or the hex ID of an unknown frame"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 8, "description": "data length"},
        "data": {
            "type": "array",
            "items": {"type": "integer", "minimum": 0, "maximum": 255},
            "description": "payload bytes",
        },
        "direction": {"type": "string", "enum": ["tx", "rx"], "description": "tx: sent by the host, rx: received"},
    },
)
STATE_SCHEMA = _obj(
    "twmr.PlantState",
    "The six states of the simulated plant (SI units)",
    {"t_s": _T_S, **{f: _num(n.replace("_", " ")) for f, n in zip(STATE_FIELDS, STATE_NAMES, strict=True)}},
)
TORQUE_SCHEMA = _obj(
    "twmr.Torque",
    "Wheel torques of one step: the twin's (what the firmware must send) and the firmware's (received, held)",
    {
        "t_s": _T_S,
        "twin_left_nm": _num("twin, left (N*m)"),
        "twin_right_nm": _num("twin, right (N*m)"),
        "fw_left_nm": _num("firmware, left (N*m)"),
        "fw_right_nm": _num("firmware, right (N*m)"),
    },
)
SLIDING_SCHEMA = {
    **_obj(
        "twmr.Sliding",
        "The sliding variables s1, s2 (N*m*s) of the twin, and of the firmware when known",
        {"t_s": _T_S, "twin_s1": _num("twin s1"), "twin_s2": _num("twin s2")},
    ),
    "properties": {
        "t_s": _T_S,
        "twin_s1": _num("twin s1"),
        "twin_s2": _num("twin s2"),
        "fw_s1": _num("firmware s1 (FwTelemetry)"),
        "fw_s2": _num("firmware s2 (FwTelemetry)"),
    },
}
MODE_SCHEMA = _obj(
    "twmr.Mode",
    "The firmware's mode and fault (FwStatus), and the host's last mode request (HostCommand)",
    {
        "t_s": _T_S,
        "mode": {"type": "integer"},
        "mode_name": {"type": "string"},
        "fault": {"type": "integer"},
        "fault_name": {"type": "string"},
        "source": {"type": "string"},
    },
)
STEP_SCHEMAS = {
    TOPIC_STATE: STATE_SCHEMA,
    TOPIC_REFERENCE: STATE_SCHEMA,
    TOPIC_TORQUE: TORQUE_SCHEMA,
    TOPIC_SLIDING: SLIDING_SCHEMA,
}


def message_schemas(codec: proto_mod.TwmrProtocol) -> dict[str, dict[str, Any]]:
    """``/can/<Message>`` topic -> jsonschema of that DBC message's signals (physical values, units from the DBC)."""
    out = {}
    for name, msg in codec.messages.items():
        props: dict[str, Any] = {"bus_time": {**_TIME, "description": "bus timestamp (wall clock)"}}
        for sig in msg.signals:
            unit = f" ({sig.unit})" if sig.unit else ""
            props[sig.name] = _num(f"{sig.comment or sig.name}{unit}")
        out[can_topic(name)] = _obj(f"twmr.can.{name}", f"DBC message {name} (0x{msg.frame_id:03X}), decoded", props)
    return out


def all_schemas(codec: proto_mod.TwmrProtocol) -> dict[str, dict[str, Any]]:
    """Every topic of a recording and its jsonschema."""
    return {
        TOPIC_FRAMES: CAN_FRAME_SCHEMA,
        **message_schemas(codec),
        **STEP_SCHEMAS,
        TOPIC_MODE: MODE_SCHEMA,
        TOPIC_EVENTS: FOXGLOVE_LOG_SCHEMA,
    }


def _time(t_s: float) -> dict[str, int]:
    ns = max(0, round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


# One stored record: (simulated time or None, bus/wall time, payload). Kinds: frame, step, event.
_FrameRec = tuple[float | None, float, int, bytes, bool]
_StepRec = tuple[
    float, Sequence[float], Sequence[float], Sequence[float], Sequence[float], Sequence[float] | None, Sequence[float]
]


class Decoder:
    """Turns records into (topic, log time s, payload dict) messages; keeps the state behind derived events.

    Mode changes, faults and rejections are derived from the FwStatus / FwRejects /
    HostCommand frames themselves, so the loop needs no hook for them.
    """

    def __init__(self, codec: proto_mod.TwmrProtocol, t0_s: float = 0.0) -> None:
        self.codec = codec
        self.t0_s = t0_s  #: added to simulated times for the foxglove.Log timestamps (the log-time anchor)
        self.db = codec.db
        self.names = {m.frame_id: name for name, m in codec.messages.items()}
        self.mode: tuple[int, int] | None = None
        self.rejects: dict[str, int] | None = None
        self.request: int | None = None

    def frame(self, t_s: float, bus_s: float, fid: int, data: bytes, is_rx: bool) -> list[tuple[str, dict]]:
        """The messages of one frame: the raw frame, its decoded signals, derived mode and events."""
        name = self.names.get(fid, f"0x{fid:X}")
        bt = _time(bus_s)
        out: list[tuple[str, dict]] = [
            (
                TOPIC_FRAMES,
                {
                    "bus_time": bt,
                    "id": fid,
                    "name": name,
                    "dlc": len(data),
                    "data": list(data),
                    "direction": "rx" if is_rx else "tx",
                },
            )
        ]
        if fid not in self.names:
            return out
        try:
            sig: dict[str, Any] = dict(self.db.decode_message(fid, data, decode_choices=False))  # type: ignore[arg-type]
        except Exception as exc:  # cantools raises several types on a short or malformed frame
            return [*out, (TOPIC_EVENTS, self._log(t_s, "undecodable", f"{name} {data.hex()}: {exc}"))]
        out.append((can_topic(name), {"bus_time": bt, **{k: float(v) for k, v in sig.items()}}))
        if name == "FwStatus":
            mode, fault = int(sig["Mode"]), int(sig["FaultCode"])
            out.append((TOPIC_MODE, self._mode(t_s, mode, fault, "firmware")))
            if self.mode is None or self.mode[0] != mode:
                out.append((TOPIC_EVENTS, self._log(t_s, "mode", f"firmware mode {_enum(proto_mod.Mode, mode)}")))
            if fault and (self.mode is None or self.mode[1] != fault):
                out.append((TOPIC_EVENTS, self._log(t_s, "fault", f"firmware fault {_enum(proto_mod.Fault, fault)}")))
            self.mode = (mode, fault)
        elif name == "FwRejects":
            counts = {k: int(v) for k, v in sig.items() if k not in ("Crc", "Counter")}
            if self.rejects is not None:
                grew = {k: (v - self.rejects[k]) % 256 for k, v in counts.items() if v != self.rejects[k]}
                if grew:
                    detail = ", ".join(f"{k} +{v}" for k, v in grew.items())
                    out.append((TOPIC_EVENTS, self._log(t_s, "rejection", f"firmware rejected frames: {detail}")))
            elif any(counts.values()):
                detail = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
                out.append((TOPIC_EVENTS, self._log(t_s, "rejection", f"firmware rejected frames: {detail}")))
            self.rejects = counts
        elif name == "HostCommand":
            req = int(sig["ModeRequest"])
            if req != proto_mod.ModeRequest.NONE and req != self.request:
                out.append(
                    (TOPIC_EVENTS, self._log(t_s, "request", f"host requests {_enum(proto_mod.ModeRequest, req)}"))
                )
            self.request = req if req != proto_mod.ModeRequest.NONE else self.request
        return out

    def _mode(self, t_s: float, mode: int, fault: int, source: str) -> dict[str, Any]:
        return {
            "t_s": t_s,
            "mode": mode,
            "mode_name": _enum(proto_mod.Mode, mode),
            "fault": fault,
            "fault_name": _enum(proto_mod.Fault, fault),
            "source": source,
        }

    @staticmethod
    def step(rec: _StepRec) -> list[tuple[str, dict]]:
        """The plant-state, reference, torque and sliding-variable messages of one step."""
        t_s, x, tq_twin, tq_fw, s_twin, s_fw, refs = rec
        sl = {"t_s": t_s, "twin_s1": float(s_twin[0]), "twin_s2": float(s_twin[1])}
        if s_fw is not None:
            sl["fw_s1"], sl["fw_s2"] = float(s_fw[0]), float(s_fw[1])
        return [
            (TOPIC_STATE, {"t_s": t_s, **{f: float(v) for f, v in zip(STATE_FIELDS, x, strict=True)}}),
            (TOPIC_REFERENCE, {"t_s": t_s, **{f: float(v) for f, v in zip(STATE_FIELDS, refs, strict=True)}}),
            (
                TOPIC_TORQUE,
                {
                    "t_s": t_s,
                    "twin_left_nm": float(tq_twin[0]),
                    "twin_right_nm": float(tq_twin[1]),
                    "fw_left_nm": float(tq_fw[0]),
                    "fw_right_nm": float(tq_fw[1]),
                },
            ),
            (TOPIC_SLIDING, sl),
        ]

    def _log(self, t_s: float, kind: str, detail: str) -> dict[str, Any]:
        level = LOG_LEVEL[EVENT_LEVEL.get(kind, "INFO")]
        return {
            "timestamp": _time(self.t0_s + t_s),
            "level": level,
            "message": f"{kind}: {detail}",
            "name": f"twmr.{kind}",
            "file": "",
            "line": 0,
        }

    def event(self, t_s: float, kind: str, detail: str) -> list[tuple[str, dict]]:
        return [(TOPIC_EVENTS, self._log(t_s, kind, detail))]


def _enum(kind: type, value: int) -> str:
    try:
        return str(kind(value).name)
    except ValueError:
        return str(value)


class Sink:
    """Something a Recorder fans out to while the run goes on (the live view); must never block."""

    def open(self, t0_s: float) -> None:
        """The run starts: ``t0_s`` (wall clock) anchors the simulated timeline."""

    def frame(self, rec: _FrameRec) -> None: ...
    def frames(self, t_s: float | None, records: list[tuple[float, int, bytes, bool]]) -> None:
        """A batch of ``FrameLog`` records (bus time, ID, data, is_rx), all of the step at simulated ``t_s``."""

    def step(self, rec: _StepRec) -> None: ...
    def event(self, t_s: float, kind: str, detail: str) -> None: ...
    def close(self) -> None: ...


class Recorder:
    """One run's recording: records kept in memory during the run, the MCAP written at ``close``.

    Parameters
    ----------
    path : the .mcap file, or None (live view only).
    metadata : the run's metadata (scenario, plant, design hash, Ts, fault spec, seed, ...); stored as the
        ``twmr.run`` metadata record with ``twmr_version`` added. ``ts_s`` in it sets the step period.
    sinks : live sinks (``twmr.hil.liveview.LiveView``) fed from the same hooks.
    sim_time : True (a HIL run): frames are stamped with the simulated time of their step;
        False (a converted log): with their bus time.
    """

    def __init__(
        self, path: Path | None, metadata: Mapping[str, object], *, sinks: Sequence[Sink] = (), sim_time: bool = True
    ) -> None:
        if path is not None and path.suffix != ".mcap":
            raise UsageError(f"{path}: a recording must be an .mcap file")
        if path is not None and path.is_dir():
            raise UsageError(f"{path} is a directory, expected an .mcap file name")
        self.path = path
        self.metadata = {k: "" if v is None else str(v) for k, v in metadata.items()}
        self.metadata.setdefault("twmr_version", __version__)
        self.start_wall_s = time.time()
        self.metadata.setdefault("start_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.start_wall_s)))
        ts = self.metadata.get("ts_s")
        self.ts_s = float(ts) if ts else 0.0
        self.sim_time = sim_time
        self.sinks = list(sinks)
        for s in self.sinks:
            s.open(self.start_wall_s)
        self.frames: list[_FrameRec] = []
        self.steps: list[_StepRec] = []
        self.events: list[tuple[float, str, str]] = []
        self.result: dict[str, str] = {}
        self._t_frame = 0.0  # simulated time of the step in progress
        self._log: FrameLog | None = None  # frames kept by the run's FrameLog (frame_log)
        self._marks: list[int] = []  # len(self._log.records) at each step
        self._to_sinks = 0  # records of self._log handed to the sinks so far
        self.closed = False

    # ------------------------------------------------------------------ hooks ----
    def frame(self, t_s: float, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        """A CAN frame at bus time ``t_s`` (wall clock, s), sent (``is_rx`` False) or received."""
        rec = (self._t_frame if self.sim_time else None, t_s, arbitration_id, data, is_rx)
        self.frames.append(rec)
        for s in self.sinks:
            s.frame(rec)

    def step(
        self,
        t_s: float,
        x: Sequence[float],
        torque_twin: Sequence[float],
        torque_fw: Sequence[float],
        s_twin: Sequence[float],
        s_fw: Sequence[float] | None,
        refs: Sequence[float],
    ) -> None:
        """Step at simulated time ``t_s``: plant state, torques (N*m), sliding variables (N*m*s), references.

        The arrays are kept by reference until ``close``: pass rows that the loop does not overwrite.
        """
        rec = (t_s, x, torque_twin, torque_fw, s_twin, s_fw, refs)
        self.steps.append(rec)
        if self._log is not None:
            self._marks.append(len(self._log.records))
            if self.sinks:
                self._frames_to_sinks()
        self._t_frame = t_s + self.ts_s
        for s in self.sinks:
            s.step(rec)

    def _frames_to_sinks(self) -> None:
        """The log's frames since the last call to the sinks, as one batch stamped with the step's time."""
        assert self._log is not None
        records = self._log.records
        n = len(records)
        if n > self._to_sinks:
            batch = records[self._to_sinks : n]
            self._to_sinks = n
            for s in self.sinks:
                s.frames(self._t_frame if self.sim_time else None, batch)

    def event(self, t_s: float, kind: str, detail: str) -> None:
        """An event at simulated time ``t_s``: ``kind`` is one of EVENT_LEVEL's keys (or any other word)."""
        self.events.append((t_s, kind, detail))
        for s in self.sinks:
            s.event(t_s, kind, detail)

    def frame_log(self, channel: str) -> FrameLog:
        """The run's ``FrameLog``, whose frames this recorder records (the one hook for all frames).

        The recorder reads the log's own records at the end (and marks at each ``step`` where its
        frames end), so a frame costs the loop nothing more than the log does; live sinks get the
        step's new records as one batch at each ``step`` (one call per step, not one per frame).
        """
        self._log = FrameLog(channel)
        self._to_sinks = 0
        return self._log

    def all_frames(self) -> list[_FrameRec]:
        """Every recorded frame: (simulated time of its step or None, bus time, ID, data, is_rx)."""
        if self._log is None:
            return self.frames
        out: list[_FrameRec] = list(self.frames)
        marks, steps, j, t = self._marks, self.steps, 0, 0.0
        for i, (bus, fid, data, is_rx) in enumerate(self._log.records):
            while j < len(marks) and marks[j] <= i:
                t = steps[j][0] + self.ts_s
                j += 1
            out.append((t if self.sim_time else None, bus, fid, data, is_rx))
        return out

    def close(self, error: BaseException | None = None, result: Mapping[str, object] | None = None) -> None:
        """End the run: an ``error`` that ended it becomes a FATAL event; write the MCAP; stop the sinks."""
        if self.closed:
            return
        self.closed = True
        if self._log is not None and self.sinks:
            self._frames_to_sinks()  # what came after the last step (the DISABLE exchange)
        if error is not None:
            self.event(self._t_frame, "error", f"{type(error).__name__}: {error}")
        if result:
            self.result = {k: json.dumps(v) if not isinstance(v, str) else v for k, v in result.items()}
        try:
            if self.path is not None:
                self.write(self.path)
        finally:
            for s in self.sinks:
                s.close()

    # ---------------------------------------------------------------- writing ----
    def messages(self, codec: proto_mod.TwmrProtocol | None = None) -> Iterator[tuple[str, float, float, dict]]:
        """Every message of the recording in log-time order: (topic, log time s, publish time s, payload)."""
        t0 = self.start_wall_s if self.sim_time else 0.0
        dec = Decoder(codec or proto_mod.protocol(), t0)

        def frames() -> Iterator[tuple[float, int, str, float, dict]]:
            for t_sim, bus, fid, data, is_rx in self.all_frames():
                t = bus if t_sim is None else t_sim
                for topic, payload in dec.frame(t, bus, fid, data, is_rx):
                    yield (t0 + t, 0, topic, bus, payload)

        def steps() -> Iterator[tuple[float, int, str, float, dict]]:
            for rec in self.steps:
                for topic, payload in dec.step(rec):
                    yield (t0 + rec[0], 1, topic, t0 + rec[0], payload)

        def events() -> Iterator[tuple[float, int, str, float, dict]]:
            for t, kind, detail in sorted(self.events, key=lambda e: e[0]):
                for topic, payload in dec.event(t, kind, detail):
                    yield (t0 + t, 2, topic, t0 + t, payload)

        for t, _, topic, pub, payload in heapq.merge(frames(), steps(), events(), key=lambda m: (m[0], m[1])):
            yield topic, t, pub, payload

    def write(self, path: Path) -> None:
        """Write the MCAP (schemas, channels, metadata, messages in log-time order) to ``path``.

        The file is written by foxglove-sdk's MCAP writer (Rust; about 40x the pure-Python
        ``mcap`` writer on this machine, which matters inside the emulated guest); it is read with
        the ``mcap`` library. That writer stamps a message's publish time with its log time: the
        bus timestamp of a frame is in its ``bus_time`` field.
        """
        import foxglove

        codec = proto_mod.protocol()
        ctx = foxglove.Context()
        w = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx)
        try:
            channels = {t: foxglove.Channel(t, schema=s, context=ctx) for t, s in all_schemas(codec).items()}
            w.write_metadata(METADATA_RUN, self.metadata)
            for topic, t, _pub, payload in self.messages(codec):
                channels[topic].log(json.dumps(payload).encode(), log_time=_ns(t))
            counts = {
                "frames": str(len(self.all_frames())),
                "steps": str(len(self.steps)),
                "events": str(len(self.events)),
            }
            w.write_metadata(METADATA_RESULT, {**counts, **self.result})
        finally:
            w.close()


def _ns(t_s: float) -> int:
    return max(0, round(t_s * 1e9))


# ------------------------------------------------------------------- reading ----
@dataclass
class Recording:
    """What an MCAP recording holds: the run metadata, the result, message counts per topic, schemas."""

    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    schemas: dict[str, str]  #: topic -> schema name ("" = schemaless)


def _reader(path: Path) -> Any:
    from mcap.reader import make_reader

    if not path.is_file():
        raise UsageError(f"no such recording: {path}")
    f = path.open("rb")
    try:
        return f, make_reader(f)
    except Exception as exc:
        f.close()
        raise UsageError(f"{path} is not an MCAP file: {exc}") from exc


def info(path: Path) -> Recording:
    """The metadata, per-topic message counts and schema names of the recording at ``path``."""
    f, reader = _reader(path)
    with f:
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        if summary is None or summary.statistics is None:
            raise UsageError(f"{path} has no MCAP summary (an unfinished recording?)")
        counts = {
            ch.topic: summary.statistics.channel_message_counts.get(cid, 0) for cid, ch in summary.channels.items()
        }
        schemas = {
            ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id else "") for ch in summary.channels.values()
        }
    return Recording(meta, counts, schemas)


def iter_json(path: Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, int, dict]]:
    """(topic, log time ns, publish time ns, decoded payload) of every message, in log-time order."""
    f, reader = _reader(path)
    with f:
        for _schema, channel, message in reader.iter_messages(topics=list(topics) if topics is not None else None):
            yield channel.topic, message.log_time, message.publish_time, json.loads(message.data)


def read_frames(path: Path) -> Iterator[can.Message]:
    """The raw CAN frames of an MCAP recording, in order, as ``can.Message`` (what ``can.LogReader`` yields)."""
    for _topic, _lt, _pt, m in iter_json(path, [TOPIC_FRAMES]):
        bt = m["bus_time"]
        yield can.Message(
            timestamp=bt["sec"] + bt["nsec"] * 1e-9,
            arbitration_id=m["id"],
            data=bytes(m["data"]),
            is_extended_id=False,
            is_rx=m["direction"] == "rx",
        )


def read_sim(path: Path) -> SimResult:
    """The recorded trajectory as a ``SimResult`` (for the metric tables): states, firmware torques, twin s, refs."""
    rows: dict[str, list[dict]] = {TOPIC_STATE: [], TOPIC_REFERENCE: [], TOPIC_TORQUE: [], TOPIC_SLIDING: []}
    for topic, _lt, _pt, m in iter_json(path, list(rows)):
        rows[topic].append(m)
    if not rows[TOPIC_STATE]:
        raise UsageError(f"{path} holds no plant state ({TOPIC_STATE}): a converted frame log has no trajectory")
    meta = info(path).metadata.get(METADATA_RUN, {})
    t = np.array([m["t_s"] for m in rows[TOPIC_STATE]])
    x = np.array([[m[f] for f in STATE_FIELDS] for m in rows[TOPIC_STATE]])
    ref = np.array([[m[f] for f in STATE_FIELDS] for m in rows[TOPIC_REFERENCE]])
    u = np.array([[m["fw_left_nm"], m["fw_right_nm"]] for m in rows[TOPIC_TORQUE]])
    s = np.array([[m["twin_s1"], m["twin_s2"]] for m in rows[TOPIC_SLIDING]])
    if not len(ref) == len(u) == len(s) == len(t):
        raise UsageError(f"{path}: the step channels have different lengths")
    return SimResult(meta.get("scenario", path.stem), meta.get("plant", "?"), "oismc-firmware", t, x, u, s, ref)


def convert(src: Path, dst: Path) -> int:
    """Convert a python-can frame log (candump .log, .asc, .blf) into an MCAP recording; returns the frame count."""
    if not src.is_file():
        raise UsageError(f"no such log file: {src}")
    rec = Recorder(dst, {"source": str(src), "converted_from": src.suffix.lstrip(".")}, sim_time=False)
    try:
        reader = can.LogReader(str(src))
    except (ValueError, OSError) as exc:
        raise UsageError(f"cannot read CAN log {src}: {exc}") from exc
    try:
        for msg in reader:
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            rec.frame(float(msg.timestamp), int(msg.arbitration_id), bytes(msg.data), bool(msg.is_rx))
    finally:
        if hasattr(reader, "stop"):
            reader.stop()
    rec.close()
    return len(rec.frames)
