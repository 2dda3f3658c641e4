"""Shared fixtures: small scenes that keep the suite fast."""

import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

import model
from model import DEFAULT_SETUP_TOML, parse_setup

# One persistent compilation cache for all test processes (xdist workers and the CLI
# subprocesses the tests start), so that each jitted program compiles once per run.
_CACHE = Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax"
_CACHE.mkdir(parents=True, exist_ok=True)
os.environ.setdefault("DILUMEN_JAX_CACHE", str(_CACHE))
import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["DILUMEN_JAX_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def setup_dict(**overrides):
    """The DESIGN.md setup as a dict, with dotted-key overrides ("camera.resolution": [64, 64])."""
    data = tomllib.loads(DEFAULT_SETUP_TOML)
    for key, value in overrides.items():
        section, name = key.split(".")
        if value is None:
            data[section].pop(name, None)
        else:
            data[section][name] = value
    return data


def make_scene(**overrides):
    return parse_setup(setup_dict(**overrides), "test setup")


def write_setup(path, scene=None, **overrides) -> Path:
    """Write a setup file for the command line: ``scene``, or the DESIGN.md setup with overrides."""
    from model import scene_to_toml

    path = Path(path)
    path.write_text(scene_to_toml(scene if scene is not None else make_scene(**overrides)))
    return path


def run_cli(capsys, *argv) -> tuple[int, str]:
    """Run ``dilumen argv...`` in-process: (exit status, stderr stripped)."""
    from dilumen.cli import main

    rc = main(list(argv))
    return rc, capsys.readouterr().err.strip()


@pytest.fixture(scope="session")
def small_scene():
    return make_scene(**{"camera.resolution": [96, 96]})


@pytest.fixture(scope="session")
def oblique_scene():
    """An oblique camera (from the upper right) and an off-centre bulb."""
    return make_scene(**{
        "camera.resolution": [96, 80],
        "camera.position": [450.0, 250.0, 1300.0],
        "camera.look_at": [40.0, -30.0, -100.0],
        "source.position": [40.0, -30.0, -100.0],
        "source.radius": 4.0,
    })


def rays_at_impact(scene, targets, row=None, max_col=None):
    """Image points on one row whose refracted ray passes the bulb's centre at distance b."""
    from model.render import trace_points

    ny, nx = scene.camera.resolution[1], scene.camera.resolution[0]
    row = ny / 2 if row is None else row
    cols = np.linspace(0.0, nx if max_col is None else max_col, 20001)
    tr = trace_points(scene, np.full(cols.shape, row), cols)
    b = np.where(tr["valid"], tr["b"], np.inf)
    picks = []
    for t in targets:
        picks.append(cols[np.argmin(np.abs(b - t))])
    return np.full(len(picks), row), np.array(picks)
