"""End-to-end protection of CAN frames: CRC-8H2F, the E2E protect/check of our profile, alive counters with a window.

The variant (docs/protocol.md, "E2E protection") is the frame layout of AUTOSAR
E2E profile 11 with ``DataIDMode = BOTH`` on a classic 8-byte CAN frame, with
the CRC polynomial of profile 2 (CRC-8H2F) and a profile-4-style counter window:

* byte 0 is the CRC, the low nibble of byte 1 the alive counter (0..14; 15 is
  invalid and never sent), every other bit is payload;
* ``crc = CRC8H2F(data_id & 0xFF, data_id >> 8, byte 1, ..., byte 7)`` with the
  polynomial 0x2F (x^8+x^5+x^3+x^2+x+1, AUTOSAR's CRC-8H2F), MSB first, the
  register starting at 0x00 and no final XOR. In AUTOSAR terms:
  ``Crc_CalculateCRC8H2F`` chained with start value 0xFF and
  ``IsFirstCall = FALSE`` (which un-XORs the start value to 0x00), the final
  result XORed with 0xFF. The data ID travels in no frame: it only seeds the
  CRC, so a frame sent under the wrong identity fails the check. Over our 72
  CRC-covered bits (data ID + bytes 1..7) plus the 8 CRC bits the code has
  Hamming distance 4: every 1-, 2- and 3-bit error is detected
  (tests/test_crc_exhaustive.py; J1850's 0x1D had distance 3 here);
* the receiver accepts a counter up to ``MAX_DELTA_COUNTER`` ahead of the last
  one (``check_counter``): one lost frame costs no further frame.

Everything here is a pure function on ints and bytes; the stateful parts
(the last counter seen per message) live with the caller.
"""

from __future__ import annotations

import enum

#: The CRC-8H2F generator polynomial x^8 + x^5 + x^3 + x^2 + x + 1 (AUTOSAR E2E profile 2), without x^8.
CRC8H2F_POLY = 0x2F
#: Alive counters run 0, 1, ..., 14, 0, ... (E2E profiles 1 and 11); 15 is not a valid counter.
COUNTER_MODULUS = 15
COUNTER_INVALID = 0xF
FRAME_LEN = 8


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


#: ``CRC8_TABLE[r]`` is the register after shifting the byte ``r`` through the polynomial (MSB first).
CRC8_TABLE = _make_table(CRC8H2F_POLY)


def crc8_update(reg: int, data: bytes | bytearray | memoryview) -> int:
    """Feed ``data`` through the CRC-8H2F register ``reg`` (no init, no final XOR) and return the new register."""
    table = CRC8_TABLE
    for byte in data:
        reg = table[reg ^ byte]
    return reg


def crc8_frame(seed: int, frame: bytes | bytearray) -> int:
    """``crc8_update(seed, frame[1:8])`` unrolled: the CRC of an 8-byte frame's bytes 1..7 (the hot path)."""
    t = CRC8_TABLE
    return t[t[t[t[t[t[t[seed ^ frame[1]] ^ frame[2]] ^ frame[3]] ^ frame[4]] ^ frame[5]] ^ frame[6]] ^ frame[7]]


def crc8h2f(data: bytes | bytearray | memoryview) -> int:
    """The AUTOSAR ``Crc_CalculateCRC8H2F`` (init 0xFF, final XOR 0xFF); ``b"123456789"`` gives 0xDF."""
    return crc8_update(0xFF, data) ^ 0xFF


