"""The parcel series written per rank: parcels.xdmf and parcels/rank<r>.h5 give back exactly the
parcels each rank held at each snapshot, none lost, none twice.

This file is also the script that writes the series: `mpirun -n 2 python
tests/test_parcel_output.py DIR` writes, on each rank, known parcels at 4 times (at the k-th,
rank r holds ids r*100 + k*10 + arange(n), n from COUNTS, at x = (id / 1000, t), v = (t, -id),
d = id * 1e-6; rank 1 has none at the 2nd snapshot, neither rank at the 4th), then continues
the series as a run restarted at t = 0.02 does (resume, t_resume=0.02) with other parcels
(ids + 1000, n from COUNTS_RESUMED) at the later times.
The test then reads, serially, the XDMF and every HDF5 dataset it names, checks each
dataset's shape against its declared Dimensions, and compares the parcels per time with the
known input.  Reference: the input itself.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMES = (0.01, 0.02, 0.03, 0.04)
COUNTS = {0: (5, 3, 4, 0), 1: (2, 0, 6, 0)}          # first run: rank -> parcels per snapshot
COUNTS_RESUMED = {0: (1, 7), 1: (3, 0)}               # the continued run's 0.03 and 0.04


def parcels(rank, k, t, n, run=0):
    """Rank `rank`'s n parcels at the k-th snapshot (time t) of run 0 (first) or 1 (resumed)."""
    ids = run * 1000 + rank * 100 + k * 10 + np.arange(n, dtype=np.int64)
    x = np.column_stack([ids / 1000.0, np.full(n, t)])
    v = np.column_stack([np.full(n, t), -ids.astype(float)])
    return x, v, ids * 1e-6, ids


def expected(resumed):
    """time -> {id: (x, y, vx, vy, d)} of the parcels all ranks held then."""
    out = {}
    for k, t in enumerate(TIMES):
        run = int(resumed and k >= 2)
        snap = {}
        for r in (0, 1):
            n = COUNTS_RESUMED[r][k - 2] if run else COUNTS[r][k]
            x, v, d, ids = parcels(r, k, t, n, run)
            snap.update({int(i): (*x[j], *v[j], d[j]) for j, i in enumerate(ids)})
        out[t] = snap
    return out


def read_series(xdmf: Path):
    """time -> {id: (x, y, vx, vy, d)} from parcels.xdmf and the datasets it names."""
    import h5py
    temporal = ET.parse(xdmf).getroot().find("Domain/Grid")
    assert temporal.get("CollectionType") == "Temporal"
    series = {}
    for step in temporal.findall("Grid"):
        assert step.get("CollectionType") == "Spatial"
        t = float(step.find("Time").get("Value"))
        assert t not in series
        snap = {}
        for grid in step.findall("Grid"):
            n = int(grid.find("Topology").get("NumberOfElements"))
            data = {}
            for name, item in [("x", grid.find("Geometry/DataItem"))] + \
                    [(a.get("Name"), a.find("DataItem")) for a in grid.findall("Attribute")]:
                file, dset = item.text.strip().split(":")
                with h5py.File(xdmf.parent / file, "r") as f:
                    a = f[dset][...]
                dims = tuple(int(s) for s in item.get("Dimensions").split())
                assert a.shape == dims and dims[0] == n, (item.text, a.shape, dims)
                data[name] = a
            assert n > 0                               # a rank with none has no grid
            assert np.all(data["x"][:, 2] == 0) and np.all(data["velocity"][:, 2] == 0)
            for j, i in enumerate(data["id"]):
                assert int(i) not in snap                # no parcel twice
                snap[int(i)] = (*data["x"][j, :2], *data["velocity"][j, :2],
                                data["diameter"][j])
        series[t] = snap
    return series


def _write(out: Path):
    from mpi4py import MPI

    from fempic.observe.output import ParcelSeriesWriter
    comm = MPI.COMM_WORLD
    w = ParcelSeriesWriter(out / "parcels.xdmf", comm)
    for k, t in enumerate(TIMES):
        w.write(t, *parcels(comm.rank, k, t, COUNTS[comm.rank][k]))
    comm.barrier()
    if comm.rank == 0:
        shutil.copytree(out, out.parent / "first")
    comm.barrier()
    # continued from a checkpoint at t = 0.02: the snapshots after it are redone
    w = ParcelSeriesWriter(out / "parcels.xdmf", comm, resume=True, t_resume=0.02)
    for k, t in enumerate(TIMES[2:], start=2):
        w.write(t, *parcels(comm.rank, k, t, COUNTS_RESUMED[comm.rank][k - 2], run=1))


@pytest.mark.mpi
def test_two_ranks_write_every_parcel_once(tmp_path):
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")
    out = tmp_path / "run"
    r = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                        sys.executable, __file__, str(out)], cwd=ROOT, env=dict(os.environ),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    for run, resumed in ((tmp_path / "first", False), (out, True)):
        assert sorted(p.name for p in (run / "parcels").iterdir()) == ["rank0000.h5",
                                                                       "rank0001.h5"]
        got, want = read_series(run / "parcels.xdmf"), expected(resumed)
        assert list(got) == list(want)                 # each time once, in time order
        for t in want:
            assert got[t].keys() == want[t].keys(), t
            for i in want[t]:
                assert got[t][i] == pytest.approx(want[t][i], rel=0, abs=0), (t, i)
    assert expected(True)[0.04] and not expected(False)[0.04]   # the empty snapshot refilled
    import h5py
    with h5py.File(out / "parcels" / "rank0001.h5", "r") as f:
        assert sorted(f) == ["t0", "t1", "t2", "t3"]   # pruned after 0.02, renumbered
        assert f["t1/x"].shape == (0, 3) and f["t3/id"].shape == (0,)
        assert [f[f"t{k}"].attrs["t"] for k in range(4)] == list(TIMES)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    _write(Path(sys.argv[1]))
