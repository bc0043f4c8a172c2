"""A mesh made once (`fempic mesh CASE -o FILE.msh`) and read by the runs (mesh.file, --mesh).

Reference: the gmsh path itself.  `fempic mesh` writes the mesh gmsh makes for the case (binary
MSH, the coordinates to the bit), so a run from the file has the cells, tags and node order of
a run meshed by gmsh, and therefore the same numbers step for step: bitwise equality.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fempic.case import CaseError, apply_overrides, load_case
from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
# 4 mm cells (1007 triangles, 12.3k parcels)
TINY = ["mesh.size=0.004", "time.end=0.01", "time.sample_window=0.005", "output.every=0.01"]


def _set(*keys):
    return [a for k in keys for a in ("--set", k)]


@pytest.fixture(scope="module")
def msh(tmp_path_factory):
    """The small case's mesh at 4 mm, written by `fempic mesh`."""
    path = tmp_path_factory.mktemp("mesh") / "small.msh"
    assert main(["mesh", str(SMALL), *_set("mesh.size=0.004"), "-o", str(path)]) == 0
    return path


def _status(capsys, *argv):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_run_from_the_file_is_the_gmsh_run(msh):
    """Same cells, same initial parcels, and after 10 steps the same fields to the bit."""
    from fempic.simulation import Simulation
    case = load_case(SMALL, TINY)
    sims = [Simulation(case), Simulation(apply_overrides(case, {"mesh.file": str(msh)}))]
    a, b = sims
    cells = [s.domain.mesh.topology.index_map(2).size_global for s in sims]
    assert cells[0] == cells[1] == 1007
    assert np.array_equal(a.domain.mesh.geometry.x, b.domain.mesh.geometry.x)
    assert np.array_equal(a.domain.facet_tags.values, b.domain.facet_tags.values)
    assert len(a.parcels) == len(b.parcels) > 10000
    for _ in range(10):
        a.step()
        b.step()
    for name in ("u", "p", "eps_g"):
        assert np.array_equal(getattr(a.gas, name).x.array, getattr(b.gas, name).x.array), name
    assert np.array_equal(a.parcels.x, b.parcels.x) and np.array_equal(a.parcels.v, b.parcels.v)


def test_outputs_record_the_mesh_and_restart_checks_it(msh, tmp_path, capsys):
    """case.toml holds mesh.file absolute; summary.json's provenance.mesh the file, its sha256
    and the fingerprint; a restart on the same bytes (even at another path) continues, one on
    another mesh file is refused."""
    run = tmp_path / "run"
    here = Path.cwd()
    os.chdir(msh.parent)                     # --mesh: relative to the current directory
    try:
        code = main(["run", str(SMALL), *_set(*TINY, "output.checkpoint_every=0.01"),
                     "--mesh", msh.name, "--out", str(run)])
    finally:
        os.chdir(here)
    assert code == 0
    ran = tomllib.loads((run / "case.toml").read_text())
    assert ran["mesh"]["file"] == str(msh)
    s = json.loads((run / "summary.json").read_text())
    rec = s["provenance"]["mesh"]
    assert rec["source"] == "file" and rec["file"] == str(msh) and rec["cells"] == s["cells"]
    assert rec["sha256"] == hashlib.sha256(msh.read_bytes()).hexdigest()
    assert len(rec["fingerprints"]) == 1 and rec["fingerprints"][0][0] == s["cells"]
    ck = json.loads((run / "checkpoint" / "checkpoint.json").read_text())
    assert ck["mesh"]["sha256"] == rec["sha256"]
    # the run dir's case.toml re-runs it, from anywhere
    copy = tmp_path / "elsewhere" / "same.msh"
    copy.parent.mkdir()
    shutil.copy(msh, copy)
    assert main(["run", str(run / "case.toml"), *_set("time.end=0.0105"), "--restart",
                 str(run)]) == 0
    assert main(["run", str(run / "case.toml"), *_set("time.end=0.011"), "--mesh", str(copy),
                 "--restart", str(run)]) == 0
    assert json.loads((run / "summary.json").read_text())["steps"] == 22
    other = tmp_path / "other.msh"           # the same geometry at 5 mm
    assert main(["mesh", str(SMALL), *_set("mesh.size=0.005"), "-o", str(other)]) == 0
    capsys.readouterr()
    code, err = _status(capsys, "run", run / "case.toml", "--set", "time.end=0.012",
                        "--mesh", other, "--restart", run)
    assert code == 2 and "is not the checkpoint's mesh" in err, err


