"""Hardware-in-the-loop: the C firmware closes the balance loop over CAN against the simulated plant. One loop.

``run_hil`` drives plain runs, faulted runs (``faults=SPEC``), the fault
campaign (``twmr.hil.campaign``) and runs against a firmware it did not start
(``firmware=None``: a board on the bus) with the same lockstep loop. Beside
the loop sit three parts, each replaceable:

* the **transport** (``twmr.wire.transport.open_transport``: raw SocketCAN or any
  python-can bus), optionally wrapped in the fault injector
  (``twmr.wire.faults.FaultLayer``, both directions);
* the **firmware** endpoint (``twmr.hil.firmware``: start / alive / kill / stop
  with its exit summary), or None;
* the **oracle** (``twmr.mirror.fwmodel.FirmwareModel``), fed exactly the frames
  that went on the wire, in wire order: it predicts every frame the
  firmware sends, byte for byte, and the loop compares each one it receives.

One lockstep step k (time belongs to the simulator, as in PX4 SITL; the
firmware this starts runs with ``--clock can``, so its watchdog and
heartbeat count simulated periods):

1. policy: restarts due (``restart@T``), the host's recovery (ENABLE after a
   restart, CLEAR_FAULT after a FAULT with ``on_fault="clear"``), reference
   changes (HostCommand);
2. the sensor model turns the plant state into raw integers; SimClock(k) and
   sensor set k go out (E2E-protected, alive counter k mod 15);
3. ``transport.advance(t + Ts)``: the fault layer releases what is due in the
   period (delayed frames, forgeries, floods);
4. ``exchange``: the wire frames go through the oracle; every predicted
   frame must arrive (a timeout names the step; a dead firmware is reported
   with its exit status, never a hang) and match; each goes through the
   fault layer's inbound side to the host's receiver and actuator
   (``twmr.hil.host``);
5. the plant is integrated over the period with the actuator's torque
   pieces (one piece when nothing was delayed). A fall ends the run with
   its instant in the result (``fell_t_s``), not an exception.

Realtime mode paces step k at ``t0 + k Ts`` by the wall clock instead (the
firmware ticks on its own timer), compares each TorqueCommand with the
oracle's, holds the last torque when a reply misses its deadline, and
reports latency (median, p99, max), jitter and deadline misses.

Every frame on the wire is written to a log by python-can's writers
(candump ``.log`` by default, ``.asc``/``.blf`` by suffix) with simulated
timestamps in lockstep, and a sidecar (``<log>.json``: scenario, plant,
design hash, Ts, fault spec and seed, twmr version) next to it;
``twmr.hil.replay`` checks such a log with the same oracle.

Hooks for a recorder (``on_step``): called after each step with the loop,
the step index and its simulated time; see ``HilLoop``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from twmr import __version__
from twmr.control.designfile import DesignFile, load_design, scenario_design
from twmr.errors import HilError, SimulationDiverged, UsageError
from twmr.files import REPO_ROOT
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.hil.firmware import ExitSummary, Firmware, FirmwareProcess
from twmr.hil.host import Actuator, FaultReport, HostReceiver
from twmr.hil.odrivesim import OdriveRig
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.sim.continuous import SimResult
from twmr.sim.imu import PRE_ROLL_S
from twmr.sim.plant import FloatArray, Plant, plant
from twmr.sim.sampled import SampledLoop
from twmr.sim.scenarios import Scenario, scenario
from twmr.sim.sensors import HEADING_REF_LSB_RAD, POSITION_REF_LSB_M, TORQUE_LSB_NM, RawInput
from twmr.wire import e2e as e2e
from twmr.wire import identity as identity
from twmr.wire import odrive as odrive
from twmr.wire import protocol as proto_mod
from twmr.wire.faults import FaultLayer, FaultSpec, targets_for
from twmr.wire.transport import Frame, FrameLog, Transport, open_transport

if TYPE_CHECKING:
    from twmr.hil.recording import Recorder
    from twmr.hil.remote import BusGuest

DEFAULT_FIRMWARE = REPO_ROOT / "build" / "twmr-fw-linux"
COUNTER_MOD = e2e.COUNTER_MODULUS
Mode = Literal["lockstep", "realtime"]
OnFault = Literal["stop", "clear", "continue"]
#: Where a step's time goes: sensor model, oracle (model + encode/compare), bus (sends and waiting), plant.
TIMING_PARTS = ("sensors", "oracle", "bus", "plant")
FW_IDS = (proto_mod.TORQUE_COMMAND_ID, proto_mod.FW_STATUS_ID, proto_mod.FW_TELEMETRY_ID, proto_mod.FW_REJECTS_ID)
#: The firmware's SimClock backstop in lockstep (wall clock): generous for a slow guest.
CLOCK_TIMEOUT_MS = 3000
SIDECAR_SUFFIX = ".json"


@dataclass
class Mismatch:
    """One firmware frame that differs from the oracle's (``received`` names a missing frame's reason)."""

    step: int
    expected: str
    received: str

    def to_dict(self) -> dict[str, object]:
        return {"step": self.step, "expected": self.expected, "received": self.received}


@dataclass
class HilResult:
    """What a HIL run measured; ``sim`` holds the sampled trajectory in ``SimResult`` form."""

    scenario: str
    plant: str
    mode: str
    channel: str
    interface: str
    ts_s: float
    steps: int
    mismatches: int
    mismatch_examples: list[Mismatch]
    sim: SimResult
    latency_s: FloatArray
    deadline_misses: int
    wall_s: float
    firmware: str
    design_sha256: str
    final_status: dict[str, int] = field(default_factory=dict)
    rejects: dict[str, int] = field(default_factory=dict)
    frames_sent: int = 0
    frames_received: int = 0
    log_path: str | None = None
    timing_s: dict[str, float] = field(default_factory=dict)
    fell_t_s: float | None = None  #: when the robot fell (|tilt| > pi/2), simulated time; None: it did not
    faults: dict[str, object] | None = None  #: the fault report of a run with injected faults

    @property
    def t(self) -> FloatArray:
        return self.sim.t

    @property
    def x(self) -> FloatArray:
        return self.sim.x

    @property
    def u(self) -> FloatArray:
        return self.sim.u

    def latency_summary(self) -> dict[str, float | None]:
        """Median, p99, max of the sensor-set-sent to torque-received time, and its jitter (std), in ms."""
        lat = self.latency_s * 1e3
        if lat.size == 0:
            return {"median_ms": None, "p99_ms": None, "max_ms": None, "jitter_ms": None}
        return {
            "median_ms": float(np.median(lat)),
            "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max()),
            "jitter_ms": float(lat.std()),
        }

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly summary (metrics are added by the caller, who owns the metric conventions)."""
        return {
            "scenario": self.scenario,
            "plant": self.plant,
            "mode": self.mode,
            "interface": self.interface,
            "channel": self.channel,
            "ts_s": self.ts_s,
            "steps": self.steps,
            "mismatches": self.mismatches,
            "mismatch_examples": [m.to_dict() for m in self.mismatch_examples],
            "deadline_misses": self.deadline_misses,
            "latency": self.latency_summary(),
            "wall_s": self.wall_s,
            "steps_per_s": self.steps / self.wall_s if self.wall_s > 0 else None,
            "realtime_factor": self.steps * self.ts_s / self.wall_s if self.wall_s > 0 else None,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "firmware": self.firmware,
            "design_sha256": self.design_sha256,
            "final_status": self.final_status,
            "rejects": self.rejects,
            "log": self.log_path,
            "fell_t_s": self.fell_t_s,
            "per_step_us": {k: v / self.steps * 1e6 for k, v in self.timing_s.items()} if self.steps else {},
            **({"faults": self.faults} if self.faults is not None else {}),
        }


