"""Figures of closed-loop runs (matplotlib, Agg, no display): controller overlays like thesis Figures 5.24-5.27.

Figures are built on ``matplotlib.figure.Figure`` directly (never pyplot),
so nothing touches a display or global backend state; ``savefig`` renders
through Agg. The format follows the file suffix (png, pdf, svg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from twmr.errors import UsageError
from twmr.sim.continuous import SimResult
from twmr.sim.plant import STATE_NAMES, STATE_UNITS

if TYPE_CHECKING:
    from twmr.report.tables import Comparison

#: File suffixes ``save`` accepts.
FORMATS = (".png", ".pdf", ".svg")
#: The three outputs the thesis plots and tabulates: (state index, title, thesis figure).
THESIS_OUTPUTS = (
    (0, "tilt angle x1", "Figure 5.24"),
    (2, "position x3", "Figure 5.25"),
    (4, "yaw angle x5", "Figure 5.26"),
)
#: The rates (Figures 5.7-5.10, 5.15): (state index, title).
RATE_OUTPUTS = (
    (1, "tilt rate x2 (Figures 5.7, 5.10, 5.15)"),
    (3, "velocity x4 (Figures 5.8, 5.10, 5.15)"),
    (5, "yaw rate x6 (Figures 5.9, 5.10, 5.15)"),
)
#: The thesis figure each panel corresponds to, per scenario (from the thesis' captions; panels: tilt,
#: position, yaw, torque, sliding). A missing panel has no figure of its own in the thesis; case 1's
#: rate scenarios plot x2, x4, x6, which these panels do not show.
THESIS_FIGURES: dict[str, dict[str, str]] = {
    "case1-position-yaw": {"tilt": "Figure 5.1", "position": "Figure 5.2", "yaw": "Figure 5.3"},
    "case1-tilt-position": {"tilt": "Figure 5.4", "position": "Figure 5.4", "yaw": "Figure 5.4",
                            "torque": "Figure 5.5", "sliding": "Figure 5.6"},
    "case1-tilt-large": {"tilt": "Figure 5.11"},
    "case1-all-states": {"tilt": "Figure 5.14", "position": "Figure 5.14", "yaw": "Figure 5.14",
                         "torque": "Figure 5.16"},
    "case2-matched": {"tilt": "Figure 5.17", "position": "Figure 5.17", "yaw": "Figure 5.17",
                      "torque": "Figure 5.19", "sliding": "Figure 5.20"},
    "case3-matched": {"tilt": "Figure 5.24", "position": "Figure 5.25", "yaw": "Figure 5.26", "torque": "Figure 5.27"},
    "case3-unmatched": {"tilt": "Figure 5.28", "position": "Figure 5.29", "yaw": "Figure 5.30",
                        "torque": "Figure 5.31", "sliding": "Figure 5.32"},
    "case3-params": {"tilt": "Figure 5.33", "position": "Figure 5.34", "torque": "Figure 5.35",
                     "sliding": "Figure 5.36"},
    "case4-place": {"tilt": "Figure 5.37", "position": "Figure 5.37", "yaw": "Figure 5.37",
                    "torque": "Figure 5.38", "sliding": "Figure 5.39"},
}  # fmt: skip
_PANELS = ("tilt", "position", "yaw")


def panel_title(scenario: str, panel: str, name: str) -> str:
    """``name`` with the scenario's own thesis figure for that panel, when it has one."""
    fig = THESIS_FIGURES.get(scenario, {}).get(panel)
    return f"{name} ({fig})" if fig else name


_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _label(r: SimResult) -> str:
    return r.controller.upper()


def _state_panel(ax: Axes, results: Sequence[SimResult], index: int, title: str) -> None:
    for c, r in zip(_COLOURS, results, strict=False):
        ax.plot(r.t, r.x[:, index], color=c, label=_label(r))
    ref = results[0]
    ax.plot(ref.t, ref.x_ref[:, index], color="0.4", linestyle="--", linewidth=1.0, label="reference")
    ax.set_title(title)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{STATE_NAMES[index]} ({STATE_UNITS[index]})")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def _torque_panel(ax: Axes, results: Sequence[SimResult], title: str) -> None:
    for c, r in zip(_COLOURS, results, strict=False):
        ax.plot(r.t, r.u[:, 0], color=c, label=f"{_label(r)} C_L")
        ax.plot(r.t, r.u[:, 1], color=c, linestyle=":", label=f"{_label(r)} C_R")
    ax.set_title(title)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("torque (N*m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small", ncol=2)


