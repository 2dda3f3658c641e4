"""The multiple-scattering correction (fit.multiple) and the dilution plan (fit.plan).

The correction's iteration is checked against a known answer that its model does not
contain: photos whose glow carries an analytic "multiple scattering" growing as σs²
(more of it far from the bulb), which a stand-in renderer returns with noise of its own
per seed. The single-scattering fit is biased on them; the corrected fit must find the
truth, converge in a few corrections, and carry the stand-in's noise into its std.
The real Monte Carlo renderer is exercised on the command line and, at published
concentrations, in benchmarks/bench_multiple.py.
"""

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from fit import build_problem, fit_least_squares
from fit.multiple import (MsCorrection, MsSettings, _move_noise_factor, _smoothed, anderson_step, corrected_problem,
                          correction_summary, fit_with_ms_correction, jackknife_bias, jackknife_inflation,
                          jackknife_refits, map_noise_bias, mc_covariance,
                          move_threshold, pool_corrections, render_correction)
from model import Medium, prepare_render, render_components
from model.bundle import Bundle
from tests.conftest import make_scene, run_cli, write_setup

MS_AMPLITUDE = 80.0  # the stand-in's multiple scattering adds A·σs to the glow (16–22 % here)


_GLOWS: dict = {}


def _single_glow(scene, medium, radiance):
    """The model's single-scattered glow (float64), rendered once per scene, medium and
    radiance: the stand-ins are called once per batch with the same ones."""
    import jax

    key = (id(scene), tuple(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(medium)),
           np.asarray(radiance).tobytes())
    if key not in _GLOWS:
        glow, _ = render_components(prepare_render(scene), medium, radiance)
        _GLOWS[key] = (scene, np.asarray(glow, np.float64))  # the scene kept: its id stays its own
    return _GLOWS[key][1].copy()


def _multiple(single, sigma_s, amplitude=MS_AMPLITUDE):
    """The stand-in's multiple scattering: a diffuse halo, the single-scattered glow
    spread by a 2-pixel Gaussian, of total A·σs times the glow's (so it grows as σs²)."""
    from scipy.ndimage import gaussian_filter

    halo = gaussian_filter(single, sigma=(2, 2, 0), mode="constant")
    norm = single.sum(axis=(0, 1)) / np.maximum(halo.sum(axis=(0, 1)), 1e-300)
    return halo * norm * amplitude * np.asarray(sigma_s)[None, None, :]


