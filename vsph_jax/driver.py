r"""The run driver: chunks of jitted steps, neighbour-list overflow, faults, frames, checkpoints.

Contract:
    * A run is a sequence of equal chunks of ``lax.scan`` steps. After every chunk the
      stacked :class:`~vsph_jax.diagnostics.StepStats` and
      :class:`~vsph_jax.diagnostics.Fault` values are checked on the host.
    * Neighbour-list overflow (``did_buffer_overflow``) is never ignored: the list is
      reallocated from the chunk's *initial* positions with more capacity (what ran out grows:
      :meth:`~vsph_jax.neighbors.NeighborSearch.reallocate`) and the chunk
      is redone from its initial state, so the result equals a run that was allocated
      large from the start (``tests/test_explicit.py``). Each reallocation is logged (logger
      ``vsph_jax``, level WARNING) and counted in the summary; a chunk that still
      overflows after :data:`MAX_REALLOCATIONS` fails the run.
    * Faults (:data:`~vsph_jax.diagnostics.FAULTS`: non-finite values, a particle outside
      the domain, a fluid particle across a wall, the pressure solve not converging, the
      density error beyond ``density_tolerance``) raise :class:`SimulationError` with the
      step, time, particle and value. A step's density error is that of the state it starts from; each chunk
      ends by measuring its final state's (:func:`chunk_function`), so every state a chunk makes is checked
      within it. The state at the start of the failing chunk (the last
      good state), its frame, a checkpoint of it and the summary so far are attached (the
      CLI writes them before it exits).
    * With ``adaptive=True`` (meant for the projection, whose dt is not bound by the sound
      speed; the explicit scheme accepts it too) a chunk with a fault is redone from its
      initial state as two chunks of half the time step, then four of a quarter, up to
      ``max_halvings`` times; every chunk starts again from the planned dt, so chunk ends,
      frames and ``t_end`` stay where the plan put them. Retries are counted in the summary.
    * With ``cfl=C`` the time step follows the flow's speed: the planned dt is a ceiling, and each
      chunk runs as m equal sub-chunks at dt / m (the same compiled chunk, so nothing recompiles and
      chunk ends, frames and ``t_end`` stay where the plan put them), m the smallest integer with
      (dt / m) max|v| <= C h, max|v| the largest fluid speed of the chunk before (of the initial
      state for the first), and dt / m within the scene's other limits (viscous, body force; for
      the explicit scheme the acoustic one). A fault with ``adaptive=True`` then doubles m. The
      speed of the chunk before is a prediction: a chunk whose flow speeds up (an impact) runs at
      a CFL number above C, which is what the adaptive halving is for. Give a large planned dt
      (``vsph run --cfl`` plans with the frame interval).
    * The time step is adjusted down so that a whole number of equal chunks reaches
      ``t_end`` and every frame interval, so a run compiles its chunk once.
    * Every ``checkpoint_every`` chunks ``on_checkpoint`` receives a
      :class:`~vsph_jax.checkpoint.Checkpoint`; ``simulate(..., resume=checkpoint)``
      continues it with the saved plan and neighbour list, bit for bit.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time as _time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .checkpoint import Checkpoint, CheckpointError
from .diagnostics import DENSITY_TOLERANCE, FAULTS, FaultCheck, close_chunk, reduce_stats
from .explicit import central_difference
from .lagrangian import System, density, pressure
from .neighbors import FORMATS, NeighborSearch, did_overflow, format_of, overflow_reason, pairs_of, restore, snapshot
from .particles import State
from .scenes import METHODS, Setup, scene_to_dict

__all__ = ["SimulationError", "RunResult", "simulate", "plan_steps", "METHODS", "run_config"]

MAX_REALLOCATIONS = 4  # per chunk; each grows the list (NeighborSearch.reallocate): unbounded growth could exhaust memory
log = logging.getLogger("vsph_jax")


class SimulationError(RuntimeError):
    """A run failed.

    Attributes:
        reason: what went wrong (one of :data:`~vsph_jax.diagnostics.FAULTS`, or the
            neighbour list or the initial pressure solve).
        step, time: the step whose statistics show the fault, and its time.
        particle: the particle concerned, or ``None``.
        value: the offending value (density error, solver residual), or ``None``.
        last_good_state: the state at the start of the failing chunk.
        last_good_frame: :func:`frame_data` of that state (``None`` before the first step).
        checkpoint: a :class:`~vsph_jax.checkpoint.Checkpoint` of that state (or ``None``).
        summary: the run summary up to the last good state, ``status = "failed"``.
    """

    def __init__(self, reason, step, time, particle=None, last_good_state=None, summary=None, value=None,
                 last_good_frame=None, checkpoint=None):
        where = f" (particle {particle})" if particle is not None else ""
        super().__init__(f"{reason} at step {step}, t = {time:.6g}{where}")
        self.reason = reason
        self.step = step
        self.time = time
        self.particle = particle
        self.value = value
        self.last_good_state = last_good_state
        self.last_good_frame = last_good_frame
        self.checkpoint = checkpoint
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


def make_step(method: str, search: NeighborSearch, projection_options: dict | None = None,
              adjoint: str = "autodiff"):
    """(pressure initialiser or None, step function) for a method; ``adjoint``: see
    :func:`~vsph_jax.explicit.central_difference` (the explicit step only)."""
    if method == "wcsph":
        return None, central_difference(search, adjoint=adjoint)[1]
    if method == "isph":
        if adjoint != "autodiff":
            raise ValueError(f"make_step: adjoint={adjoint!r} is offered for method='wcsph' only, not 'isph'")
        from .projection import fractional_step

        return fractional_step(search, **(projection_options or {}))
    raise ValueError(f"method={method!r} is not known; allowed: {METHODS}")


def reverse_mode_step(method: str, search: NeighborSearch, projection_options: dict | None = None):
    """``(init_fn, step_fn, gradient)`` for rollouts differentiated in reverse mode (fits, losses):
    the explicit step with its symmetric adjoint and a :class:`~vsph_jax.rollout.Plain` rollout (it
    stores about one state a step and recomputes nothing: README, "Gradient cost and memory"), the
    projection with :class:`~vsph_jax.rollout.Checkpointed` blocks of about sqrt(n) steps (its CG
    steps store more) that keep the forward solves (``save_solves``: the backward pass runs no forward CG).
    Forward mode (``jax.jvp``) needs :func:`make_step`'s default adjoint."""
    from . import rollout

    if method == "wcsph":
        return (*make_step(method, search, projection_options, adjoint="symmetric"), rollout.Plain())
    return (*make_step(method, search, projection_options), rollout.Checkpointed.sqrt(save_solves=True))


