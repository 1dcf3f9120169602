r"""Scenes: declarative run configurations and the builders of their initial state.

Contract: a :class:`Scene` is a frozen dataclass (config at the edge; the library
below never reads it). It declares the dimension, the fluid domain (the interior of
the walls; the last axis is vertical), which axes are periodic, the particle
spacing ``dx``, ``h/dx``, the rest density, the physics terms (gravity, viscosity,
artificial viscosity, wall slip, lid velocity) and the end time. :func:`build`
turns it into a :class:`Setup`: the :class:`~vsph_jax.lagrangian.System` pytree,
the initial :class:`~vsph_jax.particles.State`, the space and the time-step limits.

A scene models only what it uses: a periodic box has no walls, a tank has no lid,
a viscous term is present only when its coefficient is non-zero.

User scenes: from Python, build a :class:`Scene` (or ``dataclasses.replace`` a
preset) and call :func:`build`, or give explicit particles to
:func:`build_from_particles`; from a TOML file, :func:`load_toml` (format in
README.md).
"""
from __future__ import annotations

import dataclasses
import difflib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import boundaries
from .diagnostics import time_step_limits
from .kernels import CubicSpline, Kernel, WendlandC2
from .lagrangian import ArtificialViscosity, Hyperviscosity, Model, MorrisViscosity, QuadraticEnergy, System, TaitEnergy
from .neighbors import NeighborSearch, make_space, neighbor_search
from .particles import FLUID, WALL, Particles, State
from .projection import STABILIZATION
from .shifting import SCALES as SHIFT_SCALES
from .shifting import ParticleShifting

__all__ = ["Scene", "Setup", "SceneError", "PRESETS", "preset", "build", "build_from_particles", "check_dtype", "load_toml", "apply_overrides",
           "scene_to_dict", "scene_from_dict", "taylor_green_velocity", "taylor_green_errors"]

KERNELS = {"cubic_spline": CubicSpline, "wendland_c2": WendlandC2}
EOS = ("tait", "quadratic")
WALLS = ("none", "box", "open_top")
WALL_CONTACT = ("auto", "bilateral", "unilateral")
# the projection's form (vsph_jax.projection.fractional_step): the paper's central, incremental
# constraint, or the standard first-order projection with density feedback
PROJECTION_FORMS = {"central": {},
                    "standard": {"theta": 0.0, "incremental": False, "density_feedback": 1.0}}
# the projection's constraint (fractional_step(constraint=...)): the paper's velocity level, or the position level
# (Newton iterations on J(x_{n+1}))
CONSTRAINTS = ("velocity", "position")
VELOCITY_FIELDS = ("zero", "taylor_green")
H_FACTOR_RANGE = (1.0, 2.0)  # h/dx allowed for both kernels (support 2h)


# The neighbour list's slots (neighbor_capacity) and its cell list's (cell_capacity) over the largest count at
# allocation, in the presets whose flow strains the starting lattice (the Taylor-Green vortex, the lid-driven cavities),
# per method: each field is a number or a table {wcsph = .., isph = ..}. On a lattice the count within cutoff + skin is
# a lattice number and a cell aligned with the cells holds a square of particles; strained, a new shell of neighbours
# comes within reach, a cell gains a row, and both counts rise by more than jax-md's default 25 %. Measured (2026-12-20,
# float32): the explicit scheme's slots, 30 for 24 neighbours, overflowed at t = 0.1 in the Taylor-Green vortex and at t
# = 0.17 in the Re = 100 cavity (the driver reallocated 43-44); the projection's Taylor-Green record (wendland_c2, h =
# 1.85 dx) overflowed its cell list, 31 for 25 a cell, in its first chunk at 50 x 50. Each overflow costs a reallocation
# and a recompilation of the chunk (that 50 x 50 projection run to t = 2 in examples/validate_taylor_green.py,
# 2026-12-21: 34.0 s with the reallocation against 19.7 and 16.3 s without). The slots are paid in every pair sum, the
# cell list only in a rebuild: the projection needs no more than 1.25 slots here (README, "Your own scene from a TOML
# file"). Each method pays for the other's head room if the two share one number (2026-12-21: the explicit step
# 1.1-1.57x slower on a lattice with 1.6 slots; the projection's Taylor-Green 100 x 100 run to t = 2 69.3 / 73.7 s
# against 57.4 / 60.0 s), hence the per-method tables of the presets.
# A reallocation grows only what ran out (NeighborSearch.reallocate, 2026-12-22): that 50 x 50 projection run to t = 2
# with cell_capacity = 1.25 grew its cell list 31 -> 36 a cell and kept its 85 slots, where jax-md's single extra
# capacity had grown the slots to 106 too: run time 1.98 / 2.61 s against 2.71 / 2.84 s (two processes each, in turn;
# the two compiles, about 8.7 s, the larger part of either run).
CAPACITY_STRAINED = 1.6
CAPACITY_DEFAULT = 1.25  # jax-md's
METHODS = ("wcsph", "isph")
CAPACITY_FIELDS = ("neighbor_capacity", "cell_capacity")
# The neighbour list's skin (in h) unless the scene's ``skin`` sets one: a list holds the pairs within cutoff + skin and
# is rebuilt when a particle has moved skin / 2. The projection evaluates densities at x^{n+1} with the list built at
# x^n (its position level), and takes larger steps: a wider skin. ``skin = 0``: a list of the pairs within the support
# alone, rebuilt at every step (its cell list sized for a strained lattice: neighbor_search(strained_cells=True)), which
# the step sums over as it is (no selection of the support's pairs). It can pay where the step moves the fastest
# particle beyond skin / 2 anyway: a step at the advective limit with cfl > 0.3 (projection) moves it cfl h. Measured
# (2026-12-22, float32, SPlisHSPlasH's dam break to t = 1 s, standard form, --cfl 0.75, where the default skin's list was
# rebuilt in about 0.9 of the steps; one process each, in turn): run time 6.33 / 6.16 s at skin 0 (its cell list 16 a
# cell, what the rule gives, set there by cell_capacity = 1.8) against 7.45 / 7.07 s on a fast phase of the machine
# (0.85, 0.87), but five pairs with the rule later, on a slow phase, 0.83-1.34, median 0.99
# (whole processes 0.80-1.19, median 0.96): a gain of up to about 15 % that the machine's noise can hide, so the
# presets keep the skin. 307 and 313 steps: another list's round-off moves the adaptive halvings. Far below that
# step a list with a skin is rebuilt only every few steps (not measured at skin 0 there). Since 2026-12-23 the driver
# runs a projection whose speed-adaptive step (simulate's cfl) would rebuild at every step without a skin, unless the
# scene sets one (driver._rebuilt_every_step, measured there: 0.81-0.92 of the run time at cfl 0.7-0.8).
SKIN = {"wcsph": 0.3, "isph": 0.6}
# the explicit scheme's slots strained, the projection's at the default (the Taylor-Green vortex, the cavities)
_SLOTS_STRAINED_EXPLICIT = {"wcsph": CAPACITY_STRAINED, "isph": CAPACITY_DEFAULT}


