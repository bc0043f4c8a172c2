"""Synthetic measurements, the comparison and the diagnosis (fempic.study.diagnosis, fempic.study.effects):
the pieces on profiles with known values, and hidden effects found end to end."""
import math
from pathlib import Path

import numpy as np
import pytest

from fempic.study import diagnosis, fit, refine

from fempic.case import CaseError, apply_overrides, load_case
from fempic.observe.measured import MeasuredData


def _rows(vy_of_x, ys=(0.05, 0.085), xs=np.linspace(-0.019, 0.019, 20)):
    return [dict(y=y, x=float(x), vy=float(vy_of_x(x, y)), vx=0.0) for y in ys for x in xs]


def _measured(rows, mass_flux):
    cols = {k: np.array([r[k] for r in rows]) for k in ("y", "x", "vy")}
    return MeasuredData(meta={"mass_flux": mass_flux}, columns=cols)


def test_compare_recovers_a_known_relative_deviation():
    """A simulation 10 % faster everywhere than the data: Delta (eq. 13) is exactly 0.10 on every
    line and overall, and the m_dot deviation is the relative difference of the two fluxes."""
    ref = _rows(lambda x, y: -0.12 * (1 + 0.3 * np.cos(np.pi * x / 0.04)))
    sim = [dict(r, vy=1.1 * r["vy"]) for r in ref]
    out = diagnosis.compare(sim, 287.1, _measured(ref, 261.0))
    assert out["delta"] == pytest.approx(0.10, rel=1e-12)
    assert all(line["delta"] == pytest.approx(0.10, rel=1e-12) for line in out["lines"])
    assert out["mass_flux_rel_dev"] == pytest.approx((287.1 - 261.0) / 261.0, rel=1e-12)


def test_compare_interpolates_between_bins():
    """Measured points half-way between simulated bins of a linear profile: linear interpolation
    is exact, so Delta = 0 to round-off."""
    sim = _rows(lambda x, y: -0.1 - 2.0 * x)
    xs = np.linspace(-0.018, 0.018, 10)
    ref = _rows(lambda x, y: -0.1 - 2.0 * x, xs=xs)
    out = diagnosis.compare(sim, 100.0, _measured(ref, 100.0))
    assert out["delta"] < 1e-12


def test_camera_sample_noise_has_the_requested_size():
    """Relative Gaussian noise REL: the relative deviations of the sampled vy have standard
    deviation REL; with 4000 bins the estimate's own relative error is ~1/sqrt(2 * 4000) ~ 1.1 %,
    so 5 % is a safe tolerance."""
    rows = _rows(lambda x, y: -0.15, ys=np.linspace(0.01, 0.09, 200))
    cols, meta = diagnosis.camera_sample(rows, 261.0, 0.05, np.random.default_rng(3))
    rel = cols["vy"] / -0.15 - 1.0
    assert np.std(rel) == pytest.approx(0.05, rel=0.05)
    assert np.allclose(cols["vy_err"], 0.05 * 0.15)
    assert meta["mass_flux_err"] == pytest.approx(0.05 * 261.0)
    # the run's own batch error of m_dot and the weighing's are independent: they add in
    # quadrature (13.05 and 20 -> 23.88)
    _, meta = diagnosis.camera_sample(rows, 261.0, 0.05, np.random.default_rng(3),
                                      mass_flux_err=20.0)
    assert meta["mass_flux_err"] == pytest.approx(math.hypot(0.05 * 261.0, 20.0), rel=1e-12)
    # the run's own point noise adds to vy_err the same way, and leaves the values alone
    cols2, _ = diagnosis.camera_sample(rows, 261.0, 0.05, np.random.default_rng(3),
                                       run_noise=0.12)
    assert np.allclose(cols2["vy_err"], 0.13 * 0.15) and np.array_equal(cols2["vy"], cols["vy"])


def test_a_runs_own_noise_from_its_twin():
    """effects.pair_run_noise on two realisations of one profile, each with independent
    relative noise s = 3 % per bin: it returns s (the difference of two has sqrt(2) s).  Over
    2000 bins an rms has a relative sd of 1 / sqrt(2 x 2000) = 1.6 %: 5 %.  A bin either run
    left empty (NaN), or only one has, is left out."""
    from fempic.study.effects import pair_run_noise
    rng = np.random.default_rng(4)
    xs = np.linspace(-0.019, 0.019, 1000)
    v = -0.2 * (1.0 - 0.5 * (xs / 0.02) ** 2)
    a, b = (_rows(lambda x, y: np.interp(x, xs, v * (1.0 + 0.03 * rng.standard_normal(v.size))),
                  xs=xs) for _ in range(2))
    assert pair_run_noise(a, b) == pytest.approx(0.03, rel=0.05)
    holes = [dict(r, vy=np.nan) if i % 7 == 0 else r for i, r in enumerate(b)]
    kept = [i for i in range(len(a)) if i % 7]
    want = np.sqrt(np.mean([((a[i]["vy"] - b[i]["vy"]) / a[i]["vy"]) ** 2 for i in kept]) / 2)
    assert pair_run_noise(a, holes + [dict(y=0.3, x=0.0, vy=-1.0, vx=0.0)]) == \
        pytest.approx(want, rel=1e-12)
    assert pair_run_noise(a, []) == 0.0


def test_effects_map_to_case_keys_and_unknown_ones_are_refused():
    case = load_case("demos/cases/cylinder_small.toml")
    c2 = diagnosis.apply_effects(case, {"eps_cp": 0.62, "p_s": 8.0})
    assert c2.particles.eps_cp == 0.62 and c2.stress.p_s == 8.0
    c3 = diagnosis.apply_effects(case, {"side_wall_friction": 0.3})
    assert c3.walls.coeffs["mu_w"] == 0.3 and case.walls.coeffs["mu_w"] == 0.0
    c4 = diagnosis.apply_effects(case, {"frictional_stress": 30.0})
    assert c4.frictional.model == "coulomb" and c4.frictional.coeffs["angle_deg"] == 30.0
    assert c4.packing.coeffs["eps_sub"] == 0.8       # the Coulomb stress runs with it
    assert case.frictional.model == "none"
    assert diagnosis.apply_effects(case, {"frictional_stress": 0}).frictional.model == "none"
    with pytest.raises(CaseError, match="frictional.angle_deg"):
        diagnosis.apply_effects(case, {"frictional_stress": 120.0})
    with pytest.raises(CaseError, match="wall_friction_typo"):
        diagnosis.apply_effects(case, {"wall_friction_typo": 0.3})
    with pytest.raises(CaseError, match="walls.mu_w"):               # range-checked as the key
        diagnosis.apply_effects(case, {"side_wall_friction": -1.0})


# ---------------------------------------------------------------- the camera effects (eq. M1)

def test_camera_view_is_eq_M1_on_profiles_known_in_closed_form():
    """Eq. (M1) by hand.  A linear profile v = a + b x: its window mean is its value at the
    window's centre, so the camera reports S (a + b (x - X0)) exactly.  v = x^2: the mean over
    [x - W/2, x + W/2] is x^2 + W^2 / 12; the midpoint rule on n sub-samples gives
    x^2 + W^2 / 12 (1 - 1 / n^2), so the tolerance is W^2 / (12 n^2) (n = 41)."""
    from fempic.study.effects import camera_view
    xs = np.linspace(-0.02, 0.02, 81)
    x = np.linspace(-0.01, 0.01, 9)
    v = camera_view(xs, -0.2 + 3.0 * xs, x, scale=0.9, offset=0.002, window=0.004)
    assert v == pytest.approx(0.9 * (-0.2 + 3.0 * (x - 0.002)), rel=1e-12, abs=1e-14)
    W = 0.006
    q = camera_view(xs, xs ** 2, x, window=W)
    # the profile is linear between its bins: exact for x^2 up to the bins' own chord error,
    # h^2 / 6 for spacing h = 0.5 mm; add it to the tolerance
    assert np.max(np.abs(q - (x ** 2 + W ** 2 / 12))) < W ** 2 / (12 * 41 ** 2) + 0.0005 ** 2 / 6
    # bins without parcels (NaN, the obstacle) are left out of the mean; a window with none
    # of them reports NaN
    vn = np.where(np.abs(xs) < 0.003, np.nan, 1.0)
    seen = camera_view(xs, vn, np.array([0.0, 0.0035, 0.01]), window=0.002)
    assert np.isnan(seen[0]) and seen[1] == pytest.approx(1.0) and seen[2] == pytest.approx(1.0)


