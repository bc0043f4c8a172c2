"""The errors fempic raises on purpose, each naming what went wrong and what is allowed.

They live in one leaf module so that every layer (case, registry, models, the step, the CLI)
can raise and catch them without importing the others.
"""
from __future__ import annotations


class CaseError(ValueError):
    """A case file, override or command-line value that cannot be used; the message names the
    key, the value and the rule, e.g. ``particles.eps_cp = 1.2: must be in (0, 1)``."""


class MassBalanceError(RuntimeError):
    """injected != inside + exited: a parcel was lost or duplicated."""


class SolverError(RuntimeError):
    """A solve that failed (a diverged gas KSP, or with --strict any solver that did not
    converge); the message names the step, the solver and its residual.  Exit status 3."""


class RunFailed(RuntimeError):
    """A study's run that failed twice (once more with another seed, fempic.study.runner): the
    message names the run directory and both failures.  A study reports it and goes on where
    it can (a sweep's value, a diagnosis' candidate); ``run_dir`` is the directory."""

    def __init__(self, message, run_dir=None):
        super().__init__(message)
        self.run_dir = run_dir


class RunInterrupted(RuntimeError):
    """SIGTERM or SIGINT during a run: a checkpoint and a partial summary were written.
    ``status`` is the exit status (143 for SIGTERM, 130 for SIGINT)."""

    def __init__(self, message, status):
        super().__init__(message)
        self.status = status
