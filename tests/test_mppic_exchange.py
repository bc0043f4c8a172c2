"""MP-PIC core verification: the gas-particle momentum exchange is equal and opposite.

The simulation's step (fempic.simulation.Simulation.step) gives each parcel the implicit drag
force m_p D_p (v_g(x_p) - v*_p) (the backward-Euler predictor: m_p (v*_p - v_p)/dt minus the
other forces), and deposits, as P1 densities per unit volume (the plane's area times the depth
in 2D), beta = sum m_p D_p phi_i / V_i and f_p = sum m_p D_p v*_p phi_i / V_i; the gas feels
-(beta v_g - f_p) per unit volume (fempic.gas, implicit_drag).  Total force on the gas:

    F_gas = -depth * int (beta v_g - f_p) dx,      F_parcels = sum_p m_p D_p (v_g(x_p) - v*_p).

- For a UNIFORM gas velocity v_g the two are equal and opposite to round-off: the lumped P1
  deposit conserves int q dx = sum_p Q_p / depth exactly (sum_i phi_i = 1), and the conservative
  filter keeps the integral (fempic.fem.projection).  Tolerance 1e-12 relative to sum |m D v|.
- For a NON-UNIFORM gas field they differ by the P2 -> parcel -> P1 interpolation: the parcels
  see v_g(x_p), the gas the weight sum_i phi_i(x_p) (int phi_i v_g dx / int phi_i dx), a
  lumped L2 projection of v_g onto P1 evaluated at x_p.  Per parcel that is O(h) on an
  unstructured mesh (a node's patch average is offset from the node by O(h)), but the offsets
  cancel to O(h^2) when summed against a parcel density that is smooth on the mesh scale (the
  nodal quadrature is exact for linear functions), so F_parcels + F_gas = O(h^2) for a smooth
  v_g and smooth parcel density; with a few random parcels per cell, the Poisson noise leaves
  an O(h) sum (1.9e-3, 1.2e-3, 6.0e-4 at h = 4, 2, 1 mm with 4000 random parcels; with the
  filter on, the deposit is smoothed over the filter length instead and
  the mismatch is O(L^2)).  Measured here without the filter (projection.model = lumped) on
  three meshes: each halving of h must cut it by more than 2.5 (4 for O(h^2); 2.5 leaves room
  for the pre-asymptotic and boundary terms, and still excludes O(h), a factor 2).
"""
import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from fempic.case import load_case
from fempic.simulation import Simulation

W, H, HF, HO = 0.02, 0.03, 0.004, 0.004


def _case(h, extra=()):
    return load_case("demos/cases/cylinder_small.toml", [
        "obstacle.shape=none", "outlet.model=closed", "outlet.width=0.01",
        f"geometry.width={W}", f"geometry.height={H}", f"geometry.feed_height={HF}",
        f"geometry.outlet_height={HO}", f"mesh.size={h}", f"mesh.size_obstacle={h}",
        "particles.per_parcel=2000", "particles.eps_init=0.3", "observe.lines_y=[0.01]",
        *extra])


def _exchange(sim):
    """(F_parcels, F_gas), each (gdim,), with the step's formulas for the current state."""
    comm = sim.comm
    par, gas = sim.case.particles, sim.case.gas
    p, dt = sim.parcels, sim.dt
    lam, vg, gradp, eps_p = sim._gas_at_parcels()
    slip = np.linalg.norm(vg - p.v, axis=1)
    D = sim.drag(1.0 - eps_p, slip, p.d, gas.density, gas.viscosity, p.rho, par.eps_cp)
    a_other = sim.g_eff[None, :] - gradp / p.rho[:, None]
    v_star = (p.v + dt * (D[:, None] * vg + a_other)) / (1.0 + D * dt)[:, None]
    m = p.mass()
    beta = sim.proj.deposit(m * D, p, lam=lam, filtered=sim.filtered)
    f_p = sim.proj.deposit((m * D)[:, None] * v_star, p, lam=lam, filtered=sim.filtered)
    F_parcels = comm.allreduce(((m * D)[:, None] * (vg - v_star)).sum(axis=0))
    F_gas = np.array([
        -sim.depth * comm.allreduce(fem.assemble_scalar(fem.form(
            (beta * sim.gas.u[k] - f_p[k]) * ufl.dx)))
        for k in range(sim.gdim)])
    scale = comm.allreduce((m * D * (np.linalg.norm(vg, axis=1)
                                     + np.linalg.norm(v_star, axis=1))).sum())
    return F_parcels, F_gas, scale


def _set_gas(sim, func):
    sim.gas.u.interpolate(func)
    sim.gas.u.x.scatter_forward()


@pytest.mark.parametrize("projection", ["filtered", "lumped"])
def test_exchange_uniform_gas_equal_and_opposite(projection):
    sim = Simulation(_case(0.0025, [f"projection.model={projection}"]), comm=MPI.COMM_WORLD)
    rng = np.random.default_rng(3)
    sim.parcels.v = rng.normal(0.0, 0.3, sim.parcels.v.shape)
    U = np.array([0.37, -0.81])
    _set_gas(sim, lambda x: np.tile(U[:, None], (1, x.shape[1])))
    F_p, F_g, scale = _exchange(sim)
    print(f"\nuniform v_g ({projection}): F_parcels = {F_p}, F_gas = {F_g}, "
          f"|sum|/scale = {np.abs(F_p + F_g).max() / scale:.2e}")
    assert np.abs(F_p).max() > 1e-3 * scale       # a real, non-trivial exchange
    # round-off: 1e-12 of the sum of the magnitudes (double precision over ~1e4 terms)
    assert np.abs(F_p + F_g).max() < 1e-12 * scale


def test_exchange_smooth_gas_mismatch_falls_as_h2():
    # parcels on a lattice 5x finer than the finest mesh: a parcel density smooth at the mesh
    # scale (with random positions, the Poisson noise of a few parcels per cell multiplies
    # the O(h) node-patch offsets and the sum falls only as O(h); see the docstring)
    s = 0.0002
    gx = -W / 2 + s * (np.arange(int(W / s)) + 0.5)
    gy = -HO + s * (np.arange(int((H + HF + HO) / s)) + 0.5)
    x = np.stack([a.ravel() for a in np.meshgrid(gx, gy, indexing="ij")], axis=1)
    v = np.random.default_rng(5).normal(0.0, 0.1, x.shape)
    if MPI.COMM_WORLD.rank != 0:
        x, v = x[:0], v[:0]
    k = np.pi / (H + HF + HO)

    def smooth(X):        # a smooth, non-uniform gas velocity (m/s)
        return np.stack([0.2 * np.sin(2 * np.pi * X[0] / W) * np.cos(k * (X[1] + HO)),
                         -0.5 + 0.3 * np.cos(np.pi * X[0] / W) * np.sin(2 * k * (X[1] + HO))])
    rel = []
    for h in (0.004, 0.002, 0.001):
        sim = Simulation(_case(h, ["projection.model=lumped", "particles.per_parcel=200"]),
                         comm=MPI.COMM_WORLD)
        sim.reset_parcels(x, v)
        _set_gas(sim, smooth)
        F_p, F_g, scale = _exchange(sim)
        rel.append(np.abs(F_p + F_g).max() / np.abs(F_p).max())
    print(f"\nsmooth v_g: |F_parcels + F_gas| / |F_parcels| at h = 4, 2, 1 mm: "
          + ", ".join(f"{r:.3e}" for r in rel))
    assert rel[0] > 1e-6                     # the mismatch is real, not round-off
    assert rel[0] / rel[1] > 2.5 and rel[1] / rel[2] > 2.5
