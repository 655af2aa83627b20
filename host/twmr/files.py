"""Where the repository is, and reading the TOML files a user hands us (designs, uncertainty, samples).

One rule for each: a file that cannot be read is a usage error naming it; text that is not TOML says
where it broke; a path inside the repository is reported relative to it.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from twmr.errors import TwmrError, UsageError

#: The checkout this package runs from (host/twmr/files.py -> the repository root).
REPO_ROOT = Path(__file__).resolve().parents[2]


def read_toml(path: Path, what: str, *, invalid: type[TwmrError] = UsageError) -> dict[str, Any]:
    """The parsed TOML of ``path`` ("cannot read WHAT PATH: ..." or "PATH: not valid TOML: ..." otherwise)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise UsageError(f"cannot read {what} {path}: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise invalid(f"{path}: not valid TOML: {exc}") from None


def source_name(path: Path) -> str:
    """``path`` relative to the repository when inside it (how reports and hashes name a file), else as given."""
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)
