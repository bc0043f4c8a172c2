"""Run-time selection of sub-models by name, as OpenFOAM's selection tables do.

Each model family (drag, stress, packing, ...) keeps a dict name -> class; a case file names
the model and gives its coefficients in the family's section.  `split_spec` reads the forms a
model can be asked for in: a name with keyword coefficients, the case file's table
(``{"model": "wenyu_ergun", ...}``), or a validated case section with ``.model``, ``.coeffs``
and typed coefficient attributes.
"""
from __future__ import annotations

from collections.abc import Mapping


def split_spec(spec, coeffs, attrs=()):
    """(model name, coefficients) of a model spec; explicit `coeffs` win over the spec's.

    spec: a name, a mapping with "model" (None when absent), or an object with .model,
    .coeffs and the typed coefficient attributes named in `attrs`.
    """
    if isinstance(spec, Mapping):
        table = dict(spec)
        name = table.pop("model", None)
    elif not isinstance(spec, str) and hasattr(spec, "model"):
        name = spec.model
        table = {k: getattr(spec, k) for k in attrs if hasattr(spec, k)}
        table.update(getattr(spec, "coeffs", None) or {})
    else:
        name, table = spec, {}
    table.update(coeffs)
    return name, table


def register_in(table, name):
    """Class decorator: table[name] = cls and cls.name = name (a family's selection table)."""
    def deco(cls):
        cls.name = name
        table[name] = cls
        return cls
    return deco
