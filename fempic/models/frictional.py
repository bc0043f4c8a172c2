r"""Frictional (Coulomb) shear stress of the dense particle phase: a model extension.

The paper's particle stress, eq. (9), is an isotropic pressure: it resists compression but a
bed has no shear strength, so it drains like a liquid (m_dot ~ W H^{1/2}, docs/paper-comparison
"The discharge law") and parts at a stagnation point instead of resting on an obstacle.  Real
beads at eps_p near eps_cp are a Coulomb material: they stay rigid until the shear stress
reaches sin(phi_f) times the normal stress.  Selected by ``frictional.model``:

- ``"none"`` (the default; the paper's model);
- ``"schaeffer"``: Schaeffer's (1987) frictional viscosity, as MFiX and OpenFOAM's
  twoPhaseEulerFoam use it, with the model's own granular pressure phi = tau_p (eq. 9, the
  implicit packing's solution of the previous step) as the frictional pressure:

      sigma_f = 2 mu_f dev(D(u)),     mu_f = sin(phi_f) phi / sqrt(4 I_2D + gamma_0^2),   (S1)

  D(u) = sym(grad u) of the mass-averaged particle velocity u, I_2D = dev(D):dev(D) / 2 its
  second invariant (``dev`` in the mesh's dimension).  Where it shears, |sigma_f| =
  sin(phi_f) phi: the Coulomb (Drucker-Prager) yield stress; below yield the material creeps
  with strain rates below the regularisation rate gamma_0 (``frictional.gamma_0``);
- ``"coulomb"``: the same stress in its rate-independent limit gamma_0 -> 0, solved exactly
  (:class:`CoulombPlastic`, eqs C1, C2: augmented-Lagrangian iterations): a region whose
  stress stays below yield is rigid, without creep;
- ``"mu_i"``: the dense granular rheology mu(I) (fempic.models.rheology): the yield stress
  mu_s phi of the same iterations plus the rate-dependent part as a viscosity.

Both take ``frictional.eps_min`` (MFiX's EPS_F_MIN, OpenFOAM's alphaMinFriction): the bed
has frictional strength only where it holds an enduring contact network,

      yield pressure = phi  where phi >= p_min = tau_p(eps_min),  0 elsewhere             (F0)

(per cell; 0, the default, keeps it everywhere), in (S1), (C1) and the wall friction (C3).

Time integration (fempic.simulation step 6, on the velocity v* after this step's packing
correction, with its phi; the parcels then move by dt times the change): the parcels'
momentum is deposited on P1, with the weights w_p = m_p (1 + D_p dt) that the
implicit drag gives every correction (as the packing and the side-wall friction do),
rho_w = sum phi_i w_p / V_i and j_w = sum phi_i w_p v*_p / V_i.  The frictional momentum
balance over the step is backward Euler in u, with mu_f lagged (its strain rate from the
previous step's u):

      (rho_w / dt) (u - j_w / rho_w) = div(2 mu_f dev(D(u)))                               (S2)

weakly with a lumped mass: (rho_w,i m_i / dt) u_i + sum_j A_ij u_j = j_w,i m_i / dt, A the
form int 2 mu_f dev(D(u)) : D(w) dx.  Boundaries named in ``frictional.no_slip`` are rough
(u = 0: the beads there rest on the surface); elsewhere the traction is free.  Each parcel
gets the FLIP increment v*_p += u(x_p) - u_hat(x_p), u_hat = j_w / rho_w.

(The coulomb model solves the same balance with the plastic stress in place of 2 mu_f dev D.)

Properties (tests/test_frictional.py): a rigid motion is untouched (D = 0); without rough
boundaries sum_p w_p dv_p = sum_i m_i rho_w,i (u - u_hat)_i = -sum_ij A_ij u_j = 0, since
A 1 = 0: the friction only moves momentum between parcels, and with rough boundaries the
change is their reaction force; a slab between two rough walls slides under gravity with the
Coulomb acceleration g - sin(phi_f) phi / (rho_m b) when its yield is exceeded and holds when
it is not (b the half width, rho_m the mixture's particle density).
"""
from __future__ import annotations

import math

import numpy as np
import ufl
from dolfinx import fem
from numba import njit
from mpi4py import MPI
from petsc4py import PETSc

from fempic.fem import compat
from fempic.errors import CaseError
from fempic.registry import Coefficient, Model, declare, format_value

__all__ = ["FRICTIONAL", "NoFrictionalStress", "SchaefferFriction", "PlasticALG2",
           "CoulombPlastic", "NO_SLIP_CHOICES"]

FRICTIONAL = declare("frictional", "frictional shear stress of the dense bed (a model "
                     "extension)", default="none",
                     context=("proj", "facet_tags", "tags", "interp", "stress",
                              "petsc_options", "diameter", "rho_p"))

#: frictional.no_slip -> the boundary names (fempic.fem.geometry.TAGS) that are rough
NO_SLIP_CHOICES = {"obstacle": ("obstacle",), "walls": ("walls",),
                   "obstacle+walls": ("obstacle", "walls"), "none": ()}


@FRICTIONAL.register("none")
class NoFrictionalStress(Model):
    """The paper's model: the bed has no shear strength (eq. 9 alone).  ``active`` is False,
    so the step does not call it.

    Context (every frictional model): proj (fempic.fem.projection.Projector), facet_tags and
    tags (the mesh's facet markers and the name -> marker map), interp
    (fempic.fem.interpolation.Interpolator), stress (the particle-stress model, for
    eps_min's p_min = tau_p(eps_min)), petsc_options ([solver.frictional]), diameter and
    rho_p (particles.diameter, particles.density: the rate-dependent rheology's d and rho_s)."""

    active = False
    iterations = 0

    def __init__(self, proj=None, facet_tags=None, tags=None, interp=None, stress=None,
                 petsc_options=None, diameter=None, rho_p=None):
        pass

    def reset(self):
        pass

    def state(self) -> dict:
        return {}

    def load_state(self, state) -> None:
        pass


