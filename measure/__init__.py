"""dilumen.measure — from photo stacks to HDR radiance with a per-pixel variance.

Image reading (OpenImageIO, rawpy), exposure metadata, response calibration, the
noise-optimal merge, alignment, source localisation and validity masks. Depends on
``model`` only.
"""

from .merge import NoiseModel, estimate_noise, merge_exposures
from .pipeline import measure_stack
from .response import Response, calibrate_response
from .source import locate_source
from .stack import Stack, read_stack

__all__ = ["measure_stack", "read_stack", "Stack", "merge_exposures", "estimate_noise", "NoiseModel",
           "Response", "calibrate_response", "locate_source"]
