"""Dilution and mixture predictions with propagated uncertainty.

For a recipe of materials i, each ``volume_ml`` of it in ``total_ml`` of liquid, the
mixture rule of ``model.media`` (coefficients add by volume fraction, the phase function
is the σs-weighted mixture of the components' HG lobes) is applied to every joint draw
of the components' natural-concentration (σa, σs, g): the spread of the results is the
propagated uncertainty, with all correlations within a fit kept (components from
different fits are independent). A single component is a dilution prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.errors import InputError
from model.estimates import MediumEstimate, summarize_draws
from model.media import concentration, mix
from model.medium import Medium

__all__ = ["Component", "predict", "predicted_medium", "format_prediction"]


@dataclass(frozen=True)
class Component:
    estimate: MediumEstimate  # any concentration; converted to natural
    volume_ml: float


def _natural(comp: Component) -> MediumEstimate:
    try:
        return comp.estimate.natural()
    except InputError as exc:
        raise InputError(f"--add {comp.estimate.name}: {exc}") from None


def _recipe(components: list[Component], total_ml: float) -> tuple[list[MediumEstimate], list[float]]:
    """The components at natural concentration and their volume fractions, checked."""
    if not components:
        raise InputError("--add: give at least one material")
    fractions = [concentration(float(c.volume_ml), float(total_ml)) for c in components]
    if sum(fractions) > 1 + 1e-12:
        raise InputError(f"--add: the amounts ({sum(c.volume_ml for c in components):g} ml) exceed --total-ml "
                         f"{total_ml:g}")
    naturals = [_natural(c) for c in components]
    for n in naturals[1:]:
        if n.channels != naturals[0].channels:
            raise InputError(f"--add {n.name}: channels {list(n.channels)} differ from {list(naturals[0].channels)}")
    return naturals, fractions


def predict(components: list[Component], total_ml: float) -> dict:
    """The prediction dictionary of DESIGN.md ("Predictions"): units, channels, estimates with
    std and 90 % intervals, the exact phase function as HG lobes per channel, the recipe."""
    naturals, fractions = _recipe(components, total_ml)
    channels = naturals[0].channels
    # Joint draws: the mixture rule applied draw by draw.
    sigma_a = sum(f * n.draws[..., 0] for f, n in zip(fractions, naturals))
    sigma_s = sum(f * n.draws[..., 1] for f, n in zip(fractions, naturals))
    mean_cos = sum(f * n.draws[..., 1] * n.draws[..., 2] for f, n in zip(fractions, naturals))
    g = np.where(sigma_s > 0, mean_cos / np.where(sigma_s > 0, sigma_s, 1.0), 0.0)
    draws = np.stack([sigma_a, sigma_s, g], axis=-1)  # (C, N, 3)
    medium = _blend(naturals, fractions)
    lobe_w, lobe_g = np.asarray(medium.lobe_weights), np.asarray(medium.lobe_g)
    lobe_names = [n.name for n in naturals for _ in range(n.lobes()[0].shape[1])]
    estimates, phase = {}, {}
    for c, ch in enumerate(channels):
        est = summarize_draws(draws[c])
        # Values are the blend of the components' point estimates; g the lobes' weighted mean cosine.
        est["sigma_a"]["value"] = float(medium.sigma_a[c])
        est["sigma_s"]["value"] = float(medium.sigma_s[c])
        est["sigma_t"]["value"] = float(medium.sigma_a[c] + medium.sigma_s[c])
        est["g"]["value"] = float(np.sum(lobe_w[c] * lobe_g[c]))
        estimates[ch] = est
        phase[ch] = [{"weight": float(w), "g": float(x), "material": lobe_names[j]}
                     for j, (w, x) in enumerate(zip(lobe_w[c], lobe_g[c]))]
    uncertain = any(n.uncertain for n in naturals)
    return {
        "units": "1/mm", "channels": list(channels),
        "name": " + ".join(f"{c.volume_ml:g} ml {n.name}" for c, n in zip(components, naturals)),
        "recipe": [{"material": n.name, "source": n.source, "volume_ml": float(c.volume_ml),
                    "volume_fraction": f} for c, n, f in zip(components, naturals, fractions)],
        "total_ml": float(total_ml), "concentration": None,
        "estimates": estimates, "phase": phase, "uncertain": uncertain,
        "uncertainty": ("propagated from the fits' posterior draws (components independent)" if uncertain else
                        "none stated: the published values of the components carry no uncertainty"),
    }


def predicted_medium(components: list[Component], total_ml: float) -> Medium:
    """The point estimate of the blend as a Medium with every component's lobes."""
    return _blend(*_recipe(components, total_ml))


def _blend(naturals: list[MediumEstimate], fractions: list[float]) -> Medium:
    parts = []
    for n in naturals:
        w, g = n.lobes()
        pt = n.point()
        parts.append(Medium(np.asarray(pt[:, 0]), np.asarray(pt[:, 1]), np.asarray(w, float), np.asarray(g, float)))
    return mix(parts, fractions)


def format_prediction(pred: dict) -> str:
    """A plain-text table of the prediction."""
    lines = [f"{pred['name']} in {pred['total_ml']:g} ml (1/mm; ± one standard deviation, [90 % interval])"]
    for ch in pred["channels"]:
        est = pred["estimates"][ch]
        cells = [f"{k} {est[k]['value']:.4g} ± {est[k]['std']:.2g} [{est[k]['ci90'][0]:.4g}, {est[k]['ci90'][1]:.4g}]"
                 for k in ("sigma_a", "sigma_s", "sigma_t", "g")]
        lobes = ", ".join(f"{lobe['weight']:.3f}×HG({lobe['g']:.3f})" for lobe in pred["phase"][ch])
        lines.append(f"{ch}: " + ", ".join(cells) + f"; phase {lobes}")
    if not pred["uncertain"]:
        lines.append("note: " + pred["uncertainty"])
    return "\n".join(lines)
