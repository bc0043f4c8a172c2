r"""Effects: what can make a simulation differ from the rig's measurement, by name.

One table shared by `fempic synthesize --effect NAME=VALUE` (switch an effect on to make data
whose truth is known) and `fempic diagnose` (each effect is a candidate cause, fitted to the
data).  Three kinds (interfaces.md, "Effect and candidate names"):

parameter     a case key mis-set; the effect's value is the true value of the key
              (``eps_cp``, ``p_s``, ``beta``, ``r_n``, ``r_t``, ``diameter``).
physics       a term of the solver, with its parameter (0: off, and switched off where the
              case has it on; where it is on, a diagnosis searches its strength):
              ``side_wall_friction=MU_W``  Coulomb friction on the front and back walls
                  (walls.mu_w, eq. F1 in fempic.models.wall_friction);
              ``frictional_stress=PHI_F``  the bed's rate-independent Coulomb shear stress with
                  internal friction angle PHI_F in degrees (frictional.model = coulomb,
                  eqs C1-C2 in fempic.models.frictional; with packing.eps_sub = 0.8 as it is meant to
                  run, and the obstacle rough);
              ``granular_rheology=MU_S``  the dense granular rheology mu(I) with static
                  friction coefficient MU_S (frictional.model = mu_i, fempic.models.rheology;
                  mu_2 and I_0 the glass beads', packing.eps_sub = 0.8, the obstacle rough);
              ``obstacle_friction=MU_WALL``  the same Coulomb bed (PHI_F 25 deg) sliding on the
                  obstacle with Coulomb wall friction mu_wall phi instead of resting on it
                  (frictional.mu_wall, eq. C3): the paper's "particles slip along the wall"
                  (no off value: a refinement of the Coulomb bed, mu_wall in [0.01, 1]).
measurement   how the camera and PIVlab see the flow, applied to the simulated profiles (no
              rerun needed), eq. (M1) below:
              ``piv_scale=S``     the velocity conversion factor off by S (v_seen = S v);
              ``piv_offset=X0``   the image-to-rig lateral offset off by X0 metres (the sample
                  reported at x saw the bed at x - X0);
              ``piv_window=W``    interrogation windows W metres wide instead of the bins: each
                  sample is the mean of the velocity over |x' - (x - X0)| <= W / 2.

    v_seen(x) = S * (1 / W) * int_{x - X0 - W/2}^{x - X0 + W/2} v(x') dx'          (M1)

(W = 0: the point value).  v(x') is the simulated lateral profile, linear between bin centres;
bins with no parcels (inside the obstacle) are left out of the window mean.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from fempic.case import Case, CaseError, apply_overrides, get_value

__all__ = ["Effect", "EFFECTS", "KINDS", "apply_effects", "camera_view", "split_effects",
           "camera_sample", "case_value", "pair_run_noise"]

KINDS = ("parameter", "physics", "measurement")


@dataclass(frozen=True)
class Effect:
    """One effect / candidate cause.

    key: the dotted case key the value sets (parameter, physics) or None (measurement);
    off: the value at which a physics or measurement effect is absent (None: it has none);
    switch_on: the further case keys a physics effect needs when on; switch_off: the case keys
    that turn it off where the case has it on; lo, hi: the range a diagnosis searches; log:
    search in log(value); probe(q0): the value of the first trial run away from the case's q0.
    """
    name: str
    kind: str
    key: str | None
    lo: float
    hi: float
    probe_step: float
    log: bool = False
    off: float | None = None
    switch_on: tuple = ()
    switch_off: tuple = ()
    doc: str = ""

    def probe(self, q0: float) -> float:
        """The first trial value: q0 times (log) or plus probe_step, turned back inside
        [lo, hi] by stepping the other way.  A physics effect the case already has on (q0 not
        its off value) is probed at 1.4 q0 (or 0.6 q0): a mis-set strength, not a switch."""
        if self.kind == "physics" and q0 != self.off:
            up, down = 1.4 * q0, 0.6 * q0
        else:
            up = q0 * self.probe_step if self.log else q0 + self.probe_step
            down = q0 / self.probe_step if self.log else q0 - self.probe_step
        return up if self.lo <= up <= self.hi else down

    def to_u(self, q):
        """The search coordinate: log(q) for log-scaled effects, else q."""
        return np.log(q) if self.log else np.asarray(q, float)

    def from_u(self, u):
        return float(np.exp(u)) if self.log else float(u)

    def u_bounds(self) -> tuple[float, float]:
        """[lo, hi] in the search coordinate."""
        return float(self.to_u(self.lo)), float(self.to_u(self.hi))


def _e(*a, **k):
    return Effect(*a, **k)


#: name -> Effect.  Ranges: the paper's study ranges (eps_cp 0.52-0.68, p_s 1-100 and beyond,
#: beta 2-5, r_n, r_t 0-1), beads 50-300 um, friction coefficients 0-0.8, angles up to 45 deg.
EFFECTS: dict[str, Effect] = {e.name: e for e in (
    _e("eps_cp", "parameter", "particles.eps_cp", 0.52, 0.68, 0.03,
       doc="close-packing fraction eps_cp (eq. 9)"),
    _e("p_s", "parameter", "stress.p_s", 1.0, 1000.0, 0.3, log=True,
       doc="pressure constant p_s of eq. 9, Pa"),
    _e("beta", "parameter", "stress.beta", 2.0, 5.0, 1.0, doc="exponent beta of eq. 9"),
    _e("r_n", "parameter", "walls.r_n", 0.0, 1.0, -0.4, doc="normal momentum retention r_n"),
    _e("r_t", "parameter", "walls.r_t", 0.0, 1.0, -0.49, doc="tangential retention r_t"),
    _e("diameter", "parameter", "particles.diameter", 5e-5, 3e-4, 1.3, log=True,
       doc="bead diameter d, m"),
    _e("side_wall_friction", "physics", "walls.mu_w", 0.0, 0.8, 0.2, off=0.0,
       switch_off=(("walls.mu_w", 0.0),),
       doc="front/back wall friction coefficient mu_w (eq. F1)"),
    _e("frictional_stress", "physics", "frictional.angle_deg", 0.0, 45.0, 25.0, off=0.0,
       switch_on=(("frictional.model", "coulomb"), ("packing.eps_sub", 0.8)),
       switch_off=(("frictional.model", "none"),),
       doc="internal friction angle phi_f of the Coulomb bed, deg (eqs C1, C2)"),
    _e("granular_rheology", "physics", "frictional.mu_s", 0.0, 0.6, 0.38, off=0.0,
       switch_on=(("frictional.model", "mu_i"), ("packing.eps_sub", 0.8)),
       switch_off=(("frictional.model", "none"),),
       doc="static friction coefficient mu_s of the mu(I) rheology (eqs R1, R2)"),
    _e("obstacle_friction", "physics", "frictional.mu_wall", 0.01, 1.0, 0.35, off=None,
       switch_on=(("frictional.model", "coulomb"), ("packing.eps_sub", 0.8)),
       doc="Coulomb wall friction mu_wall of the bed on the obstacle (eq. C3)"),
    _e("piv_scale", "measurement", None, 0.5, 2.0, 1.1, log=True, off=1.0,
       doc="velocity calibration factor S of the camera (eq. M1)"),
    _e("piv_offset", "measurement", None, -0.01, 0.01, 0.002, off=0.0,
       doc="lateral image-to-rig offset X0, m (eq. M1)"),
    _e("piv_window", "measurement", None, 0.0, 0.02, 0.004, off=0.0,
       doc="interrogation window width W, m (eq. M1)"),
)}


def split_effects(effects: Mapping[str, float]):
    """(solver effects, measurement effects) of a {name: value} dict; CaseError for an unknown
    name."""
    solver, camera = {}, {}
    for name, value in effects.items():
        if name not in EFFECTS:
            raise CaseError(f"--effect {name}={value!r}: unknown effect; "
                            f"allowed: {', '.join(EFFECTS)}")
        e = EFFECTS[name]
        if e.kind == "measurement" and not (e.lo <= float(value) <= e.hi):
            raise CaseError(f"--effect {name}={value!r}: out of range; allowed "
                            f"{e.lo:g} <= {name} <= {e.hi:g} ({e.doc})")
        (camera if e.kind == "measurement" else solver)[name] = float(value)
    return solver, camera


def apply_effects(case: Case, effects: Mapping[str, float]) -> Case:
    """The case with each solver effect set to its value (CaseError for unknown names, values
    range-checked as their case keys are).  A physics effect at its off value is off: left off,
    or switched off where the case has it on; otherwise it is switched on with its value.
    Measurement effects do not change the case (see camera_view)."""
    solver, _ = split_effects(effects)
    over = {}
    for name, value in solver.items():
        e = EFFECTS[name]
        if e.kind == "physics" and e.off is not None and value == e.off:
            if case_value(case, name) != e.off:
                over.update(e.switch_off)
            continue
        over.update(e.switch_on)
        over[e.key] = value
    return apply_overrides(case, over) if over else case


def case_value(case: Case, name: str) -> float | None:
    """The case's value of effect `name`, where a diagnosis starts its search from: a physics
    effect that is off gives its off value; None where the candidate does not apply to this
    case (obstacle_friction refines the Coulomb bed and applies only where the case has it on;
    a rough obstacle, mu_wall omitted, counts as mu_wall = hi)."""
    e = EFFECTS[name]
    if e.kind == "measurement":
        return float(e.off)
    model_on = all(get_value(case, k) == v for k, v in e.switch_on if k.endswith(".model"))
    if name == "obstacle_friction":
        if not model_on:
            return None
        v = case.frictional.coeffs.get("mu_wall")
        return float(e.hi if v is None else min(v, e.hi))
    if not model_on:
        return float(e.off)
    return float(get_value(case, e.key))


def camera_view(x_sim, v_sim, x, scale=1.0, offset=0.0, window=0.0, n_sub=41):
    """Eq. (M1): what a camera with calibration factor `scale`, lateral offset `offset` and
    windows `window` wide reports at positions x, from the profile (x_sim, v_sim).

    NaN bins of v_sim (no parcels) are left out of the mean; where the window holds none, or
    x - offset lies outside the profile, the result is NaN.
    """
    xs, vs = np.asarray(x_sim, float), np.asarray(v_sim, float)
    order = np.argsort(xs)
    xs, vs = xs[order], vs[order]
    ok = np.isfinite(vs)
    x = np.asarray(x, float)
    if not ok.any():
        return np.full(x.shape, np.nan)
    # the window mean by the midpoint rule on n_sub sub-samples (error W^2 v'' / (24 n_sub^2))
    t = ((np.arange(n_sub) + 0.5) / n_sub - 0.5 if window > 0 else np.zeros(1)) * window
    pts = (x - offset)[:, None] + t[None, :]
    val = np.interp(pts, xs[ok], vs[ok])
    # a sub-sample counts if it lies within the profile and its nearest bin has parcels
    near = np.abs(pts[..., None] - xs[None, None, :]).argmin(axis=-1)
    good = ok[near] & (pts >= xs[0] - 1e-12) & (pts <= xs[-1] + 1e-12)
    n = good.sum(axis=1)
    mean = np.where(n > 0, np.where(good, val, 0.0).sum(axis=1) / np.maximum(n, 1), np.nan)
    return scale * mean


def pair_run_noise(rows_a, rows_b):
    """One run's relative point noise from two runs of one case with different seeds (profile
    rows, fempic.observe.observables): rms((vy_a - vy_b) / vy_a) / sqrt(2) over the bins both
    have a value at (the difference of two independent realisations has sqrt(2) of one's
    noise); 0 when they share none."""
    a = {(r["y"], r["x"]): r["vy"] for r in rows_a}
    b = {(r["y"], r["x"]): r["vy"] for r in rows_b}
    rel = [(a[k] - b[k]) / a[k] for k in a
           if k in b and np.isfinite(a[k]) and np.isfinite(b[k]) and a[k] != 0]
    return float(np.sqrt(np.mean(np.square(rel)) / 2)) if rel else 0.0


def camera_sample(rows, mass_flux, noise, rng, camera=None, mass_flux_err=0.0,
                  averaging_time=None, run_noise=0.0):
    """Measured-data columns and metadata from profile rows, seen through the camera effects
    `camera` ({piv_scale, piv_offset, piv_window}: eq. M1) and with relative Gaussian noise.

    Each bin's vy becomes vy (1 + noise N(0,1)) and carries vy_err = noise |vy|; m_dot the same
    (the scale does not touch m_dot: the outflow is weighed).  Bins the camera saw no parcels in
    (NaN) are left out, as PIVlab leaves out empty windows.

    `mass_flux_err` is the run's own error of its window mean m_dot (summary.json's
    mass_flux_err, batch means): the run's m_dot already differs from its flow's mean by that
    much, as a weighing over a finite window does, so the data's error is the two together,
    sqrt((noise m_dot)^2 + mass_flux_err^2).  Without it a run with a flux burst gives data
    whose m_dot pins a level the flow does not have.

    `averaging_time` (s), the length of the run's sample window, goes into the metadata
    (`averaging_time`): what the data's averages are over.  `run_noise` is the run's own
    relative point noise (the realisation's: another seed's run differs by sqrt(2) of it), which
    a time average over a finite window carries as a PIV mean does its sampling error; it adds
    to vy_err in quadrature, vy_err = |vy| sqrt(noise^2 + run_noise^2), and not to vy (the
    run's profiles already hold it).
    """
    camera = dict(camera or {})
    if camera:
        ys = sorted({r["y"] for r in rows})
        seen = []
        for y in ys:
            line = sorted((r for r in rows if r["y"] == y), key=lambda r: r["x"])
            xs = np.array([r["x"] for r in line])
            kw = dict(scale=camera.get("piv_scale", 1.0), offset=camera.get("piv_offset", 0.0),
                      window=camera.get("piv_window", 0.0))
            vy = camera_view(xs, [r["vy"] for r in line], xs, **kw)
            vx = camera_view(xs, [r["vx"] for r in line], xs, **kw)
            seen += [dict(r, vy=float(a), vx=float(b)) for r, a, b in zip(line, vy, vx)]
        rows = seen
    ok = [r for r in rows if np.isfinite(r["vy"])]
    y = np.array([r["y"] for r in ok])
    x = np.array([r["x"] for r in ok])
    vy = np.array([r["vy"] for r in ok])
    vx = np.array([r["vx"] for r in ok])
    vy_n = vy * (1.0 + noise * rng.standard_normal(vy.size))
    vx_n = vx + noise * np.abs(vy) * rng.standard_normal(vx.size)
    m = mass_flux * (1.0 + noise * rng.standard_normal())
    cols = {"y": y, "x": x, "vy": vy_n, "vy_err": math.hypot(noise, run_noise) * np.abs(vy),
            "vx": vx_n}
    m_err = math.hypot(noise * abs(mass_flux), float(mass_flux_err or 0.0))
    meta = {"mass_flux": float(m), "mass_flux_err": float(m_err),
            "source": "fempic synthesize"}
    if averaging_time is not None:
        meta["averaging_time"] = float(averaging_time)
    if run_noise:
        meta["run_noise"] = float(run_noise)
    return cols, meta
