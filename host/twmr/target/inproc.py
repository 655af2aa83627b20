"""The firmware core in-process (a shared library through ctypes), and the high-volume fault campaign on it.

``InProcessFirmware`` loads ``build/inproc/libtwmr-fw.so`` (``make -C
firmware/inproc``: the core + generated C + ``firmware/inproc/fw_inproc.c``,
no port) and has the shape of a firmware endpoint: ``start`` (boot: a fresh
state, the boot FwIdentity), ``send`` (a frame in, the frames the core sends
out), ``tick`` (a period of the port's own clock), ``kill`` (the state is
lost, no summary: a crash), ``stop`` (the exit summary: reject counters per
class, steps, mode, lost frames). A HIL loop can use it as an in-process
firmware where the Linux port needs a CAN bus.

``run_campaign`` drives it at host speed with the injector of the vcan
campaign (``twmr.wire.faults.FaultBus`` over python-can's ``virtual`` interface,
the firmware on a second virtual bus of the same channel) and the same oracle
(``twmr.mirror.fwmodel.FirmwareModel``: every frame the core sends is predicted byte
for byte, every rejection in its class). It is open loop: the sensor frames
come from a precomputed closed-loop trajectory (the bit-exact twin in the
sampled plant), so it is a campaign harness, not a second HIL loop. Per
fault kind it reports what was injected, which injected frames were built to
be rejected and were, false accepts (must be 0), frames that are valid by
design (E2E cannot see them), and any frame where the C and the model differ.

The campaign's wire streams can also be written as programs of the fuzz
harness (``firmware/fuzz/fuzz_core.c``'s format) and replayed through its
UBSan + ASan build (``build/inproc/twmr-fw-replay-asan``), whose own
independent oracle checks every verdict again: ``sanitizer_replay``.

Command: ``python -m twmr.target.inproc [--faults N] [--json]`` (``make inproc``).
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twmr.control.designfile import BusConfig
from twmr.errors import HilError
from twmr.files import REPO_ROOT
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.wire import odrive as odrive
from twmr.wire import protocol as proto_mod

BUILD_DIR = REPO_ROOT / "build" / "inproc"
LIBRARY = BUILD_DIR / "libtwmr-fw.so"
REPLAY_ASAN = BUILD_DIR / "twmr-fw-replay-asan"
Frame = tuple[int, bytes]

#: ``FUZZ_IDS`` of firmware/fuzz/fuzz_core.c: the frame IDs its program format can carry (index = low nibble).
FUZZ_IDS = (0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106, 0x107, 0x108, 0x109, 0x10F, 0x000, 0x7FF)
#: The replay harness reads at most this much of a program (``buf`` in its main).
FUZZ_PROGRAM_MAX = 1 << 20


def build(
    *, quiet: bool = True, cfg_dir: Path | None = None, build_dir: Path | None = None, library_only: bool = False,
    what: str = "",
) -> Path:
    """Build the shared library and the sanitizer replay executable (``make -C firmware/inproc``).

    ``cfg_dir``: a design's generated constants (``twmr.target.build.config_dir``; its ``bus_config.h``
    picks the profile), built under ``build_dir`` (default ``build/``); ``library_only`` skips the replay
    executable; returns the library's path. ``what`` names the build in the error.
    """
    lib = LIBRARY if build_dir is None else build_dir.resolve() / "inproc" / LIBRARY.name
    args = ["make", "-s", "-C", str(REPO_ROOT / "firmware" / "inproc")]
    if cfg_dir is not None:
        args.append(f"CFG={cfg_dir.resolve()}")
    if build_dir is not None:
        args.append(f"BUILD={build_dir.resolve()}")
    if library_only:
        args.append(str(lib))
    r = subprocess.run(args, capture_output=quiet, text=True)
    if r.returncode != 0:
        raise HilError(f"building the in-process firmware{what} failed: {(r.stderr or '').strip()[-400:]}")
    return lib


def library_for(df: Any) -> Path:
    """The shared library of the core built with the constants of design ``df`` (built or brought up to date).

    The committed design is ``build/inproc/libtwmr-fw.so``; any other (another Ts, a scenario variant, the
    ODrive profile) gets its constants generated into ``build/verify/config-<hash>/``
    (``twmr.target.build.config_dir``) and its own library in ``build/fw-<hash>/inproc/``, as the Linux
    firmware does (``twmr.hil.loop.firmware_for``).
    """
    from twmr.target.build import config_dir

    cfg = config_dir(df)
    what = f" for design {df.sha256()[:12]}"
    if cfg.resolve() == (REPO_ROOT / "firmware" / "generated").resolve():
        return build(library_only=True, what=what)
    return build(cfg_dir=cfg, build_dir=REPO_ROOT / "build" / f"fw-{df.sha256()[:16]}", library_only=True, what=what)


class InProcessFirmware:
    """The compiled firmware core as an in-process endpoint (see the module docstring).

    Parameters
    ----------
    library : the shared library (default ``build/inproc/libtwmr-fw.so``, built if missing).
    clock_can : lockstep: SimClock frames drive the watchdog (as ``--clock can``); else call ``tick``.
    """

    def __init__(self, library: Path | None = None, *, clock_can: bool = True) -> None:
        path = library or LIBRARY
        if not path.exists():
            build()
        lib = ctypes.CDLL(str(path))
        u32p, u8p = ctypes.POINTER(ctypes.c_uint32), ctypes.POINTER(ctypes.c_uint8)
        lib.fw_inproc_state_size.restype = ctypes.c_size_t
        lib.fw_inproc_max_out.restype = ctypes.c_uint
        lib.fw_inproc_start.argtypes = (ctypes.c_void_p, ctypes.c_int)
        for name in ("fw_inproc_boot", "fw_inproc_on_tick", "fw_inproc_on_clock_lost"):
            getattr(lib, name).argtypes = (ctypes.c_void_p, u32p, u8p)
            getattr(lib, name).restype = ctypes.c_uint
        lib.fw_inproc_on_frame.argtypes = (ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint8, ctypes.c_uint8,
                                           ctypes.c_char_p, u32p, u8p)  # fmt: skip
        lib.fw_inproc_on_frame.restype = ctypes.c_uint
        lib.fw_inproc_summary.argtypes = (ctypes.c_void_p, u32p, u32p)
        self._lib = lib
        self.clock_can = clock_can
        self._state = ctypes.create_string_buffer(lib.fw_inproc_state_size())
        n = lib.fw_inproc_max_out()
        self._ids = (ctypes.c_uint32 * n)()
        self._data = (ctypes.c_uint8 * (8 * n))()
        self._on_frame = lib.fw_inproc_on_frame
        self.running = False
        #: What the core made of the last frame ``send`` gave it: None (accepted) or the rejection class.
        self.last_reject: str | None = None

    def _out(self, count: int) -> list[Frame]:
        raw = bytes(self._data)
        out: list[Frame] = []
        for i in range(count):
            tagged = int(self._ids[i])
            dlc = 8 if tagged >> 28 == 0 else (tagged >> 28) - 1  # fw_inproc_copy: a DLC other than 8
            out.append((tagged & 0x0FFFFFFF, raw[8 * i : 8 * i + dlc]))
        return out

    def start(self) -> list[Frame]:
        """Boot: ``fw_init`` (+ the clock), then the frames a port sends once it can (FwIdentity)."""
        self._lib.fw_inproc_start(self._state, 1 if self.clock_can else 0)
        self.running = True
        return self._out(self._lib.fw_inproc_boot(self._state, self._ids, self._data))

    def send(self, frame_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> list[Frame]:
        """A frame in (as the port's receive filter passed it); the frames the core sends in answer."""
        flags = (1 if extended else 0) | (2 if remote else 0)
        r = self._on_frame(self._state, frame_id, flags, len(data), bytes(data), self._ids, self._data)
        self.last_reject = REJECT_CLASSES[(r >> 4) - 1] if r >> 4 else None
        n = r & 0xF
        return self._out(n) if n else []

    def tick(self) -> list[Frame]:
        """One period of the port's own clock (``fw_on_tick``)."""
        return self._out(self._lib.fw_inproc_on_tick(self._state, self._ids, self._data))

    def clock_lost(self) -> list[Frame]:
        """The port's SimClock timeout (``fw_on_clock_lost``)."""
        return self._out(self._lib.fw_inproc_on_clock_lost(self._state, self._ids, self._data))

    def summary(self) -> dict[str, Any]:
        """Reject counters per class (uint32), steps, mode, fault, lost frames, incomplete sets."""
        rej = (ctypes.c_uint32 * len(REJECT_CLASSES))()
        cnt = (ctypes.c_uint32 * 6)()
        self._lib.fw_inproc_summary(self._state, rej, cnt)
        return {
            "rejects": dict(zip(REJECT_CLASSES, map(int, rej), strict=True)),
            "steps": int(cnt[0]), "mode": int(cnt[1]), "fault": int(cnt[2]), "lost_frames": int(cnt[3]),
            "incomplete_sets": int(cnt[4]), "controller_steps": int(cnt[5]),
        }  # fmt: skip

    def f32_rejects(self) -> dict[str, int]:
        """ODrive profile: float32 values from the drives rejected per class (``fw_f32_rejects``)."""
        fn = self._lib.fw_inproc_f32_rejects  # AttributeError on a twmr-profile library
        cnt = (ctypes.c_uint32 * 4)()
        fn.argtypes = (ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint32))
        fn(self._state, cnt)
        return dict(zip(("nan", "inf", "denormal", "range"), map(int, cnt), strict=True))

    def kill(self) -> None:
        """The process dies: its state is gone, no summary (``start`` boots a fresh one)."""
        ctypes.memset(self._state, 0, len(self._state))
        self.running = False

    def stop(self) -> dict[str, Any]:
        """A clean exit: the exit summary (what the Linux port prints on SIGTERM)."""
        out = self.summary()
        self.running = False
        return out


