"""Checkpoints: a run killed with SIGKILL and resumed ends bit for bit where the uninterrupted run ends;
checkpoints of another format version or another run are refused (module vsph_jax.checkpoint)."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import checkpoint as ck
from vsph_jax import cli, driver, scenes
from vsph_jax.io import _jsonable
from vsph_jax.neighbors import neighbor_search, restore, snapshot

KILL_RUN = dict(dx=0.1, t_end=0.3, frame_interval=0.05)  # 6 chunks of 107 steps, ~1 s of stepping on 2 cores


def _frames(folder):
    out = {}
    for path in sorted((folder / "frames").glob("frame_*.npz")):
        with np.load(path) as f:
            out[int(path.stem.split("_")[1])] = {k: f[k] for k in f.files}
    return out


def test_sigkill_then_resume_equals_uninterrupted_run_bit_for_bit(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "dam_break", "--dx", str(KILL_RUN["dx"]), "--t-end", str(KILL_RUN["t_end"]), "--frame-interval",
            str(KILL_RUN["frame_interval"]), "--dtype", "float64", "--no-vtk", "--no-progress",
            "--checkpoint-every", "1", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "vsph_jax.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.npz").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    stderr = proc.communicate(timeout=60)[1]
    assert proc.returncode == -signal.SIGKILL, f"the run ended before it could be killed: {stderr}"
    assert not (out / "summary.json").exists()
    killed_at = int(ck.load_checkpoint(out).state["step"])
    assert killed_at > 0

    # the reference: the same run, uninterrupted, through the library
    scene = dataclasses.replace(scenes.preset("dam_break"), **KILL_RUN)
    reference = {}
    result = driver.simulate(scenes.build(scene, dtype=jnp.float64), on_frame=lambda i, f: reference.update({i: f}))

    assert cli.main(["run", "--resume", str(out), "--no-progress", "--no-vtk"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["checkpoints"]["resumed_from"]["step"] == killed_at
    assert summary["steps"] == result.summary["steps"]
    assert summary["diagnostics"] == _jsonable(result.summary["diagnostics"])
    frames = _frames(out)
    assert sorted(frames) == sorted(reference)
    for i, frame in frames.items():
        for key in ("position", "velocity", "density", "pressure", "time", "dt"):
            np.testing.assert_array_equal(frame[key], reference[i][key], err_msg=f"frame {i} {key}")
    np.testing.assert_array_equal(frames[max(frames)]["position"], np.asarray(result.state.position))

    # a resume with another scene parameter or method is refused with one line, before any work
    capsys.readouterr()
    assert cli.main(["run", "dam_break", "--dx", "0.05", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "dx=0.1 there" in err and "dx=0.05 here" in err
    assert cli.main(["run", "--resume", str(out), "--method", "isph", "--no-progress"]) == 2
    assert "method='wcsph' there" in capsys.readouterr().err


@pytest.mark.slow  # ~20 s on 2 cores: two compiles of the projection step
def test_projection_resume_from_a_saved_file_is_bit_for_bit(tmp_path):
    scene = dataclasses.replace(scenes.preset("hydrostatic"), dx=0.1, t_end=0.15, frame_interval=0.05)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    saved = []
    result = driver.simulate(setup, method="isph", max_chunk=5, checkpoint_every=1, on_checkpoint=saved.append)
    folder = tmp_path
    assert len(saved) == result.summary["checkpoints"]["written"] == 2  # 3 chunks, none after the last
    path = ck.save_checkpoint(folder / ck.CHECKPOINT_NAME, saved[0])
    loaded = ck.load_checkpoint(folder)
    assert loaded.progress["counters"]["chunks"] == 1 and int(loaded.state["step"]) == result.summary["chunk_steps"]
    resumed = driver.simulate(setup, method="isph", max_chunk=5, checkpoint_every=1, resume=loaded)
    for name in ("position", "velocity", "pressure", "pressure_half", "time", "step"):
        np.testing.assert_array_equal(np.asarray(getattr(resumed.state, name)), np.asarray(getattr(result.state, name)),
                                      err_msg=name)
    assert resumed.summary["steps"] == result.summary["steps"]
    assert resumed.summary["diagnostics"] == result.summary["diagnostics"]
    assert not list(folder.glob(".*.tmp*")) and path.exists()


def test_incompatible_checkpoints_are_refused(tmp_path):
    """Refused before any work: another format version, another scene parameter, method or end time."""
    scene = dataclasses.replace(scenes.preset("hydrostatic"), dx=0.1, t_end=0.15, frame_interval=0.05)
    setup = scenes.build(scene, dtype=jnp.float64)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="sparse")
    nbrs = search.allocate(setup.state.position)
    config = driver.run_config(setup, "wcsph", 0.15, 0.05, "sparse", 400, 0.15, False, 4)
    plan = driver.plan_steps(0.15, setup.dt, 0.05)
    saved = ck.Checkpoint(state=driver._host_state(setup.state), neighbors=snapshot(nbrs), config=config,
                          progress={"plan": list(plan), "counters": {}, "history": []})
    path = ck.save_checkpoint(tmp_path / ck.CHECKPOINT_NAME, saved)
    loaded = ck.load_checkpoint(tmp_path)
    assert loaded.config == json.loads(json.dumps(config))
    np.testing.assert_array_equal(loaded.neighbors["idx"], np.asarray(nbrs.idx))
    restored = restore(search, loaded.neighbors)
    assert restored.max_occupancy == nbrs.max_occupancy and restored.idx.shape == nbrs.idx.shape
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"]))
    meta["format_version"] = ck.FORMAT_VERSION + 1
    arrays["meta"] = np.asarray(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ck.CheckpointError, match=f"format version {ck.FORMAT_VERSION + 1}"):
        ck.load_checkpoint(path)
    with pytest.raises(ck.CheckpointError, match="no checkpoint"):
        ck.load_checkpoint(tmp_path / "missing")
    other = scenes.build(dataclasses.replace(scene, viscosity=0.06), dtype=jnp.float64)
    with pytest.raises(ck.CheckpointError, match="viscosity=0.05 there, viscosity=0.06 here"):
        driver.simulate(other, resume=loaded)
    with pytest.raises(ck.CheckpointError, match="method='wcsph' there, method='isph' here"):
        driver.simulate(setup, method="isph", resume=loaded)
    with pytest.raises(ck.CheckpointError, match="t_end=0.15 there, t_end=0.3 here"):
        driver.simulate(setup, t_end=0.3, resume=loaded)
    with pytest.raises(ck.CheckpointError, match="dtype='float64' there, dtype='float32' here"):
        driver.simulate(scenes.build(scene, dtype=jnp.float32), resume=loaded)


def test_atomic_write_leaves_the_old_file_whole_when_writing_fails(tmp_path):
    from vsph_jax.io import atomic_write

    target = tmp_path / "f.txt"
    target.write_text("old")

    def torn(tmp):
        with open(tmp, "w") as fh:
            fh.write("half")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(target, torn)
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["f.txt"]
