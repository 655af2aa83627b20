"""The independent E2E check for tests: autosar-e2e's CRC-8H2F, chained as docs/protocol.md specifies.

autosar-e2e implements profile 11 with the J1850 CRC only; our variant keeps
profile 11's frame layout with profile 2's polynomial, so the oracle is the
library's ``Crc_CalculateCRC8H2F`` over (data ID low, high, bytes 1..7) with
start value 0xFF and ``IsFirstCall = FALSE`` (register from 0x00), XORed with
0xFF, plus profile 11's rule that counter 15 is invalid.
"""

from __future__ import annotations

from e2e.crc import calculate_crc8_h2f


def crc(data_id: int, frame: bytes | bytearray) -> int:
    """The E2E CRC of an 8-byte frame under ``data_id`` (byte 0 ignored), by autosar-e2e."""
    return calculate_crc8_h2f(bytes([data_id & 0xFF, data_id >> 8]) + bytes(frame[1:8]), 0xFF, False) ^ 0xFF


def check(frame: bytes | bytearray, data_id: int) -> bool:
    """True when ``frame`` is 8 bytes, its counter is not 15 and its CRC is right."""
    return len(frame) == 8 and frame[1] & 0xF != 0xF and frame[0] == crc(data_id, frame)
