"""The fractional-step projection (eqs. 32, 33, 41): cross-checks against the paper's
hand-derived matrix (eq. 42), a dense solve, eq. (9) for the Lagrangian of eq. (23),
and runs (hydrostatic tank, dam break at ten times the explicit time step)."""
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import driver, scenes
from vsph_jax.lagrangian import discrete_lagrangian_fractional, pressure_energy, rayleigh_dissipation
from vsph_jax.neighbors import make_space, neighbor_search, overflow_reason, pairs_of
from vsph_jax.particles import FLUID
from vsph_jax.projection import (ConjugateGradient, DenseSolve, fractional_step, pressure_system, step_pairs,
                                 support_capacity)

import reference
from helpers import perturbed


def _lengths(scene):
    return [(hi - lo) if p else None for lo, hi, p in zip(scene.lower, scene.upper, scene.periodic)]


@pytest.mark.parametrize("dim", [2, 3])
def test_operator_equals_paper_K(dim):
    """K of eq. (42), assembled term by term, equals diag(rho^2) A of the matrix-free operator
    applied to unit vectors: K = K1 + K2 - K3 + K4 (K3 as printed has the wrong sign)."""
    if dim == 2:
        scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 14)
    else:
        scene = scenes.Scene(name="box3", dim=3, lower=(0.0,) * 3, upper=(0.6,) * 3, periodic=(True,) * 3,
                             dx=0.1, t_end=1.0, fluid_blocks=(((0.0,) * 3, (0.6,) * 3),), walls="none",
                             )
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    state = perturbed(setup, amplitude=0.2)
    system = setup.system
    pairs = pairs_of(neighbor_search(system.space, setup.cutoff, setup.skin).allocate(state.position))
    dt = 0.01
    n = state.position.shape[0]

    @jax.jit  # one compiled program (run op by op, the vmap over n unit vectors takes several times longer)
    def assemble(x):
        ps = pressure_system(x, system, pairs, dt, 0.5)
        return jax.vmap(ps.apply, in_axes=1, out_axes=1)(jnp.eye(n, dtype=x.dtype)), ps.rho, ps.constrained

    A, rho, constrained = assemble(state.position)
    assert 150 <= n <= 400 and bool(jnp.all(constrained))
    A, rho = np.asarray(A), np.asarray(rho)
    K_op = rho[:, None] ** 2 * A

    pos, m = np.asarray(state.position), np.asarray(system.particles.mass)
    h = float(system.model.h)
    g = reference.grad_w(reference.displacements(pos, _lengths(scene)), h, dim)  # g[a, c] = grad W(x_a - x_c)
    S = np.einsum("c,ack->ak", m, g)  # sum_c m_c grad W_ac
    pre = dt / (2 * rho[None, :] ** 2) * m[:, None] * m[None, :]  # dt m_a m_b / (2 rho_b^2)
    # paper's notation: grad W_a(x_c) = grad W(x_c - x_a) = g[c, a]
    K1 = pre * np.einsum("c,cak,cbk->ab", m, g, g)
    K2 = pre * np.einsum("bak,bk->ab", g, S)               # grad W_a(x_b) . sum_c m_c grad W_c(x_b)
    K3 = pre * np.einsum("c,cak,abk->ab", m, g, g)         # sum_c m_c grad W_a(x_c) . grad W_b(x_a)
    K4 = np.diag(dt * m / (2 * rho**2) * np.sum(S * S, axis=1))
    K = K1 + K2 - K3 + K4
    scale = np.abs(K).max()
    np.testing.assert_allclose(K_op, K, rtol=0, atol=1e-10 * scale)
    # the printed sign of K3 does not match
    assert np.abs(K1 + K2 + K3 + K4 - K_op).max() > 1e-3 * scale
    # A is symmetric positive semi-definite
    np.testing.assert_allclose(A, A.T, rtol=0, atol=1e-12 * np.abs(A).max())
    assert np.linalg.eigvalsh(0.5 * (A + A.T)).min() > -1e-12 * np.abs(A).max()


@pytest.fixture(scope="module")
def tank():
    scene = dataclasses.replace(scenes.preset("hydrostatic"), dx=0.1, hydrostatic_start=False)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    state = perturbed(setup, amplitude=0.1, seed=4)
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    return setup, state, search


def test_cg_equals_dense_and_meets_constraint(tank):
    setup, state, search = tank
    nbrs = search.allocate(state.position)
    dt = jnp.asarray(setup.dt)
    state = dataclasses.replace(state, pressure_half=jnp.asarray(
        np.random.default_rng(1).uniform(0, 5000, size=state.pressure.shape)))
    _, step_cg = fractional_step(search, solver=ConjugateGradient(tol=1e-10, regularization=0.0))
    _, step_dense = fractional_step(search, solver=DenseSolve())
    a, nb, stats_a = jax.jit(step_cg)(state, nbrs, setup.system, dt)
    b, _, _ = jax.jit(step_dense)(state, nbrs, setup.system, dt)
    assert float(stats_a.solver_residual) < 1e-10
    np.testing.assert_allclose(np.asarray(a.pressure_half), np.asarray(b.pressure_half), rtol=0,
                               atol=1e-7 * np.abs(np.asarray(b.pressure_half)).max())
    np.testing.assert_allclose(np.asarray(a.velocity), np.asarray(b.velocity), rtol=0, atol=1e-9)
    # the constraint after the projection: rate of (v^{n+1/2} + v^{n-1/2}) on constrained unknowns,
    # against the stabilisation L dP and the finite-k term 2 V0 dP / (k dt) (zero here)

    @jax.jit
    def constraint(a, state, nb):
        ps = pressure_system(state.position, setup.system, pairs_of(nb), dt, 0.95, 0.05)
        dp = a.pressure_half - ps.expand(state.pressure_half)  # wall columns share the representative's value
        lhs = ps.restrict(ps.weight * ps.density_rate(a.velocity + state.velocity))
        allowed = ps.restrict(ps.stabilization(dp)) + ps.compliance * dp
        rhs = ps.restrict(ps.weight * ps.density_rate(state.velocity))
        return lhs, allowed, rhs, ps.constrained, ps.unknown

    lhs, allowed, rhs, constrained, unknown = map(np.asarray, constraint(a, state, nb))
    resid = np.where(constrained, lhs - allowed, 0.0)
    assert np.linalg.norm(resid) < 1e-8 * np.linalg.norm(np.where(constrained, rhs, 0.0))
    # free-surface particles end at P = 0
    unconstrained = unknown & ~constrained
    assert unconstrained.any()
    assert np.all(np.asarray(a.pressure_half)[unconstrained] == 0.0)


