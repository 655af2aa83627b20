"""Flash the STM32 firmware image onto the robot with a proven tool (openocd, st-flash, stm32flash), checked first.

Nothing here talks to a probe: it checks the image, builds the command line
of an established programmer and reads that programmer's verdict.

Before any command runs, the image must be an STM32F405 firmware image of
this project built from the committed design:

* ELF: 32-bit little-endian ``EM_ARM`` executable, Arm EABI version 5;
* the entry point and the vector table (section ``.isr_vector``) in the
  target's flash, the initial stack pointer in its RAM, the reset vector
  equal to the entry point, every loadable byte inside flash;
* the build ID (``.twmr_build_id``, see ``twmr.target.elfimage``) names the target,
  and its design hash equals ``OISMC_DESIGN_SHA256`` of the committed
  ``firmware/generated/oismc_config.h``;
* for st-flash and stm32flash, which write raw binaries, the ``.bin`` beside
  the ELF must hold exactly the ELF's flash bytes (a stale ``.bin`` is refused).

After writing, the tool's own verification must have reported success
(openocd ``program ... verify``: "** Verified OK **"; st-flash verifies every
write: "Flash written and verified"; stm32flash ``-v``: "Wrote and
verified"). A nonzero exit, a missing success line or a timeout is a
``FlashError``: a half-written flash is never reported as success.
"""

from __future__ import annotations

import hashlib
import re
import shlex
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from twmr.errors import FlashError, ToolMissing, UsageError
from twmr.files import REPO_ROOT
from twmr.target import build as fwbuild
from twmr.target.elfimage import EM_ARM, ET_EXEC, BuildId, ElfImage, build_id_of, read_elf

PORT_DIR = REPO_ROOT / "firmware" / "ports" / "stm32f4"
DEFAULT_IMAGE = PORT_DIR / "build" / "twmr-stm32f405.elf"
GENERATED_DIR = REPO_ROOT / "firmware" / "generated"
PROBES = ("stlink", "openocd", "serial")
FLASH_TIMEOUT_S = 180.0


@dataclass(frozen=True)
class Target:
    """A microcontroller the firmware can be built for: where its flash and RAM are."""

    name: str
    flash_base: int
    flash_size: int
    ram: tuple[tuple[int, int], ...]  # (base, size) of each RAM the stack may start in
    openocd_target: str

    def in_flash(self, addr: int, size: int = 1) -> bool:
        """True when [addr, addr + size) lies in the flash."""
        return self.flash_base <= addr and addr + size <= self.flash_base + self.flash_size

    def stack_ok(self, sp: int) -> bool:
        """True when ``sp`` is a valid initial stack pointer (inside a RAM or one past its end)."""
        return any(base < sp <= base + size for base, size in self.ram)


# RM0090 §2.3 Table 1: 1 MiB flash at 0x08000000 (F405xG), 128 KiB SRAM1+2, 64 KiB CCM.
STM32F405 = Target("stm32f405", 0x0800_0000, 1 << 20, ((0x2000_0000, 128 << 10), (0x1000_0000, 64 << 10)), "stm32f4x")
TARGETS = {STM32F405.name: STM32F405}

# Which package provides each tool (Debian names).
TOOL_PACKAGES = {"openocd": "openocd", "st-flash": "stlink-tools", "stm32flash": "stm32flash"}


@dataclass(frozen=True)
class CheckedImage:
    """An image that passed every check, with what the checks found."""

    elf: ElfImage
    build_id: BuildId
    target: Target
    bin_path: Path | None  # the verified raw binary beside the ELF, if present
    content_hash_now: str | None  # content hash of the working tree's firmware sources
    notes: tuple[str, ...] = field(default=())

    @property
    def stale_sources(self) -> bool:
        """The working tree's firmware sources differ from the ones the image was built from."""
        return self.content_hash_now is not None and self.content_hash_now != self.build_id.content_hash


