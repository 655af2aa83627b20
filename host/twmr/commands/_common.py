"""Options shared by the design-related commands (``design``, ``simulate``): plant, parameters, OISMC gains.

Every parser here turns a malformed value into a ``UsageError`` (one line,
exit 2) instead of argparse's usage dump, so the messages name the option.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from twmr.control.design import SMOOTHINGS, THESIS_Q, THESIS_R, DisturbanceBounds, OismcDesign, design
from twmr.errors import UsageError
from twmr.sim.plant import PRESETS, Params, Plant, plant
from twmr.sim.scenarios import SCENARIOS, THESIS_SCENARIOS

PARAM_NAMES = tuple(f.name for f in fields(Params))

#: The one seed default of every command with a ``--seed`` (random vectors, fault injectors).
DEFAULT_SEED = 1
#: The longest run any command accepts (simulated seconds): longer ones are refused before work starts.
MAX_DURATION_S = 3600.0
#: The most output samples a simulation keeps per controller (duration / dt): about 100 MB of float64.
MAX_SAMPLES = 1_000_000
#: The most random vectors one ``verify`` / ``pil`` run takes (memory of the vectorised twin).
MAX_VECTORS = 10_000_000
_DEFAULT_BOUNDS = DisturbanceBounds()


class ParamOverrideWarning(UserWarning):
    """A ``--param`` override that cannot change the printed eq. 5.1 matrices."""


def parse_float(option: str, text: str, *, positive: bool = False) -> float:
    """``text`` as a finite float, else a UsageError naming ``option``."""
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise UsageError(f"{option}: expected a finite number, got {text!r}")
    if positive and value <= 0:
        raise UsageError(f"{option} must be positive, got {text}")
    return value


def seed_type(text: str) -> int:
    """argparse ``type=`` of ``--seed``: a whole number 0 <= seed < 2**32."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must be in 0..4294967295, got {value}")
    return value


def count_type(limit: int) -> Any:
    """argparse ``type=`` of a count: a whole number 0 <= n <= ``limit``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not 0 <= value <= limit:
            raise argparse.ArgumentTypeError(f"must be in 0..{limit}, got {value}")
        return value

    return parse


def duration_type(text: str) -> float:
    """argparse ``type=`` of ``--duration``: seconds, 0 < s <= ``MAX_DURATION_S``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < value <= MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"must be in (0, {MAX_DURATION_S:g}] s, got {text}")
    return value


