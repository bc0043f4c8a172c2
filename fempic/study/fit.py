"""The measured points, the noise model and the one-parameter fits of a diagnosis
(fempic.study.diagnosis): measured data flattened into points with their errors (`Points`), a
run's profiles seen at them through the camera (`sample`), the covariance of the data and the
simulation's own noise with its chi^2 (`Metric`, with free directions: causes already set),
and the fits on it: the closed-form step along a linear response, the piecewise-linear model
through a candidate's runs, a bounded 1-D minimum, and the fitted value's standard error."""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from fempic.observe import observables as obs
from fempic.study.effects import EFFECTS, camera_view

__all__ = ["Metric", "Model", "Points", "bracket", "chi2_noise_var", "delta_detail", "delta_of",
           "interp_model", "linear_fit", "minimise_1d", "model_minimum", "nearest_line",
           "noise_shape", "profile_rows", "profiles_of", "response", "sample", "slope",
           "stderr_of"]


def nearest_line(ys, y):
    """The simulated line (of heights ys) a measured line at y is compared with: the nearest,
    which must lie within 1 um."""
    y_sim = min(ys, key=lambda v: abs(v - y))
    if abs(y_sim - y) > 1e-6:
        raise ValueError(f"measured line y = {y} m has no simulated line (lines: {sorted(ys)})")
    return y_sim


def profile_rows(out, spread=False):
    """A run directory's profiles.csv as rows {y, x, vy, vx} (what camera_sample samples);
    with spread, each row also has the bin's vy_std (NaN where profiles.csv has none)."""
    from fempic.observe.measured import read_measured
    data = read_measured(out / "profiles.csv")
    c = data.columns
    rows = [dict(y=float(c["y"][i]), x=float(c["x"][i]), vy=float(c["vy"][i]),
                 vx=float(c["vx"][i])) for i in range(c["y"].size)]
    if spread:
        sd = c.get("vy_std", np.full(c["y"].size, np.nan))
        for r, v in zip(rows, sd):
            r["vy_std"] = float(v)
    return rows


class Points:
    """The measured points of a diagnosis, flattened: y, x, v (vy), err (the camera's vy_err,
    0 if the data have none), line (index of the point's line), fit (bool: used by the fit);
    m_dot, m_dot_err and m_fit (whether m_dot is in the fit).

    Which lines are held out (`hold_out` heights, else the rule): lines closer than `min_gap`
    to each other form one group (the simulation's field is correlated over its filter length,
    so such lines are nearly the same data); every second group, by height from the second, is
    held out, so each held-out line is at least min_gap from every fit line.  With one group,
    no line is held out and m_dot is what the fit does not use.  ``rule`` says which applied,
    ``gap`` is the smallest distance of a held-out line from a fit line (None if none)."""

    def __init__(self, measured, hold_out=None, min_gap=0.0):
        # points without a velocity (PIVlab's NaN vectors) carry no information: left out
        lines = [(y, {k: v[np.isfinite(c["vy"])] for k, v in c.items()})
                 for y, c in measured.lines()]
        lines = [(y, c) for y, c in lines if c["vy"].size]
        if not lines:
            raise ValueError("the measured data have no points")
        ys = [y for y, _ in lines]
        if hold_out is None:
            order = np.argsort(ys)
            groups = [[int(order[0])]]
            for i in order[1:]:
                if ys[i] - ys[groups[-1][-1]] < min_gap:
                    groups[-1].append(int(i))
                else:
                    groups.append([int(i)])
            hold = {i for g in groups[1::2] for i in g}
            self.rule = (f"every second group of lines closer than {min_gap:g} m held out"
                         if len(groups) > 1 else
                         f"the lines are one group (closer than {min_gap:g} m): m_dot held out")
        else:
            hold = {int(np.argmin([abs(y - h) for y in ys])) for h in hold_out}
            bad = [h for h in hold_out if min(abs(y - h) for y in ys) > 1e-6]
            if bad:
                raise ValueError(f"--hold-out {bad}: no measured line there (lines {ys})")
            if len(hold) == len(ys):
                raise ValueError(f"--hold-out {list(hold_out)}: every line held out; the fit "
                                 "needs at least one")
            self.rule = "--hold-out"
        fit_ys = [ys[i] for i in range(len(ys)) if i not in hold]
        self.gap = (min(abs(ys[i] - y) for i in hold for y in fit_ys) if hold else None)
        cat = lambda name, fill=np.nan: np.concatenate(
            [c[name] if name in c else np.full(c["x"].size, fill) for _, c in lines])
        self.y, self.x, self.v = cat("y"), cat("x"), cat("vy")
        self.err = np.nan_to_num(cat("vy_err", 0.0), nan=0.0)
        self.line = np.concatenate([np.full(c["x"].size, i) for i, (_, c) in enumerate(lines)])
        self.fit = ~np.isin(self.line, sorted(hold))
        self.ys = ys
        self.held_ys = [ys[i] for i in sorted(hold)]
        self.m_dot = measured.mass_flux
        self.m_dot_err = measured.mass_flux_err or 0.0
        self.m_fit = self.m_dot is not None and bool(hold)


