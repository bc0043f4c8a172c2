"""Runs that survive and say what happened: checkpoint and restart, signals, solver health, the
outputs a user picks up.

Reference for the restart: the uninterrupted run itself.  A run stopped at a checkpoint and
continued from it makes the same steps with the same numbers (every array of the state is
written; the solvers that keep history between solves, GAMG's set-up, are renewed where a
checkpoint is written, in both runs), so its summary.json equals the uninterrupted run's in
every entry but the wall-clock ones (timing, wall_time_s, provenance), and profiles.csv and
m_dot.csv are the same bytes.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from fempic.case import case_from_dict, load_case
from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
# 4 mm cells (1007 triangles, 12.3k parcels); a checkpoint every 0.02 s = 40 steps
TINY = ["mesh.size=0.004", "time.sample_window=0.03", "output.checkpoint_every=0.02",
        "output.every=0.02"]
CLOCK = ("timing", "wall_time_s", "provenance")


def _set(*keys):
    return [a for k in keys for a in ("--set", k)]


def _same_results(a: Path, b: Path):
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    for s in (sa, sb):
        for k in CLOCK:
            s.pop(k)
    assert sa == sb
    for name in ("profiles.csv", "m_dot.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def _parcel_series(run: Path):
    """The times of parcels.xdmf's snapshots and the parcels in each (over its ranks' grids)."""
    steps = ET.parse(run / "parcels.xdmf").getroot().findall("Domain/Grid/Grid")
    return ([float(g.find("Time").get("Value")) for g in steps],
            [sum(int(u.find("Topology").get("NumberOfElements")) for u in g.findall("Grid"))
             for g in steps])


def test_restart_continues_exactly_as_the_uninterrupted_run(tmp_path):
    """0.06 s in one run, against 0.04 s, then --restart with time.end = 0.06."""
    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["run", str(SMALL), *_set(*TINY, "time.end=0.06"), "--out", str(full)]) == 0
    assert main(["run", str(SMALL), *_set(*TINY, "time.end=0.04"), "--out", str(part)]) == 0
    assert json.loads((part / "checkpoint" / "checkpoint.json").read_text())["step"] == 80
    assert main(["run", str(SMALL), *_set(*TINY, "time.end=0.06"), "--restart",
                 str(part)]) == 0
    _same_results(full, part)
    s = json.loads((part / "summary.json").read_text())
    assert s["provenance"]["restarted_from"]["step"] == 80 and s["steps"] == 120
    # the parcels' XDMF series holds each snapshot once, in time order, with the parcels of
    # the uninterrupted run's snapshot at the same time
    times, counts = _parcel_series(part)
    assert len(times) == 4 and times == sorted(times)          # t = dt, 0.02, 0.04, 0.06
    assert (times, counts) == _parcel_series(full)


@pytest.mark.mpi
def test_a_study_run_goes_on_from_the_checkpoint_of_a_shorter_one(tmp_path):
    """A study's run (runner.run_one) of a case whose run to an earlier time.end, with a
    shorter sample window, left its checkpoint in the run directory continues from it
    (fempic.run.extends), and its profiles and m_dot over the longer window are the
    uninterrupted run's bytes (the camera keeps every frame from t = 0).  A case that differs
    in another key, or another rank count, is made from t = 0."""
    from fempic.case import apply_overrides
    from fempic.run import extends
    from fempic.study import runner as runs
    from fempic.study.diagnosis import extended_case
    short = load_case(SMALL, ["mesh.size=0.004", "output.checkpoint_every=0.02",
                              "time.end=0.04", "time.sample_window=0.02"])
    longer = extended_case(short, 2)
    assert (longer.time.end, longer.time.sample_window) == pytest.approx((0.06, 0.04))
    part, full = tmp_path / "part", tmp_path / "full"
    runs.run_one(short, part)
    assert extends(longer, part, 1) and not extends(longer, part, 2)
    assert not extends(apply_overrides(longer, {"stress.p_s": 90.0}), part, 1)
    runs.run_one(longer, part)
    runs.run_one(longer, full)
    assert json.loads((part / "summary.json").read_text())["provenance"][
        "restarted_from"]["step"] == 80
    assert "restarted_from" not in json.loads((full / "summary.json").read_text())["provenance"]
    for name in ("profiles.csv", "m_dot.csv"):
        assert (part / name).read_bytes() == (full / name).read_bytes(), name
    assert not extends(short, part, 1)          # the checkpoint is past the short run's end


def test_the_window_rule_sets_where_the_averaging_starts(tmp_path):
    """time.sample_from = "window" averages over the last sample_window whatever the detected
    quasi-steady time; the default (from the detected time) starts no earlier than that."""
    from fempic.run import run_case
    over = ["mesh.size=0.004", "time.end=0.06", "time.sample_window=0.03"]
    s = {rule: run_case(load_case(SMALL, [*over, f"time.sample_from={rule}"]),
                        tmp_path / rule, progress=False, write_fields=False,
                        write_plots=False)
         for rule in ("quasi_steady", "window")}
    assert s["window"]["sampling_window"] == pytest.approx([0.03, 0.06], abs=1e-9)
    assert s["quasi_steady"]["sampling_window"][0] >= 0.03 - 1e-9
    assert s["window"]["mass_flux"] > 0


def test_an_average_over_less_than_half_the_sample_window_is_noted():
    """The wide mu(I) silo of tests/test_discharge_law.py swings by ~30 % between its 0.06 s
    windows of m_dot, and the detector found it quasi-steady from 0.63 s of 0.8: an average
    over 0.17 s of the 0.6 s sample window, which summary.json's notes say (and how to average
    over all of it); a start at the window's own start, or one that leaves at least half of
    it, or a run shorter than its window, gets no note."""
    from fempic.run import late_start_note
    note = late_start_note(0.63, 0.8, 0.6)
    assert "0.63 s" in note and "0.17 s of the 0.6 s" in note and 'sample_from = "window"' in note
    assert late_start_note(0.2, 0.8, 0.6) is None and late_start_note(0.5, 0.8, 0.6) is None
    assert late_start_note(0.0, 0.02, 0.05) is None
    assert "0.005 s of the 0.02 s" in late_start_note(0.015, 0.02, 0.05)


def test_restart_on_two_ranks(tmp_path):
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")

    def fempic(*args):
        r = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                            sys.executable, "-m", "fempic", "run", str(SMALL), *args],
                           capture_output=True, text=True, timeout=600, env=dict(os.environ))
        return r.returncode, r.stderr
    full, part = tmp_path / "full", tmp_path / "part"
    code, err = fempic(*_set(*TINY, "time.end=0.06"), "--out", str(full))
    assert code == 0, err[-2000:]
    assert fempic(*_set(*TINY, "time.end=0.04"), "--out", str(part))[0] == 0
    assert fempic(*_set(*TINY, "time.end=0.06"), "--restart", str(part))[0] == 0
    _same_results(full, part)
    assert _parcel_series(part) == _parcel_series(full)
    assert sorted(p.name for p in (part / "parcels").iterdir()) == ["rank0000.h5", "rank0001.h5"]
    # a 2-rank checkpoint is refused on one rank, naming the rank count
    code = main(["run", str(SMALL), *_set(*TINY, "time.end=0.08"), "--restart", str(part)])
    assert code == 2


def test_sigterm_writes_a_checkpoint_and_a_partial_summary(tmp_path, monkeypatch, capsys):
    """SIGTERM (sent by the run's own step 30 here) ends the run after that step with status
    143, a checkpoint at step 30 and a partial summary saying so; the run continues from it."""
    from fempic.simulation import Simulation
    step = Simulation.step

    def stepping(self):
        step(self)
        if self.nstep == 30:
            os.kill(os.getpid(), signal.SIGTERM)
    monkeypatch.setattr(Simulation, "step", stepping)
    out = tmp_path / "r"
    over = _set("mesh.size=0.004", "time.end=0.05", "time.sample_window=0.02")
    assert main(["run", str(SMALL), *over, "--out", str(out)]) == 143
    assert "SIGTERM at step 30" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["interrupted"]["step"] == 30
    assert json.loads((out / "checkpoint" / "checkpoint.json").read_text())["step"] == 30
    monkeypatch.setattr(Simulation, "step", step)
    assert main(["run", str(SMALL), *over, "--restart", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 100 and "interrupted" not in s and s["mass_balance"]["lost"] == 0


def test_stale_out_is_refused_and_a_changed_case_cannot_restart(tmp_path, capsys):
    out = tmp_path / "r"
    over = _set("mesh.size=0.004", "time.end=0.01", "time.sample_window=0.005",
                "output.checkpoint_every=0.005")
    assert main(["run", str(SMALL), *over, "--out", str(out)]) == 0
    assert main(["run", str(SMALL), *over, "--out", str(out)]) == 2
    assert "holds the outputs of an earlier run" in capsys.readouterr().err
    (out / "mine.txt").write_text("a user's file")
    assert main(["run", str(SMALL), *over, "--out", str(out), "--overwrite"]) == 0
    assert (out / "mine.txt").exists()                      # only fempic's outputs replaced
    assert main(["run", str(SMALL), *over, "--set", "stress.p_s=50", "--restart",
                 str(out)]) == 2
    assert "differs from the checkpoint's in stress.p_s" in capsys.readouterr().err


def test_outputs_a_user_picks_up(tmp_path):
    out = tmp_path / "r"
    assert main(["run", str(SMALL), *_set("mesh.size=0.004", "time.end=0.04",
                                          "time.sample_window=0.02", "output.every=0.02",
                                          "stress.p_s=90"), "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    # the case as it ran, every key: loads back to the case given
    ran = case_from_dict(tomllib.loads((out / "case.toml").read_text()))
    assert ran == load_case(SMALL, ["mesh.size=0.004", "time.end=0.04",
                                    "time.sample_window=0.02", "output.every=0.02",
                                    "stress.p_s=90"])
    prov = s["provenance"]
    assert prov["ranks"] == 1 and prov["dolfinx"] and prov["numba"] and prov["start_time"]
    # solver health: every solve of every step reported
    for name in ("gas_momentum", "gas_pressure", "gas_correction", "packing"):
        assert s["solver"][name]["steps"] == s["steps"] == 80
        assert s["solver"][name]["failed_steps"] == 0
    # m_dot.csv: the discharge series and the ledger; injected = inside + exited in each row
    rows = np.genfromtxt(out / "m_dot.csv", delimiter=",", names=True, skip_header=1)
    assert rows.size >= 4 and np.all(rows["injected"] == rows["parcels_inside"] + rows["exited"])
    assert rows["parcels_inside"][-1] == s["parcels"]
    # ParaView files: the gas fields, the time-averaged particle fields, the parcel series
    import h5py
    for f in ("fields.xdmf", "particles_mean.xdmf", "parcels.xdmf"):
        ET.parse(out / f)
    # parcels.xdmf: per snapshot one grid per rank, naming datasets of parcels/rank<r>.h5
    # of the shapes it declares
    steps = ET.parse(out / "parcels.xdmf").getroot().findall("Domain/Grid/Grid")
    assert len(steps) == 3 and s["parcels"] > 0                # t = dt, 0.02, 0.04
    for step in steps:
        for g in step.findall("Grid"):
            n = int(g.find("Topology").get("NumberOfElements"))
            for item in g.iter("DataItem"):
                file, dset = item.text.strip().split(":")
                with h5py.File(out / file) as h5:
                    assert h5[dset].shape == tuple(int(d) for d in item.get("Dimensions").split())
                    assert h5[dset].shape[0] == n
    assert _parcel_series(out)[1][-1] == s["parcels"]          # the last snapshot: t_end


def test_strict_stops_at_a_solve_that_does_not_converge(tmp_path, capsys):
    """packing.max_it = 1: the packing Newton cannot reach 1e-10 in one iteration in a dense
    bed; without --strict the run goes on and counts the failed steps, with it the run stops
    at the first one with status 3, naming the step and the solver."""
    over = _set("mesh.size=0.004", "time.end=0.01", "time.sample_window=0.005",
                "packing.max_it=1")
    assert main(["run", str(SMALL), *over, "--out", str(tmp_path / "a")]) == 0
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["solver"]["packing"]["failed_steps"] > 0
    assert s["solver"]["packing"]["max_iterations_hit"] == s["solver"]["packing"]["failed_steps"]
    capsys.readouterr()
    assert main(["run", str(SMALL), *over, "--out", str(tmp_path / "b"), "--strict"]) == 3
    err = capsys.readouterr().err
    assert "step 1 " in err and "packing (residual" in err and "--strict" in err


def test_a_diverged_gas_solve_stops_the_run_and_keeps_the_checkpoint_before_it(tmp_path,
                                                                                capsys):
    """solver.pressure.ksp_max_it = 1: GAMG-CG cannot reach its rtol in one iteration, PETSc
    reports KSP_DIVERGED_ITS (-3).  The run stops at that step with status 3, naming the step,
    the solver and its residual; the checkpoint from before it is kept, and the run continues
    from it with other solver options."""
    out = tmp_path / "r"
    over = _set("mesh.size=0.004", "time.sample_window=0.005", "output.checkpoint_every=0.01")
    assert main(["run", str(SMALL), *over, "--set", "time.end=0.02", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["run", str(SMALL), *over, "--set", "time.end=0.03", "--set",
                 "solver.pressure.ksp_max_it=1", "--restart", str(out)]) == 3
    err = capsys.readouterr().err
    assert "step 41 " in err and "gas pressure solve diverged" in err and "residual" in err
    assert str(out / "checkpoint") in err
    assert json.loads((out / "checkpoint" / "checkpoint.json").read_text())["step"] == 40
    s = json.loads((out / "summary.json").read_text())
    assert "gas pressure" in s["interrupted"]["solver_error"]
    assert main(["run", str(SMALL), *over, "--set", "time.end=0.03", "--restart",
                 str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 60 and s["solver"]["gas_pressure"]["failed_steps"] == 0


def test_runs_leave_petsc_options_database_empty():
    """PETSc's options database holds at most 512 entries in all: a process that makes many runs
    (a study under mpirun runs them all in one process) must leave none behind.  Two
    Simulations with every solver (gas, packing, filter, mu(I) friction) and a renewal of the
    pressure solver (what a checkpoint does) leave the database as they found it."""
    from petsc4py import PETSc
    from fempic.simulation import Simulation
    before = dict(PETSc.Options().getAll())
    case = load_case(SMALL, ["mesh.size=0.004", "frictional.model=mu_i", "packing.eps_sub=0.8"])
    for _ in range(2):
        sim = Simulation(case)
        sim.step()
        sim.gas.renew_solvers()
    assert dict(PETSc.Options().getAll()) == before


def test_a_study_worker_whose_parent_dies_stops_its_run_with_a_checkpoint(tmp_path):
    """A study's worker process (fempic.study.runner._Worker) given a long run, and its parent
    then killed (SIGKILL: no clean-up of its own): the worker must not run on for nobody.
    Within a few seconds of the parent's death it ends the run as on SIGTERM, after its step,
    with a checkpoint and a partial summary that a restart continues from (the run had 5 s of
    flow to go, ~30 min here).  Deadline 60 s: the watchdog polls every 1 s and a step of this
    case takes ~0.05 s; the rest is the checkpoint's writing."""
    import time
    run_dir = tmp_path / "run"
    parent = subprocess.Popen([sys.executable, "-c", f"""
import sys, time
from pathlib import Path
from fempic.case import case_to_toml, load_case
from fempic.study import runner
d = Path({str(run_dir)!r})
d.mkdir(parents=True)
case = load_case({str(SMALL)!r}, {TINY + ["time.end=5.0"]!r})
(d / "case.toml").write_text(case_to_toml(case))
w = runner._Worker()
w.proc.stdin.write(f"{{d / 'case.toml'}}\\t{{d}}\\n")
w.proc.stdin.flush()
print(w.proc.pid, flush=True)
time.sleep(600)
"""], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(parent.stdout.readline())
        t0 = time.time()
        while not (run_dir / "checkpoint" / "checkpoint.json").exists():
            assert time.time() - t0 < 300, "the worker's run wrote no checkpoint"
            time.sleep(0.5)
    finally:
        parent.kill()
        parent.wait()

    def running(pid):
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            return False
        return "\nState:\tZ" not in status           # a zombie has ended
    t0 = time.time()
    while running(pid):
        if time.time() - t0 > 60:
            os.kill(pid, signal.SIGKILL)
            pytest.fail("the worker ran on after its parent died")
        time.sleep(0.5)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"]["step"] > 40              # past the first checkpoint
    ck = json.loads((run_dir / "checkpoint" / "checkpoint.json").read_text())
    assert ck["step"] == summary["interrupted"]["step"]
