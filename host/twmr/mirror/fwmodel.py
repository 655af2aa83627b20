"""A Python model of the firmware core (firmware/core/proto.c + mode.c + fw.c) around the twin: frames in, frames out.

``FirmwareModel`` mirrors the C core function by function: ``on_frame`` is
``fw_on_frame`` (the checks of ``proto_on_frame`` in the same order, the set
assembly, the mode machine, one ``oismc_step`` of the bit-exact twin on a
complete set in RUN), ``on_tick`` is ``fw_on_tick``, ``on_clock_lost`` is
``fw_on_clock_lost``. Each call returns the frames the firmware sends, in
order, as ``(arbitration_id, payload)`` with the E2E counters and CRCs the C
writes, so a HIL runner can predict and compare *every* frame, not only the
torque; ``last`` says what happened to the frame (its rejection class).

It is also the reference receiver of the fault campaign and the fuzz oracle:
whatever it rejects, the firmware must have rejected, in the same class.

The bus profile is the design's (``[bus] profile``, the firmware's
``BUS_PROFILE``), chosen once at construction: on ``odrive`` the sensors are
the IMU Sample (``twmr.wire.imuframe``: the estimator twin
``twmr.control.estimator.step``, then one control step) and the two axes'
CANSimple Heartbeat / Get_Encoder_Estimates (``twmr.wire.odrive``: float32
through ``twmr.fixedpoint.f32q``), and the torque goes out as
Set_Input_Torque per axis, with Set_Controller_Mode / Set_Axis_State /
Clear_Errors on the mode changes (``_OdriveNodes``, fw.c's
``BUS_PROFILE_ODRIVE`` parts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from twmr.control import estimator as est
from twmr.control.designfile import BusConfig
from twmr.fixedpoint.formats import FixedPointDesign, OismcConfig
from twmr.mirror.fwconst import (
    CLOCK_MAX_ADVANCE,
    ODRIVE_ENC_STALE_TICKS,
    REJECT_CLASSES,
    S_WIRE_FRAC,
    S_WIRE_MAX,
    SET_COMPLETE_MASK,
    SIGNAL_MAX_AGE,
    TILT_LIMIT_RAW,
    UNSOLICITED,
    WATCHDOG_PERIODS,
)
from twmr.mirror.twin import TwinController
from twmr.sim.imu import ImuSample
from twmr.sim.sensors import RawInput
from twmr.wire import e2e as e2e
from twmr.wire import imuframe as imuframe
from twmr.wire import odrive as odrive
from twmr.wire import periods as periods
from twmr.wire import protocol as proto_mod

WRONG_ID, WRONG_DLC, BAD_CRC, REPEATED, SKIPPED, OUT_OF_RANGE = range(len(REJECT_CLASSES))
#: The receive slots of ``proto_rx_t`` by arbitration ID (each with its own alive-counter sequence).
RX_SLOTS = {
    proto_mod.HOST_COMMAND_ID: 0,
    proto_mod.IMU_ID: 1,
    proto_mod.WHEEL_LEFT_ID: 2,
    proto_mod.WHEEL_RIGHT_ID: 3,
    proto_mod.SIM_CLOCK_ID: 4,
}
_INT16_MIN = -0x8000
_INT32_MIN = -0x80000000
#: A frame the model sends: (arbitration ID, payload).
Sent = tuple[int, bytes]
_TX_INDEX = {proto_mod.TORQUE_COMMAND_ID: 0, proto_mod.FW_STATUS_ID: 1, proto_mod.FW_TELEMETRY_ID: 2,
             proto_mod.FW_REJECTS_ID: 3, proto_mod.FW_IDENTITY_ID: 4}  # fmt: skip


#: ``FW_AXIS_CMD_*`` of fw.c (ODrive profile): the commands to both axes one call sends.
AXIS_CLEAR_ERRORS, AXIS_CONTROLLER_MODE, AXIS_STATE = 0x01, 0x02, 0x04


@dataclass
class _Tx:
    """``fw_pending_tx``: what one call sends, each message at most once."""

    torque: tuple[int, int, int, int] | None = None  # sensor counter, left, right, step
    status: bool = False
    telemetry: tuple[int, int, int] | None = None  # sensor counter, s1, s2
    rejects: bool = False
    identity: bool = False
    axis_cmds: int = 0  # ODrive profile: AXIS_* bits
    axis_state_req: int = odrive.AxisState.IDLE


@dataclass
class _Axis:
    """``fw_axis``: one ODrive axis as the firmware sees it."""

    hb_stale: int  # FW_ODRIVE_HEARTBEAT_STALE_TICKS: ticks at the design's Ts (twmr.wire.periods)
    enc_raw: int = 0
    speed_raw: int = 0
    enc_age: int = ODRIVE_ENC_STALE_TICKS
    hb_age: int = 0
    axis_error: int = 0
    axis_state: int = 0

    @classmethod
    def at_boot(cls, hb_stale: int) -> _Axis:
        """``fw_init``: both ages start stale, so that RUN needs fresh estimates and a heartbeat first."""
        return cls(hb_stale, hb_age=hb_stale)


@dataclass
class _OdriveNodes:
    """The ODrive profile's part of the firmware state and its frames (fw.c, ``BUS_PROFILE_ODRIVE``)."""

    bus: BusConfig
    est_cfg: est.EstConfig
    hb_stale: int  # FW_ODRIVE_HEARTBEAT_STALE_TICKS of the design
    est_state: est.EstState = field(default_factory=est.EstState)
    est_out: est.EstOutput = field(default_factory=est.EstOutput)
    axes: list[_Axis] = field(default_factory=list)
    f32_rejects: dict[str, int] = field(default_factory=lambda: {"nan": 0, "inf": 0, "denormal": 0, "range": 0})
    imu_counter: int = 0

    def __post_init__(self) -> None:
        self.axes = [_Axis.at_boot(self.hb_stale), _Axis.at_boot(self.hb_stale)]
        b = self.bus
        self.nodes = (b.left_node_id, b.right_node_id)
        self.sides = ("left", "right")
        self.directions = (b.direction_left, b.direction_right)
        self.torque_scale = odrive.f32q.bus_scales(b).torque
        self.ids = frozenset(odrive.frame_id(n, c) for n in self.nodes for c in (
            odrive.CLEAR_ERRORS, odrive.SET_CONTROLLER_MODE, odrive.SET_INPUT_TORQUE, odrive.SET_AXIS_STATE))

    def reset(self) -> None:
        self.est_state, self.est_out = est.EstState(), est.EstOutput()
        self.axes = [_Axis.at_boot(self.hb_stale), _Axis.at_boot(self.hb_stale)]
        self.f32_rejects = dict.fromkeys(self.f32_rejects, 0)
        self.imu_counter = 0

    def axis_frames(self, tx: _Tx, want: frozenset[int] | None) -> list[Sent]:
        """``fw_flush_axes``: per axis Clear_Errors, Set_Controller_Mode, Set_Input_Torque, Set_Axis_State."""
        out: list[Sent] = []
        for a, node in enumerate(self.nodes):
            frames: list[Sent] = []
            if tx.axis_cmds & AXIS_CLEAR_ERRORS:
                frames.append((odrive.frame_id(node, odrive.CLEAR_ERRORS), odrive.encode_clear_errors(0)))
            if tx.axis_cmds & AXIS_CONTROLLER_MODE:
                frames.append((odrive.frame_id(node, odrive.SET_CONTROLLER_MODE), odrive.encode_set_controller_mode(
                    odrive.ControlMode.TORQUE_CONTROL, odrive.InputMode.PASSTHROUGH)))
            if tx.torque is not None:
                bits = odrive.f32q.encode(self.directions[a] * tx.torque[1 + a], self.torque_scale)
                frames.append((odrive.frame_id(node, odrive.SET_INPUT_TORQUE), odrive.encode_set_input_torque(bits)))
            if tx.axis_cmds & AXIS_STATE:
                frames.append((odrive.frame_id(node, odrive.SET_AXIS_STATE),
                               odrive.encode_set_axis_state(tx.axis_state_req)))
            out += [f for f in frames if want is None or f[0] in want]
        return out  # fmt: skip


