r"""Particle data and simulation state as immutable pytrees.

Contract:
    * :class:`Particles` holds what does not change during a run: ``mass`` (N,),
      ``kind`` (N,) with :data:`FLUID` or :data:`WALL`, and ``density_offset`` (N,), the
      constant density that a wall particle misses because the wall is only a few
      layers thick (zero for fluid; see :func:`vsph_jax.boundaries.wall_density_offset`),
      and ``representative`` (N,) int: the wall particle of the layer next to the fluid whose
      pressure unknown this particle shares in the projection (itself for fluid particles;
      see :func:`vsph_jax.boundaries.wall_representatives`). ``None`` means every particle
      is its own representative.
    * :class:`State` holds what a step changes: ``position`` x^n (N, d), ``velocity``
      (N, d), which for fluid particles is the staggered v^{n-1/2} of the variational
      integrator and for wall particles their prescribed velocity, ``pressure`` (N,)
      (the pressure that acted in the last step: the explicit scheme's equation of state,
      the projection's :math:`\tfrac12(P^{n-3/2} + P^{n-1/2})`), ``pressure_half`` (N,)
      (the projection's staggered :math:`P^{n-1/2}`, zero for the explicit scheme),
      ``time`` and ``step``.

All arrays are leaves, so any of them can be differentiated.
"""
from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["FLUID", "WALL", "Particles", "State"]

FLUID = 0
WALL = 1


class Particles(eqx.Module):
    mass: jax.Array
    kind: jax.Array
    density_offset: jax.Array
    representative: jax.Array | None = None

    @property
    def n(self) -> int:
        return self.mass.shape[0]

    @property
    def fluid(self) -> jax.Array:
        """Boolean mask of fluid particles."""
        return self.kind == FLUID

    @property
    def wall(self) -> jax.Array:
        return self.kind == WALL

    def n_fluid(self) -> int:
        return int(jnp.sum(self.kind == FLUID))


class State(eqx.Module):
    position: jax.Array
    velocity: jax.Array
    pressure: jax.Array
    time: jax.Array
    step: jax.Array
    pressure_half: jax.Array | None = None

    @classmethod
    def create(cls, position, velocity, time=0.0) -> "State":
        position = jnp.asarray(position)
        velocity = jnp.asarray(velocity, position.dtype)
        return cls(
            position=position,
            velocity=velocity,
            pressure=jnp.zeros(position.shape[:1], position.dtype),
            time=jnp.asarray(time, position.dtype),
            step=jnp.asarray(0, jnp.int32),
            pressure_half=jnp.zeros(position.shape[:1], position.dtype),
        )