def test_measurement_effects_are_range_checked_and_leave_the_case_alone():
    from fempic.study.effects import split_effects
    case = load_case("demos/cases/cylinder_small.toml")
    assert diagnosis.apply_effects(case, {"piv_scale": 0.9}) == case
    solver, camera = split_effects({"piv_scale": 0.9, "p_s": 8})
    assert solver == {"p_s": 8.0} and camera == {"piv_scale": 0.9}
    with pytest.raises(CaseError, match="piv_window"):
        split_effects({"piv_window": -0.001})


# ---------------------------------------------------------------- the fit, on known responses

def _points(v_meas, err, ys=(0.045, 0.05), m_dot=100.0, m_err=1.0):
    """MeasuredData of two lines of len(v_meas) // 2 points each."""
    n = len(v_meas) // 2
    x = np.tile(np.linspace(-0.01, 0.01, n), 2)
    y = np.repeat(ys, n)
    return MeasuredData(meta={"mass_flux": m_dot, "mass_flux_err": m_err},
                        columns={"y": y, "x": x, "vy": np.asarray(v_meas, float),
                                 "vy_err": np.full(2 * n, err)})


def test_linear_fit_recovers_the_step_of_a_linear_response():
    """Data exactly on the line m0 + a (m1 - m0): the closed-form least squares gives a to
    round-off, and chi^2 there is 0.  The second line is held out, m_dot is in the fit."""
    v0 = -0.2 * np.ones(20)
    d = -0.05 * np.linspace(0.5, 1.5, 20)
    m0, m1 = fit.Model(v0, 100.0), fit.Model(v0 + d, 90.0)
    a = 0.37
    pts = fit.Points(_points(v0 + a * d, 0.002, m_dot=100.0 - 10.0 * a))
    assert pts.held_ys == [0.05] and pts.m_fit and pts.fit.sum() == 10
    for s_level in (0.0, 0.02):
        metric = fit.Metric(pts, 0.0, 0.0, s_level)
        a_fit, _ = fit.linear_fit(m0, m1, metric)
        assert a_fit == pytest.approx(a, rel=1e-12)
        model = fit.Model(v0 + a_fit * d, 100.0 - 10.0 * a_fit)
        assert metric.chi2(model) == pytest.approx(0.0, abs=1e-18)


def test_a_minimum_that_the_runs_noise_does_not_bound_on_one_side_is_not_a_bracket():
    """refine.unresolved_side on a response linear in u with the data at u = 0: chi^2(u) =
    A u^2, A = 20 (10 fit points, each 0.004 per unit u against sigma = sqrt(0.002^2 +
    (0.01 * 0.2)^2)), and a run's chance in chi^2 from its own noise (half of C) sd =
    sqrt(4 * chi2 / 2 - 2 * 10 / 4).  With runs at 0.5, 0.6 and 2 and the minimum placed at
    0.55 (chi^2 6.05), the run at 2 lies 74 above it, 6 of its sd (12.4): resolved; the runs at
    0.6 (+1.15, sd 3.1) and 0.5 (below) are not, and no run below 0.5 is: the minimum may lie
    further down, and the run to make is the one at 2 mirrored about 0.55, -0.9.  A run at
    -1.5 (+39, sd 9.2) bounds that side too: no run is asked for; nor where the runs' own noise
    (s_sim 0.2: sd 4.5 against chi^2 differences below 0.4) leaves every run within it."""
    v = -0.2 * np.ones(20)
    d = 0.004 * np.ones(20)
    for s_sim, us, want in ((0.01, (0.5, 0.6, 2.0), -0.9), (0.01, (-1.5, 0.6, 2.0), None),
                            (0.2, (0.5, 0.6, 2.0), None)):
        pts = fit.Points(_points(v, 0.002))
        metric = fit.Metric(pts, s_sim, 0.0, 0.0)
        evals = [(u, fit.Model(v + u * d, 100.0)) for u in us]
        c = metric.chi2(fit.Model(v + 0.55 * d, 100.0))
        if s_sim == 0.01:
            assert c == pytest.approx(20 * 0.55 ** 2, rel=1e-9)
        got = refine.unresolved_side(evals, metric, 0.55, c, tol=0.05)
        assert got == (None if want is None else pytest.approx(want, abs=1e-12)), (s_sim, us)


def test_the_chance_in_chi2_from_the_models_own_noise():
    """fit.chi2_noise_var against Monte Carlo: 40 points, P = C^-1 of a diagonal-plus-level
    covariance, model noise S (a third of C's diagonal plus the level mode), a fixed miss r0.
    Over 20000 draws e ~ N(0, S) the variance of (r0 + e)' P (r0 + e) is the closed form
    4 r0'PSPr0 + 2 tr((PS)^2); the estimate from an observed miss r0 + e is unbiased: its
    mean over the draws is the same.  The sample variance of 20000 draws has a relative error
    of ~sqrt(2 / 20000) (1 %) for Gaussian data and a few % for chi^2's skew: 5 %."""
    rng = np.random.default_rng(11)
    n = 40
    v = 0.1 + rng.random(n)
    d_data, d_sim, g = (0.02 * v) ** 2, (0.012 * v) ** 2, 0.01 * v
    C = np.diag(d_data + d_sim) + np.outer(g, g)
    S = np.diag(d_sim) + np.outer(g, g)
    P = np.linalg.inv(C)
    r0 = 0.05 * v * rng.standard_normal(n)
    e = rng.multivariate_normal(np.zeros(n), S, size=20000)
    r = r0 + e
    chi2 = np.einsum("ki,ij,kj->k", r, P, r)
    exact = fit.chi2_noise_var(P, S, r0, observed=False)
    assert np.var(chi2) == pytest.approx(exact, rel=0.05)
    est = np.mean([fit.chi2_noise_var(P, S, ri) for ri in r[:2000]])
    assert est == pytest.approx(exact, rel=0.05)


