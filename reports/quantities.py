"""Quantities of the diffusion (dipole) BSSRDF from σa, σs and g (Jensen, Marschner,
Levoy and Hanrahan, "A Practical Model for Subsurface Light Transport", SIGGRAPH 2001).

- reduced scattering σ's = σs (1 − g), reduced extinction σ't = σa + σ's,
  reduced albedo α' = σ's / σ't;
- effective transport coefficient σtr = √(3 σa σ't); the diffuse mean free path
  ℓd = 1/σtr, the distance over which diffuse light falls by 1/e; the transport mean
  free path ℓ'u = 1/σ't;
- the diffuse Fresnel reflectance of a boundary of relative index η (Egan and Hilgeman's
  fit, as in Jensen et al. eq. 5), Fdr = −1.440/η² + 0.710/η + 0.668 + 0.0636 η, and
  A = (1 + Fdr)/(1 − Fdr);
- the dipole's total diffuse reflectance (Jensen et al. 2001; Jensen and Buhler 2002),
  Rd = (α'/2) (1 + exp(−(4/3) A √(3(1 − α')))) exp(−√(3(1 − α'))).

Coefficients in 1/mm, lengths in mm. Works elementwise on arrays (draws).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bssrdf_quantities", "fresnel_diffuse_reflectance", "QUANTITIES"]

QUANTITIES = ("sigma_s_reduced", "sigma_t_reduced", "albedo_reduced", "sigma_tr", "diffuse_mfp", "transport_mfp",
              "Rd")


def fresnel_diffuse_reflectance(eta: float) -> float:
    """Fdr of a boundary with relative index of refraction η (inside over outside)."""
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def bssrdf_quantities(sigma_a, sigma_s, g, eta: float = 1.3) -> dict:
    """σ's, σ't, α', σtr, ℓd = 1/σtr, ℓ'u = 1/σ't (mm) and Rd, elementwise."""
    sigma_a, sigma_s, g = (np.asarray(x, float) for x in (sigma_a, sigma_s, g))
    s_red = sigma_s * (1.0 - g)
    t_red = sigma_a + s_red
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.where(t_red > 0, s_red / t_red, 0.0)
        sigma_tr = np.sqrt(3.0 * sigma_a * t_red)
        ld = np.where(sigma_tr > 0, 1.0 / sigma_tr, np.inf)
        lu = np.where(t_red > 0, 1.0 / t_red, np.inf)
    fdr = fresnel_diffuse_reflectance(eta)
    a = (1.0 + fdr) / (1.0 - fdr)
    root = np.sqrt(3.0 * (1.0 - alpha))
    rd = 0.5 * alpha * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)
    return {"sigma_s_reduced": s_red, "sigma_t_reduced": t_red, "albedo_reduced": alpha, "sigma_tr": sigma_tr,
            "diffuse_mfp": ld, "transport_mfp": lu, "Rd": rd}