class SceneError(ValueError):
    """Invalid scene input; the message names the field, the value and what is allowed."""


@dataclass(frozen=True)
class Scene:
    name: str
    dim: int
    lower: tuple
    upper: tuple
    periodic: tuple
    dx: float
    t_end: float
    fluid_blocks: tuple = ()
    description: str = ""
    walls: str = "open_top"
    h_factor: float = 1.3
    rest_density: float = 1000.0
    gravity: tuple | None = None
    viscosity: float = 0.0
    artificial_viscosity: float = 0.0
    hyperviscosity: float = 0.0  # c: lagrangian.Hyperviscosity with nu_4 = c nu h^2 (0: none)
    no_slip: bool = True
    lid_velocity: tuple | None = None
    reference_speed: float = 1.0
    sound_speed_factor: float = 10.0
    kernel: str = "cubic_spline"
    equation_of_state: str = "tait"
    allow_tension: bool = False
    initial_velocity: str = "zero"
    hydrostatic_start: bool = False
    compressible_projection: bool = False
    cfl: float = 0.25
    dt: float | None = None
    frame_interval: float | None = None
    headroom: float = 0.0
    wall_contact: str = "auto"
    projection: str = "central"
    constraint: str = "velocity"
    pressure_stabilization: float = STABILIZATION
    shifting: float = 0.0
    shifting_scale: str = "step"
    neighbor_capacity: float | dict = CAPACITY_DEFAULT  # a number, or one per method: {"wcsph": .., "isph": ..}
    cell_capacity: float | dict = CAPACITY_DEFAULT
    perturbation: float = 0.0
    skin: float | None = None  # the neighbour list's skin in h; None: the method's (SKIN)

    def __post_init__(self):
        _validate(self)

    def capacity(self, field_name: str, method: str) -> float:
        """``neighbor_capacity`` or ``cell_capacity`` for ``method`` (``"wcsph"`` or ``"isph"``): the number, or the
        method's entry of a per-method table."""
        if field_name not in CAPACITY_FIELDS:
            raise ValueError(f"capacity: field_name={field_name!r}; allowed: {CAPACITY_FIELDS}")
        if method not in METHODS:
            raise ValueError(f"capacity: method={method!r}; allowed: {METHODS}")
        value = getattr(self, field_name)
        return float(value[method]) if isinstance(value, dict) else float(value)

    @property
    def h(self) -> float:
        return self.h_factor * self.dx

    @property
    def contact(self) -> str:
        """The projection's wall contact: ``wall_contact``, with ``"auto"`` resolved to
        ``"unilateral"`` (walls push, never pull: fluid may leave them) in an open tank, whose free
        surface fixes the pressure's level, and ``"bilateral"`` in a closed or periodic box, where
        a wall pressure below the (free) mean is legitimate."""
        if self.wall_contact != "auto":
            return self.wall_contact
        return "unilateral" if self.walls == "open_top" else "bilateral"

    @property
    def projection_options(self) -> dict:
        """Keyword arguments of :func:`vsph_jax.projection.fractional_step` for this scene: its wall
        contact, its ``projection`` form (``PROJECTION_FORMS``), in a box periodic on every axis no
        free-surface detection (a particle rarefied by the flow keeps its constraint), and with a free
        surface a compression-only density feedback, and the position level when ``constraint`` asks for it
        (see :func:`~vsph_jax.projection.fractional_step`)."""
        options = ({"wall_contact": self.contact, "stabilization": self.pressure_stabilization}
                   | PROJECTION_FORMS[self.projection])
        if self.constraint != "velocity":  # the default's options stay as they were (checkpoints record them)
            options["constraint"] = self.constraint
        if self.walls == "none":  # periodic on every axis: no free surface to detect
            options["free_surface_threshold"] = 0.0
        if options.get("density_feedback") and self.has_free_surface:
            # a density deficit near a free surface is deficient support, not expansion (projection.py)
            options["feedback_compression_only"] = True
        return options

    @property
    def has_free_surface(self) -> bool:
        """Whether the fluid can have a free surface: unless the box is periodic on every axis, or closed
        (``walls = "box"``) with one fluid block filling it (a cavity, a channel)."""
        if self.walls == "none":
            return False
        fills = any(all(abs(a - b) <= 1e-9 * max(1.0, abs(b)) for a, b in zip((*lo, *hi), (*self.lower, *self.upper)))
                    for lo, hi in self.fluid_blocks)
        return not (self.walls == "box" and fills)


def _fail(scene_name, field_name, value, allowed):
    raise SceneError(f"scene {scene_name!r}: {field_name}={value!r} is invalid; {allowed}")


