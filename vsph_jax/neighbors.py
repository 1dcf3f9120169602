r"""Spaces and neighbour lists: the only module that imports jax-md.

Contract:
    * A :class:`Space` describes an axis-aligned domain ``[lower, upper)`` that is
      periodic along chosen axes. Displacements are jax-md's ``space.periodic``
      minimum-image displacements over an *extended* box: along a bounded axis the
      box is the domain plus the wall layers plus a gap wider than the neighbour
      cutoff, so no particle ever sees a periodic image across a bounded axis.
      One code path serves periodic, bounded and mixed scenes. The displacement itself is
      written here, not jax-md's ``space.periodic`` (``mod(dR + L/2, L) - L/2`` on every
      axis): along a bounded axis of the extended box the minimum image is the plain difference,
      and along a periodic one ``dR - L round(dR / L)`` is the same image. Measured on SPlisHSPlasH's
      dam break (6,519 particles, 45 pair slots, float32, this project's CPU on a slow day): jax-md's
      form 5.7-7.0 ms for all pairs, the plain difference 0.7 ms, the rounded one 0.7 ms. The
      neighbour list's metric uses the same function.
    * :class:`NeighborSearch` wraps ``partition.neighbor_list``. ``allocate`` runs
      outside ``jit``; ``update`` runs inside it and the returned list reports
      overflow through :func:`did_overflow`, which the driver checks after every
      chunk of steps (see :mod:`vsph_jax.driver`).
    * jax-md keeps every pair out to ``cutoff + skin``; :class:`Pairs` exposes the
      raw candidate pairs with a validity mask (padding removed). Distance masking
      beyond the kernel support is done by the caller (:mod:`vsph_jax.density`).

We spell it ``neighbor``, as jax-md does.

References:
    Schoenholz & Cubuk, JAX MD (2020), ``jax_md.space`` and ``jax_md.partition``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import warnings
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .kernels import dot

__all__ = [
    "Space",
    "make_space",
    "NeighborSearch",
    "neighbor_search",
    "Pairs",
    "pairs_of",
    "did_overflow",
    "mark_slots_overflow",
    "format_of",
    "NeighborList",
    "snapshot",
    "restore",
]

NeighborList = object  # jax_md.partition.NeighborList; jax-md is imported lazily (its import takes ~15 s)


def _jax_md():
    """jax-md's ``partition`` and ``space``, imported on first use (so that ``vsph --help`` and ``vsph list``
    stay fast) and without jax-md's package ``__init__``.

    That ``__init__`` imports every submodule (energy models with e3nn, scipy and sympy; rigid bodies, which
    compute at import): 15.2 s of a fresh process here (``python -X importtime``, 2026-12-17: ``rigid_body``
    7.7 s, ``energy`` 4.6 s), against 0.1 s for ``partition`` and ``space`` once jax is loaded. Unless jax-md
    is already imported, the package is registered from its spec without running ``__init__``, with a
    module-level ``__getattr__`` that imports a submodule on first access, so ``import jax_md;
    jax_md.energy`` elsewhere in the same process still works (``tests/test_density.py``)."""
    import sys

    if "jax_md" not in sys.modules:
        import importlib
        import importlib.util

        spec = importlib.util.find_spec("jax_md")
        if spec is None:
            raise ImportError("vsph_jax needs jax-md: pip install jax-md")
        package = importlib.util.module_from_spec(spec)  # __path__ set, __init__ not run

        def submodule(name):
            if name.startswith("__"):
                raise AttributeError(name)
            try:
                return importlib.import_module(f"jax_md.{name}")
            except ModuleNotFoundError:
                raise AttributeError(f"module 'jax_md' has no attribute {name!r}") from None

        package.__getattr__ = submodule
        sys.modules["jax_md"] = package
    from jax_md import partition, space

    return partition, space

FORMATS = ("dense", "sparse")
# the pair contractions below are sums, not matrix products: keep them in the arrays' own precision on
# accelerators whose default float32 matmul rounds its inputs (TF32); the CPU computes them exactly either way
_EXACT = jax.lax.Precision.HIGHEST


_CHUNK = 16  # slots a row's keep mask is packed by in _compact_rows (one 16-bit word each)


@functools.lru_cache(maxsize=1)
def _set_bit_table() -> np.ndarray:
    """``table[w * 16 + r]``: the position of the r-th set bit (from 0, lowest first) of the 16-bit word w
    (0 where w has r or fewer set bits), int8, 1 MiB."""
    words = np.arange(1 << _CHUNK, dtype=np.int64)
    bits = (words[:, None] >> np.arange(_CHUNK)) & 1                      # (2^16, 16)
    rank = np.cumsum(bits, axis=1) - 1                                    # rank of each set bit
    table = np.zeros((1 << _CHUNK, _CHUNK), np.int8)
    w, b = np.nonzero(bits)
    table[w, rank[w, b]] = b
    return table.reshape(-1)


def _compact_rows(keep: jax.Array, values: jax.Array, capacity: int, fill) -> tuple[jax.Array, jax.Array]:
    """Each row's ``values`` where ``keep`` (both (N, K)), in order, in the first ``capacity`` slots, ``fill``
    after them, and whether a row kept more than ``capacity`` (those are dropped: an overflow). The dense rebuild
    and :meth:`Pairs.compact` use it.

    The same result as jax-md's dense compaction (a running count along the row and a scatter of each kept value
    to its slot), by gathers: the row's mask is packed into 16-bit words (a product with powers of two, exact in
    float32), their counts' exclusive running sum says which word holds each output slot's value, and a table
    gives the position of the word's r-th set bit. XLA on this CPU runs a scatter one update at a time; the
    scatter of the list's 144 candidates a row was the dearest part of a rebuild (SPlisHSPlasH's dam break at
    t = 0.5 s, 6,519 x 144 candidates into 32 slots, float32, 2026-12-24: 4.4-7.2 ms with the running count by a
    triangular product and the scatter, 2.2-3.6 ms this way, the same lists)."""
    n, k = keep.shape
    if k == 0 or capacity == 0:
        return jnp.full((n, capacity), fill, values.dtype), jnp.any(keep)
    pad = (-k) % _CHUNK
    m = (k + pad) // _CHUNK
    mask = jnp.pad(keep, ((0, 0), (0, pad))).astype(jnp.float32).reshape(n, m, _CHUNK)
    # each word (< 2^16: exact) and its count, two products (not one (N, words, 2) array: no pair-major stacks,
    # see tests/test_explicit.py::test_pair_sums_hold_no_pair_major_vectors)
    words = jnp.einsum("nmb,b->nm", mask, jnp.asarray(2.0 ** np.arange(_CHUNK), jnp.float32),
                       precision=_EXACT).astype(jnp.int32)
    counts = jnp.einsum("nmb,b->nm", mask, jnp.ones(_CHUNK, jnp.float32), precision=_EXACT).astype(jnp.int32)
    before = jnp.einsum("nm,mc->nc", counts.astype(jnp.float32),  # kept values in the words before each word
                        jnp.asarray(np.triu(np.ones((m, m), np.float32), 1)), precision=_EXACT).astype(jnp.int32)
    total = before[:, -1] + counts[:, -1]
    slot = jnp.arange(capacity, dtype=jnp.int32)[None]
    word = jnp.zeros((n, capacity), jnp.int32)  # the word that holds each slot's value: the last starting at or before it
    for c in range(1, m):
        word = word + (before[:, c:c + 1] <= slot).astype(jnp.int32)
    at = jnp.arange(n, dtype=jnp.int32)[:, None] * m + word
    rank = jnp.minimum(slot - before.reshape(-1)[at], _CHUNK - 1)
    bit = jnp.asarray(_set_bit_table())[words.reshape(-1)[at] * _CHUNK + rank].astype(jnp.int32)
    column = jnp.minimum(word * _CHUNK + bit, k - 1)
    out = jnp.where(slot < total[:, None], values.reshape(-1)[jnp.arange(n, dtype=jnp.int32)[:, None] * k + column],
                    jnp.asarray(fill, values.dtype))
    return out, jnp.max(total, initial=0) > capacity


def _minimum_image(d: jax.Array, box, periodic) -> jax.Array:
    """The minimum image of displacements ``d`` (..., dim) in the extended box (see the module docstring)."""
    if not any(periodic):
        return d
    side = Space._row(box, d)
    return jnp.where(Space._row(periodic, d, bool), d - side * jnp.round(d / side), d)


class Space(eqx.Module):
    """Static description of the simulation box; see the module docstring."""

    lower: tuple[float, ...] = eqx.field(static=True)
    upper: tuple[float, ...] = eqx.field(static=True)
    periodic: tuple[bool, ...] = eqx.field(static=True)
    origin: tuple[float, ...] = eqx.field(static=True)
    box: tuple[float, ...] = eqx.field(static=True)
    displacement_fn: Callable = eqx.field(static=True)

    @property
    def dim(self) -> int:
        return len(self.lower)

    def displacement(self, a: jax.Array, b: jax.Array) -> jax.Array:
        """Minimum-image displacement a - b of arrays (..., d) (any matching shapes), in their dtype.

        The plain difference along bounded axes (the extended box holds no image there) and
        ``dR - L round(dR / L)`` along periodic ones, with the box in the positions' dtype (a
        float64 box under x64 would silently promote float32 runs). Its derivative is the
        identity, as for jax-md's ``periodic_displacement``; see the module docstring for why
        it is not that function.
        """
        return _minimum_image(a - b, self.box, self.periodic)

    def axis_displacement(self, a: jax.Array, b: jax.Array, axis: int) -> jax.Array:
        """Component ``axis`` of :meth:`displacement` for coordinate arrays of any matching shapes (the
        component-major form of the pair sums: every array a gather of scalars)."""
        d = a - b
        if not self.periodic[axis]:
            return d
        side = jnp.asarray(self.box[axis], d.dtype)
        return d - side * jnp.round(d / side)

    def wrap(self, position: jax.Array) -> jax.Array:
        """Wrap coordinates into [lower, upper) along periodic axes only."""
        lower = self._row(self.lower, position)
        length = self._row(np.subtract(self.upper, self.lower), position)
        periodic = self._row(self.periodic, position, bool)
        wrapped = lower + jnp.mod(position - lower, length)
        return jnp.where(periodic, wrapped, position)

    @staticmethod
    def _row(values, position, dtype=None):
        """A per-axis constant shaped to broadcast against ``position`` (explicit ranks)."""
        arr = jnp.asarray(values, position.dtype if dtype is None else dtype)
        return arr.reshape((1,) * (position.ndim - 1) + arr.shape)

    def shift(self, position: jax.Array, dr: jax.Array) -> jax.Array:
        """Move particles by ``dr`` and wrap periodic axes (jax-md's shift_fn role)."""
        return self.wrap(position + dr)

    def internal(self, position: jax.Array) -> jax.Array:
        """Coordinates in the jax-md box [0, box) used for cell lists."""
        return jnp.mod(position - self._row(self.origin, position), self._row(self.box, position))

    def inside(self, position: jax.Array, pad: float = 0.0) -> jax.Array:
        """Boolean per particle: within the domain (bounded axes only), widened by ``pad``."""
        lower = self._row(self.lower, position) - pad
        upper = self._row(self.upper, position) + pad
        periodic = self._row(self.periodic, position, bool)
        ok = (position >= lower) & (position <= upper)
        return jnp.all(ok | periodic, axis=-1)


def make_space(lower, upper, periodic, margin: float) -> Space:
    """Build a :class:`Space`.

    Args:
        lower, upper: domain corners, sequences of length ``dim``; along bounded axes
            they should enclose the wall particles too (walls live outside the fluid
            region).
        periodic: one bool per axis.
        margin: extra room added on both sides of each bounded axis (at least the
            neighbour cutoff plus skin, so images never interact; more if particles
            may fly outside the domain, e.g. splashes).
    """
    lower = tuple(float(v) for v in lower)
    upper = tuple(float(v) for v in upper)
    periodic = tuple(bool(p) for p in periodic)
    if not (len(lower) == len(upper) == len(periodic)):
        raise ValueError(
            f"space: lower, upper and periodic must have one entry per axis, got "
            f"lower={lower}, upper={upper}, periodic={periodic}"
        )
    for ax, (lo, hi) in enumerate(zip(lower, upper)):
        if not hi > lo:
            raise ValueError(f"space: upper[{ax}]={hi} must exceed lower[{ax}]={lo}")
    origin = tuple(lo if p else lo - margin for lo, p in zip(lower, periodic))
    box = tuple(
        (hi - lo) if p else (hi - lo + 2.0 * margin) for lo, hi, p in zip(lower, upper, periodic)
    )

    def displacement_fn(a, b, **unused):
        """The neighbour list's metric in the internal box: :meth:`Space.displacement` over ``box``."""
        return _minimum_image(a - b, box, periodic)

    return Space(lower, upper, periodic, origin, box, displacement_fn)


class Pairs(eqx.Module):
    """Candidate neighbour pairs (i, j) with a validity mask.

    Dense format: ``j`` has shape (N, K), row ``i`` is implicit; sparse format: ``i``
    and ``j`` have shape (P,). Only gathers are used for the dense format.
    """

    j: jax.Array
    i: jax.Array | None
    valid: jax.Array
    n: int = eqx.field(static=True)

    @property
    def dense(self) -> bool:
        return self.i is None

    def of_i(self, a: jax.Array) -> jax.Array:
        """Per-pair values of a per-particle array at the first index.

        The solvers call it with scalars per particle only: per-pair vectors are kept by components, never as
        (N, K, d) arrays (see :func:`vsph_jax.density.pair_geometry`). Dense, for vectors (N, d) (kept for
        callers of the API): an outer product with ones, whose transpose (what reverse-mode autodiff sums
        the pairs' cotangents with) is a contraction over the slots; a broadcast's transpose is a reduction
        over the middle axis of (N, K, d), which XLA runs several times slower on this CPU (see
        :meth:`sum_over_j`)."""
        if self.dense:
            if a.ndim == 2 and jnp.issubdtype(a.dtype, jnp.floating):
                return jnp.einsum("nd,k->nkd", a, jnp.ones(self.j.shape[1], a.dtype), precision=_EXACT)
            return jnp.broadcast_to(a[:, None], self.j.shape + a.shape[1:])
        return a[self.i]

    def of_j(self, a: jax.Array) -> jax.Array:
        """Per-pair values of a per-particle array at the second index (padding clamped)."""
        return a[self.j]

    def sum_over_j(self, values: jax.Array) -> jax.Array:
        """Sum per-pair values onto the first particle of each pair (invalid pairs must be zeroed).

        Dense, per-pair vectors (N, K, d) (the solvers pass components, one (N, K) array at a time, summed over
        the minor axis): a contraction with ones over the slots. XLA on this CPU
        runs ``jnp.sum(values, axis=1)`` of a computed (N, K, 2) array several times slower (SPlisHSPlasH's
        dam break, 6,519 x 45 x 2, float32, slow day: ``sum(s[..., None] * g, 1)`` 5.2-6.7 ms,
        ``einsum("nk,nkd->nd", s, g)`` 0.7-0.8 ms, the contraction of the product with ones 0.5-0.8 ms)."""
        if self.dense:
            if values.ndim == 3 and jnp.issubdtype(values.dtype, jnp.floating):
                return jnp.einsum("nkd,k->nd", values, jnp.ones(values.shape[1], values.dtype), precision=_EXACT)
            return jnp.sum(values, axis=1)
        return jax.ops.segment_sum(values, self.i, num_segments=self.n)

    def dot_j(self, block, a) -> jax.Array:
        """sum_j block_ij . a_j for *component-major* per-pair vectors ``block`` (a sequence of d per-pair
        arrays, or one (d, ...pairs) array) and a per-particle vector field given by its d components ``a``
        (a sequence of (N,) arrays).

        Component-major, so that every product is a gather of scalars, a multiply and a row sum over
        the pairs' last axis (dense: the slots). XLA on this CPU runs that form about two times faster
        than pair-major (..., d) blocks with a contraction (``einsum("nkd,nkd->n")``) and the vector
        gather ``a[j]``, and gathering the columns of an (N, d) array (``a[:, c][j]``) lost most of the
        gain (SPlisHSPlasH's dam break, 6,519 x 48 slots, float32, 20 pressure-operator applications in a
        loop: 2.2 ms per application with components throughout, 4.0-4.4 ms with pair-major blocks or
        with the (N, d) columns gathered)."""
        terms = block[0] * self.of_j(a[0])
        for c in range(1, len(block)):
            terms = terms + block[c] * self.of_j(a[c])
        return self.sum_over_j(terms)

    def scale_j(self, block, u: jax.Array) -> tuple:
        """sum_j block_ij u_j for component-major ``block`` (see :meth:`dot_j`) and
        per-particle ``u`` (N,): its d components, each (N,)."""
        uj = self.of_j(u)
        return tuple(self.sum_over_j(block[c] * uj) for c in range(len(block)))


    def compact(self, keep: jax.Array, capacity: int) -> tuple["Pairs", jax.Array]:
        """The pairs where ``keep`` (shaped like ``j``), and whether some were lost.

        Dense: each row's kept pairs move, in order, to the first ``capacity`` slots (jax-md's padding
        index ``n`` after them), by the dense rebuild's compaction (:func:`_compact_rows`); the
        second value is True when a row kept more than ``capacity`` (those pairs are dropped: an
        overflow, reported like the list's own). Sparse: the same pairs with ``keep`` in their mask
        (no smaller list: its segment sums do not depend on the slot count), never an overflow."""
        if not self.dense:
            return Pairs(j=self.j, i=self.i, valid=self.valid & keep, n=self.n), jnp.zeros((), bool)
        j, lost = _compact_rows(keep & self.valid, self.j, capacity, self.n)
        return Pairs(j=j, i=None, valid=j < self.n, n=self.n), lost


def pairs_of(nbrs: NeighborList) -> Pairs:
    """Candidate pairs of a jax-md neighbour list, padding masked out."""
    partition, _ = _jax_md()
    n = nbrs.reference_position.shape[0]
    if partition.is_sparse(nbrs.format):
        i, j = nbrs.idx[0], nbrs.idx[1]
        return Pairs(j=j, i=i, valid=(i < n) & (j < n), n=n)
    return Pairs(j=nbrs.idx, i=None, valid=nbrs.idx < n, n=n)


def format_of(nbrs: NeighborList) -> str:
    """``"dense"`` or ``"sparse"``: the format of an allocated list."""
    partition, _ = _jax_md()
    return "sparse" if partition.is_sparse(nbrs.format) else "dense"


def did_overflow(nbrs: NeighborList) -> jax.Array:
    """True when the list (or its cell list) ran out of capacity; never ignore this."""
    return nbrs.did_buffer_overflow


def mark_slots_overflow(nbrs: NeighborList, lost: jax.Array) -> NeighborList:
    """``nbrs`` with its slots' overflow bit set where ``lost`` (jittable): for a capacity that a step sizes from
    the slots and that ran out (the projection's pairs within the kernel support, ``projection.step_pairs``), so
    that :func:`did_overflow` reports it, the driver's :meth:`NeighborSearch.reallocate` grows the slots and
    :func:`overflow_reason` names them. The bit stays set through later updates and rebuilds, as jax-md's do."""
    partition, _ = _jax_md()
    return dataclasses.replace(nbrs, error=nbrs.error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, lost))


