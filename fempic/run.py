"""`fempic run`: a simulation from a case, with the rig's observables and the outputs.

The loop samples the parcels as the rig's camera does (every `observe.sample_interval` s, a
frame), keeps the discharge ledger, decides afterwards when the flow became quasi-steady (from
the m_dot series, fempic.observe.observables.detect_quasi_steady) and averages only what came after.

Outputs in the run directory: summary.json, profiles.csv (readable back as measured data),
fields.xdmf (gas velocity and pressure, gas fraction eps_g, packing stress phi), parcels/parcels_NNNNN.xdmf
(point clouds), and PNG plots (profiles, field with zones, eps_p, m_dot(t)).
"""
from __future__ import annotations

import sys
import time as _time
from pathlib import Path
from typing import Mapping

import numpy as np
from mpi4py import MPI

from fempic.observe import observables as obs
from fempic.case import Case, case_to_dict
from fempic.observe.output import FieldWriter, ParcelWriter, write_json
from fempic.simulation import Simulation


def _progress(total, comm, enabled):
    if comm.rank != 0 or not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="step", dynamic_ncols=True, file=sys.stderr,
                mininterval=1.0, desc="fempic")


class Observer:
    """The camera and the scale: profile lines, a field grid, the discharge series."""

    def __init__(self, case: Case, comm):
        geo, ob = case.geometry, case.observe
        self.comm = comm
        self.case = case
        self.profiles = obs.ProfileSampler(ob.lines_y, ob.bin_width, geo.width, geo.depth)
        self.interval = ob.sample_interval
        # field samples are summed in blocks; a block is at most a tenth of the sample window,
        # so that the averaging can start close to the detected quasi-steady time
        block = int(max(1, min(50, case.time.sample_window / self.interval / 10)))
        self.field = obs.FieldSampler((-geo.width / 2, geo.width / 2), (0.0, geo.height),
                                      ob.field_cell or max(ob.bin_width, case.mesh.size),
                                      geo.depth, block=block)
        self.next_t = 0.0
        self.packing_frames = []          # (t, max unfiltered nodal eps_p, nodes above 1)

    def sample(self, sim: Simulation):
        """One camera frame: all parcels gathered on rank 0 into the samplers, and the
        over-packing monitor (the unfiltered P1 deposit of eps_p, which no filter hides)."""
        raw = sim.proj.eps_p(sim.parcels, filtered=False).x.array[:sim.proj.n_owned]
        self.packing_frames.append((sim.t, self.comm.allreduce(float(raw.max(initial=0.0)),
                                                                op=MPI.MAX),
                                    self.comm.allreduce(int(np.count_nonzero(raw > 1.0)))))
        p = sim.parcels
        parts = self.comm.gather((p.x, p.v, p.volume()), root=0)
        if self.comm.rank == 0:
            x, v, vol = (np.concatenate([q[k] for q in parts]) for k in range(3))
            self.profiles.add(x, v, vol, t=sim.t)
            self.field.add(x, v, vol, t=sim.t)

    def over_packing(self, t0):
        """The over-packing monitor over the frames from t0 (the last frame if none)."""
        frames = [f for f in self.packing_frames if f[0] >= t0] or self.packing_frames[-1:]
        if not frames:
            return dict(eps_raw_max=float("nan"), eps_raw_max_mean=float("nan"),
                        nodes_above_1_max=0, frames=0)
        _, e, n = (np.array(c) for c in zip(*frames))
        return dict(eps_raw_max=float(e.max()), eps_raw_max_mean=float(e.mean()),
                    nodes_above_1_max=int(n.max()), frames=len(frames))

    def maybe_sample(self, sim):
        if sim.t + 1e-12 >= self.next_t:
            self.sample(sim)
            self.next_t += self.interval


def flux_window(case, t_end):
    """Window of the m_dot series: a tenth of the sample window, at least 10 steps, and at
    most a quarter of the run (so that a short run still has a series)."""
    return min(max(case.time.sample_window / 10.0, 10 * case.time.dt), t_end / 4.0)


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
        t0 = t_qs if t_qs is not None else max(0.0, t_end - case.time.sample_window)
        t0 = max(t0, t_end - case.time.sample_window) if t_qs is not None else t0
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
                   sampling_window=[t0, t_end], profiles=rows, field=field)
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
        mass_balance=mb, stats=dict(sim.stats), case=case_to_dict(case))
    return summary, out["profiles"], out["field"]


def run_case(case: Case, out_dir=None, comm=MPI.COMM_WORLD, progress=True, write_fields=True):
    """Run `case`; write the outputs to out_dir (if given); return the summary dict."""
    t_wall = _time.perf_counter()
    sim = Simulation(case, comm)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None and comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    observer = Observer(case, comm)
    fields = parcels_out = None
    if out is not None and write_fields:
        tic = _time.perf_counter()
        fields = FieldWriter(out / "fields.xdmf", sim.domain.mesh,
                             {"gas_velocity": sim.gas.u, "gas_pressure": sim.gas.p,
                              "eps_g": sim.gas.eps_g, "packing_stress": sim.packing.phi})
        parcels_out = ParcelWriter(out / "parcels", comm)
        sim.timing["io"] += _time.perf_counter() - tic
    nsteps = int(round(case.time.end / case.time.dt))
    bar = _progress(nsteps, comm, progress)
    next_out = 0.0
    for _ in range(nsteps):
        sim.step()
        observer.maybe_sample(sim)
        if fields is not None and sim.t + 1e-12 >= next_out:
            tic = _time.perf_counter()
            fields.write(sim.t)
            p = sim.parcels
            parcels_out.write(sim.t, p.x, p.v, p.d, p.id)
            next_out += case.output.every
            sim.timing["io"] += _time.perf_counter() - tic
        n_parcels = comm.allreduce(len(sim.parcels)) if sim.nstep % 50 == 0 else None
        if bar is not None:
            bar.update(1)
            if n_parcels is not None:
                bar.set_postfix(parcels=n_parcels, refresh=False)
    if bar is not None:
        bar.close()
    if fields is not None:
        fields.close()
    wall = _time.perf_counter() - t_wall
    summary, rows, field = summarise(sim, observer, wall)
    if out is not None and comm.rank == 0:
        tic = _time.perf_counter()
        write_outputs(out, case, summary, rows, field, sim.discharge.meter)
        summary["timing"]["io"] += _time.perf_counter() - tic
        write_json(out / "summary.json", summary)
    return summary


def write_outputs(out, case, summary, rows, field, meter):
    """profiles.csv (as measured data) and the PNG plots."""
    from fempic.observe import measured, plots
    meta = {"mass_flux": summary["mass_flux"], "mass_flux_err": summary["mass_flux_err"],
            "k": summary["k"], "source": "fempic run"}
    measured.write_profiles_csv(out / "profiles.csv", rows, meta)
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
    if out is not None:
        lines.append(f"outputs in {out}/: summary.json, profiles.csv, profiles.png, field.png, "
                     "eps_p.png, m_dot.png")
    return "\n".join(lines)
