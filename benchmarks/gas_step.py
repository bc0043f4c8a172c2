"""Gas-phase cost: wall time per GasSolver step and per linear solve, dense regime.

The mesh is the paper's 2D channel (fempic.fem.geometry.create_domain of the case, default
demos/cases/cylinder.toml) at each --sizes value of mesh.size; the gas solver is the coupled
step's (fempic.simulation.coupled_gas_solver: the case's boundaries and [solver] options).  The
gas sees a dense bed: eps_p = 0.55 (eps_g = 0.45) with 5 % node-to-node noise, beta from the
Ergun branch (eq. 7) at a slip of 2 cm/s, f_p = beta v_p and j_p = eps_p v_p with v_p = (0, -2
cm/s) (particles flowing down); the noise is redrawn every step so that every eps_g-dependent
matrix really changes.  The first step (preconditioner set-up from scratch) is not timed.

    python benchmarks/gas_step.py [--case CASE.toml] [--sizes 0.00333 0.002] [--steps 10]
                                  [--ranks 1 2] [--set solver.momentum.pc_type=ilu ...]

For --ranks 2 the script re-launches itself under `mpirun -n 2` and collects that run's JSON.
Prints a table, then one JSON object on the last line: the first configuration's figures at top
level ({"cells", "gas_step_s", "solve_s": {momentum, pressure, correction}, "assemble_s", ...})
and every configuration under "runs".
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fempic.case import load_case  # noqa: E402
from fempic.fem.geometry import TAGS, create_domain  # noqa: E402
from fempic.registry import family  # noqa: E402
from fempic.simulation import coupled_gas_solver  # noqa: E402

EPS_P, SLIP = 0.55, 0.02


def ergun_beta(case, slip):
    """beta = eps_p rho_p D_2, eq. (7) with Re = rho_g |slip| d / mu_g multiplied out."""
    d, rho_p = case.particles.diameter, case.particles.density
    rho_g, mu_g = case.gas.density, case.gas.viscosity
    eps_p = EPS_P
    D_2 = 180 * eps_p * mu_g / ((1 - eps_p) * rho_p * d**2) + 2 * rho_g * slip / (rho_p * d)
    return eps_p * rho_p * D_2


def run(case_path, size, steps, comm, overrides=()):
    """Time `steps` gas steps on the case's mesh at mesh.size = size; figures as a dict."""
    case = load_case(case_path, [*overrides, f"mesh.size={size}"])
    t0 = time.perf_counter()
    dom = create_domain(case, comm)
    t_mesh = time.perf_counter() - t0
    t0 = time.perf_counter()
    bnd = family("outlet").create(case.outlet).boundaries(TAGS, dom.mesh.geometry.dim)
    gas = coupled_gas_solver(case, dom, bnd, set(TAGS.values()))
    t_setup = time.perf_counter() - t0
    rng = np.random.default_rng(1 + comm.rank)
    beta0 = ergun_beta(case, SLIP)
    v_p = np.array([0.0, -SLIP])
    gas.set_coupling(eps_g=np.full(gas.eps_g.x.array.size, 1.0 - EPS_P))
    n_q = gas.Q.dofmap.index_map.size_local + gas.Q.dofmap.index_map.num_ghosts
    n_v = gas.Q1v.dofmap.index_map.size_local + gas.Q1v.dofmap.index_map.num_ghosts
    assert n_v == n_q  # P1 vector blocks are numbered like the P1 scalar dofs
    records = []
    for k in range(steps + 1):
        gas.roll_eps_g()
        noise = 1.0 + 0.05 * rng.standard_normal(n_q)
        eps_p = np.clip(EPS_P * noise, 0.3, 0.6)
        beta = beta0 * noise
        # the coupled step's exchange terms: f_p = beta v_p (drag implicit in the gas),
        # j_p = eps_p v_p (the particle volume flux of the continuity equation)
        gas.set_coupling(eps_g=1.0 - eps_p, beta=beta, f_p=(beta[:, None] * v_p).ravel(),
                         j_p=(eps_p[:, None] * v_p).ravel())
        t0 = time.perf_counter()
        info = gas.step()
        info["total"] = time.perf_counter() - t0
        if k > 0:
            records.append(info)
    mean = lambda key: float(np.mean([r[key] for r in records]))  # noqa: E731
    solve = {name: float(np.mean([r["solves"][name] for r in records]))
             for name in ("momentum", "pressure", "correction")}
    its = {name: float(np.mean([r["iterations"][name] for r in records]))
           for name in ("momentum", "pressure", "correction")}
    out = {"mesh_size": size, "ranks": comm.size,
           "cells": dom.mesh.topology.index_map(dom.mesh.topology.dim).size_global,
           "velocity_dofs": gas.V.dofmap.index_map.size_global * gas.V.dofmap.index_map_bs,
           "pressure_dofs": gas.Q.dofmap.index_map.size_global,
           "gas_step_s": comm.allreduce(mean("total"), op=MPI.MAX),
           "assemble_s": comm.allreduce(mean("assemble"), op=MPI.MAX),
           "solve_s": {k: comm.allreduce(v, op=MPI.MAX) for k, v in solve.items()},
           "iterations": its, "steps": steps, "mesh_s": t_mesh, "setup_s": t_setup}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default=str(ROOT / "demos" / "cases" / "cylinder.toml"))
    ap.add_argument("--sizes", type=float, nargs="+", default=[0.00333, 0.002])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                    help="case overrides, e.g. --set solver.momentum.pc_type=ilu")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    if args.child or comm.size > 1:  # one configuration set on the ranks we were given
        runs = [run(args.case, s, args.steps, comm, args.overrides) for s in args.sizes]
        if comm.rank == 0:
            print(json.dumps({"runs": runs}))
        return
    runs = []
    for ranks in args.ranks:
        if ranks == 1:
            runs += [run(args.case, s, args.steps, comm, args.overrides) for s in args.sizes]
            continue
        mpirun = shutil.which("mpirun")
        if mpirun is None:
            print(f"mpirun not found: skipping {ranks} ranks", file=sys.stderr)
            continue
        cmd = [mpirun, "--allow-run-as-root", "--oversubscribe", "-n", str(ranks), sys.executable,
               __file__, "--child", "--case", args.case, "--steps", str(args.steps),
               "--sizes", *map(str, args.sizes), *(f"--set={o}" for o in args.overrides)]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT),
                                                           os.environ.get("PYTHONPATH", "")]))
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            sys.exit(f"{ranks}-rank run failed:\n{res.stderr[-3000:]}")
        runs += json.loads(res.stdout.strip().splitlines()[-1])["runs"]
    print(f"{'size':>8} {'ranks':>5} {'cells':>7} {'step s':>8} {'assemble':>9} {'momentum':>9} "
          f"{'pressure':>9} {'correct.':>9}  its (m/p/c)")
    for r in runs:
        s = r["solve_s"]
        it = r["iterations"]
        print(f"{r['mesh_size']:8.5f} {r['ranks']:5d} {r['cells']:7d} {r['gas_step_s']:8.4f} "
              f"{r['assemble_s']:9.4f} {s['momentum']:9.4f} {s['pressure']:9.4f} "
              f"{s['correction']:9.4f}  {it['momentum']:.0f}/{it['pressure']:.0f}/"
              f"{it['correction']:.0f}")
    print(json.dumps({**runs[0], "runs": runs}))


if __name__ == "__main__":
    main()
