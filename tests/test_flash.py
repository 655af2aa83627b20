"""``twmr flash``: the exact programmer command lines, every refusal of a wrong image, and the tools' verdicts.

The images are small ELF files written here with ``struct`` (a vector
table, a build ID, the section headers), so these tests need no cross
compiler; the programmers are fake scripts on PATH that print what the real
tools print.
"""

from __future__ import annotations

import json
import shlex
import stat
import struct
import subprocess
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

from twmr.cli import main
from twmr.errors import FlashError, ToolMissing
from twmr.target import flash as flash
from twmr.target.elfimage import BuildId, pack_build_id, read_elf

DESIGN = "d35e1a7c0ffee000d35e1a7c0ffee000"
CONTENT = "c" * 64
FLASH = 0x0800_0000


@dataclass
class Spec:
    """What the crafted ELF contains; every field can be spoiled by one test."""

    machine: int = 40
    etype: int = 2
    flags: int = 0x0500_0200
    entry: int = FLASH + 0x201  # Thumb bit set
    sp: int = 0x2002_0000
    reset: int | None = None  # default: = entry
    vec_addr: int = FLASH
    build_id: BuildId | None = field(default_factory=lambda: BuildId("stm32f405", FLASH, DESIGN, CONTENT))
    raw_build_id: bytes | None = None
    extra_load_addr: int | None = None
    elf_class: int = 1


def write_elf(path: Path, spec: Spec) -> Path:
    """A minimal executable: one PT_LOAD with the vector table, the build ID and a little code."""
    vec = struct.pack("<II", spec.sp, spec.entry if spec.reset is None else spec.reset) + b"\0" * 0x180
    bid = (
        spec.raw_build_id if spec.raw_build_id is not None else (pack_build_id(spec.build_id) if spec.build_id else b"")
    )
    code = b"\x70\x47" * 16  # bx lr
    body = vec + bid
    body += b"\0" * (0x200 - len(body)) + code
    shstr = b"\0.isr_vector\0.twmr_build_id\0.text\0.shstrtab\0"

    def name(n: str) -> int:
        return shstr.index(n.encode() + b"\0")

    ehsize, phsize, shsize = 52, 32, 40
    phnum = 2 if spec.extra_load_addr is not None else 1
    load_off = 0x100
    extra_off = load_off + len(body)
    extra = b"\x01\x02\x03\x04" if spec.extra_load_addr is not None else b""
    shstr_off = extra_off + len(extra)
    shoff = (shstr_off + len(shstr) + 3) & ~3
    sections = [
        (0, 0, 0, 0, 0, 0),
        (name(".isr_vector"), 1, spec.vec_addr, load_off, len(vec), 2),
    ]
    if bid:
        sections.append((name(".twmr_build_id"), 1, FLASH + len(vec), load_off + len(vec), len(bid), 2))
    sections.append((name(".text"), 1, FLASH + 0x200, load_off + 0x200, len(code), 6))
    sections.append((name(".shstrtab"), 3, 0, shstr_off, len(shstr), 0))
    out = bytearray()
    ident = b"\x7fELF" + bytes([spec.elf_class, 1, 1, 0]) + b"\0" * 8
    out += ident + struct.pack(
        "<HHIIIIIHHHHHH",
        spec.etype, spec.machine, 1, spec.entry, ehsize, shoff, spec.flags,
        ehsize, phsize, phnum, shsize, len(sections), len(sections) - 1,
    )  # fmt: skip
    out += struct.pack("<8I", 1, load_off, FLASH, FLASH, len(body), len(body), 5, 4)
    if spec.extra_load_addr is not None:
        out += struct.pack("<8I", 1, extra_off, spec.extra_load_addr, spec.extra_load_addr, 4, 4, 6, 4)
    out += b"\0" * (load_off - len(out)) + body + extra + shstr
    out += b"\0" * (shoff - len(out))
    for nm, typ, addr, off, size, fl in sections:
        out += struct.pack("<10I", nm, typ, fl, addr, off, size, 0, 0, 4, 0)
    path.write_bytes(bytes(out))
    return path


def write_bin(elf: Path) -> Path:
    """The objcopy -O binary of ``elf`` (what the STM32 Makefile puts beside it)."""
    b = elf.with_suffix(".bin")
    b.write_bytes(read_elf(elf).flat_binary(FLASH))
    return b


