"""``twmr design``: design the OISMC (LQR or pole-placement nominal) for a plant preset and print it."""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from twmr.commands._common import add_design_options, add_plant_options, build_plant, design_kwargs, make_design
from twmr.control.design import SMOOTHINGS, OismcDesign
from twmr.control.designfile import DesignFile, load_design
from twmr.errors import UsageError
from twmr.fixedpoint.formats import fixed_point_design
from twmr.sim.plant import STATE_NAMES

_DESCRIPTION = """\
Design the thesis controller for a plant preset and print the design model
(A, B), the nominal gain K (u_e = -K x), the sliding-surface matrix
G = pinv(B) (eq. 4.34), the closed-loop eigenvalues of A - B K, and the
switching gain eta beside its eq. 4.45 lower bound
|G B D| |xi| + |G E| |f_u| + rho for the declared disturbance bounds.

With the defaults (plant 'thesis-eq-5.1', eq. 5.3 weights) K reproduces
eq. 5.4: row 1 = -12.803 -1.308 2.236 1.215 1.118 0.558 (the thesis prints
1.125 for 1.215, a transposition).
"""

_EPILOG = """\
examples:
  twmr design                                   # eq. 5.1 plant, eq. 5.4 gain
  twmr design --plant table-5.1 --eta auto      # physical plant, eta from eq. 4.45
  twmr design --nominal place --json            # case 4 pole placement, machine-readable
  twmr design --design design/default.toml      # what the firmware runs: K at Ts, formats, both eta bounds

defaults: the plant 'thesis-eq-5.1' (the printed matrices, so that K reproduces eq. 5.4) and the
thesis gains, continuous. 'hil', 'compare', 'codegen' and the firmware run design/default.toml
instead: the 'table-5.1' robot, discrete at 5 ms. '--design design/default.toml' shows that one.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "design",
        help="design the OISMC for a plant preset: A, B, K, G, eigenvalues, eta bound",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_plant_options(p)
    add_design_options(p)
    p.add_argument(
        "--design",
        type=Path,
        metavar="FILE.toml",
        help="show what the firmware runs for this design file (e.g. design/default.toml): the discrete gains "
        "at its Ts, the fixed-point formats, the eq. 4.45 bound and the sampled limit on eta. The file fixes "
        "the plant and the gains: the options above are then refused",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)
    p.set_defaults(parser_defaults={a.dest: a.default for a in p._actions
                                    if a.dest not in ("help", "design", "json") and a.option_strings})  # fmt: skip


def eigen_list(values: np.ndarray) -> list[dict[str, float]]:
    """Eigenvalues as JSON-friendly ``{"re", "im"}`` pairs, sorted by real then imaginary part."""
    return [{"re": float(v.real), "im": float(v.imag)} for v in sorted(values, key=lambda v: (v.real, v.imag))]


def design_report(d: OismcDesign) -> dict[str, object]:
    """The JSON object printed by ``twmr design --json`` (stable keys)."""
    return {
        "plant": d.plant.to_dict(),
        "controller": d.to_dict(),
        "closed_loop_eigenvalues": eigen_list(d.closed_loop_eigenvalues()),
        "eta_bound": {
            "equation": "4.45",
            "bound": d.eta_bound,
            "matched": d.bounds.matched,
            "unmatched": d.bounds.unmatched,
            "rho": d.bounds.rho,
            "eta_satisfies_bound": d.eta >= d.eta_bound,
        },
    }


def _matrix(name: str, m: np.ndarray) -> str:
    rows = [" ".join(f"{v:10.4f}" for v in row) for row in np.atleast_2d(m)]
    pad = " " * (len(name) + 3)
    return "\n".join((f"{name} = " if i == 0 else pad) + r for i, r in enumerate(rows))


def _format_eig(v: complex) -> str:
    if abs(v.imag) < 1e-12:
        return f"{v.real:.4f}"
    return f"{v.real:.4f}{v.imag:+.4f}j"


def _explicit_options(args: argparse.Namespace, parser_defaults: dict[str, object]) -> list[str]:
    return [f"--{k.replace('_', '-')}" for k, v in parser_defaults.items() if getattr(args, k, v) != v]


def firmware_report(df: DesignFile) -> dict[str, object]:
    """What ``twmr design --design F.toml --json`` prints: the design as the firmware runs it."""
    fpd = fixed_point_design(df)
    dd = fpd.dd
    limit = dd.sampled_eta_limit()
    cont = dd.cont
    return {
        "design_file": df.source,
        "sha256": df.sha256(),
        "plant": cont.plant.to_dict(),
        "ts_s": dd.ts_s,
        "nominal": cont.nominal,
        "method": dd.method,
        "lqr_weights": dd.lqr_weights,
        "K_discrete": dd.k.tolist(),
        "G": dd.g.tolist(),
        "discrete_closed_loop_eigenvalues": eigen_list(dd.closed_loop_eigenvalues()),
        "spectral_radius": dd.spectral_radius(),
        "sliding": {"eta": cont.eta, "k": cont.k_s, "delta": cont.delta, "smoothing": cont.smoothing},
        "torque_limit_nm": cont.torque_limit_nm,
        "eta_bounds": {
            "continuous_eq_4_45": cont.eta_bound,
            "declared": {"matched": cont.bounds.matched, "unmatched": cont.bounds.unmatched, "rho": cont.bounds.rho},
            "sampled_limit": limit,
            "sampled_limit_rule": "eta < delta (2 / Ts - k): beyond it the sampled relay overshoots s = 0 and chatters",
            "eta_satisfies_eq_4_45": cont.eta >= cont.eta_bound,
            "eta_below_sampled_limit": cont.eta < limit,
        },
        "fixed_point": fpd.to_dict(),
    }


def _run_design_file(args: argparse.Namespace, parser_defaults: dict[str, object]) -> int:
    given = _explicit_options(args, parser_defaults)
    if given:
        raise UsageError(f"--design {args.design} fixes the plant and the gains; drop {', '.join(given)}")
    df = load_design(args.design)
    rep = firmware_report(df)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    fpd = fixed_point_design(df)
    dd = fpd.dd
    cont = dd.cont
    b = rep["eta_bounds"]
    assert isinstance(b, dict)
    print(f"design file: {df.source} (sha256 {df.sha256()[:16]}): what the firmware runs")
    print(f"plant preset: {cont.plant.name} ({cont.plant.description})")
    print(f"sampling: Ts = {dd.ts_s * 1e3:g} ms; nominal: {cont.nominal} ({dd.method}, LQR weights {dd.lqr_weights})")
    print(_matrix(f"K at Ts = {dd.ts_s * 1e3:g} ms", dd.k))
    print(_matrix("G", dd.g))
    print(f"discrete closed loop: spectral radius of Phi - Gam K = {dd.spectral_radius():.6f} (< 1: stable)")
    print(f"eta = {cont.eta:g}, k = {cont.k_s:g}, delta = {cont.delta:g}, smoothing = {cont.smoothing}; "
          f"torque limit +-{cont.torque_limit_nm:g} N*m")  # fmt: skip
    ok45 = "meets" if b["eta_satisfies_eq_4_45"] else "is below"
    okts = "below" if b["eta_below_sampled_limit"] else "ABOVE"
    print(f"  continuous bound (eq. 4.45): eta >= {b['continuous_eq_4_45']:.4g} "
          f"(|xi| <= {cont.bounds.matched:.4g}, |f_u| <= {cont.bounds.unmatched:.4g}, rho = {cont.bounds.rho:g}): "
          f"eta {ok45} it")  # fmt: skip
    print(f"  sampled limit: eta < delta (2/Ts - k) = {b['sampled_limit']:.4g}: eta is {okts} it "
          "(docs/compare.md: the robustness map shows both)")  # fmt: skip
    print(f"fixed point: {fpd.word_bits}-bit words, {fpd.acc_bits}-bit accumulators; "
          "signal formats (value = raw * 2^-frac):")  # fmt: skip
    for sig in fpd.signals.values():
        how = "pinned" if sig.pinned else ("derived range" if sig.derived else "declared range")
        print(f"  {sig.name:<15} 2^-{sig.frac:<3} LSB {sig.lsb:.3g} {sig.unit}, max {sig.max_value:.4g}, "
              f"range {sig.range:.4g} ({how})")  # fmt: skip
    worst = max(fpd.maps.values(), key=lambda m: m.quantisation_error_lsb() * 2.0**-m.out_frac)
    err = worst.quantisation_error_lsb()
    unit = fpd.signals[worst.out.split("[")[0]].unit
    print(f"gain quantisation: worst map {worst.name} -> {worst.out}: {err:.3g} LSB = {err * 2.0**-worst.out_frac:.3g} "
          f"{unit} over the declared ranges ('twmr codegen --json' lists every map)")  # fmt: skip
    return 0


def run(args: argparse.Namespace) -> int:
    if args.design is not None:
        return _run_design_file(args, args.parser_defaults)
    pl = build_plant(args)
    kwargs = design_kwargs(args)
    nominal = args.nominal or "lqr"
    d = make_design(pl, kwargs, nominal=nominal, sliding=True)
    if args.json:
        print(json.dumps(design_report(d), indent=2))
        return 0
    params = ", ".join(f"{f.name}={getattr(pl.params, f.name):g}" for f in fields(pl.params))
    print(f"plant preset: {pl.name} ({pl.description})")
    if args.plant == "thesis-eq-5.1":
        print("  (the thesis' printed plant; hil, compare and the firmware run design/default.toml: the table-5.1 "
              "robot, discrete at 5 ms; see 'twmr design --design design/default.toml')")  # fmt: skip
    print(f"parameters: {params}")
    print(f"states: {', '.join(STATE_NAMES)}; inputs: torque_left, torque_right (N*m)")
    if nominal == "lqr":
        print(f"nominal: LQR, Q = diag({args.q}), R = diag({args.r}) (eq. 4.22-4.25)")
    else:
        print("nominal: pole placement at the case 4 poles (section 5.7)")
    print(_matrix("A", pl.a))
    print(_matrix("B", pl.b))
    print(_matrix("K", d.k))
    print(_matrix("G", d.g))
    eig = sorted(d.closed_loop_eigenvalues(), key=lambda v: (v.real, v.imag))
    print("closed-loop eigenvalues of A - B K: " + ", ".join(_format_eig(complex(v)) for v in eig))
    ok = "satisfies" if d.eta >= d.eta_bound else "is BELOW"
    print(
        f"eta = {d.eta:.4g} {ok} the eq. 4.45 bound {d.eta_bound:.4g} "
        f"(|xi| <= {d.bounds.matched:.4g}, |f_u| <= {d.bounds.unmatched:.4g}, rho = {d.bounds.rho:g})"
    )
    print(f"k = {d.k_s:g}, delta = {d.delta:g}, smoothing = {d.smoothing}: {SMOOTHINGS[d.smoothing]}")
    if d.torque_limit_nm is not None:
        print(f"torque limit: +-{d.torque_limit_nm:g} N*m")
    return 0
