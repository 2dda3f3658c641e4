"""The fit beyond single scattering: the model corrected by Monte Carlo, iterated.

At the concentrations that give a bright glow, light that scattered more than once adds
10–100 % to the single-scattered glow (issue 7; Narasimhan et al. 2006 dilute until it
does not, which weakens the glow until noise and stray light win). The correction here
keeps the fast single-scattering model and multiplies its glow by the ratio that an
independent Monte Carlo renderer with all orders of scattering finds at the current
estimate:

    measurement ≈ T · reference + c(x) · σs · L · Ĝ(σt e^κ, g),
    c(x) = [glow, all orders](x) / [glow, single scattering](x),

both from the same Monte Carlo paths (data_synthetic.montecarlo keeps the single-
scattering part of every path), so that their ratio has far less noise than either,
smoothed over a few pixels (a ratio of local sums) and rendered at about ``size`` pixels
across, then interpolated to the image. Since c multiplies the glow, the corrected
residual equals the single-scattering residual of a transformed problem — measurement,
reference and their standard deviations divided by c — so the least-squares solver,
its Laplace approximation and the sampler apply unchanged (``corrected_problem``).

The loop (a fixed-point iteration; Monte Carlo corrections of this kind converge in a
few steps because c changes slowly with the parameters): fit, render c at the estimate,
refit, until σs, σt and g move by less than ``tol`` of their standard deviations, at most
``max_iterations`` times.

Monte Carlo noise of c reaches the estimates: c is rendered as two independent halves
(seeds), and the fits with each half alone differ by q_a − q_b, whose covariance is
four times that of the estimate with both (each half has twice the variance). Their
outer product / 4 is added to the Laplace covariance — a one-sample estimate of a
covariance, noisy but unbiased, reported separately as ``mc_std``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from model import Medium
from model.scene import with_resolution

from .lsq import LsqResult, fit_least_squares
from .problem import FitProblem

__all__ = ["MsCorrection", "ms_factor", "corrected_problem", "fit_with_ms_correction"]


@dataclass
class MsCorrection:
    lsq: LsqResult  # the corrected fit, in the units of the original problem (model, weights)
    problem: FitProblem  # the transformed problem it solved, and its fit there (for MCMC)
    lsq_problem: LsqResult
    factor: np.ndarray  # (C, P) c(x), all orders over single scattering
    iterations: int
    converged: bool
    history: list  # per iteration: (C, 5) q
    moved: list  # per iteration: largest move of σs, σt, g in standard deviations
    ms_fraction: dict  # channel -> glow share multiple scattering adds at the final estimate
    mc_std: np.ndarray  # (C, 5) standard deviation of q due to the correction's Monte Carlo noise
    seconds: float


def medium_at(q: np.ndarray) -> Medium:
    """The HG medium of an estimate q (C, 5); σa below 0 rendered as 0."""
    return Medium.hg(np.maximum(q[:, 0], 0.0), q[:, 1], np.tanh(q[:, 2]))


def _box_sum(img: np.ndarray, window: float) -> np.ndarray:
    """A Gaussian-weighted local sum of std ``window`` pixels."""
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(img, sigma=window, mode="nearest")


def ms_factor(problem: FitProblem, q: np.ndarray, spp: int = 256, size: int = 96, seed: int = 0,
              window: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """c(x) at the estimate q: (combined, half a, half b) (C, P) each, and the glow share
    that multiple scattering adds (channel -> float).

    Monte Carlo with all orders at about ``size`` pixels across, ``spp`` paths per pixel
    in two halves of independent seeds; per half, c = Σ_window glow / Σ_window single (a
    ratio of ``window`` × ``window`` local sums), bilinear to the image's pixels; 1 where
    nothing scattered."""
    from skimage.transform import resize

    from data_synthetic.montecarlo import MCSettings, render_mc

    scene = problem.scene
    width, height = scene.camera.resolution
    k = max(width, height) / size
    small = with_resolution(scene, (max(int(round(width / k)), 8), max(int(round(height / k)), 8)))
    medium = medium_at(q)
    radiance = np.exp(q[:, 3])
    halves, sums = [], []
    for h in range(2):
        mc = render_mc(small, medium, radiance, MCSettings(spp=max(spp // 2, 1), seed=seed + h, progress=False))
        glow, single = np.asarray(mc.glow, float), np.asarray(mc.single, float)
        sums.append((glow, single))
        halves.append(_ratio(glow, single, window))
    both = _ratio(sums[0][0] + sums[1][0], sums[0][1] + sums[1][1], window)
    h, w = problem.shape

    def to_image(c):
        up = resize(c, (h, w, c.shape[-1]), order=1, mode="edge", anti_aliasing=False)
        return np.moveaxis(up, -1, 0).reshape(c.shape[-1], -1)

    glow_all = sums[0][0].sum(axis=(0, 1)) + sums[1][0].sum(axis=(0, 1))
    glow_single = sums[0][1].sum(axis=(0, 1)) + sums[1][1].sum(axis=(0, 1))
    share = {ch: float(glow_all[i] / glow_single[i] - 1.0) if glow_single[i] > 0 else None
             for i, ch in enumerate(problem.channels)}
    return to_image(both), to_image(halves[0]), to_image(halves[1]), share


def _ratio(glow: np.ndarray, single: np.ndarray, window: float) -> np.ndarray:
    num = np.stack([_box_sum(glow[..., c], window) for c in range(glow.shape[-1])], axis=-1)
    den = np.stack([_box_sum(single[..., c], window) for c in range(glow.shape[-1])], axis=-1)
    top = np.max(den, axis=(0, 1), keepdims=True)
    ok = den > 1e-6 * top  # where single scattering reached the pixel at all
    # A ratio from paths that barely reached a pixel is noise: bounded to what multiple
    # scattering can do in a dilute tank (a tenfold glow is far outside this method).
    return np.where(ok, np.clip(num / np.where(ok, den, 1.0), 0.5, 10.0), 1.0)


def corrected_problem(problem: FitProblem, factor: np.ndarray, sigma_s: np.ndarray) -> FitProblem:
    """The problem whose model multiplies the glow by 1 + σs·e, e = (c − 1) / σs₀: the
    correction c rendered at σs₀, scaled with σs to first order (double scattering, the
    bulk of it in a dilute tank, grows as σs² against single scattering's σs). A factor
    frozen at σs₀ instead feeds back — a larger σs renders a larger correction, which the
    next fit reads as a still larger σs — and the iteration ran away (σs +40–60 %)."""
    excess = (np.asarray(factor, float) - 1.0) / np.asarray(sigma_s, float)[:, None]
    return dataclasses.replace(problem, ms_excess=excess)


def _moved(q_new: np.ndarray, q_old: np.ndarray, cov: np.ndarray) -> float:
    """Largest change of σs, σt and g between two estimates, in standard deviations."""
    g_new, g_old = np.tanh(q_new[:, 2]), np.tanh(q_old[:, 2])
    dg_dq = 1 - g_new**2
    std_s = np.sqrt(cov[:, 1, 1])
    std_t = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1] + 2 * cov[:, 0, 1], 1e-300))
    std_g = dg_dq * np.sqrt(cov[:, 2, 2])
    moves = [np.abs(q_new[:, 1] - q_old[:, 1]) / std_s,
             np.abs(q_new[:, 0] + q_new[:, 1] - q_old[:, 0] - q_old[:, 1]) / std_t,
             np.abs(g_new - g_old) / std_g]
    return float(np.max(moves))


def fit_with_ms_correction(problem: FitProblem, lsq: LsqResult | None = None, spp: int = 256, size: int = 96,
                           max_iterations: int = 5, tol: float = 0.1, seed: int = 0, progress=None,
                           window: float = 3.0) -> MsCorrection:
    """Fit with the glow corrected for multiple scattering by Monte Carlo, iterated to a
    fixed point (module docstring). ``lsq``: the single-scattering fit to start from.
    ``progress``: called with a one-line status before each Monte Carlo render."""
    import time

    start = time.perf_counter()
    lsq = fit_least_squares(problem) if lsq is None else lsq
    history, moved = [lsq.q], []
    converged = False
    factor = halves = share = None
    fixed = problem
    it = 0
    for it in range(1, max_iterations + 1):
        if progress is not None:
            progress(f"multiple scattering: Monte Carlo correction {it} of at most {max_iterations}")
        factor, fa, fb, share = ms_factor(problem, lsq.q, spp=spp, size=size, seed=seed + 2 * it, window=window)
        halves = (fa, fb)
        fixed = corrected_problem(problem, factor, lsq.q[:, 1])
        sigma_s0 = lsq.q[:, 1]
        new = fit_least_squares(fixed)
        moved.append(_moved(new.q, lsq.q, new.cov))
        history.append(new.q)
        lsq = new
        if moved[-1] < tol:
            converged = True
            break
    # Monte Carlo noise of the last correction, from its two halves.
    qa = fit_least_squares(corrected_problem(problem, halves[0], sigma_s0)).q
    qb = fit_least_squares(corrected_problem(problem, halves[1], sigma_s0)).q
    d = qa - qb
    cov_mc = np.einsum("ci,cj->cij", d, d) / 4.0
    lsq = dataclasses.replace(lsq, cov=lsq.cov + cov_mc, cov_unscaled=lsq.cov_unscaled + cov_mc)
    return MsCorrection(lsq=lsq, problem=fixed, lsq_problem=lsq, factor=factor,
                        iterations=it,
                        converged=converged, history=history, moved=moved, ms_fraction=share,
                        mc_std=np.sqrt(np.einsum("cii->ci", cov_mc)), seconds=time.perf_counter() - start)
