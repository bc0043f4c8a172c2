"""Compiled per-parcel kernels (numba): the loops over parcels of locate, interpolation and
projection, one pass each, without temporaries.

Each kernel is the loop its numpy caller describes in its docstring, in the same order of
operations where the caller's numpy form has one (barycentric coordinates, the walk, the
tracking, the deposit: the same arithmetic, so the same bits); the interpolation sums over
the cell's dofs in the dof order.  Arrays are C-contiguous float64 / int32; no kernel
allocates per parcel.  ``cache=True``: numba compiles each kernel once per machine and keeps
the machine code beside the package (or in the user's cache directory where the package is not
writable; ``NUMBA_CACHE_DIR`` chooses another); ``compile_all`` compiles them all and returns
the seconds it took (benchmarks report it).
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit

ARRIVED, HIT, PARTITION, LOST = 0, 1, 2, 3
#: track status of a segment whose start could not be found by the walk (the caller searches
#: the bounding-box tree and tracks it again)
NEED_SEARCH = 9


# ----------------------------------------------------------------------------------------------
# Location
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def barycentric(Ab, x, cells, out):
    """out[p] = l(x[p]) in cells[p]: l_i = b_i + sum_k A_ik x_k (Ab = [A^T; b] per cell)."""
    g = x.shape[1]
    nv = Ab.shape[2]
    for p in range(x.shape[0]):
        c = cells[p]
        for i in range(nv):
            s = Ab[c, g, i]
            for k in range(g):
                s += Ab[c, k, i] * x[p, k]
            out[p, i] = s


@njit(cache=True)
def _bary_min(Ab, x, p, c, lam):
    """l(x[p]) in cell c into lam; returns (min l_i, index of the first minimum)."""
    g = x.shape[1]
    nv = Ab.shape[2]
    lmin = np.inf
    imin = 0
    for i in range(nv):
        s = Ab[c, g, i]
        for k in range(g):
            s += Ab[c, k, i] * x[p, k]
        lam[i] = s
        if s < lmin:
            lmin = s
            imin = i
    return lmin, imin


@njit(cache=True)
def walk(Ab, neighbour, x, cells, tol, max_steps):
    """Walk each point from its guessed cell (cells[p] >= 0) to the cell holding it: step to
    the neighbour across the facet of the most negative l_i until min l_i >= -tol.  cells is
    updated in place; returns found (bool per point; False: walked off the local mesh or not
    there after max_steps, or no guess)."""
    n = x.shape[0]
    nv = Ab.shape[2]
    found = np.zeros(n, np.bool_)
    lam = np.empty(nv)
    for p in range(n):
        c = cells[p]
        for _ in range(max_steps):
            if c < 0:
                break
            lmin, f = _bary_min(Ab, x, p, c, lam)
            if lmin >= -tol:
                found[p] = True
                break
            c = neighbour[c, f]
        cells[p] = c
    return found


@njit(cache=True)
def track(Ab, neighbour, nbr_rank, x0, x1, cells0, tol, max_steps, max_stall):
    """Follow the segments x0 -> x1 (x0 in cells0) through the cells (fempic.fem.locate's
    module docstring).  Returns (status, cell, t, facet): status ARRIVED, HIT, PARTITION, -1
    (not followed to the end: the caller searches x1) or NEED_SEARCH (x0 not in cells0 and
    not found by the walk from it: the caller searches x0 and tracks again); cell: the cell
    reached or left last; t: fraction of the segment travelled; facet: the exit facet."""
    n, g = x0.shape
    nv = Ab.shape[2]
    status = np.full(n, -1, np.int8)
    cell = cells0.copy()
    t_out = np.zeros(n)
    facet = np.full(n, -1, np.int8)
    a = np.empty(nv)
    l1 = np.empty(nv)
    for p in range(n):
        c = cell[p]
        t = 0.0
        stall = 0
        for it in range(max_steps):
            cc = c if c >= 0 else 0
            lmin1, _ = _bary_min(Ab, x1, p, cc, l1)
            if lmin1 >= -tol and c >= 0:
                status[p] = ARRIVED
                break
            amin, _ = _bary_min(Ab, x0, p, cc, a)
            if it == 0 and (c < 0 or amin < -1e-9):      # x0 must be in cells0: find it
                found = False
                if c >= 0:
                    for _w in range(64):
                        lmin, f = _bary_min(Ab, x0, p, c, a)
                        if lmin >= -tol:
                            found = True
                            break
                        c = neighbour[c, f]
                        if c < 0:
                            break
                if not found:
                    status[p] = NEED_SEARCH
                    break
                cell[p] = c
                _bary_min(Ab, x0, p, c, a)
                lmin1, _ = _bary_min(Ab, x1, p, c, l1)
                if lmin1 >= -tol:
                    status[p] = ARRIVED
                    break
            te = np.inf
            f = 0
            for i in range(nv):
                s = l1[i] - a[i]
                if s < -tol:
                    ti = -a[i] / s
                    if ti < te:
                        te = ti
                        f = i
            if not np.isfinite(te):                      # outside w.r.t. a facet it moves along
                best = np.inf
                for i in range(nv):
                    v = a[i] + (l1[i] - a[i])
                    if v < best:
                        best = v
                        f = i
                te = 0.0
            te = min(max(te, t), 1.0)
            stall = 0 if te > t else stall + 1
            t = te
            facet[p] = f
            nb = neighbour[c, f]
            if nb < 0:
                status[p] = PARTITION if nbr_rank[c, f] >= 0 else HIT
                break
            c = nb
            if stall >= max_stall:                       # circling round a vertex
                break
        cell[p] = c
        t_out[p] = t
    return status, cell, t_out, facet


# ----------------------------------------------------------------------------------------------
# Mesh -> parcels
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def _p2_basis(lam, d, phi):
    """P2 basis at barycentric lam, dolfinx's local order (vertices, then the edges)."""
    nv = d + 1
    for i in range(nv):
        phi[i] = lam[i] * (2.0 * lam[i] - 1.0)
    if d == 2:
        phi[3] = 4.0 * lam[1] * lam[2]
        phi[4] = 4.0 * lam[0] * lam[2]
        phi[5] = 4.0 * lam[0] * lam[1]
    else:
        phi[4] = 4.0 * lam[2] * lam[3]
        phi[5] = 4.0 * lam[1] * lam[3]
        phi[6] = 4.0 * lam[1] * lam[2]
        phi[7] = 4.0 * lam[0] * lam[3]
        phi[8] = 4.0 * lam[0] * lam[2]
        phi[9] = 4.0 * lam[0] * lam[1]


