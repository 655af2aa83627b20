"""Chapter 5 of the thesis regenerated: every figure and table our models can produce, one index page.

``build(out_dir, quick=...)`` runs the chapter 5 experiments (cases 1-4) on one
plant preset, draws each figure the thesis draws (its number, its caption, the
states, torques or sliding variables it shows, the controllers it compares),
puts the thesis' printed numbers beside ours where it prints any, and states
the reason for each item we cannot produce. It then adds what the thesis
claims but never tests: the three-claim verdict table (OISMC against the
conventional SMC of eq. 4.6-4.8 and the nominal law on every thesis scenario)
and the chattering of the ideal sign function, continuous and sampled.

Output (``out_dir``): ``index.md`` and ``index.html`` (the same content),
``thesis.json`` (every item with its status and numbers, and the verdict
rows), ``figures/*.png``.

Item status: ``produced`` (drawn from the thesis' stated initial state and
disturbances), ``assumed`` (drawn, but the thesis leaves an input unstated and
we chose it; the note says what), ``not produced`` (with the reason).
``quick`` shortens the sign-function runs and the verdict's fixed-step runs;
every item is still listed and every producible figure drawn.
"""

from __future__ import annotations

import html
import json
import math
import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from twmr import __version__
from twmr.control.design import EtaBelowBoundWarning
from twmr.errors import SimulationDiverged, UsageError
from twmr.report.compare import THESIS_NUMBERS
from twmr.report.document import check_out_dir
from twmr.report.figures import save
from twmr.report.tables import COLUMNS, controller_design
from twmr.sim.continuous import SimResult, scenario_eta_bound, simulate, warn_if_eta_below_scenario_bound
from twmr.sim.disturbances import Disturbances
from twmr.sim.metrics import ControllerMetrics, evaluate
from twmr.sim.plant import EQ_5_1_PARAMS, STATE_NAMES, STATE_UNITS, Params, Plant, linearise, plant
from twmr.sim.scenarios import THESIS_SCENARIOS, Scenario, scenario

PRODUCED = "produced"
ASSUMED = "assumed"
MISSING = "not produced"
STATUSES = (PRODUCED, ASSUMED, MISSING)
_COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")
_DPI = 90
#: ZOH period of the sampled sign-function run: the firmware's default sample time.
SAMPLED_HOLD_S = 0.005


# ---------------------------------------------------------------------------------- the runs ----
@dataclass
class Context:
    """The plant, the output folder and a cache of closed-loop runs keyed by what defines them."""

    plant: Plant
    out_dir: Path
    quick: bool
    runs: dict[tuple[Any, ...], tuple[SimResult, ControllerMetrics]] = field(default_factory=dict)

    def run(
        self,
        scen_name: str,
        controller: str,
        *,
        x0: Sequence[float] | None = None,
        clean: bool = False,
        smoothing: str = "relay",
        duration_s: float | None = None,
        hold_s: float | None = None,
    ) -> tuple[SimResult, ControllerMetrics]:
        """One run (cached): ``clean`` drops the disturbances, ``x0``/``duration_s`` override the scenario's."""
        key = (scen_name, controller, None if x0 is None else tuple(x0), clean, smoothing, duration_s, hold_s)
        if key not in self.runs:
            scen = self.scenario(scen_name, x0=x0, clean=clean, duration_s=duration_s)
            d = controller_design(self.plant, controller, scen.nominal, {"smoothing": smoothing})
            if not clean:
                warn_if_eta_below_scenario_bound(d, scen)
            r = simulate(d, scen, hold_s=hold_s)
            self.runs[key] = (r, evaluate(r))
        return self.runs[key]

    @staticmethod
    def scenario(
        name: str, *, x0: Sequence[float] | None = None, clean: bool = False, duration_s: float | None = None
    ) -> Scenario:
        """The named scenario with the overrides of ``run``."""
        scen = scenario(name)
        if x0 is not None:
            scen = replace(scen, x0=tuple(float(v) for v in x0))
        if clean:
            scen = replace(scen, disturbances=Disturbances())
        if duration_s is not None:
            scen = replace(scen, duration_s=duration_s)
        return scen

    def fig_path(self, number: str) -> str:
        """Relative path of the PNG for a thesis item ('Figure 5.7' -> figures/fig-5-07.png)."""
        m = re.match(r"(Figure|Table) 5\.(\d+)", number)
        stem = f"{'fig' if m and m.group(1) == 'Figure' else 'tab'}-5-{int(m.group(2)):02d}" if m else _slug(number)
        return f"figures/{stem}.png"


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


# ------------------------------------------------------------------------------- the figures ----
Line = tuple[str, SimResult]  # (label, run)


def _panel(ax: Any, lines: Sequence[Line], index: int, *, ref: bool = True) -> None:
    for c, (label, r) in zip(_COLOURS, lines, strict=False):
        ax.plot(r.t, r.x[:, index], color=c, label=label)
    if ref:
        r0 = lines[0][1]
        ax.plot(r0.t, r0.x_ref[:, index], color="0.4", linestyle="--", linewidth=1.0, label="reference")
    ax.set_title(f"{STATE_NAMES[index]} x{index + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{STATE_NAMES[index]} ({STATE_UNITS[index]})")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="x-small")


def _figure(n_panels: int) -> Figure:
    return Figure(figsize=(max(7.5, 4.6 * n_panels), 3.6), layout="constrained")


def _title(fig: Figure, text: str) -> None:
    """A suptitle wrapped to the figure's width (about 13 characters per inch at this size)."""
    fig.suptitle(_wrap(text, int(fig.get_figwidth() * 13)), fontsize="medium")


