"""Soak test (slow, not in the default suite): the dam break to t = 10 s.

Run it with ``python -m pytest -m slow tests/test_soak.py -s``. The dam break at dx = a/20 (800 fluid
particles), the explicit scheme in float32: about 43,000 steps. It reports
mass, particle count, volume and the energy balance, and checks that memory stays flat while frames are
written (frames go to disk and are not held: a leak of one frame per frame interval would show).
"""
import dataclasses
import os

import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import driver, io, scenes
from vsph_jax.particles import FLUID


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs /proc to sample memory")
def test_dam_break_ten_seconds(tmp_path):
    scene = dataclasses.replace(scenes.preset("dam_break"), dx=0.05, t_end=10.0, frame_interval=0.02)
    setup = scenes.build(scene, dtype=jnp.float32)
    mass = np.asarray(setup.system.particles.mass, np.float64)
    fluid = np.asarray(setup.system.particles.kind) == FLUID
    rss, count, frame_bytes = [], [], []

    def on_frame(i, frame):
        io.write_frame(tmp_path, i, frame, vtk=False)
        count.append(int(np.sum(frame["kind"] == FLUID)))
        frame_bytes.append(sum(np.asarray(v).nbytes for v in frame.values()))
        rss.append(_rss_bytes())

    result = driver.simulate(setup, on_frame=on_frame)
    s = result.summary
    d = s["diagnostics"]
    energies = np.array([h["energy_last"] for h in result.history])
    e0, e1 = d["energy_initial"], d["energy_final"]
    warm = len(rss) // 5  # after compilation and the first frames
    growth = rss[-1] - rss[warm]
    held = (len(rss) - warm) * frame_bytes[0]  # what keeping the frames in memory would add
    print(f"\nsoak: {s['steps']} steps to t = {float(result.state.time):.3f} s in {s['wall_time_s']:.0f} s; "
          f"fluid particles {count[0]} -> {count[-1]}; mass {mass[fluid].sum():.6g} kg (constant by construction); "
          f"volume {d['volume_initial']:.4f} -> {d['volume_final']:.4f} m^2; energy {e0:.6g} -> {e1:.6g} J "
          f"({100 * (e0 - e1) / e0:.1f} % dissipated), max over the run {energies.max():.6g} J; "
          f"RSS {rss[warm] / 2**20:.0f} -> {rss[-1] / 2**20:.0f} MiB over {len(rss) - warm} frames "
          f"(holding them would add {held / 2**20:.0f} MiB)")
    # the plan reaches t_end exactly; the float32 clock, summed step by step, drifts (1e-4 relative measured)
    assert s["status"] == "ok" and s["steps"] * s["dt"] == pytest.approx(10.0, rel=1e-12)
    assert float(result.state.time) == pytest.approx(10.0, rel=5e-4)
    assert len(list((tmp_path / "frames").glob("frame_*.npz"))) == s["frames"] == 501
    assert count[-1] == count[0] == setup.n_fluid
    assert abs(d["volume_final"] / d["volume_initial"] - 1.0) < 0.05
    assert e1 < e0 and energies.max() < e0 + 0.01 * abs(e0)  # dissipative: no energy gained
    assert growth < 0.25 * held, (growth, held)
