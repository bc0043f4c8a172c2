"""The diagnosis' error rates, measured: false alarms on data with no effect, detections and
the stderr's coverage on data with one, each over many independent data sets.

Every data set is a run of the tiny case of tests/test_diagnosis.py (`cylinder_small.toml`,
0.1 s, last 0.05 s, 4 mm cells; `--end` and `--sample-window` run it longer, every run of the
data and of the diagnosis alike) with its own particle seed (1000 + i; the diagnosis' own runs
use the case's seed 1), sampled like the camera with 2 % noise from its own noise seed.  Null
data sets have no effect; each effect's data sets alternate between two truths on either side
of the case value where the effect has two sides (p_s 10 and 300 Pa against the case's 100;
piv_scale 0.85 and 1.15 against 1), and two strengths of a missing physics term (mu_w 0.15 and
0.3; 0 is its lower bound).  Each is diagnosed with every candidate that applies (12),
`--refine 2 --max-runs 2` as the tests do (or the benchmark's own `--refine`, `--max-runs`),
one runs directory for all (base, re-seed and probes made once).

    python benchmarks/diagnosis_calibration.py [--null 20] [--per-effect 10] [--end 0.1]
        [--sample-window 0.05] [--refine 2] [--max-runs 2] [--window auto|F]
        [--candidates N1,N2] [--only EFFECT,...] [--data-run-noise] [--out DIR]

Reports the false-alarm rate (null data sets given a cause), the detection rate (the effect
named), how many of the misses name the effect among the candidates confounded with the cause
(the report's own warning that the attribution is uncertain), the coverage (truth within 2
stderr of the fitted value, over the detections) and the Wilson 95 % interval of each; the
markdown table, then one JSON object on the last line.  `--data-run-noise`: each data set's
vy_err also carries its run's own point noise (camera_sample's run_noise), measured against a
twin run of the same truth with another seed (3000 + i), as a PIV mean carries its sampling
error.
12-35 min on 2 cores with the defaults, ~40 min with `--end 0.2 --sample-window 0.1`.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

EFFECTS = {"p_s": (10.0, 300.0), "side_wall_friction": (0.15, 0.3), "piv_scale": (0.85, 1.15)}


def wilson(k, n, z=1.96):
    """The Wilson score interval of a rate k / n (95 %)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, c - h), min(1.0, c + h))


