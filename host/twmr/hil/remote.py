"""The bus and the firmware in the vcan guest, the loop here: a HIL run split across two kernels.

This machine's kernel has no CAN, so vcan lives in a guest kernel (QEMU, TCG), where Python runs 8-10x
slower than here. ``BusGuest`` boots that guest and runs there only what needs its kernel: the bus
(``hil/vm/canserver``, vcan0 served in socketcand's raw mode) and the firmware (the agent below starts,
watches and stops it). The loop, the plant and the oracle stay here, at native speed, and reach the bus
through python-can's own ``socketcand`` interface: the same arrangement as a bench PC driving a board
through a networked CAN adapter (socketcand on a Raspberry Pi), so the same client drives a real remote
bus. Here the bus's connections are virtio-serial ports whose host ends are TCP sockets QEMU listens on
(``vm.SerialPort``): no TCP/IP stack in the guest on the step's path (a third of the guest's time per step
under TCG over QEMU's user-mode network; 1.2-1.3x the steps per second without it, docs/benchmarks.md). The
agent, off that path, keeps a forwarded TCP port.

    with BusGuest.boot() as guest:
        res = run_hil("case3-matched", bus_server=guest)

The agent speaks JSON lines over its own TCP connection (one client):

    host -> agent   {"op": "start", "firmware": FirmwareProcess.spec}   reply {"ok": true} or {"ok": false, "error"}
                    {"op": "kill"} / {"op": "stop"}                     reply {"status": N, "stderr": "..."}
                    {"op": "shutdown"}                                  the agent exits, the guest powers off
    agent -> host   {"event": "exit", "status": N, "stderr": "..."}    the firmware ended on its own
"""

from __future__ import annotations

import argparse
import contextlib
import json
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from twmr.errors import HilError
from twmr.files import REPO_ROOT
from twmr.hil import vm as vm
from twmr.hil.firmware import ExitSummary, FirmwareProcess, stderr_tail

CANSERVER = REPO_ROOT / "build" / "canserver"
#: The agent's port in the guest (forwarded from a free host port).
AGENT_PORT = 29537
#: The guest's bus connections (virtio-serial ports, one client each): the loop's, and its fault layer's forger,
#: which only sends (canserver --serial-tx: no bus frame is written to a port nobody reads).
BUS_CONNECTIONS = 2
#: How long the guest may take to boot and start both servers (TCG boot ~15-50 s, the agent's imports).
BOOT_TIMEOUT_S = 240.0
_POLL_S = 0.05  # the agent's check for a firmware that ended on its own


def split_refusal(profile: str, mode: str) -> str | None:
    """Why a run of this bus profile and mode cannot be split (None: it can): the one rule, for the command's
    early check and for ``run_hil``."""
    if mode != "lockstep":
        return ("the split run is lockstep only: in real time the network between the loop and the guest's "
                "bus would be part of the control loop")  # fmt: skip
    if profile != "twmr":
        return (f"the split run carries the twmr bus profile only (the {profile} profile's remote frames "
                "do not cross socketcand)")  # fmt: skip
    return None


def canserver() -> Path:
    """``build/canserver``, built if needed (make decides; the same warnings as the firmware)."""
    r = subprocess.run(["make", "-s", "-C", str(REPO_ROOT), str(CANSERVER.relative_to(REPO_ROOT))],
                       capture_output=True, text=True, check=False)  # fmt: skip
    if r.returncode != 0:
        raise HilError(f"building {CANSERVER.name} failed: {r.stderr.strip()[-400:]}")
    return CANSERVER


# ----------------------------------------------------------------------------- host side ----
class RemoteFirmware:
    """A ``twmr.hil.firmware.Firmware`` endpoint whose process runs in the guest, started by its agent."""

    def __init__(self, conn: _Lines, local: FirmwareProcess) -> None:
        self.conn = conn
        self.spec = local.spec
        self.name = f"{local.name} (in the vcan guest)"
        self.running = False
        self.ended: ExitSummary | None = None  # an exit the agent reported on its own

    def start(self) -> None:
        self.ended = None
        reply = self.conn.request({"op": "start", "firmware": self.spec}, self._event)
        if not reply.get("ok"):
            raise HilError(str(reply.get("error", "the guest's agent could not start the firmware")))
        self.running = True

    def _event(self, msg: dict[str, Any]) -> None:
        if msg.get("event") == "exit":
            self.running = False
            self.ended = ExitSummary.from_stderr(msg.get("status"), str(msg.get("stderr", "")))

    def alive(self) -> bool:
        if self.running:
            self.conn.poll(self._event)
        return self.running

    def _end(self, op: str) -> ExitSummary:
        if not self.running:
            ended, self.ended = self.ended, None
            return ended if ended is not None else ExitSummary(None)
        reply = self.conn.request({"op": op}, self._event)
        self.running = False
        ended, self.ended = self.ended, None
        if ended is not None:  # it ended on its own just before: that exit has its status and counters
            return ended
        return ExitSummary.from_stderr(reply.get("status"), str(reply.get("stderr", "")))

    def kill(self) -> ExitSummary:
        return self._end("kill")

    def stop(self) -> ExitSummary:
        return self._end("stop")

    def describe_exit(self) -> str:
        self.alive()
        e = self.ended
        if e is None:
            return "firmware exited (the guest's agent gave no status)"
        return f"firmware exited with status {e.status}: {stderr_tail(e.stderr)}"


