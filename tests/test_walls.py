"""Restitution walls against mirror-image kinematics, exits, corners and a curved obstacle."""
import numpy as np
import pytest
from mpi4py import MPI

from _mpi_migration import CENTRE, INLET, OBSTACLE, OUTLET, RADIUS, WALLS, cube, hole_mesh, square
from fempic.fem.locate import CellGeometry, Locator
from fempic.particles.parcels import Parcels
from fempic.particles.walls import WALLS as WALL_FAMILY, RestitutionWalls, reflect

COMM = MPI.COMM_SELF
R_N, R_T = 0.90, 0.99          # paper Table 3


def geometry(mesh, ft):
    cg = CellGeometry(mesh, ft)
    return cg, Locator(cg)


def parcels_at(loc, x, v):
    p = Parcels(x.shape[1])
    p.add(x, v, 1e-4, 2474.0, 1.0, cell=loc.search(x))
    return p


def test_flat_wall_mirror_image():
    """Right wall x = 1: the part of the move beyond the wall comes back scaled by r_n in x,
    the tangential part after the hit by r_t: x' = 1 - r_n (x1 - 1), y' = y_h + r_t (y1 - y_h);
    v' = (-r_n v_x, r_t v_y).  Exact up to round-off."""
    cg, loc = geometry(*square(COMM, 10))
    rng = np.random.default_rng(0)
    n = 400
    x0 = np.column_stack([rng.uniform(0.85, 0.99, n), rng.uniform(0.3, 0.7, n)])
    v = np.column_stack([rng.uniform(0.5, 2.0, n), rng.uniform(-1, 1, n)])
    dt = 0.1
    p = parcels_at(loc, x0, v)
    p.x = x0 + v * dt
    res = RestitutionWalls(R_N, R_T).apply(p, x0, loc)
    x1 = x0 + v * dt
    hit = x1[:, 0] > 1
    t = (1 - x0[:, 0]) / (x1[:, 0] - x0[:, 0])
    yh = x0[:, 1] + t * (x1[:, 1] - x0[:, 1])
    expect = np.where(hit[:, None], np.column_stack([1 - R_N * (x1[:, 0] - 1),
                                                     yh + R_T * (x1[:, 1] - yh)]), x1)
    vexp = np.where(hit[:, None], v * [-R_N, R_T], v)
    assert hit.sum() > 100 and np.all(res.n_hits == hit)
    assert np.abs(p.x - expect).max() < 1e-7 * 0.1     # the nudge is 1e-8 of a cell (h = 0.1)
    assert np.abs(p.v - vexp).max() < 1e-14
    assert np.all(loc.inside(p.x, p.cell)) and res.reverted == 0


def test_corner_double_bounce_and_energy():
    """r_n = r_t = 1 into the corner (1, 1): reflected in both axes, x' = 2 - x1 (both
    coordinates), |v| kept, v' = -v."""
    cg, loc = geometry(*square(COMM, 8))
    rng = np.random.default_rng(1)
    n = 300
    x0 = rng.uniform(0.8, 0.95, (n, 2))
    v = rng.uniform(0.3, 1.0, (n, 2))
    p = parcels_at(loc, x0, v)
    x1 = x0 + 0.5 * v
    p.x = x1.copy()
    res = RestitutionWalls(1.0, 1.0).apply(p, x0, loc)
    both = np.all(x1 > 1, axis=1)
    assert both.sum() > 50
    assert np.abs(p.x[both] - (2 - x1[both])).max() < 1e-7
    assert np.abs(p.v[both] + v[both]).max() < 1e-14
    assert np.all(res.n_hits[both] == 2)
    assert np.abs(np.linalg.norm(p.v, axis=1) - np.linalg.norm(v, axis=1)).max() < 1e-14
    assert np.all(loc.inside(p.x, p.cell))


def test_too_many_bounces_are_reverted_and_counted():
    cg, loc = geometry(*square(COMM, 8))
    x0 = np.array([[0.9, 0.9], [0.5, 0.5]])
    v = np.array([[1.0, 1.0], [0.1, 0.0]])
    p = parcels_at(loc, x0, v)
    p.x = x0 + 0.5 * v                                  # first needs 2 bounces, second none
    res = RestitutionWalls(1.0, 1.0, max_rounds=2).apply(p, x0, loc)
    assert res.reverted == 1
    # put back on its last inside point (the first hit, on a wall), normal velocity reversed
    assert np.isclose(p.x[0].max(), 1.0, atol=1e-8) and np.all(p.x[0] <= 1.0)
    assert np.all(loc.inside(p.x, p.cell))
    assert np.allclose(np.sort(np.abs(p.v[0])), [1.0, 1.0]) and (p.v[0] < 0).sum() >= 1
    assert np.allclose(p.x[1], [0.55, 0.5])


