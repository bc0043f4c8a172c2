"""Strong scaling of the coupled step over MPI ranks, what each rank holds and sends, and a model
that projects the step time to a cluster.

    python benchmarks/scaling.py [--case demos/cases/cylinder.toml] [--ranks 1 2]
                                 [--steps 40] [--warmup 10] [--repeat 2] [--set K=V ...]
                                 [--alpha 1.5e-6] [--bandwidth 1e10] [--k3d 3]
    python benchmarks/scaling.py --from OUTPUT.txt --alpha 2e-5 --bandwidth 1.2e9

Measured (each rank count in a fresh `mpirun -n P` process, the rank counts alternating,
`--repeat` times, so that the machine's drift cancels in the ratio of a pair):
- seconds per step (the slowest rank, between barriers) and per phase; the speed-up
  t(1) / t(P) of each pair, with the load average before each run (os.getloadavg: on a
  2-core machine a speed-up needs load < 1 from everything else);
- per rank: owned cells, parcels, the parcel arrays' bytes, the peak resident set (RSS);
- per rank and step: parcels and bytes the migration sent; PETSc's messages, bytes and global
  reductions (its log: VecScatter, MatMult, PCApply, VecNorm, VecMDot, VecDot, assembly);
  dolfinx's ghost updates (Vector.scatter_forward / scatter_reverse, counted, with the bytes of
  their ghosts); fempic's own collective calls (a counting wrapper round Simulation.comm).

Model (`project`): t(P) = k3d w_cell C / P + w_parcel N / P + t_net(P), with w_cell (the
gas and coupling seconds per cell and step) and w_parcel (the parcel seconds per parcel and
step) from the 1-rank run, and
    t_net(P) = R alpha ceil(log2 P) + S n_nbr(P) alpha + S g(P) 8 / bandwidth + m(P) / bandwidth
with R the global reductions per step, S the halo exchanges per step (both measured on 2
ranks), n_nbr(P) = min(P - 1, 14) neighbours per part (a compact 3D part of a graph-partitioned
tetrahedral mesh has 10-20), g(P) the ghost values per exchange, scaled from the measured 2-rank
halo as a part's surface, (C / P)^(2/3) in 3D, and m(P) the migration's bytes, scaled with the
parcels crossing a part's surface.  Assumptions, stated with the output: the paper's rig in 3D
has 10x the 2D cell count (the 15 mm gap resolved) and 10x the parcels (the same parcels per
cell); a 3D cell costs k3d times a 2D one (P2 tetrahedra: 30x30 element matrices against
12x12); the KSP iterations do not grow with P (GAMG on the pressure; SOR on the momentum
becomes block SOR, which does not hold in general); alpha, bandwidth of the network (defaults:
InfiniBand EDR, 1.5 us, 10 GB/s; --alpha 2e-5 --bandwidth 1.2e9 for 10 Gb Ethernet).
Prints a table, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYTHON = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv").exists() else sys.executable

#: PETSc events whose messages, bytes and reductions are counted
EVENTS = ("VecScatterBegin", "MatAssemblyBegin", "VecNorm", "VecMDot", "VecDot",
          "VecDotNorm2", "VecTDot")


class CountingComm:
    """A communicator that counts fempic's collective calls and forwards everything."""

    COLLECTIVES = ("allreduce", "Allreduce", "Reduce", "reduce", "allgather", "Allgather",
                   "gather", "bcast", "Bcast", "alltoall", "Alltoallv", "barrier", "Barrier")

    def __init__(self, comm):
        self._comm = comm
        self.calls = 0

    def __getattr__(self, name):
        attr = getattr(self._comm, name)
        if name in self.COLLECTIVES:
            def counted(*a, **k):
                self.calls += 1
                return attr(*a, **k)
            return counted
        return attr


def _count_scatters():
    """Count dolfinx's ghost updates and their ghost bytes (patched on the Vector class)."""
    import dolfinx
    tally = {"calls": 0, "bytes": 0}
    for cls in (dolfinx.cpp.la.Vector_float64,):
        for meth in ("scatter_forward", "scatter_reverse"):
            orig = getattr(cls, meth)

            def wrapped(self, *a, _orig=orig, **k):
                tally["calls"] += 1
                tally["bytes"] += 8 * self.bs * self.map.num_ghosts
                return _orig(self, *a, **k)
            setattr(cls, meth, wrapped)
    return tally


