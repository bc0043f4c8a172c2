"""The frictional (Coulomb) shear stress extension, fempic.models.frictional: the regularised
Schaeffer model (eqs S1, S2) and its rate-independent limit solved exactly (coulomb, C1, C2).

References: (1) momentum: without rough boundaries the friction only moves momentum between
parcels (sum_p w_p dv_p = 0, the FE form's A 1 = 0), to round-off; a rigid motion is
untouched.  (2) Coulomb's law on a slab between two rough vertical walls under gravity: the
walls resist with the yield stress tau_y = sin(phi_f) p each, so a slab whose weight exceeds
2 tau_y per unit height slides with a = g - 2 tau_y / (rho_m B) (B the width of the moving
material), and one whose weight does not stays (it creeps, at strain rates below gamma_0).  (3) The same
slab on Coulomb walls (frictional.mu_wall, eq. C3): a plug sliding with a = g - 2 mu_wall p
L_w / m, or held.
"""
import math

import numpy as np
import pytest
from mpi4py import MPI

from fempic.fem import compat
from fempic.case import CaseError, load_case
from fempic.models.frictional import CoulombPlastic, SchaefferFriction
from fempic.models.rheology import MuIRheology
from fempic.models.wall_friction import ColumnLoad
from fempic.fem.geometry import TAGS, create_domain
from fempic.fem.locate import CellGeometry
from fempic.fem.projection import Projector
from fempic.simulation import Simulation

W, H = 0.02, 0.05


def _overrides(extra=()):
    return ["obstacle.shape=none", "outlet.model=distributor", f"outlet.width={W}",
            f"geometry.width={W}", f"geometry.height={H}", "geometry.feed_height=0.0025",
            "geometry.outlet_height=0.0025", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
            "particles.per_parcel=2000", "particles.eps_init=0.3", "observe.lines_y=[0.01]",
            *extra]


