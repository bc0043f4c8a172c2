"""Harris-Crighton particle stress (paper eq. 9): values, derivative, inverse; registries."""
import numpy as np
import pytest

from fempic.models.packing import correction_velocity, packing_coefficient
from fempic.models.stress import STRESS, HarrisCrighton
from fempic.registry import family

P_S, BETA, ZETA, EPS_CP = 100.0, 3.0, 1e-7, 0.60      # Table 3


@pytest.fixture
def hc():
    return HarrisCrighton(P_S, BETA, ZETA, EPS_CP)


def test_tau_hand_values(hc):
    # by hand: p_s e^3 / (eps_cp - e) below packing, p_s e^3 / (zeta (1 - e)) beyond
    cases = {0.0: 0.0,
             0.5: 100 * 0.125 / 0.1,                 # 125 Pa (paper.md's table)
             0.55: 100 * 0.55 ** 3 / 0.05,           # 332.75 Pa
             0.59: 100 * 0.59 ** 3 / 0.01,           # 2053.79 Pa
             0.599: 100 * 0.599 ** 3 / 0.001,        # 2.149e4 Pa
             0.60: 100 * 0.216 / (1e-7 * 0.4),       # 5.4e8 Pa: the zeta branch at eps_cp
             0.70: 100 * 0.343 / (1e-7 * 0.3)}
    for e, ref in cases.items():
        assert float(hc.tau(e)) == pytest.approx(ref, rel=1e-13, abs=0.0)
    assert float(hc.tau(-0.01)) == 0.0                # filter undershoot: no stress
    # vectorised
    np.testing.assert_allclose(hc.tau(np.array(list(cases))), list(cases.values()), rtol=1e-13)


def test_dtau_hand_values_and_finite_difference(hc):
    # by hand at 0.5: 100 (3 * 0.25 / 0.1 + 0.125 / 0.01) = 2000 Pa (paper.md: 2.0e3)
    assert float(hc.dtau(0.5)) == pytest.approx(2000.0, rel=1e-13)
    # zeta branch at 0.7: 100 (3 * 0.49 / (1e-7 * 0.3) + 0.343 / (1e-7 * 0.09))
    assert float(hc.dtau(0.7)) == pytest.approx(
        100 * (3 * 0.49 / 3e-8 + 0.343 / 9e-9), rel=1e-13)
    # central differences in both branches, away from the kink at eps_s; step 1e-7 relative
    # to the distance from the singularity keeps the O(h^2) truncation below 1e-9 relative
    e = np.concatenate([np.linspace(0.05, 0.59, 30), [0.595, 0.599, 0.5999],
                        np.linspace(0.6001, 0.95, 20)])
    dist = np.where(e < hc.eps_s, hc.eps_cp - e, 1 - e)
    h = 1e-5 * np.minimum(dist, e)
    fd = (hc.tau(e + h) - hc.tau(e - h)) / (2 * h)
    np.testing.assert_allclose(hc.dtau(e), fd, rtol=1e-7)


def test_eps_of_tau_inverts_tau(hc):
    # a grid through both branches, including the kink eps_s and points just around it
    e = np.concatenate([np.linspace(0.0, 0.5999, 4001), np.linspace(0.5999, 0.99, 2001),
                        [hc.eps_s, np.nextafter(hc.eps_s, 0), np.nextafter(hc.eps_s, 1),
                         0.6, 1e-6, 0.9999]])
    t = hc.tau(e)
    back = hc.eps_of_tau(t)
    assert np.max(np.abs(back - e)) < 1e-12
    # and the other way round on a log grid of stresses from 1e-12 Pa to 1e11 Pa
    # (near eps_cp tau is ill-conditioned, d ln(tau)/d eps ~ 1/(eps_cp - eps) ~ 1e8: a
    # rounding of eps by 1e-16 changes tau by 1e-8 relative, so the tolerance allows eps an
    # error of ~10 ulp (2e-15) times that condition number)
    t = np.logspace(-12, 11, 3001)
    e = hc.eps_of_tau(t)
    cond = hc.dtau(e) / t
    assert np.all(np.abs(hc.tau(e) - t) / t <= 1e-12 + 2e-15 * cond)
    assert np.all(np.diff(e) > 0)      # monotone
    assert hc.eps_of_tau(0.0) == 0.0 and hc.eps_of_tau(-5.0) == 0.0
    assert hc.eps_of_tau(np.zeros((2, 3))).shape == (2, 3)
    assert np.all(hc.eps_of_tau(t) < 1.0)


