"""Closed-loop simulation: s(0) = 0, ideal sliding, matched-disturbance rejection, falling, CSV output."""

from __future__ import annotations

import csv
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from twmr.control.design import EtaBelowBoundWarning, design
from twmr.errors import SimulationDiverged
from twmr.report.tables import compare
from twmr.sim.continuous import (
    ContinuousController,
    SimResult,
    scenario_bounds,
    simulate,
    warn_if_eta_below_scenario_bound,
)
from twmr.sim.disturbances import Disturbances
from twmr.sim.metrics import evaluate
from twmr.sim.plant import INPUT_NAMES, STATE_NAMES, plant
from twmr.sim.scenarios import SCENARIOS, scenario


@pytest.fixture(autouse=True)
def _quiet_eta_warning() -> None:
    # The thesis eta = 0.2 is below the eq. 4.45 bound on table-5.1; that warning is tested in test_design.
    warnings.simplefilter("ignore", EtaBelowBoundWarning)


@pytest.mark.parametrize("preset", ["thesis-eq-5.1", "table-5.1"])
def test_sliding_variable_starts_at_zero_for_any_initial_state(preset: str, rng: np.random.Generator) -> None:
    d = design(plant(preset))
    for _ in range(20):
        x0 = tuple(float(v) for v in rng.uniform(-0.5, 0.5, 6))
        ctrl = ContinuousController(d, replace(scenario("case1-all-states"), x0=x0))
        _, _, s = ctrl.control(0.0, np.array(x0), np.zeros(2))
        np.testing.assert_array_equal(s, np.zeros(2))


@pytest.mark.parametrize("preset", ["thesis-eq-5.1", "table-5.1"])
def test_simulated_sliding_variable_is_zero_at_the_first_sample(preset: str) -> None:
    r = simulate(design(plant(preset)), scenario("case3-matched"))
    np.testing.assert_array_equal(r.s[0], np.zeros(2))
    assert r.plant == preset and r.controller == "oismc"


def test_without_disturbance_on_the_design_model_oismc_is_exactly_the_nominal_law() -> None:
    # No reaching phase: s stays 0, u_s = 0, and the trajectory is the LQR one.
    pl = plant("thesis-eq-5.1")
    clean = replace(scenario("case3-matched"), disturbances=Disturbances())
    oismc = simulate(design(pl), clean)
    lqr = simulate(design(pl, sliding=False), clean)
    assert np.abs(oismc.s).max() < 1e-12
    np.testing.assert_allclose(oismc.x, lqr.x, atol=1e-12)


def test_oismc_rejects_the_matched_disturbance_that_lqr_feels() -> None:
    pl = plant("thesis-eq-5.1")
    scen = scenario("case3-matched")
    nominal = simulate(design(pl, sliding=False), replace(scen, disturbances=Disturbances()))
    oismc = simulate(design(pl), scen)
    lqr = simulate(design(pl, sliding=False), scen)
    dev_oismc = np.abs(oismc.x - nominal.x).max(axis=0)
    dev_lqr = np.abs(lqr.x - nominal.x).max(axis=0)
    # OISMC stays on the undisturbed nominal trajectory; LQR is pushed off it (measured: 30x position, 24x yaw).
    for i in (2, 4):
        assert dev_oismc[i] < 0.1 * dev_lqr[i], STATE_NAMES[i]


def test_case3_matched_iae_of_position_and_yaw_is_clearly_lower_with_oismc() -> None:
    cmp = compare(scenario("case3-matched"), plant("thesis-eq-5.1"), ["oismc", "lqr"])
    oismc, lqr = (r.metrics.states for r in cmp.runs)
    # Measured: position 0.372 vs 0.497 (0.75x), yaw 0.106 vs 0.328 (0.32x).
    assert oismc["position"].iae < 0.85 * lqr["position"].iae
    assert oismc["yaw"].iae < 0.5 * lqr["yaw"].iae
    # And the LQR yaw does not settle in the 2 % band: the disturbance keeps it swinging.
    assert lqr["yaw"].step is not None and lqr["yaw"].step.settling_time_s is None
    assert oismc["yaw"].step is not None and oismc["yaw"].step.settling_time_s is not None