class _FrictionBase(Model):
    """What both frictional models share: coefficients, spaces, rough boundaries, the lumped
    mass, the KSP, and the parcel side (deposit, solve, FLIP increment)."""

    active = True
    iterations = 1            # linear solves in the last step
    converged = True          # the last step's iterations met their tolerance
    residual = 0.0            # and their relative residual
    coefficients = (
        Coefficient("no_slip", "obstacle", kind="str", choices=tuple(NO_SLIP_CHOICES),
                    doc="rough boundaries (u = 0 for the frictional solve, or Coulomb wall "
                        "friction with coulomb's mu_wall): obstacle | walls | obstacle+walls | "
                        "none"),
        Coefficient("eps_min", 0.0, "-", "the bed has frictional strength only where the "
                    "packing's eps_p is at least this (OpenFOAM's alphaMinFriction, MFiX's "
                    "EPS_F_MIN): the yield pressure is tau_p where tau_p >= tau_p(eps_min), "
                    "else 0; 0 = everywhere", lo=0.0, hi=1.0, hi_open=True),
        Coefficient("balance_it", 1, "-", "solves of the packing and of the frictional stress "
                    "per step, iterated to one balance (fempic.models.balance); 1 = each "
                    "once, the packing first", kind="int", lo=1),
        Coefficient("balance_tol", 1e-2, "-", "the balance's iterations stop when phi changes "
                    "by at most this times its largest value", lo=0.0, hi=1.0, lo_open=True,
                    hi_open=True))

    def __init__(self, proj, facet_tags, tags, interp, stress=None, petsc_options=None,
                 mu_y=None, no_slip="obstacle", eps_min=0.0, diameter=None, rho_p=None,
                 balance_it=1, balance_tol=1e-2):
        c = _FrictionBase.all_coefficients()
        no_slip = c["no_slip"].check("frictional.no_slip", no_slip)
        eps_min = c["eps_min"].check("frictional.eps_min", eps_min)
        self.balance_it = c["balance_it"].check("frictional.balance_it", balance_it)
        self.balance_tol = c["balance_tol"].check("frictional.balance_tol", balance_tol)
        p_min = 0.0
        if eps_min > 0.0:
            if stress is None:
                raise ValueError("frictional.eps_min needs the particle-stress model (tau_p)")
            p_min = float(stress.tau(np.array([eps_min]))[0])
        self._p_min = fem.Constant(proj.mesh, PETSc.ScalarType(p_min))
        #: the yield ratio |tau| / phi (sin(phi_f) for the Coulomb models, mu_s for mu(I))
        self.mu_y = float(mu_y)
        self.diameter, self.rho_p = diameter, rho_p
        self.no_slip = no_slip
        self.proj, self.interp = proj, interp
        mesh = proj.mesh
        self.mesh = mesh
        self.gdim = mesh.geometry.dim
        self.V, self.perm = proj.vector_space(self.gdim)
        V = self.V
        self.p = fem.Function(proj.Q1)                 # frictional pressure phi (Pa)
        self.u = fem.Function(V)
        self.rhs = fem.Function(V)
        self._diag = fem.Function(V)
        self.delta = fem.Function(V)             # u - u_hat of the last solve
        self._dx = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": 2})
        fdim = mesh.topology.dim - 1
        facets = np.concatenate([facet_tags.find(tags[n]) for n in NO_SLIP_CHOICES[no_slip]]
                                + [np.zeros(0, np.int32)]).astype(np.int32)
        self._rough = [tags[n] for n in NO_SLIP_CHOICES[no_slip]]
        self._facet_tags = facet_tags
        self.bcs = [compat.dirichlet_bc(np.zeros(self.gdim), V, fdim, facets)]
        self._A = None
        # the u-step's operator is symmetric positive definite (the lumped mass plus symmetric
        # viscous, penalty and wall terms): Cholesky on one process
        opts = compat.direct_solver(mesh.comm, symmetric=True)
        opts.update(petsc_options or {})
        self._ksp = compat.ksp(mesh.comm, f"fempic_frictional_{id(self)}_", opts)
        # lumped masses m_i per vector block, in V's ordering
        self._m = np.empty(proj.n_local)
        self._m[self.perm] = proj.m

    def reset(self):
        """Forget the state carried between steps (a new set of parcels)."""
        self.u.x.array[:] = 0.0

    def _carried(self) -> dict:
        """The arrays carried between steps (a warm start), by name."""
        return {"u": self.u.x.array}

    def state(self) -> dict:
        return {f"frictional.{k}": a for k, a in self._carried().items()}

    def load_state(self, state) -> None:
        for k, a in self._carried().items():
            a[...] = state[f"frictional.{k}"]

    @property
    def p_min(self):
        """The frictional threshold p_min = tau_p(eps_min) (Pa) of (F0)."""
        return float(self._p_min.value)

    @p_min.setter
    def p_min(self, value):
        self._p_min.value = float(value)

    def _yield_pressure(self):
        """The frictional pressure as a UFL expression (F0): phi where phi >= p_min (the bed at
        or above eps_min, where the beads hold an enduring contact network), 0 where it is
        looser (p_min = 0: phi everywhere)."""
        return ufl.conditional(ufl.ge(self.p, self._p_min), ufl.max_value(self.p, 0.0), 0.0)

    def _operator(self, a_form, rho_f, dt):
        """Assemble a_form (with the rough boundaries) plus the lumped mass rho_f m / dt."""
        self._A = compat.assemble_matrix(a_form, self.bcs, self._A)
        self._diag.x.array.reshape(-1, self.gdim)[:] = (rho_f * self._m / dt)[:, None]
        self._A.setDiagonal(compat.petsc_vector(self._diag), addv=PETSc.InsertMode.ADD_VALUES)
        self._A.assemble()
        self._ksp.setOperators(self._A)

    def _linear_solve(self, b):
        compat.set_bc(b, self.bcs)
        self._ksp.solve(b, compat.petsc_vector(self.u))
        if self._ksp.getConvergedReason() < 0:
            raise RuntimeError(f"frictional stress: the linear solve failed "
                               f"(KSP reason {self._ksp.getConvergedReason()})")
        compat.scatter_forward(self.u)

    def _inputs(self, rho_w, j_w, p):
        self.p.x.array[:] = p.x.array if hasattr(p, "x") else p
        rho = np.empty(self.proj.n_local)
        rho[self.perm] = rho_w.x.array
        floor = 1e-9 * max(float(np.max(rho, initial=0.0)), 1e-30)
        rho_f = np.maximum(rho, floor)
        jw = j_w.x.array.reshape(-1, self.gdim)
        return rho_f, jw

    def apply(self, v, parcels, lam, weights, p, dt):
        """The parcels' velocities after one step of frictional stress (S2); v (N, gdim) is
        the predicted velocity (not modified), weights w_p = m_p (1 + D_p dt)."""
        v = np.asarray(v, float)
        rho_w = self.proj.deposit(weights, parcels, lam=lam)
        j_w = self.proj.deposit(weights[:, None] * v, parcels, lam=lam)
        return v + self.interp.value(self.correction(rho_w, j_w, p, dt), parcels.cell, lam)

    def correction(self, rho_w, j_w, p, dt):
        """delta = u - u_hat of (S2) from the nodal rho_w, j_w and the frictional pressure p
        (the velocity change the solve makes, a vector P1 Function kept as self.delta)."""
        u, u_hat = self.solve(rho_w, j_w, p, dt)
        self.delta.x.array.reshape(-1, self.gdim)[:] = \
            u.x.array.reshape(-1, self.gdim) - u_hat
        compat.scatter_forward(self.delta)
        return self.delta