def states_figure(lines: Sequence[Line], indices: Sequence[int], title: str) -> Figure:
    """One panel per state index, every run of ``lines`` overlaid."""
    fig = _figure(len(indices))
    for k, i in enumerate(indices):
        _panel(fig.add_subplot(1, len(indices), k + 1), lines, i)
    _title(fig, title)
    return fig


def torques_figure(lines: Sequence[Line], title: str) -> Figure:
    """Left and right wheel torques of every run (Figures 5.5, 5.16, 5.19, 5.22, 5.27, 5.31, 5.35, 5.38)."""
    fig = _figure(2)
    for j, wheel in enumerate(("left wheel u1 = C_L", "right wheel u2 = C_R")):
        ax = fig.add_subplot(1, 2, j + 1)
        for c, (label, r) in zip(_COLOURS, lines, strict=False):
            ax.plot(r.t, r.u[:, j], color=c, label=label)
        ax.set_title(wheel)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("torque (N*m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    _title(fig, title)
    return fig


def sliding_figure(lines: Sequence[Line], title: str, delta: float | None = None) -> Figure:
    """s1 and s2 of every sliding-mode run (Figures 5.6, 5.20, 5.32, 5.36, 5.39)."""
    fig = _figure(2)
    for j in range(2):
        ax = fig.add_subplot(1, 2, j + 1)
        for c, (label, r) in zip(_COLOURS, lines, strict=False):
            ax.plot(r.t, r.s[:, j], color=c, label=label)
        if delta is not None:
            for sign in (1, -1):
                ax.axhline(sign * delta, color="0.5", linestyle=":", linewidth=1.0)
        ax.set_title(f"sliding variable s{j + 1}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"s{j + 1}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    _title(fig, title)
    return fig


# --------------------------------------------------------------------------------- the items ----
@dataclass
class Output:
    """What producing one item gave: its figure, numbers (quantity, thesis, ours) and notes."""

    figure: str | None = None
    wide: bool = False
    numbers: list[tuple[str, str, str]] = field(default_factory=list)
    table: tuple[list[str], list[list[str]]] | None = None
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Item:
    """One chapter 5 figure or table: number, caption (as printed), section, how to make it."""

    number: str
    caption: str
    section: str
    make: Callable[[Context, Item], Output] | None = None
    reason: str | None = None
    assumption: str | None = None

    @property
    def status(self) -> str:
        """``produced``, ``assumed`` or ``not produced`` (before running it)."""
        if self.make is None:
            return MISSING
        return ASSUMED if self.assumption else PRODUCED


def _fmt(v: float | None, digits: int = 4) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _converge_s(r: SimResult, index: int, frac: float = 0.02) -> float | None:
    """Time after which |x_i - ref| stays within ``frac`` of its largest value (None: never)."""
    e = np.abs(r.x[:, index] - r.x_ref[:, index])
    band = frac * float(e.max())
    if band == 0.0:
        return 0.0
    out = np.nonzero(e > band)[0]
    if out.size == 0:
        return 0.0
    j = int(out[-1])
    return None if j == len(e) - 1 else float(r.t[j + 1])


def _states_item(
    scen_name: str,
    controllers: Sequence[str],
    indices: Sequence[int],
    *,
    x0: Sequence[float] | None = None,
    clean: bool = False,
    thesis: Sequence[tuple[str, int, str]] = (),
) -> Callable[[Context, Item], Output]:
    """An item drawing ``indices`` of ``scen_name`` for each controller; ``thesis`` = (quantity, state, value)
    compared with our time to converge into 2 % of the largest error of that state."""

    def make(ctx: Context, item: Item) -> Output:
        lines = [(c.upper(), ctx.run(scen_name, c, x0=x0, clean=clean)[0]) for c in controllers]
        title = f"{item.number}: {item.caption} ({scen_name}, {ctx.plant.name})"
        fig = states_figure(lines, indices, title)
        path = save_fig(ctx, fig, item)
        out = Output(figure=path, wide=len(indices) >= 3)
        for quantity, i, value in thesis:
            out.numbers.append((quantity, value, f"{_fmt(_converge_s(lines[0][1], i), 2)} s ({lines[0][0]})"))
        if thesis:
            out.notes.append("our number is the time after which |x - ref| stays within 2 % of its largest value")
        return out

    return make


def _overlay_item(
    scen_name: str, controller: str, indices: Sequence[int], x0s: Sequence[Sequence[float]], *, clean: bool = False
) -> Callable[[Context, Item], Output]:
    """Several initial states on one axes (Figures 5.11-5.13, 5.18)."""

    def make(ctx: Context, item: Item) -> Output:
        lines = [
            ("x(0) = (" + ", ".join(f"{v:g}" for v in x0) + ")", ctx.run(scen_name, controller, x0=x0, clean=clean)[0])
            for x0 in x0s
        ]
        title = f"{item.number}: {item.caption} ({controller.upper()}, {scen_name}, {ctx.plant.name})"
        return Output(figure=save_fig(ctx, states_figure(lines, indices, title), item))

    return make


def _torques_item(scen_name: str, controllers: Sequence[str]) -> Callable[[Context, Item], Output]:
    def make(ctx: Context, item: Item) -> Output:
        lines = [(c.upper(), ctx.run(scen_name, c)[0]) for c in controllers]
        out = Output(figure=save_fig(ctx, torques_figure(lines, f"{item.number}: {item.caption}"), item))
        for c in controllers:  # the thesis prints no numbers for its torque figures: ours only
            out.numbers.append((f"{c.upper()} peak |u|, energy, reversals/s", "-", _effort(ctx.run(scen_name, c)[1])))
        return out

    return make


def _effort(m: ControllerMetrics) -> str:
    peak = max(v.peak_abs for v in m.inputs.values())
    return f"{peak:.3f} N*m, {m.control_energy:.4f} N^2 m^2 s, {m.reversals_per_s:.2f}"


def _sliding_item(scen_name: str, controllers: Sequence[str] = ("oismc",)) -> Callable[[Context, Item], Output]:
    def make(ctx: Context, item: Item) -> Output:
        lines = [(c.upper(), ctx.run(scen_name, c)[0]) for c in controllers]
        delta = lines[0][1].boundary_layer
        fig = sliding_figure(lines, f"{item.number}: {item.caption} ({scen_name})", delta)
        out = Output(figure=save_fig(ctx, fig, item))
        for c in controllers:
            sl = ctx.run(scen_name, c)[1].sliding
            if sl is not None:
                out.numbers.append(
                    (
                        f"{c.upper()} |s(0)|, reaching time, max |s| after",
                        "s(0) = 0, no reaching phase" if c == "oismc" else "-",
                        f"{sl.initial_abs:.4f}, {_fmt(sl.reaching_time_s, 2)} s, {_fmt(sl.max_abs_after_reaching)}",
                    )
                )
        return out

    return make


def _wrap(text: str, width: int = 110) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text.replace("\n", " "), width)) or text


