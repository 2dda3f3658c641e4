"""Exposure stacks: the frames of one scene at several exposure times (DESIGN.md).

A stack is a folder of images with an optional ``stack.toml`` (response, black level,
frames and their exposure times). Without it, every image in the folder is a frame and
its exposure time comes from EXIF ``ExposureTime``. Frames are read with OpenImageIO
(any format it knows) or, for camera raw files, with rawpy (optional extra
``dilumen[raw]``), and sorted by exposure. Frames that disagree in size, channels or
bit depth, duplicate exposure times, a frame without exposure time, unreadable files
and NaN in float frames are errors that name the file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.errors import InputError
from model.imageio import read_image

__all__ = ["Frame", "Stack", "read_stack", "RAW_EXTENSIONS", "IMAGE_EXTENSIONS"]

RAW_EXTENSIONS = {".cr2", ".cr3", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".dng", ".raf", ".orf", ".rw2", ".pef",
                  ".srw", ".x3f", ".3fr", ".iiq", ".erf", ".mef", ".mos", ".kdc", ".dcr"}
IMAGE_EXTENSIONS = {".exr", ".tif", ".tiff", ".png", ".jpg", ".jpeg", ".hdr", ".pfm", ".ppm", ".pgm", ".pnm", ".bmp",
                    ".tga", ".dpx", ".jp2", ".webp", ".heic", ".avif", ".sgi", ".rgb", ".fits", ".psd"} | RAW_EXTENSIONS
_TOP_KEYS = {"response", "black_level", "white_level", "frame"}
_FRAME_KEYS = {"file", "exposure"}
_EXPOSURE_KEYS = ("ExposureTime", "Exif:ExposureTime", "exif:ExposureTime")  # as OpenImageIO names them


@dataclass
class Frame:
    path: Path
    exposure: float  # seconds
    pixels: np.ndarray  # (H, W, C) float64, in the file's own units (digital numbers for integer files)
    format: str  # uint8, uint16, float, ... ; "raw" for camera raw
    bits: int
    channels: tuple[str, ...] = ()
    black_level: float | None = None  # from the file itself (camera raw)
    white_level: float | None = None


@dataclass
class Stack:
    folder: Path
    frames: list[Frame]
    channels: tuple[str, ...]
    response: str | None = None  # from stack.toml
    black_level: float | None = None
    white_level: float | None = None
    manifest: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def exposures(self) -> list[float]:
        return [f.exposure for f in self.frames]

    @property
    def is_float(self) -> bool:
        return self.frames[0].format in ("float", "half", "double")

    @property
    def bits(self) -> int:
        return self.frames[0].bits


def bayer_superpixels(mosaic: np.ndarray, pattern: np.ndarray, color_desc: str, black: np.ndarray,
                      white: float) -> tuple[np.ndarray, float, float]:
    """R, G, B from a Bayer mosaic by 2×2 superpixels: no interpolation, no white balance,
    no colour matrix, so every output value is a sum of the sensor's own digital numbers
    and keeps their Poisson-plus-read noise (the two greens are averaged).

    Parameters
    ----------
    mosaic : (H, W) raw digital numbers
    pattern : (2, 2) colour index of each site of the repeating tile (into ``color_desc``)
    color_desc : the colour of each index, e.g. "RGBG"
    black : black level per colour index (DN)
    white : saturation level (DN)

    Returns
    -------
    rgb : (H // 2, W // 2, 3) float64 in DN, each channel's black level shifted to the
        smallest one (so one black level serves the frame)
    black : that black level (DN)
    white : the white level; a superpixel channel with any site at or above it is set to
        it, so that the merge sees it as clipped
    """
    h, w = (mosaic.shape[0] // 2) * 2, (mosaic.shape[1] // 2) * 2
    raw = mosaic[:h, :w].astype(np.float64)
    black = np.asarray(black, np.float64)
    base = float(black.min())
    sums = {c: [] for c in "RGB"}
    clipped = {c: np.zeros((h // 2, w // 2), bool) for c in "RGB"}
    for i in range(2):
        for j in range(2):
            index = int(pattern[i, j])
            colour = color_desc[index]
            if colour not in sums:
                raise InputError(f"camera raw with colour {colour!r} in its mosaic (only RGB Bayer sensors)")
            site = raw[i::2, j::2]
            clipped[colour] |= site >= white
            sums[colour].append(site - (black[index] - base))
    if any(len(v) == 0 for v in sums.values()):
        raise InputError(f"camera raw mosaic {color_desc!r} is not a Bayer pattern")
    rgb = np.stack([np.where(clipped[c], white, np.mean(sums[c], axis=0)) for c in "RGB"], axis=-1)
    return rgb, base, float(white)


def _read_raw(path: Path) -> tuple[np.ndarray, dict]:
    """A camera raw frame as 2×2 superpixels in the sensor's digital numbers (rawpy)."""
    try:
        import rawpy
    except ImportError:
        raise InputError(f"{path}: camera raw needs rawpy (pip install 'dilumen[raw]')") from None
    try:
        with rawpy.imread(str(path)) as raw:
            if raw.raw_type != rawpy.RawType.Flat:
                raise InputError(f"{path}: camera raw without a Bayer mosaic (e.g. Foveon) is not supported")
            mosaic = raw.raw_image_visible.copy()
            pattern = np.asarray(raw.raw_pattern)
            desc = raw.color_desc.decode("ascii")
            black = np.asarray(raw.black_level_per_channel, np.float64)
            white = float(raw.white_level)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - rawpy raises many kinds
        raise InputError(f"{path}: cannot read camera raw ({e})") from None
    if pattern.shape != (2, 2):
        raise InputError(f"{path}: camera raw with a {pattern.shape[0]}×{pattern.shape[1]} colour tile "
                         "(only 2×2 Bayer mosaics)")
    try:
        rgb, base, white = bayer_superpixels(mosaic, pattern, desc, black, white)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    meta = {"channels": ("R", "G", "B"), "format": "raw", "bits": 16, "black_level": base, "white_level": white}
    try:  # EXIF through OpenImageIO (a DNG, and most raw formats, carry ExposureTime)
        _, m = read_image(path)
        meta.update({key: m[key] for key in _EXPOSURE_KEYS if key in m})
    except InputError:
        pass
    return rgb, meta


def _read_frame(path: Path) -> tuple[np.ndarray, dict]:
    if path.suffix.lower() in RAW_EXTENSIONS:
        return _read_raw(path)
    try:
        return read_image(path)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001
        raise InputError(f"{path}: cannot read ({e})") from None


def _exposure_of(path: Path, meta: dict) -> float:
    for key in _EXPOSURE_KEYS:
        if key in meta:
            try:
                t = float(meta[key])
            except (TypeError, ValueError):
                continue
            if math.isfinite(t) and t > 0:
                return t
    raise InputError(f"{path}: no exposure time (no EXIF ExposureTime, and no stack.toml lists it)")


def _parse_manifest(folder: Path) -> dict:
    path = folder / "stack.toml"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({e})") from None
    for key in data:
        if key not in _TOP_KEYS:
            raise InputError(f"{path}: unknown key {key!r}")
    if "response" in data and data["response"] not in ("linear", "srgb", "calibrate"):
        raise InputError(f"{path}: response must be linear, srgb or calibrate, got {data['response']!r}")
    for key in ("black_level", "white_level"):
        if key in data and (isinstance(data[key], bool) or not isinstance(data[key], (int, float))
                            or not math.isfinite(data[key]) or data[key] < 0):
            raise InputError(f"{path}: {key} must be a non-negative number, got {data[key]!r}")
    frames = data.get("frame", [])
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{path}: no [[frame]] entries")
    seen = set()
    for k, f in enumerate(frames):
        if not isinstance(f, dict):
            raise InputError(f"{path}: frame {k} must be a table")
        for key in f:
            if key not in _FRAME_KEYS:
                raise InputError(f"{path}: frame {k}: unknown key {key!r}")
        if "file" not in f or not isinstance(f["file"], str):
            raise InputError(f"{path}: frame {k}: missing file")
        e = f.get("exposure")
        if e is None:
            raise InputError(f"{path}: frame {f['file']!r}: missing exposure")
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) or e <= 0:
            raise InputError(f"{path}: frame {f['file']!r}: exposure must be a positive number of seconds, got {e!r}")
        # one file is one exposure: listed twice it would count its photons twice (or with two times)
        name = Path(f["file"]).as_posix()
        if name in seen:
            raise InputError(f"{path}: frame {f['file']!r} is listed more than once")
        seen.add(name)
    return data


