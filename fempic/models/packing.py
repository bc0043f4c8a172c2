r"""The packing: how eq. (4)'s stress-gradient term is integrated over a step (``packing.model``).

``-grad(tau_p) / (eps_p rho_p)`` with tau_p of fempic.models.stress:
``"implicit"`` -> :class:`ImplicitPacking` (a nonlinear backward-Euler granular-pressure
projection, stable at the paper's dt = 5e-4 s for beds at eps_cp), ``"explicit"`` ->
:class:`ExplicitPacking` (the plain explicit gradient, for comparison).

The implicit projection (:class:`ImplicitPacking`, docs/models.md).  The time loop first
pushes the parcels with drag, gravity and the gas pressure gradient (the predictor) and
projects their volume fraction eps* onto P1.  The stress term of eq. (4),
integrated implicitly together with the drag over the step, adds to each parcel the correction

    du = -dt / (1 + D dt) * grad(phi) / (eps_p rho_p),       phi = tau_p(eps^{n+1}),

which moves the volume eps_p du dt = -c grad(phi) with c = dt^2 / (rho_p (1 + D dt)).
Particle continuity over the step then gives eps^{n+1} = eps* - div(eps_p du dt), i.e.

    eps(phi) - div(c grad phi) = eps*          in the domain,
    c grad(phi) . n = 0                        on every boundary (walls, obstacle, outlet),

with eps(phi) = tau_p^{-1}(phi) (eq. 9 inverted); eps* is the projection's filtered deposit,
or with ``packing.eps_sub`` > 0 that plus the unfiltered deposit's excess above eps_sub
(``sub_filter_target``).  phi is the stress at the NEW level, so the
correction is exactly the one that makes the new volume fraction consistent with the stress
that produced it: no wave-speed limit, and eps^{n+1} can exceed eps_cp only through the zeta
branch, i.e. only where the excess volume cannot be pushed away within the step.
"""
from __future__ import annotations

import warnings

import numpy as np

from fempic.errors import SolverError
from fempic.registry import Coefficient, Model, declare

__all__ = ["PACKING", "Packing", "ImplicitPacking", "ExplicitPacking", "correction_velocity",
           "packing_coefficient"]

PACKING = declare("packing", "integration of the stress gradient of eq. (4) over a step",
                  default="implicit",
                  context=("stress", "V", "rho_p", "facet_tags", "open_tags", "petsc_options"))


def packing_coefficient(dt, rho_p, D=0.0):
    """c = dt^2 / (rho_p (1 + D dt)) (m^3 s^2 / kg... i.e. m^2 / Pa), vectorised over D (1/s).

    The volume a unit stress gradient moves within one step, once the drag has damped it:
    eps_p du dt = -c grad(phi).
    """
    D = np.asarray(D, dtype=float)
    return dt * dt / (rho_p * (1.0 + D * dt))


def correction_velocity(grad_phi_at_parcels, eps_p_at_parcels, D_at_parcels, rho_p, dt,
                        eps_min=0.01):
    r"""Packing velocity correction of each parcel (m/s), shape like ``grad_phi_at_parcels``.

        du = -dt / (1 + D dt) * grad(phi)(x_p) / (rho_p max(eps_p(x_p), eps_min))

    eq. (4)'s last term, -grad(tau_p) / (eps_p rho_p), integrated over the step implicitly
    together with the drag D (1/s).  grad_phi: (N, dim) in Pa/m; eps_p, D: (N,).  For the
    implicit treatment ``eps_p`` must be the predicted field eps* (the one whose flux the
    packing equation balanced); eps_min (default 0.01) only guards isolated parcels in nearly
    empty cells.  The caller adds du to the parcel velocity and du dt to its position.
    """
    g = np.asarray(grad_phi_at_parcels, dtype=float)
    e = np.maximum(np.asarray(eps_p_at_parcels, dtype=float), eps_min)
    D = np.asarray(D_at_parcels, dtype=float)
    fac = -dt / ((1.0 + D * dt) * rho_p * e)
    return g * (fac[..., None] if g.ndim > fac.ndim else fac)


