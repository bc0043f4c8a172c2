"""Implicit packing (granular-pressure projection) on small dolfinx meshes.

No parcels: the volume fraction is set node by node (a lumped P1 deposit), and "applying" the
correction is emulated by eps^{n+1} = eps(phi), which is what particle continuity gives for the
correction velocity the solver assumes (see fempic.models.stress.ImplicitPacking).

Independent references used:
- hydrostatics: a packed bed at rest carries its own weight, so the stress at the bottom is
  rho_p g int(eps dy) (the weight per unit area of the bed above);
- volume conservation: with zero-flux boundaries the projection only moves volume around;
- the explicit stress gradient on the same input, to show what the implicit treatment avoids.
"""
import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from fempic.fem import compat
from fempic.models.drag import DRAG
from fempic.models.packing import (PACKING, ExplicitPacking, ImplicitPacking, correction_velocity,
                                   packing_coefficient)
from fempic.models.stress import HarrisCrighton

RHO_P, RHO_G, MU_G, D50 = 2474.0, 1.2, 1.8e-5, 106.7e-6
EPS_CP, G, DT = 0.60, 9.81, 5e-4
COMM = MPI.COMM_WORLD


@pytest.fixture(scope="module")
def hc():
    return HarrisCrighton(100.0, 3.0, 1e-7, EPS_CP)       # Table 3


def box(Lx, Ly, h, cell=dmesh.CellType.triangle):
    msh = dmesh.create_rectangle(COMM, [[0.0, 0.0], [Lx, Ly]],
                                 [max(1, int(round(Lx / h))), int(round(Ly / h))], cell_type=cell)
    return compat.scalar_space(msh, 1)


def n_owned(V):
    return V.dofmap.index_map.size_local


def set_owned(f, values):
    f.x.array[:n_owned(f.function_space)] = values
    compat.scatter_forward(f)
    return f


def owned(f):
    return f.x.array[:n_owned(f.function_space)].copy()


def global_uniform(V, seed, amp):
    """U(-amp, amp) per node, the same on any number of ranks (drawn by global dof index)."""
    imap = V.dofmap.index_map
    r0, r1 = imap.local_range
    return np.random.default_rng(seed).uniform(-amp, amp, imap.size_global)[r0:r1]


def integral(f):
    return COMM.allreduce(fem.assemble_scalar(compat.form(f * ufl.dx)), op=MPI.SUM)


def gmax(a):
    return COMM.allreduce(float(np.max(a)) if len(a) else -np.inf, op=MPI.MAX)


def lumped_mass(V):
    m = compat.assemble_vector(compat.form(ufl.TestFunction(V) * ufl.dx))
    compat.ghost_update_add(m)
    return m.array.copy()


def max_cell_displacement(phi, eps_star, D):
    """max over cells of |du| dt, du = correction_velocity(grad phi, eps*, D) at the centroids."""
    msh = phi.function_space.mesh
    W = compat.vector_space(msh, 0, "DG")
    Q = compat.scalar_space(msh, 0, "DG")
    gphi = fem.Function(W)
    gphi.interpolate(compat.expression(ufl.grad(phi), W))
    ecell = fem.Function(Q)
    ecell.interpolate(compat.expression(eps_star, Q))
    ncell = msh.topology.index_map(msh.topology.dim).size_local
    g = gphi.x.array.reshape(-1, 2)[:ncell]
    e = ecell.x.array[:ncell]
    du = correction_velocity(g, e, np.full(ncell, D), RHO_P, DT)
    return gmax(np.linalg.norm(du, axis=1) * DT)


def bed_drag():
    """WenYu-Ergun coefficient of a packed bed at rest in still gas (the Ergun branch)."""
    return float(DRAG.create("wenyu_ergun")(1 - 0.599, 0.0, D50, RHO_G, MU_G, RHO_P, EPS_CP))