def firmware_for(df: DesignFile) -> Path:
    """The Linux firmware generated from ``df``, built if needed.

    The committed design is ``build/twmr-fw-linux`` (``make -C firmware``); any
    other design (a scenario variant, a user's TOML) gets its constants
    generated into ``build/config-<hash>/`` and its own executable in
    ``build/fw-<hash>/``.
    """
    from twmr.target import verify as verify  # codegen machinery; imported here to keep start-up lean

    cfg = verify.config_dir(df)
    if cfg.resolve() == (REPO_ROOT / "firmware" / "generated").resolve():
        exe, make_args = DEFAULT_FIRMWARE, [f"{DEFAULT_FIRMWARE}"]
    else:
        out = REPO_ROOT / "build" / f"fw-{df.sha256()[:16]}"
        exe, make_args = out / "twmr-fw-linux", [f"BUILD={out}", f"CFG={cfg}", str(out / "twmr-fw-linux")]
    # make decides (its dependency files cover every core source and header): a check of the design's
    # config files alone ran a firmware older than the sources it was built from against today's oracle.
    cmd = ["make", "-s", "-C", str(REPO_ROOT / "firmware"), *make_args]
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise HilError(f"building the firmware for design {df.sha256()[:12]} failed: {r.stderr.strip()[-400:]}")
    return exe


def firmware_process(exe: Path, channel: str, mode: Mode, ts_s: float) -> FirmwareProcess:
    """The Linux firmware as the loop starts it: lockstep on the simulator's clock (SimClock frames, with the
    clock-lost backstop), realtime on its own timer at Ts."""
    if mode == "lockstep":
        return FirmwareProcess(exe, channel, tick_us=0, clock="can",
                               extra_args=("--clock-timeout-ms", str(CLOCK_TIMEOUT_MS)))  # fmt: skip
    return FirmwareProcess(exe, channel, tick_us=round(ts_s * 1e6))


def refs_raw(scen: Scenario, t: float) -> tuple[int, int]:
    """The scenario's position and heading references at ``t`` as the HostCommand's raw integers."""
    pos, head = scen.setpoints.at(t)
    return math.floor(pos / POSITION_REF_LSB_M + 0.5), math.floor(head / HEADING_REF_LSB_RAD + 0.5)


def _reaches_core(f: Frame) -> bool:
    """Whether the firmware port's receive filter passes ``f`` to the core (twmr profile)."""
    return odrive.port_receives(f.arbitration_id, extended=f.extended, remote=f.remote)


@dataclass
class Policy:
    """What the loop does around the control steps (the faulted-run policies; a plain run keeps the defaults).

    on_fault : when the firmware latches FAULT: ``stop`` ends the run ``after_fault_s`` later, ``clear``
        sends CLEAR_FAULT ``clear_after_s`` after it and ENABLE one period later, ``continue`` runs on.
    restarts : (time, down time) of firmware restarts (SIGKILL at the time, a fresh boot after the down time).
    record_errors : a missing frame or a firmware exit is recorded (faulted runs: findings) instead of
        raised as ``HilError`` (plain runs).
    stop_on_mismatch : the first frame that differs from the oracle ends the run.
    """

    on_fault: OnFault = "continue"
    clear_after_s: float = 0.02
    after_fault_s: float = 0.05
    restarts: list[tuple[float, float]] = field(default_factory=list)
    record_errors: bool = False
    stop_on_mismatch: bool = False


