r"""Fickian particle shifting with a velocity-independent coefficient (opt-in, explicit scheme only).

Contract: :class:`ParticleShifting` is a strategy object on :class:`~vsph_jax.lagrangian.Model`
(``model.shifting``; ``None`` turns it off). After each explicit step it moves every fluid
particle down the gradient of its particle concentration and corrects its velocity to the new
position. It is *not* part of the Lagrangian: it breaks the exact momentum and energy balances of
the variational step by O(shift), so a scene that needs them leaves it off (the default).

.. math::
    \delta\mathbf{r}_a = -D\,\nabla C_a,\qquad
    \nabla C_a = \sum_b V_b \nabla_a W_{ab},\qquad D = A\,h^2\ \text{(per step)},

.. math::
    \mathbf{v}_a \leftarrow \mathbf{v}_a + (\delta\mathbf{r}_a\cdot\nabla)\mathbf{v}_a,\qquad
    \nabla\mathbf{v}_a = \sum_b V_b (\mathbf{v}_b - \mathbf{v}_a)\otimes\nabla_a W_{ab},

with :math:`V_b = m_b/\rho_b` and the shift capped at ``max_fraction * h`` per step.

Why the coefficient does not scale with the speed. The Taylor-Green vortex fails without shifting
because a Lagrangian lattice is stretched exponentially (rate :math:`2\pi U/L`) at the hyperbolic
stagnation points: particle rows on the incoming separatrix close up while the next rows leave the
kernel support, and the summation density of the stretched lattice is wrong by several per cent
(cubic spline, h = 1.3 dx: +9 % at a stretch of 2, reached at t = 0.11), i.e. pressures of
:math:`\rho_0 c^2\,\delta\rho/\rho` far above the flow's own. Skillen et al.'s
:math:`D = A h |\mathbf{v}| \Delta t` vanishes exactly at those points. A constant
:math:`D \approx 0.1 h^2` per step is what the transport-velocity formulation's homogenising
background pressure amounts to (:math:`p_b = \rho_0 c^2` gives :math:`D \approx 2 p_b \Delta t^2/\rho_0
\approx 0.1 h^2` at the acoustic step of CFL 0.25). A perfectly symmetric lattice keeps its rows on
the separatrices whatever the shift (by symmetry :math:`\nabla C` has no component across them);
``Scene.perturbation`` breaks that symmetry.

References:
    Lind, Xu, Stansby & Rogers (2012), J. Comput. Phys. 231, 1499; Skillen, Lind, Stansby &
    Rogers (2013), Comput. Methods Appl. Mech. Engrg. 265, 163; Adami, Hu & Adams (2013),
    J. Comput. Phys. 241, 292 (transport velocity).
"""
from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .density import pair_geometry
from .kernels import dot

__all__ = ["ParticleShifting"]


class ParticleShifting(eqx.Module):
    """Fickian shifting with D = coefficient * h^2 per step (see the module docstring).

    Attributes:
        coefficient: A, dimensionless (an array leaf: differentiable, no recompilation).
        max_fraction: cap on |dr| per step as a fraction of h (static).
    """

    coefficient: jax.Array = 0.1
    max_fraction: float = eqx.field(static=True, default=0.2)

    def __check_init__(self):
        if isinstance(self.coefficient, (int, float)) and not self.coefficient >= 0:
            raise ValueError(f"ParticleShifting.coefficient={self.coefficient!r}; expected a number >= 0")
        if not 0.0 < self.max_fraction <= 1.0:
            raise ValueError(f"ParticleShifting.max_fraction={self.max_fraction!r}; expected a number in (0, 1]")

    def _kernel_terms(self, position, rho, system, pairs):
        """grad_a W_ab (masked) and V_b per pair: shared by the shift and the velocity correction."""
        model = system.model
        geom = pair_geometry(position, pairs, system.space, model.kernel, model.h)
        grad_w = jnp.where(geom.mask[..., None], model.kernel.gradient(geom.dx, model.h), 0.0)
        vol_j = pairs.of_j(system.particles.mass / rho)[..., None]
        return grad_w, vol_j

    def displacement(self, position, rho, system, pairs, terms=None) -> jax.Array:
        r""":math:`\delta\mathbf{r}_a` (N, d), capped, zero for wall particles."""
        model = system.model
        grad_w, vol_j = self._kernel_terms(position, rho, system, pairs) if terms is None else terms
        grad_c = pairs.sum_over_j(vol_j * grad_w)
        dr = -self.coefficient * model.h**2 * grad_c
        cap = self.max_fraction * model.h
        norm = jnp.sqrt(dot(dr, dr))[..., None]
        dr = jnp.where(norm > cap, dr * cap / jnp.where(norm > 0, norm, 1.0), dr)
        return jnp.where(system.particles.fluid[:, None], dr, 0.0)

    def __call__(self, position, velocity, rho, system, pairs):
        """(position, velocity) after the shift; ``rho`` is the summation density at ``position``."""
        terms = self._kernel_terms(position, rho, system, pairs)
        grad_w, vol_j = terms
        dr = self.displacement(position, rho, system, pairs, terms)
        dv = pairs.of_j(velocity) - pairs.of_i(velocity)
        dr_dot_grad = dot(pairs.of_i(dr), grad_w)[..., None]
        velocity = velocity + pairs.sum_over_j(vol_j * dv * dr_dot_grad)
        return system.space.shift(position, dr), velocity
