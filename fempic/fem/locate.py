"""Which cell holds each parcel, and where a straight parcel path leaves the mesh.

Affine simplices (triangles, tetrahedra).  In cell c with vertices X_0..X_d the barycentric
coordinates are the affine functions l_i(x) = A_i . x + b_i (sum_i l_i = 1); x is in c when
min_i l_i(x) >= -tol.  Local facet i is the one opposite vertex i (where l_i = 0); its outward
unit normal is n_i = -grad l_i / |grad l_i|.

Walk (`Locator.locate`): from a guessed cell, step to the neighbour across the facet with the
most negative l_i until all l_i >= -tol; a bounded number of steps, then a global search with
a bounding-box tree for the rare points the walk did not find.

Tracking (`Locator.track`): along x(t) = x0 + t (x1 - x0), l_i(t) = a_i + t s_i; the segment
leaves the current cell through the facet with the smallest t_i = -a_i / s_i over s_i < 0
(equivalently l_i(x0) / (l_i(x0) - l_i(x1))), never going back in t.  It stops where x1 is in
the cell, or where the exit facet has no local neighbour: an exterior facet (a hit: point,
facet tag, outward normal, t) or a facet on the boundary of this rank's part of the mesh.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fempic.fem import compat, kernels

TOL = 1e-12           # barycentric tolerance for "inside" (dimensionless)
ARRIVED, HIT, PARTITION, LOST = (kernels.ARRIVED, kernels.HIT, kernels.PARTITION,
                                 kernels.LOST)


class CellGeometry:
    """Per-cell numpy data of an affine simplex mesh (local cells, owned first, then ghosts).

    X (nc, d+1, gdim) vertex coordinates in the cell's geometry-node order (the reference
    order the P1/P2 dof layouts follow); A (nc, d+1, gdim), b (nc, d+1): l_i = A_i . x + b_i;
    gnorm = |grad l_i|; normal (nc, d+1, gdim) outward unit normal of facet i; volume, centroid,
    h_min (smallest height); neighbour (nc, d+1): cell across facet i, -1 if none locally;
    facet_tag: tag of exterior facet i (0 untagged / not exterior); nbr_rank, nbr_gid: for a
    facet on this rank's partition boundary, the rank owning the cell across and that cell's
    global index (else -1); cell_owner, cell_gid: owner rank and global index of each cell.
    """

    def __init__(self, mesh, facet_tags=None):
        top = mesh.topology
        d, g = top.dim, mesh.geometry.dim
        if g != d:
            raise ValueError(f"CellGeometry: gdim={g} != tdim={d}; only volume meshes allowed")
        self.mesh, self.comm, self.tdim, self.gdim = mesh, mesh.comm, d, g
        imap = top.index_map(d)
        self.n_owned = imap.size_local
        nc = self.n_cells = imap.size_local + imap.num_ghosts
        nodes = compat.geometry_dofs(mesh)[:nc]
        if nodes.shape[1] != d + 1:
            raise ValueError(f"CellGeometry: {nodes.shape[1]} geometry nodes per cell; "
                             f"allowed: {d + 1} (affine simplices)")
        X = self.X = mesh.geometry.x[nodes, :g].copy()
        T = X[:, 1:] - X[:, :1]
        Ginv = np.linalg.inv(np.transpose(T, (0, 2, 1)))
        A = self.A = np.concatenate([-Ginv.sum(axis=1, keepdims=True), Ginv], axis=1)
        self.b = -np.einsum("nij,nj->ni", A, X[:, 0])
        self.b[:, 0] += 1.0
        self.Ab = np.ascontiguousarray(np.concatenate([np.transpose(A, (0, 2, 1)),
                                                       self.b[:, None, :]], axis=1))
        self.gnorm = np.linalg.norm(A, axis=2)
        self.normal = -A / self.gnorm[:, :, None]
        self.h_min = 1.0 / self.gnorm.max(axis=1)
        self.volume = np.abs(np.linalg.det(T)) / (2.0 if d == 2 else 6.0)
        self.centroid = X.mean(axis=1)
        top.create_connectivity(d - 1, d)
        top.create_connectivity(d, d - 1)
        c2f = self.cell_facets = compat.adjacency_to_array(top.connectivity(d, d - 1), d + 1)[:nc]
        f2c = top.connectivity(d - 1, d)
        off = np.asarray(f2c.offsets)
        links = np.asarray(f2c.array)
        pad = np.full((len(off) - 1, 2), -1, np.int32)
        pad[:, 0] = links[off[:-1]]
        two = np.diff(off) > 1
        pad[two, 1] = links[off[:-1][two] + 1]
        first = pad[c2f, 0]
        me = np.arange(nc, dtype=np.int32)[:, None]
        self.neighbour = np.where(first == me, pad[c2f, 1], first).astype(np.int32)
        fim = top.index_map(d - 1)
        ftag = np.zeros(fim.size_local + fim.num_ghosts, np.int32)
        if facet_tags is not None:
            ftag[np.asarray(facet_tags.indices)] = np.asarray(facet_tags.values)
        self.cell_gid = np.asarray(imap.local_to_global(np.arange(nc, dtype=np.int32)), np.int64)
        self.cell_owner = np.full(nc, self.comm.rank, np.int32)
        self.cell_owner[self.n_owned:] = np.asarray(imap.owners)
        self.facet_tag = np.zeros((nc, d + 1), np.int32)
        self.nbr_rank = np.full((nc, d + 1), -1, np.int32)
        self.nbr_gid = np.full((nc, d + 1), -1, np.int64)
        cu, iu = np.nonzero(self.neighbour < 0)
        if self.comm.size == 1:
            self.facet_tag[cu, iu] = ftag[c2f[cu, iu]]
        else:
            self._classify(cu, iu, c2f, pad, ftag, fim)
        self._gid_order = np.argsort(self.cell_gid)

    def _classify(self, cu, iu, c2f, pad, ftag, fim):
        """Parallel: is each facet without a local neighbour exterior, or shared with a rank?"""
        comm, rank = self.comm, self.comm.rank
        nf = fim.size_local + fim.num_ghosts
        fgid = np.asarray(fim.local_to_global(np.arange(nf, dtype=np.int32)), np.int64)
        mine = np.stack([fgid[c2f[cu, iu]], self.cell_gid[cu]], axis=1)
        parts = comm.allgather(mine)
        q = np.concatenate(parts)
        start = sum(len(p) for p in parts[:rank])
        order = np.argsort(fgid)
        pos = np.minimum(np.searchsorted(fgid[order], q[:, 0]), nf - 1)
        lf = order[pos]
        found = fgid[lf] == q[:, 0]
        out = np.full((len(q), 3), -1, np.int64)
        out[found, 2] = ftag[lf[found]]
        for k in range(2):
            c = pad[lf, k]
            cand = found & (c >= 0) & (c < self.n_owned)
            cand[cand] &= self.cell_gid[c[cand]] != q[cand, 1]
            out[cand, 0] = rank
            out[cand, 1] = self.cell_gid[c[cand]]
        res = np.empty_like(out)
        from mpi4py import MPI
        comm.Allreduce(out, res, op=MPI.MAX)
        res = res[start:start + len(mine)]
        self.nbr_rank[cu, iu] = res[:, 0]
        self.nbr_gid[cu, iu] = res[:, 1]
        self.facet_tag[cu, iu] = np.where(res[:, 0] < 0, np.maximum(res[:, 2], 0), 0)

    def local_cell(self, gids):
        """Local index of cells given by global index, -1 where not on this rank."""
        gids = np.asarray(gids, dtype=np.int64)
        srt = self.cell_gid[self._gid_order]
        pos = np.minimum(np.searchsorted(srt, gids), self.n_cells - 1)
        loc = self._gid_order[pos].astype(np.int32)
        return np.where(srt[pos] == gids, loc, -1).astype(np.int32)


@dataclass
class TrackResult:
    """Per-segment outcome of `Locator.track` (N segments).

    status: ARRIVED (x1 is in `cell`), HIT (left through an exterior facet), PARTITION (left
    this rank's cells through a facet shared with rank `nbr_rank`, into its cell `nbr_gid`),
    LOST (not resolved).  cell: final cell, -1 unless ARRIVED.  last_cell: the cell holding the
    hit/exit point (or the final cell).  hit: status == HIT.  t: fraction of the segment
    travelled.  x_hit, tag, normal, facet: exit point, its facet tag, outward unit normal, local
    facet index (meaningful for HIT and PARTITION).
    """
    status: np.ndarray
    cell: np.ndarray
    last_cell: np.ndarray
    t: np.ndarray
    x_hit: np.ndarray
    tag: np.ndarray
    normal: np.ndarray
    facet: np.ndarray
    nbr_rank: np.ndarray
    nbr_gid: np.ndarray

    @property
    def hit(self):
        return self.status == HIT


class Locator:
    """Point location and segment tracking on a CellGeometry (see module docstring)."""

    def __init__(self, cg, max_steps=64, max_track_steps=2000, tol=TOL):
        self.cg = cg
        self.max_steps = int(max_steps)               # walk steps before the tree search
        self.max_track_steps = int(max_track_steps)   # cell crossings along one segment
        self.tol = float(tol)
        self._tree = None
        self.n_fallback = 0          # points the walk handed to the tree search (diagnostic)

    @property
    def tree(self):
        if self._tree is None:
            self._tree = compat.bounding_box_tree(self.cg.mesh)
        return self._tree

    def barycentric(self, x, cells):
        """(N, d+1) barycentric coordinates of points x (N, gdim) in cells (N,)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        lam = np.empty((x.shape[0], self.cg.tdim + 1))
        kernels.barycentric(self.cg.Ab, x, np.ascontiguousarray(cells, dtype=np.int32), lam)
        return lam

    def inside(self, x, cells):
        """True where x is in cells (cells >= 0) within the tolerance."""
        ok = cells >= 0
        return ok & (self.barycentric(x, np.maximum(cells, 0)).min(axis=1) >= -self.tol)

    def search(self, x):
        """Global (rank-local) search with the bounding-box tree; -1 where no local cell."""
        x = np.asarray(x, dtype=np.float64)
        self.n_fallback += len(x)
        pts = np.zeros((len(x), 3))
        pts[:, :x.shape[1]] = x
        return compat.colliding_cells(self.cg.mesh, self.tree, pts)

    def locate(self, x, cells_guess=None):
        """Local cell containing each point (walk from cells_guess, then tree search), or -1."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = len(x)
        cells = np.full(n, -1, np.int32) if cells_guess is None else \
            np.array(cells_guess, dtype=np.int32, copy=True)
        found = kernels.walk(self.cg.Ab, self.cg.neighbour, x, cells, self.tol, self.max_steps)
        rest = np.flatnonzero(~found)
        if rest.size:
            cells[rest] = self.search(x[rest])
        return cells

    def track(self, x0, x1, cells0):
        """Follow the segments x0 -> x1 (x0 in cells0) through the cells; see TrackResult."""
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        x1 = np.ascontiguousarray(x1, dtype=np.float64)
        return self.track_result(x0, x1, *self.track_status(x0, x1, cells0))

    def track_status(self, x0, x1, cells0):
        """(status, cell, t, facet) of the segments x0 -> x1: status ARRIVED, HIT, PARTITION or
        LOST; cell the cell reached (ARRIVED) or left last; t the fraction travelled (1 where
        it arrived); facet the exit facet.

        The walk along each segment is fempic.fem.kernels.track; the bounding-box tree
        (dolfinx) takes the rare segments it cannot finish: a start point the walk from cells0
        does not find (searched, then tracked again), and an end point not reached within
        max_track_steps crossings or after circling a vertex (searched directly)."""
        cg, tol = self.cg, self.tol
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        x1 = np.ascontiguousarray(x1, dtype=np.float64)
        cells0 = np.ascontiguousarray(cells0, dtype=np.int32)
        status, cell, t, facet = kernels.track(cg.Ab, cg.neighbour, cg.nbr_rank, x0, x1,
                                               cells0, tol, self.max_track_steps, 32)
        redo = np.flatnonzero(status == kernels.NEED_SEARCH)
        if redo.size:                         # start point not where its cell said: search it
            c0 = self.search(x0[redo])
            ok = c0 >= 0
            status[redo[~ok]] = LOST
            cell[redo[~ok]] = -1
            i = redo[ok]
            if i.size:
                st2, c2, t2, f2 = kernels.track(cg.Ab, cg.neighbour, cg.nbr_rank, x0[i], x1[i],
                                                c0[ok], tol, self.max_track_steps, 32)
                st2[st2 == kernels.NEED_SEARCH] = LOST
                status[i], cell[i], t[i], facet[i] = st2, c2, t2, f2
        act = np.flatnonzero(status < 0)
        if act.size:                          # not followed to the end: search x1 directly
            found = self.search(x1[act])
            cell[act] = found
            status[act] = np.where(found >= 0, ARRIVED, LOST)
        t[status == ARRIVED] = 1.0
        return status, cell, t, facet

    def track_result(self, x0, x1, status, cell, t, facet):
        """The TrackResult of segments whose track_status is given (a subset may be passed:
        the rows of x0, x1 and the status arrays agree)."""
        cg = self.cg
        n, g = x0.shape
        arr = status == ARRIVED
        last = cell.copy()
        cell = np.where(arr, cell, -1).astype(np.int32)
        ended = np.flatnonzero((status == HIT) | (status == PARTITION))
        x_hit = x1.copy()
        x_hit[ended] = x0[ended] + t[ended, None] * (x1[ended] - x0[ended])
        ci, fi = last[ended], facet[ended].astype(np.int64)
        tag, normal = np.zeros(n, np.int32), np.zeros((n, g))
        nbr_rank, nbr_gid = np.full(n, -1, np.int32), np.full(n, -1, np.int64)
        for out, per_facet in ((tag, cg.facet_tag), (normal, cg.normal),
                               (nbr_rank, cg.nbr_rank), (nbr_gid, cg.nbr_gid)):
            out[ended] = per_facet[ci, fi]
        return TrackResult(status=status, cell=cell, last_cell=last, t=t, x_hit=x_hit, tag=tag,
                           normal=normal, facet=facet, nbr_rank=nbr_rank, nbr_gid=nbr_gid)