# ------------------------------------------------------------------------------ the campaign ----
#: (kind, spec) of the high-volume campaign: every targeted frame kind of the host (sensors, command,
#: SimClock). Rates are high on purpose: it is the firmware's checks, not the balance, under test.
CAMPAIGN: tuple[tuple[str, str], ...] = (
    ("drop", "drop[all]=0.3"),
    # 20 bursts of 400 frames (100 periods of total loss: WATCHDOG, then CLEAR_FAULT and ENABLE), 1 s apart
    ("burst", ",".join(f"burst[all]=400@{0.5 + i:g}s" for i in range(20))),
    ("delay", "delay[all]=3ms~3ms"),
    ("dup", "dup[all]=0.4"),
    ("reorder", "reorder[all]=0.4"),
    ("corrupt 1 bit", "corrupt[all]=0.4:1bits"),
    ("corrupt 2 bits", "corrupt[all]=0.4:2bits"),
    ("corrupt 3 bits", "corrupt[all]=0.4:3bits"),
    ("corrupt 4 bits", "corrupt[all]=0.4:4bits"),
    ("corrupt 8 bits", "corrupt[all]=0.4:8bits"),
    ("corrupt+crc", "corrupt[all]=0.3:1bits:crc"),
    ("masq", "masq[all]=0.4"),
    ("flood", "flood=4000/s@0s-1000s"),
)


