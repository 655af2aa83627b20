"""Recordings that reports link: does an MCAP file hold a recorded run (and how many steps)?

``twmr compare`` and ``twmr montecarlo`` link the recordings of their notable runs. A file alone is not
enough: a run that could not open its bus still leaves a valid MCAP file with its metadata and no step,
and a link to it would show nothing. ``recorded_steps`` counts the plant-state messages, one per step.
"""

from __future__ import annotations

from pathlib import Path


def recorded_steps(path: Path) -> int:
    """The number of HIL steps recorded in ``path``; 0 when it is missing, unreadable or holds no step."""
    if not path.is_file():
        return 0
    from twmr.hil.recording import TOPIC_STATE, info  # only a report with a recording pays for mcap

    try:
        return int(info(path).counts.get(TOPIC_STATE, 0))
    except Exception:  # an unfinished recording (UsageError), an unreadable file, the mcap reader's errors
        return 0


def holds_run(path: Path) -> bool:
    """Whether ``path`` is a recording with at least one step: worth linking."""
    return recorded_steps(path) > 0
