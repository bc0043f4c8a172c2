r"""Simulation against measured data: synthetic measurements, the comparison, the diagnosis.

`fempic synthesize` runs a case with named effects switched on (fempic.study.effects) and samples it
as the rig's camera does (lateral profiles binned like PIV windows, fempic.observe.observables), with
relative noise: a measured-data file whose truth is known.  `fempic compare` runs a case at the
measured lines and reports how far it is from the data: Delta (eq. 13) per line and over all
points, and the relative deviation of m_dot.  `fempic diagnose` names what the simulation gets
wrong: every effect of fempic.study.effects that applies to the case is a candidate cause, each is
fitted to part of the data, ranked, and the winner's gain is measured on the part the fit did
not use.  Nothing in the time loop knows about any of this: they drive fempic.study's runs and
read fempic.observe.measured files.

The diagnosis, step by step (``diagnose``):

1. The measured points (`fit.Points`): lines closer than two correlation lengths of the
   simulated field (2 max(projection.length, mesh.size)) form one group, and every second
   group, by height from the second, is held out, so a held-out line is out of sample; the fit
   uses the others and m_dot.  With one group, m_dot is held out instead.  The gain's Delta
   counts a bin the model leaves empty where the data flow as a 100 % miss (`delta_detail`).
2. The noise (`fit.Metric`): each point has the camera's error (the data's vy_err; 0 if absent)
   and the simulation's point noise s_sim_i = s w_i: w_i the base pair's own spread of the
   bin (`fit.noise_shape`: a stagnant cap fluctuates several times more, relative to its
   speed, than the free stream), s the relative rms difference of the base run and the base
   run with another seed, over sqrt 2, in units of w; the simulation's flux level is one
   correlated mode known to s_level (the base run's batch-means error of m_dot, relative):
   C = diag(vy_err^2 + (s_sim_i v)^2) + g g', g = s_level (v, m_dot); chi^2 = r' C^-1 r.
   With a resolution check (`--resolution-check F`) the base's difference from a run with
   mesh.size / F and time.dt / F, the model's discretisation error, is a free direction.
3. Runs: the base case, its re-seed, and for each solver candidate (parameter or physics) one
   probe run at Effect.probe(q0), side by side on the cores.  A solver candidate is scored
   first on the straight line through its two runs (the linear response, fitted in closed
   form, in log q for log-scaled parameters); a measurement candidate is exact and needs no
   run: eq. (M1) applied to the base run's profiles, minimised over its parameter.
4. The `refine` best solver candidates are refined: the profile is modelled piecewise-linearly
   in q through all of the candidate's runs, chi^2 minimised on that model (grid, then
   scipy.optimize.minimize_scalar), the case run at the minimum, until the minimum lands
   within 3 % of the range of a run already made with runs on both sides of it (or
   `max_runs` runs); a minimum at the outermost run is the model's extrapolation of its last
   interval, so the next run is half that interval further out.  A refined candidate's
   value, chi^2 and Delta are those of the model at its minimum (the least chi^2 of noisy
   runs would be biased low).  A candidate whose straight-line fit lands on the far side of
   the case value from its probe, where it would be a cause, first gets a mirrored probe run;
   when after the refinement (refine > 0) no candidate fits (the least chi^2 above its 1 %
   level), every solver candidate whose runs lie on one side of the case value gets one, and
   the best of them are refined again (a response that is not monotonic can fit the shape on
   one side and the level on the other); if still none fits, the next `refine` candidates
   that have not been refined and whose screening would make them a cause are refined, and
   so on until one fits or none is left (a response not linear in q can rank the cause low
   on the straight line).
5. Decision, on chi^2 / B (B = max(1, chi^2_best / dof), the Birge ratio: the noise scaled up
   when the best fit is worse than the errors say): the best candidate is the cause if it
   lowers chi^2 below the base case's by more than chi2.isf(0.01 / N, 1) (N candidates: the
   1 % level of the best of N one-parameter fits, Bonferroni) and lowers the held-out lines'
   Delta (cross-validation; ``rejected`` names a candidate that failed only this), else the
   cause is "none";
   candidates that would pass as the cause themselves and lie within chi2.ppf(0.95, 1) =
   3.84 of the best, plus 1.645 times the chance difference their runs' own noise gives
   (`fit.chi2_noise_var`), are ``confounded_with`` it.
6. stderr of the fitted value (`fit.stderr_of`): from the local slope of the profile in q, and the
   shift one run's own noise would cause, at the base and at the cause's fitted value (its
   best run re-seeded); with the data's averaging time known, also the shift the data's own
   sampling noise would cause (the same fluctuations, averaged over their time: ``noise.
   data_noise``, K t_run / t_data in units of the model evaluation's).
7. The gain: Delta (eq. 13) of the base and of the cause's fitted model against all measured
   points, and against the held-out points only (held_out_delta_*), in diagnosis.json;
   diagnosis.md says it in words; diagnosis.png shows the profiles, candidates.png the scores.
8. Several causes (``diagnose_causes``, `--max-causes N`): the cause is set at its fitted value
   and the diagnosis runs again, the causes already set free along their measured responses
   (nuisance directions of the metric: a new cause must explain what moving them cannot, and
   they move to where the new cause leaves them), until the cause is "none" or N are set.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from mpi4py import MPI

from fempic.observe import observables as obs
from fempic.case import CaseError, apply_overrides, check_study_keys
from fempic.errors import RunFailed
from fempic.study.effects import (EFFECTS, apply_effects, camera_sample, case_value,
                                  pair_run_noise, split_effects)
from fempic.study.fit import (Metric, Model, Points, bracket, data_error, delta_detail,
                              delta_of, interp_model, linear_fit, members_for, minimise_1d,
                              model_minimum, nearest_line, noise_shape, profile_rows,
                              profiles_of, response, s_sim_pooled, sample, slope, stderr_of)
from fempic.observe.measured import write_measured
from fempic.study.refine import ensemble_profiles, mirror_probes, refine_candidate
from fempic.study.report import report_md

__all__ = ["apply_effects", "camera_sample", "compare", "diagnose", "diagnose_causes",
           "profile_rows", "report_md",
           "synthesize_cmd", "compare_cmd", "diagnose_cmd"]

def compare(rows, mass_flux, measured):
    """Deviation of simulated profile rows (and m_dot) from measured data.

    For each measured line the simulated profile at the same height is interpolated linearly at
    the measured x; Delta (eq. 13) per line and over all measured points together.
    """
    lines, sim_all, ref_all = [], [], []
    ys = sorted({r["y"] for r in rows})
    for y, cols in measured.lines():
        xs, vs = obs.select_line(rows, nearest_line(ys, y))
        ok = np.isfinite(vs)
        v_sim = np.interp(cols["x"], xs[ok], vs[ok], left=np.nan, right=np.nan)
        d = obs.delta(v_sim, cols["vy"])
        lines.append(dict(y=y, n_points=int(cols["x"].size), **d))
        sim_all.append(v_sim)
        ref_all.append(cols["vy"])
    overall = obs.delta(np.concatenate(sim_all), np.concatenate(ref_all))
    m_meas = measured.mass_flux
    m_dev = (mass_flux - m_meas) / m_meas if m_meas else None
    return dict(delta=overall["delta"], delta_detail=overall, lines=lines,
                mass_flux_sim=mass_flux, mass_flux_measured=m_meas, mass_flux_rel_dev=m_dev)


def _run(case, out=None):
    from fempic.run import run_case
    return run_case(case, out, comm=MPI.COMM_WORLD, overwrite=True)


def synthesize_cmd(args):
    """`fempic synthesize`: a run with effects, sampled like the camera, noise added.  With
    `--twin` the case is run once more with particles.seed + 1, and the pair's relative point
    noise (`pair_run_noise`: the realisation's own, which a time mean carries as a PIV mean
    carries its sampling error) goes into vy_err with the camera's noise."""
    _, camera = split_effects(args.effects)
    case = apply_effects(args.case, args.effects)
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        summary = _run(case, Path(tmp) / "run")
        if args.twin:
            _run(apply_overrides(case, {"particles.seed": case.particles.seed + 1}),
                 Path(tmp) / "twin")
        if MPI.COMM_WORLD.rank == 0:
            rows = profile_rows(Path(tmp) / "run")
            run_noise = (pair_run_noise(rows, profile_rows(Path(tmp) / "twin")) if args.twin
                         else 0.0)
            t0, t1 = summary["sampling_window"]
            cols, meta = camera_sample(rows, summary["mass_flux"], args.noise,
                                       np.random.default_rng(args.seed), camera=camera,
                                       mass_flux_err=summary["mass_flux_err"],
                                       averaging_time=t1 - t0, run_noise=run_noise)
            meta["effects"] = ",".join(f"{k}={v}" for k, v in args.effects.items()) or "none"
            write_measured(args.output, cols, meta)
    return 0


