"""The mu(I) rheology, fempic.models.rheology (frictional.model = "mu_i"), on the flows whose
answer is known in closed form.

Reference: steady dense flow of a layer of depth h down a rough plane inclined at theta.  The
layer's weight gives p = rho_m g cos(theta) (h - z) and tau = rho_m g sin(theta) (h - z)
(rho_m = eps_p rho_s), so mu(I) = tau / p = tan(theta) everywhere: I is uniform,
I = I_0 (tan theta - mu_s) / (mu_2 - tan theta), and gamma_dot = I sqrt(p / rho_s) / d
integrates to Bagnold's profile

    u(z) = (2 I / 3 d) sqrt(eps_p g cos theta) (h^{3/2} - (h - z)^{3/2})

(GDR MiDi 2004; Jop, Forterre & Pouliquen 2006).  Below atan(mu_s) no layer flows; at and
above atan(mu_2) none is steady: it accelerates.

The layer is modelled at the level of the frictional solve, as the slab tests of
tests/test_frictional.py are: the channel's two rough walls are two planes, its centre line
the free surface (by symmetry, where tau = 0), the pressure field the hydrostatic p of the
layer (what the packing's phi is in a resting bed), and the solve (S2) is stepped in time
with u_hat = u + g sin(theta) dt along the channel until steady.  The channel's open ends
(traction free) disturb the flow over about one width: the profile is read at mid-height of a
channel ten widths long.
"""
import math

import numpy as np
import pytest
from mpi4py import MPI

from fempic.case import CaseError, load_case
from fempic.fem import compat
from fempic.fem.geometry import TAGS, create_domain
from fempic.fem.locate import CellGeometry
from fempic.fem.projection import Projector
from fempic.models.rheology import MuIRheology, mu_of_I

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")

# glass beads (Jop, Forterre & Pouliquen 2006), 1 mm, at eps_p 0.6; a 10 mm layer
MU_S, MU_2, I_0 = math.tan(math.radians(20.9)), math.tan(math.radians(32.8)), 0.279
D, RHO_S, EPS, G = 1e-3, 2474.0, 0.6, 9.81
h = 0.01


def bagnold(z, theta):
    """Bagnold's mu(I) profile above (module docstring), z the height above the plane."""
    t = math.tan(theta)
    I = I_0 * (t - MU_S) / (MU_2 - t)
    return (2 * I / (3 * D)) * math.sqrt(EPS * G * math.cos(theta)) * (
        h ** 1.5 - (h - np.asarray(z)) ** 1.5)


def _plane(theta_deg, size, length, dt, t_end, sample=0.004):
    """The layer of the module docstring stepped to t_end; returns (times, mean velocity along
    the plane of the nodes within `sample` of mid-height, their z and u, the model)."""
    theta = math.radians(theta_deg)
    W = 2 * h
    case = load_case("demos/cases/cylinder_small.toml", [
        "obstacle.shape=none", "outlet.model=distributor", f"outlet.width={W}",
        f"geometry.width={W}", f"geometry.height={length}", "geometry.feed_height=0.0025",
        "geometry.outlet_height=0.0025", f"mesh.size={size}", f"mesh.size_obstacle={size}",
        "observe.lines_y=[0.01]"])
    dom = create_domain(case, MPI.COMM_SELF)
    Q1 = compat.scalar_space(dom.mesh, 1)
    proj = Projector(dom.mesh, Q1, depth=case.geometry.depth,
                     cg=CellGeometry(dom.mesh, dom.facet_tags))
    fr = MuIRheology(proj, dom.facet_tags, TAGS, None, mu_s=MU_S, mu_2=MU_2, I_0=I_0,
                     no_slip="walls", max_it=200, tol=1e-5, diameter=D, rho_p=RHO_S)
    rho_m = EPS * RHO_S
    x_q = Q1.tabulate_dof_coordinates()[:, 0]            # the channel spans -h <= x <= h
    p = rho_m * G * math.cos(theta) * np.abs(x_q)        # depth below the surface: |x|
    rho = compat.dolfinx.fem.Function(Q1)
    rho.x.array[:] = rho_m
    j = compat.dolfinx.fem.Function(fr.V)
    xy = fr.V.tabulate_dof_coordinates()[:, :2]
    u = np.zeros((len(xy), 2))
    mid = case.geometry.outlet_height + length / 2
    sel = np.abs(xy[:, 1] - mid) < sample
    m = fr._m
    g_along = np.array([0.0, -G * math.sin(theta) * dt])
    ts, means = [], []
    for n in range(int(round(t_end / dt))):
        j.x.array.reshape(-1, 2)[:] = rho_m * (u + g_along)
        sol, _ = fr.solve(rho, j, p, dt)
        u = sol.x.array.reshape(-1, 2).copy()
        ts.append((n + 1) * dt)
        means.append(-(m[sel] * u[sel, 1]).sum() / m[sel].sum())
    return np.array(ts), np.array(means), h - np.abs(xy[sel, 0]), -u[sel, 1], fr


def test_mu_of_I_limits():
    """mu(0) = mu_s, mu(I_0) = (mu_s + mu_2) / 2, mu -> mu_2 as I -> infinity."""
    assert mu_of_I(0.0, MU_S, MU_2, I_0) == MU_S
    assert mu_of_I(I_0, MU_S, MU_2, I_0) == pytest.approx((MU_S + MU_2) / 2, rel=1e-14)
    assert mu_of_I(1e9, MU_S, MU_2, I_0) == pytest.approx(MU_2, rel=1e-9)


