"""Case files: defaults, overrides, validation errors, TOML round trips."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from fempic.case import (Case, CaseError, apply_overrides, case_from_dict, case_to_dict,
                         case_to_toml, default_lines_y, get_value, load_case, parse_override)

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "demos" / "cases" / "cylinder.toml"
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"


def _raw(path):
    return tomllib.loads(Path(path).read_text())


@pytest.mark.parametrize("path", [CASE1, SMALL])
def test_loaded_values_equal_the_file(path):
    """Every key written in the shipped files is loaded with exactly that value."""
    d = case_to_dict(load_case(path))
    for section, table in _raw(path).items():
        for key, value in table.items():
            assert d[section][key] == value, f"{section}.{key}"


def test_defaults_are_the_papers_case_1():
    """No file at all gives the values of demos/cases/cylinder.toml (case 1)."""
    default = load_case(None)
    assert default == load_case(CASE1) == Case()
    d = case_to_dict(default)
    for section, table in _raw(CASE1).items():
        for key, value in table.items():
            assert d[section][key] == value, f"{section}.{key}"
    # Table 3 values that the paper states (independent of the file)
    assert (default.stress.p_s, default.stress.beta, default.stress.zeta) == (100.0, 3.0, 1e-7)
    assert (default.walls.r_n, default.walls.r_t, default.particles.eps_cp) == (0.9, 0.99, 0.6)


def test_override_values_are_parsed_as_toml():
    assert parse_override("stress.p_s=8") == ("stress.p_s", 8)
    assert parse_override("obstacle.shape=plate") == ("obstacle.shape", "plate")
    assert parse_override('obstacle.shape="cube"') == ("obstacle.shape", "cube")
    assert parse_override("observe.lines_y=[0.169,0.105]") == ("observe.lines_y", [0.169, 0.105])
    assert parse_override("solver.pressure.ksp_rtol=1e-8") == ("solver.pressure.ksp_rtol", 1e-8)
    case = load_case(SMALL, ["stress.p_s=8", "obstacle.shape=plate", "particles.seed=7",
                             "observe.lines_y=[0.06,0.03]", "solver.pressure.pc_type=gamg",
                             "geometry.dim=3"])
    assert case.stress.p_s == 8.0 and isinstance(case.stress.p_s, float)  # int accepted
    assert case.obstacle.shape == "plate"
    assert case.particles.seed == 7 and isinstance(case.particles.seed, int)
    assert case.observe.lines_y == (0.06, 0.03)
    assert case.solver.pressure == {"pc_type": "gamg"}
    assert case.geometry.dim == 3
    # untouched keys keep the file's values
    assert case.outlet.width == _raw(SMALL)["outlet"]["width"]


def test_apply_overrides_accepts_strings_and_mappings():
    base = load_case(SMALL)
    a = apply_overrides(base, ["particles.eps_cp=0.62"])
    b = apply_overrides(base, {"particles.eps_cp": 0.62})
    assert a == b and a.particles.eps_cp == 0.62 and base.particles.eps_cp == 0.60
    assert get_value(a, "particles.eps_cp") == 0.62


def test_model_coefficients():
    """A family's section holds every coefficient its model declares, defaults filled in; an
    optional one that is omitted stays absent (the model says what that means)."""
    c = load_case(SMALL, ["damping.model=relaxation", "damping.tau_D=2e-3", "walls.mu_w=0.3"])
    assert c.damping.coeffs == {"tau_D": 2e-3, "e": 0.9}
    assert c.walls.mu_w == 0.3 and c.walls.coeffs["mu_w"] == 0.3
    assert load_case(None).walls.coeffs == {"r_n": 0.9, "r_t": 0.99, "mu_w": 0.0,
                                            "janssen_k": 1.0,   # friction off by default
                                            "wall_stress": "tau_p", "eps_contact": 0.45}
    # without tau_D the relaxation model estimates it: it is absent, and reads as None
    relax = load_case(SMALL, ["damping.model=relaxation"]).damping
    assert relax.coeffs == {"e": 0.9} and relax.tau_D is None
    with pytest.raises(AttributeError, match="damping.tau_X"):
        relax.tau_X
    with pytest.raises(CaseError, match=r"damping\.tau_D = 0\.0: must be > 0"):
        load_case(SMALL, ["damping.model=relaxation", "damping.tau_D=0"])
    with pytest.raises(CaseError, match=r"damping\.tau_D = 0\.1: unknown key .*relaxation"):
        load_case(SMALL, ["damping.model=none", "damping.tau_D=0.1"])   # not a coefficient of "none"


def test_switching_a_model_keeps_only_the_coefficients_it_declares():
    """--set section.model=OTHER drops the old model's coefficients the new one does not read
    (and keeps the shared ones); a coefficient set after the switch is checked against it."""
    c = load_case(SMALL, ["frictional.model=schaeffer", "frictional.angle_deg=30",
                          "frictional.gamma_0=0.5", "frictional.model=coulomb"])
    assert c.frictional.model == "coulomb" and c.frictional.angle_deg == 30.0
    assert "gamma_0" not in c.frictional.coeffs and c.frictional.max_it == 30
    assert load_case(SMALL, ["damping.model=none"]).damping.coeffs == {}
    off = apply_overrides(c, {"frictional.model": "none"})
    assert off.frictional.coeffs == {}


BAD = [
    ("particles.eps_cp=1.2", r"particles\.eps_cp = 1\.2: must be in \(0, 1\)"),
    ("particles.eps_cp=0", r"particles\.eps_cp = 0\.0: must be in \(0, 1\)"),
    ("particles.eps_init=0.6", r"particles\.eps_init = 0\.6: must be in \(0, eps_cp\)"),
    ("particles.eps_feed=0.7", r"particles\.eps_feed = 0\.7: must be in \(0, eps_cp\)"),
    ("walls.r_n=1.5", r"walls\.r_n = 1\.5: must be in \[0, 1\]"),
    ("walls.r_t=-0.1", r"walls\.r_t = -0\.1: must be in \[0, 1\]"),
    ("stress.p_s=0", r"stress\.p_s = 0\.0: must be > 0"),
    ("stress.beta=-1", r"stress\.beta = -1\.0: must be >= 0"),
    ("stress.zeta=0", r"stress\.zeta = 0\.0: must be > 0"),
    ("stress.p_s=abc", r'stress\.p_s = "abc": must be a number'),
    ("stress.p_s=true", r"stress\.p_s = true: must be a number"),
    ("particles.seed=1.5", r"particles\.seed = 1\.5: must be an integer"),
    ("geometry.dim=4", r"geometry\.dim = 4: must be one of 2, 3"),
    ("obstacle.shape=sphere", r'obstacle\.shape = "sphere": must be one of cylinder, plate'),
    ("drag.model=stokes", r'drag\.model = "stokes": must be one of ergun, wenyu, wenyu_ergun'),
    ("packing.model=soft", r'packing\.model = "soft": must be one of explicit, implicit'),
    ("packing.eps_sub=1.2", r"packing\.eps_sub = 1\.2: must be in \[0, 1\)"),
    ("packing.eps_sub=-0.1", r"packing\.eps_sub = -0\.1: must be in \[0, 1\)"),
    ("damping.model=bgk", r'damping\.model = "bgk": must be one of none, relaxation'),
    ("projection.model=x", r'projection\.model = "x": must be one of filtered, lumped'),
    ("outlet.model=valve", r'outlet\.model = "valve": must be one of closed, distributor, orifice'),
    ("walls.model=slip", r'walls\.model = "slip": must be one of restitution'),
    ("time.dt=7", r"time\.dt = 7\.0: must be smaller than time\.end"),
    ("time.dt=-1e-3", r"time\.dt = -0\.001: must be > 0"),
    ("mesh.size=0", r"mesh\.size = 0\.0: must be > 0"),
    ("geometry.width=-0.1", r"geometry\.width = -0\.1: must be > 0"),
    ("observe.lines_y=[0.05,0.5]", r"observe\.lines_y = \[0\.05, 0\.5\]: every line must lie"),
    ("observe.lines_y=[]", r"observe\.lines_y = \[\]: must be a non-empty list"),
    ("observe.field_cell=0.05", r"observe\.field_cell = 0\.05: must be <= geometry\.width"),
    ("observe.field_cell=-0.001", r"observe\.field_cell = -0\.001: must be >= 0"),
    ("frictional.mu_wall=0.3", r"frictional\.mu_wall = 0\.3: unknown key"),   # model none
    ("stress.ps=8", r"stress\.ps = 8: unknown key.*did you mean stress\.p_s"),
    ("particle.eps_cp=0.6", r"particle\.eps_cp = 0\.6: unknown section \[particle\]"),
    ("solver.foo.ksp_type=cg", r"solver\.foo = .*unknown key.*momentum, pressure"),
    ("stress=3", r"stress = 3: expected section\.key"),
    ("nokey", r"expected KEY=VALUE"),
]


@pytest.mark.parametrize("override,message", BAD)
def test_bad_values_raise_case_error_naming_key(override, message):
    with pytest.raises(CaseError, match=message):
        load_case(SMALL, [override])


def test_bad_case_file(tmp_path):
    with pytest.raises(CaseError, match="not found"):
        load_case(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[stress]\np_s = \n")
    with pytest.raises(CaseError, match="not valid TOML"):
        load_case(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[stress]\np_s = 10\n[gass]\ndensity = 1.2\n")
    with pytest.raises(CaseError, match=r"\[gass\].*unknown section.*did you mean \[gas\]"):
        load_case(unknown)
    notable = tmp_path / "notable.toml"
    notable.write_text("stress = 3\n")
    with pytest.raises(CaseError, match=r"stress = 3: must be a table"):
        load_case(notable)


def test_partial_file_defaults_and_derived_lines(tmp_path):
    """A file listing only some keys: the rest are case 1's; lines_y follows the obstacle."""
    f = tmp_path / "partial.toml"
    f.write_text("[obstacle]\ncenter_y = 0.25\nsize = 0.03\n[stress]\np_s = 8\n")
    c = load_case(f)
    assert c.stress.p_s == 8.0 and c.particles == Case().particles
    yc, L, H = 0.25, 0.03, Case().geometry.height
    expected = [yc, yc + L, yc - L, yc + 0.75 * (H - yc)]   # mid-height, +-L, far above
    assert c.observe.lines_y == pytest.approx(expected, abs=1e-9)
    assert default_lines_y(Case().obstacle, Case().geometry) == (0.2, 0.22, 0.18, 0.35)


