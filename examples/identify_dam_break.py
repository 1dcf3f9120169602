"""Identify gravity from the surge-front positions of a small dam break (a twin experiment).

Observations: the front position x_f(t) at a few times from a run at the true gravity, plus
Gaussian noise (in metres). The front is a *soft* maximum of x over fluid particles
(vsph_jax.inverse.soft_front): the hard maximum follows one leading particle, which changes from
step to step and between parameter values, so its loss is piecewise and its gradient noisy; the
soft maximum averages the leading few particles and is smooth. Gravity (its magnitude, on a log
scale) is recovered by L-BFGS through the projection (isph) rollout. Exits 1 if the recovered value
misses the truth by more than --tolerance (relative).

    python examples/identify_dam_break.py --true 9.81 --noise 0.002 --guess 6.0
    python examples/identify_dam_break.py --small
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from vsph_jax import inverse, rollout, scenes  # noqa: E402
from vsph_jax.driver import reverse_mode_step  # noqa: E402

from identify_viscosity import non_negative, positive  # noqa: E402


def tank(dx, method):
    scene = dataclasses.replace(scenes.preset("dam_break"), lower=(0.0, 0.0), upper=(0.8, 0.5), dx=dx,
                                fluid_blocks=(((0.0, 0.0), (0.2, 0.4)),), headroom=0.3, reference_speed=2.8)
    return scenes.build(scene, dtype=jnp.float64, method=method)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--true", type=positive, default=9.81, help="true gravity (m/s^2)")
    p.add_argument("--noise", type=non_negative, default=0.002, help="noise on each front position (m)")
    p.add_argument("--guess", type=positive, default=6.0)
    p.add_argument("--method", choices=("wcsph", "isph"), default="isph")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--tolerance", type=positive, default=0.02)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default examples/results; runs/small with --small)")
    args = p.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else Path(__file__).resolve().parent / "results"
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation

    dx, t_end, n_obs = (0.04, 0.2, 4) if args.small else (0.02, 0.3, 6)
    setup = tank(dx, args.method)
    search = setup.neighbor_search()
    init_fn, step_fn, gradient = reverse_mode_step(args.method, search)
    per_obs = max(1, int(math.ceil(t_end / n_obs / setup.dt)))
    n_steps = per_obs * n_obs
    dt = jnp.asarray(t_end / n_steps)
    sharpness = 1.0 / dx

    def front(state, system):
        return inverse.soft_front(state.position, system.particles.fluid, sharpness)

    roll = rollout.rollout(step_fn, n_steps, observe=front, every=per_obs, gradient=gradient,
                           init_fn=init_fn)
    lens = inverse.Gravity()

    def apply_fn(theta, state, system):
        return lens.set(state, system, jnp.stack([jnp.zeros_like(theta), -jnp.exp(theta)]))

    truth, _ = rollout.run(roll, *apply_fn(jnp.log(args.true), setup.state, setup.system), dt, search)
    rng = np.random.default_rng(args.seed)
    observed = jnp.asarray(np.asarray(truth.observations) + args.noise * rng.normal(size=n_obs))
    x0 = float(truth.initial)

    def loss_fn(traj, theta):
        return jnp.mean((traj.observations - observed) ** 2) / dx**2

    print(f"dam break, {setup.n_fluid} fluid particles, {args.method}, {n_steps} steps of dt = {float(dt):.3g}, "
          f"front observed {n_obs} times; true g = {args.true:g}, guess {args.guess:g}")

    def show(it, loss, theta):
        print(f"iter {it:3d}  loss {loss:.6e}  g {float(jnp.exp(theta)):.6g}")

    result = inverse.fit(roll, apply_fn, loss_fn, jnp.log(jnp.asarray(args.guess)), setup.state, setup.system, dt,
                         search, optax.lbfgs(), args.iterations, callback=show)
    found = float(jnp.exp(result.theta))
    error = abs(found - args.true) / args.true
    ok = error <= args.tolerance
    print(f"recovered g = {found:.6g} (truth {args.true:g}), relative error {error:.2e}; "
          f"{'within' if ok else 'MISSES'} the tolerance {args.tolerance:g}")
    args.out.mkdir(parents=True, exist_ok=True)
    record = {"problem": "gravity from dam-break soft front positions", "method": args.method, "small": args.small,
              "particles": setup.n_fluid, "steps": n_steps, "dt": float(dt), "true": args.true, "guess": args.guess,
              "noise_m": args.noise, "recovered": found, "relative_error": error, "tolerance": args.tolerance,
              "ok": ok, "wall_time_s": result.wall_time_s, "rollout_gradients": result.evaluations, "stopped": result.stopped,
              "history": [{"iteration": h["iteration"], "loss": h["loss"], "gravity": math.exp(h["theta"])}
                          for h in result.history]}
    (args.out / "identify_dam_break.json").write_text(json.dumps(record, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit_traj, _ = rollout.run(roll, *apply_fn(result.theta, setup.state, setup.system), dt, search)
    guess_traj, _ = rollout.run(roll, *apply_fn(jnp.log(args.guess), setup.state, setup.system), dt, search)
    times = np.concatenate([[0.0], float(dt) * per_obs * np.arange(1, n_obs + 1)])
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(times[1:], observed, "ko", label="observed")
    for traj, style, label in ((guess_traj, "C1--", f"guess g = {args.guess:g}"), (fit_traj, "C0-", f"fit g = {found:.4g}")):
        ax.plot(times, np.concatenate([[x0], np.asarray(traj.observations)]), style, label=label)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("soft front x_f (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "identify_dam_break.png", dpi=100)
    plt.close(fig)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
