"""The explicit variational integrator (eq. 10): eq. (9) satisfied, bounded energy error,
neighbour-list overflow handled, hydrostatic tank."""
import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import driver, scenes
from vsph_jax.explicit import central_difference
from vsph_jax.lagrangian import discrete_lagrangian, lagrangian
from vsph_jax.neighbors import neighbor_search, pairs_of
from vsph_jax.particles import FLUID

from helpers import perturbed


@pytest.fixture(scope="module")
def tgv():
    """Inviscid Taylor-Green start, 20 x 20, periodic, float64."""
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 20, viscosity=0.0)
    return scenes.build(scene, dtype=jnp.float64)


@pytest.mark.parametrize("name", ["hydrostatic", "taylor_green"])
def test_step_solves_discrete_euler_lagrange(name):
    """A step makes D2 L(n-1, n) + D1 L(n, n+1) = 0 (eq. 9), both terms by jax.grad of L_d."""
    setup = scenes.build(dataclasses.replace(scenes.preset(name), dx=0.1, viscosity=0.0, artificial_viscosity=0.0),
                         dtype=jnp.float64)
    state = perturbed(setup)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(state.position)
    _, step = central_difference(search)
    dt = jnp.asarray(setup.dt)
    new, nbrs2, _ = jax.jit(step)(state, nbrs, setup.system, dt)
    pairs = pairs_of(nbrs2)
    x_prev = state.position - dt * state.velocity
    x_n, x_next = state.position, new.position

    def action(x):
        return discrete_lagrangian(x_prev, x, setup.system, pairs, dt) + discrete_lagrangian(x, x_next, setup.system, pairs, dt)

    residual = np.asarray(jax.jit(jax.grad(action))(x_n))
    fluid = np.asarray(setup.system.particles.kind) == FLUID
    force = np.asarray(jax.jit(jax.grad(lambda x: lagrangian(x, state.velocity, setup.system, pairs)[0]))(x_n))
    scale = float(dt) * np.abs(force[fluid]).max()
    assert scale > 0
    assert np.abs(residual[fluid]).max() < 1e-9 * scale


def test_energy_error_bounded_without_drift(tgv):
    """Inviscid periodic run, 2,000 steps at the acoustic CFL limit (C = 0.25).

    Bound: a symplectic integrator's energy error oscillates with amplitude about
    (omega dt)^2 times the energy in the fastest (acoustic) modes; with omega dt ~ CFL and
    the compressive energy ~ Ma^2 = 1 % of the total, that is ~1e-3 of E0 (measured: 3e-3 at
    worst). We allow 1e-2 at any step, and a drift (change of the mean between the second
    and the last quarter of the run) of at most 2e-3: a non-symplectic scheme at this dt
    (forward Euler) drifts by more than that within a few hundred steps.
    """
    setup = tgv
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    _, step = central_difference(search)
    nbrs = search.allocate(setup.state.position, extra_capacity=20)
    chunk = driver.chunk_function(step, 2000)
    _, _, stats = chunk(setup.state, nbrs, setup.system, jnp.asarray(setup.dt))
    assert not bool(jnp.any(stats.overflow))
    energy = np.asarray(stats.energy)
    e0 = energy[0]
    assert np.abs(energy - e0).max() < 1e-2 * e0
    drift = abs(energy[1500:].mean() - energy[500:1000].mean())
    assert drift < 2e-3 * e0
    # the flow is not trivially static: kinetic energy was exchanged
    assert np.abs(energy - e0).max() > 1e-7 * e0


def test_overflow_reallocates_and_matches_large_allocation(caplog):
    """A list allocated with no head room overflows as the lattice deforms; the driver must
    reallocate, log it and redo the chunk. Viscous flow, so round-off differences are not amplified."""
    setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 20, neighbor_capacity=1.25,
                                             cell_capacity=1.25), dtype=jnp.float64)  # the driver grows from jax-md's
    tight = neighbor_search(setup.system.space, setup.cutoff, setup.skin, capacity_multiplier=1.0)
    with caplog.at_level("WARNING", logger="vsph_jax"):
        small = driver.simulate(setup, t_end=0.6, frame_interval=0.15, nbrs=tight.allocate(setup.state.position))
    logged = [r.getMessage() for r in caplog.records if "neighbour list overflowed" in r.getMessage()]
    assert len(logged) == small.summary["neighbor"]["reallocations"]
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    big_nbrs = search.allocate(setup.state.position, extra_capacity=40)
    large = driver.simulate(setup, t_end=0.6, frame_interval=0.15, nbrs=big_nbrs)
    assert small.summary["neighbor"]["reallocations"] >= 1
    assert large.summary["neighbor"]["reallocations"] == 0
    np.testing.assert_allclose(np.asarray(small.state.position), np.asarray(large.state.position), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(small.state.velocity), np.asarray(large.state.velocity), rtol=0, atol=1e-10)


