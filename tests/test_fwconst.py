"""Drift test: the constants the host reads from firmware/core/*.h are what the C compiler sees there.

``twmr.mirror.fwconst`` parses the headers; this compiles a program against the
same headers that prints every one of those macros and enums, so a header
edit the parser misreads, or a Python enum that no longer matches the C
one, fails here.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from twmr.hil import host as hostside
from twmr.mirror import fwconst as fwconst
from twmr.mirror import fwmodel as fwmodel
from twmr.wire import protocol as proto_mod

GEN = fwconst.CORE_DIR.parent / "generated"
ENUMS = {
    "proto_reject_t": "PROTO_REJ_",
    "fw_mode_t": "FW_MODE_",
    "fw_fault_t": "FW_FAULT_",
    "mode_request_t": "MODE_REQ_",
    "proto_rx_t": "PROTO_RX_",
}
#: Tests reading the headers with the compiler (``requires_cc``: a missing gcc errors, it never skips).
needs_cc = pytest.mark.requires_cc


@pytest.fixture(scope="module")
def c_values(tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc is not None  # requires_cc (conftest) errors first without one
    names = list(fwconst.SOURCES.values())
    for enum_name in ENUMS:
        names += list(fwconst.enum(enum_name))
    body = "\n".join(f'    printf("{n} %lld\\n", (long long)({n}));' for n in names)
    src = tmp_path_factory.mktemp("fwconst") / "print.c"
    src.write_text(f'#include <stdio.h>\n#include "fw.h"\n#include "mode.h"\n#include "proto.h"\n'
                   f"int main(void) {{\n{body}\n    return 0;\n}}\n")  # fmt: skip
    exe = src.with_suffix("")
    subprocess.run([cc, "-std=c11", f"-I{fwconst.CORE_DIR}", f"-I{GEN}", "-o", str(exe), str(src)], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    return {k: int(v) for k, v in (ln.split() for ln in out.splitlines())}


@needs_cc
def test_every_constant_read_from_the_headers_is_what_the_compiler_sees(c_values: dict[str, int]) -> None:
    for py_name, c_name in fwconst.SOURCES.items():
        assert getattr(fwconst, py_name) == c_values[c_name], f"{py_name} (read) vs {c_name} (compiled)"


@needs_cc
def test_the_reject_classes_follow_the_c_enum_in_order(c_values: dict[str, int]) -> None:
    members = sorted((v, k) for k, v in fwconst.enum("proto_reject_t").items() if k != "PROTO_REJ_CLASSES")
    assert tuple(k.removeprefix("PROTO_REJ_").lower() for _, k in members) == fwconst.REJECT_CLASSES
    assert len(fwconst.REJECT_CLASSES) == c_values["PROTO_REJ_CLASSES"]
    assert fwmodel.REJECT_CLASSES is fwconst.REJECT_CLASSES


@needs_cc
@pytest.mark.parametrize(
    ("enum_name", "py_enum"),
    [("fw_mode_t", proto_mod.Mode), ("fw_fault_t", proto_mod.Fault), ("mode_request_t", proto_mod.ModeRequest)],
)
def test_the_python_enums_are_the_c_enums(c_values: dict[str, int], enum_name: str, py_enum: type) -> None:
    prefix = ENUMS[enum_name]
    c = {k.removeprefix(prefix): c_values[k] for k in fwconst.enum(enum_name)}
    assert c == {m.name: int(m.value) for m in py_enum}  # type: ignore[attr-defined]


@needs_cc
def test_the_models_receive_slots_are_the_c_ones(c_values: dict[str, int]) -> None:
    ids = {"COMMAND": proto_mod.HOST_COMMAND_ID, "IMU": proto_mod.IMU_ID, "WHEEL_LEFT": proto_mod.WHEEL_LEFT_ID,
           "WHEEL_RIGHT": proto_mod.WHEEL_RIGHT_ID, "CLOCK": proto_mod.SIM_CLOCK_ID}  # fmt: skip
    for name, fid in ids.items():
        assert fwmodel.RX_SLOTS[fid] == c_values[f"PROTO_RX_{name}"], name


def test_the_host_side_copies_agree_with_the_headers() -> None:
    assert proto_mod.UNSOLICITED == fwconst.UNSOLICITED
    assert hostside.ACTUATOR_TIMEOUT_PERIODS == 2 * fwconst.WATCHDOG_PERIODS


def test_the_reader_finds_a_changed_header(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for h in fwconst.HEADERS:
        text = (fwconst.CORE_DIR / h).read_text()
        changed = text.replace("#define MODE_WATCHDOG_PERIODS (4u)", "#define MODE_WATCHDOG_PERIODS (6u)")
        (tmp_path / h).write_text(changed)
    monkeypatch.setattr(fwconst, "CORE_DIR", tmp_path)
    fwconst.reload()
    try:
        assert fwconst.defines()["MODE_WATCHDOG_PERIODS"] == 6
    finally:
        monkeypatch.undo()
        fwconst.reload()
