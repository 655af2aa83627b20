"""The firmware oracle's second mutation pass: what firmware/core/*.c does that no test in the map pinned.

Where the C core can say, it says: each frame goes into the compiled core in-process and into the model,
and their answers (the frames, the rejection class, the exit summary's counters) must agree. Where the C
has no in-process view (``stale_sets``, the model's own API for a host: ``listening``, ``last``,
``last_torque_raw``, a bare ``OismcConfig``), the test states the rule of the C source it mirrors.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from twmr.control.designfile import DesignFile, load_design
from twmr.fixedpoint.formats import FixedPointDesign, fixed_point_design
from twmr.mirror.fwconst import (
    CLOCK_MAX_ADVANCE,
    S_WIRE_FRAC,
    S_WIRE_MAX,
    TILT_LIMIT_RAW,
    WATCHDOG_PERIODS,
)
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.target import inproc as inproc
from twmr.target import verify as verify
from twmr.wire import e2e as e2e
from twmr.wire import imuframe, odrive
from twmr.wire import protocol as protocol

REPO = Path(__file__).resolve().parents[1]
CODEC = protocol.protocol()
IMU, LEFT, RIGHT = protocol.SENSOR_IDS
INT32_MIN, INT16_MIN = -0x80000000, -0x8000




def _frame(fid: int, layout: struct.Struct, counter: int, *fields: int) -> bytes:
    """A protected frame built by hand (the codec refuses the reserved values these tests send)."""
    data = bytearray(layout.pack(0, counter, *fields))
    data[0] = e2e.crc8_frame(e2e.data_id_seed(CODEC.data_ids[protocol.frame_name(fid)]), bytes(data))
    return bytes(data)


_CMD, _WHEEL, _IMU = struct.Struct("<BBih"), struct.Struct("<BBih"), struct.Struct("<BBhhh")


class Pair:
    """The C core and the model side by side (twmr profile): every frame into both, the answers must agree."""

    def __init__(self, library: Path, model: FirmwareModel, *, clock_can: bool = True) -> None:
        self.fw = inproc.InProcessFirmware(library, clock_can=clock_can)
        self.model = model
        assert self.fw.start() == model.on_boot()

    def send(self, fid: int, data: bytes, **flags: bool) -> list[tuple[int, bytes]]:
        got = self.fw.send(fid, data, **flags)
        want = self.model.on_frame(fid, data, **flags)
        assert got == want, (hex(fid), data.hex())
        v = self.model.last
        assert self.fw.last_reject == (REJECT_CLASSES[v.reject] if v.rejected and v.reject is not None else None)
        return got

    def command(self, counter: int, request: int, pos: int = 0, head: int = 0) -> list[tuple[int, bytes]]:
        return self.send(protocol.HOST_COMMAND_ID, _frame(protocol.HOST_COMMAND_ID, _CMD, counter | request << 4,
                                                          pos, head))  # fmt: skip

    def sensors(self, counter: int, *values: int, only: tuple[int, ...] = (IMU, LEFT, RIGHT)) -> list:
        out = []
        for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_sensors(counter, *values), strict=True):
            if fid in only:
                out += self.send(fid, data)
        return out

    def agree(self) -> dict:
        """The exit summary's counters are the model's."""
        s, m = self.fw.summary(), self.model
        assert s["rejects"] == m.reject_counts()
        assert (s["steps"], s["mode"], s["fault"]) == (m.steps_done, int(m.mode), int(m.fault))
        assert (s["lost_frames"], s["incomplete_sets"]) == (m.lost_frames, m.incomplete_sets)
        assert s["controller_steps"] == m.controller_steps
        return s


def _pair(library: Path, fx: FixedPointDesign, *, clock_can: bool = True) -> Pair:
    return Pair(library, FirmwareModel(fx, clock_can=clock_can), clock_can=clock_can)


# ---------------------------------------------------------------------------- construction ----
@pytest.mark.parametrize(("s_frac", "ts_s"), [(None, None), (16, None), (None, 0.005)])
def test_a_bare_config_needs_both_s_frac_and_ts_s(fx: FixedPointDesign, s_frac, ts_s) -> None:
    with pytest.raises(ValueError, match=r"^FirmwareModel needs s_frac and ts_s with a bare OismcConfig$"):
        FirmwareModel(fx.config, s_frac=s_frac, ts_s=ts_s)


def test_a_bare_config_with_its_s_frac_and_ts_s_is_the_same_firmware(library: Path, fx: FixedPointDesign) -> None:
    # The identity carries the config's design tag, the telemetry s at the design's s_frac: as the C does.
    p = Pair(library, FirmwareModel(fx.config, s_frac=fx.s_frac, ts_s=fx.design.ts_s))
    p.command(0, int(protocol.ModeRequest.IDENTIFY))
    p.command(1, int(protocol.ModeRequest.ENABLE))
    for k, raw in enumerate(inproc.trajectory(6)):
        p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(k, k))
        for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_input(k, raw), strict=True):
            p.send(fid, data)
    p.agree()


def _wire_rule(s_raw: int, shift: int) -> int:
    """fw_s_to_wire: round half up when s has more fraction bits than the wire, widen when fewer; saturate."""
    v = (s_raw + (1 << (shift - 1))) >> shift if shift > 0 else s_raw * (1 << -shift)
    return max(-S_WIRE_MAX, min(S_WIRE_MAX, v))


@pytest.mark.parametrize("shift", [-3, -1, 0, 1, 2, 5])
def test_s_goes_on_the_wire_rounded_half_up_or_widened_as_fw_s_to_wire(fx: FixedPointDesign, shift: int) -> None:
    model = FirmwareModel(fx.config, s_frac=S_WIRE_FRAC + shift, ts_s=fx.design.ts_s)
    model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE)))
    checked = 0
    for k in range(8):  # small sensor values: s stays well inside the wire's range, even widened 8 times
        sent = []
        for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_sensors(k, 1 + k, -k, k % 3, 3 * k, -2 * k, k, 1),
                             strict=True):  # fmt: skip
            sent += model.on_frame(fid, data)
        (tel,) = [CODEC.decode_telemetry(d) for fid, d in sent if fid == protocol.FW_TELEMETRY_ID]
        s1, s2 = model.twin.out.s_raw
        assert (tel.s1_raw, tel.s2_raw) == (_wire_rule(s1, shift), _wire_rule(s2, shift)), (k, s1, s2)
        checked += sum(0 < abs(_wire_rule(s, shift)) < S_WIRE_MAX for s in (s1, s2))
    assert checked > 4  # values inside the wire's range, where rounding and widening show


# ------------------------------------------------------------------------------ proto.c ----
@pytest.mark.parametrize("flags", [{"extended": True}, {"remote": True}, {"extended": True, "remote": True}])
def test_an_extended_or_remote_frame_is_a_wrong_id_whatever_its_id(library: Path, fx: FixedPointDesign, flags) -> None:
    p = _pair(library, fx)
    p.send(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE)), **flags)
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 0), **flags)
    for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_sensors(0, 0, 0, 0, 0, 0, 0, 0), strict=True):
        p.send(fid, data, **flags)
    assert p.fw.last_reject == "wrong_id"
    assert p.agree()["rejects"]["wrong_id"] == 5 and p.model.mode == protocol.Mode.IDLE


def test_a_simclock_is_a_wrong_id_on_a_firmware_with_its_own_clock(library: Path, fx: FixedPointDesign) -> None:
    p = _pair(library, fx, clock_can=False)
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 0))
    assert p.fw.last_reject == "wrong_id"
    p.agree()


@pytest.mark.parametrize(("request_", "pos", "head"), [
    (int(protocol.ModeRequest.ENABLE), INT32_MIN, 0), (int(protocol.ModeRequest.ENABLE), 0, INT16_MIN),
    (int(protocol.ModeRequest.NONE), INT32_MIN, 7), (5, 0, 0), (15, 1, 1)])  # fmt: skip
def test_a_command_with_a_reserved_value_is_out_of_range_and_changes_nothing(
    library: Path, fx: FixedPointDesign, request_: int, pos: int, head: int
) -> None:
    p = _pair(library, fx)
    assert p.command(0, request_, pos, head) == []
    assert p.fw.last_reject == "out_of_range" and p.model.mode == protocol.Mode.IDLE
    p.agree()


def test_the_position_and_heading_references_of_a_command_reach_the_controller(
    library: Path, fx: FixedPointDesign
) -> None:
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE), 0x01234567, -0x2345)
    # large encoder counts and speeds, and a reference that moves with each set
    for k in range(8):
        p.command(k + 1, int(protocol.ModeRequest.NONE), 0x01234567 - 0x111111 * k, 0x1357 - 0x301 * k)
        sent = p.sensors(k, 40 * k, -30, 12 + k, 0x00ABCDEF + 9999 * k, 900 - k, -0x00765432 - 7777 * k, -700 + k)
        (t,) = [CODEC.decode_torque(d) for fid, d in sent if fid == protocol.TORQUE_COMMAND_ID]
        assert (t.torque_left_raw, t.torque_right_raw) != (0, 0)
    p.agree()


@pytest.mark.parametrize(("enc", "speed"), [(INT32_MIN, 5), (5, INT16_MIN), (INT32_MIN, INT16_MIN)])
def test_a_wheel_frame_with_a_reserved_value_is_out_of_range(
    library: Path, fx: FixedPointDesign, enc: int, speed: int
) -> None:
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    p.sensors(0, 0, 0, 0, 0, 0, 0, 0, only=(IMU,))
    for fid in (LEFT, RIGHT):
        p.send(fid, _frame(fid, _WHEEL, 0 if fid == LEFT else 1, enc, speed))
        assert p.fw.last_reject == "out_of_range"
    assert p.agree()["rejects"]["out_of_range"] == 2 and p.model.steps_done == 0


def test_a_rejected_first_sensor_frame_still_opens_its_set(library: Path, fx: FixedPointDesign) -> None:
    # proto.c: an out-of-range sensor frame marks its set bad; the next set's first frame counts it incomplete
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    p.send(IMU, _frame(IMU, _IMU, 0, INT16_MIN, 0, 0))
    p.sensors(1, 1, 2, 3, 4, 5, 6, 7)
    s = p.agree()
    assert s["incomplete_sets"] == 1 and s["steps"] == 1


def test_a_rejected_frame_keeps_its_set_counter(library: Path, fx: FixedPointDesign) -> None:
    # a bad Imu in set 1, then the wheels of set 1: the same set (not a new one), and a bad set never steps
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    p.sensors(0, 1, 2, 3, 4, 5, 6, 7)
    p.send(IMU, _frame(IMU, _IMU, 1, INT16_MIN, 0, 0))
    p.sensors(1, 1, 2, 3, 4, 5, 6, 7, only=(LEFT, RIGHT))
    s = p.agree()
    assert (s["steps"], s["incomplete_sets"]) == (1, 0)
    p.sensors(2, 1, 2, 3, 4, 5, 6, 7)
    assert p.agree()["incomplete_sets"] == 1


def test_an_out_of_range_wheel_takes_away_only_its_own_freshness(library: Path, fx: FixedPointDesign) -> None:
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    # no Imu since boot: a bad WheelLeft must not make the Imu (or anything) fresh
    p.send(LEFT, _frame(LEFT, _WHEEL, 0, INT32_MIN, 0))
    p.sensors(1, 1, 2, 3, 4, 5, 6, 7, only=(LEFT, RIGHT))
    assert p.agree()["steps"] == 0
    # a full set 2; set 3 has a good Imu and a bad WheelLeft; set 4 lacks its Imu: the Imu of set 3 is
    # one set old and still fresh, so WheelRight completes set 4 with it
    p.sensors(2, 1, 2, 3, 4, 5, 6, 7)
    p.sensors(3, 11, 12, 13, 14, 15, 16, 17, only=(IMU,))
    p.send(LEFT, _frame(LEFT, _WHEEL, 3, 5, INT16_MIN))
    p.sensors(4, 21, 22, 23, 24, 25, 26, 27, only=(LEFT, RIGHT))
    assert p.agree()["steps"] == 2 and p.model.stale_sets == 1


def test_stale_sets_counts_each_set_completed_with_a_value_one_set_old(library: Path, fx: FixedPointDesign) -> None:
    # proto.c: stale_sets starts at 0 (proto_init) and counts one per set proto_complete_with_fresh closed
    p = _pair(library, fx)
    assert p.model.stale_sets == 0
    p.command(0, int(protocol.ModeRequest.ENABLE))
    p.sensors(0, 1, 2, 3, 4, 5, 6, 7)
    p.sensors(1, 1, 2, 3, 4, 5, 6, 7, only=(LEFT, RIGHT))  # the Imu of set 0
    assert p.model.stale_sets == 1
    p.sensors(2, 1, 2, 3, 4, 5, 6, 7, only=(IMU, RIGHT))  # the WheelLeft of set 1
    p.sensors(3, 1, 2, 3, 4, 5, 6, 7)
    assert p.agree()["steps"] == 4 and p.model.stale_sets == 2


@pytest.mark.parametrize("advance", [CLOCK_MAX_ADVANCE, CLOCK_MAX_ADVANCE + 1])
def test_a_simclock_may_advance_by_at_most_clock_max_advance(library: Path, fx: FixedPointDesign, advance) -> None:
    p = _pair(library, fx)
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 100))
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(1, 100 + advance))
    assert p.fw.last_reject == (None if advance <= CLOCK_MAX_ADVANCE else "out_of_range")
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(2, 101 + advance))  # accepted only after an accepted one
    p.agree()


def test_the_simclock_tick_is_bytes_2_to_5_only(library: Path, fx: FixedPointDesign) -> None:
    p = _pair(library, fx)
    clk = struct.Struct("<BBIH")
    p.send(protocol.SIM_CLOCK_ID, _frame(protocol.SIM_CLOCK_ID, clk, 0, 7, 0xFFFF))
    p.send(protocol.SIM_CLOCK_ID, _frame(protocol.SIM_CLOCK_ID, clk, 1, 8, 0x0101))  # bytes 6..7 are padding
    assert p.fw.last_reject is None
    p.agree()


# ------------------------------------------------------------------------------- mode.c ----
@pytest.mark.parametrize("pitch", [TILT_LIMIT_RAW, -TILT_LIMIT_RAW, TILT_LIMIT_RAW + 1, -TILT_LIMIT_RAW - 1])
def test_run_latches_tilt_limit_only_above_the_limit(library: Path, fx: FixedPointDesign, pitch: int) -> None:
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    p.sensors(0, pitch, 0, 0, 0, 0, 0, 0)
    assert p.agree()["mode"] == (protocol.Mode.RUN if abs(pitch) <= TILT_LIMIT_RAW else protocol.Mode.FAULT)


def test_the_controller_steps_count_only_steps_in_run(library: Path, fx: FixedPointDesign) -> None:
    p = _pair(library, fx)
    assert p.agree()["controller_steps"] == 0
    p.sensors(0, 1, 2, 3, 4, 5, 6, 7)  # IDLE: a step, not a controller step
    p.command(0, int(protocol.ModeRequest.ENABLE))
    for k in range(1, 4):
        p.sensors(k, 1, 2, 3, 4, 5, 6, 7)
    s = p.agree()
    assert (s["steps"], s["controller_steps"]) == (4, 3)


@pytest.mark.parametrize("extra", [0, 1])
def test_the_steps_credited_to_the_watchdog_saturate_at_255(library: Path, fx: FixedPointDesign, extra: int) -> None:
    # mode.c: steps_pending is a saturating uint8; one SimClock advance runs that many periods, each
    # consuming one credit, and the watchdog counts the periods after the credits run out
    p = _pair(library, fx)
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 0))
    p.command(0, int(protocol.ModeRequest.ENABLE))
    for k in range(300):
        p.sensors(k % 15, 0, 0, 0, 0, 0, 0, 0)
    p.send(protocol.SIM_CLOCK_ID, CODEC.encode_clock(1, 255 + WATCHDOG_PERIODS - 1 + extra))
    assert p.agree()["mode"] == (protocol.Mode.FAULT if extra else protocol.Mode.RUN)


# --------------------------------------------------------------------------------- fw.c ----
def test_a_host_gets_the_identity_only_if_it_listens_to_it(fx: FixedPointDesign) -> None:
    model = FirmwareModel(fx)
    model.listening = frozenset({protocol.FW_STATUS_ID})
    assert model.on_boot() == []  # not built, but its counter moves on as the firmware's does
    model.listening = frozenset({protocol.FW_IDENTITY_ID})
    ((fid, data),) = model.on_boot()
    assert fid == protocol.FW_IDENTITY_ID and data[1] & 0xF == 1


def test_a_fresh_model_has_seen_no_frame_and_commanded_no_torque(fx: FixedPointDesign) -> None:
    model = FirmwareModel(fx)
    for _ in range(2):
        assert model.last.kind == "none" and not model.last.rejected and model.last.reject is None
        assert model.last_torque_raw == (0, 0) and model.last_torque is None
        model.on_frame(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE)))
        model.on_tx_failed()
        assert model.last_torque_raw == (0, 0) and model.last_torque is not None
        model.reset()


def test_the_last_torque_is_the_one_on_the_wire(library: Path, fx: FixedPointDesign) -> None:
    p = _pair(library, fx)
    p.command(0, int(protocol.ModeRequest.ENABLE))
    seen = set()
    for k, raw in enumerate(inproc.trajectory(10)):
        sent = []
        for fid, data in zip(protocol.SENSOR_IDS, CODEC.encode_input(k, raw), strict=True):
            sent += p.send(fid, data)
        (t,) = [CODEC.decode_torque(d) for fid, d in sent if fid == protocol.TORQUE_COMMAND_ID]
        assert p.model.last_torque_raw == (t.torque_left_raw, t.torque_right_raw)
        assert p.model.last_torque == (t.sensor_counter, t.torque_left_raw, t.torque_right_raw, t.step)
        seen.add(t.torque_left_raw != t.torque_right_raw)
    assert True in seen


# ------------------------------------------------------------------------- ODrive profile ----
@pytest.fixture(scope="module")
def odesign() -> DesignFile:
    return load_design(REPO / "design" / "odrive.toml")


@pytest.fixture(scope="module")
def olibrary(odesign: DesignFile, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return inproc.build(cfg_dir=verify.config_dir(odesign), build_dir=tmp_path_factory.mktemp("odrive2"))


def test_on_the_odrive_profile_the_last_torque_is_each_axis_own(olibrary: Path, odesign: DesignFile) -> None:
    bus = odesign.bus
    fw, model = inproc.InProcessFirmware(olibrary), FirmwareModel(fixed_point_design(odesign))
    assert fw.start() == model.on_boot()
    scale = odrive.f32q.bus_scales(bus).torque
    nodes = (bus.left_node_id, bus.right_node_id)

    def send(fid: int, data: bytes) -> list[tuple[int, bytes]]:
        got = fw.send(fid, data)
        assert got == model.on_frame(fid, data), hex(fid)
        return got

    for side, node in enumerate(nodes):
        send(odrive.frame_id(node, odrive.HEARTBEAT), odrive.encode_heartbeat(0, 8))
        send(
            odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES),
            odrive.encode_encoder_estimates(odrive.f32_bits(0.3 - side), odrive.f32_bits(1.5 * side - 0.4)),
        )
    send(protocol.HOST_COMMAND_ID, CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE), 0, 900))
    differ = False
    for k in range(6):
        sent = dict(send(imuframe.IMU_SAMPLE_ID, imuframe.encode(k, 300, -200 + 50 * k, 1000)))
        tl, tr = model.last_torque_raw
        assert model.last_torque is not None and model.last_torque[:3] == (k, tl, tr)
        for a, t in enumerate((tl, tr)):
            bits = odrive.decode_set_input_torque(sent[odrive.frame_id(nodes[a], odrive.SET_INPUT_TORQUE)])
            assert bits == odrive.f32q.encode((bus.direction_left, bus.direction_right)[a] * t, scale)
        differ = differ or tl != tr
    assert differ


def test_on_the_odrive_profile_a_tilt_latch_sends_both_axes_to_idle(olibrary: Path, odesign: DesignFile) -> None:
    bus = odesign.bus
    fw, model = inproc.InProcessFirmware(olibrary), FirmwareModel(fixed_point_design(odesign))
    assert fw.start() == model.on_boot()
    cmd = CODEC.encode_command(0, int(protocol.ModeRequest.ENABLE))
    assert fw.send(protocol.HOST_COMMAND_ID, cmd) == model.on_frame(protocol.HOST_COMMAND_ID, cmd)
    latched: list[tuple[int, bytes]] = []
    for k in range(4000):  # no SimClock: no period passes, only the estimator's pitch grows
        data = imuframe.encode(k % 15, 32767, 0, 0)
        got = fw.send(imuframe.IMU_SAMPLE_ID, data)
        assert got == model.on_frame(imuframe.IMU_SAMPLE_ID, data), k
        if model.mode == protocol.Mode.FAULT:
            latched = got
            break
    assert model.fault == protocol.Fault.TILT_LIMIT == fw.summary()["fault"]
    idle = odrive.encode_set_axis_state(odrive.AxisState.IDLE)
    for node in (bus.left_node_id, bus.right_node_id):
        assert (odrive.frame_id(node, odrive.SET_AXIS_STATE), idle) in latched


def test_clock_frames_counts_the_valid_simclocks_a_port_watches_for_its_timeout(fx: FixedPointDesign) -> None:
    # fw.c: fw_clock_frames starts at 0 (fw_init) and counts each valid SimClock, the first one included
    model = FirmwareModel(fx)
    assert model.clock_frames == 0
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 10))  # the reference
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(0, 11))  # repeated counter: rejected
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(1, 10))  # no advance: rejected
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(2, 12))
    model.on_frame(protocol.SIM_CLOCK_ID, CODEC.encode_clock(3, 13))
    assert model.clock_frames == 3
    model.reset()
    assert model.clock_frames == 0
