"""The CLI against hostile input: one line on stderr, an exit code from the table, nothing written, nothing run.

Every case runs the real ``twmr`` entry point (``twmr.cli.main``, as the console script calls it) in its
own process: a child forked from a helper interpreter that did the heavy imports (numpy, scipy, control,
matplotlib) once, so a case costs milliseconds instead of the 2 s an interpreter start with them costs.
A few cases also run as a fresh ``python -m twmr.cli`` subprocess, to show the two agree.

In the child, the entry points that start real work (a simulation, a HIL run, a firmware build, a guest
boot, a campaign, a report) are replaced by a sentinel that exits ``WORK_STARTED``: a hostile value must be
refused before any of them is reached. Each case runs in a fresh empty folder with its own empty TMPDIR,
and both must stay empty.

``FUZZ_FOUND`` holds what the argv fuzzer at the end found; it runs as part of the table.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from twmr import cli
from twmr.errors import EXIT_CODES

REPO = Path(__file__).resolve().parents[1]
#: Exit status of the child when it reached a work entry point (not in the exit-code table).
WORK_STARTED = 97
#: Per case: a refusal takes well under a second; anything slower started work the sentinels do not cover.
CASE_TIMEOUT_S = 20

#: Design TOML texts that must be refused, by what is wrong with them.
BAD_DESIGNS: dict[str, str] = {
    "not-toml": "[sampling\nts_s = 0.005\n",
    "ts-string": '[sampling]\nts_s = "5ms"\n',
    "ts-negative": "[sampling]\nts_s = -0.005\n",
    "ts-zero": "[sampling]\nts_s = 0.0\n",
    "ts-too-slow": "[sampling]\nts_s = 0.5\n",
    "ts-nan": "[sampling]\nts_s = nan\n",
    "unknown-section": "[sampler]\nts_s = 0.005\n",
    "unknown-key": "[sliding]\netaa = 0.2\n",
    "section-not-table": "sampling = 5\n",
    "eta-negative": "[sliding]\neta = -0.2\n",
    "eta-bool": "[sliding]\neta = true\n",
    "k-zero": "[sliding]\nk = 0.0\n",
    "delta-inf": "[sliding]\ndelta = inf\n",
    "smoothing-unknown": '[sliding]\nsmoothing = "cubic"\n',
    "smoothing-number": "[sliding]\nsmoothing = 3\n",
    "sliding-string": '[sliding]\nenabled = "yes"\n',
    "plant-unknown": '[plant]\npreset = "segway"\n',
    "law-unknown": '[nominal]\nlaw = "mpc"\n',
    "method-unknown": '[nominal]\nmethod = "tustin"\n',
    "q-short": "[nominal]\nq = [1.0, 2.0]\n",
    "q-not-list": "[nominal]\nq = 1.0\n",
    "r-negative": "[nominal]\nr = [-2.0, 2.0]\n",
    "poles-bad": '[nominal]\nlaw = "place"\npoles = [[1.0, 2.0, 3.0]]\n',
    "word-bits-8": "[fixedpoint]\nword_bits = 8\n",
    "margin-below-1": "[fixedpoint]\nmargin = 0.5\n",
    "range-negative": "[ranges]\ntilt_rad = -1.0\n",
    "range-unknown": "[ranges]\ntilt_deg = 1.0\n",
    "range-huge": "[ranges]\ntilt_rad = 1e308\n",  # the design-file fuzzer found it: a traceback (inf)
    "format-float": "[formats]\ns = 1.5\n",
    "format-huge": "[formats]\ns = 90\n",
    "format-unknown": "[formats]\nspeed = 20\n",
    "bus-profile-unknown": '[bus]\nprofile = "canopen"\n',
    "bus-node-id-64": '[bus]\nprofile = "odrive"\nleft_node_id = 64\n',
    "bus-node-id-8": '[bus]\nprofile = "odrive"\nright_node_id = 8\n',  # its ID block holds our own frames
    "bus-node-ids-equal": '[bus]\nprofile = "odrive"\nleft_node_id = 1\nright_node_id = 1\n',
    "bus-bitrate-odd": "[bus]\nbitrate_bps = 123456\n",
    "bus-encoder-slow": '[bus]\nprofile = "odrive"\nencoder_rate_hz = 50.0\n',
    "odrive-direction-0": '[bus]\nprofile = "odrive"\n[odrive]\ndirection_left = 0\n',
    "odrive-gear-negative": '[bus]\nprofile = "odrive"\n[odrive]\ngear_ratio = -5.0\n',
    "odrive-motor-limit-low": '[bus]\nprofile = "odrive"\n[odrive]\nmotor_torque_limit_nm = 1.0\n',
    "torque-limit-zero": "[actuator]\ntorque_limit_nm = 0.0\n",
    "binary": "\x00\x01\x02\xff",
}


@dataclass(frozen=True)
class Case:
    """One hostile command line: argv (``{design}`` = a bad design file, ``{file}`` = a junk file,
    ``{mcap}`` = junk named .mcap, ``{toml}`` = a TOML file that is no Monte Carlo sample or uncertainty,
    ``{busy_port}`` = a TCP port in use on 127.0.0.1)."""

    argv: tuple[str, ...]
    design: str | None = None
    exit_code: int = 2


def _c(*argv: str, design: str | None = None, exit_code: int = 2) -> Case:
    return Case(tuple(argv), design, exit_code)


CASES: list[Case] = [
    # the top level
    _c("no-such-command"),
    _c("--no-such-option"),
    _c("design", "--json", "extra"),
    # design
    _c("design", "--plant", "segway"),
    _c("design", "--eta", "-1"),
    _c("design", "--eta", "nan"),
    _c("design", "--eta", "abc"),
    _c("design", "--k", "0"),
    _c("design", "--delta", "inf"),
    _c("design", "--q", "1,2"),
    _c("design", "--r", "1,2,3"),
    _c("design", "--q", ""),
    _c("design", "--param", "mw_kg=-1"),
    _c("design", "--param", "mw_kg=1e400"),
    _c("design", "--param", "foo=1"),
    _c("design", "--param", "mw_kg"),
    _c("design", "--torque-limit", "0"),
    _c("design", "--matched-bound", "-1"),
    _c("design", "--nominal", "mpc"),
    _c("design", "--smoothing", "cubic"),
    _c("design", "--design", "missing.toml"),
    _c("design", "--design", "."),
    # simulate
    _c("simulate", "no-such-scenario"),
    _c("simulate", "case1-rates", "--duration", "1e9"),
    _c("simulate", "case1-rates", "--duration", "0"),
    _c("simulate", "case1-rates", "--duration", "-1"),
    _c("simulate", "case1-rates", "--dt", "0"),
    _c("simulate", "case1-rates", "--dt", "1e-12"),
    _c("simulate", "case1-rates", "--dt", "100"),
    _c("simulate", "case1-rates", "--x0", "2,0,0,0,0,0"),
    _c("simulate", "case1-rates", "--x0", "1,2"),
    _c("simulate", "case1-rates", "--plot", "missing/x.png"),
    _c("simulate", "case1-rates", "--plot", "x.gif"),
    _c("simulate", "case1-rates", "--plot", "x"),
    _c("simulate", "case1-rates", "--plot", "."),
    _c("simulate", "case1-rates", "--csv", "missing/x.csv"),
    _c("simulate", "case1-rates", "--controller", "pid"),
    _c("simulate", "case1-rates", "--plant", "segway"),
    # hil (this kernel has no CAN: anything accepted would boot the guest)
    _c("hil", "no-such-scenario"),
    _c("hil", "case3-matched", "--duration", "0"),
    _c("hil", "case3-matched", "--duration", "1e12"),
    _c("hil", "case3-matched", "--duration", "nan"),
    _c("hil", "case3-matched", "--timeout", "0"),
    _c("hil", "case3-matched", "--log", "missing/x.log"),
    _c("hil", "case3-matched", "--log", "x.txt"),
    _c("hil", "case3-matched", "--csv", "missing/x.csv"),
    _c("hil", "case3-matched", "--plot", "x.gif"),
    _c("hil", "case3-matched", "--plot", "missing/x.png"),
    _c("hil", "case3-matched", "--fault-events", "missing/e.jsonl", "--faults", "drop=0.1"),
    _c("hil", "case3-matched", "--faults", "bogus"),
    _c("hil", "case3-matched", "--faults", "drop=2"),
    _c("hil", "case3-matched", "--faults", "drop=0.1", "--mode", "realtime"),
    _c("hil", "case3-matched", "--seed", "abc"),
    _c("hil", "case3-matched", "--seed", "-1"),
    _c("hil", "case3-matched", "--mode", "fast"),
    _c("hil", "case3-matched", "--plant", "segway"),
    _c("hil", "case3-matched", "--design", "missing.toml"),
    _c("hil", "case3-matched", "--design", "{design}", design="ts-string"),
    _c("hil", "case3-matched", "--design", "{design}", "--no-firmware", design="unknown-key"),
    _c("hil", "case3-matched", "--firmware", "missing-fw"),
    _c("hil", "case3-matched", "--channel", "bad name"),
    _c("hil", "case3-matched", "--bitrate", "0", "--interface", "slcan", "--channel", "/dev/ttyACM0"),
    _c("hil", "case3-matched", "--bitrate", "500000"),
    # faults
    _c("faults", "--ts", "0"),
    _c("faults", "--ts-ms", "0"),
    _c("faults", "--scenario", "case3-matched", "no-such-scenario"),
    _c("faults", "--ts", "abc"),
    _c("faults", "--ts", "100"),
    _c("faults", "--duration", "0"),
    _c("faults", "--duration", "1e9"),
    _c("faults", "--scenarios", "no-such-scenario"),
    _c("faults", "--specs", "bogus"),
    _c("faults", "--markdown", "missing/x.md"),
    _c("faults", "--markdown", "x.txt"),
    _c("faults", "--no-matrix"),
    _c("faults", "--seed", "x"),
    _c("faults", "--limits", "--target", "bogus"),
    _c("faults", "--limits", "--no-matrix", "--seeds", "0"),
    _c("faults", "--design", "design/odrive.toml", "--specs", "drop[wheel_left]=0.1"),
    _c("faults", "--design", "design/odrive.toml", "--specs", "masq[encoder]=0.1"),
    _c("faults", "--design", "design/odrive.toml", "--target", "guest"),
    _c("faults", "--design", "design/odrive.toml", "--limits"),
    _c("faults", "--design", "missing/nope.toml", "--target", "inproc"),
    _c("faults", "--specs", "drop[encoder]=0.1"),
    _c("hil", "case3-matched", "--faults", "drop[heartbeat]=0.1"),
    _c("hil", "case3-matched", "--design", "design/odrive.toml", "--faults", "drop[wheel_right]=0.1"),
    _c("faults", "--limits", "--no-matrix", "--seeds", "9"),
    _c("faults", "--limits", "--no-matrix", "--jobs", "0"),
    _c("faults", "--limits", "--no-matrix", "--jobs", "x"),
    # compare
    _c("compare", "--out", "{file}"),
    _c("compare", "--jobs", "0"),
    _c("compare", "--jobs", "1.5"),
    _c("compare", "--ts", "0"),
    _c("compare", "--ts", "100"),
    _c("compare", "--ts-grid", ","),
    _c("compare", "--word-grid", "7"),
    _c("compare", "--word-grid", "a"),
    _c("compare", "--scenarios", "no-such-scenario"),
    _c("compare", "--scenario", "no-such-scenario"),
    _c("compare", "--ts-grid-ms", "0.1,5"),
    _c("compare", "--design", "missing.toml"),
    _c("compare", "--map-eta", "-1"),
    _c("compare", "--plant", "segway"),
    # verify and pil
    _c("verify", "--vectors", "-1"),
    _c("verify", "--vectors", "1000000000000"),
    _c("verify", "--vectors", "abc"),
    _c("verify", "--scenario", "no-such-scenario"),
    _c("verify", "--design", "{design}", design="word-bits-8"),
    _c("verify", "--seed", "abc"),
    _c("pil", "--vectors", "-1"),
    _c("pil", "--vectors", "1000000000000"),
    _c("pil", "--repeat", "-1"),
    _c("pil", "--repeat", "100000000"),
    _c("pil", "--scenario", "no-such-scenario"),
    _c("pil", "--max-instructions", "abc"),
    _c("pil", "--design", "missing.toml"),
    # codegen
    _c("codegen", "--check", "--design", "missing.toml"),
    _c("codegen", "--check", "--out", "missing/dir"),  # --check writes nothing, creates nothing
    _c("codegen", "--out", "{file}"),
    # replay (the log's own contents are the replay module's; here the command line)
    _c("replay", "missing.log"),
    _c("replay"),
    _c("replay", "--log", "missing.log"),
    _c("replay", "--log", "{file}"),  # not a .log/.asc/.blf name
    _c("replay", "{file}", "--log", "{file}"),
    _c("replay", "."),
    _c("replay", "{file}", "--scenario", "no-such-scenario"),
    _c("replay", "{file}", "--design", "missing.toml"),
    # hil: recordings, the live view, Monte Carlo samples
    _c("hil", "case3-matched", "--record", "out.txt"),
    _c("hil", "case3-matched", "--record", "missing/x.mcap"),
    _c("hil", "case3-matched", "--live", "abc"),
    _c("hil", "case3-matched", "--live", "70000"),
    _c("hil", "case3-matched", "--live", "-1"),
    # the live port is checked here before a guest boots or a firmware builds: free, local, IPv4 for the guest
    _c("hil", "case3-matched", "--live", "{busy_port}"),
    _c("hil", "case3-matched", "--vm", "always", "--live", "{busy_port}"),
    _c("hil", "case3-matched", "--vm", "never", "--live", "{busy_port}"),
    _c("hil", "case3-matched", "--vm", "always", "--live", "--live-host", "::1"),
    _c("hil", "case3-matched", "--vm", "always", "--live", "--live-host", "203.0.113.9"),
    _c("hil", "case3-matched", "--vm", "never", "--live", "--live-host", "203.0.113.9"),
    _c("hil", "case3-matched", "--live", "--live-host", "example.org"),
    _c("hil", "case3-matched", "--live", "--live-host", ""),
    _c("hil", "case3-matched", "--live-host", "0.0.0.0"),
    # --vm bus (the loop here, the bus and the firmware in the guest): what it cannot do, before the boot
    _c("hil", "case3-matched", "--vm", "bus", "--interface", "virtual"),
    _c("hil", "case3-matched", "--vm", "bus", "--channel", "can0"),
    _c("hil", "case3-matched", "--vm", "bus", "--no-firmware"),
    _c("hil", "case3-matched", "--vm", "bus", "--mode", "realtime"),
    _c("hil", "case3-matched", "--vm", "bus", "--design", str(REPO / "design" / "odrive.toml")),
    _c("hil", "case3-matched", "--vm", "bus", "--faults", "restart@1s+10ms", "--no-firmware"),
    _c("hil", "case3-matched", "--sample", "missing.toml"),
    _c("hil", "case3-matched", "--sample", "{toml}"),  # found while reviewing: it booted the guest first
    _c("hil", "case3-matched", "--sample", "{file}"),
    _c("hil", "case3-matched", "--sample", "{toml}", "--faults", "drop=0.1"),
    # convert
    _c("convert", "missing.log", "out.mcap"),
    _c("convert", "{mcap}", "out.mcap"),
    _c("convert", "{file}", "out.mcap"),
    _c("convert", "missing.log", "out.txt"),
    # montecarlo
    _c("montecarlo", "case3-matched", "-n", "0"),
    _c("montecarlo", "case3-matched", "-n", "abc"),
    _c("montecarlo", "no-such-scenario", "-n", "10"),
    _c("montecarlo", "case3-matched", "-n", "10", "--uncertainty", "missing.toml"),
    _c("montecarlo", "case3-matched", "-n", "10", "--uncertainty", "{toml}"),
    _c("montecarlo", "case3-matched", "-n", "10", "--batch", "0"),
    _c("montecarlo", "case3-matched", "-n", "10", "--scheduler", "http://x"),
    _c("montecarlo", "case3-matched", "-n", "10", "--out", "{file}"),
    _c("montecarlo", "case3-matched", "-n", "10", "--controller", "pid"),
    # thesis
    _c("thesis", "--out", "{file}"),
    _c("thesis", "--plant", "segway"),
    # flash
    _c("flash", "missing.elf", "--dry-run", exit_code=6),
    _c("flash", "{file}", "--dry-run", exit_code=6),
    _c("flash", "--baud", "0", "--dry-run"),
    _c("flash", "--probe", "jlink"),
    _c("flash", "--design", "missing.toml", "--dry-run"),
    _c("flash", "--design", "{design}", "--dry-run", design="ts-string"),
]
# Every bad design file through the command that only reads and checks it.
CASES += [_c("codegen", "--check", "--design", "{design}", design=name) for name in BAD_DESIGNS]

#: What the argv fuzzer below found (each was a traceback, a second stderr line or work started).
FUZZ_FOUND: list[Case] = [
    _c("compare", "--jobs", "1e12"),  # was accepted: a worker pool of 10^12 processes
    _c("pil", "--max-instructions", "nan"),  # was accepted: a limit that never fails
    _c("simulate", "case1-rates", "--csv", "x.gif"),  # was accepted: a CSV named .gif
    _c("simulate", "case1-rates", "--csv", "abc"),
    _c("hil", "case3-matched", "--timeout", "9" * 40),  # was accepted: a wait that overflows the clock
]


def _sentinel(*_: object, **__: object) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(WORK_STARTED)


#: (module, attribute) of every entry point that starts real work.
WORK_ENTRY_POINTS = (
    ("twmr.commands.simulate", "compare"),
    ("twmr.commands.hil", "run_hil"),
    ("twmr.commands.hil", "firmware_for"),
    ("twmr.commands.compare", "run_compare"),
    ("twmr.commands.verify", "verify"),
    ("twmr.commands.pil", "pil"),
    ("twmr.commands.replay", "replay"),
    ("twmr.hil.campaign", "prepare"),
    ("twmr.hil.campaign", "run_matrix"),
    ("twmr.hil.campaign", "search_limits"),
    ("twmr.hil.campaign", "controller_delay_limit"),
    ("twmr.hil.guest", "run_command_in_guest"),
    ("twmr.hil.vm", "run_in_guest"),
    ("twmr.hil.vm", "start_in_guest"),
    ("twmr.hil.remote", "canserver"),
    ("twmr.hil.vm", "ensure_installed"),
    ("twmr.target.flash", "run_flash"),
    ("twmr.report.mcjob", "run_job"),
    ("twmr.commands.montecarlo", "simulate_runs"),
    ("twmr.report.thesis", "build"),
    ("twmr.commands.convert", "convert"),
)


def _preload() -> None:
    import importlib

    for mod, _ in WORK_ENTRY_POINTS:
        importlib.import_module(mod)
    import twmr.report.figures  # noqa: F401  (matplotlib: the plot-suffix checks load it)


@dataclass(frozen=True)
class Outcome:
    code: int
    stdout: str
    stderr: str


def run_forked(argv: list[str], cwd: Path, tmp: Path | None = None) -> Outcome:
    """``twmr ARGV`` in a forked child with the work entry points replaced by the sentinel.

    ``tmp`` is the child's TMPDIR (its own, so that temp folders it leaves are its own, not another
    program's on a shared /tmp).
    """
    out_r, out_w = os.pipe()
    err_r, err_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        code = 1
        try:
            os.dup2(out_w, 1)
            os.dup2(err_w, 2)
            sys.stdout = io.TextIOWrapper(os.fdopen(1, "wb", closefd=False), write_through=True)
            sys.stderr = io.TextIOWrapper(os.fdopen(2, "wb", closefd=False), write_through=True)
            sys.argv = ["twmr", *argv]
            os.chdir(cwd)
            if tmp is not None:
                os.environ["TMPDIR"] = str(tmp)
                tempfile.tempdir = None
            signal.alarm(CASE_TIMEOUT_S)
            import importlib

            for mod, attr in WORK_ENTRY_POINTS:
                setattr(importlib.import_module(mod), attr, _sentinel)
            try:
                code = cli.main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:  # what the interpreter would do with an uncaught exception
                traceback.print_exc()
                code = 1
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    os.close(out_w)
    os.close(err_w)
    with os.fdopen(out_r, "rb") as fo, os.fdopen(err_r, "rb") as fe:
        # stderr of a refusal is one line, far below a pipe buffer: read it after stdout.
        stdout = fo.read().decode(errors="replace")
        stderr = fe.read().decode(errors="replace")
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    return Outcome(code, stdout, stderr)


def _materialise(case: Case, cwd: Path, scratch: Path) -> list[str]:
    """The case's argv with ``{design}`` / ``{file}`` pointing to files in ``scratch`` (outside ``cwd``)."""
    design = scratch / f"{case.design or 'none'}.toml"
    if case.design is not None:
        design.write_text(BAD_DESIGNS[case.design])
    junk = scratch / "junk.bin"
    junk.write_bytes(b"\x7fELF not really\n" * 4)
    mcap = scratch / "junk.mcap"
    mcap.write_bytes(b"not an MCAP file\n" * 4)
    toml = scratch / "other.toml"
    toml.write_text("[x]\ny = 1\n")
    subst = {"{design}": design, "{file}": junk, "{mcap}": mcap, "{toml}": toml, "{busy_port}": BUSY_PORT}
    return [str(subst[a]) if a in subst else a for a in case.argv]


