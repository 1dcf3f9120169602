"""Pictures of particle states (matplotlib, imported lazily, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_frame"]


def plot_frame(frame: dict, path, title: str = "", field: str = "pressure") -> Path:
    """Scatter plot of one frame coloured by ``field`` (pressure or speed); walls in grey.

    3D frames are drawn as the x-z projection.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.asarray(frame["position"])
    kind = np.asarray(frame["kind"])
    fluid = kind == 0
    if field == "speed":
        values = np.linalg.norm(np.asarray(frame["velocity"]), axis=-1)
        label = "|v| (m/s)"
    else:
        values = np.asarray(frame["pressure"])
        label = "pressure (Pa)"
    x, y = pos[:, 0], pos[:, -1]
    span = np.ptp(x) / max(np.ptp(y), 1e-12)
    fig, ax = plt.subplots(figsize=(min(12, 3 + 4 * span), 4.5))
    n = max(pos.shape[0], 1)
    size = max(0.5, min(20.0, 8000.0 / n))
    ax.scatter(x[~fluid], y[~fluid], s=size, c="0.6", marker="s", linewidths=0)
    vf = values[fluid]
    vmin, vmax = (np.percentile(vf, [1, 99]) if vf.size else (0.0, 1.0))
    sc = ax.scatter(x[fluid], y[fluid], s=size, c=vf, cmap="viridis", linewidths=0, vmin=vmin, vmax=max(vmax, vmin + 1e-12))
    fig.colorbar(sc, ax=ax, label=label + " (1st-99th percentile)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)" if pos.shape[1] == 3 else "y (m)")
    ax.set_title(f"{title}  t = {float(frame['time']):.3f} s")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