def check_dtype(scene_name, dtype) -> None:
    """A floating dtype that JAX will keep: float64 without JAX's 64-bit mode is truncated to float32 with
    only a warning (a run asked for in float64 would be float32 throughout), so it is an error here."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        _fail(scene_name, "dtype", dtype, "expected a floating dtype: float32 or float64")
    if not np.issubdtype(dt, np.floating):
        _fail(scene_name, "dtype", dt.name, "expected a floating dtype: float32 or float64")
    kept = jax.dtypes.canonicalize_dtype(dt)  # what JAX makes of it under the current 64-bit mode
    if kept != dt:
        _fail(scene_name, "dtype", dt.name, "JAX's 64-bit mode is off, so JAX would truncate it to "
              f"{kept.name}: call jax.config.update('jax_enable_x64', True) before any "
              "computation (or set JAX_ENABLE_X64=1), or ask for float32")


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _validate(s: Scene):
    n = s.name
    if not isinstance(s.name, str) or not s.name:
        _fail(n, "name", s.name, "expected a non-empty string")
    if isinstance(s.dim, bool) or not isinstance(s.dim, int) or s.dim not in (2, 3):
        _fail(n, "dim", s.dim, "allowed: 2 or 3 (an integer)")
    for fname in ("walls", "kernel", "equation_of_state", "initial_velocity", "description", "wall_contact",
                  "projection", "constraint"):
        if not isinstance(getattr(s, fname), str):
            _fail(n, fname, getattr(s, fname), "expected a string")
    for fname in ("no_slip", "allow_tension", "hydrostatic_start", "compressible_projection"):
        if not isinstance(getattr(s, fname), bool):
            _fail(n, fname, getattr(s, fname), "expected true or false")
    for fname in ("lower", "upper", "periodic"):
        v = getattr(s, fname)
        if not isinstance(v, tuple) or len(v) != s.dim:
            _fail(n, fname, v, f"expected a sequence of {s.dim} entries (one per axis)")
    if not all(isinstance(x, bool) for x in s.periodic):
        _fail(n, "periodic", s.periodic, "expected true or false per axis")
    for fname in ("lower", "upper"):
        if not all(_finite_number(x) for x in getattr(s, fname)):
            _fail(n, fname, getattr(s, fname), "expected finite numbers")
    if not all(hi > lo for lo, hi in zip(s.lower, s.upper)):
        _fail(n, "upper", s.upper, f"each entry must exceed lower={s.lower}")
    positive = ["dx", "t_end", "h_factor", "rest_density", "reference_speed", "sound_speed_factor", "cfl"]
    for fname in positive:
        v = getattr(s, fname)
        if not _finite_number(v) or not v > 0:
            _fail(n, fname, v, "expected a finite number > 0")
    if s.skin is not None and (not _finite_number(s.skin) or not 0 <= s.skin <= 2):
        _fail(n, "skin", s.skin, "expected a number in [0, 2] (the neighbour list's skin in h), or unset (the "
              f"method's: {SKIN})")
    if not _finite_number(s.perturbation) or not 0 <= s.perturbation < 0.5:
        _fail(n, "perturbation", s.perturbation, "expected a number in [0, 0.5) (a fraction of dx)")
    for fname in ("viscosity", "artificial_viscosity", "hyperviscosity", "headroom", "shifting"):
        v = getattr(s, fname)
        if not _finite_number(v) or v < 0:
            _fail(n, fname, v, "expected a finite number >= 0")
    if s.hyperviscosity > 0 and not s.viscosity > 0:
        _fail(n, "hyperviscosity", s.hyperviscosity, f"is a multiple of the viscosity (nu_4 = hyperviscosity * "
              f"viscosity * h^2) and needs viscosity > 0, got viscosity={s.viscosity!r}")
    for fname, what in (("neighbor_capacity", "a particle's neighbour slots"), ("cell_capacity", "a cell's slots")):
        v = getattr(s, fname)
        allowed = f"a number in [1, 4] ({what} over the largest count at allocation)"
        if isinstance(v, Mapping):
            if set(v) != set(METHODS):
                _fail(n, fname, dict(v), f"expected {allowed}, or a table with one such number for each of {METHODS}")
            for method in METHODS:
                if not _finite_number(v[method]) or not 1.0 <= v[method] <= 4.0:
                    _fail(n, f"{fname}.{method}", v[method], f"expected {allowed}")
            object.__setattr__(s, fname, {method: float(v[method]) for method in METHODS})  # a copy, in METHODS order
        elif not _finite_number(v) or not 1.0 <= v <= 4.0:
            _fail(n, fname, v, f"expected {allowed}, or a table with one such number for each of {METHODS}")
    if not _finite_number(s.pressure_stabilization) or not 0 <= s.pressure_stabilization <= 1:
        _fail(n, "pressure_stabilization", s.pressure_stabilization,
              "expected a number in [0, 1] (the projection's compact-Laplacian weight relative to diag(A))")
    for fname in ("dt", "frame_interval"):
        v = getattr(s, fname)
        if v is not None and (not _finite_number(v) or not v > 0):
            _fail(n, fname, v, "expected a finite number > 0 (or unset)")
    if not H_FACTOR_RANGE[0] <= s.h_factor <= H_FACTOR_RANGE[1]:
        _fail(n, "h_factor", s.h_factor, f"the kernels support h/dx in [{H_FACTOR_RANGE[0]}, {H_FACTOR_RANGE[1]}] "
              f"(fewer neighbours than h/dx = 1 gives are too few for the summation density, more than 2 is "
              f"needlessly costly)")
    choices = {"kernel": tuple(sorted(KERNELS)), "equation_of_state": EOS, "walls": WALLS, "wall_contact": WALL_CONTACT,
               "projection": tuple(PROJECTION_FORMS), "initial_velocity": VELOCITY_FIELDS, "constraint": CONSTRAINTS,
               "shifting_scale": SHIFT_SCALES}
    for fname, allowed in choices.items():
        if getattr(s, fname) not in allowed:
            _fail(n, fname, getattr(s, fname), f"allowed: {allowed}")
    for fname in ("gravity", "lid_velocity"):
        v = getattr(s, fname)
        if v is not None and (not isinstance(v, tuple) or len(v) != s.dim or not all(_finite_number(x) for x in v)):
            _fail(n, fname, v, f"expected {s.dim} finite numbers (or unset)")
    for k, block in enumerate(s.fluid_blocks):
        try:
            lo, hi = block
            ok = len(lo) == len(hi) == s.dim and all(_finite_number(x) for x in (*lo, *hi))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            _fail(n, f"fluid_blocks[{k}]", block, f"expected [[lower...], [upper...]] with {s.dim} numbers each")
        if not all(s.lower[a] - 1e-12 <= lo[a] < hi[a] <= s.upper[a] + 1e-12 for a in range(s.dim)):
            _fail(n, f"fluid_blocks[{k}]", block, f"must lie inside the domain lower={s.lower}, upper={s.upper}")
    if s.walls == "none" and not all(s.periodic):
        _fail(n, "walls", s.walls, "a domain with a bounded axis needs walls ('box' or 'open_top')")


# ----------------------------------------------------------------------- presets
def _dam_break(a=1.0, dx=None, name="dam_break", length=5.0, height=3.0, width=None, depth=None, dim=2,
               description=""):
    width = a if width is None else width
    column_h = 2.0 * a if depth is None else depth
    dx = a / 25 if dx is None else dx
    g = 9.81
    if dim == 2:
        lower, upper = (0.0, 0.0), (length * a if width == a else length, height)
        block = ((0.0, 0.0), (width, column_h))
        gravity = (0.0, -g)
    else:
        lower, upper = (0.0, 0.0, 0.0), (length * a, 0.5 * a, height * a)
        block = ((0.0, 0.0, 0.0), (width, 0.5 * a, column_h))
        gravity = (0.0, 0.0, -g)
    return Scene(
        name=name, dim=dim, lower=lower, upper=upper, periodic=(False,) * dim, dx=dx, t_end=1.0,
        fluid_blocks=(block,), description=description, walls="open_top", gravity=gravity,
        artificial_viscosity=0.1, no_slip=False, reference_speed=math.sqrt(2 * g * column_h),
        headroom=upper[-1], frame_interval=0.05, hydrostatic_start=True,
    )


def _presets() -> dict:
    g = 9.81
    scenes = [
        Scene(
            name="hydrostatic", dim=2, lower=(0.0, 0.0), upper=(1.0, 1.2), periodic=(False, False), dx=0.05,
            t_end=2.0, fluid_blocks=(((0.0, 0.0), (1.0, 1.0)),), walls="open_top", gravity=(0.0, -g),
            viscosity=0.05, artificial_viscosity=0.2, reference_speed=math.sqrt(g * 1.0), headroom=1.2,
            hydrostatic_start=True,
            description="water at rest in a 1 m tank, depth H = 1 m: p = rho g (H - y)",
        ),
        _dam_break(description="2D dam break, column a x 2a at the left wall of a 5a tank (Martin & Moyce), a = 1 m"),
        dataclasses.replace(
            _dam_break(a=1.0, dx=0.02, name="dam_break_splishsplash", length=5.0, height=3.0, width=0.98, depth=1.98),
            description="2D dam break at SPlisHSPlasH's geometry: 0.98 x 1.98 m column, 5 x 3 m box, 4,851 particles",
        ),
        dataclasses.replace(
            _dam_break(a=1.0, dx=0.03, name="dam_break_pysph", length=4.0, height=4.0, width=1.02, depth=2.01),
            description="2D dam break at PySPH's dam_break_2d geometry and count: 1 x 2 m column (34 x 67 particles at dx 0.03), 4 x 4 m box",
        ),
        _dam_break(dim=3, dx=0.1, name="dam_break_3d",
                   description="3D dam break, column a x a/2 x 2a in a 5a x a/2 tank, a = 1 m"),
        Scene(
            name="taylor_green", dim=2, lower=(0.0, 0.0), upper=(1.0, 1.0), periodic=(True, True), dx=1.0 / 50,
            t_end=2.0, fluid_blocks=(((0.0, 0.0), (1.0, 1.0)),), walls="none", viscosity=0.01,
            reference_speed=1.0, allow_tension=True, initial_velocity="taylor_green", frame_interval=0.1,
            neighbor_capacity=_SLOTS_STRAINED_EXPLICIT,
            cell_capacity={"wcsph": CAPACITY_DEFAULT, "isph": CAPACITY_STRAINED},
            description="Taylor-Green vortex, periodic unit box, U = 1, Re = 100",
        ),
        Scene(
            name="poiseuille", dim=2, lower=(0.0, 0.0), upper=(0.5e-3, 1e-3), periodic=(True, False), dx=5e-5,
            t_end=1.0, fluid_blocks=(((0.0, 0.0), (0.5e-3, 1e-3)),), walls="box", gravity=(2e-4, 0.0),
            viscosity=1e-6, reference_speed=2.5e-5, allow_tension=True, frame_interval=0.05,
            description="Poiseuille start-up between plates 1 mm apart, body force 2e-4 m/s^2 (Morris et al. 1997)",
        ),
        Scene(
            name="cavity_re100", dim=2, lower=(0.0, 0.0), upper=(1.0, 1.0), periodic=(False, False), dx=1.0 / 50,
            t_end=10.0, fluid_blocks=(((0.0, 0.0), (1.0, 1.0)),), walls="box", viscosity=0.01,
            lid_velocity=(1.0, 0.0), reference_speed=1.0, allow_tension=True, frame_interval=0.5,
            neighbor_capacity=_SLOTS_STRAINED_EXPLICIT,
            description="lid-driven cavity, unit box, lid speed 1, Re = 100",
        ),
        Scene(
            name="cavity_re1000", dim=2, lower=(0.0, 0.0), upper=(1.0, 1.0), periodic=(False, False), dx=1.0 / 50,
            t_end=30.0, fluid_blocks=(((0.0, 0.0), (1.0, 1.0)),), walls="box", viscosity=0.001,
            lid_velocity=(1.0, 0.0), reference_speed=1.0, allow_tension=True, frame_interval=1.0,
            neighbor_capacity=_SLOTS_STRAINED_EXPLICIT,
            description="lid-driven cavity, unit box, lid speed 1, Re = 1000",
        ),
    ]
    return {s.name: s for s in scenes}


PRESETS = _presets()


def preset(name: str) -> Scene:
    """A preset scene by name; an unknown name suggests the nearest."""
    if name not in PRESETS:
        near = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise SceneError(f"unknown scene {name!r}{hint}; known scenes: {', '.join(PRESETS)}")
    return PRESETS[name]


# -------------------------------------------------------------------- overrides
def _coerce(scene: Scene, key: str, value):
    fields = {f.name: f for f in dataclasses.fields(Scene)}
    if key not in fields:
        near = difflib.get_close_matches(key, fields, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise SceneError(f"unknown scene key {key!r}{hint}; keys: {', '.join(fields)}")
    current = getattr(scene, key)
    if isinstance(value, str) and not isinstance(current, str):
        text = value.strip()
        if text.lower() in ("none", "null", ""):
            return None
        if text.lower() in ("true", "false"):
            value = text.lower() == "true"
        else:
            try:
                value = tomllib.loads(f"v = {text}")["v"]
            except tomllib.TOMLDecodeError:
                raise SceneError(f"scene key {key}={value!r}: cannot parse the value") from None
    if isinstance(value, list):
        value = _tuplify(value)
    expected = type(current) if current is not None else None
    if key in ("dx", "t_end", "h_factor", "rest_density", "viscosity", "artificial_viscosity", "hyperviscosity",
               "reference_speed", "sound_speed_factor", "cfl", "dt", "frame_interval", "headroom", "skin"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"scene key {key}={value!r} has the wrong type; expected a number")
        return float(value)
    if key in CAPACITY_FIELDS:  # a number, or a table of one per method (--set 'cell_capacity={wcsph=1.25, isph=1.6}')
        if isinstance(value, dict):
            return dict(value)  # its keys and numbers checked by the Scene
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"scene key {key}={value!r} has the wrong type; expected a number or a table "
                             f"{{wcsph = .., isph = ..}}")
        return float(value)
    if key == "dim":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"scene key dim={value!r} has the wrong type; expected an integer 2 or 3")
    if key in ("no_slip", "allow_tension", "hydrostatic_start", "compressible_projection") and not isinstance(value, bool):
        raise SceneError(f"scene key {key}={value!r} has the wrong type; expected true or false")
    if expected is str and not isinstance(value, str):
        raise SceneError(f"scene key {key}={value!r} has the wrong type; expected a string")
    return value


def _tuplify(v):
    if isinstance(v, (list, tuple)):
        return tuple(_tuplify(x) for x in v)
    return float(v) if isinstance(v, int) and not isinstance(v, bool) else v


def parse_overrides(items) -> dict:
    """``["key=value", ...]`` (the ``--set`` options of the CLI and the scripts) as a dict of strings."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = value
    return out


