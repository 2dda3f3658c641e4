"""How much material to add: the dilution that measures a medium best in a given tank.

Two errors pull in opposite directions (Narasimhan et al. 2006, §3; issue 7). Too little
material and the glow is faint: the estimates' statistical error, the Cramér–Rao bound
from the Fisher information of the model (the fit's own Jacobian, fit.lsq), grows as the
glow weakens. Too much and multiple scattering, which single scattering does not hold,
adds to the glow a share m(v) that grows with the amount v: the single-scattering
estimates are biased by about that share (measured on Monte Carlo photos: σs by −1.2 to
+1.6 % at m = 1–1.6 %, by +4 to +15 % at m = 3–10 %, benchmarks/RESULTS.md), and a
correction (fit.multiple) removes most of it at the price of Monte Carlo time. The plan
minimises the expected relative error of σs and σt, worst channel, over a logarithmic grid
of amounts, and reports where m crosses 5 % (the fit's warning). Each is its relative
standard deviation with the bias multiple scattering leaves on top, √(std(v)² + (β m(v))²):
in a dilute medium σt rests on the bulb's small attenuation and its std is the first to
grow; σs's std has a floor from the 0.5 % accuracy of the bulb's flux. β is the bias left
per unit of m by the fit the measurement will use (``RESIDUAL_BIAS``), measured in
benchmarks/RESULTS.md ("Beyond single scattering"): for σs 1 with a single-scattering fit
(17–21 % low at 22–26 %) and 0.2 with the corrected one (`dilumen fit --multiple-scattering
correct`: within 1.2–6.7 % there), only up to ``CORRECTED_MS_MAX`` (50 %), beyond which
the correction was not shown to hold for σs (milk at 98–304 %: 3–12 % off, its std up to
450 %), so 1 there — stale since stop 28, whose regime for dominant multiple scattering
(fit.multiple) measures the milks at the published dilutions to 0.8 % (σs) and 0.7 % (σt):
the plan's recommendation, 2.68 ml of lowfat milk (1.9 % / 1.9 % rendered and fitted), is no
longer as accurate as the published 16 ml, and this bias model awaits revision; for σt 0.07 with either (σt, measured by the bulb's attenuation, within
0.2–1.6 % single and 0.2–1.8 % corrected at 22–26 %, within 3 % corrected up to 300 %).
(An earlier form put the single-scattering bias on the larger of the two stds, which
charged σt with σs's bias: it planned 1.83 ml of lowfat milk for the corrected fit, σt's
expected std 4.3 %.)

Planned for a single-scattering fit, lowfat milk got 0.86 ml (4–7 % multiple scattering),
where the bulb's attenuation is 6–8 % and the glow on its image 3 %: rendered and fitted,
σt came out 0 in one channel (the warning's trade-off of the two; 1024 paths per pixel).
Planned for the corrected fit it gets 2.68 ml (20 % multiple scattering, a 23 % attenuation),
where the corrected fit (1024 paths per pixel per correction, the box-mean model) came out
within 1.5 % in σs, 1.5 % in σt and 0.001 in g, the single-scattering fit up to 16 % low in
σs; at the published 16 ml the corrected fit is 16.3 % / 2.2 % / 0.009 off in its worst
channel, its σs's std 12–14 % (64×64, 8192 paths per pixel). (Before, with the stop-24 model
and 512 paths per correction: 3.5 / 3.0 % / 0.002 against 9.8 / 2.8 % / 0.007, not as good
in σt.)

Noise model of the photographs: an HDR merge of a bracket spaced by 2 stops exposes
every pixel in some frame to between a quarter and all of the sensor's full well, so its
relative variance is about 1 / N, N the electrons collected in that frame (``electrons``,
by default 20 000: half the well of a typical 40 000-electron sensor), whatever its
level. The bracket: from the exposure that just fills the well at the bulb to the one
that fills it at the faintest glow worth fitting (the 5th percentile over the tank).

m(v) comes from the caller (a Monte Carlo renderer: fit/ does not import one), at a few
amounts, interpolated in log–log.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np

from model import Medium, Scene, prepare_render, render_components
from model.bundle import Bundle

from .lsq import _jacobian_physical, physical_std
from .problem import build_problem

__all__ = ["PlanRow", "Plan", "expected_std", "plan_dilution", "MS_LIMIT", "RESIDUAL_BIAS", "CORRECTED_MS_MAX"]

MS_LIMIT = 0.05  # the share of multiple scattering above which the fit warns
STOPS_PER_FRAME = 2.0
# The bias of σs and of σt left per unit of the multiple-scattering share by each fit (module docstring)
RESIDUAL_BIAS = {"single": (1.0, 0.07), "corrected": (0.2, 0.07)}
CORRECTED_MS_MAX = 0.5  # the share up to which the correction was shown to hold

# (scene, medium) → (C,) share that multiple scattering adds to the glow
MultipleShare = Callable[[Scene, Medium], np.ndarray]


@dataclass
class PlanRow:
    volume_ml: float
    sigma_t: np.ndarray  # (C,) in the tank, 1/mm
    std: dict  # "sigma_s", "sigma_t", "g": (C,) expected std (relative for σs, σt; absolute for g)
    multiple_scattering: np.ndarray  # (C,)
    error: float  # expected relative error of σs and σt, worst channel (module docstring)
    frames: int  # exposures at 2-stop spacing that cover the photo's range
    dynamic_range: float  # bulb over faintest fitted glow


@dataclass
class Plan:
    rows: list
    best: PlanRow
    ms_limit_ml: float | None  # the largest amount on the grid with multiple scattering ≤ MS_LIMIT
    total_ml: float
    electrons: float
    fit: str  # the fit it plans for: a key of RESIDUAL_BIAS


def _photos(scene: Scene, geom, medium: Medium, electrons: float, radiance: float = 1.0):
    """Noise-model bundles (reference, measurement) of the model's photos."""
    c = medium.n_channels
    clear = Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c))
    out = []
    for m in (clear, medium):
        glow, bulb = render_components(geom, m, radiance)
        img = np.asarray(glow, np.float64) + np.asarray(bulb, np.float64)
        top = np.max(img, axis=(0, 1), keepdims=True)
        # relative variance 1/N per pixel, and a floor for pixels that see nothing
        var = img**2 / electrons + (1e-9 * top) ** 2
        out.append(Bundle(radiance=img, variance=var, channels=tuple(scene.channels)))
    return out


