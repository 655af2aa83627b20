"""Mutation testing of the core: mutmut over the Python core modules, universalmutator over firmware/core.

The per-module test map, the seed and the timeouts live in pyproject.toml [tool.twmr-mutate] (one config);
the documented equivalent mutants live in docs/testing.md (one line each, between the EQUIVALENT markers),
and this driver writes the per-module scores into the same page (between the SCORES markers). The verdicts of
the last full run are committed, one small JSON per module (docs/mutation/MODULE.json): the score table and
the CI sample's mutant ids are both derived from them, so a fresh clone reports what was measured.

    python tools/mutate.py run [--module M ...]   # full run, a module at a time; writes docs/mutation/M.json
    python tools/mutate.py collect M              # an interrupted run's verdicts so far, into docs/mutation/M.json
    python tools/mutate.py run --resume --module M  # the rest of an interrupted (collected) run, another day
    python tools/mutate.py report                 # the score table of docs/testing.md from those results
    python tools/mutate.py sample [--seed N]      # a seeded sample (CI): exit 1 on a survivor not documented
    python tools/mutate.py check MUTANT_ID ...    # re-test given mutants against today's tests

Each mutant is tested in a staged copy of the tree under build/mutate (never in the work tree, so a guest run
or an interrupted run never sees a mutant). Python: mutmut's own run (it records which tests call each
function and runs only those, of the module's mapped test files). C: universalmutator writes the mutant files,
each is compiled and run against the module's mapped test files (the C-vs-twin and core tests) with -x.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import fcntl
import hashlib
import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build" / "mutate"
# Committed: the table and the sample are derived from these verdicts, never from build/ (not in a clone).
RESULTS = ROOT / "docs" / "mutation"
TESTING_MD = ROOT / "docs" / "testing.md"
VENV_BIN = Path(sys.executable).parent
# What a staged tree needs besides the package: the DBC, the C, the rig files, the designs (REPO_ROOT is parents[3]).
TREE_DIRS = ("firmware", "hil", "design", "tests", "docs", "bench")
TREE_FILES = ("README.md", "Makefile")
# The guest-only and special-hardware suites cannot run in a mutant run (no vcan, no guest, no ARM here).
PYTEST_MARKS = "not vcan and not vm and not arm and not fuzz and not dask"
EQUIV_RE = re.compile(r"^- `(?P<id>[^`]+)`: (?P<why>.+)$")
STATUS_KILLED = {"killed", "timeout", "caught by type check", "segfault"}


@dataclass(frozen=True)
class Module:
    kind: str  # "py" or "c"
    path: str  # py: relative to host/twmr; c: relative to firmware/core
    tests: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.path.removesuffix(".py").replace("/", ".") if self.kind == "py" else self.path


def config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["twmr-mutate"]


def _test_files(patterns: list[str]) -> tuple[str, ...]:
    """The map's test files; a glob (tests/test_holes_*.py) takes whatever files of that name exist."""
    out: list[str] = []
    for pat in patterns:
        found = sorted(str(p.relative_to(ROOT)) for p in ROOT.glob(pat)) if any(c in pat for c in "*?[") else [pat]
        out += [f for f in found if f not in out]
    return tuple(out)


def modules() -> list[Module]:
    cfg = config()
    return [Module("py", p, _test_files(t)) for p, t in cfg["python"].items()] + [
        Module("c", p, _test_files(t)) for p, t in cfg["c"].items()
    ]


def equivalents() -> dict[str, str]:
    """The documented equivalent mutants: id -> the one-line argument (docs/testing.md)."""
    text = TESTING_MD.read_text()
    block = text.split("<!-- EQUIVALENT:BEGIN -->", 1)[1].split("<!-- EQUIVALENT:END -->", 1)[0]
    out = {}
    for line in block.splitlines():
        if m := EQUIV_RE.match(line.strip()):
            out[m["id"]] = m["why"]
    return out


def _stage(dest: Path) -> None:
    """A copy of the tree with the package under src/ (the layout mutmut imports its mutants from)."""
    shutil.rmtree(dest, ignore_errors=True)
    dest.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    shutil.copytree(ROOT / "host" / "twmr", dest / "src" / "twmr", ignore=ignore)
    for d in TREE_DIRS:
        shutil.copytree(ROOT / d, dest / d, ignore=ignore)
    for name in TREE_FILES:
        shutil.copy2(ROOT / name, dest / name)
    _no_deadline(dest / "tests")
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")


