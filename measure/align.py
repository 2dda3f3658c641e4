"""Alignment of small shifts between the frames of a stack.

Each frame's radiance estimate (signal / exposure) is registered to the reference
frame (the one with the most well-exposed pixels) by phase cross-correlation with
sub-pixel refinement (Guizar-Sicairos, Thurman & Fienup, Opt. Lett. 33, 156, 2008;
scikit-image's ``phase_cross_correlation``), on the logarithm of the radiance where
both frames are well exposed (elsewhere the reference's own values stand in, so that
clipped or dark regions carry no signal). Frames are then resampled by cubic
interpolation. Alignment is applied when a shift above ``threshold`` pixels is found.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import shift as nd_shift
from skimage.registration import phase_cross_correlation

__all__ = ["estimate_shifts", "apply_shifts"]


def _log_image(x, mask, fill):
    out = np.where(mask, np.log(np.maximum(x, 1e-30)), fill)
    return out


def estimate_shifts(signals, exposures, usable, upsample: int = 100) -> tuple[list[tuple[float, float]], int]:
    """(dy, dx) of every frame relative to the reference frame, and the reference's index."""
    counts = [int(u.sum()) for u in usable]
    ref = int(np.argmax(counts))
    x_ref = (signals[ref] / exposures[ref]).sum(axis=-1)
    u_ref = usable[ref].all(axis=-1)
    base = np.log(np.maximum(x_ref, 1e-30))
    fill = np.median(base[u_ref]) if u_ref.any() else 0.0
    shifts = []
    for i, (s, t, u) in enumerate(zip(signals, exposures, usable)):
        if i == ref:
            shifts.append((0.0, 0.0))
            continue
        both = u.all(axis=-1) & u_ref
        if both.sum() < 100:
            shifts.append((0.0, 0.0))
            continue
        a = _log_image(x_ref, both, fill)
        b = _log_image((s / t).sum(axis=-1), both, fill)
        a = a - a[both].mean()
        b = b - b[both].mean()
        shift, _, _ = phase_cross_correlation(a, b, upsample_factor=upsample, normalization=None)
        shifts.append((float(shift[0]), float(shift[1])))
    return shifts, ref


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
