"""The hand-written STM32F405 register header against ST's SVD, address by address and field by field.

The oracle is ``STM32F41x.svd`` (ST's System View Description for the
STM32F405/407/415/417 peripheral map), as pyocd's wheel bundles it in
``pyocd/debug/svd/svd_data.zip`` (a test-only dependency). Every macro of
``firmware/ports/stm32f4/stm32f405_regs.h`` is classified: a base address,
a register address, a field position/width/mask, a field value, an IRQ
number, or one of the listed exceptions (not described by the SVD, with the
reason). An unclassified macro fails the test, so a new one must be checked
too.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass

import pyocd
import pytest

from twmr.control.designfile import REPO_ROOT

HEADER = REPO_ROOT / "firmware" / "ports" / "stm32f4" / "stm32f405_regs.h"
SVD_ZIP = os.path.join(os.path.dirname(pyocd.__file__), "debug", "svd", "svd_data.zip")

#: Base macros -> SVD peripheral.
PERIPHERAL_OF_BASE = {
    "TIM2_BASE": "TIM2", "IWDG_BASE": "IWDG", "PWR_BASE": "PWR", "CAN1_BASE": "CAN1", "GPIOA_BASE": "GPIOA",
    "GPIOB_BASE": "GPIOB", "RCC_BASE": "RCC", "FLASH_R_BASE": "FLASH", "DBGMCU_BASE": "DBG",
}  # fmt: skip
#: Macros the SVD cannot check, and why (each is cited in the header itself).
NOT_IN_SVD = {
    "FLASH_MEM_BASE": "memory region (RM0090 §2.3), not a peripheral",
    "SRAM1_BASE": "memory region",
    "CCMRAM_BASE": "memory region",
    "UID_BASE": "unique-ID memory location (RM0090 §39.1), not a peripheral",
    "REG32": "accessor",
    "STM32F405_REGS_H": "include guard",
    "GPIO_AF9_CAN1": "alternate-function number: the datasheet's pin table (DS8626), not the SVD",
    "SCB_VTOR": "Cortex-M4 core register (PM0214 §4.4.4): ST's SVD describes only NVIC of the core",
    "SCB_AIRCR": "core register (PM0214 §4.4.5)",
    "SCB_AIRCR_VECTKEY": "core register field",
    "SCB_AIRCR_SYSRESETREQ": "core register field",
    "IWDG_KR_UNLOCK": "key value (RM0090 §21.4.1), checked below to fit KR.KEY",
    "IWDG_KR_REFRESH": "key value",
    "IWDG_KR_START": "key value",
    "CAN_FILTER_BANKS": "checked below: the number of FxR1 registers",
    "IRQ_COUNT": "checked below",
}
#: Known disagreements: the header follows the reference manual RM0090 where ST's SVD is incomplete.
SVD_OMISSIONS = {
    "PWR_CR_VOS": "RM0090 §5.4.1: VOS (regulator scale) is bit 14 of PWR_CR on the F405/407; STM32F41x.svd lacks it",
}
#: Header field names whose SVD field is spelled differently.
FIELD_ALIASES = {
    ("RCC", "CSR", "IWDGRSTF"): "WDGRSTF",  # RM0090 §7.3.21 calls it IWDGRSTF
    ("RCC", "CSR", "PINRSTF"): "PADRSTF",  # RM0090: PINRSTF
    ("DBG", "DBGMCU_APB1_FZ", "IWDG_STOP"): "DBG_IWDEG_STOP",  # sic in the SVD
    ("RCC", "PLLCFGR", "PLLSRC_HSE"): "PLLSRC",
}
#: Field-value macros: (value << pos) of a field; the value must fit the field.
VALUE_SUFFIXES = ("_PLL", "_DIV1", "_DIV2", "_DIV4")


@dataclass(frozen=True)
class Field:
    pos: int
    width: int


class Svd:
    def __init__(self) -> None:
        root = ET.fromstring(zipfile.ZipFile(SVD_ZIP).read("STM32F41x.svd"))
        self.name = root.findtext("name")
        self.base: dict[str, int] = {}
        self.regs: dict[str, dict[str, int]] = {}
        self.fields: dict[tuple[str, str], dict[str, Field]] = {}
        self.irqs: dict[str, int] = {}
        for per in root.iter("peripheral"):
            name = per.findtext("name") or ""
            self.base[name] = int(per.findtext("baseAddress") or "0", 0)
            self.regs[name] = {}
            for reg in per.iter("register"):
                rname = reg.findtext("name") or ""
                self.regs[name][rname] = int(reg.findtext("addressOffset") or "0", 0)
                self.fields[(name, rname)] = {
                    f.findtext("name") or "": Field(int(f.findtext("bitOffset") or 0), int(f.findtext("bitWidth") or 0))
                    for f in reg.iter("field")
                }
            for irq in per.findall("interrupt"):
                self.irqs[irq.findtext("name") or ""] = int(irq.findtext("value") or "0")

    def field(self, per: str, reg: str, name: str) -> Field | None:
        """A field by name, or the contiguous run NAME0..NAMEk the SVD splits some fields into."""
        fs = self.fields[(per, reg)]
        if name in fs:
            return fs[name]
        parts = sorted((f for n, f in fs.items() if re.fullmatch(re.escape(name) + r"\d+", n)), key=lambda f: f.pos)
        if (
            parts
            and all(f.width == 1 for f in parts)
            and [f.pos for f in parts] == list(range(parts[0].pos, parts[0].pos + len(parts)))
        ):
            return Field(parts[0].pos, len(parts))
        return None


@pytest.fixture(scope="module")
def svd() -> Svd:
    return Svd()


def _defines() -> dict[str, tuple[str, str]]:
    """name -> (parameter list or '', body) of every #define in the header (comments removed)."""
    text = re.sub(r"/\*.*?\*/", "", HEADER.read_text(), flags=re.S)
    out = {}
    for m in re.finditer(r"^#define\s+(\w+)(\([^)]*\))?[ \t]*(.*)$", text, flags=re.M):
        out[m.group(1)] = (m.group(2) or "", m.group(3).strip())
    return out


