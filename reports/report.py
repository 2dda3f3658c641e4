"""One self-contained HTML page per fit: the evidence behind the numbers.

From a fit folder (``fit.json``, ``posterior.npz``, ``measured.exr``, ``model.exr``,
``residual.exr``, as ``dilumen fit`` writes them): the measured photograph beside the
fitted model (one shared tone map, so that they compare), the normalised residual map
(measurement − model)/σ per channel, radial profiles about the bulb's image per channel
(the glow's fall-off is where σs and g show), the corner plot of the posterior of
(σa, σs, g) per channel (matplotlib and corner), the estimates table and every warning.
Images are embedded as base64 PNGs, so the page is one file.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from model.errors import InputError
from model.imageio import read_image

__all__ = ["build_report"]


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(b64: str, alt: str) -> str:
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}"/><figcaption>' \
           f'{html.escape(alt)}</figcaption></figure>'


def _read(folder: Path, name: str) -> np.ndarray:
    p = folder / name
    if not p.is_file():
        raise InputError(f"{p}: missing (a fit folder written by `dilumen fit` has it)")
    pixels, _ = read_image(p)  # NaN marks masked pixels here
    return np.asarray(pixels, float)


def _images(measured, model, channels):
    """Both images on one logarithmic tone map (four decades below the model's 99.5th percentile)."""
    import matplotlib.pyplot as plt

    finite = np.where(np.isfinite(measured), measured, 0.0)
    positive = model[model > 0]
    top = float(np.percentile(positive, 99.5)) if positive.size else 1.0

    def tone(x):
        v = np.clip((np.log10(np.maximum(x, 1e-30) / top) + 4.0) / 4.0, 0.0, 1.0)
        return v if v.shape[-1] == 3 else v.mean(axis=-1)

    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    for ax, img, title in zip(axes, (finite, model), ("measured", "model")):
        t = tone(img)
        ax.imshow(t, cmap=None if t.ndim == 3 else "gray", vmin=0, vmax=1)
        ax.set_title(title)
        ax.axis("off")
    return _png(fig)


def _residuals(resid, channels):
    import matplotlib.pyplot as plt

    n = len(channels)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2), squeeze=False)
    for c, ch in enumerate(channels):
        im = axes[0, c].imshow(resid[..., c], cmap="RdBu_r", vmin=-5, vmax=5)
        axes[0, c].set_title(ch)  # the caption says what is shown: titles per panel collided
        axes[0, c].axis("off")
    fig.colorbar(im, ax=axes[0, :].tolist(), shrink=0.8, label="(measured − model) / σ")
    return _png(fig)


def _profiles(measured, model, channels):
    import matplotlib.pyplot as plt

    h, w, n = model.shape
    peak = np.unravel_index(np.argmax(model.sum(axis=-1)), (h, w))
    yy, xx = np.mgrid[:h, :w]
    r = np.hypot(yy - peak[0], xx - peak[1]).astype(int)
    fig, axes = plt.subplots(1, n, figsize=(3.4 * n, 3.0), squeeze=False)
    for c, ch in enumerate(channels):
        m = measured[..., c]
        ok = np.isfinite(m)
        nb = r.max() + 1
        cnt = np.bincount(r[ok], minlength=nb)
        meas = np.bincount(r[ok], weights=m[ok], minlength=nb) / np.maximum(cnt, 1)
        mod = np.bincount(r[ok], weights=model[..., c][ok], minlength=nb) / np.maximum(cnt, 1)
        keep = (cnt > 0) & (meas > 0) & (mod > 0)
        ax = axes[0, c]
        ax.semilogy(np.arange(nb)[keep], meas[keep], ".", ms=3, label="measured")
        ax.semilogy(np.arange(nb)[keep], mod[keep], "-", lw=1, label="model")
        ax.set_xlabel("distance from the bulb's image (px)")
        ax.set_title(ch)
        ax.legend(fontsize=7)
    return _png(fig)


def _corner(draws: dict, channels):
    import corner

    out = []
    for ch in channels:
        if ch not in draws:
            continue
        d = np.asarray(draws[ch], float)
        if len(d) < 10 or np.any(np.std(d, axis=0) == 0):
            continue
        fig = corner.corner(d, labels=["σa (1/mm)", "σs (1/mm)", "g"], quantiles=[0.05, 0.5, 0.95],
                            show_titles=True, title_fmt=".3g", title_kwargs={"fontsize": 8})
        fig.suptitle(f"posterior, channel {ch}", y=1.02)
        out.append((ch, _png(fig)))
    return out


