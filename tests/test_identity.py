"""The host refuses a firmware of another protocol version or design with one line (twmr.wire.identity)."""

from __future__ import annotations

import time

import pytest

from twmr.errors import HilError
from twmr.mirror.fwmodel import FirmwareModel
from twmr.wire import identity as identity
from twmr.wire import protocol as protocol
from twmr.wire.transport import Frame

SHA = "f6ff5bc0db7ffb62273be9a3c62d87e0f9ebc262f3bcea5b58e18cf6f613f64f"


def _feed(frames: list[tuple[int, bytes]]):  # type: ignore[no-untyped-def]
    it = iter([Frame(fid, data, 0.0) for fid, data in frames])
    return lambda deadline: next(it, None)


def test_the_matching_firmware_passes():
    codec = protocol.protocol()
    frames = [
        (protocol.FW_STATUS_ID, b"\0" * 8),
        (protocol.FW_IDENTITY_ID, codec.encode_identity(0, codec.version, 0xF6FF5BC0)),
    ]
    assert identity.expect(_feed(frames), SHA).design_hash == 0xF6FF5BC0


def test_another_protocol_version_is_refused_naming_both():
    codec = protocol.protocol()
    frames = [(protocol.FW_IDENTITY_ID, codec.encode_identity(0, codec.version + 1, 0xF6FF5BC0))]
    with pytest.raises(HilError, match=rf"protocol version {codec.version + 1}, this host speaks {codec.version}"):
        identity.expect(_feed(frames), SHA)


def test_another_design_is_refused_naming_both():
    codec = protocol.protocol()
    frames = [(protocol.FW_IDENTITY_ID, codec.encode_identity(0, codec.version, 0x12345678))]
    with pytest.raises(HilError, match=r"design 12345678, the host simulates design f6ff5bc0") as exc:
        identity.expect(_feed(frames), SHA)
    assert "\n" not in str(exc.value)


def test_silence_is_refused_in_one_line():
    t0 = time.monotonic()
    with pytest.raises(HilError, match=r"no FwIdentity .*version 1 has no identity frame"):
        identity.expect(lambda deadline: None, SHA, timeout_s=0.01)
    assert time.monotonic() - t0 < 1.0


def test_the_model_answers_identify_and_boot_like_the_core():
    from twmr.control.designfile import load_design
    from twmr.fixedpoint.formats import fixed_point_design

    fx = fixed_point_design(load_design(None))
    m = FirmwareModel(fx)
    codec = protocol.protocol()
    (boot,) = m.on_boot()
    assert boot == (protocol.FW_IDENTITY_ID, codec.encode_identity(0, codec.version, fx.config.design_tag))
    out = m.on_frame(protocol.HOST_COMMAND_ID, codec.encode_command(0, protocol.ModeRequest.IDENTIFY))
    assert out == [(protocol.FW_IDENTITY_ID, codec.encode_identity(1, codec.version, fx.config.design_tag))]
    identity.check(codec.decode_identity(out[0][1]), fx.design.sha256())
