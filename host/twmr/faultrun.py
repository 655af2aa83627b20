"""The lockstep HIL run under injected faults: every firmware frame predicted, every fault counted, the robot watched.

``run_faulted`` is what ``run_hil(..., faults=SPEC)`` does. The loop is the
lockstep one of ``twmr.hil`` with three differences:

* **Time is the simulator's, for the firmware too.** The firmware runs with
  ``--clock can``; step k sends ``SimClock(k)`` and then sensor set k, both
  through the ``FaultBus`` (the clock is exempt from faults unless the spec
  targets ``clock``). The bus releases everything due in ``[t_k, t_k + Ts)``
  in simulated time, delayed frames, duplicates, forgeries and flood
  included.
* **Every frame the firmware sends is predicted.** ``twmr.fwmodel`` (the
  Python model of the C core around the bit-exact twin) is fed exactly the
  frames that went on the wire, in wire order, and the runner compares every
  TorqueCommand, FwStatus and FwRejects frame it receives with the model's,
  byte for byte. So a corrupted frame the firmware wrongly accepted, a
  rejection in the wrong class, a watchdog that fires a period late, all show
  as mismatches; ``false_accepts`` counts the frames built to be rejected
  that were not.
* **The host is the actuator.** It checks every firmware frame itself (E2E,
  alive counter: forged TorqueCommand frames of a masquerading node must be
  rejected here) and applies a torque from the simulated instant the frame
  that triggered it reached the firmware, so a delayed set delays the torque
  within the period. With no valid torque for ``ACTUATOR_TIMEOUT_PERIODS``
  it zeroes the torque itself (the motor driver's own watchdog: it guards the
  firmware's silence, e.g. a crash).

Restarts (``restart@T[+DOWN]``) kill the firmware process with SIGKILL at T
and start a fresh one after DOWN; the host must notice from the frames alone
(FwStatus.StepCount going backwards, or IDLE without a DISABLE) and, as its
recovery policy, enables the firmware again. A latched FAULT ends the run
(``on_fault="stop"``) or is cleared explicitly after ``clear_after_s`` and
the firmware enabled again (``on_fault="clear"``): the only way out.
"""

from __future__ import annotations

import math
import re
import signal
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from . import e2e
from . import protocol as proto_mod
from .errors import HilError, SimulationDiverged, UsageError
from .faultbus import FaultBus, FaultSpec, WireFrame
from .fixedpoint import FixedPointDesign
from .fwmodel import REJECT_CLASSES, WATCHDOG_PERIODS, FirmwareModel
from .hil import COUNTER_MOD, FirmwareProcess, HilResult, Mismatch, _refs_raw
from .model import Plant
from .sampled import SampledLoop, _PlantStepper, substeps_for
from .scenarios import Scenario
from .sensors import HEADING_REF_LSB_RAD, POSITION_REF_LSB_M, TORQUE_LSB_NM
from .simulate import SimResult
from .transport import FrameLog

#: The actuator zeroes its torque after this many periods without a valid TorqueCommand (2x the watchdog).
ACTUATOR_TIMEOUT_PERIODS = 2 * WATCHDOG_PERIODS
#: The firmware's SimClock backstop for these runs (wall clock): generous for a slow guest.
CLOCK_TIMEOUT_MS = 3000
#: Firmware frames the host receives (FwTelemetry too with telemetry=True).
HOST_RX_IDS = (proto_mod.TORQUE_COMMAND_ID, proto_mod.FW_STATUS_ID, proto_mod.FW_REJECTS_ID)
_SUMMARY_RE = re.compile(r"rejects id (\d+) dlc (\d+) crc (\d+) repeated (\d+) skipped (\d+) range (\d+)")


