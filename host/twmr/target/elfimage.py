"""Read a 32-bit ELF firmware image and its embedded build ID (pyelftools underneath).

``twmr flash`` must refuse an image built for another target and ``twmr pil``
must know what it runs, so both look inside the ELF: the ELF header, the
program headers (what gets written where) and the sections (``.twmr_build_id``
and ``.isr_vector`` by name). pyelftools parses the file; this module keeps
the small view the flasher needs (``ElfImage``), the Arm checks ("ELF for the
Arm Architecture", AAELF32: ``EM_ARM`` = 40, ``EF_ARM_EABI_VER5`` in
``e_flags``) and one-line errors; only little-endian ELFCLASS32 files are
accepted.

The build ID (firmware/ports/stm32f4/build_id.h) is a fixed 160-byte record::

    magic[8]        b"TWMRBID1"
    u32 size        160
    u32 flash_base  address the image is linked for (0x08000000 on STM32F4)
    target[16]      NUL-padded, e.g. b"stm32f405"
    design_hash[64] NUL-padded: the design hash from firmware/generated
    content_hash[64] sha256 (hex) of the firmware sources, git-independent
"""

from __future__ import annotations

import io
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from elftools.common.exceptions import ELFError, ELFParseError
from elftools.elf.elffile import ELFFile
from elftools.elf.enums import ENUM_E_MACHINE, ENUM_E_TYPE, ENUM_P_TYPE_BASE, ENUM_SH_TYPE_BASE

from twmr.errors import FlashError

EM_ARM = 40
ET_EXEC = 2
PT_LOAD = 1
SHT_NOBITS = 8
EF_ARM_EABIMASK = 0xFF000000
EF_ARM_EABI_VER5 = 0x05000000
EF_ARM_ABI_FLOAT_SOFT = 0x200
EF_ARM_ABI_FLOAT_HARD = 0x400

BUILD_ID_SECTION = ".twmr_build_id"
BUILD_ID_MAGIC = b"TWMRBID1"
BUILD_ID_SIZE = 160
_BUILD_ID_STRUCT = struct.Struct("<8sII16s64s64s")
assert _BUILD_ID_STRUCT.size == BUILD_ID_SIZE



@dataclass(frozen=True)
class Segment:
    """One program header: ``filesz`` bytes from the file go to ``paddr`` (the load address)."""

    type: int
    vaddr: int
    paddr: int
    filesz: int
    memsz: int
    flags: int
    data: bytes


@dataclass(frozen=True)
class Section:
    """One section header, with its bytes (empty for NOBITS sections such as .bss)."""

    name: str
    type: int
    addr: int
    size: int
    data: bytes


@dataclass(frozen=True)
class BuildId:
    """The image's embedded build ID (see the module docstring)."""

    target: str
    flash_base: int
    design_hash: str
    content_hash: str

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "target": self.target,
            "flash_base": f"0x{self.flash_base:08x}",
            "design_hash": self.design_hash,
            "content_hash": self.content_hash,
        }


@dataclass(frozen=True)
class ElfImage:
    """What ``twmr flash`` needs to know about an ELF file."""

    path: Path
    machine: int
    type: int
    flags: int
    entry: int
    segments: tuple[Segment, ...]
    sections: dict[str, Section] = field(default_factory=dict)

    @property
    def eabi_version(self) -> int:
        """The Arm EABI version from ``e_flags`` (5 for every current toolchain)."""
        return (self.flags & EF_ARM_EABIMASK) >> 24

    @property
    def float_abi(self) -> str:
        """'soft', 'hard' or 'unknown' from ``e_flags``."""
        if self.flags & EF_ARM_ABI_FLOAT_HARD:
            return "hard"
        if self.flags & EF_ARM_ABI_FLOAT_SOFT:
            return "soft"
        return "unknown"

    def loadable(self) -> list[Segment]:
        """The PT_LOAD segments that carry bytes (what a programmer writes)."""
        return [s for s in self.segments if s.type == PT_LOAD and s.filesz > 0]

    def flat_binary(self, base: int) -> bytes:
        """The bytes from ``base`` to the end of the last loadable segment, gaps as erased flash (0xFF).

        This is what ``objcopy -O binary`` writes; used to check that the
        ``.bin`` handed to st-flash or stm32flash is this ELF and not a stale one.
        """
        segs = self.loadable()
        if not segs:
            return b""
        end = max(s.paddr + s.filesz for s in segs)
        if min(s.paddr for s in segs) < base:
            raise FlashError(f"{self.path}: a segment loads below 0x{base:08x}")
        out = bytearray(b"\xff" * (end - base))
        for s in segs:
            out[s.paddr - base : s.paddr - base + s.filesz] = s.data
        return bytes(out)

    def read(self, addr: int, size: int) -> bytes:
        """``size`` bytes at load address ``addr`` from the loadable segments."""
        for s in self.loadable():
            if s.paddr <= addr and addr + size <= s.paddr + s.filesz:
                return s.data[addr - s.paddr : addr - s.paddr + size]
        raise FlashError(f"{self.path}: no loadable bytes at 0x{addr:08x}")


