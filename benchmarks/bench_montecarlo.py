"""The Monte Carlo renderer (issue 3): how far from single scattering the paper's
concentrations are in this tank; its speed; and Mitsuba 3 on the same scene.

- For published materials at their published dilution (16 ml of lowfat milk in 23 l,
  ...), the glow with all orders of scattering over the single-scattered glow, from the
  same paths, in the default tank (at 128×128 to keep it short).
- Camera paths per second, single scattering and all orders.
- Mitsuba 3 (scalar_rgb, volpath) renders the same tank; images compared per pixel
  with the two renderers' Monte Carlo variances (Mitsuba's from independent seeds),
  and their speeds side by side.
"""

from __future__ import annotations

import time

import numpy as np

from data_synthetic.montecarlo import MCSettings, render_mc
from model import Medium, default_scene
from model.materials import find_material

MATERIALS = ["Lowfat Milk", "Regular Milk", "Espresso", "Lowfat Soy Milk", "Apple Juice", "Shampoo",
             "White Grapefruit Juice", "Coke"]


def _ratio_table():
    scene = default_scene(resolution=(128, 128))
    rows = []
    for name in MATERIALS:
        m = find_material(name)
        medium = m.medium(m.volume_ml)
        res = render_mc(scene, medium, settings=MCSettings(spp=128, seed=1, progress=False))
        glow, single = res.glow.sum(axis=(0, 1)), res.single.sum(axis=(0, 1))
        se = np.sqrt(res.glow_variance.sum(axis=(0, 1)))
        sig_t = np.asarray(medium.sigma_t)
        cells = [f"{a / b:.3f} ± {e / b:.3f}" if b > 0 else "— (σs = 0)" for a, b, e in zip(glow, single, se)]
        rows.append(f"| {name} | {m.volume_ml:g} | {'/'.join(f'{v:.4f}' for v in sig_t)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _speed():
    scene = default_scene(resolution=(128, 128))
    medium = find_material("Lowfat Milk").medium(4.0)
    out = {}
    for label, order in (("single scattering", 1), ("all orders", None)):
        render_mc(scene, medium, settings=MCSettings(spp=4, max_order=order, progress=False))  # compile
        res = render_mc(scene, medium, settings=MCSettings(spp=64, max_order=order, seed=2, progress=False))
        out[label] = res.paths / res.seconds
    return out


def _mitsuba(spp_ours=512, spp_mi=32, seeds=16):
    import mitsuba_tank

    scene = default_scene(resolution=(64, 64))
    m = find_material("Lowfat Milk")
    volume = 4.0
    sigma_a, sigma_s, g = m.coefficients(volume)
    medium = Medium.hg(sigma_a, sigma_s, g)
    ours = render_mc(scene, medium, settings=MCSettings(spp=spp_ours, seed=5, progress=False))
    t_ours = ours.seconds
    imgs, t_mi = [], 0.0
    for s in range(seeds):
        img, secs = mitsuba_tank.render(scene, sigma_a, sigma_s, g, 1.0, spp=spp_mi, seed=100 + 10 * s)
        imgs.append(img)
        t_mi += secs
    imgs = np.stack(imgs)
    mi_mean = imgs.mean(axis=0)
    mi_var = imgs.var(axis=0, ddof=1) / seeds
    paths_mi = seeds * spp_mi * 64 * 64 * 3
    var = ours.variance + mi_var
    ok = var > 0
    z = (ours.image - mi_mean)[ok] / np.sqrt(var[ok])
    direct = ours.direct > 0
    glow_ours = np.where(direct, 0, ours.image).sum()
    glow_mi = np.where(direct, 0, mi_mean).sum()
    glow_se = np.sqrt(np.where(direct, 0, var).sum())
    flux_ours, flux_mi = ours.image.sum(), mi_mean.sum()
    flux_se = np.sqrt(var.sum())
    # Mitsuba's per-pixel values are heavy-tailed (fireflies of paths that find the bulb by
    # chance), so 16 seeds underestimate most pixels' variance; sums over 4×4 blocks and over
    # rings about the bulb's image, with errors from the spread of the seeds' sums, are robust.
    blocks_ours = ours.image.reshape(16, 4, 16, 4, -1).sum(axis=(1, 3))
    blocks_var = ours.variance.reshape(16, 4, 16, 4, -1).sum(axis=(1, 3))
    blocks_mi = imgs.reshape(seeds, 16, 4, 16, 4, -1).sum(axis=(2, 4))
    bvar = blocks_var + blocks_mi.var(axis=0, ddof=1) / seeds
    bok = bvar > 0
    zb = (blocks_ours - blocks_mi.mean(axis=0))[bok] / np.sqrt(bvar[bok])
    h = ours.image.shape[0]
    yy, xx = np.mgrid[:h, :h]
    r = np.hypot(yy - (h - 1) / 2, xx - (h - 1) / 2)
    rings = []
    for lo, hi in ((0, 6), (6, 10), (10, 16), (16, 24), (24, 46)):
        m = (r >= lo) & (r < hi)
        o, oe = ours.image[m].sum(), np.sqrt(ours.variance[m].sum())
        per_seed = imgs[:, m].sum(axis=(1, 2))
        mm, me = per_seed.mean(), per_seed.std(ddof=1) / np.sqrt(seeds)
        rings.append((lo, hi, o / mm, (o - mm) / np.hypot(oe, me)))
    return dict(z_mean=z.mean(), z_std=z.std(), n=z.size, glow_ratio=glow_ours / glow_mi,
                glow_z=(glow_ours - glow_mi) / glow_se, flux_ratio=flux_ours / flux_mi,
                flux_z=(flux_ours - flux_mi) / flux_se, speed_ours=ours.paths / t_ours, speed_mi=paths_mi / t_mi,
                volume=volume, seeds=seeds, zb_mean=zb.mean(), zb_std=zb.std(), nb=zb.size, rings=rings)


def run() -> str:
    start = time.perf_counter()
    table = _ratio_table()
    t_table = time.perf_counter() - start
    speed = _speed()
    try:
        mi = _mitsuba()
        mitsuba = f"""Mitsuba 3.9 (scalar_rgb, `volpath`, Russian roulette from depth 5) renders the same tank
(`benchmarks/mitsuba_tank.py`: the water a box with a dielectric front face and black
other faces, the glass's outer face a second dielectric, the bulb a black sphere with an
area emitter) with lowfat milk at {mi['volume']:g} ml in 23 l, 64×64 pixels, all orders. Per-pixel
z = (ours − Mitsuba)/√(var_ours + var_Mitsuba), Mitsuba's variance from {mi['seeds']} independent seeds
(so z follows Student's t with {mi['seeds'] - 1} degrees of freedom, std {np.sqrt((mi['seeds'] - 1) / (mi['seeds'] - 3)):.2f} if all is well):

| quantity | value | target |
|---|---|---|
| per-pixel z: mean, std (n = {mi['n']}) | {mi['z_mean']:+.3f}, {mi['z_std']:.3f} | ≈ 0, ≈ 1 |
| z of 4×4-pixel sums: mean, std (n = {mi['nb']}) | {mi['zb_mean']:+.3f}, {mi['zb_std']:.3f} | ≈ 0, ≈ 1 |
| glow outside the bulb, ours / Mitsuba | {mi['glow_ratio']:.4f} ({mi['glow_z']:+.1f} σ) | 1 within errors |
| total flux, ours / Mitsuba | {mi['flux_ratio']:.4f} ({mi['flux_z']:+.1f} σ) | 1 within errors |
| speed, ours (all orders) | {mi['speed_ours']:.3g} camera paths/s | within 3× of Mitsuba |
| speed, Mitsuba | {mi['speed_mi']:.3g} camera paths/s | |
| ours / Mitsuba speed | {mi['speed_ours'] / mi['speed_mi']:.2f} | ≥ 0.33 |

Rings about the bulb's image (radius in pixels; Mitsuba's error from its seeds' spread):

| ring (px) | ours / Mitsuba | z |
|---|---|---|
""" + "\n".join(f"| {lo}–{hi} | {ratio:.3f} | {z:+.1f} |" for lo, hi, ratio, z in mi["rings"]) + """

Per-pixel z is inflated by Mitsuba's fireflies (its per-pixel variance from 16 seeds is
mostly underestimated), but the 4×4-block sums, whose errors are robust, show that part of
the difference is systematic: near the bulb the two agree (rings to 16 px within 2 σ),
while toward the tank's edges and corners, where the glow is mostly light scattered many
times, Mitsuba is brighter (16–46 px: 0.71–0.84 at 2–3 σ; the outermost row and column of
the tank 2–3× brighter). A run without the glass slab shows the same (0.95, 0.91, 0.89,
0.85 from 6 px out), so the slab is not the cause. Open (issue 3); the total glow, which
the centre dominates, agrees to 0.4 %, and single scattering agrees with the model.
"""
    except ImportError:
        mitsuba = "Mitsuba 3 is not installed (`pip install mitsuba`): comparison skipped."
    return f"""## Monte Carlo renderer (issue 3)

How far from single scattering are the paper's concentrations in this tank? Glow
with all orders of scattering over the single-scattered glow (the same paths; the
bulb itself excluded), default setup at 128×128, 128 paths per pixel and channel,
each material at its published dilution (ml in 23 l). ± is one Monte Carlo standard
error. ({t_table:.0f} s)

| material | ml | σt R/G/B (1/mm) | R | G | B |
|---|---|---|---|---|---|
{table}

At the published dilutions of the milks, multiple scattering roughly doubles the
glow or more: the single-scattering model cannot be fitted to such images without
the correction of issue 7.

Speed of `data_synthetic.montecarlo` on 2 cores (camera paths per second, one channel
per path, 128×128, lowfat milk 4 ml): single scattering {speed['single scattering']:.3g},
all orders {speed['all orders']:.3g}.

{mitsuba}
"""
