r"""The dense granular rheology mu(I) of the particle phase: a model extension
(``frictional.model = "mu_i"``).

A bed of beads at its packing is neither a liquid (the paper's eq. 9 alone: no shear strength)
nor a rigid-plastic Coulomb solid (``frictional.model = "coulomb"``: its strength does not grow
with the shear rate, so a sheared bed moves as a plug).  Dense granular flows of glass beads
follow the mu(I) law (GDR MiDi, Eur. Phys. J. E 14, 341, 2004; Jop, Forterre & Pouliquen,
Nature 441, 727, 2006): the deviatoric stress is along the strain rate with a friction
coefficient that grows with the inertial number I,

    sigma_f = mu(I) p dev D / |dev D|,     |A| = sqrt(2 A:A),   gamma_dot = |dev D(u)|
    mu(I) = mu_s + (mu_2 - mu_s) / (I_0 / I + 1),     I = gamma_dot d / sqrt(p / rho_s)   (R1)

(d the bead diameter, ``particles.diameter``; rho_s the bead density, ``particles.density``;
glass beads: mu_s = tan 20.9 deg, mu_2 = tan 32.8 deg, I_0 = 0.279, Jop et al. 2006).  Below
|sigma| = mu_s p the bed is rigid; the friction never exceeds mu_2 p, so a layer steeper than
atan(mu_2) accelerates.  p is the pressure the contact network carries: the implicit packing's
phi of this step (its multiplier of the constraint eps_p <= eps_cp, fempic.models.packing), the
same p that the side-wall friction (walls.mu_w, Jop, Forterre & Pouliquen, JFM 541, 167, 2005:
-2 mu_w p / D over the gap) and the yield threshold frictional.eps_min (F0) read.

Split, (R1) is a yield stress plus a viscosity,

    |sigma_f| = mu_s p + eta gamma_dot,
    eta = (mu_2 - mu_s) p / ((I_0 + I) sqrt(p / rho_s)) d
        = (mu_2 - mu_s) d sqrt(rho_s p) / (I_0 + I)                                     (R2)

and the step (S2) with it is the convex problem (C1) of fempic.models.frictional.PlasticALG2
with mu_y = mu_s and this eta, solved exactly by the same augmented-Lagrangian iterations (no
regularisation: a region below mu_s p is rigid, without creep).  eta is per cell (DG0), from
this step's p and the strain rate of the previous step's solution (a Picard lag in I, so the
step stays one convex solve); in a steady flow the lag vanishes.  Where p = 0 (a loose bed, or
below frictional.eps_min) there is neither yield stress nor viscosity.

Verification (tests/test_rheology.py): the steady flow down an inclined plane against Bagnold's
profile u(z) ~ h^{3/2} - (h - z)^{3/2} of (R1); no flow below atan(mu_s); acceleration above
atan(mu_2); momentum moved between parcels only; a slab between walls held below yield.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from fempic.errors import CaseError
from fempic.fem import compat
from fempic.models.frictional import FRICTIONAL, PlasticALG2, dev_strain
from fempic.registry import Coefficient

__all__ = ["MuIRheology", "mu_of_I"]


def mu_of_I(I, mu_s, mu_2, I_0):
    """The friction coefficient mu(I) of (R1)."""
    I = np.asarray(I, float)
    return mu_s + (mu_2 - mu_s) * I / (I_0 + I)


@FRICTIONAL.register("mu_i")
class MuIRheology(PlasticALG2):
    r"""The mu(I) rheology (R1), solved as the yield stress mu_s p plus the viscosity eta of
    (R2) in the augmented-Lagrangian step (C1)-(C3) of PlasticALG2.

    Coefficients: mu_s, mu_2 (mu_2 > mu_s), I_0, with the frictional family's no_slip,
    eps_min, max_it, tol, mu_wall; d and rho_s from the context (particles.diameter,
    particles.density)."""

    coefficients = (
        Coefficient("mu_s", math.tan(math.radians(20.9)), "-",
                    "static friction coefficient: below mu_s p the bed is rigid (glass beads: "
                    "tan 20.9 deg, Jop et al. 2006)", lo=0.0, lo_open=True),
        Coefficient("mu_2", math.tan(math.radians(32.8)), "-",
                    "friction coefficient at large inertial number, > mu_s (glass beads: "
                    "tan 32.8 deg)", lo=0.0, lo_open=True),
        Coefficient("I_0", 0.279, "-", "inertial number at which mu is half-way from mu_s to "
                    "mu_2 (glass beads: 0.279)", lo=0.0, lo_open=True))

    def __init__(self, proj, facet_tags, tags, interp, stress=None, petsc_options=None,
                 mu_s=math.tan(math.radians(20.9)), mu_2=math.tan(math.radians(32.8)),
                 I_0=0.279, no_slip="obstacle", eps_min=0.0, max_it=30, tol=1e-3,
                 mu_wall=None, diameter=None, rho_p=None, relaxation=1.6, penalty_balance=2.0,
                 balance_it=1, balance_tol=1e-2, wall_stress="phi"):
        c = self.all_coefficients()
        mu_s = c["mu_s"].check("frictional.mu_s", mu_s)
        mu_2 = c["mu_2"].check("frictional.mu_2", mu_2)
        self.I_0 = c["I_0"].check("frictional.I_0", I_0)
        self.check_together({"mu_s": mu_s, "mu_2": mu_2})
        for key, val in (("particles.diameter", diameter), ("particles.density", rho_p)):
            if val is None or not val > 0:
                raise ValueError(f"frictional.model = mu_i needs {key} > 0 (got {val!r})")
        super().__init__(proj, facet_tags, tags, interp, stress, petsc_options, mu_s,
                         no_slip, eps_min, max_it, tol, mu_wall, diameter, rho_p, relaxation,
                         penalty_balance, balance_it, balance_tol, wall_stress)
        self.mu_s, self.mu_2 = mu_s, mu_2

    @classmethod
    def check_together(cls, coeffs):
        super().check_together(coeffs)
        mu_s, mu_2 = coeffs["mu_s"], coeffs["mu_2"]
        if not mu_2 > mu_s:
            raise CaseError(f"frictional.mu_2 = {mu_2!r}: must be > frictional.mu_s = "
                            f"{mu_s!r} (mu(I) grows from mu_s to mu_2)")

    def _update_viscosity(self):
        """eta of (R2) per owned cell, from tau_y = mu_s p (self._tau) and the strain rate of
        the last step's velocity (self.u)."""
        _viscosity_cells(self.u.x.array.reshape(-1, self.gdim), self._vdofs, self._dgs,
                         self._A_bary, self._tau.x.array, self.mu_s, self.mu_2 - self.mu_s,
                         self.I_0, float(self.diameter), float(self.rho_p), self._n_own,
                         self.eta.x.array)
        compat.scatter_forward(self.eta)

    def inertial_number(self):
        """I of (R1) per owned cell from the current velocity and pressure (for output and
        tests); NaN where p = 0."""
        gd = self.gdim
        out = np.empty(self._n_own)
        _inertial_cells(self.u.x.array.reshape(-1, gd), self._vdofs, self._dgs, self._A_bary,
                        self._tau.x.array, self.mu_s, float(self.diameter), float(self.rho_p),
                        self._n_own, out)
        return out


