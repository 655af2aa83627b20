"""Benchmark: what an MCAP recording and a live Foxglove subscriber cost a lockstep HIL run, in steps/s.

    .venv/bin/python bench/bench_recording.py [--scenario case3-matched] [--duration 5] [--repeats 3]

In one process (natively where this kernel has vcan0, else inside the vcan
guest kernel, and it says which) it runs the same lockstep scenario
``repeats`` times in each of three configurations, interleaved so that the
machine's load of the moment hits all of them alike:

- ``plain``: no recording (the baseline);
- ``record``: ``record_path=...mcap`` (the hooks during the run; the MCAP is
  written at the end, its time is reported separately as ``close_s``);
- ``live``: ``live_port=...`` with a Foxglove WebSocket client in a separate
  process subscribed to every channel, counting what it receives.

It prints the median steps/s of each, the cost in % of the baseline, and the
load average (``/proc/loadavg``) before and after.
"""

from __future__ import annotations

import argparse
import json
import os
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
                        new = [{"id": len(subs) + i, "channelId": c["id"]} for i, c in enumerate(m["channels"])]
                        subs += new
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif msg[0] == 1:
                    n += 1
                    if n % 500 == 0:
                        open(out, "w").write(json.dumps({"messages": n, "channels": len(subs)}))
        except websockets.ConnectionClosed:
            pass
    open(out, "w").write(json.dumps({"messages": n, "channels": len(subs)}))
asyncio.run(main(int(sys.argv[1]), sys.argv[2]))
"""


def _load() -> str:
    return Path("/proc/loadavg").read_text().split(" ", 3)[:3].__str__()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def one(kind: str, scenario: str, duration_s: float, channel: str, tmp: Path) -> dict[str, float]:
    from twmr.hil.loop import run_hil

    kw: dict[str, object] = {}
    sub = None
    if kind == "record":
        kw["record_path"] = tmp / "bench.mcap"
    elif kind == "live":
        port = _free_port()
        kw["live_port"] = port
        (tmp / "sub.json").unlink(missing_ok=True)
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(port), str(tmp / "sub.json")],
                               stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert sub.stdout is not None
        sub.stdout.readline()  # its imports are done: it connects as soon as the server listens
    t0 = time.monotonic()
    # A generous step timeout: the emulated guest on a shared, loaded host can stall for over a second.
    res = run_hil(scenario, channel=channel, duration_s=duration_s, timeout_s=10.0, **kw)  # type: ignore[arg-type]
    total = time.monotonic() - t0
    out = {"steps_per_s": res.steps / res.wall_s, "wall_s": res.wall_s, "total_s": total, "mismatches": res.mismatches}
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


def measure(scenario: str, duration_s: float, repeats: int, channel: str) -> dict[str, object]:
    from twmr.control.designfile import load_design
    from twmr.hil.loop import firmware_for, scenario_design
    from twmr.sim.scenarios import scenario as get

    firmware_for(scenario_design(load_design(), get(scenario)))
    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-"))
    load_before = _load()
    runs: dict[str, list[dict[str, float]]] = {"plain": [], "record": [], "live": []}
    one("plain", scenario, 0.5, channel, tmp)  # warm-up: imports, page cache
    for _ in range(repeats):
        for kind in runs:
            runs[kind].append(one(kind, scenario, duration_s, channel, tmp))
    med = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    return {
        "where": "guest kernel (QEMU TCG)" if vm.in_guest() else "native",
        "scenario": scenario,
        "duration_s": duration_s,
        "repeats": repeats,
        "loadavg_before": load_before,
        "loadavg_after": _load(),
        "median_steps_per_s": med,
        "cost_pct": {k: 100 * (1 - med[k] / med["plain"]) for k in ("record", "live")},
        "record_close_s": statistics.median(r["total_s"] - r["wall_s"] for r in runs["record"]),
        "runs": runs,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case3-matched")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if vm.host_has_can() and vm.vcan_up(args.channel):
        result = measure(args.scenario, args.duration, args.repeats, args.channel)
    else:
        print("bench_recording: this kernel has no usable vcan0: running in the guest", file=sys.stderr)
        out = Path(tempfile.mkdtemp(prefix="bench-rec-"))
        argv = [sys.executable, __file__, "--scenario", args.scenario, "--duration", str(args.duration),
                "--repeats", str(args.repeats), "--channel", args.channel,
                "--result-file", str(out / "r.json")]  # fmt: skip
        r = vm.run_in_guest(argv, rwdirs=[out], timeout_s=3000)
        if r.returncode != 0:
            print(r.stdout, r.stderr, file=sys.stderr)
            return 1
        result = json.loads((out / "r.json").read_text())
        result["host_loadavg_after"] = _load()
    if args.result_file is not None:
        args.result_file.write_text(json.dumps(result))
        return 0
    print(json.dumps(result, indent=2))
    os.sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
