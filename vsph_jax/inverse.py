r"""Inverse problems: which parameters can be differentiated, losses of rollouts, an optax loop.

Contract:
    * A :class:`Parameter` is a lens on ``(state, system)``: ``get`` reads a value, ``set``
      returns a new ``(state, system)`` with it replaced (``eqx.tree_at``, nothing is mutated).
      Every one of them is an array leaf, so ``jax.grad`` of a rollout loss with respect to it
      is exact (``tests/test_rollout.py`` checks them against finite differences):

      ==========================  ==============================================================
      :class:`InitialPosition`     x^0 of every particle, (N, d)
      :class:`InitialVelocity`     v^{-1/2} of every particle, (N, d) (fluid: the staggered start
                                   velocity; walls: their prescribed velocity)
      :class:`WallVelocity`        one (d,) velocity given to the wall particles of a mask
                                   (a lid, a paddle; walls move with it)
      :class:`Viscosity`           kinematic viscosity of :class:`~vsph_jax.lagrangian.MorrisViscosity`
      :class:`ArtificialViscosity` Monaghan's alpha
      :class:`Gravity`             the body acceleration vector g, (d,)
      :class:`BodyForce`           one component of g (e.g. the Poiseuille driving force)
      :class:`BulkModulus`         Tait's B or the quadratic energy's k (explicit scheme; the
                                   projection's finite-k option too)
      :class:`RestDensity`         rho_0 (particle masses are kept: the fluid starts off rest)
      :class:`SmoothingLength`     h (the neighbour cutoff is static: keep :math:`2|\Delta h|`
                                   below the skin; the run's skin is 0.3 h or 0.6 h)
      ==========================  ==============================================================

    * :func:`fit` runs an optax optimiser on ``loss(rollout(apply(theta)))``, with the host-side
      neighbour-list rule of :func:`vsph_jax.rollout.run` at every iteration: a list that
      overflows at the current parameters is reallocated and the iteration redone. With a line
      search (``optax.lbfgs``) it reuses the line search's value and gradient at the accepted
      point, and the line search rejects trials whose rollout overflowed or went non-finite.

References:
    Kulasegaram & Bonet (the model whose parameters these are); Holl, Koltun & Thuerey,
    *Learning to control PDEs with differentiable physics* (2020) for control by gradients
    through a simulator; optax (DeepMind, 2020).
"""
from __future__ import annotations

import abc
import time as _time
from dataclasses import dataclass, field
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .lagrangian import ArtificialViscosity as _AV
from .lagrangian import MorrisViscosity, QuadraticEnergy, System, TaitEnergy
from .neighbors import NeighborSearch
from .particles import State
from .rollout import MAX_REALLOCATIONS, RolloutError, check

__all__ = ["Parameter", "InitialPosition", "InitialVelocity", "WallVelocity", "Viscosity", "ArtificialViscosity",
           "Gravity", "BodyForce", "BulkModulus", "RestDensity", "SmoothingLength", "apply", "FitResult", "fit",
           "soft_front"]


class Parameter(eqx.Module):
    """A differentiable quantity of ``(state, system)`` (abstract)."""

    @abc.abstractmethod
    def get(self, state: State, system: System) -> jax.Array:
        ...

    @abc.abstractmethod
    def set(self, state: State, system: System, value) -> tuple[State, System]:
        ...


def _dissipation_index(system: System, kind, name: str) -> int:
    for k, term in enumerate(system.model.dissipation):
        if isinstance(term, kind):
            return k
    raise ValueError(f"parameter {name}: the model has no {kind.__name__} term (dissipation="
                     f"{tuple(type(t).__name__ for t in system.model.dissipation)}); build the scene with a "
                     f"non-zero coefficient")


class InitialPosition(Parameter):
    def get(self, state, system):
        return state.position

    def set(self, state, system, value):
        return eqx.tree_at(lambda s: s.position, state, jnp.asarray(value, state.position.dtype)), system


class InitialVelocity(Parameter):
    def get(self, state, system):
        return state.velocity

    def set(self, state, system, value):
        return eqx.tree_at(lambda s: s.velocity, state, jnp.asarray(value, state.velocity.dtype)), system


