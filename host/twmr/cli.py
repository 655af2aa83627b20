"""The ``twmr`` command line: one subcommand per module in ``twmr.commands``.

Each command module defines ``register(subparsers) -> None`` which adds its
parser and sets ``func=run`` where ``run(args) -> int``. A ``TwmrError``
becomes one line on stderr and its exit code; warnings print one line each.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from collections.abc import Sequence
from typing import NoReturn

from twmr import __version__, commands
from twmr.errors import EXIT_INTERRUPTED, TwmrError, UsageError, exit_code_help


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line message for usage errors (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        # One prefix (as for every other error); the hint names this parser's own help ("twmr COMMAND --help").
        self.exit(UsageError.exit_code, f"twmr: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every discovered subcommand."""
    parser = _Parser(
        prog="twmr",
        description=(
            "Design the thesis' optimal integral sliding mode controller (OISMC) for a two-wheeled "
            "self-balancing robot, generate fixed-point C firmware, prove it bit-exact against a "
            "Python twin, and run it hardware-in-the-loop over SocketCAN."
        ),
        epilog="Run 'twmr COMMAND --help' for the options of one command.\n\n" + exit_code_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"twmr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    table = exit_code_help()
    for sp in sub.choices.values():
        sp.epilog = f"{sp.epilog.rstrip()}\n\n{table}" if sp.epilog else table
        if sp.formatter_class is argparse.HelpFormatter:
            sp.formatter_class = argparse.RawDescriptionHelpFormatter
    return parser


def _subparser(parser: argparse.ArgumentParser, command: str | None) -> argparse.ArgumentParser | None:
    for action in parser._subparsers._group_actions if parser._subparsers else ():
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            return action.choices[command]
    return None


def _warning_line(
    message: warnings.WarningMessage | Warning | str, category: type[Warning], *_: object, **__: object
) -> None:
    print(f"twmr: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        # Report an unknown option in the subcommand's own voice, so the hint points to its --help.
        sub = _subparser(parser, getattr(args, "command", None))
        (sub or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    warnings.showwarning = _warning_line
    try:
        return int(args.func(args) or 0)
    except TwmrError as exc:
        hint = f" (see 'twmr {args.command} --help')" if isinstance(exc, UsageError) else ""
        print(f"twmr: error: {exc}{hint}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("twmr: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