def committed_design_hash(generated_dir: Path | None = None) -> str:
    """The design hash of the committed generated controller (``OISMC_DESIGN_SHA256 "..."`` in oismc_config.h)."""
    header = (generated_dir or GENERATED_DIR) / "oismc_config.h"
    try:
        text = header.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FlashError(f"{header} is missing: cannot tell which design is committed (run 'twmr codegen')") from None
    m = re.search(r'^#define\s+OISMC_DESIGN_SHA256\s+"([^"]*)"', text, re.MULTILINE)
    if not m:
        raise FlashError(f"{header} has no OISMC_DESIGN_SHA256 define: cannot tell which design is committed")
    return m.group(1)


def content_hash(repo: Path | None = None) -> str | None:
    """The firmware content hash of the working tree, computed as the STM32 Makefile does.

    sha256 over every source of the image sorted by repo-relative path, each
    as ``path + NUL + bytes``. None when the port folder is absent.
    """
    repo = repo or REPO_ROOT
    port = repo / "firmware" / "ports" / "stm32f4"
    if not port.is_dir():
        return None
    core, gen = repo / "firmware" / "core", repo / "firmware" / "generated"
    port_srcs = ("startup.c", "clock.c", "bxcan.c", "timebase.c", "main.c", "build_id.c")
    # The image's C sources are the one list (firmware/sources.mk, as the Makefile takes them), not a glob:
    # generated or core files the image does not compile (e.g. the ODrive profile's) are not hashed.
    files = [
        *(repo / p.relative_to(fwbuild.REPO_ROOT) for p in fwbuild.core_sources()), *(port / n for n in port_srcs),
        *core.glob("*.h"), *gen.glob("*.h"), *port.glob("*.h"),
        port / "stm32f405.ld", port / "arm-flags.mk", port / "Makefile",
    ]  # fmt: skip
    rel = sorted({f.relative_to(repo).as_posix() for f in files if f.is_file()})
    h = hashlib.sha256()
    for name in rel:
        h.update(name.encode() + b"\0")
        h.update((repo / name).read_bytes())
    return h.hexdigest()


def _refuse(path: Path, why: str) -> FlashError:
    return FlashError(f"refusing {path}: {why}")


