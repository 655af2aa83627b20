"""tools/mutate.py's committed data: the score table of docs/testing.md is what docs/mutation/ gives."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mutate():
    spec = importlib.util.spec_from_file_location("twmr_mutate_tool", ROOT / "tools" / "mutate.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod


def test_committed_table_is_the_one_the_committed_verdicts_give(mutate) -> None:
    """A fresh clone's `tools/mutate.py report` rewrites the same table (no row from uncommitted build/ data)."""
    text = mutate.TESTING_MD.read_text()
    committed = text.split("<!-- SCORES:BEGIN -->\n", 1)[1].split("\n<!-- SCORES:END -->", 1)[0]
    table, _ = mutate.score_table(mutate.load_results(), mutate.equivalents())
    assert committed == table


def test_every_verdict_file_names_a_configured_module(mutate) -> None:
    names = {m.name for m in mutate.modules()}
    files = sorted(mutate.RESULTS.glob("*.json"))
    assert files, "no committed verdicts under docs/mutation/"
    for path in files:
        res = json.loads(path.read_text())
        assert res["module"] in names, path
        assert path.name == f"{res['module']}.json"
        assert all(mid.startswith(("twmr.", res["module"] + "#")) for mid in res["mutants"]), path


def test_sample_ids_are_the_counted_mutants_of_the_verdicts(mutate) -> None:
    """One truth: the CI sample draws from the committed verdicts, leaving the non-compiling mutants out."""
    ids = mutate.load_committed_ids()
    for name, res in mutate.load_results().items():
        assert ids[name] == sorted(m for m, s in res["mutants"].items() if s != "invalid")
        assert mutate.score(res, {})[2] == len(ids[name])


def test_score_counts_equivalents_and_leaves_invalid_out(mutate) -> None:
    res = {"mutants": {"a": "killed", "b": "survived", "c": "survived", "d": "invalid", "e": "timeout"}}
    assert mutate.score(res, {"b": "same value"}) == (2, 1, 4, ["c"])
