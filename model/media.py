"""Media algebra: the dilution and mixture rules (Narasimhan et al. 2006, §5 and §7).

Dilution: a material at volume fraction c = volume_ml / total_ml in clear water has
coefficients σ = c · σ_natural (σa and σs alike) on top of the water's own, which the
clear-water reference photograph takes care of; the phase function is unchanged.

Mixture: in a blend of materials i at volume fractions c_i, every particle keeps its
cross sections, so the coefficients add, σa = Σ c_i σa_i and σs = Σ c_i σs_i, and the
phase function is the scattering-weighted mixture of the components' phase functions,
p = Σ c_i σs_i p_i / σs (exactly: each scattering event happens on a particle of kind i
with probability c_i σs_i / σs). With HG lobes the mixture is again a set of HG lobes;
its mean cosine is the same weighted mean of the lobes' g. A renderer that takes one HG
lobe gets the lobe with that mean cosine (``reduce_to_hg``): it keeps σs(1 − g), so the
diffusion limit, but not the shape of the phase function.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .medium import Medium

__all__ = ["concentration", "dilute", "natural_from_diluted", "dilute_medium", "mix", "reduce_to_hg"]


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


def dilute_medium(natural: Medium, c: float) -> Medium:
    """The medium of ``natural`` at volume fraction c (phase function unchanged)."""
    return Medium(natural.sigma_a * c, natural.sigma_s * c, natural.lobe_weights, natural.lobe_g)


def mix(components: Sequence[Medium], fractions: Sequence[float]) -> Medium:
    """The blend of natural-concentration media at volume fractions ``fractions`` (Σ ≤ 1; the
    rest is clear water). Lobes are concatenated with weights c_i σs_i w_ik / σs, per channel."""
    if len(components) == 0 or len(components) != len(fractions):
        raise InputError("mix: give one volume fraction per component")
    n = {m.n_channels for m in components}
    if len(n) != 1:
        raise InputError(f"mix: the components have different numbers of channels ({sorted(n)})")
    c = [float(f) for f in fractions]
    if any(not math.isfinite(f) or f < 0 for f in c) or sum(c) > 1 + 1e-9:
        raise InputError(f"mix: volume fractions must be ≥ 0 and sum to at most 1, got {c}")
    sigma_a = sum(f * m.sigma_a for f, m in zip(c, components))
    sigma_s = sum(f * m.sigma_s for f, m in zip(c, components))
    parts = [f * m.sigma_s[:, None] * m.lobe_weights / jnp.sum(m.lobe_weights, axis=-1, keepdims=True)
             for f, m in zip(c, components)]
    weights = jnp.concatenate(parts, axis=-1)
    total = jnp.sum(weights, axis=-1, keepdims=True)
    # A channel without scattering keeps a valid (isotropic-weighted) phase function.
    k = weights.shape[-1]
    weights = jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), 1.0 / k)
    lobe_g = jnp.concatenate([m.lobe_g for m in components], axis=-1)
    return Medium(jnp.asarray(sigma_a), jnp.asarray(sigma_s), weights, lobe_g)


def reduce_to_hg(medium: Medium) -> Medium:
    """One HG lobe per channel with the mixture's mean cosine (σs(1 − g) preserved)."""
    return Medium.hg(medium.sigma_a, medium.sigma_s, medium.g)
