"""The initial bed: a jittered lattice at eps_init, made by each rank in its own part of the mesh.

The lattice is global: spacing s = sqrt(V_p / (eps_init depth)) in 2D (V_p the parcel's
particle volume, the gap spread over `depth`), s = (V_p / eps_init)^(1/3) in 3D, over the
channel's span, centred in it.  Lattice point k (its flat index in C order) sits at its node
plus a jitter of up to +-0.1 s per axis (a lattice keeps Poisson noise from over-packing cells
at the start, as MPPICFoam also needed; the jitter breaks its symmetry).  The jitter is a hash
of (seed, k, axis) (splitmix64), not a draw from a stream, so any rank can make any subset of
the points and each point is the same whichever rank makes it: a rank makes only the points
inside the bounding box of its own cells, and the bed is the same parcel set on any number
of ranks.
"""
from __future__ import annotations

import numpy as np

__all__ = ["Lattice", "unit_hash"]

_M1, _M2, _GOLDEN = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB),
                     np.uint64(0x9E3779B97F4A7C15))


def unit_hash(seed, keys):
    """Uniform numbers in [0, 1), one per integer key (splitmix64 of seed and key: the same
    key always gives the same number; neighbouring keys give independent ones)."""
    z = np.asarray(keys, dtype=np.uint64) * _GOLDEN + np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)
    z = z + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


class Lattice:
    """The jittered lattice over `span` [(lo, hi) per axis] with spacing s (module docstring)."""

    JITTER = 0.2          # full width of the jitter, in lattice spacings

    def __init__(self, span, s, seed):
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"Lattice: spacing s = {s!r}; allowed: a positive length in m")
        self.span = [(float(lo), float(hi)) for lo, hi in span]
        self.s = float(s)
        self.seed = int(seed)
        self.shape = tuple(int((hi - lo) / s) for lo, hi in self.span)
        # first node of each axis, the nodes centred in the span
        self.origin = np.array([lo + 0.5 * s + 0.5 * ((hi - lo) - s * n)
                                for (lo, hi), n in zip(self.span, self.shape)])

    @property
    def size(self):
        return int(np.prod(self.shape))

    def points(self, box=None):
        """(flat indices, jittered positions) of the lattice points that can lie in `box`
        [(lo, hi) per axis] (all points if None): every point inside the box is returned, and
        some just outside it."""
        ranges = []
        for a, n in enumerate(self.shape):
            if box is None:
                ranges.append(np.arange(n))
                continue
            lo, hi = box[a]
            reach = 0.5 * self.JITTER * self.s
            i0 = int(np.floor((lo - reach - self.origin[a]) / self.s))
            i1 = int(np.ceil((hi + reach - self.origin[a]) / self.s))
            ranges.append(np.arange(max(i0, 0), min(i1, n - 1) + 1))
        grid = np.meshgrid(*ranges, indexing="ij")
        idx = np.stack([g.ravel() for g in grid], axis=1).astype(np.int64)
        flat = np.ravel_multi_index(tuple(idx.T), self.shape) if idx.size else \
            np.zeros(0, np.int64)
        g = len(self.shape)
        keys = flat[:, None] * g + np.arange(g)[None, :]
        jitter = (unit_hash(self.seed, keys.ravel()).reshape(-1, g) - 0.5) * self.JITTER * self.s
        return flat.astype(np.int64), self.origin + idx * self.s + jitter