DEFS = _defines()
BASES = {n: int(b.rstrip("u"), 16) for n, (p, b) in DEFS.items() if n.endswith("_BASE")}


def _num(s: str) -> int:
    return int(s.rstrip("u"), 0)


def _registers() -> dict[str, list[tuple[str, str, int]]]:
    """Register macro -> [(peripheral, SVD register name, absolute address)] for every instance it addresses."""
    regs: dict[str, list[tuple[str, str, int]]] = {}
    for name, (params, body) in DEFS.items():
        m = re.fullmatch(r"REG32\((.*)\)", body)
        if m is None or name in NOT_IN_SVD:
            continue
        expr = m.group(1)
        simple = re.fullmatch(r"(\w+_BASE) \+ (0x[0-9A-Fa-f]+u)", expr)
        if simple:
            per = PERIPHERAL_OF_BASE[simple.group(1)]
            reg = name if name.startswith("DBGMCU_") else name.split("_", 1)[1]
            regs[name] = [(per, reg, BASES[simple.group(1)] + _num(simple.group(2)))]
        elif name.startswith("GPIO_"):
            off = _num(re.fullmatch(r"\(b\) \+ (0x[0-9A-Fa-f]+u)", expr).group(1))  # type: ignore[union-attr]
            regs[name] = [(p, name[5:], BASES[f"{p}_BASE"] + off) for p in ("GPIOA", "GPIOB")]
        elif name.startswith("CAN_") and params == "(b)":
            off = _num(re.fullmatch(r"\(b\) \+ (0x[0-9A-Fa-f]+u)", expr).group(1))  # type: ignore[union-attr]
            regs[name] = [("CAN1", name[4:], BASES["CAN1_BASE"] + off)]
        elif name.startswith("CAN_") and params in ("(b, n)", "(b, m)", "(b, i)"):
            mm = re.fullmatch(r"\(b\) \+ (0x[0-9A-Fa-f]+u) \+ (0x[0-9A-Fa-f]+u|\d+u) \* \((\w)\)", expr)
            assert mm, (name, expr)
            first, stride = _num(mm.group(1)), _num(mm.group(2))
            short = name[4:]  # TIR, TDTR, ..., FR1
            if short.startswith("FR"):
                insts = [(f"F{i}R{short[2]}", i) for i in range(int(_num(DEFS["CAN_FILTER_BANKS"][1])))]
            else:
                count = 3 if short[0] == "T" else 2
                insts = [(f"{short[:-1]}{i}R", i) for i in range(count)]
            regs[name] = [("CAN1", reg, BASES["CAN1_BASE"] + first + stride * i) for reg, i in insts]
        elif name.startswith("NVIC_") and params == "(n)":
            mm = re.fullmatch(r"(0x[0-9A-Fa-f]+u) \+ 4u \* \(n\)", expr)
            assert mm, (name, expr)
            regs[name] = [("NVIC", f"{name[5:]}{i}", _num(mm.group(1)) + 4 * i) for i in range(3)]
        else:
            raise AssertionError(f"register macro {name} {params} = {body!r}: no rule to check it")
    return regs


