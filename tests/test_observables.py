"""Observables against analytic references: binned profiles, depth averaging, eq. 10-13, zones,
quasi-steady detection, mass flux."""
from pathlib import Path

import numpy as np
import pytest
from scipy import integrate, stats

from fempic.observe.observables import (FieldSampler, MassFluxMeter, ProfileSampler, S_m, S_v,
                                        delta, detect_quasi_steady, k_ratio, select_line, zones)

W, DEPTH, BW = 0.04, 0.015, 0.002


def vy_exact(x):
    return -0.1 * (1 + 0.5 * np.cos(np.pi * x / W))


def bin_stats(xc):
    """Mean and variance of vy_exact(x) for x uniform in the bin centred at xc."""
    a, b = xc - BW / 2, xc + BW / 2
    mean = integrate.quad(vy_exact, a, b)[0] / BW
    return mean, integrate.quad(lambda s: vy_exact(s) ** 2, a, b)[0] / BW - mean ** 2


def test_profile_recovers_bin_average_and_eps():
    rng = np.random.default_rng(0)
    y_line, band, n_band, n_samples, vol = 0.05, 0.004, 1000, 20, 1e-9
    ps = ProfileSampler([y_line], BW, W, DEPTH, band=band)
    for s in range(n_samples):
        x_in = np.column_stack([rng.uniform(-W / 2, W / 2, n_band),
                                y_line + rng.uniform(-band / 2, band / 2, n_band)])
        # decoys outside the band with a wild velocity: must not be seen
        x_out = np.column_stack([rng.uniform(-W / 2, W / 2, 300), y_line + rng.choice([-1, 1], 300)
                                 * rng.uniform(0.51 * band, 3 * band, 300)])
        x = np.vstack([x_in, x_out])
        v = np.column_stack([np.zeros(len(x)), np.r_[vy_exact(x_in[:, 0]), np.full(300, 5.0)]])
        ps.add(x, v, np.full(len(x), vol), t=0.01 * s)
    xb, vy = select_line(ps.result(), y_line)
    _, eps = select_line(ps.result(), y_line, "eps_p")
    _, vy_std = select_line(ps.result(), y_line, "vy_std")
    n_per = n_band / xb.size                      # 50 parcels per bin per sample
    mean, var = np.array([bin_stats(xc) for xc in xb]).T
    # time mean of n_samples per-sample means of ~n_per uniform parcels: standard error
    # sqrt(var / (n_per n_samples)) (~7e-5 m/s); 5 sigma over 20 bins fails by chance < 1e-4
    assert np.all(np.abs(vy - mean) < 5 * np.sqrt(var / (n_per * n_samples)))
    # volume is conserved exactly: sum_bins eps_p V_b = the band's parcel volume per sample
    assert np.isclose(eps.sum() * BW * band * DEPTH, n_band * vol, rtol=1e-12)
    # time std of a bin mean ~ sqrt(var/n_per); rms over 20 bins of a 19-dof estimate: ~4 %
    assert np.sqrt(np.mean(vy_std ** 2)) == pytest.approx(np.sqrt(np.mean(var / n_per)), rel=0.15)


def test_profile_depth_average_3d_and_t_min():
    rng = np.random.default_rng(1)
    n = 100_000
    ps = ProfileSampler([0.05], BW, W, DEPTH)
    x = np.column_stack([rng.uniform(-W / 2, W / 2, n), rng.uniform(0.049, 0.051, n),
                         rng.uniform(0, DEPTH, n)])
    u = x[:, 2] / DEPTH
    v = np.column_stack([np.zeros(n), -0.15 * 4 * u * (1 - u), np.zeros(n)])  # parabolic in z
    vol = rng.uniform(0.5, 1.5, n) * 1e-9
    ps.add(x, 0 * v + np.array([0, 3.0, 0]), vol, t=0.0)    # a transient sample, dropped by t_min
    ps.add(x, v, vol, t=1.0)
    _, vy = select_line(ps.result(t_min=0.5), 0.05)
    # depth average of -0.15*4u(1-u) is -0.15*4/6 = -0.1; per-parcel sd 0.15*4*sqrt(1/30-1/36)
    # = 0.045, ~5000 parcels per bin (effective ~4600 with the volume weights): se ~7e-4
    se = 0.15 * 4 * np.sqrt(1 / 30 - 1 / 36) / np.sqrt(4600)
    assert np.all(np.abs(vy + 0.1) < 5 * se)
    assert abs(np.mean(vy) + 0.1) < 5 * se / np.sqrt(vy.size)
    # without t_min the transient (+3 m/s) is averaged in: mean of the two per-sample means
    _, vy_all = select_line(ps.result(), 0.05)
    assert np.allclose(vy_all, (vy + 3.0) / 2, rtol=1e-12)


