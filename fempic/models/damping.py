r"""Collision damping: the right-hand side (f_D - f) / tau_D of the paper's eq. (3).

The particle distribution function f relaxes towards f_D, the distribution with every parcel
moving at the local mass-averaged particle velocity v_bar, over the collision damping time
tau_D.  For parcels this is a relaxation of each parcel's velocity towards v_bar(x_p):

    dv/dt = -(v - v_bar) / tau_D   =>   v <- v_bar + (v - v_bar) exp(-dt / tau_D)      (exact)

for v_bar and tau_D frozen over the step.  Selected by ``damping.model``:

- ``"none"``: no damping.
- ``"relaxation"`` (the default, as in demos/cases): the exponential relaxation above.  tau_D
  is the coefficient ``damping.tau_D`` (s) when given; otherwise it is estimated per parcel
  from the local volume fraction and velocity fluctuation (:meth:`Relaxation.collision_time`).

The caller supplies v_bar at the parcels (the projected mass-averaged particle velocity,
interpolated back), and for the estimated tau_D also eps_p and the mean square velocity
fluctuation <|v - v_bar|^2> at the parcels.  Everything is vectorised over parcels.

Because each parcel moves along the straight line to v_bar by the same fraction, a group of
parcels sharing one v_bar that is their mass-weighted mean keeps its momentum exactly, and
the spread v - v_bar decays by exactly exp(-dt / tau_D) per step.
"""
from __future__ import annotations

import math

import numpy as np

from fempic.registry import Coefficient, Model, declare

__all__ = ["DAMPING", "NoDamping", "Relaxation"]

DAMPING = declare("damping", "collision damping (eq. 3's right-hand side)",
                  default="relaxation", context=("eps_cp", "d"))


@DAMPING.register("none")
class NoDamping(Model):
    """No collision damping: ``apply`` returns the velocities unchanged (a copy).

    Context (every damping model): eps_cp (particles.eps_cp) and d (particles.diameter)."""

    active = False

    def __init__(self, eps_cp=None, d=None):
        pass

    def apply(self, v, v_bar, dt, eps_p=None, u_sqr=None, d=None):
        return np.array(v, dtype=float, copy=True)


@DAMPING.register("relaxation")
class Relaxation(Model):
    r"""Relaxation of parcel velocities towards the local mass-averaged velocity (eq. 3 RHS).

        v_new = v_bar + (v - v_bar) exp(-dt / tau_D)

    Coefficients (case file ``[damping]``):

    - ``tau_D`` (s): a fixed collision damping time.  When absent, tau_D is estimated per
      parcel by :meth:`collision_time` from
    - ``e`` (default 0.9): particle-particle coefficient of restitution in that estimate,
    - ``eps_cp``: close-pack fraction (the case's ``particles.eps_cp``),
    - ``d``: particle diameter (``particles.diameter``), r_32 = d / 2 for monodisperse beads.
    """

    active = True
    coefficients = (
        Coefficient("tau_D", None, "s", "collision damping time of the parcel velocity "
                    "towards the local mean particle velocity (eq 3's (f_D - f)/tau_D); "
                    "omitted: estimated per parcel", lo=0.0, lo_open=True),
        Coefficient("e", 0.9, "-", "particle-particle restitution coefficient in the "
                    "estimated tau_D", lo=0.0, hi=1.0))

    def __init__(self, tau_D=None, e=0.9, eps_cp=None, d=None):
        c = self.all_coefficients()
        self.tau_D = None if tau_D is None else c["tau_D"].check("damping.tau_D", tau_D)
        self.e = c["e"].check("damping.e", e)
        self.eps_cp = None if eps_cp is None else _positive("particles.eps_cp", eps_cp)
        if self.eps_cp is not None and self.eps_cp >= 1.0:
            raise ValueError(f"particles.eps_cp = {eps_cp!r} must be < 1")
        self.d = None if d is None else _positive("particles.diameter", d)
        if tau_D is None and (self.eps_cp is None or self.d is None):
            raise ValueError("damping.model = 'relaxation' without damping.tau_D needs "
                             "particles.eps_cp and particles.diameter for the collision-time "
                             "estimate")

    def collision_time(self, eps_p, u_sqr, d=None):
        r"""Estimated collision damping time tau_D (s) per parcel.

            1 / tau_D = (16 / sqrt(3 pi)) ((1 - e^2) / 4) eps_p sqrt(<|v - v_bar|^2>) / r_32
                        * eps_cp / max(eps_cp - eps_p, 1e-12)

        with r_32 = d / 2.  Source: this is the "equilibrium" time-scale model of OpenFOAM's
        MPPIC library (src/lagrangian/intermediate/submodels/MPPIC/TimeScaleModels/equilibrium,
        whose header cites O'Rourke, Zhao & Snider, Chem. Eng. Sci. 64 (2009) 1784-1797); it is
        the time scale OpenFOAM's Relaxation damping model (which cites O'Rourke & Snider,
        Chem. Eng. Sci. 65 (2010) 6014-6028, "An improved collision damping time for MP-PIC
        calculations of dense particle flows ...") applies.  We could not read the 2010 paper
        itself; the formula is taken from that open implementation and is the collision
        frequency of particles with velocity fluctuation sqrt(<|v'|^2>) at mean free path
        ~ r / eps_p, enhanced by the radial distribution eps_cp / (eps_cp - eps_p) and scaled
        by the fraction (1 - e^2) of fluctuation energy a collision removes.
        u_sqr = 0 (no fluctuation) gives tau_D = inf: no damping.
        """
        if self.eps_cp is None:
            raise ValueError("collision_time needs particles.eps_cp")
        d = self.d if d is None else d
        if d is None:
            raise ValueError("collision_time needs particles.diameter")
        eps_p = np.clip(np.asarray(eps_p, dtype=float), 0.0, None)
        u_sqr = np.clip(np.asarray(u_sqr, dtype=float), 0.0, None)
        a = 16.0 / math.sqrt(3.0 * math.pi) * 0.25 * (1.0 - self.e ** 2)
        r32 = 0.5 * d
        one_by_tau = (a * eps_p * np.sqrt(u_sqr) / r32
                      * self.eps_cp / np.maximum(self.eps_cp - eps_p, 1e-12))
        with np.errstate(divide="ignore"):
            return np.where(one_by_tau > 0.0, 1.0 / np.where(one_by_tau > 0, one_by_tau, 1.0),
                            np.inf)

    def factor(self, dt, eps_p=None, u_sqr=None, d=None):
        """exp(-dt / tau_D): scalar for a fixed tau_D, else per parcel."""
        if self.tau_D is not None:
            return math.exp(-dt / self.tau_D)
        if eps_p is None or u_sqr is None:
            raise ValueError("relaxation damping without damping.tau_D needs eps_p and u_sqr "
                             "at the parcels")
        tau = self.collision_time(eps_p, u_sqr, d)
        return np.exp(-dt / tau)

    def apply(self, v, v_bar, dt, eps_p=None, u_sqr=None, d=None):
        """Relaxed velocities v_bar + (v - v_bar) exp(-dt / tau_D); v, v_bar: (N, dim)."""
        v = np.asarray(v, dtype=float)
        v_bar = np.asarray(v_bar, dtype=float)
        f = self.factor(dt, eps_p, u_sqr, d)
        f = np.asarray(f, dtype=float)
        if f.ndim == 1 and v.ndim == 2:
            f = f[:, None]
        return v_bar + (v - v_bar) * f


def _positive(key, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{key} = {value!r} must be a positive number") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{key} = {value!r} is out of range; allowed: > 0")
    return v

