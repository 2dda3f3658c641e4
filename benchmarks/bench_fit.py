"""The fit (issue 5): speed, calibration of the error bars, efficiency, and accuracy on
Monte Carlo photographs.

- Speed: least squares on a 512×512 RGB image after compilation, beside
  ``scipy.optimize.least_squares`` with finite differences on the same residual; emcee's
  effective samples per second on a 128×128 image.
- Calibration and efficiency: over repeated noise draws of one scene, how often each
  90 % interval (Laplace, and emcee on fewer draws) holds the truth, and the scatter of
  the estimates against the Cramér–Rao bound from the model's Jacobian at the truth.
  These images are the model's own render plus Gaussian noise: right for testing error
  bars, which is all they are used for here (the bulb-flux accuracy term of the prior on
  L is off, since such images have no flux error).
- Accuracy without the inverse crime: Monte Carlo photographs with all orders of
  scattering, exposure stacks of a simulated camera merged by ``dilumen measure``, fitted
  by ``dilumen fit``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from fit import build_problem, fit_least_squares
from fit.lsq import _jacobian_physical, _residual
from fit.result import fit_summary
from data_synthetic.synth import ModelImagePairs
from model import Medium, default_scene
from model.bundle import Bundle

TRUTH = {"sigma_a": np.array([2e-5, 4e-5, 8e-5]), "sigma_s": np.array([1.6e-3, 2.0e-3, 2.4e-3]),
         "g": np.array([0.93, 0.90, 0.86])}
RADIANCE = 1e5  # camera units per unit radiance
KEYS = ("sigma_a", "sigma_s", "sigma_t", "g")


class _Pairs(ModelImagePairs):
    """The model's images of TRUTH plus noise (data_synthetic.synth.ModelImagePairs)."""

    def __init__(self, scene, rel_noise: float = 0.01):
        super().__init__(scene, Medium.hg(TRUTH["sigma_a"], TRUTH["sigma_s"], TRUTH["g"]), RADIANCE, rel_noise)

    def problem(self, rng):
        ref, meas = self.draw(rng)
        return build_problem(self.scene, meas, ref, geom=self.geom, flux_accuracy=0.0)


def _truth_q(c):
    return np.array([TRUTH["sigma_a"][c], TRUTH["sigma_s"][c], np.arctanh(TRUTH["g"][c]), np.log(RADIANCE), 0.0])


def _cramer_rao(pairs: _Pairs) -> dict:
    """Per channel, the Cramér–Rao standard deviations of σa, σs, σt, g: (JᵀJ)⁻¹ at the
    truth, J the Jacobian of the whitened residual (noise-free images, stated variances)."""
    ref = Bundle(radiance=pairs.images[0], variance=pairs.variances[0], channels=tuple(pairs.scene.channels))
    meas = Bundle(radiance=pairs.images[1], variance=pairs.variances[1], channels=tuple(pairs.scene.channels))
    problem = build_problem(pairs.scene, meas, ref, geom=pairs.geom, flux_accuracy=0.0)
    c = problem.n_channels
    q = np.stack([_truth_q(k) for k in range(c)])
    path = problem.path
    t = np.exp(-(q[:, 0] + q[:, 1])[:, None] * path[None])
    var = problem.var_measurement + t**2 * problem.var_reference
    w = np.where(problem.mask, 1.0 / np.sqrt(var), 0.0)
    _, jac = _jacobian_physical(problem.geom, jnp.asarray(q), jnp.asarray(problem.measurement), jnp.asarray(w),
                                tuple(jnp.asarray(a) for a in problem.reference_terms), jnp.asarray(path),
                                jnp.asarray(problem.log_source),
                                jnp.asarray(problem.prior_std))
    jac = np.asarray(jac)
    out = {}
    for k, ch in enumerate(problem.channels):
        cov = np.linalg.inv(jac[k].T @ jac[k])
        g = TRUTH["g"][k]
        dg = 1 - g * g  # dg / d atanh g
        out[ch] = {"sigma_a": np.sqrt(cov[0, 0]), "sigma_s": np.sqrt(cov[1, 1]),
                   "sigma_t": np.sqrt(cov[0, 0] + cov[1, 1] + 2 * cov[0, 1]), "g": dg * np.sqrt(cov[2, 2])}
    return out


