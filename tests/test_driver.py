"""The driver's faults: detected as values in the jitted step, reported with step, time and particle,
the last good state written; the adaptive policy halves dt and keeps the chunk plan (module vsph_jax.driver)."""
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import checkpoint as ck
from vsph_jax import cli, driver, neighbors, scenes
from vsph_jax.diagnostics import FAULTS, FaultCheck
from vsph_jax.lagrangian import density
from vsph_jax.neighbors import did_overflow, neighbor_search, pairs_of
from vsph_jax.particles import FLUID

SMALL = dict(dx=0.1, t_end=0.1, frame_interval=0.05)


@pytest.fixture(scope="module")
def dam():
    return scenes.build(dataclasses.replace(scenes.preset("dam_break"), **SMALL), dtype=jnp.float64)


def test_fault_check_names_the_fault_and_the_particle(dam):
    """One step from a doctored state, then the check: code and particle for each fault."""
    setup = dam
    search = neighbor_search(setup.system.space, setup.cutoff, setup.skin, format="sparse")
    step = driver.make_step("wcsph", search)[1]

    @jax.jit
    def step_and_check(state, nbrs, dt, check):
        new, _, stats = step(state, nbrs, setup.system, dt)
        return new, check(new, stats, setup.system)

    lower, upper, top = setup.wall_bounds()
    assert lower[1] == pytest.approx(-0.05) and upper[1] == np.inf and top == 3.0  # open top, 3 m side walls

    def check(tol, wall_top=top):
        return FaultCheck(density_tolerance=jnp.asarray(tol), wall_lower=jnp.asarray(lower),
                          wall_upper=jnp.asarray(upper), wall_top=jnp.asarray(wall_top))

    nbrs = search.allocate(setup.state.position)
    dt = jnp.asarray(setup.dt)

    def run(particle=None, velocity=None, tol=0.15, wall_top=top):
        v = np.array(setup.state.velocity)
        if particle is not None:
            v[particle] = velocity
        new, fault = step_and_check(dataclasses.replace(setup.state, velocity=jnp.asarray(v)), nbrs, dt,
                                    check(tol, wall_top))
        run.new = new
        return int(fault.code), int(fault.particle), float(fault.value)

    assert run()[0] == 0
    code, particle, _ = run(7, (np.nan, 0.0))
    bad = ~np.all(np.isfinite(np.asarray(run.new.velocity)), axis=-1)  # the NaN spreads to 7's neighbours
    assert code == 1 and bad[7] and particle == int(np.argmax(bad))
    assert run(3, (1e5, 0.0))[:2] == (2, 3)              # far beyond the tank
    x0 = np.asarray(setup.state.position)[0]
    assert x0[1] < 0.1 and FLUID == int(setup.system.particles.kind[0])
    assert run(0, (0.0, -0.2 / setup.dt))[:2] == (3, 0)  # 0.2 m down: into the floor's wall layers
    assert run(0, (-0.2 / setup.dt, 0.0))[:2] == (3, 0)  # 0.2 m left: into the side wall
    assert run(0, (-0.2 / setup.dt, 0.0), wall_top=0.0)[0] == 0  # the same above the side wall's top
    assert run(7, (np.nan, 0.0), tol=1e-4)[0] == 1        # precedence: non-finite before density
    # density: the most compressed fluid particle of the initial state, computed here independently
    rho = np.asarray(density(setup.state.position, setup.system, pairs_of(nbrs)))
    fluid = np.asarray(setup.system.particles.kind) == FLUID
    compression = np.where(fluid, rho / 1000.0 - 1.0, -np.inf)
    code, particle, value = run(tol=0.5 * compression.max())
    assert (code, particle) == (5, int(np.argmax(compression)))
    assert value == pytest.approx(compression.max(), rel=1e-12)
    assert FAULTS[code - 1].startswith("density error")


