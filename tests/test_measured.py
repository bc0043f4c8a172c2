"""Measured-data CSV round trip and errors; PIVlab exports read back to the known field."""
import numpy as np
import pytest

from fempic.observe.measured import (MeasuredDataError, load_measured, pivlab_to_measured,
                                     read_measured, read_pivlab, write_profiles_csv)
from fempic.observe.observables import ProfileSampler

W = 0.16
X0, Y0 = -0.08, 0.30               # rig position of the image's top-left corner / file origin


def vx_rig(X, Y):
    return 0.01 * X / W + 0.002 * Y


def vy_rig(X, Y):
    return -0.1 * (1 + 0.5 * np.cos(np.pi * X / W)) * (1 + Y)


def write_pivlab(path, X, Y, vx, vy, *, delim=",", calibrated=True, s_xy=1e-4, c_uv=0.1,
                 nan=None, frame_factors=None):
    """A PIVlab-style ASCII chart export of a rig-frame field on grid X, Y (nx, ny) (column by
    column, image y downward), in [m] and [m/s] or, uncalibrated, in [px] and [px/frame] at
    s_xy m/px and c_uv (m/s)/(px/frame), which the FRAME line states unless frame_factors
    overrides them.  Adds vorticity and vector-type columns."""
    fx, fu = frame_factors or ((s_xy, c_uv) if not calibrated else (1e-4, 0.1))
    xf, yf, u, v = X - X0, Y0 - Y, vx, -vy                   # image frame: y down
    units = ("m", "m/s")
    if not calibrated:
        xf, yf, u, v, units = xf / s_xy, yf / s_xy, u / c_uv, v / c_uv, ("px", "px/frame")
    if nan is not None:
        u, v = np.where(nan, np.nan, u), np.where(nan, np.nan, v)
    names = [f"x [{units[0]}]", f"y [{units[0]}]", f"u [{units[1]}]", f"v [{units[1]}]",
             "vorticity [1/frame]", "vector type [-]"]
    with open(path, "w") as fh:
        fh.write("PIVlab by W.Th. & E.J.S., ASCII chart output - 01-Jan-2022 12:00:00\n")
        fh.write(f"FRAME: 1, filenames: A: img_0001.tif & B: img_0002.tif, conversion factor xy "
                 f"(px -> m): {fx}, conversion factor uv (px/frame -> m/s): {fu}\n")
        fh.write(delim.join(names) + "\n")
        for i in range(X.shape[0]):                            # column by column
            for j in range(X.shape[1]):
                vals = [xf[i, j], yf[i, j], u[i, j], v[i, j], 0.5, 1]
                fh.write(delim.join("NaN" if np.isnan(a) else repr(float(a)) for a in vals) + "\n")


def grid():
    xs = -0.075 + 0.0025 * np.arange(61)                      # 2.5 mm vectors, image coverage
    ys = 0.30 - 0.0025 * np.arange(40)                        # image rows, top to bottom
    return np.meshgrid(xs, ys, indexing="ij")                 # (nx, ny): column by column


@pytest.mark.parametrize("delim,calibrated,explicit", [(",", True, False), ("\t", False, False),
                                                       (" ", True, False), (",", False, True)])
def test_pivlab_recovers_field(tmp_path, delim, calibrated, explicit):
    """explicit: the FRAME line says 1 and 1; the scale (1e-4 m/px) and frame_dt (1e-3 s, so
    0.1 (m/s)/(px/frame)) are given to read_pivlab instead."""
    X, Y = grid()
    rng = np.random.default_rng(0)
    masks = [rng.random(X.shape) < 0.1 for _ in range(3)]
    masks[0][5, 7] = masks[1][5, 7] = masks[2][5, 7] = True  # missing in every frame
    paths = []
    for k, m in enumerate(masks):
        p = tmp_path / f"PIVlab_{k:04d}.txt"
        write_pivlab(p, X, Y, vx_rig(X, Y), vy_rig(X, Y), delim=delim, calibrated=calibrated,
                     nan=m, frame_factors=(1, 1) if explicit else None)
        paths.append(p)
    opts = dict(scale=1e-4, frame_dt=1e-3) if explicit else {}
    f = read_pivlab(paths, offset=(X0, Y0), **opts)
    FX, FY = np.meshgrid(f["x"], f["y"])
    assert f["vy"].shape == (40, 61) and np.allclose(f["x"], X[:, 0], rtol=0, atol=1e-12)
    assert np.allclose(f["y"], np.sort(Y[0]), rtol=0, atol=1e-12)
    ok = np.isfinite(f["vy"])
    # every frame carries the exact field where it has a vector, so the NaN-ignoring mean is it,
    # up to text round trip (repr is exact) and the px -> m products (a few ulp)
    all_missing = np.logical_and.reduce(masks)               # (5, 7) and any chance others
    assert (~ok).sum() == all_missing.sum() >= 1
    assert np.isnan(f["vy"][np.argmin(abs(f["y"] - Y[5, 7])), 5])
    assert np.allclose(f["vy"][ok], vy_rig(FX, FY)[ok], rtol=1e-12, atol=1e-15)
    assert np.allclose(f["vx"][ok], vx_rig(FX, FY)[ok], rtol=1e-12, atol=1e-15)
    assert f["n_valid"].max() == 3 and np.allclose(f["extra"]["vorticity"][ok], 0.5)


