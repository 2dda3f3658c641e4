"""Where the bulb is in the image: position and radius of the brightest blob.

The bulb is by far the brightest object in both photographs (attenuated by the medium in
the measurement). Its image is the connected region around the brightest pixel above
half of that pixel's radiance (the half-maximum contour of a uniformly bright disk is
its edge); reported are the radiance-weighted centroid, in DESIGN.md's pixel
coordinates (x = column + 0.5 at a pixel's centre), the radius of the disk with the
region's area, and the flux in the region. Pixels clipped in every frame count as
bright (their radiance is only a lower bound).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["locate_source"]


def locate_source(radiance: np.ndarray, clipped: np.ndarray | None = None) -> dict | None:
    """The bulb's image position and radius; None when no pixel is bright.

    ``clipped`` (H, W) or (H, W, C) marks pixels saturated in every frame.
    """
    lum = np.asarray(radiance, float).sum(axis=-1)
    if clipped is not None and np.any(clipped):
        mask = clipped.any(axis=-1) if clipped.ndim == 3 else clipped
        lum = np.where(mask, max(float(lum.max()), 1e-300), lum)
    peak = float(lum.max()) if lum.size else 0.0
    if not peak > 0:
        return None
    i0, j0 = np.unravel_index(np.argmax(lum), lum.shape)
    labels, _ = ndimage.label(lum >= 0.5 * peak)
    region = labels == labels[i0, j0]
    w = np.where(region, lum, 0.0)
    total = w.sum()
    ii, jj = np.indices(lum.shape)
    row = float((w * (ii + 0.5)).sum() / total)
    col = float((w * (jj + 0.5)).sum() / total)
    area = float(region.sum())
    return {"x": col, "y": row, "row": row - 0.5, "col": col - 0.5, "radius_px": float(np.sqrt(area / np.pi)),
            "area_px": area, "peak": peak, "flux": float(np.where(region[..., None], radiance, 0.0).sum()),
            "method": "half-maximum region around the brightest pixel"}
