"""The hidden-effect table of docs/diagnosis.md: synthetic data with one effect hidden each (or
none, or two together), diagnosed on the tiny case as tests/test_diagnosis.py does.

Data: `demos/cases/cylinder_small.toml` at 0.1 s (last 0.05 s averaged, 4 mm cells), particle
seed 7 (the diagnosis' own runs use the case's seed 1), each run sampled like the camera with
2 % relative noise (noise seed 5; the two-effect rows: the mu_w = 0.3 run seen through a
camera offset by 2 mm, and the p_s = 10 run through piv_scale = 0.9, noise seed 6).
Diagnosis: every candidate that applies, `--refine 2 --max-runs 2 --ensemble 1`, one runs
directory shared by all rows; the two-effect rows with `--max-causes 3` and the candidates of
the test.  About 15 min on 2 cores.

    python benchmarks/diagnosis_table.py [--out DIR] [--rows NAME,...]

Prints the markdown rows, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

TINY = ["time.end=0.1", "time.sample_window=0.05", "mesh.size=0.004"]
ROWS = {"none": {}, "p_s=10": {"p_s": 10.0}, "eps_cp=0.64": {"eps_cp": 0.64},
        "side_wall_friction=0.3": {"side_wall_friction": 0.3},
        "frictional_stress=20": {"frictional_stress": 20.0},
        "piv_scale=0.85": {"piv_scale": 0.85}, "piv_offset=0.002": {"piv_offset": 0.002},
        "piv_window=0.006": {"piv_window": 0.006}}
TWO = {"side_wall_friction=0.3+piv_offset=0.002": ("side_wall_friction=0.3",
                                                   {"piv_offset": 0.002}),
       "p_s=10+piv_scale=0.9": ("p_s=10", {"piv_scale": 0.9})}
TWO_NAMES = ["p_s", "eps_cp", "side_wall_friction", "piv_scale", "piv_offset", "piv_window"]


def main(argv=None):
    from fempic.case import apply_overrides, load_case
    from fempic.observe.measured import MeasuredData
    from fempic.study import diagnosis, runner
    from fempic.study.effects import split_effects
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/diagnosis_table"))
    ap.add_argument("--rows", default=",".join([*ROWS, *TWO]))
    args = ap.parse_args(argv)
    rows = args.rows.split(",")
    case = load_case("demos/cases/cylinder_small.toml", TINY)
    truth = apply_overrides(case, {"particles.seed": 7})
    need = {r for r in rows if r in ROWS} | {TWO[r][0] for r in rows if r in TWO}
    jobs = [(diagnosis.apply_effects(truth, ROWS[n]), args.out / "truth" / n) for n in need]
    done = dict(zip(need, runner.run_many(jobs, log=print, reuse=True)))
    data = {}
    for n in rows:
        src, cam, rng = ((*TWO[n], 6) if n in TWO else (n, split_effects(ROWS[n])[1], 5))
        r = done[src]
        cols, meta = diagnosis.camera_sample(diagnosis.profile_rows(Path(r["run_dir"])),
                                             r["m_dot"], 0.02, np.random.default_rng(rng),
                                             camera=cam, mass_flux_err=r["m_dot_err"],
                                             averaging_time=r["averaging_time"])
        data[n] = MeasuredData(meta=meta, columns=cols)
    out, lines = {}, []
    for n in rows:
        two = n in TWO
        rep = diagnosis.diagnose_causes(case, data[n], args.out / n, max_causes=3 if two else 1,
                                        names=TWO_NAMES if two else None, refine=2,
                                        max_runs=2, runs_dir=args.out / "runs", log=print,
                                        ensemble=1)
        rep.pop("_models")
        g = rep["gain_all"]
        named = "; ".join(f"{c['name']} {c['value']:.4g} +- {c['stderr']:.2g}"
                          for c in rep["causes"]) or "none"
        lines.append(f"| {n} | {named} | {g['delta_before']:.3f} -> {g['delta_after']:.3f} | "
                     f"{g.get('held_out_delta_before', float('nan')):.3f} -> "
                     f"{g.get('held_out_delta_after', float('nan')):.3f} |")
        print(lines[-1], flush=True)
        out[n] = dict(causes=[{k: c[k] for k in ("name", "value", "value_named", "stderr",
                                                  "step")} for c in rep["causes"]],
                      stopped=rep["stopped"], gain_all=g, gain=rep["gain"],
                      confounded_with=rep["confounded_with"], data=rep["data"],
                      best_gain=rep["base"]["chi2"] - min(
                          (c["chi2"] for c in rep["candidates"]), default=rep["base"]["chi2"]))
    print("\n".join(lines))
    print(json.dumps({"benchmark": "diagnosis_table", "case": "cylinder_small", "tiny": TINY,
                      "rows": out}))


if __name__ == "__main__":
    main()
