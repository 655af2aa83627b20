"""Hypothesis against the Python decoders and the reference receiver: no crash, no accept of an invalid frame.

The properties the C fuzz harness checks, here for twmr.wire.protocol / twmr.wire.e2e /
twmr.mirror.fwmodel: any bytes under any ID either decode or raise ProtocolError;
whatever decodes has a correct E2E CRC and a valid counter; 1- and 2-bit
errors never decode (the exhaustive count of every error weight is
tests/test_crc_exhaustive.py); the reference receiver accepts exactly the
frames the protocol says.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.fwconst import CLOCK_MAX_ADVANCE
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.wire import e2e as e2e
from twmr.wire import protocol as protocol

PROTO = protocol.protocol()
IDS = sorted(PROTO.data_ids[name] - 0x5400 + 0x100 for name in PROTO.data_ids)
ANY_ID = st.sampled_from([*IDS, 0x109, 0x10F, 0x000, 0x7FF])
PAYLOAD = st.binary(min_size=0, max_size=12)
FRAME8 = st.binary(min_size=8, max_size=8)
_FX = None


def _model(clock_can: bool = True) -> FirmwareModel:
    global _FX
    if _FX is None:
        _FX = fixed_point_design(load_design())
    return FirmwareModel(_FX, clock_can=clock_can)


def _data_id(fid: int) -> int:
    return PROTO.data_ids[protocol.frame_name(fid)]


#: The frames the firmware range-checks, and the host's decoders with it ("range-checked like the firmware").
RANGE_CHECKED = {"HostCommand", "Imu", "WheelLeft", "WheelRight"}


def _in_dbc_range(fid: int, data: bytes) -> bool:
    """Every signal of a range-checked frame within its DBC [minimum, maximum] (cantools decodes the raw values)."""
    name = protocol.frame_name(fid)
    if name not in RANGE_CHECKED:
        return True
    raw = PROTO.decode_raw(fid, data)
    for sig in PROTO.messages[name].signals:
        if sig.name not in ("Crc", "Counter"):
            lo, hi = round(sig.minimum / sig.scale), round(sig.maximum / sig.scale)
            if not lo <= raw[sig.name] <= hi:
                return False
    return True


def _seed(fid: int) -> int:
    return e2e.data_id_seed(PROTO.data_ids[protocol.frame_name(fid)])


def _protect(fid: int, data: bytes, counter: int) -> bytes:
    b = bytearray(data)
    b[1] = (b[1] & 0xF0) | counter
    b[0] = e2e.crc8_update(_seed(fid), b[1:])
    return bytes(b)


@settings(max_examples=3000, deadline=None)
@given(ANY_ID, PAYLOAD, FRAME8, st.booleans(), st.integers(0, 14))
def test_any_bytes_decode_or_raise_a_protocol_error(fid: int, data: bytes, frame8: bytes, protect: bool,
                                                    counter: int):  # fmt: skip
    # Half the examples are protected frames of a known ID: random bytes alone decode ~1 time in 5000, which
    # would leave the assertions below to a handful of examples.
    known = protocol.frame_name(fid) in PROTO.data_ids
    if protect and known:
        data = _protect(fid, frame8, counter)
    valid = known and len(data) == 8 and data[1] & 0xF != 0xF and e2e.check(_data_id(fid), data)
    try:
        frame = PROTO.decode(fid, data)
    except protocol.ProtocolError as exc:
        assert not valid or not _in_dbc_range(fid, data), (hex(fid), data.hex(), exc)
        return
    assert valid and _in_dbc_range(fid, data)
    # Whatever decodes is an 8-byte frame with a valid counter and the CRC of its own data ID.
    assert len(data) == 8 and data[1] & 0xF != 0xF
    assert e2e.check(PROTO.data_ids[protocol.frame_name(fid)], data)
    assert frame.counter == data[1] & 0xF


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(IDS), FRAME8, st.integers(0, 14))
def test_a_protected_frame_decodes_and_matches_cantools(fid: int, data: bytes, counter: int):
    frame = _protect(fid, data, counter)
    raw = PROTO.decode_raw(fid, frame)
    try:
        decoded = PROTO.decode(fid, frame)
    except protocol.ProtocolError as exc:
        assert "outside its DBC range" in str(exc)  # only a range check may refuse a protected frame
        return
    assert decoded.counter == raw["Counter"] == counter


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(IDS), FRAME8, st.integers(0, 14), st.integers(0, 63), st.integers(0, 63))
def test_one_or_two_flipped_bits_never_decode(fid: int, data: bytes, counter: int, b1: int, b2: int):
    frame = bytearray(_protect(fid, data, counter))
    frame[b1 // 8] ^= 1 << (b1 % 8)
    if b2 != b1:
        frame[b2 // 8] ^= 1 << (b2 % 8)
    assert not e2e.check(PROTO.data_ids[protocol.frame_name(fid)], bytes(frame))
    with pytest.raises(protocol.ProtocolError):
        PROTO.decode(fid, bytes(frame))


@settings(max_examples=1500, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([*IDS, 0x109]), FRAME8, st.integers(0, 15), st.booleans()), max_size=40))
def test_the_reference_receiver_accepts_exactly_the_valid_successors(frames: list[tuple[int, bytes, int, bool]]):
    """accepted <=> consumed ID, CRC right, counter the successor (or first), values in range."""
    model = _model()
    last: dict[int, int] = {}
    clock_ref: int | None = None  # the tick of the last accepted SimClock
    consumed = {0x100, 0x102, 0x103, 0x104, 0x108}
    for fid, data, counter, protect in frames:
        if fid == 0x108 and clock_ref is not None and data[7] & 1:
            # Half the clock frames advance by the edges of the window (random ticks never land in 1..1000).
            edges = (0, 1, 2, CLOCK_MAX_ADVANCE - 1, CLOCK_MAX_ADVANCE, CLOCK_MAX_ADVANCE + 1, -1, data[5] * 4)
            tick = (clock_ref + edges[data[6] % len(edges)]) & 0xFFFFFFFF
            data = data[:2] + tick.to_bytes(4, "little") + data[6:]
        frame = _protect(fid, data, counter % 15) if protect and fid in consumed else data
        v = model.check(fid, frame)
        verdict = "ok" if not v.rejected else REJECT_CLASSES[v.reject or 0]
        c = frame[1] & 0xF
        if fid not in consumed:
            assert verdict == "wrong_id"
            continue
        if c == 15 or not e2e.check(PROTO.data_ids[protocol.frame_name(fid)], frame):
            assert verdict == "bad_crc"
            continue
        status = e2e.check_counter(last.get(fid), c)
        if status is not e2e.CounterStatus.REPEATED:
            last[fid] = c
        if status in (e2e.CounterStatus.REPEATED, e2e.CounterStatus.SKIPPED):
            assert verdict == f"{status.value}_counter"
            continue
        if fid == 0x108:
            # The clock's range is its advance from the last accepted tick: 1..CLOCK_MAX_ADVANCE (the first sets it).
            tick = int.from_bytes(frame[2:6], "little")
            advance = None if clock_ref is None else (tick - clock_ref) & 0xFFFFFFFF
            ok = advance is None or 1 <= advance <= CLOCK_MAX_ADVANCE
            assert verdict == ("ok" if ok else "out_of_range"), (tick, clock_ref)
            clock_ref = tick if ok else clock_ref
            continue
        try:
            PROTO.decode(fid, frame)  # the host's decoders apply the same DBC ranges
            expected = "ok"
        except protocol.ProtocolError:
            expected = "out_of_range"
        assert verdict == expected, (hex(fid), frame.hex())
