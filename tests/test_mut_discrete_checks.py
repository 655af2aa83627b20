"""What the mutation run of twmr.control.discrete found unpinned: the setpoint-column check of a discrete design
(its relative tolerance, both matrices, the message), the edges and messages of discretise's refusals, and that
discrete_design hands its weights and poles to the continuous design too."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twmr.control import design as dmod
from twmr.control.discrete import TS_MAX_S, TS_MIN_S, DiscreteDesign, discrete_design, discretise
from twmr.errors import DesignError, ParameterError, UsageError
from twmr.sim.plant import plant

TS = 0.005
DD = discrete_design(plant("table-5.1"), TS)


def _with(g_col_value: float, col: int, *, phi_col_kick: float = 0.0) -> DiscreteDesign:
    """DD rebuilt with G[0, col] set (and Phi's column col exactly e_col, plus an optional kick in row 1)."""
    g = DD.cont.g.copy()
    g[0, col] = g_col_value
    phi = DD.phi.copy()
    phi[:, col] = 0.0
    phi[col, col] = 1.0
    phi[1, col] += phi_col_kick
    cont = dataclasses.replace(DD.cont, g=g)
    return DiscreteDesign(cont, TS, phi, DD.gam, DD.k, DD.method, DD.lqr_weights)


@pytest.mark.parametrize(("col", "name"), [(2, "position"), (4, "yaw")])
def test_a_setpoint_column_within_1e_9_of_the_largest_g_entry_is_round_off_and_cleaned(col: int, name: str) -> None:
    scale = max(float(np.abs(DD.cont.g).max()), 1.0)
    assert scale > 1.0  # the tolerance is relative to G here, not the floor of 1
    ok = _with(1e-9 * scale, col)
    assert ok.g[0, col] == 0.0 and ok.g_phi[0, col] == 0.0
    with pytest.raises(
        DesignError,
        match=rf"^G or G Phi has a non-zero {name} column: setpoint changes would kick the sliding surface$",
    ):
        _with(1.01e-9 * scale, col)


def test_the_tolerance_floor_is_one_for_a_small_g() -> None:
    g = DD.cont.g * (0.5 / float(np.abs(DD.cont.g).max()))  # largest entry 0.5: the floor 1 applies
    phi = DD.phi.copy()
    phi[:, 2] = 0.0
    phi[2, 2] = 1.0

    def build(value: float) -> DiscreteDesign:
        g2 = g.copy()
        g2[0, 2] = value
        return DiscreteDesign(dataclasses.replace(DD.cont, g=g2), TS, phi, DD.gam, DD.k, "discrete", "sampled")

    build(1e-9)
    with pytest.raises(DesignError, match="non-zero position column"):
        build(1.5e-9)


def test_a_setpoint_column_of_g_phi_alone_is_refused() -> None:
    # G's position column is zero but Phi's is not e_2: G Phi would feed the position error into s.
    with pytest.raises(DesignError, match=r"non-zero position column"):
        _with(0.0, 2, phi_col_kick=1.0)


def test_the_disturbance_estimate_is_off_unless_asked() -> None:
    assert discretise(DD.cont, TS).disturbance_estimate is False
    assert discretise(DD.cont, TS, disturbance_estimate=True).disturbance_estimate is True


def test_the_sample_time_range_takes_its_ends_with_a_picosecond_of_slack() -> None:
    assert discretise(DD.cont, TS_MIN_S - 1e-12).ts_s == TS_MIN_S - 1e-12
    assert discretise(DD.cont, TS_MAX_S + 1e-12).ts_s == TS_MAX_S + 1e-12
    for ts, shown in ((0.025, "25"), (0.0005, "0.5")):
        with pytest.raises(ParameterError, match=rf"^sample time Ts = {shown} ms is outside the supported 1-20 ms$"):
            discretise(DD.cont, ts)


def test_discretise_names_the_known_methods_and_weightings() -> None:
    with pytest.raises(UsageError, match=r"^unknown discretisation method 'tustin'; known: discrete, emulated$"):
        discretise(DD.cont, TS, method="tustin")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"^unknown LQR weight discretisation 'simpson'; known: sampled, euler$"):
        discretise(DD.cont, TS, lqr_weights="simpson")  # type: ignore[arg-type]


