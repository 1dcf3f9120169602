r"""Run diagnostics returned as values from the jitted step, and time-step limits.

Contract: :func:`step_stats` is called inside ``jit`` and returns a
:class:`StepStats` of scalars; nothing here raises. :class:`FaultCheck` turns a step's
state and stats into a :class:`Fault` (a code and the particle), also inside ``jit``.
The driver reduces the stats of a chunk of steps and turns a fault into a Python error
outside ``jit``.

Faults, in the order they are reported when a step has several (:data:`FAULTS`):
non-finite position or velocity; a particle outside the domain (beyond the outer face
of the walls or the head room); a fluid particle that crossed a wall (beyond the
centres of a wall's first particle layer, half a spacing outside the fluid domain, and
below the top of the side walls of an open tank); the
pressure solve not converging; the density error beyond its tolerance. The density error
is the fluid's largest compression :math:`\max_i(\rho_i/\rho_0 - 1)`: expansion is not
a fault, since next to a free surface the summation density is low by construction.

Time step (:func:`time_step_limits`), with h the smoothing length, c the sound speed,
U a reference flow speed, nu the kinematic viscosity and g the body acceleration:

.. math::
    \Delta t_{ac} = C_{a}\frac{h}{c + U},\quad
    \Delta t_{adv} = C_{a}\frac{h}{U},\quad
    \Delta t_{\nu} = C_\nu\frac{h^2}{\nu},\quad
    \Delta t_{4} = C_4\frac{h^4}{\nu_4},\quad
    \Delta t_{g} = C_g\sqrt{h/|g|},

with :math:`C_a = 0.25`, :math:`C_\nu = 0.125`, :math:`C_g = 0.25` (Morris et al. 1997;
Monaghan 1992). The explicit scheme uses the acoustic limit, the projection the
advective one. :math:`\Delta t_4` bounds the explicit hyperviscous damping
(:class:`~vsph_jax.lagrangian.Hyperviscosity`, coefficient :math:`\nu_4`): a step multiplies a velocity
pattern that is an eigenvector of the SPH Laplacian, eigenvalue :math:`\lambda`, by :math:`1 - \Delta t\,\nu_4
\lambda^2`, stable for :math:`\Delta t \le 2/(\nu_4\lambda^2)`; by Gershgorin :math:`|\lambda| \le 2\kappa/h^2`
with :math:`\kappa = h^2 \sum_b V_b F_{ab}` the Laplacian's row sum, on a lattice 3.4-5.7 in 2D for both kernels
at h/dx = 1-2 (5.55 for the Wendland C2 kernel at 1.85 dx) and 5.2 / 6.4 in 3D (cubic spline at 1.3 dx, Wendland C2
at 1.85 dx), so :math:`C_4 = 0.01` stays below the bound :math:`1/(2\kappa^2)` for :math:`\kappa` up to 7.
"""
from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .lagrangian import System
from .particles import State

__all__ = ["StepStats", "step_stats", "time_step_limits", "reduce_stats", "FaultCheck", "Fault", "FAULTS",
           "DENSITY_TOLERANCE", "close_chunk", "compression"]

#: fault codes (index + 1) and their reasons, in the order of precedence
FAULTS = ("non-finite position or velocity", "particle left the domain", "fluid particle crossed a wall",
          "pressure solve did not converge", "density error beyond its tolerance")

#: default tolerance on the density error max(rho/rho0 - 1) per method. WCSPH with c = 10 U
#: aims at ~1 % but its impacts peak higher (8 % in the dam break at dx = a/10); the
#: projection holds the density rate to zero and drifts slowly (2 % in the same run).
DENSITY_TOLERANCE = {"wcsph": 0.15, "isph": 0.05}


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
    fault_particle: jax.Array
    compressed_particle: jax.Array


def compression(rho, system: System) -> jax.Array:
    """rho / rho0 - 1 of each fluid particle, -inf elsewhere: the density error that the faults check."""
    return jnp.where(system.particles.fluid, rho / system.model.rest_density - 1.0, -jnp.inf)