def test_failed_run_writes_last_good_state_and_reason(tmp_path, capsys):
    """A density tolerance the dam's impact exceeds: exit 3, summary with the reason, step, time and
    particle, the last good frame (the start of the failing chunk) and a checkpoint of it."""
    out = tmp_path / "fail"
    code = cli.main(["run", "dam_break", "--dx", "0.1", "--t-end", "0.6", "--frame-interval", "0.05", "--dtype",
                     "float64", "--density-tolerance", "0.008", "--no-progress", "--no-vtk", "--out", str(out)])
    assert code == 3
    assert "run failed: density error" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["reason"].startswith("density error beyond its tolerance")
    assert summary["value"] > 0.008 and 0 <= summary["particle"] < summary["particles"]["fluid"]
    dt, chunk = summary["dt"], summary["chunk_steps"]
    assert summary["time"] == pytest.approx(summary["step"] * dt, rel=1e-9)
    with np.load(out / "frames" / "last_good.npz") as f:
        t_good = float(f["time"])
        position = f["position"]
    assert summary["step"] - chunk < round(t_good / dt) < summary["step"]  # the failing chunk's start
    assert summary["steps"] == round(t_good / dt) > 0 and t_good == summary["last_good"]["time"]
    good = ck.load_checkpoint(out / "last_good_checkpoint.npz")
    np.testing.assert_array_equal(good.state["position"], position)


def _failing_above(dt_limit):
    """The real explicit step, whose solver flag is raised while dt > dt_limit (a test seam)."""
    real = driver.make_step

    def make_step(method, search, projection_options=None):
        init, step = real(method, search, projection_options)

        def step_fn(state, nbrs, system, dt):
            state, nbrs, stats = step(state, nbrs, system, dt)
            return state, nbrs, dataclasses.replace(stats, solver_failed=stats.solver_failed | (dt > dt_limit))

        return init, step_fn

    return make_step


def test_adaptive_halves_dt_and_keeps_the_chunk_plan(dam, monkeypatch):
    plan_dt = driver.plan_steps(SMALL["t_end"], dam.dt, SMALL["frame_interval"])[0]
    monkeypatch.setattr(driver, "make_step", _failing_above(0.3 * plan_dt))
    frames = []
    result = driver.simulate(dam, adaptive=True, max_halvings=2, on_frame=lambda i, f: frames.append(f))
    planned = round(SMALL["t_end"] / plan_dt)
    assert result.summary["faults"]["adaptive_retries"] == 2 * 2  # two chunks, two halvings each
    assert result.summary["steps"] == 4 * planned and result.summary["dt"] == plan_dt
    assert [h["halvings"] for h in result.history] == [2, 2]
    assert [float(f["time"]) for f in frames] == pytest.approx([0.0, 0.05, 0.1], abs=1e-12)
    assert [float(f["dt"]) for f in frames] == [0.0, plan_dt / 4, plan_dt / 4]  # the step that made the frame
    # the same as a plain run at a quarter of the planned dt
    monkeypatch.undo()
    quarter = driver.simulate(dataclasses.replace(dam, dt=plan_dt / 4))
    assert quarter.summary["dt"] == plan_dt / 4 and quarter.summary["steps"] == result.summary["steps"]
    np.testing.assert_allclose(np.asarray(result.state.position), np.asarray(quarter.state.position), rtol=0, atol=1e-12)
    assert math.isclose(float(result.state.time), SMALL["t_end"], abs_tol=1e-12)


