"""Benchmark: lockstep HIL steps per second and where a step's time goes, against a bare loop baseline.

    .venv/bin/python bench/bench_hil.py [--scenario case3-matched] [--duration 10] [--markdown]

Runs natively where this kernel has vcan0, else inside the vcan guest kernel
(hil/vm/, QEMU TCG), and says which. In the same run it measures the
baseline the issue quotes: a bare lockstep loop (python-can send of one
frame, a C process echoing it, a 6-state numpy RK4 step), so the ratio
"HIL / bare loop" is free of the machine's load of the moment. And the
protocol floor: the very frames the clean run sent, sent again to a fresh
firmware process started as the loop starts it, waiting for its torque reply
after each sensor set, with no Python model at all (no sensors, oracle or
plant). It is the fastest any host could run this firmware over this bus
here; "HIL / floor" is the share of a step that is the firmware and the bus.

On a kernel without CAN it then measures, in the same session, the split run
(`twmr hil --vm bus`): the loop here at native speed, vcan0 and the firmware in
a fresh guest, reached through python-can's socketcand interface
(hil/vm/canserver), clean and with the same faults (`--no-split` skips it),
with its own bare loop: the same send/echo/RK4 with the echo in the guest,
started by the guest's agent, and the frame through socketcand.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "host"))

from twmr.hil import vm as vm  # noqa: E402

ECHO_C = r"""
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>
int main(int argc, char **argv) {
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    struct ifreq ifr; struct sockaddr_can addr; struct can_frame f;
    struct can_filter flt = {0x123, CAN_SFF_MASK};
    const char *ch = argc > 1 ? argv[1] : "";
    for (int i = 1; i + 1 < argc; i++) if (strcmp(argv[i], "--channel") == 0) ch = argv[i + 1];  /* as a firmware */
    if (s < 0 || argc < 2) return 1;
    strncpy(ifr.ifr_name, ch, IFNAMSIZ - 1); ifr.ifr_name[IFNAMSIZ - 1] = 0;
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) return 1;
    memset(&addr, 0, sizeof addr); addr.can_family = AF_CAN; addr.can_ifindex = ifr.ifr_ifindex;
    setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, &flt, sizeof flt);
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) return 1;
    puts("ready"); fflush(stdout);
    while (read(s, &f, sizeof f) == (ssize_t)sizeof f) { f.can_id = 0x124; if (write(s, &f, sizeof f) < 0) return 1; }
    return 0;
}
"""


def _echo_exe() -> Path:
    exe = Path(tempfile.mkdtemp()) / "can-echo"
    src = exe.with_suffix(".c")
    src.write_text(ECHO_C)
    subprocess.run(["gcc", "-O2", "-o", str(exe), str(src)], check=True)
    return exe


def bare_loop(channel: str, steps: int, bus_server: object | None = None) -> float:
    """Steps/s of: send one frame, the C echo answers, receive it, one RK4 step of x' = A x in numpy.

    ``bus_server`` (a ``twmr.hil.remote.BusGuest``): the split run's baseline, the echo in the guest (started
    by its agent, as the firmware is) and the frame through python-can's socketcand interface."""
    import can
    import numpy as np

    exe = _echo_exe()
    opts: dict[str, object] = {"interface": "socketcand", **bus_server.bus_options()} if bus_server else {}  # type: ignore[attr-defined]
    if bus_server is not None:
        from twmr.hil.firmware import FirmwareProcess

        echo = bus_server.firmware(FirmwareProcess(exe, channel, tick_us=0))  # type: ignore[attr-defined]
        echo.start()
    else:
        echo = subprocess.Popen([str(exe), channel], stdout=subprocess.PIPE, text=True)
        assert echo.stdout is not None
        echo.stdout.readline()
        opts["interface"] = "socketcan"
    a = np.eye(6, k=1) * 0.5
    x = np.ones(6)
    h = 0.005
    with can.Bus(channel=channel, can_filters=[{"can_id": 0x124, "can_mask": 0x7FF}], **opts) as bus:
        t0 = time.perf_counter()
        for _ in range(steps):
            bus.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
            if bus.recv(timeout=1.0) is None:
                raise RuntimeError("echo did not answer")
            k1 = a @ x
            k2 = a @ (x + 0.5 * h * k1)
            k3 = a @ (x + 0.5 * h * k2)
            k4 = a @ (x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        dt = time.perf_counter() - t0
    if isinstance(echo, subprocess.Popen):
        echo.terminate()
    else:
        echo.kill()
    return steps / dt


def floor_loop(channel: str, exe: Path, ts_s: float, sent: list[tuple[int, bytes]]) -> float:
    """Sensor sets per second of ``sent`` (a run's frames, in order) replayed to a fresh firmware, no model."""
    import socket
    import struct

    from twmr.hil.loop import firmware_process
    from twmr.wire import protocol as proto

    can_frame = struct.Struct("=IB3x8s")
    packed = [(fid, can_frame.pack(fid, len(data), data)) for fid, data in sent]
    last = proto.SENSOR_IDS[-1]  # the set is complete: the firmware steps and answers
    fw = firmware_process(exe, channel, "lockstep", ts_s)
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((channel,))
        s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                     struct.pack("=II", proto.TORQUE_COMMAND_ID, 0x7FF | 0xC0000000))  # fmt: skip
        s.settimeout(1.0)
        fw.start()
        try:
            sets = 0
            t0 = time.perf_counter()
            for fid, raw in packed:
                s.send(raw)
                if fid == last:
                    s.recv(16)
                    sets += 1
            dt = time.perf_counter() - t0
        finally:
            fw.stop()
    return sets / dt