ANGLE = Coefficient("angle_deg", 25.0, "degree", "angle of internal friction phi_f of the beads "
                    "(Coulomb yield sin(phi_f) tau_p)", lo=0.0, hi=90.0, lo_open=True,
                    hi_open=True)


def _sin_angle(angle_deg) -> float:
    """sin(phi_f) of frictional.angle_deg, checked."""
    return math.sin(math.radians(ANGLE.check("frictional.angle_deg", angle_deg)))


@FRICTIONAL.register("schaeffer")
class SchaefferFriction(_FrictionBase):
    r"""Schaeffer's frictional viscosity (S1), integrated implicitly over a step (S2).

    proj: the fempic.fem.projection.Projector (P1 deposit, lumped masses, vector space);
    facet_tags, tags: the mesh's facet markers and the name -> marker map; interp: the
    fempic.fem.interpolation.Interpolator.  Coefficients: angle_deg (phi_f, degrees), gamma_0
    (1/s), no_slip (one of NO_SLIP_CHOICES).
    """

    coefficients = (ANGLE, Coefficient("gamma_0", 0.1, "1/s", "regularisation strain rate: below "
                                "yield the bed creeps at strain rates < gamma_0", lo=0.0,
                                lo_open=True),)

    def __init__(self, proj, facet_tags, tags, interp, stress=None, petsc_options=None,
                 angle_deg=25.0, no_slip="obstacle", eps_min=0.0, gamma_0=0.1,
                 diameter=None, rho_p=None, balance_it=1, balance_tol=1e-2):
        super().__init__(proj, facet_tags, tags, interp, stress, petsc_options,
                         _sin_angle(angle_deg), no_slip, eps_min, balance_it=balance_it,
                         balance_tol=balance_tol)
        self.gamma_0 = self.all_coefficients()["gamma_0"].check("frictional.gamma_0", gamma_0)
        self.u_prev = fem.Function(self.V)             # lagged velocity for mu_f
        u, w = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        self.mu_f = self._viscosity(self.u_prev)
        self._a = compat.form(2.0 * self.mu_f * ufl.inner(ufl.dev(ufl.sym(ufl.grad(u))),
                                                          ufl.sym(ufl.grad(w))) * self._dx)

    def reset(self):
        """Forget the lagged velocity (mu_f of the next step from a resting bed)."""
        super().reset()
        self.u_prev.x.array[:] = 0.0

    def _carried(self):
        return {**super()._carried(), "u_prev": self.u_prev.x.array}

    def _viscosity(self, u):
        """mu_f of (S1) as a UFL expression of the velocity u and the pressure self.p."""
        Dd = ufl.dev(ufl.sym(ufl.grad(u)))
        four_I2 = 2.0 * ufl.inner(Dd, Dd)
        return self.mu_y * self._yield_pressure() / ufl.sqrt(four_I2 + self.gamma_0 ** 2)

    def solve(self, rho_w, j_w, p, dt):
        """u of (S2) from nodal rho_w (P1 Function, kg/m^3), j_w (vector P1 Function, kg/(m^2
        s)) and the frictional pressure p (P1 Function or array, Pa); returns (u, u_hat)."""
        rho_f, jw = self._inputs(rho_w, j_w, p)
        self._operator(self._a, rho_f, dt)
        self.rhs.x.array.reshape(-1, self.gdim)[:] = jw * (self._m / dt)[:, None]
        self._linear_solve(compat.petsc_vector(self.rhs))
        self.u_prev.x.array[:] = self.u.x.array
        return self.u, jw / rho_f[:, None]


