"""Random bad input never gives a traceback: `fempic check` on a mutated case file, random
`--set` strings, a mutated measured-data CSV or PIVlab export exits with status 0 (the input
is still valid) or 2 (one message), nothing else.  300 examples here;
benchmarks/fuzz.py runs thousands."""
from __future__ import annotations

from hypothesis import HealthCheck, given, settings, strategies as st

from _fuzz_inputs import (CSV, PIV_ARGS, PIVLAB, SMALL, case_documents, check_status,
                          csv_edits, set_strings, spliced_text, status_on_file)
from _fuzz_inputs import assert_clean_exit as _ok

# derandomize: the same examples in every run of the suite (benchmarks/fuzz.py draws new ones)
FUZZ = settings(max_examples=100, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def _measured(path):
    return [SMALL, "--measured", path, *PIV_ARGS]


@FUZZ
@given(st.one_of(case_documents(), spliced_text(SMALL.read_text())))
def test_mutated_case_files(doc):
    """A valid case with keys retyped, deleted or added, or its text cut and spliced."""
    _ok(*status_on_file(doc, ".toml", lambda p: [p]))


@FUZZ
@given(st.lists(set_strings, min_size=1, max_size=3))
def test_set_strings(sets):
    _ok(*check_status([SMALL, *[a for s in sets for a in ("--set", s)]]))


@FUZZ
@given(st.one_of(csv_edits(CSV), csv_edits(PIVLAB)))
def test_mutated_measured_files(text):
    _ok(*status_on_file(text, ".txt", _measured))


def test_the_unmutated_inputs_are_valid():
    """The fuzz starts from inputs that pass: the mutations are what it tests."""
    for text in (CSV, PIVLAB):
        code, err = status_on_file(text, ".txt", _measured)
        assert code == 0, err
