"""Scenes: presets build, user scenes from Python and TOML, clear errors for bad input."""
import dataclasses
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import driver, scenes
from vsph_jax.particles import FLUID, WALL


def test_presets_build_with_expected_structure():
    expected_walls = {"taylor_green": False}
    for name, scene in scenes.PRESETS.items():
        small = dataclasses.replace(scene, dx=scene.dx * (4 if scene.dim == 2 else 2.5))
        setup = scenes.build(small)
        assert setup.n_fluid > 0, name
        assert (setup.n_wall > 0) == expected_walls.get(name, True), name
        assert setup.dt > 0 and np.isfinite(setup.dt)
        assert setup.state.position.shape == (setup.n_fluid + setup.n_wall, scene.dim)


def test_dam_break_splishsplash_particle_count():
    setup = scenes.build(scenes.preset("dam_break_splishsplash"))
    assert setup.n_fluid == 4851


def test_dam_break_geometry():
    s = scenes.preset("dam_break")
    (lo, hi), = s.fluid_blocks
    a = hi[0] - lo[0]
    assert hi[1] - lo[1] == pytest.approx(2 * a)
    assert s.upper[0] - s.lower[0] == pytest.approx(5 * a)


def test_wall_offset_gives_rest_density_next_to_rest_fluid():
    """A wall particle next to fluid at rest density has density rho0 (module boundaries)."""
    from vsph_jax.lagrangian import density
    from vsph_jax.neighbors import neighbor_search, pairs_of

    scene = dataclasses.replace(scenes.preset("cavity_re100"), dx=0.1)
    setup = scenes.build(scene, dtype=jnp.float64)
    search = neighbor_search(setup.system.space, setup.cutoff, 0.0)
    rho = np.asarray(density(setup.state.position, setup.system, pairs_of(search.allocate(setup.state.position))))
    np.testing.assert_allclose(rho, 1000.0, rtol=1e-9)


def test_lid_moves_only_top_wall():
    setup = scenes.build(dataclasses.replace(scenes.preset("cavity_re100"), dx=0.1))
    v = np.asarray(setup.state.velocity)
    kind = np.asarray(setup.system.particles.kind)
    top = np.asarray(setup.state.position)[:, 1] > 1.0
    assert np.all(v[(kind == WALL) & top, 0] == 1.0)
    assert np.all(v[(kind == WALL) & ~top] == 0.0)
    assert np.all(v[kind == FLUID] == 0.0)


def test_user_scene_from_python_particles():
    scene = dataclasses.replace(scenes.preset("taylor_green"), name="mine", dx=0.1)
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 1, size=(50, 2))
    setup = scenes.build_from_particles(scene, pos, np.zeros_like(pos))
    assert setup.n_fluid == 50 and setup.n_wall == 0


def test_toml_scene(tmp_path):
    path = tmp_path / "tank.toml"
    path.write_text(textwrap.dedent("""
        [scene]
        name = "tank"
        dim = 2
        lower = [0, 0]
        upper = [2, 1]
        periodic = [false, false]
        dx = 0.1
        t_end = 0.5
        fluid_blocks = [[[0, 0], [1, 0.5]]]
        gravity = [0, -9.81]
        walls = "open_top"
        reference_speed = 3.0
    """))
    scene = scenes.load_toml(path)
    setup = scenes.build(scene)
    assert setup.n_fluid == 50
    based = tmp_path / "based.toml"
    based.write_text('[scene]\nbase = "dam_break"\ndx = 0.2\nt_end = 0.1\n')
    s2 = scenes.load_toml(based)
    assert s2.dx == 0.2 and s2.name == "based"  # its own scene, named after its file (its outputs' folder)
    named = tmp_path / "other.toml"
    named.write_text('[scene]\nbase = "dam_break"\nname = "mine"\n')
    assert scenes.load_toml(named).name == "mine"


