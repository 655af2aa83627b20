"""The raw-IMU injection frame (firmware/can/imu.dbc): DBC, fast codec, E2E, generated C."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from twmr.errors import ProtocolError
from twmr.fixedpoint import codegen
from twmr.wire import e2e, imuframe
from twmr.wire import protocol as proto_mod

int16 = st.integers(-(2**15), 2**15 - 1)


def test_the_frame_lies_in_the_robots_block_with_a_data_id_of_its_own() -> None:
    twmr = proto_mod.protocol()
    assert imuframe.IMU_SAMPLE_ID & proto_mod.ID_BLOCK_MASK == proto_mod.ID_BLOCK_BASE
    assert imuframe.IMU_SAMPLE_ID not in {m.frame_id for m in twmr.db.messages}
    assert imuframe.data_id() not in twmr.data_ids.values()


@given(c=st.integers(0, 14), gy=int16, gz=int16, ax=int16)
def test_fast_codec_equals_cantools_and_the_e2e_rule(c: int, gy: int, gz: int, ax: int) -> None:
    data = imuframe.encode(c, gy, gz, ax)
    assert e2e.check(imuframe.data_id(), data)
    assert e2e.counter_of(data) == c
    sig = imuframe.database().decode_message(imuframe.IMU_SAMPLE_ID, data, scaling=False)
    assert (sig["Counter"], sig["GyroY"], sig["GyroZ"], sig["AccelX"]) == (c, gy, gz, ax)
    assert imuframe.decode(data) == imuframe.ImuFrame(c, gy, gz, ax)


def test_a_flipped_bit_or_counter_15_is_refused() -> None:
    data = bytearray(imuframe.encode(3, -32768, 32767, 8192))
    data[5] ^= 0x10
    with pytest.raises(ProtocolError):
        imuframe.decode(bytes(data))
    bad = e2e.protect(imuframe.data_id(), imuframe.encode(3, 1, 2, 3), 3)
    forged = bytearray(bad)
    forged[1] |= 0x0F  # counter 15 is not a counter
    with pytest.raises(ProtocolError):
        imuframe.decode(bytes(forged))
    with pytest.raises(ProtocolError):
        imuframe.encode(15, 0, 0, 0)
    with pytest.raises(ProtocolError):
        imuframe.encode(0, 40000, 0, 0)


def test_a_dbc_whose_layout_drifted_is_refused(tmp_path: Path) -> None:
    text = imuframe.DBC_PATH.read_text().replace("GyroZ : 32|16@1-", "GyroZ : 32|16@1+")
    path = tmp_path / "imu.dbc"
    path.write_text(text)
    with pytest.raises(ProtocolError, match="layout"):
        imuframe.database(path)


def test_generated_c_is_committed_and_names_the_data_id() -> None:
    files = imuframe.generate_c_sources()
    assert set(files) == {"imu.h", "imu.c", "imu_e2e.h"}
    assert not codegen.drifted(files, codegen.GENERATED_DIR)
    assert f"#define IMU_SAMPLE_E2E_DATA_ID (0x{imuframe.data_id():04X}u)" in files["imu_e2e.h"].decode()
    assert b"IMU_SAMPLE_FRAME_ID (0x10au)" in files["imu.h"]
