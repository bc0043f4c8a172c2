"""Run-time selection of sub-models by name, as OpenFOAM's selection tables do.

A *family* (drag, stress, packing, damping, walls, outlet, projection, frictional) is one
:class:`Family`: a table name -> model class.  A model is a class derived from :class:`Model`
that

- registers under its name with the family's decorator, ``@DRAG.register("wenyu")``;
- declares its coefficients beside it, ``coefficients = (Coefficient("exponent", 2.65, ...),)``
  (unit, default, allowed range, meaning), inherited along the class hierarchy, so a family's
  base class declares what every model of the family reads;
- gives its equation in its docstring;
- is built by the family's one factory, ``FAMILY.create(spec, **context)``: ``spec`` is the
  case file's section (``case.drag``), a name, or a mapping ``{"model": name, coeff: value}``;
  ``context`` is what the family's models need from the running simulation (the same names for
  every model of a family, listed in ``Family.context``).  The model's ``__init__`` receives
  every coefficient and the context as keyword arguments.

The case file's validation reads the coefficients from here (:meth:`Family.resolve`), so a
model's coefficients are declared once.  An unknown model or coefficient is a
:class:`~fempic.errors.CaseError` naming the key, the value and what is allowed.

Where each family's models live is :data:`FAMILY_MODULES`; adding a model is a module with the
class plus, if it is a new module, its name in that table.
"""
from __future__ import annotations

import difflib
import importlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from fempic.errors import CaseError

__all__ = ["Coefficient", "Model", "Family", "FAMILY_MODULES", "family", "families",
           "format_value", "range_text"]


# ----------------------------------------------------------------------------------------------
# Values
# ----------------------------------------------------------------------------------------------

