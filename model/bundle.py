"""The measurement bundle of DESIGN.md: ``radiance.exr``, ``variance.exr``, ``meta.json``.

Written by ``dilumen measure``, read by every later stage, which also accept a bare
HDR EXR in its place (its variance from ``--variance FILE`` or estimated from the image
itself). A pixel that holds no information — clipped in the shortest frame, dark in the
longest — has an infinite variance; its radiance is then only a bound (recorded in
``meta.json``). NaN is never valid, nor is a zero or negative variance.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .imageio import atomic_directory, read_image, write_exr

__all__ = ["Bundle", "read_bundle", "write_bundle", "estimate_variance"]


@dataclass
class Bundle:
    """HDR radiance (H, W, C), its variance (inf where invalid), channel names, metadata."""

    radiance: np.ndarray
    variance: np.ndarray
    channels: tuple[str, ...]
    meta: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.variance)

    @property
    def shape(self) -> tuple[int, int]:
        return self.radiance.shape[:2]


def write_bundle(out: str | Path, radiance: np.ndarray, variance: np.ndarray, channels, meta: dict) -> None:
    """Write a bundle folder atomically (an existing folder is replaced only on success)."""
    with atomic_directory(out) as tmp:
        write_exr(tmp / "radiance.exr", radiance, channels, {"dilumen:content": "radiance"})
        write_exr(tmp / "variance.exr", variance, channels, {"dilumen:content": "variance of radiance"})
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _read_hdr(path: Path, what: str) -> tuple[np.ndarray, tuple[str, ...]]:
    pixels, meta = read_image(path)
    if meta["format"] not in ("float", "half", "double"):
        raise InputError(f"{path}: {what} must be a floating-point (HDR) image, not {meta['format']}")
    if np.isnan(pixels).any():
        raise InputError(f"{path}: {int(np.isnan(pixels).sum())} values are NaN")
    return pixels, meta["channels"]


def read_bundle(path: str | Path, variance: str | Path | None = None, option: str = "input") -> Bundle:
    """Read a bundle folder, or an HDR EXR (with an optional variance image).

    Raises InputError naming the file for: missing files, NaN, infinite radiance,
    zero or negative variances, images of different shapes or channels.
    """
    path = Path(path)
    meta: dict[str, Any] = {}
    if path.is_dir():
        rad_path = path / "radiance.exr"
        if not rad_path.exists():
            raise InputError(f"{path}: not a measurement bundle (no radiance.exr)")
        var_path = Path(variance) if variance else path / "variance.exr"
        if (path / "meta.json").exists():
            try:
                meta = json.loads((path / "meta.json").read_text())
            except json.JSONDecodeError as e:
                raise InputError(f"{path / 'meta.json'}: not valid JSON ({e})") from None
    elif path.exists():
        rad_path = path
        var_path = Path(variance) if variance else None
    else:
        raise InputError(f"{path}: no such file or folder")
    radiance, channels = _read_hdr(rad_path, "radiance")
    if np.isinf(radiance).any():
        raise InputError(f"{rad_path}: {int(np.isinf(radiance).sum())} radiance values are infinite")
    if var_path is not None:
        if not var_path.exists():
            raise InputError(f"{var_path}: no such file")
        var, var_channels = _read_hdr(var_path, "variance")
        if var.shape != radiance.shape:
            raise InputError(f"{var_path}: shape {var.shape} does not match the radiance {radiance.shape}")
        if tuple(var_channels) != tuple(channels):
            raise InputError(f"{var_path}: channels {var_channels} do not match the radiance's {channels}")
        if (var <= 0).any():
            raise InputError(f"{var_path}: {int((var <= 0).sum())} variances are zero or negative")
    else:
        var = estimate_variance(radiance)
        meta.setdefault("variance", "estimated from the image (model.bundle.estimate_variance)")
    return Bundle(radiance=radiance, variance=var, channels=tuple(channels), meta=meta, source=str(path))


def estimate_variance(radiance: np.ndarray) -> np.ndarray:
    """Per-pixel variance of an HDR image that came without one: var = a·x + b.

    The noise is taken from the image itself: the residual of each pixel from the mean
    of its 3×3 neighbours (which removes the smooth signal), its square binned by
    intensity, and a straight line a·x + b fitted to the bins (shot noise plus a floor).
    A floor of 1e-6 of each channel's median keeps the variance positive.
    """
    from scipy.ndimage import uniform_filter

    img = np.asarray(radiance, float)
    out = np.empty_like(img)
    for c in range(img.shape[2]):
        x = img[..., c]
        local = (uniform_filter(x, 3, mode="nearest") * 9 - x) / 8
        resid2 = (x - local) ** 2 * 8 / 9  # Var(x − mean of 8) = σ²(1 + 1/8)
        flat = x.ravel()
        order = np.argsort(flat)
        bins = np.array_split(order, 64)
        xm = np.array([flat[b].mean() for b in bins])
        ym = np.array([np.median(resid2.ravel()[b]) / 0.4549 for b in bins])  # median of χ²₁ → mean
        a, b = np.polyfit(xm, ym, 1) if np.ptp(xm) > 0 else (0.0, float(ym.mean()))
        a, b = max(a, 0.0), max(b, 0.0)
        floor = 1e-6 * max(float(np.median(np.abs(flat))), 1e-30)
        out[..., c] = np.maximum(a * np.maximum(x, 0) + b, floor)
    return out
