r"""Differentiable rollouts: many steps under one ``lax.scan``, observables, gradient strategies.

Contract:
    * :func:`rollout` turns a step function (``step_fn(state, nbrs, system, dt) -> (state, nbrs,
      stats)``, from :func:`~vsph_jax.explicit.central_difference` or
      :func:`~vsph_jax.projection.fractional_step`) into a pure, jittable, differentiable
      ``rollout_fn(state, nbrs, system, dt) -> Trajectory``. It saves ``observe(state, system)``
      every ``every`` steps (a frame, an energy, a front position: any pytree of arrays) and the
      stacked :class:`~vsph_jax.diagnostics.StepStats` of every step.
    * The neighbour list is updated inside the scan; its capacity is static. Overflow is a value
      (``Trajectory.overflow``), never an exception inside ``jit``. :func:`run` is the host-side
      wrapper that reallocates the list from the rollout's *initial* positions with more room for what ran out and
      redoes the rollout (the driver's rule, :mod:`vsph_jax.driver`), and raises
      :class:`RolloutError` when that does not help or the rollout went non-finite.
    * The gradient strategy is an object: :class:`Plain` (reverse mode stores every step's
      residuals: memory linear in the number of steps) or :class:`Checkpointed` (a nested scan:
      an outer scan over blocks of ``block`` steps, each block under ``jax.checkpoint``; the
      backward pass stores the state at the start of each block and recomputes one block at a
      time). With :math:`n` steps and block :math:`k` the stored residuals are
      :math:`O(n/k + k)` step-equivalents, minimal at :math:`k = \sqrt n`
      (:meth:`Checkpointed.sqrt`); the price is one extra forward pass, less where a policy keeps
      each step's costly values (``save_solves``: the projection's CG solutions; ``save_forces``: the
      explicit step's forces and densities) at N numbers a value and step. All give the same
      gradient to round-off (``tests/test_rollout.py``).

How gradients treat the discrete parts of a step:
    * **Neighbour lists.** Indices are integers: no gradient flows through them. The list holds
      every pair within ``cutoff + skin`` and the physics masks pairs beyond the kernel support
      ``2h``, so whether a rebuild happened or not, the computed forces are the same function of
      the positions; a rebuild changes which padding is carried, not the value. The gradient is
      therefore the exact derivative of the simulation, provided no overflow occurred (which
      :func:`run` guarantees and every rollout reports). The kernels are C1 (cubic spline) or C2
      (Wendland) at ``r = 2h``, so a pair entering the support is smooth too.
    * **Free-surface mask** (projection, ``rho < 0.95 rho0``) and the **tension cut-off** of the
      explicit scheme (P = 0 for J > 1): piecewise definitions. Autodiff differentiates the
      branch that was taken and treats the mask as a constant; the derivative is exact except on
      the measure-zero set where a particle sits on the threshold. A finite-difference step that
      flips a particle across the threshold sees a jump that the gradient does not (the FD tests
      use steps of 1e-6 relative, far below the distances to the threshold in their scenes).
    * **The CG pressure solve** (:class:`~vsph_jax.projection.ConjugateGradient`):
      ``jax.scipy.sparse.linalg.cg`` is wrapped in ``lax.custom_linear_solve``, so its derivative
      is *implicit*: for :math:`x = A(\theta)^{-1} b(\theta)` the JVP is
      :math:`\dot x = A^{-1}(\dot b - \dot A x)` and the VJP solves :math:`A^T \lambda = \bar x`
      (A is symmetric), each with the same CG; no CG iteration is differentiated. The adjoint solve
      stops at ``tol`` relative to its own right-hand side, so the gradient does not depend on the
      loss's scale (the forward solve's absolute floor, in its own units, once stopped adjoint solves
      at zero: :class:`~vsph_jax.projection.ConjugateGradient`).
      The derivative is that of the *exact* solve evaluated at the returned x. When CG stops short
      of its tolerance (or at ``maxiter``) the forward x and the adjoint :math:`\lambda` each
      carry an error of the order of the relative residual, and the gradient is that of the
      exact-solve map, not of the truncated-CG function actually computed. Measured (README.md,
      ``tests/test_rollout.py``): one projection step, CG at tol 1e-10 vs a dense solve, 1e-9; CG
      stopped at 5 iterations (residual 3e-2), gradient 1.3e-1 off; 20 steps at the default tol
      1e-6, d loss/d viscosity 1.8e-3 off while central differences of the same rollout are 7e-6
      off: use tol 1e-8 to 1e-10 in float64 when gradients matter. The stats of every
      step carry the residual, so a caller can see whether the forward solves met the tolerance;
      the adjoint solves are not reported by jax.scipy.

References:
    Griewank & Walther, *Evaluating Derivatives* (2008), ch. 12 (checkpointing, the sqrt(n)
    schedule); Chen et al., *Training deep nets with sublinear memory cost* (2016); jax-cfd's
    ``trajectory`` and diffrax's ``RecursiveCheckpointAdjoint`` for the design; Blondel et al.,
    *Efficient and modular implicit differentiation* (2022) for implicit linear-solve gradients.
"""
from __future__ import annotations