def format_value(v: Any) -> str:
    """A value as it would be written in TOML (for error messages)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{k} = {format_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


def range_text(lo, hi, lo_open=False, hi_open=False) -> str:
    """"in (0, 1)", "> 0", "<= 5", or "any number"."""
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


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass(frozen=True)
class Coefficient:
    """One coefficient of a model (or key of a case section): its type, default, unit, range.

    kind: "float" | "int" | "str" | "bool" | "floats" (a non-empty list of finite numbers).
    default None: optional; when omitted the key is absent and the model says in ``doc`` what
    that means (e.g. damping.tau_D omitted: estimated per parcel).  choices: the allowed
    strings (str) or values (int).
    """
    name: str
    default: Any = None
    unit: str = "-"
    doc: str = ""
    kind: str = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple | None = None

    def check(self, key: str, value: Any) -> Any:
        """``value`` for the dotted ``key``, converted (int -> float, list -> tuple), or a
        CaseError naming the key, the value and what is allowed."""
        unit = f" ({self.unit})" if self.unit and self.unit != "-" else ""
        choices = self.choices
        if self.kind == "float":
            if not _is_number(value):
                raise CaseError(f"{key} = {format_value(value)}: must be a number{unit}")
            value = float(value)
        elif self.kind in ("int", "str"):
            is_str = self.kind == "str"
            ok = isinstance(value, str) if is_str else (isinstance(value, int)
                                                        and not isinstance(value, bool))
            names = [str(c) for c in choices or ()]
            if not ok:
                hint = (f" (one of {', '.join(names)})" if is_str else
                        f" ({' or '.join(names)})") if names else ""
                raise CaseError(f"{key} = {format_value(value)}: must be "
                                f"{'a string' if is_str else 'an integer'}{hint}")
            if choices and value not in choices:
                raise CaseError(f"{key} = {format_value(value)}: must be one of "
                                f"{', '.join(names)}")
        elif self.kind == "bool":
            if not isinstance(value, bool):
                raise CaseError(f"{key} = {format_value(value)}: must be true or false")
        elif self.kind == "floats":
            if _is_number(value):
                value = [value]
            if not isinstance(value, (list, tuple)) or not value or not all(map(_is_number,
                                                                                 value)):
                raise CaseError(f"{key} = {format_value(value)}: must be a non-empty list of "
                                f"numbers{unit}")
            value = tuple(float(v) for v in value)
            if not all(math.isfinite(v) for v in value):
                raise CaseError(f"{key} = {format_value(value)}: every entry must be finite")
        else:  # pragma: no cover - a programming error in a declaration
            raise TypeError(f"Coefficient {self.name}: unknown kind {self.kind!r}")
        if self.kind in ("float", "int"):
            bad = not _in_range(value, self.lo, self.hi, self.lo_open, self.hi_open) or (
                self.kind == "float" and math.isinf(value))
            if bad:
                rng = range_text(self.lo, self.hi, self.lo_open, self.hi_open)
                raise CaseError(f"{key} = {format_value(value)}: must be "
                                f"{'finite' if rng == 'any number' else rng}{unit}")
        return value

    def describe(self) -> str:
        """Unit, default and range in one line (for docs and error messages)."""
        default = "omitted" if self.default is None else format_value(self.default)
        if self.kind in ("float", "int"):
            rng = range_text(self.lo, self.hi, self.lo_open, self.hi_open)
        elif self.choices:
            rng = " | ".join(map(str, self.choices))
        else:
            rng = self.kind
        return f"{self.unit}; default {default}; {rng}"


# ----------------------------------------------------------------------------------------------
# Models and families
# ----------------------------------------------------------------------------------------------

class Model:
    """Base of every sub-model.  ``name`` is set by the family's ``register``; ``coefficients``
    are declared by the class (and its bases); the docstring gives the equation."""

    name: ClassVar[str] = ""
    family: ClassVar["Family | None"] = None
    coefficients: ClassVar[tuple[Coefficient, ...]] = ()

    @classmethod
    def check_together(cls, coeffs: Mapping[str, Any]) -> None:
        """A CaseError if the coefficients (each already in its range) do not go together,
        e.g. a lower bound above an upper one; the default: any combination is allowed."""

    @classmethod
    def all_coefficients(cls) -> dict[str, Coefficient]:
        """Every coefficient the model reads, its bases' first (name -> Coefficient)."""
        out: dict[str, Coefficient] = {}
        for klass in reversed(cls.__mro__):
            for c in klass.__dict__.get("coefficients", ()):
                out[c.name] = c
        return out


