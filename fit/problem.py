"""The measurement model of the fit: what the photo with the medium should show, given
the clear-water reference photo.

Narasimhan et al. (SIGGRAPH 2006) photograph the tank twice, with clear water and with
the diluted medium. Everything the reference shows — the bulb, its glare in the lens,
stray light — is light of the bulb that crossed the water along the bulb's line of
sight; the medium attenuates it by exp(−σt ℓ), ℓ the path in water from the bulb to the
front wall along the camera ray. The medium also adds its single-scattered glow, which
is σs · L times a shape that depends on σt and the phase function only (model.render).
So, per channel and pixel,

    measurement ≈ exp(−σt ℓ) · reference + σs · L · Ĝ(σt, g),

with the source radiance L (camera units) fixed by the reference itself: the bulb's
flux in the reference over the model's bulb flux for L = 1 (its glare included, by
summing over a disc around the bulb). Fitting against the reference rather than a
model of the bulb makes the fit blind to lens flare and glare, and the attenuation of
the bulb constrains σt directly — the only strong handle on extinction in a dilute
medium. L is a parameter with a Gaussian prior from the reference (its photon noise
and the model's 0.5 % bulb-flux accuracy, issue 2), so its uncertainty reaches σs.

Weights: 1 / (var_measurement + T² var_reference + (f · model)²), f an optional relative
model-error floor. Pixels invalid in the measurement (clipped, dark) are masked; pixels
dark in the reference (no light of clear water reaches them) count as zero with the
reference's noise floor as variance; pixels on the tank's outline are left out.

Parameters per channel: q = (σa, σs, atanh g, log L, κ) (``predict_q``), κ the log ratio
of the extinction that shapes the glow to the one that dims the bulb, with a Gaussian
prior (``FitProblem.kappa_std``); θ = (log σt, logit ϖ, atanh g, log L) with κ = 0 for
starting points (``predict_channel``).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from model import InputError, Medium, Scene, prepare_render, render_components
from model.bundle import Bundle
from model.render import RenderGeometry, channel_glow, pixel_corners_valid

__all__ = ["FitProblem", "build_problem", "to_physical", "to_theta", "glow_shape", "predict_q", "predict_channel",
           "ms_factor", "ms_growth", "MS_TERMS", "BULB_FLUX_ACCURACY", "inside_tank"]

BULB_FLUX_ACCURACY = 0.005  # relative; the model's sub-pixel bulb flux (tests/test_render.py)
NO_LIGHT_SNR = 5.0  # a measurement channel whose tank pixels sum to less than this many std holds no light
# Rows of a multiple-scattering correction (``ms_factor``): r₀, a_k, a_L, a_g per pixel and
# log σs₀, σt₀, g₀ of the estimate it was rendered at.
MS_TERMS = 7


@dataclass(frozen=True)
class FitProblem:
    """Everything the fit needs, per channel as (C, P) arrays over the image's P pixels."""

    scene: Scene
    geom: RenderGeometry
    channels: tuple[str, ...]
    shape: tuple[int, int]
    measurement: np.ndarray  # (C, P), NaN-free (0 where masked)
    var_measurement: np.ndarray  # (C, P), inf where masked
    reference: np.ndarray  # (C, P)
    var_reference: np.ndarray  # (C, P)
    mask: np.ndarray  # (C, P) bool, pixels that take part
    path: np.ndarray  # (P,) mm of water between the bulb and the front wall along each ray
    bulb_core: np.ndarray  # (P,) bool, pixels wholly covered by the bulb
    near_bulb: np.ndarray  # (P,) bool, the disc around the bulb that holds its flux and glare
    log_source: np.ndarray  # (C,) log L from the reference
    log_source_std: np.ndarray  # (C,)
    model_error: float
    kappa_std: float = 1.0  # prior std of κ, the glow's log extinction ratio (predict_q); ~0 fixes κ = 0
    # (C, MS_TERMS, P) the glow's multiple-scattering correction (``ms_factor``, fit.multiple);
    # None: single scattering
    ms_terms: np.ndarray | None = None
    # (C, P) variance of the model itself (the correction's Monte Carlo noise), added to the
    # pixels' variance in the weights; None: none
    var_model: np.ndarray | None = None
    # σa ≥ 0 imposed by a one-sided prior: σa < 0 costs (σa / (absorption_floor · σs))²
    # (fit.multiple: the corrected fit of a nearly white medium, whose σt the glow-covered
    # bulb no longer pins); None: σa of either sign, as the data say
    absorption_floor: float | None = None

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def prior_std(self) -> np.ndarray:
        """(C, 3) standard deviations of the Gaussian priors on log L and on κ, and of the
        one-sided one on σa < 0 relative to σs (inf: none; ``absorption_floor``)."""
        floor = np.inf if self.absorption_floor is None else self.absorption_floor
        return np.stack([self.log_source_std, np.full(self.n_channels, self.kappa_std),
                         np.full(self.n_channels, floor)], axis=-1)

    @property
    def reference_terms(self) -> tuple[np.ndarray, np.ndarray]:
        """(reference (C, P), ms_terms (C, MS_TERMS, P)): the per-pixel inputs of
        ``predict_q`` besides the geometry (zeros, no correction, for single scattering:
        of the same shape as a correction's, so that both fits run one compiled program)."""
        if self.ms_terms is None:
            return self.reference, np.zeros((self.n_channels, MS_TERMS, self.reference.shape[-1]))
        return self.reference, np.asarray(self.ms_terms, float)


