"""The discharge law: the paper's frictionless bed drains like a liquid, the mu(I) bed with
side-wall friction like beads.

Eq. 9's particle stress is an isotropic pressure with no shear strength, so a full bed of the
paper's model carries its weight as a liquid does: the granular pressure at the bottom is the
hydrostatic rho_p eps_p g H, and the material leaves an orifice of width W at Torricelli's
speed sqrt(2 g H).  The mass flow then scales as

    m_dot ~ W^a H^b,   a = 1, b = 1/2            (Torricelli; a liquid through a slot)

whereas a granular material discharges at a rate independent of its fill height, with the
width to the power 3/2 (Beverloo's law for a slot, a = 3/2, b = 0): wall and internal friction
screen the weight (Janssen) and the flow is set by a free-fall arch of size ~W.  This test
measures a and b on the reduced case (no obstacle, the Table 3 model as shipped) from three
runs: fill heights H_tot = height + feed + outlet sections of 0.07 and 0.17 m at W = 8 mm, and
W = 8 and 16 mm at H_tot = 0.07 m.  Every run averages over the same fixed last part of the run
(time.sample_from = "window"): the quasi-steady detector would start late where a flux swings
by more than its 10 %, and the three runs of one law would then be averaged over different
windows.

Measured here (0.3 s runs, last 0.1 s averaged): m_dot 260.2, 441.4 kg/(m^2 s) at H_tot 0.07,
0.17 m (b = 0.60) and 561.9 at W = 16 mm (a = 1.11), with particle seeds 2 and 3 b = 0.594,
0.596 and a = 1.114, 1.109; the longer sweeps of
docs/paper-comparison.md ("The discharge law"): 260.1, 353.3, 521.8 at H_tot 0.07, 0.12, 0.22 m
(b = 0.57-0.61) and 193.4, 353.3, 749.2 at W 4, 8, 16 mm and H_tot 0.12 m (a = 0.98).
Tolerances: a = 1 +- 0.2 and b = 1/2 +- 0.2.  The model's bed is not an incompressible liquid:
its packing at the orifice rises with the head (eq. 9 under the hydrostatic load), which may
put b above 1/2; +-0.2 covers that and still keeps Beverloo's a = 3/2 and b = 0 (what the
rig's beads obey) two and a half tolerances away, so the test tells a liquid from a granular
solid.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from fempic.case import apply_overrides, load_case
from fempic.study.runner import run_many

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
MU_W = 0.3       # glass-bead-on-glass friction coefficient of the right order (0.2-0.4)


@pytest.fixture(scope="module")
def discharge(tmp_path_factory):
    out = tmp_path_factory.mktemp("discharge")
    # the paper's model: its flux is steady from 0.05-0.19 s (the quasi-steady detector's
    # start); 0.3 s runs, the last 0.1 s averaged
    base = load_case(SMALL, ["obstacle.shape=none", "geometry.height=0.05", "time.end=0.3",
                             "time.sample_window=0.1", "time.sample_from=window",
                             "observe.lines_y=[0.03]"])
    runs = {"base": {}, "tall": {"geometry.height": 0.15}, "wide": {"outlet.width": 0.016}}
    # the mu(I) bed with the side-wall friction: 0.8 s runs, the last 0.6 s averaged (its flux
    # settles by ~0.2 s; over 0.06 s windows it then swings by ~10 %, the wide silo's by ~30 %;
    # the tall silo's still falls: over [0.2, 0.6] s b comes out 0.094-0.109 for seeds 1-3)
    granular = apply_overrides(base, {"frictional.model": "mu_i", "packing.eps_sub": 0.8,
                                      "walls.mu_w": MU_W, "time.end": 0.8,
                                      "time.sample_window": 0.6})
    # the longest runs first (the tall mu(I) silo is half of the fixture's time)
    cases = {k: apply_overrides(granular, runs[k[:-4]])
             for k in ("tall_mui", "wide_mui", "base_mui")}
    cases.update({k: apply_overrides(base, v) for k, v in runs.items()})
    res = run_many([(c, out / k) for k, c in cases.items()], log=lambda s: None)
    return {k: (cases[k], r) for k, r in zip(cases, res)}


def _h_tot(case):
    g = case.geometry
    return g.height + g.feed_height + g.outlet_height


def _exponents(discharge, keys):
    """a and b of m_dot ~ W^a H^b from the (base, tall, wide) runs named by keys, each checked
    to have lost nothing and reached a quasi-steady flux; and the three (case, result) pairs."""
    runs = [discharge[k] for k in keys]
    for _, r in runs:
        assert r["lost_kg"] == 0 and r["quasi_steady"], r
    (c0, r0), (ct, rt), (cw, rw) = runs
    b = math.log(rt["m_dot"] / r0["m_dot"]) / math.log(_h_tot(ct) / _h_tot(c0))
    a = math.log(rw["m_dot"] / r0["m_dot"]) / math.log(cw.outlet.width / c0.outlet.width)
    return a, b, runs


def test_frictionless_bed_drains_like_a_liquid(discharge):
    a, b, ((c0, r0), (ct, rt), (cw, rw)) = _exponents(discharge, ("base", "tall", "wide"))
    print(f"\ndischarge law: m_dot {r0['m_dot']:.1f} (H_tot {_h_tot(c0):.2f} m, W 8 mm), "
          f"{rt['m_dot']:.1f} (H_tot {_h_tot(ct):.2f} m), {rw['m_dot']:.1f} (W 16 mm, H_tot "
          f"{_h_tot(cw):.2f} m): "
          f"m_dot ~ W^{a:.3f} H^{b:.3f} (Torricelli W^1 H^0.5; Beverloo W^1.5 H^0)")
    assert b == pytest.approx(0.5, abs=0.2)
    assert a == pytest.approx(1.0, abs=0.2)


def test_the_granular_rheology_with_side_wall_friction_discharges_as_a_granular_solid(discharge):
    """With the mu(I) rheology (frictional.model = mu_i, Jop et al.'s glass-bead coefficients)
    and the front/back walls' friction (walls.mu_w = 0.3), the bed discharges as beads do and
    not as a liquid: its flux does not depend on its fill height (Beverloo's b = 0; the issue's
    |b| < 0.1), and it grows with the orifice's width faster than a liquid's (a > 1.25, half-way
    from Torricelli's a = 1 to Beverloo's 3/2).  The same three cases as the frictionless bed's
    (H_tot 0.07 and 0.17 m at W = 8 mm, W = 8 and 16 mm at H_tot = 0.07 m), 0.8 s each, the
    last 0.6 s averaged.  Measured over three particle seeds (1, 2, 3): b = 0.074, 0.057, 0.073
    and a = 1.652, 1.607, 1.551 (m_dot 32.5-32.7, 34.3-34.9 and 95.2-102.8); the test runs
    seed 1.  b lies 2.5 seed-spreads (sd 0.01) inside its tolerance, a 8 (sd 0.05) above its
    bound; the frictionless bed's b = 0.6 and a = 1.1 (the test above) fail both.

    Beverloo's a = 1.5 +- 0.15 itself is not tested here: these 2.5 mm cells make the 8 mm
    orifice 3.2 cells wide, and a rises from 1.55-1.65 over these 0.8 s to 1.81 over 2 s (the
    last 1 s; the narrow silo's flux 15 % below the resolved one).  In 1.25 mm cells with a
    2 mm filter benchmarks/discharge_law_stiffness.py measures a = 1.44, b = 0.02 (seed 2,
    0.8 s) and a = 1.53, b = -0.03 (seed 1, 2 s) at p_s = 100, at three times this test's cost
    (docs/paper-comparison.md, "The mu(I) silo against eq. 9's stiffness"; at p_s = 10 a loose
    stream runs down the tall silo in these cells, b = 2.11).  Not tested either: the
    flat-bottomed silo's stagnant corners.  The floor's corner nodes move at 4-10 % of the speed
    above the orifice in these cells and at 0.4-1.8 % in 1.25 mm cells, where a liquid's (the
    paper's model's) corners move at 3.1-3.4 %: they creep, with no rigid zone bounded by a
    shear band (docs/paper-comparison.md)."""
    a, b, ((c0, r0), (ct, rt), (cw, rw)) = _exponents(discharge,
                                                       ("base_mui", "tall_mui", "wide_mui"))
    print(f"\nmu(I) and mu_w = {MU_W}: m_dot {r0['m_dot']:.1f}, {rt['m_dot']:.1f} (H_tot "
          f"{_h_tot(ct):.2f} m), {rw['m_dot']:.1f} (W 16 mm): m_dot ~ W^{a:.3f} H^{b:.3f}")
    assert abs(b) < 0.1
    assert a > 1.25


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="the frictional yield stress mu_s phi is a given field "
                   "(eq. 9's phi of the step), not the arch's own mean stress: a Bingham "
                   "material, which arches over the orifice (docs/paper-comparison.md, "
                   "'The mu(I) discharge swings')")
def test_a_cohesionless_bed_between_coulomb_walls_does_not_arch_over_the_orifice(discharge,
                                                                                tmp_path):
    """The mu(I) bed of the Beverloo test with every wall of the silo a Coulomb wall as well
    (frictional.no_slip = walls, mu_wall = mu_w = 0.3, pressed by no more than the column load:
    C4) must still discharge.  A cohesionless material has no unconfined strength and cannot
    arch over an opening (Jenike's critical width is proportional to that strength); glass beads
    clog only through orifices below ~5 bead diameters (To, Lai & Pak, PRL 86, 71, 2001), and
    this one is 75.  Beverloo's law for a flat-bottomed silo has no wall-friction term: the
    flow leaves through the funnel between the stagnant corners either way.  Reference: the
    same bed with traction-free silo walls (the granular test's base run, 32.7 kg/(m^2 s)).
    Tolerance: half of it; the DEM pair of the plate channel (tests/data) changes its flux by a
    factor 1.48 between frictionless and mu = 0.3 gap walls, so walls as rough as the beads
    move a discharge by less than 2.  Measured: the bed arches within 0.1 s and stops (m_dot
    0.52 over 0.05-0.15 s, this run; 0.00 over 0.1-0.3 s), also with the orifice's edges
    refined to 0.5 mm, in 1.25 mm cells, with the yield pressure capped at or replaced by the
    column load and in one balance."""
    c0, r0 = discharge["base_mui"]
    rough = apply_overrides(c0, {"walls.wall_stress": "column", "frictional.no_slip": "walls",
                                 "frictional.mu_wall": MU_W, "frictional.wall_stress": "column",
                                 "time.end": 0.15, "time.sample_window": 0.1})
    r = run_many([(rough, tmp_path / "rough")], log=lambda s: None)[0]
    if r["lost_kg"] != 0:      # not the expected failure: the xfail takes AssertionError only
        raise RuntimeError(f"the run lost {r['lost_kg']} kg")
    print(f"\nmu(I), Coulomb silo walls: m_dot {r['m_dot']:.2f} against {r0['m_dot']:.1f} with "
          "traction-free walls")
    assert r["m_dot"] > 0.5 * r0["m_dot"]