def data_id_seed(data_id: int) -> int:
    """The CRC register after the data ID's low then high byte, from 0x00: the per-message start of ``e2e_crc``."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID must be 0..0xFFFF, got {data_id!r}")
    return CRC8_TABLE[CRC8_TABLE[data_id & 0xFF] ^ (data_id >> 8)]


def e2e_crc(data_id: int, frame: bytes | bytearray | memoryview) -> int:
    """The profile-11 CRC of an 8-byte ``frame`` (bytes 1..7, byte 0 ignored) under ``data_id``."""
    if len(frame) != FRAME_LEN:
        raise ValueError(f"E2E frames are {FRAME_LEN} bytes, got {len(frame)}")
    return crc8_update(data_id_seed(data_id), memoryview(frame)[1:])


def counter_of(frame: bytes | bytearray | memoryview) -> int:
    """The alive counter: the low nibble of byte 1."""
    return frame[1] & 0x0F


def next_counter(counter: int) -> int:
    """The alive counter that follows ``counter`` (14 wraps to 0)."""
    return (counter + 1) % COUNTER_MODULUS


def protect(data_id: int, frame: bytes | bytearray, counter: int) -> bytes:
    """Return ``frame`` with ``counter`` in the low nibble of byte 1 and the CRC in byte 0.

    The payload bits (the high nibble of byte 1, bytes 2..7) are kept.
    """
    if not 0 <= counter < COUNTER_MODULUS:
        raise ValueError(f"alive counter must be 0..{COUNTER_MODULUS - 1}, got {counter!r}")
    out = bytearray(frame)
    if len(out) != FRAME_LEN:
        raise ValueError(f"E2E frames are {FRAME_LEN} bytes, got {len(out)}")
    out[1] = (out[1] & 0xF0) | counter
    out[0] = e2e_crc(data_id, out)
    return bytes(out)


def check(data_id: int, frame: bytes | bytearray | memoryview) -> bool:
    """True when ``frame`` is 8 bytes, its counter is valid (0..14) and its CRC matches under ``data_id``."""
    if len(frame) != FRAME_LEN:
        return False
    if frame[1] & 0x0F == COUNTER_INVALID:
        return False
    return frame[0] == e2e_crc(data_id, frame)


class CounterStatus(enum.Enum):
    """Outcome of comparing a received alive counter with the last one accepted for the same message.

    The states of AUTOSAR E2E profiles 4-7 (``E2E_P0xCheckStatusType``), plus INITIAL for the first frame.
    """

    OK = "ok"  #: exactly the successor of the last counter
    OKSOMELOST = "oksomelost"  #: 2..MAX_DELTA_COUNTER ahead: accepted, the frames in between were lost
    INITIAL = "initial"  #: no counter was accepted before: any valid counter starts the sequence
    REPEATED = "repeated"  #: same counter as last time (a replayed or duplicated frame): rejected
    WRONGSEQUENCE = "skipped"  #: more than MAX_DELTA_COUNTER ahead (or behind): rejected, the reference moves
    SKIPPED = "skipped"  #: the protocol-1 name of WRONGSEQUENCE (FwRejects.SkippedCounter), an alias

    @property
    def accepted(self) -> bool:
        """Whether the receiver takes the frame (OK, OKSOMELOST, INITIAL)."""
        return self in (CounterStatus.OK, CounterStatus.OKSOMELOST, CounterStatus.INITIAL)


#: The largest counter jump accepted (E2E ``MaxDeltaCounter``): the watchdog's N = ``WATCHDOG_PERIODS`` = 4.
#: The watchdog rides through N - 1 lost sets in a row; the frame after them has delta N and is taken, so
#: the counter never costs a set the watchdog would have tolerated. A wider window gains nothing (N lost
#: sets latch FAULT) and only widens what a stale frame can slip into (docs/faults.md, "The counter
#: window"). Generated into twmr_e2e.h as TWMR_E2E_MAX_DELTA_COUNTER.
MAX_DELTA_COUNTER = 4


def counter_delta(last: int, received: int) -> int:
    """How far ``received`` is ahead of ``last`` modulo 15: 1 for the successor, 0 for a repeat."""
    return (received - last) % COUNTER_MODULUS


def check_counter(last: int | None, received: int, max_delta: int = MAX_DELTA_COUNTER) -> CounterStatus:
    """Classify ``received`` against ``last`` (None before the first accepted frame).

    The one rule of the firmware (proto.c), the model (fwmodel) and the host's
    receivers: delta 1 is OK, 2..``max_delta`` OKSOMELOST (accepted; delta - 1
    frames were lost), 0 REPEATED (rejected, the reference stays), anything
    else WRONGSEQUENCE (rejected, and ``received`` becomes the reference, so
    the sequence resynchronises on the next frame). The caller takes
    ``received`` as the new reference on every status but REPEATED.
    """
    if not 0 <= received < COUNTER_MODULUS:
        raise ValueError(f"alive counter must be 0..{COUNTER_MODULUS - 1}, got {received!r}")
    if last is None:
        return CounterStatus.INITIAL
    delta = counter_delta(last, received)
    if delta == 1:
        return CounterStatus.OK
    if delta == 0:
        return CounterStatus.REPEATED
    if delta <= max_delta:
        return CounterStatus.OKSOMELOST
    return CounterStatus.WRONGSEQUENCE
