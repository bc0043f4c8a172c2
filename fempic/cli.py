"""The `fempic` command line (also `python -m fempic`).

    fempic check CASE.toml [--set K=V ...] [--effect NAME=VALUE ...] [--measured DATA ...]
                 [--print]
    fempic mesh [CASE.toml] [--set K=V ...] -o FILE.msh
    fempic run CASE.toml [--set K=V ...] [--mesh FILE.msh] [--out DIR]
    fempic synthesize CASE.toml [--effect NAME=VALUE ...] [--set K=V ...] [--noise REL]
                      [--seed N] [--twin] -o DATA.csv
    fempic compare CASE.toml --measured DATA.csv [--set K=V ...] [--out DIR]
    fempic diagnose CASE.toml --measured DATA.csv [--set K=V ...] [--candidates N1,N2,...]
                    [--hold-out Y1,Y2] [--refine N] [--max-runs N] [--max-causes N]
                    [--resolution-check F] [--runs RUNS] [--out DIR]
    fempic sweep CASE.toml --param KEY --values V1,V2,... [--measured DATA.csv] [--out DIR]
    fempic sensitivity CASE.toml [--params K1,K2,...] [--rel 0.05] [--out DIR]
    fempic calibrate CASE.toml (--target M | --measured DATA.csv) [--param outlet.width]
                     [--x0 V] [--x1 V] [--tol 0.02] [--max-evals 4] [--bounds LO,HI] [--out DIR]

The case is loaded and validated here, before anything runs: a bad case file or `--set`
prints the CaseError on stderr and exits with status 2.  `mesh` and `run` are a few lines
here; the other commands dispatch to the modules that implement them, with the parsed
``argparse.Namespace``, which always carries:

    args.command     the sub-command name
    args.case        the validated fempic.case.Case (overrides applied)
    args.case_path   the case file as given (str), or None
    args.overrides   the raw `--set` strings, in order
    args.mesh        `--mesh FILE.msh` (pathlib.Path) or None (not `mesh`); in args.case as
                     mesh.file
    args.out         output directory (pathlib.Path; commands that write a directory)

and per command (see each sub-parser's help): run -> fempic.run.run_case(case, out_dir);
synthesize -> fempic.study.diagnosis.synthesize_cmd(args) (args.effects: dict name -> value,
args.noise, args.seed, args.output); compare / diagnose -> fempic.study.diagnosis.compare_cmd /
diagnose_cmd (args.measured: list of paths, args.piv_offset, args.piv_scale, args.piv_flip_y;
diagnose also args.candidates, args.hold_out, args.refine, args.max_runs, args.max_causes,
args.resolution_check, args.runs);
sweep -> fempic.study.sweep.sweep_cmd (args.param, args.values: list, args.measured);
sensitivity -> fempic.study.sweep.sensitivity_cmd (args.params: list of dotted keys,
args.rel); calibrate -> fempic.study.calibration.calibrate_cmd (args.target, args.param,
args.x0, args.x1, args.tol, args.max_evals, args.bounds, args.measured).
Each returns an exit status (None counts as 0).
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import tomllib
from pathlib import Path
from typing import Any, Sequence

from fempic.case import CaseError, load_case
from fempic.errors import MassBalanceError, RunFailed, RunInterrupted, SolverError
from fempic.observe.measured import MeasuredDataError

#: errors of the user's input: exit status 2 with the message, no traceback
BAD_INPUT = (CaseError, MeasuredDataError)

#: dotted keys varied by `fempic sensitivity` when --params is not given (paper Fig. 10)
SENSITIVITY_DEFAULT = ("particles.eps_cp", "stress.p_s", "stress.beta", "walls.r_n", "walls.r_t")


def _toml_or_str(raw: str) -> Any:
    raw = raw.strip()
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _name_value(text: str, what: str) -> tuple[str, Any]:
    if "=" not in text:
        raise CaseError(f"{what} {text!r}: expected NAME=VALUE, e.g. eps_cp=0.62")
    name, raw = text.split("=", 1)
    if not name.strip():
        raise CaseError(f"{what} {text!r}: missing name before '='")
    return name.strip(), _toml_or_str(raw)


def _list_of_values(text: str) -> list[Any]:
    """"1,3,10" or "[1, 3, 10]" -> [1, 3, 10] (TOML values; bare words are strings)."""
    text = text.strip()
    if text.startswith("["):
        v = _toml_or_str(text)
        if isinstance(v, list):
            return v
    return [_toml_or_str(p) for p in text.split(",") if p.strip()]


def _names(text: str) -> list[str]:
    """"a, b,c" -> ["a", "b", "c"] (empty items dropped)."""
    return [k.strip() for k in text.split(",") if k.strip()]


def _floats(text: str) -> list[float]:
    """"0.05, 0.085" -> [0.05, 0.085]; anything else is a usage error naming the value."""
    try:
        out = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers Y1,Y2,... (m)") from None
    if not out or not all(map(math.isfinite, out)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite numbers Y1,Y2,... (m)")
    return out


def _floats_pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two numbers X,Y") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected two finite numbers X,Y")
    return a, b


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number > 0") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return v


def _add_common(p: argparse.ArgumentParser, case_required: bool = True, out: bool = True,
                mesh: bool = True):
    if case_required:
        p.add_argument("case", metavar="CASE.toml", help="case file (TOML)")
    else:
        p.add_argument("case", metavar="CASE.toml", nargs="?", default=None,
                       help="case file (TOML); default: the paper's case 1")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                   help="override a case key by its dotted path, e.g. --set stress.p_s=8 "
                        "(V is a TOML value; a bare word is a string); repeatable")
    if mesh:
        p.add_argument("--mesh", type=Path, default=None, metavar="FILE.msh",
                       help="read the mesh from FILE.msh (made by `fempic mesh`) instead of "
                            "meshing with gmsh: the same as --set mesh.file=FILE.msh, after "
                            "the other --set (a relative path is the current directory's)")
    if out:
        p.add_argument("--out", type=Path, default=None, metavar="DIR",
                       help="output directory (default: results/<case name>[-<command>])")
    p.add_argument("--verbose", action="store_true",
                   help="show the form compiler's and gmsh's output")


def _add_measured(p: argparse.ArgumentParser, required: bool = True):
    p.add_argument("--measured", nargs="+", type=Path, required=required, metavar="DATA",
                   help="measured-data CSV, or PIVlab ASCII export(s) (one per frame pair, "
                        "averaged)")
    p.add_argument("--piv-offset", type=_floats_pair, default=None, metavar="X0,Y0",
                   help="PIVlab only: rig coordinates (m) of the image origin")
    p.add_argument("--piv-scale", type=_positive_float, default=None, metavar="S",
                   help="PIVlab only: metres per pixel, for an uncalibrated export in [px]")
    p.add_argument("--piv-frame-dt", type=_positive_float, default=None, metavar="DT",
                   help="PIVlab only: seconds between the two frames of a pair, for an "
                        "uncalibrated export in [px/frame]")
    p.add_argument("--piv-flip-y", action=argparse.BooleanOptionalAction, default=True,
                   help="PIVlab only: the image's y points down, rig y = Y0 - S y_img "
                        "(default; --no-piv-flip-y: rig y = Y0 + S y_img)")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the `fempic` command."""
    ap = argparse.ArgumentParser(
        prog="fempic",
        description="Finite-element MP-PIC (CPFD) of dense gas-particle flow around an "
                    "obstacle in a quasi-2D channel.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("check", help="read and validate a case (with --set), its mesh file, "
                                     "effects and measured data without running anything: "
                                     "exit 0 or 2")
    _add_common(p, out=False)
    p.add_argument("--effect", dest="effect", action="append", default=[],
                   metavar="NAME=VALUE", help="an effect to check, as for synthesize")
    _add_measured(p, required=False)
    p.add_argument("--print", dest="print_case", action="store_true",
                   help="print the case as it would run, every key (TOML)")

    p = sub.add_parser("mesh", help="mesh the case's geometry (meshes/channel.geo via gmsh)")
    _add_common(p, case_required=False, out=False, mesh=False)
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.msh",
                   help="the .msh file to write")

    p = sub.add_parser("run", help="run a simulation (also under mpirun -n N)")
    _add_common(p)
    p.add_argument("--restart", type=Path, default=None, metavar="DIR",
                   help="continue the run whose checkpoint is in DIR (its outputs go on there); "
                        "--set time.end=T extends it")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in --out")
    p.add_argument("--strict", action="store_true",
                   help="stop (exit 3) at the first step whose solves did not all converge")

    p = sub.add_parser("synthesize", help="run the case with named effects switched on and "
                                          "sample it as the rig's camera would")
    _add_common(p, out=False)
    p.add_argument("--effect", dest="effect", action="append", default=[],
                   metavar="NAME=VALUE", help="an effect and its true value, e.g. eps_cp=0.62, "
                   "side_wall_friction=0.3, frictional_stress=25; repeatable (none: the case as "
                   "it is)")
    p.add_argument("--noise", type=float, default=0.0, metavar="REL",
                   help="relative noise of the sampled velocities (default 0)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")
    p.add_argument("--twin", action="store_true",
                   help="run the case once more with particles.seed + 1 and add the pair's "
                   "relative point noise to vy_err: the run's own sampling error, as a PIV "
                   "mean carries it")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DATA.csv",
                   help="the measured-data file to write")

    p = sub.add_parser("compare", help="simulation against measured data")
    _add_common(p)
    _add_measured(p)

    p = sub.add_parser("diagnose", help="name what the simulation gets wrong, fit the fix, "
                                        "measure the gain")
    _add_common(p)
    _add_measured(p)
    p.add_argument("--candidates", type=_names,
                   default=None, metavar="N1,N2,...",
                   help="effect names to try as causes (default: every one that applies)")
    p.add_argument("--hold-out", type=_floats,
                   default=None, metavar="Y1,Y2,...",
                   help="heights (m) of the measured lines the fit must not use (default: every "
                        "second line; with one line, m_dot)")
    p.add_argument("--refine", type=int, default=3, metavar="N",
                   help="refine the N best parameter/physics candidates with real runs (default 3)")
    p.add_argument("--max-runs", type=int, default=4, metavar="N",
                   help="at most N refining runs per candidate (default 4)")
    p.add_argument("--resolution-check", type=float, default=None, metavar="F",
                   help="run the base case once more with mesh.size / F and time.dt / F and "
                        "count the difference, the model's discretisation error, out of every "
                        "candidate's fit (F > 1; default: no such run)")
    # the averaging of each model evaluation: a longer window (tried first), then an ensemble
    for flag, cap, letter, default, what in (
            ("--window", "--max-window", "F", 4,
             "every run's sample window as a whole factor F on the case's: auto (default: "
             "as long as brings the simulation's point noise below the data's vy_err, tried "
             "on the base pair and kept if it averages the noise)"),
            ("--ensemble", "--max-members", "K", 8,
             "a seed ensemble of K runs per model evaluation: auto (default: as many as bring "
             "the simulation's point noise below the data's vy_err)")):
        p.add_argument(flag, type=_auto_or_whole, default="auto", metavar=f"auto|{letter}",
                       help=f"{what}, at most {cap}; or {letter}")
        p.add_argument(cap, type=int, default=default, metavar=letter,
                       help=f"the largest {letter} {flag} auto makes (default {default})")
    p.add_argument("--max-causes", type=int, default=1, metavar="N",
                   help="set the cause at its fitted value and diagnose again, until no cause "
                        "or N causes (default 1)")
    p.add_argument("--runs", type=Path, default=None, metavar="RUNS",
                   help="directory of the diagnosis' runs (default DIR/runs); runs of the same "
                        "case found there are reused, so diagnoses of several data sets can "
                        "share them")

    p = sub.add_parser("sweep", help="vary one case key over values (a parameter study)")
    _add_common(p)
    p.add_argument("--param", required=True, metavar="KEY",
                   help="dotted case key to vary, e.g. stress.p_s")
    p.add_argument("--values", required=True, type=_list_of_values, metavar="V1,V2,...",
                   help="values of KEY, comma-separated or a TOML list")
    _add_measured(p, required=False)

    p = sub.add_parser("calibrate", help="root-find the outlet's parameter (outlet.width) so "
                                         "that m_dot matches a measured mass flux")
    _add_common(p)
    p.add_argument("--target", type=float, default=None, metavar="M",
                   help="measured apparent mass flux, kg/(m^2 s) (or take it from --measured)")
    p.add_argument("--param", default="outlet.width", metavar="KEY",
                   help="dotted case key to solve for (default outlet.width; must be > 0)")
    p.add_argument("--x0", type=float, default=None, metavar="V",
                   help="first value (default: the case's)")
    p.add_argument("--x1", type=float, default=None, metavar="V",
                   help="second value (default: x0 * target / m_dot(x0), i.e. m_dot ~ KEY)")
    p.add_argument("--tol", type=float, default=0.02, metavar="REL",
                   help="relative m_dot tolerance (default 0.02)")
    p.add_argument("--max-evals", type=int, default=4, metavar="N",
                   help="at most N runs (default 4)")
    p.add_argument("--bounds", type=_floats_pair, default=None, metavar="LO,HI",
                   help="search interval of KEY (default x0/10, 10 x0)")
    _add_measured(p, required=False)

    p = sub.add_parser("sensitivity", help="sensitivities S_v, S_m (eqs 11, 12) at +-REL")
    _add_common(p)
    p.add_argument("--params", type=_names,
                   default=list(SENSITIVITY_DEFAULT), metavar="K1,K2,...",
                   help="dotted case keys (default: " + ",".join(SENSITIVITY_DEFAULT) + ")")
    p.add_argument("--rel", type=float, default=0.05, metavar="REL",
                   help="relative change of each parameter (default 0.05)")
    return ap