def _no_deadline(tests: Path) -> None:
    # A mutant is judged on behaviour, not on speed: on a loaded machine hypothesis' default 200 ms deadline
    # fails tests at random, which would count as kills. Tests that set their own deadline keep it.
    with open(tests / "conftest.py", "a") as f:
        f.write(
            "\n\nimport hypothesis as _hypothesis  # appended by tools/mutate.py (staged copy only)\n\n"
            '_hypothesis.settings.register_profile("mutate", deadline=None)\n'
            '_hypothesis.settings.load_profile("mutate")\n'
        )


def _pytest_env(stage: Path) -> dict[str, str]:
    env = dict(os.environ)
    # The staged package wins over the editable install's host/ path entry.
    env["PYTHONPATH"] = str(stage / "src")
    env.pop("TWMR_REQUIRE_MARKERS", None)
    return env


# --- Python: mutmut ---------------------------------------------------------------------------------------------


def _mutmut_section(mod: Module) -> str:
    cfg = config()
    section = {
        "source_paths": ["src"],
        "only_mutate": [f"src/twmr/{mod.path}"],
        "also_copy": [d for d in (*TREE_DIRS, *TREE_FILES) if d != "tests"],
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-m", PYTEST_MARKS],
        "pytest_add_cli_args_test_selection": list(mod.tests),
        "timeout_multiplier": float(cfg["timeout_multiplier"]),
        "use_git_change_detection": False,
    }
    lines = ["", "[tool.mutmut]"]
    for key, value in section.items():
        lines.append(f"{key} = {json.dumps(value)}".replace("False", "false"))
    return "\n".join(lines) + "\n"


def run_python(mod: Module, jobs: int, resume: dict | None = None) -> dict:
    """mutmut's run of the module in a fresh stage; ``resume`` (an interrupted run's recorded result): only the
    mutants it has no verdict for, or whose function changed since (``_kept``), and the two merged."""
    stage = BUILD / "py" / mod.name
    _stage(stage)
    with open(stage / "pyproject.toml", "a") as f:
        f.write(_mutmut_section(mod))
    env = dict(os.environ)
    env.pop("TWMR_REQUIRE_MARKERS", None)
    t0 = time.monotonic()
    log = stage / "mutmut.log"
    kept: dict[str, str] = {}
    todo: list[str] = []
    if resume is not None:
        _generate_mutants(stage)
        kept = _kept(resume, _function_sources(ROOT / "host" / "twmr" / mod.path))
        todo = sorted(set(_mutmut_statuses(stage)) - set(kept))
        print(f"mutate: {mod.name}: resuming: {len(kept)} verdicts kept, {len(todo)} mutants to run", flush=True)
    with open(log, "w") as out:
        rc = subprocess.run(
            [str(VENV_BIN / "mutmut"), "run", "--max-children", str(jobs), *todo],
            cwd=stage,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            check=False,
        ).returncode
    wall = time.monotonic() - t0
    statuses = _mutmut_statuses(stage)
    if rc != 0 or not statuses:
        raise SystemExit(f"mutate: mutmut failed on {mod.name} (exit {rc}); see {log}")
    statuses = {**statuses, **kept}
    unchecked = sum(st == "not checked" for st in statuses.values())
    # mutmut forks its mutants from a process that imported the module unmutated, so a mutant in code that runs
    # at import (a CRC table built at load) cannot act there: every survivor is re-tested in a fresh process.
    cache = {mod.name: stage}
    at_import = _called_at_import(ROOT / "host" / "twmr" / mod.path)
    for mid, status in statuses.items():
        if status not in STATUS_KILLED and _function_of(mid) in at_import:
            statuses[mid] = _test_one(mid, cache)
    wall = time.monotonic() - t0 + float((resume or {}).get("wall_s") or 0.0)
    res = {"module": mod.name, "kind": "py", "wall_s": round(wall, 1), "load_avg": _load(), "mutants": statuses,
           "sources": _function_sources(stage / "src" / "twmr" / mod.path)}  # fmt: skip
    if unchecked:
        res["mutants"] = {k: v for k, v in statuses.items() if v != "not checked"}
        res["unchecked"] = unchecked
    return res


def _generate_mutants(stage: Path) -> None:
    """mutmut's generation step alone (no test run): writes mutants/ with every mutant of the module."""
    subprocess.run(
        [
            str(VENV_BIN / "python"),
            "-c",
            "from mutmut.__main__ import copy_src_dir, create_mutants; copy_src_dir(); create_mutants(1)",
        ],
        cwd=stage,
        check=True,
        capture_output=True,
    )


_REST = "<module>"  # the key of everything outside the functions: a changed constant can change any verdict