# ------------------------------------------------------------------------------------------
def test_packed_bed_with_poisson_noise_stable_at_paper_dt(hc):
    """(c) + (d): eps* = 0.599 +- 0.01 (nodes above eps_cp) on 3.33 mm cells at dt = 5e-4 s."""
    h = 3.33e-3
    V = box(0.1, 0.1, h)
    D = bed_drag()
    assert 100.0 < D < 300.0                               # ~170 1/s: D dt ~ 0.09
    c = set_owned(fem.Function(V), packing_coefficient(DT, RHO_P, D) * np.ones(n_owned(V)))
    m = lumped_mass(V)
    eps_star = set_owned(fem.Function(V), 0.599 + global_uniform(V, 1, 0.01))
    assert gmax(owned(eps_star)) > EPS_CP                   # the noise over-packs some nodes

    # the explicit stress gradient on this input blasts parcels across cells in one step
    phi_ex = ExplicitPacking(hc, V, rho_p=RHO_P).solve(eps_star, DT)
    disp_ex = max_cell_displacement(phi_ex, eps_star, D)
    assert disp_ex > h, disp_ex                             # (measured: ~1e1 m, i.e. 1e4 cells)

    pk = ImplicitPacking(hc, V, rho_p=RHO_P)
    eps_max = []
    for step in range(10):
        mass_star = COMM.allreduce(float(np.sum(m * owned(eps_star))), op=MPI.SUM)
        phi = pk.solve(eps_star, DT, c)
        assert pk.converged and pk.iterations <= 30
        assert np.all(np.isfinite(phi.x.array)) and np.min(phi.x.array) >= 0.0
        eps_new = pk.eps_new_function()
        # (d) volume conservation: int eps(phi) = int eps*, to the Newton tolerance.  The
        # nodal residual is <= rtol * max(eps*) = 6e-11 per unit volume, so the integral can
        # differ by at most 6e-11 |Omega|, i.e. 1e-10 relative to a mean of 0.6
        assert integral(eps_new) == pytest.approx(mass_star, rel=2e-10)
        assert integral(eps_new) == pytest.approx(integral(eps_star), rel=2e-10)
        # the implicit correction moves parcels by a fraction of a cell
        assert max_cell_displacement(phi, eps_star, D) < 0.5 * h
        eps_max.append(gmax(owned(eps_new)))
        # next step: the new state plus fresh zero-mean Poisson-like noise
        noise = global_uniform(V, 100 + step, 0.01)
        noise -= COMM.allreduce(float(np.sum(m * noise)), op=MPI.SUM) / \
            COMM.allreduce(float(np.sum(m)), op=MPI.SUM)
        set_owned(eps_star, owned(eps_new) + noise)
    # the mean (0.599) is below eps_cp and the stress spreads the excess over ~14 cells in one
    # step (sqrt(c tau'(0.599)) = 4.6 cm), so no node stays in the zeta branch: the brief's
    # bound eps_cp (1 + 2 %) holds with a wide margin; we ask for eps_cp (1 + 1e-3)
    assert max(eps_max) <= EPS_CP * (1 + 1e-3), eps_max


def test_overpacked_closed_bed_is_held_by_the_zeta_branch(hc):
    """A closed box whose mean fraction is above eps_cp: volume must stay, stress stays finite."""
    h = 5e-3
    V = box(0.05, 0.05, h)
    c = packing_coefficient(DT, RHO_P, bed_drag())           # a number is accepted as c
    eps_star = set_owned(fem.Function(V), 0.605 + global_uniform(V, 2, 0.01))
    pk = ImplicitPacking(hc, V, rho_p=RHO_P)
    phi = pk.solve(eps_star, DT, c)
    assert pk.converged
    e = owned(pk.eps_new_function())
    # zeta branch: tau'(0.605) ~ 1.4e9 Pa, so c tau' ~ 0.1 m^2 >> box^2: eps(phi) ~ uniform at
    # the mean; conservation then pins it at 0.605 (the noise's mean is ~1e-4)
    mean = integral(pk.eps_new_function()) / 0.05 ** 2
    assert mean == pytest.approx(integral(eps_star) / 0.05 ** 2, rel=1e-10)
    assert gmax(np.abs(e - mean)) < 1e-4
    assert gmax(owned(phi)) == pytest.approx(float(hc.tau(mean)), rel=0.05)
    assert max_cell_displacement(phi, eps_star, bed_drag()) < 0.5 * h


