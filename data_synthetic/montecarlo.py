"""Monte Carlo renderer of the lit tank with all orders of scattering.

Independent of ``model.render``'s quadrature: it estimates the radiance transport
equation by path tracing (Veach 1997, ch. 3 and 9; Pharr, Jakob & Humphreys, *PBRT*,
4th ed., ch. 14). Paths start at the camera (adjoint tracing) and

- enter the water through the glass slab with the slab's Fresnel transmittance and the
  n² law (the camera ray's weight, as in the model);
- fly freely with density σt e^{−σt s}; on segments that end at the bulb or a black wall
  a collision is *forced* inside the segment (weight 1 − e^{−σt T}) and the light that
  would have passed unscattered is added deterministically (e^{−σt T}), which keeps
  dilute media from wasting most paths;
- scatter with probability σs/σt (the albedo weights the path); the new direction is
  sampled from the HG mixture (inverse CDF of each lobe) or, for a share ``guide`` of the
  events, toward the bulb with a density ∝ 1/ψ in its angle ψ from the bulb (one-sample
  MIS over the two: the path is weighted by p / pdf of the mixture), which makes the
  near misses of the bulb that carry the far excess of multiple scattering less rare
  (``_direction_pdf``; per-path relative std of the excess 18 → 14 six pixels from the
  bulb's image at 32×32 on lowfat milk, unchanged next to it);
- at every scattering vertex collect the bulb by next-event estimation: a direction
  uniformly within the cone the sphere subtends, attenuated by e^{−σt ℓ} to its surface;
  directions sampled from the phase function that hit the bulb are counted too, and on
  every segment a second, equi-angular vertex (Kulla & Fajardo 2012) collects the bulb
  where its light peaks, all weighted by the balance heuristic of multiple importance
  sampling (Veach & Guibas 1995); the bulb's images in the front wall's two faces are
  sampled the same way (exact plane mirror; the glass path found by Newton's method);
- at the front wall, from inside, reflect with the incoherent slab's Fresnel
  reflectance (total internal reflection at the glass/air face included; a second-face
  reflection comes back shifted by 2·wall·tan θ_glass per pass) or leave the tank; the
  bulb reached after such a mirror bounce is counted in full (no NEE could sample it);
- end at the black walls, at the (black) bulb, or by Russian roulette from the second
  scattering on (survival q = min(1, β/β₀), weight 1/q: unbiased).

Every path carries one channel. (All channels on one path — each distance and direction
drawn for a channel picked at random and weighted by the channels' mean density, the
balance heuristic of Wilkie et al. 2014's hero wavelength sampling — was tried at stop 42
and dropped: on lowfat milk, 256 paths per pixel, a run at 64×64 took 0.83-0.93 of the
time (0.76-0.85 with the derivative tallies), but the median pixel's variance rose
1.04-1.28× at 32×32, the most in R, whose g of 0.93 lies farthest from the mean of the
three: no gain in variance per second. The geometry a path shares is not where the time
goes.)

``max_order = k`` keeps only paths with at most k scattering events (mirror bounces do
not count); with all orders, the part of every path's contribution due to exactly one
scattering event is tallied on the side, so one run gives the single-scattering image and
the full one from the same paths.

The implementation keeps a fixed pool of path slots and starts a new path in a slot as
soon as its path ends, so every iteration of the jitted loop works on live paths. The
estimate for a pixel is the mean of its paths' totals and its variance the sample
variance of those totals over the number of paths. Random numbers are a counter-based
hash of (seed, path, event, dimension) (``uniforms``): the same seed, scene and
settings give the same image bit for bit; another number of slots changes it only by
the rounding of differently vectorised float32 code.

Every quantity of a path is a separate (slots,) array: positions and directions are
``Vec``s of three arrays, the HG lobes and the random numbers tuples of arrays, the
derivative tallies five arrays. (slots, 3) or (slots, k) arrays made XLA's CPU loops run
along their short last axis, and a stack of the tallies inside the step drew the whole
step into one fused loop run element by element. The structure of arrays (stop 44) renders
lowfat milk at 64×64, 128 paths per pixel, in 2.1-3.3 s against 4.1-5.4 s (3.1-4.6 against
4.2-7.4 s with the tallies; runs alternating), the isotropic medium of bench_montecarlo
1.8-2.8× faster, to the same image within float32 rounding (2e-5 of its largest pixel).
The values that many parts of the step read (the random numbers, the segment's end, the
vertex, the sampled directions) are computed once and kept (``_stored``, stop 49): XLA's
CPU fusion had computed them again in every loop that read them, 3.6 times the step's own
operations. A 256-path batch at 64×64 now takes 0.49-0.53× the CPU time (regular milk,
with and without the tallies; espresso 0.51×), the image the same within 3e-9 of its
largest pixel.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from model._fastmath import atan_fast, cos_bounded, sin_bounded
from model.medium import Medium
from model.optics import enter_water, fresnel_reflectance, pixel_directions
from model.scene import Scene

__all__ = ["MCSettings", "MCResult", "Vec", "render_mc", "render_glow_orders", "fluence_mc", "sample_hg", "sample_cone",
           "uniforms"]


# ------------------------------------------------------------------------------ random numbers


def _lowbias32(x):
    """A 32-bit integer hash with low bias (C. Wellons, "Prospecting for hash functions", 2018)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _uniform_columns(seed: int | Array, path, event, n: int, dtype=jnp.float32) -> tuple[Array, ...]:
    """``uniforms`` as n separate arrays of the shape of ``path`` (the renderer's form)."""
    # uint32 arithmetic wraps modulo 2³²: the same key as (seed·0x9E3779B1) & 0xFFFFFFFF on the host
    seed = jnp.asarray(seed % 2**32 if isinstance(seed, int) else seed).astype(jnp.uint32)
    key = _lowbias32(jnp.asarray(path).astype(jnp.uint32) ^ (seed * jnp.uint32(0x9E3779B1)))
    key = _lowbias32(key + jnp.asarray(event).astype(jnp.uint32) * jnp.uint32(0x9E3779B9))
    scale = jnp.asarray(2.0**-24, dtype)
    return tuple((_lowbias32(key ^ jnp.uint32((k * 0x85EBCA6B + 0x27D4EB2F) % 2**32)) >> 8).astype(dtype) * scale
                 for k in range(n))


def uniforms(seed: int | Array, path, event, n: int, dtype=jnp.float32):
    """n uniforms in [0, 1) for each (path, event): a counter-based generator, shape
    ``path.shape + (n,)``.

    Every number is a hash of (seed, global path index, event number, dimension), so a
    path's random numbers do not depend on how paths are scheduled, and the image for a
    seed is reproducible bit for bit on the same machine. (JAX's threefry costs 22 ns per
    number on this CPU, this 2 ns.)
    """
    return jnp.stack(_uniform_columns(seed, path, event, n, dtype), axis=-1)


# ------------------------------------------------------------------------------ vectors


