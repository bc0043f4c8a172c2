"""The channel geometry: areas, boundary lengths and tags against exact values; bad geometry."""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import ufl
from mpi4py import MPI

import dolfinx
from fempic.case import CaseError, case_from_dict, case_to_dict, check_geometry, load_case
from fempic.fem.geometry import (GEO_FILE, TAGS, create_domain, fluid_area, gmsh_parameters,
                                 obstacle_area, obstacle_perimeter, write_msh)

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "demos" / "cases" / "cylinder.toml"
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"


def _integrate(expr):
    return MPI.COMM_WORLD.allreduce(
        dolfinx.fem.assemble_scalar(dolfinx.fem.form(expr)), op=MPI.SUM)


def _measures(domain):
    ds = ufl.Measure("ds", domain=domain.mesh, subdomain_data=domain.facet_tags)
    return ufl.dx(domain=domain.mesh), ds


@pytest.mark.parametrize("path", [SMALL, CASE1], ids=["small", "case1"])
@pytest.mark.parametrize("shape", ["cylinder", "plate", "cube", "none"])
def test_2d_area_and_boundary_lengths(path, shape):
    case = load_case(path, [f"obstacle.shape={shape}"])
    g, W, Wo = case.geometry, case.geometry.width, case.outlet.width
    domain = create_domain(case)
    assert domain.dim == 2 and domain.depth == g.depth and domain.tags == TAGS
    assert domain.mesh.topology.cell_type == dolfinx.mesh.CellType.triangle
    dx, ds = _measures(domain)
    area = _integrate(1.0 * dx)
    length = {name: _integrate(1.0 * ds(tag)) for name, tag in TAGS.items() if name != "fluid"}
    for name, tag in TAGS.items():
        if name != "fluid":
            idx = domain.facets(name)
            assert np.all(domain.facet_tags.values[np.isin(domain.facet_tags.indices, idx)] == tag)
            assert (len(idx) > 0) == (length[name] > 0)
    h_total = g.height + g.feed_height + g.outlet_height
    # Straight edges are meshed exactly: only round-off (1e-12 relative) separates these.
    assert length["inlet"] == pytest.approx(W, rel=1e-12)
    assert length["outlet"] == pytest.approx(Wo, rel=1e-12)
    assert length["walls"] == pytest.approx(2 * h_total + (W - Wo), rel=1e-12)
    exact = W * h_total - obstacle_area(case)        # analytic fluid area
    assert exact == pytest.approx(fluid_area(case), rel=1e-15)
    if shape in ("plate", "cube", "none"):
        assert area == pytest.approx(exact, rel=1e-12)
        assert length["obstacle"] == pytest.approx(obstacle_perimeter(case), rel=1e-12, abs=0)
        return
    # Cylinder: the mesh is the inscribed polygon whose vertices gmsh puts on the circle, so the
    # fluid area exceeds the exact one by the circular segments cut off by the chords s_i,
    # R^2/2 (theta_i - sin theta_i) with theta_i = 2 asin(s_i / 2R), and the arcs the chords
    # subtend, R theta_i, add up to the circumference pi L.  Sums over the obstacle facets are
    # integrals over ds(obstacle) of (per-facet constant) / s, with s = FacetArea = s_i.
    # Both identities are exact, so only round-off (~1e-12 relative) remains.
    R = 0.5 * case.obstacle.size
    s = ufl.FacetArea(domain.mesh)
    theta = 2 * ufl.asin(s / (2 * R))
    dso = ds(TAGS["obstacle"])
    sum_s = _integrate(1.0 * dso)
    segments = _integrate(R ** 2 / 2 * (theta - ufl.sin(theta)) / s * dso)
    arcs = _integrate(R * theta / s * dso)
    assert arcs == pytest.approx(math.pi * case.obstacle.size, rel=1e-10)
    assert area - exact == pytest.approx(segments, rel=1e-6)   # 1e-6: the difference of two
    # areas ~1e-3 apart at 1e-15 round-off each, relative to segments ~1e-4 of the area
    # Chord bound at the element size at the obstacle: the longest chord s_max is h_obs up to
    # gmsh's 1D sizing (<= 20 % over).  A chord's segment per unit chord length,
    # seg(s)/s, grows with s (about s^2/(12 R)), so the area error is at most
    # (sum s_i) seg(s_max)/s_max <= pi L seg(s_max)/s_max ~ pi s_max^2/6; the polygon's
    # perimeter falls short of pi L by at most the same relative arc-chord excess.
    s_max = domain.mesh.comm.allreduce(
        max(_facet_lengths(domain, TAGS["obstacle"]), default=0.0), op=MPI.MAX)
    assert s_max <= 1.2 * case.mesh.size_obstacle
    th = 2 * math.asin(s_max / (2 * R))
    seg_per_chord = R ** 2 / 2 * (th - math.sin(th)) / s_max
    # (equal chords make the bounds equalities: 1e-9 relative slack for round-off)
    assert 0 < area - exact <= math.pi * case.obstacle.size * seg_per_chord * (1 + 1e-9)
    assert 0 < math.pi * case.obstacle.size - sum_s <= math.pi * case.obstacle.size * (
        1 - s_max / (R * th)) * (1 + 1e-9)