import abc
import math
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .diagnostics import StepStats
from .lagrangian import System
from .neighbors import NeighborList, NeighborSearch
from .particles import State

__all__ = ["GradientStrategy", "Plain", "Checkpointed", "Trajectory", "rollout", "run", "RolloutError",
           "allocate_for", "check", "ensemble", "shard", "MAX_REALLOCATIONS"]

MAX_REALLOCATIONS = 4


# ----------------------------------------------------------------------- strategies
class GradientStrategy(eqx.Module):
    """How a rollout stores what reverse mode needs (abstract)."""

    @abc.abstractmethod
    def block_length(self, n_steps: int, every: int) -> int:
        """Steps per outer-scan block (a multiple of ``every`` that divides ``n_steps``)."""

    @abc.abstractmethod
    def wrap(self, block_fn: Callable) -> Callable:
        """The block function as it is scanned (identity, or under ``jax.checkpoint``)."""


class Plain(GradientStrategy):
    """Reverse mode through the scan as it is: residuals of every step are kept (memory ~ n)."""

    def block_length(self, n_steps, every):
        return every

    def wrap(self, block_fn):
        return block_fn


FORCE_NAMES = ("force", "density")  # what the explicit step names for Checkpointed(save_forces=True)


def _save_linear_solves(prim, *_, **__) -> bool:
    """``jax.checkpoint`` policy: keep the outputs of linear solves (``lax.custom_linear_solve``,
    which ``jax.scipy.sparse.linalg.cg`` is), recompute everything else."""
    return prim.name == "custom_linear_solve"


def _policy(save_solves: bool, save_forces: bool):
    """The ``jax.checkpoint`` policy of :class:`Checkpointed`: keep the linear solves' outputs and/or the
    values the explicit step names ``force`` and ``density`` (``jax.ad_checkpoint.checkpoint_name``); None
    (JAX's default: nothing kept, everything recomputed) for neither."""
    forces = jax.checkpoint_policies.save_only_these_names(*FORCE_NAMES)
    if save_solves and save_forces:
        return jax.checkpoint_policies.save_from_both_policies(_save_linear_solves, forces)
    if save_solves or save_forces:
        return _save_linear_solves if save_solves else forces
    return None


