"""Image files through OpenImageIO, written atomically.

Every stage reads and writes images, so this small layer sits at the bottom with the
model: HDR images are float32 OpenEXR with named channels; previews are 8-bit sRGB
PNGs tone-mapped for a human. Outputs are written to a temporary name in the target
folder and renamed into place, so a failed command never leaves a partial file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import InputError

__all__ = [
    "atomic_path",
    "atomic_directory",
    "write_image",
    "read_image",
    "write_exr",
    "read_exr",
    "tonemap",
    "write_preview",
    "srgb_encode",
    "srgb_decode",
]


def _oiio():
    import OpenImageIO as oiio  # imported lazily: a heavy module

    return oiio


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same extension); rename it into place on success."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise InputError(f"{path}: the folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix or ".tmp", dir=path.parent or ".")
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_directory(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path``.

    An existing folder at ``path`` is replaced only once the new one is complete.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{path}: the folder {parent} does not exist")
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: exists and is not a folder")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=parent))
    try:
        yield tmp
        if path.exists():
            if not overwrite:
                raise InputError(f"{path}: already exists")
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=parent))
            os.replace(path, old / "x")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_image(
    path: str | Path,
    pixels: np.ndarray,
    channels: tuple[str, ...] | list[str] | None = None,
    attributes: dict[str, Any] | None = None,
    pixel_type: str = "float",
    atomic: bool = True,
) -> None:
    """Write an (H, W, C) array with OpenImageIO (format from the extension).

    ``pixel_type`` is an OpenImageIO type name: "float", "half", "uint16", "uint8".
    """
    oiio = _oiio()
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, getattr(oiio, pixel_type.upper()) if pixel_type != "float" else oiio.FLOAT)
    if channels is not None:
        spec.channelnames = tuple(channels)
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    np_type = {"float": np.float32, "half": np.float16, "uint16": np.uint16, "uint8": np.uint8}[pixel_type]
    data = np.ascontiguousarray(pixels.astype(np_type))

    def _write(target: Path) -> None:
        out = oiio.ImageOutput.create(str(path))
        if out is None:
            raise InputError(f"{path}: cannot write this image format ({oiio.geterror()})")
        if not out.open(str(target), spec):
            raise InputError(f"{path}: cannot write ({out.geterror()})")
        ok = out.write_image(data)
        out.close()
        if not ok:
            raise InputError(f"{path}: writing failed ({out.geterror()})")

    if atomic:
        with atomic_path(path) as tmp:
            _write(tmp)
    else:
        _write(Path(path))


def read_image(path: str | Path, as_float: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """Read an image: pixels (H, W, C) and a dict of metadata.

    The metadata holds ``channels`` (names), ``format`` (the file's pixel type, e.g.
    "uint16"), ``bits`` (bits per sample) and every attribute OpenImageIO reports
    (EXIF ExposureTime among them). With ``as_float`` integer files are returned in
    their own digital numbers as float64 (not normalised).
    """
    oiio = _oiio()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: not a readable image ({oiio.geterror().strip() or 'unknown format'})")
    try:
        spec = inp.spec()
        fmt = str(spec.format)
        native = {"uint8": np.uint8, "uint16": np.uint16, "uint32": np.uint32, "half": np.float16,
                  "float": np.float32, "double": np.float64}.get(fmt)
        if native is None:
            raise InputError(f"{path}: unsupported pixel type {fmt}")
        data = inp.read_image(0, 0, 0, spec.nchannels, getattr(oiio, fmt.upper()) if fmt != "float" else oiio.FLOAT)
        if data is None:
            raise InputError(f"{path}: cannot read pixels ({inp.geterror()})")
        meta: dict[str, Any] = {
            "channels": tuple(spec.channelnames),
            "format": fmt,
            "bits": int(spec.get_int_attribute("oiio:BitsPerSample", np.dtype(native).itemsize * 8)),
            "width": spec.width,
            "height": spec.height,
        }
        for attr in spec.extra_attribs:
            try:
                meta[attr.name] = spec.getattribute(attr.name)
            except Exception:  # noqa: BLE001 - exotic attribute types are not needed
                pass
    finally:
        inp.close()
    data = np.asarray(data).reshape(spec.height, spec.width, spec.nchannels)
    if as_float:
        data = data.astype(np.float64)
    return data, meta


def write_exr(path: str | Path, pixels: np.ndarray, channels, attributes: dict[str, Any] | None = None) -> None:
    """float32 OpenEXR with named channels, atomically."""
    write_image(path, np.asarray(pixels, np.float32), channels, attributes, "float")


def read_exr(path: str | Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Pixels (float64) and channel names of an HDR image; NaN or ±inf is an error."""
    data, meta = read_image(path)
    if not np.all(np.isfinite(data)):
        bad = int(np.sum(~np.isfinite(data)))
        raise InputError(f"{path}: {bad} pixel values are NaN or infinite")
    return data, meta["channels"]


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → sRGB-encoded [0, 1] (IEC 61966-2-1)."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] → linear [0, 1] (IEC 61966-2-1)."""
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def tonemap(hdr: np.ndarray, percentile: float = 99.0) -> np.ndarray:
    """HDR (H, W, C) → 8-bit sRGB for viewing: exposure from a percentile, Reinhard curve.

    The exposure puts the given percentile of the positive pixel values at 0.5 after the
    Reinhard curve x/(1 + x), so that the faint glow is visible and the bulb saturates.
    One or two channels are shown as grey; more than three keep the first three.
    """
    img = np.asarray(hdr, np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] in (1, 2):
        img = np.repeat(img[:, :, :1], 3, axis=2)
    img = np.maximum(img[:, :, :3], 0.0)
    positive = img[img > 0]
    scale = 1.0 / np.percentile(positive, percentile) if positive.size else 1.0
    x = img * scale
    return np.round(255.0 * srgb_encode(x / (1.0 + x))).astype(np.uint8)


def write_preview(path: str | Path, hdr: np.ndarray) -> None:
    """A tone-mapped 8-bit PNG (or JPEG) preview of an HDR image, atomically."""
    write_image(path, tonemap(hdr), ("R", "G", "B"), None, "uint8")
