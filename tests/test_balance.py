"""The packing and the frictional stress in one balance (fempic.models.balance,
``frictional.balance_it`` > 1).

References: (1) convergence of the fixed point (B1, B2): from the split's phi, the relative
change of phi between iterates falls below the tolerance, monotonically apart from Aitken's
first steps; (2) a conservation law: the friction's volume change G of (B1) moves volume
between nodes and makes none, sum_i m_i G_i = 0 to round-off.
"""
import numpy as np
import pytest
from mpi4py import MPI

from fempic.case import load_case
from fempic.simulation import Simulation

# the tests' tiny case with the mu(I) rheology as the frictional models run it
TINY = ["time.end=0.1", "time.sample_window=0.05", "mesh.size=0.004",
        "frictional.model=mu_i", "packing.eps_sub=0.8", "frictional.mu_wall=0.3"]


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
def test_the_packing_and_the_friction_iterate_to_one_balance():
    case = load_case("demos/cases/cylinder_small.toml", TINY + ["frictional.balance_it=1"])
    sim = Simulation(case)
    for _ in range(60):                # 30 ms: the bed flows around the cylinder, split
        sim.step()
    bal = sim.balance
    bal.max_it, bal.tol = 60, 1e-5
    sim.step()
    h = np.array(bal.history)
    print("balance: relative change of phi per iterate", " ".join(f"{c:.2e}" for c in h))
    # the split's phi is not the balance's: the first re-packing moves phi by more than
    # the tolerance the diagnosis-scale runs use (1e-2, frictional.balance_tol)
    assert h[0] > 1e-2
    # and the iterates converge: the change falls by three orders of magnitude and below the
    # tolerance asked for, within 60 solves of each
    assert bal.converged and h[-1] <= 1e-5 and h[-1] < 1e-3 * h[0], h
    # G of (B1) is a divergence: the volume it moves sums to zero (round-off of one
    # assembled vector of ~1e3 nodes)
    g = bal._volume_change(sim.dt)
    n = sim.proj.n_owned
    m = sim.proj.m[:n]
    assert abs((m * g[:n]).sum()) < 1e-12 * (m * np.abs(g[:n])).sum()


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="serial check")
def test_balance_keys_are_validated():
    from fempic.case import CaseError
    with pytest.raises((CaseError, ValueError), match="balance_it"):
        Simulation(load_case("demos/cases/cylinder_small.toml",
                             TINY + ["frictional.balance_it=0"]))
