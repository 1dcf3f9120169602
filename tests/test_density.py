"""Summation density (eq. 4) and its rate (eq. 35) against independent computations."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import boundaries
from vsph_jax.density import density_jacobian, density_rate, pair_geometry, summation_density, support_pairs
from vsph_jax.kernels import CubicSpline, WendlandC2
from vsph_jax.neighbors import did_overflow, make_space, mark_slots_overflow, neighbor_search, overflow_reason, pairs_of

import reference

# The library's sums are compiled where they run (inside a step); here each is compiled whole too (eqx.filter_jit:
# the space and kernel static): run op by op, a sum compiles each of its operations apart, several times longer.
density_of = eqx.filter_jit(summation_density)
rate_of = eqx.filter_jit(density_rate)
support_of = eqx.filter_jit(support_pairs)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fmt", ["dense", "sparse"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_lattice_density_equals_independent_sum(dim, fmt, dtype, tol):
    dx, n = 0.1, 8 if dim == 2 else 6
    L = n * dx
    pos = boundaries.lattice([0.0] * dim, [L] * dim, dx)
    h = 1.3 * dx
    space = make_space([0.0] * dim, [L] * dim, [True] * dim, margin=0.0)
    search = neighbor_search(space, 2 * h, 0.1 * h, format=fmt)
    x = jnp.asarray(pos, dtype)
    nbrs = search.allocate(x)
    m = jnp.full((pos.shape[0],), 1.0, dtype)
    rho = density_of(x, m, pairs_of(nbrs), space, CubicSpline(dim=dim), jnp.asarray(h, dtype))
    # independent: sum over the infinite lattice of W(|k| dx) (all particles equal)
    k = np.arange(-4, 5) * dx
    offs = np.stack(np.meshgrid(*[k] * dim, indexing="ij"), -1).reshape(-1, dim)
    expected = np.sum(reference.cubic_spline(np.linalg.norm(offs, axis=-1), h, dim))
    np.testing.assert_allclose(np.asarray(rho), expected, rtol=tol[dtype]["rel"])


@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_mass_gives_rest_density(dim):
    for kernel in (CubicSpline(dim=dim), WendlandC2(dim=dim)):
        dx, h, rho0 = 0.05, 0.065, 1000.0
        m = boundaries.lattice_mass(kernel, h, dx, rho0)
        n = 8 if dim == 2 else 6
        L = n * dx
        pos = jnp.asarray(boundaries.lattice([0.0] * dim, [L] * dim, dx))
        space = make_space([0.0] * dim, [L] * dim, [True] * dim, margin=0.0)
        nbrs = neighbor_search(space, 2 * h, 0.0).allocate(pos)
        rho = density_of(pos, jnp.full((pos.shape[0],), m), pairs_of(nbrs), space, kernel, jnp.asarray(h))
        np.testing.assert_allclose(np.asarray(rho), rho0, rtol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_random_density_and_rate_match_brute_force(dim):
    rng = np.random.default_rng(3)
    n, L = 150 if dim == 2 else 200, 1.0
    pos = rng.uniform(0, L, size=(n, dim))
    vel = rng.normal(size=(n, dim))
    mass = rng.uniform(0.5, 1.5, size=n)
    h = 0.12 if dim == 2 else 0.18
    space = make_space([0.0] * dim, [L] * dim, [True] + [False] * (dim - 1), margin=0.5)
    lengths = [L] + [None] * (dim - 1)
    for fmt in ("dense", "sparse"):
        search = neighbor_search(space, 2 * h, 0.05, format=fmt)
        nbrs = search.allocate(jnp.asarray(pos))
        pairs = pairs_of(nbrs)
        rho = density_of(jnp.asarray(pos), jnp.asarray(mass), pairs, space, CubicSpline(dim=dim), jnp.asarray(h))
        np.testing.assert_allclose(np.asarray(rho), reference.density(pos, mass, h, lengths), rtol=1e-12)
        rate = rate_of(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(mass), pairs, space, CubicSpline(dim=dim),
                            jnp.asarray(h))
        g = reference.grad_w(reference.displacements(pos, lengths), h, dim)
        v_ab = vel[:, None, :] - vel[None, :, :]
        expected = np.einsum("b,abk,abk->a", mass, g, v_ab)  # eq. (35)
        np.testing.assert_allclose(np.asarray(rate), expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())


def test_pairs_beyond_support_are_masked():
    """jax-md keeps pairs out to cutoff + skin; a huge skin must not change the density."""
    rng = np.random.default_rng(0)
    pos = jnp.asarray(rng.uniform(0, 1, size=(120, 2)))
    space = make_space([0.0, 0.0], [1.0, 1.0], [True, True], margin=0.0)
    h = jnp.asarray(0.05)
    k = CubicSpline(dim=2)
    m = jnp.ones((120,))
    tight = density_of(pos, m, pairs_of(neighbor_search(space, 0.1, 0.0).allocate(pos)), space, k, h)
    loose = density_of(pos, m, pairs_of(neighbor_search(space, 0.1, 0.2).allocate(pos)), space, k, h)
    np.testing.assert_allclose(np.asarray(loose), np.asarray(tight), rtol=1e-14)


def test_jax_md_lists_raise_no_future_warning_under_x64():
    """jax-md's dense list without a cell list (a box under three cutoffs a side) scatters int64 ids into its int32
    list under JAX's 64-bit mode, which JAX warns will become an error: neighbors._jax_md_int64_scatter silences that
    one warning around jax-md's allocate and update, and the list is still jax-md's (every pair within reach)."""
    import warnings

    rng = np.random.default_rng(1)
    pos = jnp.asarray(rng.uniform(0, 0.25, size=(40, 2)))
    space = make_space([0.0, 0.0], [0.25, 0.25], [True, True], margin=0.0)
    search = neighbor_search(space, 0.1, 0.02)
    assert not search.cell_list and jax.config.jax_enable_x64
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        nbrs = search.allocate(pos)
        nbrs = jax.jit(search.update)(pos + 0.02, nbrs)
    d = np.asarray(pos + 0.02)[:, None] - np.asarray(pos + 0.02)[None]
    d -= 0.25 * np.round(d / 0.25)
    within = (np.linalg.norm(d, axis=-1) < 0.12) & ~np.eye(40, dtype=bool)
    idx = np.asarray(nbrs.idx)
    for i in range(40):
        assert set(idx[i][idx[i] < 40]) == set(np.flatnonzero(within[i])), i


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fmt", ["dense", "sparse"])
def test_density_jacobian_equals_autodiff(dim, fmt):
    """The per-pair Jacobian's G w and G^T u (gathers over the symmetric list) equal jax.jvp and
    jax.vjp of the summation density, with and without a mask of pairs that count, on a box
    periodic along x and bounded elsewhere, with unequal masses and a skin (pairs beyond 2h)."""
    rng = np.random.default_rng(5)
    n, L = 150 if dim == 2 else 200, 1.0
    pos = jnp.asarray(rng.uniform(0, L, size=(n, dim)))
    w = jnp.asarray(rng.normal(size=(n, dim)))
    u = jnp.asarray(rng.normal(size=n))
    mass = jnp.asarray(rng.uniform(0.5, 1.5, size=n))
    fluid = jnp.asarray(rng.uniform(size=n) < 0.6)
    h = jnp.asarray(0.12 if dim == 2 else 0.18)
    kernel = CubicSpline(dim=dim)
    space = make_space([0.0] * dim, [L] * dim, [True] + [False] * (dim - 1), margin=0.5)
    pairs = pairs_of(neighbor_search(space, 2 * float(h), 0.05, format=fmt).allocate(pos))
    live = pairs.of_i(fluid) | pairs.of_j(fluid)

    def rho_fn(x, frozen):
        g = pair_geometry(x, pairs, space, kernel, h)
        wgt = jnp.where(g.mask, kernel(g.r, h), 0.0)
        wgt = jnp.where(live, wgt, jax.lax.stop_gradient(wgt)) if frozen else wgt
        return mass * kernel(jnp.zeros(()), h) + pairs.sum_over_j(wgt * pairs.of_j(mass))

    def both(x, w, u, frozen):  # the Jacobian's products and autodiff's, compiled whole
        geom = pair_geometry(x, pairs, space, kernel, h)
        jac = density_jacobian(geom, mass, kernel, h, live=live if frozen else None)
        gw = jax.jvp(lambda y: rho_fn(y, frozen), (x,), (w,))[1]
        gtu = jax.vjp(lambda y: rho_fn(y, frozen), x)[1](u)[0]
        return jac.jvp(w), gw, jac.vjp(u), gtu, geom.mask

    for frozen in (False, True):
        jw, gw, ju, gtu, mask = jax.jit(both, static_argnums=3)(pos, w, u, frozen)
        np.testing.assert_allclose(np.asarray(jw), np.asarray(gw), rtol=0, atol=1e-12 * float(jnp.abs(gw).max()))
        np.testing.assert_allclose(np.asarray(ju), np.asarray(gtu), rtol=0, atol=1e-12 * float(jnp.abs(gtu).max()))
    assert float(jnp.abs(gtu).max()) > 0 and bool(jnp.any(~live & mask))  # the mask removed some pairs


@pytest.mark.parametrize("dim, periodic", [(2, (True, True)), (2, (True, False)), (3, (False, True, False))])
def test_dense_rebuild_equals_jax_md(dim, periodic):
    """NeighborSearch._rebuild_dense (one distance pass) gives jax-md's pairs in jax-md's order, and both flag an
    overflow when the capacity is cut: a jax-md upgrade that changes its cell order or compaction shows here."""

    rng = np.random.default_rng(7)
    n_side = 12 if dim == 2 else 10  # jax-md's cell list needs a box of 3 (cutoff + skin)
    L = 1.0
    dx = L / n_side
    pos = boundaries.lattice([0.0] * dim, [L] * dim, dx)
    space = make_space([0.0] * dim, [L] * dim, list(periodic), margin=0.0 if all(periodic) else 0.3)
    h = 1.3 * dx
    search = neighbor_search(space, 2 * h, 0.3 * h, format="dense")
    x0 = jnp.asarray(pos)
    nbrs = search.allocate(x0, extra_capacity=16)  # room for the jitter's compressions (a lattice's own count is tight)
    assert nbrs.cell_list_fn is not None  # the cell-list path is the one rebuilt by hand
    x1 = space.wrap(x0 + jnp.asarray(rng.normal(scale=0.2 * dx, size=pos.shape)))  # some moved beyond skin / 2
    internal = space.internal(x1)
    rebuild = jax.jit(search._rebuild_dense)  # compiled, as the driver runs it (op by op it takes much longer)
    ours = rebuild(internal, nbrs)
    # its cell list (one sort of packed keys) is jax-md's to the bit, overflow bit included
    for capacity in (nbrs.cell_list_capacity, 2):
        mine = jax.jit(search._cell_list, static_argnums=1)(internal, capacity)
        with jax.numpy_rank_promotion("allow"):
            ref = nbrs.cell_list_fn.update(internal, capacity)
        for field in ("position_buffer", "id_buffer", "particle_cell_id", "did_buffer_overflow"):
            np.testing.assert_array_equal(np.asarray(getattr(mine, field)), np.asarray(getattr(ref, field)))
        assert bool(mine.did_buffer_overflow) == (capacity == 2)
    with jax.numpy_rank_promotion("allow"):
        theirs = jax.jit(search._fns.update)(internal, nbrs)
    assert not bool(did_overflow(ours)) and not bool(did_overflow(theirs))
    np.testing.assert_array_equal(np.asarray(ours.idx), np.asarray(theirs.idx))
    np.testing.assert_array_equal(np.asarray(ours.reference_position), np.asarray(theirs.reference_position))
    np.testing.assert_array_equal(np.asarray(search.update(x1, nbrs).idx), np.asarray(theirs.idx))  # via update
    # the compiled allocation (NeighborSearch._allocate_dense) equals jax-md's eager one, with and without
    # extra capacity, on the lattice and on the jittered positions
    for x, extra in ((x0, 16), (x0, 0), (x1, 3)):
        mine = search.allocate(x, extra_capacity=extra)
        with jax.numpy_rank_promotion("allow"):
            ref = search._fns.allocate(space.internal(x), extra_capacity=extra)
        for field in ("max_occupancy", "cell_list_capacity", "cell_size", "format"):
            assert getattr(mine, field) == getattr(ref, field), (field, extra)
        for field in ("idx", "reference_position"):
            np.testing.assert_array_equal(np.asarray(getattr(mine, field)), np.asarray(getattr(ref, field)))
        assert int(mine.error.code) == int(ref.error.code)
        assert mine.cell_list_fn is not None
    # cut the capacity below the occupancy: both must report the overflow (never silently drop pairs)
    k = int(np.max(np.sum(np.asarray(theirs.idx) < pos.shape[0], axis=1)))
    small = dataclasses.replace(nbrs, idx=nbrs.idx[:, : k - 2], max_occupancy=k - 2)
    assert bool(did_overflow(rebuild(internal, small)))
    with jax.numpy_rank_promotion("allow"):
        assert bool(did_overflow(search._fns.update(internal, small)))


def test_cell_capacity_is_its_own_multiplier_and_overflows_are_named():
    """neighbor_search's two head rooms: the cell multiplier sizes the cell list and leaves each particle's slots
    alone; overflow_reason names which of the two a list ran out of (the driver's warning says which scene field to
    raise), and neither a valid list nor a bad multiplier passes silently."""
    pos = jnp.asarray(boundaries.lattice([0.0, 0.0], [1.0, 1.0], 1.0 / 12))
    space = make_space([0.0, 0.0], [1.0, 1.0], [True, True], margin=0.0)
    h = 1.3 / 12
    plain = neighbor_search(space, 2 * h, 0.3 * h).allocate(pos)
    roomy = neighbor_search(space, 2 * h, 0.3 * h, cell_capacity_multiplier=2.0).allocate(pos)
    assert roomy.max_occupancy == plain.max_occupancy
    assert roomy.cell_list_capacity > plain.cell_list_capacity
    assert not bool(did_overflow(plain)) and overflow_reason(plain) == ""
    search, internal = neighbor_search(space, 2 * h, 0.3 * h), space.internal(pos)
    k = int(np.max(np.sum(np.asarray(plain.idx) < pos.shape[0], axis=1)))  # the most pairs a particle has
    assert plain.max_occupancy > k
    rebuild = jax.jit(search._rebuild_dense)
    slots = rebuild(internal, dataclasses.replace(plain, idx=plain.idx[:, : k - 2], max_occupancy=k - 2))
    assert bool(did_overflow(slots)) and overflow_reason(slots).startswith("neighbour slots")
    cells = rebuild(internal, dataclasses.replace(plain, cell_list_capacity=1))
    assert bool(did_overflow(cells)) and overflow_reason(cells).startswith("cell list")
    batch = dataclasses.replace(slots, error=jax.tree.map(lambda a, b: jnp.stack([a, b]), slots.error, cells.error))
    assert "neighbour slots" in overflow_reason(batch) and "cell list" in overflow_reason(batch)  # any member's bits
    for name in ("capacity_multiplier", "cell_capacity_multiplier"):
        with pytest.raises(ValueError, match=f"{name}=0.5"):
            neighbor_search(space, 2 * h, 0.3 * h, **{name: 0.5})


def test_reallocation_grows_only_what_ran_out():
    """NeighborSearch.reallocate (the driver's rule after an overflow): a cell-list overflow grows the cell list to a
    strained lattice's count, (round(k^(1/d)) + tries)^d for the fullest cell's k, and keeps the slots; a slots
    overflow grows the slots by tries x a quarter (at least 4) and keeps the cell list; the new lists hold every pair
    and do not overflow; a capacity sized from the slots that ran out (mark_slots_overflow) sets the slots' bit, which
    stays through a rebuild, and grows the slots, as a list without bits does; a sparse list grows through jax-md's
    single extra capacity."""
    pos = jnp.asarray(boundaries.lattice([0.0, 0.0], [1.0, 1.0], 1.0 / 12))
    space = make_space([0.0, 0.0], [1.0, 1.0], [True, True], margin=0.0)
    h = 1.3 / 12
    search = neighbor_search(space, 2 * h, 0.3 * h)
    internal = space.internal(pos)
    plain = search.allocate(pos)
    rebuild = jax.jit(search._rebuild_dense)
    per_side = int(np.floor(1.0 / (search.cutoff + search.skin)))  # jax-md's cells: the box over whole cells
    cell_of = np.floor(np.asarray(internal) * per_side).astype(int)
    k = int(np.max(np.unique(cell_of[:, 0] * per_side + cell_of[:, 1], return_counts=True)[1]))  # the fullest cell

    def pairs(nbrs):
        idx = np.asarray(nbrs.idx)
        return {(a, b) for a, row in enumerate(idx) for b in row if b < pos.shape[0]}

    cut = rebuild(internal, dataclasses.replace(plain, cell_list_capacity=k - 1))
    assert overflow_reason(cut).startswith("cell list")
    for tries in (1, 2):
        grown = search.reallocate(pos, cut, tries)
        assert grown.cell_list_capacity == (round(k ** 0.5) + tries) ** 2 and grown.max_occupancy == plain.max_occupancy
        assert not bool(did_overflow(grown)) and pairs(grown) == pairs(plain)
    slots = int(np.max(np.sum(np.asarray(plain.idx) < pos.shape[0], axis=1))) - 2  # below the most pairs a particle has
    short = rebuild(internal, dataclasses.replace(plain, idx=plain.idx[:, :slots], max_occupancy=slots))
    assert overflow_reason(short).startswith("neighbour slots")
    for tries in (1, 3):
        grown = search.reallocate(pos, short, tries)
        assert grown.max_occupancy == plain.max_occupancy + tries * max(4, slots // 4)
        assert grown.cell_list_capacity == plain.cell_list_capacity
        assert not bool(did_overflow(grown)) and pairs(grown) == pairs(plain)
    # a capacity sized from the slots (the projection's support selection) ran out: the slots' bit, kept by a rebuild
    marked = jax.jit(mark_slots_overflow)(plain, jnp.asarray(True))
    assert not bool(did_overflow(jax.jit(mark_slots_overflow)(plain, jnp.asarray(False))))
    assert bool(did_overflow(marked)) and bool(did_overflow(rebuild(internal, marked)))
    assert overflow_reason(rebuild(internal, marked)).startswith("neighbour slots")
    for overflowed in (marked, plain):  # the bit, and no bit at all: the slots grow
        grown = search.reallocate(pos, overflowed, 1)
        assert grown.max_occupancy == plain.max_occupancy + max(4, plain.max_occupancy // 4)
        assert grown.cell_list_capacity == plain.cell_list_capacity and not bool(did_overflow(grown))
    sparse = neighbor_search(space, 2 * h, 0.3 * h, format="sparse")
    small = sparse.allocate(pos)
    assert sparse.reallocate(pos, small, 1).idx.shape[-1] > small.idx.shape[-1]
    with pytest.raises(ValueError, match="tries=0"):
        search.reallocate(pos, cut, 0)


@pytest.mark.parametrize("fmt", ["dense", "sparse"])
def test_support_pairs_keep_exactly_the_pairs_within_2h(fmt):
    """support_pairs: the pairs within the kernel support, each row's in the list's order in its first slots
    (dense), the same density as the whole list; a capacity below a row's count reports the overflow."""
    rng = np.random.default_rng(11)
    dx = 0.1
    pos = boundaries.lattice([0.0, 0.0], [1.2, 1.2], dx) + rng.normal(scale=0.15 * dx, size=(144, 2))
    space = make_space([0.0, 0.0], [1.2, 1.2], [True, False], margin=0.5)
    kernel, h = CubicSpline(dim=2), jnp.asarray(1.3 * dx)
    search = neighbor_search(space, 2 * float(h), 0.6 * float(h), format=fmt)
    x = jnp.asarray(pos)
    pairs = pairs_of(search.allocate(x))
    mass = jnp.full((pos.shape[0],), 1.0)
    n = pos.shape[0]
    # reference: the list's own pairs within 2h, in order
    j_all = np.asarray(pairs.j)
    i_all = np.repeat(np.arange(n)[:, None], j_all.shape[1], 1) if pairs.dense else np.asarray(pairs.i)
    valid = np.asarray(pairs.valid)
    d = np.asarray(space.displacement(x[np.minimum(i_all, n - 1)], x[np.minimum(j_all, n - 1)]))
    within = valid & ((d**2).sum(-1) < (2 * float(h)) ** 2)
    counts = np.bincount(i_all[within], minlength=n)
    capacity = int(counts.max()) + 1
    kept, lost = support_of(x, pairs, space, kernel, h, capacity)
    assert not bool(lost)
    if fmt == "dense":
        assert kept.j.shape == (n, capacity) and capacity < j_all.shape[1]
        for a in range(n):
            want = j_all[a][within[a]]
            got = np.asarray(kept.j[a])[np.asarray(kept.valid[a])]
            np.testing.assert_array_equal(got, want)
            assert np.all(np.asarray(kept.j[a])[len(want):] == n)  # padding after them
    else:
        np.testing.assert_array_equal(np.asarray(kept.valid), within)
    rho_all = density_of(x, mass, pairs, space, kernel, h)
    rho_kept = density_of(x, mass, kept, space, kernel, h)
    np.testing.assert_allclose(np.asarray(rho_kept), np.asarray(rho_all), rtol=1e-6)
    if fmt == "dense":
        _, lost = support_of(x, pairs, space, kernel, h, int(counts.max()))  # exactly enough
        assert not bool(lost)
        _, lost = support_of(x, pairs, space, kernel, h, int(counts.max()) - 1)
        assert bool(lost)


@pytest.mark.parametrize("k", [1, 7, 16, 33, 48, 100, 180])
def test_compact_rows_equals_the_running_count_and_scatter(k):
    """The compaction by packed words and a set-bit table (neighbors._compact_rows) gives each row's kept values in
    order, then the fill, and flags a row that kept more than the capacity, exactly as jax-md's running count and
    scatter do: rows full, empty and in between, capacities below, at and above the fullest row."""
    from vsph_jax.neighbors import _compact_rows

    rng = np.random.default_rng(k)
    keep = rng.random((257, k)) < 0.4
    keep[3] = True   # a full row
    keep[4] = False  # an empty one
    values = rng.integers(0, 10_000, (257, k)).astype(np.int32)
    most = int(keep.sum(axis=1).max())
    for capacity in sorted({1, max(most - 1, 1), most, most + 5}):
        want = np.full((257, capacity + 1), -1, np.int32)
        for row in range(257):  # the reference: jax-md's running count, each kept value to its slot
            slots = np.cumsum(keep[row]) - 1
            for col in np.nonzero(keep[row])[0]:
                want[row, min(slots[col], capacity)] = values[row, col]
        got, lost = _compact_rows(jnp.asarray(keep), jnp.asarray(values), capacity, -1)
        np.testing.assert_array_equal(np.asarray(got), want[:, :capacity])
        assert bool(lost) == (most > capacity)


def test_jax_md_without_its_package_init():
    """neighbors._jax_md loads jax-md's partition and space without jax-md's __init__ (15 s of imports) and
    leaves a package whose other submodules still import on attribute access (a fresh process)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from vsph_jax import neighbors\n"
        "partition, space = neighbors._jax_md()\n"
        "assert 'jax_md.rigid_body' not in sys.modules and 'jax_md.energy' not in sys.modules\n"
        "import jax_md\n"
        "assert jax_md.partition is partition and jax_md.quantity.__name__ == 'jax_md.quantity'\n"
        "assert not hasattr(jax_md, 'no_such_module')\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