def test_the_stderr_covers_data_that_carry_the_flows_own_fluctuations():
    """fit.stderr_of against Monte Carlo, on a response linear in u (truth u = 0.3) fitted as
    the diagnosis fits a cause: the piecewise-linear model through runs at u = 0, 0.25, 0.5,
    Birge-scaled, its seed part from two pairs (the base and its re-seed, two runs at the
    fitted value).  Every run, and the data (one realisation averaged over the same time:
    F = 1), carries 1 % independent point noise and a fluctuation along the response itself,
    sd 0.05 in u: the noise that no diagonal error holds.  The data add 2 % camera noise.
    Over 1000 draws the truth must lie within 2 stderr at least 0.85 + 3 x 0.011 = 0.883 of
    the time: issue 17's coverage goal beyond the binomial sd of 1000 draws.  Without the
    data's own part (F = 0) the same fits cover 0.85: short of it."""
    from fempic.study.effects import EFFECTS
    e = EFFECTS["side_wall_friction"]           # linear in u: u is the value
    assert not e.log
    rng = np.random.default_rng(7)
    xs = np.linspace(-1.0, 1.0, 10)
    v0 = np.tile(-0.2 * (1 - 0.3 * xs ** 2), 2)
    J = np.tile(0.05 * (1 - 0.3 * xs ** 2) * (1 + 0.5 * xs), 2)     # dv/du

    def run(u):
        return fit.Model(v0 + (u + 0.05 * rng.standard_normal()) * J
                         + 0.01 * np.abs(v0) * rng.standard_normal(v0.size), 100.0)

    covered = {0.0: 0, 1.0: 0}
    n = 1000
    for _ in range(n):
        pts = fit.Points(_points(run(0.3).v + 0.004 * rng.standard_normal(v0.size), 0.004))
        base, reseed = run(0.0), run(0.0)
        metric = fit.Metric(pts, fit.s_sim_pooled([[base, reseed]], pts), 0.0, 0.0)
        evals = [(0.0, base), (0.25, run(0.25)), (0.5, run(0.5))]
        u, c2 = fit.model_minimum(evals, metric, 0.0, 1.0)
        birge = max(1.0, c2 / (int(pts.fit.sum()) + int(pts.m_fit) - 1))
        devs = [(metric.vec(b) - metric.vec(a)) / math.sqrt(2)
                for a, b in ((base, reseed), (run(u), run(u)))]
        for F in covered:
            covered[F] += abs(u - 0.3) <= 2 * fit.stderr_of(e, u, evals, metric, birge, devs, F)
    assert covered[1.0] / n >= 0.883, covered
    assert covered[0.0] < covered[1.0], covered


def test_chi2_counts_the_flux_level_as_one_correlated_mode():
    """chi^2 = r' C^-1 r with C = D + g g' (Sherman-Morrison), against the dense inverse; and
    what the level mode is for: a model 1 % off everywhere, m_dot included, is about 1 sigma off
    at each of the 10 fit points and m_dot with independent errors (chi^2 ~ 9), but only a
    1 % / 2 % = 0.5 sigma shift of the level (chi^2 < 0.25) when the level is known to 2 %."""
    v = -0.2 * np.linspace(0.8, 1.2, 20)
    pts = fit.Points(_points(v, 0.002, m_dot=100.0, m_err=1.0))
    off = fit.Model(1.01 * v, 101.0)
    for s_level in (0.0, 0.02):
        metric = fit.Metric(pts, 0.005, 0.0, s_level)
        r = metric.vec(off)
        C = np.diag(metric.d) + np.outer(metric.g, metric.g)
        assert metric.chi2(off) == pytest.approx(r @ np.linalg.solve(C, r), rel=1e-10)
    free = fit.Metric(pts, 0.0, 0.0, 0.0).chi2(off)
    by_hand = np.sum((0.01 * v[pts.fit] / 0.002) ** 2) + (1.0 / 1.0) ** 2
    assert free == pytest.approx(by_hand, rel=1e-12)
    # with the level known to 2 %, the same 1 % shift costs little: the pure level mode r = 0.01 g
    # / 0.02 has chi^2 = 0.25 * g'C^-1 g = 0.25 * G / (1 + G), G = g'D^-1 g, which is < 0.25
    lev = fit.Metric(pts, 0.0, 0.0, 0.02).chi2(off)
    assert lev < 0.25 and lev < free / 30


def test_the_point_noise_follows_each_bins_own_spread(tmp_path):
    """A stagnant cap fluctuates more, relative to its speed, than the free stream.  Two lines
    of 20 bins, v = -0.2 m/s, each run's seed noise 1 % of v, except 5 % in the two bins of each
    line next to the centre.  The runs' profiles.csv give each bin's time spread in proportion
    (vy_std).  `noise_shape` reads w = 1 and 5 from them.  The scale s pooled from one seed pair
    with that shape gives standardised residuals of unit variance in both kinds of bin.  A
    single pooled s (w = 1) would weigh the cap as if it were as steady as the rest, and its
    residuals there would have variance 25 / 3.4 = 7.4 (3.4: the mean of rel^2 in 1e-4).

    Tolerances: 2000 draws give each variance to +-0.05 in the cap (4000 samples, the fit
    line's two bins) and the free stream (36000).  The scale comes from 40 points of one
    pair, so 1 / s_hat^2 has mean 40 / 38 = 1.05: 0.85-1.25 holds both."""
    from fempic.observe.measured import write_measured
    x = np.linspace(-0.019, 0.019, 20)
    rel = np.where(np.abs(x) < 0.002, 0.05, 0.01)
    ys = (0.045, 0.05)
    dirs = []
    for k in range(2):
        d = tmp_path / f"run{k}"
        d.mkdir()
        write_measured(d / "profiles.csv", {
            "y": np.repeat(ys, 20), "x": np.tile(x, 2), "vy": np.full(40, -0.2),
            "vx": np.zeros(40), "vy_std": np.tile(0.2 * rel * (1 + 0.05 * k), 2)},
            {"mass_flux": 100.0})
        dirs.append(d)
    pts = fit.Points(MeasuredData(meta={"mass_flux": 100.0}, columns={
        "y": np.repeat(ys, 20), "x": np.tile(x, 2), "vy": np.full(40, -0.2)}), hold_out=[0.05])
    w = fit.noise_shape(dirs, pts)
    cap = np.tile(np.abs(x) < 0.002, 2)
    assert w[cap] == pytest.approx(5.0, rel=1e-9) and w[~cap] == pytest.approx(1.0, rel=1e-9)
    rng = np.random.default_rng(11)
    z = {True: [], False: []}
    z1 = {True: [], False: []}
    for _ in range(2000):
        a, b = (fit.Model(pts.v * (1 + rel[np.tile(np.arange(20), 2)] * rng.normal(size=40)),
                          100.0) for _ in range(2))
        for shape, store in ((w, z), (None, z1)):
            s = fit.s_sim_pooled([[a, b]], pts, shape)
            metric = fit.Metric(pts, s * (w if shape is not None else 1.0), 0.0, 0.0)
            r = (metric.vec(a) / np.sqrt(metric.d))[:-1]      # the last: m_dot
            for c in (True, False):
                store[c].append(r[cap[pts.fit] == c])
    for c in (True, False):
        assert 0.85 < np.var(np.concatenate(z[c])) < 1.25
    assert np.var(np.concatenate(z1[True])) > 5.0      # the single pooled s: the cap misweighed


def test_free_directions_are_fitted_in_closed_form():
    """Metric.with_free on a known response: a model that misses the data by exactly
    1.5 J1 - 0.7 J2 (J1, J2 two free directions; m_dot included) has chi^2 0 to round-off and
    shift (-1.5, 0.7); with J1 alone free, chi^2 is the dense C^-1 least-squares residual of
    r on J1 (an independent solve), and `dot` is the metric projected off J1 (J1 has no norm)."""
    rng = np.random.default_rng(0)
    v = -0.2 * np.linspace(0.8, 1.2, 20)
    pts = fit.Points(_points(v, 0.002, m_dot=100.0, m_err=1.0))
    metric = fit.Metric(pts, 0.005, 0.0, 0.02)
    n = int(pts.fit.sum())
    j1, j2 = rng.normal(size=n + 1) * 0.01, rng.normal(size=n + 1) * 0.01
    r = 1.5 * j1 - 0.7 * j2
    model = fit.Model(pts.v.copy(), pts.m_dot + r[-1])
    model.v[pts.fit] += r[:-1]
    both = metric.with_free([j1, j2])
    assert both.chi2(model) == pytest.approx(0.0, abs=1e-9 * metric.chi2(model))
    assert both.shift(model) == pytest.approx([-1.5, 0.7], rel=1e-9)
    one = metric.with_free([j1])
    C = np.diag(metric.d) + np.outer(metric.g, metric.g)
    Ci = np.linalg.inv(C)
    b = (j1 @ Ci @ r) / (j1 @ Ci @ j1)
    res = r - b * j1
    assert one.chi2(model) == pytest.approx(res @ Ci @ res, rel=1e-9)
    assert one.dot(j1, j1) == pytest.approx(0.0, abs=1e-9 * metric.dot(j1, j1))