def test_cfl_picks_each_chunks_step_from_the_speed_before(dam):
    """cfl: each chunk runs at the planned dt / m, m the smallest integer keeping dt / m below the
    speed-free limits and max|v| dt / m <= cfl h with the speed of the chunk before; the plan (frames,
    t_end) stays; a checkpoint resumes it bit for bit and names cfl in its configuration."""
    setup = dataclasses.replace(dam, dt=SMALL["frame_interval"] / 2)  # the ceiling: 2 chunks of 1 step a frame
    cfl = 0.002  # small, so that the speed binds over the acoustic limit once the column moves
    frames, saved = [], []
    result = driver.simulate(setup, cfl=cfl, max_chunk=1, on_frame=lambda i, f: frames.append(float(f["time"])),
                             checkpoint_every=2, on_checkpoint=saved.append)
    s = result.summary
    plan_dt, h = s["dt"], float(setup.system.model.h)
    assert plan_dt == SMALL["frame_interval"] / 2 and s["chunk_steps"] == 1 and s["cfl"] == cfl
    floor = math.ceil(plan_dt / min(v for k, v in setup.dt_limits.items() if v is not None and k != "advective"))
    speed, subs = 0.0, []  # the column starts at rest
    for entry in result.history:
        m = max(floor, math.ceil(plan_dt * speed / (cfl * h) - 1e-9))
        assert entry["dt"] == pytest.approx(plan_dt / m, rel=1e-12)
        subs.append(m)
        speed = entry["max_speed"]
    assert subs[0] == floor and max(subs) > floor  # the speed bound the later chunks
    assert s["steps"] == sum(subs) and s["dt_min"] == pytest.approx(plan_dt / max(subs), rel=1e-12)
    assert frames == pytest.approx([0.0, 0.05, 0.1], abs=1e-12)
    assert math.isclose(float(result.state.time), SMALL["t_end"], abs_tol=1e-12)
    assert saved and saved[0].config["cfl"] == cfl
    resumed = driver.simulate(setup, cfl=cfl, max_chunk=1, resume=saved[0])
    np.testing.assert_array_equal(np.asarray(resumed.state.position), np.asarray(result.state.position))
    assert resumed.summary["steps"] == s["steps"]
    # the resumed run predicts from the checkpoint's speed, not from its state's: a faster one means smaller steps
    counters = saved[0].progress["counters"]
    assert counters["speed_last"] == result.history[1]["max_speed"]
    faster = dataclasses.replace(saved[0], progress={**saved[0].progress,
                                                     "counters": {**counters, "speed_last": 2 * counters["speed_last"]}})
    assert driver.simulate(setup, cfl=cfl, max_chunk=1, resume=faster).history[2]["dt"] < result.history[2]["dt"]
    with pytest.raises(ck.CheckpointError, match="cfl"):
        driver.simulate(setup, cfl=2 * cfl, max_chunk=1, resume=saved[0])
    for bad in (0.0, -1.0, math.nan, True):
        with pytest.raises(ValueError, match=r"cfl=.*invalid"):
            driver.simulate(setup, cfl=bad)


