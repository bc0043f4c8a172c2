"""Every call whose spelling depends on the dolfinx version lives here.

fempic is written against dolfinx 0.5.2 (Debian 12).  Moving to a newer dolfinx should be an
edit of this one module: the rest of the package imports these names and never touches the
version-specific API directly.
"""
from __future__ import annotations

import math

import numpy as np
import dolfinx
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.geometry
import dolfinx.io
import dolfinx.la
from petsc4py import PETSc

DOLFINX_VERSION = dolfinx.__version__
ScalarType = PETSc.ScalarType


def model_to_mesh(model, comm, rank=0, gdim=2):
    """Import a gmsh model (physical groups only) -> (mesh, cell_tags, facet_tags)."""
    from dolfinx.io import gmshio
    return gmshio.model_to_mesh(model, comm, rank, gdim=gdim)


class MshReadError(ValueError):
    """A .msh file that gmsh cannot read, or that ``read_msh``'s check refused (the message
    says why; every rank raises it)."""


def check_msh(filename, comm, rank=0, check=None):
    """Read a gmsh .msh file into gmsh's current model on ``rank`` (gmsh initialised there)
    and check it: ``check(gmsh)`` returns why the file cannot be used (None: it can).  That
    reason, or gmsh's failure to read the file, is raised as MshReadError on every rank."""
    import gmsh
    error = None
    if comm.rank == rank:
        try:
            gmsh.clear()
            gmsh.merge(str(filename))
        except Exception as e:  # noqa: BLE001 - gmsh raises Exception; re-raised on every rank
            error = f"gmsh cannot read it ({e})"
        else:
            error = check(gmsh) if check is not None else None
    error = comm.bcast(error, root=rank)
    if error is not None:
        raise MshReadError(error)


def read_msh(filename, comm, rank=0, gdim=2, check=None):
    """Read a gmsh .msh file on ``rank`` and distribute it -> (mesh, cell_tags, facet_tags).

    What ``gmshio.read_from_msh(filename, comm, rank, gdim=gdim)`` does from dolfinx 0.6 on;
    0.5.2's cannot run (it returns an undefined name on the reading rank and passes one to
    model_to_mesh on the others: NameError).  The file is read and checked by `check_msh`
    (MshReadError on every rank before anything is distributed)."""
    import gmsh
    check_msh(filename, comm, rank, check)
    return model_to_mesh(gmsh.model, comm, rank, gdim=gdim)


def scalar_space(mesh, degree=1, family="CG"):
    return dolfinx.fem.FunctionSpace(mesh, (family, degree))


def vector_space(mesh, degree=2, family="CG", dim=None):
    """Vector Lagrange space; dim components (default: the geometric dimension)."""
    if dim is None or dim == mesh.geometry.dim:
        return dolfinx.fem.VectorFunctionSpace(mesh, (family, degree))
    return dolfinx.fem.VectorFunctionSpace(mesh, (family, degree), dim=dim)


def element_info(V):
    """(family name, degree, block size) of a function space's element."""
    el = V.ufl_element()
    return el.family(), el.degree(), V.dofmap.index_map_bs


def needs_dof_transformations(V):
    return bool(V.element.needs_dof_transformations)


def is_discontinuous(family):
    return "Discontinuous" in family or family in ("DG", "DQ")


def boundary_dofs(V, facet_tags, tags):
    """Local dof indices of V on the facets carrying any of ``tags`` (none: empty)."""
    if facet_tags is None or not tags:
        return np.zeros(0, dtype=np.int32)
    mesh = V.mesh
    fdim = mesh.topology.dim - 1
    facets = np.concatenate([facet_tags.find(t) for t in tags] + [np.zeros(0, np.int32)])
    return np.asarray(dolfinx.fem.locate_dofs_topological(V, fdim, facets.astype(np.int32)),
                      dtype=np.int32)


def tensor_space(mesh, degree=0, family="DG"):
    return dolfinx.fem.TensorFunctionSpace(mesh, (family, degree))


def cell_volumes(mesh):
    """Volume (area in 2D) of each local cell, owned then ghosts (simplices)."""
    x = mesh.geometry.x[:, :mesh.geometry.dim]
    nodes = geometry_dofs(mesh)[:, :mesh.topology.dim + 1]
    e = x[nodes[:, 1:]] - x[nodes[:, :1]]
    return np.abs(np.linalg.det(e)) / math.factorial(mesh.topology.dim)


def form(expr, jit_params=None):
    """Compile a UFL form (dolfinx 0.5 spells the options jit_params)."""
    if jit_params is None:
        return dolfinx.fem.form(expr)
    return dolfinx.fem.form(expr, jit_params=jit_params)


def expression(expr, V):
    """fem.Expression at the interpolation points of V (a method call in 0.5)."""
    return dolfinx.fem.Expression(expr, V.element.interpolation_points())


def petsc_vector(u):
    """The PETSc vector behind a Function (u.vector in 0.5)."""
    return u.vector


def petsc_create_matrix(a):
    return dolfinx.fem.petsc.create_matrix(a)


def petsc_create_vector(L):
    return dolfinx.fem.petsc.create_vector(L)


def scatter_forward(u):
    u.x.scatter_forward()


def scatter_reverse_add(u):
    u.x.scatter_reverse(dolfinx.la.ScatterMode.add)


def ghost_update_add(b):
    """Accumulate ghost contributions of an assembled PETSc vector into the owners."""
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)


def ghost_update_insert(b):
    b.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


