"""The silo feed (fempic.particles.feed.SiloFeed): it tops up the feed band to eps_feed and
never pushes material into a band that is full.

References: volume bookkeeping of the band (what is fed = eps_feed V_band - the volume present,
to within one parcel per column, the fractional carry), and the Poisson scatter of the
columns' counts, which a full band must not mistake for room: with a parcel per bead (the DEM
channel's 2 mm beads in 4 mm x 40 mm x 6 mm columns, ~130 beads each) a column's count
scatters by ~9 %, more than a band at eps_cp = 0.60 lies above eps_feed = 0.55.
"""
import math

import numpy as np
from mpi4py import MPI

from fempic.particles.feed import SiloFeed

W, Y0, Y1, DEPTH = 0.08, 0.20, 0.24, 0.006
D = 0.002
V_P = math.pi / 6 * D ** 3          # a parcel is a bead


def _feed(eps_feed=0.55):
    return SiloFeed((-W / 2, W / 2), (Y0, Y1), DEPTH, eps_feed, V_P, 0.004, 2,
                    np.random.default_rng(0))


def _band(eps, rng, y_top=Y1):
    """Parcels scattered uniformly (Poisson) over the band up to y_top at mean fraction eps."""
    n = rng.poisson(eps * W * (y_top - Y0) * DEPTH / V_P)
    x = np.column_stack([rng.uniform(-W / 2, W / 2, n), rng.uniform(Y0, y_top, n)])
    return x, np.zeros_like(x), np.full(n, V_P)


def test_a_full_band_is_not_fed_whatever_its_columns_scatter():
    rng = np.random.default_rng(1)
    feed = _feed()
    fed = 0
    for _ in range(50):                   # 50 steps, a new Poisson draw each
        x, v, vol = _band(0.60, rng)
        xs, _ = feed.inject(x, v, vol, MPI.COMM_SELF, budget=10 ** 6)
        fed += len(xs)
    assert fed == 0


def test_a_band_with_room_is_topped_up_to_eps_feed():
    rng = np.random.default_rng(2)
    feed = _feed()
    # the bed has descended: the band holds eps_cp material up to 10 mm below the inlet,
    # room for (0.55 - 0.60 x 30 / 40) of the band's volume
    x, v, vol = _band(0.60, rng, y_top=Y1 - 0.010)
    room = 0.55 * W * (Y1 - Y0) * DEPTH - vol.sum()
    xs, _ = feed.inject(x, v, vol, MPI.COMM_SELF, budget=10 ** 6)
    # what is fed is the room, to within one parcel per column (the carried fractions)
    assert abs(len(xs) * V_P - room) <= feed.ncol * V_P
    # laid in the band, under the inlet
    assert np.all((xs[:, 1] > Y0) & (xs[:, 1] < Y1))
    # and never more than the budget (the parcels that have left)
    feed2 = _feed()
    xs2, _ = feed2.inject(x, v, vol, MPI.COMM_SELF, budget=7)
    assert len(xs2) <= 7