class HilLoop:
    """The one lockstep (or realtime) loop: transport, firmware endpoint, oracle, host, plant.

    Build it with ``run_hil`` (or directly, for an endpoint of your own, e.g. the tests' fake
    firmware), then ``run()``. ``on_step(loop, k, t_s)`` is called after every step (a recorder's hook).
    """

    def __init__(self, *, bus: Transport, firmware: Firmware | None, fx: FixedPointDesign, pl: Plant,
                 scen: Scenario, mode: Mode = "lockstep", duration_s: float | None = None, timeout_s: float = 1.0,
                 telemetry: bool = False, policy: Policy | None = None, report: FaultReport | None = None,
                 sim_clock: bool | None = None, progress: bool = False,
                 on_step: Callable[[HilLoop, int, float], None] | None = None) -> None:  # fmt: skip
        self.bus = bus
        self.fw = firmware
        self.fw_down = False  # True while the firmware is down: killed by the policy, or dead and reported
        self.fx = fx
        self.scen = scen
        self.mode = mode
        self.ts = fx.design.ts_s
        self.timeout_s = timeout_s
        self.policy = policy or Policy()
        self.report = report
        self.on_step = on_step
        self.progress = progress
        # Strict: the oracle knows the firmware from boot and its clock (our SimClock): every frame is
        # predicted. Loose (realtime, or a firmware we did not boot): torque frames only, counters adopted.
        self.sim_clock = (mode == "lockstep" and firmware is not None) if sim_clock is None else sim_clock
        self.strict = self.sim_clock
        self.model = FirmwareModel(fx, clock_can=self.sim_clock)
        #: IDs the fault layer may corrupt that carry no E2E (the odrive profile's CANSimple frames)
        self._unprotected = bus.spec.table.unprotected if isinstance(bus, FaultLayer) else frozenset()
        self.codec = proto_mod.protocol()
        self.host = HostReceiver()
        self.actuator = Actuator(self.ts)
        self.loop = SampledLoop(pl, scen, self.ts)
        dur = scen.duration_s if duration_s is None else duration_s
        self.n = math.floor(dur / self.ts + 1e-9) + 1
        watch = (proto_mod.TORQUE_COMMAND_ID, proto_mod.FW_STATUS_ID, proto_mod.FW_REJECTS_ID)
        self.run_ids: tuple[int, ...] = watch if report is not None else (proto_mod.TORQUE_COMMAND_ID,)
        if telemetry:
            self.run_ids = FW_IDS
        elif bus.late_filters and proto_mod.FW_STATUS_ID not in self.run_ids:
            # The final status is read after DISABLE by listening to FwStatus too; across a network a
            # heartbeat sent before that change can still be in flight: listen (and predict) all run long.
            self.run_ids = (*self.run_ids, proto_mod.FW_STATUS_ID)
        self.rx_ids: tuple[int, ...] = ()
        self.counters = {proto_mod.HOST_COMMAND_ID: 0, proto_mod.SIM_CLOCK_ID: 0}
        self.forged: Counter[tuple[int, bytes]] = Counter()
        self.mismatches: list[Mismatch] = []
        self.n_mismatch = 0
        self.diverged_at: int | None = None
        self.sent = 0
        self.received = 0
        self.t_now = 0.0
        self.status: proto_mod.StatusFrame | None = None
        self.step_count_seen: int | None = None
        self.mode_seen = proto_mod.Mode.IDLE
        self.host_disabled = False
        self.enable_due = False
        self.fault_t_s: float | None = None
        self.torque_accepted = 0
        self.latency: list[float] = []
        self.misses = 0
        self.exits: list[ExitSummary] = []
        self.timing = [0.0] * len(TIMING_PARTS)
        n = self.n
        self.xs = np.zeros((n, 6))
        self.us = np.zeros((n, 2))
        self.ss = np.zeros((n, 2))
        self.refs = np.zeros((n, 6))
        self.steps = 0
        self.fell_t_s: float | None = None
        self.wall_s = 0.0
        self.pos_raw, self.head_raw = refs_raw(scen, 0.0)
        self.fw_exit: ExitSummary | None = None
        self.limit_raw = fx.config.torque_limit_raw
        # The bus profile, chosen once (the firmware's BUS_PROFILE): twmr sends the sensor set of
        # twmr.dbc; odrive puts simulated ODrive axes and the raw IMU on the bus (twmr.hil.odrivesim).
        self.rig: OdriveRig | None = None
        self.pre_roll_steps = 0
        self._sensor_frames: Callable[[int, float, RawInput], Sequence[tuple[int, bytes]]] = self._twmr_sensors
        self._reaches_core: Callable[[Frame], bool] = _reaches_core
        if fx.design.bus.profile == "odrive":
            self.pre_roll_steps = round(PRE_ROLL_S / self.ts)
            self.rig = OdriveRig(fx.design, pl.params, start_s=-self.pre_roll_steps * self.ts)
            self._sensor_frames = self._odrive_sensors
            self._reaches_core = self.rig.reaches_core
            self.run_ids = (*self.run_ids[1:], *self.rig.command_ids)  # the drives' commands, not TorqueCommand
            if telemetry:
                self.run_ids = (*FW_IDS[1:], *self.rig.command_ids)

    # ---------------------------------------------------------------- the host's frames ----
    def listen(self, ids: Sequence[int]) -> None:
        """Receive only ``ids`` (kernel filters where the bus has them); the oracle's predictions follow."""
        self.rx_ids = tuple(ids)
        self.model.listening = frozenset(self.rx_ids)
        self.bus.receive_only(self.rx_ids)
        # Frames queued before the change (a software filter lets them through now) answered earlier
        # frames: the oracle did not expect them for the new IDs.
        while (f := self.bus.recv(0.0)) is not None:
            self.received += 1
            if f.arbitration_id == proto_mod.FW_STATUS_ID and _crc_ok(self.codec, f):
                self.status = self.codec.decode_status(f.data)

    def send(self, fid: int, data: bytes) -> None:
        self.bus.send(fid, data)
        self.sent += 1

    def command(self, request: int) -> None:
        c = self.counters[proto_mod.HOST_COMMAND_ID]
        self.counters[proto_mod.HOST_COMMAND_ID] = (c + 1) % COUNTER_MOD
        self.send(proto_mod.HOST_COMMAND_ID, self.codec.encode_command(c, request, self.pos_raw, self.head_raw))
        if request == proto_mod.ModeRequest.DISABLE:
            self.host_disabled = True

    def clock(self, tick: int) -> None:
        c = self.counters[proto_mod.SIM_CLOCK_ID]
        self.counters[proto_mod.SIM_CLOCK_ID] = (c + 1) % COUNTER_MOD
        self.send(proto_mod.SIM_CLOCK_ID, self.codec.encode_clock(c, tick))

    # ------------------------------------------------------------------- the firmware ----
    def start_firmware(self) -> None:
        if self.fw is None:
            return
        self.fw.start()
        self.fw_down = False
        self.model.reset()
        if isinstance(self.bus, FaultLayer):
            self.bus.receiver_reset()

    def _exited(self, summary: ExitSummary, *, asked: bool) -> ExitSummary:
        self.exits.append(summary)
        rep = self.report
        if rep is not None:
            if not asked:
                rep.firmware_crashes += 1
            if summary.sanitizer_report:
                rep.sanitizer_reports += 1
        return summary

    def kill_firmware(self) -> None:
        self.fw_down = True  # the policy's own kill (a restart): the oracle waits for the next boot
        if self.fw is not None and self.fw.alive():
            self._exited(self.fw.kill(), asked=True)

    def _died(self, step: int) -> bool:
        """A firmware that exited on its own since the last step is reported at this step (HilError in plain runs).

        Checked before the exchange: otherwise a death between two steps leaves the oracle with nothing to
        predict (it is fed only while the firmware lives) and the run would go on silently.
        """
        if self.fw is None or self.fw_down or self.fw.alive():
            return False
        self._missing(step, proto_mod.TORQUE_COMMAND_ID, b"")
        return True

    # ------------------------------------------------------------------- the exchange ----
    def _feed(self, wire: list[Frame], expected: list[tuple[float, int, bytes]]) -> None:
        """Wire frames into the oracle (firmware alive); its predictions into ``expected``."""
        if not wire:
            return  # (the common case between two receives; alive() is a waitpid)
        rep = self.report
        rx = self.rx_ids
        alive = self.fw is None or self.fw.alive()
        for w in wire:
            fid = w.arbitration_id
            if w.origin != "own" and fid in rx:
                self.forged[(fid, w.data)] += 1  # the host hears it too
            if not alive:
                continue
            if not self._reaches_core(w):
                # The port's receive filter (kernel CAN_RAW_FILTER, the STM32's acceptance filter) passes
                # only standard data frames of the robot's ID block: the rest never reach the core.
                if rep is not None:
                    rep.filtered += 1
                continue
            outs = self.model.on_frame(fid, w.data, extended=w.extended, remote=w.remote)
            if rep is not None and w.corrupted and fid in self._unprotected:
                # CANSimple: no CRC behind CAN's, so a corrupted value is caught only if the conversion refuses
                # it (NaN, inf, denormal, out of range); the rest is undetectable by design (docs/faults.md)
                if self.model.last.rejected:
                    rep.detected_plausibility += 1
                else:
                    rep.undetectable += 1
            elif rep is not None and (w.origin != "own" or (w.corrupted and not w.valid)) and fid not in rx:
                # Built to be rejected: forged, a copy, or corrupted into an invalid frame (a corruption that
                # leaves a valid frame, a CRC8 collision or a recomputed CRC, is invisible to E2E by design).
                rep.must_reject += 1
                if self.model.last.rejected:
                    rep.detected += 1
                else:
                    rep.false_accepts += 1
                    if len(rep.examples) < 10:
                        rep.examples.append({"t": w.timestamp, "false_accept": w.data.hex(), "id": fid,
                                             "origin": w.origin})  # fmt: skip
            for f, d in outs:
                if f in rx:
                    expected.append((w.timestamp, f, d))

    def _mismatch(self, step: int, expected: bytes, got: bytes, why: str) -> None:
        self.n_mismatch += 1
        if len(self.mismatches) < 10:
            self.mismatches.append(Mismatch(step, expected.hex(), got.hex() or why))
        if self.diverged_at is None:
            self.diverged_at = step

    def _missing(self, step: int, fid: int, expected: bytes) -> None:
        t = step * self.ts
        why = f"no {proto_mod.frame_name(fid)} for step {step} (t = {t:.3f} s) within {self.timeout_s:g} s"
        if self.fw is not None and not self.fw_down and not self.fw.alive():
            why = f"{self.fw.describe_exit()} at step {step}"
            self.fw_down = True
            self._exited(self.fw.kill(), asked=False)
        if not self.policy.record_errors:
            raise HilError(why if why.startswith("firmware") else f"timeout: {why}")
        self._mismatch(step, expected, b"", why)

    def exchange(self, step: int) -> None:
        """Feed the wire to the oracle, then receive and compare every frame it predicts (strict matching)."""
        if self._died(step):
            return
        expected: list[tuple[float, int, bytes]] = []
        c0 = time.perf_counter()  # (clock reads are dear in an emulated guest: few of them)
        self._feed(self.bus.drain_wire(), expected)
        c1 = time.perf_counter()
        self.timing[1] += c1 - c0
        deadline = c1 + self.timeout_s
        i = 0
        while i < len(expected):
            left = deadline - time.perf_counter()
            f = self.bus.recv(min(left, 0.05)) if left > 0 else None
            if self.bus.wire or isinstance(self.bus, FaultLayer):
                self._feed(self.bus.drain_wire(), expected)  # forgeries made while receiving
            if f is None:
                if left <= 0 or (self.fw is not None and not self.fw.alive()):
                    self._missing(step, expected[i][1], expected[i][2])
                    return
                continue
            self.received += 1
            fid, data = f.arbitration_id, f.data
            if fid < 0:
                continue  # an extended, remote or error frame: not one of ours
            if self.forged and self.forged[(fid, data)] > 0:  # (an empty Counter: no key built, no lookup)
                self.forged[(fid, data)] -= 1
                self._host_frame(Frame(fid, data, self.t_now, "masq"))
                continue
            t, efid, edata = expected[i]
            if fid == efid and data != edata and _behind(data, edata):
                # A copy of a frame already answered (a duplicate, a late replay): a mismatch that takes no
                # prediction's place, or every later frame would be compared, and applied, one step late.
                self._mismatch(step, edata, data, "stale")
                self._from_firmware(Frame(fid, data, t), step)
                if self.policy.stop_on_mismatch:
                    return
                continue
            i += 1
            if (fid, data) != (efid, edata):
                self._mismatch(step, edata, data, "differs from the model")
                if self.policy.stop_on_mismatch:
                    return
            self._from_firmware(Frame(fid, data, t), step)

    def _from_firmware(self, f: Frame, step: int) -> None:
        """A frame the firmware sent (matched or not): counted, then through the inbound faults to the host."""
        if f.arbitration_id == proto_mod.TORQUE_COMMAND_ID and self.report is not None:
            self.report.torque_frames += 1
            try:
                tq: proto_mod.TorqueFrame | None = self.codec.decode_torque(f.data)
            except proto_mod.ProtocolError:
                tq = None
            if tq is not None and max(abs(tq.torque_left_raw), abs(tq.torque_right_raw)) > self.limit_raw:
                self.report.torque_excursions += 1
        for g in self.bus.inbound(f):
            self._host_frame(g)

    def _host_frame(self, g: Frame) -> None:
        """What reaches the host: its checks, then the actuator (torque) and the monitor (status)."""
        fid, data = g.arbitration_id, g.data
        if self.rig is not None and self.rig.on_command(fid, data, g.timestamp):
            # odrive profile: a command to a simulated axis; the plant gets what the axes apply. A corrupted
            # one is taken as sent: the ODrive has no check beyond CAN's CRC (docs/faults.md)
            if self.report is not None and g.corrupted:
                self.report.undetectable += 1
            self.actuator.take_nm(g.timestamp, *self.rig.wheel_torques_nm())
            return
        accepted = self.host.accept(fid, data)
        rep = self.report
        if rep is not None and (g.origin != "own" or (g.corrupted and not g.valid)):
            rep.must_reject += 1
            if accepted:
                rep.false_accepts += 1
                if len(rep.examples) < 10:
                    rep.examples.append({"t": g.timestamp, "false_accept": data.hex(), "id": fid, "origin": g.origin})
            else:
                rep.detected += 1
            return
        if not accepted and fid != proto_mod.FW_STATUS_ID:
            return
        if fid == proto_mod.TORQUE_COMMAND_ID:
            tq = self.codec.decode_torque(data)
            self.torque_accepted += 1
            self.actuator.take(g.timestamp, tq.torque_left_raw, tq.torque_right_raw)
        elif fid == proto_mod.FW_STATUS_ID:
            # The monitor reads every status frame whose CRC is right (after a restart the first ones
            # skip the alive counter).
            try:
                st = self.codec.decode_status(data)
            except proto_mod.ProtocolError:
                return
            self._status(g.timestamp, st)

    def _status(self, t: float, st: proto_mod.StatusFrame) -> None:
        self.status = st
        prev = self.step_count_seen
        went_back = prev is not None and 0 < (prev - st.step_count) & 0xFFFF < 0x8000
        idle = st.mode == proto_mod.Mode.IDLE
        lost_run = idle and self.mode_seen != proto_mod.Mode.IDLE and not self.host_disabled
        if (went_back or lost_run) and self.report is not None:
            # The firmware lost its state: a restart. Recovery policy: enable it again.
            self.report.restarts_detected.append(round(t, 9))
            self.enable_due = True
        if st.mode == proto_mod.Mode.FAULT and self.fault_t_s is None:
            self.fault_t_s = round(t, 9)
            if self.report is not None:
                self.report.fault_code = proto_mod.Fault(st.fault).name
        self.step_count_seen = st.step_count
        self.mode_seen = proto_mod.Mode(st.mode)

    def exchange_loose(self, step: int, deadline: float, set_counter: int) -> bool:
        """Realtime / a firmware we did not boot: wait for the TorqueCommand answering set ``step``.

        Frames answering other sets (stale, or the firmware's own zero torque) are skipped and their
        alive counter adopted; True when the answer came before ``deadline`` (wall clock).
        """
        if self._died(step):
            return False
        expected: list[tuple[float, int, bytes]] = []
        self._feed(self.bus.drain_wire(), expected)
        want = self.model.last_torque
        if not expected or want is None:
            return True  # the oracle predicts no answer (the firmware is not in RUN)
        while True:
            left = deadline - time.monotonic()
            f = self.bus.recv(min(left, 0.05)) if left > 0 else None
            if f is None:
                if left > 0 and (self.fw is None or self.fw.alive()):
                    continue
                if self.fw is not None and not self.fw.alive():
                    self._missing(step, proto_mod.TORQUE_COMMAND_ID, expected[0][2])
                return False
            self.received += 1
            if f.arbitration_id != proto_mod.TORQUE_COMMAND_ID:
                continue
            try:
                tq = self.codec.decode_torque(f.data)
            except proto_mod.ProtocolError:
                self._mismatch(step, expected[0][2], f.data, "invalid frame")
                continue
            if (tq.sensor_counter, tq.step) != (want[0], want[3]):
                self.model.adopt_counter(proto_mod.TORQUE_COMMAND_ID, tq.counter)
                continue
            adopted = self.fw is None or self.mode == "realtime"
            exp = self.model.repredict_torque(tq.counter) if adopted else expected[0][2]
            if f.data != exp:
                self._mismatch(step, exp, f.data, "differs from the model")
            self._from_firmware(Frame(f.arbitration_id, f.data, self.t_now), step)
            return True

    # ------------------------------------------------------------- the bus profile ----
    def _twmr_sensors(self, k: int, t: float, raw: RawInput) -> Sequence[tuple[int, bytes]]:
        """twmr profile: Imu, WheelLeft, WheelRight of set k (alive counter k mod 15)."""
        return tuple(zip(proto_mod.SENSOR_IDS, self.codec.encode_input(k % COUNTER_MOD, raw), strict=True))

    def _odrive_sensors(self, k: int, t: float, raw: RawInput) -> Sequence[tuple[int, bytes]]:
        """odrive profile: the axes' cyclic frames due, then the IMU Sample (torque held over the period)."""
        assert self.rig is not None
        return self.rig.frames(t, self.loop.x, raw, self.actuator.held_at_start, self.scen.disturbances)

    def pre_roll(self) -> None:
        """odrive profile: the robot held still at x(0) for PRE_ROLL_S before ENABLE, the firmware in IDLE.

        Its estimator starts from boot as on the bench (twmr.sim.imu.PRE_ROLL_S); the periods carry no SimClock
        (IDLE has no watchdog), so the run's tick 0 still comes first. Every firmware frame is predicted.
        """
        rig = self.rig
        if rig is None or self.pre_roll_steps == 0:
            return
        self.listen(rig.command_ids)
        raw0 = self.loop.sample()
        for j in range(-self.pre_roll_steps, 0):
            self.t_now = j * self.ts
            for fid, data in rig.frames(self.t_now, self.loop.x, raw0, (0.0, 0.0), None):
                self.send(fid, data)
            self.bus.advance(self.t_now + self.ts)
            self.exchange(j)
        self.t_now = 0.0
        self.actuator.changes.clear()  # the axes were idle: no torque reached the plant

    # -------------------------------------------------------------------- the run ----
    def identify(self) -> None:
        """IDENTIFY, and the firmware's FwIdentity checked first: another protocol or design is a one-line HilError."""
        self.listen((proto_mod.FW_IDENTITY_ID,))  # drops what was queued, the boot identity included
        self.command(proto_mod.ModeRequest.IDENTIFY)
        self._feed(self.bus.drain_wire(), [])  # the oracle sees the command; its answer is checked here

        def receive(deadline: float) -> Frame | None:
            while (left := deadline - time.monotonic()) > 0:
                f = self.bus.recv(min(left, 0.05))
                if f is not None:
                    self.received += 1
                    return f
                if self.fw is not None and not self.fw.alive():
                    return None
            return None

        limit_s = max(identity.IDENTIFY_TIMEOUT_S, 5 * self.timeout_s)
        identity.expect(receive, self.fx.design.sha256(), timeout_s=limit_s)

    def enable(self) -> None:
        """ENABLE, and the firmware in RUN (strict: its answer predicted; loose: watched for)."""
        if self.strict:
            self.listen(self.run_ids + tuple(i for i in (proto_mod.FW_STATUS_ID,) if i not in self.run_ids))
            self.command(proto_mod.ModeRequest.ENABLE)
            saved, self.policy.record_errors = self.policy.record_errors, False
            try:
                self.exchange(-1)
            except HilError as exc:
                raise HilError(f"firmware did not enter RUN on ENABLE: {exc}") from None
            finally:
                self.policy.record_errors = saved
            if self.model.mode != proto_mod.Mode.RUN or self.n_mismatch:
                raise HilError("firmware did not enter RUN on ENABLE (the command frame was faulted?)")
            self.mode_seen = proto_mod.Mode.RUN
            self.listen(self.run_ids)
            return
        self.listen(FW_IDS)
        self.command(proto_mod.ModeRequest.ENABLE)
        self._feed(self.bus.drain_wire(), [])
        limit = max(2.0, 5 * self.timeout_s)
        deadline = time.monotonic() + limit
        while self.status is None or self.status.mode != proto_mod.Mode.RUN:
            left = deadline - time.monotonic()
            f = self.bus.recv(min(left, 0.05)) if left > 0 else None
            if f is None:
                if left <= 0:
                    got = "no status frame" if self.status is None else f"mode {proto_mod.Mode(self.status.mode).name}"
                    raise HilError(f"firmware did not enter RUN within {limit:g} s ({got})")
                continue
            self.received += 1
            try:
                if f.arbitration_id == proto_mod.FW_STATUS_ID:
                    self.status = self.codec.decode_status(f.data)
                elif f.arbitration_id == proto_mod.TORQUE_COMMAND_ID:
                    self.model.adopt_counter(f.arbitration_id, self.codec.decode_torque(f.data).counter)
            except proto_mod.ProtocolError:
                continue
        self.model.steps_done = self.status.step_count  # the board may have run before
        self.listen((proto_mod.TORQUE_COMMAND_ID,))

    def _policy_before(self, k: int, t: float, state: dict[str, object]) -> None:
        pol, rep = self.policy, self.report
        restarts = pol.restarts
        while restarts and restarts[0][0] <= t + 1e-12:
            _, down = restarts.pop(0)
            if rep is not None:
                rep.restarts.append(round(t, 9))
            self.kill_firmware()
            state["down_until"] = t + down
        down_until = state.get("down_until")
        if self.fw is not None and not self.fw.alive() and isinstance(down_until, float) and t >= down_until - 1e-12:
            self.start_firmware()
            state["down_until"] = None
        if self.enable_due:
            self.enable_due = False
            self.host_disabled = False
            self.command(proto_mod.ModeRequest.ENABLE)
        if state.get("clear_at") == k:
            self.command(proto_mod.ModeRequest.CLEAR_FAULT)
            if rep is not None:
                rep.cleared_t_s = round(t, 9)
            state["cleared"] = True
            self.enable_due = True  # ENABLE goes with the next step
            self.mode_seen = proto_mod.Mode.IDLE
            self.host_disabled = True  # IDLE is expected now
            state["clear_at"] = None
        refs_k = refs_raw(self.scen, t)
        if refs_k != (self.pos_raw, self.head_raw):
            self.pos_raw, self.head_raw = refs_k
            self.command(proto_mod.ModeRequest.NONE)

    def _policy_after(self, k: int, state: dict[str, object]) -> bool:
        """True when the run ends after step k."""
        unwatched = proto_mod.FW_STATUS_ID not in self.rx_ids
        if self.fault_t_s is None and unwatched and self.model.mode == proto_mod.Mode.FAULT:
            self.fault_t_s = round(k * self.ts, 9)  # the oracle is exact while nothing mismatched
            if self.report is not None:
                self.report.fault_code = self.model.fault.name
        if self.policy.stop_on_mismatch and self.diverged_at is not None:
            return True
        if self.fault_t_s is not None and state.get("stop_at") is None and state.get("clear_at") is None \
                and not state.get("cleared"):  # fmt: skip
            if self.policy.on_fault == "stop":
                state["stop_at"] = k + max(1, round(self.policy.after_fault_s / self.ts))
            elif self.policy.on_fault == "clear":
                state["clear_at"] = k + max(1, round(self.policy.clear_after_s / self.ts))
        stop_at = state.get("stop_at")
        return isinstance(stop_at, int) and k >= stop_at

    def run(self) -> None:
        """Boot, ENABLE, the steps, DISABLE and the firmware's exit summary."""
        perf = time.perf_counter
        split = self.timing
        ts = self.ts
        lockstep = self.mode == "lockstep"
        if lockstep:
            self.bus.clock = lambda: self.t_now
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.n, unit="step", desc=f"hil {self.scen.name}", leave=False)
        state: dict[str, object] = {}
        loop = self.loop
        try:
            self.listen(FW_IDS)  # bus first, so that no firmware frame is missed
            self.start_firmware()
            self.identify()
            self.pre_roll()
            self.enable()
            t0_wall = time.monotonic()
            for k in range(self.n):
                t = k * ts
                self.t_now = t
                self._policy_before(k, t, state)
                c0 = perf()
                raw = loop.sample()
                self.xs[k] = loop.x
                self.refs[k, 2] = self.pos_raw * POSITION_REF_LSB_M
                self.refs[k, 4] = self.head_raw * HEADING_REF_LSB_RAD
                self.actuator.begin()
                c1 = perf()
                split[0] += c1 - c0
                if not lockstep:
                    wait = t0_wall + k * ts - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                set_counter = k % COUNTER_MOD
                frames = self._sensor_frames(k, t, raw)
                t_sent = time.monotonic() if not self.strict else 0.0
                if self.sim_clock:  # the period of set k begins: tick k (the first one sets the reference)
                    self.clock(k)
                for fid, data in frames:
                    self.send(fid, data)
                self.bus.advance(t + ts)
                c2 = perf()
                oracle0 = split[1]
                if self.strict:
                    self.exchange(k)
                    for g in self.bus.inbound_due(t + ts):
                        self._host_frame(g)
                elif not self.exchange_loose(k, t_sent + (self.timeout_s if lockstep else ts), set_counter):
                    if lockstep:
                        self._missing(k, proto_mod.TORQUE_COMMAND_ID, b"")
                    self.misses += 1
                else:
                    self.latency.append(time.monotonic() - t_sent)
                c3 = perf()
                split[2] += c3 - c2 - (split[1] - oracle0)
                if self.strict:
                    self.latency.append(c3 - c2)  # sensor set sent -> every answer in
                self.us[k] = self.actuator.last  # the torque of the period's last arrival (held, or new)
                segs = self.actuator.segments(t)
                on = self.model.mode == proto_mod.Mode.RUN
                self.ss[k] = self.model.twin.out.s_raw if on else (0, 0)
                self.steps = k + 1
                if self.on_step is not None:
                    self.on_step(self, k, t)
                if bar is not None:
                    bar.update(1)
                if self._policy_after(k, state):
                    break
                c4 = perf()
                if k + 1 < self.n:
                    try:
                        loop.apply_segments(segs)
                    except SimulationDiverged:
                        self.fell_t_s = round((k + 1) * ts, 9)
                        break
                split[3] += perf() - c4
            self.wall_s = time.monotonic() - t0_wall
            self._finish()
        finally:
            if self.fw is not None and self.fw.alive():
                self._exited(self.fw.kill(), asked=True)
            self.bus.close()
            if bar is not None:
                bar.close()

    def _finish(self) -> None:
        """Anything still due, DISABLE (the final status), then the firmware's exit summary."""
        self.t_now = self.steps * self.ts
        alive = self.fw is None or self.fw.alive()
        if alive:
            self.listen(tuple(dict.fromkeys((*self.run_ids, proto_mod.FW_STATUS_ID))))
            self.command(proto_mod.ModeRequest.DISABLE)
            self.bus.advance(self.t_now + self.ts)
            if self.strict:
                saved = self.policy.record_errors
                self.policy.record_errors = True
                n_before = self.n_mismatch
                self.exchange(self.steps)
                self.policy.record_errors = saved
                last = self.mismatches[-1].received if self.mismatches else ""
                if self.report is None and self.n_mismatch > n_before and last.startswith("no "):
                    raise HilError(f"firmware did not answer DISABLE: {last}")
            else:
                end = time.monotonic() + max(0.2, self.timeout_s)
                while (self.status is None or self.status.mode != proto_mod.Mode.IDLE) and time.monotonic() < end:
                    f = self.bus.recv(0.05)
                    if f is not None and f.arbitration_id == proto_mod.FW_STATUS_ID and _crc_ok(self.codec, f):
                        self.status = self.codec.decode_status(f.data)
        if self.fw is not None and self.fw.alive():
            self.fw_exit = self._exited(self.fw.stop(), asked=True)

    # ------------------------------------------------------------------ the result ----
    def result(self, *, pl: Plant, interface: str, channel: str, log_path: Path | None) -> HilResult:
        steps, ts = self.steps, self.ts
        s_scale = 2.0 ** -float(self.fx.s_frac)
        t_axis = np.arange(steps, dtype=np.float64) * ts
        sim = SimResult(self.scen.name, pl.name, "oismc-firmware", t_axis, self.xs[:steps], self.us[:steps],
                        self.ss[:steps] * s_scale, self.refs[:steps])  # fmt: skip
        fw_rejects = self.fw_exit.rejects if self.fw_exit is not None else {}
        status = {} if self.status is None else self.status._asdict()
        res = HilResult(
            scenario=self.scen.name, plant=pl.name, mode=self.mode, channel=channel, interface=interface, ts_s=ts,
            steps=steps, mismatches=self.n_mismatch, mismatch_examples=self.mismatches, sim=sim,
            latency_s=np.array(self.latency), deadline_misses=self.misses, wall_s=self.wall_s,
            firmware=self.fw.name if self.fw is not None else f"external on {interface}:{channel}",
            design_sha256=self.fx.design.sha256(), final_status=status, rejects=fw_rejects,
            frames_sent=self.sent, frames_received=self.received,
            log_path=str(log_path) if log_path is not None else None,
            timing_s=dict(zip(TIMING_PARTS, self.timing, strict=True)), fell_t_s=self.fell_t_s,
        )  # fmt: skip
        rep = self.report
        if rep is not None:
            self._fill_report(rep, fw_rejects, steps, s_scale)
            res.faults = rep.to_dict()
        return res

    def _fill_report(self, rep: FaultReport, fw_rejects: dict[str, int], steps: int, s_scale: float) -> None:
        ts = self.ts
        bus = self.bus
        rep.injector = bus.stats() if isinstance(bus, FaultLayer) else {}
        rep.expected_rejects = self.model.reject_counts()
        rep.fw_rejects = fw_rejects
        rep.host_rejects = self.host.counts()
        rep.frame_mismatches = self.n_mismatch
        rep.diverged_at_step = self.diverged_at
        rep.fault_t_s = self.fault_t_s
        rep.fell_t_s = self.fell_t_s
        rep.torque_lost = max(0, rep.torque_frames - self.torque_accepted)
        rep.actuator_timeouts = self.actuator.timeouts
        if fw_rejects:
            # The firmware counted every class at least as often as the model (short = accepted what it must
            # not); after a restart both count from the last boot (the model is reset with the process).
            rep.false_accepts += sum(max(0, rep.expected_rejects[c] - fw_rejects.get(c, 0)) for c in REJECT_CLASSES)
        if rep.fault_t_s is not None and rep.first_fault_t_s is not None:
            rep.time_to_fault_s = round(rep.fault_t_s - rep.first_fault_t_s, 9)
        tilt = np.abs(self.xs[:steps, 0])
        rep.max_tilt_rad = float(tilt.max()) if steps else 0.0
        k0 = math.ceil((rep.first_fault_t_s or 0.0) / ts - 1e-9)
        rep.max_tilt_after_fault_rad = float(tilt[k0:].max()) if steps > k0 else None
        rep.max_abs_s = float(np.abs(self.ss[:steps]).max() * s_scale) if steps else 0.0
        rep.balance_held = (rep.fell_t_s is None and rep.fault_t_s is None and rep.diverged_at_step is None
                            and steps == self.n and rep.max_tilt_rad < math.pi / 4)  # fmt: skip