class Checkpointed(GradientStrategy):
    r"""``jax.checkpoint`` around blocks of ``block`` steps (memory ~ n/block + block).

    ``block=None`` picks the multiple of ``every`` dividing ``n_steps`` that is closest to
    :math:`\sqrt{n}`, the schedule with the least memory for one level of checkpoints.

    ``save_solves=True`` (the projection) also keeps each step's pressure-solve solution from the
    forward pass (a checkpoint policy that saves the outputs of ``lax.custom_linear_solve``), so the
    backward pass recomputes a block without re-running its CG solves; the adjoint solves still run.
    The memory then has a linear part too, one pressure field per solve and step (N numbers, against
    the dozens of per-pair arrays a plain step stores). Same gradient (``tests/test_rollout.py``);
    forward mode is unaffected. Measured in ``examples/bench_gradient.py --method isph``.

    ``save_forces=True`` (the explicit step) keeps each step's force and densities from the forward
    pass (the values :func:`~vsph_jax.explicit.central_difference` names ``force`` and ``density``):
    the recomputed block then advances its states by the saved forces, a few element-wise operations
    and the neighbour update a step, instead of a force evaluation. With the symmetric adjoint, whose
    backward step starts from the step's inputs alone, no force pass is then recomputed; the
    autodiff adjoint still recomputes its force pass's intermediates for its transpose. Linear part:
    N (d + 1) numbers a step (the plain symmetric rollout stores the states and the pair lists).
    Measured in ``examples/bench_gradient.py``.
    """

    block: int | None = eqx.field(static=True, default=None)
    save_solves: bool = eqx.field(static=True, default=False)
    save_forces: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.block is not None and (isinstance(self.block, bool) or not isinstance(self.block, int)
                                       or self.block < 1):
            raise ValueError(f"Checkpointed.block must be a positive integer or None, got block={self.block!r}")
        for name in ("save_solves", "save_forces"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"Checkpointed.{name} must be True or False, got {name}={getattr(self, name)!r}")

    @classmethod
    def sqrt(cls, save_solves: bool = False, save_forces: bool = False) -> "Checkpointed":
        return cls(block=None, save_solves=save_solves, save_forces=save_forces)

    def block_length(self, n_steps, every):
        if self.block is not None:
            if self.block % every or n_steps % self.block:
                raise ValueError(f"Checkpointed(block={self.block}) must be a multiple of every={every} and divide "
                                 f"n_steps={n_steps}")
            return self.block
        saves = n_steps // every
        divisors = [d for d in range(1, saves + 1) if saves % d == 0]
        best = min(divisors, key=lambda d: abs(d * every - math.sqrt(n_steps)))
        return best * every

    def wrap(self, block_fn):
        return jax.checkpoint(block_fn, policy=_policy(self.save_solves, self.save_forces))


# ------------------------------------------------------------------------- rollout
class Trajectory(eqx.Module):
    """What a rollout returns: the final state and list, the observations and the step stats.

    ``observations`` has a leading axis of ``n_steps // every`` (the observable after steps
    ``every, 2 every, ..., n_steps``); ``stats`` a leading axis of ``n_steps``; ``initial`` is
    the observable of the starting state (after the projection's starting-pressure solve, if any).
    """

    state: State
    nbrs: object
    initial: object
    observations: object
    stats: StepStats
    init_residual: jax.Array

    @property
    def overflow(self) -> jax.Array:
        """True if the neighbour list overflowed at any step (the result is then wrong)."""
        return jnp.any(self.stats.overflow)

    @property
    def nonfinite(self) -> jax.Array:
        return jnp.any(self.stats.nonfinite)

    @property
    def solver_failed(self) -> jax.Array:
        return jnp.any(self.stats.solver_failed)


@jax.custom_jvp
def _opaque(tree):
    """``tree`` behind ``lax.optimization_barrier``: the same values, which XLA may no longer treat as the
    compile-time constants they are when a caller closes over its system (a loss of a few parameters over a
    fixed scene). Measured (Taylor-Green 20 x 20, explicit, float64, one process, 15 paired rounds): XLA
    specialised the steps of a nested scan (the checkpointed rollout's blocks) to those constants and ran them
    12-17 % slower than the same steps in a flat scan, 2-4 % behind the barrier. Used where the step runs in
    an inner scan only: there ``Plain`` saving every 10 steps took 2.70 / 2.56 forward rollouts for a gradient
    at 100 / 200 steps against 2.96 / 2.65 without it, checkpointed gradients moved within this machine's
    spread, and in a flat scan (``Plain`` saving every step) the plain gradient was slower behind it (README,
    "Gradient cost and memory"), so a flat scan keeps what XLA makes of the constants. Its derivative is the
    identity, zero tangents kept symbolic: JAX's own rule for the barrier
    instantiates every zero tangent, integer leaves included (equinox's custom_vjp then refuses them), so the
    leaves nobody differentiates would be carried through every step's tangent and cotangent."""
    return jax.lax.optimization_barrier(tree)


def _opaque_jvp(primals, tangents):
    return _opaque(primals[0]), tangents[0]


_opaque.defjvp(_opaque_jvp, symbolic_zeros=True)


def _default_observe(state: State, system: System):
    return state


