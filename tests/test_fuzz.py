"""Random bad input never gives a traceback: `fempic check` on a mutated case file, random
`--set` strings, a mutated measured-data CSV or PIVlab export exits with status 0 (the input
is still valid) or 2 (one message), nothing else.  A few hundred examples here;
benchmarks/fuzz.py runs thousands."""
from __future__ import annotations

import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings, strategies as st

from _fuzz_inputs import (CSV, PIV_ARGS, PIVLAB, SMALL, case_documents, check_status,
                          csv_edits, set_strings, spliced_text)
from _fuzz_inputs import assert_clean_exit as _ok

# derandomize: the same examples in every run of the suite (benchmarks/fuzz.py draws new ones)
FUZZ = settings(max_examples=80, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def _file(text: str, suffix: str) -> Path:
    f = tempfile.NamedTemporaryFile("w", suffix=suffix, delete=False, encoding="utf-8",
                                    errors="surrogatepass")
    with f:
        f.write(text)
    return Path(f.name)


@FUZZ
@given(case_documents())
def test_mutated_case_files(doc):
    path = _file(doc, ".toml")
    try:
        _ok(*check_status([path]))
    finally:
        path.unlink()


@FUZZ
@given(spliced_text(SMALL.read_text()))
def test_spliced_case_text(doc):
    path = _file(doc, ".toml")
    try:
        _ok(*check_status([path]))
    finally:
        path.unlink()


@FUZZ
@given(st.lists(set_strings, min_size=1, max_size=3))
def test_set_strings(sets):
    _ok(*check_status([SMALL, *[a for s in sets for a in ("--set", s)]]))


@FUZZ
@given(st.one_of(csv_edits(CSV), csv_edits(PIVLAB)))
def test_mutated_measured_files(text):
    path = _file(text, ".csv" if text.startswith(("#", "y")) else ".txt")
    try:
        _ok(*check_status([SMALL, "--measured", path, *PIV_ARGS]))
    finally:
        path.unlink()


def test_the_unmutated_inputs_are_valid():
    """The fuzz starts from inputs that pass: the mutations are what it tests."""
    for text, suffix in ((CSV, ".csv"), (PIVLAB, ".txt")):
        path = _file(text, suffix)
        try:
            code, err = check_status([SMALL, "--measured", path, *PIV_ARGS])
            assert code == 0, err
        finally:
            path.unlink()
