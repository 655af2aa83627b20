"""Continuous-time controller design: LQR (eq. 4.22-4.25), pole placement, OISMC (eq. 4.33-4.45), SMC (eq. 4.6-4.8).

The OISMC law (eq. 4.37) is ``u = u_e + u_s`` with the nominal
``u_e = -K (x - x_ref)`` and the discontinuous part
``u_s = -(G B)^-1 [eta * phi(s) + k s]`` on the integral sliding surface
(eq. 4.33) ``s = G (x - x(0)) - G * integral(A x + B u_e)``, ``G = pinv(B)``
(eq. 4.34), so ``s(0) = 0`` and there is no reaching phase. ``phi`` is the
smoothing of section 4.1.3 (see ``smooth``). ``|s|`` is the Euclidean norm.

Conventional SMC (``surface="state"``, section 4.1.1) is the baseline the
thesis argues against but never simulates. Its surface is the plain state
surface of eq. 4.2b, ``s = G (x - x_ref)``, without the integral term, so
``s(0) = G (x(0) - x_ref) != 0`` and the state first has to *reach* it. ``G``
follows the same LQR idea as the OISMC: the surface is the kernel of the
nominal gain, ``G = (K B)^-1 K`` (normalised so that ``G B = I`` like the
OISMC's ``pinv(B) B``, which keeps eta, k and delta in the same units). On
``s = 0`` the equivalent control of eq. 4.7b leaves the reduced dynamics
``(I - B (G B)^-1 G) A``, whose four non-zero eigenvalues are stable for the
eq. 5.3 LQR (-7.56, -2.38 +- 2.43i, -2.00 on the eq. 5.1 plant). The law is
eq. 4.6, ``u = -(G B)^-1 [G A x + eta phi(s)]`` (eq. 4.8 per input), plus
the same proportional term ``k s`` the OISMC uses (eq. 4.37), so that the
two controllers differ only in their surface: ``k = 0`` would be eq. 4.6
literally, with the slower reaching ``|s(0)| / eta``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from twmr.errors import DesignError, ParameterError, UsageError
from twmr.sim.plant import UNMATCHED_ROWS, FloatArray, Plant

#: Eq. 5.3 weights.
THESIS_Q = (10.0, 1.0, 20.0, 1.0, 5.0, 1.0)
THESIS_R = (2.0, 2.0)
#: Case 4 closed-loop poles (section 5.7).
THESIS_CASE4_POLES = (-6.0, -4.5, complex(-1.5, 0.25), complex(-1.5, -0.25), complex(-3, 0.5), complex(-3, -0.5))

Smoothing = Literal["sign", "relay", "saturation", "tanh"]
Surface = Literal["integral", "state"]
SMOOTHINGS: dict[str, str] = {
    "sign": "s/|s| (pure unit vector, chatters)",
    "relay": "s/(|s| + delta), eq. 4.37 (the thesis' choice)",
    "saturation": "s/max(|s|, delta): linear inside the boundary layer |s| < delta",
    "tanh": "tanh(|s|/delta) s/|s|: smooth boundary layer",
}


class EtaBelowBoundWarning(UserWarning):
    """A given eta does not satisfy eq. 4.45 for the declared disturbance bounds."""


def check_controllable(a: FloatArray, b: FloatArray) -> None:
    """Raise DesignError unless rank [B AB ... A^5 B] == n (eq. 5.2)."""
    n = a.shape[0]
    import control  # python-control imports matplotlib: only when a gain is computed

    rank = int(np.linalg.matrix_rank(control.ctrb(a, b)))
    if rank != n:
        raise DesignError(f"the pair (A, B) is not controllable: controllability matrix rank {rank} < {n}")


def lqr_gain(
    a: FloatArray, b: FloatArray, q: tuple[float, ...] = THESIS_Q, r: tuple[float, ...] = THESIS_R
) -> FloatArray:
    """Continuous LQR gain K (u = -K x) via ``control.lqr``."""
    check_controllable(a, b)
    if len(q) != a.shape[0] or any(v < 0 for v in q):
        raise ParameterError(f"Q must have {a.shape[0]} non-negative diagonal entries, got {list(q)}")
    if len(r) != b.shape[1] or any(v <= 0 for v in r):
        raise ParameterError(f"R must have {b.shape[1]} positive diagonal entries, got {list(r)}")
    import control  # python-control imports matplotlib: only when a gain is computed

    k, _, _ = control.lqr(a, b, np.diag(q), np.diag(r))
    return np.asarray(k, dtype=float)


def place_gain(a: FloatArray, b: FloatArray, poles: tuple[complex, ...] = THESIS_CASE4_POLES) -> FloatArray:
    """State-feedback gain placing the closed-loop poles via ``control.place``."""
    check_controllable(a, b)
    if len(poles) != a.shape[0]:
        raise ParameterError(f"need {a.shape[0]} poles, got {len(poles)}")
    import control  # python-control imports matplotlib: only when a gain is computed

    return np.asarray(control.place(a, b, list(poles)), dtype=float)


@dataclass(frozen=True)
class DisturbanceBounds:
    """Declared bounds used by eq. 4.45: ``|xi(t)| <= matched``, ``|f_u(t)| <= unmatched`` (2-norms)."""

    matched: float = 0.05 * math.sqrt(2.0)
    unmatched: float = 0.05 * math.sqrt(3.0)
    rho: float = 0.1


def eta_lower_bound(g: FloatArray, b: FloatArray, bounds: DisturbanceBounds) -> float:
    """Right-hand side of eq. 4.45: ``|G B D| |xi| + |G E| |f_u| + rho`` (spectral norms, D = I).

    ``E`` selects the tilt-rate, velocity and yaw-rate equations where the
    unmatched disturbance enters.
    """
    e = np.zeros((g.shape[1], len(UNMATCHED_ROWS)))
    for j, row in enumerate(UNMATCHED_ROWS):
        e[row, j] = 1.0
    gb = float(np.linalg.norm(g @ b, 2))
    ge = float(np.linalg.norm(g @ e, 2))
    return gb * bounds.matched + ge * bounds.unmatched + bounds.rho


@dataclass(frozen=True)
class OismcDesign:
    """A complete continuous OISMC (or, with ``sliding=False``, plain state feedback) design."""

    plant: Plant
    k: FloatArray
    g: FloatArray
    eta: float
    k_s: float
    delta: float
    smoothing: Smoothing
    nominal: str
    sliding: bool = True
    torque_limit_nm: float | None = None
    eta_bound: float = 0.0
    bounds: DisturbanceBounds = field(default_factory=DisturbanceBounds)
    surface: Surface = "integral"

    @property
    def law(self) -> str:
        """``"oismc"`` (integral surface), ``"smc"`` (state surface) or the nominal law's name."""
        if not self.sliding:
            return self.nominal
        return "oismc" if self.surface == "integral" else "smc"

    @property
    def gb_inv(self) -> FloatArray:
        """(G B)^-1 (the identity for G = pinv(B), kept general)."""
        return np.asarray(np.linalg.inv(self.g @ self.plant.b), dtype=np.float64)

    def closed_loop_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of A - B K (the nominal closed loop, sliding mode holds s = 0)."""
        return np.linalg.eigvals(self.plant.a - self.plant.b @ self.k)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly controller settings."""
        return {
            "law": self.law,
            "nominal": self.nominal,
            "K": self.k.tolist(),
            "G": self.g.tolist(),
            "eta": self.eta,
            "eta_bound_eq_4_45": self.eta_bound,
            "k": self.k_s,
            "delta": self.delta,
            "smoothing": self.smoothing,
            "torque_limit_nm": self.torque_limit_nm,
        }