def chunk_function(step_fn, n_steps: int, check: FaultCheck | None = None, search: NeighborSearch | None = None):
    """A jitted ``chunk(state, nbrs, system, dt[, check])`` running ``n_steps`` steps by
    ``lax.scan``; returns the state, the list and the stacked stats (and, given a
    :class:`FaultCheck`, the stacked :class:`~vsph_jax.diagnostics.Fault` of every step).
    The check is an argument, so changing its tolerance does not recompile.

    With ``search`` (the run's) a checked chunk ends by updating the list at its final state and measuring the
    density there (:func:`~vsph_jax.diagnostics.close_chunk`): every state the chunk makes is checked within it,
    and the list it returns holds the pairs of its final state (a frame's densities; a list without a skin is
    then not rebuilt again by the next step: :meth:`~vsph_jax.neighbors.NeighborSearch.update`). With particle
    shifting the density checked is that of the final state shifted (:func:`_density_as_stepped_from`)."""

    def chunk(state, nbrs, system, dt, check=None):
        def body(carry, _):
            s, nb = carry
            s, nb, stats = step_fn(s, nb, system, dt)
            out = stats if check is None else (stats, check(s, stats, system))
            return (s, nb), out

        (state, nbrs), out = jax.lax.scan(body, (state, nbrs), None, length=n_steps)
        if check is not None and search is not None:
            nbrs = search.update(state.position, nbrs)
            rho, nbrs = _density_as_stepped_from(state, nbrs, system, dt, search)
            out = close_chunk(*out, rho, system, check, did_overflow(nbrs))
        return state, nbrs, out

    return jax.jit(chunk)


def _density_as_stepped_from(state: State, nbrs, system: System, dt, search: NeighborSearch):
    """The density that the next step's stats would measure at ``state`` (``nbrs`` updated there), and ``nbrs``
    with the error bits of the list update that density needed.

    A step's ``max_compression`` is that of the configuration it works on. With particle shifting
    (``system.model.shifting``, both schemes) a step first shifts the state it is given and then measures the density
    at the shifted positions (:mod:`vsph_jax.shifting`), so the closing check of a chunk shifts the final state as
    the next step would and measures there. The shift is discarded (the next step makes it again); the list's update
    for it is too, but not its error bits: they go onto the list returned, so that an overflow there (the cell list's,
    say) grows what ran out when the driver reallocates (:meth:`~vsph_jax.neighbors.NeighborSearch.reallocate` reads
    them). The shift is this chunk's ``dt``'s: with ``shifting_scale = "speed"``, whose shift grows with dt, the next
    chunk may shift more or less (after a halving it starts again from the planned dt; with ``cfl`` its dt follows the
    speed), so the check is that of the next step at this chunk's dt. Measured unshifted, the record's Taylor-Green
    run (50 x 50, the projection's standard form, shifting 0.8 at the speed scale) stopped at t = 0.2 on a compression
    of 6.9 % at the end of its second frame chunk, which the shift brings to 4.5 % before the next step's solve
    (2026-12-23, thirty-first session); the run had reached t = 2 (max-speed error 2.7 %) before each chunk checked
    its final state. The shift and the second density cost: that run with the
    speed-adaptive step (``cfl = 0.5``, so chunks of one step, 120 steps), five pairs in turn against the code before
    any closing check, 1.05-1.42 of its run time, median 1.07. Without shifting it is the density at the final
    state."""
    pairs = pairs_of(nbrs)
    rho = density(state.position, system, pairs)
    shifting = system.model.shifting
    if shifting is None:
        return rho, nbrs
    x, _ = shifting(state.position, state.velocity, rho, system, pairs, dt)
    shifted = search.update(x, nbrs)  # only for this density: the list returned holds the final state's pairs
    # error bits stay set through an update, so the copy's hold those of nbrs too
    return density(x, system, pairs_of(shifted)), dataclasses.replace(nbrs, error=shifted.error)


