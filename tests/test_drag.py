"""Drag models (paper eqs 5-8) against independently computed references.

References are computed here from the textbook forms (drag coefficient C_d, then
D = 0.75 C_d rho_g |u| / (rho_p d); Ergun as printed in eq. 7; the fixed-bed force balance as a
quadratic in U), not from the module's own rearranged formulas.
"""
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from fempic.models.drag import (DRAG, drag_update, drag_update_exact,
                                minimum_fluidisation_velocity, reynolds, terminal_velocity)

# the paper's materials: glass beads in air
D50, RHO_P, RHO_G, MU_G, EPS_CP, G = 106.7e-6, 2474.0, 1.2, 1.8e-5, 0.60, 9.81


def cd_wenyu(Re, eps_g):
    """Eq. (6) as printed: C_d from Re (textbook Schiller-Naumann branch), times eps_g^-2.65."""
    if Re < 0.5:
        cd = 24.0 / Re
    elif Re <= 1000.0:
        cd = 24.0 / Re * (1.0 + 0.15 * Re ** 0.687)
    else:
        cd = 0.44
    return cd * eps_g ** -2.65


def d_wenyu_ref(eps_g, slip):
    Re = RHO_G * slip * D50 / MU_G
    return 0.75 * cd_wenyu(Re, eps_g) * RHO_G * slip / (RHO_P * D50)      # eq. (5)


def d_ergun_ref(eps_g, slip):
    Re = RHO_G * slip * D50 / MU_G
    return (180.0 * (1 - eps_g) / (eps_g * Re) + 2.0) * RHO_G * slip / (RHO_P * D50)   # eq. (7)


def slip_for(Re):
    return Re * MU_G / (RHO_G * D50)


@pytest.mark.parametrize("Re", [0.2, 0.5, 4.3, 50.0, 999.0, 1000.0, 3000.0])
@pytest.mark.parametrize("eps_g", [1.0, 0.8, 0.45])
def test_wenyu_branches_match_cd_form(Re, eps_g):
    wy = DRAG.create("wenyu")
    u = slip_for(Re)
    assert reynolds(u, D50, RHO_G, MU_G) == pytest.approx(Re, rel=1e-12)
    # the module evaluates 18 mu/(rho_p d^2) f(Re) eps_g^-2.65; the reference goes through C_d:
    # the two are algebraically identical, so only rounding (1e-12) separates them
    assert float(wy(eps_g, u, D50, RHO_G, MU_G, RHO_P, EPS_CP)) == pytest.approx(
        d_wenyu_ref(eps_g, u), rel=1e-12)


def test_wenyu_vectorised_and_finite_at_zero_slip():
    wy = DRAG.create("wenyu")
    eps_g = np.array([1.0, 0.8, 0.6, 0.45])
    u = np.array([slip_for(0.2), slip_for(20.0), slip_for(2000.0), 0.0])
    D = wy(eps_g, u, D50, RHO_G, MU_G, RHO_P, EPS_CP)
    assert D.shape == (4,)
    ref = [d_wenyu_ref(e, s) for e, s in zip(eps_g[:3], u[:3])]
    np.testing.assert_allclose(D[:3], ref, rtol=1e-12)
    # slip -> 0: the Stokes limit 18 mu / (rho_p d^2) eps_g^-2.65 (C_d Re / 24 -> 1)
    assert D[3] == pytest.approx(18 * MU_G / (RHO_P * D50 ** 2) * 0.45 ** -2.65, rel=1e-12)


@pytest.mark.parametrize("eps_g,Re", [(0.41, 0.05), (0.45, 3.0), (0.5, 200.0)])
def test_ergun_matches_eq7(eps_g, Re):
    er = DRAG.create("ergun")
    u = slip_for(Re)
    assert float(er(eps_g, u, D50, RHO_G, MU_G, RHO_P, EPS_CP)) == pytest.approx(
        d_ergun_ref(eps_g, u), rel=1e-12)


def test_ergun_finite_at_zero_slip():
    er = DRAG.create("ergun")
    D0 = float(er(0.41, 0.0, D50, RHO_G, MU_G, RHO_P, EPS_CP))
    # limit of eq. (7) as |u| -> 0: only the viscous 180 eps_p mu / (eps_g rho_p d^2) remains
    assert D0 == pytest.approx(180 * 0.59 * MU_G / (0.41 * RHO_P * D50 ** 2), rel=1e-12)
    assert D0 == pytest.approx(d_ergun_ref(0.41, 1e-9), rel=1e-6)


def test_blend_branches_and_continuity():
    we = DRAG.create("wenyu_ergun")
    u = slip_for(3.0)
    args = (u, D50, RHO_G, MU_G, RHO_P, EPS_CP)
    lo, hi = 0.75 * EPS_CP, 0.85 * EPS_CP
    # outside the band: the pure models
    assert float(we(1 - 0.3, *args)) == pytest.approx(d_wenyu_ref(0.7, u), rel=1e-12)
    assert float(we(1 - 0.58, *args)) == pytest.approx(d_ergun_ref(0.42, u), rel=1e-12)
    # in the middle of the band: the average of the two (linear weight 1/2)
    mid = 0.5 * (lo + hi)
    assert float(we(1 - mid, *args)) == pytest.approx(
        0.5 * (d_wenyu_ref(1 - mid, u) + d_ergun_ref(1 - mid, u)), rel=1e-12)
    # continuity at both edges: across a 2e-9 jump in eps_p the coefficient changes by
    # O(1e-9) relative (its eps-derivative is O(1..10) relative), not by the D_2 - D_1 gap
    # (a factor ~1.2-2 here) that the printed, negative weight would produce
    for edge in (lo, hi):
        a = float(we(1 - (edge - 1e-9), *args))
        b = float(we(1 - (edge + 1e-9), *args))
        assert abs(b - a) / a < 1e-7
    gap = abs(d_ergun_ref(1 - lo, u) - d_wenyu_ref(1 - lo, u)) / d_wenyu_ref(1 - lo, u)
    assert gap > 0.1     # the continuity check above is not trivially satisfied


