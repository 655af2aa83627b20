"""The fuzz harness's input format (firmware/fuzz/fuzz_core.c) in Python: write seed programs, run them on the model.

An input is an options byte and a sequence of records (frames, ticks, clock
losses); ``fuzz_core.c`` runs it through the C core, ``run_model`` through
``twmr.mirror.fwmodel.FirmwareModel``, and both print the same trace (``V verdict``
per frame, ``O id data`` per emitted frame, ``T``/``L``/``X`` for ticks, clock
losses and TX failures), so the corpus doubles as a differential test of the
C against the Python reference (tests/test_fuzz.py).
"""

from __future__ import annotations

from pathlib import Path

from twmr.fixedpoint.formats import FixedPointDesign
from twmr.mirror.fwmodel import REJECT_CLASSES, FirmwareModel
from twmr.wire import e2e as e2e
from twmr.wire import protocol as proto_mod

#: ``FUZZ_IDS`` of fuzz_core.c: the identifier of a frame record is FUZZ_IDS[op & 15].
FUZZ_IDS = (0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106, 0x107, 0x108, 0x109, 0x10F, 0x000, 0x7FF,
            0x102, 0x103, 0x104)  # fmt: skip
OPT_CLOCK_CAN = 0x01
RAW, PROTECTED, IN_SEQUENCE = 0x00, 0x40, 0x80
TICK, CLOCK_LOST, TX_FAILED = 0xC0, 0xD0, 0xD1
_RX = (0x100, 0x102, 0x103, 0x104, 0x108)


def _index(frame_id: int) -> int:
    return FUZZ_IDS.index(frame_id)


class Program:
    """A fuzz input under construction: ``Program(clock_can=True).frame(...).tick().to_bytes()``."""

    def __init__(self, *, clock_can: bool = False) -> None:
        self.buf = bytearray([OPT_CLOCK_CAN if clock_can else 0])

    def raw(self, frame_id: int, data: bytes, *, dlc: int = 8, extended: bool = False, remote: bool = False) -> Program:
        """A frame exactly as given (any DLC 0..15, flags)."""
        fl = (dlc & 0x0F) | (0x10 if extended else 0) | (0x20 if remote else 0)
        self.buf += bytes([RAW | _index(frame_id), fl]) + bytes(data).ljust(8, b"\0")[:8]
        return self

    def protected(self, frame_id: int, data: bytes) -> Program:
        """A frame whose CRC the harness fills in (the counter nibble of byte 1 as given)."""
        self.buf += bytes([PROTECTED | _index(frame_id)]) + bytes(data).ljust(8, b"\0")[:8]
        return self

    def in_sequence(self, frame_id: int, data: bytes) -> Program:
        """A frame with the CRC and the next counter filled in by the harness."""
        self.buf += bytes([IN_SEQUENCE | _index(frame_id)]) + bytes(data).ljust(8, b"\0")[:8]
        return self

    def tick(self, n: int = 1) -> Program:
        self.buf += bytes([TICK]) * n
        return self

    def clock_lost(self) -> Program:
        self.buf += bytes([CLOCK_LOST])
        return self

    def tx_failed(self) -> Program:
        self.buf += bytes([TX_FAILED])
        return self

    def to_bytes(self) -> bytes:
        return bytes(self.buf)

    def write(self, path: Path) -> Path:
        path.write_bytes(self.to_bytes())
        return path


def _le16(v: int) -> bytes:
    return (v & 0xFFFF).to_bytes(2, "little")


def _le32(v: int) -> bytes:
    return (v & 0xFFFFFFFF).to_bytes(4, "little")


def imu_payload(pitch: int, rate: int, yaw: int) -> bytes:
    return b"\0\0" + _le16(pitch) + _le16(rate) + _le16(yaw)


def wheel_payload(enc: int, speed: int) -> bytes:
    return b"\0\0" + _le32(enc) + _le16(speed)


def command_payload(request: int, pos: int = 0, head: int = 0) -> bytes:
    return bytes([0, (request & 0xF) << 4]) + _le32(pos) + _le16(head)


def clock_payload(tick: int) -> bytes:
    return b"\0\0" + _le32(tick) + b"\0\0"