def profiles_of(run_dir):
    """{y: (x, vy)} of a run directory's profiles.csv, each line sorted by x."""
    rows = profile_rows(Path(run_dir))
    return {y: obs.select_line(rows, y) for y in sorted({r["y"] for r in rows})}


def sample(profiles, pts, camera=None):
    """The simulated v at the measured points: each line's profile seen through eq. (M1) with
    the camera effects `camera` (none: linear interpolation between bins)."""
    kw = dict(scale=1.0, offset=0.0, window=0.0)
    kw.update({k[4:]: v for k, v in (camera or {}).items()})
    out = np.full(pts.v.shape, np.nan)
    for i, y in enumerate(pts.ys):
        sel = pts.line == i
        out[sel] = camera_view(*profiles[nearest_line(profiles, y)], pts.x[sel], **kw)
    return out


class Model:
    """A model's prediction at the points: v (array) and m_dot."""

    def __init__(self, v, m_dot):
        self.v, self.m_dot = np.asarray(v, float), float(m_dot)


def s_sim_pooled(groups, pts, shape=None):
    """A single run's relative point noise from groups of runs of the same case with
    different seeds (each group one case: the base and its re-seed), pooled over the groups:
    sqrt(mean_i [sum_g sum_k (v_gki - vbar_gi)^2 / (sum_g (K_g - 1))] / (w_i v_i)^2) over the
    points where every run has a value (v the data, w the `noise_shape`, default 1): the
    scale s of the point noise s w_i.  Two runs of one case, [[a, b]], w = 1:
    rms((v_a - v_b) / v) / sqrt(2)."""
    ok = pts.v != 0
    for g in groups:
        for m in g:
            ok &= np.isfinite(m.v)
    dof = sum(len(g) - 1 for g in groups)
    if not ok.any() or dof < 1:
        return float("nan")
    ss = sum(np.sum([(m.v[ok] - np.mean([q.v[ok] for q in g], axis=0)) ** 2 for m in g], axis=0)
             for g in groups)
    w = np.ones_like(pts.v) if shape is None else np.asarray(shape, float)
    return float(np.sqrt(np.mean(ss / dof / (w[ok] * pts.v[ok]) ** 2)))


def noise_shape(run_dirs, pts):
    """How the simulation's relative point noise varies over the points: w_i =
    max(r_i, median r), r_i the rms over `run_dirs` of each bin's vy_std / |vy| (a run's time
    spread of the bin's mean, or an ensemble's spread over its members) interpolated at the
    points like `sample`.  A bin where the bed barely moves (a stagnant cap on the obstacle)
    fluctuates several times more, relative to its mean, than the free stream; the pooled s_sim
    alone would weigh it as if it were as steady.  Points no quieter than the median are
    weighed alike (w = median: a short window's spread is itself noisy, so no point is made
    quieter than the typical one), and w is normalised to median 1; a point without a spread
    (an empty bin) gets 1.  Returns w (over all points)."""
    rel = []
    for d in run_dirs:
        rows = profile_rows(Path(d), spread=True)
        ys = sorted({r["y"] for r in rows})
        out = np.full(pts.v.shape, np.nan)
        for i, y in enumerate(pts.ys):
            sel = pts.line == i
            y_sim = nearest_line(ys, y)
            x, vy = obs.select_line(rows, y_sim)
            _, sd = obs.select_line(rows, y_sim, key="vy_std")
            ok = np.isfinite(vy) & np.isfinite(sd) & (vy != 0)
            if ok.sum() >= 2:
                out[sel] = np.interp(pts.x[sel], x[ok], np.abs(sd[ok] / vy[ok]))
        rel.append(out ** 2)
    with warnings.catch_warnings():     # a point no run has a spread at stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        r = np.sqrt(np.nanmean(rel, axis=0)) if rel else np.full(pts.v.shape, np.nan)
    if not np.isfinite(r).any():
        return np.ones_like(pts.v)
    med = float(np.nanmedian(r))
    if not med > 0:
        return np.ones_like(pts.v)
    return np.where(np.isfinite(r), np.maximum(r, med) / med, 1.0)


