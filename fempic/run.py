"""`fempic run`: a simulation from a case, with the rig's observables, checkpoints and outputs.

The loop samples the parcels as the rig's camera does (every `observe.sample_interval` s, a
frame), keeps the discharge ledger, decides afterwards when the flow became quasi-steady (from
the m_dot series, fempic.observe.observables.detect_quasi_steady) and averages only what came
after.  Every `output.checkpoint_every` simulated seconds, at the end, and on SIGTERM or SIGINT
it writes a checkpoint (fempic.checkpoint) from which `run_case(..., restart=DIR)` continues
step for step as the uninterrupted run would.

Outputs in the run directory (docs/outputs.md): case.toml (the case as it ran, every key),
summary.json, profiles.csv (readable back as measured data), m_dot.csv, fields.xdmf (gas
velocity and pressure, gas fraction eps_g, packing stress phi), particles_mean.xdmf (the
time-averaged eps_p and particle velocity on the mesh), parcels.xdmf (the parcels as a point
cloud, one time series), PNG plots (profiles, field with zones, eps_p, m_dot(t)), checkpoint/.
"""
from __future__ import annotations

import datetime
import shutil
import signal
import sys
import time as _time
from pathlib import Path
from typing import Mapping

import numpy as np
from mpi4py import MPI

from fempic.case import Case, CaseError, case_to_dict, case_to_toml
from fempic.checkpoint import (CHECKPOINT, mesh_fingerprint, mesh_record, read_checkpoint,
                               read_meta, write_checkpoint)
from fempic.errors import RunInterrupted, SolverError
from fempic.observe import observables as obs
from fempic.observe.output import FieldWriter, ParcelSeriesWriter, write_json
from fempic.simulation import Simulation

__all__ = ["run_case", "extends", "Observer", "summarise", "format_summary", "flux_window",
           "OUTPUT_NAMES", "provenance"]

#: what a run writes into its directory (an --out holding any of them is an earlier run's)
OUTPUT_NAMES = ("case.toml", "summary.json", "profiles.csv", "m_dot.csv", "fields.xdmf",
                "fields.h5", "particles_mean.xdmf", "particles_mean.h5", "parcels.xdmf",
                "parcels.h5", "profiles.png", "field.png", "eps_p.png", "m_dot.png", "parcels",
                CHECKPOINT, f"{CHECKPOINT}.tmp", f"{CHECKPOINT}.old")

#: case keys a restart may change (the rest must be the checkpoint's)
RESTART_KEYS = ("time.end", "time.sample_window", "time.sample_from", "output.every",
                "output.checkpoint_every")


def _progress(total, initial, comm, enabled):
    if comm.rank != 0 or not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, file=sys.stderr,
                mininterval=1.0, desc="fempic")


