"""The single-scattering photograph of the lit tank (Narasimhan et al. 2006, §3–4).

A camera ray enters the water at the front wall and runs a distance s to the black
walls or the bulb. Light of the bulb that scattered once toward the camera reaches it
with radiance (in the water, just inside the wall)

    L_glow = ∫₀^{t_end} σs e^{−σt t} ∫_cap L e^{−σt ℓ(ω)} p(ω · u) dω dt,

where the inner integral runs over the cap of the emitting sphere (centre at distance
d, radius r, half-angle α = asin(r/d)) visible from the point, ℓ(ω) is the distance
from the point to the sphere's surface along ω, u the ray direction and p the phase
function (an HG mixture). Far from the bulb the inner integral tends to the point form
π r² L p(cos ψ) e^{−σt(d−r)} / d²; near it, it does not, because the cap is as wide as
the HG lobe. The bulb itself contributes L e^{−σt t_hit} to the rays that hit it. Light
of the bulb that the front wall reflects back into the tank (its Fresnel images in the
wall's two faces, the outer one reflecting totally beyond 48.6° in the water) adds a
glow of its own, small except near the tank's edges, computed in the point form about
each image (``_mirror_nodes``). Everything is
finally multiplied by T_wall / n_water² (``model.optics``).

Quadrature (all of it Gauss–Legendre, the sizes tested against brute force in
``tests/test_render.py``):

- The cap: ∫₀^{2π} p dφ in closed form (``phase.hg_azimuthal_integral``), leaving an
  integral over the polar angle β about the axis to the centre. It is split at the peak
  β* = min(ψ, α) of the lobe and graded toward it by β = β* ± w sinh(s), w the lobe
  width, which turns the Lorentzian-like peak into a smooth function of s.
- Along a ray, with τ = t − t0 measured from the closest approach (impact parameter b):
  τ = s_e tan χ, s_e = √(b² + r²), i.e. the angle seen from the source, which flattens
  the 1/d² peak. Rays that pass within 2r of the centre (or hit the bulb) are integrated
  directly with 32 nodes.
- All other rays use a table per channel: with t + d − r = (t0 − r) + (τ + √(b² + τ²))
  the attenuation factorises, so the glow is σs L e^{−σt(t0−r)} [K(b, χ₁) − K(b, χ₀)]
  for a cumulative integral K tabulated over (log b, v) with χ = −π/2 + w₀ sinh v
  (dense toward the forward lobe) and referenced to the closest approach, so that no
  ray's value is a small difference of large ones. K is interpolated by cubic Hermite
  polynomials in v, with its exact derivative, and Catmull–Rom in log b.

Pixels: a sensor pixel averages over its area (a box filter). Pixels on the rim of the
bulb's image are supersampled (the bulb with an antialiased edge on 16 × 16 samples),
so that the bulb's flux is right even when it spans a few pixels; the glow is
supersampled where a pixel's centre ray does not stand for its mean: on the tank's
silhouette and where rays change the wall they leave by (3 × 3 rays), wherever the
pixel's footprint exceeds 0.1 of its distance from the bulb (the glow's curvature; n × n
rays, n = footprint / (0.025 · distance) between 3 and 15), and where the ray's path to the
black walls bends enough to move the pixel's mean by 0.2 % (rays that leave by a side
wall, floor or lid near the silhouette; n × n rays, enough to leave 1e-4 of the path's
bend, at most 15). Elsewhere a pixel is its centre ray, as DESIGN.md samples it, plus the
box filter's curvature term h²∇²f / 24 from the five-point Laplacian of the pixels
(``_box_stencil``). Against pixels averaged over 8 × 8 sub-pixels (48 × 48 and 64 × 64, the
DESIGN.md tank; tests/test_render.py) the rings about the bulb agree within 0.05 % and the
band along the walls within 0.01 %, and a fit of such pixels (espresso at its published
dilution, 64 × 64) finds σs and σt within 0.09 %. Until stop 37 (centre rays alone, 3 × 3
rays where the path bends, sub-rays of 0.05 of the distance) rings were up to 0.31 % off,
the last pixels before the side walls 0.4-0.5 % high, and that fit's σt came out 0.45 %
high, 2.5 times its std; before (3 × 3 rays where the footprint exceeded 0.15 of the
distance, nothing for the bending paths) pixels 1-2 px from the bulb's centre were 1.4 %
low, 6-10 px out 0.4 % low, and the last pixels before the side walls 1-4 % high.

The geometry of every ray and node is fixed by the setup and computed once, in
float64, by :func:`prepare_render`; :func:`render` is then a pure jitted function of
the medium and the source radiance, float32 by default (tested against float64).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._fastmath import cos_bounded, sin_bounded
from .medium import Medium
from .optics import (
    enter_water,
    exit_distance,
    front_wall_reflectance,
    intersect_sphere,
    pixel_directions,
)
from .phase import hg_azimuthal_integral, hg_lobe_width, phase_hg
from .scene import Scene

__all__ = [
    "RenderSettings",
    "RenderGeometry",
    "prepare_render",
    "prepare_points",
    "restrict_to_pixels",
    "trace_points",
    "traceable_scene",
    "pixel_corners_valid",
    "render",
    "render_components",
    "channel_glow",
    "cap_integral",
    "glow_along_rays",
]


class RenderSettings(eqx.Module):
    """Quadrature sizes. The defaults are what the accuracy tests were run with."""

    cap_nodes: int = 8  # per side of the lobe peak
    ray_nodes: int = 32  # along near rays
    mirror_nodes: int = 8  # along every ray, for the wall-reflected source
    near_radius: float = 2.0  # rays within this many bulb radii are integrated directly
    table_rows: int = 64  # log-spaced impact parameters
    table_dv: float = 0.04  # spacing of the table's v axis
    table_w0: float = 0.005  # rad, grading scale of χ near the forward direction
    glow_subsamples: int = 3  # per axis, where a pixel's centre does not represent it (at least)
    max_glow_subsamples: int = 15  # per axis, at most
    max_near_subsamples: int = 9  # per axis, at most, for pixels whose centre ray passes within near_radius
    sub_ray_ratio: float = 0.025  # sub-rays per axis: footprint / (impact parameter · this), within the two
    box_filter_ratio: float = 0.1  # supersample the glow where footprint > ratio × impact parameter (0.15: -0.4 % 6-10 px out)
    exit_curvature: float = 0.002  # ... and where the path to the black walls bends enough to move the box mean by this share
    exit_tolerance: float = 1e-4  # there, sub-rays enough to leave at most this share of it (within the two)
    bulb_subsamples: int = 16  # per axis, on the rim of the bulb's image
    wall_reflection: bool = True
    box_curvature: bool = True  # a centre ray's pixel gets the box filter's curvature term (_box_stencil)


@functools.cache
def _gauss(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


# ---------------------------------------------------------------------------------------
# The cap integral (traced)
# ---------------------------------------------------------------------------------------


def _phase_width(lobe_weights: Array, lobe_g: Array) -> Array:
    """Grading width for a channel: the narrowest forward lobe that carries weight."""
    w = hg_lobe_width(lobe_g)
    significant = (lobe_weights > 1e-3) & (lobe_g > 0)
    return jnp.min(jnp.where(significant, w, 1.0))


def _sqrt_nonneg(x: Array) -> Array:
    """√max(x, 0) with a zero (not NaN) derivative where x ≤ 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def cap_integral(
    d: ArrayLike,
    psi: ArrayLike,
    alpha: ArrayLike,
    sigma_t: ArrayLike,
    radius: float,
    lobe_weights: ArrayLike,
    lobe_g: ArrayLike,
    n_nodes: int = 8,
) -> Float[Array, "..."]:
    """∫_cap e^{−σt (ℓ(ω) − (d − r))} p(ω · u) dω over the cap of a sphere.

    Parameters
    ----------
    d : array_like
        Distance from the point to the sphere's centre, mm (≥ r).
    psi : array_like
        Angle (rad, 0…π) between the outgoing direction u and the direction to the centre.
    alpha : array_like
        Half-angle of the cap, asin(r/d), rad.
    sigma_t : scalar
        Extinction, 1/mm; only the attenuation relative to the nearest point of the
        sphere is included (multiply by e^{−σt (d − r)} for the absolute value).
    radius : scalar
        Sphere radius r, mm (a number or a 0-d array).
    lobe_weights, lobe_g : (K,) arrays
        The HG mixture.
    n_nodes : int
        Gauss nodes on each side of the lobe's peak.

    Returns
    -------
    Array
        The phase-weighted solid angle of the cap (dimensionless), shape of ``d``.
    """
    d = jnp.asarray(d)
    psi = jnp.asarray(psi)
    alpha = jnp.asarray(alpha)
    dtype = d.dtype
    x, w = (jnp.asarray(a, dtype) for a in _gauss(n_nodes))
    # The lobe's width only places the nodes (the integral does not depend on it), so it
    # is held fixed under differentiation: the derivative is then the quadrature of the
    # integrand's derivative at these nodes, within 2.5e-6 of the derivative of the
    # quadrature itself (48×48 image, g 0.5–0.97, float32 and float64), and the glow's
    # forward derivative in g costs half as much (the table's two tangents 114 → 58 ms).
    width = jax.lax.stop_gradient(_phase_width(jnp.asarray(lobe_weights), jnp.asarray(lobe_g)).astype(dtype))
    beta_peak = jnp.minimum(psi, alpha)
    w_eff = jnp.sqrt(width * width + (psi - beta_peak) ** 2)
    total = jnp.zeros_like(d)
    for side, length in ((-1.0, beta_peak), (1.0, alpha - beta_peak)):
        big_s = jnp.arcsinh(length / w_eff)[..., None]
        s = big_s * x
        em1 = jnp.expm1(s)
        sinh = em1 * (em1 + 2.0) / (2.0 * (em1 + 1.0))
        cosh = sinh + 1.0 / (em1 + 1.0)
        delta = w_eff[..., None] * sinh
        weight = w_eff[..., None] * cosh * big_s * w
        beta = jnp.clip(beta_peak[..., None] + side * delta, 0.0, alpha[..., None])
        sb, cb = sin_bounded(beta), cos_bounded(beta)
        dd = d[..., None]
        ell_rel = dd * cb - _sqrt_nonneg(radius * radius - (dd * sb) ** 2) - (dd - radius)
        att = jnp.exp(-sigma_t * ell_rel)
        phase = jnp.zeros_like(beta)
        for k in range(jnp.shape(lobe_g)[-1]):
            phase = phase + lobe_weights[k] * hg_azimuthal_integral(beta, psi[..., None], lobe_g[k])
        total = total + jnp.sum(weight * att * sb * phase, axis=-1)
    return total