def bounding_box_tree(mesh, dim=None):
    if dim is None:
        dim = mesh.topology.dim
    return dolfinx.geometry.BoundingBoxTree(mesh, dim)


def colliding_cells(mesh, tree, points):
    """First local cell containing each point (shape (N, 3)), -1 where none.

    A point on a shared vertex or facet collides with several cells; the first is returned.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = points.shape[0]
    out = np.full(n, -1, dtype=np.int32)
    if n == 0:
        return out
    candidates = dolfinx.geometry.compute_collisions(tree, points)
    hits = dolfinx.geometry.compute_colliding_cells(mesh, candidates, points)
    offsets = np.asarray(hits.offsets)
    counts = np.diff(offsets)
    has = counts > 0
    out[has] = np.asarray(hits.array)[offsets[:-1][has]]
    return out


def adjacency_to_array(adj, width):
    """A fixed-width AdjacencyList_int32 as an (n, width) array."""
    return np.asarray(adj.array).reshape(-1, width)


def cell_dofs(V):
    """(num_cells, dofs_per_cell) block-dof indices of V."""
    return np.asarray(V.dofmap.list.array).reshape(-1, V.dofmap.dof_layout.num_dofs)


def node_coordinates(V):
    """(num_nodes incl. ghosts, gdim) positions of V's nodes (one per block of a vector
    space), in V's block order."""
    return np.asarray(V.tabulate_dof_coordinates())[:, :V.mesh.geometry.dim].copy()


def geometry_dofs(mesh):
    """(num_cells incl. ghosts, nodes_per_cell) indices into mesh.geometry.x."""
    imap = mesh.topology.index_map(mesh.topology.dim)
    return np.asarray(mesh.geometry.dofmap.array).reshape(imap.size_local + imap.num_ghosts, -1)


def assemble_matrix(a, bcs=None, A=None):
    """Assemble a bilinear form into a PETSc matrix, reusing A (zeroed first) when given."""
    bcs = bcs or []
    if A is None:
        A = dolfinx.fem.petsc.assemble_matrix(a, bcs=bcs)
    else:
        A.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(A, a, bcs=bcs)
    A.assemble()
    return A


def assemble_vector(L, b=None):
    """Assemble a linear form, into b (zeroed first) when given. Ghosts are not yet added."""
    if b is None:
        return dolfinx.fem.petsc.assemble_vector(L)
    with b.localForm() as loc:
        loc.set(0)
    dolfinx.fem.petsc.assemble_vector(b, L)
    return b


def set_bc(b, bcs):
    """Set the Dirichlet values of bcs in the assembled vector b."""
    dolfinx.fem.petsc.set_bc(b, bcs)


def apply_lifting(b, a, bcs):
    dolfinx.fem.petsc.apply_lifting(b, [a], [bcs])
    ghost_update_add(b)
    dolfinx.fem.petsc.set_bc(b, bcs)


def dirichlet_bc(value, V, facet_dim, facets):
    """Dirichlet condition on the dofs of V on the given facets.

    value: a Function of V, or a constant (scalar or numpy array), for which 0.5 needs V.
    """
    dofs = dolfinx.fem.locate_dofs_topological(V, facet_dim, facets)
    if isinstance(value, dolfinx.fem.Function):
        return dolfinx.fem.dirichletbc(value, dofs)
    return dolfinx.fem.dirichletbc(np.asarray(value, dtype=ScalarType), dofs, V)


def dirichlet_bc_on_dofs(value, dofs, V):
    """A constant Dirichlet condition on the given dofs of V (or of a subspace of V)."""
    return dolfinx.fem.dirichletbc(ScalarType(value), dofs, V)


def direct_solver(comm, symmetric=True):
    """PETSc options of a sparse direct solve whose factorisation is kept for many solves:
    PETSc's own (sequential; Cholesky for a symmetric matrix; the fastest back-substitution at
    these sizes) on one process, SuperLU_DIST's LU on several.  Both give the same bits
    whenever they are given the same matrix (MUMPS in parallel does not, run to run, which
    would let a run continued from a checkpoint part from the uninterrupted one)."""
    if comm.size == 1:
        return {"ksp_type": "preonly", "pc_type": "cholesky" if symmetric else "lu",
                "pc_factor_mat_solver_type": "petsc"}
    return {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "superlu_dist"}


def ksp(comm, prefix, options):
    """A PETSc KSP configured from `options` (option name -> value) under its own prefix; the
    global options database is left as it was."""
    k = PETSc.KSP().create(comm)
    k.setOptionsPrefix(prefix)
    popt = PETSc.Options()
    for key, val in options.items():
        popt[prefix + key] = val
    k.setFromOptions()
    for key in options:
        del popt[prefix + key]
    return k


def xdmf_file(comm, path, mode="w"):
    return dolfinx.io.XDMFFile(comm, str(path), mode)



def facet_node_coordinates(mesh, facets):
    """(len(facets), nodes_per_facet, 3) geometry coordinates of the given local facets."""
    import dolfinx.cpp.mesh
    fdim = mesh.topology.dim - 1
    mesh.topology.create_connectivity(fdim, mesh.topology.dim)
    cpp_mesh = getattr(mesh, "_mesh", mesh)  # this build wraps the C++ mesh in Python
    nodes = dolfinx.cpp.mesh.entities_to_geometry(cpp_mesh, fdim,
                                                  np.asarray(facets, dtype=np.int32), False)
    return mesh.geometry.x[np.asarray(nodes).reshape(len(facets), -1)]
