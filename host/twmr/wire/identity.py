"""The host's check of the firmware's identity at the start of a run: same protocol version, same design.

The firmware sends ``FwIdentity`` (0x109: protocol version, the first 32 bits
of its design's SHA-256) at boot and in answer to ``HostCommand`` with
``ModeRequest = IDENTIFY``. A host that drives a board flashed with another
design, or built from another DBC, must stop before the first step, with one
line naming both sides (``HilError``). A firmware of protocol version 1 has no
FwIdentity and its CRC (0x1D) fails our check, so it never answers: the
timeout says so.

Use (``twmr.hil.loop``'s start-up)::

    r.command(ModeRequest.IDENTIFY, pos_raw, head_raw)
    identity.expect(lambda deadline: r.receive(deadline, -1), fx.design.sha256())   # raises HilError
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from twmr.errors import HilError, ProtocolError
from twmr.wire import protocol as proto_mod


class Received(Protocol):
    """A received frame as any transport gives it (``twmr.wire.transport.Frame``, ``can.Message``)."""

    @property
    def arbitration_id(self) -> int: ...

    @property
    def data(self) -> bytes | bytearray: ...


#: How long a healthy firmware may take to answer IDENTIFY (a slow emulated guest included).
IDENTIFY_TIMEOUT_S = 2.0


def design_hash(design_sha256: str) -> int:
    """The 32-bit prefix of a design's SHA-256 that FwIdentity carries (``OISMC_DESIGN_TAG``)."""
    return int(design_sha256[:8], 16)


def check(ident: proto_mod.IdentityFrame, design_sha256: str, *, protocol_version: int | None = None) -> None:
    """Raise ``HilError`` (one line, both sides named) unless ``ident`` is this host's protocol and design."""
    version = proto_mod.protocol().version if protocol_version is None else protocol_version
    want = design_hash(design_sha256)
    if ident.protocol_version != version:
        raise HilError(
            f"firmware speaks protocol version {ident.protocol_version}, this host speaks {version}: "
            "rebuild the firmware from this tree's DBC (twmr codegen, make firmware) or use the matching host"
        )
    if ident.design_hash != want:
        raise HilError(
            f"firmware runs design {ident.design_hash:08x}, the host simulates design {want:08x} "
            f"(sha256 {design_sha256[:16]}...): flash the firmware built from this design, or pass its design file"
        )


def expect(
    receive: Callable[[float], Received | None],
    design_sha256: str,
    *,
    timeout_s: float = IDENTIFY_TIMEOUT_S,
) -> proto_mod.IdentityFrame:
    """Wait for a valid FwIdentity (after the caller sent IDENTIFY) and ``check`` it.

    ``receive(deadline)`` returns the next frame (``.arbitration_id``, ``.data``)
    before the wall-clock ``deadline`` (``time.monotonic()``), or None. Other
    frames are skipped; an identity frame that fails its E2E check is skipped
    too (the next one counts).
    """
    codec = proto_mod.protocol()
    deadline = time.monotonic() + timeout_s
    while True:
        got = receive(deadline)
        if got is None:
            raise HilError(
                f"no FwIdentity from the firmware within {timeout_s:g} s of IDENTIFY: it is not running, or "
                f"speaks another protocol version than this host's {codec.version} (version 1 has no identity frame)"
            )
        if got.arbitration_id != proto_mod.FW_IDENTITY_ID:
            continue
        try:
            ident = codec.decode_identity(got.data)
        except ProtocolError:
            continue
        check(ident, design_sha256, protocol_version=codec.version)
        return ident