def _calibration(n_draws: int = 200, n_mcmc: int = 30) -> dict:
    from fit.mcmc import McmcSettings, run_mcmc

    scene = default_scene(resolution=(48, 48))
    pairs = _Pairs(scene)
    rng = np.random.default_rng(2026)
    channels = scene.channels
    errors = {ch: {k: [] for k in KEYS} for ch in channels}
    hits = {"laplace": {k: 0 for k in KEYS}, "emcee": {k: 0 for k in KEYS}}
    counts = {"laplace": 0, "emcee": 0}
    start = time.perf_counter()
    t_mcmc = 0.0
    for i in range(n_draws):
        problem = pairs.problem(rng)
        lsq = fit_least_squares(problem)
        results = {"laplace": fit_summary(problem, lsq)[0]}
        if i < n_mcmc:
            t0 = time.perf_counter()
            mc = run_mcmc(problem, lsq, McmcSettings(walkers=32, steps=1500, seed=i, progress=False))
            t_mcmc += time.perf_counter() - t0
            results["emcee"] = fit_summary(problem, lsq, mcmc=mc)[0]
        for method, result in results.items():
            counts[method] += len(channels)
            for c, ch in enumerate(channels):
                truth = {"sigma_a": TRUTH["sigma_a"][c], "sigma_s": TRUTH["sigma_s"][c],
                         "sigma_t": TRUTH["sigma_a"][c] + TRUTH["sigma_s"][c], "g": TRUTH["g"][c]}
                for k in KEYS:
                    est = result["estimates"][ch][k]
                    hits[method][k] += est["ci90"][0] <= truth[k] <= est["ci90"][1]
                    if method == "laplace":
                        errors[ch][k].append((est["value"] - truth[k], est["std"]))
    bound = _cramer_rao(pairs)
    efficiency = {ch: {k: float(np.std([e for e, _ in errors[ch][k]]) / bound[ch][k]) for k in KEYS}
                  for ch in channels}
    bias = {ch: {k: float(np.mean([e for e, _ in errors[ch][k]]) / bound[ch][k]) for k in KEYS} for ch in channels}
    stated = {ch: {k: float(np.sqrt(np.mean([s * s for _, s in errors[ch][k]])) / bound[ch][k]) for k in KEYS}
              for ch in channels}
    coverage = {m: {k: hits[m][k] / max(counts[m], 1) for k in KEYS} for m in hits}
    return dict(coverage=coverage, counts=counts, efficiency=efficiency, bias=bias, stated=stated,
                seconds=time.perf_counter() - start, mcmc_seconds=t_mcmc, n_draws=n_draws, n_mcmc=n_mcmc)


# scipy's default relative difference step (~1.5e-8) is below the float32 renderer's rounding:
# its Jacobian is noise and it stops far away; 1e-3 is the step that reaches our optimum.
RUNS = (("default", {}), ("tuned", dict(ftol=1e-12, xtol=1e-12, gtol=1e-12, diff_step=1e-3)))