def test_delta_k_sv_sm_by_hand():
    v_ref = np.array([-0.1, -0.2, -0.1, -0.001, np.nan])
    v_sim = np.array([-0.11, -0.2, -0.08, -0.05, -0.1])
    # median |v_ref| = 0.1 -> floor 0.005 excludes the stagnant bin; NaN excluded too.
    # sigma = (0.1, 0, -0.2): Delta = sqrt((0.01 + 0 + 0.04) / 3) = 0.129099
    d = delta(v_sim, v_ref)
    assert d["delta"] == pytest.approx(np.sqrt(0.05 / 3), rel=1e-12)
    assert (d["n_used"], d["n_excluded"]) == (3, 2)
    # S_v: sigma = (0.05, -0.05, 0) -> sqrt(0.005/3) = 0.040825; / 0.05 = 0.81650
    s = S_v([-0.1, -0.2, -0.1], [-0.105, -0.19, -0.1], 0.05)
    assert s["S_v"] == pytest.approx(np.sqrt(0.005 / 3) / 0.05, rel=1e-12)
    # S_m: 260 -> 273 is +5 %, over sigma_q = 5 %: 1.0
    assert S_m(260.0, 273.0, 0.05)["S_m"] == pytest.approx(1.0, rel=1e-12)
    # k: W = 0.16, bins of 0.01, L = 0.02.  Peak window |x| in [0.01, 0.04]: left peak 0.15 at
    # -0.015, right 0.13 at 0.025 -> v_peak 0.14.  Far: 0.05 < |x| < 0.08 - 2*0.01 -> +-0.055
    # only, at 0.10 -> k = 1.4.  The wall bins (0.02) and the rest (0.11) must not count.
    x = np.arange(-0.075, 0.08, 0.01)
    vy = np.full(x.size, -0.11)
    vy[np.isclose(np.abs(x), 0.055)] = -0.10
    vy[np.abs(x) > 0.06] = -0.02
    vy[np.isclose(x, -0.015)], vy[np.isclose(x, 0.025)] = -0.15, -0.13
    k = k_ratio(x, vy, 0.01, 0.16)
    assert k["k"] == pytest.approx(1.4, rel=1e-12)
    assert (k["x_peak_left"], k["x_peak_right"], k["n_far"]) == pytest.approx((-0.015, 0.025, 2))
    # narrow channel (W = 0.06, L = 0.01, bins 0.005): no bin beyond L/2 + 2L off the walls ->
    # the outermost non-wall bins, +-0.0175 (value 0.08): k = 0.12 / 0.08 = 1.5
    x = np.arange(-0.0275, 0.028, 0.005)
    vy = np.where(np.isclose(np.abs(x), 0.0175), -0.08, -0.12)
    k = k_ratio(x, vy, 0.005, 0.06)
    assert (k["far_region"], k["k"]) == ("outermost", pytest.approx(1.5, rel=1e-12))