def data_error(pts):
    """The data's own relative error at the fit points, rms(vy_err / |v|), or None when the
    data give no vy_err."""
    ok = pts.fit & (pts.err > 0) & (pts.v != 0)
    if not ok.any():
        return None
    return float(np.sqrt(np.mean((pts.err[ok] / pts.v[ok]) ** 2)))


def members_for(s_one, s_data, max_members):
    """Seed-ensemble members that bring a run's point noise s_one below the data's error:
    ceil((s_one / s_data)^2) (the noise of a mean of K independent runs is s_one / sqrt(K)),
    1 when the data give no error, at most max_members."""
    if s_data is None or not np.isfinite(s_one) or s_one <= s_data:
        return 1
    return int(min(max_members, math.ceil((s_one / s_data) ** 2 - 1e-9)))


class Metric:
    """The noise model of a diagnosis and its chi^2 over the fit points (and m_dot, where the
    fit uses it):

        C = diag(err_i^2 + (s_sim_i v_i)^2)  +  g g',     g = s_level (v_1, ..., v_n, m_dot)

    err_i the camera's error, s_sim_i the simulation's relative point noise (base vs re-seed;
    a number, or one per point: s w_i with the `noise_shape` w),
    and g the simulation's flux level, known only to s_level (the base run's batch-means
    error of m_dot, relative): every velocity and m_dot scale with it together, so this part of
    the noise is one correlated mode, not n independent ones (without it, any candidate that
    shifts the level by 1 % "explains" noise).  chi^2 = r' C^-1 r by Sherman-Morrison.  A point
    the model has no value at (NaN) counts as a 100 % deviation.

    Free directions (``with_free``: the measured responses J_j = dv/du_j of causes already set,
    per unit of their u) are nuisance parameters: every model may move along them at no cost,
    so chi^2 = min_b (r + J b)' C^-1 (r + J b), and ``dot`` is the metric projected off them
    (a' C^-1 b - (J' C^-1 a)' (J' C^-1 J)^-1 (J' C^-1 b)); ``shift(model)`` is that b.
    """

    free = ()

    def __init__(self, pts, s_sim, s_sim_m, s_level, mask=None):
        self.pts, self.mask = pts, (pts.fit if mask is None else mask)
        self.m_on = mask is None and pts.m_fit
        v = pts.v[self.mask]
        s_i = np.broadcast_to(np.asarray(s_sim, float), pts.v.shape)[self.mask]
        d_sim = (s_i * v) ** 2
        d = pts.err[self.mask] ** 2 + d_sim
        g = s_level * v
        if self.m_on:
            d_sim = np.append(d_sim, (s_sim_m * pts.m_dot) ** 2)
            d = np.append(d, pts.m_dot_err ** 2 + d_sim[-1])
            g = np.append(g, s_level * pts.m_dot)
        self.d_sim = d_sim
        # a floor, so that noise-free data and an identical re-seed cannot divide by zero
        d = np.maximum(d, 1e-12 * (np.append(v, pts.m_dot) if self.m_on else v) ** 2 + 1e-300)
        self.d, self.g = d, g
        self._gg = 1.0 + float(np.sum(g * g / d))

    def vec(self, model, nan=None):
        """The model's deviation from the data, model - measured, as the metric's vector (where
        the model has no value: the measured value, a 100 % deviation, or `nan` if given)."""
        p = self.pts
        miss = p.v[self.mask] if nan is None else np.full(p.v[self.mask].shape, nan)
        r = np.where(np.isfinite(model.v[self.mask]), model.v[self.mask] - p.v[self.mask], miss)
        return np.append(r, model.m_dot - p.m_dot) if self.m_on else r

    def _dot(self, a, b):
        """a' C^-1 b (Sherman-Morrison), no free directions."""
        a, b = np.nan_to_num(a), np.nan_to_num(b)
        ga, gb = np.sum(self.g * a / self.d), np.sum(self.g * b / self.d)
        return float(np.sum(a * b / self.d) - ga * gb / self._gg)

    def with_free(self, directions):
        """This metric with the vectors `directions` (each of vec's length) free."""
        import copy
        m = copy.copy(self)
        m.free = [np.nan_to_num(np.asarray(j, float)) for j in directions]
        if m.free:
            m._G = np.array([[self._dot(a, b) for b in m.free] for a in m.free])
            m._Ginv = np.linalg.pinv(m._G)
        return m

    def _proj(self, a):
        return np.array([self._dot(j, a) for j in self.free])

    def dot(self, a, b):
        """a' C^-1 b, projected off the free directions."""
        if not self.free:
            return self._dot(a, b)
        return self._dot(a, b) - float(self._proj(a) @ self._Ginv @ self._proj(b))

    def shift(self, model):
        """b minimising chi^2 of the model moved along the free directions (one per direction)."""
        if not self.free:
            return np.zeros(0)
        return -self._Ginv @ self._proj(self.vec(model))

    def free_sigma(self):
        """sqrt of the diagonal of (J' C^-1 J)^-1: each free direction's data error (in u)."""
        return np.sqrt(np.maximum(np.diag(self._Ginv), 0.0)) if self.free else np.zeros(0)

    def chi2(self, model):
        r = self.vec(model)
        return self.dot(r, r)

    def chi2_sd(self, model):
        """The standard deviation of chi2(model) that the model's own run noise gives
        (`chi2_noise_var` with P = C^-1, projected off the free directions, S the simulation's
        part of C: diag((s_sim_i v_i)^2, (s_sim_m m_dot)^2) + g g', and r = vec(model), the
        observed miss).  Two candidates' chi^2 differ by chance by about sqrt(sd_a^2 + sd_b^2)
        (their runs' noise; the base run they share is counted in both, which errs on the
        large side)."""
        C = np.diag(self.d) + np.outer(self.g, self.g)
        S = np.diag(self.d_sim) + np.outer(self.g, self.g)
        P = np.linalg.inv(C)
        if self.free:
            J = np.array(self.free).T
            CJ = P @ J
            P = P - CJ @ np.linalg.pinv(J.T @ CJ) @ CJ.T
        return math.sqrt(chi2_noise_var(P, S, np.nan_to_num(self.vec(model))))


