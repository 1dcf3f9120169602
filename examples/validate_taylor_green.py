"""Taylor-Green vortex validation: max-velocity decay and L2 velocity error against the analytic solution.

Periodic unit box, U = 1, Re = 100: u = -U e^{bt} cos kx sin ky, v = U e^{bt} sin kx cos ky,
b = -8 pi^2 / Re. For each method and resolution the script records, at every frame, the error of
the maximum speed against e^{bt}, of the analytic mode's least-squares amplitude (how fast the vortex
itself decays, which particle noise hardly moves: ``scenes.taylor_green_errors``) and the L2 velocity
error relative to the analytic field, up to ``--t-end``. A run that fails (the solver's own fault detection: NaN, density error, CG not
converging) is a result: its time and reason are recorded and the script goes on.

One command per run: ``vsph run taylor_green --method wcsph --dx 0.02``. Writes
``examples/results/validate_taylor_green.json`` and ``.png``; ``--small`` runs 20 x 20 to t = 0.2,
into ``runs/small`` unless ``--out`` says.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run(method, n, t_end, dtype, overrides=None):
    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import SimulationError, simulate

    scene = scenes.apply_overrides(scenes.preset("taylor_green"), {"dx": str(1.0 / n), "t_end": str(t_end),
                                                                  "frame_interval": str(min(0.1, t_end)),
                                                                  **(overrides or {})})
    setup = scenes.build(scene, dtype=getattr(jnp, dtype), method=method)
    rows = []

    def on_frame(_, f):
        # the staggered velocity compared where it lives, the step's midpoint (scenes.taylor_green_errors)
        rows.append({"time": float(f["time"]), **scenes.taylor_green_errors(scene, f)})

    t0 = time.perf_counter()
    failure, neighbor = None, None
    try:
        neighbor = simulate(setup, method=method, on_frame=on_frame).summary["neighbor"]  # capacity, reallocations
    except SimulationError as err:
        failure = {"reason": err.reason, "step": err.step, "time": err.time}
    return {"method": method, "n": n, "particles": setup.n_fluid, "wall_time_s": time.perf_counter() - t0,
            "failure": failure, "neighbor": neighbor, "frames": rows,
            "max_abs_speed_error": max((abs(r["max_speed_error"]) for r in rows), default=None),
            "max_abs_amplitude_error": max((abs(r["amplitude_error"]) for r in rows), default=None)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=["wcsph", "isph"], choices=("wcsph", "isph"))
    ap.add_argument("--n", type=int, nargs="+", default=[50, 100], help="particles per side")
    ap.add_argument("--t-end", type=float, default=2.0)
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scene override, e.g. --set shifting=0.1 --set perturbation=0.001 --set projection=standard")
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
    if args.small:
        args.n, args.t_end = [20], 0.2
    if any(n < 4 for n in args.n) or not args.t_end > 0:
        ap.error(f"--n {args.n} --t-end {args.t_end}: expected n >= 4 and a positive end time")
    from vsph_jax.scenes import parse_overrides

    try:
        overrides = parse_overrides(args.set)
    except ValueError as err:
        ap.error(str(err))
    runs = []
    for method in args.methods:
        for n in args.n:
            r = run(method, n, args.t_end, args.dtype, overrides)
            runs.append(r)
            last = r["frames"][-1]
            print(f"{method} {n}x{n}: up to t = {last['time']:.2f} max |speed error| {r['max_abs_speed_error']:.3f}, "
                  f"(mode amplitude {r['max_abs_amplitude_error']:.3f}), "
                  f"L2 at the end {last['l2_error']:.3f}, failure {r['failure']}, {r['wall_time_s']:.1f} s", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / ("validate_taylor_green" + ("_shifting" if "shifting" in overrides else "")
                       + ("_isph" if args.methods == ["isph"] else ""))
    Path(f"{stem}.json").write_text(json.dumps({"dtype": args.dtype, "t_end": args.t_end, "overrides": overrides,
                                                "runs": runs}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for r in runs:
        t = [f["time"] for f in r["frames"]]
        label = f"{r['method']} {r['n']}x{r['n']}" + (" (failed)" if r["failure"] else "")
        line, = a1.semilogy(t, [abs(f["max_speed_error"]) + 1e-6 for f in r["frames"]], label=label)
        a1.semilogy(t, [abs(f["amplitude_error"]) + 1e-6 for f in r["frames"]], ":", color=line.get_color(),
                    label=f"{label}: the mode's amplitude")
        a2.semilogy(t, [f["l2_error"] + 1e-6 for f in r["frames"]], label=label)
    a1.axhline(0.02, color="k", ls=":", lw=1)
    a1.set(xlabel="t", ylabel="|max speed / e^{bt} - 1|, dotted: |amplitude / e^{bt} - 1|", title="Taylor-Green, Re = 100")
    a2.set(xlabel="t", ylabel="L2 velocity error (relative)")
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)
    print(f"wrote {stem}.json and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
