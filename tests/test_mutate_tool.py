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


def test_a_resumed_run_keeps_only_the_verdicts_whose_function_and_module_are_unchanged(mutate, tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text("K = 1\n\n\ndef f(x):\n    return x + K\n\n\nclass C:\n    def m(self):\n        return 2\n")
    then = mutate._function_sources(src)
    assert set(then) == {"x_f", "x\u01c1C\u01c1m", mutate._REST}
    method = "twmr.m.x\u01c1C\u01c1m__mutmut_1"
    res = {"sources": then, "mutants": {"twmr.m.x_f__mutmut_1": "killed", method: "survived"}}
    assert mutate._kept(res, then) == res["mutants"]
    src.write_text(src.read_text().replace("return 2", "return 3"))  # a method changed: its verdicts go
    assert mutate._kept(res, mutate._function_sources(src)) == {"twmr.m.x_f__mutmut_1": "killed"}
    src.write_text(src.read_text().replace("K = 1", "K = 2"))  # the rest changed: any verdict may be wrong
    assert mutate._kept(res, mutate._function_sources(src)) == {}
    assert mutate._kept({"mutants": res["mutants"]}, then) == {}  # a result without sources: nothing to trust


@pytest.mark.parametrize(
    ("unchecked", "killed", "said"),
    [(5, 1, "run interrupted (5 mutants unchecked)"), (0, 1, "below the floor")],
)
def test_an_unsettled_modules_sample_draws_only_its_settled_verdicts(
    mutate, monkeypatch, capsys, unchecked: int, killed: int, said: str
) -> None:
    """An interrupted run, or one under the floor (its survivors are the work the table shows still to do):
    the sample draws the verdicts it has settled, which must still hold."""
    mutants = {f"twmr.wire.e2e.x_f__mutmut_{i}": "killed" for i in range(1, killed + 1)}
    mutants |= {"twmr.wire.e2e.x_f__mutmut_90": "survived", "twmr.wire.e2e.x_f__mutmut_91": "survived"}
    res = {"module": "wire.e2e", "kind": "py", "unchecked": unchecked, "mutants": mutants}
    monkeypatch.setattr(mutate, "load_results", lambda: {"wire.e2e": res})
    monkeypatch.setattr(mutate, "modules", lambda: [mutate.Module("py", "wire/e2e.py", ())])
    monkeypatch.setattr(mutate, "equivalents", lambda: {"twmr.wire.e2e.x_f__mutmut_91": "same"})
    tested: list[str] = []
    monkeypatch.setattr(mutate, "_test_one", lambda mid, cache: tested.append(mid) or "killed")
    assert mutate.sample(1, 5, 1) == 0
    assert sorted(tested) == ["twmr.wire.e2e.x_f__mutmut_1", "twmr.wire.e2e.x_f__mutmut_91"]  # not the survivor
    assert said in capsys.readouterr().out


def test_a_settled_modules_undocumented_survivor_fails_the_sample(mutate, monkeypatch) -> None:
    """At or above the floor every recorded mutant may be drawn: one survivor nobody killed or argued fails it."""
    mutants = {f"twmr.wire.e2e.x_f__mutmut_{i}": "killed" for i in range(1, 10)}
    mutants["twmr.wire.e2e.x_f__mutmut_90"] = "survived"  # 9 of 10: 90 %, the floor
    res = {"module": "wire.e2e", "kind": "py", "unchecked": 0, "mutants": mutants}
    monkeypatch.setattr(mutate, "load_results", lambda: {"wire.e2e": res})
    monkeypatch.setattr(mutate, "modules", lambda: [mutate.Module("py", "wire/e2e.py", ())])
    monkeypatch.setattr(mutate, "equivalents", lambda: {})
    monkeypatch.setattr(mutate, "_test_one", lambda mid, cache: mutants[mid])
    assert mutate.sample(1, 10, 1) == 1


def test_verdicts_recorded_meanwhile_survive_a_check_and_a_resumed_run(mutate, monkeypatch, tmp_path: Path) -> None:
    """Two checks and a resumed run of one module, each started from the file as it was: none undoes another's
    verdicts (each re-reads the record under a lock before it writes)."""
    monkeypatch.setattr(mutate, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(mutate, "BUILD", tmp_path / "build")
    mutate.RESULTS.mkdir()
    prior = {"module": "m", "kind": "py", "wall_s": 1.0, "unchecked": 1,
             "mutants": {"f__mutmut_1": "survived", "f__mutmut_2": "survived", "g__mutmut_1": "survived"}}  # fmt: skip
    mutate.save_result(json.loads(json.dumps(prior)))
    mutate.record_verdicts("m", {"f__mutmut_1": "killed"})  # one engineer's check
    mutate.record_verdicts("m", {"f__mutmut_2": "killed", "unknown__mutmut_9": "killed"})  # another's
    ran = json.loads(json.dumps(prior))  # the resumed run: kept f's verdicts as they were, re-ran g
    ran["mutants"]["g__mutmut_1"] = "killed"
    ran["mutants"]["h__mutmut_1"] = "survived"
    ran["unchecked"] = 0
    mutate.save_run(ran, prior)
    got = mutate.load_results()["m"]
    assert got["mutants"] == {"f__mutmut_1": "killed", "f__mutmut_2": "killed", "g__mutmut_1": "killed",
                              "h__mutmut_1": "survived"}  # fmt: skip
    assert got["unchecked"] == 0 and got["wall_s"] == 2.0  # the parts' wall times summed
    mutate.save_run({**ran, "mutants": {"f__mutmut_1": "survived"}}, None)  # a full run is the whole truth
    assert mutate.load_results()["m"]["mutants"] == {"f__mutmut_1": "survived"}


def test_check_refuses_a_tests_file_that_is_not_there_before_staging_anything(mutate, capsys) -> None:
    """A missing --tests file would leave pytest no file, and it would run the whole suite on every mutant."""
    with pytest.raises(SystemExit) as exc:
        mutate.main(["check", "twmr.wire.e2e.x_crc8__mutmut_1", "--tests", "tests/test_no_such_file.py"])
    assert exc.value.code == 2
    assert "--tests: no test file tests/test_no_such_file.py" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("content", "said"),
    [(None, "--ids: [Errno 2]"), ("twmr.hil.loop.x_nothing__mutmut_1\n", "--ids: 1 ids the recorded run of hil.loop")],
)
def test_rerun_refuses_an_ids_file_it_cannot_read_or_ids_the_run_does_not_have(
    mutate, capsys, tmp_path: Path, content: str | None, said: str
) -> None:
    """Refused before the stage is touched: a missing file, or an id of no recorded mutant (a typo, another
    module's id) would otherwise re-run nothing or the wrong thing."""
    ids = tmp_path / "ids.txt"
    if content is not None:
        ids.write_text(content)
    with pytest.raises(SystemExit) as exc:
        mutate.main(["rerun", "hil.loop", "--ids", str(ids)])
    assert exc.value.code == 2 and said in capsys.readouterr().err
