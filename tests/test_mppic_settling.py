"""MP-PIC core verification: a suspension settles into a bed that respects close packing and
stays still (issue 3, item 11).

Parcels fill a closed column (outlet.model = closed; 20 mm x 35 mm in all, 282 triangles,
~2400 parcels) uniformly at eps_p = 0.3 (the simulation's jittered lattice, particles.eps_init)
at rest in still air.  The fine powder's settling is gas-limited: the air it displaces has to
escape upward through the forming bed; the bed surface stops moving after ~0.15 s here.

References (conservation / model limits, no fitted numbers):
- the packing model (eq 9, implicit granular pressure) must keep the filtered eps_p (sim.eps_p,
  the field the gas and the stress see) at or below eps_cp: max over nodes <= 1.02 eps_cp;
- a settled bed carries its weight by the granular pressure and is at rest: the mean parcel
  speed |v_p| stays below 1 mm/s (the issue's number; the settling speed was ~0.1 m/s, so
  that is 1 % of it) over a 1 s window after settling;
- the parcels stay where the bed put them: the bed's centre of mass moves < 0.1 mm over that
  1 s (a settling bed drops it at ~0.05 m/s; 0.1 mm is a quarter of the ~0.4 mm parcel
  spacing in the bed).

dt = 1e-3 s (twice the case value) keeps the 1.2 s of simulated time within ~60 s on one core.
"""
import numpy as np
import pytest
from mpi4py import MPI

from fempic.case import load_case
from fempic.simulation import Simulation

OVERRIDES = ["obstacle.shape=none", "outlet.model=closed", "outlet.width=0.01",
             "geometry.width=0.02", "geometry.height=0.03", "geometry.feed_height=0.0025",
             "geometry.outlet_height=0.0025", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
             "particles.per_parcel=2000", "particles.eps_init=0.3", "observe.lines_y=[0.01]",
             "time.dt=1e-3"]
T_SETTLE = 0.2      # s: the free surface is still to 0.1 mm from 0.15 s on (measured)
T_WINDOW = 1.0      # s: the window


@pytest.fixture(scope="module")
def settled():
    comm = MPI.COMM_WORLD
    case = load_case("demos/cases/cylinder_small.toml", OVERRIDES)
    sim = Simulation(case, comm=comm)
    n0 = sim.mass_balance()["parcels"]["inside"]
    for _ in range(int(round(T_SETTLE / sim.dt))):
        sim.step()
    top0 = comm.allreduce(sim.parcels.x[:, 1].max(initial=-np.inf), op=MPI.MAX)
    ycm0 = comm.allreduce(sim.parcels.x[:, 1].sum()) / comm.allreduce(len(sim.parcels))
    eps_max, speed, vys = [], [], []
    for _ in range(int(round(T_WINDOW / sim.dt))):
        sim.step()
        eps_max.append(comm.allreduce(sim.eps_p.x.array.max(initial=0.0), op=MPI.MAX))
        s = np.linalg.norm(sim.parcels.v, axis=1)
        speed.append(comm.allreduce(s.sum()) / comm.allreduce(s.size))
        vys.append(comm.allreduce(sim.parcels.v[:, 1].sum()) / comm.allreduce(s.size))
    top1 = comm.allreduce(sim.parcels.x[:, 1].max(initial=-np.inf), op=MPI.MAX)
    ycm1 = comm.allreduce(sim.parcels.x[:, 1].sum()) / comm.allreduce(len(sim.parcels))
    out = dict(sim=sim, n0=n0, eps_max=np.array(eps_max), speed=np.array(speed),
               vy=float(np.mean(vys)), top0=top0, top1=top1, ycm0=ycm0, ycm1=ycm1,
               eps_cp=case.particles.eps_cp)
    print(f"\nsettling: max eps_p {out['eps_max'].max():.4f} (eps_cp {out['eps_cp']}), "
          f"mean |v_p| over the window {out['speed'].mean() * 1e3:.2f} mm/s "
          f"(last step {out['speed'][-1] * 1e3:.2f}), free surface {top0 * 1e3:.3f} -> "
          f"{top1 * 1e3:.3f} mm, centre of mass {ycm0 * 1e3:.4f} -> {ycm1 * 1e3:.4f} mm")
    return out


def test_settled_bed_respects_close_packing(settled):
    # 2 %: the bound on the filtered eps_p over eps_cp (the implicit packing solve
    # itself converges to 1e-8; the rest is the filter's overshoot at the bed's edges)
    assert settled["eps_max"].max() <= 1.02 * settled["eps_cp"]
    # the bed has formed: its bulk is far denser than the 0.3 suspension
    assert settled["eps_max"].min() > 0.45
    # the bed no longer sinks nor swells (0.1 mm: a quarter of the ~0.4 mm parcel spacing)
    assert abs(settled["ycm1"] - settled["ycm0"]) < 1e-4
    bal = settled["sim"].mass_balance()
    assert bal["parcels"]["lost"] == 0 and bal["parcels"]["exited"] == 0
    assert bal["parcels"]["inside"] == settled["n0"]


def test_settled_bed_is_still(settled):
    # 1 mm/s: the bound, 1 % of the ~0.1 m/s settling speed (measured: 0.69 mm/s at
    # dt = 1e-3 s with the shipped collision damping, 0.75 without; the velocity a parcel
    # keeps is the one it moved with, fempic.simulation)
    assert settled["speed"].mean() < 1e-3
    # no coherent sinking hidden in the speeds: the mean v_y of a still bed is ~0 (measured
    # +0.01 mm/s without damping; a packing correction that moves the positions by more than
    # the velocity it stores leaves a still bed with a stored v_y of -5.8 mm/s)
    vy = settled["vy"]
    assert abs(vy) < 0.2e-3
