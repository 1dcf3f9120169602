"""Differentiable rollouts (issue 4): gradients against central finite differences for both
methods, checkpointed against plain, forward against reverse mode, the implicit CG gradient
against a dense solve, ensembles (vmap) and their sharding over two host devices, and the
viscosity-identification example in its small mode.

All in float64 on a small tank (a 0.2 x 0.4 water column at the left of a 0.6 m tank, dx = 0.04:
50 fluid and 156 wall particles, gravity, laminar and artificial viscosity), 20 steps."""
import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import inverse, rollout, scenes
from vsph_jax.driver import make_step
from vsph_jax.neighbors import neighbor_search
from vsph_jax.projection import ConjugateGradient, DenseSolve

ROOT = Path(__file__).resolve().parents[1]
N_STEPS = 20
EVERY = 5
# issue 4's bound for both methods. The projection's central differences carry the forward CG's stopping noise over
# the FD step: at CG tol 1e-10 the initial positions' error was 1.9e-4 / 3.2e-5 / 4.4e-6 at steps of 1e-7 / 1e-6 /
# 1e-5 of the scale (proportional to 1/step: noise; 2.1e-5 at 1e-4: truncation), and another round-off of the walls'
# densities moved it between 2.2e-6 and 3.2e-5 (2026-12-22; the "2.5e-5, not explained" of an earlier note). At tol
# 1e-12 it is 1.3e-6 / 7.3e-8 at 1e-7 / 1e-6: the projection's problem solves at 1e-12 (CG_TOL)
FD_REL = {"wcsph": 1e-5, "isph": 1e-5}
CG_TOL = 1e-12


def tank_scene():
    return dataclasses.replace(scenes.preset("dam_break"), lower=(0.0, 0.0), upper=(0.6, 0.5), dx=0.04,
                               fluid_blocks=(((0.0, 0.0), (0.2, 0.4)),), headroom=0.3, viscosity=1e-3,
                               no_slip=True, reference_speed=2.8)


def observe(state, system):
    """Fluid centroid, a soft front and the fluid kinetic energy: smooth observables."""
    fluid = system.particles.fluid
    m = jnp.where(fluid, system.particles.mass, 0.0)
    centroid = jnp.sum(m[:, None] * state.position, axis=0) / jnp.sum(m)
    front = inverse.soft_front(state.position, fluid, sharpness=25.0)
    ke = 0.5 * jnp.sum(m * jnp.sum(state.velocity**2, axis=-1))
    return jnp.concatenate([centroid, front[None], ke[None]])


def loss_of(traj):
    weights = jnp.asarray([1.0, 1.0, 1.0, 10.0], traj.observations.dtype)
    return jnp.sum(weights[None, :] * traj.observations**2)


# parameter name -> (lens, FD step relative to the value's scale)
def parameters(method, state, system):
    bottom = system.particles.wall & (state.position[:, -1] < 0.0)  # the tank floor slides
    params = {
        "viscosity": inverse.Viscosity(),
        "artificial_viscosity": inverse.ArtificialViscosity(),
        "gravity": inverse.Gravity(),
        "rest_density": inverse.RestDensity(),
        "h": inverse.SmoothingLength(),
        "position": inverse.InitialPosition(),
        "velocity": inverse.InitialVelocity(),
        "wall_velocity": inverse.WallVelocity(mask=jnp.asarray(bottom)),
    }
    if method == "wcsph":
        params["bulk_modulus"] = inverse.BulkModulus()
    return params


