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

References:
    Kulasegaram & Bonet, eqs. (5)-(11); Marsden & West, Discrete mechanics and
    variational integrators (2001).
"""
from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .diagnostics import StepStats, step_stats
from .lagrangian import System, density, kinetic_energy, lagrangian, pressure, rayleigh_dissipation
from .neighbors import NeighborList, NeighborSearch, did_overflow, pairs_of
from .particles import State

__all__ = ["central_difference"]


def central_difference(neighbor: NeighborSearch):
    """Build the explicit variational step.

    Args:
        neighbor: the neighbour-list factory (static structure).

    Returns:
        ``(init_fn, step_fn)``. ``init_fn(position, velocity)`` makes a :class:`State`;
        ``step_fn(state, nbrs, system, dt) -> (state, nbrs, stats)`` advances one step.
        ``system`` and ``dt`` are arguments (not closed over) so that they can be
        differentiated and changed without recompiling.
    """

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
            x, v = shifting(x, v, density(x, system, pairs), system, pairs)
            nbrs = neighbor.update(x, nbrs)
            pairs = pairs_of(nbrs)
            overflow = overflow | did_overflow(nbrs)

        (lag, rho), dl_dx = jax.value_and_grad(lagrangian, argnums=0, has_aux=True)(x, v, system, pairs)
        force = dl_dx
        if system.model.dissipation:
            force = force - jax.grad(rayleigh_dissipation, argnums=1)(x, v, system, pairs, rho)

        fluid = particles.fluid[:, None]
        inv_m = 1.0 / particles.mass[:, None]
        v_new = jnp.where(fluid, v + dt * force * inv_m, v)
        x_new = system.space.shift(x, dt * jnp.where(fluid, v_new, 0.0))  # walls stay put (a lid is a belt)

        potential = kinetic_energy(v, particles) - lag
        energy = kinetic_energy(0.5 * (v + v_new), particles) + potential
        p = pressure(rho, system)
        new_state = State(position=x_new, velocity=v_new, pressure=p,
                          time=state.time + dt, step=state.step + 1, pressure_half=state.pressure_half)
        stats = step_stats(new_state, rho, system, energy=energy, overflow=overflow)
        return new_state, nbrs, stats

    return init_fn, step_fn
