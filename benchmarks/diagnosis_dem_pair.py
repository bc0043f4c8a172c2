"""The diagnosis on a controlled pair of DEM data sets: the same flow with one physical change.

The shipped DEM (tests/data/dem_plate, a copy of ../shared/data/dem_plate: LIGGGHTS, 2 mm
glass beads round a plate in an 80 x 6 mm channel, the real 32 mm slot, bead-wall friction 0.3
on every wall) and its twin
(tests/data/dem_plate_smooth_walls: the same input with the front and back walls' bead-wall
friction 0, everything else as shipped).  Both are diagnosed from the same fempic case
(demos/cases/dem_plate.toml, walls.mu_w = 0.3 from the beads' physics) with the same
candidates and one shared runs directory, so the runs of the case and of its probes are made
once.  The pair tests the attribution: side_wall_friction (walls.mu_w, the front/back wall
friction of the quasi-2D gap) is the effect the change matches, so its fitted strength must be
lower on the twin, and no other candidate may take its place there.

    python benchmarks/diagnosis_dem_pair.py [--out results/dem_pair] [--set K=V ...]
        [--candidates side_wall_friction,granular_rheology,p_s,piv_scale] [--refine 1]
        [--max-runs 2] [--ensemble 1] [--max-members 8] [--window 1] [--max-window 4]
        [--max-causes 1]

Prints, per data set, the cause, every candidate's fitted value +- stderr and chi^2, the
held-out Delta before and after, the simulation's noise against the data's; then the pair's
verdict; one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEM = Path(os.environ.get("FEMPIC_DEM_DATA", "") or ROOT / "tests" / "data" / "dem_plate")
TWIN = ROOT / "tests" / "data" / "dem_plate_smooth_walls"


def main(argv=None):
    from mpi4py import MPI
    from fempic.case import load_case
    from fempic.observe.measured import read_measured
    from fempic.study import diagnosis
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "dem_pair")
    ap.add_argument("--set", action="append", default=[], metavar="K=V")
    ap.add_argument("--candidates", default="side_wall_friction,granular_rheology,p_s,piv_scale")
    ap.add_argument("--refine", type=int, default=1)
    ap.add_argument("--max-runs", type=int, default=2)
    ap.add_argument("--ensemble", default="1", help="auto or K (default 1)")
    ap.add_argument("--max-members", type=int, default=8)
    ap.add_argument("--window", default="1", help="auto or a factor F (default 1)")
    ap.add_argument("--max-window", type=int, default=4)
    ap.add_argument("--max-causes", type=int, default=1,
                    help="diagnose up to N causes one after the other (fempic diagnose "
                         "--max-causes); the pair's verdict reads the first step")
    ap.add_argument("--sets", default="shipped,smooth_walls",
                    help="the data sets to diagnose (default both: the pair)")
    args = ap.parse_args(argv)
    case = load_case(str(ROOT / "demos" / "cases" / "dem_plate.toml"), args.set)
    Ho = case.geometry.outlet_height
    sets = {"shipped": DEM / "dem_plate.csv", "smooth_walls": TWIN / "dem_plate_smooth_walls.csv"}
    chosen = [n.strip() for n in args.sets.split(",") if n.strip()]
    if not chosen or any(n not in sets for n in chosen):
        raise SystemExit(f"--sets {args.sets}: allowed {', '.join(sets)}")
    sets = {n: sets[n] for n in chosen}
    ens = args.ensemble if args.ensemble == "auto" else int(args.ensemble)
    win = args.window if args.window == "auto" else int(args.window)
    names = [n.strip() for n in args.candidates.split(",") if n.strip()]
    say = print if MPI.COMM_WORLD.rank == 0 else (lambda *a, **k: None)
    out = {}
    for name, path in sets.items():
        if not path.is_file():
            raise SystemExit(f"{name}: no {path} (the DEM data; FEMPIC_DEM_DATA points at "
                             "the shipped DEM's directory)")
        rep = diagnosis.diagnose_causes(case, read_measured(path).moved_y(-Ho),
                                        args.out / name, max_causes=args.max_causes,
                                        names=names, refine=args.refine,
                                        max_runs=args.max_runs, runs_dir=args.out / "runs",
                                        log=say, ensemble=ens, max_members=args.max_members,
                                        window=win, max_window=args.max_window)
        g = rep["gain"]
        cands = {c["name"]: dict(value=next(iter(c["fitted"].values()))["value"],
                                 stderr=next(iter(c["fitted"].values()))["stderr"],
                                 chi2=c["chi2"]) for c in rep["candidates"]}
        out[name] = dict(cause=rep["cause"], fitted=rep["fitted"], candidates=cands,
                         confounded_with=rep["confounded_with"], base_chi2=rep["base"]["chi2"],
                         held_out_before=g.get("held_out_delta_before"),
                         held_out_after=g.get("held_out_delta_after"),
                         m_dot_base=rep["base"]["mass_flux"], m_dot_measured=rep["data"][
                             "m_dot_measured"], noise=rep["noise"],
                         failed_runs=rep["failed_runs"], causes=rep["causes"],
                         stopped=rep["stopped"], gain_all=rep["gain_all"])
        say(f"\n{name}: cause {rep['cause']} {rep['fitted']}; held-out Delta "
            f"{g.get('held_out_delta_before', float('nan')):.3f} -> "
            f"{g.get('held_out_delta_after', float('nan')):.3f}; m_dot base "
            f"{rep['base']['mass_flux']:.1f} (data {rep['data']['m_dot_measured']})")
        for n, c in cands.items():
            say(f"  {n:20s} {c['value']:.4g} +- {c['stderr']:.2g}   chi^2 {c['chi2']:.1f}")
        if args.max_causes > 1:
            for c in rep["causes"]:
                cg = c["gain"]
                say(f"  cause {c['step']}: {c['name']} named at {c['value_named']:.4g}, "
                    f"{c['value']:.4g} +- {c['stderr']:.2g} after the later steps; held-out "
                    f"Delta {cg['held_out_delta_before']:.3f} -> {cg['held_out_delta_after']:.3f}")
            ga = rep["gain_all"]
            say(f"  all set ({rep['stopped']}): held-out Delta "
                f"{ga['held_out_delta_before']:.3f} -> {ga['held_out_delta_after']:.3f}")
    verdict = None
    if len(out) == 2:
        a, b = (out[k]["candidates"].get("side_wall_friction")
                for k in ("shipped", "smooth_walls"))
        verdict = dict(
            mu_w_shipped=a and a["value"], mu_w_smooth=b and b["value"],
            moves_the_right_way=bool(a and b and b["value"] < a["value"]),
            same_first_cause=out["shipped"]["cause"] == out["smooth_walls"]["cause"],
            twin_cause=out["smooth_walls"]["cause"])
        say(f"\npair: side_wall_friction {verdict['mu_w_shipped']} (shipped) -> "
            f"{verdict['mu_w_smooth']} (front/back walls smooth): "
            f"{'the right way' if verdict['moves_the_right_way'] else 'NOT the right way'}; "
            f"causes {out['shipped']['cause']} / {out['smooth_walls']['cause']}")
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(dict(sets=out, verdict=verdict, case_overrides=args.set,
                              candidates=names), default=str))


if __name__ == "__main__":
    main()
