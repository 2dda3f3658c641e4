"""Speed and accuracy of the single-scattering model (issue 2).

- Time to render the default 512×512 RGB setup after compilation (float32 and float64).
- Time of its full Jacobian with respect to σa, σs, g per channel and the radiance.
- Throughput in quadrature samples per second.
- Accuracy against the brute-force reference over pixel classes and g from 0 to 0.99.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from data_synthetic.brute_force import single_scatter_ray
from model import Medium, default_scene, prepare_render, render
from model.render import RenderSettings, prepare_points, render_components, trace_points


def _best_of(f, n=5):
    f()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), float(np.min(times))


def _samples(geom) -> int:
    """Phase-function evaluations per render: cap nodes at every near-ray and table node, all channels."""
    st = geom.settings
    cap = 2 * st.cap_nodes
    near = geom.near.t.size * cap
    table = geom.table.d.size * cap
    mirror = geom.mirror.cos_theta.size if geom.mirror is not None else 0
    return near + table + mirror


def _accuracy_rows():
    scene = default_scene()
    r = scene.source.radius
    targets = {"on-axis": 0.0, "inside, grazing": 0.99, "outside, grazing": 1.01, "1.5 r": 1.5, "3 r": 3.0,
               "10 r": 10.0, "40 r": 40.0}
    ny, nx = 512, 512
    cols = np.linspace(0, nx, 40001)
    tr = trace_points(scene, np.full(cols.shape, ny / 2), cols)
    b = np.where(tr["valid"], tr["b"], np.inf)
    picks = np.array([cols[np.argmin(np.abs(b - f * r))] for f in targets.values()])
    rows = np.full(len(picks), ny / 2)
    trp = trace_points(scene, rows, picks)
    out = []
    worst = 0.0
    for g in (0.0, 0.3, 0.5, 0.7, 0.9, 0.95, 0.99):
        sa, ss = 2e-5, 0.004
        geom = prepare_points(scene, rows, picks, RenderSettings(wall_reflection=False), dtype=jnp.float64)
        glow = np.asarray(render_components(geom, Medium.hg([sa], [ss], [g]))[0])[0, :, 0]
        errs = []
        for k in range(len(picks)):
            ref = trp["factor"][k] * single_scatter_ray(trp["origin"][k], trp["direction"][k], trp["t_end"][k],
                                                        scene.source.position, r, ss, sa + ss, [(1.0, g)],
                                                        n_per_panel=8, epsrel=1e-7)
            errs.append(glow[k] / ref - 1)
        worst = max(worst, max(abs(e) for e in errs))
        out.append(f"| {g:.2f} | " + " | ".join(f"{e:+.1e}" for e in errs) + " |")
    header = "| g | " + " | ".join(targets) + " |\n|---|" + "---|" * len(targets)
    return header + "\n" + "\n".join(out), worst


def run() -> str:
    scene = default_scene()
    medium = Medium.hg(np.array([0.00287, 0.00575, 0.0115]) * 16 / 23000,
                       np.array([13.1157, 15.4445, 17.9572]) * 16 / 23000, [0.932, 0.902, 0.859])
    t = time.perf_counter()
    geom32 = prepare_render(scene)
    t_prep = time.perf_counter() - t
    geom64 = prepare_render(scene, dtype=jnp.float64)
    t_compile = time.perf_counter()
    jax.block_until_ready(render(geom32, medium))
    t_compile = time.perf_counter() - t_compile
    r32, r32min = _best_of(lambda: render(geom32, medium))
    r64, _ = _best_of(lambda: render(geom64, medium))

    def image(p, geom):
        return render(geom, Medium.hg(p[0:3], p[3:6], p[6:9]), p[9])

    params = jnp.concatenate([medium.sigma_a, medium.sigma_s, medium.g, jnp.ones(1)])
    jac = jax.jit(jax.jacfwd(image))
    jac32, _ = _best_of(lambda: jac(params.astype(jnp.float32), geom32), n=3)
    samples = _samples(geom32) * 3
    rays = int(geom32.near.index.size + geom32.far.index.size)
    table, worst = _accuracy_rows()
    return f"""## Single-scattering render (issue 2)

Default setup of DESIGN.md (512×512, RGB), lowfat milk at its published dilution
(16 ml in 23 l). Times after compilation, median of 5 runs.

| quantity | value | target |
|---|---|---|
| render, float32 | {r32:.3f} s (best {r32min:.3f} s) | < 1 s |
| render, float64 | {r64:.3f} s | |
| full Jacobian (512×512×3 × 10 parameters), float32, `jax.jacfwd` | {jac32:.2f} s | < 5 s |
| geometry preparation (once per setup, float64) | {t_prep:.1f} s | |
| first render including compilation | {t_compile:.1f} s | |
| glow rays | {rays} | |
| phase-function samples per render (cap nodes at near-ray and table nodes, mirror nodes) | {samples:.3g} | |
| throughput | {samples / r32:.3g} samples/s, {rays / r32:.3g} rays/s | |

Accuracy of the glow against the brute-force reference (`data_synthetic/brute_force.py`:
the sphere's surface sampled densely, adaptive quadrature along the ray), relative error
model/reference − 1 for rays at the given impact parameter from the bulb's centre (r = 5 mm),
σs = 0.004/mm, σa = 2e-5/mm, float64. Requirement 2e-3; worst {worst:.1e}.

{table}
"""