@pytest.mark.parametrize("changes, match", [
    ({"dx": -0.1}, "dx=-0.1"),
    ({"dx": float("nan")}, "dx=nan"),
    ({"t_end": 0.0}, "t_end=0.0"),
    ({"rest_density": -1.0}, "rest_density"),
    ({"viscosity": -1e-3}, "viscosity=-0.001"),
    ({"h_factor": 3.0}, "h_factor=3.0"),
    ({"dim": 4}, "dim=4"),
    ({"kernel": "gauss"}, "kernel='gauss'"),
    ({"fluid_blocks": (((0.0, 0.0), (9.0, 1.0)),)}, "fluid_blocks"),
    ({"skin": -0.1}, "skin=-0.1"),
    ({"skin": 3.0}, "skin=3.0"),
])
def test_bad_scene_values_raise_clear_errors(changes, match):
    with pytest.raises(scenes.SceneError, match=match):
        dataclasses.replace(scenes.preset("dam_break"), **changes)


def test_overrides_and_unknown_names():
    s = scenes.apply_overrides(scenes.preset("dam_break"), {"viscosity": "0.02", "no_slip": "true"})
    assert s.viscosity == 0.02 and s.no_slip is True
    assert scenes.apply_overrides(s, {"skin": "0"}).skin == 0.0 and scenes.apply_overrides(s, {"skin": "none"}).skin is None
    with pytest.raises(scenes.SceneError, match="did you mean 'viscosity'"):
        scenes.apply_overrides(scenes.preset("dam_break"), {"viscosty": "0.02"})
    with pytest.raises(scenes.SceneError, match="did you mean 'dam_break'"):
        scenes.preset("dam_brake")
    with pytest.raises(scenes.SceneError, match="wrong type"):
        scenes.apply_overrides(scenes.preset("dam_break"), {"dx": "'fine'"})


# ------------------------------------------------------------ input validation (issue 6)
@pytest.mark.parametrize("changes, match", [
    ({"dx": float("inf")}, "dx=inf"),
    ({"dx": 0.0}, "dx=0.0"),
    ({"dx": "0.1"}, "dx='0.1'.*finite number"),
    ({"rest_density": 0.0}, "rest_density=0.0"),
    ({"dt": 0.0}, "dt=0.0"),
    ({"dt": float("nan")}, "dt=nan"),
    ({"t_end": -1.0}, "t_end=-1.0"),
    ({"t_end": float("inf")}, "t_end=inf"),
    ({"viscosity": float("nan")}, "viscosity=nan"),
    ({"artificial_viscosity": -0.1}, "artificial_viscosity=-0.1"),
    ({"h_factor": 0.5}, r"h_factor=0.5.*\[1.0, 2.0\]"),
    ({"dim": 2.0}, "dim=2.0"),
    ({"dim": 1}, "dim=1"),
    ({"no_slip": "yes"}, "no_slip='yes'.*true or false"),
    ({"walls": 3}, "walls=3"),
    ({"projection": "implicit"}, "projection='implicit'.*central"),
    ({"pressure_stabilization": 1.5}, r"pressure_stabilization=1.5.*\[0, 1\]"),
    ({"pressure_stabilization": float("nan")}, "pressure_stabilization=nan"),
    ({"periodic": (0, 0)}, "periodic"),
    ({"gravity": (0.0, float("nan"))}, "gravity"),
    ({"fluid_blocks": (((-1.0, 0.0), (1.0, 1.0)),)}, r"fluid_blocks\[0\].*inside the domain"),
    ({"neighbor_capacity": 0.9}, r"neighbor_capacity=0.9.*\[1, 4\]"),
    ({"cell_capacity": float("nan")}, "cell_capacity=nan"),
    ({"cell_capacity": 5.0}, r"cell_capacity=5.0.*\[1, 4\]"),
    ({"cell_capacity": {"wcsph": 1.25}}, r"cell_capacity=\{'wcsph': 1.25\}.*one such number for each of"),
    ({"neighbor_capacity": {"wcsph": 1.25, "isph": 1.3, "sph": 2.0}}, r"neighbor_capacity=.*'sph'"),
    ({"neighbor_capacity": {"wcsph": 1.25, "isph": 0.5}}, r"neighbor_capacity.isph=0.5.*\[1, 4\]"),
    ({"neighbor_capacity": "1.5"}, r"neighbor_capacity='1.5'"),
    ({"hyperviscosity": -0.1}, "hyperviscosity=-0.1"),
    ({"hyperviscosity": float("inf")}, "hyperviscosity=inf"),
    ({"hyperviscosity": 0.1}, r"hyperviscosity=0.1 .*needs viscosity > 0, got viscosity=0.0"),
])
def test_more_bad_scene_values_raise_clear_errors(changes, match):
    with pytest.raises(scenes.SceneError, match=match):
        dataclasses.replace(scenes.preset("dam_break"), **changes)


