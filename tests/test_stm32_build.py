"""The STM32F405 image: -Werror build, budget, a build ID the flasher accepts, a reset path that runs.

Needs gcc-arm-none-eabi (and qemu-system-arm for the boot smoke test);
marked ``arm`` so CI fails if the suite is skipped.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from twmr.target import flash as flash
from twmr.target.elfimage import build_id_of, read_elf

PORT = flash.PORT_DIR
UNIMP_WRITE = re.compile(r"(\w+): unimplemented device write \(size 4, offset 0x([0-9a-f]+), value 0x([0-9a-f]+)\)")

pytestmark = [
    pytest.mark.arm,
    pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None, reason="gcc-arm-none-eabi is required"),
]


def make(build: Path, *targets: str, **variables: str) -> subprocess.CompletedProcess[str]:
    args = [f"{k}={v}" for k, v in variables.items()]
    return subprocess.run(
        ["make", "-s", "-C", str(PORT), f"BUILD={build}", *args, *targets], capture_output=True, text=True, check=False
    )


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The image built from the working tree into a fresh folder."""
    build = tmp_path_factory.mktemp("stm32")
    res = make(build)
    assert res.returncode == 0, res.stderr + res.stdout
    return build / "twmr-stm32f405.elf"


def test_image_builds_with_werror_and_prints_the_size_report(image: Path) -> None:
    res = make(image.parent, "size")
    assert res.returncode == 0, res.stderr
    assert re.search(r"text\s+\d+\s+data\s+\d+\s+bss\s+\d+", res.stdout)
    assert "budget < 4096 B: ok" in res.stdout
    assert "budget < 256 B: ok" in res.stdout


