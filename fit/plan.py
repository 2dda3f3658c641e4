"""How much material to add: the dilution that measures a medium best in a given tank.

Two errors pull in opposite directions (Narasimhan et al. 2006, §3; issue 7). Too little
material and the glow is faint: the estimates' statistical error, the Cramér–Rao bound
from the Fisher information of the model (the fit's own Jacobian, fit.lsq), grows as the
glow weakens; in a dilute medium σt rests on the bulb's small attenuation and its std is
the first to grow. Too much and multiple scattering adds to the glow a share m(v) that
grows with the amount v. The plan minimises the expected relative error of σs, σt and
1 − g (g's std over 1 − g: a forward medium's g pins its reduced scattering σs(1 − g) to
that accuracy), worst channel, over a logarithmic grid of amounts, and reports where m
crosses 5 % (the fit's warning) and the exposure bracket.

Planned for a single-scattering fit (``fit="single"``) the error of each is its Cramér–Rao
std with the bias multiple scattering leaves on top, √(std(v)² + (β m(v))²), β from
``RESIDUAL_BIAS``: 1 for σs (17–21 % low at m = 22–26 %, benchmarks/RESULTS.md, "Beyond
single scattering") and 0.07 for σt (measured by the bulb's attenuation: within 0.2–1.6 %
there). m(v) comes from the caller (a Monte Carlo renderer: fit/ does not import one) at a
few amounts, interpolated in log–log. Lowfat milk gets 0.86 ml (4–7 % multiple scattering),
where the bulb's attenuation is 6–8 %: rendered and fitted, σt came out 0 in one channel.

Planned for the corrected fit (``fit="corrected"``, the default; `dilumen fit
--multiple-scattering correct`) the error is the std that fit would report
(``expected_std_corrected``): at every amount a correction is rendered at the truth (the
caller's renderer), the photo is the corrected model there, and the corrected problem — in
the regime the fit would take, the dominant one where the share passes 50 % (fit.multiple),
with κ = 0 as the fit holds it — gives the photo's part of the covariance (its Laplace
covariance on a noiseless photo, with the fit's 1 % model-error floor in its weights), the
correction's Monte Carlo part scaled to the fit's own paths, both carried through the fixed
point as the fit carries them. No bias is charged on top (``RESIDUAL_BIAS``) up to
``CORRECTED_MS_MAX``, 304 % (regular milk's B), the largest share the correction was shown
at; beyond, the single-scattering fit's bias is, so the plan does not recommend what was not
shown. The correction's Monte Carlo part is the larger wherever the share is above a few
per cent, and left out (before stop 29) it made the plan recommend 2.68 ml of lowfat milk,
which rendered and fitted gave 1.9 % / 1.9 % against 0.8 % / 0.7 % at the published 16 ml.

Photographs from a renderer (``photo_spp``, `dilumen plan --photo-spp`) carry their render's
noise besides the camera's, and where multiple scattering is strong that is most of it: at
8192 paths per pixel and 64×64, a pixel's variance about the tank's mirror images is 6× the
camera's for espresso at 8 ml, 40× at 18.5 ml and 45–150× for lowfat milk at 16–18 ml.
``render_noise`` adds the variance of a render of that many paths (the spread of batches,
per ring about the bulb's image) to the photo's.

The grid and its finalists. A grid row's Monte Carlo std rests on the spread of 8 batches of
``spp`` paths (128 by default): 7 degrees of freedom, so one row is a noisy draw, and the least
of sixteen noisy draws is biased low (the winner's curse); 128 paths also miss the heavy tail
of the render noise far from the bulb, so the grid rates strong multiple scattering too well
(espresso at 18.5 ml: 0.92–1.08 % at 128 paths over three seeds, 1.15–1.21 % at 1024 paths in 32
batches; at 8 ml 1.03–1.58 % and 1.31–1.36 %). So the ``refine`` best rows and the published
amount are planned again from ``refine_spp`` paths in ``refine_batches`` batches, then every
row that still promises less than the best finalist, and the best finalist is recommended
(``plan_dilution``). Before stop 36 the grid's best was recommended: 18.5 ml of espresso
(expected σs / σt 0.84 / 0.60 %), which, rendered and fitted, was less accurate than the
published 8 ml in σs and g once the fit held κ = 0 (rms 1.1 % / 0.6 % / 0.0015 against
0.6 % / 1.2 % / 0.0008).
Since, with photographs of 8192 paths (benchmarks/RESULTS.md, "`dilumen plan` against the
published dilution"), espresso gets 8.67 ml (expected 1.25 % in the plan's measure, against
1.41 % at 8 ml); six photographs of each, fitted: 1.31 % against 1.70 % (rms σs / σt / g
0.9 % / 0.9 % / 0.0011 against 0.7 % / 1.1 % / 0.0009). Lowfat milk gets 8.39 ml (1.60 %,
against 2.26 % at 16 ml); four photographs of each, fitted: 2.01 % against 1.97 % (rms
1.5 % / 1.1 % / 0.0013 against 1.3 % / 1.2 % / 0.0010), a tie, and the plan's expected errors
there off by +26 and −13 %. Planned for the fit of stop 41 (late corrections of 32 and 64
batches), still 8.39 ml (1.31 % against 1.70 %); six photographs of each: 2.94 % against
2.00 % (rms 1.1 % / 1.1 % / 0.0012 against 0.9 % / 0.9 % / 0.0014), again not told apart,
and R's expected std of σs 1.21 % against the 1.71 % the fits report (1.42 and 1.65 % at
16 ml): the fits scale their covariance by the reduced χ² left after the reweighting, 1.5–1.9
in R at 8.39 ml, 1.1–1.7 at 16 ml, and the plan, fitting a noiseless photograph, takes it as 1. At these amounts the optimum is flat (espresso's
finalists at 8–27 ml expect 1.25–1.65 %).

Noise model of the photographs: an HDR merge of a bracket spaced by 2 stops exposes
every pixel in some frame to between a quarter and all of the sensor's full well, so its
relative variance is about 1 / N, N the electrons collected in that frame (``electrons``,
by default 20 000: half the well of a typical 40 000-electron sensor), whatever its
level. The bracket: from the exposure that just fills the well at the bulb to the one
that fills it at the faintest glow worth fitting (the 5th percentile over the tank).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np

from model import Medium, Scene, prepare_render, render_components
from model.bundle import Bundle

from .lsq import _jacobian_physical, _model_at, fit_least_squares, physical_std, stated_variance
from .multiple import (MsSettings, RenderAllOrders, _render_batches, _ring_means, _start, corrected_problem,
                       dominant_correction, dominant_pool_of, dominant_settings, fixed_point_gain, mc_covariance,
                       render_correction, through_fixed_point)
from .problem import _flat, build_problem

__all__ = ["PlanRow", "Plan", "CorrectedExpectation", "expected_std", "expected_std_corrected", "plan_dilution",
           "render_noise", "worst_relative_error", "MS_LIMIT", "RESIDUAL_BIAS", "CORRECTED_MS_MAX"]

MS_LIMIT = 0.05  # the share of multiple scattering above which the fit warns
STOPS_PER_FRAME = 2.0
# The bias of σs and of σt left per unit of the multiple-scattering share by each fit, on
# top of its std (module docstring)
RESIDUAL_BIAS = {"single": (1.0, 0.07), "corrected": (0.0, 0.0)}
CORRECTED_MS_MAX = 3.0  # the largest share at which the correction was shown to hold (regular milk's B, 304 %)

# (scene, medium) → (C,) share that multiple scattering adds to the glow
MultipleShare = Callable[[Scene, Medium], np.ndarray]


@dataclass
class PlanRow:
    volume_ml: float
    sigma_t: np.ndarray  # (C,) in the tank, 1/mm
    std: dict  # "sigma_s", "sigma_t", "g": (C,) expected std (relative for σs, σt; absolute for g)
    multiple_scattering: np.ndarray  # (C,)
    error: float  # expected relative error of σs, σt and 1 − g, worst channel (module docstring)
    frames: int  # exposures at 2-stop spacing that cover the photo's range
    dynamic_range: float  # bulb over faintest fitted glow
    dominant: bool = False  # the corrected fit would take the regime of dominant multiple scattering
    spp: int | None = None  # paths per pixel of the correction its stds come from (corrected plans)
    refined: bool = False  # re-planned with more paths as a finalist (``plan_dilution``'s ``refine``)


@dataclass
class Plan:
    rows: list
    best: PlanRow
    ms_limit_ml: float | None  # the largest amount on the grid with multiple scattering ≤ MS_LIMIT
    total_ml: float
    electrons: float
    fit: str  # the fit it plans for: a key of RESIDUAL_BIAS
    published: PlanRow | None = None  # the row of the published amount, when given
    photo_spp: int | None = None  # paths per pixel of the synthetic photographs planned for (None: a camera)


def worst_relative_error(sigma_s: np.ndarray, sigma_t: np.ndarray, g: np.ndarray, g_natural: np.ndarray) -> float:
    """The plan's measure of errors (C,) each: σs's and σt's relative, g's absolute over
    1 − |g| of the medium's ``g_natural`` (a strongly forward medium's g pins its reduced
    scattering σs(1 − g) only to the relative accuracy of 1 − g), the worst of the three and
    of the channels."""
    one_minus_g = np.maximum(1.0 - np.abs(np.asarray(g_natural, float)), 1e-3)
    return float(np.max(np.maximum.reduce([np.asarray(sigma_s), np.asarray(sigma_t), np.asarray(g) / one_minus_g])))


def _photos(scene: Scene, geom, medium: Medium, electrons: float, radiance: float = 1.0):
    """Noise-model bundles (reference, measurement) of the model's photos."""
    c = medium.n_channels
    clear = Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c))
    out = []
    for m in (clear, medium):
        glow, bulb = render_components(geom, m, radiance)
        img = np.asarray(glow, np.float64) + np.asarray(bulb, np.float64)
        top = np.max(img, axis=(0, 1), keepdims=True)
        # relative variance 1/N per pixel, and a floor for pixels that see nothing
        var = img**2 / electrons + (1e-9 * top) ** 2
        out.append(Bundle(radiance=img, variance=var, channels=tuple(scene.channels)))
    return out


