"""Parameter studies (fempic.study.sweep, .runner, .calibration): sweep and sensitivity end to
end, the noise flagging,
root-finder, and the paper's physics on the fast case (zones; m_dot rising with eps_cp)."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fempic.study import calibration, runner, sweep
from fempic.case import apply_overrides, load_case
from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
TINY = ["--set", "time.end=0.03", "--set", "time.sample_window=0.03", "--set", "mesh.size=0.004"]


# ---------------------------------------------------------------- pure pieces, synthetic numbers

def _run(m_dot, vy):
    return dict(m_dot=m_dot, k=1.2, profile_x=list(np.arange(len(vy)) * 1e-3),
                profile_vy=list(vy))


def test_noise_floor_and_flags_on_synthetic_numbers():
    v = np.array([-0.2, -0.3, -0.25, -0.3, -0.2])
    base, reseed = _run(100.0, v), _run(101.0, v * (1 + np.array([.01, -.01, .01, -.01, .01])))
    noise = sweep.noise_floor(base, reseed, 0.05)
    # by hand: every bin deviates by 1 %, so Delta = 0.01 and S_v_noise = 0.01 / 0.05 = 0.2;
    # |S_m_noise| = (101 - 100) / 100 / 0.05 = 0.2
    assert noise["S_v_noise"] == pytest.approx(0.2, rel=1e-12)
    assert noise["S_m_noise"] == pytest.approx(0.2, rel=1e-12)
    # a parameter whose +-5 % runs change the profile by 3 % / 0.5 % and m_dot by +4 % / -0.5 %
    runs = {+0.05: _run(104.0, v * 1.03), -0.05: _run(99.5, v * 0.995)}
    e = sweep.sensitivity_entry("stress.p_s", 100.0, base, runs, noise)
    assert e["sides"]["+0.05"]["S_v"] == pytest.approx(0.6, rel=1e-12)
    assert e["sides"]["-0.05"]["S_v"] == pytest.approx(0.1, rel=1e-12)
    assert e["S_v"] == pytest.approx(0.35, rel=1e-12)
    assert e["sides"]["+0.05"]["S_m"] == pytest.approx(0.8, rel=1e-12)       # 0.04 / 0.05
    assert e["sides"]["-0.05"]["S_m"] == pytest.approx(0.1, rel=1e-12)       # -0.005 / -0.05
    assert e["S_m"] == pytest.approx(0.45, rel=1e-12)
    assert not e["S_v_below_noise"] and not e["S_m_below_noise"]
    # the same sensitivities against a larger noise floor are flagged
    big = dict(noise, S_v_noise=0.5, S_m_noise=0.5)
    e2 = sweep.sensitivity_entry("stress.p_s", 100.0, base, runs, big)
    assert e2["S_v_below_noise"] and e2["S_m_below_noise"]
    assert sweep.flag_below_noise(0.3, 0.3) and not sweep.flag_below_noise(-0.31, 0.3)
    assert sweep.flag_below_noise(float("nan"), 0.1)          # unresolved counts as noise


def test_sensitivity_skips_a_side_outside_the_allowed_range(tmp_path):
    case = load_case(SMALL)
    jobs, skipped = sweep.sensitivity_cases(case, ["walls.r_t", "walls.r_n"], 0.05, tmp_path)
    # r_t = 0.99 * 1.05 > 1 is not a retention coefficient: only its -5 % side runs
    assert [(n, sq) for n, sq, _, _ in jobs] == [("base", 0), ("reseed", 0), ("walls.r_t", -0.05),
                                                ("walls.r_n", 0.05), ("walls.r_n", -0.05)]
    assert skipped["walls.r_t"][0]["sigma_q"] == 0.05 and "r_t" in skipped["walls.r_t"][0]["reason"]
    assert jobs[1][2].particles.seed == case.particles.seed + 1
    assert jobs[2][2].walls.r_t == pytest.approx(0.99 * 0.95, rel=1e-12)


def test_secant_log_finds_a_root_within_bounded_evaluations():
    calls = []

    def f(p):                       # increasing in p, root at p = 20, like m_dot(p_s) - target
        calls.append(p)
        return 0.3 * math.log(p / 20.0)
    r = calibration.secant_log(f, 8.0, None, 0.02, 6, 0.1, 1000.0)
    assert r["converged"] and abs(f(r["x"])) <= 0.02 and len(r["evals"]) <= 6
    assert r["evals"][1][0] == pytest.approx(24.0)   # f(8) < 0: the second point is 3x above
    flat = calibration.secant_log(lambda p: 0.5, 8.0, None, 0.02, 4, 0.1, 1000.0)
    assert not flat["converged"] and len(flat["evals"]) == 4


def test_workers():
    assert runner.workers_for(5, comm_size=2) == 1
    assert 1 <= runner.workers_for(5) <= 5 and runner.workers_for(1) == 1


# ---------------------------------------------------------------- end to end on a tiny case

def _summary(d):
    return json.loads((Path(d) / "summary.json").read_text())


def test_sweep_end_to_end(tmp_path):
    out = tmp_path / "sw"
    assert main(["sweep", str(SMALL), "--param", "stress.p_s", "--values", "30,100", *TINY,
                 "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [float(r["value"]) for r in rows] == [30.0, 100.0]
    assert (out / "sweep.png").is_file()
    for r, v in zip(rows, (30, 100)):
        s = _summary(out / f"p_s={v}")
        assert s["case"]["stress"]["p_s"] == v           # each run got its value
        assert float(r["m_dot"]) == pytest.approx(s["mass_flux"], rel=1e-12)
        assert float(r["k"]) == pytest.approx(s["k"], rel=1e-12)
        assert float(r["lost_kg"]) == 0 and float(r["m_dot"]) >= 0


def test_attempt_retries_a_failed_run_once_with_another_seed(tmp_path):
    """A run that fails is made once more with particles.seed + 1000; a second failure is a
    RunFailed naming both; a case the validation refuses is not retried."""
    from fempic.errors import CaseError, RunFailed, SolverError
    case = load_case(SMALL)
    seeds = []

    def flaky(c, d):                         # fails with the case's own seed only
        seeds.append(c.particles.seed)
        if c.particles.seed == case.particles.seed:
            raise SolverError("gas pressure solve diverged (made to fail)")
        return dict(m_dot=1.0, run_dir=str(d))
    res = runner.attempt(case, tmp_path, flaky, log=lambda s: None)
    assert seeds == [1, 1001] and res["retried_with_seed"] == 1001
    seeds.clear()

    def broken(c, d):
        seeds.append(c.particles.seed)
        raise SolverError(f"diverged with seed {c.particles.seed}")
    with pytest.raises(RunFailed, match="failed twice.*diverged with seed 1;.*seed 1001"):
        runner.attempt(case, tmp_path, broken, log=lambda s: None)
    assert seeds == [1, 1001]
    seeds.clear()

    def refused(c, d):
        seeds.append(c.particles.seed)
        raise CaseError("stress.p_s = -1.0: must be > 0")
    with pytest.raises(RunFailed, match="p_s"):
        runner.attempt(case, tmp_path, refused, log=lambda s: None)
    assert seeds == [1]


def test_a_sweep_reports_a_run_that_fails_twice_and_goes_on(tmp_path):
    """packing.max_it = 1 with raise_on_failure: the packing Newton cannot converge in one
    iteration in the dense bed, so that run stops at its first step (SolverError), with either
    seed; the sweep's other value runs, sweep.csv has the failed row with NaN figures and its
    reason, and the command ends with status 1."""
    out = tmp_path / "sw"
    assert main(["sweep", str(SMALL), "--param", "packing.max_it", "--values", "1,60", *TINY,
                 "--set", "packing.raise_on_failure=true", "--out", str(out)]) == 1
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert "failed twice" in rows[0]["failed"] and "packing" in rows[0]["failed"]
    assert math.isnan(float(rows[0]["m_dot"])) and rows[1]["failed"] == ""
    assert float(rows[1]["m_dot"]) > 0 and float(rows[1]["lost_kg"]) == 0


def test_sensitivity_end_to_end(tmp_path):
    out = tmp_path / "se"
    assert main(["sensitivity", str(SMALL), "--params", "stress.p_s", "--rel", "0.05", *TINY,
                 "--out", str(out)]) == 0
    rep = json.loads((out / "sensitivity.json").read_text())
    assert (out / "sensitivity.png").is_file()
    (e,) = rep["parameters"]
    m0 = _summary(out / "base")["mass_flux"]
    mp, mm = (_summary(out / f"p_s_{s}")["mass_flux"] for s in ("plus", "minus"))
    assert _summary(out / "p_s_plus")["case"]["stress"]["p_s"] == pytest.approx(105.0)
    # eq. 12 by hand from the runs' m_dot
    assert e["sides"]["+0.05"]["S_m"] == pytest.approx((mp - m0) / m0 / 0.05, rel=1e-9)
    assert e["sides"]["-0.05"]["S_m"] == pytest.approx((mm - m0) / m0 / -0.05, rel=1e-9)
    assert e["S_m"] == pytest.approx(((mp - m0) / 0.05 + (mm - m0) / -0.05) / (2 * m0), rel=1e-9)
    m_seed2 = _summary(out / "base_seed2")["mass_flux"]
    assert rep["noise"]["S_m_noise"] == pytest.approx(abs(m_seed2 - m0) / m0 / 0.05, rel=1e-9)
    assert e["S_m_below_noise"] == (abs(e["S_m"]) <= rep["noise"]["S_m_noise"])


# ---------------------------------------------------------------- the paper's physics, fast case
# Two real runs of the reduced case (cylinder_small.toml, 0.4 s simulated, the last 0.15 s
# averaged), side by side on two cores: eps_cp = 0.60 (Table 3) and 0.64.  The silo's material
# is fed (and the channel first filled) at eps_cp - 0.05 in both, as a real silo's bulk packs
# relative to its own close packing: with a fixed eps_feed = 0.55 the feed's granular pressure
# tau_p(0.55) falls from 333 to 185 Pa between the two and drives the discharge itself.

PHYS_END, PHYS_WINDOW = 0.4, 0.15
EPS_SUB = 0.8          # packing.eps_sub of the Coulomb run (fempic.models.stress.sub_filter_target)


@pytest.fixture(scope="module")
def eps_cp_pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("phys")
    case = load_case(SMALL, [f"time.end={PHYS_END}", f"time.sample_window={PHYS_WINDOW}"])
    jobs = [(apply_overrides(case, {"particles.eps_cp": e, "particles.eps_feed": e - 0.05,
                                    "particles.eps_init": e - 0.05}), out / f"eps_cp={e}")
            for e in (0.60, 0.64)]
    # the same standard run with the rate-independent frictional stress (fempic.models.frictional),
    # with the packing's sub-filter excess on (as the extension is meant to run), and without
    coulomb = apply_overrides(jobs[0][0], {"frictional.model": "coulomb"})
    jobs.append((apply_overrides(coulomb, {"packing.eps_sub": EPS_SUB}), out / "coulomb"))
    jobs.append((coulomb, out / "coulomb_filtered_only"))
    rows = runner.run_many(jobs, log=lambda s: None)
    names = (0.60, 0.64, "coulomb", "coulomb_filtered_only")
    return {e: (r, _summary(r["run_dir"])) for e, r in zip(names, rows)}


@pytest.mark.xfail(strict=True, reason=(
    "the paper's model (eq. 9 only) has no stagnant zone above the reduced case's cylinder: the "
    "flow is symmetric, k = 1.22 > 1, but the cap moves at 51-55 % of v_far (its slowest "
    "cell), not below 5 %, and (with the shipped collision damping) there is no separation "
    "zone; at full scale with the orifice calibrated to the rig's 261 kg/(m^2 s) neither zone "
    "either (k 1.11).  Eq. 9 has no shear strength: the bed drains like a liquid "
    "(tests/test_discharge_law.py).  No model extension gives all three zones at once on this "
    "case: the Coulomb stress (frictional.model = coulomb, with packing.eps_sub) brings the cap "
    "to 7-10 % of v_far in these 2.5 mm cells (4 % in 1.25 mm cells: a stagnant zone) with a "
    "separation zone, but the bed then moves as a plug and the slip-shear peak is gone (k "
    "0.95-0.97 < 1); a smooth obstacle or side-wall friction bring k > 1 back and the cap "
    "moves (16-24 %); so does the frictional threshold frictional.eps_min 0.56-0.575 (k "
    "1.04-1.06, cap 20-28 %), also at Fig. 5(c)'s lower flux (149: k 1.04, cap 15 %); see "
    "docs/paper-comparison.md"))
def test_three_zones_around_the_cylinder(eps_cp_pair):
    """The paper's Fig. 5 with the paper's model: a stagnant cap above the obstacle (nonzero
    area and height), a slip-shear band beside with the velocity peak k > 1 (eq. 10), a
    separation zone below."""
    row, s = eps_cp_pair[0.60]
    z = s["zones"]
    assert z["separation"]["area"] > 0, z["separation"]
    assert z["stagnant"]["area"] > 0 and z["stagnant"]["height"] > 0, z["stagnant"]
    assert s["k"] > 1, s["k_detail"]


def test_sub_filter_excess_takes_the_clump_apart(eps_cp_pair):
    """The over-packing monitor (summary.json over_packing: the largest unfiltered nodal eps_p,
    averaged over the camera frames of the window) on the Coulomb runs.  Reference: a node's
    control volume cannot hold more solid than its volume (eps_p <= 1); Poisson noise of the
    ~14 parcels per node (half on walls) takes single frames' maxima over ~1000 nodes to
    0.8-1.3 (the paper's model: mean 1.16, measured).  Without packing.eps_sub, parcels the
    Coulomb stress stops on the rough cylinder pile up at single nodes while the 4 mm-filtered
    field stays at 0.65: the monitor climbs over the run to 3.9 (measured mean 3.88), the
    control that shows the test can fail; with
    eps_sub = 0.8 it stays at noise level (measured 0.99 in this fixture; 1.02, seeds 1 and 2
    with mu_wall 0.35)."""
    (_, clump), (_, fixed) = eps_cp_pair["coulomb_filtered_only"], eps_cp_pair["coulomb"]
    c, f = clump["over_packing"], fixed["over_packing"]
    print(f"\nover-packing monitor, mean of the frames' max eps_raw: Coulomb {c}, with eps_sub "
          f"{f}; paper's model {eps_cp_pair[0.60][1]['over_packing']}")
    assert c["eps_raw_max_mean"] > 1.5              # 1.5 x more solid than space, all window
    assert f["eps_raw_max_mean"] < 1.2              # noise level (between 0.94 and 1.16 seen)
    assert f["frames"] >= 10 and c["frames"] >= 10


def test_coulomb_stress_brings_the_cap_near_rest(eps_cp_pair):
    """The frictional extension's gain, against the paper's model as the control (the same
    case, seed and window): the beads' rate-independent Coulomb yield (frictional.model =
    coulomb, phi_f = 25 deg, rough obstacle, packing.eps_sub = 0.8), applied after the packing
    (fempic.simulation, step 6), slows the cap on the cylinder, the slowest field cell on its
    top, from 55 % of v_far to 7-10 % (measured: this fixture 0.070, k 0.958, m_dot 72.3;
    probes of the same case averaging from 0.25 s, seeds 1 and 2: 0.086 and 0.070, k 0.954
    and 0.968), and a separation zone appears below.  The bound, 0.3 x the control (0.164), lies
    above what the friction reaches when it acts before the packing, whose isotropic correction
    undoes it (0.194; the cap then circulates at 19-25 %).
    What it costs: the bed moves as a plug and the slip-shear peak goes (k 0.95-0.98; see
    test_three_zones_around_the_cylinder).  docs/paper-comparison.md."""
    (_, s0), (_, s1) = eps_cp_pair[0.60], eps_cp_pair["coulomb"]
    c0, c1 = s0["zones"]["stagnant"]["v_min_frac"], s1["zones"]["stagnant"]["v_min_frac"]
    print(f"\ncap / v_far: paper's model {c0:.3f} (k {s0['k']:.3f}), coulomb {c1:.3f} "
          f"(k {s1['k']:.3f}); coulomb zones {s1['zones']['stagnant']}, separation "
          f"{s1['zones']['separation']['area']:.3g} m^2, m_dot {s0['mass_flux']:.1f} -> "
          f"{s1['mass_flux']:.1f}")
    assert c1 < 0.3 * c0
    assert s1["zones"]["separation"]["area"] > 0, s1["zones"]["separation"]


def test_m_dot_rises_with_eps_cp(eps_cp_pair):
    """The paper: m_dot rises with eps_cp (its Fig. 9, and Table 4: a higher eps_cp needs a
    lower p_s for the same flux).  Measured with the shipped case (collision damping on, feed at
    eps_cp - 0.05), 0.6 s, last 0.25 s: 328.6 +- 1.2, 350.6 +- 0.9, 372.5 +- 1.3 kg/(m^2 s) at
    eps_cp 0.56, 0.60, 0.64; a second seed at 0.60 gives 351.0, so the +6 % steps are far above
    the run-to-run scatter.  (With eps_feed fixed at 0.55, m_dot *falls*: 452, 351, 356.)"""
    (r0, _), (r1, _) = eps_cp_pair[0.60], eps_cp_pair[0.64]
    # the rise must exceed twice the combined batch-means error of the two m_dot (2 sigma)
    assert r1["m_dot"] - r0["m_dot"] > 2 * math.hypot(r0["m_dot_err"], r1["m_dot_err"]), (
        r0["m_dot"], r0["m_dot_err"], r1["m_dot"], r1["m_dot_err"])


def test_eps_cp_runs_conserve_mass(eps_cp_pair):
    """The physics runs themselves are sound: no parcel lost, discharge > 0 (the Coulomb run
    too)."""
    for r, s in eps_cp_pair.values():
        assert s["mass_balance"]["lost"] == 0 and r["lost_kg"] == 0
        assert s["mass_balance"]["injected"] == pytest.approx(
            s["mass_balance"]["inside"] + s["mass_balance"]["exited"], rel=1e-12)
        assert r["m_dot"] > 0
