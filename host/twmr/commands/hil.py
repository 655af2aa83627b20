"""``twmr hil``: run a scenario with the C firmware in the loop over SocketCAN (vcan, or a real adapter)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

from twmr.commands._common import (
    DEFAULT_SEED,
    MAX_DURATION_S,
    atomic_output,
    check_input_file,
    check_output_file,
    duration_type,
    positive_seconds_type,
    print_written,
    seed_type,
)
from twmr.control.designfile import DesignFile, load_design
from twmr.errors import UsageError
from twmr.hil import guest as guest
from twmr.hil.liveview import ADVERTISE_ENV
from twmr.hil.loop import DEFAULT_FIRMWARE, HilResult, firmware_for, run_hil, scenario_design
from twmr.hil.remote import BusGuest, split_refusal
from twmr.hil.vm import (
    GUEST_NET_ADDR,
    GUEST_VCAN_CHANNELS,
    PortForward,
    check_channel,
    check_listen,
    forward_port,
    in_guest,
)
from twmr.report.tables import COLUMNS, THESIS_TABLES
from twmr.sim.continuous import warn_design_eta
from twmr.sim.mcsample import load_sample
from twmr.sim.metrics import evaluate
from twmr.sim.plant import PRESETS, plant
from twmr.sim.scenarios import SCENARIOS, scenario
from twmr.wire.faults import FaultSpec, targets_for
from twmr.wire.protocol import Fault, Mode


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "hil",
        help="run a scenario with the C firmware in the loop over CAN",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Hardware-in-the-loop: the simulated nonlinear plant runs here, the C firmware\n"
            "(build/twmr-fw-linux, or a real board) computes the torques, and they talk over\n"
            "CAN: three sensor frames per step out, one torque frame back. The twin checks\n"
            "every torque frame bit for bit.\n\n"
            "lockstep: the simulator owns time (step k waits for the reply to set k).\n"
            "realtime: steps are paced at Ts by the wall clock; latency and misses are reported.\n\n"
            "Where the host kernel has no CAN support, a small guest kernel with vcan0 comes\n"
            "in (QEMU + virtme-ng, hil/vm/), automatically with --vm auto: a lockstep run of the\n"
            "twmr bus profile keeps its loop here and puts only vcan0 and the firmware in the\n"
            "guest (--vm bus, the split run: python-can's socketcand interface to hil/vm/canserver);\n"
            "any other run happens in the guest as a whole (--vm always)."
        ),
        epilog=(
            "examples:\n"
            "  twmr hil case3-matched --plot out/hil.png\n"
            "  twmr hil case1-tilt-large --mode realtime --json\n"
            "  twmr hil case3-matched --interface socketcan --channel can0 --no-firmware   # a real board\n"
            "  twmr hil case3-matched --interface slcan --channel /dev/ttyACM0 --bitrate 500000 --no-firmware\n"
            "  twmr hil case3-matched --record out/run.mcap   # open in Foxglove / PlotJuggler\n"
            "  twmr hil case3-matched --mode realtime --live   # watch it: Foxglove, ws://127.0.0.1:8765\n"
            "  twmr hil case3-matched --live 9000 --live-host 0.0.0.0   # watched from another machine\n"
            "  twmr hil case3-matched --duration 3 --faults drop=0.01,burst=40ms@2s --seed 7 --log out/f.log\n\n"
            "live view in the vcan guest: --live serves inside the guest, and QEMU forwards --live-host:PORT\n"
            "on this machine to it (user-mode networking, restricted: the guest reaches nothing else); the port\n"
            "is checked here before the guest boots, and the link printed names this machine's address.\n\n"
            "faults (docs/faults.md): --faults SPEC injects them between the host and the bus (lockstep only);\n"
            "the firmware model then predicts every frame the firmware sends, and the report counts what\n"
            "was injected, what the firmware and the host rejected, false accepts, time to FAULT.\n"
            "SPEC items: drop=P burst=N@T|burst=D@T delay=D[~J] dup=P reorder=P corrupt=P[:Nbits][:crc]\n"
            "masq=P[:repeat|skip|dataid] flood=R/s@T0-T1[:ID] restart@T[+D]; [targets] after the kind\n"
            "(imu, wheel_left, wheel_right, sensors, command, clock, torque, all), @T0-T1 windows.\n"
        ),
    )
    p.add_argument("scenario", choices=list(SCENARIOS), metavar="SCENARIO", help="see 'twmr scenarios'")
    p.add_argument("--plant", choices=list(PRESETS), help="simulated plant preset (default: the design's)")
    p.add_argument("--design", type=Path, help="design TOML of the firmware (default design/default.toml)")
    p.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    p.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    p.add_argument("--bitrate", type=int, metavar="BIT/S",
                   help="bus bitrate for python-can interfaces that set it (slcan, pcan, kvaser, ...), e.g. 500000; "
                   "SocketCAN sets it outside: ip link set can0 type can bitrate 500000")  # fmt: skip
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep", help="default lockstep")
    p.add_argument("--duration", type=duration_type, metavar="S",
                   help=f"simulated seconds instead of the scenario's (at most {MAX_DURATION_S:g})")  # fmt: skip
    p.add_argument("--timeout", type=positive_seconds_type, default=1.0, metavar="S",
                   help="lockstep wait per torque frame in s (default 1)")  # fmt: skip
    p.add_argument("--firmware", type=Path, default=DEFAULT_FIRMWARE, help="Linux firmware executable to start")
    p.add_argument("--no-firmware", action="store_true", help="do not start a firmware: a board is on the bus")
    p.add_argument("--vm", choices=("auto", "always", "never", "bus"), default="auto",
                   help="where the vcan guest kernel comes in: bus = only the bus and the firmware in the guest, "
                   "the loop here at native speed (python-can's socketcand interface; lockstep, twmr bus "
                   "profile, vcan0/vcan1); always = the whole command in the guest; never = here; auto = on a "
                   "kernel without CAN, bus when the run can be split, else always")  # fmt: skip
    p.add_argument("--log", type=Path, help="frame log: .log (candump), .asc or .blf")
    p.add_argument("--csv", type=Path, help="CSV of plant states, torques, sliding variables")
    p.add_argument("--plot", type=Path, help="PNG of the responses, torques and sliding variables")
    p.add_argument("--record", type=Path, metavar="F.mcap",
                   help="MCAP recording for Foxglove/PlotJuggler: frames, signals, state, torques, s, events")
    p.add_argument("--live", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve the run live over the Foxglove WebSocket protocol (default port 8765; 0: any free one)")
    p.add_argument("--live-host", default=None, metavar="ADDR",
                   help="IP address the live view listens on (default 127.0.0.1: this machine only; 0.0.0.0: "
                   "every interface); with the guest, the address on this machine forwarded to it")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.add_argument("--faults", metavar="SPEC", help="inject faults (see below and docs/faults.md)")
    p.add_argument("--seed", type=seed_type, default=DEFAULT_SEED,
                   help=f"seed of the fault injector's RNGs (default {DEFAULT_SEED})")  # fmt: skip
    p.add_argument("--fault-events", type=Path, metavar="FILE", help="JSON lines of every action of the injector")
    p.add_argument("--on-fault", choices=("stop", "clear", "continue"), default=None,
                   help="when the firmware latches FAULT: end the run (default with --faults), clear it and "
                   "enable again, or run on (default without --faults)")  # fmt: skip
    p.add_argument(
        "--build-only", action="store_true",
        help="build the firmware the scenario runs (case 4: its pole-placement variant), print its path",
    )  # fmt: skip
    p.add_argument("--sample", type=Path, metavar="FILE.toml",
                   help="replay a twmr montecarlo sample: plant, disturbance, IMU biases")  # fmt: skip
    p.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)  # used by the guest re-run
    p.set_defaults(func=run)


_OUTPUTS = ("--log", "--csv", "--plot", "--fault-events", "--record")


def _needs_vm(args: argparse.Namespace) -> bool:
    return guest.needs_vm(args.vm, args.interface, args.channel)


def _in_guest(args: argparse.Namespace, argv: list[str], live: PortForward | None) -> int:
    """Re-run this command inside the guest; outputs come back through a shared folder.

    With ``live``, the guest's view listens on its NIC (``GUEST_NET_ADDR``), the one address the forwarded
    connections arrive at (QEMU's user network reaches the guest only through the forwards), and announces
    the host's end of the forward, which is what a viewer opens.
    """
    outputs = {opt: getattr(args, opt[2:].replace("-", "_")) for opt in _OUTPUTS}
    forwards: list[PortForward] = []
    env: dict[str, str] = {}
    if live is not None:
        argv = [*_strip_live(argv), "--live", str(live.guest_port), "--live-host", GUEST_NET_ADDR]
        forwards.append(live)
        env[ADVERTISE_ENV] = f"{live.host_addr}:{live.host_port}"
        print(f"twmr: live view: {live.host_addr}:{live.host_port} here is forwarded to the guest's port "
              f"{live.guest_port} (QEMU user-mode networking); the link follows once the run starts",
              file=sys.stderr)  # fmt: skip
    report = guest.run_command_in_guest("hil", argv, outputs, forwards=forwards, env=env)
    _print_report(args, report, [p for p in outputs.values() if p is not None])
    return _status(report)


def _print_report(args: argparse.Namespace, report: dict, written: list[Path]) -> None:
    """The table (or JSON, with ``files``), then the paths of what this run wrote."""
    if args.json:
        print(json.dumps({**report, "files": [str(p) for p in written]}, indent=2))
    else:
        print(_table(report))
        print_written(written)


def _status(report: dict) -> int:
    """1 when the firmware's frames differ from the twin/model or a fault was not handled safely."""
    f = report.get("faults") or {}
    bad = f.get("false_accepts", 0) or f.get("torque_excursions", 0) or f.get("firmware_crashes", 0)
    return 1 if report["mismatches"] or bad or f.get("sanitizer_reports", 0) else 0


def _fault_lines(f: dict) -> list[str]:
    """The fault report in a few lines."""
    inj = f["injector"]
    kinds = ("dropped", "delayed", "duplicated", "reordered", "corrupted", "masqueraded", "flooded", "starved")
    done = ", ".join(f"{k} {inj[k]}" for k in kinds if inj.get(k))
    fw = f.get("fw_rejects") or {}
    lines = [
        f"  faults {f['spec']} (seed {f['seed']}): {inj['injected']} injected ({done or 'none'})",
        f"  built to be rejected {f['must_reject']}, rejected {f['detected']}, false accepts {f['false_accepts']}; "
        f"firmware frames differing from the model {f['frame_mismatches']}",
        "  firmware rejects: "
        + (", ".join(f"{k} {v}" for k, v in fw.items() if v) or "none")
        + ("" if fw == f.get("expected_rejects") or not fw else f" (model: {f.get('expected_rejects')})"),
        "  host rejects: " + (", ".join(f"{k} {v}" for k, v in f["host_rejects"].items() if v) or "none"),
    ]
    tq = inj.get("torque")
    if isinstance(tq, dict) or f.get("actuator_timeouts"):
        done_tq = ", ".join(f"{k} {tq[k]}" for k in kinds if isinstance(tq, dict) and tq.get(k))
        lines.append(f"  torque frames on their way to the host: {done_tq or 'no faults'}; lost {f['torque_lost']}, "
                     f"actuator timeouts {f['actuator_timeouts']}")  # fmt: skip
    if f.get("fault_code"):
        ttf = f.get("time_to_fault_s")
        after = f" ({ttf * 1e3:.1f} ms after the first fault)" if ttf is not None else ""
        cleared = f", cleared at {f['cleared_t_s']:.3f} s" if f.get("cleared_t_s") is not None else ""
        lines.append(f"  FAULT {f['fault_code']} at t = {f['fault_t_s']:.3f} s{after}{cleared}")
    if f.get("restarts"):
        lines.append(f"  firmware restarts at {f['restarts']} s, detected by the host at {f['restarts_detected']} s")
    lines.append(
        f"  balance held {'yes' if f['balance_held'] else 'no'}, max tilt {f['max_tilt_rad']:.3f} rad"
        + (f", fell at {f['fell_t_s']:.3f} s" if f.get("fell_t_s") is not None else "")
        + f"; torque frames {f['torque_frames']}, beyond the limit {f['torque_excursions']}; "
        f"crashes {f['firmware_crashes']}, sanitizer reports {f['sanitizer_reports']}"
    )
    return lines


def _fmt(v: object) -> str:
    return "-" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)


