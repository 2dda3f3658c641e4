"""The posterior: emcee against the Laplace approximation, resuming from the HDF5 chains,
the vectorised log-probability, and calibration of the Laplace intervals over noise draws.

The images here are the model's own render plus Gaussian noise: right for testing error
bars (the issue's calibration criterion), never evidence of accuracy (test_fit.py fits
Monte Carlo images for that).
"""

import numpy as np
import pytest

from fit import build_problem, fit_least_squares
from fit.mcmc import McmcSettings, _log_prob, _surrogate_loglike, glow_taylor, run_mcmc
from fit.problem import to_theta
from fit.result import fit_summary
from data_synthetic.synth import ModelImagePairs
from model import Medium, prepare_render
from tests.conftest import make_scene

TRUTH = {"sigma_a": np.array([2e-5, 4e-5, 8e-5]), "sigma_s": np.array([1.6e-3, 2.0e-3, 2.4e-3]),
         "g": np.array([0.93, 0.90, 0.86])}
RADIANCE = 1e5  # camera units per unit radiance


def _pair(scene, geom, rng):
    """Reference and measurement rendered by the model plus noise (ModelImagePairs)."""
    medium = Medium.hg(TRUTH["sigma_a"], TRUTH["sigma_s"], TRUTH["g"])
    return ModelImagePairs(scene, medium, RADIANCE, geom=geom).draw(rng)


@pytest.fixture(scope="module")
def small():
    scene = make_scene(**{"camera.resolution": [48, 48]})
    return scene, prepare_render(scene)


def test_vectorised_log_prob_equals_one_walker_at_a_time(small):
    import jax.numpy as jnp

    scene, geom = small
    n = 48 * 48
    rng = np.random.default_rng(1)
    taylor = glow_taylor(geom, 2e-3, 0.9)
    m, w, ref, path = (jnp.asarray(rng.uniform(0.5, 1.5, n)) for _ in range(4))
    r = (ref, jnp.asarray(rng.uniform(0.0, 50.0, n)))  # with a multiple-scattering excess (σs·e ≈ 0.1)
    xs = np.column_stack([rng.uniform(0, 1e-4, 16), rng.uniform(1e-3, 3e-3, 16), rng.uniform(0.85, 0.95, 16),
                          rng.normal(0, 0.01, 16), rng.normal(0, 0.1, 16)])
    xs[3, 2] = 1.2  # outside the prior
    args = (taylor, jnp.asarray([2e-3, 0.9]), m, w, r, path, jnp.asarray(1.0))
    kappa_std = 0.5
    batched = np.asarray(_log_prob(jnp.asarray(xs), *args, jnp.asarray(0.0), jnp.asarray([0.01, kappa_std])))
    for k in range(16):
        one = (float(_surrogate_loglike(jnp.asarray(xs[k]), *args)) - 0.5 * (xs[k, 3] / 0.01) ** 2
               - 0.5 * (xs[k, 4] / kappa_std) ** 2)
        if k == 3:
            assert batched[k] == -np.inf
        else:
            assert batched[k] == pytest.approx(one, rel=1e-10)


def test_mcmc_agrees_with_laplace_and_resumes(small, tmp_path):
    scene, geom = small
    ref, meas = _pair(scene, geom, np.random.default_rng(5))
    problem = build_problem(scene, meas, ref, model_error=0.0, geom=geom)
    lsq = fit_least_squares(problem)
    chains = tmp_path / "chains.h5"
    first = run_mcmc(problem, lsq, McmcSettings(walkers=24, steps=300, seed=3, chains=chains, progress=False))
    again = run_mcmc(problem, lsq, McmcSettings(walkers=24, steps=1000, seed=3, chains=chains, progress=False))
    laplace, _ = fit_summary(problem, lsq)
    result, _ = fit_summary(problem, lsq, draws=again.draws, method="emcee")
    for ch in scene.channels:
        assert first.diagnostics[ch]["steps"] == 300
        assert again.diagnostics[ch]["resumed_from_step"] == 300 and again.diagnostics[ch]["steps"] == 1000
        assert 0.2 < again.diagnostics[ch]["acceptance_fraction"] < 0.75
        assert again.diagnostics[ch]["surrogate_max_abs_dloglike"] < 0.1
        for key in ("sigma_s", "g"):
            mc, lp = result["estimates"][ch][key], laplace["estimates"][ch][key]
            assert abs(mc["value"] - lp["value"]) < 0.5 * lp["std"], (ch, key, mc, lp)
            assert mc["std"] == pytest.approx(lp["std"], rel=0.25), (ch, key, mc, lp)
    # after a multiple-scattering correction the chains hold its last map fixed, and say so
    std0 = {"sigma_s": 0.0, "sigma_t": 0.0, "g": 0.0}
    corr = {ch: {"multiple_scattering_fraction": 0.2, "converged": True, "iterations": 2, "moved_std": [0.05],
                 "monte_carlo_std": std0, "fixed_point_gain": 0.1,
                 "std_inflation": {"sigma_s": 1.1, "sigma_t": 1.0, "g": 1.0}} for ch in scene.channels}
    _, said = fit_summary(problem, lsq, mcmc=again, correction=corr)
    assert any(w.startswith("the MCMC intervals hold the photograph's noise at the last correction") for w in said)
    _, said = fit_summary(problem, lsq, mcmc=again)
    assert not any("last correction" in w for w in said)
    for ch in corr:  # dilumen fit widens the draws to the fixed point's covariance (fit.multiple.widen_draws)
        corr[ch]["mcmc_draws_widened"] = True
    _, said = fit_summary(problem, lsq, mcmc=again, correction=corr)
    assert not any("last correction" in w for w in said)


