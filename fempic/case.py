"""Case files: TOML -> validated dataclasses, `--set K=V` overrides.

A case file is a TOML document with one table per section (``[geometry]``, ``[stress]``, ...).
Every key has a default: the values of ``demos/cases/cylinder.toml``, the paper's case 1, so
``load_case(None)`` is case 1 and a case file need only list what differs.  Validation happens
at load: an unknown section or key, a value of the wrong type or outside its physical range
raises :class:`CaseError`, whose message names the dotted key, the value and what is allowed::

    particles.eps_cp = 1.2: must be in (0, 1)

Sub-model families (``outlet``, ``drag``, ``stress``, ``packing``, ``damping``, ``walls``,
``projection``) carry ``model`` (the name of the model in the family's registry) plus
coefficients.  The coefficients every model of the family uses are typed fields (``walls.r_n``);
the further ones a particular model reads (``damping.tau_D``, ``walls.mu_w``) are kept in the
section's ``coeffs`` dict and validated against that model's coefficient specs
(:data:`MODEL_COEFFS`, extensible with :func:`register_model`).

``[solver]`` holds PETSc options for each linear solve: sub-tables ``solver.momentum``,
``solver.pressure``, ``solver.correction``, ``solver.packing``, ``solver.filter``, each a flat
table ``option_name = value`` (no leading dash); an empty table means "the code's default".

Geometric feasibility (obstacle inside the channel, orifice narrower than the channel, mesh
sizes below the features) is checked by :func:`fempic.geometry.check_geometry`, which
:func:`load_case` calls, so it too surfaces as a :class:`CaseError`.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib
import json
import math
import re
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "CaseError", "CoeffSpec", "MODEL_COEFFS", "SECTIONS", "SOLVER_BLOCKS",
    "Geometry", "Obstacle", "Outlet", "Mesh", "Particles", "Gas", "Drag", "Stress", "Packing",
    "Damping", "Walls", "Projection", "Time", "Observe", "Output", "Solver", "Case",
    "load_case", "apply_overrides", "parse_override", "case_from_dict", "case_to_dict",
    "case_to_toml", "get_value", "register_model", "default_lines_y",
]


class CaseError(ValueError):
    """A case file or override that cannot be used; the message names key, value and rule."""


# --------------------------------------------------------------------------------------------
# Field specifications
# --------------------------------------------------------------------------------------------

def _spec(default=dataclasses.MISSING, *, unit: str = "", doc: str = "", lo=None, hi=None,
          lo_open: bool = False, hi_open: bool = False, choices: Sequence[str] | None = None,
          default_factory=dataclasses.MISSING):
    """A dataclass field carrying its unit, meaning and allowed range in its metadata."""
    meta = dict(unit=unit, doc=doc, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                choices=tuple(choices) if choices is not None else None)
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def _range_text(lo, hi, lo_open, hi_open) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return "any number"


def _in_range(v: float, lo, hi, lo_open, hi_open) -> bool:
    if isinstance(v, float) and math.isnan(v):
        return False
    if lo is not None and (v <= lo if lo_open else v < lo):
        return False
    if hi is not None and (v >= hi if hi_open else v > hi):
        return False
    return True


def _fmt(v: Any) -> str:
    """A value as it would be written in TOML (for error messages)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + "}"
    return repr(v)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass(frozen=True)
class CoeffSpec:
    """Type, range and default of one model coefficient kept in a section's ``coeffs``.

    ``default`` is filled into ``coeffs`` when the case omits the key; ``required=True``: the
    case must give it; neither: the model supplies its own default.
    """
    kind: str = "float"            # "float" | "int" | "str" | "bool"
    default: Any = None
    required: bool = False
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    doc: str = ""
    choices: tuple | None = None

    def check(self, key: str, value: Any) -> Any:
        """Validate ``value`` for the dotted ``key``; return it converted (int -> float)."""
        if self.kind == "float":
            if not _is_number(value):
                raise CaseError(f"{key} = {_fmt(value)}: must be a number"
                                f"{' (' + self.unit + ')' if self.unit else ''}")
            value = float(value)
        elif self.kind == "int":
            if not isinstance(value, int) or isinstance(value, bool):
                raise CaseError(f"{key} = {_fmt(value)}: must be an integer")
        elif self.kind == "str":
            if not isinstance(value, str):
                raise CaseError(f"{key} = {_fmt(value)}: must be a string")
            if self.choices is not None and value not in self.choices:
                raise CaseError(f"{key} = {_fmt(value)}: must be one of "
                                f"{', '.join(self.choices)}")
        elif self.kind == "bool":
            if not isinstance(value, bool):
                raise CaseError(f"{key} = {_fmt(value)}: must be true or false")
        if self.kind in ("float", "int") and not _in_range(value, self.lo, self.hi,
                                                           self.lo_open, self.hi_open):
            raise CaseError(f"{key} = {_fmt(value)}: must be "
                            f"{_range_text(self.lo, self.hi, self.lo_open, self.hi_open)}")
        return value


