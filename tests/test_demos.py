"""The demos run end to end (tiny configurations) and their outputs are consistent.

Each demo runs in a subprocess as a user would run it, with `--end` and `--set` making it cheap
(a coarse mesh and 0.02 s simulated, whole run averaged: sample_window = end).  Besides the
files, each run is checked against conservation: the parcel mass ledger closes (lost = 0 and
injected = inside + exited), and the discharge meter agrees with the ledger: over a sampling
window that is the whole run, m_dot * A * T must equal the mass that left through the orifice.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fempic.case import load_case

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--end", "0.02", "--set", "time.sample_window=0.02", "--set", "mesh.size=0.005"]


def _demo(name, *args, mpi=0, timeout=600):
    cmd = [sys.executable, str(ROOT / "demos" / f"{name}.py"), *map(str, args)]
    if mpi:
        cmd = [shutil.which("mpirun"), "--allow-run-as-root", "--oversubscribe", "-n", str(mpi),
               *cmd]
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r.stdout


PLOTS = ("profiles.png", "field.png", "eps_p.png", "m_dot.png")


def _check_run(run_dir, study=False):
    """Outputs exist; the mass ledger closes; the discharge meter agrees with the ledger.
    A study's run (``study``) writes no plots (docs/outputs.md) but its study_run.json."""
    run_dir = Path(run_dir)
    for f in ("summary.json", "profiles.csv", *(("study_run.json",) if study else PLOTS)):
        assert (run_dir / f).is_file(), f"{run_dir / f} missing"
    if study:
        assert not any((run_dir / f).exists() for f in PLOTS), run_dir
    s = json.loads((run_dir / "summary.json").read_text())
    mb = s["mass_balance"]
    assert mb["lost"] == 0 and mb["parcels"]["lost"] == 0
    # the ledger's own round-off: a sum of ~1e4 parcel masses of ~1e-5 kg, relative 1e-12
    assert mb["injected"] == pytest.approx(mb["inside"] + mb["exited"], rel=1e-12)
    assert s["mass_flux"] >= 0
    g = s["case"]["geometry"]
    t0, t1 = s["sampling_window"]
    assert t0 == pytest.approx(0.0, abs=1e-9)         # sample_window = end: the whole run
    # meter vs ledger: same parcels, counted by two independent paths (relative 1e-9: only the
    # float sums differ)
    assert s["mass_flux"] * g["width"] * g["depth"] * (t1 - t0) == pytest.approx(
        mb["exited_by"]["outlet"], rel=1e-9, abs=1e-15)
    return s


def test_cylinder_demo(tmp_path):
    out = _demo("cylinder", *TINY, "--out", tmp_path / "cyl")
    s = _check_run(tmp_path / "cyl")
    assert s["case"]["obstacle"]["shape"] == "cylinder" and s["steps"] == 40
    assert f"m_dot = {s['mass_flux']:.4g}" in out and "paper, case 1" in out
    assert s["mass_balance"]["exited"] > 0           # the orifice discharges from the start


def test_plate_demo(tmp_path):
    _demo("plate", *TINY, "--out", tmp_path / "plate")
    s = _check_run(tmp_path / "plate")
    ob = s["case"]["obstacle"]
    # the reduced plate is 19/20 of the reduced cylinder's 5 mm (the paper's 19 vs 20 mm)
    assert ob["shape"] == "plate" and ob["size"] == pytest.approx(0.005 * 19 / 20, rel=1e-12)


def test_cube_demo(tmp_path):
    _demo("cube", *TINY, "--out", tmp_path / "cube")
    assert json.loads((tmp_path / "cube" / "summary.json").read_text())["case"]["obstacle"][
        "shape"] == "cube"
    _check_run(tmp_path / "cube")


def test_geometry_edit_demo(tmp_path):
    out = _demo("geometry_edit", *TINY, "--out", tmp_path / "ge")
    # fempic's mesh and the gmsh command line's, from the same parameters: the same triangles
    rows = re.findall(r"^\s*(\S+)\s+[\d.]+\s+[\d.]+\s+(\d+)\s+(\d+|-)\s*$", out, re.M)
    assert {r[0] for r in rows} == {"cylinder_20mm", "cylinder_5mm", "moved_up_100mm"}, out
    for name, n_fempic, n_cli in rows:
        if shutil.which("gmsh"):
            assert n_fempic == n_cli, (name, n_fempic, n_cli)
    for name in ("cylinder_2.5mm", "moved_up_15mm"):
        s = _check_run(tmp_path / "ge" / name)
    assert s["case"]["obstacle"]["center_y"] == pytest.approx(0.065)
    assert s["case"]["observe"]["lines_y"][0] == pytest.approx(0.065)


