"""Dam-break validation: surge front Z(T) and column height H(tau) against experiments and SPlisHSPlasH.

Runs the ``dam_break`` scene (column a x 2a at the left wall of a 5a tank, a = 1 m) with the
chosen method at several resolutions, and compares

* the surge front Z = x_front / a against T = t sqrt(2 g / a) with Martin & Moyce (1952, n^2 = 2,
  their tables) and Koshizuka & Oka (1996);
* the residual column height H = h / (2a) at the back wall against tau = t sqrt(g / a) with
  Martin & Moyce;
* with ``--splishsplash``, the front x(t) of the ``dam_break_splishsplash`` scene (SPlisHSPlasH's
  geometry and particle count, 4,851 fluid particles) with SPlisHSPlasH's DFSPH front as
  measured on this machine (``../shared/PEERS.md``);
* convergence: each resolution's front against the finest one.

Front: the largest x of a fluid particle; height: the largest y of a fluid particle within 1.5 dx of
the back wall. Experiments lag most simulations (gate opening, friction), so the experimental
deviations are an envelope, not a target of zero.

Each run is one command: ``vsph run dam_break --method isph --dx DX --t-end T``.

Writes ``examples/results/validate_dam_break_<method>.json`` and ``.png``. ``--small`` runs two
coarse resolutions to a short time (for the test suite), into ``runs/small`` unless ``--out`` says.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFDATA = HERE / "refdata"  # copied from ../shared/refdata (sources in each header)
SPLISHSPLASH_DFSPH_FRONT = {  # PEERS.md: DFSPH, 4,851 particles, front x (m) at t = 0.1 ... 0.6 s
    "time": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
    "front": [1.120, 1.427, 1.839, 2.324, 2.887, 3.504],
}


def read_csv(name):
    path = REFDATA / name
    if not path.exists():
        return None
    rows = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    return np.array([[float(v) for v in r.split(",")] for r in rows[1:]])


def run(scene_name, method, dx, t_end, frame_interval, dtype, overrides=None):
    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import simulate

    scene = scenes.apply_overrides(scenes.preset(scene_name), {"t_end": str(t_end), "frame_interval": str(frame_interval)}
                                   | ({"dx": str(dx)} if dx else {}) | (overrides or {}))
    setup = scenes.build(scene, dtype=getattr(jnp, dtype), method=method)
    dx = scene.dx
    times, front, height = [], [], []

    def on_frame(_, f):
        fluid = f["kind"] == 0
        x = f["position"][fluid]
        times.append(float(f["time"]))
        front.append(float(x[:, 0].max()))
        near = x[:, 0] < 1.5 * dx
        height.append(float(x[near, 1].max()) if near.any() else float("nan"))

    t0 = time.perf_counter()
    result = simulate(setup, method=method, on_frame=on_frame)
    return {"scene": scene_name, "dx": dx, "particles": setup.n_fluid, "steps": result.summary["steps"],
            "dt": result.summary["dt"], "wall_time_s": time.perf_counter() - t0,
            "time": times, "front": front, "height": height}


def deviation(t_model, y_model, t_ref, y_ref):
    """Relative deviations (model - ref)/ref at the reference times the model covers."""
    t_model, y_model = np.asarray(t_model), np.asarray(y_model)
    keep = (t_ref > 0) & (t_ref <= t_model.max())
    if not keep.any():
        return None
    y = np.interp(t_ref[keep], t_model, y_model)
    rel = (y - y_ref[keep]) / y_ref[keep]
    return {"mean": float(np.mean(rel)), "max_abs": float(np.max(np.abs(rel))), "points": int(keep.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="isph", choices=("isph", "wcsph"))
    ap.add_argument("--dx", type=float, nargs="+", default=[0.1, 0.05, 1.0 / 30], help="resolutions (a = 1 m)")
    ap.add_argument("--t-end", type=float, default=0.7, help="s (T = 3.1 at 0.7 s)")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--splishsplash", action="store_true", help="also run SPlisHSPlasH's geometry (4,851 particles)")
    ap.add_argument("--small", action="store_true", help="two coarse resolutions to t = 0.3 s")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default examples/results; runs/small with --small)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scene field override for every run, as vsph run --set (e.g. constraint=position)")
    args = ap.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else HERE / "results"
    import jax

    if args.dtype == "float64":  # JAX's 64-bit mode before any computation (scenes.build refuses float64 without it)
        jax.config.update("jax_enable_x64", True)
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    from vsph_jax.scenes import parse_overrides

    try:
        overrides = parse_overrides(args.set)
    except ValueError as err:
        ap.error(str(err))
    if args.small:
        args.dx, args.t_end = [0.2, 0.1], 0.3
    for dx in args.dx:
        if not dx > 0:
            ap.error(f"--dx {dx}: expected positive spacings")
    if not args.t_end > 0:
        ap.error(f"--t-end {args.t_end}: expected a positive time")
    g, a = 9.81, 1.0
    runs = [run("dam_break", args.method, dx, args.t_end, 0.02, args.dtype, overrides)
            for dx in sorted(args.dx, reverse=True)]
    mm_front = read_csv("dambreak_martin_moyce_n2_2_a2.25in_tables_front.csv")
    mm_height = read_csv("dambreak_martin_moyce_n2_2_a2.25in_tables_height.csv")
    ko_front = read_csv("dambreak_koshizuka_oka_1996_front.csv")
    finest = runs[-1]
    report = {"method": args.method, "dtype": args.dtype, "overrides": overrides, "runs": [], "splishsplash": None}
    for r in runs:
        T = np.asarray(r["time"]) * math.sqrt(2 * g / a)
        tau = np.asarray(r["time"]) * math.sqrt(g / a)
        Z = np.asarray(r["front"]) / a
        H = np.asarray(r["height"]) / (2 * a)
        entry = {k: r[k] for k in ("dx", "particles", "steps", "dt", "wall_time_s")}
        entry["front_vs_martin_moyce"] = None if mm_front is None else deviation(T, Z, mm_front[:, 0], mm_front[:, 1])
        entry["front_vs_koshizuka_oka"] = None if ko_front is None else deviation(T, Z, ko_front[:, 0], ko_front[:, 1])
        entry["height_vs_martin_moyce"] = None if mm_height is None else deviation(tau, H, mm_height[:, 0],
                                                                                  mm_height[:, 1])
        if r is not finest:
            entry["front_vs_finest_max_abs_rel"] = float(np.max(np.abs(np.interp(finest["time"], r["time"], r["front"])
                                                                       / np.asarray(finest["front"]) - 1.0)))
        entry["T"], entry["Z"], entry["tau"], entry["H"] = T.tolist(), Z.tolist(), tau.tolist(), H.tolist()
        report["runs"].append(entry)
        print(f"dx={r['dx']:.4g} N={r['particles']} steps={r['steps']} wall={r['wall_time_s']:.1f}s "
              f"front vs M&M {entry['front_vs_martin_moyce']} height vs M&M {entry['height_vs_martin_moyce']}",
              flush=True)
    if args.splishsplash:
        r = run("dam_break_splishsplash", args.method, None, min(args.t_end, 0.6), 0.02, args.dtype, overrides)
        ref = SPLISHSPLASH_DFSPH_FRONT
        dev = deviation(r["time"], r["front"], np.asarray(ref["time"]), np.asarray(ref["front"]))
        report["splishsplash"] = {k: r[k] for k in ("particles", "steps", "dt", "wall_time_s")} | {
            "front_vs_dfsph": dev, "time": r["time"], "front": r["front"]}
        print(f"SPlisHSPlasH geometry N={r['particles']} front vs DFSPH {dev}", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"validate_dam_break_{args.method}"
    Path(f"{stem}.json").write_text(json.dumps(report, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for e in report["runs"]:
        ax1.plot(e["T"], e["Z"], label=f"vsph_jax {args.method}, dx = a/{1 / e['dx']:.0f} ({e['particles']})")
        ax2.plot(e["tau"], e["H"], label=f"dx = a/{1 / e['dx']:.0f}")
    if mm_front is not None:
        ax1.plot(mm_front[:, 0], mm_front[:, 1], "ks", mfc="none", label="Martin & Moyce 1952")
        ax2.plot(mm_height[:, 0], mm_height[:, 1], "ks", mfc="none", label="Martin & Moyce 1952")
    if ko_front is not None:
        ax1.plot(ko_front[:, 0], ko_front[:, 1], "k^", mfc="none", label="Koshizuka & Oka 1996")
    if report["splishsplash"] is not None:
        s = report["splishsplash"]
        ax1.plot(np.asarray(s["time"]) * math.sqrt(2 * g / a), np.asarray(s["front"]) / a, "--",
                 label=f"vsph_jax, SPlisHSPlasH geometry ({s['particles']})")
        ax1.plot(np.asarray(SPLISHSPLASH_DFSPH_FRONT["time"]) * math.sqrt(2 * g / a),
                 SPLISHSPLASH_DFSPH_FRONT["front"], "r*", label="SPlisHSPlasH DFSPH (4,851)")
    ax1.set(xlabel="T = t sqrt(2g/a)", ylabel="Z = x_front / a", title="surge front")
    ax2.set(xlabel="tau = t sqrt(g/a)", ylabel="H = h / 2a", title="column height at the back wall")
    if overrides:
        fig.suptitle(" ".join(f"{k}={v}" for k, v in overrides.items()), fontsize=9)
    ax1.legend(fontsize=7)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)
    print(f"wrote {stem}.json and {stem}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