@pytest.mark.parametrize("p_s,beta,eps_cp", [(1.0, 2.0, 0.52), (8.0, 3.0, 0.62),
                                              (100.0, 5.0, 0.68), (3.0, 0.5, 0.64)])
def test_eps_of_tau_inverts_over_the_papers_parameter_ranges(p_s, beta, eps_cp):
    # the parameter studies: p_s 1-100, beta 2-5, eps_cp 0.52-0.68 (and a beta < 1)
    st = HarrisCrighton(p_s, beta, ZETA, eps_cp)
    e = np.concatenate([np.linspace(0.0, 0.999, 5001), [st.eps_s, eps_cp]])
    assert np.max(np.abs(st.eps_of_tau(st.tau(e)) - e)) < 1e-12


def test_wave_speed_table(hc):
    # paper.md's table: c = sqrt(tau' / rho_p), and h / c for h = 3.33 mm
    rho_p = 2474.0
    c = np.sqrt(hc.dtau(np.array([0.5, 0.59, 0.599])) / rho_p)
    np.testing.assert_allclose(c, [0.90, 9.3, 93], rtol=0.01)    # table: 2 significant digits


def test_registry_and_errors():
    assert set(STRESS.models) == {"harris_crighton"}
    assert set(family("packing").models) == {"implicit", "explicit"}
    st = STRESS.create("harris_crighton", eps_cp=EPS_CP, p_s=P_S, beta=BETA, zeta=ZETA)
    assert float(st.tau(0.5)) == pytest.approx(125.0)
    st2 = STRESS.create({"model": "harris_crighton", "p_s": 8, "beta": 3, "zeta": 1e-7},
                        eps_cp=0.62)
    assert st2.eps_cp == 0.62 and st2.p_s == 8.0
    assert STRESS.create("harris_crighton", eps_cp=EPS_CP).p_s == 100.0   # Table 3 default
    with pytest.raises(ValueError, match=r'stress\.model = "mohr".*harris_crighton'):
        STRESS.create("mohr", eps_cp=EPS_CP, p_s=1, beta=3, zeta=1e-7)
    with pytest.raises(ValueError, match=r"stress\.p_s = -1"):
        HarrisCrighton(-1, BETA, ZETA, EPS_CP)
    with pytest.raises(ValueError, match=r"stress\.gamma"):
        STRESS.create("harris_crighton", eps_cp=EPS_CP, p_s=1, beta=3, zeta=1e-7, gamma=2)
    with pytest.raises(ValueError, match=r"particles\.eps_cp = 1\.2"):
        HarrisCrighton(P_S, BETA, ZETA, 1.2)
    with pytest.raises(ValueError, match=r'packing\.model = "semi".*explicit, implicit'):
        family("packing").create("semi", stress=st, V=None)


def test_correction_velocity_formula():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(20, 2)) * 1e4
    eps = rng.uniform(0.0, 0.6, size=20)
    D = rng.uniform(0, 500, size=20)
    dt, rho_p = 5e-4, 2474.0
    du = correction_velocity(g, eps, D, rho_p, dt, eps_min=0.01)
    ref = -dt / (1 + D * dt)[:, None] * g / (rho_p * np.maximum(eps, 0.01)[:, None])
    np.testing.assert_allclose(du, ref, rtol=1e-14)
    # the volume flux it carries is -c grad(phi) with c = packing_coefficient (eps >= eps_min)
    ok = eps >= 0.01
    np.testing.assert_allclose((eps[:, None] * du * dt)[ok],
                               (-packing_coefficient(dt, rho_p, D)[:, None] * g)[ok], rtol=1e-13)


# ------------------------------------------------------------------------------------------
# Collision damping (eq. 3's right-hand side), fempic.models.damping: the other particle-particle
# collision sub-model, tested here beside the stress.

from fempic.models.damping import DAMPING, NoDamping, Relaxation  # noqa: E402