@dataclass
class KindReport:
    """One fault kind's run of the campaign."""

    kind: str
    spec: str
    steps: int = 0
    frames: int = 0  #: frames that reached the core
    injected: int = 0  #: the injector's actions (FaultStats.injected)
    built_invalid: int = 0  #: frames on the wire built to be rejected (forged, copies, corrupted invalid)
    detected: int = 0  #: of those, rejected by the C core (and by the model)
    false_accepts: int = 0  #: of those, accepted by the C core or the model: must be 0
    undetectable: int = 0  #: injected frames valid by design (E2E cannot see them): corrupted valid, delayed, reordered
    lost_frames: int = 0  #: frames the core counted as lost inside its counter window (OKSOMELOST)
    fw_rejects: dict[str, int] = field(default_factory=dict)
    faults_latched: Counter[str] = field(default_factory=Counter)
    mismatches: int = 0  #: frames (or verdicts) where the C core and the model differ
    restarts: int = 0  #: kill + start cycles (every segment boots a fresh firmware)
    wall_s: float = 0.0
    examples: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        d = dict(self.__dict__)
        d["faults_latched"] = dict(self.faults_latched)
        return d


def trajectory(steps: int, *, scenario_name: str = "case3-matched") -> list[Any]:
    """Raw sensor samples of the closed loop (the bit-exact twin in the sampled plant), ``steps`` long at most."""
    from twmr.control.designfile import load_design, scenario_design
    from twmr.fixedpoint.formats import fixed_point_design
    from twmr.mirror.twin import TwinController
    from twmr.sim.plant import plant
    from twmr.sim.sampled import simulate_sampled
    from twmr.sim.scenarios import scenario
    from twmr.sim.sensors import RawInput

    scen = scenario(scenario_name)
    df = scenario_design(load_design(), scen)
    fx = fixed_point_design(df)
    twin = TwinController(fx)
    dur = min(scen.duration_s, (steps - 1) * df.ts_s)
    res = simulate_sampled(plant(df.plant), scen, twin, df.ts_s, duration_s=dur)
    return [RawInput(*map(int, row)) for row in res.raw]


