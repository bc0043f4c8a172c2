# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""Same mass flux, different velocity fields: the paper's Table 4 experiment with fempic.

For each close-pack fraction eps_cp in (0.60, 0.62, 0.64) a root-find in the packing-stress
constant p_s (a secant on log p_s, each evaluation one simulation) looks for the p_s at which
the apparent mass flux m_dot equals the standard case's (eps_cp = 0.60, p_s = 100 Pa) within
+-2 %; then the velocity deviation Delta (eq. 13) of each such case's lateral profile against
the standard profile shows how far apart fields with the same m_dot can be.

Run from the repository root:
    python demos/same_flux.py                    # reduced case, 0.5 s simulated per run, at most
                                                 # 1 + 3 x 4 runs, two at a time: ~10 min on 2 cores
    mpirun -n 2 python demos/same_flux.py        # the runs one after another on two processes
    python demos/same_flux.py --max-evals 2 --end 0.1   # a quick look (m_dot not converged)
    python demos/same_flux.py --full             # the paper's rig: days
Outputs in results/same_flux/ (same_flux.json, same_flux.png, one directory per run).
"""

# # The Table 4 experiment
#
# The paper (Table 4) found three (eps_cp, p_s) combinations, (0.60, 8), (0.62, 5), (0.64, 3),
# whose simulated m_dot (265-269 kg/(m^2 s)) matches the standard case's (266), yet whose
# velocity profiles deviate from the standard one by Delta = 27.9 %, 39.8 % and 45.6 %: a model
# calibrated on the mass flux alone can be 28-46 % wrong in velocity.
#
# Here the combinations are *found*, not listed: for each eps_cp, f(p_s) = m_dot(eps_cp, p_s) /
# m_dot_standard - 1 is driven to |f| <= 2 % by `fempic.study.calibration.secant_log` (a secant on log p_s,
# false position once the root is bracketed, at most `--max-evals` simulations), starting from
# the paper's p_s.  m_dot rises with p_s in the paper, so the second point is 3x above or below
# the first by the sign of f.

# +
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from mpi4py import MPI

from fempic.observe import observables as obs
from fempic.case import apply_overrides
from fempic.study.calibration import secant_log
from fempic.study.demo import PAPER, demo_case, demo_parser
from fempic.study.runner import runner, workers_for

parser = demo_parser("same_flux", __doc__ or "same-flux demo")
parser.add_argument("--eps-cp", default="0.60,0.62,0.64", metavar="E1,E2,...",
                    help="close-pack fractions to match (default 0.60,0.62,0.64)")
parser.add_argument("--tol", type=float, default=0.02, help="relative m_dot tolerance (0.02)")
parser.add_argument("--max-evals", type=int, default=4, help="simulations per eps_cp (4)")
args, _ = parser.parse_known_args()
comm = MPI.COMM_WORLD
say = print if comm.rank == 0 else (lambda *a, **k: None)
out = Path(args.out)
base = demo_case(args, reduced=["time.end=0.5", "time.sample_window=0.2"])
eps_list = [float(e) for e in args.eps_cp.split(",") if e.strip()]
paper_ps = {row[1]: row[2] for row in PAPER["table4"][1:]}
run = runner(comm)
# -

# ## The standard case
#
# eps_cp = 0.60 and p_s = 100 Pa (Table 3).  Its m_dot is the target, its profile through the
# obstacle's centre the reference of Delta.

standard_case = apply_overrides(base, {"particles.eps_cp": 0.60, "stress.p_s": 100.0})
say(f"standard case: eps_cp 0.60, p_s 100 Pa, t_end {base.time.end:g} s")
standard = run(standard_case, out / "standard")
m_target = standard["m_dot"]
say(f"standard: m_dot = {m_target:.4g} +- {standard['m_dot_err']:.2g} kg/(m^2 s), "
    f"k = {standard['k']:.3f}")

# ## Root-find in p_s for each eps_cp
#
# Each eps_cp's search is independent: serially launched, they run side by side (one worker
# process per simulation, two cores: two at a time); under mpirun one after the other.


# +
def search(eps_cp):
    def f(p_s):
        c = apply_overrides(base, {"particles.eps_cp": eps_cp, "stress.p_s": float(p_s)})
        r = run(c, out / f"eps_cp={eps_cp:g}" / f"p_s={p_s:.4g}")
        found.setdefault(eps_cp, {})[float(p_s)] = r
        say(f"  eps_cp {eps_cp:g}, p_s {p_s:8.4g} Pa: m_dot {r['m_dot']:.4g} "
            f"({r['m_dot'] / m_target - 1:+.1%})")
        return r["m_dot"] / m_target - 1
    return secant_log(f, paper_ps.get(round(eps_cp, 2), 10.0), None, args.tol, args.max_evals,
                      lo=0.1, hi=1000.0)


found = {}
with ThreadPoolExecutor(max_workers=workers_for(len(eps_list), comm.size)) as pool:
    roots = dict(zip(eps_list, pool.map(search, eps_list)))
# -

# ## Delta against the standard profile (eq. 13)
#
# Delta = sqrt(mean_i ((v_i - v_std,i) / v_std,i)^2) over the lateral bins of the line through
# the obstacle's centre (bins where the standard |v| is below 5 % of its median, the stagnant
# zone, are left out: a relative deviation is meaningless there).  The noise floor is the Delta
# between two standard runs with different seeds (run once more here), so a Delta near it says
# nothing.

# +
reseed = run(apply_overrides(standard_case, {"particles.seed": base.particles.seed + 1}),
             out / "standard_seed2")
noise = obs.delta(reseed["profile_vy"], standard["profile_vy"])["delta"]
rows = []
for eps_cp, root in roots.items():
    r = found[eps_cp][root["x"]]
    d = obs.delta(r["profile_vy"], standard["profile_vy"])
    rows.append(dict(eps_cp=eps_cp, p_s=root["x"], m_dot=r["m_dot"], m_dot_err=r["m_dot_err"],
                     rel_m_dot=root["f"], converged=root["converged"], runs=len(root["evals"]),
                     k=r["k"], delta=d["delta"], n_bins=d["n_used"],
                     evals=root["evals"], profile_x=r["profile_x"], profile_vy=r["profile_vy"]))
if comm.rank == 0:
    result = dict(standard=standard, m_target=m_target, tol=args.tol, delta_noise=noise,
                  reseed_m_dot=reseed["m_dot"], cases=rows, paper_table4=PAPER["table4"])
    (out / "same_flux.json").write_text(json.dumps(result, indent=1, allow_nan=True))
    print(f"\n{'eps_cp':>6} {'p_s (Pa)':>9} {'m_dot':>8} {'vs std':>7} {'runs':>5} {'k':>6} "
          f"{'Delta':>7}")
    print(f"{0.60:6.2f} {100:9.4g} {m_target:8.4g} {'-':>7} {1:5d} {standard['k']:6.3f} "
          f"{'-':>7}   (standard)")
    for r in rows:
        ok = "" if r["converged"] else "  (not within tol)"
        print(f"{r['eps_cp']:6.2f} {r['p_s']:9.4g} {r['m_dot']:8.4g} {r['rel_m_dot']:+7.1%} "
              f"{r['runs']:5d} {r['k']:6.3f} {r['delta']:7.1%}{ok}")
    print(f"noise: Delta between two seeds of the standard case = {noise:.1%}; m_dot "
          f"{reseed['m_dot']:.4g} vs {m_target:.4g}")
    print("paper (Table 4): " + "; ".join(
        f"eps_cp {e:.2f}, p_s {p:g}: m_dot {m}, Delta {d:.1%}" for _, e, p, m, d in
        PAPER["table4"][1:]))
# -

# ## The profiles
#
# The standard profile and each same-flux one, across the channel at the obstacle's
# mid-height.

if comm.rank == 0:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(6.5, 4.0), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(np.array(standard["profile_x"]) * 1e3, standard["profile_vy"], "k-", lw=2,
            label=f"standard: eps_cp 0.60, p_s 100 Pa, m_dot {m_target:.0f}")
    for i, r in enumerate(rows):
        ax.plot(np.array(r["profile_x"]) * 1e3, r["profile_vy"], color=f"C{i}",
                label=f"eps_cp {r['eps_cp']:.2f}, p_s {r['p_s']:.3g} Pa: m_dot "
                      f"{r['m_dot']:.0f}, Delta {r['delta']:.0%}")
    ax.set(xlabel="x (mm)", ylabel=r"$v_{p,y}$ (m/s)",
           title="Same mass flux, different velocity profiles")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(out / "same_flux.png")
    print(f"wrote {out / 'same_flux.json'} and {out / 'same_flux.png'}")
