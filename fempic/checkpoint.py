"""Checkpoints of a run: the whole state, written atomically, read back on the same ranks.

A checkpoint is a directory ``RUN/checkpoint/`` holding one ``rank<r>.npz`` per rank (that
rank's arrays: its parcels, its share of the gas fields, the random generators, the ledger,
...; fempic.simulation.Simulation.state and the run's observers) and ``checkpoint.json`` (the
step, the time, the rank count, the case as it ran, and per rank a fingerprint of its part of
the mesh).  It is written into ``checkpoint.tmp/`` (each file flushed to disk with fsync), which
then replaces the old checkpoint by a rename: a run killed while writing leaves the previous
checkpoint whole.

Reading checks that the checkpoint fits: the same rank count, the same mesh file (its sha256,
for a run from ``mesh.file``) and, on every rank, the same cells (the fingerprint), so that each
rank's arrays line up with its dofs.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from fempic.errors import CaseError

__all__ = ["write_checkpoint", "read_checkpoint", "read_meta", "mesh_fingerprint",
           "mesh_record", "file_sha256", "CHECKPOINT"]

CHECKPOINT = "checkpoint"


def mesh_fingerprint(mesh) -> list[float]:
    """(owned cells, nodes, sum and sum of squares of the node coordinates) of this rank's part:
    equal for two runs whose partitions agree."""
    x = mesh.geometry.x
    n_cells = mesh.topology.index_map(mesh.topology.dim).size_local
    return [float(n_cells), float(len(x)), float(x.sum()), float((x * x).sum())]


def file_sha256(path) -> str:
    """The sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def mesh_record(case, mesh, comm) -> dict:
    """Which mesh a run has (summary.json's provenance.mesh; collective): "source" "file" (the
    case's mesh.file, "file" its absolute path and "sha256" its bytes' hash) or "gmsh" (meshed
    at the start from the case's geometry and mesh sizes; file and sha256 None), the global
    numbers of cells and vertices, and each rank's :func:`mesh_fingerprint`."""
    path = case.mesh.file or None
    sha = comm.bcast(file_sha256(path) if path and comm.rank == 0 else None, root=0)
    tdim = mesh.topology.dim
    return {"source": "file" if path else "gmsh", "file": path, "sha256": sha,
            "cells": int(mesh.topology.index_map(tdim).size_global),
            "vertices": int(mesh.topology.index_map(0).size_global),
            "fingerprints": comm.allgather(mesh_fingerprint(mesh))}


def _fsync_write(path: Path, write) -> None:
    with open(path, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())


def write_checkpoint(run_dir, state: dict, meta: dict, comm) -> Path:
    """Write this rank's ``state`` (name -> array) and rank 0's ``meta`` (JSON-able) as the
    run's checkpoint; collective.  Returns the checkpoint directory."""
    run_dir = Path(run_dir)
    final, tmp, old = (run_dir / CHECKPOINT, run_dir / f"{CHECKPOINT}.tmp",
                       run_dir / f"{CHECKPOINT}.old")
    if comm.rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    comm.barrier()
    _fsync_write(tmp / f"rank{comm.rank}.npz", lambda fh: np.savez(fh, **state))
    prints = comm.gather(meta.get("fingerprint"), root=0)
    comm.barrier()
    if comm.rank == 0:
        info = dict(meta, ranks=comm.size, fingerprints=prints)
        info.pop("fingerprint", None)
        _fsync_write(tmp / "checkpoint.json",
                     lambda fh: fh.write(json.dumps(info, indent=1).encode()))
        if final.exists():
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    comm.barrier()
    return final


def read_meta(run_dir) -> dict:
    """The meta (checkpoint.json) of ``run_dir``'s checkpoint; CaseError when there is none."""
    meta_file = Path(run_dir) / CHECKPOINT / "checkpoint.json"
    if not meta_file.is_file():
        raise CaseError(f"--restart {run_dir}: no checkpoint there ({meta_file} is missing; a "
                        "run writes one with output.checkpoint_every > 0, at its end and on "
                        "SIGTERM/SIGINT)")
    return json.loads(meta_file.read_text())


def read_checkpoint(run_dir, comm, fingerprint, mesh=None) -> tuple[dict, dict]:
    """(this rank's state, the checkpoint's meta) of ``run_dir``'s checkpoint; CaseError when
    there is none, or when it was written on another number of ranks or another mesh (another
    mesh file: ``mesh``, the run's :func:`mesh_record`, and the checkpoint's differ in sha256)."""
    path = Path(run_dir) / CHECKPOINT
    meta = read_meta(run_dir)
    if meta["ranks"] != comm.size:
        raise CaseError(f"--restart {run_dir}: the checkpoint was written on {meta['ranks']} "
                        f"rank(s); run it on {meta['ranks']} (mpirun -n {meta['ranks']}), not "
                        f"{comm.size}")
    saved = meta.get("mesh") or {}
    if mesh is not None and saved.get("sha256") and mesh.get("sha256") and \
            saved["sha256"] != mesh["sha256"]:
        raise CaseError(f"--restart {run_dir}: mesh.file = {json.dumps(mesh['file'])} (sha256 "
                        f"{mesh['sha256'][:12]}...) is not the checkpoint's mesh, "
                        f"{json.dumps(saved.get('file'))} (sha256 {saved['sha256'][:12]}...); "
                        "a restart continues on the checkpoint's mesh")
    mine = meta["fingerprints"][comm.rank]
    ok = comm.allreduce(int(np.allclose(mine, fingerprint, rtol=1e-12, atol=0.0)))
    if ok != comm.size:
        raise CaseError(f"--restart {run_dir}: the mesh differs from the checkpoint's (another "
                        "geometry, mesh size, mesh file or partition)")
    with np.load(path / f"rank{comm.rank}.npz", allow_pickle=False) as data:
        state = {k: data[k] for k in data.files}
    return state, meta
