"""Forces from autodiff of the Lagrangian against the hand-derived SPH formulas (float64).

eq. (31) with a finite-k (Tait) pressure, Morris viscosity and Monaghan viscosity; linear
and angular momentum of the internal forces.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import scenes
from vsph_jax.lagrangian import (ArtificialViscosity, Hyperviscosity, MorrisViscosity, potential_energy, pressure,
                                 rayleigh_dissipation, volumetric_energy)
from vsph_jax.neighbors import neighbor_search, pairs_of
from vsph_jax.particles import FLUID

import reference
from helpers import free_cluster, perturbed

PERIODIC_3D = scenes.Scene(
    name="periodic_3d", dim=3, lower=(0.0, 0.0, 0.0), upper=(0.6, 0.6, 0.6), periodic=(True, True, True), dx=0.1,
    t_end=1.0, fluid_blocks=(((0.0, 0.0, 0.0), (0.6, 0.6, 0.6)),), walls="none", allow_tension=True,
)

CASES = {
    "2d_walls": lambda: dataclasses.replace(scenes.preset("hydrostatic"), dx=0.1),
    "2d_periodic": lambda: dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12),
    "2d_plates": lambda: dataclasses.replace(scenes.preset("poiseuille"), dx=1e-4),
    "3d_walls": lambda: dataclasses.replace(scenes.preset("dam_break_3d"), dx=0.25),
    "3d_periodic": lambda: PERIODIC_3D,
}


def _lengths(scene):
    return [(hi - lo) if p else None for lo, hi, p in zip(scene.lower, scene.upper, scene.periodic)]


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    setup = scenes.build(CASES[request.param](), dtype=jnp.float64)
    state = perturbed(setup, amplitude=0.2)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(state.position)
    return request.param, setup, state, pairs_of(nbrs)


def test_pressure_force_equals_eq31(case):
    name, setup, state, pairs = case
    system = setup.system
    x = state.position
    force = -jax.jit(jax.grad(lambda y: potential_energy(y, system, pairs)[0]))(x)
    # hand-derived, brute force over all pairs
    p_ = system.particles
    pos, mass = np.asarray(x), np.asarray(p_.mass)
    fluid = np.asarray(p_.kind) == FLUID
    h = float(system.model.h)
    rho = reference.density(pos, mass, h, _lengths(setup.scene), np.asarray(p_.density_offset))
    vol = system.model.volumetric
    P = reference.tait_pressure(rho, float(system.model.rest_density), float(vol.stiffness), float(vol.gamma),
                                fluid & vol.allow_tension)
    expected = reference.pressure_force(pos, mass, rho, P, h, _lengths(setup.scene))
    if system.model.gravity is not None:
        expected = expected + mass[:, None] * np.asarray(system.model.gravity)[None, :]
    assert np.abs(P).max() > 0, "the check needs non-trivial pressures"
    scale = np.abs(expected[fluid]).max()
    np.testing.assert_allclose(np.asarray(force)[fluid], expected[fluid], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(pressure(jnp.asarray(rho), system)), P, rtol=1e-10, atol=1e-10 * np.abs(P).max())


def test_viscous_forces_equal_morris_and_monaghan(case):
    name, setup, state, pairs = case
    system = setup.system
    nu, alpha, c0 = 0.02, 0.3, 12.0
    for no_slip in (True, False):
        terms = (MorrisViscosity(viscosity=jnp.asarray(nu), no_slip=no_slip),
                 ArtificialViscosity(alpha=jnp.asarray(alpha), sound_speed=jnp.asarray(c0)))
        sys2 = dataclasses.replace(system, model=dataclasses.replace(system.model, dissipation=terms))
        x, v = state.position, state.velocity
        rho, force = jax.jit(lambda x, v, sys2: (  # compiled whole: op by op it takes several times longer
            lambda rho: (rho, -jax.grad(rayleigh_dissipation, argnums=1)(x, v, sys2, pairs, rho)))(
            potential_energy(x, sys2, pairs)[1]))(x, v, sys2)
        pos, vel, mass = np.asarray(x), np.asarray(v), np.asarray(system.particles.mass)
        fluid = np.asarray(system.particles.kind) == FLUID
        h = float(system.model.h)
        lengths = _lengths(setup.scene)
        rho_np = np.asarray(rho)
        any_fluid = fluid[:, None] | fluid[None, :]
        both_fluid = fluid[:, None] & fluid[None, :]
        morris_pairs = any_fluid if no_slip else both_fluid
        expected = reference.morris_force(pos, vel, mass, rho_np, h, nu, lengths, morris_pairs)
        expected += reference.monaghan_force(pos, vel, mass, rho_np, h, alpha, c0, lengths, any_fluid)
        scale = np.abs(expected[fluid]).max()
        np.testing.assert_allclose(np.asarray(force)[fluid], expected[fluid], rtol=0, atol=1e-10 * scale)


def test_hyperviscous_force_equals_its_matrix_form(case):
    """The hyperviscous force by jax.grad of its Rayleigh function equals -nu_4 L^T M L v with L Morris's Laplacian
    assembled pair by pair (tests/reference.py); it dissipates (v . F = -2R < 0) and its fluid forces sum to zero."""
    name, setup, state, pairs = case
    system = setup.system
    nu4 = 3e-3 * float(system.model.h) ** 4  # any positive number: the check is linear in it
    terms = (Hyperviscosity(coefficient=jnp.asarray(nu4)),)
    sys2 = dataclasses.replace(system, model=dataclasses.replace(system.model, dissipation=terms))
    x = state.position
    v = state.velocity + jax.random.normal(jax.random.PRNGKey(3), x.shape)  # a rough field: the term's target
    fluid = np.asarray(system.particles.kind) == FLUID
    v = jnp.where(jnp.asarray(fluid)[:, None], v, 0.0)
    rho, r4, force = jax.jit(lambda x, v, sys2: (lambda rho: (
        rho, rayleigh_dissipation(x, v, sys2, pairs, rho),
        -jax.grad(rayleigh_dissipation, argnums=1)(x, v, sys2, pairs, rho)))(potential_energy(x, sys2, pairs)[1]))(
        x, v, sys2)
    expected = reference.hyperviscous_force(np.asarray(x), np.asarray(v), np.asarray(system.particles.mass),
                                            np.asarray(rho), float(system.model.h), nu4, _lengths(setup.scene), fluid)
    scale = np.abs(expected[fluid]).max()
    assert scale > 0
    np.testing.assert_allclose(np.asarray(force)[fluid], expected[fluid], rtol=0, atol=1e-10 * scale)
    assert float(r4) > 0
    np.testing.assert_allclose(float(jnp.sum(v * force)), -2.0 * float(r4), rtol=1e-10)
    assert np.abs(np.asarray(force)[fluid].sum(axis=0)).max() < 1e-10 * np.abs(np.asarray(force)).sum()


@pytest.mark.parametrize("name", ["poiseuille", "cavity_re100"])
def test_no_slip_wall_extrapolation(name):
    """Morris's extrapolated wall velocity: fluid-wall pairs weighted by beta = min(beta_max, 1 + d_B/d_A),
    d the distances to the wall surface at the box point nearest the wall particle (numpy, all pairs)."""
    scene = scenes.preset(name)
    scene = dataclasses.replace(scene, dx=(scene.upper[1] - scene.lower[1]) / 8)
    setup = scenes.build(scene, dtype=jnp.float64)
    state = perturbed(setup, amplitude=0.1)
    system = setup.system
    (morris,) = system.model.dissipation
    assert morris.wall_box is not None and morris.no_slip
    search = neighbor_search(system.space, setup.cutoff, setup.skin)
    pairs = pairs_of(search.allocate(state.position))
    x, v = state.position, state.velocity
    rho = jax.jit(lambda x: potential_energy(x, system, pairs)[1])(x) if system.model.volumetric is not None else None
    force = -jax.jit(jax.grad(rayleigh_dissipation, argnums=1))(x, v, system, pairs, rho)
    pos, mass = np.asarray(x), np.asarray(system.particles.mass)
    fluid = np.asarray(system.particles.kind) == FLUID
    lo, hi = (np.asarray(b, np.float64) for b in morris.wall_box)
    near = np.clip(pos, lo, hi)  # per (wall) particle b: nearest point of the fluid box
    out = pos - near
    d_b = np.linalg.norm(out, axis=1)
    normal = out / np.where(d_b > 0, d_b, 1.0)[:, None]
    d_a = np.einsum("bk,abk->ab", normal, near[None, :, :] - pos[:, None, :])  # [a, b]
    beta = np.minimum(morris.beta_max, 1.0 + d_b[None, :] / np.where(d_a > 0, d_a, 1.0))
    beta = np.where(d_a > 0, beta, morris.beta_max)
    mixed = fluid[:, None] & ~fluid[None, :]
    weight = np.where(mixed, beta, 1.0)
    any_fluid = fluid[:, None] | fluid[None, :]
    expected = reference.morris_force(pos, np.asarray(v), mass, np.asarray(rho), float(system.model.h),
                                      float(morris.viscosity), _lengths(scene), any_fluid, weight)
    assert np.any(mixed & (weight > 1.0) & (weight < morris.beta_max))  # the test exercises the extrapolation
    scale = np.abs(expected[fluid]).max()
    np.testing.assert_allclose(np.asarray(force)[fluid], expected[fluid], rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_internal_forces_conserve_momentum(dim):
    system, state, search = free_cluster(n=80 if dim == 2 else 100, dim=dim)
    system = dataclasses.replace(system, model=dataclasses.replace(
        system.model, dissipation=(ArtificialViscosity(alpha=jnp.asarray(0.5), sound_speed=jnp.asarray(10.0)),
                                   MorrisViscosity(viscosity=jnp.asarray(0.05)))))
    pairs = pairs_of(search.allocate(state.position))
    x, v = state.position, state.velocity
    f_p = -jax.jit(jax.grad(lambda y: potential_energy(y, system, pairs)[0]))(x)
    rho = jax.jit(lambda x: potential_energy(x, system, pairs)[1])(x)
    dissip = jax.jit(jax.grad(lambda w, s: rayleigh_dissipation(x, w, s, pairs, rho)))
    f_morris = -dissip(v, dataclasses.replace(system, model=dataclasses.replace(system.model, dissipation=system.model.dissipation[1:])))
    f_av = -dissip(v, dataclasses.replace(system, model=dataclasses.replace(system.model, dissipation=system.model.dissipation[:1])))
    for f in (f_p, f_av, f_morris):
        scale = np.abs(np.asarray(f)).sum()
        assert scale > 0
        assert np.abs(np.asarray(f).sum(axis=0)).max() < 1e-13 * scale
    # angular momentum: central pair forces (pressure, artificial viscosity)
    xc = np.asarray(x) - np.asarray(x).mean(axis=0)
    for f in (f_p, f_av):
        f = np.asarray(f)
        torque = np.cross(xc, f) if dim == 3 else xc[:, 0] * f[:, 1] - xc[:, 1] * f[:, 0]
        scale = np.abs(np.linalg.norm(xc, axis=-1) * np.linalg.norm(f, axis=-1)).sum()
        assert np.abs(torque.sum(axis=0)).max() < 1e-13 * scale


def test_energy_terms_only_where_declared():
    setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 10), dtype=jnp.float64)
    model = setup.system.model
    assert model.gravity is None
    assert [type(t).__name__ for t in model.dissipation] == ["MorrisViscosity"]
    assert setup.n_wall == 0
    # volumetric energy vanishes at rest density
    rho = jnp.full((setup.n_fluid,), 1000.0)
    assert float(volumetric_energy(rho, setup.system)) == 0.0