@dataclass
class Verdict:
    """What ``proto_on_frame`` made of one frame: ``kind`` is rejected/sensor/step/command/clock."""

    kind: str
    reject: int | None = None  #: index into REJECT_CLASSES when rejected

    @property
    def rejected(self) -> bool:
        return self.kind == "rejected"


# One verdict per outcome, shared and never mutated: ``check`` runs for every frame on the wire and hands
# these out instead of building a new object each time (the oracle's per-frame cost in the emulated guest).
_COMMAND, _CLOCK = Verdict("command"), Verdict("clock")
_SENSOR, _STEP = Verdict("sensor"), Verdict("step")
_REJECTED = tuple(Verdict("rejected", why) for why in range(len(REJECT_CLASSES)))
#: ``e2e.check_counter(last, received)`` for every pair of valid counters, looked up instead of called.
_COUNTER_STATUS = tuple(
    tuple(e2e.check_counter(last, received) for received in range(e2e.COUNTER_MODULUS))
    for last in range(e2e.COUNTER_MODULUS)
)
_OK = e2e.CounterStatus.OK


def _s16(b: bytes, i: int) -> int:
    return int.from_bytes(b[i : i + 2], "little", signed=True)


def _s32(b: bytes, i: int) -> int:
    return int.from_bytes(b[i : i + 4], "little", signed=True)