def smooth(s: FloatArray, delta: float, kind: Smoothing) -> FloatArray:
    """The vector switching function phi(s) of section 4.1.3 (phi(0) = 0 for every kind)."""
    norm = float(np.hypot(s[0], s[1])) if s.shape == (2,) else float(np.linalg.norm(s))
    if kind == "relay":
        return s / (norm + delta)
    if norm == 0.0:
        return np.zeros_like(s)
    if kind == "sign":
        return s / norm
    if kind == "saturation":
        return s / max(norm, delta)
    if kind == "tanh":
        return s * (math.tanh(norm / delta) / norm)
    raise UsageError(f"unknown smoothing {kind!r}; known: {', '.join(SMOOTHINGS)}")


def design(
    plant: Plant,
    *,
    nominal: Literal["lqr", "place"] = "lqr",
    q: tuple[float, ...] = THESIS_Q,
    r: tuple[float, ...] = THESIS_R,
    poles: tuple[complex, ...] = THESIS_CASE4_POLES,
    eta: float | None = 0.2,
    k_s: float = 3.0,
    delta: float = 0.005,
    smoothing: Smoothing = "relay",
    sliding: bool = True,
    bounds: DisturbanceBounds | None = None,
    torque_limit_nm: float | None = None,
    surface: Surface = "integral",
) -> OismcDesign:
    """Design the thesis controller for ``plant``.

    Parameters
    ----------
    plant : the plant preset whose (A, B) is the design model.
    nominal : ``"lqr"`` (eq. 5.3 weights by default) or ``"place"`` (case 4 poles).
    q, r : LQR diagonal weights.
    poles : closed-loop poles for ``nominal="place"``.
    eta : switching gain; ``None`` computes it from ``bounds`` by eq. 4.45.
        A given eta below that bound triggers an ``EtaBelowBoundWarning``.
    k_s : proportional reaching gain k of eq. 4.37.
    delta : boundary-layer width of the smoothing.
    smoothing : one of ``SMOOTHINGS``.
    sliding : False gives the nominal state feedback alone (the LQR baseline).
    bounds : declared disturbance bounds for eq. 4.45 (thesis values by default).
    torque_limit_nm : actuator saturation |u_i| <= limit, or None for none.
    surface : ``"integral"`` (eq. 4.33, the OISMC) or ``"state"`` (eq. 4.2b with
        ``G = (K B)^-1 K``, the conventional SMC of eq. 4.6-4.8; see the module docstring).

    Returns
    -------
    OismcDesign
    """
    b_ = DisturbanceBounds() if bounds is None else bounds
    for name, value in (("k", k_s), ("delta", delta)):
        if not math.isfinite(value) or value <= 0:
            raise ParameterError(f"{name} must be positive, got {value}")
    if eta is not None and (not math.isfinite(eta) or eta <= 0):
        raise ParameterError(f"eta must be positive, got {eta}")
    if torque_limit_nm is not None and (not math.isfinite(torque_limit_nm) or torque_limit_nm <= 0):
        raise ParameterError(f"torque limit must be positive, got {torque_limit_nm}")
    if smoothing not in SMOOTHINGS:
        raise UsageError(f"unknown smoothing {smoothing!r}; known: {', '.join(SMOOTHINGS)}")
    if nominal == "lqr":
        k = lqr_gain(plant.a, plant.b, q, r)
    elif nominal == "place":
        k = place_gain(plant.a, plant.b, poles)
    else:
        raise UsageError(f"unknown nominal controller {nominal!r}; known: lqr, place")
    if surface == "integral":
        g: FloatArray = np.asarray(np.linalg.pinv(plant.b), dtype=np.float64)
    elif surface == "state":
        g = np.asarray(np.linalg.solve(k @ plant.b, k), dtype=np.float64)
    else:
        raise UsageError(f"unknown sliding surface {surface!r}; known: integral, state")
    bound = eta_lower_bound(g, plant.b, b_)
    if eta is None:
        eta = bound
    elif sliding and eta < bound:
        matched_only = eta_lower_bound(g, plant.b, replace(b_, unmatched=0.0))
        what = (
            f"it covers the matched part {matched_only:.4g} but not the declared unmatched |f_u| <= {b_.unmatched:.4g}"
            if eta >= matched_only
            else "matched-disturbance rejection is not guaranteed by it"
        )
        warnings.warn(
            f"eta = {eta:g} is below the eq. 4.45 bound {bound:.4g} ({what}); the bound is sufficient, not "
            "necessary: see the robustness map in docs/compare.md ('Eq. 4.45') for where rejection holds anyway",
            EtaBelowBoundWarning,
            stacklevel=2,
        )
    return OismcDesign(
        plant=plant,
        k=k,
        g=g,
        eta=float(eta),
        k_s=float(k_s),
        delta=float(delta),
        smoothing=smoothing,
        nominal=nominal,
        sliding=sliding,
        torque_limit_nm=torque_limit_nm,
        eta_bound=bound,
        bounds=b_,
        surface=surface,
    )