def compare_cmd(args):
    """`fempic compare`: the case run at the measured lines, then compare.json and a plot."""
    from fempic.observe import plots
    from fempic.observe.output import write_json
    meas = args.measured_data
    ys = sorted({float(y) for y, _ in meas.lines()})
    case = apply_overrides(args.case, {"observe.lines_y": ys})
    summary = _run(case, args.out)
    if MPI.COMM_WORLD.rank == 0:
        result = compare(profile_rows(args.out), summary["mass_flux"], meas)
        write_json(args.out / "compare.json", result)
        plots.plot_profiles(profile_rows(args.out), meas, args.out / "compare.png")
        print(f"Delta (eq. 13) = {result['delta']:.3f}; m_dot sim {summary['mass_flux']:.1f} vs "
              f"measured {meas.mass_flux} kg/(m^2 s); {args.out / 'compare.json'}")
    return 0


# ----------------------------------------------------------------------------------------------
# The diagnosis
# ----------------------------------------------------------------------------------------------

CAUSE_P = 0.01                  # a cause must beat chance at this level over all candidates
CONFOUND_CHI2 = 3.841           # scipy.stats.chi2.ppf(0.95, 1): indistinguishable from the best
CONFOUND_Z = 1.645              # or within this many chi2_sd (runs' chance), one-sided 95 %
MAX_MEMBERS = 8                 # the largest seed ensemble `--ensemble auto` makes of a model
MAX_WINDOW = 4                  # the longest sample window `--window auto` makes, x the case's


def cause_level(n_candidates):
    """The chi^2 gain a candidate must beat to be a cause: the 1 % level of the best of N
    one-parameter fits (Bonferroni), chi2.isf(0.01 / N, 1)."""
    from scipy.stats import chi2 as chi2_dist
    return float(chi2_dist.isf(CAUSE_P / max(1, n_candidates), 1))


def extended_case(case, w):
    """The case with a sample window w times the case's and the run longer by the part
    added: the window keeps its start, so a run of the case continues into it."""
    T = case.time.sample_window
    return apply_overrides(case, {"time.end": case.time.end + (w - 1) * T,
                                  "time.sample_window": w * T})


def _extend_jobs(jobs, w):
    """The jobs with the sample window w times longer, each in run_dir.w<w>, started from the
    checkpoint of the job's own run where there is one (fempic.run.extends: only the part
    added is run)."""
    import shutil
    from fempic.run import CHECKPOINT
    out = [(extended_case(c, w), Path(d).with_name(f"{Path(d).name}.w{w}")) for c, d in jobs]
    if MPI.COMM_WORLD.rank == 0:
        for (_, d), (_, d2) in zip(jobs, out):
            src = Path(d) / CHECKPOINT
            if src.is_dir() and not (d2 / CHECKPOINT).exists():
                d2.mkdir(parents=True, exist_ok=True)
                shutil.copytree(src, d2 / CHECKPOINT)
    MPI.COMM_WORLD.barrier()
    return out


def correlation_length(case):
    """The length over which the simulated field is correlated: the projection's filter
    length, or the mesh size if that is larger (a lumped projection: one cell)."""
    return max(float(case.projection.coeffs.get("length", 0.0) or 0.0), float(case.mesh.size))


def solver_candidates(case, names=None):
    """{name: q0} of the parameter and physics effects that apply to the case (names: a subset)."""
    out = {}
    for n, e in EFFECTS.items():
        if e.kind == "measurement" or (names is not None and n not in names):
            continue
        q0 = case_value(case, n)
        if q0 is not None:
            out[n] = q0
    return out


