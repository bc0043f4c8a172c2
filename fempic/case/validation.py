"""Validation: raw TOML-like data -> a :class:`~fempic.case.schema.Case`, or a CaseError.

Every rule names the dotted key, the value and what is allowed::

    particles.eps_cp = 1.2: must be in (0, 1)

Sections and keys are checked against their declarations (the plain sections' field
Coefficients, the models' coefficients in fempic.registry); then the rules that tie keys
together (:func:`cross_checks`) and the ones that make the geometry buildable and meshable
(:func:`check_geometry`).
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

from fempic.case.schema import (MODEL_SECTIONS, PLAIN_SECTIONS, SECTIONS, SOLVER_BLOCKS, Case,
                                Geometry, Mesh, Obstacle, Solver, model_section, spec_of)
from fempic.errors import CaseError
from fempic.registry import format_value

__all__ = ["case_from_dict", "build_section", "cross_checks", "check_geometry",
           "check_study_keys", "default_lines_y", "obstacle_half_extent", "SHAPES"]

#: obstacle.shape -> the .geo's `shape` number
SHAPES: dict[str, int] = {"none": 0, "cylinder": 1, "plate": 2, "cube": 3}

_OPTION_RE = re.compile(r"^[A-Za-z0-9_]+$")


def _unknown_key(section: str, key: str, value: Any, allowed: Sequence[str]) -> CaseError:
    near = difflib.get_close_matches(key, allowed, n=1)
    hint = f"; did you mean {section}.{near[0]}?" if near else ""
    return CaseError(f"{section}.{key} = {format_value(value)}: unknown key; [{section}] has "
                     f"{', '.join(allowed)}{hint}")


def _build_solver(raw: Mapping) -> Solver:
    out = {}
    for block, table in raw.items():
        if block not in SOLVER_BLOCKS:
            raise _unknown_key("solver", block, table, SOLVER_BLOCKS)
        if not isinstance(table, Mapping):
            raise CaseError(f"solver.{block} = {format_value(table)}: must be a table of PETSc "
                            f"options (option_name = value)")
        opts = {}
        for name, v in table.items():
            key = f"solver.{block}.{name}"
            name = name.lstrip("-")
            if not _OPTION_RE.match(name):
                raise CaseError(f"{key} = {format_value(v)}: not a PETSc option name "
                                "(letters, digits, underscores)")
            if isinstance(v, (Mapping, list, tuple)) or v is None:
                raise CaseError(f"{key} = {format_value(v)}: must be a string, number or "
                                "boolean")
            opts[name] = v
        out[block] = opts
    return Solver(**out)


def build_section(name: str, raw: Mapping) -> Any:
    """One section from its raw table, every key and value checked."""
    if name == "solver":
        return _build_solver(raw)
    if name in MODEL_SECTIONS:
        return model_section(name, raw)
    cls = PLAIN_SECTIONS[name]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in raw.items():
        if key not in fields:
            raise _unknown_key(name, key, value, list(fields))
        kwargs[key] = spec_of(fields[key]).check(f"{name}.{key}", value)
    return cls(**kwargs)


def default_lines_y(obstacle: Obstacle, geometry: Geometry) -> tuple[float, ...]:
    """The observe.lines_y default: obstacle mid-height, one L above and below, one far above.

    "Far above" is three quarters of the way from the obstacle centre to the channel top
    (0.35 m in case 1).  Lines outside the channel proper are dropped; rounded to 1 nm.
    """
    yc, L, H = obstacle.center_y, obstacle.size, geometry.height
    lines = [yc, yc + L, yc - L, yc + 0.75 * (H - yc)]
    out = tuple(round(y, 9) for y in lines if 0.0 <= y <= H)
    return out or (round(0.5 * H, 9),)


def cross_checks(case: Case) -> None:
    """The rules that tie keys of different sections together."""
    p, t, g, o = case.particles, case.time, case.geometry, case.observe
    if not p.eps_init < p.eps_cp:
        raise CaseError(f"particles.eps_init = {format_value(p.eps_init)}: must be in "
                        f"(0, eps_cp) = (0, {p.eps_cp:g})")
    if not p.eps_feed < p.eps_cp:
        raise CaseError(f"particles.eps_feed = {format_value(p.eps_feed)}: must be in "
                        f"(0, eps_cp) = (0, {p.eps_cp:g})")
    if not t.dt < t.end:
        raise CaseError(f"time.dt = {format_value(t.dt)}: must be smaller than time.end = "
                        f"{t.end:g} s")
    bad = [y for y in o.lines_y if not 0.0 <= y <= g.height]
    if bad:
        raise CaseError(f"observe.lines_y = {format_value(list(o.lines_y))}: every line must "
                        f"lie in the channel, 0 <= y <= geometry.height = {g.height:g} m "
                        f"(outside: {format_value(bad)})")
    mu_w = case.walls.coeffs.get("mu_w", 0.0)
    if mu_w and g.dim != 2:
        raise CaseError(f"walls.mu_w = {format_value(mu_w)} with geometry.dim = {g.dim}: "
                        "side-wall friction models the front/back walls of the quasi-2D gap; "
                        "allowed: walls.mu_w = 0 in 3D (the walls are in the mesh)")
    fr = case.frictional.coeffs
    if fr.get("wall_stress", "phi") == "column" and not (
            mu_w and case.walls.coeffs.get("wall_stress") == "column"):
        raise CaseError(f'frictional.wall_stress = "column" with walls.mu_w = '
                        f"{format_value(mu_w)} and walls.wall_stress = "
                        f"{format_value(case.walls.coeffs.get('wall_stress'))}: the channel's "
                        "walls press with the column load of the gap's friction; allowed: "
                        'walls.mu_w > 0 and walls.wall_stress = "column"')
    if not o.bin_width <= g.width:
        raise CaseError(f"observe.bin_width = {format_value(o.bin_width)}: must be <= "
                        f"geometry.width = {g.width:g} m")
    if not o.field_cell <= g.width:
        raise CaseError(f"observe.field_cell = {format_value(o.field_cell)}: must be <= "
                        f"geometry.width = {g.width:g} m (0: max(bin_width, mesh.size))")


def obstacle_half_extent(obstacle: Obstacle) -> tuple[float, float]:
    """(half width in x, half height in y) of the obstacle; (0, 0) for none."""
    o = obstacle
    if o.shape == "none":
        return 0.0, 0.0
    if o.shape == "plate":
        return 0.5 * o.size, 0.5 * o.thickness
    return 0.5 * o.size, 0.5 * o.size


def check_geometry(case: Case) -> None:
    """Raise CaseError naming the case key when the geometry cannot be built or meshed.

    Rules: every size positive; the orifice narrower than the channel; the obstacle inside
    the channel proper (0 <= y <= height) and clear of the side walls by at least one element
    (mesh.size_obstacle); element sizes no larger than the features they must resolve (the
    widths and heights of the sections, the orifice, the obstacle size L); mesh.size_orifice 0
    or at most mesh.size, and only on an orifice with edges.
    """
    g, o, m = case.geometry, case.obstacle, case.mesh
    W, H, Hf, Ho, Wo = g.width, g.height, g.feed_height, g.outlet_height, case.outlet.width
    h, h_obs = m.size, m.size_obstacle
    for key, v in [("geometry.width", W), ("geometry.height", H), ("geometry.depth", g.depth),
                   ("geometry.feed_height", Hf), ("geometry.outlet_height", Ho),
                   ("outlet.width", Wo), ("mesh.size", h), ("mesh.size_obstacle", h_obs),
                   ("obstacle.size", o.size), ("obstacle.thickness", o.thickness)]:
        if not (v > 0 and math.isfinite(v)):
            raise CaseError(f"{key} = {v!r}: must be a positive length (m)")
    if g.dim not in (2, 3):
        raise CaseError(f"geometry.dim = {g.dim!r}: must be 2 or 3")
    if o.shape not in SHAPES:
        raise CaseError(f"obstacle.shape = {o.shape!r}: must be one of {', '.join(SHAPES)}")
    if not (Wo < W or (Wo == W and case.outlet.model == "distributor")):
        raise CaseError(f"outlet.width = {Wo!r}: must be smaller than geometry.width = {W:g} m "
                        "(the orifice is a slot in the discharge section's bottom; only "
                        "outlet.model = distributor may span the whole width, outlet.width = "
                        "geometry.width)")
    if o.shape != "none":
        hx, hy = obstacle_half_extent(o)
        if not 2 * hx < W:
            raise CaseError(f"obstacle.size = {o.size!r}: must be smaller than geometry.width "
                            f"= {W:g} m (the obstacle would touch or cross the side walls)")
        gap = 0.5 * W - hx
        if gap < h_obs:
            raise CaseError(f"obstacle.size = {o.size!r}: leaves a gap of {gap:.4g} m to the "
                            f"side walls, less than one element (mesh.size_obstacle = "
                            f"{h_obs:g} m); allowed: obstacle.size <= {W - 2 * h_obs:.6g} m")
        if not (o.center_y - hy >= 0.0 and o.center_y + hy <= H):
            raise CaseError(f"obstacle.center_y = {o.center_y!r}: the obstacle (half height "
                            f"{hy:g} m) must lie in the channel proper, "
                            f"{hy:g} <= center_y <= {H - hy:g} m (geometry.height = {H:g} m)")
        if h_obs > o.size:
            raise CaseError(f"mesh.size_obstacle = {h_obs!r}: must be <= obstacle.size = "
                            f"{o.size:g} m (elements larger than the obstacle)")
    if h_obs > h:
        raise CaseError(f"mesh.size_obstacle = {h_obs!r}: must be <= mesh.size = {h:g} m")
    h_out = m.size_orifice
    if not (h_out >= 0 and math.isfinite(h_out)) or h_out > h:
        raise CaseError(f"mesh.size_orifice = {h_out!r}: must be 0 (no refinement) or a length "
                        f"in (0, mesh.size = {h:g}] m")
    if h_out > 0 and Wo >= W:
        raise CaseError(f"mesh.size_orifice = {h_out!r}: an outlet as wide as the channel "
                        f"(outlet.width = {Wo:g} m = geometry.width) has no edges to refine; "
                        "allowed: mesh.size_orifice = 0")
    for key, v in [("geometry.width", W), ("geometry.height", H),
                   ("geometry.feed_height", Hf), ("geometry.outlet_height", Ho),
                   ("outlet.width", Wo)]:
        if h > v:
            raise CaseError(f"mesh.size = {h!r}: must be <= {key} = {v:g} m "
                            "(at least one element across every feature)")


_geometry_rules = check_geometry


def _mesh_file(mesh: Mesh) -> Mesh:
    """The [mesh] section with mesh.file an absolute path (a relative one is taken from the
    current directory: load_case has already resolved a case file's own against its folder);
    a CaseError naming the key when the file is not there."""
    if not mesh.file:
        return mesh
    path = os.path.abspath(os.path.expanduser(mesh.file))
    if not os.path.isfile(path):
        where = "" if path == mesh.file else f" ({path})"
        raise CaseError(f"mesh.file = {format_value(mesh.file)}: no such file{where}; make it "
                        "with `fempic mesh CASE -o FILE.msh`, or leave mesh.file empty (gmsh "
                        "meshes the geometry)")
    return dataclasses.replace(mesh, file=path)


def check_study_keys(case: Case, keys: Sequence[str], what: str) -> None:
    """A study that varies ``keys`` cannot use a mesh file when one of them shapes the mesh
    (the element sizes: the file's cells would stay the file's; a geometry key: the file
    would no longer match the geometry).  CaseError naming the key and mesh.file."""
    if not case.mesh.file:
        return
    for key in keys:
        sizes = key in ("mesh.size", "mesh.size_obstacle", "mesh.size_orifice")
        if sizes or key.split(".", 1)[0] in ("geometry", "obstacle") or key == "outlet.width":
            why = ("the file's cells do not follow the element sizes" if sizes else
                   "the file holds one geometry, which the other values would not match")
            raise CaseError(f"{what} varies {key} with mesh.file = {format_value(case.mesh.file)}"
                            f": {why}; allowed: vary {key} without mesh.file (gmsh meshes each "
                            "run)")


def case_from_dict(data: Mapping[str, Any], check_geometry: bool = True) -> Case:
    """Build and validate a Case from nested TOML-like data; missing keys take defaults."""
    if not isinstance(data, Mapping):
        raise CaseError(f"a case must be a table of sections, got {format_value(data)}")
    sections = {}
    for name, table in data.items():
        if name not in SECTIONS:
            near = difflib.get_close_matches(name, SECTIONS, n=1)
            raise CaseError(f"[{name}] = {format_value(table)}: unknown section; sections are "
                            f"{', '.join(SECTIONS)}"
                            + (f"; did you mean [{near[0]}]?" if near else ""))
        if not isinstance(table, Mapping):
            raise CaseError(f"{name} = {format_value(table)}: must be a table ([{name}]) of "
                            "keys")
        sections[name] = build_section(name, table)
    for name in SECTIONS:
        if name not in sections:
            sections[name] = build_section(name, {})
    if "lines_y" not in data.get("observe", {}):
        sections["observe"] = dataclasses.replace(
            sections["observe"],
            lines_y=default_lines_y(sections["obstacle"], sections["geometry"]))
    sections["mesh"] = _mesh_file(sections["mesh"])
    case = Case(**sections)
    cross_checks(case)
    if check_geometry:
        _geometry_rules(case)
    return case
