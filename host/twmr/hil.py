"""Hardware-in-the-loop runner: the C firmware closes the balance loop over CAN against the simulated plant.

One lockstep step k (time belongs to the simulator, as in PX4 SITL):

1. the sensor model turns the plant state into raw integers (``twmr.sensors``);
2. the three sensor frames of set k go out on the bus (E2E-protected, counter k mod 15);
3. the twin computes, from the *same* raw integers, the torque frame the
   firmware must send — every byte, its alive counter included;
4. the runner waits for the firmware's TorqueCommand answering set k (a
   timeout names the step; a dead firmware process is reported with its exit
   status — never a hang);
5. the received bytes are compared with the twin's; the decoded torque is
   held over Ts while the nonlinear plant is integrated (``twmr.sampled``).

Realtime mode paces step k at ``t0 + k Ts`` by the wall clock instead, holds
the last torque when a reply misses its deadline, and reports latency
(median, p99, max), jitter and deadline misses.

Every frame on the bus, sent or received, is written to a log by
python-can's writers (candump ``.log`` by default, ``.asc``/``.blf`` by
suffix); ``replay`` re-runs the twin over such a log.
"""

from __future__ import annotations

import math
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from . import e2e
from . import protocol as proto_mod
from .designfile import DesignFile, load_design
from .errors import HilError, ProtocolError, UsageError
from .fixedpoint import FixedPointDesign, fixed_point_design
from .liveview import open_recorder
from .model import FloatArray, plant
from .sampled import SampledLoop
from .scenarios import Scenario, scenario
from .sensors import HEADING_REF_LSB_RAD, POSITION_REF_LSB_M, TORQUE_LSB_NM, RawInput
from .simulate import SimResult
from .transport import Frame, FrameLog, Transport, open_transport
from .twin import TwinController

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_FIRMWARE = REPO_ROOT / "build" / "twmr-fw-linux"
#: Alive counters run 0..14 (15 is "invalid", E2E profile 11 style).
COUNTER_MOD = e2e.COUNTER_MODULUS
Mode = Literal["lockstep", "realtime"]
#: Where a step's time goes: sensor model, frame encode/decode/compare, twin, bus
#: (sends + waiting for the torque frame, which includes the firmware's work), plant.
TIMING_PARTS = ("sensors", "codec", "twin", "bus", "plant")
_FW_IDS = (
    proto_mod.TORQUE_COMMAND_ID,
    proto_mod.FW_STATUS_ID,
    proto_mod.FW_TELEMETRY_ID,
    proto_mod.FW_REJECTS_ID,
)


@dataclass
class Mismatch:
    """One torque frame that differs from the twin's."""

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
    faults: dict[str, object] | None = None  #: the fault report of a run with injected faults (twmr.faultrun)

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
            "per_step_us": {k: v / self.steps * 1e6 for k, v in self.timing_s.items()} if self.steps else {},
            **({"faults": self.faults} if self.faults is not None else {}),
        }


