"""Cost of a rollout gradient relative to the forward rollout, and its memory, plain vs checkpointed.

For a Taylor-Green box (explicit scheme, float64) and a few step counts n: the run time of the
jitted forward rollout, of the jitted gradient of a loss of it (Plain and Checkpointed.sqrt()), and
XLA's temporary-buffer size of each compiled function (``compiled.memory_analysis()``: the peak
working memory XLA plans for, the quantity checkpointing reduces). Writes
examples/results/bench_gradient.json and bench_gradient.png.

    python examples/bench_gradient.py                 # n = 50, 100, 200, 400 on 20 x 20
    python examples/bench_gradient.py --small         # n = 20, 40, 80 on 10 x 10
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
from vsph_jax.neighbors import neighbor_search  # noqa: E402


def timed(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true")
    p.add_argument("--steps", type=int, nargs="+", default=None)
    p.add_argument("--side", type=int, default=None, help="particles per side")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = p.parse_args(argv)
    side = args.side or (10 if args.small else 20)
    steps = args.steps or ([20, 40, 80] if args.small else [50, 100, 200, 400])
    setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1.0 / side), dtype=jnp.float64)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    _, step_fn = make_step("wcsph", search)
    dt = jnp.asarray(setup.dt)
    nbrs = search.allocate(setup.state.position, extra_capacity=4)
    lens = inverse.Viscosity()
    rows = []
    for n in steps:
        row = {"steps": n, "particles": setup.n_fluid}
        for name, strategy in (("plain", rollout.Plain()), ("checkpointed", rollout.Checkpointed.sqrt())):
            roll = rollout.rollout(step_fn, n, observe=lambda s, sy: jnp.sum(s.velocity**2), every=1,
                                   gradient=strategy)

            def loss(nu, x0, v0):
                state = dataclasses.replace(setup.state, position=x0, velocity=v0)
                st, sy = lens.set(state, setup.system, nu)
                return jnp.sum(roll(st, nbrs, sy, dt).observations)

            nu = lens.get(setup.state, setup.system)
            inputs = (nu, setup.state.position, setup.state.velocity)
            fwd = jax.jit(loss).lower(*inputs).compile()
            grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2))).lower(*inputs).compile()
            row["forward_s"] = timed(fwd, *inputs)
            row[f"{name}_gradient_s"] = timed(grad, *inputs)
            row[f"{name}_ratio"] = row[f"{name}_gradient_s"] / row["forward_s"]
            row["forward_temp_mb"] = fwd.memory_analysis().temp_size_in_bytes / 2**20
            row[f"{name}_temp_mb"] = grad.memory_analysis().temp_size_in_bytes / 2**20
            row[f"{name}_block"] = strategy.block_length(n, 1)
        print(json.dumps(row))
        rows.append(row)
    record = {"scene": f"taylor_green {side} x {side}, wcsph, float64", "device": str(jax.devices()[0]),
              "jax": jax.__version__, "machine": platform.processor() or platform.machine(),
              "note": "measured on a shared, loaded 2-core CPU machine; ratios are indicative", "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_gradient.json").write_text(json.dumps(record, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["steps"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for name in ("plain", "checkpointed"):
        a.plot(n, [r[f"{name}_ratio"] for r in rows], "o-", label=name)
        b.loglog(n, [r[f"{name}_temp_mb"] for r in rows], "o-", label=name)
    b.loglog(n, [r["forward_temp_mb"] for r in rows], "k--", label="forward")
    a.axhline(3.0, color="k", lw=0.8)
    a.set_xlabel("steps")
    a.set_ylabel("gradient time / forward time")
    b.set_xlabel("steps")
    b.set_ylabel("XLA temporary memory (MiB)")
    a.legend()
    b.legend()
    fig.tight_layout()
    fig.savefig(args.out / "bench_gradient.png", dpi=100)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