def test_case4_runs_pole_placement_under_the_sliding_term() -> None:
    cmp = compare(scenario("case4-place"), plant("thesis-eq-5.1"), ["oismc", "place"])
    assert [r.design.nominal for r in cmp.runs] == ["place", "place"]
    assert [r.design.sliding for r in cmp.runs] == [True, False]
    assert cmp.runs[0].metrics.states["yaw"].iae < cmp.runs[1].metrics.states["yaw"].iae


@pytest.mark.parametrize("name", ["case2-matched", "case3-unmatched", "case3-params"])
def test_disturbed_thesis_scenarios_stay_upright_on_the_nonlinear_plant(name: str) -> None:
    r = simulate(design(plant("table-5.1")), scenario(name))
    assert r.t[-1] == pytest.approx(SCENARIOS[name].duration_s)
    assert np.abs(r.x[-100:, 0]).max() < 0.05


def test_a_falling_robot_is_reported_with_the_time_it_fell() -> None:
    d = design(plant("thesis-eq-5.1"), torque_limit_nm=1.0)
    with pytest.raises(SimulationDiverged, match=r"case1-tilt-large.*fell \(\|tilt\| > pi/2\) at t = \d"):
        simulate(d, scenario("case1-tilt-large"))


def test_the_discontinuous_sign_law_stalls_the_adaptive_solver_with_a_clear_error_instead_of_hanging() -> None:
    d = design(plant("thesis-eq-5.1"), smoothing="sign")
    with pytest.raises(SimulationDiverged, match=r"solver stalled at t = .*'sign' smoothing.*method='fixed'"):
        simulate(d, replace(scenario("case3-matched"), duration_s=1.0), method="adaptive")


def _short(name: str, duration_s: float = 2.0):  # type: ignore[no-untyped-def]
    return replace(scenario(name), duration_s=duration_s)


def test_the_sign_law_runs_on_the_fixed_step_path_and_chatters_at_the_step_rate() -> None:
    scen = _short("case3-matched")
    sign = evaluate(simulate(design(plant("thesis-eq-5.1"), smoothing="sign"), scen))
    relay = evaluate(simulate(design(plant("thesis-eq-5.1"), smoothing="relay"), scen, method="fixed"))
    # The ideal switch flips at up to 1 / (2 x 0.2 ms) per direction; the relay hardly ever reverses.
    assert sign.reversals_per_s > 1000
    assert relay.reversals_per_s < 5
    assert sign.chattering > 100 * relay.chattering


