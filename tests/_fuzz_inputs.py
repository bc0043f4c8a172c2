"""Random user input for the fuzz tests (tests/test_fuzz.py) and benchmarks/fuzz.py.

Each strategy draws one complete input: a case file (a valid case with keys deleted, retyped,
renamed or added, whole sections dropped, or its text cut and spliced), `--set` strings, a
measured-data CSV or a PIVlab export with random edits.  `check_status(argv)` runs
``fempic check`` on it and returns the exit status with stderr; the property every input must
have is status 0 or 2 and no traceback (`assert_clean_exit`).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import tempfile
from pathlib import Path

from hypothesis import strategies as st

from fempic.case import case_to_dict, load_case
from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"
VALID = case_to_dict(load_case(SMALL))
KEYS = [f"{s}.{k}" for s, t in VALID.items() for k in t]

# values of every TOML type, the awkward numbers among them
scalars = st.one_of(
    st.integers(-10**6, 10**6), st.integers(), st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e-300, 1e300, 0.5, 2, "none", "", "cylinder", "plate", "orifice"]),
    st.text(max_size=12))
values = st.recursive(scalars, lambda v: st.one_of(
    st.lists(v, max_size=3), st.dictionaries(st.text(max_size=6), v, max_size=3)),
    max_leaves=5)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return json.dumps(v)                  # a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(a) for a in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(a)}" for k, a in v.items()) + "}"


def toml_document(data: dict) -> str:
    lines = []
    for section, table in data.items():
        if not isinstance(table, dict):
            lines.insert(0, f"{json.dumps(section)} = {toml_value(table)}")
            continue
        lines.append(f"[{json.dumps(section)}]")
        lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


@st.composite
def case_documents(draw) -> str:
    """A case file: the valid case with 1-4 random edits, as TOML text."""
    data = {s: dict(t) for s, t in VALID.items()}
    for _ in range(draw(st.integers(1, 4))):
        what = draw(st.sampled_from(["retype", "retype", "delete_key", "delete_section",
                                     "unknown_key", "unknown_section", "not_a_table"]))
        section = draw(st.sampled_from(sorted(data) or ["geometry"]))
        table = data.setdefault(section, {})
        if not isinstance(table, dict):       # made a scalar by an earlier edit
            table = data[section] = {}
        if what == "retype" and table:
            table[draw(st.sampled_from(sorted(table)))] = draw(values)
        elif what == "delete_key" and table:
            del table[draw(st.sampled_from(sorted(table)))]
        elif what == "delete_section":
            data.pop(section)
        elif what == "unknown_key":
            table[draw(st.text(min_size=1, max_size=8))] = draw(values)
        elif what == "unknown_section":
            data[draw(st.text(min_size=1, max_size=8))] = {"k": draw(values)}
        elif what == "not_a_table":
            data[section] = draw(scalars)
    return toml_document(data)


@st.composite
def spliced_text(draw, text: str) -> str:
    """`text` with 1-3 random cuts, insertions or replacements of its characters."""
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 40)))
        text = text[:i] + draw(st.text(max_size=12)) + text[j:]
    return text


set_strings = st.one_of(
    st.text(max_size=30),
    st.builds(lambda k, v: f"{k}={v}", st.sampled_from(KEYS), st.text(max_size=15)),
    st.builds(lambda k, v: f"{k}={toml_value(v)}", st.sampled_from(KEYS), values),
    st.builds(lambda k, v: f"{k}={v}", st.text(max_size=15), st.text(max_size=15)))

CSV = ("# mass_flux = 208.4 (kg/(m^2 s))\n# mass_flux_err = 3.1\ny,x,vy,vx\n"
       + "".join(f"{y},{x:.4f},{-0.05 - 0.1 * x:.4f},0.001\n" for y in (0.089, 0.121)
                 for x in (-0.03, -0.01, 0.01, 0.03)))

# a PIVlab export covering cylinder_small's channel (x in +-0.02 m, y in 0 ... 0.1 m) when read
# with PIV_ARGS: image origin at the rig's (-0.02, 0.1), image y downward
PIVLAB = ("PIVlab by W.Th. & E.J.S., ASCII chart output - 01-Jan-2022 12:00:00\n"
          "FRAME: 1, filenames: A: a.tif & B: b.tif, conversion factor xy (px -> m): 1e-4, "
          "conversion factor uv (px/frame -> m/s): 0.1\n"
          "x [m],y [m],u [m/s],v [m/s],vorticity [1/frame],vector type [-]\n"
          + "".join(f"{0.005 * i:.4f},{0.005 * j:.4f},0.001,{0.05 + i * 0.001:.4f},0.5,1\n"
                    for i in range(9) for j in range(21)))
PIV_ARGS = ["--piv-offset=-0.02,0.1"]


@st.composite
def csv_edits(draw, text: str) -> str:
    """`text` with 1-3 of its cells replaced, rows dropped or duplicated, or spliced."""
    rows = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(["cell", "cell", "drop_row", "dup_row", "splice"]))
        i = draw(st.integers(0, len(rows) - 1)) if rows else 0
        if what == "cell" and rows:
            cells = rows[i].split(",")
            k = draw(st.integers(0, len(cells) - 1))
            cells[k] = draw(st.one_of(st.text(max_size=8), st.sampled_from(
                ["nan", "inf", "-inf", "", "1e999", "0", "-0.5", "NaN", "x [px]", "y"])))
            rows[i] = ",".join(cells)
        elif what == "drop_row" and rows:
            rows.pop(i)
        elif what == "dup_row" and rows:
            rows.insert(i, rows[i])
        else:
            rows = draw(spliced_text("\n".join(rows))).splitlines()
    return "\n".join(rows) + "\n"


def check_status(argv) -> tuple[int, str]:
    """(exit status, stderr) of ``fempic check ARGV``."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["check", *map(str, argv)])
    return code, err.getvalue()


def status_on_file(text: str, suffix: str, argv_of) -> tuple[int, str]:
    """check_status(argv_of(path)) with `text` written to a temporary file at path."""
    f = tempfile.NamedTemporaryFile("w", suffix=suffix, delete=False, encoding="utf-8",
                                    errors="surrogatepass")
    with f:
        f.write(text)
    try:
        return check_status(argv_of(f.name))
    finally:
        Path(f.name).unlink()


def assert_clean_exit(code: int, err: str) -> None:
    """Status 0, or 2 with one message: fempic's (``fempic: error: ...``, at most three lines),
    or argparse's usage and its ``fempic check: error: ...`` line; never a traceback."""
    assert code in (0, 2) and "Traceback" not in err, (code, err)
    if code == 2 and err.startswith("usage: fempic check"):
        assert err.splitlines()[-1].startswith("fempic check: error: "), err
    elif code == 2:
        assert err.startswith("fempic: error: ") and err.count("\n") <= 3, err
