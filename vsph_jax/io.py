"""Output: frames (.npz and VTK), the run summary (JSON), written atomically.

Contract: every file is written to a temporary name in the target folder and then
renamed, so a run killed at any moment leaves each file either whole or absent.
VTK files are VTU unstructured grids of vertex cells written by meshio (ParaView
and meshio read them); point data: velocity, density, pressure, kind.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_write", "write_frame", "write_summary", "read_frame", "check_output_dir"]

FRAME_FIELDS = ("position", "velocity", "density", "pressure", "kind", "time", "dt")


def check_output_dir(path) -> Path:
    """Create ``path`` and check that it can be written; a clear error otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".vsph_write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"output folder --out={str(path)!r} cannot be written: {err.strerror}; "
                         f"expected a folder that can be created and written") from None
    return path


def remove_run_outputs(out_dir) -> list[Path]:
    """Remove what an earlier run left in ``out_dir`` that a new run may not overwrite: its frames
    (``frames/frame_*.npz``, ``.vtu``: a longer run's beyond this one's last), ``frames/last_good.npz`` and
    ``final.png`` (a failed new run writes no PNG), and ``summary.json``. Only in a folder whose ``summary.json`` is a
    run's (it names its scene, method and status): a folder of the user's own (``--out ~/Desktop``) loses nothing.
    Checkpoints (``checkpoint.npz``, ``last_good_checkpoint.npz``) are kept: they are work a user may resume. Returns
    the removed paths."""
    out_dir = Path(out_dir)
    try:
        earlier = json.loads((out_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return []
    if not (isinstance(earlier, dict) and {"scene", "method", "status"} <= set(earlier)):
        return []
    found = [out_dir / "final.png", out_dir / "summary.json", out_dir / "frames" / "last_good.npz"]
    found += sorted((out_dir / "frames").glob("frame_[0-9]*.npz")) + sorted((out_dir / "frames").glob("frame_[0-9]*.vtu"))
    removed = []
    for path in found:
        if path.is_file():
            path.unlink()
            removed.append(path)
    return removed


def atomic_write(path, write_fn) -> Path:
    """Call ``write_fn(tmp_path)``, fsync the file, rename it to ``path`` and fsync the folder.

    The temporary file lives in the target folder (a rename within one file system is
    atomic); after a crash ``path`` holds either the old or the new content, never a mix.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write_fn(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def _fsync_dir(folder) -> None:
    """Make a rename durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_frame(out_dir, index: int | str, frame: dict, vtk: bool = True) -> list[Path]:
    """Write frame ``index`` as ``frames/frame_XXXXX.npz`` (and ``.vtu``); a string index
    names the file (``"last_good"`` -> ``frames/last_good.npz``)."""
    folder = Path(out_dir) / "frames"
    folder.mkdir(parents=True, exist_ok=True)
    stem = index if isinstance(index, str) else f"frame_{index:05d}"

    def save_npz(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(frame[k]) for k in FRAME_FIELDS})

    paths = [atomic_write(folder / f"{stem}.npz", save_npz)]
    if vtk:
        paths.append(atomic_write(folder / f"{stem}.vtu", lambda tmp: _write_vtu(tmp, frame)))
    return paths


def _write_vtu(tmp, frame):
    import meshio

    pos = np.asarray(frame["position"], np.float64)
    if pos.shape[1] == 2:
        pos = np.concatenate([pos, np.zeros((pos.shape[0], 1))], axis=1)
    vel = np.asarray(frame["velocity"], np.float64)
    if vel.shape[1] == 2:
        vel = np.concatenate([vel, np.zeros((vel.shape[0], 1))], axis=1)
    cells = [("vertex", np.arange(pos.shape[0]).reshape(-1, 1))]
    mesh = meshio.Mesh(
        pos,
        cells,
        point_data={
            "velocity": vel,
            "density": np.asarray(frame["density"], np.float64),
            "pressure": np.asarray(frame["pressure"], np.float64),
            "kind": np.asarray(frame["kind"], np.int32),
        },
        field_data={"time": np.array([float(frame["time"])]), "dt": np.array([float(frame["dt"])])},
    )
    mesh.write(tmp, file_format="vtu")


def read_frame(path) -> dict:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_summary(out_dir, summary: dict) -> Path:
    path = Path(out_dir) / "summary.json"
    text = json.dumps(_jsonable(summary), indent=2)
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))