class WallVelocity(Parameter):
    """One velocity (d,) for the wall particles selected by ``mask`` (N,) (default: all walls)."""

    mask: jax.Array | None = None

    def _mask(self, system):
        return system.particles.wall if self.mask is None else jnp.asarray(self.mask) & system.particles.wall

    def get(self, state, system):
        m = self._mask(system)
        return jnp.sum(jnp.where(m[:, None], state.velocity, 0.0), axis=0) / jnp.maximum(jnp.sum(m), 1)

    def set(self, state, system, value):
        m = self._mask(system)
        value = jnp.asarray(value, state.velocity.dtype)
        if value.shape != state.velocity.shape[1:]:
            raise ValueError(f"WallVelocity: value must have shape {state.velocity.shape[1:]}, got {value.shape}")
        v = jnp.where(m[:, None], value[None, :], state.velocity)
        return eqx.tree_at(lambda s: s.velocity, state, v), system


class _DissipationField(Parameter):
    """One field of a dissipation term in ``system.model.dissipation`` (subclasses name the term and field)."""

    _term = None
    _field = ""

    def _index(self, system):
        return _dissipation_index(system, self._term, type(self).__name__)

    def get(self, state, system):
        return getattr(system.model.dissipation[self._index(system)], self._field)

    def set(self, state, system, value):
        k = self._index(system)
        old = getattr(system.model.dissipation[k], self._field)
        return state, eqx.tree_at(lambda s: getattr(s.model.dissipation[k], self._field), system,
                                  jnp.asarray(value, old.dtype))


class Viscosity(_DissipationField):
    """Kinematic viscosity nu of the Morris term (Rayleigh function of lagrangian.py)."""

    _term = MorrisViscosity
    _field = "viscosity"


class ArtificialViscosity(_DissipationField):
    """Monaghan's alpha."""

    _term = _AV
    _field = "alpha"


def _gravity(system, name):
    if system.model.gravity is None:
        raise ValueError(f"parameter {name}: the model has no body force (gravity=None); give the scene a "
                         f"gravity vector (zeros will do)")
    return system.model.gravity


class Gravity(Parameter):
    """The body acceleration vector g (d,)."""

    def get(self, state, system):
        return _gravity(system, "Gravity")

    def set(self, state, system, value):
        old = _gravity(system, "Gravity")
        value = jnp.asarray(value, old.dtype)
        if value.shape != old.shape:
            raise ValueError(f"Gravity: value must have shape {old.shape}, got {value.shape}")
        return state, eqx.tree_at(lambda s: s.model.gravity, system, value)


class BodyForce(Parameter):
    """Component ``axis`` of the body acceleration (a driving pressure gradient per unit mass)."""

    axis: int = eqx.field(static=True, default=0)

    def get(self, state, system):
        return _gravity(system, "BodyForce")[self.axis]

    def set(self, state, system, value):
        old = _gravity(system, "BodyForce")
        if not -old.shape[0] <= self.axis < old.shape[0]:
            raise ValueError(f"BodyForce: axis={self.axis} out of range for dimension {old.shape[0]}")
        return state, eqx.tree_at(lambda s: s.model.gravity, system, old.at[self.axis].set(value))


class BulkModulus(Parameter):
    """Tait's stiffness B or the quadratic energy's bulk modulus k.

    The artificial viscosity's sound speed is a separate leaf and is not changed.
    """

    def _where(self, system):
        vol = system.model.volumetric
        if isinstance(vol, TaitEnergy):
            return lambda s: s.model.volumetric.stiffness
        if isinstance(vol, QuadraticEnergy):
            return lambda s: s.model.volumetric.bulk_modulus
        raise ValueError(f"BulkModulus: the model's volumetric energy is {type(vol).__name__ if vol else None}; "
                         f"an incompressible projection (volumetric=None) has no bulk modulus")

    def get(self, state, system):
        return self._where(system)(system)

    def set(self, state, system, value):
        where = self._where(system)
        return state, eqx.tree_at(where, system, jnp.asarray(value, where(system).dtype))


class RestDensity(Parameter):
    def get(self, state, system):
        return system.model.rest_density

    def set(self, state, system, value):
        return state, eqx.tree_at(lambda s: s.model.rest_density, system,
                                  jnp.asarray(value, system.model.rest_density.dtype))


class SmoothingLength(Parameter):
    def get(self, state, system):
        return system.model.h

    def set(self, state, system, value):
        return state, eqx.tree_at(lambda s: s.model.h, system, jnp.asarray(value, system.model.h.dtype))