class Packing(Model):
    """What every packing model has: the P1 space, the phi Function, the packing
    coefficient c, the sub-filter target and the per-parcel correction.

    Context (the same for every packing model): stress (fempic.models.stress), V (the P1
    space of phi), rho_p (particles.density), facet_tags and open_tags (the boundaries where
    the material leaves freely: phi = 0 there; the implicit model's Dirichlet rows),
    petsc_options ([solver.packing]).
    """

    coefficients = (
        Coefficient("eps_sub", 0.0, "-", "the packing also sees the unfiltered deposit's "
                    "excess above this eps_p: eps* = F(eps) + max(0, eps_raw - eps_sub); 0 = "
                    "off", lo=0.0, hi=1.0, hi_open=True),
        Coefficient("eps_min", 0.01, "-", "floor of eps_p in the correction's 1 / eps_p "
                    "(isolated parcels in nearly empty cells)", lo=0.0, hi=1.0, lo_open=True,
                    hi_open=True),
        Coefficient("gradient", "element", "-", "grad(phi) at a parcel: element (P1's own, "
                    "constant on each element) or nodal (grad(phi) projected onto the P1 "
                    "nodes with the lumped mass, then interpolated: continuous)", kind="str",
                    choices=("element", "nodal")))

    def __init__(self, stress, V, rho_p=None, facet_tags=None, open_tags=(),
                 petsc_options=None, eps_min=0.01, eps_sub=0.0, gradient="element"):
        from dolfinx import fem
        c = Packing.all_coefficients()
        self.gradient = c["gradient"].check("packing.gradient", gradient)
        self._nodal_grad = None
        self.stress = stress
        self.V = V
        if rho_p is not None and not rho_p > 0:
            raise ValueError(f"particles.density = {rho_p!r}: must be > 0")
        self.rho_p = None if rho_p is None else float(rho_p)
        self.eps_min = c["eps_min"].check("packing.eps_min", eps_min)
        self.eps_sub = c["eps_sub"].check("packing.eps_sub", eps_sub)
        self.phi = fem.Function(V, name="phi")
        self._c = None
        self.iterations = 0
        self.residual = 0.0
        self.converged = True

    def state(self) -> dict:
        """What carries over between steps: phi (the next Newton's start)."""
        return {"packing.phi": self.phi.x.array,
                "packing.have_previous": np.array(getattr(self, "_have_previous", False))}

    def load_state(self, state) -> None:
        self.phi.x.array[:] = state["packing.phi"]
        if hasattr(self, "_have_previous"):
            self._have_previous = bool(state["packing.have_previous"])

    def coefficient(self, eps_p, beta, dt):
        """c = dt^2 / (rho_p (1 + D dt)) at the nodes (a P1 Function on eps_p's space), with
        D = beta / (rho_p eps_p) the local volume-averaged drag coefficient; eps_p and beta
        are the deposited P1 fields (:func:`packing_coefficient`)."""
        from dolfinx import fem
        if self._c is None or self._c.function_space != eps_p.function_space:
            self._c = fem.Function(eps_p.function_space)
        D = beta.x.array / (self.rho_p * np.maximum(eps_p.x.array, 1e-8))
        self._c.x.array[:] = packing_coefficient(dt, self.rho_p, D)
        return self._c

    def _nodal(self, eps_star):
        """Owned nodal values of eps* (a Function on V, or on another scalar space)."""
        from dolfinx import fem
        if eps_star.function_space is not self.V and eps_star.function_space != self.V:
            tmp = fem.Function(self.V)
            tmp.interpolate(eps_star)
            eps_star = tmp
        n = self.V.dofmap.index_map.size_local
        return np.asarray(eps_star.x.array[:n], dtype=float).copy()

    def sub_filter_target(self, eps_filtered, eps_raw):
        r"""The volume fraction the packing acts on: the filtered deposit plus the unfiltered
        deposit's excess above ``eps_sub`` (``packing.eps_sub``; 0 = off: eps_filtered itself).

            eps* = F(eps) + max(0, eps_raw - eps_sub)                                 (SF)

        Why: the conservative filter F of the projection (length L) keeps the Poisson noise
        of a few parcels per node out of the stiff stress, but it also hides a clump smaller
        than L.  Where parcels converge onto a surface that holds them (a stagnation point on
        a rough obstacle) they pile up at single nodes to eps_raw = 1-2.7 (more solid than
        space) while F(eps) stays at 0.65, and the smooth phi of F(eps) cannot take them
        apart.  In the bulk of a bed the noise of eps_raw stays mostly below ~0.8 (the half
        control volumes on walls and obstacle reach 1-1.3; docs/models.md, "Sub-filter
        excess"), so eps_sub ~ 0.8 lets the packing see mostly what no noise makes: the
        clump's excess acts at the mesh scale, and grad(phi) pushes its parcels out.  What
        is smaller than a node's control volume (streaks of 0.5 mm) it cannot see either.
        eps_raw must be a P1 Function on the same space.
        """
        if not self.eps_sub > 0.0:
            return eps_filtered
        from dolfinx import fem
        from fempic.fem import compat
        out = fem.Function(eps_filtered.function_space, name="eps_packing")
        out.x.array[:] = eps_filtered.x.array + np.maximum(eps_raw.x.array - self.eps_sub, 0.0)
        compat.scatter_forward(out)
        return out

    def gradient_at(self, phi, interp, cells, lam):
        """grad(phi) at the parcels ((N, gdim)), as ``packing.gradient`` says:

            element:  grad(phi) of P1, constant on each element (interp.grad)
            nodal:    g_i = int grad(phi) psi_i dx / int psi_i dx at each node i, then
                      g(x_p) = sum_i g_i psi_i(x_p)                                   (G1)

        (G1) is exact for a linear phi and continuous across the elements: a parcel's
        correction does not jump at an element's edge, so it cannot drive parcels onto the
        edges where the element gradient turns, below the filter's length."""
        if self.gradient == "element":
            return interp.grad(phi, cells, lam)
        import ufl
        from dolfinx import fem
        from fempic.fem import compat
        V = phi.function_space
        if self._nodal_grad is None or self._nodal_grad[0] is not V:
            gd = V.mesh.geometry.dim
            src, w = fem.Function(V), ufl.TestFunction(V)
            forms = [compat.form(src.dx(k) * w * ufl.dx) for k in range(gd)]
            m = compat.assemble_vector(compat.form(w * ufl.dx))
            compat.ghost_update_add(m)
            self._nodal_grad = (V, src, forms, m.array.copy(),
                                [fem.Function(V) for _ in range(gd)])
        _, src, forms, m, g = self._nodal_grad
        src.x.array[:] = phi.x.array
        n = m.size
        out = np.empty((len(cells), len(forms)))
        for k, (form, gk) in enumerate(zip(forms, g)):
            b = compat.assemble_vector(form)
            compat.ghost_update_add(b)
            gk.x.array[:n] = b.array / m
            compat.scatter_forward(gk)
            out[:, k] = interp.value(gk, cells, lam).reshape(-1)
        return out

    def correction_velocity(self, grad_phi_at_parcels, eps_p_at_parcels, D_at_parcels, dt,
                            rho_p=None):
        """:func:`correction_velocity` with this model's rho_p and eps_min."""
        rho_p = self.rho_p if rho_p is None else rho_p
        if rho_p is None:
            raise ValueError("correction_velocity needs rho_p (particles.density)")
        return correction_velocity(grad_phi_at_parcels, eps_p_at_parcels, D_at_parcels,
                                   rho_p, dt, self.eps_min)

    def _store(self, phi_owned):
        from fempic.fem import compat
        n = phi_owned.size
        self.phi.x.array[:n] = phi_owned
        compat.scatter_forward(self.phi)
        return self.phi