class PlasticALG2(_FrictionBase):
    r"""A yield stress with an optional viscosity (a Bingham material whose yield stress is
    the bed's pressure times a friction coefficient) in the step (S2), solved exactly by the
    augmented Lagrangian method (Glowinski's ALG2, as for Bingham fluids).  The base of the
    rate-independent Coulomb model (eta = 0) and of the mu(I) rheology
    (fempic.models.rheology: eta from the inertial number); not a model of its own.

    The step (S2) is the minimiser of the convex functional

        J(u) = sum_i (rho_w,i m_i / 2 dt) |u_i - u_hat_i|^2 + int tau_y |dev D(u)| dx
               + int (eta / 2) |dev D(u)|^2 dx,
        tau_y = mu_y phi,  |A| = sqrt(2 A:A)                                          (C1)

    (the plastic dissipation of a Coulomb material at yield stress tau_y, mu_y its friction
    coefficient, plus a viscous one, eta >= 0 per cell and fixed over the step; |dev D| is the
    shear rate of a simple shear, where the stress is tau_y + eta |dev D|).  With gamma ~ dev
    D(u) per cell (DG0), its multiplier lambda and r > 0, each iteration does
        u:      (rho_w m / dt) u + 2 int (r + eta) dev D(u) : D(w) = (rho_w m / dt) u_hat
                                                        + 2 int (r gamma - lambda) : D(w)
        gamma:  xi = dev D(u) + lambda / r,  gamma = max(0, 1 - tau_y / (r |xi|)) xi
        lambda: lambda += r (dev D(u) - gamma)                                         (C2)
    until |dev D(u) - gamma| and the change of gamma over the iteration are both <= tol
    |dev D(u)| (L2 over the mesh; the primal and dual residuals of ADMM), or max_it.  Where
    the stress a region needs stays below tau_y, gamma = 0 exactly: it is rigid, without the
    regularised model's creep.  Two accelerations of ADMM (Boyd et al., Found. Trends Mach.
    Learn. 3, 1, 2011, sec. 3.4): over-relaxation (``relaxation`` alpha: dev D(u) is replaced
    by alpha dev D(u) + (1 - alpha) gamma_old in the shrinkage and the multiplier update;
    Eckstein & Bertsekas 1992) and residual balancing of the penalty (``penalty_balance``:
    every 3 iterations r doubles when the primal residual exceeds ``penalty_balance`` times
    the dual one and halves in the opposite case, and the u-step's matrix is refactorised).
    The penalty starts from r_0 = max(rho_w) h^2 / dt (h the mean cell size: the two
    operators of the u-step balanced) times the factor of the last step; gamma, lambda and
    that factor are kept from step to step (a warm start).

    Wall friction (``mu_wall`` given): the rough boundaries hold the beads by Coulomb's law
    instead of sticking: a bead slides along the wall where the tangential traction reaches
    mu_wall times the normal stress, taken as phi, and rests where it does not.  The
    functional gets the wall's plastic dissipation and an impermeability penalty, node by node
    (M_b = int_Gamma psi_b ds the node's share of the rough boundary, n_b its unit normal,
    P_b = I - n_b n_b^T the tangential projection):

        J_w(u) = sum_b M_b (mu_wall phi_b |P_b u_b| + (kappa / 2) (n_b . u_b)^2)         (C3)

    and ALG2 treats the slip s_b ~ P_b u_b as it treats gamma, with a multiplier mu_b and
    r_b = r / h: the u-step adds M_b (r_b P_b + kappa n_b n_b^T) to node b's block and
    M_b r_b (s_b - mu_b / r_b) to its right-hand side; then
        s_b = max(0, 1 - mu_wall phi_b / (r_b |xi_b|)) xi_b,  xi_b = P_b u_b + mu_b / r_b,
        mu_b += r_b (P_b u_b - s_b).
    kappa = 1e3 r_b: the wall lets through 1e-3 of the normal velocity the bed would have
    without it (the parcels' wall collisions take the rest).  Omitted: u = 0 there.  With
    the wall the residuals and their scale are those of the augmented Lagrangian's norm, the
    wall's terms weighed as the u-step weighs them: primal |dev D(u) - gamma|^2 + sum_b M_b
    |P_b u_b - s_b|^2 / h, dual |change of gamma|^2 + sum_b M_b |change of s_b|^2 / h, scale
    |dev D(u)|^2 + sum_b M_b |P_b u_b|^2 / h, in the stopping test and in the residual
    balancing.  A rigid plug sliding on the walls has gamma = 0 = dev D(u): its convergence
    is the slip's alone (without the wall's terms the balancing sees no dual residual, drives
    r to its bound, and the slip converges too slowly to reach the plug's acceleration).

    ``wall_stress = "column"`` presses the channel's walls (the rough boundary ``walls``, not
    the obstacle) with no more than the load their columns carry, as ``walls.wall_stress =
    "column"`` presses the gap's walls (fempic.models.wall_friction, J1-J2): the normal stress
    of (C3) at a wall node b is

        phi_b -> min(phi_b, sigma_J,b (n_y,b^2 + K n_x,b^2)),                          (C4)

    the normal traction n . S n of Janssen's stress state S = diag(K sigma_J, sigma_J)
    (sigma_J the column load at the node, K = ``walls.janssen_k``): K sigma_J on a vertical
    wall, sigma_J on a floor.  The simulation hands sigma_J to the model each step
    (``press_walls``); the model knows nothing of the column balance.
    """

    coefficients = (
        Coefficient("max_it", 30, "-", "augmented-Lagrangian iterations per step, at most",
                    kind="int", lo=1),
        Coefficient("tol", 1e-3, "-", "relative L2 tolerance of |dev D(u) - gamma| and of the "
                    "change of gamma", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        Coefficient("relaxation", 1.6, "-", "over-relaxation alpha of the iterations (C2): "
                    "dev D(u) enters the shrinkage and the multiplier as alpha dev D(u) + "
                    "(1 - alpha) gamma; 1 = plain ALG2", lo=0.0, hi=2.0, lo_open=True,
                    hi_open=True),
        Coefficient("penalty_balance", 2.0, "-", "residual balancing of the penalty r: every 3 "
                    "iterations r doubles where the primal residual exceeds this times the "
                    "dual one and halves in the opposite case; 0 = r fixed at r_0", lo=0.0),
        Coefficient("mu_wall", None, "-", "Coulomb friction coefficient of the beads on the "
                    "rough boundaries (frictional.no_slip): they slide where the wall traction "
                    "reaches mu_wall phi (eq. C3); omitted: they stick (u = 0)", lo=0.0,
                    lo_open=True),
        Coefficient("wall_stress", "phi", "-", "with mu_wall: what presses the beads on the "
                    "channel's rough walls in (C3): phi, or column (no more than the Janssen "
                    "stress of the column load, eq. C4; needs walls.wall_stress = column)",
                    kind="str", choices=("phi", "column")))

    @classmethod
    def check_together(cls, coeffs):
        """wall_stress = column bounds the normal stress of the Coulomb wall condition (C3) on
        the channel's walls: it needs mu_wall and those walls rough."""
        if coeffs.get("wall_stress", "phi") == "column" and (
                coeffs.get("mu_wall") is None
                or "walls" not in NO_SLIP_CHOICES[coeffs.get("no_slip", "obstacle")]):
            mu_wall = coeffs.get("mu_wall")
            raise CaseError(f'frictional.wall_stress = "column" with frictional.mu_wall = '
                            f"{'omitted' if mu_wall is None else format_value(mu_wall)} and "
                            "frictional.no_slip = "
                            f"{format_value(coeffs.get('no_slip', 'obstacle'))}: the column load "
                            "presses the channel's walls in the Coulomb wall condition (C3); "
                            "allowed: frictional.mu_wall set and frictional.no_slip = walls or "
                            "obstacle+walls")

    def __init__(self, proj, facet_tags, tags, interp, stress=None, petsc_options=None,
                 mu_y=None, no_slip="obstacle", eps_min=0.0, max_it=30, tol=1e-3,
                 mu_wall=None, diameter=None, rho_p=None, relaxation=1.6, penalty_balance=2.0,
                 balance_it=1, balance_tol=1e-2, wall_stress="phi"):
        super().__init__(proj, facet_tags, tags, interp, stress, petsc_options, mu_y,
                         no_slip, eps_min, diameter, rho_p, balance_it, balance_tol)
        c = self.all_coefficients()
        self.max_it = c["max_it"].check("frictional.max_it", max_it)
        self.tol = c["tol"].check("frictional.tol", tol)
        self.relaxation = c["relaxation"].check("frictional.relaxation", relaxation)
        self.penalty_balance = c["penalty_balance"].check("frictional.penalty_balance",
                                                           penalty_balance)
        self.mu_wall = None if mu_wall is None else c["mu_wall"].check("frictional.mu_wall",
                                                                       mu_wall)
        self.wall_stress = c["wall_stress"].check("frictional.wall_stress", wall_stress)
        PlasticALG2.check_together({"wall_stress": self.wall_stress, "mu_wall": self.mu_wall,
                                    "no_slip": self.no_slip})
        self._walls_tag = tags["walls"]
        mesh, gd = self.mesh, self.gdim
        T0 = compat.tensor_space(mesh, 0, "DG")
        S0 = compat.scalar_space(mesh, 0, "DG")
        self.gamma, self.lam = fem.Function(T0), fem.Function(T0)
        self._tau = fem.Function(S0)
        self._e_tau = compat.expression(self.mu_y * self._yield_pressure(), S0)
        self.eta = fem.Function(S0)                    # the viscosity of (C1), Pa s
        # the u-step's operator is linear in r: A(r) = F + r K, F = 2 int eta dev D(u) : D(w)
        # plus the lumped mass (once per step), K = 2 int dev D(u) : D(w) plus the wall's
        # blocks per unit r (once): a change of r is a matrix sum, not an assembly
        u, w = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        DuDw = ufl.inner(ufl.dev(ufl.sym(ufl.grad(u))), ufl.sym(ufl.grad(w)))
        self._a_eta = compat.form(2.0 * self.eta * DuDw * self._dx)
        self._a_unit = compat.form(2.0 * DuDw * self._dx)
        self._viscous = type(self)._update_viscosity is not PlasticALG2._update_viscosity
        self._K = self._F = None
        self._n_own = mesh.topology.index_map(mesh.topology.dim).size_local
        self.h = (proj.total_m / mesh.comm.allreduce(self._n_own)) ** (1.0 / gd)
        self._vol = compat.cell_volumes(mesh)[:self._n_own]
        # the cellwise part of each iteration (dev D(u), the shrinkage, the multiplier, the
        # right-hand side 2 int (r gamma - lambda) : D(w)) is one compiled pass over the cells
        cgeo = proj.cg
        self._vdofs = np.ascontiguousarray(compat.cell_dofs(self.V)[:cgeo.n_cells],
                                           dtype=np.int32)
        self._dg = np.ascontiguousarray(compat.cell_dofs(T0)[:cgeo.n_cells, 0],
                                        dtype=np.int32)
        self._dgs = np.ascontiguousarray(compat.cell_dofs(S0)[:cgeo.n_cells, 0],
                                         dtype=np.int32)
        self._A_bary = cgeo.A
        self._r_scale = np.ones(1)      # r / r_0, adapted by residual balancing, carried
        if self.mu_wall is not None:
            self.bcs = []
            self._wall_nodes()

    def _wall_nodes(self):
        """Owned nodes b of the rough boundaries, their M_b and unit normals n_b (C3)."""
        gd, mesh, V = self.gdim, self.mesh, self.V
        n_own = V.dofmap.index_map.size_local
        self._wb, self._Mb, self._nb = np.zeros(0, np.int32), np.zeros(0), np.zeros((0, gd))
        self._on_walls = np.zeros(0, bool)
        if self._rough:
            ds = ufl.Measure("ds", domain=mesh, subdomain_data=self._facet_tags)
            w = ufl.TestFunction(V)
            e_x = ufl.as_vector([1.0] + [0.0] * (gd - 1))

            def owned(expr, measure):
                """int expr . psi_b over `measure` at the owned nodes, (n_own, gdim)."""
                b = compat.assemble_vector(compat.form(ufl.inner(expr, w) * measure))
                compat.ghost_update_add(b)
                return b.array.reshape(-1, gd)[:n_own].copy()

            d_rough = sum((ds(t) for t in self._rough[1:]), ds(self._rough[0]))
            M, N = owned(e_x, d_rough)[:, 0], owned(ufl.FacetNormal(mesh), d_rough)
            self._wb = np.flatnonzero(M > 0).astype(np.int32)
            self._Mb = M[self._wb]
            self._nb = N[self._wb] / np.linalg.norm(N[self._wb], axis=1)[:, None]
            if self._walls_tag in self._rough:        # the nodes on the channel's walls (C4)
                self._on_walls = owned(e_x, ds(self._walls_tag))[self._wb, 0] > 0
            else:
                self._on_walls = np.zeros(len(self._wb), bool)
        self._cap = np.full(len(self._wb), np.inf)      # the normal stress's bound (C4), Pa
        self._sb = np.zeros((len(self._wb), gd))
        self._mub = np.zeros((len(self._wb), gd))
        self._has_wall = mesh.comm.allreduce(len(self._wb)) > 0

    def _wall_blocks(self, A):
        """Add M_b (r_b P_b + kappa n_b n_b^T) per unit r (r_b = 1 / h) to the blocks of the
        wall nodes (C3): the wall's part of K."""
        if self.mu_wall is None:
            return
        gd, rb = self.gdim, 1.0 / self.h
        nn = self._nb[:, :, None] * self._nb[:, None, :]
        blocks = self._Mb[:, None, None] * (rb * (np.eye(gd)[None] - nn) + 1e3 * rb * nn)
        for b, blk in zip(self._wb, blocks):    # a loop over boundary nodes, not parcels
            A.setValuesBlockedLocal([int(b)], [int(b)], blk.ravel(),
                                    addv=PETSc.InsertMode.ADD_VALUES)
        A.assemble()        # collective: also on a rank without a node of the rough boundary

    def wall_points(self):
        """Positions ((n, gdim)) of this rank's nodes on the channel's rough walls, where
        ``press_walls`` wants the column load (C4); none unless wall_stress = "column"."""
        if self.wall_stress != "column":
            return np.zeros((0, self.gdim))
        return compat.node_coordinates(self.V)[self._wb[self._on_walls]]

    def press_walls(self, sigma_j, janssen_k):
        """(C4) Bound the normal stress of (C3) on the channel's walls for the next solves:
        sigma_j the column load (Pa) at ``wall_points()``, janssen_k the ratio K of the
        horizontal stress to it."""
        n_y = self._nb[self._on_walls, 1]           # the vertical component (gravity along -y)
        bound = np.asarray(sigma_j, float) * (n_y ** 2 + janssen_k * (1.0 - n_y ** 2))
        self._cap[self._on_walls] = np.maximum(bound, 0.0)

    def _wall_yield(self):
        """mu_wall phi_b at the wall nodes (phi of this step, in V's node order), phi_b bounded
        by the column load's stress where it presses the walls (C4)."""
        p = np.empty(self.proj.n_local)
        p[self.perm] = self.p.x.array
        pb = np.maximum(p[self._wb], 0.0)
        pb = np.minimum(np.where(pb >= self.p_min, pb, 0.0), self._cap)
        return self.mu_wall * pb

    def _wall_step(self, rb, tau_w):
        """The slip and multiplier updates of (C3) from the current u, tau_w the wall yield
        stress per node; returns the squared residual and slip norms sum_b M_b |.|^2 (owned
        nodes)."""
        return _wall_nodes_step(self.u.x.array.reshape(-1, self.gdim), self._wb, self._nb,
                                self._Mb, tau_w, rb, self._sb, self._mub)

    def _carried(self):
        out = {**super()._carried(), "gamma": self.gamma.x.array, "lam": self.lam.x.array,
               "r_scale": self._r_scale}
        if self.mu_wall is not None:
            out.update(sb=self._sb, mub=self._mub)
        return out

    def reset(self):
        """Forget the warm start (gamma = lambda = 0, and the wall slip and its multiplier):
        the next step starts stress-free."""
        super().reset()
        self.gamma.x.array[:] = 0.0
        self.lam.x.array[:] = 0.0
        self._r_scale[:] = 1.0
        if self.mu_wall is not None:
            self._sb[:] = 0.0
            self._mub[:] = 0.0

    def _update_viscosity(self):
        """Set eta of (C1) for this step (here: none; self._tau holds tau_y per cell and
        self.u the last step's velocity)."""

    def _penalty_operator(self, rho_f, dt, r, new_step):
        """The u-step's operator A(r) = F + r K of (C2) (see __init__): F assembled when
        new_step (eta and rho_w of this step), K once; A refactorised at the next solve."""
        if self._K is None:
            self._K = compat.assemble_matrix(self._a_unit, self.bcs)
            self._wall_blocks(self._K)
            self._A = self._K.duplicate(copy=True)
        if new_step:
            if self._viscous:
                self._F = compat.assemble_matrix(self._a_eta, self.bcs, self._F)
            self._diag.x.array.reshape(-1, self.gdim)[:] = (rho_f * self._m / dt)[:, None]
        same = PETSc.Mat.Structure.SAME_NONZERO_PATTERN
        self._K.copy(self._A, structure=same)
        self._A.scale(r)
        if self._viscous:
            self._A.axpy(1.0, self._F, structure=same)
        self._A.setDiagonal(compat.petsc_vector(self._diag), addv=PETSc.InsertMode.ADD_VALUES)
        self._A.assemble()
        self._ksp.setOperators(self._A)

    def solve(self, rho_w, j_w, p, dt):
        """u of (C1) from nodal rho_w, j_w and the frictional pressure p; returns (u, u_hat)."""
        rho_f, jw = self._inputs(rho_w, j_w, p)
        comm = self.mesh.comm
        r0 = comm.allreduce(float(np.max(rho_f, initial=0.0)), op=MPI.MAX) * self.h ** 2 / dt
        r = r0 * self._r_scale[0]
        self._tau.interpolate(self._e_tau)
        tau = self._tau.x.array
        self._update_viscosity()
        self._penalty_operator(rho_f, dt, r, new_step=True)
        gd = self.gdim
        base = jw * (self._m / dt)[:, None]
        b = compat.petsc_vector(self.rhs)
        wall = self.mu_wall is not None and self._has_wall
        rb = r / self.h
        tau_w = self._wall_yield() if wall else None
        gamma = self.gamma.x.array.reshape(-1, gd, gd)
        lam = self.lam.x.array.reshape(-1, gd, gd)
        u = self.u.x.array.reshape(-1, gd)
        n_own = self._n_own
        sums, total = np.zeros(6), np.zeros(6)
        for it in range(1, self.max_it + 1):
            with b.localForm() as loc:
                rhs = loc.array.reshape(-1, gd)
                _rhs_cells(self._vdofs, self._dg, self._A_bary, self._vol, gamma, lam, r,
                           n_own, rhs)
            compat.ghost_update_add(b)
            with b.localForm() as loc:
                loc.array[:] += base.ravel()
                if wall:
                    rhs = loc.array.reshape(-1, gd)
                    rhs[self._wb] += (self._Mb * rb)[:, None] * (self._sb - self._mub / rb)
            self._linear_solve(b)
            # dev D(u), the shrinkage of xi = dev D + lambda / r onto |gamma| <= tau_y / r, the
            # multiplier's update, and both ADMM residuals' integrals (the primal D - gamma,
            # and the dual one, the change of gamma: where tau_y = 0, gamma = D + lambda / r
            # makes the primal one vanish at once while u still carries the penalty's
            # viscosity r from the last iterate)
            sums[:3] = _shrink_cells(u, self._vdofs, self._dg, self._dgs, self._A_bary,
                                     self._vol, tau, gamma, lam, r, n_own, self.relaxation)
            sums[3:] = self._wall_step(rb, tau_w) if wall else 0.0
            comm.Allreduce(sums, total)
            D2, res2, change2, w_res, w_ut, w_change = total
            # the residuals and their scale in the augmented Lagrangian's own norm: the wall's
            # terms weighed as the u-step weighs them (r_b = r / h on M_b against r on the
            # cells).  A rigid plug sliding on the walls has gamma = 0 and dev D(u) = 0: its
            # convergence is the wall slip's, on the scale of the slip
            primal, dual = res2 + w_res / self.h, change2 + w_change / self.h
            norm2 = max(D2 + w_ut / self.h, 1e-300)
            done = primal <= self.tol ** 2 * norm2 and dual <= self.tol ** 2 * norm2
            if done:
                break
            if self.penalty_balance > 0.0 and it % BALANCE_EVERY == 0 and it < self.max_it:
                # residual balancing: the penalty follows the larger residual
                f = (2.0 if primal > self.penalty_balance ** 2 * dual else
                     0.5 if dual > self.penalty_balance ** 2 * primal else 1.0)
                scale = min(max(self._r_scale[0] * f, R_SCALE_RANGE[0]), R_SCALE_RANGE[1])
                if scale != self._r_scale[0]:
                    self._r_scale[0] = scale
                    r = r0 * scale
                    rb = r / self.h
                    self._penalty_operator(rho_f, dt, r, new_step=False)
        self.iterations = it
        self.converged = bool(done)
        self.residual = math.sqrt(max(primal, dual) / norm2)
        return self.u, jw / rho_f[:, None]


@FRICTIONAL.register("coulomb")
class CoulombPlastic(PlasticALG2):
    r"""Rate-independent Coulomb plasticity: the exact yield of (S1) with gamma_0 -> 0, i.e.
    (C1)-(C3) with mu_y = sin(phi_f) and eta = 0: a region whose stress stays below sin(phi_f)
    phi is rigid."""

    coefficients = (ANGLE,)

    def __init__(self, proj, facet_tags, tags, interp, stress=None, petsc_options=None,
                 angle_deg=25.0, no_slip="obstacle", eps_min=0.0, max_it=30, tol=1e-3,
                 mu_wall=None, diameter=None, rho_p=None, relaxation=1.6, penalty_balance=2.0,
                 balance_it=1, balance_tol=1e-2, wall_stress="phi"):
        super().__init__(proj, facet_tags, tags, interp, stress, petsc_options,
                         _sin_angle(angle_deg), no_slip, eps_min, max_it, tol, mu_wall,
                         diameter, rho_p, relaxation, penalty_balance, balance_it, balance_tol,
                         wall_stress)


# ----------------------------------------------------------------------------------------------
# Kernels of the augmented-Lagrangian iterations (CoulombPlastic.solve), one pass over the cells
# ----------------------------------------------------------------------------------------------

#: residual balancing looks at the residuals every BALANCE_EVERY iterations (each change of r
#: refactorises the u-step's matrix), and keeps r / r_0 within R_SCALE_RANGE
BALANCE_EVERY = 3
R_SCALE_RANGE = (1e-3, 1e3)


@njit(cache=True)
def dev_strain(u, vdofs, A, c, G, D):
    """D = dev sym grad u in cell c (P1 velocity u: grad u = sum_k u_k (x) grad l_k, constant
    in c, A[c, k] = grad l_k); G is scratch for grad u (both gd x gd)."""
    gd = u.shape[1]
    nv = vdofs.shape[1]
    for i in range(gd):
        for j in range(gd):
            s = 0.0
            for k in range(nv):
                s += u[vdofs[c, k], i] * A[c, k, j]
            G[i, j] = s
    tr = 0.0
    for i in range(gd):
        tr += G[i, i]
    for i in range(gd):
        for j in range(gd):
            D[i, j] = 0.5 * (G[i, j] + G[j, i])
        D[i, i] -= tr / gd


@njit(cache=True)
def _shrink_cells(u, vdofs, dg, dgs, A, vol, tau, gamma, lam, r, n_own, alpha):
    """Per owned cell c (P1 velocity u: grad u = sum_k u_k (x) grad l_k, constant in c):
    D = dev sym grad u, over-relaxed as D_a = alpha D + (1 - alpha) gamma_old; xi = D_a +
    lambda / r; gamma = max(0, 1 - tau_y / (r |xi|)) xi; lambda += r (D_a - gamma),
    |A| = sqrt(2 A:A).  Returns the integrals of |D|^2, |D - gamma|^2 and |gamma -
    gamma_old|^2 over the owned cells."""
    gd = u.shape[1]
    G = np.empty((gd, gd))
    D = np.empty((gd, gd))
    sD = sres = sch = 0.0
    for c in range(n_own):
        dev_strain(u, vdofs, A, c, G, D)
        q = dg[c]
        xi2 = 0.0
        for i in range(gd):
            for j in range(gd):
                Dh = alpha * D[i, j] + (1.0 - alpha) * gamma[q, i, j]
                x = Dh + lam[q, i, j] / r
                xi2 += x * x
        mag = np.sqrt(2.0 * xi2)
        shrink = max(0.0, 1.0 - tau[dgs[c]] / max(r * mag, 1e-300))
        d2 = res2 = ch2 = 0.0
        for i in range(gd):
            for j in range(gd):
                Dh = alpha * D[i, j] + (1.0 - alpha) * gamma[q, i, j]
                g = shrink * (Dh + lam[q, i, j] / r)
                res = D[i, j] - g
                ch = g - gamma[q, i, j]
                gamma[q, i, j] = g
                lam[q, i, j] += r * (Dh - g)
                d2 += D[i, j] * D[i, j]
                res2 += res * res
                ch2 += ch * ch
        sD += vol[c] * 2.0 * d2
        sres += vol[c] * 2.0 * res2
        sch += vol[c] * 2.0 * ch2
    return sD, sres, sch


@njit(cache=True)
def _rhs_cells(vdofs, dg, A, vol, gamma, lam, r, n_own, rhs):
    """rhs = 2 int (r gamma - lambda) : sym grad w dx over the owned cells, P1 test functions
    w = l_i e_k: rhs[i, k] = sum_c vol_c sum_j (M_kj + M_jk) grad l_i[j], M = r gamma - lambda
    (this rank's share; the caller adds the ghosts' to their owners)."""
    gd = rhs.shape[1]
    nv = vdofs.shape[1]
    rhs[:] = 0.0
    for c in range(n_own):
        q = dg[c]
        for i in range(nv):
            node = vdofs[c, i]
            for k in range(gd):
                s = 0.0
                for j in range(gd):
                    s += (r * (gamma[q, k, j] + gamma[q, j, k])
                          - (lam[q, k, j] + lam[q, j, k])) * A[c, i, j]
                rhs[node, k] += vol[c] * s


@njit(cache=True)
def _wall_nodes_step(u, wb, nb, Mb, tau_w, rb, sb, mub):
    """(C3) at the wall nodes b: u_t = P_b u_b, xi = u_t + mu_b / r_b, s_b = max(0, 1 - tau_w /
    (r_b |xi|)) xi, mu_b += r_b (u_t - s_b) (sb, mub updated in place); returns
    sum_b M_b |u_t - s_b|^2, sum_b M_b |u_t|^2 and sum_b M_b |s_b - s_b,old|^2 (the wall's
    primal residual, its scale and its dual residual)."""
    gd = u.shape[1]
    ut = np.empty(gd)
    res2 = ut2 = ch2 = 0.0
    for a in range(wb.shape[0]):
        node = wb[a]
        un = 0.0
        for i in range(gd):
            un += u[node, i] * nb[a, i]
        mag2 = 0.0
        for i in range(gd):
            ut[i] = u[node, i] - un * nb[a, i]
            x = ut[i] + mub[a, i] / rb
            mag2 += x * x
        f = max(0.0, 1.0 - tau_w[a] / max(rb * np.sqrt(mag2), 1e-300))
        r2 = t2 = c2 = 0.0
        for i in range(gd):
            s_new = f * (ut[i] + mub[a, i] / rb)
            c2 += (s_new - sb[a, i]) ** 2
            sb[a, i] = s_new
            res = ut[i] - s_new
            mub[a, i] += rb * res
            r2 += res * res
            t2 += ut[i] * ut[i]
        res2 += Mb[a] * r2
        ut2 += Mb[a] * t2
        ch2 += Mb[a] * c2
    return res2, ut2, ch2
