"""E2E input checks the mutation run found unpinned: the reserved counter 15, the data-ID range, the messages."""

from __future__ import annotations

import pytest

from twmr.wire import e2e


@pytest.mark.parametrize("received", [e2e.COUNTER_INVALID, e2e.COUNTER_MODULUS + 1, -1])
def test_check_counter_refuses_a_counter_outside_0_to_14_and_names_the_range(received: int) -> None:
    with pytest.raises(ValueError, match=rf"alive counter must be 0\.\.14, got {received}$"):
        e2e.check_counter(3, received)


def test_check_counter_takes_the_last_valid_counter_14() -> None:
    assert e2e.check_counter(13, 14) is e2e.CounterStatus.OK


@pytest.mark.parametrize("data_id", [0x10000, -1])
def test_a_data_id_outside_16_bits_is_refused_with_the_range(data_id: int) -> None:
    with pytest.raises(ValueError, match=rf"E2E data ID must be 0\.\.0xFFFF, got {data_id}$"):
        e2e.data_id_seed(data_id)


def test_the_largest_data_id_seeds_the_crc() -> None:
    # 0xFFFF is a valid data ID: its seed is the register after 0xFF, 0xFF.
    assert e2e.data_id_seed(0xFFFF) == e2e.crc8_update(0, b"\xff\xff")


@pytest.mark.parametrize("length", [7, 9])
def test_protect_refuses_a_frame_that_is_not_8_bytes_and_says_so(length: int) -> None:
    with pytest.raises(ValueError, match=rf"E2E frames are 8 bytes, got {length}$"):
        e2e.protect(0x100, bytes(length), 0)
    with pytest.raises(ValueError, match=rf"E2E frames are 8 bytes, got {length}$"):
        e2e.e2e_crc(0x100, bytes(length))


@pytest.mark.parametrize("counter", [15, -1])
def test_protect_refuses_a_counter_outside_0_to_14_and_says_so(counter: int) -> None:
    with pytest.raises(ValueError, match=rf"alive counter must be 0\.\.14, got {counter}$"):
        e2e.protect(0x100, bytes(8), counter)
