"""The coupled step's cost: seconds per step and parcel-steps per second of a case, and the same
side by side with another checkout of fempic.

One measurement: `Simulation(case)`, `--warmup` steps (compiled kernels loaded, factorisations
and preconditioners built, forms compiled), then `--steps` steps timed; the seconds per step of
each phase come from `Simulation.timing` (gas, parcels, coupling).  The first-call cost of the
compiled kernels (numba: compiled once per machine, then loaded from its cache; point
NUMBA_CACHE_DIR at an empty directory to time a first compile) is reported as
`kernels_first_call_s` when this checkout has them.

    python benchmarks/step.py [--case demos/cases/cylinder_small.toml] [--set K=V ...]
                              [--steps 100] [--warmup 5] [--vs-tree DIR | --vs-set K=V ...]
                              [--repeat 3]

With `--vs-tree DIR` (another checkout, e.g. a git worktree of an older commit) the same
measurement runs alternately in this checkout and in DIR, each in a fresh process, `--repeat`
times (A B A B ...), and the ratio of the seconds per step (DIR / this) is given per pair: the
machine's drift cancels in the ratio.  With `--vs-set K=V` the other side is this checkout
with those keys set as well (a model's cost: `--vs-set frictional.model=mu_i`).  Prints a
table, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(case_path, overrides, steps, warmup):
    """One measurement in this process (the fempic on sys.path)."""
    from mpi4py import MPI
    import fempic
    from fempic.case import load_case
    from fempic.simulation import Simulation
    first = None
    try:
        from fempic.fem import kernels
        from fempic.models import stress
        if Path(kernels.__file__).resolve().parents[2] == Path(fempic.__file__).resolve().parents[1]:
            first = kernels.compile_all() + stress.compile_kernels()
    except ImportError:                       # a checkout without compiled kernels
        pass
    case = load_case(case_path, overrides)
    t0 = time.perf_counter()
    sim = Simulation(case, MPI.COMM_WORLD)
    setup = time.perf_counter() - t0
    for _ in range(warmup):
        sim.step()
    before = dict(sim.timing)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    wall = (time.perf_counter() - t0) / steps
    comm = MPI.COMM_WORLD
    parcels = comm.allreduce(len(sim.parcels))
    cells = sim.domain.mesh.topology.index_map(sim.gdim).size_global
    per = {k: (sim.timing[k] - before[k]) / steps for k in ("gas", "parcels", "coupling")}
    return {"fempic": str(Path(fempic.__file__).resolve().parents[1]), "case": str(case_path),
            "overrides": list(overrides), "ranks": comm.size, "cells": int(cells),
            "parcels": int(parcels), "steps": steps, "setup_s": setup,
            "step_s": comm.allreduce(wall, op=MPI.MAX), "phase_s": per,
            "parcel_steps_per_s": parcels / comm.allreduce(wall, op=MPI.MAX),
            "kernels_first_call_s": first}


def _child(tree, args, extra=()):
    """One measurement in a fresh process with `tree` first on the path (and `extra` keys)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree),
                                                       os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--case", args.case,
           "--steps", str(args.steps), "--warmup", str(args.warmup),
           *(f"--set={o}" for o in [*args.overrides, *extra])]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(tree))
    if res.returncode != 0:
        sys.exit(f"measurement in {tree} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="demos/cases/cylinder_small.toml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--vs-tree", type=Path, default=None, metavar="DIR",
                    help="another checkout to measure alternately with this one")
    ap.add_argument("--vs-set", dest="vs_set", action="append", default=[], metavar="K=V",
                    help="measure alternately with these keys set too (instead of --vs-tree)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.case, args.overrides, args.steps, args.warmup)))
        return
    if args.vs_tree is None and not args.vs_set:
        r = _child(ROOT, args)
        print(f"{r['cells']} cells, {r['parcels']} parcels: {r['step_s']:.4f} s/step "
              f"(gas {r['phase_s']['gas']:.4f}, parcels {r['phase_s']['parcels']:.4f}, "
              f"coupling {r['phase_s']['coupling']:.4f}), {r['parcel_steps_per_s']:.3e} "
              "parcel-steps/s")
        print(json.dumps(r))
        return
    pairs = []
    other = args.vs_tree.resolve() if args.vs_tree is not None else ROOT
    name = args.vs_tree if args.vs_tree is not None else " ".join(args.vs_set)
    for _ in range(args.repeat):
        a, b = _child(ROOT, args), _child(other, args, args.vs_set)
        pairs.append({"this": a, "other": b, "ratio": b["step_s"] / a["step_s"]})
        print(f"this {a['step_s']:.4f} s/step, {name} {b['step_s']:.4f} s/step: "
              f"{pairs[-1]['ratio']:.2f}x")
    ratios = sorted(p["ratio"] for p in pairs)
    median = ratios[len(ratios) // 2]
    print(json.dumps({"benchmark": "step", "case": args.case, "overrides": args.overrides,
                      "steps": args.steps, "other_tree": str(other),
                      "other_set": args.vs_set,
                      "speedup_median": median, "speedup_min": ratios[0],
                      "speedup_max": ratios[-1],
                      "this_step_s": sorted(p["this"]["step_s"] for p in pairs),
                      "other_step_s": sorted(p["other"]["step_s"] for p in pairs),
                      "this": pairs[-1]["this"], "other": pairs[-1]["other"]}))


if __name__ == "__main__":
    main()
