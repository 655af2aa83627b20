"""The HIL loop's run, step by step: the host's counters and setpoints, IDENTIFY, filter changes, the ODrive
pre-roll, realtime pacing, the progress bar, the timing split, the trajectory's references and s, and how
a run ends (early by its policy, on a fall, or on an error with the firmware still up).

The run is driven with the model firmware of tests/fakefw.py on python-can's virtual bus, or on a
recording bus with a scripted firmware endpoint (no CAN at all).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import pytest

from fakefw import ModelFirmware, ScriptedFirmware, Tamper
from twmr.control.designfile import load_design
from twmr.errors import HilError, SimulationDiverged
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil import loop as loop_mod
from twmr.hil.firmware import ExitSummary
from twmr.hil.host import FaultReport
from twmr.hil.loop import REPO_ROOT, HilLoop, Mismatch, Policy, scenario_design
from twmr.mirror.fwmodel import FirmwareModel
from twmr.sim.disturbances import Setpoints
from twmr.sim.plant import plant
from twmr.sim.scenarios import Scenario, scenario
from twmr.sim.sensors import HEADING_REF_LSB_RAD, POSITION_REF_LSB_M
from twmr.wire import identity, odrive
from twmr.wire import protocol as proto
from twmr.wire.transport import Frame, FrameLog, Transport, open_transport

SCEN = "case1-tilt-position"
TS = 0.005
CODEC = proto.protocol()
FX = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
TQ = proto.TORQUE_COMMAND_ID
Frames = list[tuple[int, bytes]]
_channels = itertools.count()


def _ch() -> str:
    return f"mut-loop-a-{next(_channels)}"


class RecordingBus(Transport):
    """A bus that records what the loop does with it: sends (with the loop's time), receive timeouts, filters.

    ``queue`` holds frames waiting to be received; ``answer`` maps a sent HostCommand request to a frame that
    becomes receivable ``delay_s`` (wall clock) after the command was sent. ``echo``: a firmware model on the
    bus, fed what ``passes`` its port filter, its frames receivable at once (those the filter lets through).
    """

    def __init__(self, queue: list[Frame] | None = None, *, echo: FirmwareModel | None = None,
                 passes: Callable[[int], bool] | None = None) -> None:  # fmt: skip
        super().__init__(FrameLog("recording"))
        self.queue = list(queue or [])
        self.sent: list[tuple[int, bytes]] = []
        self.timeouts: list[float] = []
        self.advanced: list[float] = []
        self.filters: list[tuple[int, ...]] = []
        self.answer: dict[int, tuple[float, Frame]] = {}
        self._due: list[tuple[float, Frame]] = []
        self.echo = echo
        self.passes = passes

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.sent.append((arbitration_id, data))
        self.wire.append(Frame(arbitration_id, data, self.clock()))
        if arbitration_id == proto.HOST_COMMAND_ID:
            req = CODEC.decode_command(data).mode_request
            if req in self.answer:
                delay, f = self.answer[req]
                self._due.append((time.monotonic() + delay, f))
        if self.echo is not None and (self.passes is None or self.passes(arbitration_id)):
            rx = self.filters[-1] if self.filters else ()
            self.queue += [Frame(f, d, 0.0) for f, d in self.echo.on_frame(arbitration_id, data) if f in rx]

    def advance(self, t_s: float) -> None:
        self.advanced.append(t_s)

    def _ready(self) -> Frame | None:
        if self.queue:
            return self.queue.pop(0)
        if self._due and self._due[0][0] <= time.monotonic():
            return self._due.pop(0)[1]
        return None

    def recv(self, timeout_s: float) -> Frame | None:
        assert timeout_s is not None, "a receive without a timeout would wait forever"
        self.timeouts.append(timeout_s)
        f = self._ready()
        if f is None and timeout_s > 0:
            end = time.monotonic() + timeout_s
            while f is None and time.monotonic() < end:
                time.sleep(min(0.002, max(0.0, end - time.monotonic())))
                f = self._ready()
        return f

    def receive_only(self, ids) -> None:  # type: ignore[no-untyped-def]
        self.filters.append(tuple(ids))

    def close(self) -> None:
        pass


def _bare(bus: Transport, fw: object = None, *, fx: Any = FX, scen: Scenario | None = None, record: bool = False,
          report: bool = False, timeout_s: float = 0.3, duration_s: float = 0.05) -> HilLoop:  # fmt: skip
    sc = scen or scenario(SCEN)
    return HilLoop(bus=bus, firmware=fw, fx=fx, pl=plant(fx.design.plant), scen=sc, duration_s=duration_s,  # type: ignore[arg-type]
                   timeout_s=timeout_s, policy=Policy(record_errors=record),
                   report=FaultReport("spec", 0) if report else None)  # fmt: skip


def _model_run(tamper: Tamper | None = None, *, scen: Scenario | None = None, policy: Policy | None = None,
               report: bool = False, duration_s: float = 0.05, timeout_s: float = 0.3, mode: str = "lockstep",
               sim_clock: bool | None = None, progress: bool = False, reply_delay_s: float = 0.0,
               on_step: Callable[[HilLoop, int, float], None] | None = None,
               fx: Any = FX) -> tuple[HilLoop, ModelFirmware]:  # fmt: skip
    """A loop and the model firmware on a fresh virtual channel (not run yet)."""
    ch = _ch()
    fw = ModelFirmware(fx, ch, tamper=tamper, reply_delay_s=reply_delay_s)
    hl = HilLoop(bus=open_transport("virtual", ch, FrameLog(ch)), firmware=fw, fx=fx, pl=plant("table-5.1"),
                 scen=scen or scenario(SCEN), mode=mode, duration_s=duration_s, timeout_s=timeout_s,  # type: ignore[arg-type]
                 policy=policy or Policy(), report=FaultReport("spec", 0) if report else None, sim_clock=sim_clock,
                 progress=progress, on_step=on_step)  # fmt: skip
    return hl, fw


def _status_frame(mode: int, step_count: int = 0, counter: int = 0) -> bytes:
    return CODEC.encode_status(counter, mode, 0, step_count, 0, 0)


def _sends(bus: Transport) -> list[tuple[int, bytes]]:
    """Record every frame the loop sends on ``bus`` (a wrapper around its own send)."""
    sent: list[tuple[int, bytes]] = []
    orig = bus.send

    def send(fid: int, data: bytes) -> None:
        sent.append((fid, data))
        orig(fid, data)

    bus.send = send  # type: ignore[method-assign,assignment]
    return sent


def _requests(sent: list[tuple[int, bytes]]) -> list[int]:
    return [CODEC.decode_command(d).mode_request for f, d in sent if f == proto.HOST_COMMAND_ID]


# ------------------------------------------------------------------ the host's frames ----


def test_each_host_command_and_sim_clock_takes_the_next_alive_counter_of_its_own_modulo_15() -> None:
    bus = RecordingBus()
    hl = _bare(bus)
    for k in range(17):
        hl.command(proto.ModeRequest.NONE)
        hl.clock(k)
    cmds = [CODEC.decode_command(d) for f, d in bus.sent if f == proto.HOST_COMMAND_ID]
    clocks = [CODEC.decode_clock(d) for f, d in bus.sent if f == proto.SIM_CLOCK_ID]
    assert [c.counter for c in cmds] == [k % 15 for k in range(17)]
    assert [c.counter for c in clocks] == [k % 15 for k in range(17)]
    assert [c.tick for c in clocks] == list(range(17))
    assert hl.sent == 34


def test_a_host_command_carries_the_position_and_heading_references_in_force() -> None:
    bus = RecordingBus()
    hl = _bare(bus)
    hl.pos_raw, hl.head_raw = 12345, -678
    hl.command(proto.ModeRequest.NONE)
    cmd = CODEC.decode_command(bus.sent[-1][1])
    assert (cmd.mode_request, cmd.position_ref_raw, cmd.heading_ref_raw) == (proto.ModeRequest.NONE, 12345, -678)


def test_after_disable_an_idle_firmware_is_expected_but_idle_after_any_other_command_is_a_lost_run() -> None:
    idle = CODEC.decode_status(_status_frame(proto.Mode.IDLE, step_count=50))
    for request, lost in ((proto.ModeRequest.ENABLE, True), (proto.ModeRequest.NONE, True),
                          (proto.ModeRequest.DISABLE, False)):  # fmt: skip
        hl = _bare(RecordingBus(), report=True)
        hl.mode_seen = proto.Mode.RUN
        hl.command(request)
        assert hl.host_disabled is (request == proto.ModeRequest.DISABLE)
        hl._status(0.25, idle)
        assert hl.report is not None
        assert hl.report.restarts_detected == ([0.25] if lost else []), request
        assert hl.enable_due is lost


def test_frames_queued_before_a_filter_change_are_read_counted_and_a_good_status_among_them_kept() -> None:
    good = _status_frame(proto.Mode.RUN, step_count=7, counter=3)
    bad = _status_frame(proto.Mode.FAULT, step_count=9)
    bad = bad[:-1] + bytes([bad[-1] ^ 0x40])  # a CRC that does not match: not read as the firmware's status
    bus = RecordingBus([Frame(proto.FW_STATUS_ID, good, 0.0), Frame(TQ, bytes(8), 0.0),
                        Frame(proto.FW_STATUS_ID, bad, 0.0)])  # fmt: skip
    hl = _bare(bus)
    hl.listen((TQ,))
    assert bus.filters == [(TQ,)] and hl.rx_ids == (TQ,) and bus.queue == []
    assert hl.received == 3
    assert hl.status == CODEC.decode_status(good)


# ---------------------------------------------------------------------------- IDENTIFY ----


def _identity() -> Frame:
    data = CODEC.encode_identity(0, CODEC.version, identity.design_hash(FX.design.sha256()))
    return Frame(proto.FW_IDENTITY_ID, data, 0.0)


@pytest.mark.parametrize("fw", [ScriptedFirmware(), None], ids=["booted", "board"])
def test_identify_waits_for_a_slow_answer_in_receives_of_at_most_50_ms(
    fw: ScriptedFirmware | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A limit of 0.5 s (the IDENTIFY limit lowered, five timeouts below it): an answer 0.15 s late is taken.
    monkeypatch.setattr(identity, "IDENTIFY_TIMEOUT_S", 0.5)
    stale = _identity()  # the boot identity, queued before IDENTIFY: dropped (read and counted) by the filter change
    bus = RecordingBus([stale])
    bus.answer[proto.ModeRequest.IDENTIFY] = (0.15, _identity())
    hl = _bare(bus, fw, timeout_s=0.05)
    hl.identify()
    assert bus.filters == [(proto.FW_IDENTITY_ID,)] and _requests(bus.sent) == [proto.ModeRequest.IDENTIFY]
    assert hl.received == 2  # the stale one and the answer
    waits = [t for t in bus.timeouts if t > 0]
    assert waits and max(waits) <= 0.05 + 1e-9 and len(waits) >= 2


def test_a_firmware_dead_before_answering_identify_is_an_error_at_once_naming_the_limit() -> None:
    # The limit is the larger of IDENTIFY_TIMEOUT_S (2 s) and five receive timeouts; a dead firmware is not
    # waited for (one empty receive), and the error names the limit that applied.
    for timeout_s, limit in ((0.5, "2.5"), (0.1, "2")):
        hl = _bare(RecordingBus(), ScriptedFirmware(up=False), timeout_s=timeout_s)
        t0 = time.monotonic()
        with pytest.raises(HilError, match=rf"^no FwIdentity from the firmware within {limit} s of IDENTIFY"):
            hl.identify()
        assert time.monotonic() - t0 < 0.5


class _SilentFirmware(ScriptedFirmware):
    """Alive and silent; the test fails (not hangs) if the loop keeps asking whether it lives."""

    def alive(self) -> bool:
        self.boots += 1  # here: the questions asked
        assert self.boots <= 50, "the loop waits on past its limit"
        return True


def test_a_live_firmware_that_never_answers_identify_is_waited_for_up_to_the_limit_and_no_longer(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(identity, "IDENTIFY_TIMEOUT_S", 0.1)
    bus = RecordingBus()
    hl = _bare(bus, _SilentFirmware(), timeout_s=0.01)
    t0 = time.monotonic()
    with pytest.raises(HilError, match=r"^no FwIdentity from the firmware within 0.1 s of IDENTIFY"):
        hl.identify()
    assert 0.1 <= time.monotonic() - t0 < 1.0
    assert sum(bus.timeouts) <= 0.1 + 1e-6  # the receives' waits add up to the limit at most


# --------------------------------------------------------------------- the ODrive pre-roll ----


def _odrive() -> Any:
    df = load_design(REPO_ROOT / "design" / "odrive.toml")
    return fixed_point_design(scenario_design(df, scenario(SCEN)))


ODRIVE_FX = _odrive()


def _odrive_bus() -> RecordingBus:
    """A recording bus with the ODrive-profile firmware model on it (it answers what the port filter passes)."""
    nodes = (ODRIVE_FX.design.bus.left_node_id, ODRIVE_FX.design.bus.right_node_id)

    def passes(fid: int) -> bool:
        return odrive.port_receives(fid, extended=False, remote=False, nodes=nodes)

    return RecordingBus(echo=FirmwareModel(ODRIVE_FX, clock_can=True), passes=passes)


def test_the_pre_roll_is_every_whole_period_before_t0_each_advanced_to_its_end() -> None:
    bus = _odrive_bus()
    hl = _bare(bus, ScriptedFirmware(), fx=ODRIVE_FX)
    n = hl.pre_roll_steps
    assert n == round(loop_mod.PRE_ROLL_S / TS) and hl.rig is not None
    times: list[float] = []
    orig = bus.send
    bus.send = lambda fid, data: (times.append(hl.t_now), orig(fid, data))  # type: ignore[method-assign,func-returns-value,assignment]
    hl.pre_roll()
    np.testing.assert_allclose(bus.advanced, [(j + 1) * TS for j in range(-n, 0)], atol=1e-12)
    assert len(set(times)) == n and max(times) < 0 and min(times) == pytest.approx(-n * TS)
    assert hl.t_now == 0.0 and hl.n_mismatch == 0 and hl.actuator.changes == []
    assert hl.rx_ids == hl.rig.command_ids


def test_a_firmware_found_dead_in_the_pre_roll_is_reported_at_that_periods_negative_step() -> None:
    hl = _bare(RecordingBus(), ScriptedFirmware(up=False), fx=ODRIVE_FX, record=True)
    hl.pre_roll()
    n = hl.pre_roll_steps
    assert hl.n_mismatch == 1 and hl.fw_down
    assert hl.mismatches[0] == Mismatch(-n, "", f"firmware exited with status 3: (scripted) at step {-n}")


@pytest.mark.parametrize(("pre_roll_s", "periods"), [(0.4 * TS, 0), (TS, 1)])
def test_the_pre_roll_is_as_many_periods_as_round_off_pre_roll_s(pre_roll_s: float, periods: int,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    monkeypatch.setattr(loop_mod, "PRE_ROLL_S", pre_roll_s)
    bus = _odrive_bus()
    hl = _bare(bus, ScriptedFirmware(), fx=ODRIVE_FX)
    assert hl.pre_roll_steps == periods and hl.rig is not None
    hl.pre_roll()
    np.testing.assert_allclose(bus.advanced, [0.0] * periods, atol=1e-12)
    assert bus.filters == ([hl.rig.command_ids] if periods else [])  # none: nothing listened to, nothing sent
    assert hl.rx_ids == (hl.rig.command_ids if periods else ())
    assert (len(bus.sent) > 0) is (periods > 0)


# ------------------------------------------------------------------------------ the run ----


class _Bar:
    made: ClassVar[list[_Bar]] = []

    def __init__(self, **kw: object) -> None:
        self.kw = kw
        self.updates: list[object] = []
        self.closed = False
        _Bar.made.append(self)

    def update(self, n: object = 1) -> None:
        self.updates.append(n)

    def close(self) -> None:
        self.closed = True


def test_the_progress_bar_counts_steps_under_the_scenarios_name_and_is_cleared_at_the_end(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import tqdm

    _Bar.made = []
    monkeypatch.setattr(tqdm, "tqdm", _Bar)
    hl, _ = _model_run(progress=True)
    hl.run()
    assert len(_Bar.made) == 1
    bar = _Bar.made[0]
    assert bar.kw == {"total": hl.n, "unit": "step", "desc": f"hil {SCEN}", "leave": False}
    assert bar.updates == [1] * hl.steps and hl.steps == hl.n == 11 and bar.closed
    _Bar.made = []
    _model_run(progress=False)[0].run()
    assert _Bar.made == []  # no bar unless asked for


def test_the_references_in_force_are_recorded_per_step_in_the_position_and_heading_columns() -> None:
    base = scenario(SCEN)
    scen = dataclasses.replace(base, setpoints=Setpoints(((0.0, 0.3, -0.2), (0.02, 0.7, 0.4))))
    calls: list[tuple[HilLoop, int, float]] = []
    hl, _ = _model_run(scen=scen, on_step=lambda h, k, t: calls.append((h, k, t)))
    hl.run()
    assert hl.n_mismatch == 0 and hl.steps == 11
    refs = hl.refs[: hl.steps]
    want = np.zeros_like(refs)
    for k in range(hl.steps):
        pos, head = (0.3, -0.2) if k < 4 else (0.7, 0.4)
        want[k, 2] = round(pos / POSITION_REF_LSB_M) * POSITION_REF_LSB_M
        want[k, 4] = round(head / HEADING_REF_LSB_RAD) * HEADING_REF_LSB_RAD
    np.testing.assert_allclose(refs, want, rtol=0, atol=1e-12)
    assert abs(refs[0, 2] - 0.3) < POSITION_REF_LSB_M and abs(refs[-1, 4] - 0.4) < HEADING_REF_LSB_RAD
    assert calls == [(hl, k, k * TS) for k in range(hl.steps)]


TICK = 2.0**-10  # a fake perf_counter's step: exact in binary, so sums of ticks are exact


class _FakeTime:
    """The loop module's ``time``: perf_counter advances one tick per call; sleeps are recorded (then slept)."""

    def __init__(self, *, sleep_limit_s: float | None = None) -> None:
        self.calls = 0
        self.sleeps: list[float] = []
        self.sleep_limit_s = sleep_limit_s

    def perf_counter(self) -> float:
        self.calls += 1
        return self.calls * TICK

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        assert s is not None and s > 0, s
        assert self.sleep_limit_s is not None and s <= self.sleep_limit_s, f"a sleep of {s} s"
        time.sleep(s)

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


def test_the_timing_split_sums_each_part_over_the_steps_and_the_bus_excludes_the_oracle(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fake = _FakeTime()
    monkeypatch.setattr(loop_mod, "time", fake)
    hl, _ = _model_run(duration_s=0.05)
    exchanged: dict[int, float] = {}
    orig = hl.exchange

    def exchange(step: int) -> None:
        before = hl.timing[1]
        orig(step)
        exchanged[step] = hl.timing[1] - before

    hl.exchange = exchange  # type: ignore[method-assign]
    hl.run()
    steps = hl.steps
    assert steps == 11 and hl.n_mismatch == 0
    sensors, oracle, bus, plant_s = hl.timing
    # one tick between the readings around the sensor model, and around the plant step, in every step
    assert sensors == steps * TICK and plant_s == steps * TICK
    # the oracle's time (one tick per exchange: ENABLE's, each step's, DISABLE's) is not counted as bus time
    assert set(exchanged) == {-1, *range(steps), steps} and all(v == TICK for v in exchanged.values())
    assert oracle == (steps + 2) * TICK
    assert len(hl.latency) == steps and all(2 * TICK <= lat < 1000 * TICK for lat in hl.latency)
    assert bus == sum(hl.latency) - steps * TICK
    assert fake.sleeps == []  # lockstep never waits for the wall clock


def test_realtime_sends_set_k_at_t0_plus_k_periods_by_the_wall_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeTime(sleep_limit_s=TS + 1e-3)  # never more than the period left before the step's instant
    monkeypatch.setattr(loop_mod, "time", fake)
    hl, _ = _model_run(mode="realtime", duration_s=0.1)
    t0 = time.monotonic()
    hl.run()
    took = time.monotonic() - t0
    steps = hl.steps
    assert steps == 21 and hl.n_mismatch == 0
    # The model answers well within a period, so steps wait; how many depends on this machine's load (a
    # loaded one had 5 of 21): at least one, each within the period.
    assert len(fake.sleeps) >= 1
    assert hl.wall_s >= (steps - 1) * TS * 0.98 and 0 < hl.wall_s <= took
    assert len(hl.latency) + hl.misses == steps and all(0 < lat < 0.2 for lat in hl.latency)


def test_realtime_a_torque_later_than_one_period_is_a_deadline_miss() -> None:
    hl, _ = _model_run(mode="realtime", duration_s=0.05, timeout_s=0.3, reply_delay_s=2.5 * TS)
    hl.run()
    assert hl.steps == 11 and hl.misses >= 9 and len(hl.latency) == hl.steps - hl.misses


def _drop_and_alter(drop: set[int], alter: set[int]) -> Tamper:
    def tamper(step: int, outs: Frames) -> Frames:
        if step in drop:
            return [(f, d) for f, d in outs if f != TQ]
        if step in alter:
            out = []
            for f, d in outs:
                if f == TQ:
                    t = CODEC.decode_torque(d)
                    d = CODEC.encode_torque(t.counter, t.sensor_counter, t.torque_left_raw + 1, t.torque_right_raw,
                                            t.step)  # fmt: skip
                out.append((f, d))
            return out
        return outs

    return tamper


def test_lockstep_without_the_clock_a_missing_torque_is_a_recorded_timeout_and_a_deadline_miss() -> None:
    hl, _ = _model_run(_drop_and_alter({3, 6}, {8}), policy=Policy(record_errors=True), sim_clock=False,
                       timeout_s=0.1)  # fmt: skip
    hl.run()
    assert hl.steps == 11 and hl.misses == 2
    assert hl.mismatches[:2] == [
        Mismatch(3, "", "no TorqueCommand for step 3 (t = 0.015 s) within 0.1 s"),
        Mismatch(6, "", "no TorqueCommand for step 6 (t = 0.030 s) within 0.1 s"),
    ]
    assert [m.step for m in hl.mismatches[2:]] == [8] and hl.n_mismatch == 3  # the altered one, at its step
    assert len(hl.latency) == hl.steps - 2 and all(0 < lat < 0.1 for lat in hl.latency)


def test_a_fault_latched_mid_run_zeroes_the_recorded_s_from_its_step_on() -> None:
    # The sensor sets stop after step 4 (the clock goes on): the watchdog latches FAULT; s is recorded only in RUN.
    hl, _ = _model_run(duration_s=0.1)
    orig = hl._sensor_frames
    hl._sensor_frames = lambda k, t, raw: () if k >= 5 else orig(k, t, raw)
    modes: list[int] = []
    hl.on_step = lambda h, k, t: modes.append(int(h.model.mode))
    hl.run()
    assert hl.n_mismatch == 0 and hl.steps == 21
    fault = modes.index(proto.Mode.FAULT)
    assert 5 < fault < 21 and all(m == proto.Mode.RUN for m in modes[:fault])
    assert np.abs(hl.ss[1:fault]).min() > 0
    assert (hl.ss[fault : hl.steps] == 0).all()


def test_each_step_advances_simulated_time_to_the_periods_end_and_frames_released_in_it_reach_the_host() -> None:
    hl, _ = _model_run(duration_s=0.05)
    bus = hl.bus
    advanced: list[float] = []
    due: list[float | None] = []
    orig_advance = bus.advance
    bus.advance = lambda t: (advanced.append(t), orig_advance(t))[1]  # type: ignore[method-assign,func-returns-value,assignment]
    released = Frame(proto.FW_STATUS_ID, _status_frame(proto.Mode.FAULT, step_count=6), 0.0321)

    def inbound_due(t_s: float | None = None) -> list[Frame]:
        due.append(t_s)
        return [released] if len(due) == 7 else []  # (a delayed frame the fault layer releases in step 6)

    bus.inbound_due = inbound_due  # type: ignore[method-assign]
    hl.run()
    steps = hl.steps
    assert steps == 11
    np.testing.assert_allclose(advanced, [(k + 1) * TS for k in range(steps + 1)], atol=1e-12)  # DISABLE's last
    np.testing.assert_allclose(due, [(k + 1) * TS for k in range(steps)], atol=1e-12)  # type: ignore[arg-type]
    assert hl.fault_t_s == 0.0321  # the released status reached the host's monitor


def _ended_properly(hl: HilLoop, sent: list[tuple[int, bytes]], t0: float) -> None:
    assert _requests(sent)[-1] == proto.ModeRequest.DISABLE and hl.host_disabled
    assert hl.fw_exit is not None and hl.fw_exit.status == 0 and hl.exits == [hl.fw_exit]
    assert 0 < hl.wall_s < time.monotonic() - t0


def test_a_run_ended_by_its_policy_still_disables_the_firmware_and_reads_its_exit() -> None:
    hl, _ = _model_run(_drop_and_alter(set(), {3}), policy=Policy(record_errors=True, stop_on_mismatch=True),
                       duration_s=0.1)  # fmt: skip
    sent = _sends(hl.bus)
    t0 = time.monotonic()
    hl.run()
    assert hl.steps == 4 and hl.diverged_at == 3
    _ended_properly(hl, sent, t0)


def test_a_fall_ends_the_run_at_its_instant_and_the_run_still_ends_properly() -> None:
    hl, _ = _model_run(duration_s=0.1)
    sent = _sends(hl.bus)
    calls: list[int] = []

    def fall(segs: object) -> None:
        calls.append(1)
        if len(calls) == 5:  # the integration after step 4
            raise SimulationDiverged("tilt beyond pi/2")

    hl.loop.apply_segments = fall  # type: ignore[method-assign,assignment]
    t0 = time.monotonic()
    hl.run()
    assert hl.steps == 5 and hl.fell_t_s == 0.025
    _ended_properly(hl, sent, t0)


def test_the_plant_is_integrated_between_steps_only_never_after_the_last() -> None:
    hl, _ = _model_run(duration_s=0.05)
    n_int: list[object] = []
    orig = hl.loop.apply_segments
    hl.loop.apply_segments = lambda segs: (n_int.append(segs), orig(segs))[1]  # type: ignore[method-assign,func-returns-value,assignment]
    hl.run()
    assert hl.steps == hl.n == 11 and len(n_int) == hl.n - 1
    np.testing.assert_array_equal(hl.loop.x, hl.xs[hl.n - 1])  # the run ends on its last sampled state


def test_a_fall_instant_is_kept_to_the_nanosecond_of_simulated_time() -> None:
    # A design sampled at 300 Hz: a period with more decimals than nanoseconds.
    df = dataclasses.replace(load_design(), ts_s=1 / 300)
    fx = fixed_point_design(scenario_design(df, scenario(SCEN)))
    hl, _ = _model_run(duration_s=0.02, fx=fx)
    assert hl.ts == 1 / 300
    calls: list[int] = []

    def fall(segs: object) -> None:
        calls.append(1)
        if len(calls) == 1:
            raise SimulationDiverged("tilt beyond pi/2")

    hl.loop.apply_segments = fall  # type: ignore[method-assign,assignment]
    hl.run()
    assert hl.steps == 1 and hl.fell_t_s == 0.003333333


def test_a_run_that_raises_kills_its_firmware_as_asked_not_as_a_crash() -> None:
    hl, fw = _model_run(_drop_and_alter({3}, set()), report=True, policy=Policy(record_errors=False), timeout_s=0.1)
    with pytest.raises(HilError, match=r"^timeout: no \w+ for step 3 "):
        hl.run()
    assert not fw.alive() and len(hl.exits) == 1
    assert isinstance(hl.exits[0], ExitSummary) and hl.exits[0].status == -9
    assert hl.report is not None and hl.report.firmware_crashes == 0
