"""``twmr simulate``: run a thesis scenario in continuous time with several controllers and compare them."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from twmr.commands._common import (
    MAX_DURATION_S,
    MAX_SAMPLES,
    add_design_options,
    add_plant_options,
    atomic_output,
    build_plant,
    check_output_file,
    design_kwargs,
    parse_float,
    parse_vector,
    print_written,
)
from twmr.errors import UsageError
from twmr.report.tables import CONTROLLERS, Comparison, compare, header, text_tables, to_json, with_overrides
from twmr.sim.continuous import FIXED_STEP_S, warn_if_eta_below_scenario_bound
from twmr.sim.scenarios import SCENARIOS, scenario

_DESCRIPTION = """\
Simulate a named scenario (see 'twmr scenarios') in closed loop with each
controller (scipy solve_ivp, the sliding-surface integral in the ODE state,
output every --dt s; fixed-step RK4 with --integrator fixed, which
--smoothing sign selects because the ideal switch stalls an adaptive
solver; --sample S holds the control for S seconds, as a sampled
controller does), then print per controller the thesis metrics in the
layout of Tables 5.2-5.4: rise time, settling time, overshoot, transient
time, peak time, peak, undershoot and IAE for tilt, position and yaw, plus
control energy, chattering (torque total variation, reversals per second)
and the reaching phase (first time |s| <= delta, max |s| after). 'smc' is
the conventional sliding mode controller of eq. 4.6-4.8 the thesis argues
against (see docs/thesis-check.md); compare it with 'oismc' to see the
reaching phase the integral surface removes.

Metrics follow MATLAB stepinfo (2 % settling band, 10-90 % rise time) on the
step view of thesis Appendix A2: each regulation response x(t) from x(0)
to the reference becomes y = sign(ref - x0) (x - x0), a step from 0 to
|ref - x0|. IAE integrates |x - x_ref| over the whole run.
"""

_EPILOG = (
    """\
controllers:
"""
    + "\n".join(f"  {k:<6} {v}" for k, v in CONTROLLERS.items())
    + """

files:
  --plot FILE.png  one figure: tilt, position, yaw of every controller overlaid (like Figures
                   5.24-5.26), their rates (Figs 5.7-5.10, 5.15), wheel torques and sliding
                   variables (.png, .pdf or .svg). With --x0 given several times, one figure
                   of every initial state overlaid per controller (Figs 5.11-5.13, 5.18)
  --csv FILE.csv   tidy CSV (one row per sample: t, 6 states, 2 torques, s1, s2, references).
                   With one controller it is FILE.csv itself; with several, one file each,
                   named FILE-<controller>.csv (e.g. out/run-oismc.csv, out/run-lqr.csv)

examples:
  twmr simulate case3-matched --plant thesis-eq-5.1 --controller oismc lqr
  twmr simulate case3-matched --plant table-5.1 --json --plot out/case3.png --csv out/case3.csv
  twmr simulate case1-tilt-large --torque-limit 5      # the robot falls: exit 3
  twmr simulate case3-matched --controller oismc smc lqr --json   # reaching time, chattering
  twmr simulate case3-matched --controller oismc smc --smoothing sign --sample 0.005
  twmr simulate case2-matched --x0=0.3,0,0.5,0,-0.2,0 --x0=-0.3,0,-1,0,0.5,0 --plot out/fig5-18.png