def frame_data(state: State, nbrs, system: System, method: str, dt=0.0) -> dict:
    r"""Host arrays for one output frame; density is evaluated at the frame's positions, with ``nbrs`` (which must
    hold their pairs: the driver's chunks return a list updated at their final state, ``chunk_function``). With
    particle shifting a frame holds the state before the next step's shift, while a run's compression figures (step
    stats, faults, the summary) are those of the shifted states the steps solve on (``_density_as_stepped_from``):
    the Taylor-Green record's frame at t = 0.2 s holds 6.9 %, its stats 4.5 %.

    ``velocity`` is the state's: for fluid particles the staggered :math:`v^{n-1/2}` of both schemes, the
    mean velocity of the last step, which belongs to its midpoint :math:`x^n - \tfrac{\Delta t}{2} v^{n-1/2}`
    rather than to :math:`x^n`; ``dt`` is that step's length (0 for the initial state, whose velocity is the
    given field at :math:`x^0`), so that a comparison with a field known in space can be made where the
    velocity lives (:func:`vsph_jax.scenes.taylor_green_errors`)."""
    rho = _frame_density(state.position, nbrs, system)
    p = pressure(rho, system) if method == "wcsph" else state.pressure  # projection: P at t_n
    return {
        "position": np.asarray(state.position),
        "velocity": np.asarray(state.velocity),
        "density": np.asarray(rho),
        "pressure": np.asarray(p),
        "kind": np.asarray(system.particles.kind),
        "time": np.asarray(state.time),
        "dt": np.asarray(dt, np.float64),
    }


@jax.jit
def _frame_density(position, nbrs, system):
    return density(position, system, pairs_of(nbrs))


def run_config(setup: Setup, method: str, t_end: float, frame_interval, neighbor_format: str, max_chunk: int,
               density_tolerance: float, adaptive: bool, max_halvings: int, custom_system: bool = False,
               projection_options: dict | None = None, cfl: float | None = None) -> dict:
    """The identity of a run (JSON-compatible): what a checkpoint must match to be resumed.

    A run given its own ``system`` (not the setup's) is marked, since a resume rebuilds the
    system from the setup; projection options are recorded by their ``repr``; ``cfl`` only when set.
    """
    config = {
        "custom_system": bool(custom_system),
        "projection_options": None if not projection_options else repr(sorted(projection_options.items())),
        "scene": scene_to_dict(setup.scene),
        "method": method,
        "dtype": str(np.dtype(setup.state.position.dtype)),
        "neighbor_format": neighbor_format,
        "t_end": float(t_end),
        "frame_interval": None if frame_interval is None else float(frame_interval),
        "max_chunk": int(max_chunk),
        "density_tolerance": float(density_tolerance),
        "adaptive": bool(adaptive),
        "max_halvings": int(max_halvings),
    }
    if cfl is not None:
        config["cfl"] = float(cfl)
    return config


def _state_from(data: dict) -> State:
    return State(**{k: None if v is None else jnp.asarray(v) for k, v in data.items()})


def _host_state(state: State) -> dict:
    return {f.name: None if getattr(state, f.name) is None else np.asarray(getattr(state, f.name))
            for f in dataclasses.fields(state)}


# Measured (README, "Benchmarks"): the dense list for both. The explicit step was ~1.3x faster with the
# sparse list on 2026-12-13; after the dense path's contractions and compiled rebuild and allocation, on
# 2026-12-17 the default dam break ran 0.58-0.69 of sparse's run time (three pairs in turn) and the periodic
# box at 10^5 particles 0.69-0.77 of its step time (10^4: 0.82-1.15, two runs). The projection's CG applies the
# linearised operator ~13 times a step and is ~1.6x faster with the dense list (gathers).
DEFAULT_FORMAT = {"wcsph": "dense", "isph": "dense"}