def test_a_chunk_checks_the_density_of_its_final_state(dam):
    """A step's stats carry the compression of the state it starts from; a checked chunk of the driver folds in
    its final state's (``chunk_function(..., search)``, ``diagnostics.close_chunk``), so a chunk whose last step
    compresses the fluid beyond the tolerance fails itself, where halving its dt can help, and not the chunk after
    it, which starts compressed. An earlier step's own fault comes first. The list it returns holds the final
    state's pairs."""
    setup, system = dam, dam.system  # the explicit scheme from rest: the column's compression moves step by step
    search = setup.neighbor_search()
    step = driver.make_step("wcsph", search)[1]
    dt = jnp.asarray(setup.dt)
    lower, upper, top = (jnp.asarray(b) for b in setup.wall_bounds())
    rho0 = float(system.model.rest_density)
    density_code = FAULTS.index("density error beyond its tolerance") + 1

    def check(tol):
        return FaultCheck(density_tolerance=jnp.asarray(tol), wall_lower=lower, wall_upper=upper, wall_top=top)

    def compression(state):
        rho = density(state.position, system, pairs_of(search.allocate(state.position)))
        return float(jnp.max(jnp.where(system.particles.fluid, rho / rho0 - 1.0, -jnp.inf)))

    one = driver.chunk_function(step, 1)
    states, nbrs = [setup.state], [search.allocate(setup.state.position)]
    for _ in range(40):
        new, new_nbrs, _ = one(states[-1], nbrs[-1], system, dt, check(np.inf))
        states.append(new)
        nbrs.append(new_nbrs)
    c = [compression(s) for s in states]
    # a window of three steps whose last one raises the compression above the three states it started from
    k, margin = max(((k, c[k + 3] - max(c[k:k + 3])) for k in range(len(c) - 3)), key=lambda km: km[1])
    assert margin > 0
    tol = max(c[k:k + 3]) + 0.5 * margin
    plain = driver.chunk_function(step, 3)
    closed = driver.chunk_function(step, 3, search=search)
    _, _, (stats, faults) = plain(states[k], nbrs[k], system, dt, check(tol))
    np.testing.assert_allclose(np.asarray(stats.max_compression), c[k:k + 3], rtol=1e-9)  # the states they start from
    assert not np.any(np.asarray(faults.code))  # without the final state: no fault in the chunk that made it
    end, end_nbrs, (stats, faults) = closed(states[k], nbrs[k], system, dt, check(tol))
    assert np.asarray(faults.code).tolist() == [0, 0, density_code]
    assert float(faults.value[-1]) == pytest.approx(c[k + 3], rel=1e-9)
    assert float(stats.max_compression[-1]) == float(faults.value[-1])
    rho = density(end.position, system, pairs_of(end_nbrs))
    np.testing.assert_allclose(rho, density(end.position, system, pairs_of(search.allocate(end.position))), rtol=1e-12)
    _, _, (stats, faults) = closed(states[k], nbrs[k], system, dt, check(c[k + 3] + 0.1 * margin))
    assert not np.any(np.asarray(faults.code)) and float(stats.max_compression[-1]) == pytest.approx(c[k + 3], rel=1e-9)
    low = 0.5 * min(c[k:k + 4]) if min(c[k:k + 4]) > 0 else min(c[k:k + 4]) - 1e-3  # below every state's
    _, _, (stats, faults) = closed(states[k], nbrs[k], system, dt, check(low))
    assert int(faults.code[0]) == density_code and float(faults.value[0]) == pytest.approx(c[k], rel=1e-9)
    assert float(faults.value[-1]) == pytest.approx(max(c[k + 2], c[k + 3]), rel=1e-9)  # the larger of its two


@pytest.mark.parametrize("method", ["isph", "wcsph"])
def test_with_shifting_a_chunk_checks_its_final_state_as_the_next_step_sees_it(method):
    """With particle shifting a step shifts the state it is given and measures the compression there, so a chunk's
    closing check measures its final state shifted as the next step shifts it (``driver._density_as_stepped_from``):
    the last step's value is the larger of its own and the next step's. The final state unshifted is more compressed
    in some of these steps, and measured there the record's Taylor-Green run stopped at t = 0.2 (6.9 % against the
    shifted 4.5 %). An overflow of the list's update at the shifted state reaches the list returned, with its bits
    (what the driver's reallocation grows)."""
    scene = scenes.apply_overrides(scenes.preset("taylor_green"), {
        "projection": "standard", "shifting": "0.8", "shifting_scale": "speed", "perturbation": "0.05",
        "kernel": "wendland_c2", "h_factor": "1.85", "pressure_stabilization": "0.2", "dx": "0.05"})  # the record's
    setup = scenes.build(scene, dtype=jnp.float64, method=method)
    system, search = setup.system, setup.neighbor_search()
    # the projection's standard form does not use a starting pressure
    step = driver.make_step(method, search, scene.projection_options if method == "isph" else None)[1]
    dt = jnp.asarray(setup.dt)
    state, nbrs = setup.state, search.allocate(setup.state.position)
    lower, upper, top = (jnp.asarray(b) for b in setup.wall_bounds())
    check = FaultCheck(density_tolerance=jnp.asarray(np.inf), wall_lower=lower, wall_upper=upper, wall_top=top)
    one, closed = jax.jit(step), driver.chunk_function(step, 1, search=search)
    rho0 = float(system.model.rest_density)

    @jax.jit
    def unshifted(position, nb):  # the compression of a state as it is
        return jnp.max(density(position, system, pairs_of(search.update(position, nb))) / rho0 - 1.0)

    unshifted_larger = 0
    for _ in range(3 if method == "isph" else 8):  # measured: the first step tells them apart (isph), the sixth (wcsph)
        new, new_nbrs, own = one(state, nbrs, system, dt)  # a step's stats: the state it starts from, shifted
        following = one(new, new_nbrs, system, dt)[2]
        _, end_nbrs, (stats, _) = closed(state, nbrs, system, dt, check)
        expected = max(float(own.max_compression), float(following.max_compression))
        assert float(stats.max_compression[0]) == pytest.approx(expected, rel=1e-12)
        unshifted_larger += float(unshifted(new.position, end_nbrs)) > expected + 1e-6
        state, nbrs = new, new_nbrs
    assert unshifted_larger  # the test tells the two apart
    if method == "wcsph":
        return
    partition, _ = neighbors._jax_md()
    cells = partition.PartitionErrorCode.CELL_LIST_OVERFLOW

    class CellsRunOutWhereShifted:  # the search's update at the shifted positions overflows the cell list
        def update(self, position, nb):
            return dataclasses.replace(nb, error=nb.error.update(cells, True))

    assert not bool(did_overflow(nbrs))
    _, returned = jax.jit(lambda s, nb: driver._density_as_stepped_from(s, nb, system, dt, CellsRunOutWhereShifted()))(
        state, nbrs)
    assert bool(did_overflow(returned)) and "cell list" in neighbors.overflow_reason(returned)
    np.testing.assert_array_equal(np.asarray(returned.idx), np.asarray(nbrs.idx))  # the final state's pairs


