"""What the rig measures, computed from the parcels: camera profiles, fields, m_dot, k, zones.

The camera sees the channel through the front wall, so everything here is depth-averaged: in 3D
the parcels' z is ignored, in 2D there is none.  A bin's velocity in one sample is the parcel-
volume-weighted mean velocity of the parcels in it (what a PIV window's cross-correlation
follows); the time average is the mean of those per-sample bin means over the samples in which
the bin held parcels (PIVlab's mean over frame pairs, ignoring missing vectors).  Samples carry
their time, so the start of the quasi-steady flow may be decided afterwards (detect_quasi_steady)
and only later samples averaged (result(t_min=...)).  Plain dicts out; see docs/observables.md.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage, stats


def bin_sums(x, v, vol, x0, dx, nx, y0, dy, ny):
    """One sample's sums on a (ny, nx) grid, (3, ny, nx): sum(vol), sum(vol vx), sum(vol vy).

    Sums, not means, so that each MPI rank bins its own parcels and the ranks' grids add up
    (fempic.run.Observer reduces them): the sample is the same whichever rank holds a parcel."""
    x, v, vol = (np.asarray(a, float) for a in (x, v, vol))
    ix = np.floor((x[:, 0] - x0) / dx).astype(np.int64)
    iy = np.floor((x[:, 1] - y0) / dy).astype(np.int64)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    flat, w, n = iy[ok] * nx + ix[ok], vol[ok], nx * ny
    out = [np.bincount(flat, w, n)] + [np.bincount(flat, w * v[ok, c], n) for c in (0, 1)]
    return np.stack(out).reshape(3, ny, nx)


def _means(sums):
    """(sum vol, vol-weighted mean vx, vy) of bin_sums' output; the means NaN in empty bins."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums[0], sums[1] / sums[0], sums[2] / sums[0]


def _positive(name, value):
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r}: must be a positive length in m")
    return float(value)