def _facet_lengths(domain, tag):
    """Lengths of the local facets with ``tag``, one per adjacent cell (a cell touching two
    tagged facets gets their mean): assembled FacetArea against DG0 test functions."""
    mesh = domain.mesh
    V = dolfinx.fem.FunctionSpace(mesh, ("DG", 0))
    v = ufl.TestFunction(V)
    ds = ufl.Measure("ds", domain=mesh, subdomain_data=domain.facet_tags)
    one = dolfinx.fem.petsc.assemble_vector(dolfinx.fem.form(v * ds(tag)))
    s2 = dolfinx.fem.petsc.assemble_vector(dolfinx.fem.form(ufl.FacetArea(mesh) * v * ds(tag)))
    n_local = V.dofmap.index_map.size_local
    a, b = one.array[:n_local], s2.array[:n_local]
    mask = a > 0
    return list(b[mask] / a[mask] * 1.0) if mask.any() else []


def _boundary_facet_ends(domain, name):
    """(n, 2, 2) x-y coordinates of the two ends of each local facet tagged ``name`` (2D)."""
    from fempic.fem.compat import facet_node_coordinates
    return facet_node_coordinates(domain.mesh, domain.facets(name))[:, :, :2]


@pytest.mark.parametrize("h_out", [0.001, 0.0005])
def test_the_orifice_edges_are_refined_to_size_orifice(h_out):
    """mesh.size_orifice grades the elements at the orifice's two edges down to it: every
    outlet and wall facet that touches an edge is no longer than h_out up to gmsh's 1D sizing
    (<= 20 % over, as at the obstacle), facets at the slot's centre keep mesh.size, and the
    boundary stays exact."""
    path = ROOT / "demos" / "cases" / "dem_plate.toml"
    plain = load_case(path)
    case = load_case(path, [f"mesh.size_orifice={h_out}"])
    h, Wo, Ho = case.mesh.size, case.outlet.width, case.geometry.outlet_height
    domain = create_domain(case)
    corners = np.array([[-Wo / 2, -Ho], [Wo / 2, -Ho]])
    longest_at_edge, centre = 0.0, []
    for name in ("outlet", "walls"):
        ends = _boundary_facet_ends(domain, name)
        length = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
        touch = np.isclose(ends[:, :, None, :], corners[None, None], atol=1e-9 * h).all(-1)
        at_edge = touch.any(axis=(1, 2))
        longest_at_edge = max(longest_at_edge, length[at_edge].max(initial=0.0))
        if name == "outlet":
            centre += list(length[np.abs(ends.mean(axis=1)[:, 0]) < h])
    comm = domain.mesh.comm
    assert comm.allreduce(longest_at_edge, op=MPI.MAX) <= 1.2 * h_out
    assert comm.allreduce(int(longest_at_edge > 0), op=MPI.SUM) >= 1  # both edges are meshed
    # The grading reaches h at h_out + (h - h_out) / grow from an edge: 15-17.5 mm, inside the
    # 32 mm slot's half width, so its centre keeps mesh.size (gmsh's sizing within 20 %)
    centre = comm.allgather(centre)
    assert min(sum(centre, [])) >= 0.8 * h
    dx, ds = _measures(domain)
    assert _integrate(1.0 * ds(TAGS["outlet"])) == pytest.approx(Wo, rel=1e-12)
    assert _integrate(1.0 * dx) == pytest.approx(fluid_area(case), rel=1e-12)
    # local: far fewer cells than meshing everything at h_out would take
    cells = comm.allreduce(domain.mesh.topology.index_map(2).size_local, op=MPI.SUM)
    base = create_domain(plain)
    cells0 = comm.allreduce(base.mesh.topology.index_map(2).size_local, op=MPI.SUM)
    assert cells0 < cells < 1.5 * cells0
    assert gmsh_parameters(plain)["h_out"] == 0.0