class Problem:
    """One method's rollout, list, loss and compiled gradient (shared by the tests)."""

    def __init__(self, method, gradient=rollout.Plain(), solver=None):
        self.method = method
        self.setup = scenes.build(tank_scene(), dtype=jnp.float64, method=method)
        self.system = self.setup.system
        # a start off rest: at rest every pair sits on the kink of the artificial viscosity's
        # min(v_ab . x_ab, 0), where a derivative is only a convention (see rollout.py)
        rng = np.random.default_rng(11)
        fluid = np.asarray(self.system.particles.fluid)[:, None]
        kick = np.where(fluid, 0.05 * rng.normal(size=self.setup.state.velocity.shape), 0.0)
        self.state = dataclasses.replace(self.setup.state, velocity=self.setup.state.velocity + kick)
        self.search = neighbor_search(self.system.space, self.setup.cutoff, self.setup.skin, format="dense")
        options = None if method == "wcsph" else {"solver": solver or ConjugateGradient(tol=CG_TOL)}
        init_fn, step_fn = make_step(method, self.search, options)
        self.step_fn, self.init_fn = step_fn, init_fn
        self.dt = jnp.asarray(self.setup.dt)
        self.params = parameters(method, self.state, self.system)
        self.values = {k: p.get(self.state, self.system) for k, p in self.params.items()}
        self.rollout_fn = rollout.rollout(step_fn, N_STEPS, observe=observe, every=EVERY, gradient=gradient,
                                          init_fn=init_fn)
        self.nbrs = rollout.allocate_for(self.rollout_fn, self.state, self.system, self.dt, self.search,
                                         check_solver=False)
        self.rollout_jit = jax.jit(self.rollout_fn)  # the program allocate_for's run compiled (jit shares its cache)
        self.grad = jax.jit(jax.grad(self.loss_fn))

    def loss_fn(self, values):
        state, system = inverse.apply(self.params, values, self.state, self.system)
        return loss_of(self.rollout_fn(state, self.nbrs, system, self.dt))

    def loss(self, values):
        """loss_fn's value through the rollout that allocate_for compiled (one compile fewer than
        jax.jit(loss_fn)); the parameters are applied outside it."""
        state, system = inverse.apply(self.params, values, self.state, self.system)
        return loss_of(self.rollout_jit(state, self.nbrs, system, self.dt))


@pytest.fixture(scope="session")
def problems():
    return {}


def get_problem(problems, method):
    if method not in problems:
        problems[method] = Problem(method)
    return problems[method]


def _directions(values, seed=0):
    rng = np.random.default_rng(seed)
    return {k: jnp.asarray(rng.normal(size=np.shape(v)), jnp.float64) for k, v in values.items()}


def _fd(loss, values, key, direction, eps):
    plus = dict(values, **{key: values[key] + eps * direction})
    minus = dict(values, **{key: values[key] - eps * direction})
    return (float(loss(plus)) - float(loss(minus))) / (2 * eps)


# FD step per parameter: EPS[method][key] * SCALE[key] along a random unit-normal direction. The
# steps were chosen by a convergence study (README.md): the explicit scheme's tension cut-off (P = 0
# for J > 1) and the artificial viscosity's min(v.x, 0) are C1, so a large step that moves particles
# across them has an O(eps) error, and the small steps are limited by round-off (and, for the
# projection, by the CG tolerance, CG_TOL).
SCALE = {"viscosity": 1e-3, "artificial_viscosity": 0.1, "gravity": 10.0, "rest_density": 1000.0, "h": 0.05,
         "position": 0.04, "velocity": 1.0, "wall_velocity": 1.0, "bulk_modulus": 1e5}
EPS = {"wcsph": {"viscosity": 1e-4, "artificial_viscosity": 1e-4, "gravity": 1e-4, "rest_density": 1e-6, "h": 1e-5,
                 "position": 1e-6, "velocity": 1e-6, "wall_velocity": 1e-5, "bulk_modulus": 1e-4},
       "isph": {"viscosity": 1e-3, "artificial_viscosity": 1e-3, "gravity": 1e-4, "h": 1e-5, "position": 1e-6,
                "velocity": 1e-6, "wall_velocity": 1e-5}}


