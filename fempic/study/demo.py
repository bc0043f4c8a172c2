"""What the literate demos (demos/*.py) share: their options and their case, and the paper's
numbers they quote (../shared/reference/paper.md)."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from fempic.case import Case, load_case, shipped_case

__all__ = ["PAPER", "demo_parser", "demo_case"]

#: The paper's numbers quoted by the demos (/work/shared/reference/paper.md)
PAPER = dict(
    table2={1: ("20 mm cylinder", 261, 266), 2: ("20 mm cylinder", 309, 305),
            3: ("20 mm cylinder", 182, 175), 4: ("19 mm plate", 273, 275)},
    fig5={"20 mm cylinder": (150, 96), "5 mm cylinder": (138,), "plate": (183,), "cube": (150,)},
    table4=[("standard", 0.60, 100, 266, None), (1, 0.60, 8, 269, 0.279),
            (2, 0.62, 5, 265, 0.398), (3, 0.64, 3, 269, 0.456)],
)


def demo_parser(name: str, doc: str):
    """The demos' common options: --full, --out, --set K=V, --end T (simulated s)."""
    ap = argparse.ArgumentParser(prog=f"demos/{name}.py", description=doc.splitlines()[0])
    ap.add_argument("--full", action="store_true",
                    help="the paper's scale (demos/cases/cylinder.toml): hours, not minutes")
    ap.add_argument("--out", type=Path, default=Path("results") / name, metavar="DIR",
                    help=f"output directory (default results/{name})")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                    help="override a case key, e.g. --set stress.p_s=8 (repeatable; applied "
                         "after the demo's own settings)")
    ap.add_argument("--end", type=float, default=None, metavar="T",
                    help="simulated time, s (shortcut for --set time.end=T)")
    return ap


def demo_case(args, reduced: Sequence[str] = (), full: Sequence[str] = ()) -> Case:
    """The demo's case: cylinder_small.toml + `reduced` (or cylinder.toml + `full` with --full),
    then the user's --set overrides and --end."""
    path = shipped_case("cylinder" if args.full else "cylinder_small")
    overrides = list(full if args.full else reduced) + list(args.overrides)
    if args.end is not None:
        overrides.append(f"time.end={args.end}")
    return load_case(path, overrides)
