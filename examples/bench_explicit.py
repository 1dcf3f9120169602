"""Benchmark of the explicit (weakly compressible) step: throughput, neighbour share,
compile time and peak memory, for the dense and sparse neighbour formats.

Each configuration runs in its own subprocess (so peak memory is its own). Writes
``examples/results/bench_explicit.json``. Usage::

    python examples/bench_explicit.py            # 10^4 and 10^5 particles, 2D
    python examples/bench_explicit.py --small    # 2,500 particles (quick check)
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def measure(n_side: int, fmt: str, steps: int, repeats: int) -> dict:
    import dataclasses
    import resource

    import jax
    import jax.numpy as jnp
    import numpy as np

    from vsph_jax import driver, scenes
    from vsph_jax.explicit import central_difference

    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1.0 / n_side)
    setup = scenes.build(scene, dtype=jnp.float32)
    search = setup.neighbor_search(format=fmt)
    _, step = central_difference(search)
    nbrs = search.allocate(setup.state.position, extra_capacity=8 if fmt == "dense" else 0)
    dt = jnp.asarray(setup.dt, jnp.float32)
    chunk = driver.chunk_function(step, steps)
    t0 = time.perf_counter()
    compiled = chunk.lower(setup.state, nbrs, setup.system, dt).compile()
    compile_s = time.perf_counter() - t0

    def update_only(state, nbrs):
        def body(nb, k):
            # a displacement below skin/2: the update checks and does not rebuild
            return search.update(state.position + 1e-4 * setup.skin * k, nb), None
        nb, _ = jax.lax.scan(body, nbrs, jnp.arange(steps, dtype=jnp.float32))
        return nb

    upd = jax.jit(update_only).lower(setup.state, nbrs).compile()
    rebuild = jax.jit(lambda s, nb: search.update(s.position + setup.skin, nb)).lower(setup.state, nbrs).compile()
    times, utimes, rtimes = [], [], []
    state = setup.state
    for _ in range(repeats):
        t0 = time.perf_counter()
        state2, nb2, stats = compiled(state, nbrs, setup.system, dt)
        jax.block_until_ready(state2.position)
        times.append(time.perf_counter() - t0)
        assert not bool(jnp.any(stats.overflow)), "benchmark list overflowed"
        t0 = time.perf_counter()
        jax.block_until_ready(upd(state, nbrs).idx)
        utimes.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(rebuild(state, nbrs).idx)
        rtimes.append(time.perf_counter() - t0)
    n = setup.n_fluid + setup.n_wall
    step_s = float(np.median(times)) / steps
    update_s = float(np.median(utimes)) / steps
    return {
        "particles": n,
        "format": fmt,
        "steps_per_sample": steps,
        "samples": repeats,
        "step_ms_median": 1e3 * step_s,
        "particle_steps_per_s": n / step_s,
        "neighbor_update_ms_no_rebuild": 1e3 * update_s,
        "neighbor_update_share": update_s / step_s,
        "neighbor_rebuild_ms": 1e3 * float(np.median(rtimes)),
        "neighbor_capacity": int(nbrs.idx.shape[-1]) if fmt == "dense" else int(nbrs.idx.shape[-1]),
        "compile_s": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--one", nargs=4, metavar=("N_SIDE", "FORMAT", "STEPS", "REPEATS"), help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="the JSON (default examples/results/bench_explicit.json; "
                                                "runs/small/bench_explicit.json with --small)")
    args = ap.parse_args()
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = str(Path("runs") / "small" / "bench_explicit.json" if args.small
                       else HERE / "results" / "bench_explicit.json")
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    if args.one:
        n_side, fmt, steps, repeats = args.one
        print(json.dumps(measure(int(n_side), fmt, int(steps), int(repeats))))
        return
    sizes = [(50, 40, 5)] if args.small else [(100, 40, 5), (316, 10, 5)]
    rows = []
    for n_side, steps, repeats in sizes:
        for fmt in ("dense", "sparse"):
            out = subprocess.run([sys.executable, __file__, "--one", str(n_side), fmt, str(steps), str(repeats)],
                                 capture_output=True, text=True, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            print(json.dumps(row))
            rows.append(row)
    import jax

    result = {
        "benchmark": "explicit step (WCSPH), 2D Taylor-Green box, float32, cubic spline, h = 1.3 dx",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__,
                    "device": str(jax.devices()[0])},
        "date": time.strftime("%Y-%m-%d"),
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
