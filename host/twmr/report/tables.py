"""Several controllers on one scenario, tabulated in the layout of thesis Tables 5.2-5.4.

``compare`` designs each controller for the plant, simulates the scenario
and computes its metrics; ``text_tables`` prints them as the thesis does
(rows = controllers; columns rise time, settling time, overshoot, transient
time, peak time, peak, undershoot, IAE; one table each for tilt, position
and yaw) plus an effort table; ``to_json`` is the machine-readable form.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from twmr import __version__
from twmr.control.design import OismcDesign, design
from twmr.sim.continuous import SimResult, simulate
from twmr.sim.metrics import ControllerMetrics, StateMetrics, evaluate
from twmr.sim.plant import STATE_NAMES, Plant
from twmr.sim.scenarios import Scenario

#: Controllers a comparison can run: OISMC over a nominal law, or a nominal law alone.
CONTROLLERS: dict[str, str] = {
    "oismc": "optimal integral sliding mode control, eq. 4.37, over the nominal state feedback",
    "smc": "conventional SMC, eq. 4.6-4.8, on the state surface s = (KB)^-1 K (x - x_ref) (reaching phase)",
    "lqr": "LQR state feedback alone (eq. 5.3 weights unless --q/--r)",
    "place": "pole-placement state feedback alone (case 4 poles)",
}

#: The tabulated outputs: (state name, heading, thesis table).
THESIS_TABLES = (
    ("tilt", "Tilt angle x1", "Table 5.2"),
    ("position", "Position x3", "Table 5.3"),
    ("yaw", "Yaw (heading) angle x5", "Table 5.4"),
)
#: Column headings and the StepInfo / StateMetrics field behind each (thesis column order).
COLUMNS = (
    ("Rise time", "rise_time_s"),
    ("Settling time", "settling_time_s"),
    ("Overshoot", "overshoot_pct"),
    ("Transient time", "transient_time_s"),
    ("Peak time", "peak_time_s"),
    ("Peak", "peak"),
    ("Undershoot", "undershoot_pct"),
    ("IAE", "iae"),
)

STEP_CONVERSION = (
    "step view (thesis Appendix A2): y = sign(ref - x0) * (x - x0), from 0 to yfinal = |ref - x0|; "
    "stepinfo(y, t, yfinal, 0) with MATLAB's 2 % settling band and 10-90 % rise time; "
    "IAE = integral |x - x_ref| dt over the run"
)


@dataclass(frozen=True)
class Run:
    """One controller's design, trajectory and metrics."""

    name: str
    design: OismcDesign
    result: SimResult
    metrics: ControllerMetrics


@dataclass(frozen=True)
class Comparison:
    """Every controller run on one scenario and plant."""

    scenario: Scenario
    plant: Plant
    runs: tuple[Run, ...]


def controller_design(
    pl: Plant, controller: str, nominal: str, design_kwargs: dict[str, Any] | None = None
) -> OismcDesign:
    """The design for ``controller`` (a key of ``CONTROLLERS``) on ``pl``."""
    kw = dict(design_kwargs or {})
    if controller == "oismc":
        return design(pl, nominal=nominal, sliding=True, **kw)  # type: ignore[arg-type]
    if controller == "smc":
        return design(pl, nominal=nominal, sliding=True, surface="state", **kw)  # type: ignore[arg-type]
    # A nominal law alone: the sliding settings are irrelevant, so no eta warning either.
    return design(pl, nominal=controller, sliding=False, **kw)  # type: ignore[arg-type]


def compare(
    scen: Scenario,
    pl: Plant,
    controllers: Sequence[str],
    *,
    nominal: str | None = None,
    design_kwargs: dict[str, Any] | None = None,
    dt_out_s: float = 0.01,
    sim_kwargs: dict[str, Any] | None = None,
) -> Comparison:
    """Design, simulate and evaluate each of ``controllers`` on ``scen`` (OISMC over ``nominal``,
    default the scenario's); ``sim_kwargs`` go to ``twmr.sim.continuous.simulate`` (integrator, step, hold)."""
    nom = nominal or scen.nominal
    runs = []
    for c in dict.fromkeys(controllers):
        d = controller_design(pl, c, nom, design_kwargs)
        r = simulate(d, scen, dt_out_s=dt_out_s, **(sim_kwargs or {}))
        runs.append(Run(c, d, r, evaluate(r)))
    return Comparison(scen, pl, tuple(runs))


def cell(sm: StateMetrics, field: str) -> float | None:
    """The value of one table cell (``None`` if undefined)."""
    if field == "iae":
        return sm.iae
    if sm.step is None:
        return None
    value = getattr(sm.step, field)
    return None if value is None else float(value)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f}"


