"""`mpirun -n N` of a command from a test (skipped where there is no mpirun)."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def mpirun(args, n=2, timeout=600):
    """subprocess.run of `mpirun -n n` args (as root allowed, oversubscribed), from the
    repository's root, output captured as text."""
    exe = shutil.which("mpirun")
    if exe is None:
        pytest.skip("mpirun not found")
    return subprocess.run([exe, "--allow-run-as-root", "--oversubscribe", "-n", str(n),
                           *map(str, args)], cwd=ROOT, env=dict(os.environ),
                          capture_output=True, text=True, timeout=timeout)
