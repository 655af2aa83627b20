#!/usr/bin/env python3
"""Size report of the STM32F405 image and of the controller alone, checked against the budget.

Run by the Makefile (``make size``); standard library only, so the firmware
build needs no virtualenv. Budget (issue 3, "Done when"): the controller
under 4 KiB of code and under 256 bytes of RAM for its state.

* The whole image: ``arm-none-eabi-size`` (Berkeley: text includes .rodata
  and the vector table; data is initialised RAM, also stored in flash; bss
  is zeroed RAM).
* The controller: a separate link (``controller_only.elf``) whose entry calls
  only ``oismc_reset`` and ``oismc_step``, with ``--gc-sections``: it holds
  exactly the controller's functions, its generated constants and the
  library helpers they pull in (64-bit division, memset...). Its symbols
  are listed from ``nm -S``. Code = functions + helpers; constants are
  reported beside it and counted in the checked total.
* Controller RAM: ``sizeof(oismc_state)`` (read from ``size_probe.o``, where
  each type's size is the size of an array symbol) plus any static data of
  the controller link (should be 0: the state is the caller's).

Exit status 1 when a budget is exceeded; ``--json`` prints the numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CODE_BUDGET = 4096
RAM_BUDGET = 256
ENTRY = "controller_only_entry"


def run(tool: list[str]) -> str:
    """stdout of ``tool``; exits with its message when it fails."""
    proc = subprocess.run(tool, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"size_report: {' '.join(tool)} failed: {proc.stderr.strip()}")
    return proc.stdout


def berkeley(size_tool: str, path: str) -> dict[str, int]:
    """text / data / bss of one ELF or object."""
    lines = run([size_tool, "-B", path]).strip().splitlines()
    text, data, bss = (int(v) for v in lines[1].split()[:3])
    return {"text": text, "data": data, "bss": bss}


def symbols(nm_tool: str, path: str) -> list[tuple[str, str, int, int]]:
    """(name, type letter, size, address) of every sized symbol."""
    out = []
    for line in run([nm_tool, "-S", "--size-sort", path]).splitlines():
        parts = line.split()
        if len(parts) == 4:
            addr, size, kind, name = parts
            out.append((name, kind, int(size, 16), int(addr, 16)))
    return out


def defined_names(nm_tool: str, objs: list[str]) -> set[str]:
    """Names the controller's own objects define (the rest of the link is library code)."""
    names = set()
    for obj in objs:
        for line in run([nm_tool, "--defined-only", obj]).splitlines():
            parts = line.split()
            if len(parts) == 3:
                names.add(parts[2])
    return names


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", required=True, help="the firmware ELF")
    ap.add_argument("--controller", required=True, help="controller_only.elf")
    ap.add_argument("--probe", required=True, help="size_probe.o")
    ap.add_argument("--objects", nargs="+", required=True, help="the controller's objects (oismc.o, oismc_config.o)")
    ap.add_argument("--profile", default="TWMR", help="the design's bus profile (BUS_PROFILE of bus_config.h)")
    ap.add_argument("--profile-objects", nargs="*", default=[], help="the objects the profile adds (odrive)")
    ap.add_argument("--cross", default="arm-none-eabi-", help="tool prefix")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    size_tool, nm_tool = args.cross + "size", args.cross + "nm"

    image = berkeley(size_tool, args.image)
    ctl = berkeley(size_tool, args.controller)
    sizes = {name.removeprefix("twmr_sizeof_"): size for name, _k, size, _a in symbols(nm_tool, args.probe)}
    own = defined_names(nm_tool, args.objects)

    functions: dict[str, int] = {}
    helpers: dict[str, int] = {}
    constants: dict[str, int] = {}
    seen: dict[int, str] = {}
    for name, kind, size, addr in symbols(nm_tool, args.controller):
        if name == ENTRY:
            continue
        if addr in seen:  # identical functions folded by GCC (-fipa-icf) share one body
            name = f"{seen[addr]} = {name}"
            for table in (functions, helpers):
                table.pop(seen[addr], None)
        seen[addr] = name
        if kind in "tTwW":
            (functions if name.split(" = ")[0] in own else helpers)[name] = size
        elif kind in "rR":
            constants[name] = size
    entry = next((size for name, _k, size, _a in symbols(nm_tool, args.controller) if name == ENTRY), 0)
    const = sum(constants.values())
    # Everything in the link's text but the entry and the constants: this
    # also counts helpers without a size in the symbol table (hand-written
    # assembly in libgcc such as __aeabi_ldivmod) and alignment padding.
    code = ctl["text"] - entry - const
    ram = sizes.get("oismc_state", 0) + ctl["data"] + ctl["bss"]
    report = {
        "image": {**image, "flash": image["text"] + image["data"], "ram_static": image["data"] + image["bss"]},
        "controller": {
            "code_bytes": code,
            "functions": functions,
            "helpers": helpers,
            "constants_bytes": const,
            "constants": constants,
            "code_plus_constants_bytes": code + const,
            "state_bytes": sizes.get("oismc_state", 0),
            "static_ram_bytes": ctl["data"] + ctl["bss"],
            "ram_bytes": ram,
        },
        "types": sizes,
        "budget": {"code_plus_constants_bytes": CODE_BUDGET, "ram_bytes": RAM_BUDGET},
    }
    # What the profile adds: each object's own size, and how much of it the image keeps (--gc-sections drops
    # what nothing calls).
    image_syms = {name: size for name, _k, size, _a in symbols(nm_tool, args.image)}
    added = {}
    for obj in args.profile_objects:
        mine = defined_names(nm_tool, [obj])
        sz = berkeley(size_tool, obj)
        added[obj.rsplit("/", 1)[-1]] = {
            "object_bytes": sz["text"] + sz["data"],
            "in_image_bytes": sum(s for n, s in image_syms.items() if n in mine),
        }
    report["profile"] = {"name": args.profile.lower(), "objects": added}
    ok_code = code + const < CODE_BUDGET
    ok_ram = ram < RAM_BUDGET
    report["ok"] = ok_code and ok_ram

    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"image {args.image} (bus profile {args.profile.lower()})")
        print(
            f"  text {image['text']:7d}  data {image['data']:5d}  bss {image['bss']:6d}   "
            f"(flash {image['text'] + image['data']} B, static RAM {image['data'] + image['bss']} B)"
        )
        for name, obj in added.items():
            print(
                f"  profile object {name}: {obj['object_bytes']} B compiled, {obj['in_image_bytes']} B kept in the image"
            )
        print("controller alone (oismc_reset + oismc_step, --gc-sections link):")
        for name, size in sorted(functions.items()):
            print(f"  {size:6d}  {name}")
        for name, size in sorted(helpers.items()):
            print(f"  {size:6d}  {name}  (library helper)")
        for name, size in sorted(constants.items()):
            print(f"  {size:6d}  {name}  (constants, flash)")
        unnamed = code - sum(functions.values()) - sum(helpers.values())
        if unnamed:
            print(f"  {unnamed:6d}  (unsized library code and padding)")
        mark = "ok" if ok_code else "OVER BUDGET"
        print(f"  code {code} B + constants {const} B = {code + const} B   budget < {CODE_BUDGET} B: {mark}")
        mark = "ok" if ok_ram else "OVER BUDGET"
        print(
            f"  RAM: sizeof(oismc_state) {sizes.get('oismc_state', 0)} B + static {ctl['data'] + ctl['bss']} B"
            f" = {ram} B   budget < {RAM_BUDGET} B: {mark}"
        )
        if "fw_state" in sizes:
            print(f"  (whole firmware core state fw_state: {sizes['fw_state']} B)")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