def test_hyperviscosity_builds_its_term_and_time_step_limit():
    """``hyperviscosity = c`` gives a Hyperviscosity term with nu_4 = c nu h^2 and the limit dt <= 0.01 h^4 / nu_4;
    without it there is neither."""
    base = dataclasses.replace(scenes.preset("taylor_green"), dx=1 / 10)
    plain = scenes.build(base)
    assert "hyperviscous" not in {k for k, v in plain.dt_limits.items() if v is not None}
    setup = scenes.build(scenes.apply_overrides(base, {"hyperviscosity": "0.08"}), method="isph")
    term = setup.system.model.dissipation[-1]
    assert type(term).__name__ == "Hyperviscosity"
    nu4 = 0.08 * base.viscosity * base.h**2
    assert abs(float(term.coefficient) - nu4) < 1e-6 * nu4
    assert abs(setup.dt_limits["hyperviscous"] - 0.01 * base.h**4 / nu4) < 1e-9
    assert setup.dt == min(v for k, v in setup.dt_limits.items() if v is not None)  # the projection: no acoustic limit
    strong = scenes.build(scenes.apply_overrides(base, {"hyperviscosity": "2"}), method="isph")
    assert strong.dt == strong.dt_limits["hyperviscous"] < setup.dt  # past c = 0.08 it binds (viscous: 0.125 h^2/nu)


def test_pressure_stabilization_reaches_the_projection():
    scene = dataclasses.replace(scenes.preset("taylor_green"), pressure_stabilization=0.2)
    assert scene.projection_options["stabilization"] == 0.2
    assert scenes.preset("dam_break").projection_options["stabilization"] == 0.05  # fractional_step's default
    assert scenes.apply_overrides(scene, {"pressure_stabilization": "0"}).projection_options["stabilization"] == 0.0


