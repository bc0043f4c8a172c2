"""Meshes shared by the parcel tests, and the MPI check run by tests/test_migration.py.

`python tests/_mpi_migration.py` (under `mpirun -n 2`) moves random parcels across the partition
boundary of a rectangle and of a square with a hole, with walls, and checks on every rank:
global parcel count and id sum conserved, ids unique, every parcel inside an owned cell of its
rank, the deposited eps_p integral equal to the parcels' volume / depth (with the filter), and
P2 interpolation equal to Function.eval.  It prints one JSON object on its last line.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dolfinx.mesh as dmesh  # noqa: E402

from fempic.fem import compat  # noqa: E402

INLET, OUTLET, WALLS, OBSTACLE = 2, 3, 4, 5
CENTRE, RADIUS = (0.5, 0.5), 0.2


def tag_box_sides(mesh, tags_by_side):
    """Facet tags of an axis-aligned box [0, X]: tags_by_side {(axis, 0|1): tag}; others 4."""
    d = mesh.topology.dim
    mesh.topology.create_connectivity(d - 1, d)
    hi = mesh.geometry.x.max(axis=0) if mesh.geometry.x.size else np.zeros(3)
    hi = np.array([mesh.comm.allreduce(v, op=MPI.MAX) for v in hi])
    idx, val = [], []
    for axis in range(d):
        for side, coord in ((0, 0.0), (1, hi[axis])):
            f = dmesh.locate_entities_boundary(mesh, d - 1,
                                               lambda x, a=axis, c=coord: np.isclose(x[a], c))
            idx.append(f)
            val.append(np.full(len(f), tags_by_side.get((axis, side), WALLS), np.int32))
    idx, val = np.concatenate(idx), np.concatenate(val)
    idx, first = np.unique(idx, return_index=True)
    return dmesh.meshtags(mesh, d - 1, idx.astype(np.int32), val[first])


def square(comm=MPI.COMM_WORLD, n=16, tags=None, ghost_mode=dmesh.GhostMode.shared_facet):
    """Unit square, n x n x 2 triangles, facet tags (default: all walls)."""
    mesh = dmesh.create_unit_square(comm, n, n, ghost_mode=ghost_mode)
    return mesh, tag_box_sides(mesh, tags or {})


def cube(comm=MPI.COMM_WORLD, n=4, tags=None):
    """Unit cube, n^3 x 6 tetrahedra, facet tags (default: all walls)."""
    mesh = dmesh.create_unit_cube(comm, n, n, n)
    return mesh, tag_box_sides(mesh, tags or {})


def hole_mesh(comm=MPI.COMM_WORLD, h=0.06):
    """Unstructured unit square with a disc hole (centre CENTRE, radius RADIUS), from gmsh.

    Tags: left 2 (inlet), right 3 (outlet), bottom and top 4 (walls), the circle 5 (obstacle).
    Returns (mesh, facet_tags).
    """
    import gmsh
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        if comm.rank == 0:
            occ = gmsh.model.occ
            sq = occ.addRectangle(0, 0, 0, 1, 1)
            disc = occ.addDisk(CENTRE[0], CENTRE[1], 0, RADIUS, RADIUS)
            occ.cut([(2, sq)], [(2, disc)])
            occ.synchronize()
            groups = {INLET: [], OUTLET: [], WALLS: [], OBSTACLE: []}
            for _, c in gmsh.model.getEntities(1):
                x, y, _ = occ.getCenterOfMass(1, c)
                if abs(x) < 1e-8:
                    groups[INLET].append(c)
                elif abs(x - 1) < 1e-8:
                    groups[OUTLET].append(c)
                elif abs(y) < 1e-8 or abs(y - 1) < 1e-8:
                    groups[WALLS].append(c)
                else:
                    groups[OBSTACLE].append(c)
            for tag, curves in groups.items():
                gmsh.model.addPhysicalGroup(1, curves, tag)
            gmsh.model.addPhysicalGroup(2, [s for _, s in gmsh.model.getEntities(2)], 1)
            gmsh.option.setNumber("Mesh.CharacteristicLengthMax", h)
            gmsh.model.mesh.generate(2)
        mesh, _, ft = compat.model_to_mesh(gmsh.model, comm, 0, gdim=2)
    finally:
        gmsh.finalize()
    return mesh, ft


def random_owned_parcels(cg, locator, n, rng, lo=0.0, hi=1.0):
    """Parcels (d = 1 mm, one bead each) at uniform random points in owned cells."""
    from fempic.particles.parcels import Parcels
    x = rng.uniform(lo, hi, size=(n, cg.gdim))
    c = locator.search(x)
    ok = (c >= 0) & (c < cg.n_owned)
    p = Parcels(cg.gdim, comm=cg.comm)
    p.add(x[ok], 0.0, 1e-3, 2500.0, 1.0, cell=c[ok])
    return p


def _check(mesh, ft, comm, rng, n, step):
    from fempic.fem.locate import CellGeometry, Locator
    from fempic.particles.migration import migrate
    from fempic.fem.projection import Projector
    from fempic.particles.walls import RestitutionWalls
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    ext = (cg.neighbour < 0) & (cg.nbr_rank < 0)             # exterior: all sides are tagged
    untagged = comm.allreduce(int((ext & (cg.facet_tag == 0)).sum()))
    owned_partition = comm.allreduce(int((cg.nbr_rank[:cg.n_owned] >= 0).sum()))
    p = random_owned_parcels(cg, loc, n, rng)
    count0 = comm.allreduce(len(p))
    idsum0 = comm.allreduce(int(p.id.sum()))
    x_old = p.x.copy()
    p.v[:] = rng.normal(size=p.v.shape)
    p.x += step * p.v
    walls = RestitutionWalls(0.9, 0.99, wall_tags=(WALLS, OBSTACLE), exit_tags=(INLET, OUTLET))
    wr = walls.apply(p, x_old, loc)
    sent_before = comm.allreduce(int((wr.dest >= 0).sum()))
    mr = migrate(p, wr, cg, comm, walls=walls, locator=loc)
    gone = p.remove(mr.exited)
    exited = comm.allreduce(len(gone))
    count1 = comm.allreduce(len(p)) + exited
    idsum1 = comm.allreduce(int(p.id.sum()) + int(gone.id.sum()))
    ids = np.concatenate(comm.allgather(p.id))
    inside = bool(np.all(loc.inside(p.x, p.cell)) and np.all(p.cell < cg.n_owned))
    # unknown-location round: forget every cell, migrate by search
    from fempic.particles.migration import migration_flags
    p.cell[:] = -1
    mr2 = migrate(p, migration_flags(p, cg), cg, comm, locator=loc)
    inside2 = bool(np.all(loc.inside(p.x, p.cell)) and np.all(p.cell < cg.n_owned))
    Q1 = compat.scalar_space(mesh, 1)
    depth = 0.015 if cg.gdim == 2 else None
    proj = Projector(mesh, Q1, depth=depth, length=0.05, cg=cg)
    vol = comm.allreduce(float(p.volume().sum())) / (depth or 1.0)
    e0 = proj.eps_p(p, filtered=False)
    e1 = proj.filter(e0)
    return {
        "untagged_exterior": untagged, "owned_partition_facets": owned_partition,
        "count": [count0, count1], "idsum": [idsum0, idsum1], "unique": bool(len(np.unique(ids))
                                                                           == len(ids)),
        "inside": comm.allreduce(inside, op=MPI.LAND),
        "inside_after_search": comm.allreduce(inside2, op=MPI.LAND),
        "claimed": comm.allreduce(mr2.claimed), "unclaimed": comm.allreduce(len(mr2.unclaimed)),
        "sent": comm.allreduce(mr.sent), "resumed": comm.allreduce(mr.resumed), "flagged": sent_before, "exited": exited,
        "reverted": comm.allreduce(mr.reverted), "rounds": mr.rounds,
        "eps_rel_err": [abs(proj.integral(e0) / vol - 1), abs(proj.integral(e1) / vol - 1)],
    }


def _check_interp(comm, rng):
    import dolfinx.fem as fem
    from fempic.fem.interpolation import Interpolator
    from fempic.fem.locate import CellGeometry, Locator
    mesh, ft = hole_mesh(comm, h=0.1)
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    V = compat.vector_space(mesh, 2)
    u = fem.Function(V)
    u.interpolate(lambda x: np.stack([np.sin(3 * x[0]) * x[1], np.cos(2 * x[1]) + x[0] ** 2]))
    x = rng.uniform(0, 1, (400, 2))
    c = loc.search(x)
    ok = c >= 0
    x, c = x[ok], c[ok]
    pts = np.zeros((len(x), 3))
    pts[:, :2] = x
    err = np.abs(Interpolator(cg).value(u, c, loc.barycentric(x, c)) - u.eval(pts, c)).max()
    return comm.allreduce(float(err), op=MPI.MAX)


def main():
    comm = MPI.COMM_WORLD
    rng = np.random.default_rng(1234 + comm.rank)
    out = {"size": comm.size}
    mesh, ft = square(comm, 12, {(0, 0): INLET})
    out["square"] = _check(mesh, ft, comm, rng, 3000, 0.05)
    mesh, ft = square(comm, 12, {(0, 0): INLET}, ghost_mode=dmesh.GhostMode.none)
    out["square_no_ghosts"] = _check(mesh, ft, comm, rng, 3000, 0.05)
    mesh, ft = hole_mesh(comm, h=0.08)
    out["hole"] = _check(mesh, ft, comm, rng, 3000, 0.08)
    mesh, ft = cube(comm, 4, {(1, 0): OUTLET})
    out["cube"] = _check(mesh, ft, comm, rng, 2000, 0.1)
    out["interp_err"] = _check_interp(comm, rng)
    if comm.rank == 0:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
