r"""The explicit variational integrator: central differences, eq. (10).

With a finite bulk modulus this is the weakly compressible scheme (WCSPH) that the
projection method is measured against.

Derivation. Take the discrete Lagrangian of eq. (6) in velocity form,
:math:`L_d(\mathbf{x}_n, \mathbf{x}_{n+1}) = \Delta t\,L(\mathbf{x}_n, \mathbf{v}^{n+1/2})`,
:math:`\mathbf{v}^{n+1/2} = (\mathbf{x}_{n+1} - \mathbf{x}_n)/\Delta t`,
:math:`L(\mathbf{x}, \mathbf{v}) = K(\mathbf{v}) - \Pi(\mathbf{x})`. The discrete
Euler-Lagrange equation (9), :math:`D_2 L_d(n-1, n) + D_1 L_d(n, n+1) = 0`, reads

.. math::
    \partial_{\mathbf{v}} L(\mathbf{x}_{n-1}, \mathbf{v}^{n-1/2})
    + \Delta t\,\partial_{\mathbf{x}} L(\mathbf{x}_n, \mathbf{v}^{n+1/2})
    - \partial_{\mathbf{v}} L(\mathbf{x}_n, \mathbf{v}^{n+1/2}) = 0 .

Because K has a constant mass matrix, :math:`\partial_v L = M\mathbf{v}` does not
depend on x, and the equation is affine in :math:`\mathbf{v}^{n+1/2}` with slope
:math:`-M`. One Newton step from :math:`\mathbf{v}^{n+1/2} = \mathbf{v}^{n-1/2}`
solves it exactly; the two :math:`\partial_v L` terms cancel at that point, leaving

.. math::
    \mathbf{v}^{n+1/2} = \mathbf{v}^{n-1/2}
    + \Delta t\,M^{-1}\Big[\partial_{\mathbf{x}} L(\mathbf{x}_n, \cdot)
    - \partial_{\mathbf{v}} R(\mathbf{x}_n, \mathbf{v}^{n-1/2})\Big],
    \qquad \mathbf{x}_{n+1} = \mathbf{x}_n + \Delta t\,\mathbf{v}^{n+1/2},

which is eq. (10) with :math:`F - T = \partial_x L` evaluated by ``jax.grad``, plus the
dissipative force of the Rayleigh function R (Lagrange-d'Alembert, explicit in
:math:`\mathbf{v}^{n-1/2}`). ``tests/test_explicit.py`` checks that a step makes the
full residual of eq. (9), built by ``jax.grad`` of :func:`discrete_lagrangian`, vanish.

Energy. The integrator is symplectic for R = 0; its energy
:math:`E_n = K(\bar{\mathbf{v}}_n) + \Pi(\mathbf{x}_n)` with
:math:`\bar{\mathbf{v}}_n = (\mathbf{v}^{n-1/2} + \mathbf{v}^{n+1/2})/2` oscillates with a
bounded amplitude, O(dt^2), and does not drift.

Shifting. With ``system.model.shifting`` set (:mod:`vsph_jax.shifting`), each step first moves
the particles by the Fickian shift and corrects their velocities, then takes the variational step
from there; the step is then no longer exactly symplectic (off by default).

Reverse mode (``adjoint``). The force is a gradient, :math:`F = \partial_x L - \partial_v R`, so
the reverse pass of a rollout needs the vector-Jacobian product of a gradient, a second derivative.
``adjoint="autodiff"`` (default) lets JAX transpose the force computation (reverse over reverse): it
stores every intermediate of the force pass of every step (about 5.6 MiB a step for 400 particles in
float64) or recomputes them under a checkpoint. ``adjoint="symmetric"`` uses the symmetry of second
derivatives instead: for a cotangent w of the force and :math:`\theta` = (x, v, every float of the
system),

.. math::
    w^T \frac{\partial F}{\partial \theta}
    = \nabla_\theta\,\big(w\cdot F(\theta)\big)
    = \nabla_\theta\Big(D_x L(x, v)[w] - D_v R(x, v, \rho(x))[w]\Big),

the gradient (reverse mode) of two directional derivatives (``jax.jvp``: L along w in x, R along w in v
with the densities of x; w . F is the rate of the Lagrangian along a virtual displacement w, and of
the dissipation along a virtual velocity w). Reverse over forward, evaluated from the step's inputs
alone: no intermediate of the force pass is stored, so a plain rollout gradient keeps only the states
and pair lists (about 0.13 MiB a step for 400 particles) and never recomputes a forward block. Both
directional derivatives start from the same positions, and they share one pair geometry and one density
(:func:`~vsph_jax.lagrangian.lagrangian_and_geometry` hands them to
:func:`~vsph_jax.lagrangian.dissipation_of_geometry`), so reverse mode transposes each once; the forward force
shares them the same way. (Until 2026-12-22 the dissipation built its own geometry and density: XLA merges
such duplicates in a forward pass, but reverse mode transposes each copy, 11 scatters against 6 in the
adjoint; measured at 400 particles, float64, one process: the adjoint of one force 1.29-1.36 against
1.92-1.95 ms, the default adjoint's 1.27-1.42 against 2.02-2.08 ms, the forward unchanged.) (Until 2026-12-16 this was forward over reverse, ``jax.jvp`` in e of
``jax.grad`` of :math:`L(x + e w, v) - R(x, v + e w, \rho(x))`: the same numbers to 1e-14, but the
geometry at :math:`x + e w` and at x were two computations; measured 3.49 against 2.90 rollouts for
a gradient, 20 x 20, 100 steps, one core.) The densities, also returned
(for the pressure and the energy), add :math:`\bar\rho^T \partial\rho/\partial\theta`, skipped at run
time when that cotangent is zero. The value is the same derivative (``tests/test_rollout.py``: equal to
the default to round-off for every parameter); the costs are in README.md (``bench_gradient.py``).
It is a ``custom_vjp``, so it serves reverse mode only: ``jax.jvp`` through a step built with it raises
JAX's "can't apply forward-mode autodiff (jvp) to a custom_vjp function"; use the default for
forward mode.

References:
    Kulasegaram & Bonet, eqs. (5)-(11); Marsden & West, Discrete mechanics and
    variational integrators (2001).
"""
from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from .diagnostics import step_stats
from .lagrangian import (System, density, dissipation_of_geometry, kinetic_energy, lagrangian_and_geometry,
                         potential_of_density, pressure)