def rollout(step_fn: Callable, n_steps: int, observe: Callable | None = None, every: int = 1,
            gradient: GradientStrategy = Plain(), init_fn: Callable | None = None) -> Callable:
    r"""Build a rollout of ``n_steps`` steps of ``step_fn`` under ``lax.scan``.

    Args:
        step_fn: ``step_fn(state, nbrs, system, dt) -> (state, nbrs, stats)``.
        n_steps: number of steps (static).
        observe: ``observe(state, system) -> pytree`` saved every ``every`` steps; default the
            whole state (frames). Keep it small for long differentiated rollouts: it is stored.
        every: save interval in steps; must divide ``n_steps``.
        gradient: :class:`Plain` or :class:`Checkpointed`.
        init_fn: optional ``init_fn(state, nbrs, system, dt) -> (state, info)`` run first, e.g. the
            projection's starting-pressure solve (differentiated with the rest).

    Returns:
        ``rollout_fn(state, nbrs, system, dt) -> Trajectory``, pure and jittable; ``state``,
        ``system`` and ``dt`` may be differentiated (``nbrs`` is integer structure).

    The rollout is the composition :math:`s_n = \Phi(s_{n-1}; \theta)`, and reverse mode
    computes :math:`\bar s_{n-1} = (\partial\Phi/\partial s)^T \bar s_n`,
    :math:`\bar\theta \mathrel{+}= (\partial\Phi/\partial\theta)^T \bar s_n`: the discrete
    adjoint of the discrete scheme, so the gradient is that of the computed trajectory.
    """
    for name, value in (("n_steps", n_steps), ("every", every)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"rollout: {name} must be a positive integer, got {name}={value!r}")
    n_steps, every = int(n_steps), int(every)
    if n_steps % every:
        raise ValueError(f"rollout: every={every} must divide n_steps={n_steps}")
    if not isinstance(gradient, GradientStrategy):
        raise TypeError(f"rollout: gradient must be Plain() or Checkpointed(...), got gradient={gradient!r}")
    observe = _default_observe if observe is None else observe
    block = gradient.block_length(n_steps, every)
    saves_per_block = block // every
    n_blocks = n_steps // block
    nested = block > 1  # the step inside an inner scan of more than one step (the outer scan's length aside)

    def rollout_fn(state: State, nbrs: NeighborList, system: System, dt) -> Trajectory:
        if nested:  # the system not constants to XLA (see _opaque)
            system = _opaque(system)
        init_residual = jnp.zeros((), state.position.dtype)
        if init_fn is not None:
            state, info = init_fn(state, nbrs, system, dt)
            init_residual = info.residual

        def one_step(carry, _):
            s, nb = carry
            s, nb, stats = step_fn(s, nb, system, dt)
            return (s, nb), stats

        def one_save(carry, _):
            carry, stats = jax.lax.scan(one_step, carry, None, length=every)
            return carry, (observe(carry[0], system), stats)

        def one_block(carry, _):
            return jax.lax.scan(one_save, carry, None, length=saves_per_block)

        block_fn = gradient.wrap(one_block)
        (final, nbrs_out), (obs, stats) = jax.lax.scan(block_fn, (state, nbrs), None, length=n_blocks)
        obs = jax.tree_util.tree_map(lambda a: a.reshape((n_blocks * saves_per_block,) + a.shape[2:]), obs)
        stats = jax.tree_util.tree_map(lambda a: a.reshape((n_steps,) + a.shape[3:]), stats)
        return Trajectory(state=final, nbrs=nbrs_out, initial=observe(state, system), observations=obs,
                          stats=stats, init_residual=init_residual)

    return rollout_fn


# ----------------------------------------------------------------------- host side
class RolloutError(RuntimeError):
    """A rollout failed in a way reallocation cannot fix; the message says which and where."""


