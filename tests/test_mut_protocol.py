"""What the mutation run of twmr.wire.protocol found unpinned: building the codecs from a DBC and refusing a DBC
whose contract changed (each rule with its message), every codec's data ID, and the edges of the range checks."""

from __future__ import annotations

import cantools
import pytest

from twmr.errors import ProtocolError
from twmr.wire import e2e
from twmr.wire import protocol as protocol
from twmr.wire.protocol import (
    FW_IDENTITY_ID,
    FW_REJECTS_ID,
    FW_STATUS_ID,
    FW_TELEMETRY_ID,
    HOST_COMMAND_ID,
    IMU_ID,
    SIM_CLOCK_ID,
    TORQUE_COMMAND_ID,
    WHEEL_LEFT_ID,
    WHEEL_RIGHT_ID,
)

DBC = protocol.DBC_PATH.read_text()
#: firmware/can/twmr.dbc's E2EDataID attributes, written out (0x5400 + the frame's offset in the ID block).
DATA_IDS = {
    "HostCommand": 0x5400,
    "TorqueCommand": 0x5401,
    "Imu": 0x5402,
    "WheelLeft": 0x5403,
    "WheelRight": 0x5404,
    "FwStatus": 0x5405,
    "FwTelemetry": 0x5406,
    "FwRejects": 0x5407,
    "SimClock": 0x5408,
    "FwIdentity": 0x5409,
}


def _built(text: str) -> protocol.TwmrProtocol:
    """Codecs built afresh (not the cached ``protocol()``) from DBC text."""
    return protocol.TwmrProtocol(cantools.database.load_string(text, database_format="dbc"))


def _replaced(old: str, new: str) -> str:
    assert DBC.count(old) == 1, old
    return DBC.replace(old, new)


@pytest.fixture
def fresh() -> protocol.TwmrProtocol:
    # Built per test (a few ms), not once per module: every test that uses the codecs exercises their set-up.
    return protocol.TwmrProtocol(protocol.database())


