"""One smoke test per command of the ``vsph`` CLI (subprocesses, as a user runs it)."""
import json
import subprocess
import sys
import time

import numpy as np


def _vsph(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vsph_jax.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def test_help_is_fast():
    t0 = time.perf_counter()
    r = _vsph("--help")
    assert r.returncode == 0 and "run" in r.stdout
    assert time.perf_counter() - t0 < 10.0  # the brief's 2 s is for an installed entry point; loaded CI is slower


def test_list():
    r = _vsph("list")
    assert r.returncode == 0
    names = [line.split()[0] for line in r.stdout.strip().splitlines()]
    for expected in ("hydrostatic", "dam_break", "taylor_green", "poiseuille", "cavity_re100", "cavity_re1000",
                     "dam_break_3d", "dam_break_splishsplash"):
        assert expected in names


def test_run_writes_outputs(tmp_path):
    out = tmp_path / "run"
    # what an earlier, longer run left there: its later frames and failure frame go, its checkpoint stays
    (out / "frames").mkdir(parents=True)
    stale = [out / "frames" / "frame_00009.npz", out / "frames" / "frame_00009.vtu", out / "frames" / "last_good.npz"]
    for path in stale + [out / "checkpoint.npz", out / "frames" / "notes.txt"]:
        path.write_text("earlier run")
    (out / "summary.json").write_text(json.dumps({"scene": "dam_break", "method": "wcsph", "status": "ok"}))
    # a folder of the user's own (no run's summary there) keeps every file
    from vsph_jax.io import remove_run_outputs

    own = tmp_path / "own"
    (own / "frames").mkdir(parents=True)
    for path in (own / "final.png", own / "summary.json", own / "frames" / "frame_00001.npz"):
        path.write_text("the user's")
    assert remove_run_outputs(own) == [] and all(p.read_text() == "the user's" for p in own.rglob("*") if p.is_file())
    r = _vsph("run", "dam_break", "--dx", "0.1", "--t-end", "0.1", "--out", str(out), "--no-progress",
              "--frame-interval", "0.05")
    assert r.returncode == 0, r.stderr
    assert not any(path.exists() for path in stale)
    assert (out / "checkpoint.npz").read_text() == "earlier run" and (out / "frames" / "notes.txt").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["method"] == "wcsph" and summary["steps"] > 0
    assert summary["particles"]["fluid"] == 200
    frames = sorted((out / "frames").glob("*.npz"))
    assert len(frames) == 3
    with np.load(frames[-1]) as f:
        assert set(f.files) >= {"position", "velocity", "density", "pressure", "kind", "time"}
        assert abs(float(f["time"]) - 0.1) < 1e-6
    import meshio

    mesh = meshio.read(sorted((out / "frames").glob("*.vtu"))[-1])
    assert mesh.points.shape[0] == summary["particles"]["total"]
    assert (out / "final.png").stat().st_size > 1000


def test_debug_flag_before_or_after_the_command():
    from vsph_jax.cli import _parser

    assert _parser().parse_args(["run", "dam_break", "--debug"]).debug
    assert _parser().parse_args(["--debug", "run", "dam_break"]).debug
    assert _parser().parse_args(["--debug", "list"]).debug and _parser().parse_args(["list", "--debug"]).debug
    assert not _parser().parse_args(["run", "dam_break"]).debug


def test_run_bad_input_one_line_error(tmp_path):
    r = _vsph("run", "dam_break", "--set", "viscosty=0.1", "--out", str(tmp_path))
    assert r.returncode == 2
    assert "viscosty" in r.stderr and "viscosity" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = _vsph("run", "dam_break", "--dx", "-1", "--out", str(tmp_path))
    assert r.returncode == 2 and "dx=-1.0" in r.stderr and "Traceback" not in r.stderr


def test_run_cfl_plans_with_the_frame_interval(tmp_path):
    """--cfl: the frame interval is the ceiling of dt, each chunk a whole fraction of it."""
    out = tmp_path / "cfl"
    r = _vsph("run", "hydrostatic", "--method", "isph", "--dx", "0.1", "--t-end", "0.1", "--frame-interval", "0.05",
              "--cfl", "0.5", "--out", str(out), "--no-progress", "--no-vtk")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cfl"] == 0.5 and abs(summary["dt"] - 0.05) < 1e-12
    assert summary["dt_min"] < summary["dt"] and summary["steps"] == round(0.1 / summary["dt_min"])


def test_run_projection_with_compilation_cache(tmp_path):
    """--method isph runs and meets its solver tolerance; --compilation-cache DIR: the first run fills DIR with
    compiled executables, a second run of the same scene loads them and writes the same frames."""
    cache = tmp_path / "xla"
    finals = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        r = _vsph("run", "hydrostatic", "--method", "isph", "--dx", "0.1", "--t-end", "0.05", "--out", str(out),
                  "--no-progress", "--no-vtk", "--compilation-cache", str(cache))
        assert r.returncode == 0, r.stderr
        summary = json.loads((out / "summary.json").read_text())
        assert summary["method"] == "isph" and summary["status"] == "ok" and summary["steps"] > 0
        assert summary["diagnostics"]["solver_residual_max"] < 1e-3
        chunks = sorted(p.name for p in cache.iterdir() if p.name.startswith("jit_chunk"))
        if k == 0:
            entries = chunks
            assert entries, sorted(p.name for p in cache.iterdir())
        with np.load(sorted((out / "frames").glob("*.npz"))[-1]) as f:
            finals.append((f["position"].copy(), f["pressure"].copy()))
    # the step's chunk was loaded, not compiled under another key (small functions, whose compile time may cross
    # the cache's 0.5 s threshold on a loaded machine, can add entries: not compared)
    assert chunks == entries
    np.testing.assert_array_equal(finals[0][0], finals[1][0])
    np.testing.assert_array_equal(finals[0][1], finals[1][1])


def test_bad_input_through_the_cli(tmp_path, capsys):
    """Every bad-input case of issue 6, in-process (one line on stderr naming field and value, exit 2,
    no traceback); they fail before any run starts. The subprocess path is covered above."""
    from vsph_jax import cli

    blocker = tmp_path / "file"
    blocker.write_text("")
    nan_toml = tmp_path / "nan.toml"
    nan_toml.write_text('[scene]\nbase = "dam_break"\ndx = nan\n')
    empty = tmp_path / "empty.toml"
    empty.write_text('[scene]\nbase = "dam_break"\nfluid_blocks = []\n')
    outside = tmp_path / "outside.toml"
    outside.write_text('[scene]\nbase = "dam_break"\nfluid_blocks = [[[-0.5, 0], [1, 2]]]\n')
    out = str(tmp_path / "out")
    earlier = tmp_path / "out" / "frames" / "frame_00003.npz"  # an earlier run's output: bad input must not remove it
    earlier.parent.mkdir(parents=True)
    earlier.write_text("earlier run")
    cases = [
        (["dam_brake"], ["unknown scene 'dam_brake'", "did you mean 'dam_break'"]),
        (["dam_break", "--set", "viscosty=0.1"], ["'viscosty'", "did you mean 'viscosity'"]),
        (["dam_break", "--set", 'dx="fine"'], ["dx='fine'", "wrong type"]),
        (["dam_break", "--set", "no_slip=3"], ["no_slip=3", "true or false"]),
        (["dam_break", "--dx", "nan"], ["dx=nan", "finite number > 0"]),
        (["dam_break", "--set", "t_end=inf"], ["t_end=inf"]),
        ([str(nan_toml)], ["dx=nan"]),
        (["dam_break", "--dx", "0"], ["dx=0.0", "> 0"]),
        (["dam_break", "--set", "rest_density=-1"], ["rest_density=-1.0"]),
        (["dam_break", "--set", "dt=0"], ["dt=0.0"]),
        (["dam_break", "--t-end", "-1"], ["t_end=-1.0"]),
        (["dam_break", "--set", "viscosity=-0.1"], ["viscosity=-0.1", ">= 0"]),
        (["dam_break", "--set", "h_factor=2.5"], ["h_factor=2.5", "[1.0, 2.0]"]),
        ([str(outside)], ["fluid_blocks[0]", "inside the domain"]),
        ([str(empty)], ["fluid_blocks=()", "no fluid particles"]),
        (["dam_break", "--set", "dim=4"], ["dim=4", "2 or 3"]),
        (["dam_break", "--out", str(blocker / "run")], ["--out=", "cannot be written"]),
        (["dam_break", "--checkpoint-every", "0"], ["--checkpoint-every=0", ">= 1"]),
        (["dam_break", "--density-tolerance", "-1"], ["--density-tolerance=-1.0"]),
        (["dam_break", "--cfl", "0"], ["--cfl=0.0", "> 0"]),
        (["dam_break", "--cfl", "nan"], ["--cfl=nan"]),
        (["--resume", str(tmp_path / "nowhere")], ["no checkpoint at"]),
        ([], ["SCENE", "required"]),
    ]
    for args, expected in cases:
        code = cli.main(["run", *args, "--out", out, "--no-progress"] if "--out" not in args else ["run", *args])
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)
        assert earlier.exists(), args
        for text in expected:
            assert text in err, (args, text, err)
