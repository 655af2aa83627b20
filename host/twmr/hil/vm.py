"""Where SocketCAN comes from: the host kernel, or a virtme-ng guest with vcan (hil/vm/)."""

from __future__ import annotations

import errno
import ipaddress
import os
import re
import shutil
import socket
import subprocess
import sys
import sysconfig
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from twmr.files import REPO_ROOT

__all__ = [
    "GUEST_FAILED",
    "GUEST_NET_ADDR",
    "GUEST_VCAN_CHANNELS",
    "IN_GUEST_ENV",
    "PortForward",
    "VmError",
    "check_channel",
    "check_listen",
    "ensure_installed",
    "forward_port",
    "host_has_can",
    "in_guest",
    "run_in_guest",
    "vcan_setup_commands",
    "vcan_up",
    "vm_dir",
]

#: Exit status of run-in-guest.sh when the guest never reported one
#: (boot failure, timeout, vcan setup failure, bad usage).
GUEST_FAILED = 125
#: Set to "1" by hil/vm/run-in-guest.sh for the command it runs in the guest.
IN_GUEST_ENV = "TWMR_IN_GUEST"
#: Linux network interfaces as seen by sysfs (a module attribute so tests can
#: point it elsewhere).
SYS_CLASS_NET = Path("/sys/class/net")

#: The guest's address on QEMU's user-mode network (10.0.2.0/24, whose first DHCP lease is .15): where
#: run-in-guest.sh's ``--hostfwd`` connections arrive, and so what a server in the guest binds to.
GUEST_NET_ADDR = "10.0.2.15"
#: The CAN interfaces run-in-guest.sh brings up in every guest (tests/test_vm.py reads them from the script).
GUEST_VCAN_CHANNELS = ("vcan0", "vcan1")

_IFF_UP = 0x1
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")  # Linux IFNAMSIZ - 1
_MARKER = "twmr-vm:"  # prefix of run-in-guest.sh's own messages


class VmError(Exception):
    """The guest VM could not be installed or did not run the command."""


def check_channel(channel: str) -> str:
    """``channel``, refused (ValueError) unless it can be a Linux interface name: it goes into commands."""
    if not _CHANNEL_RE.match(channel) or channel in (".", ".."):
        raise ValueError(f"not a network interface name: {channel!r}")
    return channel


def vm_dir() -> Path:
    """The folder holding install.sh and run-in-guest.sh.

    TWMR_VM_DIR overrides it; the default is hil/vm/ of the source tree this
    module lives in.
    """
    env = os.environ.get("TWMR_VM_DIR")
    d = Path(env) if env else REPO_ROOT / "hil" / "vm"
    if not (d / "run-in-guest.sh").is_file():
        raise VmError(f"no run-in-guest.sh in {d}: run from a source checkout or set TWMR_VM_DIR")
    return d


def host_has_can() -> bool:
    """True if this kernel lets us open a raw SocketCAN socket (CONFIG_CAN)."""
    af_can = getattr(socket, "AF_CAN", None)
    can_raw = getattr(socket, "CAN_RAW", None)
    if af_can is None or can_raw is None:
        return False
    try:
        s = socket.socket(af_can, socket.SOCK_RAW, can_raw)
    except OSError:  # errno 97 EAFNOSUPPORT without CONFIG_CAN
        return False
    s.close()
    return True


