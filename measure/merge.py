"""Noise-optimal HDR merge with a per-pixel variance.

Sensor noise model (EMVA 1288): a linear signal s (digital numbers above black, or the
linearised code) with mean μ = X·t for radiance X and exposure t has variance

    Var(s) = α μ + β + q (+ κ² μ² for 8-bit encoded frames),

α = 1/K the inverse conversion gain (shot noise), β the read-noise floor, q the
quantisation variance of the code (known from the response) and κ a relative error,
which JPEG's quantised DCT coefficients add. α and β are estimated
from the stack itself: for consecutive frames i, j (r = t_j/t_i) the difference
D = s_j − r s_i has zero mean and E[D²] = α (1 + r) μ_j + β (1 + r²) + 2 κ² μ_j² + q_j + r² q_i,
a linear regression over many pixels.

Merge (Granados, Ajdin, Wand, Theobalt, Seidel & Lensch, "Optimal HDR reconstruction
with linear digital cameras", CVPR 2010): X = Σ w_i s_i/t_i / Σ w_i with inverse-variance
weights w_i = t_i² / Var(s_i), the variance evaluated at the *predicted* signal X·t_i
(iterated), not at the noisy sample, which would bias the estimate; Var(X) = 1/Σ w_i.
Clipped samples are skipped, and so are near-black ones; both decisions use the
spatially smoothed estimate, so that a pixel's own noise does not select its samples.
Pixels clipped even in the shortest frame, or dark in the longest, are invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

__all__ = ["NoiseModel", "estimate_noise", "merge_exposures", "MergeResult", "predicted_rate"]


@dataclass
class NoiseModel:
    alpha: np.ndarray  # (C,) variance per unit of signal (1/gain)
    beta: np.ndarray  # (C,) variance floor (read noise²), signal units²
    kappa: np.ndarray | None = None  # (C,) relative error (compression), or None
    method: str = "frame pairs"

    def variance(self, mu, q):
        """Var(s) for mean signal μ and quantisation variance q (arrays broadcast on channels last)."""
        v = self.alpha * np.maximum(mu, 0.0) + self.beta + q
        if self.kappa is not None:
            v = v + (self.kappa * mu) ** 2
        return v

    def to_dict(self, units: str) -> dict:
        return {"variance_model": "alpha * signal + beta + quantisation" + (
                " + (kappa * signal)^2" if self.kappa is not None else ""), "units": units, "method": self.method,
                "alpha": self.alpha.tolist(), "beta": self.beta.tolist(),
                "kappa": None if self.kappa is None else self.kappa.tolist(),
                "gain_electrons_per_unit": [1 / a if a > 0 else None for a in self.alpha.tolist()],
                "read_noise_units": np.sqrt(self.beta).tolist()}


def _binned_regression(z, xs, y, bins=60):
    """Non-negative least squares y ≈ Σ c_k x_k on bin means, the bins of equal count in the
    instrument z, the regressors averaged within each bin (instrumental variables)."""
    from scipy.optimize import nnls

    order = np.argsort(z)
    groups = np.array_split(order, min(bins, max(order.size // 20, 1)))
    X = np.array([[x[g].mean() for x in xs] for g in groups])
    Y = np.array([y[g].mean() for g in groups])
    # Each bin mean of χ²-like values has a variance ∝ (its mean)²/n: weight accordingly.
    w = np.sqrt(np.array([len(g) for g in groups]) / np.maximum(np.abs(Y), 1e-300) ** 2)
    return nnls(X * w[:, None], Y * w)[0]


def predicted_rate(signals, exposures, usable, noise: "NoiseModel | None" = None, quant=None,
                   feature_sigma: float = 5.0) -> np.ndarray:
    """A spatially smoothed radiance estimate: the regressor of the noise fit and the guide of
    the sample selection, nearly free of each pixel's own noise.

    The ratio of sums Σ s_i / Σ t_i over usable samples is median-filtered (5 × 5). A median
    erases features smaller than the window, such as the image of a bulb 1–2 pixels across,
    so with a ``noise`` model a pixel keeps its own estimate where it differs from the median
    by more than ``feature_sigma`` of its own standard deviation: there it is a feature, not
    noise, and selecting its samples by it biases nothing that matters.
    """
    s = np.stack(signals)
    t = np.asarray(exposures, float)[:, None, None, None]
    ok = np.stack(usable)
    tsum = np.maximum(np.sum(np.where(ok, t, 0.0), axis=0), 1e-30)
    x = np.sum(np.where(ok, s, 0.0), axis=0) / tsum
    med = np.stack([median_filter(x[..., ch], size=5, mode="nearest") for ch in range(x.shape[-1])], -1)
    if noise is None:
        return med
    q = np.zeros_like(s) if quant is None else np.stack(quant)
    var_x = np.sum(np.where(ok, noise.variance(np.maximum(x, med)[None] * t, q), 0.0), axis=0) / tsum ** 2
    feature = np.abs(x - med) > feature_sigma * np.sqrt(np.maximum(var_x, 0.0))
    return np.where(feature, x, med)


def estimate_noise(signals, exposures, usable, quant, saturation=np.inf, max_samples=8_000_000, seed=0,
                   relative: bool = False) -> NoiseModel:
    """α and β per channel from differences of consecutive frames (see the module docstring).

    Regressing D² on a pixel's own noisy mean would bias the fit (errors in variables).
    The regressor is M = r (s_i + s_j)/(1 + r): unbiased for μ_j and, where shot noise
    dominates (Var s_i = Var s_j / r), uncorrelated with D — for Gaussian noise,
    independent of it. Pairs are binned by an instrument, the 5×5 spatial mean of the
    ratio-of-sums radiance (nearly free of any one pixel's noise), and M is averaged
    within each bin; the pairs used are those the instrument predicts below 80 % of
    ``saturation`` in frame j, a choice independent of the pair's own values (selecting
    by them would truncate D). With ``relative``, κ is fitted too (8-bit encoded frames).
    """
    from scipy.ndimage import uniform_filter

    c = signals[0].shape[2]
    s_all = np.stack(signals)
    t = np.asarray(exposures, float)
    ok_all = np.stack(usable)
    x = np.sum(np.where(ok_all, s_all, 0.0), axis=0) / np.maximum(
        np.sum(np.where(ok_all, t[:, None, None, None], 0.0), axis=0), 1e-300)
    spatial = np.stack([uniform_filter(x[..., ch], size=5, mode="nearest") for ch in range(c)], -1)
    sat = np.broadcast_to(np.asarray(saturation, float), (c,))
    rng = np.random.default_rng(seed)
    alpha, beta, kappa = np.zeros(c), np.zeros(c), np.zeros(c)
    for ch in range(c):
        zs, xs1, xs2, xs3, ys = [], [], [], [], []
        for i in range(len(signals) - 1):
            j = i + 1
            r = t[j] / t[i]
            ok = usable[i][..., ch] & usable[j][..., ch] & (spatial[..., ch] * t[j] < 0.8 * sat[ch])
            si, sj = signals[i][..., ch][ok], signals[j][..., ch][ok]
            qi, qj = quant[i][..., ch][ok], quant[j][..., ch][ok]
            zi = spatial[..., ch][ok] * t[j]
            if si.size < 50:
                continue
            if si.size > max_samples // len(signals):
                pick = rng.choice(si.size, max_samples // len(signals), replace=False)
                si, sj, qi, qj, zi = si[pick], sj[pick], qi[pick], qj[pick], zi[pick]
            m = r * (si + sj) / (1 + r)
            zs.append(zi * (1 + r) / (1 + r * r))
            xs1.append((1 + r) * m)
            xs2.append(np.full(m.shape, 1 + r * r))
            xs3.append(2.0 * m * m)
            ys.append((sj - r * si) ** 2 - qj - r * r * qi)
        if not ys:
            continue
        regressors = [np.concatenate(xs1), np.concatenate(xs2)] + ([np.concatenate(xs3)] if relative else [])
        sol = _binned_regression(np.concatenate(zs), regressors, np.concatenate(ys))
        alpha[ch], beta[ch] = sol[0], sol[1]
        kappa[ch] = np.sqrt(sol[2]) if relative else 0.0
    return NoiseModel(alpha, beta, kappa if relative else None)


@dataclass
class MergeResult:
    radiance: np.ndarray  # (H, W, C) signal per second
    variance: np.ndarray  # inf where invalid
    clipped: np.ndarray  # (H, W, C) bool: clipped in every frame
    dark: np.ndarray  # (H, W, C) bool: dark in the longest frame
    samples: np.ndarray  # (H, W, C) number of frames used


def merge_exposures(signals, exposures, clipped, quant, noise: NoiseModel, dark_sigma: float = 3.0,
                    iterations: int = 4, saturation=np.inf, unusable=None, rate=None) -> MergeResult:
    """Merge linear signals (list of (H, W, C)) taken at ``exposures`` (s).

    Parameters
    ----------
    signals : list of arrays, the linear signal of each frame (e.g. DN above black)
    exposures : exposure times, s
    clipped : list of bool arrays, samples at or near saturation
    quant : list of arrays, quantisation variance of each sample
    unusable : list of bool arrays, other samples to skip (e.g. near-black 8-bit codes)
    noise : NoiseModel
    dark_sigma : a frame is near-black for a pixel when its predicted signal is below
        this many standard deviations of the noise floor
    saturation : signal at which clipping starts; samples predicted above 96 % of it are
        skipped too (noise would otherwise truncate them at the clip)
    """
    # float32 throughout (noise is ≥ 1e-4 of the signal, float32 rounds at 6e-8); the sums
    # and the variance are returned in float64.
    f32 = np.float32
    s = np.stack(signals).astype(f32, copy=False)  # (P, H, W, C)
    t = np.asarray(exposures, f32)[:, None, None, None]
    clip = np.stack(clipped)
    ok = ~clip if unusable is None else ~clip & ~np.stack(unusable)
    q = np.stack(quant).astype(f32, copy=False)
    b = noise.beta.astype(f32)[None, None, None, :]
    floor = np.sqrt(b + q)
    smooth = rate if rate is not None else predicted_rate(signals, exposures, list(ok), noise, quant)
    mu = np.maximum(smooth.astype(f32)[None] * t, 0.0)
    use = ok & (mu > dark_sigma * floor) & (mu < 0.96 * np.asarray(saturation, f32))
    del floor
    # Start from the ratio of sums over unclipped samples (the Poisson MLE), which is also
    # the best guess where no sample is usable.
    rate_i = s / t  # each frame's radiance estimate
    okf = ok.astype(f32)
    x = np.einsum("phwc,phwc->hwc", okf, s) / np.maximum(np.einsum("phwc,p->hwc", okf, t.ravel()), 1e-30)
    del okf
    # Var(s_i) = α μ_i + β + q_i (+ κ² μ_i²) at μ_i = x t_i; weights t_i² / Var(s_i).
    alpha_t = (noise.alpha.astype(f32) * t)  # (P, 1, 1, C)
    kappa_t2 = None if noise.kappa is None else (noise.kappa.astype(f32) * t) ** 2
    base = b + q
    tt = np.where(use, t * t, f32(0.0))
    w = np.empty_like(s)
    for _ in range(iterations):
        xp = np.maximum(x, 0.0)[None]
        np.multiply(alpha_t, xp, out=w)
        w += base
        if kappa_t2 is not None:
            w += kappa_t2 * xp * xp
        np.maximum(w, 1e-30, out=w)  # unused samples (tt = 0) may have no variance
        np.divide(tt, w, out=w)
        wsum = w.sum(axis=0, dtype=np.float64)
        x_new = np.einsum("phwc,phwc->hwc", w, rate_i, dtype=np.float64) / np.maximum(wsum, 1e-300)
        x = np.where(wsum > 0, x_new, x).astype(f32)
    x = x.astype(np.float64)
    s0, t0 = s[0].astype(np.float64), float(t[0].ravel()[0])
    clipped_all = clip[0] | (mu[0] >= 0.96 * np.asarray(saturation, f32))  # even in the shortest frame
    dark = (~clipped_all) & (wsum <= 0)
    variance = np.where(wsum > 0, 1.0 / np.maximum(wsum, 1e-300), np.inf)
    # Invalid pixels: a lower bound for the clipped (the shortest frame), the best guess for the dark.
    shortest = s0 / t0
    radiance = np.where(clipped_all, shortest, x)
    return MergeResult(radiance=radiance, variance=variance, clipped=clipped_all, dark=dark, samples=use.sum(axis=0))