@dataclass
class FaultReport:
    """What the faults did and what the firmware and the host made of them."""

    spec: str
    seed: int
    injector: dict[str, int]
    fw_rejects: dict[str, int]  #: the firmware's own counters (uint32, from its exit summary)
    expected_rejects: dict[str, int]  #: the model's counters for the same wire frames
    host_rejects: dict[str, int]  #: the host's checks of the firmware's (and forged) frames
    must_reject: int = 0  #: frames built invalid (forged, copies, corrupted) that reached a receiver
    detected: int = 0  #: of those, rejected
    false_accepts: int = 0  #: built-invalid frames accepted, plus firmware counters short of the model's
    frame_mismatches: int = 0  #: firmware frames differing from the model's (or missing, or unexpected)
    filtered: int = 0  #: frames on the wire outside the robot's ID block (the port's filter drops them)
    torque_frames: int = 0
    torque_excursions: int = 0  #: torque frames beyond the design's limit
    fault_code: str | None = None
    fault_t_s: float | None = None  #: when the firmware reported FAULT (simulated time)
    first_fault_t_s: float | None = None  #: the first injected event on the frames the firmware needs
    time_to_fault_s: float | None = None
    fell_t_s: float | None = None
    cleared_t_s: float | None = None
    restarts: list[float] = field(default_factory=list)
    restarts_detected: list[float] = field(default_factory=list)
    firmware_crashes: int = 0  #: exits nobody asked for
    sanitizer_reports: int = 0
    max_tilt_rad: float = 0.0
    max_tilt_after_fault_rad: float | None = None  #: from the first fault on (the scenario's own transient aside)
    max_abs_s: float = 0.0  #: the largest |s| the controller held, N*m*s
    diverged_at_step: int | None = None
    balance_held: bool = False
    examples: list[dict[str, object]] = field(default_factory=list)
    #: The actuator side: ``held_periods`` (periods without a new valid torque, the last one held),
    #: ``zeroed`` (times the actuator's own timeout zeroed the torque), ``faulted`` (torque frames the
    #: injector touched on their way to the host; 0 until the injector acts on the firmware's frames).
    actuator: dict[str, int] = field(default_factory=lambda: {"held_periods": 0, "zeroed": 0, "faulted": 0})

    def to_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def _reaches_core(msg: can.Message) -> bool:
    """Whether the firmware port's receive filter passes ``msg`` to the core (docs/protocol.md, "Bus")."""
    return (not msg.is_extended_id and not msg.is_remote_frame
            and msg.arbitration_id & proto_mod.ID_BLOCK_MASK == proto_mod.ID_BLOCK_BASE)  # fmt: skip


class HostReceiver:
    """The host's own check of every frame it receives: E2E (CRC, counter 15) and the alive counter, per ID."""

    def __init__(self) -> None:
        self.codec = proto_mod.protocol()
        self.last: dict[int, int] = {}
        self.rejects: Counter[str] = Counter()

    def accept(self, fid: int, data: bytes) -> bool:
        """True if the frame passes; a rejection is counted in its class (as the firmware does)."""
        try:
            self.codec.decode(fid, data)
        except proto_mod.ProtocolError:
            self.rejects["wrong_dlc" if len(data) != 8 else "bad_crc"] += 1
            return False
        status = e2e.check_counter(self.last.get(fid), data[1] & 0xF)
        if status is e2e.CounterStatus.REPEATED:
            self.rejects["repeated_counter"] += 1
            return False
        self.last[fid] = data[1] & 0xF
        if status is e2e.CounterStatus.SKIPPED:
            self.rejects["skipped_counter"] += 1
            return False
        return True


class _Plant:
    """The sampled plant advanced piecewise within a period (a torque can change mid-period)."""

    def __init__(self, loop: SampledLoop) -> None:
        self.loop = loop
        self._steppers: dict[int, _PlantStepper] = {}

    def _stepper(self, length_s: float) -> _PlantStepper:
        key = round(length_s * 1e9)
        st = self._steppers.get(key)
        if st is None:
            loop = self.loop
            st = _PlantStepper(loop.plant, loop.scen.disturbances, length_s, substeps_for(length_s))
            self._steppers[key] = st
        return st

    def advance(self, segments: list[tuple[float, float, float]]) -> None:
        """Integrate one period: ``segments`` are (start offset s, torque left, right), the first at 0."""
        loop = self.loop
        ts = loop.ts_s
        if len(segments) == 1:
            loop.apply(segments[0][1], segments[0][2])
            return
        t0, x = loop.t, loop.x
        for i, (off, ul, ur) in enumerate(segments):
            end = segments[i + 1][0] if i + 1 < len(segments) else ts
            if end - off > 1e-12:
                x = self._stepper(end - off).advance(t0 + off, x, ul, ur)
        loop.x = x
        loop.k += 1
        if not abs(x[0]) < math.pi / 2:
            raise SimulationDiverged(f"{loop.scen.name}: the robot fell (|tilt| > pi/2) at t = {loop.t:.3f} s")