@pytest.mark.mpi
def test_two_ranks_read_the_file(msh, tmp_path):
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")
    out = tmp_path / "mpi"
    r = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                        sys.executable, "-m", "fempic", "run", str(SMALL),
                        *_set("mesh.size=0.004", "time.end=0.002", "time.sample_window=0.001",
                              "output.every=0.01"),
                        "--mesh", str(msh), "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    rec = s["provenance"]["mesh"]
    assert s["ranks"] == 2 and s["cells"] == rec["cells"] == 1007    # the serial count
    assert len(rec["fingerprints"]) == 2
    assert sum(f[0] for f in rec["fingerprints"]) == 1007            # owned cells per rank


def test_a_file_of_another_case_exits_2_naming_mesh_file(msh, tmp_path, capsys):
    code, err = _status(capsys, "run", SMALL, "--set", "geometry.width=0.05", "--mesh", msh,
                        "--out", tmp_path / "o")
    assert code == 2, err
    assert f'mesh.file = "{msh}": its bounding box x in [-0.02, 0.02] does not match ' \
           "geometry.width = 0.05" in err, err
    code, err = _status(capsys, "run", SMALL, "--set", "obstacle.shape=plate", "--mesh", msh,
                        "--out", tmp_path / "o")
    assert code == 2 and "mesh.file" in err and "its obstacle" in err, err
    code, err = _status(capsys, "run", SMALL, "--set", "geometry.dim=3", "--mesh", msh,
                        "--out", tmp_path / "o")
    assert code == 2 and "its cells are 2-D, geometry.dim = 3" in err, err
    assert not (tmp_path / "o" / "summary.json").exists()
    code, err = _status(capsys, "check", SMALL, "--set", "outlet.width=0.01", "--mesh", msh)
    assert code == 2 and "its outlet (physical group 3) spans x in [-0.004, 0.004]" in err, err
    code, err = _status(capsys, "check", SMALL, "--set", "mesh.size=0.004", "--mesh", msh)
    assert code == 0, err
    junk = tmp_path / "junk.msh"
    junk.write_text("not a mesh\n")
    code, err = _status(capsys, "run", SMALL, "--mesh", junk, "--out", tmp_path / "o")
    assert code == 2 and "mesh.file" in err and "gmsh cannot read it" in err, err


def test_a_missing_file_exits_2_naming_the_key(tmp_path, capsys):
    for argv in (["--mesh", tmp_path / "nope.msh"], ["--set", f"mesh.file={tmp_path}/nope.msh"]):
        code, err = _status(capsys, "run", SMALL, *argv, "--out", tmp_path / "o")
        assert code == 2 and f'mesh.file = "{tmp_path}/nope.msh": no such file' in err, err
        assert not (tmp_path / "o").exists()
    code, err = _status(capsys, "check", SMALL, "--mesh", tmp_path / "nope.msh")
    assert code == 2 and "mesh.file" in err


def test_paths_are_the_case_files_folder_s_or_the_current_directory(msh, tmp_path,
                                                                    monkeypatch):
    sub = tmp_path / "cases"
    sub.mkdir()
    shutil.copy(msh, sub / "m.msh")
    (sub / "c.toml").write_text(SMALL.read_text().replace("[mesh]", '[mesh]\nfile = "m.msh"'))
    monkeypatch.chdir(msh.parent)            # holds small.msh, not m.msh
    assert load_case(sub / "c.toml").mesh.file == str(sub / "m.msh")
    assert load_case(sub / "c.toml", ["mesh.file=small.msh"]).mesh.file == str(msh)
    assert load_case(None).mesh.file == ""
    with pytest.raises(CaseError, match=r'mesh\.file = "m\.msh": no such file'):
        load_case(None, ["mesh.file=m.msh"])


def test_studies_do_not_vary_the_mesh_under_a_file(msh):
    from fempic.study.sweep import sensitivity_cases, sweep_cases
    case = load_case(SMALL, ["mesh.size=0.004", f"mesh.file={msh}"])
    with pytest.raises(CaseError, match=r"--param varies mesh\.size with mesh\.file"):
        sweep_cases(case, "mesh.size", [0.003, 0.005], Path("unused"))
    with pytest.raises(CaseError, match=r"--params varies geometry\.width with mesh\.file"):
        sensitivity_cases(case, ["stress.p_s", "geometry.width"], 0.05, Path("unused"))
    assert len(sweep_cases(case, "stress.p_s", [50, 200], Path("unused"))) == 2
