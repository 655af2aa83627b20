"""The fault-injecting bus on python-can's virtual interface: spec parsing, determinism, counts, nothing lost."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from twmr.errors import UsageError
from twmr.mirror.fwmodel import FirmwareModel
from twmr.wire import e2e as e2e
from twmr.wire import protocol as protocol
from twmr.wire.faults import FaultBus, FaultSpec, FaultSpecError, WireFrame

TS = 0.005
_channels = itertools.count()


@pytest.fixture
def channel() -> str:
    return f"faultbus-test-{next(_channels)}"


@pytest.fixture
def codec() -> protocol.TwmrProtocol:
    return protocol.protocol()


class SimClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _drive(fb: FaultBus, clock: SimClock, codec: protocol.TwmrProtocol, steps: int) -> list[WireFrame]:
    """The lockstep host's traffic: per step a SimClock and one sensor set; returns what reached the wire."""
    wire: list[WireFrame] = []
    for k in range(steps):
        clock.t = k * TS
        fb.send(can.Message(arbitration_id=protocol.SIM_CLOCK_ID, data=codec.encode_clock(k % 15, k),
                            is_extended_id=False))  # fmt: skip
        for fid, data in zip(protocol.SENSOR_IDS, codec.encode_sensors(k % 15, 10, -3, 4, k, 5, -k, 5), strict=True):
            fb.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        fb.advance((k + 1) * TS)
        wire += fb.drain_wire()
    return wire


def _bus(channel: str, spec: str, seed: int = 7, **kw: object) -> tuple[FaultBus, SimClock]:
    clock = SimClock()
    return FaultBus(can.Bus(interface="virtual", channel=channel), spec, seed=seed, clock=clock, **kw), clock


@pytest.fixture
def listener(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def _received(bus: can.BusABC) -> list[tuple[int, bytes]]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append((msg.arbitration_id, bytes(msg.data)))
    return out


# ------------------------------------------------------------------------------------ the spec ----
def test_the_documented_example_spec_parses():
    spec = FaultSpec.parse("drop=0.05,burst=10@2.0s,delay=2ms~1ms,dup=0.01,corrupt=0.01:2bits,masq=0.01,"
                           "flood=500/s@3s-4s,restart@5s")  # fmt: skip
    kinds = [i.kind for i in spec.items]
    assert kinds == ["drop", "burst", "delay", "dup", "corrupt", "masq", "flood", "restart"]
    burst, delay, corrupt, flood = spec.items[1], spec.items[2], spec.items[4], spec.items[6]
    assert (burst.count, burst.start_s) == (10, 2.0)
    assert (delay.delay_s, delay.jitter_s) == pytest.approx((0.002, 0.001))
    assert (corrupt.p, corrupt.bits, corrupt.recompute_crc) == (0.01, 2, False)
    assert (flood.rate_hz, flood.start_s, flood.end_s, flood.flood_id) == (500.0, 3.0, 4.0, protocol.HOST_COMMAND_ID)
    assert spec.restarts == [(5.0, 0.0)]
    assert str(spec).startswith("drop=0.05,burst=10@2.0s")


def test_targets_windows_and_options_parse():
    spec = FaultSpec.parse("drop[imu+clock]=0.5@1s-2s,burst[all]=20ms@3s,corrupt=0.1:3bits:crc,masq[torque]=0.2:skip,"
                           "flood=100/s@0s-1s:0x000,restart@2s+50ms,delay=500us")  # fmt: skip
    drop, burst, corrupt, masq, flood, restart, delay = spec.items
    assert drop.targets == (protocol.IMU_ID, protocol.SIM_CLOCK_ID) and (drop.start_s, drop.end_s) == (1.0, 2.0)
    assert protocol.SIM_CLOCK_ID in burst.targets and burst.end_s == pytest.approx(3.02)
    assert (corrupt.bits, corrupt.recompute_crc) == (3, True)
    assert masq.targets == (protocol.TORQUE_COMMAND_ID,) and masq.masq_mode == "skip"
    assert flood.flood_id == 0
    assert (restart.start_s, restart.down_s) == (2.0, 0.05)
    assert delay.delay_s == pytest.approx(5e-4) and math.isinf(delay.end_s)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("", "empty fault spec"),
        ("drop=0.05,,dup=0.1", "empty item"),
        ("dorp=0.05", "unknown fault 'dorp'"),
        ("drop=1.5", "outside [0, 1]"),
        ("drop=lots", "not a probability"),
        ("drop", "drop needs a value"),
        ("delay=2", "not a time with a unit"),
        ("burst=10", "burst needs a start time"),
        ("burst=0@1s", "at least 1 frame"),
        ("flood=500@1s-2s", "frames per second"),
        ("flood=500/s", "needs a window"),
        ("flood=500/s@1s-", "needs an end"),
        ("flood=500/s@2s-1s", "is empty"),
        ("flood=500/s@1s-2s:0x900", "not an 11-bit"),
        ("corrupt=0.1:99bits", "bits to flip must be 1..64"),
        ("corrupt=0.1:57bits:crc", "1..56"),
        ("corrupt=0.1:lots", "corrupt option"),
        ("masq=0.1:sneaky", "masq mode"),
        ("drop[wheels]=0.1", "unknown target 'wheels'"),
        ("flood[torque]=500/s@1s-2s", "target 'torque' (frames the firmware sends) takes drop"),
        ("restart", "restart needs a time"),
        ("restart=1@2s", "restart takes only a time"),
        ("drop=0.1@3s", "window"),
        ("dup=0.1:x", "takes only a probability"),
    ],
)
def test_a_malformed_spec_is_one_clear_line(spec: str, message: str):
    with pytest.raises(FaultSpecError) as info:
        FaultSpec.parse(spec)
    text = str(info.value)
    assert message in text and "\n" not in text
    assert isinstance(info.value, UsageError)  # the CLI turns it into one line and exit code 2


