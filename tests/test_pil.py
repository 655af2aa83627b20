"""Processor-in-the-loop: the controller cross-compiled for Cortex-M4 under QEMU mps2-an386 agrees with the twin.

Needs gcc-arm-none-eabi and qemu-system-arm (hil/arm/install.sh); marked
``arm`` so CI fails if the suite is skipped (TWMR_REQUIRE_MARKERS).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from twmr.cli import main
from twmr.control.designfile import load_design
from twmr.errors import ToolMissing
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.twin import step_batch
from twmr.target import pil as pil
from twmr.target import verify as verify

pytestmark = [
    pytest.mark.arm,
    pytest.mark.skipif(
        shutil.which("arm-none-eabi-gcc") is None or shutil.which("qemu-system-arm") is None,
        reason="gcc-arm-none-eabi and qemu-system-arm are required (hil/arm/install.sh)",
    ),
]


@pytest.fixture(scope="module")
def default() -> tuple[object, object]:
    """The committed design's fixed-point constants and its PIL image (built once)."""
    df = load_design()
    fx = fixed_point_design(df)
    elf = pil.build_image(verify.config_dir(df))
    return fx, elf


def test_target_matches_twin_on_edges_and_random_vectors(default: tuple, rng: np.random.Generator) -> None:
    fx, elf = default
    cfg = fx.config
    vec = np.concatenate([verify.edge_vectors(cfg), verify.random_vectors(rng, 5000, cfg.word_bits)])
    run = pil.run_qemu(elf, vec)
    bad, examples = verify.compare("pil", run.results, step_batch(cfg, vec))
    assert bad == 0, examples[:5]
    assert run.instructions_per_tick == pytest.approx(40.0)  # 25 MHz SysTick at 1 ns per instruction


def test_target_matches_twin_along_a_closed_loop(default: tuple) -> None:
    fx, elf = default
    vec, twin_results, err = pil.closed_loop_vectors(fx, "case1-mixed")
    assert err is None
    run = pil.run_qemu(elf, vec, repeat=2)
    bad, examples = verify.compare("case1-mixed", run.results, twin_results)
    assert bad == 0, examples[:5]
    assert run.counts is not None and run.counts.shape == (vec.shape[0],)
    # Every step costs about the same (the core has no data-dependent loops); the mean lies within the samples.
    assert run.counts.min() - 40 <= run.instructions_per_step <= run.counts.max() + 40


def test_a_wrong_answer_would_be_caught(default: tuple, rng: np.random.Generator) -> None:
    """The comparison is not vacuous: one flipped twin word is one mismatch."""
    fx, elf = default
    vec = verify.random_vectors(rng, 64, fx.config.word_bits)
    run = pil.run_qemu(elf, vec)
    expected = step_batch(fx.config, vec)
    expected[10, 0] ^= 1
    bad, examples = verify.compare("pil", run.results, expected)
    assert bad == 1
    assert examples[0].index == 10 and examples[0].word == "torque_raw[0]"


def test_instruction_count_is_deterministic(default: tuple, rng: np.random.Generator) -> None:
    fx, elf = default
    vec = verify.random_vectors(rng, 300, fx.config.word_bits)
    a = pil.run_qemu(elf, vec)
    b = pil.run_qemu(elf, vec)
    assert a.instructions_per_step == b.instructions_per_step
    assert 100 < a.instructions_per_step < 5000


def test_empty_vector_file_runs(default: tuple) -> None:
    _fx, elf = default
    run = pil.run_qemu(elf, np.empty((0, pil.IN_WORDS), dtype=np.int64))
    assert run.results.shape == (0, pil.OUT_WORDS)


def test_twmr_pil_json_reports_zero_mismatches_and_counts(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["pil", "--vectors", "2000", "--scenario", "case1-tilt-position", "--repeat", "1", "--no-host-count",
               "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert doc["mismatches"] == 0
    assert doc["vectors"] > 2000 and doc["steps"] > 0
    ins = doc["instructions"]
    assert ins["per_step_mean"] > 0 and ins["per_step_max"] >= ins["per_step_mean"] - 40
    assert ins["target"] == 800


def test_over_the_instruction_limit_fails(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["pil", "--vectors", "100", "--no-scenarios", "--no-host-count", "--max-instructions", "10"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "mismatches: 0" in out


def test_missing_cross_compiler_names_the_package(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(ToolMissing, match="install package gcc-arm-none-eabi"):
        pil.check_tools()


def test_pil_of_an_odrive_design_runs_its_estimator_on_the_m4_bit_exact_under_budget() -> None:
    df = load_design("design/odrive.toml")
    rep = pil.pil(df, vectors=200, scenarios=(), repeat=0, host_count=False)
    est = rep["estimator"]
    assert isinstance(est, dict)
    assert est["records"] > 3000 and est["mismatches"] == 0 and rep["mismatches"] == 0
    assert 100 < est["instructions_per_step"] < pil.ESTIMATOR_TARGET_INSTRUCTIONS and est["met"]
    assert "estimator" not in pil.pil(load_design(), vectors=50, scenarios=(), repeat=0, host_count=False)