#: A TCP port on 127.0.0.1 that this module keeps listening on (``{busy_port}`` in a case).
BUSY_PORT = 0


@pytest.fixture(scope="module", autouse=True)
def _busy_port() -> Iterator[None]:
    global BUSY_PORT
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        BUSY_PORT = s.getsockname()[1]
        yield


def _tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def check_refused(outcome: Outcome, case: Case, cwd: Path) -> None:
    """The contract for hostile input."""
    what = f"twmr {' '.join(case.argv)} -> exit {outcome.code}\nstderr: {outcome.stderr}"
    assert outcome.code != WORK_STARTED, f"work started before the input was refused: {what}"
    assert "Traceback" not in outcome.stderr, what
    assert outcome.code in EXIT_CODES and outcome.code != 0, what
    assert outcome.code == case.exit_code, what
    lines = outcome.stderr.strip().splitlines()
    assert len(lines) == 1, f"expected exactly one stderr line: {what}"
    assert lines[0].startswith("twmr: error: "), what
    assert _tree(cwd) == [], f"files were created: {_tree(cwd)}: {what}"


class _Server:
    """A fresh single-threaded interpreter that did the heavy imports once and forks one child per case.

    Forking pytest itself is not safe: earlier tests leave threads (tqdm's monitor, pools) whose locks a
    child could inherit held. This process has none.
    """

    def __init__(self) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "host"), str(REPO / "tests")])}
        self.proc = subprocess.Popen([sys.executable, "-c", "import test_cli_hostile as t; t.serve()"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip

    def run(self, argv: list[str], cwd: Path, tmp: Path | None) -> Outcome:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"argv": argv, "cwd": str(cwd), "tmp": str(tmp) if tmp else None}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, "the hostile-input server died"
        return Outcome(**json.loads(line))

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=30)