def test_a_list_without_a_skin_is_not_rebuilt_where_nothing_moved():
    """NeighborSearch.update of a list without a skin rebuilds wherever a particle moved at all, and only there (a
    driver's chunk ends with an update, which the next step's would otherwise repeat), for the dense list with its
    cell list and for jax-md's own (sparse) list."""
    scene = dataclasses.replace(scenes.preset("dam_break"), **SMALL, skin=0.0)
    setup = scenes.build(scene, dtype=jnp.float64, method="isph")
    x = setup.state.position
    for fmt in ("dense", "sparse"):
        search = setup.neighbor_search(format=fmt)
        fresh = search.allocate(x)
        emptied = dataclasses.replace(fresh, idx=jnp.full_like(fresh.idx, fresh.idx.shape[-1]))
        assert np.array_equal(np.asarray(search.update(x, emptied).idx), np.asarray(emptied.idx))  # kept
        moved = x.at[0, 0].add(1e-9)
        np.testing.assert_array_equal(np.asarray(search.update(moved, emptied).idx),
                                      np.asarray(search.allocate(moved).idx))  # rebuilt


def test_a_projection_at_a_large_cfl_runs_without_a_skin():
    """cfl h >= skin / 2 (driver._rebuilt_every_step): the projection would rebuild its list at almost every step, so
    it runs without a skin; its frames' densities are still those at the frame's positions (each chunk ends with the
    list rebuilt at its final state: ``chunk_function``); a checkpoint resumes it bit for bit. Below that cfl, where
    the scene sets its skin, with the position level, without cfl or where the speed-free limits keep a step short
    (Poiseuille) the skin stays."""
    scene = scenes.apply_overrides(dataclasses.replace(scenes.preset("dam_break"), **SMALL), {"projection": "standard"})
    built = scenes.build(scene, dtype=jnp.float64, method="isph")
    h, opts = float(built.system.model.h), scene.projection_options
    # at its own planned dt (the advective limit at the scene's cfl, 0.25 h a step at the reference speed) a cfl run
    # can take no larger step than the skinned list's rebuilds allow for; with the frame interval as the ceiling (as
    # `vsph run --cfl` plans) it can
    assert not driver._rebuilt_every_step(built, built.system, 1.0, opts, built.dt)
    setup = dataclasses.replace(built, dt=SMALL["frame_interval"])
    limit = 0.5 * setup.skin / h  # 0.3: half the projection's default skin, in h
    assert driver._rebuilt_every_step(setup, setup.system, limit * (1 + 1e-9), opts, setup.dt)
    assert not driver._rebuilt_every_step(setup, setup.system, 0.9 * limit, opts, setup.dt)
    assert not driver._rebuilt_every_step(setup, setup.system, None, opts, setup.dt)
    assert not driver._rebuilt_every_step(setup, setup.system, 1.0, opts | {"constraint": "position"}, setup.dt)
    shifted = scenes.build(scenes.apply_overrides(scene, {"shifting": "0.3"}), dtype=jnp.float64, method="isph")
    shifted = dataclasses.replace(shifted, dt=setup.dt)  # moved twice a step: a list without a skin rebuilds more
    assert shifted.skin == setup.skin and not driver._rebuilt_every_step(shifted, shifted.system, 1.0, opts, shifted.dt)
    own = scenes.build(dataclasses.replace(scene, skin=scenes.SKIN["isph"]), dtype=jnp.float64, method="isph")
    own = dataclasses.replace(own, dt=setup.dt)
    assert own.skin == setup.skin and not driver._rebuilt_every_step(own, own.system, 1.0, opts, own.dt)
    pois = scenes.preset("poiseuille")
    slow = scenes.build(pois, dtype=jnp.float64, method="isph")  # its viscous limit: 2e-4 h a step
    assert not driver._rebuilt_every_step(slow, slow.system, 1.0, pois.projection_options, pois.frame_interval)

    frames, saved = [], []
    result = driver.simulate(setup, cfl=0.5, adaptive=True, on_frame=lambda i, f: frames.append(f),
                             checkpoint_every=1, on_checkpoint=saved.append)
    assert result.summary["neighbor"]["skin"] == 0 and result.summary["steps"] > 2
    wide = neighbor_search(setup.system.space, setup.cutoff, setup.cutoff)  # every pair within reach, fresh
    for f in frames[1:]:
        x = jnp.asarray(f["position"])
        rho = np.asarray(density(x, setup.system, pairs_of(wide.allocate(x))))
        np.testing.assert_allclose(f["density"], rho, rtol=1e-12)
    x = result.state.position
    np.testing.assert_allclose(density(x, setup.system, pairs_of(result.nbrs)),  # the run's list: the final state's
                               density(x, setup.system, pairs_of(wide.allocate(x))), rtol=1e-12)
    assert saved[0].config["neighbor_skin"] == 0.0  # a resume must decide alike (CheckpointError otherwise)
    resumed = driver.simulate(setup, cfl=0.5, adaptive=True, resume=saved[0])
    assert resumed.summary["neighbor"]["skin"] == 0
    np.testing.assert_array_equal(np.asarray(resumed.state.position), np.asarray(result.state.position))


def test_energy_growth_is_a_fault_when_asked():
    """A driven cavity gains energy from the lid: with energy_tolerance the run stops with the reason,
    the step and the energy; without it (the default) the same run completes."""
    scene = dataclasses.replace(scenes.preset("cavity_re100"), dx=0.1, t_end=0.02, frame_interval=0.02)
    setup = scenes.build(scene, dtype=jnp.float64)
    result = driver.simulate(setup, method="wcsph")
    energy = [h["energy_last"] for h in result.history]
    assert energy[-1] > 0.01  # the lid has put kinetic energy in (the fluid starts at rest)
    with pytest.raises(driver.SimulationError, match="energy grew beyond its tolerance") as err:
        driver.simulate(setup, method="wcsph", energy_tolerance=1.0)
    assert 0 < err.value.step <= result.summary["steps"] and err.value.value > 0
    with pytest.raises(ValueError, match="energy_tolerance=-1"):
        driver.simulate(setup, method="wcsph", energy_tolerance=-1)
