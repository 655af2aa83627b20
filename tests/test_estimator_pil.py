"""The estimator and f32q.h cross-compiled for Cortex-M4 under QEMU: bit for bit against their twins."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from twmr.control.designfile import REPO_ROOT

pytestmark = pytest.mark.arm


def test_estimator_and_f32q_on_the_emulated_cortex_m4_equal_their_twins() -> None:
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not installed (hil/arm/install.sh)")
    res = subprocess.run(
        [sys.executable, str(REPO_ROOT / "bench" / "bench_estimator_pil.py")],
        capture_output=True, text=True, timeout=900, check=False, cwd=REPO_ROOT,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "vs twin: 0 mismatches" in res.stdout and "vs twmr.fixedpoint.f32q: 0 mismatches" in res.stdout
    print(res.stdout)