def main(argv=None):
    from fempic.case import apply_overrides, load_case
    from fempic.observe.measured import MeasuredData
    from fempic.study import diagnosis, runner
    from fempic.study.effects import pair_run_noise, split_effects
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--null", type=int, default=20, help="data sets with no effect")
    ap.add_argument("--per-effect", type=int, default=10, help="data sets per effect")
    ap.add_argument("--end", type=float, default=0.1,
                    help="time.end of every run (s; the tests' 0.1 by default)")
    ap.add_argument("--sample-window", type=float, default=0.05,
                    help="time.sample_window of every run (s; the tests' 0.05 by default)")
    ap.add_argument("--refine", type=int, default=2, help="diagnose's --refine (the tests' 2)")
    ap.add_argument("--max-runs", type=int, default=2,
                    help="diagnose's --max-runs (the tests' 2)")
    ap.add_argument("--window", default="auto",
                    help="diagnose's --window: auto (the tests' default) or a factor, 1: the case's")
    ap.add_argument("--candidates", default=None,
                    help="diagnose's --candidates, comma-separated (default: all that apply)")
    ap.add_argument("--only", default=None,
                    help="diagnose only the data sets of these effects (comma-separated, "
                    "'none' for the null sets); each keeps its seeds")
    ap.add_argument("--data-run-noise", action="store_true",
                    help="each data set's vy_err also carries its run's own point noise, "
                    "measured against a twin run of the same truth with another seed")
    ap.add_argument("--out", type=Path, default=Path("results/diagnosis_calibration"))
    args = ap.parse_args(argv)
    try:
        window = "auto" if args.window == "auto" else int(args.window)
    except ValueError:
        ap.error(f"--window {args.window!r}: allowed: auto or a whole factor >= 1")
    names = args.candidates.split(",") if args.candidates else None
    only = set(args.only.split(",")) if args.only else None
    if only and not only <= set(EFFECTS) | {"none"}:
        ap.error(f"--only {args.only!r}: allowed: none, " + ", ".join(EFFECTS))
    t0 = time.time()
    tiny = [f"time.end={args.end:g}", f"time.sample_window={args.sample_window:g}",
            "mesh.size=0.004"]
    case = load_case("demos/cases/cylinder_small.toml", tiny)
    sets = [("none", None, {})] * args.null
    for name, truths in EFFECTS.items():
        sets += [(name, truths[i % 2], {name: truths[i % 2]}) for i in range(args.per_effect)]
    keep = [i for i, (name, _, _) in enumerate(sets) if only is None or name in only]
    jobs = [(diagnosis.apply_effects(apply_overrides(case, {"particles.seed": 1000 + i}),
                                     split_effects(sets[i][2])[0]), args.out / "truth" / f"{i:03d}")
            for i in keep]
    if args.data_run_noise:         # each truth's twin: the same effect, another seed
        jobs += [(apply_overrides(c, {"particles.seed": 3000 + i}),
                  args.out / "truth" / f"{i:03d}.twin") for i, (c, _) in zip(keep, jobs)]
    truths = runner.run_many(jobs, log=print, reuse=True)  # an earlier call's runs are kept
    twins = truths[len(keep):]
    rows = []
    for k, (i, r) in enumerate(zip(keep, truths)):
        name, q, eff = sets[i]
        rows_i = diagnosis.profile_rows(Path(r["run_dir"]))
        run_noise = (pair_run_noise(rows_i, diagnosis.profile_rows(Path(twins[k]["run_dir"])))
                     if args.data_run_noise else 0.0)
        cols, meta = diagnosis.camera_sample(
            rows_i, r["m_dot"], 0.02,
            np.random.default_rng(5000 + i), camera=split_effects(eff)[1],
            mass_flux_err=r["m_dot_err"], averaging_time=r["averaging_time"],
            run_noise=run_noise)
        rep = diagnosis.diagnose(case, MeasuredData(meta=meta, columns=cols),
                                 args.out / "diag" / f"{i:03d}", refine=args.refine,
                                 max_runs=args.max_runs, names=names, window=window,
                                 runs_dir=args.out / "runs", log=lambda s: None)
        f = rep["fitted"].get(rep["cause"], {})
        row = dict(i=i, effect=name, truth=q, run_noise=run_noise, cause=rep["cause"],
                   value=f.get("value"),
                   stderr=f.get("stderr"), confounded_with=rep["confounded_with"],
                   held_out_before=rep["gain"].get("held_out_delta_before"),
                   held_out_after=rep["gain"].get("held_out_delta_after"),
                   failed_runs=sorted(rep["failed_runs"]))
        row["covered"] = (None if name == "none" or rep["cause"] != name else
                          bool(abs(row["value"] - q) <= 2 * row["stderr"]))
        rows.append(row)
        print(f"{i:3d} {name:20s} truth {q!s:6s} -> {rep['cause']} {row['value']} "
              f"+- {row['stderr']}", flush=True)
    out = {}
    null = [r for r in rows if r["effect"] == "none"]
    k = sum(r["cause"] != "none" for r in null)
    out["false_alarm"] = dict(k=k, n=len(null), rate=k / max(1, len(null)),
                              ci95=wilson(k, len(null)),
                              causes=sorted({r["cause"] for r in null} - {"none"}))
    for name in EFFECTS:
        rs = [r for r in rows if r["effect"] == name]
        det = [r for r in rs if r["cause"] == name]
        cov = [r for r in det if r["covered"]]
        # a miss that the report flags: the truth among the candidates confounded with the cause
        flagged = [r for r in rs if r["cause"] != name and name in r["confounded_with"]]
        out[name] = dict(n=len(rs), detected=len(det), detection=len(det) / max(1, len(rs)),
                         misses_flagged=len(flagged),
                         detection_ci95=wilson(len(det), len(rs)), covered=len(cov),
                         coverage=len(cov) / max(1, len(det)),
                         coverage_ci95=wilson(len(cov), len(det)),
                         other_causes=sorted({r["cause"] for r in rs} - {name}),
                         by_truth={str(q): [r["value"] for r in det if r["truth"] == q]
                                   for q in EFFECTS[name]})
    fa = out["false_alarm"]
    print("\n| data sets | what | rate | 95 % interval | goal |\n|---|---|---|---|---|")
    if fa["n"]:
        print(f"| {fa['n']} with no effect | false alarms {fa['k']} | {fa['rate']:.2f} | "
              f"{fa['ci95'][0]:.2f}-{fa['ci95'][1]:.2f} | <= 0.05 |")
    for name in EFFECTS:
        e = out[name]
        if not e["n"]:          # left out by --only
            continue
        print(f"| {e['n']} with {name} {EFFECTS[name]} | detected {e['detected']} | "
              f"{e['detection']:.2f} | {e['detection_ci95'][0]:.2f}-"
              f"{e['detection_ci95'][1]:.2f} | >= 0.90 |")
        print(f"| | misses with {name} reported confounded with the cause "
              f"{e['misses_flagged']} of {e['n'] - e['detected']} | | | |")
        print(f"| | truth within 2 stderr {e['covered']} of {e['detected']} | "
              f"{e['coverage']:.2f} | {e['coverage_ci95'][0]:.2f}-{e['coverage_ci95'][1]:.2f} "
              f"| >= 0.85 |")
    print(json.dumps({"benchmark": "diagnosis_calibration", "case": "cylinder_small",
                      "tiny": tiny, "refine": args.refine, "max_runs": args.max_runs,
                      "window": window, "candidates": names, "only": args.only,
                      "data_run_noise": args.data_run_noise,
                      "wall_s": time.time() - t0, "rates": out, "rows": rows}))


if __name__ == "__main__":
    main()
