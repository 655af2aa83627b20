"""E2E protection (twmr.wire.e2e) against the autosar-e2e oracle (its CRC-8H2F) and the AUTOSAR check values."""

from __future__ import annotations

import pytest
from e2e import p11
from e2e.crc import calculate_crc8_h2f
from hypothesis import given
from hypothesis import strategies as st

from twmr.wire import e2e as e2e

payloads = st.binary(min_size=8, max_size=8)
data_ids = st.integers(0, 0xFFFF)
counters = st.integers(0, 14)


def test_crc8h2f_check_value_is_0xdf():
    # AUTOSAR SWS CRC Library, Crc_CalculateCRC8H2F: check value of "123456789" 0xDF, magic check 0x42.
    assert e2e.crc8h2f(b"123456789") == 0xDF
    assert calculate_crc8_h2f(b"123456789") == 0xDF


def test_crc8h2f_published_vectors():
    # AUTOSAR SWS CRC Library, table of 8-bit 0x2F polynomial CRC results.
    vectors = {
        bytes([0x00, 0x00, 0x00, 0x00]): 0x12,
        bytes([0xF2, 0x01, 0x83]): 0xC2,
        bytes([0x0F, 0xAA, 0x00, 0x55]): 0xC6,
        bytes([0x00, 0xFF, 0x55, 0x11]): 0x77,
        bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]): 0x11,
        bytes([0x92, 0x6B, 0x55]): 0x33,
        bytes([0xFF, 0xFF, 0xFF, 0xFF]): 0x6C,
    }
    for data, crc in vectors.items():
        assert e2e.crc8h2f(data) == crc, data.hex()
        assert calculate_crc8_h2f(data) == crc, data.hex()


def test_e2e_register_has_no_init_and_no_final_xor():
    # The bare register of the E2E CRC (init 0x00, no XOR) on "123456789".
    assert e2e.crc8_update(0x00, b"123456789") == calculate_crc8_h2f(b"123456789", 0xFF, False) ^ 0xFF == 0x3E


@given(st.binary(max_size=64))
def test_crc8h2f_matches_oracle(data: bytes):
    assert e2e.crc8h2f(data) == calculate_crc8_h2f(data)


def _oracle_protect(payload: bytes, data_id: int, counter: int) -> bytes:
    """autosar-e2e's Crc_CalculateCRC8H2F chained as docs/protocol.md says: start 0xFF with IsFirstCall FALSE
    (the register starts at 0x00), data ID low, high, bytes 1..7, the result XORed with 0xFF."""
    out = bytearray(payload)
    out[1] = (out[1] & 0xF0) | counter
    crc = calculate_crc8_h2f(bytes([data_id & 0xFF]), 0xFF, False)
    crc = calculate_crc8_h2f(bytes([data_id >> 8]), crc, False)
    crc = calculate_crc8_h2f(bytes(out[1:]), crc, False)
    out[0] = crc ^ 0xFF
    return bytes(out)


@given(payloads, data_ids, counters)
def test_protect_matches_the_autosar_e2e_crc8h2f(payload: bytes, data_id: int, counter: int):
    ours = e2e.protect(data_id, payload, counter)
    assert ours == _oracle_protect(payload, data_id, counter)
    assert e2e.check(data_id, ours)
    assert e2e.counter_of(ours) == counter
    assert ours[1] >> 4 == payload[1] >> 4 and ours[2:] == payload[2:]  # payload bits kept