def _speed() -> dict:
    """Least squares at 512×512×3 after compilation, and scipy's finite-difference solver on
    the same residual (the same model, weights, prior and starting point).

    scipy solves each channel's five parameters separately (a Jacobian by 2-point
    differences costs 6 renders of one channel, not 16 of all three), with its defaults and
    with a difference step above the renderer's rounding; and the whole residual at once."""
    from scipy.optimize import least_squares

    from fit.lsq import initial_guess, q_to_u, to_q, u_to_q

    scene = default_scene()
    pairs = _Pairs(scene)
    rng = np.random.default_rng(7)
    fit_least_squares(pairs.problem(rng))  # compile
    problem = pairs.problem(rng)
    t0 = time.perf_counter()
    lsq = fit_least_squares(problem)
    t_ours = time.perf_counter() - t0
    u0 = q_to_u(to_q(initial_guess(problem)))
    w = jnp.asarray(lsq.weights)
    m, path = jnp.asarray(problem.measurement), jnp.asarray(problem.path)
    ref, excess = (jnp.asarray(a) for a in problem.reference_terms)
    ll, lls = jnp.asarray(problem.log_source), jnp.asarray(problem.prior_std)
    residual = jax.jit(lambda u, c: _residual(u, (problem.geom, m[c], w[c], (ref[c], excess[c]), path, ll[c], lls[c])))
    std = np.sqrt(np.einsum("cii->ci", lsq.cov_unscaled))  # of q; σs and atanh g are q's [1], [2]
    runs = {}
    for name, tol in RUNS:
        t_total, nfev, worst = 0.0, 0, 0.0
        for c in range(problem.n_channels):
            fun = lambda x, c=c: np.asarray(residual(jnp.asarray(x), c))  # noqa: E731
            fun(u0[c])  # compile
            t0 = time.perf_counter()
            sol = least_squares(fun, u0[c], jac="2-point", method="trf", max_nfev=2000, **tol)
            t_total += time.perf_counter() - t0
            nfev += sol.nfev
            q = u_to_q(sol.x)
            worst = max(worst, abs(q[1] - lsq.q[c, 1]) / std[c, 1], abs(q[2] - lsq.q[c, 2]) / std[c, 2])
        runs[name] = dict(seconds=t_total, nfev=nfev, off=worst)
    # The whole residual at once (all channels, 15 parameters: what our solver is handed),
    # with the tuned difference step: scipy does not know the Jacobian is block-diagonal.
    residual_all = jax.jit(lambda u: jnp.concatenate([
        _residual(u.reshape(-1, 5)[c], (problem.geom, m[c], w[c], (ref[c], excess[c]), path, ll[c], lls[c]))
        for c in range(problem.n_channels)]))
    fun = lambda x: np.asarray(residual_all(jnp.asarray(x)))  # noqa: E731
    fun(u0.ravel())  # compile
    t0 = time.perf_counter()
    sol = least_squares(fun, u0.ravel(), jac="2-point", method="trf", max_nfev=2000, **dict(RUNS)["tuned"])
    q = u_to_q(sol.x.reshape(-1, 5))
    off = max(float(np.max(np.abs(q[:, 1] - lsq.q[:, 1]) / std[:, 1])),
              float(np.max(np.abs(q[:, 2] - lsq.q[:, 2]) / std[:, 2])))
    runs["joint"] = dict(seconds=time.perf_counter() - t0, nfev=int(sol.nfev), off=off)
    return dict(ours=t_ours, scipy=runs, steps=lsq.steps.tolist(), pixels=int(problem.mask.sum()))


def _mcmc_speed() -> dict:
    from fit.mcmc import McmcSettings, run_mcmc

    scene = default_scene(resolution=(128, 128))
    pairs = _Pairs(scene)
    problem = pairs.problem(np.random.default_rng(3))
    lsq = fit_least_squares(problem)
    run_mcmc(problem, lsq, McmcSettings(walkers=32, steps=50, seed=0, progress=False))  # compile
    t0 = time.perf_counter()
    mc = run_mcmc(problem, lsq, McmcSettings(walkers=32, steps=3000, seed=1, progress=False))
    secs = time.perf_counter() - t0
    n_eff = min(d["effective_samples"] for d in mc.diagnostics.values())
    return dict(seconds=secs, n_eff=n_eff, per_second=n_eff / secs,
                acceptance=[d["acceptance_fraction"] for d in mc.diagnostics.values()])


