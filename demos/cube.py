# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""Dense glass-bead flow around a cube (a square block spanning the gap) with fempic.

The same coupled MP-PIC model as demos/cylinder.py (paper eqs 1-9) with a square obstacle of
side L, its faces aligned with the channel; measures m_dot, the profiles, k and the zones.

Run from the repository root:
    python demos/cube.py                         # reduced case (40 x 100 mm, 5 mm cube), ~3 min
    mpirun -n 2 python demos/cube.py             # the same on two processes, ~2 min
    python demos/cube.py --full                  # the paper's rig with a 20 mm cube, hours
    python demos/cube.py --end 0.2 --out /tmp/cube
Outputs in results/cube/ (or --out).
"""

# # Flow around a cube
#
# The paper shows a long exposure of the flow around a cube at 150 kg/(m^2 s) (Fig. 5) with the
# same three zones as the cylinder; it gives no cube size, so the full-scale demo uses L = 20 mm
# (the cylinder's diameter).  In the quasi-2D plane the cube is an L x L square; in 3D
# (`--set geometry.dim=3`) it spans the 15 mm gap like the rig's obstacles.  Only case keys
# change: `obstacle.shape = "cube"` and `obstacle.size`.

# +
from mpi4py import MPI

from fempic.run import run_case
from fempic.run import format_summary
from fempic.study.demo import PAPER, demo_case, demo_parser

parser = demo_parser("cube", __doc__ or "cube demo")
args, _ = parser.parse_known_args()
case = demo_case(args, reduced=["obstacle.shape=cube", "obstacle.size=0.005"],
                 full=["obstacle.shape=cube", "obstacle.size=0.020"])
comm = MPI.COMM_WORLD
if comm.rank == 0:
    o = case.obstacle
    print(f"cube {o.size * 1e3:g} mm at y = {o.center_y * 1e3:g} mm in a "
          f"{case.geometry.width * 1e3:g} x {case.geometry.height * 1e3:g} mm channel; "
          f"t_end = {case.time.end:g} s")
# -

# ## The run, the observables
#
# As in demos/cylinder.py.  In the paper the flat top of the cube holds a stagnant cap like the
# plate's, the flat sides guide the slip-shear band straight down and the flow separates at the
# lower corners.  fempic's reduced case shows neither the cap nor the separation zone yet
# (docs/paper-comparison.md gives the numbers and the likely reasons).

summary = run_case(case, args.out, comm=comm, overwrite=True)

if comm.rank == 0:
    print(format_summary(summary, args.out))
    print(f"paper (Fig. 5): cube at {PAPER['fig5']['cube'][0]} kg/(m^2 s) shows a stagnant "
          "zone above, slip-shear beside and separation below (no numbers for k)")
