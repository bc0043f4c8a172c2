"""CellGeometry, point location and segment tracking against independent references."""
import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx.fem as fem
import dolfinx.mesh as dmesh

from _mpi_migration import CENTRE, INLET, OBSTACLE, OUTLET, RADIUS, WALLS, cube, hole_mesh, square
from fempic.fem.locate import ARRIVED, HIT, CellGeometry, Locator

COMM = MPI.COMM_SELF


@pytest.fixture(scope="module")
def hole():
    mesh, ft = hole_mesh(COMM, h=0.06)
    return mesh, ft, CellGeometry(mesh, ft)


@pytest.fixture(scope="module", params=["square", "cube", "hole"])
def any_mesh(request, hole):
    if request.param == "square":
        mesh, ft = square(COMM, 8, {(0, 0): INLET, (0, 1): OUTLET})
    elif request.param == "cube":
        mesh, ft = cube(COMM, 3, {(1, 0): OUTLET})
    else:
        mesh, ft, _ = hole
    return mesh, ft, CellGeometry(mesh, ft)


def brute_force_cells(cg, x, tol=1e-12):
    """(N, ncells) bool: x in cell, from barycentric solves of every (point, cell) pair."""
    X = cg.X
    T = X[:, 1:] - X[:, :1]
    rhs = x[:, None, :] - X[None, :, 0]
    lam = np.linalg.solve(np.transpose(T, (0, 2, 1))[None], rhs[..., None])[..., 0]
    lam = np.concatenate([1 - lam.sum(axis=2, keepdims=True), lam], axis=2)
    return lam.min(axis=2) >= -tol


def test_geometry_reproduces_points_and_volume(any_mesh):
    mesh, _, cg = any_mesh
    rng = np.random.default_rng(0)
    lam = rng.dirichlet(np.ones(cg.tdim + 1), size=cg.n_cells)
    x = np.einsum("ni,nig->ng", lam, cg.X)              # point with known coordinates
    loc = Locator(cg)
    # affine map inverse: round-off only (1e-12 allows condition numbers up to ~1e4)
    assert np.abs(loc.barycentric(x, np.arange(cg.n_cells)) - lam).max() < 1e-12
    area = fem.assemble_scalar(fem.form(fem.Constant(mesh, 1.0) * ufl.dx(domain=mesh)))
    assert cg.volume.sum() == pytest.approx(area, rel=1e-12)


def test_neighbours_and_normals_are_consistent(any_mesh):
    mesh, ft, cg = any_mesh
    c, i = np.nonzero(cg.neighbour >= 0)
    k = cg.neighbour[c, i]
    back = cg.neighbour[k] == c[:, None]
    assert np.all(back.sum(axis=1) == 1)              # the neighbour sees us exactly once
    j = np.argmax(back, axis=1)
    # a shared facet has opposite outward normals in its two cells
    assert np.abs(cg.normal[c, i] + cg.normal[k, j]).max() < 1e-12
    # every exterior facet is a boundary pair, tagged as gmsh / meshtags said
    d = mesh.topology.dim
    ext = dmesh.exterior_facet_indices(mesh.topology)
    assert (cg.neighbour < 0).sum() == len(ext)
    tags, counts = np.unique(ft.values, return_counts=True)
    for t, n in zip(tags, counts):
        assert (cg.facet_tag == t).sum() == n
    assert np.all(cg.facet_tag[cg.neighbour >= 0] == 0)
    # outward: the facet's opposite vertex lies on the inner side of the normal
    cb, ib = np.nonzero(cg.neighbour < 0)
    mid = (cg.X[cb].sum(axis=1) - cg.X[cb, ib]) / d
    inward = cg.X[cb, ib] - mid
    assert np.all(np.einsum("ng,ng->n", inward, cg.normal[cb, ib]) < 0)


def test_obstacle_normals_point_into_the_hole(hole):
    _, _, cg = hole
    c, i = np.nonzero(cg.facet_tag == OBSTACLE)
    mid = (cg.X[c].sum(axis=1) - cg.X[c, i]) / 2
    radial = (mid - CENTRE) / np.linalg.norm(mid - CENTRE, axis=1)[:, None]
    # facets are chords of length <= ~h = 0.06 on r = 0.2: normal within h/r rad of -radial
    assert np.all(np.einsum("ng,ng->n", cg.normal[c, i], radial) < -np.cos(0.06 / RADIUS))


def test_locate_matches_brute_force(any_mesh):
    _, _, cg = any_mesh
    loc = Locator(cg)
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (300, cg.tdim))
    x = np.concatenate([x, cg.X[:40, 0]])                # also exact mesh vertices
    truth = brute_force_cells(cg, x)
    guess = rng.integers(0, cg.n_cells, len(x)).astype(np.int32)
    found = loc.locate(x, guess)
    outside = ~truth.any(axis=1)                          # in the hole
    assert np.all(found[outside] == -1)
    assert np.all(truth[~outside][np.arange((~outside).sum()), found[~outside]])


