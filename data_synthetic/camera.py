"""A camera simulator: HDR radiance in air → a bracketed exposure stack of real image files.

Sensor model (EMVA 1288 standard, "linear camera model"): a pixel collects
N_e ~ Poisson(q · L · t · v) electrons in an exposure of t seconds (q the sensitivity in
electrons per radiance unit and second, v an optional vignetting factor), which clip at
the full-well capacity; read noise adds a Gaussian of σ_r electrons; the ADC divides by
the gain K (electrons per digital number), adds the black level, rounds, and clips to
its bit depth. The mean and variance of the digital numbers below saturation are

    E[DN] = black + q L t v / K,     Var[DN] = q L t v / K² + σ_r² / K² + 1/12.

Optional, off by default: cos⁴-type vignetting, sub-pixel jitter of the scene between
frames, and a glare halo (a fraction of the light spread by a long-tailed point-spread
function, as lens flare around a bright bulb does). Frames are written as linear
16-bit TIFFs (the digital numbers themselves) or as 8-bit sRGB JPEGs (the camera's
"processed" output: normalised, sRGB-encoded), each with EXIF ExposureTime, through
OpenImageIO; ``stack.toml`` (DESIGN.md) lists the frames.
"""

from __future__ import annotations

import math
from fractions import Fraction
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from model.errors import InputError
from model.imageio import srgb_encode, write_image

__all__ = ["SensorModel", "expose", "plan_exposures", "simulate_stack", "write_stack", "glare_halo"]


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the simulated camera (EMVA 1288 terms)."""

    gain: float = 1.0  # electrons per digital number
    full_well: float = 40000.0  # electrons
    read_noise: float = 3.0  # electrons rms
    black_level: float = 256.0  # digital numbers
    bit_depth: int = 16
    sensitivity: float = 2.0e8  # electrons per (radiance unit · s)
    vignetting: float = 0.0  # 0: none; 1: the full cos⁴ law of the pinhole
    jitter: float = 0.0  # rms sub-pixel shift of the scene between frames, pixels
    glare: float = 0.0  # fraction of the light spread into the halo
    glare_radius: float = 4.0  # pixels, core of the halo's PSF
    jpeg_quality: int = 95

    def __post_init__(self):
        for name in ("gain", "full_well", "sensitivity", "glare_radius"):
            if not getattr(self, name) > 0:
                raise InputError(f"sensor {name} must be positive, got {getattr(self, name)!r}")
        for name in ("read_noise", "black_level", "vignetting", "jitter", "glare"):
            if getattr(self, name) < 0:
                raise InputError(f"sensor {name} must not be negative, got {getattr(self, name)!r}")
        if not (8 <= self.bit_depth <= 16):
            raise InputError(f"sensor bit_depth must be between 8 and 16, got {self.bit_depth!r}")
        if self.black_level >= self.white_level:
            raise InputError("sensor black_level must lie below the largest digital number")

    @property
    def white_level(self) -> int:
        """The largest digital number of the ADC."""
        return (1 << self.bit_depth) - 1

    @property
    def saturation_dn(self) -> float:
        """Digital number of a full well (or the ADC's top, whichever is lower)."""
        return min(self.black_level + self.full_well / self.gain, float(self.white_level))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["white_level"] = self.white_level
        d["saturation_dn"] = self.saturation_dn
        return d


def _vignette(shape, vignetting: float, focal_px: float) -> np.ndarray:
    if vignetting <= 0:
        return np.ones(shape[:2])
    h, w = shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx + 0.5 - w / 2) ** 2 + (yy + 0.5 - h / 2) ** 2) / focal_px**2
    cos4 = 1.0 / (1.0 + r2) ** 2
    return 1.0 - vignetting * (1.0 - cos4)


def glare_halo(radiance: np.ndarray, fraction: float, radius: float) -> np.ndarray:
    """Spread ``fraction`` of the light with a PSF ∝ (1 + ρ²/a²)^{-3/2} (normalised), keep the rest."""
    if fraction <= 0:
        return radiance
    from scipy.signal import fftconvolve

    h, w = radiance.shape[:2]
    yy, xx = np.mgrid[-h + 1 : h, -w + 1 : w]
    kernel = (1.0 + (xx**2 + yy**2) / radius**2) ** -1.5
    kernel /= kernel.sum()
    spread = np.stack([fftconvolve(radiance[..., c], kernel, mode="same") for c in range(radiance.shape[2])], -1)
    return (1.0 - fraction) * radiance + fraction * np.maximum(spread, 0.0)


