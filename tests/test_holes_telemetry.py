"""The s quantiser of FwTelemetry: the controller's s (OISMC_S_FRAC_BITS) to the wire's 2^-16, half up, saturated.

docs/protocol.md: S1/S2 are int24 in 2^-16 N*m*s, "rounded half up from the
controller's OISMC_S_FRAC_BITS, saturated" to +-(2^23 - 1). The firmware
model is driven through its frames (ENABLE, SimClock, sensor sets) with the
committed controller and a declared s format; each FwTelemetry it sends must
carry exactly round-half-up(s 2^(16 - s_frac)) of the twin's s, clamped. A
format one bit above the wire's makes every odd s a tie, one below shifts
left, so the ties (both signs) and the saturation are all met.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from twmr.control.designfile import load_design
from twmr.fixedpoint.formats import fixed_point_design
from twmr.mirror.fwconst import S_WIRE_FRAC, S_WIRE_MAX
from twmr.mirror.fwmodel import FirmwareModel
from twmr.wire import protocol as proto_mod

CODEC = proto_mod.protocol()
FX = fixed_point_design(load_design())


def _expected(s_raw: int, s_frac: int) -> int:
    v = math.floor(Fraction(s_raw) * Fraction(2) ** (S_WIRE_FRAC - s_frac) + Fraction(1, 2))
    return max(-S_WIRE_MAX, min(S_WIRE_MAX, v))


def _run(s_frac: int, rng: np.random.Generator, steps: int = 400, bias: int = 0) -> list[tuple[int, int]]:
    """(s_raw, wire value) of every telemetry word the model sent over ``steps`` random sensor sets.

    ``bias`` (LSB) is added to the tilt rate: s drifts with its sign, so saturation is met on that side.
    """
    m = FirmwareModel(FX.config, s_frac=s_frac, ts_s=FX.design.ts_s, clock_can=True)
    m.on_frame(proto_mod.HOST_COMMAND_ID, CODEC.encode_command(0, proto_mod.ModeRequest.ENABLE))
    assert m.mode == proto_mod.Mode.RUN
    seen: list[tuple[int, int]] = []
    scale = 1 << 13 if s_frac < S_WIRE_FRAC else 1 << 9  # wilder inputs where saturation is the point
    for k in range(steps):
        c = k % 15
        m.on_frame(proto_mod.SIM_CLOCK_ID, CODEC.encode_clock(c, k))
        pitch, rate, yaw = (int(v) for v in rng.integers(-scale, scale, 3))
        rate += bias
        enc_l, enc_r = (int(v) for v in rng.integers(-(1 << 20), 1 << 20, 2))
        spd_l, spd_r = (int(v) for v in rng.integers(-scale, scale, 2))
        outs: list[tuple[int, bytes]] = []
        frames = CODEC.encode_sensors(c, pitch, rate, yaw, enc_l, spd_l, enc_r, spd_r)
        for fid, data in zip(proto_mod.SENSOR_IDS, frames, strict=True):
            outs += m.on_frame(fid, data)
        if m.mode != proto_mod.Mode.RUN:
            break
        telem = [CODEC.decode_telemetry(d) for f, d in outs if f == proto_mod.FW_TELEMETRY_ID]
        assert len(telem) == 1, k
        s1, s2 = m.twin.out.s_raw
        seen += [(s1, telem[0].s1_raw), (s2, telem[0].s2_raw)]
    return seen


@pytest.mark.parametrize("s_frac", [S_WIRE_FRAC + 1, S_WIRE_FRAC + 4, S_WIRE_FRAC, S_WIRE_FRAC - 1, FX.s_frac])
def test_telemetry_s_is_rounded_half_up_and_saturated(s_frac: int, rng: np.random.Generator) -> None:
    seen = _run(s_frac, rng)
    assert len(seen) > 100
    for s_raw, wire in seen:
        assert wire == _expected(s_raw, s_frac), (s_raw, s_frac)


def test_the_runs_above_meet_ties_of_both_signs_and_saturation(rng: np.random.Generator) -> None:
    # The check above is only as good as its cases: at one bit above the wire's format every odd s is a tie.
    seen = _run(S_WIRE_FRAC + 1, rng)
    ties = [s for s, _ in seen if s & 1]
    assert any(s > 0 for s in ties) and any(s < 0 for s in ties)
    for sign in (1, -1):
        wide = _run(S_WIRE_FRAC - 1, rng, bias=sign * 4096)
        assert any(w == sign * S_WIRE_MAX for _, w in wide), (sign, max(abs(s) for s, _ in wide))
        assert all(w == _expected(s, S_WIRE_FRAC - 1) for s, w in wide)