def _table(result: dict) -> str:
    rows = ["<table><tr><th>channel</th><th>quantity</th><th>value</th><th>std</th><th>90 % interval</th>"
            "<th>natural value</th></tr>"]
    nat = result.get("natural") or {}
    for ch in result["channels"]:
        for key in ("sigma_a", "sigma_s", "sigma_t", "g"):
            e = result["estimates"][ch][key]
            n = nat.get(ch, {}).get(key)
            rows.append(f"<tr><td>{html.escape(ch)}</td><td>{key}</td><td>{e['value']:.5g}</td><td>{e['std']:.2g}</td>"
                        f"<td>[{e['ci90'][0]:.5g}, {e['ci90'][1]:.5g}]</td>"
                        f"<td>{'' if n is None else format(n['value'], '.5g')}</td></tr>")
    rows.append("</table>")
    diag = ["<table><tr><th>channel</th><th>converged</th><th>reduced χ²</th><th>multiple scattering</th></tr>"]
    for ch, d in (result.get("diagnostics") or {}).items():
        ms = d.get("multiple_scattering_fraction")
        diag.append(f"<tr><td>{html.escape(ch)}</td><td>{d.get('converged')}</td>"
                    f"<td>{d.get('chi2_reduced', float('nan')):.3g}</td>"
                    f"<td>{'not checked' if ms is None else format(100 * ms, '.1f') + ' %'}</td></tr>")
    diag.append("</table>")
    return "\n".join(rows) + "\n<h2>Diagnostics</h2>\n" + "\n".join(diag)


def build_report(fit: str | Path) -> str:
    """The HTML page for a fit folder (or its fit.json)."""
    import matplotlib

    matplotlib.use("Agg")
    folder = Path(fit)
    if folder.is_file():
        folder = folder.parent
    path = folder / "fit.json"
    if not path.is_file():
        raise InputError(f"{fit}: no fit.json there (give the folder `dilumen fit --out` wrote)")
    try:
        result = json.loads(path.read_text())
        channels = list(result["channels"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a dilumen fit.json ({exc.__class__.__name__})") from None
    measured, model, resid = (_read(folder, n) for n in ("measured.exr", "model.exr", "residual.exr"))
    if not (measured.shape == model.shape == resid.shape) or measured.shape[-1] != len(channels):
        raise InputError(f"{folder}: measured.exr, model.exr and residual.exr do not match each other or fit.json")
    draws = {}
    if (folder / "posterior.npz").is_file():
        with np.load(folder / "posterior.npz") as z:
            draws = {k: z[k] for k in z.files}
    parts = [_img(_images(measured, model, channels), "measured (left) and fitted model (right), one tone map"),
             _img(_residuals(resid, channels), "normalised residuals; masked pixels blank"),
             _img(_profiles(measured, model, channels), "radial profiles about the bulb's image")]
    corners = _corner(draws, channels)
    parts += [_img(b64, f"posterior of channel {ch} ({result.get('method', 'laplace')})") for ch, b64 in corners]
    warnings = result.get("warnings") or []
    warn_html = ("<ul class='warn'>" + "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul>") \
        if warnings else "<p>No warnings.</p>"
    conc = result.get("concentration")
    conc_text = (f"{conc['volume_ml']:g} ml in {conc['total_ml']:g} ml" if isinstance(conc, dict)
                 else "not given")
    title = f"dilumen fit: {html.escape(str(result.get('measurement', folder.name)))}"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:1em auto;}} table{{border-collapse:collapse;}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right;}} figure{{display:inline-block;margin:0.5em;}}
img{{max-width:100%;}} .warn li{{color:#a40;}}</style></head><body>
<h1>{title}</h1>
<p>Method: {html.escape(str(result.get('method', 'laplace')))}; concentration: {html.escape(conc_text)};
units 1/mm. {html.escape(str(result.get('software', '')))}</p>
<h2>Warnings</h2>
{warn_html}
<h2>Estimates</h2>
{_table(result)}
<h2>Images</h2>
{''.join(parts[:3])}
<h2>Posterior</h2>
{''.join(parts[3:]) or '<p>No posterior draws in the folder.</p>'}
</body></html>
"""