class ProfileSampler:
    """Lateral profiles of time-averaged particle velocity along lines y = lines_y (the camera).

    Bins of `bin_width` across x_range (default the channel, -width/2..width/2, centred), each a
    band of height `band` (default bin_width) around its line, the full depth: bin volume
    V_b = bin_width band depth.  Per sample and bin: vy = sum(V_p v_py)/sum(V_p), the same for vx,
    and eps_p = sum(V_p)/V_b (a 2D parcel of volume V_p spread over the gap, as in the mesh).
    """

    def __init__(self, lines_y, bin_width, width, depth, band=None, x_range=None):
        self.lines_y = np.atleast_1d(np.asarray(lines_y, float))
        self.bin_width = _positive("bin_width", bin_width)
        self.depth = _positive("depth", depth)
        self.band = _positive("band", band if band is not None else bin_width)
        x0, x1 = x_range if x_range is not None else (-width / 2, width / 2)
        n = int(np.floor((x1 - x0) / self.bin_width + 1e-9))
        if n < 1:
            raise ValueError(f"x_range = {(x0, x1)}: narrower than one bin of {bin_width} m")
        self.x0 = 0.5 * (x0 + x1) - 0.5 * n * self.bin_width     # bins centred in the range
        self.x = self.x0 + (np.arange(n) + 0.5) * self.bin_width
        self.t, self._samples = [], []      # per sample: (3, lines, bins) = sum vol, vx, vy

    def sums(self, x, v, vol):
        """One sample's bin sums (3, lines, bins) of these parcels (bin_sums per line); the
        sums of the parcels on every rank, added, give the sample (add_sums)."""
        return np.concatenate([bin_sums(x, v, vol, self.x0, self.bin_width, self.x.size,
                                        y - self.band / 2, self.band, 1)
                               for y in self.lines_y], axis=1)

    def add_sums(self, sums, t=None):
        """Accumulate one time sample given as the bin sums of all its parcels."""
        self._samples.append(np.stack(_means(np.asarray(sums, float))))
        self.t.append(float(len(self.t) if t is None else t))

    def add(self, x, v, vol, t=None):
        """Accumulate one time sample of parcel positions (N, 2|3), velocities, volumes."""
        self.add_sums(self.sums(x, v, vol), t)

    def _stack(self, t_min):
        t = np.asarray(self.t)
        sel = t >= (-np.inf if t_min is None else t_min)
        if not sel.any():
            raise ValueError(f"t_min = {t_min}: no samples at or after it (times {self.t[-3:]})")
        return t[sel], np.moveaxis(np.stack(self._samples)[sel], 1, 0)

    def line_series(self, line=0, t_min=None):
        """(t, vy of the whole line per sample, volume weighted) for the steady-state test."""
        t, (vol, _, vy) = self._stack(t_min)
        w = np.where(np.isfinite(vy[:, line]), vol[:, line], 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return t, np.nansum(w * vy[:, line], axis=1) / w.sum(axis=1)

    def result(self, t_min=None):
        """Rows {y, x, vy, vx, eps_p, vy_std, n_samples}, one per bin and line, from t >= t_min.

        vy_std: time standard deviation of the bin's per-sample mean (ddof 1); n_samples: the
        samples in which the bin held parcels.  Bins that never did give NaN.
        """
        _, (vol, vx, vy) = self._stack(t_min)
        n = np.isfinite(vy).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            vy_m = np.nansum(vy, axis=0) / n
            vx_m = np.nansum(vx, axis=0) / n
            var = np.nansum((vy - vy_m) ** 2, axis=0) / (n - 1)
        vy_std = np.where(n >= 2, np.sqrt(var), np.nan)
        eps_p = vol.mean(axis=0) / (self.bin_width * self.band * self.depth)
        return [dict(y=float(y), x=float(xb), vy=float(vy_m[i, j]), vx=float(vx_m[i, j]),
                     eps_p=float(eps_p[i, j]), vy_std=float(vy_std[i, j]), n_samples=int(n[i, j]))
                for i, y in enumerate(self.lines_y) for j, xb in enumerate(self.x)]


def select_line(rows, y, key="vy"):
    """(x, values) of one line of profile rows (rows whose y is within 1e-9 m of `y`), by x."""
    sel = sorted((r["x"], r[key]) for r in rows if abs(r["y"] - y) < 1e-9)
    if not sel:
        raise ValueError(f"y = {y}: no profile line there ({sorted({r['y'] for r in rows})})")
    return tuple(np.array(a, float) for a in zip(*sel))


class FieldSampler:
    """Regular grid of time-averaged eps_p and particle velocity (same averaging as the profiles).

    Cells of about `cell` (m) over x_range x y_range, full depth.  Samples are summed into blocks
    of `block` samples that remember their first time, so result(t_min) starts at a block edge.
    """

    def __init__(self, x_range, y_range, cell, depth, block=50):
        (self.x0, x1), (self.y0, y1) = x_range, y_range
        cell, self.depth = _positive("cell", cell), _positive("depth", depth)
        self.nx, self.ny = (max(1, int(round((b - a) / cell))) for a, b in (x_range, y_range))
        self.dx, self.dy = (x1 - self.x0) / self.nx, (y1 - self.y0) / self.ny
        self.block = int(block)
        self._blocks = []          # [t_first, n, sums (4, ny, nx): vol, vx mean, vy mean, n_valid]

    def sums(self, x, v, vol):
        """One sample's cell sums (3, ny, nx) of these parcels (bin_sums)."""
        return bin_sums(x, v, vol, self.x0, self.dx, self.nx, self.y0, self.dy, self.ny)

    def add(self, x, v, vol, t=None):
        """Accumulate one time sample of parcel positions, velocities and volumes."""
        self.add_sums(self.sums(x, v, vol), t)

    def add_sums(self, sums, t=None):
        """Accumulate one time sample given as the cell sums of all its parcels."""
        s_vol, vx, vy = _means(np.asarray(sums, float))
        if not self._blocks or self._blocks[-1][1] >= self.block:
            t0 = float(sum(b[1] for b in self._blocks) if t is None else t)
            self._blocks.append([t0, 0, np.zeros((4, self.ny, self.nx))])
        self._blocks[-1][1] += 1
        self._blocks[-1][2] += (s_vol, np.nan_to_num(vx), np.nan_to_num(vy), np.isfinite(vy))

    def block_starts(self):
        """First sample time of each block (result(t_min) starts at one of these)."""
        return [b[0] for b in self._blocks]

    def result(self, t_min=None):
        """{x, y (cell centres), eps_p, vx, vy (ny, nx), n_valid, n_samples, cell (dx, dy)}."""
        use = [b for b in self._blocks if t_min is None or b[0] >= t_min]
        if not use:
            raise ValueError(f"t_min = {t_min}: no field samples at or after it")
        n, s = sum(b[1] for b in use), sum(b[2] for b in use)
        with np.errstate(invalid="ignore", divide="ignore"):
            vx, vy = s[1] / s[3], s[2] / s[3]
        return dict(x=self.x0 + (np.arange(self.nx) + 0.5) * self.dx,
                    y=self.y0 + (np.arange(self.ny) + 0.5) * self.dy,
                    eps_p=s[0] / (n * self.dx * self.dy * self.depth), vx=vx, vy=vy,
                    n_valid=s[3], n_samples=n, cell=(self.dx, self.dy))


def detect_quasi_steady(t, series, window, rel_tol, alpha=0.05, min_windows=3):
    """Earliest t_start after which the flow is quasi-steady.

    Windows of length `window` back from t[-1]; M_w = mean of the series in window w, M_end the
    last.  t_start = the first sample time of the earliest window w such that (a) every M_j,
    j >= w, lies within rel_tol |M_end| of M_end, and (b) the least-squares slope of M_j against
    their mean sample times (scipy.stats.linregress over j >= w, at least `min_windows` windows)
    is insignificant: p >= alpha.
    Window means rather than raw samples go into the regression, because successive time steps
    are correlated and would make any tiny drift look significant.
    Returns (t_start or None, report dict).
    """
    t, s = np.asarray(t, float), np.asarray(series, float)
    t, s = (a[np.isfinite(t) & np.isfinite(s)] for a in (t, s))
    report = dict(reached=False, t_start=None, slope=None, p=None, final_mean=None,
                  window=float(window), rel_tol=float(rel_tol), alpha=float(alpha))
    if t.size == 0 or not window > 0:
        return None, report
    idx = np.floor((t[-1] - t) / window + 1e-9).astype(int)      # windows anchored at the end
    idx = idx.max() - idx                                         # 0 = earliest
    cnt = np.bincount(idx)
    keep = cnt > 0
    means, t_mean = (np.bincount(idx, a)[keep] / cnt[keep] for a in (s, t))
    starts = np.array([t[idx == i].min() for i in np.flatnonzero(keep)])
    final = means[-1]
    report.update(final_mean=float(final), n_windows=int(means.size))
    inside = np.abs(means - final) <= rel_tol * abs(final)
    tail_ok = np.flip(np.cumprod(np.flip(inside))).astype(bool)    # all later windows inside too
    for w in np.flatnonzero(tail_ok):
        if means.size - w < min_windows:
            break
        fit = stats.linregress(t_mean[w:], means[w:])
        report.update(slope=float(fit.slope), p=float(fit.pvalue))
        if fit.pvalue >= alpha:
            report.update(reached=True, t_start=float(starts[w]))
            return float(starts[w]), report
    return None, report


class MassFluxMeter:
    """Apparent mass flux m_dot = mass discharged / (A (t1 - t0)), kg/(m^2 s); A = width depth."""

    def __init__(self, area):
        self.area = _positive("area", area)
        self._t, self._m = [], []

    def add(self, t, mass_exited):
        """Record `mass_exited` kg leaving at time t (counted in windows t0 < t <= t1)."""
        self._t.append(float(t))
        self._m.append(float(mass_exited))

    def m_dot(self, t0, t1):
        if not t1 > t0:
            raise ValueError(f"(t0, t1) = ({t0}, {t1}): need t1 > t0")
        t, m = np.asarray(self._t), np.asarray(self._m)
        return float(m[(t > t0) & (t <= t1)].sum() / (self.area * (t1 - t0)))

    def series(self, window, t0=0.0, t1=None):
        """(window centres, m_dot per window) over [t0, t1] (t1 default: the last event)."""
        t1 = max(self._t, default=t0) if t1 is None else t1
        e = t0 + window * np.arange(int(np.floor((t1 - t0) / window + 1e-9)) + 1)
        return e[:-1] + window / 2, np.array([self.m_dot(a, b) for a, b in zip(e[:-1], e[1:])])

    def summary(self, t0, t1, n_batches=10):
        """{mass_flux, mass_flux_err, ...}; err: batch-means standard error over n_batches."""
        batch = (t1 - t0) / n_batches
        _, m = self.series(batch, t0, t0 + n_batches * batch)
        err = float(np.std(m, ddof=1) / np.sqrt(m.size)) if m.size >= 2 else float("nan")
        return dict(mass_flux=self.m_dot(t0, t1), mass_flux_err=err, t0=float(t0), t1=float(t1),
                    n_batches=int(m.size))


def k_ratio(profile_x, profile_vy, obstacle_half_width, width, wall_bins=2):
    """k = v_peak / v_far (eq. 10) along one lateral line through the obstacle.

    v_peak: on each side the largest |vy| among bins with L/2 <= |x| <= L/2 + 1.5 L (L = 2 *
    obstacle_half_width); the two sides are averaged.  v_far: mean |vy| over the bins with
    |x| > L/2 + 2 L, leaving out the `wall_bins` bins nearest each side wall (wall friction); if
    there are none (narrow channel), over the outermost bin on each side that is left.  NaN bins
    are ignored.
    """
    x, v = np.asarray(profile_x, float), np.abs(np.asarray(profile_vy, float))
    x, v = (a[np.isfinite(x) & np.isfinite(v)] for a in (x, v))
    half, L = float(obstacle_half_width), 2.0 * obstacle_half_width
    bw = float(np.median(np.diff(np.sort(x)))) if x.size > 1 else 0.0
    peaks = {}
    for side, sgn in (("left", -1), ("right", 1)):
        m = (sgn * x >= half) & (sgn * x <= half + 1.5 * L)
        peaks[side] = (v[m].max(), x[m][np.argmax(v[m])]) if m.any() else (np.nan, np.nan)
    off_wall = np.abs(x) < width / 2 - wall_bins * bw
    far = off_wall & (np.abs(x) > half + 2 * L)
    region = "far" if far.any() else "outermost"
    for side in ([] if far.any() else (off_wall & (x < 0), off_wall & (x > 0))):
        if side.any():                 # narrow channel: the outermost non-wall bin of each side
            far[np.flatnonzero(side)[np.argmax(np.abs(x[side]))]] = True
    v_peak = float(np.nanmean([peaks["left"][0], peaks["right"][0]]))
    v_far = float(v[far].mean()) if far.any() else float("nan")
    return dict(k=v_peak / v_far if v_far > 0 else float("nan"), v_peak=v_peak, v_far=v_far,
                v_peak_left=float(peaks["left"][0]), v_peak_right=float(peaks["right"][0]),
                x_peak_left=float(peaks["left"][1]), x_peak_right=float(peaks["right"][1]),
                n_far=int(far.sum()), far_region=region)


def delta(v_sim, v_ref, floor=0.05, v_scale=None):
    """Delta = sqrt(mean_i ((v_sim_i - v_ref_i) / v_ref_i)^2) (eq. 13), as a fraction.

    Bins count where both are finite and |v_ref| > floor * v_scale (v_scale default: the median
    |v_ref|, the far-field speed of a profile); near-zero reference bins (stagnant zone) would
    blow a relative deviation up and are excluded, and counted in n_excluded.
    """
    a, b = np.asarray(v_sim, float).ravel(), np.asarray(v_ref, float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"v_sim has {a.size} bins, v_ref {b.size}: they must match bin by bin")
    fin = np.isfinite(a) & np.isfinite(b)
    scale = np.median(np.abs(b[fin])) if v_scale is None and fin.any() else (v_scale or 0.0)
    use = fin & (np.abs(b) > floor * scale)
    d = float(np.sqrt(np.mean(((a[use] - b[use]) / b[use]) ** 2))) if use.any() else float("nan")
    return dict(delta=d, n_used=int(use.sum()), n_excluded=int(b.size - use.sum()))


def S_v(v_base, v_pert, sigma_q, floor=0.05):
    """S_v = sqrt(mean_i sigma_vi^2) / |sigma_q| (eq. 11); sigma_vi as in delta(v_pert, v_base)."""
    if sigma_q == 0:
        raise ValueError("sigma_q = 0: the relative parameter change must be non-zero")
    d = delta(v_pert, v_base, floor)
    return dict(S_v=d["delta"] / abs(sigma_q), sigma_q=float(sigma_q), **d)


def S_m(m_base, m_pert, sigma_q):
    """S_m = sigma_mdot / sigma_q (eq. 12), sigma_mdot = (m_pert - m_base)/m_base (signed)."""
    if sigma_q == 0 or m_base == 0:
        raise ValueError(f"sigma_q = {sigma_q}, m_base = {m_base}: both must be non-zero")
    sigma_m = (m_pert - m_base) / m_base
    return dict(S_m=float(sigma_m / sigma_q), sigma_m=float(sigma_m), sigma_q=float(sigma_q))


def _obstacle(obstacle):
    g = (obstacle.get if isinstance(obstacle, dict) else lambda k, d=None: getattr(obstacle, k, d))
    shape, L, yc = g("shape", "none"), float(g("size", 0.0)), float(g("center_y", 0.0))
    half_h = {"cylinder": L / 2, "cube": L / 2, "plate": float(g("thickness", 0.0) or 0.0) / 2,
              "none": 0.0}
    if shape not in half_h:
        raise ValueError(f"obstacle.shape = {shape!r}: allowed cylinder, plate, cube, none")
    return shape, L, yc, half_h[shape]


def obstacle_mask(X, Y, obstacle):
    """True where the point (X, Y) lies inside the obstacle (centred at x = 0)."""
    shape, L, yc, hh = _obstacle(obstacle)
    if shape == "cylinder":
        return X ** 2 + (Y - yc) ** 2 <= (L / 2) ** 2
    return (np.abs(X) <= L / 2) & (np.abs(Y - yc) <= hh) & (shape != "none")


def _touching(mask, solid, half):
    """Cells of `mask` (within `half`) 8-connected to a cell bordering the obstacle there."""
    lab, _ = ndimage.label(mask & half, structure=np.ones((3, 3)))
    border = ndimage.binary_dilation(solid, structure=np.ones((3, 3))) & ~solid & half
    ids = np.unique(lab[border & mask])
    return np.isin(lab, ids[ids > 0])


def zones(field, obstacle, v_far, eps_bulk=None, v_frac=0.05, masks=False):
    """The three zones of the time-averaged field around the obstacle (the paper's Fig. 5).

    stagnant: above the obstacle centre, the connected region touching the obstacle with
    |v_p| < v_frac v_far; its area and height above the obstacle's top; and v_min, the slowest
    cell bordering the obstacle above its centre (v_min_frac = v_min / |v_far|), how near the
    cap comes to rest.  slip-shear: in the row nearest the obstacle's mid-height, the run of
    cells outward from each side where |vy| > v_far; its width (sides averaged).  separation:
    below the centre, the connected region touching the obstacle with eps_p < eps_bulk/2 OR
    |v_p| < v_frac v_far (the union is the zone; each criterion's area is reported too); area
    and length below the obstacle's bottom.
    eps_bulk default: the median eps_p of the cells outside the obstacle that held parcels.
    masks=True adds "masks": {stagnant, separation} boolean (ny, nx) arrays (for plots).
    """
    shape, L, yc, hh = _obstacle(obstacle)
    if shape == "none":
        return dict(stagnant=None, slip_shear=None, separation=None, note="no obstacle")
    X, Y = np.meshgrid(field["x"], field["y"])
    dx, dy = field["cell"]
    solid = obstacle_mask(X, Y, obstacle)
    speed = np.hypot(field["vx"], field["vy"])
    slow = np.nan_to_num(speed, nan=np.inf) < v_frac * abs(v_far)
    eps = np.asarray(field["eps_p"], float)
    eps_bulk = float(np.median(eps[~solid & (eps > 0)])) if eps_bulk is None else eps_bulk
    stag = _touching(slow & ~solid, solid, Y > yc)
    # how close the cap comes to rest: the slowest cell bordering the obstacle above its centre
    rim = ndimage.binary_dilation(solid, structure=np.ones((3, 3))) & ~solid & (Y > yc)
    rim_speed = speed[rim & np.isfinite(speed)]
    v_cap = float(rim_speed.min()) if rim_speed.size else float("nan")
    sep_eps = _touching((eps < eps_bulk / 2) & ~solid, solid, Y < yc)
    sep_v = _touching(slow & ~solid, solid, Y < yc)
    sep = _touching(((eps < eps_bulk / 2) | slow) & ~solid, solid, Y < yc)
    row = int(np.argmin(np.abs(field["y"] - yc)))
    fast = np.abs(np.nan_to_num(field["vy"][row])) > abs(v_far)
    widths = []        # the run of fast cells that starts within 1.5 L of each side's surface
    for order in (np.flatnonzero(field["x"] < 0)[::-1], np.flatnonzero(field["x"] > 0)):
        f = fast[order[~solid[row, order]]]
        near = np.abs(field["x"][order[~solid[row, order]]]) <= L / 2 + 1.5 * L
        i0 = int(np.argmax(f & near)) if (f & near).any() else f.size
        widths.append(float(np.cumprod(f[i0:]).sum() * dx))
    area = lambda m: float(m.sum() * dx * dy)                       # noqa: E731
    height = float(max((Y[stag] + dy / 2).max() - (yc + hh), 0.0)) if stag.any() else 0.0
    length = float(max(yc - hh - (Y[sep] - dy / 2).min(), 0.0)) if sep.any() else 0.0
    out = dict(stagnant=dict(area=area(stag), height=height, v_min=v_cap,
                             v_min_frac=v_cap / abs(v_far) if v_far else float("nan")),
               slip_shear=dict(width=float(np.mean(widths)), width_left=widths[0],
                               width_right=widths[1], y=float(field["y"][row])),
               separation=dict(area=area(sep), area_eps=area(sep_eps), area_v=area(sep_v),
                               length=length, criterion="eps_p < eps_bulk/2 or slow"),
               v_far=float(abs(v_far)), eps_bulk=float(eps_bulk), v_frac=float(v_frac))
    return dict(out, masks=dict(stagnant=stag, separation=sep)) if masks else out
