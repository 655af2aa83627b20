"""The split HIL run (``twmr hil --vm bus``): the loop here, vcan0 and the firmware in the guest.

Boots the guest once (marker ``vm``; ``make test-host`` requires it) and runs through it what the loop
runs anywhere: a plain lockstep run where every firmware frame matches the oracle and the result equals
the sampled simulation's, and a faulted run with a firmware restart, whose fault layer opens a second
client on the guest's bus. Then the command itself, with its outputs written here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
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


def test_a_faulted_split_run_with_a_restart_is_handled_safely(guest: BusGuest) -> None:
    res = run_hil(SCEN, bus_server=guest, duration_s=1.5, faults="dup=0.02,corrupt=0.01,restart@0.5s+100ms",
                  seed=3, on_fault="continue")  # fmt: skip
    rep = res.faults
    assert rep is not None
    assert rep["false_accepts"] == 0 and rep["frame_mismatches"] == 0, rep
    assert rep["restarts"] == [0.5] and rep["restarts_detected"] and rep["balance_held"], rep


def test_the_command_runs_split_and_writes_its_outputs_here(tmp_path: Path) -> None:
    csv = tmp_path / "run.csv"
    cmd = [sys.executable, "-m", "twmr.cli", "hil", SCEN, "--vm", "bus", "--duration", "0.5", "--csv", str(csv),
           "--json"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(REPO / "host")})  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["mismatches"] == 0 and out["steps"] == 101 and out["interface"] == "socketcand"
    assert "booting the vcan guest for the bus and the firmware" in r.stderr
    assert csv.is_file() and len(csv.read_text().splitlines()) == 2 + 101  # a comment line, the header, a row a step
