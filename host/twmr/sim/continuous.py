"""Continuous-time closed-loop simulation with scipy's ``solve_ivp``.

The ODE state is ``[x (6), zeta (2)]`` where ``zeta = G * integral(A x + B u_e)``
is the integral term of the sliding surface (eq. 4.33), so
``s = G (x - x(0)) - zeta`` and ``s(0) = 0`` exactly. The plant sees
``u + xi(t)`` (matched) and ``E f_u(t)`` (unmatched); parameters vary as the
scenario says. Output is sampled on a fixed grid.

Two integrators:

* ``method="adaptive"`` (default): ``solve_ivp`` (RK45), right for the
  continuous smoothings (relay, saturation, tanh).
* ``method="fixed"``: classical RK4 with a fixed step ``step_s``. It is the
  only way to simulate the ideal ``sign`` smoothing (eq. 4.36), whose
  infinitely fast switching stalls an adaptive solver: with the control
  evaluated once per step and held over it ("continuous", 0.2 ms) the
  torque switches at up to the step rate, which is the chattering the
  smoothing is meant to avoid.
  With ``hold_s`` the control is computed once per ``hold_s`` and held
  (zero-order hold, "sampled"): the switching rate is then bounded by the
  sample rate, as on the firmware.

The conventional SMC (``d.surface == "state"``) has no integral state: its
``s = G (x - x_ref)``; ``zeta`` is still integrated (unused) so both laws
share one ODE layout.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from twmr.control.design import DisturbanceBounds, EtaBelowBoundWarning, OismcDesign, eta_lower_bound, smooth
from twmr.control.designfile import DesignFile
from twmr.errors import ParameterError, SimulationDiverged
from twmr.sim.plant import INPUT_NAMES, STATE_NAMES, FloatArray
from twmr.sim.plant import plant as preset_plant
from twmr.sim.scenarios import Scenario, scenario

FALL_TILT_RAD = math.pi / 2
#: Right-hand-side evaluations allowed per simulated second before the run is declared stalled. Every
#: scenario with the relay, saturation or tanh smoothing needs at most ~350; the discontinuous 'sign'
#: smoothing makes the adaptive solver shrink its step without end (ideal sliding switches infinitely
#: fast), which would otherwise hang the command.
MAX_RHS_EVALS_PER_S = 5_000
#: Default fixed RK4 step (s) of ``method="fixed"``; the 'sign' smoothing picks this path automatically.
FIXED_STEP_S = 2e-4
Method = Literal["adaptive", "fixed"]


class _SolverStalledError(Exception):
    """Raised inside the ODE right-hand side when the evaluation budget is spent."""

    def __init__(self, t: float) -> None:
        super().__init__(t)
        self.t = t


@dataclass(frozen=True)
class SimResult:
    """Sampled closed-loop trajectory: ``t`` (N), ``x`` (N x 6), ``u`` (N x 2), ``s`` (N x 2), ``x_ref`` (N x 6).

    ``boundary_layer`` is the smoothing's delta of a sliding-mode run (``None`` otherwise): the band
    ``|s| <= delta`` whose first entry is the reaching time (``twmr.sim.metrics.sliding_metrics``).
    ``t_fine``, ``u_fine`` (fixed-step runs only) are the torque applied at every integrator step: an
    ideal switch alternates faster than any output grid resolves (and aliases on it), so the chattering
    metrics are computed on these when present.
    """

    scenario: str
    plant: str
    controller: str
    t: FloatArray
    x: FloatArray
    u: FloatArray
    s: FloatArray
    x_ref: FloatArray
    boundary_layer: float | None = None
    t_fine: FloatArray | None = None
    u_fine: FloatArray | None = None

    def write_csv(self, path: Path) -> None:
        """Tidy CSV: one row per sample, columns t, states, torques, sliding variables, references."""
        header = ["t_s", *STATE_NAMES, *INPUT_NAMES, "s1", "s2", "position_ref", "yaw_ref"]
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["# scenario", self.scenario, "plant", self.plant, "controller", self.controller])
            w.writerow(header)
            for i in range(len(self.t)):
                w.writerow(
                    [f"{self.t[i]:.6g}"]
                    + [f"{v:.9g}" for v in self.x[i]]
                    + [f"{v:.9g}" for v in self.u[i]]
                    + [f"{v:.9g}" for v in self.s[i]]
                    + [f"{self.x_ref[i, 2]:.9g}", f"{self.x_ref[i, 4]:.9g}"]
                )


class ContinuousController:
    """The continuous OISMC (eq. 4.37), conventional SMC (eq. 4.6) or nominal-only law as a function of (x, zeta, t)."""

    def __init__(self, d: OismcDesign, scen: Scenario) -> None:
        self.d = d
        self.scen = scen
        self.x0 = scen.x0_array
        self.gx0 = d.g @ self.x0
        self.gb_inv = d.gb_inv
        self.ga = d.g @ d.plant.a
        self.gbm = d.g @ d.plant.b

    def control(self, t: float, x: FloatArray, zeta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(u applied, u_e nominal, s) at time t."""
        d = self.d
        x_ref = self.scen.setpoints.x_ref(t)
        u_e = -d.k @ (x - x_ref)
        if d.sliding and d.surface == "state":
            # Eq. 4.6: u = -(GB)^-1 [G A x + eta phi(s) + k s], s = G (x - x_ref) (A x_ref = 0: position and
            # yaw do not enter the dynamics).
            s = d.g @ (x - x_ref)
            u = -self.gb_inv @ (self.ga @ x + d.eta * smooth(s, d.delta, d.smoothing) + d.k_s * s)
        elif d.sliding:
            s = d.g @ x - self.gx0 - zeta
            u = u_e - self.gb_inv @ (d.eta * smooth(s, d.delta, d.smoothing) + d.k_s * s)
        else:
            s = np.zeros(2)
            u = u_e
        if d.torque_limit_nm is not None:
            u = np.clip(u, -d.torque_limit_nm, d.torque_limit_nm)
        return u, u_e, s