def check_image(
    path: Path,
    *,
    target: Target = STM32F405,
    generated_dir: Path | None = None,
    repo: Path | None = None,
    check_sources: bool = True,
    need_bin: bool = False,
) -> CheckedImage:
    """Every check of the module docstring; ``FlashError`` naming the first that fails.

    Parameters
    ----------
    path : the ELF image.
    target : the microcontroller it must be built for.
    generated_dir : the committed generated sources (design hash; default firmware/generated).
    repo : the repository whose sources the content hash is recomputed from (default this one).
    check_sources : recompute the content hash and note when the sources changed since the build.
    need_bin : the programmer writes a raw binary: the ``.bin`` beside the ELF must match it.
    """
    elf = read_elf(path)
    if elf.machine != EM_ARM:
        raise _refuse(path, f"built for ELF machine {elf.machine}, not Arm ({EM_ARM}): wrong compiler?")
    if elf.type != ET_EXEC:
        raise _refuse(path, f"ELF type {elf.type} is not an executable (an object file or library?)")
    if elf.eabi_version != 5:
        raise _refuse(path, f"Arm EABI version {elf.eabi_version}, expected 5 (arm-none-eabi-gcc)")
    if not target.in_flash(elf.entry & ~1):
        raise _refuse(path, f"entry point 0x{elf.entry:08x} is outside {target.name} flash "
                            f"(0x{target.flash_base:08x}..): linked for another board?")  # fmt: skip
    vec = elf.sections.get(".isr_vector")
    if vec is None or vec.addr != target.flash_base:
        where = "missing" if vec is None else f"at 0x{vec.addr:08x}"
        raise _refuse(path, f"vector table (.isr_vector) {where}, expected at 0x{target.flash_base:08x}")
    head = elf.read(target.flash_base, 8)
    sp, reset = int.from_bytes(head[:4], "little"), int.from_bytes(head[4:], "little")
    if not target.stack_ok(sp):
        raise _refuse(path, f"initial stack pointer 0x{sp:08x} is not in {target.name} RAM")
    if reset != elf.entry or not reset & 1:
        raise _refuse(path, f"reset vector 0x{reset:08x} is not the Thumb entry point 0x{elf.entry:08x}")
    for seg in elf.loadable():
        if not target.in_flash(seg.paddr, seg.filesz):
            raise _refuse(path, f"{seg.filesz} bytes load at 0x{seg.paddr:08x}, outside {target.name} flash")
    try:
        bid = build_id_of(elf)
    except FlashError as exc:
        raise _refuse(path, str(exc).removeprefix(f"{path}: ")) from None
    if bid.target != target.name:
        raise _refuse(path, f"built for target {bid.target!r}, not {target.name!r}")
    if bid.flash_base != target.flash_base:
        raise _refuse(
            path, f"build ID says flash base 0x{bid.flash_base:08x}, {target.name} has 0x{target.flash_base:08x}"
        )
    committed = committed_design_hash(generated_dir)
    if bid.design_hash != committed:
        raise _refuse(
            path,
            f"built from design {bid.design_hash or '(none)'}, but the committed design is {committed} "
            "(firmware/generated/oismc_config.h): rebuild with make -C firmware/ports/stm32f4",
        )

    sibling = path.with_suffix(".bin")
    bin_path: Path | None = None
    if not sibling.is_file():
        if need_bin:
            raise _refuse(path, f"{sibling.name} is missing (this programmer writes a raw binary): "
                                "build it with make -C firmware/ports/stm32f4")  # fmt: skip
    elif sibling.read_bytes() == elf.flat_binary(target.flash_base):
        bin_path = sibling
    elif need_bin:
        raise _refuse(path, f"{sibling.name} does not hold this ELF's flash bytes (stale): rebuild")

    now = content_hash(repo) if check_sources else None
    notes = []
    if now is not None and now != bid.content_hash:
        notes.append(
            "the firmware sources changed since this image was built (content hash "
            f"{bid.content_hash[:12]} in the image, {now[:12]} now); the design is the same"
        )
    return CheckedImage(elf, bid, target, bin_path, now, tuple(notes))


def flash_command(
    checked: CheckedImage,
    probe: str,
    *,
    port: str | None = None,
    baud: int = 115200,
    openocd_interface: str = "interface/stlink.cfg",
) -> list[str]:
    """The exact argv of the programmer for ``probe``.

    ``port`` is the probe's serial number for stlink and openocd (to pick one
    of several probes), the serial device for ``serial`` (default /dev/ttyUSB0).
    """
    image, base = checked.elf.path.resolve(), f"0x{checked.target.flash_base:08x}"
    if probe == "openocd":
        argv = ["openocd", "-f", openocd_interface]
        if port:
            argv += ["-c", f"adapter serial {port}"]
        # program: erase the sectors, write, read back and compare, reset, quit.
        return [
            *argv,
            "-f",
            f"target/{checked.target.openocd_target}.cfg",
            "-c",
            f"program {{{image}}} verify reset exit",
        ]
    if checked.bin_path is None:
        raise _refuse(checked.elf.path, f"{probe} writes a raw binary and {checked.elf.path.with_suffix('.bin').name} "
                                        "is missing or stale: make -C firmware/ports/stm32f4")  # fmt: skip
    binary = str(checked.bin_path.resolve())
    if probe == "stlink":
        argv = ["st-flash", "--reset"]
        if port:
            argv += ["--serial", port]
        return [*argv, "write", binary, base]  # st-flash reads back and compares every write
    if probe == "serial":
        # ST's ROM bootloader (AN2606; BOOT0 high at reset), USART1 PA9/PA10 on the F405.
        return ["stm32flash", "-b", str(baud), "-w", binary, "-v", "-S", base, "-g", base, port or "/dev/ttyUSB0"]
    raise UsageError(f"--probe must be one of {', '.join(PROBES)}, got {probe!r}")


def tool_missing_message(tool: str) -> str:
    """One line naming the package that provides ``tool``."""
    pkg = TOOL_PACKAGES.get(tool, tool)
    return f"{tool} not found: install package {pkg} (apt-get install {pkg}, or hil/arm/install.sh --flash)"