#: the coefficients both frictional-stress models read (fempic.frictional)
_FRICTION_ANGLE = CoeffSpec(default=25.0, lo=0.0, hi=90.0, lo_open=True, hi_open=True,
                            unit="degree",
                            doc="angle of internal friction phi_f of the beads (Coulomb yield "
                                "sin(phi_f) tau_p; fempic.frictional)")
_NO_SLIP = CoeffSpec(kind="str", default="obstacle",
                     choices=("obstacle", "walls", "obstacle+walls", "none"),
                     doc="rough boundaries (u = 0 for the frictional solve, or Coulomb "
                         "wall friction with coulomb's mu_wall): "
                         "obstacle | walls | obstacle+walls | none")

_EPS_MIN = CoeffSpec(default=0.0, lo=0.0, hi=1.0, hi_open=True, unit="-",
                     doc="the bed has frictional strength only where the packing's eps_p is at "
                         "least this (OpenFOAM's alphaMinFriction, MFiX's EPS_F_MIN): the "
                         "yield pressure is tau_p where tau_p >= tau_p(eps_min), else 0; 0 = "
                         "everywhere")

#: the packing's sub-filter excess (fempic.stress, "Sub-filter excess"); 0 = off
_EPS_SUB = CoeffSpec(default=0.0, lo=0.0, hi=1.0, hi_open=True, unit="-",
                     doc="the packing also sees the unfiltered deposit's excess above this "
                         "eps_p: eps* = F(eps) + max(0, eps_raw - eps_sub); 0 = off")


#: family section -> model name -> coefficient name -> spec.  The model names are the values
#: ``<section>.model`` accepts; the coefficients are the extra keys that model reads.
MODEL_COEFFS: dict[str, dict[str, dict[str, CoeffSpec]]] = {
    "outlet": {"orifice": {}, "closed": {},
               "distributor": {"aeration": CoeffSpec(default=0.0, unit="m/s",
                                                     doc="gas velocity entering through the "
                                                         "distributor (upward > 0)")}},
    "drag": {"wenyu_ergun": {}, "wenyu": {}, "ergun": {}},
    "stress": {"harris_crighton": {}},
    "packing": {"implicit": {"eps_sub": _EPS_SUB}, "explicit": {"eps_sub": _EPS_SUB}},
    "damping": {
        "none": {},
        "relaxation": {
            "tau_D": CoeffSpec(lo=0.0, lo_open=True, unit="s",
                               doc="collision damping time of the parcel velocity towards the "
                                   "local mean particle velocity (eq 3's (f_D - f)/tau_D); "
                                   "omitted: the model estimates it per parcel"),
        },
    },
    "walls": {
        "restitution": {
            "mu_w": CoeffSpec(default=0.0, lo=0.0, unit="-",
                              doc="Coulomb friction coefficient of the particles against the "
                                  "front/back walls of the quasi-2D channel "
                                  "(side_wall_friction, fempic.friction); 0 = off"),
            "janssen_k": CoeffSpec(default=1.0, lo=0.0, unit="-",
                                   doc="ratio of the wall-normal stress on the front/back walls "
                                       "to tau_p (1: eq 9's stress is isotropic)"),
        },
    },
    "projection": {"filtered": {}, "lumped": {}},
    "frictional": {
        "none": {},
        "schaeffer": {
            "angle_deg": _FRICTION_ANGLE, "no_slip": _NO_SLIP, "eps_min": _EPS_MIN,
            "gamma_0": CoeffSpec(default=0.1, lo=0.0, lo_open=True, unit="1/s",
                                 doc="regularisation strain rate: below yield the bed creeps "
                                     "at strain rates < gamma_0"),
        },
        "coulomb": {
            "angle_deg": _FRICTION_ANGLE, "no_slip": _NO_SLIP, "eps_min": _EPS_MIN,
            "max_it": CoeffSpec(kind="int", default=30, lo=1,
                                doc="augmented-Lagrangian iterations per step, at most"),
            "tol": CoeffSpec(default=1e-3, lo=0.0, hi=1.0, lo_open=True, hi_open=True,
                             doc="relative L2 tolerance of |dev D(u) - gamma| and of the "
                                 "change of gamma"),
            "mu_wall": CoeffSpec(lo=0.0, lo_open=True, unit="-",
                                 doc="Coulomb friction coefficient of the beads on the rough "
                                     "boundaries (frictional.no_slip): they slide where the "
                                     "wall traction reaches mu_wall phi (eq. C3); omitted: "
                                     "they stick (u = 0)"),
        },
    },
}


