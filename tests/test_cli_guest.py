"""Guest runs as the user sees them: progress streams while the guest runs, temp folders go, outputs are whole.

A fake ``run-in-guest.sh`` (TWMR_VM_DIR) stands in for the guest: it writes the timing file and the
command's stderr into the ``--results`` folder the way the real script's guest stage does, slowly.
"""

from __future__ import annotations

import io
import os
import sys
import tempfile
import time
from pathlib import Path

import pytest

from twmr.hil import guest as guest
from twmr.hil import vm as vm

_FAKE = r"""#!/usr/bin/env bash
set -euo pipefail
results=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --results) results="$2"; shift 2 ;;
        --rwdir|--memory|--timeout|--cpus) shift 2 ;;
        --) shift; break ;;
        *) shift ;;
    esac
done
mkdir -p "$results"
printf 'guest_start_uptime=1.0\ncmd_start_uptime=2.5\n' >"$results/timing"
printf 'twmr: step one\n' >>"$results/stderr"
# the host must have shown "step one" before this file appears
for _ in $(seq 100); do [[ -e "$results/../seen" ]] && break; sleep 0.1; done
printf 'twmr: step two\n' >>"$results/stderr"
cat "$results/stderr" >&2
echo "stdout of the command"
exit 3
"""


@pytest.fixture
def fake_vm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "vm"
    d.mkdir()
    (d / "run-in-guest.sh").write_text(_FAKE)
    monkeypatch.setenv("TWMR_VM_DIR", str(d))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # the fake boot must not become the estimate
    return d


def test_guest_stderr_streams_while_the_guest_runs(fake_vm: Path) -> None:
    seen: list[tuple[float, str]] = []

    def progress(text: str) -> None:
        seen.append((time.monotonic(), text))
        if "step one" in text:
            # Tell the fake guest we saw it; it writes step two only after that (proves streaming, not replay).
            results = next(Path(tempfile.gettempdir()).glob("twmr-vm-*/results"))
            (results.parent / "seen").write_text("")

    r = vm.run_in_guest(["twmr", "x"], [], 30.0, progress=progress)
    text = "".join(t for _, t in seen)
    assert "twmr: guest booted" in text and "guest uptime 2.5 s" in text
    assert text.index("step one") < text.index("step two")
    assert r.returncode == 3
    assert r.stdout == "stdout of the command\n"
    assert "twmr: step two" in r.stderr
    assert vm.last_boot() is not None and "at load" in str(vm.last_boot())  # measured, for the next estimate


def test_streaming_leaves_no_temp_folder(fake_vm: Path) -> None:
    before = set(Path(tempfile.gettempdir()).glob("twmr-*"))

    def progress(text: str) -> None:
        for results in Path(tempfile.gettempdir()).glob("twmr-vm-*/results"):
            (results.parent / "seen").write_text("")

    vm.run_in_guest(["twmr", "x"], [], 30.0, progress=progress)
    assert set(Path(tempfile.gettempdir()).glob("twmr-*")) <= before


def test_relay_holds_back_error_lines_and_keeps_bar_frames_off_a_terminal(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    relay = guest._Relay()
    relay.LINE_EVERY_S = 0.0
    relay("twmr: firmware ready\n")
    relay("\rhil case3:  10%|#   | 300/3001\rhil case3:  20%|##  | 600/3001\r")
    relay("twmr: error: boom\n")
    out = buf.getvalue()
    assert "twmr: firmware ready\n" in out
    assert "twmr: hil case3:  20%|##  | 600/3001\n" in out
    assert "boom" not in out  # the caller reports the guest's failure once


def test_copy_back_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "src.csv"
    src.write_text("a,b\n")
    dest = tmp_path / "dest.csv"
    dest.write_text("old\n")

    def broken_copy(a: object, b: object) -> None:
        Path(str(b)).write_text("half")
        raise KeyboardInterrupt

    monkeypatch.setattr(guest.shutil, "copyfile", broken_copy)
    with pytest.raises(KeyboardInterrupt):
        guest._copy_atomically(src, dest)
    assert dest.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dest.csv", "src.csv"]


def test_atomic_output_leaves_nothing_when_interrupted(tmp_path: Path) -> None:
    from twmr.commands._common import atomic_output

    target = tmp_path / "plot.png"
    with pytest.raises(KeyboardInterrupt), atomic_output(target) as tmp:
        tmp.write_text("half a figure")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with atomic_output(target) as tmp:
        assert tmp.suffix == ".png"  # matplotlib picks the format from it
        tmp.write_text("whole")
    assert target.read_text() == "whole" and os.listdir(tmp_path) == ["plot.png"]


def test_ctrl_c_during_a_guest_run_stops_it_and_leaves_no_temp_folder(fake_vm: Path) -> None:
    before = set(Path(tempfile.gettempdir()).glob("twmr-*"))

    def progress(text: str) -> None:
        if "step one" in text:
            raise KeyboardInterrupt  # as Ctrl-C arrives in the host's wait loop

    with pytest.raises(KeyboardInterrupt):
        vm.run_in_guest(["twmr", "x"], [], 30.0, progress=progress)
    assert set(Path(tempfile.gettempdir()).glob("twmr-*")) <= before