def test_zones_on_synthetic_field():
    R, yc, a, h, cell = 0.01, 0.2, 0.02, 0.03, 2.5e-4
    xs = -0.04 + (np.arange(320) + 0.5) * cell
    ys = 0.16 + (np.arange(320) + 0.5) * cell
    X, Y = np.meshgrid(xs, ys)
    circle = X ** 2 + (Y - yc) ** 2 <= R ** 2
    vy, eps = np.full(X.shape, -0.1), np.full(X.shape, 0.55)
    vy[(np.abs(X) > R) & (np.abs(X) < R + 0.006) & (np.abs(Y - yc) < R)] = -0.15   # slip bands
    # stagnant triangle on the cylinder: base 2a at y = yc + R/2, apex at yc + h
    tri = (Y > yc + R / 2) & (Y - yc - R / 2 < (h - R / 2) * (1 - np.abs(X) / a))
    vy[tri] = 0.0
    vy[(np.hypot(X - 0.03, Y - 0.234) < 0.005)] = 0.0       # slow blob off the obstacle
    rect = (np.abs(X) <= 0.008) & (Y < yc) & (Y > yc - 0.025)
    eps[rect] = 0.1                                          # void below the cylinder
    vy[rect & (np.abs(X) <= 0.004)] = 0.0
    vy[circle], eps[circle] = np.nan, 0.0
    field = dict(x=xs, y=ys, vx=np.zeros_like(vy), vy=vy, eps_p=eps, cell=(cell, cell))
    z = zones(field, dict(shape="cylinder", size=2 * R, center_y=yc), v_far=-0.1)

    def under_circle(c):        # area of the lower half-disc within |x| <= c
        return 2 * (c / 2 * np.sqrt(R ** 2 - c ** 2) + R ** 2 / 2 * np.arcsin(c / R))
    # A region resolved by cell centres errs only in cells its boundary cuts: |error| <=
    # sqrt(2) * perimeter * cell (a band of half-diagonals on each side of the boundary).
    # triangle less the circle's segment above its chord at R/2: R^2 (pi/3 - sqrt(3)/4)
    tri_area = a * (h - R / 2) - R ** 2 * (np.pi / 3 - np.sqrt(3) / 4)
    tri_perim = 2 * np.hypot(a, h - R / 2) + 2 * a + 2 * np.pi / 3 * R
    assert abs(z["stagnant"]["area"] - tri_area) < np.sqrt(2) * tri_perim * cell
    # the apex is a point: no cell centre (at x = +-cell/2) is inside within h/(2a) cell = 0.75
    # cell of it, and the top is read at cell edges (one cell): 2 cells
    assert z["stagnant"]["height"] == pytest.approx(h - R, abs=2 * cell)
    # the triangle rests on the cylinder: the slowest rim cell above is at rest
    assert z["stagnant"]["v_min"] == 0.0 and z["stagnant"]["v_min_frac"] == 0.0
    assert z["slip_shear"]["width"] == pytest.approx(0.006, abs=cell)
    sep_area = 0.016 * 0.025 - under_circle(0.008)
    assert abs(z["separation"]["area_eps"] - sep_area) < np.sqrt(2) * 2 * (0.016 + 0.025) * cell
    assert z["separation"]["area"] == pytest.approx(z["separation"]["area_eps"])
    v_area = 0.008 * 0.025 - under_circle(0.004)
    assert abs(z["separation"]["area_v"] - v_area) < np.sqrt(2) * (2 * 0.008 + 2 * 0.025) * cell
    assert z["separation"]["length"] == pytest.approx(0.025 - R, abs=cell)


def test_field_sampler_t_min_and_eps():
    rng = np.random.default_rng(2)
    fs = FieldSampler((-0.01, 0.01), (0.0, 0.02), 0.005, DEPTH, block=5)
    n, vol = 4000, 1e-9
    for s in range(10):                          # blocks start at t = 0 and t = 0.5
        x = rng.uniform([-0.01, 0.0], [0.01, 0.02], (n, 2))
        fs.add(x, np.tile([0.0, -0.1 if s >= 5 else 1.0], (n, 1)), np.full(n, vol), t=0.1 * s)
    f = fs.result(t_min=0.5)
    assert f["n_samples"] == 5 and np.allclose(f["vy"], -0.1, rtol=1e-12)
    # all parcels are inside: mean eps_p = n vol / (area depth) exactly
    assert f["eps_p"].mean() == pytest.approx(n * vol / (0.02 * 0.02 * DEPTH), rel=1e-12)


def quasi_steady_prediction(tau, tol, window, t_end, rate, noise, alpha=0.05):
    """Where the detector should fire on the noise-free curve 1 - exp(-t/tau) given the noise:
    the first window start whose window mean is within tol of the last and whose remaining
    exponential trend is below the t-test's detection threshold for that noise."""
    starts = np.arange(0, t_end, window)
    means = 1 - tau / window * np.exp(-starts / tau) * (1 - np.exp(-window / tau))
    sw = noise / np.sqrt(window * rate)
    for w in range(starts.size - 3):
        c = starts[w:] + window / 2
        se = sw / np.sqrt(((c - c.mean()) ** 2).sum())
        slope = np.polyfit(c, means[w:], 1)[0]
        if abs(slope) / se < stats.t.ppf(1 - alpha / 2, c.size - 2) and \
                np.all(np.abs(means[w:] - means[-1]) <= tol * means[-1]):
            return starts[w]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quasi_steady_exponential_approach(seed):
    tau, tol, window, t_end, rate, noise = 1.0, 0.05, 0.25, 10.0, 1000, 0.05
    rng = np.random.default_rng(seed)
    t = np.arange(0, t_end, 1 / rate)
    series = 1 - np.exp(-t / tau) + noise * rng.standard_normal(t.size)
    t_start, rep = detect_quasi_steady(t, series, window, tol)
    assert rep["reached"] and rep["p"] >= 0.05
    # never before the approach is within tol (t* = tau ln(1/tol) = 3.0 s), less the window
    # averaging (a window mean is within tol from t* - 0.12 s)
    assert t_start >= tau * np.log(1 / tol) - window
    # the significance test fires near its noise-free prediction (5.0 s here); over 40 seeds the
    # detected start scatters with sd 0.55 s, so 1.5 s is ~2.7 sd
    assert abs(t_start - quasi_steady_prediction(tau, tol, window, t_end, rate, noise)) <= 1.5