@given(payloads, data_ids, counters, st.integers(0, 63))
def test_any_single_bit_flip_is_detected(payload: bytes, data_id: int, counter: int, bit: int):
    frame = bytearray(e2e.protect(data_id, payload, counter))
    frame[bit // 8] ^= 1 << (bit % 8)
    assert not e2e.check(data_id, frame)


@given(payloads, data_ids, st.integers(1, 0xFF), counters)
def test_frame_under_another_data_id_is_detected(payload: bytes, id_a: int, low_bits: int, counter: int):
    # A CRC8 cannot separate every pair of IDs; those that differ in the low byte only it always does
    # (drawn that way, so every example checks it; a random pair differs in the low byte alone 1/256 of the time).
    id_b = id_a ^ low_bits
    frame = e2e.protect(id_a, payload, counter)
    assert not e2e.check(id_b, frame)


def test_counter_15_fails_the_check_even_with_a_matching_crc():
    frame = bytearray(8)
    frame[1] = 0x0F
    frame[0] = e2e.e2e_crc(0x5402, frame)
    assert not e2e.check(0x5402, frame)
    with pytest.raises(ValueError, match=r"0\.\.14"):
        e2e.protect(0x5402, bytes(8), 15)


def test_counter_sequence_wraps_like_the_oracle():
    data = bytearray(8)
    oracle_counters = []
    for _ in range(32):
        p11.e2e_p11_protect(data, 0x5400, length=8)
        oracle_counters.append(data[1] & 0xF)
    ours = [1]
    while len(ours) < 32:
        ours.append(e2e.next_counter(ours[-1]))
    assert ours == oracle_counters
    assert e2e.next_counter(14) == 0


@pytest.mark.parametrize(
    ("last", "received", "status"),
    [
        (None, 7, e2e.CounterStatus.INITIAL),
        (3, 4, e2e.CounterStatus.OK),
        (14, 0, e2e.CounterStatus.OK),
        (4, 4, e2e.CounterStatus.REPEATED),
        (3, 5, e2e.CounterStatus.OKSOMELOST),  # one frame lost
        (3, 7, e2e.CounterStatus.OKSOMELOST),  # three lost: delta 4 = MAX_DELTA_COUNTER
        (3, 8, e2e.CounterStatus.WRONGSEQUENCE),
        (14, 1, e2e.CounterStatus.OKSOMELOST),
        (12, 2, e2e.CounterStatus.WRONGSEQUENCE),
        (0, 14, e2e.CounterStatus.WRONGSEQUENCE),  # one behind is a jump of 14, not a repeat
    ],
)
def test_check_counter_is_the_profile_window(last: int | None, received: int, status: e2e.CounterStatus):
    assert e2e.check_counter(last, received) is status
    assert status.accepted == (
        status in (e2e.CounterStatus.OK, e2e.CounterStatus.OKSOMELOST, e2e.CounterStatus.INITIAL)
    )


@given(counters, counters, st.integers(1, 14))
def test_the_window_accepts_exactly_deltas_1_to_max(last: int, received: int, max_delta: int):
    delta = e2e.counter_delta(last, received)
    assert e2e.check_counter(last, received, max_delta).accepted == (1 <= delta <= max_delta)


def test_the_protocol_1_name_is_an_alias():
    assert e2e.CounterStatus.SKIPPED is e2e.CounterStatus.WRONGSEQUENCE
    assert e2e.CounterStatus.WRONGSEQUENCE.value == "skipped"  # FwRejects.SkippedCounter, the reject class


def test_max_delta_counter_is_one_less_than_the_watchdog_and_generated_for_the_c():
    """Drift test: the one value, in the C header, and the rule that sets it (docs/faults.md)."""
    from twmr.mirror.fwmodel import WATCHDOG_PERIODS
    from twmr.wire import protocol as protocol

    mode_h = (protocol.DBC_PATH.parents[1] / "core" / "mode.h").read_text()
    assert f"#define MODE_WATCHDOG_PERIODS ({WATCHDOG_PERIODS}u)" in mode_h
    assert e2e.MAX_DELTA_COUNTER == WATCHDOG_PERIODS
    header = protocol.generate_c_sources()[protocol.C_E2E_HEADER_NAME].decode()
    assert f"#define TWMR_E2E_MAX_DELTA_COUNTER ({e2e.MAX_DELTA_COUNTER}u)" in header
    committed = (protocol.DBC_PATH.parents[1] / "generated" / protocol.C_E2E_HEADER_NAME).read_text()
    assert committed == header


@given(counters, counters)
def test_counter_delta_is_the_distance_modulo_15(last: int, received: int):
    d = e2e.counter_delta(last, received)
    assert 0 <= d < 15
    c = last
    for _ in range(d):
        c = e2e.next_counter(c)
    assert c == received


def test_wrong_length_fails_the_check():
    assert not e2e.check(0x5400, bytes(7))
    with pytest.raises(ValueError, match="8 bytes"):
        e2e.e2e_crc(0x5400, bytes(9))


@given(st.binary(min_size=8, max_size=8), st.integers(0, 255))
def test_the_unrolled_frame_crc_is_the_register_over_bytes_1_to_7(frame: bytes, seed: int):
    assert e2e.crc8_frame(seed, frame) == e2e.crc8_update(seed, frame[1:])
    assert e2e.crc8_frame(seed, bytearray(frame)) == e2e.crc8_update(seed, frame[1:])