def run() -> str:
    speed = _speed()
    mcmc = _mcmc_speed()
    cal = _calibration()
    cov = cal["coverage"]
    rows = "\n".join(f"| {k} | {cov['laplace'][k]:.3f} | {cov['emcee'][k]:.3f} |" for k in KEYS)
    eff = "\n".join(f"| {ch} | " + " | ".join(f"{cal['efficiency'][ch][k]:.2f} ({cal['bias'][ch][k]:+.2f}; "
                                             f"{cal['stated'][ch][k]:.2f})" for k in KEYS) + " |"
                    for ch in cal["efficiency"])
    n_l, n_e = cal["counts"]["laplace"], cal["counts"]["emcee"]
    sc = speed["scipy"]
    t_mc_fit = mcmc["seconds"] * 1000 / max(mcmc["n_eff"], 1)
    return f"""## Fit: speed, calibration, efficiency (issue 5)

Least squares (optimistix: Levenberg–Marquardt on a 20 000-pixel sample, then Gauss–Newton passes
on the whole image, all channels) on the default 512×512 RGB setup, the model's image plus noise,
after compilation: **{speed['ours']:.2f} s** ({speed['pixels']} pixel values; steps per channel in the
last pass {speed['steps']}). `scipy.optimize.least_squares` (trf, 2-point finite differences) on the
same residual, channel by channel, from the same start, with the weights of our last pass:
with its default tolerances **{sc['default']['seconds']:.1f} s** ({sc['default']['nfev']} residual evaluations),
stopping {sc['default']['off']:.2f} standard deviations from our optimum in σs or g;
(its default difference step, ~1.5·10⁻⁸ relative, is below the float32 renderer's rounding, so
its Jacobian is noise); with a difference step of 10⁻³ and ftol = xtol = gtol = 10⁻¹²
**{sc['tuned']['seconds']:.1f} s** ({sc['tuned']['nfev']} evaluations), {sc['tuned']['off']:.3f} std away.
On the whole 15-parameter residual at once (what our solver is handed; scipy cannot know its
Jacobian is block-diagonal), tuned: **{sc['joint']['seconds']:.1f} s** ({sc['joint']['nfev']} evaluations),
{sc['joint']['off']:.3f} std away.
Ours is {sc['default']['seconds'] / speed['ours']:.1f}×, {sc['tuned']['seconds'] / speed['ours']:.1f}× and
{sc['joint']['seconds'] / speed['ours']:.1f}× faster.
Targets: < 10 s, ≥ 10× faster than scipy. The second is not met against a tuned scipy, and
cannot be by much: a 2-point Jacobian of one channel costs 6 renders, ours (the glow's two
partial derivatives by forward mode) about 3, at the same number of iterations.

emcee (32 walkers, 3000 steps, vectorised log-probability) on 128×128: {mcmc['n_eff']:.0f} effective
samples per parameter (the smallest over channels) in {mcmc['seconds']:.1f} s, acceptance
{', '.join(f'{a:.2f}' for a in mcmc['acceptance'])}: 1000 effective samples in {t_mc_fit:.0f} s (target < 120 s).

Calibration over noise draws of one 48×48 scene (σs 1.6–2.4·10⁻³ /mm, g 0.86–0.93; images
rendered by the model plus Gaussian noise, which tests error bars only): fraction of 90 %
intervals that hold the truth, {n_l} Laplace intervals ({cal['n_draws']} draws × 3 channels) and {n_e}
emcee intervals ({cal['n_mcmc']} draws; 32 walkers × 1500 steps); target 0.85–0.95
(binomial std {np.sqrt(0.09 / n_l):.3f} and {np.sqrt(0.09 / max(n_e, 1)):.3f}):

| parameter | Laplace | emcee |
|---|---|---|
{rows}

Efficiency: scatter of the Laplace estimates over the {cal['n_draws']} draws / the Cramér–Rao bound
from the Jacobian at the truth (target ≤ 1.2); in brackets the mean error and the rms
stated std, both in units of the bound:

| channel | σa | σs | σt | g |
|---|---|---|---|---|
{eff}

({cal['seconds']:.0f} s in all, of which emcee {cal['mcmc_seconds']:.0f} s.)
"""