def _table(report: dict) -> str:
    """The Tables 5.2-5.4 layout for the firmware run, plus the loop's own numbers."""
    lines = [
        f"HIL {report['scenario']} on {report['plant']} ({report['mode']}, {report['interface']}:{report['channel']}, "
        f"Ts = {report['ts_s'] * 1e3:g} ms)",
        f"  steps {report['steps']}, frames differing from the firmware model {report['mismatches']}, "
        f"{report['steps_per_s']:.0f} steps/s ({report['realtime_factor']:.2f}x real time), "
        f"frames sent {report['frames_sent']} / received {report['frames_received']}",
    ]
    if report.get("fell_t_s") is not None:
        lines.append(f"  the robot fell (|tilt| > pi/2) at t = {report['fell_t_s']:.3f} s")
    lat = report["latency"]
    if lat["median_ms"] is not None:
        lines.append(
            f"  latency median {lat['median_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, max {lat['max_ms']:.3f} ms, "
            f"jitter {lat['jitter_ms']:.3f} ms, deadline misses {report['deadline_misses']}"
        )
    if report.get("faults"):
        lines += _fault_lines(report["faults"])
    split = report.get("per_step_us") or {}
    if split:
        lines.append("  per step: " + ", ".join(f"{k} {v:.0f} us" for k, v in split.items()))
    st = report.get("final_status") or {}
    if st:
        mode = Mode(st["mode"]).name if st.get("mode") in set(Mode) else st.get("mode")
        fault = Fault(st["fault"]).name if st.get("fault") in set(Fault) else st.get("fault")
        lines.append(f"  firmware status after the run: mode {mode}, fault {fault}, "
                     f"steps with saturated torque {st.get('saturation_count')}")  # fmt: skip
    lines += ["", "  firmware over CAN, thesis Tables 5.2-5.4 layout (times s, over/undershoot %, '-' = undefined):"]
    w = [max(len(h), 9) for h, _ in COLUMNS]
    lines.append("  " + f"{'output':<34}" + "  ".join(f"{h:>{n}}" for (h, _), n in zip(COLUMNS, w, strict=True)))
    for state, heading, table in THESIS_TABLES:
        m = report["metrics"]["states"][state]
        si = m["stepinfo"] or {}
        cells = [m["iae"] if f == "iae" else si.get(f) for _, f in COLUMNS]
        lines.append("  " + f"{heading + ' (' + table + ')':<34}"
                     + "  ".join(f"{_fmt(v):>{n}}" for v, n in zip(cells, w, strict=True)))  # fmt: skip
    return "\n".join(lines)