def test_controller_fits_the_code_and_ram_budget(image: Path) -> None:
    res = make(image.parent, "size-json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    ctl = doc["controller"]
    assert ctl["code_plus_constants_bytes"] < 4096
    assert ctl["ram_bytes"] < 256
    assert ctl["state_bytes"] == doc["types"]["oismc_state"] > 0
    assert "oismc_step" in ctl["functions"]
    assert not [h for h in ctl["helpers"] if "aeabi_f" in h or "aeabi_d" in h], "floating point in the controller"


def test_built_image_passes_every_flash_check(image: Path) -> None:
    checked = flash.check_image(image, need_bin=True)
    bid = checked.build_id
    assert bid.target == "stm32f405"
    assert bid.design_hash == flash.committed_design_hash()
    # The Makefile's content hash and the flasher's recomputation agree (same files, same order).
    assert bid.content_hash == flash.content_hash()
    assert not checked.notes
    assert flash.flash_command(checked, "stlink")[-2:] == [str(image.with_suffix(".bin").resolve()), "0x08000000"]


def test_vector_table_points_at_the_handlers(image: Path) -> None:
    elf = read_elf(image)
    nm = subprocess.run(["arm-none-eabi-nm", str(image)], capture_output=True, text=True, check=True).stdout
    sym = {name: int(addr, 16) for addr, _kind, name in (ln.split() for ln in nm.splitlines() if len(ln.split()) == 3)}
    words = elf.read(flash.STM32F405.flash_base, 4 * (16 + 82))

    def vector(exception: int) -> int:
        return int.from_bytes(words[4 * exception : 4 * exception + 4], "little")

    assert vector(0) == sym["_estack"] == 0x2002_0000
    assert vector(1) == sym["Reset_Handler"] | 1 == elf.entry
    assert vector(3) == sym["HardFault_Handler"] | 1
    # RM0090 Table 61: CAN1_TX 19, CAN1_RX0 20, CAN1_SCE 22, TIM2 28 (exception = 16 + IRQ).
    assert vector(16 + 19) == sym["ISR_CAN1_TX"] | 1
    assert vector(16 + 20) == sym["ISR_CAN1_RX0"] | 1
    assert vector(16 + 22) == sym["ISR_CAN1_SCE"] | 1
    assert vector(16 + 28) == sym["ISR_TIM2"] | 1
    assert vector(16 + 21) == sym["Default_Handler"] | 1  # CAN1_RX1: not used


def test_build_id_sits_right_after_the_vector_table(image: Path) -> None:
    elf = read_elf(image)
    sec = elf.sections[".twmr_build_id"]
    assert sec.addr == flash.STM32F405.flash_base + 4 * (16 + 82)
    assert build_id_of(elf).flash_base == 0x0800_0000


@pytest.mark.parametrize("bitrate", ["500000", "250000"])
def test_other_reachable_bit_rates_build(tmp_path: Path, bitrate: str) -> None:
    res = make(tmp_path, str(tmp_path / "twmr-stm32f405.elf"), CAN_BITRATE=bitrate)
    assert res.returncode == 0, res.stderr


def test_unreachable_bit_rate_is_a_compile_error(tmp_path: Path) -> None:
    res = make(tmp_path, str(tmp_path / "twmr-stm32f405.elf"), CAN_BITRATE="800000")  # CiA 800k: not 42 MHz / (14 n)
    assert res.returncode != 0
    assert "bit rate not reachable exactly" in res.stderr


@pytest.mark.skipif(shutil.which("qemu-system-arm") is None, reason="qemu-system-arm is required")
def test_reset_path_reaches_the_clock_setup_on_qemus_stm32f405(image: Path) -> None:
    """QEMU's netduinoplus2 board has an STM32F405 SoC without an RCC model: the image must get
    through the vector table, .data/.bss set-up and into clock_init_168mhz, whose register writes
    QEMU logs as 'unimplemented device write'. The crystal never starts there, so the PLL is
    programmed from the HSI: M = 16, N = 336, P = 2, Q = 7 (168 MHz); then PLLON."""
    cmd = ["qemu-system-arm", "-M", "netduinoplus2", "-nographic", "-monitor", "none", "-serial", "none",
           "-kernel", str(image), "-d", "unimp"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    writes: list[tuple[str, int, int]] = []
    deadline = time.monotonic() + 20.0
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            m = UNIMP_WRITE.search(line)
            if m:
                writes.append((m.group(1), int(m.group(2), 16), int(m.group(3), 16)))
                if writes[-1] == ("RCC", 0x000, 0x0100_0000) or len(writes) > 50:
                    break
            if time.monotonic() > deadline:
                break
    finally:
        proc.kill()
        proc.wait()
    assert ("RCC", 0x40, 1 << 28) in writes  # APB1ENR.PWREN
    assert ("PWR", 0x00, 1 << 14) in writes  # PWR_CR.VOS: scale 1
    assert ("RCC", 0x00, 1 << 16) in writes  # HSEON
    pll = [v for blk, off, v in writes if blk == "RCC" and off == 0x04]
    assert pll, writes
    cfg = pll[-1]
    assert (cfg & 0x3F, (cfg >> 6) & 0x1FF, (cfg >> 16) & 3, (cfg >> 24) & 0xF) == (16, 336, 0, 7)
    assert writes[-1] == ("RCC", 0x000, 0x0100_0000)  # PLLON


# ---------------------------------------------------------------------------- bus profiles ----
def _map_inputs(map_file: Path) -> set[str]:
    """Object files the linker loaded (the map's LOAD lines)."""
    return {Path(m).name for m in re.findall(r"^LOAD (\S+\.o)$", map_file.read_text(), re.M)}


def _local_symbol_sizes(elf: Path) -> dict[str, int]:
    nm = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
    return {p[3]: int(p[1], 16) for p in (ln.split() for ln in nm.splitlines()) if len(p) == 4}


@pytest.fixture(scope="module")
def odrive_image(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The image of design/odrive.toml (bus profile odrive), its constants generated into the build folder."""
    build = tmp_path_factory.mktemp("stm32-odrive")
    res = make(build, DESIGN="design/odrive.toml")
    assert res.returncode == 0, res.stderr + res.stdout
    assert "(bus profile odrive)" in res.stdout
    return build / "twmr-stm32f405.elf"


def test_odrive_profile_image_links_the_estimator_and_the_cansimple_codec(odrive_image: Path, image: Path) -> None:
    loaded = _map_inputs(odrive_image.with_suffix(".map"))
    assert {"estimator.o", "odrive.o", "cfg_estimator_config.o", "cfg_oismc_config.o", "fw.o"} <= loaded
    assert not {"estimator.o", "odrive.o", "cfg_estimator_config.o"} & _map_inputs(image.with_suffix(".map"))
    res = make(odrive_image.parent, "size-json", DESIGN="design/odrive.toml")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["profile"]["name"] == "odrive" and doc["ok"]
    objs = doc["profile"]["objects"]
    assert objs["estimator.o"]["object_bytes"] > 500 and objs["odrive.o"]["object_bytes"] > 500
    if "est_step" in (flash.REPO_ROOT / "firmware/core/fw.c").read_text():  # the ODrive core calls them: kept
        assert objs["estimator.o"]["in_image_bytes"] > 500 and objs["odrive.o"]["in_image_bytes"] > 0
    assert not [h for h in doc["controller"]["helpers"] if "aeabi_f" in h or "aeabi_d" in h]


def test_odrive_profile_image_carries_its_own_design_and_admits_both_axes(odrive_image: Path, image: Path) -> None:
    cfg_dir = odrive_image.parent / "config"
    bid = build_id_of(read_elf(odrive_image))
    assert bid.design_hash == flash.committed_design_hash(cfg_dir) != flash.committed_design_hash()
    assert "#define BUS_PROFILE BUS_PROFILE_ODRIVE" in (cfg_dir / "bus_config.h").read_text()
    # the acceptance filter list: the robot's ID block, plus one 32-ID block per ODrive node
    twmr_filters = _local_symbol_sizes(image)["rx_filters"]
    assert _local_symbol_sizes(odrive_image)["rx_filters"] == 3 * twmr_filters


def test_the_ports_cansimple_id_layout_is_the_host_codecs() -> None:
    from twmr.wire import odrive

    text = (PORT / "main.c").read_text()
    m = re.search(r"^#define ODRIVE_CMD_ID_BITS (\d+)u$", text, re.M)
    assert m and int(m.group(1)) == odrive.CMD_ID_BITS


def test_a_missing_design_is_a_one_line_make_error(tmp_path: Path) -> None:
    res = make(tmp_path, DESIGN="design/no-such.toml")
    assert res.returncode != 0
    assert "DESIGN=design/no-such.toml" in res.stderr and "Traceback" not in res.stderr


def test_flash_takes_the_odrive_image_with_its_design_and_refuses_it_without(odrive_image: Path, image: Path) -> None:
    from twmr import cli

    design = str(flash.REPO_ROOT / "design/odrive.toml")
    assert cli.main(["flash", "--design", design, "--dry-run", "--json", str(odrive_image)]) == 0
    with pytest.raises(flash.FlashError, match="committed design"):
        flash.check_image(odrive_image)
    assert cli.main(["flash", "--design", design, "--dry-run", str(image)]) != 0  # the twmr image is another design
