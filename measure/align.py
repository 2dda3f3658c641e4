"""Alignment of small shifts between the frames of a stack.

Frames near in exposure share most of their exposed pixels: every pair up to three
frames apart is registered, and the frames' positions are the weighted least-squares
solution of all those relative shifts (weights from each registration's covariance), the
reference frame (the most pixels well exposed) held at zero. A pair is compared as
asinh(X/X₀), X the radiance estimate and X₀ the pair's noise floor — logarithmic where
bright, linear where dark, so that dark regions and the tank's silhouette take part —
with both frames capped at the pair's common clip radiance (that of the longer frame):
then they agree everywhere, and the boundary of the clipped region, a superlevel set
of the radiance, is information rather than a mask to lock onto. First the integer
shift, by masked
normalised cross-correlation (Padfield, "Masked object registration in the Fourier
domain", IEEE TIP 21, 2012; scikit-image's ``phase_cross_correlation`` with masks), then
sub-pixel refinement by Gauss–Newton least squares of A(p) − B(p − d) − c (the views) over
the pixels valid in both at the trial shift (cubic interpolation of B). Frames are then
resampled by cubic interpolation. The shift reported for a frame is the one that,
applied to it, registers it with the reference (``scipy.ndimage.shift`` convention).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, spline_filter
from scipy.ndimage import shift as nd_shift
from skimage.registration import phase_cross_correlation

__all__ = ["estimate_shifts", "apply_shifts", "register", "frame_disagreement"]

SMOOTH = 1.5  # pixels, Gaussian applied to both images of a pair
PAIR_SPAN = 3  # frames registered with each of the next PAIR_SPAN frames
FLOOR = 0.05  # pixels, error floor of one pairwise registration (interpolation, model error)

def register(a, b, mask_a, mask_b, iterations: int = 20, weight_a=None, weight_b=None, max_shift: float = 8.0):
    """The shift d (dy, dx) such that b shifted by d matches a (least squares on the overlap),
    and its 2×2 covariance from the Gauss–Newton normal equations (None if undetermined).

    ``weight_a``, ``weight_b``: the inverse variance of each value; a residual weighs
    1/(1/w_a + 1/w_b). Shifts beyond ``max_shift`` pixels, or that do not converge,
    count as failures (covariance None): alignment is for small camera motion.
    """
    if mask_a.sum() < 50 or mask_b.sum() < 50:
        return (0.0, 0.0), None
    if mask_a.all() and mask_b.all():
        # No masks: plain cross-correlation of the mean-removed images (one FFT pair).
        shift0 = phase_cross_correlation(a - a.mean(), b - b.mean(), normalization=None)
    else:
        shift0 = phase_cross_correlation(a, b, reference_mask=mask_a, moving_mask=mask_b)
    shift0 = np.asarray(shift0[0] if isinstance(shift0, tuple) else shift0, float)
    if np.max(np.abs(shift0)) > max_shift:
        return (0.0, 0.0), None
    d = shift0.copy()
    h, w_ = a.shape
    rows_, cols_ = np.arange(h, dtype=float)[:, None], np.arange(w_, dtype=float)[None, :]
    coeffs = spline_filter(np.where(mask_b, b, 0.0), order=3, mode="nearest")
    ok = None
    for _ in range(iterations):
        # b shifted by d, sampled at p: b(p − d).
        # A uniform shift: separable cubic B-spline weights on the precomputed coefficients.
        bv = _spline_shift(coeffs, d)
        # Shifting commutes with the gradient: differentiate the resampled image.
        gyv, gxv = np.gradient(bv)
        # The mask and weights vary slowly next to the image: the nearest whole-pixel shift.
        iy, ix = int(np.rint(d[0])), int(np.rint(d[1]))
        mv = _roll(mask_b, iy, ix)
        inside = ((rows_ - d[0] >= 1) & (rows_ - d[0] <= h - 2)) & ((cols_ - d[1] >= 1) & (cols_ - d[1] <= w_ - 2))
        ok = mask_a & mv & inside
        if ok.sum() < 50:
            ok = None
            break
        r = (a - bv)[ok]
        if weight_a is not None:
            wb = _roll(weight_b, iy, ix)[ok]
            w = np.sqrt(1.0 / (1.0 / np.maximum(weight_a[ok], 1e-12) + 1.0 / np.maximum(wb, 1e-12)))
        else:
            w = np.ones(ok.sum())
        # ∂ b(p − d)/∂d = −∇b; unknowns (dy, dx, c) for a ≈ b(p − d) + c.
        jac = np.stack([-gyv[ok], -gxv[ok], np.ones(ok.sum())], axis=1)
        jw = jac * w[:, None]
        normal = jw.T @ jw
        try:
            step = np.linalg.solve(normal, jw.T @ (r * w))
        except np.linalg.LinAlgError:
            ok = None
            break
        step[:2] = np.clip(step[:2], -1.0, 1.0)
        d = d + step[:2]
        # The cross-correlation's whole-pixel peak is within a pixel of the optimum: a
        # refinement that wanders farther has no signal to lock onto (a failure, found early).
        if np.max(np.abs(d)) > max_shift or np.max(np.abs(d - shift0)) > 1.5:
            return (0.0, 0.0), None
        if np.max(np.abs(step[:2])) < 1e-3:
            break
    else:
        ok = None
    if ok is None:
        return (float(d[0]), float(d[1])), None
    resid = (r - jac @ step) * w
    dof = max(ok.sum() - 3, 1)
    try:
        cov = np.linalg.inv(normal)[:2, :2] * float(resid @ resid) / dof
    except np.linalg.LinAlgError:
        cov = None
    return (float(d[0]), float(d[1])), cov


def _spline_shift(coeffs: np.ndarray, d) -> np.ndarray:
    """Cubic B-spline interpolation of an image shifted by d = (dy, dx), from its spline
    coefficients (``scipy.ndimage.spline_filter``): out(p) = f(p − d), edges repeated.

    The shift is the same for every pixel, so the four B-spline weights per axis are too:
    two separable four-tap sums instead of a general resampling.
    """
    out = coeffs
    for axis, shift in enumerate(d):
        x = -float(shift)
        base = int(np.floor(x))
        t = x - base
        weights = ((1 - t) ** 3 / 6, (4 - 6 * t * t + 3 * t ** 3) / 6, (1 + 3 * t + 3 * t * t - 3 * t ** 3) / 6, t ** 3 / 6)
        n = out.shape[axis]
        acc = 0.0
        for k, wk in zip(range(-1, 3), weights):
            idx = np.clip(np.arange(n) + base + k, 0, n - 1)
            acc = acc + wk * np.take(out, idx, axis=axis)
        out = acc
    return out


def _roll(img: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """img shifted by whole pixels (content moves by +dy, +dx), edges repeated."""
    if dy == 0 and dx == 0:
        return img
    h, w = img.shape
    iy = np.clip(np.arange(h) - dy, 0, h - 1)
    ix = np.clip(np.arange(w) - dx, 0, w - 1)
    return img[iy[:, None], ix[None, :]]


def _floor(signal: np.ndarray) -> float:
    """Noise floor of a frame (signal units): the robust spread of its darkest tenth."""
    flat = signal.ravel()
    dark = flat[flat <= np.percentile(flat, 10)]
    mad = np.median(np.abs(dark - np.median(dark))) * 1.4826 if dark.size > 20 else 0.0
    return float(max(mad, 1e-6 * max(np.max(np.abs(flat)), 1e-300)))


def estimate_shifts(signals, exposures, usable, saturation=np.inf, span: int = PAIR_SPAN, registrations=None
                    ) -> tuple[list[tuple[float, float]], int, dict]:
    """Shift (dy, dx) registering every frame with the reference frame, the reference's
    index, and the network's diagnostics (rms residual in px, rejected measurements).

    ``usable`` marks unclipped samples. Every pair of frames up to ``span`` apart is
    registered (see the module's docstring) and the frames' positions are the weighted
    least-squares solution of all those relative shifts, with outliers set aside.
    ``registrations``: a dict of pair registrations {(k, l): (d, cov)} already made for
    these frames (it is filled in, so a later call with a wider span reuses them).
    """
    registrations = {} if registrations is None else registrations
    lum = [np.sum(s, axis=-1) for s in signals]
    masks_all = [u.all(axis=-1) for u in usable]
    # Reference: the frame with the most pixels well above its noise floor and unclipped.
    floors = [_floor(x) for x in lum]
    counts = [int((m & (x > 20 * f)).sum()) for m, x, f in zip(masks_all, lum, floors)]
    ref = int(np.argmax(counts))
    t = np.asarray(exposures, float)

    c = signals[0].shape[-1]
    sat = float(np.sum(np.broadcast_to(np.asarray(saturation, float), (c,))))

    def view(k, x0, cap):
        # Clipped pixels of either frame are set to the pair's common clip radiance.
        rate = np.where(masks_all[k], lum[k] / t[k], np.inf)
        rate = np.minimum(rate, cap)
        var_rate = (np.abs(np.minimum(lum[k], sat)) + floors[k] ** 2) / t[k] ** 2
        return np.arcsinh(rate / x0), (x0 * x0 + rate * rate) / var_rate

    # Relative shifts of all near pairs, then the positions that fit them best.
    n = len(lum)
    rows, rhs, weights = [], [], []
    for k in range(n - 1):
        for l in range(k + 1, min(n, k + 1 + span)):
            if (k, l) not in registrations:
                x0 = max(floors[k] / t[k], floors[l] / t[l])
                cap = 0.97 * sat / max(t[k], t[l]) if np.isfinite(sat) else np.inf
                a, wa = view(l, x0, cap)
                b, wb = view(k, x0, cap)
                # The same smoothing on both does not move the optimum; it tames the noisy
                # edges of the capped plateau for the interpolation.
                a, b = gaussian_filter(a, SMOOTH), gaussian_filter(b, SMOOTH)
                everywhere = np.ones(a.shape, bool)
                registrations[(k, l)] = register(a, b, everywhere, everywhere, weight_a=wa, weight_b=wb)
            d, cov = registrations[(k, l)]
            if cov is None or not np.all(np.isfinite(cov)) or np.linalg.det(cov) <= 0:
                continue
            inv = np.linalg.inv(cov)
            # d registers k onto l: d = p_l − p_k for content positions p.
            for axis in range(2):
                row = np.zeros(2 * n)
                row[2 * l + axis], row[2 * k + axis] = 1.0, -1.0
                rows.append(row)
                rhs.append(d[axis])
                weights.append(inv[axis, axis])
    if not rows:
        return [(0.0, 0.0)] * n, ref, {"rms": np.inf, "outliers": 0, "measurements": 0}
    A = np.array(rows)
    b = np.array(rhs)
    # The normal equations' covariances miss model errors: a floor of 0.05 px per measurement,
    # and iterative reweighting that sets aside measurements inconsistent with the others.
    base = 1.0 / (1.0 / np.array(weights) + FLOOR**2)
    keep = [c for c in range(2 * n) if c // 2 != ref]  # the reference frame stays at 0
    w = base.copy()
    for _ in range(10):
        sol, *_ = np.linalg.lstsq(A[:, keep] * np.sqrt(w)[:, None], b * np.sqrt(w), rcond=None)
        resid = b - A[:, keep] @ sol
        z = np.abs(resid) * np.sqrt(base)
        w = base * np.where(z > 3.0, 3.0 / np.maximum(z, 1e-12), 1.0) ** 2
    p = np.zeros(2 * n)
    p[keep] = sol
    good = z <= 3.0
    rms = float(np.sqrt(np.mean(resid[good] ** 2))) if good.any() else np.inf
    shifts = [(float(-p[2 * i]), float(-p[2 * i + 1])) for i in range(n)]
    return shifts, ref, {"rms": rms, "outliers": int((~good).sum()), "measurements": int(len(b))}


def frame_disagreement(signals, exposures, usable) -> float:
    """Mean squared normalised difference of neighbouring frames' radiance estimates.

    Over the samples usable in both frames of each adjacent pair, with a Poisson-like
    variance (|signal| plus the frame's noise floor squared) per sample. Shifts that
    register the frames lower it; spurious shifts raise it, which is how ``dilumen
    measure --align auto`` decides whether the shifts it found are real.
    """
    t = np.asarray(exposures, float)
    total, count = 0.0, 0
    floors = [_floor(s) for s in signals]
    for k in range(len(signals) - 1):
        a, b = signals[k], signals[k + 1]
        both = usable[k] & usable[k + 1]
        if not both.any():
            continue
        fa, fb = floors[k], floors[k + 1]
        var = (np.abs(a) + fa * fa) / t[k] ** 2 + (np.abs(b) + fb * fb) / t[k + 1] ** 2
        d = (a / t[k] - b / t[k + 1]) ** 2 / var
        total += float(np.sum(d[both]))
        count += int(both.sum())
    return total / max(count, 1)


def apply_shifts(images, shifts, order: int = 3):
    """Resample each (H, W, C) image by its (dy, dx); bool images by nearest neighbour."""
    out = []
    for img, (dy, dx) in zip(images, shifts):
        if dy == 0 and dx == 0:
            out.append(img)
            continue
        if img.dtype == bool:
            moved = np.stack([nd_shift(img[..., c].astype(float), (dy, dx), order=0, mode="nearest") > 0.5
                              for c in range(img.shape[-1])], -1)
        else:
            moved = np.stack([nd_shift(img[..., c], (dy, dx), order=order, mode="nearest")
                              for c in range(img.shape[-1])], -1)
        out.append(moved)
    return out
