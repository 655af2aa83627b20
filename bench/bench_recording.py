"""Benchmark: what an MCAP recording and a live Foxglove subscriber cost a lockstep HIL run, in steps/s.

    .venv/bin/python bench/bench_recording.py [--scenario case3-matched] [--duration 5] [--repeats 3]
                                              [--client host|guest]

In one process (natively where this kernel has vcan0, else inside the vcan
guest kernel, and it says which) it runs the same lockstep scenario
``repeats`` times in each of three configurations, interleaved so that the
machine's load of the moment hits all of them alike:

- ``plain``: no recording (the baseline);
- ``record``: ``record_path=...mcap`` (the hooks during the run; the MCAP is
  written at the end, its time is reported separately as ``close_s``);
- ``live``: ``live_port=...`` with a Foxglove WebSocket client in a separate
  process subscribed to every channel, counting what it receives. Inside the
  guest the client runs on the host by default (``--client host``, the real
  deployment: the viewer is not on the loop's CPU): the guest boots with a
  host port forwarded to its NIC (``twmr.hil.vm.forward_port``, as
  ``twmr hil --live`` does), the view listens there, and the host's client
  connects to 127.0.0.1:PORT whenever the guest says a live run starts (a
  file in the shared folder), so the other runs see no connection attempts.
  ``--client guest`` runs the client in the guest, beside the loop.

It prints the median steps/s of each, the cost in % of the baseline (from the
medians, and the median of each round's own ratio to its plain run), the live
view's publisher CPU time in % of the run's wall time (``LiveView.cpu_s``), and
the load average (``/proc/loadavg``) before and after (the guest's and the
host's). ``live`` subscribes to every channel; ``live-layout`` to the topics
of the shipped Foxglove layout, as Foxglove does when it opens the view with it;
``live-idle`` serves the view with no client (the server's and the publisher's
fixed cost).
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "host"))

from twmr.hil import vm as vm  # noqa: E402

SUBSCRIBER = r"""
import asyncio, json, sys, websockets
print("ready", flush=True)
async def main(port, out):
    n = 0
    ws = None
    for _ in range(600):
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}",
                                          subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"])
            break
        except OSError:
            await asyncio.sleep(0.05)
    async with ws:
        subs = []
        try:
            while True:
                msg = await ws.recv()
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m["op"] == "advertise":
                        chs = [c for c in m["channels"] if topics is None or c["topic"] in topics]
                        new = [{"id": len(subs) + i, "channelId": c["id"]} for i, c in enumerate(chs)]
                        subs += new
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif msg[0] == 1:
                    n += 1
                    if n % 500 == 0:
                        open(out, "w").write(json.dumps({"messages": n, "channels": len(subs)}))
        except websockets.ConnectionClosed:
            pass
    open(out, "w").write(json.dumps({"messages": n, "channels": len(subs)}))
