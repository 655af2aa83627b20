"""The host's side of the HIL bus: its receiver checks, its actuator, and the report of a faulted run.

* ``HostReceiver`` checks every frame the host receives (E2E: CRC, counter
  15; the alive counter per ID, with ``twmr.wire.e2e``'s rule), as the firmware
  checks the host's frames: forged TorqueCommand frames of a masquerading
  node, and torque frames the faults corrupted or copied on their way, must
  be rejected here.
* ``Actuator`` is the motor driver: it applies an accepted torque from the
  simulated instant its frame arrived (a delayed frame delays the torque
  within the period), holds it while no valid frame arrives, and zeroes it
  after ``ACTUATOR_TIMEOUT_PERIODS`` periods without one (its own watchdog:
  it guards the firmware's silence, a crash, or torque frames lost on the way).
* ``FaultReport`` is what the faults did and what the firmware and the host
  made of them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from twmr.mirror.fwmodel import WATCHDOG_PERIODS
from twmr.sim.sensors import TORQUE_LSB_NM
from twmr.wire import e2e as e2e
from twmr.wire import protocol as proto_mod

#: The actuator zeroes its torque after this many periods without a valid TorqueCommand (2x the watchdog).
ACTUATOR_TIMEOUT_PERIODS = 2 * WATCHDOG_PERIODS
HOST_REJECT_CLASSES = ("wrong_dlc", "bad_crc", "repeated_counter", "skipped_counter")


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

    def counts(self) -> dict[str, int]:
        return {c: self.rejects.get(c, 0) for c in HOST_REJECT_CLASSES}


class Actuator:
    """The motor driver: accepted torques as they arrive within a period, hold, zero after a timeout."""

    def __init__(self, ts_s: float, timeout_periods: int = ACTUATOR_TIMEOUT_PERIODS) -> None:
        self.ts = ts_s
        self.timeout_s = timeout_periods * ts_s
        self.torque = (0.0, 0.0)
        self.torque_t = 0.0  # when the last valid torque frame took effect
        self.changes: list[tuple[float, float, float]] = []  # (time, left, right) within the current period
        self.held_at_start = (0.0, 0.0)
        self.timeouts = 0  #: times the actuator zeroed a non-zero torque for want of a valid frame

    def begin(self) -> None:
        """A period starts: remember the torque it starts with."""
        self.held_at_start = self.torque

    def take(self, t_s: float, torque_left_raw: int, torque_right_raw: int) -> None:
        """An accepted TorqueCommand took effect at ``t_s``."""
        self.take_nm(t_s, torque_left_raw * TORQUE_LSB_NM, torque_right_raw * TORQUE_LSB_NM)

    def take_nm(self, t_s: float, torque_left_nm: float, torque_right_nm: float) -> None:
        """A wheel torque (N*m) took effect at ``t_s`` (the ODrive profile: what the simulated axes apply)."""
        self.torque = (torque_left_nm, torque_right_nm)
        self.torque_t = t_s
        self.changes.append((t_s, *self.torque))

    @property
    def last(self) -> tuple[float, float]:
        """The torque at the end of what arrived so far."""
        return self.torque

    def segments(self, t0: float) -> list[tuple[float, float, float]]:
        """The torque over [t0, t0 + Ts) as (offset, left, right) pieces, the timeout applied."""
        ts = self.ts
        segs: list[tuple[float, float, float]] = [(0.0, *self.held_at_start)]
        for t, ul, ur in self.changes:
            off = min(max(t - t0, 0.0), ts)
            if off <= segs[-1][0] + 1e-12:
                segs[-1] = (segs[-1][0], ul, ur)
            else:
                segs.append((off, ul, ur))
        self.changes.clear()
        limit_t = self.torque_t + self.timeout_s
        if limit_t < t0 + ts and self.torque != (0.0, 0.0):
            off = max(limit_t - t0, 0.0)
            segs = [s for s in segs if s[0] < off - 1e-12] + [(off, 0.0, 0.0)]
            self.torque = (0.0, 0.0)
            self.timeouts += 1
        return segs


@dataclass
class FaultReport:
    """What the faults did and what the firmware and the host made of them."""

    spec: str
    seed: int
    injector: dict[str, object] = field(default_factory=dict)
    fw_rejects: dict[str, int] = field(default_factory=dict)  #: the firmware's own counters (exit summary)
    expected_rejects: dict[str, int] = field(default_factory=dict)  #: the model's counters for the same frames
    host_rejects: dict[str, int] = field(default_factory=dict)  #: the host's checks of the firmware's frames
    must_reject: int = 0  #: frames built invalid (forged, copies, corrupted) that reached a receiver
    detected: int = 0  #: of those, rejected
    false_accepts: int = 0  #: built-invalid frames accepted, plus firmware counters short of the model's
    #: CANSimple frames corrupted into values the receiver takes (no E2E: undetectable by design)
    undetectable: int = 0
    detected_plausibility: int = 0  #: CANSimple frames corrupted into a float the firmware refuses
    frame_mismatches: int = 0  #: firmware frames differing from the model's (or missing, or unexpected)
    filtered: int = 0  #: frames on the wire outside the robot's ID block (the port's filter drops them)
    torque_frames: int = 0
    torque_lost: int = 0  #: TorqueCommand frames the faults kept from the host (dropped, or invalid on arrival)
    actuator_timeouts: int = 0  #: times the actuator zeroed its torque after ACTUATOR_TIMEOUT_PERIODS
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

    def to_dict(self) -> dict[str, object]:
        return dict(self.__dict__)
