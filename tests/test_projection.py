"""Projector: conservation, Poisson noise of a uniform bed, the conservative filter.

(The parallel version of the conservation check runs in tests/_mpi_migration.py, called by
tests/test_migration.py under mpirun -n 2.)
"""
import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx.fem as fem

from _mpi_migration import cube, hole_mesh, random_owned_parcels, square
from fempic.fem import compat
from fempic.fem.locate import CellGeometry, Locator
from fempic.particles.parcels import Parcels
from fempic.fem.projection import Projector

COMM = MPI.COMM_SELF
DEPTH = 0.015


def build(mesh, length=0.0):
    cg = CellGeometry(mesh)
    Q1 = compat.scalar_space(mesh, 1)
    depth = DEPTH if mesh.geometry.dim == 2 else None
    return cg, Locator(cg), Projector(mesh, Q1, depth=depth, length=length, cg=cg)


@pytest.mark.parametrize("kind", ["square", "hole", "cube"])
def test_eps_p_integral_is_the_parcel_volume(kind):
    mesh = {"square": lambda: square(COMM, 10)[0], "hole": lambda: hole_mesh(COMM, 0.08)[0],
            "cube": lambda: cube(COMM, 3)[0]}[kind]()
    cg, loc, proj = build(mesh, length=0.15)
    p = random_owned_parcels(cg, loc, 3000, np.random.default_rng(0))
    p.d[:] *= np.random.default_rng(1).uniform(0.5, 2.0, len(p))      # polydisperse
    depth = DEPTH if cg.gdim == 2 else 1.0
    total = p.volume().sum() / depth
    e0 = proj.eps_p(p, filtered=False)
    e1 = proj.eps_p(p)                                  # length > 0: filtered
    # sum_i phi_i = 1 and the filter's constant shift: exact up to summation round-off
    assert proj.integral(e0) == pytest.approx(total, rel=1e-13)
    assert proj.integral(e1) == pytest.approx(total, rel=1e-13)
    # and the filter really changed the field (smoothing moves mass between nodes)
    assert np.abs(e1.x.array - e0.x.array).max() > 0.05 * e0.x.array.max()


def interior_nodes(Q1):
    x = Q1.tabulate_dof_coordinates()
    return np.all((x[:, :2] > 1e-9) & (x[:, :2] < 1 - 1e-9), axis=1)


def test_uniform_bed_noise_matches_poisson_and_filter_reduces_it():
    """N beads uniform in the unit square.  S_i = sum_p phi_i(x_p) is a sum of N iid terms:
    E S_i = N m_i, Var S_i = N (M_ii - m_i^2) with M the consistent mass matrix, so the nodal
    eps_p has relative std sqrt((M_ii / m_i^2 - 1) / N).  On an interior node of this uniform
    mesh M_ii = h^2 / 2, m_i = h^2: rel std = 1 / sqrt(2 N_avg), N_avg = N m_i parcels per
    averaging area (the P1 kernel's shape factor 1/sqrt(2)).  The filtered field
    q_s = A^-1 M_L q has covariance A^-1 Cov(S) A^-1 / N^2 (A = M_L + L^2 K): computed densely.
    """
    n, N, L, seeds = 16, 20000, 0.08, 6
    mesh, _ = square(COMM, n)
    cg, loc, proj = build(mesh, length=L)
    Q1 = proj.Q1
    u, v = ufl.TrialFunction(Q1), ufl.TestFunction(Q1)
    M = compat.assemble_matrix(fem.form(u * v * ufl.dx)).convert("dense").getDenseArray()
    A = compat.assemble_matrix(fem.form(L ** 2 * ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx))
    A = A.convert("dense").getDenseArray() + np.diag(proj.m)
    m = proj.m
    cov_S = N * (M - np.outer(m, m))                     # |Omega| = 1
    rel_raw = np.sqrt(np.diag(cov_S)) / (N * m)
    Ainv = np.linalg.inv(A)
    rel_filt = np.sqrt(np.diag(Ainv @ cov_S @ Ainv)) / (N * (Ainv @ m))
    inner = interior_nodes(Q1)
    n_avg = N * m[inner].mean()
    assert np.allclose(rel_raw[inner], 1 / np.sqrt(2 * n_avg), rtol=0.01)   # the formula
    rng = np.random.default_rng(11)
    dev_raw, dev_filt = [], []
    for _ in range(seeds):
        p = Parcels(2)
        x = rng.uniform(0, 1, (N, 2))
        p.add(x, 0.0, 1e-4, 2500.0, 1.0, cell=loc.search(x))
        mean = p.volume().sum() / DEPTH                  # eps_p if spread evenly (|Omega| = 1)
        e0 = proj.eps_p(p, filtered=False)
        e1 = proj.filter(e0)
        dev_raw.append(e0.x.array[inner] / mean - 1)
        dev_filt.append(e1.x.array[inner] / mean - 1)
    meas_raw = np.sqrt(np.mean(np.square(dev_raw)))
    meas_filt = np.sqrt(np.mean(np.square(dev_filt)))
    pred_raw = np.sqrt(np.mean(rel_raw[inner] ** 2))
    pred_filt = np.sqrt(np.mean(rel_filt[inner] ** 2))
    # 6 x 225 nodal samples, correlated between neighbours (a few independent ones per ~4
    # nodes raw, per filter area L^2/h^2 ~ 2 filtered: >= 150 effective): the std estimate is
    # good to ~1/sqrt(2 * 150) = 6 %; 20 % is >3 sigma.
    assert meas_raw == pytest.approx(pred_raw, rel=0.2)
    assert meas_filt == pytest.approx(pred_filt, rel=0.2)
    assert meas_filt < 0.5 * meas_raw                    # predicted ratio ~0.3 here
    assert pred_filt < 0.5 * pred_raw


