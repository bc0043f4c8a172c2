"""DFG 2D-1 (Schaefer & Turek 1996) helpers shared by the gas tests: mesh, reference values.

The geometry is meshes/dfg.geo (tags 1 fluid, 2 inlet, 3 outlet, 4 walls, 5 cylinder).
"""
from pathlib import Path

import numpy as np
from mpi4py import MPI

from fempic.fem import compat

GEO = Path(__file__).resolve().parents[1] / "meshes" / "dfg.geo"
INLET, OUTLET, WALLS, CYLINDER = 2, 3, 4, 5
RHO, MU, U_MAX, U_BAR, D, H = 1.0, 1e-3, 0.3, 0.2, 0.1, 0.41
# Reference values (paper.md, from the benchmark's high-precision follow-up studies).
C_D_REF, C_L_REF, DP_REF = 5.57953523384, 0.010618948146, 0.11752016697


def dfg_mesh(h_far, h_cyl, comm=MPI.COMM_WORLD, grading=0.25):
    """(mesh, cell_tags, facet_tags) of the DFG channel, meshed on rank 0 by gmsh."""
    import gmsh
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        if comm.rank == 0:
            gmsh.onelab.setNumber("dfg/h_far", [h_far])
            gmsh.onelab.setNumber("dfg/h_cyl", [h_cyl])
            gmsh.onelab.setNumber("dfg/grading", [grading])
            gmsh.open(str(GEO))
            gmsh.model.mesh.generate(2)
        return compat.model_to_mesh(gmsh.model, comm, 0, gdim=2)
    finally:
        gmsh.finalize()


def inflow(x):
    """u(0, y) = 4 U_m y (H - y) / H^2, v = 0."""
    return np.stack([4 * U_MAX * x[1] * (H - x[1]) / H**2, np.zeros_like(x[1])])


def point_values(f, points):
    """Values of the scalar Function f at points (N, 3), the same on every rank."""
    mesh = f.function_space.mesh
    tree = compat.bounding_box_tree(mesh)
    cells = compat.colliding_cells(mesh, tree, points)
    local = np.full(len(points), np.nan)
    n_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    ok = (cells >= 0) & (cells < n_owned)
    if ok.any():
        local[ok] = np.asarray(f.eval(points[ok], cells[ok])).reshape(ok.sum(), -1)[:, 0]
    values = mesh.comm.allgather(local)
    out = np.full(len(points), np.nan)
    for v in values:
        out = np.where(np.isnan(out), v, out)
    return out


def dfg_numbers(gas):
    """(c_D, c_L, dp) of a GasSolver on the DFG mesh: forces by the volume integral."""
    force = gas.boundary_force(CYLINDER)
    c = 2.0 / (RHO * U_BAR**2 * D)
    p = point_values(gas.p, np.array([[0.15, 0.2, 0.0], [0.25, 0.2, 0.0]]))
    return c * force[0], c * force[1], p[0] - p[1]