def test_free_surface_and_cluster_conserves_and_stays_positive(hc):
    """(d) with an empty region: a bed at 0.59 with a lump at 0.65 under empty space."""
    h = 4e-3
    V = box(0.06, 0.06, h)
    X = V.tabulate_dof_coordinates()[:n_owned(V)]
    e0 = np.where(X[:, 1] < 0.03, 0.59 + global_uniform(V, 3, 0.01), 0.0)
    e0[np.hypot(X[:, 0] - 0.03, X[:, 1] - 0.02) < 0.006] = 0.65
    eps_star = set_owned(fem.Function(V), e0)
    Q = compat.scalar_space(V.mesh, 0, "DG")                # c as a DG0 field
    cq = fem.Function(Q)
    cq.x.array[:] = packing_coefficient(DT, RHO_P, bed_drag())
    pk = ImplicitPacking(hc, V, rho_p=RHO_P)
    pk.solve(eps_star, DT, cq)
    assert pk.converged
    e = owned(pk.eps_new_function())
    assert np.min(e) >= 0.0
    assert integral(pk.eps_new_function()) == pytest.approx(integral(eps_star), rel=2e-10)
    # the lump (0.65) is spread below packing within the step
    assert gmax(e) <= EPS_CP * (1 + 1e-3)


def test_iterative_solver_options_give_the_same_phi(hc):
    V = box(0.05, 0.05, 5e-3)
    eps_star = set_owned(fem.Function(V), 0.595 + global_uniform(V, 4, 0.01))
    c = packing_coefficient(DT, RHO_P, bed_drag())
    lu = ImplicitPacking(hc, V, rho_p=RHO_P)
    phi_lu = owned(lu.solve(eps_star, DT, c))
    cg = PACKING.create({"model": "implicit"}, stress=hc, V=V, rho_p=RHO_P,
                        petsc_options={"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-13})
    phi_cg = owned(cg.solve(eps_star, DT, c))
    assert lu.converged and cg.converged
    # both stop at the same nodal residual (1e-10 of eps); phi then agrees to about
    # tau' * 1e-10 / tau ~ 1e-6 relative at eps ~ 0.6
    assert gmax(np.abs(phi_cg - phi_lu)) <= 1e-6 * gmax(phi_lu)


def test_hydrostatic_column_carries_its_weight(hc):
    """(b): a column on a floor, gravity predictor + implicit packing to steady state.

    Each step the gravity predictor moves the particles (at rest) down by
    s = dt^2 g_eff / (1 + D dt) (backward-Euler drag), eps* = eps - div(eps s) (first-order
    upwind, no flux through the floor); then phi = packing.solve(eps*, c) and
    eps^{n+1} = eps(phi).  At the fixed point c grad(phi) = eps s, i.e.
    grad(phi) = -rho_p eps g_eff: the stress at each height carries the weight of the bed
    above.  The check is against that weight, rho_p g_eff int_y^top eps dy, computed from the
    final volume fraction.

    A 1-cell-wide column of quadrilaterals makes the problem exactly 1D.  The steady state does
    not depend on dt (c and s both scale as dt^2 / (1 + D dt)), so the column is first relaxed
    with a 20x larger pseudo step, then run at the paper's dt = 5e-4 s.  Because c and s carry
    the same 1/(1 + D dt) (D dt = 1.5 resp. 0.075 here), leaving it out of either would miss
    the weight by 7.5 % at the paper's dt, and the state would not be steady across the switch
    of dt (checked by mutating c: the test then fails).
    """
    h, Ht, H0 = 2.5e-3, 0.24, 0.20
    V = box(h, Ht, h, cell=dmesh.CellType.quadrilateral)
    msh = V.mesh
    D = 150.0
    g_eff = G * (1 - RHO_G / RHO_P)
    X = V.tabulate_dof_coordinates()[:n_owned(V)]
    eps = set_owned(fem.Function(V), np.where(X[:, 1] <= H0 + 1e-9, 0.59, 0.0))
    m = lumped_mass(V)
    v = ufl.TestFunction(V)
    s_y = fem.Constant(msh, 0.0)
    nu = fem.Constant(msh, 0.0)
    # -div(eps s) in weak form (central) + nu d2/dy2 with nu = |s| h / 2: 1D upwind, which
    # keeps eps* >= 0 for |s| < h; the floor's boundary term is dropped (no flux through it)
    pred = compat.form(eps * s_y * v.dx(1) * ufl.dx - nu * eps.dx(1) * v.dx(1) * ufl.dx)
    eps_star = fem.Function(V)
    Q = compat.scalar_space(msh, 0, "DG")
    c = fem.Function(Q)
    pk = ImplicitPacking(hc, V, rho_p=RHO_P)

    def run(dt, steps):
        s = dt * dt * g_eff / (1 + D * dt)
        assert s < 0.5 * h
        s_y.value, nu.value = -s, 0.5 * s * h
        c.x.array[:] = packing_coefficient(dt, RHO_P, D)
        change = np.inf
        for _ in range(steps):
            b = compat.assemble_vector(pred)
            compat.ghost_update_add(b)
            set_owned(eps_star, owned(eps) + b.array / m)
            assert np.min(owned(eps_star)) >= -1e-15
            pk.solve(eps_star, dt, c)
            assert pk.converged
            new = pk.eps_new
            change = gmax(np.abs(new - owned(eps)))
            set_owned(eps, new)
            assert gmax(new) <= EPS_CP * (1 + 1e-3)
        return change

    run(20 * DT, 80)
    change = run(DT, 20)
    assert change < 1e-6                                     # steady at the paper's dt
    phi = pk.phi
    # weight of the bed per unit area, from the final eps (column width h)
    weight = RHO_P * g_eff * integral(eps) / h
    Xall = V.tabulate_dof_coordinates()[:n_owned(V)]
    bottom = np.isclose(Xall[:, 1], 0.0)
    phi_bottom = COMM.allreduce(list(owned(phi)[bottom]), op=MPI.SUM)
    # 2 %: the first-order upwind predictor's flux puts the weight of the node above each
    # face on it, so the discrete bed misses half the bottom node's share, h eps_0 / 2 of
    # int(eps dy) = 0.6 % here; the rest is Newton tolerance (1e-10)
    for p0 in phi_bottom:
        assert p0 == pytest.approx(weight, rel=0.02)
    # the whole profile: phi(y) = weight of the bed above y, within 2 % of the bottom weight
    left = np.isclose(Xall[:, 0], 0.0)
    y = COMM.allreduce(list(Xall[left, 1]), op=MPI.SUM)
    ph = COMM.allreduce(list(owned(phi)[left]), op=MPI.SUM)
    ee = COMM.allreduce(list(owned(eps)[left]), op=MPI.SUM)
    o = np.argsort(y)
    y, ph, ee = np.array(y)[o], np.array(ph)[o], np.array(ee)[o]
    above = np.concatenate([np.cumsum((0.5 * (ee[1:] + ee[:-1]) * np.diff(y))[::-1])[::-1], [0]])
    assert np.max(np.abs(ph - RHO_P * g_eff * above)) < 0.02 * weight
    # and it is a packed bed: near eps_cp at the bottom, the top expanded above H0
    assert 0.59 < ee[0] <= EPS_CP
    assert np.max(y[ee > 0.3]) > H0 - 0.01


def test_implicit_packing_reports_and_resets(hc):
    V = box(0.02, 0.02, 5e-3)
    eps_star = set_owned(fem.Function(V), np.full(n_owned(V), 0.5))
    pk = ImplicitPacking(hc, V, rho_p=RHO_P)
    phi = pk.solve(eps_star, DT)                           # coef=None: c = dt^2 / rho_p
    # uniform input in a closed box: nothing moves, phi = tau(0.5) = 125 Pa
    np.testing.assert_allclose(owned(phi), 125.0, rtol=1e-9)
    assert pk.converged and pk.residual <= pk.rtol
    pk.solve(eps_star, DT)
    assert pk.iterations == 0                              # previous phi is already the answer
    with pytest.raises(ValueError, match="time.dt"):
        pk.solve(eps_star, -1.0)
    nop = ImplicitPacking(hc, V)
    with pytest.raises(ValueError, match="rho_p"):
        nop.solve(eps_star, DT)


def test_bed_over_an_open_bottom_keeps_falling(hc):
    """The correction must not cancel gravity (MPPICFoam's implicit model did, peers.md).

    The same column as above, but its bottom is an outlet: the gravity predictor carries the
    particles out through it (upwind outflow), and the packing keeps its zero-flux condition
    there.  With nothing to pile up on, eps* stays uniform inside the bed, phi has no gradient
    there, and the bed discharges at the free-fall rate of its bottom layer: per step and unit
    area, eps_bed * s of volume leaves (reference: a bed at rest at the start of each emulated
    step falls by s = dt^2 g_eff / (1 + D dt) in it).  A correction that held the bed would
    starve the outlet (eps at the bottom -> 0) and the outflow would fall short.
    """
    h, Ht, H0, eps_bed = 2.5e-3, 0.10, 0.08, 0.59
    V = box(h, Ht, h, cell=dmesh.CellType.quadrilateral)
    msh = V.mesh
    D, dt = 150.0, DT
    g_eff = G * (1 - RHO_G / RHO_P)
    s = dt * dt * g_eff / (1 + D * dt)
    X = V.tabulate_dof_coordinates()[:n_owned(V)]
    eps = set_owned(fem.Function(V), np.where(X[:, 1] <= H0 + 1e-9, eps_bed, 0.0))
    m = lumped_mass(V)
    v = ufl.TestFunction(V)
    fdim = msh.topology.dim - 1
    bottom = dmesh.locate_entities_boundary(msh, fdim, lambda x: np.isclose(x[1], 0.0))
    tags = dmesh.meshtags(msh, fdim, bottom, np.full(len(bottom), 3, dtype=np.int32))
    ds = ufl.Measure("ds", domain=msh, subdomain_data=tags)
    # central flux + upwind diffusion (as above) + the outflow through the bottom, eps |s|
    pred = compat.form(-s * eps * v.dx(1) * ufl.dx - 0.5 * s * h * eps.dx(1) * v.dx(1) * ufl.dx
                       - s * eps * v * ds(3))
    eps_star = fem.Function(V)
    pk = ImplicitPacking(hc, V, rho_p=RHO_P)
    c = packing_coefficient(dt, RHO_P, D)
    vol0 = integral(eps) / h
    steps = 100
    for _ in range(steps):
        b = compat.assemble_vector(pred)
        compat.ghost_update_add(b)
        set_owned(eps_star, owned(eps) + b.array / m)
        pk.solve(eps_star, dt, c)
        assert pk.converged
        set_owned(eps, pk.eps_new)
    out = vol0 - integral(eps) / h
    # 1 %: the bed expands slightly at its free top surface (eq. 9 is a pressure at 0.59) but
    # its bottom layer stays at eps_bed, so the outflow is the free-fall one
    assert out == pytest.approx(steps * eps_bed * s, rel=0.01)
    bottom_eps = owned(eps)[np.isclose(X[:, 1], 0.0)]
    assert np.all(np.abs(bottom_eps - eps_bed) < 0.005)


def test_sub_filter_excess_is_what_the_packing_pushes_apart(hc):
    """packing.eps_sub (fempic.models.stress sub_filter_target, eq. SF of docs/models.md).

    A clump the filter hides: the filtered deposit is a uniform 0.58 (below eps_cp), the
    unfiltered one holds 1.6 at one node (more solid than space).  On the filtered field alone
    the packing sees nothing: phi is uniform and grad(phi) = 0, so the clump stays.  With
    eps_sub = 0.8 the node's excess 0.8 is added, and the implicit solve (conservative:
    int eps(phi) = int eps*) must move it out: the node's new eps_p comes down to eps_cp (the
    zeta branch's bound, to 1e-3), the volume leaving its control volume is the excess minus
    the headroom eps_cp - 0.58, and the other nodes' share rises by the same amount.
    """
    V = box(0.02, 0.02, 2.5e-3)
    n = n_owned(V)
    xy = V.tabulate_dof_coordinates()[:n, :2]
    filt = set_owned(fem.Function(V), np.full(n, 0.58))
    raw_v = np.full(n, 0.58)
    i = int(np.argmin(np.hypot(xy[:, 0] - 0.01, xy[:, 1] - 0.01)))   # an interior node
    raw_v[i] = 1.6
    raw = set_owned(fem.Function(V), raw_v)
    off = ImplicitPacking(hc, V, rho_p=RHO_P)
    assert off.sub_filter_target(filt, raw) is filt                  # eps_sub = 0: off
    phi0 = off.solve(filt, DT, packing_coefficient(DT, RHO_P, 172.0))
    assert np.ptp(owned(phi0)) <= 1e-9 * owned(phi0).max()           # uniform: no push
    on = PACKING.create("implicit", stress=hc, V=V, rho_p=RHO_P, eps_sub=0.8)
    target = on.sub_filter_target(filt, raw)
    expect = np.full(n, 0.58)
    expect[i] += 1.6 - 0.8
    np.testing.assert_allclose(owned(target), expect, rtol=0, atol=1e-15)
    on.solve(target, DT, packing_coefficient(DT, RHO_P, 172.0))
    assert on.converged
    e_new = on.eps_new
    assert e_new[i] <= EPS_CP * (1 + 1e-3)
    m = on._m
    moved = m[i] * (target.x.array[i] - e_new[i])
    assert moved >= m[i] * (0.8 - (EPS_CP - 0.58)) * (1 - 1e-3)
    others = np.arange(n) != i
    assert np.sum(m[others] * (e_new[others] - 0.58)) == pytest.approx(moved, rel=1e-8)
    with pytest.raises(ValueError, match="packing.eps_sub"):
        PACKING.create("implicit", stress=hc, V=V, rho_p=RHO_P, eps_sub=1.5)


def test_the_nodal_gradient_is_exact_for_a_linear_phi_and_smooth_inside(hc):
    """packing.gradient = nodal (G1) on a 3 x 1 cm box of 1 mm triangles, at 400 random points.
    Reference: for phi = 3 + 200 x - 50 y the lumped projection of grad(phi) is (200, -50) at
    every node, boundary nodes included (each node's mean of a constant), so the points get it
    to round-off (1e-9 relative); the element gradient is the same there.  For phi = x^2 the
    element gradient is constant on each element, 2 x0 + h on an element spanning x0 .. x0 + h,
    so it misses 2 x by up to h (the test asserts more than h / 4, so the comparison can fail);
    the nodal one is each interior node's patch mean, 2 x_i on this symmetric mesh, and its
    linear interpolation is 2 x itself away from the boundary (1 % of h allowed)."""
    from fempic.fem.interpolation import Interpolator
    from fempic.fem.locate import CellGeometry, Locator
    h = 0.001
    V = box(0.03, 0.01, h)
    cg = CellGeometry(V.mesh)
    loc = Locator(cg)
    x = np.random.default_rng(3).uniform((0.0, 0.0), (0.03, 0.01), (400, 2))
    cells = loc.search(x)
    x, cells = x[cells >= 0], cells[cells >= 0]
    lam, interp = loc.barycentric(x, cells), Interpolator(cg)
    nodal = ImplicitPacking(hc, V, rho_p=RHO_P, gradient="nodal")
    element = ImplicitPacking(hc, V, rho_p=RHO_P)
    phi = fem.Function(V)
    phi.interpolate(lambda p: 3.0 + 200.0 * p[0] - 50.0 * p[1])
    for pk in (nodal, element):
        g = pk.gradient_at(phi, interp, cells, lam)
        assert g == pytest.approx(np.broadcast_to([200.0, -50.0], g.shape), rel=1e-9)
    phi.interpolate(lambda p: p[0] ** 2)
    inner = ((x[:, 0] > 2 * h) & (x[:, 0] < 0.03 - 2 * h) & (x[:, 1] > 2 * h)
             & (x[:, 1] < 0.01 - 2 * h))
    g_n = nodal.gradient_at(phi, interp, cells[inner], lam[inner])
    g_e = element.gradient_at(phi, interp, cells[inner], lam[inner])
    assert np.abs(g_e[:, 0] - 2 * x[inner, 0]).max() > h / 4
    assert np.abs(g_n[:, 0] - 2 * x[inner, 0]).max() < 0.01 * h
