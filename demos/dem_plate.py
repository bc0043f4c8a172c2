# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""fempic against data no MP-PIC model wrote: a LIGGGHTS DEM of 2 mm glass beads around a plate.

The DEM (../shared/data/dem_plate) resolves every bead of a dense flow in an 80 mm x 6 mm
channel around a 16 mm plate, discharging through a real 32 mm slot: m_dot 208.4 kg/(m^2 s),
k = 1.77, a cap above the plate at 1 % of v_far, a 10 mm cavity below it.  This demo runs the
DEM's geometry (demos/cases/dem_plate.toml: its channel, slot, plate, beads and bead-wall
friction, no coefficient fitted) with the paper's model and with the mu(I) rheology, and
compares both with the DEM: m_dot, k, the cap, the cavity and Delta (eq. 13) per line.

Run from the repository root:
    python demos/dem_plate.py                    # both models, 1.5 s each, side by side: ~10 min
    mpirun -n 2 python demos/dem_plate.py        # one after the other on two processes
    python demos/dem_plate.py --models mu_i --end 0.5
    python demos/dem_plate.py --reuse              # the comparison again from the runs made
Outputs in results/dem_plate/ (dem_plate.json, dem_plate.csv, dem_plate.png, one directory per
model).
"""

# # The DEM's channel
#
# A parcel is a bead (2 mm, 2500 kg/m^3); the mesh has 4 mm cells and 2 mm at the plate, the
# projection a 6 mm filter (three beads).  The slot is the DEM's 32 mm: m_dot is a result, not
# a calibration.  The front and back walls' bead-wall friction mu = 0.3 enters as the gap's
# Coulomb friction (walls.mu_w, eq. F1); the DEM has no gas, fempic has air, whose drag on
# 2 mm beads moving at 0.2 m/s is about 1 % of their weight (WenYu's terminal speed ~10 m/s).
#
# The two models:
# - `paper`: eq. (9) alone (frictional.model = "none"), the model of the paper;
# - `mu_i`: the mu(I) rheology (fempic.models.rheology) with the glass-bead coefficients of Jop,
#   Forterre & Pouliquen (Nature 2006: mu_s = tan 20.9 deg, mu_2 = tan 32.8 deg, I_0 = 0.279),
#   the plate rough with the DEM's bead-wall mu = 0.3 (frictional.mu_wall, eq. C3) and the
#   packing's sub-filter excess on (packing.eps_sub = 0.8, as the frictional models run).
#   The two side walls are left to the parcels' restitution (traction-free in the frictional
#   solve): their friction per unit volume, 2 mu p / W, is 13 times smaller than the gap
#   walls' 2 mu p / T (W = 80 mm, T = 6 mm) at one pressure p. With them Coulomb walls too
#   (`--set frictional.no_slip=obstacle+walls`, pressed by phi or, with
#   `frictional.wall_stress = column`, by the column load) the flux halves in 4 mm cells:
#   the two nodes where the floor meets the slot hold it back. Cells refined at the slot's
#   edges (`--set mesh.size_orifice=0.001`) bring it to -9 to -15 %, but 0.5 mm edges to
#   -36 %, and with a Coulomb floor the discharge stops and goes: the `swing` column below
#   (docs/paper-comparison.md).
#
# Both runs print a note: with the paper's p_s, eq. 9's stress of the fed band (eps_p 0.55:
# 333 Pa) exceeds the 135 Pa at which the gap's walls carry a bed's weight, so the band can hang
# on the walls (docs/paper-comparison.md). `--set walls.wall_stress=column` lets the walls
# press with no more than each column's load instead, and with nothing on a band whose contact
# network rests on nothing (eqs J1-J2).

# +
import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from fempic.case import CaseError, apply_overrides, case_to_toml, load_case, shipped_case
from fempic.observe.measured import read_measured
from fempic.run import run_case
from fempic.study import diagnosis

# the repository's copy of the DEM's files (tests/data/dem_plate, the same bytes as
# ../shared/data/dem_plate), or where FEMPIC_DEM_DATA points
DATA = Path(os.environ.get("FEMPIC_DEM_DATA", "")
            or Path(__file__).resolve().parents[1] / "tests" / "data" / "dem_plate")
MODELS = {
    "paper": {},
    "mu_i": {"frictional.model": "mu_i", "frictional.no_slip": "obstacle",
             "frictional.mu_wall": 0.3, "packing.eps_sub": 0.8},
}

ap = argparse.ArgumentParser(prog="demos/dem_plate.py", description=__doc__.splitlines()[0])
ap.add_argument("--data", type=Path, default=DATA, metavar="DIR",
                help="the DEM data directory (default tests/data/dem_plate, the "
                     "repository's copy of ../shared/data/dem_plate)")
ap.add_argument("--models", default=",".join(MODELS), help="models to run (paper,mu_i)")
ap.add_argument("--out", type=Path, default=Path("results") / "dem_plate", metavar="DIR")
ap.add_argument("--end", type=float, default=None, metavar="T", help="simulated time, s")
ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V")
ap.add_argument("--reuse", action="store_true",
                help="keep a model's earlier run in --out when it ran exactly this case")
args = ap.parse_args()
if not (args.data / "dem_plate.csv").is_file():
    raise SystemExit(f"--data {args.data}: no dem_plate.csv there (the DEM data directory: "
                     "tests/data/dem_plate or ../shared/data/dem_plate; or FEMPIC_DEM_DATA)")
comm = MPI.COMM_WORLD
say = print if comm.rank == 0 else (lambda *a, **k: None)
models = [m.strip() for m in args.models.split(",") if m.strip()]
unknown = [m for m in models if m not in MODELS]
if unknown:
    raise SystemExit(f"--models {','.join(unknown)}: allowed {', '.join(MODELS)}")
# each model's case: the shipped case, the model's settings, then the user's --set (which win)
user = args.overrides + ([f"time.end={args.end}"] if args.end else [])
cases = {}
for name in models:
    try:
        cases[name] = apply_overrides(load_case(shipped_case("dem_plate"), MODELS[name]), user)
    except CaseError as e:
        say(f"demos/dem_plate.py: error: model {name}: {e}", file=sys.stderr)
        sys.exit(2)
base = cases[models[0]]
# -

# ## The DEM's numbers
#
# The profiles (dem_plate.csv, the DEM's frame: y = its z) move down by outlet_height into
# fempic's frame; the cap and the cavity come from its zone descriptors.

# +
Ho = base.geometry.outlet_height
dem = read_measured(args.data / "dem_plate.csv").moved_y(-Ho)


def _csv_rows(path):
    """The header (stripped names) and the data rows of one of the DEM's CSV files, its #
    lines skipped."""
    rows = [ln.split(",") for ln in path.read_text().splitlines()
            if ln and not ln.startswith("#")]
    return [h.strip() for h in rows[0]], rows[1:]


def _csv(path):
    return {r[0]: float(r[1]) for r in _csv_rows(path)[1]}


summ, zones = _csv(args.data / "results" / "summary.csv"), _csv(args.data / "results" / "zones.csv")
# the cavity: phi < 0.1 on the axis from the plate's bottom face down to the top of the
# highest 2 mm bin below it where phi >= 0.1 again (its centre: wake_void_z): 10 mm (README)
o = base.obstacle
z_bottom = o.center_y + Ho - o.thickness / 2
DEM = dict(m_dot=summ["G_far_slab"], k=summ["k_peak_over_farmean"],
           cap_v_frac=zones["axis_first_bin_above_v_over_vfar"],
           cavity_length=z_bottom - (summ["wake_void_z"] + 0.001))
say(f"DEM: m_dot {DEM['m_dot']:.1f} kg/(m^2 s), k {DEM['k']:.2f}, cap at "
    f"{DEM['cap_v_frac']:.1%} of v_far, cavity {DEM['cavity_length'] * 1e3:.0f} mm")


# How steady the discharge is: the standard deviation of m_dot over frames of duration tau
# within the averaged time, relative to its mean. The DEM's from its weighed deletions
# (results/timeseries.csv, a snapshot every 0.005 s, over its averaging time t >= 0.904 s);
# a run's from its m_dot.csv frames within its sample window.
def _dem_flux(path):
    """The DEM's weighed flux per snapshot over its averaging time (None without the file)."""
    if not path.is_file():
        return None
    head, rows = _csv_rows(path)
    data = np.array([[float(v) for v in r] for r in rows])
    t, g = data[:, head.index("t_s")], data[:, head.index("G_deleted_kg_m2s")]
    return g[(t >= 0.904 - 1e-9) & np.isfinite(g)]