def apply_overrides(scene: Scene, overrides: dict) -> Scene:
    """``dataclasses.replace`` with type checks; values may be strings (``--set``)."""
    changes = {k: _coerce(scene, k, v) for k, v in overrides.items()}
    if "periodic" in changes and changes["periodic"] is not None:
        changes["periodic"] = tuple(bool(x) for x in changes["periodic"])
    return dataclasses.replace(scene, **changes)


def scene_to_dict(scene: Scene) -> dict:
    """The scene as plain JSON-compatible values (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(scene)))


def scene_from_dict(values: dict, source: str = "scene") -> Scene:
    """The inverse of :func:`scene_to_dict`; unknown keys are refused."""
    fields = {f.name for f in dataclasses.fields(Scene)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise SceneError(f"{source}: unknown scene key {unknown[0]!r}")
    out = {k: _tuplify(v) if isinstance(v, list) else v for k, v in values.items()}
    if isinstance(out.get("periodic"), tuple):
        out["periodic"] = tuple(bool(x) for x in out["periodic"])
    return Scene(**out)


def load_toml(path) -> Scene:
    """Read a scene from a TOML file: a ``[scene]`` table, optionally ``base = "preset"`` (the preset with the table's
    keys changed, named after the file, ``tank.toml`` -> ``"tank"``, unless the table gives a ``name``)."""
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise SceneError(f"scene file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"scene file {str(path)!r} is not valid TOML: {err}") from None
    if "scene" not in data or not isinstance(data["scene"], dict):
        raise SceneError(f"scene file {str(path)!r}: expected a [scene] table")
    table = dict(data["scene"])
    base = table.pop("base", None)
    if base is not None and not isinstance(base, str):
        raise SceneError(f"scene file {str(path)!r}: base={base!r} is invalid; expected a preset name (a string)")
    if base is not None:  # a scene of its own: named after its file unless it says (its outputs' default folder)
        return apply_overrides(preset(base), {"name": Path(path).stem} | table)
    fields = {f.name for f in dataclasses.fields(Scene)}
    for key in table:
        if key not in fields:
            near = difflib.get_close_matches(key, fields, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise SceneError(f"scene file {str(path)!r}: unknown key {key!r}{hint}")
    required = ["name", "dim", "lower", "upper", "periodic", "dx", "t_end"]
    for key in required:
        if key not in table:
            raise SceneError(f"scene file {str(path)!r}: missing required key {key!r}")
    values = {k: _tuplify(v) if isinstance(v, list) else v for k, v in table.items()}
    values["periodic"] = tuple(bool(x) for x in values["periodic"])
    for key in ("dx", "t_end"):
        if isinstance(values[key], int) and not isinstance(values[key], bool):
            values[key] = float(values[key])
    return Scene(**values)


# ----------------------------------------------------------------------- building
@dataclass(frozen=True)
class Setup:
    """A built scene: the system pytree, the initial state and run settings."""

    scene: Scene
    system: System
    state: State
    cutoff: float
    skin: float
    dt: float
    dt_limits: dict
    n_fluid: int
    n_wall: int
    extras: dict = field(default_factory=dict)
    method: str = "wcsph"  # what it was built for (its skin, its volumetric term, its capacities)

    @property
    def neighbor_capacity(self) -> float:
        """The scene's ``neighbor_capacity`` for this setup's method."""
        return self.scene.capacity("neighbor_capacity", self.method)

    @property
    def cell_capacity(self) -> float:
        """The scene's ``cell_capacity`` for this setup's method."""
        return self.scene.capacity("cell_capacity", self.method)

    def neighbor_search(self, format: str = "dense", space=None) -> NeighborSearch:
        """The scene's neighbour search: pairs within ``cutoff + skin``, with the scene's head room for this
        setup's method (``neighbor_capacity`` for each particle's slots, ``cell_capacity`` for the cell list), in
        ``space`` (default the built system's; the driver passes a caller's own system's). Without a skin (the
        scene's ``skin = 0``) the list is rebuilt at every step, and its cell list sized for a strained lattice
        (``neighbor_search(strained_cells=True)``)."""
        return neighbor_search(self.system.space if space is None else space, self.cutoff, self.skin, format=format,
                               capacity_multiplier=self.neighbor_capacity,
                               cell_capacity_multiplier=self.cell_capacity, strained_cells=self.skin == 0)

    def wall_bounds(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(lower, upper, top): where a fluid particle has crossed a wall.

        ``lower``, ``upper`` (d,) are the centre lines of the walls' first particle layers,
        half a spacing outside the fluid domain; ``-inf``/``inf`` along periodic axes, above
        an open top and everywhere for ``walls = "none"``. ``top`` is the height of the side
        walls of an open tank (``upper[-1]``; ``inf`` otherwise): a splash above it may pass
        over a side wall without crossing it.
        """
        s = self.scene
        walled = ~np.asarray(s.periodic) & (s.walls != "none")
        lower = np.where(walled, np.asarray(s.lower) - 0.5 * s.dx, -np.inf)
        upper = np.where(walled, np.asarray(s.upper) + 0.5 * s.dx, np.inf)
        top = np.inf
        if s.walls == "open_top":
            upper[-1] = np.inf
            top = float(s.upper[-1])
        return lower, upper, top


def make_kernel(scene: Scene) -> Kernel:
    return KERNELS[scene.kernel](dim=scene.dim)


def _velocity_field(scene: Scene, x: np.ndarray) -> np.ndarray:
    if scene.initial_velocity == "taylor_green":
        return taylor_green_velocity(scene, x)
    return np.zeros_like(x)


def _taylor_green_amplitude(scene: Scene, time: float) -> float:
    """U e^{-2 k^2 nu t}, k = 2 pi / L: the Taylor-Green field's largest speed at ``time``."""
    k = 2 * math.pi / (scene.upper[0] - scene.lower[0])
    return scene.reference_speed * math.exp(-2 * k**2 * scene.viscosity * time)


def taylor_green_velocity(scene: Scene, position, time: float = 0.0) -> np.ndarray:
    r"""The Taylor-Green field of ``scene`` (``initial_velocity = "taylor_green"``, a periodic box of side L)
    at ``time``: :math:`u = U e^{-2k^2\nu t}(-\cos kx \sin ky,\ \sin kx \cos ky)`, :math:`k = 2\pi/L`
    (an exact solution of the Navier-Stokes equations; the preset has U = 1, L = 1, Re = U L/nu = 100)."""
    x = np.asarray(position, np.float64)
    k = 2 * math.pi / (scene.upper[0] - scene.lower[0])
    u = _taylor_green_amplitude(scene, time)
    kx, ky = k * (x[:, 0] - scene.lower[0]), k * (x[:, 1] - scene.lower[1])
    return np.stack([-u * np.cos(kx) * np.sin(ky), u * np.sin(kx) * np.cos(ky)], axis=-1)


def taylor_green_errors(scene: Scene, frame: dict) -> dict:
    r"""A frame's errors against the analytic Taylor-Green field (:func:`taylor_green_velocity`), over its
    fluid particles: ``max_speed_error``, :math:`\max_a |v_a| / (U e^{-2k^2\nu t}) - 1` (the decay of the
    maximum speed), and ``l2_error``, :math:`\|v - u\|_2 / \|u\|_2`.

    Where the field is evaluated. A frame's velocity is the staggered :math:`v^{n-1/2}`, the mean velocity
    of the step that ended at :math:`x^n` (:func:`vsph_jax.driver.frame_data`); it belongs to the step's
    midpoint :math:`x^n - \tfrac{\Delta t}{2} v^{n-1/2}`, where u is evaluated (``frame["dt"]`` is the step;
    frames without it are taken at :math:`x^n`). Compared at :math:`x^n` instead, the L2 error carries the
    particle acceleration times :math:`\Delta t/2` (the centripetal :math:`|\nabla p|/\rho`, about
    :math:`\pi U^2` here): 0.034 against 0.0067 at the first frame (t = 1/30) of the projection's position
    level at 50 x 50 (dt = 0.017, the validation's settings; 2026-12-18), a term proportional to dt that penalised large steps in the speed-accuracy
    chart. The time is :math:`t_n`: the start takes the given field as :math:`v^{-1/2}`, so the viscous decay
    of the velocities runs half a step ahead (L2 0.0086 at the same frame with :math:`t_n - \Delta t/2`,
    the difference a uniform 0.66 % in amplitude).

    A third, ``amplitude_error``, :math:`(\sum_a v_a\cdot u_a / \sum_a |u_a|^2) - 1`: the least-squares
    amplitude of the analytic mode in the particles' velocities against its decay, i.e. how fast the vortex
    itself decays. Velocity noise across particles hardly moves it (orthogonal to the mode on average),
    while it raises the maximum speed: the max-speed error is about the amplitude's error plus the largest
    fluctuation near the field's peak, so the two together tell decay from noise."""
    fluid = np.asarray(frame["kind"]) == 0
    x = np.asarray(frame["position"], np.float64)[fluid]
    v = np.asarray(frame["velocity"], np.float64)[fluid]
    t = float(frame["time"])
    u = taylor_green_velocity(scene, x - 0.5 * float(frame.get("dt", 0.0)) * v, t)
    return {"max_speed_error": float(np.max(np.linalg.norm(v, axis=1))) / _taylor_green_amplitude(scene, t) - 1.0,
            "l2_error": math.sqrt(np.sum((v - u) ** 2) / np.sum(u**2)),
            "amplitude_error": float(np.sum(v * u) / np.sum(u**2)) - 1.0}


def _hydrostatic_compression(scene: Scene, pos: np.ndarray, top: float) -> np.ndarray:
    r"""Move lattice particles down so that their density matches hydrostatic pressure.

    With :math:`P(z) = \rho_0 g (H - z)` the equation of state gives
    :math:`\rho(z)`; a particle at lattice height z moves to
    :math:`z' = z_0 + \int_{z_0}^{z} \rho_0/\rho\,ds`, so the summation density of
    the compressed column is the hydrostatic one and the run starts near equilibrium.
    """
    if scene.gravity is None:
        return pos
    g = abs(scene.gravity[-1])
    c = scene.sound_speed_factor * scene.reference_speed
    rho0 = scene.rest_density
    bottom = scene.lower[-1]
    s = np.linspace(bottom, top, 2001)
    p = rho0 * g * (top - s)
    if scene.equation_of_state == "tait":
        stiffness = rho0 * c * c / 7.0
        ratio = (1.0 + p / stiffness) ** (-1.0 / 7.0)
    else:
        ratio = 1.0 - p / (rho0 * c * c)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (ratio[1:] + ratio[:-1]) * np.diff(s))])
    out = pos.copy()
    out[:, -1] = bottom + np.interp(pos[:, -1], s, cum)
    return out


