"""The `fempic` command line: mesh, error handling, dispatch of the other commands."""
from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from fempic.case import load_case
from fempic.cli import main
from fempic.fem.geometry import TAGS

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"


def _fempic(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "fempic", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300, env=dict(os.environ))


def test_mesh_writes_a_msh_file(tmp_path):
    meshio = pytest.importorskip("meshio")
    out = tmp_path / "x.msh"
    r = _fempic("mesh", SMALL, "--set", "obstacle.shape=cube", "-o", out)
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 0
    m = meshio.read(out)
    assert {k: int(v[0]) for k, v in m.field_data.items()} == TAGS
    # cube of side L cut from the W x (H + Hf + Ho) plane: the triangles' area is exact
    import numpy as np
    case = load_case(SMALL, ["obstacle.shape=cube"])
    g = case.geometry
    tri = np.concatenate([c.data for c in m.cells if c.type == "triangle"])
    p = m.points[tri][:, :, :2]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    exact = g.width * (g.height + g.feed_height + g.outlet_height) - case.obstacle.size ** 2
    assert area == pytest.approx(exact, rel=1e-12)


def test_bad_set_exits_2_naming_the_key(tmp_path):
    r = _fempic("mesh", SMALL, "--set", "stress.p_ss=8", "-o", tmp_path / "x.msh")
    assert r.returncode == 2
    assert "stress.p_ss" in r.stderr and "p_s" in r.stderr
    assert not (tmp_path / "x.msh").exists()
    r = _fempic("mesh", SMALL, "--set", "particles.eps_cp=1.2", "-o", tmp_path / "x.msh")
    assert r.returncode == 2 and "particles.eps_cp = 1.2: must be in (0, 1)" in r.stderr


def test_main_returns_status(capsys, tmp_path):
    assert main(["mesh", str(SMALL), "--set", "obstacle.size=0.05", "-o",
                 str(tmp_path / "x.msh")]) == 2
    assert "obstacle.size = 0.05" in capsys.readouterr().err
    assert main(["run"]) == 2                      # missing CASE.toml: argparse usage error
    assert main(["frobnicate"]) == 2
    assert main(["--help"]) == 0


@pytest.fixture
def fake_module(monkeypatch):
    """Install a stand-in module under a name; returns the dict of calls it records."""
    calls = {}

    def install(name, **funcs):
        mod = types.ModuleType(name)
        for fname, ret in funcs.items():
            def f(*a, _fname=fname, _ret=ret, **kw):
                calls[_fname] = a
                calls[_fname + "_kw"] = kw
                return _ret
            setattr(mod, fname, f)
        monkeypatch.setitem(sys.modules, name, mod)
        return calls
    return install


def test_run_dispatches_with_the_overridden_case(fake_module, tmp_path):
    calls = fake_module("fempic.run", run_case={"steps": 1}, format_summary="")
    assert main(["run", str(SMALL), "--set", "stress.p_s=8", "--out", str(tmp_path)]) == 0
    case, out_dir = calls["run_case"]
    assert case == load_case(SMALL, ["stress.p_s=8"]) and out_dir == tmp_path


def test_other_commands_dispatch_with_parsed_arguments(fake_module, tmp_path):
    calls = fake_module("fempic.study.diagnosis", synthesize_cmd=0, compare_cmd=None, diagnose_cmd=3)
    data = tmp_path / "d.csv"
    assert main(["synthesize", str(SMALL), "--effect", "eps_cp=0.62", "--effect",
                 "side_wall_friction=0.3", "--noise", "0.02", "--seed", "5", "--twin", "-o",
                 str(data)]) == 0
    (args,) = calls["synthesize_cmd"]
    assert args.effects == {"eps_cp": 0.62, "side_wall_friction": 0.3}
    assert (args.noise, args.seed, args.output, args.twin) == (0.02, 5, data, True)
    assert args.case == load_case(SMALL) and args.case_path == str(SMALL)
    data.write_text("# mass_flux = 300\ny,x,vy\n0.05,0.001,-0.2\n")  # read before dispatch
    assert main(["compare", str(SMALL), "--measured", str(data), "--out", str(tmp_path)]) == 0
    assert calls["compare_cmd"][0].measured == [data]
    assert calls["compare_cmd"][0].measured_data.mass_flux == 300.0
    assert main(["diagnose", str(SMALL), "--measured", str(data), "--set",
                 "walls.r_n=0.5"]) == 3                     # the function's status is returned
    args = calls["diagnose_cmd"][0]
    assert args.case.walls.r_n == 0.5 and args.overrides == ["walls.r_n=0.5"]
    assert args.out == Path("results") / "cylinder_small-diagnose"

    calls = fake_module("fempic.study.sweep", sweep_cmd=0, sensitivity_cmd=0)
    assert main(["sweep", str(SMALL), "--param", "stress.p_s", "--values", "1,3,10"]) == 0
    assert calls["sweep_cmd"][0].values == [1, 3, 10]
    assert main(["sensitivity", str(SMALL), "--params", "particles.eps_cp,stress.p_s",
                 "--rel", "0.05"]) == 0
    args = calls["sensitivity_cmd"][0]
    assert args.params == ["particles.eps_cp", "stress.p_s"] and args.rel == 0.05