DEM_FLUX = _dem_flux(args.data / "results" / "timeseries.csv")


def dem_swing(tau):
    if DEM_FLUX is None:
        return float("nan")
    n = max(int(round(tau / 0.005)), 1)
    frames = DEM_FLUX[: len(DEM_FLUX) // n * n].reshape(-1, n).mean(axis=1)
    return float(frames.std() / frames.mean())


def run_swing(run_dir, window):
    data = np.loadtxt(run_dir / "m_dot.csv", delimiter=",", skiprows=2, ndmin=2)
    t, g = data[:, 0], data[:, 1]
    tau = float(t[1] - t[0]) if len(t) > 1 else float(t[0])
    frames = g[t - tau >= window[0] - 1e-9]
    swing = float(frames.std() / frames.mean()) if len(frames) > 1 and frames.mean() > 0 \
        else float("nan")
    return swing, tau
# -

# ## The runs
#
# Each model on all ranks, one after the other (a run is 4-8 min at 1.5 s of flow on 2 cores).
# k is taken as the DEM defines it: the mean of the left and right peaks of the downward speed
# on the centre line, in bins wholly beside the plate, over the mean downward speed on the far
# line (fempic's own k, summary.json, divides by the speed near the walls of the centre line).

# +
def k_as_dem(rows, case):
    o, bw = case.obstacle, case.observe.bin_width
    line = [r for r in rows if abs(r["y"] - o.center_y) < 1e-6]
    side = [r for r in line if abs(r["x"]) - bw / 2 >= o.size / 2 - 1e-9]
    peaks = [np.nanmax([-r["vy"] for r in side if np.sign(r["x"]) == sgn]) for sgn in (-1, 1)]
    far = [-r["vy"] for r in rows if abs(r["y"] - max(case.observe.lines_y)) < 1e-6]
    return float(np.mean(peaks) / np.nanmean(far))      # bins without parcels left out


results = {}
for name in models:
    case = cases[name]
    say(f"\n--- {name}: frictional.model = {case.frictional.model}")
    d = args.out / name
    same = (d / "case.toml").is_file() and (d / "case.toml").read_text() == case_to_toml(case)
    if args.reuse and same and (d / "summary.json").is_file():
        s = json.loads((d / "summary.json").read_text())
        say(f"reused {d}")
    else:
        s = run_case(case, d, comm=comm, overwrite=True, progress=comm.rank == 0)
    if comm.rank == 0:
        rows = diagnosis.profile_rows(args.out / name)
        cmp = diagnosis.compare(rows, s["mass_flux"], dem)
        z = s.get("zones") or {}
        results[name] = dict(
            m_dot=s["mass_flux"], m_dot_err=s["mass_flux_err"], k=k_as_dem(rows, case),
            k_fempic=s["k"],
            cap_v_frac=(z.get("stagnant") or {}).get("v_min_frac", float("nan")),
            cavity_length=(z.get("separation") or {}).get("length", float("nan")),
            separation_area=(z.get("separation") or {}).get("area", float("nan")),
            delta=cmp["delta"], delta_lines={round(ln["y"] + Ho, 4): ln["delta"]
                                              for ln in cmp["lines"]},
            wall_time_s=s["wall_time_s"], quasi_steady=s["quasi_steady"].get("reached"),
            notes=s.get("notes", []))
        results[name]["swing"], results[name]["swing_frame_s"] = run_swing(
            args.out / name, s["sampling_window"])
        for note in s.get("notes", []):     # what the run says about its own set-up
            print(f"note ({name}): {note}")
# -

# ## Against the DEM
#
# Goals of the rheology (issue "Beads, not a liquid"): m_dot within 15 % of the DEM's with the
# real slot, k within 10 %, a cap below 0.1 v_far, a cavity, Delta below 15 % on every line.

# +
if comm.rank == 0:
    # the DEM's swing over frames as long as the runs' (every model runs the case's times)
    DEM["swing_frame_s"] = next(iter(results.values()))["swing_frame_s"]
    DEM["swing"] = dem_swing(DEM["swing_frame_s"])
    lines = sorted({y for r in results.values() for y in r["delta_lines"]})
    head = (f"{'':8} {'m_dot':>7} {'vs DEM':>7} {'swing':>6} {'k':>6} {'cap/v_far':>9} "
            f"{'cavity mm':>9} " + " ".join(f"{'D@' + format(y, '.3f'):>8}" for y in lines))
    print("\n" + head)
    print(f"{'DEM':8} {DEM['m_dot']:7.1f} {'':>7} {DEM['swing']:6.0%} {DEM['k']:6.2f} "
          f"{DEM['cap_v_frac']:9.3f} {DEM['cavity_length'] * 1e3:9.1f}")
    csv = ["model,m_dot,m_dot_rel,swing,k,cap_v_frac,cavity_length,delta,"
           + ",".join(f"delta_z{y:.3f}" for y in lines)]
    csv.append(f"DEM,{DEM['m_dot']:.6g},0,{DEM['swing']:.4g},{DEM['k']:.4g},"
               f"{DEM['cap_v_frac']:.4g},{DEM['cavity_length']:.4g},,"
               + ",".join("" for y in lines))
    for name, r in results.items():
        rel = r["m_dot"] / DEM["m_dot"] - 1
        print(f"{name:8} {r['m_dot']:7.1f} {rel:+7.0%} {r['swing']:6.0%} {r['k']:6.2f} "
              f"{r['cap_v_frac']:9.3f} {r['cavity_length'] * 1e3:9.1f} "
              + " ".join(f"{r['delta_lines'].get(y, np.nan):8.1%}" for y in lines))
        csv.append(f"{name},{r['m_dot']:.6g},{rel:.4g},{r['swing']:.4g},{r['k']:.4g},"
                   f"{r['cap_v_frac']:.4g},{r['cavity_length']:.4g},{r['delta']:.4g},"
                   + ",".join(f"{r['delta_lines'].get(y, np.nan):.4g}" for y in lines))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dem_plate.csv").write_text("\n".join(csv) + "\n")
    (args.out / "dem_plate.json").write_text(json.dumps(dict(dem=DEM, models=results),
                                                        indent=1, allow_nan=True))
    print(f"(swing: the standard deviation of m_dot over {DEM['swing_frame_s']:g} s frames "
          "within the averaged time, over its mean; D@z: Delta, eq. 13, on the DEM's line at "
          "height z)")
# -

# ## The profiles
#
# Each line, the DEM's profile with its errors and each model's.

if comm.rank == 0:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    ys = [y for y, _ in dem.lines()]
    fig = Figure(figsize=(10, 2.6 * ((len(ys) + 1) // 2)), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    for i, (y, cols) in enumerate(dem.lines()):
        ax = fig.add_subplot((len(ys) + 1) // 2, 2, i + 1)
        ax.errorbar(cols["x"] * 1e3, cols["vy"], yerr=cols.get("vy_err"), fmt="ko", ms=3,
                    label="DEM")
        for j, name in enumerate(results):
            rows = [r for r in diagnosis.profile_rows(args.out / name)
                    if abs(r["y"] - y) < 1e-6]
            ax.plot([r["x"] * 1e3 for r in rows], [r["vy"] for r in rows], f"C{j}-",
                    label=name)
        ax.set(title=f"z = {y + Ho:.3f} m", xlabel="x (mm)", ylabel=r"$v_y$ (m/s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(args.out / "dem_plate.png")
    print(f"wrote {args.out / 'dem_plate.json'}, dem_plate.csv and dem_plate.png")