def fluid_lattice(scene: Scene, *, compress: bool) -> np.ndarray:
    """The fluid blocks' lattice; ``compress`` applies :func:`_hydrostatic_compression` (see :func:`build`)."""
    blocks = []
    for lo, hi in scene.fluid_blocks:
        pts = boundaries.lattice(lo, hi, scene.dx)
        if compress:
            pts = _hydrostatic_compression(scene, pts, hi[-1])
        blocks.append(pts)
    if not blocks:
        return np.zeros((0, scene.dim))
    pos = np.concatenate(blocks)
    # blocks may overlap: keep one particle per lattice site
    keys = np.round(pos / scene.dx * 4).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return pos[np.sort(first)]


def perturb(scene: Scene, position: np.ndarray, seed: int = 0) -> np.ndarray:
    """Lattice positions moved by uniform noise in [-perturbation, perturbation] dx per axis.

    Breaks the symmetry of a lattice aligned with the flow's symmetry lines (the Taylor-Green
    vortex: see :mod:`vsph_jax.shifting`); periodic axes are wrapped. A fixed seed keeps runs
    reproducible.
    """
    rng = np.random.default_rng(seed)
    out = position + scene.perturbation * scene.dx * rng.uniform(-1.0, 1.0, position.shape)
    lower, upper = np.asarray(scene.lower), np.asarray(scene.upper)
    wrapped = lower + np.mod(out - lower, upper - lower)
    return np.where(np.asarray(scene.periodic), wrapped, out)