# Verdicts read from the tools' output. Each entry: (regex, message). The
# first match decides; success needs exit status 0 AND the success line.
_SUCCESS = {
    "openocd": re.compile(r"\*\* Verified OK \*\*"),
    "st-flash": re.compile(r"Flash written and verified"),
    "stm32flash": re.compile(r"Wrote and verified"),
}
_FAILURES: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(p, re.IGNORECASE), m)
    for p, m in (
        (
            r"target voltage may be too low|Target voltage: 0\.[0-9]",
            "target voltage too low: is the board powered (3.3 V on the probe's VAPP/VREF pin)?",
        ),
        (
            r"Couldn't find any ST-Link|Found 0 stlink|No ST-LINK|Error: open failed|unable to find a matching|"
            r"No device found|Can't find a",
            "no probe found: is the ST-LINK plugged in (lsusb), and does this user "
            "have access to it (udev rules of stlink-tools/openocd)?",
        ),
        (
            r"LIBUSB_ERROR_ACCESS|permission denied",
            "the probe was found but cannot be opened: permission denied "
            "(install the udev rules, or run as a member of plugdev)",
        ),
        (
            r"Failed to open port|Cannot handle device|No such file or directory",
            "serial port cannot be opened: check --port (ls /dev/ttyUSB* /dev/ttyACM*)",
        ),
        (
            r"Failed to init device",
            "no answer from the ROM bootloader: BOOT0 high and reset, TX/RX crossed, a baud rate the adapter can do?",
        ),
        (
            r"init mode failed|unable to connect to the target|Failed to connect to target|unknown chip id|"
            r"Failed to enter SWD mode",
            "the probe cannot reach the microcontroller: SWDIO/SWCLK/GND wiring, "
            "board power, or hold reset (connect under reset)",
        ),
        (
            r"Verify Failed|Verification of flash failed|Failed to verify|verification failed",
            "VERIFY FAILED: the flash does not hold the image; do not run the robot, flash again",
        ),
        (
            r"Programming Failed|Failed to write|flash write failed|Failed to erase|erase failed",
            "WRITE FAILED: the flash is partly written; do not run the robot, flash again",
        ),
    )
)


@dataclass(frozen=True)
class FlashResult:
    """A verified write: the command that did it and the tail of its output."""

    command: list[str]
    output_tail: str


def run_flash(
    argv: Sequence[str],
    *,
    runner: Callable[..., subprocess.CompletedProcess[str]] = subprocess.run,
    timeout_s: float = FLASH_TIMEOUT_S,
) -> FlashResult:
    """Run the programmer; return only on a verified write, else raise ``FlashError`` (or ``ToolMissing``)."""
    tool = argv[0]
    if shutil.which(tool) is None:
        raise ToolMissing(tool_missing_message(tool))
    try:
        proc = runner(list(argv), capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        raise FlashError(f"{tool} did not finish in {timeout_s:.0f} s: the flash content is unknown; "
                         "do not run the robot, flash again") from None  # fmt: skip
    out = (proc.stdout or "") + (proc.stderr or "")
    tail = "\n".join(out.strip().splitlines()[-6:])
    ok = _SUCCESS.get(tool)
    if proc.returncode == 0 and ok is not None and ok.search(out):
        return FlashResult(list(argv), tail)
    for pattern, message in _FAILURES:
        if pattern.search(out):
            raise FlashError(f"{tool}: {message} (exit {proc.returncode}; last line: {_last(out)})")
    if proc.returncode == 0:
        raise FlashError(f"{tool} exited 0 but never reported a verified write: the flash content is unknown "
                         f"(last line: {_last(out)})")  # fmt: skip
    raise FlashError(f"{tool} failed with exit {proc.returncode}: {_last(out)}")


def _last(out: str) -> str:
    lines = [ln.strip() for ln in out.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


def describe_command(argv: Sequence[str]) -> str:
    """The command as one shell-quoted line (what --dry-run prints)."""
    return shlex.join(argv)