def save_fig(ctx: Context, fig: Figure, item: Item) -> str:
    """Write ``fig`` for ``item`` under ``ctx.out_dir``; returns its path relative to the index."""
    rel = ctx.fig_path(item.number)
    save(fig, ctx.out_dir / rel)
    return rel


def _table_5_1(ctx: Context, item: Item) -> Output:
    rows = []
    thesis = {"mw_kg": "7 kg", "mb_kg": "80 kg", "r_m": "0.2 m", "l_m": "0.3 m", "d_m": "0.6 m", "g_mps2": "9.8 m/s^2"}
    for name, printed in thesis.items():
        rows.append([name, printed, f"{getattr(Params(), name):g}", f"{getattr(EQ_5_1_PARAMS, name):g}"])
    a, b = linearise(Params())
    a5, b5 = linearise(EQ_5_1_PARAMS)
    rows.append(["a21 (eq. 5.1 prints 73.690)", "-", f"{a[1, 0]:.3f}", f"{a5[1, 0]:.3f}"])
    rows.append(["b21 (eq. 5.1 prints -16.991)", "-", f"{b[1, 0]:.3f}", f"{b5[1, 0]:.3f}"])
    out = Output(table=(["parameter", "thesis Table 5.1", "preset table-5.1", "eq. 5.1 robot (fitted)"], rows))
    out.notes.append(
        "H_B, L_rider and J_rider are printed but enter no equation of chapter 3; g = 9.81 as Appendix A1 codes. "
        "Table 5.1 does not give the printed eq. 5.1 (see docs/thesis-check.md, difference 1)."
    )
    return out


def _step_table(state: str) -> Callable[[Context, Item], Output]:
    """Tables 5.2-5.4: the thesis rows beside OISMC, SMC and LQR on case3-matched."""

    def make(ctx: Context, item: Item) -> Output:
        header = ["source", "method", *(h for h, _ in COLUMNS)]
        rows = []
        for method, vals in THESIS_NUMBERS[state].items():
            rows.append(["thesis", method, *(_fmt(vals.get(f)) for _, f in COLUMNS)])
        for c in ("oismc", "smc", "lqr"):
            sm = ctx.run("case3-matched", c)[1].states[state]
            cells = []
            for _, f in COLUMNS:
                v = sm.iae if f == "iae" else (None if sm.step is None else getattr(sm.step, f))
                cells.append(_fmt(v))
            rows.append([f"twmr {ctx.plant.name}", c.upper(), *cells])
        out = Output(table=(header, rows))
        out.notes.append("times in s, overshoot and undershoot in %; '-' = undefined (not settled); SMC is ours")
        return out

    return make


def _fig_5_14(ctx: Context, item: Item) -> Output:
    make = _states_item("case3-matched", ("lqr",), (0, 2, 4), clean=True)
    out = make(ctx, item)
    m = ctx.run("case3-matched", "lqr", clean=True)[1]
    printed = {"tilt": ("0.0891", "1.1848"), "position": ("0.4073", "1.0359"), "yaw": ("0.2471", "1.7914")}
    for state, (err, ts) in printed.items():
        sm = m.states[state]
        st = None if sm.step is None else sm.step.settling_time_s
        out.numbers.append((f"{state}: 'steady state error' (an IAE)", err, _fmt(sm.iae)))
        out.numbers.append((f"{state}: settling time (s)", ts, _fmt(st)))
    out.notes.append(
        "the thesis' yaw 'error' 0.2471 is the IAE of a yaw starting at -0.5, not -0.2 (docs/thesis-check.md, "
        "difference 6)"
    )
    return out


_CASE1_PY = (0.0, 0.0, 0.3, 0.3, -0.5, -0.5)
_CASE1_TP = (0.5, 0.0, 1.0, 0.0, -0.6, 0.0)
_X0_5_15 = (0.0, 0.3, 0.0, 1.0, 0.0, -0.5)
_X0_5_18 = (-0.3, 0.0, -1.0, 0.0, 0.5, 0.0)
_T = (0, 2, 4)
_R = (1, 3, 5)