def register_model(section: str, name: str,
                   coeffs: Mapping[str, CoeffSpec] | None = None) -> None:
    """Add a model name to a family, or coefficients to a model (called by model modules).

    When a case names a model or coefficient not yet registered, :func:`load_case` imports
    the family's module once (``fempic.<section>``; packing: also ``fempic.stress``), which
    may call this, and registers the models of its ``<FAMILY>_MODELS`` dict, whose classes
    may declare coefficients in a ``defaults`` dict.
    """
    if section not in MODEL_COEFFS:
        raise ValueError(f"unknown model family {section!r}; families: {', '.join(MODEL_COEFFS)}")
    MODEL_COEFFS[section].setdefault(name, {}).update(coeffs or {})


_PLUGINS_TRIED: set[str] = set()

#: where each family's models live (imported on demand, see _registry)
_FAMILY_MODULES = {"outlet": ("fempic.outlet",), "drag": ("fempic.drag",),
                   "stress": ("fempic.stress",), "packing": ("fempic.packing", "fempic.stress"),
                   "damping": ("fempic.damping",), "walls": ("fempic.walls",),
                   "projection": ("fempic.projection",), "frictional": ("fempic.frictional",)}


def _discover(section: str, module) -> None:
    """Register the models of a module's ``<FAMILY>_MODELS`` dict (name -> class).

    A class attribute ``defaults`` (coefficient -> default value) declares its coefficients;
    they are accepted in the case file without being filled in (the model supplies its own
    default) and are range-checked by the model when it is built.
    """
    for attr in (f"{section.upper()}_MODELS", f"{section.upper().rstrip('S')}_MODELS"):
        reg = getattr(module, attr, None)
        if not isinstance(reg, Mapping):
            continue
        for name, cls in reg.items():
            if not isinstance(name, str):
                continue
            specs = {}
            defaults = getattr(cls, "defaults", None)
            if isinstance(defaults, Mapping):
                for key, value in defaults.items():
                    kind = ("bool" if isinstance(value, bool) else "str"
                            if isinstance(value, str) else "int"
                            if isinstance(value, int) else "float")
                    specs[key] = CoeffSpec(kind=kind, default=None, required=False,
                                           doc=f"coefficient of {section} model {name} "
                                               f"(model default {value!r})")
            existing = MODEL_COEFFS[section].setdefault(name, {})
            for key, spec in specs.items():
                existing.setdefault(key, spec)


def _registry(section: str, model: str | None = None, coeff: str | None = None):
    """The family's registry, importing its modules once if model/coeff is unknown."""
    reg = MODEL_COEFFS[section]
    missing = (model is not None and model not in reg) or (
        coeff is not None and model in reg and coeff not in reg[model])
    if missing and section not in _PLUGINS_TRIED:
        _PLUGINS_TRIED.add(section)
        for modname in _FAMILY_MODULES.get(section, ()):
            try:
                _discover(section, importlib.import_module(modname))
            except ImportError:
                pass
    return MODEL_COEFFS[section]


# --------------------------------------------------------------------------------------------
# Sections (defaults: demos/cases/cylinder.toml, the paper's case 1)
# --------------------------------------------------------------------------------------------

class _Family:
    """Mixin of sub-model family sections: ``coeffs`` gets the chosen model's defaults."""

    def __post_init__(self):
        specs = MODEL_COEFFS.get(type(self).__name__.lower(), {}).get(self.model, {})
        filled = {k: sp.default for k, sp in specs.items() if sp.default is not None}
        filled.update(self.coeffs)
        object.__setattr__(self, "coeffs", filled)


