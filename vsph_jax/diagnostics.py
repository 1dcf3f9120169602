r"""Run diagnostics returned as values from the jitted step, and time-step limits.

Contract: :func:`step_stats` is called inside ``jit`` and returns a
:class:`StepStats` of scalars; nothing here raises. The driver reduces the stats of
a chunk of steps and turns a failed check into a Python error outside ``jit``.

Time step (:func:`time_step_limits`), with h the smoothing length, c the sound speed,
U a reference flow speed, nu the kinematic viscosity and g the body acceleration:

.. math::
    \Delta t_{ac} = C_{a}\frac{h}{c + U},\quad
    \Delta t_{adv} = C_{a}\frac{h}{U},\quad
    \Delta t_{\nu} = C_\nu\frac{h^2}{\nu},\quad
    \Delta t_{g} = C_g\sqrt{h/|g|},

with :math:`C_a = 0.25`, :math:`C_\nu = 0.125`, :math:`C_g = 0.25` (Morris et al. 1997;
Monaghan 1992). The explicit scheme uses the acoustic limit, the projection the
advective one.
"""
from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from .lagrangian import System
from .particles import State

__all__ = ["StepStats", "step_stats", "time_step_limits", "reduce_stats"]


class StepStats(eqx.Module):
    """Scalars reported by every step (all are arrays, so a scan stacks them)."""

    time: jax.Array
    max_speed: jax.Array
    max_compression: jax.Array
    energy: jax.Array
    nonfinite: jax.Array
    escaped: jax.Array
    overflow: jax.Array
    volume: jax.Array
    solver_residual: jax.Array
    solver_failed: jax.Array
    free_surface: jax.Array


def step_stats(state: State, rho, system: System, energy, overflow, solver_residual=None, solver_failed=None,
               free_surface=None) -> StepStats:
    """Per-step scalars. ``volume`` is the fluid volume sum m/rho at x_n; the solver fields
    are NaN / False for the explicit scheme."""
    fluid = system.particles.fluid
    speed = jnp.sqrt(jnp.sum(state.velocity**2, axis=-1))
    rho0 = system.model.rest_density
    compression = jnp.where(fluid, rho / rho0 - 1.0, -jnp.inf)
    finite = jnp.all(jnp.isfinite(state.position)) & jnp.all(jnp.isfinite(state.velocity))
    inside = system.space.inside(state.position)
    return StepStats(
        time=state.time,
        max_speed=jnp.max(jnp.where(fluid, speed, 0.0)),
        max_compression=jnp.max(compression),
        energy=energy,
        nonfinite=~finite,
        escaped=~jnp.all(inside),
        overflow=jnp.asarray(overflow),
        volume=jnp.sum(jnp.where(fluid, system.particles.mass / rho, 0.0)),
        solver_residual=jnp.asarray(jnp.nan if solver_residual is None else solver_residual, rho.dtype),
        solver_failed=jnp.asarray(False if solver_failed is None else solver_failed),
        free_surface=jnp.asarray(0 if free_surface is None else free_surface, jnp.int32),
    )


def reduce_stats(stats: StepStats) -> dict:
    """Summarise a stacked chunk of stats into plain Python numbers."""
    return {
        "max_speed": float(jnp.max(stats.max_speed)),
        "max_compression": float(jnp.max(stats.max_compression)),
        "energy_last": float(stats.energy[-1]),
        "nonfinite": bool(jnp.any(stats.nonfinite)),
        "escaped": bool(jnp.any(stats.escaped)),
        "overflow": bool(jnp.any(stats.overflow)),
        "volume_last": float(stats.volume[-1]),
        "solver_residual_max": float(jnp.max(stats.solver_residual)),
        "solver_failed": bool(jnp.any(stats.solver_failed)),
        "free_surface_max": int(jnp.max(stats.free_surface)),
    }


def time_step_limits(
    h: float,
    reference_speed: float,
    sound_speed: float | None = None,
    viscosity: float = 0.0,
    gravity: float = 0.0,
    cfl: float = 0.25,
    viscous_factor: float = 0.125,
    force_factor: float = 0.25,
) -> dict:
    """Each stability limit on dt (seconds); ``None`` where it does not apply."""
    limits = {}
    if sound_speed is not None:
        limits["acoustic"] = cfl * h / (sound_speed + reference_speed)
    limits["advective"] = cfl * h / reference_speed if reference_speed > 0 else None
    limits["viscous"] = viscous_factor * h * h / viscosity if viscosity > 0 else None
    limits["body_force"] = force_factor * math.sqrt(h / gravity) if gravity > 0 else None
    return limits