class Vec(NamedTuple):
    """A 3-vector per path slot as three arrays x, y, z (a structure of arrays), in mm or
    as a unit direction, in DESIGN.md's tank frame.

    Why not (slots, 3) arrays: XLA's CPU loops run along the last axis, which for those
    is the three components; with each component a contiguous (slots,) array every
    operation runs on full vector lanes (sampling the bulb's cone 200 times for 16384
    slots: 0.069 s against 0.139 s). Multiply by a JAX array as ``v * s``: ``s * v`` is a
    TypeError (JAX refuses tuples as operands).
    """

    x: Array
    y: Array
    z: Array

    @classmethod
    def of(cls, a) -> "Vec":
        """From a (..., 3) array."""
        a = jnp.asarray(a)
        return cls(a[..., 0], a[..., 1], a[..., 2])

    def array(self) -> Array:
        """As a (..., 3) array."""
        return jnp.stack(self, axis=-1)

    def astype(self, dtype) -> "Vec":
        return Vec(*(jnp.asarray(c).astype(dtype) for c in self))

    def __add__(self, o):
        return Vec(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o):
        return Vec(self.x - o.x, self.y - o.y, self.z - o.z)

    def __mul__(self, s):
        return Vec(self.x * s, self.y * s, self.z * s)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return Vec(self.x / s, self.y / s, self.z / s)

    def dot(self, o) -> Array:
        return self.x * o.x + self.y * o.y + self.z * o.z

    def cross(self, o) -> "Vec":
        return Vec(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z, self.x * o.y - self.y * o.x)

    def mirrored(self) -> "Vec":
        """The mirror image in the plane z = 0 (the front wall's inner face)."""
        return Vec(self.x, self.y, -self.z)


def _where(mask, a, b):
    """``jnp.where`` over arrays or ``Vec``s alike."""
    return jax.tree_util.tree_map(lambda u, v: jnp.where(mask, u, v), a, b)


def _stored(keep, values):
    """``values`` (arrays, ``Vec``s, tuples of them) computed once and kept in memory.

    XLA's CPU fusion copies a cheap elementwise producer into every fused loop that
    consumes it, so a value read in many places is computed again in each: the random
    numbers' hashes in 51 loops of the path step, the cone samples' sines and cosines in
    30, 9400 operations per slot and step where the step has 2600. ``jax.lax.optimization_barrier``
    does not stop that on the CPU (it is removed before fusion); the result of a
    conditional is always materialised. ``keep`` is a traced scalar that is always True
    (the branch taken), so the values are those computed, not an approximation. At the
    stores in ``_step`` and ``_start_paths``: 4500 operations per slot and step, and a
    256-path batch of regular milk at 64×64 takes 0.53× the CPU time (1.7–2.2 s against
    3.2–4.0 s, five runs alternating), the image equal within 2e-9 of its largest pixel."""
    return jax.lax.cond(keep, lambda v: v, lambda v: jax.tree_util.tree_map(jnp.zeros_like, v), values)


# ------------------------------------------------------------------------------ sampling


def sample_hg(u: Array, g: Array) -> Array:
    """cos θ distributed as the HG phase function (inverse CDF), u uniform in [0, 1)."""
    small = jnp.abs(g) < 1e-3
    gs = jnp.where(small, 0.5, g)
    s = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * u)
    mu = (1.0 + gs * gs - s * s) / (2.0 * gs)
    return jnp.clip(jnp.where(small, 1.0 - 2.0 * u, mu), -1.0, 1.0)