def _behind(data: bytes, expected: bytes) -> bool:
    """Whether ``data``'s alive counter is 1..MaxDeltaCounter behind ``expected``'s: a frame sent before it."""
    got, want = data[1] & 0xF if len(data) > 1 else e2e.COUNTER_INVALID, expected[1] & 0xF
    return got != e2e.COUNTER_INVALID and 0 < e2e.counter_delta(got, want) <= e2e.MAX_DELTA_COUNTER


def _crc_ok(codec: proto_mod.TwmrProtocol, f: Frame) -> bool:
    try:
        codec.decode(f.arbitration_id, f.data)
    except proto_mod.ProtocolError:
        return False
    return True


def _recording_hook(rec: Recorder, fx: FixedPointDesign,
                    then: Callable[[HilLoop, int, float], None] | None) -> Callable[[HilLoop, int, float], None]:
    """The loop's per-step hook that records a step (plant state, twin vs firmware torque, s) and new mismatches."""
    s_scale = 2.0 ** -float(fx.s_frac)
    seen = [0, 0]  # mismatches, deadline misses already recorded

    def hook(hl: HilLoop, k: int, t_s: float) -> None:
        twin = hl.model.last_torque_raw
        s1, s2 = hl.ss[k].tolist()  # tolist: one call for a row of Python floats (numpy scalars are dear in the guest)
        rec.step(t_s, hl.xs[k].tolist(), (twin[0] * TORQUE_LSB_NM, twin[1] * TORQUE_LSB_NM), hl.us[k].tolist(),
                 (s1 * s_scale, s2 * s_scale), None, hl.refs[k].tolist())  # fmt: skip
        if hl.n_mismatch > seen[0]:
            last = hl.mismatches[-1] if hl.mismatches else None
            detail = f"step {k}: expected {last.expected}, got {last.received}" if last else f"step {k}"
            rec.event(t_s, "mismatch", f"{hl.n_mismatch - seen[0]} new: {detail}")
            seen[0] = hl.n_mismatch
        if hl.misses > seen[1]:
            rec.event(t_s, "deadline_miss", f"step {k}: no TorqueCommand within Ts, torque held")
            seen[1] = hl.misses
        if then is not None:
            then(hl, k, t_s)

    return hook


