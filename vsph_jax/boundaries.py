r"""Walls (fixed or moving boundary particles) and lattices.

Contract:
    * Fluid and wall particles sit on lattices of spacing ``dx`` at cell centres.
    * A wall is :func:`wall_layers` layers thick: just enough that a fluid particle
      touching the wall surface has full kernel support (``ceil(2h/dx)`` layers).
    * Particle mass is chosen so that the summation density of a full lattice is
      exactly the rest density (:func:`lattice_mass`); a uniform lattice then starts
      at zero pressure.
    * A wall of few layers misses the support beyond its outer layer, so its own
      summation density is low. :func:`wall_density_offset` computes, once, the
      constant :math:`\delta_w = \rho_0 - \rho_w^{full}`, where
      :math:`\rho_w^{full}` is the wall particle's density with the whole fluid
      region filled by lattice particles. With it a wall particle's density equals
      :math:`\rho_0` exactly when the fluid next to it is at rest density, and it
      rises when the fluid is compressed against it, giving a wall pressure (and a
      symmetric pair force, eq. 31) without extrapolation. The offset is a constant,
      so all wall forces still come from the same Lagrangian.
    * No-slip and free-slip are properties of the viscous term
      (:class:`vsph_jax.lagrangian.MorrisViscosity`); a moving wall (a cavity lid)
      is a wall whose prescribed velocity is non-zero; wall particles keep their
      positions (the lid is a belt: its velocity enters only the viscous term).

References:
    Bonet & Lok (1999); Adami, Hu & Adams (2012) for the dummy-particle idea that
    this replaces by a constant density offset.
"""
from __future__ import annotations

import itertools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .density import summation_density
from .kernels import Kernel
from .neighbors import Space, neighbor_search, pairs_of

__all__ = ["lattice", "wall_layers", "lattice_mass", "box_walls", "wall_density_offset", "wall_representatives"]


def lattice(lower, upper, dx) -> np.ndarray:
    """Cell-centred lattice points filling the box [lower, upper], shape (M, d)."""
    axes = []
    for lo, hi in zip(lower, upper):
        n = int(round((hi - lo) / dx))
        axes.append(lo + dx * (np.arange(n) + 0.5))
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)


def wall_layers(kernel: Kernel, h: float, dx: float) -> int:
    """Layers needed for full support of a fluid particle on the wall surface."""
    return int(math.ceil(kernel.support * h / dx - 1e-9))


def lattice_mass(kernel: Kernel, h: float, dx: float, rest_density: float) -> float:
    """Mass per particle that makes the summation density of a full lattice rho0."""
    d = kernel.dim
    n = int(math.ceil(kernel.support * h / dx)) + 1
    offsets = np.array(list(itertools.product(range(-n, n + 1), repeat=d)), dtype=np.float64) * dx
    r = np.sqrt(np.sum(offsets**2, axis=-1))
    w = np.asarray(kernel(jnp.asarray(r), h), dtype=np.float64)
    return float(rest_density / np.sum(w))


def box_walls(lower, upper, dx, layers, periodic, open_top=False) -> np.ndarray:
    """Wall particles around the fluid box [lower, upper] along the bounded axes.

    The last axis is vertical; with ``open_top`` there is no wall above the box
    (the side walls still reach its top).
    """
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    thick = layers * dx
    ext_lo = np.where(periodic, lower, lower - thick)
    ext_hi = np.where(periodic, upper, upper + thick)
    if open_top:
        ext_hi[-1] = upper[-1]
    pts = lattice(ext_lo, ext_hi, dx)
    inside = np.all((pts > lower) & (pts < upper), axis=-1)
    return pts[~inside]


def wall_density_offset(space: Space, kernel: Kernel, h, rest_density, mass, wall_positions, fill_positions) -> np.ndarray:
    """The constant density offset of each wall particle (see the module docstring)."""
    wall_positions = jnp.asarray(wall_positions)
    if wall_positions.shape[0] == 0:
        return np.zeros((0,))
    pos = jnp.concatenate([wall_positions, jnp.asarray(fill_positions, wall_positions.dtype)])
    m = jnp.full((pos.shape[0],), mass, pos.dtype)
    search = neighbor_search(space, kernel.support * float(h), skin=0.0)
    nbrs = search.allocate(pos)
    # jitted: run op by op this one-off sweep cost ~1.4 s a scene build (its compile is ~0.2 s)
    rho = eqx.filter_jit(summation_density)(pos, m, pairs_of(nbrs), space, kernel, jnp.asarray(h, pos.dtype))
    return np.asarray(rest_density - rho[: wall_positions.shape[0]])


def wall_representatives(wall_positions, lower, upper, periodic, dx) -> np.ndarray:
    r"""For each box-wall particle, the index (into ``wall_positions``) of the wall particle of
    the first layer (next to the fluid) on the same wall normal.

    In the projection, a wall column shares one pressure unknown. With one unknown per wall
    particle the pressure system has a null space (pressure patterns of the inner layers that
    exert no force on any fluid particle) and CG stalls; the Galerkin reduction
    :math:`A' = S^T A S`, S copying the representative's pressure to its column, keeps the
    operator symmetric and removes it. Corner blocks (outside the fluid box along two or more
    axes) join the column of the nearest first-layer particle of the wall along the last
    (vertical) of those axes: a corner column of its own couples to almost no fluid and gives a
    near-singular mode. A particle whose target is not a wall particle represents itself.
    """
    pos = np.asarray(wall_positions, float)
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    periodic = np.asarray(periodic, bool)
    inner_lo, inner_hi = lower + 0.5 * dx, upper - 0.5 * dx
    target = np.where(periodic, pos, np.clip(pos, inner_lo, inner_hi))  # nearest interior lattice site
    outside = ((pos < lower) | (pos > upper)) & ~periodic
    last_out = np.where(outside.any(axis=1), outside.shape[1] - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    for ax in range(pos.shape[1]):
        sel = last_out == ax
        target[sel, ax] = np.where(pos[sel, ax] < lower[ax], lower[ax] - 0.5 * dx, upper[ax] + 0.5 * dx)
    keys = {tuple(k): i for i, k in enumerate(np.round(pos / dx * 2).astype(np.int64).tolist())}
    rep = np.arange(pos.shape[0])
    for i, k in enumerate(np.round(target / dx * 2).astype(np.int64).tolist()):
        rep[i] = keys.get(tuple(k), i)
    return rep