def _onb(n: Vec) -> tuple[Vec, Vec]:
    """Two unit vectors completing n to an orthonormal basis (Duff et al. 2017, branchless)."""
    sign = jnp.where(n.z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    return Vec(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x), Vec(b, sign + n.y * n.y * a, -n.y)


def _around(axis: Vec, cos_t: Array, u_phi: Array) -> Vec:
    """The unit vector at angle acos(cos_t) from ``axis``, azimuth 2π u_phi."""
    phi = 2.0 * jnp.pi * u_phi - jnp.pi  # in [−π, π) for the bounded polynomials
    sin_t = jnp.sqrt(jnp.maximum(1.0 - cos_t * cos_t, 0.0))
    b1, b2 = _onb(axis)
    return b1 * (sin_t * cos_bounded(phi)) + b2 * (sin_t * sin_bounded(phi)) + axis * cos_t


def sample_cone(u1: Array, u2: Array, axis, one_minus_cos_max: Array):
    """Direction uniform within a cone; returns (direction, cos of its angle to the axis).

    ``axis`` a ``Vec`` or a (..., 3) array of unit vectors; the direction is of the same kind."""
    cos_t = 1.0 - u1 * one_minus_cos_max
    if isinstance(axis, Vec):
        return _around(axis, cos_t, u2), cos_t
    return _around(Vec.of(axis), cos_t, u2).array(), cos_t


def _hg(mu, g):
    d = 1.0 + g * g - 2.0 * g * mu
    return (1.0 - g * g) / (4.0 * jnp.pi * d * jnp.sqrt(d))


# ------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class MCSettings:
    """Monte Carlo settings.

    spp : paths per pixel and channel
    max_order : keep paths with at most this many scattering events (None: all orders)
    seed : random seed
    slots : number of path slots processed together (memory ∝ slots)
    iterations_per_call : loop iterations per jitted call (the progress bar's granularity)
    roulette_floor : smallest survival probability of Russian roulette
    tallies : also tally the derivatives of every contribution (``_TALLIES``; 0.9-1.2× the CPU time
        since stop 49, lowfat milk at 64×64, four runs alternating beside another job; 1.3-1.45× at
        stop 44, whose structure of arrays made the rest faster; 1.1-1.2× at stop 43, 1.5-1.9× before)
    guide : share of the new directions drawn toward the bulb instead of from the phase
        function (``_direction_pdf``; 0: phase sampling alone)
    """

    spp: int = 64
    max_order: int | None = None
    seed: int = 0
    slots: int = 1 << 14
    iterations_per_call: int = 64
    roulette_floor: float = 0.05
    progress: bool = True
    tallies: bool = False
    guide: float = 0.25


class MCResult(eqx.Module):
    """Per-pixel estimates (H, W, C) and their Monte Carlo variances."""

    image: np.ndarray  # all orders kept (or up to max_order)
    variance: np.ndarray
    single: np.ndarray  # the part of ``image`` due to paths with exactly one scattering event
    single_variance: np.ndarray
    direct: np.ndarray  # the bulb seen without scattering
    glow_variance: np.ndarray  # variance of image − direct
    tallies: np.ndarray | None  # (H, W, C, 5) the derivative tallies (``_TALLIES``), with MCSettings.tallies
    paths: int = eqx.field(static=True)
    seconds: float = eqx.field(static=True)
    spp: int = eqx.field(static=True, default=0)  # paths per pixel and channel

    @property
    def glow(self) -> np.ndarray:
        return self.image - self.direct

    @property
    def multiple_scattering_fraction(self) -> np.ndarray:
        """(C,) share that orders above one add to the single-scattered glow, summed over
        the image: glow / single − 1 (NaN where nothing scattered)."""
        glow = np.asarray(self.glow).sum(axis=(0, 1))
        single = np.asarray(self.single).sum(axis=(0, 1))
        return np.where(single > 0, glow / np.where(single > 0, single, 1.0) - 1.0, np.nan)


# ------------------------------------------------------------------------------ geometry


class _Geometry(eqx.Module):
    """The tank's numbers as arrays (traced: every setup shares the compiled loop), its
    discrete features static."""

    half: Array  # (2,) half width and height
    depth: Array
    wall: Array
    n_water: Array
    n_glass: Array
    center: Array  # (3,)
    radius: Array
    has_wall: bool = eqx.field(static=True)
    ar_coated: bool = eqx.field(static=True)

    @property
    def bulb(self) -> Vec:
        """The bulb's centre."""
        return Vec.of(self.center)

    def on_wall(self, x, y):
        """Whether (x, y) lies within the front wall."""
        return (jnp.abs(x) <= self.half[0]) & (jnp.abs(y) <= self.half[1])


def _geometry(scene: Scene) -> _Geometry:
    t = scene.tank
    return _Geometry(half=jnp.array([t.width / 2, t.height / 2]), depth=jnp.asarray(float(t.depth)),
                     wall=jnp.asarray(float(t.wall)), n_water=jnp.asarray(float(scene.medium_ior)),
                     n_glass=jnp.asarray(float(t.glass_ior) if t.wall > 0 else 1.0),
                     center=jnp.asarray(scene.source.position, float), radius=jnp.asarray(float(scene.source.radius)),
                     has_wall=bool(t.wall > 0), ar_coated=bool(t.ar_coated))


def _box_exit(p: Vec, w: Vec, geo: _Geometry):
    """Distance to the black walls (sides, floor, lid, back); the front wall is handled apart."""
    big = 1e30

    def across(pc, wc, half):  # to the wall at ±half ahead along one axis
        return jnp.where(wc == 0, big, (jnp.where(wc > 0, half, -half) - pc) / jnp.where(wc == 0, 1.0, wc))

    t_back = jnp.where(w.z < 0, (-geo.depth - p.z) / jnp.where(w.z < 0, w.z, -1.0), big)
    t_xy = jnp.minimum(across(p.x, w.x, geo.half[0]), across(p.y, w.y, geo.half[1]))
    return jnp.maximum(jnp.minimum(t_xy, t_back), 0.0)


def _sphere_hit(p: Vec, w: Vec, geo: _Geometry):
    oc = p - geo.bulb
    t0 = -oc.dot(w)
    b2 = oc.dot(oc) - t0 * t0
    h2 = geo.radius**2 - b2
    hit = (h2 > 0) & (t0 > 0)
    return jnp.where(hit, t0 - jnp.sqrt(jnp.maximum(h2, 0.0)), 1e30)


def _wall_reflection(cos_w, geo: _Geometry):
    """Reflectance of the inner face, of the outer face (for the slab) and cos θ in the glass."""
    sin_w2 = 1.0 - cos_w * cos_w
    cos_g = jnp.sqrt(jnp.clip(1.0 - (geo.n_water / geo.n_glass) ** 2 * sin_w2, 0.0, 1.0))
    r_b = fresnel_reflectance(cos_w, geo.n_water, geo.n_glass)
    r_a = fresnel_reflectance(cos_g, geo.n_glass, 1.0) if geo.has_wall else jnp.zeros_like(cos_w)
    if geo.ar_coated:
        r_b = jnp.where(r_b >= 1.0, 1.0, 0.0)
        r_a = jnp.where(r_a >= 1.0, 1.0, 0.0)
    return r_b, r_a, cos_g


# ------------------------------------------------------------------------------ ray sources


class CameraRays(eqx.Module):
    """Camera paths: pixel (flat index into the valid-pixel list), start points spread over the
    pixel by a randomly rotated low-discrepancy sequence (``_stratified_start``).

    ``scene`` is ``model.render``'s traceable form of the setup (numbers as arrays, a one-pixel
    camera of the same pitch), ``offset`` what shifts pixel coordinates to it: one compiled
    loop for every setup and image size."""

    scene: Scene
    pixels: Array  # (N,) flat pixel indices (row-major) that see the tank
    width: Array  # pixels per image row
    offset: Array  # (2,) added to (row, col)
    stratified: bool = eqx.field(static=True, default=True)  # low-discrepancy points in each pixel

    def __call__(self, pixel_slot, u1, u2):
        pix = self.pixels[pixel_slot]
        row = (pix // self.width).astype(float) + u1 + self.offset[0]
        col = (pix % self.width).astype(float) + u2 + self.offset[1]
        d = pixel_directions(self.scene.camera, row, col)
        wr = enter_water(self.scene.camera.position, d, self.scene.tank, self.scene.medium_ior)
        return Vec.of(wr.origin), Vec.of(wr.direction), wr.radiance_factor, pix


class ProbeRays(eqx.Module):
    """Rays from fixed points in the water in uniformly random directions (weight 4π: fluence)."""

    points: Array  # (N, 3)
    stratified: bool = eqx.field(static=True, default=False)  # iid directions

    def __call__(self, slot, u1, u2):
        cos_t = 1.0 - 2.0 * u1
        zero = jnp.zeros_like(cos_t)
        direction = _around(Vec(zero, zero, zero + 1.0), cos_t, u2)
        return Vec.of(self.points[slot]), direction, jnp.full(slot.shape, 4.0 * jnp.pi), slot


# ------------------------------------------------------------------------------ the loop


class _State(eqx.Module):
    pos: Vec
    dir: Vec
    beta: Array
    beta0: Array
    order: Array  # scattering events so far
    mirror: Array  # 0: none; 1, 2: a mirror bounce at the inner / outer face (one pass); 3: other
    mirror_prob: Array  # probability with which that bounce was chosen
    pdf_phase: Array  # phase pdf of the last sampled direction, and the pdfs of the
    pdf_direct: Array  # three light-sampling cones for that same direction (MIS)
    pdf_mirror1: Array
    pdf_mirror2: Array
    total: Array  # this path's contribution so far
    single: Array  # ... from exactly one scattering event
    direct: Array  # ... from no scattering event
    length: Array  # water path length of the path so far, mm (the derivative tallies)
    score_g: Array  # Σ ∂ log p(μ_i) / ∂g over its sampled directions so far
    tally: tuple  # five (slots,) arrays: the derivative tallies of this path's contribution (``_TALLIES``)
    channel: Array
    pixel: Array
    alive: Array
    path_id: Array  # global index of the path in the slot (its random stream)
    event: Array  # events so far on this path
    next_path: Array  # scalar: index of the next path to start
    seed: Array  # uint32 scalar, traced: a new seed reuses the compiled loop
    # accumulators per (pixel, channel): sums of totals and their squares
    acc: Array  # (n_pixels, C, 6 [+ 5]): total, total², single, single², direct, (total − direct)² [, tallies]


class _Params(eqx.Module):
    sigma_t: Array  # (C,)
    albedo: Array
    lobe_w: Array  # (C, K)
    lobe_g: Array
    radiance: Array  # (C,)


_RESET = ("pos", "dir", "beta", "beta0", "order", "mirror", "mirror_prob", "pdf_phase", "pdf_direct", "pdf_mirror1",
          "pdf_mirror2", "total", "single", "direct", "length", "score_g", "tally", "channel", "pixel", "alive",
          "path_id", "event")

# The derivative tallies, per path: its contribution c times the score ∂ log f / ∂θ of its
# measurement contribution f ∝ Π σs p(μ_i; g) · e^{−σt L}, split by order — Σ c·k, Σ c·L,
# Σ c·G over contributions with two or more scattering events (k of them, water path L,
# G = Σ ∂ log p(μ_i)/∂g), and Σ c·L, Σ c·G over those with exactly one.
_TALLIES = ("multiple_k", "multiple_length", "multiple_g", "single_length", "single_g")


# Roberts' R2 sequence (the plastic number ρ, ρ³ = ρ + 1): a 2D low-discrepancy sequence
# that needs no sample count in advance; its steps 1/ρ and 1/ρ² as 32-bit fixed point, so
# that k·α mod 1 is an exact wrapping integer product for any k.
_R2_FIXED = (3242174889, 2447445414)  # round(2³² / ρ), round(2³² / ρ²)


def _stratified_start(seed, source, k, dtype):
    """The k-th start point (u1, u2) of a source (a pixel): the R2 sequence shifted by a random
    rotation per source and seed (Cranley–Patterson), so each point is uniform in the pixel
    (the estimate stays unbiased) while a pixel's points cover it evenly. A pixel the bulb
    covers partly then gets its coverage nearly right at a few dozen paths (error ~1/N, not
    1/√N), and every channel and every medium rendered with the same seed sees the same
    points: the same sensor. (The paths' sample variance overstates that error; see
    data_synthetic.synth.hdr_variance.)"""
    rot = uniforms(seed, source, jnp.full_like(source, 0x7FFFFFFF), 2, dtype)
    step = k.astype(jnp.uint32)[:, None] * jnp.asarray(_R2_FIXED, jnp.uint32)[None]
    frac = (step >> 8).astype(dtype) * jnp.asarray(2.0**-24, dtype)
    return jnp.mod(frac + rot, 1.0)


def _start_paths(st: _State, mask, rays, n_paths, n_channels, n_sources):
    """Start new paths in the slots given by ``mask`` (dead slots) while paths remain."""
    rank = jnp.cumsum(mask) - 1
    index = st.next_path + rank
    start = mask & (index < n_paths)
    index = jnp.where(start, index, 0)
    channel = (index % n_channels).astype(jnp.int32)
    sample = index // n_channels
    source = sample % n_sources
    dtype = st.beta.dtype
    if rays.stratified:
        u = _stratified_start(st.seed, source, sample // n_sources, dtype)
    else:
        u = uniforms(st.seed, index, jnp.zeros_like(index), 2, dtype)
    o, d, w, pix = _stored(st.next_path >= 0, rays(source, u[:, 0], u[:, 1]))
    zero = jnp.zeros_like(st.beta)
    fresh = dict(pos=o.astype(dtype), dir=d.astype(dtype), beta=w.astype(dtype),
                 beta0=jnp.maximum(w.astype(dtype), 1e-30), order=jnp.zeros_like(st.order),
                 mirror=jnp.zeros_like(st.mirror), mirror_prob=zero, pdf_phase=zero, pdf_direct=zero,
                 pdf_mirror1=zero, pdf_mirror2=zero, total=zero, single=zero, direct=zero, length=zero,
                 score_g=zero, tally=tuple(zero for _ in st.tally), channel=channel,
                 pixel=pix.astype(jnp.int32), alive=w > 0, path_id=index.astype(st.path_id.dtype),
                 event=jnp.ones_like(st.event))

    def pick(name):
        new, old = fresh[name], getattr(st, name)
        return jax.tree_util.tree_map(lambda n, o: jnp.where(start.reshape(start.shape + (1,) * (o.ndim - 1)), n, o),
                                      new, old)

    st = eqx.tree_at(lambda t: tuple(getattr(t, n) for n in _RESET), st, tuple(pick(n) for n in _RESET))
    return eqx.tree_at(lambda t: t.next_path, st, st.next_path + jnp.sum(start))


def _finish_paths(st: _State, ending):
    """Add the totals of ending paths to the per-pixel accumulators."""
    glow = st.total - st.direct
    vals = [st.total, st.total**2, st.single, st.single**2, st.direct, glow * glow]
    if st.acc.shape[-1] > len(vals):  # the derivative tallies too
        vals += list(st.tally)
    vals = jnp.where(ending[:, None], jnp.stack(vals, axis=-1), 0.0)
    acc = st.acc.at[st.pixel, st.channel].add(vals.astype(st.acc.dtype))
    return eqx.tree_at(lambda s: s.acc, st, acc)


def _cone(x: Vec, center: Vec, radius):
    """Axis, 1 − cos(half-angle) and solid angle of the cone a sphere subtends from x."""
    rel = center - x
    d = jnp.sqrt(rel.dot(rel))
    sin2 = jnp.minimum((radius / d) ** 2, 1.0)
    one_minus_cos = sin2 / (1.0 + jnp.sqrt(1.0 - sin2))
    return rel / d, one_minus_cos, 2.0 * jnp.pi * one_minus_cos, d


def _cone_pdf(direction: Vec, axis: Vec, one_minus_cos, solid):
    inside = direction.dot(axis) >= 1.0 - one_minus_cos
    return jnp.where(inside & (solid > 0), 1.0 / jnp.maximum(solid, 1e-30), 0.0)


def _outer_face_axis(x: Vec, geo: _Geometry):
    """Direction from x whose path through the glass, reflected at its outer face, meets the
    bulb's centre; and the water path length along it (Newton on sin θ, convex: from above)."""
    c = geo.bulb
    z_sum = -x.z - c.z
    hx, hy = c.x - x.x, c.y - x.y
    rho = jnp.sqrt(hx * hx + hy * hy)
    rho_safe = jnp.maximum(rho, 1e-12)
    k = geo.n_water / geo.n_glass
    s = rho / jnp.sqrt(rho * rho + z_sum * z_sum)
    for _ in range(6):
        cw = jnp.sqrt(jnp.maximum(1.0 - s * s, 1e-12))
        cg = jnp.sqrt(jnp.maximum(1.0 - (k * s) ** 2, 1e-12))
        f = z_sum * s / cw + 2.0 * geo.wall * k * s / cg - rho
        df = z_sum / cw**3 + 2.0 * geo.wall * k / cg**3
        s = jnp.clip(s - f / df, 0.0, 1.0 - 1e-7)
    cw = jnp.sqrt(1.0 - s * s)
    return Vec(s * (hx / rho_safe), s * (hy / rho_safe), cw), z_sum / cw


def _glass_offset(omega: Vec, cos_w, cos_g, geo: _Geometry):
    """tan θ in the glass and the unit horizontal direction (hx, hy) of ``omega``: a pass
    through the slab and back shifts the point on the wall by 2 · wall · tan θ along it."""
    tan_g = geo.n_water / geo.n_glass * jnp.sqrt(jnp.maximum(1.0 - cos_w**2, 0.0)) / jnp.maximum(cos_g, 1e-12)
    h = jnp.maximum(jnp.sqrt(omega.x**2 + omega.y**2), 1e-30)
    return tan_g, omega.x / h, omega.y / h


def _via_wall(x: Vec, omega: Vec, face, geo: _Geometry):
    """Trace x → front wall → (inner face 1 or outer face 2) → back into the water → bulb.

    Returns (reaches_bulb, water path length, reflectance of that bounce).
    """
    up = omega.z > 1e-9
    t1 = -x.z / jnp.where(up, omega.z, 1.0)
    p1 = x + omega * t1
    cos_w = jnp.clip(omega.z, 0.0, 1.0)
    r_b, r_a, cos_g = _wall_reflection(cos_w, geo)
    if face == 1:
        p3x, p3y = p1.x, p1.y
        refl = r_b
        ok = up
    else:
        tan_g, hx, hy = _glass_offset(omega, cos_w, cos_g, geo)
        shift = geo.wall * tan_g
        p3x, p3y = p1.x + (2.0 * shift) * hx, p1.y + (2.0 * shift) * hy
        refl = (1.0 - r_b) ** 2 * r_a
        ok = up & geo.on_wall(p1.x + shift * hx, p1.y + shift * hy) & (geo.wall > 0)
    ok = ok & geo.on_wall(p1.x, p1.y) & geo.on_wall(p3x, p3y)
    ok = ok & (_sphere_hit(x, omega, geo) >= t1)  # the bulb does not stand in the way
    t3 = _sphere_hit(Vec(p3x, p3y, jnp.zeros_like(p3x)), omega.mirrored(), geo)
    hits = ok & (t3 < 1e29)
    return hits, t1 + jnp.where(hits, t3, 0.0), refl


def _phase(mu, lobe_w, lobe_g):
    """The HG mixture at cos θ = mu; ``lobe_w``, ``lobe_g`` tuples of (slots,) arrays, one per lobe."""
    return sum(w * _hg(mu, g) for w, g in zip(lobe_w, lobe_g))


def _phase_score_g(mu, lobe_w, lobe_g):
    """∂ log p(μ) / ∂g, every lobe's g moved together: for one HG lobe
    −2g / (1 − g²) − 3 (g − μ) / (1 + g² − 2gμ)."""
    value, slope = 0.0, 0.0
    for w, g in zip(lobe_w, lobe_g):
        hg = _hg(mu, g)
        value = value + w * hg
        slope = slope + w * (hg * (-2.0 * g / jnp.maximum(1.0 - g * g, 1e-12) - 3.0 * (g - mu) / (1.0 + g * g - 2.0 * g * mu)))
    return slope / jnp.maximum(value, 1e-30)


def _tally_terms(c, order, length, score_g):
    """The derivative tallies (``_TALLIES``) of a contribution c of ``order`` scattering
    events, water path ``length`` and phase score ``score_g``: five (slots,) arrays."""
    multiple = (order >= 2).astype(c.dtype) * c
    single = (order == 1).astype(c.dtype) * c
    return (multiple * order.astype(c.dtype), multiple * length, multiple * score_g, single * length,
            single * score_g)


ALL_ORDERS = 2**30  # the order limit that keeps all orders (``MCSettings.max_order`` None)
GUIDE_ANGLE = 0.5 * np.pi  # the widest angle from the bulb of a guided direction


def _direction_pdf(direction: Vec, phase_pdf, axis: Vec, guide: float):
    """Solid-angle pdf of a new direction drawn from the phase function (pdf ``phase_pdf``)
    with probability 1 − ``guide`` and toward the bulb (``axis``) with probability ``guide``:
    the angle ψ from the axis uniform in [0, GUIDE_ANGLE], density 1 / (2π GUIDE_ANGLE sin ψ).

    Why: a segment that passes the bulb at a distance h collects its light, by the
    equi-angular vertex, in proportion to ∫ dt / (h² + t²) = π / h, but phase sampling
    makes h small only rarely (density ∝ h): the excess of multiple scattering then rides
    on rare near misses with an estimate whose variance grows as log(1/radius). A density
    ∝ 1 / ψ ∝ 1 / h cancels that 1 / h."""
    cos_psi = direction.dot(axis)
    normal = direction.cross(axis)
    sin_psi = jnp.maximum(jnp.sqrt(normal.dot(normal)), 1e-7)  # exact near ψ = 0
    toward = jnp.where(cos_psi >= np.cos(GUIDE_ANGLE) - 1e-7, 1.0 / (2.0 * np.pi * GUIDE_ANGLE * sin_psi), 0.0)
    return (1.0 - guide) * phase_pdf + guide * toward


def _step(st: _State, geo: _Geometry, par: _Params, max_order, roulette_floor: float, tallies: bool = False,
          guide: float = 0.0):
    """One event for every live path."""
    keep = st.next_path >= 0  # always: values ``_stored`` are computed once, not in each of their consumers
    u = _stored(keep, _uniform_columns(st.seed, st.path_id, st.event, 17, st.beta.dtype))
    c = st.channel
    sigma_t = par.sigma_t[c]
    albedo = par.albedo[c]
    lobes = range(par.lobe_w.shape[-1])
    lobe_w = tuple(par.lobe_w[:, k][c] for k in lobes)
    lobe_g = tuple(par.lobe_g[:, k][c] for k in lobes)
    radiance = par.radiance[c]
    p, w = st.pos, st.dir
    alive = st.alive

    # Nearest surface: black walls, the bulb, or the front wall (only when heading to it).
    t_box = _box_exit(p, w, geo)
    t_bulb = _sphere_hit(p, w, geo)
    to_front = w.z > 0
    t_front = jnp.where(to_front, -p.z / jnp.where(to_front, w.z, 1.0), 1e30)
    t_surf = jnp.minimum(jnp.minimum(t_box, t_bulb), t_front)
    at_front = to_front & (t_front <= jnp.minimum(t_box, t_bulb))
    at_bulb = (t_bulb <= jnp.minimum(t_box, t_front)) & ~at_front
    can_scatter = st.order < max_order  # traced: ALL_ORDERS for no limit
    transmit = jnp.exp(-sigma_t * t_surf)
    t_surf, at_front, at_bulb, transmit = _stored(keep, (t_surf, at_front, at_bulb, transmit))

    # The bulb reached along a sampled direction: MIS weight against the light-sampling
    # strategy that could have produced the same path (none from the camera, or after an
    # inter-reflection in the glass).
    p_ph = st.pdf_phase
    w_direct = p_ph / jnp.maximum(p_ph + st.pdf_direct, 1e-30)
    p_m = p_ph * st.mirror_prob
    w_m1 = p_m / jnp.maximum(p_m + st.pdf_mirror1, 1e-30)
    w_m2 = p_m / jnp.maximum(p_m + st.pdf_mirror2, 1e-30)
    w_hit = jnp.select([st.order == 0, st.mirror == 0, st.mirror == 1, st.mirror == 2], [1.0, w_direct, w_m1, w_m2],
                       1.0)
    emission = jnp.where(alive & at_bulb, st.beta * transmit * radiance * w_hit, 0.0)

    # Where does this segment end? Forced collision (bulb or black wall ahead), free flight
    # toward the front wall, or no scattering at all once max_order is reached.
    forced = can_scatter & ~at_front
    one_minus_t = -jnp.expm1(-sigma_t * t_surf)
    s_forced = jnp.where(sigma_t > 0, -jnp.log1p(-u[0] * one_minus_t) / jnp.where(sigma_t > 0, sigma_t, 1.0),
                         u[0] * t_surf)
    s_free = -jnp.log1p(-u[0]) / jnp.maximum(sigma_t, 1e-30)
    scatters = alive & jnp.where(forced, one_minus_t > 0, can_scatter & (s_free < t_surf))
    s = jnp.where(forced, s_forced, s_free)
    beta = jnp.where(forced, st.beta * one_minus_t, jnp.where(can_scatter, st.beta, st.beta * transmit))
    s, scatters, beta, one_minus_t = _stored(keep, (s, scatters, beta, one_minus_t))

    # Density of the collision vertex at distance t, and of the equi-angular vertex
    # (Kulla & Fajardo 2012): uniform in the angle seen from the bulb's centre, t = t0 +
    # s_e tan χ with s_e = √(b² + r²), which follows the 1/d² peak of the light in front of
    # and beside the bulb. The equi-angular vertex only collects the bulb directly.
    def pdf_collision(t):
        dens = sigma_t * jnp.exp(-sigma_t * t)
        return jnp.where(forced, dens / jnp.maximum(one_minus_t, 1e-30), dens)

    rel_c = geo.bulb - p
    t0_eq = rel_c.dot(w)
    s_eq = jnp.sqrt(jnp.maximum(rel_c.dot(rel_c) - t0_eq**2, 0.0) + geo.radius**2)
    chi_a = atan_fast(-t0_eq / s_eq)
    chi_b = atan_fast((jnp.minimum(t_surf, 1e7) - t0_eq) / s_eq)
    chi = chi_a + u[13] * (chi_b - chi_a)
    t_eq = jnp.clip(t0_eq + s_eq * sin_bounded(chi) / cos_bounded(chi), 0.0, t_surf)

    def pdf_equiangular(t):
        return s_eq / jnp.maximum((chi_b - chi_a) * (s_eq**2 + (t - t0_eq) ** 2), 1e-30)

    x_eq = p + w * t_eq
    axis_e, omc_e, cone_e, d_e = _cone(x_eq, geo.bulb, geo.radius)
    w_e, cos_e = _stored(keep, sample_cone(u[14], u[15], axis_e, omc_e))
    ell_e = d_e * cos_e - jnp.sqrt(jnp.maximum(geo.radius**2 - d_e * d_e * (1.0 - cos_e * cos_e), 0.0))
    p_e = _phase(w_e.dot(w), lobe_w, lobe_g)
    pe_eq, pe_col = pdf_equiangular(t_eq), pdf_collision(t_eq)
    dir_e = _direction_pdf(w_e, p_e, axis_e, guide)
    weight_e = pe_eq / jnp.maximum(pe_col * (1.0 + cone_e * dir_e) + pe_eq, 1e-30)
    nee_eq = (st.beta * albedo * sigma_t * jnp.exp(-sigma_t * t_eq) / jnp.maximum(pe_eq, 1e-30)
              * p_e * cone_e * radiance * jnp.exp(-sigma_t * ell_e) * weight_e)
    nee_eq = jnp.where(alive & can_scatter & (one_minus_t > 0) & (albedo > 0), nee_eq, 0.0)

    # --- scattering vertex: three light-sampling strategies, each MIS-weighted against phase sampling.
    x = _stored(keep, p + w * s)
    beta_s = beta * albedo
    order_s = st.order + 1
    rho_eq = pdf_equiangular(s) / jnp.maximum(pdf_collision(s), 1e-30)
    axis0, omc0, cone0, d0 = _cone(x, geo.bulb, geo.radius)
    w0, cos0 = _stored(keep, sample_cone(u[1], u[2], axis0, omc0))
    ell0 = d0 * cos0 - jnp.sqrt(jnp.maximum(geo.radius**2 - d0 * d0 * (1.0 - cos0 * cos0), 0.0))
    p0 = _phase(w0.dot(w), lobe_w, lobe_g)
    light0 = p0 * cone0 * jnp.exp(-sigma_t * ell0) / ((1.0 + rho_eq) + cone0 * _direction_pdf(w0, p0, axis0, guide))
    axis1, omc1, cone1, _ = _cone(x, geo.bulb.mirrored(), geo.radius)
    w1, _ = _stored(keep, sample_cone(u[7], u[8], axis1, omc1))
    hit1, ell1, refl1 = _stored(keep, _via_wall(x, w1, 1, geo))
    p1 = _phase(w1.dot(w), lobe_w, lobe_g)
    light1 = jnp.where(hit1, p1 * refl1 * cone1 * jnp.exp(-sigma_t * ell1)
                       / (1.0 + cone1 * _direction_pdf(w1, p1, axis0, guide) * refl1), 0.0)
    axis2, path2 = _stored(keep, _outer_face_axis(x, geo))
    sin2 = jnp.minimum((1.25 * geo.radius / path2) ** 2, 1.0)
    omc2 = sin2 / (1.0 + jnp.sqrt(1.0 - sin2))
    cone2 = jnp.where(geo.wall > 0, 2.0 * jnp.pi * omc2, 0.0)
    w2, _ = _stored(keep, sample_cone(u[9], u[10], axis2, omc2))
    hit2, ell2, refl2 = _stored(keep, _via_wall(x, w2, 2, geo))
    p2 = _phase(w2.dot(w), lobe_w, lobe_g)
    light2 = jnp.where(hit2 & (cone2 > 0),
                       p2 * refl2 * cone2 * jnp.exp(-sigma_t * ell2)
                       / (1.0 + cone2 * _direction_pdf(w2, p2, axis0, guide) * refl2), 0.0)
    nee_k = [jnp.where(scatters, beta_s * radiance * light, 0.0) for light in (light0, light1, light2)]
    nee = nee_k[0] + nee_k[1] + nee_k[2]
    # New direction: from the HG mixture (pick a lobe, then its cos θ) or, with probability
    # ``guide``, toward the bulb (``_direction_pdf``); the pdfs of all strategies for it are
    # kept for the MIS weight of a later hit.
    cum = list(itertools.accumulate(lobe_w))
    g_pick = lobe_g[-1]
    for k in reversed(lobes[:-1]):  # the first lobe whose cumulative weight reaches u
        g_pick = jnp.where(u[3] * cum[-1] <= cum[k], lobe_g[k], g_pick)
    mu_hg = sample_hg(u[4], g_pick)
    # (``guide`` is traced, so runs with and without guiding share the compiled loop; at 0 the
    # mixture is the phase function's own sampling.)
    guided = u[16] < guide
    w_new = _stored(keep, _where(guided, _around(axis0, cos_bounded(u[4] * GUIDE_ANGLE), u[5]),
                                 _around(w, mu_hg, u[5])))
    mu_new = jnp.clip(w_new.dot(w), -1.0, 1.0)
    phase_new = _phase(mu_new, lobe_w, lobe_g)
    pdf_new = _direction_pdf(w_new, phase_new / cum[-1], axis0, guide)
    beta_s = beta_s * phase_new / jnp.maximum(pdf_new, 1e-30)
    pdf_c0 = _cone_pdf(w_new, axis0, omc0, cone0) * (1.0 + rho_eq)
    pdf_c1 = _cone_pdf(w_new, axis1, omc1, cone1)
    pdf_c2 = _cone_pdf(w_new, axis2, omc2, cone2)
    # Russian roulette from the second scattering on.
    q = jnp.clip(beta_s / st.beta0, roulette_floor, 1.0)
    survive = (order_s < 2) | (u[6] < q)
    beta_s = jnp.where(order_s < 2, beta_s, beta_s / q)

    # --- front wall reached without scattering: reflect (slab) or leave
    cos_w = jnp.clip(w.z, 0.0, 1.0)
    r_b, r_a, cos_g = _wall_reflection(cos_w, geo)
    t_b = 1.0 - r_b
    p_second = t_b * t_b * r_a / jnp.maximum(1.0 - r_a * r_b, 1e-30)
    u_r = u[11]
    first = u_r < r_b
    second = ~first & (u_r < r_b + p_second)
    ratio = jnp.clip(r_a * r_b, 1e-30, 1.0 - 1e-12)
    passes = 1.0 + jnp.floor(jnp.log(jnp.maximum(u[12], 1e-30)) / jnp.log(ratio))
    passes = jnp.where(r_a * r_b > 1e-30, passes, 1.0)
    tan_g, hx, hy = _glass_offset(w, cos_w, cos_g, geo)
    wall_point = p + w * t_front
    on_wall = geo.on_wall(wall_point.x, wall_point.y)
    inner_ok = geo.on_wall(wall_point.x + (geo.wall * tan_g) * hx, wall_point.y + (geo.wall * tan_g) * hy)
    shift = jnp.where(second, 2.0 * geo.wall * passes * tan_g, 0.0)
    wall_pos = Vec(wall_point.x + shift * hx, wall_point.y + shift * hy, jnp.zeros_like(shift))
    inside = on_wall & geo.on_wall(wall_pos.x, wall_pos.y) & (first | inner_ok)
    reflects = alive & ~scatters & at_front & (first | second) & inside
    wall_dir = w.mirrored()
    kind = jnp.where(first, 1, jnp.where(passes == 1, 2, 3)).astype(st.mirror.dtype)
    kind_prob = jnp.where(first, r_b, t_b * t_b * r_a)

    # --- derivative tallies of every contribution of this event (``_TALLIES``)
    tally, score_new, length_x = st.tally, st.score_g, st.length + s
    if tallies:
        # Five separate (slots,) arrays, never stacked in the step: XLA fuses the terms'
        # whole computation into a stack, then runs it element by element.
        terms = [_tally_terms(emission, st.order, st.length + t_surf, st.score_g),
                 _tally_terms(nee_eq, order_s, st.length + t_eq + ell_e,
                              st.score_g + _phase_score_g(w_e.dot(w), lobe_w, lobe_g))]
        for c_k, ell_k, w_k in zip(nee_k, (ell0, ell1, ell2), (w0, w1, w2)):
            terms.append(_tally_terms(c_k, order_s, length_x + ell_k,
                                      st.score_g + _phase_score_g(w_k.dot(w), lobe_w, lobe_g)))
        tally = tuple(t + sum(parts) for t, parts in zip(tally, zip(*terms)))
        score_new = st.score_g + _phase_score_g(mu_new, lobe_w, lobe_g)

    # --- update
    nee = nee + nee_eq
    total = st.total + nee + emission
    single = st.single + jnp.where(order_s == 1, nee, 0.0) + jnp.where(st.order == 1, emission, 0.0)
    direct = st.direct + jnp.where(st.order == 0, emission, 0.0)
    cont = scatters & survive
    new_alive = alive & (cont | reflects)

    def choose(on_scatter, on_reflect, otherwise):
        return _where(cont, on_scatter, _where(reflects, on_reflect, otherwise))

    updates = dict(
        pos=choose(x, wall_pos, p), dir=choose(w_new, wall_dir, w), beta=choose(beta_s, beta, 0.0 * beta),
        order=choose(order_s, st.order, st.order), mirror=choose(jnp.zeros_like(kind), kind, st.mirror),
        mirror_prob=choose(jnp.zeros_like(kind_prob), kind_prob, st.mirror_prob),
        pdf_phase=choose(pdf_new, st.pdf_phase, st.pdf_phase), pdf_direct=choose(pdf_c0, st.pdf_direct, st.pdf_direct),
        pdf_mirror1=choose(pdf_c1, st.pdf_mirror1, st.pdf_mirror1),
        pdf_mirror2=choose(pdf_c2, st.pdf_mirror2, st.pdf_mirror2),
        total=total, single=single, direct=direct, alive=new_alive, event=st.event + 1,
        tally=tally)
    if tallies:  # the path's water length and phase score, which only the tallies read
        updates.update(length=choose(length_x, st.length + t_front, st.length),
                       score_g=choose(score_new, st.score_g, st.score_g))
    names = tuple(updates)
    return eqx.tree_at(lambda t: tuple(getattr(t, n) for n in names), st, tuple(updates[n] for n in names))


@eqx.filter_jit
def _run_chunk(st: _State, geo: _Geometry, par: _Params, rays, n_paths, n_channels, n_sources, iterations,
               max_order, roulette_floor, tallies, guide):
    """Up to ``iterations`` events for every slot; stops early once every path has ended."""

    def body(carry):
        i, s = carry
        s = _start_paths(s, ~s.alive, rays, n_paths, n_channels, n_sources)
        was_alive = s.alive
        s = _step(s, geo, par, max_order, roulette_floor, tallies, guide)
        return i + 1, _finish_paths(s, was_alive & ~s.alive)

    def more(carry):
        i, s = carry
        return (i < iterations) & ((s.next_path < n_paths) | jnp.any(s.alive))

    return jax.lax.while_loop(more, body, (0, st))[1]


def _params(medium: Medium, radiance, dtype) -> _Params:
    sigma_t = jnp.asarray(medium.sigma_t, dtype)
    albedo = jnp.where(sigma_t > 0, jnp.asarray(medium.sigma_s, dtype) / jnp.where(sigma_t > 0, sigma_t, 1.0), 0.0)
    c = sigma_t.shape[0]
    return _Params(sigma_t=sigma_t, albedo=albedo, lobe_w=jnp.asarray(medium.lobe_weights, dtype),
                   lobe_g=jnp.asarray(medium.lobe_g, dtype),
                   radiance=jnp.broadcast_to(jnp.asarray(radiance, dtype), (c,)))


def _power_of_two(n: int, least: int) -> int:
    """The smallest power of two ≥ n, at least ``least``: sizes rounded so that runs of other
    sizes share the compiled loop."""
    return max(least, 1 << (n - 1).bit_length())


def _padded(a: np.ndarray, least: int) -> np.ndarray:
    """``a`` padded along its first axis to ``_power_of_two(len(a), least)`` rows with copies
    of its first row (zeros if it has none): rows the loop never starts a path from."""
    first = a[:1] if len(a) else np.zeros((1,) + a.shape[1:], a.dtype)
    return np.concatenate([a, np.repeat(first, _power_of_two(len(a), least) - len(a), axis=0)])


def _trace(scene: Scene, medium: Medium, radiance, rays, n_sources: int, n_pixels: int, settings: MCSettings,
           description: str):
    dtype = jnp.float32
    c = medium.n_channels
    n_paths = n_sources * settings.spp * c
    # Always the full pool, even for runs of fewer paths (their idle slots cost less than a
    # compilation, ~10 s): runs of every size and paths per pixel share the compiled loop.
    slots = int(settings.slots)
    geo = _geometry(scene)
    par = _params(medium, radiance, dtype)
    zeros = jnp.zeros(slots, dtype)
    st = _State(pos=Vec(zeros, zeros, zeros), dir=Vec(zeros, zeros, zeros), beta=zeros, beta0=zeros + 1,
                order=jnp.zeros(slots, jnp.int32), mirror=jnp.zeros(slots, jnp.int32), mirror_prob=zeros,
                pdf_phase=zeros, pdf_direct=zeros, pdf_mirror1=zeros, pdf_mirror2=zeros,
                total=zeros, single=zeros, direct=zeros, length=zeros, score_g=zeros,
                tally=tuple(zeros for _ in _TALLIES), channel=jnp.zeros(slots, jnp.int32),
                pixel=jnp.zeros(slots, jnp.int32), alive=jnp.zeros(slots, bool), path_id=jnp.zeros(slots, jnp.int64),
                event=jnp.zeros(slots, jnp.int32), next_path=jnp.array(0, jnp.int64),
                seed=jnp.asarray(int(settings.seed) % 2**32, jnp.uint32),
                acc=jnp.zeros((n_pixels, c, 6 + (len(_TALLIES) if settings.tallies else 0)), jnp.float64))
    geo = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype) if isinstance(a, jax.Array) else a, geo)
    start = time.perf_counter()
    progress = _Progress(description, n_paths, settings.progress)
    max_order = jnp.asarray(ALL_ORDERS if settings.max_order is None else settings.max_order, jnp.int32)
    while True:
        # The counts, the order limit, the roulette floor and the guided share as arrays
        # (traced: one compiled loop for all of them), the structure as Python values (static).
        st = _run_chunk(st, geo, par, rays, jnp.asarray(n_paths, jnp.int64), c, jnp.asarray(n_sources, jnp.int64),
                        jnp.asarray(settings.iterations_per_call, jnp.int32), max_order,
                        jnp.asarray(settings.roulette_floor, dtype), bool(settings.tallies),
                        jnp.asarray(settings.guide, dtype))
        started = int(st.next_path)
        live = int(jnp.sum(st.alive))
        progress.update(started - live)
        if started >= n_paths and live == 0:
            break
    progress.close()
    acc = np.asarray(st.acc)
    n = settings.spp
    mean = acc[..., 0] / n
    var = np.maximum(acc[..., 1] / n - mean**2, 0.0) / max(n - 1, 1)
    single = acc[..., 2] / n
    single_var = np.maximum(acc[..., 3] / n - single**2, 0.0) / max(n - 1, 1)
    direct = acc[..., 4] / n
    glow_var = np.maximum(acc[..., 5] / n - (mean - direct) ** 2, 0.0) / max(n - 1, 1)
    tallies = acc[..., 6:] / n if settings.tallies else None
    return mean, var, single, single_var, direct, glow_var, tallies, n_paths, time.perf_counter() - start


class _Progress:
    """A rich progress bar over paths (quiet when disabled or not on a terminal)."""

    def __init__(self, description: str, total: int, enabled: bool):
        self.bar = None
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            self.bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                                TimeRemainingColumn(), transient=True)
            self.bar.start()
            self.task = self.bar.add_task(description, total=total)

    def update(self, done: int) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def render_mc(scene: Scene, medium: Medium, source_radiance=1.0, settings: MCSettings | None = None) -> MCResult:
    """Monte Carlo photograph of the tank (radiance at the camera), all orders by default.

    Parameters
    ----------
    scene : Scene
    medium : Medium
        σa, σs (1/mm) and HG lobes per channel.
    source_radiance : scalar or (C,)
        Radiance of the bulb inside the water.
    settings : MCSettings
        Paths per pixel, maximum order, seed, ...

    Returns
    -------
    MCResult
        ``image`` and ``variance`` (H, W, C); ``single`` (exactly one scattering event),
        ``direct`` (the bulb seen without scattering) from the same paths.
    """
    settings = settings or MCSettings()
    nx, ny = scene.camera.resolution
    # Only pixels whose footprint can see the tank get paths.
    from model.render import pixel_corners_valid, trace_points, traceable_scene

    corners = pixel_corners_valid(scene)
    centres = trace_points(scene, (np.arange(ny)[:, None] + 0.5 + 0 * np.arange(nx)).ravel(),
                           (np.arange(nx)[None, :] + 0.5 + 0 * np.arange(ny)[:, None]).ravel())["valid"]
    seen = centres.reshape(ny, nx) | corners[:-1, :-1] | corners[1:, :-1] | corners[:-1, 1:] | corners[1:, 1:]
    pixels = np.flatnonzero(seen.ravel())
    # The pixel list and the image padded to powers of two (the padding never started, or
    # sliced off): other image sizes share the compiled loop.
    listed = _padded(pixels, 1 << 14)
    arrays, row_shift, col_shift = traceable_scene(scene)
    rays = CameraRays(scene=arrays, pixels=jnp.asarray(listed, jnp.int32), width=jnp.asarray(nx, jnp.int32),
                      offset=jnp.asarray([row_shift, col_shift]))
    mean, var, single, single_var, direct, glow_var, tallies, n_paths, secs = (
        a[: nx * ny] if isinstance(a, np.ndarray) else a
        for a in _trace(scene, medium, source_radiance, rays, len(pixels), _power_of_two(nx * ny, 1 << 14), settings,
                        "Monte Carlo"))
    shape = (ny, nx, medium.n_channels)
    return MCResult(image=mean.reshape(shape), variance=var.reshape(shape), single=single.reshape(shape),
                    single_variance=single_var.reshape(shape), direct=direct.reshape(shape),
                    glow_variance=glow_var.reshape(shape),
                    tallies=None if tallies is None else tallies.reshape(shape + (len(_TALLIES),)),
                    paths=n_paths, seconds=secs, spp=settings.spp)


