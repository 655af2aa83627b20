"""The shipped Foxglove layout (hil/foxglove/twmr-layout.json), built with foxglove-sdk's ``foxglove.layouts``.

Panels: tilt, position and yaw against their references; the twin's and the
firmware's torques; the sliding variables; the firmware mode timeline (State
Transitions); the event log. The topics are ``twmr.hil.recording``'s, so the
layout and the recordings cannot drift apart (tests/test_recording.py checks
the committed file equals ``layout_json()``).

    .venv/bin/python -m twmr.hil.foxglove_layout > hil/foxglove/twmr-layout.json
"""

from __future__ import annotations

from typing import Literal

from twmr.files import REPO_ROOT
from twmr.hil.recording import TOPIC_EVENTS, TOPIC_MODE, TOPIC_REFERENCE, TOPIC_SLIDING, TOPIC_STATE, TOPIC_TORQUE

Style = Literal["solid", "dashed", "dotted"]
LAYOUT_PATH = REPO_ROOT / "hil" / "foxglove" / "twmr-layout.json"


def layout_json() -> str:
    """The layout as Foxglove imports it (Layout menu: Import from file)."""
    from foxglove import layouts as L  # noqa: N812

    def plot(title: str, series: list[tuple[str, str, Style]], unit: str) -> L.PlotPanel:
        paths = [
            L.PlotSeries(value=v, label=label, enabled=True, line_style=style, timestamp_method="receiveTime")
            for v, label, style in series
        ]
        return L.PlotPanel(title=title, config=L.PlotConfig(paths=paths, show_legend=True, y_axis_label=unit))

    def tracking(field: str, name: str, unit: str) -> L.PlotPanel:
        return plot(
            name,
            [(f"{TOPIC_STATE}.{field}", name, "solid"), (f"{TOPIC_REFERENCE}.{field}", f"{name} reference", "dashed")],
            unit,
        )

    def col(*panels: L.Content) -> L.SplitContainer:
        return L.SplitContainer(direction="column", items=[L.SplitItem(content=p) for p in panels])

    torques = plot(
        "Torques",
        [
            (f"{TOPIC_TORQUE}.fw_left_nm", "firmware left", "solid"),
            (f"{TOPIC_TORQUE}.fw_right_nm", "firmware right", "solid"),
            (f"{TOPIC_TORQUE}.twin_left_nm", "twin left", "dashed"),
            (f"{TOPIC_TORQUE}.twin_right_nm", "twin right", "dashed"),
        ],
        "N m",
    )
    sliding = plot(
        "Sliding variables s",
        [
            (f"{TOPIC_SLIDING}.twin_s1", "s1 (twin)", "solid"),
            (f"{TOPIC_SLIDING}.twin_s2", "s2 (twin)", "solid"),
            (f"{TOPIC_SLIDING}.fw_s1", "s1 (firmware telemetry)", "dotted"),
            (f"{TOPIC_SLIDING}.fw_s2", "s2 (firmware telemetry)", "dotted"),
        ],
        "N m s",
    )
    modes = L.StateTransitionsPanel(
        title="Mode timeline",
        config=L.StateTransitionsConfig(
            paths=[
                L.StateTransitionsSeries(value=f"{TOPIC_MODE}.mode_name", label="firmware mode"),
                L.StateTransitionsSeries(value=f"{TOPIC_MODE}.fault_name", label="fault"),
            ],
            show_points=True,
        ),
    )
    log = L.LogPanel(title="Events", config=L.LogConfig(topic_to_render=TOPIC_EVENTS, show_name=True))
    content = L.SplitContainer(
        direction="row",
        items=[
            L.SplitItem(
                proportion=1,
                content=col(
                    tracking("tilt_rad", "tilt", "rad"),
                    tracking("position_m", "position", "m"),
                    tracking("yaw_rad", "yaw", "rad"),
                ),
            ),
            L.SplitItem(proportion=1, content=col(torques, sliding, modes, log)),
        ],
    )
    return str(L.Layout(content=content).to_json()) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
