"""``twmr design``: design the OISMC (LQR or pole-placement nominal) for a plant preset and print it."""

from __future__ import annotations

import argparse
import json
from dataclasses import fields

import numpy as np

from ..design import SMOOTHINGS, OismcDesign
from ..model import STATE_NAMES
from ._common import add_design_options, add_plant_options, build_plant, design_kwargs, make_design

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
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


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


def run(args: argparse.Namespace) -> int:
    pl = build_plant(args)
    kwargs = design_kwargs(args)
    nominal = args.nominal or "lqr"
    d = make_design(pl, kwargs, nominal=nominal, sliding=True)
    if args.json:
        print(json.dumps(design_report(d), indent=2))
        return 0
    params = ", ".join(f"{f.name}={getattr(pl.params, f.name):g}" for f in fields(pl.params))
    print(f"plant preset: {pl.name} ({pl.description})")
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