@dataclass(frozen=True)
class Geometry:
    """The rig: quasi-2D channel with a feed section on top and a discharge section below."""
    dim: int = _spec(2, choices=("2", "3"), doc="2: the x-y plane (depth as a thickness); "
                                                "3: the gap extruded over z")
    width: float = _spec(0.160, unit="m", lo=0, lo_open=True, doc="channel width (x)")
    height: float = _spec(0.400, unit="m", lo=0, lo_open=True, doc="channel height, y = 0..height")
    depth: float = _spec(0.015, unit="m", lo=0, lo_open=True, doc="quasi-2D gap (z)")
    feed_height: float = _spec(0.040, unit="m", lo=0, lo_open=True,
                               doc="silo feed section above the channel")
    outlet_height: float = _spec(0.040, unit="m", lo=0, lo_open=True,
                                 doc="discharge section below y = 0")


@dataclass(frozen=True)
class Obstacle:
    """The obstacle in the channel's centre line; it spans the depth in 3D."""
    shape: str = _spec("cylinder", choices=("cylinder", "plate", "cube", "none"),
                       doc="cylinder | plate | cube | none")
    size: float = _spec(0.020, unit="m", lo=0, lo_open=True,
                        doc="L: cylinder diameter, plate width (across the flow), cube side")
    center_y: float = _spec(0.200, unit="m", doc="height of the obstacle centre")
    thickness: float = _spec(0.004, unit="m", lo=0, lo_open=True,
                             doc="plate thickness along the flow (plate only)")


@dataclass(frozen=True)
class Outlet(_Family):
    """The L-valve's stand-in: a slot orifice in the discharge section's flat bottom."""
    model: str = _spec("orifice", doc="orifice")
    width: float = _spec(0.0113, unit="m", lo=0, lo_open=True,
                         doc="orifice width (the control parameter; m_dot is a result)")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Mesh:
    size: float = _spec(0.00333, unit="m", lo=0, lo_open=True,
                        doc="target element size away from the obstacle")
    size_obstacle: float = _spec(0.0015, unit="m", lo=0, lo_open=True,
                                 doc="element size at the obstacle")


@dataclass(frozen=True)
class Particles:
    diameter: float = _spec(106.7e-6, unit="m", lo=0, lo_open=True, doc="d50")
    density: float = _spec(2474.0, unit="kg/m^3", lo=0, lo_open=True, doc="rho_p")
    eps_cp: float = _spec(0.60, unit="-", lo=0, hi=1, lo_open=True, hi_open=True,
                          doc="close-pack particle volume fraction")
    per_parcel: float = _spec(9007.0, unit="-", lo=0, lo_open=True,
                              doc="real particles per computational parcel")
    eps_init: float = _spec(0.55, unit="-", lo=0, lo_open=True,
                            doc="initial (lattice) fill, 0 < eps_init < eps_cp")
    eps_feed: float = _spec(0.55, unit="-", lo=0, lo_open=True,
                            doc="fraction the silo keeps in the feed section, < eps_cp")
    seed: int = _spec(1, lo=0, doc="random seed (initial jitter, feed positions)")


@dataclass(frozen=True)
class Gas:
    density: float = _spec(1.2, unit="kg/m^3", lo=0, lo_open=True, doc="rho_g")
    viscosity: float = _spec(1.8e-5, unit="Pa s", lo=0, lo_open=True, doc="mu_g")


@dataclass(frozen=True)
class Drag(_Family):
    """Interphase drag (eqs 5-8)."""
    model: str = _spec("wenyu_ergun", doc="wenyu_ergun | wenyu | ergun")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Stress(_Family):
    """Harris-Crighton particle normal stress (eq 9)."""
    model: str = _spec("harris_crighton", doc="harris_crighton")
    p_s: float = _spec(100.0, unit="Pa", lo=0, lo_open=True, doc="stress scale")
    beta: float = _spec(3.0, unit="-", lo=0, doc="exponent on eps_p")
    zeta: float = _spec(1.0e-7, unit="-", lo=0, lo_open=True, doc="regularisation near packing")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Packing(_Family):
    model: str = _spec("implicit", doc="implicit | explicit")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Damping(_Family):
    """Collision damping (eq 3's right-hand side)."""
    model: str = _spec("relaxation",
                       doc="none | relaxation (eq 3; tau_D estimated unless damping.tau_D)")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Walls(_Family):
    model: str = _spec("restitution", doc="restitution")
    r_n: float = _spec(0.90, unit="-", lo=0, hi=1, doc="normal-to-wall momentum retention")
    r_t: float = _spec(0.99, unit="-", lo=0, hi=1, doc="tangent-to-wall momentum retention")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Projection(_Family):
    model: str = _spec("filtered", doc="filtered | lumped")
    length: float = _spec(0.005, unit="m", lo=0, lo_open=True, doc="filter length")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Frictional(_Family):
    """Frictional (Coulomb) shear stress of the dense bed: a model extension (not in the
    paper's eqs 1-9; fempic.frictional)."""
    model: str = _spec("none", doc="none | schaeffer (eq S1: mu_f = sin(phi_f) tau_p / "
                                   "sqrt(4 I_2D + gamma_0^2)) | coulomb (the rate-independent "
                                   "limit, eq C1)")
    coeffs: dict = _spec(default_factory=dict, doc="further coefficients of the model")


