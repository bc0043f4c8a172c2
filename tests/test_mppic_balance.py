"""MP-PIC core verification: parcel mass is conserved in a flowing run (conservation law).

A reduced small case (20 mm x 40 mm channel, 5 mm feed and discharge sections, no obstacle,
6 mm orifice open, 6350 parcels on ~430 triangles) discharges for 300 steps (0.15 s) while the
silo feed tops it up.  Every step:
- injected = inside + exited exactly in parcel counts, and in kg to round-off: |round_off_kg|
  < 1e-12 * injected (a sum of ~1e4 doubles of ~1e-9 kg errs by ~1e-16 relative; the ledger
  itself only raises above 1e-9);
- every parcel that vanished left through the orifice: its position at the start of the step
  lies within one step's travel (twice the largest displacement of the parcels that stayed)
  of the orifice segment |x| <= outlet.width / 2, y = -outlet_height;
- nothing left through the inlet (a wall for the parcels).
At the end every parcel has a cell (cell >= 0), the locator confirms it is inside that cell, a
bounding-box-tree search (independent of the tracked cell) finds a cell at its position, and
it lies inside the geometry's bounding rectangle.
"""
import numpy as np
from mpi4py import MPI

from fempic.case import load_case
from fempic.simulation import Simulation

W, H, HF, HO, WO = 0.02, 0.04, 0.005, 0.005, 0.006
OVERRIDES = ["obstacle.shape=none", "outlet.model=orifice", f"outlet.width={WO}",
             f"geometry.width={W}", f"geometry.height={H}", f"geometry.feed_height={HF}",
             f"geometry.outlet_height={HO}", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
             "particles.per_parcel=2000", "observe.lines_y=[0.02]"]


def test_flowing_run_conserves_parcels_and_exits_only_through_the_orifice():
    comm = MPI.COMM_WORLD
    sim = Simulation(load_case("demos/cases/cylinder_small.toml", OVERRIDES), comm=comm)
    assert sim.mass_balance()["parcels"]["inside"] > 2000
    for _ in range(300):
        p = sim.parcels
        before = dict(id=p.id.copy(), x=p.x.copy())
        sim.step()
        bal = sim.mass_balance()
        assert bal["lost"] == 0 and bal["parcels"]["lost"] == 0
        assert abs(bal["round_off_kg"]) < 1e-12 * bal["injected"]
        assert bal["exited_by"]["inlet"] == 0.0 and sim.discharge.count["inlet"] == 0
        # the vanished parcels (ids gone from every rank) and where they were
        ids_now = np.concatenate(comm.allgather(sim.parcels.id))
        gone = ~np.isin(before["id"], ids_now)
        x0 = before["x"][gone]
        # one step's travel, bounded by twice the largest displacement of the parcels that
        # stayed (the lowest row next to the open orifice moves ~0.25 mm in the first step,
        # pushed by the packing correction where phi = 0: far more than |v| dt)
        _, i_bef, i_now = np.intersect1d(before["id"], sim.parcels.id, return_indices=True)
        moved = np.linalg.norm(sim.parcels.x[i_now] - before["x"][i_bef], axis=1)
        reach = 2.0 * comm.allreduce(np.max(moved, initial=0.0), op=MPI.MAX) + 1e-9
        assert np.all(x0[:, 1] < -HO + reach), x0
        assert np.all(np.abs(x0[:, 0]) <= WO / 2 + reach), x0
    bal = sim.mass_balance()
    n_exited = bal["parcels"]["exited"]
    assert n_exited > 100                        # the orifice really discharged
    assert bal["exited"] == bal["exited_by"]["outlet"]
    print(f"\nbalance: injected {bal['parcels']['injected']} parcels ({bal['injected']:.6e} kg), "
          f"inside {bal['parcels']['inside']}, exited {n_exited}, "
          f"round-off {bal['round_off_kg']:.2e} kg")
    p = sim.parcels
    assert np.all(p.cell >= 0)
    assert np.all(sim.locator.inside(p.x, p.cell))
    assert np.all(sim.locator.search(p.x) >= 0)
    assert np.all(np.abs(p.x[:, 0]) <= W / 2 + 1e-12)
    assert np.all((p.x[:, 1] >= -HO - 1e-12) & (p.x[:, 1] <= H + HF + 1e-12))


def test_fed_parcels_on_the_walls_and_the_inlet_are_all_placed():
    """The feed's parcels sit within round-off of the side walls and of the inlet (the feed
    band's edges): 1e6 parcels placed at x = +-W/2 and y = inlet, each displaced by up to
    1e-12 m either way (outside the mesh by round-off for half of them).  Every one must end
    in a cell and be booked: injected = inside, exactly, in parcels (a fed parcel that no
    rank's cells claim is moved towards the band's centre by 1e-6 of its distance to it,
    ~10 nm here, and placed again); none may be lost."""
    comm = MPI.COMM_WORLD
    sim = Simulation(load_case("demos/cases/cylinder_small.toml", OVERRIDES), comm=comm)
    n0 = sim.mass_balance()["parcels"]["inside"]
    rng = np.random.default_rng(3)
    n = 1_000_000 if comm.rank == 0 else 0
    top = H + HF
    side = rng.integers(0, 3, n)                 # left wall, right wall, inlet
    x = np.empty((n, 2))
    x[:, 0] = np.where(side == 0, -W / 2, np.where(side == 1, W / 2, rng.uniform(-W / 2, W / 2, n)))
    x[:, 1] = np.where(side == 2, top, rng.uniform(H, top, n))
    x += rng.uniform(-1e-12, 1e-12, x.shape)
    placed = sim._inject(x, np.zeros_like(x))
    bal = sim.mass_balance()
    assert placed == comm.allreduce(n)
    assert bal["parcels"]["inside"] == n0 + placed and bal["parcels"]["lost"] == 0
    assert np.all(sim.parcels.cell >= 0)
    assert np.all(sim.locator.inside(sim.parcels.x, sim.parcels.cell) |
                  (sim.locator.locate(sim.parcels.x, sim.parcels.cell) >= 0))
