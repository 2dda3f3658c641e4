"""Least-squares fit of σa, σs, g per channel and its Laplace approximation.

The channels share the setup but no parameter, so each is its own five-parameter
problem (fit.problem: σa, σs, g, the source radiance L and κ, the log ratio of the
extinction that shapes the glow to the one that dims the bulb): all channels are solved
in one compiled program, one after another (``jax.lax.map``; batching the glow with vmap
across channels whose phase functions differ mis-evaluates on XLA:CPU, see model.render).
An optimistix Levenberg–Marquardt solve (Moré 1978; optimistix's trust-region form) on a
20 000-pixel sample of the image gives a robust start; Gauss–Newton passes on the whole
image finish (every step accepted near the optimum, termination in units of the
parameters' standard deviations). Both suit a small, well-scaled nonlinear least-squares
problem whose Jacobian is cheap by forward-mode differentiation (the glow's two partial
derivatives serve all five columns), started close to the answer by a data-driven guess:

- σt from the bulb's attenuation, T = Σ measurement / Σ reference over the pixels the
  bulb covers wholly, σt = −ln T / ℓ (an underestimate: the glow in front of the bulb
  adds light);
- g by a scan of HG mean cosines, each with its best linear amplitude σs·L (the glow is
  linear in it), the best of the scan kept.

The weights 1/variance depend on the model (the reference's variance scales with T², a
relative model-error floor with the model's glow), so the fit is repeated with weights from
the previous solution (iteratively reweighted least squares): a robust first pass with a
5 % floor, a pass weighted by the stated variances and, where its residuals scatter more
than those allow, a pass with the excess noise they show (``estimate_excess_noise``).
A pixel's weight comes from its neighbours, never from its own noise (``local_mean``:
with its own, the weights of a Monte Carlo photograph's upward-skewed pixels put σt
0.6-1.1 % high), except where its residual is a gross outlier (``OUTLIER_Z``).

Uncertainty: the Laplace approximation N(q̂, (JᵀJ)⁻¹) of the weighted residual's
Gauss–Newton Hessian in q = (σa, σs, atanh g, log L, κ) — linear in the coefficients, so
that a σa near zero keeps its true width — about the unconstrained optimum (σa may come
out below 0: the estimator then stays unbiased and its intervals calibrated; σa's
reported value and interval are clipped at 0, σt's are not). When the reduced χ²
exceeds 1 the covariance is scaled by it (the Birge ratio: an honest answer when the
model misses something, e.g. multiple scattering), which is reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from model.estimates import shortest_interval, summarize_draws

from model.render import restrict_to_pixels

from .problem import FitProblem, glow_shape, predict_q, to_physical, to_theta

__all__ = ["LsqResult", "bulb_attenuation", "initial_guess", "fit_least_squares", "laplace_draws", "summarize_q",
           "to_q", "physical_std", "G_SCAN", "sample_pixels", "estimate_excess_noise", "stated_variance", "local_mean",
           "bulb_transmittance"]

N_PARAMS = 5  # per channel: σa, σs, g, L and the glow's extinction ratio κ (fit.problem.predict_q)
N_PRIORS = 3  # residual rows after the pixels: the priors on log L and on κ, the floor σa ≥ 0
POLISH_TOL = 0.05  # standard deviations: Gauss–Newton stops when no parameter moves by more
EXCESS_CHI2 = 1.5  # reduced χ² with the stated variances above which excess noise is estimated
OUTLIER_Z = 30.0  # residuals beyond this many std of the neighbours' noise are weighed by their own (estimate_excess_noise)
COLLAPSED_SIGMA_T = 100.0  # a first pass that divides a channel's σt by more than this left it on the σt → 0 plateau
MAX_OPTICAL_DEPTH = 50.0  # σt × the longest path: beyond it the bulb is dimmed by e^−50, no fit is measuring σt
G_SCAN = np.array([-0.3, 0.0, 0.3, 0.5, 0.65, 0.75, 0.82, 0.87, 0.9, 0.92, 0.94, 0.96, 0.975])


@dataclass
class LsqResult:
    theta: np.ndarray  # (C, 5) the optimum in the solver's coordinates u (``u_to_q``)
    q: np.ndarray  # (C, 5) the same point as (σa, σs, atanh g, log L, κ): the unconstrained optimum, σa may be < 0
    cov: np.ndarray  # (C, 5, 5) Laplace covariance of q, data part scaled by max(1, χ²_red)
    cov_unscaled: np.ndarray
    chi2: np.ndarray  # (C,)
    n_pixels: np.ndarray  # (C,)
    chi2_reduced: np.ndarray
    converged: np.ndarray  # (C,) bool
    steps: np.ndarray  # (C,)
    model: np.ndarray  # (C, P) model image at θ̂
    weights: np.ndarray  # (C, P) 1/σ per pixel (0 where masked)
    q0: np.ndarray  # (C, 5) the start, as q
    excess_noise: np.ndarray  # (C, P) excess variance the weights include (0: none)
    chi2_reduced_stated: np.ndarray  # (C,) reduced χ² with the stated variances only


def local_mean(values: np.ndarray, guide: np.ndarray, mask: np.ndarray, shape: tuple[int, int], window: int = 7,
               ratio: float = 2.0) -> np.ndarray:
    """Mean of ``values`` (C, P) over each pixel's ``window`` × ``window`` neighbours that take
    part (``mask``) and whose ``guide`` level lies within a factor ``ratio`` of its own
    (a bilateral box filter): smooth within the glow, never across the bulb's edge.

    The pixel itself is left out (its own value where no neighbour qualifies): a weight
    built from it must not depend on the pixel's own noise. With it, 1/49-1/81 of each
    pixel's weight came from its own residual or variance, which under skewed noise (a Monte
    Carlo photograph's, heavy-tailed upward, most far from the bulb) down-weights the
    pixels that came out high: espresso at its published dilution, 64×64, six photographs
    fitted with a correction rendered at the truth, σt came out +0.9/+1.1/+0.6 % (± 0.2-0.3 %)
    with each photograph's own weights, −0.1/+0.1/−0.3 % with another photograph's, and
    +0.3/+0.5/+0.1 % left out (with ``estimate_excess_noise``'s outliers beyond 30 std; beyond
    12 std +0.6/+0.9/+0.5 %, beyond 5 std +1.1/+1.2/+0.8 %: the mean of a Monte Carlo pixel
    holds its rare bright paths)."""
    return np.where(mask, _window_mean(values, guide, mask, shape, window, ratio, own=False), values)


def _window_mean(values: np.ndarray, guide: np.ndarray, use: np.ndarray, shape: tuple[int, int], window: int,
                 ratio: float, own: bool = True) -> np.ndarray:
    """(C, P) at every pixel, whether it is one of them or not, the mean of ``values`` over
    the ``use`` pixels of its ``window`` × ``window`` neighbourhood whose ``guide`` level lies
    within a factor ``ratio`` of its own (``local_mean``); without ``own`` the pixel itself
    is left out, and keeps its own value where no neighbour qualifies."""
    h, w = shape
    c = values.shape[0]
    out = _local_mean(jnp.asarray(np.where(use, values, 0.0).reshape(c, h, w)),
                      jnp.asarray(np.abs(guide).reshape(c, h, w)), jnp.asarray(use.reshape(c, h, w)), window,
                      float(np.log(ratio)), own)
    return np.asarray(out).reshape(c, -1)


@partial(jax.jit, static_argnums=(3, 5))
def _local_mean(v, guide, ok, window, log_ratio, own):
    # One fused pass over the window's shifts (XLA), instead of 49 NumPy passes.
    h, w = v.shape[1:]
    lg = jnp.log(jnp.maximum(guide, 1e-300))
    half = window // 2
    pad = ((0, 0), (half, half), (half, half))
    vp, lp, op = jnp.pad(v, pad), jnp.pad(lg, pad), jnp.pad(ok, pad)
    total, count = jnp.zeros_like(v), jnp.zeros_like(v)
    for dy in range(window):
        for dx in range(window):
            if not own and dy == half and dx == half:
                continue
            sl = (slice(None), slice(dy, dy + h), slice(dx, dx + w))
            near = op[sl] & (jnp.abs(lp[sl] - lg) <= log_ratio)
            total = total + jnp.where(near, vp[sl], 0.0)
            count = count + near
    return jnp.where(count > 0, total / jnp.maximum(count, 1), v)


def stated_variance(problem: FitProblem, model: np.ndarray, transmittance: np.ndarray) -> np.ndarray:
    """Per pixel: measurement, reference (× T²) and the relative model-error floor.

    The floor applies to the rendered part of the model, the glow, not to T · reference:
    that term is the reference photo itself, attenuated — no renderer error is in it, and
    a floor on it would drown the bulb's attenuation, the one strong handle on σt in a
    dilute medium (a 1 % floor against a 2 % attenuation left σt's std at ~10 % and its
    value pulled 15–40 % low by the multiple scattering in the glow's fall-off).

    The measurement's variance enters as its local mean over pixels of like model level
    (``local_mean``): a variance estimated from a pixel's own samples — a Monte Carlo
    image's, or any HDR tool's — is correlated with its value (a pixel that came out low
    also shows a low variance), and weighting by it biases a fit low. Averaged over ~50
    neighbours of the same level, the weight no longer depends on the pixel's own noise,
    while a variance that follows the signal (a merged stack's) is left as it is."""
    var_m = local_mean(problem.var_measurement, model, problem.mask, problem.shape)
    glow = model - transmittance * problem.reference
    var_model = 0.0 if problem.var_model is None else problem.var_model
    return var_m + transmittance**2 * problem.var_reference + (problem.model_error * glow) ** 2 + var_model


def estimate_excess_noise(problem: FitProblem, residual: np.ndarray, variance: np.ndarray, model: np.ndarray,
                          window: int = 9, glow: np.ndarray | None = None) -> np.ndarray:
    """Noise the stated variances do not hold, from the residuals of a fit: (C, P).

    The local mean of r² − var_stated over a ``window`` × ``window`` neighbourhood of
    pixels of like model level (``local_mean``), floored at 0: each pixel's unexplained
    variance from ~80 of its neighbours, so that its own residual hardly sets its own
    weight. It covers what the stated variance misses: the Monte Carlo noise of synthetic
    photographs, a merge noise model that is too optimistic, speckle of dust or
    turbulence. Smooth structure the model misses shows as excess too and is downweighted
    where it is — the fit reports the χ² with the stated variances beside it, and warns,
    so that it is never hidden.

    With ``glow`` (C, P), the model's glow (model − T · reference), the pixels the bulb
    covers, wholly or in part, get instead the relative excess of the glow around them,
    Σ(r² − var) / Σ glow² over the ``window``'s pixels off the bulb, times their own glow².
    Their own residuals are not noise but the evidence on σt: the bulb's light through the
    water is the reference photo attenuated, with the camera's noise alone, which the
    stated variance holds. (Pixels of like level, the bulb's neighbours were each other: at
    64×64 espresso's four bulb pixels, 3-5 % below the model in R at a σt 4.4 % low, had
    their misfit taken for noise, 7 % of their level, and σs and σt slid together; with the
    glow's excess they pinned σt within 0.4 %.)
    """
    y = residual**2 - variance
    excess = np.maximum(local_mean(y, model, problem.mask, problem.shape, window), 0.0)
    # A pixel beyond OUTLIER_Z of its neighbours' noise (a hot pixel, a speck, a Monte Carlo
    # photograph's rarest bright path: 18× its neighbours' level, 450 std, on shampoo at
    # 64×64) is weighed by its own residual: left to its neighbours' noise that one pixel held
    # 98 % of the channel's χ² (reduced χ² 89, σt's std 11 %). Below that a pixel's own noise
    # sets none of its weight (``local_mean``); a lower bound clips the bright paths that a
    # Monte Carlo pixel's mean holds (σt +0.6-0.9 % at 12 std, espresso: ``local_mean``).
    outlier = residual**2 > OUTLIER_Z**2 * (variance + excess)
    excess = np.where(outlier, np.maximum(y, excess), excess)
    if glow is not None:
        # The bulb's pixels: the glow's relative excess around them (docstring).
        bulb = np.asarray(problem.geom.bulb_coverage).ravel() > 0
        if bulb.any():
            glow = np.maximum(glow, 0.0)
            near = problem.mask & ~bulb[None]
            level = np.ones_like(glow)  # every neighbour off the bulb, whatever its level
            rel = _window_mean(y, level, near, problem.shape, window, 2.0) / np.maximum(
                _window_mean(glow**2, level, near, problem.shape, window, 2.0), 1e-300)
            excess = np.where(bulb[None], np.maximum(rel, 0.0) * glow**2, excess)
    return np.where(problem.mask, excess, 0.0)


@eqx.filter_jit
def _scan_g(geom, sigma_t, g_values):
    """Ĝ at each scanned g for each channel's σt: (C, NG, P)."""
    return jax.lax.map(lambda st: jax.lax.map(lambda g: glow_shape(geom, st, g), g_values), sigma_t)


SAMPLE_PIXELS = 20000  # about this many pixels of the glow for the first estimate and pass


def sample_pixels(problem: FitProblem) -> np.ndarray:
    """(P,) bool: a regular grid of about SAMPLE_PIXELS pixels, plus the pixels the bulb
    covers (which pin σt). The initial guess and the robust first pass use only these:
    they need a starting point, not the image's full precision, and cost a fraction of it
    (the rays near the bulb, integrated directly, are most of a render's cost)."""
    h, w = problem.shape
    stride = max(1, int(np.sqrt(h * w / SAMPLE_PIXELS)))
    grid = np.zeros((h, w), bool)
    grid[stride // 2::stride, stride // 2::stride] = True
    return grid.ravel() | (np.asarray(problem.geom.bulb_coverage).ravel() > 0)


def bulb_attenuation(problem: FitProblem) -> np.ndarray:
    """σt (C,) in 1/mm from the bulb's attenuation, −log(Σ measurement / Σ reference) / L
    over the bulb's core pixels (the water path L to its centre); NaN in a channel without
    valid core pixels (a bulb under about two pixels across has none) or whose ratio is not
    in (0, 1)."""
    sigma_t = np.full(problem.n_channels, np.nan)
    if not problem.bulb_core.any():
        return sigma_t
    centre_path = float(np.max(problem.path[problem.bulb_core]))
    t, _ = _bulb_ratio(problem, problem.bulb_core)
    inside = (t > 0) & (t < 1)  # NaN compares False
    sigma_t[inside] = np.maximum(-np.log(t[inside]) / centre_path, 1e-6)
    return sigma_t


def _bulb_ratio(problem: FitProblem, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Σ measurement / Σ reference over ``pixels`` (P,) of the bulb and its std, (C,) each;
    NaN in a channel without a valid pixel there or without light in the reference."""
    c = problem.n_channels
    t, std = np.full(c, np.nan), np.full(c, np.nan)
    for ch in range(c):
        use = pixels & problem.mask[ch]
        ref = problem.reference[ch][use].sum()
        if use.any() and ref > 0:
            t[ch] = problem.measurement[ch][use].sum() / ref
            var = problem.var_measurement[ch][use].sum() + t[ch] ** 2 * problem.var_reference[ch][use].sum()
            std[ch] = np.sqrt(var) / ref
    return t, std


def bulb_transmittance(problem: FitProblem) -> tuple[np.ndarray, np.ndarray]:
    """T = Σ measurement / Σ reference over the bulb's core pixels and its std (C,) each; where
    the bulb's image is too small to cover a pixel wholly (64×64 of the default setup), the
    pixel it covers most, if at least half; NaN where neither is valid. The medium only
    attenuates the bulb and the glow in front of it adds less than the attenuation takes
    (its radiance cannot exceed the bulb's; in a half-covered pixel it would need to be a
    tenth of the bulb's at T = 0.8), so T above 1 beyond its noise means the two photographs
    do not belong together: swapped, or the bulb's power or the exposure changed between them."""
    coverage = np.asarray(problem.geom.bulb_coverage).ravel()
    pixels = problem.bulb_core if problem.bulb_core.any() else (coverage == coverage.max()) & (coverage >= 0.5)
    return _bulb_ratio(problem, pixels)


def initial_guess(problem: FitProblem) -> np.ndarray:
    """θ₀ (C, 4) from the data: bulb attenuation for σt (``bulb_attenuation``; where the bulb
    has no core pixels, 1.02 σs of the scan, which multiple scattering can put far too high),
    a g scan for g and σs.

    The scan (13 mean cosines per channel) renders only the ``sample_pixels`` away from the
    bulb, the only ones it weighs."""
    c = problem.n_channels
    keep = sample_pixels(problem) & ~problem.near_bulb
    geom = restrict_to_pixels(problem.geom, keep)
    sigma_t0 = np.nan_to_num(bulb_attenuation(problem), nan=1e-4)
    shapes = np.asarray(_scan_g(geom, jnp.asarray(sigma_t0), jnp.asarray(G_SCAN)), np.float64)
    source = np.exp(problem.log_source)
    t = np.exp(-sigma_t0[:, None] * problem.path[None])  # (C, P)
    d = problem.measurement - t * problem.reference  # the glow, if σt0 were right
    # Weights with a 5 % relative floor: the scan must not hang on the few brightest pixels
    # when the stated variances miss noise (estimate_excess_noise comes later).
    w = np.where(problem.mask, 1.0 / np.sqrt(stated_variance(problem, np.abs(problem.measurement), t)
                                             + (0.05 * problem.measurement) ** 2), 0.0)
    # The glow alone: away from the bulb, whose pixels the guessed T would dominate, and
    # where the model has glow to compare (not the tank's edge pixels, whose few per mille
    # of glow a long exposure can measure to a precision that would outweigh the image).
    positive = np.where((shapes > 0) & keep, shapes, np.nan)
    typical = np.nanmedian(positive, axis=-1, keepdims=True)
    # (C, P): rendered (in the sample, so off the bulb's disc) and glowing for every scanned g
    has_glow = np.all(shapes >= 0.01 * typical, axis=1) & keep
    w2 = np.where(has_glow, w * w, 0.0)[:, None]  # (C, 1, P)
    den = np.sum(w2 * shapes * shapes, axis=-1)  # (C, NG)
    amp = np.maximum(np.sum(w2 * d[:, None] * shapes, axis=-1) / np.where(den > 0, den, np.inf), 0.0)
    chi2 = np.sum(w2 * (d[:, None] - amp[..., None] * shapes) ** 2, axis=-1)
    best = np.argmin(chi2, axis=1)
    rows = np.arange(c)
    g0, amp = G_SCAN[best], amp[rows, best]
    sigma_s0 = np.maximum(amp / source, 1e-7)
    sigma_t = np.maximum(sigma_t0, 1.02 * sigma_s0)
    albedo = np.clip(sigma_s0 / sigma_t, 0.05, 0.98)
    theta0 = to_theta(sigma_t, albedo, g0, source)
    return theta0


def u_to_q(u):
    """Solver coordinates u = (log σt, log σs, atanh g, log L, κ) → q = (σa, σs, atanh g,
    log L, κ): σt > 0 and σs > 0 by construction, σa = σt − σs of either sign (no bound
    to creep toward when the data cannot tell σa from 0)."""
    xp = jnp if isinstance(u, jax.Array) else np
    sigma_t, sigma_s = xp.exp(u[..., 0]), xp.exp(u[..., 1])
    return xp.stack([sigma_t - sigma_s, sigma_s, u[..., 2], u[..., 3], u[..., 4]], axis=-1)


def q_to_u(q):
    q = np.asarray(q, float)
    return np.stack([np.log(np.maximum(q[..., 0] + q[..., 1], 1e-300)), np.log(q[..., 1]), q[..., 2], q[..., 3],
                     q[..., 4]], axis=-1)


def _residual(u, args):
    """The residual in the solver's coordinates u (``u_to_q``)."""
    return _residual_physical(u_to_q(u), args)


def _residual_scaled(y, args):
    """The residual at u = origin + scale · y: with ``scale`` the parameters' standard
    deviations, a step in y is measured in standard deviations."""
    origin, scale = args[-2:]
    return _residual(origin + scale * y, args[:-2])


@eqx.filter_jit
def _solve(geom, u0, m, w, r, path, log_l, prior_std, rtol, atol, scale, max_steps, polish: bool = False):
    """Levenberg–Marquardt per channel, or with ``polish`` Gauss–Newton, in y = (u − u0) / scale.

    Levenberg–Marquardt (the first pass, scale 1) works in u with rms norms. The polish
    starts near the optimum, where every Gauss–Newton step is taken (a trust region would
    reject steps whose loss rises at the level of rounding and shrink for tens of steps);
    ``scale`` is then the parameters' standard deviations and the norm the maximum, so
    that ``atol`` is the largest change of any parameter in standard deviations — and of
    any pixel's whitened residual, which a step that small cannot change by more."""
    if polish:
        solver = optx.GaussNewton(rtol=rtol, atol=atol, norm=optx.max_norm)
    else:
        # The rms norm: the test on the residual's change asks that pixels change little on
        # average, not that the bulb's few most sensitive pixels stop changing at 1e-5.
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, norm=optx.rms_norm)

    def one(t0, m_c, w_c, r_c, ll, ps, s):
        sol = optx.least_squares(_residual_scaled, solver, jnp.zeros_like(t0),
                                 args=(geom, m_c, w_c, r_c, path, ll, ps, t0, s), max_steps=max_steps, throw=False)
        return t0 + s * sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    return jax.lax.map(lambda a: one(*a), (u0, m, w, r, log_l, prior_std, scale))


def _loss_of(problem: FitProblem, model: np.ndarray, w: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Σ residual² per channel (the solver's loss) from a model image already computed."""
    std = problem.prior_std
    prior = (((q[:, 3] - problem.log_source) / std[:, 0]) ** 2 + (q[:, 4] / std[:, 1]) ** 2
             + (np.minimum(q[:, 0], 0.0) / np.maximum(q[:, 1], 1e-300) / std[:, 2]) ** 2)
    return np.sum(((problem.measurement - model) * w) ** 2, axis=1) + prior


def _residual_physical(q, args):
    """The residual in q = (σa, σs, atanh g, log L, κ), where the Laplace approximation is
    taken: linear in the coefficients, so that σa near 0 keeps a finite width."""
    geom, m, w, r, path, log_l, prior_std = args  # r: (reference, ms_terms); prior_std: of log L, κ, σa < 0
    # σa < 0 costs nothing unless the problem sets a floor (FitProblem.absorption_floor: std inf)
    # (divided by the std last: with std inf neither the value nor its derivatives meet inf·0)
    floor = jnp.minimum(q[0], 0.0) / jnp.maximum(q[1], 1e-12) / prior_std[2]
    prior = jnp.stack([(q[3] - log_l) / prior_std[0], q[4] / prior_std[1], floor])
    return jnp.concatenate([(m - predict_q(geom, q, r[0], path, r[1])) * w, prior])


@eqx.filter_jit
def _jacobian_physical(geom, q, m, w, r, path, log_l, prior_std):
    def one(q_c, m_c, w_c, r_c, ll, ps):
        args = (geom, m_c, w_c, r_c, path, ll, ps)
        return _residual_physical(q_c, args), jax.jacfwd(_residual_physical)(q_c, args)

    return jax.lax.map(lambda a: one(*a), (q, m, w, r, log_l, prior_std))


def _unmeasurable(u: np.ndarray, path_max: float) -> np.ndarray:
    """(C,) channels whose u (C, 5) is not finite or puts σt = e^{u₀} beyond any measurable
    extinction, σt × ``path_max`` (mm) > MAX_OPTICAL_DEPTH: there the Jacobian is NaN."""
    return ~np.all(np.isfinite(u), axis=1) | (u[:, 0] > np.log(MAX_OPTICAL_DEPTH / path_max))


def _std_u(geom_sample, u, sample_args, w) -> np.ndarray:
    """(C, 5) approximate standard deviations of u from the Jacobian on the pixel sample
    (``sample_args``: the solve's arguments with the weights ``w`` zero off the sample),
    scaled to the whole image by the weights' share of Fisher information in the sample."""
    m, w_sample, r, path, ll, prior_std = sample_args
    q = jnp.asarray(u_to_q(u))
    _, jac_q = _jacobian_physical(geom_sample, q, m, w_sample, r, path, ll, prior_std)
    # dq/du: σa = e^{u0} − e^{u1}, σs = e^{u1}
    st, ss = np.exp(u[:, 0]), np.exp(u[:, 1])
    dq = np.zeros((len(u), N_PARAMS, N_PARAMS))
    dq[:, 0, 0], dq[:, 0, 1], dq[:, 1, 1], dq[:, 2, 2], dq[:, 3, 3], dq[:, 4, 4] = st, -ss, ss, 1.0, 1.0, 1.0
    jac = np.einsum("cpi,cij->cpj", np.asarray(jac_q), dq)  # priors included: κ may be unconstrained
    share = np.sum(np.asarray(w_sample) ** 2, axis=1) / np.maximum(np.sum(np.asarray(w) ** 2, axis=1), 1e-300)
    cov = np.linalg.pinv(np.einsum("cpi,cpj->cij", jac, jac)) * share[:, None, None]
    return np.sqrt(np.maximum(np.einsum("cii->ci", cov), 1e-300))


def to_q(theta: np.ndarray) -> np.ndarray:
    """θ = (log σt, logit ϖ, atanh g, log L) → q = (σa, σs, atanh g, log L, κ = 0)."""
    p = to_physical(np.asarray(theta, float))
    return np.stack([p["sigma_a"], p["sigma_s"], theta[..., 2], theta[..., 3], np.zeros_like(theta[..., 3])], axis=-1)


@eqx.filter_jit
def _predict(geom, q, r, path):
    return jax.lax.map(lambda a: predict_q(geom, a[0], a[1][0], path, a[1][1]), (q, r))


def _model_at(problem: FitProblem, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model image (C, P) at q and the bulb light's transmittance exp(−σt ℓ) (C, P)."""
    r = tuple(jnp.asarray(a) for a in problem.reference_terms)
    model = np.asarray(_predict(problem.geom, jnp.asarray(q), r, jnp.asarray(problem.path)))
    sigma_t = np.maximum(q[:, 0] + q[:, 1], 1e-12)
    return model, np.exp(-sigma_t[:, None] * problem.path[None])


def _reduced_chi2(problem: FitProblem, model: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """(C,) Σ (measurement − model)² / variance over the fitted pixels, per degree of freedom."""
    chi2 = np.sum(np.where(problem.mask, (problem.measurement - model) ** 2 / variance, 0.0), axis=1)
    return chi2 / np.maximum(problem.mask.sum(axis=1) - N_PARAMS, 1)


def fit_least_squares(problem: FitProblem, theta0: np.ndarray | None = None, rtol: float = 1e-6,
                      atol: float = 1e-4, max_steps: int = 256, passes: int = 3,
                      excess_noise: bool = True, weights_of: LsqResult | None = None,
                      q0: np.ndarray | None = None) -> LsqResult:
    """Levenberg–Marquardt on every channel at once, then the Laplace approximation.

    The solver works in u = (log σt, log σs, atanh g, log L, κ) (``u_to_q``): σt > 0, σs > 0
    and |g| < 1 by construction, σa = σt − σs free to go below 0: no bound for the solver
    to creep toward (a logistic albedo did, for tens of steps, and stopped short: σt came
    out biased by half a standard deviation), and the optimum is the unconstrained one,
    whose Laplace interval has its nominal coverage; the physical bound σa ≥ 0 is applied
    to σa's reported value and interval only (``fit.result``).

    Termination (optimistix's Cauchy test on u and on the whitened residuals): for
    Levenberg–Marquardt (the first pass, on ``sample_pixels``, and the fallback) changes
    below ``atol`` + ``rtol``·|value| in rms norm on an accepted step — a tighter test is
    never met once the loss is at its optimum to rounding: every further step is rejected
    for a rounding-level rise and the trust region shrinks for tens of renderer passes;
    for the Gauss–Newton passes no parameter moving by more than POLISH_TOL of its
    standard deviation (max norm, in units of ``_std_u``).

    ``theta0``: a starting point θ₀ = (log σt, logit ϖ, atanh g, log L) per channel (by
    default ``initial_guess``). Up to ``passes`` reweighted solves; from the third on, with
    ``excess_noise``, a channel whose residuals scatter more than their stated variance
    (χ²_red > EXCESS_CHI2) is reweighted with the excess noise estimated from them
    (``estimate_excess_noise``).

    ``q0``: a starting point q₀ = (σa, σs, atanh g, log L, κ) (C, 5) instead of ``theta0``,
    σa of either sign: an earlier fit's unconstrained optimum, which θ (an albedo within
    [0, 1]) cannot hold where σa < 0 (``to_theta`` had moved σs to σt: lowfat milk at 0.1 ml
    in 23 l, σt 1e-8 ± 2e-5 /mm, σs 6e-5, started 4000× too low in σs).

    ``weights_of``: a fit of the same photos whose pixel weights (and excess noise) are
    kept: one Gauss–Newton pass from the start, no reweighting — for a sequence of fits
    whose models differ a little (fit.multiple), whose weights would otherwise follow
    every change of the residuals."""
    keep = sample_pixels(problem)
    geom_sample = restrict_to_pixels(problem.geom, keep)
    if q0 is None:
        theta0 = initial_guess(problem) if theta0 is None else np.asarray(theta0, float)
        q0 = to_q(theta0)
    else:
        q0 = np.array(q0, float)
    u = q_to_u(q0)
    q = q0
    geom, path = problem.geom, jnp.asarray(problem.path)
    path_max = max(float(np.max(problem.path)), 1e-300)  # mm, the longest path in the water
    m, r = jnp.asarray(problem.measurement), tuple(jnp.asarray(a) for a in problem.reference_terms)
    ll, ps = jnp.asarray(problem.log_source), jnp.asarray(problem.prior_std)
    converged = steps = None
    excess = np.zeros_like(problem.measurement)
    model, t = _model_at(problem, q)
    if weights_of is not None:
        excess = weights_of.excess_noise
    for k in range(passes) if weights_of is None else (1,):  # kept weights: one Gauss–Newton pass
        var = stated_variance(problem, model, t)
        tol = (rtol, atol)
        if k > 1 and excess_noise:
            # Weights from the noise the residuals show, when they scatter more than stated;
            # judged from a pass with the stated variances (the floored first pass leaves
            # residuals, e.g. at the bulb, that would mark good pixels as noisy).
            chi2_stated = _reduced_chi2(problem, model, var)
            noisy = chi2_stated > EXCESS_CHI2
            if not noisy.any() and not np.any(excess > 0):
                break  # the stated variances hold: a further pass would repeat the last one
            excess = np.where(noisy[:, None], estimate_excess_noise(problem, problem.measurement - model, var, model,
                                                                    glow=model - t * problem.reference), 0.0)
        var = var + excess
        if k == 0 and passes > 1:
            # A robust first pass: a 5 % relative floor and loose tolerances, so that noise
            # the stated variances miss cannot steer it far; the passes after it weigh the
            # pixels by what the residuals show.
            var = var + (0.05 * model) ** 2
            tol = (1e-4, 1e-3)
        w = np.where(problem.mask, 1.0 / np.sqrt(var), 0.0) if weights_of is None else weights_of.weights
        if k == 0 and passes > 1:
            w = np.where(keep[None], w, 0.0)  # the first pass sees the sample only
        # Tolerances as arrays: one compiled solve for every pass.
        solve_args = (m, jnp.asarray(w), r, path, ll, ps)
        tols = (jnp.asarray(tol[0]), jnp.asarray(tol[1]))
        if k == 0:
            u_start = u
            u, converged, steps = (np.asarray(a) for a in _solve(geom_sample if passes > 1 else geom, jnp.asarray(u),
                                                                 *solve_args, *tols, jnp.ones_like(u), max_steps))
            if passes > 1:
                # The floored pass can walk σt onto the plateau σt → 0, where the model no
                # longer depends on log σt and no later pass leaves it (lowfat milk at 0.3 ml,
                # 96×96, channel G: σt 4e-9, χ² 11 above the optimum at 1.7e-4 that a start
                # from there finds): such a channel starts the next pass from its start again.
                # So does one it sent past any measurable extinction (a swapped pair, the clear
                # water as the measurement: σt 2e26 /mm, where the Jacobian is NaN).
                lost = (u[:, 0] < u_start[:, 0] - np.log(COLLAPSED_SIGMA_T)) | _unmeasurable(u, path_max)
                u = np.where(lost[:, None], u_start, u)
            q = u_to_q(u)
            model, t = _model_at(problem, q)
            continue
        # From the previous pass's optimum: Gauss–Newton to a twentieth of a standard
        # deviation, unless it fails or ends with a larger loss than it started from
        # (then Levenberg–Marquardt, from where it began).
        sample_args = (m, jnp.asarray(np.where(keep[None], w, 0.0))) + solve_args[2:]
        scale = jnp.asarray(_std_u(geom_sample, u, sample_args, w))
        polish = (jnp.asarray(0.0), jnp.asarray(POLISH_TOL), scale, 16)
        loss_start = _loss_of(problem, model, w, q)
        if k == 1:
            # The floored pass can leave u hundreds of standard deviations from this pass's
            # optimum: Gauss–Newton on the sample first, at a fraction of the cost.
            u_s, ok_s, steps_s = (np.asarray(a) for a in _solve(geom_sample, jnp.asarray(u), *sample_args, *polish,
                                                                polish=True))
            ok_s = ok_s & np.all(np.isfinite(u_s), axis=1)
            u_s = np.where(ok_s[:, None], u_s, u)
        else:
            u_s = u
        if k == 1 and keep.all():
            # The sample was the whole image (at most SAMPLE_PIXELS): its polish was this one.
            u_gn, ok_gn, steps_gn = u_s, ok_s, steps_s
        else:
            u_gn, ok_gn, steps_gn = (np.asarray(a) for a in _solve(geom, jnp.asarray(u_s), *solve_args, *polish,
                                                                   polish=True))
        ok_gn = ok_gn & np.all(np.isfinite(u_gn), axis=1)
        q_gn = u_to_q(np.where(ok_gn[:, None], u_gn, u))
        model_gn, t_gn = _model_at(problem, q_gn)
        # A loss that rose by more than a tiny fraction of one unit of χ² (the float32
        # renderer's rounding moves the loss by ~10⁻⁸ of itself).
        ok_gn = ok_gn & (_loss_of(problem, model_gn, w, q_gn) <= loss_start * (1 + 1e-7) + 1e-3)
        if not ok_gn.all():
            # Levenberg–Marquardt for the channels Gauss–Newton failed (e.g. singular where the
            # first pass left σt near 0, its log's column of the Jacobian vanishing); the others
            # start at their optimum, where it stops in a few steps (the channels run one after
            # another), and keep Gauss–Newton's.
            start = np.where(ok_gn[:, None], u_gn, u)
            u_lm, ok_lm, steps_lm = (np.asarray(a) for a in _solve(geom, jnp.asarray(start), *solve_args, *tols,
                                                                   jnp.ones_like(u), max_steps))
            u_gn = np.where(ok_gn[:, None], u_gn, u_lm)
            steps_gn = np.where(ok_gn, steps_gn, steps_gn + steps_lm)
            ok_gn = ok_gn | ok_lm
            q_gn = u_to_q(u_gn)
            model_gn, t_gn = _model_at(problem, q_gn)
        # A channel the solvers carried past any measurable extinction (the bulb dimmed by
        # e^−MAX_OPTICAL_DEPTH, or a non-finite u: a swapped pair walked σt to 1e21 /mm, where
        # the Jacobian is NaN) keeps this pass's start and is reported not converged.
        lost = _unmeasurable(u_gn, path_max)
        if lost.any():
            u_gn = np.where(lost[:, None], u, u_gn)
            ok_gn = ok_gn & ~lost
            q_gn = u_to_q(u_gn)
            model_gn, t_gn = _model_at(problem, q_gn)
        u, q, converged, steps, model, t = u_gn, q_gn, ok_gn, steps_gn, model_gn, t_gn
    res, jac = (np.asarray(a) for a in _jacobian_physical(geom, jnp.asarray(q), m, jnp.asarray(w), r, path, ll, ps))
    n_pix = problem.mask.sum(axis=1)
    chi2 = np.sum(res[:, :-N_PRIORS] ** 2, axis=1)
    chi2_red = chi2 / np.maximum(n_pix - N_PARAMS, 1)
    hess_data = np.einsum("cpi,cpj->cij", jac[:, :-N_PRIORS], jac[:, :-N_PRIORS])
    hess_prior = np.einsum("cpi,cpj->cij", jac[:, -N_PRIORS:], jac[:, -N_PRIORS:])
    cov_u = np.linalg.pinv(hess_data + hess_prior)
    # Only the data's part is scaled: the prior on L is what it is.
    birge = np.maximum(chi2_red, 1.0)[:, None, None]
    cov = np.linalg.pinv(hess_data / birge + hess_prior)
    chi2_stated = _reduced_chi2(problem, model, stated_variance(problem, model, t))
    return LsqResult(theta=u, q=q, cov=cov, cov_unscaled=cov_u, chi2=chi2, n_pixels=n_pix, chi2_reduced=chi2_red,
                     converged=np.asarray(converged), steps=np.asarray(steps), model=model, weights=w,
                     q0=q0, excess_noise=excess, chi2_reduced_stated=chi2_stated)


def physical_std(cov: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(C, 3) standard deviations of σs, σt = σa + σs and g from a covariance (C, 5, 5) of
    q = (σa, σs, atanh g, ...) at q (C, 5), to first order."""
    std_s = np.sqrt(cov[:, 1, 1])
    std_t = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1] + 2 * cov[:, 0, 1], 0.0))
    std_g = (1 - np.tanh(q[:, 2]) ** 2) * np.sqrt(cov[:, 2, 2])
    return np.stack([std_s, std_t, std_g], axis=-1)


def laplace_draws(q: np.ndarray, cov: np.ndarray, n: int = 20000, seed: int = 0, truncate: bool = True) -> np.ndarray:
    """Draws of q from N(q̂, cov), truncated to σa ≥ 0, σs > 0 (the priors' support, for
    starting MCMC walkers), or with ``truncate=False`` to σs > 0 and σt > 0 only (the
    sampling distribution of the unconstrained estimator, whose intervals are calibrated)."""
    rng = np.random.default_rng(seed)
    out = np.empty((0, q.shape[-1]))
    for _ in range(50):
        x = rng.multivariate_normal(q, cov, size=2 * n, method="eigh")
        keep = (x[:, 1] > 0) & ((x[:, 0] >= 0) if truncate else (x[:, 0] + x[:, 1] > 0))
        x = x[keep]
        out = np.concatenate([out, x])
        if len(out) >= n:
            break
    if len(out) == 0:
        out = q[None]
    return out[:n]


def summarize_q(draws: np.ndarray, point: np.ndarray | None = None) -> dict:
    """value/std/ci90 of σa, σs, σt, g from draws of q = (σa, σs, atanh g, log L, κ); the value is
    the draws' median, or ``point`` when given.

    Draws and point may have σa < 0 (the unconstrained estimator of ``fit_least_squares``): σt's
    summary keeps them (σt = σa + σs is then unbiased and its interval calibrated), while
    σa's value and interval are clipped at 0 — a clipped interval holds a non-negative
    truth exactly as often as the unclipped one.
    """
    out = summarize_draws(np.stack([draws[:, 0], draws[:, 1], np.tanh(draws[:, 2])], axis=-1))
    if point is not None:
        at = {"sigma_a": float(point[0]), "sigma_s": float(point[1]), "sigma_t": float(point[0] + point[1]),
              "g": float(np.tanh(point[2]))}
        for key, value in at.items():
            out[key]["value"] = value
    sa = out["sigma_a"]
    sa["value"] = max(sa["value"], 0.0)
    if point is None and np.all(draws[:, 0] >= 0):
        # Posterior draws under σa ≥ 0 (MCMC): the shortest 90 % interval, which reaches
        # down to 0 when the posterior piles up there.
        sa["ci90"] = shortest_interval(draws[:, 0])
    else:
        sa["ci90"] = [max(sa["ci90"][0], 0.0), max(sa["ci90"][1], 0.0)]
    return out