def test_pivlab_time_average_and_profiles(tmp_path):
    X, Y = grid()
    g = 0.02 * np.sin(40 * X)                                 # frame-to-frame fluctuation
    paths = [tmp_path / "a.txt", tmp_path / "b.txt"]
    write_pivlab(paths[0], X, Y, vx_rig(X, Y), vy_rig(X, Y) + g)
    write_pivlab(paths[1], X, Y, vx_rig(X, Y), vy_rig(X, Y) - g)
    f = read_pivlab(paths, offset=(X0, Y0))
    FX, FY = np.meshgrid(f["x"], f["y"])
    assert np.allclose(f["vy"], vy_rig(FX, FY), rtol=1e-12, atol=1e-15)    # (f+g + f-g)/2
    md = pivlab_to_measured(f, [0.25], bin_width=0.005, x_range=(-0.08, 0.08))
    (y, line), = md.lines()
    # row y = 0.25 is on the grid; band 5 mm takes rows 0.2475, 0.25, 0.2525; bin [a, a+5 mm)
    # holds the vectors at a and a + 2.5 mm.  Reference: the mean of the exact field there.
    for xc, vy, err in zip(line["x"], line["vy"], line["vy_err"]):
        px = X[:, 0][(X[:, 0] >= xc - 0.0025 - 1e-12) & (X[:, 0] < xc + 0.0025 - 1e-12)]
        PX, PY = np.meshgrid(px, [0.2475, 0.25, 0.2525])
        assert vy == pytest.approx(vy_rig(PX, PY).mean(), rel=1e-12)
        # two frames f +- g: std (ddof 1) of the bin mean is sqrt(2) |mean g|, over sqrt(2)
        assert err == pytest.approx(abs(np.mean(0.02 * np.sin(40 * px))), rel=1e-9, abs=1e-15)
    # 32 bins over [-0.08, 0.08]; the first, [-0.08, -0.075), holds no vector
    assert y == 0.25 and line["x"].size == 31
    # load_measured recognises the PIVlab files and samples them the same way
    again = load_measured(paths, [0.25], 0.005, offset=(X0, Y0)).lines()[0][1]
    ref = pivlab_to_measured(f, [0.25], 0.005).lines()[0][1]
    assert all(np.array_equal(again[k], ref[k], equal_nan=True) for k in ref)


def test_profiles_csv_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    ps = ProfileSampler([0.05, 0.085], 0.002, 0.04, 0.015)
    for s in range(3):
        x = rng.uniform([-0.02, 0.048], [0.02, 0.052], (500, 2))
        ps.add(x, rng.normal(size=(500, 2)), np.full(500, 1e-9), t=s)
    rows = ps.result()
    path = tmp_path / "profiles.csv"
    write_profiles_csv(path, rows, {"mass_flux": 261.25, "mass_flux_err": 4.5, "case": "small"})
    md = load_measured(path)
    assert md.mass_flux == 261.25 and md.mass_flux_err == 4.5 and md.meta["case"] == "small"
    for key in ("y", "x", "vy", "vx", "eps_p", "vy_std", "n_samples"):
        assert np.array_equal(md[key], [r[key] for r in rows], equal_nan=True), key
    lines = md.lines()
    assert [y for y, _ in lines] == [0.05, 0.085] and np.all(np.isnan(lines[1][1]["vy"]))
    assert np.all(np.diff(lines[0][1]["x"]) > 0)


