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

import dataclasses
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


def _mitsuba_case(sigma_a, sigma_s, g, spp_ours, spp_mi, seeds=16):
    """Ours and Mitsuba on the default tank at 64×64, compared pixel by pixel, in 4×4
    blocks, in rings about the bulb's image and in the tank's outermost rows and columns."""
    import mitsuba_tank

    medium = Medium.hg(sigma_a, sigma_s, g)
    scene = default_scene(resolution=(64, 64))
    scene = dataclasses.replace(scene, channels=tuple(f"C{i}" for i in range(medium.n_channels)))
    render_mc(scene, medium, settings=MCSettings(spp=1, progress=False))  # compile: the speed below without it
    ours = render_mc(scene, medium, settings=MCSettings(spp=spp_ours, seed=5, progress=False))
    imgs, t_mi = [], 0.0
    for s in range(seeds):
        img, secs = mitsuba_tank.render(scene, sigma_a, sigma_s, g, 1.0, spp=spp_mi, seed=100 + 10 * s)
        imgs.append(img)
        t_mi += secs
    imgs = np.stack(imgs)
    mi_mean = imgs.mean(axis=0)
    var = ours.variance + imgs.var(axis=0, ddof=1) / seeds
    ok = var > 0
    z = (ours.image - mi_mean)[ok] / np.sqrt(var[ok])
    direct = ours.direct > 0

    def compare(mask):
        """ours / Mitsuba and z of the sum over ``mask`` (H, W, C); Mitsuba's error from the
        spread of the seeds' sums, which is robust to its heavy-tailed pixels."""
        o, oe = ours.image[mask].sum(), np.sqrt(ours.variance[mask].sum())
        per_seed = imgs[:, mask].sum(axis=1)
        mm, me = per_seed.mean(), per_seed.std(ddof=1) / np.sqrt(seeds)
        return o / mm, (o - mm) / np.hypot(oe, me)

    c = imgs.shape[-1]
    blocks_ours = ours.image.reshape(16, 4, 16, 4, c).sum(axis=(1, 3))
    blocks_var = ours.variance.reshape(16, 4, 16, 4, c).sum(axis=(1, 3))
    blocks_mi = imgs.reshape(seeds, 16, 4, 16, 4, c).sum(axis=(2, 4))
    bvar = blocks_var + blocks_mi.var(axis=0, ddof=1) / seeds
    bok = bvar > 0
    zb_all = (blocks_ours - blocks_mi.mean(axis=0)) / np.sqrt(np.where(bok, bvar, 1.0))
    zb = zb_all[bok]
    h = ours.image.shape[0]
    seen = ours.image.sum(axis=-1) > 0
    rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
    # Blocks at least two pixels inside the tank's image: away from the rim, whose pixels
    # only Mitsuba's rare paths light (see below).
    inner = np.zeros((h, h), bool)
    inner[rows[2]:rows[-2], cols[2]:cols[-2]] = True
    inner_blocks = np.repeat(inner.reshape(16, 4, 16, 4).all(axis=(1, 3))[..., None], c, axis=-1) & bok
    zb_inner = zb_all[inner_blocks]
    block_sums = blocks_mi.reshape(seeds, -1)[:, bok.ravel()]
    centred = block_sums - block_sums.mean(axis=0)
    m2, m3 = (centred**2).mean(axis=0), (centred**3).mean(axis=0)
    skew = np.median(m3[m2 > 0] / m2[m2 > 0] ** 1.5)
    yy, xx = np.mgrid[:h, :h]
    r = np.hypot(yy - (h - 1) / 2, xx - (h - 1) / 2)
    rings = [(lo, hi) + compare(np.repeat(((r >= lo) & (r < hi))[..., None], c, axis=-1))
             for lo, hi in ((0, 6), (6, 10), (10, 16), (16, 24), (24, 30), (30, 46))]
    # The tank's outermost rows and columns of pixels, k = 0, 1, 2 in from the first that
    # sees the tank at all (k = 0 is often a sliver: its light is tiny and noisy).
    rims = []
    for k in range(3):
        rim = np.zeros((h, h), bool)
        rim[[rows[k], rows[-1 - k]], :] = True
        rim[:, [cols[k], cols[-1 - k]]] = True
        mask = np.repeat((rim & seen)[..., None], c, axis=-1)
        rims.append((ours.image[mask].sum() / ours.image.sum(),) + compare(mask))
    return dict(z_mean=z.mean(), z_std=z.std(), n=z.size, zb_mean=zb.mean(), zb_std=zb.std(), nb=zb.size,
                zi_mean=zb_inner.mean(), zi_std=zb_inner.std(), skew=skew,
                glow=compare(~direct), flux=compare(np.ones_like(direct)), rings=rings,
                rims=rims,
                speed_ours=ours.paths / ours.seconds, speed_mi=seeds * spp_mi * h * h * c / t_mi, seeds=seeds,
                spp=(spp_ours, spp_mi))


