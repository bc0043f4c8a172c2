"""Parcel-phase throughput: parcel-steps per second, and the share of each sub-step.

One step of the parcel phase, alone (no gas solve): barycentric coordinates in the known cells,
interpolation of a P2 gas velocity, a P1 pressure gradient and a P1 gas fraction, a simple
push (linear drag towards the gas, pressure gradient, gravity), the wall step (tracking every
parcel from its old to its new position, reflections, exits), and the projection of eps_p
with the conservative filter, and the sort of the parcels by cell that the simulation makes
every SORT_EVERY steps (its cost spread over them).  Also micro-timings of the three guide operations: locating
1e5 points by the walk from their previous cells, depositing 1e5 parcels, evaluating a P2
vector at 1e5 points (parcels sorted by cell).  The mesh is the paper's 2D channel (fempic.fem.geometry.create_domain of the
case); if that cannot be built, a rectangle of the channel's size and cell count (said in the
output).  Prints a table, then one JSON object on the last line.

    python benchmarks/parcels.py [--case demos/cases/cylinder.toml] [--sizes 1e4 1e5 1e6]
                                 [--steps 5]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dolfinx.fem as fem  # noqa: E402

from fempic.fem import compat  # noqa: E402
from fempic.fem.interpolation import Interpolator  # noqa: E402
from fempic.fem.locate import CellGeometry, Locator  # noqa: E402
from fempic.particles.parcels import Parcels  # noqa: E402
from fempic.fem.projection import Projector  # noqa: E402
from fempic.particles.walls import RestitutionWalls  # noqa: E402
from fempic.simulation import SORT_EVERY  # noqa: E402

G = np.array([0.0, -9.81])


def build_mesh(case_path, comm):
    """(mesh, facet_tags, depth, length, r_n, r_t, description)."""
    from fempic.case import load_case
    case = load_case(case_path)
    g = case.geometry
    try:
        from fempic.fem.geometry import create_domain
        dom = create_domain(case, comm)
        return dom.mesh, dom.facet_tags, g.depth, case.projection.length, case.walls, \
            f"create_domain({Path(case_path).name})"
    except Exception as e:  # noqa: BLE001 - fall back and say so
        import dolfinx.mesh as dmesh
        H = g.height + g.feed_height + g.outlet_height
        ncell = 2 * int(g.width * H / case.mesh.size ** 2)
        nx = max(2, int(round(np.sqrt(ncell / 2 * g.width / H))))
        ny = max(2, int(round(ncell / 2 / nx)))
        mesh = dmesh.create_rectangle(comm, [[-g.width / 2, -g.outlet_height],
                                             [g.width / 2, g.height + g.feed_height]], [nx, ny])
        sys.path.insert(0, str(ROOT / "tests"))
        from _mpi_migration import tag_box_sides
        ft = tag_box_sides(mesh, {(1, 0): 3, (1, 1): 2})
        return mesh, ft, g.depth, case.projection.length, case.walls, \
            f"rectangle fallback ({type(e).__name__}: {e})"


def fields(mesh):
    """A P2 gas velocity, a P1 pressure, a P1 gas fraction (smooth, made-up)."""
    u = fem.Function(compat.vector_space(mesh, 2))
    u.interpolate(lambda x: np.stack([0.02 * np.sin(40 * x[1]), -0.1 + 0.05 * np.cos(30 * x[0])]))
    p = fem.Function(compat.scalar_space(mesh, 1))
    p.interpolate(lambda x: 1462.0 * 9.81 * (0.44 - x[1]))
    eg = fem.Function(compat.scalar_space(mesh, 1))
    eg.interpolate(lambda x: 0.45 + 0.05 * np.sin(50 * x[0]))
    return u, p, eg


def seed_parcels(cg, loc, n, rng):
    lo, hi = cg.X.reshape(-1, 2).min(axis=0), cg.X.reshape(-1, 2).max(axis=0)
    x = np.zeros((0, 2))
    c = np.zeros(0, np.int32)
    while len(x) < n:
        xt = rng.uniform(lo, hi, (int(1.3 * (n - len(x))) + 10, 2))
        ct = loc.search(xt)
        x, c = np.concatenate([x, xt[ct >= 0]]), np.concatenate([c, ct[ct >= 0]])
    p = Parcels(2)
    p.add(x[:n], rng.normal(scale=0.05, size=(n, 2)), 106.7e-6, 2474.0, 9007.0, cell=c[:n])
    return p


def run_size(n, steps, dt, cg, loc, ip, proj, walls, flds, rng):
    u, pr, eg = flds
    p = seed_parcels(cg, loc, n, rng)
    # the simulation keeps the parcels sorted by cell (fempic.simulation.SORT_EVERY steps); the
    # sort's cost is counted, spread over that many steps
    t0 = time.perf_counter()
    p.sort_by_cell()
    sort_per_step = (time.perf_counter() - t0) / SORT_EVERY
    tm = dict.fromkeys(["barycentric", "interpolate", "push", "walls", "project"], 0.0)
    lam = loc.barycentric(p.x, p.cell)                    # warm-up: dofmap caches, JIT
    ip.value(u, p.cell, lam), ip.grad(pr, p.cell), ip.value(eg, p.cell, lam), proj.eps_p(p)
    exited = hits = reverted = 0
    for _ in range(steps):
        t0 = time.perf_counter()
        lam = loc.barycentric(p.x, p.cell)
        t1 = time.perf_counter()
        ug = ip.value(u, p.cell, lam)
        gradp = ip.grad(pr, p.cell)
        epsg = ip.value(eg, p.cell, lam)
        t2 = time.perf_counter()
        D = 50.0 / epsg                                   # 1/s, a stand-in drag coefficient
        p.v += dt * (D[:, None] * (ug - p.v) - gradp / p.rho[:, None] * 0.0 + G)
        x_old = p.x.copy()
        p.x += dt * p.v
        t3 = time.perf_counter()
        res = walls.apply(p, x_old, loc)
        gone = p.remove(res.exited)
        exited += len(gone)
        hits += res.info["wall_hits"]
        reverted += res.reverted
        if len(gone):                                     # keep N: re-seed (not timed)
            back = seed_parcels(cg, loc, len(gone), rng)
        t4 = time.perf_counter()
        proj.eps_p(p)
        t5 = time.perf_counter()
        if len(gone):
            p.extend(back)
        for k, a, b in (("barycentric", t0, t1), ("interpolate", t1, t2), ("push", t2, t3),
                        ("walls", t3, t4), ("project", t4, t5)):
            tm[k] += b - a
    tm["sort"] = steps * sort_per_step
    total = sum(tm.values())
    return {"parcels": n, "steps": steps, "wall_time_s": total,
            "parcel_steps_per_s": n * steps / total,
            "share": {k: v / total for k, v in tm.items()},
            "seconds_per_step": {k: v / steps for k, v in tm.items()},
            "exited": exited, "wall_hits": hits, "reverted": reverted}


def best(f, repeat=5):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def guide_timings(cg, loc, ip, proj, u, rng):
    p = seed_parcels(cg, loc, 100_000, rng)
    p.sort_by_cell()
    x2 = p.x + 0.2 * cg.h_min[p.cell, None] * rng.normal(size=p.x.shape)
    lam = loc.barycentric(p.x, p.cell)
    vol = p.volume()
    return {"locate_walk_1e5_s": best(lambda: loc.locate(x2, p.cell)),
            "deposit_1e5_s": best(lambda: proj.nodal_sum(vol, p.cell, lam)),
            "p2_vector_eval_1e5_s": best(lambda: ip.value(u, p.cell, lam)),
            "track_1e5_s": best(lambda: loc.track(p.x, x2, p.cell)),
            "filter_solve_s": best(lambda: proj.filter(proj.eps_p(p, filtered=False)), 3)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default=str(ROOT / "demos" / "cases" / "cylinder.toml"))
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5, 1e6])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--dt", type=float, default=5e-4)
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    mesh, ft, depth, length, wcase, what = build_mesh(args.case, comm)
    cg = CellGeometry(mesh, ft)
    loc, ip = Locator(cg), Interpolator(cg)
    proj = Projector(mesh, compat.scalar_space(mesh, 1), depth=depth, length=length, cg=cg)
    walls = RestitutionWalls(wcase.r_n, wcase.r_t)
    flds = fields(mesh)
    setup = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    guide = guide_timings(cg, loc, ip, proj, flds[0], rng)
    runs = [run_size(int(n), args.steps, args.dt, cg, loc, ip, proj, walls, flds, rng)
            for n in args.sizes]
    print(f"mesh: {what}, {cg.n_cells} cells; setup {setup:.2f} s")
    for k, v in guide.items():
        print(f"  {k:24s} {v:.4f}")
    print(f"{'parcels':>9s} {'steps/s':>11s} " + " ".join(f"{k:>12s}" for k in runs[0]["share"]))
    for r in runs:
        print(f"{r['parcels']:9d} {r['parcel_steps_per_s']:11.3e} "
              + " ".join(f"{100 * v:11.1f}%" for v in r["share"].values()))
    out = {"benchmark": "parcels", "mesh": what, "cells": int(cg.n_cells),
           "filter_length_m": length, "setup_s": setup, "guide": guide, "runs": runs,
           "parcel_steps_per_s": {str(r["parcels"]): r["parcel_steps_per_s"] for r in runs}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