def _check_options(names, refine, max_runs, ensemble, max_members, window, max_window):
    """CaseError naming the option, its value and what is allowed."""
    for what, v in (("--refine", refine), ("--max-runs", max_runs)):
        if not isinstance(v, int) or v < 0:
            raise CaseError(f"{what} {v!r}: must be a whole number >= 0")
    if names is not None:
        unknown = [n for n in names if n not in EFFECTS]
        if unknown:
            raise CaseError(f"--candidates {','.join(unknown)}: unknown; allowed: "
                            f"{', '.join(EFFECTS)}")
    if not (ensemble == "auto" or (isinstance(ensemble, int) and ensemble >= 1)):
        raise CaseError(f"--ensemble {ensemble!r}: must be auto or a whole number >= 1")
    if not isinstance(max_members, int) or max_members < 1:
        raise CaseError(f"--max-members {max_members!r}: must be a whole number >= 1")
    if not (window == "auto" or (isinstance(window, int) and window >= 1)):
        raise CaseError(f"--window {window!r}: must be auto or a whole number >= 1 (a factor "
                        "on the case's time.sample_window)")
    if not isinstance(max_window, int) or max_window < 1:
        raise CaseError(f"--max-window {max_window!r}: must be a whole number >= 1")


def _base_ok(what, jobs, sums):
    """RunFailed when the base run or its re-seed (jobs[0], jobs[1]) failed."""
    for k in (0, 1):
        if "failed" in sums[k]:
            raise RunFailed(f"diagnose: the base case's {what} ({jobs[k][1]}) failed, so "
                            f"nothing can be compared: {sums[k]['failed']}", jobs[k][1])


def _s_one_run(jobs, sums, pts, camera):
    """One run's relative point noise from the base and its re-seed (fit.s_sim_pooled)."""
    one = [Model(sample(profiles_of(d), pts, camera), r["m_dot"])
           for (_, d), r in zip(jobs[:2], sums[:2])]
    return s_sim_pooled([one], pts)


def _averaging(jobs, sums, fine_job, pts, camera, window, max_window, ensemble, max_members,
               t_data, batch_run, log):
    """How every model evaluation averages (step 2): the sample window's factor, tried on the
    base pair (`window` "auto") or given, then the seed ensemble's members, from one run's
    noise against the data's error.  jobs, sums: the first batch (the base, its re-seed, the
    probes, and the finer base last when fine_job is given), run again with the window and
    as ensembles where chosen.  Returns (jobs, sums, fine_job, fine_sum, dict(s_data, s_case
    (one run's s_sim over the case's window), s_single (over the window chosen), members,
    window, asked, longest, tried))."""
    from fempic.study import runner as runs
    case = jobs[0][0]
    s_data = data_error(pts)
    s_case = s_single = _s_one_run(jobs, sums, pts, camera)
    # the model is averaged over no more time than the data were (their averaging_time, when
    # they give it): a flow still settling over the data's stretch is compared with the same
    # stretch, and its noise averaged by seed ensembles instead
    asked = members_for(s_case, s_data, max_window)     # what the noise alone asks for
    longest = max_window
    if window == "auto" and t_data is not None:
        longest = max(1, min(max_window, int(math.floor(t_data / case.time.sample_window
                                                        + 1e-9))))
    w = min(asked, longest) if window == "auto" else window
    if window == "auto" and asked > longest:
        log(f"diagnose: the data were averaged over {t_data:g} s: the sample window is at "
            f"most {longest}x the case's ({case.time.sample_window:g} s)")
    tried = None
    if w > 1 and window == "auto":
        # tried on the base and its re-seed first: a state that lasts longer than the run (a
        # flow that settles differently with another seed) is not averaged by a longer window,
        # only by an ensemble.  The window is kept if it buys more noise per run time:
        # t_run(w) s_w^2 < t_run(1) s_1^2 (a stationary noise gives s_w = s_1 / sqrt(w))
        pair = _extend_jobs(jobs[:2], w)
        pair_sums = runs.run_many(pair, log=log, run=batch_run, tolerate=True, reuse=True)
        _base_ok(f"run with a {w}x window", pair, pair_sums)
        s_w = _s_one_run(pair, pair_sums, pts, camera)
        t1 = case.time.end
        tw = pair[0][0].time.end
        tried = dict(factor=w, s_sim=s_w, pays=bool(tw * s_w ** 2 < t1 * s_case ** 2))
        if not tried["pays"]:
            log(f"diagnose: over a {w}x window one run's s_sim is {s_w:.3g} (over the case's: "
                f"{s_case:.3g}): the longer window does not average this noise; the case's "
                "window is kept")
            w = 1
    if w > 1:
        log(f"diagnose: s_sim {s_case:.3g} of one run against the data's {s_data:.3g}: every "
            f"run's sample window is {w}x the case's ({w * case.time.sample_window:g} s); the "
            "runs made go on from their checkpoints")
        jobs = _extend_jobs(jobs, w)
        case = jobs[0][0]
        fine_job = jobs[-1] if fine_job is not None else None
        sums = runs.run_many(jobs, log=log, run=batch_run, tolerate=True, reuse=True)
        _base_ok(f"run with a {w}x window", jobs, sums)
        s_single = _s_one_run(jobs, sums, pts, camera)
    fine_sum = None
    if fine_job is not None:            # the finer base: not a candidate's run
        jobs.pop()
        fine_sum = sums.pop()
    members = members_for(s_single, s_data, max_members) if ensemble == "auto" else ensemble
    if members > 1:
        log(f"diagnose: s_sim {s_single:.3g} of one run against the data's {s_data:.3g}: "
            f"every model evaluation is a seed ensemble of {members} runs")
        sums = runs.run_ensembles(jobs, members, log=log, run=batch_run, tolerate=True,
                                  reuse=True)
        _base_ok("ensemble", jobs, sums)
    return jobs, sums, fine_job, fine_sum, dict(
        s_data=s_data, s_case=s_case, s_single=s_single, members=members, window=w,
        asked=asked, longest=longest, tried=tried)


