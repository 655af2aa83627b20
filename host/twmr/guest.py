"""Re-running a ``twmr`` command inside the vcan guest kernel when this one has no CAN (``twmr hil``, ``twmr faults``).

The command runs again in the guest (``hil/vm/run-in-guest.sh`` through
``twmr.vm``) with ``--vm never`` and a hidden ``--result-file``; its JSON
result and any output files come back through a shared folder (the only
writes the guest keeps), and the host prints them.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from . import vm
from .errors import HilError


def needs_vm(choice: str, interface: str, channel: str) -> bool:
    """Whether to run in the guest: ``choice`` is auto/always/never; auto = socketcan on a kernel without CAN.

    Raises ``HilError`` naming the commands to create ``channel`` when this kernel has CAN but no such vcan.
    """
    if choice == "never" or vm.in_guest():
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


def run_command_in_guest(
    command: str, argv: list[str], outputs: Mapping[str, Path | None], *, timeout_s: float = 1800.0
) -> dict[str, Any]:
    """Run ``twmr COMMAND ARGV`` in the guest and return its JSON result; copy ``outputs`` back.

    ``outputs`` maps an output option (e.g. ``--log``) to the file the user asked for (or None);
    the guest writes it into the shared folder, this copies it to the asked path. ``argv`` must not
    contain ``--vm``, ``--result-file`` or the output options (see ``strip_options``).
    """
    try:
        vm.ensure_installed()
    except vm.VmError as exc:
        raise HilError(f"cannot prepare the vcan guest: {exc}") from exc
    out = Path(tempfile.mkdtemp(prefix=f"twmr-{command}-"))
    result = out / "r.json"
    guest_argv = [sys.executable, "-m", "twmr.cli", command, *argv, "--vm", "never", "--result-file", str(result)]
    shared: dict[str, Path] = {}
    for opt, value in outputs.items():
        if value is not None:
            shared[opt] = out / f"{opt.strip('-')}{value.suffix}"
            guest_argv += [opt, str(shared[opt])]
    print("twmr: this kernel has no CAN support; running inside the vcan guest kernel (boot ~15 s)", file=sys.stderr)
    try:
        r = vm.run_in_guest(guest_argv, rwdirs=[out], timeout_s=timeout_s, capture=True)
    except vm.VmError as exc:
        raise HilError(str(exc)) from exc
    if not result.exists():
        lines = [ln for ln in (r.stderr or "").splitlines() if ln.startswith("twmr:")]
        msg = lines[-1].removeprefix("twmr: error: ") if lines else f"guest run failed with status {r.returncode}"
        raise HilError(msg)
    for opt, path in shared.items():
        dest = outputs[opt]
        assert dest is not None
        shutil.copyfile(path, dest)  # the command checked that dest's folder exists before the guest booted
    report: dict[str, Any] = json.loads(result.read_text())
    report.setdefault("_guest_returncode", r.returncode)
    for ln in (r.stderr or "").splitlines():
        if r.returncode != 0 and ln.startswith("twmr: error:"):
            print(ln, file=sys.stderr)  # what the guest's command said about its non-zero status
    shutil.rmtree(out, ignore_errors=True)
    return report
