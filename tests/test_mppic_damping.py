"""Collision damping inside the time loop (damping.model = relaxation, eq. 3's right-hand side).

The loop supplies the damping model with the local mass-averaged velocity v_bar and the mean
square fluctuation <|v - v_bar|^2> at each parcel (Simulation._local_velocity_statistics:
P1 deposits of m v and m |v - v_bar|^2, interpolated back).  Reference: parcels of equal mass
with velocities drawn from a 2D normal distribution of mean V0 and standard deviation sigma per
component have v_bar = V0 and <|v - v_bar|^2> = 2 sigma^2 (the distribution's own moments).
The deposit averages ~30 parcels per P1 node patch, so v_bar carries a sampling error of
~sigma / sqrt(30) per parcel (its mean over the box much less), and v - v_bar then misses the
share of the variance v_bar absorbed: <|v - v_bar|^2> ~ 2 sigma^2 (1 - 1/N_patch); 10 %
covers both.  Then one step with the estimated collision time (no damping.tau_D) runs and
removes fluctuation energy without changing the mean velocity by more than the drag and
gravity of the step do.
"""
import numpy as np
import pytest
from mpi4py import MPI

from fempic.case import load_case
from fempic.simulation import Simulation

V0, SIGMA = np.array([0.05, -0.10]), 0.02


def _damped_box(seed):
    """A closed 20 x 38 mm box at eps_p 0.3, relaxation damping with the estimated tau_D, the
    parcel velocities drawn from N(V0, SIGMA^2) per component."""
    case = load_case("demos/cases/cylinder_small.toml", [
        "obstacle.shape=none", "outlet.model=closed", "outlet.width=0.01",
        "geometry.width=0.02", "geometry.height=0.03", "geometry.feed_height=0.004",
        "geometry.outlet_height=0.004", "mesh.size=0.0025", "mesh.size_obstacle=0.0025",
        "particles.per_parcel=500", "particles.eps_init=0.3", "observe.lines_y=[0.01]",
        "damping.model=relaxation"])
    s = Simulation(case, comm=MPI.COMM_WORLD)
    rng = np.random.default_rng(seed)
    s.parcels.v = V0[None, :] + SIGMA * rng.standard_normal(s.parcels.v.shape)
    return s


@pytest.fixture(scope="module")
def sim():
    return _damped_box(5)


def test_local_velocity_statistics_match_the_distribution(sim):
    p = sim.parcels
    lam = sim.locator.barycentric(p.x, p.cell)
    v_bar, u_sqr = sim._local_velocity_statistics(p.v, lam)
    # the deposit conserves momentum, so v_bar's mean is the parcels' mean velocity (~V0) up to
    # the mass-weighting of the interpolation: 10 % of sigma
    assert np.allclose(v_bar.mean(axis=0), p.v.mean(axis=0), atol=0.1 * SIGMA)
    assert np.allclose(p.v.mean(axis=0), V0, atol=4 * SIGMA / np.sqrt(len(p)))
    assert np.median(u_sqr) == pytest.approx(2 * SIGMA ** 2, rel=0.10)


def test_relaxation_step_with_estimated_time_damps_fluctuations(sim):
    p = sim.parcels
    lam = sim.locator.barycentric(p.x, p.cell)
    v_bar0, u0 = sim._local_velocity_statistics(p.v, lam)
    sim.step()                      # estimated tau_D: needs eps_p and u_sqr from the loop
    p = sim.parcels
    lam = sim.locator.barycentric(p.x, p.cell)
    v_bar1, u1 = sim._local_velocity_statistics(p.v, lam)
    assert np.median(u1) < np.median(u0)
    assert sim.mass_balance()["parcels"]["lost"] == 0


def test_damping_removes_what_the_collision_time_predicts():
    """The fluctuation energy of one step falls by exp(-2 dt / tau_D) (eq. 3 relaxation with the
    estimated tau_D at the parcels) times the drag's (1 / (1 + D dt))^2; predicted and measured
    fractional losses agree within 25 % (the interpolated v_bar and u_sqr differ from the exact
    group moments by the ~1/sqrt(30) sampling of the node patches)."""
    s = _damped_box(6)
    p = s.parcels
    lam = s.locator.barycentric(p.x, p.cell)
    v_bar, u0 = s._local_velocity_statistics(p.v, lam)
    eps_p = np.clip(s.interp.value(s.eps_p, p.cell, lam), 0.0, 0.999)
    tau = s.damping.collision_time(eps_p, u0)
    E0 = np.sum((p.v - v_bar) ** 2)
    s.step()
    D = s.parcels.extra["D"]
    predicted = np.mean(np.exp(-2 * s.dt / tau) / (1 + D * s.dt) ** 2)
    p = s.parcels
    lam = s.locator.barycentric(p.x, p.cell)
    v_bar1, _ = s._local_velocity_statistics(p.v, lam)
    measured = np.sum((p.v - v_bar1) ** 2) / E0
    drag_only = np.mean(1 / (1 + D * s.dt) ** 2)
    print(f"\nfluctuation energy kept: measured {measured:.4f}, predicted {predicted:.4f}, "
          f"drag alone {drag_only:.4f}, median tau_D {np.median(tau) * 1e3:.2f} ms")
    assert 1 - measured == pytest.approx(1 - predicted, rel=0.25)
    assert 1 - measured > 2 * (1 - drag_only)      # the damping, not the drag, does most