def _report(res: HilResult) -> dict:
    d = res.to_dict()
    d["metrics"] = evaluate(res.sim).to_dict()
    return d


#: The frame-log formats ``--log`` writes (python-can picks the writer from the suffix).
LOG_SUFFIXES = (".log", ".asc", ".blf")


def check_outputs(args: argparse.Namespace) -> None:
    """Every output path is writable where asked, before any build or guest boot (no folder is created)."""
    from twmr.report.figures import FORMATS

    for option, suffixes in (("--log", LOG_SUFFIXES), ("--csv", (".csv",)), ("--plot", FORMATS),
                             ("--fault-events", (".jsonl", ".json")), ("--record", (".mcap",))):  # fmt: skip
        path = getattr(args, option[2:].replace("-", "_"))
        if path is not None:
            check_output_file(option, path, suffixes)


def run(args: argparse.Namespace) -> int:
    check_outputs(args)
    if args.bitrate is not None:
        if args.interface == "socketcan":
            raise UsageError(f"--bitrate: SocketCAN sets the bitrate outside the program: "
                             f"ip link set {args.channel} type can bitrate {args.bitrate}")  # fmt: skip
        if not 10_000 <= args.bitrate <= 1_000_000:
            raise UsageError(f"--bitrate {args.bitrate}: classic CAN runs at 10000-1000000 bit/s")
        # python-can takes a bitrate it is not given from CAN_BITRATE (can.util.load_config): no transport change.
        os.environ["CAN_BITRATE"] = str(args.bitrate)
    if args.interface == "socketcan":
        try:
            check_channel(args.channel)
        except ValueError as exc:
            raise UsageError(f"--channel: {exc}") from None
    if not args.no_firmware and args.firmware != DEFAULT_FIRMWARE:
        check_input_file("--firmware", args.firmware)
        if not os.access(args.firmware, os.X_OK):
            raise UsageError(f"--firmware {str(args.firmware)!r}: not executable")
    df = load_design(args.design)  # a bad design fails here, in one line, before any build or boot
    if args.faults is not None:
        # a malformed spec, or a target the design's bus profile lacks, fails here in one line before any guest boots
        FaultSpec.parse(args.faults, targets_for(df.bus))
        if args.mode != "lockstep":
            raise UsageError("--faults needs --mode lockstep (in real time the firmware's own clock decides)")
        if args.no_firmware:
            raise UsageError("--faults needs a firmware the runner starts (--no-firmware is a board on the bus)")
    if args.live is not None and not 0 <= args.live <= 65535:
        raise UsageError(f"--live {args.live}: a TCP port is 0-65535 (0: any free one)")
    if args.live_host is not None and args.live is None:
        raise UsageError("--live-host needs --live [PORT]")
    if args.live_host is None:
        args.live_host = "127.0.0.1"
    if args.sample is not None:  # the whole sample is read and checked here, before any build or guest boot
        if args.faults is not None:
            raise UsageError("--sample and --faults cannot be combined")
        check_input_file("--sample", args.sample, (".toml",))
        load_sample(args.sample, plant(args.plant or df.plant), scenario(args.scenario))
    if args.build_only:
        print(firmware_for(scenario_design(df, scenario(args.scenario))))
        return 0
    split = _split(args, df.bus.profile)
    if not split and _needs_vm(args):
        forward = None
        if args.live is not None:  # checked here, before the build and the boot: free, local, IPv4
            try:
                forward = forward_port(args.live_host, args.live)
            except ValueError as exc:
                raise UsageError(f"--live {args.live} --live-host {args.live_host}: {exc}") from None
        _build_before_boot(args, df)
        argv = [a for a in sys.argv[2:]] if sys.argv[1:2] == ["hil"] else _rebuild_argv(args)
        return _in_guest(args, _strip_vm(argv), forward)
    if args.live is not None and not args.build_only:
        try:
            check_listen(args.live_host, args.live)
        except ValueError as exc:
            raise UsageError(f"--live {args.live} --live-host {args.live_host}: {exc}") from None
    warn_design_eta(load_design(args.design), args.plant, [args.scenario])  # eq. 4.45 vs this scenario
    if guest.progress_wanted():
        dur = f"{args.duration:g} s" if args.duration else f"{scenario(args.scenario).duration_s:g} s (the scenario's)"
        print(f"twmr: hil {args.scenario}: {dur} {args.mode} over {args.interface}:{args.channel}", file=sys.stderr)
    if split:
        _build_before_boot(args, df)
    with contextlib.ExitStack() as stack:
        bus_server = stack.enter_context(BusGuest.boot()) if split else None
        res = _run(args, bus_server)
    report = _report(res)
    if args.csv is not None:
        with atomic_output(args.csv) as tmp:
            res.sim.write_csv(tmp)
    if args.plot is not None:
        from twmr.report.figures import save_comparison

        with atomic_output(args.plot) as tmp:
            save_comparison([res.sim], tmp, title=f"HIL {res.scenario} on {res.plant} (firmware over CAN)")
    if args.result_file is not None:
        args.result_file.write_text(json.dumps(report))
        return _status_line(res, report)  # the host prints the report and the paths
    written = [p for p in (args.log, args.csv, args.plot, args.fault_events, args.record) if p is not None]
    _print_report(args, report, written)
    return _status_line(res, report)


