"""MP-PIC core verification: the coupled simulation on 2 MPI ranks matches the serial run.

tests/_mppic_mpi_run.py runs a reduced cylinder_small (20 mm x 40 mm, 6 mm orifice open, no
obstacle, ~6350 parcels, 300 steps = 0.15 s) in this process (serial) and under
`mpirun -n 2`.  References:
- the initial fill is a deterministic jittered lattice whose points each rank makes in its
  own cells (fempic.particles.fill): the same parcel set on any rank count, so the global
  parcel count at t = 0 must be identical, and the mass and the sums of the positions and
  squared positions equal to round-off (the same numbers added in another order), and so
  must the camera's first frame, which each rank bins from its own parcels before the bins'
  sums are reduced;
- the discharge rate m_dot over [0.05 s, 0.15 s] (the flow is established from ~0.03 s) must
  agree within 3 %.  The two runs partition the mesh differently, so the parcel paths may
  diverge by round-off amplified by the granular flow's chaos: the runs are then two
  realisations of the same flow.  Their statistical noise: the batch-means standard error
  of m_dot over 10 batches is 0.9 % over this 0.1 s window (476.1 +- 4.1 kg/(m^2 s), ~4500
  parcels out; 0.5 % over 0.2 s), so the difference of two independent runs has sigma
  ~1.2 %; 3 % is 2.5 sigma.  (Measured: the 2-rank run reproduced the serial m_dot and exit
  count exactly, 476.0634 kg/(m^2 s), 5943 parcels.)
- no parcel lost on either run.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import _mppic_mpi_run  # noqa: E402


@pytest.mark.mpi
def test_two_ranks_match_serial_discharge():
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")
    serial = _mppic_mpi_run.run()
    out = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                          str(ROOT / ".venv" / "bin" / "python"),
                          str(ROOT / "tests" / "_mppic_mpi_run.py")],
                         cwd=ROOT, env=dict(os.environ), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    parallel = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"\nserial {serial}\n2 ranks {parallel}")
    assert serial["ranks"] == 1 and parallel["ranks"] == 2
    assert parallel["n0"] == serial["n0"]
    assert parallel["kg0"] == pytest.approx(serial["kg0"], rel=1e-12)   # sums in another order
    # ~6e3 terms of at most 0.04 m (0.0016 m^2): round-off of the sum <= N eps max ~ 5e-14;
    # one parcel more, less or elsewhere changes it by ~ the lattice spacing, 1e-3
    assert parallel["x_moments"] == pytest.approx(serial["x_moments"], rel=0, abs=1e-10)
    # the camera's first frame, binned on each rank and reduced: the same particle volume in
    # every bin and field cell (a bin holds <= a few hundred parcels of V_p ~ 1e-9 m^3: a
    # parcel more or less changes it by >= 1e-9 m^3, round-off of the sum ~1e-22)
    for key in ("profile_volume", "field_volume"):
        assert parallel["frame0"][key] == pytest.approx(serial["frame0"][key], rel=1e-12,
                                                       abs=1e-18)
    assert serial["lost"] == 0 and parallel["lost"] == 0
    assert serial["exited"] > 3000          # a real discharge: m_dot from > 3000 parcels
    assert parallel["m_dot"] == pytest.approx(serial["m_dot"], rel=0.03)