def test_cg_start_costs_one_application_less_and_moves_no_solution_or_derivative():
    """ConjugateGradient.solve with a start g solves (A + eps D) x = b + eps D g from x0 = g: the solution solving
    for the change from zero gives (x = g + (A + eps D)^{-1} (b - A g)), with one application of A fewer (jax's CG
    applies A to its x0 once; from zero the change's rhs b - A g costs one more), and tangents (forward mode, whose
    solves start at g scaled by the tangent's component along b) and cotangents equal a dense solve's."""
    rng = np.random.default_rng(5)
    n = 60
    q = rng.normal(size=(n, n))
    mat = jnp.asarray(q @ q.T + n * np.eye(n))
    diagonal = jnp.diag(mat)
    x_true = jnp.asarray(rng.normal(size=n))
    b = mat @ x_true
    g = x_true + 0.01 * jnp.asarray(rng.normal(size=n))  # a good start, as the last step's pressure is
    eps = 1e-6
    slv = ConjugateGradient(tol=1e-12, regularization=eps)
    calls = []

    def op(v):
        jax.debug.callback(lambda: calls.append(1))
        return mat @ v

    x, info = jax.jit(lambda b, g: slv.solve(op, b, diagonal, n, 0.0, guess=g))(b, g)
    jax.block_until_ready(x)
    with_start, calls[:] = len(calls), []
    y, _ = jax.jit(lambda b, g: slv.solve(op, b - op(g), diagonal, n, 0.0))(b, g)
    jax.block_until_ready(y)
    from_zero = len(calls)
    assert float(info.residual) < 1e-6  # of A x = b: the shift's eps D (x - g) is left, tol is met on the shifted system
    assert with_start <= from_zero - 1, (with_start, from_zero)
    shifted = mat + eps * jnp.diag(diagonal)
    expected = g + jnp.linalg.solve(shifted, b - mat @ g)
    np.testing.assert_allclose(np.asarray(x), np.asarray(expected), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(y + g), np.asarray(expected), rtol=0, atol=1e-10)
    # derivatives: in b, d x = (A + eps D)^{-1} d b; in g, (A + eps D)^{-1} eps D d g
    db, dg = jnp.asarray(rng.normal(size=n)), jnp.asarray(rng.normal(size=n))
    solve = lambda b, g: slv.solve(op, b, diagonal, n, 0.0, guess=g)[0]  # noqa: E731
    _, tangent = jax.jvp(solve, (b, g), (1e-6 * db, dg))
    exact = jnp.linalg.solve(shifted, 1e-6 * db + eps * diagonal * dg)
    np.testing.assert_allclose(np.asarray(tangent), np.asarray(exact), rtol=0, atol=1e-9 * float(jnp.abs(exact).max()))
    w = jnp.asarray(rng.normal(size=n))
    grad_b, grad_g = jax.grad(lambda b, g: jnp.dot(w, solve(b, g)), argnums=(0, 1))(b, g)
    lam = jnp.linalg.solve(shifted, w)
    np.testing.assert_allclose(np.asarray(grad_b), np.asarray(lam), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(grad_g), np.asarray(eps * diagonal * lam), rtol=0, atol=1e-12)


def test_pressure_force_from_autodiff_equals_eq31(tank):
    setup, state, search = tank
    pairs = pairs_of(search.allocate(state.position))
    system = setup.system
    P = jnp.asarray(np.random.default_rng(2).uniform(-2000, 8000, size=state.pressure.shape))
    force = -jax.jit(jax.grad(lambda x: pressure_energy(x, P, system, pairs)))(state.position)
    pos, m = np.asarray(state.position), np.asarray(system.particles.mass)
    rho = reference.density(pos, m, float(system.model.h), _lengths(setup.scene), np.asarray(system.particles.density_offset))
    expected = reference.pressure_force(pos, m, rho, np.asarray(P), float(system.model.h), _lengths(setup.scene))
    fluid = np.asarray(system.particles.kind) == FLUID
    np.testing.assert_allclose(np.asarray(force)[fluid], expected[fluid], rtol=0,
                               atol=1e-10 * np.abs(expected[fluid]).max())


def test_step_force_equals_grad_of_lagrangian_terms(tank):
    """The predictor's force (pressure through the step's linearised density) equals jax.grad of
    the external and pressure potentials and of the Rayleigh function, each differentiated whole."""
    from vsph_jax.lagrangian import external_energy, rayleigh_dissipation
    from vsph_jax.projection import explicit_force

    setup, state, search = tank
    pairs = pairs_of(search.allocate(state.position))
    system = setup.system
    rng = np.random.default_rng(4)
    P = jnp.asarray(rng.uniform(-2000, 8000, size=state.pressure.shape))
    v = jnp.asarray(rng.normal(size=state.velocity.shape))
    x = state.position

    @jax.jit
    def both(x, v, P):
        ps = pressure_system(x, system, pairs, 1e-3, 0.95)
        got = explicit_force(x, v, P, system, ps)
        want = -jax.grad(lambda y: external_energy(y, system) + pressure_energy(y, P, system, pairs, x))(x)
        return got, want - jax.grad(rayleigh_dissipation, argnums=1)(x, v, system, pairs, ps.rho)

    got, want = map(np.asarray, both(x, v, P))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())


