"""fempic against OpenFOAM's MPPICFoam on the paper's channel, side by side on one core.

The peer: ../shared/peers/mppicfoam/rate.sh (MPPICFoam v1912, Debian's openfoam package,
installed by the script the first time): the paper's 0.16 x 0.40 m channel with the 20 mm
cylinder, 3.33 mm cells, ~9e4 parcels of 9007 beads, dt 5e-4 s, implicit packing; it prints its
parcel-steps per second from step 10 on.  fempic: demos/cases/cylinder.toml at the same
resolution, parcel size and time step (mesh.size = mesh.size_obstacle = 3.33 mm,
particles.per_parcel = 9007, time.dt = 5e-4), the whole coupled step (gas, parcels, coupling)
timed by benchmarks/step.py after its warm-up.  The two run alternately, each in a fresh
process, `--repeat` times; the ratio of their parcel-steps per second is given per pair, so the
machine's drift cancels.  Prints a table, then one JSON object on the last line.

    python benchmarks/vs_mppicfoam.py [--peer ../shared/peers/mppicfoam/rate.sh]
                                      [--peer-steps 60] [--steps 40] [--repeat 2]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEER_CASE = ["mesh.size=0.00333", "mesh.size_obstacle=0.00333", "particles.per_parcel=9007",
             "time.dt=5e-4"]


def peer(script, steps):
    """(parcel-steps/s, parcels, cells, s/step) of one peer run."""
    res = subprocess.run(["bash", str(script), str(steps)], capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"the peer's rate.sh failed:\n{res.stderr[-3000:]}")
    rate, parcels, cells, s = res.stdout.split()[-4:]
    return {"parcel_steps_per_s": float(rate), "parcels": float(parcels), "cells": int(cells),
            "step_s": float(s)}


def fempic(steps):
    cmd = [sys.executable, str(ROOT / "benchmarks" / "step.py"), "--case",
           str(ROOT / "demos" / "cases" / "cylinder.toml"), "--steps", str(steps),
           *(f"--set={o}" for o in PEER_CASE)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT))
    if res.returncode != 0:
        sys.exit(f"fempic's step benchmark failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", type=Path,
                    default=ROOT.parent / "shared" / "peers" / "mppicfoam" / "rate.sh")
    ap.add_argument("--peer-steps", type=int, default=60)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    pairs = []
    for _ in range(args.repeat):
        f, p = fempic(args.steps), peer(args.peer, args.peer_steps)
        ratio = f["parcel_steps_per_s"] / p["parcel_steps_per_s"]
        pairs.append({"fempic": f, "peer": p, "ratio": ratio})
        print(f"fempic {f['parcel_steps_per_s']:.3e} parcel-steps/s ({f['parcels']} parcels, "
              f"{f['cells']} cells, {f['step_s']:.3f} s/step); MPPICFoam "
              f"{p['parcel_steps_per_s']:.3e} ({p['parcels']:.0f} parcels, {p['cells']} cells, "
              f"{p['step_s']:.3f} s/step): {ratio:.2f}x")
    ratios = sorted(q["ratio"] for q in pairs)
    print(json.dumps({"benchmark": "vs_mppicfoam", "fempic_case": PEER_CASE,
                      "ratio_median": ratios[len(ratios) // 2], "ratios": ratios,
                      "pairs": pairs}))


if __name__ == "__main__":
    main()
