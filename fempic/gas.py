"""Volume-averaged gas momentum and continuity (paper eqs 1-2), incompressible gas.

    d(eps_g)/dt + div(eps_g v) = 0                                                         (1)
    rho_g eps_g (dv/dt + v . grad v) = -eps_g grad p + div(tau_g) + eps_g rho_g g - F        (2)
    tau_g = mu_g eps_g (grad v + grad v^T)

(2) is the conservative form d(eps_g rho_g v)/dt + div(eps_g rho_g v v) minus rho_g v times (1).
F is the force of the gas on the particles per unit volume, modelled semi-implicitly as

    F = f_p + beta (v^{n+1} - v^n)

with f_p (P1 vector, N/m^3) the deposit of the parcels' drag forces and beta (P1, kg/(m^3 s)) their
implicit drag coefficient: the momentum exchange is exactly minus the parcel forces, and beta keeps
drag relaxation times far below dt stable.

Scheme: Taylor-Hood P2/P1, incremental pressure correction with a drag-aware coefficient
a = rho_g eps_g / dt + beta (docs/gas.md):

1. tentative velocity u* (Dirichlet velocity conditions):
   a (u* - u^n) + rho_g eps_g (u^n . grad) u* - div(mu_g eps_g (grad u* + grad u*^T))
       = -eps_g grad p^n + eps_g rho_g g - f_p
2. pressure increment dp (dp = 0 on pressure boundaries, natural elsewhere):
   div((eps_g^2 / a) grad dp) = div(eps_g u*) + (eps_g^{n+1} - eps_g^n) / dt
3. u^{n+1} = u* - (eps_g / a) grad dp (L2 projection, P2 mass matrix),
   p^{n+1} = p^n + dp - chi (mu_g / eps_g) r*, r* the continuity residual of u* (step 2's right-
   hand side) on P1 with the lumped mass: the rotational (viscous Cahouet-Chabard) part.

With eps_g = 1, beta = 0, chi = 0 this is the incremental pressure-correction scheme (IPCS) of the
dolfinx tutorial; chi = 1 (default) makes the pressure converge at large dt when viscosity
dominates.  The steady state is the steady Taylor-Hood solution, whatever dt and chi.  On pressure
boundaries the natural condition is mu_g eps_g (grad v) n = 0 ("do nothing" for developed flow).
"""
from __future__ import annotations

import itertools
import time

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from fempic.errors import SolverError
from fempic.fem import compat

# Defaults tuned for the dense regime, where mass and drag dominate the momentum matrix
# (benchmarks/gas_step.py); for convection- or viscosity-dominated flows (DFG) bjacobi/ILU or
# hypre suit the momentum solve better.
_DEFAULT_OPTIONS = {
    "momentum": {"ksp_type": "gmres", "pc_type": "sor", "ksp_rtol": 1e-8},
    "pressure": {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-8},
    # the P2 mass matrix never changes: factorise once (compat.direct_solver: PETSc's own
    # Cholesky in serial, SuperLU_DIST in parallel; 3D at scale: cg + bjacobi/icc instead)
    "correction": {"ksp_type": "preonly"},
}
_instances = itertools.count()


def _positive(name, value):
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"GasSolver: {name} = {value!r}; allowed: a finite number > 0")
    return float(value)