def test_step_solves_euler_lagrange_of_eq23():
    """A projection step (k = inf, dense solve, no free surface switching: a periodic box) makes
    the residual of eq. (9) for the Lagrangian (23) vanish, both terms by jax.grad."""
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, viscosity=0.0)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    state = perturbed(setup, amplitude=0.1)
    state = dataclasses.replace(state, pressure_half=jnp.asarray(
        np.random.default_rng(3).uniform(-300, 300, size=state.pressure.shape)))
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(state.position)
    _, step = fractional_step(search, solver=DenseSolve())
    dt = jnp.asarray(setup.dt)
    new, nb, _ = jax.jit(step)(state, nbrs, setup.system, dt)
    pairs = pairs_of(nb)
    x_prev = state.position - dt * state.velocity
    # the pressure that entered the step, before the periodic box's constant was removed:
    p_half = 2.0 * new.pressure - state.pressure_half
    shift = new.pressure_half - p_half  # a constant (the free constant of a periodic box)
    assert np.ptp(np.asarray(shift)) < 1e-8 * np.abs(np.asarray(p_half)).max()

    def action(x):
        return (discrete_lagrangian_fractional(x_prev, x, state.pressure_half, setup.system, pairs, dt)
                + discrete_lagrangian_fractional(x, new.position, p_half, setup.system, pairs, dt))

    residual = np.asarray(jax.jit(jax.grad(action))(state.position))
    force = np.asarray(jax.jit(jax.grad(lambda x: pressure_energy(x, p_half, setup.system, pairs)))(state.position))
    assert np.abs(residual).max() < 1e-8 * float(dt) * np.abs(force).max()


@pytest.mark.parametrize("constraint", [
    "velocity",
    # the position level (its default target J^{n+1} = max(J^n, 1)): passed in 95 s on 2026-12-17 (and again since
    # its Newton residual carries the stabilisation: 34 s with the H/dx = 10 test on two workers), too long for
    # the suite, which runs test_position_level_holds_a_tank_at_rest at H/dx = 10 instead (eq. 20 as printed
    # ran for > 300 s and grew to 15 GB here)
    pytest.param("position", marks=pytest.mark.slow),
])
def test_hydrostatic_tank_projection(constraint):
    """H/dx = 40: bottom pressure within 1 % of rho g H, spurious speed below 1e-3 sqrt(gH) after
    settling, fluid volume (sum m/rho) drift under 0.5 % over 2 s. The tank is half the preset's width, 20 columns
    by 40 rows (the 40 x 40 tank's run took 90-100 s of the suite on 2026-12-21/22; it passes too)."""
    scene = dataclasses.replace(scenes.preset("hydrostatic"), dx=1 / 40, hydrostatic_start=False, upper=(0.5, 1.2),
                                fluid_blocks=(((0.0, 0.0), (0.5, 1.0)),))
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    frames = []
    result = driver.simulate(setup, method="isph", t_end=2.0, frame_interval=0.5, on_frame=lambda i, f: frames.append(f),
                             projection_options={"constraint": constraint} | (
                                 {"wall_contact": "bilateral"} if constraint == "position" else {}))
    g, H, rho0 = 9.81, 1.0, 1000.0
    last = frames[-1]
    fluid = last["kind"] == FLUID
    y, p = last["position"][fluid, 1], last["pressure"][fluid]
    bottom = y < 1.5 / 40
    p_bottom = np.mean(p[bottom] + rho0 * g * y[bottom])  # extrapolated to y = 0
    assert abs(p_bottom - rho0 * g * H) < 0.01 * rho0 * g * H, p_bottom
    speed = np.linalg.norm(last["velocity"][fluid], axis=-1)
    assert speed.max() < 1e-3 * np.sqrt(g * H)
    vol = result.summary["diagnostics"]
    assert abs(vol["volume_final"] - vol["volume_initial"]) < 0.005 * vol["volume_initial"]
    assert y.min() > 0.0


@pytest.mark.parametrize("contact", ["bilateral", "unilateral"])
def test_position_level_holds_a_tank_at_rest(contact):
    """The position-level form (its default target J^{n+1} = max(J^n, 1)) on the hydrostatic tank, H/dx = 10,
    float64, bilateral walls (and unilateral ones, the open tank's default since 2026-12-18), to t = 1 s: no fault, no compression, speed below 1e-2 sqrt(gH), fluid volume drift
    under 0.5 %, bottom pressure within 3 % of rho g H (measured 0.71-0.81 % at t = 0.5-2 s since the Newton
    residual carries the stabilisation, against 0.3-0.8 % for the velocity level on the same tank; 0.9-2.4 % before,
    when the three iterations stopped short of convergence). Eq. (20) as printed (target "average") fails here
    (a 5.5 % compression at step 22): with position_target="average" this test fails (checked)."""
    scene = dataclasses.replace(scenes.preset("hydrostatic"), dx=0.1)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    frames, history = [], []
    result = driver.simulate(setup, method="isph", t_end=1.0, frame_interval=0.5, on_frame=lambda i, f: frames.append(f),
                             on_chunk=history.append,
                             projection_options={"constraint": "position", "position_target": "compression",
                                                 "wall_contact": contact})
    g, H, rho0 = 9.81, 1.0, 1000.0
    last = frames[-1]
    assert float(last["time"]) > 1.0 - 1e-9
    fluid = last["kind"] == FLUID
    y, p = last["position"][fluid, 1], last["pressure"][fluid]
    bottom = y < 1.5 * scene.dx
    p_bottom = np.mean(p[bottom] + rho0 * g * y[bottom])  # extrapolated to y = 0
    assert abs(p_bottom - rho0 * g * H) < 0.03 * rho0 * g * H, p_bottom
    assert max(h["max_speed"] for h in history) < 1e-2 * np.sqrt(g * H)
    assert max(h["max_compression"] for h in history) < 1e-3
    vol = result.summary["diagnostics"]
    assert abs(vol["volume_final"] - vol["volume_initial"]) < 0.005 * vol["volume_initial"]


