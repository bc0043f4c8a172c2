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
from numba import njit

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

    def _args(self):
        return self.p_s, self.beta, self.zeta, self.eps_cp

    def tau(self, eps_p):
        """tau_p(eps_p), eq. (9), Pa; eps_p < 0 -> 0; eps_p >= 1 -> inf."""
        e = np.asarray(eps_p, dtype=float)
        out = np.empty(e.size)
        _tau(np.ascontiguousarray(e).ravel(), *self._args(), out)
        return out.reshape(e.shape) if e.ndim else out[0]

    def dtau(self, eps_p):
        r"""d tau_p / d eps_p (Pa).

        first branch (eps_cp - e >= zeta (1 - e)):
            p_s beta e^(beta-1) / (eps_cp - e) + p_s e^beta / (eps_cp - e)^2
        zeta branch:
            p_s beta e^(beta-1) / (zeta (1 - e)) + p_s e^beta / (zeta (1 - e)^2)
        At the switch point eps_s the first branch's (left) value is returned.
        """
        e = np.asarray(eps_p, dtype=float)
        out = np.empty(e.size)
        _dtau(np.ascontiguousarray(e).ravel(), *self._args(), out)
        return out.reshape(e.shape) if e.ndim else out[0]

    def eps_of_tau(self, tau, tol=1e-15, max_it=200, guess=None):
        r"""Inverse of eq. (9): the eps_p in [0, 1) with tau_p(eps_p) = tau (per value, compiled).

        Safeguarded Newton on h(e) = log tau_p(e) - log tau (monotone increasing;
        h = beta log e - log(den(e)) - log(tau / p_s), h' = beta / e - den' / den), inside a
        bracket that is known analytically for each branch, falling back to bisection whenever
        a Newton step leaves the bracket.  With K = tau / p_s:
          first branch (tau <= tau_s):  e in [max(0, eps_cp - eps_cp^beta / K),
                                               min(eps_s, (K eps_cp)^(1/beta))]
          zeta branch (tau > tau_s):    e in [max(eps_s, 1 - 1/(zeta K)),
                                               1 - eps_s^beta / (zeta K)]
        tau <= 0 -> 0.  guess (same shape as tau, optional): a starting point, e.g. the
        previous Newton iterate's eps (used where it lies inside the bracket).  Each value is
        its own Newton loop (fempic.models.stress._eps_of_tau), stopping when it converges.
        """
        t = np.asarray(tau, dtype=float)
        g = np.full(t.size, -1.0) if guess is None else \
            np.ascontiguousarray(np.asarray(guess, dtype=float)).ravel()
        out = np.empty(t.size)
        _eps_of_tau(np.ascontiguousarray(t).ravel(), g, *self._args(), self.eps_s, self.tau_s,
                    tol, max_it, out)
        return out.reshape(t.shape)


# ----------------------------------------------------------------------------------------------
# Kernels: eq. (9), its derivative and its inverse, one value at a time
# ----------------------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def _tau1(e, p_s, beta, zeta, eps_cp):
    if e >= 1.0:
        return np.inf
    ep = max(e, 0.0)
    return p_s * ep ** beta / max(eps_cp - ep, zeta * (1.0 - ep))


@njit(cache=True, error_model="numpy")
def _dtau1(e, p_s, beta, zeta, eps_cp):
    e = max(e, 0.0)
    if e >= 1.0:
        return np.inf
    a = eps_cp - e
    b = zeta * (1.0 - e)
    if a >= b:
        den, dden = a, -1.0
    else:
        den, dden = b, -zeta
    return p_s * beta * e ** (beta - 1.0) / den - p_s * e ** beta * dden / (den * den)


@njit(cache=True, error_model="numpy")
def _tau(e, p_s, beta, zeta, eps_cp, out):
    for j in range(e.size):
        out[j] = _tau1(e[j], p_s, beta, zeta, eps_cp)


@njit(cache=True, error_model="numpy")
def _dtau(e, p_s, beta, zeta, eps_cp, out):
    for j in range(e.size):
        out[j] = _dtau1(e[j], p_s, beta, zeta, eps_cp)


@njit(cache=True, error_model="numpy")
def _eps_of_tau(tau, guess, p_s, beta, zeta, eps_cp, eps_s, tau_s, tol, max_it, out):
    """The safeguarded Newton of HarrisCrighton.eps_of_tau for each value (guess < 0: none),
    on h = log tau_p - log tau written with logarithms only (no powers)."""
    top = np.nextafter(1.0, 0.0)
    log_ps = np.log(p_s)
    ecp_b, es_b = eps_cp ** beta, eps_s ** beta
    for j in range(tau.size):
        t = tau[j]
        if not t > 0.0:
            out[j] = 0.0
            continue
        K = t / p_s
        if t <= tau_s:
            lo = max(0.0, eps_cp - ecp_b / K)
            hi = min(eps_s, (K * eps_cp) ** (1.0 / beta))
        else:
            lo = max(eps_s, 1.0 - 1.0 / (zeta * K))
            hi = 1.0 - es_b / (zeta * K)
        hi = min(max(hi, lo), top)
        logt = np.log(t) - log_ps
        x = 0.5 * (lo + hi)
        if lo < guess[j] < hi:
            x = guess[j]
        for _ in range(max_it):
            # h = log tau_p(x) - log t = beta log x - log den(x) - log(t / p_s), h' = tau'/tau
            a = eps_cp - x
            b = zeta * (1.0 - x)
            if a >= b:
                h = beta * np.log(x) - np.log(a) - logt
                dh = beta / x + 1.0 / a
            else:
                h = beta * np.log(x) - np.log(b) - logt
                dh = beta / x + 1.0 / (1.0 - x)
            if h < 0.0:
                lo = x
            if h > 0.0:
                hi = x
            xn = x - h / dh
            # outside the bracket: bisect (a step below round-off leaves xn = x on the
            # bracket's end, which is convergence, not a reason to bisect)
            if not np.isfinite(xn) or xn < lo or xn > hi:
                xn = 0.5 * (lo + hi)
            step = abs(xn - x)
            x = xn
            hh = max(hi, 1e-300)
            if step <= tol * max(xn, 1e-300) or h == 0.0 or \
                    hi - lo <= 4.0 * (np.nextafter(hh, np.inf) - hh):
                break
        out[j] = x


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the kernels above; the seconds it took."""
    import time
    t0 = time.perf_counter()
    hc = HarrisCrighton(100.0, 3.0, 1e-7, 0.6)
    hc.eps_of_tau(hc.tau(np.array([0.3, 0.59999])))
    hc.dtau(np.array([0.3]))
    return time.perf_counter() - t0
