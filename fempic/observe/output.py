"""Outputs a user can open: XDMF for ParaView (gas fields; parcels as point clouds), JSON.

- `fields.xdmf`: gas velocity (interpolated to P1, since XDMF writes vertex values only),
  gas pressure, eps_p and the packing stress, one snapshot every `output.every` seconds.
- `parcels.xdmf` (+ `parcels/rank<r>.h5`): the parcels as point clouds with velocity, diameter
  and id, one time series (a temporal collection; each snapshot has its own number of points).
  Each rank writes the parcels it holds into its own file; rank 0 writes the XDMF (per
  snapshot one grid per rank that holds parcels) from the ranks' parcel counts alone.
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
    """The parcels as one XDMF time series of point clouds, written by every rank for its own
    parcels.  Rank r writes parcels/rank<rrrr>.h5 (parcels/ beside parcels.xdmf): one group
    /t<k>/ per snapshot, its k-th, with the positions x (n, 3), velocities v (n, 3), diameters
    d (n,) and ids id (n,) of the parcels it holds then, and the time as the attribute t.
    Rank 0 writes parcels.xdmf: a temporal collection with, per snapshot, a spatial collection
    of one Polyvertex grid per rank that holds parcels then (a rank with none has its empty
    datasets in its file but no grid), each pointing at that rank's file.  ParaView opens
    parcels.xdmf and steps through the times.  No parcel leaves its rank: rank 0 gets each
    rank's group number and parcel count, after every rank has closed its file, so
    parcels.xdmf names written groups only; it is replaced whole (written beside it, then
    renamed).

    `resume` (a run continued from a checkpoint, on the same number of ranks): each rank drops
    from its file the snapshots after `t_resume` (they are redone), renumbers the others
    t0, t1, ... in time order and writes the next ones after them; rank 0 gets each rank's
    kept snapshots (time and parcel count) and writes parcels.xdmf anew from them."""

    def __init__(self, path, comm, resume=False, t_resume=None):
        import h5py
        self.comm = comm
        self.xdmf = Path(path)
        self.folder = self.xdmf.with_suffix("")
        self.h5 = self.folder / f"rank{comm.rank:04d}.h5"
        if comm.rank == 0:
            self.folder.mkdir(parents=True, exist_ok=True)
            if not resume:                        # another run's ranks beyond this one's
                for p in self.folder.glob("rank*.h5"):
                    if p.stem[4:].isdigit() and int(p.stem[4:]) >= comm.size:
                        p.unlink()
        comm.barrier()
        mine = []                                 # (t, number of parcels), the groups t0, t1...
        if resume and self.h5.exists():
            with h5py.File(self.h5, "a") as f:
                for key in [k for k, g in f.items() if t_resume is not None
                            and g.attrs["t"] > t_resume + 1e-12]:
                    del f[key]                    # written after the checkpoint: redone
                order = sorted(f.keys(), key=lambda k: f[k].attrs["t"])
                for i, k in enumerate(order):     # renumbered t0, t1, ... in time order
                    f.move(k, f"tmp{i}")
                for i in range(len(order)):
                    f.move(f"tmp{i}", f"t{i}")
                mine = [(float(f[f"t{i}"].attrs["t"]), int(f[f"t{i}/x"].shape[0]))
                        for i in range(len(order))]
        else:
            h5py.File(self.h5, "w").close()
        self.count = len(mine)                    # this rank's groups
        lists = comm.gather(mine, root=0)         # after every rank's pruning
        self.snapshots = {}                       # rank 0: t -> [(rank, group, parcels)]
        if comm.rank == 0:
            for r, snaps in enumerate(lists):
                for k, (t, n) in enumerate(snaps):
                    self.snapshots.setdefault(t, []).append((r, k, n))
            if resume:
                self._write_xdmf()

    def write(self, t, x, v, d, ids):
        """One snapshot at time t of this rank's parcels (every rank calls it)."""
        import h5py
        n = x.shape[0]
        pts = np.zeros((n, 3))
        pts[:, :x.shape[1]] = x
        vel = np.zeros((n, 3))
        vel[:, :v.shape[1]] = v
        k = self.count
        with h5py.File(self.h5, "a") as f:
            g = f.create_group(f"t{k}")
            g.attrs["t"] = float(t)
            g["x"], g["v"] = pts, vel
            g["d"], g["id"] = np.asarray(d, dtype=float), np.asarray(ids, dtype=np.int64)
        self.count += 1
        counts = self.comm.gather((k, n), root=0)  # once every rank's file is closed
        if self.comm.rank == 0:
            self.snapshots[float(t)] = [(r, kr, nr) for r, (kr, nr) in enumerate(counts)]
            self._write_xdmf()

    def _write_xdmf(self):
        folder = self.folder.name
        steps = []
        for t in sorted(self.snapshots):
            grids = []
            for r, k, n in self.snapshots[t]:
                if n == 0:
                    continue
                src = f"{folder}/rank{r:04d}.h5:/t{k}"
                grids.append(
                    f'        <Grid Name="rank{r:04d}" GridType="Uniform">\n'
                    f'          <Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>\n'
                    f'          <Geometry GeometryType="XYZ"><DataItem Dimensions="{n} 3" '
                    f'Format="HDF" NumberType="Float" Precision="8">{src}/x</DataItem>'
                    f'</Geometry>\n'
                    f'          <Attribute Name="velocity" AttributeType="Vector" Center="Node">'
                    f'<DataItem Dimensions="{n} 3" Format="HDF" NumberType="Float" '
                    f'Precision="8">{src}/v</DataItem></Attribute>\n'
                    f'          <Attribute Name="diameter" AttributeType="Scalar" Center="Node">'
                    f'<DataItem Dimensions="{n}" Format="HDF" NumberType="Float" Precision="8">'
                    f'{src}/d</DataItem></Attribute>\n'
                    f'          <Attribute Name="id" AttributeType="Scalar" Center="Node">'
                    f'<DataItem Dimensions="{n}" Format="HDF" NumberType="Int" Precision="8">'
                    f'{src}/id</DataItem></Attribute>\n'
                    f'        </Grid>\n')
            steps.append(
                f'      <Grid Name="parcels" GridType="Collection" CollectionType="Spatial">'
                f'<Time Value="{t!r}"/>\n' + "".join(grids) + '      </Grid>\n')
        text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n  <Domain>\n'
                '    <Grid Name="parcels" GridType="Collection" CollectionType="Temporal">\n'
                + "".join(steps) + '    </Grid>\n  </Domain>\n</Xdmf>\n')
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
