# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""Dense glass-bead flow around a cylinder (the paper's case 1) with fempic's MP-PIC.

Solves the coupled gas-particle flow (paper eqs 1-9: volume-averaged gas, parcels with
Wen-Yu-Ergun drag and the Harris-Crighton packing stress) of beads discharging from a silo
through a quasi-2D channel past a cylinder, and measures what the rig measures: the apparent
mass flux m_dot, the lateral velocity profiles, k = v_peak / v_far (eq. 10) and the three zones.

Run from the repository root:
    python demos/cylinder.py                     # reduced case (cylinder_small.toml), ~3 min
    mpirun -n 2 python demos/cylinder.py         # the same on two processes, ~2 min
    python demos/cylinder.py --full              # the paper's 160 x 400 mm rig, 20 mm cylinder:
                                                 # 16k cells, 6 s simulated, ~3 h (0.8 s: 21 min)
    python demos/cylinder.py --end 0.2 --out /tmp/cyl --set stress.p_s=30   # any override
`make demo` runs the default.  Outputs in results/cylinder/ (or --out).
"""

# # Flow around a cylinder (case 1)
#
# The rig (paper Sec. 2.1) is a vertical channel, 160 mm wide, 400 mm high and 15 mm deep,
# fed from a silo at the top and emptied through an L-valve at the bottom, with a 20 mm cylinder
# in its centre.  fempic models it in the quasi-2D plane (the depth enters as a thickness), with
# the L-valve replaced by a slot orifice of width `outlet.width` in the flat bottom of a short
# discharge section: the mass flux is a *result* of the orifice, the packing and the drag.
#
# The default here is the reduced case `demos/cases/cylinder_small.toml`: the same beads, air
# and Table 3 parameters (p_s = 100 Pa, beta = 3, eps_cp = 0.60, r_n = 0.90, r_t = 0.99) in a
# 40 mm x 100 mm channel with a 5 mm cylinder (the rig's 1:4 scale in width and obstacle), for
# 0.8 s.  `--full` runs `demos/cases/cylinder.toml`, the paper's geometry, with the orifice
# calibrated to case 1's measured 261 kg/(m^2 s) (11.3 mm, found by `fempic calibrate`).

# +
from mpi4py import MPI

from fempic.run import run_case
from fempic.run import format_summary
from fempic.study.demo import PAPER, demo_case, demo_parser

parser = demo_parser("cylinder", __doc__ or "cylinder demo")
args, _ = parser.parse_known_args()
case = demo_case(args)
comm = MPI.COMM_WORLD
# -

# ## Parameters, geometry and mesh
#
# Every number comes from the case file; `--set section.key=value` changes any of them (see
# docs/case-files.md).  The geometry is `meshes/channel.geo`, meshed by gmsh with the case's
# numbers (docs/geometry.md): element size `mesh.size` in the bulk, refined to
# `mesh.size_obstacle` at the cylinder.

if comm.rank == 0:
    g, o, p, s = case.geometry, case.obstacle, case.particles, case.stress
    print(f"channel {g.width * 1e3:g} x {g.height * 1e3:g} mm (depth {g.depth * 1e3:g} mm), "
          f"{o.shape} L = {o.size * 1e3:g} mm at y = {o.center_y * 1e3:g} mm, orifice "
          f"{case.outlet.width * 1e3:g} mm")
    print(f"beads d = {p.diameter * 1e6:g} um, rho_p = {p.density:g} kg/m^3, eps_cp = "
          f"{p.eps_cp:g}; p_s = {s.p_s:g} Pa, beta = {s.beta:g}; "
          f"r_n = {case.walls.r_n:g}, r_t = {case.walls.r_t:g}")
    print(f"mesh size {case.mesh.size * 1e3:g} mm (obstacle {case.mesh.size_obstacle * 1e3:g} "
          f"mm); dt = {case.time.dt:g} s to t = {case.time.end:g} s")

# ## Parcels and the time loop
#
# `Simulation` fills the channel, the feed section and the discharge section with a jittered
# lattice of parcels at `particles.eps_init` (each parcel `particles.per_parcel` beads).  Each
# step (docs/architecture.md): parcel predictor with implicit drag, wall restitution (r_n, r_t),
# silo feed keeping the feed section at `eps_feed`, the implicit packing-stress correction on the
# filtered eps_p, deposition, and the gas step with the drag implicit on both sides.  Parcels
# leaving through the orifice are weighed (the mass ledger is checked every step).
#
# `run_case` samples the parcels like the rig's camera (1000 frames per second), detects when
# the discharge became quasi-steady and averages only what follows.

summary = run_case(case, args.out, comm=comm, overwrite=True)

# ## Observables
#
# * m_dot: mass discharged per unit time and channel cross-section (width x depth), in the
#   quasi-steady window, with a batch-means error;
# * k = v_peak / v_far (eq. 10) on the profile through the cylinder's centre;
# * the zones of the time-averaged field: stagnant above (|v_p| < 5 % v_far), slip-shear beside
#   (|v_y| > v_far), separation below (eps_p < eps_bulk / 2 or |v_p| < 5 % v_far).

if comm.rank == 0:
    print(format_summary(summary, args.out))

# ## Comparison with the paper
#
# The paper measured m_dot = 261 kg/(m^2 s) in case 1 (Barracuda: 266), and pictures of the
# same cylinder at 150 and 96 kg/(m^2 s); k > 1 and the three zones in every case.  The reduced
# case is not the rig (its orifice sets a different flux), so compare the *kind* of result:
# a stagnant cap, a fast slip-shear band with k > 1, a separation zone below.  So far fempic
# shows a symmetric flow with k > 1 and a slowed cap and wake, but no stagnant cap (its beads
# part at the cylinder's stagnation point) and no separation zone at Table 3's p_s.  Without
# the collision damping of eq. 3 (`--set damping.model=none`) the flow turns lopsided.
# docs/paper-comparison.md has the numbers.

if comm.rank == 0:
    name, measured, simulated = PAPER["table2"][1]
    print(f"paper, case 1 ({name}): m_dot measured {measured}, Barracuda {simulated} "
          f"kg/(m^2 s); k > 1 with stagnant, slip-shear and separation zones")
    z = summary.get("zones") or {}
    seen = [n for n in ("stagnant", "separation") if (z.get(n) or {}).get("area", 0) > 0]
    print(f"fempic: k = {summary['k']:.3f} ({'>' if summary['k'] > 1 else '<='} 1); "
          f"zones with nonzero area: {', '.join(seen) or 'none'}")