defaults: the plant 'thesis-eq-5.1' and the thesis gains, continuous (the thesis' own runs);
'hil' and 'compare' run design/default.toml instead (the 'table-5.1' robot, discrete at 5 ms):
'twmr design --design design/default.toml' shows it, '--plant table-5.1' simulates that robot.
"""
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="run a scenario with several controllers; thesis-style metric tables, plots, CSV",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name: " + ", ".join(SCENARIOS))
    add_plant_options(p)
    p.add_argument(
        "--controller",
        nargs="+",
        default=None,
        metavar="NAME",
        help="controllers to compare, in table order: "
        + ", ".join(CONTROLLERS)
        + " (default: oismc and the scenario's nominal law, e.g. 'oismc lqr')",
    )
    p.add_argument("--duration", default=None, metavar="S", help="simulated time in s (default: the scenario's)")
    p.add_argument(
        "--x0",
        action="append",
        default=None,
        metavar="X1,...,X6",
        help="initial state tilt,tilt_rate,position,velocity,yaw,yaw_rate (rad, rad/s, m, m/s, rad, rad/s) "
        "instead of the scenario's; repeat it to overlay several initial states in --plot (tables and "
        "--json then describe the first)",
    )
    p.add_argument("--dt", default="0.01", metavar="S", help="output grid step in s (default %(default)s)")
    p.add_argument(
        "--integrator",
        choices=("auto", "adaptive", "fixed"),
        default="auto",
        help="adaptive solve_ivp or fixed-step RK4; auto = fixed for --smoothing sign or --sample, else adaptive",
    )
    p.add_argument(
        "--step",
        default=None,
        metavar="S",
        help="fixed RK4 step in s (default 0.0002, at most --dt)",
    )
    p.add_argument(
        "--sample",
        default=None,
        metavar="S",
        help="hold the control for S seconds (zero-order hold, a sampled controller; fixed-step only)",
    )
    add_design_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="write the overlay figure (see below)")
    p.add_argument("--csv", default=None, metavar="FILE.csv", help="write the tidy CSV (see below)")
    p.set_defaults(func=run)


def csv_paths(path: Path, controllers: list[str]) -> dict[str, Path]:
    """Where each controller's CSV goes: ``path`` itself for one, ``<stem>-<controller><suffix>`` for several."""
    if len(controllers) == 1:
        return {controllers[0]: path}
    suffix = path.suffix or ".csv"
    return {c: path.with_name(f"{path.stem}-{c}{suffix}") for c in controllers}


def _controllers(args: argparse.Namespace, nominal: str) -> list[str]:
    names = list(dict.fromkeys(args.controller or ["oismc", nominal]))
    for n in names:
        if n not in CONTROLLERS:
            raise UsageError(f"unknown controller {n!r}; known: {', '.join(CONTROLLERS)}")
    return names


def _write_csvs(cmp: Comparison, path: Path) -> list[str]:
    paths = csv_paths(path, [r.name for r in cmp.runs])
    written = []
    for run in cmp.runs:
        target = paths[run.name]
        try:
            with atomic_output(target) as tmp:
                run.result.write_csv(tmp)
        except OSError as exc:
            raise UsageError(f"cannot write CSV {str(target)!r}: {exc.strerror or exc}") from None
        written.append(str(target))
    return written


def _sim_kwargs(args: argparse.Namespace, dt: float) -> dict[str, object]:
    """Integrator keywords of ``twmr.sim.continuous.simulate`` from --integrator, --step, --sample."""
    out: dict[str, object] = {}
    if args.integrator != "auto":
        out["method"] = args.integrator
    step = min(FIXED_STEP_S, dt)
    if args.step is not None:
        step = parse_float("--step", args.step, positive=True)
        if step > dt:
            raise UsageError(f"--step {step:g} s is larger than the output grid --dt {dt:g} s")
    out["step_s"] = step
    if args.sample is not None:
        if args.integrator == "adaptive":
            raise UsageError("--sample holds the control between samples: it needs --integrator fixed (or auto)")
        hold = parse_float("--sample", args.sample, positive=True)
        if hold < step:
            raise UsageError(f"--sample {args.sample} s is shorter than the integrator step {step:g} s")
        out["hold_s"] = hold
    return out


def run(args: argparse.Namespace) -> int:
    scen = scenario(args.scenario)
    duration = None if args.duration is None else parse_float("--duration", args.duration, positive=True)
    if duration is not None and duration > MAX_DURATION_S:
        raise UsageError(f"--duration {duration:g} s is more than {MAX_DURATION_S:g} s; split the run")
    x0s = [parse_vector("--x0", text, 6) for text in args.x0 or []]
    for v in x0s:
        if abs(v[0]) >= math.pi / 2:
            raise UsageError(f"--x0: initial tilt {v[0]:g} rad is beyond pi/2: the robot starts fallen")
    x0 = x0s[0] if x0s else None
    dt = parse_float("--dt", args.dt, positive=True)
    sim_kwargs = _sim_kwargs(args, dt)
    scen = with_overrides(scen, duration_s=duration, x0=x0)
    if dt > scen.duration_s / 2:
        raise UsageError(f"--dt {dt:g} s is too coarse for a {scen.duration_s:g} s run")
    if scen.duration_s / dt > MAX_SAMPLES:
        raise UsageError(
            f"--dt {dt:g} s gives {scen.duration_s / dt:.3g} samples over {scen.duration_s:g} s; at most {MAX_SAMPLES}"
        )
    nominal = args.nominal or scen.nominal
    controllers = _controllers(args, nominal)
    plot = None if args.plot is None else Path(args.plot)
    csv = None if args.csv is None else Path(args.csv)
    if plot is not None:
        from twmr.report.figures import FORMATS

        check_output_file("--plot", plot, FORMATS)
    if csv is not None:
        check_output_file("--csv", csv, (".csv",))
    pl = build_plant(args)
    kwargs = design_kwargs(args)
    cmp = compare(scen, pl, controllers, nominal=nominal, design_kwargs=kwargs, dt_out_s=dt, sim_kwargs=sim_kwargs)
    for r in cmp.runs:
        warn_if_eta_below_scenario_bound(r.design, scen)
    files: dict[str, object] = {"plot": None, "csv": []}
    if plot is not None:
        from twmr.report.figures import (  # matplotlib loads only when a plot is asked for
            save_comparison,
            save_initial_states,
        )

        if len(x0s) > 1:
            extra = [
                compare(
                    with_overrides(scen, x0=v),
                    pl,
                    controllers,
                    nominal=nominal,
                    design_kwargs=kwargs,
                    dt_out_s=dt,
                    sim_kwargs=sim_kwargs,
                )
                for v in x0s[1:]
            ]
            with atomic_output(plot) as tmp:
                save_initial_states([cmp, *extra], tmp)
        else:
            with atomic_output(plot) as tmp:
                save_comparison([r.result for r in cmp.runs], tmp)
        files["plot"] = str(plot)
    if csv is not None:
        files["csv"] = _write_csvs(cmp, csv)
    if args.json:
        print(json.dumps(to_json(cmp, files), indent=2))
        return 0
    print(header(cmp))
    print()
    print(text_tables(cmp))
    print_written([files["plot"], *files["csv"]])  # type: ignore[list-item,misc]
    return 0
