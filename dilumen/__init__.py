"""dilumen — scattering parameters of translucent liquids by dilution.

Narasimhan, Gupta, Donner, Ramamoorthi, Nayar and Jensen, "Acquiring Scattering
Properties of Participating Media by Dilution", ACM SIGGRAPH 2006.

This package is the command line (``dilumen``) and a small public API that re-exports
the stages: ``model`` (scene, optics, phase functions, the single-scattering image).
"""

__version__ = "0.1.0"

from model import (  # noqa: E402,F401
    Medium,
    Scene,
    default_scene,
    load_setup,
    parse_setup,
    phase_hg,
    phase_hg_mixture,
    prepare_render,
    render,
    render_components,
)
