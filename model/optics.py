"""Geometric optics of the tank: camera rays, the front wall, the black walls, the bulb.

- Pinhole camera (DESIGN.md): forward f = normalize(look_at − position),
  right = normalize(f × up), image up = right × f; pixel (i, j) has its centre at
  pixel coordinates (j + 0.5, i + 0.5); row 0 is the top of the picture.
- Refraction at the planar faces z = wall (air → glass) and z = 0 (glass → water) by
  Snell's law, n₁ sin θ₁ = n₂ sin θ₂: the tangential part of the unit direction scales by
  n₁/n₂. Parallel faces make the final direction independent of the glass; the glass
  only shifts the ray.
- Unpolarised Fresnel reflectance R = (r_s² + r_p²)/2 at each interface (Born & Wolf,
  *Principles of Optics*, §1.5), T = 1 − R, and R = 1 beyond the critical angle. The
  glass slab's incoherent inter-reflections give T_wall = T₁T₂/(1 − R₁R₂) and, seen
  from the water, R_wall = R₂ + T₂²R₁/(1 − R₁R₂) (1: air/glass face, 2: glass/water
  face). An AR-coated wall has no Fresnel loss (total internal reflection remains).
- Radiance over n² is invariant across an interface (the n² law), so radiance L in
  water reaches the camera as L · T_wall / n_water² (with n_air = 1).

All functions are plain jax.numpy and work in float32 or float64 and under jit.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .scene import Camera, Tank

__all__ = [
    "camera_basis",
    "pixel_directions",
    "refract_planar",
    "fresnel_reflectance",
    "front_wall_transmittance",
    "front_wall_reflectance",
    "WaterRays",
    "enter_water",
    "exit_distance",
    "intersect_sphere",
]


def _normalize(v):
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def camera_basis(camera: Camera) -> tuple[Array, Array, Array]:
    """(forward, right, image up) unit vectors of the camera, tank frame."""
    f = _normalize(jnp.asarray(camera.look_at, float) - jnp.asarray(camera.position, float))
    right = _normalize(jnp.cross(f, jnp.asarray(camera.up, float)))
    up = jnp.cross(right, f)
    return f, right, up


def pixel_directions(
    camera: Camera, rows: ArrayLike, cols: ArrayLike
) -> Float[Array, "... 3"]:
    """Unit ray directions (tank frame) through points of the image.

    Parameters
    ----------
    camera : Camera
    rows, cols : array_like
        Positions in pixel coordinates (row 0.5, col 0.5 is the centre of the top-left
        pixel); broadcast against each other.
    """
    f, right, up = camera_basis(camera)
    nx, ny = camera.resolution
    pitch = camera.sensor_width / nx
    x_s = (jnp.asarray(cols, float) - 0.5 * nx) * pitch
    y_s = (0.5 * ny - jnp.asarray(rows, float)) * pitch
    d = camera.focal_length * f + x_s[..., None] * right + y_s[..., None] * up
    return _normalize(d)


def refract_planar(
    direction: ArrayLike, n1: ArrayLike, n2: ArrayLike
) -> tuple[Float[Array, "... 3"], Float[Array, "..."], Float[Array, "..."]]:
    """Refract unit directions crossing a plane of constant z from index n1 into n2.

    Returns the refracted direction (same sign of z as the incident one), cos θ_i and
    cos θ_t (both ≥ 0). Where total internal reflection occurs, cos θ_t is NaN.
    """
    d = jnp.asarray(direction)
    eta = jnp.asarray(n1) / jnp.asarray(n2)
    cos_i = jnp.abs(d[..., 2])
    sin_t2 = eta**2 * (1.0 - cos_i**2)
    cos_t = jnp.sqrt(jnp.where(sin_t2 <= 1.0, 1.0 - sin_t2, jnp.nan))
    tangential = eta[..., None] * d[..., :2] if jnp.ndim(eta) else eta * d[..., :2]
    out = jnp.concatenate([tangential, (jnp.sign(d[..., 2]) * cos_t)[..., None]], axis=-1)
    return out, cos_i, cos_t


def fresnel_reflectance(cos_i: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> Float[Array, "..."]:
    """Unpolarised Fresnel reflectance for light going from index n1 into n2.

    ``cos_i`` is the cosine of the angle of incidence (0…1). Returns 1 beyond the
    critical angle.
    """
    cos_i = jnp.clip(jnp.asarray(cos_i), 0.0, 1.0)
    n1 = jnp.asarray(n1, cos_i.dtype)
    n2 = jnp.asarray(n2, cos_i.dtype)
    sin_t2 = (n1 / n2) ** 2 * (1.0 - cos_i**2)
    tir = sin_t2 >= 1.0
    cos_t = jnp.sqrt(jnp.clip(1.0 - sin_t2, 0.0, 1.0))
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n2 * cos_i - n1 * cos_t) / (n2 * cos_i + n1 * cos_t)
    return jnp.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


def _wall_faces(cos_water: Array, tank: Tank, n_water: float) -> tuple[Array, Array]:
    """Reflectances of the two faces for a ray at cos θ_water in the water.

    Returns (R_outer, R_inner): the air/glass face and the glass/water face (or, for
    wall = 0, R_outer = 0 and R_inner the air/water interface).
    """
    cos_water = jnp.clip(cos_water, 0.0, 1.0)
    sin_w2 = 1.0 - cos_water**2
    # Branch-free in the wall thickness so that a Tank can be traced: with wall = 0 the
    # "glass" is the air itself and the inner face is the air/water interface.
    has_glass = tank.wall > 0
    n_g = jnp.where(has_glass, tank.glass_ior, 1.0)
    cos_g = jnp.sqrt(jnp.clip(1.0 - (n_water / n_g) ** 2 * sin_w2, 0.0, 1.0))
    r_inner = fresnel_reflectance(cos_water, n_water, n_g)
    r_outer = jnp.where(has_glass, fresnel_reflectance(cos_g, n_g, 1.0), 0.0)
    if tank.ar_coated:
        # No Fresnel loss; total internal reflection (R = 1) is not a loss a coating removes.
        r_inner = jnp.where(r_inner >= 1.0, 1.0, 0.0)
        r_outer = jnp.where(r_outer >= 1.0, 1.0, 0.0)
    return r_outer, r_inner


def front_wall_transmittance(cos_water: ArrayLike, tank: Tank, n_water: float) -> Float[Array, "..."]:
    """Transmittance of the front wall for a ray making angle θ with its normal in the water.

    Reciprocal: the same for air → water and water → air. Includes the incoherent
    inter-reflections inside the glass.
    """
    r_outer, r_inner = _wall_faces(jnp.asarray(cos_water), tank, n_water)
    return (1.0 - r_outer) * (1.0 - r_inner) / (1.0 - r_outer * r_inner)


def front_wall_reflectance(cos_water: ArrayLike, tank: Tank, n_water: float) -> Float[Array, "..."]:
    """Reflectance of the front wall seen from the water, inter-reflections included.

    Equal to 1 − T_wall below the critical angle and 1 beyond it (no absorption in the glass).
    """
    r_outer, r_inner = _wall_faces(jnp.asarray(cos_water), tank, n_water)
    t_inner = 1.0 - r_inner
    return r_inner + t_inner * t_inner * r_outer / jnp.maximum(1.0 - r_outer * r_inner, 1e-30)


class WaterRays:
    """Camera rays after the front wall: origin on z = 0, unit direction in the water.

    Attributes
    ----------
    origin, direction : (..., 3) arrays, tank frame (mm)
    radiance_factor : (...,) T_wall / n_water², what radiance in the water is worth at the camera
    valid : (...,) bool, the ray reaches the water through the front wall
    """

    def __init__(self, origin, direction, radiance_factor, valid):
        self.origin = origin
        self.direction = direction
        self.radiance_factor = radiance_factor
        self.valid = valid


def enter_water(
    position: ArrayLike, direction: ArrayLike, tank: Tank, n_water: float
) -> WaterRays:
    """Trace rays from a camera in air through the front wall into the water.

    Rays that miss the wall (|x| > width/2 or |y| > height/2 on either face, or that
    travel away from the tank) are marked invalid; their other outputs are finite.
    """
    p = jnp.asarray(position, float)
    d = jnp.asarray(direction, float)
    half = jnp.asarray([tank.width / 2, tank.height / 2], d.dtype)
    toward = d[..., 2] < 0
    dz = jnp.where(toward, d[..., 2], -1.0)
    # Outer face (z = wall) in air.
    s1 = (tank.wall - p[..., 2]) / dz
    hit1 = p + s1[..., None] * d
    ok = toward & (s1 > 0) & jnp.all(jnp.abs(hit1[..., :2]) <= half, axis=-1)
    d_glass, _, _ = refract_planar(d, 1.0, jnp.where(tank.wall > 0, tank.glass_ior, 1.0))
    s2 = tank.wall / -d_glass[..., 2]
    hit0 = hit1 + s2[..., None] * d_glass
    ok = ok & jnp.all(jnp.abs(hit0[..., :2]) <= half, axis=-1)
    d_water, _, cos_w = refract_planar(d, 1.0, n_water)
    factor = front_wall_transmittance(cos_w, tank, n_water) / n_water**2
    origin = hit0.at[..., 2].set(0.0)
    return WaterRays(origin=origin, direction=d_water, radiance_factor=jnp.where(ok, factor, 0.0), valid=ok)


def exit_distance(origin: ArrayLike, direction: ArrayLike, tank: Tank) -> Float[Array, "..."]:
    """Distance along each ray from a point in the water to the black walls.

    The ray leaves through the side walls, the floor/lid or the back wall, whichever is
    nearest; the front wall (z = 0) is not an exit for rays travelling into the tank.
    """
    o = jnp.asarray(origin)
    d = jnp.asarray(direction)
    half = jnp.asarray([tank.width / 2, tank.height / 2], d.dtype)
    big = jnp.asarray(1e30, d.dtype)
    # Lateral walls: distance to the plane the ray is heading for.
    dxy = d[..., :2]
    target = jnp.where(dxy > 0, half, -half)
    safe = jnp.where(dxy == 0, 1.0, dxy)
    t_xy = jnp.where(dxy == 0, big, (target - o[..., :2]) / safe)
    dz = d[..., 2]
    t_z = jnp.where(dz < 0, (-tank.depth - o[..., 2]) / jnp.where(dz < 0, dz, -1.0), big)
    t = jnp.minimum(jnp.min(t_xy, axis=-1), t_z)
    return jnp.maximum(t, 0.0)


def intersect_sphere(
    origin: ArrayLike, direction: ArrayLike, center: ArrayLike, radius: float
) -> tuple[Float[Array, "..."], Float[Array, "..."], Float[Array, "..."], Array]:
    """Closest approach and first hit of rays with a sphere.

    Returns
    -------
    t0 : distance along the ray to the point of closest approach to the centre
    b : the closest-approach distance (impact parameter)
    t_hit : distance to the first intersection (inf where the ray misses)
    hit : bool, the ray hits the sphere ahead of its origin
    """
    o = jnp.asarray(origin)
    d = jnp.asarray(direction)
    oc = o - jnp.asarray(center, o.dtype)
    t0 = -jnp.sum(oc * d, axis=-1)
    b2 = jnp.maximum(jnp.sum(oc * oc, axis=-1) - t0 * t0, 0.0)
    b = jnp.sqrt(b2)
    half_chord2 = radius * radius - b2
    hit = (half_chord2 > 0) & (t0 > 0)
    t_hit = jnp.where(hit, t0 - jnp.sqrt(jnp.maximum(half_chord2, 0.0)), jnp.inf)
    return t0, b, t_hit, hit


def as_numpy(x) -> np.ndarray:
    """Convert a JAX result to a NumPy array (for the static geometry precomputation)."""
    return np.asarray(x)
