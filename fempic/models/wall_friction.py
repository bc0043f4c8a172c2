r"""Side-wall friction: Coulomb friction of the particles against the front and back walls of
the quasi-2D channel (effect name ``side_wall_friction``, case key ``walls.mu_w``).

The rig is a 160 mm x 15 mm channel between glass walls; fempic's 2D model averages over the
gap D (``geometry.depth``), so the front and back walls are not in the mesh.  The particle
normal stress presses the beads against them with sigma_zz = K tau_p (K = ``walls.janssen_k``,
1 by default because the MP-PIC stress of eq. 9 is isotropic), and each wall resists sliding
with the Coulomb shear stress mu_w sigma_zz.  Averaged over the gap, two walls give a force
per unit mixture volume

    f_w = -(2 mu_w K tau_p / D) v_p / |v_p|,

i.e. per unit particle mass (divide by eps_p rho_p) a deceleration of magnitude

    a_w = 2 mu_w K tau_p / (D eps_p rho_p)                                       (F1)

against the parcel's in-plane velocity.  This is Janssen's wall friction, the reason a bed in a
narrow silo does not press on the bottom with its whole weight: where it acts alone, tau_p
saturates at rho_p eps_p g D / (2 mu_w K) at depth (``janssen_stress``).

tau_p here is eq. 9's stress, a function of eps_p alone, not the load the bed carries.  A bed
packed so densely that tau_p(eps_p) exceeds that saturated stress is pressed on the walls hard
enough to carry its own weight with nothing above it: the walls hold it, however little rests
on it (``locking_fraction``: eps_lock, where tau_p(eps) = rho_p eps g D / (2 mu_w K)).  Real beads
press on the walls only as hard as the load they carry, so a stress law whose eps_lock lies
below the packing the bed has (a fed band at eps_feed) makes a column that hangs on the walls
and gives way in turns; the run reports it (``lock_check``).

``walls.wall_stress = "column"`` presses on the walls with no more than the load each column
carries: tau_w = min(tau_p, sigma_J), sigma_J the Janssen stress of the material above the
parcel in its column (``ColumnLoad``), integrated down from the top over bins of the column,
each of uniform eps_p (exact for (J1) within a bin),

    d(sigma_J)/d(depth) = rho_p eps_p g - 2 mu_w K sigma_J / D,                     (J1)
    sigma_J(bottom of bin) = sigma_J(top) e^{-h / lambda} + rho_p eps_p g lambda (1 - e^{-h / lambda}),
    lambda = D / (2 mu_w K),

restarted at 0 under the obstacle (it carries what rests on it).  With it the walls' friction
per unit volume, 2 mu_w K tau_w / D <= rho_p eps_p g - d(sigma_J)/d(depth), never exceeds the
weight of the bed it acts on: nothing locks.  "tau_p" (the default) is (F1) as above.

(J1) is a column's balance only where the column is supported: its vertical stress at the
bottom of a dense band is the reaction of what the band rests on.  A band over a void (or
over material too loose to have a contact network) has a free bottom, where that stress is 0,
and no distribution of sigma >= 0 then lets the walls hold it: it falls, and while it falls
nothing compresses it against the walls.  So a bin is *dense* where its eps_p (the mean of
the bin and its two vertical neighbours, to keep one bin's sampling noise from cutting a
column) is at least ``walls.eps_contact``, and *supported* where its contact network
reaches a support: where it belongs to a cluster of dense bins (bins sharing a face) that
holds a bin on the bottom of the channel or right above the obstacle.  The network carries
its load round a loose bin and over a gap it spans (an arch over the orifice, the bed beside
a void); a cluster that reaches no support has a free bottom:

    sigma_J = (J1) integrated down each column, restarted at 0 below the obstacle and at the
              top of a cluster, where the bin is supported;   0 elsewhere.          (J2)

A loose bin between two bins of one cluster passes the load on (the network goes round it);
a cluster under a loose layer that separates it from another starts from 0.

Without (J2) a band with a free bottom still gets a Janssen load from its top, and its walls
slow it (it falls at ~g lambda / H rather than g), which a band that rests on nothing is not.

Coulomb friction is rate independent and can hold a parcel still.  It is integrated over the
step exactly for a_w frozen (dv/dt = -a_w v / |v|), together with the implicit drag factor
1 / (1 + D_p dt) that the packing correction also carries (fempic.models.stress):

    v' = v (1 - s / |v|)   if |v| > s,      v' = 0 otherwise (the parcel sticks),
    s  = a_w dt / (1 + D_p dt).                                                  (F2)

The time loop applies (F2) to the predicted velocity, before the parcels move, with tau_p the
granular pressure phi of the previous step's implicit packing solve interpolated to the
parcels (the HC stress of the parcel's eps_p on the first step).  Off (mu_w = 0) it is not
evaluated at all.  It models the quasi-2D gap, so it is an error in 3D, where the front and
back walls are in the mesh.
"""
from __future__ import annotations