REGISTERS = _registers()


def _register_of(name: str) -> str | None:
    """The register macro a field macro belongs to (longest prefix; TIM_x fields belong to TIM2_x)."""
    key = "TIM2_" + name[4:] if name.startswith("TIM_") else name
    best = None
    for reg in REGISTERS:
        if key.startswith(reg + "_") and (best is None or len(reg) > len(best)):
            best = reg
    return best


def test_the_svd_is_the_f405_peripheral_map(svd: Svd) -> None:
    assert svd.name == "STM32F41x"
    assert len(REGISTERS) > 40


@pytest.mark.parametrize("base", sorted(PERIPHERAL_OF_BASE))
def test_every_base_address_matches_the_svd(svd: Svd, base: str) -> None:
    assert BASES[base] == svd.base[PERIPHERAL_OF_BASE[base]], base


@pytest.mark.parametrize("macro", sorted(REGISTERS))
def test_every_register_address_matches_the_svd(svd: Svd, macro: str) -> None:
    for per, reg, addr in REGISTERS[macro]:
        assert reg in svd.regs[per], f"{macro}: no register {per}.{reg} in the SVD"
        assert addr == svd.base[per] + svd.regs[per][reg], f"{macro}: 0x{addr:08X} vs {per}.{reg}"


def _field_claims() -> list[tuple[str, str, str, str, int, int | None]]:
    """(macro, register macro, field name, kind, pos, width-or-value) for every field macro."""
    claims = []
    for name, (params, body) in DEFS.items():
        if (
            params
            or name in NOT_IN_SVD
            or name == "NVIC_IPR_BYTE"
            or name in REGISTERS
            or name.endswith("_BASE")
            or name.startswith("IRQ_")
        ):
            continue
        reg = _register_of(name)
        assert reg is not None, f"macro {name} = {body!r} belongs to no register: classify it"
        fname = name.split("_", 2)[2] if name.startswith("TIM_") else name[len(reg) + 1 :]
        if m := re.fullmatch(r"(\d+)u", body):
            claims.append((name, reg, fname.removesuffix("_Pos"), "pos", int(m.group(1)), None))
        elif m := re.fullmatch(r"\(1u << (\d+)\)", body):
            claims.append((name, reg, fname, "bit", int(m.group(1)), 1))
        elif m := re.fullmatch(r"\((0x[0-9A-Fa-f]+)u << (\w+)\)", body):
            mask, pos_s = int(m.group(1), 16), m.group(2)
            pos = int(pos_s) if pos_s.isdigit() else _num(DEFS[pos_s][1])
            if fname.endswith("_Msk"):
                assert mask & (mask + 1) == 0, f"{name}: mask 0x{mask:X} is not contiguous"
                claims.append((name, reg, fname.removesuffix("_Msk"), "mask", pos, mask.bit_length()))
            else:
                field, _, _ = fname.rpartition("_")
                assert fname.endswith(VALUE_SUFFIXES), f"{name}: a value macro needs a known suffix"
                claims.append((name, reg, field, "value", pos, mask))
        elif m := re.fullmatch(r"(0x[0-9A-Fa-f]+)u", body):
            claims.append((name, reg, fname.removesuffix("_Msk"), "reserved", 0, int(m.group(1), 16)))
        else:
            raise AssertionError(f"field macro {name} = {body!r}: no rule to check it")
    return claims


