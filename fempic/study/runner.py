"""Running cases for a study: one run, many runs side by side, and reuse of runs already made.

How the runs are executed (`run_many`, `runner`): serially launched (one MPI process), the runs
go to min(os.cpu_count(), n) worker processes at a time, each a `python` process started fresh
with its own MPI singleton (MPI.COMM_WORLD of size 1, so MPI is never forked) and kept for the
study's next run (the imports, meshing library and compiled kernels loaded once); under
`mpirun -n N` the ranks are split into groups (`spread`: comm.Split), each group making its
share of the runs on its ranks, so that N runs go at once on N ranks (FEMPIC_RANKS_PER_RUN
ranks per run if set).  Each run directory
keeps the record `cached` reads (case.toml and study_run.json), so a study that is interrupted
or extended does not repeat work.

A run that fails (a diverged solve, a lost parcel, a crashed worker) is made once more with
another particle seed (`attempt`: particles.seed + RETRY_SEED_OFFSET, the same directory); its
summary then says ``retried_with_seed``.  A run that fails again is a RunFailed naming both
failures; `run_many(..., tolerate=True)` puts ``{"failed": message, "run_dir": ...}`` in its
place and goes on, so that a study can report it.

`run_summary` takes plain dicts (a run's summary.json) so it is tested without running anything.
"""
from __future__ import annotations

import atexit
import csv
import json
import os
import subprocess
import sys
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from fempic.case import Case, CaseError, apply_overrides, case_to_toml
from fempic.errors import MassBalanceError, RunFailed, SolverError

__all__ = ["run_summary", "read_profile", "run_one", "run_many", "runner", "cached", "spread",
           "ranks_per_run", "member_jobs", "ensemble_dir", "combine", "run_ensembles",
           "ensemble_runner", "ENSEMBLE_SEED_STRIDE",
           "workers_for", "write_csv", "label", "mid_line", "attempt", "RETRY_SEED_OFFSET"]

#: a failed run is made once more with particles.seed + this
RETRY_SEED_OFFSET = 1000
#: what a run's failure raises (here or in a worker process): retried once
RUN_ERRORS = (RunFailed, SolverError, MassBalanceError)


def mid_line(case: Case) -> float:
    """The profile line nearest the obstacle's centre (the line k and S_v are measured on)."""
    return float(min(case.observe.lines_y, key=lambda y: abs(y - case.obstacle.center_y)))


def read_profile(run_dir, y) -> tuple[np.ndarray, np.ndarray]:
    """(x, vy) of line y from a run directory's profiles.csv."""
    from fempic.observe.measured import read_measured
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
    separation_area, separation_length, quasi_steady, t_start, averaging_time (the time m_dot
    and the profiles are averaged over, s), lost_kg, parcels, wall_time_s, run_dir, profile_x,
    profile_vy}; a missing zone gives NaN.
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
        averaging_time=num(summary.get("time")) - num(qs.get("t_start_used")),
        lost_kg=num((summary.get("mass_balance") or {}).get("lost")),
        parcels=int(summary.get("parcels", 0) or 0), wall_time_s=num(summary.get("wall_time_s")),
        run_dir=None if run_dir is None else str(run_dir),
        profile_x=[float(a) for a in x], profile_vy=[float(a) for a in vy])


def run_one(case: Case, run_dir, comm=None, progress=False) -> dict:
    """Run `case` in this process (fempic.run.run_case, no XDMF time series, no PNGs) ->
    run_summary(...).  The run ends with a checkpoint, and a run of the same case to an
    earlier time.end (or with another sample window) whose checkpoint is in run_dir is
    continued from it (fempic.run.extends), not made again from t = 0.  The run directory
    keeps the record `cached` reads: case.toml and study_run.json."""
    from mpi4py import MPI
    from fempic.run import extends, run_case
    comm = MPI.COMM_WORLD if comm is None else comm
    go_on = comm.bcast(extends(case, run_dir, comm.size) if comm.rank == 0 else None, root=0)
    summary = run_case(case, run_dir, comm=comm, progress=progress, write_fields=False,
                       write_plots=False, overwrite=True, restart=run_dir if go_on else None,
                       end_checkpoint=True)
    out = None
    if comm.rank == 0:
        out = run_summary(summary, read_profile(run_dir, mid_line(case)), run_dir)
        Path(run_dir, "case.toml").write_text(case_to_toml(case))
        Path(run_dir, "study_run.json").write_text(json.dumps(out, allow_nan=True))
    return comm.bcast(out, root=0)