ITEMS: tuple[Item, ...] = (
    Item("Table 5.1", "TMWR parameter specifications", "5.2.1", _table_5_1),
    Item(
        "Figure 5.1",
        "tilt angle (x_1) response with initial and reference 0",
        "5.4.1",
        _states_item("case1-position-yaw", ("oismc",), (0,), thesis=(("tilt converges after", 0, "about 1.39 s"),)),
    ),
    Item(
        "Figure 5.2",
        "Position (x_3) response with initial 0.3m and reference 0",
        "5.4.1",
        _states_item(
            "case1-position-yaw", ("oismc",), (2,), thesis=(("position reaches 0 in", 2, "less than about 1.2 s"),)
        ),
    ),
    Item(
        "Figure 5.3",
        "yaw angle (x_5) response with initial -0.5 rad and reference 0",
        "5.4.1",
        _states_item("case1-position-yaw", ("oismc",), (4,), thesis=(("yaw converges before", 4, "about 2 s"),)),
    ),
    Item(
        "Figure 5.4",
        "x_1, x_3 and x_5 responses with initial values (0.5, 0, 1, 0, -0.6, 0)",
        "5.4.1",
        _states_item("case1-tilt-position", ("oismc",), _T),
    ),
    Item(
        "Figure 5.5",
        "Responses of the control effort u_1(t) and u_2(t) of ISMC",
        "5.4.1",
        _torques_item("case1-tilt-position", ("oismc",)),
    ),
    Item(
        "Figure 5.6",
        "Sliding functions responses s_1(t) and s_2(t) of ISMC",
        "5.4.1",
        _sliding_item("case1-tilt-position"),
    ),
    Item(
        "Figure 5.7",
        "angular velocity (x_2) response with initial and reference 0 rad",
        "5.4.2",
        _states_item("case1-rates", ("oismc",), (1,)),
    ),
    Item(
        "Figure 5.8",
        "speed (x_4) response with initial x_4 = -0.3 m and reference 0 m",
        "5.4.2",
        _states_item("case1-rates", ("oismc",), (3,)),
    ),
    Item(
        "Figure 5.9",
        "yaw angle rate response for initial x_6 = -0.3 rad with reference 0 rad",
        "5.4.2",
        _states_item("case1-rates", ("oismc",), (5,)),
    ),
    Item(
        "Figure 5.10",
        "x_2, x_4 and x_6 responses with initial values (0.3, 0, -1, 0, 0.4, 0)",
        "5.4.2",
        _states_item("case1-mixed", ("oismc",), _R, thesis=(("rates settle in", 3, "around 1 s"),)),
    ),
    Item(
        "Figure 5.11",
        "tilt angle response with initial x_1 = 0.5 and x_1 = -0.7 rad with reference 0 rad",
        "5.4.3",
        _overlay_item("case1-tilt-large", "oismc", (0,), ((0.5, 0, 0, 0, 0, 0), (-0.7, 0, 0, 0, 0, 0))),
        assumption="the other five states start at 0 (the caption gives x_1(0) only)",
    ),
    Item(
        "Figure 5.12",
        "position response with initial x_3 = 0.5 m and x_3 = -1 m with reference 0 m",
        "5.4.3",
        _overlay_item("case1-tilt-large", "oismc", (2,), ((0, 0, 0.5, 0, 0, 0), (0, 0, -1.0, 0, 0, 0))),
        assumption="the other five states start at 0 (the caption gives x_3(0) only)",
    ),
    Item(
        "Figure 5.13",
        "heading angle with different initial conditions (caption missing in the thesis text)",
        "5.4.3",
        _overlay_item(
            "case1-tilt-large", "oismc", (4,), ((0, 0, 0, 0, -0.5, 0), (0, 0, 0, 0, 0.4, 0), (0, 0, 0, 0, -0.6, 0))
        ),
        assumption="the text names no values: we overlay the yaw initial values the chapter uses elsewhere "
        "(-0.5, 0.4, -0.6 rad), other states 0",
    ),
    Item(
        "Figure 5.14",
        "x_1, x_3 and x_5 LQR controller responses with x(0) = [0.3, 0, 1, 0, -0.2, 0]",
        "5.4.4",
        _fig_5_14,
    ),
    Item(
        "Figure 5.15",
        "x_2, x_4 and x_6 LQR controller angular responses with x(0) = [0, 0.3, 0, 1, 0, -0.5]",
        "5.4.4",
        _states_item(
            "case1-all-states", ("lqr",), _R, x0=_X0_5_15, thesis=(("rates reach equilibrium in", 3, "less than 2 s"),)
        ),
    ),
    Item(
        "Figure 5.16",
        "Controller effort responses for LQR Controller",
        "5.4.4",
        _torques_item("case1-all-states", ("lqr",)),
        assumption="x(0) = [0.3, 0.3, 1, 1, -0.2, -0.5] of the section title (the figure names none)",
    ),
    Item(
        "Figure 5.17",
        "x_1, x_3 and x_5 responses with matched disturbance and x(0) = [0.3 0 0.5 0 -0.2 0]",
        "5.5.1",
        _states_item("case2-matched", ("oismc",), _T),
    ),
    Item(
        "Figure 5.18",
        "x_1, x_3 and x_5 responses with matched disturbance and different initial values",
        "5.5.1",
        _overlay_item("case2-matched", "oismc", _T, ((0.3, 0, 0.5, 0, -0.2, 0), _X0_5_18)),
        assumption="rates 0 with x_1 = -0.3, x_3 = -1, x_5 = 0.5 (the text gives those three), overlaid on Fig 5.17",
    ),
    Item(
        "Figure 5.19",
        "Responses of the control effort u_1(t) and u_2(t) of ISMC with matched disturbance",
        "5.5.1",
        _torques_item("case2-matched", ("oismc",)),
    ),
    Item(
        "Figure 5.20",
        "Sliding functions s_1(t) and s_2(t) of ISMC with matched disturbance",
        "5.5.1",
        _sliding_item("case2-matched"),
    ),
    Item(
        "Figure 5.21",
        "x_1, x_3 and x_5 responses for LQR controller with matched disturbance",
        "5.5.2",
        _states_item("case2-matched", ("lqr",), _T),
    ),
    Item(
        "Figure 5.22",
        "Controller effort responses for LQR controller with matched disturbance",
        "5.5.2",
        _torques_item("case2-matched", ("lqr",)),
    ),
    Item(
        "Figure 5.23",
        "Step information in MATLAB",
        "5.6",
        reason="a screenshot of MATLAB's stepinfo output, not a result: we re-implement stepinfo's definitions "
        "(host/twmr/metrics.py, tested against MATLAB's documented examples) and print the same fields in "
        "Tables 5.2-5.4 below",
    ),
    Item(
        "Figure 5.24",
        "Responses of the tilt angle x_1(t) of ISMC and LQR",
        "5.6.1",
        _states_item("case3-matched", ("oismc", "lqr"), (0,)),
    ),
    Item("Table 5.2", "Tilt angle x1: ISMC and LQR step characteristics", "5.6.1", _step_table("tilt")),
    Item(
        "Figure 5.25",
        "Responses of the position x_3(t) of ISMC and LQR",
        "5.6.1",
        _states_item("case3-matched", ("oismc", "lqr"), (2,)),
    ),
    Item("Table 5.3", "Position x3: ISMC and LQR step characteristics", "5.6.1", _step_table("position")),
    Item(
        "Figure 5.26",
        "Responses of the heading angle x_5(t) of ISMC and LQR",
        "5.6.1",
        _states_item("case3-matched", ("oismc", "lqr"), (4,)),
    ),
    Item("Table 5.4", "Yaw angle x5: ISMC and LQR step characteristics", "5.6.1", _step_table("yaw")),
    Item(
        "Figure 5.27",
        "Responses of the left and right controller effort of ISMC and LQR",
        "5.6.1",
        _torques_item("case3-matched", ("oismc", "lqr")),
    ),
    Item(
        "Figure 5.28",
        "Responses for the tilt angle of ISM and LQR",
        "5.6.2",
        _states_item("case3-unmatched", ("oismc", "lqr"), (0,)),
    ),
    Item(
        "Figure 5.29",
        "Responses for the motion of wheels of ISMC and LQR",
        "5.6.2",
        _states_item("case3-unmatched", ("oismc", "lqr"), (2,)),
    ),
    Item(
        "Figure 5.30",
        "Responses for the yaw angle of ISMC and LQR",
        "5.6.2",
        _states_item("case3-unmatched", ("oismc", "lqr"), (4,)),
    ),
    Item(
        "Figure 5.31",
        "Responses of the control input u_1(t) and u_2(t) of ISMC and LQR",
        "5.6.2",
        _torques_item("case3-unmatched", ("oismc", "lqr")),
    ),
    Item(
        "Figure 5.32",
        "Responses of the Sliding variables of ISMC with unmatched disturbances",
        "5.6.2",
        _sliding_item("case3-unmatched"),
    ),
    Item(
        "Figure 5.33",
        "Responses of the tilt angle x_1(t) of ISMC and LQR",
        "5.6.3",
        _states_item("case3-params", ("oismc", "lqr"), (0,)),
        assumption="the thesis does not print its parameter variation: all parameters ramp to +50 % over 10 s",
    ),
    Item(
        "Figure 5.34",
        "Responses of the position x_3(t) of ISMC and LQR",
        "5.6.3",
        _states_item("case3-params", ("oismc", "lqr"), (2,)),
        assumption="parameter ramp as Figure 5.33",
    ),
    Item(
        "Figure 5.35",
        "Responses of the control input u_1(t) and u_2(t) of ISMC and LQR",
        "5.6.3",
        _torques_item("case3-params", ("oismc", "lqr")),
        assumption="parameter ramp as Figure 5.33",
    ),
    Item(
        "Figure 5.36",
        "Responses of the Sliding variables of ISMC under parametric variations",
        "5.6.3",
        _sliding_item("case3-params"),
        assumption="parameter ramp as Figure 5.33",
    ),
    Item(
        "Figure 5.37",
        "Responses of the State variables under state feedback nominal controller",
        "5.7",
        _states_item("case4-place", ("oismc", "place"), _T),
    ),
    Item(
        "Figure 5.38",
        "Responses of the Controller inputs under state feedback nominal controller",
        "5.7",
        _torques_item("case4-place", ("oismc", "place")),
    ),
    Item(
        "Figure 5.39",
        "Responses of the Sliding variable under state feedback nominal controller",
        "5.7",
        _sliding_item("case4-place"),
    ),
)


