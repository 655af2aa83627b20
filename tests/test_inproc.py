"""The firmware core in-process (twmr.target.inproc): the endpoint, and the high-volume campaign's rules.

``make inproc`` runs the full campaign (>= 10^5 faults); here a small one,
plus a core with a planted bug (the CRC check removed) to show the harness
does report false accepts.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from twmr.mirror.fwmodel import FirmwareModel
from twmr.target import inproc as inproc
from twmr.wire import protocol as protocol

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "firmware" / "core"
GEN = REPO / "firmware" / "generated"



def test_the_endpoint_boots_answers_and_reports_its_exit_summary(library: Path):
    fw = inproc.InProcessFirmware(library)
    codec = protocol.protocol()
    (ident,) = fw.start()
    assert ident[0] == protocol.FW_IDENTITY_ID and codec.decode_identity(ident[1]).protocol_version == codec.version
    assert fw.send(protocol.HOST_COMMAND_ID, codec.encode_command(0, protocol.ModeRequest.ENABLE))
    fw.send(protocol.SIM_CLOCK_ID, codec.encode_clock(0, 0))
    imu, left, right = codec.encode_sensors(0, 100, 0, 0, 0, 0, 0, 0)
    assert fw.send(protocol.IMU_ID, imu) == [] and fw.send(protocol.WHEEL_LEFT_ID, left) == []
    out = fw.send(protocol.WHEEL_RIGHT_ID, right)
    assert [f for f, _ in out] == [protocol.TORQUE_COMMAND_ID, protocol.FW_STATUS_ID, protocol.FW_TELEMETRY_ID]
    assert fw.send(protocol.IMU_ID, imu) == [] and fw.last_reject == "repeated_counter"
    summary = fw.stop()
    assert summary["steps"] == 1 and summary["mode"] == protocol.Mode.RUN
    assert summary["rejects"]["repeated_counter"] == 1
    fw.kill()
    fw.start()
    assert fw.summary()["steps"] == 0 and fw.summary()["rejects"]["repeated_counter"] == 0  # the state was lost


def test_the_core_and_the_model_agree_frame_by_frame(library: Path):
    from twmr.control.designfile import load_design
    from twmr.fixedpoint.formats import fixed_point_design

    fw = inproc.InProcessFirmware(library)
    model = FirmwareModel(fixed_point_design(load_design()))
    assert fw.start() == model.on_boot()
    codec = protocol.protocol()
    raws = inproc.trajectory(60)
    assert fw.send(0x100, codec.encode_command(0, 1)) == model.on_frame(0x100, codec.encode_command(0, 1))
    for k, raw in enumerate(raws):
        clk = codec.encode_clock(k % 15, k)
        assert fw.send(0x108, clk) == model.on_frame(0x108, clk)
        for fid, data in zip(protocol.SENSOR_IDS, codec.encode_input(k % 15, raw), strict=True):
            assert fw.send(fid, data) == model.on_frame(fid, data), k


def test_a_small_campaign_holds_the_rules_under_the_sanitizers(library: Path):
    rep = inproc.run_campaign(faults=2600, sanitizer=True, library=library)
    assert rep["injected"] >= 2600
    assert rep["false_accepts"] == 0 and rep["mismatches"] == 0
    assert rep["detected"] == rep["built_invalid"] > 1000
    assert rep["sanitizer"]["ok"] and rep["sanitizer"]["frames"] == rep["frames"]
    kinds = {k["kind"]: k for k in rep["kinds"]}
    assert kinds["corrupt 3 bits"]["undetectable"] == 0  # CRC-8H2F: Hamming distance 4
    assert kinds["delay"]["undetectable"] == kinds["delay"]["injected"]  # no timestamp: invisible by design
    assert kinds["drop"]["lost_frames"] > 0  # losses inside the counter window are counted, not rejected
    assert sum(k["restarts"] for k in rep["kinds"]) >= len(kinds)


def test_a_core_that_skips_its_crc_check_is_caught(tmp_path: Path):
    gcc = shutil.which("gcc")
    assert gcc, "gcc is required"
    src = (CORE / "proto.c").read_text()
    planted = src.replace("frame_p->data[0] != proto_e2e_crc(data_id, frame_p->data)", "0")
    assert planted != src
    (tmp_path / "proto.c").write_text(planted)
    lib = tmp_path / "libbad.so"
    sources = [tmp_path / "proto.c", CORE / "mode.c", CORE / "fw.c", CORE / "oismc.c", GEN / "twmr.c",
               GEN / "oismc_config.c", REPO / "firmware" / "inproc" / "fw_inproc.c"]  # fmt: skip
    r = subprocess.run([gcc, "-std=c11", "-O1", "-fPIC", "-shared", f"-I{CORE}", f"-I{GEN}", *map(str, sources),
                        "-o", str(lib)], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = inproc.run_campaign(faults=300, kinds=[("corrupt 1 bit", "corrupt[all]=0.4:1bits")], sanitizer=False,
                              library=lib)  # fmt: skip
    assert rep["false_accepts"] > 0 and rep["mismatches"] > 0
