"""Speed against accuracy: the benchmark suite (chart, stability map, throughput, peers).

Subcommands (each writes ``examples/results/bench_<name>.json`` and ``.png``)::

    python examples/benchmarks.py chart        # wall time against error, both methods, Pareto front
    python examples/benchmarks.py stability    # time-step factor x resolution: stable, or when and how it failed
    python examples/benchmarks.py throughput   # particle-steps/s, CG iterations, memory, compile time vs N
    python examples/benchmarks.py profile      # where a projection step's time goes (4,851 fluid particles)
    python examples/benchmarks.py peers [--install]   # SPlisHSPlasH and PySPH beside vsph_jax, one at a time
    python examples/benchmarks.py all

``--small`` runs each at a size for the test suite (seconds; the figures then mean nothing).

Definitions.

* Time-step factor f: dt = f x the method's default dt (the scene's limits at CFL 0.25: acoustic for
  wcsph, advective for isph, and the viscous and body-force limits), set directly, so f > 1 goes
  past every limit.
* Taylor-Green (Re = 100, periodic unit box, U = 1): at t = 1 the error of the maximum speed against
  e^{-8 pi^2 t/Re} and the L2 velocity error relative to the analytic field.
* Dam break (column a x 2a, a = 1 m, 5a tank): front x_max and column height (largest y of the
  fluid within 1.5 dx of the back wall) every 0.02 s to t = 0.6 s; the error is the largest
  relative deviation from the reference run, the finest resolution at the smallest factor of the
  same method (its own error is 0 and it is not drawn); the front against Martin & Moyce (1952)
  is recorded as well, a method-independent measure.
* Wall time: the run's time without compilation (``summary["run_time_s"]``); compile time is
  recorded beside it.

Failures are the solver's own faults (``vsph_jax.driver``): non-finite values, a particle out of the
domain or through a wall, the pressure solve not converging, the density error beyond the method's
tolerance (5 % isph, 15 % wcsph), and total energy above 1.05 times the start (``energy_tolerance``).
A failed run is a result: its time, step and reason are recorded.

Timings on this machine are noisy: each configuration runs alone in this process, one after another;
throughput quotes medians over repeats; the peer comparison runs each code in turn in one session, and the
dam break's wall time against DFSPH as the median of paired rounds (``--pairs``: the two processes in turn).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
PEERS_DIR = Path(os.environ.get("VSPH_PEERS_DIR", Path.home() / ".cache" / "vsph_jax" / "peers"))
ENERGY_TOLERANCE = 0.05
#: the explicit scheme's Taylor-Green remedy (vsph_jax.shifting): constant-D shifting and a 0.001 dx jitter
SHIFTING = {"shifting": "0.1", "perturbation": "0.001"}
STANDARD = {"projection": "standard"}
# the peers' dam breaks also run the standard form at this multiple of the default dt with the driver's adaptive
# halving (simulate(adaptive=True)): measured 2026-12-17, f = 3 reached t = 1 s on both geometries (3 retries
# each, the fronts at t = 0.3, 0.6 s within 0.012 m of f = 1), f = 4 failed after four halvings on SPlisHSPlasH's
ADAPTIVE_FACTOR = 3.0
# and the standard form with the speed-adaptive step (simulate(cfl=...), vsph run --cfl: each chunk at the frame
# interval / m, m from the chunk before's max speed) and the halving: measured 2026-12-17 on SPlisHSPlasH's geometry,
# cfl 0.6 / 0.75 / 0.9: 382 / 313 / 283 steps, 8.8 / 6.9 / 7.6 s run, against 378 steps, 9.4 s at 3 x the default
# dt; cfl 1.1 failed at t ~ 0.2 s after four halvings; on PySPH's geometry cfl 0.75 took 276 steps, 8.5 s
# against 265 steps, 6.6 s at 3 x (one run each); in the peers run after it 10.3 against 9.4 s and 10.1 against 6.7 s
CFL_ADAPTIVE = 0.75
# the projection's Taylor-Green settings (README, "Taylor-Green with the projection"; validate_taylor_green_shifting_isph.json)
STANDARD_TGV = STANDARD | {"shifting": "0.3", "perturbation": "0.05", "cfl": "0.5", "kernel": "wendland_c2",
                           "h_factor": "1.85", "pressure_stabilization": "0.2"}
# the projection's Taylor-Green record (README, Validation; examples/results/taylor_green_hyperviscosity/): the shift
# scaled by a speed and hyperviscosity; chosen at 50 x 50 and 100 x 100, so peers runs it beside STANDARD_TGV (the
# chart and the stability map keep STANDARD_TGV, whose per-step shift was chosen across 20-50 per side)
TGV_RECORD = STANDARD_TGV | {"shifting": "0.8", "shifting_scale": "speed", "neighbor_capacity": "1.25",
                             "hyperviscosity": "0.08"}


def variants(method: str, case: str):
    """Scene overrides to run (chart, peers), each its own curve: plain; for the explicit Taylor-Green vortex
    also with shifting; for the projection also its standard form (Scene.projection), on Taylor-Green with
    STANDARD_TGV, the settings that run there (validate_taylor_green_shifting_isph.json)."""
    if method == "wcsph":
        return [None, SHIFTING] if case == "taylor_green" else [None]
    return [None, STANDARD_TGV if case == "taylor_green" else STANDARD]


# ----------------------------------------------------------------------------------------------- runs
def machine() -> dict:
    import jax

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "jax": jax.__version__, "device": str(jax.devices()[0]), "date": time.strftime("%Y-%m-%d")}


def _scene(case: str, resolution, t_end: float, overrides: dict | None = None):
    from vsph_jax import scenes

    if case == "taylor_green":
        base = {"dx": str(1.0 / resolution), "t_end": str(t_end), "frame_interval": str(min(0.1, t_end))}
    elif case in ("dam_break", "dam_break_splishsplash", "dam_break_pysph"):
        base = {"t_end": str(t_end), "frame_interval": "0.02"}
        if resolution is not None:
            base["dx"] = str(1.0 / resolution)
    else:
        raise ValueError(f"case={case!r}; expected 'taylor_green' or 'dam_break'")
    return scenes.apply_overrides(scenes.preset(case), base | (overrides or {}))


def run_case(case: str, method: str, resolution, factor: float, t_end: float, dtype: str = "float32",
             energy_tolerance: float | None = ENERGY_TOLERANCE, overrides: dict | None = None,
             projection_options: dict | None = None, adaptive: bool = False, cfl: float | None = None) -> dict:
    """One run; returns its figures (failures included). ``resolution``: particles per unit length.
    ``adaptive``: the driver's halving of dt on a fault (``simulate(adaptive=True)``); ``cfl``: the speed-adaptive
    step (``simulate(cfl=...)``) below the frame interval, as ``vsph run --cfl`` plans it (``factor`` unused)."""

    import jax.numpy as jnp

    from vsph_jax import scenes
    from vsph_jax.driver import SimulationError, simulate

    scene = _scene(case, resolution, t_end, overrides)
    setup = scenes.build(scene, dtype=getattr(jnp, dtype), method=method)
    base_dt = setup.dt
    setup = dataclasses.replace(setup, dt=scene.frame_interval if cfl is not None else factor * base_dt)
    frames = []
    dx = scene.dx

    def on_frame(_, f):
        t = float(f["time"])
        row = {"time": t}
        if case == "taylor_green":
            row.update(scenes.taylor_green_errors(scene, f))  # where the staggered velocity lives: see there
        else:
            x = f["position"][f["kind"] == 0].astype(np.float64)
            row["front"] = float(x[:, 0].max())
            near = x[:, 0] < 1.5 * dx
            row["height"] = float(x[near, 1].max()) if near.any() else float("nan")
        frames.append(row)

    history = []
    t0 = time.perf_counter()
    failure, summary = None, None
    try:
        result = simulate(setup, method=method, on_frame=on_frame, energy_tolerance=energy_tolerance,
                          on_chunk=history.append, projection_options=projection_options, adaptive=adaptive, cfl=cfl)
        summary = result.summary
    except SimulationError as err:
        failure = {"reason": err.reason, "step": err.step, "time": err.time, "particle": err.particle}
        summary = err.summary
    wall = time.perf_counter() - t0
    out = {"case": case, "method": method, "label": method + (" + shifting" if scene.shifting > 0 else "")
           + (" standard" if method == "isph" and scene.projection == "standard" else "")
           + (" + hyperviscosity" if scene.hyperviscosity > 0 else "")
           + (f" cfl {cfl:g}" if cfl is not None else "") + (" adaptive" if adaptive else ""),
           "shifting": scene.shifting, "perturbation": scene.perturbation, "resolution": resolution, "dx": dx,
           "factor": None if cfl is not None else factor, "cfl": cfl,
           "dt": setup.dt, "dt_default": base_dt, "t_end": t_end, "particles": setup.n_fluid + setup.n_wall,
           "fluid": setup.n_fluid, "wall_time_s": wall, "failure": failure, "frames": frames,
           "max_compression": max((h["max_compression"] for h in history), default=None)}
    if summary is not None:
        # the driver fits a whole number of steps into each frame interval, so dt can come out below
        # factor x default (and is capped at the frame interval): record the dt that ran
        steps = summary["steps"] if failure is None else failure["step"]
        # with cfl the plan's dt is a ceiling: the effective factor is that of the mean step
        mean_dt = summary["dt"] if cfl is None or not steps else (failure["time"] if failure else t_end) / steps
        out.update(steps=steps, run_time_s=summary["run_time_s"], compile_time_s=summary["compile_time_s"],
                   dt=summary["dt"], dt_min=summary["dt_min"], factor_effective=mean_dt / base_dt,
                   adaptive_retries=summary["faults"]["adaptive_retries"],
                   neighbor=summary["neighbor"])  # capacity and reallocations: a reallocation recompiles a chunk
    return out


# ----------------------------------------------------------------------------------------------- errors
def read_csv(name):
    """The reference-data reader of validate_dam_break.py (one copy)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    from validate_dam_break import read_csv as read

    return read(name)