# ------------------------------------------------------------------------------- the verdict ----
@dataclass(frozen=True)
class VerdictRow:
    """OISMC, SMC and the nominal law on one scenario, and the verdict on each of the three claims."""

    scenario: str
    nominal: str
    reach_s: dict[str, float | None]
    s0_abs: dict[str, float]
    deviation: dict[str, float | None]
    iae: dict[str, float]
    tv: dict[str, float]
    reversals: dict[str, float]
    eta_bound: float | None
    reaching: str
    robust: str
    chattering: str

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dict."""
        return dict(self.__dict__)


def _iae3(m: ControllerMetrics) -> float:
    return sum(m.states[s].iae for s in ("tilt", "position", "yaw"))


def _deviation(a: SimResult, b: SimResult) -> float:
    """max_t of |tilt| + |position| + |yaw| differences between a disturbed run and its undisturbed twin."""
    n = min(len(a.t), len(b.t))
    return float(np.max(np.sum(np.abs(a.x[:n, _T] - b.x[:n, _T]), axis=1)))


def verdict_row(ctx: Context, name: str) -> VerdictRow:
    """Run the three controllers on ``name`` (and without its disturbances) and judge the three claims."""
    scen = scenario(name)
    laws = ("oismc", "smc", scen.nominal)
    runs = {c: ctx.run(name, c) for c in laws}
    disturbed = bool(getattr(scen.disturbances, "parts", ())) or scen.disturbances.varies_params
    dev: dict[str, float | None] = {}
    for c in laws:
        dev[c] = _deviation(runs[c][0], ctx.run(name, c, clean=True)[0]) if disturbed else None
    slide = {c: runs[c][1].sliding for c in laws}
    reach = {c: (None if sl is None else sl.reaching_time_s) for c, sl in slide.items()}
    s0 = {c: (0.0 if sl is None else sl.initial_abs) for c, sl in slide.items()}
    r_o, r_s = reach["oismc"], reach["smc"]
    so = slide["oismc"]
    after = None if so is None else so.max_abs_after_reaching
    leaves = (
        so is not None
        and so.max_abs_after_reaching is not None
        and so.max_abs_after_reaching > 1.05 * so.boundary_layer
    )
    reaching = (
        f"yes: OISMC |s(0)| = {s0['oismc']:.2g}, reach 0 s; SMC |s(0)| = {s0['smc']:.3f}, "
        + ("never reaches |s| <= delta" if r_s is None else f"reach {r_s:.2f} s")
        + (f"; but the OISMC's |s| later leaves the boundary layer (max {after:.3f} > delta)" if leaves else "")
        if r_o == 0.0 and (r_s is None or r_s > 0)
        else f"no: OISMC reach {_fmt(r_o, 2)} s, SMC {_fmt(r_s, 2)} s"
    )
    if not disturbed:
        robust = "n/a: no uncertainty in this case"
    else:
        do, ds = dev["oismc"], dev["smc"]
        assert do is not None and ds is not None
        word = "yes" if do < ds else "no"
        robust = f"{word}: deviation from the undisturbed run OISMC {do:.4f}, SMC {ds:.4f}, {scen.nominal.upper()} "
        robust += f"{dev[scen.nominal]:.4f}"
    tv = {c: runs[c][1].chattering for c in laws}
    rev = {c: runs[c][1].reversals_per_s for c in laws}
    nom = scen.nominal
    smooth_like_nominal = rev["oismc"] <= rev[nom] + 0.5 and tv["oismc"] <= 1.1 * tv[nom] + 0.05
    chattering = (
        f"{'yes' if smooth_like_nominal else 'no'}: OISMC (relay) TV {tv['oismc']:.2f} N*m, {rev['oismc']:.2f} "
        f"reversals/s against {nom.upper()} {tv[nom]:.2f}, {rev[nom]:.2f}"
    )
    d = controller_design(ctx.plant, "oismc", scen.nominal)
    return VerdictRow(
        scenario=name,
        nominal=nom,
        reach_s=reach,
        s0_abs=s0,
        deviation=dev,
        iae={c: _iae3(runs[c][1]) for c in laws},
        tv=tv,
        reversals=rev,
        eta_bound=scenario_eta_bound(d, scen),
        reaching=reaching,
        robust=robust,
        chattering=chattering,
    )


def sign_chattering(ctx: Context) -> tuple[list[list[str]], str]:
    """OISMC and SMC on case3-matched with relay vs ideal sign, continuous and sampled; table rows and figure."""
    dur = 2.0 if ctx.quick else None
    variants = (  # (label, smoothing, hold, plotted window in s)
        ("relay, continuous (adaptive solver)", "relay", None, (1.0, 1.5)),
        ("sign, continuous (0.2 ms RK4 step)", "sign", None, (1.0, 1.004)),
        (f"sign, sampled (ZOH {SAMPLED_HOLD_S * 1e3:g} ms)", "sign", SAMPLED_HOLD_S, (1.0, 1.05)),
    )
    rows = []
    fig = Figure(figsize=(13.8, 3.6), layout="constrained")
    for k, (label, sm, hold, (w0, w1)) in enumerate(variants):
        ax = fig.add_subplot(1, 3, k + 1)
        for c, law in zip(_COLOURS, ("oismc", "smc"), strict=False):
            r, m = ctx.run("case3-matched", law, smoothing=sm, duration_s=dur, hold_s=hold)
            rows.append(
                [
                    law.upper(),
                    label,
                    f"{m.chattering:.2f}",
                    f"{m.reversals_per_s:.1f}",
                    f"{m.control_energy:.4f}",
                    _fmt(m.states["tilt"].iae),
                ]
            )
            tf, uf = (r.t_fine, r.u_fine) if r.u_fine is not None and r.t_fine is not None else (r.t, r.u)
            win = (tf >= w0 - 1e-9) & (tf <= w1 + 1e-9)
            if r.u_fine is None:
                ax.plot(tf[win], uf[win, 0], color=c, label=f"{law.upper()} C_L")
            else:
                ax.step(tf[win], uf[win, 0], where="post", color=c, label=f"{law.upper()} C_L")
        ax.set_title(f"{label}, {w0:g}-{w1:g} s", fontsize="small")
        ax.locator_params(axis="x", nbins=4)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("torque (N*m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="x-small")
    fig.suptitle("case3-matched, left wheel torque: the relay s/(|s| + delta) against the ideal sign s/|s|")
    rel = "figures/sign-chattering.png"
    save(fig, ctx.out_dir / rel)
    return rows, rel


# ------------------------------------------------------------------------------ the document ----
@dataclass
class Section:
    """One block of the index: a heading, then paragraphs, tables, and a figure beside a numbers table."""

    heading: str
    level: int = 2
    paras: list[str] = field(default_factory=list)
    status: str | None = None
    figure: str | None = None
    wide: bool = False
    numbers: tuple[list[str], list[list[str]]] | None = None
    tables: list[tuple[list[str], list[list[str]]]] = field(default_factory=list)
    anchor: str = ""
    anchor_label: str = ""


_CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;max-width:1280px;margin:2em auto;padding:0 1em;
color:#1b1b1b;line-height:1.45}
h1{border-bottom:2px solid #444;padding-bottom:.2em}h2{border-bottom:1px solid #bbb;margin-top:2em}
h3{margin:1.6em 0 .3em}
table{border-collapse:collapse;margin:.4em 0 1em;font-size:13px}th,td{border:1px solid #ccc;padding:3px 7px;
vertical-align:top}th{background:#f0f0f0;text-align:left}tr:nth-child(even) td{background:#fafafa}
code{background:#f3f3f3;padding:0 3px;border-radius:3px;font-size:90%}pre{background:#f6f6f6;padding:.7em;
overflow-x:auto}
.item{display:flex;gap:1.2em;align-items:flex-start;flex-wrap:wrap}.item .fig{flex:1 1 800px;min-width:0}
.item .fig img{max-width:100%;border:1px solid #ddd}.item .nums{flex:0 1 360px}.item.wide .nums{flex-basis:300px}
.status{display:inline-block;padding:0 .5em;border-radius:3px;font-size:12px;font-weight:bold;margin-left:.4em}
.s-produced{background:#d9f2d9;color:#135213}.s-assumed{background:#fff0c2;color:#6b4f00}
.s-not-produced{background:#f6d5d5;color:#7a1212}
nav{background:#f7f7f7;border:1px solid #ddd;padding:.5em 1em;margin:1em 0;font-size:13px}
nav ul{margin:.3em 0;padding-left:0;list-style:none;columns:5}nav li{break-inside:avoid;margin:1px 0}
nav .status{font-size:10px;margin-left:.2em}
"""