def test_quasi_steady_ramp_never_reached():
    t = np.linspace(0, 10, 5001)
    t_start, rep = detect_quasi_steady(t, 1 + 0.01 * t, 0.5, 0.05)
    assert t_start is None and not rep["reached"]


def test_mass_flux_meter():
    rng = np.random.default_rng(3)
    dt, area, q = 2.0 ** -10, 0.04 * 0.015, 0.15           # q: mean discharge, kg/s
    t = dt * np.arange(1, 8 * 1024 + 1)
    m = q * dt * rng.uniform(0, 2, t.size)                  # noisy per-step discharge
    meter = MassFluxMeter(area)
    for ti, mi in zip(t, m):
        meter.add(ti, mi)
    # exact: mass in (2, 6] over area * 4 s
    sel = (t > 2) & (t <= 6)
    assert meter.m_dot(2.0, 6.0) == pytest.approx(m[sel].sum() / (area * 4.0), rel=1e-12)
    s = meter.summary(2.0, 6.0, n_batches=50)
    # steps independent: se = sd(m) sqrt(n_steps) / (area T); sd of uniform(0, 2) q dt is
    # q dt / sqrt(3).  The 50-batch estimate has relative sd 1/sqrt(98) ~ 10 %: allow 35 %
    se = q * dt / np.sqrt(3) * np.sqrt(sel.sum()) / (area * 4.0)
    assert s["mass_flux_err"] == pytest.approx(se, rel=0.35)
    tc, series = meter.series(1.0, 0.0, 8.0)
    assert tc.size == 8 and np.mean(series) == pytest.approx(m.sum() / (area * 8.0), rel=1e-12)


def png_size(path):
    """(width, height) from a PNG's IHDR chunk; asserts the PNG signature."""
    head = open(path, "rb").read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_plots_write_pngs_of_the_figure_size(tmp_path):
    from fempic.observe import plots
    from fempic.observe.measured import MeasuredData
    x = np.linspace(-0.019, 0.019, 20)
    rows = [dict(y=y, x=float(xi), vy=float(vy_exact(xi))) for y in (0.05, 0.085) for xi in x]
    md = MeasuredData({}, dict(y=np.full(20, 0.05), x=x, vy=vy_exact(x), vy_err=np.full(20, 0.003)))
    xs, ys = np.linspace(-0.02, 0.02, 40), np.linspace(0.03, 0.07, 40)
    X, Y = np.meshgrid(xs, ys)
    ob = dict(shape="cylinder", size=0.005, center_y=0.05)
    field = dict(x=xs, y=ys, vx=0 * X, vy=vy_exact(X), eps_p=0.55 + 0 * X, cell=(xs[1] - xs[0],) * 2)
    z = zones(field, ob, v_far=-0.1, masks=True)
    out = {"p": plots.plot_profiles(rows, md, tmp_path / "p.png"),
           "f": plots.plot_field(field, ob, z, tmp_path / "f.png"),
           "e": plots.plot_eps(field, tmp_path / "e.png"),
           "t": plots.plot_timeseries(np.arange(5.0), np.full(5, 260.0), 2.0, tmp_path / "t.png"),
           "s": plots.plot_sweep("p_s", [10, 100], [(x, vy_exact(x)), (x, 0.9 * vy_exact(x))],
                                 [1.3, 1.1], [250.0, 266.0], tmp_path / "s.png")}
    # the PNG is exactly the figure: figsize (inches) times DPI
    assert png_size(out["p"]) == (7 * plots.DPI, int(4.5 * plots.DPI))
    assert png_size(out["s"]) == (13 * plots.DPI, 4 * plots.DPI)
    assert png_size(out["t"]) == (7 * plots.DPI, int(3.5 * plots.DPI))
    assert png_size(out["f"])[0] == png_size(out["e"])[0] == 6 * plots.DPI


def test_field_cell_sets_the_zones_grid():
    """observe.field_cell is the cell of the field the zones are read on; 0 (the default)
    keeps max(bin_width, mesh.size), 2.5 mm on the reduced case."""
    from mpi4py import MPI
    from fempic.case import load_case
    from fempic.run import Observer
    small = Path(__file__).resolve().parents[1] / "demos" / "cases" / "cylinder_small.toml"
    default = Observer(load_case(small), MPI.COMM_SELF).field
    fine = Observer(load_case(small, ["observe.field_cell=0.00125"]), MPI.COMM_SELF).field
    assert (default.dx, default.nx, default.ny) == (pytest.approx(0.0025), 16, 40)
    assert (fine.dx, fine.dy, fine.nx, fine.ny) == (pytest.approx(0.00125),
                                                    pytest.approx(0.00125), 32, 80)