def test_points_hold_out_and_its_errors():
    pts = fit.Points(_points(-0.2 * np.ones(20), 0.002), hold_out=[0.045])
    assert pts.held_ys == [0.045] and not pts.fit[:10].any() and pts.fit[10:].all()
    v = -0.2 * np.ones(20)
    v[3] = np.nan                                   # a missing PIV vector is left out
    assert fit.Points(_points(v, 0.002)).v.size == 19
    with pytest.raises(ValueError, match="every line held out"):
        fit.Points(_points(-0.2 * np.ones(20), 0.002), hold_out=[0.045, 0.05])
    with pytest.raises(ValueError, match="no measured line"):
        fit.Points(_points(-0.2 * np.ones(20), 0.002), hold_out=[0.07])


def test_held_out_lines_are_two_filter_lengths_from_the_fit():
    """The hold-out rule on the shipped cases' lines: cylinder_small's 45, 50, 55 and 85 mm
    with a 4 mm filter (min gap 8 mm) hold out 85 mm alone (50 mm lies 5 mm from two fit
    lines); the DEM case's four lines 16 mm apart with a 6 mm filter hold out every second;
    lines all within the gap hold out none (m_dot is held out instead)."""
    def data(ys):
        n = 4
        return MeasuredData(meta={"mass_flux": 100.0}, columns={
            "y": np.repeat(ys, n), "x": np.tile(np.linspace(-0.01, 0.01, n), len(ys)),
            "vy": np.full(n * len(ys), -0.2)})
    p = fit.Points(data([0.050, 0.055, 0.045, 0.085]), min_gap=0.008)
    assert p.held_ys == [0.085] and p.gap == pytest.approx(0.030) and p.m_fit
    p = fit.Points(data([0.165, 0.117, 0.101, 0.085]), min_gap=0.012)
    assert sorted(p.held_ys) == [0.101, 0.165] and p.gap == pytest.approx(0.016)
    p = fit.Points(data([0.045, 0.050, 0.055]), min_gap=0.008)
    assert p.held_ys == [] and not p.m_fit and "m_dot held out" in p.rule


def test_a_bin_the_model_leaves_empty_is_a_miss():
    """Delta of the gain (eq. 13): 20 data bins, one below 5 % of the median speed (excluded,
    counted); a model 10 % fast everywhere but empty (NaN) in 2 bins where the data flow: those
    count as 100 % misses, so Delta = sqrt((17 * 0.1^2 + 2 * 1^2) / 19)."""
    v = np.full(20, -0.2)
    v[0] = -0.005                                   # below the floor
    pts = fit.Points(_points(v, 0.002))
    m = fit.Model(1.1 * pts.v, 100.0)
    m.v[[5, 6]] = np.nan
    d = fit.delta_detail(m, pts, np.ones(pts.v.size, bool))
    assert d["n_missed"] == 2 and d["n_excluded"] == 1 and d["n_used"] == 19
    assert d["delta"] == pytest.approx(np.sqrt((17 * 0.01 + 2) / 19), rel=1e-12)


def test_the_gain_without_held_out_lines():
    """The gain's held-out figure (what step 5's held-out test compares): with every line one
    group nothing is held out, so m_dot, which the fit then does not use, is: |m / m_meas - 1|
    (here 110 / 100 - 1 = 0.1 before, 0 after); without a measured m_dot there is no held-out
    figure at all, and so no held-out test."""
    from fempic.study.diagnosis import _gain
    v = -0.2 * np.ones(20)
    pts = fit.Points(_points(v, 0.002, m_dot=100.0), min_gap=0.008)     # lines 5 mm apart
    assert not pts.m_fit and not (~pts.fit).any()
    g = _gain(fit.Model(v, 110.0), fit.Model(v, 100.0), pts)
    assert g["held_out_delta_before"] == pytest.approx(0.1, rel=1e-12)
    assert g["held_out_delta_after"] == 0.0
    no_m = MeasuredData(meta={}, columns=dict(_points(v, 0.002).columns))
    g = _gain(fit.Model(v, 110.0), fit.Model(v, 100.0), fit.Points(no_m, min_gap=0.008))
    assert "held_out_delta_before" not in g and g["delta_before"] == 0.0


# ---------------------------------------------------------------- hidden effects, end to end
# Synthetic data with one hidden effect each (or none), made with another particle seed than
# the diagnosis' own runs (7 against the case's 1: the data's run-to-run noise is not the
# model's), 2 % camera noise; the diagnosis is not told which effect, nor its kind, and tries
# every candidate that applies (12).  Tiny case: 0.1 s, last 0.05 s, 4 mm cells (~14 s a run);
# all diagnoses share one runs directory, so the base, re-seed and probe runs are made once.
# Two effects hidden together: the mu_w = 0.3 run seen through a camera offset by 2 mm
# (another noise draw).

TINY_DIAG = ["time.end=0.1", "time.sample_window=0.05", "mesh.size=0.004"]
HIDDEN = {"none": {}, "p_s=10": {"p_s": 10.0},
          "side_wall_friction=0.3": {"side_wall_friction": 0.3},
          "granular_rheology=0.3": {"granular_rheology": 0.3},
          "piv_scale=0.85": {"piv_scale": 0.85}}


@pytest.fixture(scope="module")
def hidden(tmp_path_factory):
    from fempic.study import runner
    from fempic.study.effects import split_effects
    out = tmp_path_factory.mktemp("diag")
    case = load_case("demos/cases/cylinder_small.toml", TINY_DIAG)
    truth = apply_overrides(case, {"particles.seed": 7})
    jobs = [(diagnosis.apply_effects(truth, eff), out / "truth" / name)
            for name, eff in HIDDEN.items()]
    runs = runner.run_many(jobs, log=lambda s: None)
    data = {}
    for (name, eff), r in zip(HIDDEN.items(), runs):
        rows = diagnosis.profile_rows(Path(r["run_dir"]))
        cols, meta = diagnosis.camera_sample(rows, r["m_dot"], 0.02, np.random.default_rng(5),
                                             camera=split_effects(eff)[1],
                                             mass_flux_err=r["m_dot_err"],
                                             averaging_time=r["averaging_time"])
        data[name] = MeasuredData(meta=meta, columns=cols)
        if name == "side_wall_friction=0.3":
            cols, meta = diagnosis.camera_sample(rows, r["m_dot"], 0.02,
                                                 np.random.default_rng(6),
                                                 camera={"piv_offset": 0.002},
                                                 mass_flux_err=r["m_dot_err"],
                                                 averaging_time=r["averaging_time"])
            data["side_wall_friction=0.3+piv_offset=0.002"] = MeasuredData(meta=meta,
                                                                           columns=cols)
    return case, data, out


def _diagnose(hidden, name):
    """One run per model evaluation (`--ensemble 1`): the ensemble has its own test below;
    with 2 % data one run's noise is at most 1.6x the data's here, and the metric counts it."""
    case, data, out = hidden
    return diagnosis.diagnose(case, data[name], out / name, refine=2, max_runs=2,
                              runs_dir=out / "runs", log=lambda s: None, ensemble=1)


def test_no_hidden_effect_gives_no_cause(hidden):
    """The false-positive control: data from the case as given (another seed, noise): no
    candidate may beat the case by more than chance allows over 12 candidates (chi^2 gain below
    chi2.isf(0.01 / 12, 1) = 11.2), so the cause is "none" and Delta stays at the noise (~2 %)."""
    rep = _diagnose(hidden, "none")
    print("\n", {c["name"]: round(c["chi2"], 1) for c in rep["candidates"]}, rep["base"]["chi2"])
    assert rep["cause"] == "none", rep["candidates"][0]
    assert rep["gain"]["delta_before"] < 0.04          # 2 % noise and ~1 % seed noise


