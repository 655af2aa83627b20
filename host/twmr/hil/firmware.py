"""The firmware as an endpoint of the HIL loop: start, alive check, kill, stop with its exit summary.

The loop (``twmr.hil.loop``) drives any object with the ``Firmware`` shape beside
its transport: ``FirmwareProcess`` is the Linux firmware as a child process;
an in-process firmware (the compiled core through ctypes) or the tests'
Python fake built on ``twmr.mirror.fwmodel.FirmwareModel`` plug in the same way.
"""

from __future__ import annotations

import os
import re
import select
import signal
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from twmr.errors import HilError
from twmr.mirror.fwmodel import REJECT_CLASSES

_SUMMARY_RE = re.compile(r"rejects id (\d+) dlc (\d+) crc (\d+) repeated (\d+) skipped (\d+) range (\d+)")
_SANITIZER_MARKS = ("runtime error", "AddressSanitizer", "UndefinedBehaviorSanitizer")


@dataclass
class ExitSummary:
    """What a firmware said when it ended: its exit status, reject counters (exact, uint32) and stderr."""

    status: int | None
    rejects: dict[str, int] = field(default_factory=dict)
    stderr: str = ""

    @property
    def sanitizer_report(self) -> bool:
        return any(m in self.stderr for m in _SANITIZER_MARKS)

    @classmethod
    def from_stderr(cls, status: int | None, stderr: str) -> ExitSummary:
        """Parse the port's exit line (``... rejects id N dlc N crc N repeated N skipped N range N``)."""
        m = _SUMMARY_RE.search(stderr)
        rejects = dict(zip(REJECT_CLASSES, map(int, m.groups()), strict=True)) if m else {}
        return cls(status, rejects, stderr)


class Firmware(Protocol):
    """What the loop needs of a firmware: an endpoint that starts, lives, dies and reports."""

    name: str

    def start(self) -> None:
        """Boot; return once it listens on the bus (raise HilError if it does not)."""

    def alive(self) -> bool:
        """Whether it still runs."""

    def kill(self) -> ExitSummary:
        """Kill it at once (a crash, a power cut): no exit summary beyond what it already printed."""

    def stop(self) -> ExitSummary:
        """Ask it to end and collect its exit summary."""

    def describe_exit(self) -> str:
        """One line about an exit nobody asked for (status and the end of its stderr)."""


class FirmwareProcess:
    """The Linux firmware (``twmr-fw-linux``) as a child process on ``channel``."""

    def __init__(
        self,
        exe: Path,
        channel: str,
        *,
        tick_us: int,
        clock: str | None = None,
        extra_args: Sequence[str] = (),
        ready_timeout_s: float = 10.0,
    ) -> None:
        if not exe.is_file() or not os.access(exe, os.X_OK):
            raise HilError(f"firmware {exe} not found or not executable: build it with 'make -C firmware'")
        self.exe = exe
        self.name = str(exe)
        self.channel = channel
        # How to start it again elsewhere (twmr.hil.remote: the same firmware in the vcan guest).
        self.spec = {"exe": str(exe), "channel": channel, "tick_us": tick_us, "clock": clock,
                     "extra_args": list(extra_args), "ready_timeout_s": ready_timeout_s}  # fmt: skip
        clock_args = ["--clock", clock] if clock is not None else []
        self.argv = [str(exe), "--channel", channel, "--tick-us", str(tick_us), *clock_args, *extra_args]
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], self.ready_timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if line.strip() != "ready":
            summary = self.kill()
            raise HilError(
                f"firmware did not become ready on {self.channel} within {self.ready_timeout_s:g} s: "
                f"{stderr_tail(summary.stderr)}"
            )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _reap(self) -> ExitSummary:
        proc, self.proc = self.proc, None
        if proc is None:
            return ExitSummary(None)
        proc.wait()
        err = proc.stderr.read() if proc.stderr is not None else ""
        return ExitSummary.from_stderr(proc.returncode, err)

    def kill(self) -> ExitSummary:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        return self._reap()

    def stop(self) -> ExitSummary:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self._reap()

    def describe_exit(self) -> str:
        proc = self.proc
        rc = proc.poll() if proc is not None else None
        err = proc.stderr.read() if proc is not None and proc.stderr is not None and rc is not None else ""
        return f"firmware exited with status {rc}: {stderr_tail(err)}"


def stderr_tail(stderr: str) -> str:
    """The last lines of a firmware's stderr on one line (its exit, as the loop reports it)."""
    return " | ".join(stderr.strip().splitlines()[-5:]) or "(no output)"