class Observer:
    """The camera and the scale: profile lines, a field grid, the over-packing monitor, the
    ledger at each frame, and the block sums of the mesh fields eps_p and eps_p v_p (for
    particles_mean.xdmf)."""

    def __init__(self, case: Case, comm):
        geo, ob = case.geometry, case.observe
        self.comm = comm
        self.case = case
        self.profiles = obs.ProfileSampler(ob.lines_y, ob.bin_width, geo.width, geo.depth)
        self.interval = ob.sample_interval
        # field samples are summed in blocks; a block is at most a tenth of the sample window,
        # so that the averaging can start close to the detected quasi-steady time
        self.block = int(max(1, min(50, case.time.sample_window / self.interval / 10)))
        self.field = obs.FieldSampler((-geo.width / 2, geo.width / 2), (0.0, geo.height),
                                      ob.field_cell or max(ob.bin_width, case.mesh.size),
                                      geo.depth, block=self.block)
        self.next_t = 0.0
        self.packing_frames = []          # (t, max unfiltered nodal eps_p, nodes above 1)
        self.ledger_frames = []           # (t, parcels inside, injected, exited)
        self.mean_blocks = []             # [t_first, frames, sum eps_p, sum eps_p v_p] (nodal)

    def sample(self, sim: Simulation):
        """One camera frame: each rank's parcels binned there and the bins' sums reduced to
        rank 0's samplers (no parcel leaves its rank), the over-packing monitor (the unfiltered
        P1 deposit of eps_p, which no filter hides), the ledger, and the mesh fields' block
        sums."""
        raw = sim.proj.eps_p(sim.parcels, lam=sim.barycentric(), filtered=False)
        raw = raw.x.array[:sim.proj.n_owned]
        self.packing_frames.append((sim.t, self.comm.allreduce(float(raw.max(initial=0.0)),
                                                                op=MPI.MAX),
                                    self.comm.allreduce(int(np.count_nonzero(raw > 1.0)))))
        led = sim.ledger
        self.ledger_frames.append((sim.t, led.injected_n - led.exited_n, led.injected_n,
                                   led.exited_n))
        if not self.mean_blocks or self.mean_blocks[-1][1] >= self.block:
            self.mean_blocks.append([sim.t, 0, np.zeros_like(sim.eps_p.x.array),
                                     np.zeros_like(sim.gas.j_p.x.array)])
        blk = self.mean_blocks[-1]
        blk[1] += 1
        blk[2] += sim.eps_p.x.array
        blk[3] += sim.gas.j_p.x.array
        # each rank bins its own parcels; the bins' sums are reduced to rank 0
        p = sim.parcels
        x, v, vol = p.x, p.v, p.volume()
        sums = [self.profiles.sums(x, v, vol), self.field.sums(x, v, vol)]
        flat = np.concatenate([a.ravel() for a in sums])
        total = np.empty_like(flat) if self.comm.rank == 0 else None
        self.comm.Reduce(flat, total, op=MPI.SUM, root=0)
        if self.comm.rank == 0:
            n_prof = sums[0].size
            self.profiles.add_sums(total[:n_prof].reshape(sums[0].shape), t=sim.t)
            self.field.add_sums(total[n_prof:].reshape(sums[1].shape), t=sim.t)

    def over_packing(self, t0):
        """The over-packing monitor over the frames from t0 (the last frame if none)."""
        frames = [f for f in self.packing_frames if f[0] >= t0] or self.packing_frames[-1:]
        if not frames:
            return dict(eps_raw_max=float("nan"), eps_raw_max_mean=float("nan"),
                        nodes_above_1_max=0, frames=0)
        _, e, n = (np.array(c) for c in zip(*frames))
        return dict(eps_raw_max=float(e.max()), eps_raw_max_mean=float(e.mean()),
                    nodes_above_1_max=int(n.max()), frames=len(frames))

    def mean_fields(self, t0):
        """(eps_p, eps_p v_p) nodal arrays averaged over the blocks from t0 (the last if
        none)."""
        use = [b for b in self.mean_blocks if b[0] >= t0] or self.mean_blocks[-1:]
        n = sum(b[1] for b in use)
        return sum(b[2] for b in use) / n, sum(b[3] for b in use) / n

    def maybe_sample(self, sim):
        if sim.t + 1e-12 >= self.next_t:
            self.sample(sim)
            self.next_t += self.interval

    # -- checkpoints ---------------------------------------------------------------------------
    def state(self) -> dict:
        out = {"observer.next_t": np.array(self.next_t),
               "observer.packing": np.array(self.packing_frames, dtype=float).reshape(-1, 3),
               "observer.ledger": np.array(self.ledger_frames, dtype=float).reshape(-1, 4),
               "observer.mean_t": np.array([[b[0], b[1]] for b in self.mean_blocks],
                                           dtype=float).reshape(-1, 2)}
        if self.mean_blocks:
            out["observer.mean_eps"] = np.stack([b[2] for b in self.mean_blocks])
            out["observer.mean_j"] = np.stack([b[3] for b in self.mean_blocks])
        if self.comm.rank == 0:
            out["observer.profile_t"] = np.array(self.profiles.t)
            if self.profiles._samples:
                out["observer.profile_samples"] = np.stack(self.profiles._samples)
            out["observer.field_t"] = np.array([[b[0], b[1]] for b in self.field._blocks],
                                               dtype=float).reshape(-1, 2)
            if self.field._blocks:
                out["observer.field_sums"] = np.stack([b[2] for b in self.field._blocks])
        return out

    def load_state(self, st) -> None:
        self.next_t = float(st["observer.next_t"])
        self.packing_frames = [(float(t), float(e), int(n)) for t, e, n in st["observer.packing"]]
        self.ledger_frames = [(float(t), int(a), int(b), int(c))
                              for t, a, b, c in st["observer.ledger"]]
        self.mean_blocks = [[float(t), int(n), st["observer.mean_eps"][i].copy(),
                             st["observer.mean_j"][i].copy()]
                            for i, (t, n) in enumerate(st["observer.mean_t"])]
        if self.comm.rank == 0:
            self.profiles.t = [float(t) for t in st["observer.profile_t"]]
            self.profiles._samples = list(st.get("observer.profile_samples", []))
            self.field._blocks = [[float(t), int(n), st["observer.field_sums"][i].copy()]
                                  for i, (t, n) in enumerate(st["observer.field_t"])]