def positive_number_type(text: str) -> float:
    """argparse ``type=``: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def positive_seconds_type(text: str) -> float:
    """argparse ``type=`` of a timeout: seconds, 0 < s <= ``MAX_DURATION_S``."""
    value = positive_number_type(text)
    if value > MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_DURATION_S:g} s, got {text}")
    return value


def check_input_file(option: str, path: Path, suffixes: tuple[str, ...] | None = None) -> None:
    """Refuse (UsageError) an input path that is missing, a folder, unreadable or of a wrong suffix."""
    if not path.exists():
        raise UsageError(f"{option} {str(path)!r}: no such file")
    if path.is_dir():
        raise UsageError(f"{option} {str(path)!r} is a folder, expected a file")
    if not os.access(path, os.R_OK):
        raise UsageError(f"{option} {str(path)!r}: not readable")
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise UsageError(f"{option} {str(path)!r}: expected a file ending in {', '.join(suffixes)}")


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temp name beside ``path`` (same suffix) to write; renamed onto ``path`` only when the block succeeds.

    Ctrl-C or an error mid-write leaves neither half a file nor the temp file.
    """
    tmp = path.with_name(f".{path.stem}.twmr-tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def print_written(paths: Iterable[Path | str | None]) -> None:
    """The closing lines of a command that wrote files: one ``wrote: PATH`` each."""
    for p in paths:
        if p is not None:
            print(f"wrote: {p}")


def check_output_file(option: str, path: Path, suffixes: tuple[str, ...] | None = None) -> None:
    """Refuse (UsageError) an output path whose folder does not exist, that is a folder, or has a wrong suffix.

    Output folders are never created implicitly (only ``--out DIR`` of report commands does).
    """
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise UsageError(f"{option} {str(path)!r}: use a file name ending in {', '.join(suffixes)}")
    if path.is_dir():
        raise UsageError(f"{option} {str(path)!r} is a folder, expected a file name")
    if not path.parent.is_dir():
        raise UsageError(f"{option} {str(path)!r}: folder {str(path.parent)!r} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise UsageError(f"{option} {str(path)!r}: folder {str(path.parent)!r} is not writable")


def parse_vector(option: str, text: str, n: int) -> tuple[float, ...]:
    """A comma-separated list of exactly ``n`` finite floats."""
    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    if len(parts) != n:
        raise UsageError(f"{option}: expected {n} comma-separated numbers, got {len(parts)} in {text!r}")
    return tuple(parse_float(option, p) for p in parts)


def parse_params(items: list[str] | None, base: Params | None = None) -> Params | None:
    """``base`` (default: Table 5.1) with the ``NAME=VALUE`` overrides applied; None when there are none.

    None lets the plant preset keep its own parameters (``eq-5.1-robot`` is not the Table 5.1 robot).
    """
    if not items:
        return None
    values: dict[str, float] = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep:
            raise UsageError(f"--param: expected NAME=VALUE, got {item!r}")
        if name not in PARAM_NAMES:
            raise UsageError(f"--param: unknown parameter {name!r}; known: {', '.join(PARAM_NAMES)}")
        values[name] = parse_float(f"--param {name}", text)
    return replace(base or Params(), **values)


def add_plant_options(p: argparse.ArgumentParser) -> None:
    """--plant and --param."""
    p.add_argument(
        "--plant",
        default="thesis-eq-5.1",
        metavar="PRESET",
        help="plant preset: " + "; ".join(f"'{k}' = {v}" for k, v in PRESETS.items()) + " (default: %(default)s)",
    )
    p.add_argument(
        "--param",
        action="append",
        metavar="NAME=VALUE",
        help=(
            "override one parameter of the preset's robot (repeatable; the others keep the preset's values), "
            "SI units: "
            + ", ".join(PARAM_NAMES)
            + ". On 'table-5.1' it changes the nonlinear plant and its linearisation; on 'thesis-eq-5.1' the "
            "printed A, B stay (only parameter-variation scenarios use the parameters). Example: "
            "--param mw_kg=0.5 --param mb_kg=7 --param r_m=0.07 --param d_m=0.41 makes 'table-5.1' "
            "linearise to eq. 5.1 (see docs/thesis-check.md)"
        ),
    )


def add_design_options(p: argparse.ArgumentParser) -> None:
    """The OISMC gains, smoothing, disturbance bounds of eq. 4.45 and the torque limit."""
    g = p.add_argument_group("controller (eq. 4.37 and eq. 4.45)")
    g.add_argument(
        "--nominal",
        choices=("lqr", "place"),
        default=None,
        help="nominal state feedback under the sliding term: LQR with the eq. 5.3 weights or the case 4 pole "
        "placement (default: lqr; 'simulate' uses the scenario's)",
    )
    g.add_argument(
        "--eta",
        default="0.2",
        metavar="ETA|auto",
        help="switching gain eta > 0 (thesis: 0.2), or 'auto' for the eq. 4.45 bound "
        "|GBD||xi| + |GE||f_u| + rho of the declared disturbances; a given eta below that bound warns",
    )
    g.add_argument("--k", dest="k_s", default="3", metavar="K", help="proportional sliding gain k > 0 (thesis: 3)")
    g.add_argument(
        "--delta",
        default="0.005",
        metavar="DELTA",
        help="boundary-layer width delta > 0 of the smoothing (thesis: 0.005)",
    )
    g.add_argument(
        "--smoothing",
        choices=tuple(SMOOTHINGS),
        default="relay",
        help="switching function of section 4.1.3: " + "; ".join(f"{k}: {v}" for k, v in SMOOTHINGS.items()),
    )
    g.add_argument(
        "--q",
        default=",".join(f"{v:g}" for v in THESIS_Q),
        metavar="Q1,...,Q6",
        help="LQR state weights diag(Q) (default: eq. 5.3, %(default)s)",
    )
    g.add_argument(
        "--r",
        default=",".join(f"{v:g}" for v in THESIS_R),
        metavar="R1,R2",
        help="LQR input weights diag(R) (default: eq. 5.3, %(default)s)",
    )
    g.add_argument(
        "--matched-bound",
        default=f"{_DEFAULT_BOUNDS.matched:.6g}",
        metavar="XI",
        help="declared bound on |xi(t)| for eq. 4.45, N*m (default %(default)s = 0.05*sqrt(2))",
    )
    g.add_argument(
        "--unmatched-bound",
        default=f"{_DEFAULT_BOUNDS.unmatched:.6g}",
        metavar="FU",
        help="declared bound on |f_u(t)| for eq. 4.45 (default %(default)s = 0.05*sqrt(3))",
    )
    g.add_argument(
        "--rho", default=f"{_DEFAULT_BOUNDS.rho:g}", metavar="RHO", help="margin rho of eq. 4.45 (default %(default)s)"
    )
    g.add_argument(
        "--torque-limit",
        default=None,
        metavar="NM",
        help="saturate each wheel torque to +-NM N*m (default: no limit)",
    )


def build_plant(args: argparse.Namespace) -> Plant:
    """The plant preset of ``args.plant`` with the ``--param`` overrides."""
    preset = plant(args.plant)
    params = parse_params(args.param, preset.params)
    pl = preset if params is None else plant(args.plant, params)
    if args.param and not pl.nonlinear:
        warnings.warn(
            f"--param on '{pl.name}' keeps the printed A and B; only parameter-variation scenarios use it",
            ParamOverrideWarning,
            stacklevel=2,
        )
    return pl


def design_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of ``twmr.control.design.design`` from the controller options (validated)."""
    eta_text = str(args.eta).strip()
    eta = None if eta_text.lower() == "auto" else parse_float("--eta", eta_text, positive=True)
    bounds = DisturbanceBounds(
        matched=_non_negative("--matched-bound", args.matched_bound),
        unmatched=_non_negative("--unmatched-bound", args.unmatched_bound),
        rho=_non_negative("--rho", args.rho),
    )
    q = parse_vector("--q", args.q, 6)
    r = parse_vector("--r", args.r, 2)
    limit = None if args.torque_limit is None else parse_float("--torque-limit", args.torque_limit, positive=True)
    return {
        "eta": eta,
        "k_s": parse_float("--k", args.k_s, positive=True),
        "delta": parse_float("--delta", args.delta, positive=True),
        "smoothing": args.smoothing,
        "q": q,
        "r": r,
        "bounds": bounds,
        "torque_limit_nm": limit,
    }


def _non_negative(option: str, text: str) -> float:
    value = parse_float(option, text)
    if value < 0:
        raise UsageError(f"{option} must be non-negative, got {text}")
    return value


def make_design(pl: Plant, kwargs: dict[str, Any], *, nominal: str, sliding: bool) -> OismcDesign:
    """``design`` with the parsed options (one place, so both commands agree)."""
    return design(pl, nominal=nominal, sliding=sliding, **kwargs)  # type: ignore[arg-type]


def add_scenario_option(p: argparse.ArgumentParser, what: str, *, dest: str = "scenarios") -> None:
    """``--scenario NAME [NAME ...]`` (repeatable): the one spelling of a scenario selection.

    ``--scenarios`` is accepted too (the older spelling of some commands), hidden from the help.
    """
    p.add_argument("--scenario", dest=dest, action="extend", nargs="+", metavar="NAME",
                   help=f"{what}; repeatable, see 'twmr scenarios'")  # fmt: skip
    p.add_argument("--scenarios", dest=dest, action="extend", nargs="+", help=argparse.SUPPRESS)


def selected_scenarios(scenario: list[str] | None, no_scenarios: bool) -> tuple[str, ...]:
    """The scenarios of ``--scenario NAME`` (repeatable) / ``--no-scenarios``; default every thesis scenario."""
    if no_scenarios:
        return ()
    if not scenario:
        return THESIS_SCENARIOS
    for n in scenario:
        if n not in SCENARIOS:
            raise UsageError(f"unknown scenario {n!r}; known: {', '.join(SCENARIOS)}")
    return tuple(scenario)
