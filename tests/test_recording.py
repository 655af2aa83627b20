"""MCAP recordings and the live Foxglove view, on synthetic runs fed through the Recorder's hooks (no bus needed).

The vcan suite (tests/test_recording_vcan.py) records real HIL runs.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest

from twmr.errors import UsageError
from twmr.hil.foxglove_layout import LAYOUT_PATH, layout_json
from twmr.hil.liveview import SUBPROTOCOL, LiveView
from twmr.hil.recording import (
    METADATA_RESULT,
    METADATA_RUN,
    TOPIC_EVENTS,
    TOPIC_FRAMES,
    TOPIC_MODE,
    TOPIC_STATE,
    Recorder,
    Sink,
    all_schemas,
    convert,
    info,
    iter_json,
    read_frames,
    read_sim,
)
from twmr.wire import protocol as proto

TS_S = 0.005
META = {"scenario": "case3-matched", "plant": "table-5.1", "ts_s": TS_S, "design_sha256": "ab" * 32, "seed": 3}


def synthetic_run(rec: Recorder, steps: int = 200, *, fault_at: int | None = None) -> None:
    """What the HIL loop does to a Recorder: frames through its FrameLog, a step per period, a mismatch event."""
    codec = proto.protocol()
    log = rec.frame_log("vcan0")
    log.add(time.time(), proto.HOST_COMMAND_ID, codec.encode_command(0, proto.ModeRequest.ENABLE, 0, 0), False)
    log.add(time.time(), proto.FW_STATUS_ID, codec.encode_status(0, proto.Mode.RUN, 0, 0, 0, 0), True)
    xs = np.zeros((steps, 6))
    refs = np.zeros((steps, 6))
    for k in range(steps):
        c = k % 15
        log.add(time.time(), proto.SIM_CLOCK_ID, codec.encode_clock(c, k), False)
        for fid, data in zip(proto.SENSOR_IDS, codec.encode_sensors(c, k, 2, 3, 4, 5, 6, 7), strict=True):
            log.add(time.time(), fid, data, False)
        log.add(time.time(), proto.TORQUE_COMMAND_ID, codec.encode_torque(c, c, 256, -256, k), True)
        xs[k] = np.sin(k * TS_S) * np.arange(1, 7)
        refs[k, 2] = 0.5
        rec.step(k * TS_S, xs[k], (1.0, -1.0), (1.0, -1.0), (0.01 * k, -0.01 * k), None, refs[k])
        if k == steps // 2:
            rec.event(k * TS_S, "mismatch", f"step {k}: expected 00, got 01")
        if fault_at == k:
            log.add(
                time.time(),
                proto.FW_STATUS_ID,
                codec.encode_status(1, proto.Mode.FAULT, proto.Fault.TILT_LIMIT, k, 0, 0),
                True,
            )
    log.add(time.time(), proto.HOST_COMMAND_ID, codec.encode_command(1, proto.ModeRequest.DISABLE, 0, 0), False)
    log.add(time.time(), proto.FW_STATUS_ID, codec.encode_status(2, proto.Mode.IDLE, 0, 0, 0, 0), True)
    log.add(time.time(), proto.FW_REJECTS_ID, codec.encode_rejects(3, (0, 0, 2, 0, 0, 0)), True)
    if rec.path is not None:
        log.write(rec.path.with_suffix(".log"))


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    rec = Recorder(path, META)
    synthetic_run(rec, fault_at=150)
    rec.close(result={"steps": 200, "mismatches": 1})
    return path


def test_every_channel_has_a_jsonschema_and_the_run_metadata_is_recorded(recording: Path) -> None:
    from mcap.reader import make_reader

    with recording.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object", ch.topic
    rec = info(recording)
    # A channel is written when its first message is (FwTelemetry: none in a run without telemetry).
    assert {TOPIC_FRAMES, TOPIC_STATE, TOPIC_EVENTS, TOPIC_MODE, "/can/Imu"} <= set(rec.schemas)
    assert set(rec.schemas) <= set(all_schemas(proto.protocol()))
    assert rec.schemas[TOPIC_EVENTS] == "foxglove.Log"
    run = rec.metadata[METADATA_RUN]
    assert run["scenario"] == "case3-matched" and run["ts_s"] == "0.005" and run["seed"] == "3"
    assert run["design_sha256"] == "ab" * 32 and run["twmr_version"]
    assert rec.metadata[METADATA_RESULT]["mismatches"] == "1"


def test_frame_counts_equal_the_candump_logs_and_frames_read_back_byte_for_byte(recording: Path) -> None:
    logged = list(can.LogReader(str(recording.with_suffix(".log"))))
    got = list(read_frames(recording))
    assert info(recording).counts[TOPIC_FRAMES] == len(logged) == len(got) == 2 + 200 * 5 + 4
    for a, b in zip(logged, got, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.is_rx) == (b.arbitration_id, bytes(b.data), b.is_rx)
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
    per_message = info(recording).counts
    assert per_message["/can/Imu"] == per_message["/can/TorqueCommand"] == 200


def test_timestamps_are_monotonic_per_channel_and_on_the_simulated_timeline(recording: Path) -> None:
    last: dict[str, int] = {}
    for topic, log_ns, _pub, _m in iter_json(recording):
        assert log_ns >= last.get(topic, 0), topic
        last[topic] = log_ns
    states = [(lt, m) for _t, lt, _p, m in iter_json(recording, [TOPIC_STATE])]
    t0 = states[0][0]
    assert [round((lt - t0) * 1e-9, 6) for lt, _ in states[:3]] == [0.0, 0.005, 0.01]
    assert [m["t_s"] for _, m in states[:3]] == [0.0, 0.005, 0.01]


def test_mode_changes_faults_rejections_and_mismatches_are_events(recording: Path) -> None:
    msgs = [m["message"] for _t, _l, _p, m in iter_json(recording, [TOPIC_EVENTS])]
    assert "request: host requests ENABLE" in msgs and "request: host requests DISABLE" in msgs
    assert "mode: firmware mode RUN" in msgs and "mode: firmware mode FAULT" in msgs
    assert "fault: firmware fault TILT_LIMIT" in msgs
    assert any(m.startswith("mismatch: step 100") for m in msgs)
    assert any(m.startswith("rejection: firmware rejected frames: BadCrc 2") for m in msgs)
    modes = [m["mode_name"] for _t, _l, _p, m in iter_json(recording, [TOPIC_MODE])]
    assert modes == ["RUN", "FAULT", "IDLE"]


def test_the_recorded_trajectory_reads_back_for_the_metric_tables(recording: Path) -> None:
    sim = read_sim(recording)
    assert sim.scenario == "case3-matched" and sim.x.shape == (200, 6)
    np.testing.assert_allclose(sim.x[10], np.sin(10 * TS_S) * np.arange(1, 7))
    assert sim.x_ref[0, 2] == 0.5 and sim.u[0].tolist() == [1.0, -1.0]


def test_a_frame_log_converts_to_mcap_with_the_same_frames(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "converted.mcap"
    n = convert(recording.with_suffix(".log"), out)
    assert n == info(recording).counts[TOPIC_FRAMES] == info(out).counts[TOPIC_FRAMES]
    assert [bytes(m.data) for m in read_frames(out)] == [bytes(m.data) for m in read_frames(recording)]
    assert info(out).counts.get(TOPIC_STATE, 0) == 0
    with pytest.raises(UsageError, match="no plant state"):
        read_sim(out)


def test_a_recording_must_be_an_mcap_file(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"\.mcap"):
        Recorder(tmp_path / "run.log", META)
    with pytest.raises(UsageError, match="not an MCAP file"):
        (tmp_path / "bad.mcap").write_bytes(b"not mcap")
        info(tmp_path / "bad.mcap")


def test_an_error_that_ends_the_run_is_a_fatal_event_and_the_file_is_still_written(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap", META)
    synthetic_run(rec, steps=5)
    rec.close(RuntimeError("timeout: no TorqueCommand for step 5"))
    logs = [m for _t, _l, _p, m in iter_json(tmp_path / "r.mcap", [TOPIC_EVENTS])]
    assert logs[-1]["level"] == 5 and "timeout" in logs[-1]["message"]


def test_the_shipped_foxglove_layout_is_the_generated_one_and_uses_recorded_topics() -> None:
    regen = "regenerate: python -m twmr.hil.foxglove_layout > " + str(LAYOUT_PATH)
    assert LAYOUT_PATH.read_text() == layout_json(), regen
    topics = set(all_schemas(proto.protocol()))
    text = LAYOUT_PATH.read_text()
    used = {v.split(".")[0] for v in _values(json.loads(text))}
    assert used and used <= topics, used - topics


def _values(node: object) -> list[str]:
    if isinstance(node, dict):
        out = [node["value"]] if isinstance(node.get("value"), str) else []
        return out + [v for x in node.values() for v in _values(x)]
    if isinstance(node, list):
        return [v for x in node for v in _values(x)]
    return []


# ------------------------------------------------------------------------ live view ----
class _Collect(Sink):
    """A live sink that keeps what it is handed."""

    def __init__(self) -> None:
        self.batches: list[tuple[float | None, list[tuple[float, int, bytes, bool]]]] = []
        self.steps = 0

    def frames(self, t_s: float | None, records: list[tuple[float, int, bytes, bool]]) -> None:
        self.batches.append((t_s, list(records)))

    def step(self, rec: object) -> None:
        self.steps += 1


def test_a_live_sink_gets_every_frame_once_in_one_batch_per_step_stamped_like_the_file() -> None:
    sink = _Collect()
    rec = Recorder(None, META, sinks=[sink])
    synthetic_run(rec, steps=30, fault_at=10)
    rec.close()
    live = [(t, *r) for t, batch in sink.batches for r in batch]
    assert live == rec.all_frames()  # every frame, in order, with the simulated time the MCAP gives it
    assert len(sink.batches) == 30 + 1 and sink.steps == 30  # one per step, plus what came after the last step
    assert [t for t, _ in sink.batches[:3]] == [0.0, TS_S, 2 * TS_S]


def test_a_full_live_queue_drops_records_instead_of_blocking() -> None:
    lv = LiveView(0, queue_size=10, period_s=3600, announce=False)  # the publisher never drains during the test
    try:
        t0 = time.perf_counter()
        for k in range(10_000):
            lv.step((k * TS_S, (0,) * 6, (0, 0), (0, 0), (0, 0), None, (0,) * 6))
        dt = time.perf_counter() - t0
        assert len(lv.queue) == 10 and lv.dropped == 10_000 - 10
        assert dt < 1.0  # 10^4 hooks: a bounded append each, never a wait
    finally:
        lv.close()


async def _watch(
    port: int, topics: set[str], want: int, on_done: Callable[[], object] | None = None
) -> tuple[dict[str, dict], dict[str, list[dict]]]:
    """A Foxglove WebSocket client offering only ``foxglove.sdk.v1`` (as PlotJuggler's Foxglove Bridge client
    does): read the advertisement, subscribe to ``topics``, collect ``want`` messages. ``on_done`` is called as
    the last of them arrives (the close handshake after it may take seconds: ask there whether the run goes on)."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == "foxglove.sdk.v1" == SUBPROTOCOL
        channels: dict[str, dict] = {}
        got: dict[str, list[dict]] = {t: [] for t in topics}
        by_sub: dict[int, str] = {}
        async with asyncio.timeout(30):
            while not topics <= set(channels):
                msg = await ws.recv()
                if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                    channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
            subs = [{"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(sorted(topics))]
            by_sub = {s["id"]: t for s, t in zip(subs, sorted(topics), strict=True)}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            while sum(len(v) for v in got.values()) < want or not all(got.values()):
                msg = await ws.recv()
                if isinstance(msg, bytes) and msg[0] == 0x01:  # MessageData: op, subscription id, log time, payload
                    sub_id, _log_ns = struct.unpack_from("<IQ", msg, 1)
                    got[by_sub[sub_id]].append(json.loads(msg[13:]))
            if on_done is not None:
                on_done()
        return channels, got


async def _watch_when_up(
    port: int, topics: set[str], want: int, tries: int = 300, on_done: Callable[[], object] | None = None
) -> tuple[dict, dict]:
    """``_watch``, retried until the server answers: it starts with the run (and through a port forwarded into
    the guest, QEMU accepts the connection here and closes it while nothing listens there yet)."""
    import websockets

    for _ in range(tries):
        try:
            return await _watch(port, topics, want, on_done)
        except (OSError, EOFError, websockets.exceptions.InvalidHandshake, websockets.exceptions.ConnectionClosed):
            await asyncio.sleep(0.1)
    raise AssertionError(f"no live view on port {port}")


def test_live_view_advertises_the_channels_and_streams_a_running_recorder() -> None:
    lv = LiveView(0, announce=False)
    rec = Recorder(None, META, sinks=[lv])
    stop = threading.Event()

    def feed() -> None:  # the loop: a synthetic run, again and again, until the client has seen enough
        while not stop.is_set():
            synthetic_run(rec, steps=50)
            time.sleep(0.01)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        channels, got = asyncio.run(_watch(lv.port, {TOPIC_STATE, TOPIC_FRAMES, TOPIC_EVENTS}, 50))
    finally:
        stop.set()
        feeder.join(10)
        rec.close()
    assert set(channels) == set(all_schemas(proto.protocol()))
    assert channels[TOPIC_EVENTS]["schemaName"] == "foxglove.Log" and channels[TOPIC_STATE]["encoding"] == "json"
    assert {"t_s", "tilt_rad"} <= set(got[TOPIC_STATE][0]) and got[TOPIC_FRAMES][0]["direction"] in ("tx", "rx")
    assert lv.published >= 50


def test_the_live_view_decodes_only_what_a_client_subscribes_to() -> None:
    """A layout's client (the shipped one: /hil/*, no /can/*) costs no cantools decode of the sensor frames;
    the frames that feed the mode and event topics are decoded all the same; a /can/<Message> topic alone
    streams its signals."""
    lv = LiveView(0, announce=False, max_rate_hz=0)  # no rate limit: every record counts
    decoded: list[int] = []
    frame = lv.decoder.frame

    def counting(t_s: float, bus_s: float, fid: int, data: bytes, is_rx: bool) -> list:
        decoded.append(fid)
        return frame(t_s, bus_s, fid, data, is_rx)

    lv.decoder.frame = counting  # type: ignore[method-assign]
    rec = Recorder(None, META, sinks=[lv])
    stop = threading.Event()

    def feed() -> None:
        while not stop.is_set():
            synthetic_run(rec, steps=20)
            time.sleep(0.01)

    imu = f"/can/{proto.protocol().db.get_message_by_frame_id(proto.SENSOR_IDS[0]).name}"
    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        _channels, got = asyncio.run(_watch(lv.port, {TOPIC_STATE, TOPIC_EVENTS}, 40))
        assert got[TOPIC_STATE] and got[TOPIC_EVENTS]
        assert decoded and set(decoded) <= {proto.HOST_COMMAND_ID, proto.FW_STATUS_ID, proto.FW_REJECTS_ID}
        _channels, got = asyncio.run(_watch(lv.port, {imu}, 10))
        assert {"bus_time"} < set(got[imu][0])  # its signals, decoded
    finally:
        stop.set()
        feeder.join(10)
        rec.close()
    assert proto.SENSOR_IDS[0] in decoded


def test_the_live_view_refuses_the_old_subprotocol_name_alone() -> None:
    """The fact README "Which subprotocol" documents: foxglove-sdk's handshake answers a client that offers
    only ``foxglove.websocket.v1`` (old Foxglove Studio releases; Lichtblick before its PR #819) with HTTP 400.
    If an SDK release starts accepting it, this fails and the README's compatibility note must change."""
    import websockets

    lv = LiveView(0, announce=False)

    async def connect_old() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{lv.port}", subprotocols=["foxglove.websocket.v1"]):  # type: ignore[list-item]
            pass

    try:
        with pytest.raises(websockets.exceptions.InvalidStatus, match="HTTP 400"):
            asyncio.run(connect_old())
    finally:
        lv.close()


def test_twmr_convert_and_replay_read_recordings(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from twmr.cli import main

    out = tmp_path / "c.mcap"
    assert main(["convert", str(recording.with_suffix(".log")), str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == info(recording).counts[TOPIC_FRAMES]
    assert main(["convert", str(recording.with_suffix(".log")), str(tmp_path / "c.txt")]) == 2
    assert "must be an .mcap" in capsys.readouterr().err
    # The recording names a design this tree does not have: replay refuses it in one line.
    assert main(["replay", str(recording), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made with design abababababab" in err[0]
    # With this tree's design (synthetic torques: mismatches expected, the metrics are the point).
    from twmr.control.designfile import load_design
    from twmr.hil.loop import scenario_design
    from twmr.sim.scenarios import scenario

    own = tmp_path / "own.mcap"
    rec = Recorder(own, {**META, "design_sha256": scenario_design(load_design(), scenario("case3-matched")).sha256()})
    synthetic_run(rec, fault_at=150)
    rec.close(result={"steps": 200, "mismatches": 1})
    main(["replay", str(own), "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rep["frames"] == info(own).counts[TOPIC_FRAMES]
    assert set(rep["metrics"]["states"]) >= {"tilt", "position", "yaw"}
