"""Measured data: fempic's measured-data CSV and PIVlab's ASCII chart export.

The CSV (docs/data-formats.md): `# key = value` comment lines for scalar metadata, one header
row, then rows; required columns y, x, vy (m, m/s), optional vx, vy_err, vx_err, z, and any
other column is kept.  profiles.csv from `fempic run` is written in the same format, so a run's
output reads back as measured data.  PIVlab exports (one file per frame pair) are read, averaged
over frames ignoring NaN and turned into fempic's frame: x lateral from the channel centre line,
y up from the channel bottom (the image's y runs downward).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

REQUIRED = ("y", "x", "vy")
KNOWN = REQUIRED + ("vx", "vy_err", "vx_err", "z")


class MeasuredDataError(ValueError):
    """A measured-data or PIVlab file that cannot be read; the message names file, line, column."""


def _meta_value(text):
    """'261.0   (kg/(m^2 s))' -> 261.0; a value that is not a number stays a string."""
    text = text.strip()
    for candidate in (text, text.split()[0] if text else ""):
        try:
            return float(candidate)
        except ValueError:
            pass
    return text


@dataclass
class MeasuredData:
    """Time-averaged particle velocities at points (x, y) of lateral lines, plus metadata."""
    meta: dict
    columns: dict                     # name -> numpy array (float, or str for unknown text)
    path: str | None = dc_field(default=None)

    def __getitem__(self, name):
        return self.columns[name]

    y = property(lambda self: self.columns["y"], doc="heights of the samples, m")
    x = property(lambda self: self.columns["x"], doc="lateral positions, m")
    vy = property(lambda self: self.columns["vy"], doc="vertical particle velocity, m/s")
    mass_flux = property(lambda self: self._float("mass_flux"),
                         doc="apparent mass flux from '# mass_flux = ...', kg/(m^2 s), or None")
    mass_flux_err = property(lambda self: self._float("mass_flux_err"))
    averaging_time = property(lambda self: self._float("averaging_time"),
                              doc="the time the data were averaged over, s, from "
                                  "'# averaging_time = ...', or None")

    def _float(self, key):
        v = self.meta.get(key)
        return float(v) if isinstance(v, float) else None

    def lines(self):
        """[(y, {column: array sorted by x})] for each distinct y (within 1e-9 m), y ascending."""
        key = np.round(self.y / 1e-9).astype(np.int64)
        out = []
        for k in np.unique(key):
            idx = np.flatnonzero(key == k)
            idx = idx[np.argsort(self.x[idx], kind="stable")]
            out.append((float(self.y[idx[0]]), {n: c[idx] for n, c in self.columns.items()}))
        return out

    def write(self, path):
        write_measured(path, self.columns, self.meta)

    def moved_y(self, dy):
        """The same data with every y moved by dy (into another frame: the DEM's z = 0 is the
        slot, fempic's y = 0 the top of the discharge section, dy = -outlet_height)."""
        return MeasuredData(meta=dict(self.meta), columns={**self.columns, "y": self.y + dy},
                            path=self.path)


def _open(path):
    """A text file for reading, or MeasuredDataError naming it (missing, a directory, not
    text)."""
    try:
        fh = open(path, encoding="utf-8")
        fh.read(1 << 16)
        fh.seek(0)
        return fh
    except FileNotFoundError:
        raise MeasuredDataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise MeasuredDataError(f"{path}: is a directory, not a measured-data file") from None
    except UnicodeDecodeError:
        raise MeasuredDataError(f"{path}: not a text file (UTF-8 expected)") from None
    except OSError as e:
        raise MeasuredDataError(f"{path}: cannot be read ({e.strerror})") from None


def read_measured(path):
    """Read a measured-data CSV -> MeasuredData; MeasuredDataError names file, line and column."""
    path = str(path)
    meta, header, rows = {}, None, []
    with _open(path) as fh:
        try:
            lines = fh.read().splitlines()
        except UnicodeDecodeError:
            raise MeasuredDataError(f"{path}: not a text file (UTF-8 expected)") from None
    for lineno, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if "=" in line:
                key, value = line[1:].split("=", 1)
                meta[key.strip()] = _meta_value(value)
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            header, header_line = cells, lineno
            missing = [c for c in REQUIRED if c not in header]
            dup = sorted({c for c in header if header.count(c) > 1})
            if missing or dup:
                raise MeasuredDataError(
                    f"{path}:{lineno}: header {header}: " + (f"missing required column(s) "
                    f"{missing} (required: {', '.join(REQUIRED)})" if missing else
                    f"duplicate column(s) {dup}"))
        elif len(cells) != len(header):
            raise MeasuredDataError(f"{path}:{lineno}: {len(cells)} values, but the header "
                                    f"(line {header_line}) has {len(header)} columns")
        else:
            rows.append((lineno, cells))
    if header is None or not rows:
        raise MeasuredDataError(f"{path}: no {'header' if header is None else 'data'} rows")
    columns = {}
    for j, name in enumerate(header):
        try:
            columns[name] = np.array([float(r[j]) if r[j] else np.nan for _, r in rows])
        except ValueError:
            if name not in KNOWN:                       # unknown text columns are kept as text
                columns[name] = np.array([r[j] for _, r in rows])
                continue
            lineno, cells = next((n, r) for n, r in rows if not _is_number(r[j]))
            raise MeasuredDataError(f"{path}:{lineno}: column '{name}': {cells[j]!r} is not a "
                                    "number") from None
    for name in ("y", "x"):
        bad = np.flatnonzero(~np.isfinite(columns[name]))
        if bad.size:
            raise MeasuredDataError(f"{path}:{rows[bad[0]][0]}: column '{name}' must be a finite "
                                    "position in m")
    return MeasuredData(meta, columns, path)


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return s == ""


def _fmt(v):
    if isinstance(v, (float, np.floating)):
        return "nan" if math.isnan(v) else repr(float(v))
    return str(v)


def write_measured(path, columns, meta):
    """Write columns (name -> sequence; y, x, vy first) and `# key = value` meta as a CSV."""
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise ValueError(f"columns {list(columns)}: missing required {missing}")
    names = list(REQUIRED) + [n for n in columns if n not in REQUIRED]
    with open(path, "w", encoding="utf-8") as fh:
        for key, value in meta.items():
            if "\n" in str(value) or "=" in str(key):
                raise ValueError(f"meta {key!r} = {value!r}: keys without '=', values on one line")
            fh.write(f"# {key} = {_fmt(value)}\n")
        fh.write(",".join(names) + "\n")
        for i in range(len(columns["y"])):
            fh.write(",".join(_fmt(columns[n][i]) for n in names) + "\n")


def write_profiles_csv(path, rows, meta):
    """profiles.csv from ProfileSampler.result() rows; meta must hold mass_flux (kg/(m^2 s))."""
    if "mass_flux" not in meta:
        raise ValueError(f"meta keys {list(meta)}: profiles.csv needs 'mass_flux'")
    if not rows:
        raise ValueError("rows is empty: no profile bins to write")
    names = list(dict.fromkeys(k for r in rows for k in r))
    write_measured(path, {n: [r.get(n, float("nan")) for r in rows] for n in names}, meta)


# ---------------------------------------------------------------- PIVlab ASCII chart export
_FACTOR = {"xy": r"conversion factor xy \(px\s*->\s*m\):\s*([-+0-9.eE]+)",
           "uv": r"conversion factor uv \(px/frame\s*->\s*m/s\):\s*([-+0-9.eE]+)"}
_SCALES = {"m": 1.0, "mm": 1e-3, "px": None}    # position units; None: uncalibrated
_VSCALES = {"m/s": 1.0, "mm/s": 1e-3, "px/frame": None}


def read_pivlab_file(path):
    """One PIVlab export -> {names, units, data (n, ncol), xy_factor, uv_factor, delimiter}."""
    path = str(path)
    with _open(path) as fh:
        head = [fh.readline().rstrip("\r\n") for _ in range(3)]
    if not head[0].startswith("PIVlab"):
        raise MeasuredDataError(f"{path}:1: not a PIVlab ASCII chart export (title "
                                f"{head[0][:60]!r}, expected 'PIVlab by W.Th. & E.J.S., ...')")
    factors = {}
    for k, pattern in _FACTOR.items():
        m = re.search(pattern, head[1])
        factors[k] = float(m.group(1)) if m else None
    delim = "," if "," in head[2] else "\t" if "\t" in head[2] else None
    if delim:
        parts = [re.match(r"^\s*(.*?)\s*(?:\[(.*)\])?\s*$", c).groups()
                 for c in head[2].split(delim)]
    else:
        parts = re.findall(r"([^\[\]]+?)\s*\[([^\]]*)\]", head[2])
    names = [p[0].strip().lower() for p in parts]
    units = [(p[1] or "").strip() for p in parts]
    for need in ("x", "y", "u", "v"):
        if need not in names:
            raise MeasuredDataError(f"{path}:3: no column '{need}' in {head[2]!r}")
    try:
        data = np.loadtxt(path, delimiter=delim, skiprows=3, ndmin=2)
    except ValueError:
        _raise_bad_row(path, delim, names)
    if data.size == 0:
        raise MeasuredDataError(f"{path}: no data rows after the 3 header lines")
    if data.shape[1] != len(names):
        raise MeasuredDataError(f"{path}:4: {data.shape[1]} values per row, {len(names)} columns "
                                "in the header")
    for need in ("x", "y"):            # velocities may be NaN (masked vectors), positions not
        bad = np.flatnonzero(~np.isfinite(data[:, names.index(need)]))
        if bad.size:
            raise MeasuredDataError(f"{path}:{_data_line(path, bad[0])}: column '{need}': "
                                    f"{data[bad[0], names.index(need)]!r} is not a finite "
                                    "position")
    return dict(names=names, units=units, data=data, delimiter=delim, **factors)


def _data_line(path, row):
    """The line number of data row `row` (0-based; blank lines skipped) of a PIVlab file."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        k = -1
        for lineno, line in enumerate(fh, 1):
            if lineno > 3 and line.strip():
                k += 1
                if k == row:
                    return lineno
    return 4 + row


def _raise_bad_row(path, delim, names):
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            if lineno <= 3 or not line.strip():
                continue
            cells = line.strip().split(delim)
            if len(cells) != len(names):
                raise MeasuredDataError(f"{path}:{lineno}: {len(cells)} values, {len(names)} "
                                        "columns in the header") from None
            for name, c in zip(names, cells):
                if not _is_number(c):
                    raise MeasuredDataError(f"{path}:{lineno}: column '{name}': {c!r} is not a "
                                            "number") from None
    raise MeasuredDataError(f"{path}: unreadable data rows") from None


def _unit_scale(path, unit, table, given, from_frame, what, flag):
    """The factor to SI of one PIVlab column unit: the unit's own ([m], [mm], [m/s], [mm/s]),
    a factor given explicitly, or, for uncalibrated [px] / [px/frame] data, the FRAME line's
    conversion factor when the export was calibrated (a factor of 1 or none means it was not:
    the data are refused unless the factor is given)."""
    if unit not in table:
        raise MeasuredDataError(f"{path}:3: {what} unit [{unit}]; allowed: "
                                f"{', '.join(table)}")
    if given is not None:
        if not (math.isfinite(given) and given > 0):
            raise MeasuredDataError(f"{path}: {flag.split('(')[-1].rstrip(')')} gives a factor "
                                    f"{given!r}; it must be a finite number > 0")
        return float(given)
    if table[unit] is not None:
        return table[unit]
    if from_frame is None or from_frame == 1.0:
        raise MeasuredDataError(
            f"{path}:2: [{unit}] data from an uncalibrated export (conversion factor {what} = "
            f"{from_frame}); give {flag}")
    return from_frame


def read_pivlab(paths, offset=(0.0, 0.0), scale=None, flip_y=True, px_per_frame_to_m_s=None,
                frame_dt=None):
    """PIVlab exports (one per frame pair) -> time-averaged field in fempic's frame.

    x_rig = x0 + s x_file, y_rig = y0 - s y_file (flip_y; image y runs down) or y0 + s y_file;
    vx = c u, vy = -c v (flip_y) or c v.  offset = (x0, y0): rig position of the file's origin
    (for [px] data the image's top-left corner).  s = `scale` (m per position unit; default 1
    for [m], the FRAME line's xy factor for [px]); c = `px_per_frame_to_m_s`, else s / frame_dt,
    else the FRAME line's uv factor, for [px/frame] velocities (1 for [m/s]).  The field is the
    mean over frames ignoring NaN.  Returns {x, y (ascending), vx, vy (ny, nx), n_valid,
    n_frames, frames_vx, frames_vy (n_frames, ny, nx), cell, extra: {column: mean}, meta}.
    """
    paths = [str(paths)] if isinstance(paths, (str, Path)) else [str(p) for p in paths]
    if not paths:
        raise ValueError("paths is empty: give at least one PIVlab file")
    frames, grid = [], None
    for p in paths:
        f = read_pivlab_file(p)
        col = {n: f["data"][:, i] for i, n in enumerate(f["names"])}
        s = _unit_scale(p, f["units"][f["names"].index("x")], _SCALES, scale, f["xy"], "xy",
                        "the image scale (--piv-scale, metres per pixel)")
        c = _unit_scale(p, f["units"][f["names"].index("u")], _VSCALES,
                        px_per_frame_to_m_s if px_per_frame_to_m_s is not None else
                        (s / frame_dt if frame_dt else None), f["uv"], "uv",
                        "the image scale and the frame interval (--piv-scale, --piv-frame-dt)")
        sy = -1.0 if flip_y else 1.0
        X, Y = offset[0] + s * col["x"], offset[1] + sy * s * col["y"]
        if grid is None:
            xs, ys = np.unique(np.round(X, 12)), np.unique(np.round(Y, 12))
            grid = (xs, ys, X, Y)
        elif X.shape != grid[2].shape or not (np.allclose(X, grid[2]) and np.allclose(Y, grid[3])):
            raise MeasuredDataError(f"{p}: its vector grid differs from {paths[0]}'s")
        ix, iy = (np.searchsorted(g, np.round(a, 12)) for g, a in zip(grid[:2], (X, Y)))
        values = {"vx": c * col["u"], "vy": sy * c * col["v"]}
        values.update({n: col[n] for n in col if n not in ("x", "y", "u", "v")})
        frame = {}
        for n, val in values.items():
            frame[n] = np.full((grid[1].size, grid[0].size), np.nan)
            frame[n][iy, ix] = val
        frames.append(frame)
    xs, ys = grid[0], grid[1]
    if xs.size < 2:
        raise MeasuredDataError(f"{paths[0]}: the vectors lie on {xs.size} column (x = "
                                f"{xs[0]:.6g} m); the profiles' bins need a field at least 2 "
                                "columns wide")
    stack = {n: np.stack([fr[n] for fr in frames]) for n in frames[0]}
    n_valid = np.isfinite(stack["vy"]).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = {n: np.nansum(a, axis=0) / np.isfinite(a).sum(axis=0) for n, a in stack.items()}
    cell = tuple(float(np.median(np.diff(a))) if a.size > 1 else float("nan") for a in (xs, ys))
    return dict(x=xs, y=ys, vx=mean.pop("vx"), vy=mean.pop("vy"), n_valid=n_valid,
                n_frames=len(frames), frames_vx=stack["vx"], frames_vy=stack["vy"], cell=cell,
                extra=mean, meta=dict(source="PIVlab", files=len(paths), flip_y=bool(flip_y)))


def _bin_rows(a, onehot):
    """Mean of the finite values of rows (..., r, nx) per bin -> (..., nb), and their count."""
    cnt = np.isfinite(a).sum(axis=-2) @ onehot
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.nan_to_num(a).sum(axis=-2) @ onehot) / cnt, cnt


def pivlab_to_measured(field, lines_y, bin_width, band=None, x_range=None):
    """Lateral profiles from a read_pivlab field: bin means of the vectors at each line.

    A line y uses the grid rows with |y_row - y| <= band/2 (band default bin_width; else the
    nearest row if within one grid spacing).  Bins of bin_width centred in x_range (default the
    field's extent); vy, vx = mean of the time-averaged vectors in the bin; vy_err, vx_err = the
    frame-to-frame standard deviation of the bin mean over sqrt(frames) (NaN with one frame).
    Empty bins are left out.
    """
    band = bin_width if band is None else band
    xs, ys, (dx, dy) = np.asarray(field["x"]), np.asarray(field["y"]), field["cell"]
    x0, x1 = x_range if x_range is not None else (xs[0] - dx / 2, xs[-1] + dx / 2)
    nb = int(np.floor((x1 - x0) / bin_width + 1e-9))
    left = 0.5 * (x0 + x1) - 0.5 * nb * bin_width
    ib = np.floor((xs - left) / bin_width + 1e-9).astype(int)    # a vector on an edge: right bin
    onehot = (ib[:, None] == np.arange(nb)[None, :]).astype(float)     # (nx, nb)
    out = {k: [] for k in ("y", "x", "vy", "vx", "vy_err", "vx_err", "n_vectors")}
    for y in np.atleast_1d(lines_y):
        rows = np.flatnonzero(np.abs(ys - y) <= band / 2 + 1e-12)
        if rows.size == 0:
            rows = np.array([int(np.argmin(np.abs(ys - y)))])
            if abs(ys[rows[0]] - y) > (dy if ys.size > 1 else 0.0):
                raise MeasuredDataError(f"lines_y {y}: outside the PIV field (y from {ys[0]:.4g} "
                                 f"to {ys[-1]:.4g} m)")
        res = {}
        for comp in ("vy", "vx"):
            res[comp], cnt = _bin_rows(field[comp][rows], onehot)
            fb, _ = _bin_rows(field[f"frames_{comp}"][:, rows], onehot)      # (frames, nb)
            nf = np.isfinite(fb).sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                var = np.nansum((fb - np.nansum(fb, axis=0) / nf) ** 2, axis=0) / (nf - 1)
            res[comp + "_err"] = np.where(nf > 1, np.sqrt(var / np.maximum(nf, 1)), np.nan)
            res.setdefault("n_vectors", cnt.astype(int))
        keep = res["n_vectors"] > 0
        out["y"] += [float(y)] * int(keep.sum())
        out["x"] += list(left + (np.flatnonzero(keep) + 0.5) * bin_width)
        for k in ("vy", "vx", "vy_err", "vx_err", "n_vectors"):
            out[k] += list(res[k][keep])
    meta = dict(source="PIVlab", n_frames=int(field["n_frames"]), bin_width=float(bin_width))
    return MeasuredData(meta, {k: np.asarray(v) for k, v in out.items()})


def load_measured(paths, lines_y=None, bin_width=None, offset=None, scale=None, flip_y=True,
                  frame_dt=None):
    """A measured-data CSV, or PIVlab export(s) sampled at lines_y into bin_width bins.

    The kind is told by the first file's first line ('PIVlab ...' or not); one CSV at a time.
    """
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    with _open(paths[0]) as fh:
        is_piv = fh.readline().startswith("PIVlab")
    if not is_piv:
        if len(paths) != 1:
            raise MeasuredDataError(f"--measured {' '.join(map(str, paths))}: give one CSV (or "
                                    "PIVlab files)")
        return read_measured(paths[0])
    if lines_y is None or bin_width is None:
        raise MeasuredDataError("PIVlab data need lines_y and bin_width (observe.lines_y, "
                                ".bin_width)")
    field = read_pivlab(paths, offset=offset or (0.0, 0.0), scale=scale, flip_y=flip_y,
                        frame_dt=frame_dt)
    try:
        return pivlab_to_measured(field, lines_y, bin_width)
    except MeasuredDataError as e:
        raise MeasuredDataError(f"{paths[0]}: {e} (in rig coordinates: --piv-offset X0,Y0 "
                                "places the image, --piv-flip-y/--no-piv-flip-y its y)") from None