def _build_before_boot(args: argparse.Namespace, df: DesignFile) -> None:
    """The default firmware built here, before a guest boots (whole or split run): a compiler inside the emulated
    guest is slow, and a build that fails must not cost a boot."""
    if not args.no_firmware and args.firmware == DEFAULT_FIRMWARE:
        print(f"twmr: firmware: building (or reusing) the build of {df.source}", file=sys.stderr)
        print(f"twmr: firmware: {firmware_for(scenario_design(df, scenario(args.scenario)))}", file=sys.stderr)


def _split_refusal(args: argparse.Namespace, profile: str) -> str | None:
    """Why this command's run cannot be split (None: it can): ``--vm bus`` refuses it, ``--vm auto`` then runs
    the whole command in the guest."""
    if args.interface != "socketcan" or args.channel not in GUEST_VCAN_CHANNELS:
        names = " or ".join(GUEST_VCAN_CHANNELS)
        return f"the split run serves the guest's {names}: use --interface socketcan --channel {GUEST_VCAN_CHANNELS[0]}"
    if args.no_firmware:
        return "the split run starts the firmware in the guest: a board on the bus (--no-firmware) is not there"
    return split_refusal(profile, args.mode)


def _split(args: argparse.Namespace, profile: str) -> bool:
    """Whether the loop runs here with the bus and the firmware in the guest (``--vm bus``, or ``--vm auto`` on
    a kernel without CAN when the run can be split); raises UsageError for a ``--vm bus`` it cannot do."""
    if in_guest() or args.vm not in ("bus", "auto"):
        return False
    why = _split_refusal(args, profile)
    if args.vm == "bus":
        if why is not None:
            raise UsageError(f"--vm bus: {why}")
        return True
    return why is None and guest.needs_vm("auto", args.interface, args.channel)