@pytest.mark.parametrize("path", [CASE1, SMALL])
def test_toml_round_trip(path, tmp_path):
    case = load_case(path, ["damping.model=relaxation", "damping.tau_D=1e-3",
                            "solver.momentum.ksp_type=gmres", "solver.momentum.ksp_rtol=1e-9"])
    out = tmp_path / "case.toml"
    out.write_text(case_to_toml(case))
    assert load_case(out) == case
    assert case_from_dict(case_to_dict(case)) == case


@settings(max_examples=40, deadline=None)
@given(eps_cp=st.floats(min_value=0.55, max_value=1.0, exclude_min=True, exclude_max=True),
       p_s=st.floats(min_value=1e-6, max_value=1e7, allow_nan=False, allow_infinity=False))
def test_valid_overrides_round_trip(eps_cp, p_s):
    """Any valid eps_cp (above eps_init = eps_feed = 0.55, below 1) and p_s > 0 loads exactly
    and survives a TOML round trip (floats are written with repr, which round-trips)."""
    c = load_case(SMALL, [f"particles.eps_cp={eps_cp!r}", f"stress.p_s={p_s!r}"])
    assert c.particles.eps_cp == eps_cp and c.stress.p_s == p_s
    again = case_from_dict(tomllib.loads(case_to_toml(c)))
    assert again == c


