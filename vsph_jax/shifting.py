r"""Fickian particle shifting with a coefficient independent of the local velocity (opt-in, both methods).

Contract: :class:`ParticleShifting` is a strategy object on :class:`~vsph_jax.lagrangian.Model`
(``model.shifting``; ``None`` turns it off). At the start of each step (explicit and projection) it moves every fluid
particle down the gradient of its particle concentration and corrects its velocity to the new
position. It is *not* part of the Lagrangian: it breaks the exact momentum and energy balances of
the variational step by O(shift), so a scene that needs them leaves it off (the default).

.. math::
    \delta\mathbf{r}_a = -D\,\nabla C_a,\qquad
    \nabla C_a = \sum_b V_b \nabla_a W_{ab},\qquad D = A\,h^2\ \text{(per step, ``scale="step"``)}
    \ \text{or}\ D = A\,h\,U\,\Delta t\ \text{(``scale="speed"``, U the scene's reference speed)},

.. math::
    \mathbf{v}_a \leftarrow \mathbf{v}_a + (\delta\mathbf{r}_a\cdot\nabla)\mathbf{v}_a,\qquad
    \nabla\mathbf{v}_a = \sum_b V_b (\mathbf{v}_b - \mathbf{v}_a)\otimes\nabla_a W_{ab},

with :math:`V_b = m_b/\rho_b` and the shift capped at ``max_fraction * h`` per step.

Why not the local speed. The Taylor-Green vortex fails without shifting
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

Which scale. The shift moves a particle at the speed :math:`|\delta\mathbf{r}|/\Delta t \approx
D\,|\nabla C|/\Delta t`, and the concentration error that the lattice's stretching creates is a fraction of
order one over a kernel width, :math:`|\nabla C| \sim \delta C/h`, whatever the resolution (the stretching
rate is :math:`2\pi U/L`). With ``scale="step"`` that speed is :math:`A\,h\,\delta C/\Delta t`: at a
viscous time step (:math:`\Delta t \propto h^2/\nu`, the projection's Taylor-Green runs) it grows like
:math:`1/h` under refinement, so the coefficient that works falls with the spacing (measured: A = 0.3 at
50 x 50, 0.15 at 100 x 100, README). With ``scale="speed"`` it is :math:`A\,U\,\delta C`: the same at
every resolution and time step. The two agree where
:math:`A_\text{step} h = A_\text{speed} U \Delta t`; halving h at a viscous step divides
:math:`A_\text{step}` by :math:`4 / 2 = 2` (dt by 4, h by 2), the measured ratio. Unlike Skillen et al.'s local
:math:`|\mathbf{v}_a|`, U is a fixed reference speed, so the shift does not vanish at the stagnation points;
nor does it follow the flow's decay: with U the largest fluid speed of each step (tried on the Taylor-Green
vortex, 2026-12-19, A = 0.65) the shift weakens as the vortex decays, the lattice disorders and the flow
slows (max-speed error -2.5 % at t = 2 at 50 x 50, L2 0.059, against +0.25 % and 0.032 with the
per-step shift of the committed record).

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
from .kernels import dot, dot_components

__all__ = ["ParticleShifting", "SCALES"]

SCALES = ("step", "speed")


class ParticleShifting(eqx.Module):
    """Fickian shifting with D = coefficient * h^2 per step (see the module docstring).

    Attributes:
        coefficient: A, dimensionless (an array leaf: differentiable, no recompilation).
        max_fraction: cap on |dr| per step as a fraction of h (static).
        scale: ``"step"`` (D = A h^2 per step) or ``"speed"`` (D = A h U dt; see the module docstring)
            (static).
        speed: U of ``scale="speed"`` (an array leaf), e.g. the scene's reference speed; unused otherwise.
    """

    coefficient: jax.Array = 0.1
    max_fraction: float = eqx.field(static=True, default=0.2)
    scale: str = eqx.field(static=True, default="step")
    speed: jax.Array | None = None

    def __check_init__(self):
        if isinstance(self.coefficient, (int, float)) and not self.coefficient >= 0:
            raise ValueError(f"ParticleShifting.coefficient={self.coefficient!r}; expected a number >= 0")
        if not 0.0 < self.max_fraction <= 1.0:
            raise ValueError(f"ParticleShifting.max_fraction={self.max_fraction!r}; expected a number in (0, 1]")
        if self.scale not in SCALES:
            raise ValueError(f"ParticleShifting.scale={self.scale!r}; allowed: {SCALES}")
        if self.scale == "speed" and self.speed is None:
            raise ValueError("ParticleShifting(scale='speed') needs speed=U (e.g. the scene's reference speed)")
        if isinstance(self.speed, (int, float)) and not self.speed > 0:
            raise ValueError(f"ParticleShifting.speed={self.speed!r}; expected a number > 0")

    def _kernel_terms(self, position, rho, system, pairs):
        """grad_a W_ab (masked; its d components, each shaped like the pairs, as the geometry's displacement: see
        :func:`~vsph_jax.density.pair_geometry`) and V_b per pair: shared by the shift and the velocity correction."""
        model = system.model
        geom = pair_geometry(position, pairs, system.space, model.kernel, model.h)
        radial = model.kernel.dw_dr_over_r(geom.r, model.h)
        grad_w = tuple(jnp.where(geom.mask, radial * d, 0.0) for d in geom.dx)
        vol_j = pairs.of_j(system.particles.mass / rho)
        return grad_w, vol_j

    def diffusivity(self, system, dt) -> jax.Array:
        """D of the step: A h^2, or A h U dt (``scale``)."""
        h = system.model.h
        if self.scale == "step":
            return self.coefficient * h**2
        if dt is None:
            raise ValueError("ParticleShifting(scale='speed') needs the step's dt")
        return self.coefficient * h * self.speed * dt

    def displacement(self, position, rho, system, pairs, terms=None, diffusivity=None) -> jax.Array:
        r""":math:`\delta\mathbf{r}_a` (N, d), capped, zero for wall particles; ``diffusivity`` D (default
        A h^2, the ``"step"`` scale)."""
        model = system.model
        grad_w, vol_j = self._kernel_terms(position, rho, system, pairs) if terms is None else terms
        grad_c = jnp.stack([pairs.sum_over_j(vol_j * g) for g in grad_w], axis=-1)
        d = self.coefficient * model.h**2 if diffusivity is None else diffusivity
        dr = -d * grad_c
        cap = self.max_fraction * model.h
        norm = jnp.sqrt(dot(dr, dr))[..., None]
        dr = jnp.where(norm > cap, dr * cap / jnp.where(norm > 0, norm, 1.0), dr)
        return jnp.where(system.particles.fluid[:, None], dr, 0.0)

    def __call__(self, position, velocity, rho, system, pairs, dt=None):
        """(position, velocity) after the shift; ``rho`` is the summation density at ``position``, ``dt`` the
        step (needed by ``scale="speed"``)."""
        terms = self._kernel_terms(position, rho, system, pairs)
        grad_w, vol_j = terms
        dr = self.displacement(position, rho, system, pairs, terms, self.diffusivity(system, dt))
        dr_dot_grad = dot_components([pairs.of_i(dr[:, c]) for c in range(dr.shape[-1])], grad_w)
        velocity = velocity + jnp.stack(
            [pairs.sum_over_j(vol_j * (pairs.of_j(velocity[:, c]) - pairs.of_i(velocity[:, c])) * dr_dot_grad)
             for c in range(velocity.shape[-1])], axis=-1)
        return system.space.shift(position, dr), velocity
