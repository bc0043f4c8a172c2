"""Solver health: how every solve of a run converged, counted per step.

Each solver of the coupled step reports after each solve whether it converged, its iteration
count and whether it stopped at its iteration limit, and its residual (relative to its own
tolerance's scale): the gas KSPs (momentum, pressure, correction), the packing's Newton, the
frictional stress's iterations.  `SolverHealth.summary()` is summary.json's ``solver`` entry:
per solver the steps it ran, the steps it failed (did not converge), the steps it stopped at
its iteration limit, and its worst residual.
"""
from __future__ import annotations

import math

__all__ = ["SolverHealth"]


class SolverHealth:
    """Per solver: steps, failed_steps, max_iterations_hit, worst_residual; and what failed in
    the step being made (`failed_now`)."""

    def __init__(self):
        self.solvers: dict[str, dict] = {}
        self.failed_now: list[str] = []

    def start_step(self):
        self.failed_now = []

    def record(self, name, converged, hit_max_iterations=False, residual=float("nan")):
        s = self.solvers.setdefault(name, dict(steps=0, failed_steps=0, max_iterations_hit=0,
                                               worst_residual=0.0))
        s["steps"] += 1
        if not converged:
            s["failed_steps"] += 1
            self.failed_now.append(f"{name} (residual {residual:.3g})")
        if hit_max_iterations:
            s["max_iterations_hit"] += 1
        if math.isfinite(residual):
            s["worst_residual"] = max(s["worst_residual"], float(residual))

    def summary(self) -> dict:
        return {k: dict(v) for k, v in sorted(self.solvers.items())}

    def state(self) -> dict:
        import numpy as np
        names = sorted(self.solvers)
        return {"health.names": np.array(names, dtype="U32"),
                "health.values": np.array([[self.solvers[n][k] for k in
                                            ("steps", "failed_steps", "max_iterations_hit",
                                             "worst_residual")] for n in names],
                                          dtype=float).reshape(-1, 4)}

    def load_state(self, state) -> None:
        self.solvers = {}
        for n, (st, f, m, w) in zip(state["health.names"], state["health.values"]):
            self.solvers[str(n)] = dict(steps=int(st), failed_steps=int(f),
                                        max_iterations_hit=int(m), worst_residual=float(w))
