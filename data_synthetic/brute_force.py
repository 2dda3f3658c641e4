"""Brute-force single scattering along single rays: a reference for ``model.render``.

For a ray in the water (origin o, unit direction u, length t_end) it evaluates

    L_ss = ∫₀^{t_end} σs e^{−σt t} ∫_{S_vis} L e^{−σt |y − x|} p(ω · u) cos θ_y / |y − x|² dA dt

directly: the inner integral over the *surface* of the emitting sphere (its visible
part, cos γ ≥ r/d about the axis toward the point x), with a dense product rule —
composite Gauss–Legendre in q, where cos γ = r/d + (1 − r/d) q² (which removes the √
behaviour of cos θ_y at the limb), and in the azimuth, both with panels shrinking
geometrically toward the spot where the phase function peaks — and the outer integral by adaptive Gauss–Kronrod quadrature (QUADPACK via scipy). It shares
no formula with the model's quadrature (no closed-form azimuthal integral, no graded
rules, no angle substitution, no tables), only the definition of the HG phase function.

NumPy, float64; slow by design (seconds per ray).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import quad

__all__ = ["hg", "cap_radiance", "single_scatter_ray"]


def hg(cos_theta, g):
    """Henyey–Greenstein phase function, 1/sr (written out here to stay independent)."""
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * np.pi * denom**1.5)


def _graded_rule(lo: float, hi: float, foci, n_per_panel: int, levels: int = 16):
    """Composite Gauss–Legendre on [lo, hi], panels shrinking geometrically toward each focus."""
    span = hi - lo
    cuts = {lo, hi}
    for focus in foci:
        cuts.add(min(max(focus, lo), hi))
        for k in range(1, levels + 1):
            for c in (focus - span * 2.0**-k, focus + span * 2.0**-k):
                if lo < c < hi:
                    cuts.add(c)
    cuts = np.array(sorted(cuts))
    x, w = np.polynomial.legendre.leggauss(n_per_panel)
    a, b = cuts[:-1, None], cuts[1:, None]
    nodes = (0.5 * (b - a) * (x + 1.0) + a).ravel()
    weights = (0.5 * (b - a) * w).ravel()
    return nodes, weights


def cap_radiance(x, u, center, radius, sigma_t, lobes, n_per_panel=12):
    """∫ over the visible sphere of e^{−σt |y−x|} p(ω·u) dΩ (per unit L), at point x.

    ``lobes`` is a sequence of (weight, g). ``u`` is the camera ray's direction, so the
    scattering angle has cos θ = ω · u with ω the direction from x toward the surface.
    The surface is parametrised by q (cos γ = r/d + (1 − r/d) q², γ measured from the
    axis toward x) and the azimuth φ about that axis, φ = 0 toward u; both rules are
    graded toward the surface point where the phase function peaks (where the line
    x + s u meets the sphere, or the nearest point of the limb), and q also toward the
    point of the sphere nearest to x.
    """
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    c = np.asarray(center, float)
    rel = x - c
    d = np.linalg.norm(rel)
    if d <= radius:
        return 0.0
    axis = rel / d
    perp = u - (u @ axis) * axis
    if np.linalg.norm(perp) < 1e-12:
        helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        perp = np.cross(axis, helper)
    e1 = perp / np.linalg.norm(perp)
    e2 = np.cross(axis, e1)
    mu_l = radius / d
    # Where the forward peak of the phase function lands on the sphere.
    t_c = -(rel @ u)
    disc = t_c * t_c - (d * d - radius * radius)
    if disc > 0 and t_c > 0:
        y_u = x + (t_c - np.sqrt(disc)) * u
        mu_u = ((y_u - c) @ axis) / radius
        q_focus = np.sqrt(np.clip((mu_u - mu_l) / (1.0 - mu_l), 0.0, 1.0))
    else:
        q_focus = 0.0
    # Foci: the phase peak, and the sub-point (q = 1), where 1/|y − x|² peaks close to the sphere.
    q, wq = _graded_rule(0.0, 1.0, (q_focus, 1.0), n_per_panel)
    phi, wphi = _graded_rule(0.0, np.pi, (0.0,), n_per_panel)
    mu = mu_l + (1.0 - mu_l) * q * q
    dmu = 2.0 * (1.0 - mu_l) * q * wq
    sin_g = np.sqrt(np.maximum(1.0 - mu * mu, 0.0))
    normal = (
        mu[:, None, None] * axis
        + (sin_g[:, None] * np.cos(phi)[None, :])[..., None] * e1
        + (sin_g[:, None] * np.sin(phi)[None, :])[..., None] * e2
    )
    v = c + radius * normal - x
    dist = np.linalg.norm(v, axis=-1)
    omega = v / dist[..., None]
    cos_emit = np.maximum(-np.sum(normal * omega, axis=-1), 0.0)
    p = sum(w * hg(omega @ u, g) for w, g in lobes)
    f = np.exp(-sigma_t * dist) * p * cos_emit / dist**2
    # φ ∈ [0, π] by the mirror symmetry about the plane of the axis and u.
    area = 2.0 * radius * radius * dmu[:, None] * wphi[None, :]
    return float(np.sum(f * area))


def single_scatter_ray(
    origin, direction, t_end, center, radius, sigma_s, sigma_t, lobes, radiance=1.0,
    n_per_panel=12, epsrel=1e-6,
):
    """Single-scattered radiance reaching the ray's origin (in the water), per DESIGN units.

    Parameters
    ----------
    origin, direction : (3,) arrays
        The ray in the water (tank frame, mm), direction a unit vector.
    t_end : float
        Length of the ray in the water (to the black wall or the bulb), mm.
    center, radius : the emitting sphere, mm.
    sigma_s, sigma_t : float, 1/mm.
    lobes : sequence of (weight, g).
    radiance : float, the bulb's radiance in the water.
    """
    o = np.asarray(origin, float)
    u = np.asarray(direction, float)
    oc = o - np.asarray(center, float)
    t0 = -float(oc @ u)

    def f(t):
        x = o + t * u
        return np.exp(-sigma_t * t) * cap_radiance(x, u, center, radius, sigma_t, lobes, n_per_panel)

    points = [p for p in (t0,) if 0.0 < p < t_end]
    val, _ = quad(f, 0.0, t_end, points=points or None, limit=500, epsabs=0.0, epsrel=epsrel)
    return sigma_s * radiance * val
