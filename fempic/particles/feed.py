"""The silo: keeps the feed section on top of the channel full.

The rig's silo sits on the channel and keeps it full.  fempic's feed section is the band
y in [height, height + feed_height] of the channel's width.  Each step the band is divided into
lateral columns (of about one element width); the particle volume present in the band is
compared with the volume a bed at `eps_feed` would hold, and the band's missing volume is laid
on top of the columns that lack material, in proportion to their lack, as new parcels (a layer
at `eps_feed`, as the silo's material descends), moving with the column's mean parcel
velocity.  So the feed supplies what leaves below; the discharge is set by the outlet, not by
the feed.  The silo only replaces what has left: the parcels fed never outnumber the parcels
discharged (a compacting bed is not topped up).  And it never pushes: a band that holds
`eps_feed` on average is not fed, however its columns' counts scatter (topping up each
column's own deficit would rectify that scatter and feed a full band, and the packing would
then press the bed down from the inlet: on the DEM channel, a parcel per bead with
front/back-wall friction, at 50-100 kPa, 30 times the bed's weight; tests/test_feed.py).

Every injected parcel is reported back (count and mass) for the mass balance.
"""
from __future__ import annotations

import numpy as np


def _rng_state(rng) -> np.ndarray:
    """A numpy Generator's state as an array of bytes (JSON of its bit generator's state)."""
    import json
    return np.frombuffer(json.dumps(rng.bit_generator.state).encode(), dtype=np.uint8)


def _set_rng_state(rng, data) -> None:
    import json
    rng.bit_generator.state = json.loads(bytes(np.asarray(data, dtype=np.uint8)).decode())


class SiloFeed:
    """Top up the feed band to eps_feed, column by column (vectorised over columns and parcels).

    Parameters
    ----------
    x_range : (x_min, x_max) of the feed band (the channel walls), m
    y_range : (y_bottom, y_top) of the feed band, m; y_top is the inlet
    depth : quasi-2D gap (2D), or the channel depth (3D: parcels spread over z in [0, depth])
    eps_feed : target particle volume fraction of the band
    parcel_volume : particle volume of one parcel (pi/6 d^3 n), m^3
    column_width : lateral width of one column, m
    gdim : 2 or 3
    """

    def __init__(self, x_range, y_range, depth, eps_feed, parcel_volume, column_width, gdim, rng):
        self.x0, self.x1 = map(float, x_range)
        self.y0, self.y1 = map(float, y_range)
        self.depth = float(depth)
        self.eps_feed = float(eps_feed)
        self.v_parcel = float(parcel_volume)
        self.ncol = max(1, int(round((self.x1 - self.x0) / column_width)))
        self.dx = (self.x1 - self.x0) / self.ncol
        self.gdim = gdim
        self.rng = rng
        # volume of one column of the band
        self.col_volume = self.dx * (self.y1 - self.y0) * self.depth
        # fractional parcels carried between steps so that the feed is exact on average
        self._carry = np.zeros(self.ncol)

    def state(self) -> dict:
        return {"feed.carry": self._carry, "feed.rng": _rng_state(self.rng)}

    def load_state(self, state) -> None:
        self._carry = np.array(state["feed.carry"])
        _set_rng_state(self.rng, state["feed.rng"])

    def columns(self, x):
        j = np.floor((x[:, 0] - self.x0) / self.dx).astype(np.int64)
        return np.clip(j, 0, self.ncol - 1)

    def deficit(self, x, v, vol, comm):
        """Missing parcels per column and the columns' mean velocities (global over ranks)."""
        inband = (x[:, 1] >= self.y0) & (x[:, 1] <= self.y1)
        j = self.columns(x[inband])
        local = np.zeros((2 + self.gdim, self.ncol))
        local[0] = np.bincount(j, weights=vol[inband], minlength=self.ncol)
        local[1] = np.bincount(j, minlength=self.ncol)
        for k in range(self.gdim):
            local[2 + k] = np.bincount(j, weights=v[inband, k], minlength=self.ncol)
        total = np.empty_like(local)
        comm.Allreduce(local, total)
        missing = (self.eps_feed * self.col_volume - total[0]) / self.v_parcel
        count = np.maximum(total[1], 1.0)
        vmean = (total[2:] / count).T
        vmean[total[1] == 0] = 0.0
        return missing, vmean

    def pull_inside(self, x, fraction):
        """Points moved the fraction of their distance towards the band's centre (for a fed
        parcel that lies within round-off of a wall or of the inlet)."""
        centre = np.zeros(self.gdim)
        centre[0], centre[1] = 0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1)
        if self.gdim == 3:
            centre[2] = 0.5 * self.depth
        return x + fraction * (centre - x)

    def inject(self, x, v, vol, comm, budget=None, generate=True):
        """Positions and velocities of the parcels to add, the same on every rank that
        generates them (every rank computes the same deficit, carry and random draws; a rank
        whose cells do not reach the band passes generate=False and gets none, and its
        generator is not advanced); all ranks of comm call this (the deficit is a reduction).

        budget: at most this many parcels in all (the silo replaces what was discharged; it
        does not push material into a bed that only compacts)."""
        missing, vmean = self.deficit(x, v, vol, comm)
        # the band's deficit as a whole: the columns' counts scatter by their Poisson noise
        # (a parcel per bead: +-9 % in a column of ~130), and topping up each column's own
        # deficit would rectify that noise, feeding a band that is full on average; the
        # band's deficit goes to the columns that lack material, in proportion to their lack
        short = np.maximum(missing, 0.0)
        total, lack = float(missing.sum()), float(short.sum())
        missing = short * (max(total, 0.0) / lack) if lack > 0.0 else np.zeros_like(missing)
        want = np.maximum(missing + self._carry, 0.0)
        n = np.floor(want).astype(np.int64)
        if budget is not None and n.sum() > budget:
            n = np.floor(n * (max(budget, 0) / n.sum())).astype(np.int64)
        self._carry = np.where(missing + self._carry > 0, want - n, 0.0)
        if not generate or n.sum() == 0:
            return np.zeros((0, self.gdim)), np.zeros((0, self.gdim))
        col = np.repeat(np.arange(self.ncol), n)
        # the new layer's thickness at eps_feed, laid under the inlet
        thickness = n * self.v_parcel / (self.eps_feed * self.dx * self.depth)
        thickness = np.minimum(thickness, self.y1 - self.y0)
        m = col.size
        xn = np.empty((m, self.gdim))
        xn[:, 0] = self.x0 + (col + self.rng.random(m)) * self.dx
        xn[:, 1] = self.y1 - self.rng.random(m) * thickness[col]
        if self.gdim == 3:
            xn[:, 2] = self.rng.random(m) * self.depth
        # keep strictly inside the band (not on the inlet or the walls)
        eps = 1e-9 * (self.x1 - self.x0)
        xn[:, 0] = np.clip(xn[:, 0], self.x0 + eps, self.x1 - eps)
        xn[:, 1] = np.clip(xn[:, 1], self.y0, self.y1 - eps)
        if self.gdim == 3:
            xn[:, 2] = np.clip(xn[:, 2], eps, self.depth - eps)
        vn = vmean[col]
        return xn, vn
