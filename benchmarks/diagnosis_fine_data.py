"""The diagnosis on data its own discretisation did not make: data from a finer mesh (2.5 mm
against the diagnosis' 4 mm), half the time step and another particle seed, as real data carry
a model error; diagnosed as tests/test_diagnosis.py does (tiny case, every candidate,
`--refine 2 --max-runs 2`), with no effect hidden and with mu_w = 0.3 hidden.

    python benchmarks/diagnosis_fine_data.py [--out DIR] [--runs RUNS]

`--runs` shares the diagnosis' base and probe runs with benchmarks/diagnosis_calibration.py
(the same case).  Prints one line per data set, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

TINY = ["time.end=0.1", "time.sample_window=0.05", "mesh.size=0.004"]
SETS = {"none": {}, "side_wall_friction=0.3": {"side_wall_friction": 0.3}}


def main(argv=None):
    from fempic.case import apply_overrides, load_case
    from fempic.observe.measured import MeasuredData
    from fempic.study import diagnosis, runner
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/diagnosis_fine_data"))
    ap.add_argument("--runs", type=Path, default=None)
    ap.add_argument("--resolution-check", type=float, default=None, metavar="F",
                    help="diagnose with fempic diagnose --resolution-check F")
    args = ap.parse_args(argv)
    case = load_case("demos/cases/cylinder_small.toml", TINY)
    fine = apply_overrides(case, {"mesh.size": 0.0025, "time.dt": 2.5e-4,
                                  "particles.seed": 77})
    jobs = [(diagnosis.apply_effects(fine, e), args.out / "truth" / n) for n, e in SETS.items()]
    res = runner.run_many(jobs, log=print, reuse=True)
    out = {}
    for (n, e), r in zip(SETS.items(), res):
        cols, meta = diagnosis.camera_sample(diagnosis.profile_rows(Path(r["run_dir"])),
                                             r["m_dot"], 0.02, np.random.default_rng(9),
                                             mass_flux_err=r["m_dot_err"],
                                             averaging_time=r["averaging_time"])
        rep = diagnosis.diagnose(case, MeasuredData(meta=meta, columns=cols), args.out / n,
                                 refine=2, max_runs=2, runs_dir=args.runs or args.out / "runs",
                                 log=lambda s: None, resolution_check=args.resolution_check)
        g = rep["gain"]
        out[n] = dict(cause=rep["cause"], fitted=rep["fitted"], gain=g,
                      confounded_with=rep["confounded_with"], rejected=rep["rejected"],
                      top=[(c["name"], c["chi2"]) for c in rep["candidates"][:4]],
                      base_chi2=rep["base"]["chi2"],
                      discretisation=rep["noise"]["discretisation"])
        print(f"{n}: cause {rep['cause']} {rep['fitted']}; held-out Delta "
              f"{g['held_out_delta_before']:.3f} -> {g['held_out_delta_after']:.3f}", flush=True)
    print(json.dumps({"benchmark": "diagnosis_fine_data", "tiny": TINY,
                      "data": {"mesh.size": 0.0025, "time.dt": 2.5e-4, "particles.seed": 77},
                      "sets": out}))


if __name__ == "__main__":
    main()