def test_the_cli_rejects_a_bad_spec_in_one_line(capsys: pytest.CaptureFixture[str]):
    from twmr.cli import main

    rc = main(["hil", "case1-rates", "--faults", "drop=2", "--vm", "never"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "outside [0, 1]" in err[0], err


# --------------------------------------------------------------------------------- the bus ----
def test_no_faults_pass_everything_unchanged(channel: str, listener: can.BusABC, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "drop=0")
    wire = _drive(fb, clock, codec, 20)
    got = _received(listener)
    fb.shutdown()
    assert len(got) == 80 and all(w.origin == "own" and w.valid for w in wire)
    assert got[1] == (protocol.IMU_ID, codec.encode_sensors(0, 10, -3, 4, 0, 5, 0, 5)[0])
    assert fb.stats.injected == 0


def test_the_same_seed_injects_the_same_faults(channel: str, codec: protocol.TwmrProtocol):
    spec = "drop=0.1,dup=0.05,corrupt=0.05:2bits,masq=0.05,delay=1ms~1ms,reorder=0.05,flood=800/s@0.05s-0.1s"
    runs = []
    for i, seed in enumerate((11, 11, 12)):
        fb, clock = _bus(f"{channel}-{i}", spec, seed=seed)
        wire = _drive(fb, clock, codec, 60)
        fb.shutdown()
        runs.append([(round(w.t_s, 9), w.msg.arbitration_id, bytes(w.msg.data), w.origin) for w in wire])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_counts_add_up_and_no_frame_is_lost_from_the_logs(channel: str, listener: can.BusABC,
                                                          codec: protocol.TwmrProtocol, tmp_path: Path):  # fmt: skip
    events = tmp_path / "faults.jsonl"
    logged: list[can.Message] = []
    fb, clock = _bus(channel, "drop=0.1,burst=6@0.1s,dup=0.05,corrupt=0.05,masq=0.05,delay=3ms~2ms,reorder=0.05,"
                     "flood=1000/s@0.2s-0.25s", log=logged.append, events_path=events)  # fmt: skip
    wire = _drive(fb, clock, codec, 80)
    clock.t = 0.4
    fb.send(can.Message(arbitration_id=protocol.IMU_ID, data=bytes(8), is_extended_id=False))  # still delayed
    fb.shutdown()
    s = fb.stats
    # Every submitted frame reached the wire, was dropped, or is logged as unreleased.
    assert s.submitted == 321 and s.submitted == s.released_own + s.dropped + s.unreleased
    assert s.unreleased >= 1
    assert s.burst_dropped == 6 and s.dropped > s.burst_dropped
    assert s.flooded == 50
    assert s.released == len(wire) + 0 == len(logged) == len(_received(listener))
    lines = [json.loads(ln) for ln in events.read_text().splitlines()]
    kinds = {k: sum(1 for ln in lines if ln["kind"] == k) for k in {ln["kind"] for ln in lines}}
    assert kinds["drop"] + kinds["burst"] == s.dropped
    assert kinds["dup"] == s.duplicated and kinds["corrupt"] == s.corrupted and kinds["flood"] == s.flooded
    assert kinds["masq"] == s.masqueraded and kinds["unreleased"] >= s.unreleased
    assert all(ln["in"] for ln in lines if ln["kind"] in ("drop", "burst"))  # a dropped frame keeps its bytes


def test_a_count_burst_drops_exactly_the_next_n_targeted_frames(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "burst[imu]=4@0.02s")
    wire = _drive(fb, clock, codec, 20)
    fb.shutdown()
    imu_counters = [w.msg.data[1] & 0xF for w in wire if w.msg.arbitration_id == protocol.IMU_ID]
    assert imu_counters == [0, 1, 2, 3, *range(8, 15), 0, 1, 2, 3, 4]
    assert sum(1 for w in wire if w.msg.arbitration_id == protocol.SIM_CLOCK_ID) == 20  # the clock keeps ticking


def test_a_burst_on_all_frames_stops_the_clock_too(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "burst[all]=20ms@0.05s")
    wire = _drive(fb, clock, codec, 20)
    fb.shutdown()
    ticks = [int.from_bytes(w.msg.data[2:6], "little") for w in wire if w.msg.arbitration_id == protocol.SIM_CLOCK_ID]
    assert ticks == [*range(10), *range(14, 20)]


def test_delays_release_in_simulated_time_order(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "delay[imu]=7ms")
    wire = _drive(fb, clock, codec, 10)
    fb.shutdown()
    times = [w.t_s for w in wire]
    assert times == sorted(times)
    imu = [(w.t_s, w.msg.data[1] & 0xF) for w in wire if w.msg.arbitration_id == protocol.IMU_ID]
    assert imu[0] == (pytest.approx(0.007), 0) and len(imu) == 9  # the last one is still due after the run
    assert fb.stats.unreleased == 1


def test_corruption_flips_the_asked_bits_and_is_invalid_unless_the_crc_is_recomputed(
    channel: str, codec: protocol.TwmrProtocol
):
    fb, clock = _bus(channel, "corrupt=1:2bits")
    wire = _drive(fb, clock, codec, 30)
    fb.shutdown()
    sensors = [w for w in wire if w.msg.arbitration_id in protocol.SENSOR_IDS]
    assert sensors and all(w.corrupted and not w.valid for w in sensors)  # <= 2 flipped bits: CRC8 always sees it
    for ev in (e for e in fb.events if e.kind == "corrupt"):
        before, after = bytes.fromhex(ev.data_in), bytes.fromhex(ev.data_out)
        assert sum((a ^ b).bit_count() for a, b in zip(before, after, strict=True)) == 2
    fb2, clock2 = _bus(f"{channel}-crc", "corrupt=1:1bits:crc")
    wire2 = _drive(fb2, clock2, codec, 30)
    fb2.shutdown()
    for w in (w for w in wire2 if w.msg.arbitration_id in protocol.SENSOR_IDS):
        data = bytes(w.msg.data)
        seed = e2e.data_id_seed(codec.data_ids[protocol.frame_name(w.msg.arbitration_id)])
        assert data[0] == e2e.crc8_update(seed, data[1:])  # the CRC fits: only the counter or a range can tell


def test_masquerading_frames_are_invalid_by_construction(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "masq=0.5")
    wire = _drive(fb, clock, codec, 60)
    fb.shutdown()
    forged = [w for w in wire if w.origin.startswith("masq")]
    assert len(forged) == fb.stats.masqueraded > 20
    assert {w.origin for w in forged} == {"masq:repeat", "masq:skip", "masq:dataid"}
    assert not any(w.valid for w in forged)
    # The reference receiver (the firmware model) rejects every one of them, and accepts every own frame
    # that follows the protocol.
    model = FirmwareModel.__new__(FirmwareModel)  # only the receive checks: no controller needed
    FirmwareModel.__init__(model, _fx(), clock_can=True)
    for w in wire:
        v = model.check(w.msg.arbitration_id, bytes(w.msg.data))
        assert v.rejected == (not w.valid), (w.origin, v)


def test_a_flood_sends_junk_at_its_rate_that_no_receiver_accepts(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "flood=2000/s@0.01s-0.03s")
    wire = _drive(fb, clock, codec, 10)
    fb.shutdown()
    junk = [w for w in wire if w.origin == "flood"]
    assert len(junk) == 40 and all(w.msg.arbitration_id == protocol.HOST_COMMAND_ID and not w.valid for w in junk)
    assert [round(w.t_s, 6) for w in junk[:3]] == [0.01, 0.0105, 0.011]


def test_a_saturating_flood_starves_lower_priority_frames(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "flood=8000/s@0.02s-0.03s:0x000")
    wire = _drive(fb, clock, codec, 10)
    fb.shutdown()
    own = [w for w in wire if w.origin == "own"]
    in_window = [w for w in own if 0.02 <= w.seq // 4 * TS < 0.03]  # type: ignore[operator]
    starved = [w for w in in_window if w.msg.arbitration_id in protocol.SENSOR_IDS]
    clock = [w for w in in_window if w.msg.arbitration_id == protocol.SIM_CLOCK_ID]
    assert len(starved) == 6 and all(w.t_s == pytest.approx(0.03) for w in starved)
    assert [round(w.t_s, 6) for w in clock] == [0.02, 0.025]  # the firmware's timer is not on the bus
    assert fb.stats.starved == len(starved)


def test_duplicates_and_reordering(channel: str, codec: protocol.TwmrProtocol):
    fb, clock = _bus(channel, "dup[imu]=1")
    wire = _drive(fb, clock, codec, 5)
    fb.shutdown()
    imu = [bytes(w.msg.data) for w in wire if w.msg.arbitration_id == protocol.IMU_ID]
    assert imu[0::2] == imu[1::2] and len(imu) == 10
    fb2, clock2 = _bus(f"{channel}-r", "reorder[wheel_right]=1")
    wire2 = _drive(fb2, clock2, codec, 3)
    fb2.shutdown()
    ids = [w.msg.arbitration_id for w in wire2]
    assert ids[:5] == [protocol.SIM_CLOCK_ID, protocol.IMU_ID, protocol.WHEEL_LEFT_ID, protocol.SIM_CLOCK_ID,
                       protocol.WHEEL_RIGHT_ID]  # fmt: skip


def test_it_is_a_python_can_bus(channel: str, listener: can.BusABC):
    fb, _ = _bus(channel, "drop=0")
    assert isinstance(fb, can.BusABC)
    fb.set_filters([{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}])
    listener.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
    listener.send(can.Message(arbitration_id=0x101, data=b"y", is_extended_id=False))
    msg = fb.recv(timeout=0.5)
    assert msg is not None and msg.arbitration_id == 0x101  # the wrapped bus's filters
    assert "faults(drop=0)" in fb.channel_info
    fb.shutdown()


def _fx():  # type: ignore[no-untyped-def]
    from twmr.control.designfile import load_design
    from twmr.fixedpoint.formats import fixed_point_design

    return fixed_point_design(load_design())
