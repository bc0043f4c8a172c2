"""Outputs a user can open: XDMF for ParaView (gas fields; parcels as point clouds), JSON.

- `fields.xdmf`: gas velocity (interpolated to P1, since XDMF writes vertex values only),
  gas pressure, eps_p and the packing stress, one snapshot every `output.every` seconds.
- `parcels.xdmf` (+ .h5): the parcels as point clouds with velocity, diameter and id, one time
  series (a temporal collection; each snapshot has its own number of points), written on rank
  0 with the parcels gathered from all ranks.
- `summary.json`: the run's figures (see docs/outputs.md).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fempic.fem import compat


class FieldWriter:
    """Gas and particle fields on the mesh, XDMF time series for ParaView."""

    def __init__(self, path, mesh, functions, mode="w"):
        """mode "w": a new file with the mesh; "a": append snapshots to an existing one."""
        self.mesh = mesh
        self.file = compat.xdmf_file(mesh.comm, path, mode)
        if mode == "w":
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


class ParcelSeriesWriter:
    """The parcels as one XDMF time series of point clouds: parcels.xdmf (XML, a temporal
    collection with one grid per snapshot, each with its own number of points) and parcels.h5
    (the snapshots' positions, velocities, diameters and ids under /t<k>/).  ParaView opens
    parcels.xdmf and steps through the times.  Written by rank 0 with the parcels gathered
    from all ranks; `resume` appends to the files of a run continued from a checkpoint."""

    def __init__(self, path, comm, resume=False, t_resume=None):
        self.comm = comm
        self.xdmf = Path(path)
        self.h5 = self.xdmf.with_suffix(".h5")
        self.snapshots = []                       # (t, number of points)
        if comm.rank == 0:
            import h5py
            if resume and self.h5.exists():
                with h5py.File(self.h5, "a") as f:
                    for key in [k for k, g in f.items() if t_resume is not None
                                and g.attrs["t"] > t_resume + 1e-12]:
                        del f[key]                # written after the checkpoint: redone
                    self.snapshots = sorted(((float(g.attrs["t"]), int(g["x"].shape[0]))
                                             for g in f.values()), key=lambda s: s[0])
                self._renumber()
            else:
                h5py.File(self.h5, "w").close()

    def _renumber(self):
        """Snapshot groups named t0, t1, ... in time order (after pruning on resume)."""
        import h5py
        with h5py.File(self.h5, "a") as f:
            order = sorted(f.keys(), key=lambda k: f[k].attrs["t"])
            for i, k in enumerate(order):
                f.move(k, f"tmp{i}")
            for i in range(len(order)):
                f.move(f"tmp{i}", f"t{i}")

    def write(self, t, x, v, d, ids):
        parts = self.comm.gather((x, v, d, ids), root=0)
        if self.comm.rank != 0:
            return
        import h5py
        x, v, d, ids = (np.concatenate([p[k] for p in parts]) for k in range(4))
        pts = np.zeros((x.shape[0], 3))
        pts[:, :x.shape[1]] = x
        vel = np.zeros((x.shape[0], 3))
        vel[:, :v.shape[1]] = v
        k = len(self.snapshots)
        with h5py.File(self.h5, "a") as f:
            g = f.create_group(f"t{k}")
            g.attrs["t"] = float(t)
            g["x"], g["v"], g["d"], g["id"] = pts, vel, d, ids.astype(np.int64)
        self.snapshots.append((float(t), x.shape[0]))
        self._write_xdmf()

    def _write_xdmf(self):
        name = self.h5.name
        grids = []
        for k, (t, n) in enumerate(self.snapshots):
            grids.append(
                f'      <Grid Name="parcels" GridType="Uniform"><Time Value="{t!r}"/>\n'
                f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>\n'
                f'        <Geometry GeometryType="XYZ"><DataItem Dimensions="{n} 3" '
                f'Format="HDF" NumberType="Float" Precision="8">{name}:/t{k}/x</DataItem>'
                f'</Geometry>\n'
                f'        <Attribute Name="velocity" AttributeType="Vector" Center="Node">'
                f'<DataItem Dimensions="{n} 3" Format="HDF" NumberType="Float" Precision="8">'
                f'{name}:/t{k}/v</DataItem></Attribute>\n'
                f'        <Attribute Name="diameter" AttributeType="Scalar" Center="Node">'
                f'<DataItem Dimensions="{n}" Format="HDF" NumberType="Float" Precision="8">'
                f'{name}:/t{k}/d</DataItem></Attribute>\n'
                f'        <Attribute Name="id" AttributeType="Scalar" Center="Node">'
                f'<DataItem Dimensions="{n}" Format="HDF" NumberType="Int" Precision="8">'
                f'{name}:/t{k}/id</DataItem></Attribute>\n'
                f'      </Grid>')
        text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n  <Domain>\n'
                '    <Grid Name="parcels" GridType="Collection" CollectionType="Temporal">\n'
                + "\n".join(grids) + '\n    </Grid>\n  </Domain>\n</Xdmf>\n')
        tmp = self.xdmf.with_suffix(".xdmf.tmp")
        tmp.write_text(text)
        tmp.replace(self.xdmf)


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
