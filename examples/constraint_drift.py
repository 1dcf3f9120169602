"""Density drift of the two projection constraints: the paper's velocity level and eq. (20) itself.

The velocity-level constraint (eqs. 36-41) makes the density *rate* of the central velocity
vanish; the O(dt^2) density change it leaves each step is never corrected, so the fluid volume
(sum of m/rho over fluid particles) drifts. The position-level form sets J^{n+1} = J(x_{n+1}) by Newton
iterations whose linear step is the same CG solve: eq. (20) as printed, J^{n+1} + J^n = 2
(``position_target="average"``), and the default J^{n+1} = max(J^n, 1) (``"compression"``: compressed
particles back to rho0, the others keep their J; see ``vsph_jax.projection``).

This script runs each scene with the three forms and the same dt, records the fluid volume and the
largest compression per chunk, and writes ``examples/results/constraint_drift.json`` and
``.png``. Default: the hydrostatic tank (a tank at rest: any drift is the scheme's) and the dam
break, at coarse resolution; ``--small`` shortens both (for the test suite).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


# all with bilateral walls, the one contact both levels had when this comparison was made (the position level has
# unilateral walls too since 2026-12-18), and otherwise the scene's options
FORMS = (("velocity", {"constraint": "velocity", "wall_contact": "bilateral"}),
         ("position, eq. 20", {"constraint": "position", "position_target": "average", "wall_contact": "bilateral"}),
         ("position, compression", {"constraint": "position", "position_target": "compression",
                                    "wall_contact": "bilateral"}))


def run(scene_name, dx, t_end, form, dtype):
    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import simulate

    options = dict(FORMS)[form]
    scene = scenes.apply_overrides(scenes.preset(scene_name), {"dx": str(dx), "t_end": str(t_end),
                                                              "frame_interval": str(t_end)})
    setup = scenes.build(scene, dtype=getattr(jnp, dtype), method="isph")
    from vsph_jax.driver import SimulationError

    history = []

    def on_chunk(h):
        history.append(h)

    t0 = time.perf_counter()
    failure = None
    try:
        simulate(setup, method="isph", max_chunk=20, projection_options=options, on_chunk=on_chunk)
    except SimulationError as err:  # a failing form is a result: record how and when
        failure = {"reason": err.reason, "step": err.step, "time": err.time, "particle": err.particle}
    wall = time.perf_counter() - t0
    v0 = history[0]["volume_initial"] if history else None
    return {"scene": scene_name, "form": form, "constraint": options["constraint"], "dx": dx,
            "particles": setup.n_fluid,
            "wall_time_s": wall, "failure": failure,
            "time": [h["time"] for h in history],
            "volume_drift": [h["volume_last"] / v0 - 1.0 for h in history],
            "max_compression": [h["max_compression"] for h in history],
            "max_speed": [h["max_speed"] for h in history]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default examples/results; runs/small with --small)")
    args = ap.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else HERE / "results"
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    cases = [("hydrostatic", 0.1, 0.2 if args.small else 2.0), ("dam_break", 0.2 if args.small else 0.1,
                                                                  0.1 if args.small else 0.6)]
    runs = []
    for scene, dx, t_end in cases:
        for form, _ in FORMS:
            r = run(scene, dx, t_end, form, args.dtype)
            runs.append(r)
            if r["time"]:
                print(f"{scene} dx={dx} {form}: volume drift at t={r['time'][-1]:.2f} s "
                      f"{r['volume_drift'][-1]:+.2e}, max compression {max(r['max_compression']):.2e}, "
                      f"max speed {max(r['max_speed']):.3g} m/s, {r['wall_time_s']:.1f} s", flush=True)
            if r["failure"]:
                print(f"{scene} dx={dx} {form}: FAILED {r['failure']}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / "constraint_drift"
    Path(f"{stem}.json").write_text(json.dumps({"dtype": args.dtype, "runs": runs}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(cases), figsize=(5 * len(cases), 6.5), squeeze=False)
    for col, (scene, _, _) in enumerate(cases):
        for r in runs:
            if r["scene"] == scene and r["time"]:
                end = " (failed)" if r["failure"] else ""
                axes[0, col].plot(r["time"], [100 * d for d in r["volume_drift"]], label=f"{r['form']}{end}")
                axes[1, col].plot(r["time"], [100 * c for c in r["max_compression"]], label=f"{r['form']}{end}")
        axes[0, col].set(ylabel="fluid volume drift (%)", title=scene)
        axes[1, col].set(xlabel="t (s)", ylabel="max compression per chunk (%)")
        axes[0, col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)
    print(f"wrote {stem}.json and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
