"""Measured media with their uncertainty, as the later stages use them.

A :class:`MediumEstimate` is a medium known through draws of (σa, σs, g) per channel:
the posterior draws a fit wrote (``posterior.npz`` beside ``fit.json``: emcee chains or
the Laplace approximation), a Gaussian from the covariance or the standard deviations in
``fit.json`` when the draws are missing, or a published material of the database (its
values carry no stated uncertainty: the draws are all equal). Draws are at the
concentration the medium was measured at, or at natural concentration; the dilution rule
σ(c) = c · σ_natural (DESIGN.md) moves them between the two. Predictions of mixtures carry
their exact phase function as HG lobes (``lobe_weights``, ``lobe_g``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .materials import PUBLISHED_TOTAL_ML, find_material

__all__ = ["MediumEstimate", "load_estimate", "summarize_draws", "draw_std", "N_DRAWS"]

N_DRAWS = 4000
PARAMS = ("sigma_a", "sigma_s", "g")


def draw_std(x: np.ndarray, center: float) -> float:
    """Standard deviation of draws; exactly 0 for equal draws (published values), not rounding."""
    std = float(np.std(x)) if np.size(x) > 1 else 0.0
    return 0.0 if std <= 1e-12 * abs(center) else std


def summarize_draws(draws: np.ndarray) -> dict:
    """value (median), std and central 90 % interval of σa, σs, σt, g from (N, 3) draws."""
    phys = {"sigma_a": draws[:, 0], "sigma_s": draws[:, 1], "sigma_t": draws[:, 0] + draws[:, 1], "g": draws[:, 2]}
    out = {}
    for key, x in phys.items():
        lo, hi = np.percentile(x, [5, 95])
        value = float(np.median(x))
        out[key] = {"value": value, "std": draw_std(x, value), "ci90": [float(lo), float(hi)]}
    return out


def shortest_interval(x: np.ndarray, mass: float = 0.9) -> list[float]:
    """The shortest interval holding ``mass`` of the draws ``x`` (the highest-density
    interval of a unimodal posterior). For a coefficient whose posterior piles up at its
    bound 0 it starts at 0, where a central interval would exclude the bound and a truth
    near it."""
    x = np.sort(np.asarray(x, float))
    n = len(x)
    k = max(int(np.ceil(mass * n)), 1)
    if n == 0:
        return [float("nan"), float("nan")]
    if k >= n:
        return [float(x[0]), float(x[-1])]
    widths = x[k - 1:] - x[:n - k + 1]
    i = int(np.argmin(widths))
    return [float(x[i]), float(x[i + k - 1])]


@dataclass(frozen=True)
class MediumEstimate:
    """Draws (C, N, 3) of (σa, σs, g) per channel, at volume fraction ``fraction`` of the
    material (1 = natural concentration; None when unknown, e.g. a predicted blend)."""

    name: str
    channels: tuple[str, ...]
    draws: np.ndarray
    fraction: float | None
    concentration: dict | None = None  # {"volume_ml", "total_ml"} of the measurement, when known
    lobe_weights: np.ndarray | None = None  # (C, K) exact phase function of a blend
    lobe_g: np.ndarray | None = None
    source: str = ""
    uncertain: bool = True  # False for published values given without uncertainty
    values: np.ndarray | None = None  # (C, 3) the stated point estimates, at ``fraction``

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def at_fraction(self, fraction: float) -> "MediumEstimate":
        """The same material at another volume fraction (dilution rule; g unchanged)."""
        if self.fraction is None:
            raise InputError(f"{self.name}: its concentration is unknown, so it cannot be diluted "
                             "(give the fit's --volume-ml)")
        k = fraction / self.fraction
        d = self.draws.copy()
        d[..., :2] *= k
        v = None
        if self.values is not None:
            v = self.values.copy()
            v[:, :2] *= k
        return replace(self, draws=d, fraction=fraction, values=v)

    def natural(self) -> "MediumEstimate":
        return self.at_fraction(1.0)

    def point(self) -> np.ndarray:
        """(C, 3) point estimates of σa, σs, g: the stated values, else the draws' medians."""
        return self.values if self.values is not None else np.median(self.draws, axis=1)

    def lobes(self) -> tuple[np.ndarray, np.ndarray]:
        """(C, K) HG lobe weights and mean cosines (one lobe unless this is a blend)."""
        if self.lobe_weights is not None:
            return self.lobe_weights, self.lobe_g
        return np.ones((self.n_channels, 1)), self.point()[:, 2:3]

    def estimates(self) -> dict:
        return {ch: summarize_draws(self.draws[c]) for c, ch in enumerate(self.channels)}


def _fit_file(spec: str) -> Path | None:
    p = Path(spec)
    if p.is_dir():
        return p / "fit.json" if (p / "fit.json").is_file() else None
    if p.suffix.lower() == ".json":
        return p
    return None


def _gaussian_draws(mean: np.ndarray, cov: np.ndarray, rng, n: int) -> np.ndarray:
    x = rng.multivariate_normal(mean, cov, size=n, method="eigh")
    # The priors' support: σa ≥ 0, σs > 0, |g| < 1 (reflect rather than drop, to keep n).
    x[:, 0] = np.abs(x[:, 0])
    x[:, 1] = np.abs(x[:, 1])
    x[:, 2] = np.clip(x[:, 2], -0.999999, 0.999999)
    return x


