"""Replay a recorded CAN log through the firmware oracle: is every frame the firmware sent the one it must send?

The log is what ``twmr hil --log`` writes (candump ``.log``, ``.asc``,
``.blf``: ``read_frames`` dispatches on the suffix and refuses a file whose
content is of another format), and its sidecar ``<log>.json`` says which
run made it: scenario, plant, design hash, Ts, fault spec and seed, clock.

The replay is the live check of ``twmr.hil.loop`` fed from the recording instead
of a bus: the same ``twmr.mirror.fwmodel.FirmwareModel`` is fed every frame that
went on the wire towards the firmware (the host's, after the faults; forged
ones too), in log order, and each frame the firmware sent is compared with
the model's next prediction of that ID, byte for byte. Predictions of IDs
the host was not listening to are passed over (the run's receive filter);
restarts of a faulted run (``restart@T+DOWN`` in the sidecar's spec) reset
the model where the live loop rebooted the firmware.

A log with nothing to compare, a line that does not parse, a log of another
design or scenario: ``ReplayError`` (exit status 2 in the CLI, one line
naming the file and line).
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can

from twmr.control.designfile import DesignFile, load_design
from twmr.errors import ProtocolError, UsageError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.loop import SIDECAR_SUFFIX, scenario_design
from twmr.mirror.fwmodel import FirmwareModel
from twmr.sim.scenarios import SCENARIOS, scenario
from twmr.wire import protocol as proto_mod
from twmr.wire.faults import FaultSpec

FW_IDS = (proto_mod.TORQUE_COMMAND_ID, proto_mod.FW_STATUS_ID, proto_mod.FW_TELEMETRY_ID, proto_mod.FW_REJECTS_ID)
#: Compared torque frames that all differ at the start of a log without a sidecar: the wrong design.
WRONG_DESIGN_RUN = 5
_CANDUMP_RE = re.compile(r"^\(\d+(\.\d*)?\) \S+ [0-9A-Fa-f]{3,8}#")


class ReplayError(UsageError):
    """A log that cannot be checked (empty, unparseable, another design): one line naming file and line."""

    exit_code = 2


@dataclass(frozen=True)
class LoggedFrame:
    """One frame of a log with where it is: ``line`` (text formats) or object number (``.blf``)."""

    line: int
    timestamp: float
    arbitration_id: int
    data: bytes
    is_rx: bool
    extended: bool = False
    remote: bool = False


@dataclass
class ReplayResult:
    """Counts of a replay; ``examples`` holds the first mismatches, ``invalid`` every invalid firmware frame."""

    frames: int = 0
    steps: int = 0
    compared: int = 0
    mismatches: int = 0
    invalid_frames: int = 0
    unanswered_sets: int = 0
    examples: list[dict[str, object]] = field(default_factory=list)
    invalid: list[dict[str, object]] = field(default_factory=list)
    sidecar: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "frames": self.frames,
            "steps": self.steps,
            "compared": self.compared,
            "mismatches": self.mismatches,
            "invalid_frames": self.invalid_frames,
            "unanswered_sets": self.unanswered_sets,
            "examples": self.examples,
            "invalid": self.invalid,
            "sidecar": self.sidecar,
        }


# ------------------------------------------------------------------------ reading ----
class _LineCounter:
    """A text file that counts the lines read through it (python-can's text readers iterate the file)."""

    def __init__(self, f: IO[str]) -> None:
        self.f = f
        self.line = 0

    def __iter__(self) -> Iterator[str]:
        for ln in self.f:
            self.line += 1
            yield ln

    def __getattr__(self, name: str) -> Any:
        return getattr(self.f, name)


def _sniff(path: Path) -> str:
    """The format the content says: blf, asc, candump (log), or empty."""
    head = path.read_bytes()[:4096]
    if not head.strip():
        return "empty"
    if head.startswith(b"LOGG"):
        return "blf"
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    text = head.decode("latin-1")
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    if first.lower().startswith("date ") or first.lower().startswith("base "):
        return "asc"
    if _CANDUMP_RE.match(first):
        return "log"
    return "unknown"


def _text_frames(path: Path, reader_cls: type[can.io.generic.TextIOMessageReader]) -> Iterator[LoggedFrame]:
    reader = reader_cls(str(path))
    counter = _LineCounter(reader.file)
    reader.file = counter  # type: ignore[assignment]
    it = iter(reader)
    try:
        while True:
            try:
                msg = next(it)
            except StopIteration:
                return
            except (ValueError, IndexError, KeyError) as exc:
                raise ReplayError(f"{path}:{counter.line}: cannot parse this line ({exc})") from None
            yield _logged(counter.line, msg)
    finally:
        reader.stop()


def _logged(line: int, msg: can.Message) -> LoggedFrame:
    fid = -1 if msg.is_error_frame else msg.arbitration_id
    return LoggedFrame(line, float(msg.timestamp), fid, bytes(msg.data or b""), bool(msg.is_rx),
                       bool(msg.is_extended_id), bool(msg.is_remote_frame))  # fmt: skip


def _blf_frames(path: Path) -> Iterator[LoggedFrame]:
    reader = can.BLFReader(str(path))
    try:
        for i, msg in enumerate(reader, start=1):
            yield _logged(i, msg)
    except Exception as exc:  # python-can's BLF parser raises what struct/zlib raise
        raise ReplayError(f"{path}: object {i if 'i' in locals() else 0}: cannot parse ({exc})") from None
    finally:
        reader.stop()


def _mcap_frames(path: Path) -> Iterator[LoggedFrame]:
    from twmr.hil.recording import read_frames as read_mcap  # mcap is imported only when a recording is read

    i = 0
    try:
        for i, msg in enumerate(read_mcap(path), start=1):
            yield _logged(i, msg)
    except Exception as exc:  # the mcap reader raises what its record parser raises
        raise ReplayError(f"{path}: message {i}: cannot read the recording ({exc})") from None


#: The log readers by suffix.
READERS: dict[str, Any] = {
    ".log": lambda p: _text_frames(p, can.CanutilsLogReader),
    ".asc": lambda p: _text_frames(p, can.ASCReader),
    ".blf": _blf_frames,
    ".mcap": _mcap_frames,
}
_CONTENT = {".log": "log", ".asc": "asc", ".blf": "blf", ".mcap": "mcap"}


def read_frames(path: Path) -> list[LoggedFrame]:
    """Every frame of the log at ``path``, by its suffix; a content of another format is refused."""
    if not path.is_file():
        raise UsageError(f"no such log file: {path}")
    suffix = path.suffix.lower()
    if suffix not in READERS:
        raise ReplayError(f"{path}: unknown log format {suffix!r}; known: {', '.join(READERS)}")
    if suffix in _CONTENT:
        kind = _sniff(path)
        if kind == "empty":
            raise ReplayError(f"{path}: the log is empty (nothing to compare)")
        if kind != _CONTENT[suffix]:
            what = {"unknown": "no CAN log format twmr writes", "log": "a candump log"}.get(kind, f"a {kind} log")
            raise ReplayError(f"{path}:1: the content is {what}, not what the suffix {suffix} says")
    return list(READERS[suffix](path))


def read_sidecar(log_path: Path) -> dict[str, Any] | None:
    """The sidecar of ``log_path`` (``<log>.json``; a recording's run metadata), or None when there is none."""
    if log_path.suffix.lower() == ".mcap":
        from twmr.hil.recording import METADATA_RUN, info

        try:
            run = info(log_path).metadata.get(METADATA_RUN)
        except Exception as exc:  # the mcap reader raises what its record parser raises
            raise ReplayError(f"{log_path}: cannot read the recording's metadata ({exc})") from None
        # MCAP metadata is text: "" stands for None (twmr.hil.recording)
        return None if not run else {k: (v if v != "" else None) for k, v in run.items()}
    p = log_path.with_name(log_path.name + SIDECAR_SUFFIX)
    if not p.is_file():
        return None
    try:
        meta = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ReplayError(f"{p}: unreadable sidecar ({exc})") from None
    if not isinstance(meta, dict):
        raise ReplayError(f"{p}: the sidecar is not a JSON object")
    return meta


# ------------------------------------------------------------------------- replay ----
def _dead_windows(meta: dict[str, Any] | None, ts_s: float) -> list[tuple[float, float]]:
    """[kill, boot) of each restart of a faulted run, in the loop's step times (``twmr.hil.loop`` policy)."""
    if not meta or not meta.get("faults"):
        return []
    out = []
    for t_kill, down in FaultSpec.parse(str(meta["faults"])).restarts:
        k = math.ceil(t_kill / ts_s - 1e-9)
        kb = max(k, math.ceil((k * ts_s + down) / ts_s - 1e-9))
        out.append((round(k * ts_s, 9), round(kb * ts_s, 9)))
    return out


def replay(
    log_path: Path,
    design_path: Path | None = None,
    *,
    design: DesignFile | None = None,
    scenario_name: str | None = None,
) -> ReplayResult:
    """Check ``log_path`` with the oracle of the design that made it (rules: module docstring).

    The design is ``design`` (or ``design_path``, default design/default.toml) in the variant of the
    scenario (``scenario_name``, else the sidecar's). With a sidecar, a design of another hash is refused.
    """
    frames = read_frames(log_path)
    meta = read_sidecar(log_path)
    df = design if design is not None else load_design(design_path)
    name = scenario_name or (meta or {}).get("scenario")
    if name is not None:
        if name not in SCENARIOS:
            raise ReplayError(f"{log_path}: scenario {name!r} of the sidecar is unknown to this twmr")
        df = scenario_design(df, scenario(name))
    if meta is not None and meta.get("design_sha256") not in (None, df.sha256()):
        raise ReplayError(
            f"{log_path}: made with design {str(meta['design_sha256'])[:12]} ({meta.get('design_source')}, scenario "
            f"{meta.get('scenario')}); this replay has {df.sha256()[:12]} ({df.source}): give that --design/--scenario"
        )
    fx = fixed_point_design(df)
    strict = (meta or {}).get("clock", "can" if any(f.arbitration_id == proto_mod.SIM_CLOCK_ID for f in frames)
                                else "firmware") == "can"  # fmt: skip
    model = FirmwareModel(fx, clock_can=strict)
    codec = proto_mod.protocol()
    res = ReplayResult(sidecar=meta)
    dead = _dead_windows(meta, fx.design.ts_s)
    expected: list[tuple[int, bytes, int]] = []  # (id, payload, set index) still to come
    forged: Counter[tuple[int, bytes]] = Counter()
    sets = 0
    for f in frames:
        res.frames += 1
        fid, data = f.arbitration_id, f.data
        if not f.is_rx:
            if fid in FW_IDS:
                forged[(fid, data)] += 1  # the host never sends these: a forgery from the rogue node
            while dead and f.timestamp >= dead[0][1] - 1e-12:
                dead.pop(0)
                model.reset()  # the live loop booted a fresh firmware here
                expected.clear()
            if dead and f.timestamp >= dead[0][0] - 1e-12:
                continue  # the firmware was down
            if f.extended or f.remote or fid < 0 or fid & proto_mod.ID_BLOCK_MASK != proto_mod.ID_BLOCK_BASE:
                continue  # the port's receive filter
            before = model.steps_done
            outs = model.on_frame(fid, data, extended=f.extended, remote=f.remote)
            if model.steps_done != before:
                sets += 1
                res.steps += 1
            expected += [(o, d, sets - 1) for o, d in outs]
            continue
        if fid not in FW_IDS:
            continue
        if forged[(fid, data)] > 0:
            forged[(fid, data)] -= 1
            continue
        try:
            codec.decode(fid, data)
        except ProtocolError as exc:
            res.invalid_frames += 1
            res.invalid.append({"line": f.line, "t": f.timestamp, "id": f"0x{fid:03X}", "data": data.hex(),
                                "why": str(exc)})  # fmt: skip
        if not strict:
            _loose(res, model, codec, f, expected)
            continue
        # The next prediction of this ID (those of IDs the host filtered out are passed over).
        j = next((i for i, e in enumerate(expected) if e[0] == fid), None)
        if j is None:
            _mismatch(res, f, b"", "a frame the model did not predict")
            continue
        skipped = expected[:j]
        res.unanswered_sets += sum(1 for e in skipped if e[0] == proto_mod.TORQUE_COMMAND_ID)
        _, want, k = expected[j]
        del expected[: j + 1]
        if fid == proto_mod.TORQUE_COMMAND_ID:
            res.compared += 1
        if data != want:
            _mismatch(res, f, want, "differs from the model", step=k)
            if meta is None and res.compared == res.mismatches == WRONG_DESIGN_RUN:
                raise ReplayError(
                    f"{log_path}:{f.line}: the first {WRONG_DESIGN_RUN} torque frames all differ from design "
                    f"{df.sha256()[:12]} ({df.source}): the log is of another design or scenario (--design/--scenario)"
                )
    if res.compared == 0:
        raise ReplayError(f"{log_path}: nothing to compare: no TorqueCommand answering a sensor set in "
                          f"{res.frames} frames")  # fmt: skip
    return res


def _mismatch(res: ReplayResult, f: LoggedFrame, want: bytes, why: str, step: int | None = None) -> None:
    res.mismatches += 1
    if len(res.examples) < 10:
        res.examples.append({"step": step, "line": f.line, "t": f.timestamp, "id": f"0x{f.arbitration_id:03X}",
                             "expected": want.hex(), "received": f.data.hex(), "why": why})  # fmt: skip


def _loose(res: ReplayResult, model: FirmwareModel, codec: proto_mod.TwmrProtocol, f: LoggedFrame,
           expected: list[tuple[int, bytes, int]]) -> None:  # fmt: skip
    """A log of a firmware on its own clock (realtime, a board): TorqueCommand frames answering a set."""
    if f.arbitration_id != proto_mod.TORQUE_COMMAND_ID:
        return
    try:
        tq = codec.decode_torque(f.data)
    except ProtocolError:
        _mismatch(res, f, b"", "invalid frame")
        return
    want = model.last_torque
    torques = [e for e in expected if e[0] == proto_mod.TORQUE_COMMAND_ID]
    if want is None or not torques or (tq.sensor_counter, tq.step) != (want[0], want[3]):
        model.adopt_counter(proto_mod.TORQUE_COMMAND_ID, tq.counter)  # stale, or the firmware's own
        return
    expected.clear()
    res.compared += 1
    exp = model.repredict_torque(tq.counter)
    if f.data != exp:
        _mismatch(res, f, exp, "differs from the model", step=torques[-1][2])