def flux_window(case, t_end):
    """Window of the m_dot series: a tenth of the sample window, at least 10 steps, and at
    most a quarter of the run (so that a short run still has a series)."""
    return min(max(case.time.sample_window / 10.0, 10 * case.time.dt), t_end / 4.0)


def late_start_note(t0, t_end, sample_window):
    """The note a run gets when its average starts so late (at the detected quasi-steady time
    t0) that less than half of its sample window is averaged: the few windows left are a noisy
    mean, and over another time than a sibling run's (a flux that swings by more than the
    detector's 10 % is quasi-steady only over its last few windows).  None otherwise."""
    window = min(sample_window, t_end)      # the sample window this run has
    if t0 <= t_end - window + 1e-12 or t_end - t0 >= 0.5 * window - 1e-12:
        return None
    return (f"m_dot and the profiles are averaged from the detected quasi-steady time "
            f"{t0:.3g} s, over {t_end - t0:.3g} s of the {window:g} s sample window: before it "
            "the flux's windows differ from its final mean by more than 10 % (a start-up not "
            "over, or a flux that swings); time.sample_from = \"window\" averages over the whole "
            "sample window")


def summarise(sim: Simulation, observer: Observer, wall_time):
    """The run's figures (rank 0 computes; the dict is broadcast)."""
    case, comm = sim.case, sim.comm
    out = None
    if comm.rank == 0:
        t_end = sim.t
        # quasi-steady: from the discharge series in windows of 1/10 of the sample window
        win = flux_window(case, t_end)
        tw, mw = sim.discharge.meter.series(win, 0.0, t_end)
        t_qs, report = obs.detect_quasi_steady(tw, mw, win, rel_tol=0.1)
        # the last sample_window, or from the quasi-steady time if that is later
        t0 = max(0.0, t_end - case.time.sample_window)
        if t_qs is not None and case.time.sample_from == "quasi_steady":
            t0 = max(t_qs, t0)
        flux = sim.discharge.meter.summary(t0, t_end) if t_end > t0 else {"mass_flux": float("nan")}
        rows = observer.profiles.result(t_min=t0)
        ob = case.obstacle
        y_mid = min(case.observe.lines_y, key=lambda y: abs(y - ob.center_y))
        x, vy = obs.select_line(rows, y_mid)
        half = 0.0 if ob.shape == "none" else ob.size / 2
        k = obs.k_ratio(x, vy, half if half > 0 else case.observe.bin_width, case.geometry.width)
        # the field averages whole blocks: the first block at or after t0 (the last if none)
        starts = observer.field.block_starts()
        field = observer.field.result(t_min=min([b for b in starts if b >= t0],
                                                default=starts[-1]))
        zones = obs.zones(field, ob, k["v_far"], masks=True) if np.isfinite(k["v_far"]) else None
        # the zone masks (grids) go to the field plot, not into summary.json
        field["zone_masks"] = zones.pop("masks", None) if zones else None
        out = dict(mass_flux=flux["mass_flux"], mass_flux_err=flux.get("mass_flux_err"),
                   k=k["k"], k_detail=k, zones=zones, over_packing=observer.over_packing(t0),
                   quasi_steady=dict(report, t_start_used=t0, reached=bool(t_qs is not None)),
                   sampling_window=[t0, t_end], profiles=rows, field=field,
                   notes=[n for n in [late_start_note(t0, t_end, case.time.sample_window)] if n])
    out = comm.bcast(out, root=0)
    mb = sim.mass_balance()
    n_cells = sim.domain.mesh.topology.index_map(sim.gdim).size_global
    summary = dict(
        mass_flux=out["mass_flux"], mass_flux_err=out["mass_flux_err"], k=out["k"],
        k_detail=out["k_detail"], zones=out["zones"], over_packing=out["over_packing"],
        quasi_steady=out["quasi_steady"],
        sampling_window=out["sampling_window"],
        parcels=mb["parcels"]["inside"], cells=int(n_cells), steps=sim.nstep, time=sim.t,
        ranks=comm.size, wall_time_s=wall_time, timing=dict(sim.timing),
        mass_balance=mb, stats=dict(sim.stats), solver=sim.health.summary(),
        notes=list(sim.notes) + out["notes"], case=case_to_dict(case))
    return summary, out["profiles"], out["field"]