topics = None if sys.argv[3] == "all" else set(sys.argv[3].split(","))
asyncio.run(main(int(sys.argv[1]), sys.argv[2]))
"""


#: The client on the host: connects to HOST:PORT each time DIR/live-on names a new live run, subscribes to its
#: topics (or every channel), counts the messages until the server closes, writes DIR/sub-<run>.json. Runs until killed.
HOST_SUBSCRIBER = r"""
import asyncio, json, os, sys, websockets
host, port, d = sys.argv[1], int(sys.argv[2]), sys.argv[3]
async def session(run, topics):
    n = 0
    subs = []
    async with websockets.connect(f"ws://{host}:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
        try:
            while True:
                msg = await ws.recv()
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m["op"] == "advertise":
                        chs = [c for c in m["channels"] if topics is None or c["topic"] in topics]
                        new = [{"id": len(subs) + i, "channelId": c["id"]} for i, c in enumerate(chs)]
                        subs += new
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif msg[0] == 1:
                    n += 1
        except websockets.ConnectionClosed:
            pass
    with open(os.path.join(d, f"sub-{run}.json"), "w") as f:
        f.write(json.dumps({"messages": n, "channels": len(subs)}))
async def main():
    done = set()
    while True:
        try:
            on = json.loads(open(os.path.join(d, "live-on")).read())
            run, topics = on["run"], (set(on["topics"]) if on["topics"] is not None else None)
        except (OSError, ValueError):
            run = ""
        if not run or run in done:
            await asyncio.sleep(0.02)
            continue
        try:
            await session(run, topics)
            done.add(run)
        except (OSError, EOFError, asyncio.TimeoutError, websockets.exceptions.WebSocketException):
            await asyncio.sleep(0.02)  # QEMU accepts here and closes while nothing listens in the guest yet
asyncio.run(main())
"""


def _load() -> str:
    return Path("/proc/loadavg").read_text().split(" ", 3)[:3].__str__()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def layout_topics() -> list[str]:
    """The topics the shipped Foxglove layout's panels show (hil/foxglove/twmr-layout.json): what Foxglove
    subscribes to when it opens the live view with that layout."""
    from twmr.hil.foxglove_layout import layout_json
    from twmr.hil.recording import all_schemas
    from twmr.wire import protocol as proto

    text = layout_json()
    return [t for t in all_schemas(proto.protocol()) if f'"{t}.' in text or f'"{t}"' in text]


#: The configurations, interleaved: kind -> the live client's topics (None: no live view; "all": every channel;
#: "idle": the view serves, no client connects). ``--kinds`` picks some.
KINDS: dict[str, object] = {"plain": None, "record": None, "live-idle": "idle", "live": "all", "live-layout": "layout",
                            "live-layout-4hz": "layout", "live-layout-20hz": "layout"}  # fmt: skip
#: The publisher's wake-up period of a configuration, where it is not LiveView's default (``period_s``).
#: live-layout-4hz measured 0.25 s when the default was 0.05 s (20 Hz); it is now the default, and
#: live-layout-20hz is the old one.
PERIOD_S = {"live-layout-4hz": 0.25, "live-layout-20hz": 0.05}


class _Spy:
    """Keeps the LiveView of each run (open_recorder makes it inside run_hil) to read its publisher's CPU time."""

    def __init__(self) -> None:
        from twmr.hil import liveview

        self.views: list[object] = []
        self.period_s: float | None = None  #: the next LiveView's period_s (None: its default)
        base = liveview.LiveView
        views = self.views
        spy = self

        class Kept(base):  # type: ignore[misc, valid-type]
            def __init__(self, *a: object, **kw: object) -> None:
                if spy.period_s is not None:
                    kw["period_s"] = spy.period_s
                super().__init__(*a, **kw)
                views.append(self)

        liveview.LiveView = Kept  # type: ignore[misc]


def one(kind: str, scenario: str, duration_s: float, channel: str, tmp: Path,
        host_client: tuple[int, str, Path, str] | None = None,
        spy: _Spy | None = None, bus_server: object | None = None) -> dict[str, float]:  # fmt: skip
    """One run; ``host_client`` = (port, bind address, shared folder, run name): the live client is on the host."""
    from twmr.hil.loop import run_hil

    kw: dict[str, object] = {}
    sub = None
    live = KINDS[kind] is not None
    if spy is not None:
        spy.period_s = PERIOD_S.get(kind)
    topics = None if KINDS[kind] in (None, "all", "idle") else layout_topics()
    if kind == "record":
        kw["record_path"] = tmp / "bench.mcap"
    elif KINDS[kind] == "idle":
        kw["live_port"] = host_client[0] if host_client is not None else 0
        if host_client is not None:
            kw["live_host"] = host_client[1]
    elif live and host_client is not None:
        port, bind, shared, run = host_client
        kw["live_port"], kw["live_host"] = port, bind
        (shared / "live-on").write_text(json.dumps({"run": run, "topics": topics}))  # the host's client connects now
    elif live:
        port = _free_port()
        kw["live_port"] = port
        (tmp / "sub.json").unlink(missing_ok=True)
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(port), str(tmp / "sub.json"),
                                ",".join(topics) if topics else "all"], stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert sub.stdout is not None
        sub.stdout.readline()  # its imports are done: it connects as soon as the server listens
    t0 = time.monotonic()
    # A generous step timeout: the emulated guest on a shared, loaded host can stall for over a second.
    try:
        res = run_hil(scenario, channel=channel, duration_s=duration_s, timeout_s=10.0, bus_server=bus_server,
                      **kw)  # type: ignore[arg-type]  # fmt: skip
    finally:
        if live and host_client is not None and KINDS[kind] != "idle":
            (host_client[2] / "live-on").unlink(missing_ok=True)
    total = time.monotonic() - t0
    out = {"steps_per_s": res.steps / res.wall_s, "wall_s": res.wall_s, "total_s": total, "mismatches": res.mismatches}
    if live and spy is not None and spy.views:
        out["publisher_cpu_s"] = spy.views[-1].cpu_s  # type: ignore[attr-defined]
        out["published"] = spy.views[-1].published  # type: ignore[attr-defined]
    if sub is not None:
        try:
            sub.wait(20)
        except subprocess.TimeoutExpired:
            sub.kill()
            sub.wait()
        f = tmp / "sub.json"
        out.update(json.loads(f.read_text()) if f.exists() else {"messages": 0})
    if kind == "record":
        out["mcap_bytes"] = (tmp / "bench.mcap").stat().st_size
    return out