def run(rollout_fn: Callable, state: State, system: System, dt, search: NeighborSearch, nbrs=None,
        max_reallocations: int = MAX_REALLOCATIONS, check_solver: bool = True, jit: bool = True):
    """Run a rollout on the host with the driver's overflow rule; returns ``(trajectory, nbrs)``.

    ``nbrs`` (returned) is the list, allocated at the rollout's initial positions, with which the
    rollout did not overflow: pass it to a differentiated loss of the same rollout (a loss takes
    the list as a constant). Raises :class:`RolloutError` if the list still overflows after
    ``max_reallocations`` reallocations, if the trajectory is non-finite, or (with
    ``check_solver``) if a pressure solve missed its tolerance.
    """
    fn = jax.jit(rollout_fn) if jit else rollout_fn
    if nbrs is None:
        nbrs = search.allocate(state.position)
    for retry in range(max_reallocations + 1):
        traj = fn(state, nbrs, system, dt)
        if not bool(traj.overflow):
            break
        if retry == max_reallocations:
            raise RolloutError(f"neighbour list still overflows after {max_reallocations} reallocations "
                               f"(capacity {int(np.shape(nbrs.idx)[-1])})")
        nbrs = search.reallocate(state.position, traj.nbrs, retry + 1)  # grows what ran out (the driver's rule)
    check(traj, check_solver=check_solver)
    return traj, nbrs


def check(traj: Trajectory, check_solver: bool = True) -> None:
    """Raise :class:`RolloutError` naming the first bad step of a finished trajectory."""
    stats = traj.stats
    if bool(traj.overflow):
        first = int(np.argmax(np.asarray(stats.overflow)))
        raise RolloutError(f"neighbour list overflowed at step {first + 1} of the rollout: reallocate "
                           f"(rollout.run or rollout.allocate_for) before differentiating")
    if bool(traj.nonfinite):
        first = int(np.argmax(np.asarray(stats.nonfinite)))
        raise RolloutError(f"non-finite position or velocity at step {first + 1} of the rollout")
    if check_solver and bool(traj.solver_failed):
        first = int(np.argmax(np.asarray(stats.solver_failed)))
        raise RolloutError(f"pressure solve missed its tolerance at step {first + 1} of the rollout (relative "
                           f"residual {float(np.asarray(stats.solver_residual)[first]):.3g})")


def allocate_for(rollout_fn: Callable, state: State, system: System, dt, search: NeighborSearch,
                 extra_capacity: int = 0, **kwargs):
    """A neighbour list for which ``rollout_fn`` from ``state`` does not overflow (see :func:`run`).

    ``extra_capacity`` adds head room for the parameter changes of an optimisation.
    """
    nbrs = search.allocate(state.position, extra_capacity=extra_capacity)
    _, nbrs = run(rollout_fn, state, system, dt, search, nbrs=nbrs, **kwargs)
    return nbrs


# ----------------------------------------------------------------------- ensembles
def ensemble(fn: Callable, in_axes=0) -> Callable:
    """``jax.vmap`` of a function of a batch of parameters (one rollout per member).

    The neighbour list passed to a rollout is shared (``in_axes=None`` for it); inside the scan
    each member updates its own copy, and each member reports its own overflow.
    """
    return jax.vmap(fn, in_axes=in_axes)


def shard(batch, devices=None, axis_name: str = "batch"):
    """Place a batch (a pytree whose leaves share a leading axis) across devices.

    The leading axis is split over a one-dimensional ``jax.sharding.Mesh`` of ``devices``
    (default: all); ``jax.jit`` of an :func:`ensemble` then runs each device's members there, and
    the result comes back sharded the same way. The same code runs on one CPU, several GPUs or
    several hosts. The batch size must be a multiple of the number of devices.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices() if devices is None else list(devices)
    leaves = jax.tree_util.tree_leaves(batch)
    if not leaves:
        raise ValueError("shard: the batch has no arrays")
    size = np.shape(leaves[0])[0] if np.ndim(leaves[0]) else None
    if size is None or any(np.ndim(a) == 0 or np.shape(a)[0] != size for a in leaves):
        raise ValueError(f"shard: every leaf needs the same leading (batch) axis, got shapes "
                         f"{[np.shape(a) for a in leaves]}")
    if size % len(devices):
        raise ValueError(f"shard: batch size {size} is not a multiple of the number of devices {len(devices)}")
    mesh = Mesh(np.asarray(devices), (axis_name,))
    sharding = NamedSharding(mesh, PartitionSpec(axis_name))
    return jax.device_put(batch, sharding)