@dataclass(frozen=True)
class Time:
    dt: float = _spec(5.0e-4, unit="s", lo=0, lo_open=True, doc="time step, < end")
    end: float = _spec(6.0, unit="s", lo=0, lo_open=True, doc="simulated time")
    sample_window: float = _spec(1.0, unit="s", lo=0, lo_open=True,
                                 doc="final window averaged for the observables (the whole run "
                                     "when longer than end)")


@dataclass(frozen=True)
class Observe:
    lines_y: tuple = _spec((0.200, 0.220, 0.180, 0.350), unit="m",
                           doc="heights of the lateral profile lines, 0 <= y <= height "
                               "(default: obstacle mid-height, +-L, and one far above)")
    bin_width: float = _spec(0.005, unit="m", lo=0, lo_open=True,
                             doc="lateral bin (a PIV interrogation window), <= width")
    sample_interval: float = _spec(0.001, unit="s", lo=0, lo_open=True,
                                   doc="time between camera frames sampled for the profiles "
                                       "(the rig's camera: 1000 fps)")
    field_cell: float = _spec(0.0, unit="m", lo=0,
                              doc="cell of the time-averaged field the zones are measured on "
                                  "(the rig's PIV: 8 px windows, about 1 mm), <= width; 0: "
                                  "max(bin_width, mesh.size)")


@dataclass(frozen=True)
class Output:
    every: float = _spec(0.1, unit="s", lo=0, lo_open=True, doc="time between field snapshots")


SOLVER_BLOCKS = ("momentum", "pressure", "correction", "packing", "filter", "frictional")


@dataclass(frozen=True)
class Solver:
    """PETSc options per linear solve: option name (no dash) -> value; empty = code default."""
    momentum: dict = _spec(default_factory=dict, doc="tentative-velocity solve")
    pressure: dict = _spec(default_factory=dict, doc="pressure-correction solve")
    correction: dict = _spec(default_factory=dict, doc="velocity-correction solve")
    packing: dict = _spec(default_factory=dict, doc="implicit packing solve")
    filter: dict = _spec(default_factory=dict, doc="projection (Helmholtz filter) solve")
    frictional: dict = _spec(default_factory=dict, doc="frictional-stress solve")


@dataclass(frozen=True)
class Case:
    """A whole validated case: one attribute per section."""
    geometry: Geometry = field(default_factory=Geometry)
    obstacle: Obstacle = field(default_factory=Obstacle)
    outlet: Outlet = field(default_factory=Outlet)
    mesh: Mesh = field(default_factory=Mesh)
    particles: Particles = field(default_factory=Particles)
    gas: Gas = field(default_factory=Gas)
    drag: Drag = field(default_factory=Drag)
    stress: Stress = field(default_factory=Stress)
    packing: Packing = field(default_factory=Packing)
    damping: Damping = field(default_factory=Damping)
    walls: Walls = field(default_factory=Walls)
    projection: Projection = field(default_factory=Projection)
    frictional: Frictional = field(default_factory=Frictional)
    time: Time = field(default_factory=Time)
    observe: Observe = field(default_factory=Observe)
    output: Output = field(default_factory=Output)
    solver: Solver = field(default_factory=Solver)


#: section name -> dataclass
SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(Case)}
_FAMILIES = tuple(MODEL_COEFFS)


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


# --------------------------------------------------------------------------------------------
# Validation of one section
# --------------------------------------------------------------------------------------------

_OPTION_RE = re.compile(r"^[A-Za-z0-9_]+$")


