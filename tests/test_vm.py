"""twmr.hil.vm and hil/vm/: CAN detection, vcan commands, the guest launcher's command line, one real guest boot."""

from __future__ import annotations

import errno
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from twmr.hil import vm as vm

VM_DIR = Path(__file__).resolve().parents[1] / "hil" / "vm"


# ---------------------------------------------------------------- detection --


def test_host_has_can_false_when_kernel_lacks_af_can(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_can(*_a: Any, **_k: Any) -> socket.socket:
        raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")

    monkeypatch.setattr(vm.socket, "socket", no_can)
    assert vm.host_has_can() is False


def test_host_has_can_true_and_closes_the_probe(monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[tuple[object, ...]] = []
    closed: list[bool] = []

    class FakeSocket:
        def __init__(self, *args: object) -> None:
            opened.append(args)

        def close(self) -> None:
            closed.append(True)

    monkeypatch.setattr(vm.socket, "AF_CAN", 29, raising=False)
    monkeypatch.setattr(vm.socket, "CAN_RAW", 1, raising=False)
    monkeypatch.setattr(vm.socket, "socket", FakeSocket)
    assert vm.host_has_can() is True
    assert opened == [(29, socket.SOCK_RAW, 1)]
    assert closed == [True]


def test_host_has_can_false_without_af_can_constant(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(vm.socket, "AF_CAN", raising=False)
    assert vm.host_has_can() is False


def _fake_iface(root: Path, name: str, flags: str) -> None:
    (root / name).mkdir(parents=True)
    (root / name / "flags").write_text(flags + "\n")


def test_vcan_up_reads_the_iff_up_flag(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _fake_iface(tmp_path, "vcan0", "0xc1")  # UP|NOARP|RUNNING, as a live vcan shows
    _fake_iface(tmp_path, "vcan1", "0x80")  # NOARP only: exists but down
    (tmp_path / "vcan2").mkdir()  # no flags file
    monkeypatch.setattr(vm, "SYS_CLASS_NET", tmp_path)
    assert vm.vcan_up("vcan0") is True
    assert vm.vcan_up("vcan1") is False
    assert vm.vcan_up("vcan2") is False
    assert vm.vcan_up("can7") is False


@pytest.mark.parametrize("bad", ["", "../etc", "a/b", "x" * 16, "vcan 0", ".."])
def test_channel_names_are_validated(bad: str) -> None:
    with pytest.raises(ValueError):
        vm.vcan_up(bad)
    with pytest.raises(ValueError):
        vm.vcan_setup_commands(bad)


def test_vcan_setup_commands() -> None:
    assert vm.vcan_setup_commands("vcan0") == [
        "sudo modprobe vcan",
        "sudo ip link add dev vcan0 type vcan",
        "sudo ip link set up vcan0",
    ]
    assert vm.vcan_setup_commands("vcan3", sudo=False)[1:] == [
        "ip link add dev vcan3 type vcan",
        "ip link set up vcan3",
    ]


def test_in_guest_follows_the_wrapper_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(vm.IN_GUEST_ENV, raising=False)
    assert vm.in_guest() is False
    monkeypatch.setenv(vm.IN_GUEST_ENV, "0")
    assert vm.in_guest() is False
    monkeypatch.setenv(vm.IN_GUEST_ENV, "1")
    assert vm.in_guest() is True


# -------------------------------------------------------- launcher plumbing --


class _Recorder:
    """Stands in for subprocess.run; remembers the call, returns a canned result."""

    def __init__(self, returncode: int = 0, stdout: str = "", stderr: str = "") -> None:
        self.calls: list[tuple[list[str], dict[str, Any]]] = []
        self.result = (returncode, stdout, stderr)

    def __call__(self, cmd: list[str], **kw: Any) -> subprocess.CompletedProcess[str]:
        self.calls.append((cmd, kw))
        rc, out, err = self.result
        return subprocess.CompletedProcess(cmd, rc, out, err)


def test_run_in_guest_command_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    rec = _Recorder(3, "out\n", "err\n")
    monkeypatch.setattr(vm.subprocess, "run", rec)
    r = vm.run_in_guest(["python", "-c", "x"], [tmp_path], 42.0, env={"TWMR_X": "1"})
    assert (r.returncode, r.stdout, r.stderr) == (3, "out\n", "err\n")
    (cmd, kw) = rec.calls[0]
    assert cmd[:2] == ["bash", str(VM_DIR / "run-in-guest.sh")]
    assert cmd[2:] == [
        "--rwdir",
        str(tmp_path.resolve()),
        "--memory",
        "1G",
        "--timeout",
        "42",
        "--",
        "python",
        "-c",
        "x",
    ]
    assert kw["env"]["TWMR_X"] == "1"
    assert kw["env"]["PATH"] == os.environ["PATH"]
    assert kw["timeout"] > 42.0


def test_run_in_guest_raises_when_the_guest_gives_no_exit_code(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(vm.subprocess, "run", _Recorder(125, "", "twmr-vm: timed out after 5 s\n"))
    with pytest.raises(vm.VmError, match="timed out after 5 s"):
        vm.run_in_guest(["true"], [], 5)
    # 125 from the command itself (no launcher message) is just an exit status
    monkeypatch.setattr(vm.subprocess, "run", _Recorder(125, "", "mine\n"))
    assert vm.run_in_guest(["sh", "-c", "exit 125"], [], 5).returncode == 125


def test_run_in_guest_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        vm.run_in_guest([], [], 5)
    with pytest.raises(ValueError):
        vm.run_in_guest(["true"], [], 0)


def test_ensure_installed_reports_the_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    err = "twmr-vm install: ERROR: missing packages: kmod -- run as root\n"
    monkeypatch.setattr(vm.subprocess, "run", _Recorder(1, "", err))
    with pytest.raises(vm.VmError, match="missing packages: kmod -- run as root"):
        vm.ensure_installed()


def test_ensure_installed_passes_python(monkeypatch: pytest.MonkeyPatch) -> None:
    rec = _Recorder(0, "twmr-vm install: ready\n")
    monkeypatch.setattr(vm.subprocess, "run", rec)
    assert "ready" in vm.ensure_installed(python="/opt/py/bin/python")
    cmd, kw = rec.calls[0]
    assert cmd == ["bash", str(VM_DIR / "install.sh")]
    assert kw["env"]["PYTHON"] == "/opt/py/bin/python"


def test_vm_dir_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("TWMR_VM_DIR", str(tmp_path))
    with pytest.raises(vm.VmError, match=r"no run-in-guest\.sh"):
        vm.vm_dir()
    monkeypatch.delenv("TWMR_VM_DIR")
    assert vm.vm_dir() == VM_DIR


@pytest.mark.parametrize("script", ["install.sh", "run-in-guest.sh"])
def test_scripts_are_executable_and_parse(script: str) -> None:
    path = VM_DIR / script
    assert os.access(path, os.X_OK), f"{path} is not executable"
    subprocess.run(["bash", "-n", str(path)], check=True)


def test_the_guests_can_interfaces_are_the_ones_the_script_brings_up() -> None:
    """One list: the split run's check (twmr.hil.vm.GUEST_VCAN_CHANNELS) and the guest's setup loop agree."""
    loops = re.findall(r"^\s*for ch in ([^;]+); do$", (VM_DIR / "run-in-guest.sh").read_text(), re.M)
    assert [tuple(loop.split()) for loop in loops] == [vm.GUEST_VCAN_CHANNELS]


@pytest.mark.parametrize("script", ["install.sh", "run-in-guest.sh"])
def test_scripts_are_shellcheck_clean(script: str) -> None:
    # A visible skip where shellcheck is missing (apt-get install shellcheck), not an assert that silently never ran.
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck is not installed (apt-get install shellcheck)")
    r = subprocess.run(["shellcheck", str(VM_DIR / script)], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout


def test_run_in_guest_sh_usage_errors_exit_125() -> None:
    script = str(VM_DIR / "run-in-guest.sh")
    for args in ([], ["--bogus", "--", "true"], ["--timeout", "soon", "--", "true"]):
        r = subprocess.run(["bash", script, *args], capture_output=True, text=True, check=False)
        assert r.returncode == 125, (args, r.stderr)
        assert "twmr-vm" in r.stderr or "Usage" in r.stderr or "run-in-guest.sh" in r.stderr


# ------------------------------------------------------- forwarded ports --


def test_run_in_guest_passes_each_forward_as_hostfwd(monkeypatch: pytest.MonkeyPatch) -> None:
    rec = _Recorder()
    monkeypatch.setattr(vm.subprocess, "run", rec)
    fwd = vm.PortForward("127.0.0.1", 8765, 9000)
    vm.run_in_guest(["true"], [], 5, forwards=[fwd])
    cmd = rec.calls[0][0]
    i = cmd.index("--hostfwd")
    assert cmd[i + 1] == f"127.0.0.1:8765-{vm.GUEST_NET_ADDR}:9000" == fwd.spec
    assert cmd.index("--") > i + 1  # a launcher option, before the command


def test_check_listen_refuses_a_busy_port_and_picks_a_free_one() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ValueError, match="in use"):
            vm.check_listen("127.0.0.1", port)
        with pytest.raises(ValueError, match="in use"):
            vm.forward_port("localhost", port)
    assert vm.check_listen("127.0.0.1", port) == port  # free again once closed
    free = vm.check_listen("127.0.0.1", 0)
    assert 0 < free <= 65535
    fwd = vm.forward_port("127.0.0.1", 0)
    assert fwd.host_port == fwd.guest_port and fwd.host_port > 0 and fwd.host_addr == "127.0.0.1"


@pytest.mark.parametrize(
    ("addr", "port", "why"),
    [
        ("127.0.0.1", 70000, "0-65535"),
        ("127.0.0.1", -1, "0-65535"),
        ("example.org", 8765, "not an IP address"),  # no lookups
        ("", 8765, "not an IP address"),
        ("203.0.113.9", 8765, "not an address of this machine"),  # TEST-NET-3: never local
    ],
)
def test_check_listen_says_why_not(addr: str, port: int, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        vm.check_listen(addr, port)


def test_forward_port_wants_ipv4_as_qemu_does() -> None:
    with pytest.raises(ValueError, match="IPv4"):
        vm.forward_port("::1", 8765)
    assert vm.forward_port("localhost", 0).host_addr == "127.0.0.1"


_FAKE_VNG = """#!/usr/bin/env bash
printf '%s\n' "$@" >"$TWMR_TEST_VNG_ARGS"
exit 1
"""


def _launch_with_fake_vng(tmp_path: Path, *opts: str) -> tuple[subprocess.CompletedProcess[str], list[str], Path]:
    """run-in-guest.sh with a vng that records its arguments and boots nothing: (result, vng argv, results dir)."""
    vng = tmp_path / "vng"
    vng.write_text(_FAKE_VNG)
    vng.chmod(0o755)
    kernel = tmp_path / "vmlinuz"
    kernel.write_text("")
    results = tmp_path / "results"
    args_file = tmp_path / "vng-args"
    env = {**os.environ, "TWMR_VNG": str(vng), "TWMR_VM_KERNEL": str(kernel), "TWMR_TEST_VNG_ARGS": str(args_file)}
    r = subprocess.run(["bash", str(VM_DIR / "run-in-guest.sh"), "--results", str(results), *opts, "--", "true"],
                       capture_output=True, text=True, env=env, check=False, timeout=60)  # fmt: skip
    return r, args_file.read_text().splitlines() if args_file.exists() else [], results


def test_hostfwd_gives_the_guest_a_restricted_nic_with_the_forwards(tmp_path: Path) -> None:
    r, argv, results = _launch_with_fake_vng(
        tmp_path, "--hostfwd", "127.0.0.1:8765-10.0.2.15:8765", "--hostfwd=0.0.0.0:9000-10.0.2.15:9001"
    )
    assert r.returncode == 125  # the fake vng booted nothing
    qemu = next(a for a in argv if a.startswith("--qemu-opts="))
    assert (
        " -netdev user,id=twmrnet,restrict=on,hostfwd=tcp:127.0.0.1:8765-10.0.2.15:8765,"
        "hostfwd=tcp:0.0.0.0:9000-10.0.2.15:9001 -device virtio-net-pci,netdev=twmrnet,mac=52:54:00:74:77:01"
    ) in qemu
    mac, addr = (results / "net").read_text().split()
    assert mac in qemu and addr == "10.0.2.15"  # what the guest stage gives the NIC it finds by that MAC


def test_without_hostfwd_the_guest_has_no_network(tmp_path: Path) -> None:
    r, argv, results = _launch_with_fake_vng(tmp_path)
    assert r.returncode == 125 and argv, r.stderr
    assert not any("-netdev" in a or "--net" in a for a in argv), argv
    assert not (results / "net").exists()


@pytest.mark.parametrize(
    "spec",
    [
        "8765",
        "127.0.0.1:8765",
        "localhost:8765-10.0.2.15:8765",  # QEMU takes no names
        "127.0.0.1:0-10.0.2.15:8765",
        "127.0.0.1:65536-10.0.2.15:8765",
        "127.0.0.1:8765-10.0.2.15:99999",
        "256.0.0.1:8765-10.0.2.15:8765",
        "127.0.0.1:8765-192.168.1.5:8765",  # outside QEMU's user network
        "127.0.0.1:8765-10.0.2.2:8765",  # QEMU's own gateway
        "127.0.0.1:8765-10.0.2.15:8765;reboot",
    ],
)
def test_a_bad_hostfwd_is_a_usage_error_before_any_boot(tmp_path: Path, spec: str) -> None:
    r, argv, _ = _launch_with_fake_vng(tmp_path, "--hostfwd", spec)
    assert r.returncode == 125 and "--hostfwd" in r.stderr, r.stderr
    assert argv == []  # vng never ran


def test_forwards_to_two_guest_addresses_are_refused(tmp_path: Path) -> None:
    r, argv, _ = _launch_with_fake_vng(
        tmp_path, "--hostfwd", "127.0.0.1:1-10.0.2.15:1", "--hostfwd", "127.0.0.1:2-10.0.2.16:2"
    )
    assert r.returncode == 125 and "one guest address" in r.stderr and argv == []


def test_serial_gives_the_guest_named_virtio_ports_with_tcp_host_ends(tmp_path: Path) -> None:
    r, argv, results = _launch_with_fake_vng(
        tmp_path, "--serial", "127.0.0.1:8766-twmr.bus0", "--serial=127.0.0.1:8767-twmr.bus1"
    )
    assert r.returncode == 125, r.stderr  # the fake vng booted nothing
    qemu = next(a for a in argv if a.startswith("--qemu-opts="))
    assert qemu.count("-device virtio-serial-pci") == 1
    for i, (port, name) in enumerate([(8766, "twmr.bus0"), (8767, "twmr.bus1")]):
        assert (f" -chardev socket,id=twmrser{i},host=127.0.0.1,port={port},server=on,wait=off,nodelay=on"
                f" -device virtserialport,chardev=twmrser{i},name={name}") in qemu  # fmt: skip
    assert (results / "serial").read_text().split() == ["twmr.bus0", "twmr.bus1"]  # the guest stage waits for them
    assert "-netdev" not in qemu  # ports, not a network


def test_start_in_guest_passes_each_serial_port(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[str]] = []
    monkeypatch.setattr(vm.subprocess, "Popen", lambda cmd, **kw: calls.append(cmd))
    p = vm.SerialPort("127.0.0.1", 8766, "twmr.bus0")
    vm.start_in_guest(["true"], serials=[p])
    cmd = calls[0]
    i = cmd.index("--serial")
    assert cmd[i + 1] == "127.0.0.1:8766-twmr.bus0" == p.spec and cmd.index("--") > i + 1


@pytest.mark.parametrize("opts, why", [
    (["--serial", "127.0.0.1:8766"], "--serial wants"),
    (["--serial", "localhost:8766-twmr.bus0"], "--serial wants"),  # QEMU takes no names
    (["--serial", "127.0.0.1:0-twmr.bus0"], "--serial wants"),
    (["--serial", "127.0.0.1:8766-bus,id=x"], "--serial wants"),  # would inject QEMU options
    (["--serial", "127.0.0.1:8766-a b"], "--serial wants"),
    (["--serial", "127.0.0.1:1-bus", "--serial", "127.0.0.1:2-bus"], "given twice"),
])  # fmt: skip
def test_a_bad_serial_is_a_usage_error_before_any_boot(tmp_path: Path, opts: list[str], why: str) -> None:
    r, argv, _ = _launch_with_fake_vng(tmp_path, *opts)
    assert r.returncode == 125 and why in r.stderr, r.stderr
    assert argv == []  # vng never ran


# ------------------------------------------------------------ a real guest --

_GUEST_PROBE = textwrap.dedent(
    """
    import os, socket, struct, sys
    fmt = "=IB3x8s"  # struct can_frame
    tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    rx.settimeout(10.0)
    tx.bind(("vcan0",))
    rx.bind(("vcan0",))
    tx.send(struct.pack(fmt, 0x123, 4, bytes([1, 2, 3, 4]).ljust(8, b"\\0")))
    can_id, dlc, data = struct.unpack(fmt, rx.recv(16))
    print(f"frame {can_id:#x} {dlc} {data[:dlc].hex()}")
    print("cwd", os.getcwd())
    print("token", os.environ.get("TWMR_TEST_TOKEN"), "in_guest", os.environ.get("TWMR_IN_GUEST"))
    print("vcan1", open("/sys/class/net/vcan1/operstate").read().strip())
    open(os.path.join(sys.argv[1], "written"), "w").write("kept")
    print("to stderr", file=sys.stderr)
    sys.exit(3)
    """
)


@pytest.mark.vm
@pytest.mark.slow
def test_guest_has_vcan_and_returns_exit_code_output_and_files(tmp_path: Path) -> None:
    try:
        vm.ensure_installed()
    except vm.VmError as e:
        pytest.fail(f"cannot set up the guest VM: {e}")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    r = vm.run_in_guest(
        [sys.executable, "-c", _GUEST_PROBE, str(out_dir)],
        [out_dir],
        300.0,
        cwd=tmp_path,
        env={"TWMR_TEST_TOKEN": "t0k3n"},
    )
    assert r.returncode == 3, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert "frame 0x123 4 01020304" in lines, r.stdout
    assert f"cwd {tmp_path}" in lines, r.stdout
    assert "token t0k3n in_guest 1" in lines, r.stdout
    assert "vcan1 unknown" in lines, r.stdout  # vcan reports "unknown" operstate when up
    assert r.stderr.strip().endswith("to stderr"), r.stderr
    assert "virtme" not in r.stdout and "Linux version" not in r.stdout  # no console noise
    assert (out_dir / "written").read_text() == "kept"