def _wall_particles(scene: Scene, kernel: Kernel):
    if scene.walls == "none":
        return np.zeros((0, scene.dim)), np.zeros((0, scene.dim))
    layers = boundaries.wall_layers(kernel, scene.h, scene.dx)
    pos = boundaries.box_walls(scene.lower, scene.upper, scene.dx, layers, np.asarray(scene.periodic),
                               open_top=scene.walls == "open_top")
    vel = np.zeros_like(pos)
    if scene.lid_velocity is not None:
        lid = pos[:, -1] > scene.upper[-1]
        vel[lid] = np.asarray(scene.lid_velocity)
    return pos, vel


def _closest_wall(fluid, wall, lower, upper, periodic, radius):
    """(fluid index, distance, wall index) of the closest fluid-wall pair nearer than
    ``radius``, or ``None``.

    Minimum image along periodic axes. Cell hashing: both sets are binned into cells of
    side >= ``radius``, and each fluid particle is compared with the wall particles of its
    3^d neighbouring cells (found by a binary search over the sorted cell keys), so the cost
    is O(N log N) rather than the O(N_fluid N_wall) of all pairs.
    """
    if fluid.shape[0] == 0 or wall.shape[0] == 0:
        return None
    d = fluid.shape[1]
    lower, upper, periodic = np.asarray(lower, float), np.asarray(upper, float), np.asarray(periodic, bool)
    length = np.where(periodic, upper - lower, 1.0)
    both = np.concatenate([fluid, wall])
    ncell = np.where(periodic, np.maximum(1, np.floor(length / radius)), 1).astype(np.int64)
    size = np.where(periodic, length / ncell, radius)
    origin = np.where(periodic, lower, both.min(axis=0) - radius)
    ncell = np.where(periodic, ncell, np.ceil((both.max(axis=0) + radius - origin) / radius).astype(np.int64) + 1)
    stride = np.cumprod(np.concatenate([[1], ncell[:-1]])).astype(np.int64)

    def cells(x):
        c = np.floor((x - origin) / size).astype(np.int64)
        return np.where(periodic, np.mod(c, ncell), c)

    wall_keys = cells(wall) @ stride
    order = np.argsort(wall_keys, kind="stable")
    sorted_keys = wall_keys[order]
    fluid_cells = cells(fluid)
    best = (None, np.inf, None)
    for offset in itertools.product((-1, 0, 1), repeat=d):
        c = fluid_cells + np.asarray(offset)
        c = np.where(periodic, np.mod(c, ncell), c)
        valid = np.all((c >= 0) & (c < ncell), axis=1)
        keys = c @ stride
        first = np.searchsorted(sorted_keys, keys, "left")
        count = np.where(valid, np.searchsorted(sorted_keys, keys, "right") - first, 0)
        for k in range(int(count.max(initial=0))):
            rows = np.nonzero(count > k)[0]
            cols = order[first[rows] + k]
            diff = fluid[rows] - wall[cols]
            diff = np.where(periodic, diff - length * np.round(diff / length), diff)
            dist = np.sqrt(np.sum(diff * diff, axis=-1))
            i = int(np.argmin(dist))
            if dist[i] < min(best[1], radius):
                best = (int(rows[i]), float(dist[i]), int(cols[i]))
    return None if best[0] is None else best


