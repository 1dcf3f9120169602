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

from .kernels import Kernel, dot_components, norm_of_components
from .neighbors import Pairs, Space

__all__ = ["PairGeometry", "pair_geometry", "support_pairs", "summation_density", "density_rate", "DensityJacobian",
           "density_jacobian"]


class PairGeometry(eqx.Module):
    """Per-pair displacement x_i - x_j (a tuple of its d components, each shaped like the pairs), distance and
    support mask (and the positions they came from)."""

    pairs: Pairs
    dx: tuple
    r: jax.Array
    mask: jax.Array
    position: jax.Array


def pair_geometry(position: jax.Array, pairs: Pairs, space: Space, kernel: Kernel, h) -> PairGeometry:
    """The pairs' displacements, distances and support mask at ``position``.

    The displacement is built axis by axis from gathers of scalars (one coordinate column at a time, as
    :func:`support_pairs` does), rather than by gathering the (N, d) rows: the same values, and
    reverse-mode autodiff (the explicit force, gradients through rollouts) transposes scalar gathers. Measured
    2026-12-18 (one process, 15 rounds in turn, 10-step chunks of the dam break from rest, float32, paired
    ratios against the row gathers): WCSPH 1.01 at 1,058 particles and 0.86 at 12,443, the projection 1.00
    and 0.94; the explicit Taylor-Green rollout of ``bench_gradient.py`` (20 x 20, float64, 100 steps) 0.75
    and 0.82 of its forward time in two pairs of processes.

    The components stay a tuple, not a stacked (..., d) array: every user takes them one at a time, and
    reverse mode transposes each slice of a stacked array into a pad to its full shape, which XLA on this CPU
    computes as one fusion per component, each repeating the pair's whole cotangent (see README, "Gradient cost
    and memory", 2026-12-23)."""
    dx = tuple(space.axis_displacement(pairs.of_i(position[:, c]), pairs.of_j(position[:, c]), c)
               for c in range(position.shape[-1]))
    r = norm_of_components(dx)
    mask = pairs.valid & (r < kernel.support * h)
    return PairGeometry(pairs=pairs, dx=dx, r=r, mask=mask, position=position)


def support_pairs(position: jax.Array, pairs: Pairs, space: Space, kernel: Kernel, h,
                  capacity: int) -> tuple[Pairs, jax.Array]:
    r"""The pairs within the kernel support at ``position`` in at most ``capacity`` slots a row (dense), and
    whether a row had more (see :meth:`~vsph_jax.neighbors.Pairs.compact`).

    A neighbour list keeps every pair out to cutoff + skin so that it stays valid while particles move;
    at one configuration only those within ``2h`` contribute (about (2 / 2.6)^d of them with the
    projection's skin of 0.6 h). Every sum over pairs at that configuration (the density, its Jacobian,
    the forces, each operator application of the pressure solve) then runs over the compacted slots. The
    selection is discrete, like the support mask it replaces: dropped pairs contribute exactly zero (the
    kernel and its derivatives vanish beyond the support), so values and derivatives are unchanged."""
    r2 = 0.0
    for axis in range(position.shape[-1]):  # component by component: gathers of scalars (see Pairs.dot_j)
        xa = position[:, axis]
        r2 = r2 + space.axis_displacement(pairs.of_i(xa), pairs.of_j(xa), axis) ** 2
    reach = kernel.support * h
    return pairs.compact(r2 < reach * reach, capacity)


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


