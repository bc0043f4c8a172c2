"""Parcel state: a structure of numpy arrays.

A computational parcel stands for `n` real spheres of diameter `d` and true density `rho`
(rho_p), all at the parcel's position `x` with velocity `v` (the MP-PIC / CPFD parcel of the
paper's eq. 3-4).  Its solid volume is V_p = n pi d^3 / 6 and its mass m_p = rho V_p.

Fields (N parcels, gdim = geometric dimension):
    x (N, gdim), v (N, gdim) [m, m/s], d (N,) [m], rho (N,) [kg/m^3], n (N,) [-],
    cell (N,) int32 local cell index (-1: unknown), id (N,) int64 globally unique,
    extra: dict name -> float64 array (N,) or (N, k) of optional per-parcel quantities.

Ids are unique across MPI ranks without communication: rank r hands out r, r + P, r + 2P, ...
(P ranks); migrated parcels keep their id.  `pack`/`unpack` turn parcels into one float64
buffer (one row per parcel) for MPI; ids travel as float64, exact below 2**53.
"""
from __future__ import annotations

import numpy as np

_BASE = ("x", "v", "d", "rho", "n", "cell", "id")


class Parcels:
    """Structure of arrays holding the parcels of one MPI rank (see module docstring)."""

    def __init__(self, gdim, extra=None, comm=None):
        if gdim not in (2, 3):
            raise ValueError(f"Parcels: gdim={gdim!r}; allowed: 2 or 3")
        self.gdim = int(gdim)
        self._rank = 0 if comm is None else comm.rank
        self._stride = 1 if comm is None else comm.size
        self._ids = [0]              # next id counter, shared with empty_like() copies
        self.x = np.zeros((0, gdim))
        self.v = np.zeros((0, gdim))
        self.d = np.zeros(0)
        self.rho = np.zeros(0)
        self.n = np.zeros(0)
        self.cell = np.zeros(0, dtype=np.int32)
        self.id = np.zeros(0, dtype=np.int64)
        self.extra = {}
        for name, ncomp in (extra or {}).items():
            self.add_field(name, ncomp)

    # -- layout -------------------------------------------------------------------------------
    def add_field(self, name, ncomp=1):
        """Declare an optional per-parcel float array `name` with ncomp components (zeros)."""
        if name in _BASE or not isinstance(name, str):
            raise ValueError(f"Parcels.add_field: name={name!r} clashes with a base field {_BASE}")
        if int(ncomp) < 1:
            raise ValueError(f"Parcels.add_field: ncomp={ncomp!r}; allowed: an integer >= 1")
        shape = (len(self),) if ncomp == 1 else (len(self), int(ncomp))
        self.extra[name] = np.zeros(shape)

    def _ncomp(self, name):
        a = self.extra[name]
        return 1 if a.ndim == 1 else a.shape[1]

    def empty_like(self):
        """An empty Parcels with the same gdim and extra fields, sharing the id sequence (so
        parcels added to either never share an id)."""
        p = Parcels(self.gdim)
        p._rank, p._stride, p._ids = self._rank, self._stride, self._ids
        p.extra = {k: np.zeros((0,) + a.shape[1:]) for k, a in self.extra.items()}
        return p

    def __len__(self):
        return self.d.shape[0]

    # -- growth and shrinking -----------------------------------------------------------------
    def add(self, x, v, d, rho, n, cell=None, **extra):
        """Append parcels; d, rho, n may be scalars.  Returns the new parcels' ids."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if x.shape[1] != self.gdim:
            raise ValueError(f"Parcels.add: x has shape {x.shape}; expected (N, {self.gdim})")
        m = x.shape[0]
        v = np.broadcast_to(np.asarray(v, dtype=np.float64), (m, self.gdim))
        d, rho, n = (np.broadcast_to(np.asarray(a, dtype=np.float64), (m,)) for a in (d, rho, n))
        for key, a in (("d", d), ("rho", rho), ("n", n)):
            if m and not np.all(a > 0):
                raise ValueError(f"Parcels.add: {key} has values <= 0 (min {a.min()!r}); "
                                 "allowed: > 0")
        cell = np.full(m, -1, np.int32) if cell is None else np.asarray(cell, np.int32)
        ids = self._rank + self._stride * (self._ids[0] + np.arange(m, dtype=np.int64))
        self._ids[0] += m
        unknown = set(extra) - set(self.extra)
        if unknown:
            raise ValueError(f"Parcels.add: unknown extra fields {sorted(unknown)}; "
                             f"declared: {sorted(self.extra)}")
        self.x = np.concatenate([self.x, x])
        self.v = np.concatenate([self.v, v])
        self.d = np.concatenate([self.d, d])
        self.rho = np.concatenate([self.rho, rho])
        self.n = np.concatenate([self.n, n])
        self.cell = np.concatenate([self.cell, np.broadcast_to(cell, (m,))])
        self.id = np.concatenate([self.id, ids])
        for k, a in self.extra.items():
            val = extra.get(k, 0.0)
            self.extra[k] = np.concatenate([a, np.broadcast_to(np.asarray(val, float),
                                                               (m,) + a.shape[1:])])
        return ids

    def take(self, idx):
        """A new Parcels holding copies of the parcels idx (indices or boolean mask)."""
        p = self.empty_like()
        for k in _BASE:
            setattr(p, k, getattr(self, k)[idx].copy())
        p.extra = {k: a[idx].copy() for k, a in self.extra.items()}
        return p

    def remove(self, mask):
        """Remove the parcels where mask is True; return them (so callers can count them)."""
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != (len(self),):
            raise ValueError(f"Parcels.remove: mask must be a bool array of shape ({len(self)},),"
                             f" got {mask.dtype} {mask.shape}")
        gone = self.take(mask)
        if not len(gone):
            return gone
        keep = ~mask
        for k in _BASE:
            setattr(self, k, getattr(self, k)[keep])
        self.extra = {k: a[keep] for k, a in self.extra.items()}
        return gone

    def sort_by_cell(self):
        """Reorder the parcels by cell index (a stable sort), so that the per-parcel loops over
        cell data and nodal fields walk memory in order; returns the permutation applied."""
        order = np.argsort(self.cell, kind="stable")
        for k in _BASE:
            setattr(self, k, getattr(self, k)[order])
        self.extra = {k: a[order] for k, a in self.extra.items()}
        return order

    def extend(self, other):
        """Append the parcels of `other` (same gdim and extra fields), keeping their ids."""
        if other.gdim != self.gdim or set(other.extra) != set(self.extra):
            raise ValueError("Parcels.extend: layouts differ "
                             f"(gdim {other.gdim} vs {self.gdim}, extra {sorted(other.extra)} "
                             f"vs {sorted(self.extra)})")
        for k in _BASE:
            setattr(self, k, np.concatenate([getattr(self, k), getattr(other, k)]))
        for k in self.extra:
            self.extra[k] = np.concatenate([self.extra[k], other.extra[k]])

    # -- physical quantities -------------------------------------------------------------------
    def volume(self):
        """Solid volume per parcel, V_p = n pi d^3 / 6 [m^3]."""
        return (np.pi / 6.0) * self.d * self.d * self.d * self.n

    def mass(self):
        """Mass per parcel, m_p = rho_p V_p [kg]."""
        return self.rho * self.volume()

    # -- checkpoints ---------------------------------------------------------------------------
    def state(self) -> dict:
        """Every array of the parcels and the id counter (for a checkpoint)."""
        out = {f"parcels.{k}": getattr(self, k) for k in _BASE}
        out.update({f"parcels.extra.{k}": a for k, a in self.extra.items()})
        out["parcels.next_id"] = np.array(self._ids[0], dtype=np.int64)
        return out

    def load_state(self, state) -> None:
        """The parcels of a checkpoint (this rank's), replacing these."""
        for k in _BASE:
            setattr(self, k, np.array(state[f"parcels.{k}"]))
        self.extra = {k[len("parcels.extra."):]: np.array(a) for k, a in state.items()
                      if k.startswith("parcels.extra.")}
        self._ids[0] = int(state["parcels.next_id"])

    # -- MPI buffers ---------------------------------------------------------------------------
    @property
    def ncols(self):
        """Number of float64 columns of a packed parcel row."""
        return 2 * self.gdim + 4 + sum(self._ncomp(k) for k in self.extra)

    def pack(self, idx=None):
        """(M, ncols) float64 rows [x, v, d, rho, n, id, extra...] of the parcels idx (all)."""
        idx = slice(None) if idx is None else idx
        cols = [self.x[idx], self.v[idx], self.d[idx, None], self.rho[idx, None],
                self.n[idx, None], self.id[idx, None].astype(np.float64)]
        for k in sorted(self.extra):
            a = self.extra[k][idx]
            cols.append(a[:, None] if a.ndim == 1 else a)
        return np.ascontiguousarray(np.hstack(cols), dtype=np.float64)

    def unpack(self, buf):
        """Parcels (layout of self, cell = -1) from rows made by `pack`."""
        buf = np.asarray(buf, dtype=np.float64).reshape(-1, self.ncols)
        g = self.gdim
        p = self.empty_like()
        p.x, p.v = buf[:, :g].copy(), buf[:, g:2 * g].copy()
        p.d, p.rho, p.n = buf[:, 2 * g].copy(), buf[:, 2 * g + 1].copy(), buf[:, 2 * g + 2].copy()
        p.id = np.rint(buf[:, 2 * g + 3]).astype(np.int64)
        p.cell = np.full(buf.shape[0], -1, dtype=np.int32)
        j = 2 * g + 4
        for k in sorted(self.extra):
            nc = self._ncomp(k)
            p.extra[k] = buf[:, j].copy() if self.extra[k].ndim == 1 else buf[:, j:j + nc].copy()
            j += nc
        return p
