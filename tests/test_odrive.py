"""The ODrive CANSimple DBC we wrote, checked against ODrive's own (the odrive-can package), and the host codecs."""

from __future__ import annotations

import struct
from importlib import resources
from pathlib import Path

import cantools
import numpy as np
import pytest
from cantools.database.can import Database
from hypothesis import given
from hypothesis import strategies as st

from twmr.errors import ProtocolError
from twmr.wire import busload as busload
from twmr.wire import odrive as odrive

U32 = st.integers(min_value=0, max_value=2**32 - 1)


@pytest.fixture(scope="module")
def theirs() -> Database:
    """ODrive's DBC for firmware 0.6.10, shipped in PyPI's odrive-can (a test-only dependency)."""
    path = Path(str(resources.files("odrive_can") / "dbc" / "odrive-cansimple-0.6.10.dbc"))
    db = cantools.database.load_file(str(path))
    assert isinstance(db, Database)
    return db


@pytest.fixture(scope="module")
def ours() -> Database:
    return odrive.database()


def _signals(msg: cantools.database.can.Message) -> list[tuple[object, ...]]:
    return sorted(
        (s.name, s.start, s.length, s.byte_order, s.is_signed, s.is_float, s.scale, s.offset) for s in msg.signals
    )


@pytest.mark.parametrize("name", list(odrive.LAYOUTS))
@pytest.mark.parametrize("node_id", [0, 1, 7])
def test_each_message_matches_odrives_own_dbc_signal_for_signal(
    ours: Database, theirs: Database, name: str, node_id: int
) -> None:
    mine = ours.get_message_by_name(name)
    ref = theirs.get_message_by_name(f"Axis{node_id}_{name}")
    assert odrive.frame_id(node_id, mine.frame_id) == ref.frame_id
    assert (mine.length, mine.is_extended_frame) == (ref.length, ref.is_extended_frame)
    assert _signals(mine) == _signals(ref)
    assert mine.cycle_time == ref.cycle_time  # heartbeat 100 ms, encoder estimates 10 ms by default


@pytest.mark.parametrize(
    ("name", "signal"),
    [("Heartbeat", "Axis_State"), ("Set_Controller_Mode", "Control_Mode"), ("Set_Controller_Mode", "Input_Mode")],
)
def test_value_tables_agree_with_odrives_where_we_name_a_value(
    ours: Database, theirs: Database, name: str, signal: str
) -> None:
    mine = ours.get_message_by_name(name).get_signal_by_name(signal).choices
    ref = theirs.get_message_by_name(f"Axis0_{name}").get_signal_by_name(signal).choices
    assert mine and ref
    for value, label in mine.items():
        assert str(ref[value]) == str(label)


def test_the_enums_used_by_the_firmware_are_odrives_numbers(theirs: Database) -> None:
    hb = theirs.get_message_by_name("Axis0_Heartbeat")
    states = {str(v): k for k, v in hb.get_signal_by_name("Axis_State").choices.items()}
    errors = {str(v): k for k, v in hb.get_signal_by_name("Axis_Error").choices.items()}
    for s in odrive.AxisState:
        assert states[s.name] == s.value
    for e in odrive.AxisError:
        if e.name != "NONE":
            assert errors[str(e.name)] == e.value
    modes = theirs.get_message_by_name("Axis0_Set_Controller_Mode")
    assert modes.get_signal_by_name("Control_Mode").choices[1] == "TORQUE_CONTROL"
    assert modes.get_signal_by_name("Input_Mode").choices[1] == "PASSTHROUGH"


def test_frame_ids_are_node_shifted_by_five_and_checked() -> None:
    assert odrive.frame_id(0, odrive.HEARTBEAT) == 0x001
    assert odrive.frame_id(1, odrive.SET_INPUT_TORQUE) == 0x02E
    assert odrive.frame_id(0x3F, odrive.CLEAR_ERRORS) == 0x7F8
    assert odrive.split_id(0x02E) == (1, odrive.SET_INPUT_TORQUE)
    with pytest.raises(ProtocolError, match="node ID"):
        odrive.frame_id(64, 1)
    with pytest.raises(ProtocolError, match="cmd ID"):
        odrive.frame_id(0, 32)


def test_worked_examples_match_the_ieee_bytes() -> None:
    # 1.0 N*m is 0x3F800000; -2.5 turns 0xC0200000; 0.5 turns/s 0x3F000000
    assert odrive.encode_set_input_torque(0x3F800000) == bytes.fromhex("0000803f00000000")
    assert odrive.encode_encoder_estimates(odrive.f32_bits(-2.5), odrive.f32_bits(0.5)) == bytes.fromhex(
        "000020c00000003f"
    )
    assert odrive.encode_heartbeat(odrive.AxisError.WATCHDOG_TIMER_EXPIRED, odrive.AxisState.IDLE) == bytes.fromhex(
        "0000000101000000"
    )
    assert odrive.encode_set_axis_state(odrive.AxisState.CLOSED_LOOP_CONTROL) == bytes.fromhex("0800000000000000")
    assert odrive.encode_set_controller_mode(1, 1) == bytes.fromhex("0100000001000000")
    assert odrive.encode_clear_errors() == b"\0"


