"""Fuzzing the firmware's frame path: the C core against the Python model on the corpus and on random programs,
and a short libFuzzer run (ASan + UBSan) that must find nothing, with an oracle shown to catch a planted bug.

The replay build of firmware/fuzz/fuzz_core.c (gcc, sanitizers on) prints the
verdict of every frame and every frame the core emits; twmr.target.fuzzprog computes
the same trace with twmr.mirror.fwmodel. The libFuzzer tests (marker ``fuzz``) call
hil/fuzz.sh, which CI runs for 60 s on its own (``bash hil/fuzz.sh --seconds 60``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from twmr.target import build as fwbuild
from twmr.target import fuzzprog as fuzzprog

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "firmware" / "core"
GEN = REPO / "firmware" / "generated"
HARNESS = REPO / "firmware" / "fuzz" / "fuzz_core.c"
CORPUS = REPO / "firmware" / "fuzz" / "corpus"
SOURCES = fwbuild.core_sources()  # firmware/sources.mk
CFLAGS = [*fwbuild.warn_flags(), "-O1", "-g", *fwbuild.sanitize_flags()]


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gcc = shutil.which("gcc")
    assert gcc, "gcc is required"
    exe = tmp_path_factory.mktemp("fuzz") / "fuzz_replay"
    r = subprocess.run([gcc, *CFLAGS, "-DFUZZ_REPLAY", f"-I{CORE}", f"-I{GEN}", str(HARNESS), *map(str, SOURCES),
                        "-o", str(exe)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return exe



def _c_traces(exe: Path, files: list[Path]) -> dict[str, list[str]]:
    r = subprocess.run([str(exe), *map(str, files)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "runtime error" not in r.stderr and "oracle violated" not in r.stderr, r.stderr
    traces: dict[str, list[str]] = {}
    cur: list[str] = []
    for line in r.stdout.splitlines():
        if line.startswith("# "):
            cur = traces.setdefault(line[2:], [])
        else:
            cur.append(line)
    return traces


def _compare(exe: Path, files: list[Path], fx) -> int:  # type: ignore[no-untyped-def]
    traces = _c_traces(exe, files)
    lines = 0
    for f in files:
        py = fuzzprog.run_model(f.read_bytes(), fx)
        c = traces[str(f)]
        for i, (a, b) in enumerate(zip(c, py, strict=False)):
            assert a == b, f"{f.name} line {i}: C {a!r} vs Python model {b!r}"
        assert len(c) == len(py), f.name
        lines += len(c)
    return lines


def test_the_committed_corpus_is_what_the_generator_writes():
    """The seed programs are reproducible from twmr.target.fuzzprog (regenerate: see firmware/fuzz/README.md)."""
    for name, data in fuzzprog.seed_programs().items():
        assert (CORPUS / "core" / f"{name}.bin").read_bytes() == data, name
    for name, data in fuzzprog.decoder_seeds().items():
        assert (CORPUS / "decoders" / f"{name}.bin").read_bytes() == data, name


def test_the_c_core_and_the_python_model_agree_on_the_corpus(replay: Path, fx):  # type: ignore[no-untyped-def]
    files = sorted((CORPUS / "core").glob("*.bin"))
    assert len(files) >= 8
    assert _compare(replay, files, fx) > 500
    # The seeds reach what they are named for: every rejection class, FAULT, controller steps.
    text = "\n".join(ln for lines in _c_traces(replay, files).values() for ln in lines)
    for v in ("wrong_id", "wrong_dlc", "bad_crc", "repeated_counter", "skipped_counter", "out_of_range"):
        assert f"V {v}" in text


def test_the_c_core_and_the_python_model_agree_on_random_programs(replay: Path, fx, tmp_path: Path,
                                                                  rng: np.random.Generator):  # type: ignore[no-untyped-def]  # fmt: skip
    """Random event programs, biased to valid frames so they get deep (RUN, steps, faults), C vs Python."""
    files = []
    for i in range(60):
        prog = bytearray([int(rng.integers(0, 2))])
        for _ in range(int(rng.integers(5, 120))):
            u = rng.random()
            if u < 0.55:
                op = 0x80 | int(rng.choice([0, 2, 3, 4, 8, 13, 14, 15]))
            elif u < 0.7:
                op = 0x40 | int(rng.integers(0, 16))
            elif u < 0.85:
                op = int(rng.integers(0, 0x40))
            else:
                op = int(rng.choice([0xC0, 0xC0, 0xC0, 0xD0, 0xD1]))
            prog.append(op)
            if op < 0x40:
                prog.append(int(rng.integers(0, 64)))
            if op < 0xC0:
                payload = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
                if op >= 0x80 and (op & 0x0F) == 0 and rng.random() < 0.5:
                    payload[1] = (payload[1] & 0x0F) | (0x10 * int(rng.integers(0, 4)))  # a valid mode request
                prog += payload
        f = tmp_path / f"prog{i:03d}.bin"
        f.write_bytes(bytes(prog))
        files.append(f)
    assert _compare(replay, files, fx) > 2000


def _fuzz_sh(seconds: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(REPO / "hil" / "fuzz.sh"), "--seconds", str(seconds)], capture_output=True,
                          text=True, timeout=seconds + 300, env=dict(os.environ))  # fmt: skip


@pytest.mark.fuzz
def test_libfuzzer_finds_nothing_in_a_short_run():
    r = _fuzz_sh(10)
    if r.returncode == 2 and "clang with libFuzzer is missing" in r.stderr:
        pytest.skip(r.stderr.strip().splitlines()[-1])
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((REPO / "build" / "fuzz" / "summary.json").read_text())
    assert summary["status"] == 0
    assert summary["fuzz_core"]["execs"] > 1000 and summary["fuzz_decoders"]["execs"] > 1000
    assert summary["fuzz_core"]["edges_cov"] > 200


@pytest.mark.fuzz
def test_the_oracle_catches_a_planted_counter_bug(tmp_path: Path):
    """A core whose counter window is one too wide (a jump of MaxDeltaCounter + 1 accepted) must be found."""
    clang = shutil.which("clang")
    if clang is None:
        pytest.skip("clang is not installed (bash hil/fuzz.sh installs it)")
    core = tmp_path / "core"
    shutil.copytree(CORE, core)
    proto = core / "proto.c"
    text = proto.read_text()
    assert "if (delta > TWMR_E2E_MAX_DELTA_COUNTER) {" in text
    proto.write_text(text.replace("if (delta > TWMR_E2E_MAX_DELTA_COUNTER) {",
                                  "if (delta > TWMR_E2E_MAX_DELTA_COUNTER + 1u) {"))  # fmt: skip
    exe = tmp_path / "fuzz_mutant"
    srcs = [core / p.name if p.parent == CORE else p for p in SOURCES]
    r = subprocess.run([clang, "-std=c11", "-g", "-O1", "-fsanitize=fuzzer,address,undefined", f"-I{core}", f"-I{GEN}",
                        str(HARNESS), *map(str, srcs), "-o", str(exe)], capture_output=True, text=True)  # fmt: skip
    if r.returncode != 0 and "fuzzer" in r.stderr:
        pytest.skip("the libFuzzer runtime is missing (apt-get install libclang-rt-14-dev)")
    assert r.returncode == 0, r.stderr
    work = tmp_path / "corpus"
    shutil.copytree(CORPUS / "core", work)
    run = subprocess.run([str(exe), "-max_total_time=60", f"-artifact_prefix={tmp_path}/", str(work)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode != 0 and "fuzz oracle violated: got == expected" in run.stderr