def tgv_error_at(run: dict, t: float):
    """(max-speed error, L2 error) at the frame nearest t, or None if the run did not reach t."""
    # frame times accumulate round-off (float32: 1e-5 after 10^3 steps); frames are 0.1 apart
    rows = [f for f in run["frames"] if abs(f["time"] - t) < 1e-3 * max(1.0, t)]
    if run["failure"] is not None or not rows:
        return None
    return abs(rows[0]["max_speed_error"]), rows[0]["l2_error"]


def dam_error(run: dict, ref: dict, key: str):
    """Largest |run - ref| / ref of ``key`` (front or height) over the common frames after t = 0."""
    if run["failure"] is not None or ref is None:
        return None
    t = np.array([f["time"] for f in run["frames"]])
    y = np.array([f[key] for f in run["frames"]])
    tr = np.array([f["time"] for f in ref["frames"]])
    yr = np.array([f[key] for f in ref["frames"]])
    keep = (tr > 0) & (tr <= t.max() + 1e-9) & np.isfinite(yr)
    if not keep.any():
        return None
    yi = np.interp(tr[keep], t, y)
    return float(np.max(np.abs(yi - yr[keep]) / np.abs(yr[keep])))


def _mm_early(frames, t_max: float = 0.5):
    """Max relative front error against Martin & Moyce up to t_max (a = 1 m column; before a 4 m tank's far
    wall is near), the same for every code: frames are dicts with "time" and "front"."""
    rows = [f for f in frames if f["time"] <= t_max + 1e-9]
    return dam_error_vs_martin_moyce({"failure": None, "frames": rows}) if len(rows) > 1 else None


def dam_error_vs_martin_moyce(run: dict, a: float = 1.0):
    data = read_csv("dambreak_martin_moyce_n2_2_a2.25in_tables_front.csv")
    if data is None or run["failure"] is not None:
        return None
    t = np.array([f["time"] for f in run["frames"]]) * math.sqrt(2 * 9.81 / a)
    z = np.array([f["front"] for f in run["frames"]]) / a
    keep = (data[:, 0] > 0) & (data[:, 0] <= t.max())
    if not keep.any():
        return None
    zi = np.interp(data[keep, 0], t, z)
    return float(np.max(np.abs(zi - data[keep, 1]) / data[keep, 1]))


def pareto(points):
    """Indices of the points (cost, error) not dominated by another (lower or equal in both)."""
    front = []
    for i, (c, e) in enumerate(points):
        if not any((c2 <= c and e2 <= e) and (c2 < c or e2 < e) for j, (c2, e2) in enumerate(points) if j != i):
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


# ----------------------------------------------------------------------------------------------- chart
def chart(args) -> dict:
    if args.from_json:
        old = json.loads((args.out / "bench_chart.json").read_text())
        return finish_chart(old["runs"], args, old["t_end"]["taylor_green"], old["t_end"]["dam_break"])
    if args.small:
        tgv_res, dam_res, factors, t_tgv, t_dam = [10, 14], [8, 10], [1.0, 2.0], 0.1, 0.1
    else:
        tgv_res, dam_res, factors, t_tgv, t_dam = [20, 30, 50], [10, 20, 30], [0.5, 1.0, 2.0, 4.0], 1.0, 0.6
    # read (and refused) before any run; each method's dam-break errors are against its own finest run, so
    # merged methods do not mix
    kept = _kept_runs(args, "bench_chart.json", {"taylor_green": t_tgv, "dam_break": t_dam})
    runs = []
    for method in args.methods:
        for over in variants(method, "taylor_green") if "taylor_green" in args.cases else []:
            for n in tgv_res:
                for f in factors:
                    r = run_case("taylor_green", method, n, f, t_tgv, args.dtype, overrides=over)
                    err = tgv_error_at(r, t_tgv)
                    r["error"] = None if err is None else {"max_speed": err[0], "l2": err[1]}
                    runs.append(r)
                    _say(r, "" if err is None else f"speed err {err[0]:.3g}, L2 {err[1]:.3g}")
        for over in variants(method, "dam_break") if "dam_break" in args.cases else []:
            # each variant's errors are against its own finest run
            dam = []
            for n in dam_res:
                for f in factors:
                    r = run_case("dam_break", method, n, f, t_dam, args.dtype, overrides=over)
                    dam.append(r)
                    _say(r)
            ok = [r for r in dam if r["failure"] is None]
            ref = None
            if ok:
                finest = max(r["resolution"] for r in ok)
                ref = min((r for r in ok if r["resolution"] == finest), key=lambda r: r["factor"])
            for r in dam:
                r["reference"] = r is ref
                r["error"] = None if (r is ref or ref is None or r["failure"]) else {
                    "front": dam_error(r, ref, "front"), "height": dam_error(r, ref, "height"),
                    "reference": {"resolution": ref["resolution"], "factor": ref["factor"]}}
                r["front_vs_martin_moyce"] = dam_error_vs_martin_moyce(r)
            runs.extend(dam)
    return finish_chart(kept + _dated(runs, machine()["date"]), args, t_tgv, t_dam)


def _dated(entries: list, date) -> list:
    """Copies of ``entries`` that each say when they were measured: their own ``date``, else ``date``."""
    return [dict(r, date=r.get("date", date)) for r in entries]


def _stored_report(args, name: str, field: str, t_end) -> dict | None:
    """With ``--merge``: the stored report ``OUT/name`` (None without one); refused, before any run, if its end
    times (``field``) differ from this run's."""
    path = args.out / name
    if not (args.merge and path.exists()):
        return None
    old = json.loads(path.read_text())
    if old[field] != t_end:
        raise SystemExit(f"--merge: {path} ran to {old[field]}, this run to {t_end}; rerun everything")
    return old


def _kept_runs(args, name: str, t_end: dict) -> list:
    """With ``--merge``: the stored report ``OUT/name``'s runs of the other methods and of the cases not in
    ``--cases`` (rerun one method or one case only); refused if the stored report ran to other end times."""
    old = _stored_report(args, name, "t_end", t_end)
    if old is None:
        return []
    # each kept run says when it was measured (the report's machine entry is the new run's)
    return _dated([r for r in old["runs"] if r["method"] not in args.methods or r["case"] not in args.cases],
                  old["machine"]["date"])


def finish_chart(runs, args, t_tgv, t_dam) -> dict:
    """Errors, Pareto fronts and the picture from the runs (``chart --from-json`` redoes only this)."""
    for r in runs:
        if r["case"] == "taylor_green":
            err = tgv_error_at(r, t_tgv)
            r["error"] = None if err is None else {"max_speed": err[0], "l2": err[1]}
    panels = {"taylor_green_l2": ("taylor_green", lambda r: r["error"]["l2"]),
              "taylor_green_max_speed": ("taylor_green", lambda r: r["error"]["max_speed"]),
              "dam_break_front": ("dam_break", lambda r: r["error"]["front"]),
              "dam_break_height": ("dam_break", lambda r: r["error"]["height"]),
              "dam_break_front_vs_martin_moyce": ("dam_break", lambda r: r["front_vs_martin_moyce"])}
    fronts = {}
    for name, (case, get) in panels.items():
        pts = [(r["run_time_s"], get(r), r) for r in runs
               if r["case"] == case and r["error"] is not None and get(r) is not None and get(r) > 0]
        idx = pareto([(c, e) for c, e, _ in pts])
        fronts[name] = [{"method": pts[i][2]["label"], "resolution": pts[i][2]["resolution"],
                         "factor": pts[i][2]["factor"], "run_time_s": pts[i][0], "error": pts[i][1]} for i in idx]
    report = {"benchmark": "speed against accuracy", "machine": machine(), "dtype": args.dtype,
              "energy_tolerance": ENERGY_TOLERANCE, "t_end": {"taylor_green": t_tgv, "dam_break": t_dam},
              "runs": [_strip(r) for r in runs], "pareto": fronts}
    _plot_chart(report, args.out / "bench_chart.png", panels)
    return report


