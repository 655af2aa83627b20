"""The lockstep exchange and ENABLE, frame by frame, without CAN.

How the loop waits for and compares the firmware's frames (the answer that comes late but in time, the
deadline, a firmware that dies while the loop waits, frames that are not the firmware's: forgeries, frames
of other nodes, the transport's marker for extended/remote/error frames, an empty frame, a stale copy the
host takes), and how it enables the firmware: strictly (the oracle predicts the answer to ENABLE and a
missing or differing answer is a one-line HilError) and loosely (a board the loop did not boot: its status
frames are watched for RUN, within a bounded wait, and its alive counter is adopted).

Most tests drive a ``HilLoop`` on ``EchoBus``, a bus whose far end is the firmware model itself, answering
each frame as it is sent (no thread, no CAN); the loose ENABLE runs on a simulated wall clock; one faulted
run uses python-can's virtual bus with the model firmware of tests/fakefw.py.
"""

from __future__ import annotations

import itertools
import math
import time
import types
from collections.abc import Callable, Iterable

import pytest

import twmr.hil.loop as loop_mod
from fakefw import ModelFirmware, ScriptedFirmware
from twmr.control.designfile import load_design, scenario_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.host import FaultReport
from twmr.hil.loop import HilLoop, Mismatch, Policy, run_hil
from twmr.mirror.fwmodel import FirmwareModel
from twmr.sim.plant import plant
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto
from twmr.wire.transport import Frame, FrameLog, Transport

SCEN = "case1-tilt-position"
TS = 0.005
CODEC = proto.protocol()
FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
TQ, ST = proto.TORQUE_COMMAND_ID, proto.FW_STATUS_ID
RUN, IDLE = proto.Mode.RUN, proto.Mode.IDLE
_channels = itertools.count()

Answer = Callable[[int, bytes, list[Frame]], list[Frame]]


class EchoBus(Transport):
    """A bus whose far end is the firmware model: every frame sent is answered at once, into the receive queue.

    ``answer(fid, data, frames)`` may change the firmware's answer to a frame; ``mangle(fid, data)`` what goes
    on the wire (both the firmware and the oracle see it); ``silent_polls`` receives return nothing (each waits
    its timeout) before the queue is served; ``during_recv`` runs at each receive (another node at work).
    """

    def __init__(self) -> None:
        super().__init__(FrameLog("echo"))
        self.firmware = FirmwareModel(FX, clock_can=True)
        self.queue: list[Frame] = []
        self.ids: frozenset[int] | None = None
        self.timeouts: list[float] = []
        self.t = 0.0  # simulated time of what is sent now
        self.answer: Answer | None = None
        self.mangle: Callable[[int, bytes], bytes] | None = None
        self.silent_polls = 0
        self.during_recv: Callable[[EchoBus], None] | None = None

    def send(self, arbitration_id: int, data: bytes) -> None:
        if self.mangle is not None:
            data = self.mangle(arbitration_id, data)
        self.wire.append(Frame(arbitration_id, data, self.t))
        self.node_frame(arbitration_id, data)

    def node_frame(self, fid: int, data: bytes) -> None:
        """A frame on the bus the firmware receives; its answer is queued for the host (filtered)."""
        outs = [Frame(f, d, self.t) for f, d in self.firmware.on_frame(fid, data)]
        if self.answer is not None:
            outs = self.answer(fid, data, outs)
        self.queue += [f for f in outs if self.ids is None or f.arbitration_id in self.ids]

    def recv(self, timeout_s: float) -> Frame | None:
        assert timeout_s is not None and timeout_s >= 0, "python-can's buses refuse a receive without a timeout"
        self.timeouts.append(timeout_s)
        if self.during_recv is not None:
            self.during_recv(self)
        if self.queue and self.silent_polls <= 0:
            return self.queue.pop(0)
        self.silent_polls -= 1
        time.sleep(timeout_s)
        return None

    def receive_only(self, ids: Iterable[int]) -> None:
        self.ids = frozenset(ids)

    def close(self) -> None:
        pass


