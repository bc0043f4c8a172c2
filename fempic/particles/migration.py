"""Moving parcels between MPI ranks after a push.

Each rank owns the parcels in its owned cells.  After the wall step (`fempic.particles.walls`) a parcel
may (a) end in a ghost cell: it goes to that cell's owner, which knows the cell by its global
index; (b) have left this rank's cells through a facet shared with another rank: it goes to that
rank with the point x_from where it crossed and the global index of the cell across, and the
receiver finishes its path (walls, exits, further crossings) with the same wall model; (c) have
no known location here (dest == -2, e.g. injected parcels): the few such parcels are gathered on
every rank, each rank searches them in its owned cells, and the lowest rank that finds one takes
it.  So every parcel ends on exactly one rank, in one of its owned cells; none is duplicated;
one found by no rank is handed back in `MigrationResult.unclaimed` (the caller counts it lost).
Buffers are the float64 rows of `Parcels.pack`, exchanged with the neighbours only (an MPI
distributed-graph communicator over the ranks whose cells touch this rank's: `neighbours`), or
over the whole communicator in a round that has a parcel for another rank; the few parcels of
unknown location are shared with allgather.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from fempic.fem.locate import Locator
from fempic.particles.walls import WallResult


@dataclass
class MigrationResult:
    """exited, exit_tag: per parcel of the rank's new parcel set (for the caller to remove);
    sent, received: parcels moved by alltoallv; claimed: unknown-location parcels this rank
    took; unclaimed: Parcels nobody could locate (removed); reverted: wall reverts (this step,
    both ranks' shares); rounds: alltoallv rounds; resumed: received parcels whose path this
    rank finished."""
    exited: np.ndarray
    exit_tag: np.ndarray
    sent: int
    received: int
    claimed: int
    unclaimed: object
    reverted: int
    rounds: int
    resumed: int = 0


def migration_flags(parcels, cg):
    """WallResult for parcels whose cell alone decides: ghost -> its owner, -1 -> unknown."""
    res = WallResult.empty(len(parcels), parcels.gdim)
    ghost = parcels.cell >= cg.n_owned
    res.dest[ghost] = cg.cell_owner[parcels.cell[ghost]]
    res.dest_gid[ghost] = cg.cell_gid[parcels.cell[ghost]]
    res.dest[parcels.cell < 0] = -2
    return res


def neighbours(cg, comm):
    """The ranks this rank's cells touch (across a partition facet, or as ghost cells), made
    symmetric, and the MPI distributed-graph communicator over them: a parcel that leaves a
    rank's cells enters a neighbour's, so the migration exchanges with these ranks only.
    Computed once per CellGeometry and communicator (collective)."""
    cached = getattr(cg, "_neighbourhood", None)
    if cached is not None and cached[0] is comm:
        return cached[1], cached[2]
    near = np.zeros(comm.size, np.int32)
    near[cg.nbr_rank[cg.nbr_rank >= 0]] = 1
    near[cg.cell_owner[cg.n_owned:]] = 1
    near[comm.rank] = 0
    near = np.maximum(near, np.asarray(comm.alltoall(near.tolist()), np.int32))
    ranks = np.flatnonzero(near).astype(np.int32)
    graph = comm.Create_dist_graph_adjacent(ranks.tolist(), ranks.tolist(), reorder=False)
    cg._neighbourhood = (comm, ranks, graph)
    return ranks, graph


def _exchange(comm, rows, dest, graph=None, ranks=None):
    """Float64 rows to ranks dest; returns the received rows.  With graph (the neighbourhood
    communicator over `ranks`, every dest among them): neighbour all-to-all, messages to
    and from the neighbours only; otherwise alltoallv over comm."""
    ncol = rows.shape[1]
    order = np.argsort(dest, kind="stable")
    rows = np.ascontiguousarray(rows[order])
    if graph is not None:
        scount = np.bincount(np.searchsorted(ranks, dest), minlength=len(ranks)).astype(np.int64)
        rcount = np.asarray(graph.neighbor_alltoall(scount.tolist()), dtype=np.int64)
        exchange = graph.Neighbor_alltoallv
    else:
        scount = np.bincount(dest, minlength=comm.size).astype(np.int64)
        rcount = np.asarray(comm.alltoall(scount.tolist()), dtype=np.int64)
        exchange = comm.Alltoallv
    sdispl = np.concatenate([[0], np.cumsum(scount)[:-1]]).astype(np.int64) * ncol
    rdispl = np.concatenate([[0], np.cumsum(rcount)[:-1]]).astype(np.int64) * ncol
    recv = np.empty((int(rcount.sum()), ncol))
    exchange([rows, scount * ncol, sdispl, MPI.DOUBLE], [recv, rcount * ncol, rdispl, MPI.DOUBLE])
    return recv


def migrate(parcels, flags, cg, comm=None, walls=None, locator=None, max_rounds=None):
    """Send flagged parcels to their ranks (see module docstring); parcels change in place.

    flags: the WallResult of the step (or `migration_flags(parcels, cg)`).  walls: the wall
    model used to finish paths that crossed into another rank (None: such parcels are only
    located at their end point, ignoring walls beyond the crossing).
    """
    comm = cg.comm if comm is None else comm
    locator = Locator(cg) if locator is None else locator
    if len(flags.dest) != len(parcels):
        raise ValueError(f"migrate: {len(flags.dest)} flags for {len(parcels)} parcels")
    res = flags.take(slice(None))
    g, nc = parcels.gdim, parcels.ncols
    sent = received = reverted = resumed = 0
    rounds = 0
    max_rounds = 2 * comm.size + 4 if max_rounds is None else max_rounds
    ranks, graph = neighbours(cg, comm) if comm.size > 1 else (None, None)
    while comm.size > 1:
        send = (res.dest >= 0) & ~res.exited
        # parcels to send, and those to a rank that is not a neighbour (then this round
        # exchanges over the whole communicator)
        far = send & ~np.isin(res.dest, ranks)
        counts = np.array([send.sum(), far.sum()], dtype=np.int64)
        comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.SUM)
        if counts[0] == 0:
            break
        if rounds == max_rounds:
            raise RuntimeError(f"migrate: parcels still moving after {max_rounds} rounds")
        rounds += 1
        idx = np.flatnonzero(send)
        rows = np.hstack([parcels.pack(idx), res.dest_gid[idx, None].astype(np.float64),
                          res.resume[idx, None].astype(np.float64), res.x_from[idx]])
        recv = _exchange(comm, rows, res.dest[idx], *((graph, ranks) if counts[1] == 0
                                                      else (None, None)))
        parcels.remove(send)
        res = res.take(~send)
        sent += idx.size
        received += len(recv)
        new = parcels.unpack(recv[:, :nc])
        new.cell = cg.local_cell(np.rint(recv[:, nc]).astype(np.int64))
        if np.any(new.cell < 0) or np.any(new.cell >= cg.n_owned):
            raise RuntimeError("migrate: received a parcel for a cell this rank does not own")
        resume = recv[:, nc + 1] > 0.5
        done, todo = new.take(~resume), new.take(resume)
        resumed += len(todo)
        if walls is not None:
            wr = walls.apply(todo, recv[resume, nc + 2:nc + 2 + g], locator)
            reverted += wr.reverted
        else:
            todo.cell = locator.locate(todo.x, todo.cell)
            wr = migration_flags(todo, cg)
        parcels.extend(done)
        parcels.extend(todo)
        res = res.concat(WallResult.empty(len(done), g)).concat(wr)
    unclaimed = parcels.empty_like()
    claimed = 0
    unknown = (res.dest == -2) & ~res.exited
    if comm.allreduce(int(unknown.sum()), op=MPI.SUM) > 0:
        rows = parcels.pack(np.flatnonzero(unknown))
        parts = comm.allgather(rows)
        mine_gone = parcels.remove(unknown)
        res = res.take(~unknown)
        cand = parcels.unpack(np.concatenate(parts) if parts else rows)
        c = locator.locate(cand.x, None)
        owned = (c >= 0) & (c < cg.n_owned)
        claim = np.where(owned, comm.rank, comm.size).astype(np.int32)
        best = np.empty_like(claim)
        comm.Allreduce(claim, best, op=MPI.MIN)
        take = best == comm.rank
        cand.cell = c
        got = cand.take(take)
        claimed = len(got)
        parcels.extend(got)
        res = res.concat(WallResult.empty(claimed, g))
        start = sum(len(p) for p in parts[:comm.rank])
        nobody = best[start:start + len(rows)] == comm.size
        unclaimed = mine_gone.take(nobody)
    return MigrationResult(exited=res.exited, exit_tag=res.exit_tag, sent=sent,
                           received=received, claimed=claimed, unclaimed=unclaimed,
                           reverted=flags.reverted + reverted, rounds=rounds, resumed=resumed)