@pytest.mark.bench  # 80-90 s; bench:fit checks the same over 200 draws
def test_laplace_intervals_are_calibrated_over_noise_draws(small):
    """20 noise draws × 3 channels: each 90 % interval of σa, σs, σt and g holds the truth
    in 80-97 % of the 60 (binomial std 3.9 %), and the scatter of the estimates matches
    their stated std within 1.3x (the Cramér-Rao check of the issue is the benchmark's,
    with 200 draws). The model's own images have no bulb-flux error, so the prior on L
    here holds the reference's photon noise only (flux_accuracy = 0). Each fit starts at
    the truth: the optimum it finds is the data-driven start's within 0.003 std (checked on
    4 draws) at half the cost; the data-driven start is test_fit.py's."""
    scene, geom = small
    rng = np.random.default_rng(11)
    hits = {"sigma_a": 0, "sigma_s": 0, "sigma_t": 0, "g": 0}
    values, stds = {k: [] for k in hits}, {k: [] for k in hits}
    n = 20
    sigma_t = TRUTH["sigma_a"] + TRUTH["sigma_s"]
    for _ in range(n):
        ref, meas = _pair(scene, geom, rng)
        problem = build_problem(scene, meas, ref, model_error=0.0, geom=geom, flux_accuracy=0.0)
        start = to_theta(sigma_t, TRUTH["sigma_s"] / sigma_t, TRUTH["g"], np.exp(problem.log_source))
        result, _ = fit_summary(problem, fit_least_squares(problem, theta0=start))
        for c, ch in enumerate(scene.channels):
            truth = {"sigma_a": TRUTH["sigma_a"][c], "sigma_s": TRUTH["sigma_s"][c],
                     "sigma_t": sigma_t[c], "g": TRUTH["g"][c]}
            for key in hits:
                est = result["estimates"][ch][key]
                hits[key] += est["ci90"][0] <= truth[key] <= est["ci90"][1]
                values[key].append((est["value"] - truth[key]) / truth[key])
                stds[key].append(est["std"] / truth[key])
    for key in hits:
        assert 0.80 <= hits[key] / (3 * n) <= 0.97, (key, hits[key])
    ratio = np.std(values["g"]) / np.sqrt(np.mean(np.square(stds["g"])))
    assert 1 / 1.3 < ratio < 1.3, ratio
    ratio_s = np.std(values["sigma_s"]) / np.sqrt(np.mean(np.square(stds["sigma_s"])))
    assert 1 / 1.3 < ratio_s < 1.3, ratio_s
    # σt unbiased: the mean error within 3 standard errors (a bounded albedo left it at +0.5 std)
    z_t = np.array(values["sigma_t"]) / np.array(stds["sigma_t"])
    assert abs(z_t.mean()) < 3 * z_t.std() / np.sqrt(len(z_t)), z_t.mean()