def step_stats(state: State, rho, system: System, energy, overflow, solver_residual=None, solver_failed=None,
               free_surface=None) -> StepStats:
    """Per-step scalars. ``volume`` is the fluid volume sum m/rho at x_n; the solver fields
    are NaN / False for the explicit scheme. ``fault_particle`` is the first particle whose
    new position or velocity is non-finite, else the first outside the domain, else 0;
    ``compressed_particle`` is the fluid particle of ``max_compression``."""
    fluid = system.particles.fluid
    speed = jnp.sqrt(jnp.sum(state.velocity**2, axis=-1))
    error = compression(rho, system)
    finite_i = jnp.all(jnp.isfinite(state.position), axis=-1) & jnp.all(jnp.isfinite(state.velocity), axis=-1)
    finite = jnp.all(finite_i)
    inside = system.space.inside(state.position)
    fault_particle = jnp.where(finite, jnp.argmax(~inside), jnp.argmax(~finite_i))
    return StepStats(
        time=state.time,
        max_speed=jnp.max(jnp.where(fluid, speed, 0.0)),
        max_compression=jnp.max(error),
        energy=energy,
        nonfinite=~finite,
        escaped=~jnp.all(inside),
        overflow=jnp.asarray(overflow),
        volume=jnp.sum(jnp.where(fluid, system.particles.mass / rho, 0.0)),
        solver_residual=jnp.asarray(jnp.nan if solver_residual is None else solver_residual, rho.dtype),
        solver_failed=jnp.asarray(False if solver_failed is None else solver_failed),
        free_surface=jnp.asarray(0 if free_surface is None else free_surface, jnp.int32),
        fault_particle=fault_particle.astype(jnp.int32),
        compressed_particle=jnp.argmax(error).astype(jnp.int32),
    )


class Fault(eqx.Module):
    """One step's verdict: ``code`` 0 (none) or 1 + an index of :data:`FAULTS`, the
    ``particle`` concerned (-1 for the pressure solve) and the offending ``value`` (the
    density error, the relative residual, or NaN)."""

    code: jax.Array
    particle: jax.Array
    value: jax.Array


class FaultCheck(eqx.Module):
    """The checks of :data:`FAULTS` that need more than the step's own statistics.

    Attributes:
        density_tolerance: largest allowed max(rho/rho0 - 1) of the fluid (``inf``: off).
        wall_lower, wall_upper: (d,) a fluid particle below ``wall_lower`` or above
            ``wall_upper`` along any axis has crossed a wall; ``-inf``/``inf`` where there is
            no wall (periodic axes, an open top). See :meth:`vsph_jax.scenes.Setup.wall_bounds`.
        wall_top: the height of the side walls (last axis): above it a particle may pass a
            side wall's line without crossing the wall (``inf``: walls all the way up).
    """

    density_tolerance: jax.Array
    wall_lower: jax.Array
    wall_upper: jax.Array
    wall_top: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(jnp.inf))

    def __call__(self, state: State, stats: StepStats, system: System) -> Fault:
        """The fault of one step (after it); jittable, never raises."""
        fluid = system.particles.fluid
        x = state.position
        lower = self.wall_lower.astype(x.dtype).reshape((1, -1))
        upper = self.wall_upper.astype(x.dtype).reshape((1, -1))
        beyond = (x < lower) | (x > upper)
        below_top = x[:, -1] <= self.wall_top.astype(x.dtype)
        crossed_i = fluid & ((jnp.any(beyond[:, :-1], axis=-1) & below_top) | beyond[:, -1])
        dense = stats.max_compression > self.density_tolerance
        flags = jnp.stack([stats.nonfinite, stats.escaped, jnp.any(crossed_i), stats.solver_failed, dense])
        code = jnp.where(jnp.any(flags), jnp.argmax(flags) + 1, 0).astype(jnp.int32)
        particle = jnp.select([code == 1, code == 2, code == 3, code == 4, code == 5],
                              [stats.fault_particle, stats.fault_particle, jnp.argmax(crossed_i).astype(jnp.int32),
                               jnp.asarray(-1, jnp.int32), stats.compressed_particle], jnp.asarray(-1, jnp.int32))
        nan = jnp.asarray(jnp.nan, stats.max_compression.dtype)
        value = jnp.select([code == 4, code == 5], [stats.solver_residual.astype(nan.dtype), stats.max_compression],
                           nan)
        return Fault(code=code, particle=particle, value=value)