def _stand_in(noise: float):
    """A RenderAllOrders: the model's single-scattered glow and, on top, the analytic
    multiple scattering, with relative noise ``noise`` per pixel that depends on the seed."""
    def render(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        extra = _multiple(single, medium.sigma_s)
        rng = np.random.default_rng(seed)
        extra = extra * (1 + noise * rng.standard_normal(extra.shape))
        return single + extra, single
    return render


def _ms_photos(resolution=48, amplitude=MS_AMPLITUDE):
    """Reference and measurement of a milk-like medium whose glow has 25–35 % extra light
    (at the default ``amplitude``)."""
    scene = make_scene(**{"camera.resolution": [resolution, resolution]})
    geom = prepare_render(scene)
    c = scene.n_channels
    sigma_s, g = np.array([2.0e-3, 2.4e-3, 2.8e-3]), np.array([0.9, 0.88, 0.85])
    medium = Medium.hg(np.full(c, 1e-5), sigma_s, g)
    radiance = 1e4
    clear = render_components(geom, Medium.hg(np.zeros(c), np.zeros(c), np.zeros(c)), radiance)
    glow, bulb = (np.asarray(a, np.float64) for a in render_components(geom, medium, radiance))
    glow = glow + _multiple(glow, sigma_s, amplitude)
    rng = np.random.default_rng(3)
    out = []
    for img in (np.asarray(clear[0] + clear[1], np.float64), glow + bulb):
        top = img.max(axis=(0, 1))
        var = 1e-4 * (np.abs(img) * top * 1e-3 + (1e-4 * top) ** 2)
        out.append(Bundle(radiance=img + rng.standard_normal(img.shape) * np.sqrt(var), variance=var,
                          channels=tuple(scene.channels)))
    problem = build_problem(scene, out[1], out[0], geom=geom, flux_accuracy=0.0)
    return problem, medium


@pytest.fixture(scope="module")
def ms_photos():
    return _ms_photos()


def test_anderson_mixing_converges_where_the_plain_iteration_oscillates():
    # F(x) = x* + A (x − x*), with A's eigenvalues −0.95 and 0.5: the plain iteration
    # needs ~270 steps to 1e-6; Anderson mixing as deep as the map solves it in 4 evaluations.
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    a = basis @ np.diag([-0.95, 0.5, 0.2]) @ basis.T
    target = np.array([[1.0, -2.0, 0.5]])

    def f(x):
        return target + (x - target) @ a.T

    xs, fs = [np.zeros((1, 3))], []
    for _ in range(5):
        fs.append(f(xs[-1]))
        xs.append(anderson_step(xs, fs))
    assert np.max(np.abs(xs[-1] - target)) < 1e-6
    plain = np.zeros((1, 3))
    for _ in range(5):
        plain = f(plain)
    assert np.max(np.abs(plain - target)) > 0.1


def test_smoothing_keeps_constant_images_and_the_bulbs_own_pixels():
    img = np.full((32, 32, 2), 3.0)
    assert np.allclose(_smoothed(img, 3.0, (16.0, 16.0)), 3.0)
    spike = np.zeros((32, 32, 1))
    spike[16, 16] = 1.0
    spike[5, 5] = 1.0
    out = _smoothed(spike, 3.0, (16.5, 16.5))
    assert out[16, 16, 0] == pytest.approx(1.0)  # no smoothing at the bulb, where it is sharp
    assert out[5, 5, 0] < 0.05  # far from it, spread over ~3 pixels
    assert 0.8 < out[:12, :12].sum() < 1.2  # and kept (to first order: the window varies over it)
    ramp = np.broadcast_to(np.arange(32.0)[None, :, None], (32, 32, 1))
    # a smooth field (in the interior, away from the image's edges) comes out as it went in
    assert np.allclose(_smoothed(ramp, 3.0, (16.5, 16.5))[8:24, 8:24], ramp[8:24, 8:24], atol=0.01)


def test_corrected_fit_recovers_the_truth_the_single_scattering_fit_misses(ms_photos):
    problem, medium = ms_photos
    single = fit_least_squares(problem)
    # The stand-in's noise is white, and its halo sharp by the bulb where the ratio is not
    # smoothed: weighing the pixels by that noise (the default, which the heavy-tailed noise
    # of real Monte Carlo needs) moves σs by 1.2-1.5 % here; the iteration is tested without.
    fitted = fit_with_ms_correction(problem, _stand_in(noise=0.05), MsSettings(batches=4, size=48, weigh_noise=False),
                                    single=single)
    sigma_s, g = np.asarray(medium.sigma_s), np.asarray(medium.g)
    err_single = single.q[:, 1] / sigma_s - 1
    err = fitted.lsq.q[:, 1] / sigma_s - 1
    std = np.sqrt(fitted.lsq.cov[:, 1, 1]) / sigma_s
    # 25-35 % extra glow: the single-scattering fit is off by far more than the target
    assert np.all(np.abs(err_single) > 0.1)
    # measured: σs within 0.7 %, σt within 0.5 %, g within 0.001 (the single fit: σs +63-69 %)
    assert np.all(np.abs(err) < 0.01), err
    assert np.all(np.abs(err) < 5 * std)  # what is left: the smoothing of the correction
    assert np.all(np.abs(np.tanh(fitted.lsq.q[:, 2]) - g) < 0.005)
    sigma_t = np.asarray(medium.sigma_a) + sigma_s
    assert np.all(np.abs((fitted.lsq.q[:, 0] + fitted.lsq.q[:, 1]) / sigma_t - 1) < 0.01)
    # κ, the glow's own extinction, is held at 0: the correction models the fall-off that the
    # single-scattering fit frees κ for (fit.multiple, stop 35)
    assert np.all(np.abs(fitted.lsq.q[:, 4]) < 1e-4) and fitted.problem.kappa_std < 1e-3
    assert fitted.converged and fitted.iterations <= 5
    if fitted.stopped_by == "moved_below_tol":
        assert fitted.moved[-1] < 0.1
    else:  # a move within the Monte Carlo noise of the pooled map's change
        # (measured 0.66 std with κ free, 0.3-0.5 with κ fixed)
        assert fitted.converged_at >= 2 and fitted.moved[fitted.converged_at - 1] < 2.0
        assert fitted.pooled >= 2 and len(fitted.correction.batch_ratio) >= 8
    # The stand-in's 5 % noise per pixel reaches the estimates and is counted.
    assert np.all(fitted.mc_std[:, 1] > 0)
    # ... and only that: batches that agree carry no Monte Carlo variance.
    agree = dataclasses.replace(fitted.correction, batch_ratio=np.stack([fitted.correction.ratio] * 4))
    assert np.all(np.abs(mc_covariance(fitted.problem, fitted.lsq, agree)) < 1e-20)
    share = fitted.correction.share
    assert np.allclose(share, MS_AMPLITUDE * sigma_s, rtol=0.05)


def test_the_noise_of_a_move_between_pooled_maps():
    # Corrections of 4, 8, 16, 16 batches of independent unit-variance noise; pools as the
    # iteration forms them (nested, sliding, disjoint). The factor must give
    # Var(mean_new - mean_old) / Var(mean_new), measured over 20000 draws.
    rng = np.random.default_rng(3)
    sizes = [4, 8, 16, 16]
    rendered = [(None, SimpleNamespace(batch_ratio=np.zeros(k))) for k in sizes]
    draws = [rng.standard_normal((20000, k)) for k in sizes]
    for pool_prev, pool in [([0], [0, 1]), ([1, 2], [1, 2, 3]), ([0, 1], [1, 2]), ([0, 1], [2, 3]), ([2], [3])]:
        mean = [np.concatenate([draws[i] for i in p], axis=1).mean(axis=1) for p in (pool_prev, pool)]
        measured = np.var(mean[1] - mean[0]) / np.var(mean[1])
        assert _move_noise_factor(rendered, pool, pool_prev) == pytest.approx(measured, rel=0.04)
    # nested pools: k_new / k_old - 1 (the first correction's 4 batches, then 12)
    assert _move_noise_factor(rendered, [0, 1], [0]) == pytest.approx(2.0)
    # the family-wise threshold: nine standard normal moves all within it 95 % of the time
    z = move_threshold(9)
    inside = np.all(np.abs(rng.standard_normal((40000, 9))) <= z, axis=1).mean()
    assert inside == pytest.approx(0.95, abs=0.005) and move_threshold(1) == pytest.approx(1.95996, abs=1e-4)


def test_the_jackknife_measures_how_far_a_maps_noise_reaches_the_fit():
    # A fit whose σs, σt and g follow the map's mean ratio linearly, k times as steeply as
    # the linear response (cov_mc) says: the delete-a-group jackknife's factor is k² on
    # average over maps (k = 2: 4), and 1 (the floor) for k = 1 at its median.
    rng = np.random.default_rng(5)
    n_batches, pixels = 16, 12
    q0 = np.array([[1e-4, 0.01, np.arctanh(0.9), 0.0, 0.0]])
    slope = np.array([0.001, 0.0, 0.05])  # of σs, σa, atanh g per unit of the mean ratio

    def make(batch_ratio):
        return MsCorrection(at=np.array([[0.01, 0.0101, 0.9]]), ratio=batch_ratio.mean(axis=0), batch_ratio=batch_ratio,
                            slopes=np.zeros((1, 3, pixels)), share=np.ones(1), seconds=0.0,
                            single_glow=np.ones((1, pixels)))

    var_mean = 1.0 / pixels / n_batches  # of the mean ratio over pixels and batches, unit-variance noise
    cov_mc = np.zeros((1, 5, 5))
    cov_mc[0, 1, 1], cov_mc[0, 2, 2] = slope[0] ** 2 * var_mean, slope[2] ** 2 * var_mean
    factors = {}
    for k in (1.0, 2.0):
        def refit(sub, k=k):
            m = sub.ratio.mean()
            q = q0 + k * m * np.array([[slope[1], slope[0], slope[2], 0.0, 0.0]])
            return SimpleNamespace(q=q)

        factors[k] = [jackknife_inflation(SimpleNamespace(q=q0), cov_mc,
                                          jackknife_refits(make(rng.standard_normal((n_batches, 1, pixels))), refit,
                                                           groups=4))[0] for _ in range(400)]
    assert np.mean(factors[2.0]) == pytest.approx(4.0, rel=0.15)
    assert min(factors[1.0]) >= 1.0 and np.median(factors[1.0]) <= 1.1
    # too few batches for the groups: no measurement, the linear response stands
    assert jackknife_inflation(SimpleNamespace(q=q0), cov_mc,
                               jackknife_refits(make(np.zeros((6, 1, pixels))), refit, groups=4))[0] == 1.0


def test_the_jackknife_removes_a_bias_that_goes_as_one_over_the_batches():
    # A fit whose σs follows the square of the map's mean noise, as least squares against a
    # noisy multiplicative model does to second order: biased by c·Var(mean) = c/N, which
    # the delete-a-group jackknife estimates and removes; the removal costs noise, not bias.
    rng = np.random.default_rng(11)
    pixels, c = 8, -0.002
    q0 = np.array([[1e-4, 0.01, np.arctanh(0.9), 0.0, 0.0]])

    def refit(sub):
        m = sub.ratio.mean()
        return SimpleNamespace(q=q0 + np.array([[0.0, c * m**2 * pixels, 0.0, 0.0, 0.0]]))

    for n_batches in (8, 32):
        plain, debiased = [], []
        for _ in range(2000):
            br = rng.standard_normal((n_batches, 1, pixels))
            corr = MsCorrection(at=np.array([[0.01, 0.0101, 0.9]]), ratio=br.mean(axis=0), batch_ratio=br,
                                slopes=np.zeros((1, 3, pixels)), share=np.ones(1), seconds=0.0,
                                single_glow=np.ones((1, pixels)))
            q = refit(corr).q
            refits = jackknife_refits(corr, refit, groups=4)
            assert refits.shape == (4, 1, 5)
            plain.append(q[0, 1] - q0[0, 1])
            debiased.append((q - jackknife_bias(q, refits))[0, 1] - q0[0, 1])
        bias = c / n_batches  # E[m²]·pixels with m the mean over N·pixels unit normals
        assert np.mean(plain) == pytest.approx(bias, rel=0.1)
        assert abs(np.mean(debiased)) < 0.12 * abs(bias)  # 3 standard errors of that mean
    # too few batches for the groups: no refits
    assert jackknife_refits(corr, refit, groups=8) is not None
    few = dataclasses.replace(corr, batch_ratio=corr.batch_ratio[:6], ratio=corr.batch_ratio[:6].mean(axis=0))
    assert jackknife_refits(few, refit, groups=4) is None


@pytest.mark.bench  # 60-120 s: 13 fits; 12 draws are the fewest its bounds hold with (8: R 1.16x its bound)
def test_the_pull_of_the_maps_noise_on_the_fit_is_predicted():
    # Least squares against a model that carries a noisy map, S·(1 + (r + ε)·E(q)), is biased
    # toward the σs that shrinks the noise term (errors in variables): over maps of heavy
    # noise the fits come out low against the fit from the noiseless map, by what
    # ``map_noise_bias`` predicts from each map's own spread.
    problem, medium = _ms_photos(resolution=32)
    q = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                  problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    settings = MsSettings(batches=2, size=32, symmetry=False, window=0.5)

    def fitted(noise, seed):
        corr = render_correction(problem, q, _stand_in(noise), settings, seed=seed)
        fixed = corrected_problem(problem, corr, kappa_std=1e-6)
        lsq = fit_least_squares(fixed, q0=q)
        return lsq.q[:, 1], map_noise_bias(fixed, lsq, corr)[:, 1]

    exact, _ = fitted(0.0, 0)
    draws = np.array([fitted(NOISE_PULL, 10 * seed) for seed in range(12)])  # (draws, 2, C)
    error, pull = draws[:, 0] / exact - 1, draws[:, 1] / exact
    err_mean, err_se = error.mean(axis=0), error.std(axis=0, ddof=1) / np.sqrt(len(error))
    assert np.all(err_mean < -3 * err_se)  # the pull is there, well beyond the draws' noise
    # and predicted: the mean error less the mean predicted pull within 3 standard errors
    assert np.all(np.abs(err_mean - pull.mean(axis=0)) < 3 * err_se + 0.1 * np.abs(err_mean))


NOISE_PULL = 1.0


def test_fit_multiple_scattering_correct_on_the_command_line(tmp_path, capsys):
    scene = make_scene(**{"camera.resolution": [32, 32]})
    setup = write_setup(tmp_path / "setup.toml", scene)
    rc, err = run_cli(capsys, "synth", "--setup", str(setup), "--material", "Lowfat Milk", "--volume-ml", "1",
                      "--spp", "32", "--stack", "none", "--seed", "2", "--out", str(tmp_path / "s"))
    assert rc == 0, err
    base = [str(tmp_path / "s" / "measurement"), "--reference", str(tmp_path / "s" / "reference"), "--setup",
            str(setup)]
    # a correction image half the photo's width (``_Grids``)
    rc, err = run_cli(capsys, "fit", *base, "--multiple-scattering", "correct", "--ms-spp", "32", "--ms-size", "16",
                      "--out", str(tmp_path / "fit"))
    assert rc == 0, err
    result = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert result["multiple_scattering"] == "correct"
    for ch in result["channels"]:
        corr = result["diagnostics"][ch]["multiple_scattering_correction"]
        assert 1 <= corr["iterations"] <= 5
        assert corr["monte_carlo_std"]["sigma_s"] > 0
        # measured only once a map pools two or more corrections; a factor on the variance, at least 1
        assert corr.get("monte_carlo_jackknife_factor", 1.0) >= 1.0
        # the pull of the map's noise, subtracted (fit.multiple.map_noise_bias); the
        # jackknife's estimate of the rest, reported only, once a map pools corrections
        pull = corr["monte_carlo_bias"]
        assert pull["subtracted"] is True and all(np.isfinite(pull[k]) for k in ("sigma_s", "sigma_t", "g"))
        assert corr.get("monte_carlo_bias_jackknife", {"subtracted": False})["subtracted"] is False
        assert corr["multiple_scattering_fraction"] > 0
        assert corr["image_pixels"] == [16, 16]
        assert set(corr["single_scattering"]) == {"sigma_s", "sigma_t", "g"}
        assert corr["stopped_by"] in ("moved_below_tol", "moves_within_monte_carlo_noise", "max_iterations")
        # converged: a move below tol or within its Monte Carlo noise, at or before the stop
        assert corr["converged"] == (corr["converged_at"] is not None)
        assert corr["stopped_by"] == "max_iterations" or corr["converged"]
        assert corr["converged_at"] is None or 1 <= corr["converged_at"] <= corr["iterations"]
        # the renderer's tallies give the fixed point's gain, and the stds are the fixed point's
        assert corr["fixed_point_gain"] >= 0 and set(corr["std_inflation"]) == {"sigma_s", "sigma_t", "g"}
        assert all(v > 0 for v in corr["std_inflation"].values())
        said = [w for w in result["warnings"] if w.startswith(f"{ch}: the corrected fit follows")]
        assert bool(said) == (corr["fixed_point_gain"] > 0.5)
        # the warnings say when the correction's own noise is most of the std, and when the
        # share is beyond what the correction was shown to do
        est = result["estimates"][ch]
        noisy = any(corr["monte_carlo_std"][k] > 0.7 * est[k]["std"] for k in ("sigma_s", "sigma_t"))
        said = [w for w in result["warnings"] if w.startswith(f"{ch}: the Monte Carlo noise of the multiple")]
        assert bool(said) == noisy
        beyond = [w for w in result["warnings"] if w.startswith(f"{ch}:")
                  and ("fails beyond" in w or "fitted where it dominates" in w)]
        assert bool(beyond) == (corr["multiple_scattering_fraction"] > 0.5)
        if beyond:  # the warning names the regime the fit took
            assert ("fitted where it dominates" in beyond[0]) == corr["dominant_multiple_scattering"]
    rc, err = run_cli(capsys, "fit", *base, "--ms-spp", "0", "--out", str(tmp_path / "bad"))
    assert rc == 2 and "--ms-spp" in err and len(err.splitlines()) == 1
    rc, err = run_cli(capsys, "fit", *base, "--ms-dominant-spp", "0", "--out", str(tmp_path / "bad"))
    assert rc == 2 and "--ms-dominant-spp" in err and len(err.splitlines()) == 1
    for schedule in ("4,8,x", "4,0,16", "", "1,2,3,4,5,6"):
        rc, err = run_cli(capsys, "fit", *base, "--ms-dominant-batches", schedule, "--out", str(tmp_path / "bad"))
        assert rc == 2 and "--ms-dominant-batches" in err and len(err.splitlines()) == 1, (schedule, err)
    rc, err = run_cli(capsys, "fit", *base, "--ms-dominant-pool", "-1", "--out", str(tmp_path / "bad"))
    assert rc == 2 and "--ms-dominant-pool" in err and len(err.splitlines()) == 1
    rc, err = run_cli(capsys, "fit", *base, "--multiple-scattering", "correct", "--ms-size", "4", "--out",
                      str(tmp_path / "bad"))
    assert rc == 2 and "--ms-size" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "bad").exists()
    rc, err = run_cli(capsys, "fit", *base, "--multiple-scattering", "sometimes", "--out", str(tmp_path / "bad"))
    assert rc == 2 and "sometimes" in err


