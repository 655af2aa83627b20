"""A live Foxglove view of a HIL run: foxglove-sdk's WebSocket server, fed without ever delaying the loop.

``LiveView`` is a ``twmr.hil.recording`` sink. The loop's hooks only append a
record to a bounded queue (a deque: ``append`` and ``len`` are atomic under
the GIL); when the queue is full the record is dropped and counted, so a
slow or absent viewer can never block a step. A publisher thread wakes every
``period_s``, decodes the records with the same ``Decoder`` as the MCAP
writer (same topics, same schemas, same payloads) and hands them to the
SDK's channels, whose server itself drops the oldest message per client
when a client's backlog fills. When no client is subscribed, the thread
discards the records without decoding them, and it publishes at most
``max_rate_hz`` steps (and frames per CAN ID) per simulated second: the
full-rate record is the MCAP file's job. Records whose topics no client
subscribes to are not decoded either (a Foxglove layout subscribes to the
topics its panels show; the shipped one to no ``/can/*`` topic), since in
the one-vCPU guest the publisher's CPU is the loop's (``cpu_s`` counts it).

The server binds to 127.0.0.1 unless told otherwise; ``url`` is the
Foxglove app link for it. It speaks the WebSocket subprotocol ``SUBPROTOCOL``
(``foxglove.sdk.v1``), the name the Foxglove app, Lichtblick and PlotJuggler's
Foxglove Bridge client offer today; no foxglove-sdk release answers the old name
``foxglove.websocket.v1`` (README, "Which subprotocol", has the sources).
Inside the vcan guest the server runs inside the guest, bound to the guest's
NIC address (``vm.GUEST_NET_ADDR``), and the host forwards a port of its own
to it (QEMU user-mode networking, ``vm.forward_port``); the host names that
address in ``ADVERTISE_ENV``, and the view announces it, not its own.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import urllib.parse
from collections import deque
from pathlib import Path
from typing import Any

from twmr.errors import UsageError
from twmr.hil.recording import (
    TOPIC_FRAMES,
    TOPIC_REFERENCE,
    TOPIC_SLIDING,
    TOPIC_STATE,
    TOPIC_TORQUE,
    Decoder,
    Recorder,
    Sink,
    _FrameRec,
    _StepRec,
    all_schemas,
    can_topic,
)
from twmr.wire import protocol as proto_mod

#: The WebSocket subprotocol foxglove-sdk's server accepts (its handshake refuses any other with HTTP 400).
SUBPROTOCOL = "foxglove.sdk.v1"
#: ``ADDR:PORT`` where a viewer reaches this server when it is not the address it binds (set by the host for a
#: view inside the vcan guest: the host's end of the forwarded port); the announced URL names it.
ADVERTISE_ENV = "TWMR_LIVE_ADVERTISE"


class LiveView(Sink):
    """The foxglove-sdk WebSocket server and its channels, with a publisher thread behind a bounded queue.

    Parameters
    ----------
    port : TCP port (0: any free port; ``port`` then tells which).
    host : address to bind (default localhost only).
    name : the server name Foxglove shows.
    queue_size : records held for the publisher before new ones are dropped.
    period_s : how often the publisher drains the queue. 4 times a second by default: in the one-vCPU
        guest each wake-up with a client connected costs the loop (the SDK's threads and the emulated network
        run on its vCPU), and draining at 4 Hz rather than 20 Hz halved the view's cost there
        (bench/bench_recording.py, ``live-layout-4hz``; docs/benchmarks.md). A viewer still gets every
        published sample, up to 0.25 s late.
    max_rate_hz : the most steps, and frames per CAN ID, published per simulated second; the rest are
        dropped before they are decoded (a viewer needs no more, and decoding every record in the
        publisher thread would take the loop's CPU: measured in bench/bench_recording.py). Events,
        HostCommand, FwStatus and FwRejects frames (the mode timeline, faults, rejections) always go.
    """

    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        *,
        name: str = "twmr",
        queue_size: int = 8192,
        period_s: float = 0.25,
        max_rate_hz: float = 20.0,
        announce: bool = True,
    ) -> None:
        import foxglove

        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self.ctx, capabilities=[foxglove.Capability.Time]
            )
        except Exception as exc:  # the SDK raises its own error type on a busy port or a bad address
            raise UsageError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.host = host
        self.port = int(self.server.port)
        self.forwarded_from = os.environ.get(ADVERTISE_ENV) or None
        codec = proto_mod.protocol()
        self.channels = {t: foxglove.Channel(t, schema=s, context=self.ctx) for t, s in all_schemas(codec).items()}
        self.codec = codec
        self._raw = [self.channels[TOPIC_FRAMES]]
        self.decoder = Decoder(codec)
        self.t0_s = time.time()
        self.queue: deque[tuple[str, Any]] = deque()
        self.queue_size = queue_size
        self.period_s = period_s
        self.dropped = 0
        self.min_dt_s = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0
        self._last_t: dict[object, float] = {}
        self._always = {proto_mod.HOST_COMMAND_ID, proto_mod.FW_STATUS_ID, proto_mod.FW_REJECTS_ID}
        self.published = 0
        self.cpu_s = 0.0  #: CPU time of the publisher thread so far (time.thread_time)
        self._step_topics = [self.channels[t] for t in (TOPIC_STATE, TOPIC_REFERENCE, TOPIC_TORQUE, TOPIC_SLIDING)]
        # A frame's own topics: the raw one and its decoded signals (the Decoder's names); the _always IDs
        # also feed the mode and event topics, so they are decoded whoever listens.
        self._frame_topics = {
            m.frame_id: [self.channels[TOPIC_FRAMES], *([self.channels[can_topic(n)]] if can_topic(n) in self.channels
                                                        else [])]
            for n, m in codec.messages.items()
        }  # fmt: skip
        self._last_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="twmr-liveview", daemon=True)
        self._thread.start()
        if announce:
            where = f"ws://{self.address}"
            if self.forwarded_from:
                where += f" (forwarded to the guest's {host}:{self.port})"
            print(f"twmr: live view on {where} — open {self.url}", file=sys.stderr, flush=True)

    @property
    def address(self) -> str:
        """``ADDR:PORT`` a viewer connects to: the bound one, or the host's end of a forward (``ADVERTISE_ENV``)."""
        host = f"[{self.host}]" if ":" in self.host else self.host  # an IPv6 literal, as URLs write it
        return self.forwarded_from or f"{host}:{self.port}"

    @property
    def url(self) -> str:
        """The Foxglove app link that opens this server (at ``address``) as a data source."""
        ws = f"ws://{self.address}"
        app = self.server.app_url()
        if app is None:
            return ws
        if not self.forwarded_from:
            return str(app)
        # The SDK's link names the bound address; keep its form, point its ds.url at the forward.
        parts = urllib.parse.urlsplit(app)
        query = [(k, ws if k == "ds.url" else v) for k, v in urllib.parse.parse_qsl(parts.query)]
        return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))

    # ------------------------------------------------------------ loop side ----
    def open(self, t0_s: float) -> None:
        self.t0_s = t0_s
        self.decoder.t0_s = t0_s

    def _put(self, item: tuple[str, Any]) -> None:
        if len(self.queue) >= self.queue_size:
            self.dropped += 1
        else:
            self.queue.append(item)

    def frame(self, rec: _FrameRec) -> None:
        self._put(("f", rec))

    def frames(self, t_s: float | None, records: list[tuple[float, int, bytes, bool]]) -> None:
        self._put(("F", (t_s, records)))  # a step's frames: one queue entry, split by the publisher

    def step(self, rec: _StepRec) -> None:
        self._put(("s", rec))

    def event(self, t_s: float, kind: str, detail: str) -> None:
        self._put(("e", (t_s, kind, detail)))

    # ------------------------------------------------------- publisher side ----
    def _subscribed(self) -> bool:
        return any(ch.has_sinks() for ch in self.channels.values())

    @staticmethod
    def _wanted(channels: list[Any]) -> bool:
        return any(ch.has_sinks() for ch in channels)

    def _due(self, key: object, t: float) -> bool:
        """Rate limit: is a record of ``key`` at simulated time ``t`` due (``max_rate_hz``)?"""
        last = self._last_t.get(key)
        if last is not None and 0 <= t - last < self.min_dt_s:
            return False
        self._last_t[key] = t
        return True

    def _publish(self, item: tuple[str, Any], frame_ids: set[int] | None = None, steps: bool = True) -> None:
        """Decode and send one queued record. ``frame_ids``: the IDs whose frames some client wants (None: all);
        ``steps``: whether one wants the step topics (both found once per drain: see ``_drain``)."""
        kind, rec = item
        if kind == "F":
            t_sim, records = rec
            for bus, fid, data, is_rx in records:
                if frame_ids is None or fid in frame_ids:
                    self._publish(("f", (t_sim, bus, fid, data, is_rx)))
            return
        if kind == "f":
            t_sim, bus, fid, data, is_rx = rec
            if frame_ids is not None and fid not in frame_ids:
                return
            t = bus - self.t0_s if t_sim is None else t_sim
            if fid not in self._always and not self._due(fid, t):
                return
            msgs = self.decoder.frame(t, bus, fid, data, is_rx)
        elif kind == "s":
            t = rec[0]
            if not steps or not self._due("step", t):
                return
            msgs = self.decoder.step(rec)
        else:
            t = rec[0]
            msgs = self.decoder.event(*rec)
        ns = max(0, round((self.t0_s + t) * 1e9))
        self._last_ns = ns
        for topic, payload in msgs:
            ch = self.channels[topic]
            if ch.has_sinks():
                ch.log(json.dumps(payload).encode(), log_time=ns)
                self.published += 1

    def _drain(self) -> None:
        q = self.queue
        if not self._subscribed():
            q.clear()  # nobody watches: nothing to decode
            return
        # Who wants what, once per drain rather than per record (each check is a call into the SDK, and a
        # step brings five frames). Frames of IDs outside the DBC appear on the raw topic only.
        frame_ids = {fid for fid, chs in self._frame_topics.items() if self._wanted(chs)} | self._always
        wanted = None if self._wanted(self._raw) else frame_ids
        steps = self._wanted(self._step_topics)
        n = len(q)
        for _ in range(n):
            self._publish(q.popleft(), wanted, steps)
        if n:
            self.server.broadcast_time(self._last_ns)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            c0 = time.thread_time()
            self._drain()
            self.cpu_s += time.thread_time() - c0
        self._drain()

    def close(self) -> None:
        """Publish what is queued, stop the thread and the server."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()


def open_recorder(
    path: Path | None,
    live_port: int | None = None,
    live_host: str = "127.0.0.1",
    **metadata: object,
) -> Recorder | None:
    """The Recorder of a run (None when neither a file nor a live view is asked for)."""
    if path is None and live_port is None:
        return None
    sinks: list[Sink] = []
    if live_port is not None:
        sinks.append(LiveView(live_port, live_host, name=f"twmr hil {metadata.get('scenario', '')}".strip()))
    return Recorder(path, metadata, sinks=sinks)