def expected_std(scene: Scene, medium: Medium, electrons: float = 20000.0, geom=None) -> tuple[dict, float]:
    """The Cramér–Rao standard deviations of σs, σt (relative) and g (absolute), (C,) each,
    for photos of ``medium`` with the HDR noise model above, and the photo's dynamic range
    (bulb over the 5th percentile of the glow in the tank)."""
    geom = prepare_render(scene) if geom is None else geom
    ref, meas = _photos(scene, geom, medium, electrons)
    problem = build_problem(scene, meas, ref, geom=geom)
    c = problem.n_channels
    q = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s),
                  np.arctanh(np.asarray(medium.g)), problem.log_source, np.zeros(c)], axis=-1)
    w = np.where(problem.mask, 1.0 / np.sqrt(problem.var_measurement + problem.var_reference), 0.0)
    _, jac = _jacobian_physical(problem.geom, jnp.asarray(q), jnp.asarray(problem.measurement), jnp.asarray(w),
                                tuple(jnp.asarray(a) for a in problem.reference_terms), jnp.asarray(problem.path),
                                jnp.asarray(problem.log_source), jnp.asarray(problem.prior_std))
    jac = np.asarray(jac)
    cov = np.linalg.pinv(np.einsum("cpi,cpj->cij", jac, jac))
    sigma_s, sigma_t = q[:, 1], q[:, 0] + q[:, 1]
    phys = physical_std(cov, q)
    std = {"sigma_s": phys[:, 0] / sigma_s, "sigma_t": phys[:, 1] / sigma_t, "g": phys[:, 2]}
    glow = problem.measurement - np.exp(-sigma_t[:, None] * problem.path[None]) * problem.reference
    inside = problem.mask & ~problem.near_bulb[None]
    faint = np.array([np.percentile(glow[i][inside[i]], 5) if inside[i].any() else np.nan for i in range(c)])
    top = np.max(problem.measurement, axis=1)
    return std, float(np.nanmax(top / np.maximum(faint, 1e-300)))