@pytest.mark.parametrize("constraint", ["velocity", "position"])
def test_unilateral_walls_release_the_pulling_walls(constraint):
    """wall_contact="unilateral" at both constraint levels: 20 steps of the falling column (dam break, dx = a/10,
    float64, the paper's form otherwise). With bilateral walls some walls pull (measured: 27 / 24 walls, down to
    -16 / -15 kPa against a largest pressure of 45 / 36 kPa at the velocity / position level); with unilateral
    ones the released walls hold P = 0 exactly and none pulls by more than 2 % of the largest pressure (measured:
    3 walls at -467 Pa after the velocity level's single re-solve, none at the position level, whose remaining
    Newton iterations solve the reduced set). Without the release in the Newton loop the position level's
    unilateral run equals its bilateral one and this test fails."""
    scene = dataclasses.replace(scenes.preset("dam_break"), dx=0.1)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    system, dt = setup.system, jnp.asarray(setup.dt)
    search = neighbor_search(system.space, setup.cutoff, setup.skin)
    wall = ~np.asarray(system.particles.fluid)
    found = {}
    for contact in ("bilateral", "unilateral"):
        init, step = fractional_step(search, **(scene.projection_options | {"constraint": constraint,
                                                                           "wall_contact": contact}))
        nbrs = search.allocate(setup.state.position)
        state, _ = jax.jit(init)(setup.state, nbrs, system, dt)
        state, nbrs, stats = driver.chunk_function(step, 20)(state, nbrs, system, dt)
        assert not bool(jnp.any(stats.solver_failed)) and not bool(jnp.any(stats.overflow))
        p = np.asarray(state.pressure_half)
        found[contact] = (p[wall].min() / p.max(), int((p[wall] == 0).sum()))
    (pull_b, zero_b), (pull_u, zero_u) = found["bilateral"], found["unilateral"]
    assert pull_b < -0.1  # the walls pull when they may
    assert pull_u > -0.02 and zero_u > zero_b + 10  # released: P = 0 on the walls that pulled


def test_unilateral_first_solve_computes_its_info_only_where_kept():
    """The unilateral walls' first solve hands its SolveInfo on as a function (LinearSolver.solve_deferred), called
    only where it is kept: never with ``release_tolerance`` > 1 (the default: every step solves again), only where no
    wall was released with 1; its true residual (an application of A) is not computed where it is not kept. Against
    the same solver computing it at once (20 steps of the falling column, float64): the same states bit for bit, and
    fewer applications, at most one a step."""
    scene = dataclasses.replace(scenes.preset("dam_break"), dx=0.1)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    system, dt = setup.system, jnp.asarray(setup.dt)
    search = neighbor_search(system.space, setup.cutoff, setup.skin)
    calls = []

    def counted(operator):
        def op(v):
            jax.debug.callback(lambda: calls.append(1))
            return operator(v)
        return op

    class Deferred(ConjugateGradient):
        def solve_deferred(self, operator, rhs, diagonal, n, scale, guess=None):
            return super().solve_deferred(counted(operator), rhs, diagonal, n, scale, guess=guess)

    class Eager(ConjugateGradient):
        def solve_deferred(self, operator, rhs, diagonal, n, scale, guess=None):
            x, info = super().solve_deferred(counted(operator), rhs, diagonal, n, scale, guess=guess)
            done = info()
            return x, lambda: done

    found = {}
    for solver in (Deferred(tol=1e-6), Eager(tol=1e-6)):
        init, step = fractional_step(search, solver=solver, **(scene.projection_options | {"wall_contact": "unilateral"}))
        nbrs = search.allocate(setup.state.position)
        state, _ = jax.jit(init)(setup.state, nbrs, system, dt)
        calls.clear()
        state, nbrs, stats = driver.chunk_function(step, 20)(state, nbrs, system, dt)
        jax.block_until_ready(state.position)
        found[type(solver).__name__] = (len(calls), np.asarray(state.position), np.asarray(stats.solver_residual))
    (n_d, x_d, r_d), (n_e, x_e, r_e) = found["Deferred"], found["Eager"]
    np.testing.assert_array_equal(x_d, x_e)
    np.testing.assert_array_equal(r_d, r_e)
    assert 0 < n_e - n_d <= 20, (n_d, n_e)


def test_unilateral_walls_decide_the_release_at_a_looser_tolerance():
    """``release_tolerance``: the unilateral walls' first solve only decides which walls pull, at that factor times
    the solver's tolerance; the step's pressure is always a second solve at the solver's own, from the form's start
    where walls were released and from the first solution where none was (a continuation: the only solve of the
    paper's increment that has a start). 20 steps (float64, CG tol 1e-8, the paper's form) of the falling column, where
    every step releases walls, and of a tank at rest, where none does, with factors 1 and 3: every step's true
    residual within the tolerance, the same trajectory to the solves' accuracy, and fewer operator applications with
    3 where walls are released."""
    calls, starts = [], []

    class Counting(ConjugateGradient):
        def solve_deferred(self, operator, rhs, diagonal, n, scale, guess=None):
            if guess is not None:
                jax.debug.callback(lambda: starts.append(1))

            def op(v):
                jax.debug.callback(lambda: calls.append(1))
                return operator(v)
            return super().solve_deferred(op, rhs, diagonal, n, scale, guess=guess)

    for name, continuations in (("dam_break", 0), ("hydrostatic", 20)):
        scene = dataclasses.replace(scenes.preset(name), dx=0.1)
        assert scene.projection_options.get("incremental", True)  # the paper's form: the increment from zero
        setup = scenes.build(scene, dtype=jnp.float64, method="isph")
        system, dt = setup.system, jnp.asarray(setup.dt)
        search = neighbor_search(system.space, setup.cutoff, setup.skin)
        found = {}
        for factor in (1.0, 3.0):
            options = scene.projection_options | {"wall_contact": "unilateral", "release_tolerance": factor}
            init, step = fractional_step(search, solver=Counting(tol=1e-8), **options)
            nbrs = search.allocate(setup.state.position)
            state, _ = jax.jit(init)(setup.state, nbrs, system, dt)
            calls.clear()
            starts.clear()
            state, nbrs, stats = driver.chunk_function(step, 20)(state, nbrs, system, dt)
            jax.block_until_ready(state.position)
            assert not bool(jnp.any(stats.solver_failed)) and float(jnp.max(stats.solver_residual)) <= 1e-8, name
            found[factor] = (len(calls), len(starts), np.asarray(state.position), np.asarray(state.pressure_half))
        (n_1, starts_1, x_1, p_1), (n_3, starts_3, x_3, p_3) = found[1.0], found[3.0]
        print(name, "applications", n_1, n_3, "continuations", starts_3)
        assert starts_1 == 0 and starts_3 == continuations, (name, starts_1, starts_3)
        if not continuations:
            assert n_3 < n_1, (name, n_1, n_3)
        np.testing.assert_allclose(x_3, x_1, rtol=0, atol=1e-9 * float(np.ptp(x_1)), err_msg=name)
        np.testing.assert_allclose(p_3, p_1, rtol=0, atol=1e-5 * float(np.max(np.abs(p_1))), err_msg=name)


