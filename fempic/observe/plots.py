"""Pictures of the observables (PNG, matplotlib's Agg canvas: no display, no pyplot state).

plot_profiles   vy against x per line, measured data overlaid (the paper's Fig. 6c)
plot_field      particle speed with arrows, obstacle and the three zones (Figs 5, 6a-b)
plot_eps        the time-averaged eps_p
plot_timeseries m_dot(t) with the start of the quasi-steady window
plot_sweep      a parameter study: profiles per value, k and m_dot against it (Figs 7-9)
Lengths are drawn in mm, velocities in m/s, mass fluxes in kg/(m^2 s).
"""
from __future__ import annotations

import functools

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from .observables import _obstacle, obstacle_mask

STYLE = {"font.size": 11, "axes.titlesize": 11, "axes.labelsize": 11, "legend.fontsize": 9}
DPI = 120
MM = 1e3                    # m -> mm on the axes
V_LABEL = r"$v_{p,y}$ (m/s)"


def _styled(plot):
    """Run a plot function in fempic's style without touching the global rcParams."""
    @functools.wraps(plot)
    def wrapper(*args, **kwargs):
        with rc_context(STYLE):
            return plot(*args, **kwargs)
    return wrapper


def _figure(w, h, ncols=1):
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols) if ncols > 1 else fig.add_subplot()


def _save(fig, path):
    if path is None:
        raise ValueError("path = None: give the PNG file to write")
    fig.savefig(path, dpi=DPI)
    return str(path)


def _lines(rows):
    """{y: (x, vy)} from profile rows."""
    out = {}
    for r in sorted(rows, key=lambda r: (r["y"], r["x"])):
        xs, vs = out.setdefault(r["y"], ([], []))
        xs.append(r["x"])
        vs.append(r["vy"])
    return {y: (np.array(a), np.array(b)) for y, (a, b) in out.items()}


@_styled
def plot_profiles(rows, measured=None, path=None, title=None):
    """Simulated lateral profiles (lines) and measured ones (markers, error bars if vy_err)."""
    fig, ax = _figure(7.0, 4.5)
    colours = {}
    for i, (y, (x, vy)) in enumerate(sorted(_lines(rows).items())):
        colours[round(y, 9)] = f"C{i}"
        ax.plot(x * MM, vy, "-", color=f"C{i}", lw=1.8, label=f"simulated, y = {y * MM:.1f} mm")
    if measured is not None:
        for j, (y, cols) in enumerate(measured.lines()):
            c = colours.get(round(y, 9), f"C{len(colours) + j}")
            err = cols.get("vy_err")
            ax.errorbar(cols["x"] * MM, cols["vy"], yerr=err, fmt="o", ms=4, color=c, capsize=2,
                        mfc="none", label=f"measured, y = {y * MM:.1f} mm")
    ax.set(xlabel="x (mm)", ylabel=V_LABEL, title=title or "Lateral profiles of particle velocity")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


def _obstacle_patch(ax, obstacle, **kw):
    shape, L, yc, hh = _obstacle(obstacle)
    if shape == "cylinder":
        ax.add_patch(Circle((0, yc * MM), L / 2 * MM, **kw))
    elif shape != "none":
        ax.add_patch(Rectangle((-L / 2 * MM, (yc - hh) * MM), L * MM, 2 * hh * MM, **kw))


def _field_axes(field, obstacle, ax):
    ax.set(xlabel="x (mm)", ylabel="y (mm)", aspect="equal")
    if obstacle is not None:
        _obstacle_patch(ax, obstacle, fc="0.6", ec="k", lw=1, zorder=3)


@_styled
def plot_field(field, obstacle=None, zones=None, path=None, arrows=25):
    """Particle speed |v_p| (colour) with arrows; zones from zones(..., masks=True) outlined."""
    x, y = field["x"] * MM, field["y"] * MM
    vx, vy = np.asarray(field["vx"]), np.asarray(field["vy"])
    if obstacle is not None:
        solid = obstacle_mask(*np.meshgrid(field["x"], field["y"]), obstacle)
        vx, vy = np.where(solid, np.nan, vx), np.where(solid, np.nan, vy)
    ratio = (y[-1] - y[0]) / max(x[-1] - x[0], 1e-12)
    fig, ax = _figure(6.0, float(np.clip(4.5 * ratio, 3.0, 9.0)) + 0.8)
    mesh = ax.pcolormesh(x, y, np.hypot(vx, vy), shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=r"$|v_p|$ (m/s)")
    step = max(1, int(np.ceil(x.size / arrows)))
    ax.quiver(x[::step], y[::step], vx[::step, ::step], vy[::step, ::step], color="w",
              scale_units="xy", angles="xy", width=0.003)
    _field_axes(field, obstacle, ax)
    masks = (zones or {}).get("masks", {})
    for (name, m), c in zip(masks.items(), ("r", "orange")):
        if np.any(m):
            ax.contour(x, y, m.astype(float), levels=[0.5], colors=c, linewidths=1.5)
            ax.plot([], [], color=c, label=f"{name} zone")
    slip = (zones or {}).get("slip_shear") or {}
    if slip.get("width") and obstacle is not None:
        _, L, _, _ = _obstacle(obstacle)
        for sgn, w in ((-1, slip["width_left"]), (1, slip["width_right"])):
            xs = sgn * np.array([L / 2, L / 2 + w]) * MM
            ax.plot(xs, [slip["y"] * MM] * 2, color="m", lw=3)
        ax.plot([], [], color="m", lw=3, label="slip-shear width")
    if masks or slip:
        ax.legend(loc="upper right")
    ax.set_title("Time-averaged particle velocity")
    return _save(fig, path)