@njit(cache=True)
def _cell_rate(u, vdofs, A, c):
    """|dev D(u)| = sqrt(2 dev D : dev D) in cell c (P1 velocity: grad u constant there)."""
    gd = u.shape[1]
    G = np.empty((gd, gd))
    D = np.empty((gd, gd))
    dev_strain(u, vdofs, A, c, G, D)
    d2 = 0.0
    for i in range(gd):
        for j in range(gd):
            d2 += D[i, j] * D[i, j]
    return np.sqrt(2.0 * d2)


@njit(cache=True)
def _viscosity_cells(u, vdofs, dgs, A, tau, mu_s, dmu, I_0, d, rho_s, n_own, eta):
    """eta = dmu d sqrt(rho_s p) / (I_0 + I), I = gamma_dot d / sqrt(p / rho_s), p = tau /
    mu_s, per owned cell (R2); 0 where p <= 0."""
    for c in range(n_own):
        q = dgs[c]
        p = tau[q] / mu_s
        if p <= 0.0:
            eta[q] = 0.0
            continue
        I = _cell_rate(u, vdofs, A, c) * d / np.sqrt(p / rho_s)
        eta[q] = dmu * d * np.sqrt(rho_s * p) / (I_0 + I)


@njit(cache=True)
def _inertial_cells(u, vdofs, dgs, A, tau, mu_s, d, rho_s, n_own, out):
    for c in range(n_own):
        p = tau[dgs[c]] / mu_s
        out[c] = _cell_rate(u, vdofs, A, c) * d / np.sqrt(p / rho_s) if p > 0.0 else np.nan
