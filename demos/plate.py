# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""Dense glass-bead flow around a flat plate (the paper's case 4: a 19 mm plate) with fempic.

The same coupled MP-PIC model as demos/cylinder.py (paper eqs 1-9), with the obstacle replaced
by a plate across the flow, L wide and T thick; measures m_dot, the profiles, k and the zones.

Run from the repository root:
    python demos/plate.py                        # reduced case (40 x 100 mm, 4.75 mm plate), ~3 min
    mpirun -n 2 python demos/plate.py            # the same on two processes, ~2 min
    python demos/plate.py --full                 # the paper's rig and 19 mm x 4 mm plate, hours
    python demos/plate.py --end 0.2 --out /tmp/plate
Outputs in results/plate/ (or --out).
"""

# # Flow around a plate (case 4)
#
# The paper's case 4 puts a 19 mm plate where case 1 has the 20 mm cylinder; the measured mass
# flux was 273 kg/(m^2 s) (Barracuda 275), and a long exposure at 183 kg/(m^2 s) shows the same
# three zones as the cylinder: with a flat top the stagnant cap is wider, and the flow separates
# at the plate's sharp edges.
#
# Only case keys change (no code): `obstacle.shape = "plate"`, `obstacle.size` (L, across the
# flow) and `obstacle.thickness` (T, along it).  At the paper's scale L = 19 mm and T = 4 mm; the
# reduced case scales L with the channel (19/20 of its 5 mm cylinder: 4.75 mm) and keeps its
# 1 mm thickness.

# +
from mpi4py import MPI

from fempic.run import run_case
from fempic.run import format_summary
from fempic.study.demo import PAPER, demo_case, demo_parser

parser = demo_parser("plate", __doc__ or "plate demo")
args, _ = parser.parse_known_args()
case = demo_case(args,
                 reduced=["obstacle.shape=plate", "obstacle.size=0.00475",
                          "obstacle.thickness=0.001"],
                 # --full: the orifice calibrated to case 4's measured 273 kg/(m^2 s)
                 # (`fempic calibrate ... --target 273`: 11.80 mm -> 272.9)
                 full=["obstacle.shape=plate", "obstacle.size=0.019", "obstacle.thickness=0.004",
                       "outlet.width=0.0118"])
comm = MPI.COMM_WORLD
if comm.rank == 0:
    o = case.obstacle
    print(f"plate {o.size * 1e3:g} mm x {o.thickness * 1e3:g} mm at y = {o.center_y * 1e3:g} mm "
          f"in a {case.geometry.width * 1e3:g} x {case.geometry.height * 1e3:g} mm channel; "
          f"orifice {case.outlet.width * 1e3:g} mm; t_end = {case.time.end:g} s")
# -

# ## The run
#
# Mesh (refined at the plate's edges by the distance field of docs/geometry.md), parcels, the
# time loop and the camera-like sampling are those of demos/cylinder.py.

summary = run_case(case, args.out, comm=comm, overwrite=True)

# ## Results and the paper
#
# k is measured on the line through the plate's mid-height, beside its edges; the zones from
# the time-averaged field, as for the cylinder.

if comm.rank == 0:
    print(format_summary(summary, args.out))
    name, measured, simulated = PAPER["table2"][4]
    print(f"paper, case 4 ({name}): m_dot measured {measured}, Barracuda {simulated} kg/(m^2 s); "
          f"long exposure at {PAPER['fig5']['plate'][0]} kg/(m^2 s): stagnant cap, slip-shear, "
          "separation")
    print("(--full: the orifice is calibrated to case 4's 273; the reduced case keeps the "
          "cylinder's orifice: compare its zones, k and m_dot with demos/cylinder.py)")
