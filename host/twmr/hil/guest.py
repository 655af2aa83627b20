"""Re-running a ``twmr`` command inside the vcan guest kernel when this one has no CAN (``twmr hil``, ``twmr faults``).

The command runs again in the guest (``hil/vm/run-in-guest.sh`` through
``twmr.hil.vm``) with ``--vm never`` and a hidden ``--result-file``; its JSON
result and any output files come back through a shared folder (the only
writes the guest keeps), and the host prints them.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from twmr.errors import HilError
from twmr.hil import vm as vm

#: Set to 1 in the guest by ``run_command_in_guest``: the host streams the command's stderr to its terminal.
PROGRESS_ENV = "TWMR_PROGRESS"


def needs_vm(choice: str, interface: str, channel: str) -> bool:
    """Whether to run the whole command in the guest: ``choice`` is auto/always/never/bus; auto = socketcan on a
    kernel without CAN; bus = no (only the bus and the firmware go there: ``twmr.hil.remote``).

    Raises ``HilError`` naming the commands to create ``channel`` when this kernel has CAN but no such vcan.
    """
    if choice in ("never", "bus") or vm.in_guest():
        return False
    if choice == "always":
        return True
    if interface != "socketcan":
        return False
    if vm.host_has_can():
        if not vm.vcan_up(channel) and channel.startswith("vcan"):
            lines = "; ".join(vm.vcan_setup_commands(channel))
            raise HilError(f"{channel} is missing or down; create it with: {lines} (or use --vm always)")
        return False
    return True


def strip_options(argv: Iterable[str], names: Iterable[str]) -> list[str]:
    """``argv`` without the options ``names`` and their values (``--opt V`` and ``--opt=V``)."""
    names = set(names)
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in names:
            skip = True
            continue
        if a.split("=", 1)[0] in names:
            continue
        out.append(a)
    return out


#: The boot estimate when this machine has not booted the guest yet: what was measured, and where.
BOOT_ESTIMATE = "boot ~15 s measured on an idle 2-core host (QEMU TCG, 1 vCPU); longer under load"


def boot_estimate() -> str:
    """The boot estimate printed before a guest run: the last boot measured here, else ``BOOT_ESTIMATE``."""
    last = vm.last_boot()
    what = f"last boot here took {last}" if last else BOOT_ESTIMATE
    return f"{what}; Python in the guest runs 10-20x slower than here"


class _Relay:
    """Writes the guest command's streamed stderr to ours: progress bars as they are on a terminal, lines otherwise.

    ``twmr: error:`` lines are held back: the caller reports the guest's failure once, at the end.
    """

    #: Off a terminal (CI logs), a bar's latest frame becomes a line at most this often.
    LINE_EVERY_S = 15.0

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.partial = ""
        self.last_line = time.monotonic()

    def __call__(self, text: str) -> None:
        self.partial += text
        *lines, self.partial = self.partial.split("\n")
        for ln in lines:
            if ln.rsplit("\r", 1)[-1].startswith("twmr: error:"):
                continue
            # On a terminal the bar's carriage returns redraw in place; elsewhere keep the last frame only.
            sys.stderr.write((ln if self.tty else ln.rsplit("\r", 1)[-1]) + "\n")
        if self.tty and "\r" in self.partial:  # a bar being redrawn: pass its frames on as they come
            sys.stderr.write(self.partial)
            self.partial = ""
        elif "\r" in self.partial and time.monotonic() - self.last_line >= self.LINE_EVERY_S:
            *frames, rest = self.partial.split("\r")
            frame = next((f.strip() for f in reversed(frames) if f.strip()), "")
            if frame:
                sys.stderr.write(f"twmr: {frame}\n")
                self.last_line = time.monotonic()
            self.partial = "\r" + rest
        sys.stderr.flush()


def _copy_atomically(src: Path, dest: Path) -> None:
    """``src`` to ``dest`` through a temp name in dest's folder: an interruption never leaves half a file."""
    tmp = dest.with_name(f".{dest.name}.twmr-tmp")
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def _replace_folder(src: Path, dest: Path) -> None:
    """``dest`` becomes a copy of ``src``: written beside it first, so nothing stale or half-copied remains."""
    tmp = dest.with_name(f".{dest.name}.twmr-tmp")
    old = dest.with_name(f".{dest.name}.twmr-old")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.copytree(src, tmp)
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def run_command_in_guest(
    command: str,
    argv: list[str],
    outputs: Mapping[str, Path | None],
    *,
    timeout_s: float = 1800.0,
    folders: Mapping[str, Path] | None = None,
    forwards: Sequence[vm.PortForward] = (),
    env: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Run ``twmr COMMAND ARGV`` in the guest and return its JSON result; copy ``outputs`` back.

    ``outputs`` maps an output option (e.g. ``--log``) to the file the user asked for (or None);
    the guest writes it into the shared folder, this copies it to the asked path (the command checked
    its folder before). ``argv`` must not contain ``--vm``, ``--result-file`` or the output options
    (see ``strip_options``). ``folders`` does the same for output folders (``--out DIR``): the folder
    is replaced by the guest's as a whole. ``forwards`` are host ports forwarded into the guest
    (``vm.run_in_guest``), ``env`` extra variables for the guest command. The guest command's progress
    (stderr) streams to ours while it runs; the shared folder is removed however this ends (Ctrl-C included).
    """
    try:
        vm.ensure_installed()
    except vm.VmError as exc:
        raise HilError(f"cannot prepare the vcan guest: {exc}") from exc
    with tempfile.TemporaryDirectory(prefix=f"twmr-{command}-") as tmp:
        out = Path(tmp)
        result = out / "r.json"
        guest_argv = [sys.executable, "-m", "twmr.cli", command, *argv, "--vm", "never", "--result-file", str(result)]
        shared: dict[str, Path] = {}
        for opt, value in outputs.items():
            if value is not None:
                shared[opt] = out / f"{opt.strip('-')}{value.suffix}"
                guest_argv += [opt, str(shared[opt])]
        for opt in folders or {}:
            shared[opt] = out / opt.strip("-")
            guest_argv += [opt, str(shared[opt])]
        print(f"twmr: this kernel has no CAN support; running inside the vcan guest kernel ({boot_estimate()})",
              file=sys.stderr)  # fmt: skip
        guest_env = {
            **(env or {}),
            PROGRESS_ENV: "1",
            "TQDM_MININTERVAL": "2",  # a bar frame every 2 s is enough through 9p
            "TWMR_VM_ENV": " ".join(filter(None, (os.environ.get("TWMR_VM_ENV"), "TQDM_MININTERVAL", *(env or {})))),
        }
        try:
            r = vm.run_in_guest(guest_argv, rwdirs=[out], timeout_s=timeout_s, env=guest_env, progress=_Relay(),
                                forwards=forwards)  # fmt: skip
        except vm.VmError as exc:
            raise HilError(str(exc)) from exc
        if not result.exists():
            lines = [ln for ln in (r.stderr or "").splitlines() if ln.startswith("twmr:")]
            msg = lines[-1].removeprefix("twmr: error: ") if lines else f"guest run failed with status {r.returncode}"
            raise HilError(msg)
        for opt, path in shared.items():
            if folders and opt in folders:
                _replace_folder(path, folders[opt])
                continue
            dest = outputs[opt]
            assert dest is not None
            _copy_atomically(path, dest)
        report: dict[str, Any] = json.loads(result.read_text())
    report.setdefault("_guest_returncode", r.returncode)
    for ln in (r.stderr or "").splitlines():
        if r.returncode != 0 and ln.startswith("twmr: error:"):
            print(ln, file=sys.stderr)  # what the guest's command said about its non-zero status
    return report


def progress_wanted() -> bool:
    """Whether a command shows progress on stderr: a terminal, or a guest run whose host streams it."""
    return sys.stderr.isatty() or os.environ.get(PROGRESS_ENV) == "1"
