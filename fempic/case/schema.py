"""What a case is: one section per part of the rig and per sub-model family.

Every key has a default: the values of ``demos/cases/cylinder.toml``, the paper's case 1, so
``Case()`` is case 1 and a case file need only list what differs.

Plain sections (geometry, obstacle, mesh, particles, gas, time, observe, output) are frozen
dataclasses whose fields carry their :class:`~fempic.registry.Coefficient` (unit, range,
meaning) in the field metadata.  A sub-model family's section (outlet, drag, stress, packing,
damping, walls, projection, frictional) is a :class:`ModelSection`: the model's name and the
value of every coefficient that model declares (fempic.registry; the model classes declare
them).  ``[solver]`` holds PETSc options per linear solve.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from fempic.registry import Coefficient, family

__all__ = ["Geometry", "Obstacle", "Mesh", "Particles", "Gas", "Time", "Observe", "Output",
           "Solver", "ModelSection", "Case", "SECTIONS", "PLAIN_SECTIONS", "MODEL_SECTIONS",
           "SOLVER_BLOCKS", "spec_of", "model_section"]


def _spec(default, unit: str = "-", doc: str = "", kind: str = "float", **rule):
    """A dataclass field carrying its Coefficient (unit, meaning, allowed range) in metadata."""
    return field(default=default, metadata={"spec": Coefficient(
        "", default, unit=unit, doc=doc, kind=kind, **rule)})


def _positive(default, unit: str, doc: str):
    """A field that must be > 0 (a length, a time, a density)."""
    return _spec(default, unit, doc, lo=0, lo_open=True)


def spec_of(f: dataclasses.Field) -> Coefficient:
    """The Coefficient declared for a plain section's field."""
    return f.metadata["spec"]


@dataclass(frozen=True)
class Geometry:
    """The rig: quasi-2D channel with a feed section on top and a discharge section below."""
    dim: int = _spec(2, kind="int", choices=(2, 3),
                     doc="2: the x-y plane (depth as a thickness); 3: the gap extruded over z")
    width: float = _positive(0.160, "m", "channel width (x)")
    height: float = _positive(0.400, "m", "channel height, y = 0..height")
    depth: float = _positive(0.015, "m", "quasi-2D gap (z)")
    feed_height: float = _positive(0.040, "m", "silo feed section above the channel")
    outlet_height: float = _positive(0.040, "m", "discharge section below y = 0")


@dataclass(frozen=True)
class Obstacle:
    """The obstacle in the channel's centre line; it spans the depth in 3D."""
    shape: str = _spec("cylinder", kind="str", choices=("cylinder", "plate", "cube", "none"),
                       doc="cylinder | plate | cube | none")
    size: float = _positive(0.020, "m", "L: cylinder diameter, plate width (across the flow), "
                                        "cube side")
    center_y: float = _spec(0.200, "m", "height of the obstacle centre")
    thickness: float = _positive(0.004, "m", "plate thickness along the flow (plate only)")


@dataclass(frozen=True)
class Mesh:
    """The mesh: gmsh's element sizes, or a mesh file made once (the sizes are still read by
    what else uses them: the feed's columns, the field cell's default)."""
    size: float = _positive(0.00333, "m", "target element size away from the obstacle")
    size_obstacle: float = _positive(0.0015, "m", "element size at the obstacle")
    size_orifice: float = _spec(0.0, "m", "element size at the orifice's two edges (graded "
                                          "to mesh.size); 0: no refinement there", lo=0)
    file: str = _spec("", kind="str",
                      doc="a gmsh .msh file of this case's geometry (fempic mesh CASE -o "
                          "FILE.msh) whose cells are used instead of meshing at the run's "
                          "start; relative to the case file's folder (--set, --mesh: to the "
                          "current directory); empty: gmsh meshes the geometry")


@dataclass(frozen=True)
class Particles:
    diameter: float = _positive(106.7e-6, "m", "d50")
    density: float = _positive(2474.0, "kg/m^3", "rho_p")
    eps_cp: float = _spec(0.60, "-", "close-pack particle volume fraction", lo=0, hi=1,
                          lo_open=True, hi_open=True)
    per_parcel: float = _positive(9007.0, "-", "real particles per computational parcel")
    eps_init: float = _positive(0.55, "-", "initial (lattice) fill, 0 < eps_init < eps_cp")
    eps_feed: float = _positive(0.55, "-", "fraction the silo keeps in the feed section, "
                                           "< eps_cp")
    seed: int = _spec(1, kind="int", lo=0, doc="random seed (initial jitter, feed positions)")


@dataclass(frozen=True)
class Gas:
    density: float = _positive(1.2, "kg/m^3", "rho_g")
    viscosity: float = _positive(1.8e-5, "Pa s", "mu_g")


