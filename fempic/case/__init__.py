"""Case files: TOML -> a validated :class:`Case`, ``--set K=V`` overrides, TOML back out.

A case file is a TOML document with one table per section (``[geometry]``, ``[stress]``, ...);
every key has a default (the paper's case 1, ``demos/cases/cylinder.toml``).  Validation
happens at load: an unknown section or key, a value of the wrong type or outside its physical
range raises :class:`CaseError`, whose message names the dotted key, the value and what is
allowed::

    particles.eps_cp = 1.2: must be in (0, 1)

- :mod:`fempic.case.schema`: the sections and their keys (units, defaults, ranges); the
  sub-model sections take their coefficients from the models (fempic.registry);
- :mod:`fempic.case.validation`: the checks, including the geometry's feasibility;
- :mod:`fempic.case.io`: load, overrides, back to TOML;
- :func:`shipped_case`: the case files shipped with the package (package data).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from fempic.case.io import (apply_overrides, case_to_dict, case_to_toml, get_value, load_case,
                            parse_override)
from fempic.case.schema import (MODEL_SECTIONS, SECTIONS, SOLVER_BLOCKS, Case, Geometry, Mesh,
                                ModelSection, Observe, Obstacle, Output, Particles, Solver, Time)
from fempic.case.validation import (SHAPES, case_from_dict, check_geometry, check_study_keys,
                                    default_lines_y, obstacle_half_extent)
from fempic.errors import CaseError

__all__ = ["CaseError", "Case", "ModelSection", "Geometry", "Obstacle", "Mesh", "Particles",
           "Time", "Observe", "Output", "Solver", "SECTIONS", "MODEL_SECTIONS",
           "SOLVER_BLOCKS", "SHAPES", "load_case", "apply_overrides", "parse_override",
           "case_from_dict", "case_to_dict", "case_to_toml", "get_value", "default_lines_y",
           "check_geometry", "check_study_keys", "obstacle_half_extent", "shipped_case",
           "SHIPPED_CASES"]

#: the case files shipped with fempic (also at demos/cases/)
SHIPPED_CASES = ("cylinder", "cylinder_small", "dem_plate")


def shipped_case(name: str) -> Path:
    """The path of a shipped case file inside the installed package: ``"cylinder"`` (the
    paper's case 1), ``"cylinder_small"`` (the reduced case) or ``"dem_plate"`` (the channel
    of the independent DEM data)."""
    if name not in SHIPPED_CASES:
        raise CaseError(f"shipped case {name!r}: allowed {', '.join(SHIPPED_CASES)}")
    return Path(str(resources.files("fempic") / "data" / "cases" / f"{name}.toml"))
