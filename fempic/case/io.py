"""Case files in and out: TOML -> Case (with ``--set K=V`` overrides), Case -> TOML.

``load_case(path, overrides)`` reads a TOML file (none: the paper's case 1), applies the
overrides to its raw tables and validates the result.  ``case_to_toml(case)`` writes every key
explicitly, defaults filled in, so the file a run writes is the case as it ran and loads back
to an equal Case.

A path in a case file (``mesh.file``) is relative to the case file's folder, one in an override
relative to the current directory; the Case holds it absolute, so the TOML written back runs
from anywhere.

An override ``section.model=NAME`` that changes a family's model keeps only the coefficients
that the new model declares too (``--set damping.model=none`` on a case with relaxation
damping drops its restitution ``e``); a coefficient set explicitly after the switch is checked
against the new model.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fempic.case.schema import MODEL_SECTIONS, SECTIONS, Case, ModelSection
from fempic.case.validation import case_from_dict
from fempic.errors import CaseError
from fempic.registry import family, format_value

__all__ = ["load_case", "apply_overrides", "parse_override", "case_to_dict", "case_to_toml",
           "get_value"]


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


def _switch_model(table: dict, section: str, new: Any) -> dict:
    """The section's table after its model is set to ``new``: the old model's coefficients
    that ``new`` does not declare are dropped (an unknown ``new`` is left to validation)."""
    fam = family(section)
    old = table.get("model", fam.default)
    if new == old or not isinstance(new, str) or new not in fam.models:
        return {**table, "model": new}
    keep = fam.coefficients(new)
    return {**{k: v for k, v in table.items() if k in keep}, "model": new}


def _set_dotted(data: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    if any(not p for p in parts):
        raise CaseError(f"{key} = {format_value(value)}: malformed key (expected section.key)")
    section = parts[0]
    if section not in SECTIONS:
        near = difflib.get_close_matches(section, SECTIONS, n=1)
        raise CaseError(f"{key} = {format_value(value)}: unknown section [{section}]; sections "
                        f"are {', '.join(SECTIONS)}"
                        + (f"; did you mean {near[0]}?" if near else ""))
    if section == "solver":
        if len(parts) == 2:
            if not isinstance(value, Mapping):
                raise CaseError(f"{key} = {format_value(value)}: must be a table of PETSc "
                                f"options; set one option with {key}.option_name=value")
            data.setdefault("solver", {})[parts[1]] = dict(value)
            return
        if len(parts) != 3:
            raise CaseError(f"{key} = {format_value(value)}: expected solver.<block>.<option>")
        data.setdefault("solver", {}).setdefault(parts[1], {})[parts[2]] = value
        return
    if len(parts) != 2:
        raise CaseError(f"{key} = {format_value(value)}: expected section.key (two parts)")
    table = data.setdefault(section, {})
    if not isinstance(table, dict):
        raise CaseError(f"{section} = {format_value(table)}: must be a table ([{section}]) of "
                        "keys")
    if section in MODEL_SECTIONS and parts[1] == "model":
        data[section] = _switch_model(table, section, value)
    else:
        table[parts[1]] = value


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
    return case_from_dict(_apply_to_dict(case_to_dict(case), overrides))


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
        except (OSError, UnicodeDecodeError) as e:
            raise CaseError(f"case file {str(p)!r} cannot be read: {e}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise CaseError(f"case file {str(p)!r} is not valid TOML: {e}") from None
        _relative_to(data, p.parent)
    return case_from_dict(_apply_to_dict(data, overrides))


def _relative_to(data: dict, folder: Path) -> None:
    """A case file's relative mesh.file is taken from the case file's folder (made absolute
    here; the overrides' and a dict's relative paths are the current directory's)."""
    mesh = data.get("mesh")
    f = mesh.get("file") if isinstance(mesh, dict) else None
    if isinstance(f, str) and f and not Path(f).expanduser().is_absolute():
        mesh["file"] = os.path.abspath(folder / f)


def case_to_dict(case: Case) -> dict[str, dict[str, Any]]:
    """Nested plain data (str, int, float, list, dict) that loads back to an equal Case."""
    out: dict[str, dict[str, Any]] = {}
    for name in SECTIONS:
        sec = getattr(case, name)
        if isinstance(sec, ModelSection):
            out[name] = {"model": sec.model, **sec.coeffs}
            continue
        table: dict[str, Any] = {}
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            table[f.name] = list(v) if isinstance(v, tuple) else dict(v) if isinstance(
                v, dict) else v
        out[name] = table
    return out


def get_value(case: Case, key: str) -> Any:
    """The value at a dotted key (``"stress.p_s"``, ``"damping.tau_D"``)."""
    cur: Any = case_to_dict(case)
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
