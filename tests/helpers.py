"""Small systems built directly from the library (no CLI, no files)."""
import dataclasses

import jax.numpy as jnp
import numpy as np

from vsph_jax import scenes
from vsph_jax.lagrangian import Model, System, TaitEnergy
from vsph_jax.kernels import CubicSpline
from vsph_jax.neighbors import make_space, neighbor_search
from vsph_jax.particles import FLUID, Particles, State


def perturbed(setup, amplitude=0.15, seed=0):
    """The setup with fluid positions jittered by amplitude * dx (so pressures differ)."""
    rng = np.random.default_rng(seed)
    pos = np.array(setup.state.position, np.float64)
    fluid = np.asarray(setup.system.particles.kind) == FLUID
    pos[fluid] += amplitude * setup.scene.dx * rng.uniform(-1, 1, size=pos[fluid].shape)
    vel = np.array(setup.state.velocity, np.float64)
    vel[fluid] += 0.1 * rng.normal(size=vel[fluid].shape)
    dtype = setup.state.position.dtype
    state = dataclasses.replace(setup.state, position=jnp.asarray(pos, dtype), velocity=jnp.asarray(vel, dtype))
    return state


def small_scene(name, dtype=jnp.float64, **changes):
    scene = dataclasses.replace(scenes.preset(name), **changes)
    return scenes.build(scene, dtype=dtype)


def free_cluster(n=60, dim=2, seed=1, dtype=jnp.float64):
    """Fluid particles in open space (no walls, no periodic images), tension allowed."""
    rng = np.random.default_rng(seed)
    dx = 0.1
    side = int(np.ceil(n ** (1 / dim)))
    grid = np.stack(np.meshgrid(*[np.arange(side) * dx] * dim, indexing="ij"), -1).reshape(-1, dim)[:n]
    pos = grid + 0.2 * dx * rng.uniform(-1, 1, size=grid.shape) + 1.0
    space = make_space([0.0] * dim, [3.0] * dim, [False] * dim, margin=1.0)
    h = 1.3 * dx
    model = Model(kernel=CubicSpline(dim=dim), h=jnp.asarray(h, dtype), rest_density=jnp.asarray(1000.0, dtype),
                  volumetric=TaitEnergy.from_sound_speed(jnp.asarray(10.0, dtype), jnp.asarray(1000.0, dtype),
                                                         allow_tension=True))
    particles = Particles(mass=jnp.full((n,), 1000.0 * dx**dim, dtype), kind=jnp.zeros((n,), jnp.int32),
                          density_offset=jnp.zeros((n,), dtype))
    system = System(particles=particles, model=model, space=space)
    state = State.create(jnp.asarray(pos, dtype), jnp.asarray(rng.normal(size=pos.shape), dtype))
    search = neighbor_search(space, 2 * h, 0.3 * h)
    return system, state, search
