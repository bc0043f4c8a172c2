"""MP-PIC core verification: a single bead settles at the Wen-Yu terminal velocity.

One 106.7 um glass bead (particles.per_parcel = 1, so its drag on the gas is ~1e-10 of the gas
inertia and the air stays still) is released at rest in still air in a closed, tall box
(outlet.model = closed).  Its velocity must relax to the terminal velocity of the drag law,
eqs (5)-(6) at eps_g = 1, solved independently by fempic.models.drag.terminal_velocity:

    D(eps_g = 1, v_t) v_t = g (1 - rho_g / rho_p),

the buoyant gravity the parcels feel in the coupled code (the gas pressure is the gauge
pressure above ambient hydrostatics, so the ambient -grad p / rho_p = (rho_g / rho_p) g is in
g_eff and the computed grad p is ~0 here).  The backward-Euler drag update has the exact
steady state D v = g_eff, so the only discretisation error at the end is the unfinished
approach, ~exp(-t / tau) with tau ~ 0.05 s measured here (0.4 s: < 1e-3).
"""
import numpy as np
import pytest
from mpi4py import MPI

from fempic.case import load_case
from fempic.models.drag import terminal_velocity
from fempic.simulation import Simulation

H = 0.25      # m: the bead falls ~0.21 m in 0.4 s
OVERRIDES = ["obstacle.shape=none", "outlet.model=closed", "outlet.width=0.01",
             "geometry.width=0.02", f"geometry.height={H}", "geometry.feed_height=0.005",
             "geometry.outlet_height=0.005", "mesh.size=0.005", "mesh.size_obstacle=0.005",
             "particles.per_parcel=1", "particles.eps_init=1e-6", "time.dt=5e-4"]


@pytest.mark.parametrize("model", ["wenyu", "wenyu_ergun"])
def test_single_bead_terminal_velocity(model):
    case = load_case("demos/cases/cylinder_small.toml", OVERRIDES + [f"drag.model={model}"])
    sim = Simulation(case, comm=MPI.COMM_WORLD)
    par, gas = case.particles, case.gas
    x0 = np.array([[0.0, H + 0.004]]) if MPI.COMM_WORLD.rank == 0 else np.zeros((0, 2))
    assert sim.reset_parcels(x0, np.zeros_like(x0)) == 1
    v_t = terminal_velocity(model, par.diameter, par.density, gas.density, gas.viscosity,
                            g=9.81, eps_cp=par.eps_cp)
    # independent check of the reference: Stokes velocity times the Schiller-Naumann factor
    # at Re_t (eq. 6, Re < 1000): v_t = g' rho_p d^2 / (18 mu (1 + 0.15 Re^0.687)).
    Re = gas.density * v_t * par.diameter / gas.viscosity
    g_eff = 9.81 * (1 - gas.density / par.density)
    v_sn = g_eff * par.density * par.diameter ** 2 / (18 * gas.viscosity * (1 + 0.15 * Re ** 0.687))
    assert v_t == pytest.approx(v_sn, rel=1e-9)
    for _ in range(800):          # 0.4 s = ~8 relaxation times
        sim.step()
    v = np.concatenate(MPI.COMM_WORLD.allgather(sim.parcels.v))
    assert v.shape == (1, 2)
    print(f"terminal {model}: |v_y| = {abs(v[0, 1]):.6f} m/s, v_t = {v_t:.6f} m/s, "
          f"rel. error {abs(v[0, 1]) / v_t - 1:.2e}")
    # 1 %: the tolerance; the remaining approach error is ~1e-3 and the gas the
    # single bead sets in motion is ~1e-9 m/s
    assert abs(v[0, 1]) == pytest.approx(v_t, rel=0.01)
    assert v[0, 1] < 0
    assert abs(v[0, 0]) < 1e-3 * v_t
    assert sim.mass_balance()["parcels"]["lost"] == 0