def diagnose(case, measured, out, run=None, names=None, hold_out=None, refine=3, max_runs=4,
             runs_dir=None, log=print, camera=None, exclude=(), base_dirs=None, free=(),
             resolution_check=None, ensemble="auto", max_members=MAX_MEMBERS, window="auto",
             max_window=MAX_WINDOW):
    """The diagnosis of `case` against `measured` (MeasuredData); runs go to runs_dir (default
    out/runs), where earlier runs of the same cases are reused.  run(case, dir) ->
    run_summary: how one case is run (default fempic.study.runner.runner(reuse=True), the first
    batch of runs then side by side in worker processes; a given run makes them one after the
    other); a run that fails is retried once with another seed, one that fails twice is in
    ``failed_runs``; names: the candidates to try (default all that apply); refine: how many
    solver candidates are refined; max_runs: runs per refined candidate beyond its probe;
    camera: measurement effects already set ({name: value}: every run is seen through them);
    exclude: effect names not tried; base_dirs: the directories of
    the base run and its re-seed, when they exist elsewhere (``diagnose_causes``); free: the
    causes already set that every candidate may adjust along their measured responses
    (``_direction`` of the diagnosis that named them; Metric.with_free); resolution_check: a
    factor F > 1: the base case is run once more with mesh.size / F (the obstacle's and the
    orifice's sizes no coarser than that) and time.dt / F, and the difference of the two runs,
    the model's own discretisation error, is a free direction of the metric (no candidate is
    credited for what a finer model would change); window: the
    sample window of every run, as a whole factor F on the case's (`extended_case`), "auto"
    (F = ceil((s_sim / s_data)^2), at most max_window and at most the data's own averaging
    time over the case's window (`MeasuredData.averaging_time`), s_sim the simulation's point
    noise measured on the base and its re-seed: what brings a stationary noise, which falls as
    1 / sqrt(window), below the data's own error; tried on the base and its re-seed, each
    continued from its checkpoint, and kept for every run only if t_run(F) s_F^2 <
    t_run(1) s_1^2) or a factor; ensemble: the seed ensemble each model evaluation averages,
    "auto" (`members_for`: as many members as bring s_sim over the window chosen below the
    data's error, at most max_members) or a number of members.  The window comes first: it
    costs the added time only, a member the whole run.  Returns the diagnosis.json dict
    (interfaces.md)."""
    from fempic.study import runner as runs
    _check_options(names, refine, max_runs, ensemble, max_members, window, max_window)
    t_data = measured.averaging_time
    if t_data is not None and not (math.isfinite(t_data) and t_data > 0):
        raise CaseError(f"measured data: averaging_time = {t_data!r}: must be a time > 0 "
                        "(s), the time the data were averaged over")
    batch_run = run                         # None: the first batch in worker processes
    run = run or runs.runner(reuse=True)
    if MPI.COMM_WORLD.rank != 0:
        log = lambda s: None                # noqa: E731  (one rank reports)
    out = Path(out)
    runs_dir = Path(runs_dir) if runs_dir is not None else out / "runs"
    pts = Points(measured, hold_out, min_gap=2 * correlation_length(case))
    # the camera on the data's lines; every run averaged over the same time, its last
    # sample_window (a run that detects its quasi-steady flux late would average less: runs
    # averaged over different windows are not alike)
    case = apply_overrides(case, {"observe.lines_y": sorted({round(y, 9) for y in pts.ys}),
                                  "time.sample_from": "window"})
    camera = dict(camera or {})
    cands = {n: q for n, q in solver_candidates(case, names).items() if n not in exclude}
    na = [n for n in (names or ()) if EFFECTS[n].kind != "measurement" and n not in cands
          and n not in exclude]
    if na:
        raise CaseError(f"--candidates {','.join(na)}: does not apply to this case "
                        "(obstacle_friction refines the Coulomb bed: needs frictional.model = "
                        "coulomb)")

    # 3. base, re-seed, one probe per solver candidate (in parallel where cores allow)
    reseed = apply_overrides(case, {"particles.seed": case.particles.seed + 1})
    bd = (runs_dir / "base", runs_dir / "base_seed2")
    if base_dirs is not None and MPI.COMM_WORLD.bcast(
            all(runs.cached(c, d) is not None for c, d in zip((case, reseed), base_dirs))
            if MPI.COMM_WORLD.rank == 0 else None):
        bd = base_dirs                  # the base and its re-seed exist: not run again
    jobs = [(case, Path(bd[0])), (reseed, Path(bd[1]))]
    probes, invalid = {}, {}
    for n, q0 in cands.items():
        q1 = EFFECTS[n].probe(q0)
        try:
            c1 = apply_effects(case, {n: q1})
        except CaseError as err:        # the case forbids the probe (e.g. eps_cp <= eps_init)
            invalid[n] = f"probe {n} = {q1:.6g} is not a valid case: {err}"
            continue
        probes[n] = q1
        jobs.append((c1, runs_dir / f"{n}={q1:.6g}"))
    for n in invalid:
        log(f"diagnose: candidate {n} dropped, {invalid[n]}")
    fine_job = None
    if resolution_check is not None:
        F = resolution_check
        if not isinstance(F, (int, float)) or not F > 1:
            raise CaseError(f"--resolution-check {F!r}: must be a number > 1 (the finer run "
                            "has mesh.size / F and time.dt / F)")
        check_study_keys(case, ["mesh.size"], f"--resolution-check {F:g}")
        h = case.mesh.size / F   # the local sizes no coarser than it (the case stays valid)
        fine_job = (apply_overrides(case, {
            "mesh.size": h, "mesh.size_obstacle": min(case.mesh.size_obstacle, h),
            "mesh.size_orifice": min(case.mesh.size_orifice, h), "time.dt": case.time.dt / F}),
                    runs_dir / f"base_finer_{F:g}")
        jobs.append(fine_job)
    cands = {n: q for n, q in cands.items() if n not in invalid}
    # earlier runs are reused; the others run as many at once as cores (serially launched)
    # or one after the other on all ranks (mpirun); a run failing twice drops its candidate
    sums = runs.run_many(jobs, log=log, run=batch_run, tolerate=True, reuse=True)
    _base_ok("run", jobs, sums)
    # the simulation's noise against the data's own error: a longer sample window for every
    # run, then a seed ensemble for every model evaluation, when one run is noisier than the data
    jobs, sums, fine_job, fine_sum, avg = _averaging(
        jobs, sums, fine_job, pts, camera, window, max_window, ensemble, max_members, t_data,
        batch_run, log)
    case = jobs[0][0]
    s_data, s_case, s_single, members = (avg[k] for k in ("s_data", "s_case", "s_single",
                                                          "members"))
    w, asked, longest, tried = (avg[k] for k in ("window", "asked", "longest", "tried"))
    run = runs.ensemble_runner(run, members)
    failed = {n: sums[2 + k]["failed"] for k, n in enumerate(cands) if "failed" in sums[2 + k]}
    for n in failed:
        log(f"diagnose: candidate {n} dropped, its probe run failed twice")
    keep = [k for k, n in enumerate(cands) if n not in failed]
    jobs, sums = jobs[:2] + [jobs[2 + k] for k in keep], sums[:2] + [sums[2 + k] for k in keep]
    cands = {n: q for n, q in cands.items() if n not in failed}
    failed.update(invalid)
    profs = [ensemble_profiles(d, members) for _, d in jobs]
    models = [Model(sample(pr, pts, camera), r["m_dot"]) for pr, r in zip(profs, sums)]
    base, reseed = models[0], models[1]
    # the point noise varies over the points as the base's own spread does (noise_shape);
    # its scale, and the pooled s_sim, from the seed pair (or all 2K members of an ensemble)
    shape = noise_shape([runs.ensemble_dir(d, members) for _, d in jobs[:2]], pts)
    groups = [[base, reseed]]
    s_sim = s_sim_pooled(groups, pts)
    s_pair = s_sim
    if members > 1:
        # one run's noise from the spread of all 2K members (many more realisations than one
        # pair), and the ensemble mean's, s / sqrt(K)
        groups = [[Model(sample(profiles_of(dd), pts, camera), 0.0)
                   for _, dd in runs.member_jobs(c, d, members)] for c, d in jobs[:2]]
        s_single = s_sim_pooled(groups, pts)
        s_sim = s_single / math.sqrt(members)
    s_point = s_sim_pooled(groups, pts, shape) / math.sqrt(members) * shape
    windows = _windows([dd for c, d in jobs[:2] for _, dd in runs.member_jobs(c, d, members)])
    # the data are one more realisation of the flow's fluctuations, averaged over their own
    # time instead of `members` runs of windows["mean"] each: their noise along a response,
    # in units of the model evaluation's (fit.stderr_of's F); unknown, and left out, when the
    # data do not give their averaging time
    data_noise = members * windows["mean"] / t_data if t_data is not None else 0.0
    s_sim_m = abs(base.m_dot - reseed.m_dot) / math.sqrt(2) / (pts.m_dot or 1.0)
    m_err = sums[0].get("m_dot_err")
    s_level = (m_err / base.m_dot if m_err is not None and np.isfinite(m_err) and base.m_dot > 0
               else s_sim_m)
    metric = Metric(pts, s_point, s_sim_m, s_level)
    disc, e_disc = None, []
    if fine_sum is not None and "failed" in fine_sum:
        failed["base (finer)"] = fine_sum["failed"]
        log("diagnose: the finer run of the base failed twice: no resolution check")
    elif fine_sum is not None:
        mf = Model(sample(profiles_of(fine_job[1]), pts, camera), fine_sum["m_dot"])
        e_disc = [slope(metric, base, mf, 1.0)]
        # Delta of the base against the finer run at the measured points: the size of the error
        disc = dict(factor=resolution_check, run=str(fine_job[1]),
                    delta=obs.delta(base.v, mf.v)["delta"], m_dot=mf.m_dot,
                    m_dot_base=base.m_dot)
    if free or e_disc:
        # the discretisation direction last: the causes' moves are the first len(free)
        metric = metric.with_free([response(f, metric, profs[0], base, pts, camera)
                                   for f in free] + e_disc)
    seed_dev = (metric.vec(reseed) - metric.vec(base)) / math.sqrt(2)
    chi2 = metric.chi2
    chi2_0 = chi2(base)
    n_fit = int(pts.fit.sum()) + int(pts.m_fit)

    results = {}
    # measurement candidates: exact, on the base run's profiles
    base_prof = profs[0]
    for n, e in EFFECTS.items():
        if (e.kind != "measurement" or (names is not None and n not in names) or n in exclude
                or n in camera):
            continue
        def seen(u, n=n, e=e):
            return Model(sample(base_prof, pts, {**camera, n: e.from_u(u)}), base.m_dot)
        u_best, c2 = minimise_1d(lambda u: chi2(seen(u)), *e.u_bounds())
        q = e.from_u(u_best)
        m = seen(u_best)
        h = 1e-3 * (e.u_bounds()[1] - e.u_bounds()[0])
        evals = [(u_best - h, seen(u_best - h)), (u_best + h, seen(u_best + h))]
        results[n] = dict(value=q, chi2=c2, model=m, evals=evals, u=u_best, refined="exact",
                          runs=0)
    # solver candidates, screened on the straight line through base and probe
    for k, (n, q0) in enumerate(cands.items()):
        e, m1 = EFFECTS[n], models[2 + k]
        u0, u1 = float(e.to_u(q0)), float(e.to_u(probes[n]))
        a, _ = linear_fit(base, m1, metric)
        lo_u, hi_u = e.u_bounds()
        u = float(np.clip(u0 + a * (u1 - u0), lo_u, hi_u))
        evals = sorted([(u0, base), (u1, m1)], key=lambda t: t[0])
        mlin = interp_model(evals, u)
        results[n] = dict(value=e.from_u(u), chi2=chi2(mlin), model=mlin,
                          evals=evals, u=u, refined=False, runs=1, far=a < 0,
                          dirs={u0: jobs[0][1], u1: jobs[2 + k][1]})
    mirror_probes(results, cands, probes, case, pts, metric, runs_dir, batch_run, log,
                  failed, camera, chi2_0, cause_level(len(results)), members=members)
    # 4. refine the best solver candidates with real runs
    order = sorted(cands, key=lambda n: results[n]["chi2"])[:max(0, refine)]
    dof = max(1, n_fit - 1)
    from scipy.stats import chi2 as chi2_dist
    poor = float(chi2_dist.isf(CAUSE_P, dof))       # chi^2 above this: not a fit

    def one(n, sub=None):
        how = run if sub is None else runs.ensemble_runner(runs.runner(sub, reuse=True),
                                                           members, sub)
        return refine_candidate(n, results[n], case, pts, metric, runs_dir, how, max_runs, log,
                                failed, camera, members, poor=poor)

    def refine_all(order):
        if not order:
            return
        if MPI.COMM_WORLD.size == 1:    # serial: the candidates' runs side by side (threads)
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(max_workers=runs.workers_for(len(order))) as pool:
                refined = list(pool.map(one, order))
        elif batch_run is None:         # mpirun: each candidate refined by a group of ranks
            refined = runs.spread(order, lambda n, sub: (one(n, sub), dict(failed)), log=log)
            for _, f in refined:
                failed.update(f)
            refined = [r for r, _ in refined]
        else:
            refined = [one(n) for n in order]
        results.update(zip(order, refined))
    refine_all(order)
    # nothing fits (chi^2 above its 1 % level): the side of the case value that no run has
    # seen may hold the answer (a response that is not monotonic: one side can fit the
    # profile's shape while the other fits its level); every solver candidate whose runs lie
    # on one side gets the mirrored run, and the best of them are refined from there
    if refine > 0 and results and min(r["chi2"] for r in results.values()) > poor:
        mirrored = mirror_probes(results, cands, probes, case, pts, metric, runs_dir,
                                 batch_run, log, failed, camera, chi2_0,
                                 cause_level(len(results)), members=members,
                                 select="one_sided")
        again = [n for n in sorted(cands, key=lambda n: results[n]["chi2"])[:max(0, refine)]
                 if n in mirrored]
        refine_all(again)
    # still nothing fits: the straight-line screen may have ranked the cause too low (a
    # response not linear in u: p_s = 10 hidden in the tiny case at 0.2 s, where the line
    # through the runs at 100 and 30 Pa points to 24 Pa and ranks p_s fifth); the next
    # `refine` candidates not refined yet, by chi^2, are refined in turn while any of them
    # would be a cause, until one fits
    level = cause_level(len(results))
    while refine > 0 and results and min(r["chi2"] for r in results.values()) > poor:
        rest = [n for n in sorted(cands, key=lambda n: results[n]["chi2"])
                if results[n]["refined"] is False and chi2_0 - results[n]["chi2"] > level]
        if not rest:
            break
        log("diagnose: nothing fits yet; refining " + ", ".join(rest[:refine]))
        refine_all(rest[:refine])

    # 5. decision
    best = min(results, key=lambda n: results[n]["chi2"]) if results else None
    birge = max(1.0, results[best]["chi2"] / dof) if best else 1.0
    # the best of N one-parameter fits improves chi^2 by chance more often than one does:
    # the 1 % level is taken over all N (Bonferroni)
    cause_chi2 = cause_level(len(results))
    cause = best if best and (chi2_0 - results[best]["chi2"]) / birge > cause_chi2 else "none"
    # and it must do better on the data the fit did not use: the held-out lines' Delta (with
    # one group of lines, m_dot's deviation) must fall
    rejected = None
    if cause != "none":
        g = _gain(base, results[cause]["model"], pts)
        before, after_c = g.get("held_out_delta_before"), g.get("held_out_delta_after")
        if before is not None and not after_c < before:   # no held-out data: no such test
            rejected = dict(name=cause, held_out_before=before, held_out_after=after_c)
            log(f"diagnose: {cause} fits better but not on the held-out data "
                f"({before:.3f} -> {after_c:.3f}): no cause")
            cause = "none"
    ranked = sorted(results, key=lambda n: results[n]["chi2"])
    devs = [seed_dev]
    next_base = None            # the runs of the case with the cause set, if both exist
    if cause != "none" and EFFECTS[cause].kind != "measurement":
        # the run-to-run noise where the fit landed: the cause's best run, re-seeded
        c = apply_effects(case, {cause: results[cause]["value"]})
        c = apply_overrides(c, {"particles.seed": case.particles.seed + 1})
        d = runs_dir / f"{cause}={results[cause]['value']:.6g}_seed2"
        try:
            summ = runs.attempt(c, d, run, log)
        except RunFailed as err:            # the base's seed noise alone then
            log(f"diagnose: the re-seeded run of the cause failed twice ({err}); its stderr "
                "uses the base case's seed noise alone")
            failed[f"{cause} (re-seeded)"] = str(err)
        else:
            again = Model(sample(ensemble_profiles(d, members), pts, camera), summ["m_dot"])
            devs.append((metric.vec(again) - metric.vec(results[cause]["model"]))
                        / math.sqrt(2))
            best_dir = results[cause].get("dirs", {}).get(results[cause]["u"])
            if best_dir is not None:
                next_base = (best_dir, d)
    direction = None            # the cause's measured response, for diagnose_causes
    if cause != "none":
        r = results[cause]
        direction = dict(name=cause, kind=EFFECTS[cause].kind, u=r["u"])
        if EFFECTS[cause].kind != "measurement":
            j = bracket(r["evals"], r["u"])
            direction["runs"] = tuple((u, r["dirs"][u], m.m_dot) for u, m in r["evals"][j:j + 2])
    # the causes already set, moved along their responses with the cause (or with none)
    b = metric.shift(results[cause]["model"] if cause != "none" else base)
    adjust = {}
    for f, bj, sj in zip(free, b, metric.free_sigma()):
        e = EFFECTS[f["name"]]
        lo_u, hi_u = e.u_bounds()
        u = float(np.clip(f["u"] + bj, lo_u, hi_u))
        s_u = math.sqrt(birge) * sj
        adjust[f["name"]] = dict(value=e.from_u(u), u=u, move_u=u - f["u"], stderr_u=s_u,
                                 stderr=e.from_u(u) * s_u if e.log else s_u)
    # two candidates' chi^2 differ by chance through their runs' own noise as well
    sd = {n: metric.chi2_sd(results[n]["model"]) for n in ranked}
    cand_out = []
    for rank, n in enumerate(ranked, 1):
        r, e = results[n], EFFECTS[n]
        se = stderr_of(e, r["u"], r["evals"], metric, birge, devs if n == cause else [seed_dev],
                       data_noise)
        r["stderr"] = se
        cand_out.append(dict(
            name=n, kind=e.kind, key=e.key, fitted={n: dict(value=r["value"], stderr=se)},
            delta_after=delta_of(r["model"], pts, np.ones_like(pts.fit)),
            held_out_delta_after=delta_of(r["model"], pts, ~pts.fit) if (~pts.fit).any() else None,
            chi2=r["chi2"], chi2_sd=sd[n], score=r["chi2"] / dof, rank=rank,
            refined=r["refined"],
            at_bound=bool(min(abs(r["value"] - e.lo), abs(r["value"] - e.hi))
                          <= 1e-6 * (e.hi - e.lo)),
            runs=r["runs"], mass_flux=r["model"].m_dot))
    # confounded: another candidate that would pass as the cause itself, and whose chi^2 its
    # and the cause's runs could have swapped by chance
    confounded = [] if cause == "none" else [
        n for n in ranked if n != cause and (chi2_0 - results[n]["chi2"]) / birge > cause_chi2
        and (results[n]["chi2"] - results[cause]["chi2"]) / birge
        < CONFOUND_CHI2 + CONFOUND_Z * math.hypot(sd[n], sd[cause]) / birge]
    after = results[cause]["model"] if cause != "none" else base
    gain = _gain(base, after, pts)
    rep = dict(
        cause=cause,
        fitted={} if cause == "none" else {cause: dict(value=results[cause]["value"],
                                                       stderr=results[cause]["stderr"])},
        gain=gain, candidates=cand_out, confounded_with=confounded, failed_runs=failed,
        base=dict(chi2=chi2_0, score=chi2_0 / max(1, n_fit), mass_flux=base.m_dot,
                  values={n: q for n, q in cands.items()}),
        noise=dict(s_sim=s_sim, s_sim_m_dot=s_sim_m, s_level=s_level, discretisation=disc,
                   s_sim_one_run=s_single, s_sim_ensemble_pair=s_pair, data_error=s_data,
                   members=members, window_factor=w, sample_window=case.time.sample_window,
                   data_averaging_time=t_data, window_asked=asked, data_noise=data_noise,
                   window_longest=longest if window == "auto" else w,
                   s_sim_case_window=s_case, window_tried=tried, windows=windows,
                   point_noise=dict(median=float(np.median(s_point[pts.fit])),
                                    max=float(np.max(s_point[pts.fit])),
                                    above_median=int(np.sum(shape[pts.fit] > 1.0))),
                   s_sim_below_data=bool(s_data is None or s_sim <= s_data),
                   s_sim_short_by=(None if s_data is None or s_sim <= s_data
                                   else s_sim / s_data),
                   camera="vy_err column" if pts.err.any()
                   else "none given (vy_err absent): the simulation's noise only",
                   birge=birge),
        rejected=rejected,
        data=dict(lines=pts.ys, held_out_lines=pts.held_ys, n_fit=n_fit,
                  m_dot_measured=pts.m_dot, m_dot_in_fit=pts.m_fit, hold_out_rule=pts.rule,
                  held_out_gap=pts.gap, correlation_length=correlation_length(case)),
        thresholds=dict(cause_chi2=cause_chi2, cause_p=CAUSE_P, confound_chi2=CONFOUND_CHI2,
                        confound_z=CONFOUND_Z))
    rep["_models"] = dict(base=base, after=after, pts=pts)      # for the plots; not written
    rep["adjusted"] = adjust
    rep["_next_base"], rep["_direction"] = next_base, direction      # for diagnose_causes
    return rep