def _function_sources(path: Path) -> dict[str, str]:
    """A hash of each function's and method's source, keyed as mutmut names their mutants (x_f, xǁClsǁm), and of
    the rest of the module: a recorded verdict holds while its function and the rest are unchanged."""
    text = path.read_text()
    tree = ast.parse(text)
    out: dict[str, str] = {}
    spans: list[tuple[int, int]] = []

    def add(key: str, node: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
        seg = ast.get_source_segment(text, node) or ""
        out[key] = hashlib.sha256(seg.encode()).hexdigest()[:16]
        spans.append((node.lineno, node.end_lineno or node.lineno))

    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            add(f"x_{node.name}", node)
        elif isinstance(node, ast.ClassDef):
            for m in node.body:
                if isinstance(m, ast.FunctionDef | ast.AsyncFunctionDef):
                    add(f"x\u01c1{node.name}\u01c1{m.name}", m)
    lines = text.splitlines()
    inside = {i for a, b in spans for i in range(a, b + 1)}
    rest = "\n".join(line for i, line in enumerate(lines, 1) if i not in inside)
    out[_REST] = hashlib.sha256(rest.encode()).hexdigest()[:16]
    return out


def _kept(res: dict, now: dict[str, str]) -> dict[str, str]:
    """The verdicts of a recorded run that still hold for today's source (see ``_function_sources``)."""
    then = res.get("sources") or {}
    if not then or then.get(_REST) != now.get(_REST):
        return {}
    return {
        mid: st
        for mid, st in res["mutants"].items()
        if _mangled(mid) in now and then.get(_mangled(mid)) == now[_mangled(mid)]
    }


def _mangled(mutant_id: str) -> str:
    """twmr.m.xǁClsǁmeth__mutmut_1 -> xǁClsǁmeth (the key of ``_function_sources``)."""
    return mutant_id.rpartition(".")[2].partition("__mutmut_")[0]


def rerun_python(mod: Module, ids: list[str], jobs: int) -> dict[str, str]:
    """mutmut's own run of the given mutants in the module's stage of the last full run, with today's tests.

    The stage keeps its mutants and its stats (which tests call which function); mutmut collects stats for the
    new tests only and runs the named mutants forked, as in the full run (a fresh process per mutant, as
    ``check`` does, costs a new interpreter, numpy and test collection each). Needs an unchanged module source.
    """
    stage = BUILD / "py" / mod.name
    staged_src = stage / "src" / "twmr" / mod.path
    if not (stage / "mutants").is_dir() or staged_src.read_bytes() != (ROOT / "host" / "twmr" / mod.path).read_bytes():
        raise SystemExit(f"mutate: no stage of {mod.name} with today's source: run `run --module {mod.name}`")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    for dest in (stage / "tests", stage / "mutants" / "tests"):
        shutil.rmtree(dest, ignore_errors=True)
        shutil.copytree(ROOT / "tests", dest, ignore=ignore)
        _no_deadline(dest)
    # Today's test selection: the map's globs (tests/test_mut_M*.py) were expanded when the stage was made, before
    # the files written against its survivors existed. mutmut sees the changed selection and collects its stats
    # (which tests call which function) anew, once, before the named mutants.
    shutil.copy2(ROOT / "pyproject.toml", stage / "pyproject.toml")
    with open(stage / "pyproject.toml", "a") as f:
        f.write(_mutmut_section(mod))
    env = dict(os.environ)
    env.pop("TWMR_REQUIRE_MARKERS", None)
    with open(stage / "mutmut-rerun.log", "w") as out:
        subprocess.run(
            [str(VENV_BIN / "mutmut"), "run", "--max-children", str(jobs), *ids],
            cwd=stage,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            check=False,
        )
    statuses = _mutmut_statuses(stage)
    out_ids = {mid: statuses.get(mid, "stale") for mid in ids}
    # As in the full run: a survivor in code that runs at import is re-tested in a fresh process.
    cache = {mod.name: stage}
    at_import = _called_at_import(ROOT / "host" / "twmr" / mod.path)
    for mid, status in out_ids.items():
        if status not in STATUS_KILLED and _function_of(mid) in at_import:
            out_ids[mid] = _test_one(mid, cache)
    return out_ids


def _mutmut_statuses(stage: Path) -> dict[str, str]:
    """mutant id -> mutmut's verdict, from a staged run's mutants/ tree."""
    listing = subprocess.run(
        [str(VENV_BIN / "mutmut"), "results", "--all", "true"], cwd=stage, capture_output=True, text=True, check=False
    ).stdout
    statuses = {}
    for line in listing.splitlines():
        key, sep, status = line.strip().rpartition(": ")
        if sep and "__mutmut_" in key:
            statuses[key] = status
    return statuses


def collect_python(mod: Module, recorded: dict | None) -> dict:
    """The verdicts of an interrupted mutmut run so far (the mutants it had not reached are left out), with those
    of the ``recorded`` run it resumed that still hold; the staged source's hashes, for the next resume."""
    stage = BUILD / "py" / mod.name
    statuses = _mutmut_statuses(stage)
    sources = _function_sources(stage / "src" / "twmr" / mod.path)
    done = {
        **(_kept(recorded, sources) if recorded else {}),
        **{k: v for k, v in statuses.items() if v != "not checked"},
    }
    done = {k: v for k, v in done.items() if k in statuses}
    return {"module": mod.name, "kind": "py", "wall_s": None, "mutants": done, "unchecked": len(statuses) - len(done),
            "sources": sources}  # fmt: skip


def _called_at_import(path: Path) -> set[str]:
    """The module's own functions that run at import (module- or class-level calls) or are memoised."""
    tree = ast.parse(path.read_text())
    defined = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)}
    called: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for stmt in body:
            if isinstance(stmt, ast.FunctionDef | ast.AsyncFunctionDef):
                # A memoised function keeps the result the warm (unmutated) process computed.
                if any("cache" in ast.unparse(d) for d in stmt.decorator_list):
                    called.add(stmt.name)
                continue
            if isinstance(stmt, ast.ClassDef):
                visit(stmt.body)
                continue
            for node in ast.walk(stmt):
                if isinstance(node, ast.Call):
                    f = node.func
                    name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
                    if name in defined:
                        called.add(name)

    visit(tree.body)
    return called