import math

import numpy as np
from mpi4py import MPI

from fempic.registry import Coefficient

__all__ = ["ColumnLoad", "SideWallFriction", "janssen_stress", "locking_fraction",
           "lock_check"]


class SideWallFriction:
    """Coulomb friction against the two walls of a quasi-2D gap of depth D (eqs F1, F2).

    Its coefficients are keys of the case's ``[walls]`` section (the wall model,
    fempic.particles.walls, declares them and builds this)."""

    coefficients = (
        Coefficient("mu_w", 0.0, "-", "Coulomb friction coefficient of the particles against "
                    "the front/back walls of the quasi-2D channel (side_wall_friction, eq. F1); "
                    "0 = off", lo=0.0),
        Coefficient("janssen_k", 1.0, "-", "ratio of the wall-normal stress on the front/back "
                    "walls to tau_p (1: eq 9's stress is isotropic)", lo=0.0),
        Coefficient("wall_stress", "tau_p", "-", "what presses the beads on the front/back "
                    "walls: tau_p (eq. 9's stress, F1) or column (no more than the Janssen "
                    "load of the material above in the parcel's column, J1)", kind="str",
                    choices=("tau_p", "column")),
        Coefficient("eps_contact", 0.45, "-", "with wall_stress = column: the volume fraction "
                    "below which a column's bin has no contact network, carries no load and "
                    "supports nothing above it (J2); below the loosest flowing bed of beads "
                    "(~0.5-0.55) by a margin for the bins' sampling noise", lo=0.0, hi=1.0,
                    hi_open=True),
        Coefficient("column_bin", None, "m", "with wall_stress = column: the width and height "
                    "of the column balance's bins (J1-J2), a length of the bed, not of the "
                    "mesh (a few bead diameters); omitted: mesh.size", lo=0.0, lo_open=True))

    def __init__(self, mu_w, depth, janssen_k=1.0, wall_stress="tau_p", eps_contact=0.45,
                 column_bin=None):
        for key, val in (("walls.mu_w", mu_w), ("walls.janssen_k", janssen_k)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise ValueError(f"{key} = {val!r}; allowed: a number >= 0")
        if not (depth is not None and depth > 0):
            raise ValueError(f"side-wall friction needs the quasi-2D gap: geometry.depth = "
                             f"{depth!r}; allowed: > 0 (m), on a 2D mesh")
        if wall_stress not in ("tau_p", "column"):
            raise ValueError(f"walls.wall_stress = {wall_stress!r}; allowed: tau_p, column")
        self.mu_w, self.depth, self.janssen_k = float(mu_w), float(depth), float(janssen_k)
        if not (isinstance(eps_contact, (int, float)) and 0.0 <= eps_contact < 1.0):
            raise ValueError(f"walls.eps_contact = {eps_contact!r}; allowed: 0 <= value < 1")
        self.wall_stress, self.eps_contact = wall_stress, float(eps_contact)
        declared = {c.name: c for c in self.coefficients}["column_bin"]
        self.column_bin = (None if column_bin is None
                           else declared.check("walls.column_bin", column_bin))
        self.active = self.mu_w > 0 and self.janssen_k > 0

    def deceleration(self, tau_p, eps_p, rho_p):
        """a_w = 2 mu_w K tau_p / (D eps_p rho_p) per parcel (F1), m/s^2; tau_p < 0 gives 0."""
        eps = np.maximum(np.asarray(eps_p, float), 1e-8)
        return 2.0 * self.mu_w * self.janssen_k * np.maximum(tau_p, 0.0) / (
            self.depth * eps * rho_p)

    def apply(self, v, tau_p, eps_p, rho_p, D_p, dt):
        """The velocities after one step of wall friction (F2); v is (N, 2), not modified."""
        v = np.asarray(v, float)
        s = self.deceleration(tau_p, eps_p, rho_p) * dt / (1.0 + np.asarray(D_p) * dt)
        speed = np.linalg.norm(v, axis=1)
        keep = np.where(speed > s, 1.0 - s / np.maximum(speed, 1e-300), 0.0)
        return v * keep[:, None]


def janssen_stress(rho_p, eps_p, g, depth, mu_w, janssen_k=1.0):
    """The saturated stress of a resting column held by the two walls alone,
    tau_inf = rho_p eps_p g D / (2 mu_w K) (Pa): (F1) with a_w = g."""
    return rho_p * eps_p * g * depth / (2.0 * mu_w * janssen_k)


def locking_fraction(tau_p, rho_p, g, depth, mu_w, eps_max, janssen_k=1.0):
    """eps_lock: the volume fraction above which (F1) alone holds a bed at rest, with nothing
    resting on it: the root of tau_p(eps) = janssen_stress(rho_p, eps, g, D, mu_w, K) in
    (0, eps_max) (unique: tau_p / eps_p rises with eps_p for eq. 9).  tau_p: a callable
    eps -> Pa (fempic.models.stress's tau).  None when mu_w K = 0 (nothing locks) or when
    tau_p stays below the saturated stress up to eps_max."""
    from scipy.optimize import brentq
    if not mu_w * janssen_k > 0:
        return None
    f = lambda e: float(tau_p(np.array([e]))[0]) - janssen_stress(  # noqa: E731
        rho_p, e, g, depth, mu_w, janssen_k)
    lo, hi = 1e-6, eps_max * (1.0 - 1e-9)
    if f(hi) <= 0.0:
        return None
    return float(brentq(f, lo, hi, xtol=1e-12))


def lock_check(tau_p, rho_p, g, depth, mu_w, eps_max, eps_bed, janssen_k=1.0):
    """The sentence a run reports when a bed at eps_bed (the feed's eps_feed) would hang on
    the front/back walls by its own stress-law pressure (eps_bed >= eps_lock), else None."""
    e_lock = locking_fraction(tau_p, rho_p, g, depth, mu_w, eps_max, janssen_k)
    if e_lock is None or eps_bed < e_lock:
        return None
    t = float(tau_p(np.array([eps_bed]))[0])
    t_sat = janssen_stress(rho_p, eps_bed, g, depth, mu_w, janssen_k)
    return (f"walls.mu_w = {mu_w:g}: a bed at eps_p = {eps_bed:g} has tau_p = {t:.4g} Pa (eq. "
            f"9), above the {t_sat:.4g} Pa at which the front/back walls carry its weight "
            f"(eq. F1), so such a bed hangs on the walls with nothing resting on it (eps_lock "
            f"= {e_lock:.4g}): a fed column locks and gives way in turns.  A softer stress "
            "law (a smaller stress.p_s) keeps eps_lock above the bed's packing")


class ColumnLoad:
    """sigma_J (J1) per parcel: the Janssen stress of the material above it in its column.

    The channel x_range x y_range is cut into columns of width ~dx and bins of height ~dy;
    each step the parcels' solid volume is summed per bin over all ranks (one Allreduce of
    n_x n_y numbers), eps_p = volume / (dx dy D), and (J1) is integrated down every column
    from sigma = 0 at the top, restarted at 0 below a bin the obstacle touches (`solid`, a
    boolean (n_x, n_y) array, row 0 at the bottom) and at the top of each cluster of dense
    bins, and kept only in the supported bins (J2, `eps_contact`; 0 keeps every bin).  A
    parcel's sigma_J is the linear interpolation between its bin's top and bottom values."""

    def __init__(self, x_range, y_range, dx, dy, depth, mu_w, janssen_k, rho_p, g,
                 solid=None, comm=None, eps_contact=0.0):
        (self.x0, x1), (self.y0, self.y1) = x_range, y_range
        self.nx = max(1, int(round((x1 - self.x0) / dx)))
        self.ny = max(1, int(round((self.y1 - self.y0) / dy)))
        self.dx, self.dy = (x1 - self.x0) / self.nx, (self.y1 - self.y0) / self.ny
        self.depth, self.rho_g = float(depth), float(rho_p * g)
        self.lam = depth / (2.0 * mu_w * janssen_k)
        self.solid = (np.zeros((self.nx, self.ny), bool) if solid is None
                      else np.asarray(solid, bool).reshape(self.nx, self.ny))
        self.comm = MPI.COMM_SELF if comm is None else comm
        self.eps_contact = float(eps_contact)
        self.edges = np.zeros((self.nx, self.ny + 1))     # sigma at the bin edges, 0 = bottom
        self.eps = np.zeros((self.nx, self.ny))           # the bins' eps_p at the last update

    def bin_centres(self):
        """(X, Y) of the bins' centres, (n_x, n_y) each (for the `solid` mask)."""
        xc = self.x0 + (np.arange(self.nx) + 0.5) * self.dx
        yc = self.y0 + (np.arange(self.ny) + 0.5) * self.dy
        return np.meshgrid(xc, yc, indexing="ij")

    def _index(self, x):
        ix = np.clip(((x[:, 0] - self.x0) / self.dx).astype(int), 0, self.nx - 1)
        t = np.clip((x[:, 1] - self.y0) / self.dy, 0.0, self.ny * (1.0 - 1e-12))
        iy = t.astype(int)
        return ix, iy, t - iy

    def update(self, x, volume):
        """The column loads from the parcels at x (owned, (N, 2)) of solid volume `volume`."""
        ix, iy, _ = self._index(np.asarray(x, float))
        vol = np.bincount(ix * self.ny + iy, weights=volume,
                          minlength=self.nx * self.ny).astype(float)
        total = np.empty_like(vol)
        self.comm.Allreduce(vol, total, op=MPI.SUM)
        eps = total.reshape(self.nx, self.ny) / (self.dx * self.dy * self.depth)
        self.eps = eps
        decay = math.exp(-self.dy / self.lam)
        gain = self.rho_g * self.lam * (1.0 - decay)
        # (J2): dense bins (a 3-bin vertical mean of eps_p at least eps_contact), and the
        # supported ones: those whose cluster of dense bins reaches the bottom or the obstacle
        # (a solid neighbour, the obstacle, counts as the bin itself: it is no void)
        pad = np.pad(eps, ((0, 0), (1, 1)), mode="edge")
        pad_s = np.pad(self.solid, ((0, 0), (1, 1)), mode="constant")
        lo = np.where(pad_s[:, :-2], eps, pad[:, :-2])
        hi = np.where(pad_s[:, 2:], eps, pad[:, 2:])
        dense = ((lo + eps + hi) / 3.0 >= self.eps_contact) & ~self.solid
        sup, label = self.supported(dense)
        s = np.zeros(self.nx)
        last = np.zeros(self.nx, int)                 # the cluster of the last dense bin above
        self.edges[:, self.ny] = 0.0
        for j in range(self.ny - 1, -1, -1):          # down from the top, bin by bin
            # a loose bin passes its column's load on, a dense one carries it on when it is
            # in the cluster of the dense bin above it; a new cluster starts from 0
            carry = ~dense[:, j] | (label[:, j] == last)
            s = np.where(carry, s * decay, 0.0) + gain * eps[:, j]
            s[self.solid[:, j]] = 0.0
            last = np.where(self.solid[:, j], 0, np.where(dense[:, j], label[:, j], last))
            self.edges[:, j] = np.where(sup[:, j], s, 0.0)
        return self.edges

    def supported(self, dense):
        """(J2) The dense bins whose contact network reaches a support, and the clusters'
        labels (0 on loose bins): a cluster is a set of dense bins connected through shared
        faces, and it is supported when it holds a bin on the bottom row or right above the
        obstacle.  A cluster is one network of contacts, so its load goes round a loose bin
        and over a gap the cluster spans, as an arch does; a cluster that reaches no support
        has a free bottom and carries nothing."""
        from scipy import ndimage
        label, _ = ndimage.label(dense)           # 4-connectivity: bins sharing a face
        seed = np.zeros_like(dense)
        seed[:, 0] = dense[:, 0]
        seed[:, 1:] = dense[:, 1:] & self.solid[:, :-1]
        return np.isin(label, np.unique(label[seed])) & dense, label

    def pressing(self, x, tau_p, eps_p):
        """(tau_w, eps_w) for (F1) at the points x ((N, 2)): the walls press with no more
        than the column load, tau_w = min(tau_p, sigma_J), on the larger of the parcel's
        eps_p and its bin's, the solid the column balance (J1) weighed, so that the friction
        per unit volume never exceeds the weight that balance gave it."""
        ix, iy, f = self._index(np.asarray(x, float))
        return (np.minimum(tau_p, self._sigma(ix, iy, f)),
                np.maximum(np.asarray(eps_p, float), self.eps[ix, iy]))

    def at(self, x):
        """sigma_J at the points x ((N, 2)), Pa."""
        return self._sigma(*self._index(np.asarray(x, float)))

    def _sigma(self, ix, iy, f):
        """sigma_J in bins (ix, iy) at the fraction f of the bin's height from its bottom."""
        return self.edges[ix, iy] * (1.0 - f) + self.edges[ix, iy + 1] * f