def _run_file(toml_path, run_dir):
    """Run the case file `toml_path` into run_dir in this process (MPI singleton)."""
    from fempic.case import load_case
    run_one(load_case(toml_path), run_dir)


def _stop_with_parent(poll: float = 1.0):
    """A daemon thread that sends this process SIGTERM once the process that started it has
    died (this one is then adopted: its parent pid changes).  A run in progress then ends as
    on any SIGTERM, after its step, with a checkpoint and a partial summary (fempic.run), so a
    study killed mid-run leaves no worker computing for nobody; stdin's end alone would stop
    the worker only after its run."""
    import signal
    import time
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(poll)
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, daemon=True, name="stop-with-parent").start()


def _serve():
    """A worker process's loop: one ``case.toml<TAB>run_dir`` line per run on stdin; the run's
    output (Python's and PETSc's) goes to run_dir/run.log; one line ``ok`` or ``failed`` back
    on the original stdout per run.  Ends when stdin closes, or when its parent dies
    (`_stop_with_parent`)."""
    import traceback
    _stop_with_parent()
    reply = os.fdopen(os.dup(1), "w", buffering=1)
    for line in sys.stdin:
        toml, run_dir = line.rstrip("\n").split("\t")
        sys.stdout.flush()
        sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        status = "failed"
        with open(Path(run_dir) / "run.log", "w") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                _run_file(toml, run_dir)
                status = "ok"
            except BaseException:               # reported to the study, which retries it
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                for fd in saved:
                    os.close(fd)
        reply.write(status + "\n")


class _Worker:
    """A `python` process running `_serve`: fresh (its own MPI singleton, never forked),
    kept for the next run so that the imports and compiled kernels are loaded once."""

    def __init__(self):
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("OMPI_COMM_WORLD", "PMIX_", "OMPI_MCA_ess"))}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from fempic.study.runner import _serve; _serve()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True, bufsize=1)

    def run(self, toml: Path, run_dir: Path) -> bool:
        """True if the run succeeded; False if it failed or the process died (then the
        worker is not reused: `alive` is False)."""
        try:
            self.proc.stdin.write(f"{toml}\t{run_dir}\n")
            self.proc.stdin.flush()
            answer = self.proc.stdout.readline().strip()
        except (BrokenPipeError, OSError):
            answer = ""
        return answer == "ok"

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self):
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()


_IDLE: list[_Worker] = []
_IDLE_LOCK = threading.Lock()


@atexit.register
def _close_workers():
    with _IDLE_LOCK:
        while _IDLE:
            _IDLE.pop().close()


def _run_subprocess(case: Case, run_dir: Path) -> dict:
    """Run `case` in an idle worker process (a new one if none is idle); its output in
    run_dir/run.log.  A worker whose run crashed it is replaced."""
    run_dir.mkdir(parents=True, exist_ok=True)
    toml = run_dir / "case.toml"
    toml.write_text(case_to_toml(case))
    log = run_dir / "run.log"
    with _IDLE_LOCK:
        worker = _IDLE.pop() if _IDLE else None
    if worker is None or not worker.alive:
        worker = _Worker()
    ok = worker.run(toml, run_dir)
    if worker.alive:
        with _IDLE_LOCK:
            _IDLE.append(worker)
    if not ok:
        rc = worker.proc.returncode
        how = "failed" if rc is None else f"failed (the worker process ended with exit {rc})"
        tail = log.read_text(errors="replace").splitlines()[-15:] if log.is_file() else []
        raise RunFailed(f"run in {run_dir} {how}; end of {log}:\n" + "\n".join(tail), run_dir)
    return json.loads((run_dir / "study_run.json").read_text())


