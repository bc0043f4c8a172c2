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