def test_expected_std_is_the_scatter_of_fits_with_that_noise():
    """fit.plan's Cramér–Rao std against the std of fits to photos with its noise model."""
    from fit.plan import _photos, expected_std

    scene = make_scene(**{"camera.resolution": [48, 48]})
    geom = prepare_render(scene)
    medium = Medium.hg([1e-4, 2e-4, 3e-4], [1.5e-3, 2e-3, 2.5e-3], [0.9, 0.85, 0.8])
    electrons = 5000.0
    ref, meas = _photos(scene, geom, medium, electrons)
    rng = np.random.default_rng(1)
    noisy = [Bundle(radiance=b.radiance + rng.standard_normal(b.radiance.shape) * np.sqrt(b.variance),
                    variance=b.variance, channels=b.channels) for b in (ref, meas)]
    # with and without the fit's model-error floor (`dilumen fit --model-error`), which the
    # plan weighs as the fit does
    stds = []
    for model_error in (0.0, 0.01):
        std, dynamic = expected_std(scene, medium, electrons, geom, model_error=model_error)
        lsq = fit_least_squares(build_problem(scene, noisy[1], noisy[0], geom=geom, model_error=model_error),
                                excess_noise=False)
        fit_std = np.sqrt(lsq.cov_unscaled[:, 1, 1]) / np.asarray(medium.sigma_s)
        assert np.allclose(std["sigma_s"], fit_std, rtol=0.15), (model_error, std["sigma_s"], fit_std)
        assert np.all(std["g"] > 0) and dynamic > 10
        stds.append(std["sigma_s"])
    # the floor is on the glow alone, a small part of most pixels here (the std 2-5 % larger)
    assert np.all(stds[1] > 1.01 * stds[0])


def test_expected_std_of_the_corrected_fit_in_its_limits():
    from fit.plan import expected_std, expected_std_corrected

    scene = make_scene(**{"camera.resolution": [32, 32]})
    c = scene.n_channels
    medium = Medium.hg(np.full(c, 1e-5), np.array([2.0e-3, 2.4e-3, 2.8e-3]), np.array([0.9, 0.88, 0.85]))

    def stand_in(amplitude, noise, with_tallies=True):
        def render(scene, medium, radiance, spp, seed, tallies=with_tallies):
            single = _single_glow(scene, medium, radiance)
            extra = _multiple(single, medium.sigma_s, amplitude)
            extra = extra * (1 + noise * np.random.default_rng(seed).standard_normal(extra.shape))
            if not tallies:
                return single + extra, single
            t = np.stack([2.0 * extra, 150.0 * extra, -0.5 * extra, 150.0 * single, -0.5 * single], axis=-1)
            return single + extra, single, t
        return render

    # No multiple scattering: the corrected fit is the single-scattering one with κ = 0, and so
    # are its stds: those of that fit of the same noiseless photos, and no larger than the
    # Cramér–Rao bounds of ``expected_std`` (the single-scattering fit, κ free): a parameter
    # held fixed cannot lose information (σt's std falls 3x here, the glow's fall-off joining
    # the bulb's attenuation).
    from fit.lsq import physical_std
    from fit.multiple import KAPPA_FIXED
    from fit.plan import _photos

    ref, meas = _photos(scene, prepare_render(scene), medium, 20000.0)
    problem = dataclasses.replace(build_problem(scene, meas, ref, model_error=0.01), kappa_std=KAPPA_FIXED)
    lsq = fit_least_squares(problem, excess_noise=False)
    phys = physical_std(lsq.cov, lsq.q)
    fitted = {"sigma_s": phys[:, 0] / lsq.q[:, 1], "sigma_t": phys[:, 1] / (lsq.q[:, 0] + lsq.q[:, 1]), "g": phys[:, 2]}
    single, _ = expected_std(scene, medium)
    none = expected_std_corrected(scene, medium, stand_in(0.0, 0.0), MsSettings(size=32), spp=16)
    assert not none.dominant and np.allclose(none.multiple_scattering, 0.0)
    for key in ("sigma_s", "sigma_t", "g"):
        np.testing.assert_allclose(none.std[key], fitted[key], rtol=0.02)
        assert np.all(none.std[key] <= 1.02 * single[key]), (key, none.std[key], single[key])
    # A noisy halo (16-22 %): the correction's Monte Carlo noise adds to the photo's, by a
    # variance that falls as 1 / (the fit's paths).
    few, many = (expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3), MsSettings(size=32, spp=spp),
                                        spp=16) for spp in (256, 1024))
    assert not few.dominant and np.all((few.multiple_scattering > 0.1) & (few.multiple_scattering < 0.3))
    mc_var = [e.std["sigma_s"] ** 2 - e.data_std["sigma_s"] ** 2 for e in (few, many)]
    assert np.all(mc_var[0] > 0) and np.all(np.abs(mc_var[0] / mc_var[1] / 4 - 1) < 0.15), mc_var
    # Above the dominant threshold the fit's regime is planned for: its final map's paths
    # (the pool of the schedule's last two corrections, 32 + 64 batches by default, of a
    # quarter of --ms-spp each; the last correction alone with a pool of 0), and it needs
    # the tallies' slopes.
    dom = expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3),
                                 MsSettings(size=32, spp=256, dominant_above=0.1), spp=16)
    assert dom.dominant and dom.fit_spp == 96 * 64
    short = expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3),
                                   MsSettings(size=32, spp=256, dominant_above=0.1, dominant_batches=(4, 8, 16)),
                                   spp=16)
    assert short.dominant and short.fit_spp == 24 * 64
    last = expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3),
                                  MsSettings(size=32, spp=256, dominant_above=0.1, dominant_pool=0), spp=16)
    assert last.dominant and last.fit_spp == 64 * 64
    # the Monte Carlo part of the variance falls as 1 / (the final map's paths)
    dom_var, short_var = (e.std["sigma_s"] ** 2 - e.data_std["sigma_s"] ** 2 for e in (dom, short))
    assert np.all(np.abs(short_var / dom_var / 4 - 1) < 0.15), (short_var, dom_var)
    # Synthetic photographs of few paths per pixel (photo_spp) carry their render's noise,
    # which the plan adds to the camera's: the photo's part of the std grows, and goes
    # back to the camera's alone as the paths grow without bound.
    noisy_photo, clean_photo = (expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3),
                                                       MsSettings(size=32, spp=256), spp=16, photo_spp=n)
                                for n in (64, 10**9))
    assert np.all(noisy_photo.data_std["sigma_s"] > 1.2 * few.data_std["sigma_s"])
    np.testing.assert_allclose(clean_photo.data_std["sigma_s"], few.data_std["sigma_s"], rtol=0.01)
    with pytest.raises(ValueError, match="tallies"):
        expected_std_corrected(scene, medium, stand_in(MS_AMPLITUDE, 0.3, with_tallies=False),
                               MsSettings(size=32, dominant_above=0.1), spp=16)


def test_render_noise_of_monte_carlo_photographs():
    """fit.plan.render_noise against the spread of renders of that many paths per pixel."""
    from fit.plan import render_noise

    scene = make_scene(**{"camera.resolution": [12, 16]})
    c = scene.n_channels
    medium = Medium.hg(np.zeros(c), np.full(c, 1e-3), np.full(c, 0.9))
    yy, xx = np.mgrid[0:12, 0:16]
    base = np.exp(-((yy - 6.0) ** 2 + (xx - 8.0) ** 2) / 40.0)[..., None] * np.array([1.0, 2.0, 3.0])  # (H, W, C)
    per_path = np.array([1.0, 2.0, 4.0])  # relative std of one path's contribution

    def stand_in(scene, medium, radiance, spp, seed, tallies=True):
        noise = np.random.default_rng(seed).standard_normal(base.shape) * per_path / np.sqrt(spp)
        return base * (1 + noise), base

    glow = 2.0 * np.moveaxis(base, -1, 0).reshape(c, -1)  # (C, P) the photo's glow
    photo_spp = 4096
    photos = np.stack([stand_in(scene, medium, None, photo_spp, 1000 + k)[0] for k in range(400)])
    spread = (2.0 * np.moveaxis(photos, -1, 1).reshape(400, c, -1)).var(axis=0, ddof=1)  # (C, P)
    want = glow**2 * per_path[:, None] ** 2 / photo_spp
    np.testing.assert_allclose(spread, want, rtol=0.3)  # 400 draws: the truth's scatter is ~7 %
    per_pixel = render_noise(scene, medium, stand_in, glow, photo_spp, spp=640, batches=64, seed=3)
    # 63 degrees of freedom a pixel: ~18 % each, the image's mean within a few per cent
    assert np.median(np.abs(per_pixel / want - 1)) < 0.25
    np.testing.assert_allclose(per_pixel.mean(axis=1) / want.mean(axis=1), 1.0, atol=0.05)
    # per ring about the bulb's image: relative variances pooled over the ring's pixels
    rings = np.floor(np.hypot(yy - 6.0, xx - 8.0)).astype(int).ravel()
    ringed = render_noise(scene, medium, stand_in, glow, photo_spp, spp=640, batches=64, seed=3, rings=rings)
    assert np.median(np.abs(ringed / want - 1)) < np.median(np.abs(per_pixel / want - 1))
    np.testing.assert_allclose(ringed / want, 1.0, atol=0.45)