@settings(max_examples=30, deadline=None)
@given(eps_cp=st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0))
       .filter(lambda v: not math.isnan(v)))
def test_invalid_eps_cp_always_rejected(eps_cp):
    with pytest.raises(CaseError, match=r"particles\.eps_cp"):
        apply_overrides(load_case(SMALL), {"particles.eps_cp": eps_cp})


def test_a_registered_model_is_accepted_with_its_coefficients():
    """A model class registered in a family (one class, one decorator line) is accepted by
    case files with the coefficients it declares; names it does not declare are rejected."""
    from fempic.models.damping import DAMPING, NoDamping
    from fempic.registry import Coefficient

    class BGK(NoDamping):
        coefficients = (Coefficient("tau", 0.01, "s", "relaxation time", lo=0, lo_open=True),
                        Coefficient("iterations", 3, kind="int", lo=1))
    try:
        DAMPING.register("bgk")(BGK)
        c = load_case(SMALL, ["damping.model=bgk", "damping.tau=0.2"])
        assert c.damping.model == "bgk" and c.damping.coeffs == {"tau": 0.2, "iterations": 3}
        c = load_case(SMALL, ["damping.model=bgk", "damping.iterations=5", "damping.tau=1"])
        assert c.damping.coeffs == {"tau": 1.0, "iterations": 5}   # int stays int, -> float
        with pytest.raises(CaseError, match=r"damping\.iterations = 2\.5: must be an integer"):
            load_case(SMALL, ["damping.model=bgk", "damping.iterations=2.5"])
        with pytest.raises(CaseError, match=r"damping\.tua = 0\.2: unknown key.*did you mean "
                                            r"damping\.tau"):
            load_case(SMALL, ["damping.model=bgk", "damping.tua=0.2"])
    finally:
        DAMPING.models.pop("bgk", None)
    with pytest.raises(CaseError, match=r'damping\.model = "bgk": must be one of none, '
                                        r'relaxation'):
        load_case(SMALL, ["damping.model=bgk"])


def test_every_key_is_documented():
    """docs/case-files.md names every dotted key a case has (so the docs cannot fall behind)."""
    doc = (ROOT / "docs" / "case-files.md").read_text()
    case = load_case(None, ["damping.model=relaxation", "damping.tau_D=1e-3"])
    for section, table in case_to_dict(case).items():
        for key in table:
            assert f"`{section}.{key}`" in doc, f"{section}.{key} missing from the docs"
    from fempic.registry import families           # and every coefficient of every model
    for name, fam in families().items():
        for model, cls in fam.models.items():
            for key in cls.all_coefficients():
                assert f"`{name}.{key}`" in doc, f"{name}.{key} ({model}) missing from the docs"
