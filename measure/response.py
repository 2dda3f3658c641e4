"""Camera response: from pixel values to a signal proportional to radiance × exposure.

- ``linear``: raw and linear TIFF: signal = value − black level, clipped values at or
  near the white (saturation) level are unusable.
- ``srgb``: 8-bit sRGB-encoded frames: signal = the IEC 61966-2-1 decoding of value/max,
  in units of the largest code.
- ``calibrate``: the response recovered from the stack itself by the method of Debevec &
  Malik, "Recovering High Dynamic Range Radiance Maps from Photographs", SIGGRAPH 1997:
  least squares for g(z) = ln f⁻¹(z) = ln E + ln Δt over sampled pixels, with a
  second-difference smoothness penalty weighted by the hat function, g fixed at the
  middle code (so the units are those of an exposure that gives the middle code).
  The curve is stored in ``meta.json`` and can be reused for another stack of the same
  camera (``--response-from``), which keeps a reference and a measurement in the same
  units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.errors import InputError
from model.imageio import srgb_decode

from .stack import Stack

__all__ = ["Response", "linear_response", "srgb_response", "calibrate_response", "response_from_meta"]


@dataclass
class Response:
    kind: str
    black_level: float
    white_level: float  # values at or above ``clip_level`` are clipped
    max_code: float
    curve: np.ndarray | None = None  # (levels, C): linear signal per code (calibrate)
    code_step: int = 1  # codes per curve level

    @property
    def clip_level(self) -> float:
        """Values from here up count as clipped: 2 % of the range below the white level for
        linear data; 10 % for encoded 8-bit frames, whose compression rings below 255."""
        if not np.isfinite(self.white_level):
            return np.inf
        margin = 0.98 if self.kind == "linear" else 0.90
        return self.black_level + margin * (self.white_level - self.black_level)

    @property
    def dark_level(self) -> float:
        """Values up to here count as near-black for 8-bit encodings (quantisation and
        compression dominate there)."""
        return 4.0 * self.code_step if self.kind in ("srgb", "calibrate") else -np.inf

    def _table(self, values: np.ndarray):
        """For encoded frames of whole codes, (linear signal, quantisation variance) of every
        code per channel, computed once: two lookups then replace the decoding per sample."""
        if self.kind not in ("srgb", "calibrate") or self.max_code > 65535:
            return None
        v = np.asarray(values)
        if v.ndim != 3 or (v.dtype.kind == "f" and not np.array_equal(v, np.round(v))):
            return None
        key = v.shape[-1]
        cache = self.__dict__.setdefault("_tables", {})
        if key not in cache:
            codes = np.broadcast_to(np.arange(int(self.max_code) + 1, dtype=float)[:, None, None], (
                int(self.max_code) + 1, 1, key))
            cache[key] = (self._decode(codes)[:, 0, :], self._quantization(codes)[:, 0, :])
        return cache[key]

    @staticmethod
    def _lookup(table: np.ndarray, values: np.ndarray) -> np.ndarray:
        codes = np.clip(np.asarray(values), 0, table.shape[0] - 1).astype(np.intp)
        return np.take_along_axis(table, codes.reshape(-1, codes.shape[-1]), axis=0).reshape(codes.shape)

    def linearize(self, values: np.ndarray) -> np.ndarray:
        table = self._table(values)
        return self._decode(values) if table is None else self._lookup(table[0], values)

    def quantization_variance(self, values: np.ndarray) -> np.ndarray:
        """(d signal / d code)² / 12: the variance a rounded code adds, in signal units²."""
        table = self._table(values)
        return self._quantization(values) if table is None else self._lookup(table[1], values)

    def _decode(self, values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, float)
        if self.kind in ("linear", "float"):
            return v - self.black_level
        if self.kind == "srgb":
            return srgb_decode(v / self.max_code) * self.max_code
        levels = np.clip((v // self.code_step).astype(int), 0, self.curve.shape[0] - 1)
        return np.take_along_axis(self.curve, levels.reshape(-1, v.shape[-1]), axis=0).reshape(v.shape)

    def _quantization(self, values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, float)
        if self.kind == "float":
            return np.zeros_like(v)
        if self.kind == "linear":
            return np.full_like(v, 1.0 / 12.0)
        lo = self._decode(np.clip(v - 0.5 * self.code_step, 0, self.max_code))
        hi = self._decode(np.clip(v + 0.5 * self.code_step, 0, self.max_code))
        return ((hi - lo) / self.code_step) ** 2 / 12.0

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "black_level": self.black_level,
             "white_level": None if not np.isfinite(self.white_level) else self.white_level,
             "clip_level": None if not np.isfinite(self.clip_level) else self.clip_level,
             "max_code": self.max_code}
        if self.curve is not None:
            d["curve"] = {"code_step": self.code_step, "signal_per_level": self.curve.tolist(),
                          "method": "Debevec & Malik 1997, smoothness-regularised least squares"}
        return d


def _nominal_max(stack: Stack) -> float:
    if stack.is_float:
        return np.inf
    return float((1 << stack.bits) - 1)


def _detect_white(stack: Stack) -> float:
    """The saturation level: where the longest frame's values pile up, else the nominal maximum."""
    nominal = _nominal_max(stack)
    if not np.isfinite(nominal):
        return nominal
    longest = stack.frames[-1].pixels
    top = float(longest.max())
    if np.mean(longest >= top - 0.5) > 5e-4 and top > 0.25 * nominal:
        return top
    return nominal


