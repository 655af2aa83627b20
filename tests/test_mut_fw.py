"""fw.c on the ODrive bus profile: what the core assumes before a drive has reported, against the model."""

from __future__ import annotations

from pathlib import Path

import pytest

from test_odrive_core import DESIGN, Pair
from twmr.control.designfile import DesignFile, load_design
from twmr.target import inproc, verify
from twmr.wire import odrive
from twmr.wire import protocol as proto_mod


@pytest.fixture(scope="module")
def design() -> DesignFile:
    return load_design(DESIGN)


@pytest.fixture(scope="module")
def library(design: DesignFile, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return inproc.build(cfg_dir=verify.config_dir(design), build_dir=tmp_path_factory.mktemp("odrive"))


def test_a_step_before_any_encoder_estimate_controls_from_encoder_zero(library: Path, design: DesignFile) -> None:
    """Enable, then IMU samples with no Get_Encoder_Estimates yet: the wheels count from 0 (fw_init)."""
    p = Pair(library, design)
    p.command(proto_mod.ModeRequest.ENABLE)
    n0 = design.bus.left_node_id
    for _ in range(3):
        out = p.imu(0, 0, 8192 // 40)  # Pair.send: the core's frames equal the model's
        assert out[0][0] == odrive.frame_id(n0, odrive.SET_INPUT_TORQUE)
    assert p.model.mode == proto_mod.Mode.RUN
    assert p.model.last_torque_raw != (0, 0)