def _run(args: argparse.Namespace, bus_server: BusGuest | None) -> HilResult:
    """The one HIL run of this command (``bus_server``: --vm bus)."""
    return run_hil(
        args.scenario,
        plant_preset=args.plant,
        design_path=args.design,
        mode=args.mode,
        interface=args.interface,
        channel=args.channel,
        firmware=None if args.no_firmware else args.firmware,
        duration_s=args.duration,
        timeout_s=args.timeout,
        log_path=args.log,
        progress=guest.progress_wanted(),
        faults=args.faults,
        seed=args.seed,
        events_path=args.fault_events,
        on_fault=args.on_fault,
        sample=args.sample,
        record_path=args.record,
        live_port=args.live,
        live_host=args.live_host,
        bus_server=bus_server,
    )


def _status_line(res: HilResult, report: dict) -> int:
    if res.mismatches:
        what = "firmware frames differ from the model" if res.faults else "torque frames differ from the twin"
        print(f"twmr: error: {res.mismatches} {what} (first: step {res.mismatch_examples[0].step})",
              file=sys.stderr)  # fmt: skip
        return 1
    if _status(report):
        print("twmr: error: a fault was not handled safely (false accepts, torque beyond the limit, a crash)",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def _strip_vm(argv: list[str]) -> list[str]:
    # Outputs are redirected to the shared folder by _in_guest.
    return guest.strip_options(argv, ("--vm", "--result-file", *_OUTPUTS))


def _strip_live(argv: list[str]) -> list[str]:
    """``argv`` without ``--live [PORT]`` and ``--live-host ADDR`` (``--live`` takes its port only when one follows).

    Tidiness, not safety: the guest's ``--live``/``--live-host`` are appended after these and win in argparse,
    abbreviations (``--live-h``) included."""
    out: list[str] = []
    it = iter(range(len(argv)))
    for i in it:
        a = argv[i]
        if a == "--live":
            nxt = argv[i + 1] if i + 1 < len(argv) else ""
            if nxt.lstrip("-").isdigit():  # argparse took it as the port (a negative one was refused before)
                next(it, None)
            continue
        if a.startswith("--live=") or a.startswith("--live-host="):
            continue
        if a == "--live-host":
            next(it, None)
            continue
        out.append(a)
    return out


def _rebuild_argv(args: argparse.Namespace) -> list[str]:
    """The command line of ``args`` (when called from Python rather than the console script)."""
    argv = [args.scenario, "--mode", args.mode, "--interface", args.interface, "--channel", args.channel,
            "--timeout", str(args.timeout), "--firmware", str(args.firmware)]  # fmt: skip
    if args.plant:
        argv += ["--plant", args.plant]
    if args.design:
        argv += ["--design", str(args.design)]
    if args.duration:
        argv += ["--duration", str(args.duration)]
    if args.no_firmware:
        argv.append("--no-firmware")
    if args.json:
        argv.append("--json")
    if args.faults is not None:
        argv += ["--faults", args.faults, "--seed", str(args.seed)]
    if args.on_fault is not None:
        argv += ["--on-fault", args.on_fault]
    return argv