def run_model(data: bytes, fx: FixedPointDesign) -> list[str]:
    """The trace ``fuzz_core.c -DFUZZ_REPLAY`` prints for ``data``, computed by the Python model."""
    if not data:
        return []
    clock_can = bool(data[0] & OPT_CLOCK_CAN)
    model = FirmwareModel(fx, clock_can=clock_can)
    seeds = {fid: e2e.data_id_seed(0x5400 + fid - 0x100) for fid in range(0x100, 0x109)}
    ref: dict[int, int] = {}
    lines: list[str] = []
    pos = 1
    while pos < len(data):
        op = data[pos]
        pos += 1
        if op < 0xC0:
            fid = FUZZ_IDS[op & 0x0F]
            extended = remote = False
            if op < 0x40:
                if pos + 9 > len(data):
                    break
                fl = data[pos]
                dlc = min(fl & 0x0F, 8)
                extended, remote = bool(fl & 0x10), bool(fl & 0x20)
                frame = bytearray(data[pos + 1 : pos + 9])
                pos += 9
            else:
                if pos + 8 > len(data):
                    break
                dlc = 8
                frame = bytearray(data[pos : pos + 8])
                pos += 8
                if op >= 0x80:
                    rx_ok = fid in _RX and (fid != 0x108 or clock_can)
                    nxt = (ref[fid] + 1) % e2e.COUNTER_MODULUS if rx_ok and fid in ref else 0
                    frame[1] = (frame[1] & 0xF0) | nxt
                if fid in seeds:
                    frame[0] = e2e.crc8_update(seeds[fid], frame[1:])
            payload = bytes(frame[:dlc])
            out = model.on_frame(fid, payload, extended=extended, remote=remote)
            v = model.last
            # The harness' own reference: the counter of the last CRC-valid consumed frame.
            if v.kind != "rejected" or v.reject not in (0, 1, 2):
                ref[fid] = frame[1] & 0x0F
            lines.append(f"V {'ok' if not v.rejected else REJECT_CLASSES[v.reject or 0]}")
        elif op < 0xD0:
            out = model.on_tick()
            lines.append("T")
        elif op == CLOCK_LOST:
            out = model.on_clock_lost()
            lines.append("L")
        elif op == TX_FAILED:
            out = model.on_tx_failed()
            lines.append("X")
        else:
            continue
        lines += [f"O {fid_out:03X} {payload_out.hex().upper()}" for fid_out, payload_out in out]
    return lines


