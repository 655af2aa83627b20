"""Benchmark: the HIL loop's own per-step cost on the host, without a CAN bus, against a bare loop baseline.

    .venv/bin/python bench/bench_hil_host.py [--scenario case3-matched] [--duration 10] [--profile N]

``bench/bench_hil.py`` measures the real thing (the C firmware over vcan,
inside the guest kernel); this one runs where there is no CAN at all and
isolates what the loop itself costs a step. The firmware is the compiled core
in-process (``twmr.target.inproc.InProcessFirmware``) behind a loopback
transport that answers each frame synchronously, so the time is the loop's:
sensor model, oracle, codecs, fault layer, recorder hooks, plant. In the
same run it measures a bare baseline (one loopback frame and its answer plus
a 6-state numpy RK4 step per step, as ``bench_hil.py``'s bare loop), and
prints steps/s of each configuration (plain, faulted with
``bench_hil.BENCH_FAULTS``, ``--record``), its ratio to the baseline and to
the plain run, and the load average. ``--profile N`` prints the N top
functions of a cProfile of the plain run instead.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "host"))

from twmr.hil.firmware import ExitSummary  # noqa: E402
from twmr.mirror.fwmodel import REJECT_CLASSES  # noqa: E402
from twmr.target.inproc import InProcessFirmware  # noqa: E402
from twmr.wire import protocol as proto_mod  # noqa: E402
from twmr.wire.transport import Frame, FrameLog, Transport  # noqa: E402

#: The faulted configuration of bench/bench_hil.py (frames the firmware must reject, none it needs lost).
BENCH_FAULTS = "dup=0.01,corrupt=0.005"


class LoopbackFirmware:
    """The in-process C core as a ``twmr.hil.firmware.Firmware`` endpoint wired to a ``Loopback`` bus."""

    name = "in-process core (loopback)"

    def __init__(self) -> None:
        self.core = InProcessFirmware(clock_can=True)
        self.buses: list[Loopback] = []
        self.running = False

    def start(self) -> None:
        out = self.core.start()
        self.running = True
        for b in self.buses:
            b.deliver(out)

    def on_frame(self, fid: int, data: bytes) -> list[tuple[int, bytes]]:
        if not self.running or fid & proto_mod.ID_BLOCK_MASK != proto_mod.ID_BLOCK_BASE:
            return []
        return self.core.send(fid, data)

    def alive(self) -> bool:
        return self.running

    def _end(self, status: int) -> ExitSummary:
        self.running = False
        return ExitSummary(status, dict.fromkeys(REJECT_CLASSES, 0), "")

    def kill(self) -> ExitSummary:
        return self._end(-9)

    def stop(self) -> ExitSummary:
        return self._end(0)

    def describe_exit(self) -> str:
        return "in-process core stopped"


class Loopback(Transport):
    """A transport whose every sent frame reaches the firmware at once and whose answers queue for ``recv``."""

    def __init__(self, fw: LoopbackFirmware, log: FrameLog) -> None:
        super().__init__(log)
        self.fw = fw
        fw.buses.append(self)
        self.rx: deque[tuple[int, bytes]] = deque()
        self.ids: frozenset[int] | None = None

    def deliver(self, frames: Iterable[tuple[int, bytes]]) -> None:
        ids = self.ids
        self.rx.extend(f for f in frames if ids is None or f[0] in ids)

    def send(self, arbitration_id: int, data: bytes) -> None:
        now = self.clock()
        self.log.add(now, arbitration_id, data, False)
        self.wire.append(Frame(arbitration_id, data, now))
        answers = self.fw.on_frame(arbitration_id, data)
        for b in self.fw.buses:
            if b is not self:  # a node does not receive its own frames; the rogue's reach the host
                b.deliver([(arbitration_id, data)])
            b.deliver(answers)

    def recv(self, timeout_s: float) -> Frame | None:
        if not self.rx:
            return None
        fid, data = self.rx.popleft()
        now = self.clock()
        self.log.add(now, fid, data, True)
        return Frame(fid, data, now)

    def receive_only(self, ids: Iterable[int]) -> None:
        self.ids = frozenset(ids)

    def close(self) -> None:
        self.fw.buses.remove(self)


def bare_loop(steps: int) -> float:
    """Steps/s of: one frame to the in-process core and its answer, one numpy RK4 step of x' = A x."""
    import numpy as np

    core = InProcessFirmware(clock_can=True)
    core.start()
    codec = proto_mod.protocol()
    frame = codec.encode_command(0, proto_mod.ModeRequest.NONE, 0, 0)
    a = np.eye(6, k=1) * 0.5
    x = np.ones(6)
    h = 0.005
    t0 = time.perf_counter()
    for _ in range(steps):
        core.send(proto_mod.HOST_COMMAND_ID, frame)
        k1 = a @ x
        k2 = a @ (x + 0.5 * h * k1)
        k3 = a @ (x + 0.5 * h * k2)
        k4 = a @ (x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return steps / (time.perf_counter() - t0)


def run(scenario: str, duration_s: float, *, faults: str | None = None, record: Path | None = None) -> dict:
    """One lockstep run on the loopback bus; its result summary."""
    from unittest import mock

    from twmr.hil import loop as loop_mod

    fw = LoopbackFirmware()
    with mock.patch.object(loop_mod, "open_transport", lambda interface, channel, log, fast=True: Loopback(fw, log)):
        res = loop_mod.run_hil(scenario, interface="loopback", channel="loopback", firmware=fw, duration_s=duration_s,
                               faults=faults, seed=1, on_fault="continue" if faults else None,
                               record_path=record)  # fmt: skip
    d = res.to_dict()
    if d["mismatches"]:
        raise SystemExit(f"bench_hil_host: {d['mismatches']} mismatches: {d['mismatch_examples']}")
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case3-matched")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--profile", type=int, metavar="N", help="print the N top functions (cumulative) of the plain run")
    args = ap.parse_args()
    if args.profile:
        run(args.scenario, 0.2)  # imports and start-up out of the profile
        prof = cProfile.Profile()
        prof.enable()
        run(args.scenario, args.duration)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)
        return 0
    load0 = os.getloadavg()[0]
    run(args.scenario, 0.2)  # warm-up: imports, the library
    tmp = Path(tempfile.mkdtemp(prefix="bench-hil-host-"))
    base = bare_loop(2000)
    rows = [("plain", run(args.scenario, args.duration)),
            (f"faults {BENCH_FAULTS}", run(args.scenario, args.duration, faults=BENCH_FAULTS)),
            ("record (MCAP)", run(args.scenario, args.duration, record=tmp / "r.mcap"))]  # fmt: skip
    base2 = bare_loop(2000)
    plain = rows[0][1]["steps_per_s"]
    print(f"bare loop (in-process core + numpy RK4): {base:.0f} / {base2:.0f} steps/s (before / after)")
    print("| run | steps | steps/s | / bare loop | / plain | sensors us | oracle us | bus us | plant us |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, d in rows:
        s = d["per_step_us"]
        print(f"| {name} | {d['steps']} | {d['steps_per_s']:.0f} | {d['steps_per_s'] / base:.2f} | "
              f"{d['steps_per_s'] / plain:.2f} | {s['sensors']:.0f} | {s['oracle']:.0f} | {s['bus']:.0f} | "
              f"{s['plant']:.0f} |")  # fmt: skip
    print(f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