def provenance(comm, argv=None) -> dict:
    """What made this run: versions of fempic and its stack, the git commit when the package
    is a checkout, the command line, the ranks, the start time."""
    import dolfinx
    import numba
    import petsc4py
    from petsc4py import PETSc
    import fempic
    commit = None
    try:
        import subprocess
        here = Path(fempic.__file__).resolve().parents[1]
        if (here / ".git").exists():
            commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"],
                                    capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, ValueError):
        commit = None
    return {"fempic": fempic.__version__, "git_commit": commit or None,
            "dolfinx": dolfinx.__version__, "petsc4py": petsc4py.__version__,
            "petsc": ".".join(map(str, PETSc.Sys.getVersion())),
            "numpy": np.__version__, "numba": numba.__version__,
            "python": sys.version.split()[0],
            "command_line": list(sys.argv if argv is None else argv), "ranks": comm.size,
            "start_time": datetime.datetime.now(datetime.timezone.utc).isoformat(
                timespec="seconds")}


def _prepare_out(out: Path, comm, overwrite: bool, restart: bool):
    """Refuse an --out that holds an earlier run's outputs (unless overwrite: they are
    removed; or restart: the run continues there)."""
    stale = [n for n in OUTPUT_NAMES if (out / n).exists()] if out.exists() else []
    if stale and not (overwrite or restart):
        raise CaseError(f"--out {out}: holds the outputs of an earlier run ({', '.join(stale)}); "
                        "give --overwrite to replace them, --restart to continue it, or "
                        "another --out")
    comm.barrier()
    if comm.rank == 0:
        if overwrite and not restart:
            for n in stale:
                p = out / n
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()


def _checkpoint_differences(case: Case, meta: Mapping, mesh: Mapping | None = None) -> list:
    """The case keys (``section.key``) in which `case` differs from the case of a checkpoint's
    meta; mesh.file counts as the same when it names a file of the checkpoint's sha256
    (``mesh``, the run's mesh_record)."""
    from fempic.case import case_from_dict
    import tomllib
    data = tomllib.loads(meta["case_toml"])
    saved_sha = (meta.get("mesh") or {}).get("sha256")
    if saved_sha and mesh is not None and mesh.get("sha256") == saved_sha:
        data.setdefault("mesh", {})["file"] = case.mesh.file     # the same bytes
    a, b = case_to_dict(case_from_dict(data)), case_to_dict(case)
    return sorted(f"{s}.{k}" for s in set(a) | set(b)
                  for k in set(a.get(s, {})) | set(b.get(s, {}))
                  if a.get(s, {}).get(k) != b.get(s, {}).get(k))


def _restart_case(case: Case, meta: Mapping, run_dir, mesh: Mapping | None = None) -> None:
    """The case of a restart must be the checkpoint's but for RESTART_KEYS and the solver
    options (a run stopped by a solve that failed continues with other settings); mesh.file
    may name another path to the checkpoint's mesh file (the same sha256: ``mesh``, the run's
    mesh_record, against the checkpoint's)."""
    differ = [k for k in _checkpoint_differences(case, meta, mesh)
              if k not in RESTART_KEYS and not k.startswith("solver.")]
    if differ:
        raise CaseError(f"--restart {run_dir}: the case differs from the checkpoint's in "
                        f"{', '.join(differ)}; a restart may change only "
                        f"{', '.join(RESTART_KEYS)} and the [solver.*] options")
    if case.time.end < meta["t"] - 1e-12:
        raise CaseError(f"time.end = {case.time.end:g}: the checkpoint is at t = {meta['t']:g} "
                        "s; a restart continues to a later time.end")


