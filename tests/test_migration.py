"""Parcels container, pack/unpack, and migration between MPI ranks (mpirun -n 2)."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from _mpi_migration import hole_mesh, random_owned_parcels
from fempic.fem.locate import CellGeometry, Locator
from fempic.particles.migration import migrate, migration_flags
from fempic.particles.parcels import Parcels

ROOT = Path(__file__).resolve().parents[1]


def test_parcels_add_remove_extend_and_physics():
    p = Parcels(2, extra={"tau": 1, "f": 2})
    ids = p.add(np.zeros((5, 2)), [1.0, -1.0], 1e-4, 2474.0, 9007.0, tau=0.5)
    ids2 = p.add(np.ones((3, 2)), 0.0, 2e-4, 2474.0, 10.0)
    assert len(p) == 8 and len(set(ids) | set(ids2)) == 8
    # V_p = n pi d^3 / 6, m_p = rho V_p
    assert p.volume()[0] == pytest.approx(9007.0 * np.pi * 1e-12 / 6, rel=1e-15)
    assert p.mass()[7] == pytest.approx(2474.0 * 10.0 * np.pi * 8e-12 / 6, rel=1e-15)
    mass0 = p.mass().sum()
    gone = p.remove(p.d > 1.5e-4)
    assert len(gone) == 3 and len(p) == 5
    assert p.mass().sum() + gone.mass().sum() == pytest.approx(mass0, rel=1e-15)
    assert np.all(p.extra["tau"] == 0.5) and p.extra["f"].shape == (5, 2)
    p.extend(gone)
    assert sorted(p.id) == sorted(np.concatenate([ids, ids2]))
    new = p.empty_like()                                # e.g. a batch of fed parcels
    ids3 = new.add(np.zeros((4, 2)), 0.0, 1e-4, 2474.0, 1.0)
    assert len(set(ids3) | set(p.id)) == len(p) + 4     # never an id already in use
    with pytest.raises(ValueError, match="d has values <= 0"):
        p.add([[0.0, 0.0]], 0.0, -1.0, 2474.0, 1.0)
    with pytest.raises(ValueError, match="unknown extra"):
        p.add([[0.0, 0.0]], 0.0, 1e-4, 2474.0, 1.0, nope=1.0)


def test_pack_unpack_roundtrip_and_rank_unique_ids():
    class FakeComm:
        rank, size = 1, 3
    p = Parcels(3, extra={"w": 3}, comm=FakeComm())
    rng = np.random.default_rng(0)
    p.add(rng.random((7, 3)), rng.random((7, 3)), rng.random(7) + 0.1, 2474.0, 3.0,
          w=rng.random((7, 3)))
    assert np.all(p.id % 3 == 1)                        # rank 1 of 3: 1, 4, 7, ...
    buf = p.pack()
    assert buf.shape == (7, p.ncols) and buf.dtype == np.float64
    q = p.unpack(buf)
    for k in ("x", "v", "d", "rho", "n", "id"):
        assert np.array_equal(getattr(q, k), getattr(p, k))
    assert np.array_equal(q.extra["w"], p.extra["w"]) and np.all(q.cell == -1)


def test_serial_migrate_claims_unlocated_parcels():
    mesh, ft = hole_mesh(MPI.COMM_SELF, 0.1)
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    p = random_owned_parcels(cg, loc, 200, np.random.default_rng(1))
    truth = p.cell.copy()
    p.cell[:] = -1
    p.add([[0.5, 0.5]], 0.0, 1e-3, 2500.0, 1.0)        # in the hole: nobody can take it
    res = migrate(p, migration_flags(p, cg), cg, MPI.COMM_SELF, locator=loc)
    assert res.claimed == len(truth) and len(res.unclaimed) == 1 and len(p) == len(truth)
    assert np.all(loc.inside(p.x, p.cell))


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="needs mpirun")
def test_migration_under_mpirun_two_ranks():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run(["mpirun", "--allow-run-as-root", "--oversubscribe", "-n", "2",
                          sys.executable, str(ROOT / "tests" / "_mpi_migration.py")],
                         capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["size"] == 2
    for name in ("square", "hole", "cube", "square_no_ghosts"):
        r = res[name]
        # every exterior facet, also of ghost cells, got its tag; shared_facet ghosting: an
        # owned cell always has its neighbours locally; without ghosts every crossing resumes
        assert r["untagged_exterior"] == 0, (name, r)
        if name == "square_no_ghosts":
            assert r["owned_partition_facets"] > 0 and r["resumed"] == r["sent"] > 0, r
        else:
            assert r["owned_partition_facets"] == 0, (name, r)
            assert 0 < r["resumed"] < r["sent"], (name, r)   # both: ghost cell, path resumed
        assert r["count"][0] == r["count"][1], (name, r)        # none lost, none duplicated
        assert r["idsum"][0] == r["idsum"][1] and r["unique"], (name, r)
        assert r["inside"] and r["inside_after_search"], (name, r)
        assert r["sent"] > 0 and r["sent"] >= r["flagged"], (name, r)   # the test did cross
        assert r["unclaimed"] == 0 and r["reverted"] == 0, (name, r)
        assert r["claimed"] == r["count"][1] - r["exited"], (name, r)
        assert max(r["eps_rel_err"]) < 1e-13, (name, r)         # round-off of the sums
    assert res["interp_err"] < 1e-12