def test_hidden_parameter_mis_set_is_found(hidden):
    """p_s = 10 hidden (the case says 100: the paper's Table 4 mis-set): the diagnosis names
    p_s, fits it within 3 stderr of the truth or 30 % (the log-scaled search is coarse at
    2 refining runs), and the held-out lines' Delta falls to the noise level."""
    rep = _diagnose(hidden, "p_s=10")
    f = rep["fitted"].get("p_s")
    print("\n", rep["cause"], rep["fitted"], rep["gain"], rep["confounded_with"])
    assert rep["cause"] == "p_s" or "p_s" in rep["confounded_with"], rep["candidates"][:3]
    assert rep["cause"] == "p_s"
    assert abs(f["value"] - 10.0) < max(3 * f["stderr"], 3.0)
    g = rep["gain"]
    assert g["held_out_delta_after"] < 0.04 < g["held_out_delta_before"]


def test_missing_physics_is_found_and_fitted(hidden):
    """Front/back wall friction mu_w = 0.3 hidden (the case has none: missing physics): the
    diagnosis names side_wall_friction and fits mu_w to within 10 % (a relative bound, not
    3 stderr: at a third of the flux the flow is intermittent, and the run-to-run noise at
    the fit is larger than the base's that the stderr counts); Delta on the held-out line
    falls from ~180 % to below 12 % (the runs' own noise at mu_w 0.3 is ~10 %)."""
    rep = _diagnose(hidden, "side_wall_friction=0.3")
    print("\n", rep["cause"], rep["fitted"], rep["gain"])
    assert rep["cause"] == "side_wall_friction", rep["candidates"][:3]
    assert rep["fitted"]["side_wall_friction"]["value"] == pytest.approx(0.3, rel=0.1)
    g = rep["gain"]
    assert g["held_out_delta_before"] > 1.0 and g["held_out_delta_after"] < 0.12


def test_a_hidden_granular_rheology_is_named_and_its_mu_s_recovered(hidden):
    """The dense granular rheology mu(I) hidden with mu_s = 0.3 (mu_2, I_0 the glass beads';
    the case has no frictional stress: missing physics; the flux halves): the diagnosis names
    granular_rheology (the candidate it can be confused with is the Coulomb bed,
    frictional_stress, the same pressure-proportional yield without the rate dependence:
    docs/diagnosis.md), and fits mu_s to within 10 % (the relative bound of the other
    physics effect, for the same reason: at half the flux the run-to-run noise at the fit is
    larger than the base's); Delta on the held-out line falls from ~80 % to below 10 % (the
    data's noise, 2 %, plus the runs' at mu_s 0.3)."""
    rep = _diagnose(hidden, "granular_rheology=0.3")
    print("\n", rep["cause"], rep["fitted"], rep["gain"],
          [(c["name"], round(c["chi2"], 1)) for c in rep["candidates"][:3]])
    assert rep["cause"] == "granular_rheology", rep["candidates"][:3]
    assert rep["fitted"]["granular_rheology"]["value"] == pytest.approx(0.3, rel=0.1)
    g = rep["gain"]
    assert g["held_out_delta_before"] > 0.5 and g["held_out_delta_after"] < 0.10


def test_measurement_effect_is_found_without_a_run(hidden):
    """The camera's velocity factor off by 0.85 hidden: the simulation is right, the data are
    not.  The diagnosis names piv_scale (kind measurement, fitted on the base run alone) within
    3 stderr or 2 % of 0.85; m_dot, which the camera does not see, is what tells it from a
    slower flow."""
    rep = _diagnose(hidden, "piv_scale=0.85")
    print("\n", rep["cause"], rep["fitted"], rep["gain"], rep["confounded_with"])
    assert rep["cause"] == "piv_scale", rep["candidates"][:3]
    f = rep["fitted"]["piv_scale"]
    assert abs(f["value"] - 0.85) < max(3 * f["stderr"], 0.017)
    assert rep["candidates"][0]["kind"] == "measurement" and rep["candidates"][0]["runs"] == 0
    assert rep["gain"]["held_out_delta_after"] < 0.04


def test_two_hidden_effects_are_named_one_after_the_other(hidden):
    """Front/back-wall friction mu_w = 0.3 (missing physics) and a camera offset of 2 mm (a
    measurement effect) hidden together; the diagnosis with max_causes = 3 sets each cause it
    names and diagnoses again, the causes already set free along their responses: it names
    both (in either order), each within 3 stderr of its truth or the single-effect tests'
    tolerance (10 % for mu_w; for the offset a tenth of a 4 mm cell), then stops at "none";
    the second cause lowers the held-out Delta further, and with both set it is below the
    single-effect test's 12 % (the runs' own noise at mu_w 0.3 is ~10 %).  Candidates: three
    that move the flux level or the profile's shape (p_s, eps_cp, side_wall_friction) and the
    camera's three.  The first step cannot fit (the second effect is still in the data), so
    every one-sided candidate gets its other side's run (step 4): beta, r_t and the other four
    would only cost runs here."""
    case, data, out = hidden
    names = ["p_s", "eps_cp", "side_wall_friction", "piv_scale", "piv_offset", "piv_window"]
    rep = diagnosis.diagnose_causes(case, data["side_wall_friction=0.3+piv_offset=0.002"],
                                    out / "two", max_causes=3, names=names, refine=2,
                                    max_runs=2, runs_dir=out / "runs", log=lambda s: None,
                                    ensemble=1)
    named = {c["name"]: c for c in rep["causes"]}
    print("\n", [(c["name"], c["value"], c["stderr"], c["gain"]) for c in rep["causes"]],
          rep["gain_all"])
    assert set(named) == {"side_wall_friction", "piv_offset"} and rep["stopped"] == "none", \
        rep["causes"]
    assert rep["cause"] == rep["causes"][0]["name"]
    for name, truth, tol in (("side_wall_friction", 0.3, 0.03), ("piv_offset", 0.002, 0.0004)):
        c = named[name]
        assert abs(c["value"] - truth) < max(3 * c["stderr"], tol), c
    second = rep["causes"][1]["gain"]
    assert second["held_out_delta_after"] < second["held_out_delta_before"]
    assert rep["gain_all"]["held_out_delta_after"] < 0.12
    assert "Causes, one after the other" in diagnosis.report_md(rep, "case.toml")


def test_the_models_discretisation_error_is_not_a_cause(hidden, tmp_path):
    """Data the diagnosis' own discretisation did not make: runs on a 2.5 mm mesh with half the
    time step and another seed (77), with no effect and with mu_w = 0.3, diagnosed on the
    4 mm case with --resolution-check 1.6 (its base run again at 2.5 mm, dt / 1.6; the
    difference a free direction).  Without the check the no-effect data are given a cause
    (diameter, held-out Delta 0.161 -> 0.072: benchmarks/diagnosis_fine_data.py); with it the
    cause is "none", and mu_w is named within 3 stderr or 10 % of 0.3.  The no-effect data are
    diagnosed with every candidate; the mu_w data without the four solver candidates that
    score worst on them with every candidate (beta, frictional_stress, eps_cp, r_n: chi^2
    1435-2057 against side_wall_friction's 122 and the case's 2075): nothing fits within the
    runs' noise there, so step 4 refines every candidate in turn, and those four only cost
    runs (ten of the 22 refining runs)."""
    from fempic.study import runner
    case, _, out = hidden
    fine = apply_overrides(case, {"mesh.size": 0.0025, "time.dt": 2.5e-4,
                                  "particles.seed": 77})
    sets = {"none": {}, "side_wall_friction=0.3": {"side_wall_friction": 0.3}}
    runs = runner.run_many([(diagnosis.apply_effects(fine, e), tmp_path / n)
                            for n, e in sets.items()], log=lambda s: None)
    names = {"none": None, "side_wall_friction=0.3": [
        "p_s", "r_t", "diameter", "side_wall_friction", "granular_rheology", "piv_scale",
        "piv_offset", "piv_window"]}
    reps = {}
    for n, r in zip(sets, runs):
        cols, meta = diagnosis.camera_sample(diagnosis.profile_rows(Path(r["run_dir"])),
                                             r["m_dot"], 0.02, np.random.default_rng(9),
                                             mass_flux_err=r["m_dot_err"],
                                             averaging_time=r["averaging_time"])
        reps[n] = diagnosis.diagnose(case, MeasuredData(meta=meta, columns=cols),
                                     tmp_path / f"d_{n}", names=names[n], refine=2,
                                     max_runs=2, runs_dir=out / "runs", log=lambda s: None,
                                     resolution_check=1.6)
    print("\n", {n: (r["cause"], r["fitted"], r["noise"]["discretisation"])
                 for n, r in reps.items()})
    assert reps["none"]["cause"] == "none", reps["none"]["candidates"][:3]
    assert reps["none"]["noise"]["discretisation"]["delta"] > 0.05     # there is one to count
    f = reps["side_wall_friction=0.3"]["fitted"]["side_wall_friction"]
    assert abs(f["value"] - 0.3) < max(3 * f["stderr"], 0.03), f