from .neighbors import NeighborList, NeighborSearch, did_overflow, pairs_of
from .particles import State

__all__ = ["central_difference", "ADJOINTS"]


def _force_value(x, v, system: System, pairs):
    """F(x, v) = dL/dx - dR/dv at densities rho(x) (autodiff, one pair geometry for both); returns (F, rho)."""
    force, (geom, rho) = jax.grad(lagrangian_and_geometry, argnums=0, has_aux=True)(x, v, system, pairs)
    if system.model.dissipation:
        force = force - jax.grad(dissipation_of_geometry, argnums=1)(geom, v, system, rho)
    return force, rho


@eqx.filter_custom_vjp
def _symmetric_force(args, pairs):
    return _force_value(*args, pairs)


@_symmetric_force.def_fwd
def _symmetric_force_fwd(perturbed, args, pairs):
    return _force_value(*args, pairs), None  # no residuals: the backward pass starts from the inputs


@_symmetric_force.def_bwd
def _symmetric_force_bwd(residuals, cotangents, perturbed, args, pairs):
    w, w_rho = cotangents
    diff, static = eqx.partition(args, eqx.is_inexact_array)

    def w_dot_force(diff):
        # w . F(theta) = D_x L(x, v)[w] - D_v R(x, v, rho(x))[w]; its gradient in theta is w^T dF/dtheta
        x, v, system = eqx.combine(diff, static)
        _, rate, (geom, rho) = jax.jvp(lambda y: lagrangian_and_geometry(y, v, system, pairs), (x,), (w,),
                                       has_aux=True)
        if system.model.dissipation:  # at the same geometry and densities: reverse mode transposes them once
            rate = rate - jax.jvp(lambda u: dissipation_of_geometry(geom, u, system, rho), (v,), (w,))[1]
        return rate

    zeros = jax.tree_util.tree_map(jnp.zeros_like, diff)
    grad = zeros
    if w is not None:  # None: a symbolic zero (equinox), the output was not differentiated
        grad = jax.grad(w_dot_force)(diff)
    if w_rho is None:
        return grad

    def density_vjp(diff):
        def rho_of(d):
            x, _, system = eqx.combine(d, static)
            return density(x, system, pairs)

        return jax.vjp(rho_of, diff)[1](w_rho)[0]

    # a zero density cotangent (no loss reads the pressure or the density) skips that pass at run time
    grad_rho = jax.lax.cond(jnp.any(w_rho != 0), density_vjp, lambda d: zeros, diff)
    return jax.tree_util.tree_map(jnp.add, grad, grad_rho)


