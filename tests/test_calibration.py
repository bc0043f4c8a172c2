"""Outlet calibration (fempic.study.calibration): the root-find against Beverloo's orifice law, the
reuse of earlier runs, and `fempic calibrate` end to end on a tiny case."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from fempic.study.calibration import calibrate
from fempic.case import CaseError, load_case
from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
TINY = ["--set", "time.end=0.03", "--set", "time.sample_window=0.03", "--set", "mesh.size=0.004"]


def _beverloo(C=2.0e5, k=1.5, d=106.7e-6):
    """A fake run whose m_dot is a 2D Beverloo law, m_dot = C (W - k d)^(3/2) (kg/(m^2 s),
    W the orifice width in m): the independent reference the root-find must invert."""
    calls = []

    def run(case, run_dir):
        w = case.outlet.width
        calls.append(w)
        return dict(m_dot=C * (w - k * d) ** 1.5, m_dot_err=0.5, k=1.2, quasi_steady=True,
                    t_start=0.2, separation_area=0.0, stagnant_area=0.0, run_dir=str(run_dir))
    return run, calls, (lambda m: k * d + (m / C) ** (2.0 / 3.0))


def test_calibration_inverts_beverloo(tmp_path):
    case = load_case(SMALL)
    run, calls, width_for = _beverloo()
    target = 261.0
    rep = calibrate(case, target, x0=0.030, tol=0.01, max_evals=6, out=tmp_path, run=run,
                    log=lambda s: None)
    assert rep["converged"] and len(calls) <= 6
    # the tolerance on m_dot maps to (2/3) tol on (W - k d): the width is found within that
    assert rep["x"] == pytest.approx(width_for(target), rel=2.0 / 3.0 * 0.01 + 1e-3)
    assert abs(rep["m_dot"] / target - 1) <= 0.01
    written = json.loads((tmp_path / "calibration.json").read_text())
    assert written["x"] == rep["x"] and len(written["evals"]) == len(calls)
    assert (tmp_path / "calibration.png").is_file() and (tmp_path / "calibration.csv").is_file()


def test_calibration_refuses_bad_input(tmp_path):
    case = load_case(SMALL)
    run, calls, _ = _beverloo()
    with pytest.raises(CaseError, match="target"):
        calibrate(case, 0.0, out=tmp_path, run=run)
    with pytest.raises(CaseError, match="bounds"):
        calibrate(case, 261.0, x0=0.03, bounds=(0.04, 0.05), out=tmp_path, run=run)
    with pytest.raises(CaseError, match="no such key"):
        calibrate(case, 261.0, param="outlet.nope", out=tmp_path, run=run)
    assert not calls


def test_calibrate_cli_end_to_end_reuses_runs(tmp_path):
    out = tmp_path / "cal"
    args = ["calibrate", str(SMALL), "--target", "300", "--max-evals", "1", *TINY,
            "--out", str(out)]
    rc = main(args)
    rep = json.loads((out / "calibration.json").read_text())
    assert rc == (0 if rep["converged"] else 1)
    (ev,) = rep["evals"]
    run_dir = Path(ev["run_dir"])
    s = json.loads((run_dir / "summary.json").read_text())
    assert ev["m_dot"] == pytest.approx(s["mass_flux"], rel=1e-12)
    assert s["case"]["outlet"]["width"] == pytest.approx(rep["x"])
    assert s["mass_balance"]["lost"] == 0
    # the same calibration again: the run is reused (its summary is not rewritten)
    stamp = (run_dir / "summary.json").stat().st_mtime_ns
    main(args)
    assert (run_dir / "summary.json").stat().st_mtime_ns == stamp
    assert math.isclose(json.loads((out / "calibration.json").read_text())["m_dot"], ev["m_dot"])