def text_tables(cmp: Comparison) -> str:
    """The thesis-layout tables (one per output), an effort table and footnotes for undefined cells."""
    names = [r.name.upper() for r in cmp.runs]
    w0 = max(7, *(len(n) for n in names))
    widths = [max(len(h), 9) for h, _ in COLUMNS]
    lines: list[str] = []
    notes: list[str] = []
    for state, heading, table in THESIS_TABLES:
        unit = cmp.runs[0].metrics.states[state].unit
        lines.append(f"{heading} ({unit}), layout of thesis {table}")
        lines.append(
            "  ".join([f"{'Methods':<{w0}}", *(f"{h:>{w}}" for (h, _), w in zip(COLUMNS, widths, strict=True))])
        )
        for run, name in zip(cmp.runs, names, strict=True):
            sm = run.metrics.states[state]
            row = [f"{name:<{w0}}"] + [f"{_fmt(cell(sm, f)):>{w}}" for (_, f), w in zip(COLUMNS, widths, strict=True)]
            lines.append("  ".join(row))
            if sm.step is None:
                notes.append(f"{name} {state}: {sm.step_reason}")
            else:
                notes.extend(f"{name} {state}: {n}" for n in sm.step.notes)
        lines.append("")
    eff = ("Control energy", "Chattering TV(u)", "reversals/s", "max|C_L|", "max|C_R|", "reach (s)", "max|s| after")
    ew = [max(len(h), 9) for h in eff]
    lines.append(
        "Effort and sliding: energy = integral(C_L^2 + C_R^2) dt (N^2 m^2 s), chattering = total variation of u "
        "(N m) and torque reversals per second (larger wheel); reach = first time |s| <= delta, "
        "max|s| after = largest |s| from then on"
    )
    lines.append("  ".join([f"{'Methods':<{w0}}", *(f"{h:>{w}}" for h, w in zip(eff, ew, strict=True))]))
    for run, name in zip(cmp.runs, names, strict=True):
        m = run.metrics
        sl = m.sliding
        vals = (
            m.control_energy,
            m.chattering,
            m.reversals_per_s,
            m.inputs["torque_left"].peak_abs,
            m.inputs["torque_right"].peak_abs,
            None if sl is None else sl.reaching_time_s,
            None if sl is None else sl.max_abs_after_reaching,
        )
        lines.append("  ".join([f"{name:<{w0}}", *(f"{_fmt(v):>{w}}" for v, w in zip(vals, ew, strict=True))]))
        if sl is not None and sl.reaching_time_s is None:
            notes.append(f"{name}: |s| never entered the boundary layer |s| <= {sl.boundary_layer:g}")
    lines.append("")
    lines.append("times in s, overshoot and undershoot in % of the step, peak in the state's unit; '-' = undefined")
    lines.append(STEP_CONVERSION)
    lines.extend(f"note: {n}" for n in notes)
    return "\n".join(lines)


def header(cmp: Comparison) -> str:
    """Lines naming the scenario, the plant preset and each controller's settings."""
    s = cmp.scenario
    x0 = ", ".join(f"{v:g}" for v in s.x0)
    out = [
        f"scenario: {s.name} - {s.summary} [{s.source}]",
        f"plant preset: {cmp.plant.name} ({cmp.plant.description})",
        f"x(0) = [{x0}] ({', '.join(STATE_NAMES)}), {s.duration_s:g} s; disturbances: {s.disturbances.describe()}; "
        f"setpoints: {s.setpoints.describe()}",
    ]
    for run in cmp.runs:
        d = run.design
        if d.sliding:
            surf = "integral surface eq. 4.33" if d.surface == "integral" else "state surface s = (KB)^-1 K (x - x_ref)"
            out.append(
                f"{run.name.upper()}: {surf}, nominal {d.nominal}, eta {d.eta:g} (eq. 4.45 bound {d.eta_bound:.4g}), "
                f"k {d.k_s:g}, delta {d.delta:g}, smoothing {d.smoothing}"
                + ("" if d.torque_limit_nm is None else f", torque limit {d.torque_limit_nm:g} N*m")
            )
        else:
            out.append(
                f"{run.name.upper()}: {d.nominal} state feedback alone"
                + ("" if d.torque_limit_nm is None else f", torque limit {d.torque_limit_nm:g} N*m")
            )
    return "\n".join(out)


def to_json(cmp: Comparison, files: dict[str, object] | None = None) -> dict[str, object]:
    """One JSON object: version, scenario, plant, controller settings and metrics per controller (stable keys)."""
    return {
        "twmr_version": __version__,
        "scenario": cmp.scenario.to_dict(),
        "plant": cmp.plant.to_dict(),
        "controllers": {r.name: r.design.to_dict() for r in cmp.runs},
        "metrics": {r.name: r.metrics.to_dict() for r in cmp.runs},
        "step_conversion": STEP_CONVERSION,
        "files": files or {},
    }


def with_overrides(scen: Scenario, *, duration_s: float | None = None, x0: tuple[float, ...] | None = None) -> Scenario:
    """``scen`` with a different duration and/or initial state."""
    changes: dict[str, Any] = {}
    if duration_s is not None:
        changes["duration_s"] = duration_s
    if x0 is not None:
        changes["x0"] = tuple(x0)
    return replace(scen, **changes) if changes else scen
