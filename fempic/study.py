"""Parameter studies: `fempic sweep` and `fempic sensitivity` (the paper's Figs 7-10).

sweep        one run per value of one case key; DIR/sweep.csv (value, m_dot, k, zones, ...),
             DIR/<key>=<value>/ (each run's summary.json, profiles.csv, plots), DIR/sweep.png
             (fempic.plots.plot_sweep: profiles per value, k and m_dot against the value).
sensitivity  for each parameter q the runs at q (1 + rel) and q (1 - rel) against the base case:
             S_v = sqrt(mean_i sigma_vi^2) / |sigma_q|  (eq. 11, sigma_vi the relative change of
             the time-averaged vertical velocity in lateral bin i of the profile through the
             obstacle's centre) and S_m = sigma_mdot / sigma_q (eq. 12).  The statistical noise is
             measured, not assumed: the base case is run a second time with another seed
             (particles.seed + 1); the S_v and S_m that this pure re-seed gives for the same
             sigma_q are the noise floors, and a sensitivity not above its floor is flagged
             ``below_noise``.  DIR/sensitivity.json and DIR/sensitivity.png (bars like Fig. 10).

How the runs are executed (`run_many`): serially launched (one MPI process), the runs go to
min(os.cpu_count(), n) worker processes at a time, each a fresh `python` process with its own
MPI singleton (MPI.COMM_WORLD of size 1, so MPI is never forked); under `mpirun -n N` they run
one after the other in this process on all N ranks.

The pure pieces (run_summary, sweep_rows, sensitivity_entry, noise_floor, flag_below_noise,
secant_log) take plain numbers and dicts so they are tested without running anything.
"""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from fempic import observables as obs
from fempic.case import Case, CaseError, apply_overrides, case_to_toml, get_value

#: columns of sweep.csv after `value`
SWEEP_COLUMNS = ("m_dot", "m_dot_err", "k", "v_peak", "v_far", "stagnant_area",
                 "stagnant_height", "cap_v_frac", "slip_width", "separation_area",
                 "separation_length",
                 "quasi_steady", "t_start", "lost_kg", "parcels", "wall_time_s", "run_dir")


# ----------------------------------------------------------------------------------------------
# One run
# ----------------------------------------------------------------------------------------------

def _mid_line(case: Case) -> float:
    """The profile line nearest the obstacle's centre (the line k and S_v are measured on)."""
    return float(min(case.observe.lines_y, key=lambda y: abs(y - case.obstacle.center_y)))


def read_profile(run_dir, y) -> tuple[np.ndarray, np.ndarray]:
    """(x, vy) of line y from a run directory's profiles.csv."""
    from fempic.measured import read_measured
    data = read_measured(Path(run_dir) / "profiles.csv")
    sel = np.abs(data.y - y) < 1e-9
    if not sel.any():
        raise ValueError(f"{run_dir}/profiles.csv: no line at y = {y} m "
                         f"(lines {sorted(set(np.round(data.y, 9)))})")
    order = np.argsort(data.x[sel])
    return data.x[sel][order], data.vy[sel][order]


def run_summary(summary: Mapping[str, Any], profile=None, run_dir=None) -> dict:
    """The figures a study needs from one run's summary dict (summary.json of fempic.run).

    Returns {m_dot, m_dot_err, k, v_peak, v_far, stagnant_area, stagnant_height, cap_v_frac
    (the cap's slowest rim cell / v_far), slip_width,
    separation_area, separation_length, quasi_steady, t_start, lost_kg, parcels, wall_time_s,
    run_dir, profile_x, profile_vy}; a missing zone gives NaN.
    """
    kd = summary.get("k_detail") or {}
    z = summary.get("zones") or {}
    st, sl, se = (z.get(n) or {} for n in ("stagnant", "slip_shear", "separation"))
    qs = summary.get("quasi_steady") or {}
    nan = float("nan")
    num = lambda v: nan if v is None else float(v)                   # noqa: E731
    x, vy = profile if profile is not None else ([], [])
    return dict(
        m_dot=num(summary.get("mass_flux")), m_dot_err=num(summary.get("mass_flux_err")),
        k=num(summary.get("k")), v_peak=num(kd.get("v_peak")), v_far=num(kd.get("v_far")),
        stagnant_area=num(st.get("area")), stagnant_height=num(st.get("height")),
        cap_v_frac=num(st.get("v_min_frac")), slip_width=num(sl.get("width")),
        separation_area=num(se.get("area")),
        separation_length=num(se.get("length")), quasi_steady=bool(qs.get("reached", False)),
        t_start=num(qs.get("t_start_used")),
        lost_kg=num((summary.get("mass_balance") or {}).get("lost")),
        parcels=int(summary.get("parcels", 0) or 0), wall_time_s=num(summary.get("wall_time_s")),
        run_dir=None if run_dir is None else str(run_dir),
        profile_x=[float(a) for a in x], profile_vy=[float(a) for a in vy])