def speed_free_limit(setup: Setup, method: str) -> float:
    """The smallest of the setup's limits on dt that do not depend on the flow's speed (viscous, body force; the
    acoustic one too for the explicit scheme, whose sound speed is fixed), ``inf`` if none: what bounds a
    speed-adaptive step (``simulate(cfl=...)``) besides the speed."""
    skip = ("advective", "acoustic") if method == "isph" else ("advective",)
    return min((v for k, v in setup.dt_limits.items() if v is not None and k not in skip), default=math.inf)


def _rebuilt_every_step(setup: Setup, system: System, cfl: float | None, projection_options: dict, dt: float) -> bool:
    """Whether a projection run at the speed-adaptive step ``cfl`` would rebuild its list at almost every step, so
    that it runs better without a skin (``simulate`` then replaces the setup's skin by 0, for a dense list, and records
    ``neighbor_skin = 0`` in the run's configuration, so that a checkpoint resumes only so). ``dt``: the run's planned
    step (``plan_steps``), the ceiling of the speed-adaptive one.

    A list with a skin is rebuilt once some particle has moved ``skin / 2``; a step at the advective limit moves the
    fastest one ``cfl h`` (at most: the speed-free limits and the planned dt bound a step too, which at the scene's
    reference speed moves ``U dt``), so from ``min(cfl h, U dt) >= skin / 2`` on (cfl >= 0.3 with the projection's
    default skin of 0.6 h, ``scenes.SKIN``, where U dt is larger: 3.1 h at SPlisHSPlasH's dam break, 0.46 h in the
    Taylor-Green record's viscous step, 0.33 h in the Re = 100 cavity; 2e-4 h in Poiseuille's start-up, which keeps its
    skin) every such step rebuilds, and then also selects the pairs within the support from the list
    (``projection.step_pairs``). Without a skin the list is those pairs: one compaction a step instead of two, over
    the candidates of cells 2 h wide instead of 2.6 h (144 against 180 at SPlisHSPlasH's dam break). Measured
    (2026-12-23, float32, SPlisHSPlasH's dam break to t = 1 s, standard form, ``cfl`` with ``adaptive``, a fresh
    process each, in turn; run time without / with the skin): through this rule, cfl 0.7 / 0.75 / 0.8, one pair
    each, 0.81 / 0.92 / 0.84 (6.60 / 6.29 / 5.52 s against 8.12 / 6.87 / 6.58 s); with the scene's ``skin = 0``
    (a smaller margin of the box, so other round-off), cfl 0.75, six pairs, 0.72-0.99, median 0.88, cfl 0.5,
    three pairs, median 0.885. The fronts within 0.02 m at t = 0.3, 0.6, 0.9, 1 s. (Through this rule the cfl 0.75
    and 0.8 runs first failed at the far-wall impact, t = 0.88 s: the chunk's last step compressed a particle by
    13-15 % and the check saw it only in the next chunk, where halving could not help; fixed by the chunk's
    check of its final state, ``chunk_function``.) Not where the scene sets its ``skin`` (the user's choice
    stands), nor for the position level, which needs a skin (``scenes.build`` refuses ``skin = 0`` there), nor
    with a caller's own list, nor with particle shifting: a step moves its particles twice then (the shift, then the
    step), and a list without a skin would be rebuilt at both and at each chunk's closing check of the shifted final
    state (``_density_as_stepped_from``): in chunks of one step (``cfl``) three compactions a step against at most one
    and the support's selection
    (the Taylor-Green record with ``cfl = 0.5``, 120 steps, two pairs in turn: with the scene's ``skin = 0`` 3.26 /
    3.95 s against 2.09 / 2.67 s with the skin)."""
    if cfl is None or setup.scene.skin is not None or not setup.skin > 0 or system.model.shifting is not None:
        return False
    if projection_options.get("constraint", "velocity") == "position":
        return False
    # a step's reach: cfl h at the advective limit, less where the limits that do not depend on the speed (viscous,
    # body force; and the planned dt, the ceiling) keep the step short for the scene's reference speed: a slow, viscous
    # flow (Poiseuille: 2e-4 h a step) would rebuild a list without a skin at every step for nothing
    step = min(dt, speed_free_limit(setup, "isph"))
    speed = float(setup.scene.reference_speed)
    reach = cfl * float(system.model.h)
    if speed > 0:
        reach = min(reach, speed * step)
    return reach >= 0.5 * setup.skin