def read_stack(folder: str | Path, progress=None) -> Stack:
    """Read every frame of a stack folder (or a single HDR image file) and sort by exposure."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder")
    if folder.is_file():  # a single image: an HDR frame (exposure 1 s unless EXIF says otherwise)
        pixels, meta = _read_frame(folder)
        if meta["format"] in ("float", "half", "double") and not np.all(np.isfinite(pixels)):
            raise InputError(f"{folder}: {int(np.sum(~np.isfinite(pixels)))} pixel values are NaN or infinite")
        t = float(meta.get("ExposureTime", 1.0)) if meta["format"] in ("float", "half", "double") else _exposure_of(
            folder, meta)
        frames = [Frame(folder, t, pixels, meta["format"], int(meta["bits"]), tuple(meta["channels"]),
                        meta.get("black_level"), meta.get("white_level"))]
        black, white = _levels(frames, {})
        stack = Stack(folder=folder.parent, frames=frames, channels=tuple(meta["channels"]), black_level=black,
                      white_level=white)
        _check(stack)
        return stack
    manifest = (folder / "stack.toml").exists()
    data = _parse_manifest(folder) if manifest else {}
    if manifest:
        entries = [(folder / f["file"], float(f["exposure"])) for f in data["frame"]]
        for p, _ in entries:
            if not p.exists():
                raise InputError(f"{p}: listed in stack.toml but missing")
    else:
        files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise InputError(f"{folder}: no image files")
        entries = [(p, None) for p in files]
    frames = []
    for p, t in entries:
        pixels, meta = _read_frame(p)
        if t is None:
            t = _exposure_of(p, meta)
        if meta["format"] in ("float", "half", "double") and np.isnan(pixels).any():
            raise InputError(f"{p}: {int(np.isnan(pixels).sum())} pixel values are NaN")
        frames.append(Frame(p, t, pixels, meta["format"], int(meta["bits"]), tuple(meta["channels"]),
                            meta.get("black_level"), meta.get("white_level")))
        if progress is not None:
            progress()
    black, white = _levels(frames, data)
    stack = Stack(folder=folder, frames=sorted(frames, key=lambda f: f.exposure),
                  channels=_channel_names(frames), response=data.get("response"),
                  black_level=black, white_level=white, manifest=manifest)
    _check(stack)
    return stack


def _levels(frames, manifest: dict) -> tuple[float | None, float | None]:
    """Black and white levels: stack.toml's, else (camera raw) the files' own."""
    black, white = manifest.get("black_level"), manifest.get("white_level")
    if frames[0].format == "raw":
        black = black if black is not None else max(f.black_level for f in frames)
        white = white if white is not None else min(f.white_level for f in frames)
    return black, white


def _channel_names(frames) -> tuple[str, ...]:
    first = frames[0]
    n = first.pixels.shape[2]
    names = first.channels
    if not names or len(names) != n:
        names = ("R", "G", "B")[:n] if n <= 3 else tuple(f"C{k}" for k in range(n))
    return tuple(names)


def _check(stack: Stack) -> None:
    first = stack.frames[0]
    for f in stack.frames[1:]:
        if f.pixels.shape[:2] != first.pixels.shape[:2]:
            raise InputError(f"{f.path}: size {f.pixels.shape[1]}×{f.pixels.shape[0]} differs from "
                             f"{first.path.name} ({first.pixels.shape[1]}×{first.pixels.shape[0]})")
        if f.pixels.shape[2] != first.pixels.shape[2]:
            raise InputError(f"{f.path}: {f.pixels.shape[2]} channels, {first.path.name} has {first.pixels.shape[2]}")
        if (f.format, f.bits) != (first.format, first.bits):
            raise InputError(f"{f.path}: {f.format} with {f.bits} bits, {first.path.name} is {first.format} with "
                             f"{first.bits} bits")
    for a, b in zip(stack.frames, stack.frames[1:]):
        if math.isclose(a.exposure, b.exposure, rel_tol=1e-9):
            raise InputError(f"{b.path}: duplicate exposure time {b.exposure:g} s (also {a.path.name})")
    if len(stack.frames) == 1 and not stack.is_float and first.bits <= 8:
        raise InputError(f"{first.path}: a single 8-bit frame is not a high-dynamic-range measurement "
                         "(give a bracketed stack)")
