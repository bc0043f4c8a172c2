"""The reduced small case for tests/test_mppic_mpi.py: run serially or under mpirun.

`python tests/_mppic_mpi_run.py` (optionally under `mpirun -n 2`) builds a reduced cylinder_small
(20 mm x 40 mm channel, 5 mm feed and discharge sections, no obstacle, 6 mm orifice open,
~6350 parcels), runs N_STEPS steps (or argv[1]) and prints one JSON object on its last line
(rank 0): the ranks, the global parcel count and mass at t = 0, m_dot over [T0, t_end] with
its batch-means standard error (fempic.observe.observables.MassFluxMeter.summary), the sums of
the initial parcels' positions and squared positions, the particle volume in each profile bin
and field cell of the camera's first frame, and the mass balance.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fempic.case import load_case  # noqa: E402
from fempic.run import Observer  # noqa: E402
from fempic.simulation import Simulation  # noqa: E402

OVERRIDES = ["obstacle.shape=none", "outlet.model=orifice", "outlet.width=0.006",
             "geometry.width=0.02", "geometry.height=0.04", "geometry.feed_height=0.005",
             "geometry.outlet_height=0.005", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
             "particles.per_parcel=2000", "observe.lines_y=[0.02]"]
N_STEPS = 300        # 0.15 s at dt = 5e-4 s (argv[1] overrides)
T0 = 0.05            # s: the discharge is established by then (measured: m_dot flat from 0.03 s)


def run(comm=MPI.COMM_WORLD, n_steps=N_STEPS):
    case = load_case(str(ROOT / "demos/cases/cylinder_small.toml"), OVERRIDES)
    sim = Simulation(case, comm=comm)
    b0 = sim.mass_balance()
    # the bed's parcel set, order-free: sums of the positions and of their squares
    x = sim.parcels.x
    moments = comm.allreduce(np.concatenate([x.sum(axis=0), (x ** 2).sum(axis=0)]))
    # the camera's first frame, each rank binning its own parcels (fempic.run.Observer)
    camera = Observer(case, comm)
    camera.sample(sim)
    frame = None
    if comm.rank == 0:
        frame = dict(profile_volume=np.nan_to_num(camera.profiles._samples[0][0]).ravel().tolist(),
                     field_volume=camera.field._blocks[0][2][0].ravel().tolist())
    tic = time.perf_counter()
    for _ in range(n_steps):
        sim.step()
    s = sim.discharge.meter.summary(T0, sim.t, n_batches=10)
    b = sim.mass_balance()
    return {"ranks": comm.size, "n0": b0["parcels"]["inside"], "kg0": b0["inside"],
            "x_moments": moments.tolist(), "frame0": frame,
            "m_dot": s["mass_flux"], "m_dot_err": s["mass_flux_err"], "t_end": sim.t,
            "exited": b["parcels"]["exited"], "lost": b["parcels"]["lost"],
            "wall_s": time.perf_counter() - tic}


if __name__ == "__main__":
    out = run(n_steps=int(sys.argv[1]) if len(sys.argv) > 1 else N_STEPS)
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(out))
