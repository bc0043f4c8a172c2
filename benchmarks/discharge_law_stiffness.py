"""The mu(I) silo's discharge law against the stiffness of eq. 9: Beverloo's exponents of
tests/test_discharge_law.py's granular bed (frictional.model = mu_i, walls.mu_w = 0.3, no
obstacle) measured at several stress.p_s.

Eq. 9's p_s is the regularisation of the packing constraint eps_p <= eps_cp (beads are rigid:
the limit p_s -> 0 is the hard constraint), and the rheology's yield stress is mu_s phi with
phi = tau_p of the step.  A result of the rheology should therefore not depend on p_s once it
is small; this benchmark measures whether the silo's m_dot ~ W^a H^b does.  Per p_s: fill
heights H_tot = 0.07 and 0.17 m at W = 8 mm and at W = 16 mm (b at each width: the 8 mm
orifice is 3.2 of the reduced case's 2.5 mm cells, the 16 mm one 6.4), and W = 8 and 16 mm at
H_tot = 0.07 m (a), each run `--end` seconds with the last `--window` averaged in every run
(time.sample_from = "window": the quasi-steady detector would start the average late where
the flux swings by more than its 10 %, as the wide silo's does in 2.5 mm cells, and average
each silo over another window).  The test's 0.8 s and 0.6 s reach a steady flux at p_s = 100
but not below it: at p_s = 10 the short silo's flux settles only after ~0.8 s.

    python benchmarks/discharge_law_stiffness.py [--p-s 100,10,1] [--end 2.0] [--window 1.0]
                                                 [--set KEY=VALUE ...] [--out DIR]

`--set` changes the silo for every p_s (e.g. `--set walls.wall_stress=column --set
walls.column_bin=0.004`: the front/back walls pressed by the column load, J1-J2; `--set
mesh.size=0.00125 --set projection.length=0.002`: the cells and the filter halved).

Prints one line per p_s (with eps_p and phi on the silo's axis, over the middle half of its
height, at the end of the base and the tall run, from their checkpoints), then one JSON object
on the last line.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

SMALL = Path(__file__).resolve().parents[1] / "demos" / "cases" / "cylinder_small.toml"
H_TALL = 0.15         # geometry.height of the tall silo (H_tot 0.17 m against 0.07 m)
W_WIDE = 0.016        # outlet.width of the wide one (against 8 mm)


def granular_silo(p_s, end, window, sets=()):
    """tests/test_discharge_law.py's mu(I) silo with stress.p_s = p_s, a longer run and the
    `--set` strings sets."""
    from fempic.case import apply_overrides, load_case
    base = load_case(SMALL, ["obstacle.shape=none", "geometry.height=0.05",
                             "observe.lines_y=[0.03]"])
    silo = apply_overrides(base, {"frictional.model": "mu_i", "packing.eps_sub": 0.8,
                                  "walls.mu_w": 0.3, "stress.p_s": p_s, "time.end": end,
                                  "time.sample_window": window, "time.sample_from": "window"})
    return apply_overrides(silo, list(sets)) if sets else silo


def axis_state(case, run_dir, half_width=0.002):
    """eps_p and phi (Pa) at the nodes within half_width of the silo's axis over the middle
    half of the bed's height (away from the orifice's free fall and the feed), in the run's
    final checkpoint (a one-rank run): the ranges (eps_min, eps_max, phi_min, phi_max)."""
    import numpy as np
    from mpi4py import MPI
    from fempic.fem import compat
    from fempic.fem.geometry import create_domain
    state = np.load(Path(run_dir) / "checkpoint" / "rank0.npz")
    x = compat.node_coordinates(compat.scalar_space(create_domain(case, MPI.COMM_SELF).mesh))
    h = case.geometry.height
    axis = (np.abs(x[:, 0]) < half_width) & (x[:, 1] >= h / 4) & (x[:, 1] <= 3 * h / 4)
    eps, phi = state["sim.eps_p"][axis], state["packing.phi"][axis]
    return float(eps.min()), float(eps.max()), float(phi.min()), float(phi.max())


def h_tot(case):
    g = case.geometry
    return g.height + g.feed_height + g.outlet_height


def main(argv=None):
    from fempic.case import apply_overrides
    from fempic.errors import CaseError
    from fempic.study.runner import run_many
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--p-s", default="100,10,1", help="stress.p_s values (Pa), comma-separated")
    ap.add_argument("--end", type=float, default=2.0, help="time.end of every run (s)")
    ap.add_argument("--window", type=float, default=1.0, help="time.sample_window (s)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="a case key for every run, as fempic run --set")
    ap.add_argument("--out", type=Path, default=Path("results/discharge_law_stiffness"))
    args = ap.parse_args(argv)
    try:
        values = [float(v) for v in args.p_s.split(",")]
    except ValueError:
        values = []
    if not values or not all(v > 0 for v in values):
        ap.error(f"--p-s {args.p_s!r}: allowed: positive numbers (Pa), comma-separated")
    variants = {"base": {}, "tall": {"geometry.height": H_TALL}, "wide": {"outlet.width": W_WIDE},
                "tall_wide": {"geometry.height": H_TALL, "outlet.width": W_WIDE}}
    jobs, keys = [], []
    for p_s in values:
        try:
            c = granular_silo(p_s, args.end, args.window, args.sets)
        except CaseError as e:
            ap.error(str(e))
        for k, v in variants.items():
            jobs.append((apply_overrides(c, v), args.out / f"p_s_{p_s:g}" / k))
            keys.append((p_s, k))
    res = run_many(jobs, log=print, reuse=True)
    rows = {}
    for (p_s, k), (case, _), r in zip(keys, jobs, res):
        if r["lost_kg"] != 0:
            raise SystemExit(f"p_s = {p_s:g}, {k}: the run lost {r['lost_kg']} kg")
        e0, e1, f0, f1 = axis_state(case, r["run_dir"])
        rows.setdefault(p_s, {})[k] = dict(m_dot=r["m_dot"], m_dot_err=r["m_dot_err"],
                                           quasi_steady=r["quasi_steady"], h_tot=h_tot(case),
                                           outlet_width=case.outlet.width,
                                           axis_eps_p=[e0, e1], axis_phi=[f0, f1])

    def exponent(hi, lo, key):
        """d log m_dot / d log key between the runs lo and hi."""
        return math.log(hi["m_dot"] / lo["m_dot"]) / math.log(hi[key] / lo[key])
    out = []
    for p_s, row in rows.items():
        b0, t, w, tw = row["base"], row["tall"], row["wide"], row["tall_wide"]
        b, b_wide = exponent(t, b0, "h_tot"), exponent(tw, w, "h_tot")
        a = exponent(w, b0, "outlet_width")
        out.append(dict(p_s=p_s, a=a, b=b, b_wide=b_wide, runs=row))
        print(f"p_s = {p_s:g} Pa: m_dot {b0['m_dot']:.1f} (H_tot {b0['h_tot']:.2f} m, W 8 mm), "
              f"{t['m_dot']:.1f} (H_tot {t['h_tot']:.2f} m), {w['m_dot']:.1f} (W 16 mm), "
              f"{tw['m_dot']:.1f} (H_tot {tw['h_tot']:.2f} m, W 16 mm): a = {a:.2f}, b = "
              f"{b:.2f} at W 8 mm and {b_wide:.2f} at W 16 mm (Beverloo 1.5, 0); on the axis "
              f"at the end, base "
              f"eps_p {b0['axis_eps_p'][0]:.3f}-{b0['axis_eps_p'][1]:.3f}, phi "
              f"{b0['axis_phi'][0]:.0f}-{b0['axis_phi'][1]:.0f} Pa; tall eps_p "
              f"{t['axis_eps_p'][0]:.3f}-{t['axis_eps_p'][1]:.3f}, phi "
              f"{t['axis_phi'][0]:.0f}-{t['axis_phi'][1]:.0f} Pa", flush=True)
    print(json.dumps({"benchmark": "discharge_law_stiffness", "end": args.end,
                      "window": args.window, "set": args.sets, "rows": out}))


if __name__ == "__main__":
    main()
