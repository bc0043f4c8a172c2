"""MP-PIC core verification: a bed on a gas distributor, below and above minimum fluidisation.

Case: outlet.model = distributor spanning the whole bottom (outlet.width = geometry.width), a
20 mm wide column (55 mm with the sections, 440 triangles, h = 2.5 mm), no obstacle; a bed of
3264 parcels (per_parcel = 2000) laid as a jittered lattice at eps_p = 0.56, 25 mm high, left
to settle for 0.1 s without gas, then aerated at a ladder of velocities (0.1 s per level,
averages over its last 0.05 s).  The gas enters with v_g = aeration (interstitial) at the
distributor; the superficial velocity is the measured flux, U = -flux(outlet) / width.
dp = mean gas pressure over the distributor minus the ambient p = 0 at the inlet (the gas
above the bed adds ~1e-3 Pa).  W = sum m_p g (1 - rho_g/rho_p) / (width depth): the bed's
buoyant weight per area.

References:
1. whole-bed vertical momentum balance at steady state (eq. 2 + eq. 4 summed over the bed):
   dp + tau_b = W, where tau_b is the granular pressure the distributor carries: the packing
   solve's phi = tau_p(eps^{n+1}) averaged over the distributor (checked against eq. 9 written
   out below on the filtered eps_p there: equal within 2 %, the filtered eps_p the parcels
   realise differing from the packing's target by the filter's damping of the correction).
   Tolerance 5 % of W.  Measured: dp + tau_b is 2.5-4.3 % (8-14 Pa) below W at all four
   levels, a steady deficit (the levels are steady to ~1 Pa) that is not yet explained; the
   unfiltered parcel eps_p reaches 0.62-0.84 near the distributor while the filtered field
   stays <= 0.533 (printed).
2. below U_mf the pressure drop is the drag of the model's Ergun branch (eq. 7; the bed is
   at eps_p > 0.85 eps_cp, pure Ergun, except its surface):
       dp = int [180 mu eps_p^2 U / (eps_g^3 d^2) + 2 rho_g eps_p U^2 / (eps_g^3 d)] dy
   evaluated on the bed's measured eps_p field (P1, nodal quadrature, / width).  Tolerance
   10 %: the gas's beta is the filtered deposit of the parcels' m D (eps at the parcel), not
   rho_p eps_p D(eps_p) of the filtered field; they differ within a filter length (4 mm) of
   the bed surface and of the distributor, where eps_p varies most.  Measured: -0.1 % and
   -6.2 % (the same integrand on the unfiltered eps_p gives +34 % and +135 %; the issue's
   "L dp/L(mean eps_p)" on the bed's mean eps_p = 0.535 over-predicts too: this bed is not
   uniform, the Table 3 stress lets it compress from ~0.45 at the top to 0.53 at the
   bottom, and eps_p^2 / eps_g^3 is convex).
3. above U_mf the bed is fluidised: dp = W (issue 3, item 11), and the U where dp reaches W
   is the analytic U_mf within 10 %.  In the 25 mm bed Table 3's granular pressure keeps ~20 %
   of W on the distributor at 2.8 U_mf: that is the model's own eq. 9 at the expanded bed's
   eps_b (reference 1 holds), not a defect, so the weight checks use a bed four times as deep.
   A 100 mm bed (W = 1324 Pa), settled 0.2 s, aerated at 0.65 and 3.6 U_mf: tau_b falls to
   58 Pa (4.4 % of W) and dp = 1264-1271 Pa = 0.955-0.959 W, dp + tau_b = 1.00 W: dp = W
   within 5 % (test_deep_fluidised_bed_carries_its_weight_on_the_gas); the fixed-bed point
   and the plateau give the code's U_mf (test_code_umf_matches_the_analytic_one).
   (All with the shipped collision damping; without it: 0.969 W and 1.011 W.)
"""
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from fempic.case import load_case
from fempic.models.drag import minimum_fluidisation_velocity
from fempic.fem.geometry import TAGS
from fempic.simulation import Simulation

W_, HF, HO, EPS0 = 0.02, 0.0025, 0.0025, 0.56
SHALLOW = dict(H=0.05, LB=0.025, per_parcel=2000, levels=(0.5, 0.8, 1.5, 2.5), n_level=200,
               n_avg=100)
# A bed four times as deep (W = 1324 Pa): the granular pressure a fluidised bed still puts on
# the distributor, tau_p(eps_b) ~ 65-70 Pa at ~3 U_mf with Table 3's stress whatever the bed
# depth, is then ~5 % of W instead of ~19 %.  Coarser parcels keep the count at ~4400.
DEEP = dict(H=0.17, LB=0.1, per_parcel=6000, levels=(0.65, 3.0), n_level=400, n_avg=150,
            n_settle=400)


def _overrides(H, per_parcel):
    return ["obstacle.shape=none", "outlet.model=distributor", f"outlet.width={W_}",
            f"geometry.width={W_}", f"geometry.height={H}", f"geometry.feed_height={HF}",
            f"geometry.outlet_height={HO}", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
            f"particles.per_parcel={per_parcel}", "particles.eps_init=0.01",
            "observe.lines_y=[0.01]"]


