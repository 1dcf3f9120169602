"""Particle shifting (vsph_jax.shifting): fixed point, direction, velocity correction, opt-in."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import scenes
from vsph_jax.explicit import central_difference
from vsph_jax.lagrangian import density
from vsph_jax.neighbors import neighbor_search, pairs_of
from vsph_jax.shifting import ParticleShifting


def _setup(dtype, **changes):
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, **changes)
    setup = scenes.build(scene, dtype=dtype)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(setup.state.position)
    return setup, search, nbrs


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_uniform_lattice_is_a_fixed_point(dtype):
    setup, _, nbrs = _setup(dtype)
    system, x = setup.system, setup.state.position
    pairs = pairs_of(nbrs)
    dr = ParticleShifting(coefficient=jnp.asarray(0.1, dtype)).displacement(x, density(x, system, pairs), system, pairs)
    assert float(jnp.max(jnp.abs(dr))) < {jnp.float32: 1e-6, jnp.float64: 1e-12}[dtype] * setup.scene.dx


def test_shift_reduces_the_density_spread_of_a_perturbed_lattice():
    setup, search, nbrs = _setup(jnp.float64, perturbation=0.2)
    system, x = setup.system, setup.state.position
    shift = ParticleShifting(coefficient=jnp.asarray(0.1))
    v = setup.state.velocity
    spread = []
    for _ in range(5):
        rho = density(x, system, pairs_of(nbrs))
        spread.append(float(jnp.std(rho)))
        x, v = shift(x, v, rho, system, pairs_of(nbrs))
        nbrs = search.update(x, nbrs)
    assert all(b < a for a, b in zip(spread, spread[1:]))
    assert spread[-1] < 0.8 * spread[0]


def test_velocity_correction_follows_a_smooth_field():
    """After the shift, v is the initial field at the new position, to O(shift^2) plus the SPH error."""
    setup, _, nbrs = _setup(jnp.float64, perturbation=0.2)
    system, x, v = setup.system, setup.state.position, setup.state.velocity
    pairs = pairs_of(nbrs)
    x1, v1 = ParticleShifting(coefficient=jnp.asarray(0.1))(x, v, density(x, system, pairs), system, pairs)
    exact = scenes._velocity_field(setup.scene, np.asarray(x1))
    moved = float(jnp.max(jnp.linalg.norm(x1 - x, axis=-1)))
    assert moved > 1e-3 * setup.scene.dx
    # the corrected velocity is closer to the field at the new position than the uncorrected one
    assert np.linalg.norm(np.asarray(v1) - exact) < 0.5 * np.linalg.norm(np.asarray(v) - exact)


def test_off_by_default_and_zero_coefficient_changes_nothing():
    setup, search, nbrs = _setup(jnp.float64)
    assert setup.system.model.shifting is None
    _, step = central_difference(search)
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