def _error_bits(nbrs: NeighborList) -> int:
    """The list's jax-md error code on the host; a batch of lists (an ensemble) gives every bit any member set."""
    return int(np.bitwise_or.reduce(np.ravel(np.asarray(nbrs.error.code))))


def slot_growth(slots: int, tries: int) -> int:
    """The slots a reallocation adds to a list of ``slots`` at its ``tries``-th try: a quarter, at least 4, each time."""
    return tries * max(4, slots // 4)


def _strained_cell_count(k: int, dim: int, rows: int) -> int:
    """A cell's slots for a lattice block of the fullest cell's ``k`` particles strained by ``rows`` more rows in each
    direction: (round(k^(1/d)) + rows)^d (NeighborSearch.reallocate, and neighbor_search's ``strained_cells``)."""
    return (int(round(k ** (1.0 / dim))) + rows) ** dim


def overflow_reason(nbrs: NeighborList) -> str:
    """Which capacity a list that overflowed ran out of, in words (host side; "" when none did). The error
    code is a set of bits; a batch of lists (an ensemble) reports every bit any member set."""
    partition, _ = _jax_md()
    pec = partition.PartitionErrorCode
    code = _error_bits(nbrs)
    names = [(pec.NEIGHBOR_LIST_OVERFLOW, f"neighbour slots ({int(nbrs.max_occupancy)} a particle, or a capacity "
                                          "sized from them: mark_slots_overflow)"),
             (pec.CELL_LIST_OVERFLOW, f"cell list ({nbrs.cell_list_capacity} a cell)")]
    return " and ".join(text for bit, text in names if code & int(bit))


def snapshot(nbrs: NeighborList) -> dict:
    """The host data that rebuilds ``nbrs`` exactly with :func:`restore` (for checkpoints).

    A freshly allocated list at the current positions is *not* the same list: its reference
    position, capacity and pair order differ, so sums over pairs would differ in round-off.
    A checkpoint keeps the arrays (``idx``, ``reference_position``, the error code) and the
    static capacities (``max_occupancy``, ``cell_list_capacity``).
    """
    return {
        "idx": np.asarray(nbrs.idx),
        "reference_position": np.asarray(nbrs.reference_position),
        "error_code": np.asarray(nbrs.error.code),
        "max_occupancy": int(nbrs.max_occupancy),
        "cell_list_capacity": None if nbrs.cell_list_capacity is None else int(nbrs.cell_list_capacity),
        "format": format_of(nbrs),
    }


def restore(search: "NeighborSearch", data: dict) -> NeighborList:
    """The list that :func:`snapshot` saved, bound to ``search``'s functions.

    Raises:
        ValueError: the snapshot's format differs from ``search``'s.
    """
    partition, _ = _jax_md()
    if data["format"] != search.format:
        raise ValueError(f"neighbor list snapshot has format={data['format']!r}, the search uses {search.format!r}")
    reference = jnp.asarray(data["reference_position"])
    template = search._allocate_internal(reference)  # reference_position is already in the internal box
    return dataclasses.replace(
        template,
        idx=jnp.asarray(data["idx"]),
        reference_position=reference,
        error=partition.PartitionError(jnp.asarray(data["error_code"])),
        max_occupancy=int(data["max_occupancy"]),
        cell_list_capacity=data["cell_list_capacity"],
    )


class NeighborSearch(eqx.Module):
    """A neighbour-list factory bound to a :class:`Space` (see :func:`neighbor_search`)."""

    space: Space = eqx.field(static=True)
    cutoff: float = eqx.field(static=True)
    skin: float = eqx.field(static=True)
    format: str = eqx.field(static=True)
    capacity_multiplier: float = eqx.field(static=True)
    cell_capacity_multiplier: float = eqx.field(static=True)
    cell_list: bool = eqx.field(static=True)  # whether jax-md's cell list is used (decided once, in neighbor_search)
    _fns: object = eqx.field(static=True)
    strained_cells: bool = eqx.field(static=True, default=False)  # see neighbor_search

    def allocate(self, position: jax.Array, extra_capacity: int = 0) -> NeighborList:
        """Build a list with fresh capacity (not jittable).

        A dense list with a cell list is built by :meth:`_allocate_dense`, the rest by jax-md's allocate.
        """
        return self._allocate_internal(self.space.internal(position), extra_capacity)

    def _allocate_internal(self, internal: jax.Array, extra_capacity: int = 0) -> NeighborList:
        if self.format == "dense" and self.cell_list:
            return self._allocate_dense(internal, extra_capacity)
        with jax.numpy_rank_promotion("allow"), _jax_md_int64_scatter():  # jax-md relies on implicit rank promotion
            return self._fns.allocate(internal, extra_capacity=extra_capacity)

    def reallocate(self, position: jax.Array, overflowed: NeighborList, tries: int) -> NeighborList:
        r"""A list with more room than ``overflowed``, which ran out, allocated at ``position`` (not jittable).

        ``tries`` counts the reallocations of the same work (1, 2, ...): each grows more. The driver calls it
        after a chunk overflowed, with the list the chunk returned (its error bits say what ran out) and the
        chunk's initial positions.

        A dense list with a cell list grows only what ran out; the other capacity is kept. The slots, paid
        in every pair sum: the larger of the count at ``position`` times the multiplier and the old slots,
        plus ``tries`` times a quarter of the old (at least 4). The cell list, paid only in a rebuild: a strained
        lattice's count, :math:`(\mathrm{round}(k^{1/d}) + \mathrm{tries})^d` for the fullest cell's count k
        at ``position``, and at least one more than before. A cell that holds an :math:`m^d` block of a lattice
        gains a row in each direction when the flow stretches it (Taylor-Green at 30 per side, cells of
        exactly 3 dx: 9 a cell at allocation, 11 and 14 overflowed, 16 held; the projection's 50 x 50 record,
        25: 31 overflowed, 36 held to t = 2), so one reallocation usually suffices; a fixed multiplier would have to be
        that large in every scene and rebuild (1.24-1.43 times a rebuild, README "Benchmarks"). Growing the
        slots for a cell-list overflow, as jax-md's single extra capacity does, makes every later pair sum
        pay for it. A list whose cell list overflowed counted its pairs short: they are counted afresh with
        the new cell list. A capacity sized from the slots that ran out (the projection's selection of the pairs
        within the support, ``projection.step_pairs``) sets the slots' bit (:func:`mark_slots_overflow`): the
        slots grow. A list that shows no bit at all also grows its slots (a caller that knows of an overflow
        the bits do not record).

        jax-md's own lists (sparse, or a box too small for a cell list) take jax-md's single extra capacity,
        per particle, which grows both: a quarter of the per-particle slots (at least 4) times ``tries``
        (the sparse list's total once asked jax-md for 1e10 slots: Taylor-Green, projection, 50 x 50).
        """
        if tries < 1:
            raise ValueError(f"reallocate: tries counts from 1, got tries={tries!r}")
        old = int(np.shape(overflowed.idx)[-1])
        if not (self.format == "dense" and self.cell_list):
            per_particle = old if self.format == "dense" else max(1, old // position.shape[0])
            return self.allocate(position, extra_capacity=slot_growth(per_particle, tries))
        partition, _ = _jax_md()
        pec = partition.PartitionErrorCode
        code = _error_bits(overflowed)
        internal = self.space.internal(position)
        cells = overflowed.cell_list_capacity
        if code & int(pec.CELL_LIST_OVERFLOW):
            _, filling, _, _ = _dense_allocator(self)
            k, d = int(filling(internal)), internal.shape[1]
            cells = max(cells + 1, _strained_cell_count(k, d, tries))
        # slots grow unless only the cell list ran out (a list without bits: an overflow they do not record)
        slots_ran_out = bool(code & int(pec.NEIGHBOR_LIST_OVERFLOW)) or not code & int(pec.CELL_LIST_OVERFLOW)
        extra = slot_growth(old, tries) if slots_ran_out else 0
        return self._allocate_dense(internal, extra, cell_capacity=cells, min_slots=old)

    def _allocate_dense(self, internal: jax.Array, extra_capacity: int, cell_capacity: int | None = None,
                        min_slots: int = 0) -> NeighborList:
        """jax-md's dense allocation with its cell list, in three compiled functions instead of op by op.

        jax-md allocates eagerly: each of its operations is compiled on its own the first time it meets a
        shape, about 130 compilations and 3.7 s for SPlisHSPlasH's dam break in a fresh process (0.08 s for a
        second allocation at the same shapes), and a scene build allocates once more for its wall densities.
        Here the same three stages each run compiled: the cell occupancy (jax-md's ``count_cell_filling``)
        gives the cell capacity, the candidates of the 3^d cells within ``cutoff + skin`` give the
        occupancy, and :meth:`_rebuild_dense` fills the list. Capacities, pairs, their order, reference
        position and error code equal jax-md's allocation's (tested); only the list's ``update_fn`` is
        jax-md's update for this search rather than its inner function (the same function of the list).
        """
        partition, _ = _jax_md()
        n = internal.shape[0]
        cl_fn, filling, occupancy, rebuild = _dense_allocator(self)
        if cell_capacity is None:
            k = int(filling(internal))
            cell_capacity = int(k * self.cell_capacity_multiplier) + extra_capacity
            if self.strained_cells:  # see neighbor_search
                cell_capacity = max(cell_capacity, _strained_cell_count(k, internal.shape[1], 1))
        candidates = 3 ** internal.shape[1] * cell_capacity
        occupied = int(occupancy(internal, cell_capacity))
        slots = min(max(int(occupied * self.capacity_multiplier), min_slots) + extra_capacity, candidates, n - 1)
        if self.strained_cells and self.skin == 0:
            # the list is the step's pairs within the support (projection.step_pairs): its rows a multiple of 8
            # slots, which XLA runs faster on this CPU than other lengths (see projection.support_capacity). Not for
            # other skin-0 lists (the walls' one-off densities, boundaries): another slot count moves their sums'
            # round-off, and with it every run's (test_rollout's FD error on positions went from 2.2e-6 to 3.2e-5, 2026-12-22)
            slots = min(-(-slots // 8) * 8, candidates, n - 1)
        template = partition.NeighborList(
            jnp.full((n, slots), n, jnp.int32), internal, partition.PartitionError(jnp.zeros((), jnp.uint8)),
            cell_capacity, slots, partition.NeighborListFormat.Dense, self.cutoff + self.skin, cl_fn, self._fns.update)
        return rebuild(internal, template)

    def update(self, position: jax.Array, nbrs: NeighborList) -> NeighborList:
        """Refresh the list (jittable); rebuilds only when a particle moved > skin/2.

        A dense list with a cell list is rebuilt by :meth:`_rebuild_dense` (jax-md's cell list, one
        distance pass, the pairs in jax-md's order); the rest by jax-md's own update.
        """
        internal = self.space.internal(position)
        dense = self.format == "dense" and nbrs.cell_list_fn is not None

        def rebuild(nb):
            if dense:
                return self._rebuild_dense(internal, nb)
            with jax.numpy_rank_promotion("allow"), _jax_md_int64_scatter():
                return self._fns.update(internal, nb)

        if self.skin == 0:
            # rebuilt wherever the particles moved at all, and only there (a driver's chunk ends with an update, which
            # the next step's would repeat; jax-md's own update rebuilds a list without a skin at every call)
            stale = jnp.any(internal != nbrs.reference_position)
        elif dense:
            moved = self.space.displacement_fn(internal, nbrs.reference_position)
            stale = jnp.any(dot(moved, moved) > (0.5 * self.skin) ** 2)
        else:
            return rebuild(nbrs)  # jax-md's update applies the skin itself
        return jax.lax.cond(stale, rebuild, lambda nb: nb, nbrs)

    def _cell_list(self, internal: jax.Array, capacity: int):
        """jax-md's cell list of ``internal`` with ``capacity`` slots a cell (its ``cell_list(...).update``), the
        same buffers, ids and overflow bit, with the particles ordered by cell by one sort of a packed integer key
        (cell hash * N + particle id) instead of jax-md's ``argsort`` of the hashes: the same stable order. XLA on
        this CPU sorts a single int32 operand several times faster than a key with its permutation (6,519
        particles, 2026-12-24: 0.13-0.19 against 0.82-1.33 ms; the whole cell list of SPlisHSPlasH's dam break
        0.35-0.38 against 1.16-1.77 ms). Where the packed key would overflow the hashes' integer type (int32, or
        int64 under JAX's 64-bit mode: cells times particles above about 2 x 10^9 in int32), jax-md's ``argsort``."""
        partition, _ = _jax_md()
        n, dim = internal.shape
        box = _cell_box(self.space)
        _, cell_size, cells_per_side, cell_count = partition._cell_dimensions(dim, box, self.cutoff + self.skin)
        multipliers = partition._compute_hash_constants(dim, cells_per_side)
        with jax.numpy_rank_promotion("allow"):  # jax-md's expressions, so that the cells are its own to the bit
            cells = jnp.mod(jnp.array(internal / cell_size, dtype=jnp.int32), cells_per_side)
            hashes = jnp.sum(cells * multipliers, axis=1)
        ids = jax.lax.iota(hashes.dtype, n)  # int64 under JAX's 64-bit mode (jnp.sum's type), int32 otherwise
        if int(cell_count) * n <= np.iinfo(hashes.dtype).max:
            order = (jnp.sort(hashes * n + ids) % n).astype(jnp.int32)
        else:
            order = jnp.argsort(hashes).astype(jnp.int32)
        ids = ids.astype(jnp.int32)
        slot = hashes[order] * capacity + jnp.mod(ids, capacity)  # jax-md's slots: unique while no cell overflows
        position_buffer = jnp.zeros((cell_count * capacity, dim), internal.dtype).at[slot].set(internal[order])
        id_buffer = jnp.full((cell_count * capacity, 1), n, jnp.int32).at[slot].set(order[:, None])
        occupancy = jax.ops.segment_sum(jnp.ones_like(hashes), hashes, cell_count)
        return partition.CellList(
            partition.unflatten_cell_buffer(position_buffer, cells_per_side, dim),
            partition.unflatten_cell_buffer(id_buffer, cells_per_side, dim),
            cells, {}, jnp.max(occupancy) > capacity, capacity, cell_size, None)

    def _dense_candidates(self, internal: jax.Array, cl) -> tuple[jax.Array, jax.Array]:
        """The candidates of each particle's 3^d cells in jax-md's order (the cells of its
        ``_neighboring_cells_arr``, each cell's slots in turn), (N, 3^d x cell capacity) ids, and which are
        other particles within ``cutoff + skin``."""
        n, dim = internal.shape
        cap = cl.id_buffer.shape[dim]
        buf_shape = cl.id_buffer.shape[:dim]
        cells_per_side = jnp.asarray(buf_shape[::-1], jnp.int32).reshape(1, 1, dim)
        shifts = np.stack(np.meshgrid(*([np.arange(-1, 2)] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
        cell = jnp.mod(cl.particle_cell_id[:, None, :] + jnp.asarray(shifts, jnp.int32)[None], cells_per_side)
        hash_mult = np.cumprod([1] + [buf_shape[dim - i] for i in range(1, dim)])
        cell_1d = jnp.sum(cell * jnp.asarray(hash_mult, jnp.int32).reshape(1, 1, dim), axis=2).reshape(-1)
        ids = cl.id_buffer.reshape((-1, cap))[cell_1d].reshape(n, -1)
        # the candidates' coordinates axis by axis (gathers of scalars, no (N, K, d) array: see density.pair_geometry)
        buffer = cl.position_buffer.reshape((-1, cap, dim))
        r2 = 0.0
        for axis in range(dim):
            other = buffer[:, :, axis][cell_1d].reshape(n, -1)
            r2 = r2 + self.space.axis_displacement(internal[:, axis][:, None], other, axis) ** 2
        r = self.cutoff + self.skin
        return ids, (r2 < r * r) & (ids < n) & (ids != jnp.arange(n, dtype=ids.dtype)[:, None])

    def _rebuild_dense(self, internal: jax.Array, nbrs: NeighborList) -> NeighborList:
        """jax-md's dense rebuild with its cell list, computing each candidate's distance once.

        jax-md's own rebuild measures every candidate pair twice (once when it gathers the 3^d
        cells' candidates, again when it prunes them) with its ``square_distance``, a reduction over
        the spatial axis that XLA runs slowly on this CPU (see :func:`~vsph_jax.kernels.dot`). This
        one gathers the same candidates in the same order (the cells of ``_neighboring_cells_arr``,
        each cell's slots in turn), keeps those within ``cutoff + skin`` and compacts them with
        jax-md's cumulative-sum scatter, so the list equals jax-md's. Measured on SPlisHSPlasH's dam
        break (6,519 particles, float32, slow day): see README (Benchmarks).
        """
        partition, _ = _jax_md()
        pec = partition.PartitionErrorCode
        cl = self._cell_list(internal, nbrs.cell_list_capacity)
        n = internal.shape[0]
        ids, ok = self._dense_candidates(internal, cl)
        idx, lost = _compact_rows(ok, ids.astype(nbrs.idx.dtype), nbrs.max_occupancy, n)
        err = nbrs.error.update(pec.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
        err = err.update(pec.NEIGHBOR_LIST_OVERFLOW, lost)
        return dataclasses.replace(nbrs, idx=idx, reference_position=internal, error=err)


@contextlib.contextmanager
def _jax_md_int64_scatter():
    """Silence one FutureWarning of jax-md's own code, and only it: under JAX's 64-bit mode its dense list without a
    cell list (``partition.prune_neighbor_list_dense``: ``out_idx.at[p_index, index].set(idx)``) scatters int64 ids
    into its int32 list, which JAX (0.10) warns "will result in an error" in a future release. The list is right (the
    ids fit in int32); if a JAX release makes it an error, that jax-md path (a dense list in a box too small for a
    cell list, float64) needs our own prune, as the dense list with a cell list has (:meth:`NeighborSearch._rebuild_dense`)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
        yield


def _cell_box(space: Space) -> np.ndarray:
    """The box as jax-md's ``cell_list`` takes it (``np.array(jnp.asarray(box)).reshape(1, -1)``: JAX's default float
    type), without staging an array into a trace: the cell sizes of :meth:`NeighborSearch._cell_list` and of the
    allocation's cell filling are then jax-md's to the bit."""
    return np.asarray(space.box, dtype=jax.dtypes.canonicalize_dtype(np.float64)).reshape(1, -1)


@functools.lru_cache(maxsize=64)
def _dense_allocator(search: NeighborSearch):
    """The compiled stages of :meth:`NeighborSearch._allocate_dense` for one search, kept so that a second
    allocation at the same shapes compiles nothing: jax-md's cell-list functions (one object, so lists
    allocated by one search share their tree structure), the cell occupancy's maximum, the occupancy of the
    candidates within ``cutoff + skin`` for a given cell capacity, and the dense rebuild."""
    partition, _ = _jax_md()
    r = search.cutoff + search.skin
    box = _cell_box(search.space)
    cl_fn = partition.cell_list(jnp.asarray(search.space.box), r, search.cell_capacity_multiplier)

    def occupancy(p, cell_capacity):
        return jnp.max(jnp.sum(search._dense_candidates(p, search._cell_list(p, cell_capacity))[1], axis=1))

    def filling(p):
        with jax.numpy_rank_promotion("allow"):
            return jnp.max(partition.count_cell_filling(p, box, r))

    return cl_fn, jax.jit(filling), jax.jit(occupancy, static_argnums=1), jax.jit(search._rebuild_dense)


def neighbor_search(
    space: Space,
    cutoff: float,
    skin: float,
    format: str = "dense",
    capacity_multiplier: float = 1.25,
    cell_capacity_multiplier: float | None = None,
    strained_cells: bool = False,
) -> NeighborSearch:
    """Neighbour lists holding all pairs within ``cutoff + skin``.

    Args:
        space: the box.
        cutoff: kernel support radius (2h).
        skin: extra radius; the list is rebuilt only when some particle has moved more
            than ``skin / 2`` since the last build.
        format: ``"dense"`` (N x K index matrix, reductions are gathers and row sums) or
            ``"sparse"`` (pair list, reductions are ``segment_sum`` scatters). Dense is
            the default; see ``examples/bench_explicit.py`` and README.md for the measurement.
        capacity_multiplier: head room allocated beyond the current occupancy: each particle's
            slots over the most pairs a particle has at allocation.
        cell_capacity_multiplier: the cell list's slots over the fullest cell at allocation;
            default ``capacity_multiplier``. The two run out for different reasons (a strained
            lattice brings a new shell of neighbours within ``cutoff + skin``, or a new row of
            particles into a cell) and cost differently: every pair sum runs over the slots, only a
            rebuild over the cell list. A sparse list is jax-md's, whose one multiplier serves both:
            it gets the larger of the two. The cell list's capacity sets the order of each particle's
            pairs (jax-md's slot assignment; the pairs themselves do not change), so it changes sums by
            round-off; the slot count does not (measured, README "Validation", Taylor-Green).
        strained_cells: a dense list's cell list at allocation holds at least a lattice strained by a row in
            each direction, (round(k^(1/d)) + 1)^d a cell for the fullest cell's k (the rule of
            :meth:`NeighborSearch.reallocate` from the start), and with ``skin = 0`` its rows a multiple of 8
            slots. For a list rebuilt at every step (``skin = 0``: ``scenes.Setup.neighbor_search`` asks for it),
            whose cells are the support's size and hold a few rows:
            SPlisHSPlasH's dam break with ``--cfl 0.75`` and skin 0 overflowed its 11 a cell at jax-md's 1.25 at
            t = 0.17 s, and the reallocation, its recompilation and the redone chunk made the run slower than with
            the default skin; 16 held to t = 1 s (2026-12-22).
    """
    if format not in FORMATS:
        raise ValueError(f"neighbor format must be one of {FORMATS}, got format={format!r}")
    if not cutoff > 0:
        raise ValueError(f"neighbor cutoff must be positive, got cutoff={cutoff!r}")
    if not skin >= 0:
        raise ValueError(f"neighbor skin must be non-negative, got skin={skin!r}")
    if cell_capacity_multiplier is None:
        cell_capacity_multiplier = capacity_multiplier
    for name, value in (("capacity_multiplier", capacity_multiplier),
                        ("cell_capacity_multiplier", cell_capacity_multiplier)):
        if not value >= 1:
            raise ValueError(f"neighbor {name} must be >= 1, got {name}={value!r}")
    partition, _ = _jax_md()
    box = np.asarray(space.box)
    r = cutoff + skin
    # jax-md's cell list needs at least three cells per side: its own test (``all(r < box / 3)``), made once here
    cell_list = bool(np.all(r < box / 3.0))
    fmt = partition.NeighborListFormat.Dense if format == "dense" else partition.NeighborListFormat.Sparse
    fns = partition.neighbor_list(
        space.displacement_fn,
        jnp.asarray(box),
        r_cutoff=cutoff,
        dr_threshold=skin,
        capacity_multiplier=max(capacity_multiplier, cell_capacity_multiplier),
        disable_cell_list=not cell_list,
        format=fmt,
    )
    return NeighborSearch(space, float(cutoff), float(skin), format, float(capacity_multiplier),
                          float(cell_capacity_multiplier), cell_list, fns, bool(strained_cells))
