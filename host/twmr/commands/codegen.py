"""``twmr codegen``: generate firmware/generated/ from the design (and the DBC); ``--check`` for CI."""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.fixedpoint import codegen as codegen

_DESCRIPTION = """\
Turn the controller design (default design/default.toml) into the constants of
the fixed-point OISMC core: firmware/generated/oismc_config.h (word length,
signal formats proposed from the declared ranges, torque limit, the design's
SHA-256) and oismc_config.c (the quantised gain tables). The arithmetic is the
hand-written firmware/core/oismc.c, specified in docs/fixed-point.md. Also
regenerates the CAN frame C from firmware/can/twmr.dbc (twmr.wire.protocol).

Output is byte-identical for the same design. --check writes nothing and
exits 1 naming every file that differs from what the design generates.

A design that cannot be implemented is refused with the signal and the
numbers: a range that does not fit its pinned format, a delta below one LSB
of s, a gain that overflows its format, a sample time outside 1-20 ms, an
unstable discrete loop.
"""

_EPILOG = """\
examples:
  twmr codegen                         # regenerate firmware/generated/
  twmr codegen --check                 # CI: fail if the committed files drifted
  twmr codegen --design my.toml --out build/my   # another design, elsewhere
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "codegen",
        help="generate the fixed-point controller constants (and DBC C) into firmware/generated/",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--design", metavar="FILE.toml", help="design file (default: design/default.toml)")
    p.add_argument(
        "--out", metavar="DIR", help=f"output folder (default: {codegen.GENERATED_DIR.relative_to(codegen.REPO_ROOT)})"
    )
    p.add_argument("--check", action="store_true", help="compare instead of writing; exit 1 naming drifted files")
    p.add_argument("--json", action="store_true", help="print the fixed-point report (formats, maps) as JSON")
    p.set_defaults(func=run)


#: Lines of a drift diff shown per file (the whole diff: regenerate and use git diff).
DIFF_LINES = 40


def _committed_source(out: Path) -> str | None:
    """The design file named in the committed header (``design file: ...``), or None."""
    try:
        text = (out / "oismc_config.h").read_text()
    except OSError:
        return None
    m = re.search(r"^ \* design file: (.+)$", text, re.M)
    return m.group(1).strip() if m else None


def _print_diff(files: dict[str, bytes], out: Path, bad: list[str]) -> None:
    """A unified diff (committed -> what the design generates) of each drifted file, on stdout."""
    for name in bad:
        path = out / name
        if not path.exists():
            print(f"{path}: missing")
            continue
        old = path.read_text(errors="replace").splitlines()
        new = files[name].decode(errors="replace").splitlines()
        diff = list(difflib.unified_diff(old, new, str(path), f"{name} (generated)", lineterm="", n=1))
        print("\n".join(diff[:DIFF_LINES]))
        if len(diff) > DIFF_LINES:
            print(f"... {len(diff) - DIFF_LINES} more diff lines in {name}")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else codegen.GENERATED_DIR
    if out.exists() and not out.is_dir():  # like every --out DIR, a missing folder is created (by the write)
        raise UsageError(f"--out {str(out)!r} is a file, not a folder")
    df = load_design(args.design)
    files, notes = codegen.generate_all(df)
    for note in notes:
        print(f"twmr: note: {note}", file=sys.stderr)
    if args.check:
        if not out.is_dir():
            raise UsageError(f"--out {str(out)!r}: no such folder to check")
        bad = codegen.drifted(files, out)
        committed = _committed_source(out)
        if bad and committed is not None and committed != df.source:
            # The same design under another path must not count as drift: the path is only a comment.
            same, _ = codegen.generate_all(df.with_(source=committed))
            if not codegen.drifted(same, out):
                bad = []
        if bad and not args.json:
            _print_diff(files, out, bad)
        if args.json:
            print(json.dumps({"check": True, "out": str(out), "files": sorted(files), "drifted": bad}, indent=2))
        if bad:
            print(
                f"twmr: error: codegen --check: {len(bad)} file(s) in {out} differ from what {df.source} generates: "
                + ", ".join(bad)
                + " (run `twmr codegen`)",
                file=sys.stderr,
            )
            return 1
        if not args.json:
            print(f"codegen --check: {len(files)} files in {out} match {df.source} (sha256 {df.sha256()[:16]})")
        return 0
    written = codegen.write(files, out)
    if args.json:
        from twmr.fixedpoint.formats import fixed_point_design

        report = fixed_point_design(df).to_dict()
        report["written"] = [str(p) for p in written]
        print(json.dumps(report, indent=2))
    else:
        for name in files:
            state = "written" if out / name in written else "unchanged"
            print(f"{out / name}: {state}")
    return 0