class Endpoint(ScriptedFirmware):
    """A firmware endpoint that is alive until the test (or ``dies_at``, a wall-clock instant) says otherwise."""

    name = "echo firmware"

    def __init__(self, dies_at: float | None = None, max_alive_calls: int = 10_000) -> None:
        super().__init__(exit_text="firmware exited with status 3: (echo)")
        self.dies_at = dies_at
        self.calls = 0
        self.max_alive_calls = max_alive_calls

    def alive(self) -> bool:
        self.calls += 1
        assert self.calls <= self.max_alive_calls, "the loop spins on a firmware that will not change"
        if self.dies_at is not None and time.monotonic() >= self.dies_at:
            self.up = False
        return self.up


def _loop(bus: Transport, fw: object | None, *, record: bool = False, report: bool = True,
          timeout_s: float = 0.3) -> HilLoop:  # fmt: skip
    return HilLoop(bus=bus, firmware=fw, fx=FX, pl=plant("table-5.1"), scen=scenario(SCEN),  # type: ignore[arg-type]
                   duration_s=0.2, timeout_s=timeout_s, policy=Policy(record_errors=record),
                   report=FaultReport("spec", 0) if report else None)  # fmt: skip


def _enabled(*, record: bool = False, report: bool = True, timeout_s: float = 0.3,
             fw: Endpoint | None = None) -> tuple[HilLoop, EchoBus]:  # fmt: skip
    bus = EchoBus()
    hl = _loop(bus, fw or Endpoint(), record=record, report=report, timeout_s=timeout_s)
    hl.enable()
    assert hl.model.mode == RUN and not bus.queue
    return hl, bus


def _send_set(hl: HilLoop, bus: EchoBus, k: int) -> list[Frame]:
    """SimClock k and sensor set k, as ``run()`` sends them; returns the firmware's answers (queued)."""
    t = k * TS
    hl.t_now = bus.t = t
    raw = hl.loop.sample()
    n = len(bus.queue)
    hl.clock(k)
    for fid, data in hl._sensor_frames(k, t, raw):
        hl.send(fid, data)
    return bus.queue[n:]


def _with_counter(data: bytes, counter: int) -> bytes:
    tq = CODEC.decode_torque(data)
    return CODEC.encode_torque(counter % 15, tq.sensor_counter, tq.torque_left_raw, tq.torque_right_raw, tq.step)


# ------------------------------------------------------------------- waiting for the answer --


def test_an_answer_that_comes_after_silent_polls_but_within_the_timeout_is_taken() -> None:
    hl, bus = _enabled(timeout_s=1.0)
    answers = _send_set(hl, bus, 0)
    bus.silent_polls = 3  # about 0.15 s of silence, well inside the 1 s timeout
    hl.exchange(0)
    assert hl.n_mismatch == 0 and not bus.queue and [f.arbitration_id for f in answers] == [TQ, ST]
    assert len(hl.actuator.changes) == 1  # the torque reached the actuator


def test_no_receive_waits_longer_than_50_ms_so_a_firmware_dying_meanwhile_is_seen_within_a_poll() -> None:
    fw = Endpoint()
    hl, bus = _enabled(record=True, timeout_s=5.0, fw=fw)
    bus.answer = lambda fid, data, outs: []  # the firmware goes quiet, then dies 0.1 s into the wait
    _send_set(hl, bus, 7)
    t0 = time.monotonic()
    fw.dies_at = t0 + 0.1
    hl.exchange(7)
    took = time.monotonic() - t0
    assert max(bus.timeouts) <= 0.05
    assert took < 2.5, f"a death 0.1 s into a 5 s wait was seen after {took:.2f} s"
    assert hl.mismatches[0].received == "firmware exited with status 3: (echo) at step 7" and hl.fw_down