def test_chains_written_in_blocks_are_emcees_and_resume_either_way(tmp_path, monkeypatch):
    """The block-writing backend leaves the file emcee's own HDFBackend writes (chain,
    log-probability, acceptance, random state), and a run resumed from it, by either
    backend, continues the uninterrupted run exactly."""
    import emcee

    import fit.mcmc as mcmc

    def log_prob(xs):
        return -0.5 * np.sum(xs**2 / np.array([1.0, 4.0]), axis=1)

    def run(backend_cls, path, steps, start=None):
        backend = backend_cls(str(path), name="R")
        if start is not None:
            backend.reset(8, 2)
        sampler = emcee.EnsembleSampler(8, 2, log_prob, vectorize=True, backend=backend)
        sampler.random_state = np.random.RandomState(7).get_state()
        sampler.run_mcmc(start, steps - (0 if start is not None else backend.iteration), progress=False)
        if hasattr(backend, "flush"):
            backend.flush()
        return emcee.backends.HDFBackend(str(path), name="R", read_only=True)

    start = np.random.default_rng(0).normal(size=(8, 2))
    plain = run(emcee.backends.HDFBackend, tmp_path / "plain.h5", 120, start)
    monkeypatch.setattr(mcmc, "FLUSH_SECONDS", 1e-9)  # a block at every step, as if interrupted anywhere
    every = run(mcmc._BlockHDFBackend, tmp_path / "every.h5", 120, start)
    monkeypatch.setattr(mcmc, "FLUSH_SECONDS", 1e9)  # one block at the end
    blocks = run(mcmc._BlockHDFBackend, tmp_path / "blocks.h5", 50, start)
    for other in (every, blocks):
        n = other.iteration
        np.testing.assert_array_equal(other.get_chain(), plain.get_chain()[:n])
        np.testing.assert_array_equal(other.get_log_prob(), plain.get_log_prob()[:n])
    np.testing.assert_array_equal(every.accepted, plain.accepted)
    # resumed: by emcee's backend from the block-written file, and the other way round
    resumed = run(emcee.backends.HDFBackend, tmp_path / "blocks.h5", 120)
    np.testing.assert_array_equal(resumed.get_chain(), plain.get_chain())
    assert run(emcee.backends.HDFBackend, tmp_path / "half.h5", 50, start).iteration == 50
    resumed = run(mcmc._BlockHDFBackend, tmp_path / "half.h5", 120)
    assert resumed.iteration == 120
    np.testing.assert_array_equal(resumed.get_chain(), plain.get_chain())
    np.testing.assert_array_equal(resumed.accepted, plain.accepted)


@pytest.fixture(scope="module")
def small_fit(small):
    """A least-squares fit of one noisy model pair of the small tank: (scene, problem, lsq)."""
    scene, geom = small
    ref, meas = _pair(scene, geom, np.random.default_rng(7))
    problem = build_problem(scene, meas, ref, model_error=0.0, geom=geom)
    return scene, problem, fit_least_squares(problem)


def test_a_sigma_t_at_zero_is_said_not_measured(small_fit):
    # Where the bulb's attenuation and the glow on its image cancel, the optimum can sit at
    # σa ≈ −σs (lowfat milk at 0.86 ml, 64×64: σt 0 against 4.9e-4); its Laplace interval
    # then holds nothing. The fit's own estimate moved there must say so; the real one not.
    import dataclasses

    scene, problem, lsq = small_fit
    _, warnings = fit_summary(problem, lsq)
    assert not [w for w in warnings if "sigma_t cannot be told apart from 0" in w]
    q = lsq.q.copy()
    q[:, 0] = -q[:, 1]  # σt = 0
    _, warnings = fit_summary(problem, dataclasses.replace(lsq, q=q))
    said = [w for w in warnings if "sigma_t cannot be told apart from 0" in w]
    assert [w.split(":")[0] for w in said] == list(scene.channels), warnings


def test_multiple_scattering_beyond_the_error_bar_is_said_below_five_percent(small_fit):
    # A single-scattering fit is biased by about the share multiple scattering adds (σs
    # and g low: bench_accuracy, 0.8-1.6 %, σs up to 2 % low); below MS_WARN that bias
    # still counts once it passes σs's relative std, and is said per channel.
    from fit.result import MS_WARN

    scene, problem, lsq = small_fit
    result, _ = fit_summary(problem, lsq)
    rel = {ch: result["estimates"][ch]["sigma_s"]["std"] / result["estimates"][ch]["sigma_s"]["value"]
           for ch in scene.channels}
    assert all(r < 0.3 * MS_WARN for r in rel.values()), rel  # room for shares between the two
    first, *others = scene.channels
    shares = {first: 2.0 * rel[first], **{ch: 0.5 * rel[ch] for ch in others}}
    _, warnings = fit_summary(problem, lsq, ms_fraction=shares)
    said = [w for w in warnings if "more than sigma_s's relative std" in w]
    assert [w.split(":")[0] for w in said] == [first], warnings
    # above MS_WARN the stronger warning alone
    _, warnings = fit_summary(problem, lsq, ms_fraction={ch: 2 * MS_WARN for ch in scene.channels})
    assert not [w for w in warnings if "more than sigma_s's relative std" in w]
    assert len([w for w in warnings if f"above {100 * MS_WARN:.0f}%" in w]) == len(scene.channels)