def test_plan_for_either_fit_and_bad_requests(tmp_path, capsys):
    from fit.plan import CORRECTED_MS_MAX, RESIDUAL_BIAS

    setup = write_setup(tmp_path / "setup.toml", make_scene(**{"camera.resolution": [48, 48]}))
    plans = {}
    for fit in ("single", "corrected"):
        rc, err = run_cli(capsys, "plan", "--setup", str(setup), "--material", "Lowfat Milk", "--fit", fit,
                          "--ms-spp", "64", "--refine-spp", "128", "--ms-size", "24",
                          "--out", str(tmp_path / f"plan_{fit}.json"))
        assert rc == 0, err
        plans[fit] = json.loads((tmp_path / f"plan_{fit}.json").read_text())
        assert plans[fit]["fit"] == fit
    for fit, plan in plans.items():
        best = plan["recommended"]
        errors = [r["expected_relative_error"] for r in plan["rows"]]
        # The corrected plan's finalists, the 3 best of the grid and the published amount,
        # planned again from more paths at other seeds, and then any grid row that promises
        # less than the best of them; the recommendation is the best finalist.
        finalists = [r for r in plan["rows"] if r["finalist"]]
        if fit == "corrected":
            assert len(finalists) >= 2 and best in finalists and plan["published"]["finalist"]
            assert all(r["spp"] == (128 if r["finalist"] else 64) for r in plan["rows"])
            assert best["expected_relative_error"] == min(r["expected_relative_error"] for r in finalists)
            assert min(errors) == best["expected_relative_error"]  # no grid row below it is left
        else:
            assert not finalists and best["expected_relative_error"] == min(errors)
        # the published amount (16 ml in 23 l) is planned too, as one of the rows
        assert plan["published"]["volume_ml"] == 16.0 and plan["published"] in plan["rows"]
        assert best["expected_relative_error"] <= plan["published"]["expected_relative_error"]
        assert plan["photo_spp"] is None and plan["model_error"] == 0.01
        assert (plan["ms_spp"], plan["ms_size"]) == (64, 24)  # the corrections a 24-pixel image (--ms-size)
        assert errors[0] > 3 * best["expected_relative_error"]  # too dilute: σt from a faint attenuation
        assert best["frames"] >= 3
    single, corrected = plans["single"]["recommended"], plans["corrected"]["recommended"]
    # A single-scattering fit wants little multiple scattering, hence little milk (the
    # published 16 ml in 23 l roughly doubles the glow by multiple scattering).
    assert all(v["multiple_scattering_fraction"] < 0.15 for v in single["channels"].values())
    assert 0.05 < single["volume_ml"] < 8.0
    # The corrected fit (measured on the benchmark within its std up to 304 % multiple
    # scattering) gets more, near the published amount (17.9 ml at 64×64, 128 paths), within
    # the shares where the correction was shown, and a smaller expected error.
    assert all(v["multiple_scattering_fraction"] <= CORRECTED_MS_MAX for v in corrected["channels"].values())
    assert 4.0 < corrected["volume_ml"] < 40.0 and corrected["volume_ml"] > 3 * single["volume_ml"]
    assert corrected["expected_relative_error"] < single["expected_relative_error"]
    assert corrected["dominant_multiple_scattering"]
    # Each row's error: the worst of σs's and σt's std, each with the fit's bias on top, and
    # g's relative to 1 − g, worst channel; the corrected fit is charged the single fit's
    # bias beyond what was shown.
    from model.materials import find_material

    one_minus_g = 1 - np.asarray(find_material("Lowfat Milk").g)
    for fit, plan in plans.items():
        for row in plan["rows"]:
            ms = np.array([v["multiple_scattering_fraction"] for v in row["channels"].values()])
            beta_s, beta_t = RESIDUAL_BIAS["single" if fit == "single" or np.any(ms > CORRECTED_MS_MAX) else fit]
            want = max(max(np.hypot(v["std_sigma_s_relative"], beta_s * v["multiple_scattering_fraction"]),
                           np.hypot(v["std_sigma_t_relative"], beta_t * v["multiple_scattering_fraction"]),
                           v["std_g"] / one_minus_g[i])
                       for i, v in enumerate(row["channels"].values()))
            assert row["expected_relative_error"] == pytest.approx(want, rel=1e-9)
            if fit == "corrected":  # the regime the fit would take (fit.multiple.MsSettings.dominant_above)
                assert row["dominant_multiple_scattering"] == bool(np.any(ms > 0.5))
    for argv, word in [(["--material", "Lowfat Milk", "--guess", "0,0.1,0.9"], "one of"),
                       ([], "one of"),
                       (["--material", "Liquid Unobtainium"], "Unobtainium"),
                       (["--guess", "0,0.1"], "--guess"),
                       (["--guess", "0,0.1,1.5"], "--guess"),
                       (["--material", "Lowfat Milk", "--electrons", "-1"], "--electrons"),
                       (["--material", "Lowfat Milk", "--fit", "both"], "--fit"),
                       (["--material", "Lowfat Milk", "--ms-spp", "4"], "--ms-spp"),
                       (["--material", "Lowfat Milk", "--fit-ms-spp", "0"], "--fit-ms-spp"),
                       (["--material", "Lowfat Milk", "--fit-ms-dominant-batches", "4,-8"],
                        "--fit-ms-dominant-batches"),
                       (["--material", "Lowfat Milk", "--fit-ms-dominant-pool", "-1"], "--fit-ms-dominant-pool"),
                       (["--material", "Lowfat Milk", "--refine", "-1"], "--refine"),
                       (["--material", "Lowfat Milk", "--refine-spp", "4"], "--refine-spp"),
                       (["--material", "Lowfat Milk", "--ms-size", "4"], "--ms-size"),
                       (["--material", "Lowfat Milk", "--photo-spp", "0"], "--photo-spp"),
                       (["--material", "Lowfat Milk", "--fit", "single", "--photo-spp", "64"], "--photo-spp"),
                       (["--material", "Lowfat Milk", "--model-error", "-0.1"], "--model-error")]:
        rc, err = run_cli(capsys, "plan", "--setup", str(setup), *argv)
        assert rc == 2 and word in err and len(err.splitlines()) == 1, (argv, err)


def test_pooled_corrections_and_the_noise_they_weigh_with():
    rng = np.random.default_rng(0)
    c, p = 2, 50
    single = rng.uniform(1.0, 2.0, (c, p))

    at = np.array([[0.01, 0.011, 0.9], [0.02, 0.022, 0.85]])

    def correction(batches, noise, at=at, slopes=(1.0, 0.0, 0.0)):
        r = 0.3 + noise * rng.standard_normal((batches, c, p))
        return MsCorrection(at=at, ratio=r.mean(axis=0), batch_ratio=r,
                            slopes=np.broadcast_to(np.asarray(slopes)[None, :, None], (c, 3, p)).copy(),
                            share=np.array([0.1, 0.2]), seconds=1.0, single_glow=single)

    a, b = correction(2, 0.03), correction(8, 0.03)
    pooled = pool_corrections([a, b])
    assert pooled.batch_ratio.shape == (10, c, p)
    # the mean of all batches: each batch the same paths per pixel
    np.testing.assert_allclose(pooled.ratio, (2 * a.ratio + 8 * b.ratio) / 10)
    np.testing.assert_allclose(pooled.share, [0.1, 0.2])
    # Var(model) = S² Var(r̄), Var(r̄) = per-batch variance / batches: 0.03²/10 here
    var = pooled.model_variance / single**2 / 0.03**2
    assert 0.07 < var.mean() < 0.13
    # A correction rendered elsewhere is carried to the latest estimate by its slopes:
    # r ∝ σs^a_k e^{−a_L σt} e^{a_g g}, here σs 10 % lower, σt 10 % lower, g 0.01 lower.
    slopes = (2.5, 40.0, -3.0)
    old = correction(4, 0.0, at=at * [0.9, 0.9, 1.0] - [0, 0, 0.01], slopes=slopes)
    new = correction(4, 0.0, slopes=slopes)
    moved = pool_corrections([old, new])
    grow = (1 / 0.9) ** 2.5 * np.exp(-40.0 * 0.1 * at[:, 1] - 3.0 * 0.01)
    np.testing.assert_allclose(moved.batch_ratio[:4], old.batch_ratio * grow[None, :, None], rtol=1e-12)
    np.testing.assert_allclose(moved.ratio, np.broadcast_to(0.3 * (1 + grow[:, None]) / 2, (c, p)), rtol=1e-12)
    agree = correction(8, 0.0)
    assert np.all(agree.model_variance == 0)
    problem, _ = _ms_photos(resolution=16)
    nc, npx = problem.reference.shape
    r = 0.05 + 0.01 * rng.standard_normal((4, nc, npx))
    corr = MsCorrection(at=np.tile([0.01, 0.011, 0.9], (nc, 1)), ratio=r.mean(axis=0), batch_ratio=r,
                        slopes=np.zeros((nc, 3, npx)), share=np.zeros(nc), seconds=0.0, single_glow=np.ones((nc, npx)))
    fixed = corrected_problem(problem, corr)
    np.testing.assert_allclose(fixed.var_model, corr.model_variance)
    assert np.all(fixed.var_model > 0) and fixed.kappa_std == problem.kappa_std  # κ free by default
    assert corrected_problem(problem, corr, kappa_std=1e-6).kappa_std == 1e-6
    assert corrected_problem(problem, corr, weigh_noise=False).var_model is None


def _flat_problem():
    problem, medium = _ms_photos(resolution=24)
    q = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                  problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    return problem, q