class DensityJacobian(eqx.Module):
    r"""The Jacobian :math:`G = D\rho(\mathbf{x})` of the summation density at one configuration,
    stored as its per-pair blocks :math:`\mathbf{g}_{ab} = m_b\nabla W_{ab}` (the kernel gradient by
    autodiff of W, :meth:`Kernel.gradient`) and their row sums.

    Differentiating eq. (4), :math:`\rho_a = \sum_b m_b W(\mathbf{x}_a - \mathbf{x}_b)`, gives
    :math:`\partial\rho_a/\partial\mathbf{x}_a = \sum_b \mathbf{g}_{ab} =: \mathbf{s}_a` and
    :math:`\partial\rho_a/\partial\mathbf{x}_b = -\mathbf{g}_{ab}`, so

    .. math::
        (G\mathbf{w})_a = \mathbf{s}_a\cdot\mathbf{w}_a - \sum_b \mathbf{g}_{ab}\cdot\mathbf{w}_b \qquad (35)

        (G^T u)_k = \sum_a u_a \frac{\partial\rho_a}{\partial\mathbf{x}_k}
        = u_k\mathbf{s}_k + m_k\sum_b \mathbf{g}_{kb}\,\frac{u_b}{m_b},

    the second because the term of :math:`\rho_b` that holds :math:`x_k` is :math:`m_k W(x_b - x_k)`,
    whose gradient in :math:`x_k` is :math:`m_k\nabla W_{kb} = (m_k/m_b)\,\mathbf{g}_{kb}`; it needs a
    *symmetric* pair list (pair (b, k) is listed whenever (k, b) is, with the same mask: jax-md's
    dense and sparse formats, one cutoff for all particles). Both products are then gathers and
    row sums (:meth:`Pairs.dot_j`, :meth:`Pairs.scale_j`); ``jax.vjp`` of the density would
    transpose the gathers into scatters. The blocks are stored *component-major*, a tuple of d per-pair
    arrays (dense: each (N, K)), so each product gathers scalars and sums rows over the minor axis: on this
    project's CPU twice as fast as pair-major (..., d) blocks (:meth:`Pairs.dot_j`). Measured at
    SPlisHSPlasH's dam break (6,519 particles, dense list, float32, 20 applications in a scan), with
    pair-major blocks: G w 0.34 ms and G^T u 0.53 ms, against 1.8 and 1.6 ms for ``jax.linearize``
    of the density and ``jax.linear_transpose`` of it. ``tests/test_density.py`` checks both products
    against ``jax.jvp`` / ``jax.vjp`` of the density to round-off.

    ``live``: pairs that count (the rest, e.g. wall-wall pairs in the projection's
    :func:`~vsph_jax.lagrangian.constraint_density`, have zero blocks).
    """

    block: tuple    # g_ab = m_b grad W(x_a - x_b), zero for masked pairs; its d components, each shaped like the pairs
    row_sum: tuple  # s_a = sum_b g_ab, its d components, each (N,)
    mass: jax.Array     # m per particle
    pairs: Pairs

    def jvp(self, w: jax.Array) -> jax.Array:
        """G w: the density rate of the velocity field ``w`` (N, d)."""
        return self.jvp_components([w[:, c] for c in range(w.shape[-1])])

    def vjp(self, u: jax.Array) -> jax.Array:
        """G^T u for per-particle values ``u`` (N,): the gradient of sum_a u_a rho_a, (N, d)."""
        return jnp.stack(self.vjp_components(u), axis=-1)

    def jvp_components(self, w) -> jax.Array:
        """G w for a field given by its d components (each (N,)): the form the CG iterations use."""
        out = self.row_sum[0] * w[0]
        for c in range(1, len(w)):
            out = out + self.row_sum[c] * w[c]
        return out - self.pairs.dot_j(self.block, w)

    def vjp_components(self, u: jax.Array) -> tuple:
        """G^T u as its d components (each (N,))."""
        scaled = self.pairs.scale_j(self.block, u / self.mass)
        return tuple(u * s + self.mass * g for s, g in zip(self.row_sum, scaled))

    def block_norm2(self) -> jax.Array:
        """|g_ab|^2 per pair."""
        return _norm2(self.block)

    def row_norm2(self) -> jax.Array:
        """|s_a|^2 per particle."""
        return _norm2(self.row_sum)


def _norm2(components) -> jax.Array:
    """Squared norm of a vector given by its components: the components added (see :func:`~vsph_jax.kernels.dot`)."""
    return dot_components(components, components)


def density_jacobian(geom: PairGeometry, mass, kernel: Kernel, h, live=None) -> DensityJacobian:
    """The :class:`DensityJacobian` at ``geom``'s configuration; ``live`` masks pairs that count."""
    pairs = geom.pairs
    mask = geom.mask if live is None else geom.mask & live
    # m_b W'(r)/r per pair, then one component of x_a - x_b at a time (component-major, no transpose)
    radial = jnp.where(mask, pairs.of_j(mass) * kernel.dw_dr_over_r(geom.r, h), 0.0)
    block = tuple(radial * d for d in geom.dx)  # a tuple, not stacked: see pair_geometry
    row_sum = tuple(pairs.sum_over_j(b) for b in block)
    return DensityJacobian(block=block, row_sum=row_sum, mass=mass, pairs=pairs)
