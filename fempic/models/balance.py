r"""The packing and the frictional stress of one step in one balance.

The implicit packing (fempic.models.packing) finds phi = tau_p(eps^{n+1}), the stress of the
volume fraction the step leaves, from the volume its own correction moves; the frictional
stress (fempic.models.frictional, fempic.models.rheology) then yields at mu_y phi and moves
volume as well.  Solved once each in that order (``frictional.balance_it = 1``), phi is the
pressure of a volume fraction the step does not leave: the friction's share of the motion was
never seen by the packing.  In one balance, phi is tau_p of the volume fraction after both
corrections, and the friction's yield stress is mu_y of that phi.

With F the friction's change of the nodal volume fraction, the two solves are a fixed point:

    phi(F)   = packing(eps* + F)                      (the packing of fempic.models.packing)
    du(F)    = -dt / (1 + D dt) grad phi / (rho_p eps*)        at the parcels
    delta(F) = u - u_hat                              (the friction on v* + du, with p = phi)
    G(F)_i   = (dt / m_i) int eps* delta . grad psi_i dx                                  (B1)

(G: the weak form of -dt div(eps* delta) with the boundary flux left out, so that sum_i m_i
G_i = 0: the friction moves volume, it does not make it), iterated as

    F^0 = 0,   F^{k+1} = F^k + omega_k (G(F^k) - F^k)                                    (B2)

with Aitken's dynamic relaxation omega_k = -omega_{k-1} r_{k-1} . (r_k - r_{k-1}) /
|r_k - r_{k-1}|^2, r_k = G(F^k) - F^k (Irons & Tuck 1969; as in partitioned fluid-structure
coupling, Kuettler & Wall 2008), omega_0 = 1, kept within [0.05, 1.5], until the largest
change of phi between two iterates is at most ``frictional.balance_tol`` times the largest
phi, or ``frictional.balance_it`` solves of each.  Every iterate starts from the same
predicted state (the parcels are moved once, by dt times the last iterate's du + delta at
the parcels); the frictional solve and the packing's Newton start from the previous
iterate's solution.
"""
from __future__ import annotations

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from fempic.fem import compat

__all__ = ["JointBalance"]

#: Aitken's relaxation factor is kept within this range
OMEGA_RANGE = (0.05, 1.5)


class JointBalance:
    """The packing and the frictional solve of one step, iterated to one balance (B1, B2).

    packing: the packing model; frictional: an active frictional model (its ``correction(rho_w,
    j_w, p, dt)`` and ``delta``, the vector P1 Function of u - u_hat it sets); proj, interp: the
    projection and the interpolator of the step; max_it, tol: frictional.balance_it and
    frictional.balance_tol."""

    def __init__(self, packing, frictional, proj, interp, max_it=1, tol=1e-2):
        self.packing, self.frictional = packing, frictional
        self.proj, self.interp = proj, interp
        self.comm = proj.comm
        self.max_it, self.tol = int(max_it), float(tol)
        Q = proj.Q1
        self._eps = fem.Function(Q)
        self._target = fem.Function(Q, name="eps_balance")
        q = ufl.TestFunction(Q)
        self._flux_form = compat.form(self._eps * ufl.inner(frictional.delta, ufl.grad(q))
                                      * ufl.dx)
        self.iterations = 0          # solves of each in the last step
        self.change = 0.0            # the last iterate's relative change of phi
        self.history = []            # the relative change of phi of every iterate, last step
        self.converged = True
        self.packing_iterations = 0  # Newton iterations of the packing, summed over the step
        self.frictional_iterations = 0

    def _volume_change(self, dt):
        """G of (B1) from the frictional model's current delta (owned and ghost nodes)."""
        b = compat.assemble_vector(self._flux_form)
        compat.ghost_update_add(b)
        compat.ghost_update_insert(b)
        with b.localForm() as loc:
            g = dt * loc.array / self.proj.m
        b.destroy()
        return g

    def _gmax(self, a):
        return self.comm.allreduce(float(np.max(np.abs(a), initial=0.0)), op=MPI.MAX)

    def _gdot(self, a, b):
        n = self.proj.n_owned
        return self.comm.allreduce(float(a[:n] @ b[:n]), op=MPI.SUM)

    def solve(self, parcels, lam, weights, eps_star, coef, dt):
        """phi (the packing's P1 Function) and the parcels' velocity change dv (N, gdim) of one
        balance, from the predicted state: the parcels' velocities v*, their weights w_p = m_p
        (1 + D_p dt), the predicted eps* (P1 Function) and the packing coefficient c."""
        pk, fr, p = self.packing, self.frictional, parcels
        v0 = p.v
        rho_w = self.proj.deposit(weights, p, lam=lam)
        eps_here = self.interp.value(eps_star, p.cell, lam)
        self._eps.x.array[:] = eps_star.x.array
        F = np.zeros_like(eps_star.x.array)
        r_old, omega = None, 1.0
        phi_old = None
        target = eps_star
        self.packing_iterations = self.frictional_iterations = 0
        self.change, self.converged = 0.0, self.max_it == 1
        self.history = []
        for k in range(1, self.max_it + 1):
            phi = pk.solve(target, dt, coef=coef)
            self.packing_iterations += pk.iterations
            du = pk.correction_velocity(pk.gradient_at(phi, self.interp, p.cell, lam),
                                        eps_here, p.extra["D"], dt)
            j_w = self.proj.deposit(weights[:, None] * (v0 + du), p, lam=lam)
            delta = fr.correction(rho_w, j_w, phi, dt)
            self.frictional_iterations += fr.iterations
            self.iterations = k
            if phi_old is not None:
                self.change = self._gmax(phi.x.array - phi_old) / max(self._gmax(phi.x.array),
                                                                       1e-300)
                self.history.append(self.change)
                if self.change <= self.tol:
                    self.converged = True
                    break
            if k == self.max_it:
                break
            phi_old = phi.x.array.copy()
            r = self._volume_change(dt) - F
            if r_old is not None:
                dr = r - r_old
                den = self._gdot(dr, dr)
                if den > 0.0:
                    omega = min(max(-omega * self._gdot(r_old, dr) / den, OMEGA_RANGE[0]),
                                OMEGA_RANGE[1])
            F = F + omega * r
            r_old = r
            self._target.x.array[:] = eps_star.x.array + F
            target = self._target
        dv = du + self.interp.value(delta, p.cell, lam)
        return phi, dv