def test_a_recorded_missing_answer_names_the_step_and_the_bytes_the_oracle_expected() -> None:
    hl, bus = _enabled(record=True, timeout_s=0.1)
    answers = _send_set(hl, bus, 4)
    bus.queue.clear()  # the answers to set 4 are lost
    hl.exchange(4)
    why = "no TorqueCommand for step 4 (t = 0.020 s) within 0.1 s"
    assert hl.mismatches[0] == Mismatch(4, answers[0].data.hex(), why)


def test_with_no_time_left_the_loop_reads_nothing_more_and_reports_the_answer_missing_at_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A stopped clock and a zero timeout: the deadline is reached exactly when the wait begins. The answers are
    # queued already, but a deadline reached is a deadline passed: no receive, the first answer is missing.
    fw = Endpoint()
    hl, bus = _enabled(fw=fw, report=False)
    hl.timeout_s = 0.0
    _send_set(hl, bus, 2)
    bus.timeouts.clear()
    fw.calls, fw.max_alive_calls = 0, 50
    monkeypatch.setattr(loop_mod, "time", types.SimpleNamespace(perf_counter=lambda: 100.0, monotonic=time.monotonic))
    with pytest.raises(HilError, match=r"^timeout: no TorqueCommand for step 2 \(t = 0\.010 s\) within 0 s$"):
        hl.exchange(2)
    assert bus.timeouts == [] and len(bus.queue) == 1  # the answer queued, not read


def test_the_oracles_time_is_summed_over_the_steps() -> None:
    hl, bus = _enabled()
    hl.timing[1] = 1.0  # the oracle's share of the steps before
    _send_set(hl, bus, 0)
    hl.exchange(0)
    assert hl.timing[1] > 1.0


# ------------------------------------------------------------- frames that are not the answer --


def test_forged_frames_are_excused_once_each_and_reach_the_host_as_forgeries() -> None:
    # A rogue node's frames with the firmware's ID, heard by the host too: two identical junk frames and a copy
    # of the firmware's own answer, received before it. Each forgery excuses one received frame with its bytes,
    # no more: the firmware's own answer is still compared (and matched); every forgery reaches the host as one,
    # the copy of a valid frame as a false accept at the step's time.
    hl, bus = _enabled()
    answers = _send_set(hl, bus, 3)
    torque = answers[0]
    junk = Frame(TQ, bytes([0x5A, torque.data[1]]) + bytes(6), bus.t, "masq:repeat")
    copy = Frame(TQ, torque.data, bus.t, "masq:skip")
    bus.wire += [junk, junk, copy]
    bus.queue[:0] = [junk, junk, copy]
    hl.exchange(3)
    assert hl.n_mismatch == 0 and not bus.queue and hl.received == 1 + 5
    rep = hl.report
    assert rep is not None and rep.must_reject == 3 and rep.false_accepts == 1 and rep.detected == 2
    assert rep.examples == [{"t": 3 * TS, "false_accept": torque.data.hex(), "id": TQ, "origin": "masq"}]
    assert hl.host.rejects["bad_crc"] == 2 and hl.host.rejects["repeated_counter"] == 1  # then the firmware's own
    assert hl.forged[(TQ, junk.data)] == 0 and hl.forged[(TQ, torque.data)] == 0


def test_frames_another_node_puts_on_the_wire_while_the_loop_waits_are_predicted_at_once() -> None:
    # While the loop waits for set 5's answers, another node sends a valid DISABLE: the firmware answers it too
    # (a zero torque and its status), and the oracle, fed the wire at once, waits for those answers as well.
    hl, bus = _enabled(timeout_s=0.5)
    _send_set(hl, bus, 5)

    def other_host(b: EchoBus) -> None:
        b.during_recv = None
        c = hl.counters[proto.HOST_COMMAND_ID]
        data = CODEC.encode_command(c, proto.ModeRequest.DISABLE, hl.pos_raw, hl.head_raw)
        b.wire.append(Frame(proto.HOST_COMMAND_ID, data, b.t, "masq:repeat"))
        b.node_frame(proto.HOST_COMMAND_ID, data)

    bus.during_recv = other_host
    hl.exchange(5)
    assert hl.n_mismatch == 0 and not bus.queue and hl.received == 1 + 4 and hl.model.mode == IDLE


