# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""Changing the geometry without touching code: case overrides and gmsh parameters.

Meshes the paper's rig with the 20 mm cylinder, the 5 mm cylinder and a moved obstacle, once
through fempic (case overrides -> meshes/channel.geo's constants) and once with the gmsh
command line (`gmsh -setnumber NAME VALUE meshes/channel.geo -2`), prints the mesh sizes of
both, then runs two of the variants, the 5 mm (at reduced scale: a 2.5 mm) cylinder and the
moved obstacle, and prints m_dot, k and the zones of each.

Run from the repository root:
    python demos/geometry_edit.py                # meshing (seconds) + two reduced runs of
                                                 # 0.4 s simulated, ~4 min
    mpirun -n 2 python demos/geometry_edit.py    # the same on two processes
    python demos/geometry_edit.py --mesh-only    # only the meshes, seconds
    python demos/geometry_edit.py --full         # the runs at the paper's scale, hours
Outputs in results/geometry_edit/<variant>/ (or --out).
"""

# # Geometry through gmsh parameters
#
# `meshes/channel.geo` is fempic's one description of the rig.  Its `DefineConstant`s (W, H, L,
# Yc, shape, h, h_obs, ...; table in docs/geometry.md) are set from the case: `obstacle.size` is
# L, `obstacle.center_y` is Yc, `obstacle.shape` is `shape` (0 none, 1 cylinder, 2 plate, 3
# cube), `mesh.size` is h.  A new geometry is a `--set` away, in any demo or `fempic run`:
#
#     fempic run demos/cases/cylinder.toml --set obstacle.size=0.005 --set mesh.size_obstacle=0.0008
#     fempic run demos/cases/cylinder.toml --set obstacle.center_y=0.30

# +
import os
import shutil
import subprocess
from pathlib import Path

import meshio
from mpi4py import MPI

from fempic.case import load_case
from fempic.fem.geometry import GEO_FILE, gmsh_parameters, write_msh
from fempic.run import run_case
from fempic.run import format_summary
from fempic.study.demo import demo_case, demo_parser

parser = demo_parser("geometry_edit", __doc__ or "geometry demo")
parser.add_argument("--mesh-only", action="store_true", help="mesh the variants, run nothing")
args, _ = parser.parse_known_args()
comm = MPI.COMM_WORLD
cases_dir = Path(__file__).resolve().parent / "cases"
out = Path(args.out)
# -

# ## Three variants of the paper's rig, by case overrides
#
# The 5 mm cylinder gets a finer obstacle mesh (0.8 mm instead of 1.5 mm, about 20 elements
# around it); the moved obstacle sits 100 mm higher.

VARIANTS = {
    "cylinder_20mm": [],
    "cylinder_5mm": ["obstacle.size=0.005", "mesh.size_obstacle=0.0008"],
    "moved_up_100mm": ["obstacle.center_y=0.30"],
}


def triangles(path):
    """Number of triangles of a .msh file (the fluid's cells)."""
    m = meshio.read(path)
    return sum(len(c.data) for c in m.cells if c.type == "triangle")


if comm.rank == 0:
    out.mkdir(parents=True, exist_ok=True)
    have_gmsh = shutil.which("gmsh") is not None
    print(f"{'variant':>16} {'L (mm)':>7} {'Yc (mm)':>8} {'fempic':>8} {'gmsh CLI':>9}  "
          "(triangles)")
    for name, overrides in VARIANTS.items():
        case = load_case(cases_dir / "cylinder.toml", overrides + list(args.overrides))
        n_fempic = triangles(write_msh(case, out / f"{name}.msh"))
        # ## The same mesh from the shell
        # fempic.fem.geometry.gmsh_parameters(case) gives exactly the numbers the .geo takes, so
        # `gmsh -setnumber` with them builds the same mesh without Python.
        n_cli = "-"
        if have_gmsh:
            cmd = ["gmsh", "-v", "0"]
            for k, v in gmsh_parameters(case).items():
                cmd += ["-setnumber", k, repr(v)]
            cmd += [str(GEO_FILE), "-2", "-o", str(out / f"{name}_cli.msh")]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            n_cli = triangles(out / f"{name}_cli.msh")
        print(f"{name:>16} {case.obstacle.size * 1e3:7.3g} {case.obstacle.center_y * 1e3:8.4g} "
              f"{n_fempic:8d} {n_cli!s:>9}")
    if have_gmsh:
        print("e.g. gmsh " + " ".join(f"-setnumber {k} {v:g}" for k, v in
                                     gmsh_parameters(load_case(cases_dir / "cylinder.toml",
                                                               VARIANTS["cylinder_5mm"])).items())
              + f" {os.path.relpath(GEO_FILE)} -2 -o cylinder_5mm.msh")
    else:
        print("(no gmsh executable on PATH: the command-line column is skipped)")

# ## Running two variants
#
# At the reduced scale (the 40 mm channel of cylinder_small.toml, a quarter of the rig's width)
# the paper's 5 mm cylinder in a 160 mm channel is a 1.25 mm one, below the bulk mesh size; the
# demo halves the reduced case's cylinder instead (2.5 mm, obstacle mesh 0.625 mm) and moves it
# 15 mm up.  The profile lines follow the obstacle (`observe.lines_y`: its mid-height, +-L, and
# far above); with --full the paper's 5 mm cylinder and the obstacle at y = 300 mm run.

if args.full:
    RUNS = {"cylinder_5mm": VARIANTS["cylinder_5mm"]
            + ["observe.lines_y=[0.200, 0.205, 0.195, 0.350]"],
            "moved_up_100mm": VARIANTS["moved_up_100mm"]
            + ["observe.lines_y=[0.300, 0.320, 0.280, 0.375]"]}
else:
    RUNS = {"cylinder_2.5mm": ["obstacle.size=0.0025", "mesh.size_obstacle=0.000625",
                               "observe.lines_y=[0.050, 0.0525, 0.0475, 0.085]", "time.end=0.4",
                               "time.sample_window=0.2"],
            "moved_up_15mm": ["obstacle.center_y=0.065",
                              "observe.lines_y=[0.065, 0.070, 0.060, 0.090]", "time.end=0.4",
                              "time.sample_window=0.2"]}

results = {}
if not args.mesh_only:
    for name, overrides in RUNS.items():
        args_run = parser.parse_args([])
        args_run.full, args_run.end = args.full, args.end
        args_run.overrides = overrides + list(args.overrides)
        case = demo_case(args_run)
        if comm.rank == 0:
            print(f"\n== {name}: L = {case.obstacle.size * 1e3:g} mm at y = "
                  f"{case.obstacle.center_y * 1e3:g} mm, t_end = {case.time.end:g} s")
        results[name] = run_case(case, out / name, comm=comm, overwrite=True)
        if comm.rank == 0:
            print(format_summary(results[name], out / name))

# ## What to look for
#
# The paper's long exposures (Fig. 5) show the same three zones for the 5 mm cylinder (at 138
# kg/(m^2 s)) as for the 20 mm one; a smaller cylinder has a smaller stagnant cap, and k
# measures the same velocity excess beside it.  Moving the obstacle changes nothing in the
# code; only the case.

if comm.rank == 0 and results:
    print("\nvariant            m_dot (kg/(m^2 s))    k")
    for name, s in results.items():
        print(f"{name:>16} {s['mass_flux']:14.4g} {s['k']:10.3f}")