def reaches_core(msg: Any, nodes: tuple[int, ...] = ()) -> bool:
    """The port's receive filter (``twmr.wire.odrive.port_receives``) on a python-can message."""
    return odrive.port_receives(msg.arbitration_id, extended=msg.is_extended_id, remote=msg.is_remote_frame,
                                nodes=nodes)  # fmt: skip


class _Program:
    """A fuzz-harness program (firmware/fuzz/README.md): option byte, then raw frame records."""

    def __init__(self) -> None:
        self.buf = bytearray([0x01])  # clock from CAN
        self.unmapped = 0

    def frame(self, fid: int, data: bytes, extended: bool, remote: bool) -> None:
        if fid not in FUZZ_IDS:
            self.unmapped += 1
            return
        flags = min(len(data), 8) | (0x10 if extended else 0) | (0x20 if remote else 0)
        self.buf += bytes([FUZZ_IDS.index(fid), flags]) + bytes(data).ljust(8, b"\0")[:8]


def _wire_bus() -> Any:
    """A python-can bus that is only a wire: ``send`` puts nothing anywhere (the runner reads FaultBus.wire)."""
    import can

    class WireBus(can.BusABC):
        def __init__(self) -> None:
            self.channel_info = "wire"
            super().__init__(channel="wire")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            del msg, timeout

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return None, False

    return WireBus()


