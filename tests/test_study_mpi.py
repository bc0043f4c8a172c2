"""A study under mpirun: its runs go to groups of ranks side by side (fempic.study.runner.spread).

`mpirun -n 2 python tests/test_study_mpi.py DIR` makes two runs of a tiny case (two values of
stress.p_s) with run_many: with 2 ranks and 2 runs each run gets a group of one rank.  The
reference is the same two runs made here in one process: a run on one rank is the same
computation whichever process makes it, so m_dot, k and the exited parcels must be equal to
the last bit, and each run's summary must say it ran on 1 rank.  A third call with the same
jobs and reuse=True must return the runs already made (the same run_dir, no new run).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

TINY = {"time.end": 0.02, "time.sample_window": 0.02, "mesh.size": 0.004}


def jobs(out):
    from fempic.case import apply_overrides, load_case
    base = load_case(str(ROOT / "demos/cases/cylinder_small.toml"))
    return [(apply_overrides(base, dict(TINY, **{"stress.p_s": p})), Path(out) / f"p_s={p:g}")
            for p in (30.0, 100.0)]


def figures(res, run_dir):
    summ = json.loads((Path(run_dir) / "summary.json").read_text())
    return dict(m_dot=res["m_dot"], k=res["k"], exited=summ["mass_balance"]["parcels"]["exited"],
                ranks=summ["ranks"])


def main(out):
    from mpi4py import MPI
    from fempic.study.runner import run_many
    js = jobs(out)
    res = run_many(js, log=lambda s: None)
    stamps = [(d / "summary.json").stat().st_mtime_ns for _, d in js]
    again = run_many(js, log=lambda s: None, reuse=True)
    if MPI.COMM_WORLD.rank == 0:
        same = [json.dumps(a, sort_keys=True) == json.dumps(r, sort_keys=True)
                and (d / "summary.json").stat().st_mtime_ns == t
                for a, r, (_, d), t in zip(again, res, js, stamps)]
        print(json.dumps(dict(runs=[figures(r, d) for r, (_, d) in zip(res, js)],
                              reused=same)))


@pytest.mark.mpi
def test_runs_spread_over_the_ranks_equal_serial_runs(tmp_path):
    from _mpirun import mpirun
    from fempic.study.runner import run_one
    out = mpirun([ROOT / ".venv" / "bin" / "python", __file__, tmp_path / "mpi"])
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    ref = [figures(run_one(c, d), d) for c, d in jobs(tmp_path / "serial")]
    assert got["runs"] == ref            # the same computation: equal to the bit
    assert all(r["ranks"] == 1 for r in got["runs"])
    assert got["reused"] == [True, True]


if __name__ == "__main__":
    main(sys.argv[1])
