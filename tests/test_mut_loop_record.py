"""What a recorded HIL run holds step by step, and the loose matcher's rules (a firmware the loop does not clock).

* **recording** (``run_hil(record_path=...)``, or a ``HilLoop`` with the recorder's hook): every step
  records the plant state, the references, the twin's and the firmware's torques and the twin's sliding
  variables s; new mismatches and deadline misses become events at their step; the caller's own hook
  still runs after the recorder's.
* **loose** (a board the loop did not boot, a firmware it does not clock, realtime): the answer to set k
  is the TorqueCommand of set k; others are skipped, invalid ones are mismatches, a slow answer is waited
  for, a firmware that dies while the loop waits is reported at once, and the alive counter is predicted
  only when the loop booted the firmware in lockstep.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fakefw import ModelFirmware, Tamper
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.inprocfw import INTERFACE, InProcessEndpoint
from twmr.hil.loop import FW_IDS, HilLoop, HilResult, Mismatch, Policy, _recording_hook, run_hil, scenario_design
from twmr.hil.recording import (
    STATE_FIELDS,
    TOPIC_EVENTS,
    TOPIC_REFERENCE,
    TOPIC_SLIDING,
    TOPIC_STATE,
    TOPIC_TORQUE,
    Recorder,
    iter_json,
)
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import scenario
from twmr.sim.sensors import TORQUE_LSB_NM
from twmr.wire import protocol as proto_mod
from twmr.wire.transport import FrameLog, open_transport

SCEN = "case1-tilt-position"
TS = 0.005
DURATION_S = 0.15  # 31 steps
K = 10
CODEC = proto_mod.protocol()
FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
TQ = proto_mod.TORQUE_COMMAND_ID
Frames = list[tuple[int, bytes]]
_channels = itertools.count()


class _Board(ModelFirmware):
    """The fake firmware, and ``exit_now``: it stops serving (its thread ends) as a crashing firmware would."""

    def exit_now(self, status: int = 7) -> None:
        self._status = status
        self._stop.set()


def _ch() -> str:
    return f"mut-loop-record-{next(_channels)}"


def _torque_of(outs: Frames) -> bytes | None:
    return next((d for f, d in outs if f == TQ), None)


def _reencode(d: bytes, *, counter: int | None = None, left: int | None = None) -> bytes:
    t = CODEC.decode_torque(d)
    return CODEC.encode_torque(t.counter if counter is None else counter, t.sensor_counter,
                               t.torque_left_raw if left is None else left, t.torque_right_raw, t.step)  # fmt: skip


def _twin_u() -> np.ndarray:
    ref = simulate_sampled(plant("table-5.1"), scenario(SCEN), TwinController(FX), TS, duration_s=DURATION_S)
    return ref.u


def _loose(tamper: Tamper | None = None, *, timeout_s: float = 0.3, **kw) -> HilResult:  # type: ignore[no-untyped-def]
    """A run against a board on the bus that the loop did not boot (``firmware=None``)."""
    ch = _ch()
    board = ModelFirmware(FX, ch, tamper=tamper)
    board.start()
    try:
        return run_hil(SCEN, interface="virtual", channel=ch, firmware=None, duration_s=DURATION_S,
                       timeout_s=timeout_s, **kw)  # fmt: skip
    finally:
        board.stop()


def _loop(fw: ModelFirmware, ch: str, *, mode: str = "lockstep", record_errors: bool = True,
          timeout_s: float = 0.3, on_step=None) -> HilLoop:  # type: ignore[no-untyped-def]  # fmt: skip
    """A loop that boots ``fw`` but does not clock it (no SimClock): the loose matcher on a booted firmware."""
    bus = open_transport("virtual", ch, FrameLog(ch))
    return HilLoop(bus=bus, firmware=fw, fx=FX, pl=plant("table-5.1"), scen=scenario(SCEN), mode=mode,  # type: ignore[arg-type]
                   duration_s=DURATION_S, timeout_s=timeout_s, policy=Policy(record_errors=record_errors),
                   sim_clock=False, on_step=on_step)  # fmt: skip


@pytest.fixture(scope="module")
def untouched() -> HilResult:
    res = _loose()
    assert res.mismatches == 0 and res.steps == 31
    np.testing.assert_array_equal(res.u, _twin_u())
    return res


# ------------------------------------------------------------------------------ loose matching ----
def _with_torque(outs: Frames, d: bytes) -> Frames:
    """``outs`` with its TorqueCommand's bytes replaced by ``d``."""
    return [(f, d if f == TQ else x) for f, x in outs]


