"""From a stack folder to the measurement bundle: read, linearise, align, estimate the
noise, merge, locate the bulb (``dilumen measure``)."""

from __future__ import annotations

import math

import numpy as np

from model.bundle import estimate_variance, read_bundle
from model.errors import InputError

from .align import PAIR_SPAN, apply_shifts, estimate_shifts, frame_disagreement
from .merge import NoiseModel, estimate_noise, merge_exposures, predicted_rate
from .response import Response, calibrate_response, linear_response, response_from_meta, srgb_response
from .source import locate_source
from .stack import Stack, read_stack

__all__ = ["measure_stack", "choose_response"]

UNITS = {
    "linear": "digital numbers above the black level per second",
    "srgb": "sRGB-decoded code values (full scale = the largest code) per second",
    "calibrate": "exposure of the recovered response (the middle code = 1) per second",
    "float": "the input's own units per second",
}


def choose_response(stack: Stack, requested: str | None, black_level=None, white_level=None,
                    response_meta: dict | None = None) -> Response:
    if response_meta is not None:
        return response_from_meta(response_meta, stack)
    kind = requested or stack.response
    if kind is None:
        kind = "linear" if (stack.is_float or stack.bits > 8) else "srgb"
    if stack.is_float and kind != "linear":
        raise InputError(f"{stack.folder}: floating-point frames are linear already (response {kind!r} given)")
    if kind == "linear":
        return linear_response(stack, black_level, white_level)
    if kind == "srgb":
        return srgb_response(stack)
    if kind == "calibrate":
        return calibrate_response(stack)
    raise InputError(f"unknown response {kind!r} (linear, srgb or calibrate)")


def _dark_signals(dark_path, stack: Stack):
    dark = read_stack(dark_path)
    if dark.frames[0].pixels.shape != stack.frames[0].pixels.shape:
        raise InputError(f"{dark_path}: dark frames of shape {dark.frames[0].pixels.shape} do not match "
                         f"{stack.frames[0].pixels.shape}")
    out = []
    for f in stack.frames:
        match = [d for d in dark.frames if math.isclose(d.exposure, f.exposure, rel_tol=1e-3)]
        if not match:
            raise InputError(f"{dark_path}: no dark frame with the exposure of {f.path.name} ({f.exposure:g} s)")
        out.append(match[0].pixels)
    return out