def to_physical(theta):
    """θ (..., 4) → dict of σt, ϖ, σa, σs, g, L (same leading shape)."""
    xp = jnp if isinstance(theta, jax.Array) else np
    sigma_t = xp.exp(theta[..., 0])
    albedo = 1.0 / (1.0 + xp.exp(-theta[..., 1]))
    return {"sigma_t": sigma_t, "albedo": albedo, "sigma_a": sigma_t * (1 - albedo), "sigma_s": sigma_t * albedo,
            "g": xp.tanh(theta[..., 2]), "source": xp.exp(theta[..., 3])}


def to_theta(sigma_t, albedo, g, source) -> np.ndarray:
    albedo = np.clip(albedo, 1e-6, 1 - 1e-9)
    return np.stack([np.log(sigma_t), np.log(albedo / (1 - albedo)), np.arctanh(np.clip(g, -0.999, 0.999)),
                     np.log(source)], axis=-1)


def _flat(img: np.ndarray) -> np.ndarray:
    """(H, W, C) → (C, H·W), a copy (the callers edit it; a view would edit the caller's bundle)."""
    return np.array(np.moveaxis(np.asarray(img, np.float64), -1, 0).reshape(img.shape[-1], -1))


def _dark_reference(ref: Bundle) -> np.ndarray:
    """Pixels of the reference invalid because they were dark, not clipped.

    A merged stack spans many decades: a clipped pixel holds a lower bound near the
    bulb's level (at least the shortest frame's clip), a dark one a value below the
    longest frame's noise floor. Invalid pixels below 10⁻³ of the channel's maximum are
    the dark ones.
    """
    valid = ref.valid
    out = np.zeros(ref.radiance.shape, bool)
    for c in range(ref.radiance.shape[-1]):
        top = np.nanmax(ref.radiance[..., c]) if np.isfinite(ref.radiance[..., c]).any() else 0.0
        out[..., c] = (~valid[..., c]) & ~(np.nan_to_num(ref.radiance[..., c], nan=np.inf) >= 1e-3 * top)
    return out