def test_same_flux_demo(tmp_path):
    out = _demo("same_flux", *TINY, "--eps-cp", "0.62", "--max-evals", "1", "--out",
                tmp_path / "sf")
    res = json.loads((tmp_path / "sf" / "same_flux.json").read_text())
    assert (tmp_path / "sf" / "same_flux.png").is_file()
    (case,) = res["cases"]
    # one evaluation at the paper's p_s for eps_cp = 0.62 (Table 4: 5 Pa)
    assert case["eps_cp"] == 0.62 and case["p_s"] == 5.0 and case["runs"] == 1
    assert case["rel_m_dot"] == pytest.approx(case["m_dot"] / res["m_target"] - 1, rel=1e-12)
    for d in ("standard", "standard_seed2", "eps_cp=0.62/p_s=5"):
        _check_run(tmp_path / "sf" / d, study=True)
    assert "Table 4" in out


@pytest.mark.mpi
def test_cylinder_demo_on_two_ranks(tmp_path):
    if shutil.which("mpirun") is None:
        pytest.skip("mpirun not found")
    _demo("cylinder", *TINY, "--out", tmp_path / "cyl2", mpi=2)
    s = _check_run(tmp_path / "cyl2")
    assert s["ranks"] == 2


def test_diagnose_demo(tmp_path):
    """The diagnosis demo end to end on a tiny case with two candidates and one run per model
    evaluation (the physics of the diagnosis, its averaging too, is tested in
    test_diagnosis.py): its data file, outputs and report agree."""
    out = tmp_path / "dg"
    text = _demo("diagnose", *TINY, "--candidates", "p_s,piv_scale", "--window", "1",
                 "--ensemble", "1", "--out", out)
    rep = json.loads((out / "diagnosis.json").read_text())
    for f in ("hidden.csv", "diagnosis.md", "diagnosis.png", "candidates.png"):
        assert (out / f).is_file(), f
    assert "# effects = side_wall_friction=0.3" in (out / "hidden.csv").read_text()
    assert sorted(c["name"] for c in rep["candidates"]) == ["p_s", "piv_scale"]
    assert rep["cause"] in ("none", "p_s", "piv_scale")
    assert f"cause named: {rep['cause']}" in text
    _check_run(out / "truth", study=True)
    for d in ("base", "base_seed2", "p_s=30"):
        _check_run(out / "runs" / d, study=True)


def test_dem_plate_demo(tmp_path):
    """Both models on the DEM's channel, tiny (40 steps on its own 4 mm cells): each run's
    ledger and meter (as above), and the comparison's files with a row per model; the DEM's own
    figures read from its results (m_dot 208.4 kg/(m^2 s), k 1.77: its README).  A --set wins
    over the model's own setting of the same key (mu_i sets packing.eps_sub = 0.8)."""
    out = tmp_path / "dem"
    _demo("dem_plate", "--end", "0.02", "--set", "time.sample_window=0.02", "--set",
          "mesh.size=0.004", "--set", "packing.eps_sub=0.7", "--out", out)
    for model in ("paper", "mu_i"):
        _check_run(out / model)
        assert load_case(out / model / "case.toml").packing.coeffs["eps_sub"] == 0.7
    rep = json.loads((out / "dem_plate.json").read_text())
    assert rep["dem"]["m_dot"] == pytest.approx(208.4, abs=0.05)
    assert rep["dem"]["k"] == pytest.approx(1.77, abs=0.005)
    assert set(rep["models"]) == {"paper", "mu_i"}
    assert (out / "dem_plate.png").stat().st_size > 0
    rows = (out / "dem_plate.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["DEM", "paper", "mu_i"]
    # the DEM's discharge is steady: over its 0.005 s snapshots the weighed flux scatters by
    # ~10-20 % (about 50 beads a snapshot, Poisson ~14 %), far below a stop-and-go's 100 %
    assert 0.02 < rep["dem"]["swing"] < 0.3