POLISH_RUNS = 3        # at most this many runs of the causes' values after the last is named


def diagnose_causes(case, measured, out, max_causes=1, runs_dir=None, log=print, **kw):
    """Several causes, one after the other (forward selection with refitting): `diagnose`;
    the cause set at its fitted value (a solver cause in the case, a measurement cause in the
    camera through which every run is seen); diagnose again, until the cause is "none" or
    `max_causes` causes are set.  In every later step the causes already set are free along
    their measured responses (Metric.with_free): each candidate is fitted together with small
    moves of them, the base case too, so a new cause must explain what moving the old ones
    cannot, and the old ones are moved to where the new cause leaves them (``adjusted``).
    A cause set is not tried again; the sample window the first step chose is every later
    step's.  With max_causes > 1, once the last cause is set the values
    are polished: while the base case's own fit moves a cause by more than its stderr, the
    moves are applied and the case run again (at most POLISH_RUNS times, base and re-seed each:
    Gauss-Newton steps on the measured responses, each checked by a run), so every value
    reported is one a run has been made with.  Runs of a step with solver causes set go to
    runs_dir/after_<cause>=<value>[+...]; when the case of the next step is the cause's best
    run (no earlier cause moved), that run and its re-seed are its base.

    Returns the first step's diagnosis.json dict (``cause`` is the first cause) with
    ``causes`` (per cause: step named, name, kind, key, value (final), value_named, stderr (for
    a cause moved after it was named: sqrt(s^2 + (value - value_named)^2), s the larger of its
    own stderr and its joint fit's), confounded_with, the step's gain and its top
    candidates), ``stopped`` ("none": a step named no cause; "max_causes"), ``polish_runs``
    and ``gain_all`` (Delta of the case as given and of the last run, every cause set at its
    final value)."""
    if not isinstance(max_causes, int) or max_causes < 1:
        raise CaseError(f"--max-causes {max_causes!r}: must be a whole number >= 1")
    if MPI.COMM_WORLD.rank != 0:
        log = lambda s: None                # noqa: E731  (one rank reports)
    runs_dir = Path(runs_dir) if runs_dir is not None else Path(out) / "runs"
    camera, solver, free, steps = {}, {}, [], []
    named, state = {}, dict(base_dirs=None, runs=runs_dir, case=case)

    def step(**extra):
        rep = diagnose(apply_effects(state["case"], solver), measured, out,
                       runs_dir=state["runs"], log=log, camera=camera,
                       exclude=(*camera, *solver), base_dirs=state["base_dirs"], free=free,
                       **{**kw, **extra})
        if len(steps) == 0 and rep["noise"]["window_factor"] > 1:
            # every later step runs over the window the first chose
            state["case"] = extended_case(case, rep["noise"]["window_factor"])
            kw["window"] = 1
        steps.append(rep)
        return rep

    def apply(moves, cause=None):
        """Set the moves of the causes already set, and the new cause; where the runs go."""
        moved = False
        for n, a in moves.items():
            (camera if EFFECTS[n].kind == "measurement" else solver)[n] = a["value"]
            moved |= EFFECTS[n].kind != "measurement"
            next(f for f in free if f["name"] == n)["u"] = a["u"]
            # the value's dependence on the other causes is part of its error: the move from
            # where it was named, with the larger of its own and its joint fit's stderr
            nm = named[n]
            nm["stat"] = max(nm["stat"], a["stderr"])
            nm["stderr"] = math.hypot(nm["stat"], a["value"] - nm["value_named"])
        if cause is not None:
            rep = steps[-1]
            v = rep["fitted"][cause]
            named[cause] = dict(step=len(steps), value_named=v["value"], stderr=v["stderr"],
                                stat=v["stderr"])
            free.append(rep["_direction"])
            if EFFECTS[cause].kind == "measurement":
                camera[cause] = v["value"]      # the solver's runs are the same, seen through it
            else:
                solver[cause] = v["value"]
                state["base_dirs"] = None if moved else rep["_next_base"]
                moved = False
        if moved:
            state["base_dirs"] = None
        if solver:
            state["runs"] = runs_dir / ("after_" + "+".join(f"{n}={v:.6g}"
                                                            for n, v in solver.items()))

    stopped = "max_causes"
    while True:
        rep = step()
        c = rep["cause"]
        if c == "none":
            stopped = "none"
            break
        log(f"diagnose: cause {len(named) + 1} is {c} = {rep['fitted'][c]['value']:.6g}; set")
        apply(rep["adjusted"], c)
        if len(named) == max_causes:
            break
    polish = 0
    if max_causes > 1 and named:
        # the last step fitted the values with a candidate (or none) they now run without
        if stopped == "max_causes":
            rep = step(names=[])
            polish += 1
        while polish < POLISH_RUNS:
            moves = {n: a for n, a in steps[-1]["adjusted"].items()
                     if abs(a["move_u"]) > a["stderr_u"]}
            if not moves:
                break
            log("diagnose: polishing " + ", ".join(f"{n} -> {a['value']:.6g}"
                                                   for n, a in moves.items()))
            apply(moves)
            step(names=[])
            polish += 1
    causes = []
    for n, v in {**solver, **camera}.items():
        r = steps[named[n]["step"] - 1]
        cand = next(x for x in r["candidates"] if x["name"] == n)
        causes.append(dict(step=named[n]["step"], name=n, kind=cand["kind"], key=cand["key"],
                           value=v, value_named=named[n]["value_named"],
                           stderr=named[n]["stderr"], confounded_with=r["confounded_with"],
                           gain=r["gain"], top=[dict(name=x["name"], score=x["score"])
                                                for x in r["candidates"][:3]]))
    causes.sort(key=lambda c: c["step"])
    first, last = steps[0], steps[-1]
    pts = first["_models"]["pts"]
    base, after = first["_models"]["base"], last["_models"]["after"]
    gain_all = _gain(base, after, pts)
    out_rep = {k: v for k, v in first.items() if not k.startswith("_")}
    out_rep.update(causes=causes, gain_all=gain_all, max_causes=max_causes, stopped=stopped,
                   polish_runs=polish,
                   failed_runs={k: v for r in steps for k, v in r["failed_runs"].items()})
    out_rep["_models"] = dict(base=base, after=after, pts=pts)
    return out_rep