def test_no_fluid_and_overlapping_walls_are_refused():
    with pytest.raises(scenes.SceneError, match="fluid_blocks=.*no fluid particles"):
        scenes.build(dataclasses.replace(scenes.preset("dam_break"), fluid_blocks=()))
    with pytest.raises(scenes.SceneError, match="fluid_blocks=.*no fluid particles"):  # a block thinner than dx
        scenes.build(dataclasses.replace(scenes.preset("dam_break"), fluid_blocks=(((0.0, 0.0), (1.0, 0.01)),)))
    scene = dataclasses.replace(scenes.preset("cavity_re100"), dx=0.1)
    setup = scenes.build(scene)
    kind = np.asarray(setup.system.particles.kind)
    pos = np.asarray(setup.state.position, np.float64)
    wall, fluid = pos[kind == WALL], pos[kind == FLUID]
    with pytest.raises(scenes.SceneError, match="fluid=0"):
        scenes.build_from_particles(scene, fluid[:0], fluid[:0], wall)
    # an obstacle particle of the user's walls placed 0.01 from fluid particle 5 (less than dx/2)
    obstacle = np.concatenate([wall, fluid[5:6] + [0.01, 0.0]])
    with pytest.raises(scenes.SceneError, match=rf"fluid particle 5 .*overlaps wall particle {wall.shape[0]} "):
        scenes.build_from_particles(scene, fluid, np.zeros_like(fluid), obstacle)
    moved = fluid.copy()
    moved[5] = [1.5, 0.5]
    with pytest.raises(scenes.SceneError, match=r"fluid particle 5 position=\[1.5, 0.5\].*inside the domain"):
        scenes.build_from_particles(scene, moved, np.zeros_like(moved), wall)
    obstacle[-1] = fluid[5] + [0.06, 0.0]  # 0.06 from particle 5, but 0.04 from its neighbour along x
    with pytest.raises(scenes.SceneError, match="overlaps"):
        scenes.build_from_particles(scene, fluid, np.zeros_like(fluid), obstacle)
    obstacle[-1] = fluid[5] + [0.05, 0.05]  # the centre of a lattice cell: 0.0707 from its four fluid corners
    assert scenes.build_from_particles(scene, fluid, np.zeros_like(fluid), obstacle).n_wall == obstacle.shape[0]


def test_a_dtype_jax_would_truncate_is_refused():
    """float64 without JAX's 64-bit mode is float32 with only a warning; examples/validate_taylor_green.py
    --dtype float64 ran in float32 that way until 2026-12-22. The suite runs in 64-bit mode (conftest)."""
    import jax

    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=0.1)
    assert scenes.build(scene, dtype=jnp.float64).state.position.dtype == jnp.float64
    with jax.enable_x64(False):
        with pytest.raises(scenes.SceneError, match=r"dtype='float64' .*64-bit mode is off.*jax_enable_x64"):
            scenes.build(scene, dtype=jnp.float64)
        with pytest.raises(scenes.SceneError, match="dtype='float64'"):
            scenes.build_from_particles(scene, np.zeros((1, 2)) + 0.5, np.zeros((1, 2)), dtype="float64")
        assert scenes.build(scene, dtype=jnp.float32).state.position.dtype == jnp.float32
    with pytest.raises(scenes.SceneError, match="dtype='int32'.*floating"):
        scenes.build(scene, dtype=jnp.int32)
    with pytest.raises(scenes.SceneError, match="dtype='banana'.*floating"):
        scenes.build(scene, dtype="banana")


def test_toml_nan_inf_wrong_type_and_unknown_keys(tmp_path):
    def toml(body):
        path = tmp_path / "s.toml"
        path.write_text(textwrap.dedent(body))
        return path

    full = """
        [scene]
        name = "tank"
        dim = 2
        lower = [0, 0]
        upper = [2, 1]
        periodic = [false, false]
        dx = {dx}
        t_end = 0.5
        fluid_blocks = [[[0, 0], [1, 0.5]]]
    """
    with pytest.raises(scenes.SceneError, match="dx=nan"):
        scenes.load_toml(toml(full.format(dx="nan")))
    with pytest.raises(scenes.SceneError, match="dx=inf"):
        scenes.load_toml(toml(full.format(dx="inf")))
    with pytest.raises(scenes.SceneError, match="dx='fine'"):
        scenes.load_toml(toml(full.format(dx='"fine"')))
    with pytest.raises(scenes.SceneError, match="unknown key 'viscosty'.*did you mean 'viscosity'"):
        scenes.load_toml(toml(full.format(dx=0.1) + "        viscosty = 0.1\n"))
    with pytest.raises(scenes.SceneError, match="t_end=nan"):
        scenes.load_toml(toml('[scene]\nbase = "dam_break"\nt_end = nan\n'))
    with pytest.raises(scenes.SceneError, match="unknown scene 'dam_brake'.*did you mean 'dam_break'"):
        scenes.load_toml(toml('[scene]\nbase = "dam_brake"\n'))
    with pytest.raises(scenes.SceneError, match="base=3"):
        scenes.load_toml(toml('[scene]\nbase = 3\n'))
    with pytest.raises(scenes.SceneError, match="not valid TOML"):
        scenes.load_toml(toml('[scene\n'))