ADJOINTS = ("autodiff", "symmetric")


def central_difference(neighbor: NeighborSearch, adjoint: str = "autodiff"):
    """Build the explicit variational step.

    Args:
        neighbor: the neighbour-list factory (static structure).
        adjoint: ``"autodiff"`` or ``"symmetric"``: how reverse mode differentiates the force (see
            the module docstring); the forward step is the same.

    Returns:
        ``(init_fn, step_fn)``. ``init_fn(position, velocity)`` makes a :class:`State`;
        ``step_fn(state, nbrs, system, dt) -> (state, nbrs, stats)`` advances one step.
        ``system`` and ``dt`` are arguments (not closed over) so that they can be
        differentiated and changed without recompiling.
    """

    if adjoint not in ADJOINTS:
        raise ValueError(f"central_difference: adjoint={adjoint!r} is not known; allowed: {ADJOINTS}")

    def init_fn(position, velocity, time=0.0) -> State:
        return State.create(position, velocity, time)

    def step_fn(state: State, nbrs: NeighborList, system: System, dt):
        particles = system.particles
        nbrs = neighbor.update(state.position, nbrs)
        pairs = pairs_of(nbrs)
        x, v = state.position, state.velocity
        overflow = did_overflow(nbrs)
        shifting = system.model.shifting
        if shifting is not None:  # opt-in, non-variational: see vsph_jax.shifting
            x, v = shifting(x, v, density(x, system, pairs), system, pairs, dt)
            nbrs = neighbor.update(x, nbrs)
            pairs = pairs_of(nbrs)
            overflow = overflow | did_overflow(nbrs)

        force, rho = (_symmetric_force((x, v, system), pairs) if adjoint == "symmetric"
                      else _force_value(x, v, system, pairs))
        # named for rollout.Checkpointed(save_forces=True), which keeps them instead of recomputing them
        force, rho = checkpoint_name(force, "force"), checkpoint_name(rho, "density")

        fluid = particles.fluid[:, None]
        inv_m = 1.0 / particles.mass[:, None]
        v_new = jnp.where(fluid, v + dt * force * inv_m, v)
        x_new = system.space.shift(x, dt * jnp.where(fluid, v_new, 0.0))  # walls stay put (a lid is a belt)

        potential = potential_of_density(x, rho, system)
        energy = kinetic_energy(0.5 * (v + v_new), particles) + potential
        p = pressure(rho, system)
        new_state = State(position=x_new, velocity=v_new, pressure=p,
                          time=state.time + dt, step=state.step + 1, pressure_half=state.pressure_half)
        stats = step_stats(new_state, rho, system, energy=energy, overflow=overflow)
        return new_state, nbrs, stats

    return init_fn, step_fn