def test_filter_keeps_a_point_deposit_positive_and_spreads_it():
    mesh, _ = square(COMM, 20)        # right triangles: an M-matrix, so no undershoot
    cg, loc, proj = build(mesh, length=0.1)
    p = Parcels(2)
    x = np.full((50, 2), 0.23)
    p.add(x, 0.0, 1e-3, 2500.0, 1.0, cell=loc.search(x))
    e0 = proj.eps_p(p, filtered=False)
    e1 = proj.filter(e0)
    assert e1.x.array.min() >= -1e-12 * e0.x.array.max()
    assert e1.x.array.max() < 0.2 * e0.x.array.max()
    assert proj.integral(e1) == pytest.approx(proj.integral(e0), rel=1e-13)


def test_vector_deposit_equals_component_deposits():
    mesh, _ = hole_mesh(COMM, 0.1)
    cg, loc, proj = build(mesh)
    p = random_owned_parcels(cg, loc, 500, np.random.default_rng(3))
    q = np.random.default_rng(4).normal(size=(len(p), 2))
    vec = proj.deposit(q, p)
    pts = np.zeros((len(p), 3))
    pts[:, :2] = p.x
    for k in range(2):
        f = proj.deposit(q[:, k], p)
        assert np.abs(vec.eval(pts, p.cell)[:, k] - f.eval(pts, p.cell)[:, 0]).max() < 1e-12
        assert proj.integral(f) == pytest.approx(q[:, k].sum() / DEPTH, rel=1e-12)


def test_bad_input_is_refused():
    mesh, _ = square(COMM, 4)
    Q1 = compat.scalar_space(mesh, 1)
    with pytest.raises(ValueError, match="depth"):
        Projector(mesh, Q1)
    with pytest.raises(ValueError, match="length"):
        Projector(mesh, Q1, depth=DEPTH, length=-1.0)
    with pytest.raises(ValueError, match="P1"):
        Projector(mesh, compat.scalar_space(mesh, 2), depth=DEPTH)
    proj = Projector(mesh, Q1, depth=DEPTH)
    p = Parcels(2)
    p.add([[0.5, 0.5]], 0.0, 1e-3, 2500.0, 1.0)         # never located
    with pytest.raises(ValueError, match="cell = -1"):
        proj.eps_p(p)


def test_filter_solver_options_apply_to_their_projector_only():
    mesh, _ = square(COMM, 8)
    Q1 = compat.scalar_space(mesh, 1)
    cg, loc, _ = build(mesh)
    p = random_owned_parcels(cg, loc, 300, np.random.default_rng(5))
    results = []
    for opts in ({"ksp_type": "cg", "pc_type": "gamg"}, {}):
        proj = Projector(mesh, Q1, depth=DEPTH, length=0.2, cg=cg, petsc_options=opts)
        results.append(proj.eps_p(p))
        results.append(proj._ksp.getPC().getType())
    assert results[1] == "gamg" and results[3] == "cholesky"    # the default: factorised once
    # the same filtered field whichever solver (CG rtol 1e-10 against the direct solve)
    assert np.abs(results[0].x.array - results[2].x.array).max() < 1e-8 * results[2].x.array.max()


def test_case_filter_options_reach_the_simulation_projector():
    """[solver.filter] of a case file reaches the KSP of the simulation's projection (the
    Helmholtz filter), and the filter it then solves still conserves the deposited volume: the
    integral of the filtered eps_p is the parcels' total volume over the depth (the filter's
    M_L + L^2 K keeps sum_i m_i q_i; CG rtol 1e-12 here, so 1e-9 relative)."""
    from fempic.case import load_case
    from fempic.simulation import Simulation
    case = load_case("demos/cases/cylinder_small.toml",
                     ["mesh.size=0.004", "solver.filter.ksp_type=minres",
                      "solver.filter.pc_type=none", "solver.filter.ksp_rtol=1e-12"])
    sim = Simulation(case, COMM)
    ksp = sim.proj._ksp
    assert ksp.getType() == "minres" and ksp.getPC().getType() == "none"
    assert ksp.getTolerances()[0] == 1e-12
    volume = sim.parcels.volume().sum() / case.geometry.depth
    assert sim.proj.integral(sim.eps_p) == pytest.approx(volume, rel=1e-9)