def sidecar_path(log_path: Path) -> Path:
    """Where the sidecar of ``log_path`` lives: ``frames.log`` -> ``frames.log.json``."""
    return log_path.with_name(log_path.name + SIDECAR_SUFFIX)


def write_sidecar(log_path: Path, meta: dict[str, object]) -> Path:
    """Write the run's description next to its log (what ``twmr replay`` rebuilds the run from)."""
    path = sidecar_path(log_path)
    path.write_text(json.dumps(meta, indent=2) + "\n")
    return path


def run_hil(
    scenario_name: str,
    *,
    plant_preset: str | None = None,
    design_path: Path | str | None = None,
    design: DesignFile | None = None,
    mode: Mode = "lockstep",
    interface: str = "socketcan",
    channel: str = "vcan0",
    firmware: Path | Firmware | None = DEFAULT_FIRMWARE,
    duration_s: float | None = None,
    timeout_s: float = 1.0,
    log_path: Path | None = None,
    progress: bool = False,
    telemetry: bool = False,
    fast: bool = True,
    faults: str | FaultSpec | None = None,
    seed: int = 0,
    events_path: Path | None = None,
    on_fault: OnFault | None = None,
    on_step: Callable[[HilLoop, int, float], None] | None = None,
    sample: Path | str | None = None,
    record_path: Path | None = None,
    live_port: int | None = None,
    live_host: str = "127.0.0.1",
    bus_server: BusGuest | None = None,
) -> HilResult:
    """Run ``scenario_name`` with the firmware in the loop (the one loop: module docstring).

    Parameters
    ----------
    scenario_name : a ``twmr.sim.scenarios`` name.
    plant_preset : the simulated plant (default: the design's preset).
    design_path, design : design TOML the firmware was generated from (default design/default.toml),
        or the design itself; the scenario's variant of it runs (case 4: pole placement).
    mode : ``"lockstep"`` or ``"realtime"``.
    interface, channel : any python-can interface and channel.
    firmware : the Linux firmware executable to start, a ``twmr.hil.firmware.Firmware`` endpoint, or None
        when the firmware runs elsewhere (a real board on ``channel``). The default is the build of the
        design the scenario runs (``firmware_for(scenario_design(...))``).
    duration_s : override the scenario's duration.
    timeout_s : lockstep wait for each predicted firmware frame.
    log_path : frame log (.log candump, .asc, .blf) plus its sidecar ``<log>.json``; None for none. A run
        that could not open its bus writes neither.
    progress : show a tqdm bar.
    telemetry : receive (and log) every FwStatus/FwTelemetry/FwRejects frame during the run too (each is
        predicted and compared). Off by default in plain runs: each received frame costs python-can ~0.5 ms
        inside the emulated guest; the final status is read after the run either way.
    fast : use the raw-SocketCAN fast path for ``interface="socketcan"`` (``twmr.wire.transport``).
    faults : a fault spec (``twmr.wire.faults``, docs/faults.md): the transport gets the fault layer
        (lockstep only) and the result a fault report (``HilResult.faults``).
    seed : seed of the fault RNGs.
    events_path : JSON lines of every action of the fault injector.
    on_fault : when the firmware latches FAULT: ``stop``, ``clear`` (explicit CLEAR_FAULT, then ENABLE) or
        ``continue``. Default: ``stop`` with faults, ``continue`` without.
    on_step : ``on_step(loop, k, t_s)`` after every step (a recorder's hook; ``HilLoop``).
    sample : a ``twmr montecarlo`` sample file (``twmr.sim.mcsample``): the simulated robot's
        parameters, matched disturbance and IMU biases of that Monte Carlo run.
    record_path : an MCAP recording of the run (``twmr.hil.recording``); None for none.
    live_port, live_host : serve the run live to Foxglove (``twmr.hil.liveview``) on this port (0: any free one).
    bus_server : the bus and the firmware in the vcan guest, the loop here (``twmr.hil.remote.BusGuest``):
        ``channel`` is the guest's (vcan0), reached through python-can's socketcand interface, and the
        firmware (a path, or the default build) is started there.
    """
    if mode not in ("lockstep", "realtime"):
        raise UsageError(f"unknown HIL mode {mode!r}; known: lockstep, realtime")
    if on_fault is not None and on_fault not in ("stop", "clear", "continue"):
        raise UsageError(f"on_fault must be stop, clear or continue, not {on_fault!r}")
    scen = scenario(scenario_name)
    df = scenario_design(design if design is not None else load_design(design_path), scen)
    fx = fixed_point_design(df)
    if isinstance(firmware, Path) and firmware == DEFAULT_FIRMWARE:
        firmware = firmware_for(df)
    table = targets_for(df.bus)
    spec = None if faults is None else faults if isinstance(faults, FaultSpec) else FaultSpec.parse(faults, table)
    if spec is not None and spec.table.profile != table.profile:
        raise UsageError(f"the fault spec was parsed for the {spec.table.profile} bus profile, "
                         f"the design has {table.profile}")  # fmt: skip
    if df.bus.profile == "odrive" and (mode != "lockstep" or firmware is None or sample):
        raise UsageError("the odrive bus profile runs in lockstep with a firmware the runner starts, "
                         "without --sample (not built yet)")  # fmt: skip
    if spec is not None:
        if mode != "lockstep":
            raise UsageError("faults need --mode lockstep: in real time the firmware's clock makes them unrepeatable")
        if firmware is None:
            raise UsageError("faults need a firmware the runner starts (its restarts and exit counters are part of it)")
    pl = plant(plant_preset or df.plant)
    imu_bias = None
    if sample is not None:  # a Monte Carlo run replayed through the firmware (twmr.sim.mcsample)
        from twmr.sim.mcsample import load_sample

        if spec is not None:
            raise UsageError("--sample and --faults cannot be combined")
        pl, scen, imu_bias = load_sample(sample, pl, scen)
    fw = firmware_process(firmware, channel, mode, df.ts_s) if isinstance(firmware, Path) else firmware
    bus_options = rogue_options = None  # the guest's bus connections: the loop's, its fault layer's forger
    if bus_server is not None:
        from twmr.hil.remote import split_refusal

        if (why := split_refusal(df.bus.profile, mode)) is not None:
            raise UsageError(why)
        interface, bus_options, rogue_options = "socketcand", bus_server.bus_options(0), bus_server.bus_options(1)
        if isinstance(fw, FirmwareProcess):
            fw = bus_server.firmware(fw)
    policy = Policy(on_fault=on_fault or ("stop" if spec is not None else "continue"),
                    record_errors=spec is not None, stop_on_mismatch=spec is not None,
                    restarts=spec.restarts if spec is not None else [])  # fmt: skip
    report = None
    if spec is not None:
        report = FaultReport(str(spec), seed)
        # the sensors and the clock (odrive: the drives' torque commands too, whose loss the ODrive's own
        # watchdog turns into an axis error the firmware latches)
        watched = set(table.default) | {proto_mod.SIM_CLOCK_ID} | (table.firmware_sent - {proto_mod.TORQUE_COMMAND_ID})
        firsts = [it.start_s for it in spec.items if it.kind != "restart" and watched & set(it.targets)]
        firsts += [t for t, _ in spec.restarts]
        report.first_fault_t_s = min(firsts) if firsts else None
    log = FrameLog(channel)
    # The bus first: a run that cannot open it raises before anything is written or served (no frame
    # log, no recording, no live link printed for a view that will never stream).
    bus = open_transport(interface, channel, log, fast=fast, options=bus_options)
    rec = None
    if record_path is not None or live_port is not None:
        from twmr.hil.liveview import open_recorder  # only recorded runs pay for mcap and foxglove-sdk

        try:
            rec = open_recorder(record_path, live_port, live_host, scenario=scen.name, plant=pl.name, mode=mode,
                                design_sha256=df.sha256(), ts_s=df.ts_s,
                                faults=str(spec) if spec is not None else None, seed=seed, interface=interface,
                                channel=channel, firmware=fw.name if fw is not None else "external")  # fmt: skip
        except BaseException:
            bus.close()
            raise
        if rec is not None:
            on_step = _recording_hook(rec, fx, on_step)
            log = bus.log = rec.frame_log(channel)  # the recorder's log from the first frame on
    hl: HilLoop | None = None
    try:
        if spec is not None:
            rogue = open_transport(interface, channel, log, fast=fast, options=rogue_options)
            holder: list[HilLoop] = []
            bus = FaultLayer(bus, spec, seed=seed, clock=lambda: holder[0].t_now, rogue=rogue,
                             events_path=events_path)  # fmt: skip
        hl = HilLoop(bus=bus, firmware=fw, fx=fx, pl=pl, scen=scen, mode=mode, duration_s=duration_s,
                     timeout_s=timeout_s, telemetry=telemetry, policy=policy, report=report, progress=progress,
                     on_step=on_step)  # fmt: skip
        if imu_bias is not None:
            from twmr.sim.mcsample import BiasedSensors

            hl.loop.sensors = BiasedSensors(hl.loop.sensors, imu_bias)  # type: ignore[assignment]
        if spec is not None:
            holder.append(hl)
        hl.run()
    finally:
        if log_path is not None and log.records:
            log.write(log_path)
            write_sidecar(log_path, {
                "twmr_version": __version__, "scenario": scen.name, "plant": pl.name, "mode": mode,
                "design_sha256": df.sha256(), "design_source": df.source, "nominal": df.nominal, "ts_s": df.ts_s,
                "faults": str(spec) if spec is not None else None, "seed": seed if spec is not None else None,
                "firmware": fw.name if fw is not None else None, "clock": "can" if hl is not None and hl.sim_clock
                else "firmware", "duration_s": duration_s,
            })  # fmt: skip
        if rec is not None:
            done = {"steps": hl.steps, "mismatches": hl.n_mismatch, "deadline_misses": hl.misses} if hl else {}
            rec.close(sys.exc_info()[1], done)
    return hl.result(pl=pl, interface=interface, channel=channel, log_path=log_path)