def test_diagnose_command_writes_the_interface_files(hidden, tmp_path):
    """`fempic diagnose` end to end (the runs shared with the tests above through --runs):
    diagnosis.json with the keys of interfaces.md, diagnosis.md, the two plots; exit 0."""
    import json
    from fempic.cli import main
    case, data, out = hidden
    csv = tmp_path / "scaled.csv"
    data["piv_scale=0.85"].write(csv)
    sets = [a for kv in TINY_DIAG for a in ("--set", kv)]
    d = tmp_path / "diag"
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(csv),
                 "--refine", "2", "--max-runs", "2", "--runs", str(out / "runs"),
                 "--out", str(d)]) == 0
    rep = json.loads((d / "diagnosis.json").read_text())
    assert {"cause", "fitted", "gain", "candidates", "confounded_with"} <= set(rep)
    assert set(rep["gain"]) == {"delta_before", "delta_after", "held_out_delta_before",
                                "held_out_delta_after", "held_out_points"}
    # the held-out line is two filter lengths (2 x 4 mm) from every fit line: 0.085 only
    assert rep["data"]["held_out_lines"] == [0.085] and rep["data"]["held_out_gap"] >= 0.008
    assert rep["cause"] == "piv_scale" and "piv_scale" in rep["fitted"]
    assert [c["rank"] for c in rep["candidates"]] == list(range(1, len(rep["candidates"]) + 1))
    assert {c["kind"] for c in rep["candidates"]} == {"parameter", "physics", "measurement"}
    assert "Cause: piv_scale" in (d / "diagnosis.md").read_text()
    assert [c["name"] for c in rep["causes"]] == ["piv_scale"] and rep["stopped"] == "max_causes"
    assert (d / "diagnosis.png").stat().st_size > 0 and (d / "candidates.png").stat().st_size > 0
    # a candidate name that is not an effect is refused with the allowed ones (exit 2)
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(csv),
                 "--candidates", "p_s,wall_typo", "--out", str(tmp_path / "bad")]) == 2
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(csv),
                 "--max-causes", "0", "--out", str(tmp_path / "bad")]) == 2
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(csv),
                 "--resolution-check", "1", "--out", str(tmp_path / "bad")]) == 2
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(csv),
                 "--max-window", "0", "--out", str(tmp_path / "bad")]) == 2
    # data whose averaging time is no time are refused before any run, naming the key
    bad = tmp_path / "bad_time.csv"
    MeasuredData(meta={**data["piv_scale=0.85"].meta, "averaging_time": -1.0},
                 columns=data["piv_scale=0.85"].columns).write(bad)
    assert main(["diagnose", "demos/cases/cylinder_small.toml", *sets, "--measured", str(bad),
                 "--out", str(tmp_path / "bad")]) == 2


def test_the_diagnose_demo_is_the_diagnosis(hidden, tmp_path):
    """demos/diagnose.py as a user runs it (`python demos/diagnose.py --effect p_s=10
    --candidates p_s --refine 0 --max-runs 0`): its case, data seed, camera noise and noise
    seed are the fixture's, so its data are the fixture's p_s = 10 data, and the fixture's
    runs (copied into its output folder, where the tests before it made them) are reused.
    Reference: the library's diagnosis of the same data with the same options, made first
    into the same runs folder (its one new run, the cause's re-seed, is then the demo's too):
    the demo must name the same cause with the same fitted value and stderr (to round-off),
    p_s, with the held-out Delta falling, and write diagnosis.json, diagnosis.md and the two
    figures."""
    import json
    import shutil
    import subprocess
    import sys
    case, data, out = hidden
    demo = tmp_path / "demo"
    shutil.copytree(out / "truth" / "p_s=10", demo / "truth")
    for d in ("base", "base_seed2", "p_s=30"):          # made by the tests above, if run
        if (out / "runs" / d).is_dir():
            shutil.copytree(out / "runs" / d, demo / "runs" / d)
    ref = diagnosis.diagnose_causes(case, data["p_s=10"], tmp_path / "ref", max_causes=1,
                                    names=["p_s"], refine=0, max_runs=0,
                                    runs_dir=demo / "runs", log=lambda s: None)
    subprocess.run([sys.executable, "demos/diagnose.py", "--effect", "p_s=10", "--candidates",
                    "p_s", "--refine", "0", "--max-runs", "0", "--out", str(demo)],
                   check=True, capture_output=True)
    rep = json.loads((demo / "diagnosis.json").read_text())
    assert rep["cause"] == ref["cause"] == "p_s"
    got, want = rep["fitted"]["p_s"], ref["fitted"]["p_s"]
    assert got["value"] == pytest.approx(want["value"], rel=1e-9)
    assert got["stderr"] == pytest.approx(want["stderr"], rel=1e-6)
    assert rep["gain"]["held_out_delta_after"] < rep["gain"]["held_out_delta_before"]
    for f in ("hidden.csv", "diagnosis.md", "diagnosis.png", "candidates.png"):
        assert (demo / f).stat().st_size > 0, f


def test_a_candidate_whose_runs_fail_is_dropped_and_reported(hidden, tmp_path):
    """The p_s probe made to fail (both tries): the diagnosis goes on with the other
    candidates, names p_s in failed_runs and in diagnosis.md, and ranks no p_s.  The other runs
    are the ones the tests above made (copied, so theirs stay as they are)."""
    import shutil
    from fempic.errors import SolverError
    from fempic.study import runner
    case, data, out = hidden
    runs_dir = tmp_path / "runs"
    if (out / "runs").is_dir():
        shutil.copytree(out / "runs", runs_dir)
    for d in runs_dir.glob("p_s=*"):
        shutil.rmtree(d)
    real, tried = runner.runner(reuse=True), []

    def run(c, d):
        if Path(d).name.startswith("p_s="):
            tried.append(c.particles.seed)
            raise SolverError("gas pressure solve diverged (made to fail)")
        return real(c, d)
    rep = diagnosis.diagnose(case, data["none"], tmp_path / "o", run=run, refine=0,
                             max_runs=0, runs_dir=runs_dir, log=lambda s: None)
    assert tried == [case.particles.seed, case.particles.seed + runner.RETRY_SEED_OFFSET]
    assert "made to fail" in rep["failed_runs"]["p_s"]
    names = [c["name"] for c in rep["candidates"]]
    assert "p_s" not in names and "eps_cp" in names
    assert "- p_s: " in diagnosis.report_md(rep, "case.toml")