def _run_kind(kind: str, spec: str, *, raws: Sequence[Any], faults: int, max_steps: int, seed: int,
              segment_steps: int, fw: InProcessFirmware, fx: Any, programs: list[bytes] | None,
              interface: str = "virtual") -> KindReport:  # fmt: skip
    """Run ``spec`` until the injector has injected ``faults`` (or ``max_steps``), checking every frame.

    ``interface="virtual"``: the injector wraps a python-can virtual bus and the firmware reads a second
    one on the same channel (every frame deep-copied by python-can); ``"wire"``: the firmware takes the
    injector's wire frames directly (the same frames, in the same order, about 2x faster).
    """
    import can

    from twmr.wire.faults import FaultBus

    rep = KindReport(kind, spec)
    codec = proto_mod.protocol()
    model = FirmwareModel(fx, clock_can=True)
    channel = f"twmr-inproc-{id(rep)}"
    ts = fx.design.ts_s
    t_now = [0.0]
    virtual = interface == "virtual"
    inner = can.Bus(interface="virtual", channel=channel, receive_own_messages=False) if virtual else _wire_bus()
    fw_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False) if virtual else None
    # Forged frames go out on the host's own bus (no rogue bus): the firmware hears them all the same.
    bus = FaultBus(inner, spec, seed=seed, clock=lambda: t_now[0])
    counters = {proto_mod.HOST_COMMAND_ID: 0, proto_mod.SIM_CLOCK_ID: 0}
    prog = _Program()
    t0 = time.monotonic()

    def send(fid: int, data: bytes) -> None:
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def command(request: int) -> None:
        c = counters[proto_mod.HOST_COMMAND_ID]
        counters[proto_mod.HOST_COMMAND_ID] = (c + 1) % 15
        send(proto_mod.HOST_COMMAND_ID, codec.encode_command(c, request))

    def boot() -> None:
        got, want = fw.start(), model.on_boot()
        model.reset()
        bus.receiver_reset()
        if got != want:
            rep.mismatches += 1
        rep.restarts += 1

    def finish_segment() -> None:
        nonlocal prog
        summ = fw.stop()
        for c, v in summ["rejects"].items():
            rep.fw_rejects[c] = rep.fw_rejects.get(c, 0) + v
        rep.lost_frames += summ["lost_frames"]
        want = model.reject_counts()
        if summ["rejects"] != want or summ["lost_frames"] != model.lost_frames:
            rep.mismatches += 1
            rep.examples.append(f"exit summary {summ['rejects']} vs model {want}")
        if programs is not None and len(prog.buf) > 1:
            programs.append(bytes(prog.buf))
        prog = _Program()

    try:
        boot()
        for k in range(max_steps):
            if bus.stats.injected >= faults:
                break
            if k and k % segment_steps == 0:  # a restart: the state is lost, a fresh firmware boots
                finish_segment()
                fw.kill()
                boot()
                t_now[0] = k * ts
            t = k * ts
            t_now[0] = t
            if model.mode == proto_mod.Mode.FAULT:
                rep.faults_latched[proto_mod.Fault(model.fault).name] += 1
                command(proto_mod.ModeRequest.CLEAR_FAULT)
            elif model.mode == proto_mod.Mode.IDLE:
                command(proto_mod.ModeRequest.ENABLE)
            c = counters[proto_mod.SIM_CLOCK_ID]
            counters[proto_mod.SIM_CLOCK_ID] = (c + 1) % 15
            send(proto_mod.SIM_CLOCK_ID, codec.encode_clock(c, k))
            for fid, data in zip(proto_mod.SENSOR_IDS, codec.encode_input(k % 15, raws[k % len(raws)]), strict=True):
                send(fid, data)
            bus.advance(t + ts)
            for w in bus.drain_wire():
                msg = fw_bus.recv(timeout=0) if fw_bus is not None else w.msg
                if msg is None or msg.arbitration_id != w.msg.arbitration_id or bytes(msg.data) != bytes(w.msg.data):
                    raise HilError(f"{kind}: the virtual bus lost or changed a frame at step {k}")
                if not reaches_core(msg):
                    continue
                fid, data = msg.arbitration_id, bytes(msg.data)
                rep.frames += 1
                prog.frame(fid, data, msg.is_extended_id, msg.is_remote_frame)
                want = model.on_frame(fid, data, extended=msg.is_extended_id, remote=msg.is_remote_frame)
                got = fw.send(fid, data, extended=msg.is_extended_id, remote=msg.is_remote_frame)
                model_reject = REJECT_CLASSES[model.last.reject or 0] if model.last.rejected else None
                if got != want or fw.last_reject != model_reject:
                    rep.mismatches += 1
                    if len(rep.examples) < 5:
                        rep.examples.append(f"step {k} {fid:03X} {data.hex()}: C {got} vs model {want}")
                built_invalid = w.origin != "own" or (w.corrupted and not w.valid)
                if built_invalid:
                    rep.built_invalid += 1
                    if fw.last_reject is not None and model.last.rejected:
                        rep.detected += 1
                    else:
                        rep.false_accepts += 1
                        if len(rep.examples) < 5:
                            rep.examples.append(f"false accept step {k} {fid:03X} {data.hex()} ({w.origin})")
            rep.steps = k + 1
        finish_segment()
    finally:
        bus.shutdown()
        if fw_bus is not None:
            fw_bus.shutdown()
    st = bus.stats
    rep.injected = st.injected
    rep.undetectable = st.corrupted_valid + st.delayed + st.reordered
    rep.wall_s = time.monotonic() - t0
    if prog.unmapped:
        rep.examples.append(f"{prog.unmapped} frames not representable in the replay program")
    return rep