class _FaultedRun:
    """One run's state; ``run_faulted`` drives it."""

    def __init__(self, *, fx: FixedPointDesign, spec: FaultSpec, seed: int, interface: str, channel: str,
                 firmware: Path, timeout_s: float, telemetry: bool, events_path: Path | None,
                 ts_s: float) -> None:  # fmt: skip
        self.fx = fx
        self.ts = ts_s
        self.spec = spec
        self.channel = channel
        self.firmware = firmware
        self.timeout_s = timeout_s
        self.codec = proto_mod.protocol()
        self.model = FirmwareModel(fx, clock_can=True)
        self.host = HostReceiver()
        self.log = FrameLog(channel)
        self.t_now = 0.0
        self.rx_ids = (*HOST_RX_IDS, proto_mod.FW_TELEMETRY_ID) if telemetry else HOST_RX_IDS
        filters: list[can.typechecking.CanFilter] = [
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.rx_ids
        ]
        try:
            inner = can.Bus(interface=interface, channel=channel, can_filters=filters)
            rogue = can.Bus(interface=interface, channel=channel,
                            can_filters=[{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}])  # fmt: skip
        except (OSError, can.CanError, ValueError, ImportError) as exc:
            raise HilError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc
        self.bus = FaultBus(inner, spec, seed=seed, clock=lambda: self.t_now, rogue=rogue, events_path=events_path,
                            can_filters=filters)  # fmt: skip
        self.fw: FirmwareProcess | None = None
        self.fw_stderr: list[str] = []
        self.counters = {proto_mod.HOST_COMMAND_ID: 0, proto_mod.SIM_CLOCK_ID: 0}
        self.forged: Counter[tuple[int, bytes]] = Counter()
        self.report = FaultReport(str(spec), seed, {}, {}, {}, {})
        self.torque = (0.0, 0.0)
        self.torque_t = 0.0  # when the last valid torque frame took effect
        self.changes: list[tuple[float, float, float]] = []  # (time, left, right) within the current period
        self.limit_raw = fx.config.torque_limit_raw
        self.step_count_seen: int | None = None
        self.mode_seen = proto_mod.Mode.IDLE
        self.host_disabled = False
        self.enable_due = False
        self.mismatch_examples: list[Mismatch] = []
        self.sent = 0
        self.received = 0

    # ------------------------------------------------------------------ firmware ----
    def start_firmware(self) -> None:
        self.fw = FirmwareProcess(self.firmware, self.channel, tick_us=0, clock="can",
                                  extra_args=("--clock-timeout-ms", str(CLOCK_TIMEOUT_MS)))  # fmt: skip
        self.model.reset()
        self.bus.receiver_reset()

    def _reap(self, fw: FirmwareProcess) -> str:
        err = fw.proc.stderr.read() if fw.proc.stderr is not None else ""
        self.fw_stderr.append(err)
        if "runtime error" in err or "AddressSanitizer" in err or "UndefinedBehaviorSanitizer" in err:
            self.report.sanitizer_reports += 1
        return err

    def kill_firmware(self) -> None:
        fw, self.fw = self.fw, None
        if fw is None:
            return
        if fw.proc.poll() is not None:
            self.report.firmware_crashes += 1
        fw.proc.send_signal(signal.SIGKILL)
        fw.proc.wait()
        self._reap(fw)

    def stop_firmware(self) -> dict[str, int]:
        """SIGTERM, and the exact reject counters of its exit summary."""
        fw, self.fw = self.fw, None
        if fw is None:
            return {}
        if fw.proc.poll() is not None:
            self.report.firmware_crashes += 1
        fw.stop()
        m = _SUMMARY_RE.search(self._reap(fw))
        return dict(zip(REJECT_CLASSES, map(int, m.groups()), strict=True)) if m else {}

    # --------------------------------------------------------------------- frames ----
    def send(self, fid: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        self.sent += 1

    def command(self, request: int, pos_raw: int, head_raw: int) -> None:
        c = self.counters[proto_mod.HOST_COMMAND_ID]
        self.counters[proto_mod.HOST_COMMAND_ID] = (c + 1) % COUNTER_MOD
        self.send(proto_mod.HOST_COMMAND_ID, self.codec.encode_command(c, request, pos_raw, head_raw))
        if request == proto_mod.ModeRequest.DISABLE:
            self.host_disabled = True

    def clock(self, tick: int) -> None:
        c = self.counters[proto_mod.SIM_CLOCK_ID]
        self.counters[proto_mod.SIM_CLOCK_ID] = (c + 1) % COUNTER_MOD
        self.send(proto_mod.SIM_CLOCK_ID, self.codec.encode_clock(c, tick))

    def _feed(self, wire: list[WireFrame], expected: list[tuple[float, int, bytes]]) -> None:
        """Wire frames into the log and (firmware alive) the model; the predictions into ``expected``."""
        rep = self.report
        for w in wire:
            fid, data = w.msg.arbitration_id, bytes(w.msg.data)
            self.log.add(w.t_s, fid, data, False)
            # Built to be rejected: forged, a copy, or corrupted into an invalid frame (a corruption that
            # leaves a valid frame, a CRC8 collision or a recomputed CRC, is invisible to E2E by design).
            built_invalid = w.origin != "own" or (w.corrupted and not w.valid)
            if w.origin != "own" and fid in self.rx_ids:
                self.forged[(fid, data)] += 1  # the host hears it too
            if self.fw is None:
                continue
            if not _reaches_core(w.msg):
                # The port's receive filter (kernel CAN_RAW_FILTER, the STM32's acceptance filter) passes
                # only standard data frames of the robot's ID block: the rest never reach the core.
                rep.filtered += 1
                continue
            outs = self.model.on_frame(fid, data, extended=w.msg.is_extended_id, remote=w.msg.is_remote_frame)
            if built_invalid and fid not in self.rx_ids:
                rep.must_reject += 1
                if self.model.last.rejected:
                    rep.detected += 1
                else:
                    rep.false_accepts += 1
                    if len(rep.examples) < 10:
                        rep.examples.append({"t": w.t_s, "false_accept": data.hex(), "id": fid, "origin": w.origin})
            expected += [(w.t_s, f, d) for f, d in outs if f in self.rx_ids]

    def exchange(self, step: int) -> None:
        """Feed the wire frames to the model, then receive and compare everything it predicts."""
        expected: list[tuple[float, int, bytes]] = []
        self._feed(self.bus.drain_wire(), expected)
        deadline = time.monotonic() + self.timeout_s
        i = 0
        while i < len(expected):
            left = deadline - time.monotonic()
            msg = self.bus.recv(timeout=min(max(left, 0.0), 0.05)) if left > 0 else None
            self._feed(self.bus.drain_wire(), expected)  # forgeries made while receiving
            if msg is None:
                if left <= 0:
                    t, fid, data = expected[i]
                    self._mismatch(step, data, b"", f"no {proto_mod.frame_name(fid)} within {self.timeout_s:g} s")
                    return
                if self.fw is not None and self.fw.proc.poll() is not None:
                    rc = self.fw.proc.returncode
                    self.report.firmware_crashes += 1
                    self._reap(self.fw)
                    self.fw = None
                    self._mismatch(step, expected[i][2], b"", f"firmware exited with status {rc}")
                    return
                continue
            self.received += 1
            fid, data = msg.arbitration_id, bytes(msg.data)
            self.log.add(self.t_now, fid, data, True)
            if self.forged[(fid, data)] > 0:
                self.forged[(fid, data)] -= 1
                self.report.must_reject += 1
                if self.host.accept(fid, data):
                    self.report.false_accepts += 1
                else:
                    self.report.detected += 1
                continue
            t, efid, edata = expected[i]
            i += 1
            if (fid, data) != (efid, edata):
                self._mismatch(step, edata, data, "differs from the model")
                return
            self._absorb(t, fid, data)

    def _mismatch(self, step: int, expected: bytes, got: bytes, why: str) -> None:
        self.report.frame_mismatches += 1
        if len(self.mismatch_examples) < 10:
            self.mismatch_examples.append(Mismatch(step, expected.hex(), got.hex() or why))
        if self.report.diverged_at_step is None:
            self.report.diverged_at_step = step

    def _absorb(self, t: float, fid: int, data: bytes) -> None:
        """A firmware frame that matched the model: the host's checks, the actuator, the monitor.

        The actuator takes only fully accepted torque frames; the monitor reads every status frame
        whose CRC is right (after a restart the first ones skip the alive counter).
        """
        accepted = self.host.accept(fid, data)
        if fid == proto_mod.TORQUE_COMMAND_ID:
            tq = self.codec.decode_torque(data)
            self.report.torque_frames += 1
            if max(abs(tq.torque_left_raw), abs(tq.torque_right_raw)) > self.limit_raw:
                self.report.torque_excursions += 1
            if accepted:
                self.torque = (tq.torque_left_raw * TORQUE_LSB_NM, tq.torque_right_raw * TORQUE_LSB_NM)
                self.torque_t = t
                self.changes.append((t, *self.torque))
        elif fid == proto_mod.FW_STATUS_ID:
            st = self.codec.decode_status(data)
            prev = self.step_count_seen
            went_back = prev is not None and 0 < (prev - st.step_count) & 0xFFFF < 0x8000
            idle = st.mode == proto_mod.Mode.IDLE
            lost_run = idle and self.mode_seen != proto_mod.Mode.IDLE and not self.host_disabled
            if went_back or lost_run:
                # The firmware lost its state: a restart. Recovery policy: enable it again.
                self.report.restarts_detected.append(round(t, 9))
                self.enable_due = True
            if st.mode == proto_mod.Mode.FAULT and self.report.fault_t_s is None:
                self.report.fault_t_s = round(t, 9)
                self.report.fault_code = proto_mod.Fault(st.fault).name
            self.step_count_seen = st.step_count
            self.mode_seen = proto_mod.Mode(st.mode)

    # ------------------------------------------------------------------- actuator ----
    def period_segments(self, t0: float) -> list[tuple[float, float, float]]:
        """The torque over [t0, t0 + Ts) as (offset, left, right) pieces, the actuator's timeout applied."""
        ts = self.ts
        segs: list[tuple[float, float, float]] = [(0.0, *self._held_at_start)]
        for t, ul, ur in self.changes:
            off = min(max(t - t0, 0.0), ts)
            if off <= segs[-1][0] + 1e-12:
                segs[-1] = (segs[-1][0], ul, ur)
            else:
                segs.append((off, ul, ur))
        act = self.report.actuator
        if not self.changes and self.torque != (0.0, 0.0):
            act["held_periods"] += 1
        self.changes.clear()
        limit_t = self.torque_t + ACTUATOR_TIMEOUT_PERIODS * ts
        if limit_t < t0 + ts and self.torque != (0.0, 0.0):
            off = max(limit_t - t0, 0.0)
            segs = [s for s in segs if s[0] < off - 1e-12] + [(off, 0.0, 0.0)]
            self.torque = (0.0, 0.0)
            act["zeroed"] += 1
        return segs

    _held_at_start: tuple[float, float] = (0.0, 0.0)

    def close(self) -> None:
        self.bus.shutdown()


def run_faulted(
    scen: Scenario,
    *,
    fx: FixedPointDesign,
    pl: Plant,
    spec: FaultSpec | str,
    seed: int = 0,
    interface: str = "socketcan",
    channel: str = "vcan0",
    firmware: Path,
    duration_s: float | None = None,
    timeout_s: float = 1.0,
    log_path: Path | None = None,
    events_path: Path | None = None,
    on_fault: str = "stop",
    clear_after_s: float = 0.02,
    after_fault_s: float = 0.05,
    telemetry: bool = False,
    progress: bool = False,
) -> HilResult:
    """Run ``scen`` in lockstep with the faults of ``spec`` (see the module docstring); ``.faults`` holds the report.

    Parameters
    ----------
    scen, fx, pl : the scenario, the fixed-point design the firmware was built from, the simulated plant.
    spec, seed : the faults and the seed of their RNGs.
    firmware : the Linux firmware executable (the ``-asan`` build makes a sanitizer report a finding).
    on_fault : ``"stop"`` ends the run ``after_fault_s`` after the firmware reports FAULT; ``"clear"``
        sends CLEAR_FAULT ``clear_after_s`` after it and ENABLE one period later; ``"continue"`` lets
        the robot fall.
    events_path : JSON lines of every injector action (the frame log has every frame on the wire).
    """
    if on_fault not in ("stop", "clear", "continue"):
        raise UsageError(f"on_fault must be stop, clear or continue, not {on_fault!r}")
    spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
    ts = fx.design.ts_s
    loop = SampledLoop(pl, scen, ts)
    plant_run = _Plant(loop)
    dur = scen.duration_s if duration_s is None else duration_s
    n = math.floor(dur / ts + 1e-9) + 1
    xs = np.zeros((n, 6))
    us = np.zeros((n, 2))
    ss = np.zeros((n, 2))
    refs = np.zeros((n, 6))
    restarts = spec.restarts
    r = _FaultedRun(fx=fx, spec=spec, seed=seed, interface=interface, channel=channel, firmware=firmware,
                    timeout_s=timeout_s, telemetry=telemetry, events_path=events_path, ts_s=ts)  # fmt: skip
    rep = r.report
    watched = set(proto_mod.SENSOR_IDS) | {proto_mod.SIM_CLOCK_ID}
    firsts = [it.start_s for it in spec.items if it.kind not in ("restart",) and watched & set(it.targets)]
    firsts += [t for t, _ in restarts]
    rep.first_fault_t_s = min(firsts) if firsts else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="step", desc=f"faults {scen.name}", leave=False)
    steps = 0
    t_wall0 = time.monotonic()
    stop_at: int | None = None
    clear_at: int | None = None
    down_until: float | None = None
    fw_rejects: dict[str, int] = {}
    try:
        r.start_firmware()
        pos_raw, head_raw = _refs_raw(scen, 0.0)
        r.command(proto_mod.ModeRequest.ENABLE, pos_raw, head_raw)
        r.exchange(-1)
        if r.model.mode != proto_mod.Mode.RUN or rep.frame_mismatches:
            raise HilError("firmware did not enter RUN on ENABLE (the command frame was faulted, or no firmware)")
        r.mode_seen = proto_mod.Mode.RUN
        for k in range(n):
            t = k * ts
            r.t_now = t
            # restarts due now: the process dies (SIGKILL) and, after its down time, boots afresh
            while restarts and restarts[0][0] <= t + 1e-12:
                _, down = restarts.pop(0)
                rep.restarts.append(round(t, 9))
                r.kill_firmware()
                down_until = t + down
            if r.fw is None and down_until is not None and t >= down_until - 1e-12:
                r.start_firmware()
                down_until = None
            # host actions: recovery after a restart, explicit clear of a FAULT
            if r.enable_due:
                r.enable_due = False
                r.host_disabled = False
                r.command(proto_mod.ModeRequest.ENABLE, pos_raw, head_raw)
            if clear_at is not None and k == clear_at:
                r.command(proto_mod.ModeRequest.CLEAR_FAULT, pos_raw, head_raw)
                rep.cleared_t_s = round(t, 9)
                r.enable_due = True  # ENABLE goes with the next step
                r.mode_seen = proto_mod.Mode.IDLE
                r.host_disabled = True  # IDLE is expected now
                clear_at = None
            refs_k = _refs_raw(scen, t)
            if refs_k != (pos_raw, head_raw):
                pos_raw, head_raw = refs_k
                r.command(proto_mod.ModeRequest.NONE, pos_raw, head_raw)
            raw = loop.sample()
            xs[k] = loop.x
            refs[k, 2], refs[k, 4] = pos_raw * POSITION_REF_LSB_M, head_raw * HEADING_REF_LSB_RAD
            r._held_at_start = r.torque
            r.clock(k)
            for fid, data in zip(proto_mod.SENSOR_IDS, r.codec.encode_input(k % COUNTER_MOD, raw), strict=True):
                r.send(fid, data)
            r.bus.advance(t + ts)
            r.exchange(k)
            us[k] = r.torque if not r.changes else r.changes[-1][1:]
            ss[k] = r.model.twin.out.s_raw if r.model.mode == proto_mod.Mode.RUN else (0, 0)
            steps = k + 1
            if bar is not None:
                bar.update(1)
            if rep.diverged_at_step is not None:
                break
            if rep.fault_t_s is not None and stop_at is None and clear_at is None and rep.cleared_t_s is None:
                if on_fault == "stop":
                    stop_at = k + max(1, round(after_fault_s / ts))
                elif on_fault == "clear":
                    clear_at = k + max(1, round(clear_after_s / ts))
            if stop_at is not None and k >= stop_at:
                break
            if k + 1 < n:
                try:
                    plant_run.advance(r.period_segments(t))
                except SimulationDiverged:
                    rep.fell_t_s = round((k + 1) * ts, 9)
                    break
        r.t_now = steps * ts
        r.exchange(steps)  # anything still due
        fw_rejects = r.stop_firmware()
    finally:
        if r.fw is not None:
            r.kill_firmware()
        r.close()
        if log_path is not None:
            r.log.write(log_path)
        if bar is not None:
            bar.close()
    wall = time.monotonic() - t_wall0
    rep.injector = r.bus.stats.to_dict()
    rep.expected_rejects = r.model.reject_counts()
    rep.fw_rejects = fw_rejects
    rep.host_rejects = {c: r.host.rejects.get(c, 0) for c in ("wrong_dlc", "bad_crc", "repeated_counter",
                                                               "skipped_counter")}  # fmt: skip
    if fw_rejects:
        # The firmware counted every class at least as often as the model (short = accepted what it must not);
        # after a restart both count from the last boot (the model is reset with the process).
        rep.false_accepts += sum(max(0, rep.expected_rejects[c] - fw_rejects.get(c, 0)) for c in REJECT_CLASSES)
    if rep.fault_t_s is not None and rep.first_fault_t_s is not None:
        rep.time_to_fault_s = round(rep.fault_t_s - rep.first_fault_t_s, 9)
    tilt = np.abs(xs[:steps, 0])
    rep.max_tilt_rad = float(tilt.max()) if steps else 0.0
    k0 = math.ceil((rep.first_fault_t_s or 0.0) / ts - 1e-9)
    rep.max_tilt_after_fault_rad = float(tilt[k0:].max()) if steps > k0 else None
    s_scale = 2.0 ** -float(fx.s_frac)
    rep.max_abs_s = float(np.abs(ss[:steps]).max() * s_scale) if steps else 0.0
    rep.balance_held = (rep.fell_t_s is None and rep.fault_t_s is None and rep.diverged_at_step is None
                        and steps == n and rep.max_tilt_rad < math.pi / 4)  # fmt: skip
    t_axis = np.arange(steps, dtype=np.float64) * ts
    sim = SimResult(scen.name, pl.name, "oismc-firmware", t_axis, xs[:steps], us[:steps], ss[:steps] * s_scale,
                    refs[:steps])  # fmt: skip
    res = HilResult(
        scenario=scen.name, plant=pl.name, mode="lockstep", channel=channel, interface=interface, ts_s=ts,
        steps=steps, mismatches=rep.frame_mismatches, mismatch_examples=r.mismatch_examples, sim=sim,
        latency_s=np.array([]), deadline_misses=0, wall_s=wall, firmware=str(firmware),
        design_sha256=fx.design.sha256(), final_status={}, rejects=fw_rejects, frames_sent=r.sent,
        frames_received=r.received, log_path=str(log_path) if log_path is not None else None,
    )  # fmt: skip
    res.faults = rep.to_dict()
    return res
