"""Poiseuille start-up validation: velocity profiles against the series solution (Morris et al. 1997).

Runs the ``poiseuille`` scene (plates 1 mm apart, nu = 1e-6 m^2/s, body force F = 2e-4 m/s^2,
periodic in x, no-slip walls) with the chosen method and compares u(y, t) with

.. math:: u = \\frac{F}{2\\nu} y (L - y) - \\sum_{n \\ge 0} \\frac{4 F L^2}{\\nu \\pi^3 (2n+1)^3}
    \\sin\\frac{(2n+1)\\pi y}{L} e^{-(2n+1)^2 \\pi^2 \\nu t / L^2}

at tau = nu t / L^2 in {0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1}; the series is cross-checked against
``examples/refdata/poiseuille_morris1997_series_nondim.csv`` (a copy of ../shared/refdata). Error: max over fluid particles of
|u - u_exact| divided by the steady centreline speed F L^2 / (8 nu).

One command per run: ``vsph run poiseuille --method wcsph``. Writes
``examples/results/validate_poiseuille_<method>.json`` and ``.png``; ``--small`` runs a coarse
channel to tau = 0.1 (for the test suite, into ``runs/small`` unless ``--out`` says); exits 1 if the error exceeds ``--tolerance``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFDATA = HERE / "refdata" / "poiseuille_morris1997_series_nondim.csv"  # copied from ../shared/refdata
TAUS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)


def series(y, t, force, nu, width, terms=200):
    u = force / (2 * nu) * y * (width - y)
    for n in range(terms):
        k = 2 * n + 1
        u -= 4 * force * width**2 / (nu * np.pi**3 * k**3) * np.sin(k * np.pi * y / width) * np.exp(
            -(k**2) * np.pi**2 * nu * t / width**2)
    return u


def check_series_against_refdata():
    """Largest difference between our series and the stored nondimensional table (None if absent)."""
    if not REFDATA.exists():
        return None
    rows = [r for r in REFDATA.read_text().splitlines() if r and not r.startswith("#")]
    header = rows[0].split(",")
    table = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    worst = 0.0
    for col, name in enumerate(header[1:], start=1):
        tau = np.inf if name == "u_steady" else float(name.removeprefix("u_tau"))
        ours = series(table[:, 0], tau if np.isfinite(tau) else 1e3, 1.0, 1.0, 1.0)
        worst = max(worst, float(np.max(np.abs(ours - table[:, col]))))
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="wcsph", choices=("wcsph", "isph"))
    ap.add_argument("--dx", type=float, default=None, help="spacing in m (scene default 5e-5: 20 across)")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--tolerance", type=float, default=0.03, help="allowed max error / steady centreline speed")
    ap.add_argument("--cg-tol", type=float, default=None, help="projection: CG relative tolerance")
    ap.add_argument("--small", action="store_true", help="10 particles across, to tau = 0.1")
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
    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import simulate

    base = scenes.preset("poiseuille")
    width = base.upper[1] - base.lower[1]
    nu = base.viscosity
    force = base.gravity[0]
    taus = TAUS if not args.small else (0.01, 0.02, 0.05, 0.1)
    dx = args.dx if args.dx is not None else (width / 10 if args.small else base.dx)
    if not dx > 0:
        ap.error(f"--dx {dx}: expected a positive spacing")
    t_scale = width**2 / nu
    frame = 0.01 * t_scale
    scene = scenes.apply_overrides(base, {"dx": str(dx), "t_end": str(taus[-1] * t_scale), "frame_interval": str(frame)})
    setup = scenes.build(scene, dtype=getattr(jnp, args.dtype), method=args.method)
    frames = {}

    def on_frame(_, f):
        frames[round(float(f["time"]) / t_scale, 6)] = (f["position"][f["kind"] == 0], f["velocity"][f["kind"] == 0])

    t0 = time.perf_counter()
    options = None
    if args.method == "isph" and args.cg_tol is not None:
        from vsph_jax.projection import ConjugateGradient

        options = {"solver": ConjugateGradient(tol=args.cg_tol)}
    result = simulate(setup, method=args.method, on_frame=on_frame, projection_options=options)
    wall = time.perf_counter() - t0
    u_ref = force * width**2 / (8 * nu)
    report = {"method": args.method, "dtype": args.dtype, "dx": dx, "cg_tol": args.cg_tol, "particles_across": round(width / dx),
              "steps": result.summary["steps"], "dt": result.summary["dt"], "wall_time_s": wall,
              "series_vs_refdata_max_abs": check_series_against_refdata(), "profiles": []}
    for tau in taus:
        key = min(frames, key=lambda k: abs(k - tau))
        x, v = frames[key]
        y = x[:, 1] - base.lower[1]
        exact = series(y, key * t_scale, force, nu, width)
        err = float(np.max(np.abs(v[:, 0] - exact)) / u_ref)
        order = np.argsort(y)
        report["profiles"].append({"tau": key, "max_error": err, "y": y[order].tolist(), "u": v[order, 0].tolist(),
                                   "u_exact": exact[order].tolist()})
        print(f"tau={key:.3f} max |u - u_exact| / u_max = {err:.4f}", flush=True)
    report["max_error"] = max(p["max_error"] for p in report["profiles"])
    report["tolerance"] = args.tolerance
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"validate_poiseuille_{args.method}"
    Path(f"{stem}.json").write_text(json.dumps(report, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    yy = np.linspace(0, width, 101)
    for p in report["profiles"]:
        line, = ax.plot(yy / width, series(yy, p["tau"] * t_scale, force, nu, width) / u_ref, "-", lw=1)
        ax.plot(np.asarray(p["y"]) / width, np.asarray(p["u"]) / u_ref, ".", color=line.get_color(), ms=3,
                label=f"tau = {p['tau']:g}")
    ax.set(xlabel="y / L", ylabel="u / u_max", title=f"Poiseuille start-up, {args.method}, {report['particles_across']} across"
           f" (lines: series)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(f"{stem}.png", dpi=120)
    print(f"max error {report['max_error']:.4f} (tolerance {args.tolerance}); wrote {stem}.json and .png")
    return 0 if report["max_error"] <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