def test_the_transports_marker_for_extended_remote_and_error_frames_is_passed_over() -> None:
    hl, bus = _enabled()
    _send_set(hl, bus, 1)
    bus.queue.insert(0, Frame(-1, b"\x01\x02", bus.t))
    bus.queue.insert(2, Frame(-1, b"", bus.t))
    hl.exchange(1)
    assert hl.n_mismatch == 0 and not bus.queue and hl.received == 1 + 4


def test_a_frame_of_another_id_where_an_answer_is_due_is_a_difference_even_id_0() -> None:
    # Only the transport's -1 is "not ours": a standard frame that passed the receive filter is compared.
    hl, bus = _enabled(record=True, timeout_s=0.1)
    answers = _send_set(hl, bus, 1)
    bus.queue.insert(0, Frame(0, bytes(8), bus.t))
    hl.exchange(1)
    assert hl.mismatches[0] == Mismatch(1, answers[0].data.hex(), "00" * 8)


def test_an_empty_frame_where_a_torque_frame_is_due_is_named_a_difference_from_the_model() -> None:
    hl, bus = _enabled(record=True, timeout_s=0.1)
    answers = _send_set(hl, bus, 6)
    bus.queue.insert(0, Frame(TQ, b"", bus.t))
    hl.exchange(6)
    assert hl.mismatches[0] == Mismatch(6, answers[0].data.hex(), "differs from the model")


def test_a_stale_copy_the_host_takes_acts_at_the_time_of_the_set_it_arrived_for() -> None:
    # The host has taken no torque yet, so a copy one counter behind the answer due is new to it: it is a
    # mismatch ("stale", it takes no prediction's place), and the actuator applies it at set 9's time,
    # then the firmware's own answer.
    hl, bus = _enabled(report=False)
    answers = _send_set(hl, bus, 9)
    torque = answers[0].data
    stale = _with_counter(torque, CODEC.decode_torque(torque).counter - 1)
    bus.queue.insert(0, Frame(TQ, stale, bus.t))
    hl.exchange(9)
    assert hl.n_mismatch == 1 and hl.mismatches[0] == Mismatch(9, torque.hex(), stale.hex()) and not bus.queue
    assert [c[0] for c in hl.actuator.changes] == [9 * TS, 9 * TS]


def test_extended_and_remote_frames_on_the_wire_never_reach_the_core() -> None:
    hl, bus = _enabled()
    bus.wire += [Frame(proto.HOST_COMMAND_ID, bytes(8), 0.0, "masq:repeat", extended=True),
                 Frame(proto.HOST_COMMAND_ID, b"", 0.0, "masq:repeat", remote=True)]  # fmt: skip
    rejects = sum(hl.model.reject_counts().values())
    hl.exchange(0)
    rep = hl.report
    assert rep is not None and rep.filtered == 2 and rep.must_reject == 0
    assert sum(hl.model.reject_counts().values()) == rejects


def test_a_masquerading_nodes_torque_frames_are_excused_and_rejected_by_the_host() -> None:
    ch = f"mut-loop-c-{next(_channels)}"
    res = run_hil(SCEN, interface="virtual", channel=ch, firmware=ModelFirmware(FX, ch), duration_s=0.1,
                  faults="masq[torque]=0.5", seed=1, on_fault="continue")  # fmt: skip
    f = res.faults
    assert f is not None and res.mismatches == 0, res.mismatch_examples
    assert isinstance(f["must_reject"], int) and f["must_reject"] > 5
    assert f["detected"] == f["must_reject"] and f["false_accepts"] == 0