def multiple_scattering_share(scene: Scene, medium: Medium, source_radiance=1.0, spp: int = 16, size: int = 64,
                              seed: int = 0) -> dict:
    """Per channel, the share of the glow that multiple scattering adds, from a quick run
    at about ``size`` pixels across (the ratio of image sums does not depend on the
    pixel size); None where nothing scatters."""
    from model.scene import with_resolution

    width, height = scene.camera.resolution
    k = max(width, height) / size
    small = with_resolution(scene, (max(int(round(width / k)), 8), max(int(round(height / k)), 8)))
    result = render_mc(small, medium, source_radiance, MCSettings(spp=spp, seed=seed))
    return {ch: (float(f) if np.isfinite(f) else None)
            for ch, f in zip(scene.channels, result.multiple_scattering_fraction)}


def fluence_mc(scene: Scene, medium: Medium, points, source_radiance=1.0, settings: MCSettings | None = None,
               with_tallies: bool = False):
    """Fluence φ = ∫ L dω at points in the water, by the same path tracer (for checks).

    Returns (fluence, variance, scattered, scattered_variance), each (N, C): the total and
    the part of it carried by light that scattered at least once; ``with_tallies``: also
    the once-scattered part (N, C) and the derivative tallies (N, C, 5) (``_TALLIES``).
    """
    settings = settings or MCSettings()
    if with_tallies:
        settings = dataclasses.replace(settings, tallies=True)
    pts = np.atleast_2d(np.asarray(points, float))
    n = pts.shape[0]
    # Padded to a power of two (copies of the first point, which no path starts from): runs
    # with a few points more or less share the compiled loop.
    padded = _padded(pts, 8)
    rays = ProbeRays(points=jnp.asarray(padded))
    mean, var, single, _, direct, glow_var, tallies, *_ = (
        a[:n] if isinstance(a, np.ndarray) else a
        for a in _trace(scene, medium, source_radiance, rays, n, len(padded), settings, "fluence"))
    if with_tallies:
        return mean, var, mean - direct, glow_var, single, tallies
    return mean, var, mean - direct, glow_var


def render_glow_orders(scene: Scene, medium: Medium, source_radiance, spp: int, seed: int,
                       tallies: bool = False) -> tuple:
    """The glow with all orders of scattering and its single-scattering part, (H, W, C)
    each, from the same paths (fit.multiple's ``RenderAllOrders``); with ``tallies`` also
    their derivative tallies (H, W, C, 5) (``_TALLIES``)."""
    result = render_mc(scene, medium, source_radiance, MCSettings(spp=spp, seed=seed, progress=False, tallies=tallies))
    out = (np.asarray(result.glow, np.float64), np.asarray(result.single, np.float64))
    return out + (np.asarray(result.tallies, np.float64),) if tallies else out