def _check_inputs(scene: Scene, meas: Bundle, ref: Bundle) -> None:
    width, height = scene.camera.resolution
    for name, b in (("measurement", meas), ("reference", ref)):
        if b.shape != (height, width):
            raise InputError(f"{b.source or name}: image is {b.shape[1]}x{b.shape[0]} pixels but the setup's "
                             f"camera.resolution is {width}x{height}")
        if b.radiance.shape[-1] != scene.n_channels:
            raise InputError(f"{b.source or name}: {b.radiance.shape[-1]} channels but the setup has "
                             f"{scene.n_channels} ({', '.join(scene.channels)})")
        finite = np.isfinite(b.variance)
        if np.any(b.variance[finite] <= 0) or np.any(np.isnan(b.variance)):
            raise InputError(f"{b.source or name}: variance must be positive (found zero, negative or NaN values)")
        if not np.all(np.isfinite(b.radiance[finite])):
            raise InputError(f"{b.source or name}: radiance is not finite where its variance is")
    if tuple(meas.channels) != tuple(ref.channels):
        raise InputError(f"{ref.source or 'reference'}: channels {', '.join(ref.channels)} differ from the "
                         f"measurement's {', '.join(meas.channels)}")


def inside_tank(scene: Scene) -> np.ndarray:
    """(P,) bool: pixels whose whole footprint (all four corners) looks into the water.

    Pixels on the tank's outline are left out of the fit: in a photograph the glass edge,
    the meniscus and the frame dominate them, and the model's sub-pixel outline is an
    approximation that a long exposure can resolve far below its error."""
    ok = pixel_corners_valid(scene)
    return (ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]).ravel()