def linear_response(stack: Stack, black_level=None, white_level=None) -> Response:
    black = float(black_level if black_level is not None else (stack.black_level or 0.0))
    if stack.is_float:
        return Response("float", black, np.inf, np.inf)
    white = float(white_level if white_level is not None else (stack.white_level or _detect_white(stack)))
    if white <= black:
        raise InputError(f"{stack.folder}: the white level {white:g} is not above the black level {black:g}")
    return Response("linear", black, white, _nominal_max(stack))


def srgb_response(stack: Stack) -> Response:
    if stack.is_float:
        raise InputError(f"{stack.folder}: srgb response given for floating-point frames (use linear)")
    m = _nominal_max(stack)
    return Response("srgb", 0.0, m, m)


def _hat(z, lo, hi):
    mid = 0.5 * (lo + hi)
    return np.where(z <= mid, z - lo, hi - z) + 1.0


def calibrate_response(stack: Stack, samples: int = 300, smoothness: float = 40.0, seed: int = 0) -> Response:
    """Recover the response per channel (Debevec & Malik 1997) from the stack itself."""
    if stack.is_float:
        raise InputError(f"{stack.folder}: calibrate needs integer frames")
    if len(stack.frames) < 3:
        raise InputError(f"{stack.folder}: calibrate needs at least 3 frames, got {len(stack.frames)}")
    m = _nominal_max(stack)
    step = max(1, int(round((m + 1) / 256)))
    levels = int(np.ceil((m + 1) / step))
    codes = [np.clip((f.pixels // step).astype(int), 0, levels - 1) for f in stack.frames]
    log_t = np.log(np.array(stack.exposures))
    n_frames = len(codes)
    h, w, c = codes[0].shape
    rng = np.random.default_rng(seed)
    curve = np.zeros((levels, c))
    mid = levels // 2
    for ch in range(c):
        z = np.stack([cd[..., ch].ravel() for cd in codes])  # (P, pixels)
        varied = (z.max(axis=0) > z.min(axis=0) + 2) & (z.min(axis=0) < levels - 3)
        idx = np.flatnonzero(varied)
        if idx.size < 20:
            raise InputError(f"{stack.folder}: too few pixels change across the frames to calibrate")
        # Pixels spread over the brightness range of the middle frame.
        order = idx[np.argsort(z[n_frames // 2, idx] + rng.uniform(0, 0.5, idx.size))]
        pick = order[np.linspace(0, order.size - 1, min(samples, order.size)).astype(int)]
        zs = z[:, pick]
        n = zs.shape[1]
        n_data = n * n_frames
        a = np.zeros((n_data + 1 + (levels - 2), levels + n))
        b = np.zeros(a.shape[0])
        wts = _hat(zs, 0, levels - 1).T.ravel()  # sample-major: (i, j) → i * n_frames + j
        r = np.arange(n_data)
        sample = np.repeat(np.arange(n), n_frames)
        a[r, zs.T.ravel()] = wts
        a[r, levels + sample] = -wts
        b[:n_data] = wts * np.tile(log_t, n)
        a[n_data, mid] = 1.0  # g(middle code) = 0 fixes the scale
        zz = np.arange(1, levels - 1)
        rr = n_data + 1 + np.arange(levels - 2)
        wz = _hat(zz, 0, levels - 1) * smoothness
        a[rr, zz - 1], a[rr, zz], a[rr, zz + 1] = wz, -2 * wz, wz
        sol = np.linalg.lstsq(a, b, rcond=None)[0]
        g = np.maximum.accumulate(sol[:levels])  # a response is monotonic
        curve[:, ch] = np.exp(g)
    curve[0] = 0.0 * curve[0]  # code 0: no light above the floor the fit cannot see
    return Response("calibrate", 0.0, float(m), float(m), curve=curve, code_step=step)


def response_from_meta(meta: dict, stack: Stack) -> Response:
    """A response stored in another bundle's meta.json (``--response-from``)."""
    r = meta.get("response")
    if not isinstance(r, dict) or "kind" not in r:
        raise InputError("--response-from: the bundle's meta.json holds no response")
    curve = None
    step = 1
    if r.get("curve"):
        curve = np.asarray(r["curve"]["signal_per_level"], float)
        step = int(r["curve"]["code_step"])
        if curve.shape[1] != stack.frames[0].pixels.shape[2]:
            raise InputError("--response-from: the stored curve has a different number of channels")
    white = r.get("white_level")
    return Response(r["kind"], float(r.get("black_level") or 0.0), np.inf if white is None else float(white),
                    float(r.get("max_code") or _nominal_max(stack)), curve, step)