def test_discrete_design_gives_its_weights_and_poles_to_the_continuous_design_too() -> None:
    pl = plant("table-5.1")
    # Emulated: the discrete K is the continuous one, so it shows what the continuous design was given.
    r = (4.0, 4.0)
    np.testing.assert_allclose(discrete_design(pl, TS, method="emulated", r=r).k, dmod.lqr_gain(pl.a, pl.b, r=r))
    q = (1.0,) * 6
    np.testing.assert_allclose(discrete_design(pl, TS, method="emulated", q=q).k, dmod.lqr_gain(pl.a, pl.b, q=q))
    poles = (-2.0, -2.5, -3.0, -3.5, -4.0, -4.5)
    dd = discrete_design(pl, TS, nominal="place", method="emulated", poles=poles)
    np.testing.assert_allclose(dd.cont.k, dmod.place_gain(pl.a, pl.b, poles))


def test_the_default_discrete_lqr_is_dlqr_on_the_sampled_cost_with_its_cross_term() -> None:
    import control

    from twmr.control.discrete import sampled_lqr_weights

    pl = plant("table-5.1")
    dd = discretise(DD.cont, TS)  # built here, not at import: the design under test is this call's
    qd, rd, nd = sampled_lqr_weights(pl.a, pl.b, np.diag(dmod.THESIS_Q), np.diag(dmod.THESIS_R), TS)
    expected, _, _ = control.dlqr(dd.phi, dd.gam, qd, rd, nd)
    np.testing.assert_allclose(dd.k, expected, rtol=1e-9)
    assert dd.lqr_weights == "sampled"
    without_cross, _, _ = control.dlqr(dd.phi, dd.gam, qd, rd)
    assert not np.allclose(dd.k, without_cross, rtol=1e-9, atol=0.0)
    euler = discrete_design(pl, TS, lqr_weights="euler").k
    assert not np.allclose(dd.k, euler, rtol=1e-6, atol=0.0)


def test_a_g_column_is_refused_even_where_g_phi_is_clean() -> None:
    # Phi's position column in the null space of G: G Phi's column is 0, G's is not; the G check alone refuses.
    scale = max(float(np.abs(DD.cont.g).max()), 1.0)
    null = np.linalg.svd(DD.cont.g)[2][-1]  # a unit vector with G @ null = 0
    g = DD.cont.g.copy()
    g[0, 2] = 1.01e-9 * scale
    phi = DD.phi.copy()
    phi[:, 2] = null
    with pytest.raises(DesignError, match="non-zero position column"):
        DiscreteDesign(dataclasses.replace(DD.cont, g=g), TS, phi, DD.gam, DD.k, "discrete", "sampled")


def test_discretise_names_an_unknown_nominal_law() -> None:
    cont = dataclasses.replace(DD.cont, nominal="pid")
    with pytest.raises(UsageError, match=r"^unknown nominal controller 'pid'; known: lqr, place$"):
        discretise(cont, TS)


def test_a_marginally_stable_discrete_loop_is_refused() -> None:
    # A = 0 and K = 0: Phi = I exactly, every eigenvalue of Phi - Gam K is 1.0: not asymptotically stable.
    pl = dataclasses.replace(DD.cont.plant, a=np.zeros((6, 6)))
    cont = dataclasses.replace(DD.cont, plant=pl, k=np.zeros((2, 6)))
    with pytest.raises(
        DesignError,
        match=r"^the discrete nominal loop is unstable at Ts = 5 ms: max \|eig\(Phi - Gam K\)\| = 1\.000000 >= 1 "
        r"\(emulated lqr\)$",
    ):
        discretise(cont, TS, method="emulated")