def serve() -> None:
    """The server loop: one JSON request per stdin line, one JSON outcome per stdout line."""
    _preload()
    out = sys.stdout
    for line in sys.stdin:
        req = json.loads(line)
        o = run_forked(req["argv"], Path(req["cwd"]), Path(req["tmp"]) if req["tmp"] else None)
        out.write(json.dumps(o.__dict__) + "\n")
        out.flush()


_SERVER: _Server | None = None


@pytest.fixture(scope="module", autouse=True)
def _server() -> Iterator[None]:
    global _SERVER
    _SERVER = _Server()
    yield
    _SERVER.close()
    _SERVER = None


def run_case(argv: list[str], cwd: Path, tmp: Path | None = None) -> Outcome:
    """``twmr ARGV`` in a child of the server (see ``_Server``), with ``tmp`` as its TMPDIR."""
    assert _SERVER is not None
    return _SERVER.run(argv, cwd, tmp)


def _case_id(c: Case) -> str:
    return " ".join(c.argv)[:70] + (f" [{c.design}]" if c.design else "")


@pytest.mark.parametrize("case", CASES + FUZZ_FOUND, ids=_case_id)
def test_hostile_input_is_refused_in_one_line_before_any_work(case: Case, tmp_path: Path) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    outcome = run_case(_materialise(case, cwd, scratch), cwd, tmp)
    check_refused(outcome, case, cwd)
    assert _tree(tmp) == [], f"left temp files: {_tree(tmp)}"


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "case1-rates", "--duration", "1e9"],
        ["hil", "case3-matched", "--log", "missing/x.log"],
        ["design", "--no-such-option"],
    ],
)
def test_a_fresh_interpreter_refuses_the_same_way(argv: list[str], tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO / "host")}
    r = subprocess.run([sys.executable, "-m", "twmr.cli", *argv], cwd=tmp_path, capture_output=True, text=True,
                       env=env, timeout=120, check=False)  # fmt: skip
    check_refused(Outcome(r.returncode, r.stdout, r.stderr), Case(tuple(argv)), tmp_path)


