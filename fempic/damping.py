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
from typing import Dict, Mapping

import numpy as np

from fempic.registry import register_in

__all__ = ["DAMPING_MODELS", "NoDamping", "Relaxation", "make_damping"]

DAMPING_MODELS: Dict[str, type] = {}


def _register(name):
    return register_in(DAMPING_MODELS, name)


@_register("none")
class NoDamping:
    """No collision damping: ``apply`` returns the velocities unchanged (a copy)."""

    active = False
    defaults: dict = {}

    def __init__(self):
        pass

    def apply(self, v, v_bar, dt, eps_p=None, u_sqr=None, d=None):
        return np.array(v, dtype=float, copy=True)


@_register("relaxation")
class Relaxation:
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
    #: coefficients a case file's [damping] table may set (discovered by fempic.case)
    defaults = {"e": 0.9}

    def __init__(self, tau_D=None, e=0.9, eps_cp=None, d=None):
        if tau_D is not None:
            tau_D = _positive("damping.tau_D", tau_D)
        self.tau_D = tau_D
        try:
            self.e = float(e)
        except (TypeError, ValueError):
            raise ValueError(f"damping.e = {e!r} must be a number in [0, 1]") from None
        if not 0.0 <= self.e <= 1.0:
            raise ValueError(f"damping.e = {e!r} is out of range; allowed: [0, 1]")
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


def make_damping(name, **coeffs):
    """Build the damping model ``name`` (the case file's ``damping.model``).

    ``name`` may also be the ``[damping]`` table as a mapping with a ``model`` key, or a whole
    case (an object with ``damping.model``, ``damping.coeffs`` and ``particles.eps_cp``,
    ``particles.diameter``, which the relaxation model's collision-time estimate uses).  Unknown
    names or coefficients raise ValueError naming the key, the value and what is allowed.
    """
    extra = {}
    if isinstance(name, Mapping):
        table = dict(name)
        name = table.pop("model", None)
        table.update(coeffs)
        coeffs = table
    elif not isinstance(name, str) and hasattr(name, "damping"):
        case = name
        name = case.damping.model
        table = dict(getattr(case.damping, "coeffs", None) or {})
        table.update(coeffs)
        coeffs = table
        par = getattr(case, "particles", None)
        if par is not None:
            extra = {"eps_cp": par.eps_cp, "d": par.diameter}
    if not isinstance(name, str) or name not in DAMPING_MODELS:
        raise ValueError(f"damping.model = {name!r} is not a damping model; "
                         f"allowed: {', '.join(sorted(DAMPING_MODELS))}")
    cls = DAMPING_MODELS[name]
    import inspect
    allowed = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    for key in coeffs:
        if key not in allowed:
            raise ValueError(f"damping.{key} = {coeffs[key]!r} is not a coefficient of damping "
                             f"model {name!r}; allowed: {', '.join(allowed) or '(none)'}")
    for key, val in extra.items():
        if key in allowed and key not in coeffs:
            coeffs[key] = val
    return cls(**coeffs)
