"""Parcel-wall interaction: restitution at walls and obstacle, exits, partition crossings.

Restitution (paper Table 3: r_n = 0.90, r_t = 0.99, the normal- and tangent-to-wall momentum
retention).  At a wall or obstacle facet with outward unit normal n, split the parcel velocity
v = v_n n + v_t (v_n = v . n); a parcel moving outward (v_n > 0) leaves with

    v' = -r_n v_n n + r_t v_t .

The displacement still to go after the hit point, s = (1 - t)(x1 - x0), is reflected the same
way, s' = -r_n s_n n + r_t s_t, and the parcel is tracked again from the hit point (moved a
hair towards the hit cell's centroid, so it starts strictly inside); a few rounds handle corners.

Exterior facets tagged with an `exit_tags` tag (inlet 2, outlet 3) let parcels out: they are
flagged `exited` with the tag and left at the exit point (the caller removes and counts them).
Any other exterior facet (wall_tags, untagged) reflects.  A segment that ends in a ghost cell,
or leaves this rank's cells through a facet shared with another rank, is flagged for migration
(`fempic.particles.migration.migrate` moves it and lets the receiving rank finish its path).  A parcel
still unresolved after `max_rounds` rounds (or lost by the tracker) is put back at its last
known inside position with its normal velocity reversed (v_n -> -v_n for its last wall, v -> -v
if it hit none): counted in `reverted`, it must be rare.  No parcel ends outside the domain.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fempic.fem.locate import ARRIVED, HIT, LOST, PARTITION
from fempic.models.wall_friction import SideWallFriction
from fempic.registry import Coefficient, Model, declare

WALLS = declare("walls", "particle-wall interaction: collisions (r_n, r_t) and the friction "
                "of the quasi-2D gap's front and back walls (mu_w)", default="restitution",
                context=("wall_tags", "exit_tags", "depth"))

NUDGE = 1e-8          # fraction of the way from a hit point to its cell's centroid


@dataclass
class WallResult:
    """Per-parcel outcome of a wall step (N parcels, the order of the Parcels given).

    exited, exit_tag: left through an exit facet, and its tag (0 otherwise).
    dest: -1 stays on this rank, r >= 0 send to rank r, -2 location unknown on this rank.  dest_gid: global index of the cell on
    rank r where the parcel is (resume False) or where its remaining path starts (resume True,
    from the point x_from on the shared facet).  n_hits: wall/obstacle reflections this step.
    reverted: parcels put back at their last inside position (count).
    """
    exited: np.ndarray
    exit_tag: np.ndarray
    dest: np.ndarray
    dest_gid: np.ndarray
    resume: np.ndarray
    x_from: np.ndarray
    n_hits: np.ndarray
    reverted: int = 0
    info: dict = field(default_factory=dict)

    @classmethod
    def empty(cls, n, gdim):
        return cls(exited=np.zeros(n, bool), exit_tag=np.zeros(n, np.int32),
                   dest=np.full(n, -1, np.int32), dest_gid=np.full(n, -1, np.int64),
                   resume=np.zeros(n, bool), x_from=np.zeros((n, gdim)),
                   n_hits=np.zeros(n, np.int32))

    def take(self, idx):
        """The per-parcel arrays of the parcels idx (reverted count set to 0)."""
        return WallResult(self.exited[idx], self.exit_tag[idx], self.dest[idx],
                          self.dest_gid[idx], self.resume[idx], self.x_from[idx],
                          self.n_hits[idx])

    def concat(self, other):
        """This result followed by other's parcels (counts added)."""
        cat = np.concatenate
        return WallResult(cat([self.exited, other.exited]), cat([self.exit_tag, other.exit_tag]),
                          cat([self.dest, other.dest]), cat([self.dest_gid, other.dest_gid]),
                          cat([self.resume, other.resume]), cat([self.x_from, other.x_from]),
                          cat([self.n_hits, other.n_hits]), self.reverted + other.reverted)


def reflect(u, normal, r_n, r_t):
    """u = u_n n + u_t  ->  -r_n u_n n + r_t u_t  (rows of u against unit normals)."""
    un = np.einsum("ij,ij->i", u, normal)[:, None]
    return -r_n * un * normal + r_t * (u - un * normal)


