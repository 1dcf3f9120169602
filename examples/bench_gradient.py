"""Cost of a rollout gradient relative to the forward rollout, and its memory, plain vs checkpointed.

For a Taylor-Green box (explicit scheme, float64) and a few step counts n: the run time of the
jitted forward rollout, of the jitted gradient of a loss of it (Plain and Checkpointed.sqrt(), each
with the explicit step's two reverse-mode adjoints, ``autodiff`` and ``symmetric``, and with the symmetric
adjoint also Checkpointed.sqrt(save_forces=True), ``checkpointed_forces``; for the projection also
Checkpointed.sqrt(save_solves=True), ``checkpointed_solves``), and
XLA's temporary-buffer size of each compiled function (``compiled.memory_analysis()``: the peak
working memory XLA plans for, the quantity checkpointing reduces). Writes
examples/results/bench_gradient.json and bench_gradient.png (bench_gradient[_isph][_side<S>].* with
--method isph and --side S).

    python examples/bench_gradient.py                 # n = 50, 100, 200, 400 on 20 x 20
    python examples/bench_gradient.py --small         # n = 20, 40, 80 on 10 x 10
    python examples/bench_gradient.py --side 40 --steps 50 100 200   # 1,600 particles
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vsph_jax import inverse, rollout, scenes  # noqa: E402
from vsph_jax.driver import make_step  # noqa: E402
from vsph_jax.projection import ConjugateGradient  # noqa: E402


VARIANTS = (("autodiff", "plain"), ("autodiff", "checkpointed"), ("symmetric", "plain"),
            ("symmetric", "checkpointed"), ("symmetric", "checkpointed_forces"))


def paired_ratios(fwd, grads, inputs, repeats):
    """Run the forward and each gradient in turn, ``repeats`` times; the median forward time and,
    per gradient, the median of its time over the forward time of the same round (a paired ratio:
    the machine's load changes between rounds, much less within one)."""
    for f in (fwd, *grads.values()):
        jax.block_until_ready(f(*inputs))
    forward, ratios = [], {k: [] for k in grads}
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(*inputs))
        tf = time.perf_counter() - t0
        forward.append(tf)
        for k, g in grads.items():
            t0 = time.perf_counter()
            jax.block_until_ready(g(*inputs))
            ratios[k].append((time.perf_counter() - t0) / tf)
    return float(np.median(forward)), {k: float(np.median(r)) for k, r in ratios.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true")
    p.add_argument("--steps", type=int, nargs="+", default=None)
    p.add_argument("--side", type=int, default=None, help="particles per side")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--method", choices=("wcsph", "isph"), default="wcsph",
                   help="isph: the projection's standard form with shifting (the settings that keep the vortex "
                        "running), CG tol 1e-8, default adjoint only")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default examples/results; runs/small with --small)")
    args = p.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else Path(__file__).resolve().parent / "results"
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    side = args.side or (10 if args.small else 20)
    steps = args.steps or ([20, 40, 80] if args.small else [50, 100, 200, 400])
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1.0 / side)
    if args.method == "isph":
        scene = dataclasses.replace(scene, projection="standard", shifting=0.3, perturbation=0.001, cfl=0.125)
    setup = scenes.build(scene, dtype=jnp.float64, method=args.method)
    search = setup.neighbor_search()
    dt = jnp.asarray(setup.dt)
    nbrs = search.allocate(setup.state.position, extra_capacity=4)
    lens = inverse.Viscosity()
    nu = lens.get(setup.state, setup.system)
    inputs = (nu, setup.state.position, setup.state.velocity)
    if args.method == "wcsph":
        init_fn, variants = None, VARIANTS
        steppers = {adjoint: make_step("wcsph", search, adjoint=adjoint)[1] for adjoint in ("autodiff", "symmetric")}
    else:
        options = scene.projection_options | {"solver": ConjugateGradient(tol=1e-8)}
        init_fn, step_fn = make_step("isph", search, options)
        variants, steppers = VARIANTS[:2] + (("autodiff", "checkpointed_solves"),), {"autodiff": step_fn}
    strategies = {"plain": rollout.Plain(), "checkpointed": rollout.Checkpointed.sqrt(),
                  "checkpointed_solves": rollout.Checkpointed.sqrt(save_solves=True),
                  "checkpointed_forces": rollout.Checkpointed.sqrt(save_forces=True)}

    def loss_of(step_fn, n, strategy):
        roll = rollout.rollout(step_fn, n, observe=lambda s, sy: jnp.sum(s.velocity**2), every=1, gradient=strategy,
                               init_fn=init_fn)

        def loss(nu, x0, v0):
            state = dataclasses.replace(setup.state, position=x0, velocity=v0)
            st, sy = lens.set(state, setup.system, nu)
            return jnp.sum(roll(st, nbrs, sy, dt).observations)

        return loss

    rows = []
    for n in steps:
        row = {"steps": n, "particles": setup.n_fluid}
        # the forward rollout a user runs: one flat scan (the checkpointed loss's nested scan is slower)
        fwd = jax.jit(loss_of(steppers["autodiff"], n, strategies["plain"])).lower(*inputs).compile()
        grads = {}
        for adjoint, name in variants:
            key = f"{adjoint}_{name}"
            g = jax.jit(jax.grad(loss_of(steppers[adjoint], n, strategies[name]), argnums=(0, 1, 2)))
            grads[key] = g.lower(*inputs).compile()
            row[f"{key}_temp_mb"] = grads[key].memory_analysis().temp_size_in_bytes / 2**20
            row[f"{key}_block"] = strategies[name].block_length(n, 1)
        row["forward_temp_mb"] = fwd.memory_analysis().temp_size_in_bytes / 2**20
        row["forward_s"], ratios = paired_ratios(fwd, grads, inputs, args.repeats)
        for key, r in ratios.items():
            row[f"{key}_ratio"] = r
            g = grads[key](*inputs)
            row[f"{key}_finite"] = all(bool(jnp.all(jnp.isfinite(a))) for a in g)
        print(json.dumps(row))
        rows.append(row)
    record = {"scene": f"taylor_green {side} x {side}, {args.method}, float64"
                       + (", standard form, shifting 0.3, cfl 0.125, CG tol 1e-8" if args.method == "isph" else ""), "device": str(jax.devices()[0]),
              "jax": jax.__version__, "machine": platform.processor() or platform.machine(),
              "note": ("gradient time over the plain forward rollout's time, median of per-round ratios ("
                       f"{args.repeats} rounds); measured on a shared 2-core CPU machine"), "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    stem = ("bench_gradient" + ("" if args.method == "wcsph" else "_isph")
            + ("" if args.side is None else f"_side{side}"))
    (args.out / f"{stem}.json").write_text(json.dumps(record, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["steps"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for adjoint, name in variants:
        key = f"{adjoint}_{name}"
        style = ("d-" if name.endswith("forces") else "s--" if adjoint == "symmetric"
                 else "^-." if name.endswith("solves") else "o-")
        a.plot(n, [r[f"{key}_ratio"] for r in rows], style, label=f"{name}, {adjoint} adjoint")
        b.loglog(n, [r[f"{key}_temp_mb"] for r in rows], style, label=f"{name}, {adjoint} adjoint")
    b.loglog(n, [r["forward_temp_mb"] for r in rows], "k:", label="forward")
    a.axhline(3.0, color="k", lw=0.8)
    a.set_xlabel("steps")
    a.set_ylabel("gradient time / forward time")
    b.set_xlabel("steps")
    b.set_ylabel("XLA temporary memory (MiB)")
    a.legend()
    b.legend()
    fig.tight_layout()
    a.set_title(f"Taylor-Green {side} x {side}, {args.method}, float64", fontsize=9)
    fig.savefig(args.out / f"{stem}.png", dpi=100)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