def _mitsuba():
    m = find_material("Lowfat Milk")
    milk = _mitsuba_case(*m.coefficients(4.0), spp_ours=1024, spp_mi=96)
    # An isotropic medium of the same extinction and albedo 0.89, where orders above one
    # carry more light farther from the bulb: the sharper test of the walls.
    iso = _mitsuba_case([0.0005], [0.004], [0.0], spp_ours=2048, spp_mi=256)
    return milk, iso


def _mitsuba_text(milk, iso) -> str:
    def col(k, fmt):
        return " | ".join(fmt(case[k]) for case in (milk, iso))

    def col2(k1, k2, fmt):
        return " | ".join(f"{fmt(case[k1])}, {fmt(case[k2])}" for case in (milk, iso))

    ratio = lambda v: f"{v[0]:.4f} ({v[1]:+.1f} σ)"  # noqa: E731
    rings = "\n".join(f"| {a[0]}–{a[1]} | {a[2]:.3f} ({a[3]:+.1f} σ) | {b[2]:.3f} ({b[3]:+.1f} σ) |"
                      for a, b in zip(milk["rings"], iso["rings"]))
    rims = "\n".join(f"| {k} | {a[0]:.1e}: {a[1]:.3f} ({a[2]:+.1f} σ) | {b[0]:.1e}: {b[1]:.3f} ({b[2]:+.1f} σ) |"
                     for k, (a, b) in enumerate(zip(milk["rims"], iso["rims"])))
    worst = max(abs(x[3]) for case in (milk, iso) for x in case["rings"])
    return f"""Mitsuba 3.9 (scalar_rgb, `volpath`, Russian roulette from depth 5) renders the same tank
(`benchmarks/mitsuba_tank.py`: the water a box with a dielectric front face and black
other faces, whose extents are checked against the tank before every render; the
glass's outer face a second dielectric; the bulb a black sphere with an area emitter),
64×64 pixels, all orders: lowfat milk at 4 ml in 23 l (RGB, g ≈ 0.9), and one channel of
an isotropic medium with σa = 0.0005, σs = 0.004 /mm. Mitsuba's errors from the spread of
{milk['seeds']} independent seeds; ours from its per-pixel variance. Paths per pixel: ours
{milk['spp'][0]} / {iso['spp'][0]}, Mitsuba {milk['spp'][1]}×{milk['seeds']} / {iso['spp'][1]}×{iso['seeds']}.

| quantity | lowfat milk 4 ml | isotropic | target |
|---|---|---|---|
| per-pixel z: mean, std | {col2('z_mean', 'z_std', lambda v: f'{v:+.3f}')} | ≈ 0, ≈ 1 |
| z of 4×4-pixel sums: mean, std | {col2('zb_mean', 'zb_std', lambda v: f'{v:+.3f}')} | ≈ 0, ≈ 1 |
| the same, blocks ≥ 2 px inside the tank's image | {col2('zi_mean', 'zi_std', lambda v: f'{v:+.3f}')} | ≈ 0, ≈ 1 |
| median skewness of Mitsuba's per-seed block sums | {col('skew', lambda v: f'{v:.2f}')} | 0 for Gaussian errors |
| glow outside the bulb, ours / Mitsuba | {col('glow', ratio)} | 1 within errors |
| total flux, ours / Mitsuba | {col('flux', ratio)} | 1 within errors |
| speed, ours (camera paths/s) | {col('speed_ours', lambda v: f'{v:.3g}')} | within 3× of Mitsuba |
| speed, Mitsuba (camera paths/s) | {col('speed_mi', lambda v: f'{v:.3g}')} | |

Sums over rings about the bulb's image (radius in pixels), ours / Mitsuba:

| ring (px) | lowfat milk 4 ml | isotropic |
|---|---|---|
{rings}

The tank's outermost rows and columns of pixels (k = 0 the first that sees the tank at
all; share of the image's light, ours / Mitsuba):

| k | lowfat milk 4 ml | isotropic |
|---|---|---|
{rims}

Largest ring |z|: {worst:.1f}. Mitsuba's pixels are heavy-tailed: paths that reach the
bulb after a reflection in the glass can only be found by chance there (ours samples
them explicitly), so a few seeds carry large values (the skewness above), the mean of 16 seeds is
usually below Mitsuba's true mean and their spread understates its error: z is biased
positive and too wide, most at the rim. Sums over rings, with errors from the seeds'
spread, are the robust comparison. (An earlier version of the Mitsuba scene left the side walls 2 mm
wide, an unbounded medium that made Mitsuba up to 2.3× brighter toward the edges.)
"""


def run() -> str:
    start = time.perf_counter()
    table = _ratio_table()
    t_table = time.perf_counter() - start
    speed = _speed()
    try:
        mitsuba = _mitsuba_text(*_mitsuba())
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
