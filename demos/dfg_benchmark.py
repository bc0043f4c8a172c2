# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""DFG 2D-1 benchmark (Schaefer & Turek 1996, steady flow past a cylinder at Re = 20) solved
with fempic's volume-averaged gas solver at eps_g = 1.

Prints the drag and lift coefficients and the pressure difference across the cylinder with their
relative errors against the high-precision reference values.

Run from the repository root:
    python demos/dfg_benchmark.py                      # 11k triangles, ~40 s on one core
    mpirun -n 2 python demos/dfg_benchmark.py          # the same numbers on two processes
    python demos/dfg_benchmark.py --h-far 0.04 --h-cyl 0.005   # coarse, a few seconds
"""

# # DFG 2D-1: flow past a cylinder with `fempic.gas.GasSolver`
#
# The gas solver of fempic integrates the volume-averaged Navier-Stokes equations of the
# MP-PIC model (paper eqs 1-2),
#
# $$ \rho_g \varepsilon_g (\partial_t v + v\cdot\nabla v) = -\varepsilon_g \nabla p
#    + \nabla\cdot\big(\mu_g \varepsilon_g (\nabla v + \nabla v^T)\big)
#    + \varepsilon_g \rho_g g - F, \qquad
#    \partial_t \varepsilon_g + \nabla\cdot(\varepsilon_g v) = 0, $$
#
# by Taylor-Hood P2/P1 elements and an incremental pressure-correction scheme (docs/gas.md).
# Without particles ($\varepsilon_g = 1$, $F = 0$) these are the incompressible Navier-Stokes
# equations, so the classical DFG benchmark checks the single-phase core: viscous term, convection,
# pressure and outflow condition.  The steady state of the time stepper is the steady
# Taylor-Hood solution, which we reach by marching with a large time step.

# +
import argparse
import time
from pathlib import Path

import gmsh
import numpy as np
from mpi4py import MPI

from fempic.fem import compat
from fempic.gas import GasSolver

parser = argparse.ArgumentParser(description="DFG 2D-1 benchmark with fempic.gas")
parser.add_argument("--h-far", type=float, default=0.02, help="element size away from the cylinder")
parser.add_argument("--h-cyl", type=float, default=0.0025, help="element size on the cylinder")
parser.add_argument("--dt", type=float, default=0.2, help="pseudo time step, s")
args, _ = parser.parse_known_args()
comm = MPI.COMM_WORLD
# -

# ## Geometry and mesh
#
# The channel $[0, 2.2] \times [0, 0.41]$ m with a cylinder of radius 0.05 m centred at
# $(0.2, 0.2)$ is described in `meshes/dfg.geo`, with the facet tags 2 inlet, 3 outlet,
# 4 walls, 5 cylinder.  Its ONELAB parameters set the element sizes; gmsh meshes on rank 0 and
# dolfinx distributes the mesh.

# +
INLET, OUTLET, WALLS, CYLINDER = 2, 3, 4, 5
geo = Path(__file__).resolve().parents[1] / "meshes" / "dfg.geo"
t0 = time.perf_counter()
gmsh.initialize()
gmsh.option.setNumber("General.Terminal", 0)
if comm.rank == 0:
    gmsh.onelab.setNumber("dfg/h_far", [args.h_far])
    gmsh.onelab.setNumber("dfg/h_cyl", [args.h_cyl])
    gmsh.open(str(geo))
    gmsh.model.mesh.generate(2)
mesh, _, facet_tags = compat.model_to_mesh(gmsh.model, comm, 0, gdim=2)
gmsh.finalize()
cells = mesh.topology.index_map(2).size_global
if comm.rank == 0:
    print(f"mesh: {cells} triangles ({time.perf_counter() - t0:.1f} s)")
# -

# ## The flow problem
#
# Air-like numbers are not needed here: the benchmark prescribes $\rho = 1$, $\nu = 10^{-3}$, the
# parabolic inflow $u(0, y) = 4 U_m y (H - y)/H^2$ with $U_m = 0.3$ m/s (mean $\bar U = 0.2$ m/s),
# no-slip on the walls and the cylinder and a free outflow ($p = 0$, $\mu\,\partial_n v = 0$).
# $\varepsilon_g$, $\beta$ and $f_p$ keep their defaults (1, 0, 0).  The momentum matrix is
# dominated by convection and viscosity here, not by the particles' drag as in fempic's dense
# regime, so we ask PETSc for block-Jacobi ILU instead of the default SOR.

# +
RHO, MU, U_MAX, H, U_BAR, D = 1.0, 1e-3, 0.3, 0.41, 0.2, 0.1


def inflow(x):
    return np.stack([4 * U_MAX * x[1] * (H - x[1]) / H**2, np.zeros_like(x[1])])


gas = GasSolver(mesh, facet_tags, rho_g=RHO, mu_g=MU, dt=args.dt, gravity=(0.0, 0.0),
                noslip_tags=(WALLS, CYLINDER), pressure_tags={OUTLET: 0.0},
                velocity_tags={INLET: inflow},
                petsc_options={"momentum": {"pc_type": "bjacobi", "sub_pc_type": "ilu"}})
# -

# ## March to the steady state
#
# Each step solves the tentative momentum equation, the pressure increment and the velocity
# update.  The pressure update includes the rotational (viscous) term, which makes the
# pressure-correction iteration converge at large time steps; we stop when the velocity changes
# by less than $10^{-7}$ of its maximum per step.

# +
t0 = time.perf_counter()
for step in range(1000):
    info = gas.step()
    if info["du"] < 1e-7:
        break
if comm.rank == 0:
    print(f"steady after {step + 1} steps of dt = {args.dt} s ({time.perf_counter() - t0:.1f} s)")
# -

# ## Drag, lift and pressure difference
#
# The force on the cylinder comes from the volume ("residual") integral
# `GasSolver.boundary_force`: the momentum residual tested with a function equal to the unit
# vector on the cylinder and zero at every other node.  It is more accurate than the surface
# integral of the traction, as the discrete equations hold exactly in this weak sense.
# $c = 2F/(\rho \bar U^2 D)$.  The pressure difference is $p(0.15, 0.2) - p(0.25, 0.2)$,
# evaluated on the rank that owns each point.


# +
def point_value(f, point):
    tree = compat.bounding_box_tree(mesh)
    cell = compat.colliding_cells(mesh, tree, np.array([point]))[0]
    own = 0 <= cell < mesh.topology.index_map(2).size_local
    value = np.asarray(f.eval(np.array([point]), np.array([cell]))).ravel()[0] if own else None
    return next(v for v in comm.allgather(value) if v is not None)


force = gas.boundary_force(CYLINDER)
c_d, c_l = 2 * force / (RHO * U_BAR**2 * D)
dp = point_value(gas.p, [0.15, 0.2, 0.0]) - point_value(gas.p, [0.25, 0.2, 0.0])
reference = {"c_D": 5.57953523384, "c_L": 0.010618948146, "dp": 0.11752016697}
if comm.rank == 0:
    print(f"{'':4} {'fempic':>12} {'reference':>12} {'rel. error':>10}")
    for name, value in (("c_D", c_d), ("c_L", c_l), ("dp", dp)):
        ref = reference[name]
        print(f"{name:4} {value:12.6f} {ref:12.6f} {value / ref - 1:+10.2e}")
# -

# The gas volume flux leaving through the outlet equals the inflow, $\frac{2}{3} U_m H$:

q_in, q_out = gas.flux(INLET), gas.flux(OUTLET)
if comm.rank == 0:
    print(f"inflow {-q_in:.6f} m^2/s, outflow {q_out:.6f} m^2/s")