def _check_field(key: str, value: Any, ftype: Any, meta: Mapping) -> Any:
    unit = f" ({meta['unit']})" if meta.get("unit") and meta["unit"] != "-" else ""
    choices = meta.get("choices")
    if ftype is float:
        if not _is_number(value):
            raise CaseError(f"{key} = {_fmt(value)}: must be a number{unit}")
        value = float(value)
    elif ftype is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise CaseError(f"{key} = {_fmt(value)}: must be an integer"
                            + (f" ({' or '.join(choices)})" if choices else ""))
        if choices and str(value) not in choices:
            raise CaseError(f"{key} = {_fmt(value)}: must be one of {', '.join(choices)}")
    elif ftype is str:
        if not isinstance(value, str):
            raise CaseError(f"{key} = {_fmt(value)}: must be a string"
                            + (f" (one of {', '.join(choices)})" if choices else ""))
        if choices and value not in choices:
            raise CaseError(f"{key} = {_fmt(value)}: must be one of {', '.join(choices)}")
    elif ftype is tuple:
        if _is_number(value):
            value = [value]
        if not isinstance(value, (list, tuple)) or not value or not all(map(_is_number, value)):
            raise CaseError(f"{key} = {_fmt(value)}: must be a non-empty list of numbers{unit}")
        value = tuple(float(v) for v in value)
        for v in value:
            if math.isnan(v) or math.isinf(v):
                raise CaseError(f"{key} = {_fmt(value)}: every entry must be finite")
    else:  # pragma: no cover - a programming error in the dataclasses above
        raise TypeError(ftype)
    if ftype in (float, int):
        lo, hi = meta.get("lo"), meta.get("hi")
        if not _in_range(value, lo, hi, meta.get("lo_open"), meta.get("hi_open")) or (
                ftype is float and math.isinf(value)):
            rng = _range_text(lo, hi, meta.get("lo_open"), meta.get("hi_open"))
            if rng == "any number":
                rng = "finite"
            raise CaseError(f"{key} = {_fmt(value)}: must be {rng}{unit}")
    return value


def _unknown_key(section: str, key: str, value: Any, allowed: Sequence[str]) -> CaseError:
    near = difflib.get_close_matches(key, allowed, n=1)
    hint = f"; did you mean {section}.{near[0]}?" if near else ""
    return CaseError(f"{section}.{key} = {_fmt(value)}: unknown key; [{section}] has "
                     f"{', '.join(allowed)}{hint}")


def _build_solver(raw: Mapping) -> Solver:
    out = {}
    for block, table in raw.items():
        if block not in SOLVER_BLOCKS:
            raise _unknown_key("solver", block, table, SOLVER_BLOCKS)
        if not isinstance(table, Mapping):
            raise CaseError(f"solver.{block} = {_fmt(table)}: must be a table of PETSc options "
                            f"(option_name = value)")
        opts = {}
        for name, v in table.items():
            key = f"solver.{block}.{name}"
            name = name.lstrip("-")
            if not _OPTION_RE.match(name):
                raise CaseError(f"{key} = {_fmt(v)}: not a PETSc option name "
                                "(letters, digits, underscores)")
            if isinstance(v, (Mapping, list, tuple)) or v is None:
                raise CaseError(f"{key} = {_fmt(v)}: must be a string, number or boolean")
            opts[name] = v
        out[block] = opts
    return Solver(**out)


def _build_section(name: str, raw: Mapping) -> Any:
    """Construct one section's dataclass from its raw table, checking keys and types."""
    cls = SECTIONS[name]
    if name == "solver":
        return _build_solver(raw)
    flds, types = _fields(cls), _types(cls)
    plain = [k for k in flds if k != "coeffs"]
    kwargs, extra = {}, {}
    for key, value in raw.items():
        if key in flds and key != "coeffs":
            kwargs[key] = _check_field(f"{name}.{key}", value, types[key], flds[key].metadata)
        elif "coeffs" in flds and not isinstance(value, Mapping):
            extra[key] = value
        else:
            raise _unknown_key(name, key, value, plain)
    if "coeffs" in flds:
        model = kwargs.get("model", flds["model"].default)
        reg = _registry(name, model)
        if model not in reg:
            raise CaseError(f"{name}.model = {_fmt(model)}: must be one of {', '.join(reg)}")
        specs = reg[model]
        coeffs = {}
        for key, value in extra.items():
            if key not in specs:
                specs = _registry(name, model, key)[model]
            if key not in specs:
                allowed = plain + list(specs)
                near = difflib.get_close_matches(key, allowed, n=1)
                owners = [m for m, sp in MODEL_COEFFS[name].items() if key in sp]
                hint = (f"; did you mean {name}.{near[0]}?" if near else "") + (
                    f"; {key} is a coefficient of {name}.model = "
                    f"{' | '.join(owners)}" if owners else "")
                raise CaseError(
                    f"{name}.{key} = {_fmt(value)}: unknown key for {name}.model = "
                    f"{_fmt(model)}; allowed: {', '.join(allowed)}{hint}")
            coeffs[key] = specs[key].check(f"{name}.{key}", value)
        for key, spec in specs.items():
            if key not in coeffs:
                if spec.required:
                    raise CaseError(f"{name}.{key} is required by {name}.model = {_fmt(model)}"
                                    f" ({spec.doc}; {spec.unit}, {_range_text(spec.lo, spec.hi, spec.lo_open, spec.hi_open)})")
                if spec.default is not None:
                    coeffs[key] = spec.default
        kwargs["coeffs"] = coeffs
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


