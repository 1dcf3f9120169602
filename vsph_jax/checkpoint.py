r"""Checkpoints: everything a run needs to continue exactly where it stopped.

Contract:
    * A :class:`Checkpoint` holds the :class:`~vsph_jax.particles.State` (every field), the
      neighbour list as :func:`vsph_jax.neighbors.snapshot` saves it (pairs, reference
      positions, capacities), the run's identity (``config``: the scene with its overrides,
      method, dtype, neighbour format, end time, frame interval, chunk limit, density
      tolerance, adaptive policy) and its progress (the chunk plan: dt and steps per chunk;
      chunks and frames done; the counters behind ``summary.json``). There is no random
      state: nothing in a run draws random numbers.
    * :func:`save_checkpoint` writes one ``.npz`` file atomically (a temporary file in the
      same folder, flushed and fsynced, then renamed over the old one), so a run killed at
      any moment leaves the previous checkpoint whole.
    * :func:`load_checkpoint` refuses a file of another :data:`FORMAT_VERSION`;
      :meth:`Checkpoint.check_matches` refuses a run whose identity differs, naming the
      first differing field with both values. Both raise :class:`CheckpointError`.
    * A run resumed from a checkpoint (``simulate(..., resume=checkpoint)``) reuses its dt
      and chunk length and the saved neighbour list, so on the same machine and dtype its
      final state equals the uninterrupted run's bit for bit
      (``tests/test_checkpoint.py``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .io import atomic_write

__all__ = ["Checkpoint", "CheckpointError", "FORMAT_VERSION", "save_checkpoint", "load_checkpoint",
           "CHECKPOINT_NAME"]

FORMAT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.npz"
_STATE_FIELDS = ("position", "velocity", "pressure", "time", "step", "pressure_half")
_NEIGHBOR_ARRAYS = ("idx", "reference_position", "error_code")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not belong to this run; the message says why."""


@dataclass(frozen=True)
class Checkpoint:
    """A run's full state at the end of a chunk (see the module docstring).

    Attributes:
        state: dict of host arrays, one per :class:`~vsph_jax.particles.State` field
            (``pressure_half`` may be ``None``).
        neighbors: :func:`vsph_jax.neighbors.snapshot` of the list.
        config: the run's identity, JSON-compatible; compared on resume.
        progress: the chunk plan and counters, JSON-compatible.
        version: the package version that wrote it.
        format_version: :data:`FORMAT_VERSION` of the writer.
    """

    state: dict
    neighbors: dict
    config: dict
    progress: dict
    version: str = __version__
    format_version: int = FORMAT_VERSION

    def check_matches(self, config: dict, source: str = "checkpoint") -> None:
        """Raise :class:`CheckpointError` unless ``config`` is this checkpoint's run."""
        mine, theirs = _normal(self.config), _normal(config)
        first = ["method", "dtype"]
        for key in first + sorted((set(mine) | set(theirs)) - set(first) - {"scene"}):
            if mine.get(key) != theirs.get(key):
                raise CheckpointError(f"{source} is for another run: {key}={mine.get(key)!r} there, "
                                      f"{key}={theirs.get(key)!r} here")
        scene_a, scene_b = mine.get("scene", {}), theirs.get("scene", {})
        for key in sorted(set(scene_a) | set(scene_b)):
            if scene_a.get(key) != scene_b.get(key):
                raise CheckpointError(f"{source} is for another scene: {key}={scene_a.get(key)!r} there, "
                                      f"{key}={scene_b.get(key)!r} here")


def _normal(obj):
    """JSON round trip, so tuples and lists (and ints and floats of equal value) compare alike."""
    return json.loads(json.dumps(obj))


def save_checkpoint(path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``path`` (a ``.npz`` file) atomically; returns the path."""
    arrays = {f"state_{k}": np.asarray(v) for k, v in checkpoint.state.items() if v is not None}
    arrays.update({f"neighbors_{k}": np.asarray(checkpoint.neighbors[k]) for k in _NEIGHBOR_ARRAYS})
    meta = {
        "format_version": checkpoint.format_version,
        "version": checkpoint.version,
        "config": checkpoint.config,
        "progress": checkpoint.progress,
        "neighbors": {k: v for k, v in checkpoint.neighbors.items() if k not in _NEIGHBOR_ARRAYS},
    }
    arrays["meta"] = np.asarray(json.dumps(meta))

    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    return atomic_write(path, write)


def load_checkpoint(path) -> Checkpoint:
    """Read a checkpoint file, or the :data:`CHECKPOINT_NAME` file of a run folder.

    Raises:
        CheckpointError: missing or unreadable file, or another format version.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {str(path)!r} (write one with --checkpoint-every N)")
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in data.files if k != "meta"}
    except (OSError, ValueError, KeyError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read: {err}") from None
    found = meta.get("format_version")
    if found != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {str(path)!r} has format version {found!r} (written by vsph_jax "
                              f"{meta.get('version')}); this vsph_jax {__version__} reads version {FORMAT_VERSION}")
    state = {k: arrays.get(f"state_{k}") for k in _STATE_FIELDS}
    neighbors = dict(meta["neighbors"])
    neighbors.update({k: arrays[f"neighbors_{k}"] for k in _NEIGHBOR_ARRAYS})
    return Checkpoint(state=state, neighbors=neighbors, config=meta["config"], progress=meta["progress"],
                      version=meta["version"], format_version=found)