def _bad(path: Path, why: str) -> FlashError:
    return FlashError(f"{path}: not a usable ELF image ({why})")


def _enum(table: Mapping[str, int], value: object) -> int:
    """pyelftools gives known enum values as names: back to the number."""
    return value if isinstance(value, int) else int(table.get(str(value), -1))


def read_elf(path: Path) -> ElfImage:
    """Parse ``path`` as a little-endian 32-bit ELF; ``FlashError`` if it is not one."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise FlashError(f"{path}: no such file (build it first: make -C firmware/ports/stm32f4)") from None
    except OSError as exc:
        raise FlashError(f"{path}: cannot read ({exc.strerror})") from None
    if len(blob) < 52 or blob[:4] != b"\x7fELF":
        raise _bad(path, "no ELF magic")
    if blob[4] != 1:
        raise _bad(path, "64-bit ELF; a Cortex-M image is ELFCLASS32")
    if blob[5] != 1:
        raise _bad(path, "big-endian ELF; a Cortex-M image is little-endian")
    try:
        elf = ELFFile(io.BytesIO(blob))
        hdr = elf.header
        segments = []
        for seg in elf.iter_segments():
            h = seg.header
            p_type = _enum(ENUM_P_TYPE_BASE, h["p_type"])
            data = seg.data() if p_type == PT_LOAD else b""
            if p_type == PT_LOAD and len(data) != h["p_filesz"]:
                raise _bad(path, "segment lies outside the file (truncated?)")
            seg_t = Segment(p_type, h["p_vaddr"], h["p_paddr"], h["p_filesz"], h["p_memsz"], h["p_flags"], data)
            segments.append(seg_t)
        sections: dict[str, Section] = {}
        for sec in elf.iter_sections():
            sh_type = _enum(ENUM_SH_TYPE_BASE, sec["sh_type"])
            data = b"" if sh_type == SHT_NOBITS else sec.data()
            if sh_type != SHT_NOBITS and len(data) != sec["sh_size"]:
                raise _bad(path, f"section {sec.name} lies outside the file (truncated?)")
            sections[sec.name] = Section(sec.name, sh_type, sec["sh_addr"], sec["sh_size"], data)
    except (ELFError, ELFParseError, struct.error, ValueError, IndexError) as exc:
        raise _bad(path, f"{exc} (truncated?)") from None
    return ElfImage(path, _enum(ENUM_E_MACHINE, hdr["e_machine"]), _enum(ENUM_E_TYPE, hdr["e_type"]), hdr["e_flags"],
                    hdr["e_entry"], tuple(segments), sections)  # fmt: skip


def _cstr(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", "replace")


def parse_build_id(raw: bytes) -> BuildId:
    """Decode the 160-byte build ID record; ``FlashError`` when it is not one."""
    if len(raw) < BUILD_ID_SIZE:
        raise FlashError(f"build ID section is {len(raw)} bytes, expected {BUILD_ID_SIZE}")
    magic, size, base, target, design_hash, content_hash = _BUILD_ID_STRUCT.unpack_from(raw, 0)
    if magic != BUILD_ID_MAGIC or size != BUILD_ID_SIZE:
        raise FlashError("build ID has the wrong magic or size (not a twmr firmware image)")
    return BuildId(_cstr(target), base, _cstr(design_hash), _cstr(content_hash))


def pack_build_id(build_id: BuildId) -> bytes:
    """The record ``parse_build_id`` reads (used by the tests to craft images)."""
    return _BUILD_ID_STRUCT.pack(
        BUILD_ID_MAGIC,
        BUILD_ID_SIZE,
        build_id.flash_base,
        build_id.target.encode("ascii"),
        build_id.design_hash.encode("ascii"),
        build_id.content_hash.encode("ascii"),
    )


def build_id_of(image: ElfImage) -> BuildId:
    """The build ID of ``image``; ``FlashError`` naming the section when it has none."""
    sec = image.sections.get(BUILD_ID_SECTION)
    if sec is None:
        raise FlashError(f"{image.path}: no {BUILD_ID_SECTION} section: not a twmr firmware image")
    return parse_build_id(sec.data)