# ---- the argv fuzzer ---------------------------------------------------------------------------------

_HOSTILE_VALUES = (
    "", "-1", "0", "nan", "inf", "-inf", "1e309", "1e12", "abc", "1,2", ",", "x.gif", "missing/x.png",
    "missing/x.log", ".", "..", "/", "\u00e9\u00e8", "--", "-", "0x10", "1_000", " 5", "9" * 40,
)  # fmt: skip
_COMMAND_OPTIONS: dict[str, tuple[str, ...]] = {
    "design": ("--plant", "--param", "--eta", "--k", "--delta", "--q", "--r", "--matched-bound", "--rho",
               "--torque-limit", "--design"),
    "simulate": ("--plant", "--duration", "--dt", "--x0", "--plot", "--csv", "--controller", "--eta"),
    "hil": ("--duration", "--timeout", "--log", "--csv", "--plot", "--faults", "--seed", "--design", "--plant",
            "--bitrate", "--channel"),
    "faults": ("--ts-ms", "--duration", "--seed", "--scenario", "--specs", "--markdown", "--target", "--seeds",
               "--jobs"),
    "compare": ("--jobs", "--ts-ms", "--ts-grid-ms", "--word-grid", "--s-frac-grid", "--map-eta", "--map-amplitude",
                "--scenario", "--design"),
    "verify": ("--vectors", "--seed", "--scalar-vectors", "--scenario", "--design"),
    "pil": ("--vectors", "--seed", "--repeat", "--scenario", "--max-instructions", "--design"),
}  # fmt: skip
_POSITIONAL = {"simulate": "case1-rates", "hil": "case3-matched"}


