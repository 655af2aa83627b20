"""MCAP recordings and the live Foxglove view of real HIL runs over vcan0 with the C firmware.

Runs inside the guest kernel (``make test-guest``); the live view is served
inside the guest too, and the WebSocket client of these tests connects to it
there. tests/test_recording_guest.py watches a guest run from the host,
through the forwarded port.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from conftest import VCAN_CHANNEL
from test_recording import _watch_when_up
from twmr.errors import SimulationDiverged
from twmr.hil.loop import HilResult, run_hil
from twmr.hil.recording import TOPIC_FRAMES, TOPIC_STATE, TOPIC_TORQUE, info, iter_json, read_sim
from twmr.hil.replay import replay

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("vcan_firmware")]


def test_a_recorded_hil_run_reads_back_with_the_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    mcap_path, log_path = tmp_path / "run.mcap", tmp_path / "run.log"
    res = run_hil("case1-tilt-position", channel=VCAN_CHANNEL, duration_s=1.0, log_path=log_path, record_path=mcap_path)
    assert res.mismatches == 0
    with mcap_path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            assert ch.schema_id != 0 and summary.schemas[ch.schema_id].encoding == "jsonschema", ch.topic
        last: dict[int, int] = {}
        for _schema, ch, msg in reader.iter_messages(log_time_order=False):
            assert msg.log_time >= last.get(ch.id, 0), f"{ch.topic} goes back in time"
            last[ch.id] = msg.log_time
    rec = info(mcap_path)
    candump = list(can.LogReader(str(log_path)))
    assert rec.counts[TOPIC_FRAMES] == len(candump) == res.frames_sent + res.frames_received
    assert rec.counts[TOPIC_STATE] == rec.counts[TOPIC_TORQUE] == res.steps
    assert rec.metadata["twmr.run"]["design_sha256"] == res.design_sha256
    assert replay(mcap_path).compared == res.steps + 1 and replay(mcap_path).mismatches == 0  # + DISABLE's zero
    sim = read_sim(mcap_path)
    assert (sim.x == res.x).all() and (sim.u == res.u).all()
    bus_times = [m["bus_time"]["sec"] + m["bus_time"]["nsec"] * 1e-9 for *_, m in iter_json(mcap_path, [TOPIC_FRAMES])]
    assert bus_times == pytest.approx([m.timestamp for m in candump], abs=1e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_websocket_client_watches_a_running_hil_run(mode: str) -> None:
    port = _free_port()
    out: dict[str, HilResult | BaseException] = {}
    running: list[bool] = []

    def run() -> None:
        try:
            out["res"] = run_hil("case1-rates", channel=VCAN_CHANNEL, mode=mode, duration_s=6.0, live_port=port)  # type: ignore[arg-type]
        except BaseException as exc:
            out["res"] = exc

    th = threading.Thread(target=run)
    th.start()
    try:
        channels, got = asyncio.run(
            _watch_when_up(port, {TOPIC_STATE, TOPIC_FRAMES}, 20, on_done=lambda: running.append(th.is_alive()))
        )
    finally:
        th.join(120)
    res = out["res"]
    # In realtime the emulated guest on a loaded host cannot keep 200 steps/s: missed deadlines hold the
    # torque, the firmware's own clock runs on (frames then differ from the twin's), the robot may fall,
    # which ends the run (SimulationDiverged). The view must stream all the same: that is this test.
    if mode == "lockstep":
        assert isinstance(res, HilResult), res
        assert res.mismatches == 0
    else:
        assert isinstance(res, HilResult | SimulationDiverged), res
    # Asked as the messages arrived, not after the client's close handshake (a CI run saw the run end first).
    assert running[:1] == [True], "the messages must arrive while the run goes on"
    assert TOPIC_STATE in channels and channels[TOPIC_STATE]["schemaName"] == "twmr.PlantState"
    assert got[TOPIC_STATE] and {"t_s", "tilt_rad"} <= set(got[TOPIC_STATE][0])


def test_twmr_hil_live_prints_the_url_and_serves_the_run() -> None:
    port = _free_port()
    cmd = [sys.executable, "-m", "twmr.cli", "hil", "case1-rates", "--duration", "4", "--vm", "never",
           "--channel", VCAN_CHANNEL, "--live", str(port), "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        assert proc.stderr is not None
        t_end = time.monotonic() + 120
        line = ""
        while "live view" not in line and time.monotonic() < t_end:
            line = proc.stderr.readline()
        assert f"ws://127.0.0.1:{port}" in line and "app.foxglove.dev" in line, line
        _channels, got = asyncio.run(_watch_when_up(port, {TOPIC_STATE}, 5))
        assert got[TOPIC_STATE]
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0 and json.loads(out)["mismatches"] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