def test_the_next_fit_starts_at_the_estimate_whatever_the_sign_of_sigma_a():
    """An estimate with σa < 0 — the unconstrained optimum where a faint photograph cannot
    tell σt from 0 — is the next corrected fit's start as it is (``fit_least_squares``'s q0;
    θ's albedo, within [0, 1], had put σs at σt, 4000× too low for lowfat milk at 0.1 ml, and
    the fit wandered to g < 0). The iteration's coordinates (``_coords``) are log σ where σ is
    many stds from 0 and linear in σ through 0, and give the estimate back."""
    from fit.lsq import _model_at
    from fit.multiple import _coords, _from_coords, _start

    problem, q = _flat_problem()
    unphysical = q.copy()
    unphysical[:, 0] = -0.5 * q[:, 1]  # σt = σs / 2
    photo, _ = _model_at(problem, unphysical)
    faint = dataclasses.replace(problem, measurement=np.where(problem.mask, photo, 0.0))
    start = _start(unphysical)
    lsq = fit_least_squares(faint, q0=start, excess_noise=False)
    assert np.array_equal(lsq.q0, start) and np.all(start[:, 4] == 0.0)
    np.testing.assert_allclose(lsq.q[:, :3], unphysical[:, :3], rtol=1e-5, atol=1e-9)
    assert np.all(lsq.steps <= 2), lsq.steps  # started at its optimum, it stays there
    # coordinates: back to the same q; log-like far from 0, linear near it
    std = np.stack([0.01 * q[:, 1], np.full(len(q), 1e-3 * q[:, 1].max())], axis=-1)
    x = _coords(unphysical, std)
    np.testing.assert_allclose(_from_coords(x, unphysical, std), unphysical, rtol=1e-12)
    up = unphysical.copy()
    up[:, 1] *= 1.01  # σs 100 stds from 0: a 1 % change is 0.01 in log σs
    np.testing.assert_allclose(_coords(up, std)[:, 0] - x[:, 0], np.log(1.01), rtol=1e-3)
    tiny = std[:, 1] * np.array([1e-3, -1e-3, 0.0])[:, None]  # σt within 0.001 std of 0, σs as before
    near = np.stack([tiny[:, 0] - q[:, 1], q[:, 1], q[:, 2], q[:, 3], q[:, 4]], axis=-1)
    np.testing.assert_allclose(_coords(near, std)[:, 1], tiny[:, 0] / std[:, 1], rtol=1e-6, atol=1e-12)