def build_problem(scene: Scene, meas: Bundle, ref: Bundle, model_error: float = 0.0,
                  geom: RenderGeometry | None = None, flux_accuracy: float = BULB_FLUX_ACCURACY) -> FitProblem:
    """Check the images against each other and the setup, and set up the measurement model.

    ``flux_accuracy``: the relative accuracy of the model's bulb flux, part of the prior on
    L (0 only for images the model rendered itself, which have no such error: tests of
    the error bars' calibration)."""
    _check_inputs(scene, meas, ref)
    geom = geom if geom is not None else prepare_render(scene)
    c = scene.n_channels
    h, w = meas.shape
    coverage = np.asarray(geom.bulb_coverage, np.float64).ravel()
    bulb_path = np.asarray(geom.bulb_path, np.float64).ravel()
    if coverage.sum() <= 0:
        raise InputError("setup: the bulb is not seen by the camera (no pixel covers it)")
    # Path of the bulb's light through the water: per pixel on the bulb, the central one
    # elsewhere (glare and stray light in the reference came along the bulb's line of sight).
    centre = int(np.argmax(coverage))
    path = np.where(coverage > 0, bulb_path, bulb_path[centre])
    bulb_core = coverage >= 0.999

    m, vm = _flat(meas.radiance), _flat(meas.variance)
    r, vr = _flat(ref.radiance), _flat(ref.variance)
    dark = _flat(_dark_reference(ref)) > 0.5
    valid_r = np.isfinite(vr)
    # Where clear water showed nothing above the noise even in the longest frame, the
    # reference contributes nothing the measurement could see: zero, with no variance.
    for ch in range(c):
        if not valid_r[ch].any():
            raise InputError(f"{ref.source or 'reference'}: no valid pixel in channel {ref.channels[ch]}")
        r[ch] = np.where(dark[ch], 0.0, r[ch])
        vr[ch] = np.where(dark[ch], 0.0, vr[ch])
    usable_r = np.isfinite(vr)
    mask = np.isfinite(vm) & usable_r & np.isfinite(m) & inside_tank(scene)[None]

    # Source radiance from the bulb's flux in the reference, glare included.
    _, bulb1 = render_components(geom, Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c)), 1.0)
    bulb1 = _flat(np.asarray(bulb1, np.float64))
    rows, cols = np.divmod(np.arange(h * w), w)
    cy, cx = np.average(rows, weights=coverage), np.average(cols, weights=coverage)
    r_img = np.sqrt(coverage.sum() / np.pi)
    disc = (rows - cy) ** 2 + (cols - cx) ** 2 <= max(3 * r_img, r_img + 4) ** 2
    log_l, log_l_std = np.zeros(c), np.zeros(c)
    for ch in range(c):
        use = disc & usable_r[ch]
        model_flux = bulb1[ch][use].sum()
        flux = r[ch][use].sum()
        core = usable_r[ch] & bulb_core
        background = np.median(r[ch][usable_r[ch] & ~disc]) if np.any(usable_r[ch] & ~disc) else 0.0
        level = np.median(r[ch][core]) if core.any() else (np.max(r[ch][use]) if use.any() else 0.0)
        if model_flux <= 0.2 * bulb1[ch].sum() or flux <= 0 or level <= 10 * max(background, 0.0):
            raise InputError(f"{ref.source or 'reference'}: no bulb where the setup puts it (channel "
                             f"{ref.channels[ch]}: bulb level {level:.3g}, background {background:.3g})")
        log_l[ch] = np.log(flux / model_flux)
        stat = np.sqrt(vr[ch][use].sum()) / flux
        log_l_std[ch] = max(np.hypot(stat, flux_accuracy), 1e-9)
    if not mask.any():
        raise InputError(f"{meas.source or 'measurement'}: no pixel is valid in both images")
    for ch in range(c):
        # A channel with no light above its noise (a lens cap, a wrong file, a medium that
        # lets nothing through) holds no evidence: the fit would wander to any σt and report
        # it with warnings, so it is refused as input.
        use = mask[ch]
        signal, noise = m[ch][use].sum(), np.sqrt(vm[ch][use].sum())
        if not signal > NO_LIGHT_SNR * noise:
            raise InputError(f"{meas.source or 'measurement'}: no light in channel {meas.channels[ch]} (the tank's "
                             f"pixels sum to {signal:.3g}, {signal / noise:.2g} times their noise): not a "
                             "photograph of the lit tank")
    return FitProblem(scene=scene, geom=geom, channels=tuple(scene.channels), shape=(h, w),
                      measurement=np.where(mask, m, 0.0), var_measurement=np.where(mask, vm, np.inf),
                      reference=np.where(usable_r, r, 0.0), var_reference=np.where(usable_r, vr, 0.0), mask=mask,
                      path=path, bulb_core=bulb_core, near_bulb=disc, log_source=log_l, log_source_std=log_l_std,
                      model_error=float(model_error))


def _glow(geom: RenderGeometry, sigma_t, g):
    dtype = geom.radiance_factor.dtype
    return channel_glow(geom, jnp.asarray(sigma_t, dtype), jnp.ones(1, dtype), jnp.asarray(g, dtype)[None])


@jax.custom_jvp
def _glow_shape(geom, sigma_t, g):
    return _glow(geom, sigma_t, g)


@_glow_shape.defjvp
def _glow_shape_jvp(primals, tangents):
    # Ĝ depends on two numbers only: its two partial derivatives are computed once, by
    # forward mode, and every tangent the fit asks for (four parameters, Levenberg–
    # Marquardt's linearisation) is their combination, instead of one pass through the
    # renderer per tangent.
    geom, sigma_t, g = primals
    _, dst, dg = tangents
    x = jnp.stack([jnp.asarray(sigma_t, jnp.result_type(float)), jnp.asarray(g, jnp.result_type(float))])
    value, (d_st, d_g) = _glow_and_partials(geom, x)
    return value, d_st * dst.astype(value.dtype) + d_g * dg.astype(value.dtype)


def _glow_and_partials(geom, x):
    # jax.linearize evaluates the renderer once; its linear map, vmapped over the two unit
    # tangents, is one batched tangent pass (two separate jvps would evaluate it twice).
    value, lin = jax.linearize(lambda v: _glow(geom, v[0], v[1]), x)
    d_st, d_g = jax.vmap(lin)(jnp.eye(2, dtype=x.dtype))
    return value, (d_st, d_g)


