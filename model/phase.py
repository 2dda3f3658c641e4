"""Phase functions: Henyey–Greenstein lobes and their weighted mixtures.

The Henyey–Greenstein (HG) phase function (Henyey & Greenstein 1941, ApJ 93, 70)

    p(cos θ; g) = (1 − g²) / (4π (1 + g² − 2 g cos θ)^{3/2})       [1/sr]

is normalised over the sphere, ∫ p dω = 1, and its mean cosine ⟨cos θ⟩ is g. θ is the
angle between the direction light travels before and after scattering (θ = 0 is
forward). A mixture ∑_k w_k p(·; g_k) with ∑ w_k = 1 is again normalised and has mean
cosine ∑ w_k g_k; it is the exact phase function of a blend of media (the weights are
the σs-fractions of the components, Narasimhan et al. 2006, §6).

Also here: the azimuthal integral of an HG lobe in closed form,

    ∫₀^{2π} p(cos β cos ψ + sin β sin ψ cos φ) dφ
        = (1 − g²)/π · E(m) / ((a − b) √(a + b)),
    a = 1 + g² − 2g cos β cos ψ,  b = 2g sin β sin ψ,  m = 2b / (a + b),

(Gradshteyn & Ryzhik 2.576), with E the complete elliptic integral of the second kind.
It turns the integral of the phase function over the cap of a spherical source into a
one-dimensional integral (see ``model.render``). a − b and a + b are evaluated in the
forms (1 − g)² + 4g sin²((β ∓ ψ)/2), which keep their relative precision in float32
where the lobe is sharpest.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._fastmath import sin_bounded

__all__ = [
    "phase_hg",
    "phase_hg_mixture",
    "mixture_mean_cosine",
    "ellipe",
    "hg_azimuthal_integral",
    "hg_mixture_azimuthal_integral",
    "hg_lobe_width",
]

# Abramowitz & Stegun 17.3.36: E(m) = 1 + Σ a_i m1^i + ln(1/m1) Σ b_i m1^i,  |error| < 2e-8.
_ELLIPE_A = (0.44325141463, 0.06260601220, 0.04757383546, 0.01736506451)
_ELLIPE_B = (0.24998368310, 0.09200180037, 0.04069697526, 0.00526449639)


def phase_hg(cos_theta: ArrayLike, g: ArrayLike) -> Float[Array, "..."]:
    """Henyey–Greenstein phase function.

    Parameters
    ----------
    cos_theta : array_like
        Cosine of the scattering angle (1 = forward).
    g : array_like
        Mean cosine, −1 < g < 1.

    Returns
    -------
    p : Array
        Phase function value in 1/sr, broadcast over the inputs.
    """
    cos_theta = jnp.asarray(cos_theta)
    g = jnp.asarray(g)
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * jnp.pi * denom * jnp.sqrt(denom))


def phase_hg_mixture(
    cos_theta: ArrayLike, weights: ArrayLike, g: ArrayLike
) -> Float[Array, "..."]:
    """Weighted mixture of HG lobes, ∑_k w_k p(cos θ; g_k).

    ``weights`` and ``g`` carry the lobes on their last axis; ``cos_theta`` broadcasts
    against the leading axes. Weights are used as given (they should sum to 1).
    """
    cos_theta = jnp.asarray(cos_theta)[..., None]
    return jnp.sum(jnp.asarray(weights) * phase_hg(cos_theta, g), axis=-1)


def mixture_mean_cosine(weights: ArrayLike, g: ArrayLike) -> Float[Array, "..."]:
    """Mean cosine ∑ w_k g_k / ∑ w_k of an HG mixture (lobes on the last axis)."""
    weights = jnp.asarray(weights)
    return jnp.sum(weights * jnp.asarray(g), axis=-1) / jnp.sum(weights, axis=-1)


def _ellipe_from_m1(m1: Array) -> Array:
    """E(m) from the complementary parameter m1 = 1 − m (A&S 17.3.36)."""
    m1 = jnp.clip(m1, 1e-30, 1.0)
    poly_a = 1.0 + m1 * (
        _ELLIPE_A[0] + m1 * (_ELLIPE_A[1] + m1 * (_ELLIPE_A[2] + m1 * _ELLIPE_A[3]))
    )
    poly_b = m1 * (
        _ELLIPE_B[0] + m1 * (_ELLIPE_B[1] + m1 * (_ELLIPE_B[2] + m1 * _ELLIPE_B[3]))
    )
    return poly_a - poly_b * jnp.log(m1)


def ellipe(m: ArrayLike) -> Float[Array, "..."]:
    """Complete elliptic integral of the second kind, E(m) = ∫₀^{π/2} √(1 − m sin²t) dt.

    Parameter convention as in ``scipy.special.ellipe`` (m = k²), 0 ≤ m ≤ 1; absolute
    error below 2e-8 (Abramowitz & Stegun 17.3.36), smooth and differentiable.
    """
    return _ellipe_from_m1(1.0 - jnp.asarray(m))


def hg_lobe_width(g: ArrayLike) -> Float[Array, "..."]:
    """Angular half-width (rad) of the forward HG peak, (1 − |g|)/√|g|, clipped to [1e-4, 2].

    Beyond the peak p falls like a Lorentzian of this width; quadratures use it as the
    scale of their grading.
    """
    ga = jnp.abs(jnp.asarray(g))
    return jnp.clip((1.0 - ga) / jnp.sqrt(jnp.maximum(ga, 1e-6)), 1e-4, 2.0)


def hg_azimuthal_integral(
    beta: ArrayLike, psi: ArrayLike, g: ArrayLike
) -> Float[Array, "..."]:
    """∫₀^{2π} p_HG(cos β cos ψ + sin β sin ψ cos φ; g) dφ in closed form.

    This is the phase function integrated over a ring of directions at angle β from an
    axis that makes angle ψ with the outgoing direction (both in radians, in [0, π];
    the half-angle sines use a polynomial valid there).

    Returns
    -------
    Array
        The azimuthal integral, 1/sr · rad.
    """
    beta = jnp.asarray(beta)
    psi = jnp.asarray(psi)
    g = jnp.asarray(g)
    # p(μ; g) = p(−μ; −g): a backward lobe is a forward lobe about the reversed axis.
    psi_eff = jnp.where(g < 0, jnp.pi - psi, psi)
    ga = jnp.abs(g)
    one_minus_g_sq = (1.0 - ga) ** 2
    a_minus_b = one_minus_g_sq + 4.0 * ga * sin_bounded(0.5 * (beta - psi_eff)) ** 2
    a_plus_b = one_minus_g_sq + 4.0 * ga * sin_bounded(0.5 * (beta + psi_eff)) ** 2
    m1 = a_minus_b / a_plus_b
    return (1.0 - ga * ga) / jnp.pi * _ellipe_from_m1(m1) / (a_minus_b * jnp.sqrt(a_plus_b))


def hg_mixture_azimuthal_integral(
    beta: ArrayLike, psi: ArrayLike, weights: ArrayLike, g: ArrayLike
) -> Float[Array, "..."]:
    """Azimuthal integral of an HG mixture; lobes on the last axis of ``weights``, ``g``."""
    beta = jnp.asarray(beta)[..., None]
    psi = jnp.asarray(psi)[..., None]
    return jnp.sum(jnp.asarray(weights) * hg_azimuthal_integral(beta, psi, g), axis=-1)