@dataclass(frozen=True)
class Time:
    dt: float = _positive(5.0e-4, "s", "time step, < end")
    end: float = _positive(6.0, "s", "simulated time")
    sample_window: float = _positive(1.0, "s", "final window averaged for the observables "
                                               "(the whole run when longer than end)")
    sample_from: str = _spec("quasi_steady", kind="str", choices=("quasi_steady", "window"),
                             doc="where the averaging starts: quasi_steady (at the detected "
                                 "quasi-steady time, at most sample_window before the end), "
                                 "window (always sample_window before the end: every run of "
                                 "a study then averages over the same time)")


@dataclass(frozen=True)
class Observe:
    lines_y: tuple = _spec((0.200, 0.220, 0.180, 0.350), "m",
                           "heights of the lateral profile lines, 0 <= y <= height (default: "
                           "obstacle mid-height, +-L, and one far above)", kind="floats")
    bin_width: float = _positive(0.005, "m", "lateral bin (a PIV interrogation window), "
                                             "<= width")
    sample_interval: float = _positive(0.001, "s", "time between camera frames sampled for "
                                                   "the profiles (the rig's camera: 1000 fps)")
    field_cell: float = _spec(0.0, "m", "cell of the time-averaged field the zones are "
                                        "measured on (the rig's PIV: 8 px windows, about 1 mm),"
                                        " <= width; 0: max(bin_width, mesh.size)", lo=0)


@dataclass(frozen=True)
class Output:
    every: float = _positive(0.1, "s", "time between field snapshots")
    checkpoint_every: float = _spec(0.0, "s", "simulated time between checkpoints (the whole "
                                              "state, to continue with --restart; also at the "
                                              "end and on SIGTERM/SIGINT); 0: none", lo=0)


SOLVER_BLOCKS = ("momentum", "pressure", "correction", "packing", "filter", "frictional")


@dataclass(frozen=True)
class Solver:
    """PETSc options per linear solve: option name (no dash) -> value; empty = code default."""
    momentum: dict = field(default_factory=dict, metadata={"doc": "tentative-velocity solve"})
    pressure: dict = field(default_factory=dict, metadata={"doc": "pressure-correction solve"})
    correction: dict = field(default_factory=dict,
                             metadata={"doc": "velocity-correction solve"})
    packing: dict = field(default_factory=dict, metadata={"doc": "implicit packing solve"})
    filter: dict = field(default_factory=dict,
                         metadata={"doc": "projection (Helmholtz filter) solve"})
    frictional: dict = field(default_factory=dict,
                             metadata={"doc": "frictional-stress solve"})


@dataclass(frozen=True)
class ModelSection:
    """A sub-model family's section: the chosen model and the value of every coefficient it
    declares (defaults filled in; optional coefficients that were omitted are absent).

    ``section.p_s`` reads a coefficient (None for a declared one that was omitted)."""
    family: str
    model: str
    coeffs: dict = field(default_factory=dict)

    def __getattr__(self, key: str) -> Any:
        if key.startswith("_") or key in ("family", "model", "coeffs"):
            raise AttributeError(key)
        coeffs = self.__dict__.get("coeffs", {})
        if key in coeffs:
            return coeffs[key]
        if key in family(self.family).coefficients(self.model):
            return None
        raise AttributeError(f"{self.family}.{key}: not a coefficient of {self.family}.model "
                             f"= {self.model!r}")


def model_section(name: str, table: Any = None) -> ModelSection:
    """The validated section of family ``name`` from a case file's table (None: defaults)."""
    model, coeffs = family(name).resolve({} if table is None else table)
    return ModelSection(name, model, coeffs)


def _model_field(name: str):
    return field(default_factory=lambda: model_section(name))


@dataclass(frozen=True)
class Case:
    """A whole validated case: one attribute per section."""
    geometry: Geometry = field(default_factory=Geometry)
    obstacle: Obstacle = field(default_factory=Obstacle)
    outlet: ModelSection = _model_field("outlet")
    mesh: Mesh = field(default_factory=Mesh)
    particles: Particles = field(default_factory=Particles)
    gas: Gas = field(default_factory=Gas)
    drag: ModelSection = _model_field("drag")
    stress: ModelSection = _model_field("stress")
    packing: ModelSection = _model_field("packing")
    damping: ModelSection = _model_field("damping")
    walls: ModelSection = _model_field("walls")
    projection: ModelSection = _model_field("projection")
    frictional: ModelSection = _model_field("frictional")
    time: Time = field(default_factory=Time)
    observe: Observe = field(default_factory=Observe)
    output: Output = field(default_factory=Output)
    solver: Solver = field(default_factory=Solver)


_SECTION_TYPES = {"geometry": Geometry, "obstacle": Obstacle, "mesh": Mesh,
                  "particles": Particles, "gas": Gas, "time": Time, "observe": Observe,
                  "output": Output}
#: section names in case-file order
SECTIONS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Case))
#: plain section name -> its dataclass
PLAIN_SECTIONS: dict[str, type] = {n: _SECTION_TYPES[n] for n in SECTIONS if n in _SECTION_TYPES}
#: the sub-model family sections
MODEL_SECTIONS: tuple[str, ...] = tuple(n for n in SECTIONS
                                        if n not in _SECTION_TYPES and n != "solver")