def apply(parameters, values, state: State, system: System):
    """Set several parameters at once: ``parameters`` and ``values`` are dicts with the same keys."""
    if set(parameters) != set(values):
        raise ValueError(f"apply: parameters {sorted(parameters)} and values {sorted(values)} differ")
    for key in parameters:
        state, system = parameters[key].set(state, system, values[key])
    return state, system


def soft_front(position, mask, sharpness, axis=0):
    r"""A smooth surge-front position: the soft maximum of :math:`x` over the particles of ``mask``,

    .. math:: x_f = \frac{1}{\beta}\log\sum_{a\in\text{mask}} e^{\beta x_a},

    with sharpness :math:`\beta` (1/length; about 1/dx). The hard maximum has a gradient only
    through the one leading particle, and that particle changes from step to step and from
    parameter to parameter, so a loss of hard front positions is piecewise and noisy; the soft
    maximum averages the leading few particles and is smooth. It exceeds the maximum by at most
    :math:`\log(N)/\beta`.
    """
    x = position[:, axis]
    z = jnp.where(mask, sharpness * x, -jnp.inf)
    return jax.nn.logsumexp(z) / sharpness


@dataclass
class FitResult:
    """What :func:`fit` returns; ``evaluations`` counts the rollouts differentiated (the loop's and the
    line search's trials); ``stopped`` says why the loop ended: ``"iterations"``, ``"tol_loss"``,
    ``"converged"`` (an update no longer moved theta) or ``"line_search"`` (its accepted point did
    not lower the loss: theta is the last point evaluated)."""

    theta: object
    history: list = field(default_factory=list)
    nbrs: object = None
    wall_time_s: float = 0.0
    evaluations: int = 0
    stopped: str = "iterations"


def _strongly_typed(tree):
    """The tree with every array leaf strongly typed (same dtype); other leaves as they are."""
    return jax.tree_util.tree_map(lambda a: jnp.array(a, dtype=a.dtype) if isinstance(a, jax.Array) else a, tree)


