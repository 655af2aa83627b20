"""Discrete-time OISMC: ZOH discretisation, discrete nominal laws, the discrete integral sliding surface.

This is the floating-point reference for the fixed-point controller
(``twmr.mirror.twin`` and the generated C): it implements the same law in float64
on the same raw sensor integers.

Discretisation
--------------
``x_{k+1} = Phi x_k + Gam (u_k + d_k)`` with ``Phi = exp(A Ts)`` and
``Gam = int_0^Ts exp(A t) dt B`` (zero-order hold, computed from the matrix
exponential of the augmented ``[[A, B], [0, 0]] Ts``).

Nominal law ``u_e,k = -K (x_k - x_ref)``, one of

* ``"lqr"`` + ``method="discrete"`` (default): discrete LQR ``control.dlqr`` on
  the *sampled-data* cost, i.e. the continuous eq. 5.3 cost
  ``int x'Qx + u'Ru dt`` evaluated exactly over each hold interval (Van Loan's
  block exponential gives ``Qd``, ``Rd`` and the cross term ``Nd``).
  ``lqr_weights="euler"`` uses ``Qd = Q Ts``, ``Rd = R Ts``, ``Nd = 0`` instead
  (the rectangle rule; scaling both weights by Ts keeps their ratio, so this is
  ``dlqr(Phi, Gam, Q, R)``).
* ``"lqr"`` + ``method="emulated"``: the continuous K of eq. 4.22-4.25 applied at Ts.
* ``"place"`` + ``method="discrete"``: the case 4 poles mapped to ``exp(p Ts)``
  and placed on (Phi, Gam); ``method="emulated"`` uses the continuous placement.

Discrete integral sliding surface
---------------------------------
The surface of eq. 4.33 is ``s = G x - G x(0) - G int (A x + B u_e)``; over one
hold interval the nominal model predicts ``x_{k+1} = Phi x_k + Gam u_e,k``, so
the discrete surface is the accumulated *innovation* of ``G x`` against that
prediction::

    s_0     = 0                                  (first step after reset)
    s_{k+1} = s_k + G x_{k+1} - p_k,             p_k = G Phi x_k + G Gam u_e,k

This is the recursion ``s_k = G x_k - w_k``, ``w_0 = G x_0``,
``w_{k+1} = w_k + G (Phi - I) x_k + G Gam u_e,k`` with ``w_k = G x_k - s_k``
eliminated: ``s_0 = G x_0 - w_0 = 0``, and substituting the plant,
``s_{k+1} = s_k + G Gam (u_s,k + d_k)`` (plus G times any unmatched or
nonlinear model error). A matched disturbance therefore moves s only through
``G Gam d_k``, exactly where ``u_s`` acts, which is what the switching law
cancels: the discrete image of eq. 4.40-4.44. The implementation stores
``s`` and ``p`` (both bounded: s is saturated, p is a bounded linear map of
bounded signals) instead of the integral ``w`` (which drifts with the
disturbance), and that is what the fixed-point controller stores too.

``G = pinv(B)`` of the *continuous* model (eq. 4.34); then ``G Gam = Ts I +
O(Ts^3)`` (``G A B = 0`` for this model's structure). The switching law is the
Euler image of eq. 4.37::

    u_s,k = -M [eta phi(s_k) + k s_k],      M = (G Gam)^-1 Ts  (~ I)

Setpoints do not kick the surface: A's position and yaw columns are zero, so
the same columns of ``Phi - I``, ``G`` and ``G Phi`` vanish and ``s`` depends
on the error ``e = x - x_ref`` only through the tilt and the rates (the
columns are cleaned of round-off to exact zeros below).

Optional matched-disturbance estimate (``disturbance_estimate=True``): since
``s_k - s_{k-1} = G Gam (u_s,k-1 + d_k-1)``, the one-step-delayed estimate
``d^_k = (G Gam)^-1 (s_k - s_{k-1}) - u_s,k-1`` is subtracted from ``u_s``.
It is off by default: docs/fixed-point.md gives the numbers (IAE with and without it
on the sampled simulator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg

from twmr.control.design import THESIS_CASE4_POLES, THESIS_Q, THESIS_R, OismcDesign, Smoothing, place_gain, smooth
from twmr.control.design import design as continuous_design
from twmr.errors import DesignError, ParameterError, UsageError
from twmr.sim.plant import FloatArray, Plant

#: Supported sample times (issue 3): 1 ms .. 20 ms.
TS_MIN_S = 0.001
TS_MAX_S = 0.020
#: State columns that A leaves untouched (position, yaw): zero in Phi - I, G and G Phi.
REFERENCE_COLUMNS = (2, 4)

Method = Literal["discrete", "emulated"]
LqrWeights = Literal["sampled", "euler"]


def zoh(a: FloatArray, b: FloatArray, ts_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation (Phi, Gam) from ``expm([[A, B], [0, 0]] Ts)``."""
    n, m = b.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a
    blk[:n, n:] = b
    e = scipy.linalg.expm(blk * ts_s)
    return e[:n, :n].copy(), e[:n, n:].copy()