def test_a_refining_run_that_fails_ends_the_refinement(hidden, tmp_path):
    """p_s = 10 hidden, p_s the only candidate, its refining run and the cause's re-seed made
    to fail (both tries): the refinement stops at the base and probe runs (the fit is the line
    through them),
    the diagnosis goes on to its decision and names the failed runs; nothing is run for real
    (the base and probe are the tests' above, copied)."""
    import shutil
    from fempic.errors import SolverError
    from fempic.study import runner
    case, data, out = hidden
    runs_dir = tmp_path / "runs"
    for d in ("base", "base_seed2", "p_s=30"):
        if (out / "runs" / d).is_dir():
            shutil.copytree(out / "runs" / d, runs_dir / d)
    real = runner.runner(reuse=True)

    def run(c, d):
        if Path(d).name.startswith("p_s=") and Path(d).name != "p_s=30":
            raise SolverError("packing Newton diverged (made to fail)")
        return real(c, d)
    rep = diagnosis.diagnose(case, data["p_s=10"], tmp_path / "o", run=run, names=["p_s"],
                             refine=1, max_runs=1, runs_dir=runs_dir, log=lambda s: None)
    (c,) = rep["candidates"]
    assert c["name"] == "p_s" and c["refined"] is True and c["runs"] == 1
    assert any(k.startswith("p_s=") and "made to fail" in v
               for k, v in rep["failed_runs"].items()), rep["failed_runs"]
    # the fit is the straight line through the base and the probe: the screening's (refine 0),
    # to the minimiser's tolerance
    rep0 = diagnosis.diagnose(case, data["p_s=10"], tmp_path / "o0", run=run, names=["p_s"],
                              refine=0, max_runs=0, runs_dir=runs_dir, log=lambda s: None)
    assert c["fitted"]["p_s"]["value"] == pytest.approx(
        rep0["candidates"][0]["fitted"]["p_s"]["value"], rel=1e-4)


def test_candidates_follow_the_case():
    """Which candidates apply, and where each search starts: the paper's case has every
    parameter at its value and the physics extensions off; obstacle_friction refines the
    Coulomb bed, so it is a candidate only where the case has that on (a rough obstacle counts
    as mu_wall = 1, the top of its search range)."""
    case = load_case("demos/cases/cylinder_small.toml")
    c = diagnosis.solver_candidates(case)
    assert "obstacle_friction" not in c
    assert c["p_s"] == 100.0 and c["eps_cp"] == 0.60 and c["side_wall_friction"] == 0.0
    assert c["frictional_stress"] == 0.0
    coul = diagnosis.apply_effects(case, {"frictional_stress": 30.0})
    c2 = diagnosis.solver_candidates(coul)
    assert c2["frictional_stress"] == 30.0 and c2["obstacle_friction"] == 1.0
    slid = diagnosis.apply_effects(case, {"obstacle_friction": 0.2})
    assert slid.frictional.model == "coulomb" and slid.frictional.coeffs["mu_wall"] == 0.2
    assert diagnosis.solver_candidates(slid)["obstacle_friction"] == 0.2
    # on a case that has an extension on, its effect is a strength: probed at 1.4 x, and its
    # off value switches it off (not "leaves it as it is")
    from fempic.study.effects import EFFECTS
    assert EFFECTS["frictional_stress"].probe(30.0) == pytest.approx(42.0)
    assert EFFECTS["obstacle_friction"].probe(1.0) == pytest.approx(0.6)
    assert EFFECTS["side_wall_friction"].probe(0.0) == pytest.approx(0.2)
    assert diagnosis.apply_effects(coul, {"frictional_stress": 0}).frictional.model == "none"
    walled = diagnosis.apply_effects(case, {"side_wall_friction": 0.3})
    assert diagnosis.apply_effects(walled, {"side_wall_friction": 0}).walls.coeffs["mu_w"] == 0
    # asked for where it does not apply: an error naming it, before anything runs
    data = _points(-0.2 * np.ones(20), 0.002)
    with pytest.raises(CaseError, match="obstacle_friction.*does not apply"):
        diagnosis.diagnose(case, data, "/nonexistent", names=["obstacle_friction"])
    with pytest.raises(CaseError, match="--max-runs -1"):
        diagnosis.diagnose(case, data, "/nonexistent", max_runs=-1)


def test_a_seed_ensemble_is_the_mean_of_its_members(tmp_path):
    """runner.combine: the ensemble's profiles.csv is the members' mean per bin (a bin empty in
    one member averages the others), m_dot the mean and m_dot_err the error of the mean,
    sqrt(sum err_k^2) / K; the reference is numpy's arithmetic on the members' own numbers."""
    from fempic.case import load_case
    from fempic.observe.measured import read_measured
    from fempic.study import runner
    rng = np.random.default_rng(3)
    x = np.linspace(-0.01, 0.01, 5)
    vy = rng.normal(-0.2, 0.01, (3, 5))
    vy[1, 2] = np.nan                                    # empty in member 1
    sums = []
    for k, (c, d) in enumerate(runner.member_jobs(load_case("demos/cases/cylinder_small.toml"),
                                                  tmp_path / "base", 3)):
        d.mkdir()
        lines = ["y,x,vy,vx,eps_p,vy_std,n_samples"] + [
            f"0.05,{xi!r},{v!r},0.0,0.5,0.001,10" for xi, v in zip(x, vy[k])]
        (d / "profiles.csv").write_text("\n".join(lines) + "\n")
        sums.append(dict(m_dot=300.0 + 10 * k, m_dot_err=2.0 + k, k=1.2, quasi_steady=True,
                         lost_kg=0.0, parcels=100, wall_time_s=1.0, run_dir=str(d)))
    assert [c.particles.seed for c, _ in runner.member_jobs(
        load_case("demos/cases/cylinder_small.toml"), tmp_path / "base", 3)] == \
        [1, 1 + runner.ENSEMBLE_SEED_STRIDE, 1 + 2 * runner.ENSEMBLE_SEED_STRIDE]
    res = runner.combine(load_case("demos/cases/cylinder_small.toml"), tmp_path / "base", sums)
    out = read_measured(Path(res["run_dir"]) / "profiles.csv").columns
    assert Path(res["run_dir"]).name == "base.x3"
    assert out["vy"] == pytest.approx(np.nanmean(vy, axis=0), rel=1e-14)
    assert res["m_dot"] == pytest.approx(310.0) and res["k"] == pytest.approx(1.2)
    assert res["m_dot_err"] == pytest.approx(np.sqrt(4 + 9 + 16) / 3)
    assert res["members"] == [s["run_dir"] for s in sums]


def test_a_noisy_model_is_averaged_over_a_seed_ensemble(hidden, tmp_path):
    """Data more precise than one run (vy_err 0.1 % against the tiny case's run-to-run noise
    s_sim ~ 1 %): `--ensemble auto` makes every model evaluation the mean of a seed ensemble,
    here capped at 2 members, and records both noises: one run's, from the spread of the 4
    members of the base and its re-seed, and the ensemble mean's, that / sqrt(2).  The check
    that the members are independent realisations and that their mean is less noisy: the
    difference of the two ensemble means, an estimate of its own, must agree with the mean's
    noise within a factor 3: one pair of runs of this case estimates a run's noise anywhere
    in 0.5-1.7x the mean over the 28 pairs of 8 runs (measured: 0.005-0.016, mean 0.0095;
    the flow's run-to-run differences are smooth, few-mode), and the pooled estimate from 4
    runs moves too; identical members would give a pooled noise of 0 and fail it.  Still
    above the data's 0.1 %: the report says by how much."""
    from fempic.study.effects import split_effects
    case, data, out = hidden
    rows = diagnosis.profile_rows(out / "truth" / "p_s=10")
    m = data["p_s=10"].meta["mass_flux"]
    cols, meta = diagnosis.camera_sample(rows, m, 0.001, np.random.default_rng(9),
                                         camera=split_effects({"p_s": 10.0})[1])
    precise = MeasuredData(meta=meta, columns=cols)
    rep = diagnosis.diagnose(case, precise, tmp_path / "o", names=["p_s"], refine=0,
                             max_runs=0, runs_dir=out / "runs", log=lambda s: None,
                             max_members=2, window=1)
    nz = rep["noise"]
    print("\n", {k: nz[k] for k in ("s_sim_one_run", "s_sim", "s_sim_ensemble_pair",
                                      "data_error", "members")})
    assert nz["members"] == 2
    assert nz["data_error"] == pytest.approx(0.001, rel=0.05)
    assert nz["s_sim"] == pytest.approx(nz["s_sim_one_run"] / np.sqrt(2))
    assert 1 / 3 < nz["s_sim_ensemble_pair"] / nz["s_sim"] < 3.0
    assert not nz["s_sim_below_data"] and nz["s_sim_short_by"] > 1
    assert rep["cause"] == "p_s"
    assert (out / "runs" / "base.x2" / "profiles.csv").is_file()
    assert "seed ensemble of 2 runs" in diagnosis.report_md(rep, "case.toml")


