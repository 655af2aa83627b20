"""The design file's [bus] / [odrive] tables: defaults keep every hash, the ODrive profile is validated."""

from __future__ import annotations

import pytest

from twmr.control.designfile import BusConfig, DesignFile, load_design, parse_design
from twmr.errors import CodegenError
from twmr.report.variants import design_dict, design_from

#: The SHA-256 of design/default.toml before the bus table existed (firmware/generated/oismc_config.h).
DEFAULT_SHA256_PREFIX = "f6ff5bc0db7ffb62"


def test_the_default_design_keeps_its_hash_and_the_twmr_profile() -> None:
    df = load_design()
    assert df.bus == BusConfig() and df.bus.profile == "twmr"
    assert df.sha256().startswith(DEFAULT_SHA256_PREFIX)
    assert '"bus"' not in df.canonical()
    assert design_from(design_dict(df)).sha256() == df.sha256()


def test_the_odrive_example_parses_and_hashes_differently() -> None:
    df = load_design("design/odrive.toml")
    assert df.bus.profile == "odrive"
    assert (df.bus.left_node_id, df.bus.right_node_id) == (0, 1)
    assert (df.bus.direction_left, df.bus.direction_right) == (1, -1)
    assert df.bus.gear_ratio == 5.0 and df.bus.encoder_period_ms == 5.0
    assert '"bus"' in df.canonical() and not df.sha256().startswith(DEFAULT_SHA256_PREFIX)
    # every controller value is the default's
    assert df.with_(bus=BusConfig(), source="x").sha256() == load_design().sha256()
    assert design_from(design_dict(df)) == df.with_(source="design")


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ({"bus": {"profile": "canopen"}}, "bus.profile must be one of twmr, odrive"),
        ({"bus": {"left_node_id": 64}}, "bus.left_node_id must be a CANSimple node ID 0..63"),
        ({"bus": {"right_node_id": 8}}, "bus.right_node_id = 8 takes CAN IDs 0x100-0x11F"),
        ({"bus": {"right_node_id": True}}, "bus.right_node_id must be a CANSimple node ID"),
        ({"bus": {"left_node_id": 1}}, "both 1"),
        ({"bus": {"bitrate_bps": 800_000}}, "bus.bitrate_bps must be one of"),
        ({"bus": {"node_id": 3}}, "unknown key bus.node_id"),
        ({"odrive": {"direction_left": 0}}, "odrive.direction_left must be 1 or -1"),
        ({"odrive": {"gear_ratio": -2.0}}, "gear_ratio must be positive"),
        ({"odrive": {"gear_ratio": "5"}}, "gear_ratio must be a finite number"),
        (
            {"bus": {"profile": "odrive", "encoder_rate_hz": 100.0}},
            "fewer than one encoder estimate per control period (Ts = 5 ms needs >= 200 Hz)",
        ),
        (
            {"bus": {"profile": "odrive"}, "odrive": {"gear_ratio": 2.0, "motor_torque_limit_nm": 20.0}},
            "60 N*m at the wheel is 30 N*m at the motor (gear ratio 2), above odrive.motor_torque_limit_nm = 20",
        ),
        ({"bus": {"profile": "odrive"}, "odrive": {"watchdog_timeout_s": 0.005}}, "must exceed one control period"),
    ],
)
def test_bad_bus_values_are_refused_naming_the_key(toml: dict[str, object], message: str) -> None:
    with pytest.raises(CodegenError, match=None) as exc:
        parse_design(toml, "t.toml")
    assert message in str(exc.value)


def test_a_twmr_profile_does_not_cross_check_the_unused_odrive_keys() -> None:
    df = parse_design({"odrive": {"motor_torque_limit_nm": 1.0}}, "t.toml")
    assert df.bus.profile == "twmr" and df.bus.motor_torque_limit_nm == 1.0
    assert df.sha256() != DesignFile().sha256()  # a stated value is part of the design