#: the keys in which a run may differ from a checkpoint it continues by itself (`extends`)
EXTEND_KEYS = ("time.end", "time.sample_window", "time.sample_from")


def extends(case: Case, run_dir, ranks: int) -> bool:
    """Whether the checkpoint in run_dir was written by a run of `case` but for EXTEND_KEYS (a
    shorter time.end, another sample window or rule), on `ranks` ranks, at t <= case.time.end: then
    run_case(case, restart=run_dir) makes the run without its first part again.  The
    observers keep every camera frame from t = 0, so the profiles and m_dot over any window
    are an uninterrupted run's (to the solvers' tolerance: the checkpoint renewed GAMG's
    set-up); the field grid's blocks, sized from the sample window, are the checkpoint's up
    to its time."""
    try:
        meta = read_meta(run_dir)
        differ = _checkpoint_differences(case, meta)
    except (OSError, ValueError, KeyError, CaseError):
        return False
    return (meta.get("ranks") == ranks and meta["t"] <= case.time.end + 1e-12
            and all(k in EXTEND_KEYS for k in differ))


class _Signals:
    """SIGTERM and SIGINT set a flag that the loop reads after each step (so that the state
    written is a whole step's)."""

    STATUS = {signal.SIGTERM: 143, signal.SIGINT: 130}

    def __init__(self):
        self.caught = None
        self._old = {}

    def __enter__(self):
        import threading
        if threading.current_thread() is threading.main_thread():
            for s in self.STATUS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.caught = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def run_case(case: Case, out_dir=None, comm=MPI.COMM_WORLD, progress=True, write_fields=True,
             overwrite=False, restart=None, strict=False, argv=None, write_plots=True,
             end_checkpoint=None):
    """Run `case`; write the outputs to out_dir (if given); return the summary dict.

    write_fields: the XDMF time series (fields.xdmf, parcels.xdmf); write_plots: the PNGs
    (a study's runs leave both out: their data files are what the study reads).
    restart: a run directory with a checkpoint to continue from (the outputs go there too);
    overwrite: replace the outputs of an earlier run in out_dir (else that is a CaseError);
    strict: a solve that does not converge stops the run (SolverError, as a diverged gas
    solve always does); end_checkpoint: write a checkpoint at the end (default: when the case
    writes them, output.checkpoint_every > 0).  SIGTERM / SIGINT write a checkpoint and a
    partial summary, then raise RunInterrupted."""
    t_wall = _time.perf_counter()
    if restart is not None:
        out_dir = restart if out_dir is None else out_dir
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        _prepare_out(out, comm, overwrite, restart is not None)
    sim = Simulation(case, comm)
    observer = Observer(case, comm)
    prov = provenance(comm, argv)
    prov["mesh"] = mesh_record(case, sim.domain.mesh, comm)
    state = None
    if restart is not None:
        state, meta = read_checkpoint(restart, comm, mesh_fingerprint(sim.domain.mesh),
                                      mesh=prov["mesh"])
        _restart_case(case, meta, restart, prov["mesh"])
        sim.load_state(state)
        observer.load_state(state)
        prov["restarted_from"] = {"dir": str(restart), "step": meta["step"], "t": meta["t"]}
    next_out = float(state["run.next_out"]) if state is not None else 0.0
    next_ckpt = float(state["run.next_checkpoint"]) if state is not None else \
        case.output.checkpoint_every
    fields = parcels_out = None
    if out is not None and comm.rank == 0:
        (out / "case.toml").write_text(case_to_toml(case))
    if out is not None and write_fields:
        tic = _time.perf_counter()
        mode = "a" if restart is not None and (out / "fields.xdmf").exists() else "w"
        fields = FieldWriter(out / "fields.xdmf", sim.domain.mesh,
                             {"gas_velocity": sim.gas.u, "gas_pressure": sim.gas.p,
                              "eps_g": sim.gas.eps_g, "packing_stress": sim.packing.phi},
                             mode=mode)
        parcels_out = ParcelSeriesWriter(out / "parcels.xdmf", comm,
                                         resume=restart is not None, t_resume=sim.t)
        sim.timing["io"] += _time.perf_counter() - tic
    nsteps = int(round(case.time.end / case.time.dt))
    bar = _progress(nsteps, sim.nstep, comm, progress)

    last = {"checkpoint": Path(restart) / "checkpoint" if restart is not None else None}

    def checkpoint():
        if out is None:
            return None
        st = {**sim.state(), **observer.state(), "run.next_out": np.array(next_out),
              "run.next_checkpoint": np.array(next_ckpt)}
        meta = {"step": sim.nstep, "t": sim.t, "case_toml": case_to_toml(case),
                "fingerprint": mesh_fingerprint(sim.domain.mesh),
                "mesh": {k: prov["mesh"][k] for k in ("source", "file", "sha256")}}
        path = write_checkpoint(out, st, meta, comm)
        sim.gas.renew_solvers()          # the continued run's solvers are new too
        last["checkpoint"] = path
        return path

    with _Signals() as signals:
        while sim.nstep < nsteps:
            try:
                sim.step()
            except SolverError as e:     # a diverged solve: the state is half a step on
                if bar is not None:
                    bar.close()
                ck = last["checkpoint"]
                _finish(sim, observer, out, case, prov, t_wall, fields, parcels_out, write_plots,
                        interrupted={"solver_error": str(e)})
                raise SolverError(f"step {sim.nstep + 1} (t = {sim.t + case.time.dt:.6g} s): "
                                  f"{e}; the last checkpoint: "
                                  f"{ck if ck else 'none written (output.checkpoint_every)'}"
                                  ) from None
            observer.maybe_sample(sim)
            if strict and comm.allreduce(len(sim.health.failed_now)):
                if bar is not None:
                    bar.close()
                ck = last["checkpoint"]
                msg = f"{'; '.join(sim.health.failed_now)} did not converge (--strict)"
                _finish(sim, observer, out, case, prov, t_wall, fields, parcels_out, write_plots,
                        interrupted={"solver_error": msg})
                raise SolverError(f"step {sim.nstep} (t = {sim.t:.6g} s): {msg}; the last "
                                  f"checkpoint: "
                                  f"{ck if ck else 'none written (output.checkpoint_every)'}")
            if fields is not None and sim.t + 1e-12 >= next_out:
                tic = _time.perf_counter()
                fields.write(sim.t)
                p = sim.parcels
                parcels_out.write(sim.t, p.x, p.v, p.d, p.id)
                next_out += case.output.every
                sim.timing["io"] += _time.perf_counter() - tic
            if case.output.checkpoint_every > 0 and sim.t + 1e-12 >= next_ckpt:
                next_ckpt += case.output.checkpoint_every
                checkpoint()
            caught = comm.allreduce(signals.caught or 0, op=MPI.MAX) if comm.size > 1 \
                else signals.caught
            if caught:
                path = checkpoint()
                _finish(sim, observer, out, case, prov, t_wall, fields, parcels_out, write_plots,
                        interrupted={"signal": signal.Signals(caught).name})
                raise RunInterrupted(f"{signal.Signals(caught).name} at step {sim.nstep} (t = "
                                     f"{sim.t:.6g} s): checkpoint {path}, partial summary "
                                     f"{out / 'summary.json' if out else '(no --out)'}",
                                     _Signals.STATUS[caught])
            if bar is not None:
                bar.update(1)
                if sim.nstep % 50 == 0:
                    bar.set_postfix(parcels=sim.ledger.injected_n - sim.ledger.exited_n,
                                    refresh=False)
    if bar is not None:
        bar.close()
    if end_checkpoint or (end_checkpoint is None and case.output.checkpoint_every > 0):
        checkpoint()
    return _finish(sim, observer, out, case, prov, t_wall, fields, parcels_out, write_plots)