def _cross_checks(case: Case) -> None:
    p, t, g, o = case.particles, case.time, case.geometry, case.observe
    if not p.eps_init < p.eps_cp:
        raise CaseError(f"particles.eps_init = {_fmt(p.eps_init)}: must be in (0, eps_cp) = "
                        f"(0, {p.eps_cp:g})")
    if not p.eps_feed < p.eps_cp:
        raise CaseError(f"particles.eps_feed = {_fmt(p.eps_feed)}: must be in (0, eps_cp) = "
                        f"(0, {p.eps_cp:g})")
    if not t.dt < t.end:
        raise CaseError(f"time.dt = {_fmt(t.dt)}: must be smaller than time.end = {t.end:g} s")
    bad = [y for y in o.lines_y if not 0.0 <= y <= g.height]
    if bad:
        raise CaseError(f"observe.lines_y = {_fmt(list(o.lines_y))}: every line must lie in the "
                        f"channel, 0 <= y <= geometry.height = {g.height:g} m "
                        f"(outside: {_fmt(bad)})")
    mu_w = case.walls.coeffs.get("mu_w", 0.0)
    if mu_w and g.dim != 2:
        raise CaseError(f"walls.mu_w = {_fmt(mu_w)} with geometry.dim = {g.dim}: side-wall "
                        "friction models the front/back walls of the quasi-2D gap; allowed: "
                        "walls.mu_w = 0 in 3D (the walls are in the mesh)")
    if not o.bin_width <= g.width:
        raise CaseError(f"observe.bin_width = {_fmt(o.bin_width)}: must be <= geometry.width = "
                        f"{g.width:g} m")
    if not o.field_cell <= g.width:
        raise CaseError(f"observe.field_cell = {_fmt(o.field_cell)}: must be <= geometry.width "
                        f"= {g.width:g} m (0: max(bin_width, mesh.size))")


def case_from_dict(data: Mapping[str, Any], check_geometry: bool = True) -> Case:
    """Build and validate a Case from nested TOML-like data; missing keys take defaults."""
    if not isinstance(data, Mapping):
        raise CaseError(f"a case must be a table of sections, got {_fmt(data)}")
    sections = {}
    for name, table in data.items():
        if name not in SECTIONS:
            near = difflib.get_close_matches(name, SECTIONS, n=1)
            raise CaseError(f"[{name}] = {_fmt(table)}: unknown section; sections are "
                            f"{', '.join(SECTIONS)}"
                            + (f"; did you mean [{near[0]}]?" if near else ""))
        if not isinstance(table, Mapping):
            raise CaseError(f"{name} = {_fmt(table)}: must be a table ([{name}]) of keys")
        sections[name] = _build_section(name, table)
    for name in SECTIONS:
        if name not in sections:
            sections[name] = _build_section(name, {})
    if "lines_y" not in data.get("observe", {}):
        sections["observe"] = dataclasses.replace(
            sections["observe"],
            lines_y=default_lines_y(sections["obstacle"], sections["geometry"]))
    case = Case(**sections)
    _cross_checks(case)
    if check_geometry:
        from fempic.geometry import check_geometry as _check
        _check(case)
    return case


# --------------------------------------------------------------------------------------------
# Overrides
# --------------------------------------------------------------------------------------------

