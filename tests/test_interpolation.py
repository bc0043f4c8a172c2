"""Interpolator against dolfinx's own evaluation (Function.eval, UFL expressions).

Every value is a polynomial of the element evaluated in two independent ways, so they agree to
round-off: 1e-12 absolute on fields of size O(1) (a few hundred flops per value).
"""
import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx.fem as fem

from _mpi_migration import cube, hole_mesh, square
from fempic.fem import compat
from fempic.fem.interpolation import Interpolator
from fempic.fem.locate import CellGeometry, Locator

COMM = MPI.COMM_SELF
TOL = 1e-12


def field(x, k):
    """A smooth, non-polynomial test field with k components (x has shape (3, M))."""
    comps = [np.sin(3 * x[0]) * np.cos(2 * x[1]) + x[2], x[0] ** 3 - x[1] * x[0] + np.exp(x[2]),
             np.cos(x[0] + 2 * x[1] - x[2])]
    return np.stack(comps[:k]) if k > 1 else comps[0]


@pytest.fixture(scope="module", params=["square", "hole", "cube"])
def setup(request):
    if request.param == "square":
        mesh, _ = square(COMM, 6)
    elif request.param == "hole":
        mesh, _ = hole_mesh(COMM, h=0.1)
    else:
        mesh, _ = cube(COMM, 3)
    cg = CellGeometry(mesh)
    loc = Locator(cg)
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 1, (500, cg.gdim))
    cells = loc.search(x)
    x, cells = x[cells >= 0], cells[cells >= 0]
    pts = np.zeros((len(x), 3))
    pts[:, :cg.gdim] = x
    return mesh, Interpolator(cg), cells, loc.barycentric(x, cells), pts


def make(mesh, degree, vector):
    g = mesh.geometry.dim
    V = compat.vector_space(mesh, degree) if vector else compat.scalar_space(mesh, degree)
    u = fem.Function(V)
    u.interpolate(lambda x: field(x, g if vector else 1))
    return u


@pytest.mark.parametrize("degree,vector", [(1, False), (1, True), (2, False), (2, True)])
def test_values_match_function_eval(setup, degree, vector):
    mesh, ip, cells, lam, pts = setup
    u = make(mesh, degree, vector)
    ref = u.eval(pts, cells)
    val = ip.value(u, cells, lam)
    assert np.abs(val.reshape(ref.shape) - ref).max() < TOL


def test_dg0_value(setup):
    mesh, ip, cells, lam, pts = setup
    u = fem.Function(compat.scalar_space(mesh, 0, "DG"))
    u.interpolate(lambda x: field(x, 1))
    assert np.abs(ip.value(u, cells, lam) - u.eval(pts, cells)[:, 0]).max() < TOL


@pytest.mark.parametrize("degree,vector", [(1, False), (1, True), (2, True)])
def test_gradients_match_ufl_grad(setup, degree, vector):
    """grad u_h is a DG(degree-1) tensor: interpolate UFL's grad(u) there and eval it."""
    mesh, ip, cells, lam, pts = setup
    g = mesh.geometry.dim
    u = make(mesh, degree, vector)
    W = fem.TensorFunctionSpace(mesh, ("DG", degree - 1)) if vector else \
        fem.VectorFunctionSpace(mesh, ("DG", degree - 1))
    gu = fem.Function(W)
    gu.interpolate(compat.expression(ufl.grad(u), W))
    ref = gu.eval(pts, cells)
    val = ip.grad(u, cells, lam)
    assert val.shape == ((len(cells), g, g) if vector else (len(cells), g))
    assert np.abs(val.reshape(ref.shape) - ref).max() < TOL
    if vector:                                     # div u = d u_0/dx + d u_1/dy (+ d u_2/dz)
        div = ip.divergence(u, cells, lam)
        assert np.abs(div - np.einsum("nii->n", ref.reshape(val.shape))).max() < TOL


@pytest.mark.parametrize("degree", [1, 2])
def test_cell_average_matches_assembled_integral(setup, degree):
    mesh, ip, cells, lam, pts = setup
    g = mesh.geometry.dim
    u = make(mesh, degree, True)
    Q0 = compat.scalar_space(mesh, 0, "DG")
    v = ufl.TestFunction(Q0)
    vol = fem.assemble_vector(fem.form(v * ufl.dx)).array
    ref = np.stack([fem.assemble_vector(fem.form(u[k] * v * ufl.dx)).array / vol
                    for k in range(g)], axis=1)
    assert np.abs(ip.cell_average(u, cells) - ref[cells]).max() < TOL


def test_unsupported_element_is_refused(setup):
    mesh = setup[0]
    u = fem.Function(compat.scalar_space(mesh, 3))
    with pytest.raises(ValueError, match="not supported"):
        setup[1].value(u, setup[2], setup[3])