@pytest.fixture
def repo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A committed design (generated header) and no firmware sources to hash."""
    gen = tmp_path / "generated"
    gen.mkdir()
    (gen / "oismc_config.h").write_text(f'#define OISMC_WORD_BITS 32\n#define OISMC_DESIGN_SHA256 "{DESIGN}"\n')
    monkeypatch.setattr(flash, "GENERATED_DIR", gen)
    monkeypatch.setattr(flash, "REPO_ROOT", tmp_path)
    return tmp_path


@pytest.fixture
def good(repo: Path) -> Path:
    """A valid image with its .bin."""
    elf = write_elf(repo / "fw.elf", Spec())
    write_bin(elf)
    return elf


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["flash", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


# ---------------------------------------------------------------- commands --


def test_dry_run_prints_the_st_flash_command(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(capsys, "--dry-run", str(good))
    assert rc == 0
    assert f"st-flash --reset write {good.with_suffix('.bin').resolve()} 0x08000000" in out.splitlines()


def test_dry_run_prints_the_openocd_program_verify_command(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(capsys, "--dry-run", "--probe", "openocd", str(good))
    assert rc == 0
    line = f"openocd -f interface/stlink.cfg -f target/stm32f4x.cfg -c 'program {{{good.resolve()}}} verify reset exit'"
    assert line in out.splitlines()


def test_dry_run_prints_the_stm32flash_command(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(
        capsys, "--dry-run", "--probe", "serial", "--port", "/dev/ttyACM3", "--baud", "57600", str(good)
    )
    assert rc == 0
    line = f"stm32flash -b 57600 -w {good.with_suffix('.bin').resolve()} -v -S 0x08000000 -g 0x08000000 /dev/ttyACM3"
    assert line in out.splitlines()


def test_port_selects_the_probe_by_serial_number(good: Path) -> None:
    checked = flash.check_image(good)
    assert flash.flash_command(checked, "stlink", port="0670FF48")[:4] == [
        "st-flash",
        "--reset",
        "--serial",
        "0670FF48",
    ]
    oc = flash.flash_command(checked, "openocd", port="0670FF48", openocd_interface="interface/cmsis-dap.cfg")
    assert oc[:5] == ["openocd", "-f", "interface/cmsis-dap.cfg", "-c", "adapter serial 0670FF48"]


def test_dry_run_json_names_command_and_build_id(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(capsys, "--dry-run", "--json", str(good))
    assert rc == 0
    doc = json.loads(out)
    assert doc["result"] == "dry-run"
    assert doc["command"][0] == "st-flash"
    assert doc["build_id"]["design_hash"] == DESIGN
    assert doc["build_id"]["target"] == "stm32f405"


def test_dry_run_says_which_package_when_the_tool_is_missing(
    good: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PATH", str(good.parent / "empty-bin"))
    rc, out, _ = run_cli(capsys, "--dry-run", str(good))
    assert rc == 0
    assert "install package stlink-tools" in out


# ---------------------------------------------------------------- refusals --


@pytest.mark.parametrize(
    ("spoil", "message"),
    [
        (dict(machine=62), "not Arm"),
        (dict(etype=1), "not an executable"),
        (dict(flags=0x0400_0000), "EABI version 4"),
        (dict(entry=0x0000_0201, reset=0x0000_0201), "outside stm32f405 flash"),
        (dict(vec_addr=0x0800_4000), "vector table (.isr_vector) at 0x08004000"),
        (dict(sp=0x3000_0000), "stack pointer 0x30000000"),
        (dict(reset=FLASH + 0x301), "reset vector"),
        (dict(extra_load_addr=0x2000_0000), "outside stm32f405 flash"),
        (dict(build_id=None), "no .twmr_build_id section"),
        (dict(raw_build_id=b"NOTABID!" + b"\0" * 152), "wrong magic"),
        (dict(build_id=BuildId("stm32f446", FLASH, DESIGN, CONTENT)), "built for target 'stm32f446'"),
        (dict(build_id=BuildId("stm32f405", FLASH, "0000feed", CONTENT)), "committed design is " + DESIGN),
        (dict(elf_class=2), "64-bit ELF"),
    ],
)
def test_wrong_image_is_refused_before_anything_runs(
    repo: Path, capsys: pytest.CaptureFixture[str], spoil: dict[str, object], message: str
) -> None:
    elf = write_elf(repo / "bad.elf", replace(Spec(), **spoil))  # type: ignore[arg-type]
    if message != "64-bit ELF":
        (repo / "bad.bin").write_bytes(b"\xff")
    rc, out, err = run_cli(capsys, "--dry-run", "--probe", "openocd", str(elf))
    assert rc == FlashError.exit_code
    assert message in err
    assert "openocd -f" not in out


def test_a_file_that_is_not_elf_is_refused(repo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img = repo / "fw.hex"
    img.write_text(":020000040800F2\n")
    rc, _, err = run_cli(capsys, "--dry-run", str(img))
    assert rc == FlashError.exit_code
    assert "no ELF magic" in err


def test_a_missing_image_says_how_to_build_it(repo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(capsys, "--dry-run", str(repo / "nothing.elf"))
    assert rc == FlashError.exit_code
    assert "make -C firmware/ports/stm32f4" in err


def test_truncated_elf_is_refused(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good.write_bytes(good.read_bytes()[:300])
    rc, _, err = run_cli(capsys, "--dry-run", "--probe", "openocd", str(good))
    assert rc == FlashError.exit_code
    assert "outside the file" in err


def test_missing_bin_is_refused_for_raw_binary_programmers(repo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    elf = write_elf(repo / "fw.elf", Spec())
    for probe in ("stlink", "serial"):
        rc, _, err = run_cli(capsys, "--dry-run", "--probe", probe, str(elf))
        assert rc == FlashError.exit_code
        assert "fw.bin is missing" in err
    rc, _, _ = run_cli(capsys, "--dry-run", "--probe", "openocd", str(elf))
    assert rc == 0  # openocd writes the ELF itself


def test_stale_bin_is_refused(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    b = good.with_suffix(".bin")
    data = bytearray(b.read_bytes())
    data[-1] ^= 0xFF
    b.write_bytes(bytes(data))
    rc, _, err = run_cli(capsys, "--dry-run", str(good))
    assert rc == FlashError.exit_code
    assert "stale" in err


def test_uncommitted_design_header_is_refused(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (flash.GENERATED_DIR / "oismc_config.h").unlink()
    rc, _, err = run_cli(capsys, "--dry-run", str(good))
    assert rc == FlashError.exit_code
    assert "cannot tell which design is committed" in err


# ---------------------------------------------------------- tool verdicts --


def fake_tool(bindir: Path, name: str, output: str, code: int) -> None:
    """A stand-in programmer on PATH printing ``output`` and exiting ``code``."""
    bindir.mkdir(exist_ok=True)
    script = bindir / name
    script.write_text(f"#!/bin/sh\nprintf '%s\\n' {shlex.quote(output)}\nexit {code}\n")  # builtins only
    script.chmod(script.stat().st_mode | stat.S_IXUSR)


@pytest.fixture
def bindir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "bin"
    d.mkdir()
    monkeypatch.setenv("PATH", str(d))  # only the fakes: the real programmers must not be found
    return d


OPENOCD_OK = "\n".join(
    ["** Programming Started **", "** Programming Finished **", "** Verify Started **", "** Verified OK **"]
)


def test_verified_write_succeeds(good: Path, bindir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fake_tool(bindir, "openocd", OPENOCD_OK, 0)
    rc, out, _ = run_cli(capsys, "--probe", "openocd", str(good))
    assert rc == 0
    assert "flashed and verified" in out


@pytest.mark.parametrize(
    ("tool", "probe", "output", "code", "message"),
    [
        ("st-flash", "stlink", "WARN usb.c: Couldn't find any ST-Link devices", 255, "no probe found"),
        ("openocd", "openocd", "Error: open failed\n** OpenOCD init failed **", 1, "no probe found"),
        ("stm32flash", "serial", "Failed to open port: /dev/ttyUSB0", 1, "serial port cannot be opened"),
        ("stm32flash", "serial", "Failed to init device.", 1, "no answer from the ROM bootloader"),
        ("openocd", "openocd", "Info : Target voltage: 0.012\nError: target voltage may be too low", 1,
         "target voltage too low"),
        ("openocd", "openocd", "** Programming Finished **\n** Verify Started **\n** Verify Failed **", 1,
         "VERIFY FAILED"),
        ("st-flash", "stlink", "Verification of flash failed at offset: 0x00001000", 255, "VERIFY FAILED"),
        ("stm32flash", "serial", "Failed to verify at address 0x08000400", 1, "VERIFY FAILED"),
        ("openocd", "openocd", "** Programming Started **\nError: flash write failed", 1, "WRITE FAILED"),
        ("st-flash", "stlink", "Flash written", 0, "never reported a verified write"),
        ("openocd", "openocd", "something unexpected", 3, "failed with exit 3"),
    ],
)  # fmt: skip
def test_failed_or_unverified_write_is_an_error(
    good: Path, bindir: Path, capsys: pytest.CaptureFixture[str], tool: str, probe: str, output: str, code: int,
    message: str,
) -> None:  # fmt: skip
    fake_tool(bindir, tool, output, code)
    rc, out, err = run_cli(capsys, "--probe", probe, str(good))
    assert rc == FlashError.exit_code
    assert message in err
    assert "flashed and verified" not in out


def test_missing_programmer_names_its_package(good: Path, bindir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(capsys, "--probe", "serial", str(good))
    assert rc == ToolMissing.exit_code
    assert "stm32flash not found: install package stm32flash" in err


def test_programmer_timeout_is_an_error(good: Path, bindir: Path) -> None:
    fake_tool(bindir, "openocd", "", 0)

    def hang(*args: object, **kwargs: object) -> subprocess.CompletedProcess[str]:
        raise subprocess.TimeoutExpired("openocd", 1.0)

    with pytest.raises(FlashError, match="flash content is unknown"):
        flash.run_flash(["openocd", "-c", "x"], runner=hang)


def test_changed_sources_are_noted_not_refused(good: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = flash.REPO_ROOT / "firmware" / "ports" / "stm32f4"
    port.mkdir(parents=True)
    (port / "main.c").write_text("int main(void) { return 0; }\n")
    rc, out, _ = run_cli(capsys, "--dry-run", str(good))
    assert rc == 0
    assert "firmware sources changed since this image was built" in out
