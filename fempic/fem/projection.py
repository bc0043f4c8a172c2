"""Parcels -> mesh: volume fraction eps_p and other per-volume densities on P1 nodes.

Deposit with the P1 basis (barycentric) weights phi_i(x_p) and divide by the lumped mass,

    q_i = sum_p phi_i(x_p) Q_p / (D m_i),        m_i = int_Omega phi_i dx,

with D the quasi-2D depth (2D; D = 1 in 3D), so q is a true density per unit volume.  With
Q_p = V_p (parcel solid volume) this is eps_p.  As sum_i phi_i = 1, the P1 field conserves
int q dx = sum_p Q_p / D exactly; the lumped mass keeps it non-negative.  Contributions to
ghost nodes are added to their owners (scatter_reverse add), then ghosts are refreshed.

Conservative smoothing (`filter`): with K the P1 stiffness matrix and length L, solve

    (M_L + L^2 K) q_s = M_L q        (natural, i.e. Neumann, boundary conditions).

Since K 1 = 0, sum_i m_i q_s,i = sum_i m_i q_i: the integral is kept (a constant shift after the
solve removes the solver residual's share); M_L + L^2 K is an M-matrix on meshes without
obtuse angles, so q_s >= 0 there.  L is the filter length (m): the kernel's width.  The matrix
does not change: it is factorised once (Cholesky: PETSc's own in serial; SuperLU_DIST in parallel;
``[solver.filter]`` chooses another solver) and each filter is a back-substitution.
"""
from __future__ import annotations

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from fempic.fem import compat, kernels
from fempic.fem.locate import CellGeometry
from fempic.registry import Coefficient, Model, declare

PROJECTION = declare("projection", "parcels -> mesh: the deposit of eps_p and the exchange "
                     "terms onto P1", default="filtered",
                     context=("mesh", "Q1", "depth", "cg", "petsc_options"))