def test_rare_bright_paths_keep_the_ratio_unbiased():
    # Far from the bulb the excess rides on rare paths of large contribution: here each pixel
    # of each batch holds 200× its single glow with probability 2 %, else nothing (mean 4×).
    # The ratio must keep that mean (a bound of 100× per pixel, as before, halves it).
    problem, q = _flat_problem()

    def spiky(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        spikes = np.random.default_rng(seed).random(single.shape) < 0.02
        return single * (1 + 200.0 * spikes), single

    corr = render_correction(problem, q, spiky, MsSettings(batches=8, size=24, spp=64))
    inside = corr.single_glow > 1e-3 * corr.single_glow.max(axis=1, keepdims=True)
    mean = np.array([corr.ratio[c][inside[c]].mean() for c in range(len(corr.ratio))])
    # ~350 pixels × 8 batches of a 2 % event: ±13 % (1 std)
    assert np.all(np.abs(mean / 4.0 - 1) < 0.4), mean


def test_slopes_from_derivative_tallies_and_the_factor_they_give():
    # A stand-in whose tallies say: the multiply scattered light has k = 3.5 events on
    # average, a path 20 mm longer and a phase score 2 higher than the single-scattered
    # light's (⟨L⟩_S = 150 mm, ⟨G⟩_S = −0.5): the slopes a_k, a_L, a_g are 2.5, 20, 2.
    problem, q = _flat_problem()

    def with_tallies(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        multiple = 0.3 * single
        tallies = np.stack([3.5 * multiple, 170.0 * multiple, 1.5 * multiple, 150.0 * single, -0.5 * single], axis=-1)
        return single + multiple, single, tallies

    for where in ("image", "pixels", "rings"):
        corr = render_correction(problem, q, with_tallies,
                                 MsSettings(batches=2, size=24, spp=16, derivatives=True, slopes=where))
        inside = corr.single_glow > 1e-3 * corr.single_glow.max(axis=1, keepdims=True)
        for i, want in enumerate((2.5, 20.0, 2.0)):
            np.testing.assert_allclose(corr.slopes[:, i][inside], want, rtol=1e-6)
    # Tallies in only some batches (``tally_batches``): the others are asked for none, and the
    # slopes, ratios of the tallies to M and S, come from the tallied batches' own paths
    # (here the plain batches' excess is twice as bright, which would move a_k if mixed in).
    asked = []

    def some_tallies(scene, medium, radiance, spp, seed, tallies=True):
        asked.append(tallies)
        full, single, t = with_tallies(scene, medium, radiance, spp, seed)
        return (full, single, t) if tallies else (single + 2.0 * (full - single), single)

    corr = render_correction(problem, q, some_tallies,
                             MsSettings(batches=4, size=24, spp=32, derivatives=True, tally_batches=1))
    assert sorted(asked) == [False, False, False, True]
    inside = corr.single_glow > 1e-3 * corr.single_glow.max(axis=1, keepdims=True)
    for i, want in enumerate((2.5, 20.0, 2.0)):
        np.testing.assert_allclose(corr.slopes[:, i][inside], want, rtol=1e-6)
    with pytest.raises(ValueError, match="tallies"):  # a renderer without them cannot give the slopes
        render_correction(problem, q, _stand_in(0.0), MsSettings(batches=1, size=24, spp=8, derivatives=True))
    plain = render_correction(problem, q, with_tallies, MsSettings(batches=2, size=24, spp=16))
    assert np.all(plain.slopes[:, 0] == 1) and np.all(plain.slopes[:, 1:] == 0)  # derivatives off
    # ms_factor (the model's, in JAX) is 1 + r₀·growth, growth = (σs/σs₀)^a_k e^{−a_L Δσt + a_g Δg}
    import jax.numpy as jnp

    from fit.problem import ms_factor

    moved = q.copy()
    moved[:, 1] *= 1.1
    moved[:, 2] = np.arctanh(np.tanh(q[:, 2]) - 0.01)
    growth = 1.1**2.5 * np.exp(-20.0 * 0.1 * q[:, 1] - 2.0 * 0.01)
    np.testing.assert_allclose(corr.growth(moved)[inside[0][None].repeat(3, 0)].reshape(3, -1),
                               np.broadcast_to(growth[:, None], (3, inside[0].sum())), rtol=1e-9)
    factor = np.stack([np.asarray(ms_factor(jnp.asarray(moved[c]), jnp.asarray(corr.terms[c]))) for c in range(3)])
    np.testing.assert_allclose(factor, 1 + corr.ratio * corr.growth(moved), rtol=1e-9)
    # at the estimate it was rendered at, the factor is 1 + r₀ whatever the slopes
    at = np.stack([np.asarray(ms_factor(jnp.asarray(q[c]), jnp.asarray(corr.terms[c]))) for c in range(3)])
    np.testing.assert_allclose(at, 1 + corr.ratio, rtol=1e-12)


def test_similarity_start_keeps_extinction_and_reduced_scattering(ms_photos):
    from fit.multiple import SIMILARITY_ALBEDO, similarity_start

    q = np.array([[2e-3, 5e-3, np.arctanh(0.8), 1.0, 0.3], [1e-4, 2e-3, np.arctanh(0.9), 2.0, 0.0]])
    out = similarity_start(q, np.array([True, False]))
    np.testing.assert_allclose(out[0, 0] + out[0, 1], 7e-3)  # σt kept
    np.testing.assert_allclose(out[0, 1] * (1 - np.tanh(out[0, 2])), 5e-3 * 0.2)  # σs(1 − g) kept
    np.testing.assert_allclose(out[0, 1] / 7e-3, SIMILARITY_ALBEDO)
    assert out[0, 3] == 1.0 and out[0, 4] == 0.0 and np.array_equal(out[1], q[1])  # L kept; other channels too
    # Started there (the threshold lowered so that the stand-in's 25-35 % trigger it), the
    # iteration still finds the truth.
    problem, medium = ms_photos
    single = fit_least_squares(problem)
    fitted = fit_with_ms_correction(problem, _stand_in(noise=0.05),
                                    MsSettings(batches=4, size=48, weigh_noise=False, similarity_above=0.1),
                                    single=single)
    assert fitted.similarity.all()
    np.testing.assert_allclose(fitted.history[1], similarity_start(single.q, fitted.similarity))
    sigma_s = np.asarray(medium.sigma_s)
    assert np.all(np.abs(fitted.lsq.q[:, 1] / sigma_s - 1) < 0.01), fitted.lsq.q[:, 1] / sigma_s - 1
    assert np.all(np.abs(np.tanh(fitted.lsq.q[:, 2]) - np.asarray(medium.g)) < 0.005)


def test_symmetric_setup_averages_the_correction_over_its_mirrors():
    # The stand-in's excess has independent noise per pixel and seed; the DESIGN.md setup has
    # 8 mirror symmetries, so its correction's noise must fall up to 8× in variance — less
    # where a pixel's mirror images lie within the smoothing window of one another (near the
    # bulb and the mirror lines): 3.6× here — its mean unchanged, and the batch spread must say so.
    problem, q = _flat_problem()
    truth = render_correction(problem, q, _stand_in(0.0), MsSettings(batches=2, size=24, spp=16, symmetry=False))
    settings = MsSettings(batches=8, size=24, spp=64)
    plain = render_correction(problem, q, _stand_in(0.5), dataclasses.replace(settings, symmetry=False), seed=40)
    mirrored = render_correction(problem, q, _stand_in(0.5), settings, seed=40)
    assert plain.symmetries == 1 and mirrored.symmetries == 8 and truth.symmetries == 1
    # where there is glow (outside the tank's image the ratio holds the nearest value inside)
    inside = ((truth.ratio > 1e-3 * truth.ratio.max(axis=1, keepdims=True))
              & (truth.single_glow > 1e-3 * truth.single_glow.max(axis=1, keepdims=True)))
    err_plain = (plain.ratio - truth.ratio)[inside] / truth.ratio[inside]
    err_mirrored = (mirrored.ratio - truth.ratio)[inside] / truth.ratio[inside]
    assert np.var(err_mirrored) < 0.4 * np.var(err_plain), (np.var(err_mirrored), np.var(err_plain))
    assert abs(np.mean(err_mirrored)) < 0.02
    var_plain, var_mirrored = (np.mean(c.model_variance[inside]) for c in (plain, mirrored))
    assert var_mirrored < 0.4 * var_plain, (var_mirrored, var_plain)
    # an off-axis bulb keeps only the mirror y → −y
    moved = dataclasses.replace(problem, scene=dataclasses.replace(
        problem.scene, source=dataclasses.replace(problem.scene.source, position=np.array([15.0, 0.0, -125.0]))))
    assert render_correction(moved, q, _stand_in(0.5), settings).symmetries == 2


def test_a_steep_convex_excess_is_not_raised_by_the_smoothing():
    # Far from the bulb the excess grows steeply and convexly (regular milk: M/S from 0.3 to 16
    # over 20 pixels). A Gaussian window raises such a profile by ½σ²∇²r — here 0.1σ²: +12 % at
    # 8 pixels — so the ring profile is taken out before smoothing: the noiseless ratio
    # M/S = 0.05 d² must come back within 1 % in every ring.
    problem, q = _flat_problem()

    def convex(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        nx, ny = scene.camera.resolution
        rows, cols = np.mgrid[0:ny, 0:nx]
        d2 = (rows + 0.5 - ny / 2) ** 2 + (cols + 0.5 - nx / 2) ** 2
        return single * (1 + 0.05 * d2)[..., None], single

    corr = render_correction(problem, q, convex, MsSettings(batches=2, size=24, spp=16, window=3.0))
    h, w = problem.shape
    rows, cols = np.divmod(np.arange(h * w), w)
    dist = np.hypot(rows + 0.5 - h / 2, cols + 0.5 - w / 2)
    inside = corr.single_glow > 1e-3 * corr.single_glow.max(axis=1, keepdims=True)
    for lo, hi in ((1.5, 3), (3, 5), (5, 6.5), (6.5, 8)):
        ring = (dist >= lo) & (dist < hi)
        for c in range(problem.n_channels):
            m = ring & inside[c]
            assert m.sum() >= 4
            got = np.mean(corr.ratio[c][m])
            want = np.mean(0.05 * dist[m] ** 2)
            assert abs(got / want - 1) < 0.01, f"ring {lo}-{hi}, channel {c}: {got:.4f} against {want:.4f}"


def test_a_coarser_correction_image_keeps_the_photos_excess_to_the_tanks_outline():
    # A photo of 48 pixels with a correction image of 24 or 12: each correction pixel holds
    # the area means of M and S over the photo's pixels it covers (here exactly, without
    # noise), with M / S = 0.05 d² (d in the photo's pixels) steep and convex. The excess the
    # correction puts on the photo's pixels must keep M ring by ring and along the tank's
    # outline: within 1 % at 24 pixels, 3 % at 12. (Bilinear interpolation of the coarse ratio
    # from the coarse pixels' centres, with zeros outside the tank, had kept 54-59 % of it
    # along the outline, and 89 % 5-8 pixels from the bulb at 12 pixels.)
    problem, medium = _ms_photos(resolution=48)
    q = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                  problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    h, w = problem.shape
    rows, cols = np.mgrid[0:h, 0:w]
    dist = np.hypot(rows + 0.5 - h / 2, cols + 0.5 - w / 2)
    single = np.asarray(render_components(problem.geom, medium, np.exp(q[:, 3]))[0], np.float64)
    excess = single * (0.05 * dist ** 2)[..., None]

    def area_means(scene, medium_, radiance, spp, seed):
        nx, ny = scene.camera.resolution
        k = h // ny

        def down(a):
            return a.reshape(ny, k, nx, k, -1).mean(axis=(1, 3))
        return down(single + excess), down(single)

    inside = single.max(axis=-1) > 0
    padded = np.pad(inside, 1)
    outline = inside & ~(padded[2:, 1:-1] & padded[:-2, 1:-1] & padded[1:-1, 2:] & padded[1:-1, :-2])
    assert outline.sum() > 50 and dist[inside].max() > 20
    for size in (24, 12):
        corr = render_correction(problem, q, area_means, MsSettings(batches=2, size=size, spp=16, symmetry=False))
        got = np.moveaxis(corr.ratio.reshape(-1, h, w), 0, -1) * single
        for lo, hi in ((3, 5), (5, 8), (8, 12), (12, 16), (16, 20), (20, 40)):
            m = (dist >= lo) & (dist < hi) & inside
            assert abs(got[m].sum() / excess[m].sum() - 1) < 0.04, (size, lo, hi, got[m].sum() / excess[m].sum())
        assert abs(got[outline].sum() / excess[outline].sum() - 1) < 0.04, (size, got[outline].sum() / excess[outline].sum())
        assert abs(got[inside].sum() / excess[inside].sum() - 1) < 0.01


def _steep_stand_in(power: float):
    """A RenderAllOrders with derivative tallies whose excess grows as σs^power against the
    single glow (the model's default slope is 1): M = 0.3 (σs/σs_ref)^power S, with tallies
    that say so (⟨k⟩_M = power + 1) and no extra path or phase score (a_L = a_g = 0)."""
    def render(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        multiple = 0.3 * (np.asarray(medium.sigma_s) / 2e-3) ** power * single
        tallies = np.stack([(power + 1) * multiple, 150.0 * multiple, -0.5 * multiple, 150.0 * single,
                            -0.5 * single], axis=-1)
        return single + multiple, single, tallies
    return render


def test_fixed_point_gain_predicts_how_the_fit_follows_the_map():
    # Where the excess grows faster with σs than the model's slope says, the corrected fit
    # moves with the estimate its map was rendered at: G = ∂F/∂q₀ from the tallies must
    # predict that move (a finite difference of two corrections, the weights kept), and
    # the fixed point's covariance is F's through (I − G)⁻¹. (On the Monte Carlo renderer:
    # σs₀ −10 % at σt kept moved F's σs by −1.1/−2.0/−1.8 % predicted and −1.3/−1.9/−1.2 %
    # measured on espresso, −12.6/−11.2/−11.4 % and −11.6/−9.3/−8.9 % on regular milk.)
    from fit.multiple import _start, fixed_point_gain, through_fixed_point

    problem, q = _flat_problem()
    settings = MsSettings(batches=2, size=24, spp=16)
    render = _steep_stand_in(3.0)
    c0 = render_correction(problem, q, render, settings)
    assert np.allclose(c0.tally_slopes[:, 0][c0.single_glow > 0], 3.0)
    f0 = fit_least_squares(corrected_problem(problem, c0, weigh_noise=False))
    gain = fixed_point_gain(corrected_problem(problem, c0, weigh_noise=False), f0, c0)
    moved = q.copy()
    moved[:, 1] *= 1.02
    moved[:, 0] -= 0.02 * q[:, 1]  # σt kept
    c1 = render_correction(problem, moved, render, settings)
    f1 = fit_least_squares(corrected_problem(problem, c1, weigh_noise=False), weights_of=f0,
                           q0=_start(f0.q))
    measured = (f1.q - f0.q)[:, 1]
    predicted = np.einsum("cij,cj->ci", gain, moved - q)[:, 1]
    assert np.all(np.abs(measured) > 0.005 * q[:, 1])  # the map does move the fit
    np.testing.assert_allclose(predicted, measured, rtol=0.15)  # measured: within 0.6 %
    # a map that moves as the model says (slopes from the same tallies) leaves nothing to follow
    matched = dataclasses.replace(c0, slopes=c0.tally_slopes)
    assert np.all(np.abs(fixed_point_gain(corrected_problem(problem, matched, weigh_noise=False), f0, matched)) < 1e-9)
    # without tallies there is no gain, and the covariance is F's own
    plain = render_correction(problem, q, _stand_in(0.0), settings)
    assert plain.tally_slopes is None and fixed_point_gain(problem, f0, plain) is None
    assert np.array_equal(through_fixed_point(f0.cov, None), f0.cov)
    # (I − G)⁻¹: a gain of 0.9 in one coordinate inflates its std tenfold
    g = np.zeros((1, 5, 5))
    g[0, 1, 1] = 0.9
    cov = np.eye(5)[None]
    np.testing.assert_allclose(through_fixed_point(cov, g)[0, 1, 1], 100.0)
    np.testing.assert_allclose(np.delete(np.delete(through_fixed_point(cov, g)[0], 1, 0), 1, 1), np.eye(4))


def test_widened_draws_take_the_fixed_points_covariance():
    # Draws of the corrected fit with its map fixed, widened to the fixed point's covariance:
    # Gaussian draws of cov_from come out with cov_to (within the sampling error of 40 000
    # draws, ~1 %), their mean kept; a non-Gaussian shape is kept up to the linear map.
    from fit.multiple import widen_draws

    rng = np.random.default_rng(4)
    a = rng.standard_normal((5, 5))
    cov_from = a @ a.T + 0.5 * np.eye(5)
    b = rng.standard_normal((5, 5))
    cov_to = cov_from + b @ b.T  # wider, and otherwise correlated
    mean = np.array([1e-5, 2e-3, 1.4, 3.0, 0.1])
    draws = {"R": rng.multivariate_normal(mean, cov_from, size=40000)}
    out = widen_draws(draws, ["R"], cov_from[None], cov_to[None])["R"]
    np.testing.assert_allclose(out.mean(axis=0), draws["R"].mean(axis=0), atol=1e-12)
    sd = np.sqrt(np.diag(cov_to))
    np.testing.assert_allclose(np.cov(out.T) / np.outer(sd, sd), cov_to / np.outer(sd, sd), atol=0.03)
    same = widen_draws(draws, ["R"], cov_from[None], cov_from[None])["R"]
    np.testing.assert_allclose(same, draws["R"], atol=1e-9)
    assert draws["R"] is not out  # the input is left as it was


def test_unphysical_channel_starts_from_its_neighbours():
    """A channel whose single-scattering fit absorbs negatively (σa far below 0) starts the
    correction from its own σt and its neighbour's albedo and g; a σa at 0 within its noise,
    and the other channels, are left alone."""
    from types import SimpleNamespace

    from fit.multiple import borrowed_start, unphysical_channels

    sigma_s = np.array([2.7e-3, 5.0e-3, 6.0e-3])
    sigma_a = np.array([-1.9e-3, -2.0e-6, 3.0e-4])  # R: −0.7 σs; G: −2e-6 ± 1e-5 (σa ≈ 0)
    std_a = np.array([1.0e-4, 1.0e-5, 1.0e-5])
    q = np.stack([sigma_a, sigma_s, np.arctanh([-0.88, 0.90, 0.85]), np.zeros(3), np.zeros(3)], axis=-1)
    cov = np.zeros((3, 5, 5))
    cov[:, 0, 0] = std_a**2
    bad = unphysical_channels(SimpleNamespace(q=q, cov=cov))
    assert bad.tolist() == [True, False, False]
    # a σa below 0 by more than 3 std but within a tenth of σs is not a wrong minimum
    q2 = q.copy()
    q2[1, 0] = -5e-5
    assert unphysical_channels(SimpleNamespace(q=q2, cov=cov)).tolist() == [True, False, False]
    sigma_t = np.array([7.0e-3, 8.0e-3, 9.0e-3])
    start = borrowed_start(q, bad, sigma_t)
    albedo_g = q[1, 1] / (q[1, 0] + q[1, 1])
    assert start[0, 0] + start[0, 1] == pytest.approx(sigma_t[0])
    assert start[0, 1] / sigma_t[0] == pytest.approx(albedo_g)
    assert start[0, 2] == q[1, 2] and start[0, 4] == 0.0
    assert np.array_equal(start[1:], q[1:])
    assert np.array_equal(borrowed_start(q, np.ones(3, bool), sigma_t), q)  # nothing to borrow from
    # without the channel's own σt (a bulb without core pixels: NaN), the neighbour's
    for own in (None, np.array([np.nan, 8.0e-3, 9.0e-3])):
        start = borrowed_start(q, bad, own)
        assert start[0, 0] + start[0, 1] == pytest.approx(q[1, 0] + q[1, 1])
        assert start[0, 1] / (start[0, 0] + start[0, 1]) == pytest.approx(albedo_g)
        assert start[0, 2] == q[1, 2] and np.array_equal(start[1:], q[1:])


def test_the_correction_starts_an_unphysical_channel_from_its_neighbour():
    # A single-scattering fit lost in a minimum with σa far below 0 (lowfat milk R at 16 ml)
    # hands the correction a start it does not leave; from its neighbour's albedo and g
    # (and its own bulb's σt) the corrected fit finds the channel again, and says so.
    from fit.multiple import correction_summary
    from fit.result import fit_summary

    problem, q = _flat_problem()
    single = fit_least_squares(problem)
    # the stand-in's halo sends every channel's single fit below σa = 0; the neighbours are
    # given the truth, channel 0 a lost minimum like lowfat milk R's
    lost = q.copy()
    lost[0, 0], lost[0, 1], lost[0, 2] = -0.7 * 2.5 * q[0, 1], 2.5 * q[0, 1], np.arctanh(-0.88)
    single = dataclasses.replace(single, q=lost)
    # five corrections: from the borrowed start (σt 3.7x) the iterates alternate about the
    # answer, σs +17, −8, +3.8, −0.7, +0.9 % with κ = 0 (+13, −0.3, +0.03 % with κ free)
    settings = MsSettings(batches=2, size=24, spp=16, max_iterations=5, similarity_above=None)
    fitted = fit_with_ms_correction(problem, _stand_in(0.0), settings, single=single)
    assert fitted.borrowed.tolist() == [True] + [False] * (problem.n_channels - 1)
    start = fitted.history[1]
    assert start[0, 2] == lost[1, 2]  # g of the neighbour
    # σt: the channel's own bulb's attenuation; without core pixels (24×24 here), the
    # initial guess's where σa is free, the neighbour's (NaN) where multiple scattering
    # dominates and the fit holds σa ≥ 0
    from fit.lsq import bulb_attenuation, initial_guess
    from fit.multiple import borrowed_sigma_t

    assert np.all(np.isnan(bulb_attenuation(problem)))
    np.testing.assert_array_equal(borrowed_sigma_t(problem, False), np.exp(initial_guess(problem)[:, 0]))
    assert np.all(np.isnan(borrowed_sigma_t(problem, True)))
    assert start[0, 0] + start[0, 1] == pytest.approx(np.exp(initial_guess(problem)[0, 0]))
    assert start[0, 1] / (start[0, 0] + start[0, 1]) == pytest.approx(lost[1, 1] / (lost[1, 0] + lost[1, 1]))
    np.testing.assert_array_equal(start[1:], lost[1:])
    phys = np.stack([fitted.lsq.q[:, 1], fitted.lsq.q[:, 0] + fitted.lsq.q[:, 1], np.tanh(fitted.lsq.q[:, 2])], -1)
    truth = np.stack([q[:, 1], q[:, 0] + q[:, 1], np.tanh(q[:, 2])], -1)
    np.testing.assert_allclose(phys[0, :2], truth[0, :2], rtol=0.03)
    assert abs(phys[0, 2] - truth[0, 2]) < 0.02
    summary = correction_summary(fitted, problem.channels)
    assert summary[problem.channels[0]]["start"] == "neighbouring channel"
    assert all(summary[ch]["start"] == "single scattering" for ch in problem.channels[1:])
    _, warnings = fit_summary(fitted.problem, fitted.lsq, correction=summary)
    said = [w for w in warnings if "absorbs negatively" in w]
    assert len(said) == 1 and said[0].startswith(f"{problem.channels[0]}:")


def _skewed_stand_in(shape: float):
    """A RenderAllOrders whose excess carries skewed noise, as Monte Carlo's does (rare
    bright paths): each pixel's excess times Gamma(shape)/shape, mean 1, per seed."""
    def render(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        extra = _multiple(single, medium.sigma_s)
        return single + extra * np.random.default_rng(seed).gamma(shape, 1.0 / shape, extra.shape), single
    return render


def test_the_ratios_variance_in_the_weights_is_a_ring_mean():
    # Skewed noise makes a pixel's variance from a few batches large where its mean came out
    # high, so weights from it favour the pixels whose excess came out low, and least squares
    # follows them down (lowfat milk at its truth's own map of 2 × 2048 paths: σs −7…−35 %
    # with those weights, −0.2…−7 % with the rings'; benchmarks/RESULTS.md). The mean
    # variance over the pixel's ring about the bulb does not follow any one pixel's draw.
    problem, medium = _ms_photos(resolution=32)
    q = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                  problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    draws = {"pixels": [], "rings": []}
    for seed in range(16):
        for how in draws:
            corr = render_correction(problem, q, _skewed_stand_in(0.5),
                                     MsSettings(batches=2, size=32, variance=how, symmetry=False), seed=10 * seed)
            draws[how].append((corr.ratio, corr.model_variance))
    ratio = np.stack([r for r, _ in draws["pixels"]])  # the same draws either way
    np.testing.assert_allclose(ratio, np.stack([r for r, _ in draws["rings"]]))
    glow = ratio.mean(axis=0) > 0
    deviation = (ratio - ratio.mean(axis=0))[:, glow]
    for how, want in (("pixels", (0.1, 1.0)), ("rings", (-0.08, 0.08))):
        var = np.stack([v for _, v in draws[how]])[:, glow]
        spread = var - var.mean(axis=0)
        corr = np.sum(deviation * spread) / np.sqrt(np.sum(deviation**2) * np.sum(spread**2))
        # the correlation of a pixel's weight's variance with its own draw: measured 0.14 per
        # pixel (the window's smoothing dilutes it), 0.05 with the rings' means
        assert want[0] < corr < want[1], (how, corr)
    # the ring means themselves: every pixel of a ring gets the ring's mean, outside the glow 0
    from fit.multiple import _ring_means

    values = np.arange(12.0).reshape(2, 6)
    use = np.array([[True, True, False, True, True, True], [True] * 6])
    out = _ring_means(values, np.array([0, 0, 1, 1, 2, 2]), use)
    np.testing.assert_allclose(out, [[0.5, 0.5, 0.0, 3.0, 4.5, 4.5], [6.5, 6.5, 8.5, 8.5, 10.5, 10.5]])


def test_the_absorption_floor_holds_sigma_a_at_zero():
    # The stand-in's 25-35 % extra glow makes the single-scattering fit put σs up and σa
    # below zero; the floor (a one-sided prior, fit.problem.FitProblem.absorption_floor)
    # holds σa ≥ 0 within a thousandth of σs, and costs nothing where σa ≥ 0.
    problem, medium = _ms_photos(resolution=24)
    free = fit_least_squares(problem)
    held = fit_least_squares(dataclasses.replace(problem, absorption_floor=1e-3))
    assert np.all(free.q[:, 0] < -0.5 * free.q[:, 1])
    assert np.all(held.q[:, 0] > -0.01 * held.q[:, 1]) and np.all(np.sqrt(held.cov[:, 0, 0]) < 0.01 * held.q[:, 1])
    sigma_t = np.asarray(medium.sigma_a + medium.sigma_s)
    at_truth = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                         problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    from fit.lsq import _loss_of, _model_at

    floored = dataclasses.replace(problem, absorption_floor=1e-3)
    model, _ = _model_at(problem, at_truth)
    w = np.where(problem.mask, 1.0, 0.0)
    np.testing.assert_allclose(_loss_of(floored, model, w, at_truth), _loss_of(problem, model, w, at_truth))
    below = at_truth.copy()
    below[:, 0] = -0.01 * below[:, 1]  # σa 1 % of σs below 0: (0.01 / 1e-3)² = 100 more
    np.testing.assert_allclose(_loss_of(floored, model, w, below) - _loss_of(problem, model, w, below), 100.0)
    assert np.all(held.q[:, 0] + held.q[:, 1] > 0.9 * sigma_t)


def test_where_multiple_scattering_dominates_the_fit_takes_the_tallies_slopes():
    # A stand-in whose halo is double scattering: two events (a_k = 1), the same path and
    # phase score as the single-scattered light (a_L = a_g = 0), as its tallies say. With
    # the threshold lowered to its 16-22 % (a stronger halo of this shape sends the single
    # fit's g to −0.9, which is not the point here), the quick look finds it above, and the
    # fit switches to dominant_settings: the tallies' slopes, κ = 0, σa ≥ 0, the batches growing.
    amplitude = MS_AMPLITUDE
    problem, medium = _ms_photos(resolution=32, amplitude=amplitude)

    def render(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        extra = _multiple(single, medium.sigma_s, amplitude)
        extra = extra * (1 + 0.05 * np.random.default_rng(seed).standard_normal(extra.shape))
        tallies = np.stack([2.0 * extra, 150.0 * extra, -0.5 * extra, 150.0 * single, -0.5 * single], axis=-1)
        return single + extra, single, tallies

    settings = MsSettings(size=32, dominant_batches=(2, 4), dominant_batch_spp=8, dominant_above=0.1)
    fitted = fit_with_ms_correction(problem, render, settings)
    assert fitted.dominant and fitted.derivatives and fitted.problem.kappa_std < 1e-3
    assert fitted.problem.absorption_floor == 1e-3
    assert len(fitted.correction.batch_ratio) >= 4  # the later corrections have 4 batches
    np.testing.assert_allclose(fitted.correction.slopes[:, 0][fitted.correction.single_glow > 0], 1.0, rtol=1e-6)
    sigma_s, g = np.asarray(medium.sigma_s), np.asarray(medium.g)
    assert np.all(fitted.correction.share > 0.1)
    # measured: σs within 0.3 %, σt within 0.3 %, g within 0.001 (the single fit: σs +2.5-3×)
    err = fitted.lsq.q[:, 1] / sigma_s - 1
    assert np.all(np.abs(err) < 0.02), err
    sigma_t = np.asarray(medium.sigma_a) + sigma_s
    assert np.all(np.abs((fitted.lsq.q[:, 0] + fitted.lsq.q[:, 1]) / sigma_t - 1) < 0.02)
    assert np.all(np.abs(np.tanh(fitted.lsq.q[:, 2]) - g) < 0.01)
    assert np.all(np.abs(fitted.single.q[:, 1] / sigma_s - 1) > 0.3)
    assert correction_summary(fitted, problem.channels)["R"]["dominant_multiple_scattering"] is True


def test_converged_where_multiple_scattering_dominates_the_corrections_complete_the_pool(monkeypatch):
    # Once the iteration has converged, a later map only averages the map's noise down, and
    # the map's bias (∝ 1/batches) wants the pool's batches, not the schedule's steps: the
    # next correction has the batches that complete the pool to dominant_pool, and the
    # iteration stops once the pool holds them. The stand-in above, started at the truth so
    # that it converges within a few corrections; its batches are counted from the seeds (the
    # k-th correction's are 1000·k + b; the quick look's 999). The map's noise is most of this
    # stand-in's std, which would keep the iteration going (MC_STOP_SHARE): the test lifts
    # that gate to see the pool's alone.
    import fit.multiple
    from fit.multiple import completing_pool, dominant_pool_of

    monkeypatch.setattr(fit.multiple, "MC_STOP_SHARE", 10.0)
    problem, medium = _ms_photos(resolution=32)
    seeds = []

    def render(scene, medium, radiance, spp, seed, tallies=True):
        seeds.append(seed)
        single = _single_glow(scene, medium, radiance)
        extra = _multiple(single, medium.sigma_s)
        extra = extra * (1 + 0.05 * np.random.default_rng(seed).standard_normal(extra.shape))
        tallies = np.stack([2.0 * extra, 150.0 * extra, -0.5 * extra, 150.0 * single, -0.5 * single], axis=-1)
        return single + extra, single, tallies

    single = fit_least_squares(problem)
    truth = np.stack([np.asarray(medium.sigma_a), np.asarray(medium.sigma_s), np.arctanh(np.asarray(medium.g)),
                      problem.log_source, np.zeros(problem.n_channels)], axis=-1)
    schedule = (2, 2, 2, 2, 2, 2)
    settings = MsSettings(size=32, dominant_batches=schedule, dominant_batch_spp=8, dominant_above=0.1,
                          dominant_pool=12, max_iterations=len(schedule))
    fitted = fit_with_ms_correction(problem, render, settings, single=dataclasses.replace(single, q=truth))
    batches = list(np.bincount([s // 1000 for s in seeds])[1:])
    k = fitted.converged_at  # measured: 4
    assert fitted.dominant and k is not None and k < len(schedule) - 1
    assert batches[:k] == list(schedule[:k])  # the schedule up to where it converged ...
    # ... then one correction that completes the pool to 12 (more than the schedule's 2), and the stop
    assert fitted.iterations == k + 1 and fitted.stopped_by == "moves_within_monte_carlo_noise"
    assert len(batches) == k + 1 and batches[k] > schedule[k]
    assert len(fitted.correction.batch_ratio) == 12
    assert np.all(np.abs(fitted.lsq.q[:, 1] / np.asarray(medium.sigma_s) - 1) < 0.02)
    # the resizing: fewer or more batches than the schedule's, none where the pool is complete
    this = MsSettings(batches=32, spp=32 * 256)
    assert (completing_pool(this, 80, 96).batches, completing_pool(this, 80, 96).spp) == (16, 16 * 256)
    assert (completing_pool(this, 24, 96).batches, completing_pool(this, 24, 96).spp) == (72, 72 * 256)
    assert completing_pool(this, 96, 96) == this and completing_pool(this, 120, 96) == this
    assert completing_pool(this, 24, 0) == this and completing_pool(this, 24, None) == this
    # the default pool: the schedule's last two corrections (96 for 4, 8, 16, 32, 64); 0 none
    assert dominant_pool_of(MsSettings()) == 96 and dominant_pool_of(MsSettings(dominant_batches=(4, 8, 16))) == 24
    assert dominant_pool_of(MsSettings(dominant_pool=0)) == 0
    # a convergence on the first corrections' noisy maps licenses no completion: from 16 of
    # 96 batches on (the schedule's 3rd correction alone), 2 of 12 here, never with a pool of 0
    from fit.multiple import licenses_completion

    assert not licenses_completion(12, MsSettings()) and licenses_completion(16, MsSettings())
    assert licenses_completion(2, settings) and not licenses_completion(1, settings)
    assert not licenses_completion(1000, MsSettings(dominant_pool=0))


def test_the_first_correction_can_switch_to_the_dominant_regime():
    # The quick look sees the share at the single-scattering estimate, which is low where
    # multiple scattering is strong (espresso at 18.5 ml). A stand-in whose quick look (16
    # paths) finds no excess at all: the first correction's own share switches the fit to
    # dominant_settings, and that correction is rendered again in that regime.
    problem, medium = _ms_photos(resolution=32)
    looks = []

    def render(scene, medium, radiance, spp, seed):
        single = _single_glow(scene, medium, radiance)
        extra = _multiple(single, medium.sigma_s) * (0.0 if spp <= 16 else 1.0)
        looks.append(spp <= 16)
        extra = extra * (1 + 0.05 * np.random.default_rng(seed).standard_normal(extra.shape))
        tallies = np.stack([2.0 * extra, 150.0 * extra, -0.5 * extra, 150.0 * single, -0.5 * single], axis=-1)
        return single + extra, single, tallies

    settings = MsSettings(size=32, spp=128, batches=4, dominant_batches=(2, 4), dominant_batch_spp=32,
                          dominant_above=0.1, max_iterations=3)
    fitted = fit_with_ms_correction(problem, render, settings)
    assert looks[0] and not any(looks[1:])  # one quick look, with nothing in it
    assert fitted.dominant and fitted.derivatives and fitted.problem.kappa_std < 1e-3
    np.testing.assert_allclose(fitted.correction.slopes[:, 0][fitted.correction.single_glow > 0], 1.0, rtol=1e-6)
    # 4 batches of the first correction in the σs scaling, then 2 again in the dominant regime, 4, 4
    assert len(looks) == 1 + 4 + sum([2, 4, 4][:fitted.iterations])
    # without the tallies the regime cannot be taken, and the fit stays in the σs scaling
    plain = fit_with_ms_correction(problem, lambda *a: render(*a)[:2], settings)
    assert not plain.dominant and not plain.derivatives


def test_fit_settings_keep_the_dominant_corrections_apart_from_ms_spp():
    """`dilumen fit`'s settings: --ms-spp sets the corrections where multiple scattering does
    not dominate; where it does, --ms-dominant-batches (4, 8, 16, 32, 64, the last repeated)
    batches of --ms-dominant-spp paths, whatever --ms-spp (the milks' corrections 1024 → 16384
    at the defaults); the command line's default schedule is fit.multiple's."""
    from dilumen.cli import DOMINANT_BATCHES, DOMINANT_SPP, FIT_SPP, MAX_CORRECTIONS, _batches
    from fit.multiple import DOMINANT_BATCHES as FIT_DOMINANT_BATCHES
    from fit.multiple import MsSettings, dominant_correction, fit_settings

    assert _batches("--ms-dominant-batches", None) == FIT_DOMINANT_BATCHES
    assert _batches("--ms-dominant-batches", DOMINANT_BATCHES) == FIT_DOMINANT_BATCHES
    assert MAX_CORRECTIONS == MsSettings().max_iterations
    for spp in (FIT_SPP, 1024, 64):
        s = fit_settings(spp, 48, 3, DOMINANT_SPP)
        assert (s.spp, s.size, s.seed) == (spp, 48, 3)
        assert [dominant_correction(s, it).spp for it in (1, 2, 3, 4, 5, 6)] == [1024, 2048, 4096, 8192, 16384,
                                                                                16384]
        assert [dominant_correction(s, it).batches for it in (1, 2, 3, 4, 5)] == [4, 8, 16, 32, 64]
    fast = fit_settings(FIT_SPP, 64, 0, DOMINANT_SPP, _batches("--ms-dominant-batches", "4,8,16"))
    assert [dominant_correction(fast, it).batches for it in (1, 2, 3, 4, 5)] == [4, 8, 16, 16, 16]
    assert [dominant_correction(fit_settings(FIT_SPP, 64, 0, 64), it).spp for it in (1, 3)] == [256, 1024]