#: The faulted run of the benchmark: frames the firmware must reject, none it needs lost (the run stays in RUN).
BENCH_FAULTS = "dup=0.01,corrupt=0.005"


def measure(scenario: str, duration_s: float, channel: str, fast: bool, faults: str | None = None,
            bus_server: object | None = None) -> dict[str, object]:  # fmt: skip
    """One row: a HIL run here (``bus_server``: the loop here, the bus and the firmware in a vcan guest)."""
    from twmr.control.designfile import load_design
    from twmr.hil.loop import firmware_for, run_hil, scenario_design
    from twmr.sim.scenarios import scenario as get

    exe = firmware_for(scenario_design(load_design(), get(scenario)))
    logs = []

    def keep_log(loop: object, k: int, _t: float) -> None:
        if k == 0:
            logs.append(loop.bus.log)  # type: ignore[attr-defined]

    res = run_hil(scenario, channel=channel, duration_s=duration_s, fast=fast, faults=faults, seed=1,
                  on_fault="continue", on_step=keep_log, bus_server=bus_server)  # type: ignore[arg-type]  # fmt: skip
    d = res.to_dict()
    split = bus_server is not None
    where = "here, bus + firmware in the guest" if split else "guest kernel (QEMU TCG)" if vm.in_guest() else "native"
    base = bare_loop(channel, 1000, bus_server)
    floor = None
    if faults is None and not split:
        sent = [(fid, data) for _t, fid, data, is_rx in logs[0].records if not is_rx]
        floor = floor_loop(channel, exe, res.ts_s, sent)
    return {
        "where": where,
        "load": os.getloadavg()[0],
        "transport": "socketcand (canserver)" if split else "raw socketcan" if fast else "python-can",
        "faults": faults or "-",
        "scenario": scenario,
        "steps": d["steps"],
        "steps_per_s": d["steps_per_s"],
        "realtime_factor": d["realtime_factor"],
        "mismatches": d["mismatches"],
        "per_step_us": d["per_step_us"],
        "bare_loop_steps_per_s": base,
        "ratio_to_bare_loop": d["steps_per_s"] / base if base else None,  # type: ignore[operator]
        "floor_steps_per_s": floor,
        "ratio_to_floor": d["steps_per_s"] / floor if floor else None,  # type: ignore[operator]
    }


def _num(v: object, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="case3-matched")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--no-split", action="store_true",
                    help="skip the split rows (the loop here, the bus and the firmware in the guest)")
    ap.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if vm.host_has_can() and vm.vcan_up(args.channel):
        results = [measure(args.scenario, args.duration, args.channel, fast, faults)
                   for fast, faults in ((True, None), (True, BENCH_FAULTS), (False, None))]  # fmt: skip
    else:
        results = []
        print("bench_hil: this kernel has no usable vcan0: natively not measurable here; running in the guest",
              file=sys.stderr)  # fmt: skip
        out = Path(tempfile.mkdtemp(prefix="bench-hil-"))
        argv = [sys.executable, __file__, "--scenario", args.scenario, "--duration", str(args.duration),
                "--channel", args.channel, "--result-file", str(out / "r.json")]  # fmt: skip
        r = vm.run_in_guest(argv, rwdirs=[out], timeout_s=1800)
        if r.returncode != 0:
            print(r.stdout, r.stderr, file=sys.stderr)
            return 1
        results = json.loads((out / "r.json").read_text())
        if not args.no_split:
            # The split run (twmr hil --vm bus): the loop here at native speed, the bus and the firmware in
            # the guest, reached through python-can's socketcand interface (twmr.hil.remote).
            from twmr.hil.remote import BusGuest

            with BusGuest.boot(progress=False) as guest:
                results += [measure(args.scenario, args.duration, args.channel, False, faults, bus_server=guest)
                            for faults in (None, BENCH_FAULTS)]  # fmt: skip
    if args.result_file is not None:
        args.result_file.write_text(json.dumps(results))
        return 0
    if args.markdown:
        print("| where | load | transport | faults | scenario | steps | steps/s | x real time | bare loop steps/s | "
              "HIL / bare | floor steps/s | HIL / floor | sensors us | oracle us | bus us | plant us | "
              "mismatches |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for m in results:
            s = m["per_step_us"]
            print(f"| {m['where']} | {m['load']:.1f} | {m['transport']} | {m['faults']} | {m['scenario']} | "
                  f"{m['steps']} | {m['steps_per_s']:.0f} | {m['realtime_factor']:.2f} | "
                  f"{_num(m['bare_loop_steps_per_s'], '.0f')} | {_num(m['ratio_to_bare_loop'], '.2f')} | "
                  f"{_num(m['floor_steps_per_s'], '.0f')} | {_num(m['ratio_to_floor'], '.2f')} | "
                  f"{s['sensors']:.0f} | {s['oracle']:.0f} | {s['bus']:.0f} | {s['plant']:.0f} | "
                  f"{m['mismatches']} |")  # fmt: skip
        clean, faulted = results[0]["steps_per_s"], results[1]["steps_per_s"]
        print(f"\nfaulted / clean (raw socketcan, same run): {faulted / clean:.2f}")  # type: ignore[operator]
        split = [m for m in results if str(m["transport"]).startswith("socketcand")]
        if len(split) == 2:
            ratio = split[1]["steps_per_s"] / split[0]["steps_per_s"]  # type: ignore[operator]
            print(f"faulted / clean (the loop here, bus + firmware in the guest, same run): {ratio:.2f}")
    else:
        print(json.dumps(results, indent=2))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