def close_chunk(stats: StepStats, faults: Fault, rho, system: System, check: FaultCheck, overflow) -> tuple:
    """A chunk's stacked stats and faults with the density of its final state folded into its last step.

    A step's ``max_compression`` is that of the state it starts from (``rho`` at x_n: what the step computes
    anyway), so the compression that a chunk's last step causes would first show in the next chunk's first
    step, whose state is already compressed: redoing that chunk at a smaller dt (``simulate(adaptive=True)``)
    cannot undo it (2026-12-23, SPlisHSPlasH's dam break with ``cfl = 0.75``: four halvings of the chunk
    after the far-wall impact, each with the same 14.9 % at its first step, then the run failed). ``rho``: the
    density that the next step would measure at the chunk's final state (there, or where particle shifting moves
    it first: ``driver._density_as_stepped_from``), with the list updated there (whose ``overflow`` it also folds
    in).
    The last step's own fault, if any, comes first (a density fault of its own takes the larger value). A step's
    density fault is reported with that step's number and time but measures the state before it; the one folded
    in here measures the state the last step made."""
    error = compression(rho, system)
    c_end, p_end = jnp.max(error), jnp.argmax(error).astype(jnp.int32)
    worse = c_end > stats.max_compression[-1]
    stats = eqx.tree_at(
        lambda s: (s.max_compression, s.compressed_particle, s.overflow), stats,
        (stats.max_compression.at[-1].max(c_end),
         stats.compressed_particle.at[-1].set(jnp.where(worse, p_end, stats.compressed_particle[-1])),
         stats.overflow.at[-1].set(stats.overflow[-1] | overflow)))
    code = jnp.asarray(FAULTS.index("density error beyond its tolerance") + 1, faults.code.dtype)
    over = c_end > check.density_tolerance.astype(c_end.dtype)
    value_end = c_end.astype(faults.value.dtype)
    # a new density fault, or the last step's own one with the larger of the two states' values
    dense = over & ((faults.code[-1] == 0) | ((faults.code[-1] == code) & (value_end > faults.value[-1])))
    faults = Fault(code=faults.code.at[-1].set(jnp.where(dense, code, faults.code[-1])),
                   particle=faults.particle.at[-1].set(jnp.where(dense, p_end, faults.particle[-1])),
                   value=faults.value.at[-1].set(jnp.where(dense, value_end, faults.value[-1])))
    return stats, faults


def reduce_stats(stats: StepStats) -> dict:
    """Summarise a stacked chunk of stats into plain Python numbers.

    On the host, with numpy: a chunk's stats are a few numbers a step, and eager ``jnp`` reductions compile once
    for each chunk length they meet (a run with ``cfl`` meets several: 2026-12-23, SPlisHSPlasH's dam break with
    ``--cfl 0.75``, about 1.7 s of the run's wall time went to compiling this function's reductions)."""
    s = jax.device_get(stats)
    return {
        "max_speed": float(np.max(s.max_speed)),
        "max_compression": float(np.max(s.max_compression)),
        "energy_last": float(s.energy[-1]),
        "nonfinite": bool(np.any(s.nonfinite)),
        "escaped": bool(np.any(s.escaped)),
        "overflow": bool(np.any(s.overflow)),
        "volume_last": float(s.volume[-1]),
        "solver_residual_max": float(np.max(s.solver_residual)),
        "solver_failed": bool(np.any(s.solver_failed)),
        "free_surface_max": int(np.max(s.free_surface)),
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
    hyperviscosity: float = 0.0,
    hyperviscous_factor: float = 0.01,
) -> dict:
    """Each stability limit on dt (seconds); ``None`` where it does not apply. ``hyperviscosity``: the
    coefficient nu_4 (m^4/s) of :class:`~vsph_jax.lagrangian.Hyperviscosity`, 0 without it."""
    limits = {}
    if sound_speed is not None:
        limits["acoustic"] = cfl * h / (sound_speed + reference_speed)
    limits["advective"] = cfl * h / reference_speed if reference_speed > 0 else None
    limits["viscous"] = viscous_factor * h * h / viscosity if viscosity > 0 else None
    limits["hyperviscous"] = hyperviscous_factor * h**4 / hyperviscosity if hyperviscosity > 0 else None
    limits["body_force"] = force_factor * math.sqrt(h / gravity) if gravity > 0 else None
    return limits
