"""twmr replay on logs this suite makes itself (the HIL loop over python-can virtual with the model firmware).

Every format the runner writes reads back; a content that is not its
suffix's format, an empty log, a line that does not parse, another design:
exit status 2 and one line naming the file (and line); an invalid firmware
frame is reported at its line and the check goes on correctly after it.
"""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import pytest

from fakefw import ModelFirmware
from twmr.cli import main
from twmr.control.designfile import load_design
from twmr.errors import HilError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.loop import run_hil, scenario_design, sidecar_path
from twmr.hil.replay import ReplayError, read_frames, replay
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto_mod

SCEN = "case1-tilt-position"
_channels = itertools.count()


def _make_log(path: Path, name: str = SCEN, duration_s: float = 0.3, **kw: object) -> Path:
    ch = f"replay-{next(_channels)}"
    fw = ModelFirmware(fixed_point_design(scenario_design(load_design(), scenario(name))), ch)
    res = run_hil(name, interface="virtual", channel=ch, firmware=fw, duration_s=duration_s, log_path=path, **kw)  # type: ignore[arg-type]
    assert res.mismatches == 0
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("logs")
    return {s: _make_log(d / f"run{s}") for s in (".log", ".asc", ".blf")}


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_every_format_the_runner_writes_replays_clean(logs: dict[str, Path], suffix: str) -> None:
    rep = replay(logs[suffix])
    assert rep.mismatches == 0 and rep.invalid_frames == 0
    assert rep.steps == 61 and rep.compared == 62  # 61 steps, and DISABLE's zero torque
    assert rep.sidecar is not None and rep.sidecar["scenario"] == SCEN


def test_all_formats_carry_the_same_frames(logs: dict[str, Path]) -> None:
    frames = {s: [(f.arbitration_id, f.data, f.is_rx) for f in read_frames(p)] for s, p in logs.items()}
    assert frames[".log"] == frames[".asc"] == frames[".blf"]


@pytest.mark.parametrize(("src", "dst"), [(".asc", ".log"), (".log", ".asc"), (".log", ".blf"), (".blf", ".log"),
                                        (".log", ".mcap"), (".blf", ".mcap")])
def test_a_content_of_another_format_is_refused(logs: dict[str, Path], tmp_path: Path, src: str, dst: str) -> None:
    wrong = tmp_path / f"wrong{dst}"
    shutil.copy(logs[src], wrong)
    with pytest.raises(ReplayError, match=rf"{wrong}.*not what the suffix {dst} says"):
        replay(wrong)


def test_an_empty_log_is_exit_2_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert main(["replay", str(empty)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(empty) in err[0] and "empty" in err[0]


def test_a_log_without_a_torque_answer_has_nothing_to_compare(logs: dict[str, Path], tmp_path: Path) -> None:
    cut = tmp_path / "cut.log"
    torque = f" {proto_mod.TORQUE_COMMAND_ID:03X}#"
    lines = [ln for ln in logs[".log"].read_text().splitlines(keepends=True) if torque not in ln]
    cut.write_text("".join(lines))
    with pytest.raises(ReplayError, match=rf"{cut}: nothing to compare"):
        replay(cut)


def test_a_line_that_does_not_parse_is_named(logs: dict[str, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    bad = tmp_path / "bad.log"
    lines = logs[".log"].read_text().splitlines(keepends=True)
    lines[9] = "(0.045000) vcan0 garbage\n"
    bad.write_text("".join(lines))
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bad}:10:" in err[0]


def test_an_invalid_torque_frame_is_reported_at_its_line_and_the_next_frames_check_clean(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    bad = tmp_path / "crc.log"
    shutil.copy(sidecar_path(logs[".log"]), sidecar_path(bad))
    lines = logs[".log"].read_text().splitlines(keepends=True)
    tid = f" {proto_mod.TORQUE_COMMAND_ID:03X}#"
    torque = [i for i, ln in enumerate(lines) if tid in ln and ln.rstrip().endswith("R")]
    i = torque[20]
    head, data = lines[i].rsplit("#", 1)
    payload, rx = data.split()
    lines[i] = f"{head}#{int(payload[:2], 16) ^ 0x55:02X}{payload[2:]} {rx}\n"  # a bad CRC
    bad.write_text("".join(lines))
    rep = replay(bad)
    assert rep.invalid_frames == 1 and rep.invalid[0]["line"] == i + 1
    assert rep.mismatches == 1 and rep.examples[0]["line"] == i + 1  # only that frame, not the next one
    assert rep.compared == 62


def test_another_design_is_one_line_not_a_flood_of_mismatches(logs: dict[str, Path], tmp_path: Path) -> None:
    other = load_design().with_(word_bits=16)
    with pytest.raises(ReplayError, match=r"made with design .* this replay has"):
        replay(logs[".log"], design=other)
    bare = tmp_path / "bare.log"  # no sidecar: the first torque frames tell
    shutil.copy(logs[".log"], bare)
    with pytest.raises(ReplayError, match=r"another design or scenario"):
        replay(bare, design=other)


def test_a_run_that_could_not_open_its_bus_leaves_no_log(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    log, mcap = tmp_path / "never.log", tmp_path / "never.mcap"
    with pytest.raises(HilError, match="cannot open"):
        run_hil(SCEN, interface="socketcan", channel="no-such-can0", firmware=None, log_path=log, duration_s=0.1,
                record_path=mcap, live_port=0)  # fmt: skip
    assert not log.exists() and not sidecar_path(log).exists() and not mcap.exists()
    assert "ws://" not in capfd.readouterr().err  # no live link for a view that would never stream


def test_a_faulted_log_replays_with_the_live_result(tmp_path: Path) -> None:
    spec = "drop=0.01,corrupt=0.02,masq=0.02,restart@0.5s+20ms"
    log = _make_log(tmp_path / "faults.log", duration_s=1.0, faults=spec, seed=4, on_fault="clear")
    rep = replay(log)
    assert rep.mismatches == 0, rep.examples
    assert rep.compared > 150