class _Lines:
    """JSON lines over one TCP connection (the agent's)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""

    def send(self, msg: dict[str, Any]) -> None:
        self.sock.sendall(json.dumps(msg).encode() + b"\n")

    def _read(self, timeout_s: float | None) -> list[dict[str, Any]]:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return []
        chunk = self.sock.recv(65536)
        if not chunk:
            raise HilError("the vcan guest's firmware agent closed its connection (did the guest stop?)")
        self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        return [json.loads(ln) for ln in lines if ln.strip()]

    def poll(self, on_event: Any) -> None:
        for msg in self._read(0.0):
            on_event(msg)

    def request(self, msg: dict[str, Any], on_event: Any, timeout_s: float = 30.0) -> dict[str, Any]:
        self.send(msg)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            for m in self._read(left):
                if "event" in m:
                    on_event(m)
                else:
                    return m
        raise HilError(f"the vcan guest's firmware agent did not answer {msg.get('op')!r} within {timeout_s:g} s")


class BusGuest:
    """A vcan guest serving vcan0 (``canserver``) on virtio-serial ports and a firmware agent on a forwarded port
    of this machine."""

    def __init__(self, proc: subprocess.Popen[str], bus: tuple[vm.SerialPort, ...], agent: vm.PortForward,
                 conn: _Lines, tmp: tempfile.TemporaryDirectory[str]) -> None:  # fmt: skip
        self.proc = proc
        self.bus = bus
        self.agent = agent
        self.conn = conn
        self._tmp = tmp

    def bus_options(self, connection: int = 0) -> dict[str, Any]:
        """python-can's ``socketcand`` bus options of the guest's bus connection ``connection`` (0: the loop's,
        1: its fault layer's forger, which is given no bus frames; each takes one client at a time):
        ``can.Bus(interface="socketcand", **bus_options(i))``."""
        if not 0 <= connection < len(self.bus):
            raise ValueError(f"the vcan guest serves {len(self.bus)} bus connections (0-{len(self.bus) - 1}), "
                             f"not {connection}")  # fmt: skip
        p = self.bus[connection]
        return {"host": p.host_addr, "port": p.host_port, "tcp_tune": True}

    def firmware(self, local: FirmwareProcess) -> RemoteFirmware:
        """``local`` (as the loop would start it here) started in the guest instead."""
        return RemoteFirmware(self.conn, local)

    @classmethod
    def boot(cls, *, timeout_s: float = 3600.0, cpus: int | None = None, progress: bool = True) -> BusGuest:
        """Boot the guest and return once both servers answer (HilError if they do not)."""
        exe = canserver()
        try:
            vm.ensure_installed()
            bus = tuple(vm.SerialPort("127.0.0.1", vm.check_listen("127.0.0.1", 0), f"twmr.bus{i}")
                        for i in range(BUS_CONNECTIONS))  # fmt: skip
            agent = vm.forward_port("127.0.0.1", 0)
        except (vm.VmError, ValueError) as exc:
            raise HilError(f"cannot prepare the vcan guest: {exc}") from exc
        agent = vm.PortForward(agent.host_addr, agent.host_port, AGENT_PORT)
        tmp = tempfile.TemporaryDirectory(prefix="twmr-busguest-")
        argv = [sys.executable, "-m", "twmr.hil.remote", "--canserver", str(exe), "--agent-port", str(AGENT_PORT)]
        argv += ["--serial", bus[0].name, *(x for p in bus[1:] for x in ("--serial-tx", p.name))]
        if progress:
            print(f"twmr: booting the vcan guest for the bus and the firmware ({_boot_estimate()}); "
                  "the loop runs here", file=sys.stderr)  # fmt: skip
        t0 = time.monotonic()
        proc = vm.start_in_guest(argv, rwdirs=[Path(tmp.name)], timeout_s=timeout_s, cpus=cpus,
                                 forwards=(agent,), serials=bus)  # fmt: skip
        try:
            conn = _connect_agent(agent, proc, t0 + BOOT_TIMEOUT_S)
        except BaseException:  # a failed boot, or Ctrl-C while it boots: stop the guest now
            _end_guest(proc, wait_s=0.0)
            tmp.cleanup()
            raise
        if progress:
            print(f"twmr: the vcan guest serves vcan0 on {bus[0].host_addr}:{bus[0].host_port} "
                  f"(booted in {time.monotonic() - t0:.0f} s)", file=sys.stderr)  # fmt: skip
        return cls(proc, bus, agent, conn, tmp)

    def close(self) -> None:
        with contextlib.suppress(OSError):  # a guest that is gone already
            self.conn.send({"op": "shutdown"})
        self.conn.sock.close()
        _end_guest(self.proc)
        self._tmp.cleanup()

    def __enter__(self) -> BusGuest:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _boot_estimate() -> str:
    from twmr.hil.guest import boot_estimate

    return boot_estimate()


def _connect_agent(agent: vm.PortForward, proc: subprocess.Popen[str], deadline: float) -> _Lines:
    """Connect to the agent once it is up: QEMU accepts on the host port before the guest listens (and then
    drops the connection), so a connection counts only when the agent's hello line arrives."""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr is not None else ""
            raise HilError(f"the vcan guest ended before its servers came up: {err.strip()[-600:]}")
        try:
            s = socket.create_connection((agent.host_addr, agent.host_port), timeout=2.0)
        except OSError:
            time.sleep(0.5)
            continue
        conn = _Lines(s)
        try:
            hello = conn._read(2.0)
        except (OSError, HilError, ValueError):
            hello = []
        if hello and hello[0].get("hello") == "twmr-agent":
            s.settimeout(None)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return conn
        s.close()
        time.sleep(0.5)
    raise HilError(f"the vcan guest's servers did not come up within {BOOT_TIMEOUT_S:g} s")


def _end_guest(proc: subprocess.Popen[str], wait_s: float = 60.0) -> None:
    """Let the guest power off on its own within ``wait_s`` (after ``shutdown``), else stop it."""
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        proc.terminate()  # run-in-guest.sh forwards it to the guest
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------------------- guest side ----
def serve_agent(srv: socket.socket) -> None:
    """The firmware agent on the listening ``srv``: one client; start / kill / stop the firmware it asks for,
    report its exits; returns on ``shutdown`` or when the client goes away (the firmware killed)."""
    conn_sock, _ = srv.accept()
    conn_sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn = _Lines(conn_sock)
    conn.send({"hello": "twmr-agent"})
    fw: FirmwareProcess | None = None
    while True:
        try:
            msgs = conn._read(_POLL_S)
        except HilError:
            msgs = [{"op": "shutdown"}]  # the host went away
        if fw is not None and not fw.alive() and fw.proc is not None:
            s = fw.kill()  # reaps it: the status and the whole stderr
            conn.send({"event": "exit", "status": s.status, "stderr": s.stderr})
        for m in msgs:
            op = m.get("op")
            if op == "start":
                if fw is not None:
                    fw.kill()
                try:
                    spec = dict(m["firmware"])
                    fw = FirmwareProcess(Path(spec.pop("exe")), spec.pop("channel"), **spec)
                    fw.start()
                except (HilError, KeyError, TypeError, ValueError, OSError) as exc:
                    conn.send({"ok": False, "error": str(exc)})
                    fw = None
                else:
                    conn.send({"ok": True})
            elif op in ("kill", "stop"):
                s = (fw.kill() if op == "kill" else fw.stop()) if fw is not None else ExitSummary(None)
                conn.send({"status": s.status, "stderr": s.stderr})
            elif op == "shutdown":
                if fw is not None:
                    fw.kill()
                return
            else:
                conn.send({"ok": False, "error": f"unknown op {op!r}"})


def main(argv: list[str] | None = None) -> int:
    """In the guest: start canserver on vcan0's serial ports, then serve the agent until the host says shutdown."""
    ap = argparse.ArgumentParser(prog="python -m twmr.hil.remote", description=main.__doc__)
    ap.add_argument("--canserver", type=Path, required=True)
    ap.add_argument("--serial", action="append", required=True, help="a virtio-serial port canserver serves")
    ap.add_argument("--serial-tx", action="append", default=[], help="one whose client only sends")
    ap.add_argument("--agent-port", type=int, default=AGENT_PORT)
    a = ap.parse_args(argv)
    ports = [*(x for n in a.serial for x in ("--serial", n)), *(x for n in a.serial_tx for x in ("--serial-tx", n))]
    server = subprocess.Popen([str(a.canserver), *ports], stdout=subprocess.PIPE, text=True)
    assert server.stdout is not None
    if server.stdout.readline().strip() != "ready":
        print("canserver did not start", file=sys.stderr)
        return 1
    try:
        serve_agent(socket.create_server(("0.0.0.0", a.agent_port)))
    finally:
        server.terminate()
        server.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
