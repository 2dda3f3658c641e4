"""dilumen.model — the scene, its optics and the differentiable single-scattering image.

The bottom stage: it imports no other stage of dilumen. JAX runs with 64-bit types
enabled (the geometry and the fits need float64); the image itself is computed in
float32 unless asked otherwise, with explicit dtypes throughout.
"""

import jax

jax.config.update("jax_enable_x64", True)

from .errors import InputError, SetupError  # noqa: E402
from .medium import Medium  # noqa: E402
from .phase import (  # noqa: E402
    ellipe,
    hg_azimuthal_integral,
    mixture_mean_cosine,
    phase_hg,
    phase_hg_mixture,
)
from .render import RenderGeometry, RenderSettings, prepare_render, render, render_components  # noqa: E402
from .scene import (  # noqa: E402
    DEFAULT_SETUP_TOML,
    Camera,
    Scene,
    Source,
    Tank,
    default_scene,
    load_setup,
    parse_setup,
    scene_to_toml,
)

__all__ = [
    "InputError",
    "SetupError",
    "Medium",
    "phase_hg",
    "phase_hg_mixture",
    "mixture_mean_cosine",
    "ellipe",
    "hg_azimuthal_integral",
    "RenderGeometry",
    "RenderSettings",
    "prepare_render",
    "render",
    "render_components",
    "Camera",
    "Scene",
    "Source",
    "Tank",
    "DEFAULT_SETUP_TOML",
    "default_scene",
    "load_setup",
    "parse_setup",
    "scene_to_toml",
]