def _at_set_k(sent: dict[str, bytes], rewrite: Callable[[bytes, Frames], Frames]) -> Tamper:
    """A board tamper: the frames answering set K (its torque kept in ``sent["want"]``) become ``rewrite(torque,
    frames)``; every other set goes out as the firmware made it."""

    def tamper(step: int, outs: Frames) -> Frames:
        d = _torque_of(outs)
        if step != K or d is None:
            return outs
        sent["want"] = d
        return rewrite(d, outs)

    return tamper


def test_loose_a_torque_that_differs_is_one_mismatch_at_its_step_with_both_frames() -> None:
    sent: dict[str, bytes] = {}

    def differ(d: bytes, outs: Frames) -> Frames:
        sent["got"] = _reencode(d, left=CODEC.decode_torque(d).torque_left_raw + 1)
        return _with_torque(outs, sent["got"])

    res = _loose(_at_set_k(sent, differ))
    assert res.mismatches == 1
    assert res.mismatch_examples == [Mismatch(K, sent["want"].hex(), sent["got"].hex())]


def test_loose_invalid_torque_frames_are_mismatches_and_the_wait_for_the_answer_goes_on(untouched: HilResult) -> None:
    sent: dict[str, bytes] = {}

    def invalid_first(d: bytes, outs: Frames) -> Frames:
        sent["bad"] = d[:7] + bytes([d[7] ^ 0x5A])  # a CRC error
        return [(TQ, b""), (TQ, sent["bad"]), *outs]

    res = _loose(_at_set_k(sent, invalid_first))
    assert res.mismatch_examples == [Mismatch(K, sent["want"].hex(), "invalid frame"),
                                     Mismatch(K, sent["want"].hex(), sent["bad"].hex())]  # fmt: skip
    np.testing.assert_array_equal(res.u, untouched.u)  # the real answer came after them and was applied
    assert res.frames_received == untouched.frames_received + 2  # every frame read is counted, once


def test_loose_an_answer_slower_than_one_poll_is_waited_for(untouched: HilResult) -> None:
    def tamper(step: int, outs: Frames) -> Frames:
        if step == K and _torque_of(outs):
            time.sleep(0.15)  # three receive polls of 50 ms, well inside the 0.5 s timeout
        return outs

    res = _loose(tamper, timeout_s=0.5)
    assert res.mismatches == 0
    np.testing.assert_array_equal(res.u, untouched.u)


def test_loose_frames_of_other_ids_are_skipped_while_the_loop_waits(untouched: HilResult) -> None:
    # A bus whose filters act late (or a loop listening to the status too) hands the loose matcher other
    # frames: they are not the answer and the wait goes on.
    def hear_all(hl: HilLoop, k: int, t: float) -> None:
        if k == K - 1:
            hl.listen(FW_IDS)

    def tamper(step: int, outs: Frames) -> Frames:
        return [(proto_mod.FW_REJECTS_ID, bytes(8)), *outs] if step == K and _torque_of(outs) else outs

    res = _loose(tamper, on_step=hear_all)
    assert res.mismatches == 0
    np.testing.assert_array_equal(res.u, untouched.u)


def test_a_booted_firmware_run_loose_predicts_its_counter_a_board_has_it_adopted() -> None:
    def skip_counter(step: int, outs: Frames) -> Frames:
        if step < K:
            return outs
        return [(f, _reencode(d, counter=(CODEC.decode_torque(d).counter + 1) % 15) if f == TQ else d)
                for f, d in outs]  # fmt: skip

    ch = _ch()
    plain = _loop(ModelFirmware(FX, ch), ch)
    plain.run()
    assert plain.n_mismatch == 0 and plain.steps == 31
    np.testing.assert_array_equal(plain.us[:31], _twin_u())
    ch = _ch()
    hl = _loop(ModelFirmware(FX, ch, tamper=skip_counter), ch)
    hl.run()
    assert hl.n_mismatch == 31 - K, hl.mismatches  # every frame from the skip on: the loop keeps its own count
    m = hl.mismatches[0]
    got, want = (CODEC.decode_torque(bytes.fromhex(h)) for h in (m.received, m.expected))
    assert m.step == K and got.counter == (want.counter + 1) % 15 and got._replace(counter=want.counter) == want
    assert _loose(skip_counter).mismatches == 0  # a board the loop did not boot: its counter is taken


