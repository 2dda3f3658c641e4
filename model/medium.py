"""Homogeneous participating media: σa, σs and an HG-mixture phase function per channel.

Radiative transfer in a homogeneous medium (Chandrasekhar 1960) needs, per wavelength
band, the absorption coefficient σa, the scattering coefficient σs (both 1/mm here) and
the phase function. dilumen uses Henyey–Greenstein lobes and their weighted mixtures;
a single material is one lobe, a blend of materials the σs-weighted mixture of theirs.
σt = σa + σs is the extinction, σs/σt the single-scattering albedo.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["Medium"]


class Medium(eqx.Module):
    """Coefficients per channel (shape (C,)) and HG lobes per channel (shape (C, K))."""

    sigma_a: Float[Array, " C"]
    sigma_s: Float[Array, " C"]
    lobe_weights: Float[Array, "C K"]
    lobe_g: Float[Array, "C K"]

    @classmethod
    def hg(cls, sigma_a: ArrayLike, sigma_s: ArrayLike, g: ArrayLike) -> "Medium":
        """A medium with one HG lobe per channel (arrays broadcast to a common (C,))."""
        sigma_a, sigma_s, g = jnp.broadcast_arrays(
            jnp.atleast_1d(jnp.asarray(sigma_a, float)),
            jnp.atleast_1d(jnp.asarray(sigma_s, float)),
            jnp.atleast_1d(jnp.asarray(g, float)),
        )
        return cls(sigma_a, sigma_s, jnp.ones_like(g)[:, None], g[:, None])

    @property
    def sigma_t(self) -> Float[Array, " C"]:
        return self.sigma_a + self.sigma_s

    @property
    def albedo(self) -> Float[Array, " C"]:
        return self.sigma_s / self.sigma_t

    @property
    def g(self) -> Float[Array, " C"]:
        """Mean cosine of each channel's phase function."""
        w = self.lobe_weights
        return jnp.sum(w * self.lobe_g, axis=-1) / jnp.sum(w, axis=-1)

    @property
    def n_channels(self) -> int:
        return self.sigma_s.shape[0]