def test_hydrostatic_tank_settles():
    """Pressure profile rho g (H - y) within 5 % (of rho g H, averaged over 10 horizontal bins
    and the frames of t in [2, 3] s), no particle through a wall."""
    setup = scenes.build(scenes.preset("hydrostatic"), dtype=jnp.float32)
    frames = []
    result = driver.simulate(setup, t_end=3.0, frame_interval=0.1, on_frame=lambda i, f: frames.append(f))
    rho0, g, H = 1000.0, 9.81, 1.0
    bins = np.linspace(0.0, H, 11)
    errors = []
    for f in frames:
        if float(f["time"]) < 2.0 - 1e-6:
            continue
        fluid = f["kind"] == FLUID
        y, p = f["position"][fluid, 1], f["pressure"][fluid]
        assert y.min() > 0.0, "a particle went through the bottom wall"
        x = f["position"][fluid, 0]
        assert x.min() > 0.0 and x.max() < 1.0, "a particle went through a side wall"
        idx = np.digitize(y, bins) - 1
        p_bin = np.array([p[idx == k].mean() for k in range(10)])
        y_bin = np.array([y[idx == k].mean() for k in range(10)])
        errors.append(np.abs(p_bin - rho0 * g * (H - y_bin)) / (rho0 * g * H))
    errors = np.array(errors)
    assert len(errors) >= 10
    assert errors.mean(axis=0).max() < 0.05, errors.mean(axis=0)
    assert result.summary["diagnostics"]["max_speed"] < 0.1 * np.sqrt(g * H)


@pytest.mark.parametrize("name,method,changes", [
    ("taylor_green", "wcsph", {"shifting": 0.1}),        # Morris viscosity, shifting, periodic
    ("cavity_re100", "wcsph", {}),                       # no-slip walls (the wall factor), a moving lid
    ("dam_break", "wcsph", {}),                          # artificial viscosity, open tank
    ("taylor_green", "isph", {"shifting": 0.1, "projection": "standard"}),  # the density Jacobian's blocks
    ("cavity_re100", "isph", {}),
])
def test_pair_sums_hold_no_pair_major_vectors(name, method, changes):
    """Every per-pair vector of a step is kept by components (density.pair_geometry, the density Jacobian's blocks,
    the dissipations, the wall factor, shifting, the rebuild's candidates): no 3-D floating array of N rows and d
    components, (N, width, d) or (d, N, width) for any width (the list's slots, the projection's support capacity,
    the rebuild's candidates), appears in a step or in its reverse-mode gradient (explicit: both adjoints).
    Reverse mode transposes each slice of a stacked array into a pad to its full shape, which XLA on this CPU
    computes as one fusion per component, each repeating the pair's whole cotangent: with the viscosity's pair
    velocities stacked, the explicit Taylor-Green rollout gradient took 1.4 times as long (README, "Gradient cost
    and memory"). Lowered only, not compiled. 16 per side: jax-md's own list (a box too small for a cell list)
    builds (N, N, d) arrays of its own."""
    setup = scenes.build(dataclasses.replace(scenes.preset(name), dx=1 / 16, **changes), dtype=jnp.float64,
                         method=method)
    search = setup.neighbor_search()
    assert search.cell_list
    nbrs = search.allocate(setup.state.position)
    n, d = setup.state.position.shape
    stacked = re.compile(rf"tensor<(?:{n}x\d+x{d}|{d}x{n}x\d+)xf(?:32|64)>")
    dt = jnp.asarray(setup.dt)
    adjoints = ("autodiff", "symmetric") if method == "wcsph" else (None,)
    for adjoint in adjoints:
        init, step = (driver.make_step(method, search, adjoint=adjoint) if adjoint
                      else driver.make_step(method, search, setup.scene.projection_options))
        state = setup.state if init is None else jax.jit(init)(setup.state, nbrs, setup.system, dt)[0]

        def loss(x, v):
            new, _, _ = step(dataclasses.replace(state, position=x, velocity=v), nbrs, setup.system, dt)
            return jnp.sum(new.velocity ** 2) + jnp.sum(new.position ** 2)

        text = jax.jit(jax.value_and_grad(loss, argnums=(0, 1))).lower(state.position, state.velocity).as_text()
        assert f"tensor<{n}x{nbrs.idx.shape[1]}xf64>" in text  # the pairs' own arrays: the syntax the pattern reads
        assert not stacked.findall(text), (name, method, adjoint, sorted(set(stacked.findall(text))))