def run_campaign(
    *,
    faults: int = 100_000,
    kinds: Iterable[tuple[str, str]] = CAMPAIGN,
    seed: int = 1,
    segment_steps: int = 4000,
    max_steps: int = 40_000,
    interface: str = "virtual",
    sanitizer: bool = True,
    library: Path | None = None,
) -> dict[str, Any]:
    """Inject at least ``faults`` faults, spread over ``kinds``, into the in-process core; the report per kind.

    Each kind runs until it has injected its share (``faults / len(kinds)``) or ``max_steps``;
    every ``segment_steps`` steps the firmware is killed and booted afresh (which the model follows). With
    ``sanitizer``, every wire stream is replayed through the UBSan + ASan build as well.
    """
    from twmr.control.designfile import load_design, scenario_design
    from twmr.fixedpoint.formats import fixed_point_design
    from twmr.sim.scenarios import scenario

    kinds = list(kinds)
    fx = fixed_point_design(scenario_design(load_design(), scenario("case3-matched")))
    raws = trajectory(1001)
    fw = InProcessFirmware(library)
    share = math.ceil(faults / len(kinds))
    reports: list[KindReport] = []
    programs: list[bytes] | None = [] if sanitizer else None
    t0 = time.monotonic()
    for i, (kind, spec) in enumerate(kinds):
        reports.append(_run_kind(kind, spec, raws=raws, faults=share, max_steps=max_steps, seed=seed + i,
                                 segment_steps=segment_steps, fw=fw, fx=fx, programs=programs,
                                 interface=interface))  # fmt: skip
    wall = time.monotonic() - t0
    out: dict[str, Any] = {
        "kinds": [r.to_dict() for r in reports],
        "injected": sum(r.injected for r in reports),
        "built_invalid": sum(r.built_invalid for r in reports),
        "detected": sum(r.detected for r in reports),
        "false_accepts": sum(r.false_accepts for r in reports),
        "undetectable": sum(r.undetectable for r in reports),
        "mismatches": sum(r.mismatches for r in reports),
        "steps": sum(r.steps for r in reports),
        "frames": sum(r.frames for r in reports),
        "wall_s": round(wall, 2),
        "interface": interface,
    }
    if programs is not None:
        out["sanitizer"] = sanitizer_replay(programs)
    return out


def _chunks(programs: Sequence[bytes]) -> list[bytes]:
    """Split programs longer than the replay harness reads into whole-record pieces (each boots afresh)."""
    out = []
    record = 10
    per = (FUZZ_PROGRAM_MAX - 1) // record * record
    for p in programs:
        body = p[1:]
        for i in range(0, len(body), per):
            out.append(p[:1] + body[i : i + per])
    return out


def sanitizer_replay(programs: Sequence[bytes], exe: Path | None = None) -> dict[str, Any]:
    """Replay the wire streams through the UBSan + ASan build of the fuzz harness (its oracle checks each frame)."""
    import tempfile

    path = exe or REPLAY_ASAN
    if not path.exists():
        build()
    chunks = _chunks(programs)
    with tempfile.TemporaryDirectory(prefix="twmr-inproc-") as tmp:
        files = []
        for i, p in enumerate(chunks):
            f = Path(tmp) / f"p{i}.bin"
            f.write_bytes(p)
            files.append(str(f))
        t0 = time.monotonic()
        r = subprocess.run([str(path), *files], capture_output=True, text=True, timeout=600)
        wall = time.monotonic() - t0
    verdicts = sum(1 for ln in r.stdout.splitlines() if ln.startswith("V "))
    bad = r.returncode != 0 or "runtime error" in r.stderr or "oracle violated" in r.stderr or "Sanitizer" in r.stderr
    return {"programs": len(chunks), "frames": verdicts, "ok": not bad, "wall_s": round(wall, 2),
            "stderr": r.stderr.strip()[-400:] if bad else ""}  # fmt: skip


