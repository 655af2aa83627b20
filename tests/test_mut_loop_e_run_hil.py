"""How ``run_hil`` builds a HIL run: its refusals, and what it hands to the transports, the firmware, the fault
layer, the recorder and the loop.

The collaborators are replaced by recorders (``twmr.hil.loop``'s own names, and the lazily imported
``open_recorder``, ``load_sample``): each test checks what ``run_hil`` gave them, the loop's construction ends
the run (no CAN, no firmware).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import twmr.hil.liveview as liveview
import twmr.hil.loop as loop
import twmr.sim.mcsample as mcsample
from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.hil.firmware import FirmwareProcess
from twmr.hil.loop import run_hil, sidecar_path
from twmr.sim.plant import plant
from twmr.sim.scenarios import scenario
from twmr.wire import protocol as proto
from twmr.wire.faults import FaultSpec, targets_for
from twmr.wire.transport import FrameLog

SCEN = "case1-tilt-position"
REPO = Path(__file__).resolve().parents[1]
ODRIVE = REPO / "design" / "odrive.toml"
TS20 = Path(__file__).parent / "designs" / "ts20.toml"


class _BuiltError(Exception):
    """The loop was constructed: the end of every recorded run here."""


class _Bus:
    def __init__(self, log: FrameLog) -> None:
        self.log = log
        self.closed = False

    def close(self) -> None:
        self.closed = True


class Rig:
    """Recorders in place of what ``run_hil`` builds."""

    def __init__(self, mp: pytest.MonkeyPatch, tmp: Path) -> None:
        self.exe = _exe(tmp / "fw-for-design")
        self.transports: list[dict[str, Any]] = []
        self.fw_for: list[Any] = []
        self.fw_process: list[tuple[Any, ...]] = []
        self.layers: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
        self.recorders: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
        self.loop: dict[str, Any] | None = None
        self.frame_in_log = False
        real_process = loop.firmware_process

        def open_transport(interface: str, channel: str, log: FrameLog, **kw: Any) -> _Bus:
            self.transports.append({"interface": interface, "channel": channel, "log": log, **kw})
            if self.frame_in_log:
                log.add(0.0, proto.SIM_CLOCK_ID, b"\x00" * 8, False)
            return _Bus(log)

        def firmware_for(df: Any) -> Path:
            self.fw_for.append(df)
            return self.exe

        def firmware_process(*a: Any) -> FirmwareProcess:
            self.fw_process.append(a)
            return real_process(*a)

        def fault_layer(*a: Any, **kw: Any) -> _Bus:
            self.layers.append((a, kw))
            return _Bus(a[0].log)

        def hil_loop(**kw: Any) -> None:
            self.loop = kw
            raise _BuiltError

        mp.setattr(loop, "open_transport", open_transport)
        mp.setattr(loop, "firmware_for", firmware_for)
        mp.setattr(loop, "firmware_process", firmware_process)
        mp.setattr(loop, "FaultLayer", fault_layer)
        mp.setattr(loop, "HilLoop", hil_loop)

    def run(self, name: str = SCEN, **kw: Any) -> dict[str, Any]:
        with pytest.raises(_BuiltError):
            run_hil(name, **kw)
        assert self.loop is not None
        return self.loop


@pytest.fixture
def rig(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Rig:
    return Rig(monkeypatch, tmp_path)


def _exe(path: Path) -> Path:
    path.write_text("#!/bin/sh\n")
    path.chmod(0o755)
    return path


class _Fw:
    name = "a board's firmware"


# ------------------------------------------------------------------------------------ refusals ----
def test_an_unknown_mode_or_fault_policy_is_refused_naming_it() -> None:
    with pytest.raises(UsageError, match=r"^unknown HIL mode 'fast'; known: lockstep, realtime$"):
        run_hil(SCEN, mode="fast", firmware=None)  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"^on_fault must be stop, clear or continue, not 'halt'$"):
        run_hil(SCEN, on_fault="halt", firmware=None)  # type: ignore[arg-type]


def test_faults_need_lockstep_and_a_firmware_the_runner_starts() -> None:
    msg = "faults need --mode lockstep: in real time the firmware's clock makes them unrepeatable"
    with pytest.raises(UsageError) as e:
        run_hil(SCEN, mode="realtime", firmware=_Fw(), faults="drop=0.1")  # type: ignore[arg-type]
    assert str(e.value) == msg
    msg = "faults need a firmware the runner starts (its restarts and exit counters are part of it)"
    with pytest.raises(UsageError) as e:
        run_hil(SCEN, firmware=None, faults="drop=0.1")
    assert str(e.value) == msg


def test_a_sample_and_faults_together_are_refused(tmp_path: Path) -> None:
    with pytest.raises(UsageError) as e:
        run_hil(SCEN, firmware=_Fw(), faults="drop=0.1", sample=tmp_path / "s.json")  # type: ignore[arg-type]
    assert str(e.value) == "--sample and --faults cannot be combined"


def test_the_odrive_profile_refusal_says_what_it_needs() -> None:
    with pytest.raises(UsageError) as e:
        run_hil("case3-matched", design=load_design(ODRIVE), firmware=None)
    assert str(e.value) == ("the odrive bus profile runs in lockstep with a firmware the runner starts, "
                            "without --sample (not built yet)")  # fmt: skip


def test_a_fault_spec_parsed_for_another_bus_profile_is_refused_naming_both() -> None:
    spec = FaultSpec.parse("drop=0.1", targets_for(load_design(ODRIVE).bus))
    with pytest.raises(UsageError) as e:
        run_hil(SCEN, firmware=_Fw(), faults=spec)  # type: ignore[arg-type]
    assert str(e.value) == "the fault spec was parsed for the odrive bus profile, the design has twmr"


def test_a_split_run_in_real_time_is_refused_with_the_split_rule(rig: Rig) -> None:
    with pytest.raises(UsageError, match="the split run is lockstep only"):
        run_hil(SCEN, mode="realtime", bus_server=_Guest())  # type: ignore[arg-type]


# ------------------------------------------------------------------------------- a plain run ----
def test_a_plain_run_defaults_socketcan_vcan0_fast_and_the_designs_own_firmware_build(rig: Rig) -> None:
    kw = rig.run()
    assert len(rig.transports) == 1  # no fault layer: no forger's connection
    t = rig.transports[0]
    assert (t["interface"], t["channel"], t["fast"], t["options"]) == ("socketcan", "vcan0", True, None)
    # the default firmware is the build of the scenario's variant of the design, started lockstep at its Ts
    assert len(rig.fw_for) == 1 and rig.fw_for[0].ts_s == 0.005
    assert rig.fw_process == [(rig.exe, "vcan0", "lockstep", 0.005)]
    assert isinstance(kw["firmware"], FirmwareProcess)
    assert kw["firmware"].name == str(rig.exe)
    assert kw["mode"] == "lockstep" and kw["timeout_s"] == 1.0 and kw["duration_s"] is None
    assert kw["progress"] is False and kw["telemetry"] is False
    assert kw["report"] is None
    p = kw["policy"]
    assert (p.on_fault, p.record_errors, p.stop_on_mismatch, p.restarts) == ("continue", False, False, [])
    assert kw["pl"].name == plant("table-5.1").name and kw["scen"].name == SCEN


def test_a_firmware_path_is_started_as_given_on_the_runs_channel_mode_and_period(rig: Rig, tmp_path: Path) -> None:
    exe = _exe(tmp_path / "my-fw")
    kw = rig.run(firmware=exe, mode="realtime", channel="vcan7", interface="virtual", fast=False,
                 design_path=TS20, telemetry=True, progress=True, timeout_s=0.25, duration_s=0.5)  # fmt: skip
    assert rig.fw_for == []
    assert rig.fw_process == [(exe, "vcan7", "realtime", 0.02)]
    assert kw["firmware"].name == str(exe)
    t = rig.transports[0]
    assert (t["interface"], t["channel"], t["fast"]) == ("virtual", "vcan7", False)
    assert kw["mode"] == "realtime"
    assert (kw["telemetry"], kw["progress"], kw["timeout_s"], kw["duration_s"]) == (True, True, 0.25, 0.5)


def test_an_endpoint_firmware_is_used_as_is_and_an_explicit_fault_policy_wins(rig: Rig) -> None:
    fw = _Fw()
    kw = rig.run(firmware=fw, on_fault="stop")
    assert rig.fw_process == [] and kw["firmware"] is fw
    assert kw["policy"].on_fault == "stop"


def test_a_run_that_fails_before_its_loop_exists_still_writes_its_frame_log_and_sidecar(
    rig: Rig, tmp_path: Path
) -> None:
    rig.frame_in_log = True
    log = tmp_path / "run.log"
    rig.run(firmware=None, interface="virtual", channel="c", log_path=log)
    assert log.exists()
    side = json.loads(sidecar_path(log).read_text())
    assert side["clock"] == "firmware" and side["firmware"] is None and side["faults"] is None


# ------------------------------------------------------------------------------- a faulted run ----
def test_a_faulted_run_gets_the_fault_layer_a_forger_a_report_and_the_stop_policy(rig: Rig, tmp_path: Path) -> None:
    ev = tmp_path / "events.jsonl"
    text = "burst[torque]=1s@0.3s,burst[clock]=50ms@0.4s,restart@0.6s+0.1s"
    kw = rig.run(firmware=_Fw(), faults=text, seed=5, events_path=ev, fast=False, interface="virtual", channel="c")
    assert len(rig.transports) == 2  # the loop's connection, then the forger's
    for t in rig.transports:
        assert (t["interface"], t["channel"], t["fast"], t["options"]) == ("virtual", "c", False, None)
    [(args, lkw)] = rig.layers
    spec = args[1]
    assert str(spec) == str(FaultSpec.parse(text))
    assert args[0].log is rig.transports[0]["log"]
    assert lkw["seed"] == 5 and lkw["events_path"] == ev
    assert isinstance(lkw["rogue"], _Bus) and lkw["rogue"].log is rig.transports[1]["log"]
    assert kw["bus"] is not args[0]  # the loop talks through the fault layer
    r = kw["report"]
    assert (r.spec, r.seed) == (str(spec), 5)
    # the first fault on what the firmware receives: the clock at 0.4 s (torque is the firmware's own frame)
    assert r.first_fault_t_s == 0.4
    p = kw["policy"]
    assert (p.on_fault, p.record_errors, p.stop_on_mismatch, p.restarts) == ("stop", True, True, [(0.6, 0.1)])


def test_a_faulted_run_defaults_seed_0_and_a_given_spec_is_used_as_given(rig: Rig) -> None:
    spec = FaultSpec.parse("burst[torque]=1s@0.3s")
    kw = rig.run(firmware=_Fw(), faults=spec, on_fault="clear")
    [(args, lkw)] = rig.layers
    assert args[1] is spec and lkw["seed"] == 0 and kw["report"].seed == 0
    assert kw["report"].first_fault_t_s is None  # only the firmware's torque is faulted
    assert kw["policy"].on_fault == "clear"


def test_an_odrive_faulted_run_parses_the_spec_against_the_odrive_targets(rig: Rig) -> None:
    kw = rig.run("case3-matched", design=load_design(ODRIVE), firmware=_Fw(), faults="burst[encoder]=15ms@0.5s")
    assert kw["report"].first_fault_t_s == 0.5
    assert rig.layers[0][0][1].table.profile == "odrive"


# ------------------------------------------------------------------------------ a sampled run ----
def test_a_sampled_run_takes_the_samples_plant_and_scenario(rig: Rig, monkeypatch: pytest.MonkeyPatch,
                                                            tmp_path: Path) -> None:  # fmt: skip
    got: list[tuple[Any, Any, Any]] = []
    pl2, scen2 = plant("table-5.1"), scenario("case3-matched")

    def load_sample(path: Any, pl: Any, scen: Any) -> tuple[Any, Any, Any]:
        got.append((path, pl, scen))
        return pl2, scen2, (0.0, 0.0, 0.0)

    monkeypatch.setattr(mcsample, "load_sample", load_sample)
    sample = tmp_path / "s.json"
    kw = rig.run(firmware=_Fw(), sample=sample)
    [(path, pl, scen)] = got
    assert path == sample and pl.name == "table-5.1" and scen.name == SCEN
    assert kw["pl"] is pl2 and kw["scen"] is scen2


# ------------------------------------------------------------------------------ a split run ----
class _Guest:
    def __init__(self) -> None:
        self.asked: list[Any] = []
        self.started: list[Any] = []

    def bus_options(self, connection: int = 0) -> dict[str, Any]:
        self.asked.append(connection)
        return {"connection": connection}

    def firmware(self, local: Any) -> _Fw:
        self.started.append(local)
        return _Fw()


def test_a_split_run_reaches_the_guests_bus_over_socketcand_and_starts_the_firmware_there(rig: Rig) -> None:
    guest = _Guest()
    kw = rig.run(bus_server=guest, faults="burst[torque]=1s@0.3s")
    assert guest.asked == [0, 1]
    [loop_bus, forger] = rig.transports
    assert (loop_bus["interface"], loop_bus["options"]) == ("socketcand", {"connection": 0})
    assert (forger["interface"], forger["options"]) == ("socketcand", {"connection": 1})
    [local] = guest.started
    assert isinstance(local, FirmwareProcess) and local.name == str(rig.exe)
    assert isinstance(kw["firmware"], _Fw)


# ------------------------------------------------------------------------------ a recorded run ----
class _Rec:
    def __init__(self) -> None:
        self.logs: list[str] = []
        self.closed: list[tuple[Any, Any]] = []

    def frame_log(self, channel: str) -> FrameLog:
        self.logs.append(channel)
        return FrameLog(channel)

    def close(self, exc: Any, done: Any) -> None:
        self.closed.append((exc, done))


def _recorders(monkeypatch: pytest.MonkeyPatch, ret: Any = None) -> list[tuple[tuple[Any, ...], dict[str, Any]]]:
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []

    def open_recorder(*a: Any, **kw: Any) -> Any:
        calls.append((a, kw))
        return ret

    monkeypatch.setattr(liveview, "open_recorder", open_recorder)
    return calls


def test_a_run_neither_recorded_nor_served_opens_no_recorder(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _recorders(monkeypatch)
    rig.run(firmware=None, interface="virtual", channel="c")
    assert calls == []


def test_the_recording_is_labelled_with_the_runs_scenario_plant_design_bus_and_firmware(
    rig: Rig, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls = _recorders(monkeypatch)
    path = tmp_path / "r.mcap"
    rig.run(firmware=_Fw(), interface="virtual", channel="c", record_path=path, live_port=0)
    [(a, meta)] = calls
    assert a == (path, 0, "127.0.0.1")
    df = loop.scenario_design(load_design(), scenario(SCEN))
    assert meta == {"scenario": SCEN, "plant": "table-5.1", "mode": "lockstep", "design_sha256": df.sha256(),
                    "ts_s": 0.005, "faults": None, "seed": 0, "interface": "virtual", "channel": "c",
                    "firmware": "a board's firmware"}  # fmt: skip


def test_a_recorded_faulted_run_against_a_board_names_its_faults_seed_and_external_firmware(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = _recorders(monkeypatch)
    with pytest.raises(UsageError):  # faults need a firmware the runner starts: refused before recording
        run_hil(SCEN, firmware=None, faults="drop=0.1", live_port=0)
    assert calls == []
    rig.run(firmware=None, interface="virtual", channel="c", live_port=5, live_host="::1", seed=3)
    [(a, meta)] = calls
    assert a == (None, 5, "::1")
    assert (meta["firmware"], meta["faults"], meta["seed"]) == ("external", None, 3)
    calls.clear()
    rig.layers.clear()
    rig.run(firmware=_Fw(), interface="virtual", channel="c", live_port=5, faults="drop=0.1", seed=3)
    [(a, meta)] = calls
    assert (meta["faults"], meta["seed"]) == (str(FaultSpec.parse("drop=0.1")), 3)


def test_a_recorders_log_takes_the_frames_from_the_first_on_and_it_is_closed_with_the_runs_end(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    rec = _Rec()
    _recorders(monkeypatch, rec)
    kw = rig.run(firmware=_Fw(), interface="virtual", channel="c", live_port=0)
    assert rec.logs == ["c"]
    assert kw["on_step"] is not None  # the recorder's hook
    [(exc, done)] = rec.closed
    assert isinstance(exc, _BuiltError) and done == {}


# ------------------------------------------------------------------ what a finished run writes ----


def test_a_finished_runs_sidecar_and_recording_say_what_ran_and_how_it_ended(tmp_path: Path) -> None:
    """The sidecar (what `twmr replay` rebuilds the run from) names every input of a plain run, with no fault spec
    or seed; the recording's result is the run's own counts. A short run on python-can's virtual bus with the
    model firmware."""
    from fakefw import ModelFirmware
    from twmr import __version__
    from twmr.control.designfile import scenario_design
    from twmr.fixedpoint.formats import fixed_point_design
    from twmr.hil.recording import METADATA_RESULT, info

    df = load_design()
    fx = fixed_point_design(scenario_design(df, scenario(SCEN)))
    ch = "mut-loop-e-finished"
    fw = ModelFirmware(fx, ch)
    log, rec = tmp_path / "run.log", tmp_path / "run.mcap"
    res = run_hil(SCEN, interface="virtual", channel=ch, firmware=fw, duration_s=0.05, log_path=log, record_path=rec)
    assert res.mismatches == 0 and res.steps == 11
    assert json.loads(sidecar_path(log).read_text()) == {
        "twmr_version": __version__, "scenario": SCEN, "plant": res.sim.plant, "mode": "lockstep",
        "design_sha256": df.sha256(), "design_source": df.source, "nominal": df.nominal, "ts_s": df.ts_s,
        "faults": None, "seed": None, "firmware": fw.name, "clock": "can", "duration_s": 0.05,
    }  # fmt: skip
    done = {k: json.loads(v) for k, v in info(rec).metadata[METADATA_RESULT].items()}
    assert done == {"steps": 11, "mismatches": 0, "deadline_misses": 0, "frames": done["frames"], "events": 0}
    assert done["frames"] == res.frames_sent + res.frames_received


def test_a_sampled_runs_imu_reads_the_samples_biases(monkeypatch: pytest.MonkeyPatch) -> None:
    """The firmware of a sampled run is fed IMU words that carry the sample's biases on the true state; the
    wheel channels are the unbiased model's. A short run on python-can's virtual bus with the model firmware."""
    from fakefw import ModelFirmware
    from twmr.control.designfile import scenario_design
    from twmr.fixedpoint.formats import fixed_point_design
    from twmr.sim.sensors import SensorModel

    bias = (0.01, -0.02, 0.03)
    monkeypatch.setattr(mcsample, "load_sample", lambda path, pl, scen: (pl, scen, bias))
    fx = fixed_point_design(scenario_design(load_design(), scenario(SCEN)))
    ch = "mut-loop-e-sampled"
    seen: list[tuple[Any, Any]] = []
    x = [0.05, -0.1, 0.2, 0.3, 0.4, -0.5]

    def on_step(hl: Any, k: int, t: float) -> None:
        if k == 0:
            s = hl.loop.sensors
            seen.append((s.measure(x, 0.0, 0.0), SensorModel.measure(s.inner, x, 0.0, 0.0)))

    run_hil(SCEN, interface="virtual", channel=ch, firmware=ModelFirmware(fx, ch), duration_s=0.02,
            sample="s.toml", on_step=on_step)  # fmt: skip
    [(biased, plain)] = seen
    assert (biased.pitch_raw, biased.pitch_rate_raw, biased.yaw_rate_raw) == (
        round((x[0] + bias[0]) * 8192), round((x[1] + bias[1]) * 1024), round((x[5] + bias[2]) * 1024)
    )
    assert biased._replace(pitch_raw=0, pitch_rate_raw=0, yaw_rate_raw=0) == plain._replace(
        pitch_raw=0, pitch_rate_raw=0, yaw_rate_raw=0
    )
