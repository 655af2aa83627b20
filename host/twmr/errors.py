"""The twmr exception family: every user-facing failure is one of these types.

The CLI turns a ``TwmrError`` into a one-line message and its ``exit_code``;
anything else escaping is a bug and keeps its traceback.
"""

from __future__ import annotations


class TwmrError(Exception):
    """Base of every error a user can cause or meet; carries a CLI exit code."""

    exit_code = 1


class UsageError(TwmrError):
    """Bad command-line input: unknown names, malformed values."""

    exit_code = 2


class ParameterError(UsageError, ValueError):
    """A physical or controller parameter is out of its valid domain."""


class DesignError(TwmrError):
    """The controller cannot be designed (uncontrollable pair, bad gains...)."""

    exit_code = 2


class SimulationDiverged(TwmrError):  # noqa: N818 (a state, not an "error" noun)
    """The simulated robot fell over (|tilt| > pi/2) or the solver failed."""

    exit_code = 3


class CodegenError(TwmrError):
    """The design cannot be turned into fixed-point C (range, format, stability)."""

    exit_code = 2


class ProtocolError(TwmrError):
    """A CAN frame violates the DBC contract or its E2E protection."""


class HilError(TwmrError):
    """The hardware-in-the-loop run failed (timeout, firmware crash, no bus)."""

    exit_code = 4


class ToolMissing(TwmrError):  # noqa: N818 (a state, not an "error" noun)
    """An external tool (compiler, QEMU, flasher) is not installed."""

    exit_code = 5


class FlashError(TwmrError):
    """Flashing refused or failed: wrong image, no probe, low target voltage, verify failure."""

    exit_code = 6


#: Interrupted by Ctrl-C (128 + SIGINT, as shells report it).
EXIT_INTERRUPTED = 130

#: The one exit-code table of every ``twmr`` command (``--help`` shows it; tests check the codes against it).
EXIT_CODES: dict[int, str] = {
    0: "ok",
    1: "a check failed: mismatches, drift, a requirement, a protocol violation",
    UsageError.exit_code: "bad input: a flag value, a design file, a path (nothing was run or written)",
    SimulationDiverged.exit_code: "the simulated robot fell (|tilt| > pi/2) or the solver failed",
    HilError.exit_code: "a run failed: HIL timeout or crash, the guest VM, a build",
    ToolMissing.exit_code: "a tool is missing (compiler, QEMU, flasher)",
    FlashError.exit_code: "flashing refused or failed",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}


def exit_code_help() -> str:
    """``EXIT_CODES`` as the block every ``--help`` ends with."""
    return "exit codes (every twmr command):\n" + "\n".join(f"  {k:<3} {v}" for k, v in EXIT_CODES.items())
