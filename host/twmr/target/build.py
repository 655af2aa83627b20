"""The firmware's one list of sources and flags (``firmware/sources.mk``), for Python callers.

``twmr verify``, the tests and anything else that compiles the C core read
the list and the warning flags here, so that a source added to the core or a
flag changed reaches every build: the Makefiles include the same file, and
``hil/fuzz.sh`` asks make for it. ``config_dir`` is the other input of every
build: the folder holding a design's generated constants.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

from twmr.files import REPO_ROOT

if TYPE_CHECKING:
    from twmr.control.designfile import DesignFile

SOURCES_MK = REPO_ROOT / "firmware" / "sources.mk"
GENERATED_DIR = REPO_ROOT / "firmware" / "generated"
_VAR_RE = re.compile(r"^(TWMR_\w+)\s*:=\s*(.*?)\s*$", re.MULTILINE)


@cache
def variables() -> dict[str, str]:
    """Every ``TWMR_NAME := value`` of firmware/sources.mk (comments dropped)."""
    text = "\n".join(ln for ln in SOURCES_MK.read_text().splitlines() if not ln.lstrip().startswith("#"))
    return {m.group(1): m.group(2) for m in _VAR_RE.finditer(text)}


def _paths(name: str) -> list[Path]:
    return [REPO_ROOT / p for p in variables()[name].split()]


def core_sources(cfg_dir: Path = GENERATED_DIR) -> list[Path]:
    """The whole core with the generated C and the design ``cfg_dir``'s constants (no port, no ``main``)."""
    return [*_paths("TWMR_CORE_SRCS"), *_paths("TWMR_GEN_SRCS"), cfg_dir / variables()["TWMR_CFG_SRC"]]


def frame_sources() -> list[Path]:
    """The core without the controller's constants: frame checks, mode machine, glue, generated codecs."""
    return [p for p in [*_paths("TWMR_CORE_SRCS"), *_paths("TWMR_GEN_SRCS")] if p.name != "oismc.c"]


def controller_sources(cfg_dir: Path = GENERATED_DIR) -> list[Path]:
    """The controller alone with the design ``cfg_dir``'s constants."""
    return [*_paths("TWMR_CONTROLLER_SRCS"), cfg_dir / variables()["TWMR_CFG_SRC"]]


def include_flags(cfg_dir: Path = GENERATED_DIR) -> list[str]:
    """``-I`` for the core, the design's folder first (its oismc_config.h wins), then the generated C."""
    dirs = [cfg_dir, *(REPO_ROOT / d for d in variables()["TWMR_INC_DIRS"].split())]
    return [f"-I{d}" for d in dict.fromkeys(dirs)]


def warn_flags() -> tuple[str, ...]:
    """The warnings every build of the core uses (``-std=c11 -Wall -Wextra -Wconversion -Werror -pedantic``)."""
    return tuple(variables()["TWMR_WARN"].split())


def sanitize_flags() -> tuple[str, ...]:
    """UBSan + ASan, as the sanitizer builds use them."""
    return tuple(variables()["TWMR_SAN"].split())


def config_dir(df: DesignFile) -> Path:
    """Folder with ``df``'s generated constants (``codegen.generate_design``: controller, bus config, estimator).

    The committed firmware/generated/ if they all match it, else build/verify/config-<hash>/.
    """
    from twmr.fixedpoint import codegen as codegen  # only builds of another design pay for the generator

    files = codegen.generate_design(df)
    if not codegen.drifted(files, codegen.GENERATED_DIR):
        return codegen.GENERATED_DIR
    out = REPO_ROOT / "build" / "verify" / f"config-{df.sha256()[:16]}"
    codegen.write(files, out)
    return out