def worker(case_path, overrides, steps, warmup):
    """One measurement under mpirun: a JSON line from rank 0."""
    from petsc4py import PETSc
    PETSc.Log.begin()
    import numpy as np
    from mpi4py import MPI
    sys.path.insert(0, str(ROOT))
    from fempic.case import load_case
    from fempic.simulation import Simulation
    comm = MPI.COMM_WORLD
    case = load_case(case_path, overrides)
    t0 = time.perf_counter()
    sim = Simulation(case, comm)
    setup = time.perf_counter() - t0
    for _ in range(warmup):
        sim.step()
    scat = _count_scatters()
    iters, solve_s = {}, {}
    gas_step = sim.gas.step

    def counted_gas_step():             # the gas solves' KSP iterations and seconds
        out = gas_step()
        for k, n in out.get("iterations", {}).items():
            iters[k] = iters.get(k, 0) + n
        for k, t in out.get("solves", {}).items():
            solve_s[k] = solve_s.get(k, 0.0) + t
        solve_s["assemble"] = solve_s.get("assemble", 0.0) + out.get("assemble", 0.0)
        return out
    sim.gas.step = counted_gas_step
    counting = CountingComm(sim.comm)
    sim.comm = counting
    ev = lambda: {n: PETSc.Log.Event(n).getPerfInfo() for n in EVENTS}
    e0, tim0, tr0 = ev(), dict(sim.timing), dict(sim.traffic)
    comm.Barrier()
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    comm.Barrier()
    wall = (time.perf_counter() - t0) / steps
    e1 = ev()
    per = lambda key: sum(e1[n][key] - e0[n][key] for n in EVENTS) / steps
    row_bytes = 8 * (sim.parcels.ncols + 2 + sim.gdim)
    p = sim.parcels
    parcel_bytes = sum(a.nbytes for a in (p.x, p.v, p.d, p.rho, p.n, p.cell, p.id)) + \
        sum(a.nbytes for a in p.extra.values())
    n_nbr = int(len(np.unique(sim.cg.nbr_rank[sim.cg.nbr_rank >= 0])))
    mine = dict(
        cells=int(sim.cg.n_owned), ghost_cells=int(sim.cg.n_cells - sim.cg.n_owned),
        interface_facets=int(np.count_nonzero(sim.cg.nbr_rank >= 0)), neighbours=n_nbr,
        parcels=len(p), parcel_bytes=int(parcel_bytes),
        rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        phases={k: (sim.timing[k] - tim0[k]) / steps for k in ("gas", "parcels", "coupling")},
        migration_parcels=(sim.traffic["parcels_sent"] - tr0["parcels_sent"]) / steps,
        migration_bytes=(sim.traffic["parcels_sent"] - tr0["parcels_sent"]) * row_bytes / steps,
        petsc_messages=per("numMessages"), petsc_bytes=per("messageLength"),
        petsc_reductions=per("numReductions"),
        petsc_scatters=(e1["VecScatterBegin"]["count"] - e0["VecScatterBegin"]["count"]) / steps,
        dolfinx_scatters=scat["calls"] / steps, dolfinx_scatter_bytes=scat["bytes"] / steps,
        fempic_collectives=counting.calls / steps,
        gas_ksp_iterations={k: n / steps for k, n in iters.items()},
        gas_seconds={k: t / steps for k, t in solve_s.items()})
    ranks = comm.gather(mine, root=0)
    if comm.rank == 0:
        print(json.dumps(dict(ranks=comm.size, s_per_step=wall, setup_s=setup,
                              cells=sum(r["cells"] for r in ranks),
                              parcels=sum(r["parcels"] for r in ranks), per_rank=ranks)))


