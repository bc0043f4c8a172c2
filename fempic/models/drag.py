"""Interphase drag (paper eqs. 5-8), selectable by name.

Every model is a callable ``D_p(eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp) -> D`` returning the
drag coefficient D in 1/s, vectorised over numpy arrays, so that the parcel acceleration due to
drag (eq. 4, first term) is ``D (v_g - v_p)``.  ``slip = |v_g - v_p|`` (m/s) and the particle
Reynolds number is ``Re = rho_g |v_g - v_p| d / mu_g``.

All models are written in the form ``D = (18 mu_g / (rho_p d^2)) * (C_d Re / 24) * ...`` (or the
equivalent for Ergun), which stays finite as slip -> 0: a parcel at rest in still gas feels a
finite drag coefficient, never a division by zero.

Run-time selection works like OpenFOAM's: ``DRAG.create("wenyu_ergun", low=0.75)`` (or
``DRAG.create(case.drag)``) looks the name up in the family's table (fempic.registry) and
passes the case file's ``[drag]`` coefficients on to the model.

Helpers used by verification tests elsewhere:

- ``terminal_velocity(model, d, rho_p, rho_g, mu_g, g)``: single particle settling in still gas,
- ``minimum_fluidisation_velocity(model, d, rho_p, rho_g, mu_g, eps_p, eps_cp, g)``: the
  superficial gas velocity at which the drag carries the buoyant weight of a fixed bed,
- ``drag_update`` / ``drag_update_exact``: the implicit parcel velocity update over one step.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping

import numpy as np

from fempic.errors import CaseError
from fempic.registry import Coefficient, Model, declare

__all__ = [
    "DRAG", "DragModel", "WenYu", "Ergun", "WenYuErgun", "reynolds",
    "terminal_velocity", "minimum_fluidisation_velocity", "drag_update", "drag_update_exact",
]

DRAG = declare("drag", "interphase drag coefficient D_p (eqs 5-8)", default="wenyu_ergun")

_EPS_G_MIN = Coefficient("eps_g_min", 0.1, "-", "lower bound of the gas fraction entering "
                         "eps_g^-n and eps_p / eps_g (only noisy projections go below 0.3)",
                         lo=0.0, hi=1.0, lo_open=True, hi_open=True)
_EXPONENT = Coefficient("exponent", 2.65, "-", "Wen-Yu voidage exponent n (eq. 6)", lo=0.0)
_A = Coefficient("a", 180.0, "-", "viscous constant of the paper's Ergun form (eq. 7)", lo=0.0)
_B = Coefficient("b", 2.0, "-", "inertial constant of the paper's Ergun form (eq. 7)", lo=0.0)


def reynolds(slip, d, rho_g, mu_g):
    """Particle Reynolds number on the slip velocity, Re = rho_g |v_g - v_p| d / mu_g."""
    return rho_g * np.abs(slip) * d / mu_g


class DragModel(Model):
    """Base of the drag models: the common call signature.

    Subclasses declare their coefficients and implement ``D(...)``.
    The coefficient ``eps_g_min`` (default 0.1) bounds the gas fraction from below before it
    enters ``eps_g^-2.65`` or ``eps_p / eps_g``: only noisy projections ever produce eps_g < 0.3
    (eps_cp = 0.6 means eps_g >= 0.4 in a physical bed), so this changes no physical state and
    keeps the coefficient finite where the parcel-count noise would blow it up.  eps_g above 1
    (a filtered eps_p slightly negative) is clipped to 1.
    """

    coefficients = (_EPS_G_MIN,)

    def __init__(self, **coeffs):
        declared = type(self).all_coefficients()
        unknown = set(coeffs) - set(declared)
        if unknown:
            raise TypeError(f"{type(self).__name__}: not coefficients: {sorted(unknown)}")
        self.coeffs = {k: float(coeffs.get(k, c.default)) for k, c in declared.items()}
        self._check()

    def _check(self):
        """Validate model-specific coefficients (overridden where there are constraints)."""

    def _gas_fraction(self, eps_g):
        return np.clip(np.asarray(eps_g, dtype=float), self.coeffs["eps_g_min"], 1.0)

    def __call__(self, eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp):
        return self.D(self._gas_fraction(eps_g), np.abs(np.asarray(slip, dtype=float)),
                      d, rho_g, mu_g, rho_p, eps_cp)

    def D(self, eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp):  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self):
        return f"{type(self).__name__}({', '.join(f'{k}={v}' for k, v in self.coeffs.items())})"


@DRAG.register("wenyu")
class WenYu(DragModel):
    r"""Wen & Yu drag, paper eqs. (5)-(6).

    D_1 = 0.75 C_d (rho_g / rho_p) |v_g - v_p| / d, with

        C_d = (24/Re) eps_g^-n                          Re < 0.5
        C_d = (24/Re) (1 + 0.15 Re^0.687) eps_g^-n      0.5 <= Re <= 1000
        C_d = 0.44 eps_g^-n                             Re > 1000

    n = 2.65 (coefficient ``exponent``).  Written so that slip -> 0 stays finite
    (0.75 C_d rho_g |u| / (rho_p d) = (18 mu_g / (rho_p d^2)) (C_d Re / 24)):

        D_1 = (18 mu_g / (rho_p d^2)) f(Re) eps_g^-n,
        f = 1,  1 + 0.15 Re^0.687,  0.44 Re / 24   in the three branches.

    The paper's branches jump by 9 % at Re = 0.5 (1 -> 1.093) and by 0.3 % at Re = 1000;
    they are kept as printed.
    """

    coefficients = (_EXPONENT,)

    def D(self, eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp):
        Re = reynolds(slip, d, rho_g, mu_g)
        f = np.where(Re < 0.5, 1.0,
                     np.where(Re <= 1000.0, 1.0 + 0.15 * Re ** 0.687, 0.44 * Re / 24.0))
        return 18.0 * mu_g / (rho_p * d * d) * f * eps_g ** (-self.coeffs["exponent"])


@DRAG.register("ergun")
class Ergun(DragModel):
    r"""Ergun drag in the paper's form, eq. (7).

        D_2 = (a eps_p / (eps_g Re) + b) (rho_g / rho_p) |v_g - v_p| / d
            = a eps_p mu_g / (eps_g rho_p d^2) + b rho_g |v_g - v_p| / (rho_p d),

    a = 180, b = 2 (coefficients ``a``, ``b``; the paper's Carman-type constants, not Ergun's
    150 and 1.75), eps_p = 1 - eps_g.  Finite at slip 0 (the viscous term alone remains).
    """

    coefficients = (_A, _B)

    def D(self, eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp):
        eps_p = 1.0 - eps_g
        return (self.coeffs["a"] * eps_p * mu_g / (eps_g * rho_p * d * d)
                + self.coeffs["b"] * rho_g * slip / (rho_p * d))


@DRAG.register("wenyu_ergun")
class WenYuErgun(DragModel):
    r"""WenYu-Ergun blend, paper eq. (8), with the CONTINUOUS weight.

        D = D_1                                 eps_p < low  eps_cp
        D = D_1 + w (D_2 - D_1)                 low eps_cp <= eps_p <= high eps_cp
        D = D_2                                 eps_p > high eps_cp
        w = (eps_p - low eps_cp) / ((high - low) eps_cp)

    low = 0.75, high = 0.85 (coefficients ``low``, ``high``); D_1 from eq. (5)-(6) (WenYu),
    D_2 from eq. (7) (Ergun); their coefficients ``exponent``, ``a``, ``b`` are passed on.

    Which weight and why: the paper prints the weight as
    (eps_p - 0.85 eps_cp) / (0.85 eps_cp - 0.75 eps_cp), which is negative inside the band (it
    runs from -1 to 0) and would make D jump from D_1 to 2 D_1 - D_2 at the lower edge.  The text
    says the model is D_1 below the band, D_2 above it and linear between: that is the weight w
    above, which runs from 0 to 1 and makes D continuous at both band edges.
    """

    coefficients = (_EXPONENT, _A, _B,
                    Coefficient("low", 0.75, "-", "lower edge of the blend band, a fraction of "
                                "eps_cp (eq. 8)", lo=0.0),
                    Coefficient("high", 0.85, "-", "upper edge of the blend band, a fraction of "
                                "eps_cp (eq. 8), > low", lo=0.0))

    def _check(self):
        lo, hi = self.coeffs["low"], self.coeffs["high"]
        if not lo < hi:
            raise CaseError(f"drag.low = {lo!r}, drag.high = {hi!r}: need low < high")
        c = self.coeffs
        self._wenyu = WenYu(eps_g_min=c["eps_g_min"], exponent=c["exponent"])
        self._ergun = Ergun(eps_g_min=c["eps_g_min"], a=c["a"], b=c["b"])

    def weight(self, eps_p, eps_cp):
        """Blend weight w in [0, 1] of the Ergun branch."""
        lo, hi = self.coeffs["low"], self.coeffs["high"]
        return np.clip((eps_p - lo * eps_cp) / ((hi - lo) * eps_cp), 0.0, 1.0)

    def D(self, eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp):
        D1 = self._wenyu.D(eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp)
        D2 = self._ergun.D(eps_g, slip, d, rho_g, mu_g, rho_p, eps_cp)
        w = self.weight(1.0 - eps_g, eps_cp)
        return D1 + w * (D2 - D1)


def _as_model(model) -> Callable:
    if isinstance(model, str) or isinstance(model, Mapping):
        return DRAG.create(model)
    if not callable(model):
        raise ValueError(f"drag model {model!r} is neither a registered name nor a callable")
    return model


def _bracket_root(f, hi, what):
    """Grow hi until f(hi) > 0 (f(0) < 0 assumed); return hi."""
    for _ in range(200):
        if f(hi) > 0.0:
            return hi
        hi *= 2.0
    raise RuntimeError(f"{what}: no sign change of the force balance found up to {hi:g} m/s")


def terminal_velocity(model, d, rho_p, rho_g, mu_g, g=9.81, eps_cp=0.6):
    """Settling velocity (m/s, > 0) of a single particle in still, unbounded gas.

    Solves D(eps_g = 1, v_t) v_t = g (1 - rho_g / rho_p) with scipy.optimize.brentq: eq. (4)
    at steady state with v_g = 0, where the gas pressure gradient of hydrostatic gas,
    -grad p / rho_p = +(rho_g / rho_p) g, is the buoyancy.  ``model``: a name or a drag callable.
    """
    from scipy.optimize import brentq
    D = _as_model(model)
    g_eff = g * (1.0 - rho_g / rho_p)

    def balance(v):
        return float(D(1.0, v, d, rho_g, mu_g, rho_p, eps_cp)) * v - g_eff

    stokes = g_eff * rho_p * d * d / (18.0 * mu_g)
    hi = _bracket_root(balance, stokes, "terminal_velocity")
    return brentq(balance, 0.0, hi, xtol=1e-14, rtol=1e-13, maxiter=500)


def minimum_fluidisation_velocity(model, d, rho_p, rho_g, mu_g, eps_p=0.59, eps_cp=0.6, g=9.81):
    """Superficial gas velocity U_mf (m/s) that carries the buoyant weight of a fixed bed.

    Fixed bed (v_p = 0) at eps_p with upward superficial gas velocity U = eps_g v_g.  The force
    of the gas on the particles per unit volume is F = eps_p rho_p D v_g; the gas momentum
    balance (eq. 2, steady, no inertia) gives the pressure gradient -dp/dy - rho_g g = F / eps_g,
    and at minimum fluidisation that equals the bed's buoyant weight eps_p (rho_p - rho_g) g:

        D(eps_g, v_g) v_g = eps_g (1 - rho_g / rho_p) g,    U_mf = eps_g v_g.

    For the Ergun branch this is the paper's
    dp/L = 180 mu eps_p^2 U / (eps_g^3 d^2) + 2 rho_g eps_p U^2 / (eps_g^3 d) = eps_p (rho_p - rho_g) g.
    """
    from scipy.optimize import brentq
    D = _as_model(model)
    eps_g = 1.0 - eps_p
    rhs = eps_g * g * (1.0 - rho_g / rho_p)

    def balance(v):
        return float(D(eps_g, v, d, rho_g, mu_g, rho_p, eps_cp)) * v - rhs

    hi = _bracket_root(balance, 1e-3, "minimum_fluidisation_velocity")
    return eps_g * brentq(balance, 0.0, hi, xtol=1e-15, rtol=1e-13, maxiter=500)


def _column(D):
    D = np.asarray(D, dtype=float)
    return D[..., None] if D.ndim >= 1 else D


def drag_update(v_p, v_g, D, a_other, dt):
    r"""Backward-Euler parcel velocity update with implicit drag.

        (v_new - v_p) / dt = D (v_g - v_new) + a_other
        =>  v_new = (v_p + dt (D v_g + a_other)) / (1 + D dt)

    v_p, v_g: (N, dim); D: (N,) (1/s); a_other: (N, dim) or (dim,) (the other accelerations of
    eq. 4: gravity and -grad p / rho_p); dt in s.  Unconditionally stable: for D dt >> 1 it
    gives the local equilibrium v_g + a_other / D without overshoot.  First-order accurate in
    dt D; the relaxation of a slip is by 1/(1 + D dt) instead of exp(-D dt).
    """
    Dc = _column(D)
    return (np.asarray(v_p) + dt * (Dc * np.asarray(v_g) + np.asarray(a_other))) / (1.0 + Dc * dt)


def drag_update_exact(v_p, v_g, D, a_other, dt):
    r"""Exact solution of dv/dt = D (v_g - v) + a_other over dt, v_g, D, a_other frozen.

        v_new = v_p + dt (D (v_g - v_p) + a_other) phi_1(D dt),   phi_1(x) = (1 - e^-x) / x

    i.e. v_new = v_inf + (v_p - v_inf) e^{-D dt} with v_inf = v_g + a_other / D, written with
    phi_1 (computed by expm1) so that D -> 0 gives v_p + a_other dt exactly.  Also
    unconditionally stable; exact for frozen coefficients.
    """
    Dc = _column(D)
    x = Dc * dt
    with np.errstate(invalid="ignore", divide="ignore"):
        phi1 = np.where(x > 1e-12, -np.expm1(-x) / np.where(x > 1e-12, x, 1.0), 1.0 - 0.5 * x)
    v_p = np.asarray(v_p)
    return v_p + dt * (Dc * (np.asarray(v_g) - v_p) + np.asarray(a_other)) * phi1
