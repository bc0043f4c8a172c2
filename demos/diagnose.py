# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: light
# ---

"""What does the simulation get wrong? A diagnosis against data with a hidden effect.

The paper's warning is that a CPFD model calibrated on m_dot can be 28-46 % wrong in velocity
without anyone noticing.  This demo turns the question around: given measured profiles and
m_dot, find *why* the model disagrees.  It makes "measured" data whose truth it knows (the case
with one effect switched on, another particle seed, camera noise), then hands the data to the
diagnosis, which is not told the effect: it tries every candidate (mis-set parameters, missing
physics, measurement effects), fits each on half the lines and m_dot, names the one that
explains the data, and measures the gain on the lines the fit did not use.

Run from the repository root:
    python demos/diagnose.py                          # hidden: front/back wall friction 0.3;
                                                      # reduced case, 0.1 s a run: ~3 min
    python demos/diagnose.py --effect p_s=10          # a mis-set parameter instead
    python demos/diagnose.py --effect piv_scale=0.85  # a camera calibration error
    mpirun -n 2 python demos/diagnose.py              # the runs one after another on 2 ranks
    python demos/diagnose.py --full                   # the paper's rig: ~8 hours
Outputs in results/diagnose/ (hidden.csv, diagnosis.json, diagnosis.md, diagnosis.png,
candidates.png, runs/).
"""

# # The data
#
# `fempic synthesize` does what this cell does: run the case with the hidden effect switched
# on (fempic.study.effects: a parameter effect sets its case key, a physics effect switches its
# solver term on, a measurement effect is applied to the profiles by eq. M1), and sample the
# lateral profiles as the rig's camera does, with relative noise.  The data are made with
# another particle seed than the diagnosis' own runs, so that their run-to-run noise is not the
# model's, as with a real rig.

# +
from pathlib import Path

import numpy as np
from mpi4py import MPI

from fempic.observe import plots
from fempic.observe.output import write_json
from fempic.study import diagnosis
from fempic.case import apply_overrides
from fempic.study.effects import split_effects
from fempic.observe.measured import read_measured, write_measured
from fempic.study.demo import demo_case, demo_parser
from fempic.study.runner import runner

parser = demo_parser("diagnose", __doc__ or "diagnosis demo")
parser.add_argument("--effect", default="side_wall_friction=0.3", metavar="NAME=VALUE",
                    help="the hidden effect (fempic.study.effects names; 'none' for none)")
parser.add_argument("--noise", type=float, default=0.02, help="relative camera noise (0.02)")
parser.add_argument("--data-seed", type=int, default=7, help="particle seed of the data (7)")
parser.add_argument("--refine", type=int, default=2, help="candidates refined by runs (2)")
parser.add_argument("--max-runs", type=int, default=2, help="refining runs per candidate (2)")
parser.add_argument("--candidates", default=None, metavar="N1,N2",
                    help="candidates to try (default: every one that applies)")
for flag in ("--window", "--ensemble"):
    parser.add_argument(flag, default="auto", type=lambda t: t if t == "auto" else int(t),
                        metavar="auto|N", help="as fempic diagnose's (default auto)")
args, _ = parser.parse_known_args()
comm = MPI.COMM_WORLD
say = print if comm.rank == 0 else (lambda *a, **k: None)
out = Path(args.out)
case = demo_case(args, reduced=["time.end=0.1", "time.sample_window=0.05", "mesh.size=0.004"],
                 full=["time.end=0.8", "time.sample_window=0.25"])
hidden = {} if args.effect == "none" else dict([(args.effect.split("=")[0],
                                                 float(args.effect.split("=")[1]))])
run = runner(comm, reuse=True)

truth = diagnosis.apply_effects(apply_overrides(case, {"particles.seed": args.data_seed}),
                                hidden)
say(f"hidden effect: {args.effect}; data from seed {args.data_seed}, noise {args.noise:.0%}")
r = run(truth, out / "truth")
if comm.rank == 0:
    rows = diagnosis.profile_rows(out / "truth")
    cols, meta = diagnosis.camera_sample(rows, r["m_dot"], args.noise, np.random.default_rng(5),
                                         camera=split_effects(hidden)[1],
                                         mass_flux_err=r["m_dot_err"],
                                         averaging_time=r["averaging_time"])
    meta["effects"] = args.effect
    write_measured(out / "hidden.csv", cols, meta)
comm.Barrier()
measured = read_measured(out / "hidden.csv")
# -

# # The diagnosis
#
# `fempic diagnose` (fempic/study/diagnosis.py; docs/diagnosis.md) in five steps:
#
# 1. the lines closer than two filter lengths form groups, and every second group is held
#    out; the fit uses the others and m_dot;
# 2. the noise: the camera's vy_err, the simulation's own (base run against a re-seeded base
#    run), and the simulation's flux level as one correlated mode; when one run is noisier
#    than the data, a longer window is tried and every model evaluation may be a seed
#    ensemble (`--window`, `--ensemble`);
# 3. one probe run per parameter/physics candidate, scored on the straight line through its
#    two runs; measurement candidates fitted exactly on the base run (no run);
# 4. the best few refined with real runs at the minimum of chi^2;
# 5. the best is the cause if its chi^2 gain beats chance at the 1 % level over all
#    candidates (Bonferroni) and it lowers Delta on the held-out lines, else "none".

# +
names = args.candidates.split(",") if args.candidates else None
rep = diagnosis.diagnose_causes(case, measured, out, max_causes=1, run=run, names=names,
                                refine=args.refine, max_runs=args.max_runs, log=say,
                                window=args.window, ensemble=args.ensemble)
models = rep.pop("_models")
# -

# # What it found
#
# The verdict, the fitted value against the hidden truth, and Delta (eq. 13) before and after,
# on all points and on the held-out lines alone: the gain on data the fit did not use.

if comm.rank == 0:
    write_json(out / "diagnosis.json", rep)
    md = diagnosis.report_md(rep, f"demos/diagnose.py (hidden: {args.effect})")
    (out / "diagnosis.md").write_text(md)
    plots.plot_diagnosis(models["pts"], models["base"], models["after"], rep,
                         out / "diagnosis.png")
    plots.plot_candidates(rep, out / "candidates.png")
    g = rep["gain"]
    print(f"\nhidden: {args.effect}")
    print(f"cause named: {rep['cause']}"
          + "".join(f", {k} = {v['value']:.4g} +- {v['stderr']:.2g}"
                    for k, v in rep["fitted"].items())
          + (f" (not distinguishable from: {', '.join(rep['confounded_with'])})"
             if rep["confounded_with"] else ""))
    print(f"Delta, all points:      {g['delta_before']:.3f} -> {g['delta_after']:.3f}")
    if "held_out_delta_before" in g:
        print(f"Delta, held-out lines:  {g['held_out_delta_before']:.3f} -> "
              f"{g['held_out_delta_after']:.3f}")
    print("\n rank  candidate            kind         chi^2/dof")
    for c in rep["candidates"]:
        print(f"  {c['rank']:3d}  {c['name']:20s} {c['kind']:12s} {c['score']:9.3g}")
    print(f"  ---  case as given                     {rep['base']['score']:9.3g}")
    print(f"wrote {out / 'diagnosis.md'}, diagnosis.json, diagnosis.png, candidates.png")