def run_one(case: Case, run_dir, comm=None, progress=False) -> dict:
    """Run `case` in this process (fempic.run.run_case, no XDMF fields) -> run_summary(...);
    the run directory keeps the record `cached` reads: case.toml and study_run.json."""
    from mpi4py import MPI
    from fempic.run import run_case
    comm = MPI.COMM_WORLD if comm is None else comm
    summary = run_case(case, run_dir, comm=comm, progress=progress, write_fields=False)
    out = None
    if comm.rank == 0:
        out = run_summary(summary, read_profile(run_dir, _mid_line(case)), run_dir)
        Path(run_dir, "case.toml").write_text(case_to_toml(case))
        Path(run_dir, "study_run.json").write_text(json.dumps(out, allow_nan=True))
    return comm.bcast(out, root=0)


def _run_file(toml_path, run_dir):
    """Worker-process entry: run the case file `toml_path` into run_dir (MPI singleton)."""
    from fempic.case import load_case
    run_one(load_case(toml_path), run_dir)


def _run_subprocess(case: Case, run_dir: Path) -> dict:
    run_dir.mkdir(parents=True, exist_ok=True)
    toml = run_dir / "case.toml"
    toml.write_text(case_to_toml(case))
    log = run_dir / "run.log"
    code = ("import sys; from fempic.study import _run_file; _run_file(sys.argv[1], sys.argv[2])")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("OMPI_COMM_WORLD", "PMIX_", "OMPI_MCA_ess"))}
    with open(log, "w") as f:
        rc = subprocess.run([sys.executable, "-c", code, str(toml), str(run_dir)], stdout=f,
                            stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        tail = log.read_text(errors="replace").splitlines()[-15:]
        raise RuntimeError(f"run in {run_dir} failed (exit {rc}); end of {log}:\n"
                           + "\n".join(tail))
    return json.loads((run_dir / "study_run.json").read_text())


def workers_for(n_runs: int, comm_size: int = 1) -> int:
    """Parallel runs: min(cpu count, n) serially launched (env FEMPIC_WORKERS caps it), 1 under
    mpirun (the runs then use all ranks one after the other)."""
    if comm_size > 1 or n_runs <= 1:
        return 1
    cap = int(os.environ.get("FEMPIC_WORKERS", "0") or 0) or (os.cpu_count() or 1)
    return max(1, min(cap, n_runs))


def run_many(jobs: Sequence[tuple[Case, Path]], comm=None, log: Callable[[str], None] = print
             ) -> list[dict]:
    """Run each (case, run_dir); results in the order given (see the module docstring)."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    n = workers_for(len(jobs), comm.size)
    if n == 1:              # under mpirun, or a single run / core: here, one after the other
        out = []
        for case, d in jobs:
            if comm.rank == 0:
                log(f"run {d} on {comm.size} rank(s)")
            out.append(run_one(case, d, comm))
        return out
    log(f"{len(jobs)} runs, {n} at a time (worker processes)")

    def one(job):
        res = _run_subprocess(job[0], Path(job[1]))
        log(f"  done {job[1]}: m_dot = {res['m_dot']:.4g} kg/(m^2 s), k = {res['k']:.3g}")
        return res
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(one, jobs))


def cached(case: Case, run_dir) -> dict | None:
    """The run_summary of an earlier run in run_dir of exactly this case (its case.toml is
    case_to_toml(case) and study_run.json exists), else None."""
    d = Path(run_dir)
    try:
        same = (d / "case.toml").read_text() == case_to_toml(case)
        return json.loads((d / "study_run.json").read_text()) if same else None
    except (OSError, ValueError):
        return None


def runner(comm=None, reuse=False) -> Callable[[Case, Path], dict]:
    """run(case, run_dir) -> run_summary: in a worker process when launched serially (so several
    can run at once from threads), here on all ranks under mpirun.  reuse=True returns an
    earlier run of the same case in the same directory (`cached`) instead of running it."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm

    def run(case, d):
        d = Path(d)
        if reuse:
            hit = comm.bcast(cached(case, d) if comm.rank == 0 else None, root=0)
            if hit is not None:
                return hit
        return run_one(case, d, comm) if comm.size > 1 else _run_subprocess(case, d)
    return run


# ----------------------------------------------------------------------------------------------
# Sweep
# ----------------------------------------------------------------------------------------------

def _label(param: str, value) -> str:
    v = f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else value
    return f"{param.split('.')[-1]}={v}"


def sweep_cases(case: Case, param: str, values: Sequence[Any], out: Path
                ) -> list[tuple[Case, Path]]:
    """(case with param = value, run directory) per value; CaseError names a bad value."""
    if not values:
        raise CaseError(f"--values: give at least one value of {param}")
    get_value(case, param)          # CaseError if the key does not exist
    return [(apply_overrides(case, {param: v}), Path(out) / _label(param, v)) for v in values]


def sweep_rows(values: Sequence[Any], results: Sequence[Mapping]) -> list[dict]:
    """The sweep.csv rows: {value, *SWEEP_COLUMNS} per run."""
    return [dict(value=v, **{c: r.get(c) for c in SWEEP_COLUMNS}) for v, r in zip(values, results)]


def write_csv(path, rows: Sequence[Mapping]):
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    return str(path)


def sweep(case: Case, param: str, values: Sequence[Any], out, measured_m_dot=None, comm=None,
          log=print) -> list[dict]:
    """Run the sweep and write DIR/sweep.csv, DIR/sweep.json and DIR/sweep.png; return rows."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    out = Path(out)
    jobs = sweep_cases(case, param, values, out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    results = run_many(jobs, comm, log=log)
    rows = sweep_rows(values, results)
    if comm.rank == 0:
        write_csv(out / "sweep.csv", rows)
        (out / "sweep.json").write_text(json.dumps(
            dict(param=param, values=list(values), runs=results), indent=1, allow_nan=True))
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        if numeric:
            from fempic import plots
            profiles = {v: (r["profile_x"], r["profile_vy"]) for v, r in zip(values, results)}
            plots.plot_sweep(param, list(values), profiles, [r["k"] for r in results],
                             [r["m_dot"] for r in results], out / "sweep.png",
                             m_dot_measured=measured_m_dot)
    return rows


def _measured_m_dot(args):
    paths = getattr(args, "measured", None)
    if not paths:
        return None
    from fempic.measured import MeasuredDataError, read_measured
    try:
        return read_measured(paths[0]).mass_flux      # '# mass_flux = ...' of a measured CSV
    except MeasuredDataError:                          # e.g. a PIVlab export: no mass flux
        return None


def sweep_cmd(args) -> int:
    """`fempic sweep CASE.toml --param KEY --values V1,V2,... [--set ...] [--out DIR]`."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    rows = sweep(args.case, args.param, args.values, args.out, _measured_m_dot(args), comm,
                 log=print if comm.rank == 0 else (lambda s: None))
    if comm.rank == 0:
        print(f"{args.param:>16} {'m_dot':>10} {'k':>7} {'stag. area':>11} {'sep. area':>10}")
        for r in rows:
            print(f"{r['value']!s:>16} {r['m_dot']:10.4g} {r['k']:7.3f} "
                  f"{r['stagnant_area']:11.3g} {r['separation_area']:10.3g}")
        print(f"wrote {Path(args.out) / 'sweep.csv'} and sweep.png")
    return 0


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
    results = run_many([(c, d) for _, _, c, d in jobs], comm, log=log)
    base, reseed = results[0], results[1]
    noise = noise_floor(base, reseed, rel)
    entries = []
    for p in params:
        runs = {sq: r for (name, sq, _, _), r in zip(jobs, results) if name == p}
        e = sensitivity_entry(p, float(get_value(case, p)), base, runs, noise)
        e["skipped"] = skipped.get(p, [])
        entries.append(e)
    report = dict(rel=rel, line_y=_mid_line(case), noise=noise, parameters=entries,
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


# ----------------------------------------------------------------------------------------------
# Root-finding on log p_s (Table 4)
# ----------------------------------------------------------------------------------------------

def secant_log(f: Callable[[float], float], x0: float, x1: float | None, tol: float,
               max_evals: int, lo: float, hi: float, step: float = 3.0,
               second: Callable[[float, float], float] | None = None) -> dict:
    """Find x in [lo, hi] with |f(x)| <= tol by a secant on log x through the two best points,
    kept inside the bracket once there is one (bisection when it would leave it).

    f is expensive (one simulation per call) and noisy, so the number of calls is bounded by
    max_evals; returns {x, f, converged, evals: [(x, f(x)), ...]} with the best x found.
    x1 = None: the second point is second(x0, f(x0)) if given, else x0 * step if f(x0) < 0,
    else x0 / step (f assumed increasing, as m_dot(p_s) is in the paper).
    """
    if x1 is None:
        x1 = x0
    if not (0 < lo < hi and lo <= x0 <= hi and lo <= x1 <= hi and step > 1):
        raise ValueError(f"need 0 < lo <= x0, x1 <= hi, got lo={lo}, x0={x0}, x1={x1}, hi={hi}")
    evals = []

    def call(x):
        v = float(f(x))
        evals.append((float(x), v))
        return v

    fa = call(x0)
    if abs(fa) <= tol or max_evals <= 1:
        return _best(evals, tol)
    if x1 == x0:
        guess = second(x0, fa) if second is not None else (x0 * step if fa < 0 else x0 / step)
        x1 = min(max(guess, lo), hi)
    b, fb = math.log(x1), call(x1)
    while len(evals) < max_evals and abs(fb) > tol:
        pts = sorted(((math.log(x), v) for x, v in evals), key=lambda e: abs(e[1]))
        (u, fu), (w, fw) = pts[0], pts[1]      # the secant through the two best points ...
        if fu != fw:
            c = u - fu * (w - u) / (fw - fu)
        else:
            c = b + (math.log(hi) - b if fb < 0 else math.log(lo) - b) / 2
        neg = [e for e in pts if e[1] < 0]
        pos = [e for e in pts if e[1] > 0]
        if neg and pos:                        # ... kept inside the bracket (else bisect it),
            # so false position cannot stall on a far end point
            u = max(neg, key=lambda e: e[1])[0]
            w = min(pos, key=lambda e: e[1])[0]
            if not min(u, w) < c < max(u, w):
                c = 0.5 * (u + w)
        c = min(max(c, math.log(lo)), math.log(hi))
        if any(abs(c - math.log(x)) < 1e-6 for x, _ in evals):
            break                              # clamped to a bound already tried: give up
        b = c
        fb = call(math.exp(c))
    return _best(evals, tol)


def _best(evals, tol):
    x, v = min(evals, key=lambda e: abs(e[1]))
    return dict(x=x, f=v, converged=bool(abs(v) <= tol), evals=evals)


# ----------------------------------------------------------------------------------------------
# Demo helpers (demos/*.py)
# ----------------------------------------------------------------------------------------------

#: The paper's numbers quoted by the demos (/work/shared/reference/paper.md)
PAPER = dict(
    table2={1: ("20 mm cylinder", 261, 266), 2: ("20 mm cylinder", 309, 305),
            3: ("20 mm cylinder", 182, 175), 4: ("19 mm plate", 273, 275)},
    fig5={"20 mm cylinder": (150, 96), "5 mm cylinder": (138,), "plate": (183,), "cube": (150,)},
    table4=[("standard", 0.60, 100, 266, None), (1, 0.60, 8, 269, 0.279),
            (2, 0.62, 5, 265, 0.398), (3, 0.64, 3, 269, 0.456)],
)


def demo_parser(name: str, doc: str):
    """The demos' common options: --full, --out, --set K=V, --end T (simulated s)."""
    import argparse
    ap = argparse.ArgumentParser(prog=f"demos/{name}.py", description=doc.splitlines()[0])
    ap.add_argument("--full", action="store_true",
                    help="the paper's scale (demos/cases/cylinder.toml): hours, not minutes")
    ap.add_argument("--out", type=Path, default=Path("results") / name, metavar="DIR",
                    help=f"output directory (default results/{name})")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                    help="override a case key, e.g. --set stress.p_s=8 (repeatable; applied "
                         "after the demo's own settings)")
    ap.add_argument("--end", type=float, default=None, metavar="T",
                    help="simulated time, s (shortcut for --set time.end=T)")
    return ap