def scenario_bounds(scen: Scenario, *, dt_s: float = 1e-3) -> DisturbanceBounds | None:
    """The disturbance bounds a scenario actually applies: max |xi(t)| and max |f_u(t)| over its run (2-norms).

    Sampled every ``dt_s`` over ``[0, duration]`` (the thesis' disturbances are
    sinusoids of at most 3 rad/s and t^2 chirps; 1 ms resolves their peaks to
    well under 0.1 %). ``rho`` keeps the declared 0.1. ``None`` when nothing is
    known beyond the declared bounds: no additive disturbance at all (only
    parameter variation or none), whose effect eq. 4.45 does not bound.
    """
    dist = scen.disturbances
    n = max(2, round(scen.duration_s / dt_s) + 1)
    ts = np.linspace(0.0, scen.duration_s, n)
    xi = max(float(np.linalg.norm(dist.matched(float(t)))) for t in ts)
    fu = max(float(np.linalg.norm(dist.unmatched(float(t)))) for t in ts)
    if xi == 0.0 and fu == 0.0:
        return None
    return DisturbanceBounds(matched=xi, unmatched=fu, rho=DisturbanceBounds().rho)


def scenario_eta_bound(d: OismcDesign, scen: Scenario) -> float | None:
    """Eq. 4.45's right-hand side for the disturbances ``scen`` applies (``None``: no additive disturbance)."""
    b = scenario_bounds(scen)
    return None if b is None else eta_lower_bound(d.g, d.plant.b, b)


def warn_if_eta_below_scenario_bound(d: OismcDesign, scen: Scenario) -> float | None:
    """Warn (``EtaBelowBoundWarning``) when ``d.eta`` is below eq. 4.45 for ``scen``'s actual disturbances.

    Returns the bound (``None`` for a non-sliding design or a scenario without additive disturbance).
    Case 4 triggers it: |xi| = 0.3 with eta = 0.2 gives a bound of 0.4 on the eq. 5.1 plant.
    """
    if not d.sliding:
        return None
    bound = scenario_eta_bound(d, scen)
    if bound is not None and d.eta < bound:
        b = scenario_bounds(scen)
        assert b is not None
        warnings.warn(
            f"{scen.name}: eta = {d.eta:g} is below the eq. 4.45 bound {bound:.4g} for this scenario's own "
            f"disturbances (max |xi| = {b.matched:.4g}, max |f_u| = {b.unmatched:.4g}, rho = {b.rho:g}): "
            f"{d.law} matched-disturbance rejection is not guaranteed",
            EtaBelowBoundWarning,
            stacklevel=2,
        )
    return bound