def expose(radiance: np.ndarray, exposure: float, sensor: SensorModel, rng: np.random.Generator,
           vignette: np.ndarray | None = None) -> np.ndarray:
    """One frame: radiance (H, W, C) at the camera → digital numbers (uint16), clipped."""
    mean_e = sensor.sensitivity * np.maximum(radiance, 0.0) * exposure
    if vignette is not None:
        mean_e = mean_e * vignette[..., None]
    electrons = rng.poisson(np.minimum(mean_e, 1e12)).astype(np.float64)
    full = electrons >= sensor.full_well
    electrons += rng.normal(0.0, sensor.read_noise, electrons.shape) if sensor.read_noise > 0 else 0.0
    dn = np.round(electrons / sensor.gain + sensor.black_level)
    # A full well reads as the saturation level, noise or not; so does the ADC's top.
    dn = np.where(full, sensor.saturation_dn, np.minimum(dn, sensor.saturation_dn))
    return np.clip(dn, 0, sensor.white_level).astype(np.uint16)


def plan_exposures(radiance: np.ndarray, sensor: SensorModel, stops: float = 2.0, max_frames: int = 15,
                   faint_percentile: float = 2.0, mask: np.ndarray | None = None) -> list[float]:
    """Exposure times (s), ``stops`` apart, from the brightest pixel at 60 % of the full well
    (shortest) to the faint glow (the given percentile of the lit pixels) at 25 % (longest)."""
    lit = radiance[radiance > 0] if mask is None else radiance[mask & (radiance > 0)]
    if lit.size == 0:
        raise InputError("the image is black: nothing to expose for")
    brightest = float(np.max(radiance))
    faint = float(np.percentile(lit, faint_percentile))
    t_short = 0.6 * sensor.full_well / (sensor.sensitivity * brightest)
    t_long = 0.25 * sensor.full_well / (sensor.sensitivity * max(faint, brightest * 1e-12))
    n = int(math.ceil(math.log2(max(t_long / t_short, 1.0)) / stops)) + 1
    n = max(2, min(n, max_frames))
    return [t_short * 2.0 ** (stops * k) for k in range(n)]


def _shift(radiance: np.ndarray, dy: float, dx: float, order: int = 3) -> np.ndarray:
    from scipy.ndimage import shift

    return np.stack([shift(radiance[..., c], (dy, dx), order=order, mode="nearest")
                     for c in range(radiance.shape[2])], -1)


@dataclass
class Stack:
    """Simulated frames (digital numbers) and what produced them."""

    frames: list[np.ndarray]
    exposures: list[float]
    sensor: SensorModel
    shifts: list[tuple[float, float]] = field(default_factory=list)