def _function_of(mutant_id: str) -> str:
    """The mutated function's own name: twmr.m.x_f__mutmut_3 -> f, twmr.m.xǁClsǁmeth__mutmut_1 -> meth."""
    mangled = _mangled(mutant_id)
    return mangled.rpartition("ǁ")[2] if "ǁ" in mangled else mangled.removeprefix("x_")


def _apply_python(stage: Path, mutant_id: str) -> bool:
    """Write one mutmut mutant into a staged source (mutmut apply, in a generated mutants/ tree)."""
    r = subprocess.run([str(VENV_BIN / "mutmut"), "apply", mutant_id], cwd=stage, check=False, capture_output=True)
    return r.returncode == 0


# --- C: universalmutator -------------------------------------------------------------------------------------------


def _c_mutants(mod: Module) -> list[Path]:
    """universalmutator's mutants of one core file, generated once per source text (kept under build/)."""
    src = ROOT / "firmware" / "core" / mod.path
    outdir = BUILD / "c-mutants" / mod.path
    stamp = outdir / "source.c"
    if not (stamp.exists() and stamp.read_bytes() == src.read_bytes()):
        shutil.rmtree(outdir, ignore_errors=True)
        outdir.mkdir(parents=True)
        subprocess.run(
            [str(VENV_BIN / "mutate"), str(src), "c", "--noCheck", "--mutantDir", str(outdir)],
            check=True,
            capture_output=True,
        )
        shutil.copy2(src, stamp)
    stem = Path(mod.path).stem
    files = sorted(outdir.glob(f"{stem}.mutant.*.c"), key=lambda p: int(p.name.split(".")[-2]))
    return files


_ODRIVE_CONFIG: dict[Path, Path] = {}