def _rk4_fixed(
    rhs_u: Callable[[float, FloatArray, FloatArray, FloatArray], FloatArray],
    ctrl: ContinuousController,
    y0: FloatArray,
    duration_s: float,
    step_s: float,
    hold_s: float | None,
    t_out: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float | None, FloatArray]:
    """Fixed-step RK4; returns (t, y, u, s) on ``t_out``, the fall time (None if it stayed up) and the
    torque applied at each step (n_steps + 1 rows).

    The control is computed at the start of every step (``hold_s`` None) or at multiples of ``hold_s``
    and held over it (ZOH); the recorded u, s are the held values. Holding it over the step, rather than
    re-evaluating it at the RK4 stages, is what lets an ideal switch show: stage-wise evaluation would
    flip it between stages and hide the switching from every recorded sample.
    """
    n_steps = round(duration_s / step_s)
    h = duration_s / n_steps
    per_hold = 1 if hold_s is None else max(1, round(hold_s / h))
    ys = np.empty((len(t_out), y0.size))
    us = np.empty((len(t_out), 2))
    ss = np.empty((len(t_out), 2))
    out_idx = np.clip(np.rint(t_out / h).astype(int), 0, n_steps)
    u_fine = np.zeros((n_steps + 1, 2))
    j = 0
    y = y0.copy()
    held: tuple[FloatArray, FloatArray, FloatArray] | None = None

    def law(t: float, yy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return ctrl.control(t, yy[:6], yy[6:])

    for i in range(n_steps + 1):
        t = i * h
        if held is None or i % per_hold == 0:
            held = law(t, y)
        while j < len(t_out) and out_idx[j] == i:
            u, _, s_ = held
            ys[j], us[j], ss[j] = y, u, s_
            j += 1
        if abs(float(y[0])) > FALL_TILT_RAD:
            return t_out[:j], ys[:j], us[:j], ss[:j], t, u_fine[:i]
        u_fine[i] = held[0]
        if i == n_steps:
            break
        u, u_e, _ = held
        k1 = rhs_u(t, y, u, u_e)
        k2 = rhs_u(t + h / 2, y + h / 2 * k1, u, u_e)
        k3 = rhs_u(t + h / 2, y + h / 2 * k2, u, u_e)
        k4 = rhs_u(t + h, y + h * k3, u, u_e)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(y)):
            return t_out[:j], ys[:j], us[:j], ss[:j], t, u_fine[: i + 1]
    return t_out[:j], ys[:j], us[:j], ss[:j], None, u_fine


def simulate(
    d: OismcDesign,
    scen: Scenario,
    *,
    dt_out_s: float = 0.01,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    method: Method | None = None,
    step_s: float = FIXED_STEP_S,
    hold_s: float | None = None,
) -> SimResult:
    """Run ``scen`` in closed loop with design ``d`` on ``d.plant``.

    Parameters
    ----------
    d, scen : the design and the scenario.
    dt_out_s : output grid step (s).
    rtol, atol : tolerances of the adaptive solver.
    method : ``"adaptive"`` or ``"fixed"`` (see the module docstring); ``None`` picks ``"fixed"`` for the
        'sign' smoothing or when ``hold_s`` is given, else ``"adaptive"``.
    step_s : fixed RK4 step (s).
    hold_s : zero-order-hold period of the control (s), fixed-step only; ``None`` = continuous.

    Raises
    ------
    SimulationDiverged
        when the robot falls (|tilt| > pi/2) or the solver fails.
    """
    if method is None:
        method = "fixed" if (hold_s is not None or (d.sliding and d.smoothing == "sign")) else "adaptive"
    if method not in ("adaptive", "fixed"):
        raise ParameterError(f"unknown integrator {method!r}; known: adaptive, fixed")
    if method == "fixed":
        if not (math.isfinite(step_s) and 0 < step_s <= dt_out_s):
            raise ParameterError(f"fixed step must be in (0, dt_out = {dt_out_s:g}] s, got {step_s:g}")
        if hold_s is not None and not (math.isfinite(hold_s) and hold_s >= step_s):
            raise ParameterError(f"hold period must be >= the fixed step {step_s:g} s, got {hold_s:g}")
    elif hold_s is not None:
        raise ParameterError("a hold period (sampled control) needs the fixed-step integrator")
    ctrl = ContinuousController(d, scen)
    plant = d.plant
    dist = scen.disturbances
    varies = dist.varies_params
    ga, gbm = ctrl.ga, ctrl.gbm
    name = d.law
    layer = d.delta if d.sliding else None

    def rhs_u(t: float, y: FloatArray, u: FloatArray, u_e: FloatArray) -> FloatArray:
        x = y[:6]
        p = dist.params(t, plant.params) if varies else None
        dx = plant.rhs(x, u + dist.matched(t), p)
        fu = dist.unmatched(t)
        dx[1] += fu[0]
        dx[3] += fu[1]
        dx[5] += fu[2]
        dzeta = ga @ x + gbm @ u_e
        return np.concatenate((dx, dzeta))

    n = round(scen.duration_s / dt_out_s) + 1
    t_eval = np.linspace(0.0, scen.duration_s, n)
    y0 = np.concatenate((ctrl.x0, np.zeros(2)))

    def refs_of(ts: FloatArray) -> FloatArray:
        return np.array([scen.setpoints.x_ref(float(t)) for t in ts])

    if method == "fixed":
        ts, ys, us, ss, fell, u_fine = _rk4_fixed(rhs_u, ctrl, y0, scen.duration_s, step_s, hold_s, t_eval)
        if fell is not None:
            raise SimulationDiverged(
                f"{scen.name} on {plant.name} with {name}: the robot fell (|tilt| > pi/2) at t = {fell:.3f} s"
            )
        t_fine = np.linspace(0.0, scen.duration_s, len(u_fine))
        return SimResult(scen.name, plant.name, name, ts, ys[:, :6], us, ss, refs_of(ts), layer, t_fine, u_fine)

    budget = [max(1000, int(MAX_RHS_EVALS_PER_S * scen.duration_s))]

    def rhs(t: float, y: FloatArray) -> FloatArray:
        budget[0] -= 1
        if budget[0] < 0:
            raise _SolverStalledError(t)
        u, u_e, _ = ctrl.control(t, y[:6], y[6:])
        return rhs_u(t, y, u, u_e)

    def fallen(t: float, y: FloatArray) -> float:
        return FALL_TILT_RAD - abs(float(y[0]))

    fallen.terminal = True  # type: ignore[attr-defined]
    # The relay law is stiff near s = 0 (gain eta/delta); cap the step so the
    # sliding variable is resolved instead of stepped over.
    from scipy.integrate import solve_ivp  # here: the HIL path imports this module for SimResult only

    try:
        sol = solve_ivp(
            rhs, (0.0, scen.duration_s), y0, t_eval=t_eval, rtol=rtol, atol=atol, events=fallen, max_step=0.02
        )
    except _SolverStalledError as exc:
        hint = (
            "the 'sign' smoothing switches too fast for the adaptive solver; use method='fixed' "
            "(twmr simulate picks it for --smoothing sign)"
            if d.sliding and d.smoothing == "sign"
            else "the closed loop is too stiff for the solver"
        )
        raise SimulationDiverged(
            f"{scen.name} on {plant.name} with {name}: the solver stalled at t = {exc.t:.3f} s ({hint})"
        ) from None
    if sol.status == 1 and len(sol.t_events[0]):
        raise SimulationDiverged(
            f"{scen.name} on {plant.name} with {name}: the robot fell (|tilt| > pi/2) at t = {sol.t_events[0][0]:.3f} s"
        )
    if sol.status != 0:
        raise SimulationDiverged(f"{scen.name} on {plant.name} with {name}: solver failed: {sol.message}")
    xs = sol.y[:6].T
    us = np.empty((len(sol.t), 2))
    ss = np.empty((len(sol.t), 2))
    for i, t in enumerate(sol.t):
        us[i], _, ss[i] = ctrl.control(float(t), xs[i], sol.y[6:, i])
    return SimResult(scen.name, plant.name, name, sol.t, xs, us, ss, refs_of(sol.t), layer)