def _first_line(e: BaseException) -> str:
    lines = [ln for ln in str(e).splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    return (last if isinstance(e, RunFailed) else f"{type(e).__name__}: {last}")[:300]


def attempt(case: Case, run_dir, do: Callable[[Case, Path], dict],
            log: Callable[[str], None] = print) -> dict:
    """do(case, run_dir); if that fails, once more with particles.seed + RETRY_SEED_OFFSET (a
    failure at a floating-point edge is not met again by other parcels); a second failure is
    a RunFailed naming both.  A case the validation refuses is not retried (RunFailed at once)."""
    try:
        return do(case, Path(run_dir))
    except CaseError as e:
        raise RunFailed(f"run {run_dir}: {e}", run_dir) from None
    except RUN_ERRORS as e:
        first = _first_line(e)
    seed = case.particles.seed + RETRY_SEED_OFFSET
    log(f"run {run_dir} failed ({first}); once more with particles.seed = {seed}")
    try:
        res = do(apply_overrides(case, {"particles.seed": seed}), Path(run_dir))
    except RUN_ERRORS as e:
        raise RunFailed(f"run {run_dir} failed twice: with particles.seed = "
                        f"{case.particles.seed}: {first}; with {seed}: {_first_line(e)}",
                        run_dir) from None
    return dict(res, retried_with_seed=seed)


def workers_for(n_runs: int, comm_size: int = 1) -> int:
    """Parallel runs: min(cpu count, n) serially launched (env FEMPIC_WORKERS caps it), 1 under
    mpirun (the runs then use all ranks one after the other)."""
    if comm_size > 1 or n_runs <= 1:
        return 1
    cap = int(os.environ.get("FEMPIC_WORKERS", "0") or 0) or (os.cpu_count() or 1)
    return max(1, min(cap, n_runs))


def ranks_per_run(n_runs: int, comm_size: int) -> int:
    """Ranks of one mpirun that make one run of a study: env FEMPIC_RANKS_PER_RUN, else 1 when
    there are at least as many runs as ranks (a run on one rank costs its serial time, two
    at once on two cores each keep it: docs/performance.md, "Scaling"), else the ranks shared
    out over the runs."""
    env = int(os.environ.get("FEMPIC_RANKS_PER_RUN", "0") or 0)
    if env < 0:
        raise CaseError(f"FEMPIC_RANKS_PER_RUN = {env}: must be a whole number >= 1 (0 or unset: "
                        "chosen from the runs and ranks)")
    return env or max(1, comm_size // max(1, n_runs))


def spread(tasks: Sequence, fn: Callable[[Any, Any], Any], comm=None,
           log: Callable[[str], None] = print) -> list:
    """fn(task, sub) for every task, the tasks spread over groups of the ranks of comm (one
    mpirun): comm.Split into G = min(tasks, ranks // ranks_per_run) groups of near-equal size,
    group g taking tasks g, g + G, ...; each task's result (rank 0 of its group) is shared
    with every rank, in the order of the tasks.  fn must communicate over sub only.  An
    exception in one group ends that group's share; when all groups are done it is raised on
    every rank.  With one group: fn(task, comm) for each task in order."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    n = len(tasks)
    R = ranks_per_run(n, comm.size)
    G = max(1, min(n, comm.size // R))
    if G == 1:
        return [fn(t, comm) for t in tasks]
    color = comm.rank * G // comm.size
    sub = comm.Split(color, comm.rank)
    if comm.rank == 0:
        log(f"{n} runs, {G} at a time (groups of {comm.size // G}-{-(-comm.size // G)} of the "
            f"{comm.size} ranks)")
    done, error = {}, None
    try:
        for k in range(color, n, G):
            done[k] = fn(tasks[k], sub)
    except Exception as e:                  # raised on every rank below, after the others
        error = e
    parts = comm.allgather((done, error) if sub.rank == 0 else ({}, None))
    sub.Free()
    for _, e in parts:
        if e is not None:
            raise e
    out = {}
    for d, _ in parts:
        out.update(d)
    return [out[k] for k in range(n)]


def run_many(jobs: Sequence[tuple[Case, Path]], comm=None, log: Callable[[str], None] = print,
             run: Callable[[Case, Path], dict] | None = None, tolerate: bool = False,
             reuse: bool = False) -> list[dict]:
    """Run each (case, run_dir), each failure retried once (`attempt`); results in the order
    given (see the module docstring).  run: how one case is run (default: worker processes
    when launched serially, here on all ranks under mpirun); tolerate: a run that failed twice
    gives ``{"failed": message, "run_dir": ...}`` in its place instead of a RunFailed; reuse:
    an earlier run of the same case in the same directory (`cached`) is returned, not run
    again, and only the others run side by side."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    if reuse:
        out = [comm.bcast(cached(c, d) if comm.rank == 0 else None, root=0) for c, d in jobs]
        todo = [k for k, r in enumerate(out) if r is None]
        for k, r in zip(todo, run_many([jobs[k] for k in todo], comm, log, run, tolerate)):
            out[k] = r
        return out
    n = 1 if run is not None else workers_for(len(jobs), comm.size)
    given = run

    def one(job, sub=comm):
        case, d = job
        if given is not None:
            do = given
        else:
            do = (lambda c, dd: run_one(c, dd, sub)) if n == 1 else _run_subprocess
        if n == 1 and sub.rank == 0:
            log(f"run {d} on {sub.size} rank(s)")
        try:
            res = attempt(case, d, do, log)
        except RunFailed as e:
            if not tolerate:
                raise
            log(f"  failed {d}: {e}")
            return {"failed": str(e), "run_dir": str(d)}
        if n > 1:
            log(f"  done {d}: m_dot = {res['m_dot']:.4g} kg/(m^2 s), k = {res['k']:.3g}")
        return res
    if given is None and comm.size > 1:     # under mpirun: groups of ranks, side by side
        return spread(jobs, one, comm, log)
    if n == 1:              # a single run / core, or a given run: in order
        return [one(j) for j in jobs]
    log(f"{len(jobs)} runs, {n} at a time (worker processes)")
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(one, jobs))


#: member k of a seed ensemble has particles.seed + k * this (member 0 is the case itself)
ENSEMBLE_SEED_STRIDE = 7919


def member_jobs(case: Case, run_dir, members: int) -> list[tuple[Case, Path]]:
    """The runs of a seed ensemble of `members` runs of `case`: member 0 is the case in
    run_dir itself (so a run already made is the ensemble's first member), member k the case
    with particles.seed + k ENSEMBLE_SEED_STRIDE in run_dir.m<k>."""
    d = Path(run_dir)
    return [(case, d)] + [(apply_overrides(case, {"particles.seed": case.particles.seed
                                                  + k * ENSEMBLE_SEED_STRIDE}),
                           d.with_name(f"{d.name}.m{k}")) for k in range(1, members)]


def ensemble_dir(run_dir, members: int) -> Path:
    """Where the ensemble of `members` runs of run_dir is combined (run_dir itself for 1)."""
    d = Path(run_dir)
    return d if members == 1 else d.with_name(f"{d.name}.x{members}")


def combine(case: Case, run_dir, member_sums: Sequence[Mapping]) -> dict:
    """The seed ensemble of run_dir as one run: ensemble_dir(run_dir, K) gets profiles.csv,
    the members' mean of each bin's vy and vx (bins empty in a member are left out of its
    mean; vy_std is the members' spread, ddof 1), and study_run.json, a run_summary whose
    m_dot, k and the other figures are the members' means, m_dot_err the error of that mean
    (sqrt(sum err_k^2) / K), quasi_steady only if every member's was, lost_kg and wall_time_s
    summed; ``members`` lists the members' directories.  Returns that summary."""
    K = len(member_sums)
    out = ensemble_dir(run_dir, K)
    if K == 1:
        return dict(member_sums[0])
    out.mkdir(parents=True, exist_ok=True)
    from fempic.observe.measured import read_measured
    cols = [read_measured(Path(m["run_dir"]) / "profiles.csv").columns for m in member_sums]
    y, x = cols[0]["y"], cols[0]["x"]
    for c, m in zip(cols[1:], member_sums[1:]):
        if c["y"].shape != y.shape or not (np.allclose(c["y"], y) and np.allclose(c["x"], x)):
            raise RunFailed(f"combine: {m['run_dir']}/profiles.csv has other bins than "
                            f"{member_sums[0]['run_dir']}", out)
    stack = {k: np.stack([c[k] for c in cols]) for k in ("vy", "vx", "eps_p")}
    with warnings.catch_warnings():     # a bin empty in every member stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = {k: np.nanmean(a, axis=0) for k, a in stack.items()}
        spread = np.nanstd(stack["vy"], axis=0, ddof=1)
    nan = float("nan")
    num = lambda k: np.array([float(m.get(k, nan)) if m.get(k) is not None else nan  # noqa
                              for m in member_sums])
    err = num("m_dot_err")
    summ = dict(member_sums[0])
    for k, v in member_sums[0].items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            vals = num(k)
            summ[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else nan
    summ.update(
        m_dot_err=float(np.sqrt(np.sum(err ** 2)) / K) if np.isfinite(err).all() else nan,
        quasi_steady=all(bool(m.get("quasi_steady")) for m in member_sums),
        lost_kg=float(np.nansum(num("lost_kg"))), wall_time_s=float(np.nansum(num("wall_time_s"))),
        parcels=int(round(float(np.nanmean(num("parcels"))))), run_dir=str(out),
        members=[str(m["run_dir"]) for m in member_sums])
    if member_sums[0].get("profile_vy") and all(
            len(m.get("profile_vy", [])) == len(member_sums[0]["profile_vy"])
            for m in member_sums):
        with warnings.catch_warnings():     # a bin empty in every member stays NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            summ["profile_vy"] = np.nanmean([m["profile_vy"] for m in member_sums],
                                            axis=0).tolist()
    lines = [f"# mass_flux = {summ['m_dot']!r}", f"# mass_flux_err = {summ['m_dot_err']!r}",
             f"# k = {summ['k']!r}", f"# source = fempic seed ensemble of {K} runs",
             "y,x,vy,vx,eps_p,vy_std,n_samples"]
    n = np.sum(np.isfinite(stack["vy"]), axis=0)
    lines += [f"{y[i]!r},{x[i]!r},{mean['vy'][i]!r},{mean['vx'][i]!r},{mean['eps_p'][i]!r},"
              f"{spread[i]!r},{int(n[i])}" for i in range(y.size)]
    (out / "profiles.csv").write_text("\n".join(lines) + "\n")
    (out / "case.toml").write_text(case_to_toml(case))
    (out / "study_run.json").write_text(json.dumps(summ, allow_nan=True))
    return summ


def run_ensembles(jobs: Sequence[tuple[Case, Path]], members: int, comm=None,
                  log: Callable[[str], None] = print, run=None, tolerate: bool = False,
                  reuse: bool = True) -> list[dict]:
    """run_many over the seed ensembles of `members` runs of each job (member_jobs), all
    members side by side, each ensemble then combined (`combine`); an ensemble with a member
    that failed twice is ``{"failed": ...}`` (tolerate) or a RunFailed."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    expanded = [member_jobs(c, d, members) for c, d in jobs]
    flat = run_many([j for e in expanded for j in e], comm, log, run, tolerate, reuse)
    out, i = [], 0
    for (case, d), e in zip(jobs, expanded):
        part, i = flat[i:i + len(e)], i + len(e)
        bad = [p for p in part if "failed" in p]
        if bad:
            out.append({"failed": bad[0]["failed"], "run_dir": str(d)})
            continue
        res = combine(case, d, part) if comm.rank == 0 else None
        out.append(comm.bcast(res, root=0))
    return out


def ensemble_runner(run: Callable[[Case, Path], dict], members: int,
                    comm=None) -> Callable[[Case, Path], dict]:
    """run(case, run_dir) for a seed ensemble: the members one after the other with `run`,
    then combined; a member that fails raises (the caller's `attempt` retries the ensemble)."""
    if members == 1:
        return run
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm

    def run_e(case, d):
        part = [run(c, dd) for c, dd in member_jobs(case, d, members)]
        res = combine(case, d, part) if comm.rank == 0 else None
        return comm.bcast(res, root=0)
    return run_e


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
    can run at once from threads), here on the ranks of comm under mpirun.  reuse=True returns an
    earlier run of the same case in the same directory (`cached`) instead of running it."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm

    def run(case, d):
        d = Path(d)
        if reuse:
            hit = comm.bcast(cached(case, d) if comm.rank == 0 else None, root=0)
            if hit is not None:
                return hit
        # launched serially: a worker process; under mpirun (comm may be a group of its
        # ranks): here, on comm's ranks
        serial = MPI.COMM_WORLD.size == 1
        return _run_subprocess(case, d) if serial else run_one(case, d, comm)
    return run


def label(param: str, value) -> str:
    """The run directory name of one value: ``p_s=8``."""
    v = f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else value
    return f"{param.split('.')[-1]}={v}"


def write_csv(path, rows: Sequence[Mapping]):
    if not rows:
        raise ValueError(f"{path}: no rows to write")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    return str(path)