# ---------------------------------------------------------------------------------------
# Static geometry (NumPy, float64)
# ---------------------------------------------------------------------------------------


class _NearRays(eqx.Module):
    """Rays integrated directly: per ray and node, distances and angles to the bulb."""

    index: Array  # (R,) flat pixel index
    weight: Array  # (R,) share of the pixel (1 or 1/S²) times T_wall/n²
    t: Array  # (R, N) distance from the front wall
    dt: Array  # (R, N) quadrature weight, mm
    d: Array  # (R, N) distance to the bulb's centre
    psi: Array  # (R, N)
    alpha: Array  # (R, N)


class _FarRays(eqx.Module):
    """Rays read from the table: taps and weights of the interpolation, per ray."""

    index: Array  # (R,)
    weight: Array  # (R,)
    t0_minus_r: Array  # (R,)
    taps: Array  # (R, 32) int32 into the flattened [K, K'] table
    tap_weights: Array  # (R, 32)


class _Table(eqx.Module):
    """Nodes of the cumulative-glow table: rows of impact parameter, columns in v."""

    b: Array  # (NB,)
    d: Array  # (NB, 2NV−1) grid nodes interleaved with midpoints
    psi: Array
    alpha: Array
    tau_plus_d: Array
    dtau_dv: Array
    dv: float = eqx.field(static=True)
    j0: int = eqx.field(static=True)  # column of χ = 0


class _Mirror(eqx.Module):
    """Point-form glow of the bulb's image in the front wall, per ray and node."""

    index: Array  # (R,)
    weight: Array  # (R,)
    geometric: Array  # (R, N) dt · Ω · R_wall
    path: Array  # (R, N) total path in water, t + d' − r
    cos_theta: Array  # (R, N) scattering angle cosine


class _Bulb(eqx.Module):
    """Samples of the bulb seen directly: pixel, weight (coverage × T/n²), path length."""

    index: Array
    weight: Array
    path: Array


class _BoxStencil(eqx.Module):
    """Pixels whose glow is their centre ray, and their four neighbours (``_box_stencil``)."""

    index: Array  # (n,) pixel
    neighbours: Array  # (n, 4) the pixels above, below, left and right of it


class RenderGeometry(eqx.Module):
    """Everything about the setup that the parameters do not change."""

    shape: tuple[int, int] = eqx.field(static=True)  # (height, width)
    radius: Array  # of the bulb, mm (an array: setups that differ in it share compiled programs)
    settings: RenderSettings = eqx.field(static=True)
    near: _NearRays
    far: _FarRays
    table: _Table
    mirror: _Mirror | None
    bulb: _Bulb
    bulb_coverage: Array  # (H, W) fraction of each pixel covered by the bulb
    bulb_path: Array  # (H, W) coverage-weighted mean path in water to the bulb, mm
    radiance_factor: Array  # (H, W) T_wall / n² of the centre ray (0 outside the tank)
    box: _BoxStencil | None = None  # the centre-ray pixels' curvature term (None: none)


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def traceable_scene(scene: Scene) -> tuple[Scene, float, float]:
    """The same setup with its numbers as float64 arrays (traced, not static) and a camera
    of one pixel of the same pitch, and the shifts (rows, cols) that move image points to
    it (x_s = (col − W/2) · pitch either way): jitted tracers of every setup and image
    size then share one compiled program."""
    import dataclasses

    nx, ny = scene.camera.resolution
    cam = scene.camera
    one_pixel = dataclasses.replace(cam, resolution=(1, 1), sensor_width=float(cam.sensor_width) / nx)
    canonical = dataclasses.replace(scene, camera=one_pixel, channels=("",))
    arrays = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), canonical)
    return arrays, 0.5 - 0.5 * ny, 0.5 - 0.5 * nx


