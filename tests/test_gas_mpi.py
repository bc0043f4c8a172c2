"""GasSolver under MPI: a short DFG 2D-1 start-up on 2 ranks gives the serial numbers.

Run as a script (`mpirun -n 2 python tests/test_gas_mpi.py`) it prints the numbers as JSON on its
last line; the test runs it serially in-process and on 2 ranks through mpirun.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _dfg_mesh import (CYLINDER, INLET, MU, OUTLET, RHO, WALLS, dfg_mesh, dfg_numbers,
                       inflow)  # noqa: E402

RTOL = 1e-10
ROOT = Path(__file__).resolve().parents[1]


def startup_numbers():
    """c_D, c_L, dp and the outlet flux after 10 steps of dt = 0.1 s from rest (756 cells)."""
    from fempic.gas import GasSolver
    mesh, _, ft = dfg_mesh(0.08, 0.01)
    gas = GasSolver(mesh, ft, rho_g=RHO, mu_g=MU, dt=0.1, gravity=(0.0, 0.0),
                    noslip_tags=(WALLS, CYLINDER), pressure_tags={OUTLET: 0.0},
                    velocity_tags={INLET: inflow},
                    petsc_options={k: {"ksp_rtol": RTOL, "ksp_atol": 1e-14}
                                   for k in ("momentum", "pressure", "correction")})
    for _ in range(10):
        gas.step()
    c_d, c_l, dp = dfg_numbers(gas)
    return {"c_D": c_d, "c_L": c_l, "dp": dp, "flux_out": gas.flux(OUTLET),
            "ranks": mesh.comm.size}


@pytest.mark.mpi
def test_two_ranks_match_serial():
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not found")
    serial = startup_numbers()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                          sys.executable, __file__], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    parallel = json.loads(out.stdout.strip().splitlines()[-1])
    print("serial", serial, "\n2 ranks", parallel)
    assert parallel["ranks"] == 2
    # All three solves stop at rtol 1e-10; the partitions differ (block-Jacobi ILU and GAMG
    # depend on them), so the iterates differ at that level, amplified by the 10 steps and by
    # the cancellation in c_L (a small difference of two O(1) integrals).  Measured: c_D 2e-10,
    # dp 2e-9, c_L 6e-8 relative; 1e-6 keeps a margin for other partitions.
    for key in ("c_D", "c_L", "dp", "flux_out"):
        assert parallel[key] == pytest.approx(serial[key], rel=1e-6), key


if __name__ == "__main__":
    numbers = startup_numbers()
    from mpi4py import MPI
    if MPI.COMM_WORLD.rank == 0:
        print(json.dumps(numbers))