class Projector(Model):
    """Deposit parcel quantities onto the P1 space Q1 (see module docstring).

    The family's models (``projection.model``) are this class with a fixed filter: "filtered"
    (length = projection.length) and "lumped" (no filter)."""

    def __init__(self, mesh, Q1, depth=None, length=0.0, cg=None, rtol=1e-10,
                 petsc_options=None):
        family, degree, bs = compat.element_info(Q1)
        if degree != 1 or bs != 1 or compat.is_discontinuous(family):
            raise ValueError(f"Projector: Q1 = {family} {degree} (block size {bs}); allowed: a "
                             "scalar continuous P1 space")
        gdim = mesh.geometry.dim
        if gdim == 2:
            if depth is None or not depth > 0:
                raise ValueError(f"Projector: geometry.depth = {depth!r}; a 2D mesh needs the "
                                 "quasi-2D gap depth > 0 (m)")
        elif depth is not None:
            raise ValueError(f"Projector: depth = {depth!r} given for a 3D mesh; allowed: None")
        if not (length >= 0.0):
            raise ValueError(f"Projector: projection.length = {length!r}; allowed: >= 0 (m)")
        self.mesh, self.Q1, self.comm = mesh, Q1, mesh.comm
        self.depth = 1.0 if depth is None else float(depth)
        self.length = float(length)
        self.rtol = float(rtol)
        self.petsc_options = dict(petsc_options or {})
        self.cg = CellGeometry(mesh) if cg is None else cg
        self.dofs = np.ascontiguousarray(compat.cell_dofs(Q1)[:self.cg.n_cells], dtype=np.int32)
        imap = Q1.dofmap.index_map
        self.n_owned = imap.size_local
        self.n_local = imap.size_local + imap.num_ghosts
        v = ufl.TestFunction(Q1)
        b = compat.assemble_vector(compat.form(v * ufl.dx))
        compat.ghost_update_add(b)
        compat.ghost_update_insert(b)
        with b.localForm() as loc:
            self.m = loc.array.copy()                 # m_i = int phi_i dx, owned + ghosts
        b.destroy()
        self.total_m = self.comm.allreduce(self.m[:self.n_owned].sum(), op=MPI.SUM)
        self._ksp = None
        self._rhs = None
        self._V1 = None

    # -- deposit ---------------------------------------------------------------------------
    def _lam(self, parcels, lam):
        if len(parcels) and parcels.cell.min() < 0:
            raise ValueError("Projector: parcels with cell = -1 (not located / exited); "
                             "locate them or remove them before projecting")
        if lam is not None:
            return np.ascontiguousarray(lam, dtype=np.float64)
        lam = np.empty((len(parcels), self.cg.tdim + 1))
        kernels.barycentric(self.cg.Ab, np.ascontiguousarray(parcels.x), parcels.cell, lam)
        return lam

    def _sums(self, values, cells, lam):
        """(n_local, k) array of sum_p phi_i(x_p) values_p[j] per node, this rank's share
        (fempic.fem.kernels.scatter)."""
        acc = np.zeros((self.n_local, values.shape[1]))
        kernels.scatter(self.dofs, np.ascontiguousarray(cells, dtype=np.int32), lam,
                        np.ascontiguousarray(values), acc)
        return acc

    def nodal_sum(self, values, cells, lam):
        """P1 Function of sum_p phi_i(x_p) values_p per node (ghost shares added to owners)."""
        f = fem.Function(self.Q1)
        f.x.array[:] = self._sums(np.asarray(values, float).reshape(-1, 1), cells, lam)[:, 0]
        compat.scatter_reverse_add(f)
        return f

    def deposit(self, values, parcels, lam=None, filtered=False):
        """Density per unit volume of the per-parcel quantity values (N,) or (N, k).

        Returns a P1 Function (scalar), or a vector P1 Function for (N, k) values."""
        return self.deposit_fields([values], parcels, lam=lam, filtered=filtered)[0]

    def deposit_fields(self, parts, parcels, lam=None, filtered=False):
        """The densities of several per-parcel quantities in one pass over the parcels: parts
        is a list of (N,) or (N, k) arrays; returns a list of P1 Functions, scalar for (N,) and
        vector (k components) for (N, k)."""
        lam = self._lam(parcels, lam)
        n = len(parcels)
        cols = [np.asarray(v, dtype=np.float64).reshape(n, -1) for v in parts]
        for v, part in zip(cols, parts):
            if np.shape(part)[0] != n:
                raise ValueError(f"Projector.deposit: {np.shape(part)[0]} values for {n} "
                                 "parcels")
        acc = self._sums(np.hstack(cols) if len(cols) > 1 else cols[0], parcels.cell, lam)
        scalars = []
        for k in range(acc.shape[1]):
            f = fem.Function(self.Q1)
            f.x.array[:] = acc[:, k]
            compat.scatter_reverse_add(f)
            f.x.array[:] /= self.depth * self.m
            compat.scatter_forward(f)
            scalars.append(self.filter(f) if filtered else f)
        out, j = [], 0
        for part, v in zip(parts, cols):
            k = v.shape[1]
            if np.ndim(part) == 1:
                out.append(scalars[j])
            else:
                V1, perm = self.vector_space(k)
                u = fem.Function(V1)
                arr = u.x.array.reshape(-1, k)
                for i in range(k):
                    arr[perm, i] = scalars[j + i].x.array
                out.append(u)
            j += k
        return out

    def eps_p(self, parcels, lam=None, filtered=None):
        """Parcel volume fraction eps_p = sum_p phi_i V_p / (D m_i) (filtered if length > 0)."""
        filtered = self.length > 0 if filtered is None else filtered
        return self.deposit(parcels.volume(), parcels, lam=lam, filtered=filtered)

    def integral(self, f):
        """int f dx over the mesh (area integral in 2D) of a P1 Function."""
        return self.comm.allreduce(float(self.m[:self.n_owned] @ f.x.array[:self.n_owned]),
                                   op=MPI.SUM)

    def vector_space(self, k):
        """The vector P1 space (k components) and the map scalar dof -> vector block."""
        if self._V1 is None or self._V1[0].dofmap.index_map_bs != k:
            V1 = compat.vector_space(self.mesh, 1, dim=k)
            perm = np.empty(self.n_local, dtype=np.int64)
            perm[self.dofs.ravel()] = compat.cell_dofs(V1)[:self.cg.n_cells].ravel()
            self._V1 = (V1, perm)
        return self._V1

    # -- conservative filter ---------------------------------------------------------------
    def _solver(self):
        if self._ksp is None:
            u, v = ufl.TrialFunction(self.Q1), ufl.TestFunction(self.Q1)
            A = compat.assemble_matrix(compat.form(self.length ** 2 * ufl.inner(
                ufl.grad(u), ufl.grad(v)) * ufl.dx))
            diag = A.createVecLeft()
            diag.array[:] = self.m[:self.n_owned]
            A.setDiagonal(diag, addv=PETSc.InsertMode.ADD_VALUES)
            A.assemble()
            opts = {**compat.direct_solver(self.comm), "ksp_rtol": self.rtol,
                    "ksp_atol": 1e-300, **self.petsc_options}
            ksp = compat.ksp(self.comm, f"fempic_filter_{id(self)}_", opts)
            ksp.setOperators(A)
            self._A, self._ksp = A, ksp
        return self._ksp

    def filter(self, f):
        """Solve (M_L + L^2 K) f_s = M_L f; returns a new P1 Function (f itself if L == 0)."""
        if self.length == 0.0:
            return f
        ksp = self._solver()
        if self._rhs is None:
            self._rhs = fem.Function(self.Q1)
        self._rhs.x.array[:] = self.m * f.x.array
        out = fem.Function(self.Q1)
        out.x.array[:] = f.x.array
        ksp.setInitialGuessNonzero(ksp.getType() != "preonly")
        ksp.solve(compat.petsc_vector(self._rhs), compat.petsc_vector(out))
        if ksp.getConvergedReason() < 0:
            raise RuntimeError(f"Projector.filter: the {ksp.getType()} solve failed "
                               f"(reason {ksp.getConvergedReason()})")
        compat.scatter_forward(out)
        deficit = self.integral(f) - self.integral(out)
        out.x.array[:] += deficit / self.total_m
        return out



@PROJECTION.register("filtered")
class FilteredProjection(Projector):
    """The lumped-mass deposit smoothed by the conservative Helmholtz filter of length L."""

    coefficients = (Coefficient("length", 0.005, "m", "filter length L (MP-PIC wants "
                                "averaging volumes that hold many parcels)", lo=0.0,
                                lo_open=True),)

    def __init__(self, mesh, Q1, depth=None, cg=None, petsc_options=None, length=0.005):
        super().__init__(mesh, Q1, depth=depth, length=length, cg=cg,
                         petsc_options=petsc_options)


@PROJECTION.register("lumped")
class LumpedProjection(Projector):
    """The lumped-mass deposit alone (no filter)."""

    def __init__(self, mesh, Q1, depth=None, cg=None, petsc_options=None):
        super().__init__(mesh, Q1, depth=depth, length=0.0, cg=cg, petsc_options=petsc_options)