def _finish(sim, observer, out, case, prov, t_wall, fields, parcels_out, plots=True,
            interrupted=None):
    """The summary and the outputs of the run so far."""
    comm = sim.comm
    if fields is not None:
        fields.close()
    wall = _time.perf_counter() - t_wall
    try:
        summary, rows, field = summarise(sim, observer, wall)
    except (ValueError, IndexError, ArithmeticError) as e:   # too short for the observables
        summary, rows, field = dict(time=sim.t, steps=sim.nstep, summary_error=str(e),
                                    mass_balance=sim.mass_balance(), stats=dict(sim.stats),
                                    solver=sim.health.summary()), None, None
    summary["provenance"] = prov
    if interrupted:
        summary["interrupted"] = {**interrupted, "t": sim.t, "step": sim.nstep}
    if out is not None:
        tic = _time.perf_counter()
        if field is not None:
            _write_mean_fields(out, sim, observer, summary["sampling_window"][0])
        if comm.rank == 0:
            if rows is not None:
                write_outputs(out, case, summary, rows, field, sim.discharge.meter, plots)
            write_m_dot_csv(out / "m_dot.csv", case, sim, observer)
            if "timing" in summary:
                summary["timing"]["io"] += _time.perf_counter() - tic
            write_json(out / "summary.json", summary)
    return summary