class FirmwareProcess:
    """The Linux firmware as a child process: started, waited for ("ready"), watched, stopped."""

    def __init__(
        self,
        exe: Path,
        channel: str,
        *,
        tick_us: int,
        clock: str | None = None,
        extra_args: Sequence[str] = (),
        ready_timeout_s: float = 10.0,
    ) -> None:
        if not exe.is_file() or not os.access(exe, os.X_OK):
            raise HilError(f"firmware {exe} not found or not executable: build it with 'make -C firmware'")
        self.exe = exe
        clock_args = ["--clock", clock] if clock is not None else []
        self.proc = subprocess.Popen(
            [str(exe), "--channel", channel, "--tick-us", str(tick_us), *clock_args, *extra_args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], ready_timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if line.strip() != "ready":
            self.stop()
            raise HilError(
                f"firmware did not become ready on {channel} within {ready_timeout_s:g} s: {self.stderr_tail()}"
            )

    def check_alive(self, step: int) -> None:
        """Raise HilError if the firmware has exited."""
        rc = self.proc.poll()
        if rc is not None:
            raise HilError(f"firmware exited with status {rc} at step {step}: {self.stderr_tail()}")

    def stderr_tail(self) -> str:
        if self.proc.poll() is None or self.proc.stderr is None:
            return "(still running)"
        return " | ".join(self.proc.stderr.read().strip().splitlines()[-5:]) or "(no output)"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@contextmanager
def _session(
    transport: Transport, channel: str, firmware: Path | None, tick_us: int, clock: str | None = None
) -> Iterator[tuple[Transport, FirmwareProcess | None]]:
    """Bus first (so no firmware frame is missed), then the firmware (None: an external board)."""
    fw = None
    try:
        transport.receive_only(_FW_IDS)
        if firmware is not None:
            fw = FirmwareProcess(firmware, channel, tick_us=tick_us, clock=clock)
        yield transport, fw
    finally:
        if fw is not None:
            fw.stop()
        transport.close()


def scenario_design(df: DesignFile, scen: Scenario) -> DesignFile:
    """The design a scenario runs: ``df`` with the scenario's nominal law (case 4: pole placement)."""
    return df if scen.nominal == df.nominal else df.with_(nominal=scen.nominal)


def firmware_for(df: DesignFile) -> Path:
    """The Linux firmware generated from ``df``, built if needed.

    The committed design is ``build/twmr-fw-linux`` (``make -C firmware``); any
    other design (a scenario variant, a user's TOML) gets its constants
    generated into ``build/config-<hash>/`` and its own executable in
    ``build/fw-<hash>/``.
    """
    from . import verify  # codegen machinery; imported here to keep start-up lean

    cfg = verify.config_dir(df)
    if cfg.resolve() == (REPO_ROOT / "firmware" / "generated").resolve():
        exe, make_args = DEFAULT_FIRMWARE, [f"{DEFAULT_FIRMWARE}"]
    else:
        out = REPO_ROOT / "build" / f"fw-{df.sha256()[:16]}"
        exe, make_args = out / "twmr-fw-linux", [f"BUILD={out}", f"CFG={cfg}", str(out / "twmr-fw-linux")]
    if not exe.exists() or any(exe.stat().st_mtime < f.stat().st_mtime for f in cfg.glob("oismc_config.*")):
        cmd = ["make", "-s", "-C", str(REPO_ROOT / "firmware"), *make_args]
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise HilError(f"building the firmware for design {df.sha256()[:12]} failed: {r.stderr.strip()[-400:]}")
    return exe


def _refs_raw(scen: Scenario, t: float) -> tuple[int, int]:
    pos, head = scen.setpoints.at(t)
    return math.floor(pos / POSITION_REF_LSB_M + 0.5), math.floor(head / HEADING_REF_LSB_RAD + 0.5)


class _Runner:
    """State of one run: counters, the twin, the expected firmware counters, the log."""

    def __init__(self, bus: Transport, fw: FirmwareProcess | None, fx: FixedPointDesign, timeout_s: float) -> None:
        self.bus = bus
        self.fw = fw
        self.codec = proto_mod.protocol()
        self.twin = TwinController(fx)
        self.timeout_s = timeout_s
        self.cmd_counter = 0
        self.torque_counter: int | None = None  # learnt from the first torque frame after enable
        self.sent = 0
        self.received = 0
        self.status: proto_mod.StatusFrame | None = None
        self.rejects: proto_mod.RejectsFrame | None = None
        self.s_raw = (0, 0)

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(arbitration_id, data)
        self.sent += 1

    def command(self, mode_request: int, pos_raw: int, head_raw: int) -> None:
        data = self.codec.encode_command(self.cmd_counter, mode_request, pos_raw, head_raw)
        self.send(proto_mod.HOST_COMMAND_ID, data)
        self.cmd_counter = (self.cmd_counter + 1) % COUNTER_MOD

    def receive(self, deadline: float, step: int) -> Frame | None:
        """The next firmware frame before ``deadline`` (wall clock), or None."""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.bus.recv(min(left, 0.05))
            if msg is None:
                if self.fw is not None:
                    self.fw.check_alive(step)
                continue
            self.received += 1
            if msg.arbitration_id < 0:
                continue  # an extended, remote or error frame: not one of ours
            return msg

    def absorb(self, msg: Frame) -> None:
        """Keep the latest status/telemetry/rejects (protocol errors in those are reported, not fatal)."""
        try:
            if msg.arbitration_id == proto_mod.FW_STATUS_ID:
                self.status = self.codec.decode_status(msg.data)
            elif msg.arbitration_id == proto_mod.FW_TELEMETRY_ID:
                tel = self.codec.decode_telemetry(msg.data)
                self.s_raw = (tel.s1_raw, tel.s2_raw)
            elif msg.arbitration_id == proto_mod.FW_REJECTS_ID:
                self.rejects = self.codec.decode_rejects(msg.data)
        except ProtocolError:
            pass

    def wait_mode(self, mode: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.status is None or self.status.mode != mode:
            msg = self.receive(deadline, -1)
            if msg is None:
                got = "no status frame" if self.status is None else f"mode {proto_mod.Mode(self.status.mode).name}"
                raise HilError(f"firmware did not enter {proto_mod.Mode(mode).name} within {timeout_s:g} s ({got})")
            if msg.arbitration_id == proto_mod.TORQUE_COMMAND_ID:
                tq = self.codec.decode_torque(msg.data)
                self.torque_counter = (tq.counter + 1) % COUNTER_MOD
            self.absorb(msg)


def run_hil(
    scenario_name: str,
    *,
    plant_preset: str | None = None,
    design_path: Path | str | None = None,
    mode: Mode = "lockstep",
    interface: str = "socketcan",
    channel: str = "vcan0",
    firmware: Path | None = DEFAULT_FIRMWARE,
    duration_s: float | None = None,
    timeout_s: float = 1.0,
    log_path: Path | None = None,
    progress: bool = False,
    telemetry: bool = False,
    fast: bool = True,
    faults: str | None = None,
    seed: int = 0,
    events_path: Path | None = None,
    on_fault: str = "stop",
    record_path: Path | None = None,
    live_port: int | None = None,
    live_host: str = "127.0.0.1",
) -> HilResult:
    """Run ``scenario_name`` with the firmware in the loop.

    Parameters
    ----------
    scenario_name : a ``twmr.scenarios`` name.
    plant_preset : the simulated plant (default: the design's preset).
    design_path : design TOML the firmware was generated from (default design/default.toml).
    mode : ``"lockstep"`` or ``"realtime"``.
    interface, channel : any python-can interface and channel.
    firmware : the Linux firmware executable to start, or None when the firmware
        runs elsewhere (a real board on ``channel``). The default is the build of
        the design the scenario runs (``firmware_for(scenario_design(...))``).
    duration_s : override the scenario's duration.
    timeout_s : lockstep wait for each torque frame before the run is failed.
    log_path : frame log (.log candump, .asc, .blf); None for none.
    progress : show a tqdm bar.
    telemetry : receive (and log) the per-step FwStatus/FwTelemetry frames during
        the run too. Off by default: each received frame costs python-can
        ~0.5 ms inside the emulated guest, and the twin already knows s; the
        final status and reject counters are read after the run either way.
    fast : use the raw-SocketCAN fast path for ``interface="socketcan"``
        (``twmr.transport``); False goes through python-can like every other
        interface.
    faults : a fault spec (``twmr.faultbus``, docs/faults.md): the run goes through the
        fault-injecting bus and ``twmr.faultrun`` (lockstep only), which predicts every
        firmware frame with the firmware model and reports in ``HilResult.faults``.
    seed : seed of the fault RNGs.
    events_path : JSON lines of every action of the fault injector.
    on_fault : what the faulted run does when the firmware latches FAULT: ``stop``,
        ``clear`` (explicit CLEAR_FAULT, then ENABLE) or ``continue``.
    record_path : an MCAP recording of the run (``twmr.recording``); None for none.
    live_port, live_host : serve the run live to Foxglove (``twmr.liveview``) on this port (0: any free one).

    In lockstep the firmware this starts runs on the simulator's clock
    (``--clock can``): each step sends a SimClock frame, so the watchdog and the
    heartbeat count simulated periods (a slow guest never looks like a lost bus).
    """
    if mode not in ("lockstep", "realtime"):
        raise UsageError(f"unknown HIL mode {mode!r}; known: lockstep, realtime")
    scen = scenario(scenario_name)
    df = scenario_design(load_design(design_path), scen)
    fx = fixed_point_design(df)
    if firmware == DEFAULT_FIRMWARE:
        firmware = firmware_for(df)
    ts = df.ts_s
    pl = plant(plant_preset or df.plant)
    if faults is not None:
        if mode != "lockstep":
            raise UsageError("faults need --mode lockstep: in real time the firmware's clock makes them unrepeatable")
        if firmware is None:
            raise UsageError("faults need a firmware the runner starts (its restarts and exit counters are part of it)")
        if record_path is not None or live_port is not None:
            raise UsageError("--record and --live are not wired into fault runs yet (twmr.faultrun has its own loop)")
        from .faultrun import run_faulted  # only fault runs pay for the model and the injector

        return run_faulted(scen, fx=fx, pl=pl, spec=faults, seed=seed, interface=interface, channel=channel,
                           firmware=firmware, duration_s=duration_s, timeout_s=timeout_s, log_path=log_path,
                           events_path=events_path, on_fault=on_fault, telemetry=telemetry,
                           progress=progress)  # fmt: skip
    loop = SampledLoop(pl, scen, ts)
    dur = scen.duration_s if duration_s is None else duration_s
    n = math.floor(dur / ts + 1e-9) + 1
    xs = np.empty((n, 6))
    us = np.zeros((n, 2))
    ss = np.zeros((n, 2))
    refs = np.zeros((n, 6))
    latency: list[float] = []
    mismatches: list[Mismatch] = []
    n_mismatch = 0
    misses = 0
    rec = open_recorder(record_path, live_port, live_host, scenario=scen.name, plant=pl.name, mode=mode,
                        design_sha256=df.sha256(), ts_s=ts, faults=faults, seed=seed, interface=interface,
                        channel=channel, firmware=firmware or "external")  # fmt: skip
    s_scale, s_wire = 2.0 ** -float(fx.s_frac), 2.0**-proto_mod.S_WIRE_FRAC
    log = FrameLog(channel) if rec is None else rec.frame_log(channel)
    # Lockstep: the simulator owns time (PX4 style): the firmware ticks on the SimClock frame
    # sent every step, so a slow emulated guest never looks like a lost bus. Realtime: it ticks at Ts.
    tick_us = 0 if mode == "lockstep" else round(ts * 1e6)
    sim_clock = mode == "lockstep" and firmware is not None
    perf = time.perf_counter
    split = [0.0] * len(TIMING_PARTS)  # seconds spent per part, summed over the steps
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="step", desc=f"hil {scen.name}", leave=False)
    t_start = time.monotonic()
    steps = 0
    try:
        transport = open_transport(interface, channel, log, fast=fast)
        with _session(transport, channel, firmware, tick_us, "can" if sim_clock else None) as (bus, fw):
            r = _Runner(bus, fw, fx, timeout_s)
            pos_raw, head_raw = _refs_raw(scen, 0.0)
            r.command(proto_mod.ModeRequest.ENABLE, pos_raw, head_raw)
            r.wait_mode(proto_mod.Mode.RUN, timeout_s=max(2.0, 5 * timeout_s))
            r.twin.reset()
            if not telemetry:
                # The kernel drops what we do not need in the hot loop.
                bus.receive_only((proto_mod.TORQUE_COMMAND_ID,))
            u_held = (0.0, 0.0)
            t0_wall = time.monotonic()
            for k in range(n):
                t_sim = k * ts
                refs_k = _refs_raw(scen, t_sim)
                if refs_k != (pos_raw, head_raw):
                    pos_raw, head_raw = refs_k
                    r.command(proto_mod.ModeRequest.NONE, pos_raw, head_raw)
                c0 = perf()
                raw: RawInput = loop.sample()
                c1 = perf()
                split[0] += c1 - c0
                xs[k] = loop.x
                refs[k, 2], refs[k, 4] = pos_raw * POSITION_REF_LSB_M, head_raw * HEADING_REF_LSB_RAD
                if mode == "realtime":
                    wait = t0_wall + k * ts - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                set_counter = k % COUNTER_MOD
                imu, left, right = r.codec.encode_sensors(
                    set_counter, raw.pitch_raw, raw.pitch_rate_raw, raw.yaw_rate_raw,
                    raw.enc_left_raw, raw.speed_left_raw, raw.enc_right_raw, raw.speed_right_raw,
                )  # fmt: skip
                t_sent = time.monotonic()
                c2 = perf()
                split[1] += c2 - c1
                if sim_clock:  # the period of set k begins: tick k (the first one sets the reference)
                    r.send(proto_mod.SIM_CLOCK_ID, r.codec.encode_clock(k % COUNTER_MOD, k))
                r.send(proto_mod.IMU_ID, imu)
                r.send(proto_mod.WHEEL_LEFT_ID, left)
                r.send(proto_mod.WHEEL_RIGHT_ID, right)
                c3 = perf()
                r.twin(raw)
                tq_exp = r.twin.out.torque_raw
                c4 = perf()
                split[2] += c4 - c3
                deadline = t_sent + (timeout_s if mode == "lockstep" else ts)
                got = None
                while got is None:
                    msg = r.receive(deadline, k)
                    if msg is None:
                        break
                    if msg.arbitration_id != proto_mod.TORQUE_COMMAND_ID:
                        r.absorb(msg)
                        continue
                    tq = r.codec.decode_torque(msg.data)
                    if tq.sensor_counter != set_counter or tq.step != k & 0xFFFF:
                        r.torque_counter = (tq.counter + 1) % COUNTER_MOD
                        continue  # an unsolicited or stale frame; keep waiting for ours
                    got = (msg, tq)
                c5 = perf()
                split[3] += (c3 - c2) + (c5 - c4)
                if got is None:
                    if mode == "lockstep":
                        raise HilError(
                            f"timeout: no TorqueCommand for step {k} (t = {t_sim:.3f} s) within {timeout_s:g} s"
                        )
                    misses += 1
                    if rec is not None:
                        rec.event(t_sim, "deadline_miss", f"step {k}: no TorqueCommand within Ts, torque held")
                else:
                    msg, tq = got
                    latency.append(time.monotonic() - t_sent)
                    counter = r.torque_counter if r.torque_counter is not None else tq.counter
                    expected = r.codec.encode_torque(counter, set_counter, tq_exp[0], tq_exp[1], k)
                    r.torque_counter = (tq.counter + 1) % COUNTER_MOD
                    if bytes(msg.data) != expected:
                        n_mismatch += 1
                        if len(mismatches) < 10:
                            mismatches.append(Mismatch(k, expected.hex(), bytes(msg.data).hex()))
                        if rec is not None:
                            rec.event(t_sim, "mismatch", f"step {k}: expected {expected.hex()}, got {msg.data.hex()}")
                    u_held = (tq.torque_left_raw * TORQUE_LSB_NM, tq.torque_right_raw * TORQUE_LSB_NM)
                us[k] = u_held
                ss[k] = r.twin.out.s_raw
                if rec is not None:
                    s_tw = r.twin.out.s_raw
                    rec.step(t_sim, xs[k], (tq_exp[0] * TORQUE_LSB_NM, tq_exp[1] * TORQUE_LSB_NM), u_held,
                             (s_tw[0] * s_scale, s_tw[1] * s_scale),
                             (r.s_raw[0] * s_wire, r.s_raw[1] * s_wire) if telemetry else None, refs[k])  # fmt: skip
                steps = k + 1
                if bar is not None:
                    bar.update(1)
                c6 = perf()
                split[1] += c6 - c5
                if k + 1 < n:
                    loop.apply(*u_held)
                split[4] += perf() - c6
            wall = time.monotonic() - t0_wall
            # The final status and reject counters: DISABLE makes the firmware report them.
            bus.receive_only(_FW_IDS)
            r.command(proto_mod.ModeRequest.DISABLE, pos_raw, head_raw)
            end = time.monotonic() + max(0.2, timeout_s)
            r.status = None
            while (r.status is None or r.status.mode != proto_mod.Mode.IDLE) and (msg := r.receive(end, n)) is not None:
                r.absorb(msg)
            sent, received = r.sent, r.received
            status, rejects = r.status, r.rejects
    finally:
        if log_path is not None:
            log.write(log_path)
        if rec is not None:
            rec.close(sys.exc_info()[1], {"steps": steps, "mismatches": n_mismatch, "deadline_misses": misses})
        if bar is not None:
            bar.close()
    t = np.arange(steps, dtype=np.float64) * ts
    sim = SimResult(scen.name, pl.name, "oismc-firmware", t, xs[:steps], us[:steps], ss[:steps] * s_scale, refs[:steps])
    return HilResult(
        scenario=scen.name,
        plant=pl.name,
        mode=mode,
        channel=channel,
        interface=interface,
        ts_s=ts,
        steps=steps,
        mismatches=n_mismatch,
        mismatch_examples=mismatches,
        sim=sim,
        latency_s=np.array(latency),
        deadline_misses=misses,
        wall_s=wall if steps else time.monotonic() - t_start,
        firmware=str(firmware) if firmware is not None else f"external on {interface}:{channel}",
        design_sha256=df.sha256(),
        final_status={} if status is None else status._asdict(),
        rejects={} if rejects is None else rejects._asdict(),
        frames_sent=sent,
        frames_received=received,
        log_path=str(log_path) if log_path is not None else None,
        timing_s=dict(zip(TIMING_PARTS, split, strict=True)),
    )
