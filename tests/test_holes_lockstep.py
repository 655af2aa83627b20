"""The HIL loop's frame-matching rules on the host: the one HilLoop, python-can's ``virtual`` bus, the firmware model.

A real lockstep: ``run_hil`` drives the loop against ``tests/fakefw.ModelFirmware``
(``FirmwareModel`` as a bus node), and each test injects stale, duplicated
or wrong-step TorqueCommand frames at a known step, then asserts what the
loop made of them against an untouched run of the same harness:

* **strict** (a firmware the loop boots, every frame predicted): a frame
  differing from the oracle is one mismatch *at its step*; a stale copy
  (its alive counter behind the expected one) takes no prediction's place,
  so the run stays in step: the trajectory is the untouched run's, bit for
  bit. Before this rule one duplicate made every later torque act one
  sample late.
* **loose** (``firmware=None``: a board the loop did not boot): frames
  answering another set (stale, duplicated) are skipped, and a frame whose
  Step is not the set's is not its answer: that step times out, naming it.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest

from fakefw import ModelFirmware
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.loop import HilResult, run_hil, scenario_design
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto_mod

SCEN = "case1-tilt-position"
TS = 0.005
DURATION_S = 0.2  # 41 steps
K = 10  # the step the faults hit
CODEC = proto_mod.protocol()
FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
_channels = itertools.count()
Frames = list[tuple[int, bytes]]
Tamper = Callable[[int, Frames], Frames]


def _strict(tamper: Tamper | None = None) -> HilResult:
    ch = f"holes-lockstep-{next(_channels)}"
    return run_hil(SCEN, interface="virtual", channel=ch, firmware=ModelFirmware(FX, ch, tamper=tamper),
                   duration_s=DURATION_S, timeout_s=0.3)  # fmt: skip


def _loose(tamper: Tamper | None = None) -> HilResult:
    ch = f"holes-lockstep-{next(_channels)}"
    board = ModelFirmware(FX, ch, tamper=tamper)  # "a board on the bus": started by the test, not the loop
    board.start()
    try:
        return run_hil(SCEN, interface="virtual", channel=ch, firmware=None, duration_s=DURATION_S, timeout_s=0.3)
    finally:
        board.stop()


@pytest.fixture(scope="module")
def untouched() -> HilResult:
    res = _strict()
    assert res.mismatches == 0 and res.steps == 41
    ref = simulate_sampled(plant("table-5.1"), scenario(SCEN), TwinController(FX), TS, duration_s=DURATION_S)
    np.testing.assert_array_equal(res.u, ref.u)  # the harness itself is the twin's closed loop
    return res


def _torque_of(outs: Frames) -> bytes | None:
    return next((d for f, d in outs if f == proto_mod.TORQUE_COMMAND_ID), None)


def duplicate_at(k: int) -> Tamper:
    """Step k's TorqueCommand sent twice."""
    return lambda step, outs: [*outs, *outs] if step == k and _torque_of(outs) else outs


def replay_before(k: int, back: int) -> Tamper:
    """Step (k - back)'s TorqueCommand sent again just before step k's (a late replay of an old frame)."""
    sent: dict[int, bytes] = {}

    def tamper(step: int, outs: Frames) -> Frames:
        tq = _torque_of(outs)
        if tq is None:
            return outs
        sent[step] = tq
        return [(proto_mod.TORQUE_COMMAND_ID, sent[k - back]), *outs] if step == k else outs

    return tamper


def wrong_step_at(k: int) -> Tamper:
    """Step k's TorqueCommand with its Step field one ahead (counter and CRC valid)."""

    def tamper(step: int, outs: Frames) -> Frames:
        if step != k:
            return outs
        out = []
        for f, d in outs:
            if f == proto_mod.TORQUE_COMMAND_ID:
                t = CODEC.decode_torque(d)
                d = CODEC.encode_torque(t.counter, t.sensor_counter, t.torque_left_raw, t.torque_right_raw,
                                        (t.step + 1) & 0xFFFF)  # fmt: skip
            out.append((f, d))
        return out

    return tamper


def _same_run(res: HilResult, ref: HilResult) -> None:
    assert res.steps == ref.steps
    np.testing.assert_array_equal(res.u, ref.u)
    np.testing.assert_array_equal(res.x, ref.x)


# ------------------------------------------------------------------------------------ strict ----
def test_strict_a_duplicated_frame_is_one_mismatch_and_the_run_stays_in_step(untouched: HilResult) -> None:
    res = _strict(duplicate_at(K))
    assert res.mismatches == 1, res.mismatch_examples
    m = res.mismatch_examples[0]
    assert m.step == K + 1  # the copy arrives while the loop waits for step K + 1's answer
    got, want = (CODEC.decode_torque(bytes.fromhex(h)) for h in (m.received, m.expected))
    assert got.step == want.step - 1 == K  # step K's answer, again
    _same_run(res, untouched)  # no torque one sample late: the copy took no prediction's place


@pytest.mark.parametrize("back", [1, 3])
def test_strict_a_stale_frame_is_a_mismatch_at_its_step_and_never_applied(untouched: HilResult, back: int) -> None:
    res = _strict(replay_before(K, back))
    assert res.mismatches == 1, res.mismatch_examples
    m = res.mismatch_examples[0]
    assert m.step == K and CODEC.decode_torque(bytes.fromhex(m.received)).step == K - back  # the old set's Step
    _same_run(res, untouched)  # the host refused the old frame (its counter is behind): nothing applied


def test_strict_a_wrong_step_frame_is_one_mismatch_at_its_step(untouched: HilResult) -> None:
    res = _strict(wrong_step_at(K))
    assert res.mismatches == 1, res.mismatch_examples
    m = res.mismatch_examples[0]
    got, want = (CODEC.decode_torque(bytes.fromhex(h)) for h in (m.received, m.expected))
    assert m.step == K and got.step == want.step + 1 and got._replace(step=want.step) == want
    _same_run(res, untouched)  # its torque is the right one: the loop applies what the firmware sent


# ------------------------------------------------------------------------------------- loose ----
def test_loose_a_plain_run_is_the_strict_run(untouched: HilResult) -> None:
    res = _loose()
    assert res.mismatches == 0 and res.firmware.startswith("external")
    _same_run(res, untouched)


@pytest.mark.parametrize("tamper", [duplicate_at(K), replay_before(K, 1), replay_before(K, 3)],
                         ids=["duplicate", "stale-1", "stale-3"])  # fmt: skip
def test_loose_frames_answering_another_set_are_skipped(untouched: HilResult, tamper: Tamper) -> None:
    res = _loose(tamper)
    assert res.mismatches == 0
    _same_run(res, untouched)


def test_loose_a_frame_with_another_step_is_not_the_answer_and_that_step_times_out() -> None:
    with pytest.raises(HilError, match=rf"timeout: no TorqueCommand for step {K} "):
        _loose(wrong_step_at(K))