def _sliding_panel(ax: Axes, results: Sequence[SimResult], title: str) -> None:
    drawn = False
    for c, r in zip(_COLOURS, results, strict=False):
        if not r.s.any():
            continue
        ax.plot(r.t, r.s[:, 0], color=c, label=f"{_label(r)} s1")
        ax.plot(r.t, r.s[:, 1], color=c, linestyle=":", label=f"{_label(r)} s2")
        drawn = True
    if drawn:
        ax.legend(loc="best", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no sliding variable (state feedback only)", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(title)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("s")
    ax.grid(True, alpha=0.3)


def comparison_figure(results: Sequence[SimResult], title: str | None = None) -> Figure:
    """Tilt, position and yaw of every run overlaid, their rates (Figures 5.7-5.10, 5.15), then torques and
    sliding variables; titles name the scenario's own thesis figures.

    All ``results`` should share scenario and plant (the title names the first one's).
    """
    if not results:
        raise UsageError("nothing to plot: no simulation results")
    fig = Figure(figsize=(15, 12), layout="constrained")
    grid = fig.add_gridspec(3, 6)
    first = results[0]
    scen = first.scenario
    for k, (index, name, _) in enumerate(THESIS_OUTPUTS):
        _state_panel(fig.add_subplot(grid[0, 2 * k : 2 * k + 2]), results, index, panel_title(scen, _PANELS[k], name))
    for k, (index, name) in enumerate(RATE_OUTPUTS):
        _state_panel(fig.add_subplot(grid[1, 2 * k : 2 * k + 2]), results, index, name)
    _torque_panel(fig.add_subplot(grid[2, 0:3]), results, panel_title(scen, "torque", "wheel torques"))
    sliding = "sliding variables s (OISMC: eq. 4.33; SMC: G (x - x_ref))"
    _sliding_panel(fig.add_subplot(grid[2, 3:6]), results, panel_title(scen, "sliding", sliding))
    fig.suptitle(title or f"{first.scenario} on plant preset {first.plant}")
    return fig


def save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix); a UsageError for a bad suffix or folder."""
    if path.suffix.lower() not in FORMATS:
        raise UsageError(f"plot file {str(path)!r}: unsupported format; use one of {', '.join(FORMATS)}")
    if not path.parent.is_dir():
        raise UsageError(f"plot file {str(path)!r}: folder {str(path.parent)!r} does not exist")
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise UsageError(f"cannot write plot {str(path)!r}: {exc.strerror or exc}") from None
    return path


def save_comparison(results: Sequence[SimResult], path: Path, title: str | None = None) -> Path:
    """``comparison_figure`` written to ``path``."""
    return save(comparison_figure(results, title), path)


def _x0_label(x0: Sequence[float]) -> str:
    return "x(0) = (" + ", ".join(f"{v:g}" for v in x0) + ")"


def initial_states_figure(cmps: Sequence[Comparison], title: str | None = None) -> Figure:
    """Several initial states on one axes (Figures 5.11-5.13, 5.18): one row per controller,
    columns tilt, position, yaw, one line per comparison (each a different x(0))."""
    if not cmps or not cmps[0].runs:
        raise UsageError("nothing to plot: no simulation results")
    names = [r.name for r in cmps[0].runs]
    fig = Figure(figsize=(15, 3.6 * len(names) + 0.6), layout="constrained")
    grid = fig.add_gridspec(len(names), 3)
    for row, name in enumerate(names):
        for col, (index, label, _) in enumerate(THESIS_OUTPUTS):
            ax = fig.add_subplot(grid[row, col])
            for c, cmp in zip(_COLOURS, cmps, strict=False):
                run = next(r for r in cmp.runs if r.name == name)
                ax.plot(run.result.t, run.result.x[:, index], color=c, label=_x0_label(cmp.scenario.x0))
            ref = cmps[0].runs[0].result
            ax.plot(ref.t, ref.x_ref[:, index], color="0.4", linestyle="--", linewidth=1.0, label="reference")
            ax.set_title(f"{name.upper()}: {label}")
            ax.set_xlabel("t (s)")
            ax.set_ylabel(f"{STATE_NAMES[index]} ({STATE_UNITS[index]})")
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", fontsize="x-small")
    first = cmps[0]
    fig.suptitle(title or f"{first.scenario.name} on plant preset {first.plant.name}: several initial states")
    return fig


def save_initial_states(cmps: Sequence[Comparison], path: Path, title: str | None = None) -> Path:
    """``initial_states_figure`` written to ``path``."""
    return save(initial_states_figure(cmps, title), path)