@pytest.mark.parametrize("method", ["wcsph", "isph"])
def test_gradient_equals_finite_differences(problems, method):
    """d loss / d parameter along a random direction: autodiff vs central differences (float64),
    relative error < 1e-5 for every parameter of issue 4 (eight for the projection, nine for the
    explicit scheme, which has a bulk modulus).

    The incompressible projection does not depend on rho0 (J = rho0/rho enters only through
    derivatives of m/rho and the free-surface test): its gradient must vanish to round-off."""
    prob = get_problem(problems, method)
    grad = prob.grad(prob.values)
    directions = _directions(prob.values)
    errors = {}
    for key, eps in EPS[method].items():
        g = float(jnp.sum(grad[key] * directions[key]))
        fd = _fd(prob.loss, prob.values, key, directions[key], eps * SCALE[key])
        assert np.isfinite(g) and abs(fd) > 0, (key, g, fd)
        errors[key] = abs(g - fd) / abs(fd)
    print(method, {k: f"{e:.1e}" for k, e in errors.items()})
    for key, err in errors.items():
        assert err < FD_REL[method], (key, err, errors)
    if method == "isph":
        loss = float(prob.loss(prob.values))
        assert abs(float(grad["rest_density"])) * SCALE["rest_density"] < 1e-10 * loss


def test_checkpointed_equals_plain(problems):
    prob = get_problem(problems, "wcsph")
    for strategy in (rollout.Checkpointed(block=10), rollout.Checkpointed.sqrt()):
        ck = rollout.rollout(prob.step_fn, N_STEPS, observe=observe, every=EVERY, gradient=strategy)

        def loss(values):
            state, system = inverse.apply(prob.params, values, prob.state, prob.system)
            return loss_of(ck(state, prob.nbrs, system, prob.dt))

        g_ck = jax.jit(jax.grad(loss))(prob.values)
        g_plain = prob.grad(prob.values)
        for key in prob.params:
            np.testing.assert_allclose(g_ck[key], g_plain[key], rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(g_plain[key]))) + 1e-300)
        if strategy.block == 10:
            break  # the sqrt schedule for 20 steps / every 5 is block 5: checked on isph below