def test_unwritable_output_folder(tmp_path):
    from vsph_jax.io import check_output_dir

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="output folder --out=.*file/run.*cannot be written"):
        check_output_dir(blocker / "run")
    assert check_output_dir(tmp_path / "new" / "run").is_dir()


def test_fluid_wall_overlap_search_equals_all_pairs():
    """The cell-hashed search for fluid-wall pairs nearer than r against all pairs (minimum image)."""
    rng = np.random.default_rng(0)
    for _ in range(100):
        d = int(rng.integers(2, 4))
        periodic = rng.random(d) < 0.5
        lower, upper = np.zeros(d), rng.uniform(0.5, 2.0, d)
        fluid = rng.uniform(lower, upper, (int(rng.integers(1, 60)), d))
        wall = rng.uniform(lower - 0.3, upper + 0.3, (int(rng.integers(1, 60)), d))
        wall = np.where(periodic, lower + np.mod(wall - lower, upper - lower), wall)
        r = rng.uniform(0.02, 0.3)
        length = np.where(periodic, upper - lower, 1.0)
        diff = fluid[:, None] - wall[None]
        diff = np.where(periodic, diff - length * np.round(diff / length), diff)
        dist = np.sqrt(np.sum(diff**2, axis=-1))
        found = scenes._closest_wall(fluid, wall, lower, upper, periodic, r)
        if dist.min() < r:
            i, j = np.unravel_index(np.argmin(dist), dist.shape)
            assert found is not None and found[1] == pytest.approx(dist[i, j], abs=1e-12)
        else:
            assert found is None


def test_constraint_field_reaches_the_projection_with_either_wall_contact():
    """Scene.constraint: "position" adds the position level to the projection's options (the default adds
    nothing, so the default's recorded options stay), with the scene's wall contact: unilateral in an open tank
    (refused until 2026-12-18, when the position level gained its release of pulling walls), bilateral when
    asked; a bad value is refused, naming the field."""
    tgv = scenes.preset("taylor_green")
    assert "constraint" not in tgv.projection_options
    assert scenes.apply_overrides(tgv, {"constraint": "position"}).projection_options["constraint"] == "position"
    with pytest.raises(scenes.SceneError, match=r"constraint.*'sideways'.*allowed"):
        scenes.apply_overrides(tgv, {"constraint": "sideways"})
    dam = scenes.preset("dam_break")
    assert dam.contact == "unilateral"
    open_tank = scenes.apply_overrides(dam, {"constraint": "position"}).projection_options
    assert open_tank["constraint"] == "position" and open_tank["wall_contact"] == "unilateral"
    both = scenes.apply_overrides(dam, {"constraint": "position", "wall_contact": "bilateral"})
    assert both.projection_options["constraint"] == "position" and both.projection_options["wall_contact"] == "bilateral"