class GasSolver:
    """Gas phase of the MP-PIC model, eqs (1)-(2), by the scheme in the module docstring.

    The coupled step hands over the particle side with :meth:`set_coupling` (eps_g, beta,
    f_p, j_p) and :meth:`roll_eps_g` (eps_g^n <- eps_g) before each ``step()``.  noslip_tags: v = 0; slip_tags: v . n = 0 on axis-aligned walls;
    velocity_tags: {tag: callable(x) -> (gdim, N) array}; pressure_tags: {tag: p in Pa}.
    petsc_options: {"momentum"|"pressure"|"correction": {PETSc option: value}} over the defaults.
    convection: keep the (u^n . grad) u* term; rotational: chi of step 3 (0 switches it off).
    """

    def __init__(self, mesh, facet_tags, *, rho_g, mu_g, dt, gravity=None, noslip_tags=(),
                 slip_tags=(), pressure_tags=None, velocity_tags=None, petsc_options=None,
                 convection=True, rotational=1.0, particle_flux=False, implicit_drag=False):
        self.mesh, self.facet_tags = mesh, facet_tags
        gdim = self.gdim = mesh.geometry.dim
        fdim = mesh.topology.dim - 1
        gravity = (0.0, -9.81, 0.0)[:gdim] if gravity is None else tuple(gravity)
        if len(gravity) != gdim:
            raise ValueError(f"GasSolver: gravity = {gravity!r}; allowed: {gdim} components")
        pressure_tags = dict(pressure_tags or {})
        velocity_tags = dict(velocity_tags or {})
        self._check_tags(noslip_tags, slip_tags, pressure_tags, velocity_tags)
        self.pressure_tags = pressure_tags

        self.V = compat.vector_space(mesh, 2)
        self.Q = compat.scalar_space(mesh, 1)
        self.Q1v = compat.vector_space(mesh, 1)
        V, Q = self.V, self.Q
        self.u, self.u_n, self._u_s = fem.Function(V), fem.Function(V), fem.Function(V)
        self.p, self._dp = fem.Function(Q), fem.Function(Q)
        self.eps_g, self.eps_g_n, self.beta = fem.Function(Q), fem.Function(Q), fem.Function(Q)
        self.f_p = fem.Function(self.Q1v)
        # particle volume flux eps_p v_p (P1 vector, set by the caller) when particle_flux:
        # then d(eps_g)/dt = div(eps_p v_p) (particle continuity, eps_g = 1 - eps_p) replaces
        # the time difference of eps_g in the continuity equation: the same equation, but fed
        # by the smooth deposited flux instead of the difference of two noisy deposits.
        self.j_p = fem.Function(self.Q1v)
        self.j_p.name = "j_p"
        for f, name in [(self.u, "v_g"), (self.p, "p"), (self.eps_g, "eps_g"),
                        (self.beta, "beta"), (self.f_p, "f_p")]:
            f.name = name
        self.eps_g.x.array[:] = 1.0
        self.eps_g_n.x.array[:] = 1.0

        # Boundary conditions: velocity first, then slip, then no-slip (walls win at corners).
        self._u_bc, bcu = {}, []
        for tag, func in velocity_tags.items():
            self._u_bc[tag] = fem.Function(V)
            self._u_bc[tag].interpolate(func)
            bcu.append(compat.dirichlet_bc(self._u_bc[tag], V, fdim, facet_tags.find(tag)))
        for tag in slip_tags:
            bcu += self._slip_bcs(tag)
        zero = np.zeros(gdim, dtype=PETSc.ScalarType)
        bcu += [compat.dirichlet_bc(zero, V, fdim, facet_tags.find(t)) for t in noslip_tags]
        self._bcu = bcu
        self._bcu_homogeneous = not velocity_tags      # no-slip and slip conditions: v = 0
        self._p_dofs, bcp = {}, []
        for tag, value in pressure_tags.items():
            dofs = fem.locate_dofs_topological(Q, fdim, facet_tags.find(tag))
            self._p_dofs[tag] = dofs
            bcp.append(compat.dirichlet_bc_on_dofs(0.0, dofs, Q))
            self.p.x.array[dofs] = value
        self._bcp = bcp

        # Forms.
        self._dt = fem.Constant(mesh, PETSc.ScalarType(_positive("dt", dt)))
        rho = fem.Constant(mesh, PETSc.ScalarType(_positive("rho_g", rho_g)))
        mu = fem.Constant(mesh, PETSc.ScalarType(_positive("mu_g", mu_g)))
        g = fem.Constant(mesh, np.asarray(gravity, dtype=PETSc.ScalarType))
        eps, eps_n, beta, f_p, dt = self.eps_g, self.eps_g_n, self.beta, self.f_p, self._dt
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        dp, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
        n = ufl.FacetNormal(mesh)
        ds = ufl.Measure("ds", domain=mesh, subdomain_data=facet_tags)
        a = rho * eps / dt + beta
        self._tau = lambda w: mu * eps * (ufl.grad(w) + ufl.grad(w).T)
        a1 = (a * ufl.inner(u, v) + ufl.inner(self._tau(u), ufl.grad(v))) * ufl.dx
        if pressure_tags:  # leaves mu eps (grad v) n = 0 as the natural condition there
            a1 -= mu * eps * ufl.inner(ufl.dot(ufl.grad(u).T, n), v) * ds(tuple(pressure_tags))
        if convection:
            a1 += rho * eps * ufl.inner(ufl.dot(ufl.grad(u), self.u_n), v) * ufl.dx
        # drag: deferred correction -beta (u - u_n) - f_p (f_p: force on the particles), or,
        # with implicit_drag, fully implicit -beta u + f_p (f_p: the deposit of beta_p v_p), which
        # also damps the gas's sub-filter velocity noise (the deferred form leaves it undamped)
        drag_src = rho * eps / dt * self.u_n + f_p if implicit_drag else a * self.u_n - f_p
        L1 = ufl.inner(drag_src - eps * ufl.grad(self.p) + eps * rho * g, v) * ufl.dx
        a2 = eps**2 / a * ufl.inner(ufl.grad(dp), ufl.grad(q)) * ufl.dx
        deps_dt = ufl.div(self.j_p) if particle_flux else (eps - eps_n) / dt
        L2 = -(ufl.div(eps * self._u_s) + deps_dt) * q * ufl.dx
        w = self._u_s - eps / a * ufl.grad(self._dp)  # u^{n+1} before projection
        a3 = ufl.inner(u, v) * ufl.dx
        # Rotational part of the pressure update: -chi (mu/eps) (continuity residual of u*),
        # projected onto P1 with the lumped mass (the viscous Cahouet-Chabard term).
        chi = fem.Constant(mesh, PETSc.ScalarType(rotational))
        Lrot = chi * mu / eps * (ufl.div(eps * self._u_s) + deps_dt) * q * ufl.dx
        self._Lrot, self._brot = fem.form(Lrot), None
        self._rotational = rotational > 0
        m = compat.assemble_vector(fem.form(q * ufl.dx))
        compat.ghost_update_add(m)
        compat.ghost_update_insert(m)
        with m.localForm() as loc:
            self._lumped = loc.array.copy()
        L3 = ufl.inner(w, v) * ufl.dx
        # Residual of the continuity equation, nonzero only on pressure-boundary dofs: their
        # (consistent) gas volume flux, exactly balancing the discrete continuity equation.
        Lflux = (ufl.inner(eps * w, ufl.grad(q)) - deps_dt * q) * ufl.dx \
            - eps * ufl.dot(self._u_s, n) * q * ufl.ds
        self._a1, self._a2, self._a3 = fem.form(a1), fem.form(a2), fem.form(a3)
        self._L1, self._L2, self._L3 = fem.form(L1), fem.form(L2), fem.form(L3)
        self._Lflux = fem.form(Lflux)
        self._ds, self._n, self._rho, self._g, self._convection = ds, n, rho, g, convection
        self._A1 = compat.petsc_create_matrix(self._a1)
        self._A2 = compat.petsc_create_matrix(self._a2)
        self._A3 = compat.assemble_matrix(self._a3, self._bcu)  # no coefficients: once
        self._b1, self._b2 = compat.petsc_create_vector(self._L1), compat.petsc_create_vector(self._L2)
        self._b3, self._bflux = compat.petsc_create_vector(self._L3), compat.petsc_create_vector(self._Lflux)
        self._nullspace = None
        if not pressure_tags:  # closed domain: pressure up to a constant
            self._nullspace = PETSc.NullSpace().create(constant=True, comm=mesh.comm)
        self._ksp = self._make_solvers(petsc_options or {})
        self._forces, self._flux_forms = {}, {}
        self._bflux_current = False
        self.residuals = {}                # relative residual of each KSP's last solve

    # -- set-up helpers ------------------------------------------------------------------------
    def _check_tags(self, noslip, slip, pressure, velocity):
        known = set(np.unique(self.facet_tags.values).tolist())
        known = set().union(*self.mesh.comm.allgather(known))
        seen = {}
        for kind, tags in [("noslip_tags", noslip), ("slip_tags", slip),
                           ("pressure_tags", pressure), ("velocity_tags", velocity)]:
            for t in tags:
                if t not in known:
                    raise ValueError(f"GasSolver: {kind} contains {t!r}, not a facet tag of the "
                                     f"mesh; allowed: {sorted(known)}")
                if t in seen:
                    raise ValueError(f"GasSolver: tag {t!r} is in both {seen[t]} and {kind}")
                seen[t] = kind
        for t, func in velocity.items():
            if not callable(func):
                raise ValueError(f"GasSolver: velocity_tags[{t!r}] = {func!r}; allowed: a "
                                 "callable x -> array of shape (gdim, N)")

    def _slip_bcs(self, tag):
        """v_i = 0 on the facets of `tag` whose normal is the x_i axis (axis-aligned walls)."""
        fdim = self.mesh.topology.dim - 1
        facets = self.facet_tags.find(tag)
        x = compat.facet_node_coordinates(self.mesh, facets)[:, :, :self.gdim]
        spread = x.max(axis=1) - x.min(axis=1)
        axis = np.argmin(spread, axis=1)
        size = spread.max(axis=1)
        if np.any(spread[np.arange(len(facets)), axis] > 1e-8 * size):
            raise ValueError(f"GasSolver: slip_tags contains {tag!r} with facets not normal to a "
                             "coordinate axis; allowed: axis-aligned plane walls")
        bcs = []
        for i in range(self.gdim):
            Vi = self.V.sub(i)
            dofs = fem.locate_dofs_topological(Vi, fdim, facets[axis == i])
            bcs.append(compat.dirichlet_bc_on_dofs(0.0, dofs, Vi))
        return bcs

    def renew_solvers(self):
        """A new pressure KSP with the same options.  GAMG keeps internal state from one set-up
        to the next, so a step's pressure solve depends by round-off on the solves before it;
        after this call it depends on the state alone.  A run renews it where it writes a
        checkpoint, so that a run continued from the checkpoint (whose solvers are new) steps
        exactly as the uninterrupted one (a new GAMG costs ~2.4 its re-set-up, so not every
        step)."""
        old = self._ksp["pressure"]
        ksp = compat.ksp(self.mesh.comm, *self._options["pressure"])
        ksp.setOperators(self._A2)
        ksp.setConvergenceHistory(reset=True)
        old.destroy()
        self._ksp["pressure"] = ksp

    def _make_solvers(self, petsc_options):
        unknown = set(petsc_options) - set(_DEFAULT_OPTIONS)
        if unknown:
            raise ValueError(f"GasSolver: petsc_options has {sorted(unknown)}; allowed keys: "
                             f"{sorted(_DEFAULT_OPTIONS)}")
        k = next(_instances)
        # each solver's options are set in PETSc's database only while its KSP reads them
        # (compat.ksp), and kept here for renew_solvers: the database holds at most 512
        # options, and a process that makes many runs (a study under mpirun) must not fill it
        ksps, self._options = {}, {}
        for name, A in [("momentum", self._A1), ("pressure", self._A2), ("correction", self._A3)]:
            prefix = f"fempic_gas{k}_{name}_"
            defaults = dict(_DEFAULT_OPTIONS[name])
            if defaults.get("ksp_type") == "preonly":
                defaults.update(compat.direct_solver(self.mesh.comm))
            options = {key.lstrip("-"): (str(value).lower() if isinstance(value, bool) else value)
                       for key, value in {**defaults, **petsc_options.get(name, {})}.items()}
            self._options[name] = (prefix, options)
            ksp = compat.ksp(self.mesh.comm, prefix, options)
            ksp.setOperators(A)
            ksp.setConvergenceHistory(reset=True)   # this solve's residual norms, for the report
            ksps[name] = ksp
        for name in ("momentum", "correction"):  # start from the last solution
            ksps[name].setInitialGuessNonzero(ksps[name].getType() != "preonly")
        return ksps

    @staticmethod
    def _lift(b, a, bcs, homogeneous):
        """Dirichlet values into an assembled right-hand side: lifting b -= A g and b = g on
        the constrained dofs; with g = 0 the lifting subtracts zeros and is skipped (ghost
        contributions are still added to their owners)."""
        if homogeneous:
            compat.ghost_update_add(b)
            compat.set_bc(b, bcs)
        else:
            compat.apply_lifting(b, a, bcs)

    # -- public ----------------------------------------------------------------------------------
    def set_coupling(self, eps_g=None, beta=None, f_p=None, j_p=None):
        """The particle side of the next step, as arrays of the Functions' dofs (owned and
        ghosts): gas fraction eps_g (P1), implicit drag coefficient beta (P1, kg/(m^3 s)), the
        parcels' implicit drag source f_p and volume flux j_p = eps_p v_p (P1 vectors).
        Omitted ones keep their values."""
        for f, a in ((self.eps_g, eps_g), (self.beta, beta), (self.f_p, f_p), (self.j_p, j_p)):
            if a is not None:
                f.x.array[:] = a

    def state(self) -> dict:
        """This rank's dof arrays of every field that carries over between steps."""
        return {f"gas.{n}": f.x.array for n, f in self._state_functions().items()}

    def load_state(self, state) -> None:
        for n, f in self._state_functions().items():
            f.x.array[:] = state[f"gas.{n}"]

    def _state_functions(self):
        return {"u": self.u, "u_n": self.u_n, "u_s": self._u_s, "p": self.p, "dp": self._dp,
                "eps_g": self.eps_g, "eps_g_n": self.eps_g_n, "beta": self.beta, "f_p": self.f_p,
                "j_p": self.j_p}

    def roll_eps_g(self):
        """eps_g^n <- eps_g: the gas fraction of the step just made becomes the old level."""
        self.eps_g_n.x.array[:] = self.eps_g.x.array

    def set_dt(self, dt):
        self._dt.value = _positive("dt", dt)

    def set_velocity(self, tag, func):
        """Re-interpolate the Dirichlet velocity of `tag` (e.g. a time-dependent inflow)."""
        if tag not in self._u_bc:
            raise ValueError(f"GasSolver.set_velocity: tag {tag!r} is not a velocity tag; "
                             f"allowed: {sorted(self._u_bc)}")
        self._u_bc[tag].interpolate(func)

    def _solve(self, name, b, x):
        """Solve with the KSP `name`; its relative residual (the last residual norm over the
        first, in the KSP's own norm: the number its rtol is compared with; 0 for a direct
        solve, which computes none) is kept for the solver report (``self.residuals``); a KSP
        that diverged is a SolverError naming it."""
        ksp = self._ksp[name]
        ksp.solve(b, compat.petsc_vector(x))
        reason = ksp.getConvergedReason()
        hist = ksp.getConvergenceHistory()
        rel = float(hist[-1] / hist[0]) if len(hist) > 1 and hist[0] > 0 else 0.0
        self.residuals[name] = rel
        if reason < 0:
            raise SolverError(f"gas {name} solve diverged (PETSc KSP reason {reason}, "
                              f"{ksp.getIterationNumber()} iterations, relative residual "
                              f"{rel:.3g})")
        x.x.scatter_forward()

    def step(self):
        """Advance one dt. Returns wall seconds {"assemble", "solve", "solves": {name: s}},
        KSP iterations {"iterations": {name: n}} and the relative velocity change "du"."""
        t_asm, t_sol, t0 = 0.0, {}, time.perf_counter()
        for f in (self.eps_g, self.eps_g_n, self.beta, self.f_p, self.j_p):
            f.x.scatter_forward()  # the caller may have written the owned entries only
        self._u_s.x.array[:] = self.u_n.x.array
        # 1. tentative velocity
        compat.assemble_matrix(self._a1, self._bcu, self._A1)
        compat.assemble_vector(self._L1, self._b1)
        self._lift(self._b1, self._a1, self._bcu, self._bcu_homogeneous)
        t1 = time.perf_counter()
        self._solve("momentum", self._b1, self._u_s)
        t2 = time.perf_counter()
        t_asm, t_sol["momentum"] = t1 - t0, t2 - t1
        # 2. pressure increment
        compat.assemble_matrix(self._a2, self._bcp, self._A2)
        compat.assemble_vector(self._L2, self._b2)
        self._lift(self._b2, self._a2, self._bcp, True)      # dp = 0 on pressure boundaries
        if self._nullspace is not None:
            self._A2.setNullSpace(self._nullspace)
            self._nullspace.remove(self._b2)
        t3 = time.perf_counter()
        self._solve("pressure", self._b2, self._dp)
        t4 = time.perf_counter()
        t_asm, t_sol["pressure"] = t_asm + t3 - t2, t4 - t3
        # 3. velocity update (mass matrix assembled once), pressure update
        compat.assemble_vector(self._L3, self._b3)
        self._lift(self._b3, self._a3, self._bcu, self._bcu_homogeneous)
        t5 = time.perf_counter()
        self._solve("correction", self._b3, self.u)
        t6 = time.perf_counter()
        t_asm, t_sol["correction"] = t_asm + t5 - t4, t6 - t5
        self.p.x.array[:] += self._dp.x.array
        if self._rotational:
            self._brot = compat.assemble_vector(self._Lrot, self._brot)
            compat.ghost_update_add(self._brot)
            compat.ghost_update_insert(self._brot)
            with self._brot.localForm() as loc:
                r = loc.array / self._lumped
            for dofs in self._p_dofs.values():
                r[dofs] = 0.0
            self.p.x.array[:] -= r
        self._bflux_current = False        # flux() assembles this step's boundary fluxes
        du = self.mesh.comm.allreduce(np.abs(self.u.x.array - self.u_n.x.array).max(initial=0),
                                      op=MPI.MAX)
        umax = self.mesh.comm.allreduce(np.abs(self.u.x.array).max(initial=0), op=MPI.MAX)
        self.u_n.x.array[:] = self.u.x.array
        t_asm += time.perf_counter() - t6
        return {"assemble": t_asm, "solve": sum(t_sol.values()), "solves": t_sol,
                "iterations": {k: ksp.getIterationNumber() for k, ksp in self._ksp.items()},
                "du": du / umax if umax > 0 else 0.0}

    def flux(self, tag):
        """Gas volume flux out through the tagged boundary, integral of eps_g v . n (m^2/s in 2D).

        On a pressure boundary it is the consistent flux of the last step's continuity equation
        (its residual at the boundary's dofs), so that the outward fluxes and
        d/dt integral(eps_g) balance to solver tolerance; elsewhere the plain integral.
        Collective (call on every rank), after ``step()`` and before the fields of the next
        step are set.
        """
        comm = self.mesh.comm
        if not self._bflux_current:
            compat.assemble_vector(self._Lflux, self._bflux)
            compat.ghost_update_add(self._bflux)
            self._bflux_current = True
        if tag not in self._flux_forms:
            self._flux_forms[tag] = fem.form(self.eps_g * ufl.dot(self._u_s, self._n)
                                             * self._ds(tag))
        total = comm.allreduce(fem.assemble_scalar(self._flux_forms[tag]), op=MPI.SUM)
        if tag in self._p_dofs:
            dofs = self._p_dofs[tag]
            owned = dofs[dofs < self.Q.dofmap.index_map.size_local]
            total += comm.allreduce(self._bflux.array_r[owned].sum(), op=MPI.SUM)
        return float(total)

    def boundary_force(self, tag):
        """Force of the gas on the tagged wall (N, per unit depth in 2D), (gdim,) array.

        Volume (residual) form: F_i = -R(u, p; w_i) with w_i = e_i on the wall's dofs and 0 at
        all other dofs, R the steady momentum residual with the traction (-eps_g p I + tau_g) n
        integrated by parts.  Exact for a converged steady state; quasi-steady otherwise.
        Collective.
        """
        if tag not in self._forces:
            fdim = self.mesh.topology.dim - 1
            dofs = fem.locate_dofs_topological(self.V, fdim, self.facet_tags.find(tag))
            eps, u, rho = self.eps_g, self.u, self._rho
            self._forces[tag] = []
            for i in range(self.gdim):
                w = fem.Function(self.V)
                w.x.array.reshape(-1, self.gdim)[dofs, i] = 1.0
                R = ufl.inner(self.f_p - eps * rho * self._g, w) \
                    + ufl.inner(self._tau(u), ufl.grad(w)) - self.p * ufl.div(eps * w)
                if self._convection:
                    R += rho * eps * ufl.inner(ufl.dot(ufl.grad(u), u), w)
                self._forces[tag].append((w, fem.form(-R * ufl.dx)))
        comm = self.mesh.comm
        return np.array([comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM)
                         for _, f in self._forces[tag]])