def test_a_sampled_sign_law_chatters_at_most_once_per_sample() -> None:
    hold = 0.005
    r = simulate(design(plant("thesis-eq-5.1"), smoothing="sign"), _short("case3-matched"), hold_s=hold)
    m = evaluate(r)
    assert 0.5 / hold < m.reversals_per_s <= 1 / hold + 1e-9
    # The torque is piecewise constant over each 5 ms sample.
    assert r.u_fine is not None
    per = round(hold / 2e-4)
    blocks = r.u_fine[: per * (len(r.u_fine) // per)].reshape(-1, per, 2)
    np.testing.assert_array_equal(blocks, np.repeat(blocks[:, :1], per, axis=1))


def test_fixed_step_relay_run_matches_the_adaptive_solver() -> None:
    d = design(plant("thesis-eq-5.1"))
    a = simulate(d, scenario("case3-matched"))
    f = simulate(d, scenario("case3-matched"), method="fixed")
    np.testing.assert_allclose(f.x, a.x, atol=2e-3)


def test_conventional_smc_has_a_reaching_phase_that_oismc_does_not() -> None:
    cmp = compare(scenario("case3-matched"), plant("thesis-eq-5.1"), ["oismc", "smc", "lqr"])
    m = {r.name: r.metrics for r in cmp.runs}
    smc, oismc = m["smc"].sliding, m["oismc"].sliding
    assert smc is not None and oismc is not None and m["lqr"].sliding is None
    assert oismc.initial_abs == 0.0 and oismc.reaching_time_s == 0.0
    assert smc.initial_abs > 10 * smc.boundary_layer
    assert 0.1 < smc.reaching_time_s < 1.0  # type: ignore[operator]
    # Once reached, the boundary layer holds.
    assert smc.max_abs_after_reaching is not None and smc.max_abs_after_reaching <= 1.05 * smc.boundary_layer


def test_smc_surface_is_the_kernel_of_the_lqr_gain_normalised_to_gb_identity() -> None:
    d = design(plant("thesis-eq-5.1"), surface="state")
    np.testing.assert_allclose(d.g @ d.plant.b, np.eye(2), atol=1e-12)
    # Same kernel as K: G = M K for an invertible M.
    m = d.g @ np.linalg.pinv(d.k)
    np.testing.assert_allclose(m @ d.k, d.g, atol=1e-9)
    # On s = 0 the equivalent control leaves stable reduced dynamics (four stable, two zero eigenvalues).
    a_eq = (np.eye(6) - d.plant.b @ d.gb_inv @ d.g) @ d.plant.a
    ev = np.sort(np.linalg.eigvals(a_eq).real)
    assert np.all(ev[:4] < -1.0) and np.allclose(ev[4:], 0.0, atol=1e-9)
    assert d.law == "smc"


def test_smc_law_is_eq_4_6_with_the_proportional_term() -> None:
    d = design(plant("thesis-eq-5.1"), surface="state")
    scen = scenario("case3-matched")
    ctrl = ContinuousController(d, scen)
    x = np.array([0.1, -0.2, 0.3, 0.1, -0.1, 0.05])
    u, _, s = ctrl.control(0.0, x, np.zeros(2))
    np.testing.assert_allclose(s, d.g @ x)
    phi = s / (np.linalg.norm(s) + d.delta)
    expected = -d.gb_inv @ (d.g @ d.plant.a @ x + d.eta * phi + d.k_s * s)
    np.testing.assert_allclose(u, expected, atol=1e-12)


def test_case4_disturbance_is_above_its_own_eq_4_45_bound_and_warns() -> None:
    d = design(plant("thesis-eq-5.1"), nominal="place")
    b = scenario_bounds(scenario("case4-place"))
    assert b is not None and b.matched == pytest.approx(0.3, rel=1e-6) and b.unmatched == 0.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bound = warn_if_eta_below_scenario_bound(d, scenario("case4-place"))
    assert bound == pytest.approx(0.4, rel=1e-6)
    assert any(issubclass(w.category, EtaBelowBoundWarning) and "case4-place" in str(w.message) for w in caught)


def test_case3_matched_disturbance_is_within_its_bound_and_does_not_warn() -> None:
    d = design(plant("thesis-eq-5.1"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", EtaBelowBoundWarning)
        bound = warn_if_eta_below_scenario_bound(d, scenario("case3-matched"))
    assert bound == pytest.approx(0.15, rel=1e-6)
    assert scenario_bounds(scenario("case1-rates")) is None


def test_torque_limit_saturates_the_applied_torque() -> None:
    r = simulate(design(plant("thesis-eq-5.1"), torque_limit_nm=1.0), scenario("case3-matched"))
    assert np.abs(r.u).max() <= 1.0 + 1e-12
    assert np.abs(r.u).max() == pytest.approx(1.0)


def test_output_is_on_the_fixed_grid() -> None:
    r = simulate(design(plant("thesis-eq-5.1")), replace(scenario("case1-rates"), duration_s=2.0), dt_out_s=0.05)
    np.testing.assert_allclose(r.t, np.linspace(0.0, 2.0, 41))
    assert r.x.shape == (41, 6) and r.u.shape == (41, 2) and r.s.shape == (41, 2) and r.x_ref.shape == (41, 6)


def test_csv_is_tidy_and_round_trips(tmp_path: Path) -> None:
    r: SimResult = simulate(design(plant("thesis-eq-5.1")), replace(scenario("case3-matched"), duration_s=1.0))
    path = tmp_path / "run.csv"
    r.write_csv(path)
    with path.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["# scenario", "case3-matched", "plant", "thesis-eq-5.1", "controller", "oismc"]
    assert rows[1] == ["t_s", *STATE_NAMES, *INPUT_NAMES, "s1", "s2", "position_ref", "yaw_ref"]
    data = np.array(rows[2:], dtype=float)
    assert data.shape == (len(r.t), 1 + 6 + 2 + 2 + 2)
    np.testing.assert_allclose(data[:, 1:7], r.x, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(data[:, 7:9], r.u, rtol=1e-8, atol=1e-12)