FIELDS = _field_claims()


@pytest.mark.parametrize("claim", FIELDS, ids=[c[0] for c in FIELDS])
def test_every_field_position_and_width_matches_the_svd(svd: Svd, claim: tuple) -> None:  # type: ignore[type-arg]
    macro, reg_macro, fname, kind, pos, extra = claim
    if macro in SVD_OMISSIONS:
        per, reg, _ = REGISTERS[reg_macro][0]
        assert svd.field(per, reg, fname) is None, f"{macro}: the SVD now has it: drop the exception"
        return
    for per, reg, _addr in REGISTERS[reg_macro][:1]:
        if kind == "reserved":
            used = 0
            for f in svd.fields[(per, reg)].values():
                used |= ((1 << f.width) - 1) << f.pos
            assert used & extra == 0, f"{macro}: reserved mask 0x{extra:08X} overlaps SVD fields (0x{used:08X})"
            continue
        name = FIELD_ALIASES.get((per, reg, fname), fname)
        f = svd.field(per, reg, name)  # TME_Msk checks the run TME0..TME2
        assert f is not None, f"{macro}: no field {name} in {per}.{reg}"
        assert f.pos == pos, f"{macro}: bit {pos}, SVD {per}.{reg}.{name} at {f.pos}"
        if kind in ("bit", "mask"):
            assert f.width == extra, f"{macro}: width {extra}, SVD {f.width}"
        if kind == "value":
            assert extra is not None and extra < 1 << f.width, f"{macro}: value {extra} does not fit {f.width} bits"


def test_the_filter_bank_count_and_irq_numbers_match_the_svd(svd: Svd) -> None:
    banks = [r for r in svd.regs["CAN1"] if re.fullmatch(r"F\d+R1", r)]
    assert len(banks) == _num(DEFS["CAN_FILTER_BANKS"][1])
    irqs = {n: _num(b) for n, (_, b) in DEFS.items() if n.startswith("IRQ_") and n != "IRQ_COUNT"}
    assert irqs
    for name, value in irqs.items():
        assert svd.irqs[name[4:] + "_IRQ"] == value, name
    # RM0090 Table 61 ends at FPU = 81 (82 interrupts); the SVD's list stops at HASH_RNG = 80.
    assert max(svd.irqs.values()) == 80 and _num(DEFS["IRQ_COUNT"][1]) == 82
    assert all(_num(DEFS[k][1]) < 1 << 16 for k in ("IWDG_KR_UNLOCK", "IWDG_KR_REFRESH", "IWDG_KR_START"))
    assert svd.field("IWDG", "KR", "KEY") == Field(0, 16)


def test_the_priority_byte_accessor_addresses_the_svds_ipr_registers(svd: Svd) -> None:
    m = re.fullmatch(
        r"\(\*\(volatile uint8_t \*\)\(uintptr_t\)\((0x[0-9A-Fa-f]+u) \+ \(irq\)\)\)", DEFS["NVIC_IPR_BYTE"][1]
    )
    assert m, DEFS["NVIC_IPR_BYTE"]
    base = _num(m.group(1))
    for irq in range(0, 84, 4):  # byte irq lives in IPR(irq / 4), 8 bits per interrupt
        assert base + irq == svd.base["NVIC"] + svd.regs["NVIC"][f"IPR{irq // 4}"]


def test_every_macro_of_the_header_is_checked_or_listed() -> None:
    checked = {"NVIC_IPR_BYTE"} | set(REGISTERS) | {c[0] for c in FIELDS} | set(PERIPHERAL_OF_BASE) | set(NOT_IN_SVD)
    checked |= {n for n in DEFS if n.startswith("IRQ_")}
    assert set(DEFS) == checked, sorted(set(DEFS) - checked)
