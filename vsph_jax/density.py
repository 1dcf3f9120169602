r"""Summation density (eq. 4) and its linearisation (eqs. 29, 35).

Contract: every function takes positions (N, d), the candidate :class:`Pairs` of a
neighbour list (fixed while differentiating), the :class:`Space`, the kernel and the
smoothing length ``h`` (an array). Pairs beyond the kernel support ``2h`` are masked
here, because jax-md keeps pairs out to ``cutoff + skin``.

.. math::
    \rho_a = \sum_b m_b W(\mathbf{x}_a - \mathbf{x}_b, h) + \delta_a \qquad (4)

with the self term ``b = a`` included and :math:`\delta_a` the constant wall density
offset (zero for fluid particles). Its rate along a velocity field ``v`` is the JVP

.. math::
    \dot\rho_a = D\rho_a[\mathbf{v}] = \sum_b m_b \nabla W_{ab}\cdot(\mathbf{v}_a - \mathbf{v}_b)
    \qquad (35)

(the paper writes :math:`\nabla W_a(x_c)\cdot(v_c - v_a)`, the same quantity since
:math:`\nabla W` is odd), which :func:`density_rate` computes with ``jax.jvp`` rather
than by hand.

References:
    Kulasegaram & Bonet, eqs. (4), (28)-(29), (34)-(35).
"""
from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .kernels import Kernel, safe_norm
from .neighbors import Pairs, Space

__all__ = ["PairGeometry", "pair_geometry", "summation_density", "density_rate"]


class PairGeometry(eqx.Module):
    """Per-pair displacement x_i - x_j, distance and support mask (and the positions they came from)."""

    pairs: Pairs
    dx: jax.Array
    r: jax.Array
    mask: jax.Array
    position: jax.Array


def pair_geometry(position: jax.Array, pairs: Pairs, space: Space, kernel: Kernel, h) -> PairGeometry:
    xi = pairs.of_i(position)
    xj = pairs.of_j(position)
    d = position.shape[-1]
    flat = jax.vmap(space.displacement)(xi.reshape(-1, d), xj.reshape(-1, d))
    dx = flat.reshape(xi.shape)
    r = safe_norm(dx)
    mask = pairs.valid & (r < kernel.support * h)
    return PairGeometry(pairs=pairs, dx=dx, r=r, mask=mask, position=position)


def density_from_geometry(geom: PairGeometry, mass, kernel: Kernel, h, offset=None) -> jax.Array:
    """Eq. (4) from precomputed pair geometry."""
    w = jnp.where(geom.mask, kernel(geom.r, h), 0.0)
    rho = mass * kernel(jnp.zeros((), mass.dtype), h) + geom.pairs.sum_over_j(w * geom.pairs.of_j(mass))
    if offset is not None:
        rho = rho + offset
    return rho


def summation_density(position, mass, pairs: Pairs, space: Space, kernel: Kernel, h, offset=None) -> jax.Array:
    """Summation density of eq. (4), shape (N,)."""
    geom = pair_geometry(position, pairs, space, kernel, h)
    return density_from_geometry(geom, mass, kernel, h, offset)


def density_rate(position, velocity, mass, pairs: Pairs, space: Space, kernel: Kernel, h) -> jax.Array:
    """Density rate of eq. (35): the JVP of :func:`summation_density` along ``velocity``."""

    def rho(x):
        return summation_density(x, mass, pairs, space, kernel, h)

    return jax.jvp(rho, (position,), (velocity,))[1]