def _plot_chart(report, path, panels):
    plt = _pyplot()
    names = list(panels)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4))
    colors = {"wcsph": "tab:blue", "wcsph + shifting": "tab:green", "isph": "tab:red", "isph standard": "tab:orange",
              "isph + shifting standard": "tab:purple"}
    for ax, name in zip(axes, names):
        case, get = panels[name]
        for method in colors:
            rows = [r for r in report["runs"] if r["case"] == case and r["label"] == method and r["error"] is not None
                    and get(r) is not None and get(r) > 0]
            if not rows:
                continue
            ax.loglog([r["run_time_s"] for r in rows], [get(r) for r in rows], "o", color=colors[method],
                      label=method, alpha=0.8)
            for r in rows:
                ax.annotate(f"{r['resolution']}/{r['factor']:g}", (r["run_time_s"], get(r)), fontsize=6)
        front = report["pareto"][name]
        if front:
            ax.loglog([p["run_time_s"] for p in front], [p["error"] for p in front], "k--", lw=1, label="Pareto front")
        failed = sum(1 for r in report["runs"] if r["case"] == case and r["failure"] is not None)
        ax.set(xlabel="run time (s, compile excluded)", ylabel="error", title=f"{name}\n({failed} runs failed)")
        ax.title.set_fontsize(8)
        ax.legend(fontsize=7)
    fig.suptitle("labels: resolution / time-step factor", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ----------------------------------------------------------------------------------------------- stability
def stability(args) -> dict:
    if args.small:
        dam_res, tgv_res, factors, t_dam, t_tgv = [8], [10], [1.0, 8.0], 0.1, 0.2
    else:
        dam_res, tgv_res, factors, t_dam, t_tgv = [10, 20, 30], [20, 30, 50], [0.5, 1.0, 2.0, 4.0, 8.0], 1.0, 10.0
    kept = _kept_runs(args, "bench_stability.json", {"dam_break": t_dam, "taylor_green": t_tgv})  # before any run
    runs = []
    for method in args.methods:
        for case, res, t_end in (("dam_break", dam_res, t_dam), ("taylor_green", tgv_res, t_tgv)):
            if case not in args.cases:
                continue
            for over in variants(method, case):
                for n in res:
                    for f in factors:
                        if case == "taylor_green" and f < 1 and not args.small:
                            continue  # the long runs: factors >= 1 only (time)
                        # frames every 0.1 s in the dam break: dt is capped at the frame interval
                        frames = {"frame_interval": "0.1"} if case == "dam_break" and not args.small else {}
                        r = run_case(case, method, n, f, t_end, args.dtype, overrides=(over or {}) | frames)
                        err = tgv_error_at(r, t_end) if case == "taylor_green" else None
                        r["error_at_end"] = None if err is None else {"max_speed": err[0], "l2": err[1]}
                        runs.append(r)
                        _say(r)
    methods = [m for m in ("wcsph", "isph") if m in args.methods or any(r["method"] == m for r in kept)]
    runs = kept + _dated(runs, machine()["date"])
    report = {"benchmark": "stability map", "machine": machine(), "dtype": args.dtype,
              "energy_tolerance": ENERGY_TOLERANCE, "t_end": {"dam_break": t_dam, "taylor_green": t_tgv},
              "particle_shifting": {"wcsph": SHIFTING, "isph": STANDARD_TGV},
              "runs": [_strip(r, keep_frames=False) for r in runs]}
    _plot_stability(report, args.out / "bench_stability.png", methods, factors)
    return report


def _failure_kind(reason: str | None) -> str:
    if reason is None:
        return "stable"
    table = [("non-finite", "NaN"), ("left the domain", "left domain"), ("crossed a wall", "through wall"),
             ("did not converge", "CG"), ("density error", "density"), ("energy grew", "energy")]
    return next((short for key, short in table if key in reason), "other")


def _plot_stability(report, path, methods, factors):
    plt = _pyplot()
    panels = [(m, c) for m in methods for c in ("dam_break", "taylor_green")]
    if "wcsph" in methods:
        panels.insert(panels.index(("wcsph", "taylor_green")) + 1, ("wcsph + shifting", "taylor_green"))
    if "isph" in methods:
        panels.insert(panels.index(("isph", "taylor_green")) + 1, ("isph standard", "dam_break"))
        panels.append(("isph + shifting standard", "taylor_green"))
    cols = 3 if len(panels) > 4 else 2
    rows_n = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(5.5 * cols, 3.2 * rows_n), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, (method, case) in zip(axes.flat, panels):
        rows = [r for r in report["runs"] if r["label"] == method and r["case"] == case]
        if not rows:
            ax.axis("off")
            continue
        res = sorted({r["resolution"] for r in rows})
        for r in rows:
            x, y = factors.index(r["factor"]), res.index(r["resolution"])
            kind = _failure_kind(None if r["failure"] is None else r["failure"]["reason"])
            ok = kind == "stable"
            ax.add_patch(plt.Rectangle((x - 0.5, y - 0.5), 1, 1, color="#9c9" if ok else "#e99"))
            text = "stable" if ok else f"{kind}\nt={r['failure']['time']:.3g}"
            if ok and r.get("error_at_end"):
                text += f"\nL2 {r['error_at_end']['l2']:.2f}"
            ax.text(x, y, text, ha="center", va="center", fontsize=7)
        ax.set_xlim(-0.5, len(factors) - 0.5)
        ax.set_ylim(-0.5, len(res) - 0.5)
        ax.set_xticks(range(len(factors)), [f"{f:g}" for f in factors])
        ax.set_yticks(range(len(res)), [str(n) for n in res])
        ax.set(xlabel="time-step factor (x default dt)", ylabel="particles per unit length",
               title=f"{method}, {case}, to t = {report['t_end'][case]:g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ----------------------------------------------------------------------------------------------- throughput
class _Counter:
    calls = 0


def _start_process(dtype: str) -> None:
    """The start of a benchmark's own process (see throughput): XLA's freed host buffers kept for reuse, as the vsph
    command does, before the first computation, and JAX's 64-bit mode for float64."""
    from vsph_jax.hostmemory import keep_freed_memory

    keep_freed_memory()
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)


def _chunk_steps(steps: int, n: int) -> int:
    """Steps per timed chunk at ``n`` particles per unit length: fewer for the largest sizes."""
    return steps if n < 200 else max(2, steps // 3)


def _row_in_fresh_process(call: str, timeout: float) -> dict:
    """``benchmarks.<call>`` (a dict) run in a fresh Python process; ``{"error": ...}`` if it failed or timed out."""
    code = (f"import json, sys; sys.path.insert(0, {str(HERE)!r}); import benchmarks as b; "
            f"print('ROW', json.dumps(b.{call}))")
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:g} s"}
    line = [x for x in proc.stdout.splitlines() if x.startswith("ROW ")]
    if proc.returncode != 0 or not line:
        return {"error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(line[0][4:])


def _throughput_case(method: str, n: int, dim: int, steps: int, dtype: str) -> dict:
    """The dam break from rest at ``n`` particles per unit length: its set-up, neighbour list, the state after the
    starting pressure and the compiled chunk of ``steps`` steps (the throughput's measured function)."""
    import jax
    import jax.numpy as jnp

    from vsph_jax import driver, scenes
    name = "dam_break" if dim == 2 else "dam_break_3d"
    scene = scenes.apply_overrides(scenes.preset(name), {"dx": str(1.0 / n)})
    setup = scenes.build(scene, dtype=getattr(jnp, dtype), method=method)
    system = setup.system
    search = setup.neighbor_search(format=driver.DEFAULT_FORMAT[method])
    t0 = time.perf_counter()
    nbrs = search.allocate(setup.state.position)
    allocate_s = time.perf_counter() - t0
    dt = jnp.asarray(setup.dt, getattr(jnp, dtype))

    def build(options):
        init, step = driver.make_step(method, search, options)
        state = setup.state
        if init is not None:
            state, _ = jax.jit(init)(state, nbrs, system, dt)
        return state, driver.chunk_function(step, steps)

    state, chunk = build(None)
    t0 = time.perf_counter()
    compiled = chunk.lower(state, nbrs, system, dt).compile()
    compile_s = time.perf_counter() - t0
    n_total = setup.n_fluid + setup.n_wall

    def sample():
        """Seconds of one call of the compiled chunk from the starting state (an overflow is an error)."""
        t0 = time.perf_counter()
        s, _, stats = compiled(state, nbrs, system, dt)
        jax.block_until_ready(s.position)
        elapsed = time.perf_counter() - t0
        if bool(jnp.any(stats.overflow)):
            raise RuntimeError(f"neighbour list overflowed at N = {n_total}")
        return elapsed

    return {"setup": setup, "system": system, "nbrs": nbrs, "dt": dt, "build": build, "state": state,
            "compiled": compiled, "allocate_s": allocate_s, "compile_s": compile_s, "particles": n_total,
            "sample": sample}


def _paired_flatness(method: str, sizes: list, steps: int, rounds: int, dtype: str, seconds: float = 0.4) -> dict:
    """Flatness as paired ratios: every 2D size's chunk compiled in one process, then ``rounds`` rounds, each timing
    every size in turn (the median of its chunks over ``seconds``, at least one); per round max/min over the sizes of
    the microseconds per particle-step, and the median over the rounds. A slow phase of the machine then falls on
    every size of a round alike, where the per-size processes of :func:`throughput` meet it at different times (the
    same size moved by up to 1.7 times between sweeps)."""
    _start_process(dtype)
    cases = []
    for n in sizes:
        chunk_steps = _chunk_steps(steps, n)  # as throughput's per-size processes
        c = _throughput_case(method, n, 2, chunk_steps, dtype)

        def sample(timed=c["sample"], k=chunk_steps, p=c["particles"]):  # microseconds per particle-step
            return 1e6 * timed() / k / p

        sample()  # the untimed first call (see _measure_throughput)
        cases.append((c["particles"], sample))
    per = {p: [] for p, _ in cases}
    for _ in range(rounds):
        for p, sample in cases:
            end, xs = time.perf_counter() + seconds, [sample()]
            while time.perf_counter() < end:
                xs.append(sample())
            per[p].append(float(np.median(xs)))
    return {"method": method, "dtype": dtype, "particles": [p for p, _ in cases]} | paired_flatness_of(per)


def paired_flatness_of(per: dict) -> dict:
    """The paired flatness of per-size timings ``per`` ({size: [one value per round]}, every size timed once a
    round): each round's max over min across the sizes, their median, and each size's median."""
    rounds = {len(v) for v in per.values()}
    if len(rounds) != 1 or not rounds.pop() or len(per) < 2:
        raise ValueError(f"paired_flatness_of: every size needs the same number (> 0) of rounds, and two sizes or "
                         f"more; got {({k: len(v) for k, v in per.items()})}")
    n = len(next(iter(per.values())))
    ratios = [max(v[r] for v in per.values()) / min(v[r] for v in per.values()) for r in range(n)]
    return {"us_per_particle_step_rounds": {str(p): list(v) for p, v in per.items()},
            "us_per_particle_step_median": {str(p): float(np.median(v)) for p, v in per.items()},
            "max_over_min_rounds": ratios, "max_over_min_median": float(np.median(ratios))}


def _measure_throughput(method: str, n: int, dim: int, steps: int, repeats: int, dtype: str,
                        min_seconds: float = 2.0) -> dict:
    """Step time at the start of a dam break (from rest, after the starting pressure): the median over samples of
    one compiled chunk of ``steps`` steps, each from the same starting state, after one untimed call."""
    import resource

    _start_process(dtype)
    import jax

    case = _throughput_case(method, n, dim, steps, dtype)
    setup, system, nbrs, dt, build = case["setup"], case["system"], case["nbrs"], case["dt"], case["build"]
    state, compiled, allocate_s, compile_s = case["state"], case["compiled"], case["allocate_s"], case["compile_s"]
    # one untimed call first: its one-time costs (the heap's first growth, the worker threads' start) are no
    # step's. Then every sample runs the same chunk from the same state (the steps the CG count below counts),
    # for at least min_seconds and repeats samples: at 1,058 particles a 10-step chunk takes a few ms, and three
    # samples right after compiling read 1.15-1.32 us a particle-step where a process sampling for seconds
    # read 0.52 (2026-12-18, twentieth session)
    sample = case["sample"]
    sample()
    times, t_start = [], time.perf_counter()
    while len(times) < repeats or time.perf_counter() - t_start < min_seconds:
        times.append(sample())
    # VmHWM: this process's peak resident set (ru_maxrss would carry the parent's peak across exec)
    status = Path("/proc/self/status")
    hwm = [ln for ln in status.read_text().splitlines() if ln.startswith("VmHWM:")] if status.exists() else []
    peak = float(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    mem = compiled.memory_analysis()
    xla_mb = None if mem is None else (mem.temp_size_in_bytes + mem.argument_size_in_bytes) / 2**20
    cg = None
    if method == "isph":
        # a separate pass with the operator counting its applications (host callback: not timed)
        _, counted = build({"solver": counting_solver(dtype)})
        _Counter.calls = 0
        out = counted(state, nbrs, system, dt)
        jax.block_until_ready(out[0].position)
        # per solve: one application for r0 = b - A x0, one per iteration, one for the true residual
        cg = _Counter.calls / steps - 2
    n_total = case["particles"]
    step_s = float(np.median(times)) / steps
    return {"method": method, "dimension": dim, "particles": n_total, "fluid": setup.n_fluid, "dtype": dtype,
            "steps_per_sample": steps, "samples": len(times), "sampled_s": float(np.sum(times)),
            "step_ms_median": 1e3 * step_s,
            "particle_steps_per_s": n_total / step_s, "us_per_particle_step": 1e6 * step_s / n_total,
            "cg_iterations_per_step": cg, "compile_s": compile_s, "neighbor_allocate_s": allocate_s,
            "peak_rss_mb": peak, "xla_arguments_and_temporaries_mb": xla_mb,
            "bytes_per_particle_xla": None if xla_mb is None else xla_mb * 2**20 / n_total,
            "neighbor_capacity": int(np.shape(nbrs.idx)[-1])}


def _first_step_time() -> dict:
    """Seconds from a fresh process's start to the end of the first chunk of the default scene."""
    code = ("import time; t0 = time.time()\n"
            "from vsph_jax import scenes, driver, hostmemory\n"
            "hostmemory.keep_freed_memory()\n"
            "t1 = time.time()\n"
            "s = scenes.build(scenes.preset('dam_break'))\n"
            "r = driver.simulate(s, method='wcsph', t_end=s.dt * 10, frame_interval=None)\n"
            "t2 = time.time()\n"
            "print(t1 - t0, t2 - t0, r.summary['compile_time_s'])\n")
    t0 = time.time()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    total = time.time() - t0
    imp, first, comp = (float(v) for v in out.stdout.split()[-3:])
    return {"scene": "dam_break", "method": "wcsph", "process_wall_s": total, "import_s": imp,
            "to_end_of_first_chunk_s": first, "compile_s": comp, "target_s": 30.0}


def throughput(args) -> dict:
    """Microseconds per particle-step against N, each size in a fresh process (its compile time and peak memory
    its own). The sizes run in ``args.sweeps`` sweeps in turn (all sizes, then all again): this machine has slow
    phases lasting minutes (2026-12-17: WCSPH at 1,058 particles 4.32 us in one sweep, 2.26 us minutes later),
    and a slow phase within one sweep would read as a size's cost; each size's row keeps its median over the
    sweeps, the sweeps' own values beside it."""
    if args.small:
        sizes = {"wcsph": [10, 14], "isph": [10, 14]}
        three_d, steps, repeats, min_seconds = 5, 3, 2, 0.0
    else:
        sizes = {"wcsph": [16, 32, 71, 160, 316], "isph": [16, 32, 71, 160, 316]}
        three_d, steps, repeats, min_seconds = 20, 10, 3, 2.0
    sweeps = args.sweeps if args.sweeps is not None else (1 if args.small else 3)
    runs = {}
    for sweep in range(sweeps):
        for method in args.methods:
            for n in sizes[method] + [("3d", three_d)]:
                dim, res = (3, n[1]) if isinstance(n, tuple) else (2, n)
                row = _row_in_fresh_process(f"_measure_throughput({method!r}, {res}, {dim}, "
                                            f"{_chunk_steps(steps, res)}, {repeats}, {args.dtype!r}, {min_seconds})", 400)
                if "error" in row:
                    row = {"method": method, "dimension": dim, "resolution": res, "error": row["error"]}
                runs.setdefault((method, dim, res), []).append(row)
                print(f"sweep {sweep + 1}/{sweeps}", json.dumps(row), flush=True)
    rows = []
    for group in runs.values():
        good = [r for r in group if "us_per_particle_step" in r]
        if not good:
            rows.append(group[-1])
            continue
        row = dict(good[0])
        us = [r["us_per_particle_step"] for r in good]
        row.update(us_per_particle_step=float(np.median(us)), us_per_particle_step_sweeps=us,
                   step_ms_median=float(np.median([r["step_ms_median"] for r in good])),
                   compile_s=float(np.median([r["compile_s"] for r in good])),
                   peak_rss_mb=max(r["peak_rss_mb"] for r in good), sweeps=len(good))
        row["particle_steps_per_s"] = 1e6 / row["us_per_particle_step"]
        rows.append(row)
    paired = {}
    rounds, seconds = (2, 0.0) if args.small else (7, 0.4)
    for method in args.methods:
        paired[method] = _row_in_fresh_process(f"_paired_flatness({method!r}, {sizes[method]!r}, {steps}, {rounds}, "
                                               f"{args.dtype!r}, {seconds})", 1200)
        print("paired flatness", json.dumps(paired[method]), flush=True)
    first = _first_step_time()
    print("first step:", first, flush=True)
    path = args.out / "bench_throughput.json"
    old = json.loads(path.read_text()) if args.merge and path.exists() else None
    report = merge_throughput(old, rows, args.methods, args.dtype, first, paired)
    _plot_throughput(report, args.out / "bench_throughput.png")
    return report


def merge_throughput(old: dict | None, rows: list, methods, dtype: str, first: dict, paired: dict | None = None) -> dict:
    """The throughput report of ``rows`` (the methods run now), with ``old``'s rows of the other methods kept
    (``--merge``; each row says when it was measured) and each method's 2D flatness, max over min of the
    microseconds per particle-step: of the per-size medians (``flatness_max_over_min_2d``) and, where measured, as
    the median of paired rounds (``flatness_paired_2d``, :func:`_paired_flatness`)."""
    today = machine()["date"]
    rows = _dated(rows, today)
    paired = {m: dict(v, date=today) for m, v in (paired or {}).items()}
    if old is not None:
        rows = _dated([r for r in old["rows"] if r["method"] not in methods], old.get("machine", {}).get("date")) + rows
        paired = {m: v for m, v in old.get("flatness_paired_2d", {}).items() if m not in methods} | paired
    flat = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        per = [r["us_per_particle_step"] for r in rows if r["method"] == method and r.get("dimension") == 2
               and "us_per_particle_step" in r]
        flat[method] = None if not per else max(per) / min(per)
    return {"benchmark": "throughput", "machine": machine(), "dtype": dtype, "scene": "dam_break from rest",
            "rows": rows, "first_step": first, "flatness_max_over_min_2d": flat, "flatness_paired_2d": paired,
            "flatness_target": 1.5}


def _plot_throughput(report, path):
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for method, c in (("wcsph", "tab:blue"), ("isph", "tab:red")):
        rows = [r for r in report["rows"] if r["method"] == method and r.get("dimension") == 2 and "particles" in r]
        if not rows:
            continue
        n = [r["particles"] for r in rows]
        a1.loglog(n, [r["us_per_particle_step"] for r in rows], "o-", color=c, label=f"{method} 2D")
        rows3 = [r for r in report["rows"] if r["method"] == method and r.get("dimension") == 3 and "particles" in r]
        a1.loglog([r["particles"] for r in rows3], [r["us_per_particle_step"] for r in rows3], "s", color=c,
                  label=f"{method} 3D")
        if method == "isph":
            a2.semilogx(n, [r["cg_iterations_per_step"] for r in rows], "o-", color=c, label="CG iterations / step")
    a1.set(xlabel="particles", ylabel="microseconds per particle-step", title="step cost (CPU)")
    a2.set(xlabel="particles", ylabel="CG iterations per step", title="isph pressure solve")
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def counting_solver(dtype: str):
    """The projection's default CG (``projection.default_solver``) with its operator counting its applications
    in ``_Counter.calls`` (a host callback: for counting passes only, never timed ones)."""
    import jax
    import jax.numpy as jnp

    from vsph_jax.projection import ConjugateGradient, default_solver

    def count():
        _Counter.calls += 1

    class Counting(ConjugateGradient):
        def solve_deferred(self, operator, rhs, diagonal, n_, scale, guess=None):  # what the step calls
            def op(v):
                jax.debug.callback(count)
                return operator(v)

            return super().solve_deferred(op, rhs, diagonal, n_, scale, guess=guess)

    default = default_solver(getattr(jnp, dtype))
    return Counting(**{f.name: getattr(default, f.name) for f in dataclasses.fields(default)})


# ----------------------------------------------------------------------------------------------- profile
def profile(args) -> dict:
    """Where a projection step's time goes, at SPlisHSPlasH's dam break (4,851 fluid particles), t = 0.3 s, in the
    standard form (``projection = "standard"``, the scene's unilateral walls: the form that reaches t = 1 s there).

    Each part is its own jitted function, timed as the median of repeats, on the pairs the step uses (dense: those
    within the kernel support, ``compact_pairs``; 'pairs within the support' times that selection); parts that
    need the pressure system build it inside and the build's time is subtracted. 'CG solve from zero' solves the paper's-form
    right-hand side without its free-surface (Dirichlet) part from zero, at the step's tolerance and scale (a
    measure of the solver, not of the step, whose CG starts from the last step's pressure); 'whole step' is one
    whole step, timed the same way, with a list that needs no rebuild, 'whole step with its rebuild' the same step
    with the state's own list (which must be rebuilt: every other step from t ~ 0.3 s in this run), and 'operator
    applications a step' counts, in a separate pass, those of the step's solves (both, where unilateral walls
    release some: the CG iterations, the initial and the true residual).
    """
    import jax
    import jax.numpy as jnp

    from vsph_jax import driver, scenes
    from vsph_jax import projection as P
    from vsph_jax.lagrangian import rayleigh_dissipation
    from vsph_jax.neighbors import pairs_of

    scene = _scene("dam_break_splishsplash", None, 1.0, STANDARD)
    if args.small:
        scene = scenes.apply_overrides(scene, {"dx": "0.1"})
    setup = scenes.build(scene, dtype=getattr(jnp, args.dtype), method="isph")
    system, dt = setup.system, jnp.asarray(setup.dt, getattr(jnp, args.dtype))
    rows = {}
    for fmt in ("dense", "sparse"):
        search = setup.neighbor_search(format=fmt)
        nbrs = search.allocate(setup.state.position)
        init, step = driver.make_step("isph", search, scene.projection_options)
        state, _ = jax.jit(init)(setup.state, nbrs, system, dt)
        warm = 30 if args.small else 300
        state, nbrs, _ = driver.chunk_function(step, warm)(state, nbrs, system, dt)
        x, v, p = state.position, state.velocity, state.pressure_half
        repeats = 7

        def timed(fn, *a):
            f = jax.jit(fn)
            jax.block_until_ready(f(*a))
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(f(*a))
                ts.append(time.perf_counter() - t0)
            return 1e3 * float(np.median(ts))

        def pairs_at(x, nb):  # the step's pairs: those within the kernel support (dense; see compact_pairs)
            return P.step_pairs(x, pairs_of(nb), system, search)[0]

        def ps_of(x, nb):
            return P.pressure_system(x, system, pairs_at(x, nb), dt, 0.95, 0.05)

        def system_build(x, nb):
            ps = ps_of(x, nb)
            return ps.rho, ps.jacobi_diagonal(), ps.stab_w

        def rhs_of(ps, x, nb, with_scale=False):
            force = P.explicit_force(x, v, p, system, ps)
            fluid = system.particles.fluid[:, None]
            vt = jnp.where(fluid, v + dt * force / system.particles.mass[:, None], v)
            b = ps.restrict(ps.weight * ps.density_rate(vt + v))
            if not with_scale:
                return b
            # the step's convergence scale (projection.fractional_step's rhs_scale)
            speed = jnp.linalg.norm(vt, axis=-1) + jnp.linalg.norm(v, axis=-1)
            typical = ps.restrict(ps.weight * system.model.rest_density * speed / system.model.h)
            return b, jnp.linalg.norm(jnp.where(ps.constrained, typical, 0.0))

        def with_cg(x, nb):
            ps = ps_of(x, nb)
            b, scale = rhs_of(ps, x, nb, with_scale=True)
            y, info = P.default_solver(getattr(jnp, args.dtype)).solve(
                ps.apply, jnp.where(ps.constrained, b, 0.0), ps.jacobi_diagonal(), b.shape[0], scale)
            return y, info.residual

        def one_apply(x, nb):  # 20 applications, so that the build's time (subtracted) does not drown one
            ps = ps_of(x, nb)
            return jax.lax.fori_loop(0, 20, lambda i, y: ps.rho + 1e-3 * ps.apply(y), ps.rho)

        fresh = dataclasses.replace(nbrs, reference_position=system.space.internal(x))
        build = timed(system_build, x, nbrs)
        parts = {
            # the list as just rebuilt at x (this state's own list needs a rebuild: its reference positions are
            # those of an earlier step), so that the update finds nothing to do
            "neighbour update": timed(lambda x, nb: search.update(x, nb).idx, x, fresh),
            # the same update when the list must be rebuilt (its reference positions moved beyond skin / 2):
            # every other step of this run from t ~ 0.3 s, where the fastest particles move ~ skin / 2 per step
            "neighbour rebuild": timed(lambda x, nb: search.update(x, nb).idx, x, dataclasses.replace(
                nbrs, reference_position=nbrs.reference_position + setup.skin)),
            "pairs within the support (compaction)": timed(lambda x, nb: pairs_at(x, nb).j, x, nbrs),
            "pressure system (density, Jacobian blocks, Jacobi diagonal, stabilisation)": build,
            "predictor forces (gravity, pressure by G^T, Rayleigh viscosity)":
                timed(lambda x, nb: rhs_of(ps_of(x, nb), x, nb), x, nbrs) - build,
            "of which Rayleigh viscosity": timed(lambda x, nb: jax.grad(rayleigh_dissipation, argnums=1)(
                x, v, system, pairs_at(x, nb), ps_of(x, nb).rho), x, nbrs) - timed(lambda x, nb: ps_of(x, nb).rho, x, nbrs),
            "one operator application": (timed(one_apply, x, nbrs) - build) / 20,
            "CG solve from zero": timed(with_cg, x, nbrs) - timed(lambda x, nb: rhs_of(ps_of(x, nb), x, nb), x, nbrs),
            "whole step": timed(lambda s, nb: step(s, nb, system, dt), state, fresh),
            "whole step with its rebuild": timed(lambda s, nb: step(s, nb, system, dt), state, nbrs),
        }
        _, counted = driver.make_step("isph", search, scene.projection_options | {"solver": counting_solver(args.dtype)})
        _Counter.calls = 0
        jax.block_until_ready(jax.jit(counted)(state, nbrs, system, dt)[0].position)
        parts["operator applications a step"] = _Counter.calls
        rows[fmt] = parts
        print(fmt, json.dumps(parts, indent=1), flush=True)
    report = {"benchmark": "projection step profile", "machine": machine(), "dtype": args.dtype,
              "scene": scene.name, "particles": setup.n_fluid + setup.n_wall, "fluid": setup.n_fluid,
              "state_time_s": float(state.time), "ms": rows}
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    names = [k for k in rows["dense"] if k not in ("whole step", "whole step with its rebuild",
                                                   "operator applications a step")]
    for i, fmt in enumerate(("dense", "sparse")):
        ax.barh([j + 0.4 * i for j in range(len(names))], [rows[fmt][k] for k in names], height=0.4, label=fmt)
    ax.set_yticks([j + 0.2 for j in range(len(names))], [n[:48] for n in names], fontsize=7)
    ax.set(xlabel="ms", title=f"projection step at {setup.n_fluid} fluid particles (whole step: "
                              f"{rows['dense']['whole step']:.0f} ms dense, {rows['sparse']['whole step']:.0f} ms sparse, without a rebuild)")
    ax.title.set_fontsize(8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "bench_profile.png", dpi=110)
    return report


# ----------------------------------------------------------------------------------------------- peers
SPLISHSPLASH_SCENE = {
    "Configuration": {"pause": False, "stopAt": 1.0, "sim2D": True, "particleRadius": 0.01, "simulationMethod": 4,
                      "gravitation": [0, -9.81, 0], "cflMethod": 1, "cflFactor": 1, "cflMaxTimeStepSize": 0.005,
                      "boundaryHandlingMethod": 0, "enableVTKExport": True, "dataExportFPS": 10,
                      "particleAttributes": "velocity;density",
                      "DFSPH": {"minIterations": 2, "maxIterations": 100, "maxError": 0.1, "maxIterationsV": 100,
                                "maxErrorV": 0.1, "enableDivergenceSolver": True},
                      "IISPH": {"minIterations": 2, "maxIterations": 100, "maxError": 0.1}},
    "Materials": [{"id": "Fluid", "density0": 1000, "viscosityMethod": 1, "Standard viscosity": {"viscosity": 0.01}}],
    # a 5 x 3 m box (the unit box scaled, inside out: a wall); the column 0.98 x 1.98 m at its left wall,
    # 49 x 99 = 4,851 particles of radius 0.01 (the sampling needs end = 0.99 / 1.99 to give 49 and 99)
    "RigidBodies": [{"geometryFile": None, "translation": [2.5, 1.5, 0], "rotationAxis": [1, 0, 0],
                     "rotationAngle": 0, "scale": [5, 3, 1], "isDynamic": False, "isWall": True, "mapInvert": True,
                     "mapThickness": 0.0, "mapResolution": [30, 30, 20]}],
    "FluidBlocks": [{"denseMode": 0, "start": [0.0, 0.0, -1], "end": [0.99, 1.99, 1],
                     "translation": [0.01, 0.01, 0.0], "scale": [1, 1, 1]}],
}


def install_peers(peers_dir: Path) -> None:
    """Each peer into its own virtual environment (PEERS.md: what was seen installing them here)."""
    peers_dir.mkdir(parents=True, exist_ok=True)
    plans = {"splishsplash": [["pysplishsplash", "meshio"]],
             "pysph": [["-U", "pip", "setuptools", "wheel"], ["pysph", "matplotlib", "scipy"]]}
    for name, installs in plans.items():
        venv = peers_dir / name
        if (venv / "bin" / "python").exists():
            continue
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        for pkgs in installs:
            subprocess.run([str(venv / "bin" / "pip"), "install", "-q", *pkgs], check=True)


def _splishsplash(method_id: int, max_dt: float, workdir: Path, t_end: float) -> dict | None:
    venv = PEERS_DIR / "splishsplash"
    splash = venv / "bin" / "splash"
    if not splash.exists():
        return None
    scene = json.loads(json.dumps(SPLISHSPLASH_SCENE))
    scene["Configuration"].update(simulationMethod=method_id, cflMaxTimeStepSize=max_dt, stopAt=t_end)
    scene["RigidBodies"][0]["geometryFile"] = str(venv / "bin" / "data" / "models" / "UnitBox.obj")
    if workdir.exists():
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True)
    (workdir / "scene.json").write_text(json.dumps(scene, indent=1))
    env = dict(os.environ, LD_PRELOAD="/lib/x86_64-linux-gnu/libGLdispatch.so.0")
    t0 = time.perf_counter()
    proc = subprocess.run([str(splash), "--no-gui", "--no-initial-pause", "--output-dir", str(workdir / "out"),
                           str(workdir / "scene.json")], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    log = proc.stdout + proc.stderr

    def number(pattern):
        m = re.search(pattern, log)
        return float(m.group(1)) if m else None

    front_code = ("import glob, json, re, meshio\n"
                  "rows = []\n"
                  f"for f in glob.glob({str(workdir / 'out' / 'vtk' / 'ParticleData_Fluid_*.vtk')!r}):\n"
                  "    k = int(re.findall(r'_(\\d+)\\.vtk', f)[0]); p = meshio.read(f).points\n"
                  "    rows.append((k, float(p[:, 0].max()), float(p[:, 1].max()), int(len(p))))\n"
                  "print(json.dumps(sorted(rows)))\n")
    fr = subprocess.run([str(venv / "bin" / "python"), "-c", front_code], capture_output=True, text=True)
    rows = json.loads(fr.stdout) if fr.returncode == 0 and fr.stdout.strip() else []
    fps = scene["Configuration"]["dataExportFPS"]
    mean_dt = number(r"Average number: Time step size: ([0-9.eE+-]+)")
    return {"code": "SPlisHSPlasH", "method": {4: "DFSPH", 3: "IISPH"}[method_id], "max_dt": max_dt,
            "returncode": proc.returncode, "wall_time_s": wall, "fluid": rows[0][3] if rows else None,
            "mean_dt": mean_dt, "steps": None if not mean_dt else int(round(t_end / mean_dt)),
            "pressure_iterations_per_step": number(r"Average number: (?:DFSPH|IISPH) - iterations: ([0-9.eE+-]+)"),
            "front": [{"time": (k - 1) / fps, "front": x} for k, x, _, _ in rows],
            "max_height": max((y for _, _, y, _ in rows), default=None)}


def _pysph_exe() -> Path:
    return PEERS_DIR / "pysph" / "bin" / "pysph"


def _pysph(example: str, extra: list, workdir: Path) -> dict | None:
    exe = _pysph_exe()
    if not exe.exists():
        return None
    if workdir.exists():
        shutil.rmtree(workdir)
    # a first run compiles C++ for minutes and caches it in ~/.pysph: warm it with a tiny end time
    subprocess.run([str(exe), "run", example, *extra[:-2], "--tf", "1e-4", "-d", str(workdir / "warm"),
                    "--disable-output", "-q"], capture_output=True, text=True)
    t0 = time.perf_counter()
    proc = subprocess.run([str(exe), "run", example, *extra, "-d", str(workdir / "out"), "-q"], capture_output=True,
                          text=True)
    wall = time.perf_counter() - t0
    return {"code": "PySPH", "example": example, "args": extra, "returncode": proc.returncode, "wall_time_s": wall,
            "out": str(workdir / "out"), "stderr_tail": proc.stderr[-500:] if proc.returncode else ""}


def _pysph_json(code: str) -> dict:
    """Run ``code`` in PySPH's venv; its printed JSON, or the error's tail."""
    proc = subprocess.run([str(PEERS_DIR / "pysph" / "bin" / "python"), "-c", code], capture_output=True, text=True)
    return json.loads(proc.stdout) if proc.returncode == 0 else {"error": proc.stderr[-500:]}


def _pysph_dam_front(out: str) -> dict:
    code = ("import json, sys\n"
            "from pysph.solver.utils import get_files, load\n"
            f"files = get_files({out!r})\n"
            "rows = []\n"
            "for f in files:\n"
            "    d = load(f); a = d['arrays']['fluid']; t = float(d['solver_data']['t'])\n"
            "    rows.append({'time': t, 'front': float(a.x.max()), 'fluid': int(a.get_number_of_particles()),\n"
            "                 'dt': float(d['solver_data']['dt']), 'count': int(d['solver_data']['count'])})\n"
            "walls = [k for k in load(files[0])['arrays'] if k != 'fluid']\n"
            "n_w = sum(load(files[0])['arrays'][k].get_number_of_particles() for k in walls)\n"
            "print(json.dumps({'rows': rows, 'wall_particles': n_w}))\n")
    return _pysph_json(code)


def _pysph_tgv_errors(out: str) -> dict:
    code = ("import json, numpy as np, glob\n"
            f"f = glob.glob({out!r} + '/results.npz')[0]\n"
            "d = np.load(f)\n"
            "t = d['t']; decay = d['decay']; ex = d['decay_ex']\n"
            "err = np.abs(decay / ex - 1)\n"
            "print(json.dumps({'t': t.tolist(), 'max_speed_error': err.tolist(), 'keys': list(d.keys()),\n"
            "                  'l1': d['l1'].tolist() if 'l1' in d else None}))\n")
    return _pysph_json(code)


#: SPlisHSPlasH's runs of the dam break: (its simulationMethod id, cflMaxTimeStepSize)
DFSPH_RUN, IISPH_RUN = (4, 0.005), (3, 0.001)
#: the ``vsph run`` command whose wall time the paired rounds set against DFSPH's (the ``cfl`` row of the peers' runs)
PAIRED_COMMAND = ["run", "dam_break_splishsplash", "--method", "isph", "--set", "projection=standard", "--adaptive",
                  "--cfl", str(CFL_ADAPTIVE), "--no-vtk", "--no-progress"]


def _vsph_process(t_end: float, out: Path, dtype: str) -> dict:
    """``vsph run`` (PAIRED_COMMAND) in a fresh process, as a user runs it: its summary's run and compile times and
    the whole process's wall time (import, scene build, compilation, run, frames written)."""
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "vsph_jax.cli", *PAIRED_COMMAND, "--t-end", str(t_end),
                           "--dtype", dtype, "--out", str(out)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    summary_path = out / "summary.json"
    if proc.returncode != 0 or not summary_path.exists():
        return {"returncode": proc.returncode, "process_wall_s": wall, "error": proc.stderr.strip()[-300:]}
    s = json.loads(summary_path.read_text())
    return {"returncode": proc.returncode, "process_wall_s": wall, "run_time_s": s["run_time_s"],
            "compile_time_s": s["compile_time_s"], "steps": s["steps"], "status": s.get("status")}


def paired_rounds(rounds: int, t_end: float, work: Path, dtype: str) -> dict | None:
    """The dam break's wall-time comparison as paired ratios: ``rounds`` rounds, each running DFSPH's process and
    ``vsph run`` (PAIRED_COMMAND, a fresh process) one after the other, the order alternating between rounds; per
    round our run time (and our whole process) over DFSPH's whole process, and the medians. A single pair of runs
    moves with this machine's load by up to 1.5 times (2026-12-24: 0.75-1.49 per pair); the rounds' median is the
    comparison. None if SPlisHSPlasH is not installed."""
    if not (PEERS_DIR / "splishsplash" / "bin" / "splash").exists():
        return None
    rows = []
    for k in range(rounds):
        order = ("dfsph", "vsph") if k % 2 else ("vsph", "dfsph")
        got = {}
        for who in order:
            if who == "dfsph":
                r = _splishsplash(*DFSPH_RUN, work / "pair_dfsph", t_end)
                got[who] = {"wall_time_s": r["wall_time_s"], "steps": r["steps"], "returncode": r["returncode"]}
            else:
                got[who] = _vsph_process(t_end, work / "pair_vsph", dtype)
        row = {"round": k + 1, "order": list(order), "dfsph": got["dfsph"], "vsph_jax": got["vsph"]}
        rows.append(row)
        print("paired round", json.dumps(row), flush=True)
    return {"command": "vsph " + " ".join(PAIRED_COMMAND) + f" --t-end {t_end:g} --dtype {dtype}",
            "against": "SPlisHSPlasH DFSPH, its whole process (scene set-up included)"} | summarise_pairs(rows)


def summarise_pairs(rows: list) -> dict:
    """Per round (``{"dfsph": {"wall_time_s", "returncode"}, "vsph_jax": {"run_time_s", "process_wall_s", "status"}}``)
    our run time and our whole process over DFSPH's process, and the medians over the rounds where both ran to the
    end (a failed round is kept in ``rounds``, without ratios, and left out of the medians)."""
    rows = [dict(r) for r in rows]
    for r in rows:
        d, v = r["dfsph"], r["vsph_jax"]
        if d.get("returncode") == 0 and "run_time_s" in v and v.get("status") == "ok":
            r["ratio_run"] = v["run_time_s"] / d["wall_time_s"]
            r["ratio_process"] = v["process_wall_s"] / d["wall_time_s"]
    good = [r for r in rows if "ratio_run" in r]

    def med(key, who=None):
        vals = [r[who][key] if who else r[key] for r in good]
        return float(np.median(vals)) if vals else None

    return {"rounds": rows, "median_ratio_run": med("ratio_run"), "median_ratio_process": med("ratio_process"),
            "median_vsph_run_time_s": med("run_time_s", "vsph_jax"),
            "median_vsph_process_s": med("process_wall_s", "vsph_jax"),
            "median_dfsph_wall_time_s": med("wall_time_s", "dfsph")}


def peers(args) -> dict:
    if args.install:
        install_peers(PEERS_DIR)
    t_end = 0.2 if args.small else 1.0
    old = _stored_report(args, "bench_peers.json", "t_end_dam_break", t_end)
    work = Path(args.work)
    results = {"splishsplash": [], "pysph": [], "vsph_jax": []}
    dam, tgv = "dam_break" in args.cases, "taylor_green" in args.cases
    # vsph_jax: the projection at SPlisHSPlasH's geometry (dam_break_splishsplash), the paper's form and the
    # standard form, default and doubled dt; and the standard form at ADAPTIVE_FACTOR times the default dt with
    # the driver's adaptive halving (a chunk that faults is redone at dt / 2: the far-wall impact), and the same
    # with the speed-adaptive step at CFL_ADAPTIVE: (scene overrides, dt factor, adaptive, cfl)
    runs = [(over, f, False, None) for over in (variants("isph", "dam_break")[:1 if args.small else None] if dam else [])
            for f in ([1.0] if args.small else [1.0, 2.0])]
    if dam and not args.small:
        runs += [(STANDARD, ADAPTIVE_FACTOR, True, None), (STANDARD, 1.0, True, CFL_ADAPTIVE)]
    for over, f, adaptive, cfl in runs:
        r = run_case("dam_break_splishsplash", "isph", None, f, t_end, args.dtype, overrides=over, adaptive=adaptive,
                     cfl=cfl)
        results["vsph_jax"].append(_strip(r) | {"front": [{"time": x["time"], "front": x["front"]}
                                                          for x in r["frames"]]})
        _say(r)
    for method_id, max_dt in ((DFSPH_RUN, IISPH_RUN) if dam else ()):
        r = _splishsplash(method_id, max_dt, work / f"splash_{method_id}", t_end)
        if r is None:
            print("SPlisHSPlasH not installed (run with --install); skipped", flush=True)
            break
        results["splishsplash"].append(r)
        print({k: r[k] for k in ("method", "wall_time_s", "steps", "fluid")}, flush=True)
    if not args.small:
        # vsph_jax at PySPH's dam_break_2d geometry and particle count (scene dam_break_pysph), both forms, and the
        # standard form at ADAPTIVE_FACTOR times the default dt with adaptive halving, and at CFL_ADAPTIVE
        for over, f, adaptive, cfl in ([(v, 1.0, False, None) for v in variants("isph", "dam_break")]
                                       + [(STANDARD, ADAPTIVE_FACTOR, True, None), (STANDARD, 1.0, True, CFL_ADAPTIVE)]
                                       if dam else []):
            r = run_case("dam_break_pysph", "isph", None, f, t_end, args.dtype, overrides=over, adaptive=adaptive,
                         cfl=cfl)
            results["vsph_jax"].append(_strip(r) | {"front": [{"time": x["time"], "front": x["front"]}
                                                              for x in r["frames"]],
                                                    "front_vs_martin_moyce_to_0.5s": _mm_early(r["frames"])})
            _say(r)
        installed = _pysph_exe().exists()
        if not installed:
            print("PySPH not installed (run with --install); skipped", flush=True)
        if installed and dam:
            r = _pysph("dam_break_2d", ["--scheme", "sisph", "--openmp", "--tf", str(t_end)], work / "pysph_dam")
            r["front"] = _pysph_dam_front(r["out"])
            r["front_vs_martin_moyce_to_0.5s"] = _mm_early(r["front"]["rows"])
            results["pysph"].append(r)
            print({k: r[k] for k in ("example", "wall_time_s", "returncode")}, flush=True)
        if installed and tgv:
            r = _pysph("taylor_green", ["--scheme", "sisph", "--re", "100", "--nx", "50", "--openmp", "--tf", "2.0"],
                       work / "pysph_tgv")
            r["errors"] = _pysph_tgv_errors(r["out"])
            results["pysph"].append(r)
            print({k: r[k] for k in ("example", "wall_time_s", "returncode")}, flush=True)
        for method in (args.methods if tgv else []):
            for over in variants(method, "taylor_green") + ([TGV_RECORD] if method == "isph" else []):
                r = run_case("taylor_green", method, 50, 1.0, 2.0, args.dtype, overrides=over)
                e = tgv_error_at(r, 2.0)
                results["vsph_jax"].append(_strip(r) | {"error_at_2": e, "max_speed_error_max": max(
                    (abs(x["max_speed_error"]) for x in r["frames"]), default=None)})
                _say(r)
    today = machine()["date"]
    for entries in results.values():
        for r in entries:
            r.setdefault("date", today)
    if old is not None:
        # keep the stored runs of the cases not rerun (each entry says when it was measured)
        old_date = old.get("machine", {}).get("date")

        def case_of(r):
            name = r.get("case") or r.get("example") or "dam_break"  # SPlisHSPlasH's entries: the dam break
            return "taylor_green" if name.startswith("taylor_green") else "dam_break"

        for code, entries in old.get("results", {}).items():
            kept = _dated([r for r in entries if case_of(r) not in args.cases], old_date)
            results[code] = kept + results.get(code, [])
    report = {"benchmark": "peers", "machine": machine(), "t_end_dam_break": t_end, "results": results}
    pairs = paired_rounds(args.pairs, t_end, work, args.dtype) if dam and args.pairs > 0 else None
    if pairs is not None:
        report["dam_break_pairs"] = pairs | {"date": today}
    elif old is not None and "dam_break_pairs" in old:
        report["dam_break_pairs"] = old["dam_break_pairs"]  # kept (dated) when the dam break was not rerun
    _plot_peers(report, args.out / "bench_peers.png")
    return report


def _plot_peers(report, path):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in report["results"]["vsph_jax"]:
        if r["case"] == "dam_break_splishsplash" and r.get("front"):
            ax.plot([p["time"] for p in r["front"]], [p["front"] for p in r["front"]],
                    label=f"vsph_jax {r['label']} dt x{_factor(r):.3g} ({r['wall_time_s']:.0f} s"
                          + (f", fails t = {r['failure']['time']:.2f})" if r.get("failure") else ")"))
    for r in report["results"]["splishsplash"]:
        if r["front"]:
            ax.plot([p["time"] for p in r["front"]], [p["front"] for p in r["front"]], "o--",
                    label=f"SPlisHSPlasH {r['method']} ({r['wall_time_s']:.1f} s)")
    ax.set(xlabel="t (s)", ylabel="front x (m)", title="dam break, 4,851 fluid particles")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ----------------------------------------------------------------------------------------------- common
def _strip(r: dict, keep_frames: bool = True) -> dict:
    return r if keep_frames else {k: v for k, v in r.items() if k != "frames"}


def _factor(r) -> float:
    """The run's dt over the default: the planned factor, or with ``cfl`` that of the mean step."""
    return r["factor"] if r.get("factor") is not None else r.get("factor_effective", math.nan)


def _say(r, extra=""):
    status = "ok" if r["failure"] is None else f"FAILED at t = {r['failure']['time']:.3g}: {r['failure']['reason']}"
    print(f"{r['case']} {r['label']} res {r['resolution']} f {_factor(r):.3g}: "
          f"{r.get('steps')} steps, "
          f"{r.get('run_time_s', float('nan')):.2f} s run, {status} {extra}", flush=True)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("chart", "stability", "throughput", "profile", "peers", "all"))
    ap.add_argument("--methods", nargs="+", default=["wcsph", "isph"], choices=("wcsph", "isph"))
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--small", action="store_true", help="tiny sizes (the test suite)")
    ap.add_argument("--sweeps", type=int, default=None, help="throughput: sweeps over the sizes, in turn (default 3; "
                    "1 with --small); each size's median is kept")
    ap.add_argument("--cases", nargs="+", default=["dam_break", "taylor_green"], choices=("dam_break", "taylor_green"),
                    help="chart, stability, peers: the cases to run (with --merge the others' stored runs are kept)")
    ap.add_argument("--install", action="store_true", help="peers: install each peer into its own venv first")
    ap.add_argument("--pairs", type=int, default=None, help="peers: rounds of DFSPH against `vsph run` in turn for "
                    "the dam break's paired wall-time ratio (default 7; 0 skips them; 1 with --small)")
    ap.add_argument("--work", default="/tmp/vsph_peers_work", help="peers: scratch folder for their outputs")
    ap.add_argument("--merge", action="store_true", help="chart, stability, peers, throughput: keep the other methods' (peers: "
                                                           "cases') runs of the existing OUT/bench_<what>.json")
    ap.add_argument("--from-json", action="store_true", help="chart: recompute errors and the picture from the "
                                                                 "runs in OUT/bench_chart.json")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default examples/results; runs/small with --small)")
    args = ap.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else RESULTS
    if args.pairs is None:
        args.pairs = 1 if args.small else 7
    if args.pairs < 0:
        ap.error(f"--pairs must be 0 or more, got --pairs={args.pairs}")
    import jax

    if args.dtype == "float64":  # JAX's 64-bit mode before any computation (scenes.build refuses float64 without it)
        jax.config.update("jax_enable_x64", True)
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    args.out.mkdir(parents=True, exist_ok=True)
    todo = ("chart", "stability", "throughput", "profile", "peers") if args.what == "all" else (args.what,)
    for what in todo:
        report = {"chart": chart, "stability": stability, "throughput": throughput, "profile": profile,
                  "peers": peers}[what](args)
        path = args.out / f"bench_{what}.json"
        path.write_text(json.dumps(report, indent=1))
        print(f"wrote {path} and .png", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
