"""The split run's firmware endpoint (twmr.hil.remote): the agent and RemoteFirmware, on the host, no CAN.

The agent runs in a thread on a loopback port and starts a stand-in firmware (a shell script that says
"ready" as the Linux firmware does); what crosses the agent's connection is what the loop sees of a
firmware in the guest: start, alive, an exit on its own with its status and stderr, kill, stop.
"""

from __future__ import annotations

import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from twmr.errors import HilError
from twmr.hil.firmware import FirmwareProcess
from twmr.hil.remote import RemoteFirmware, _Lines, serve_agent

SUMMARY = "twmr-fw: rejects id 1 dlc 2 crc 3 repeated 4 skipped 5 range 6"


def _script(tmp_path: Path, name: str, body: str) -> Path:
    p = tmp_path / name
    p.write_text("#!/bin/sh\n" + body)
    p.chmod(p.stat().st_mode | stat.S_IEXEC)
    return p


@pytest.fixture
def agent() -> Iterator[_Lines]:
    srv = socket.create_server(("127.0.0.1", 0))
    t = threading.Thread(target=serve_agent, args=(srv,), daemon=True)
    t.start()
    s = socket.create_connection(srv.getsockname(), timeout=10)
    conn = _Lines(s)
    hello = conn._read(10.0)
    assert hello == [{"hello": "twmr-agent"}]
    yield conn
    conn.send({"op": "shutdown"})
    t.join(10)
    assert not t.is_alive(), "the agent did not end on shutdown"
    s.close()
    srv.close()


def _fw(conn: _Lines, exe: Path) -> RemoteFirmware:
    return RemoteFirmware(conn, FirmwareProcess(exe, "vcan0", tick_us=0, ready_timeout_s=5.0))


def test_a_firmware_ending_on_its_own_is_reported_with_status_and_counters(agent: _Lines, tmp_path: Path) -> None:
    exe = _script(tmp_path, "fw", f'echo ready\nsleep 0.3\necho "{SUMMARY}" >&2\nexit 3\n')
    fw = _fw(agent, exe)
    fw.start()
    assert fw.alive()
    deadline = time.monotonic() + 10
    while fw.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not fw.alive()
    assert fw.describe_exit().startswith("firmware exited with status 3: ")
    s = fw.kill()  # nothing left to kill: the summary of the exit the agent reported
    assert s.status == 3
    assert list(s.rejects.values()) == [1, 2, 3, 4, 5, 6]


def test_a_kill_that_crosses_an_exit_on_its_own_returns_that_exits_summary(agent: _Lines, tmp_path: Path) -> None:
    # The exit event is on its way when the loop asks for a kill: the exit's status and counters are the answer.
    exe = _script(tmp_path, "fw", f'echo ready\necho "{SUMMARY}" >&2\nexit 3\n')
    fw = _fw(agent, exe)
    fw.start()
    time.sleep(1.0)  # the agent has seen the exit and sent the event; nobody has read it yet
    s = fw.kill()
    assert s.status == 3 and list(s.rejects.values()) == [1, 2, 3, 4, 5, 6]
    assert not fw.alive()


def test_kill_and_stop_end_a_running_firmware_and_a_restart_gets_a_fresh_one(agent: _Lines, tmp_path: Path) -> None:
    on_term = f'trap \'echo "{SUMMARY}" >&2; exit 0\' TERM\n'
    exe = _script(tmp_path, "fw", on_term + "echo ready\nwhile :; do sleep 0.05; done\n")
    fw = _fw(agent, exe)
    fw.start()
    assert fw.alive()
    killed = fw.kill()
    assert killed.status == -9 and not fw.alive()
    fw.start()  # the fault campaign's restart: the same endpoint boots again
    assert fw.alive()
    stopped = fw.stop()
    assert stopped.status == 0 and stopped.rejects["out_of_range"] == 6
    assert not fw.alive()


def test_a_firmware_that_never_says_ready_fails_start_in_one_line(agent: _Lines, tmp_path: Path) -> None:
    exe = _script(tmp_path, "fw", "echo 'cannot open vcan0' >&2\nexit 1\n")
    with pytest.raises(HilError, match=r"firmware did not become ready on vcan0 .*cannot open vcan0"):
        _fw(agent, exe).start()


def test_a_missing_executable_is_refused_by_the_agent_not_a_crash(agent: _Lines, tmp_path: Path) -> None:
    reply = agent.request({"op": "start", "firmware": {"exe": str(tmp_path / "nope"), "channel": "vcan0",
                                                        "tick_us": 0}}, lambda m: None)  # fmt: skip
    assert reply["ok"] is False and "not found or not executable" in reply["error"]
    assert agent.request({"op": "dance"}, lambda m: None) == {"ok": False, "error": "unknown op 'dance'"}


def test_an_agent_that_goes_away_is_a_hil_error_naming_it() -> None:
    srv = socket.create_server(("127.0.0.1", 0))
    s = socket.create_connection(srv.getsockname(), timeout=5)
    peer, _ = srv.accept()
    peer.close()
    with pytest.raises(HilError, match="firmware agent closed its connection"):
        _Lines(s).request({"op": "kill"}, lambda m: None, timeout_s=5)
    s.close()
    srv.close()


# ------------------------------------------------ which runs --vm auto splits --


@pytest.mark.parametrize(("extra", "where"), [
    ([], "split"),  # the main job's run: lockstep, the twmr profile, a firmware the runner starts
    (["--faults", "dup=0.01"], "split"),
    (["--vm", "bus"], "split"),
    (["--mode", "realtime"], "guest"),  # the network would sit inside the control loop
    (["--design", str(Path(__file__).resolve().parents[1] / "design" / "odrive.toml")], "guest"),
    (["--no-firmware"], "guest"),
    (["--channel", "vcan7"], "guest"),
    (["--vm", "always"], "guest"),
])  # fmt: skip
def test_auto_splits_the_runs_it_can_on_a_kernel_without_can(extra: list[str], where: str,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    import sys

    from twmr import cli
    from twmr.commands import hil as hil_cmd
    from twmr.hil import guest

    def boot(*_: object, **__: object) -> None:
        raise SystemExit("split")

    def whole(*_: object, **__: object) -> None:
        raise SystemExit("guest")

    monkeypatch.setattr(guest, "needs_vm", lambda choice, *_: choice in ("auto", "always"))
    monkeypatch.setattr(hil_cmd, "firmware_for", lambda *_: Path("fw"))
    monkeypatch.setattr(hil_cmd.BusGuest, "boot", boot)
    monkeypatch.setattr(guest, "run_command_in_guest", whole)
    argv = ["hil", "case1-rates", "--duration", "1", *extra]
    monkeypatch.setattr(sys, "argv", ["twmr", *argv])
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == where



def test_the_guests_bus_connections_are_counted_and_a_wrong_one_is_refused() -> None:
    from twmr.hil import vm as vm
    from twmr.hil.remote import BUS_CONNECTIONS, BusGuest

    ports = tuple(vm.SerialPort("127.0.0.1", 40000 + i, f"twmr.bus{i}") for i in range(BUS_CONNECTIONS))
    g = BusGuest(None, ports, None, None, None)  # type: ignore[arg-type]  # no guest: the options alone
    assert [g.bus_options(i)["port"] for i in range(BUS_CONNECTIONS)] == [40000, 40001]
    assert g.bus_options() == {"host": "127.0.0.1", "port": 40000, "tcp_tune": True}
    with pytest.raises(ValueError, match="serves 2 bus connections"):
        g.bus_options(2)
