"""Bad input of every kind ends the command with exit status 2 and one message that names the
file, line, key or column, the value and what is allowed: never a traceback.  Under mpirun the
message is printed once (rank 0) and every rank exits."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fempic.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "demos" / "cases" / "cylinder_small.toml"


def _status(capsys, *argv):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def _pivlab(path, units=("m", "m/s"), factors=(1, 1)):
    path.write_text("PIVlab by W.Th. & E.J.S., ASCII chart output - x\n"
                    f"FRAME: 1, filenames: A: a & B: b, conversion factor xy (px -> m): "
                    f"{factors[0]}, conversion factor uv (px/frame -> m/s): {factors[1]}\n"
                    f"x [{units[0]}],y [{units[0]}],u [{units[1]}],v [{units[1]}]\n"
                    "0,0,0.1,0.2\n0.001,0,0.1,0.2\n")
    return path


@pytest.mark.parametrize("kind", ["csv_no_vy", "csv_text", "csv_missing", "pivlab_px"])
def test_bad_measured_data_exits_2_naming_the_file(capsys, tmp_path, kind):
    data = tmp_path / "d.csv"
    expect = {"csv_no_vy": ("y,x,vx\n0.05,0,0.1\n", "missing required column(s) ['vy']"),
              "csv_text": ("y,x,vy\n0.05,0,abc\n", "d.csv:2: column 'vy': 'abc' is not a number"),
              "csv_missing": (None, "d.csv: no such file"),
              "pivlab_px": ("pivlab", "[px] data from an uncalibrated export")}[kind]
    if expect[0] == "pivlab":
        _pivlab(data, units=("px", "px/frame"))
    elif expect[0] is not None:
        data.write_text(expect[0])
    code, err = _status(capsys, "compare", SMALL, "--measured", data, "--out", tmp_path / "o")
    assert code == 2 and expect[1] in err, err
    assert not (tmp_path / "o").exists()                  # nothing ran


@pytest.mark.parametrize("argv,message", [
    (["--set", "stress.p_s=-1"], "stress.p_s = -1.0: must be > 0"),
    (["--set", "frictional.model=mohr"], 'frictional.model = "mohr": must be one of'),
    (["--set", "nonsense"], "expected KEY=VALUE"),
])
def test_bad_case_values_exit_2(capsys, tmp_path, argv, message):
    code, err = _status(capsys, "run", SMALL, *argv, "--out", tmp_path / "o")
    assert code == 2 and message in err, err


def test_bad_case_file_exits_2(capsys, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[stress]\np_s = [1, 2\n")
    code, err = _status(capsys, "run", f)
    assert code == 2 and "c.toml" in err and "not valid TOML" in err
    f.write_bytes(b"\xff\xfe[stress]")
    code, err = _status(capsys, "run", f)
    assert code == 2 and "c.toml" in err


def test_bad_effect_candidates_and_hold_out_exit_2(capsys, tmp_path):
    code, err = _status(capsys, "synthesize", SMALL, "--effect", "moon_phase=3", "-o",
                        tmp_path / "x.csv")
    assert code == 2 and "--effect moon_phase=3: unknown effect; allowed: eps_cp" in err
    code, err = _status(capsys, "synthesize", SMALL, "--effect", "piv_scale=9", "-o",
                        tmp_path / "x.csv")
    assert code == 2 and "piv_scale=9: out of range" in err
    data = tmp_path / "d.csv"
    data.write_text("y,x,vy\n0.05,0,-0.2\n0.085,0,-0.2\n")
    code, err = _status(capsys, "diagnose", SMALL, "--measured", data, "--hold-out", "0.05,x",
                        "--out", tmp_path / "o")
    assert code == 2 and "'0.05,x': expected numbers" in err
    code, err = _status(capsys, "diagnose", SMALL, "--measured", data, "--candidates",
                        "p_s,gravity", "--out", tmp_path / "o")
    assert code == 2 and "--candidates gravity: unknown; allowed:" in err


def test_pivlab_y_flip_is_the_same_on_every_route(tmp_path, capsys):
    """One default for the image's y direction (down, as PIVlab's images are): read_pivlab,
    load_measured and the command line's --piv-flip-y (on unless --no-piv-flip-y) all give the
    rig's vy = -v_image."""
    from fempic.cli import build_parser, _measured_data
    from fempic.case import load_case
    from fempic.observe.measured import load_measured, read_pivlab
    f = _pivlab(tmp_path / "p.txt")
    assert np.allclose(read_pivlab([f])["vy"], -0.2)
    assert np.allclose(load_measured([f], [0.0], 0.002).vy, -0.2)
    for flag, vy in (([], -0.2), (["--no-piv-flip-y"], 0.2)):
        args = build_parser().parse_args(["compare", str(SMALL), "--measured", str(f), *flag])
        args.case = load_case(SMALL, ["observe.lines_y=[0.0]"])
        assert np.allclose(_measured_data(args).vy, vy)


@pytest.mark.mpi
def test_bad_input_under_mpirun_one_message_every_rank_exits(tmp_path):
    from _mpirun import mpirun
    r = mpirun([sys.executable, "-m", "fempic", "run", SMALL, "--set", "particles.eps_cp=1.5",
                "--out", tmp_path / "o"], timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.count("particles.eps_cp = 1.5: must be in (0, 1)") == 1, r.stderr
    assert "Traceback" not in r.stderr