_TRACE_CHUNK = 1 << 13  # points per call of the tracer


@eqx.filter_jit
def _trace_jit(scene: Scene, rows: Array, cols: Array) -> dict[str, Array]:
    cam = scene.camera
    dirs = pixel_directions(cam, rows, cols)
    wr = enter_water(cam.position, dirs, scene.tank, scene.medium_ior)
    t_exit = exit_distance(wr.origin, wr.direction, scene.tank)
    t0, b, t_hit, hit = intersect_sphere(wr.origin, wr.direction, scene.source.position, scene.source.radius)
    return dict(origin=wr.origin, direction=wr.direction, factor=wr.radiance_factor, valid=wr.valid,
                t_exit=t_exit, t0=t0, b=b, hit=hit, t_hit=t_hit)


def pixel_corners_valid(scene: Scene) -> np.ndarray:
    """(H + 1, W + 1) bool: whether the camera ray through each pixel corner enters the water."""
    w, h = scene.camera.resolution
    ii, jj = np.meshgrid(np.arange(h + 1), np.arange(w + 1), indexing="ij")
    return trace_points(scene, ii.ravel().astype(float), jj.ravel().astype(float))["valid"].reshape(h + 1, w + 1)


def trace_points(scene: Scene, rows: ArrayLike, cols: ArrayLike) -> dict[str, np.ndarray]:
    """Camera rays through image points (pixel coordinates), refracted into the water.

    Returns a dict of float64/bool NumPy arrays, one entry per point: ``origin`` and
    ``direction`` in the water, ``factor`` (T_wall/n², 0 for rays that miss the
    tank), ``valid``, ``t_exit`` (to the black walls), ``t0`` and ``b`` (closest
    approach to the bulb's centre), ``hit``, ``t_hit`` and ``t_end`` (where the ray's
    glow ends: the bulb or the wall).
    """
    rows, cols = np.broadcast_arrays(np.asarray(rows, np.float64), np.asarray(cols, np.float64))
    shape = rows.shape
    arrays, row_shift, col_shift = traceable_scene(scene)
    rows, cols = rows.ravel() + row_shift, cols.ravel() + col_shift
    # In chunks of one size, the last padded (copies of the first point): every count of
    # points, like every setup, runs the one compiled program.
    n = rows.size
    padded = max(_TRACE_CHUNK, -(-n // _TRACE_CHUNK) * _TRACE_CHUNK)
    rows = np.concatenate([rows, np.full(padded - n, rows[0] if n else 0.0)])
    cols = np.concatenate([cols, np.full(padded - n, cols[0] if n else 0.0)])
    chunks = [_trace_jit(arrays, jnp.asarray(rows[i : i + _TRACE_CHUNK]), jnp.asarray(cols[i : i + _TRACE_CHUNK]))
              for i in range(0, padded, _TRACE_CHUNK)]
    out = {k: np.concatenate([np.asarray(c[k]) for c in chunks])[:n] for k in chunks[0]}
    out = {k: v.reshape(shape + v.shape[1:]) for k, v in out.items()}
    out["t_end"] = np.where(out["hit"], out["t_hit"], out["t_exit"])
    return out


def _chi_nodes(t0, b, t_end, s_e, n):
    """Gauss nodes in χ on each ray: returns t (R, n) and the weights dt (R, n)."""
    x, w = _gauss(n)
    chi_a = np.arctan2(-t0, s_e)
    chi_b = np.arctan2(t_end - t0, s_e)
    chi = chi_a[:, None] + (chi_b - chi_a)[:, None] * x
    tau = s_e[:, None] * np.tan(chi)
    dt = s_e[:, None] / np.cos(chi) ** 2 * ((chi_b - chi_a)[:, None] * w)
    return t0[:, None] + tau, tau, dt


def _near_nodes(t0, b, t_end, r, n):
    """Nodes along rays that pass near or hit the sphere, in the tangent-length variable.

    The solid angle of the sphere has a square-root singularity where the distance d to
    its centre reaches r; with τ = t − t0, ℓ = √(d² − r²) = √(τ² + b² − r²) is the
    smooth variable. Passing rays (b ≥ r, c = √(b² − r²)): τ = c sinh s, split at the
    closest approach; rays that meet the sphere's extension (b < r, h = √(r² − b²)):
    |τ| = h cosh s from the surface. Both also flatten the 1/d² peak (ℓ grows like e^s).
    Returns t (R, n) and the weights dt (R, n).
    """
    x, w = _gauss(n // 2)
    tau_a, tau_b = -t0, t_end - t0
    c = np.sqrt(np.maximum(b * b - r * r, 0.0))
    h = np.sqrt(np.maximum(r * r - b * b, 0.0))
    passing = b >= r
    cs = np.maximum(c, 1e-12)
    hs = np.maximum(h, 1e-12)
    # Passing rays: two pieces, τ ≤ 0 and τ ≥ 0, each in s = asinh(τ/c).
    pieces = [(np.arcsinh(tau_a / cs), np.arcsinh(np.minimum(tau_b, 0.0) / cs)),
              (np.arcsinh(np.maximum(tau_a, 0.0) / cs), np.arcsinh(tau_b / cs))]
    # Other rays: all of the ray lies on one side of the sphere, |τ| ≥ h.
    side = np.where(tau_b <= 0, -1.0, 1.0)
    far_end = np.where(side < 0, -tau_a, tau_b) / hs
    near_end = np.where(side < 0, -tau_b, tau_a) / hs
    s_lo = np.arccosh(np.maximum(near_end, 1.0))
    s_hi = np.arccosh(np.maximum(far_end, 1.0))
    mid = 0.5 * (s_lo + s_hi)
    t_parts, dt_parts = [], []
    for k, (lo, hi) in enumerate(pieces):
        # For b < r the two pieces are the two halves of [s_lo, s_hi].
        lo_o, hi_o = (s_lo, mid) if k == 0 else (mid, s_hi)
        s = np.where(passing, lo, lo_o)[:, None] + np.where(passing, hi - lo, hi_o - lo_o)[:, None] * x
        ws = np.where(passing, hi - lo, hi_o - lo_o)[:, None] * w
        tau_p, dtau_p = cs[:, None] * np.sinh(s), cs[:, None] * np.cosh(s)
        tau_o, dtau_o = side[:, None] * hs[:, None] * np.cosh(s), hs[:, None] * np.sinh(s)
        tau = np.where(passing[:, None], tau_p, tau_o)
        dtau = np.where(passing[:, None], dtau_p, dtau_o)
        t_parts.append(t0[:, None] + tau)
        dt_parts.append(dtau * ws)
    return np.concatenate(t_parts, axis=1), np.concatenate(dt_parts, axis=1)


def _near_rays(rays, index, weight, r, settings) -> _NearRays:
    t0, b, t_end = rays["t0"], rays["b"], rays["t_end"]
    t, dt = _near_nodes(t0, b, t_end, r, settings.ray_nodes)
    tau = t - t0[:, None]
    d = np.maximum(np.hypot(b[:, None], tau), r * (1 + 1e-12))
    psi = np.arctan2(np.broadcast_to(b[:, None], tau.shape), -tau)
    alpha = np.arcsin(np.minimum(r / d, 1.0))
    return _NearRays(index=index, weight=weight, t=t, dt=dt, d=d, psi=psi, alpha=alpha)


def _table_axes(b_min: float, b_max: float, r: float, settings):
    """Rows (impact parameters) and the v axis of the cumulative table.

    The integrand stays finite as χ → ±π/2 (it tends to π r² p(cos ψ)/b), so the v axis
    runs over the whole ray, clipped only at |τ| ≈ 10⁷ b; a cutoff at the tank's size
    would put a kink within one cell of some queries.
    """
    nb = settings.table_rows
    # Catmull–Rom needs one row below and two above every query.
    lo, hi = math.log(b_min), math.log(max(b_max, b_min * 1.0001))
    step = (hi - lo) / max(nb - 4, 1)
    log_b = lo - step + step * np.arange(nb)
    w0 = settings.table_w0
    v_zero = math.asinh(0.5 * math.pi / w0)
    j0 = int(math.ceil(v_zero / settings.table_dv))
    dv = v_zero / j0
    nv = int(math.ceil(math.asinh(math.pi / w0) / dv)) + 1
    v = dv * np.arange(2 * nv - 1) / 2.0  # nodes and midpoints
    b = np.exp(log_b)
    edge = 0.5 * math.pi - 1e-7
    chi = -0.5 * math.pi + w0 * np.sinh(v)
    inside = np.abs(chi) < edge
    chi_c = np.clip(chi, -edge, edge)[None, :]
    tau = b[:, None] * np.tan(chi_c)
    dtau_dv = np.where(inside[None, :], b[:, None] / np.cos(chi_c) ** 2 * w0 * np.cosh(v)[None, :], 0.0)
    d = np.hypot(b[:, None], tau)
    psi = np.broadcast_to(0.5 * math.pi + chi_c, d.shape)
    alpha = np.arcsin(r / d)
    return dict(log_b=log_b, step=step, b=b, d=d, psi=psi, alpha=alpha, tau_plus_d=tau + d,
                dtau_dv=dtau_dv, dv=dv, nv=nv, j0=j0, w0=w0)


def _far_taps(rays, axes):
    """Interpolation taps for K(b, χ₁) − K(b, χ₀): Catmull–Rom rows × Hermite columns."""
    b, t0, t_end = rays["b"], rays["t0"], rays["t_end"]
    nb, nv, dv, w0 = len(axes["b"]), axes["nv"], axes["dv"], axes["w0"]
    x = (np.log(b) - axes["log_b"][0]) / axes["step"]
    i = np.clip(np.floor(x).astype(np.int64), 1, nb - 3)
    s = x - i
    row_w = np.stack([(-s**3 + 2 * s**2 - s) / 2, (3 * s**3 - 5 * s**2 + 2) / 2,
                      (-3 * s**3 + 4 * s**2 + s) / 2, (s**3 - s**2) / 2], axis=-1)
    rows = i[:, None] + np.arange(-1, 3)[None, :]
    taps, weights = [], []
    for tau, sign in ((t_end - t0, 1.0), (-t0, -1.0)):
        chi = np.arctan2(tau, b)
        y = np.arcsinh((chi + 0.5 * np.pi) / w0) / dv
        j = np.clip(np.floor(y).astype(np.int64), 0, nv - 2)
        u = y - j
        h = np.stack([2 * u**3 - 3 * u**2 + 1, dv * (u**3 - 2 * u**2 + u),
                      -2 * u**3 + 3 * u**2, dv * (u**3 - u**2)], axis=-1)
        cols = np.stack([j, j, j + 1, j + 1], axis=-1)
        is_deriv = np.array([0, 1, 0, 1])
        flat = (is_deriv[None, None, :] * nb * nv + rows[:, :, None] * nv + cols[:, None, :])
        wts = sign * row_w[:, :, None] * h[:, None, :] / b[:, None, None]
        taps.append(flat.reshape(len(b), 16))
        weights.append(wts.reshape(len(b), 16))
    return np.concatenate(taps, axis=1), np.concatenate(weights, axis=1)


@eqx.filter_jit
def _wall_reflectance_jit(cos_wall, scene):
    return front_wall_reflectance(cos_wall, scene.tank, scene.medium_ior)


def _mirror_nodes(rays, scene: Scene, settings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point-form nodes for the bulb's images in the front wall's two faces.

    The inner face (glass/water, or water/air without glass) is a plane mirror at z = 0:
    the image is the bulb reflected about it, with reflectance R_inner. Light reflected
    by the outer face (glass/air, totally beyond 48.6° in the water) crosses the glass
    twice and comes back displaced by 2·wall·tan θ_glass: for each node the water angle θ
    of that path is solved for (Newton on sin θ), the image's solid angle is π r²/(D_t D_s)
    with its tangential and sagittal distances D_t = Z/cos θ + 2 wall k cos²θ/cos³θ_g,
    D_s = Z/cos θ + 2 wall k/cos θ_g (k = n_water/n_glass, Z the two depths), and the
    reflectance is T_inner² R_outer/(1 − R_outer R_inner).
    Returns (geometric weight dt·Ω·R, path length in water, cos of the scattering angle),
    each (R, 2N): the inner face's N nodes, then the outer face's.
    """
    from .optics import _wall_faces

    c = np.asarray(scene.source.position, float)
    r = float(scene.source.radius)
    c_img = np.array([c[0], c[1], -c[2]])
    o, u, t_end = rays["origin"], rays["direction"], rays["t_end"]
    oc = o - c_img
    t0 = -np.sum(oc * u, axis=-1)
    b = np.sqrt(np.maximum(np.sum(oc * oc, axis=-1) - t0**2, 0.0))
    s_e = np.hypot(b, r)
    t, tau, dt = _chi_nodes(t0, b, t_end, s_e, settings.mirror_nodes)
    x = o[:, None, :] + t[..., None] * u[:, None, :]
    faces = jax.jit(lambda cw: _wall_faces(cw, scene.tank, scene.medium_ior))
    # Inner face: the plane mirror.
    d = np.hypot(b[:, None], tau)
    solid1 = 2 * np.pi * (1 - np.sqrt(np.clip(1 - (r / d) ** 2, 0, 1)))
    cos_wall = np.clip((c_img[2] - x[..., 2]) / d, 0.0, 1.0)
    r_outer, r_inner = (np.asarray(a) for a in faces(jnp.asarray(cos_wall)))
    geo1, path1, cos1 = dt * solid1 * r_inner, t + d - r, -tau / d
    # Outer face: the displaced path through the glass.
    wall = float(scene.tank.wall)
    k = float(scene.medium_ior) / float(scene.tank.glass_ior) if wall > 0 else 1.0
    z_sum = -x[..., 2] - c[2]
    horiz = c[:2] - x[..., :2]
    rho = np.linalg.norm(horiz, axis=-1)
    h_dir = horiz / np.maximum(rho, 1e-12)[..., None]
    sin_w = rho / np.hypot(rho, z_sum)
    for _ in range(8):
        cw = np.sqrt(np.maximum(1 - sin_w**2, 1e-15))
        cg = np.sqrt(np.maximum(1 - (k * sin_w) ** 2, 1e-15))
        f = z_sum * sin_w / cw + 2 * wall * k * sin_w / cg - rho
        sin_w = np.clip(sin_w - f / (z_sum / cw**3 + 2 * wall * k / cg**3), 0.0, 1 - 1e-12)
    cw = np.sqrt(1 - sin_w**2)
    cg = np.sqrt(np.maximum(1 - (k * sin_w) ** 2, 1e-15))
    path_w = z_sum / cw
    d_t = path_w + 2 * wall * k * cw**2 / cg**3
    d_s = path_w + 2 * wall * k / cg
    solid2 = np.pi * r * r / (d_t * d_s)
    r_outer, r_inner = (np.asarray(a) for a in faces(jnp.asarray(cw)))
    refl2 = (1 - r_inner) ** 2 * r_outer / np.maximum(1 - r_outer * r_inner, 1e-30)
    arrival = np.concatenate([-sin_w[..., None] * h_dir, -cw[..., None]], axis=-1)
    cos2 = -np.sum(arrival * u[:, None, :], axis=-1)
    geo2 = np.where(wall > 0, dt * solid2 * refl2, 0.0)
    return (np.concatenate([geo1, geo2], axis=1), np.concatenate([path1, t + path_w - r], axis=1),
            np.concatenate([cos1, cos2], axis=1))


def _exit_face(rays, scene: Scene) -> np.ndarray:
    """Which black wall each ray leaves by: 0/1 left/right, 2/3 bottom/top, 4 back."""
    end = rays["origin"] + rays["t_exit"][:, None] * rays["direction"]
    t = scene.tank
    dist = np.stack([np.abs(end[:, 0] + t.width / 2), np.abs(end[:, 0] - t.width / 2),
                     np.abs(end[:, 1] + t.height / 2), np.abs(end[:, 1] - t.height / 2),
                     np.abs(end[:, 2] + t.depth)], axis=-1)
    return np.argmin(dist, axis=-1)


def _edge_rays(scene, ii, jj, owner_pix, n_cover, n_glow):
    """Glow rays of pixels on the tank's silhouette: coverage × mean over valid sub-rays, as
    two (rays, pixel, weight) parts for ``_prepare``'s list.

    The fraction of the pixel that sees the water comes from n_cover² validity tests; the
    glow from the valid rays of a centred n_glow² subgrid (or, if none is valid, of the
    valid validity tests), so that a sharp edge's coverage is not quantised in ninths and
    the pixel's rays are as mirror-symmetric as the pixel (a pick from the 16² grid, at
    2.5, 7.5 and 12.5 sixteenths, was not: the DESIGN.md image lost its mirror symmetry at
    1e-4 of its peak).
    """
    rows, cols, owner = _subsample(ii, jj, n_cover)
    sub = trace_points(scene, rows, cols)
    ok = sub["valid"].reshape(len(ii), n_cover * n_cover)
    coverage = ok.mean(axis=1)
    rows_g, cols_g, owner_g = _subsample(ii, jj, n_glow)
    sub_g = trace_points(scene, rows_g, cols_g)
    ok_g = sub_g["valid"].reshape(len(ii), n_glow * n_glow)
    count_g, count = ok_g.sum(axis=1), ok.sum(axis=1)
    own = count_g > 0  # pixels whose glow comes from their own subgrid
    sel_g = (ok_g & own[:, None]).ravel()
    sel = (ok & ~own[:, None]).ravel()
    per_g = np.repeat(coverage / np.maximum(count_g, 1), n_glow * n_glow)
    per = np.repeat(coverage / np.maximum(count, 1), n_cover * n_cover)
    return [(_select(sub_g, sel_g), owner_pix[owner_g[sel_g]], (sub_g["factor"] * per_g)[sel_g]),
            (_select(sub, sel), owner_pix[owner[sel]], (sub["factor"] * per)[sel])]


def _pixel_grid(height, width):
    ii, jj = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return ii.ravel(), jj.ravel()


def _subsample(ii, jj, n):
    """Sub-pixel sample positions (rows, cols) and owning pixel for each pixel (i, j)."""
    off = (np.arange(n) + 0.5) / n
    oy, ox = np.meshgrid(off, off, indexing="ij")
    rows = (ii[:, None] + oy.ravel()[None, :]).ravel()
    cols = (jj[:, None] + ox.ravel()[None, :]).ravel()
    owner = np.repeat(np.arange(len(ii)), n * n)
    return rows, cols, owner


def _footprint(points: np.ndarray) -> np.ndarray:
    """Distance between neighbouring pixels' points (H, W, 3) → (H, W), the larger axis."""
    gy = np.gradient(points, axis=0)
    gx = np.gradient(points, axis=1)
    return np.maximum(np.linalg.norm(gy, axis=-1), np.linalg.norm(gx, axis=-1))


def _select(rays: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[mask] for k, v in rays.items()}


def _glow_parts(scene: Scene, glow, glow_index, glow_weight, st: RenderSettings):
    """Split glow rays into near (direct quadrature) and far (table) and build both."""
    r = float(scene.source.radius)

    near_mask = glow["hit"] | (glow["b"] < st.near_radius * r)
    near = _near_rays(_select(glow, near_mask), glow_index[near_mask], glow_weight[near_mask], r, st)
    far_rays = _select(glow, ~near_mask)
    b_far = far_rays["b"] if len(far_rays["b"]) else np.array([st.near_radius * r])
    axes = _table_axes(float(np.min(b_far)), float(np.max(b_far)), r, st)
    taps, tap_w = _far_taps(far_rays, axes)
    far = _FarRays(index=glow_index[~near_mask], weight=glow_weight[~near_mask],
                   t0_minus_r=far_rays["t0"] - r, taps=taps, tap_weights=tap_w)
    table = _Table(b=axes["b"], d=axes["d"], psi=axes["psi"], alpha=axes["alpha"],
                   tau_plus_d=axes["tau_plus_d"], dtau_dv=axes["dtau_dv"], dv=axes["dv"], j0=axes["j0"])
    mirror = None
    if st.wall_reflection:
        geo, path, cos_t = _mirror_nodes(glow, scene, st)
        mirror = _Mirror(index=glow_index, weight=glow_weight, geometric=geo, path=path, cos_theta=cos_t)
    return near, far, table, mirror


def _cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.int32 if np.issubdtype(np.asarray(a).dtype, np.integer) else dtype)
        if isinstance(a, np.ndarray) else a,
        tree,
    )


def prepare_points(
    scene: Scene, rows: ArrayLike, cols: ArrayLike, settings: RenderSettings | None = None, dtype=jnp.float64
) -> RenderGeometry:
    """Geometry for single rays through image points (pixel coordinates), no pixel filter.

    The result renders to an image of shape (1, n): one value per point, the ray's own
    glow and (if it hits the bulb) the bulb. For comparisons with other renderers.
    """
    st = settings or RenderSettings()
    rows = np.atleast_1d(np.asarray(rows, float)).ravel()
    cols = np.atleast_1d(np.asarray(cols, float)).ravel()
    rays = trace_points(scene, rows, cols)
    ok = rays["valid"]
    idx = np.flatnonzero(ok)
    glow = _select(rays, ok)
    near, far, table, mirror = _glow_parts(scene, glow, idx, glow["factor"], st)
    hit = ok & rays["hit"]
    n = len(rows)
    bulb = _Bulb(index=np.flatnonzero(hit), weight=rays["factor"][hit], path=rays["t_hit"][hit])
    return RenderGeometry(
        shape=(1, n), radius=jnp.asarray(float(scene.source.radius), dtype), settings=st,
        near=_cast(near, dtype), far=_cast(far, dtype), table=_cast(table, dtype),
        mirror=_cast(mirror, dtype) if mirror is not None else None, bulb=_cast(bulb, dtype),
        bulb_coverage=jnp.asarray(hit[None, :], dtype),
        bulb_path=jnp.asarray(np.where(hit, rays["t_hit"], 0.0)[None, :], dtype),
        radiance_factor=jnp.asarray(rays["factor"][None, :], dtype),
    )


def prepare_render(
    scene: Scene, settings: RenderSettings | None = None, dtype=jnp.float32
) -> RenderGeometry:
    """Precompute the static geometry of the single-scattering image of ``scene``.

    Parameters
    ----------
    scene : Scene
    settings : RenderSettings, optional
        Quadrature sizes; the defaults are the tested ones.
    dtype : float32 or float64
        Precision of the traced computation (the geometry itself is computed in float64).
    """
    return _prepare(scene, settings or RenderSettings(), dtype)


def _prepare(scene: Scene, st: RenderSettings, dtype) -> RenderGeometry:
    nx, ny = scene.camera.resolution
    r = float(scene.source.radius)
    ii, jj = _pixel_grid(ny, nx)
    centre = trace_points(scene, ii + 0.5, jj + 0.5)
    valid = centre["valid"]
    closest = centre["origin"] + centre["t0"][:, None] * centre["direction"]
    fp = _footprint(closest.reshape(ny, nx, 3)).ravel()
    rim = valid & (np.abs(centre["b"] - r) < fp)
    # The glow of a pixel is its centre ray unless that is not representative of the
    # pixel's average (the box filter of a real sensor): on the bulb's rim, where the
    # pixel straddles the tank's silhouette, and where the footprint is not small
    # against the distance from the bulb (there the glow's curvature matters).
    corner_rays = trace_points(scene, *(a.ravel().astype(float) for a in np.meshgrid(
        np.arange(ny + 1), np.arange(nx + 1), indexing="ij")))

    def at_corners(values):
        v = values.reshape(ny + 1, nx + 1)
        return np.stack([v[:-1, :-1], v[1:, :-1], v[:-1, 1:], v[1:, 1:]]).reshape(4, -1)

    corners = at_corners(corner_rays["valid"])
    faces = at_corners(np.where(corner_rays["valid"], _exit_face(corner_rays, scene), -1))
    # The silhouette of the tank, and the lines where rays change the wall they leave by
    # (a kink in the path length, so in the glow).
    edge = ((valid | corners.any(axis=0)) & ~(valid & corners.all(axis=0))) | (faces != faces[:1]).any(axis=0)
    curved = valid & (fp > st.box_filter_ratio * centre["b"])
    # Rays that leave by a side wall, floor or lid near the silhouette: their path in the
    # water, so their glow, bends steeply down to 0 over the last few pixels, and a centre
    # ray there was 1-4 % above the pixel's mean (64×64, the DESIGN.md tank). A box mean
    # differs from the centre by about a third of the corners' mean's difference.
    exits = at_corners(np.where(corner_rays["valid"], corner_rays["t_exit"], 0.0))
    bend = np.abs(exits.mean(axis=0) - centre["t_exit"])  # the corners' mean's difference from the centre
    steep = valid & (bend > 3.0 * st.exit_curvature * centre["t_exit"])
    boxed = (rim | curved | steep) & ~edge
    plain = valid & ~boxed & ~edge
    box = _box_stencil(plain & ~centre["hit"], valid & ~edge & ~rim & ~centre["hit"], (ny, nx)) \
        if st.box_curvature else None

    # Glow rays: centre rays of plain pixels, sub-rays of the others.
    pix = np.flatnonzero(plain)
    glow = _select(centre, plain)
    glow_index, glow_weight = pix, glow["factor"]
    parts = [(glow, glow_index, glow_weight)]
    # Sub-rays per axis: enough that each one's footprint is at most ``sub_ray_ratio`` of
    # the centre ray's distance from the bulb (3 × 3 everywhere left the pixels 1-2 px from
    # the bulb's centre 1.4 % below their mean on 64 × 64). Not in front of the bulb, whose
    # own light outshines that glow by orders of magnitude.
    per_axis = fp / np.maximum(centre["b"], 1e-300) / st.sub_ray_ratio
    n_sub = np.clip(np.ceil(per_axis), st.glow_subsamples, st.max_glow_subsamples).astype(int)
    n_sub = np.where(centre["hit"] & ~rim, st.glow_subsamples, n_sub)
    # Half as many per axis by the bulb, where every sub-ray is a near ray of the direct
    # quadrature (~20× a far ray's cost), at most ``max_near_subsamples``: with as many as
    # elsewhere the near rays of 512 × 512 tripled (the bulb's rim), its render took 1.7×.
    n_near = np.clip(np.ceil(0.5 * per_axis), st.glow_subsamples, st.max_near_subsamples).astype(int)
    n_sub = np.where(centre["b"] < st.near_radius * r, np.minimum(n_sub, n_near), n_sub)
    # Where the path bends, n × n sub-rays leave 1/n² of the centre ray's error, which is about
    # a third of the corners' mean's difference from it: 3 × 3 left the last pixels before the
    # side walls 0.4-0.5 % above their mean (64×64, espresso), which moved a fit's σt by +0.2 %.
    share = np.where(steep, bend / np.maximum(3.0 * centre["t_exit"], 1e-300), 0.0)  # the centre ray's error
    n_bend = np.ceil(np.sqrt(share / st.exit_tolerance)).astype(int)
    n_sub = np.where(steep, np.clip(np.maximum(n_sub, n_bend), st.glow_subsamples, st.max_glow_subsamples), n_sub)
    for n in np.unique(n_sub[boxed]):
        boxed_pix = np.flatnonzero(boxed & (n_sub == n))
        rows, cols, owner = _subsample(ii[boxed_pix], jj[boxed_pix], n)
        sub = trace_points(scene, rows, cols)
        ok = sub["valid"]
        parts.append((_select(sub, ok), boxed_pix[owner[ok]], sub["factor"][ok] / n**2))
    edge_pix = np.flatnonzero(edge)
    if len(edge_pix):
        parts.extend(_edge_rays(scene, ii[edge_pix], jj[edge_pix], edge_pix, st.bulb_subsamples, st.glow_subsamples))
    glow = {k: np.concatenate([p[0][k] for p in parts]) for k in glow}
    glow_index = np.concatenate([p[1] for p in parts])
    glow_weight = np.concatenate([p[2] for p in parts])
    rim_pix = np.flatnonzero(rim)

    near, far, table, mirror = _glow_parts(scene, glow, glow_index, glow_weight, st)

    # The bulb seen directly.
    cover = np.zeros(nx * ny)
    path_sum = np.zeros(nx * ny)
    b_idx, b_w, b_path = [], [], []
    inner = valid & centre["hit"] & ~rim  # the bulb seen whole: its centre ray stands for it
    b_idx.append(np.flatnonzero(inner))
    b_w.append(centre["factor"][inner])
    b_path.append(centre["t_hit"][inner])
    cover[inner] = 1.0
    path_sum[inner] = centre["t_hit"][inner]
    if len(rim_pix):
        n = st.bulb_subsamples
        rows, cols, owner = _subsample(ii[rim_pix], jj[rim_pix], n)
        sub = trace_points(scene, rows, cols)
        ramp = fp[rim_pix][owner] / n  # change of b across one sub-sample
        cov = np.clip(0.5 + (r - sub["b"]) / ramp, 0.0, 1.0) * sub["valid"] * (sub["t0"] > 0)
        keep = cov > 0
        path = np.where(sub["hit"], sub["t_hit"], sub["t0"])
        owner_pix = rim_pix[owner]
        b_idx.append(owner_pix[keep])
        b_w.append((cov * sub["factor"])[keep] / n**2)
        b_path.append(path[keep])
        np.add.at(cover, owner_pix, cov / n**2)
        np.add.at(path_sum, owner_pix, cov * path / n**2)
    bulb = _Bulb(index=np.concatenate(b_idx), weight=np.concatenate(b_w), path=np.concatenate(b_path))
    bulb_path = np.where(cover > 0, path_sum / np.maximum(cover, 1e-300), 0.0)

    cast = functools.partial(_cast, dtype=dtype)

    return RenderGeometry(
        shape=(ny, nx),
        radius=jnp.asarray(r, dtype),
        settings=st,
        near=cast(near),
        far=cast(far),
        table=cast(table),
        mirror=cast(mirror) if mirror is not None else None,
        bulb=cast(bulb),
        bulb_coverage=jnp.asarray(cover.reshape(ny, nx), dtype),
        bulb_path=jnp.asarray(bulb_path.reshape(ny, nx), dtype),
        radiance_factor=jnp.asarray(centre["factor"].reshape(ny, nx), dtype),
        box=box,
    )


def _box_stencil(centre_rays: np.ndarray, smooth: np.ndarray, shape: tuple[int, int]) -> _BoxStencil | None:
    """The pixels of ``centre_rays`` (H·W,) whose four neighbours all lie in ``smooth``
    (no silhouette, kink, bulb or its rim between them), with those neighbours.

    A sensor pixel is the mean of the glow f over its square; its centre ray is f at the
    centre, short of the mean by h²∇²f / 24 (h the pixel) to second order. The five-point
    Laplacian of the pixels themselves, f₊ₓ + f₋ₓ + f₊ᵧ + f₋ᵧ − 4f, is h²∇²f to that order
    (whether the neighbours are centre rays or box means: the box filter of a quadratic is
    the quadratic plus a constant), so f + (Σ neighbours − 4f) / 24 is the box mean up to
    O(h⁴). Where the footprint is below 0.1 of the distance from the bulb (the pixels left
    to their centre ray) the glow is convex, and without this term rings 8–18 px from the
    bulb's image came out 0.14–0.17 % below their box mean (64×64, espresso at its published
    dilution), which put a fit's σt 0.4 % high (2.5 times its std from the photograph)."""
    ny, nx = shape
    ok = smooth.reshape(ny, nx)
    pad = np.pad(ok, 1)
    sides = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    index = np.flatnonzero(centre_rays.reshape(ny, nx) & sides)
    if not len(index):
        return None
    neighbours = np.stack([index - nx, index + nx, index - 1, index + 1], axis=-1)
    return _BoxStencil(index=jnp.asarray(index), neighbours=jnp.asarray(neighbours))


def restrict_to_pixels(geom: RenderGeometry, keep: ArrayLike) -> RenderGeometry:
    """The same geometry with the rays of the pixels outside ``keep`` (H·W,) bool dropped.

    Images keep their shape; the dropped pixels come out 0. A render then costs in
    proportion to the pixels kept (plus the table's fixed share): for fits that need only
    a sample of the image, e.g. a first estimate."""
    keep = np.asarray(keep, bool).ravel()
    if keep.all():
        return geom  # (the gathers below cost ~1 s at 96×96 and change nothing)

    def rows(part):
        if part is None:
            return None
        sel = keep[np.asarray(part.index)]
        return jax.tree_util.tree_map(lambda a: a[sel] if isinstance(a, jax.Array) and a.ndim else a, part)

    box = geom.box
    if box is not None:  # a dropped neighbour is 0: its pixel keeps its centre ray
        sel = keep[np.asarray(box.index)] & keep[np.asarray(box.neighbours)].all(axis=-1)
        box = _BoxStencil(index=box.index[sel], neighbours=box.neighbours[sel]) if sel.any() else None
    return eqx.tree_at(lambda g: (g.near, g.far, g.mirror, g.bulb, g.box), geom,
                       (rows(geom.near), rows(geom.far), rows(geom.mirror), rows(geom.bulb), box),
                       is_leaf=lambda x: x is None)


# ---------------------------------------------------------------------------------------
# The traced render
# ---------------------------------------------------------------------------------------


def _glow_table(table: _Table, sigma_t, lobe_w, lobe_g, radius, n_cap):
    """Cumulative glow K and its v-derivative on the table grid, both (NB, NV), times b."""
    cap = cap_integral(table.d, table.psi, table.alpha, sigma_t, radius, lobe_w, lobe_g, n_cap)
    f = table.dtau_dv * jnp.exp(-sigma_t * table.tau_plus_d) * cap  # dK/dv at nodes+midpoints
    f_nodes = f[:, ::2]
    inc = table.dv / 6.0 * (f_nodes[:, :-1] + 4.0 * f[:, 1::2] + f_nodes[:, 1:])
    # Far rays take differences of this cumulative integral, which cancel: float64 here
    # (a float32 cumsum lost up to 90 % of the far glow, depending on how XLA ordered it).
    inc = inc.astype(jnp.float64)
    k = jnp.concatenate([jnp.zeros_like(inc[:, :1]), jnp.cumsum(inc, axis=1)], axis=1)
    k = k - k[:, table.j0 : table.j0 + 1]
    b = table.b[:, None].astype(jnp.float64)
    return jnp.concatenate([(b * k).ravel(), (b * f_nodes.astype(jnp.float64)).ravel()])


def glow_along_rays(geom: RenderGeometry, sigma_t, lobe_w, lobe_g):
    """Single-scattered radiance per glow ray for one channel, per unit σs·L.

    Returns (near, far, mirror): values in the water for the near rays, the far rays
    and (if enabled) the wall-reflected glow of every glow ray.
    """
    st = geom.settings
    r = geom.radius
    near = geom.near
    cap = cap_integral(near.d, near.psi, near.alpha, sigma_t, r, lobe_w, lobe_g, st.cap_nodes)
    near_val = jnp.sum(near.dt * jnp.exp(-sigma_t * (near.t + near.d - r)) * cap, axis=-1)
    table = _glow_table(geom.table, sigma_t, lobe_w, lobe_g, r, st.cap_nodes)
    far = geom.far
    far_sum = jnp.sum(far.tap_weights.astype(jnp.float64) * table[far.taps], axis=-1).astype(near_val.dtype)
    far_val = jnp.exp(-sigma_t * far.t0_minus_r) * far_sum
    mirror_val = None
    if geom.mirror is not None:
        m = geom.mirror
        p = jnp.zeros_like(m.cos_theta)
        for k in range(lobe_g.shape[-1]):
            p = p + lobe_w[k] * phase_hg(m.cos_theta, lobe_g[k])
        mirror_val = jnp.sum(m.geometric * jnp.exp(-sigma_t * m.path) * p, axis=-1)
    return near_val, far_val, mirror_val


def channel_glow(geom: RenderGeometry, sigma_t, lobe_w, lobe_g) -> Float[Array, " P"]:
    """The single-scattered glow of one channel per unit σs·L, a flat (H·W,) image.

    The glow is σs · L times this: its shape depends on σt and the phase function only,
    which the fit uses (the scattering coefficient and the source radiance enter linearly).
    """
    n_pix = geom.shape[0] * geom.shape[1]
    near_val, far_val, mirror_val = glow_along_rays(geom, sigma_t, lobe_w, lobe_g)
    index = [geom.near.index, geom.far.index]
    values = [geom.near.weight * near_val, geom.far.weight * far_val]
    if mirror_val is not None:
        index.append(geom.mirror.index)
        values.append(geom.mirror.weight * mirror_val)
    # One scatter-add of all samples: chained scatters into one buffer came out wrong
    # under jit(vmap(...)) on XLA:CPU (jax 0.4–0.7), by up to 60 % in pixels with many samples.
    image = jax.ops.segment_sum(jnp.concatenate(values), jnp.concatenate(index), num_segments=n_pix)
    if geom.box is not None:  # the box filter's curvature term of the centre-ray pixels (_box_stencil)
        # (a scatter into a buffer of its own: see above)
        term = (jnp.sum(image[geom.box.neighbours], axis=-1) - 4.0 * image[geom.box.index]) / 24.0
        image = image + jax.ops.segment_sum(term, geom.box.index, num_segments=n_pix)
    return image


def _channel_images(geom: RenderGeometry, sigma_a, sigma_s, lobe_w, lobe_g, radiance):
    """(glow, bulb) flat images of one channel."""
    n_pix = geom.shape[0] * geom.shape[1]
    sigma_t = sigma_a + sigma_s
    glow = sigma_s * radiance * channel_glow(geom, sigma_t, lobe_w, lobe_g)
    bulb = jnp.zeros(n_pix, glow.dtype)
    bulb = bulb.at[geom.bulb.index].add(geom.bulb.weight * jnp.exp(-sigma_t * geom.bulb.path))
    return glow, radiance * bulb


def render_components(
    geom: RenderGeometry, medium: Medium, source_radiance: ArrayLike = 1.0
) -> tuple[Float[Array, "H W C"], Float[Array, "H W C"]]:
    """The single-scattered glow and the directly seen bulb, separately, in air.

    Parameters
    ----------
    geom : RenderGeometry
        From :func:`prepare_render`.
    medium : Medium
        σa, σs (1/mm) and HG lobes per channel.
    source_radiance : scalar or (C,)
        Radiance of the bulb's surface inside the water (camera units).

    Returns
    -------
    glow, bulb : (H, W, C) arrays, radiance at the camera.
    """
    # The radiance as an array: a Python number would be a static argument of the jitted
    # render, compiled anew for every value.
    return _render_components(geom, medium, jnp.asarray(source_radiance, geom.radiance_factor.dtype))


@eqx.filter_jit
def _render_components(geom: RenderGeometry, medium: Medium, source_radiance: Array):
    dtype = geom.radiance_factor.dtype
    c = medium.sigma_s.shape[0]
    radiance = jnp.broadcast_to(jnp.asarray(source_radiance, dtype), (c,))
    # Channels one after another (lax.map), not batched by vmap: XLA:CPU mis-evaluated the
    # batched glow when the channels' phase functions differed (jax 0.10: up to 60 % in
    # far pixels for g = 0.5 beside g = 0.92; tests/test_render.py checks it).
    glow, bulb = jax.lax.map(
        lambda a: _channel_images(geom, *a),
        (
            medium.sigma_a.astype(dtype),
            medium.sigma_s.astype(dtype),
            medium.lobe_weights.astype(dtype),
            medium.lobe_g.astype(dtype),
            radiance,
        ),
    )
    h, w = geom.shape
    return glow.T.reshape(h, w, c), bulb.T.reshape(h, w, c)


def render(geom: RenderGeometry, medium: Medium, source_radiance: ArrayLike = 1.0) -> Float[Array, "H W C"]:
    """The model's noiseless photograph: single-scattered glow plus the bulb, (H, W, C)."""
    glow, bulb = render_components(geom, medium, source_radiance)
    return glow + bulb
