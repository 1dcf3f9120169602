"""Write the notebooks of this folder with nbformat (run it after editing the cells below)."""
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

SETUP = """import os, sys, dataclasses, math
from pathlib import Path
ROOT = Path.cwd().parent if Path.cwd().name == "notebooks" else Path.cwd()
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "examples"))
SMALL = os.environ.get("VSPH_NOTEBOOK_SMALL", "0") == "1"   # the test suite runs the small size
from vsph_jax.hostmemory import keep_freed_memory
keep_freed_memory()  # glibc keeps XLA's freed buffers for reuse (vsph_jax/hostmemory.py): before the first computation
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np, matplotlib.pyplot as plt, optax
from vsph_jax import inverse, rollout, scenes
from vsph_jax.driver import reverse_mode_step
from vsph_jax.neighbors import neighbor_search"""

NOTEBOOKS = {
    "rollout_gradient_map.ipynb": [
        ("md", "# A differentiable rollout and a gradient map\n\nA small dam break (explicit scheme). The "
               "observable is the soft surge front at the end; `jax.grad` gives its sensitivity to every "
               "particle's *initial* position, drawn per particle."),
        ("code", SETUP),
        ("code", """from identify_dam_break import tank
setup = tank(0.04 if SMALL else 0.02, "wcsph")
search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
_, step_fn, gradient = reverse_mode_step("wcsph", search)  # symmetric adjoint, plain rollout
n_steps = 40 if SMALL else 300
fluid = setup.system.particles.fluid
front = lambda s, sy: inverse.soft_front(s.position, fluid, sharpness=25.0)
roll = rollout.rollout(step_fn, n_steps, observe=front, every=n_steps, gradient=gradient)
dt = jnp.asarray(setup.dt)
traj, nbrs = rollout.run(roll, setup.state, setup.system, dt, search)
print(f"{setup.n_fluid} fluid particles, {n_steps} steps: front {float(traj.initial):.4f} -> {float(traj.observations[-1]):.4f} m")"""),
        ("code", """def final_front(x0):
    return roll(dataclasses.replace(setup.state, position=x0), nbrs, setup.system, dt).observations[-1]
g = jax.jit(jax.grad(final_front))(setup.state.position)
f = np.asarray(fluid); x0 = np.asarray(setup.state.position)
mag = np.linalg.norm(np.asarray(g), axis=1)
fig, ax = plt.subplots(figsize=(6, 4))
ax.scatter(*x0[~f].T, s=4, c="0.7")
sc = ax.scatter(*x0[f].T, c=mag[f], s=30, cmap="viridis")
ax.quiver(*x0[f].T, *np.asarray(g)[f].T, color="w", scale=None)
plt.colorbar(sc, label="|d front / d x0|")
ax.set_aspect("equal"); ax.set_title("sensitivity of the final front to initial positions")
assert np.all(np.isfinite(mag)) and mag[f].max() > 0
print("most influential particle:", int(np.argmax(np.where(f, mag, 0))), "at", x0[np.argmax(np.where(f, mag, 0))])"""),
    ],
    "identify_viscosity.ipynb": [
        ("md", "# Identifying the viscosity of a Taylor-Green vortex\n\nA twin experiment: kinetic energy "
               "observed at a few times at the true viscosity (with noise), then L-BFGS on log(nu) with gradients "
               "through the rollout (`vsph_jax.inverse.fit`; the explicit step's symmetric adjoint, `driver.reverse_mode_step`). The script "
               "`examples/identify_viscosity.py` is the command-line version."),
        ("code", SETUP),
        ("code", """true_nu, guess, noise = 0.01, 0.03, 0.005
side, t_end, n_obs = (10, 0.2, 4) if SMALL else (20, 0.6, 12)
setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / side, viscosity=true_nu), dtype=jnp.float64)
search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
_, step_fn, gradient = reverse_mode_step("wcsph", search)  # symmetric adjoint, plain rollout
per_obs = math.ceil(t_end / n_obs / setup.dt); dt = jnp.asarray(t_end / (per_obs * n_obs))
def kinetic(s, sy):
    m = jnp.where(sy.particles.fluid, sy.particles.mass, 0.0)
    return 0.5 * jnp.sum(m * jnp.sum(s.velocity**2, axis=-1))
roll = rollout.rollout(step_fn, per_obs * n_obs, observe=kinetic, every=per_obs, gradient=gradient)
truth, _ = rollout.run(roll, setup.state, setup.system, dt, search)
observed = truth.observations * (1 + noise * jnp.asarray(np.random.default_rng(0).normal(size=n_obs)))"""),
        ("code", """lens = inverse.Viscosity()
apply_fn = lambda th, s, sy: lens.set(s, sy, jnp.exp(th))
loss_fn = lambda traj, th: jnp.mean((jnp.log(traj.observations) - jnp.log(observed)) ** 2)
result = inverse.fit(roll, apply_fn, loss_fn, jnp.log(jnp.asarray(guess)), setup.state, setup.system, dt, search,
                     optax.lbfgs(), 6 if SMALL else 15,
                     callback=lambda i, l, th: print(f"iter {i:2d} loss {l:.3e} nu {float(jnp.exp(th)):.6f}"))
found = float(jnp.exp(result.theta))
print(f"recovered nu = {found:.6f}, truth {true_nu}, error {abs(found - true_nu) / true_nu:.2%}")
assert abs(found - true_nu) / true_nu < 0.01"""),
        ("code", """plt.plot([math.exp(h["theta"]) for h in result.history], "o-"); plt.axhline(true_nu, color="k")
plt.xlabel("iteration"); plt.ylabel("nu");"""),
    ],
    "control.ipynb": [
        ("md", "# Control: an initial velocity that sends the water to a target\n\nThe uniform initial "
               "velocity (u, v) of a water column is chosen so that the fluid centroid's x reaches a target at "
               "time T (projection scheme). `examples/control_initial_velocity.py` is the command-line version."),
        ("code", SETUP),
        ("code", """import control_initial_velocity as ctl
code = ctl.main(["--small", "--time", "0.1", "--target", "0.15", "--iterations", "6", "--out", "/tmp/vsph_control_nb"] if SMALL else ["--out", "/tmp/vsph_control_nb"])
print("exit code", code)"""),
        ("code", """from IPython.display import Image
Image("/tmp/vsph_control_nb/control_initial_velocity.png")"""),
    ],
}


def main():
    for name, cells in NOTEBOOKS.items():
        nb = nbf.v4.new_notebook()
        nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbf.write(nb, HERE / name)


if __name__ == "__main__":
    main()