def test_checkpointed_saved_forces(problems):
    """``Checkpointed(save_forces=True)`` with the explicit step's symmetric adjoint gives the gradient of
    the plain rollout (to the symmetric adjoint's agreement with the default one, test below), with
    less work than the same blocks recomputing their forces: XLA's flop count of the two gradients as
    lowered (before XLA's own optimisations), where the kept forces and densities replace the recomputed
    force pass (with the policy unapplied the counts would be equal; measured 0.82 of the other's)."""
    prob = get_problem(problems, "wcsph")
    _, sym_step = make_step("wcsph", prob.search, adjoint="symmetric")
    lowered = {}
    for save in (True, False):
        ck = rollout.rollout(sym_step, N_STEPS, observe=observe, every=EVERY,
                             gradient=rollout.Checkpointed(block=10, save_forces=save))

        def loss(values, ck=ck):
            state, system = inverse.apply(prob.params, values, prob.state, prob.system)
            return loss_of(ck(state, prob.nbrs, system, prob.dt))

        lowered[save] = jax.jit(jax.grad(loss)).lower(prob.values)
    grad, reference = lowered[True].compile()(prob.values), prob.grad(prob.values)
    for key in prob.params:
        scale = float(jnp.max(jnp.abs(reference[key])))
        assert scale > 0, key
        np.testing.assert_allclose(grad[key], reference[key], rtol=1e-9, atol=1e-10 * scale, err_msg=key)
    flops = {}
    for save, c in lowered.items():
        cost = c.cost_analysis()
        flops[save] = float((cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"])
    print("gradient flops, forces saved / recomputed:", flops[True], flops[False])
    assert flops[True] < 0.95 * flops[False], flops


def observe_pressure(state, system):
    """:func:`observe` and the mean fluid pressure (a loss that reads the densities)."""
    fluid = system.particles.fluid
    mean_p = jnp.sum(jnp.where(fluid, state.pressure, 0.0)) / jnp.sum(fluid)
    return jnp.concatenate([observe(state, system), 1e-3 * mean_p[None]])


def loss_of_pressure(traj):
    return jnp.sum(traj.observations**2)


def test_symmetric_adjoint_equals_autodiff(problems):
    """The explicit step's reverse-over-forward adjoint (explicit.py, adjoint="symmetric") gives the
    gradient of the default reverse-over-reverse one for all nine parameters, for a loss of positions
    and velocities (the density cotangent is zero and skipped) and one that reads the pressure, and
    the same forward values; forward mode through it raises."""
    prob = get_problem(problems, "wcsph")
    _, sym_step = make_step("wcsph", prob.search, adjoint="symmetric")
    for obs, loss_fn in ((observe, loss_of), (observe_pressure, loss_of_pressure)):
        grads, values = [], []
        for step_fn in (prob.step_fn, sym_step):
            if step_fn is prob.step_fn and obs is observe:  # the shared problem's loss and gradient, compiled
                values.append(float(prob.loss(prob.values)))
                grads.append(prob.grad(prob.values))
                continue
            roll = rollout.rollout(step_fn, N_STEPS, observe=obs, every=EVERY)

            def loss(values, roll=roll):
                state, system = inverse.apply(prob.params, values, prob.state, prob.system)
                return loss_fn(roll(state, prob.nbrs, system, prob.dt))

            value, grad = jax.jit(jax.value_and_grad(loss))(prob.values)
            values.append(float(value))
            grads.append(grad)
        assert values[0] == pytest.approx(values[1], rel=1e-13)
        for key in prob.params:
            scale = float(jnp.max(jnp.abs(grads[0][key])))
            assert scale > 0, key
            np.testing.assert_allclose(grads[1][key], grads[0][key], rtol=1e-9, atol=1e-10 * scale, err_msg=key)
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda v: loss(v), (prob.values,), (prob.values,))
    with pytest.raises(ValueError, match="adjoint='reverse'"):
        make_step("wcsph", prob.search, adjoint="reverse")
    with pytest.raises(ValueError, match="adjoint='symmetric'.*wcsph"):
        make_step("isph", prob.search, adjoint="symmetric")


@pytest.mark.parametrize("save_solves", [
    # the policy that recomputes the forward CG solves in the backward pass: 50-58 s here (2026-12-22), mostly its
    # compile; the suite keeps the same sqrt(n) schedule with save_solves (the projection's recommended policy)
    pytest.param(False, marks=pytest.mark.slow),
    True])
def test_checkpointed_equals_plain_isph(problems, save_solves):
    """Checkpointed gradients of a projection rollout equal the plain ones, also with the policy that
    keeps the forward CG solutions (save_solves: the backward pass then runs no forward CG)."""
    prob = get_problem(problems, "isph")
    ck = rollout.rollout(prob.step_fn, N_STEPS, observe=observe, every=EVERY,
                         gradient=rollout.Checkpointed.sqrt(save_solves=save_solves), init_fn=prob.init_fn)
    keys = ("viscosity", "gravity", "position")

    def loss(values, fn):
        state, system = inverse.apply({k: prob.params[k] for k in keys}, values, prob.state, prob.system)
        return loss_of(fn(state, prob.nbrs, system, prob.dt))

    sub = {k: prob.values[k] for k in keys}
    g_ck = jax.jit(jax.grad(lambda v: loss(v, ck)))(sub)
    g_plain = prob.grad(prob.values)
    # not 1e-10: CG stops at a data-dependent iteration, and the recomputed forward pass of a
    # checkpointed block is compiled differently, so the solves differ at the CG tolerance (CG_TOL);
    # measured: 2e-9 relative at most. (The explicit scheme agrees to 1e-10, test above.)
    for key in keys:
        scale = float(jnp.max(jnp.abs(g_plain[key])))
        np.testing.assert_allclose(g_ck[key], g_plain[key], rtol=0, atol=1e-8 * scale)


def test_jvp_equals_vjp(problems):
    prob = get_problem(problems, "wcsph")
    direction = _directions(prob.values, seed=3)
    _, forward = jax.jit(lambda v, t: jax.jvp(prob.loss_fn, (v,), (t,)))(prob.values, direction)
    grad = prob.grad(prob.values)
    reverse = sum(jnp.sum(grad[k] * direction[k]) for k in prob.params)
    np.testing.assert_allclose(float(forward), float(reverse), rtol=1e-10)


def _one_step_grad(solver, tank, loss_scale=1.0):
    setup, search, nbrs = tank
    _, step_fn = make_step("isph", search, {"solver": solver})
    rng = np.random.default_rng(5)
    w = jnp.asarray(rng.normal(size=setup.state.velocity.shape))
    fluid = np.asarray(setup.system.particles.fluid)[:, None]
    start = dataclasses.replace(setup.state, velocity=setup.state.velocity + jnp.asarray(
        np.where(fluid, 0.05 * rng.normal(size=fluid.shape[:1] + (2,)), 0.0)))

    def loss(values):
        state, system = inverse.apply({"viscosity": inverse.Viscosity(), "gravity": inverse.Gravity(),
                                       "position": inverse.InitialPosition()}, values, start, setup.system)
        new, _, stats = step_fn(state, nbrs, system, jnp.asarray(setup.dt))
        return loss_scale * (jnp.sum(w * new.velocity) + 1e-4 * jnp.sum(new.pressure_half)), stats.solver_residual

    values = {"viscosity": setup.system.model.dissipation[0].viscosity, "gravity": setup.system.model.gravity,
              "position": setup.state.position}
    return jax.jit(jax.grad(loss, has_aux=True))(values)


@pytest.fixture(scope="module")
def tank():
    setup = scenes.build(tank_scene(), dtype=jnp.float64, method="isph")
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="dense")
    return setup, search, search.allocate(setup.state.position)


