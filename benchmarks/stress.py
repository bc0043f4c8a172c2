"""Stress run of the parcel tracking: fast parcels aimed at the corners, nothing may be lost.

The case is demos/cases/cylinder_small.toml with a plate (four sharp corners) and ~1e5
parcels (particles.per_parcel 600), run in full (gas, drag, packing, feed, outlet).  Every
step, the parcels within `--radius` of a corner (the plate's four, the orifice's two edges,
the discharge section's two bottom corners) are given a displacement aimed at that corner,
through it to the far side, at a random speed up to `--speed` (10 m/s by default: 5 mm per
0.5 ms step, more than a cell): the walk must cross cells and ranks, reflect at the corner's
two faces (or revert a parcel it cannot resolve) and book the ones leaving through the
orifice.  Every step the ledger is checked (injected = inside + exited, in parcels and kg;
a difference is a MassBalanceError); at the end the counts are reported: parcel-steps, lost,
the walls' hits and reverts, the migrations, the fed parcels placed again.

    python benchmarks/stress.py [--parcel-steps 1e7] [--speed 10] [--radius 0.003]
    mpirun -n 2 python benchmarks/stress.py

Prints a table, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpi4py import MPI  # noqa: E402

from fempic.case import load_case  # noqa: E402
from fempic.simulation import Simulation  # noqa: E402

OVERRIDES = ["obstacle.shape=plate", "obstacle.size=0.012", "obstacle.thickness=0.002",
             "particles.per_parcel=600", "mesh.size=0.003"]


def corners(case) -> np.ndarray:
    g, o = case.geometry, case.obstacle
    L, T, Yc = o.size, o.thickness, o.center_y
    Wo, W, Ho = case.outlet.width, g.width, g.outlet_height
    return np.array([[-L / 2, Yc - T / 2], [L / 2, Yc - T / 2], [-L / 2, Yc + T / 2],
                     [L / 2, Yc + T / 2], [-Wo / 2, -Ho], [Wo / 2, -Ho], [-W / 2, -Ho],
                     [W / 2, -Ho]])


class StressedSimulation(Simulation):
    """The coupled step, with the displacements of the parcels near a corner replaced by fast
    ones aimed through it."""

    def __init__(self, case, comm, speed, radius, seed):
        super().__init__(case, comm)
        self.corners = corners(case)
        self.speed, self.radius = speed, radius
        self.rng = np.random.default_rng(seed + comm.rank)
        self.aimed = 0

    def _move(self, dx):
        x = self.parcels.x
        d2 = ((x[:, None, :] - self.corners[None, :, :]) ** 2).sum(axis=2)
        k = np.argmin(d2, axis=1)
        near = np.flatnonzero(d2[np.arange(len(x)), k] < self.radius ** 2)
        if near.size:
            aim = self.corners[k[near]] - x[near]
            aim += self.rng.normal(scale=0.1 * self.radius, size=aim.shape)   # about the corner
            aim /= np.linalg.norm(aim, axis=1, keepdims=True) + 1e-300
            u = self.speed * self.rng.uniform(0.2, 1.0, near.size)
            dx = dx.copy()
            dx[near] = (self.dt * u)[:, None] * aim
            v = self.parcels.v.copy()
            v[near] = u[:, None] * aim
            self.parcels.v = v
            self.aimed += near.size
        super()._move(dx)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parcel-steps", type=float, default=1e7)
    ap.add_argument("--speed", type=float, default=10.0, help="m/s, the fastest aimed parcel")
    ap.add_argument("--radius", type=float, default=0.003, help="m, around each corner")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    case = load_case(ROOT / "demos" / "cases" / "cylinder_small.toml", OVERRIDES)
    sim = StressedSimulation(case, comm, args.speed, args.radius, args.seed)
    done, steps, tic = 0, 0, time.perf_counter()
    while done < args.parcel_steps:
        done += comm.allreduce(len(sim.parcels))
        sim.step()                       # checks the ledger: MassBalanceError if it is off
        steps += 1
    wall = time.perf_counter() - tic
    mb = sim.mass_balance()
    aimed = comm.allreduce(sim.aimed)
    out = dict(benchmark="stress", ranks=comm.size, steps=steps, parcel_steps=int(done),
               parcels=mb["parcels"]["inside"], aimed=aimed, lost=mb["parcels"]["lost"],
               lost_kg=mb["lost"], injected=mb["parcels"]["injected"],
               exited=mb["parcels"]["exited"], stats=dict(sim.stats), wall_s=round(wall, 1),
               speed=args.speed, radius=args.radius)
    if comm.rank == 0:
        for k in ("ranks", "steps", "parcel_steps", "aimed", "parcels", "injected", "exited",
                  "lost"):
            print(f"{k:>14} {out[k]}")
        for k, v in out["stats"].items():
            print(f"{k:>14} {v}")
        print(json.dumps(out))
    return 0 if out["lost"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