def _wall_box(scene: Scene, dtype):
    """The fluid box whose faces are wall surfaces; +-inf where there is none (periodic, open top)."""
    lower = [-math.inf if p else lo for lo, p in zip(scene.lower, scene.periodic)]
    upper = [math.inf if p else hi for hi, p in zip(scene.upper, scene.periodic)]
    if scene.walls == "open_top":
        upper[-1] = math.inf
    return jnp.asarray(lower, dtype), jnp.asarray(upper, dtype)


def build(scene: Scene, dtype=jnp.float32, method: str = "wcsph") -> Setup:
    """Build a preset or user scene: fluid from ``fluid_blocks``, walls from ``walls``.

    ``method="isph"`` builds the model of the projection: incompressible (``k = inf``, the
    paper's limit), or, with ``compressible_projection``, the quadratic volumetric energy of
    eqs. (14)-(15) with bulk modulus :math:`k = \rho_0 c^2` (``c = sound_speed_factor *
    reference_speed``; see :func:`vsph_jax.projection.compliance`); the time step comes from the
    advective, viscous and body-force limits (no acoustic limit: the pressure is implicit).
    """
    check_dtype(scene.name, dtype)
    kernel = make_kernel(scene)
    # an incompressible projection starts at rest density: its hydrostatic pressure comes from the
    # starting solve (projection's init_fn), and a compressed lattice would be a density error, which the
    # standard form's density feedback removes within one step (on SPlisHSPlasH's dam break, 0.5 % at the
    # bottom: the front jumped from 0.97 to 1.06 m by t = 0.05 s)
    incompressible = method == "isph" and not scene.compressible_projection
    fluid = fluid_lattice(scene, compress=scene.hydrostatic_start and not incompressible)
    if fluid.shape[0] == 0:
        _fail(scene.name, "fluid_blocks", scene.fluid_blocks, "the scene has no fluid particles")
    if scene.perturbation > 0:
        fluid = perturb(scene, fluid)
    wall_pos, wall_vel = _wall_particles(scene, kernel)
    return build_from_particles(scene, fluid, _velocity_field(scene, fluid), wall_pos, wall_vel, dtype=dtype,
                                method=method)