def _default_out(args) -> Path:
    stem = Path(args.case_path).stem if args.case_path else "cylinder"
    suffix = "" if args.command == "run" else f"-{args.command}"
    return Path("results") / f"{stem}{suffix}"


def _auto_or_whole(text):
    """--ensemble, --window: "auto" or a whole number >= 1."""
    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: auto or a whole number >= 1")
    return k


def _cmd_mesh(args) -> int:
    from fempic.fem.geometry import write_msh
    path = write_msh(args.case, args.output, verbose=args.verbose)
    import shlex
    again = " ".join(shlex.quote(a) for o in args.overrides for a in ("--set", o))
    print(f"wrote {path} (dim {args.case.geometry.dim}, obstacle {args.case.obstacle.shape}); "
          f"`fempic run {shlex.quote(str(args.case_path or 'CASE.toml'))} "
          f"{again + ' ' if again else ''}--mesh {shlex.quote(str(path))}` runs on it")
    return 0


def _cmd_check(args) -> int:
    """The input has been read and validated by _prepare; say what it is."""
    from mpi4py import MPI
    if MPI.COMM_WORLD.rank != 0:
        return 0
    c = args.case
    if args.print_case:
        from fempic.case import case_to_toml
        print(case_to_toml(c), end="")
        return 0
    print(f"{args.case_path or '(the paper case 1)'}: valid; {c.geometry.dim}-D, "
          f"{c.obstacle.shape} obstacle, {c.outlet.model} outlet, "
          f"t = 0 ... {c.time.end:g} s in steps of {c.time.dt:g} s")
    for name, value in args.effects.items():
        print(f"  effect {name} = {value}")
    if args.measured_data is not None:
        m = args.measured_data
        ys = [y for y, _ in m.lines()]
        print(f"  measured: {len(m.y)} samples on {len(ys)} line(s) at y = "
              f"{', '.join(f'{y:g}' for y in ys)} m"
              + (f"; mass flux {m.mass_flux:g} kg/(m^2 s)" if m.mass_flux is not None else ""))
    return 0