def test_terminal_velocity_single_bead():
    # independent reference: 0.75 C_d rho_g v^2 / (rho_p d) = g (1 - rho_g / rho_p), with the
    # textbook C_d (eps_g = 1), solved here by brentq
    g_eff = G * (1 - RHO_G / RHO_P)

    def f(v):
        Re = RHO_G * v * D50 / MU_G
        return 0.75 * cd_wenyu(Re, 1.0) * RHO_G * v * v / (RHO_P * D50) - g_eff

    v_ref = brentq(f, 1e-6, 10.0, xtol=1e-14)
    for name in ("wenyu", "wenyu_ergun"):   # eps_p = 0: the blend is pure WenYu
        v_t = terminal_velocity(name, D50, RHO_P, RHO_G, MU_G, g=G)
        assert v_t == pytest.approx(v_ref, rel=1e-10)
    Re_t = RHO_G * v_t * D50 / MU_G
    # paper.md quotes 0.605 m/s and Re ~ 4.3 (3 and 2 significant digits)
    assert v_t == pytest.approx(0.605, abs=0.0005)
    assert Re_t == pytest.approx(4.3, abs=0.05)
    # Stokes' law (18 mu / (rho_p d^2) v = g_eff) overestimates it: ~0.852 m/s
    v_stokes = g_eff * RHO_P * D50 ** 2 / (18 * MU_G)
    assert v_stokes == pytest.approx(0.852, abs=0.001)
    assert v_t < 0.75 * v_stokes


def test_minimum_fluidisation_velocity_ergun_branch():
    eps_p = 0.59
    eps_g = 1 - eps_p
    # independent reference: the fixed-bed balance of paper.md as a quadratic in U,
    # 2 rho_g eps_p / (eps_g^3 d) U^2 + 180 mu eps_p^2 / (eps_g^3 d^2) U = eps_p (rho_p - rho_g) g
    a = 2 * RHO_G * eps_p / (eps_g ** 3 * D50)
    b = 180 * MU_G * eps_p ** 2 / (eps_g ** 3 * D50 ** 2)
    c = -eps_p * (RHO_P - RHO_G) * G
    U_ref = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    for name in ("ergun", "wenyu_ergun"):   # eps_p = 0.59 > 0.85 eps_cp: the Ergun branch
        U = minimum_fluidisation_velocity(name, D50, RHO_P, RHO_G, MU_G, eps_p=eps_p,
                                          eps_cp=EPS_CP, g=G)
        assert U == pytest.approx(U_ref, rel=1e-9)
    assert U == pytest.approx(9.9e-3, abs=0.05e-3)   # paper.md: "about 9.9 mm/s"


def test_drag_update_backward_euler_and_exact():
    rng = np.random.default_rng(3)
    n = 50
    v_p = rng.normal(size=(n, 2))
    v_g = rng.normal(size=(n, 2))
    D = 10 ** rng.uniform(-3, 5, size=n)
    D[0] = 0.0
    a = np.array([0.0, -9.81])
    dt = 5e-4
    v_be = drag_update(v_p, v_g, D, a, dt)
    # it solves the implicit equation (v_new - v_p)/dt = D (v_g - v_new) + a
    np.testing.assert_allclose((v_be - v_p) / dt, D[:, None] * (v_g - v_be) + a,
                               rtol=1e-9, atol=1e-9 * np.max(D))
    # the exact update equals the analytic solution of the linear ODE, v_inf + (v0 - v_inf) e^-Dt
    v_ex = drag_update_exact(v_p, v_g, D, a, dt)
    Dp = D[1:, None]
    v_inf = v_g[1:] + a / Dp
    np.testing.assert_allclose(v_ex[1:], v_inf + (v_p[1:] - v_inf) * np.exp(-Dp * dt),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(v_ex[0], v_p[0] + a * dt, rtol=1e-14)     # D = 0: free flight
    # stiff limit D dt >> 1: both land on the local equilibrium v_g + a/D without overshoot
    Dbig = np.full(n, 1e8)
    for upd in (drag_update, drag_update_exact):
        v = upd(v_p, v_g, Dbig, a, dt)
        np.testing.assert_allclose(v, v_g + a / 1e8, atol=1e-4 * np.abs(v_p - v_g).max())


def test_drag_errors_name_key_value_and_allowed():
    with pytest.raises(ValueError) as err:
        DRAG.create("schiller")
    msg = str(err.value)
    assert "drag.model" in msg and "schiller" in msg
    for name in DRAG.models:
        assert name in msg
    with pytest.raises(ValueError, match=r"drag\.c0 .*allowed: .*a, b"):
        DRAG.create("ergun", c0=1.0)
    with pytest.raises(ValueError, match="drag.low"):
        DRAG.create("wenyu_ergun", low=0.9, high=0.8)
    # coefficients reach the model: Ergun's 150 instead of 180 scales the viscous term
    er150 = DRAG.create({"model": "ergun", "a": 150.0})
    assert float(er150(0.4, 0.0, D50, RHO_G, MU_G, RHO_P, EPS_CP)) == pytest.approx(
        150 / 180 * float(DRAG.create("ergun")(0.4, 0.0, D50, RHO_G, MU_G, RHO_P, EPS_CP)))