def _write_mean_fields(out, sim, observer, t0):
    """particles_mean.xdmf: eps_p and v_p = <eps_p v_p> / <eps_p> averaged from t0 (P1)."""
    from fempic.fem import compat
    eps, j = observer.mean_fields(t0)
    gd = sim.gdim
    f_eps = compat.dolfinx.fem.Function(sim.gas.Q, name="eps_p")
    f_v = compat.dolfinx.fem.Function(sim.gas.Q1v, name="v_p")
    f_eps.x.array[:] = eps
    with np.errstate(invalid="ignore", divide="ignore"):
        v = j.reshape(-1, gd) / eps[:, None]
    f_v.x.array[:] = np.where(eps[:, None] > 1e-6, v, 0.0).ravel()
    with compat.xdmf_file(sim.comm, out / "particles_mean.xdmf", "w") as f:
        f.write_mesh(sim.domain.mesh)
        f.write_function(f_eps, t0)
        f.write_function(f_v, t0)


def write_m_dot_csv(path, case, sim, observer):
    """m_dot.csv: per window of the m_dot series (flux_window), its end time, m_dot over it,
    and the ledger at the last camera frame in it (parcels inside, injected, exited)."""
    t_end = sim.t
    win = flux_window(case, t_end) if t_end > 0 else 0.0
    tw, mw = sim.discharge.meter.series(win, 0.0, t_end) if win > 0 else ([], [])
    frames = np.array(observer.ledger_frames, dtype=float).reshape(-1, 4)
    with open(path, "w") as fh:
        fh.write("# m_dot: kg/(m^2 s) through the orifice over the window ending at t; "
                 "parcels at the last camera frame of the window\n")
        fh.write("t,m_dot,parcels_inside,injected,exited\n")
        for tc, m in zip(tw, mw):
            te = tc + win / 2
            i = np.searchsorted(frames[:, 0], te + 1e-12) - 1 if len(frames) else -1
            row = frames[i] if i >= 0 else (te, np.nan, np.nan, np.nan)
            fh.write(f"{te:.9g},{m!r},{int(row[1]) if np.isfinite(row[1]) else ''},"
                     f"{int(row[2]) if np.isfinite(row[2]) else ''},"
                     f"{int(row[3]) if np.isfinite(row[3]) else ''}\n")


def write_outputs(out, case, summary, rows, field, meter, with_plots=True):
    """profiles.csv (as measured data) and the PNG plots (with_plots)."""
    from fempic.observe import measured
    meta = {"mass_flux": summary["mass_flux"], "mass_flux_err": summary["mass_flux_err"],
            "k": summary["k"], "source": "fempic run"}
    measured.write_profiles_csv(out / "profiles.csv", rows, meta)
    if not with_plots:
        return
    from fempic.observe import plots
    plots.plot_profiles(rows, None, out / "profiles.png")
    zones = dict(summary["zones"] or {}, masks=field.get("zone_masks") or {})
    plots.plot_field(field, case.obstacle, zones, out / "field.png")
    plots.plot_eps(field, out / "eps_p.png", obstacle=case.obstacle)
    t_end = summary["sampling_window"][1]
    tw, mw = meter.series(flux_window(case, t_end), 0.0, t_end)
    plots.plot_timeseries(tw, mw, summary["sampling_window"][0], out / "m_dot.png")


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
    lines += [f"note: {n}" for n in summary.get("notes", ())]
    if out is not None:
        lines.append(f"outputs in {out}/: summary.json, case.toml, profiles.csv, m_dot.csv, "
                     "fields.xdmf, particles_mean.xdmf, parcels.xdmf, profiles.png, field.png, "
                     "eps_p.png, m_dot.png")
    return "\n".join(lines)