def _rel(a, b):
    return max(float(jnp.max(jnp.abs(a[k] - b[k])) / jnp.max(jnp.abs(b[k]))) for k in b)


def test_cg_gradient_equals_dense_gradient(tank):
    """The implicit gradient through lax.custom_linear_solve (CG) equals the gradient through a
    dense LU solve of the same projection step; when CG stops short (maxiter) the forward residual
    says so and the gradient is off by about that residual, not silent garbage. The loss reads the
    wall pressure too: a wall unknown with no fluid in reach is a zero row of A, and before
    ConjugateGradient masked it, its adjoint solve broke down into NaN."""
    g_dense, _ = _one_step_grad(DenseSolve(), tank)
    g_cg, res = _one_step_grad(ConjugateGradient(tol=1e-10), tank)
    assert float(res) < 1e-9
    err = _rel(g_cg, g_dense)
    assert err < 1e-7, err
    g_short, res_short = _one_step_grad(ConjugateGradient(tol=1e-10, maxiter=5), tank)
    err_short = _rel(g_short, g_dense)
    print(f"CG tol 1e-10: grad rel err {err:.1e}; CG stopped at 5 iterations: residual {float(res_short):.1e}, "
          f"grad rel err {err_short:.1e}")
    assert float(res_short) > 1e-4  # it did stop short, and the step reports it
    assert err_short > 10 * err and np.isfinite(err_short)


def test_cg_gradient_does_not_depend_on_the_loss_scale(tank):
    """The adjoint CG solve is relative to its own right-hand side (ConjugateGradient's stopping rules): the
    gradient of a loss scaled by 1e-9 is 1e-9 times the gradient, at the default float64 tolerance (1e-6).
    Before, the adjoint took the forward solve's absolute floor (tol times the forward scale) and stopped at
    zero whenever the scaled loss's adjoint rhs fell below it."""
    solver = ConjugateGradient(tol=1e-6)
    g, _ = _one_step_grad(solver, tank)
    g_small, _ = _one_step_grad(solver, tank, loss_scale=1e-9)
    err = _rel({k: v * 1e9 for k, v in g_small.items()}, g)
    assert err < 1e-9, err


