"""Bus load of a design's bus profile at its bit rate: every frame of a control period, worst-case stuffed.

Both profiles count the frames of one control period Ts in the worst case
(every frame at its most stuff bits, ``protocol.worst_case_frame_bits``;
Davis et al. 2007, eq. 2) and divide their bit times by the bits one period
holds at ``[bus] bitrate_bps``:

* ``twmr``: the three sensor frames and a HostCommand from the host; the
  firmware's TorqueCommand, FwStatus, FwTelemetry and FwRejects; the 100 ms
  heartbeat's FwStatus + FwRejects (every ``periods.heartbeat_ticks(Ts)`` ticks;
  docs/protocol.md "Bus load").
* ``odrive``: the IMU Sample (HIL or a CAN IMU node) and the HostCommand;
  the firmware's two Set_Input_Torque and its own FwStatus, FwTelemetry,
  FwRejects and heartbeat (the twmr.dbc frames it keeps on this profile);
  each axis' Get_Encoder_Estimates at ``[bus] encoder_rate_hz`` and its
  100 ms Heartbeat (``odrive.frames_per_step``).

What a period can add once (not counted above): on ENABLE, a
Set_Controller_Mode and a Set_Axis_State per axis (4 frames); on CLEAR_FAULT a
Clear_Errors per axis; in lockstep HIL one SimClock frame per step (never on a
robot's bus). ``report`` gives them apart.
"""

from __future__ import annotations

from typing import NamedTuple

from twmr.control.designfile import DesignFile
from twmr.wire import odrive as odrive
from twmr.wire import periods as periods
from twmr.wire import protocol as protocol


class Stream(NamedTuple):
    """One message's share of a control period: who sends it, its data bytes, frames per period."""

    message: str
    sender: str
    data_bytes: int
    per_step: float


def _twmr_streams(ts_s: float) -> list[Stream]:
    """The twmr profile's frames per period at Ts = ``ts_s``."""
    n = protocol.FRAME_LEN
    return [
        Stream("Imu, WheelLeft, WheelRight", "host", n, 3.0),
        Stream("HostCommand", "host", n, 1.0),
        Stream("TorqueCommand", "firmware", n, 1.0),
        Stream("FwStatus, FwTelemetry, FwRejects", "firmware", n, 3.0),
        Stream("FwStatus + FwRejects (heartbeat)", "firmware", n, 2.0 / periods.heartbeat_ticks(ts_s)),
    ]


def streams(df: DesignFile) -> list[Stream]:
    """Every message of ``df``'s bus profile with its worst-case frames per control period."""
    if df.bus.profile != "odrive":
        return _twmr_streams(df.ts_s)
    own = [s for s in _twmr_streams(df.ts_s) if s.message not in ("Imu, WheelLeft, WheelRight", "TorqueCommand")]
    sender = {"Set_Input_Torque": "firmware", "Get_Encoder_Estimates": "ODrive axes", "Heartbeat": "ODrive axes",
              "Imu": "host (IMU Sample)"}  # fmt: skip
    cansimple = [Stream(m, sender[m], 8, n) for m, n in odrive.frames_per_step(df).items()]
    return [*cansimple, *own]


def bits_per_step(items: list[Stream]) -> float:
    """Worst-case bit times of ``items`` in one control period."""
    return sum(s.per_step * protocol.worst_case_frame_bits(s.data_bytes) for s in items)


def bus_load(df: DesignFile, bitrate_bps: float | None = None) -> float:
    """Worst-case fraction of the bus ``df``'s profile takes at ``bitrate_bps`` (default ``[bus] bitrate_bps``)."""
    rate = df.bus.bitrate_bps if bitrate_bps is None else bitrate_bps
    if rate <= 0:
        raise ValueError(f"bit rate must be positive, got {rate}")
    return bits_per_step(streams(df)) / (rate * df.ts_s)


#: What a single period can carry once on top of ``streams``: profile -> [(event, frames, data bytes)].
ONE_OFF = {
    "twmr": [("SimClock (lockstep HIL only)", 1, protocol.FRAME_LEN)],
    "odrive": [("ENABLE: Set_Controller_Mode + Set_Axis_State per axis", 4, 8),
               ("CLEAR_FAULT: Clear_Errors per axis", 2, 1), ("SimClock (lockstep HIL only)", 1, protocol.FRAME_LEN)],
}  # fmt: skip


def report(df: DesignFile, bitrates_bps: tuple[float, ...] = (1_000_000, 500_000, 250_000)) -> dict[str, object]:
    """JSON-friendly: the streams, the load at each bit rate, and what a one-off event adds to its period."""
    items = streams(df)
    frame_bits = protocol.worst_case_frame_bits(8)
    period_bits = {int(r): r * df.ts_s for r in bitrates_bps}
    return {
        "design": df.source,
        "profile": df.bus.profile,
        "ts_s": df.ts_s,
        "bitrate_bps": df.bus.bitrate_bps,
        "worst_case_frame_bits_8_bytes": frame_bits,
        "streams": [s._asdict() for s in items],
        "frames_per_step": sum(s.per_step for s in items),
        "load": {str(r): bus_load(df, r) for r in period_bits},
        "one_off_added_load": {
            event: {str(r): frames * protocol.worst_case_frame_bits(size) / bits for r, bits in period_bits.items()}
            for event, frames, size in ONE_OFF["odrive" if df.bus.profile == "odrive" else "twmr"]
        },
    }
