"""The generated oismc_config.c refuses to compile with an oismc_config.h of another design (the design tag)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.codegen import CONFIG_HEADER, CONFIG_SOURCE, generate

CORE = Path(__file__).resolve().parents[1] / "firmware" / "core"


def _write(d: Path, files: dict[str, bytes]) -> Path:
    d.mkdir()
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


def _compile(src: Path, header_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["gcc", "-std=c11", "-c", "-o", "/dev/null", f"-I{header_dir}", f"-I{CORE}", str(src)],
                          capture_output=True, text=True, check=False)  # fmt: skip


@pytest.mark.requires_cc
def test_the_config_table_compiles_only_with_its_own_header(tmp_path: Path) -> None:
    df = load_design()
    mine = _write(tmp_path / "mine", generate(df))
    other = _write(tmp_path / "other", generate(df.with_(nominal="place")))
    assert _compile(mine / CONFIG_SOURCE, mine).returncode == 0
    r = _compile(mine / CONFIG_SOURCE, other)
    assert r.returncode != 0 and "another design" in r.stderr
    assert (mine / CONFIG_HEADER).read_bytes() != (other / CONFIG_HEADER).read_bytes()
