"""Side-wall friction (fempic.models.wall_friction, walls.mu_w): Coulomb friction against the front and back
walls of the quasi-2D gap.

References:
1. Kinematics of Coulomb friction: a body sliding with a constant friction deceleration a
   slows as v(t) = v0 - a t and stays at rest from t = v0 / a on (exact for (F2), which
   integrates the frozen-a step exactly; round-off tolerance).
2. Janssen's slice balance (Janssen 1895) for a column between two walls a gap D apart:
   d(tau)/dz = rho_p eps_p g' - 2 mu_w K tau / D, z the depth below the free surface, g' the
   buoyancy-reduced gravity; for uniform eps_p, tau = tau_inf (1 - exp(-z / lambda)) with
   tau_inf = rho_p eps_p g' D / (2 mu_w K) and lambda = D / (2 mu_w K).  A bed that settles
   from a suspension slides down the walls while it forms, so the friction is mobilised
   upwards everywhere, as Janssen assumes.  The granular pressure of the settled bed (phi,
   fempic.models.stress) is compared with the balance integrated on the bed's own measured eps_p
   profile.
3. (J1), the column load, is Janssen's balance (reference 2) integrated down each column: for a
   uniform bed of height H it is tau_inf (1 - exp(-(H - y) / lambda)).
4. The locking fraction in closed form: with beta = 1 eq. 9 is tau_p = p_s eps / (eps_cp - eps),
   and tau_p = tau_inf(eps) = rho_p eps g D / (2 mu_w K) has the root
   eps_lock = eps_cp - 2 mu_w K p_s / (rho_p g D).
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from mpi4py import MPI

from fempic.case import CaseError, load_case
from fempic.models.stress import HarrisCrighton
from fempic.models.wall_friction import (ColumnLoad, SideWallFriction, janssen_stress,
                                         lock_check, locking_fraction)
from fempic.simulation import G, Simulation


def test_coulomb_slide_and_stick():
    fr = SideWallFriction(mu_w=0.4, depth=0.015)
    rho_p, eps, tau = 2474.0, 0.55, 150.0
    a = fr.deceleration(tau, eps, rho_p)
    assert a == pytest.approx(2 * 0.4 * 150.0 / (0.015 * 0.55 * 2474.0), rel=1e-14)   # (F1)
    dt = 1e-4
    v0 = np.array([[0.3, -0.4]])                  # |v0| = 0.5 m/s
    v = v0.copy()
    for n in range(1, 1000):
        v = fr.apply(v, np.array([tau]), np.array([eps]), rho_p, np.zeros(1), dt)
        exact = max(0.5 - a * n * dt, 0.0)
        assert np.linalg.norm(v) == pytest.approx(exact, abs=1e-12)
        if exact > 0:                             # direction kept while sliding
            assert np.allclose(v / np.linalg.norm(v), v0 / 0.5, atol=1e-12)
    assert np.all(v == 0.0)                       # stuck: 0.5 m/s / a = 0.085 s < 0.1 s


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 2.0), st.floats(0.0, 5e3), st.floats(0.05, 0.64), st.floats(0.0, 500.0),
       st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))
def test_friction_never_accelerates_nor_reverses(mu_w, tau, eps, D, vx, vy):
    fr = SideWallFriction(mu_w=mu_w, depth=0.015)
    v = np.array([[vx, vy]])
    w = fr.apply(v, np.array([tau]), np.array([eps]), 2474.0, np.array([D]), 5e-4)
    assert np.linalg.norm(w) <= np.linalg.norm(v) + 1e-15
    assert float(np.dot(w[0], v[0])) >= 0.0       # Coulomb friction stops, never pushes back


def test_the_bed_that_the_walls_hold_by_its_own_stress():
    """Reference 4: eps_lock against its closed form for beta = 1 (root-finding tolerance);
    then the DEM channel's set-up (eq. 9 as in Table 3, D = 6 mm, mu_w = 0.3): a feed band at
    0.55 has tau_p = 100 * 0.55^3 / 0.05 = 333 Pa against tau_inf = 135 Pa, so it hangs and the
    run says so; with p_s = 1 Pa eps_lock = 0.5985 lies above it and nothing is said."""
    rho_p, D, mu_w, K = 2500.0, 0.006, 0.3, 0.8
    for p_s in (1.0, 10.0, 50.0):
        hc = HarrisCrighton(p_s, 1.0, 1e-7, 0.6)
        exact = 0.6 - 2 * mu_w * K * p_s / (rho_p * G * D)
        assert locking_fraction(hc.tau, rho_p, G, D, mu_w, 0.6, K) == pytest.approx(exact,
                                                                                    abs=1e-9)
    assert locking_fraction(HarrisCrighton(100.0, 3.0, 1e-7, 0.6).tau, rho_p, G, D, 0.0,
                            0.6) is None
    hc = HarrisCrighton(100.0, 3.0, 1e-7, 0.6)
    msg = lock_check(hc.tau, rho_p, G, D, 0.3, 0.6, 0.55)
    assert msg is not None and "332.8 Pa" in msg and "134.9 Pa" in msg
    assert lock_check(HarrisCrighton(1.0, 3.0, 1e-7, 0.6).tau, rho_p, G, D, 0.3, 0.6,
                      0.55) is None


def test_the_column_load_is_janssens_and_the_obstacle_carries_what_rests_on_it():
    """Reference 3 on a bed of known eps_p: 0.55 in 0 < y < 0.2 m, two 10 mm columns of 2 mm
    bins, D = 6 mm, mu_w = 0.3 (lambda = 10 mm, tau_inf = 134.9 Pa).  The parcels lie on a
    regular lattice, so each bin holds the same volume and (J1)'s bin-wise exact step gives
    the closed form at the bin edges to round-off (1e-9 relative) and between them within the
    linear interpolation's error (the curvature over one 2 mm bin: < 2 % of tau_inf).  A solid
    bin at 0.1 m in the second column (the obstacle) restarts its load at 0 below it:
    tau_inf (1 - exp(-(0.098 - y) / lambda)) there."""
    D, mu_w, rho_p, eps = 0.006, 0.3, 2500.0, 0.55
    solid = np.zeros((2, 100), bool)
    solid[1, 49] = True                                 # the bin 0.098 < y < 0.100
    cl = ColumnLoad((-0.01, 0.01), (0.0, 0.2), 0.01, 0.002, D, mu_w, 1.0, rho_p, G, solid)
    nx, ny = 40, 400                                    # 4 x 4 points per bin
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * 0.02 / nx - 0.01, (np.arange(ny) + 0.5) * 0.2 / ny,
                       indexing="ij")
    x = np.c_[X.ravel(), Y.ravel()]
    vol = np.full(x.shape[0], eps * 0.02 * 0.2 * D / x.shape[0])
    cl.update(x, vol)
    lam, t_inf = D / (2 * mu_w), janssen_stress(rho_p, eps, G, D, mu_w)
    y = np.linspace(0.0, 0.2, 101)
    free = t_inf * (1 - np.exp(-(0.2 - y) / lam))
    assert cl.edges[0] == pytest.approx(free, rel=1e-9)
    below = y <= 0.098 + 1e-12
    restarted = np.where(below, t_inf * (1 - np.exp(-(0.098 - np.minimum(y, 0.098)) / lam)),
                         free)
    restarted[49] = 0.0                                 # the solid bin's bottom edge
    assert cl.edges[1] == pytest.approx(restarted, rel=1e-9, abs=1e-9)
    ym = 0.001 + 0.002 * np.arange(100)                 # bin centres
    mid = cl.at(np.c_[np.full(100, -0.005), ym])
    assert np.max(np.abs(mid - t_inf * (1 - np.exp(-(0.2 - ym) / lam)))) < 0.02 * t_inf


def test_a_band_over_a_void_rests_on_nothing_and_a_network_that_reaches_a_support_carries():
    """(J2) on bins of known eps_p: three 10 mm columns of 2 mm bins, D = 6 mm, mu_w = 0.3,
    eps_contact 0.45, a dense band (eps_p 0.55) in 0.1 < y < 0.2 m.  Reference: Janssen's
    closed form tau_inf (1 - exp(-(y_top - y) / lambda)) from the top y_top of the dense run
    (to round-off, 1e-9, as in the test above), and 0 where nothing supports the material.
    - Over a void, nothing under any column: the band carries 0 everywhere.
    - The same band with the obstacle under its middle column (a solid bin at 0.098 < y <
      0.1): one contact network that reaches a support, so all three columns carry the
      closed form from the band's top down to the obstacle in the middle column, to 0.102 in
      the first (the band's bottom bin has a void under it, so its 3-bin mean, 0.37, is
      loose) and to 0.1 in the third, whose loose layer (0.3) under the band carries 0 (the
      band's bottom bin there: a mean of 0.47, dense).
    - A band over a loose layer (0.3, 0.08 < y < 0.1) over a bed on the floor: the band's
      network does not reach the floor, it carries 0; the bed carries the closed form from
      its own top, 0.08.
    - The columns filled to the floor at 0.55 carry the closed form in all three; with one
      empty bin in the first column (0.15 < y < 0.152) the network goes round it: the three
      bins it makes loose (the 3-bin mean) carry 0 and the column below carries on with the
      weight of that bin missing, (J1)'s linear response to it:
      - rho_p 0.55 g lambda (1 - exp(-dy / lambda)) exp(-(0.15 - y) / lambda) for y <= 0.15."""
    D, mu_w, rho_p = 0.006, 0.3, 2500.0
    cl = ColumnLoad((-0.015, 0.015), (0.0, 0.2), 0.01, 0.002, D, mu_w, 1.0, rho_p, G,
                    np.zeros((3, 100), bool), eps_contact=0.45)
    X, Y = cl.bin_centres()                             # one point per bin, at its centre
    x, X, Y = np.c_[X.ravel(), Y.ravel()], X.ravel(), Y.ravel()
    lam, t_inf = D / (2 * mu_w), janssen_stress(rho_p, 0.55, G, D, mu_w)
    y = np.linspace(0.0, 0.2, 101)

    def load(eps):
        return cl.update(x, eps * cl.dx * cl.dy * D)

    def closed(top, bottom):
        return np.where((y >= bottom - 1e-12) & (y <= top + 1e-12),
                        t_inf * (1 - np.exp(-(top - y) / lam)), 0.0)

    band = np.where(Y > 0.1, 0.55, 0.0)
    assert not load(band).any()
    cl.solid[1, 49] = True
    eps = band.copy()
    eps[(np.abs(X - 0.01) < 1e-9) & (Y < 0.1)] = 0.3    # the third column's loose layer
    eps[cl.solid.ravel()] = 0.0
    edges = load(eps)
    assert edges[1] == pytest.approx(closed(0.2, 0.1), rel=1e-9, abs=1e-9)
    assert edges[0] == pytest.approx(closed(0.2, 0.102), rel=1e-9, abs=1e-9)
    assert edges[2] == pytest.approx(closed(0.2, 0.1), rel=1e-9, abs=1e-9)
    cl.solid[:] = False
    eps = np.where(Y > 0.1, 0.55, np.where(Y > 0.08, 0.3, 0.55))
    edges = load(eps)
    for c in range(3):
        assert edges[c] == pytest.approx(closed(0.08, 0.0), rel=1e-9, abs=1e-9)
    edges = load(np.full_like(band, 0.55))
    for c in range(3):
        assert edges[c] == pytest.approx(closed(0.2, 0.0), rel=1e-9)
    hole = np.full_like(band, 0.55)
    hole[(np.abs(X + 0.01) < 1e-9) & (np.abs(Y - 0.151) < 1e-9)] = 0.0
    edges = load(hole)
    missing = np.where(y <= 0.15 + 1e-12, rho_p * 0.55 * G * lam * (1 - np.exp(-0.002 / lam))
                       * np.exp(-(0.15 - np.minimum(y, 0.15)) / lam), 0.0)
    expect = closed(0.2, 0.0) - missing
    expect[74:77] = 0.0                                 # the bottom edges of the loose bins
    assert edges[0] == pytest.approx(expect, rel=1e-9, abs=1e-9)
    assert edges[1] == pytest.approx(closed(0.2, 0.0), rel=1e-9)


def test_the_walls_never_hold_more_than_the_weight_the_column_balance_gave():
    """(F1) with wall_stress = column on a uniform column at eps_p 0.55 (10 mm column of 2 mm
    bins, D = 6 mm, mu_w = 0.3): the deceleration of a parcel at depth h is at most the
    column's own, g (1 - exp(-h / lambda)) (Janssen: the walls carry that share of the weight),
    also for parcels whose filtered eps_p (0.3 here: a coarser field than the bins) is below
    their bin's (on those alone the walls would hold 1.8 times the weight).  Exact up to the
    linear interpolation of sigma_J inside a bin (< 2 % of tau_inf, the test above), so 2 %
    of g."""
    D, mu_w, rho_p, eps = 0.006, 0.3, 2500.0, 0.55
    cl = ColumnLoad((-0.005, 0.005), (0.0, 0.2), 0.01, 0.002, D, mu_w, 1.0, rho_p, G,
                    eps_contact=0.45)
    X, Y = cl.bin_centres()
    x = np.c_[X.ravel(), Y.ravel()]
    cl.update(x, np.full(x.shape[0], eps * cl.dx * cl.dy * D))
    y = np.linspace(0.0005, 0.1995, 200)
    pts = np.c_[np.zeros_like(y), y]
    wall = SideWallFriction(mu_w, D, wall_stress="column")
    for eps_p in (0.55, 0.3):
        tau_w, eps_w = cl.pressing(pts, np.full_like(y, 1e4), np.full_like(y, eps_p))
        a = wall.deceleration(tau_w, eps_w, rho_p)
        bound = G * (1 - np.exp(-(0.2 - y) / (D / (2 * mu_w))))
        assert np.all(a <= bound + 0.02 * G)
        assert a[0] == pytest.approx(bound[0], rel=0.02)
    # on the filtered eps_p alone the walls would hold 0.55 / 0.3 times the column's weight
    assert wall.deceleration(tau_w[:1], 0.3, rho_p)[0] > 1.8 * G


def test_side_wall_friction_is_a_quasi_2d_model():
    with pytest.raises(CaseError, match="walls.mu_w"):
        load_case("demos/cases/cylinder_small.toml", ["walls.mu_w=0.3", "geometry.dim=3"])
    with pytest.raises(CaseError, match="walls.mu_w"):
        load_case("demos/cases/cylinder_small.toml", ["walls.mu_w=-0.1"])


MU_W = 0.5
OVERRIDES = ["obstacle.shape=none", "outlet.model=closed", "outlet.width=0.01",
             "geometry.width=0.02", "geometry.height=0.06", "geometry.feed_height=0.0025",
             "geometry.outlet_height=0.0025", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
             "particles.per_parcel=2000", "particles.eps_init=0.4", "observe.lines_y=[0.01]",
             "time.dt=1e-3", f"walls.mu_w={MU_W}"]


@pytest.fixture(scope="module")
def janssen_bed():
    comm = MPI.COMM_WORLD
    case = load_case("demos/cases/cylinder_small.toml", OVERRIDES)
    sim = Simulation(case, comm=comm)
    for _ in range(400):
        sim.step()
    return sim


def test_settled_bed_follows_janssen(janssen_bed):
    sim = janssen_bed
    case = sim.case
    par, D = case.particles, case.geometry.depth
    g_eff = G * (1.0 - case.gas.density / par.density)
    # the bed's vertical profile on the centre line: eps_p and phi from the P1 fields
    y_top = sim.comm.allreduce(np.percentile(sim.parcels.x[:, 1], 99.5), op=MPI.MAX)
    y_bot = -case.geometry.outlet_height
    ys = np.linspace(y_bot + 1e-4, y_top, 400)
    pts = np.stack([np.zeros_like(ys), ys], axis=1)
    cells = sim.locator.locate(pts)
    lam = sim.locator.barycentric(pts, cells)
    eps = sim.interp.value(sim.eps_p, cells, lam)
    phi = sim.interp.value(sim.phi, cells, lam)
    # Janssen's balance integrated downward from the surface on the measured eps profile
    z = y_top - ys[::-1]
    e = eps[::-1]
    tau = np.zeros_like(z)
    lam_j = D / (2.0 * MU_W)
    for i in range(1, z.size):                    # exact step for piecewise-constant eps
        t_inf = par.density * 0.5 * (e[i] + e[i - 1]) * g_eff * lam_j
        tau[i] = t_inf + (tau[i - 1] - t_inf) * math.exp(-(z[i] - z[i - 1]) / lam_j)
    tau = tau[::-1]
    hydro = np.concatenate([[0.0], np.cumsum(par.density * 0.5 * (e[1:] + e[:-1]) * g_eff
                                              * np.diff(z))])[::-1]
    print(f"\njanssen: bed {1e3 * (y_top - y_bot):.1f} mm, lambda {1e3 * lam_j:.1f} mm, "
          f"bottom phi {phi[0]:.1f} Pa, Janssen {tau[0]:.1f}, hydrostatic {hydro[0]:.1f}, "
          f"tau_inf {janssen_stress(par.density, eps[0], g_eff, D, MU_W):.1f}")
    # the reference only holds in the bed (phi of a loose surface layer is the HC stress of
    # its eps, not a wall-held weight): compare over the lower 3/4 of the bed
    deep = ys < y_bot + 0.75 * (y_top - y_bot)
    assert hydro[0] > 1.8 * tau[0]                # the column is tall enough to tell them apart
    assert np.allclose(phi[deep], tau[deep], rtol=0.15), np.c_[ys, phi, tau][deep][::40]


def test_the_column_bins_are_a_length_of_the_bed_not_of_the_mesh():
    """walls.column_bin sets the column balance's bins (omitted: mesh.size).  On a uniform
    bed (eps_p 0.55 in the bins from the floor up to y = 0.06 m, the case's gap D, mu_w =
    0.5) the bin-wise exact step of (J1) gives reference 3's closed form at every bin edge
    whatever the bin size (1e-9 relative, round-off), from the top of the contact network:
    the surface bin is loose by (J2) (its 3-bin mean, 2/3 of 0.55, is below eps_contact), so
    the network starts one bin below the bed's top.  The size is the coarse-graining of the
    contact network, not an accuracy."""
    base = OVERRIDES + ["walls.wall_stress=column"]
    for extra, size in (([], 0.0025), (["walls.column_bin=0.005"], 0.005)):
        sim = Simulation(load_case("demos/cases/cylinder_small.toml", base + extra),
                         comm=MPI.COMM_SELF)
        cl = sim.column_load
        assert (cl.dx, cl.dy) == pytest.approx((size, size), rel=1e-9)
        X, Y = cl.bin_centres()
        inside = Y < 0.06                               # the bins of the bed, none solid
        x = np.c_[X[inside], Y[inside]]
        D, rho_p = sim.case.geometry.depth, sim.case.particles.density
        cl.update(x, np.full(x.shape[0], 0.55 * cl.dx * cl.dy * D))
        lam, t_inf = D / (2 * MU_W), janssen_stress(rho_p, 0.55, -sim.g_eff[1], D, MU_W)
        y = cl.y0 + cl.dy * np.arange(cl.ny + 1)
        top = Y[inside].max() + 0.5 * cl.dy - cl.dy     # the network's top
        net = y <= top + 1e-12
        ref = t_inf * (1 - np.exp(-(top - y[net]) / lam))
        assert cl.edges[:, net] == pytest.approx(np.tile(ref, (cl.nx, 1)), rel=1e-9, abs=1e-9)
        assert np.all(cl.edges[:, ~net] == 0.0)


def test_a_run_presses_the_channel_walls_with_no_more_than_the_column_load():
    """frictional.wall_stress = column in the time loop (eq. C4): after a step, the Coulomb
    wall condition's normal stress on every node of the channel's walls is min(phi,
    sigma_J (n_y^2 + K n_x^2)), sigma_J the column load the same step computed at the node
    (the column balance is checked against Janssen's closed form above), so on the side walls
    mu_wall K sigma_J bounds the wall's yield stress; the model holds the bound on every wall
    node and on no obstacle node."""
    K = 0.7
    case = load_case("demos/cases/cylinder_small.toml", OVERRIDES + [
        "walls.wall_stress=column", f"walls.janssen_k={K}", "frictional.model=mu_i",
        "frictional.no_slip=walls", "frictional.mu_wall=0.3", "frictional.wall_stress=column",
        "packing.eps_sub=0.8", "particles.eps_init=0.55"])   # a contact network (J2)
    sim = Simulation(case, comm=MPI.COMM_SELF)
    fr = sim.frictional
    pts = fr.wall_points()
    assert len(pts) == fr._on_walls.sum() > 0
    W = case.geometry.width
    assert np.all(np.isclose(np.abs(pts[:, 0]), W / 2) | (pts[:, 1] <= 1e-12))
    for _ in range(3):
        sim.step()
    sigma = sim.column_load.at(pts)
    n = fr._nb[fr._on_walls]
    bound = sigma * (n[:, 1] ** 2 + K * n[:, 0] ** 2)
    assert np.all(np.isfinite(fr._cap)) and sigma.max() > 0.0
    assert fr._cap[fr._on_walls] == pytest.approx(bound, rel=1e-12, abs=1e-12)
    side = np.abs(n[:, 0]) > 0.99
    yield_w = fr._wall_yield()[fr._on_walls]
    assert np.all(yield_w[side] <= 0.3 * K * sigma[side] * (1 + 1e-12))
