"""Renderer-ready homogeneous media: Mitsuba 3 and pbrt-v4.

Mitsuba 3 (``homogeneous``): ``albedo`` σs/σt as RGB in [0, 1]; ``sigma_t`` as RGB must
lie in [0, 1] as well (Mitsuba's RGB reflectance spectra), so the extinction is written
as σt / max(σt) with ``scale`` = max(σt) converted to the scene's length unit. Mitsuba's
``hg`` phase function has one g for all channels: the export uses the σs-weighted mean
of the channels' mean cosines, Σ σs,c g_c / Σ σs,c (the g of the light-weighted average
scattering event), and states every channel's g and the largest difference in an XML
comment. A blend of several HG lobes becomes nested ``blendphase`` elements whose weights
are the lobes' σs-weighted shares averaged over the channels (``blendphase`` takes one
weight for all channels).

pbrt-v4 (``MakeNamedMedium ... "homogeneous"``): ``sigma_a`` and ``sigma_s`` as RGB
(pbrt-v4 reads them as unbounded RGB spectra, so no normalisation), ``scale`` for the
length unit, and one ``g``: pbrt-v4's homogeneous medium has a single HG lobe, so a
blend is reduced to the lobe with the same σs-weighted mean cosine.

Coefficients are stored per mm; ``units="m"`` writes them per metre (× 1000).
"""

from __future__ import annotations

import numpy as np

from model.errors import InputError
from model.estimates import MediumEstimate

__all__ = ["export_mitsuba", "export_pbrt", "UNIT_SCALE", "single_g", "blend_lobes"]

UNIT_SCALE = {"mm": 1.0, "m": 1000.0}


def _rgb(est: MediumEstimate) -> np.ndarray:
    if est.n_channels != 3:
        raise InputError(f"{est.name}: renderer exports need three channels (R, G, B), it has "
                         f"{est.n_channels} ({', '.join(est.channels)})")
    return est.point()


def _unit(units: str) -> float:
    if units not in UNIT_SCALE:
        raise InputError(f"--units: {units!r} is not one of mm, m")
    return UNIT_SCALE[units]


def single_g(est: MediumEstimate) -> tuple[float, np.ndarray]:
    """(σs-weighted mean cosine over channels, per-channel mean cosines)."""
    pt = _rgb(est)
    w, g = est.lobes()
    g_ch = np.sum(w * g, axis=-1) / np.sum(w, axis=-1)
    s = pt[:, 1]
    g_all = float(np.sum(s * g_ch) / np.sum(s)) if np.sum(s) > 0 else float(np.mean(g_ch))
    return g_all, g_ch


def blend_lobes(est: MediumEstimate) -> tuple[np.ndarray, np.ndarray]:
    """Channel-averaged lobe shares (weights summing to 1) and the lobes' g."""
    w, g = est.lobes()
    s = est.point()[:, 1:2]
    share = (w / np.sum(w, axis=-1, keepdims=True) * s).sum(axis=0)
    share = share / share.sum() if share.sum() > 0 else np.full(w.shape[1], 1.0 / w.shape[1])
    g_lobe = g.mean(axis=0)  # blendphase lobes have one g each: the channel mean of each lobe's g
    return share, g_lobe


def _phase_xml(shares, gs, indent) -> list[str]:
    pad = " " * indent
    if len(shares) == 1:
        return [f'{pad}<phase type="hg">', f'{pad}    <float name="g" value="{gs[0]:.9g}"/>', f"{pad}</phase>"]
    rest = 1.0 - shares[0]
    inner_shares = np.asarray(shares[1:]) / rest if rest > 0 else np.full(len(shares) - 1, 1.0 / (len(shares) - 1))
    # blendphase: (1 − weight) · phase_0 + weight · phase_1
    return ([f'{pad}<phase type="blendphase">', f'{pad}    <float name="weight" value="{rest:.9g}"/>']
            + _phase_xml(shares[:1], gs[:1], indent + 4) + _phase_xml(inner_shares, gs[1:], indent + 4)
            + [f"{pad}</phase>"])


def export_mitsuba(est: MediumEstimate, units: str = "mm", medium_id: str | None = None) -> str:
    """A standalone ``<medium type="homogeneous" version="3.0.0">`` element for Mitsuba 3."""
    pt = _rgb(est)
    k = _unit(units)
    sigma_t = (pt[:, 0] + pt[:, 1]) * k
    top = float(sigma_t.max())
    if top <= 0:
        raise InputError(f"{est.name}: zero extinction in every channel; nothing to export")
    albedo = np.where(sigma_t > 0, pt[:, 1] * k / np.where(sigma_t > 0, sigma_t, 1.0), 0.0)
    g_all, g_ch = single_g(est)
    shares, g_lobes = blend_lobes(est)
    ident = medium_id or "".join(ch if ch.isalnum() else "_" for ch in est.name.lower()).strip("_") or "medium"
    lines = [f'<medium type="homogeneous" version="3.0.0" id="{ident}">',
             f"    <!-- {_esc(est.name)}: dilumen export, coefficients per {units} of scene length -->",
             f"    <!-- sigma_t = scale * sigma_t_rgb = {', '.join(f'{v:.6g}' for v in sigma_t)} per {units}; "
             f"albedo = sigma_s / sigma_t -->",
             f"    <!-- per-channel g (R, G, B) = {', '.join(f'{v:.4f}' for v in g_ch)}; Mitsuba's hg takes one g: "
             f"sigma_s-weighted mean {g_all:.4f} used (largest difference "
             f"{float(np.max(np.abs(g_ch - g_all))):.4f}) -->",
             f'    <rgb name="albedo" value="{", ".join(f"{v:.9g}" for v in albedo)}"/>',
             f'    <rgb name="sigma_t" value="{", ".join(f"{v / top:.9g}" for v in sigma_t)}"/>',
             f'    <float name="scale" value="{top:.9g}"/>']
    if len(shares) == 1:
        lines += _phase_xml([1.0], [g_all], 4)
    else:
        lines.append("    <!-- blend of HG lobes; weights are the lobes' sigma_s shares and g "
                     "the lobes' g, both averaged over channels -->")
        lines += _phase_xml(list(shares), list(g_lobes), 4)
    lines.append("</medium>")
    return "\n".join(lines) + "\n"


def export_pbrt(est: MediumEstimate, units: str = "mm", name: str | None = None) -> str:
    """A pbrt-v4 ``MakeNamedMedium`` block of type ``homogeneous``."""
    pt = _rgb(est)
    k = _unit(units)
    g_all, g_ch = single_g(est)
    label = name or est.name
    return "\n".join([
        f"# {est.name}: dilumen export, coefficients per {units} of scene length",
        f"# per-channel g (R, G, B) = {', '.join(f'{v:.4f}' for v in g_ch)}; pbrt-v4's homogeneous medium takes one "
        f"g: sigma_s-weighted mean {g_all:.4f} used",
        f'MakeNamedMedium "{label}"',
        '    "string type" [ "homogeneous" ]',
        f'    "rgb sigma_a" [ {" ".join(f"{v * k:.9g}" for v in pt[:, 0])} ]',
        f'    "rgb sigma_s" [ {" ".join(f"{v * k:.9g}" for v in pt[:, 1])} ]',
        '    "float scale" [ 1 ]',
        f'    "float g" [ {g_all:.9g} ]',
    ]) + "\n"


def _esc(text: str) -> str:
    return text.replace("--", "- -").replace("<", "(").replace(">", ")")