def tau_p(case, eps):
    """Harris-Crighton granular pressure, paper eq. (9), written out (Pa)."""
    st, eps_cp = case.stress, case.particles.eps_cp
    e = np.maximum(eps, 0.0)
    return st.p_s * e ** st.beta / np.maximum(eps_cp - e, st.zeta * (1.0 - e))


def _inflow(U):
    def f(x):
        v = np.zeros((2, x.shape[1]))
        v[1] = U
        return v
    return f


def run_sweep(H, LB, per_parcel, levels, n_level, n_avg, n_settle=200):
    """Lay a bed LB high, settle it 0.1 s without gas, then aerate it at each level (units of
    the analytic U_mf) for n_level steps, averaging the last n_avg."""
    comm = MPI.COMM_WORLD
    case = load_case("demos/cases/cylinder_small.toml", _overrides(H, per_parcel))
    sim = Simulation(case, comm=comm)
    par, gas, depth = case.particles, case.gas, case.geometry.depth
    s = math.sqrt(sim.v_parcel / (EPS0 * depth))
    gx = -W_ / 2 + s * (np.arange(int(W_ / s)) + 0.5)
    gx += 0.5 * (W_ - s * gx.size)
    gy = -HO + s * (np.arange(int(LB / s)) + 0.5)
    x = np.stack([a.ravel() for a in np.meshgrid(gx, gy, indexing="ij")], axis=1)
    x += (np.random.default_rng(1).random(x.shape) - 0.5) * 0.2 * s
    if comm.rank != 0:
        x = x[:0]
    sim.reset_parcels(x, np.zeros_like(x))
    mass = comm.allreduce(float(sim.parcels.mass().sum()))
    weight = mass * 9.81 * (1.0 - gas.density / par.density) / (W_ * depth)
    for _ in range(n_settle):        # settle without gas
        sim.step()
    ys = np.concatenate(comm.allgather(sim.parcels.x[:, 1]))
    L = np.percentile(ys, 99.5) + HO                    # bed height
    eps_mean = mass / par.density / (W_ * depth * L)
    U_mf = minimum_fluidisation_velocity(case.drag.model, par.diameter, par.density,
                                         gas.density, gas.viscosity, eps_p=eps_mean,
                                         eps_cp=par.eps_cp)
    ds = ufl.Measure("ds", domain=sim.domain.mesh, subdomain_data=sim.domain.facet_tags)
    p_bottom = fem.form(sim.gas.p * ds(TAGS["outlet"]))
    mu, d, rho_g = gas.viscosity, par.diameter, gas.density
    rows = []
    for k in levels:
        sim.gas.set_velocity(TAGS["outlet"], _inflow(k * U_mf / (1.0 - eps_mean)))
        acc = []
        for i in range(n_level):
            sim.step()
            if i < n_level - n_avg:
                continue
            dp = comm.allreduce(fem.assemble_scalar(p_bottom)) / W_
            U = -sim.gas.flux(TAGS["outlet"]) / W_
            e = sim.eps_p.x.array
            eg = 1.0 - e
            f = sim.eps_p.copy()
            f.x.array[:] = 180 * mu * e ** 2 / (eg ** 3 * d ** 2)
            ergun_A = sim.proj.integral(f) / W_          # Pa / (m/s)
            f.x.array[:] = 2 * rho_g * e / (eg ** 3 * d)
            ergun_B = sim.proj.integral(f) / W_          # Pa / (m/s)^2
            ergun = ergun_A * U + ergun_B * U ** 2
            raw = sim.proj.eps_p(sim.parcels, filtered=False).x.array
            f.x.array[:] = (180 * mu * raw ** 2 * U / ((1 - raw) ** 3 * d ** 2)
                            + 2 * rho_g * raw * U ** 2 / ((1 - raw) ** 3 * d))
            ergun_raw = sim.proj.integral(f) / W_
            eps_b = comm.allreduce(fem.assemble_scalar(
                fem.form(sim.eps_p * ds(TAGS["outlet"])))) / W_
            phi_b = comm.allreduce(fem.assemble_scalar(fem.form(sim.phi * ds(TAGS["outlet"])))) / W_
            raw_max = comm.allreduce(raw.max(initial=0.0), op=MPI.MAX)
            acc.append((U, dp, ergun, tau_p(case, eps_b), eps_b, phi_b, ergun_raw, raw_max, ergun_A,
                        ergun_B))
        U, dp, ergun, tau_b, eps_b, phi_b, ergun_raw, raw_max, A, B = np.mean(acc, axis=0)
        rows.append(dict(k=k, U=U, dp=dp, ergun=ergun, tau_b=tau_b, eps_b=eps_b, phi_b=phi_b,
                         ergun_raw=ergun_raw, raw_max=raw_max, A=A, B=B))
    out = dict(rows=rows, weight=weight, U_mf=U_mf, eps_mean=eps_mean, L=L)
    print(f"\nfluidisation ({1e3 * LB:g} mm bed): W = {weight:.2f} Pa, L = {L * 1e3:.2f} mm, "
          f"mean eps_p = {eps_mean:.4f}, analytic U_mf = {U_mf * 1e3:.3f} mm/s")
    for r in rows:
        print(f"  U = {r['U'] * 1e3:7.3f} mm/s ({r['U'] / U_mf:.2f} U_mf): dp = {r['dp']:7.2f} Pa,"
              f" Ergun(eps field) = {r['ergun']:7.2f}, eps_b = {r['eps_b']:.4f}, "
              f"tau_p(eps_b) = {r['tau_b']:6.2f}, phi_b = {r['phi_b']:6.2f}, dp + phi_b = "
              f"{r['dp'] + r['phi_b']:7.2f}, Ergun(raw eps) = {r['ergun_raw']:7.2f}, "
              f"raw eps max {r['raw_max']:.3f}")
    return out