class FirmwareModel:
    """The firmware core on the host, fed frame by frame (see the module docstring).

    Parameters
    ----------
    fx : the fixed-point design the firmware was generated from (or its ``OismcConfig`` plus ``s_frac``).
    clock_can : the firmware was started with ``--clock can`` (SimClock frames are consumed).
    s_frac : fraction bits of s (``OISMC_S_FRAC_BITS``) when ``fx`` is a bare ``OismcConfig``.
    """

    def __init__(
        self,
        fx: FixedPointDesign | OismcConfig,
        *,
        clock_can: bool = True,
        s_frac: int | None = None,
        ts_s: float | None = None,
    ) -> None:
        if isinstance(fx, FixedPointDesign):
            self.cfg = fx.config
            self.s_frac = fx.s_frac
            ts_s = fx.design.ts_s
        else:
            if s_frac is None or ts_s is None:
                raise ValueError("FirmwareModel needs s_frac and ts_s with a bare OismcConfig")
            self.cfg = fx
            self.s_frac = s_frac
        #: The firmware's periods in ticks at this Ts (bus_config.h, generated from twmr.wire.periods).
        self.heartbeat_ticks = periods.heartbeat_ticks(ts_s)
        self.odrive_hb_stale = periods.odrive_heartbeat_stale_ticks(ts_s)
        self.clock_can = clock_can
        #: IDs whose frames are built (None: all); the others only advance their counters (a host that
        #: does not listen to them needs no bytes).
        self.listening: frozenset[int] | None = None
        self.codec = proto_mod.protocol()
        self._seeds = {fid: e2e.data_id_seed(self.codec.data_ids[proto_mod.frame_name(fid)]) for fid in RX_SLOTS}
        self.twin = TwinController(self.cfg)
        #: The ODrive profile's nodes (None: the twmr profile), from the design's [bus], chosen once.
        self.nodes: _OdriveNodes | None = None
        self.rx_slots = RX_SLOTS
        if isinstance(fx, FixedPointDesign) and fx.design.bus.profile == "odrive":
            self.nodes = _OdriveNodes(fx.design.bus, est.estimator_config(fx.design), self.odrive_hb_stale)
            self.rx_slots = {proto_mod.HOST_COMMAND_ID: 0, proto_mod.SIM_CLOCK_ID: 4}
            self._seeds[imuframe.IMU_SAMPLE_ID] = e2e.data_id_seed(imuframe.data_id())
        self.reset()

    # ------------------------------------------------------------------ fw_init ----
    def reset(self) -> None:
        """``fw_init`` (+ ``fw_set_clock``): the state right after boot."""
        self.seen = [False] * 5
        self.last_counter = [0] * 5
        self.rejects = [0] * 6
        self.incomplete_sets = 0
        self.lost_frames = 0  # proto_state.lost_frames: frames skipped inside the counter window
        self.pending_mask = 0
        self.pending_counter = 0
        self.pending = [0] * 7  # pitch, rate, yaw, enc_l, enc_r, speed_l, speed_r
        self.fresh_mask = 0  # proto_state.fresh_*: the last valid value of each sensor message (freshness)
        self.fresh_counter = [0, 0, 0]
        self.fresh_age = [0, 0, 0]
        self.stale_sets = 0
        self.position_ref_raw = 0
        self.heading_ref_raw = 0
        self.clock_seen = False
        self.clock_tick = 0
        self.mode = proto_mod.Mode.IDLE
        self.fault = proto_mod.Fault.NONE
        self.missed_periods = 0
        self.steps_pending = 0  # mode_state.steps_pending: steps since the last clock event
        self.twin.reset()
        self.steps_done = 0
        self.saturation_count = 0
        self.tx_counter = [0, 0, 0, 0, 0]  # torque, status, telemetry, rejects, identity
        self.ticks_since_heartbeat = 0
        self.rejects_reported = 0
        self.controller_steps = 0
        self.clock_frames = 0
        self.last = Verdict("none")
        self.last_torque_raw = (0, 0)
        self.last_torque: tuple[int, int, int, int] | None = None  # sensor counter, left, right, step
        if self.nodes is not None:
            self.nodes.reset()

    # ------------------------------------------------------------------- proto.c ----
    def _reject(self, why: int) -> Verdict:
        self.rejects[why] += 1
        return _REJECTED[why]

    def _gate(self, rx: int, frame_id: int, data: bytes) -> int | None:
        """``proto_gate``: steps 2-4 (DLC, E2E, alive counter); the class to reject in, or None (passed)."""
        if len(data) != 8:
            return WRONG_DLC
        counter = data[1] & 0xF
        if counter == e2e.COUNTER_INVALID or data[0] != e2e.crc8_frame(self._seeds[frame_id], data):
            return BAD_CRC
        if self.seen[rx]:
            # The one rule (e2e.check_counter; proto.c mirrors it), tabulated.
            status = _COUNTER_STATUS[self.last_counter[rx]][counter]
            if status is _OK:
                pass
            elif status is e2e.CounterStatus.REPEATED:
                return REPEATED
            elif status is e2e.CounterStatus.WRONGSEQUENCE:
                self.last_counter[rx] = counter
                return SKIPPED
            elif status is e2e.CounterStatus.OKSOMELOST:
                self.lost_frames += e2e.counter_delta(self.last_counter[rx], counter) - 1
        self.seen[rx] = True
        self.last_counter[rx] = counter
        return None

    def check(self, frame_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> Verdict:
        """``proto_on_frame`` without the fw.c part: the verdict, with the receiver state updated."""
        rx = None if extended or remote else self.rx_slots.get(frame_id)
        if rx is None or (rx == 4 and not self.clock_can):
            return self._reject(WRONG_ID)
        why = self._gate(rx, frame_id, data)
        if why is not None:
            return self._reject(why)
        counter = data[1] & 0xF
        if rx == 0:
            request = data[1] >> 4
            pos, head = _s32(data, 2), _s16(data, 6)
            if request > proto_mod.ModeRequest.IDENTIFY or pos == _INT32_MIN or head == _INT16_MIN:
                return self._reject(OUT_OF_RANGE)
            self.position_ref_raw, self.heading_ref_raw = pos, head
            self._request = request
            return _COMMAND
        if rx == 4:
            tick = int.from_bytes(data[2:6], "little")
            if not self.clock_seen:
                self.clock_seen, self.clock_tick, self._ticks = True, tick, 0
                return _CLOCK
            advance = (tick - self.clock_tick) & 0xFFFFFFFF
            if advance == 0 or advance > CLOCK_MAX_ADVANCE:
                return self._reject(OUT_OF_RANGE)
            self.clock_tick, self._ticks = tick, advance
            return _CLOCK
        if self.pending_mask != 0 and counter != self.pending_counter:
            self.incomplete_sets += 1
            self.pending_mask = 0
        vals: tuple[int, ...]
        slots: tuple[int, ...]
        if rx == 1:
            vals = (_s16(data, 2), _s16(data, 4), _s16(data, 6))
            ok = _INT16_MIN not in vals
            slots, bit = (0, 1, 2), 0x01
        else:
            vals = (_s32(data, 2), _s16(data, 6))
            ok = vals[0] != _INT32_MIN and vals[1] != _INT16_MIN
            slots, bit = ((3, 5) if rx == 2 else (4, 6)), (0x02 if rx == 2 else 0x04)
        if not ok:
            self.fresh_mask &= ~bit
            self.pending_counter = counter
            self.pending_mask |= 0x80
            return self._reject(OUT_OF_RANGE)
        for slot, v in zip(slots, vals, strict=True):
            self.pending[slot] = v
        self.pending_counter = counter
        self.pending_mask |= bit
        i = bit.bit_length() - 1
        self.fresh_mask |= bit
        self.fresh_counter[i], self.fresh_age[i] = counter, 0
        if self.pending_mask != SET_COMPLETE_MASK:
            if rx != 3 or not self._complete_with_fresh(counter):
                return _SENSOR
            self.stale_sets += 1
        self.pending_mask = 0
        return _STEP

    def _complete_with_fresh(self, counter: int) -> bool:
        """``proto_complete_with_fresh``: the missing messages of the set closed by WheelRight, fresh enough."""
        if self.pending_mask & 0x80:
            return False
        for i, bit in enumerate((0x01, 0x02, 0x04)):
            if self.pending_mask & bit:
                continue
            age = e2e.counter_delta(self.fresh_counter[i], counter)
            if not self.fresh_mask & bit or age == 0 or age > SIGNAL_MAX_AGE or self.fresh_age[i] > SIGNAL_MAX_AGE:
                return False
        return True

    # -------------------------------------------------------------------- mode.c ----
    def _fault(self, fault: proto_mod.Fault) -> bool:
        if self.mode == proto_mod.Mode.FAULT:
            return False
        self.mode, self.fault, self.missed_periods = proto_mod.Mode.FAULT, fault, 0
        return True

    def _tick_mode(self) -> bool:
        stepped = self.steps_pending > 0
        if stepped:
            self.steps_pending -= 1
        if self.mode != proto_mod.Mode.RUN:
            self.missed_periods = 0
            return False
        if stepped:
            self.missed_periods = 0
            return False
        self.missed_periods = min(self.missed_periods + 1, WATCHDOG_PERIODS)
        return self.missed_periods >= WATCHDOG_PERIODS and self._fault(proto_mod.Fault.WATCHDOG)

    # ---------------------------------------------------------------------- fw.c ----
    def _zero_torque(self, tx: _Tx) -> None:
        tx.torque = (UNSOLICITED, 0, 0, self.steps_done & 0xFFFF)
        if self.nodes is not None:  # and both axes to IDLE
            tx.axis_cmds |= AXIS_STATE
            tx.axis_state_req = odrive.AxisState.IDLE

    def _tick_into(self, tx: _Tx) -> None:
        self.fresh_age = [min(a + 1, 255) for a in self.fresh_age]  # proto_on_period
        if self._tick_mode():
            self._zero_torque(tx)
            tx.status = True
        if self.nodes is not None:  # fw_odrive_tick: the freshness watchdog of each axis
            stale = False
            for ax in self.nodes.axes:
                # stale after that many whole periods without one (fw_odrive_tick: ages saturate one past it)
                ax.enc_age = min(ax.enc_age + 1, ODRIVE_ENC_STALE_TICKS + 1)
                ax.hb_age = min(ax.hb_age + 1, ax.hb_stale + 1)
                stale = stale or ax.enc_age > ODRIVE_ENC_STALE_TICKS or ax.hb_age > ax.hb_stale
            if stale and self.mode == proto_mod.Mode.RUN:
                self._latch(proto_mod.Fault.NODE_STALE, tx)
        self.ticks_since_heartbeat += 1
        if self.ticks_since_heartbeat >= self.heartbeat_ticks:
            self.ticks_since_heartbeat = 0
            tx.status = True
            tx.rejects = True
        elif sum(self.rejects) != self.rejects_reported:
            tx.rejects = True

    def _s_to_wire(self, s_raw: int) -> int:
        n = self.s_frac - S_WIRE_FRAC
        v = (s_raw + (1 << (n - 1))) >> n if n > 0 else s_raw << -n
        return max(-S_WIRE_MAX, min(S_WIRE_MAX, v))

    def _flush(self, tx: _Tx) -> list[Sent]:
        out: list[Sent] = []
        c = self.tx_counter
        want = self.listening
        if self.nodes is not None:
            out += self.nodes.axis_frames(tx, want)
            if tx.torque is not None:
                self.last_torque_raw = (tx.torque[1], tx.torque[2])
                self.last_torque = tx.torque
        elif tx.torque is not None:
            sc, tl, tr, step = tx.torque
            if want is None or proto_mod.TORQUE_COMMAND_ID in want:
                out.append((proto_mod.TORQUE_COMMAND_ID, self.torque_frame(c[0], sc, tl, tr, step)))
            c[0] = (c[0] + 1) % e2e.COUNTER_MODULUS
            self.last_torque_raw = (tl, tr)
            self.last_torque = tx.torque
        if tx.status:
            if want is None or proto_mod.FW_STATUS_ID in want:
                data = self.codec.encode_status(c[1], int(self.mode), int(self.fault), self.steps_done,
                                                self.saturation_count, self.incomplete_sets)  # fmt: skip
                out.append((proto_mod.FW_STATUS_ID, data))
            c[1] = (c[1] + 1) % e2e.COUNTER_MODULUS
        if tx.telemetry is not None:
            sc, s1, s2 = tx.telemetry
            if want is None or proto_mod.FW_TELEMETRY_ID in want:
                data = self.codec.encode_telemetry(c[2], sc, self._s_to_wire(s1), self._s_to_wire(s2))
                out.append((proto_mod.FW_TELEMETRY_ID, data))
            c[2] = (c[2] + 1) % e2e.COUNTER_MODULUS
        if tx.rejects:
            if want is None or proto_mod.FW_REJECTS_ID in want:
                out.append((proto_mod.FW_REJECTS_ID, self.codec.encode_rejects(c[3], tuple(self.rejects))))
            c[3] = (c[3] + 1) % e2e.COUNTER_MODULUS
            self.rejects_reported = sum(self.rejects)
        if tx.identity:
            if want is None or proto_mod.FW_IDENTITY_ID in want:
                data = self.codec.encode_identity(c[4], self.codec.version, self.cfg.design_tag)
                out.append((proto_mod.FW_IDENTITY_ID, data))
            c[4] = (c[4] + 1) % e2e.COUNTER_MODULUS
        return out

    def torque_frame(self, counter: int, sensor_counter: int, torque_left_raw: int, torque_right_raw: int,
                     step: int) -> bytes:  # fmt: skip
        """The TorqueCommand payload of ``fw_send_torque`` (the one place a torque frame is predicted)."""
        return self.codec.encode_torque(counter, sensor_counter, torque_left_raw, torque_right_raw, step)

    def adopt_counter(self, frame_id: int, counter: int) -> None:
        """Take ``counter`` as the last one the firmware sent for ``frame_id`` (a firmware the host did not boot)."""
        self.tx_counter[_TX_INDEX[frame_id]] = (counter + 1) % e2e.COUNTER_MODULUS

    def repredict_torque(self, counter: int) -> bytes:
        """The last predicted TorqueCommand again, with the alive counter ``counter`` (see ``adopt_counter``)."""
        if self.last_torque is None:
            raise ValueError("no TorqueCommand predicted yet")
        self.tx_counter[0] = (counter + 1) % e2e.COUNTER_MODULUS
        return self.torque_frame(counter, *self.last_torque)

    def _control_step(self, set_counter: int, tx: _Tx) -> None:
        step = self.steps_done & 0xFFFF
        self.steps_done += 1
        pitch = self.pending[0]
        self.steps_pending = min(self.steps_pending + 1, 255)
        tilted = self.mode == proto_mod.Mode.RUN and abs(pitch) > TILT_LIMIT_RAW
        if tilted and self._fault(proto_mod.Fault.TILT_LIMIT) and self.nodes is not None:
            tx.axis_cmds |= AXIS_STATE  # this step's torque is zero already; the drives go to IDLE
            tx.axis_state_req = odrive.AxisState.IDLE
        tl = tr = s1 = s2 = 0
        if self.mode == proto_mod.Mode.RUN:
            p = self.pending
            raw = RawInput(p[0], p[1], p[2], p[3], p[4], p[5], p[6], self.position_ref_raw, self.heading_ref_raw)
            self.twin(raw)
            self.controller_steps += 1
            o = self.twin.out
            tl, tr = o.torque_raw
            s1, s2 = o.s_raw
            self.saturation_count = o.saturation_count
        tx.torque = (set_counter, tl, tr, step)
        tx.telemetry = (set_counter, s1, s2)
        tx.status = True

    def _latch(self, fault: proto_mod.Fault, tx: _Tx) -> None:
        if self._fault(fault):
            self._zero_torque(tx)
            tx.status = True

    def _odrive_frame(self, frame_id: int, data: bytes, tx: _Tx) -> Verdict | None:
        """``fw_odrive_frame``: the IMU Sample and the two axes' CANSimple frames; None for any other frame."""
        nodes = self.nodes
        assert nodes is not None
        if frame_id == imuframe.IMU_SAMPLE_ID:
            why = self._gate(1, frame_id, data)
            if why is not None:
                return self._reject(why)
            gy, gz, ax = imuframe.channels(data)
            o = nodes.est_out
            left, right = nodes.axes
            est.step(nodes.est_cfg, nodes.est_state, ImuSample(0, gy, gz, ax, 0, 0), left.speed_raw, right.speed_raw, o)
            self.pending = [o.pitch_raw, o.pitch_rate_raw, o.yaw_rate_raw, left.enc_raw, right.enc_raw,
                            left.speed_raw, right.speed_raw]  # fmt: skip
            nodes.imu_counter = data[1] & 0xF
            self._control_step(nodes.imu_counter, tx)
            tx.rejects = sum(self.rejects) != self.rejects_reported
            return _STEP
        node, cmd = frame_id >> odrive.CMD_ID_BITS, frame_id & odrive.CMD_ID_MASK
        if node not in nodes.nodes:
            return None
        a = nodes.nodes.index(node)
        if cmd not in (odrive.HEARTBEAT, odrive.GET_ENCODER_ESTIMATES):
            return self._reject(WRONG_ID)
        if len(data) != 8:
            return self._reject(WRONG_DLC)
        axis = nodes.axes[a]
        if cmd == odrive.GET_ENCODER_ESTIMATES:
            ws = odrive.wheel_sample(nodes.bus, nodes.sides[a], odrive.decode_encoder_estimates(data))
            if not ws.ok:
                for status in (ws.pos_status, ws.vel_status):
                    if status != odrive.f32q.Status.OK:
                        nodes.f32_rejects[status.name.lower()] += 1
                return self._reject(OUT_OF_RANGE)
            axis.enc_raw, axis.speed_raw, axis.enc_age = ws.enc_raw, ws.speed_raw, 0
            return _SENSOR
        hb = odrive.decode_heartbeat(data)
        axis.axis_error, axis.axis_state, axis.hb_age = hb.axis_error, hb.axis_state, 0
        if hb.axis_error != 0 and self.mode == proto_mod.Mode.RUN:
            self._latch(proto_mod.Fault.AXIS_ERROR, tx)
        return _SENSOR

    def on_frame(self, frame_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> list[Sent]:
        """``fw_on_frame``: the frames the firmware sends in answer to this one (often none)."""
        if self.nodes is not None and not extended and not remote:
            tx = _Tx()
            v = self._odrive_frame(frame_id, data, tx)
            if v is not None:
                self.last = v
                return self._flush(tx)
        v = self.last = self.check(frame_id, data, extended=extended, remote=remote)
        if v.kind == "sensor" or v.kind == "rejected":
            return []  # nothing to send (what _flush of an empty _Tx returns), without building one
        tx = _Tx()
        if v.kind == "step":
            self._control_step(self.pending_counter, tx)
            tx.rejects = sum(self.rejects) != self.rejects_reported
        elif v.kind == "command":
            req = self._request
            tx.identity = req == proto_mod.ModeRequest.IDENTIFY
            if req == proto_mod.ModeRequest.ENABLE and self.mode == proto_mod.Mode.IDLE:
                self.mode, self.missed_periods, self.steps_pending = proto_mod.Mode.RUN, 0, 0
                self.twin.reset()
                tx.status = True
                if self.nodes is not None:  # torque passthrough, then closed loop
                    tx.axis_cmds = AXIS_CONTROLLER_MODE | AXIS_STATE
                    tx.axis_state_req = odrive.AxisState.CLOSED_LOOP_CONTROL
            elif req == proto_mod.ModeRequest.DISABLE and self.mode == proto_mod.Mode.RUN:
                self.mode = proto_mod.Mode.IDLE
                self._zero_torque(tx)
                tx.status = True
            elif req == proto_mod.ModeRequest.CLEAR_FAULT and self.mode == proto_mod.Mode.FAULT:
                self.mode, self.fault = proto_mod.Mode.IDLE, proto_mod.Fault.NONE
                tx.status = True
                if self.nodes is not None:
                    tx.axis_cmds = AXIS_CLEAR_ERRORS
        elif v.kind == "clock":
            self.clock_frames += 1
            for _ in range(self._ticks):
                self._tick_into(tx)
            if self._ticks:
                self.steps_pending = 0  # mode_on_clock_done
        return self._flush(tx)

    def on_boot(self) -> list[Sent]:
        """``fw_on_boot``: the FwIdentity a port sends once it can."""
        tx = _Tx(identity=True)
        return self._flush(tx)

    def on_tick(self) -> list[Sent]:
        """``fw_on_tick``: one period of the port's own clock."""
        tx = _Tx()
        self._tick_into(tx)
        self.steps_pending = 0  # mode_on_clock_done
        return self._flush(tx)

    def on_clock_lost(self) -> list[Sent]:
        """``fw_on_clock_lost``: the port's SimClock timeout."""
        tx = _Tx()
        if self.mode == proto_mod.Mode.RUN and self._fault(proto_mod.Fault.CLOCK_LOST):
            self._zero_torque(tx)
            tx.status = True
        return self._flush(tx)

    def on_tx_failed(self) -> list[Sent]:
        """``fw_on_tx_failed``: the port could not queue a frame (latches from any mode)."""
        tx = _Tx()
        if self._fault(proto_mod.Fault.TX_FAILED):
            self._zero_torque(tx)
            tx.status = True
        return self._flush(tx)

    def reject_counts(self) -> dict[str, int]:
        """The rejection counters by class name (uint32 in the C, unbounded here)."""
        return dict(zip(REJECT_CLASSES, self.rejects, strict=True))