def test_realtime_adopts_the_counter_and_a_missed_answer_is_a_deadline_miss_not_an_error() -> None:
    def tamper(step: int, outs: Frames) -> Frames:
        if step == K and _torque_of(outs):
            return [(f, d) for f, d in outs if f != TQ]  # no answer to set K
        if step > K + 5:
            return [(f, _reencode(d, counter=(CODEC.decode_torque(d).counter + 1) % 15) if f == TQ else d)
                    for f, d in outs]  # fmt: skip
        return outs

    ch = _ch()
    hl = _loop(ModelFirmware(FX, ch, tamper=tamper), ch, mode="realtime", record_errors=False)
    hl.run()
    assert hl.steps == 31 and hl.n_mismatch == 0, hl.mismatches
    assert hl.misses >= 1


def test_a_firmware_that_dies_while_the_loop_waits_is_reported_at_once_and_the_run_goes_on() -> None:
    seen: dict[str, object] = {}

    def tamper(step: int, outs: Frames) -> Frames:
        d = _torque_of(outs)
        if step == K and d is not None:
            seen["want"] = d
            time.sleep(0.1)
            seen["died"] = time.monotonic()
            fw.exit_now()
            return []
        return outs

    def after(hl: HilLoop, k: int, t: float) -> None:
        if k == K:
            seen["noticed"] = time.monotonic()

    ch = _ch()
    fw = _Board(FX, ch, tamper=tamper)
    hl = _loop(fw, ch, timeout_s=3.0, on_step=after)
    hl.run()
    assert hl.mismatches == [
        Mismatch(K, seen["want"].hex(), f"firmware exited with status 7: (model firmware) at step {K}"),  # type: ignore[union-attr]
        Mismatch(K, "", f"no TorqueCommand for step {K} (t = {K * TS:.3f} s) within 3 s"),
    ]
    assert hl.n_mismatch == 2 and hl.misses == 1 and hl.steps == 31  # no answer expected once it is down
    assert seen["noticed"] - seen["died"] < 0.6  # type: ignore[operator]  # a poll period, not the 3 s timeout


def test_a_firmware_that_died_between_two_steps_is_reported_at_the_next_one() -> None:
    def after(hl: HilLoop, k: int, t: float) -> None:
        if k == K:
            end = time.monotonic() + 2.0
            while fw.alive() and time.monotonic() < end:
                time.sleep(0.002)

    ch = _ch()
    fw = ModelFirmware(FX, ch, die_after_step=K)
    hl = _loop(fw, ch, on_step=after)
    hl.run()
    assert hl.mismatches == [
        Mismatch(K + 1, "", f"firmware exited with status 7: (model firmware) at step {K + 1}"),
        Mismatch(K + 1, "", f"no TorqueCommand for step {K + 1} (t = {(K + 1) * TS:.3f} s) within 0.3 s"),
    ]
    assert hl.misses == 1 and hl.steps == 31
    ch = _ch()
    fw = ModelFirmware(FX, ch, die_after_step=K)
    with pytest.raises(HilError, match=rf"firmware exited with status 7\b.*at step {K + 1}$"):
        _loop(fw, ch, on_step=after, record_errors=False).run()


# -------------------------------------------------------------------------------- recording ----
def _by_topic(path: Path) -> dict[str, list[tuple[int, dict]]]:
    out: dict[str, list[tuple[int, dict]]] = {}
    for topic, log_ns, _pub, m in iter_json(path):
        out.setdefault(topic, []).append((log_ns, m))
    return out


def _twmr_events(msgs: dict[str, list[tuple[int, dict]]], *names: str) -> list[tuple[int, int, str]]:
    return [(ns, m["level"], m["message"]) for ns, m in msgs.get(TOPIC_EVENTS, []) if m["name"] in names]