def _cmd_run(args) -> int:
    from mpi4py import MPI
    from fempic.run import format_summary, run_case
    out = args.restart if args.restart is not None and args.out_given is None else args.out
    summary = run_case(args.case, out, overwrite=args.overwrite, restart=args.restart,
                       strict=args.strict)
    if MPI.COMM_WORLD.rank == 0 and "k_detail" in summary:
        print(format_summary(summary, out))
    return 0


_DISPATCH = {
    "synthesize": ("fempic.study.diagnosis", "synthesize_cmd"),
    "compare": ("fempic.study.diagnosis", "compare_cmd"),
    "diagnose": ("fempic.study.diagnosis", "diagnose_cmd"),
    "sweep": ("fempic.study.sweep", "sweep_cmd"),
    "sensitivity": ("fempic.study.sweep", "sensitivity_cmd"),
    "calibrate": ("fempic.study.calibration", "calibrate_cmd"),
}


def _measured_data(args):
    """The measured data a command was given, read and sampled at the case's lines (a CSV, or
    PIVlab exports), or None; MeasuredDataError names the file and what is wrong."""
    if not getattr(args, "measured", None):
        return None
    from fempic.observe.measured import load_measured
    ob = args.case.observe
    return load_measured(args.measured, lines_y=ob.lines_y, bin_width=ob.bin_width,
                         offset=args.piv_offset, scale=args.piv_scale, flip_y=args.piv_flip_y,
                         frame_dt=args.piv_frame_dt)


