"""The one HIL loop on the ODrive bus profile, host side: the real C core (in-process) on a python-can virtual
bus, simulated ODrive axes and the raw IMU model in the loop, every firmware frame predicted by the one oracle."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import can
import numpy as np
import pytest

from twmr.control.designfile import DesignFile, load_design
from twmr.errors import UsageError
from twmr.hil.firmware import ExitSummary
from twmr.hil.loop import run_hil
from twmr.target import inproc, verify
from twmr.wire import odrive
from twmr.wire import protocol as proto_mod

REPO = Path(__file__).resolve().parents[1]
DESIGN = REPO / "design" / "odrive.toml"
_channels = itertools.count()


class InprocOnBus:
    """The compiled core (this design's profile) as a bus node: a thread feeds it what the port filter passes."""

    def __init__(self, library: Path, design: DesignFile, channel: str) -> None:
        self.core = inproc.InProcessFirmware(library)
        self.channel = channel
        nodes = (design.bus.left_node_id, design.bus.right_node_id)
        self.passes = lambda fid: fid & proto_mod.ID_BLOCK_MASK == proto_mod.ID_BLOCK_BASE or fid >> 5 in nodes
        self.name = f"in-process core on virtual:{channel}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        for f, d in frames:
            self._bus.send(can.Message(arbitration_id=f, data=d, is_extended_id=False))

    def start(self) -> None:
        self._stop.clear()
        self._bus = can.Bus(interface="virtual", channel=self.channel)
        self._send(self.core.start())
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.02)
            if msg is None or msg.is_extended_id or msg.is_remote_frame or not self.passes(msg.arbitration_id):
                continue
            self._send(self.core.send(msg.arbitration_id, bytes(msg.data)))
        self._bus.shutdown()

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _end(self, status: int) -> ExitSummary:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        return ExitSummary(status, self.core.summary()["rejects"], "")

    def kill(self) -> ExitSummary:
        return self._end(-9)

    def stop(self) -> ExitSummary:
        return self._end(0)

    def describe_exit(self) -> str:
        return "in-process core stopped"


@pytest.fixture(scope="module")
def design() -> DesignFile:
    return load_design(DESIGN)


@pytest.fixture(scope="module")
def library(design: DesignFile, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return inproc.build(cfg_dir=verify.config_dir(design), build_dir=tmp_path_factory.mktemp("odrive-hil"))


def test_case3_on_the_odrive_bus_predicts_every_frame_and_balances(library: Path, design: DesignFile) -> None:
    ch = f"hil-odrive-{next(_channels)}"
    fw = InprocOnBus(library, design, ch)
    res = run_hil("case3-matched", design=design, interface="virtual", channel=ch, firmware=fw, duration_s=1.0,
                  telemetry=True)  # fmt: skip
    assert res.mismatches == 0, res.mismatch_examples
    assert res.steps == 201 and res.fell_t_s is None
    assert res.final_status["mode"] == proto_mod.Mode.IDLE and res.final_status["fault"] == 0
    assert np.abs(res.x[:, 0]).max() <= 0.3 + 1e-9 and abs(res.x[-1, 0]) < 0.1  # released at 0.3 rad, caught
    assert np.abs(res.u).max() > 0.1  # the axes applied the firmware's torque to the plant
    # every period: 2 encoder estimates + 1 IMU Sample + SimClock, heartbeats every 100 ms, over 400 + 201 periods
    assert res.frames_sent > 3 * (400 + 201)
    assert fw.core.f32_rejects() == dict.fromkeys(("nan", "inf", "denormal", "range"), 0)


def test_the_odrive_profile_refuses_what_it_cannot_run_yet(design: DesignFile) -> None:
    with pytest.raises(UsageError, match="odrive"):
        run_hil("case3-matched", design=design, interface="virtual", channel="x", firmware=None)
    assert odrive.NODE_ID_MAX == 0x3F
