"""Parameter studies: `fempic sweep` and `fempic sensitivity` (the paper's Figs 7-10).

sweep        one run per value of one case key; DIR/sweep.csv (value, m_dot, k, zones, ...),
             DIR/<key>=<value>/ (each run's summary.json, profiles.csv, m_dot.csv), DIR/sweep.png
             (fempic.observe.plots.plot_sweep: profiles per value, k and m_dot against the value).
sensitivity  for each parameter q the runs at q (1 + rel) and q (1 - rel) against the base case:
             S_v = sqrt(mean_i sigma_vi^2) / |sigma_q|  (eq. 11, sigma_vi the relative change of
             the time-averaged vertical velocity in lateral bin i of the profile through the
             obstacle's centre) and S_m = sigma_mdot / sigma_q (eq. 12).  The statistical noise is
             measured, not assumed: the base case is run a second time with another seed
             (particles.seed + 1); the S_v and S_m that this pure re-seed gives for the same
             sigma_q are the noise floors, and a sensitivity not above its floor is flagged
             ``below_noise``.  DIR/sensitivity.json and DIR/sensitivity.png (bars like Fig. 10).

The pure pieces (sweep_rows, sensitivity_entry, noise_floor, flag_below_noise) take plain
numbers and dicts so they are tested without running anything.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fempic.case import Case, CaseError, apply_overrides, check_study_keys, get_value
from fempic.observe import observables as obs
from fempic.errors import RunFailed
from fempic.study.runner import label, mid_line, run_many, write_csv

__all__ = ["SWEEP_COLUMNS", "sweep", "sweep_cases", "sweep_rows", "sweep_cmd", "sensitivity",
           "sensitivity_cases", "sensitivity_entry", "sensitivity_cmd", "noise_floor",
           "flag_below_noise", "measured_m_dot"]

#: columns of sweep.csv after `value`
SWEEP_COLUMNS = ("m_dot", "m_dot_err", "k", "v_peak", "v_far", "stagnant_area",
                 "stagnant_height", "cap_v_frac", "slip_width", "separation_area",
                 "separation_length",
                 "quasi_steady", "t_start", "lost_kg", "parcels", "wall_time_s", "run_dir")


def sweep_cases(case: Case, param: str, values: Sequence[Any], out: Path
                ) -> list[tuple[Case, Path]]:
    """(case with param = value, run directory) per value; CaseError names a bad value."""
    if not values:
        raise CaseError(f"--values: give at least one value of {param}")
    get_value(case, param)          # CaseError if the key does not exist
    check_study_keys(case, [param], "--param")
    return [(apply_overrides(case, {param: v}), Path(out) / label(param, v)) for v in values]


def sweep_rows(values: Sequence[Any], results: Sequence[Mapping]) -> list[dict]:
    """The sweep.csv rows: {value, *SWEEP_COLUMNS, failed} per run; a run that failed twice
    has NaN figures and its reason in ``failed`` (empty for the others)."""
    nan = float("nan")
    return [dict(value=v, **{c: r.get(c, r.get("run_dir") if c == "run_dir" else nan)
                             for c in SWEEP_COLUMNS}, failed=r.get("failed", ""))
            for v, r in zip(values, results)]


def sweep(case: Case, param: str, values: Sequence[Any], out, measured_m_dot=None, comm=None,
          log=print) -> list[dict]:
    """Run the sweep and write DIR/sweep.csv, DIR/sweep.json and DIR/sweep.png; return rows."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    out = Path(out)
    jobs = sweep_cases(case, param, values, out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    results = run_many(jobs, comm, log=log, tolerate=True)
    rows = sweep_rows(values, results)
    if comm.rank == 0:
        write_csv(out / "sweep.csv", rows)
        (out / "sweep.json").write_text(json.dumps(
            dict(param=param, values=list(values), runs=results), indent=1, allow_nan=True))
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        good = [(v, r) for v, r in zip(values, results) if "failed" not in r]
        if numeric and good:
            from fempic.observe import plots
            profiles = {v: (r["profile_x"], r["profile_vy"]) for v, r in good}
            plots.plot_sweep(param, [v for v, _ in good], profiles, [r["k"] for _, r in good],
                             [r["m_dot"] for _, r in good], out / "sweep.png",
                             m_dot_measured=measured_m_dot)
    return rows


def measured_m_dot(args):
    """The mass flux of the command's measured data ('# mass_flux = ...' of a CSV), or None
    (none given, or a PIVlab export, which has no mass flux)."""
    data = getattr(args, "measured_data", None)
    return None if data is None else data.mass_flux


def sweep_cmd(args) -> int:
    """`fempic sweep CASE.toml --param KEY --values V1,V2,... [--set ...] [--out DIR]`."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    rows = sweep(args.case, args.param, args.values, args.out, measured_m_dot(args), comm,
                 log=print if comm.rank == 0 else (lambda s: None))
    if comm.rank == 0:
        print(f"{args.param:>16} {'m_dot':>10} {'k':>7} {'stag. area':>11} {'sep. area':>10}")
        for r in rows:
            print(f"{r['value']!s:>16} {r['m_dot']:10.4g} {r['k']:7.3f} "
                  f"{r['stagnant_area']:11.3g} {r['separation_area']:10.3g}"
                  + ("   failed twice" if r["failed"] else ""))
        print(f"wrote {Path(args.out) / 'sweep.csv'} and sweep.png")
    return 0 if not any(r["failed"] for r in rows) else 1


# ----------------------------------------------------------------------------------------------
# Sensitivity
# ----------------------------------------------------------------------------------------------

def noise_floor(base: Mapping, reseed: Mapping, rel: float, floor=0.05) -> dict:
    """The sensitivities a pure re-seed of the base case gives for sigma_q = rel.

    S_v_noise = Delta(profile_reseed, profile_base) / rel (eq. 11 with the re-seeded run as the
    "perturbed" one), S_m_noise = |m_reseed - m_base| / m_base / rel.  A single pair of seeds
    estimates the noise of one S from one pair of runs, which is exactly how each S is measured
    (two runs, each with its own noise), so the floors compare like with like.
    """
    sv = obs.S_v(base["profile_vy"], reseed["profile_vy"], rel, floor)
    sm = obs.S_m(base["m_dot"], reseed["m_dot"], rel)
    return dict(S_v_noise=sv["S_v"], S_m_noise=abs(sm["S_m"]), delta_seeds=sv["delta"],
                m_dot_base=base["m_dot"], m_dot_reseed=reseed["m_dot"], rel=float(rel))


def flag_below_noise(value: float, noise: float, factor: float = 1.0) -> bool:
    """True when |value| <= factor * noise (NaN counts as below the noise: not resolved)."""
    if not (np.isfinite(value) and np.isfinite(noise)):
        return True
    return bool(abs(value) <= factor * abs(noise))


def sensitivity_entry(param: str, q0: float, base: Mapping, runs: Mapping[float, Mapping],
                      noise: Mapping, floor=0.05) -> dict:
    """S_v and S_m of one parameter from its runs {sigma_q: run_summary} (sigma_q = +-rel).

    Per side: S_v (eq. 11) and S_m (eq. 12) against the base; the parameter's S_v and S_m are
    the means over the sides that ran; below_noise flags compare them with noise_floor(...).
    """
    sides = {}
    for sq, r in sorted(runs.items()):
        sv = obs.S_v(base["profile_vy"], r["profile_vy"], sq, floor)
        sm = obs.S_m(base["m_dot"], r["m_dot"], sq)
        sides[f"{sq:+g}"] = dict(sigma_q=sq, q=q0 * (1 + sq), m_dot=r["m_dot"], k=r["k"],
                                 S_v=sv["S_v"], S_m=sm["S_m"], sigma_m=sm["sigma_m"],
                                 n_bins=sv["n_used"])
    s_v = float(np.mean([s["S_v"] for s in sides.values()])) if sides else float("nan")
    s_m = float(np.mean([s["S_m"] for s in sides.values()])) if sides else float("nan")
    return dict(param=param, q0=q0, S_v=s_v, S_m=s_m, sides=sides,
                S_v_below_noise=flag_below_noise(s_v, noise["S_v_noise"]),
                S_m_below_noise=flag_below_noise(s_m, noise["S_m_noise"]))


def sensitivity_cases(case: Case, params: Sequence[str], rel: float, out: Path):
    """Jobs: the base, the re-seeded base, and q (1 +- rel) per parameter (skipped sides noted)."""
    if not 0 < rel < 1:
        raise CaseError(f"--rel = {rel}: must be in (0, 1), e.g. 0.05 for +-5 %")
    check_study_keys(case, params, "--params")
    out = Path(out)
    jobs = [("base", 0.0, case, out / "base"),
            ("reseed", 0.0, apply_overrides(case, {"particles.seed": case.particles.seed + 1}),
             out / "base_seed2")]
    skipped = {}
    for p in params:
        q0 = get_value(case, p)
        if not isinstance(q0, (int, float)) or isinstance(q0, bool):
            raise CaseError(f"--params {p} = {q0!r}: a sensitivity needs a numeric parameter")
        for sq in (+rel, -rel):
            try:
                c = apply_overrides(case, {p: q0 * (1 + sq)})
            except CaseError as e:          # e.g. r_t = 0.99 * 1.05 > 1
                skipped.setdefault(p, []).append(dict(sigma_q=sq, reason=str(e)))
                continue
            jobs.append((p, sq, c, out / f"{p.split('.')[-1]}_{'plus' if sq > 0 else 'minus'}"))
    return jobs, skipped


def sensitivity(case: Case, params: Sequence[str], rel: float, out, comm=None, log=print) -> dict:
    """Run the sensitivity study; write DIR/sensitivity.json and DIR/sensitivity.png."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    out = Path(out)
    jobs, skipped = sensitivity_cases(case, params, rel, out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    results = run_many([(c, d) for _, _, c, d in jobs], comm, log=log, tolerate=True)
    for r, (name, _, _, d) in zip(results[:2], jobs):
        if "failed" in r:
            raise RunFailed(f"sensitivity: the {name} run ({d}) failed, so no sensitivity can "
                            f"be measured: {r['failed']}", d)
    base, reseed = results[0], results[1]
    noise = noise_floor(base, reseed, rel)
    entries = []
    for (name, sq, _, _), r in zip(jobs[2:], results[2:]):
        if "failed" in r:                   # a side whose run failed twice: left out, said so
            skipped.setdefault(name, []).append(dict(sigma_q=sq, reason=r["failed"]))
    for p in params:
        runs = {sq: r for (name, sq, _, _), r in zip(jobs, results)
                if name == p and "failed" not in r}
        e = sensitivity_entry(p, float(get_value(case, p)), base, runs, noise)
        e["skipped"] = skipped.get(p, [])
        entries.append(e)
    report = dict(rel=rel, line_y=mid_line(case), noise=noise, parameters=entries,
                  base=base, reseed=reseed,
                  ranking_S_v=[e["param"] for e in sorted(entries, key=lambda e: -e["S_v"])])
    if comm.rank == 0:
        (out / "sensitivity.json").write_text(json.dumps(report, indent=1, allow_nan=True))
        plot_sensitivity(entries, noise, out / "sensitivity.png")
    return report


def sensitivity_cmd(args) -> int:
    """`fempic sensitivity CASE.toml [--params K1,...] [--rel 0.05] [--set ...] [--out DIR]`."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    rep = sensitivity(args.case, args.params, args.rel, args.out, comm,
                      log=print if comm.rank == 0 else (lambda s: None))
    if comm.rank == 0:
        n = rep["noise"]
        print(f"noise (two seeds): S_v {n['S_v_noise']:.3g}, |S_m| {n['S_m_noise']:.3g}")
        print(f"{'parameter':>18} {'S_v':>8} {'S_m':>8}")
        for e in rep["parameters"]:
            fv = " (below noise)" if e["S_v_below_noise"] else ""
            fm = " (below noise)" if e["S_m_below_noise"] else ""
            print(f"{e['param']:>18} {e['S_v']:8.3g}{fv} {e['S_m']:8.3g}{fm}")
        print(f"wrote {Path(args.out) / 'sensitivity.json'} and sensitivity.png")
    return 0


def plot_sensitivity(entries: Sequence[Mapping], noise: Mapping, path):
    """Bars of S_v and |S_m| per parameter with the two-seed noise floors (the paper's Fig. 10)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    names = [e["param"].split(".")[-1] for e in entries]
    fig = Figure(figsize=(7.5, 4.0), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    i = np.arange(len(entries))
    ax.bar(i - 0.2, [e["S_v"] for e in entries], 0.4, color="C0", label=r"$S_v$ (eq. 11)")
    ax.bar(i + 0.2, [abs(e["S_m"]) for e in entries], 0.4, color="C1",
           label=r"$|S_m|$ (eq. 12)")
    ax.axhline(noise["S_v_noise"], color="C0", ls="--", lw=1, label=r"$S_v$ noise (2 seeds)")
    ax.axhline(noise["S_m_noise"], color="C1", ls=":", lw=1, label=r"$|S_m|$ noise (2 seeds)")
    ax.set_xticks(i, names)
    ax.set(ylabel="sensitivity (-)", title=f"Sensitivity at $\\pm${noise['rel'] * 100:g} %")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(loc="best")
    fig.savefig(path, dpi=120)
    return str(path)
