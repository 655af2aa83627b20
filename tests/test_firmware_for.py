"""``twmr.hil.loop.firmware_for``: the firmware a HIL run starts is built from today's core sources."""

from __future__ import annotations

import os

import pytest

from twmr.control.designfile import load_design
from twmr.hil.loop import REPO_ROOT, firmware_for, scenario_design
from twmr.sim.scenarios import scenario

pytestmark = pytest.mark.requires_cc


def test_a_firmware_older_than_a_core_source_is_rebuilt() -> None:
    # The old check compared the executable with the design's generated config only: after a change to
    # fw.c (a pull, an edit) HIL runs started the previous build and the oracle of today's sources
    # reported its frames as mismatches (found by bench_hil's faulted run).
    exe = firmware_for(scenario_design(load_design(), scenario("case3-matched")))
    config = max(f.stat().st_mtime for f in (REPO_ROOT / "firmware" / "generated").iterdir())
    source = REPO_ROOT / "firmware" / "core" / "fw.c"
    os.utime(exe, (config + 1, config + 1))  # newer than the design's config ...
    os.utime(source, (config + 2, config + 2))  # ... older than a core source (both in the past)
    assert firmware_for(scenario_design(load_design(), scenario("case3-matched"))) == exe
    assert exe.stat().st_mtime > config + 2


def test_an_up_to_date_firmware_is_left_alone() -> None:
    exe = firmware_for(scenario_design(load_design(), scenario("case3-matched")))
    before = exe.stat().st_mtime_ns
    firmware_for(scenario_design(load_design(), scenario("case3-matched")))
    assert exe.stat().st_mtime_ns == before