@pytest.fixture(scope="module")
def sweep():
    return run_sweep(**SHALLOW)


@pytest.fixture(scope="module")
def deep():
    return run_sweep(**DEEP)


def test_bed_momentum_balance(sweep):
    W = sweep["weight"]
    for r in sweep["rows"]:
        # phi = tau_p(eps^{n+1}), the packing's target; eps_b is the filtered eps_p the parcels
        # realised after the (smooth) correction, which differs from the target by the filter's
        # damping of the correction's short wavelengths (fempic.simulation step 6): 2 %
        assert r["phi_b"] == pytest.approx(r["tau_b"], rel=0.02), r
        assert r["dp"] + r["phi_b"] == pytest.approx(W, rel=0.05), r


def test_pressure_drop_below_umf_follows_ergun(sweep):
    below = [r for r in sweep["rows"] if r["U"] < 0.9 * sweep["U_mf"]]
    assert len(below) >= 2
    for r in below:
        assert r["dp"] == pytest.approx(r["ergun"], rel=0.10), r
    # and it rises with U
    assert below[1]["dp"] > below[0]["dp"] * 1.3


def test_deep_fluidised_bed_carries_its_weight_on_the_gas(deep):
    """Well above U_mf the gas carries the bed: dp = W within 5 % (the issue's tolerance class;
    the granular pressure left on the distributor, tau_b ~ 70 Pa, is the model's own, eq. 9 at
    the expanded bed's eps_b, ~5 % of this W), and the whole-bed balance dp + tau_b = W holds
    within 3 %.  Measured: see docs/verification.md."""
    W = deep["weight"]
    above = [r for r in deep["rows"] if r["U"] > 2.5 * deep["U_mf"]]
    assert above
    for r in above:
        assert r["dp"] == pytest.approx(W, rel=0.05), r
        assert r["dp"] + r["phi_b"] == pytest.approx(W, rel=0.03), r
        assert r["phi_b"] < 0.06 * W, r


def test_code_umf_matches_the_analytic_one(deep):
    """The code's U_mf as a rig measures it (Kunii & Levenspiel): the fixed-bed line through
    the origin and the measured point below U_mf (dp is linear in U there to ~1e-3: the
    quadratic Ergun term is 2 rho_g d U / (180 mu eps_g) of the linear one), intersected with
    the fluidised plateau dp(3 U_mf).  Two analytic references from the same drag law (eq. 7):
    U_mf of the bed as it is packed, A U + B U^2 = W with A, B the Ergun integrals over the
    fixed bed's measured eps_p field; and the textbook U_mf at the bed's mean eps_p.
    Tolerance 10 % (the issue's).  Measured (0.2 s settle): 14.49 mm/s vs 14.60 (field, -0.8 %)
    and 13.68 (mean eps_p, +5.9 %); with a 0.1 / 0.4 s settle 14.26 / 14.52 vs 14.77 / 14.43
    (field) and 13.93.  The bed must have settled first: after 0.1 s a point at 0.35 U_mf
    still read 1.45 x its Ergun value (the bed creeping down through the gas; 1.17 x after
    0.4 s), which is why the fixed-bed point sits at 0.65 U_mf."""
    U_mf, W = deep["U_mf"], deep["weight"]
    fixed = [r for r in deep["rows"] if r["U"] < 0.9 * U_mf]
    plateau = [r for r in deep["rows"] if r["U"] > 2.5 * U_mf]
    assert len(fixed) == 1 and len(plateau) == 1
    (f,), (pl,) = fixed, plateau
    assert f["dp"] == pytest.approx(f["ergun"], rel=0.10), f      # a fixed bed: Ergun
    U_code = f["U"] * pl["dp"] / f["dp"]
    A, B = f["A"], f["B"]
    U_field = (-A + math.sqrt(A * A + 4.0 * B * W)) / (2.0 * B)
    print(f"\ncode's U_mf = {U_code * 1e3:.3f} mm/s; analytic: {U_field * 1e3:.3f} (the fixed "
          f"bed's eps_p field), {U_mf * 1e3:.3f} (mean eps_p {deep['eps_mean']:.4f})")
    assert U_code == pytest.approx(U_field, rel=0.10)
    assert U_code == pytest.approx(U_mf, rel=0.10)