def test_exits_are_flagged_not_moved_beyond():
    cg, loc = geometry(*square(COMM, 8, {(0, 0): INLET, (1, 0): OUTLET}))
    rng = np.random.default_rng(2)
    n = 500
    x0 = rng.uniform(0.05, 0.95, (n, 2))
    v = rng.normal(size=(n, 2))
    p = parcels_at(loc, x0, v)
    x1 = x0 + 0.3 * v
    p.x = x1.copy()
    res = RestitutionWalls(R_N, R_T).apply(p, x0, loc)
    first_left = (x1[:, 0] < 0) & (x1[:, 1] >= 0) & (x1[:, 1] <= 1)   # crosses x = 0 only
    assert first_left.sum() > 20 and np.all(res.exit_tag[first_left] == INLET)
    ex = res.exited
    assert np.all(np.isin(res.exit_tag[ex], [INLET, OUTLET])) and np.all(res.exit_tag[~ex] == 0)
    # exited parcels sit on their exit facet: x = 0 (inlet) or y = 0 (outlet)
    on = np.where(res.exit_tag[ex] == INLET, p.x[ex, 0], p.x[ex, 1])
    assert np.abs(on).max() < 1e-12
    assert np.all(loc.inside(p.x, p.cell))              # no parcel outside the domain
    # a straight path below/left of the square without wall contact exits; nothing else does
    # except after a wall bounce (top/right walls reflect, never let out)
    out = np.any(x1 < 0, axis=1)
    assert np.all(res.exited[out & (res.n_hits == 0)])
    assert not np.any(res.exited & ~out & (res.n_hits == 0))

def test_curved_obstacle_reflection():
    mesh, ft = hole_mesh(COMM, h=0.05)
    cg, loc = geometry(mesh, ft)
    rng = np.random.default_rng(3)
    n = 1000
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(RADIUS + 0.01, RADIUS + 0.08, n)
    x0 = np.asarray(CENTRE) + rad[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    v = -(x0 - CENTRE) / rad[:, None] + 0.3 * rng.normal(size=(n, 2))    # towards the disc
    p = parcels_at(loc, x0, v)
    tr = loc.track(x0, x0 + 0.15 * v, p.cell)
    p.x = x0 + 0.15 * v
    res = RestitutionWalls(R_N, R_T).apply(p, x0, loc)
    first = (tr.status == 1) & (tr.tag == OBSTACLE)
    assert first.sum() > 300
    # v' . n = -r_n v . n and the tangential part scaled by r_t, for the facet that was hit
    nrm = tr.normal[first]
    vn = np.einsum("ij,ij->i", v[first], nrm)
    single = res.n_hits[first] == 1
    assert np.all(vn > 0)
    vs, ns, vns = p.v[first][single], nrm[single], vn[single]
    vn_after = np.einsum("ij,ij->i", vs, ns)
    assert np.abs(vn_after + R_N * vns).max() < 1e-13
    vt_before = v[first][single] - vns[:, None] * ns
    assert np.abs((vs - vn_after[:, None] * ns) - R_T * vt_before).max() < 1e-13
    # no parcel inside the disc's polygon: every one is located in a fluid cell
    assert np.all(loc.inside(p.x, p.cell)) and res.reverted == 0
    assert np.all(np.linalg.norm(p.x - CENTRE, axis=1) > RADIUS * np.cos(0.05 / RADIUS))


def test_cube_walls_random_moves_stay_inside():
    cg, loc = geometry(*cube(COMM, 3, {(1, 0): OUTLET}))
    rng = np.random.default_rng(4)
    n = 1500
    x0 = rng.uniform(0.01, 0.99, (n, 3))
    v = rng.normal(size=(n, 3))
    p = parcels_at(loc, x0, v)
    p.x = x0 + 0.4 * v
    res = RestitutionWalls(1.0, 1.0).apply(p, x0, loc)
    kept = ~res.exited
    assert np.all(loc.inside(p.x, p.cell))
    assert np.all(np.abs(p.x[res.exited, 1]) < 1e-12)
    # elastic walls: speed kept; a parcel that did not exit moved a path of length |v| 0.4
    assert np.abs(np.linalg.norm(p.v, axis=1) - np.linalg.norm(v, axis=1)).max() < 1e-13
    assert res.reverted <= 2                             # only corner-grazing cases may revert
    assert kept.sum() > 0.5 * n


def test_reflect_formula():
    """v = v_n n + v_t -> -r_n v_n n + r_t v_t, for a wall normal (0.6, 0.8)."""
    n = np.array([[0.6, 0.8]])
    v = np.array([[1.0, 2.0]])                           # v_n = 2.2, v_t = (-0.32, 0.24)
    out = reflect(v, n, 0.5, 0.25)
    assert np.allclose(out, -0.5 * 2.2 * n + 0.25 * np.array([[-0.32, 0.24]]), atol=1e-15)


def test_registry_and_validation():
    assert WALL_FAMILY.models == {"restitution": RestitutionWalls}
    with pytest.raises(ValueError, match="walls.r_n"):
        RestitutionWalls(r_n=1.5)
    with pytest.raises(ValueError, match="overlap"):
        RestitutionWalls(wall_tags=(2, 4), exit_tags=(2, 3))
    assert WALLS == 4 and OBSTACLE == 5              # the tags the default arguments assume
