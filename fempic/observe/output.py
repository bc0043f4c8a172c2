"""Outputs a user can open: XDMF for ParaView (gas fields; parcels as point clouds), JSON.

- `fields.xdmf`: gas velocity (interpolated to P1, since XDMF writes vertex values only),
  gas pressure, eps_p and the packing stress, one snapshot every `output.every` seconds.
- `parcels.xdmf` (+ .h5): the parcels as a point cloud with velocity, diameter and id, written
  through meshio's XDMF time-series writer on rank 0 (parcels gathered from all ranks).
- `summary.json`: the run's figures (see docs/outputs.md).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fempic.fem import compat


class FieldWriter:
    """Gas and particle fields on the mesh, XDMF time series for ParaView."""

    def __init__(self, path, mesh, functions):
        self.mesh = mesh
        self.file = compat.xdmf_file(mesh.comm, path, "w")
        self.file.write_mesh(mesh)
        self.functions = {}
        for name, f in functions.items():
            if compat.element_info(f.function_space)[1] != 1:
                shape = f.ufl_shape
                P1 = compat.vector_space(mesh, 1) if shape else compat.scalar_space(mesh, 1)
                g = compat.dolfinx.fem.Function(P1)
                self.functions[name] = (f, g)
            else:
                self.functions[name] = (f, None)

    def write(self, t):
        for name, (f, g) in self.functions.items():
            out = f
            if g is not None:
                g.interpolate(f)
                out = g
            out.name = name
            self.file.write_function(out, t)

    def close(self):
        self.file.close()


class ParcelWriter:
    """Parcels as point clouds, one XDMF file per snapshot (ParaView opens the numbered series).

    meshio's time-series writer assumes one fixed mesh; parcels come and go, so every snapshot
    is its own small XDMF/HDF5 pair, written by rank 0 with the parcels gathered from all ranks.
    """

    def __init__(self, directory, comm):
        self.comm = comm
        self.dir = Path(directory)
        self.count = 0
        if comm.rank == 0:
            self.dir.mkdir(parents=True, exist_ok=True)

    def write(self, t, x, v, d, ids):
        parts = self.comm.gather((x, v, d, ids), root=0)
        if self.comm.rank == 0:
            import meshio
            x, v, d, ids = (np.concatenate([p[k] for p in parts]) for k in range(4))
            pts = np.zeros((x.shape[0], 3))
            pts[:, : x.shape[1]] = x
            vel = np.zeros((x.shape[0], 3))
            vel[:, : v.shape[1]] = v
            mesh = meshio.Mesh(pts, [("vertex", np.arange(x.shape[0]).reshape(-1, 1))],
                               point_data={"velocity": vel, "diameter": d,
                                           "id": ids.astype(np.float64)})
            path = self.dir / f"parcels_{self.count:05d}.xdmf"
            meshio.write(path, mesh)
        self.count += 1

    def close(self):
        pass


def write_json(path, data):
    """Write a JSON file (numpy scalars and arrays converted)."""
    def conv(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o)}")
    Path(path).write_text(json.dumps(data, indent=2, default=conv, allow_nan=True) + "\n")