def table(report: dict[str, Any]) -> str:
    """The per-kind report as a Markdown table."""
    head = ("kind", "spec", "steps", "injected", "built invalid", "detected", "false accepts",
            "undetectable by design", "lost (window)", "C/model mismatches")  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in report["kinds"]:
        spec = r["spec"] if len(r["spec"]) < 40 else r["spec"][:37] + "..."
        vals = (r["kind"], f"`{spec}`", r["steps"], r["injected"], r["built_invalid"], r["detected"],
                r["false_accepts"], r["undetectable"], r["lost_frames"], r["mismatches"])  # fmt: skip
        lines.append("| " + " | ".join(str(v) for v in vals) + " |")
    lines.append(f"| **total** | | {report['steps']} | {report['injected']} | {report['built_invalid']} | "
                 f"{report['detected']} | {report['false_accepts']} | {report['undetectable']} | | "
                 f"{report['mismatches']} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m twmr.target.inproc``: run the campaign, print the table, exit 1 on a false accept or mismatch."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m twmr.target.inproc", description=__doc__.split("\n\n")[0])
    p.add_argument("--faults", type=int, default=100_000, help="faults to inject in all (default 100000)")
    p.add_argument("--seed", type=int, default=1, help="seed of the fault RNGs (default 1)")
    p.add_argument("--no-sanitizer", action="store_true", help="skip the UBSan + ASan replay")
    p.add_argument("--interface", choices=("virtual", "wire"), default="virtual",
                   help="virtual: python-can virtual buses between injector and firmware (default); wire: the "
                        "injector's wire frames handed over directly (faster)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="the report as JSON")
    args = p.parse_args(argv)
    build()
    report = run_campaign(faults=args.faults, seed=args.seed, sanitizer=not args.no_sanitizer,
                          interface=args.interface)  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(table(report))
        san = report.get("sanitizer")
        print(f"\n{report['injected']} faults injected in {report['wall_s']} s ({report['steps']} steps, "
              f"{report['frames']} frames to the core)" + (f"; sanitizer replay: {san['frames']} frames, "
              f"{'ok' if san['ok'] else 'FAILED'} in {san['wall_s']} s" if san else ""))  # fmt: skip
    san = report.get("sanitizer") or {"ok": True}
    failed = report["false_accepts"] or report["mismatches"] or not san["ok"] or report["injected"] < args.faults
    if failed:
        print("twmr: error: the in-process campaign failed its rules", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())


def odrive_traffic(bus: BusConfig, steps: int, seed: int) -> Iterable[Frame]:
    """Seeded frames of the ODrive profile for a core/model comparison (``twmr verify`` on such a design).

    Per period: SimClock, each axis' Get_Encoder_Estimates (90 %; 5 % of positions a special float32:
    NaN, inf, a denormal, the largest finite, -0, 0), Heartbeats every 20 periods (3 % of them with an axis
    error), HostCommand requests (every 100 periods CLEAR_FAULT then ENABLE; now and then any), junk (an
    unknown command of a node, a short Heartbeat, an IMU Sample with a bad CRC), then an IMU Sample (mostly
    small channels, 5 % of them anywhere in the int16 range).
    """
    import random

    from twmr.wire import imuframe, odrive

    rng = random.Random(seed)
    codec = proto_mod.protocol()
    nodes = (bus.left_node_id, bus.right_node_id)
    specials = (0x7FC00000, 0x7F800000, 0x00000001, 0x7F7FFFFF, 0x80000000, 0)
    requests = (1, 2, 3, 0, 4)
    counters = [0, 0, 0]  # HostCommand, SimClock, IMU Sample

    def nxt(i: int) -> int:
        c = counters[i]
        counters[i] = (c + 1) % 15
        return c

    yield proto_mod.HOST_COMMAND_ID, codec.encode_command(nxt(0), 1)  # ENABLE right away
    for k in range(steps):
        yield proto_mod.SIM_CLOCK_ID, codec.encode_clock(nxt(1), k)
        for node in nodes:
            if rng.random() < 0.9:
                pos = rng.choice(specials) if rng.random() < 0.05 else odrive.f32_bits(rng.uniform(-50, 50))
                vel = odrive.f32_bits(rng.uniform(-30, 30))
                yield odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES), odrive.encode_encoder_estimates(pos, vel)
        if k % 20 == 0:  # ODrive's 100 ms heartbeat at Ts = 5 ms, now and then with an axis error
            for node in nodes:
                err = odrive.AxisError.MISSING_INPUT if rng.random() < 0.03 else 0
                yield odrive.frame_id(node, odrive.HEARTBEAT), odrive.encode_heartbeat(err, 8)
        if k % 100 in (50, 51):  # recover from whatever fault: CLEAR_FAULT, then ENABLE
            yield proto_mod.HOST_COMMAND_ID, codec.encode_command(nxt(0), 3 if k % 100 == 50 else 1)
        elif rng.random() < 0.01:
            yield proto_mod.HOST_COMMAND_ID, codec.encode_command(nxt(0), rng.choice(requests))
        if rng.random() < 0.03:
            junk = rng.randrange(3)
            if junk == 0:
                yield odrive.frame_id(nodes[0], 0x17), bytes(8)
            elif junk == 1:
                yield odrive.frame_id(nodes[0], odrive.HEARTBEAT), bytes(4)
            else:
                bad = bytearray(imuframe.encode(counters[2], 1, 2, 3))
                bad[0] ^= 0x01
                yield imuframe.IMU_SAMPLE_ID, bytes(bad)
        span = 32768 if rng.random() < 0.05 else 300  # mostly a robot near upright (RUN lasts), now and then anything
        gy, gz, ax = (rng.randrange(-span, span) for _ in range(3))
        yield imuframe.IMU_SAMPLE_ID, imuframe.encode(nxt(2), gy, gz, ax)