@_styled
def plot_eps(field, path=None, obstacle=None):
    """The time-averaged particle volume fraction eps_p."""
    x, y = field["x"] * MM, field["y"] * MM
    ratio = (y[-1] - y[0]) / max(x[-1] - x[0], 1e-12)
    fig, ax = _figure(6.0, float(np.clip(4.5 * ratio, 3.0, 9.0)) + 0.8)
    mesh = ax.pcolormesh(x, y, field["eps_p"], shading="nearest", cmap="magma", vmin=0)
    fig.colorbar(mesh, ax=ax, label=r"$\varepsilon_p$ (-)")
    _field_axes(field, obstacle, ax)
    ax.set_title("Time-averaged particle volume fraction")
    return _save(fig, path)


@_styled
def plot_timeseries(t, m_dot, t_start=None, path=None):
    """m_dot(t) (windowed), with the quasi-steady part from t_start shaded."""
    fig, ax = _figure(7.0, 3.5)
    ax.plot(t, m_dot, "o-", ms=3, lw=1.2, label=r"$\dot m$ per window")
    if t_start is not None and np.size(t):
        ax.axvspan(t_start, np.max(t), color="C2", alpha=0.15, label="quasi-steady")
        ax.axvline(t_start, color="C2", ls="--")
    ax.set(xlabel="t (s)", ylabel=r"$\dot m$ (kg/(m$^2$ s))", title="Apparent mass flux")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    return _save(fig, path)


@_styled
def plot_sweep(param, values, profiles_by_value, k, m_dot, path=None, m_dot_measured=None):
    """Parameter study: profiles (x, vy) per value; k (eq. 10) and m_dot against the value."""
    fig, (a, b, c) = _figure(13.0, 4.0, ncols=3)
    items = profiles_by_value.items() if isinstance(profiles_by_value, dict) else \
        zip(values, profiles_by_value)
    for i, (val, (x, vy)) in enumerate(items):
        a.plot(np.asarray(x) * MM, vy, color=f"C{i}", lw=1.6, label=f"{param} = {val:g}")
    a.set(xlabel="x (mm)", ylabel=V_LABEL, title="Lateral profile")
    a.legend(loc="best")
    b.plot(values, k, "s-", color="C3")
    b.set(xlabel=param, ylabel=r"$k = v_{peak}/v_{far}$ (-)", title="Velocity ratio k")
    c.plot(values, m_dot, "o-", color="C0", label="simulated")
    if m_dot_measured is not None:
        c.axhline(m_dot_measured, color="k", ls="--", label="measured")
        c.legend(loc="best")
    c.set(xlabel=param, ylabel=r"$\dot m$ (kg/(m$^2$ s))", title="Apparent mass flux")
    for ax in (a, b, c):
        ax.grid(alpha=0.3)
    return _save(fig, path)


@_styled
def plot_diagnosis(pts, base, after, rep, path=None):
    """The measured profiles (markers; held-out lines open), the case as given (dashed) and
    with the diagnosed cause fitted (solid), at the measured points."""
    fig, ax = _figure(7.5, 4.8)
    for i, y in enumerate(pts.ys):
        sel = pts.line == i
        o = np.argsort(pts.x[sel])
        x, c = pts.x[sel][o] * MM, f"C{i}"
        held = not pts.fit[sel].any()
        ax.errorbar(x, pts.v[sel][o], yerr=pts.err[sel][o] if pts.err.any() else None, fmt="o",
                    ms=4, color=c, mfc="none" if held else c, capsize=2,
                    label=f"measured, y = {y * MM:.1f} mm" + (" (held out)" if held else ""))
        ax.plot(x, base.v[sel][o], "--", color=c, lw=1.2)
        ax.plot(x, after.v[sel][o], "-", color=c, lw=1.8)
    g = rep.get("gain_all", rep["gain"])        # every cause set (diagnose_causes)
    names = " + ".join(c["name"] for c in rep.get("causes", ())) or rep["cause"]
    ax.plot([], [], "k--", lw=1.2, label=f"case as given (Delta {g['delta_before']:.3f})")
    ax.plot([], [], "k-", lw=1.8, label=f"cause fitted: {names} "
            f"(Delta {g['delta_after']:.3f})")
    ax.set(xlabel="x (mm)", ylabel=V_LABEL, title="Diagnosis: measured vs simulated profiles")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


@_styled
def plot_candidates(rep, path=None):
    """chi^2 / dof of each candidate after its fit (log scale), the case as given for scale."""
    cands = rep["candidates"]
    fig, ax = _figure(7.0, 0.35 * len(cands) + 1.6)
    names = [c["name"] for c in cands][::-1]
    vals = [c["score"] for c in cands][::-1]
    colours = {"parameter": "C0", "physics": "C2", "measurement": "C1"}
    ax.barh(names, vals, color=[colours[c["kind"]] for c in cands][::-1])
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    ax.axvline(rep["base"]["score"], color="k", ls="--", lw=1)
    handles = [Patch(color=col, label=k) for k, col in colours.items()]
    handles.append(Line2D([], [], color="k", ls="--", lw=1, label="case as given"))
    ax.set_xscale("log")
    ax.set(xlabel=r"$\chi^2$ / dof after the fit (lower is better)",
           title=f"Candidate causes (cause: {rep['cause']})")
    ax.legend(handles=handles, loc="best", fontsize=8)
    return _save(fig, path)