def measure(scenario: str, duration_s: float, repeats: int, channel: str,
            host_client: tuple[int, str, Path] | None = None,
            kinds: tuple[str, ...] = tuple(KINDS), bus_server: object | None = None) -> dict[str, object]:  # fmt: skip
    from twmr.control.designfile import load_design
    from twmr.hil.loop import firmware_for, scenario_design
    from twmr.sim.scenarios import scenario as get

    firmware_for(scenario_design(load_design(), get(scenario)))
    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-"))
    load_before = _load()
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in kinds}
    spy = _Spy()
    one("plain", scenario, 0.5, channel, tmp, bus_server=bus_server)  # warm-up: imports, page cache
    for i in range(repeats):
        for kind in runs:
            hc = (*host_client, f"{kind}-{i}") if host_client is not None and KINDS[kind] is not None else None
            runs[kind].append(one(kind, scenario, duration_s, channel, tmp, hc, spy, bus_server))
    med = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    # Each configuration against the plain run (b) of the same round (seconds apart, under the same load).
    base = [b["steps_per_s"] for b in runs["plain"]]
    paired = {
        k: statistics.median(100 * (1 - r["steps_per_s"] / b) for r, b in zip(v, base, strict=True))
        for k, v in runs.items()
        if k != "plain"
    }
    return {
        "where": ("here, bus + firmware in the guest (split)" if bus_server is not None
                  else "guest kernel (QEMU TCG)" if vm.in_guest() else "native"),
        "client": "host, through the forwarded port" if host_client is not None else "beside the loop",
        "scenario": scenario,
        "duration_s": duration_s,
        "repeats": repeats,
        "loadavg_before": load_before,
        "loadavg_after": _load(),
        "median_steps_per_s": med,
        "cost_pct": {k: 100 * (1 - med[k] / med["plain"]) for k in runs if k != "plain"},
        "cost_pct_paired_median": paired,
        # The publisher thread's own CPU time in % of the run's wall time: what the view takes from the loop's
        # one vCPU, read directly (not by difference of two noisy throughputs).
        "publisher_cpu_pct_of_wall_median": {
            k: statistics.median(100 * r["publisher_cpu_s"] / r["wall_s"] for r in v)
            for k, v in runs.items()
            if v and "publisher_cpu_s" in v[0]
        },
        "live_layout_topics": layout_topics(),
        "record_close_s": statistics.median(r["total_s"] - r["wall_s"] for r in runs["record"]),
        "runs": runs,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case3-matched")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--client", choices=("host", "guest"), default="host",
                    help="inside the guest: the live client on the host through the forwarded port (default), "
                    "or in the guest beside the loop")  # fmt: skip
    ap.add_argument("--kinds", default=",".join(KINDS),
                    help=f"configurations to interleave, comma-separated (default all: {', '.join(KINDS)}); "
                    "plain, the baseline, must be one")  # fmt: skip
    ap.add_argument("--split", action="store_true",
                    help="the split run (twmr hil --vm bus): the loop, the recorder and the view here, vcan0 and "
                    "the firmware in the guest")  # fmt: skip
    ap.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--host-client", nargs=3, metavar=("PORT", "BIND", "DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    kinds = tuple(args.kinds.split(","))
    if "plain" not in kinds or not set(kinds) <= set(KINDS):
        ap.error(f"--kinds: some of {', '.join(KINDS)}, plain among them")
    if args.split and not vm.in_guest():
        from twmr.hil.remote import BusGuest

        with BusGuest.boot() as guest:
            result = measure(args.scenario, args.duration, args.repeats, args.channel, None, kinds, guest)
    elif vm.in_guest() or (vm.host_has_can() and vm.vcan_up(args.channel)):
        hc = (int(args.host_client[0]), args.host_client[1], Path(args.host_client[2])) if args.host_client else None
        result = measure(args.scenario, args.duration, args.repeats, args.channel, hc, kinds)
    else:
        print(f"bench_recording: this kernel has no usable vcan0: running in the guest, live client in the "
              f"{args.client}", file=sys.stderr)  # fmt: skip
        out = Path(tempfile.mkdtemp(prefix="bench-rec-"))
        argv = [sys.executable, __file__, "--scenario", args.scenario, "--duration", str(args.duration),
                "--repeats", str(args.repeats), "--channel", args.channel, "--kinds", args.kinds,
                "--result-file", str(out / "r.json")]  # fmt: skip
        forwards = []
        sub = None
        host_load_before = _load()
        if args.client == "host":
            fwd = vm.forward_port("127.0.0.1", 0)
            forwards.append(fwd)
            argv += ["--host-client", str(fwd.guest_port), vm.GUEST_NET_ADDR, str(out)]
            sub = subprocess.Popen([sys.executable, "-c", HOST_SUBSCRIBER, fwd.host_addr, str(fwd.host_port), str(out)])
        try:
            r = vm.run_in_guest(argv, rwdirs=[out], timeout_s=3000, forwards=forwards)
        finally:
            if sub is not None:
                sub.terminate()
                sub.wait(10)
        if r.returncode != 0:
            print(r.stdout, r.stderr, file=sys.stderr)
            return 1
        result = json.loads((out / "r.json").read_text())
        result["host_loadavg_before"] = host_load_before
        result["host_loadavg_after"] = _load()
        if sub is not None:  # what the host's client received in each live run
            for kind in result["runs"]:
                if KINDS[kind] in (None, "idle"):
                    continue  # no client
                for i, run in enumerate(result["runs"][kind]):
                    f = out / f"sub-{kind}-{i}.json"
                    run.update(json.loads(f.read_text()) if f.exists() else {"messages": 0})
    if args.result_file is not None:
        args.result_file.write_text(json.dumps(result))
        return 0
    print(json.dumps(result, indent=2))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