def test_release_tolerance_is_a_factor_of_at_least_one():
    search = neighbor_search(make_space([0.0, 0.0], [1.0, 1.0], [False, False], margin=0.5), 0.2, 0.05)
    for bad in (0.5, -1, True, "3"):
        with pytest.raises(ValueError, match=f"release_tolerance={bad!r}"):
            fractional_step(search, wall_contact="unilateral", release_tolerance=bad)


def test_position_level_dam_break_gets_through_the_far_wall_impact():
    """The position level with the open tank's unilateral walls runs the dam break (dx = a/20, float32, the
    default dt) to t = 1 s, through the surge's impact on the far wall (t ~ 0.8-0.9 s), where the paper's velocity
    level stops on density (16 % at this resolution, README). Measured 2026-12-18: 400 steps, largest
    compression 1.15 %, the run-up on the far wall 0.44 m high at t = 1 s; also at a/10, a/30 and SPlisHSPlasH's geometry (README)."""
    scene = scenes.apply_overrides(scenes.preset("dam_break"), {"constraint": "position", "dx": "0.05"})
    assert scene.projection_options["wall_contact"] == "unilateral"
    setup = scenes.build(scene, method="isph")
    frames, history = [], []
    driver.simulate(setup, method="isph", t_end=1.0, frame_interval=0.25, on_frame=lambda i, f: frames.append(f),
                    on_chunk=history.append)
    assert float(frames[-1]["time"]) > 1.0 - 1e-4  # float32 time
    assert max(h["max_compression"] for h in history) < 0.03
    fluid = frames[-1]["kind"] == FLUID
    x = frames[-1]["position"][fluid]
    run_up = x[x[:, 0] > 4.5, 1]  # the fluid at the far wall (x = 5a) has climbed it
    assert run_up.size > 0 and run_up.max() > 0.3  # measured 0.44 m at t = 1 s


def test_unilateral_position_level_needs_a_second_newton_iteration():
    search = neighbor_search(make_space([0.0, 0.0], [1.0, 1.0], [False, False], margin=0.5), 0.2, 0.05)
    with pytest.raises(ValueError, match=r"newton_iterations=1.*unilateral"):
        fractional_step(search, constraint="position", wall_contact="unilateral", newton_iterations=1)


def test_dam_break_stable_at_ten_times_explicit_dt():
    scene = dataclasses.replace(scenes.preset("dam_break"), dx=0.1, hydrostatic_start=False)
    explicit_dt = scenes.build(scene).dt
    setup = scenes.build(dataclasses.replace(scene, dt=11 * explicit_dt), method="isph")
    frames = []
    result = driver.simulate(setup, method="isph", t_end=0.8, frame_interval=0.2, on_frame=lambda i, f: frames.append(f))
    assert result.summary["dt"] >= 10 * explicit_dt  # the driver rounds dt down to whole chunks
    front = [f["position"][f["kind"] == FLUID, 0].max() for f in frames]
    assert all(b >= a - 1e-6 for a, b in zip(front, front[1:])) and front[-1] > 3.0
    v_free_fall = np.sqrt(2 * 9.81 * 2.0)
    assert result.summary["diagnostics"]["max_speed"] < 1.5 * v_free_fall


@pytest.mark.parametrize("options", [{"projection": "standard"}, {}, {"constraint": "position"}])
def test_step_on_support_pairs_equals_step_on_whole_list(options):
    """compact_pairs (the step's sums over the pairs within 2h only) changes no result: a dam break's first
    steps (walls, free surface, unilateral walls; the paper's, standard and position forms) in float64 with
    and without it agree to round-off, and the compacted list is smaller."""
    options = dict(options)
    constraint = options.pop("constraint", "velocity")
    scene = scenes.apply_overrides(dataclasses.replace(scenes.preset("dam_break"), dx=0.1), options)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    system, dt = setup.system, jnp.asarray(setup.dt)
    # jittered, and moving about 0.1 dx a step, so that pairs enter and leave the support between x_n and
    # x_{n+1} (the position form's densities at x_{n+1} need the whole list: with the support's pairs there
    # this test fails)
    start = perturbed(setup, amplitude=0.15)
    fluid = np.asarray(system.particles.kind) == FLUID
    kick = np.where(fluid[:, None], np.random.default_rng(2).normal(size=start.velocity.shape), 0.0)
    start = dataclasses.replace(start, velocity=start.velocity + 0.02 * scene.dx / float(dt) * jnp.asarray(kick))
    search = neighbor_search(system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(start.position)
    base = scene.projection_options | {"constraint": constraint}  # the scene's walls: unilateral
    runs = []
    for compact in (False, True):
        init, step = fractional_step(search, **(base | {"compact_pairs": compact}))
        state, _ = jax.jit(init)(start, nbrs, system, dt)
        nb = nbrs
        for _ in range(5):
            state, nb, stats = jax.jit(step)(state, nb, system, dt)
            assert not bool(stats.overflow)
        runs.append(state)
    assert support_capacity(nbrs.idx.shape[1], setup.cutoff, setup.skin, 2) < nbrs.idx.shape[1]
    a, b = runs

    def within(x):  # the list's pairs within 2h at x
        pairs = pairs_of(nbrs)
        xj = x[jnp.minimum(pairs.j, x.shape[0] - 1)]
        d = system.space.displacement(x[:, None, :], xj)
        return np.asarray(pairs.valid & (jnp.sum(d * d, -1) < setup.cutoff**2))

    assert (within(a.position) != within(start.position)).sum() > 50  # pairs entered and left the support
    # CG stops at its tolerance (1e-6 relative in float64): two runs whose operators differ in round-off may stop
    # an iteration apart, so they agree to the solver's tolerance, not to round-off
    speed = float(jnp.abs(a.velocity).max())
    assert speed > 0
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0, atol=1e-6 * speed)
    np.testing.assert_allclose(np.asarray(b.pressure), np.asarray(a.pressure), rtol=0,
                               atol=1e-6 * float(jnp.abs(a.pressure).max()))