def demo_case(args, reduced: Sequence[str] = (), full: Sequence[str] = ()) -> Case:
    """The demo's case: cylinder_small.toml + `reduced` (or cylinder.toml + `full` with --full),
    then the user's --set overrides and --end."""
    from fempic.case import load_case
    cases = Path(__file__).resolve().parents[1] / "demos" / "cases"
    path = cases / ("cylinder.toml" if args.full else "cylinder_small.toml")
    overrides = list(full if args.full else reduced) + list(args.overrides)
    if args.end is not None:
        overrides.append(f"time.end={args.end}")
    return load_case(path, overrides)


def format_summary(summary: Mapping, out=None) -> str:
    """The key results of one run as text (m_dot, k, zones, quasi-steady state, mass balance)."""
    mb, z, qs = summary["mass_balance"], summary.get("zones") or {}, summary["quasi_steady"]
    err = summary.get("mass_flux_err")
    lines = [f"m_dot = {summary['mass_flux']:.4g}"
             + (f" +- {err:.2g}" if err is not None and np.isfinite(err) else "")
             + " kg/(m^2 s)   (sampled over t = "
             f"{summary['sampling_window'][0]:.3g} .. {summary['sampling_window'][1]:.3g} s)",
             f"k = v_peak / v_far = {summary['k']:.3f}   (v_peak "
             f"{summary['k_detail']['v_peak']:.3g} m/s, v_far {summary['k_detail']['v_far']:.3g}"
             " m/s)",
             f"quasi-steady: {'reached at t = %.3g s' % qs['t_start'] if qs.get('reached') else 'NOT reached (window = the last sample_window)'}"]
    if z.get("stagnant") is not None:
        s, sl, se = z["stagnant"], z["slip_shear"], z["separation"]
        lines += [f"stagnant zone above: area {s['area'] * 1e6:.3g} mm^2, height "
                  f"{s['height'] * 1e3:.3g} mm (slowest cell on the obstacle's top: "
                  f"{100 * s.get('v_min_frac', float('nan')):.3g} % of v_far)",
                  f"slip-shear zone beside: width {sl['width'] * 1e3:.3g} mm",
                  f"separation zone below: area {se['area'] * 1e6:.3g} mm^2, length "
                  f"{se['length'] * 1e3:.3g} mm ({se['criterion']})"]
    lines.append(f"mass balance: injected {mb['injected']:.5g} kg = inside {mb['inside']:.5g} + "
                 f"exited {mb['exited']:.5g} + lost {mb['lost']:.3g} kg")
    lines.append(f"{summary['steps']} steps, {summary['cells']} cells, {summary['parcels']} "
                 f"parcels, {summary['ranks']} rank(s), {summary['wall_time_s']:.0f} s wall")
    if out is not None:
        lines.append(f"outputs in {out}/: summary.json, profiles.csv, profiles.png, field.png, "
                     "eps_p.png, m_dot.png")
    return "\n".join(lines)