def test_case_keys_are_validated():
    case = load_case("demos/cases/cylinder_small.toml", ["frictional.model=schaeffer"])
    assert case.frictional.coeffs == {"angle_deg": 25.0, "gamma_0": 0.1, "no_slip": "obstacle",
                                      "eps_min": 0.0, "balance_it": 1, "balance_tol": 0.01}
    with pytest.raises(CaseError, match="frictional.no_slip"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=schaeffer", "frictional.no_slip=sides"])
    with pytest.raises(CaseError, match="frictional.angle_deg"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=schaeffer", "frictional.angle_deg=95"])
    with pytest.raises(CaseError, match="frictional.model"):
        load_case("demos/cases/cylinder_small.toml", ["frictional.model=mohr"])
    with pytest.raises(CaseError, match="frictional.eps_min"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=coulomb", "frictional.eps_min=1.2"])
    with pytest.raises(CaseError, match="frictional.gamma_0"):     # a schaeffer coefficient
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=coulomb", "frictional.gamma_0=0.1"])
    case = load_case("demos/cases/cylinder_small.toml", ["frictional.model=coulomb"])
    assert case.frictional.coeffs["max_it"] == 30 and case.frictional.coeffs["tol"] == 1e-3


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
@pytest.mark.parametrize("model", ["schaeffer", "coulomb", "mu_i"])
def test_friction_moves_momentum_between_parcels_only(model):
    case = load_case("demos/cases/cylinder_small.toml", _overrides(
        [f"frictional.model={model}", "frictional.no_slip=none"]))
    sim = Simulation(case)
    p = sim.parcels
    rng = np.random.default_rng(3)
    lam = sim.locator.barycentric(p.x, p.cell)
    w = p.mass() * (1.0 + rng.random(len(p)))
    phi = 500.0 * rng.random(sim.eps_p.x.array.size)        # Pa, a non-uniform pressure
    fr = sim.frictional
    if model == "schaeffer":      # a lagged velocity field with shear, for a varied mu_f
        fr.u_prev.x.array[:] = 0.05 * rng.standard_normal(fr.u_prev.x.array.size)
    v = 0.1 * rng.standard_normal((len(p), 2))
    v_new = fr.apply(v, p, lam, w, phi, sim.dt)
    dv = v_new - v
    # the friction does change the velocities (a fluctuating field is sheared) ...
    assert np.abs(dv).max() > 1e-3 * np.abs(v).max()
    # ... but not their weighted sum: round-off of the LU solve on ~1e3 unknowns
    p_sum = np.abs(w[:, None] * v).sum(axis=0)
    assert np.all(np.abs((w[:, None] * dv).sum(axis=0)) < 1e-10 * p_sum)
    # a rigid translation is untouched (coulomb: from a stress-free start; its warm-started
    # multiplier from the sheared call above is a stress the rigid step does not need)
    if model != "schaeffer":
        fr.reset()
    v0 = np.tile([0.03, -0.2], (len(p), 1))
    assert np.allclose(fr.apply(v0, p, lam, w, phi, sim.dt), v0, atol=1e-12)


MODELS = {"schaeffer": lambda proj, ft: SchaefferFriction(proj, ft, TAGS, None, angle_deg=30.0,
                                                         gamma_0=0.1, no_slip="walls"),
          "coulomb": lambda proj, ft: CoulombPlastic(proj, ft, TAGS, None, angle_deg=30.0,
                                                     no_slip="walls", max_it=200, tol=1e-6)}
MU_WALL = 0.25          # below sin(30 deg) = 0.5: the walls give way before the bed does
WALL_MODEL = lambda proj, ft: CoulombPlastic(proj, ft, TAGS, None, angle_deg=30.0,  # noqa: E731
                                             no_slip="walls", max_it=400, tol=1e-6,
                                             mu_wall=MU_WALL)
# the same walls pressed by no more than the column load (frictional.wall_stress, eq. C4)
COLUMN_WALL_MODEL = lambda proj, ft: CoulombPlastic(  # noqa: E731
    proj, ft, TAGS, None, angle_deg=30.0, no_slip="walls", max_it=400, tol=1e-6,
    mu_wall=MU_WALL, wall_stress="column")
# mu(I) with mu_s = sin(30 deg): the same yield stress as the Coulomb models above, plus the
# rate-dependent part (fempic.models.rheology), 1 mm beads
MU_I = lambda proj, ft: MuIRheology(proj, ft, TAGS, None, mu_s=0.5, mu_2=0.8,  # noqa: E731
                                    no_slip="walls", max_it=200, tol=1e-6, diameter=1e-3,
                                    rho_p=2474.0)
BUILD = {**MODELS, "coulomb_wall": WALL_MODEL, "coulomb_column_wall": COLUMN_WALL_MODEL,
         "mu_i": MU_I}


def _slab(tau_ratio, steps, model="schaeffer", dt=5e-4, p_min_ratio=0.0, setup=None):
    """A slab of beads (rho_m = 2474 x 0.58) between two rough walls (frictional.no_slip =
    walls), pressure p uniform with sin(phi_f) p = tau_ratio rho_m g b, falling from rest:
    the nodal solve (S2) stepped with u_hat = u + g dt; the frictional threshold p_min (F0)
    is p_min_ratio p; setup(fr, case), if given, is called on the model before the first
    step.  Returns the times, the mean velocity of the free nodes, their mass per depth and
    the yield stress."""
    case = load_case("demos/cases/cylinder_small.toml", _overrides())
    dom = create_domain(case, MPI.COMM_SELF)
    mesh = dom.mesh
    Q1 = compat.scalar_space(mesh, 1)
    proj = Projector(mesh, Q1, depth=case.geometry.depth, cg=CellGeometry(mesh, dom.facet_tags))
    fr = BUILD[model](proj, dom.facet_tags)
    if setup is not None:
        setup(fr, case)
    rho_m, g, b = 2474.0 * 0.58, 9.81, W / 2
    tau_y = tau_ratio * rho_m * g * b
    fr.p_min = p_min_ratio * tau_y / math.sin(math.radians(30.0))
    p = np.full(Q1.dofmap.index_map.size_local + Q1.dofmap.index_map.num_ghosts,
                tau_y / math.sin(math.radians(30.0)))
    rho = compat.dolfinx.fem.Function(Q1)
    rho.x.array[:] = rho_m
    j = compat.dolfinx.fem.Function(fr.V)
    u = np.zeros((rho.x.array.size, 2))
    free = np.ones(len(u), bool)
    if fr.bcs:                  # no-slip walls: the wall nodes do not move
        free[np.asarray(fr.bcs[0].dof_indices()[0]) // 2] = False    # unrolled -> block
    m = fr._m
    ts, means = [], []
    for n in range(steps):
        j.x.array.reshape(-1, 2)[:] = rho_m * (u + np.array([0.0, -g * dt]))
        sol, _ = fr.solve(rho, j, p, dt)
        u = sol.x.array.reshape(-1, 2).copy()
        ts.append((n + 1) * dt)
        means.append((m[free] * u[free, 1]).sum() / m[free].sum())
    return np.array(ts), np.array(means), rho_m * m[free].sum(), tau_y


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
@pytest.mark.parametrize("model", sorted(MODELS))
def test_slab_slides_with_the_coulomb_acceleration(model):
    ts, ubar, mass, tau_y = _slab(0.5, 200, model)
    # the moving material spans the walls' height: the side walls of the column, feed and
    # outlet sections included (H + 2 x 2.5 mm), both sides
    a_ref = -(9.81 - 2.0 * tau_y * (H + 0.005) / mass)
    i0, i1 = np.searchsorted(ts, 0.05), len(ts) - 1
    a = (ubar[i1] - ubar[i0]) / (ts[i1] - ts[i0])
    print(f"\nslab, tau_y = {tau_y:.1f} Pa: a = {a:.4f} m/s^2, Coulomb {a_ref:.4f}")
    # 3 %: the lagged mu_f makes the wall stress exceed tau_y by ~du/u per step (~1.5 % of
    # the friction force at t = 0.05 s) and the regularisation is negligible at these rates
    assert a == pytest.approx(a_ref, rel=0.03)
    assert abs(a_ref) < 0.6 * 9.81         # the friction does act (a free fall: 9.81)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
@pytest.mark.parametrize("model", sorted(MODELS) + ["mu_i"])
def test_slab_below_yield_holds(model):
    ts, ubar, mass, tau_y = _slab(2.0, 100, model)
    print(f"\nslab held, tau_y = {tau_y:.1f} Pa: mean velocity after {ts[-1]:.2f} s "
          f"{ubar[-1] * 1e3:.4f} mm/s (free fall: {9.81 * ts[-1]:.2f} m/s)")
    # below yield the strain rate stays below gamma_0 = 0.1/s, so |u| < gamma_0 b = 1 mm/s
    assert abs(ubar[-1]) < 0.1 * W / 2
    if model != "schaeffer":    # the exact yield: no creep, a thousandth of a free fall
        assert abs(ubar[-1]) < 1e-3 * 9.81 * ts[-1]


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
@pytest.mark.parametrize("tau_ratio, mu_wall, slides",
                         [(0.5, MU_WALL, True), (3.0, MU_WALL, False), (2.5, 0.05, True)])
def test_slab_slides_on_coulomb_walls(tau_ratio, mu_wall, slides):
    """Coulomb wall friction (frictional.mu_wall, eq. C3) on the same slab: with mu_wall <
    sin(phi_f) = 0.5 the walls give way first, so the slab is a plug sliding on them with
    a = g - 2 mu_wall p L_w / m (L_w = H + 5 mm the walls' height, m the slab's mass per
    depth) when its weight exceeds the walls' hold, and stays put when it does not (the
    rate-independent law: no creep).  The third case is a plug ten times stronger than its
    walls: gamma = dev D(u) = 0 in it, and the iterations converge on the wall slip alone."""
    ts, ubar, mass, tau_y = _slab(tau_ratio, 140, "coulomb_wall",
                                  setup=lambda fr, case: setattr(fr, "mu_wall", mu_wall))
    p = tau_y / math.sin(math.radians(30.0))
    hold = 2.0 * mu_wall * p * (H + 0.005)
    a_ref = -(9.81 - hold / mass)
    i0, i1 = np.searchsorted(ts, 0.05), len(ts) - 1
    a = (ubar[i1] - ubar[i0]) / (ts[i1] - ts[i0])
    print(f"\nslab on Coulomb walls, hold / weight = {hold / (9.81 * mass):.2f}: a = {a:.4f} "
          f"m/s^2 (sliding plug: {a_ref:.4f}), u(end) = {ubar[-1] * 1e3:.4f} mm/s")
    if slides:
        assert hold < 9.81 * mass
        # 2 %: ALG2 to tol 1e-6; the wall's normal penalty lets through 1e-3 of the normal
        # velocity, and a plug has none
        assert a == pytest.approx(a_ref, rel=0.02)
    else:
        assert hold > 9.81 * mass
        assert abs(ubar[-1]) < 1e-3 * 9.81 * ts[-1]       # a thousandth of a free fall


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
def test_slab_on_coulomb_walls_pressed_by_the_column_load():
    """frictional.wall_stress = column (eq. C4): the walls of the held slab above (phi holds
    three times its weight) press with no more than K sigma_J, sigma_J the column load of
    the gap's walls (fempic.models.wall_friction.ColumnLoad on the slab's uniform eps_p = 0.58,
    lambda = D / (2 mu_w K) = 10 mm, K = 0.8).  Janssen's closed form, sigma_J(z) = rho_m g
    lambda (1 - e^{-z / lambda}) at depth z below the top, gives the walls' hold over their
    height L_w = H + 5 mm, 2 mu_wall K rho_m g lambda (L_w - lambda (1 - e^{-L_w / lambda})),
    a sixth of the weight: the slab must slide as a plug with a = g - hold / m."""
    K, lam, eps, rho_p = 0.8, 0.01, 0.58, 2474.0
    top, bottom = H + 0.0025, -0.0025
    L_w = top - bottom

    def press(fr, case):
        D = case.geometry.depth
        cl = ColumnLoad((-W / 2, W / 2), (bottom, top), 0.0025, 0.0025, D, D / (2 * K * lam),
                        K, rho_p, 9.81)
        X, Y = cl.bin_centres()
        cl.update(np.column_stack([X.ravel(), Y.ravel()]),
                  np.full(X.size, eps * cl.dx * cl.dy * D))
        fr.press_walls(cl.at(fr.wall_points()), K)

    ts, ubar, mass, _ = _slab(3.0, 140, "coulomb_column_wall", setup=press)
    rho_m = rho_p * eps
    hold = 2.0 * MU_WALL * K * rho_m * 9.81 * lam * (L_w - lam * (1.0 - math.exp(-L_w / lam)))
    a_ref = -(9.81 - hold / mass)
    i0, i1 = np.searchsorted(ts, 0.05), len(ts) - 1
    a = (ubar[i1] - ubar[i0]) / (ts[i1] - ts[i0])
    print(f"\nslab on column-pressed walls, hold / weight = {hold / (9.81 * mass):.3f}: "
          f"a = {a:.4f} m/s^2 (Janssen plug: {a_ref:.4f})")
    assert 0.1 < hold / (9.81 * mass) < 0.5          # the bound acts: phi's walls hold 3 x
    # 2 %, as for phi's walls above; the trapezoidal sum of the nodes' M_b sigma_J is within
    # h^2 / 12 x rho_m g / (int sigma_J) ~ 1e-3 of the integral
    assert a == pytest.approx(a_ref, rel=0.02)


def test_column_pressed_walls_need_the_column_load():
    """frictional.wall_stress = column is refused, naming the keys, without mu_wall, without
    rough channel walls, or without the gap's column load (walls.wall_stress = column)."""
    mu_i = ["frictional.model=mu_i", "frictional.wall_stress=column"]
    column = ["walls.mu_w=0.3", "walls.wall_stress=column"]
    with pytest.raises(CaseError, match=r'frictional\.wall_stress = "column" with '
                       r"frictional\.mu_wall = omitted"):
        load_case("demos/cases/cylinder_small.toml", mu_i + column
                  + ["frictional.no_slip=obstacle+walls"])
    with pytest.raises(CaseError, match=r'frictional\.no_slip = "obstacle"'):
        load_case("demos/cases/cylinder_small.toml", mu_i + column + ["frictional.mu_wall=0.3"])
    with pytest.raises(CaseError, match=r'walls\.wall_stress = "tau_p"'):
        load_case("demos/cases/cylinder_small.toml", mu_i + [
            "frictional.mu_wall=0.3", "frictional.no_slip=walls", "walls.mu_w=0.3"])
    case = load_case("demos/cases/cylinder_small.toml", mu_i + column + [
        "frictional.mu_wall=0.3", "frictional.no_slip=walls"])
    assert case.frictional.coeffs["wall_stress"] == "column"


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
@pytest.mark.parametrize("model", sorted(MODELS) + ["coulomb_wall", "mu_i"])
def test_loose_bed_has_no_frictional_strength(model):
    """frictional.eps_min (F0: the yield pressure is phi only where phi >= p_min =
    tau_p(eps_min)): the slab that the walls hold (twice the stress it needs,
    test_slab_below_yield_holds) falls freely when its pressure is just below the threshold,
    and is held again just above it.  Reference: free fall, u = -g t (no stress acts: u =
    u_hat at every free node), to round-off for schaeffer (mu_f = 0: one linear solve) and to
    1e-5 for coulomb (ALG2 stops at tol = 1e-6 of its primal and dual residuals: measured
    3.6e-7); held: below a thousandth of a free fall's speed (coulomb; schaeffer creeps below
    gamma_0 b, as above)."""
    held = 3.0 if model == "coulomb_wall" else 2.0      # the walls' hold over the weight
    ts, ubar, _, _ = _slab(held, 40, model, p_min_ratio=1.001)
    assert ubar[-1] == pytest.approx(-9.81 * ts[-1], rel=1e-9 if model == "schaeffer" else 1e-5)
    ts, ubar, _, _ = _slab(held, 40, model, p_min_ratio=0.999)
    assert abs(ubar[-1]) < (0.1 * W / 2 if model == "schaeffer" else 1e-3 * 9.81 * ts[-1])
