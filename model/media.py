"""Media algebra: the dilution rule (Narasimhan et al. 2006, §5).

A material at volume fraction c = volume_ml / total_ml in clear water has coefficients
σ = c · σ_natural (σa and σs alike) on top of the water's own, which the clear-water
reference photograph takes care of; the phase function is unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["concentration", "dilute", "natural_from_diluted"]


def concentration(volume_ml: float, total_ml: float) -> float:
    """c = volume_ml / total_ml, checked: both positive and finite, volume ≤ total."""
    for name, v in (("volume_ml", volume_ml), ("total_ml", total_ml)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)) or v <= 0:
            raise InputError(f"{name} must be a positive number, got {v!r}")
    if volume_ml > total_ml:
        raise InputError(f"volume_ml ({volume_ml}) exceeds total_ml ({total_ml})")
    return float(volume_ml) / float(total_ml)


def dilute(sigma_natural, c: float) -> np.ndarray:
    """Coefficients at volume fraction c of a material with natural coefficients σ_natural."""
    return np.asarray(sigma_natural, float) * c


def natural_from_diluted(sigma_diluted, c: float) -> np.ndarray:
    """Invert the dilution rule: σ_natural = σ / c."""
    return np.asarray(sigma_diluted, float) / c