def seed_programs(codec: proto_mod.TwmrProtocol | None = None) -> dict[str, bytes]:
    """The committed seed corpus (firmware/fuzz/corpus/core/): one program per behaviour worth reaching."""
    imu, wl, wr, cmd, clk = 0x102, 0x103, 0x104, 0x100, 0x108
    seeds: dict[str, Program] = {}

    def sets(p: Program, n: int, *, tick: bool = False, clock_from: int | None = None, pitch: int = 300) -> None:
        for k in range(n):
            if clock_from is not None:
                p.in_sequence(clk, clock_payload(clock_from + k))
            p.in_sequence(imu, imu_payload(pitch - 7 * k, -40 + k, 12))
            p.in_sequence(wl, wheel_payload(1000 + 3 * k, 20 - k))
            p.in_sequence(wr, wheel_payload(-1000 - 2 * k, 21 - k))
            if tick:
                p.tick()

    p = Program()
    sets(p, 3)
    seeds["idle_sets"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(1, 1024, 300))
    sets(p, 30, tick=True)
    p.tick(5)  # watchdog
    p.in_sequence(cmd, command_payload(3))
    p.in_sequence(cmd, command_payload(1))
    sets(p, 5, tick=True)
    p.in_sequence(cmd, command_payload(2))
    seeds["run_watchdog_clear"] = p
    p = Program(clock_can=True)
    p.in_sequence(cmd, command_payload(1))
    sets(p, 40, clock_from=0)
    p.in_sequence(clk, clock_payload(45))  # a clock jump: every period runs, the watchdog fires
    p.in_sequence(cmd, command_payload(3))
    seeds["clock_can_run_and_jump"] = p
    p = Program(clock_can=True)
    p.in_sequence(clk, clock_payload(0xFFFFFFFE))
    p.in_sequence(clk, clock_payload(0xFFFFFFFF))
    p.in_sequence(clk, clock_payload(0))
    p.in_sequence(clk, clock_payload(0))  # no advance
    p.in_sequence(clk, clock_payload(5000))  # too far
    p.protected(clk, bytes([0, 9]) + _le32(7) + b"\0\0")  # a skipped counter
    p.in_sequence(cmd, command_payload(1))
    p.clock_lost()
    seeds["clock_edges"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(1))
    sets(p, 2, tick=True)
    p.raw(imu, imu_payload(1, 2, 3)[:5], dlc=5)
    p.raw(imu, imu_payload(1, 2, 3), extended=True)
    p.raw(imu, b"", dlc=0, remote=True)
    p.raw(0x109, bytes(8))
    p.raw(0x101, bytes(8))
    p.raw(0x7FF, bytes(8))
    p.raw(imu, bytes([0x55, 0x02]) + imu_payload(1, 2, 3)[2:])  # bad CRC
    p.protected(imu, bytes([0, 0x0F]) + imu_payload(1, 2, 3)[2:])  # counter 15
    p.protected(imu, bytes([0, 0x01]) + imu_payload(1, 2, 3)[2:])  # repeated (1 was the last)
    p.protected(imu, bytes([0, 0x07]) + imu_payload(1, 2, 3)[2:])  # skipped
    p.in_sequence(imu, imu_payload(-32768, 0, 0))  # out of range
    p.in_sequence(wl, wheel_payload(-(2**31), 0))
    p.in_sequence(cmd, command_payload(9))
    p.in_sequence(cmd, bytes([0, 0x10]) + _le32(-(2**31)) + b"\0\0")
    p.tick()
    p.tx_failed()
    seeds["every_rejection"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(4))  # IDENTIFY: FwIdentity, no mode change
    p.in_sequence(cmd, command_payload(1))
    # The counter window (MaxDeltaCounter 4), absolute counters per set: the first starts each sequence,
    # then deltas 2, 3, 4 (OKSOMELOST), 5 (WRONGSEQUENCE, resynchronised), 1, 0 (REPEATED), 3, 5, 1.
    for k, c in enumerate((0, 2, 5, 9, 14, 0, 0, 3, 8, 9)):
        for fid, payload in ((imu, imu_payload(50 + k, -3, 4)), (wl, wheel_payload(10 * k, 5)),
                             (wr, wheel_payload(-10 * k, -5))):  # fmt: skip
            p.protected(fid, bytes([0, c]) + payload[2:])
        p.tick()
    seeds["counter_window"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(1))
    sets(p, 2, tick=True)
    sets(p, 1, pitch=20000)  # beyond the tilt limit
    seeds["tilt_limit"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(1, 2**31 - 1, 32767))
    for k in range(40):  # saturating inputs: the controller's clamps
        p.in_sequence(imu, imu_payload(32767 if k % 2 else -32767, 32767, -32767))
        p.in_sequence(wl, wheel_payload(2**31 - 1, 32767))
        p.in_sequence(wr, wheel_payload(-(2**31) + 1, -32767))
        p.tick()
    seeds["saturation"] = p
    p = Program()
    p.in_sequence(cmd, command_payload(1))
    p.in_sequence(imu, imu_payload(10, 0, 0))
    p.in_sequence(wl, wheel_payload(0, 0))
    p.in_sequence(imu, imu_payload(11, 0, 0))  # a newer set begins: incomplete
    p.in_sequence(wl, wheel_payload(0, 0))
    p.in_sequence(wr, wheel_payload(0, 0))
    p.tick(25)  # heartbeat
    seeds["incomplete_and_heartbeat"] = p
    return {name: prog.to_bytes() for name, prog in seeds.items()}


def decoder_seeds(codec: proto_mod.TwmrProtocol | None = None) -> dict[str, bytes]:
    """Seeds for the cantools decoder fuzzer (firmware/fuzz/corpus/decoders/): one valid payload per message."""
    c = codec or proto_mod.protocol()
    imu, left, right = c.encode_sensors(3, 100, -200, 300, 123456, -50, -654321, 60)
    return {
        "host_command": c.encode_command(1, 1, 1024, -300),
        "torque_command": c.encode_torque(2, 3, 1000, -1000, 77),
        "imu": imu,
        "wheel_left": left,
        "wheel_right": right,
        "fw_status": c.encode_status(4, 1, 0, 500, 3, 2),
        "fw_telemetry": c.encode_telemetry(5, 3, -70000, 80000),
        "fw_rejects": c.encode_rejects(6, (1, 2, 3, 4, 5, 6)),
        "sim_clock": c.encode_clock(7, 123456),
        "fw_identity": c.encode_identity(8, c.version, 0xF6FF5BC0),
        "short": b"\x01\x02\x03",
    }
