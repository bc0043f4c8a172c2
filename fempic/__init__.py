"""fempic: finite-element MP-PIC (CPFD) for dense gas-particle flow, built on FEniCSx.

Data flows one way:
case file -> validated Case (fempic.case) -> gmsh geometry and dolfinx mesh (fempic.fem) ->
the coupled step (fempic.simulation: locate parcels, interpolate gas, push, walls, feed and
outlet, project onto the mesh, packing, gas) -> observables (fempic.observe) -> outputs;
studies (fempic.study) drive many runs.  docs/architecture.md draws it.
"""
import logging as _logging
import os as _os


class _QuietRoot(_logging.Filter):
    """Drops the root logger's records below WARNING: the form compiler's C build (distutils
    via cffi logs "running build_ext", the compiler command lines, at INFO to the root logger
    that ffcx configures).  FEMPIC_VERBOSE=1 keeps them."""

    def filter(self, record):
        return record.levelno >= _logging.WARNING


if not _os.environ.get("FEMPIC_VERBOSE"):
    _logging.getLogger().addFilter(_QuietRoot())

# numba's error highlighting wraps stdout with colorama, which writes a terminal reset after the
# last line at exit (breaking "JSON on the last line" under mpirun); fempic's kernels do not
# need it
_os.environ.setdefault("NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING", "1")

# the mesh partition (PT-SCOTCH, called by dolfinx when a mesh is distributed) depends on
# thread timing when SCOTCH runs threaded: one run in six on 2 ranks gets another partition.
# With one thread it is the same in every run, so a 2-rank run repeats bit for bit and its
# checkpoint fits the restarted run's mesh.  SCOTCH reads this when it is called.
_os.environ.setdefault("SCOTCH_PTHREAD_NUMBER", "1")

__version__ = "0.2.0"