def _bin(img: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return img
    h, w, c = img.shape
    return img.reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def simulate_stack(radiance: np.ndarray, exposures, sensor: SensorModel, seed: int = 0, focal_px: float | None = None,
                   supersample: int = 1, shifts=None) -> Stack:
    """Expose the radiance image (H, W, C) once per exposure time.

    With ``supersample`` = s the radiance is given at s times the sensor's resolution, and
    each pixel integrates its s × s block: a jittered frame then moves the scene at the
    fine resolution before the pixels integrate it, as a real sensor would, instead of
    resampling the pixel image (which rings at sharp edges). ``shifts`` gives each frame's
    (dy, dx) in pixels explicitly (instead of the sensor's random jitter).
    """
    radiance = np.asarray(radiance, np.float64)
    if radiance.ndim == 2:
        radiance = radiance[..., None]
    if radiance.shape[0] % supersample or radiance.shape[1] % supersample:
        raise InputError(f"the radiance's size {radiance.shape[:2]} is not a multiple of supersample={supersample}")
    rng = np.random.default_rng(seed)
    out_shape = (radiance.shape[0] // supersample, radiance.shape[1] // supersample)
    vig = _vignette(out_shape, sensor.vignetting, focal_px or max(out_shape))
    base = glare_halo(radiance, sensor.glare, sensor.glare_radius * supersample)
    frames, moved = [], []
    for k, t in enumerate(exposures):
        if shifts is not None:
            dy, dx = shifts[k]
            img = _shift(base, dy * supersample, dx * supersample, order=1 if supersample > 1 else 3)
        elif sensor.jitter > 0:
            dy, dx = rng.normal(0.0, sensor.jitter, 2)
            img = _shift(base, dy * supersample, dx * supersample, order=1 if supersample > 1 else 3)
        else:
            dy = dx = 0.0
            img = base
        moved.append((float(dy), float(dx)))
        frames.append(expose(_bin(img, supersample), float(t), sensor, rng, vig))
    return Stack(frames=frames, exposures=[float(t) for t in exposures], sensor=sensor, shifts=moved)


def _to_srgb8(dn: np.ndarray, sensor: SensorModel) -> np.ndarray:
    linear = (dn.astype(np.float64) - sensor.black_level) / (sensor.saturation_dn - sensor.black_level)
    return np.round(255.0 * srgb_encode(linear)).astype(np.uint8)


def write_dng(path: str | Path, dn: np.ndarray, exposure: float, sensor: SensorModel) -> None:
    """A frame (H, W, 3) as a camera raw DNG with an RGGB Bayer mosaic: site (i, j) keeps
    channel (R, G, G, B)[2 (i mod 2) + (j mod 2)] of the frame, as a sensor with a colour
    filter array records it; black and white levels and ExposureTime in its tags.

    (Adobe, *Digital Negative Specification* 1.4; written with tifffile.)
    """
    import tifffile

    h, w = dn.shape[0] // 2 * 2, dn.shape[1] // 2 * 2
    rows, cols = np.mgrid[:h, :w]
    channel = np.array([[0, 1], [1, 2]])[rows % 2, cols % 2]
    mosaic = np.take_along_axis(dn[:h, :w], channel[..., None], axis=-1)[..., 0].astype(np.uint16)
    # The closest rational with both terms in 32 bits (numerator ≤ 2³² − 1 too).
    ratio = Fraction(float(exposure)).limit_denominator(max(1, int(0xFFFFFFFF / max(float(exposure), 1.0))))
    num, den = ratio.numerator, ratio.denominator
    tags = [(50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
            (50707, "B", 4, (1, 1, 0, 0), True),  # DNGBackwardVersion
            (50708, "s", 0, "dilumen camera simulator", True),  # UniqueCameraModel
            (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
            (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern: R G / G B
            (50714, "H", 1, (int(round(sensor.black_level)),), True),  # BlackLevel
            (50717, "H", 1, (int(sensor.saturation_dn),), True),  # WhiteLevel
            (33434, "2I", 1, (num, max(den, 1)), True),  # ExposureTime
            (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True)]  # ColorMatrix1
    tifffile.imwrite(path, mosaic, photometric=32803, extratags=tags, metadata=None)


def write_stack(folder: str | Path, stack: Stack, channels, fmt: str = "tiff", stack_toml: bool = True) -> list[Path]:
    """Write the frames (EXIF ExposureTime in each) and, optionally, ``stack.toml``.

    fmt: ``tiff`` (linear 16-bit), ``jpeg`` (8-bit sRGB) or ``dng`` (camera raw, an RGGB
    mosaic of the frames: see ``write_dng``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, (dn, t) in enumerate(zip(stack.frames, stack.exposures)):
        attrs = {"ExposureTime": float(t), "Make": "dilumen", "Model": "camera simulator"}
        if fmt == "tiff":
            path = folder / f"exp_{k:03d}.tif"
            write_image(path, dn, channels, attrs, "uint16", atomic=False)
        elif fmt == "jpeg":
            path = folder / f"exp_{k:03d}.jpg"
            attrs["CompressionQuality"] = int(stack.sensor.jpeg_quality)
            attrs["jpeg:subsampling"] = "4:4:4"
            write_image(path, _to_srgb8(dn, stack.sensor), None, attrs, "uint8", atomic=False)
        elif fmt == "dng":
            path = folder / f"exp_{k:03d}.dng"
            write_dng(path, dn, t, stack.sensor)
        else:
            raise InputError(f"unknown stack format {fmt!r} (tiff, jpeg or dng)")
        paths.append(path)
    if stack_toml:
        lines = [f'response = "{"srgb" if fmt == "jpeg" else "linear"}"']
        if fmt == "tiff":
            lines.append(f"black_level = {stack.sensor.black_level:g}")
            lines.append(f"white_level = {stack.sensor.saturation_dn:g}  # extra key: the saturated level")
        for path, t in zip(paths, stack.exposures):
            lines += ["", "[[frame]]", f'file = "{path.name}"', f"exposure = {t!r}"]
        (folder / "stack.toml").write_text("\n".join(lines) + "\n")
    return paths
