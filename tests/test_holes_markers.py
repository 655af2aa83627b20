"""The ``requires_cc`` marker (tests/conftest.py): without a C compiler a marked test errors, unless the run says why.

Run in a child pytest whose PATH holds no compiler, with this suite's
conftest as a plugin, so the rule is checked as CI would meet it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

CHILD = '''
import pytest

@pytest.mark.requires_cc
def test_needs_the_compiler():
    pass

def test_needs_nothing():
    pass
'''


def _child(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    requires_cc: needs gcc\n")
    (tmp_path / "test_child.py").write_text(CHILD)
    empty = tmp_path / "bin"
    empty.mkdir(exist_ok=True)
    child_env = {k: v for k, v in os.environ.items() if k != "TWMR_NO_CC"}
    child_env.update(PATH=str(empty), PYTHONPATH=str(TESTS), **env)
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider", "-rA",
                           "-q", str(tmp_path)], capture_output=True, text=True, env=child_env, cwd=tmp_path,
                          check=False)  # fmt: skip


def test_a_missing_compiler_errors_a_requires_cc_test(tmp_path: Path) -> None:
    r = _child(tmp_path)
    assert r.returncode != 0, r.stdout
    assert "1 passed, 1 error" in r.stdout, r.stdout
    assert "TWMR_NO_CC" in r.stdout  # the error says how to declare a run without a compiler


def test_twmr_no_cc_with_a_reason_skips_it_with_that_reason(tmp_path: Path) -> None:
    r = _child(tmp_path, TWMR_NO_CC="docs-only runner")
    assert r.returncode == 0, r.stdout
    assert "1 passed, 1 skipped" in r.stdout and "docs-only runner" in r.stdout, r.stdout


@pytest.mark.requires_cc
def test_this_machine_has_the_compiler_the_marker_asks_for() -> None:
    from conftest import c_compiler

    assert c_compiler() is not None