def vcan_up(channel: str = "vcan0") -> bool:
    """True if the network interface `channel` exists and is administratively up."""
    check_channel(channel)
    if SYS_CLASS_NET.is_dir():
        try:
            flags = int((SYS_CLASS_NET / channel / "flags").read_text().strip(), 16)
        except (OSError, ValueError):
            return False
        return bool(flags & _IFF_UP)
    ip = shutil.which("ip") or ("/sbin/ip" if Path("/sbin/ip").exists() else None)
    if ip is None:
        return False
    r = subprocess.run(
        [ip, "-o", "link", "show", "dev", channel],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        return False
    m = re.search(r"<([^>]*)>", r.stdout)
    return m is not None and "UP" in m.group(1).split(",")


def vcan_setup_commands(channel: str = "vcan0", *, sudo: bool = True) -> list[str]:
    """Shell lines that create and raise a vcan interface on a kernel with CAN."""
    check_channel(channel)
    pre = "sudo " if sudo else ""
    return [
        f"{pre}modprobe vcan",
        f"{pre}ip link add dev {channel} type vcan",
        f"{pre}ip link set up {channel}",
    ]


@dataclass(frozen=True)
class PortForward:
    """A TCP port of the host forwarded into the guest: QEMU listens on ``host_addr:host_port`` and connects
    to ``GUEST_NET_ADDR:guest_port`` (user-mode networking's hostfwd; run-in-guest.sh ``--hostfwd``)."""

    host_addr: str
    host_port: int
    guest_port: int

    @property
    def spec(self) -> str:
        """The ``--hostfwd`` argument of run-in-guest.sh (QEMU's hostfwd syntax, minus the ``tcp:``)."""
        return f"{self.host_addr}:{self.host_port}-{GUEST_NET_ADDR}:{self.guest_port}"


@dataclass(frozen=True)
class SerialPort:
    """A virtio-serial port of the guest named ``name`` whose host end is a TCP socket QEMU listens on at
    ``host_addr:host_port`` (one connection at a time; run-in-guest.sh ``--serial``). No network stack on
    either side: under TCG a third of the guest's time per HIL step was its TCP/IP stack (docs/benchmarks.md)."""

    host_addr: str
    host_port: int
    name: str

    @property
    def spec(self) -> str:
        """The ``--serial`` argument of run-in-guest.sh."""
        return f"{self.host_addr}:{self.host_port}-{self.name}"


def check_listen(addr: str, port: int) -> int:
    """Check that a TCP server can listen on ``addr:port`` here (a free port, a local address); return the
    port (``port`` 0: a free one, picked now). Raises ``ValueError`` saying why not.

    ``addr`` is an IP address or ``localhost``: no name lookups (a slow resolver must not stall a check).
    Binds with SO_REUSEADDR, as servers do, so a port left in TIME_WAIT counts as free. Another program
    can still take the port before the server binds it; the server then fails in its own words.
    """
    if not 0 <= port <= 65535:
        raise ValueError(f"{port}: a TCP port is 0-65535 (0: any free one)")
    try:
        ip = ipaddress.ip_address("127.0.0.1" if addr == "localhost" else addr)
    except ValueError:
        raise ValueError(f"{addr!r} is not an IP address (e.g. 127.0.0.1, 0.0.0.0, ::1)") from None
    family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((str(ip), port))
            s.listen()
        except OSError as exc:
            why = {
                errno.EADDRINUSE: "the port is in use (another live view?)",
                errno.EADDRNOTAVAIL: "not an address of this machine",
                errno.EACCES: "ports below 1024 need root",
            }.get(exc.errno or 0, exc.strerror or str(exc))
            raise ValueError(f"cannot listen on {ip}:{port} here: {why}") from None
        return int(s.getsockname()[1])


def forward_port(host_addr: str, port: int) -> PortForward:
    """The forward of ``host_addr:port`` on the host to the same port in the guest, checked now (before a
    boot): the host side must be able to listen there (``check_listen``; port 0 picks a free one), and be
    IPv4, which is all QEMU's hostfwd listens on. Raises ``ValueError`` saying why not."""
    if host_addr == "localhost":
        host_addr = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host_addr)
    except ValueError:
        ip = None  # check_listen says what is wrong with it
    if ip is not None and ip.version != 4:
        raise ValueError("QEMU forwards the guest's port and listens on IPv4 addresses only")
    free = check_listen(host_addr, port)
    return PortForward(host_addr, free, free)


def in_guest() -> bool:
    """True inside a command started by hil/vm/run-in-guest.sh."""
    return os.environ.get(IN_GUEST_ENV) == "1"


def _vm_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """os.environ (+ extra), pointing the scripts at our venv's virtme-ng."""
    env = {**os.environ, **(extra or {})}
    if "PYTHON" not in env and sys.prefix != sys.base_prefix:
        env["PYTHON"] = sys.executable  # we run in a venv: use/install vng there
    if "TWMR_VNG" not in env:
        vng = Path(sysconfig.get_path("scripts")) / "vng"
        if vng.is_file() and os.access(vng, os.X_OK):
            env["TWMR_VNG"] = str(vng)
    return env


