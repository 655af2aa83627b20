"""The one HIL loop on the in-process C core (twmr.hil.inprocfw): closed loop, faults, freshness, the limit rungs.

No kernel CAN: the compiled core sits on an in-memory python-can wire, so the
same lockstep loop, fault layer and oracle run at host speed. A frame the C
core sends that the model (twmr.mirror.fwmodel) did not predict is a mismatch,
so every faulted run here also checks the C freshness rule against its mirror.
"""

from __future__ import annotations

import numpy as np

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil import campaign as campaign
from twmr.hil.inprocfw import INTERFACE, InProcessEndpoint
from twmr.hil.loop import run_hil, scenario_design
from twmr.mirror.fwconst import SIGNAL_MAX_AGE
from twmr.mirror.fwmodel import FirmwareModel
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import scenario
from twmr.sim.sensors import RawInput
from twmr.wire import protocol as proto_mod

SCEN = "case3-matched"


def _run(duration_s: float, **kw):  # type: ignore[no-untyped-def]
    fw = InProcessEndpoint()
    try:
        return run_hil(SCEN, interface=INTERFACE, channel=fw.channel, firmware=fw, duration_s=duration_s,
                       timeout_s=1.0, **kw)  # fmt: skip
    finally:
        fw.close()


def test_a_plain_run_on_the_in_process_core_is_the_twin_in_the_loop() -> None:
    res = _run(0.5)
    assert res.mismatches == 0 and res.steps == 101 and res.fell_t_s is None
    fx = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
    ref = simulate_sampled(plant("table-5.1"), scenario(SCEN), TwinController(fx), 0.005, duration_s=0.5)
    np.testing.assert_array_equal(res.x, ref.x)


def test_four_lost_sets_in_a_row_still_latch_the_watchdog_at_20_ms() -> None:
    # Freshness must not weaken the watchdog: a burst of every sensor frame is N missed periods.
    res = _run(1.0, faults="burst=20ms@0.5s", seed=1)
    f = res.faults
    assert f["fault_code"] == "WATCHDOG" and f["time_to_fault_s"] == 0.02
    assert res.mismatches == 0 and f["false_accepts"] == 0


def test_a_lost_imu_frame_costs_no_period_and_n_more_still_latch() -> None:
    # 3 Imu frames in a row lost, then the WheelLeft of the next period: under the strict rule 4 missed
    # periods in a row (WATCHDOG); with PROTO_SIGNAL_MAX_AGE = 1 the first and the last of those sets
    # complete with a value one period old, 2 periods are held.
    assert SIGNAL_MAX_AGE == 1
    res = _run(1.0, faults="burst[imu]=3@0.5s,burst[wheel_left]=1@0.515s", seed=1)
    assert res.faults["injector"]["dropped"] == 4
    assert res.faults["fault_code"] is None and res.faults["balance_held"] and res.mismatches == 0
    # One more: 4 periods without a fresh-enough Imu, the watchdog latches one period after the strict rule.
    res = _run(1.0, faults="burst[imu]=5@0.5s", seed=1)
    assert res.faults["fault_code"] == "WATCHDOG" and res.faults["time_to_fault_s"] == 0.025
    assert res.mismatches == 0


def test_the_guests_failing_seed_of_2_percent_on_every_kind_now_balances() -> None:
    # docs/faults.md: drop[all]=0.02, seed 3 latched WATCHDOG at t = 9.66 s in the guest (protocol 2 without
    # freshness), after an Imu or WheelLeft frame was lost in 4 periods in a row; the same run in-process
    # latched at the same instant before the rule (measured), and balances with it.
    res = _run(10.0, faults="drop[all]=0.02@1ms-", seed=3)
    assert res.mismatches == 0 and res.faults["false_accepts"] == 0
    assert res.faults["balance_held"], res.faults


def test_the_model_completes_a_set_with_a_value_one_period_old_only() -> None:
    fx = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
    m = FirmwareModel(fx, clock_can=False)
    codec = proto_mod.protocol()
    raw = simulate_sampled(plant("table-5.1"), scenario(SCEN), TwinController(fx), 0.005, duration_s=0.05).raw
    frames = [codec.encode_input(k % 15, RawInput(*map(int, raw[k]))) for k in range(4)]
    for fid, data in zip(proto_mod.SENSOR_IDS, frames[0], strict=True):
        m.on_frame(fid, data)
    assert m.steps_done == 1
    m.on_frame(proto_mod.WHEEL_LEFT_ID, frames[1][1])
    m.on_frame(proto_mod.WHEEL_RIGHT_ID, frames[1][2])  # Imu 1 lost: Imu 0 is one set old
    assert m.steps_done == 2 and m.stale_sets == 1
    m.on_frame(proto_mod.WHEEL_LEFT_ID, frames[2][1])
    m.on_frame(proto_mod.WHEEL_RIGHT_ID, frames[2][2])  # Imu 0 is two sets old now
    assert m.steps_done == 2
    m.on_tick()
    m.on_tick()  # two periods of the firmware's own clock: the WheelLeft of set 2 is too old by time
    m.on_frame(proto_mod.IMU_ID, frames[3][0])
    m.on_frame(proto_mod.WHEEL_RIGHT_ID, frames[3][2])
    assert m.steps_done == 2


def test_a_limit_rung_in_process_reports_its_runs() -> None:
    row = campaign.run_cell("drop rate", "2 %", campaign.drop_limit_spec(0.02), SCEN, seed=1, duration_s=1.0,
                            target="inproc").row()  # fmt: skip
    assert row["balance_held"] and row["false_accepts"] == 0 and row["mismatches"] == 0 and row["steps"] == 201
    assert row["injected"] > 0 and campaign.cell_failure(row) is None
