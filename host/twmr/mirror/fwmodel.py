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
"""

from __future__ import annotations

from dataclasses import dataclass

from twmr.fixedpoint.formats import FixedPointDesign, OismcConfig
from twmr.mirror.fwconst import (
    CLOCK_MAX_ADVANCE,
    HEARTBEAT_TICKS,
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
from twmr.sim.sensors import RawInput
from twmr.wire import e2e as e2e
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


@dataclass
class _Tx:
    """``fw_pending_tx``: what one call sends, each message at most once."""

    torque: tuple[int, int, int, int] | None = None  # sensor counter, left, right, step
    status: bool = False
    telemetry: tuple[int, int, int] | None = None  # sensor counter, s1, s2
    rejects: bool = False
    identity: bool = False


@dataclass
class Verdict:
    """What ``proto_on_frame`` made of one frame: ``kind`` is rejected/sensor/step/command/clock."""

    kind: str
    reject: int | None = None  #: index into REJECT_CLASSES when rejected

    @property
    def rejected(self) -> bool:
        return self.kind == "rejected"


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
        self, fx: FixedPointDesign | OismcConfig, *, clock_can: bool = True, s_frac: int | None = None
    ) -> None:
        if isinstance(fx, FixedPointDesign):
            self.cfg = fx.config
            self.s_frac = fx.s_frac
        else:
            if s_frac is None:
                raise ValueError("FirmwareModel needs s_frac with a bare OismcConfig")
            self.cfg = fx
            self.s_frac = s_frac
        self.clock_can = clock_can
        #: IDs whose frames are built (None: all); the others only advance their counters (a host that
        #: does not listen to them needs no bytes).
        self.listening: frozenset[int] | None = None
        self.codec = proto_mod.protocol()
        self._seeds = {fid: e2e.data_id_seed(self.codec.data_ids[proto_mod.frame_name(fid)]) for fid in RX_SLOTS}
        self.twin = TwinController(self.cfg)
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

    # ------------------------------------------------------------------- proto.c ----
    def _reject(self, why: int) -> Verdict:
        self.rejects[why] += 1
        return Verdict("rejected", why)

    def check(self, frame_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> Verdict:
        """``proto_on_frame`` without the fw.c part: the verdict, with the receiver state updated."""
        rx = None if extended or remote else RX_SLOTS.get(frame_id)
        if rx is None or (rx == 4 and not self.clock_can):
            return self._reject(WRONG_ID)
        if len(data) != 8:
            return self._reject(WRONG_DLC)
        counter = data[1] & 0xF
        if counter == e2e.COUNTER_INVALID or data[0] != e2e.crc8_update(self._seeds[frame_id], data[1:]):
            return self._reject(BAD_CRC)
        if self.seen[rx]:
            status = e2e.check_counter(self.last_counter[rx], counter)  # the one rule (proto.c mirrors it)
            if status is e2e.CounterStatus.REPEATED:
                return self._reject(REPEATED)
            if status is e2e.CounterStatus.WRONGSEQUENCE:
                self.last_counter[rx] = counter
                return self._reject(SKIPPED)
            if status is e2e.CounterStatus.OKSOMELOST:
                self.lost_frames += e2e.counter_delta(self.last_counter[rx], counter) - 1
        self.seen[rx] = True
        self.last_counter[rx] = counter
        if rx == 0:
            request = data[1] >> 4
            pos, head = _s32(data, 2), _s16(data, 6)
            if request > proto_mod.ModeRequest.IDENTIFY or pos == _INT32_MIN or head == _INT16_MIN:
                return self._reject(OUT_OF_RANGE)
            self.position_ref_raw, self.heading_ref_raw = pos, head
            self._request = request
            return Verdict("command")
        if rx == 4:
            tick = int.from_bytes(data[2:6], "little")
            if not self.clock_seen:
                self.clock_seen, self.clock_tick, self._ticks = True, tick, 0
                return Verdict("clock")
            advance = (tick - self.clock_tick) & 0xFFFFFFFF
            if advance == 0 or advance > CLOCK_MAX_ADVANCE:
                return self._reject(OUT_OF_RANGE)
            self.clock_tick, self._ticks = tick, advance
            return Verdict("clock")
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
                return Verdict("sensor")
            self.stale_sets += 1
        self.pending_mask = 0
        return Verdict("step")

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

    def _tick_into(self, tx: _Tx) -> None:
        self.fresh_age = [min(a + 1, 255) for a in self.fresh_age]  # proto_on_period
        if self._tick_mode():
            self._zero_torque(tx)
            tx.status = True
        self.ticks_since_heartbeat += 1
        if self.ticks_since_heartbeat >= HEARTBEAT_TICKS:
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
        if tx.torque is not None:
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
        if self.mode == proto_mod.Mode.RUN and abs(pitch) > TILT_LIMIT_RAW:
            self._fault(proto_mod.Fault.TILT_LIMIT)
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

    def on_frame(self, frame_id: int, data: bytes, *, extended: bool = False, remote: bool = False) -> list[Sent]:
        """``fw_on_frame``: the frames the firmware sends in answer to this one (often none)."""
        tx = _Tx()
        v = self.last = self.check(frame_id, data, extended=extended, remote=remote)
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
            elif req == proto_mod.ModeRequest.DISABLE and self.mode == proto_mod.Mode.RUN:
                self.mode = proto_mod.Mode.IDLE
                self._zero_torque(tx)
                tx.status = True
            elif req == proto_mod.ModeRequest.CLEAR_FAULT and self.mode == proto_mod.Mode.FAULT:
                self.mode, self.fault = proto_mod.Mode.IDLE, proto_mod.Fault.NONE
                tx.status = True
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
