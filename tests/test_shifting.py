"""Particle shifting (vsph_jax.shifting): fixed point, direction, velocity correction, opt-in."""
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import scenes
from vsph_jax.explicit import central_difference
from vsph_jax.lagrangian import density
from vsph_jax.neighbors import neighbor_search, pairs_of
from vsph_jax.shifting import ParticleShifting

# compiled whole, as inside a step (op by op each operation compiles apart, several times longer)
density_of = eqx.filter_jit(density)
shifted = eqx.filter_jit(lambda shifting, *args: shifting(*args))
displaced = eqx.filter_jit(lambda shifting, *args: shifting.displacement(*args))


def _setup(dtype, method="wcsph", **changes):
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, **changes)
    setup = scenes.build(scene, dtype=dtype, method=method)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(setup.state.position)
    return setup, search, nbrs


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_uniform_lattice_is_a_fixed_point(dtype):
    setup, _, nbrs = _setup(dtype)
    system, x = setup.system, setup.state.position
    pairs = pairs_of(nbrs)
    dr = displaced(ParticleShifting(coefficient=jnp.asarray(0.1, dtype)), x, density_of(x, system, pairs), system, pairs)
    assert float(jnp.max(jnp.abs(dr))) < {jnp.float32: 1e-6, jnp.float64: 1e-12}[dtype] * setup.scene.dx


def test_shift_reduces_the_density_spread_of_a_perturbed_lattice():
    setup, search, nbrs = _setup(jnp.float64, perturbation=0.2)
    system, x = setup.system, setup.state.position
    shift = ParticleShifting(coefficient=jnp.asarray(0.1))
    v = setup.state.velocity
    spread = []
    for _ in range(5):
        rho = density_of(x, system, pairs_of(nbrs))
        spread.append(float(jnp.std(rho)))
        x, v = shifted(shift, x, v, rho, system, pairs_of(nbrs))
        nbrs = jax.jit(search.update)(x, nbrs)
    assert all(b < a for a, b in zip(spread, spread[1:]))
    assert spread[-1] < 0.8 * spread[0]


def test_velocity_correction_follows_a_smooth_field():
    """After the shift, v is the initial field at the new position, to O(shift^2) plus the SPH error."""
    setup, _, nbrs = _setup(jnp.float64, perturbation=0.2)
    system, x, v = setup.system, setup.state.position, setup.state.velocity
    pairs = pairs_of(nbrs)
    x1, v1 = shifted(ParticleShifting(coefficient=jnp.asarray(0.1)), x, v, density_of(x, system, pairs), system, pairs)
    exact = scenes._velocity_field(setup.scene, np.asarray(x1))
    moved = float(jnp.max(jnp.linalg.norm(x1 - x, axis=-1)))
    assert moved > 1e-3 * setup.scene.dx
    # the corrected velocity is closer to the field at the new position than the uncorrected one
    assert np.linalg.norm(np.asarray(v1) - exact) < 0.5 * np.linalg.norm(np.asarray(v) - exact)


def test_off_by_default_and_zero_coefficient_changes_nothing():
    setup, search, nbrs = _setup(jnp.float64)
    assert setup.system.model.shifting is None
    _, step = central_difference(search)
    step = jax.jit(step)
    plain, _, _ = step(setup.state, nbrs, setup.system, setup.dt)
    shifted_system = dataclasses.replace(setup.system, model=dataclasses.replace(
        setup.system.model, shifting=ParticleShifting(coefficient=jnp.asarray(0.0))))
    zero, _, _ = step(setup.state, nbrs, shifted_system, setup.dt)
    np.testing.assert_allclose(np.asarray(zero.position), np.asarray(plain.position), atol=1e-14)
    np.testing.assert_allclose(np.asarray(zero.velocity), np.asarray(plain.velocity), atol=1e-12)


def test_scene_options_validate():
    with pytest.raises(scenes.SceneError, match="perturbation"):
        dataclasses.replace(scenes.preset("taylor_green"), perturbation=0.6)
    with pytest.raises(scenes.SceneError, match="shifting=-0.1"):
        dataclasses.replace(scenes.preset("taylor_green"), shifting=-0.1)
    for method in ("wcsph", "isph"):  # both steps apply it (vsph_jax.explicit, vsph_jax.projection)
        setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, shifting=0.1), method=method)
        assert isinstance(setup.system.model.shifting, ParticleShifting)


@pytest.mark.parametrize("method", ["wcsph", "isph"])
def test_speed_scale_equals_the_step_scale_at_the_matching_coefficient(method):
    """D = A' h U dt (``scale="speed"``) moves the particles exactly as D = A h^2 with A = A' U dt / h, in a
    whole step of either method (the step passes its dt to the shift), and differs at another dt."""
    setup, search, nbrs = _setup(jnp.float64, method, perturbation=0.2, projection="standard")
    scene, dt = setup.scene, setup.dt
    from vsph_jax import driver
    init, step = driver.make_step(method, search, scene.projection_options)
    step = jax.jit(step)
    state = setup.state if init is None else jax.jit(init)(setup.state, nbrs, setup.system, dt)[0]  # no shift
    u, a_speed = 2.0, 0.7

    def run(shifting, dt):
        system = dataclasses.replace(setup.system, model=dataclasses.replace(setup.system.model, shifting=shifting))
        return step(state, nbrs, system, dt)[0].position

    speed = ParticleShifting(coefficient=jnp.asarray(a_speed), scale="speed", speed=jnp.asarray(u))
    by_step = ParticleShifting(coefficient=jnp.asarray(a_speed * u * dt / scene.h))
    x_speed, x_step = run(speed, dt), run(by_step, dt)
    x0, pairs = setup.state.position, pairs_of(nbrs)
    dr = by_step.displacement(x0, density(x0, setup.system, pairs), setup.system, pairs)
    assert float(jnp.max(jnp.abs(dr))) > 1e-3 * scene.dx  # the shift acts
    np.testing.assert_allclose(np.asarray(x_speed), np.asarray(x_step), atol=1e-13)
    # at half the step the speed scale shifts half as far, the step scale as far: the steps differ
    half = 0.5 * dt
    assert float(jnp.max(jnp.abs(run(speed, half) - run(by_step, half)))) > 1e-4 * scene.dx


def test_speed_scale_validates():
    with pytest.raises(ValueError, match="scale='fast'"):
        ParticleShifting(coefficient=0.1, scale="fast")
    with pytest.raises(ValueError, match="needs speed"):
        ParticleShifting(coefficient=0.1, scale="speed")
    with pytest.raises(ValueError, match="speed=-1.0"):
        ParticleShifting(coefficient=0.1, scale="speed", speed=-1.0)
    with pytest.raises(scenes.SceneError, match="shifting_scale"):
        dataclasses.replace(scenes.preset("taylor_green"), shifting_scale="fast")
    setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, shifting=0.5,
                                             shifting_scale="speed", reference_speed=3.0))
    shift = setup.system.model.shifting
    assert shift.scale == "speed" and float(shift.speed) == 3.0