def run(P, args):
    cmd = [PYTHON, __file__, "--worker", "--case", args.case, "--steps", str(args.steps),
           "--warmup", str(args.warmup)] + sum((["--set", s] for s in args.set), [])
    if P > 1 or shutil.which("mpirun"):
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", str(P)] + cmd
    load = os.getloadavg()[0]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                         env=dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1",
                                  OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1"))
    if out.returncode != 0:
        raise SystemExit(f"scaling: {P} ranks failed:\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["load_before"] = load
    return res


def project(serial, two, P_list, alpha, bandwidth, k3d, cells_factor=10.0,
            parcels_factor=10.0):
    """The model of the module docstring: seconds per step at each P for the 3D rig."""
    ph = serial["per_rank"][0]["phases"]
    C2, N2 = serial["cells"], serial["parcels"]
    w_cell = (ph["gas"] + ph["coupling"]) / C2
    w_parcel = ph["parcels"] / N2
    r2 = two["per_rank"]
    R = max(r["petsc_reductions"] + r["fempic_collectives"] for r in r2)
    S = max(r["petsc_scatters"] + r["dolfinx_scatters"] for r in r2)
    # ghost values per exchange at 2 ranks, per interface facet (2D): the halo's depth
    ghost_vals = max((r["petsc_bytes"] / 2 + r["dolfinx_scatter_bytes"]) / 8.0 / S for r in r2)
    facets2 = max(r["interface_facets"] for r in r2)
    per_facet = ghost_vals / max(facets2, 1)
    mig_per_facet = max(r["migration_bytes"] for r in r2) / max(facets2, 1)
    C3, N3 = cells_factor * C2, parcels_factor * N2
    rows = []
    for P in P_list:
        n_nbr = min(P - 1, 14)
        # a compact 3D part of C3/P tetrahedra has about 6 (C3/P)^(2/3) surface facets (a
        # cube of (C3/P)/5 unit cubes, 5 tetrahedra each, 2 triangles per cube face)
        surface = 0.0 if P == 1 else 6.0 * 2.0 * ((C3 / P) / 5.0) ** (2.0 / 3.0)
        g = per_facet * surface
        m = mig_per_facet * surface
        compute = k3d * w_cell * C3 / P + w_parcel * N3 / P
        net = (R * alpha * math.ceil(math.log2(P)) if P > 1 else 0.0) + \
            (S * n_nbr * alpha + S * g * 8.0 / bandwidth + m / bandwidth if P > 1 else 0.0)
        rows.append(dict(ranks=P, compute_s=compute, network_s=net, s_per_step=compute + net))
    t1 = rows[0]["s_per_step"] if P_list[0] == 1 else None
    for r in rows:
        r["speedup"] = t1 / r["s_per_step"] if t1 else None
        r["efficiency"] = r["speedup"] / r["ranks"] if t1 else None
    inputs = dict(w_cell_s=w_cell, w_parcel_s=w_parcel, reductions_per_step=R,
                  halo_exchanges_per_step=S, ghost_values_per_interface_facet=per_facet,
                  migration_bytes_per_interface_facet=mig_per_facet, cells_3d=C3,
                  parcels_3d=N3, k3d=k3d, alpha_s=alpha, bandwidth_Bps=bandwidth)
    return rows, inputs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", default=str(ROOT / "demos/cases/cylinder.toml"))
    ap.add_argument("--set", action="append", default=[], metavar="K=V")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--alpha", type=float, default=1.5e-6, help="network latency, s")
    ap.add_argument("--bandwidth", type=float, default=1e10, help="network bandwidth, B/s")
    ap.add_argument("--k3d", type=float, default=3.0, help="cost of a 3D cell / a 2D cell")
    ap.add_argument("--project", type=int, nargs="+", default=[1, 8, 64, 512])
    ap.add_argument("--from", dest="from_json", metavar="FILE",
                    help="no runs: the measurements of an earlier output (its last line), "
                         "projected again with this --alpha, --bandwidth, --k3d")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.case, args.set, args.steps, args.warmup)
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text().strip().splitlines()[-1])
        runs = {int(P): r for P, r in saved["runs"].items()}
        args.ranks, args.repeat = sorted(runs), min(len(r) for r in runs.values())
    else:
        runs = {P: [] for P in args.ranks}
        for _ in range(args.repeat):
            for P in args.ranks:
                runs[P].append(run(P, args))
    base = args.ranks[0]
    print(f"{'ranks':>5} {'s/step':>8} {'speed-up':>9} {'load':>5} {'parcels/rank':>13} "
          f"{'parcel MB/rank':>15} {'RSS MB/rank':>12} {'sent B/step/rank':>17}")
    pairs = []
    for i in range(args.repeat):
        for P in args.ranks:
            r = runs[P][i]
            sp = runs[base][i]["s_per_step"] / r["s_per_step"]
            if P != base:
                pairs.append(dict(ranks=P, speedup=sp, load_before=r["load_before"],
                                  load_before_base=runs[base][i]["load_before"]))
            pr = r["per_rank"]
            sent = max(x["migration_bytes"] + x["petsc_bytes"] / 2 + x["dolfinx_scatter_bytes"]
                       for x in pr)
            print(f"{P:>5} {r['s_per_step']:8.4f} {sp:9.2f} {r['load_before']:5.2f} "
                  f"{max(x['parcels'] for x in pr):>13} "
                  f"{max(x['parcel_bytes'] for x in pr) / 1e6:15.2f} "
                  f"{max(x['rss_mb'] for x in pr):12.0f} {sent:17.0f}")
    out = dict(case=args.case, overrides=args.set, steps=args.steps, warmup=args.warmup,
               runs=runs, pairs=pairs)
    if 1 in runs and any(P > 1 for P in runs):
        two = runs[min(P for P in runs if P > 1)][-1]
        rows, inputs = project(runs[1][-1], two, args.project, args.alpha, args.bandwidth,
                               args.k3d)
        print("\nmodel, the rig in 3D (assumptions in benchmarks/scaling.py):")
        print(f"{'ranks':>6} {'compute s':>10} {'network s':>10} {'s/step':>9} {'speed-up':>9} "
              f"{'efficiency':>10}")
        for r in rows:
            print(f"{r['ranks']:>6} {r['compute_s']:10.4f} {r['network_s']:10.4f} "
                  f"{r['s_per_step']:9.4f} {r['speedup']:9.1f} {r['efficiency']:10.2f}")
        out.update(model=rows, model_inputs=inputs)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