def test_size_orifice_refuses_an_outlet_without_edges():
    with pytest.raises(CaseError, match=r"mesh\.size_orifice = 0\.001: an outlet as wide"):
        load_case(SMALL, ["outlet.model=distributor", "outlet.width=0.04",
                          "mesh.size_orifice=0.001"])


def test_3d_coarse_volume_and_surfaces():
    """dim = 3 extrudes the plane over the depth: volume = plane area x D, tetrahedra."""
    over = ["mesh.size=0.005", "mesh.size_obstacle=0.0025"]
    case2 = load_case(SMALL, over)
    case3 = load_case(SMALL, over + ["geometry.dim=3"])
    D = case3.geometry.depth
    d2, d3 = create_domain(case2), create_domain(case3)
    assert d3.dim == 3 and d3.mesh.topology.cell_type == dolfinx.mesh.CellType.tetrahedron
    dx2, ds2 = _measures(d2)
    dx3, ds3 = _measures(d3)
    area = _integrate(1.0 * dx2)
    # The same size field meshes the same circle polygon in 2D and on the extruded base, so the
    # prism volume is area x D to round-off.
    assert _integrate(1.0 * dx3) == pytest.approx(area * D, rel=1e-10)
    assert area == pytest.approx(fluid_area(case2), rel=1e-3)   # polygon vs circle: ~1e-4
    g, W, Wo = case3.geometry, case3.geometry.width, case3.outlet.width
    h_total = g.height + g.feed_height + g.outlet_height
    assert _integrate(1.0 * ds3(TAGS["inlet"])) == pytest.approx(W * D, rel=1e-10)
    assert _integrate(1.0 * ds3(TAGS["outlet"])) == pytest.approx(Wo * D, rel=1e-10)
    # walls: side walls, bottom beside the orifice, and the front and back (glass) walls
    walls = (2 * h_total + W - Wo) * D + 2 * area
    assert _integrate(1.0 * ds3(TAGS["walls"])) == pytest.approx(walls, rel=1e-10)
    obstacle2 = _integrate(1.0 * ds2(TAGS["obstacle"]))
    assert _integrate(1.0 * ds3(TAGS["obstacle"])) == pytest.approx(obstacle2 * D, rel=1e-10)


def test_gmsh_command_line_uses_the_same_geo(tmp_path):
    """`gmsh -setnumber ... meshes/channel.geo -2` meshes exactly what fempic meshes."""
    meshio = pytest.importorskip("meshio")
    gmsh_bin = shutil.which("gmsh")
    assert gmsh_bin, "the gmsh program is installed by `make` (Debian package gmsh)"
    case = load_case(SMALL, ["obstacle.shape=plate"])
    cmd = [gmsh_bin]
    for name, value in gmsh_parameters(case).items():
        cmd += ["-setnumber", name, repr(value)]
    shell = tmp_path / "shell.msh"
    subprocess.run(cmd + [str(GEO_FILE), "-2", "-o", str(shell)], check=True,
                   capture_output=True, timeout=120)
    api = write_msh(case, tmp_path / "api.msh")
    a, b = meshio.read(shell), meshio.read(api)
    assert set(a.field_data) == set(b.field_data) == set(TAGS)
    assert {k: int(v[0]) for k, v in a.field_data.items()} == TAGS
    assert len(a.points) == len(b.points)
    tri = lambda m: sum(len(c.data) for c in m.cells if c.type == "triangle")  # noqa: E731
    assert tri(a) == tri(b) > 0
    # and the .geo's own defaults are the paper's case 1
    default = tmp_path / "default.msh"
    subprocess.run([gmsh_bin, str(GEO_FILE), "-2", "-o", str(default)], check=True,
                   capture_output=True, timeout=120)
    assert set(meshio.read(default).field_data) == set(TAGS)
    assert gmsh_parameters(load_case(None))["W"] == 0.160


