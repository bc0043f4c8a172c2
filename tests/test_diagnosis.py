"""Synthetic measurements and the comparison (fempic.diagnosis), on profiles with known values."""
import numpy as np
import pytest

from fempic import diagnosis
from fempic.case import CaseError, load_case
from fempic.measured import MeasuredData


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