def test_a_list_without_skin_gives_the_same_steps():
    """skin = 0 (scenes.SKIN): the list holds the pairs within the support, rebuilt at every step, in a multiple of 8
    slots, and the step sums over it as it is; both methods' steps agree with the default skin's to the round-off
    of another pair order (the projection: to its CG tolerance). The position level, which needs pairs beyond the
    support at x^{n+1}, refuses it, naming the field."""
    scene = scenes.apply_overrides(dataclasses.replace(scenes.preset("dam_break"), dx=0.1), {"projection": "standard"})
    for method in ("isph", "wcsph"):
        runs = []
        for skin in (None, 0.0):
            setup = scenes.build(dataclasses.replace(scene, skin=skin), dtype=jnp.float64, method=method)
            system, dt = setup.system, jnp.asarray(setup.dt)
            start = perturbed(setup, amplitude=0.15)
            search = setup.neighbor_search()
            nbrs = search.allocate(start.position)
            init, step = driver.make_step(method, search, scene.projection_options if method == "isph" else None)
            state = jax.jit(init)(start, nbrs, system, dt)[0] if method == "isph" else start
            step = jax.jit(step)
            for _ in range(5):
                state, nbrs, stats = step(state, nbrs, system, dt)
                assert not bool(stats.overflow)
            assert search.strained_cells == (skin == 0)  # the cell list sized for a strained lattice (neighbor_search)
            if skin == 0:
                assert setup.skin == 0 and nbrs.idx.shape[1] % 8 == 0
                if method == "isph":
                    pairs = pairs_of(nbrs)
                    assert step_pairs(state.position, pairs, system, search)[0] is pairs
            runs.append(state)
        a, b = runs
        speed = float(jnp.abs(a.velocity).max())
        assert speed > 0
        tol = 1e-6 if method == "isph" else 1e-10
        np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0, atol=tol * speed)
    with pytest.raises(scenes.SceneError, match="skin=0.0"):
        scenes.build(dataclasses.replace(scene, skin=0.0, constraint="position"), method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, 0.0)
    with pytest.raises(ValueError, match="skin 0"):
        fractional_step(search, constraint="position")


def _lattice_count(radius, dim):
    """Neighbours of a lattice site (unit spacing) nearer than ``radius``, itself left out."""
    m = int(radius) + 1
    g = np.stack(np.meshgrid(*[np.arange(-m, m + 1)] * dim, indexing="ij"), -1).reshape(-1, dim)
    d2 = (g**2).sum(-1)
    return int(((d2 < radius**2) & (d2 > 0)).sum())


def test_support_capacity_has_head_room_over_a_lattice():
    """For every h/dx the scenes allow, in 2D and 3D, with the projection's skin (0.6 h) and the list's own head
    room (jax-md: slots = int(occupancy x capacity multiplier)), the support's capacity exceeds a lattice's count
    within 2h by 1.1 times at least. The slot model is checked against an allocated list first."""
    h_factor, dx = 1.3, 0.01
    n = 12
    grid = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) * dx
    space = make_space((0.0, 0.0), (n * dx, n * dx), periodic=(True, True), margin=0.0)
    search = neighbor_search(space, 2 * h_factor * dx, 0.6 * h_factor * dx)
    nbrs = search.allocate(jnp.asarray(grid))
    assert nbrs.idx.shape[1] == int(_lattice_count(2.6 * h_factor, 2) * search.capacity_multiplier)
    lo, hi = scenes.H_FACTOR_RANGE
    for dim in (2, 3):
        for hf in np.linspace(lo, hi, 101):
            slots = int(_lattice_count(2.6 * hf, dim) * search.capacity_multiplier)
            within = _lattice_count(2 * hf, dim)
            capacity = support_capacity(slots, 2 * hf, 0.6 * hf, dim)
            assert capacity >= 1.1 * within, (dim, hf, slots, within, capacity)
            assert capacity % 8 == 0 or capacity == slots


