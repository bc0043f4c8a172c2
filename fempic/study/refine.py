"""The candidates' runs beyond the screening (steps 3 and 4 of fempic.study.diagnosis).

`mirror_probes` makes the second probe of a candidate on the other side of the case value;
`refine_candidate` runs a solver candidate at the minimum of chi^2 of the piecewise-linear
model through its runs until the minimum is bracketed (`unresolved_side`: the run beyond a
minimum that the runs' noise does not bound on one side).  Each updates or returns the
candidate's record: value, u, chi2, model (fit.Model at the minimum), evals [(u, Model)],
dirs {u: run directory}, runs, refined.  Nothing here decides: the decision is
fempic.study.diagnosis's.
"""
from __future__ import annotations

import math

import numpy as np

from fempic.case import CaseError
from fempic.errors import RunFailed
from fempic.study.effects import EFFECTS, apply_effects
from fempic.study.fit import Model, interp_model, model_minimum, profiles_of, sample

__all__ = ["ensemble_profiles", "mirror_probes", "refine_candidate", "unresolved_side",
           "RESOLVE_Z"]

RESOLVE_Z = 2.0                 # a run's chi^2 this many chi2_sd above a minimum resolves it


def ensemble_profiles(run_dir, members):
    """The profiles of the seed ensemble of `members` runs of run_dir (the run itself for one:
    fempic.study.runner.ensemble_dir)."""
    from fempic.study import runner as runs
    return profiles_of(runs.ensemble_dir(run_dir, members))


def mirror_probes(results, cands, probes, case, pts, metric, runs_dir, batch_run, log,
                  failed, camera, chi2_0, level, members=1, select="far"):
    """The second probe, on the other side: a run mirrored about the case value,
    u0 - (u1 - u0) (u1 the probe; within the range and a valid case), after which the
    candidate is scored on the piecewise-linear model through its runs.  Who gets one:
    select "far" (step 3): a candidate whose straight-line fit lands on the other side of the
    case value from its probe (the probe stepped away from the truth), and whose fit there
    would be a cause (chi^2 gain above `level`, the decision's); "one_sided" (after step 4,
    when no candidate fits): every candidate whose runs all lie on one side of the case
    value.  The mirrored runs of a case are the same for every data set, so a shared runs
    directory makes them once.  Returns the names that got one."""
    from fempic.study import runner as runs
    jobs, who = [], []
    for n, q0 in cands.items():
        r, e = results[n], EFFECTS[n]
        lo_u, hi_u = e.u_bounds()
        u0, u1 = float(e.to_u(q0)), float(e.to_u(probes[n]))
        um = float(np.clip(2 * u0 - u1, lo_u, hi_u))
        if abs(um - u0) < 1e-9 * (hi_u - lo_u):
            continue                    # the case value is at the edge of the range
        if select == "far" and (not r["far"] or chi2_0 - r["chi2"] <= level):
            continue
        us = [ue for ue, _ in r["evals"]]
        if select == "one_sided" and not (min(us) >= u0 - 1e-12 or max(us) <= u0 + 1e-12):
            continue
        q = e.from_u(um)
        try:
            jobs.append((apply_effects(case, {n: q}), runs_dir / f"{n}={q:.6g}"))
        except CaseError as err:
            failed[f"{n}={q:.6g}"] = f"not a valid case: {err}"
            continue
        who.append((n, um))
    if not jobs:
        return []
    log("diagnose: far-side probes for " + ", ".join(n for n, _ in who))
    sums = runs.run_ensembles(jobs, members, log=log, run=batch_run, tolerate=True, reuse=True)
    for (n, um), (_, d), summ in zip(who, jobs, sums):
        if "failed" in summ:
            failed[d.name] = summ["failed"]
            continue
        r, e = results[n], EFFECTS[n]
        r["evals"] = sorted(r["evals"] + [(um, Model(sample(ensemble_profiles(d, members), pts, camera),
                                                     summ["m_dot"]))], key=lambda t: t[0])
        r["dirs"][um] = d
        u, c2 = model_minimum(r["evals"], metric, *e.u_bounds())
        r.update(value=e.from_u(u), u=u, chi2=c2, model=interp_model(r["evals"], u),
                 runs=r["runs"] + 1)
    return [n for n, _ in who]