def test_a_recorded_run_holds_each_steps_state_references_torques_and_sliding_variables(tmp_path: Path) -> None:
    name = "case3-matched"
    calls: list[tuple[object, int, float, tuple[int, int]]] = []
    fw = InProcessEndpoint()
    path = tmp_path / "run.mcap"
    try:
        res = run_hil(name, interface=INTERFACE, channel=fw.channel, firmware=fw, duration_s=0.2, record_path=path,
                      on_step=lambda hl, k, t: calls.append((hl, k, t, hl.model.last_torque_raw)))  # fmt: skip
    finally:
        fw.close()
    steps = res.steps
    assert steps == 41 and res.mismatches == 0
    # the caller's hook runs after the recorder's, with the loop, the step and its time
    assert [(k, t) for _, k, t, _ in calls] == [(k, k * TS) for k in range(steps)]
    assert all(isinstance(hl, HilLoop) for hl, *_ in calls)
    msgs = _by_topic(path)
    state = [m for _, m in msgs[TOPIC_STATE]]
    assert [m["t_s"] for m in state] == [k * TS for k in range(steps)]
    np.testing.assert_array_equal([[m[f] for f in STATE_FIELDS] for m in state], res.x)
    refs = [m for _, m in msgs[TOPIC_REFERENCE]]
    np.testing.assert_array_equal([[m[f] for f in STATE_FIELDS] for m in refs], res.sim.x_ref)
    tq = [m for _, m in msgs[TOPIC_TORQUE]]
    twin = np.array([c[3] for c in calls], dtype=np.float64) * TORQUE_LSB_NM
    np.testing.assert_array_equal([[m["twin_left_nm"], m["twin_right_nm"]] for m in tq], twin)
    np.testing.assert_array_equal([[m["fw_left_nm"], m["fw_right_nm"]] for m in tq], res.u)
    assert np.any(twin[:, 0] != twin[:, 1])  # left and right differ: each is its own wheel's
    np.testing.assert_allclose(twin, res.u, rtol=0, atol=TORQUE_LSB_NM)  # the firmware sent the twin's torque
    sl = [m for _, m in msgs[TOPIC_SLIDING]]
    s = np.array([[m["twin_s1"], m["twin_s2"]] for m in sl])
    np.testing.assert_array_equal(s, res.sim.s)  # in the controller's units (2^-s_frac), as the result's
    assert 0 < np.abs(s).max() < 100 and np.any(s[:, 0] != s[:, 1])
    assert _twmr_events(msgs, "twmr.mismatch", "twmr.deadline_miss") == []  # a clean run: none


def test_mismatches_and_deadline_misses_are_recorded_as_events_at_their_step(tmp_path: Path) -> None:
    k1, k2 = 5, 12

    def tamper(step: int, outs: Frames) -> Frames:
        d = _torque_of(outs)
        if d is None:
            return outs
        if step == k1:
            sent["got"], sent["want"] = _reencode(d, left=CODEC.decode_torque(d).torque_left_raw + 3), d
            return _with_torque(outs, sent["got"])
        if step == k2:
            return [(f, x) for f, x in outs if f != TQ]
        return outs

    sent: dict[str, bytes] = {}
    ks: list[int] = []
    path = tmp_path / "ev.mcap"
    rec = Recorder(path, {"scenario": SCEN, "ts_s": TS})
    ch = _ch()
    hl = _loop(ModelFirmware(FX, ch, tamper=tamper), ch, timeout_s=0.1,
               on_step=_recording_hook(rec, FX, lambda hl, k, t: ks.append(k)))  # fmt: skip
    try:
        hl.run()
    finally:
        rec.close()
    assert ks == list(range(31)) and hl.n_mismatch == 2 and hl.misses == 1
    msgs = _by_topic(path)
    step_ns = [ns for ns, _ in msgs[TOPIC_STATE]]
    miss = f"no TorqueCommand for step {k2} (t = {k2 * TS:.3f} s) within 0.1 s"
    assert _twmr_events(msgs, "twmr.mismatch", "twmr.deadline_miss") == [
        (step_ns[k1], 4, f"mismatch: 1 new: step {k1}: expected {sent['want'].hex()}, got {sent['got'].hex()}"),
        (step_ns[k2], 4, f"mismatch: 1 new: step {k2}: expected , got {miss}"),
        (step_ns[k2], 3, f"deadline_miss: step {k2}: no TorqueCommand within Ts, torque held"),
    ]