def _gain(base, after, pts):
    """Delta (eq. 13) of the base and of `after` at all points and at the held-out ones, with
    the held-out points used, excluded and missed; with no line held out, m_dot's relative
    deviation is the held-out figure (m_dot is then what the fit did not use), and without a
    measured m_dot there is none."""
    every, held = np.ones_like(pts.fit), ~pts.fit
    gain = dict(delta_before=delta_of(base, pts, every), delta_after=delta_of(after, pts, every))
    if held.any():
        hb, ha = delta_detail(base, pts, held), delta_detail(after, pts, held)
        gain.update(held_out_delta_before=hb["delta"], held_out_delta_after=ha["delta"],
                    held_out_points=dict(used=ha["n_used"], excluded=ha["n_excluded"],
                                         missed_before=hb["n_missed"],
                                         missed_after=ha["n_missed"]))
    elif pts.m_dot:
        gain.update(held_out_delta_before=abs(base.m_dot / pts.m_dot - 1),
                    held_out_delta_after=abs(after.m_dot / pts.m_dot - 1))
    return gain


def _windows(dirs):
    """How the runs in dirs (the base's and its re-seed's, every member) averaged: their
    number, how many reached a quasi-steady flux, and the shortest and longest sampling
    window (s).  A run averages from its detected quasi-steady time, at most the last
    time.sample_window, and over that window when it never reached one (fempic.run)."""
    import json
    spans, steady = [], 0
    for d in dirs:
        s = json.loads((Path(d) / "summary.json").read_text())
        t0, t1 = s["sampling_window"]
        spans.append(t1 - t0)
        steady += bool((s.get("quasi_steady") or {}).get("reached"))
    return dict(runs=len(spans), quasi_steady=steady, shortest=min(spans), longest=max(spans),
                mean=float(np.mean(spans)))


