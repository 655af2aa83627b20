"""``twmr flash``: check the STM32 image, then write it with openocd, st-flash or stm32flash and verify."""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from twmr.control.designfile import load_design
from twmr.errors import UsageError
from twmr.fixedpoint import codegen as codegen
from twmr.target import flash as flash


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "flash",
        help="write the STM32 firmware onto the robot (checked, verified)",
        description=(
            "Flash the STM32F405 firmware image with a proven programmer, never a hand-written one. "
            "The image is checked first: an Arm EABI executable linked for STM32F405 flash (entry point, "
            "vector table at 0x08000000, stack in RAM), with a build ID naming the target and the design "
            "hash of the committed firmware/generated/oismc_config.h; anything else is refused before a "
            "byte is written. After writing, the programmer's own read-back verification must report "
            "success, or the command fails (exit 6) -- a half-written flash is never reported as success."
        ),
        epilog=(
            "Probes: 'stlink' runs st-flash (package stlink-tools) on the .bin beside the ELF; 'openocd' runs "
            "openocd with interface/stlink.cfg and target/stm32f4x.cfg ('program ... verify reset exit'); "
            "'serial' runs stm32flash over the STM32 ROM bootloader (BOOT0 high, USART1 PA9/PA10). "
            "Build the image first: make -C firmware/ports/stm32f4. Examples: "
            "'twmr flash --dry-run' prints the st-flash command; "
            "'twmr flash --probe serial --port /dev/ttyUSB0 build/twmr-stm32f405.elf'."
        ),
    )
    p.add_argument(
        "image",
        nargs="?",
        type=Path,
        default=None,
        metavar="IMAGE",
        help="the firmware ELF (default: firmware/ports/stm32f4/build/twmr-stm32f405.elf)",
    )
    p.add_argument(
        "--design",
        metavar="FILE.toml",
        help="the design the image was built from, e.g. design/odrive.toml (make -C firmware/ports/stm32f4 "
        "DESIGN=FILE.toml); its design hash replaces the committed one, and IMAGE defaults to that build's "
        "firmware/ports/stm32f4/build/<name>/twmr-stm32f405.elf",
    )
    p.add_argument("--probe", choices=flash.PROBES, default="stlink", help="programmer to use (default: %(default)s)")
    p.add_argument(
        "--port",
        default=None,
        help="serial: the serial device (default /dev/ttyUSB0); stlink/openocd: the probe's serial number, "
        "to pick one of several probes",
    )
    p.add_argument("--baud", type=int, default=115200, help="serial bootloader baud rate (default: %(default)s)")
    p.add_argument(
        "--openocd-interface",
        default="interface/stlink.cfg",
        metavar="CFG",
        help="openocd interface script, e.g. interface/cmsis-dap.cfg (default: %(default)s)",
    )
    p.add_argument("--dry-run", action="store_true", help="check the image and print the exact command; write nothing")
    p.add_argument("--json", action="store_true", help="machine-readable result")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.baud <= 0:
        raise UsageError(f"--baud must be positive, got {args.baud}")
    image = args.image or flash.DEFAULT_IMAGE
    with tempfile.TemporaryDirectory() as tmp:
        generated_dir = None
        if args.design:
            # the design's generated constants, for its design hash (twmr codegen's bytes, in memory)
            df = load_design(args.design)
            generated_dir = Path(tmp)
            codegen.write(codegen.generate(df), generated_dir)
            if args.image is None:
                image = flash.PORT_DIR / "build" / Path(args.design).stem / flash.DEFAULT_IMAGE.name
        checked = flash.check_image(image, generated_dir=generated_dir, need_bin=args.probe in ("stlink", "serial"))
    args.image = image
    argv = flash.flash_command(
        checked, args.probe, port=args.port, baud=args.baud, openocd_interface=args.openocd_interface
    )
    line = flash.describe_command(argv)
    report: dict[str, object] = {
        "image": str(args.image),
        "build_id": checked.build_id.to_dict(),
        "probe": args.probe,
        "command": argv,
        "dry_run": bool(args.dry_run),
        "notes": list(checked.notes),
    }
    tool_present = shutil.which(argv[0]) is not None
    if args.dry_run:
        if not tool_present:
            report["notes"] = [*checked.notes, flash.tool_missing_message(argv[0])]
        if args.json:
            print(json.dumps({**report, "result": "dry-run"}, indent=2))
        else:
            _print_header(checked)
            print(line)
            if not tool_present:
                print(f"note: {flash.tool_missing_message(argv[0])}")
        return 0
    if not args.json:
        _print_header(checked)
        print(f"running: {line}", flush=True)
    result = flash.run_flash(argv)
    if args.json:
        print(json.dumps({**report, "result": "verified", "output_tail": result.output_tail}, indent=2))
    else:
        print(f"flashed and verified: {args.image} ({args.probe})")
    return 0


def _print_header(checked: flash.CheckedImage) -> None:
    bid = checked.build_id
    print(f"image  {checked.elf.path}  target {bid.target}  design {bid.design_hash}  content {bid.content_hash[:16]}")
    for note in checked.notes:
        print(f"note: {note}")
