"""Mesh -> parcels: finite-element fields evaluated at located parcel positions, in numpy.

A Lagrange field u_h = sum_k u_k phi_k is evaluated in cell c at a point with barycentric
coordinates l_0..l_d (w.r.t. the cell's geometry nodes, which are in the reference order the dof
layout follows) from the cell's dofs (compat.cell_dofs) and the basis in barycentric form:

  P1: phi_i = l_i,   grad phi_i = grad l_i (constant in the cell)
  P2: vertex i: phi_i = l_i (2 l_i - 1),      grad = (4 l_i - 1) grad l_i
      edge (a, b): phi = 4 l_a l_b,           grad = 4 (l_a grad l_b + l_b grad l_a)
      in dolfinx/basix local order: vertices 0..d, then the edges
      triangle (1,2), (0,2), (0,1); tetrahedron (2,3), (1,3), (1,2), (0,3), (0,2), (0,1).
  DG0: the cell value.

Cell averages: P1 the mean of the vertex values; P2 the mean of the edge values in 2D (vertex
functions integrate to 0 on a triangle) and (6 mean(edges) - mean(vertices)) / 5 in 3D
(int phi_vertex = -|T|/20, int phi_edge = |T|/5 on a tetrahedron).

The arrays of u are read as they are: ghost values must be up to date (scatter_forward).
"""
from __future__ import annotations

import numpy as np

from fempic.fem import compat, kernels
from fempic.fem.locate import CellGeometry

def _int32(cells):
    return np.ascontiguousarray(cells, dtype=np.int32)


class Interpolator:
    """Evaluate P1 / P2 / DG0 (scalar or vector) Functions at (cells, barycentric coords)."""

    def __init__(self, cg_or_mesh):
        self.cg = cg_or_mesh if isinstance(cg_or_mesh, CellGeometry) else CellGeometry(cg_or_mesh)
        self._spaces = {}

    def _layout(self, u):
        V = u.function_space
        key = id(V)
        if key not in self._spaces:
            family, degree, bs = compat.element_info(V)
            disc = compat.is_discontinuous(family)
            ok = (degree in (1, 2) and not disc) or (degree == 0 and disc)
            if not ok or compat.needs_dof_transformations(V):
                raise ValueError(f"Interpolator: element {family} {degree} not supported; "
                                 "allowed: Lagrange degree 1 or 2, DG degree 0 (scalar or "
                                 "vector)")
            dofs = np.ascontiguousarray(compat.cell_dofs(V)[:self.cg.n_cells], dtype=np.int32)
            self._spaces[key] = (V, dofs, degree, bs)
        return self._spaces[key][1:]

    def _coefficients(self, u, cells):
        dofs, degree, bs = self._layout(u)
        arr = u.x.array.reshape(-1, bs)
        return arr[dofs[cells]], degree, bs              # (N, ndofs, bs)

    @staticmethod
    def _squeeze(val, bs):
        return val[:, 0] if bs == 1 else val

    def value(self, u, cells, lam):
        """u at the points: (N,) for a scalar, (N, bs) for a vector field
        (fempic.fem.kernels.gather_value)."""
        dofs, degree, bs = self._layout(u)
        out = np.empty((len(cells), bs))
        kernels.gather_value(u.x.array.reshape(-1, bs), dofs, _int32(cells),
                             np.ascontiguousarray(lam, dtype=np.float64), degree, out)
        return self._squeeze(out, bs)

    def grad(self, u, cells, lam=None):
        """grad u at the points: (N, gdim) scalar, (N, bs, gdim) vector (row i: grad u_i).

        P1 and DG0 gradients are constant per cell (lam not needed)
        (fempic.fem.kernels.gather_grad)."""
        dofs, degree, bs = self._layout(u)
        if degree == 2 and lam is None:
            raise ValueError("Interpolator.grad: a P2 gradient needs the barycentric coordinates")
        if lam is None:
            lam = np.zeros((len(cells), self.cg.tdim + 1))
        out = np.empty((len(cells), bs, self.cg.gdim))
        kernels.gather_grad(u.x.array.reshape(-1, bs), dofs, self.cg.A, _int32(cells),
                            np.ascontiguousarray(lam, dtype=np.float64), degree, out)
        return out[:, 0] if bs == 1 else out

    def cell_average(self, u, cells):
        """Mean of u over each cell (exact for the element; see module docstring)."""
        coef, degree, bs = self._coefficients(u, cells)
        d = self.cg.tdim
        if degree < 2:
            avg = coef.mean(axis=1)
        elif d == 2:
            avg = coef[:, 3:].mean(axis=1)
        else:
            avg = (6.0 * coef[:, 4:].mean(axis=1) - coef[:, :4].mean(axis=1)) / 5.0
        return self._squeeze(avg, bs)

    def divergence(self, u, cells, lam=None):
        """div u of a vector field at the points (the trace of grad)."""
        return np.trace(self.grad(u, cells, lam), axis1=1, axis2=2)