def diagnose_cmd(args):
    """`fempic diagnose`: diagnosis.json, diagnosis.md, diagnosis.png, candidates.png."""
    from fempic.observe import plots
    from fempic.observe.output import write_json
    meas = args.measured_data
    args.out.mkdir(parents=True, exist_ok=True)
    rep = diagnose_causes(args.case, meas, args.out, max_causes=args.max_causes,
                          names=args.candidates, hold_out=args.hold_out, refine=args.refine,
                          max_runs=args.max_runs, runs_dir=args.runs,
                          resolution_check=args.resolution_check, ensemble=args.ensemble,
                          max_members=args.max_members, window=args.window,
                          max_window=args.max_window)
    models = rep.pop("_models")
    if MPI.COMM_WORLD.rank == 0:
        write_json(args.out / "diagnosis.json", rep)
        (args.out / "diagnosis.md").write_text(report_md(rep, args.case_path))
        plots.plot_diagnosis(models["pts"], models["base"], models["after"], rep,
                             args.out / "diagnosis.png")
        plots.plot_candidates(rep, args.out / "candidates.png")
        g = rep["gain_all"]
        named = ", ".join(f"{c['name']} = {c['value']:.4g} +- {c['stderr']:.2g}"
                          for c in rep["causes"]) or "none"
        print(f"cause{'s' if len(rep['causes']) > 1 else ''}: {named}; Delta "
              f"{g['delta_before']:.3f} -> {g['delta_after']:.3f}, held out "
              f"{g.get('held_out_delta_before', float('nan')):.3f} -> "
              f"{g.get('held_out_delta_after', float('nan')):.3f}; {args.out / 'diagnosis.md'}")
    return 0