@st.composite
def hostile_argv(draw: st.DrawFn) -> list[str]:
    command = draw(st.sampled_from(sorted(_COMMAND_OPTIONS)))
    argv = [command] + ([_POSITIONAL[command]] if command in _POSITIONAL else [])
    n = draw(st.integers(1, 3))
    for _ in range(n):
        argv += [draw(st.sampled_from(_COMMAND_OPTIONS[command])), draw(st.sampled_from(_HOSTILE_VALUES))]
    return argv


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(argv=hostile_argv())
def test_fuzzed_argv_is_refused_in_one_line_or_accepted_without_a_traceback(argv: list[str]) -> None:
    with tempfile.TemporaryDirectory(prefix="hostile-") as d:
        cwd = Path(d)
        outcome = run_case(argv, cwd)
        what = f"twmr {' '.join(argv)} -> exit {outcome.code}\nstderr: {outcome.stderr}"
        assert "Traceback" not in outcome.stderr, what
        if outcome.code == WORK_STARTED:
            return  # every value was acceptable: the command got as far as its work
        assert outcome.code in EXIT_CODES, what
        if outcome.code != 0:
            lines = outcome.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("twmr: error: "), what
        assert _tree(cwd) == [], what


# ---- the design-file fuzzer --------------------------------------------------------------------------