def test_measured_csv_reading_and_errors(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("# mass_flux = 261.0            (kg/(m^2 s), optional)\n# source = rig\n"
                 "# averaging_time = 10   (s)\n"
                 "y,x,vy,vy_err,note\n0.200,-0.0750,-0.1512,0.0040,edge\n"
                 "0.200,-0.0700,-0.1620,,mid\n")
    md = read_measured(p)
    assert md.mass_flux == 261.0 and md.mass_flux_err is None and md.meta["source"] == "rig"
    assert md.averaging_time == 10.0
    assert np.isnan(md["vy_err"][1]) and list(md["note"]) == ["edge", "mid"]
    p.write_text("# c\ny,x,vx\n0.2,0.0,0.1\n")
    with pytest.raises(MeasuredDataError, match=r"m\.csv:2: .*missing required column.*'vy'"):
        read_measured(p)
    p.write_text("y,x,vy\n0.2,0.0,-0.1\n0.2,0.005,fast\n")
    with pytest.raises(MeasuredDataError, match=r"m\.csv:3: column 'vy': 'fast' is not a number"):
        read_measured(p)
    p.write_text("y,x,vy\n0.2,0.0\n")
    with pytest.raises(MeasuredDataError, match=r"m\.csv:2: 2 values.*3 columns"):
        read_measured(p)
    q = tmp_path / "bad.txt"
    q.write_text("PIVlab by W.Th. & E.J.S., ASCII chart output - x\nFRAME: 1\nx [m],y [m],u [m/s],"
                 "v [m/s]\n0,0,1,1\n0,0.1,oops,1\n")
    with pytest.raises(MeasuredDataError, match=r"bad\.txt:5: column 'u': 'oops'"):
        read_pivlab([q])
    q.write_text("PIVlab by W.Th. & E.J.S., ASCII chart output - x\nFRAME: 1\nx [px],y [px],"
                 "u [px/frame],v [px/frame]\n0,0,1,1\n")
    with pytest.raises(MeasuredDataError, match=r"bad\.txt:2: \[px\] data from an uncalibrated "
                                                r"export .*--piv-scale"):
        read_pivlab([q])
    for missing in (tmp_path / "none.csv", tmp_path):
        with pytest.raises(MeasuredDataError, match="no such file|is a directory"):
            load_measured([missing])
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(MeasuredDataError, match="not a text file"):
        read_measured(binary)


def test_uncalibrated_pivlab_needs_scale_and_frame_interval(tmp_path):
    """A [px] / [px/frame] export whose FRAME line says 1 (PIVlab's uncalibrated default) is
    refused unless the scale and the frame interval are given; then it is read in SI: a
    velocity of 10 px/frame at 1e-4 m/px and 1e-3 s between frames is 1 m/s."""
    q = tmp_path / "px.txt"
    q.write_text("PIVlab by W.Th. & E.J.S., ASCII chart output - x\nFRAME: 1, filenames: A: a & "
                 "B: b, conversion factor xy (px -> m): 1, conversion factor uv (px/frame -> "
                 "m/s): 1\nx [px],y [px],u [px/frame],v [px/frame]\n0,0,10,-10\n100,0,10,-10\n")
    with pytest.raises(MeasuredDataError, match="uncalibrated export .*xy = 1.0"):
        read_pivlab([q])
    with pytest.raises(MeasuredDataError, match="uncalibrated export .*uv = 1.0.*--piv-frame-dt"):
        read_pivlab([q], scale=1e-4)
    f = read_pivlab([q], scale=1e-4, frame_dt=1e-3)
    np.testing.assert_allclose(f["vx"], 1.0, rtol=1e-12)
    np.testing.assert_allclose(f["vy"], 1.0, rtol=1e-12)      # image v down, flip_y: rig up
    np.testing.assert_allclose(f["x"], [0.0, 0.01], atol=1e-15)


def test_pivlab_in_mm_is_read_in_si(tmp_path):
    """[mm] positions and [mm/s] velocities: 1e-3 of the number in m and m/s."""
    q = tmp_path / "mm.txt"
    q.write_text("PIVlab by W.Th. & E.J.S., ASCII chart output - x\nFRAME: 1\nx [mm],y [mm],"
                 "u [mm/s],v [mm/s]\n0,0,20,30\n5,0,20,30\n")
    f = read_pivlab([q], flip_y=False)
    np.testing.assert_allclose(f["x"], [0.0, 0.005], atol=1e-15)
    np.testing.assert_allclose(f["vx"], 0.02, rtol=1e-12)
    np.testing.assert_allclose(f["vy"], 0.03, rtol=1e-12)