def test_ensemble_sharded_over_two_host_devices_equals_loop(problems):
    """The ensemble (vmap of a rollout's loss and gradient over a batch of viscosities), its batch sharded over the
    two host devices of the test process (tests/conftest.py sets XLA_FLAGS=--xla_force_host_platform_device_count=2):
    the result is sharded the same way, and each member's loss and gradient equal those of the shared problem's
    compiled loss and gradient, one member at a time."""
    prob = get_problem(problems, "wcsph")
    assert len(jax.devices()) >= 2, ("the test process needs two host devices (XLA_FLAGS="
                                     "--xla_force_host_platform_device_count=2, as tests/conftest.py sets)", jax.devices())
    devices = jax.devices()[:2]
    nus = jnp.asarray([5e-4, 1e-3, 2e-3, 4e-3])

    def loss(nu):
        return prob.loss_fn(dict(prob.values, viscosity=nu))

    sharded = rollout.shard(nus, devices=devices)
    assert len(sharded.sharding.device_set) == 2
    value, grad = jax.jit(rollout.ensemble(jax.value_and_grad(loss)))(sharded)
    assert value.sharding.device_set == set(devices), value.sharding
    for k, nu in enumerate(nus):
        member = dict(prob.values, viscosity=nu)
        np.testing.assert_allclose(value[k], float(prob.loss(member)), rtol=1e-12)
        np.testing.assert_allclose(grad[k], float(prob.grad(member)["viscosity"]), rtol=1e-10)


def test_rollout_argument_errors(problems):
    prob = get_problem(problems, "wcsph")
    with pytest.raises(ValueError, match="every=3 must divide n_steps=20"):
        rollout.rollout(prob.step_fn, 20, every=3)
    with pytest.raises(ValueError, match="n_steps"):
        rollout.rollout(prob.step_fn, 0)
    with pytest.raises(ValueError, match="block=7"):
        rollout.rollout(prob.step_fn, 20, every=5, gradient=rollout.Checkpointed(block=7))
    with pytest.raises(ValueError, match="block"):
        rollout.Checkpointed(block=0)
    with pytest.raises(ValueError, match="save_forces=1"):
        rollout.Checkpointed(save_forces=1)
    with pytest.raises(ValueError, match="BulkModulus"):
        inverse.BulkModulus().get(None, get_problem(problems, "isph").system)
    with pytest.raises(ValueError, match="batch size 3"):
        rollout.shard(jnp.zeros((3, 2)), devices=[jax.devices()[0]] * 2)


def test_overflow_is_reallocated_and_reported(problems):
    """A deliberately small list overflows inside the scan (a value); run() reallocates and the
    result equals that of a large list; check() raises on an overflowed trajectory."""
    prob = get_problem(problems, "wcsph")
    fn = rollout.rollout(prob.step_fn, N_STEPS, observe=observe, every=EVERY)
    tight = neighbor_search(prob.system.space, prob.setup.cutoff, prob.setup.skin, format="dense",
                            capacity_multiplier=1.0)
    small = tight.allocate(1.3 * prob.state.position)  # a stretched lattice: fewer neighbours
    traj_small = jax.jit(fn)(prob.state, small, prob.system, prob.dt)
    assert bool(traj_small.overflow)
    with pytest.raises(rollout.RolloutError, match="overflowed at step"):
        rollout.check(traj_small)
    traj, nbrs = rollout.run(fn, prob.state, prob.system, prob.dt, prob.search, nbrs=small)
    assert not bool(traj.overflow) and nbrs.idx.shape[1] > small.idx.shape[1]
    ref = jax.jit(fn)(prob.state, prob.nbrs, prob.system, prob.dt)
    np.testing.assert_allclose(traj.observations, ref.observations, rtol=1e-12)


@pytest.mark.parametrize("name", ["rollout_gradient_map", "identify_viscosity",
                                  pytest.param("control", marks=pytest.mark.slow)])  # control: 117 s here
def test_notebook_runs_small(name):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "notebooks" / f"{name}.ipynb", as_version=4)
    os.environ["VSPH_NOTEBOOK_SMALL"] = "1"
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT / "notebooks")}})
    client.execute()
