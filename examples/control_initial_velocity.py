"""Control: the initial velocity of a water column that puts its centroid on a target at time T.

The control is a uniform initial velocity (u, v) of the fluid column of a small tank; the loss is the
squared distance of the fluid centroid's x at T from the target (plus 1e-3 |(u, v)|^2, which makes
the optimum unique: y is left free). Gradients flow through the whole
projection (isph) rollout, walls and free surface included; L-BFGS finds the control. Exits 1 if the
final centroid misses the target by more than --tolerance (metres).

    python examples/control_initial_velocity.py --target 0.2 --time 0.2
    python examples/control_initial_velocity.py --small
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from vsph_jax import inverse, rollout  # noqa: E402
from vsph_jax.driver import reverse_mode_step  # noqa: E402
from vsph_jax.projection import ConjugateGradient  # noqa: E402

from identify_dam_break import tank  # noqa: E402
from identify_viscosity import positive  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--target", type=float, default=0.2, help="target x of the fluid centroid (m)")
    p.add_argument("--time", type=positive, default=0.2, help="T (s)")
    p.add_argument("--guess", type=float, nargs=2, default=(0.5, 0.0), help="starting control (u, v) in m/s")
    p.add_argument("--method", choices=("wcsph", "isph"), default="isph")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--tolerance", type=positive, default=None, help="allowed centroid miss (m); default dx / 4")
    p.add_argument("--small", action="store_true")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default examples/results; runs/small with --small)")
    args = p.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else Path(__file__).resolve().parent / "results"
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    dx = 0.04 if args.small else 0.02
    if args.tolerance is None:
        args.tolerance = 0.25 * dx
    setup = tank(dx, args.method)
    lo, hi = setup.scene.lower, setup.scene.upper
    if not lo[0] < args.target < hi[0]:
        p.error(f"--target {args.target} must lie inside the tank, {lo[0]} < x < {hi[0]}")
    search = setup.neighbor_search()
    # a tight CG tolerance: the implicit gradient's error grows with it (README.md), and L-BFGS's line
    # search needs a loss and gradient that agree
    options = {"solver": ConjugateGradient(tol=1e-8)} if args.method == "isph" else None
    init_fn, step_fn, gradient = reverse_mode_step(args.method, search, options)
    n_steps = max(1, int(math.ceil(args.time / setup.dt)))
    dt = jnp.asarray(args.time / n_steps)
    fluid = setup.system.particles.fluid
    mass = jnp.where(fluid, setup.system.particles.mass, 0.0)

    def centroid(state, system):
        return jnp.sum(mass[:, None] * state.position, axis=0) / jnp.sum(mass)

    roll = rollout.rollout(step_fn, n_steps, observe=centroid, every=n_steps, gradient=gradient,
                           init_fn=init_fn)
    target = jnp.asarray(args.target)
    lens = inverse.InitialVelocity()

    def apply_fn(theta, state, system):
        v = jnp.where(fluid[:, None], theta[None, :], state.velocity)
        return lens.set(state, system, v)

    def loss_fn(traj, theta):  # the miss, plus a small penalty on the control (a unique optimum)
        return (traj.observations[-1][0] - target) ** 2 / dx**2 + 1e-3 * jnp.sum(theta**2)

    print(f"control: {setup.n_fluid} fluid particles, {args.method}, {n_steps} steps; centroid x to {args.target} "
          f"at T = {args.time:g} s")

    def show(it, loss, theta):
        print(f"iter {it:3d}  loss {loss:.6e}  u {float(theta[0]):+.5f}  v {float(theta[1]):+.5f}")

    result = inverse.fit(roll, apply_fn, loss_fn, jnp.asarray(args.guess, jnp.float64), setup.state, setup.system,
                         dt, search, optax.lbfgs(), args.iterations, callback=show)
    traj, _ = rollout.run(roll, *apply_fn(result.theta, setup.state, setup.system), dt, search)
    first, _ = rollout.run(roll, *apply_fn(jnp.asarray(args.guess, jnp.float64), setup.state, setup.system), dt,
                           search)
    miss = abs(float(traj.observations[-1][0] - target))
    ok = miss <= args.tolerance
    print(f"control (u, v) = ({float(result.theta[0]):+.4f}, {float(result.theta[1]):+.4f}) m/s; centroid "
          f"{np.round(np.asarray(traj.observations[-1]), 4).tolist()}, miss {miss:.2e} m; "
          f"{'within' if ok else 'MISSES'} the tolerance {args.tolerance:g}")
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"problem": "initial velocity sending the centroid to a target", "method": args.method,
              "small": args.small, "particles": setup.n_fluid, "steps": n_steps, "target_x": args.target,
              "control": np.asarray(result.theta).tolist(), "miss_m": miss, "tolerance": args.tolerance, "ok": ok,
              "wall_time_s": result.wall_time_s, "rollout_gradients": result.evaluations, "stopped": result.stopped,
              "history": [{"iteration": h["iteration"], "loss": h["loss"], "control": h["theta"]} for h in result.history]}
    (args.out / "control_initial_velocity.json").write_text(json.dumps(record, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    f = np.asarray(fluid)
    ax.scatter(*np.asarray(setup.state.position)[~f].T, s=3, c="0.6")
    ax.scatter(*np.asarray(first.state.position)[f].T, s=6, c="C1", label="start control, at T")
    ax.scatter(*np.asarray(traj.state.position)[f].T, s=6, c="C0", label="optimal control, at T")
    ax.axvline(args.target, color="k", lw=1, label="target centroid x")
    ax.plot(*np.asarray(traj.observations[-1]), "C3x", ms=10, label="centroid at T")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(args.out / "control_initial_velocity.png", dpi=100)
    plt.close(fig)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
