"""`twmr codegen`: byte-identical output, design header and hash, --check on the committed tree, refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from twmr.cli import main
from twmr.control.designfile import DesignFile, load_design
from twmr.fixedpoint import codegen as codegen


def test_generation_is_byte_identical_for_the_same_design() -> None:
    a = codegen.generate(load_design())
    b = codegen.generate(load_design())
    assert a == b
    assert set(a) == {"oismc_config.h", "oismc_config.c"}


def test_header_carries_the_design_values_and_their_sha256() -> None:
    df = load_design()
    h = codegen.generate(df)["oismc_config.h"].decode()
    assert f'#define OISMC_DESIGN_SHA256 "{df.sha256()}"' in h
    assert "design file: design/default.toml" in h
    assert "eta = 0.2, k = 3, delta = 0.005, smoothing = relay" in h
    assert "torque limit: 60 N*m = 15360 raw" in h
    assert "#define OISMC_WORD_BITS 32" in h and "#define OISMC_TS_US 5000" in h


def test_a_different_design_changes_hash_and_output() -> None:
    a = codegen.generate(DesignFile())
    b = codegen.generate(DesignFile(eta=0.25))
    assert a["oismc_config.h"] != b["oismc_config.h"] and a["oismc_config.c"] != b["oismc_config.c"]


def test_no_floating_point_or_libm_in_the_generated_and_core_c() -> None:
    texts = [
        p.read_text() for p in (codegen.GENERATED_DIR / "oismc_config.c", codegen.REPO_ROOT / "firmware/core/oismc.c")
    ]
    texts.append(codegen.generate(load_design())["oismc_config.h"].decode().split("*/", 1)[1])
    for text in texts:
        code = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith(("*", "/*")))
        for token in ("float", "double", "math.h", "sqrt(", "malloc"):
            assert token not in code


def test_check_passes_on_the_committed_tree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["codegen", "--check"]) == 0
    assert "match design/default.toml" in capsys.readouterr().out


def test_check_fails_naming_a_modified_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "gen"
    shutil.copytree(codegen.GENERATED_DIR, out)
    cfile = out / "oismc_config.c"
    cfile.write_bytes(cfile.read_bytes().replace(b"1342177", b"1342178"))
    (out / "twmr_e2e.h").unlink(missing_ok=True)
    assert main(["codegen", "--check", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "oismc_config.c" in err and "oismc_config.h" not in err
    if "twmr_e2e.h" in codegen.protocol_sources()[0]:
        assert "twmr_e2e.h" in err


def test_codegen_writes_every_file_including_the_dbc_c(tmp_path: Path) -> None:
    assert main(["codegen", "--out", str(tmp_path)]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"oismc_config.h", "oismc_config.c"} <= names
    proto, note = codegen.protocol_sources()
    assert set(proto) <= names
    assert note is None or "skipped" in note
    assert main(["codegen", "--check", "--out", str(tmp_path)]) == 0


def test_an_unimplementable_design_is_refused_with_the_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[sampling]\nts_s = 0.03\n")
    assert main(["codegen", "--design", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "Ts = 30 ms is outside the supported 1-20 ms" in capsys.readouterr().err
    bad.write_text("[actuator]\ntorque_limit = 60\n")
    assert main(["codegen", "--design", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key actuator.torque_limit" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_16_bit_variant_generates_16_bit_tables() -> None:
    h = codegen.generate(load_design("design/word16.toml"))["oismc_config.h"].decode()
    assert "#define OISMC_WORD_BITS 16" in h