def _odrive_config(stage: Path) -> Path:
    """The staged tree's generated constants of design/odrive.toml (its bus_config.h selects BUS_PROFILE_ODRIVE)."""
    if stage not in _ODRIVE_CONFIG:
        code = (
            "import sys; from twmr.control.designfile import load_design; from twmr.target.build import config_dir;"
            "print(config_dir(load_design(sys.argv[1])))"
        )
        out = subprocess.run(
            [str(VENV_BIN / "python"), "-c", code, str(stage / "design" / "odrive.toml")],
            env=_pytest_env(stage),
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        _ODRIVE_CONFIG[stage] = Path(out.strip())
    return _ODRIVE_CONFIG[stage]


def _compiles(stage: Path, mod: Module) -> bool:
    """A mutant that the core's own flags reject (-Werror, -Wconversion) is not a mutant a build would ship.

    A source with BUS_PROFILE sections is checked in both bus profiles: a mutant inside the ODrive
    sections must compile there too (the default profile's preprocessor drops those lines).
    """
    core, generated = stage / "firmware" / "core", stage / "firmware" / "generated"
    flags = subprocess.run(
        ["make", "-s", "-f", str(stage / "firmware" / "sources.mk"), "print-TWMR_WARN"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    src = core / mod.path
    configs = [generated]
    if "BUS_PROFILE" in src.read_text():
        configs.append(_odrive_config(stage))
    for cfg_dir in configs:
        inc = ["-I", str(core), "-I", str(cfg_dir), "-I", str(generated)]
        r = subprocess.run(["gcc", *flags, *inc, "-fsyntax-only", str(src)], capture_output=True, check=False)
        if r.returncode != 0:
            return False
    return True


def _run_tests(stage: Path, tests: tuple[str, ...], timeout_s: float) -> str:
    # With -x the first failure ends the run: the files written against survivors go first.
    tests = tuple(sorted(tests, key=lambda t: not Path(t).name.startswith(("test_mut_", "test_holes_"))))
    cmd = [str(VENV_BIN / "python"), "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", PYTEST_MARKS, *tests]
    try:
        r = subprocess.run(cmd, cwd=stage, env=_pytest_env(stage), capture_output=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return "timeout"
    # Kept to be read: why a clean run failed, or pytest's own error (a 'suspicious' verdict).
    (stage / "last-run.txt").write_bytes(r.stdout[-4000:] + r.stderr[-4000:])
    return {0: "survived", 1: "killed"}.get(r.returncode, "suspicious")


def run_c(mod: Module, only: list[int] | None = None) -> dict:
    cfg = config()
    stage = BUILD / "c" / mod.name
    _stage(stage)
    target = stage / "firmware" / "core" / mod.path
    original = target.read_bytes()
    t0 = time.monotonic()
    # The full run first checks the staged tree passes; a re-test of given mutants (the CI sample) relies on
    # the suite that tests the same tree.
    clean = _run_tests(stage, mod.tests, float(cfg["c_timeout_s"]) * 4) if only is None else "survived"
    if clean != "survived":
        raise SystemExit(f"mutate: the clean tests of {mod.name} do not pass in the stage ({clean})")
    statuses = {}
    mutants = _c_mutants(mod)
    if only is None:
        # universalmutator writes hundreds of mutants per file and each costs a build and a test run: the full
        # run tests a seeded sample of them (c_mutants_per_file), so its score is an estimate from that sample.
        # Mutants the core's flags reject are skipped (not counted) until that many compiling ones were tested.
        random.Random(int(cfg["seed"])).shuffle(mutants)
    wanted = int(cfg["c_mutants_per_file"]) if only is None else len(only)
    tested = 0
    for mutant in mutants:
        n = int(mutant.name.split(".")[-2])
        if tested >= wanted:
            break
        if only is not None and n not in only:
            continue
        mid = f"{mod.path}#{n}"
        target.write_bytes(mutant.read_bytes())
        try:
            if _compiles(stage, mod):
                statuses[mid] = _run_tests(stage, mod.tests, float(cfg["c_timeout_s"]))
                tested += 1
                if only is None:
                    print(f"  {mid}: {statuses[mid]}", flush=True)
                    # Kept as it goes: an interrupted C run still records (and reports) what it tested.
                    partial = {
                        "module": mod.name,
                        "kind": "c",
                        "wall_s": None,
                        "mutants": statuses,
                        "unchecked": wanted - tested,
                    }
                    save_result(partial)
        finally:
            target.write_bytes(original)
    wall = round(time.monotonic() - t0, 1)
    return {"module": mod.name, "kind": "c", "wall_s": wall, "load_avg": _load(), "mutants": statuses}


# --- scores ----------------------------------------------------------------------------------------------------


def score(result: dict, equiv: dict[str, str]) -> tuple[int, int, int, list[str]]:
    """(killed, equivalent, counted, survivors): invalid (non-compiling) mutants are not counted."""
    killed = equivalent = counted = 0
    survivors = []
    for mid, status in result["mutants"].items():
        if status == "invalid":
            continue
        counted += 1
        if status in STATUS_KILLED:
            killed += 1
        elif mid in equiv:
            equivalent += 1
        else:
            survivors.append(mid)
    return killed, equivalent, counted, survivors


def _load() -> list[float]:
    """The 1/5/15-minute load average at the end of a run: the wall time means little without it."""
    return [round(x, 2) for x in os.getloadavg()]


def load_results() -> dict[str, dict]:
    return {p.name.removesuffix(".json"): json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))}


@contextlib.contextmanager
def _results_locked() -> Iterator[None]:
    """One writer of docs/mutation/ at a time: checks by several engineers and a run may end together."""
    BUILD.mkdir(parents=True, exist_ok=True)
    with open(BUILD / "results.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def record_verdicts(module: str, verdicts: dict[str, str], **fields: object) -> dict | None:
    """Set these mutants' verdicts in the module's recorded run, read afresh (not a copy loaded earlier, which
    would undo what another check recorded meanwhile); ids the run does not know are left out."""
    with _results_locked():
        res = load_results().get(module)
        if res is None:
            return None
        res["mutants"].update({m: v for m, v in verdicts.items() if m in res["mutants"]})
        res.update(fields)
        save_result(res)
        return res


def save_run(res: dict, prior: dict | None) -> None:
    """Record a run; a resumed run keeps the verdicts that checks recorded while it ran (those of mutants it
    kept, not re-tested: on disk they differ from the prior record it started from)."""
    with _results_locked():
        if prior is not None:
            # The wall time of a run resumed across sessions is the sum of its parts, when each part was timed.
            before, now_s = prior.get("wall_s"), res["wall_s"]
            res["wall_s"] = round(before + now_s, 1) if before is not None and now_s is not None else None
            now = load_results().get(res["module"], {}).get("mutants", {})
            was = prior["mutants"]
            for mid, status in now.items():
                if mid in was and status != was[mid] and res["mutants"].get(mid) == was[mid]:
                    res["mutants"][mid] = status
        save_result(res)


def save_result(res: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{res['module']}.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")


def score_table(results: dict[str, dict], equiv: dict[str, str]) -> tuple[str, int]:
    """The SCORES block of docs/testing.md and how many modules are below the floor (or not run)."""
    floor = float(config()["floor_percent"])
    rows = [
        "| module | mutants | killed | equivalent | survived | score | wall (s) | load avg |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    below = 0
    for mod in modules():
        res = results.get(mod.name)
        label = f"`{'host/twmr/' if mod.kind == 'py' else 'firmware/core/'}{mod.path}`"
        if res is None:
            rows.append(f"| {label} | not run | | | | | | |")
            below += 1
            continue
        k, e, n, surv = score(res, equiv)
        pct = 100.0 * (k + e) / n if n else 0.0
        below += pct < floor or bool(res.get("unchecked"))
        count = f"{n} of {n + res['unchecked']} (run interrupted)" if res.get("unchecked") else str(n)
        wall = res["wall_s"] if res["wall_s"] is not None else "-"
        load = f"{res['load_avg'][0]:.1f}" if res.get("load_avg") else "-"
        rows.append(f"| {label} | {count} | {k} | {e} | {len(surv)} | {pct:.1f} % | {wall} | {load} |")
    return "\n".join(rows), below


def write_report() -> int:
    equiv = equivalents()
    results = load_results()
    table, below = score_table(results, equiv)
    text = TESTING_MD.read_text()
    head, rest = text.split("<!-- SCORES:BEGIN -->", 1)
    _, tail = rest.split("<!-- SCORES:END -->", 1)
    TESTING_MD.write_text(head + "<!-- SCORES:BEGIN -->\n" + table + "\n<!-- SCORES:END -->" + tail)
    for name, res in results.items():
        surv = score(res, equiv)[3]
        if surv:
            print(f"{name}: {len(surv)} undocumented survivors: {' '.join(surv)}")
    return 1 if below else 0


# --- sample and check --------------------------------------------------------------------------------------------


def _module_of(mutant_id: str) -> Module:
    for mod in modules():
        if mod.kind == "c" and mutant_id.startswith(mod.path + "#"):
            return mod
        if mod.kind == "py" and mutant_id.startswith("twmr." + mod.name + "."):
            return mod
    raise SystemExit(f"mutate: {mutant_id!r} names no mutant of a core module")


def _test_one(mutant_id: str, cache: dict[str, Path], tests: tuple[str, ...] = (), clean_first: bool = False) -> str:
    """Re-test one mutant against today's tests: apply it in a staged copy, run the module's mapped tests (or
    ``tests``). ``clean_first``: a new stage is first tested unmutated (a test failing there would 'kill' every
    mutant; the CI sample skips it: make test has run the whole suite on the same tree before it)."""
    mod = _module_of(mutant_id)
    cfg = config()
    tests = tests or mod.tests
    if mod.kind == "c":
        # Gone or no longer compiling: the source changed since the full run (its ids are per source text).
        return run_c(mod, only=[int(mutant_id.rsplit("#", 1)[1])])["mutants"].get(mutant_id, "stale")
    stage = cache.get(mod.name)
    if stage is None:
        # MUTATE_CHECK_TAG: a stage of one's own (two engineers checking mutants of one module at once)
        stage = BUILD / "check" / (os.environ.get("MUTATE_CHECK_TAG", "") + mod.name)
        _stage(stage)
        with open(stage / "pyproject.toml", "a") as f:
            f.write(_mutmut_section(mod))
        _generate_mutants(stage)
        clean = _run_tests(stage, tests, float(cfg["py_timeout_s"])) if clean_first else "survived"
        if clean != "survived":
            raise SystemExit(
                f"mutate: the unmutated tree does not pass {' '.join(tests)} in {stage} ({clean}): "
                f"mend the tests first (pytest's output: {stage}/last-run.txt), or check with --tests FILE..."
            )
        cache[mod.name] = stage
    # The map's globs see today's work tree; the stage is a copy of an earlier one (a file added since is not there).
    tests = tuple(t for t in tests if (stage / t).exists())
    src = stage / "src" / "twmr" / mod.path
    original = (ROOT / "host" / "twmr" / mod.path).read_bytes()
    try:
        if not _apply_python(stage, mutant_id):
            return "stale"  # the function changed since the full run: its mutant ids are not today's
        return _run_tests(stage, tests, float(cfg["py_timeout_s"]))
    finally:
        src.write_bytes(original)


def sample(seed: int, per_module: int, per_c_module: int) -> int:
    """Seeded sample: per module, any mutant the last full run counted; each must be killed or listed as
    equivalent (so a recorded survivor nobody killed or argued fails the sample when drawn)."""
    equiv = equivalents()
    results = load_committed_ids()
    rng = random.Random(seed)
    picked = []
    missing = [mod.name for mod in modules() if not results.get(mod.name)]
    if missing:
        # Said, not failed: the score table shows these modules as "not run", and make mutate fails on it.
        print(f"mutate: no mutants recorded for {', '.join(missing)} in docs/mutation/ (run make mutate)")
    recorded = load_results()
    for mod in modules():
        ids = sorted(results.get(mod.name, []))
        res = recorded.get(mod.name, {})
        unsettled = (
            f"run interrupted ({res['unchecked']} mutants unchecked)" if res.get("unchecked")
            else "below the floor" if _below_floor(res, equiv) else ""
        )  # fmt: skip
        if unsettled:
            # Its survivors are work still to do (the table says so, make mutate fails on it): drawn from are the
            # verdicts it has settled, which must still hold.
            ids = [m for m in ids if res["mutants"][m] in STATUS_KILLED or m in equiv]
            print(f"mutate: {mod.name}: {unsettled}; sampled from its killed and equivalent mutants")
        want = per_c_module if mod.kind == "c" else per_module  # a C mutant costs a build of the core tests
        picked += rng.sample(ids, min(want, len(ids)))
    cache: dict[str, Path] = {}
    bad = []
    stale = 0
    t0 = time.monotonic()
    for mid in picked:
        status = _test_one(mid, cache)
        # A stale id is said, not failed: a source edit must not need hours of make mutate before CI passes.
        ok = status in STATUS_KILLED or status == "stale" or mid in equiv
        print(f"{'ok  ' if ok else 'FAIL'} {status:10s} {mid}", flush=True)
        if not ok:
            bad.append(mid)
        stale += status == "stale"
    print(
        f"mutation sample (seed {seed}): {len(picked)} mutants, {len(bad)} undocumented survivors, "
        f"{stale} stale (re-run make mutate), "
        f"{time.monotonic() - t0:.0f} s"
    )
    return 1 if bad else 0


def _below_floor(res: dict, equiv: dict[str, str]) -> bool:
    if not res:
        return False
    k, e, n, _ = score(res, equiv)
    return n > 0 and 100.0 * (k + e) / n < float(config()["floor_percent"])


def load_committed_ids() -> dict[str, list[str]]:
    """The mutant ids of the last full run per module (the counted ones), from the committed verdicts."""
    return {
        name: sorted(m for m, s in res["mutants"].items() if s != "invalid") for name, res in load_results().items()
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_run = sub.add_parser("run", help="full mutation run, a module at a time")
    p_run.add_argument("--module", action="append", help="a module name (e.g. wire.e2e, oismc.c); default all")
    p_run.add_argument("--jobs", type=int, default=int(os.environ.get("MUTATE_JOBS", "1")))
    p_run.add_argument("--resume", action="store_true",
                       help="run only what the module's recorded (interrupted) run has no verdict for, or whose "
                            "function changed since")  # fmt: skip
    sub.add_parser("report", help="write the score table of docs/testing.md")
    p_s = sub.add_parser("sample", help="seeded CI sample; exit 1 on an undocumented survivor")
    p_s.add_argument("--seed", type=int, default=None)
    p_s.add_argument("--per-module", type=int, default=None)
    p_col = sub.add_parser("collect", help="record the verdicts so far of an interrupted Python module run")
    p_col.add_argument("module")
    p_r = sub.add_parser(
        "rerun", help="re-run a Python module's recorded survivors with today's tests (mutmut, in its stage)"
    )
    p_r.add_argument("module")
    p_r.add_argument("--jobs", type=int, default=int(os.environ.get("MUTATE_JOBS", "1")))
    p_r.add_argument(
        "--ids",
        type=Path,
        metavar="FILE",
        help="re-run the mutants named in FILE (whitespace-separated ids, any verdict: e.g. kills by quick checks)",
    )
    p_c = sub.add_parser("check", help="re-test mutants by id against today's tests")
    p_c.add_argument("ids", nargs="+")
    p_c.add_argument(
        "--tests",
        action="append",
        default=[],
        metavar="FILE",
        help="run only this test file (repeatable; a quick check of new tests): a kill is recorded, a survival is not",
    )
    args = ap.parse_args(argv)
    cfg = config()
    if args.cmd == "run":
        known = {m.name: m for m in modules()}
        names = args.module or list(known)
        unknown = [n for n in names if n not in known]
        if unknown:
            ap.error(f"unknown module {unknown[0]!r}; known: {', '.join(known)}")
        for name in names:
            mod = known[name]
            print(f"mutate: {name} ...", flush=True)
            prior = load_results().get(name) if args.resume else None
            if args.resume and (mod.kind != "py" or prior is None):
                ap.error(f"--resume: no recorded Python module run {name!r} in docs/mutation/")
            res = run_python(mod, args.jobs, prior) if mod.kind == "py" else run_c(mod)
            save_run(res, prior)
            k, e, n, surv = score(res, equivalents())
            print(
                f"mutate: {name}: {n} mutants, {k} killed, {e} equivalent, {len(surv)} survived, {res['wall_s']} s",
                flush=True,
            )
        return write_report()
    if args.cmd == "report":
        return write_report()
    if args.cmd == "collect":
        mod = {m.name: m for m in modules() if m.kind == "py"}.get(args.module)
        if mod is None:
            ap.error(f"unknown Python module {args.module!r}")
        prior = load_results().get(args.module)
        save_run(collect_python(mod, prior), prior)
        return write_report()
    if args.cmd == "rerun":
        mod = {m.name: m for m in modules() if m.kind == "py"}.get(args.module)
        res = load_results().get(args.module)
        if mod is None or res is None:
            ap.error(f"no recorded Python module run {args.module!r} (docs/mutation/)")
        equiv = equivalents()
        if args.ids is not None:
            try:
                ids = sorted(set(args.ids.read_text().split()))
            except OSError as exc:
                ap.error(f"--ids: {exc}")
            unknown = [m for m in ids if m not in res["mutants"]]
            if unknown:
                ap.error(f"--ids: {len(unknown)} ids the recorded run of {mod.name} does not have, e.g. {unknown[0]}")
        else:
            ids = sorted(
                m for m, st in res["mutants"].items() if st not in STATUS_KILLED | {"invalid"} and m not in equiv
            )
        t0 = time.monotonic()
        new = rerun_python(mod, ids, args.jobs) if ids else {}
        rerun = {"mutants": len(ids), "wall_s": round(time.monotonic() - t0, 1), "load_avg": _load()}
        res = record_verdicts(mod.name, new, rerun=rerun) or res
        k, e, n, surv = score(res, equiv)
        print(
            f"mutate: {mod.name}: re-ran {len(ids)} mutants; now {n} mutants, {k} killed, {e} equivalent, "
            f"{len(surv)} survived"
        )
        return write_report()
    if args.cmd == "sample":
        seed = args.seed if args.seed is not None else int(cfg["seed"])
        return sample(
            seed, args.per_module or int(cfg["sample_per_module"]), args.per_module or int(cfg["c_sample_per_module"])
        )
    missing = [t for t in args.tests if not (ROOT / t).is_file()]
    if missing:  # before any staging: with no file left pytest would run the whole suite on each mutant
        ap.error(f"--tests: no test file {missing[0]} (a path from the project root, e.g. tests/test_mut_x.py)")
    if args.tests and any(_module_of(mid).kind == "c" for mid in args.ids):
        ap.error("--tests: for Python mutants only (a C mutant runs its module's mapped tests)")
    cache: dict[str, Path] = {}
    worst = 0
    for mid in args.ids:
        status = _test_one(mid, cache, tuple(args.tests), clean_first=True)
        print(f"{status:10s} {mid}", flush=True)
        worst |= status not in STATUS_KILLED
        if status in STATUS_KILLED or not args.tests:  # a subset of the tests cannot say a mutant survives
            record_verdicts(_module_of(mid).name, {mid: status})
    write_report()
    return worst


if __name__ == "__main__":
    sys.exit(main())