def test_walk_from_previous_cell_needs_no_fallback_for_small_moves():
    mesh, ft = square(COMM, 16)
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    rng = np.random.default_rng(2)
    x = rng.uniform(0.05, 0.95, (2000, 2))
    c = loc.search(x)
    loc.n_fallback = 0
    x2 = np.clip(x + rng.normal(scale=0.5 / 16, size=x.shape), 0, 1)   # half a cell
    c2 = loc.locate(x2, c)
    assert loc.n_fallback == 0                            # convex mesh: the walk always ends
    assert np.all(loc.inside(x2, c2))


def test_track_square_hits_analytic_points():
    mesh, ft = square(COMM, 10, {(0, 0): INLET, (0, 1): OUTLET})
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    rng = np.random.default_rng(3)
    n = 500
    x0 = rng.uniform(0.01, 0.99, (n, 2))
    ang = rng.uniform(0, 2 * np.pi, n)
    x1 = x0 + 1.5 * np.column_stack([np.cos(ang), np.sin(ang)])
    # include segments along mesh lines and through vertices (diagonals of the grid)
    x0 = np.concatenate([x0, [[0.1, 0.5], [0.1, 0.1], [0.3, 0.0], [0.5, 0.5]]])
    x1 = np.concatenate([x1, [[1.3, 0.5], [1.2, 1.2], [0.3, 0.7], [0.55, 0.45]]])
    tr = loc.track(x0, x1, loc.search(x0))
    d = x1 - x0
    with np.errstate(divide="ignore"):                     # exit parameter of the unit square
        t_side = np.where(d > 0, (1 - x0) / d, np.where(d < 0, -x0 / d, np.inf))
    t_exit = t_side.min(axis=1)
    inside = t_exit >= 1
    assert np.all(tr.status[inside] == ARRIVED) and np.all(tr.status[~inside] == HIT)
    assert np.all(loc.inside(x1[inside], tr.cell[inside]))
    hit = ~inside
    assert np.abs(tr.t[hit] - t_exit[hit]).max() < 1e-12
    assert np.abs(tr.x_hit[hit] - (x0 + t_exit[:, None] * d)[hit]).max() < 1e-12
    axis = np.argmin(t_side, axis=1)
    side = (d[np.arange(len(d)), axis] > 0).astype(int)
    expect_tag = np.where(axis == 0, np.where(side == 0, INLET, OUTLET), WALLS)
    expect_n = np.zeros_like(d)
    expect_n[np.arange(len(d)), axis] = 2 * side - 1
    corner = np.sort(t_side, axis=1)[:, 1] - t_exit < 1e-9   # exits through a corner: either
    ok = hit & ~corner
    assert np.all(tr.tag[ok] == expect_tag[ok])
    assert np.abs(tr.normal[ok] - expect_n[ok]).max() < 1e-12


def test_track_cube_faces():
    mesh, ft = cube(COMM, 3, {(1, 0): OUTLET})
    cg = CellGeometry(mesh, ft)
    loc = Locator(cg)
    rng = np.random.default_rng(4)
    x0 = rng.uniform(0.02, 0.98, (300, 3))
    x1 = x0 + rng.normal(scale=0.6, size=x0.shape)
    tr = loc.track(x0, x1, loc.search(x0))
    d = x1 - x0
    with np.errstate(divide="ignore"):
        t_exit = np.where(d > 0, (1 - x0) / d, np.where(d < 0, -x0 / d, np.inf)).min(axis=1)
    hit = t_exit < 1
    assert np.all(tr.status == np.where(hit, HIT, ARRIVED))
    assert np.abs(tr.x_hit[hit] - (x0 + t_exit[:, None] * d)[hit]).max() < 1e-12
    down = hit & (np.abs(tr.x_hit[:, 1]) < 1e-12)
    assert np.all(tr.tag[down] == OUTLET) and down.any()


def segment_hits(x0, x1, a, b):
    """Brute force: smallest t in [0, 1] where segments x0 -> x1 cross the facets a -> b."""
    d = x1 - x0
    e = b - a
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = a[None] - x0[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        s = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    ok = (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)
    return np.where(ok, t, np.inf).min(axis=1)


def test_track_around_the_hole_matches_brute_force(hole):
    _, _, cg = hole
    loc = Locator(cg)
    rng = np.random.default_rng(5)
    n = 600
    x0 = rng.uniform(0, 1, (n, 2))
    c0 = loc.search(x0)
    x0, c0 = x0[c0 >= 0], c0[c0 >= 0]
    x1 = x0 + rng.normal(scale=0.3, size=x0.shape)
    tr = loc.track(x0, x1, c0)
    cb, ib = np.nonzero(cg.neighbour < 0)
    a, b = cg.X[cb, (ib + 1) % 3], cg.X[cb, (ib + 2) % 3]   # the facet opposite vertex ib
    t_ref = segment_hits(x0, x1, a, b)
    hit = np.isfinite(t_ref)
    assert np.all(tr.status == np.where(hit, HIT, ARRIVED))
    assert np.abs(tr.t[hit] - t_ref[hit]).max() < 1e-10    # brute force loses ~1e-12
    on_obstacle = hit & (np.linalg.norm(tr.x_hit - CENTRE, axis=1) < RADIUS + 1e-9)
    assert on_obstacle.any() and np.all(tr.tag[on_obstacle] == OBSTACLE)
    assert np.all(tr.tag[hit & ~on_obstacle] != OBSTACLE)