def parse_override(text: str) -> tuple[str, Any]:
    """``"stress.p_s=8"`` -> ``("stress.p_s", 8)``.  V is a TOML value; a bare word that is not
    valid TOML is a string (``obstacle.shape=plate`` -> ``"plate"``)."""
    if "=" not in text:
        raise CaseError(f"--set {text!r}: expected KEY=VALUE, e.g. stress.p_s=8")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise CaseError(f"--set {text!r}: missing key before '='")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def _set_dotted(data: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    if any(not p for p in parts):
        raise CaseError(f"{key} = {_fmt(value)}: malformed key (expected section.key)")
    section = parts[0]
    if section not in SECTIONS:
        near = difflib.get_close_matches(section, SECTIONS, n=1)
        raise CaseError(f"{key} = {_fmt(value)}: unknown section [{section}]; sections are "
                        f"{', '.join(SECTIONS)}" + (f"; did you mean {near[0]}?" if near else ""))
    if section == "solver":
        if len(parts) == 2:
            if not isinstance(value, Mapping):
                raise CaseError(f"{key} = {_fmt(value)}: must be a table of PETSc options; set "
                                f"one option with {key}.option_name=value")
            data.setdefault("solver", {})[parts[1]] = dict(value)
            return
        if len(parts) != 3:
            raise CaseError(f"{key} = {_fmt(value)}: expected solver.<block>.<option>")
        data.setdefault("solver", {}).setdefault(parts[1], {})[parts[2]] = value
        return
    if len(parts) != 2:
        raise CaseError(f"{key} = {_fmt(value)}: expected section.key (two parts)")
    data.setdefault(section, {})[parts[1]] = value


def _overrides_items(overrides) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return list(overrides.items())
    if isinstance(overrides, str):
        overrides = [overrides]
    return [parse_override(o) if isinstance(o, str) else tuple(o) for o in overrides]


def _apply_to_dict(data: dict, overrides) -> dict:
    for key, value in _overrides_items(overrides):
        _set_dotted(data, key, value)
    return data


def apply_overrides(case: Case, overrides: Sequence[str] | Mapping[str, Any]) -> Case:
    """A new validated Case with ``overrides`` applied.

    ``overrides``: ``"section.key=VALUE"`` strings (as ``--set``), or a mapping
    ``{"stress.p_s": 8.0, ...}`` of dotted keys to Python values.
    """
    data = case_to_dict(case)
    return case_from_dict(_apply_to_dict(data, overrides))


def load_case(path: str | Path | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()
              ) -> Case:
    """Read a TOML case file (None: the paper's case 1), apply overrides, validate."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise CaseError(f"case file {str(p)!r} not found") from None
        except OSError as e:
            raise CaseError(f"case file {str(p)!r} cannot be read: {e}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise CaseError(f"case file {str(p)!r} is not valid TOML: {e}") from None
    return case_from_dict(_apply_to_dict(data, overrides))


# --------------------------------------------------------------------------------------------
# Back to TOML
# --------------------------------------------------------------------------------------------

def case_to_dict(case: Case) -> dict[str, dict[str, Any]]:
    """Nested plain data (str, int, float, list, dict) that load back to an equal Case."""
    out: dict[str, dict[str, Any]] = {}
    for name in SECTIONS:
        sec = getattr(case, name)
        table: dict[str, Any] = {}
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            if f.name == "coeffs":
                table.update(v)
            elif isinstance(v, tuple):
                table[f.name] = list(v)
            elif isinstance(v, dict):
                table[f.name] = dict(v)
            else:
                table[f.name] = v
        out[name] = table
    return out


def get_value(case: Case, key: str) -> Any:
    """The value at a dotted key (``"stress.p_s"``, ``"damping.tau_D"``)."""
    data = case_to_dict(case)
    cur: Any = data
    for part in key.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            raise CaseError(f"{key}: no such key in the case")
        cur = cur[part]
    return cur


_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as a TOML value")


def case_to_toml(case: Case) -> str:
    """The case as a TOML document (every key explicit) that :func:`load_case` reads back."""
    lines = ["# fempic case (every key explicit; written by fempic.case.case_to_toml)"]
    for name, table in case_to_dict(case).items():
        subtables = {k: v for k, v in table.items() if isinstance(v, dict)}
        lines.append(f"\n[{name}]")
        for k, v in table.items():
            if not isinstance(v, dict):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, sub in subtables.items():
            lines.append(f"\n[{name}.{_toml_key(k)}]")
            for kk, vv in sub.items():
                lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"
