"""The live view of a HIL run inside the vcan guest, watched from the host through the forwarded port.

``twmr hil --live PORT`` on a host without CAN boots the guest with QEMU forwarding 127.0.0.1:PORT here to
the guest's NIC, where the view listens; a WebSocket client on the host connects to 127.0.0.1:PORT, as
Foxglove on the engineer's machine would. Boots the guest (marker ``vm``; ``make test-host`` requires it).
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from test_recording import _watch_when_up
from twmr import cli
from twmr.commands import hil as hil_cmd
from twmr.hil import guest as guest
from twmr.hil import vm as vm
from twmr.hil.liveview import ADVERTISE_ENV, LiveView
from twmr.hil.recording import TOPIC_FRAMES, TOPIC_STATE

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------- the host side, no boot --


@pytest.fixture
def guest_call(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """``twmr hil`` as on a host without CAN, with the guest run replaced by a recorder of its arguments."""
    calls: list[dict] = []

    def fake(command: str, argv: list[str], outputs: dict, **kw: object) -> dict:
        calls.append({"command": command, "argv": argv, **kw})
        raise SystemExit(0)  # the report is not the point here

    monkeypatch.setattr(guest, "needs_vm", lambda *_: True)
    monkeypatch.setattr(hil_cmd, "firmware_for", lambda *_: Path("fw"))
    monkeypatch.setattr(guest, "run_command_in_guest", fake)
    return calls


def _hil(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    argv = [*argv, "--vm", "always"]  # the whole command in the guest (auto would split this run)
    monkeypatch.setattr(sys, "argv", ["twmr", "hil", *argv])
    with pytest.raises(SystemExit):
        cli.main(["hil", *argv])


def test_live_in_the_guest_forwards_the_port_and_serves_on_the_guest_nic(
    guest_call: list[dict], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    port = _free_port()
    _hil(["case1-rates", "--live", str(port), "--duration", "1", "--live-host", "127.0.0.1"], monkeypatch)
    (call,) = guest_call
    assert call["forwards"] == [vm.PortForward("127.0.0.1", port, port)]
    assert call["env"] == {ADVERTISE_ENV: f"127.0.0.1:{port}"}
    # the user's --live/--live-host are gone; the guest's view listens on its NIC, the forward's far end
    assert call["argv"] == ["case1-rates", "--duration", "1", "--live", str(port), "--live-host", vm.GUEST_NET_ADDR]
    assert f"127.0.0.1:{port} here is forwarded to the guest's port {port}" in capsys.readouterr().err


def test_live_port_0_in_the_guest_is_picked_here(guest_call: list[dict], monkeypatch: pytest.MonkeyPatch) -> None:
    _hil(["case1-rates", "--live", "0"], monkeypatch)
    fwd = guest_call[0]["forwards"][0]
    assert fwd.host_port > 0 and fwd.guest_port == fwd.host_port
    assert guest_call[0]["argv"][-4:] == ["--live", str(fwd.host_port), "--live-host", vm.GUEST_NET_ADDR]


def test_without_live_the_guest_gets_no_forward(guest_call: list[dict], monkeypatch: pytest.MonkeyPatch) -> None:
    _hil(["case1-rates", "--duration", "1"], monkeypatch)
    assert guest_call[0]["forwards"] == [] and guest_call[0]["env"] == {}


@pytest.mark.parametrize(
    ("argv", "kept"),
    [
        (["s", "--live"], ["s"]),
        (["s", "--live", "--json"], ["s", "--json"]),
        (["--live", "9000", "s"], ["s"]),
        (["s", "--live=9000", "--live-host=0.0.0.0", "--json"], ["s", "--json"]),
        (["s", "--live-host", "0.0.0.0", "--live", "1"], ["s"]),
    ],
)
def test_strip_live(argv: list[str], kept: list[str]) -> None:
    assert hil_cmd._strip_live(argv) == kept


def test_a_forwarded_view_announces_the_hosts_end(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv(ADVERTISE_ENV, "127.0.0.1:9999")
    lv = LiveView(0)
    try:
        assert lv.address == "127.0.0.1:9999"
        assert lv.url.endswith("ds.url=ws%3A%2F%2F127.0.0.1%3A9999") and "ds=foxglove-websocket" in lv.url
    finally:
        lv.close()
    err = capsys.readouterr().err
    assert f"ws://127.0.0.1:9999 (forwarded to the guest's 127.0.0.1:{lv.port})" in err
    monkeypatch.delenv(ADVERTISE_ENV)
    lv = LiveView(0, announce=False)
    try:
        assert lv.address == f"127.0.0.1:{lv.port}" and lv.url == lv.server.app_url()
    finally:
        lv.close()


# ---------------------------------------------------------- a real guest --


def _lines(stream: object) -> queue.Queue[str]:
    """The lines of ``stream`` as they come, through a thread (a readline that blocks cannot time out)."""
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for ln in stream:  # type: ignore[attr-defined]
            q.put(ln)
        q.put("")

    threading.Thread(target=pump, daemon=True).start()
    return q


@pytest.mark.vm
@pytest.mark.slow
def test_a_host_client_watches_twmr_hil_live_running_in_the_guest() -> None:
    try:
        vm.ensure_installed()
    except vm.VmError as e:
        pytest.fail(f"cannot set up the guest VM: {e}")
    port = _free_port()
    # 4 simulated seconds: a few seconds of run in the emulated guest, long enough to be watched while it runs.
    cmd = [sys.executable, "-m", "twmr.cli", "hil", "case1-rates", "--duration", "4", "--vm", "always",
           "--live", str(port), "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO / "host")})  # fmt: skip
    try:
        assert proc.stderr is not None and proc.stdout is not None
        err = _lines(proc.stderr)
        seen: list[str] = []
        t_end = time.monotonic() + 300  # a boot under load takes a minute or more
        while not any("live view on" in ln for ln in seen) and time.monotonic() < t_end:
            try:
                ln = err.get(timeout=max(0.1, t_end - time.monotonic()))
            except queue.Empty:
                break
            assert ln, "twmr exited before its live view started:\n" + "".join(seen)
            seen.append(ln)
        text = "".join(seen)
        # The host says which of its ports it forwards, before the boot; the guest's view names that address.
        assert f"127.0.0.1:{port} here is forwarded to the guest's port {port}" in text, text
        line = next(ln for ln in seen if "live view on" in ln)
        assert f"ws://127.0.0.1:{port} (forwarded to the guest's {vm.GUEST_NET_ADDR}:{port})" in line, line
        assert f"ds.url=ws%3A%2F%2F127.0.0.1%3A{port}" in line, line  # the link opens the host's end
        running: list[bool] = []  # asked as the messages arrive, not after the client's close handshake
        channels, got = asyncio.run(
            _watch_when_up(port, {TOPIC_STATE, TOPIC_FRAMES}, 20, on_done=lambda: running.append(proc.poll() is None))
        )
        out, rest = proc.communicate(timeout=300)
        assert proc.returncode == 0, text + rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert running[:1] == [True], "the messages must arrive while the run goes on"
    assert channels[TOPIC_STATE]["schemaName"] == "twmr.PlantState"
    assert got[TOPIC_STATE] and {"t_s", "tilt_rad"} <= set(got[TOPIC_STATE][0])
    assert got[TOPIC_FRAMES] and {"id", "direction"} <= set(got[TOPIC_FRAMES][0])
    report = json.loads(out)
    assert report["mismatches"] == 0 and report["steps"] > 0