def plan_dilution(scene: Scene, natural: Medium, ms_share: MultipleShare, total_ml: float = 23000.0,
                  electrons: float = 20000.0, sigma_t_range=(1e-4, 3e-2), n: int = 16, n_ms: int = 6,
                  fit: str = "corrected", progress: Callable[[str], None] | None = None) -> Plan:
    """The plan for a material of natural coefficients ``natural`` (module docstring), for
    the ``fit`` the measurement will use: "corrected" or "single" (``RESIDUAL_BIAS``).

    The grid spans the tank's σt (largest channel) over ``sigma_t_range`` in ``n`` log
    steps; multiple scattering is computed at ``n_ms`` of them and interpolated."""
    if fit not in RESIDUAL_BIAS:
        raise ValueError(f"fit: one of {', '.join(RESIDUAL_BIAS)}, got {fit!r}")
    geom = prepare_render(scene)
    sigma_t_nat = float(np.max(np.asarray(natural.sigma_a) + np.asarray(natural.sigma_s)))
    if not sigma_t_nat > 0:
        raise ValueError("the material neither absorbs nor scatters")
    targets = np.geomspace(*sigma_t_range, n)
    volumes = targets / sigma_t_nat * total_ml
    volumes = volumes[volumes < total_ml]

    def medium_at(v):
        cfrac = v / total_ml
        return dataclasses.replace(natural, sigma_a=natural.sigma_a * cfrac, sigma_s=natural.sigma_s * cfrac)

    at = np.unique(np.linspace(0, len(volumes) - 1, min(n_ms, len(volumes))).round().astype(int))
    shares = []
    for i in at:
        if progress is not None:
            progress(f"multiple scattering at {volumes[i]:.3g} ml (Monte Carlo)")
        shares.append(np.maximum(np.asarray(ms_share(scene, medium_at(volumes[i])), float), 1e-6))
    shares = np.array(shares)  # (n_ms, C)
    log_v = np.log(volumes)
    rows = []
    for k, v in enumerate(volumes):
        if progress is not None:
            progress(f"Fisher information at {v:.3g} ml")
        m = np.exp([np.interp(log_v[k], log_v[at], np.log(shares[:, c])) for c in range(shares.shape[1])])
        std, dyn = expected_std(scene, medium_at(v), electrons, geom)
        # The worse of σs and σt (a dilute medium pins σt only through the bulb's small
        # attenuation), each with the bias multiple scattering leaves in this fit on top.
        bias_s, bias_t = RESIDUAL_BIAS[fit]
        if fit == "corrected" and np.any(m > CORRECTED_MS_MAX):
            bias_s = RESIDUAL_BIAS["single"][0]
        error = float(np.max(np.maximum(np.hypot(std["sigma_s"], bias_s * m), np.hypot(std["sigma_t"], bias_t * m))))
        med = medium_at(v)
        frames = int(np.ceil(np.log2(max(dyn, 1.0)) / STOPS_PER_FRAME)) + 1
        rows.append(PlanRow(volume_ml=float(v), sigma_t=np.asarray(med.sigma_a) + np.asarray(med.sigma_s), std=std,
                            multiple_scattering=m, error=error, frames=frames, dynamic_range=dyn))
    best = min(rows, key=lambda r: r.error)
    ok = [r.volume_ml for r in rows if np.all(r.multiple_scattering <= MS_LIMIT)]
    return Plan(rows=rows, best=best, ms_limit_ml=max(ok) if ok else None, total_ml=total_ml, electrons=electrons,
                fit=fit)
