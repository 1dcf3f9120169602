"""Scenes: presets build, user scenes from Python and TOML, clear errors for bad input."""
import dataclasses
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from vsph_jax import scenes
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
    assert s2.dx == 0.2 and s2.name == "dam_break"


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
])
def test_bad_scene_values_raise_clear_errors(changes, match):
    with pytest.raises(scenes.SceneError, match=match):
        dataclasses.replace(scenes.preset("dam_break"), **changes)


def test_overrides_and_unknown_names():
    s = scenes.apply_overrides(scenes.preset("dam_break"), {"viscosity": "0.02", "no_slip": "true"})
    assert s.viscosity == 0.02 and s.no_slip is True
    with pytest.raises(scenes.SceneError, match="did you mean 'viscosity'"):
        scenes.apply_overrides(scenes.preset("dam_break"), {"viscosty": "0.02"})
    with pytest.raises(scenes.SceneError, match="did you mean 'dam_break'"):
        scenes.preset("dam_brake")
    with pytest.raises(scenes.SceneError, match="wrong type"):
        scenes.apply_overrides(scenes.preset("dam_break"), {"dx": "'fine'"})
