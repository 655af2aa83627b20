"""The periods of the bus that are fixed in seconds, and the control ticks they take at a design's Ts.

The firmware counts in control ticks; these periods are fixed in time, so their tick counts depend on
the design's Ts and are generated into ``bus_config.h`` (``odrive.generate_config``) from the rules
here, which the firmware model and the bus-load figures use too. At the default Ts = 5 ms they are the
20 and 60 ticks the firmware once hard-coded.
"""

from __future__ import annotations

import math

#: The firmware's heartbeat: FwStatus + FwRejects every 100 ms, in every mode (docs/protocol.md).
STATUS_PERIOD_S = 0.1
#: ODrive's default axis Heartbeat period (``<axis>.config.can.heartbeat_rate_ms`` = 100).
ODRIVE_HEARTBEAT_PERIOD_S = 0.1
#: Heartbeats of one axis that may be lost in a row before the firmware calls the axis stale (NODE_STALE).
ODRIVE_HEARTBEATS_MISSED = 3


def heartbeat_ticks(ts_s: float) -> int:
    """Control ticks between two firmware heartbeats (``FW_HEARTBEAT_TICKS``): the nearest to 100 ms, >= 1."""
    return max(1, round(STATUS_PERIOD_S / ts_s))


def odrive_heartbeat_stale_ticks(ts_s: float) -> int:
    """Ticks without an axis Heartbeat after which it is stale (``FW_ODRIVE_HEARTBEAT_STALE_TICKS``).

    The firmware latches NODE_STALE when the age exceeds this, so a gap of exactly
    ``ODRIVE_HEARTBEATS_MISSED`` heartbeat periods is ridden through: the smallest tick count covering it.
    """
    return math.ceil(ODRIVE_HEARTBEATS_MISSED * ODRIVE_HEARTBEAT_PERIOD_S / ts_s - 1e-9)