def test_a_longer_window_is_tried_on_the_base_pair_and_kept_only_if_it_averages(hidden,
                                                                                 tmp_path):
    """Data more precise than one run (vy_err 0.1 %): `--window auto` first tries a sample
    window 2x the case's (--max-window 2) on the base and its re-seed, each continued from
    its own run's checkpoint (the added 0.05 s only), and keeps it for every run when it buys
    more noise per run time, t_run(2) s_2^2 < t_run(1) s_1^2, else keeps the case's window.
    Either way diagnosis.json records both noises and the decision follows that rule; a window
    kept is every run's (the probe's directory p_s=...w2, its sample window 0.1 s)."""
    import json
    from fempic.study.effects import split_effects
    case, data, out = hidden
    rows = diagnosis.profile_rows(out / "truth" / "p_s=10")
    cols, meta = diagnosis.camera_sample(rows, data["p_s=10"].meta["mass_flux"], 0.001,
                                         np.random.default_rng(9),
                                         camera=split_effects({"p_s": 10.0})[1])
    rep = diagnosis.diagnose(case, MeasuredData(meta=meta, columns=cols), tmp_path / "o",
                             names=["p_s"], refine=0, max_runs=0, runs_dir=out / "runs",
                             log=lambda s: None, ensemble=1, max_window=2)
    nz = rep["noise"]
    tried = nz["window_tried"]
    print("\n", {k: nz[k] for k in ("s_sim_case_window", "window_tried", "window_factor",
                                      "s_sim_one_run")})
    assert tried["factor"] == 2
    # how the base and its re-seed averaged: each over at most the window it was given
    win = nz["windows"]
    assert win["runs"] == 2 and 0 <= win["quasi_steady"] <= 2
    assert 0 < win["shortest"] <= win["longest"] <= nz["sample_window"] + 1e-9
    t1, t2 = case.time.end, case.time.end + case.time.sample_window
    assert tried["pays"] == (t2 * tried["s_sim"] ** 2 < t1 * nz["s_sim_case_window"] ** 2)
    ext = json.loads((out / "runs" / "base.w2" / "summary.json").read_text())
    assert ext["provenance"]["restarted_from"]["t"] == pytest.approx(case.time.end)
    if tried["pays"]:
        assert nz["window_factor"] == 2 and nz["s_sim_one_run"] == tried["s_sim"]
        assert nz["sample_window"] == pytest.approx(2 * case.time.sample_window)
        probe = [d for d in (out / "runs").iterdir() if d.name.startswith("p_s=")
                 and d.name.endswith(".w2")]
        assert probe and (probe[0] / "study_run.json").is_file()
    else:
        assert nz["window_factor"] == 1 and nz["s_sim_one_run"] == nz["s_sim_case_window"]
        assert "the case's window was kept" in diagnosis.report_md(rep, "case.toml")


def test_the_runs_are_averaged_over_no_more_time_than_the_data_were(hidden, tmp_path):
    """The precise data of the test above (one run 10x noisier than they are) saying that they
    were averaged over the case's own 0.05 s (`averaging_time`, as `fempic synthesize` writes
    it): `--window auto` does not lengthen the runs' window past it (a flow that still settles
    would be compared over another stretch than the data's), so no longer window is tried, and
    the report says why; the noise is left to the ensemble (here 1 member: short by the
    factor it reports)."""
    from fempic.study.effects import split_effects
    case, data, out = hidden
    rows = diagnosis.profile_rows(out / "truth" / "p_s=10")
    cols, meta = diagnosis.camera_sample(rows, data["p_s=10"].meta["mass_flux"], 0.001,
                                         np.random.default_rng(9),
                                         camera=split_effects({"p_s": 10.0})[1],
                                         averaging_time=case.time.sample_window)
    precise = MeasuredData(meta=meta, columns=cols)
    assert precise.averaging_time == case.time.sample_window
    rep = diagnosis.diagnose(case, precise, tmp_path / "o", names=["p_s"], refine=0,
                             max_runs=0, runs_dir=out / "runs", log=lambda s: None, ensemble=1,
                             max_window=2)
    nz = rep["noise"]
    assert nz["s_sim_case_window"] > 2 * nz["data_error"]     # a longer window would be asked
    assert nz["window_factor"] == 1 and nz["window_tried"] is None
    assert nz["window_longest"] == 1 and nz["data_averaging_time"] == case.time.sample_window
    assert "The data were averaged over 0.05 s" in diagnosis.report_md(rep, "case.toml")

# ------------------------------------------------------------ data that no MP-PIC model made
# The DEM of tests/data/dem_plate (LIGGGHTS, 2 mm beads round a plate, the real 32 mm slot,
# G = 208.4 kg/(m^2 s)), and the paper's model as given on its channel: no front/back wall
# friction (walls.mu_w = 0), a parcel per 4 beads, 1 ms steps, 0.3 s (~15 s a run).

DEM_DATA = Path(__file__).parent / "data" / "dem_plate" / "dem_plate.csv"
DEM_CHEAP = ["walls.mu_w=0.0", "time.dt=1e-3", "particles.per_parcel=4.0",
             "projection.length=0.008", "time.end=0.3", "time.sample_window=0.15"]


def test_a_several_fold_flux_error_on_dem_data_is_not_put_on_the_camera(tmp_path):
    """The paper's model on the DEM's channel discharges several times too fast (m_dot ~1400
    against the DEM's 208.4: more than 5x).  A camera effect can scale, shift or smooth the
    profiles, but the flux is weighed, not seen: the diagnosis must name a cause, and a
    solver one (a parameter or physics), not a measurement effect, however well one fits the
    profiles' shape.  Candidates: the front/back wall friction (what slows a bead flow in a
    gap of three beads; screened on its probe, not refined) and every measurement effect
    (exact, no runs)."""
    from fempic.observe.measured import read_measured
    from fempic.study.effects import EFFECTS
    case = load_case("demos/cases/dem_plate.toml", DEM_CHEAP)
    data = read_measured(DEM_DATA).moved_y(-case.geometry.outlet_height)
    rep = diagnosis.diagnose(case, data, tmp_path / "o",
                             names=["side_wall_friction", "piv_scale", "piv_offset",
                                    "piv_window"],
                             refine=0, max_runs=0, ensemble=1, window=1, log=lambda s: None)
    print("\n", rep["cause"], rep["fitted"], rep["base"]["mass_flux"],
          [(c["name"], round(c["chi2"], 1)) for c in rep["candidates"]])
    assert rep["base"]["mass_flux"] > 5 * data.mass_flux
    assert rep["cause"] != "none"
    assert EFFECTS[rep["cause"]].kind != "measurement"