def _parcel_group(n=200, seed=5):
    rng = np.random.default_rng(seed)
    mass = rng.uniform(0.5, 2.0, n) * 1e-8                    # kg
    v = rng.normal(size=(n, 2)) * 0.1 + np.array([0.0, -0.2])
    v_bar = (mass[:, None] * v).sum(axis=0) / mass.sum()      # their mass-weighted mean
    return mass, v, np.broadcast_to(v_bar, v.shape)


def test_relaxation_conserves_momentum_and_decays_spread_exactly():
    mass, v, v_bar = _parcel_group()
    tau_D, dt = 0.01, 5e-4
    damp = DAMPING.create("relaxation", tau_D=tau_D)
    v_new = damp.apply(v, v_bar, dt)
    # momentum of the group is conserved (v_bar is their mass-weighted mean)
    np.testing.assert_allclose((mass[:, None] * v_new).sum(axis=0),
                               (mass[:, None] * v).sum(axis=0), rtol=1e-13, atol=1e-22)
    # each parcel's deviation shrinks by exactly exp(-dt / tau_D)
    np.testing.assert_allclose(v_new - v_bar, (v - v_bar) * np.exp(-dt / tau_D), rtol=1e-12,
                               atol=1e-15)
    # so the fluctuation energy decays at twice the rate
    ke = lambda u: float((mass[:, None] * (u - v_bar) ** 2).sum())  # noqa: E731
    assert ke(v_new) / ke(v) == pytest.approx(np.exp(-2 * dt / tau_D), rel=1e-12)
    # exact in time: two half steps equal one full step (frozen v_bar, tau_D)
    v_half = damp.apply(damp.apply(v, v_bar, dt / 2), v_bar, dt / 2)
    np.testing.assert_allclose(v_half, v_new, rtol=1e-13, atol=1e-15)


def test_collision_time_estimate():
    e, eps_cp, d = 0.9, 0.6, 106.7e-6
    damp = Relaxation(e=e, eps_cp=eps_cp, d=d)
    eps_p = np.array([0.1, 0.5, 0.59])
    u_sqr = np.array([1e-2, 1e-2, 1e-4])
    tau = damp.collision_time(eps_p, u_sqr)
    # by hand: 1/tau = 16/sqrt(3 pi) (1 - e^2)/4 eps_p sqrt(u_sqr) / (d/2) eps_cp/(eps_cp - eps_p)
    ref = 1.0 / (16 / np.sqrt(3 * np.pi) * (1 - e * e) / 4 * eps_p * np.sqrt(u_sqr) / (d / 2)
                 * eps_cp / (eps_cp - eps_p))
    np.testing.assert_allclose(tau, ref, rtol=1e-13)
    # physical limits: no fluctuation or elastic beads -> no damping; denser -> faster
    assert np.all(np.isinf(damp.collision_time(eps_p, 0.0)))
    assert np.all(np.isinf(Relaxation(e=1.0, eps_cp=eps_cp, d=d).collision_time(eps_p, u_sqr)))
    assert tau[1] < tau[0]
    mass, v, v_bar = _parcel_group(3)
    v_new = damp.apply(v, v_bar, 5e-4, eps_p=eps_p, u_sqr=u_sqr)
    np.testing.assert_allclose(v_new - v_bar, (v - v_bar) * np.exp(-5e-4 / tau)[:, None],
                               rtol=1e-12, atol=1e-15)


def test_damping_registry_and_errors():
    assert set(DAMPING.models) == {"none", "relaxation"}
    mass, v, v_bar = _parcel_group(10)
    none = DAMPING.create("none")
    assert isinstance(none, NoDamping) and not none.active
    np.testing.assert_array_equal(none.apply(v, v_bar, 5e-4), v)
    with pytest.raises(ValueError, match=r'damping\.model = "viscous".*none, relaxation'):
        DAMPING.create("viscous")
    with pytest.raises(ValueError, match=r"damping\.tau_D = -1"):
        DAMPING.create("relaxation", tau_D=-1)
    with pytest.raises(ValueError, match=r"damping\.tau_x"):
        DAMPING.create("relaxation", tau_x=1.0)
    with pytest.raises(ValueError, match="particles.eps_cp and particles.diameter"):
        DAMPING.create("relaxation")
    assert DAMPING.create({"model": "relaxation", "tau_D": 0.02}).tau_D == 0.02
