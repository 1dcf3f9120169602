"""Lid-driven cavity validation: centreline velocities against Ghia, Ghia & Shin (1982).

Runs ``cavity_re100`` or ``cavity_re1000`` (unit box, lid speed 1 at y = 1, no-slip walls with
Morris's extrapolated wall velocity) with the chosen method to ``--t-end`` and compares, at the
last frame,

* u(y) along the vertical centreline x = 0.5 with Ghia's Table I,
* v(x) along the horizontal centreline y = 0.5 with Ghia's Table II,

the SPH values taken by Shepard interpolation :math:`\\phi(p) = \\sum_b V_b \\phi_b W(p - x_b) /
\\sum_b V_b W(p - x_b)` of the fluid particles at Ghia's points. Error: the L-infinity difference
divided by the lid speed. Steadiness is reported as the change of the centreline profiles over
the last ``--window`` seconds.

The same errors of the profiles averaged over that window (``--samples`` frames in it, the last one at
t_end): ``linf_u_mean_over_lid``, ``linf_v_mean_over_lid``. Measured 2026-12-23 (README, Validation):
the flow at t = 10 s still fluctuates by several per cent of U, and the projection's cavity amplifies a
round-off difference to O(U) in the velocities within about 100 steps, so the last frame's errors are one
sample of that fluctuation (u 1.3-5.5 % over twelve runs that differed only in round-off); the window's mean
is less so. Frames come at window / samples; the step is the frame interval over a whole number of steps, so
``--samples`` sets dt slightly (the projection's Re = 100 record: 3,100 steps with 10 samples, 3,080 with frames every 1 s).

One command per run: ``vsph run cavity_re100 --method wcsph``. Writes
``examples/results/validate_cavity_<scene>_<method>.json`` and ``.png``; ``--small`` runs a
coarse box for a short time (for the test suite; no tolerance then; into ``runs/small`` unless ``--out`` says).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFDATA = HERE / "refdata"  # copied from ../shared/refdata (sources in each header)


def ghia(re):
    col = {100: 1, 400: 2, 1000: 3}[re]
    out = []
    for name in ("ldc_ghia1982_u_vertical_centerline.csv", "ldc_ghia1982_v_horizontal_centerline.csv"):
        rows = [r for r in (REFDATA / name).read_text().splitlines() if r and not r.startswith("#")][1:]
        table = np.array([[float(v) for v in r.split(",")] for r in rows])
        out.append(table[:, [0, col]])
    return out


def shepard(points, x, values, volume, h, kernel):
    import jax.numpy as jnp

    d = points[:, None, :] - x[None, :, :]
    w = np.asarray(kernel(jnp.asarray(np.linalg.norm(d, axis=-1)), h))
    weights = w * volume[None, :]
    return (weights @ values) / np.maximum(weights.sum(axis=1), 1e-300)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="cavity_re100", choices=("cavity_re100", "cavity_re1000"))
    ap.add_argument("--method", default="wcsph", choices=("wcsph", "isph"))
    ap.add_argument("--dx", type=float, default=None, help="spacing (scene default 1/50)")
    ap.add_argument("--t-end", type=float, default=None, help="s (scene default)")
    ap.add_argument("--window", type=float, default=1.0, help="s over which steadiness is measured and the "
                    "profiles are averaged")
    ap.add_argument("--samples", type=int, default=10, help="frames in the window for its mean profiles")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--tolerance", type=float, default=None, help="exit 1 if the L-inf error / U exceeds it")
    ap.add_argument("--small", action="store_true", help="dx = 1/20 to t = 0.5 s")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scene override as for `vsph run --set` (e.g. projection=standard); repeatable")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default examples/results; runs/small with --small)")
    args = ap.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else HERE / "results"
    import jax

    if args.dtype == "float64":  # JAX's 64-bit mode before any computation (scenes.build refuses float64 without it)
        jax.config.update("jax_enable_x64", True)
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import simulate

    base = scenes.preset(args.scene)
    dx = args.dx if args.dx is not None else (1 / 20 if args.small else base.dx)
    t_end = args.t_end if args.t_end is not None else (0.5 if args.small else base.t_end)
    if not dx > 0 or not t_end > 0 or not args.window > 0 or not args.samples >= 1:
        ap.error(f"--dx {dx}, --t-end {t_end}, --window {args.window}, --samples {args.samples}: expected positive "
                 "numbers")
    window = min(args.window, t_end)
    try:
        overrides = scenes.parse_overrides(args.set)
    except ValueError as err:
        ap.error(str(err))
    overrides.update({"dx": str(dx), "t_end": str(t_end), "frame_interval": str(window / args.samples)})
    scene = scenes.apply_overrides(base, overrides)
    setup = scenes.build(scene, dtype=getattr(jnp, args.dtype), method=args.method)
    model = setup.system.model
    u_ghia, v_ghia = ghia(100 if args.scene.endswith("100") else 1000)
    frames = []
    t0 = time.perf_counter()

    def on_frame(_, f):
        fluid = f["kind"] == 0
        x, v = f["position"][fluid].astype(np.float64), f["velocity"][fluid].astype(np.float64)
        vol = (np.asarray(setup.system.particles.mass)[fluid] / f["density"][fluid]).astype(np.float64)
        pu = np.stack([np.full(len(u_ghia), 0.5), u_ghia[:, 0]], -1)
        pv = np.stack([v_ghia[:, 0], np.full(len(v_ghia), 0.5)], -1)
        frames.append((float(f["time"]), shepard(pu, x, v[:, 0], vol, float(model.h), model.kernel),
                       shepard(pv, x, v[:, 1], vol, float(model.h), model.kernel)))
        print(f"t = {frames[-1][0]:.2f} s after {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    result = simulate(setup, method=args.method, on_frame=on_frame)
    wall = time.perf_counter() - t0
    t, u, v = frames[-1]
    lid = float(np.linalg.norm(base.lid_velocity))

    def linf_over_lid(profile, ghia):
        """L-inf error / U of a centreline profile against Ghia's, over the inner points (the wall points are
        boundary values, not solved)."""
        inner = (ghia[:, 0] > 0) & (ghia[:, 0] < 1)
        return float(np.max(np.abs(profile - ghia[:, 1])[inner]) / lid)

    err_u, err_v = linf_over_lid(u, u_ghia), linf_over_lid(v, v_ghia)
    in_window = frames[-args.samples:]  # frames come every window / samples, the last at t_end
    u_mean = np.mean([f[1] for f in in_window], axis=0)
    v_mean = np.mean([f[2] for f in in_window], axis=0)
    err_u_mean, err_v_mean = linf_over_lid(u_mean, u_ghia), linf_over_lid(v_mean, v_ghia)
    change = None
    if len(frames) > args.samples:  # the frame a window before the last
        _, u0, v0 = frames[-args.samples - 1]
        change = float(max(np.max(np.abs(u - u0)), np.max(np.abs(v - v0))) / lid)
    report = {"scene": args.scene, "method": args.method, "overrides": args.set, "dtype": args.dtype, "dx": dx, "t_end": t_end,
              "particles": setup.n_fluid, "steps": result.summary["steps"], "dt": result.summary["dt"],
              "wall_time_s": wall, "linf_u_over_lid": err_u, "linf_v_over_lid": err_v,
              "profile_change_over_window": change, "window_s": window,
              "linf_u_mean_over_lid": err_u_mean, "linf_v_mean_over_lid": err_v_mean, "window_samples": len(in_window),
              "u": {"y": u_ghia[:, 0].tolist(), "sph": u.tolist(), "sph_window_mean": u_mean.tolist(),
                    "ghia": u_ghia[:, 1].tolist()},
              "v": {"x": v_ghia[:, 0].tolist(), "sph": v.tolist(), "sph_window_mean": v_mean.tolist(),
                    "ghia": v_ghia[:, 1].tolist()}}
    args.out.mkdir(parents=True, exist_ok=True)
    form = f"_{scene.projection}" if args.method == "isph" else ""
    stem = args.out / f"validate_cavity_{args.scene}_{args.method}{form}"
    Path(f"{stem}.json").write_text(json.dumps(report, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(u, u_ghia[:, 0], "-", label=f"vsph_jax {args.method} (t = {t:.1f} s)")
    a1.plot(u_mean, u_ghia[:, 0], "--", label=f"mean of the last {window:g} s")
    a1.plot(u_ghia[:, 1], u_ghia[:, 0], "ks", mfc="none", label="Ghia et al. 1982")
    a1.set(xlabel="u", ylabel="y", title="u on x = 0.5")
    a2.plot(v_ghia[:, 0], v, "-", label=f"vsph_jax {args.method}")
    a2.plot(v_ghia[:, 0], v_mean, "--", label=f"mean of the last {window:g} s")
    a2.plot(v_ghia[:, 0], v_ghia[:, 1], "ks", mfc="none", label="Ghia et al. 1982")
    a2.set(xlabel="x", ylabel="v", title="v on y = 0.5")
    a1.legend(fontsize=8)
    fig.suptitle(f"{args.scene}, {setup.n_fluid} particles: L-inf/U = {err_u:.3f} (u), {err_v:.3f} (v); "
                 f"window mean {err_u_mean:.3f}, {err_v_mean:.3f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)
    print(f"t = {t:.2f} s: L-inf error / U: u {err_u:.4f}, v {err_v:.4f} (mean of the last {window} s: u "
          f"{err_u_mean:.4f}, v {err_v_mean:.4f}); change over the last {window} s: {change}; "
          f"{result.summary['steps']} steps in {wall:.1f} s; wrote {stem}.json and .png")
    if args.tolerance is not None and max(err_u, err_v) > args.tolerance:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
