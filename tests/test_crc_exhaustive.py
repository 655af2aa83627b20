"""The E2E CRC's error detection, exhaustively over our exact frame: every 1-, 2- and 3-bit error is seen.

The CRC (CRC-8H2F, polynomial 0x2F, register from 0x00, no final XOR) covers
72 bits: the data ID (16, never sent) and bytes 1..7 (56); with the 8 CRC bits
that is an 80-bit code word, of which the 64 bits of the frame travel. The CRC
is linear (no init, no final XOR), so an error pattern is undetected exactly
when the CRC of the error bits alone equals the error in the CRC byte: the
count below is over every pattern, not a sample. docs/faults.md quotes these
numbers; ``python -m pytest tests/test_crc_exhaustive.py -q -s`` prints them.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from twmr.wire import e2e as e2e
from twmr.wire import protocol as protocol

#: (weight, patterns, undetected) over the 64 transmitted bits and over the 80 bits with the data ID.
TRANSMITTED = {1: (64, 0), 2: (2016, 0), 3: (41664, 0), 4: (635376, 5066)}
WITH_DATA_ID = {1: (80, 0), 2: (3160, 0), 3: (82160, 0), 4: (1581580, 12629)}


def _syndromes(message_bytes: int) -> np.ndarray:
    """The CRC of each single message bit alone, then the 8 CRC bits: an error is unseen iff its XOR is 0."""
    out = []
    for bit in range(8 * message_bytes):
        m = bytearray(message_bytes)
        m[bit // 8] |= 1 << (bit % 8)
        out.append(e2e.crc8_update(0, bytes(m)))
    out += [1 << i for i in range(8)]
    return np.array(out, dtype=np.uint8)


def _undetected(syn: np.ndarray, weight: int) -> tuple[int, int]:
    """(patterns, undetected) of ``weight`` bit errors, every combination."""
    n = len(syn)
    if weight == 1:
        return n, int((syn == 0).sum())
    total = unseen = 0
    if weight == 2:
        for i in range(n):
            r = syn[i + 1 :] ^ syn[i]
            total, unseen = total + len(r), unseen + int((r == 0).sum())
        return total, unseen
    if weight == 3:
        for i, j in itertools.combinations(range(n), 2):
            r = syn[j + 1 :] ^ syn[i] ^ syn[j]
            total, unseen = total + len(r), unseen + int((r == 0).sum())
        return total, unseen
    assert weight == 4
    for i, j in itertools.combinations(range(n), 2):
        rest = syn[j + 1 :]
        x = rest[:, None] ^ rest[None, :] ^ syn[i] ^ syn[j]
        iu = np.triu_indices(len(rest), 1)
        total, unseen = total + len(iu[0]), unseen + int((x[iu] == 0).sum())
    return total, unseen


def test_the_crc_is_linear_on_our_frames():
    """The premise of counting by syndromes: CRC(frame ^ e) = CRC(frame) ^ CRC(e) with the data ID's seed."""
    rng = np.random.default_rng(1)
    seed = e2e.data_id_seed(0x5402)
    for _ in range(200):
        f = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        e = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        fe = bytes(a ^ b for a, b in zip(f, e, strict=True))
        assert e2e.crc8_update(seed, fe[1:]) == e2e.crc8_update(seed, f[1:]) ^ e2e.crc8_update(0, e[1:])


@pytest.mark.parametrize("weight", [1, 2, 3, 4])
def test_every_error_of_up_to_three_transmitted_bits_is_detected(weight: int):
    total, unseen = _undetected(_syndromes(7), weight)
    print(f"\n64 transmitted bits, {weight}-bit errors: {unseen} of {total} undetected ({100 * unseen / total:.2f} %)")
    assert (total, unseen) == TRANSMITTED[weight]


@pytest.mark.parametrize("weight", [1, 2, 3, 4])
def test_every_error_of_up_to_three_bits_is_detected_with_the_data_id(weight: int):
    """Errors in the data ID too (a frame checked under a neighbouring identity): 72 + 8 bits."""
    total, unseen = _undetected(_syndromes(9), weight)
    share = 100 * unseen / total
    print(f"\n80 bits with the data ID, {weight}-bit errors: {unseen} of {total} undetected ({share:.2f} %)")
    assert (total, unseen) == WITH_DATA_ID[weight]


def test_a_real_frame_fails_its_check_for_every_flip_of_up_to_three_bits():
    """The same claim through e2e.check itself, on a protected Imu frame (no linearity assumed)."""
    proto = protocol.protocol()
    frame = proto.encode_sensors(3, 1200, -40, 7, 100, 5, -100, -5)[0]
    did = proto.data_ids["Imu"]
    assert e2e.check(did, frame)
    for w in (1, 2, 3):
        for bits in itertools.combinations(range(64), w):
            f = bytearray(frame)
            for b in bits:
                f[b // 8] ^= 1 << (b % 8)
            assert not e2e.check(did, f), bits


def test_j1850_would_have_missed_three_bit_errors():
    """Why the switch: the old polynomial 0x1D has Hamming distance 3 on this frame (198 of 41 664)."""
    table = e2e._make_table(0x1D)
    syn = []
    for bit in range(56):
        m = bytearray(7)
        m[bit // 8] |= 1 << (bit % 8)
        syn.append(_reg(table, bytes(m)))
    s = np.array(syn + [1 << i for i in range(8)], dtype=np.uint8)
    assert _undetected(s, 3) == (41664, 198)


def _reg(table: tuple[int, ...], data: bytes) -> int:
    reg = 0
    for b in data:
        reg = table[reg ^ b]
    return reg