def test_step_reports_an_overflow_of_the_support_pairs(monkeypatch):
    """The step does sum over the selected pairs: with room for one pair a row the selection overflows, and the
    step says so (the driver then reallocates); a box so small that the list holds every other particle
    (jax-md's cap, N - 1 slots) keeps its whole list and runs."""
    import vsph_jax.projection as projection_module

    scene = scenes.apply_overrides(dataclasses.replace(scenes.preset("dam_break"), dx=0.1), {"projection": "standard"})
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    system, dt = setup.system, jnp.asarray(setup.dt)
    search = neighbor_search(system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(setup.state.position)
    monkeypatch.setattr(projection_module, "support_capacity", lambda *args, **kwargs: 1)
    init, step = fractional_step(search, **scene.projection_options)
    state, _ = jax.jit(init)(setup.state, nbrs, system, dt)
    _, after, stats = jax.jit(step)(state, nbrs, system, dt)
    assert bool(stats.overflow) and overflow_reason(after).startswith("neighbour slots")  # the slots' bit is set
    # the driver: the reallocation grows the slots, from which the selection's capacity follows
    # (NeighborSearch.reallocate), so the run goes on
    real, first = support_capacity, int(nbrs.idx.shape[1])
    monkeypatch.setattr(projection_module, "support_capacity",
                        lambda slots, *args, **kwargs: real(slots, *args, **kwargs) if slots > first else 1)
    result = driver.simulate(setup, method="isph", t_end=4 * setup.dt, frame_interval=2 * setup.dt, progress=False)
    assert result.summary["neighbor"]["reallocations"] == 1 and result.summary["neighbor"]["capacity"] > first
    monkeypatch.undo()
    tiny = scenes.apply_overrides(dataclasses.replace(scenes.preset("taylor_green"), dx=0.2), {"projection": "standard"})
    setup = scenes.build(tiny, dtype=jnp.float64, method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    nbrs = search.allocate(setup.state.position)
    assert nbrs.idx.shape[1] >= setup.state.position.shape[0] - 1  # jax-md's cap
    init, step = fractional_step(search, **tiny.projection_options)
    state, _ = jax.jit(init)(setup.state, nbrs, setup.system, jnp.asarray(setup.dt))
    for _ in range(3):
        state, nbrs, stats = jax.jit(step)(state, nbrs, setup.system, jnp.asarray(setup.dt))
        assert not bool(stats.overflow)


def test_standard_form_dam_break_from_rest_at_dx_003():
    """Regression (2026-12-14): at dx = 0.03 the standard form stopped at step 1 on "relative residual 0.71":
    wall columns out of the fluid's reach (zero rows of A) carried a density-feedback right-hand side that no
    pressure can meet. Their rows are left out of the system and of its reported residual."""
    scene = dataclasses.replace(scenes.apply_overrides(scenes.preset("dam_break"), {"projection": "standard"}),
                                dx=0.03)
    setup = scenes.build(scene, method="isph")
    result = driver.simulate(setup, method="isph", t_end=6 * setup.dt, frame_interval=3 * setup.dt)
    assert result.summary["steps"] >= 6
    assert result.summary["diagnostics"]["solver_residual_max"] <= 1e-3


def test_standard_form_keeps_a_tank_at_rest():
    """Regression (2026-12-16): the two-sided density feedback pulled the rows below the free surface
    (deficient support, 0.95-1 rho0, still constrained) to rho0 and set the tank moving at 0.2 m/s by t = 1;
    scenes with a free surface use the compression-only feedback (0.006 m/s measured)."""
    scene = scenes.apply_overrides(scenes.preset("hydrostatic"), {"projection": "standard"})
    assert scene.projection_options["feedback_compression_only"] is True
    for closed in ("taylor_green", "cavity_re100"):
        opts = scenes.apply_overrides(scenes.preset(closed), {"projection": "standard"}).projection_options
        assert "feedback_compression_only" not in opts, closed
    setup = scenes.build(scene, method="isph")
    result = driver.simulate(setup, method="isph", t_end=1.0, frame_interval=0.5)
    assert result.summary["diagnostics"]["max_speed"] < 0.02 * np.sqrt(9.81 * 1.0)
    history = result.history
    assert max(h["max_speed"] for h in history[len(history) // 2:]) < 0.02


def test_standard_form_meets_the_density_feedback_constraint():
    """theta = 0, non-incremental, beta = 1 in a periodic box: D_w G v^{n+1/2} = -beta D_w (rho - rho0)/dt
    + L dP up to a uniform offset (the removed mean), and P^{n-1/2} is only the solver's starting point."""
    setup = scenes.build(dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12), dtype=jnp.float64,
                         method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    state = perturbed(setup, amplitude=0.1)
    nbrs = search.allocate(state.position)
    dt = jnp.asarray(setup.dt)
    opts = dict(setup.scene.projection_options | scenes.PROJECTION_FORMS["standard"])
    assert opts["free_surface_threshold"] == 0.0 and opts["density_feedback"] == 1.0
    _, step = fractional_step(search, solver=ConjugateGradient(tol=1e-11, regularization=0.0), **opts)
    # compiled (run op by op this test took 10-47 s in the suite, as its operations' compiles were or were not warm)
    a, nb, stats = jax.jit(step)(dataclasses.replace(state, pressure_half=jnp.zeros_like(state.pressure)), nbrs,
                                 setup.system, dt)
    # P^{n-1/2} is only CG's starting point: with an exact solve the step does not depend on it
    _, dense = fractional_step(search, solver=DenseSolve(), **opts)
    dense = jax.jit(dense)
    rng = np.random.default_rng(3)
    c, _, _ = dense(dataclasses.replace(state, pressure_half=jnp.zeros_like(state.pressure)), nbrs, setup.system, dt)
    d, _, _ = dense(dataclasses.replace(state, pressure_half=jnp.asarray(1e3 * rng.normal(size=state.pressure.shape))),
                    nbrs, setup.system, dt)
    np.testing.assert_allclose(np.asarray(c.velocity), np.asarray(d.velocity), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.velocity), np.asarray(c.velocity), rtol=0, atol=1e-8)
    assert opts["stabilization"] == 0.05  # Scene.pressure_stabilization's default, fractional_step's too

    @jax.jit
    def parts(x, v, p, nb):
        ps = pressure_system(x, setup.system, pairs_of(nb), dt, 0.0, opts["stabilization"])
        return ps.constrained, ps.rho, ps.weight, ps.weight * ps.density_rate(v), ps.stabilization(p)

    constrained, rho, weight, rate, stabilization = map(np.asarray, parts(state.position, a.velocity,
                                                                          a.pressure_half, nb))
    assert constrained.all()
    err = rho - 1000.0
    assert np.abs(err).max() > 1.0  # the perturbed lattice has density errors to remove
    target = -weight * err / float(dt) + stabilization
    resid = rate - target
    assert np.abs(resid - resid.mean()).max() < 1e-7 * np.abs(target).max()


def test_standard_form_keeps_the_taylor_green_pressure_bounded():
    """theta = 0, dt = 0.004, 20 x 20: the incremental form's alternating pressure grows 7-fold within
    20 steps and keeps growing (see fractional_step); the standard form stays near the physical
    amplitude rho U^2 / 4 = 250 Pa."""
    # a 0.001 dx jitter breaks the lattice symmetry that otherwise hides the mode
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 20, projection="standard", perturbation=0.001)
    setup = scenes.build(scene, method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    dt = jnp.asarray(0.25 * setup.dt, jnp.float32)
    peaks, speeds = {}, {}
    for incremental in (False, True):
        nbrs = search.allocate(setup.state.position, extra_capacity=8)
        init, step = fractional_step(search, **(scene.projection_options | {"incremental": incremental}))
        state, _ = jax.jit(init)(setup.state, nbrs, setup.system, dt)
        step = jax.jit(step)
        peaks[incremental] = 0.0
        for _ in range(20):
            state, nbrs, stats = step(state, nbrs, setup.system, dt)
            peaks[incremental] = max(peaks[incremental], float(jnp.abs(state.pressure).max()))
        decay = np.exp(-8 * np.pi**2 * float(state.time) / 100)
        speeds[incremental] = float(jnp.linalg.norm(state.velocity, axis=-1).max()) / decay
    assert peaks[False] < 1500.0, peaks
    assert peaks[True] > 5 * peaks[False], peaks  # measured 7538 against 1065 Pa
    assert abs(speeds[False] - 1) < 0.05, speeds


def test_position_level_newton_converges():
    """The position level's residual carries the stabilisation, so the CG step with A (L included) is a Newton
    step at x_n and the iterations converge: ten steps of the dam break (dx = a/10, float64, bilateral walls) give
    the same state with 3 and with 8 iterations. Without L in the residual (until 2026-12-17) the iterations
    gained a factor of about 0.85 each and the two states differed (checked: this test then fails)."""
    scene = dataclasses.replace(scenes.preset("dam_break"), dx=0.1)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin)
    dt = jnp.asarray(setup.dt)
    finals = []
    for iterations in (3, 8):
        init, step = fractional_step(search, constraint="position", wall_contact="bilateral",
                                     newton_iterations=iterations)
        nbrs = search.allocate(setup.state.position)
        state, _ = jax.jit(init)(setup.state, nbrs, setup.system, dt)
        state, nbrs, stats = driver.chunk_function(step, 10)(state, nbrs, setup.system, dt)
        assert not bool(jnp.any(stats.overflow)) and not bool(jnp.any(stats.solver_failed))
        finals.append(state)
    moved = float(jnp.max(jnp.abs(finals[0].position - setup.state.position)))
    assert moved > 0.1 * scene.dx  # the column has started to fall
    assert float(jnp.max(jnp.abs(finals[0].position - finals[1].position))) < 1e-6 * scene.dx
    p_scale = float(jnp.max(jnp.abs(finals[1].pressure)))
    assert float(jnp.max(jnp.abs(finals[0].pressure - finals[1].pressure))) < 1e-5 * p_scale


def test_hyperviscosity_is_a_step_of_its_own_after_the_correction():
    """With a Hyperviscosity term (a scene's ``hyperviscosity``) the projection's step moves the particles as the
    same step without it does (the predictor leaves the term out) and then damps the velocity it carries:
    v^{n+1/2} - dt M^{-1} dR_4/dv (v^{n+1/2}) at x_n (projection.py, "Hyperviscosity")."""
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 12, projection="standard", hyperviscosity=0.08)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    assert [type(t).__name__ for t in setup.system.model.dissipation] == ["MorrisViscosity", "Hyperviscosity"]
    hyper_system = setup.system
    plain_system = dataclasses.replace(hyper_system, model=dataclasses.replace(
        hyper_system.model, dissipation=hyper_system.model.dissipation[:1]))
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    state = perturbed(setup, amplitude=0.1)
    nbrs = search.allocate(state.position)
    dt = jnp.asarray(setup.dt)
    _, step = fractional_step(search, solver=ConjugateGradient(tol=1e-11, regularization=0.0),
                              **scene.projection_options)
    step = jax.jit(step)
    a, _, _ = step(state, nbrs, hyper_system, dt)
    b, _, _ = step(state, nbrs, plain_system, dt)
    np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.pressure_half), np.asarray(b.pressure_half), rtol=1e-9, atol=1e-9)

    hyper_only = dataclasses.replace(hyper_system, model=dataclasses.replace(
        hyper_system.model, dissipation=hyper_system.model.dissipation[1:]))

    @jax.jit
    def damped(v):
        ps = pressure_system(state.position, hyper_system, pairs_of(nbrs), dt, 0.0, scene.pressure_stabilization)
        grad_r4 = jax.grad(rayleigh_dissipation, argnums=1)(state.position, v, hyper_only, pairs_of(nbrs), ps.rho)
        return v - dt * grad_r4 / hyper_system.particles.mass[:, None]

    expected = np.asarray(damped(b.velocity))
    change = np.abs(expected - np.asarray(b.velocity)).max()
    assert change > 1e-3 * np.abs(np.asarray(b.velocity)).max()  # the term does something here
    np.testing.assert_allclose(np.asarray(a.velocity), expected, rtol=0, atol=1e-9 * change)