def glow_shape(geom: RenderGeometry, sigma_t, g):
    """Ĝ for one channel with one HG lobe: the glow per unit σs·L, flat (P,), with a
    forward derivative that costs two renderer passes whatever the number of tangents."""
    return _glow_shape(geom, sigma_t, g)


def ms_factor(q, ms_terms):
    """The factor (P,) by which multiple scattering multiplies the single-scattered glow at
    q = (σa, σs, atanh g, log L, κ), from a correction rendered at (σs₀, σt₀, g₀):

        1 + r₀(x) · exp(a_k log(σs/σs₀) − a_L (σt − σt₀) + a_g (g − g₀)),

    r₀ = M/S there; a_k, a_L, a_g the derivatives of log(M/S): the mean number of scattering
    events of the multiply scattered light less one, its mean water path less the single-
    scattered light's (mm), the same for the phase function's score ∂ log p/∂g (a Monte
    Carlo path's contribution goes as Π σs p(μ_i; g) · e^{−σt L}). a_k = 1, a_L = a_g = 0 is
    the excess scaled with σs alone. ``ms_terms`` (MS_TERMS, P): r₀, a_k, a_L, a_g,
    log σs₀, σt₀, g₀ (the last three constant)."""
    return 1.0 + ms_terms[0] * ms_growth(q, ms_terms)


def ms_growth(q, ms_terms):
    """r(q) / r₀ (P,): exp(a_k log(σs/σs₀) − a_L (σt − σt₀) + a_g (g − g₀)) (``ms_factor``)."""
    _, a_k, a_l, a_g, log_s0, t0, g0 = (ms_terms[i] for i in range(MS_TERMS))
    sigma_t = jnp.maximum(q[0] + q[1], 1e-12)
    expo = a_k * (jnp.log(jnp.maximum(q[1], 1e-12)) - log_s0) - a_l * (sigma_t - t0) + a_g * (jnp.tanh(q[2]) - g0)
    return jnp.exp(jnp.clip(expo, -30.0, 30.0))


def predict_q(geom: RenderGeometry, q, reference, path, ms_terms=None):
    """The model of one channel's measurement (P,) at q = (σa, σs, atanh g, log L, κ).

    The bulb's light is attenuated by σt = σa + σs; the glow's shape is rendered with the
    extinction σt·e^κ. κ = 0 is the single-scattering model; κ free lets the glow's
    fall-off across the tank — which in a dilute medium multiple scattering shapes more
    than σt does (1–2 % of extra glow at long paths looks like σt 30–60 % lower) — take
    no part in measuring σt, which then comes from the bulb's attenuation alone. The model
    depends on σt, σs, g, L and κ only, so it is defined for σa < 0 too.

    ``ms_terms`` (MS_TERMS, P): the correction for multiple scattering that fit.multiple
    renders, the glow multiplied by ``ms_factor`` (None: single scattering)."""
    sigma_t = jnp.maximum(q[0] + q[1], 1e-12)
    glow = glow_shape(geom, sigma_t * jnp.exp(q[4]), jnp.tanh(q[2])).astype(jnp.float64)
    factor = 1.0 if ms_terms is None else ms_factor(q, ms_terms)
    return jnp.exp(-sigma_t * path) * reference + q[1] * jnp.exp(q[3]) * glow * factor


def predict_channel(geom: RenderGeometry, theta, reference, path):
    """The same model at θ = (log σt, logit ϖ, atanh g, log L), with κ = 0."""
    p = to_physical(theta)
    q = jnp.stack([p["sigma_a"], p["sigma_s"], theta[2], theta[3], jnp.zeros_like(theta[3])])
    return predict_q(geom, q, reference, path)
