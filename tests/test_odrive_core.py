"""The firmware core on the ODrive bus profile against the one oracle (FirmwareModel), frame for frame.

The core is built in-process (firmware/inproc) from design/odrive.toml's generated constants, so its
bus_config.h selects BUS_PROFILE_ODRIVE; the model is chosen by the same design's [bus] profile.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from twmr.control.designfile import DesignFile, load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.target import inproc, verify
from twmr.wire import imuframe, odrive, periods
from twmr.wire import protocol as proto_mod
from twmr.wire.odrive import AxisError, AxisState

REPO = Path(__file__).resolve().parents[1]
DESIGN = REPO / "design" / "odrive.toml"
CODEC = proto_mod.protocol()
NAN, INF, DENORMAL = 0x7FC00000, 0x7F800000, 0x00000001
Sent = tuple[int, bytes]


@pytest.fixture(scope="module")
def design() -> DesignFile:
    return load_design(DESIGN)


@pytest.fixture(scope="module")
def library(design: DesignFile, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return inproc.build(cfg_dir=verify.config_dir(design), build_dir=tmp_path_factory.mktemp("odrive"))


class Pair:
    """The C core and the model side by side: every frame goes into both, and their answers must agree."""

    def __init__(self, library: Path, design: DesignFile) -> None:
        self.fw = inproc.InProcessFirmware(library)
        self.model = FirmwareModel(fixed_point_design(design))
        self.bus = design.bus
        assert self.fw.start() == self.model.on_boot()
        self.counters = {proto_mod.HOST_COMMAND_ID: 0, proto_mod.SIM_CLOCK_ID: 0, imuframe.IMU_SAMPLE_ID: 0}
        #: The axes' heartbeat, every 100 ms in control periods; 0: none.
        self.hb_every = round(periods.ODRIVE_HEARTBEAT_PERIOD_S / design.ts_s)
        self.answers: list[Sent] = []  # every frame the pair answered, in order

    def send(self, fid: int, data: bytes) -> list[Sent]:
        got = self.fw.send(fid, data)
        want = self.model.on_frame(fid, data)
        assert got == want, (hex(fid), data.hex())
        self.answers.extend(got)
        v = self.model.last
        assert self.fw.last_reject == (REJECT_CLASSES[v.reject] if v.rejected and v.reject is not None else None)
        return got

    def _next(self, fid: int) -> int:
        c = self.counters[fid]
        self.counters[fid] = (c + 1) % 15
        return c

    def command(self, request: int) -> list[Sent]:
        return self.send(proto_mod.HOST_COMMAND_ID, CODEC.encode_command(self._next(proto_mod.HOST_COMMAND_ID),
                                                                          request))  # fmt: skip

    def clock(self, tick: int) -> list[Sent]:
        return self.send(proto_mod.SIM_CLOCK_ID, CODEC.encode_clock(self._next(proto_mod.SIM_CLOCK_ID), tick))

    def imu(self, gy: int, gz: int, ax: int) -> list[Sent]:
        return self.send(imuframe.IMU_SAMPLE_ID, imuframe.encode(self._next(imuframe.IMU_SAMPLE_ID), gy, gz, ax))

    def encoder(self, side: int, pos_bits: int, vel_bits: int) -> list[Sent]:
        node = (self.bus.left_node_id, self.bus.right_node_id)[side]
        return self.send(odrive.frame_id(node, odrive.GET_ENCODER_ESTIMATES),
                         odrive.encode_encoder_estimates(pos_bits, vel_bits))  # fmt: skip

    def heartbeat(self, side: int, error: int = 0, state: int = AxisState.CLOSED_LOOP_CONTROL) -> list[Sent]:
        node = (self.bus.left_node_id, self.bus.right_node_id)[side]
        return self.send(odrive.frame_id(node, odrive.HEARTBEAT), odrive.encode_heartbeat(error, state))

    def step(self, k: int, pos: float = 0.0, vel: float = 0.0, imu: tuple[int, int, int] = (0, 0, 8192)) -> list[Sent]:
        self.clock(k)
        if self.hb_every and k % self.hb_every == 0:
            self.heartbeat(0)
            self.heartbeat(1)
        self.encoder(0, odrive.f32_bits(pos), odrive.f32_bits(vel))
        self.encoder(1, odrive.f32_bits(-pos), odrive.f32_bits(-vel))
        return self.imu(*imu)


def _ids(frames: list[Sent]) -> list[int]:
    return [f for f, _ in frames]


def test_enable_arms_both_axes_in_torque_mode_then_each_step_sends_two_torques(
    library: Path, design: DesignFile
) -> None:
    p = Pair(library, design)
    p.step(0)
    out = p.command(proto_mod.ModeRequest.ENABLE)
    n0, n1 = design.bus.left_node_id, design.bus.right_node_id
    assert _ids(out) == [odrive.frame_id(n0, odrive.SET_CONTROLLER_MODE), odrive.frame_id(n0, odrive.SET_AXIS_STATE),
                         odrive.frame_id(n1, odrive.SET_CONTROLLER_MODE), odrive.frame_id(n1, odrive.SET_AXIS_STATE),
                         proto_mod.FW_STATUS_ID]  # fmt: skip
    assert out[0][1] == odrive.encode_set_controller_mode(1, 1)
    assert out[1][1] == odrive.encode_set_axis_state(AxisState.CLOSED_LOOP_CONTROL)
    for k in range(1, 40):
        out = p.step(k, pos=0.01 * k, vel=0.2, imu=(30, -5, 8192 // 50))
        torques = [odrive.frame_id(n0, odrive.SET_INPUT_TORQUE), odrive.frame_id(n1, odrive.SET_INPUT_TORQUE)]
        assert _ids(out)[:2] == torques
    assert p.model.mode == proto_mod.Mode.RUN
    tl, tr = p.model.last_torque_raw
    assert (tl, tr) != (0, 0)
    # direction * torque / gear ratio: the right motor is mirrored
    left = odrive.bits_f32(odrive.decode_set_input_torque(out[0][1]))
    right = odrive.bits_f32(odrive.decode_set_input_torque(out[1][1]))
    assert left == pytest.approx(tl / 256 / design.bus.gear_ratio, rel=1e-6)
    assert right == pytest.approx(-tr / 256 / design.bus.gear_ratio, rel=1e-6)


@pytest.mark.parametrize(("bits", "cls"), [(NAN, "nan"), (INF, "inf"), (0xFF800000, "inf"), (DENORMAL, "denormal"),
                                          (0x80000001, "denormal"), (0x7F7FFFFF, "range")])  # fmt: skip
def test_bad_floats_from_a_drive_are_rejected_and_counted_in_their_class(
    library: Path, design: DesignFile, bits: int, cls: str
) -> None:
    p = Pair(library, design)
    p.step(0, pos=1.0, vel=2.0)
    assert p.model.nodes is not None
    before = p.model.nodes.axes[0].enc_raw
    p.encoder(0, bits, odrive.f32_bits(0.5))
    assert p.fw.last_reject == "out_of_range"
    p.encoder(0, odrive.f32_bits(0.5), bits)
    nodes = p.model.nodes
    assert nodes is not None
    assert p.fw.f32_rejects() == nodes.f32_rejects == {**dict.fromkeys(("nan", "inf", "denormal", "range"), 0), cls: 2}
    assert nodes.axes[0].enc_raw == before
    assert p.fw.summary()["rejects"]["out_of_range"] == 2


def test_an_axis_error_latches_fault_and_idles_both_axes_then_clear_sends_clear_errors(
    library: Path, design: DesignFile
) -> None:
    p = Pair(library, design)
    p.step(0)
    p.command(proto_mod.ModeRequest.ENABLE)
    p.step(1)
    out = p.heartbeat(1, error=AxisError.WATCHDOG_TIMER_EXPIRED, state=AxisState.IDLE)
    n0, n1 = design.bus.left_node_id, design.bus.right_node_id
    assert _ids(out) == [odrive.frame_id(n0, odrive.SET_INPUT_TORQUE), odrive.frame_id(n0, odrive.SET_AXIS_STATE),
                         odrive.frame_id(n1, odrive.SET_INPUT_TORQUE), odrive.frame_id(n1, odrive.SET_AXIS_STATE),
                         proto_mod.FW_STATUS_ID]  # fmt: skip
    assert out[1][1] == odrive.encode_set_axis_state(AxisState.IDLE)
    assert p.fw.summary()["fault"] == proto_mod.Fault.AXIS_ERROR == p.model.fault
    out = p.command(proto_mod.ModeRequest.CLEAR_FAULT)
    assert _ids(out) == [odrive.frame_id(n0, odrive.CLEAR_ERRORS), odrive.frame_id(n1, odrive.CLEAR_ERRORS),
                         proto_mod.FW_STATUS_ID]  # fmt: skip
    assert out[0][1] == b"\0"


def test_a_stale_encoder_stream_latches_node_stale_after_four_periods(library: Path, design: DesignFile) -> None:
    p = Pair(library, design)
    p.step(0)
    p.command(proto_mod.ModeRequest.ENABLE)
    for k in range(1, 5):  # at tick 4, periods 1..3 have passed without the right axis' estimates: ridden through
        p.clock(k)
        p.encoder(0, 0, 0)  # the right axis stays silent
        p.imu(0, 0, 0)
        assert p.model.mode == proto_mod.Mode.RUN, k
        assert p.fw.summary()["mode"] == proto_mod.Mode.RUN, k
    p.clock(5)  # the 4th whole period without one has passed: as the sensor watchdog, FAULT at the 4th
    p.encoder(0, 0, 0)
    p.imu(0, 0, 0)
    assert p.model.mode == proto_mod.Mode.FAULT
    assert p.fw.summary()["fault"] == proto_mod.Fault.NODE_STALE == p.model.fault


def test_seeded_traffic_with_faults_agrees_frame_for_frame(design: DesignFile) -> None:
    seed = 20261215
    rep = verify.odrive_core_check(design, steps=1500, seed=seed)
    assert rep["mismatches"] == 0, (seed, rep["examples"])
    assert int(rep["controller_steps"]) > 300, seed  # type: ignore[call-overload]
    assert all(v > 5 for v in rep["f32_rejects"].values()), seed  # type: ignore[attr-defined]


def test_twmr_sensor_frames_are_wrong_id_on_this_profile(library: Path, design: DesignFile) -> None:
    p = Pair(library, design)
    for fid, data in zip(proto_mod.SENSOR_IDS, CODEC.encode_sensors(0, 0, 0, 0, 0, 0, 0, 0), strict=True):
        p.send(fid, data)
        assert p.fw.last_reject == "wrong_id"


def test_at_ts_1_ms_the_heartbeat_and_the_staleness_are_counted_in_time_not_in_ticks(tmp_path: Path) -> None:
    # The tick counts are the design's (bus_config.h from twmr.wire.periods). With the old fixed 60 ticks,
    # at Ts = 1 ms an axis heartbeating every 100 ms went stale after 60 ms: every run latched NODE_STALE.
    text = DESIGN.read_text().replace("encoder_rate_hz = 200.0", "encoder_rate_hz = 1000.0")
    (tmp_path / "odrive-1ms.toml").write_text(text + "\n[sampling]\nts_s = 0.001\n")
    design = load_design(tmp_path / "odrive-1ms.toml")
    assert (periods.heartbeat_ticks(0.001), periods.odrive_heartbeat_stale_ticks(0.001)) == (100, 300)
    p = Pair(inproc.build(cfg_dir=verify.config_dir(design), build_dir=tmp_path / "build"), design)
    p.step(0)
    p.command(proto_mod.ModeRequest.ENABLE)
    rejects_at = []  # FwStatus goes every step in RUN; FwRejects (nothing rejected) only with the heartbeat
    for k in range(1, 451):
        p.answers.clear()
        p.step(k)
        if proto_mod.FW_REJECTS_ID in _ids(p.answers):
            rejects_at.append(k)
    assert p.model.mode == proto_mod.Mode.RUN  # 450 ms of 100 ms heartbeats: never stale
    assert len(rejects_at) == 4 and {b - a for a, b in itertools.pairwise(rejects_at)} == {100}
    p.hb_every = 0  # the axes stop heartbeating; the last came at k = 400
    for k in range(451, 751):
        p.step(k)
        if p.model.mode != proto_mod.Mode.RUN:
            break
    assert p.model.fault == proto_mod.Fault.NODE_STALE and k == 400 + 300 + 1