def chi2_noise_var(P, S, r, observed=True):
    """Var of chi^2 = (r0 + e)' P (r0 + e) over the model noise e ~ N(0, S):

        Var = 4 r0' P S P r0 + 2 tr((P S)^2)          (observed=False: r is r0)

    With observed=True r is one draw r0 + e, whose E[r' P S P r] = r0' P S P r0 + tr((P S)^2),
    so 4 r' P S P r - 2 tr((P S)^2) is the unbiased estimate, floored at the noise's own
    2 tr((P S)^2)."""
    PS = P @ S
    t = 2.0 * float(np.trace(PS @ PS))
    q = 4.0 * float(r @ PS @ P @ r)
    return max(q - t, t) if observed else q + t


def delta_detail(model, pts, mask, floor=0.05):
    """Delta (eq. 13) of the model at the points `mask`, with a point where the model has no
    value (a bin it leaves empty) but the data have flow (|v| above `floor` times the median
    |v|) counted as a miss, a 100 % deviation, not left out; points below the floor are
    excluded, as in eq. 13's use (fempic.observe.observables.delta).  Returns delta, n_used,
    n_excluded (below the floor) and n_missed (of the used)."""
    v_ref = pts.v[mask]
    v = np.asarray(model.v[mask], float)
    scale = np.median(np.abs(v_ref)) if v_ref.size else 0.0
    missed = ~np.isfinite(v) & (np.abs(v_ref) > floor * scale)
    d = obs.delta(np.where(missed, 0.0, v), v_ref, floor=floor, v_scale=scale)
    return dict(d, n_missed=int(missed.sum()))


def delta_of(model, pts, mask):
    """delta_detail's Delta alone."""
    return delta_detail(model, pts, mask)["delta"]


def linear_fit(m0, m1, metric):
    """a minimising chi^2 of m0 + a (m1 - m0) (closed form), and the information d'C^-1 d."""
    d = metric.vec(m1) - metric.vec(m0)
    r = -metric.vec(m0)
    den = metric.dot(d, d)
    return (metric.dot(d, r) / den if den > 0 else 0.0), den


def bracket(evals, u):
    """j of the pair of runs evals[j], evals[j + 1] (evals = [(u_j, Model_j)] sorted by u) that
    brackets u; outside the runs, the end pair."""
    us = np.array([e[0] for e in evals])
    return int(np.clip(np.searchsorted(us, u) - 1, 0, len(us) - 2))