_DESIGN_KEYS: dict[str, tuple[str, ...]] = {
    "plant": ("preset",),
    "sampling": ("ts_s",),
    "nominal": ("law", "method", "lqr_weights", "q", "r", "poles"),
    "sliding": ("enabled", "eta", "k", "delta", "smoothing", "disturbance_estimate"),
    "actuator": ("torque_limit_nm",),
    "fixedpoint": ("word_bits", "margin"),
    "ranges": ("tilt_rad", "s_nms", "velocity_mps"),
    "formats": ("s", "tilt", "u_e"),
}
_TOML_VALUES = (
    "0", "-1", "1e308", "0.005", "0.5", "nan", "inf", "true", '"relay"', '"lqr"', '"x"', "[]", "[1.0, 2.0]",
    "[[1.0, 2.0, 3.0]]", "[1, 2, 3, 4, 5, 6]", "16", "32", "31", "{a = 1}", '"table-5.1"', "-0.0", "100",
)  # fmt: skip


@st.composite
def hostile_design(draw: st.DrawFn) -> str:
    lines = []
    for section in draw(st.lists(st.sampled_from(sorted(_DESIGN_KEYS)), min_size=1, max_size=3, unique=True)):
        lines.append(f"[{section}]")
        for key in draw(st.lists(st.sampled_from(_DESIGN_KEYS[section]), min_size=1, max_size=2, unique=True)):
            lines.append(f"{key} = {draw(st.sampled_from(_TOML_VALUES))}")
    return "\n".join(lines) + "\n"


@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(text=hostile_design())
def test_fuzzed_design_files_are_refused_in_one_line_or_checked(text: str) -> None:
    with tempfile.TemporaryDirectory(prefix="hostile-") as d:
        root = Path(d)
        cwd = root / "cwd"
        cwd.mkdir()
        design = root / "fuzzed.toml"
        design.write_text(text)
        outcome = run_case(["codegen", "--check", "--design", str(design)], cwd)
        what = f"design:\n{text}-> exit {outcome.code}\nstderr: {outcome.stderr}"
        assert "Traceback" not in outcome.stderr, what
        assert outcome.code in (0, 1, 2), what  # matches, drifts (a valid other design), or refused
        if outcome.code != 0:
            lines = outcome.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("twmr: error: "), what
        assert _tree(cwd) == [], what