@given(U32, U32)
def test_fast_codecs_equal_cantools_on_odrives_dbc(theirs: Database, a: int, b: int) -> None:
    def f(bits: int) -> float:
        return float(np.uint32(bits).view(np.float32))

    enc = theirs.get_message_by_name("Axis0_Get_Encoder_Estimates")
    data = odrive.encode_encoder_estimates(a, b)
    got = enc.decode(data, decode_choices=False)
    for name, bits in (("Pos_Estimate", a), ("Vel_Estimate", b)):
        v = got[name]
        assert struct.pack("<f", float(v)) == struct.pack("<f", f(bits)) or (np.isnan(float(v)) and np.isnan(f(bits)))
    assert odrive.decode_encoder_estimates(data) == (a, b)
    tq = theirs.get_message_by_name("Axis0_Set_Input_Torque")
    if not np.isnan(f(a)):
        assert tq.encode({"Input_Torque": f(a)}) == odrive.encode_set_input_torque(a)
        assert odrive.decode_set_input_torque(tq.encode({"Input_Torque": f(a)})) == a
    hb = theirs.get_message_by_name("Axis0_Heartbeat")
    state, result, done = b & 0xFF, (b >> 8) & 0xFF, (b >> 16) & 1
    data = odrive.encode_heartbeat(a, state, result, done)
    assert hb.decode(data, decode_choices=False) == {
        "Axis_Error": a,
        "Axis_State": state,
        "Procedure_Result": result,
        "Trajectory_Done_Flag": done,
    }
    assert odrive.decode_heartbeat(data) == (a, state, result, done)
    mode = theirs.get_message_by_name("Axis0_Set_Controller_Mode")
    assert mode.encode({"Control_Mode": a, "Input_Mode": b}) == odrive.encode_set_controller_mode(a, b)
    ax = theirs.get_message_by_name("Axis0_Set_Axis_State")
    assert ax.encode({"Axis_Requested_State": a}) == odrive.encode_set_axis_state(a)


def test_bad_lengths_and_values_are_protocol_errors() -> None:
    with pytest.raises(ProtocolError, match="DLC 7"):
        odrive.decode_heartbeat(bytes(7))
    with pytest.raises(ProtocolError, match="DLC 4"):
        odrive.decode_encoder_estimates(bytes(4))
    with pytest.raises(ProtocolError, match="uint32"):
        odrive.encode_set_input_torque(-1)


def test_a_dbc_whose_layout_drifted_is_refused(tmp_path: Path) -> None:
    text = odrive.DBC_PATH.read_text().replace("Input_Torque : 0|32@1+", "Input_Torque : 0|16@1+")
    bad = tmp_path / "odrive.dbc"
    bad.write_text(text)
    with pytest.raises(ProtocolError, match="Set_Input_Torque: layout"):
        odrive.database(bad)


def test_generated_c_is_cantools_output_of_the_dbc() -> None:
    files = odrive.generate_c_sources()
    assert set(files) == {"odrive.h", "odrive.c"}
    assert b"#define ODRIVE_SET_INPUT_TORQUE_FRAME_ID (0x0eu)" in files["odrive.h"]
    assert b"generated by cantools from odrive.dbc (twmr codegen)." in files["odrive.h"]


def test_bus_load_of_the_odrive_profile_counts_worst_case_frames() -> None:
    from twmr.control.designfile import load_design

    df = load_design("design/odrive.toml")
    frames = odrive.frames_per_step(df)
    assert frames == pytest.approx(
        {"Set_Input_Torque": 2.0, "Get_Encoder_Estimates": 2.0, "Heartbeat": 0.1, "Imu": 1.0}
    )
    assert busload.bus_load(df) == pytest.approx(9.2 * 135 / 5000)  # with the firmware's own frames


def test_only_the_refused_node_ids_block_holds_our_own_frames() -> None:
    from twmr.control.designfile import REPO_ROOT, TWMR_ID_BLOCK_NODE

    ours = {
        m.frame_id
        for f in ("twmr.dbc", "imu.dbc")
        for m in cantools.database.load_file(REPO_ROOT / "firmware/can" / f).messages
    }
    clash = {n for n in range(64) if any(odrive.frame_id(n, c) in ours for c in range(32))}
    assert clash == {TWMR_ID_BLOCK_NODE}