# ------------------------------------------------------------------------------ ENABLE --


def test_strict_enable_predicts_the_answer_and_leaves_the_firmware_seen_in_run() -> None:
    bus = EchoBus()
    hl = _loop(bus, Endpoint(), record=True, report=False)
    hl.enable()
    assert hl.model.mode == RUN and hl.mode_seen == RUN and hl.n_mismatch == 0 and hl.received == 1
    assert hl.policy.record_errors is True and bus.ids == {TQ}


def test_strict_enable_without_an_answer_is_a_hil_error_even_when_errors_are_recorded() -> None:
    bus = EchoBus()
    bus.answer = lambda fid, data, outs: [] if fid == proto.HOST_COMMAND_ID else outs
    hl = _loop(bus, Endpoint(), record=True, report=False, timeout_s=0.1)
    with pytest.raises(HilError) as exc:
        hl.enable()
    assert str(exc.value) == ("firmware did not enter RUN on ENABLE: timeout: no FwStatus for step -1 "
                              "(t = -0.005 s) within 0.1 s")  # fmt: skip
    assert hl.policy.record_errors is True  # the policy is left as it was


@pytest.mark.parametrize("fault", ["command corrupted", "answer differs"])
def test_strict_enable_with_the_command_lost_or_a_differing_answer_says_the_command_was_faulted(fault: str) -> None:
    bus = EchoBus()
    if fault == "command corrupted":  # on the wire: the firmware and the oracle both reject it, nothing answers
        bus.mangle = lambda fid, data: data[:7] + bytes([data[7] ^ 1]) if fid == proto.HOST_COMMAND_ID else data
    else:  # the firmware enters RUN but its status differs from the oracle's
        bus.answer = lambda fid, data, outs: [Frame(f.arbitration_id, f.data[:7] + bytes([f.data[7] ^ 1]), f.timestamp)
                                              for f in outs]  # fmt: skip
    hl = _loop(bus, Endpoint(), report=False, timeout_s=0.1)
    with pytest.raises(HilError) as exc:
        hl.enable()
    assert str(exc.value) == "firmware did not enter RUN on ENABLE (the command frame was faulted?)"
    assert (hl.model.mode == RUN) is (fault == "answer differs")


class SimClock:
    """A wall clock that moves only when the bus waits, in steps of 2^-10 s (exact sums, an exact deadline)."""

    TICK = 1.0 / 1024

    def __init__(self) -> None:
        self.ticks = 0
        self.reads = 0

    def monotonic(self) -> float:
        self.reads += 1
        assert self.reads < 100_000, "the loop spins without waiting"
        return self.ticks * self.TICK


class BoardBus(Transport):
    """A board the loop did not boot: frames that arrive at given instants of ``SimClock``."""

    def __init__(self, clock: SimClock, frames: list[tuple[float, int, bytes]]) -> None:
        super().__init__(FrameLog("board"))
        self.clk = clock
        self.due = sorted((round(t / SimClock.TICK), fid, data) for t, fid, data in frames)
        self.ids: frozenset[int] = frozenset()

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.wire.append(Frame(arbitration_id, data, 0.0))

    def recv(self, timeout_s: float) -> Frame | None:
        assert timeout_s is not None and timeout_s >= 0, "python-can's buses refuse a receive without a timeout"
        clk = self.clk
        end = clk.ticks + math.ceil(timeout_s / SimClock.TICK - 1e-9)
        assert clk.ticks < 100 * 1024, "waited far past any deadline"
        for i, (t, fid, data) in enumerate(self.due):
            if fid in self.ids and (t <= clk.ticks or t < end):  # a wait ends before what arrives at its end
                del self.due[i]
                clk.ticks = max(clk.ticks, t)
                return Frame(fid, data, t * SimClock.TICK)
        clk.ticks = end
        return None

    def receive_only(self, ids: Iterable[int]) -> None:
        self.ids = frozenset(ids)

    def close(self) -> None:
        pass


