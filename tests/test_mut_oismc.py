"""oismc.c refuses to build on generated shifts outside what its rounding narrowings can do (its _Static_asserts).

Every narrowing adds 2^(n-1) and shifts by n: n = 0 is a negative shift, and n past the accumulator's
bits - 2 leaves no room for the rounding bias. The generator never writes such a shift, so only this test
sees the guard: it compiles oismc.c against the committed oismc_config.h with one shift changed.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from twmr.target import build as fwbuild

pytestmark = pytest.mark.requires_cc

CONFIG_H = fwbuild.GENERATED_DIR / "oismc_config.h"
OISMC_C = fwbuild.REPO_ROOT / "firmware" / "core" / "oismc.c"
INPUT_SHIFTS = tuple(f"OISMC_SHIFT_IN{i}" for i in range(6))
CORE_SHIFTS = ("OISMC_SHIFT_UE", "OISMC_SHIFT_S", "OISMC_SHIFT_US", "OISMC_SHIFT_T", "OISMC_SHIFT_P")
WORD_BITS = int(re.search(r"#define OISMC_WORD_BITS (\d+)", CONFIG_H.read_text())[1])  # type: ignore[index]
TOP = {**{n: 62 for n in INPUT_SHIFTS}, **{n: 2 * WORD_BITS - 2 for n in CORE_SHIFTS}}  # the int64 input stage


def compile_with(tmp_path: Path, name: str, value: int) -> subprocess.CompletedProcess[str]:
    text, n = re.subn(rf"^#define {name} \d+$", f"#define {name} {value}", CONFIG_H.read_text(), flags=re.M)
    assert n == 1, name
    cfg = tmp_path / f"{name}-{value}"
    cfg.mkdir()
    (cfg / "oismc_config.h").write_text(text)
    cmd = ["gcc", *fwbuild.warn_flags(), *fwbuild.include_flags(cfg), "-fsyntax-only", str(OISMC_C)]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def test_the_committed_shifts_are_inside_the_range_the_guard_checks() -> None:
    text = CONFIG_H.read_text()
    for name, top in TOP.items():
        value = int(re.search(rf"^#define {name} (\d+)$", text, flags=re.M)[1])  # type: ignore[index]
        assert 1 <= value <= top, name


@pytest.mark.parametrize("name", [*INPUT_SHIFTS, *CORE_SHIFTS])
def test_a_shift_is_accepted_from_1_to_the_top_and_refused_past_either_end(tmp_path: Path, name: str) -> None:
    group = "input-stage" if name in INPUT_SHIFTS else "core"
    for ok in (1, TOP[name]):
        r = compile_with(tmp_path, name, ok)
        assert r.returncode == 0, (name, ok, r.stderr[-1500:])
    for bad in (0, TOP[name] + 1):
        r = compile_with(tmp_path, name, bad)
        assert r.returncode != 0, (name, bad)
        assert f"{group} shifts out of range" in r.stderr, (name, bad, r.stderr[-1500:])
