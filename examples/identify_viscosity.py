"""Identify the kinematic viscosity from a decaying Taylor-Green vortex (a twin experiment).

Observations: the fluid kinetic energy at a few times, from a run at the true viscosity with
multiplicative Gaussian noise. The viscosity is then recovered from a starting guess by L-BFGS on
log(nu), with exact gradients through the whole (checkpointed) rollout. Exits 1 if the recovered
value misses the truth by more than --tolerance (relative, default 1 %).

    python examples/identify_viscosity.py --true 0.01 --noise 0.005 --guess 0.03
    python examples/identify_viscosity.py --small          # the size the test suite runs

Writes identify_viscosity.json and identify_viscosity.png to --out (default examples/results; runs/small with --small).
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


def positive(text):
    value = float(text)
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def non_negative(text):
    value = float(text)
    if not value >= 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--true", type=positive, default=0.01, help="true kinematic viscosity (m^2/s)")
    p.add_argument("--noise", type=non_negative, default=0.005, help="relative noise on each observation")
    p.add_argument("--guess", type=positive, default=0.03, help="starting guess")
    p.add_argument("--method", choices=("wcsph", "isph"), default="wcsph")
    p.add_argument("--iterations", type=int, default=15)
    p.add_argument("--tol-loss", type=float, default=None, help="stop when the loss falls below this")
    p.add_argument("--tolerance", type=positive, default=0.01, help="relative tolerance on the recovered value")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="a 10 x 10 vortex and fewer steps (the tests' size)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default examples/results; runs/small with --small)")
    args = p.parse_args(argv)
    if args.out is None:  # --small's figures mean nothing: never over the committed records (README, "Validation")
        args.out = Path("runs") / "small" if args.small else Path(__file__).resolve().parent / "results"
    if args.iterations < 1:
        p.error(f"--iterations must be >= 1, got {args.iterations}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    from vsph_jax.hostmemory import keep_freed_memory
    keep_freed_memory()  # XLA's freed host buffers kept for reuse, before the first computation
    n_side, t_end, n_obs = (10, 0.3, 6) if args.small else (20, 0.6, 12)
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1.0 / n_side, viscosity=args.true)
    setup = scenes.build(scene, dtype=jnp.float64, method=args.method)
    search = setup.neighbor_search()
    init_fn, step_fn, gradient = reverse_mode_step(args.method, search)
    per_obs = max(1, int(math.ceil(t_end / n_obs / setup.dt)))
    n_steps = per_obs * n_obs
    dt = jnp.asarray(t_end / n_steps)

    def kinetic(state, system):
        m = jnp.where(system.particles.fluid, system.particles.mass, 0.0)
        return 0.5 * jnp.sum(m * jnp.sum(state.velocity**2, axis=-1))

    roll = rollout.rollout(step_fn, n_steps, observe=kinetic, every=per_obs,
                           gradient=gradient, init_fn=init_fn)
    lens = inverse.Viscosity()
    truth, _ = rollout.run(roll, setup.state, setup.system, dt, search)
    rng = np.random.default_rng(args.seed)
    observed = np.asarray(truth.observations) * (1.0 + args.noise * rng.normal(size=n_obs))
    observed = jnp.asarray(observed)

    def apply_fn(theta, state, system):
        return lens.set(state, system, jnp.exp(theta))

    def loss_fn(traj, theta):
        return jnp.mean((jnp.log(traj.observations) - jnp.log(observed)) ** 2)

    print(f"Taylor-Green {n_side} x {n_side}, {args.method}, {n_steps} steps of dt = {float(dt):.3g}, "
          f"{n_obs} observations, noise {args.noise:g}; true nu = {args.true:g}, guess {args.guess:g}")

    def show(it, loss, theta):
        print(f"iter {it:3d}  loss {loss:.6e}  nu {float(jnp.exp(theta)):.6g}")

    # L-BFGS with a line search: a smooth one-parameter least-squares problem converges in a few steps
    result = inverse.fit(roll, apply_fn, loss_fn, jnp.log(jnp.asarray(args.guess)), setup.state, setup.system, dt,
                         search, optax.lbfgs(), args.iterations, callback=show, tol_loss=args.tol_loss)
    found = float(jnp.exp(result.theta))
    error = abs(found - args.true) / args.true
    ok = error <= args.tolerance
    print(f"recovered nu = {found:.6g} (truth {args.true:g}), relative error {error:.2e}; "
          f"{'within' if ok else 'MISSES'} the tolerance {args.tolerance:g}")

    args.out.mkdir(parents=True, exist_ok=True)
    record = {"problem": "viscosity from Taylor-Green kinetic energy", "method": args.method, "small": args.small,
              "particles": setup.n_fluid, "steps": n_steps, "dt": float(dt), "true": args.true, "guess": args.guess,
              "noise": args.noise, "seed": args.seed, "recovered": found, "relative_error": error,
              "tolerance": args.tolerance, "ok": ok, "wall_time_s": result.wall_time_s,
              "rollout_gradients": result.evaluations, "stopped": result.stopped,
              "history": [{"iteration": h["iteration"], "loss": h["loss"], "viscosity": math.exp(h["theta"])}
                          for h in result.history]}
    (args.out / "identify_viscosity.json").write_text(json.dumps(record, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fit_traj, _ = rollout.run(roll, *apply_fn(result.theta, setup.state, setup.system), dt, search)
    guess_traj, _ = rollout.run(roll, *apply_fn(jnp.log(args.guess), setup.state, setup.system), dt, search)
    times = float(dt) * per_obs * np.arange(1, n_obs + 1)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.semilogy(times, observed, "ko", label="observed")
    a.semilogy(times, guess_traj.observations, "C1--", label=f"guess nu = {args.guess:g}")
    a.semilogy(times, fit_traj.observations, "C0-", label=f"fit nu = {found:.4g}")
    a.set_xlabel("t (s)")
    a.set_ylabel("kinetic energy (J/m)")
    a.legend()
    nus = [h["viscosity"] for h in record["history"]]
    b.plot(nus, "C0.-")
    b.axhline(args.true, color="k", lw=0.8, label="truth")
    b.set_xlabel("iteration")
    b.set_ylabel("nu")
    b.legend()
    fig.tight_layout()
    fig.savefig(args.out / "identify_viscosity.png", dpi=100)
    plt.close(fig)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