def test_gradient_through_the_hyperviscous_step_equals_finite_differences():
    """Reverse mode through three projection steps with hyperviscosity (its split step is jax.grad of R_4 inside the
    step, so the gradient takes a second derivative of R_4): d loss / d nu_4 and a directional derivative in the
    initial velocity equal central differences (float64, CG at 1e-12)."""
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 10, projection="standard", hyperviscosity=0.08)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    state = perturbed(setup, amplitude=0.1)
    nbrs = search.allocate(state.position, extra_capacity=4)
    dt = jnp.asarray(setup.dt)
    _, step = fractional_step(search, solver=ConjugateGradient(tol=1e-12, regularization=0.0),
                              **scene.projection_options)
    nu4 = setup.system.model.dissipation[-1].coefficient
    direction = jax.random.normal(jax.random.PRNGKey(5), state.velocity.shape)

    @jax.jit
    def loss(scale, eps):
        system = eqx.tree_at(lambda s: s.model.dissipation[-1].coefficient, setup.system, scale * nu4)
        s, nb = dataclasses.replace(state, velocity=state.velocity + eps * direction), nbrs
        for _ in range(3):
            s, nb, _ = step(s, nb, system, dt)
        return jnp.sum(s.velocity**2)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))(1.0, 0.0)
    h = 1e-5
    fd = ((loss(1.0 + h, 0.0) - loss(1.0 - h, 0.0)) / (2 * h), (loss(1.0, h) - loss(1.0, -h)) / (2 * h))
    for g, f in zip(grad, fd):
        assert abs(float(f)) > 0
        assert abs(float(g) - float(f)) < 1e-6 * abs(float(f)), (float(g), float(f))