@WALLS.register("restitution")
class RestitutionWalls(Model):
    """Wall model with momentum retention r_n (normal), r_t (tangential); see module docstring.

    Context: wall_tags, exit_tags (the outlet model's particle_walls and particle_exits),
    depth (the quasi-2D gap, for the side-wall friction; None in 3D).  ``side_friction`` is
    the front/back-wall friction (fempic.models.wall_friction, eqs F1-F2) when walls.mu_w > 0,
    else None."""

    coefficients = (
        Coefficient("r_n", 0.90, "-", "normal-to-wall momentum retention (Table 3)", lo=0.0,
                    hi=1.0),
        Coefficient("r_t", 0.99, "-", "tangent-to-wall momentum retention (Table 3)", lo=0.0,
                    hi=1.0)) + SideWallFriction.coefficients

    def __init__(self, r_n=0.90, r_t=0.99, wall_tags=(4, 5), exit_tags=(2, 3), depth=None,
                 mu_w=0.0, janssen_k=1.0, wall_stress="tau_p", eps_contact=0.45,
                 column_bin=None, max_rounds=6):
        c = self.all_coefficients()
        r_n, r_t = c["r_n"].check("walls.r_n", r_n), c["r_t"].check("walls.r_t", r_t)
        if set(wall_tags) & set(exit_tags):
            raise ValueError(f"walls: wall_tags={tuple(wall_tags)} and exit_tags="
                             f"{tuple(exit_tags)} overlap; a facet is either wall or exit")
        self.r_n, self.r_t = float(r_n), float(r_t)
        self.wall_tags = tuple(int(t) for t in wall_tags)
        self.exit_tags = tuple(int(t) for t in exit_tags)
        self.max_rounds = int(max_rounds)
        self.side_friction = None
        if mu_w and janssen_k:
            self.side_friction = SideWallFriction(mu_w, depth, janssen_k, wall_stress,
                                                  eps_contact, column_bin)

    def apply(self, parcels, x_old, locator):
        """Move every parcel from x_old (inside, in parcels.cell) to parcels.x, with walls.

        Updates parcels.x, parcels.v, parcels.cell in place and returns a WallResult.
        """
        cg = locator.cg
        n, g = parcels.x.shape
        res = WallResult.empty(n, g)
        x_old = np.ascontiguousarray(x_old, dtype=np.float64)
        # round 0 for all: most parcels arrive in a cell, the rest (a few) go on below
        st0, cell0, t0, facet0 = locator.track_status(x_old, parcels.x, parcels.cell)
        ok = st0 == ARRIVED
        todo = np.flatnonzero(~ok)      # parcels still moving, and for each of them:
        X0 = x_old[todo]                             # segment start (inside, in cell C0)
        X1 = parcels.x[todo]                         # segment end
        C0 = parcels.cell[todo]
        LN = np.zeros((todo.size, g))                # outward normal of its last wall hit
        np.copyto(parcels.cell, cell0, where=ok)
        lost = []
        for rnd in range(self.max_rounds):
            if todo.size == 0:
                break
            if rnd == 0:
                tr = locator.track_result(X0, X1, st0[todo], cell0[todo], t0[todo],
                                          facet0[todo])
            else:
                tr = locator.track(X0, X1, C0)
            st = tr.status
            ok = st == ARRIVED
            parcels.x[todo[ok]], parcels.cell[todo[ok]] = X1[ok], tr.cell[ok]
            # segments that left the local cells through a facet shared with another rank
            part = st == PARTITION
            ip = todo[part]
            res.dest[ip], res.dest_gid[ip] = tr.nbr_rank[part], tr.nbr_gid[part]
            res.resume[ip], res.x_from[ip] = True, tr.x_hit[part]
            parcels.x[ip], parcels.cell[ip] = X1[part], -1
            hit = st == HIT
            exits = hit & np.isin(tr.tag, self.exit_tags)
            ie = todo[exits]
            res.exited[ie], res.exit_tag[ie] = True, tr.tag[exits]
            parcels.x[ie], parcels.cell[ie] = tr.x_hit[exits], tr.last_cell[exits]
            wall = hit & ~exits
            iw = todo[wall]
            nrm, c, xh = tr.normal[wall], tr.last_cell[wall], tr.x_hit[wall]
            xh = xh + NUDGE * (cg.centroid[c] - xh)
            rest = (1.0 - tr.t[wall])[:, None] * (X1[wall] - X0[wall])
            v = parcels.v[iw]
            vn = np.einsum("ij,ij->i", v, nrm)
            parcels.v[iw] = np.where((vn > 0)[:, None], reflect(v, nrm, self.r_n, self.r_t), v)
            res.n_hits[iw] += 1
            gone = st == LOST                        # the tracker could not follow
            lost.append((todo[gone], X0[gone], C0[gone], LN[gone]))
            todo, X0, C0, LN = iw, xh, c, nrm
            X1 = xh + reflect(rest, nrm, self.r_n, self.r_t)
        lost.append((todo, X0, C0, LN))
        back, X0, C0, LN = (np.concatenate(a) for a in zip(*lost))
        if back.size:
            res.reverted = self._revert(parcels, back, X0, C0, LN, locator)
            res.dest[back[parcels.cell[back] < 0]] = -2  # not even x0 is local: ask all ranks
        ghost = (res.dest < 0) & ~res.exited & (parcels.cell >= cg.n_owned)
        res.dest[ghost] = cg.cell_owner[parcels.cell[ghost]]
        res.dest_gid[ghost] = cg.cell_gid[parcels.cell[ghost]]
        res.info = {"wall_hits": int(res.n_hits.sum()), "exited": int(res.exited.sum()),
                    "to_migrate": int((res.dest >= 0).sum()), "reverted": res.reverted}
        return res

    def _revert(self, parcels, idx, x0, c, nrm, locator):
        """Put parcels idx back at their last inside points x0 (in cells c), v_n reversed."""
        c = c.copy()
        bad = ~locator.inside(x0, c)
        if bad.any():
            c[bad] = locator.locate(x0[bad], c[bad])
        v = parcels.v[idx]
        vn = np.maximum(np.einsum("ij,ij->i", v, nrm), 0.0)[:, None]
        hit_any = np.linalg.norm(nrm, axis=1) > 0
        parcels.v[idx] = np.where(hit_any[:, None], v - 2.0 * vn * nrm, -v)
        parcels.x[idx] = x0
        parcels.cell[idx] = c
        return int(idx.size)