def measure_stack(path, response: str | None = None, black_level=None, white_level=None, dark=None,
                  align: str = "auto", response_meta: dict | None = None, variance=None, progress=None):
    """Merge a stack (folder, or one HDR image) into (radiance, variance, channels, meta)."""
    stack = read_stack(path)
    channels = stack.channels
    resp = choose_response(stack, response, black_level, white_level, response_meta)
    frames = stack.frames
    exposures = np.array(stack.exposures)
    meta = {"software": "dilumen", "stack": str(path), "channels": list(channels),
            "frames": [{"file": f.path.name, "exposure": f.exposure} for f in frames],
            "response": resp.to_dict(), "units": UNITS[resp.kind]}
    if variance is not None and len(frames) > 1:
        raise InputError("--variance goes with a single HDR image, not a stack")
    if len(frames) == 1:
        f = frames[0]
        radiance = resp.linearize(f.pixels) / f.exposure
        if variance is not None:
            var = read_bundle(f.path, variance).variance / f.exposure**2
            meta["variance"] = f"from {variance}"
        else:
            var = estimate_variance(radiance)
            meta["variance"] = "estimated from the image (one frame)"
        meta.update(noise_model=None, alignment={"applied": False},
                    saturation={"clipped_in_shortest": 0, "dark_in_longest": 0, "valid_fraction": 1.0},
                    source=locate_source(radiance))
        return radiance, var, channels, meta
    raw = [f.pixels for f in frames]
    if dark is not None:
        if resp.kind != "linear":
            raise InputError("--dark needs a linear response")
        darks = _dark_signals(dark, stack)
        signals = [r - d for r, d in zip(raw, darks)]
        meta["dark"] = str(dark)
    else:
        signals = [resp.linearize(r) for r in raw]
    if progress:
        progress("linearised")
    clipped = [r >= resp.clip_level for r in raw]
    unusable = [r <= resp.dark_level for r in raw]
    quant = [resp.quantization_variance(r) for r in raw]
    saturation = float(np.max(resp.linearize(np.full((1, 1, len(channels)), resp.clip_level)))) if np.isfinite(
        resp.clip_level) else np.inf
    # Alignment on every unclipped sample (dark ones included, see measure.align).
    usable = [(~c) & (~u) for c, u in zip(clipped, unusable)]
    if align == "off":
        shifts, ref, fit = [(0.0, 0.0)] * len(frames), 0, {}
    else:
        # auto: first the chain of neighbouring frames (a third of the registrations); the
        # redundant network, whose consistency decides, only if that chain finds motion.
        pairs = {}
        shifts, ref, fit = estimate_shifts(signals, exposures, usable, saturation, span=1 if align == "auto" else PAIR_SPAN,
                                           registrations=pairs)
        if align == "auto" and max(max(abs(dy), abs(dx)) for dy, dx in shifts) > 0.05:
            shifts, ref, fit = estimate_shifts(signals, exposures, usable, saturation, registrations=pairs)
    moved = max(max(abs(dy), abs(dx)) for dy, dx in shifts)
    consistent = fit.get("rms", np.inf) < 0.25
    shifted = None
    if align == "auto" and moved > 0.1 and consistent:
        # Shifts are believed only if they make the frames agree better than they did.
        shifted = apply_shifts(signals, shifts)
        before = frame_disagreement(signals, exposures, usable)
        after = frame_disagreement(shifted, exposures, apply_shifts(usable, shifts))
        if not after < 0.9 * before:
            shifted = None
            if moved > 1.0:
                meta.setdefault("warnings", []).append(
                    f"frames appear to move by up to {moved:.1f} px, but shifting them makes them disagree more "
                    f"(normalised squared difference {before:.2f} -> {after:.2f}): not aligned; use --align on "
                    f"to force it")
    if align == "auto" and moved > 0.1 and not consistent:
        meta.setdefault("warnings", []).append(
            f"frames appear to move by up to {moved:.1f} px but the registrations disagree "
            f"(rms {fit.get('rms', float('nan')):.2f} px): not aligned; use --align on to force it")
    applied = align == "on" or shifted is not None
    if applied:
        signals = shifted if shifted is not None else apply_shifts(signals, shifts)
        clipped = apply_shifts(clipped, shifts)
        unusable = apply_shifts(unusable, shifts)
        quant = apply_shifts(quant, shifts, order=0)
    meta["alignment"] = {"applied": bool(applied), "reference_frame": frames[ref].path.name,
                         "network_rms_px": fit.get("rms"), "rejected_pairs": fit.get("outliers"),
                         "shifts_px": [{"file": f.path.name, "dy": dy, "dx": dx} for f, (dy, dx) in
                                       zip(frames, shifts)], "method": "cross-correlation, then Gauss-Newton on asinh radiance, network of frame pairs"}
    if progress:
        progress("aligned")
    # A pixel clipped at one exposure is clipped at every longer one (frames are sorted; in
    # the aligned frames, where a pixel is one point of the scene).
    clipped = list(np.logical_or.accumulate(np.stack(clipped), axis=0))
    usable = [(~c) & (~u) for c, u in zip(clipped, unusable)]
    noise = estimate_noise(signals, exposures, usable, quant, saturation, relative=resp.kind in ("srgb", "calibrate"))
    if not np.all(noise.alpha + noise.beta > 0):
        noise = NoiseModel(np.maximum(noise.alpha, 1e-12), np.maximum(noise.beta, 1e-12), noise.kappa, noise.method)
    rate = predicted_rate(signals, exposures, usable, noise, quant)
    meta["noise_model"] = noise.to_dict(UNITS[resp.kind].replace(" per second", ""))
    result = merge_exposures(signals, exposures, clipped, quant, noise, saturation=saturation, unusable=unusable,
                             rate=rate)
    if progress:
        progress("merged")
    n = result.radiance[..., 0].size
    valid = np.isfinite(result.variance).all(axis=-1)
    if not valid.any():
        what = "clipped in the shortest frame" if result.clipped.all() else "clipped or dark in every frame"
        raise InputError(f"{path}: every pixel is {what}: nothing to merge")
    meta["saturation"] = {
        "clipped_in_shortest": int(result.clipped.any(axis=-1).sum()),
        "dark_in_longest": int(result.dark.any(axis=-1).sum()),
        "valid_fraction": float(np.isfinite(result.variance).all(axis=-1).sum() / n),
        "clip_level": None if not np.isfinite(resp.clip_level) else resp.clip_level,
        "invalid": "variance = inf; radiance is a lower bound where clipped",
    }
    meta["source"] = locate_source(result.radiance, result.clipped)
    return result.radiance, result.variance, channels, meta
