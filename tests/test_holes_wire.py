"""Alive counter 15 on the host side: a TorqueCommand (or any frame) with counter 15 and a *valid* CRC is refused.

Counter 15 is E2E profile 11's "invalid" value (and the firmware's SensorCounter
of unsolicited frames, never its alive counter). A CRC check alone would pass
these frames, so each decoder, the torque fast path, the host's receiver and
the HIL loop's actuator must refuse them on the counter itself.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fakefw import ModelFirmware
from twmr.control.designfile import load_design
from twmr.errors import ProtocolError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.hil.host import HostReceiver
from twmr.hil.loop import run_hil, scenario_design
from twmr.sim.scenarios import scenario
from twmr.wire import e2e as e2e
from twmr.wire import protocol as proto_mod

PROTO = proto_mod.protocol()
INVALID = e2e.COUNTER_INVALID


def _counter_15(name: str, signals: dict[str, int]) -> bytes:
    """``name`` with alive counter 15 and the CRC of its own data ID over exactly these bytes."""
    data = PROTO.encode_raw(name, signals, INVALID, strict=False)
    assert data[1] & 0xF == INVALID and data[0] == e2e.e2e_crc(PROTO.data_ids[name], data)  # a valid CRC
    return data


TORQUE_15 = _counter_15("TorqueCommand", {"SensorCounter": 3, "TorqueLeft": 100, "TorqueRight": -100, "Step": 7})


def test_the_same_torque_frame_with_counter_14_decodes() -> None:
    # The control case: only the counter differs, so a refusal below is the counter's, not a bad frame's.
    ok = PROTO.encode_raw("TorqueCommand", {"SensorCounter": 3, "TorqueLeft": 100, "TorqueRight": -100, "Step": 7}, 14)
    assert PROTO.decode_torque(ok) == proto_mod.TorqueFrame(14, 3, 100, -100, 7)
    assert e2e.check(PROTO.data_ids["TorqueCommand"], ok)


def test_the_torque_fast_path_refuses_counter_15_with_a_valid_crc() -> None:
    with pytest.raises(ProtocolError, match="alive counter 15 is invalid"):
        PROTO.decode_torque(TORQUE_15)
    with pytest.raises(ProtocolError, match="alive counter 15 is invalid"):
        PROTO.decode(proto_mod.TORQUE_COMMAND_ID, TORQUE_15)
    assert not e2e.check(PROTO.data_ids["TorqueCommand"], TORQUE_15)


@pytest.mark.parametrize("name", sorted(PROTO.messages))
def test_every_decoder_refuses_counter_15_with_a_valid_crc(name: str) -> None:
    fid = PROTO.messages[name].frame_id
    data = _counter_15(name, {})
    with pytest.raises(ProtocolError, match="alive counter 15 is invalid"):
        PROTO.decode(fid, data)


def test_the_encoders_never_write_counter_15() -> None:
    with pytest.raises(ProtocolError, match="alive counter"):
        PROTO.encode_torque(INVALID, 0, 0, 0, 0)
    with pytest.raises(ProtocolError, match="alive counter"):
        PROTO.encode_sensors(INVALID, 0, 0, 0, 0, 0, 0, 0)


def test_the_host_receiver_rejects_counter_15_as_a_bad_frame() -> None:
    rx = HostReceiver()
    assert rx.accept(proto_mod.TORQUE_COMMAND_ID, PROTO.encode_torque(13, 3, 1, 2, 7))
    assert not rx.accept(proto_mod.TORQUE_COMMAND_ID, TORQUE_15)
    assert rx.counts() == {"wrong_dlc": 0, "bad_crc": 1, "repeated_counter": 0, "skipped_counter": 0}
    # The refused frame did not move the counter sequence: 14 after 13 is still the successor.
    assert rx.accept(proto_mod.TORQUE_COMMAND_ID, PROTO.encode_torque(14, 4, 1, 2, 8))


_channels = itertools.count()


def test_the_hil_loop_never_applies_a_counter_15_torque_frame() -> None:
    """A firmware frame with counter 15 and a valid CRC at step K: a mismatch at K, and the actuator holds."""
    k_bad = 30
    name = "case1-tilt-position"

    def tamper(step: int, outs: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        if step != k_bad:
            return outs
        out = []
        for fid, data in outs:
            if fid == proto_mod.TORQUE_COMMAND_ID:
                tq = PROTO.decode_torque(data)
                data = _counter_15("TorqueCommand", {"SensorCounter": tq.sensor_counter, "TorqueLeft": 5000,
                                                     "TorqueRight": -5000, "Step": tq.step})  # fmt: skip
            out.append((fid, data))
        return out

    ch = f"holes-wire-{next(_channels)}"
    fx = fixed_point_design(scenario_design(load_design(), scenario(name)))
    res = run_hil(name, interface="virtual", channel=ch, firmware=ModelFirmware(fx, ch, tamper=tamper),
                  duration_s=0.25)  # fmt: skip
    assert res.mismatches == 1 and res.mismatch_examples[0].step == k_bad
    assert bytes.fromhex(res.mismatch_examples[0].received)[1] & 0xF == INVALID
    # The torque of step K is the one held from step K - 1 (5000 * 2^-8 = 19.5 N*m never reaches the plant).
    np.testing.assert_array_equal(res.u[k_bad], res.u[k_bad - 1])
    assert not np.any(np.all(res.u == (5000 * 2.0**-8, -5000 * 2.0**-8), axis=1))