class Family:
    """A selection table name -> model class, with the family's one factory.

    name: the case section (``"drag"``); context: the names every model of the family is given
    by the simulation besides its coefficients; default: the model when the case names none.
    """

    def __init__(self, name: str, doc: str, default: str, context: Sequence[str] = ()):
        self.name, self.doc, self.default = name, doc, default
        self.context = tuple(context)
        self.models: dict[str, type[Model]] = {}

    def __repr__(self):
        return f"Family({self.name!r}: {', '.join(self.models)})"

    def register(self, name: str):
        """Class decorator: put the model class into the table under ``name``."""
        def deco(cls):
            if name in self.models and self.models[name] is not cls:
                raise ValueError(f"{self.name}.model = {name!r} is registered twice "
                                 f"({self.models[name].__qualname__}, {cls.__qualname__})")
            cls.name = name
            cls.family = self
            self.models[name] = cls
            return cls
        return deco

    def names(self) -> list[str]:
        """The models' names, in alphabetical order."""
        return sorted(self.models)

    def get(self, name: Any) -> type[Model]:
        """The model class called ``name``, or a CaseError listing the models there are."""
        if not isinstance(name, str) or name not in self.models:
            raise CaseError(f"{self.name}.model = {format_value(name)}: must be one of "
                            f"{', '.join(self.names())}")
        return self.models[name]

    def coefficients(self, name: str) -> dict[str, Coefficient]:
        return self.get(name).all_coefficients()

    def resolve(self, spec: Any, overrides: Mapping[str, Any] | None = None
                ) -> tuple[str, dict[str, Any]]:
        """(model name, every coefficient value) of a spec: each value checked, defaults
        filled in, omitted optional coefficients left out; an unknown key is a CaseError.

        spec: a model name, a mapping ``{"model": name, coeff: value, ...}`` (a case file's
        table), or a resolved section (``.model`` and ``.coeffs``); ``overrides`` win.
        """
        if isinstance(spec, Mapping):
            table = dict(spec)
            name = table.pop("model", self.default)
        elif isinstance(spec, str):
            name, table = spec, {}
        elif hasattr(spec, "model") and hasattr(spec, "coeffs"):
            name, table = spec.model, dict(spec.coeffs)
        else:
            raise CaseError(f"{self.name} = {format_value(spec)}: expected a model name or a "
                            f"table with {self.name}.model")
        table.update(overrides or {})
        specs = self.coefficients(name)
        out = {}
        for key, value in table.items():
            if key not in specs:
                raise self._unknown(name, key, value, specs)
            out[key] = specs[key].check(f"{self.name}.{key}", value)
        for key, c in specs.items():
            if key not in out and c.default is not None:
                out[key] = c.default
        self.get(name).check_together(out)
        return name, {k: out[k] for k in specs if k in out}

    def _unknown(self, name, key, value, specs) -> CaseError:
        allowed = list(specs)
        near = difflib.get_close_matches(key, allowed, n=1)
        owners = [m for m, cls in self.models.items() if key in cls.all_coefficients()]
        hint = (f"; did you mean {self.name}.{near[0]}?" if near else "") + (
            f"; {key} is a coefficient of {self.name}.model = {' | '.join(owners)}"
            if owners else "")
        return CaseError(f"{self.name}.{key} = {format_value(value)}: unknown key for "
                         f"{self.name}.model = {format_value(name)}; allowed: "
                         f"{', '.join(['model'] + allowed)}{hint}")

    def create(self, spec: Any, /, **context):
        """Build the model a spec names with its coefficients and the family's context.

        Keywords that are context names (``Family.context``) go to the model as they are; the
        other keywords are coefficients, checked like the case file's and winning over the
        spec's.  The simulation gives the whole context; a test may leave out what the model
        has a default for.
        """
        extra = {k: context.pop(k) for k in list(context) if k not in self.context}
        name, coeffs = self.resolve(spec, extra)
        return self.get(name)(**coeffs, **context)


#: family -> the modules that hold its models (imported when the family is first asked for)
FAMILY_MODULES: dict[str, tuple[str, ...]] = {
    "outlet": ("fempic.particles.outlet",),
    "drag": ("fempic.models.drag",),
    "stress": ("fempic.models.stress",),
    "packing": ("fempic.models.packing",),
    "damping": ("fempic.models.damping",),
    "walls": ("fempic.particles.walls",),
    "projection": ("fempic.fem.projection",),
    "frictional": ("fempic.models.frictional", "fempic.models.rheology"),
}

_FAMILIES: dict[str, Family] = {}


def declare(name: str, doc: str, default: str, context: Sequence[str] = ()) -> Family:
    """The family ``name`` (made on first call; the module holding its base class calls it)."""
    if name not in FAMILY_MODULES:
        raise ValueError(f"family {name!r} is not in FAMILY_MODULES")
    if name not in _FAMILIES:
        _FAMILIES[name] = Family(name, doc, default, context)
    return _FAMILIES[name]


def family(name: str) -> Family:
    """The family ``name`` with all its models registered (their modules imported)."""
    if name not in FAMILY_MODULES:
        raise KeyError(f"no model family {name!r}; families: {', '.join(FAMILY_MODULES)}")
    for module in FAMILY_MODULES[name]:
        importlib.import_module(module)
    return _FAMILIES[name]


def families() -> dict[str, Family]:
    """Every family, in the order of FAMILY_MODULES, with its models registered."""
    return {name: family(name) for name in FAMILY_MODULES}
