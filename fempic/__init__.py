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

__version__ = "0.2.0"