@njit(cache=True)
def gather_value(arr, dofs, cells, lam, degree, out):
    """out[p, :] = sum_k phi_k(lam[p]) arr[dofs[cells[p], k], :] (P0, P1 or P2; arr (ndof,
    bs))."""
    n = cells.shape[0]
    bs = arr.shape[1]
    nk = dofs.shape[1]
    d = lam.shape[1] - 1
    phi = np.empty(nk)
    for p in range(n):
        c = cells[p]
        if degree == 0:
            phi[0] = 1.0
        elif degree == 1:
            for k in range(nk):
                phi[k] = lam[p, k]
        else:
            _p2_basis(lam[p], d, phi)
        for b in range(bs):
            s = 0.0
            for k in range(nk):
                s += phi[k] * arr[dofs[c, k], b]
            out[p, b] = s


@njit(cache=True)
def gather_grad(arr, dofs, A, cells, lam, degree, out):
    """out[p, b, :] = sum_k arr[dofs[c, k], b] grad phi_k at lam[p] (P1: grad l_k = A[c, k];
    P2: (4 l_i - 1) grad l_i at the vertices, 4 (l_a grad l_b + l_b grad l_a) at the edges)."""
    n = cells.shape[0]
    bs = arr.shape[1]
    nk = dofs.shape[1]
    g = A.shape[2]
    nv = A.shape[1]
    d = nv - 1
    gphi = np.empty((nk, g))
    ea = np.array([1, 0, 0, 2, 1, 1, 0, 0, 0])        # edge end points, 2D then 3D order
    eb = np.array([2, 2, 1, 3, 3, 2, 3, 2, 1])
    off = 0 if d == 2 else 3
    if degree == 0:
        out[:] = 0.0
        return
    if degree == 1:                                    # grad l_k = A[c, k]: no basis to build
        for p in range(n):
            c = cells[p]
            for b in range(bs):
                for j in range(g):
                    s = 0.0
                    for k in range(nk):
                        s += arr[dofs[c, k], b] * A[c, k, j]
                    out[p, b, j] = s
        return
    for p in range(n):
        c = cells[p]
        for i in range(nv):
            f = 4.0 * lam[p, i] - 1.0
            for j in range(g):
                gphi[i, j] = f * A[c, i, j]
        for e in range(nk - nv):
            ia, ib = ea[off + e], eb[off + e]
            for j in range(g):
                gphi[nv + e, j] = 4.0 * (lam[p, ia] * A[c, ib, j] + lam[p, ib] * A[c, ia, j])
        for b in range(bs):
            for j in range(g):
                s = 0.0
                for k in range(nk):
                    s += arr[dofs[c, k], b] * gphi[k, j]
                out[p, b, j] = s


# ----------------------------------------------------------------------------------------------
# Parcels -> mesh
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def scatter(dofs, cells, lam, values, out):
    """out[dofs[c, k], j] += lam[p, k] values[p, j] over parcels p in cell c = cells[p]."""
    nk = dofs.shape[1]
    nj = values.shape[1]
    for p in range(cells.shape[0]):
        c = cells[p]
        for k in range(nk):
            i = dofs[c, k]
            w = lam[p, k]
            for j in range(nj):
                out[i, j] += w * values[p, j]


def compile_all() -> float:
    """Compile (or load from the cache) every kernel on tiny inputs; the seconds it took."""
    t0 = time.perf_counter()
    for g in (2, 3):
        nv = g + 1
        Ab = np.zeros((1, g + 1, nv))
        Ab[0, g, :] = 1.0 / nv
        x = np.zeros((1, g))
        cells = np.zeros(1, np.int32)
        nbr = np.full((1, nv), -1, np.int32)
        lam = np.empty((1, nv))
        barycentric(Ab, x, cells, lam)
        walk(Ab, nbr, x, cells.copy(), 1e-12, 4)
        track(Ab, nbr, nbr, x, x, cells, 1e-12, 4, 4)
        for degree, nk in ((0, 1), (1, nv), (2, nv * (nv + 1) // 2)):
            dofs = np.zeros((1, nk), np.int32)
            arr = np.zeros((1, 2))
            gather_value(arr, dofs, cells, lam, degree, np.empty((1, 2)))
            gather_grad(arr, dofs, np.zeros((1, nv, g)), cells, lam, degree,
                        np.empty((1, 2, g)))
        scatter(np.zeros((1, nv), np.int32), cells, lam, np.zeros((1, 2)), np.zeros((1, 2)))
    return time.perf_counter() - t0
