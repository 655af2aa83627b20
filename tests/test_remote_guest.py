"""The split HIL run (``twmr hil --vm bus``): the loop here, vcan0 and the firmware in the guest.

Boots the guest once (marker ``vm``; ``make test-host`` requires it) and runs through it what the loop
runs anywhere: a plain lockstep run where every firmware frame matches the oracle and the result equals
the sampled simulation's, and a faulted run with a firmware restart, whose fault layer opens a second
client on the guest's bus. Then the command itself (``--vm bus``, what auto picks here), on the same guest, with its
outputs written here.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil import vm as vm
from twmr.hil.loop import run_hil, scenario_design
from twmr.hil.remote import BusGuest
from twmr.mirror.twin import TwinController
from twmr.sim.plant import plant
from twmr.sim.sampled import simulate_sampled
from twmr.sim.scenarios import scenario

REPO = Path(__file__).resolve().parents[1]
SCEN = "case3-matched"

pytestmark = [pytest.mark.vm, pytest.mark.slow]


@pytest.fixture(scope="module")
def guest() -> Iterator[BusGuest]:
    try:
        vm.ensure_installed()
    except vm.VmError as e:
        pytest.fail(f"cannot set up the guest VM: {e}")
    with BusGuest.boot(progress=False) as g:
        yield g


def test_a_split_run_matches_every_frame_and_the_sampled_simulation(guest: BusGuest, tmp_path: Path) -> None:
    log = tmp_path / "split.log"
    res = run_hil(SCEN, bus_server=guest, duration_s=1.0, log_path=log)
    assert res.mismatches == 0, res.mismatch_examples
    assert res.steps == 201 and res.interface == "socketcand" and "(in the vcan guest)" in res.firmware
    assert res.final_status["mode"] == 0  # IDLE after DISABLE
    fx = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
    ref = simulate_sampled(plant(fx.design.plant), scenario(SCEN), TwinController(fx), res.ts_s, duration_s=1.0)
    np.testing.assert_array_equal(res.sim.x, ref.x)
    from twmr.hil.replay import replay

    assert replay(log).mismatches == 0


def test_the_bus_connections_greet_every_client_and_the_forgers_frames_reach_the_loop(guest: BusGuest) -> None:
    # Each connection is a virtio-serial port whose host end takes one client at a time: a client that leaves
    # frees it for the next (greeted again, its CAN socket a new one). The loop's connection hears the forger's
    # frames; the forger's is given none (it only sends); neither hears its own.
    import can

    def bus(i: int) -> can.BusABC:
        return can.Bus(interface="socketcand", channel="vcan0", **guest.bus_options(i))

    for round_ in range(2):  # the second time round: both ports after their first client left
        if round_:
            # Known limit (issue 10's note): a reconnect so quick that the guest never sees the port without a host
            # (virtio-serial's close and open in one batch) is taken for the old client, not greeted, and hangs.
            time.sleep(0.2)
        loop, forger = bus(0), bus(1)
        try:
            forger.send(can.Message(arbitration_id=0x12345678, data=b"\x01\x02", is_extended_id=True))
            m = loop.recv(5.0)
            assert m is not None and m.is_extended_id and (m.arbitration_id, bytes(m.data)) == (0x12345678, b"\x01\x02")
            loop.send(can.Message(arbitration_id=0x321, data=b"", is_extended_id=False))
            forger.send(can.Message(arbitration_id=0x322, data=b"\x07", is_extended_id=False))  # after 0x321
            m = loop.recv(5.0)
            assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x322, b"\x07")  # not its own 0x321
            assert forger.recv(0.3) is None and loop.recv(0.2) is None
        finally:
            loop.shutdown()
            forger.shutdown()


def test_a_faulted_split_run_with_a_restart_is_handled_safely(guest: BusGuest) -> None:
    res = run_hil(SCEN, bus_server=guest, duration_s=1.5, faults="dup=0.02,corrupt=0.01,restart@0.5s+100ms",
                  seed=3, on_fault="continue")  # fmt: skip
    rep = res.faults
    assert rep is not None
    assert rep["false_accepts"] == 0 and rep["frame_mismatches"] == 0, rep
    assert rep["restarts"] == [0.5] and rep["restarts_detected"] and rep["balance_held"], rep


def test_the_command_runs_split_and_writes_its_outputs_here(guest: BusGuest, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    # The command split (what auto picks on a kernel without CAN), on the module's guest: a second boot costs a minute.
    from twmr import cli
    from twmr.commands import hil as hil_cmd

    class Borrowed:
        def __enter__(self) -> BusGuest:
            return guest

        def __exit__(self, *exc: object) -> None:
            pass  # the module's fixture stops it

    monkeypatch.setattr(hil_cmd.BusGuest, "boot", lambda *a, **kw: Borrowed())
    csv = tmp_path / "run.csv"
    argv = ["hil", SCEN, "--vm", "bus", "--duration", "0.5", "--csv", str(csv), "--json"]
    monkeypatch.setattr(sys, "argv", ["twmr", *argv])
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mismatches"] == 0 and out["steps"] == 101 and out["interface"] == "socketcand"
    assert "(in the vcan guest)" in out["firmware"]
    assert csv.is_file() and len(csv.read_text().splitlines()) == 2 + 101  # a comment line, the header, a row a step
