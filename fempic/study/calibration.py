"""Calibration: set the outlet's control parameter so that the simulated m_dot matches a measured
one.

This is what a CPFD user does first, and what the paper (Table 2, Table 4) warns is not enough:
the rig's L-valve aeration was "matched to the experiment" so that the simulated apparent mass
flux m_dot equals the measured one.  fempic's outlet is an orifice (fempic.particles.outlet) whose width
`outlet.width` plays the valve's part, so calibrating a case means solving

    m_dot(x) = m_target        (x: the control key, outlet.width by default)

for x, each evaluation one simulation.  m_dot(x) is expensive and carries the run's statistical
error (summary.json's mass_flux_err), so the root-find is `secant_log`: a secant on
log x (m_dot of a slot orifice grows like a power of its width: W^1 in fempic, whose frictionless
bed drains like a liquid, tests/test_discharge_law.py; Beverloo's (W - k d)^(3/2) for real
beads; so the secant on log x is nearly Newton's), the second point from m_dot ~ W, kept inside
the bracket once there is one, at most `max_evals` runs, stopping at |m_dot / m_target - 1| <=
tol.

Runs already in the output directory are reused when their case file is the same (so a
calibration that was interrupted, or one extended with more evaluations, does not repeat
work): `fempic.study.runner.runner(reuse=True)`.

Outputs: DIR/calibration.json (every evaluation, the best x, converged or not),
DIR/calibration.csv, DIR/calibration.png (m_dot against x with the target), one directory per run.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

from fempic.case import Case, CaseError, apply_overrides, check_study_keys, get_value
from fempic.errors import RunFailed
from fempic.study.runner import attempt, label, runner, write_csv
from fempic.study.sweep import measured_m_dot

__all__ = ["calibrate", "calibrate_cmd", "plot_calibration", "secant_log"]


def calibrate(case: Case, target: float, param: str = "outlet.width", x0: float | None = None,
              x1: float | None = None, tol: float = 0.02, max_evals: int = 4,
              bounds: tuple[float, float] | None = None, out="results/calibrate", comm=None,
              log: Callable[[str], None] = print, run=None) -> dict:
    """Root-find `param` so that the case's m_dot equals `target` (kg/(m^2 s)) within `tol`.

    x0 defaults to the case's value of `param`; x1 (optional) is the second point, otherwise
    x0 (m_dot_target / m_dot(x0)), the proportional guess (fempic's orifice discharges like a
    liquid, m_dot ~ W, tests/test_discharge_law.py), kept within a factor 3 of x0.  bounds
    (lo, hi) default to (x0 / 10, x0 * 10).
    run(case, run_dir) -> fempic.study.runner.run_summary dict defaults to runner(comm,
    reuse=True).  Returns {param, target, tol, x, m_dot, converged, evals: [{x, m_dot, ...}]}.
    """
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    if not (isinstance(target, (int, float)) and target > 0):
        raise CaseError(f"--target = {target!r}: a measured mass flux > 0 kg/(m^2 s) is needed")
    if not (0 < tol < 1):
        raise CaseError(f"--tol = {tol!r}: allowed 0 < tol < 1 (relative)")
    if not (isinstance(max_evals, int) and max_evals >= 1):
        raise CaseError(f"--max-evals = {max_evals!r}: allowed an integer >= 1")
    current = get_value(case, param)     # CaseError if the key does not exist
    check_study_keys(case, [param], "--param")
    x0 = float(current if x0 is None else x0)
    if not x0 > 0:
        raise CaseError(f"{param} = {x0!r}: calibration searches log({param}); allowed > 0")
    lo, hi = bounds if bounds is not None else (x0 / 10.0, x0 * 10.0)
    if not (0 < lo <= x0 <= hi) or (x1 is not None and not lo <= x1 <= hi):
        raise CaseError(f"--bounds {lo:g},{hi:g}: need 0 < lo <= x0 = {x0:g} (and x1) <= hi")
    out = Path(out)
    run = runner(comm, reuse=True) if run is None else run
    results = {}

    def f(x):
        c = apply_overrides(case, {param: float(x)})   # CaseError for a value out of range
        r = attempt(c, out / label(param, float(x)), run, log)
        results[float(x)] = r
        log(f"  {param} = {x:.6g}: m_dot = {r['m_dot']:.4g} +- {r['m_dot_err']:.2g} "
            f"kg/(m^2 s) ({r['m_dot'] / target - 1:+.1%} vs {target:g}), k = {r['k']:.3f}")
        return r["m_dot"] / target - 1.0

    log(f"calibrating {param} to m_dot = {target:g} kg/(m^2 s) within {tol:.0%} "
        f"(at most {max_evals} runs, from {x0:g})")

    def proportional(x, rel):                      # m_dot(x) = target (1 + rel), m_dot ~ x
        return x * (min(max(1.0 / (1.0 + rel), 1.0 / 3.0), 3.0) if rel > -1.0 else 3.0)

    failed = {}
    try:
        root = secant_log(f, x0, x1, tol, max_evals, lo=lo, hi=hi, second=proportional)
    except RunFailed as e:                 # the search ends at the runs made, said so
        if not results:
            raise
        failed[str(e.run_dir)] = str(e)
        log(f"calibrate: a run failed twice ({e}); the search ends at the {len(results)} "
            "run(s) made")
        root = _best([(x, r["m_dot"] / target - 1.0) for x, r in results.items()], tol)
    evals = [dict(x=x, rel=v, **{k: results[x][k] for k in
                                 ("m_dot", "m_dot_err", "k", "quasi_steady", "t_start",
                                  "separation_area", "stagnant_area", "run_dir")})
             for x, v in root["evals"]]
    best = results[root["x"]]
    rep = dict(param=param, target=float(target), tol=tol, x=root["x"], m_dot=best["m_dot"],
               m_dot_err=best["m_dot_err"], k=best["k"], converged=root["converged"],
               evals=evals, failed_runs=failed)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "calibration.json").write_text(json.dumps(rep, indent=1, allow_nan=True))
        write_csv(out / "calibration.csv", evals)
        plot_calibration(rep, out / "calibration.png")
    return rep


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


def plot_calibration(rep, path):
    """m_dot (with its error bar) against the control parameter, the target as a line."""
    from fempic.observe.plots import _figure, _save
    fig, ax = _figure(6.0, 4.0)
    ev = sorted(rep["evals"], key=lambda e: e["x"])
    ax.errorbar([e["x"] for e in ev], [e["m_dot"] for e in ev],
                yerr=[e["m_dot_err"] for e in ev], fmt="o-", color="C0", capsize=3,
                label="simulated")
    ax.axhline(rep["target"], color="k", ls="--", label=f"target {rep['target']:g}")
    ax.axvline(rep["x"], color="C3", ls=":", label=f"best {rep['param']} = {rep['x']:.4g}")
    ax.set(xlabel=rep["param"], ylabel=r"$\dot m$ (kg/(m$^2$ s))",
           title="Calibration of the outlet to the measured mass flux")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


def calibrate_cmd(args) -> int:
    """`fempic calibrate CASE.toml (--target M | --measured DATA.csv) [--param KEY] ...`."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    target = args.target
    if target is None:
        target = measured_m_dot(args)
        if target is None:
            raise CaseError("calibrate: give --target M, or --measured DATA.csv whose header "
                            "has '# mass_flux = M'")
    rep = calibrate(args.case, target, args.param, args.x0, args.x1, args.tol, args.max_evals,
                    args.bounds, args.out, comm, log=print if comm.rank == 0 else (lambda s: None))
    if comm.rank == 0:
        state = "converged" if rep["converged"] else f"NOT within {rep['tol']:.0%}"
        print(f"{rep['param']} = {rep['x']:.6g}: m_dot = {rep['m_dot']:.4g} +- "
              f"{rep['m_dot_err']:.2g} (target {rep['target']:g}, {state}, "
              f"{len(rep['evals'])} runs)")
        print(f"wrote {Path(args.out) / 'calibration.json'}, calibration.csv, calibration.png")
    return 0 if rep["converged"] else 1