@PACKING.register("explicit")
class ExplicitPacking(Packing):
    r"""Plain explicit stress: phi = tau_p(eps*) at the nodes, no solve.

    The caller applies the same correction as for the implicit model,
    du = -dt/(1 + D dt) grad(phi) / (eps_p rho_p), so the two differ only in where tau_p is
    evaluated (eps* instead of the new level).  Unstable at dt = 5e-4 s once a cell reaches
    eps_p ~ 0.585; kept for comparison (``packing.model = "explicit"``).
    """

    def solve(self, eps_star, dt=None, coef=None):
        e = np.clip(self._nodal(eps_star), 0.0, np.nextafter(1.0, 0.0))
        self.iterations, self.residual, self.converged = 0, 0.0, True
        return self._store(self.stress.tau(e))


@PACKING.register("implicit")
class ImplicitPacking(Packing):
    r"""Nonlinear implicit (backward-Euler) granular-pressure projection.

    Solves, for the stress at the new level phi = tau_p(eps^{n+1}) (P1),

        eps(phi) - div(c grad phi) = eps*,       c grad(phi) . n = 0 on the boundary,     (P)

    where eps(phi) = tau_p^{-1}(phi) is eq. (9) inverted and c = dt^2 / (rho_p (1 + D dt)).

    Derivation.  Over one step the parcel velocity obeys eq. (4) with drag and stress taken at
    the new level: (v^{n+1} - v^n)/dt = D (v_g - v^{n+1}) + a - grad(phi)/(eps_p rho_p).  The
    predictor (drag, gravity, gas pressure gradient a) gives v*; the rest is the correction
    du = -dt/(1 + D dt) grad(phi) / (eps_p rho_p), which moves the volume flux
    eps_p du dt = -c grad(phi).  Particle continuity over the step,
    eps^{n+1} = eps* - div(eps_p du dt), is (P) once eps^{n+1} = eps(phi).

    Discretisation: P1 with LUMPED mass for the eps(phi) term (nodal: each node's volume
    fraction is a monotone function of its own phi, so the discrete operator keeps a maximum
    principle and the volume is conserved exactly: the rows of the stiffness sum to zero):

        R_i(phi) = m_i (eps(phi_i) - eps*_i) + (K_c phi)_i = 0,
        m_i = int(v_i dx),  (K_c)_ij = int(c grad v_j . grad v_i dx).

    R is the gradient of the strictly convex functional
    sum_i m_i (E(phi_i) - eps*_i phi_i) + phi.K_c phi / 2 (E' = eps), so the solution is unique.

    Newton: J = diag(m_i eps'(phi_i)) + K_c, symmetric positive definite, solved with PETSc
    (by default CG with block-Jacobi incomplete Cholesky to 1e-12 relative, an inexact Newton
    whose linear error stays far below the Newton tolerance; any KSP/PC through
    ``petsc_options``, e.g. ``{"ksp_type": "preonly", "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps"}`` for a direct solve).  The update is applied in
    phi at dense nodes (eps >= eps_switch, where eps(phi) is flat and smooth) and in eps at
    dilute nodes (where eps(phi) ~ phi^(1/beta) has an infinite slope at 0 and Newton in phi
    would stall or oscillate): both are the same linearisation, d eps_i = d phi_i / tau_p'.
    A backtracking line search on the residual (in volume-fraction units, R_i / m_i) keeps
    eps in [0, 1) and phi >= 0.  Initial guess: the previous step's phi, else
    tau_p(min(eps*, eps_cp (1 - 1e-3))).  Converged when max_i |R_i| / m_i <= rtol max_i eps*_i.

    Open boundaries (``open_tags``, the outlet's boundaries where phi = 0; facet tags in
    ``facet_tags``): where the material leaves freely (the outlet orifice)
    nothing confines it beyond the boundary, so the granular pressure vanishes there:
    phi = 0 at those nodes (a Dirichlet row in R and J) instead of the zero-flux condition,
    which would act on the bed like a closed wall and hold it over the orifice.

    Usage (each step):  ``phi = packing.solve(eps_star, dt, c)``; ``packing.iterations``,
    ``packing.residual``, ``packing.converged`` report the Newton solve.  ``c``: a P1 or DG0
    Function (or a number) holding dt^2/(rho_p (1 + D dt)) (see :func:`packing_coefficient`);
    None means c = dt^2 / rho_p (no drag damping; needs rho_p).  The caller then gives each
    parcel du = ``correction_velocity(grad(phi)(x_p), eps*(x_p), D(x_p), rho_p, dt)``.
    """

    coefficients = (
        Coefficient("rtol", 1e-10, "-", "Newton tolerance: max_i |R_i| / m_i <= rtol max eps*",
                    lo=0.0, lo_open=True),
        Coefficient("max_it", 60, "-", "Newton iterations per step, at most", kind="int",
                    lo=1),
        Coefficient("eps_switch", None, "-", "below this eps_p the Newton update is taken in "
                    "eps, above it in phi; omitted: eps_cp / 2", lo=0.0, hi=1.0, lo_open=True,
                    hi_open=True),
        Coefficient("use_previous", True, kind="bool",
                    doc="start Newton from the previous step's phi"),
        Coefficient("raise_on_failure", False, kind="bool",
                    doc="a Newton that does not converge stops the run (SolverError, exit 3)"))

    def __init__(self, stress, V, rho_p=None, facet_tags=None, open_tags=(),
                 petsc_options=None, eps_min=0.01, eps_sub=0.0, gradient="element",
                 rtol=1e-10, max_it=60, eps_switch=None, use_previous=True,
                 raise_on_failure=False):
        super().__init__(stress, V, rho_p=rho_p, eps_min=eps_min, eps_sub=eps_sub,
                         gradient=gradient)
        import ufl
        from dolfinx import fem
        from petsc4py import PETSc
        from fempic.fem import compat

        if not rtol > 0:
            raise ValueError(f"packing.rtol = {rtol!r}: must be > 0")
        self.rtol = float(rtol)
        self.max_it = int(max_it)
        self.use_previous = bool(use_previous)
        self.raise_on_failure = bool(raise_on_failure)
        self._warned = False
        eps_cp = getattr(stress, "eps_cp", 0.6)
        self.eps_switch = 0.5 * eps_cp if eps_switch is None else float(eps_switch)
        self._eps_guess_max = eps_cp * (1.0 - 1e-3)
        self._dtau_floor = 1e-30

        mesh = V.mesh
        self._comm = mesh.comm
        v = ufl.TestFunction(V)
        u = ufl.TrialFunction(V)
        self._u, self._v = u, v
        mvec = compat.assemble_vector(compat.form(v * ufl.dx))
        compat.ghost_update_add(mvec)
        self._m = mvec.array.copy()                    # owned lumped masses
        self._nown = self._m.size

        self._forms = {}                               # space id -> (space, c Function, form)
        self._c_const = fem.Constant(mesh, PETSc.ScalarType(1.0))
        self._form_const = compat.form(self._c_const * ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx)
        self._K = None
        self._J = None
        self._have_previous = False

        opts = {"ksp_type": "cg", "pc_type": "bjacobi", "sub_pc_type": "icc", "ksp_rtol": 1e-12,
                "ksp_atol": 1e-300}
        if petsc_options:
            opts.update(petsc_options)
        self.petsc_options = opts
        self._ksp = compat.ksp(self._comm, f"fempic_packing_{id(self)}_", opts)
        self._direct = None
        self.direct_fallbacks = 0          # linear solves the configured KSP did not finish

        # phi = 0 on open boundaries: owned local dof indices, and their global rows
        self._open = compat.boundary_dofs(V, facet_tags, open_tags)
        self._open = self._open[self._open < self._nown]
        lo = V.dofmap.index_map.local_range[0]
        self._open_rows = (self._open + lo).astype(PETSc.IntType)
        self._x = mvec.duplicate()
        self._b = mvec.duplicate()
        self._y = mvec.duplicate()

    # -- coefficient c ------------------------------------------------------------------------
    def _stiffness_form(self, coef, dt):
        import ufl
        from dolfinx import fem
        from fempic.fem import compat
        if coef is None:
            if self.rho_p is None:
                raise ValueError("ImplicitPacking.solve: coef=None needs rho_p (particles.density)")
            coef = dt * dt / self.rho_p
        if isinstance(coef, fem.Function):
            W = coef.function_space
            key = id(W)
            entry = self._forms.get(key)
            if entry is None or entry[0] is not W:
                cfun = fem.Function(W)
                frm = compat.form(cfun * ufl.inner(ufl.grad(self._u), ufl.grad(self._v)) * ufl.dx)
                entry = (W, cfun, frm)
                self._forms[key] = entry
            entry[1].x.array[:] = coef.x.array
            if self._gany(entry[1].x.array < 0):
                raise ValueError("packing coefficient c must be >= 0 everywhere")
            return entry[2]
        cval = float(coef)
        if not cval >= 0:
            raise ValueError(f"packing coefficient c = {coef!r} must be >= 0")
        self._c_const.value = cval
        return self._form_const

    def _assemble(self, coef, dt):
        from fempic.fem import compat
        frm = self._stiffness_form(coef, dt)
        self._K = compat.assemble_matrix(frm, A=self._K)
        if self._J is None:
            self._J = self._K.duplicate(copy=True)
        self._Kdiag = self._K.getDiagonal().array.copy()

    def _matvec(self, arr):
        self._x.array[:] = arr
        self._K.mult(self._x, self._y)
        return self._y.array.copy()

    def _gmax(self, a):
        from mpi4py import MPI
        loc = float(np.max(a)) if a.size else 0.0
        return self._comm.allreduce(loc, op=MPI.MAX)

    def _gany(self, mask):
        """True on every rank if mask is true anywhere (collective, so errors raise everywhere)."""
        return self._comm.allreduce(bool(np.any(mask)))

    def _gsum(self, a):
        from mpi4py import MPI
        return self._comm.allreduce(float(np.sum(a)), op=MPI.SUM)

    def _linear_solve(self):
        """J dphi = -R into self._x: the configured KSP, and where it fails (CG on a nearly
        singular J: a closed bed at the zeta branch, where J is the Neumann Laplacian K_c plus
        a diagonal ~1e-9 of it) a direct factorisation of the same J (counted in
        ``direct_fallbacks``)."""
        self._ksp.setOperators(self._J)
        self._ksp.solve(self._b, self._x)
        if self._ksp.getConvergedReason() > 0:
            return
        from fempic.fem import compat
        if self._direct is None:
            # SuperLU_DIST on any number of ranks: its pivoting factorises this nearly singular
            # J (PETSc's own LU does not), and it repeats bit for bit (MUMPS in parallel not)
            self._direct = compat.ksp(self._comm, f"fempic_packing_direct_{id(self)}_",
                                      {"ksp_type": "preonly", "pc_type": "lu",
                                       "pc_factor_mat_solver_type": "superlu_dist"})
        self._direct.setOperators(self._J)
        self._direct.solve(self._b, self._x)
        self.direct_fallbacks += 1

    # -- the solve ----------------------------------------------------------------------------
    def solve(self, eps_star, dt, coef=None, phi0=None):
        """Solve (P) for phi (returned as the P1 Function ``self.phi``)."""
        from petsc4py import PETSc
        if not dt > 0:
            raise ValueError(f"time.dt = {dt!r}: must be > 0")
        b = self._nodal(eps_star)
        if self._gany(~np.isfinite(b)):
            raise ValueError("ImplicitPacking.solve: eps* has non-finite values")
        b = np.maximum(b, 0.0)
        self._assemble(coef, dt)
        st = self.stress
        m = self._m
        e_cap = np.nextafter(1.0, 0.0)

        # initial state (phi, e) with e = eps(phi)
        if phi0 is not None:
            phi = np.maximum(self._nodal(phi0), 0.0)
            e = st.eps_of_tau(phi)
        elif self.use_previous and self._have_previous:
            phi = np.maximum(self.phi.x.array[:self._nown].copy(), 0.0)
            e = st.eps_of_tau(phi)
        else:
            e = np.minimum(b, self._eps_guess_max)
            phi = st.tau(e)

        scale = max(self._gmax(b), 1e-300)

        op = self._open
        phi[op], e[op] = 0.0, 0.0

        def residual(phi_, e_):
            r = m * (e_ - b) + self._matvec(phi_)
            r[op] = 0.0
            return r

        R = residual(phi, e)
        rn2 = self._gsum((R / m) ** 2)
        res = self._gmax(np.abs(R / m)) / scale
        it = 0
        converged = res <= self.rtol
        while not converged and it < self.max_it:
            it += 1
            dtau = np.maximum(st.dtau(e), self._dtau_floor)
            # J = K_c + diag(m / tau')
            self._K.copy(self._J, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            self._b.array[:] = m / dtau
            self._J.setDiagonal(self._b, addv=PETSc.InsertMode.ADD_VALUES)
            if self._comm.allreduce(op.size):
                self._J.zeroRowsColumns(self._open_rows, diag=1.0)
            self._b.array[:] = -R
            self._linear_solve()
            dphi = self._x.array.copy()
            # dilute nodes: the same linearisation written for d eps (exact row relation,
            # free of the 1/tau' -> infinity of the phi form)
            dilute = e < self.eps_switch
            any_dilute = self._gany(dilute)
            if any_dilute:
                Kd = self._matvec(dphi)
                de_row = (-R - Kd + self._Kdiag * dphi) / (self._Kdiag * dtau + m)

            alpha = 1.0
            accepted = False
            for _ls in range(40):
                phi_t = np.maximum(phi + alpha * dphi, 0.0)
                e_t = st.eps_of_tau(phi_t, guess=e)
                if any_dilute and np.any(dilute):
                    e_d = np.clip(e[dilute] + alpha * de_row[dilute], 0.0, e_cap)
                    e_t[dilute] = e_d
                    phi_t[dilute] = st.tau(e_d)
                phi_t[op], e_t[op] = 0.0, 0.0
                R_t = residual(phi_t, e_t)
                rn2_t = self._gsum((R_t / m) ** 2)
                if np.isfinite(rn2_t) and rn2_t <= (1.0 - 1e-4 * alpha) ** 2 * rn2:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted and not np.isfinite(rn2_t):
                break
            phi, e, R, rn2 = phi_t, e_t, R_t, rn2_t
            res = self._gmax(np.abs(R / m)) / scale
            converged = res <= self.rtol

        self.iterations, self.residual, self.converged = it, res, bool(converged)
        self.eps_new = e
        self._have_previous = True
        if not converged:
            msg = (f"implicit packing: Newton did not converge in {it} iterations "
                   f"(residual {res:.3e} > packing.rtol = {self.rtol:g})")
            if self.raise_on_failure:
                raise SolverError(msg)
            if not self._warned:               # once; the run's solver report counts them all
                warnings.warn(msg + "; the steps that do not converge are counted in "
                              "summary.json's solver.packing", RuntimeWarning)
                self._warned = True
        return self._store(phi)

    def eps_new_function(self):
        """eps^{n+1} = eps(phi) at the nodes, as a new P1 Function (for diagnostics/tests)."""
        from dolfinx import fem
        from fempic.fem import compat
        f = fem.Function(self.V, name="eps_new")
        f.x.array[:self._nown] = self.eps_new
        compat.scatter_forward(f)
        return f

    def reset(self):
        """Forget the previous phi (the next solve starts from tau_p(min(eps*, ~eps_cp)))."""
        self._have_previous = False