def test_taylor_green_errors_compare_the_staggered_velocity_at_the_step_midpoint():
    """A frame's velocity v^{n-1/2} is the exact field at the step's midpoint x^n - dt/2 v: no error there;
    the same frame read at x^n (no dt) shows the dt/2 lag; the max-speed error is the decay's."""
    scene = dataclasses.replace(scenes.preset("taylor_green"), dx=1.0 / 20)
    mid = np.stack(np.meshgrid((np.arange(20) + 0.5) / 20, (np.arange(20) + 0.5) / 20), -1).reshape(-1, 2)
    t, dt = 0.3, 0.02
    v = scenes.taylor_green_velocity(scene, mid, t)
    decay = np.exp(-8 * np.pi**2 * scene.viscosity * t)  # 2 k^2 nu t with k = 2 pi
    np.testing.assert_allclose(v[:, 0], -decay * np.cos(2 * np.pi * mid[:, 0]) * np.sin(2 * np.pi * mid[:, 1]))
    frame = {"position": mid + 0.5 * dt * 1.02 * v, "velocity": 1.02 * v, "kind": np.zeros(len(mid), np.int32),
             "time": np.asarray(t), "dt": np.asarray(dt)}
    err = scenes.taylor_green_errors(scene, frame)
    assert err["l2_error"] == pytest.approx(0.02, rel=1e-9)
    peak = np.max(np.linalg.norm(v, axis=1)) / decay
    assert err["max_speed_error"] == pytest.approx(1.02 * peak - 1.0, rel=1e-9)
    assert err["amplitude_error"] == pytest.approx(0.02, rel=1e-9)
    # noise across particles raises the maximum speed, hardly the mode's amplitude
    noise = 0.03 * decay * np.random.default_rng(0).standard_normal(v.shape)
    noisy = scenes.taylor_green_errors(scene, dict(frame, velocity=v + noise, position=mid + 0.5 * dt * (v + noise)))
    assert abs(noisy["amplitude_error"]) < 0.01 < noisy["max_speed_error"]
    frame.update(position=mid + 0.5 * dt * v, velocity=v)
    assert scenes.taylor_green_errors(scene, frame)["l2_error"] < 1e-12
    lagged = scenes.taylor_green_errors(scene, {k: frame[k] for k in frame if k != "dt"})["l2_error"]
    assert 0.5 * np.pi * dt < lagged < 2 * np.pi * dt  # about |grad p|/rho dt/2 over |u|: pi sqrt(2) dt/2


def test_setup_neighbor_search_carries_the_scene_capacities():
    """The presets that strain the lattice get more head room where each method needs it (the explicit scheme's
    slots, the projection's cell list in the Taylor-Green vortex), Setup.neighbor_search (what the driver and the
    examples allocate from) passes the built method's two capacities on; an override reaches it (a number for both
    methods, or a table per method, from --set and TOML alike); a setup is simulated only by its own method."""
    tg = scenes.preset("taylor_green")
    strained, default = scenes.CAPACITY_STRAINED, scenes.CAPACITY_DEFAULT
    assert tg.neighbor_capacity == {"wcsph": strained, "isph": default}
    assert tg.cell_capacity == {"wcsph": default, "isph": strained}
    assert scenes.preset("cavity_re100").capacity("neighbor_capacity", "wcsph") == strained
    assert scenes.preset("cavity_re100").capacity("neighbor_capacity", "isph") == default
    assert scenes.preset("dam_break").neighbor_capacity == default
    small = scenes.apply_overrides(tg, {"dx": "0.1"})
    for method, want in (("wcsph", (strained, default)), ("isph", (default, strained))):
        setup = scenes.build(small, method=method)
        assert setup.method == method and (setup.neighbor_capacity, setup.cell_capacity) == want
        search = setup.neighbor_search(format="sparse")
        assert (search.capacity_multiplier, search.cell_capacity_multiplier, search.format) == (*want, "sparse")
    setup = scenes.build(scenes.apply_overrides(small, {"neighbor_capacity": "1.3"}))
    search = setup.neighbor_search(format="sparse")
    assert (search.capacity_multiplier, search.cell_capacity_multiplier) == (1.3, default)  # wcsph's cell list
    table = scenes.apply_overrides(small, {"cell_capacity": "{isph = 2, wcsph = 1.5}"})
    assert table.cell_capacity == {"wcsph": 1.5, "isph": 2.0}
    assert scenes.scene_from_dict(scenes.scene_to_dict(table)) == table  # checkpoints and summaries round-trip
    with pytest.raises(ValueError, match=r"method='isph'.*built for method='wcsph'"):
        driver.simulate(setup, method="isph", t_end=0.01)