def sampled_lqr_weights(
    a: FloatArray, b: FloatArray, q: FloatArray, r: FloatArray, ts_s: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact ZOH discretisation of the continuous cost ``int x'Qx + u'Ru dt`` (Van Loan 1978).

    Returns ``(Qd, Rd, Nd)`` such that the cost over one hold interval is
    ``x_k' Qd x_k + u_k' Rd u_k + 2 x_k' Nd u_k``.
    """
    n, m = b.shape
    c = np.zeros((n + m, n + m))
    c[:n, :n] = a
    c[:n, n:] = b
    w = np.zeros((n + m, n + m))
    w[:n, :n] = q
    w[n:, n:] = r
    h = np.zeros((2 * (n + m), 2 * (n + m)))
    h[: n + m, : n + m] = -c.T
    h[: n + m, n + m :] = w
    h[n + m :, n + m :] = c
    e = scipy.linalg.expm(h * ts_s)
    f22 = e[n + m :, n + m :]
    f12 = e[: n + m, n + m :]
    full = f22.T @ f12
    full = 0.5 * (full + full.T)
    return full[:n, :n], full[n:, n:], full[:n, n:]


@dataclass(frozen=True)
class DiscreteDesign:
    """A discrete-time OISMC design at sample time ``ts_s`` (see the module docstring for the law)."""

    cont: OismcDesign
    ts_s: float
    phi: FloatArray
    gam: FloatArray
    k: FloatArray
    method: Method
    lqr_weights: LqrWeights
    disturbance_estimate: bool = False
    g: FloatArray = field(init=False)
    g_gam: FloatArray = field(init=False)
    g_phi: FloatArray = field(init=False)
    m: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        g = self.cont.g.copy()
        g_phi = g @ self.phi
        for col in REFERENCE_COLUMNS:
            # Exactly zero by the model's structure (A e_col = 0); remove the SVD round-off.
            scale = max(float(np.abs(g).max()), 1.0)
            if np.abs(g[:, col]).max() > 1e-9 * scale or np.abs(g_phi[:, col]).max() > 1e-9 * scale:
                raise DesignError(
                    f"G or G Phi has a non-zero {('position', 'yaw')[REFERENCE_COLUMNS.index(col)]} column: "
                    "setpoint changes would kick the sliding surface"
                )
            g[:, col] = 0.0
            g_phi[:, col] = 0.0
        g_gam = g @ self.gam
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "g_phi", g_phi)
        object.__setattr__(self, "g_gam", g_gam)
        object.__setattr__(self, "m", np.linalg.inv(g_gam) * self.ts_s)

    @property
    def plant(self) -> Plant:
        """The design model's plant preset."""
        return self.cont.plant

    def closed_loop_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of Phi - Gam K (nominal discrete closed loop; s = 0 holds)."""
        return np.linalg.eigvals(self.phi - self.gam @ self.k)

    def spectral_radius(self) -> float:
        """max |eig(Phi - Gam K)|; below 1 for a stable nominal loop."""
        return float(np.abs(self.closed_loop_eigenvalues()).max())

    def reaching_gain(self) -> float:
        """Linearised per-step contraction factor bound of s at s = 0: ``Ts ||M||_2 (k + eta/delta)``.

        Near s = 0 the relay acts like the gain ``eta/delta``; ``s_{k+1} = (I - G Gam M (eta/delta + k)) s_k``
        is stable when this number is below 2 (``G Gam M = Ts I``).
        """
        d = self.cont
        lin = d.k_s + (d.eta / d.delta if d.smoothing in ("relay", "saturation", "tanh") else 0.0)
        return float(np.linalg.norm(self.g_gam @ self.m, 2)) * lin

    def sampled_eta_limit(self) -> float:
        """The largest eta for which the sampled relay still contracts s near s = 0 (``reaching_gain < 2``).

        ``reaching_gain`` is ``||G Gam M|| (k + eta/delta)`` with ``||G Gam M|| = Ts``, so the limit is
        ``delta (2 / ||G Gam M|| - k)``: eta < delta (2/Ts - k), 1.99 at the default 5 ms. Beyond it the
        sampled relay overshoots s = 0 every step and chatters.
        """
        d = self.cont
        norm = float(np.linalg.norm(self.g_gam @ self.m, 2))
        return d.delta * (2.0 / norm - d.k_s)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly summary."""
        return {
            **self.cont.to_dict(),
            "ts_s": self.ts_s,
            "method": self.method,
            "lqr_weights": self.lqr_weights,
            "disturbance_estimate": self.disturbance_estimate,
            "K_discrete": self.k.tolist(),
            "spectral_radius": self.spectral_radius(),
        }


def discretise(
    cont: OismcDesign,
    ts_s: float,
    *,
    method: Method = "discrete",
    lqr_weights: LqrWeights = "sampled",
    q: tuple[float, ...] = THESIS_Q,
    r: tuple[float, ...] = THESIS_R,
    poles: tuple[complex, ...] = THESIS_CASE4_POLES,
    disturbance_estimate: bool = False,
) -> DiscreteDesign:
    """Turn a continuous design into a discrete one at ``ts_s``.

    Parameters
    ----------
    cont : the continuous OISMC design (plant, G, eta, k, delta, smoothing, torque limit, nominal law).
    ts_s : sample time, 1-20 ms.
    method : ``"discrete"`` designs K on (Phi, Gam); ``"emulated"`` keeps the continuous K.
    lqr_weights : ``"sampled"`` (exact cost discretisation) or ``"euler"`` (Q Ts, R Ts).
    q, r : the continuous LQR weights (must be the ones ``cont`` used, eq. 5.3 by default).
    poles : continuous closed-loop poles for ``nominal="place"``; mapped to ``exp(p Ts)``.
    disturbance_estimate : subtract the one-step-delayed matched-disturbance estimate from u_s.

    Raises
    ------
    ParameterError
        for a sample time outside 1-20 ms.
    DesignError
        when the discrete nominal loop is not stable (spectral radius >= 1).
    """
    if not (math.isfinite(ts_s) and TS_MIN_S - 1e-12 <= ts_s <= TS_MAX_S + 1e-12):
        raise ParameterError(f"sample time Ts = {ts_s * 1e3:g} ms is outside the supported 1-20 ms")
    if method not in ("discrete", "emulated"):
        raise UsageError(f"unknown discretisation method {method!r}; known: discrete, emulated")
    if lqr_weights not in ("sampled", "euler"):
        raise UsageError(f"unknown LQR weight discretisation {lqr_weights!r}; known: sampled, euler")
    a, b = cont.plant.a, cont.plant.b
    phi, gam = zoh(a, b, ts_s)
    if method == "emulated":
        k = cont.k.copy()
    elif cont.nominal == "lqr":
        qc, rc = np.diag(q), np.diag(r)
        if lqr_weights == "sampled":
            qd, rd, nd = sampled_lqr_weights(a, b, qc, rc, ts_s)
        else:
            qd, rd, nd = qc * ts_s, rc * ts_s, np.zeros(b.shape)
        import control  # python-control imports matplotlib: only when a gain is computed

        kd, _, _ = control.dlqr(phi, gam, qd, rd, nd)
        k = np.asarray(kd, dtype=float)
    elif cont.nominal == "place":
        zp = [complex(np.exp(complex(p) * ts_s)) for p in poles]
        k = place_gain(phi, gam, tuple(zp))
    else:
        raise UsageError(f"unknown nominal controller {cont.nominal!r}; known: lqr, place")
    dd = DiscreteDesign(cont, float(ts_s), phi, gam, k, method, lqr_weights, disturbance_estimate)
    rho = dd.spectral_radius()
    if not rho < 1.0:
        raise DesignError(
            f"the discrete nominal loop is unstable at Ts = {ts_s * 1e3:g} ms: "
            f"max |eig(Phi - Gam K)| = {rho:.6f} >= 1 ({method} {cont.nominal})"
        )
    return dd


def discrete_design(
    plant: Plant,
    ts_s: float,
    *,
    nominal: Literal["lqr", "place"] = "lqr",
    method: Method = "discrete",
    lqr_weights: LqrWeights = "sampled",
    q: tuple[float, ...] = THESIS_Q,
    r: tuple[float, ...] = THESIS_R,
    poles: tuple[complex, ...] = THESIS_CASE4_POLES,
    eta: float | None = 0.2,
    k_s: float = 3.0,
    delta: float = 0.005,
    smoothing: Smoothing = "relay",
    torque_limit_nm: float | None = None,
    disturbance_estimate: bool = False,
    sliding: bool = True,
) -> DiscreteDesign:
    """Continuous design (``twmr.control.design.design``) followed by ``discretise`` (one call for both)."""
    import warnings

    from twmr.control.design import EtaBelowBoundWarning

    with warnings.catch_warnings():
        # The eq. 4.45 check is the continuous design's business; the caller sees it there.
        warnings.simplefilter("ignore", EtaBelowBoundWarning)
        cont = continuous_design(
            plant,
            nominal=nominal,
            q=q,
            r=r,
            poles=poles,
            eta=eta,
            k_s=k_s,
            delta=delta,
            smoothing=smoothing,
            sliding=sliding,
            torque_limit_nm=torque_limit_nm,
        )
    return discretise(
        cont,
        ts_s,
        method=method,
        lqr_weights=lqr_weights,
        q=q,
        r=r,
        poles=poles,
        disturbance_estimate=disturbance_estimate,
    )


class FloatDiscreteController:
    """The discrete OISMC in float64 acting on the error state ``e = x - x_ref`` (the fixed-point reference).

    ``step(e)`` returns the torque (N*m, saturated to the design's limit);
    ``s``, ``p``, ``u_e``, ``u_s`` hold the last step's values.
    """

    def __init__(self, dd: DiscreteDesign) -> None:
        self.dd = dd
        c = dd.cont
        self._neg_k = -dd.k
        self._g = dd.g
        self._g_phi = dd.g_phi
        self._g_gam = dd.g_gam
        self._g_gam_inv = np.linalg.inv(dd.g_gam)
        self._m = dd.m
        self._eta, self._k_s, self._delta = c.eta, c.k_s, c.delta
        self._smoothing = c.smoothing
        self._sliding = c.sliding
        self._limit = c.torque_limit_nm
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next step takes s = 0 (captures x(0))."""
        self.primed = False
        self.s = np.zeros(2)
        self.p = np.zeros(2)
        self.u_e = np.zeros(2)
        self.u_s = np.zeros(2)
        self._u_s_prev = np.zeros(2)
        self._s_prev = np.zeros(2)

    def step(self, e: FloatArray) -> FloatArray:
        """One sample: error state e (6) -> torque (2), N*m."""
        u_e = self._neg_k @ e
        if self._sliding:
            s = self.s + self._g @ e - self.p if self.primed else np.zeros(2)
            u_s = -self._m @ (self._eta * smooth(s, self._delta, self._smoothing) + self._k_s * s)
            if self.dd.disturbance_estimate and self.primed:
                d_hat = self._g_gam_inv @ (s - self.s) - self.u_s
                u_s = u_s - d_hat
        else:
            s = np.zeros(2)
            u_s = np.zeros(2)
        u = u_e + u_s
        if self._limit is not None:
            u = np.clip(u, -self._limit, self._limit)
        self.s = s
        self.u_e = u_e
        self.u_s = u_s
        self.p = self._g_phi @ e + self._g_gam @ u_e
        self.primed = True
        return u
