"""inverse.fit's loop on a stand-in rollout (no SPH: a 1-D loss whose 'rollout' overflows its
'neighbour list' where theta leaves the list's reach), so the loop's rules are checked in seconds:
the line search's value and gradient are reused, a trial that overflows makes the list grow and the
update run again, trials that never fit the list end in a clear error."""
import equinox as eqx
import jax
import jax.numpy as jnp
import optax
import pytest

from vsph_jax import inverse
from vsph_jax.neighbors import slot_growth
from vsph_jax.rollout import RolloutError


class Nbrs(eqx.Module):
    idx: jax.Array  # (1, K): the capacity K is all that matters here


class Search:
    base = 4

    def allocate(self, position, extra_capacity=0):
        return Nbrs(idx=jnp.zeros((1, self.base + extra_capacity), jnp.int32))

    def reallocate(self, position, overflowed, tries):
        # the slots grow as NeighborSearch.reallocate's do (from the list that ran out); fit must pass that list
        assert isinstance(overflowed, Nbrs) and tries >= 1, (overflowed, tries)
        slots = overflowed.idx.shape[1]
        return self.allocate(position, extra_capacity=slots - self.base + slot_growth(slots, tries))


class State(eqx.Module):
    position: jax.Array


class Traj(eqx.Module):
    state: State
    nbrs: Nbrs
    value: jax.Array
    overflow: jax.Array
    nonfinite: jax.Array
    solver_failed: jax.Array
    stats: object = None  # read by rollout.check only where a flag is set


def make_rollout(reach_of, executions, nan_above=None):
    """The 'rollout' of theta: value (x - 3)^2 + (x - 3)^4 / 4 (L-BFGS needs a few iterations), an
    overflow where x is beyond ``reach_of(K)`` for a list of K slots, NaN above ``nan_above``.
    Every execution (the loop's evaluations and the line search's trials) is counted on the host."""

    def rollout_fn(state, nbrs, system, dt):
        x = state.position[0, 0]
        jax.debug.callback(lambda: executions.append(1))
        value = (x - 3.0) ** 2 + 0.25 * (x - 3.0) ** 4
        if nan_above is not None:
            value = jnp.where(x > nan_above, jnp.nan, value)
        return Traj(state=state, nbrs=nbrs, value=value, overflow=x > reach_of(nbrs.idx.shape[1]),
                    nonfinite=~jnp.isfinite(value), solver_failed=jnp.zeros((), bool))

    return rollout_fn


def run_fit(rollout_fn, iterations=30):
    return inverse.fit(rollout_fn, lambda th, s, sy: (State(position=th * jnp.ones((1, 1))), sy),
                       lambda traj, th: traj.value, jnp.asarray(0.0), State(position=jnp.zeros((1, 1))), None, 1.0,
                       Search(), optax.lbfgs(), iterations, tol_loss=1e-20)


def test_fit_reuses_the_line_search_value_and_gradient():
    executions = []
    result = run_fit(make_rollout(lambda k: jnp.inf, executions))
    assert abs(float(result.theta) - 3.0) < 1e-6, result.history[-1]
    updates = len(result.history) - 1
    assert updates >= 3
    # evaluating anew after each update would cost at least one trial and one evaluation an update
    assert len(executions) == result.evaluations < 1 + 2 * updates, (len(executions), updates)


def test_fit_grows_the_list_when_a_trial_overflows():
    """The list of 4 slots reaches x = 0.5 from the start x = 0; the optimum 3 needs 7 slots. The line
    search's first trial overshoots the reach: the list grows and the fit still ends at 3 (a line
    search kept inside the first list would stop at 0.5)."""
    executions = []
    result = run_fit(make_rollout(lambda k: k - 4 + 0.5, executions))
    assert abs(float(result.theta) - 3.0) < 1e-6, result.history
    assert result.nbrs.idx.shape[1] >= 7


def test_fit_line_search_skips_non_finite_trials():
    executions = []
    result = run_fit(make_rollout(lambda k: jnp.inf, executions, nan_above=4.0))
    assert abs(float(result.theta) - 3.0) < 1e-6, result.history


def test_fit_raises_when_the_trials_never_fit_the_list():
    with pytest.raises(RolloutError, match="trials overflowed the neighbour list at iteration .* after 4 reallocations; pass a larger extra_capacity"):
        run_fit(make_rollout(lambda k: 0.1, []))


def test_fit_stops_when_the_line_search_finds_no_decrease():
    """A loss with a noise floor (the value of (x - 3)^2 + (x - 3)^4 / 4 plus 1e-2 (1.5 + sin(1e7 x)), the gradient of the smooth
    part only, as a loose CG tolerance makes a projection loss): near the optimum no step lowers it for
    sure, the line search says so and the fit stops there, rather than spend 20 trials an iteration."""
    executions = []

    def rollout_fn(state, nbrs, system, dt):
        x = state.position[0, 0]
        jax.debug.callback(lambda: executions.append(1))
        value = (x - 3.0) ** 2 + 0.25 * (x - 3.0) ** 4 + 1e-2 * jax.lax.stop_gradient(1.5 + jnp.sin(1e7 * x))
        return Traj(state=state, nbrs=nbrs, value=value, overflow=jnp.zeros((), bool), nonfinite=~jnp.isfinite(value),
                    solver_failed=jnp.zeros((), bool))

    result = run_fit(rollout_fn)
    assert result.stopped == "line_search", (result.stopped, result.history)
    assert abs(float(result.theta) - 3.0) < 0.2, result.history
    assert len(result.history) < 30 and len(executions) == result.evaluations
    assert run_fit(make_rollout(lambda k: jnp.inf, [])).stopped in ("tol_loss", "converged")
