"""Setup files: the DESIGN.md example parses; every kind of error names its key."""

import jax
import numpy as np
import pytest

from model import DEFAULT_SETUP_TOML, SetupError, load_setup, parse_setup, scene_to_toml
from tests.conftest import make_scene, setup_dict


def test_default_setup_parses_to_design_values(tmp_path):
    path = tmp_path / "setup.toml"
    path.write_text(DEFAULT_SETUP_TOML)
    scene = load_setup(path)
    assert scene.tank.width == 300.0 and scene.tank.depth == 250.0 and scene.tank.wall == 6.0
    assert scene.tank.ar_coated is False
    assert scene.camera.resolution == (512, 512)
    assert scene.channels == ("R", "G", "B")
    np.testing.assert_array_equal(scene.source.position, [0.0, 0.0, -125.0])


def test_optional_keys_default():
    scene = parse_setup({k: v for k, v in setup_dict(**{"tank.ar_coated": None}).items() if k != "channels"})
    assert scene.tank.ar_coated is False and scene.channels == ("R", "G", "B")


def test_round_trip_through_toml(tmp_path):
    scene = make_scene(**{"channels.names": ["F450", "F550"], "tank.ar_coated": True})
    path = tmp_path / "s.toml"
    path.write_text(scene_to_toml(scene))
    again = load_setup(path)
    assert again.channels == ("F450", "F550") and again.tank.ar_coated is True
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(scene)


def test_scene_is_a_pytree_jax_can_trace():
    scene = make_scene()
    leaves = jax.tree_util.tree_leaves(scene)
    assert len(leaves) >= 12  # sizes, iors, positions: numbers are leaves
    volume = jax.jit(lambda s: s.tank.width * s.tank.height * s.tank.depth)(scene)
    assert float(volume) == pytest.approx(300.0 * 300.0 * 250.0)
    grad = jax.grad(lambda s: s.source.radius**2)(scene)
    assert float(grad.source.radius) == pytest.approx(10.0)


BAD = [
    ({"tank.width": -3.0}, "[tank] width", "positive"),
    ({"tank.depth": 0}, "[tank] depth", "positive"),
    ({"tank.wall": -1.0}, "[tank] wall", "negative"),
    ({"tank.height": "tall"}, "[tank] height", "number"),
    ({"tank.width": True}, "[tank] width", "number"),
    ({"tank.glass_ior": 0.9}, "[tank] glass_ior", "at least 1"),
    ({"medium.ior": 0.5}, "[medium] ior", "at least 1"),
    ({"tank.ar_coated": "yes"}, "[tank] ar_coated", "true or false"),
    ({"source.radius": 0.0}, "[source] radius", "positive"),
    ({"source.position": [0.0, 0.0]}, "[source] position", "3 numbers"),
    ({"source.position": [0.0, 0.0, 10.0]}, "[source] position", "not wholly inside"),
    ({"source.position": [148.0, 0.0, -125.0]}, "[source] position", "not wholly inside"),
    ({"source.position": [0.0, 0.0, -248.0]}, "[source] position", "not wholly inside"),
    ({"source.position": [0.0, 0.0, -2.0]}, "[source] position", "not wholly inside"),
    ({"camera.resolution": [512]}, "[camera] resolution", "2 integers"),
    ({"camera.resolution": [512.0, 512.0]}, "[camera] resolution", "2 integers"),
    ({"camera.resolution": [0, 512]}, "[camera] resolution", "positive"),
    ({"camera.focal_length": -135.0}, "[camera] focal_length", "positive"),
    ({"camera.sensor_width": 0.0}, "[camera] sensor_width", "positive"),
    ({"camera.position": [0.0, 0.0, -100.0]}, "[camera] position", "inside the tank"),
    ({"camera.position": [0.0, 0.0, 3.0]}, "[camera] position", "inside the tank"),
    ({"camera.position": [400.0, 0.0, -100.0], "camera.look_at": [0.0, 0.0, -100.0]}, "[camera] position",
     "not in front of the front wall"),
    ({"camera.look_at": [0.0, 0.0, 3000.0]}, "[camera] look_at", "does not look through the front wall"),
    ({"camera.look_at": [900.0, 0.0, 0.0]}, "[camera] look_at", "outside the wall"),
    ({"camera.look_at": [0.0, 0.0, 1500.0]}, "[camera] look_at", "no viewing direction"),
    ({"camera.up": [0.0, 0.0, 1.0]}, "[camera] up", "parallel"),
    ({"channels.names": []}, "[channels] names", "non-empty"),
    ({"channels.names": ["R", "R"]}, "[channels] names", "duplicate"),
    ({"tank.colour": "blue"}, "[tank] colour", "unknown key"),
    ({"tank.width": None}, "[tank] width", "missing key"),
    ({"camera.up": None}, "[camera] up", "missing key"),
]


@pytest.mark.parametrize("overrides,key,what", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_setup_errors_name_the_key(overrides, key, what):
    with pytest.raises(SetupError) as err:
        make_scene(**overrides)
    message = str(err.value)
    assert key in message and what in message and "\n" not in message


def test_missing_and_unknown_sections():
    data = setup_dict()
    del data["source"]
    with pytest.raises(SetupError, match=r"missing section \[source\]"):
        parse_setup(data)
    data = setup_dict()
    data["lights"] = {}
    with pytest.raises(SetupError, match=r"unknown section \[lights\]"):
        parse_setup(data)


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(SetupError, match="no such file"):
        load_setup(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[tank\nwidth = 3")
    with pytest.raises(SetupError, match=r"bad.toml: not valid TOML"):
        load_setup(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(DEFAULT_SETUP_TOML.replace("radius = 5.0", "radius = -5.0"))
    with pytest.raises(SetupError, match=r"wrong.toml: \[source\] radius must be positive"):
        load_setup(wrong)


@pytest.mark.parametrize("overrides, expected", [
    ({}, 8),  # the DESIGN.md setup: the dihedral group of the square tank
    ({"tank.width": 320.0}, 4),  # a rectangular tank: the two mirrors and their product
    ({"source.position": [12.0, 0.0, -125.0]}, 2),  # the bulb off the axis: only y → −y
    ({"camera.position": [0.0, 40.0, 1500.0]}, 2),  # the camera above the axis: only x → −x
    ({"camera.resolution": [40, 32]}, 4),  # a wide image: no swap of rows and columns
])
def test_image_symmetries_map_the_model_image_onto_itself(overrides, expected):
    import jax.numpy as jnp

    from model import Medium, prepare_render, render_components
    from model.scene import image_symmetries

    scene = make_scene(**({"camera.resolution": [24, 24]} | overrides))
    maps = image_symmetries(scene)
    assert len(maps) == expected
    nx, ny = scene.camera.resolution
    assert np.array_equal(maps[0], np.arange(nx * ny))
    for m in maps:  # each a permutation of the pixels
        assert np.array_equal(np.sort(m), np.arange(nx * ny))
    # the single-scattering image (an independent computation) is invariant under each map
    glow, bulb = render_components(prepare_render(scene, dtype=jnp.float64), Medium.hg([1e-4], [3e-3], [0.8]))
    img = np.asarray(glow + bulb).reshape(nx * ny, -1)
    for m in maps:
        assert np.max(np.abs(img[m] - img)) <= 1e-4 * img.max()
    # and a map that is not a symmetry is not: the x mirror of the off-axis bulb
    if "source.position" in overrides:
        flip = (np.arange(nx * ny) // nx) * nx + (nx - 1 - np.arange(nx * ny) % nx)
        assert np.max(np.abs(img[flip] - img)) > 0.1 * img.max()