def _prepare(args):
    """Everything that reads the user's input, on every rank before anything runs: the case
    (with --set), the effects, the measured data.  Raises CaseError / MeasuredDataError."""
    args.case_path = args.case
    mesh = getattr(args, "mesh", None)
    args.case = load_case(args.case_path, [*args.overrides, *(
        [("mesh.file", str(mesh))] if mesh is not None else [])])
    if args.command in ("synthesize", "check"):
        args.effects = dict(_name_value(t, "--effect") for t in args.effect)
        from fempic.study.effects import split_effects
        split_effects(args.effects)
    if args.command == "check" and args.case.mesh.file:
        from fempic.fem.geometry import check_mesh_file
        check_mesh_file(args.case)
    args.measured_data = _measured_data(args)
    if hasattr(args, "out") and args.command != "mesh":
        args.out_given = args.out
        args.out = args.out if args.out is not None else _default_out(args)


def _execute(args) -> int:
    if args.command == "check":
        return _cmd_check(args)
    if args.command == "mesh":
        return _cmd_mesh(args)
    if args.command == "run":
        return _cmd_run(args)
    module, name = _DISPATCH[args.command]
    return int(getattr(importlib.import_module(module), name)(args) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `fempic`; returns the exit status: 0, 2 for bad input (a message naming
    the file, key or column, the value and what is allowed; no traceback), 3 a solver or a run
    that failed, 130 / 143 interrupted (SIGINT / SIGTERM).

    Under mpirun every rank reads the input and fails alike, and rank 0 alone prints the
    message; an error that stops one rank once the ranks work together aborts them all
    (MPI_Abort with the same status), so none is left waiting."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2)
        return int(e.code or 0)
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    if getattr(args, "verbose", False):
        os.environ["FEMPIC_VERBOSE"] = "1"
        import logging
        for f in list(logging.getLogger().filters):
            logging.getLogger().removeFilter(f)
    try:
        _prepare(args)
    except BAD_INPUT as e:
        if comm.rank == 0:
            print(f"fempic: error: {e}", file=sys.stderr)
        return 2
    try:
        return _execute(args)
    except BAD_INPUT as e:
        return _fail(comm, f"fempic: error: {e}", 2)
    except SolverError as e:             # collective: every rank raises it
        if comm.rank == 0:
            print(f"fempic: solver failed: {e}", file=sys.stderr)
        return 3
    except (RunFailed, MassBalanceError) as e:     # collective too (the ledger is global)
        if comm.rank == 0:
            print(f"fempic: run failed: {e}", file=sys.stderr)
        return 3
    except RunInterrupted as e:          # collective: the ranks agree on the signal
        if comm.rank == 0:
            print(f"fempic: interrupted: {e}", file=sys.stderr)
        return e.status
    except KeyboardInterrupt:
        return _fail(comm, "fempic: interrupted", 130)


def _fail(comm, message, status):
    """Report an error met while running: the status alone; under mpirun all ranks abort."""
    print(message if comm.size == 1 else f"{message} (rank {comm.rank})", file=sys.stderr)
    if comm.size > 1:
        sys.stderr.flush()
        comm.Abort(status)
    return status


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
