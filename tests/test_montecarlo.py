"""The Monte Carlo renderer: against the model in single scattering, HG sampling,
an analytic infinite-medium solution with all orders, reproducibility, roulette."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.integrate import quad
from scipy.optimize import brentq

from data_synthetic.montecarlo import MCSettings, Vec, fluence_mc, render_mc, sample_cone, sample_hg, uniforms
from model import Medium, prepare_render, render_components
from tests.conftest import make_scene

MEDIUM = Medium.hg([3e-5], [0.003], [0.9])


@pytest.fixture(scope="module")
def centred_96():
    return make_scene(**{"camera.resolution": [96, 96]})


def _compare_single(scene, medium, spp, seed):
    glow, bulb = render_components(prepare_render(scene, dtype=jnp.float64), medium)
    glow, bulb = np.asarray(glow), np.asarray(bulb)
    res = render_mc(scene, medium, settings=MCSettings(spp=spp, max_order=1, seed=seed, progress=False))
    sd = np.sqrt(res.variance)
    ok = sd > 0
    z = (res.image - glow - bulb)[ok] / sd[ok]
    bias = (res.glow.sum() - glow.sum()) / np.sqrt(res.glow_variance.sum())
    return z, bias, res, glow


@pytest.mark.parametrize("which", ["centred", "oblique"])
def test_single_scattering_agrees_with_the_model(which, centred_96, oblique_scene):
    scene = centred_96 if which == "centred" else oblique_scene
    z, bias, res, glow = _compare_single(scene, MEDIUM, spp=256, seed=3)
    assert z.size > 4000
    assert 0.9 <= z.std() <= 1.1, f"z-scores: std {z.std():.3f}"
    assert abs(bias) < 3.0, f"glow sum off by {bias:.2f} standard errors"
    assert abs(z.mean()) < 0.2


def test_single_scattering_agrees_for_a_wide_lobe(centred_96):
    z, bias, _, _ = _compare_single(centred_96, Medium.hg([1e-4], [0.004], [0.3]), spp=128, seed=5)
    assert 0.9 <= z.std() <= 1.1 and abs(bias) < 3.0


def _hg_cdf(mu, g):
    if abs(g) < 1e-6:
        return 0.5 * (mu + 1.0)
    return (1 - g * g) / (2 * g) * (1 / np.sqrt(1 + g * g - 2 * g * mu) - 1 / (1 + g))


@pytest.mark.parametrize("g", [-0.5, 0.0, 0.5, 0.9, 0.99])
def test_hg_sampling_matches_the_density(g):
    n, bins = 400_000, 50
    u = uniforms(11, jnp.arange(n), jnp.zeros(n, jnp.int32), 1, jnp.float64)[:, 0]
    mu = np.asarray(sample_hg(u, jnp.asarray(g)))
    # Equiprobable bins from the analytic CDF (inverted numerically, not by the sampler's formula).
    edges = [-1.0] + [brentq(lambda m, q=q: _hg_cdf(m, g) - q, -1, 1, xtol=1e-14) for q in
                      np.arange(1, bins) / bins] + [1.0]
    counts, _ = np.histogram(mu, bins=edges)
    chi2 = stats.chisquare(counts).pvalue
    assert chi2 > 1e-3, f"chi² p = {chi2:.2g}"


def test_mixture_sampling_and_uniform_generator():
    u = np.asarray(uniforms(3, jnp.arange(200_000), jnp.full(200_000, 7), 4, jnp.float64))
    assert abs(u.mean() - 0.5) < 3e-3 and abs(u.var() - 1 / 12) < 2e-3
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.01 and abs(np.corrcoef(u[:-1, 0], u[1:, 0])[0, 1]) < 0.01
    assert stats.kstest(u[:, 2], "uniform").pvalue > 1e-3


def test_cone_sampling_is_uniform_within_the_cone():
    """Directions of the bulb's cone: unit vectors, cos θ to the axis uniform in [1 − ω, 1]
    (uniform in solid angle), azimuth uniform about the axis; the renderer's Vec form and the
    (N, 3) array form give the same directions."""
    n, omc = 200_000, 0.3
    u = uniforms(5, jnp.arange(n), jnp.zeros(n, jnp.int32), 2, jnp.float64)
    axis = np.array([0.48, -0.6, 0.64])  # unit length
    axes = np.broadcast_to(axis, (n, 3))
    w, cos_t = sample_cone(u[:, 0], u[:, 1], axes, jnp.full(n, omc))
    w = np.asarray(w)
    w_vec, _ = sample_cone(u[:, 0], u[:, 1], Vec.of(axes), jnp.full(n, omc))
    np.testing.assert_allclose(np.asarray(w_vec.array()), w, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, atol=1e-7)
    np.testing.assert_allclose(w @ axis, np.asarray(cos_t), atol=1e-7)
    assert stats.kstest((1.0 - w @ axis) / omc, "uniform").pvalue > 1e-3
    # azimuth: the component off the axis averages to zero in every direction
    off = w - np.outer(w @ axis, axis)
    assert np.abs(off.mean(axis=0)).max() < 5 * np.sqrt(omc / n)


def _point_source_scene(radius):
    # A tank so large that its walls are ~1000 mean free paths away: an infinite medium.
    return make_scene(**{"tank.width": 2e5, "tank.height": 2e5, "tank.depth": 2e5,
                         "source.position": [0.0, 0.0, -1e5], "source.radius": radius,
                         "camera.position": [0.0, 0.0, 1e6], "camera.look_at": [0.0, 0.0, -1e5]})


def _scattered_fluence_case(r_mfp, albedo):
    """Fluence of light scattered at least once, unit isotropic point source, σt = 1:
    φ̂(k) − Â(k) = c Â²/(1 − c Â), Â = arctan(k)/k (Case & Zweifel 1967), inverted as a
    radial 3-D Fourier transform."""
    def a_hat(k):
        return np.arctan(k) / k if k > 0 else 1.0

    val = quad(lambda k: k * albedo * a_hat(k) ** 2 / (1 - albedo * a_hat(k)), 0, np.inf, weight="sin",
               wvar=r_mfp, limlst=200)[0]
    return val / (2 * np.pi**2 * r_mfp)


def test_all_orders_match_the_infinite_medium_solution():
    sigma_t, albedo, radius, radiance = 0.01, 0.9, 0.2, 1.0
    scene = _point_source_scene(radius)
    medium = Medium.hg([sigma_t * (1 - albedo)], [sigma_t * albedo], [0.0])
    distances = np.array([50.0, 100.0, 200.0])
    points = np.stack([distances, 0 * distances, -1e5 + 0 * distances], axis=1)
    _, _, scattered, var = fluence_mc(scene, medium, points, radiance,
                                      MCSettings(spp=60_000, seed=1, progress=False))
    power = 4 * np.pi * radius**2 * np.pi * radiance
    for k, r in enumerate(distances):
        exact = power * sigma_t**2 * _scattered_fluence_case(sigma_t * r, albedo)
        z = (scattered[k, 0] - exact) / np.sqrt(var[k, 0])
        assert abs(z) < 3.5 and abs(scattered[k, 0] / exact - 1) < 0.03, f"R = {r} mm: z = {z:.2f}"


def test_single_order_matches_the_once_scattered_fluence():
    sigma_t, albedo, radius = 0.01, 0.9, 0.2
    scene = _point_source_scene(radius)
    medium = Medium.hg([sigma_t * (1 - albedo)], [sigma_t * albedo], [0.0])
    power = 4 * np.pi * radius**2 * np.pi
    r = 40.0
    _, _, scattered, var = fluence_mc(scene, medium, [[r, 0.0, -1e5]], 1.0,
                                      MCSettings(spp=60_000, seed=2, max_order=1, progress=False))

    def inner(mu):
        def f(rho):
            s2 = r * r + rho * rho - 2 * r * rho * mu
            return np.exp(-sigma_t * (rho + np.sqrt(s2))) / (4 * np.pi * s2)
        return quad(f, 0, r, limit=300)[0] + quad(f, r, np.inf, limit=300)[0]

    exact = 2 * np.pi * albedo * sigma_t / (4 * np.pi) * power * quad(inner, -1, 1, points=[0.9, 0.99, 0.999],
                                                                       limit=300, epsrel=1e-8)[0]
    z = (scattered[0, 0] - exact) / np.sqrt(var[0, 0])
    assert abs(z) < 3.5 and abs(scattered[0, 0] / exact - 1) < 0.02


def test_reproducible():
    scene = make_scene(**{"camera.resolution": [32, 32]})
    a = render_mc(scene, MEDIUM, settings=MCSettings(spp=16, seed=9, progress=False))
    b = render_mc(scene, MEDIUM, settings=MCSettings(spp=16, seed=9, progress=False))
    c = render_mc(scene, MEDIUM, settings=MCSettings(spp=16, seed=10, progress=False))
    d = render_mc(scene, MEDIUM, settings=MCSettings(spp=16, seed=9, slots=4096, progress=False))
    np.testing.assert_array_equal(a.image, b.image)  # bit for bit
    assert not np.allclose(a.image, c.image)
    # Each path's random numbers do not depend on the scheduling; only float rounding of
    # differently compiled code does.
    np.testing.assert_allclose(a.image, d.image, rtol=1e-4, atol=1e-12)


def test_orders_and_roulette_are_consistent(centred_96):
    scene = make_scene(**{"camera.resolution": [48, 48]})
    medium = Medium.hg([1e-4], [0.008], [0.8])  # dense enough for a few percent of multiple scattering
    full = render_mc(scene, medium, settings=MCSettings(spp=256, seed=1, progress=False))
    lazy = render_mc(scene, medium, settings=MCSettings(spp=256, seed=2, roulette_floor=0.5, progress=False))
    one = render_mc(scene, medium, settings=MCSettings(spp=256, seed=3, max_order=1, progress=False))
    glow_full, glow_one = full.glow.sum(), one.glow.sum()
    single_full = (full.single).sum()
    assert glow_full > 1.05 * glow_one  # multiple scattering adds light
    se = np.sqrt(full.glow_variance.sum() + one.glow_variance.sum())
    assert abs(single_full - glow_one) < 3.5 * se  # the tallied order-1 part is the single-scattering image
    se2 = np.sqrt(full.glow_variance.sum() + lazy.glow_variance.sum())
    assert abs(glow_full - lazy.glow.sum()) < 3.5 * se2  # Russian roulette does not bias
    assert np.all(full.image >= full.single - 1e-12)


def test_directions_guided_toward_the_bulb_do_not_bias():
    # Drawing a share of the new directions toward the bulb (MCSettings.guide; 0.25 by
    # default, the compiled loop the other tests share) changes the estimator's variance,
    # not its mean: the glow with all orders, in the whole image and in rings about the
    # bulb's image, agrees with phase sampling alone.
    scene = make_scene(**{"camera.resolution": [48, 48]})
    medium = Medium.hg([1e-4], [0.008], [0.85])
    runs = [render_mc(scene, medium, settings=MCSettings(spp=256, seed=11 + k, guide=guide, progress=False))
            for k, guide in enumerate((0.0, MCSettings().guide))]
    rows, cols = np.mgrid[0:48, 0:48]
    d = np.hypot(rows - 23.5, cols - 23.5)
    for lo, hi in ((0, 4), (4, 10), (10, 40)):
        ring = (d >= lo) & (d < hi)
        a, b = (r.glow[ring].sum() for r in runs)
        se = np.sqrt(sum(r.glow_variance[ring].sum() for r in runs))
        assert abs(a - b) < 3.5 * se, f"ring {lo}-{hi}: {a:.4g} vs {b:.4g} ± {se:.2g}"
        assert abs(a / b - 1) < 0.1


def test_derivative_tallies_match_the_infinite_medium_solution():
    # The tallies Σ c·k and Σ c·L of the light scattered at least once are the derivatives
    # of its fluence: ∂φ/∂σa = −Σ c L, ∂φ/∂σs = Σ c (k/σs − L) (a path's contribution goes
    # as σs^k e^{−σt L}); against central differences of the closed form (Case & Zweifel).
    # Measured over seeds 4-6: ∂φ/∂σa within 0.6 %, ∂φ/∂σs within 4.5 % (its Monte Carlo noise).
    sigma_t, albedo, radius = 0.01, 0.9, 0.2
    scene = _point_source_scene(radius)
    sigma_a, sigma_s = sigma_t * (1 - albedo), sigma_t * albedo
    medium = Medium.hg([sigma_a], [sigma_s], [0.0])
    distances = np.array([50.0, 150.0])
    points = np.stack([distances, 0 * distances, -1e5 + 0 * distances], axis=1)
    _, _, scattered, _, single, tallies = fluence_mc(scene, medium, points, 1.0,
                                                     MCSettings(spp=60_000, seed=4, progress=False), with_tallies=True)
    power = 4 * np.pi * radius**2 * np.pi

    def exact(s_a, s_s, r):
        s_t = s_a + s_s
        return power * s_t**2 * _scattered_fluence_case(s_t * r, s_s / s_t)

    for k, r in enumerate(distances):
        t = tallies[k, 0]
        sum_k = t[0] + single[k, 0]  # Σ c·k: the once-scattered light counts k = 1
        sum_l = t[1] + t[3]
        h_a, h_s = 0.02 * sigma_a, 0.01 * sigma_s
        d_a = (exact(sigma_a + h_a, sigma_s, r) - exact(sigma_a - h_a, sigma_s, r)) / (2 * h_a)
        d_s = (exact(sigma_a, sigma_s + h_s, r) - exact(sigma_a, sigma_s - h_s, r)) / (2 * h_s)
        assert abs(scattered[k, 0] / exact(sigma_a, sigma_s, r) - 1) < 0.03
        assert abs(-sum_l / d_a - 1) < 0.02, (r, -sum_l, d_a)
        assert abs((sum_k / sigma_s - sum_l) / d_s - 1) < 0.08, (r, sum_k / sigma_s - sum_l, d_s)


def test_single_scattering_length_tally_is_the_models_derivative():
    # Σ c·L of the once-scattered light is −∂S/∂σt (σs fixed) of the single-scattered glow:
    # against central differences of the model's quadrature (measured: within 0.3 %).
    scene = make_scene(**{"camera.resolution": [32, 32]})
    sigma_a, sigma_s, g = 3e-5, 0.003, 0.85
    geom = prepare_render(scene, dtype=jnp.float64)

    def model_sum(s_a):
        return float(np.sum(np.asarray(render_components(geom, Medium.hg([s_a], [sigma_s], [g]))[0])))

    exact = (model_sum(sigma_a + 2e-4) - model_sum(sigma_a - 2e-4)) / 4e-4
    res = render_mc(scene, Medium.hg([sigma_a], [sigma_s], [g]),
                    settings=MCSettings(spp=512, max_order=1, seed=20, progress=False, tallies=True))
    assert np.all(res.tallies[..., :3] == 0)  # no multiple scattering at max_order = 1
    assert render_mc(scene, Medium.hg([sigma_a], [sigma_s], [g]),
                     settings=MCSettings(spp=4, max_order=1, seed=20, progress=False)).tallies is None  # off by default
    assert abs(-res.tallies[..., 0, 3].sum() / exact - 1) < 0.02


def test_phase_score_tally_is_the_derivative_in_g():
    # Σ c·G of the once-scattered light at a point 40 mm from a small bulb in an infinite
    # HG medium is ∂φ₁/∂g of its once-scattered fluence, φ₁ = ∫ dV φ₀(x) σs p(cos θ) e^{−σt s}/s²
    # (quadrature; the scattering angle from the two legs); as a z-score of 6 seeds' mean.
    sigma_t, albedo, radius, r, g = 0.01, 0.9, 0.2, 40.0, 0.6
    scene = _point_source_scene(radius)
    power = 4 * np.pi * radius**2 * np.pi

    def hg(mu, gg):
        return (1 - gg * gg) / (4 * np.pi * (1 + gg * gg - 2 * gg * mu) ** 1.5)

    def fluence(gg):
        def inner(mu):
            def f(rho):
                s = np.sqrt(r * r + rho * rho - 2 * r * rho * mu)
                return np.exp(-sigma_t * (rho + s)) * hg((r * mu - rho) / s, gg) / s**2
            return quad(f, 0, r, limit=300)[0] + quad(f, r, np.inf, limit=300)[0]
        return 2 * np.pi * albedo * sigma_t / (4 * np.pi) * power * quad(inner, -1, 1, points=[0.9, 0.99, 0.999],
                                                                           limit=300, epsrel=1e-9)[0]

    exact = (fluence(g + 0.01) - fluence(g - 0.01)) / 0.02
    medium = Medium.hg([sigma_t * (1 - albedo)], [sigma_t * albedo], [g])
    runs = []
    for seed in range(6):
        *_, single, tallies = fluence_mc(scene, medium, [[r, 0.0, -1e5]], 1.0,
                                         MCSettings(spp=40_000, seed=30 + seed, max_order=1, progress=False),
                                         with_tallies=True)
        runs.append(tallies[0, 0, 4])
    mean, se = np.mean(runs), np.std(runs, ddof=1) / np.sqrt(len(runs))
    print("PG", mean / exact - 1, se / exact)
    assert abs(mean - exact) < 4 * se and abs(mean / exact - 1) < 0.1, (mean, se, exact)


def test_a_new_seed_or_path_count_reuses_the_compiled_loop(caplog):
    """The seed, the path counts, the order limit and the guided share are traced: the
    correction's 8 seeds per correction, each compiled anew while the seed was static,
    cost 9-10 s apiece; so does every other program of the loop. Probe points are padded
    to a power of two. The setup's numbers and the image's size are traced too (the
    tracer's scene, the pixel list and the image padded): another resolution, bulb, wall
    or camera compiles neither the loop nor the camera tracer."""
    import logging

    scene = make_scene(**{"camera.resolution": [16, 16]})
    first = render_mc(scene, MEDIUM, settings=MCSettings(spp=4, seed=5, progress=False))
    points = np.array([[0.0, 0.0, -100.0], [10.0, 0.0, -100.0], [0.0, 10.0, -120.0]])
    probe = fluence_mc(scene, MEDIUM, points, settings=MCSettings(spp=64, seed=1, progress=False))
    assert probe[0].shape[0] == 3
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        again = render_mc(scene, MEDIUM, settings=MCSettings(spp=3, seed=6, max_order=1, guide=0.0, progress=False))
        more = fluence_mc(scene, MEDIUM, np.vstack([points, points[:2] + 5.0]),
                          settings=MCSettings(spp=64, seed=1, max_order=2, progress=False))
        other = make_scene(**{"camera.resolution": [24, 20], "source.position": [20.0, -10.0, -140.0],
                              "source.radius": 6.0, "tank.wall": 8.0, "camera.position": [40.0, 30.0, 1100.0]})
        moved = render_mc(other, MEDIUM, settings=MCSettings(spp=2, seed=7, progress=False))
    compiled = [r.getMessage() for r in caplog.records if "_run_chunk" in r.getMessage() or "_trace_jit" in r.getMessage()]
    assert not compiled, compiled
    assert moved.image.shape == (20, 24, 1) and np.all(np.isfinite(moved.image)) and moved.image.max() > 0
    assert not np.allclose(first.image, again.image)
    assert np.all(again.image - again.direct == pytest.approx(again.single))  # only once-scattered light kept
    assert more[0].shape == (5,) + probe[0].shape[1:] and np.all(more[2] > 0)
