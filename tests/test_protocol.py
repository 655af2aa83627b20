"""The DBC contract and twmr.wire.protocol: fast codecs agree with cantools, range and E2E rejection, C generation."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

import e2e_oracle
from twmr.control.designfile import load_design
from twmr.errors import ProtocolError
from twmr.wire import busload as busload
from twmr.wire import e2e as e2e
from twmr.wire import protocol as protocol
from twmr.wire.protocol import (
    FW_REJECTS_ID,
    FW_STATUS_ID,
    FW_TELEMETRY_ID,
    HOST_COMMAND_ID,
    IMU_ID,
    SENSOR_IDS,
    TORQUE_COMMAND_ID,
    WHEEL_LEFT_ID,
    WHEEL_RIGHT_ID,
)

REPO = Path(__file__).resolve().parents[1]
GENERATED = REPO / "firmware" / "generated"

i16 = st.integers(-32767, 32767)
i32 = st.integers(-(2**31) + 1, 2**31 - 1)
counters = st.integers(0, 14)


@pytest.fixture(scope="module")
def proto() -> protocol.TwmrProtocol:
    return protocol.protocol()


def test_dbc_has_the_documented_messages(proto: protocol.TwmrProtocol):
    ids = {m.name: m.frame_id for m in proto.db.messages}
    assert ids == {
        "HostCommand": 0x100,
        "TorqueCommand": 0x101,
        "Imu": 0x102,
        "WheelLeft": 0x103,
        "WheelRight": 0x104,
        "FwStatus": 0x105,
        "FwTelemetry": 0x106,
        "FwRejects": 0x107,
        "SimClock": 0x108,
        "FwIdentity": 0x109,
    }
    assert all(m.length == 8 and not m.is_extended_frame for m in proto.db.messages)
    assert sorted(proto.data_ids.values()) == list(range(0x5400, 0x540A))


def test_dbc_scale_factors_state_the_wire_units(proto: protocol.TwmrProtocol):
    scale = {(m.name, s.name): (s.scale, s.unit) for m in proto.db.messages for s in m.signals}
    assert scale["Imu", "Pitch"] == (2**-13, "rad")
    assert scale["Imu", "PitchRate"] == (2**-10, "rad/s")
    assert scale["Imu", "YawRate"] == (2**-10, "rad/s")
    assert scale["WheelLeft", "EncAngle"][0] == pytest.approx(2 * 3.141592653589793 / 4096, rel=1e-15)
    assert scale["WheelRight", "Speed"] == (2**-9, "rad/s")
    assert scale["HostCommand", "PositionRef"] == (2**-10, "m")
    assert scale["HostCommand", "HeadingRef"] == (2**-12, "rad")
    assert scale["TorqueCommand", "TorqueLeft"] == (2**-8, "N*m")
    assert scale["FwTelemetry", "S1"] == (2.0**-protocol.S_WIRE_FRAC, "N*m*s")


def test_worst_case_frame_and_bus_load_match_the_documented_numbers():
    assert protocol.worst_case_frame_bits(8) == 135  # 111 bits + 24 stuff bits
    assert protocol.worst_case_frame_bits(0) == 55 and protocol.worst_case_frame_bits(8, extended=True) == 160
    default = load_design()  # Ts = 5 ms, 1 Mbit/s
    assert busload.bus_load(default) == pytest.approx(0.2187)
    assert busload.bus_load(default, 500_000) == pytest.approx(0.4374)
    six = [busload.Stream("six frames and the heartbeat's two", "both", 8, 6 + 2 / 20)]
    assert busload.bits_per_step(six) / (1_000_000 * 0.005) == pytest.approx(0.1647)
    doc = (REPO / "docs" / "protocol.md").read_text()
    for figure in ("135 bit", "21.9 %", "43.7 %", "16.5 %", "32.9 %"):
        assert figure in doc


@given(counters, i16, i16, i16, i32, i16, i32, i16)
def test_sensor_fast_path_matches_cantools(c, pitch, rate, yaw, enc_l, spd_l, enc_r, spd_r):
    proto = protocol.protocol()
    imu, left, right = proto.encode_sensors(c, pitch, rate, yaw, enc_l, spd_l, enc_r, spd_r)
    assert imu == proto.encode_raw("Imu", {"Pitch": pitch, "PitchRate": rate, "YawRate": yaw}, c)
    assert left == proto.encode_raw("WheelLeft", {"EncAngle": enc_l, "Speed": spd_l}, c)
    assert right == proto.encode_raw("WheelRight", {"EncAngle": enc_r, "Speed": spd_r}, c)
    for frame_id, data in zip(SENSOR_IDS, (imu, left, right), strict=True):
        assert e2e_oracle.check(data, proto.data_ids[protocol.frame_name(frame_id)])
    assert proto.decode_imu(imu) == protocol.ImuFrame(c, pitch, rate, yaw)
    assert proto.decode_wheel(WHEEL_LEFT_ID, left) == protocol.WheelFrame(c, enc_l, spd_l)
    assert proto.decode_wheel(WHEEL_RIGHT_ID, right) == protocol.WheelFrame(c, enc_r, spd_r)


@given(counters, st.integers(0, 15), i16, i16, st.integers(0, 0xFFFF))
def test_torque_round_trip_matches_cantools(c, sensor_counter, left, right, step):
    proto = protocol.protocol()
    data = proto.encode_torque(c, sensor_counter, left, right, step)
    signals = {"SensorCounter": sensor_counter, "TorqueLeft": left, "TorqueRight": right, "Step": step}
    assert data == proto.encode_raw("TorqueCommand", signals, c)
    assert proto.decode_torque(data) == protocol.TorqueFrame(c, sensor_counter, left, right, step)
    assert proto.decode_raw(TORQUE_COMMAND_ID, data) == {"Crc": data[0], "Counter": c, **signals}


@given(counters, st.integers(0, 2), st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFF),
       st.integers(0, 255))  # fmt: skip
def test_status_round_trip_matches_cantools(c, mode, fault, steps, sat, incomplete):
    proto = protocol.protocol()
    data = proto.encode_status(c, mode, fault, steps, sat, incomplete)
    signals = {"Mode": mode, "FaultCode": fault, "StepCount": steps, "SaturationCount": sat,
               "IncompleteSets": incomplete}  # fmt: skip
    assert data == proto.encode_raw("FwStatus", signals, c)
    assert proto.decode_status(data) == protocol.StatusFrame(c, mode, fault, steps, sat, incomplete)


@given(counters, st.integers(0, 15), st.integers(-(2**23) + 1, 2**23 - 1), st.integers(-(2**23) + 1, 2**23 - 1))
def test_telemetry_round_trip_matches_cantools(c, sensor_counter, s1, s2):
    proto = protocol.protocol()
    data = proto.encode_telemetry(c, sensor_counter, s1, s2)
    assert data == proto.encode_raw("FwTelemetry", {"SensorCounter": sensor_counter, "S1": s1, "S2": s2}, c)
    assert proto.decode_telemetry(data) == protocol.TelemetryFrame(c, sensor_counter, s1, s2)


def test_telemetry_saturates_to_24_bits(proto: protocol.TwmrProtocol):
    data = proto.encode_telemetry(0, 1, 2**30, -(2**30))
    assert proto.decode_telemetry(data)[2:] == (2**23 - 1, -(2**23) + 1)


@given(counters, st.lists(st.integers(0, 255), min_size=6, max_size=6))
def test_rejects_round_trip_matches_cantools(c, counts):
    proto = protocol.protocol()
    data = proto.encode_rejects(c, tuple(counts))
    names = ["WrongId", "WrongDlc", "BadCrc", "RepeatedCounter", "SkippedCounter", "OutOfRange"]
    assert data == proto.encode_raw("FwRejects", dict(zip(names, counts, strict=True)), c)
    assert tuple(proto.decode_rejects(data))[1:] == tuple(counts)


@given(counters, st.integers(0, 3), i32, i16)
def test_command_round_trip_matches_cantools(c, request, pos, heading):
    proto = protocol.protocol()
    data = proto.encode_command(c, request, pos, heading)
    signals = {"ModeRequest": request, "PositionRef": pos, "HeadingRef": heading}
    assert data == proto.encode_raw("HostCommand", signals, c)
    assert proto.decode(HOST_COMMAND_ID, data) == protocol.CommandFrame(c, request, pos, heading)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"pitch_raw": -32768}, "pitch_raw"),
        ({"pitch_rate_raw": 32768}, "pitch_rate_raw"),
        ({"yaw_rate_raw": -32768}, "yaw_rate_raw"),
        ({"speed_left_raw": -32768}, "speed_left_raw"),
        ({"speed_right_raw": 40000}, "speed_right_raw"),
        ({"enc_left_raw": -(2**31)}, "enc_left_raw"),
        ({"enc_right_raw": 2**31}, "enc_right_raw"),
    ],
)
def test_out_of_range_sensor_value_is_refused_with_its_name(proto: protocol.TwmrProtocol, kwargs, field):
    values = dict.fromkeys(
        ["pitch_raw", "pitch_rate_raw", "yaw_rate_raw", "enc_left_raw", "speed_left_raw", "enc_right_raw",
         "speed_right_raw"], 0)  # fmt: skip
    values.update(kwargs)
    with pytest.raises(ProtocolError, match=rf"^{field} = -?\d+ is outside its DBC range"):
        proto.encode_sensors(0, **values)


def test_out_of_range_frames_from_the_bus_are_refused(proto: protocol.TwmrProtocol):
    bad_imu = proto.encode_raw("Imu", {"Pitch": -32768}, 3, strict=False)
    with pytest.raises(ProtocolError, match=r"Imu\.Pitch = -32768 is outside its DBC range -32767\.\.32767"):
        proto.decode(IMU_ID, bad_imu)
    bad_cmd = proto.encode_raw("HostCommand", {"ModeRequest": 9}, 3, strict=False)
    with pytest.raises(ProtocolError, match=r"ModeRequest = 9 is outside its DBC range 0\.\.4"):
        proto.decode_command(bad_cmd)
    with pytest.raises(ProtocolError, match="mode_request"):
        proto.encode_command(0, 5)


def test_bad_crc_error_names_the_frame_and_both_crcs(proto: protocol.TwmrProtocol):
    data = bytearray(proto.encode_torque(2, 1, 100, -100, 7))
    data[3] ^= 0x10
    with pytest.raises(ProtocolError, match=r"^TorqueCommand \(0x101\): E2E CRC mismatch: byte 0 is 0x[0-9A-F]{2}, "
                       r"expected 0x[0-9A-F]{2} for data ID 0x5401"):  # fmt: skip
        proto.decode_torque(bytes(data))


def test_wrong_dlc_and_counter_15_and_unknown_id_are_errors(proto: protocol.TwmrProtocol):
    with pytest.raises(ProtocolError, match=r"FwStatus \(0x105\): DLC 7, expected 8"):
        proto.decode(FW_STATUS_ID, bytes(7))
    frame = bytearray(8)
    frame[1] = 0x0F
    frame[0] = e2e.e2e_crc(proto.data_ids["FwTelemetry"], frame)
    with pytest.raises(ProtocolError, match="alive counter 15 is invalid"):
        proto.decode(FW_TELEMETRY_ID, bytes(frame))
    with pytest.raises(ProtocolError, match="0x7FF is not in the DBC"):
        proto.decode(0x7FF, bytes(8))
    with pytest.raises(ProtocolError, match=r"alive counter must be 0\.\.14"):
        proto.encode_torque(15, 0, 0, 0, 0)


def test_masqueraded_frame_fails_under_the_other_id(proto: protocol.TwmrProtocol):
    left, _right = proto.encode_sensors(1, 0, 0, 0, 5, 6, 7, 8)[1:]
    with pytest.raises(ProtocolError, match="CRC mismatch"):
        proto.decode_wheel(WHEEL_RIGHT_ID, left)
    with pytest.raises(ProtocolError, match="not a wheel frame"):
        proto.decode_wheel(IMU_ID, left)


def test_decode_dispatches_every_fw_frame(proto: protocol.TwmrProtocol):
    # Each ID reaches its own decoder: the values come back in that message's fields (a type check would not
    # see two messages decoded with each other's layout).
    assert proto.decode(TORQUE_COMMAND_ID, proto.encode_torque(5, 6, 1, -2, 3)) == protocol.TorqueFrame(5, 6, 1, -2, 3)
    assert proto.decode(FW_STATUS_ID, proto.encode_status(4, 1, 2, 3, 4, 5)) == protocol.StatusFrame(4, 1, 2, 3, 4, 5)
    assert proto.decode(FW_TELEMETRY_ID, proto.encode_telemetry(3, 7, -1, 2)) == protocol.TelemetryFrame(3, 7, -1, 2)
    assert proto.decode(FW_REJECTS_ID, proto.encode_rejects(2, (1, 2, 3, 4, 5, 6))) == protocol.RejectsFrame(
        2, 1, 2, 3, 4, 5, 6
    )


def test_generated_c_is_deterministic_and_committed():
    first = protocol.generate_c_sources()
    second = protocol.generate_c_sources()
    assert first == second
    assert set(first) == {"twmr.h", "twmr.c", "twmr_e2e.h"}
    for name, content in first.items():
        assert b"cantools version" not in content
        assert not re.search(rb"\b(Mon|Tue|Wed|Thu|Fri|Sat|Sun) [A-Z][a-z]{2} +\d+ \d\d:\d\d:\d\d \d{4}\b", content)
        committed = GENERATED / name
        assert committed.is_file(), f"{committed} missing: run twmr codegen"
        assert committed.read_bytes() == content, f"{committed} is stale: run twmr codegen"


def test_generated_e2e_header_carries_the_dbc_data_ids(proto: protocol.TwmrProtocol):
    header = protocol.generate_c_sources()["twmr_e2e.h"].decode()
    for name, data_id in proto.data_ids.items():
        macro = re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()
        assert f"#define TWMR_{macro}_E2E_DATA_ID (0x{data_id:04X}u)" in header


def test_changed_dbc_layout_is_refused(tmp_path: Path):
    text = protocol.DBC_PATH.read_text().replace(" SG_ Pitch : 16|16@1-", " SG_ Pitch : 16|16@1+")
    path = tmp_path / "twmr.dbc"
    path.write_text(text)
    with pytest.raises(ProtocolError, match="DBC message Imu: layout"):
        protocol.TwmrProtocol(protocol.database(path))


def test_unreadable_dbc_is_a_protocol_error(tmp_path: Path):
    path = tmp_path / "broken.dbc"
    path.write_text(protocol.DBC_PATH.read_text().replace(" SG_ PitchRate : 32|16", " SG_ PitchRate : 24|16"))
    with pytest.raises(ProtocolError, match=r"cannot load .*broken\.dbc: .*overlapping"):
        protocol.database(path)
    with pytest.raises(ProtocolError, match="DBC not found"):
        protocol.database(tmp_path / "missing.dbc")


def test_lockstep_codec_cost_is_well_under_100_us(proto: protocol.TwmrProtocol):
    torque = proto.encode_torque(3, 4, -500, 600, 1234)
    best = float("inf")
    n = 2000
    for _ in range(5):
        t0 = time.perf_counter()
        for k in range(n):
            proto.encode_sensors(k % 15, 100, -200, 300, 123456, -77, -98765, 88)
            proto.decode_torque(torque)
        best = min(best, (time.perf_counter() - t0) / n)
    assert best < 50e-6, f"3 sensor encodes + 1 torque decode took {best * 1e6:.1f} us"


def test_encode_input_takes_the_sensor_model_output(proto: protocol.TwmrProtocol):
    from twmr.sim.sensors import RawInput

    raw = RawInput(1, 2, 3, 40000, -40000, 5, -6, 1024, 77)
    assert proto.encode_input(9, raw) == proto.encode_sensors(9, 1, 2, 3, 40000, 5, -40000, -6)
    right = proto.encode_input(9, raw)[2]
    assert proto.decode_wheel(WHEEL_RIGHT_ID, right) == protocol.WheelFrame(9, -40000, -6)


def test_the_protocol_version_is_the_dbc_version_and_is_generated(proto: protocol.TwmrProtocol):
    assert proto.db.version == f"twmr-{proto.version}" and proto.version == 2
    header = protocol.generate_c_sources()[protocol.C_E2E_HEADER_NAME].decode()
    assert f"#define TWMR_PROTOCOL_VERSION ({proto.version}u)" in header


def test_the_identity_frame_round_trips(proto: protocol.TwmrProtocol):
    data = proto.encode_identity(3, 2, 0xF6FF5BC0)
    assert proto.decode(protocol.FW_IDENTITY_ID, data) == protocol.IdentityFrame(3, 2, 0xF6FF5BC0)
    assert data == proto.encode_raw("FwIdentity", {"ProtocolVersion": 2, "DesignHash": 0xF6FF5BC0}, 3)


def test_the_generated_crc_table_is_the_host_table():
    header = protocol.generate_c_sources()[protocol.C_E2E_HEADER_NAME].decode()
    body = header[header.index("TWMR_E2E_CRC8_TABLE_INIT") :]
    values = [int(v, 16) for v in re.findall(r"0x([0-9A-F]{2})u", body)]
    assert tuple(values[:256]) == e2e.CRC8_TABLE
    assert f"#define TWMR_E2E_CRC8_POLY (0x{e2e.CRC8H2F_POLY:02X}u)" in header