def _board(monkeypatch: pytest.MonkeyPatch, frames: list[tuple[float, int, bytes]],
           timeout_s: float = 0.3) -> tuple[HilLoop, BoardBus, SimClock]:  # fmt: skip
    clock = SimClock()
    monkeypatch.setattr(loop_mod, "time", types.SimpleNamespace(monotonic=clock.monotonic,
                                                                perf_counter=clock.monotonic))  # fmt: skip
    bus = BoardBus(clock, frames)
    hl = _loop(bus, None, report=False, timeout_s=timeout_s)
    assert not hl.strict
    return hl, bus, clock


def _status(mode: int, step_count: int = 0, counter: int = 0) -> bytes:
    return CODEC.encode_status(counter, mode, 0, step_count, 0, 0)


def test_loose_enable_waits_for_run_skipping_bad_frames_and_adopts_the_boards_counter(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The board answers slowly: IDLE at 0.5 s, a frame with a bad CRC, its zero torque (alive counter 7), a
    # telemetry frame, and RUN only at 1.5 s, inside the 2 s limit. The oracle saw the ENABLE (it is in RUN),
    # takes the board's step count and continues its torque frames' alive counter.
    bad = bytearray(_status(RUN))
    bad[0] ^= 0xFF
    hl, bus, clock = _board(monkeypatch, [
        (0.5, ST, _status(IDLE, 40)), (0.6, ST, bytes(bad)), (0.8, TQ, CODEC.encode_torque(7, 0, 0, 0, 41)),
        (0.9, proto.FW_TELEMETRY_ID, CODEC.encode_telemetry(0, 0, 0, 0)), (1.5, ST, _status(RUN, 1234, 1)),
    ])  # fmt: skip
    hl.enable()
    assert clock.ticks * SimClock.TICK == 1.5 and hl.received == 5
    assert hl.status is not None and hl.status.mode == RUN and hl.model.steps_done == 1234
    assert hl.model.mode == RUN and bus.ids == {TQ}
    expected: list[tuple[float, int, bytes]] = []
    hl._feed([Frame(f, d, 0.0) for f, d in hl._sensor_frames(0, 0.0, hl.loop.sample())], expected)
    assert [e[1] for e in expected] == [TQ] and CODEC.decode_torque(expected[0][2]).counter == 8


@pytest.mark.parametrize(("timeout_s", "limit"), [(0.3, "2"), (1.0, "5")])
def test_loose_enable_gives_up_after_the_larger_of_2_s_and_five_timeouts(
    monkeypatch: pytest.MonkeyPatch, timeout_s: float, limit: str
) -> None:
    hl, _, clock = _board(monkeypatch, [], timeout_s=timeout_s)
    with pytest.raises(HilError) as exc:
        hl.enable()
    assert str(exc.value) == f"firmware did not enter RUN within {limit} s (no status frame)"
    assert clock.ticks * SimClock.TICK == float(limit)


def test_loose_enable_names_the_mode_the_board_stayed_in(monkeypatch: pytest.MonkeyPatch) -> None:
    hl, _, _ = _board(monkeypatch, [(0.1, ST, _status(IDLE))])
    with pytest.raises(HilError) as exc:
        hl.enable()
    assert str(exc.value) == "firmware did not enter RUN within 2 s (mode IDLE)"


def test_loose_enable_a_run_status_arriving_at_the_limit_is_too_late(monkeypatch: pytest.MonkeyPatch) -> None:
    hl, bus, clock = _board(monkeypatch, [(2.0, ST, _status(RUN, 5))])
    with pytest.raises(HilError) as exc:
        hl.enable()
    assert str(exc.value) == "firmware did not enter RUN within 2 s (no status frame)"
    assert clock.ticks * SimClock.TICK == 2.0 and len(bus.due) == 1  # not read