def fit(rollout_fn: Callable, apply_fn: Callable, loss_fn: Callable, theta, state: State, system: System, dt,
        search: NeighborSearch, optimizer, iterations: int, callback: Callable | None = None,
        extra_capacity: int = 0, check_solver: bool = False, tol_loss: float | None = None) -> FitResult:
    r"""Minimise ``loss_fn(rollout_fn(*apply_fn(theta, state, system), nbrs, dt), theta)`` with optax.

    Args:
        rollout_fn: from :func:`vsph_jax.rollout.rollout`.
        apply_fn: ``apply_fn(theta, state, system) -> (state, system)`` (e.g. with
            :class:`Parameter` lenses; a transform such as :math:`\nu = e^{\theta}` goes here).
        loss_fn: ``loss_fn(trajectory, theta) -> scalar``.
        theta: starting optimisation variables (a pytree of arrays).
        optimizer: an ``optax.GradientTransformation`` (``optax.lbfgs()`` too: it gets the loss and
            a loss function for its line search).
        iterations: number of updates.
        callback: ``callback(iteration, loss, theta)`` after each evaluation (e.g. print).
        extra_capacity: neighbour-list head room beyond what the start needs.
        check_solver: raise if a forward pressure solve missed its tolerance.
        tol_loss: stop early when the loss falls below it (the loop also stops when an update no
            longer moves theta, 1e-10 relative).

    Line searches. An optimiser that takes ``value_fn`` (``optax.lbfgs``: its zoom line search)
    evaluates the loss and its gradient at the point it accepts and keeps both in its state
    (``value``, ``grad``): the next iteration takes them from there, as
    ``optax.value_and_grad_from_state`` does, instead of running the rollout and its gradient
    again (one rollout gradient an iteration fewer: half of them where the line search accepts its
    first trial). So that the stored value can be trusted, the line search's loss is ``inf`` where
    its rollout overflowed the neighbour list, went non-finite or (``check_solver``) missed its
    solver tolerance: it never accepts such a point, and steps shorter. A trial that overflowed
    also gives the list more room for the iterations after it, by the driver's rule
    (:meth:`~vsph_jax.neighbors.NeighborSearch.reallocate` with the list the trial returned: what ran out
    grows, at theta's initial positions; so does an overflow of the loop's own evaluation) (at most
    ``rollout.MAX_REALLOCATIONS`` times in a fit; then :class:`~vsph_jax.rollout.RolloutError`
    asks for a larger ``extra_capacity``). A stored value that is not finite (no trial was) is
    evaluated anew. The loop stops, keeping theta, where the line search's accepted point does not
    lower the loss (a loss noisier than its slope, e.g. a loose CG tolerance near the optimum, where
    the zoom would go on spending up to 20 trials an iteration). As with
    ``optax.value_and_grad_from_state``, the line search must be the optimiser's last
    transformation (its accepted point is then ``theta + updates``). The line search's loss is a host
    callback (``jax.pure_callback``, its gradient handed over by a ``custom_vjp``) into the loop's own
    compiled loss and gradient: the rollout and its gradient compile once in a fit, and the compiled
    update holds only the optimiser.

    Returns:
        :class:`FitResult` with the final ``theta``, a history of ``{"iteration", "loss",
        "theta"}`` (theta as nested lists) and ``evaluations``, the number of rollout gradients
        the loop and the line search ran. Raises :class:`~vsph_jax.rollout.RolloutError` when a
        rollout goes non-finite or the list cannot be made large enough.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"fit: iterations must be a non-negative integer, got iterations={iterations!r}")

    def objective(th, nbrs):
        s, sy = apply_fn(th, state, system)
        traj = rollout_fn(s, nbrs, sy, dt)
        return loss_fn(traj, th), traj

    value_and_grad = jax.jit(jax.value_and_grad(objective, has_aux=True))
    import optax

    extra_args = isinstance(optimizer, optax.GradientTransformationExtraArgs)
    trials = []  # per line-search evaluation, as it runs: whether it overflowed the list
    # the list the line search's rollouts use (the loop's; replaced when it grows), the loop's default device
    current = {"device": jax.config.jax_default_device}

    def trial(th):
        """One line-search evaluation on the host, by the loop's own compiled ``value_and_grad``: the loss, inf
        where the rollout is not to be trusted (the line search then rejects the trial), and its gradient. Each
        trial records whether it overflowed the list (``trials``)."""
        # a callback runs with the host CPU as its default device and gets theta committed to it: the loop's
        # default device restored and theta as host arrays, so the rollout runs where the loop's does and hits
        # the loop's compiled value_and_grad (both are part of jit's cache key: each compiled it a second time)
        th = jax.tree_util.tree_map(np.asarray, th)
        with jax.default_device(current["device"]):
            (loss, traj), grad = value_and_grad(th, current["nbrs"])
        trials.append(bool(traj.overflow))
        if trials[-1]:
            current["overflowed"] = traj.nbrs  # its error bits say what ran out (NeighborSearch.reallocate)
        bad = bool(traj.overflow) or bool(traj.nonfinite) or (check_solver and bool(traj.solver_failed))
        return np.asarray(np.inf if bad else loss, current["loss_dtype"]), jax.tree_util.tree_map(np.asarray, grad)

    @jax.custom_vjp
    def guarded(th):
        return guarded_fwd(th)[0]

    def guarded_fwd(th):
        shapes = (jax.ShapeDtypeStruct((), current["loss_dtype"]),
                  jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), th))
        return jax.pure_callback(trial, shapes, th)

    guarded.defvjp(guarded_fwd, lambda grad, ct: (jax.tree_util.tree_map(lambda g: ct * g, grad),))

    @jax.jit
    def update(grad, opt_state, theta, loss):
        # One compiled update: an eager optax.lbfgs update would compile its line search's while loop anew at
        # every iteration (its value_fn is a new closure each time; ~10 s each, measured). Its loss function
        # (``guarded``) is a host callback into the loop's compiled value_and_grad, so the rollout and its
        # gradient compile once in a fit, not a second time inside the line search's while loop (the small
        # gravity fit of the tests: README, "Inverse problems"). A custom_vjp hands the line search that gradient.
        if extra_args:  # e.g. optax.lbfgs, whose line search evaluates the loss
            return optimizer.update(grad, opt_state, theta, value=loss, grad=grad, value_fn=guarded)
        return optimizer.update(grad, opt_state, theta)

    def position_at(th):
        return apply_fn(th, state, system)[0].position

    def reallocate(th, overflowed, tries):
        """The driver's rule (:meth:`~vsph_jax.neighbors.NeighborSearch.reallocate`): grow what ran out in the
        list ``overflowed`` returned by an overflowed rollout, allocated at theta's initial positions."""
        return search.reallocate(position_at(th), overflowed, tries)

    def stored(opt_state):
        """The (value, grad) a line search kept for its accepted point, or None."""
        value, grad = optax.tree.get(opt_state, "value", None), optax.tree.get(opt_state, "grad", None)
        if value is None or grad is None:
            return None
        return value, grad

    def finite(loss, grad):
        return np.isfinite(float(loss)) and all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grad))

    t0 = _time.perf_counter()
    # strong types throughout: a weakly typed theta (jnp.log(jnp.asarray(6.0))) or optax's weakly typed
    # init scalars give the compiled update other input types than its own outputs, and it was compiled
    # again at the next iterations (measured: three compiles of 7.7-8.2 s in the small gravity fit)
    theta = _strongly_typed(jax.tree_util.tree_map(jnp.asarray, theta))
    nbrs = search.allocate(position_at(theta), extra_capacity=extra_capacity)
    opt_state = _strongly_typed(optimizer.init(theta))
    history = []
    evaluations = grown = 0
    stopped = "iterations"
    reuse = None  # (loss, grad) at theta from the line search
    for it in range(iterations + 1):
        if reuse is not None:
            loss, grad = reuse
        else:
            for retry in range(MAX_REALLOCATIONS + 1):
                (loss, traj), grad = value_and_grad(theta, nbrs)
                evaluations += 1
                if not bool(traj.overflow):
                    break
                if retry == MAX_REALLOCATIONS:
                    raise RolloutError(f"fit: neighbour list still overflows after {MAX_REALLOCATIONS} "
                                       f"reallocations at iteration {it}")
                nbrs = reallocate(theta, traj.nbrs, retry + 1)
            check(traj, check_solver=check_solver)
            dtype = traj.state.position.dtype
            current["loss_dtype"] = dtype
        loss = float(loss)
        if not finite(loss, grad):
            raise RolloutError(f"fit: non-finite loss or gradient at iteration {it} (loss {loss})")
        history.append({"iteration": it, "loss": loss,
                        "theta": jax.tree_util.tree_map(lambda a: np.asarray(a).tolist(), theta)})
        if callback is not None:
            callback(it, loss, theta)
        if it == iterations or (tol_loss is not None and loss < tol_loss):
            stopped = "iterations" if it == iterations else "tol_loss"
            break
        n_trials = len(trials)
        current["nbrs"] = nbrs
        updates, new_state = update(grad, opt_state, theta, jnp.asarray(loss, dtype=dtype))
        jax.block_until_ready(updates)
        evaluations += len(trials) - n_trials
        overflowed = any(trials[n_trials:])
        if overflowed:
            # a trial overflowed the list (the line search saw inf there and stepped shorter): more room for
            # the next iterations, a bounded number of times
            if grown == MAX_REALLOCATIONS:
                raise RolloutError(f"fit: the line search's trials overflowed the neighbour list at iteration {it} "
                                   f"after {MAX_REALLOCATIONS} reallocations; pass a larger extra_capacity "
                                   f"(now {extra_capacity})")
            grown += 1
            nbrs = reallocate(theta, current["overflowed"], grown)
        reuse = stored(new_state)
        if reuse is not None and not finite(*reuse):
            reuse = None  # no finite trial (non-finite rollouts, a missed solver tolerance): evaluate anew
        if not overflowed and reuse is not None and float(reuse[0]) >= loss:
            stopped = "line_search"  # its accepted point does not lower the loss (its noise floor): theta kept
            break
        opt_state = new_state
        theta = jax.tree_util.tree_map(lambda a, u: a + u, theta, updates)
        leaves = zip(jax.tree_util.tree_leaves(theta), jax.tree_util.tree_leaves(updates))
        if not overflowed and all(bool(jnp.all(jnp.abs(u) <= 1e-10 * (1.0 + jnp.abs(a)))) for a, u in leaves):
            stopped = "converged"  # the optimiser no longer moves (and not because its trials overflowed)
            break
    return FitResult(theta=theta, history=history, nbrs=nbrs, wall_time_s=_time.perf_counter() - t0,
                     evaluations=evaluations, stopped=stopped)