def test_case_keys_are_validated():
    case = load_case("demos/cases/cylinder_small.toml", ["frictional.model=mu_i"])
    assert case.frictional.coeffs["mu_s"] == pytest.approx(MU_S)
    assert case.frictional.coeffs["I_0"] == 0.279
    with pytest.raises(CaseError, match="frictional.angle_deg.*schaeffer | coulomb"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=mu_i", "frictional.angle_deg=25"])
    with pytest.raises(CaseError, match="frictional.mu_2 = 0.3: must be > frictional.mu_s"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=mu_i", "frictional.mu_2=0.3"])
    with pytest.raises(CaseError, match="frictional.I_0"):
        load_case("demos/cases/cylinder_small.toml",
                  ["frictional.model=mu_i", "frictional.I_0=0"])


def test_steady_flow_down_an_inclined_plane_is_bagnolds():
    """theta = 25 deg (between atan(mu_s) = 20.9 and atan(mu_2) = 32.8): I = 0.132, surface
    speed 0.204 m/s.  Tolerance 3 % of the surface speed on every node of the mid-height band
    and on the surface speed: the P1 velocity resolves the profile's square-root strain rate
    at the surface to about that in 1.5 mm cells (measured, surface speed: 2 mm cells -3.4 %,
    1.5 mm -1.5 %, max error 1.6 %; at 2 mm a channel 5 widths long +4.5 % from its open
    ends, 10 and 15 widths -3.4 and -3.9 %).  Backward Euler's steady state does not depend on
    dt (0.05 s here; 0.02 s gives the same profile to 0.1 %).  The run is steady: the
    band's mean speed changes by less than 0.1 % over its last 0.5 s."""
    theta = math.radians(25.0)
    ts, mean, z, u, fr = _plane(25.0, 0.0015, 0.2, 0.05, 3.0)
    # ALG2 from rest may need more than max_it iterations in the first steps; the state
    # compared is a converged solve
    assert fr.converged, (fr.iterations, fr.residual)
    ref = bagnold(z, theta)
    u_s = float(bagnold(h, theta))
    i = np.searchsorted(ts, ts[-1] - 0.5)
    print(f"\ninclined plane, 25 deg: surface speed {u.max():.4f} m/s (Bagnold {u_s:.4f}); "
          f"max |u - u_ref| / u_s = {np.max(np.abs(u - ref)) / u_s:.4f} on {len(u)} nodes")
    assert abs(mean[-1] - mean[i]) < 1e-3 * mean[-1]
    assert np.max(np.abs(u - ref)) < 0.03 * u_s
    assert u.max() == pytest.approx(u_s, rel=0.03)


def test_no_flow_below_the_static_angle():
    """theta = 19 deg < atan(mu_s): the yield stress mu_s p exceeds the weight's shear
    everywhere, so the layer stays at rest; the exact yield (no regularisation) leaves no
    creep.  Bound: 1e-3 of the speed a frictionless layer would reach, g sin(theta) t."""
    ts, mean, z, u, _ = _plane(19.0, 0.002, 0.1, 0.01, 0.3)
    v_scale = G * math.sin(math.radians(19.0)) * ts[-1]
    assert np.max(np.abs(u)) < 1e-3 * v_scale and abs(mean[-1]) < 1e-3 * v_scale


def test_a_layer_steeper_than_the_dynamic_angle_accelerates():
    """theta = 35 deg > atan(mu_2): the friction never exceeds mu_2 p, so the layer keeps
    accelerating; its mean acceleration lies between the bounds of the friction coefficient,
    g (sin theta - mu_2 cos theta) = 0.45 m/s^2 (mu -> mu_2) and g (sin theta - mu_s cos
    theta) = 2.56 m/s^2 (mu = mu_s); a layer that became steady would fall below the
    lower bound."""
    theta = math.radians(35.0)
    ts, mean, _, _, _ = _plane(35.0, 0.002, 0.1, 0.01, 1.0)
    a_lo = G * (math.sin(theta) - MU_2 * math.cos(theta))
    a_hi = G * (math.sin(theta) - MU_S * math.cos(theta))
    i = np.searchsorted(ts, 0.5)
    a_late = (mean[-1] - mean[i]) / (ts[-1] - ts[i])
    a_early = (mean[i] - mean[0]) / (ts[i] - ts[0])
    print(f"\ninclined plane, 35 deg: mean acceleration {a_early:.3f} then {a_late:.3f} m/s^2 "
          f"(bounds {a_lo:.3f}, {a_hi:.3f})")
    assert a_lo < a_late < a_hi and a_lo < a_early < a_hi


@pytest.mark.mpi
def test_two_ranks_with_the_rough_obstacle_on_one_of_them(tmp_path):
    """The DEM channel's plate lies in one rank's part of the mesh: the wall-friction terms of
    the rough boundary (C3) are assembled on that rank alone, yet the matrix assembly is
    collective (a rank without a node of it must take part, or both wait forever).  Reference:
    the run finishes (timeout 300 s for ~10 s of work) and closes its mass ledger on both
    ranks (lost = 0: a conservation law), with the frictional solve in every step."""
    import json
    import os
    import shutil
    import subprocess
    from pathlib import Path
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "run"
    cmd = [mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
           str(root / ".venv" / "bin" / "python"), "-m", "fempic", "run",
           "demos/cases/dem_plate.toml", "--set", "time.end=0.002", "--set",
           "time.sample_window=0.001", "--set", "frictional.model=mu_i", "--set",
           "frictional.mu_wall=0.3", "--set", "packing.eps_sub=0.8", "--out", str(out)]
    res = subprocess.run(cmd, cwd=root, env=dict(os.environ), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["ranks"] == 2 and s["mass_balance"]["parcels"]["lost"] == 0
    assert s["solver"]["frictional"]["steps"] == 4