def unresolved_side(evals, metric, u, c, tol):
    """The run to make when the minimum u (chi^2 c) of the model through the runs `evals` is
    not resolved on one side: no run on that side has a chi^2 above c by more than
    RESOLVE_Z of its own run noise (chi2_sd), while a run on the other side has.  The runs
    there could have swapped with the one at the minimum by chance, so the minimum may lie
    further out: the run mirrored about u from the nearest resolved run on the other side (at
    least tol beyond the outermost run).  None when both sides are resolved, or neither is."""
    above = {ue: metric.chi2(m) - c > RESOLVE_Z * metric.chi2_sd(m) for ue, m in evals}
    side = {s: sorted((ue for ue in above if (ue - u) * s > 0), key=lambda ue: abs(ue - u))
            for s in (-1, 1)}
    res = {s: next((ue for ue in side[s] if above[ue]), None) for s in (-1, 1)}
    for s in (-1, 1):
        if res[s] is None and res[-s] is not None:
            out = max([abs(ue - u) for ue in side[s]], default=0.0) + tol
            return u + s * max(abs(res[-s] - u), out)
    return None


def refine_candidate(n, res, case, pts, metric, runs_dir, run, max_runs, log, failed,
                     camera=None, members=1, poor=math.inf):
    """Step 4 for one solver candidate: runs at the piecewise-linear model's minimum.  A run
    that fails twice ends the refinement at the runs made (noted in `failed`).  A minimum at a
    run that is not a fit (chi^2 above `poor`), and that the runs' noise does not bound on one
    side, gets the run beyond it there (`unresolved_side`)."""
    from fempic.study import runner as runs
    e = EFFECTS[n]
    lo_u, hi_u = e.u_bounds()
    evals = list(res["evals"])
    dirs = dict(res.get("dirs", {}))
    n_runs = res["runs"]
    tol = 0.03 * (hi_u - lo_u)
    for _ in range(max_runs):
        u, c_min = model_minimum(evals, metric, lo_u, hi_u)
        us = [ue for ue, _ in evals]
        k = int(np.argmin([abs(u - ue) for ue in us]))
        if abs(u - us[k]) < tol:
            # the minimum at a run: done if runs bracket it; at the outermost run the model
            # beyond is the last interval's extrapolation, so the run half that interval
            # further out brackets it; where that is no fit and the runs' noise leaves one
            # side unbounded, the run beyond it there (the further of the two)
            nxt = []
            if k == 0 and len(us) > 1 and us[0] - lo_u > tol:
                nxt.append(max(lo_u, us[0] - 0.5 * (us[1] - us[0])))
            elif k == len(us) - 1 and len(us) > 1 and hi_u - us[-1] > tol:
                nxt.append(min(hi_u, us[-1] + 0.5 * (us[-1] - us[-2])))
            beyond = unresolved_side(evals, metric, u, c_min, tol) if c_min > poor else None
            if beyond is not None:
                nxt.append(float(np.clip(beyond, lo_u, hi_u)))
            if not nxt:
                break
            u = max(nxt, key=lambda un: min(abs(un - ue) for ue in us))
            if min(abs(u - ue) for ue in us) < tol:
                break
        q = e.from_u(u)
        try:
            c = apply_effects(case, {n: q})
        except CaseError as err:        # the minimum lies where the case is not valid
            log(f"diagnose: refining {n} stopped, {n} = {q:.6g} is not a valid case")
            failed[f"{n}={q:.6g}"] = f"not a valid case: {err}"
            break
        d = runs_dir / f"{n}={q:.6g}"
        log(f"diagnose: refining {n} at {q:.6g}")
        try:
            summ = runs.attempt(c, d, run, log)
        except RunFailed as err:
            log(f"diagnose: refining {n} stopped, the run at {q:.6g} failed twice")
            failed[f"{n}={q:.6g}"] = str(err)
            break
        evals = sorted(evals + [(u, Model(sample(ensemble_profiles(d, members), pts, camera),
                                          summ["m_dot"]))], key=lambda t: t[0])
        dirs[u] = d
        n_runs += 1
    # the candidate's figures are those of the model through its runs at its minimum, not of
    # its best run: the least chi^2 of several noisy runs is biased low, and the refinement
    # stops within 3 % of the range of a run, which the model's minimum is not held to
    u_m, c_m = model_minimum(evals, metric, lo_u, hi_u)
    return dict(value=e.from_u(u_m), chi2=c_m, model=interp_model(evals, u_m),
                evals=evals, u=u_m, refined=True, runs=n_runs, dirs=dirs)