def simulate(
    setup: Setup,
    method: str | None = None,
    t_end: float | None = None,
    frame_interval: float | None = None,
    neighbor_format: str | None = None,
    nbrs=None,
    on_frame=None,
    progress: bool = False,
    max_chunk: int = 400,
    state: State | None = None,
    system: System | None = None,
    projection_options: dict | None = None,
    density_tolerance: float | None = None,
    adaptive: bool = False,
    max_halvings: int = 4,
    checkpoint_every: int | None = None,
    on_checkpoint=None,
    resume: Checkpoint | None = None,
    on_chunk=None,
    energy_tolerance: float | None = None,
    cfl: float | None = None,
) -> RunResult:
    """Run a built scene to ``t_end``.

    Args:
        setup: from :func:`vsph_jax.scenes.build`.
        method: ``"wcsph"`` (explicit, eq. 10) or ``"isph"`` (the projection); None (default): the one the setup
            was built for (``scenes.build(..., method=...)``: its skin, volumetric term and capacities); another is
            refused.
        t_end, frame_interval: override the scene's.
        neighbor_format: ``"dense"`` or ``"sparse"``; default: the checkpoint's when resuming, else
            :data:`DEFAULT_FORMAT` of the method (dense for both: README, "Benchmarks").
        nbrs: an already allocated neighbour list (e.g. a deliberately small one); its
            format then overrides ``neighbor_format``.
        on_frame: ``callback(index, frame_dict)`` at t = 0 and every frame interval.
        on_chunk: ``callback(entry)`` after every accepted chunk with its summary (time, max speed,
            compression, volume, solver residual, ...; ``volume_initial`` too), so a caller keeps
            the history of a run that fails later.
        progress: show a progress bar (simulated time, steps/s, max |v|).
        state, system: start from these instead of the setup's.
        projection_options: keyword arguments of :func:`vsph_jax.projection.fractional_step`
            (solver, constraint, free_surface_threshold) for ``method="isph"``.
        density_tolerance: the largest allowed fluid compression max(rho/rho0 - 1);
            default :data:`~vsph_jax.diagnostics.DENSITY_TOLERANCE` of the method;
            ``math.inf`` turns the check off.
        adaptive: on a fault, redo the chunk with dt halved, up to ``max_halvings`` times
            (see the module docstring); meant for ``method="isph"``.
        checkpoint_every: call ``on_checkpoint(checkpoint)`` after every this many chunks
            (not after the last); a chunk is ``summary["chunk_steps"]`` steps.
        resume: a :class:`~vsph_jax.checkpoint.Checkpoint` of this run to continue from;
            its configuration must match (else :class:`~vsph_jax.checkpoint.CheckpointError`).
            A run started with its own ``system`` must be resumed with it again (the
            checkpoint records that one was given, not its values).
        energy_tolerance: fail when a step's total energy (``stats.energy``: kinetic plus
            potential, plus the elastic energy in the explicit scheme) exceeds the first step's
            E0 by more than this fraction of |E0|. Off (None) by default: a driven scene (a lid,
            a body force) gains energy legitimately; for a closed, dissipative one (the dam break,
            the Taylor-Green vortex) growth means the integration is unstable.
        cfl: follow the flow's speed: each chunk at the planned dt divided by the smallest integer
            that keeps (dt / m) max|v| <= cfl h (the speed of the chunk before) and the other limits
            (see the module docstring); the planned dt (``setup.dt``) is then the largest step.
            None (default): the planned dt throughout. A projection run whose ``cfl`` would move the fastest
            particle past half the list's skin each step runs without a skin, unless the scene sets one
            (:func:`_rebuilt_every_step`; ``summary["neighbor"]["skin"]`` says which ran).

    Raises:
        ValueError: bad arguments (before any work).
        CheckpointError: ``resume`` belongs to another run.
        SimulationError: a fault or an unrecoverable neighbour-list overflow.
    """
    scene = setup.scene
    method = setup.method if method is None else method
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not known; allowed: {METHODS}")
    t_end = scene.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end={t_end!r} is invalid; expected a finite number > 0")
    frame_interval = scene.frame_interval if frame_interval is None else frame_interval
    if not (isinstance(max_halvings, int) and max_halvings >= 1):
        raise ValueError(f"max_halvings={max_halvings!r} is invalid; expected an integer >= 1")
    if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int)
                                         or checkpoint_every < 1):
        raise ValueError(f"checkpoint_every={checkpoint_every!r} is invalid; expected an integer >= 1 (chunks)")
    if energy_tolerance is not None and (isinstance(energy_tolerance, bool) or not isinstance(
            energy_tolerance, (int, float)) or not energy_tolerance > 0):
        raise ValueError(f"energy_tolerance={energy_tolerance!r} is invalid; expected a number > 0 (None: off)")
    if cfl is not None and (isinstance(cfl, bool) or not isinstance(cfl, (int, float))
                            or not (math.isfinite(cfl) and cfl > 0)):
        raise ValueError(f"cfl={cfl!r} is invalid; expected a number > 0 (None: the planned dt throughout)")
    tolerance = DENSITY_TOLERANCE[method] if density_tolerance is None else density_tolerance
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not tolerance > 0:
        raise ValueError(f"density_tolerance={density_tolerance!r} is invalid; expected a number > 0 (inf: off)")
    if resume is not None and (state is not None or nbrs is not None):
        raise ValueError("resume restores the state and the neighbour list; do not pass state or nbrs")
    custom_system = system is not None and system is not setup.system
    state = setup.state if state is None else state
    system = setup.system if system is None else system
    if nbrs is not None:
        neighbor_format = format_of(nbrs)
    elif neighbor_format is None:
        # resuming: the checkpoint's format (one written while sparse was the explicit scheme's default resumes)
        saved = resume.config.get("neighbor_format") if resume is not None else None
        neighbor_format = saved if saved in FORMATS else DEFAULT_FORMAT.get(method, "dense")
    plan = plan_steps(t_end, setup.dt, frame_interval, max_chunk)
    # the scene's wall contact and projection form unless the caller chose otherwise
    merged_options = scene.projection_options | (projection_options or {}) if method == "isph" else projection_options
    skinless = (method == "isph" and nbrs is None and neighbor_format == "dense"
                and _rebuilt_every_step(setup, system, cfl, merged_options, plan[0]))
    config = run_config(setup, method, t_end, frame_interval, neighbor_format, max_chunk, float(tolerance), adaptive,
                        max_halvings, custom_system, projection_options, cfl)
    if energy_tolerance is not None:
        config["energy_tolerance"] = float(energy_tolerance)
    if skinless:  # its checkpoints hold a list without a skin: a resume must run without one too
        config["neighbor_skin"] = 0.0
    if resume is not None:
        resume.check_matches(config)  # first: a checkpoint of the other method says so in its own words
    if method != setup.method:
        raise ValueError(f"method={method!r}: the setup was built for method={setup.method!r} (its skin, volumetric "
                         f"term and neighbour capacities differ); build it with scenes.build(..., method={method!r})")
    if method == "isph":
        from .projection import check_model

        check_model(system)  # before any work
        projection_options = merged_options
    if skinless:
        setup = dataclasses.replace(setup, skin=0.0)  # see _rebuilt_every_step
    search = setup.neighbor_search(neighbor_format, space=system.space)
    pressure_init, step_fn = make_step(method, search, projection_options)
    dt, chunk, chunks_per_frame, n_frames = plan
    if resume is not None and list(plan) != resume.progress["plan"]:
        raise CheckpointError(f"checkpoint's chunk plan {resume.progress['plan']} differs from this run's {list(plan)}")
    chunk_fn = chunk_function(step_fn, chunk, search=search)
    dtype = state.position.dtype
    lower, upper, top = setup.wall_bounds()
    check = FaultCheck(density_tolerance=jnp.asarray(tolerance, dtype), wall_lower=jnp.asarray(lower, dtype),
                       wall_upper=jnp.asarray(upper, dtype), wall_top=jnp.asarray(top, dtype))

    wall_start = _time.perf_counter()
    counters = {"reallocations": 0, "retries": 0, "steps": 0, "chunks": 0, "frame": 0, "max_speed": 0.0,
                "max_compression": -math.inf, "energy_initial": None, "volume_initial": None, "checkpoints": 0,
                "speed_last": None, "dt_min": None, "dt_last": 0.0}
    history = []
    resumed_from = None
    if resume is not None:
        state = _state_from(resume.state)
        nbrs = restore(search, resume.neighbors)
        counters.update({k: v for k, v in resume.progress["counters"].items() if k in counters})
        history = [dict(h) for h in resume.progress["history"]]
        resumed_from = {"step": int(state.step), "time": float(state.time), "chunk": counters["chunks"]}
    elif nbrs is None:
        nbrs = search.allocate(state.position)
    timing = {"compile": 0.0, "run": 0.0}
    if pressure_init is not None and int(state.step) == 0:
        dt0 = jnp.asarray(dt, dtype)
        state, info = jax.jit(pressure_init)(state, nbrs, system, dt0)
        if not bool(info.converged):
            raise SimulationError(f"initial pressure solve did not converge (relative residual "
                                  f"{float(info.residual):.3g})", 0, float(state.time), last_good_state=state)
    compiled = {}
    if cfl is not None:
        # the speed-adaptive step: its least m from the limits that do not depend on the speed, once
        least_m = max(1, math.ceil(dt / speed_free_limit(setup, method) - 1e-9))
        smoothing = float(system.model.h)

    def sub_chunks(s) -> int:
        """How many sub-chunks of dt / m a chunk from ``s`` runs (1 without ``cfl``): see ``cfl``."""
        if cfl is None:
            return 1
        speed = counters["speed_last"]
        if speed is None:
            fluid = np.asarray(system.particles.fluid)
            speed = float(np.max(np.linalg.norm(np.asarray(s.velocity)[fluid], axis=-1), initial=0.0))
        return max(least_m, math.ceil(dt * speed / (cfl * smoothing) - 1e-9)) if speed > 0 else least_m

    def summary(status: str, final_nbrs) -> dict:
        wall = _time.perf_counter() - wall_start
        return {
            "scene": scene.name,
            "method": method,
            "dimension": scene.dim,
            "particles": {"fluid": setup.n_fluid, "wall": setup.n_wall, "total": setup.n_fluid + setup.n_wall},
            "steps": counters["steps"],
            "dt": dt,
            "dt_min": counters["dt_min"] if counters["dt_min"] is not None else dt,
            "cfl": cfl,
            "chunk_steps": chunk,
            "dt_limits": setup.dt_limits,
            "t_end": t_end,
            "frames": counters["frame"] + 1,
            "wall_time_s": wall,
            "compile_time_s": timing["compile"],
            "run_time_s": timing["run"],
            "steps_per_s": counters["steps"] / max(timing["run"], 1e-12),
            "neighbor": {"format": neighbor_format, "capacity": int(np.shape(final_nbrs.idx)[-1]),
                         "cell_capacity": final_nbrs.cell_list_capacity,
                         "reallocations": counters["reallocations"], "skin": setup.skin, "cutoff": setup.cutoff},
            "faults": {"density_tolerance": float(tolerance), "energy_tolerance": energy_tolerance, "adaptive": adaptive,
                       "adaptive_retries": counters["retries"]},
            "checkpoints": {"every_chunks": checkpoint_every, "written": counters["checkpoints"],
                            "resumed_from": resumed_from},
            "diagnostics": {
                "max_speed": counters["max_speed"],
                "max_compression": counters["max_compression"],
                "energy_initial": counters["energy_initial"],
                "energy_final": history[-1]["energy_last"] if history else None,
                "volume_initial": counters["volume_initial"],
                "volume_final": history[-1]["volume_last"] if history else None,
                "solver_residual_max": max((h["solver_residual_max"] for h in history), default=None),
            },
            "version": __version__,
            "status": status,
        }

    def make_checkpoint(s, nb) -> Checkpoint:
        return Checkpoint(state=_host_state(s), neighbors=snapshot(nb), config=config,
                          progress={"plan": list(plan), "counters": dict(counters), "history": list(history),
                                    "checkpoint_every": checkpoint_every})

    def run_chunk(s, nb, dt_arr):
        """One chunk from (s, nb), reallocating on overflow; returns state, list, stats, faults."""
        tries = 0
        while True:
            key = jax.tree_util.tree_structure(nb), tuple(np.shape(nb.idx))
            if key not in compiled:
                t0 = _time.perf_counter()
                compiled[key] = chunk_fn.lower(s, nb, system, dt_arr, check).compile()
                timing["compile"] += _time.perf_counter() - t0
            t0 = _time.perf_counter()
            new_s, new_nb, (stats, faults) = compiled[key](s, nb, system, dt_arr, check)
            jax.block_until_ready(new_s.position)
            timing["run"] += _time.perf_counter() - t0
            if not bool(jnp.any(stats.overflow)):
                return new_s, new_nb, stats, faults
            counters["reallocations"] += 1
            tries += 1
            capacity = int(np.shape(nb.idx)[-1])
            if tries > MAX_REALLOCATIONS:
                raise SimulationError(
                    f"neighbour list still overflows after {MAX_REALLOCATIONS} reallocations of the same chunk "
                    f"(capacity {capacity})", int(s.step), float(s.time), last_good_state=s)
            nb = search.reallocate(s.position, new_nb, tries)  # grows what ran out (NeighborSearch.reallocate)
            reason = overflow_reason(new_nb) or "not recorded in the list's error bits"
            # a note, not a fault: nothing is lost, the chunk is redone with the larger list (one recompilation)
            log.warning("neighbour list overflowed (%s) in the chunk from step %d (t = %.6g), which was redone with a "
                        "larger list (slots %d -> %d, cell list %s -> %s a cell) after a recompilation: no result is "
                        "lost. To start with the room and skip the recompilation, raise the scene's "
                        "neighbor_capacity (now %g for %s) for the slots, cell_capacity (now %g) for the cell list",
                        reason, int(s.step), float(s.time),
                        capacity, int(np.shape(nb.idx)[-1]), new_nb.cell_list_capacity, nb.cell_list_capacity,
                        setup.neighbor_capacity, method, setup.cell_capacity)

    def energy_fault(stats):
        if energy_tolerance is None:
            return None
        energy = np.asarray(stats.energy, dtype=np.float64)
        e0 = counters["energy_initial"] if counters["energy_initial"] is not None else float(energy[0])
        limit = e0 + energy_tolerance * abs(e0)
        over = ~(energy <= limit)  # NaN counts as over
        if not over.any():
            return None
        i = int(np.argmax(over))
        return {"reason": f"energy grew beyond its tolerance (E = {energy[i]:.6g} > E0 = {e0:.6g} + "
                          f"{energy_tolerance:.3g} |E0|)", "index": i, "time": float(np.asarray(stats.time)[i]),
                "particle": None, "value": float(energy[i])}

    def first_fault(stats, faults):
        codes = np.asarray(faults.code)
        if not codes.any():
            return energy_fault(stats)
        i = int(np.argmax(codes != 0))
        code = int(codes[i])
        particle = int(np.asarray(faults.particle)[i])
        value = float(np.asarray(faults.value)[i])
        reason = FAULTS[code - 1]
        if code == 4:
            reason += f" (relative residual {value:.3g})"
        elif code == 5:
            reason += f" (max rho/rho0 - 1 = {value:.3g} > {tolerance:.3g})"
        fault = {"reason": reason, "index": i, "time": float(np.asarray(stats.time)[i]),
                 "particle": None if particle < 0 else particle, "value": None if math.isnan(value) else value}
        energy = energy_fault(stats)
        return energy if energy is not None and energy["index"] < i else fault

    def advance(s, nb):
        """One planned chunk, with the adaptive retries; returns state, list, stats, halvings, sub-chunks."""
        level = 0
        base = sub_chunks(s)
        while True:
            n_sub = base * 2**level
            dt_arr = jnp.asarray(dt / n_sub, dtype)
            cur_s, cur_nb, all_stats, fault, done = s, nb, [], None, 0
            for _ in range(n_sub):
                new_s, new_nb, stats, faults = run_chunk(cur_s, cur_nb, dt_arr)
                fault = first_fault(stats, faults)
                if fault is not None:
                    fault["step"] = int(cur_s.step) + fault["index"] + 1
                    break
                all_stats.append(stats)
                cur_s, cur_nb = new_s, new_nb
                done += 1
            if fault is None:
                # joined on the host: an eager jnp.concatenate compiles once for each count of sub-chunks
                stats = all_stats[0] if n_sub == 1 else jax.tree.map(lambda *a: np.concatenate(a),
                                                                      *jax.device_get(all_stats))
                return cur_s, cur_nb, stats, level, n_sub
            if adaptive and level < max_halvings:
                level += 1
                counters["retries"] += 1
                log.warning("%s at step %d, t = %.6g; redoing the chunk from step %d with dt = %.3g",
                            fault["reason"], fault["step"], fault["time"], int(s.step), dt / (base * 2**level))
                continue
            if adaptive:
                fault["reason"] += f" (after {max_halvings} halvings of dt)"
            frame = frame_data(s, nb, system, method, counters["dt_last"])
            raise SimulationError(fault["reason"], fault["step"], fault["time"], particle=fault["particle"],
                                  value=fault["value"], last_good_state=s, last_good_frame=frame,
                                  checkpoint=make_checkpoint(s, nb), summary=summary("failed", nb))

    if on_frame is not None and resume is None:
        on_frame(0, frame_data(state, nbrs, system, method))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=t_end, initial=float(state.time), unit="s", unit_scale=False,
                   bar_format="{l_bar}{bar}| t={n:.3f}/{total:.3f} s [{elapsed}<{remaining}{postfix}]")
    total_chunks = n_frames * chunks_per_frame
    try:
        for k in range(counters["chunks"], total_chunks):
            state, nbrs, stats, level, n_sub = advance(state, nbrs)
            summary_chunk = reduce_stats(stats)
            if counters["energy_initial"] is None:
                counters["energy_initial"] = float(stats.energy[0])
                counters["volume_initial"] = float(stats.volume[0])
            counters["steps"] += chunk * n_sub
            counters["speed_last"] = summary_chunk["max_speed"]
            counters["dt_min"] = min(dt / n_sub, counters["dt_min"] or math.inf)
            counters["dt_last"] = dt / n_sub
            counters["chunks"] = k + 1
            counters["max_speed"] = max(counters["max_speed"], summary_chunk["max_speed"])
            counters["max_compression"] = max(counters["max_compression"], summary_chunk["max_compression"])
            entry = {"time": float(state.time), **summary_chunk}
            if level:
                entry["halvings"] = level
            if cfl is not None:
                entry["dt"] = dt / n_sub
            history.append(entry)
            if on_chunk is not None:
                on_chunk({**entry, "volume_initial": counters["volume_initial"]})
            if bar is not None:
                # the time summed in float32 can end a hair past t_end: the bar stops at its total (tqdm warns past it)
                bar.update(min(float(state.time), t_end) - bar.n)
                bar.set_postfix_str(f"{counters['steps'] / max(timing['run'], 1e-9):.0f} steps/s, "
                                    f"max|v|={summary_chunk['max_speed']:.3g}")
            if (k + 1) % chunks_per_frame == 0:
                counters["frame"] += 1
                if on_frame is not None:
                    on_frame(counters["frame"], frame_data(state, nbrs, system, method, counters["dt_last"]))
            if checkpoint_every is not None and on_checkpoint is not None and (k + 1) % checkpoint_every == 0 \
                    and k + 1 < total_chunks:
                counters["checkpoints"] += 1
                on_checkpoint(make_checkpoint(state, nbrs))
    finally:
        if bar is not None:
            bar.close()
    return RunResult(state=state, nbrs=nbrs, summary=summary("ok", nbrs), history=history)