def test_codecs_built_from_the_dbc_know_every_message_its_data_id_and_the_version(fresh) -> None:
    assert fresh.data_ids == DATA_IDS
    assert {name: m.frame_id for name, m in fresh.messages.items()} == {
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
    assert fresh.db is protocol.database()
    assert fresh.version == 2


def _every_frame(p: protocol.TwmrProtocol) -> dict[str, bytes]:
    imu, left, right = p.encode_sensors(3, 1, 2, 3, 4, 5, 6, 7)
    return {
        "HostCommand": p.encode_command(3, protocol.ModeRequest.ENABLE, 8, 9),
        "TorqueCommand": p.encode_torque(3, 2, 10, -11, 12),
        "Imu": imu,
        "WheelLeft": left,
        "WheelRight": right,
        "FwStatus": p.encode_status(3, 1, 0, 13, 14, 15),
        "FwTelemetry": p.encode_telemetry(3, 2, 16, -17),
        "FwRejects": p.encode_rejects(3, (1, 2, 3, 4, 5, 6)),
        "SimClock": p.encode_clock(3, 18),
        "FwIdentity": p.encode_identity(3, 2, 0xDEADBEEF),
    }


def test_every_encoder_protects_its_frame_under_its_own_data_id_only(fresh) -> None:
    for name, frame in _every_frame(fresh).items():
        assert e2e.check(DATA_IDS[name], frame), name
        assert [other for other, did in DATA_IDS.items() if e2e.check(did, frame)] == [name]


def test_every_decoder_checks_under_its_own_data_id(fresh) -> None:
    frames = _every_frame(fresh)
    ids = {name: m.frame_id for name, m in fresh.messages.items()}
    for name, frame in frames.items():
        fresh.decode(ids[name], frame)  # passes its own check
        for other, other_id in ids.items():
            if other != name and other_id != HOST_COMMAND_ID:
                # The same bytes under another message's ID fail that message's CRC check.
                with pytest.raises(ProtocolError, match="E2E CRC mismatch"):
                    fresh.decode(other_id, frame)
    assert fresh.decode_wheel(WHEEL_LEFT_ID, frames["WheelLeft"]) == protocol.WheelFrame(3, 4, 5)
    assert fresh.decode_wheel(WHEEL_RIGHT_ID, frames["WheelRight"]) == protocol.WheelFrame(3, 6, 7)


def test_the_crc_error_names_the_data_id_it_checked_under(fresh) -> None:
    frame = bytearray(fresh.encode_clock(1, 2))
    frame[0] ^= 0xFF
    good = frame[0] ^ 0xFF
    with pytest.raises(
        ProtocolError,
        match=rf"^SimClock \(0x108\): E2E CRC mismatch: byte 0 is 0x{frame[0]:02X}, expected 0x{good:02X} "
        rf"for data ID 0x5408 \(frame {bytes(frame).hex()}\)$",
    ):
        fresh.decode(SIM_CLOCK_ID, bytes(frame))


def test_a_dbc_without_a_message_is_refused_and_names_it() -> None:
    block = DBC[DBC.index("BO_ 265 FwIdentity") : DBC.index("\n\n", DBC.index("BO_ 265 FwIdentity"))]
    text = DBC.replace(block, "").replace('BA_ "E2EDataID" BO_ 265 21513;\n', "")
    with pytest.raises(ProtocolError, match=r"^DBC has no message FwIdentity$"):
        _built(text)


def test_a_message_moved_to_another_id_is_refused_with_both_ids() -> None:
    text = _replaced("BO_ 264 SimClock", "BO_ 272 SimClock").replace("BO_ 264 21512", "BO_ 272 21512")
    with pytest.raises(
        ProtocolError, match=r"^DBC message SimClock: expected standard ID 0x108 with 8 bytes, got 0x110 with 8$"
    ):
        _built(text)


def test_a_shorter_message_is_refused_with_its_length() -> None:
    text = _replaced("BO_ 264 SimClock: 8", "BO_ 264 SimClock: 7")
    with pytest.raises(ProtocolError, match=r"expected standard ID 0x108 with 8 bytes, got 0x108 with 7$"):
        _built(text)


def test_an_extended_frame_id_is_refused() -> None:
    # DBC marks a 29-bit ID with bit 31; the ID itself stays 0x108.
    ext = str(0x80000000 | SIM_CLOCK_ID)
    text = _replaced("BO_ 264 SimClock", f"BO_ {ext} SimClock").replace("BO_ 264 21512", f"BO_ {ext} 21512")
    with pytest.raises(ProtocolError, match=r"^DBC message SimClock: expected standard ID 0x108 with 8 bytes"):
        _built(text)


def test_a_changed_layout_is_refused_with_both_layouts() -> None:
    text = _replaced(" SG_ Tick : 16|32@1+", " SG_ Tick : 16|24@1+")
    with pytest.raises(ProtocolError) as err:
        _built(text)
    assert str(err.value) == (
        "DBC message SimClock: layout (('Crc', 0, 8, False), ('Counter', 8, 4, False), ('Tick', 16, 24, False)) "
        "differs from the fast path's (('Crc', 0, 8, False), ('Counter', 8, 4, False), ('Tick', 16, 32, False))"
    )


def test_a_message_without_a_data_id_is_refused() -> None:
    text = _replaced('BA_ "E2EDataID" BO_ 264 21512;\n', "")
    with pytest.raises(ProtocolError, match=r"^DBC message SimClock has no E2EDataID attribute$"):
        _built(text)


def test_two_messages_with_one_data_id_are_refused() -> None:
    text = _replaced('BA_ "E2EDataID" BO_ 264 21512;', 'BA_ "E2EDataID" BO_ 264 21513;')
    with pytest.raises(ProtocolError, match=r"^DBC E2EDataID values are not unique$"):
        _built(text)


def test_a_frame_id_outside_the_robot_block_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    # Every ID of the DBC is in the block 0x100..0x10F; moving the block shows the rule and its message.
    monkeypatch.setattr(protocol, "ID_BLOCK_BASE", 0x200)
    with pytest.raises(ProtocolError, match=r"^HostCommand 0x100 is outside the robot's ID block$"):
        _built(DBC)


@pytest.mark.parametrize("version", ["twmr-2a", "xtwmr-2", "twmr-", ""])
def test_a_dbc_version_that_is_not_twmr_n_is_refused(version: str) -> None:
    text = _replaced('VERSION "twmr-2"', f'VERSION "{version}"')
    with pytest.raises(ProtocolError, match=r"^DBC VERSION .* is not 'twmr-N' \(the protocol version\)$"):
        _built(text)


def test_the_version_is_the_dbc_number() -> None:
    assert _built(_replaced('VERSION "twmr-2"', 'VERSION "twmr-13"')).version == 13


@pytest.mark.parametrize(
    ("encode", "name"),
    [
        (lambda p, v: p.encode_sensors(0, v, 0, 0, 0, 0, 0, 0), "pitch_raw"),
        (lambda p, v: p.encode_sensors(0, 0, v, 0, 0, 0, 0, 0), "pitch_rate_raw"),
        (lambda p, v: p.encode_sensors(0, 0, 0, v, 0, 0, 0, 0), "yaw_rate_raw"),
        (lambda p, v: p.encode_sensors(0, 0, 0, 0, 0, v, 0, 0), "speed_left_raw"),
        (lambda p, v: p.encode_sensors(0, 0, 0, 0, 0, 0, 0, v), "speed_right_raw"),
        (lambda p, v: p.encode_command(0, 0, 0, v), "heading_ref_raw"),
        (lambda p, v: p.encode_torque(0, 0, v, 0, 0), "torque_left_raw"),
        (lambda p, v: p.encode_torque(0, 0, 0, v, 0), "torque_right_raw"),
    ],
)
def test_int16_signals_take_plus_minus_32767_and_refuse_one_more(fresh, encode, name: str) -> None:
    encode(fresh, 0x7FFF)
    encode(fresh, -0x7FFF)
    for bad in (0x8000, -0x8000):
        with pytest.raises(ProtocolError, match=rf"^{name} = {bad} is outside its DBC range -32767\.\.32767$"):
            encode(fresh, bad)


@pytest.mark.parametrize(
    ("encode", "name"),
    [
        (lambda p, v: p.encode_sensors(0, 0, 0, 0, v, 0, 0, 0), "enc_left_raw"),
        (lambda p, v: p.encode_sensors(0, 0, 0, 0, 0, 0, v, 0), "enc_right_raw"),
        (lambda p, v: p.encode_command(0, 0, v, 0), "position_ref_raw"),
    ],
)
def test_int32_signals_take_plus_minus_2_31_minus_1_and_refuse_one_more(fresh, encode, name: str) -> None:
    encode(fresh, 2**31 - 1)
    encode(fresh, -(2**31) + 1)
    for bad in (2**31, -(2**31)):
        with pytest.raises(
            ProtocolError, match=rf"^{name} = {bad} is outside its DBC range -2147483647\.\.2147483647$"
        ):
            encode(fresh, bad)


def test_the_enum_like_fields_take_their_whole_range_and_refuse_the_next(fresh) -> None:
    fresh.encode_command(0, protocol.ModeRequest.IDENTIFY)
    fresh.encode_command(0, 0)
    for bad in (5, -1):
        with pytest.raises(ProtocolError, match=rf"^mode_request = {bad} is outside its DBC range 0\.\.4$"):
            fresh.encode_command(0, bad)
    assert fresh.decode_torque(fresh.encode_torque(0, 15, 0, 0, 0)).sensor_counter == 15
    fresh.encode_torque(0, 0, 0, 0, 0)
    for bad in (16, -1):
        with pytest.raises(ProtocolError, match=rf"^sensor_counter = {bad} is outside its DBC range 0\.\.15$"):
            fresh.encode_torque(0, bad, 0, 0, 0)
    assert fresh.decode_status(fresh.encode_status(0, 2, 0, 0, 0, 0)).mode == 2
    fresh.encode_status(0, 0, 0, 0, 0, 0)
    for bad in (3, -1):
        with pytest.raises(ProtocolError, match=rf"^mode = {bad} is outside its DBC range 0\.\.2$"):
            fresh.encode_status(0, bad, 0, 0, 0, 0)


@pytest.mark.parametrize("counter", [15, -1])
def test_every_encoder_refuses_a_counter_outside_0_to_14(fresh, counter: int) -> None:
    calls = [
        lambda: fresh.encode_sensors(counter, 0, 0, 0, 0, 0, 0, 0),
        lambda: fresh.encode_clock(counter, 0),
        lambda: fresh.encode_command(counter),
        lambda: fresh.encode_torque(counter, 0, 0, 0, 0),
        lambda: fresh.encode_status(counter, 0, 0, 0, 0, 0),
        lambda: fresh.encode_telemetry(counter, 0, 0, 0),
        lambda: fresh.encode_rejects(counter, (0,) * 6),
        lambda: fresh.encode_identity(counter, 0, 0),
    ]
    for call in calls:
        with pytest.raises(ProtocolError, match=rf"^alive counter must be 0\.\.14, got {counter}$"):
            call()
    assert fresh.decode_clock(fresh.encode_clock(14, 0)).counter == 14


def test_counts_wrap_to_their_field_width_like_the_firmware(fresh) -> None:
    st = fresh.decode_status(fresh.encode_status(1, 1, 0x1FF, 0x1FFFF, 0x10002, 0x103))
    assert st == protocol.StatusFrame(1, 1, 0xFF, 0xFFFF, 2, 3)
    assert fresh.decode_torque(fresh.encode_torque(1, 0, 0, 0, 0x10005)).step == 5
    assert fresh.decode_clock(fresh.encode_clock(1, 2**32 + 7)).tick == 7
    assert fresh.decode_rejects(fresh.encode_rejects(1, (256, 257, 258, 259, 260, 511))) == protocol.RejectsFrame(
        1, 0, 1, 2, 3, 4, 255
    )
    ident = fresh.decode_identity(fresh.encode_identity(1, 0x102, 0x1_2345_6789))
    assert ident == protocol.IdentityFrame(1, 2, 0x2345_6789)
    tel = fresh.decode_telemetry(fresh.encode_telemetry(1, 0x13, 2**23 - 1, -(2**23) + 1))
    assert tel == protocol.TelemetryFrame(1, 3, 2**23 - 1, -(2**23) + 1)
    tel = fresh.decode_telemetry(fresh.encode_telemetry(1, 0, 2**23, -(2**23)))
    assert tel == protocol.TelemetryFrame(1, 0, 2**23 - 1, -(2**23) + 1)


def test_the_unused_bytes_are_zero(fresh) -> None:
    assert fresh.encode_clock(1, 0xFFFFFFFF)[6:] == b"\0\0"
    assert fresh.encode_identity(1, 0xFF, 0xFFFFFFFF)[7] == 0


def test_rejects_takes_a_rejects_frame_or_six_counts_and_refuses_other_counts(fresh) -> None:
    frame = protocol.RejectsFrame(9, 1, 2, 3, 4, 5, 6)
    assert fresh.encode_rejects(2, frame) == fresh.encode_rejects(2, (1, 2, 3, 4, 5, 6))
    for counts in ((1, 2, 3, 4, 5), (1, 2, 3, 4, 5, 6, 7)):
        with pytest.raises(ProtocolError, match=rf"^FwRejects needs 6 counts, got {len(counts)}$"):
            fresh.encode_rejects(2, counts)


@pytest.mark.parametrize(
    ("arbitration_id", "name"),
    [
        (TORQUE_COMMAND_ID, "TorqueCommand"),
        (FW_STATUS_ID, "FwStatus"),
        (FW_TELEMETRY_ID, "FwTelemetry"),
        (FW_REJECTS_ID, "FwRejects"),
        (HOST_COMMAND_ID, "HostCommand"),
        (IMU_ID, "Imu"),
        (WHEEL_LEFT_ID, "WheelLeft"),
        (SIM_CLOCK_ID, "SimClock"),
        (FW_IDENTITY_ID, "FwIdentity"),
    ],
)
def test_every_decoder_refuses_a_wrong_length_and_counter_15_naming_the_frame(fresh, arbitration_id, name) -> None:
    for length in (7, 9):
        with pytest.raises(ProtocolError, match=rf"^{name} \(0x{arbitration_id:03X}\): DLC {length}, expected 8$"):
            fresh.decode(arbitration_id, bytes(length))
    frame = bytearray(8)
    frame[1] = 0x0F
    frame[0] = e2e.e2e_crc(DATA_IDS[name], frame)  # a valid CRC: the counter alone is what is wrong
    with pytest.raises(ProtocolError, match=rf"^{name} \(0x{arbitration_id:03X}\): alive counter 15 is invalid"):
        fresh.decode(arbitration_id, bytes(frame))


def test_decode_wheel_refuses_a_frame_that_is_not_a_wheel(fresh) -> None:
    with pytest.raises(ProtocolError, match=r"^Imu \(0x102\) is not a wheel frame$"):
        fresh.decode_wheel(IMU_ID, fresh.encode_sensors(0, 0, 0, 0, 0, 0, 0, 0)[0])


def test_unknown_ids_are_named_in_hex(fresh) -> None:
    assert protocol.frame_name(0x1AB) == "0x1AB"
    assert protocol.frame_name(FW_REJECTS_ID) == "FwRejects"
    with pytest.raises(ProtocolError, match=r"^frame ID 0x1AB is not in the DBC \(twmr\.dbc\)$"):
        fresh.decode(0x1AB, bytes(8))
    with pytest.raises(ProtocolError, match=r"^frame ID 0x1AB is not in the DBC$"):
        fresh.decode_raw(0x1AB, bytes(8))


def _crafted(p: protocol.TwmrProtocol, name: str, counter: int = 4, **signals: int) -> bytes:
    """A frame with a valid CRC whose raw signal values the fast encoders refuse (cantools, strict off)."""
    return p.encode_raw(name, signals, counter, strict=False)


def test_a_host_command_outside_the_firmware_ranges_is_refused_naming_the_signal(fresh) -> None:
    assert fresh.decode_command(_crafted(fresh, "HostCommand", ModeRequest=4, PositionRef=-(2**31) + 1)) == (
        protocol.CommandFrame(4, 4, -(2**31) + 1, 0)
    )
    with pytest.raises(ProtocolError, match=r"^HostCommand\.ModeRequest = 5 is outside its DBC range 0\.\.4$"):
        fresh.decode_command(_crafted(fresh, "HostCommand", ModeRequest=5))
    with pytest.raises(
        ProtocolError,
        match=r"^HostCommand\.PositionRef = -2147483648 is outside its DBC range -2147483647\.\.2147483647$",
    ):
        fresh.decode_command(_crafted(fresh, "HostCommand", PositionRef=-(2**31)))
    with pytest.raises(
        ProtocolError, match=r"^HostCommand\.HeadingRef = -32768 is outside its DBC range -32767\.\.32767$"
    ):
        fresh.decode_command(_crafted(fresh, "HostCommand", HeadingRef=-(2**15)))
    assert fresh.decode_command(_crafted(fresh, "HostCommand", HeadingRef=-(2**15) + 1)).heading_ref_raw == -32767


@pytest.mark.parametrize("signal", ["Pitch", "PitchRate", "YawRate"])
def test_an_imu_value_of_minus_32768_is_refused_naming_the_signal(fresh, signal: str) -> None:
    with pytest.raises(ProtocolError, match=rf"^Imu\.{signal} = -32768 is outside its DBC range -32767\.\.32767$"):
        fresh.decode_imu(_crafted(fresh, "Imu", **{signal: -(2**15)}))
    assert fresh.decode_imu(_crafted(fresh, "Imu", **{signal: -(2**15) + 1})) == protocol.ImuFrame(
        4, *(-(2**15) + 1 if s == signal else 0 for s in ("Pitch", "PitchRate", "YawRate"))
    )


@pytest.mark.parametrize(("arbitration_id", "name"), [(WHEEL_LEFT_ID, "WheelLeft"), (WHEEL_RIGHT_ID, "WheelRight")])
def test_a_wheel_value_at_the_type_minimum_is_refused_naming_the_wheel(fresh, arbitration_id: int, name: str) -> None:
    with pytest.raises(
        ProtocolError, match=rf"^{name}\.EncAngle = -2147483648 is outside its DBC range -2147483647\.\.2147483647$"
    ):
        fresh.decode_wheel(arbitration_id, _crafted(fresh, name, EncAngle=-(2**31)))
    with pytest.raises(ProtocolError, match=rf"^{name}\.Speed = -32768 is outside its DBC range -32767\.\.32767$"):
        fresh.decode_wheel(arbitration_id, _crafted(fresh, name, Speed=-(2**15)))
    edge = _crafted(fresh, name, EncAngle=-(2**31) + 1, Speed=-(2**15) + 1)
    assert fresh.decode(arbitration_id, edge) == protocol.WheelFrame(4, -(2**31) + 1, -(2**15) + 1)


def test_the_clock_decodes_its_counter_and_the_full_32_bit_tick(fresh) -> None:
    for counter, tick in ((0, 0), (14, 2**32 - 1), (7, 0x12345678)):
        assert fresh.decode_clock(fresh.encode_clock(counter, tick)) == protocol.ClockFrame(counter, tick)
        assert fresh.decode_raw(SIM_CLOCK_ID, fresh.encode_clock(counter, tick))["Tick"] == tick
    frame = fresh.encode_clock(3, 0x01020304)
    assert frame[1:6] == bytes([3, 4, 3, 2, 1])


def test_decode_raw_gives_ints_and_wraps_a_cantools_error_naming_the_frame(fresh) -> None:
    raw = fresh.decode_raw(FW_TELEMETRY_ID, fresh.encode_telemetry(2, 5, -3, 4))
    assert raw == {"Crc": raw["Crc"], "Counter": 2, "SensorCounter": 5, "S1": -3, "S2": 4}
    assert all(type(v) is int for v in raw.values())
    with pytest.raises(ProtocolError, match=r"^FwTelemetry \(0x106\): "):
        fresh.decode_raw(FW_TELEMETRY_ID, bytes(3))


def test_worst_case_frame_bits_for_every_length_and_both_id_sizes() -> None:
    # Davis et al. (2007) eq. 2: g + 8n + 13 + floor((g + 8n - 1) / 4), g = 34 (11-bit) or 54 (29-bit).
    assert [protocol.worst_case_frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert protocol.worst_case_frame_bits(0, extended=True) == 80
    assert protocol.worst_case_frame_bits(8, extended=True) == 160
    for bad in (-1, 9):
        with pytest.raises(ProtocolError, match=rf"^classic CAN carries 0\.\.8 data bytes, not {bad}$"):
            protocol.worst_case_frame_bits(bad)


def test_generation_fails_loudly_when_cantools_changes_its_banner(monkeypatch: pytest.MonkeyPatch) -> None:
    # The banner line is replaced by a fixed one for byte-identical regeneration; a cantools that stops writing
    # it must stop codegen instead of committing output with a date in it.
    import re

    monkeypatch.setattr(protocol, "_GENERATED_LINE", re.compile(r"no such banner$", re.MULTILINE))
    with pytest.raises(
        ProtocolError, match=r"^cantools output for twmr\.h lacks the expected 'generated by cantools' line$"
    ):
        protocol.generate_c_sources()


def test_a_command_without_setpoints_carries_zeros(fresh) -> None:
    assert fresh.decode_command(fresh.encode_command(6)) == protocol.CommandFrame(6, 0, 0, 0)


def test_decode_raw_gives_choice_signals_as_their_numbers(fresh) -> None:
    raw = fresh.decode_raw(FW_STATUS_ID, fresh.encode_status(1, protocol.Mode.RUN, protocol.Fault.TILT_LIMIT, 3, 4, 5))
    assert (raw["Mode"], raw["FaultCode"], raw["StepCount"]) == (1, 2, 3)
    assert fresh.decode_raw(HOST_COMMAND_ID, fresh.encode_command(0, protocol.ModeRequest.IDENTIFY))["ModeRequest"] == 4


def test_encode_raw_is_strict_by_default_and_fills_missing_signals_with_zero(fresh) -> None:
    assert fresh.encode_raw("SimClock", {}, 2) == fresh.encode_clock(2, 0)
    assert fresh.encode_raw("SimClock", {"Tick": 9}, 2, crc=0x55)[0] == 0x55
    with pytest.raises(ProtocolError, match=r"^HostCommand: "):
        fresh.encode_raw("HostCommand", {"ModeRequest": 5}, 0)
    assert fresh.encode_raw("HostCommand", {"ModeRequest": 5}, 0, strict=False)[1] == 0x50


def test_encode_raw_names_an_unknown_message_or_signal(fresh) -> None:
    known = ", ".join(DATA_IDS)
    with pytest.raises(ProtocolError, match=rf"^no message 'Nope' in the DBC; known: {known}$"):
        fresh.encode_raw("Nope", {}, 0)
    with pytest.raises(ProtocolError, match=r"^SimClock has no signal\(s\) Bar, Foo$"):
        fresh.encode_raw("SimClock", {"Foo": 1, "Bar": 2, "Tick": 1}, 0)