def _check_estimate(path: Path, ch: str, est: dict) -> None:
    """The physical range of one channel's estimates: finite values and stds, σa, σs and
    the stds ≥ 0, |g| < 1 (an exported medium with g = 1.5 is no medium)."""
    for k in PARAMS:
        value, std = float(est[k]["value"]), float(est[k].get("std", 0.0))
        if not (np.isfinite(value) and np.isfinite(std)) or std < 0:
            raise InputError(f"{path}: estimates.{ch}.{k}: value and std must be finite and the std ≥ 0, "
                             f"got {value!r} ± {std!r}")
        if (k == "g" and not -1.0 < value < 1.0) or (k != "g" and value < 0):
            raise InputError(f"{path}: estimates.{ch}.{k}.value {value!r} is outside its physical range "
                             f"({'-1 < g < 1' if k == 'g' else '≥ 0'})")


def _from_json(path: Path, seed: int) -> MediumEstimate:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("estimates"), dict) or "channels" not in data:
        raise InputError(f"{path}: not a dilumen fit.json or prediction (no 'channels' and 'estimates')")
    if data.get("units", "1/mm") != "1/mm":
        raise InputError(f"{path}: units must be '1/mm', got {data['units']!r}")
    channels = tuple(data["channels"])
    rng = np.random.default_rng(seed)
    npz = path.parent / "posterior.npz"
    draws, values = [], []
    try:
        stored = np.load(npz) if npz.is_file() and "phase" not in data else None
        for ch in channels:
            est = data["estimates"][ch]
            values.append([float(est[k]["value"]) for k in PARAMS])
            _check_estimate(path, ch, est)
            if stored is not None and ch in stored:
                d = np.asarray(stored[ch], float)
                d = d[rng.choice(len(d), N_DRAWS)] if len(d) != N_DRAWS else d
            else:
                mean = np.array([float(est[k]["value"]) for k in PARAMS])
                cov = data.get("covariance", {}).get(ch, {}).get("matrix")
                cov = np.asarray(cov, float) if cov is not None else np.diag([float(est[k]["std"]) ** 2
                                                                               for k in PARAMS])
                d = _gaussian_draws(mean, cov, rng, N_DRAWS)
            draws.append(d)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: missing or malformed estimate ({exc})") from None
    conc = data.get("concentration")
    fraction = None
    if isinstance(conc, dict):
        try:
            volume, total = float(conc["volume_ml"]), float(conc["total_ml"])
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{path}: concentration needs numbers volume_ml and total_ml, got {conc!r}") from None
        if not (np.isfinite(volume) and np.isfinite(total) and 0 < volume <= total):
            raise InputError(f"{path}: concentration: volume_ml {volume!r} must be positive and at most "
                             f"total_ml {total!r}")
        fraction = volume / total
    lobe_w = lobe_g = None
    if isinstance(data.get("phase"), dict):
        try:
            lobes = [list(data["phase"][ch]) for ch in channels]
            k = max(len(x) for x in lobes)
            lobe_w, lobe_g = np.zeros((len(channels), k)), np.zeros((len(channels), k))
            for c, x in enumerate(lobes):
                for j, lobe in enumerate(x):
                    lobe_w[c, j], lobe_g[c, j] = float(lobe["weight"]), float(lobe["g"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: malformed phase (HG lobes of weight and g per channel: {exc!r})") from None
        for c, x in enumerate(lobes):
            # weights written with three digits (1/3 as 0.333) still sum to 1 within 1e-3
            if not (x and np.all(lobe_w[c] >= 0) and abs(lobe_w[c].sum() - 1.0) < 1e-3
                    and np.all(np.abs(lobe_g[c]) < 1)):
                raise InputError(f"{path}: phase.{channels[c]}: HG lobes need weights ≥ 0 that sum to 1 and "
                                 f"-1 < g < 1, got {x!r}")
    name = data.get("name") or (data.get("material") or {}).get("name") or path.parent.name or path.stem
    return MediumEstimate(name=str(name), channels=channels, draws=np.stack(draws), fraction=fraction,
                          concentration=conc if isinstance(conc, dict) else None, lobe_weights=lobe_w, lobe_g=lobe_g,
                          source=str(path), uncertain=bool(data.get("uncertain", True)), values=np.asarray(values))


def load_estimate(spec: str, seed: int = 0) -> MediumEstimate:
    """A fit (its folder or fit.json), a prediction JSON, or a database material by name."""
    path = _fit_file(spec)
    if path is not None:
        return _from_json(path, seed)
    try:
        m = find_material(spec)
    except InputError:
        if Path(spec).exists():
            raise InputError(f"{spec}: neither a fit folder with fit.json nor a JSON file") from None
        raise
    point = np.stack([m.sigma_a, m.sigma_s, m.g], axis=-1)
    draws = np.repeat(point[:, None, :], N_DRAWS, axis=1)
    return MediumEstimate(name=m.name, channels=m.channels, draws=draws, fraction=1.0,
                          concentration={"volume_ml": m.volume_ml, "total_ml": PUBLISHED_TOTAL_ML},
                          source="Narasimhan et al. 2006, Table 1", uncertain=False, values=point)
