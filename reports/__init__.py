"""dilumen.reports — what users do with a measurement: predictions of other
concentrations and blends, material tables with the BSSRDF quantities, renderer
exports (Mitsuba 3, pbrt-v4) and HTML reports. Depends on ``model`` only."""

from .predict import Component, predict
from .quantities import bssrdf_quantities, fresnel_diffuse_reflectance

__all__ = ["Component", "predict", "bssrdf_quantities", "fresnel_diffuse_reflectance"]
