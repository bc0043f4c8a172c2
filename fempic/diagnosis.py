"""Simulation against measured data: synthetic measurements and the comparison.

`fempic synthesize` runs a case with named effects switched on and samples it as the rig's
camera does (lateral profiles binned like PIV windows, fempic.observables), with relative noise:
a measured-data file whose truth is known.  `fempic compare` runs a case at the measured lines
and reports how far it is from the data: Delta (eq. 13) per line and over all points, and the
relative deviation of m_dot.  Nothing in the time loop knows about either: they drive
fempic.run.run_case and read fempic.measured files.

Effect names (interfaces.md): parameter mis-sets use the case key's last part and the true
value, `eps_cp=0.62`, `p_s=8`, `beta=4`, `r_n=0.5`, `r_t=0.5`, `diameter=9e-5`.  Physics
extensions switch a term of the solver on with its parameter: `side_wall_friction=MU_W`
(walls.mu_w, fempic.friction) and `frictional_stress=PHI_F` (the Coulomb shear stress of the
bed with internal friction angle PHI_F in degrees: frictional.model = "coulomb",
frictional.angle_deg, fempic.frictional).
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI

from fempic import observables as obs
from fempic.case import CaseError, apply_overrides
from fempic.measured import load_measured, write_measured

#: parameter effects: name -> dotted case key
PARAMETER_EFFECTS = {"eps_cp": "particles.eps_cp", "p_s": "stress.p_s", "beta": "stress.beta",
                     "r_n": "walls.r_n", "r_t": "walls.r_t", "diameter": "particles.diameter"}
#: physics extensions: name -> the case key of its parameter (the term is off at 0)
PHYSICS_EFFECTS = {"side_wall_friction": "walls.mu_w",
                   "frictional_stress": "frictional.angle_deg"}
#: what switches a physics extension on, besides its parameter (a model selection)
_SWITCH_ON = {"frictional_stress": {"frictional.model": "coulomb", "packing.eps_sub": 0.8}}
EFFECTS = {**PARAMETER_EFFECTS, **PHYSICS_EFFECTS}


def apply_effects(case, effects):
    """The case with each named effect set to its true value (CaseError for unknown names);
    a physics extension at 0 stays off."""
    over = {}
    for name, value in effects.items():
        if name not in EFFECTS:
            raise CaseError(f"--effect {name}={value!r}: unknown effect; "
                            f"allowed: {', '.join(EFFECTS)}")
        if name in _SWITCH_ON:
            if value == 0:
                continue
            over.update(_SWITCH_ON[name])
        over[EFFECTS[name]] = value
    return apply_overrides(case, over) if over else case


def camera_sample(rows, mass_flux, noise, rng):
    """Measured-data columns and metadata from profile rows, with relative Gaussian noise.

    Each bin's vy becomes vy (1 + noise N(0,1)) and carries vy_err = noise |vy|; m_dot the same.
    Bins the camera saw no parcels in (NaN) are left out, as PIVlab leaves out empty windows.
    """
    ok = [r for r in rows if np.isfinite(r["vy"])]
    y = np.array([r["y"] for r in ok])
    x = np.array([r["x"] for r in ok])
    vy = np.array([r["vy"] for r in ok])
    vx = np.array([r["vx"] for r in ok])
    vy_n = vy * (1.0 + noise * rng.standard_normal(vy.size))
    vx_n = vx + noise * np.abs(vy) * rng.standard_normal(vx.size)
    m = mass_flux * (1.0 + noise * rng.standard_normal())
    cols = {"y": y, "x": x, "vy": vy_n, "vy_err": noise * np.abs(vy), "vx": vx_n}
    meta = {"mass_flux": float(m), "mass_flux_err": float(noise * abs(mass_flux)),
            "source": "fempic synthesize"}
    return cols, meta


def compare(rows, mass_flux, measured):
    """Deviation of simulated profile rows (and m_dot) from measured data.

    For each measured line the simulated profile at the same height is interpolated linearly at
    the measured x; Delta (eq. 13) per line and over all measured points together.
    """
    lines, sim_all, ref_all = [], [], []
    ys = sorted({r["y"] for r in rows})
    for y, cols in measured.lines():
        y_sim = min(ys, key=lambda v: abs(v - y))
        if abs(y_sim - y) > 1e-6:
            raise ValueError(f"measured line y = {y} m has no simulated line (lines: {ys})")
        xs, vs = obs.select_line(rows, y_sim)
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
    return run_case(case, out, comm=MPI.COMM_WORLD)


def _rows(out):
    from fempic.measured import read_measured
    data = read_measured(out / "profiles.csv")
    c = data.columns
    return [dict(y=float(c["y"][i]), x=float(c["x"][i]), vy=float(c["vy"][i]),
                 vx=float(c["vx"][i])) for i in range(c["y"].size)]


def synthesize_cmd(args):
    """`fempic synthesize`: a run with effects, sampled like the camera, noise added."""
    case = apply_effects(args.case, args.effects)
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        summary = _run(case, Path(tmp))
        if MPI.COMM_WORLD.rank == 0:
            cols, meta = camera_sample(_rows(Path(tmp)), summary["mass_flux"], args.noise,
                                       np.random.default_rng(args.seed))
            meta["effects"] = ",".join(f"{k}={v}" for k, v in args.effects.items()) or "none"
            write_measured(args.output, cols, meta)
    return 0


def compare_cmd(args):
    """`fempic compare`: the case run at the measured lines, then compare.json and a plot."""
    from fempic import plots
    from fempic.output import write_json
    meas = load_measured(args.measured, lines_y=args.case.observe.lines_y,
                         bin_width=args.case.observe.bin_width, offset=args.piv_offset,
                         scale=args.piv_scale, flip_y=args.piv_flip_y)
    ys = sorted({float(y) for y, _ in meas.lines()})
    case = apply_overrides(args.case, {"observe.lines_y": ys})
    summary = _run(case, args.out)
    if MPI.COMM_WORLD.rank == 0:
        result = compare(_rows(args.out), summary["mass_flux"], meas)
        write_json(args.out / "compare.json", result)
        plots.plot_profiles(_rows(args.out), meas, args.out / "compare.png")
        print(f"Delta (eq. 13) = {result['delta']:.3f}; m_dot sim {summary['mass_flux']:.1f} vs "
              f"measured {meas.mass_flux} kg/(m^2 s); {args.out / 'compare.json'}")
    return 0