def slope(metric, ma, mb, du):
    """(mb - ma) / du as metric's vector; points where either model has no value (the
    obstacle's bins moving in or out) carry no slope: their 100 % deviations jump, they do not
    vary."""
    both = metric.vec(ma, nan=np.nan) - metric.vec(mb, nan=np.nan)
    return np.where(np.isfinite(both), metric.vec(mb) - metric.vec(ma), 0.0) / du


def interp_model(evals, u):
    """The piecewise-linear model in u through the runs evals = [(u_j, Model_j)] (sorted by u),
    extrapolated linearly from the two end runs."""
    j = bracket(evals, u)
    (ua, ma), (ub, mb) = evals[j], evals[j + 1]
    t = (u - ua) / (ub - ua)
    return Model(ma.v + t * (mb.v - ma.v), ma.m_dot + t * (mb.m_dot - ma.m_dot))


def minimise_1d(f, lo, hi, n_grid=201):
    """argmin of f on [lo, hi]: the best of a grid, polished by bounded Brent (scipy)."""
    from scipy.optimize import minimize_scalar
    g = np.linspace(lo, hi, n_grid)
    vals = np.array([f(u) for u in g])
    i = int(np.argmin(vals))
    a, b = g[max(i - 1, 0)], g[min(i + 1, n_grid - 1)]
    if b > a:
        r = minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-6 * (hi - lo)})
        if r.fun < vals[i]:
            return float(r.x), float(r.fun)
    return float(g[i]), float(vals[i])


def model_minimum(evals, metric, lo, hi):
    """(u, chi^2) at the minimum on [lo, hi] of chi^2 of the piecewise-linear model through
    the runs evals."""
    return minimise_1d(lambda u: metric.chi2(interp_model(evals, u)), lo, hi)


def stderr_of(effect, u_best, evals, metric, birge, seed_dev, data_noise=0.0):
    """sigma of the fitted value, from the local slope J = dv/du of the runs bracketing u_best
    (least squares in u in the metric C^-1):

        data part   sigma_d^2 = B / (J' C^-1 J)          (the points' errors, Birge-scaled)
        seed part   sigma_s   = |J' C^-1 delta| / (J' C^-1 J)   (the shift of u that a run's
                    own noise, delta = (reseed - run) / sqrt 2, would cause; the largest of the
                    pairs in seed_dev: the base's, and the cause's at its fitted value)

    and sigma_u^2 = sigma_d^2 + (1 + F) sigma_s^2, in the value's units (times q for
    log-scaled).  F = `data_noise` is the data's own sampling noise along J in units of the
    seed part's variance: data that are one realisation of the same fluctuating flow, averaged
    over t_data, against a model evaluation that is the mean of K runs each averaged over
    t_run, have F = K t_run / t_data (a stationary noise's variance falls as 1 / time).  That
    noise is correlated from point to point (a flux level, a plug that moves as a whole), so
    the points' diagonal errors do not hold it: under the Birge scaling a larger diagonal
    leaves sigma_d as it is.  delta's independent part is counted in sigma_d too, so both
    parts err on the large side."""
    if len(evals) < 2:
        return float("nan")
    j = bracket(evals, u_best)
    (ua, ma), (ub, mb) = evals[j], evals[j + 1]
    J = slope(metric, ma, mb, ub - ua)
    info = metric.dot(J, J)
    proj = max(abs(metric.dot(J, dev)) for dev in seed_dev)
    if info <= 0:
        return float("inf")
    s_u = math.sqrt(birge / info + (1.0 + data_noise) * (proj / info) ** 2)
    return effect.from_u(u_best) * s_u if effect.log else s_u


def response(f, metric, base_prof, base, pts, camera):
    """The measured response J = d(model)/du of a cause already set, as metric's vector: a
    measurement effect's from eq. (M1) on the base run (u +- h), a solver effect's from the two
    runs that bracketed its fitted value (f["runs"]: (u, run dir, m_dot) each), seen through
    today's camera; points where either run has no value carry no slope."""
    e = EFFECTS[f["name"]]
    if f["kind"] == "measurement":
        h = 1e-3 * (e.u_bounds()[1] - e.u_bounds()[0])
        mp, mm = (Model(sample(base_prof, pts, {**camera, f["name"]: e.from_u(f["u"] + s)}),
                        base.m_dot) for s in (h, -h))
        return (metric.vec(mp) - metric.vec(mm)) / (2 * h)
    (ua, da, m_a), (ub, db, m_b) = f["runs"]
    ma = Model(sample(profiles_of(da), pts, camera), m_a)
    mb = Model(sample(profiles_of(db), pts, camera), m_b)
    return slope(metric, ma, mb, ub - ua)
