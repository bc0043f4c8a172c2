r"""The particle normal stress tau_p(eps_p) (paper eq. 9), selected by ``stress.model``.

``"harris_crighton"`` -> :class:`HarrisCrighton`, the stress itself with its derivative and its
inverse (the implicit packing, fempic.models.packing, solves for tau_p at the new level and
needs eps_p = tau_p^{-1}(phi)).

How stiff it is (paper.md, "How stiff the packing stress is"): the stress acts like a pressure
with wave speed c = sqrt(tau_p'(eps_p) / rho_p); with Table 3's parameters c = 9.3 m/s at
eps_p = 0.59 and 93 m/s at 0.599, so an explicit update on 3.33 mm cells needs dt < 3.6e-4 s
resp. 3.6e-5 s, and at eps_cp the zeta branch gives 5.4e8 Pa.  A packed bed reaches those
fractions by Poisson noise in the parcel count alone: the packing term must be implicit.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from fempic.case.schema import Particles, spec_of
from fempic.errors import CaseError
from fempic.registry import Coefficient, Model, declare

__all__ = ["STRESS", "HarrisCrighton"]

STRESS = declare("stress", "particle normal stress tau_p(eps_p) (eq. 9)",
                 default="harris_crighton", context=("eps_cp",))

_EPS_CP = spec_of(next(f for f in dataclasses.fields(Particles) if f.name == "eps_cp"))


@STRESS.register("harris_crighton")
class HarrisCrighton(Model):
    r"""Harris & Crighton particle normal stress, paper eq. (9):

        tau_p(eps_p) = p_s eps_p^beta / max(eps_cp - eps_p, zeta (1 - eps_p))      (Pa)

    Parameters (Table 3): p_s = 100 Pa (``stress.p_s``), beta = 3 (``stress.beta``),
    zeta = 1e-7 (``stress.zeta``), eps_cp = 0.60 (``particles.eps_cp``).

    The denominator switches from the first to the second ("zeta") branch at
    eps_s = (eps_cp - zeta) / (1 - zeta), just below eps_cp; beyond it tau_p grows like
    p_s eps^beta / (zeta (1 - eps)), finite up to eps_p -> 1.  tau_p is continuous and strictly
    increasing on [0, 1); its derivative jumps down at eps_s (from ~1e16 Pa to ~1e9 Pa with
    Table 3).  Negative eps_p (possible after a smoothing filter) gives tau_p = 0.

    Methods: ``tau(eps)``, ``dtau(eps)`` (d tau_p / d eps_p, each branch differentiated),
    ``eps_of_tau(tau)`` (the inverse on [0, 1), vectorised safeguarded Newton).
    """

    coefficients = (
        Coefficient("p_s", 100.0, "Pa", "stress scale p_s (Table 3)", lo=0.0, lo_open=True),
        Coefficient("beta", 3.0, "-", "exponent beta on eps_p (Table 3)", lo=0.0),
        Coefficient("zeta", 1.0e-7, "-", "regularisation zeta near packing (Table 3), < eps_cp",
                    lo=0.0, lo_open=True))

    def __init__(self, p_s, beta, zeta, eps_cp):
        c = self.all_coefficients()
        self.p_s = c["p_s"].check("stress.p_s", p_s)
        self.beta = c["beta"].check("stress.beta", beta)
        self.zeta = c["zeta"].check("stress.zeta", zeta)
        self.eps_cp = _EPS_CP.check("particles.eps_cp", eps_cp)
        if self.zeta >= self.eps_cp:
            raise CaseError(f"stress.zeta = {zeta!r}: must be smaller than particles.eps_cp = "
                            f"{eps_cp!r}")
        #: where the zeta branch takes over
        self.eps_s = (self.eps_cp - self.zeta) / (1.0 - self.zeta)
        self.tau_s = float(self.tau(self.eps_s))

    def __repr__(self):
        return (f"HarrisCrighton(p_s={self.p_s}, beta={self.beta}, zeta={self.zeta}, "
                f"eps_cp={self.eps_cp})")

    def _denominator(self, e):
        return np.maximum(self.eps_cp - e, self.zeta * (1.0 - e))

    def tau(self, eps_p):
        """tau_p(eps_p), eq. (9), Pa; eps_p < 0 -> 0; eps_p >= 1 -> inf."""
        e = np.asarray(eps_p, dtype=float)
        ep = np.maximum(e, 0.0)
        with np.errstate(divide="ignore"):
            out = self.p_s * ep ** self.beta / self._denominator(ep)
        return np.where(e >= 1.0, np.inf, out)

    def dtau(self, eps_p):
        r"""d tau_p / d eps_p (Pa).

        first branch (eps_cp - e >= zeta (1 - e)):
            p_s beta e^(beta-1) / (eps_cp - e) + p_s e^beta / (eps_cp - e)^2
        zeta branch:
            p_s beta e^(beta-1) / (zeta (1 - e)) + p_s e^beta / (zeta (1 - e)^2)
        At the switch point eps_s the first branch's (left) value is returned.
        """
        e = np.maximum(np.asarray(eps_p, dtype=float), 0.0)
        a = self.eps_cp - e
        b = self.zeta * (1.0 - e)
        first = a >= b
        den = np.where(first, a, b)
        dden = np.where(first, -1.0, -self.zeta)        # d(den)/d eps
        with np.errstate(divide="ignore", invalid="ignore"):
            num = self.p_s * e ** self.beta
            dnum = self.p_s * self.beta * e ** (self.beta - 1.0)
            out = dnum / den - num * dden / (den * den)
        return np.where(e >= 1.0, np.inf, out)

    def eps_of_tau(self, tau, tol=1e-15, max_it=200, guess=None):
        r"""Inverse of eq. (9): the eps_p in [0, 1) with tau_p(eps_p) = tau (vectorised).

        Safeguarded Newton on h(e) = log tau_p(e) - log tau (monotone increasing), inside a
        bracket that is known analytically for each branch, falling back to bisection whenever
        a Newton step leaves the bracket.  With K = tau / p_s:
          first branch (tau <= tau_s):  e in [max(0, eps_cp - eps_cp^beta / K),
                                               min(eps_s, (K eps_cp)^(1/beta))]
          zeta branch (tau > tau_s):    e in [max(eps_s, 1 - 1/(zeta K)),
                                               1 - eps_s^beta / (zeta K)]
        tau <= 0 -> 0.  guess (same shape as tau, optional): a starting point, e.g. the
        previous Newton iterate's eps (used where it lies inside the bracket).
        """
        t = np.asarray(tau, dtype=float)
        shape = t.shape
        t = t.ravel()
        out = np.zeros_like(t)
        pos = t > 0.0
        if not np.any(pos):
            return out.reshape(shape)
        tp = t[pos]
        K = tp / self.p_s
        beta, ecp, es, z = self.beta, self.eps_cp, self.eps_s, self.zeta
        first = tp <= self.tau_s
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            lo = np.where(first, np.maximum(0.0, ecp - ecp ** beta / K),
                          np.maximum(es, 1.0 - 1.0 / (z * K)))
            hi = np.where(first, np.minimum(es, (K * ecp) ** (1.0 / beta)),
                          1.0 - es ** beta / (z * K))
        hi = np.minimum(np.maximum(hi, lo), np.nextafter(1.0, 0.0))
        logt = np.log(tp)
        x = 0.5 * (lo + hi)
        if guess is not None:
            g0 = np.asarray(guess, dtype=float).ravel()[pos]
            inside = (g0 > lo) & (g0 < hi)
            x[inside] = g0[inside]
        active = np.ones(x.shape, dtype=bool)
        for _ in range(max_it):
            xa = x[active]
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = self.tau(xa)
                h = np.log(ta) - logt[active]
                dh = self.dtau(xa) / ta
            # bracket update (h increasing)
            lo_a, hi_a = lo[active], hi[active]
            lo_a = np.where(h < 0.0, xa, lo_a)
            hi_a = np.where(h > 0.0, xa, hi_a)
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = xa - h / dh
            bad = ~np.isfinite(xn) | (xn <= lo_a) | (xn >= hi_a)
            xn = np.where(bad, 0.5 * (lo_a + hi_a), xn)
            step = np.abs(xn - xa)
            lo[active], hi[active], x[active] = lo_a, hi_a, xn
            done = (step <= tol * np.maximum(xn, 1e-300)) | (h == 0.0) | \
                   (hi_a - lo_a <= 4.0 * np.spacing(np.maximum(hi_a, 1e-300)))
            idx = np.flatnonzero(active)
            active[idx[done]] = False
            if not np.any(active):
                break
        out[pos] = x
        return out.reshape(shape)
