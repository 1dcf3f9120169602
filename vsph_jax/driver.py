r"""The run driver: chunks of jitted steps, neighbour-list overflow, faults, frames.

Contract:
    * A run is a sequence of equal chunks of ``lax.scan`` steps. After every chunk the
      stacked :class:`~vsph_jax.diagnostics.StepStats` are checked on the host.
    * Neighbour-list overflow (``did_buffer_overflow``) is never ignored: the list is
      reallocated from the chunk's *initial* positions with more capacity and the chunk
      is redone from its initial state, so the result equals a run that was allocated
      large from the start (``tests/test_explicit.py``).
    * Non-finite values and particles leaving the domain raise :class:`SimulationError`
      with the step, time and particle; the last good state is attached to the error
      (and written by the CLI before it exits).
    * The time step is adjusted down so that a whole number of equal chunks reaches
      ``t_end`` and every frame interval, so a run compiles its chunk once.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .diagnostics import reduce_stats
from .explicit import central_difference
from .lagrangian import System, density, pressure
from .neighbors import NeighborSearch, format_of, neighbor_search, pairs_of
from .particles import State
from .scenes import Setup

__all__ = ["SimulationError", "RunResult", "simulate", "plan_steps", "METHODS"]

METHODS = ("wcsph", "isph")
MAX_REALLOCATIONS = 4  # per chunk; jax-md's extra capacity also grows the cell list, so unbounded growth can exhaust memory


class SimulationError(RuntimeError):
    """A run failed; ``reason``, ``step``, ``time``, ``particle`` and ``last_good_state`` say how."""

    def __init__(self, reason, step, time, particle=None, last_good_state=None, summary=None):
        where = f" (particle {particle})" if particle is not None else ""
        super().__init__(f"{reason} at step {step}, t = {time:.6g}{where}")
        self.reason = reason
        self.step = step
        self.time = time
        self.particle = particle
        self.last_good_state = last_good_state
        self.summary = summary


@dataclass
class RunResult:
    state: State
    nbrs: object
    summary: dict
    history: list = field(default_factory=list)


def plan_steps(t_end: float, dt_max: float, frame_interval: float | None, max_chunk: int = 400):
    """(dt, steps per chunk, chunks per frame, number of frames) with dt <= dt_max."""
    if frame_interval is None or frame_interval >= t_end:
        frame_interval = t_end
    n_frames = max(1, int(math.ceil(t_end / frame_interval - 1e-9)))
    steps_per_frame = int(math.ceil(t_end / n_frames / dt_max - 1e-9))
    chunks_per_frame = int(math.ceil(steps_per_frame / max_chunk))
    chunk = int(math.ceil(steps_per_frame / chunks_per_frame))
    dt = t_end / (n_frames * chunks_per_frame * chunk)
    return dt, chunk, chunks_per_frame, n_frames


def make_step(method: str, search: NeighborSearch, projection_options: dict | None = None):
    """(pressure initialiser or None, step function) for a method."""
    if method == "wcsph":
        return None, central_difference(search)[1]
    if method == "isph":
        from .projection import fractional_step

        return fractional_step(search, **(projection_options or {}))
    raise ValueError(f"method={method!r} is not known; allowed: {METHODS}")


def chunk_function(step_fn, n_steps: int):
    """A jitted function running ``n_steps`` steps by ``lax.scan``; returns stacked stats."""

    def chunk(state, nbrs, system, dt):
        def body(carry, _):
            s, nb = carry
            s, nb, stats = step_fn(s, nb, system, dt)
            return (s, nb), stats

        (state, nbrs), stats = jax.lax.scan(body, (state, nbrs), None, length=n_steps)
        return state, nbrs, stats

    return jax.jit(chunk)


def _first_bad(state: State, system: System):
    pos, vel = np.asarray(state.position), np.asarray(state.velocity)
    bad = ~np.all(np.isfinite(pos), axis=-1) | ~np.all(np.isfinite(vel), axis=-1)
    outside = ~np.asarray(system.space.inside(state.position))
    for mask in (bad, outside):
        if mask.any():
            return int(np.argmax(mask))
    return None


def frame_data(state: State, nbrs, system: System, method: str) -> dict:
    """Host arrays for one output frame; density is evaluated at the frame's positions."""
    rho = _frame_density(state.position, nbrs, system)
    p = pressure(rho, system) if method == "wcsph" else state.pressure  # projection: P at t_n
    return {
        "position": np.asarray(state.position),
        "velocity": np.asarray(state.velocity),
        "density": np.asarray(rho),
        "pressure": np.asarray(p),
        "kind": np.asarray(system.particles.kind),
        "time": np.asarray(state.time),
    }