IMPOSSIBLE = [
    ("obstacle.size=0.04", r"obstacle\.size = 0\.04: must be smaller than geometry\.width"),
    ("obstacle.size=0.039", r"obstacle\.size = 0\.039: leaves a gap"),
    ("obstacle.center_y=0.099", r"obstacle\.center_y = 0\.099: .*channel proper"),
    ("obstacle.center_y=-0.01", r"obstacle\.center_y = -0\.01: .*channel proper"),
    ("outlet.width=0.05", r"outlet\.width = 0\.05: must be smaller than geometry\.width"),
    ("mesh.size=0.02", r"mesh\.size = 0\.02: must be <= geometry\.feed_height"),
    ("mesh.size_obstacle=0.006", r"mesh\.size_obstacle = 0\.006: must be <= obstacle\.size"),
    ("mesh.size_obstacle=0.003", r"mesh\.size_obstacle = 0\.003: must be <= mesh\.size"),
    ("mesh.size_orifice=0.003", r"mesh\.size_orifice = 0\.003: must be 0 .*mesh\.size"),
]


@pytest.mark.parametrize("override,message", IMPOSSIBLE)
def test_impossible_geometry_names_the_parameter(override, message):
    with pytest.raises(CaseError, match=message):
        load_case(SMALL, [override])
    # check_geometry itself, on a case built without the geometry check
    key, value = override.split("=")
    data = case_to_dict(load_case(SMALL))
    section, name = key.split(".")
    data[section][name] = float(value)
    unchecked = case_from_dict(data, check_geometry=False)
    with pytest.raises(CaseError, match=message):
        check_geometry(unchecked)
    with pytest.raises(CaseError, match=message):
        create_domain(unchecked)


def test_both_cases_stay_meshable_with_every_shape():
    """The interfaces promise: both cases accept every obstacle shape (checked, not meshed)."""
    for path in (SMALL, CASE1):
        for shape in ("cylinder", "plate", "cube", "none"):
            check_geometry(load_case(path, [f"obstacle.shape={shape}"]))


@pytest.mark.mpi
def test_create_domain_under_mpi(tmp_path):
    """Meshed on rank 0, distributed over 2 ranks: the same area and outlet length."""
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not installed")
    script = (
        "import ufl, dolfinx; from mpi4py import MPI\n"
        "from fempic.case import load_case; from fempic.fem.geometry import create_domain, TAGS\n"
        f"c = load_case({str(SMALL)!r}, ['obstacle.shape=cube'])\n"
        "d = create_domain(c)\n"
        "ds = ufl.Measure('ds', domain=d.mesh, subdomain_data=d.facet_tags)\n"
        "f = lambda e: MPI.COMM_WORLD.allreduce("
        "dolfinx.fem.assemble_scalar(dolfinx.fem.form(e)), op=MPI.SUM)\n"
        "A = f(1.0 * ufl.dx(domain=d.mesh)); Lo = f(1.0 * ds(TAGS['outlet']))\n"
        "n = d.mesh.topology.index_map(2).size_local\n"
        "rows = MPI.COMM_WORLD.gather((MPI.COMM_WORLD.rank, n, A, Lo), root=0)\n"
        "if MPI.COMM_WORLD.rank == 0:\n"
        "    for r in rows: print('RESULT', *map(repr, r))\n")
    path = tmp_path / "domain_mpi.py"
    path.write_text(script)
    # env: Python's snapshot of the environment, without the OMPI_*/PMIX_* variables that
    # MPI_Init (mpi4py imported here) set in this process's C environment, which make a nested
    # mpirun fail silently.
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    out = subprocess.run([mpirun, "--allow-run-as-root", "--oversubscribe", "-n", "2",
                          sys.executable, str(path)], capture_output=True, text=True,
                         timeout=300, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith("RESULT")]
    assert len(rows) == 2 and all(int(r[2]) > 0 for r in rows)   # both ranks own cells
    case = load_case(SMALL, ["obstacle.shape=cube"])
    for r in rows:
        assert float(r[3]) == pytest.approx(fluid_area(case), rel=1e-12)
        assert float(r[4]) == pytest.approx(case.outlet.width, rel=1e-12)
