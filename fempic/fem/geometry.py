"""The rig's geometry: channel, feed section, discharge section with its orifice, obstacle.

``channel.geo`` (package data, ``fempic/data/channel.geo``; also at ``meshes/channel.geo``) is
the single source of the geometry.  This module maps a :class:`~fempic.case.Case` to that
script's constants (:func:`gmsh_parameters`), lets gmsh build and mesh it
(:func:`build_model`, after fempic.case.check_geometry has made sure it can), and writes it
(:func:`write_msh`) or hands it to dolfinx (:func:`create_domain`).  A case with ``mesh.file``
is not meshed: :func:`create_domain` reads that file (made once by :func:`write_msh`, `fempic
mesh`) on rank 0, checks it against the case (:func:`mesh_file_mismatch`) and lets dolfinx
distribute it.

Coordinates (docs/architecture.md): x lateral in [-width/2, width/2], y up; channel proper
y in [0, height], feed section above it up to the inlet at y = height + feed_height, discharge
section below it down to y = -outlet_height, whose bottom holds the orifice |x| <= width_o/2.
In 3D the plane is extruded over z in [0, depth] and every obstacle spans the depth, as the
rig's obstacles do between its glass walls.

gmsh and dolfinx are imported inside the functions, so importing this module is cheap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from fempic.case import SHAPES, Case, CaseError, check_geometry, obstacle_half_extent
from fempic.registry import format_value

__all__ = ["TAGS", "SHAPES", "GEO_FILE", "Domain", "gmsh_parameters", "build_model",
           "write_msh", "create_domain", "read_domain", "check_mesh_file", "mesh_file_mismatch",
           "obstacle_area", "obstacle_perimeter", "fluid_area"]

#: physical-group tags of the mesh (docs/architecture.md)
TAGS: dict[str, int] = {"fluid": 1, "inlet": 2, "outlet": 3, "walls": 4, "obstacle": 5}

#: the rig's geometry for gmsh (package data)
GEO_FILE = Path(str(resources.files("fempic") / "data" / "channel.geo"))

#: element-size growth rate of the graded mesh (size increase per unit distance)
GROWTH = 0.2


def gmsh_parameters(case: Case) -> dict[str, float]:
    """The .geo constants for ``case`` (names as in meshes/channel.geo's DefineConstant)."""
    g, o = case.geometry, case.obstacle
    return {
        "W": float(g.width), "H": float(g.height), "D": float(g.depth),
        "Hf": float(g.feed_height), "Ho": float(g.outlet_height),
        # a full-width distributor: the .geo splits the bottom at +-Wo/2 < W/2, so it gets
        # Wo = W/2 and build_model tags the whole bottom "outlet"
        "Wo": float(case.outlet.width) if not _full_width(case) else 0.5 * float(g.width),
        "shape": float(SHAPES[o.shape]), "L": float(o.size), "Yc": float(o.center_y),
        "T": float(o.thickness),
        "h": float(case.mesh.size), "h_obs": float(case.mesh.size_obstacle),
        "h_out": float(case.mesh.size_orifice),
        "grow": GROWTH, "dim": float(g.dim),
    }


def _full_width(case: Case) -> bool:
    """Whether the outlet spans the whole bottom (a full-width distributor)."""
    return case.outlet.width >= case.geometry.width


def _tag_full_width_outlet(gmsh, case: Case) -> None:
    """Move every boundary entity of the bottom y = -outlet_height into "outlet" (tag 3)."""
    g = case.geometry
    fdim = g.dim - 1
    e = 1e-4 * g.width
    zmax = g.depth if g.dim == 3 else 0.0
    bottom = [t for _, t in gmsh.model.getEntitiesInBoundingBox(
        -g.width / 2 - e, -g.outlet_height - e, -e, g.width / 2 + e, -g.outlet_height + e,
        zmax + e, fdim)]
    walls = [int(t) for t in gmsh.model.getEntitiesForPhysicalGroup(fdim, TAGS["walls"])
             if t not in bottom]
    gmsh.model.removePhysicalGroups([(fdim, TAGS["outlet"]), (fdim, TAGS["walls"])])
    gmsh.model.addPhysicalGroup(fdim, bottom, TAGS["outlet"])
    gmsh.model.setPhysicalName(fdim, TAGS["outlet"], "outlet")
    gmsh.model.addPhysicalGroup(fdim, walls, TAGS["walls"])
    gmsh.model.setPhysicalName(fdim, TAGS["walls"], "walls")


def obstacle_area(case: Case) -> float:
    """Exact cross-section area of the obstacle (cylinder pi L^2/4, plate L T, cube L^2)."""
    o = case.obstacle
    return {"none": 0.0, "cylinder": math.pi * o.size ** 2 / 4, "plate": o.size * o.thickness,
            "cube": o.size ** 2}[o.shape]


def obstacle_perimeter(case: Case) -> float:
    """Exact perimeter of the obstacle's cross-section."""
    o = case.obstacle
    return {"none": 0.0, "cylinder": math.pi * o.size, "plate": 2 * (o.size + o.thickness),
            "cube": 4 * o.size}[o.shape]


def fluid_area(case: Case) -> float:
    """Exact area of the fluid plane: width x (feed + channel + discharge) minus the obstacle."""
    g = case.geometry
    return g.width * (g.height + g.feed_height + g.outlet_height) - obstacle_area(case)




# --------------------------------------------------------------------------------------------
# gmsh
# --------------------------------------------------------------------------------------------

_OWN = {"initialized": False}


def _gmsh_initialized(gmsh) -> bool:
    """Whether gmsh is initialised: asked of gmsh >= 4.9; gmsh 4.8 cannot tell (its API
    accepts calls before initialize()), so there it is whether this module initialised it."""
    try:
        return bool(gmsh.isInitialized())
    except AttributeError:
        return _OWN["initialized"]


def _ensure_gmsh():
    import gmsh
    if not _gmsh_initialized(gmsh):
        gmsh.initialize([], False)
        _OWN["initialized"] = True
    return gmsh


def build_model(case: Case, verbose: bool = False, generate: bool = True):
    """Build (and mesh) the case's geometry in gmsh's current model; return ``gmsh.model``.

    The case's numbers are set as ONELAB parameters "Parameters/<name>" before
    meshes/channel.geo is opened, so its DefineConstant[] picks them up (checked on gmsh 4.8).
    gmsh is initialised if needed; output is quiet unless ``verbose``.
    """
    check_geometry(case)
    gmsh = _ensure_gmsh()
    gmsh.option.setNumber("General.Terminal", 1 if verbose else 0)
    gmsh.option.setNumber("General.Verbosity", 5 if verbose else 2)
    gmsh.clear()
    params = gmsh_parameters(case)
    for name, value in params.items():
        gmsh.onelab.setNumber(f"Parameters/{name}", [value])
    try:
        gmsh.open(str(GEO_FILE))
        if _full_width(case):
            _tag_full_width_outlet(gmsh, case)
        groups = {gmsh.model.getPhysicalName(d, t): (d, t)
                  for d, t in gmsh.model.getPhysicalGroups()}
        want = [k for k in TAGS if not (k == "obstacle" and case.obstacle.shape == "none")]
        missing = [k for k in want if k not in groups]
        if missing:
            raise RuntimeError(f"{GEO_FILE.name} built no physical group(s) {missing} for "
                               f"parameters {params}")
        if generate:
            gmsh.model.mesh.generate(case.geometry.dim)
    except Exception:
        # gmsh 4.8 stays "busy" after a failed open: only a restart recovers it.
        gmsh.finalize()
        _OWN["initialized"] = False
        raise
    return gmsh.model


def finalize_gmsh() -> None:
    """Finalize gmsh if this module initialised it."""
    if _OWN["initialized"]:
        import gmsh
        gmsh.finalize()
        _OWN["initialized"] = False


def write_msh(case: Case, path: str | Path, verbose: bool = False) -> Path:
    """Mesh the case's geometry and write it as a gmsh .msh file (MSH 4.1, binary: the node
    coordinates to the bit, so a run from the file has the cells of a run meshed by gmsh);
    return the path."""
    import gmsh
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    was_ours = not _gmsh_initialized(gmsh)
    build_model(case, verbose=verbose)
    binary = gmsh.option.getNumber("Mesh.Binary")
    gmsh.option.setNumber("Mesh.Binary", 1)
    try:
        gmsh.write(str(path))
    finally:
        gmsh.option.setNumber("Mesh.Binary", binary)
    if was_ours:
        finalize_gmsh()
    return path


def _span(a) -> str:
    return f"[{a[0]:.6g}, {a[1]:.6g}]"


def mesh_file_mismatch(case: Case, gmsh) -> str | None:
    """Why the mesh in gmsh's current model (a mesh file just read) is not the case's geometry,
    or None: the physical groups of :data:`TAGS` (the obstacle's exactly when the case has
    one), linear triangles (geometry.dim = 2, in z = 0) or tetrahedra (3), the fluid's bounding
    box, the orifice's span and the obstacle's nodes, all to 1e-3 mesh.size."""
    g, o = case.geometry, case.obstacle
    dim, fdim = g.dim, g.dim - 1
    tol = 1e-3 * case.mesh.size
    cell = {2: (2, "linear triangles"), 3: (4, "linear tetrahedra")}[dim]
    have = max((d for d in (3, 2, 1) if len(gmsh.model.mesh.getElementTypes(d))), default=0)
    if have != dim:
        return (f"its cells are {have}-D, geometry.dim = {dim}" if have else
                "it holds no mesh (write it with `fempic mesh CASE -o FILE.msh`)")
    groups = set(gmsh.model.getPhysicalGroups())
    want = {name: (dim if name == "fluid" else fdim, tag) for name, tag in TAGS.items()
            if name != "obstacle" or o.shape != "none"}
    missing = [f"{n} ({d}-D, tag {t})" for n, (d, t) in want.items() if (d, t) not in groups]
    if missing:
        return (f"it has no physical group {', '.join(missing)}; a case's mesh has "
                + ", ".join(f"{n} {t}" for n, (d, t) in want.items()))
    if o.shape == "none" and (fdim, TAGS["obstacle"]) in groups:
        return 'it has an obstacle (physical group 5), obstacle.shape = "none"'
    etypes = gmsh.model.mesh.getElementTypes(dim)
    if list(etypes) != [cell[0]]:
        names = [gmsh.model.mesh.getElementProperties(t)[0] for t in etypes]
        return f"its cells are {', '.join(names)}; fempic's cells are {cell[1]}"

    def nodes(name):
        d, t = want[name]
        return np.asarray(gmsh.model.mesh.getNodesForPhysicalGroup(d, t)[1]).reshape(-1, 3)

    x = nodes("fluid")
    lo, hi = x.min(axis=0), x.max(axis=0)
    W, Ho, Htop = g.width, g.outlet_height, g.height + g.feed_height
    box = [("x", 0, (-W / 2, W / 2), f"geometry.width = {W:g}"),
           ("y", 1, (-Ho, Htop), f"geometry.outlet_height = {Ho:g}, geometry.height + "
                                 f"geometry.feed_height = {Htop:g}"),
           ("z", 2, (0.0, g.depth if dim == 3 else 0.0),
            f"geometry.depth = {g.depth:g}" if dim == 3 else "geometry.dim = 2 (z = 0)")]
    for axis, i, want_span, keys in box:
        if abs(lo[i] - want_span[0]) > tol or abs(hi[i] - want_span[1]) > tol:
            return (f"its bounding box {axis} in {_span((lo[i], hi[i]))} does not match {keys} "
                    f"({axis} in {_span(want_span)})")
    xo = nodes("outlet")
    half = W / 2 if _full_width(case) else case.outlet.width / 2
    span = (xo[:, 0].min(), xo[:, 0].max())
    if abs(span[0] + half) > tol or abs(span[1] - half) > tol or \
            np.abs(xo[:, 1] + Ho).max() > tol:
        return (f"its outlet (physical group 3) spans x in {_span(span)}, y in "
                f"{_span((xo[:, 1].min(), xo[:, 1].max()))}; outlet.width = "
                f"{case.outlet.width:g} puts it at x in {_span((-half, half))}, y = {-Ho:g}")
    if o.shape == "none":
        return None
    xb = nodes("obstacle")
    what = (f'obstacle.shape = "{o.shape}", obstacle.size = {o.size:g}, obstacle.center_y = '
            f"{o.center_y:g}" + (f", obstacle.thickness = {o.thickness:g}"
                                 if o.shape == "plate" else ""))
    if o.shape == "cylinder":
        r = np.hypot(xb[:, 0], xb[:, 1] - o.center_y)
        if np.abs(r - o.size / 2).max() > tol:
            return (f"its obstacle (physical group 5) has nodes at {_span((r.min(), r.max()))} "
                    f"from (0, obstacle.center_y), {what} puts them at {o.size / 2:g}")
        return None
    hx, hy = obstacle_half_extent(o)
    got = [(xb[:, 0].min(), xb[:, 0].max()), (xb[:, 1].min(), xb[:, 1].max())]
    exp = [(-hx, hx), (o.center_y - hy, o.center_y + hy)]
    if any(abs(a - b) > tol for gs, es in zip(got, exp) for a, b in zip(gs, es)):
        return (f"its obstacle (physical group 5) spans x in {_span(got[0])}, y in "
                f"{_span(got[1])}; {what} make x in {_span(exp[0])}, y in {_span(exp[1])}")
    return None


@dataclass
class Domain:
    """A distributed dolfinx mesh of the case's geometry and its tags.

    mesh, cell_tags, facet_tags: from gmshio.model_to_mesh; tags: :data:`TAGS`;
    dim: 2 or 3; depth: the quasi-2D gap (m), the thickness of the plane in 2D.
    """
    mesh: Any
    cell_tags: Any
    facet_tags: Any
    tags: dict
    dim: int
    depth: float

    def facets(self, name: str) -> np.ndarray:
        """Local indices of the facets tagged ``name`` ("inlet", "outlet", "walls", ...)."""
        return np.asarray(self.facet_tags.find(self.tags[name]), dtype=np.int32)


def create_domain(case: Case, comm=None, verbose: bool = False) -> Domain:
    """Mesh on rank 0 of ``comm`` (default COMM_WORLD) and distribute it with dolfinx; with
    ``mesh.file``, read that file instead (:func:`read_domain`)."""
    from mpi4py import MPI
    from fempic.fem.compat import model_to_mesh
    comm = MPI.COMM_WORLD if comm is None else comm
    check_geometry(case)  # the same on every rank: all raise the same CaseError
    if case.mesh.file:
        return read_domain(case, comm, verbose=verbose)
    error = None
    was_ours = False
    if comm.rank == 0:
        import gmsh
        was_ours = not _gmsh_initialized(gmsh)
        try:
            build_model(case, verbose=verbose)
        except Exception as e:  # noqa: BLE001 - re-raised on every rank below
            error = f"{type(e).__name__}: {e}"
    error = comm.bcast(error, root=0)
    if error is not None:
        raise RuntimeError(f"meshing failed on rank 0: {error}")
    import gmsh
    mesh, cell_tags, facet_tags = model_to_mesh(gmsh.model, comm, 0, gdim=case.geometry.dim)
    if comm.rank == 0 and was_ours:
        finalize_gmsh()
    return Domain(mesh=mesh, cell_tags=cell_tags, facet_tags=facet_tags, tags=dict(TAGS),
                  dim=case.geometry.dim, depth=float(case.geometry.depth))


def _gmsh_to_read(verbose):
    """gmsh, initialised for reading a file (quiet unless verbose), and whether this call
    initialised it (then the caller finalises it)."""
    import gmsh
    was_ours = not _gmsh_initialized(gmsh)
    gmsh = _ensure_gmsh()
    gmsh.option.setNumber("General.Terminal", 1 if verbose else 0)
    gmsh.option.setNumber("General.Verbosity", 5 if verbose else 2)
    return gmsh, was_ours


def _mesh_file(case: Case, comm, verbose: bool, distribute: bool):
    """The case's mesh file read on rank 0 of ``comm`` and checked against the case
    (:func:`mesh_file_mismatch`), then distributed by dolfinx (``distribute``: (mesh,
    cell_tags, facet_tags)) or not (None).  A file that gmsh cannot read or that is another
    geometry's: CaseError naming mesh.file (every rank)."""
    from fempic.fem.compat import MshReadError, check_msh, read_msh
    path = case.mesh.file
    was_ours = False
    if comm.rank == 0:
        _, was_ours = _gmsh_to_read(verbose)
    check = lambda gmsh: mesh_file_mismatch(case, gmsh)      # noqa: E731
    try:
        out = (read_msh(path, comm, 0, gdim=case.geometry.dim, check=check) if distribute
               else check_msh(path, comm, 0, check=check))
    except MshReadError as e:
        if comm.rank == 0:      # gmsh 4.8 stays "busy" after a failed read: only a restart
            import gmsh         # recovers it
            gmsh.finalize()
            _OWN["initialized"] = False
        raise CaseError(f"mesh.file = {format_value(path)}: {e}") from None
    if comm.rank == 0 and was_ours:
        finalize_gmsh()
    return out


def check_mesh_file(case: Case, comm=None) -> None:
    """CaseError naming mesh.file (on every rank of ``comm``) when rank 0's gmsh cannot read
    the case's mesh file or :func:`mesh_file_mismatch` finds it another geometry's; nothing is
    distributed (`fempic check`)."""
    from mpi4py import MPI
    _mesh_file(case, MPI.COMM_WORLD if comm is None else comm, False, distribute=False)


def read_domain(case: Case, comm=None, verbose: bool = False) -> Domain:
    """The mesh of ``mesh.file``: read on rank 0 of ``comm`` (no gmsh geometry is built),
    checked against the case (:func:`mesh_file_mismatch`), distributed by dolfinx.  A file
    that gmsh cannot read or that is another geometry's: CaseError naming mesh.file (every
    rank)."""
    from mpi4py import MPI
    comm = MPI.COMM_WORLD if comm is None else comm
    mesh, cell_tags, facet_tags = _mesh_file(case, comm, verbose, distribute=True)
    return Domain(mesh=mesh, cell_tags=cell_tags, facet_tags=facet_tags, tags=dict(TAGS),
                  dim=case.geometry.dim, depth=float(case.geometry.depth))