def _tail(text: str, n: int = 30) -> str:
    return "\n".join(text.rstrip().splitlines()[-n:])


def _guest_command(rwdirs: Sequence[Path], timeout_s: float, memory: str, cpus: int | None,
                   forwards: Sequence[PortForward], serials: Sequence[SerialPort] = ()) -> list[str]:  # fmt: skip
    """run-in-guest.sh's command line, up to its ``--``."""
    if timeout_s <= 0:
        raise ValueError("run_in_guest: timeout_s must be positive")
    cmd = ["bash", str(vm_dir() / "run-in-guest.sh")]
    for d in rwdirs:
        cmd += ["--rwdir", str(Path(d).resolve())]
    cmd += ["--memory", memory, "--timeout", f"{timeout_s:g}"]
    if cpus is not None:
        cmd += ["--cpus", str(cpus)]
    for f in forwards:
        cmd += ["--hostfwd", f.spec]
    for p in serials:
        cmd += ["--serial", p.spec]
    return cmd


def start_in_guest(argv: Sequence[str], rwdirs: Sequence[Path] = (), timeout_s: float = 600.0, *,
                   memory: str = "1G", cpus: int | None = None, env: Mapping[str, str] | None = None,
                   forwards: Sequence[PortForward] = (),
                   serials: Sequence[SerialPort] = ()) -> subprocess.Popen[str]:  # fmt: skip
    """Start ``argv`` in a fresh guest as ``run_in_guest`` does, and return at once: the guest boots while
    the caller goes on (``twmr.hil.remote`` serves the guest's bus and firmware to a loop here). The
    process's stdout and stderr are pipes; the caller waits for it, or terminates it."""
    if not argv:
        raise ValueError("start_in_guest: empty argv")
    cmd = [*_guest_command(rwdirs, timeout_s, memory, cpus, forwards, serials), "--", *argv]
    return subprocess.Popen(cmd, env=_vm_env(env), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def run_in_guest(
    argv: Sequence[str],
    rwdirs: Sequence[Path] = (),
    timeout_s: float = 600.0,
    *,
    memory: str = "1G",
    cpus: int | None = None,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    capture: bool = True,
    check_vm: bool = True,
    progress: Callable[[str], None] | None = None,
    forwards: Sequence[PortForward] = (),
) -> subprocess.CompletedProcess[str]:
    """Run `argv` in a fresh guest with vcan0/vcan1 up; return its result.

    The command runs as root in `cwd` (default: ours) with our PATH,
    VIRTUAL_ENV, PYTHON*/TWMR_*/PYTEST_* variables (plus `env`, merged over
    os.environ). Only the `rwdirs` folders keep its writes. Its exit status
    and output come back in the CompletedProcess. With `check_vm`, a guest
    that never reported an exit status (boot failure, timeout) raises
    VmError instead of returning GUEST_FAILED. Each of ``forwards`` is a
    host port QEMU forwards to the guest (whose NIC then has
    GUEST_NET_ADDR); without them the guest has no network.

    With ``progress``, the command's stderr is streamed while the guest runs: ``progress`` gets every
    chunk the command writes to it (its progress lines and bars, as written), plus one line when the
    guest has booted and the command starts. The CompletedProcess then holds the same output as without.
    """
    cmd = _guest_command(rwdirs, timeout_s, memory, cpus, forwards)
    if not argv:
        raise ValueError("run_in_guest: empty argv")
    if progress is not None:
        return _run_streaming([*cmd, "--", *argv], timeout_s, cwd, _vm_env(env), check_vm, progress)
    cmd += ["--", *argv]
    try:
        r = subprocess.run(
            cmd,
            cwd=cwd,
            env=_vm_env(env),
            capture_output=capture,
            text=True,
            check=False,
            timeout=timeout_s + 60.0,  # the script enforces timeout_s itself
        )
    except subprocess.TimeoutExpired as e:
        raise VmError(f"run-in-guest.sh did not return within {timeout_s + 60:g} s") from e
    if check_vm and r.returncode == GUEST_FAILED:
        err = r.stderr or ""
        if not capture or _MARKER in err:
            raise VmError(
                "the guest VM did not run the command to completion"
                + (":\n" + _tail(err) if err else " (see the messages above)")
            )
    return r


def boot_record_path() -> Path:
    """Where the last measured guest boot time is kept (``$XDG_CACHE_HOME/twmr/guest-boot.txt``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "twmr" / "guest-boot.txt"


def last_boot() -> str | None:
    """The last measured boot on this machine as a phrase ("56 s at load 10.6 on 2026-12-15 01:51"), or None."""
    try:
        seconds, load, when = boot_record_path().read_text().split(" ", 2)
        return f"{float(seconds):.0f} s at load {float(load):.1f} on {when.strip()}"
    except (OSError, ValueError):
        return None


def _record_boot(seconds: float) -> None:
    try:
        path = boot_record_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{seconds:.1f} {os.getloadavg()[0]:.2f} {time.strftime('%Y-%m-%d %H:%M')}\n")
    except OSError:
        pass  # a cache, not a result


def _boot_line(results: Path, t0: float) -> str | None:
    """One line once the guest stage has started the command (from the script's timing file), else None."""
    try:
        timing = dict(
            ln.split("=", 1) for ln in (results / "timing").read_text().splitlines() if "=" in ln
        )
    except OSError:
        return None
    if "cmd_start_uptime" not in timing:
        return None
    up = float(timing["cmd_start_uptime"])
    _record_boot(time.monotonic() - t0)
    return (
        f"twmr: guest booted and set up vcan in {time.monotonic() - t0:.1f} s "
        f"(guest uptime {up:.1f} s); the command runs now\n"
    )


def _run_streaming(
    cmd: list[str],
    timeout_s: float,
    cwd: Path | None,
    env: dict[str, str],
    check_vm: bool,
    progress: Callable[[str], None],
) -> subprocess.CompletedProcess[str]:
    """run_in_guest with ``--results`` in a temp folder whose ``stderr`` file is tailed while the guest runs."""
    with tempfile.TemporaryDirectory(prefix="twmr-vm-") as tmp:
        work = Path(tmp)
        results = work / "results"
        full = [*cmd[:2], "--results", str(results), *cmd[2:]]
        out_path, err_path = work / "launcher.out", work / "launcher.err"
        t0 = time.monotonic()
        with out_path.open("wb") as out_f, err_path.open("wb") as err_f:
            proc = subprocess.Popen(full, cwd=cwd, env=env, stdout=out_f, stderr=err_f)
            offset = 0
            booted = False
            try:
                while True:
                    done = proc.poll() is not None
                    if not booted:
                        line = _boot_line(results, t0)
                        if line is not None:
                            booted = True
                            progress(line)
                    try:
                        with (results / "stderr").open("rb") as f:
                            f.seek(offset)
                            chunk = f.read()
                    except OSError:
                        chunk = b""
                    if chunk:
                        offset += len(chunk)
                        progress(chunk.decode(errors="replace"))
                    if done:
                        break
                    if time.monotonic() - t0 > timeout_s + 60.0:
                        proc.terminate()
                        proc.wait(timeout=30)
                        raise VmError(f"run-in-guest.sh did not return within {timeout_s + 60:g} s")
                    time.sleep(0.25)
            except BaseException:
                if proc.poll() is None:  # Ctrl-C or a timeout: the script stops the guest on TERM
                    proc.terminate()
                    try:
                        proc.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                raise
        r = subprocess.CompletedProcess(
            full, proc.returncode, out_path.read_text(errors="replace"), err_path.read_text(errors="replace")
        )
    if check_vm and r.returncode == GUEST_FAILED and _MARKER in (r.stderr or ""):
        raise VmError("the guest VM did not run the command to completion:\n" + _tail(r.stderr))
    return r


def ensure_installed(python: str | None = None) -> str:
    """Run hil/vm/install.sh (fast when all is present); return its report.

    `python` is the interpreter to pip-install virtme-ng into (default: the
    repo's .venv, else python3; see install.sh). Raises VmError naming what
    is missing if the install fails.
    """
    env = _vm_env({"PYTHON": python} if python is not None else None)
    r = subprocess.run(
        ["bash", str(vm_dir() / "install.sh")],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        msg = _tail(r.stderr or r.stdout, 10) or f"exit status {r.returncode}"
        raise VmError(f"hil/vm/install.sh failed:\n{msg}")
    return r.stdout