@jax.jit
def _frame_density(position, nbrs, system):
    return density(position, system, pairs_of(nbrs))


def simulate(
    setup: Setup,
    method: str = "wcsph",
    t_end: float | None = None,
    frame_interval: float | None = None,
    neighbor_format: str = "sparse",
    nbrs=None,
    on_frame=None,
    progress: bool = False,
    max_chunk: int = 400,
    state: State | None = None,
    system: System | None = None,
    projection_options: dict | None = None,
) -> RunResult:
    """Run a built scene to ``t_end``.

    Args:
        setup: from :func:`vsph_jax.scenes.build`.
        method: ``"wcsph"`` (explicit, eq. 10) or ``"isph"`` (the projection).
        t_end, frame_interval: override the scene's.
        neighbor_format: ``"dense"`` or ``"sparse"``.
        nbrs: an already allocated neighbour list (e.g. a deliberately small one); its
            format then overrides ``neighbor_format``.
        on_frame: ``callback(index, frame_dict)`` at t = 0 and every frame interval.
        progress: show a progress bar (simulated time, steps/s, max |v|).
        state, system: start from these instead of the setup's.
        projection_options: keyword arguments of :func:`vsph_jax.projection.fractional_step`
            (solver, constraint, free_surface_threshold) for ``method="isph"``.
    """
    scene = setup.scene
    t_end = scene.t_end if t_end is None else float(t_end)
    frame_interval = scene.frame_interval if frame_interval is None else frame_interval
    state = setup.state if state is None else state
    system = setup.system if system is None else system
    if nbrs is not None:
        neighbor_format = format_of(nbrs)
    search = neighbor_search(system.space, setup.cutoff, setup.skin, format=neighbor_format)
    if method == "isph":
        from .projection import check_model

        check_model(system)  # before any work
    pressure_init, step_fn = make_step(method, search, projection_options)
    dt, chunk, chunks_per_frame, n_frames = plan_steps(t_end, setup.dt, frame_interval, max_chunk)
    chunk_fn = chunk_function(step_fn, chunk)
    dt_arr = jnp.asarray(dt, state.position.dtype)

    wall_start = _time.perf_counter()
    if nbrs is None:
        nbrs = search.allocate(state.position)
    reallocations = 0
    compile_time = 0.0
    if pressure_init is not None and int(state.step) == 0:
        state, info = jax.jit(pressure_init)(state, nbrs, system, dt_arr)
        if not bool(info.converged):
            raise SimulationError(f"initial pressure solve did not converge (relative residual "
                                  f"{float(info.residual):.3g})", 0, float(state.time), last_good_state=state)
    compiled = {}
    history = []
    frame_index = 0
    if on_frame is not None:
        on_frame(frame_index, frame_data(state, nbrs, system, method))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=t_end, unit="s", unit_scale=False, bar_format="{l_bar}{bar}| t={n:.3f}/{total:.3f} s [{elapsed}<{remaining}{postfix}]")
    total_chunks = n_frames * chunks_per_frame
    max_speed = 0.0
    max_compression = -math.inf
    energy_first = None
    volume_first = None
    steps_done = 0
    run_time = 0.0
    try:
        for k in range(total_chunks):
            retries = 0
            while True:
                key = jax.tree_util.tree_structure(nbrs), tuple(np.shape(nbrs.idx))
                if key not in compiled:
                    t0 = _time.perf_counter()
                    compiled[key] = chunk_fn.lower(state, nbrs, system, dt_arr).compile()
                    compile_time += _time.perf_counter() - t0
                t0 = _time.perf_counter()
                new_state, new_nbrs, stats = compiled[key](state, nbrs, system, dt_arr)
                jax.block_until_ready(new_state.position)
                run_time += _time.perf_counter() - t0
                if not bool(jnp.any(stats.overflow)):
                    break
                reallocations += 1
                retries += 1
                if retries > MAX_REALLOCATIONS:
                    raise SimulationError(
                        f"neighbour list still overflows after {MAX_REALLOCATIONS} reallocations of the same chunk "
                        f"(capacity {int(np.shape(nbrs.idx)[-1])})", int(state.step), float(state.time),
                        last_good_state=state)
                grow = retries * max(4, int(np.shape(nbrs.idx)[-1]) // 4)
                nbrs = search.allocate(state.position, extra_capacity=grow)
            summary_chunk = reduce_stats(stats)
            if summary_chunk["nonfinite"] or summary_chunk["escaped"] or summary_chunk["solver_failed"]:
                nonfinite, escaped = np.asarray(stats.nonfinite), np.asarray(stats.escaped)
                failed = np.asarray(stats.solver_failed)
                first = int(np.argmax(nonfinite | escaped | failed))
                if nonfinite[first]:
                    reason = "non-finite position or velocity"
                elif escaped[first]:
                    reason = "particle left the domain"
                else:
                    reason = (f"pressure solve did not converge (relative residual "
                              f"{float(np.asarray(stats.solver_residual)[first]):.3g})")
                # re-run up to the failing step to name the particle
                bad_state = _replay(step_fn, state, nbrs, system, dt_arr, first + 1)
                raise SimulationError(reason, int(state.step) + first + 1, float(state.time) + (first + 1) * dt,
                                      particle=_first_bad(bad_state, system), last_good_state=state)
            if energy_first is None:
                energy_first = float(stats.energy[0])
                volume_first = float(stats.volume[0])
            state, nbrs = new_state, new_nbrs
            steps_done += chunk
            max_speed = max(max_speed, summary_chunk["max_speed"])
            max_compression = max(max_compression, summary_chunk["max_compression"])
            history.append({"time": float(state.time), **summary_chunk})
            if bar is not None:
                bar.update(float(state.time) - bar.n)
                bar.set_postfix_str(f"{steps_done / max(run_time, 1e-9):.0f} steps/s, max|v|={summary_chunk['max_speed']:.3g}")
            if (k + 1) % chunks_per_frame == 0:
                frame_index += 1
                if on_frame is not None:
                    on_frame(frame_index, frame_data(state, nbrs, system, method))
    finally:
        if bar is not None:
            bar.close()
    wall = _time.perf_counter() - wall_start
    summary = {
        "scene": scene.name,
        "method": method,
        "dimension": scene.dim,
        "particles": {"fluid": setup.n_fluid, "wall": setup.n_wall, "total": setup.n_fluid + setup.n_wall},
        "steps": steps_done,
        "dt": dt,
        "dt_limits": setup.dt_limits,
        "t_end": t_end,
        "frames": frame_index + 1,
        "wall_time_s": wall,
        "compile_time_s": compile_time,
        "run_time_s": run_time,
        "steps_per_s": steps_done / max(run_time, 1e-12),
        "neighbor": {"format": neighbor_format, "capacity": int(np.shape(nbrs.idx)[-1]),
                     "reallocations": reallocations, "skin": setup.skin, "cutoff": setup.cutoff},
        "diagnostics": {
            "max_speed": max_speed,
            "max_compression": max_compression,
            "energy_initial": energy_first,
            "energy_final": history[-1]["energy_last"] if history else None,
            "volume_initial": volume_first,
            "volume_final": history[-1]["volume_last"] if history else None,
            "solver_residual_max": max((h["solver_residual_max"] for h in history), default=None),
        },
        "status": "ok",
    }
    return RunResult(state=state, nbrs=nbrs, summary=summary, history=history)


def _replay(step_fn, state, nbrs, system, dt, n):
    for _ in range(n):
        state, nbrs, _ = jax.jit(step_fn)(state, nbrs, system, dt)
    return state
