"""Fuzzing of the input: thousands of random case files, `--set` strings and measured-data
files, each given to `fempic check`; every one must end with status 0 or 2 with one message,
never a traceback (tests/_fuzz_inputs.py's assert_clean_exit).

The inputs are tests/_fuzz_inputs.py's (the ones tests/test_fuzz.py draws a few hundred of):
a valid case with keys retyped, deleted or added and sections dropped; the case file's text cut
and spliced; `--set` strings, random and on real keys; a measured-data CSV and a PIVlab export
with cells replaced, rows dropped or duplicated, text spliced.  Prints per kind the count of
examples and of statuses 0 and 2, the first failure if any (hypothesis's shrunk example), then
one JSON object on the last line.  Exit status 1 if any input failed.

    python benchmarks/fuzz.py [--examples 1500] [--kinds case_file,case_text,set,measured]
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from _fuzz_inputs import (CSV, PIV_ARGS, PIVLAB, SMALL, assert_clean_exit,  # noqa: E402
                          case_documents, check_status, csv_edits, set_strings, spliced_text,
                          status_on_file)


KINDS = {
    "case_file": (case_documents(), lambda doc: status_on_file(doc, ".toml", lambda p: [p])),
    "case_text": (spliced_text(SMALL.read_text()),
                  lambda doc: status_on_file(doc, ".toml", lambda p: [p])),
    "set": (st.lists(set_strings, min_size=1, max_size=3),
            lambda sets: check_status([SMALL, *[a for s in sets for a in ("--set", s)]])),
    "measured": (st.one_of(csv_edits(CSV), csv_edits(PIVLAB)),
                 lambda text: status_on_file(text, ".txt", lambda p: [SMALL, "--measured", p,
                                                                  *PIV_ARGS])),
}


def fuzz(kind: str, n: int) -> dict:
    strategy, run = KINDS[kind]
    counts = collections.Counter()

    @settings(max_examples=n, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def prop(x):
        try:
            code, err = run(x)
        except Exception as e:               # escaped fempic: the worst failure
            bad.append(dict(exception="".join(traceback.format_exception(e, limit=-4))[-3000:],
                            input=repr(x)[:1500]))
            raise
        counts[code] += 1
        try:
            assert_clean_exit(code, err)
        except AssertionError:
            bad.append(dict(status=code, stderr=err[-1500:], input=repr(x)[:1500]))
            raise

    failure, bad = None, []
    tic = time.perf_counter()
    try:
        prop()
    except Exception:                       # hypothesis's shrunk counter-example, reported
        failure = bad[-1] if bad else traceback.format_exc(limit=3)[-3000:]
    return dict(examples=sum(counts.values()), status_0=counts[0], status_2=counts[2],
                other=sum(v for k, v in counts.items() if k not in (0, 2)),
                seconds=round(time.perf_counter() - tic, 1), failure=failure)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=1500, help="examples per kind")
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"of {','.join(KINDS)}")
    args = ap.parse_args()
    out = {k: fuzz(k, args.examples) for k in args.kinds.split(",")}
    total = sum(r["examples"] for r in out.values())
    print(f"{'kind':<10} {'examples':>8} {'0':>6} {'2':>6} {'other':>6} {'s':>6}")
    for k, r in out.items():
        print(f"{k:<10} {r['examples']:>8} {r['status_0']:>6} {r['status_2']:>6} "
              f"{r['other']:>6} {r['seconds']:>6}")
        if r["failure"]:
            print(json.dumps(r["failure"], indent=1) if isinstance(r["failure"], dict)
                  else r["failure"])
    failed = [k for k, r in out.items() if r["failure"]]
    print(json.dumps(dict(benchmark="fuzz", examples=total, failed_kinds=failed, kinds=out)))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