def _truth_q(problem, medium: Medium) -> np.ndarray:
    """q (C, 5) of ``medium`` with the problem's own log L and κ = 0."""
    return np.stack([np.asarray(medium.sigma_a, float), np.asarray(medium.sigma_s, float),
                     np.arctanh(np.asarray(medium.g, float)), problem.log_source, np.zeros(problem.n_channels)], axis=-1)


def _planned_problem(scene: Scene, medium: Medium, electrons: float, geom=None, model_error: float = 0.0):
    """The single-scattering problem of the noise model's photos of ``medium`` and its q at
    the truth, with the fit's relative model-error floor (`dilumen fit --model-error`)."""
    geom = prepare_render(scene) if geom is None else geom
    ref, meas = _photos(scene, geom, medium, electrons)
    problem = build_problem(scene, meas, ref, geom=geom, model_error=model_error)
    return problem, _truth_q(problem, medium)


def render_noise(scene: Scene, medium: Medium, render: RenderAllOrders, glow: np.ndarray, photo_spp: int,
                 spp: int = 128, batches: int = 8, seed: int = 0, rings: np.ndarray | None = None) -> np.ndarray:
    """(C, P) variance per pixel that a Monte Carlo render of ``photo_spp`` paths per pixel
    adds to a photograph whose glow is ``glow`` (C, P): synthetic photographs (`dilumen
    synth`), whose render noise, not the camera's, is most of their noise where multiple
    scattering is strong (module docstring).

    ``batches`` runs of ``spp / batches`` paths of ``medium`` with all orders (``render``,
    without the derivative tallies) give each pixel's variance over runs, scaled to
    ``photo_spp``; its relative variance, Var(M) / M̄², is taken per ring about the bulb's
    image (``rings`` (P,): the ring means of Var and of M̄, as ``MsCorrection.model_variance``
    does) or, without, per pixel, and carried to ``glow``."""
    c = medium.n_channels
    per_batch = max(1, spp // batches)
    runs = _render_batches(render, scene, medium, np.ones(c), per_batch, [seed + b for b in range(batches)],
                           plain=batches)
    m = np.stack([_flat(r[0]) for r in runs])  # (B, C, P)
    var = np.var(m, axis=0, ddof=1) * per_batch / photo_spp
    mean = np.mean(m, axis=0)
    if rings is not None:
        use = np.ones_like(mean, bool)
        var, mean = _ring_means(var, rings, use), _ring_means(mean, rings, use)
    rel = np.divide(var, mean**2, out=np.zeros_like(var), where=mean > 0)
    return glow**2 * rel


def _relative(cov: np.ndarray, q: np.ndarray) -> dict:
    phys = physical_std(cov, q)
    return {"sigma_s": phys[:, 0] / q[:, 1], "sigma_t": phys[:, 1] / (q[:, 0] + q[:, 1]), "g": phys[:, 2]}


def _transmittance(problem, sigma_t: np.ndarray) -> np.ndarray:
    """(C, P) exp(−σt L) along every pixel's water path L: the bulb's share of the photo."""
    return np.exp(-np.asarray(sigma_t)[:, None] * problem.path[None])


def _dynamic_range(problem, photo: np.ndarray, sigma_t: np.ndarray) -> float:
    """Bulb over the 5th percentile of the glow in the tank, worst channel."""
    glow = photo - _transmittance(problem, sigma_t) * problem.reference
    inside = problem.mask & ~problem.near_bulb[None]
    faint = np.array([np.percentile(glow[i][inside[i]], 5) if inside[i].any() else np.nan
                      for i in range(problem.n_channels)])
    return float(np.nanmax(np.max(photo, axis=1) / np.maximum(faint, 1e-300)))


def expected_std(scene: Scene, medium: Medium, electrons: float = 20000.0, geom=None,
                 model_error: float = 0.01) -> tuple[dict, float]:
    """The Cramér–Rao standard deviations of σs, σt (relative) and g (absolute), (C,) each,
    of the single-scattering fit of photos of ``medium`` with the HDR noise model above, and
    the photo's dynamic range (bulb over the 5th percentile of the glow in the tank)."""
    problem, q = _planned_problem(scene, medium, electrons, geom, model_error)
    var = stated_variance(problem, problem.measurement, _transmittance(problem, q[:, 0] + q[:, 1]))
    w = np.where(problem.mask, 1.0 / np.sqrt(var), 0.0)
    _, jac = _jacobian_physical(problem.geom, jnp.asarray(q), jnp.asarray(problem.measurement), jnp.asarray(w),
                                tuple(jnp.asarray(a) for a in problem.reference_terms), jnp.asarray(problem.path),
                                jnp.asarray(problem.log_source), jnp.asarray(problem.prior_std))
    jac = np.asarray(jac)
    cov = np.linalg.pinv(np.einsum("cpi,cpj->cij", jac, jac))
    return _relative(cov, q), _dynamic_range(problem, problem.measurement, q[:, 0] + q[:, 1])


@dataclass
class CorrectedExpectation:
    """What the corrected fit (fit.multiple) is expected to give for photos of one medium."""

    std: dict  # "sigma_s", "sigma_t" (relative), "g" (absolute): (C,) each, data and Monte Carlo
    data_std: dict  # the same from the photo's noise alone
    multiple_scattering: np.ndarray  # (C,) the share multiple scattering adds to the glow
    dominant: bool  # whether the fit would take the regime of dominant multiple scattering
    dynamic_range: float
    fit_spp: int  # paths per pixel of the fit's final map that the Monte Carlo std assumes


def expected_std_corrected(scene: Scene, medium: Medium, render: RenderAllOrders,
                           settings: MsSettings = MsSettings(), electrons: float = 20000.0, geom=None,
                           spp: int = 128, seed: int = 0, photo_spp: int | None = None,
                           model_error: float = 0.01, batches: int = 8) -> CorrectedExpectation:
    """The standard deviations the corrected fit (``fit.multiple.fit_with_ms_correction``
    with ``settings``) reports at its fixed point, for photos of ``medium`` with all orders.

    One correction of ``spp`` paths per pixel (``batches`` batches, with the derivative tallies) is
    rendered at the medium; the photo is the corrected model there (the glow with all
    orders), noisy as the module docstring says; the corrected problem is fitted from the
    truth (noiseless: it stays there) in the regime the fit would choose (its share above
    ``settings.dominant_above``: ``dominant_settings``). Its Laplace covariance is the
    photo's part; ``mc_covariance`` scaled from ``spp`` to the paths of the fit's final map
    (``settings.spp``; in the dominant regime the pool of ``fit.multiple.dominant_pool_of``
    batches, 96 by default, or the schedule's last correction if that is more) the
    correction's; both through the fixed point (``through_fixed_point``), as the fit reports
    them. The fit's regime is the one its corrections would choose at the truth (a
    correction's own share above ``dominant_above`` switches it, fit.multiple). Lowfat milk at
    16 ml (64×64): σs's std 0.09–0.14 % from the photo, 0.3–0.6 % with the Monte Carlo part;
    the fits of Monte Carlo photographs report more (module docstring). ``photo_spp``: the
    photo is a Monte Carlo render of that many paths per pixel, whose noise
    (``render_noise``) joins the camera's; ``model_error`` the fit's relative floor."""
    problem, q = _planned_problem(scene, medium, electrons, geom, model_error)
    # the default model's slopes (the excess scaled with σs) and, beside, the tallies' in rings
    look = dataclasses.replace(settings, spp=spp, batches=min(batches, spp), derivatives=False)
    correction = render_correction(problem, q, render, look, seed=seed)
    share = np.nan_to_num(np.asarray(correction.share, float))
    dominant = settings.dominant_above is not None and bool(np.any(share > settings.dominant_above))
    this = dominant_settings(settings) if dominant else settings
    fit_spp = settings.spp
    if dominant:
        if correction.tally_slopes is None:
            raise ValueError("the plan where multiple scattering dominates needs a renderer that returns the "
                             "derivative tallies (data_synthetic.montecarlo.render_glow_orders with tallies=True)")
        correction = dataclasses.replace(correction, slopes=correction.tally_slopes)
        # the final map pools at least ``dominant_pool_of`` batches (a converged fit's next
        # correction completes it, fit.multiple.completing_pool), or the last correction's
        last = dominant_correction(settings, len(settings.dominant_batches))
        fit_spp = last.spp // last.batches * max(last.batches, dominant_pool_of(settings))
    scale = spp / fit_spp  # the fit's map has this much less Monte Carlo variance
    fixed = corrected_problem(problem, correction, this.weigh_noise, this.kappa_std, this.absorption_floor)
    if fixed.var_model is not None:
        fixed = dataclasses.replace(fixed, var_model=fixed.var_model * scale)
    photo, _ = _model_at(fixed, q)
    top = np.max(photo, axis=1, keepdims=True)
    var = photo**2 / electrons + (1e-9 * top) ** 2
    if photo_spp is not None:
        glow = photo - _transmittance(fixed, q[:, 0] + q[:, 1]) * fixed.reference
        var = var + render_noise(scene, medium, render, np.maximum(glow, 0.0), photo_spp, spp=spp, seed=seed + 7919,
                                 rings=correction.rings, batches=min(batches, spp))
    fixed = dataclasses.replace(fixed, measurement=np.where(fixed.mask, photo, 0.0),
                                var_measurement=np.where(fixed.mask, var, np.inf))
    lsq = fit_least_squares(fixed, q0=_start(q), excess_noise=False)
    cov_mc = mc_covariance(fixed, lsq, correction) * scale
    gain = fixed_point_gain(fixed, lsq, correction)
    cov = through_fixed_point(lsq.cov + cov_mc, gain)
    return CorrectedExpectation(std=_relative(cov, lsq.q), data_std=_relative(through_fixed_point(lsq.cov, gain), lsq.q),
                                multiple_scattering=share, dominant=dominant,
                                dynamic_range=_dynamic_range(fixed, photo, q[:, 0] + q[:, 1]), fit_spp=int(fit_spp))


def plan_dilution(scene: Scene, natural: Medium, ms_share: MultipleShare | None = None, total_ml: float = 23000.0,
                  electrons: float = 20000.0, sigma_t_range=(1e-4, 3e-2), n: int = 16, n_ms: int = 6,
                  fit: str = "corrected", progress: Callable[[str], None] | None = None,
                  render: RenderAllOrders | None = None, settings: MsSettings = MsSettings(), spp: int = 128,
                  seed: int = 0, photo_spp: int | None = None, model_error: float = 0.01,
                  published_ml: float | None = None, refine: int = 3, refine_spp: int | None = 1024,
                  refine_batches: int = 32) -> Plan:
    """The plan for a material of natural coefficients ``natural`` (module docstring), for
    the ``fit`` the measurement will use: "corrected" or "single" (``RESIDUAL_BIAS``).

    The grid spans the tank's σt (largest channel) over ``sigma_t_range`` in ``n`` log
    steps. For "single", ``ms_share`` gives the multiple-scattering share at ``n_ms`` of them
    (interpolated in log–log) and the stds are the single-scattering model's Cramér–Rao
    bounds (``expected_std``). For "corrected", ``render`` renders a correction of ``spp``
    paths per pixel at every amount, and the stds are those the corrected fit with
    ``settings`` would report (``expected_std_corrected``), with the render noise of
    photographs of ``photo_spp`` paths per pixel (synthetic ones; None: a camera's alone)
    and the fit's model-error floor ``model_error``. ``published_ml``, the amount a
    publication used, joins the grid, so that the plan says how it compares
    (``Plan.published``).

    Finalists (corrected plans with ``refine_spp`` above ``spp``): the ``refine`` amounts of
    least expected error on the grid, and the published one, are planned again from
    ``refine_spp`` paths per pixel in ``refine_batches`` batches at other seeds, then every
    grid row whose error is below the best finalist's, the most promising first, until
    none is; the recommendation is the best finalist. A grid row's error is one noisy draw: the Monte
    Carlo part of its std comes from the spread of 8 batches, 7 degrees of freedom, and the
    least of sixteen noisy draws is biased low (the winner's curse); 128 paths also
    under-count the render noise far from the bulb. Espresso at 8 ml, over seeds: 1.03–1.58 %
    at 128 paths in 8 batches (three seeds), 1.26 % at 1024 and at 2048 paths in 8, 1.31–1.36 %
    at 1024 in 32 (three); at 18.5 ml 0.92–1.08 %, 1.61 and 1.66 %, 1.15–1.21 %."""
    if fit not in RESIDUAL_BIAS:
        raise ValueError(f"fit: one of {', '.join(RESIDUAL_BIAS)}, got {fit!r}")
    if fit == "corrected" and render is None:
        raise ValueError("the plan for the corrected fit needs a renderer with all orders (render)")
    if fit == "single" and ms_share is None:
        raise ValueError("the plan for the single-scattering fit needs ms_share")
    if fit == "single" and photo_spp is not None:
        raise ValueError("photo_spp: the render noise of the photographs is planned for the corrected fit only")
    geom = prepare_render(scene)
    sigma_t_nat = float(np.max(np.asarray(natural.sigma_a) + np.asarray(natural.sigma_s)))
    if not sigma_t_nat > 0:
        raise ValueError("the material neither absorbs nor scatters")
    targets = np.geomspace(*sigma_t_range, n)
    volumes = targets / sigma_t_nat * total_ml
    volumes = volumes[volumes < total_ml]
    if published_ml is not None:
        volumes = np.unique(np.append(volumes, float(published_ml)))

    def medium_at(v):
        cfrac = v / total_ml
        return dataclasses.replace(natural, sigma_a=natural.sigma_a * cfrac, sigma_s=natural.sigma_s * cfrac)

    def row(v, std, dyn, m, dominant=False, paths=None, refined=False):
        # The worst of σs, σt and g (a dilute medium pins σt only through the bulb's small
        # attenuation), each with the bias multiple scattering leaves in this fit on top.
        bias_s, bias_t = RESIDUAL_BIAS[fit]
        if fit == "corrected" and np.any(m > CORRECTED_MS_MAX):
            bias_s, bias_t = RESIDUAL_BIAS["single"]
        error = worst_relative_error(np.hypot(std["sigma_s"], bias_s * m), np.hypot(std["sigma_t"], bias_t * m),
                                     std["g"], natural.g)
        frames = int(np.ceil(np.log2(max(dyn, 1.0)) / STOPS_PER_FRAME)) + 1
        med = medium_at(v)
        return PlanRow(volume_ml=float(v), sigma_t=np.asarray(med.sigma_a) + np.asarray(med.sigma_s), std=std,
                       multiple_scattering=m, error=error, frames=frames, dynamic_range=dyn, dominant=dominant,
                       spp=paths, refined=refined)

    def corrected_row(v, paths, at_seed, refined=False, batches=8):
        if progress is not None:
            progress(f"correction and Fisher information at {v:.3g} ml ({paths} paths per pixel"
                     f"{', a finalist' if refined else ''})")
        e = expected_std_corrected(scene, medium_at(v), render, settings, electrons, geom, spp=paths, seed=at_seed,
                                   photo_spp=photo_spp, model_error=model_error, batches=batches)
        return row(v, e.std, e.dynamic_range, np.maximum(e.multiple_scattering, 1e-6), e.dominant, paths, refined)

    if fit == "single":
        at = np.unique(np.linspace(0, len(volumes) - 1, min(n_ms, len(volumes))).round().astype(int))
        shares = []
        for i in at:
            if progress is not None:
                progress(f"multiple scattering at {volumes[i]:.3g} ml (Monte Carlo)")
            shares.append(np.maximum(np.asarray(ms_share(scene, medium_at(volumes[i])), float), 1e-6))
        shares = np.array(shares)  # (n_ms, C)
        log_v = np.log(volumes)
        rows = []
        for k, v in enumerate(volumes):
            if progress is not None:
                progress(f"Fisher information at {v:.3g} ml")
            m = np.exp([np.interp(log_v[k], log_v[at], np.log(shares[:, c])) for c in range(shares.shape[1])])
            std, dyn = expected_std(scene, medium_at(v), electrons, geom, model_error)
            rows.append(row(v, std, dyn, m))
    else:
        rows = [corrected_row(v, spp, seed + 10 * k) for k, v in enumerate(volumes)]
    candidates = rows
    if fit == "corrected" and refine > 0 and refine_spp is not None and refine_spp > spp:
        def finalist(k):  # at seeds the grid's rows did not use
            rows[k] = corrected_row(rows[k].volume_ml, refine_spp, seed + 10 * k + 5, refined=True,
                                    batches=refine_batches)

        first = sorted(range(len(rows)), key=lambda k: rows[k].error)[:refine]
        first += [k for k, r in enumerate(rows) if published_ml is not None and r.volume_ml == float(published_ml)]
        for k in sorted(set(first)):
            finalist(k)
        # The grid rates strong multiple scattering too well (its render noise from 128 paths
        # misses the far rings' heavy tail): until no grid row promises less than the best
        # finalist, the most promising of them becomes a finalist too.
        while True:
            bar = min(r.error for r in rows if r.refined)
            below = [k for k, r in enumerate(rows) if not r.refined and r.error < bar]
            if not below:
                break
            finalist(min(below, key=lambda k: rows[k].error))
        candidates = [r for r in rows if r.refined]
    best = min(candidates, key=lambda r: r.error)
    ok = [r.volume_ml for r in rows if np.all(r.multiple_scattering <= MS_LIMIT)]
    published = next((r for r in rows if published_ml is not None and r.volume_ml == float(published_ml)), None)
    return Plan(rows=rows, best=best, ms_limit_ml=max(ok) if ok else None, total_ml=total_ml, electrons=electrons,
                fit=fit, published=published, photo_spp=photo_spp)