def build_from_particles(scene: Scene, fluid_position, fluid_velocity, wall_position=None, wall_velocity=None,
                         dtype=jnp.float32, method: str = "wcsph") -> Setup:
    """Build a scene from explicit particles (the Python API for user-defined scenes).

    Args:
        scene: settings (domain, dx, physics terms); ``fluid_blocks`` and ``walls`` are
            not used to place particles here.
        fluid_position, fluid_velocity: arrays (Nf, d).
        wall_position, wall_velocity: arrays (Nw, d) of boundary particles (optional).
        method: ``"wcsph"`` or ``"isph"`` (see :func:`build`).
    """
    if method not in METHODS:
        _fail(scene.name, "method", method, "allowed: " + ", ".join(map(repr, METHODS)))
    check_dtype(scene.name, dtype)
    d = scene.dim
    fluid_position = np.asarray(fluid_position, np.float64).reshape(-1, d)
    fluid_velocity = np.asarray(fluid_velocity, np.float64).reshape(-1, d)
    if wall_position is None:
        wall_position = np.zeros((0, d))
    wall_position = np.asarray(wall_position, np.float64).reshape(-1, d)
    wall_velocity = np.zeros_like(wall_position) if wall_velocity is None else np.asarray(wall_velocity, np.float64).reshape(-1, d)
    if fluid_position.shape[0] == 0:
        _fail(scene.name, "fluid", 0, "the scene has no fluid particles")
    if fluid_velocity.shape != fluid_position.shape:
        _fail(scene.name, "fluid_velocity", fluid_velocity.shape, f"expected shape {fluid_position.shape}")
    if wall_velocity.shape != wall_position.shape:
        _fail(scene.name, "wall_velocity", wall_velocity.shape, f"expected shape {wall_position.shape}")
    for label, arr in (("fluid_position", fluid_position), ("fluid_velocity", fluid_velocity),
                       ("wall_position", wall_position), ("wall_velocity", wall_velocity)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
            _fail(scene.name, f"{label}[{bad}]", arr[bad].tolist(), "expected finite numbers")

    kernel = make_kernel(scene)
    h = scene.h
    lower, upper = np.asarray(scene.lower), np.asarray(scene.upper)
    periodic = np.asarray(scene.periodic)
    eps = 1e-9 * scene.dx
    outside = np.any(((fluid_position < lower - eps) | (fluid_position > upper + eps)) & ~periodic, axis=-1)
    if np.any(outside):
        bad = int(np.argmax(outside))
        _fail(scene.name, f"fluid particle {bad} position", fluid_position[bad].tolist(),
              f"must lie inside the domain lower={scene.lower}, upper={scene.upper}")
    close = _closest_wall(fluid_position, wall_position, lower, upper, periodic, 0.5 * scene.dx)
    if close is not None:
        bad, dist, wall = close
        _fail(scene.name, f"fluid particle {bad} position", fluid_position[bad].tolist(),
              f"overlaps wall particle {wall} at {wall_position[wall].tolist()} (distance {dist:.3g}); "
              f"fluid and wall particles must be at least dx/2 = {0.5 * scene.dx:.3g} apart")
    layers = boundaries.wall_layers(kernel, h, scene.dx)
    thick = layers * scene.dx
    lo_sp = np.where(periodic, lower, lower - thick)
    hi_sp = np.where(periodic, upper, upper + thick)
    if scene.walls == "open_top" or scene.headroom > 0:
        hi_sp = hi_sp.copy()
        hi_sp[-1] = upper[-1] + max(scene.headroom, thick)
    # the projection evaluates densities at x^{n+1} with the list built at x^n: a wider skin (SKIN)
    if scene.skin == 0 and method == "isph" and scene.constraint == "position":
        _fail(scene.name, "skin", scene.skin, "the position level (constraint = 'position') evaluates densities at "
              "x^{n+1} with the list built at x^n: it needs a skin > 0")
    skin = (SKIN[method] if scene.skin is None else scene.skin) * h
    cutoff = kernel.support * h
    space = make_space(lo_sp, hi_sp, periodic, margin=cutoff + skin + scene.dx)

    mass = boundaries.lattice_mass(kernel, h, scene.dx, scene.rest_density)
    offset_w = np.zeros((wall_position.shape[0],))
    rep_w = np.arange(wall_position.shape[0])
    if wall_position.shape[0]:
        fill = boundaries.lattice(lower, upper, scene.dx)
        offset_w = boundaries.wall_density_offset(space, kernel, h, scene.rest_density, mass, wall_position, fill)
        rep_w = boundaries.wall_representatives(wall_position, lower, upper, periodic, scene.dx)

    n_f, n_w = fluid_position.shape[0], wall_position.shape[0]
    position = np.concatenate([fluid_position, wall_position])
    velocity = np.concatenate([fluid_velocity, wall_velocity])
    kind = np.concatenate([np.full(n_f, FLUID), np.full(n_w, WALL)]).astype(np.int32)
    offset = np.concatenate([np.zeros(n_f), offset_w])

    c = scene.sound_speed_factor * scene.reference_speed
    volumetric = None
    if method == "isph":
        # the projection with the finite bulk modulus of eqs. (14)-(15), k = rho0 c^2, or k = inf
        if scene.compressible_projection:
            volumetric = QuadraticEnergy(allow_tension=True, bulk_modulus=jnp.asarray(scene.rest_density * c * c, dtype))
    elif scene.equation_of_state == "tait":
        volumetric = TaitEnergy.from_sound_speed(jnp.asarray(c, dtype), jnp.asarray(scene.rest_density, dtype),
                                                 gamma=7.0, allow_tension=scene.allow_tension)
    else:
        volumetric = QuadraticEnergy(allow_tension=scene.allow_tension,
                                     bulk_modulus=jnp.asarray(scene.rest_density * c * c, dtype))
    dissipation = []
    if scene.viscosity > 0:
        walls_present = scene.walls != "none"
        dissipation.append(MorrisViscosity(
            viscosity=jnp.asarray(scene.viscosity, dtype), no_slip=scene.no_slip,
            wall_box=_wall_box(scene, dtype) if walls_present else None))
    if scene.artificial_viscosity > 0:
        dissipation.append(ArtificialViscosity(alpha=jnp.asarray(scene.artificial_viscosity, dtype),
                                               sound_speed=jnp.asarray(c, dtype)))
    nu4 = scene.hyperviscosity * scene.viscosity * h * h
    if nu4 > 0:
        dissipation.append(Hyperviscosity(coefficient=jnp.asarray(nu4, dtype)))
    gravity = None if scene.gravity is None else jnp.asarray(scene.gravity, dtype)
    shifting = None
    if scene.shifting > 0:
        shifting = ParticleShifting(coefficient=jnp.asarray(scene.shifting, dtype), scale=scene.shifting_scale,
                                    speed=jnp.asarray(scene.reference_speed, dtype))
    model = Model(kernel=kernel, h=jnp.asarray(h, dtype), rest_density=jnp.asarray(scene.rest_density, dtype),
                  volumetric=volumetric, gravity=gravity, dissipation=tuple(dissipation), shifting=shifting)
    representative = np.concatenate([np.arange(n_f), n_f + rep_w]).astype(np.int32)
    particles = Particles(mass=jnp.full((n_f + n_w,), mass, dtype), kind=jnp.asarray(kind),
                          density_offset=jnp.asarray(offset, dtype), representative=jnp.asarray(representative))
    system = System(particles=particles, model=model, space=space)
    state = State.create(jnp.asarray(position, dtype), jnp.asarray(velocity, dtype))

    g_mag = 0.0 if scene.gravity is None else float(np.linalg.norm(scene.gravity))
    limits = time_step_limits(h, scene.reference_speed, sound_speed=c if method == "wcsph" else None,
                              viscosity=scene.viscosity, gravity=g_mag, cfl=scene.cfl, hyperviscosity=nu4)
    excluded = "advective" if method == "wcsph" else "acoustic"
    dt = scene.dt if scene.dt is not None else min(v for k, v in limits.items() if v is not None and k != excluded)
    return Setup(scene=scene, system=system, state=state, cutoff=cutoff, skin=skin, dt=float(dt),
                 dt_limits=limits, n_fluid=n_f, n_wall=n_w, method=method)