def _inline(text: str) -> str:
    """Escape, then render `code` and **bold**."""
    out = []
    for part in re.split(r"(`[^`]+`)", text):
        if part.startswith("`") and part.endswith("`") and len(part) > 1:
            out.append(f"<code>{html.escape(part[1:-1])}</code>")
        else:
            out.append(re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", html.escape(part, quote=False)))
    return "".join(out)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{_inline(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    cell = lambda c: c.replace("|", "\\|").replace("\n", " ")  # noqa: E731
    return [
        "| " + " | ".join(cell(c) for c in header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(cell(c) for c in r) + " |" for r in rows),
        "",
    ]


def to_markdown(title: str, sections: Sequence[Section]) -> str:
    """The index as Markdown."""
    out = [f"# {title}", ""]
    for s in sections:
        status = f" — *{s.status}*" if s.status else ""
        out += [f"{'#' * s.level} {s.heading}{status}", ""]
        for p in s.paras:
            out += [p, ""]
        if s.figure:
            out += [f"![{s.heading}]({s.figure})", ""]
        if s.numbers:
            out += _md_table(*s.numbers)
        for t in s.tables:
            out += _md_table(*t)
    return "\n".join(out).rstrip() + "\n"


def to_html(title: str, sections: Sequence[Section]) -> str:
    """The index as one HTML page (figures by relative path); each figure beside its numbers."""
    toc = [
        f'<li><a href="#{s.anchor}">{html.escape(s.anchor_label)}</a> '
        f'<span class="status s-{_slug(s.status or "")}">{html.escape(s.status or "")}</span></li>'
        for s in sections
        if s.level == 3 and s.anchor
    ]
    body = [f"<h1>{_inline(title)}</h1>"]
    first_item = True
    for s in sections:
        if s.level == 3 and first_item:
            body.append(f"<nav><strong>Chapter 5 items</strong><ul>{''.join(toc)}</ul></nav>")
            first_item = False
        badge = ""
        if s.status:
            badge = f'<span class="status s-{_slug(s.status)}">{html.escape(s.status)}</span>'
        anchor = f' id="{s.anchor}"' if s.anchor else ""
        body.append(f"<h{s.level}{anchor}>{_inline(s.heading)}{badge}</h{s.level}>")
        body += [f"<p>{_inline(p)}</p>" for p in s.paras]
        if s.figure or s.numbers:
            fig = (
                f'<div class="fig"><a href="{html.escape(s.figure)}"><img src="{html.escape(s.figure)}" '
                f'alt="{html.escape(s.heading)}"></a></div>'
                if s.figure
                else ""
            )
            nums = f'<div class="nums">{_html_table(*s.numbers)}</div>' if s.numbers else ""
            body.append(f'<div class="item{" wide" if s.wide else ""}">{fig}{nums}</div>')
        body += [_html_table(*t) for t in s.tables]
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>" + "".join(body) + "</body></html>\n"
    )


# ------------------------------------------------------------------------------------- build ----
@dataclass(frozen=True)
class ThesisResult:
    """Paths written and the per-item statuses."""

    files: dict[str, str]
    statuses: dict[str, str]
    verdict: list[VerdictRow]


def build(out_dir: Path, *, plant_preset: str = "thesis-eq-5.1", quick: bool = False) -> ThesisResult:
    """Regenerate chapter 5 into ``out_dir`` (see the module docstring)."""
    check_out_dir(out_dir)
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    ctx = Context(plant(plant_preset), out_dir, quick)
    sections: list[Section] = []
    items_json: list[dict[str, object]] = []
    statuses: dict[str, str] = {}
    sections.append(
        Section(
            "About this page",
            paras=[
                f"Every figure and table of thesis chapter 5, regenerated by `twmr thesis --out {out_dir}"
                + (" --quick" if quick else "")
                + f"` (twmr {__version__}) on plant preset `{ctx.plant.name}` ({ctx.plant.description}). "
                "Each item gives the thesis' number and caption (as printed), its status, our figure, and the "
                "thesis' numbers beside ours where it prints any.",
                "Status: **produced** = from the thesis' stated inputs; **assumed** = the thesis leaves an input "
                "unstated and the note says what we chose; **not produced** = with the reason.",
                "OISMC: eta 0.2, k 3, delta 0.005, relay smoothing s/(|s| + delta), G = pinv(B), LQR with the "
                "eq. 5.3 weights (case 4: pole placement). SMC: our conventional sliding mode controller of "
                "eq. 4.6-4.8 (state surface G = (KB)^-1 K, same eta, k, delta), which the thesis does not "
                "simulate. Details and every mismatch with the thesis: docs/thesis-check.md.",
                "Source: L. F. Namera, 'Integral Sliding Mode Control for Self-balancing of a Two-Wheeled Mobile "
                "Robot with Uncertainties', MSc thesis, Adama Science and Technology University, 2023, chapter 5 "
                "(the text edition carries no page numbers: items are cited by number and section).",
            ],
        )
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EtaBelowBoundWarning)
        for item in ITEMS:
            anchor = _slug(item.number)
            status = item.status
            paras = [f"Thesis section {item.section}."]
            if item.assumption:
                paras.append(f"Assumption: {item.assumption}.")
            out = Output()
            if item.make is None:
                paras.append(f"Not produced: {item.reason}.")
            else:
                try:
                    out = item.make(ctx, item)
                except SimulationDiverged as exc:
                    status = MISSING
                    paras.append(f"Not produced: the simulation failed ({exc}).")
            paras += [f"Note: {n}." if not n.endswith(".") else f"Note: {n}" for n in out.notes]
            numbers = (
                (["quantity", "thesis", f"twmr ({ctx.plant.name})"], [list(r) for r in out.numbers])
                if out.numbers
                else None
            )
            sections.append(
                Section(
                    f"{item.number}: {item.caption}",
                    level=3,
                    paras=paras,
                    status=status,
                    figure=out.figure,
                    wide=out.wide,
                    numbers=numbers,
                    tables=[] if out.table is None else [(out.table[0], out.table[1])],
                    anchor=anchor,
                    anchor_label=item.number,
                )
            )
            statuses[item.number] = status
            items_json.append(
                {
                    "number": item.number,
                    "caption": item.caption,
                    "section": item.section,
                    "status": status,
                    "figure": out.figure,
                    "assumption": item.assumption,
                    "reason": item.reason,
                    "numbers": [{"quantity": q, "thesis": t, "twmr": o} for q, t, o in out.numbers],
                }
            )
        verdict = [verdict_row(ctx, n) for n in THESIS_SCENARIOS]
        sign_rows, sign_fig = sign_chattering(ctx)
    sections.append(
        Section(
            "Beyond the thesis: the three claims it could not test",
            paras=[
                "The thesis claims that the integral surface **eliminates the reaching phase**, that the OISMC is "
                "**more robust than conventional SMC**, and that the relay smoothing **avoids chattering**, "
                "without simulating a conventional SMC. The table runs OISMC, SMC and the scenario's nominal law "
                "on every thesis scenario. Reaching phase: the first time |s| <= delta. Robustness: the largest "
                "|tilt| + |position| + |yaw| difference between the disturbed run and the same controller's "
                "undisturbed run (0 = perfectly invariant). Chattering: yes when the relay OISMC's torque "
                "reverses no more often, and varies no more (10 %), than the nominal linear law's.",
                "Made by `twmr thesis --out DIR` (this page); each row is also "
                "`twmr simulate SCENARIO --controller oismc smc NOMINAL --json`.",
            ],
            tables=[
                (
                    ["scenario", "reaching phase eliminated?", "more robust than SMC?", "chattering avoided?"],
                    [[v.scenario, v.reaching, v.robust, v.chattering] for v in verdict],
                ),
                (
                    ["scenario", "eq. 4.45 bound (own disturbances)", "IAE3 OISMC", "IAE3 SMC", "IAE3 nominal"],
                    [
                        [
                            v.scenario,
                            "-"
                            if v.eta_bound is None
                            else f"{v.eta_bound:.4f}" + (" > eta!" if v.eta_bound > 0.2 else ""),
                            f"{v.iae['oismc']:.4f}",
                            f"{v.iae['smc']:.4f}",
                            f"{v.iae[v.nominal]:.4f}",
                        ]
                        for v in verdict
                    ],
                ),
            ],
        )
    )
    sections.append(
        Section(
            "Beyond the thesis: the chattering the smoothing avoids",
            paras=[
                "The ideal sign function s/|s| (eq. 4.36) against the thesis' relay s/(|s| + delta) (eq. 4.37) on "
                "case3-matched"
                + (" (first 2 s: --quick)" if quick else "")
                + ": continuous (fixed RK4 step 0.2 ms, the control held over each step) and sampled (held "
                f"{SAMPLED_HOLD_S * 1e3:g} ms, as on the firmware). TV = total variation of both torques (N*m), "
                "reversals per second of the larger wheel, at the integrator step. "
                "`twmr simulate case3-matched --controller oismc smc --smoothing sign [--sample 0.005]`."
            ],
            figure=sign_fig,
            tables=[(["controller", "switching", "TV (N*m)", "reversals/s", "energy", "IAE tilt"], sign_rows)],
        )
    )
    eta_warnings = sorted({str(w.message) for w in caught if issubclass(w.category, EtaBelowBoundWarning)})
    if eta_warnings:
        sections.append(Section("Warnings raised while regenerating", paras=eta_warnings))
    title = "Thesis chapter 5, regenerated"
    files = {
        "markdown": str(out_dir / "index.md"),
        "html": str(out_dir / "index.html"),
        "json": str(out_dir / "thesis.json"),
    }
    try:
        (out_dir / "index.md").write_text(to_markdown(title, sections))
        (out_dir / "index.html").write_text(to_html(title, sections))
        doc = {
            "twmr_version": __version__,
            "plant": ctx.plant.name,
            "quick": quick,
            "items": items_json,
            "verdict": [v.to_dict() for v in verdict],
            "sign_chattering": sign_rows,
        }
        (out_dir / "thesis.json").write_text(json.dumps(doc, indent=1))
    except OSError as exc:
        raise UsageError(f"cannot write the thesis index into {str(out_dir)!r}: {exc.strerror or exc}") from None
    return ThesisResult(files, statuses, verdict)
