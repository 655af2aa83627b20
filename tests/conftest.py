"""Shared pytest set-up: seeded randomness with the seed printed on failure."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

SEED = int(os.environ.get("TWMR_TEST_SEED", "20261214"))


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A numpy Generator seeded from TWMR_TEST_SEED (default fixed); the seed is shown on failure."""
    request.node.user_properties.append(("seed", SEED))
    return np.random.default_rng(SEED)


#: Set to the reason (e.g. TWMR_NO_CC="a docs-only runner without gcc") to let ``requires_cc`` tests skip.
NO_CC_ENV = "TWMR_NO_CC"


def c_compiler() -> str | None:
    """The host C compiler the C-vs-Python suites build with (gcc, else cc), or None."""
    return shutil.which("gcc") or shutil.which("cc")


def pytest_runtest_setup(item: pytest.Item) -> None:
    """``requires_cc``: without a C compiler the test errors (the C-vs-twin proofs must not vanish quietly).

    Only a run that says it has no compiler, with the reason in TWMR_NO_CC, skips them instead.
    """
    if item.get_closest_marker("requires_cc") is None or c_compiler() is not None:
        return
    reason = os.environ.get(NO_CC_ENV, "").strip()
    if reason:
        pytest.skip(f"no C compiler, and {NO_CC_ENV} says why: {reason}")
    pytest.fail(
        f"this test needs a C compiler (gcc or cc on PATH: apt-get install gcc); a run without one must say so "
        f"with {NO_CC_ENV}=<reason>",
        pytrace=False,
    )


def _required_markers() -> set[str]:
    """Markers whose tests must not be skipped (CI sets TWMR_REQUIRE_MARKERS=vcan,arm,...)."""
    return {m.strip() for m in os.environ.get("TWMR_REQUIRE_MARKERS", "").split(",") if m.strip()}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    """Turn the skip of a required (core) suite into a failure, so CI cannot pass by skipping it."""
    outcome = yield
    report = outcome.get_result()
    if call.excinfo is not None and "rng" in getattr(item, "fixturenames", ()):
        report.sections.append((f"Captured seed {call.when}", f"TWMR_TEST_SEED={SEED}"))
    required = _required_markers() & {m.name for m in item.iter_markers()}
    if report.skipped and required:
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.longrepr = f"core suite {sorted(required)} was skipped ({reason}); TWMR_REQUIRE_MARKERS forbids that"


#: The vcan channel of the vcan suites (tests/test_*vcan*.py).
VCAN_CHANNEL = os.environ.get("TWMR_VCAN", "vcan0")


@pytest.fixture(scope="module")
def vcan_firmware() -> None:
    """Skip (with the reason) unless VCAN_CHANNEL is up; build the Linux firmware and its sanitizer twin if missing."""
    import subprocess

    from twmr.hil import vm as vm
    from twmr.hil.loop import DEFAULT_FIRMWARE

    if not vm.host_has_can():
        pytest.skip("this kernel has no CAN support (run inside hil/vm/run-in-guest.sh)")
    if not vm.vcan_up(VCAN_CHANNEL):
        pytest.skip(f"{VCAN_CHANNEL} is not up: {'; '.join(vm.vcan_setup_commands(VCAN_CHANNEL))}")
    if not (DEFAULT_FIRMWARE.exists() and DEFAULT_FIRMWARE.with_name("twmr-fw-linux-asan").exists()):
        subprocess.run(["make", "-C", str(DEFAULT_FIRMWARE.parents[1] / "firmware")], check=True)


# The default design's fixed-point form and the default core compiled for in-process use; a test module that
# needs another design (word16, the ODrive profile) defines its own fixture of the same name.
@pytest.fixture(scope="module")
def fx():  # type: ignore[no-untyped-def]
    from twmr.control.designfile import load_design
    from twmr.fixedpoint.formats import fixed_point_design

    return fixed_point_design(load_design())


@pytest.fixture(scope="module")
def library():  # type: ignore[no-untyped-def]
    from twmr.target import inproc

    return inproc.build()

