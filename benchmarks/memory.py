"""Memory per parcel: the parcel state, and the peak of what one coupled step allocates.

Two figures per parcel count N:

- ``state_bytes_per_parcel``: the bytes of the structure of arrays that is the parcel state
  (fempic.particles.parcels.Parcels: x, v, d, rho, n, cell, id and the extra fields the
  coupled step keeps, D) divided by N: what a rank holds between steps;
- ``step_peak_bytes_per_parcel``: the peak of the numpy memory allocated during one coupled
  step of fempic.simulation.Simulation (tracemalloc, which sees numpy's buffers), above what
  was allocated before it, divided by N: the temporaries of a step.

The case is demos/cases/cylinder_small.toml (its mesh and physics) with the parcel count set by
particles.per_parcel, so that N covers 1e4-1e6 parcels on the same mesh.  Prints a table, then
one JSON object on the last line.

    python benchmarks/memory.py [--case CASE.toml] [--per-parcel 5000 500 50]
"""
from __future__ import annotations

import argparse
import json
import sys
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpi4py import MPI  # noqa: E402

from fempic.case import load_case  # noqa: E402
from fempic.simulation import Simulation  # noqa: E402


def state_bytes(p) -> int:
    """Bytes of every per-parcel array of a Parcels."""
    arrays = [p.x, p.v, p.d, p.rho, p.n, p.cell, p.id, *p.extra.values()]
    return int(sum(a.nbytes for a in arrays))


def measure(case_path, per_parcel, comm):
    case = load_case(case_path, [f"particles.per_parcel={per_parcel}"])
    sim = Simulation(case, comm)
    sim.step()                                   # caches, compiled kernels, factorisations
    n = comm.allreduce(len(sim.parcels))
    state = comm.allreduce(state_bytes(sim.parcels))
    tracemalloc.start()
    tracemalloc.reset_peak()
    before, _ = tracemalloc.get_traced_memory()
    sim.step()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    step_peak = comm.allreduce(peak - before)
    return {"per_parcel": per_parcel, "parcels": n, "state_bytes": state,
            "state_bytes_per_parcel": state / n, "step_peak_bytes": step_peak,
            "step_peak_bytes_per_parcel": step_peak / n}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default=str(ROOT / "demos" / "cases" / "cylinder_small.toml"))
    ap.add_argument("--per-parcel", type=float, nargs="+", default=[5000.0, 500.0, 50.0])
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    runs = [measure(args.case, pp, comm) for pp in args.per_parcel]
    if comm.rank == 0:
        print(f"{'parcels':>9} {'state B/parcel':>15} {'step peak B/parcel':>19}")
        for r in runs:
            print(f"{r['parcels']:9d} {r['state_bytes_per_parcel']:15.1f} "
                  f"{r['step_peak_bytes_per_parcel']:19.1f}")
        print(json.dumps({"benchmark": "memory", "case": args.case, "ranks": comm.size,
                          "runs": runs,
                          "state_bytes_per_parcel": max(r["state_bytes_per_parcel"]
                                                        for r in runs),
                          "step_peak_bytes_per_parcel": max(r["step_peak_bytes_per_parcel"]
                                                            for r in runs)}))


if __name__ == "__main__":
    main()
