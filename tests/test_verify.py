"""Back-to-back: the generated C (gcc, -Werror, and under UBSan/ASan) against the twin, bit for bit."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from twmr.cli import main
from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.twin import step_batch
from twmr.target.verify import (
    CFLAGS,
    build_harness,
    compare,
    config_dir,
    edge_vectors,
    random_vectors,
    run_harness,
    run_isqrt,
    scenario_run,
    trajectory_vectors,
    verify,
)

#: The C-vs-twin suite: a missing gcc errors (conftest), it never skips quietly.
pytestmark = pytest.mark.requires_cc
DESIGNS = {"w32": "design/default.toml", "w16": "design/word16.toml"}


@pytest.fixture(scope="module", params=list(DESIGNS))
def variant(request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    df = load_design(DESIGNS[request.param])
    fx = fixed_point_design(df)
    return fx, config_dir(df)


def test_harness_builds_warning_free_with_werror(variant, tmp_path) -> None:  # type: ignore[no-untyped-def]
    _, cdir = variant
    assert {"-std=c11", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-pedantic"} <= set(CFLAGS)
    exe = build_harness(cdir, build_root=tmp_path)  # a fresh compile, not the cache
    assert exe.exists() and tmp_path in exe.parents
    assert build_harness(cdir, sanitize=True, build_root=tmp_path).exists()


def test_c_and_twin_agree_on_edges_and_random_vectors(variant, rng: np.random.Generator) -> None:  # type: ignore[no-untyped-def]
    fx, cdir = variant
    vec = np.concatenate([edge_vectors(fx.config), random_vectors(rng, 50_000, fx.word_bits)])
    n_bad, examples = compare("t", run_harness(build_harness(cdir), vec), step_batch(fx.config, vec))
    assert n_bad == 0, examples


def test_c_under_ubsan_and_asan_agrees_on_the_edge_table(variant, rng: np.random.Generator) -> None:  # type: ignore[no-untyped-def]
    fx, cdir = variant
    exe = build_harness(cdir, sanitize=True)
    vec = np.concatenate([edge_vectors(fx.config), random_vectors(rng, 5_000, fx.word_bits)])
    n_bad, examples = compare("t", run_harness(exe, vec), step_batch(fx.config, vec))
    assert n_bad == 0, examples


def test_c_isqrt_is_exhaustively_exact_near_zero_and_at_the_top(variant) -> None:  # type: ignore[no-untyped-def]
    _, cdir = variant
    exe = build_harness(cdir)
    for lo, hi in ((0, 1 << 22), ((1 << 32) - (1 << 22), 1 << 32)):
        res = subprocess.run([str(exe), "isqrt-check", str(lo), str(hi)], capture_output=True, text=True, check=False)
        assert res.returncode == 0 and "0 failures" in res.stdout, res.stdout


@pytest.mark.slow
def test_c_isqrt_is_exact_over_the_whole_relay_domain() -> None:
    """Every q <= 2^29 (the relay's b0^2 + b1^2 with b <= 2^14): about 6 s of CPU."""
    exe = build_harness(config_dir(load_design()))
    res = subprocess.run(
        [str(exe), "isqrt-check", "0", str((1 << 29) + 1)], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0 and "0 failures" in res.stdout, res.stdout


def test_c_isqrt_is_exact_at_every_square_boundary(variant) -> None:  # type: ignore[no-untyped-def]
    _, cdir = variant
    k = np.arange(0, 65536, dtype=np.int64)
    q = np.concatenate([np.arange(0, 5000), (k[:, None] ** 2 + np.array([-1, 0, 1])).ravel(), [2**32 - 1]])
    q = q[(q >= 0) & (q < 2**32)]
    r = run_isqrt(build_harness(cdir, sanitize=True), q)
    np.testing.assert_array_equal(r, [math.isqrt(int(v)) for v in q])


def test_a_closed_loop_trajectory_is_bit_exact(variant) -> None:  # type: ignore[no-untyped-def]
    fx, cdir = variant
    twin, row = scenario_run(fx, "case1-rates")
    tv = trajectory_vectors(twin)
    assert tv.shape[0] == row["steps"] == 2001
    n_bad, examples = compare("t", run_harness(build_harness(cdir), tv), step_batch(fx.config, tv))
    assert n_bad == 0, examples
    assert row["iae_total_rel_diff"] < 0.02


def test_a_perturbed_coefficient_is_caught(variant, rng: np.random.Generator) -> None:  # type: ignore[no-untyped-def]
    fx, cdir = variant
    from dataclasses import replace

    wrong = replace(fx.config, delta_raw=fx.config.delta_raw + 1)
    vec = random_vectors(rng, 2000, fx.word_bits)
    n_bad, examples = compare("t", run_harness(build_harness(cdir), vec), step_batch(wrong, vec))
    assert n_bad > 0 and {m.word for m in examples} & {"den", "phi[0]", "phi[1]"}


def test_verify_report_has_vectors_steps_mismatches_and_accuracy() -> None:
    rep = verify(load_design(), vectors=5000, scalar_vectors=2000, scenarios=("case3-matched",))
    assert rep["mismatches"] == 0
    assert rep["vectors"] == 5000 + rep["edge_vectors"]
    assert rep["steps"] == 3001
    row = rep["accuracy"]["scenarios"][0]  # type: ignore[index]
    assert row["max_torque_error_lsb"] < 2.0 and row["iae_total_rel_diff"] < 0.02
    assert row["narrowing_saturations"] == 0


def test_verify_command_json(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["verify", "--vectors", "3000", "--scalar-vectors", "500", "--scenario", "case4-place", "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert code == 0 and rep["mismatches"] == 0
    assert {"vectors", "steps", "mismatches", "accuracy"} <= set(rep)
    assert rep["accuracy"]["scenarios"][0]["nominal"] == "place"