def warn_if_eta_below_bounds_of(
    eta: float, plant_preset: str, scenario_names: Sequence[str], *, sliding: bool = True
) -> list[str]:
    """The eq. 4.45 check of ``warn_if_eta_below_scenario_bound`` for a design file's OISMC.

    For commands that hold a design file rather than an ``OismcDesign`` (``hil``, ``compare``):
    G = pinv(B) of ``plant_preset``'s design model. Warns once per offending scenario and returns their
    names (none for a non-sliding design).
    """
    if not sliding:
        return []
    b = preset_plant(plant_preset).b
    g: FloatArray = np.asarray(np.linalg.pinv(b), dtype=np.float64)
    offending = []
    for name in scenario_names:
        scen = scenario(name)
        bounds = scenario_bounds(scen)
        if bounds is None:
            continue
        bound = eta_lower_bound(g, b, bounds)
        if eta < bound:
            offending.append(name)
            warnings.warn(
                f"{name}: eta = {eta:g} is below the eq. 4.45 bound {bound:.4g} for this scenario's own "
                f"disturbances on {plant_preset} (max |xi| = {bounds.matched:.4g}, max |f_u| = "
                f"{bounds.unmatched:.4g}, rho = {bounds.rho:g}): matched-disturbance rejection is not guaranteed",
                EtaBelowBoundWarning,
                stacklevel=2,
            )
    return offending


def warn_design_eta(df: DesignFile, plant_preset: str | None, scenario_names: Sequence[str]) -> list[str]:
    """``warn_if_eta_below_bounds_of`` for a ``twmr.control.designfile.DesignFile`` (its eta, plant, sliding flag).

    ``plant_preset`` overrides the design's plant (``None``: the design's). Each scenario runs with its own
    nominal law, but the OISMC's G = pinv(B) and hence eq. 4.45 do not depend on it.
    """
    preset = plant_preset or str(df.plant)
    return warn_if_eta_below_bounds_of(float(df.eta), preset, scenario_names, sliding=bool(df.sliding))
